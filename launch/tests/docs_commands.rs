//! Every command line in README.md and docs/*.md (the `sh` code blocks) against `--help`:
//! each `cosim` subcommand it names exists, and each `--flag` it gives is one that command
//! documents. A doc that drifts from the command line fails here, naming the file and line.

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use common::*;

/// The `--flags` that `cosim ARGS --help` lists; `None` when that is not a command.
fn flags_of(args: &[String]) -> Option<BTreeSet<String>> {
    let mut all: Vec<&str> = args.iter().map(String::as_str).collect();
    all.push("--help");
    let o = cosim(&all);
    if !o.status.success() {
        return None;
    }
    let text = stdout(&o);
    let mut flags = BTreeSet::new();
    for word in text.split(|c: char| !(c.is_ascii_alphanumeric() || c == '-')) {
        if let Some(name) = word.strip_prefix("--") {
            if !name.is_empty() {
                flags.insert(format!("--{name}"));
            }
        }
    }
    Some(flags)
}

/// The command lines of `sh` code blocks in `text`: (line number, words), continuation
/// lines joined, comments dropped.
fn command_lines(text: &str) -> Vec<(usize, Vec<String>)> {
    let mut out = Vec::new();
    let mut in_sh = false;
    let mut pending: Option<(usize, String)> = None;
    for (i, line) in text.lines().enumerate() {
        let t = line.trim();
        if t.starts_with("```") {
            in_sh = !in_sh && matches!(t, "```sh" | "```bash" | "```shell");
            continue;
        }
        if !in_sh {
            continue;
        }
        let (start, mut joined) = pending.take().unwrap_or((i + 1, String::new()));
        let code = match t.find(" #") {
            Some(k) => &t[..k],
            None if t.starts_with('#') => "",
            None => t,
        };
        if let Some(body) = code.strip_suffix('\\') {
            joined.push_str(body);
            joined.push(' ');
            pending = Some((start, joined));
            continue;
        }
        joined.push_str(code);
        if let Some(words) = shlex::split(&joined) {
            if !words.is_empty() {
                out.push((start, words));
            }
        }
    }
    out
}

/// The `cosim` command a line runs, as the words naming its subcommand (`["check",
/// "determinism"]`) and the flags it gives; `None` for a line that runs no cosim command.
fn cosim_command(words: &[String], top: &BTreeSet<String>) -> Option<(Vec<String>, Vec<String>)> {
    let at = words.iter().position(|w| {
        // `COSIM_BIN=target/release/cosim python …` sets a variable, it runs no cosim.
        if w.contains('=') {
            return false;
        }
        let name = Path::new(w)
            .file_name()
            .map(|n| n.to_string_lossy().into_owned());
        matches!(
            name.as_deref(),
            Some("cosim" | "cosim-plant" | "cosim-controller")
        )
    })?;
    let program = Path::new(&words[at])
        .file_name()?
        .to_string_lossy()
        .into_owned();
    let rest: Vec<&String> = words[at + 1..]
        .iter()
        .take_while(|w| !matches!(w.as_str(), "|" | "&&" | ";" | ">" | "2>&1" | "&"))
        .collect();
    let mut sub = match program.as_str() {
        "cosim-plant" => vec!["plant".to_string()],
        "cosim-controller" => vec!["controller".to_string()],
        _ => Vec::new(),
    };
    let mut i = 0;
    if sub.is_empty() {
        let first = rest.first()?;
        if first.starts_with('-') {
            return None;
        }
        if !top.contains(first.as_str()) {
            sub.push((*first).clone());
            return Some((sub, Vec::new()));
        }
        sub.push((*first).clone());
        i = 1;
        if first.as_str() == "check" {
            if let Some(w) = rest.get(1).filter(|w| !w.starts_with('-')) {
                sub.push((*w).clone());
                i = 2;
            }
        }
    }
    let flags = rest[i..]
        .iter()
        .filter(|w| w.starts_with("--") && w.len() > 2)
        .map(|w| w.split('=').next().unwrap_or(w).to_string())
        .collect();
    Some((sub, flags))
}

#[test]
fn every_command_line_of_the_readme_and_the_docs_is_one_the_cli_accepts() {
    let top: BTreeSet<String> = [
        "paper",
        "run",
        "bench",
        "check",
        "replay",
        "sweep",
        "compare",
        "model",
        "plant",
        "controller",
        "help",
    ]
    .into_iter()
    .map(String::from)
    .collect();
    // The subcommands `cosim --help` lists must be these, so that the list above is true.
    let listed = stdout(&cosim(&["--help"]));
    for t in &top {
        assert!(
            listed.contains(&format!("  {t} ")),
            "cosim --help does not list {t}:\n{listed}"
        );
    }
    let mut files = vec![workspace().join("README.md")];
    for e in std::fs::read_dir(workspace().join("docs")).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "md") {
            files.push(p);
        }
    }
    files.sort();
    let mut helps: BTreeMap<Vec<String>, Option<BTreeSet<String>>> = BTreeMap::new();
    let mut problems = Vec::new();
    let mut checked = 0;
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap();
        let name = f
            .strip_prefix(workspace())
            .unwrap_or(f)
            .display()
            .to_string();
        for (line, words) in command_lines(&text) {
            let Some((sub, flags)) = cosim_command(&words, &top) else {
                continue;
            };
            checked += 1;
            let known = helps.entry(sub.clone()).or_insert_with(|| flags_of(&sub));
            match known {
                None => problems.push(format!(
                    "{name}:{line}: `cosim {}` is not a cosim command",
                    sub.join(" ")
                )),
                Some(known) => {
                    for flag in flags.iter().filter(|f| !known.contains(*f)) {
                        problems.push(format!(
                            "{name}:{line}: {flag} is not a flag of `cosim {}`",
                            sub.join(" ")
                        ));
                    }
                }
            }
        }
    }
    assert!(
        checked > 40,
        "only {checked} command lines found: is the parsing right?"
    );
    assert!(
        problems.is_empty(),
        "{} problems:\n{}",
        problems.len(),
        problems.join("\n")
    );
}
