//! `cosim check determinism`: one configuration and one controller, run several times over
//! two processes (and once in one process where the controller and the configuration allow),
//! every `log.csv` compared with the first. Either they are identical (and their SHA-1 is printed), or the
//! first differing step and column are named with both values and the runs they come from.

use std::fmt;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use cosim_common::formats::config::RunConfig;
use cosim_common::transport::TransportKind;

use crate::supervisor::{fresh_run_id, ControllerChoice, Mode, RunSpec, RunTransport};

/// What `cosim check determinism` is asked.
#[derive(Debug, Clone)]
pub struct DeterminismOptions {
    /// Run configuration.
    pub config: PathBuf,
    /// The controller under test.
    pub controller: ControllerChoice,
    /// Runs over two processes (at least 2 when the controller cannot run in one process).
    pub runs: u32,
    /// Remove every actuator torque limit.
    pub no_torque_limits: bool,
    /// Directory of the runs' outputs, one subdirectory per run.
    pub out: PathBuf,
    /// Replace the outputs of an earlier check there.
    pub force: bool,
}

/// One run of the check: its name (`ipc-1`, …, `in-process`) and its log.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CheckedRun {
    /// `ipc-K` or `in-process`.
    pub name: String,
    /// Its `log.csv`.
    pub log: PathBuf,
}

/// Where two logs first differ.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Difference {
    /// The step of the first differing row (its `step` cell); for a log that ends early, the
    /// first step the shorter one lacks.
    pub step: String,
    /// The first differing column, or `None` when one log has rows the other lacks.
    pub column: Option<String>,
    /// The reference run and its cell (or row count).
    pub first: (String, String),
    /// The other run and its cell (or row count).
    pub second: (String, String),
}

impl fmt::Display for Difference {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.column {
            Some(c) => write!(
                f,
                "step {}, column {c}: {} has {}, {} has {}",
                self.step, self.first.0, self.first.1, self.second.0, self.second.1
            ),
            None => write!(
                f,
                "from step {} on: {} has {} rows, {} has {}",
                self.step, self.first.0, self.first.1, self.second.0, self.second.1
            ),
        }
    }
}

/// The outcome of a check.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Determinism {
    /// Every log equals the first to the byte.
    Identical {
        /// SHA-1 of the log, hex.
        sha1: String,
        /// Data rows in it.
        rows: usize,
    },
    /// A log differs from the first.
    Differs(Difference),
}

/// The runs made and what their comparison found.
#[derive(Debug, Clone)]
pub struct DeterminismReport {
    /// Every run, the reference first.
    pub runs: Vec<CheckedRun>,
    /// Identical, or where the first difference is.
    pub outcome: Determinism,
    /// Why no in-process run was made, when none was.
    pub in_process_skipped: Option<String>,
}

impl fmt::Display for DeterminismReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let names: Vec<&str> = self.runs.iter().map(|r| r.name.as_str()).collect();
        match &self.outcome {
            Determinism::Identical { sha1, rows } => writeln!(
                f,
                "identical: {} runs ({}), log.csv of {rows} rows, SHA-1 {sha1}",
                self.runs.len(),
                names.join(", ")
            )?,
            Determinism::Differs(d) => {
                writeln!(f, "NOT deterministic: {d}")?;
                let path = |name: &str| {
                    self.runs
                        .iter()
                        .find(|r| r.name == name)
                        .map(|r| r.log.display().to_string())
                        .unwrap_or_default()
                };
                writeln!(f, "  {}: {}", d.first.0, path(&d.first.0))?;
                writeln!(f, "  {}: {}", d.second.0, path(&d.second.0))?;
            }
        }
        if let Some(why) = &self.in_process_skipped {
            writeln!(f, "(no in-process run: {why})")?;
        }
        Ok(())
    }
}

/// Why a check of `controller` on `config` makes no run in one process, or `None` when it
/// makes one: a controller command is a process of its own, and a hand-over passes the run
/// from one controller process to the next. A configuration that cannot be read makes one
/// (the first run reports what is wrong with it).
fn no_in_process_run(config: &Path, controller: &ControllerChoice) -> Option<&'static str> {
    if !matches!(controller, ControllerChoice::Builtin(_)) {
        return Some("a controller command runs as a process of its own");
    }
    RunConfig::from_file(config)
        .is_ok_and(|c| !c.handover.is_empty())
        .then_some("[[handover]] passes the run to other controller processes")
}

/// Runs the check: `runs` lockstep runs over iceoryx2 one after another, then one in one
/// process for a built-in controller on a configuration without `[[handover]]`, each in
/// `out/<name>`; compares every log with the first. A run that fails ends the check with its
/// error.
pub fn check_determinism(opts: &DeterminismOptions) -> anyhow::Result<DeterminismReport> {
    let skipped = no_in_process_run(&opts.config, &opts.controller);
    let in_process = skipped.is_none();
    let total = opts.runs + u32::from(in_process);
    if opts.runs == 0 || total < 2 {
        bail!(
            "--runs {}: a check compares at least two runs (a controller command or a \
             [[handover]] cannot run in one process, so it needs --runs 2 or more)",
            opts.runs
        );
    }
    let mut plan: Vec<(String, RunTransport)> = (1..=opts.runs)
        .map(|k| {
            (
                format!("ipc-{k}"),
                RunTransport::Processes(TransportKind::Iceoryx2),
            )
        })
        .collect();
    if in_process {
        plan.push(("in-process".into(), RunTransport::InProcess));
    }
    // Claimed as a run's directory is; each run's directory is made inside it, never
    // through a link planted there.
    let _claim = cosim_plant::out_dir::claim(&opts.out, &[], opts.force)?;
    let mut runs = Vec::new();
    for (name, transport) in plan {
        let out = cosim_plant::out_dir::subdir(&opts.out, &name)?;
        let spec = RunSpec {
            run_id: fresh_run_id("check"),
            config: opts.config.clone(),
            controller: opts.controller.clone(),
            out: out.clone(),
            label: format!("{} ({name})", opts.controller.describe()),
            no_torque_limits: opts.no_torque_limits,
            transport,
            mode: Mode::Lockstep,
            wait: None,
            cpus: Default::default(),
            quiet: false,
            force: opts.force,
        };
        crate::supervisor::run(&spec).with_context(|| format!("run {name}"))?;
        runs.push(CheckedRun {
            name,
            log: out.join("log.csv"),
        });
    }
    let reference = &runs[0];
    let first = read(&reference.log)?;
    let mut outcome = None;
    for other in &runs[1..] {
        let text = read(&other.log)?;
        if text != first {
            outcome = Some(Determinism::Differs(
                first_difference(&first, &reference.name, &text, &other.name)
                    .context("logs differ in bytes but not in cells")?,
            ));
            break;
        }
    }
    let outcome = outcome.unwrap_or_else(|| Determinism::Identical {
        sha1: sha1_smol::Sha1::from(first.as_bytes()).digest().to_string(),
        rows: first.lines().count().saturating_sub(1),
    });
    Ok(DeterminismReport {
        runs,
        outcome,
        in_process_skipped: skipped.map(str::to_string),
    })
}

/// A run's log read back: a regular file (no link, FIFO or device) of bounded size.
fn read(p: &Path) -> anyhow::Result<String> {
    cosim_common::formats::read_back_text(p, cosim_plant::output::csv_log::MAX_LOG_BYTES)
        .with_context(|| format!("cannot read {}", p.display()))
}

/// The first cell in which log `b` (of run `b_name`) differs from log `a`, row by row and
/// column by column, as text (the log writes every f64 so that it reads back to the same
/// bits, so equal text is equal bits); a header that differs is named as column `header`.
/// `None` when the two are equal line for line.
pub fn first_difference(a: &str, a_name: &str, b: &str, b_name: &str) -> Option<Difference> {
    let (la, lb): (Vec<&str>, Vec<&str>) = (a.lines().collect(), b.lines().collect());
    let header: Vec<&str> = la
        .first()
        .map(|h| h.split(',').collect())
        .unwrap_or_default();
    if la.first() != lb.first() {
        return Some(Difference {
            step: "-".into(),
            column: Some("header".into()),
            first: (a_name.into(), la.first().unwrap_or(&"").to_string()),
            second: (b_name.into(), lb.first().unwrap_or(&"").to_string()),
        });
    }
    let step_col = header.iter().position(|h| *h == "step").unwrap_or(0);
    for (ra, rb) in la.iter().zip(&lb).skip(1) {
        if ra == rb {
            continue;
        }
        let (ca, cb): (Vec<&str>, Vec<&str>) = (ra.split(',').collect(), rb.split(',').collect());
        let i = (0..ca.len().max(cb.len()))
            .find(|&i| ca.get(i) != cb.get(i))
            .unwrap_or(0);
        return Some(Difference {
            step: ca.get(step_col).unwrap_or(&"?").to_string(),
            column: Some(header.get(i).unwrap_or(&"?").to_string()),
            first: (a_name.into(), ca.get(i).unwrap_or(&"(none)").to_string()),
            second: (b_name.into(), cb.get(i).unwrap_or(&"(none)").to_string()),
        });
    }
    if la.len() != lb.len() {
        let shorter = if la.len() < lb.len() { &lb } else { &la };
        let k = la.len().min(lb.len());
        let step = shorter[k]
            .split(',')
            .nth(step_col)
            .unwrap_or("?")
            .to_string();
        return Some(Difference {
            step,
            column: None,
            first: (a_name.into(), (la.len() - 1).to_string()),
            second: (b_name.into(), (lb.len() - 1).to_string()),
        });
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    const A: &str = "step,t,q1,tau1\n0,0,0.5,1\n1,0.001,0.5000001,2\n2,0.002,0.5000002,3\n";

    #[test]
    fn equal_logs_have_no_difference() {
        assert_eq!(first_difference(A, "a", A, "b"), None);
    }

    #[test]
    fn the_first_differing_cell_is_named_with_its_step_column_and_both_values() {
        let b = A.replace(
            "1,0.001,0.5000001,2",
            "1,0.001,0.5000001,2.0000000000000004",
        );
        let d = first_difference(A, "ipc-1", &b, "ipc-2").unwrap();
        assert_eq!(
            d.to_string(),
            "step 1, column tau1: ipc-1 has 2, ipc-2 has 2.0000000000000004"
        );
        // Later differences do not hide the first one.
        let c = b.replace("2,0.002,0.5000002,3", "2,0.002,9,3");
        assert_eq!(first_difference(A, "a", &c, "b").unwrap().step, "1");
    }

    #[test]
    fn a_log_that_ends_early_is_named_with_both_row_counts() {
        let short: String = A.lines().take(3).map(|l| format!("{l}\n")).collect();
        let d = first_difference(A, "ipc-1", &short, "in-process").unwrap();
        assert_eq!(
            d.to_string(),
            "from step 2 on: ipc-1 has 3 rows, in-process has 2"
        );
        let h = A.replacen("tau1", "tau_1", 1);
        assert_eq!(
            first_difference(A, "a", &h, "b").unwrap().column.as_deref(),
            Some("header")
        );
    }
}
