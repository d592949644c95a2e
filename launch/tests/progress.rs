//! What a run shows while it goes: a progress bar on a terminal for a run longer than two
//! seconds (none through a pipe, none with `--quiet`), and a line from a plant or a controller
//! that has waited a second for its peer.

mod common;

use std::process::{Command, Stdio};
use std::time::Duration;

use common::*;

fn has_script() -> bool {
    Command::new("script")
        .arg("--version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// `cosim run ARGS` inside a pseudo-terminal (util-linux `script`); what the terminal showed.
fn on_a_terminal(args: &[&str]) -> String {
    let cmd = std::iter::once(COSIM)
        .chain(args.iter().copied())
        .map(|a| format!("'{a}'"))
        .collect::<Vec<_>>()
        .join(" ");
    let o = Command::new("script")
        .args(["-qec", &cmd, "/dev/null"])
        .stdin(Stdio::null())
        .output()
        .expect("script runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn a_long_run_shows_its_progress_on_a_terminal_and_not_through_a_pipe_or_when_quiet() {
    if !has_script() {
        skip(
            "script",
            "util-linux `script` (a pseudo-terminal) is not installed",
        );
        return;
    }
    let (dir, id) = scratch("progress");
    // Three seconds of real time: past the two seconds after which the bar appears.
    let config = config_with(
        &dir,
        &[(
            "duration = 2.0      # s, a whole number of periods",
            "duration = 3.0",
        )],
    );
    let run = |out: &str, extra: &[&str]| -> Vec<String> {
        let out = dir.join(out);
        [
            "run",
            "--config",
            config.to_str().unwrap(),
            "--mode",
            "realtime",
        ]
        .into_iter()
        .chain(["--out", out.to_str().unwrap()])
        .chain(extra.iter().copied())
        .map(String::from)
        .collect()
    };
    let args = run("tty", &["--run-id", &id]);
    let shown = on_a_terminal(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(shown.contains("/3000 steps"), "no progress bar:\n{shown}");
    assert!(shown.contains(&format!("cosim plant: run {id}")), "{shown}");

    let quiet_id = format!("{id}-q");
    let args = run("quiet", &["--run-id", &quiet_id, "--quiet"]);
    let shown = on_a_terminal(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!shown.contains("steps,"), "a bar with --quiet:\n{shown}");
    assert!(
        shown.contains("3000 steps;"),
        "the run's result line:\n{shown}"
    );

    // Through a pipe: no bar, but a line every five seconds (six seconds of real time).
    let piped_id = format!("{id}-p");
    let long = dir.join("long.toml");
    std::fs::write(
        &long,
        std::fs::read_to_string(&config)
            .unwrap()
            .replacen("duration = 3.0", "duration = 6.0", 1),
    )
    .unwrap();
    let out = dir.join("piped");
    let o = Command::new(COSIM)
        .args([
            "run",
            "--config",
            long.to_str().unwrap(),
            "--mode",
            "realtime",
        ])
        .args(["--out", out.to_str().unwrap(), "--run-id", &piped_id])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!err.contains("/6000 steps"), "a bar through a pipe:\n{err}");
    assert!(
        err.contains(&format!("cosim plant: run {piped_id}: step ")) && err.contains(" of 6000 ("),
        "no progress line through a pipe:\n{err}"
    );
}

#[test]
fn a_plant_without_a_controller_says_what_it_waits_for_then_times_out_naming_the_whole_wait() {
    let (dir, id) = scratch("wait-plant");
    let config = config_with(&dir, &[("connect_timeout = 30.0", "connect_timeout = 2.0")]);
    let spawned = spawn(&[
        "plant",
        "--run",
        &id,
        "--config",
        config.to_str().unwrap(),
        "--out",
        dir.join("out").to_str().unwrap(),
    ]);
    let (o, took) = wait_bounded(spawned, Duration::from_secs(30));
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    let waiting = format!("cosim plant: run {id}: waiting for a controller");
    assert!(err.contains(&waiting), "{err}");
    assert_eq!(err.matches(&waiting).count(), 1, "{err}");
    let ms: u64 = err
        .split("no message from the controller within ")
        .nth(1)
        .and_then(|r| r.split(" ms").next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no timeout in {err}"));
    assert!(
        ms >= 2000,
        "{ms} ms: the timeout names only part of the wait"
    );
    assert!(took >= Duration::from_secs(2));

    // --quiet: the same failure, without the line.
    let spawned = spawn(&[
        "plant",
        "--run",
        &format!("{id}-q"),
        "--config",
        config.to_str().unwrap(),
        "--out",
        dir.join("out-q").to_str().unwrap(),
        "--quiet",
    ]);
    let (o, _) = wait_bounded(spawned, Duration::from_secs(30));
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!err.contains("waiting for a controller"), "{err}");
}

#[test]
fn a_controller_without_a_plant_says_what_it_waits_for() {
    let (dir, id) = scratch("wait-ctrl");
    let config = config_with(&dir, &[("connect_timeout = 30.0", "connect_timeout = 2.0")]);
    let spawned = spawn(&[
        "controller",
        "--controller",
        "clip",
        "--run",
        &id,
        "--config",
        config.to_str().unwrap(),
    ]);
    let (o, _) = wait_bounded(spawned, Duration::from_secs(30));
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(&format!("clip: run {id}: waiting for the plant")),
        "{err}"
    );
    assert!(err.contains("no message from the plant within"), "{err}");
}

#[test]
fn a_sweep_shows_a_bar_of_runs_on_a_terminal_a_line_per_run_through_a_pipe_and_nothing_when_quiet()
{
    if !has_script() {
        skip(
            "script",
            "util-linux `script` (a pseudo-terminal) is not installed",
        );
        return;
    }
    let (dir, _) = scratch("progress-sweep");
    let paper = paper_toml().display().to_string();
    let out = |name: &str| dir.join(name).display().to_string();
    let args = |o: &str| {
        vec![
            "sweep".to_string(),
            "--config".into(),
            paper.clone(),
            "--vary".into(),
            "controller.kappa=[10.0, 30.0]".into(),
            "--controllers".into(),
            "clip".into(),
            "--transport".into(),
            "in-process".into(),
            "--out".into(),
            o.to_string(),
        ]
    };
    let terminal = on_a_terminal(
        &args(&out("tty"))
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
    );
    assert!(
        terminal.contains("cosim sweep") && terminal.contains("/2 runs"),
        "{terminal}"
    );
    // Each finished run is also printed, above the bar (in the order they finish).
    for line in [
        "clip__controller.kappa=10: ok",
        "clip__controller.kappa=30: ok",
        "[2/2] ",
    ] {
        assert!(terminal.contains(line), "{line}: {terminal}");
    }
    let a = args(&out("pipe"));
    let piped = cosim(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(piped.status.success(), "{}", stderr(&piped));
    assert!(
        stderr(&piped).contains("[1/2]") && stderr(&piped).contains("[2/2]"),
        "{}",
        stderr(&piped)
    );
    assert!(!stderr(&piped).contains("runs, "), "no bar through a pipe");
    let mut q = args(&out("quiet"));
    q.push("--quiet".into());
    let quiet = cosim(&q.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(quiet.status.success());
    assert_eq!(stderr(&quiet), "", "nothing with --quiet");
    std::fs::remove_dir_all(&dir).ok();
}
