//! The sweep file of `cosim sweep` and the runs it stands for: a base run configuration, the
//! configuration keys to vary (a grid: every combination of the `[[vary]]` axes, or a list:
//! `[[case]]`s, or both, each case crossed with the grid), and the controllers to run each
//! variation with. [`SweepFile::plan`] turns it into [`PlannedRun`]s, each with the exact
//! configuration text it runs; nothing here runs anything.
//!
//! ```toml
//! config = "paper.toml"                  # the base configuration, relative to this file
//! controllers = ["clip", "reconstruct",  # built-in names, or a command of your own:
//!                { name = "mine", command = "python3 my_controller.py" }]
//! metrics = ["velocity_error.rms", "null_velocity_error.rms"]  # summary.json fields
//! # out = "out/sweep-paper"              # default: out/<file stem>, "sweep-" added unless it starts so
//! # parallel = 2                         # runs at a time; default: one per CPU
//!
//! [[vary]]
//! key = "controller.kp"                  # a dotted key; [i] indexes an array
//! values = [[400.0, 400.0], [1000.0, 1000.0], [2500.0, 2500.0]]
//!
//! [[vary]]
//! key = "robot.link[0].torque_limit"
//! name = "limit"                         # the column's name (default: the key)
//! values = [[-150.0, 150.0], [-200.0, 200.0], [-250.0, 250.0]]
//!
//! [[case]]                               # optional: named sets of keys, crossed with the grid
//! name = "slow"
//! set = { "task.duration" = 4.0, "sim.duration" = 4.0 }
//! ```

use std::path::{Path, PathBuf};

use serde::Deserialize;
use toml::{Table, Value};

use super::config::RunConfig;

/// Largest sweep file read, bytes.
pub const MAX_SWEEP_BYTES: u64 = 1 << 20;

/// Longest run directory name, bytes.
pub const MAX_NAME: usize = 200;

/// Most runs one sweep may stand for.
pub const MAX_RUNS: usize = 100_000;

/// The metrics of the table and figures when the file names none.
pub const DEFAULT_METRICS: [&str; 4] = [
    "position_error.rms",
    "velocity_error.rms",
    "null_velocity_error.rms",
    "saturated_fraction",
];

/// A sweep file that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum SweepError {
    /// The file could not be read.
    #[error("cannot read sweep {path}: {cause}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        cause: std::io::Error,
    },
    /// TOML syntax, an unknown key or a wrong type.
    #[error("sweep {path}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's message (line, column, key).
        message: String,
    },
    /// A value breaks a rule, or a variation makes a configuration that is refused.
    #[error("sweep {path}: {what}: {problem}")]
    Invalid {
        /// The file (or `command line`).
        path: PathBuf,
        /// The part at fault, e.g. `vary[1].key` or `run clip_kp=400`.
        what: String,
        /// What is wrong.
        problem: String,
    },
}

/// A controller of a sweep: a built-in name, or a command of the user's with the name its
/// runs are listed under.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(untagged)]
pub enum SweepController {
    /// A built-in controller (`cosim controller --list`).
    Builtin(String),
    /// A program of the user's, split as a shell splits words.
    Command {
        /// How the runs name it (a directory name part and a table value).
        name: String,
        /// Its command line; the launcher appends the flags of every controller process.
        command: String,
    },
}

impl SweepController {
    /// The name its runs are listed under.
    pub fn name(&self) -> &str {
        match self {
            SweepController::Builtin(n) => n,
            SweepController::Command { name, .. } => name,
        }
    }
}

/// One axis of the grid: a configuration key and the values it takes.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Axis {
    /// Dotted key into the configuration, `[i]` indexing an array (`robot.link[0].mass`).
    pub key: String,
    /// The column's name in the table (default: the key).
    #[serde(default)]
    pub name: Option<String>,
    /// The values, in order; each is written into the configuration as it is.
    pub values: Vec<Value>,
}

impl Axis {
    /// The column's name.
    pub fn column(&self) -> &str {
        self.name.as_deref().unwrap_or(&self.key)
    }
}

/// A named set of keys, crossed with the grid.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Case {
    /// Its name (a directory name part and a table value).
    pub name: String,
    /// Dotted keys and their values.
    #[serde(default)]
    pub set: Table,
}

/// A sweep file.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepFile {
    /// The base configuration (relative to the sweep file).
    pub config: PathBuf,
    /// The controllers (default: `reconstruct`).
    #[serde(default = "default_controllers")]
    pub controllers: Vec<SweepController>,
    /// `summary.json` fields to tabulate and plot (default [`DEFAULT_METRICS`]).
    #[serde(default)]
    pub metrics: Option<Vec<String>>,
    /// Output directory (relative to the current directory; default `out/<stem>`, `out/sweep-<stem>` unless the stem starts with "sweep").
    #[serde(default)]
    pub out: Option<PathBuf>,
    /// Runs at a time (default: one per CPU this process may use).
    #[serde(default)]
    pub parallel: Option<usize>,
    /// The grid's axes.
    #[serde(default)]
    pub vary: Vec<Axis>,
    /// Named cases, each crossed with the grid.
    #[serde(default, rename = "case")]
    pub cases: Vec<Case>,
    /// Where it was read from (messages, relative paths); not in the file.
    #[serde(skip)]
    pub source: PathBuf,
    /// Whether the file named its controllers (else they are the default, `reconstruct`, which
    /// a controller given on the command line replaces); not in the file.
    #[serde(skip)]
    pub controllers_given: bool,
}

fn default_controllers() -> Vec<SweepController> {
    vec![SweepController::Builtin("reconstruct".into())]
}

/// Makes a relative `robot.urdf` of a configuration table absolute, taken from `dir` (the
/// directory of the file that wrote it; empty for the current directory).
fn resolve_urdf(table: &mut Table, dir: &Path) {
    if let Some(Value::String(urdf)) = table.get_mut("robot").and_then(|r| r.get_mut("urdf")) {
        let p = Path::new(urdf.as_str());
        if p.is_relative() {
            let joined = dir.join(p);
            *urdf = std::path::absolute(&joined)
                .unwrap_or(joined)
                .display()
                .to_string();
        }
    }
}

/// A configuration's TOML `text` (read from `source`) with `settings` applied, each
/// `KEY=VALUE` in the sweep's key syntax (`controller.kappa=20.0`, `robot.link[0].mass=2.5`,
/// `output.mcap=true`): VALUE is TOML, or a plain word taken as a string (`task.type=circle`).
/// A relative `urdf` path of `text` is made absolute from `source`'s directory, one set here
/// from the current directory, so the result can be written anywhere. The first line is a
/// comment naming `source` and the settings. Errors name the setting at fault; the result is
/// not yet checked as a configuration ([`RunConfig::from_toml_str`] does that).
pub fn apply_settings(text: &str, source: &Path, settings: &[String]) -> Result<String, String> {
    let mut table: Table = toml::from_str(text)
        .map_err(|e| format!("{}: {}", source.display(), e.to_string().trim_end()))?;
    resolve_urdf(&mut table, source.parent().unwrap_or(Path::new("")));
    for setting in settings {
        let (key, value) = setting.split_once('=').ok_or_else(|| {
            format!("--set {setting:?}: write KEY=VALUE, e.g. controller.kappa=20.0")
        })?;
        let (key, value) = (key.trim(), value.trim());
        let value = match toml::from_str::<Table>(&format!("v = {value}")) {
            Ok(mut t) => t.remove("v").unwrap_or(Value::String(value.into())),
            Err(_) if !value.is_empty() && !value.contains(['[', '{', '"', '\'', '\n']) => {
                Value::String(value.into())
            }
            Err(e) => {
                return Err(format!(
                    "--set {setting:?}: the value is not TOML: {}",
                    e.to_string().trim_end()
                ))
            }
        };
        set_key(&mut table, key, value).map_err(|p| format!("--set {setting:?}: {p}"))?;
        if key == "robot.urdf" {
            resolve_urdf(&mut table, Path::new(""));
        }
    }
    let body = toml::to_string(&table).map_err(|e| e.to_string())?;
    Ok(format!(
        "# {} with {}.\n{body}",
        source.display(),
        settings.join(", ")
    ))
}

/// One run of a sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedRun {
    /// Its directory name under the sweep's `runs/`: the controller, the case and each axis
    /// value, e.g. `clip__kp=400_400__limit=-150_150`. The same variation always gets the same
    /// name, which is what lets a sweep resume.
    pub name: String,
    /// Index into [`SweepFile::controllers`].
    pub controller: usize,
    /// The case's name, if the sweep has cases.
    pub case: Option<String>,
    /// Per axis, the index of its value.
    pub coords: Vec<usize>,
    /// The configuration it runs, as TOML text (first line: a comment saying what it is).
    pub config_text: String,
}

impl SweepFile {
    /// Reads and checks a sweep file (not yet the configurations: see [`SweepFile::plan`]).
    pub fn from_file(path: &Path) -> Result<Self, SweepError> {
        let text =
            super::read_text_file(path, MAX_SWEEP_BYTES).map_err(|cause| SweepError::Read {
                path: path.to_owned(),
                cause,
            })?;
        Self::from_toml_str(&text, path)
    }

    /// Parses TOML text; `path` names it in messages and anchors its relative paths.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Self, SweepError> {
        let mut sweep: SweepFile = toml::from_str(text).map_err(|e| SweepError::Parse {
            path: path.to_owned(),
            message: e.to_string().trim_end().to_string(),
        })?;
        sweep.source = path.to_owned();
        sweep.controllers_given = toml::from_str::<Table>(text)
            .map(|t| t.contains_key("controllers"))
            .unwrap_or(true);
        if sweep.config.is_relative() {
            sweep.config = path.parent().unwrap_or(Path::new("")).join(&sweep.config);
        }
        sweep.check()?;
        Ok(sweep)
    }

    fn invalid(&self, what: impl Into<String>, problem: impl Into<String>) -> SweepError {
        SweepError::Invalid {
            path: self.source.clone(),
            what: what.into(),
            problem: problem.into(),
        }
    }

    /// The metrics to tabulate.
    pub fn metrics(&self) -> Vec<String> {
        self.metrics
            .clone()
            .unwrap_or_else(|| DEFAULT_METRICS.iter().map(|s| s.to_string()).collect())
    }

    /// Rules of the file itself: names usable as directory names and table columns, unique;
    /// keys that parse; at least one value per axis; a bounded number of runs.
    pub fn check(&self) -> Result<(), SweepError> {
        if self.controllers.is_empty() {
            return Err(self.invalid("controllers", "is empty"));
        }
        let mut names = std::collections::BTreeSet::new();
        for (i, c) in self.controllers.iter().enumerate() {
            check_name(c.name()).map_err(|p| self.invalid(format!("controllers[{i}]"), p))?;
            if !names.insert(c.name()) {
                return Err(self.invalid(
                    format!("controllers[{i}]"),
                    format!("{:?} is listed twice", c.name()),
                ));
            }
        }
        if self.parallel == Some(0) {
            return Err(self.invalid("parallel", "must be ≥ 1"));
        }
        let mut columns = std::collections::BTreeSet::new();
        for (i, a) in self.vary.iter().enumerate() {
            parse_key(&a.key).map_err(|p| self.invalid(format!("vary[{i}].key"), p))?;
            if a.values.is_empty() {
                return Err(self.invalid(format!("vary[{i}].values"), "is empty"));
            }
            if !columns.insert(a.column()) {
                return Err(self.invalid(
                    format!("vary[{i}]"),
                    format!("the name {:?} is used twice", a.column()),
                ));
            }
            let mut slugs = std::collections::BTreeSet::new();
            for v in &a.values {
                if !slugs.insert(slug(v)) {
                    return Err(self.invalid(
                        format!("vary[{i}].values"),
                        format!("{v} is listed twice (or two values name the same directory)"),
                    ));
                }
            }
        }
        let mut case_names = std::collections::BTreeSet::new();
        for (i, c) in self.cases.iter().enumerate() {
            check_name(&c.name).map_err(|p| self.invalid(format!("case[{i}].name"), p))?;
            if !case_names.insert(c.name.as_str()) {
                return Err(self.invalid(
                    format!("case[{i}]"),
                    format!("the name {:?} is used twice", c.name),
                ));
            }
            for k in c.set.keys() {
                parse_key(k).map_err(|p| self.invalid(format!("case[{i}].set"), p))?;
            }
        }
        let runs = self
            .vary
            .iter()
            .map(|a| a.values.len())
            .chain([self.controllers.len(), self.cases.len().max(1)])
            .try_fold(1usize, |acc, n| acc.checked_mul(n))
            .filter(|&n| n <= MAX_RUNS);
        if runs.is_none() {
            return Err(self.invalid("vary", format!("more than {MAX_RUNS} runs")));
        }
        for m in self.metrics() {
            if m.trim().is_empty() {
                return Err(self.invalid("metrics", "an empty name"));
            }
        }
        Ok(())
    }

    /// Every run, in order (controller slowest, then case, then the axes, the last fastest),
    /// each with its configuration: the base configuration with the case's and the axes'
    /// keys set, a relative URDF path made absolute, and checked as `cosim run` checks it
    /// (a variation that makes a configuration `cosim run` would refuse is an error here,
    /// before any run starts).
    pub fn plan(&self) -> Result<Vec<PlannedRun>, SweepError> {
        let base_text = super::read_text_file(&self.config, super::config::MAX_CONFIG_BYTES)
            .map_err(|cause| {
                self.invalid("config", format!("{}: {cause}", self.config.display()))
            })?;
        let mut base: Table = toml::from_str(&base_text).map_err(|e| {
            self.invalid(
                "config",
                format!("{}: {}", self.config.display(), e.to_string().trim_end()),
            )
        })?;
        resolve_urdf(&mut base, self.config.parent().unwrap_or(Path::new("")));
        let cases: Vec<Option<&Case>> = if self.cases.is_empty() {
            vec![None]
        } else {
            self.cases.iter().map(Some).collect()
        };
        let mut grid: Vec<Vec<usize>> = vec![vec![]];
        for a in &self.vary {
            grid = grid
                .into_iter()
                .flat_map(|c| {
                    (0..a.values.len()).map(move |i| {
                        let mut c = c.clone();
                        c.push(i);
                        c
                    })
                })
                .collect();
        }
        let mut runs = Vec::new();
        let mut names = std::collections::HashSet::new();
        for (ci, controller) in self.controllers.iter().enumerate() {
            for case in &cases {
                for coords in &grid {
                    let mut parts = vec![controller.name().to_string()];
                    let mut said = Vec::new();
                    let mut table = base.clone();
                    if let Some(case) = case {
                        parts.push(case.name.clone());
                        for (k, v) in &case.set {
                            set_key(&mut table, k, v.clone())
                                .map_err(|p| self.invalid(format!("case {}", case.name), p))?;
                            said.push(format!("{k} = {v}"));
                        }
                    }
                    for (a, &i) in self.vary.iter().zip(coords) {
                        let v = &a.values[i];
                        set_key(&mut table, &a.key, v.clone())
                            .map_err(|p| self.invalid(format!("vary {}", a.key), p))?;
                        parts.push(format!("{}={}", slug_name(a.column()), slug(v)));
                        said.push(format!("{} = {v}", a.key));
                    }
                    // A URDF path set by the sweep is relative to the sweep file.
                    resolve_urdf(&mut table, self.source.parent().unwrap_or(Path::new("")));
                    let name = parts.join("__");
                    if name.len() > MAX_NAME {
                        return Err(self.invalid(
                            format!("run {name}"),
                            format!(
                                "its directory name is longer than {MAX_NAME} bytes: give the \
                                 axes shorter names (`name = ...`)"
                            ),
                        ));
                    }
                    if !names.insert(name.clone()) {
                        return Err(self.invalid(
                            format!("run {name}"),
                            "two runs would share this directory name (values that differ \
                             only in characters a directory name cannot hold)",
                        ));
                    }
                    let body = toml::to_string(&table)
                        .map_err(|e| self.invalid(format!("run {name}"), e.to_string()))?;
                    let config_text = format!(
                        "# Run {name} of sweep {}: {} with {}.\n{body}",
                        self.source.display(),
                        self.config.display(),
                        if said.is_empty() {
                            "nothing changed".to_string()
                        } else {
                            said.join(", ")
                        }
                    );
                    RunConfig::from_toml_str(
                        &config_text,
                        Path::new(&format!("{name}/config.toml")),
                    )
                    .map_err(|e| self.invalid(format!("run {name}"), e.to_string()))?;
                    runs.push(PlannedRun {
                        name,
                        controller: ci,
                        case: case.map(|c| c.name.clone()),
                        coords: coords.clone(),
                        config_text,
                    });
                }
            }
        }
        Ok(runs)
    }
}

/// A controller or case name: a non-empty directory name part of letters, digits, `-`, `_`
/// and `.`, not starting with a dot.
fn check_name(name: &str) -> Result<(), String> {
    if name.contains("__") {
        return Err(format!(
            "{name:?}: \"__\" separates the parts of a run's directory name"
        ));
    }
    if name.is_empty()
        || name.starts_with('.')
        || !name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
    {
        return Err(format!(
            "{name:?}: a name is letters, digits, '-', '_' and '.', not starting with '.'"
        ));
    }
    Ok(())
}

/// One step of a dotted key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum KeyPart {
    /// A table key.
    Field(String),
    /// An array index.
    Index(usize),
}

/// Parses `a.b[0].c` into its steps.
pub fn parse_key(key: &str) -> Result<Vec<KeyPart>, String> {
    let bad = |why: &str| format!("key {key:?}: {why} (write e.g. robot.link[0].mass)");
    let mut parts = Vec::new();
    for seg in key.split('.') {
        let (field, mut rest) = match seg.find('[') {
            Some(i) => (&seg[..i], &seg[i..]),
            None => (seg, ""),
        };
        if field.is_empty()
            || !field
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-'))
        {
            return Err(bad("each part is a name of letters, digits, '_' and '-'"));
        }
        parts.push(KeyPart::Field(field.to_string()));
        while !rest.is_empty() {
            let close = rest.find(']').ok_or_else(|| bad("an unclosed '['"))?;
            let index: usize = rest[1..close]
                .parse()
                .map_err(|_| bad("an index is a whole number"))?;
            parts.push(KeyPart::Index(index));
            rest = &rest[close + 1..];
            if !rest.is_empty() && !rest.starts_with('[') {
                return Err(bad("text after ']'"));
            }
        }
    }
    Ok(parts)
}

/// Sets `key` in `table` to `value`. Missing tables on the way are created (`effects.loss`
/// in a configuration without `[effects]`); an index must name an element that exists, and a
/// key cannot go through a value that is not a table or an array.
pub fn set_key(table: &mut Table, key: &str, value: Value) -> Result<(), String> {
    let parts = parse_key(key)?;
    let mut root = Value::Table(std::mem::take(table));
    let result = set_in(&mut root, &parts, value, key);
    if let Value::Table(t) = root {
        *table = t;
    }
    result
}

fn set_in(here: &mut Value, parts: &[KeyPart], value: Value, key: &str) -> Result<(), String> {
    let Some((part, rest)) = parts.split_first() else {
        *here = value;
        return Ok(());
    };
    let next = match (part, &mut *here) {
        (KeyPart::Field(f), Value::Table(t)) => {
            if rest.is_empty() {
                t.insert(f.clone(), value);
                return Ok(());
            }
            t.entry(f.clone())
                .or_insert_with(|| Value::Table(Table::new()))
        }
        (KeyPart::Index(k), Value::Array(a)) => {
            let len = a.len();
            a.get_mut(*k).ok_or_else(|| {
                format!("key {key:?}: index {k} is past the end (the array has {len})")
            })?
        }
        (part, v) => {
            return Err(format!(
                "key {key:?}: {} is {} here",
                match part {
                    KeyPart::Field(f) => format!("{f:?} needs a table, but the value"),
                    KeyPart::Index(k) => format!("[{k}] needs an array, but the value"),
                },
                v.type_str()
            ))
        }
    };
    set_in(next, rest, value, key)
}

/// A value as a directory name part: numbers as Rust prints them (shortest round trip),
/// arrays joined by `_`, anything else reduced to letters, digits, `-`, `.` and `_`.
pub fn slug(v: &Value) -> String {
    match v {
        Value::Integer(i) => i.to_string(),
        Value::Float(f) => f.to_string(),
        Value::Boolean(b) => b.to_string(),
        Value::String(s) => slug_name(s),
        Value::Array(a) => a.iter().map(slug).collect::<Vec<_>>().join("_"),
        other => slug_name(&other.to_string()),
    }
}

/// `s` with every character other than letters, digits, `-` and `.` replaced by `_`.
pub fn slug_name(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '-' | '.') {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// A value as the table shows it: numbers as Rust prints them, arrays in brackets, strings
/// bare.
pub fn display(v: &Value) -> String {
    match v {
        Value::Integer(i) => i.to_string(),
        Value::Float(f) => f.to_string(),
        Value::String(s) => s.clone(),
        Value::Array(a) => format!("[{}]", a.iter().map(display).collect::<Vec<_>>().join(", ")),
        other => other.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paper() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/paper.toml")
    }

    fn sweep(body: &str) -> Result<SweepFile, SweepError> {
        let text = format!("config = {:?}\n{body}", paper().display().to_string());
        SweepFile::from_toml_str(&text, Path::new("/nowhere/s.toml"))
    }

    #[test]
    fn keys_parse_into_fields_and_indices_and_bad_ones_are_named() {
        assert_eq!(
            parse_key("robot.link[0].torque_limit").unwrap(),
            [
                KeyPart::Field("robot".into()),
                KeyPart::Field("link".into()),
                KeyPart::Index(0),
                KeyPart::Field("torque_limit".into()),
            ]
        );
        assert_eq!(parse_key("a[1][2]").unwrap().len(), 3);
        for bad in ["", "a..b", "a[x]", "a[1", "a[1]b", "a b"] {
            let e = parse_key(bad).unwrap_err();
            assert!(e.contains(&format!("{bad:?}")), "{e}");
        }
    }

    #[test]
    fn setting_a_key_replaces_the_value_creates_tables_and_refuses_what_is_not_there() {
        let mut t: Table = toml::from_str("[a]\nx = 1\n[[b]]\ny = 2\n").unwrap();
        set_key(&mut t, "a.x", Value::Integer(5)).unwrap();
        set_key(&mut t, "b[0].y", Value::Float(0.5)).unwrap();
        set_key(&mut t, "c.d.e", Value::Boolean(true)).unwrap();
        assert_eq!(t["a"]["x"].as_integer(), Some(5));
        assert_eq!(t["b"][0]["y"].as_float(), Some(0.5));
        assert_eq!(t["c"]["d"]["e"].as_bool(), Some(true));
        let e = set_key(&mut t, "b[3].y", Value::Integer(1)).unwrap_err();
        assert!(
            e.contains("index 3 is past the end (the array has 1)"),
            "{e}"
        );
        let e = set_key(&mut t, "a.x.z", Value::Integer(1)).unwrap_err();
        assert!(e.contains("needs a table") && e.contains("integer"), "{e}");
        // A failed set leaves what was there.
        assert_eq!(t["a"]["x"].as_integer(), Some(5));
    }

    #[test]
    fn a_grid_of_three_by_three_with_two_controllers_is_eighteen_runs_each_configured_as_named() {
        let s = sweep(
            r#"controllers = ["clip", "reconstruct"]
[[vary]]
key = "controller.kp"
name = "kp"
values = [[400.0, 400.0], [1000.0, 1000.0], [2500.0, 2500.0]]
[[vary]]
key = "robot.link[0].torque_limit"
name = "limit"
values = [[-150.0, 150.0], [-200.0, 200.0], [-250.0, 250.0]]
"#,
        )
        .unwrap();
        let runs = s.plan().unwrap();
        assert_eq!(runs.len(), 18);
        let names: std::collections::BTreeSet<_> = runs.iter().map(|r| r.name.clone()).collect();
        assert_eq!(names.len(), 18, "distinct directories");
        assert_eq!(runs[0].name, "clip__kp=400_400__limit=-150_150");
        assert_eq!(runs[17].name, "reconstruct__kp=2500_2500__limit=-250_250");
        for r in &runs {
            let cfg = RunConfig::from_toml_str(&r.config_text, Path::new("x.toml")).unwrap();
            let kp = s.vary[0].values[r.coords[0]].as_array().unwrap()[0]
                .as_float()
                .unwrap();
            let lim = s.vary[1].values[r.coords[1]].as_array().unwrap()[1]
                .as_float()
                .unwrap();
            assert_eq!(cfg.controller.table()["kp"][0].as_float(), Some(kp));
            let model = cfg.model().unwrap();
            assert_eq!(model.torque_limits()[0].map(|l| l.upper), Some(lim));
            // Nothing else moved: the second link's limit is still absent.
            assert_eq!(model.torque_limits()[1], None);
        }
    }

    #[test]
    fn cases_cross_the_grid_and_a_variation_the_configuration_refuses_is_named_before_any_run() {
        let s = sweep(
            r#"[[vary]]
key = "controller.kappa"
values = [10.0, 30.0]
[[case]]
name = "short"
set = { "sim.duration" = 1.0, "task.duration" = 1.0 }
[[case]]
name = "base"
"#,
        )
        .unwrap();
        let runs = s.plan().unwrap();
        assert_eq!(runs.len(), 4);
        assert_eq!(runs[0].name, "reconstruct__short__controller.kappa=10");
        let short = RunConfig::from_toml_str(&runs[0].config_text, Path::new("x")).unwrap();
        assert_eq!(short.sim.duration, 1.0);
        let e = sweep("[[vary]]\nkey = \"sim.dt\"\nvalues = [-1.0]\n")
            .unwrap()
            .plan()
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("run reconstruct__sim.dt=-1") && e.contains("sim.dt"),
            "{e}"
        );
    }

    #[test]
    fn bad_sweep_files_are_refused_naming_the_part() {
        for (body, part) in [
            ("controllers = []", "controllers: is empty"),
            ("controllers = [\"a b\"]", "controllers[0]"),
            ("controllers = [\"clip\", \"clip\"]", "listed twice"),
            ("parallel = 0", "parallel"),
            (
                "[[vary]]\nkey = \"x\"\nvalues = []",
                "vary[0].values: is empty",
            ),
            ("[[vary]]\nkey = \"x[\"\nvalues = [1]", "vary[0].key"),
            ("[[vary]]\nkey = \"x\"\nvalues = [1, 1]", "listed twice"),
            ("colour = 1", "unknown field"),
        ] {
            let e = sweep(body).unwrap_err().to_string();
            assert!(e.contains(part), "{body}: {e}");
        }
    }

    #[test]
    fn settings_change_one_key_each_keep_the_urdf_found_and_name_a_bad_one() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let source = dir.join("panda.toml");
        let text = std::fs::read_to_string(&source).unwrap();
        let set = |s: &[&str]| {
            apply_settings(
                &text,
                &source,
                &s.iter().map(|x| x.to_string()).collect::<Vec<_>>(),
            )
        };
        let out = set(&["sim.duration=1.5", "output.mcap=true", "controller.kappa=7"]).unwrap();
        // Read as if written somewhere else entirely: the URDF is still found.
        let cfg = RunConfig::from_toml_str(&out, Path::new("/elsewhere/config.toml")).unwrap();
        assert_eq!(cfg.sim.duration, 1.5);
        assert!(cfg.output.mcap);
        assert!(cfg.robot.urdf.as_ref().unwrap().is_absolute());
        assert!(
            out.starts_with("# ") && out.contains("sim.duration=1.5"),
            "{out}"
        );
        let base = RunConfig::from_file(&source).unwrap();
        assert_eq!(cfg.task, base.task, "what was not set is kept");
        // A plain word is a string.
        let e = set(&["task.type=spiral"]).unwrap();
        assert!(e.contains("type = \"spiral\""), "{e}");
        for (bad, says) in [
            ("sim.duration", "write KEY=VALUE"),
            ("sim.duration=[1.0", "not TOML"),
            ("robot.link[9].mass=1.0", "--set \"robot.link[9].mass=1.0\""),
        ] {
            let e = set(&[bad]).unwrap_err();
            assert!(e.contains(says), "{bad}: {e}");
        }
    }
}
