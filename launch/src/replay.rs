//! `cosim replay`: a recorded run's states fed to another controller (open loop), or its
//! configuration run again with another controller (closed loop), and where the substitute
//! departs from the recording reported: the first step beyond a tolerance, the largest
//! difference per joint, a CSV of both and their difference, and a figure.

use std::fmt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use cosim_common::formats::config::RunConfig;
use cosim_common::formats::model_json::ModelDescription;
use cosim_common::transport::{open_plant_link, LinkOptions, TransportKind};
use cosim_common::wait::WaitStrategy;
use cosim_controller::inprocess::InProcessLink;
use cosim_controller::runtime::ControllerRuntime;
use cosim_plant::out_dir;
use cosim_plant::output::read_log;
use cosim_plant::replay::{recorded_steps, replay, RecordedStep};
use cosim_plant::PlantSpec;

use crate::supervisor::{
    child, controller_process, fresh_run_id, ControllerChoice, Mode, RunSpec, RunTransport,
};

/// What `cosim replay` writes into its output directory (besides the closed loop's `run/`).
const REPLAY_FILES: [&str; 2] = ["replay.csv", "replay.png"];

/// Most bytes of a recording's `model.json` read back.
const MAX_MODEL_JSON_BYTES: u64 = 16 << 20;

/// One value per joint, per step.
type PerStep = Vec<Vec<f64>>;

/// What `cosim replay` is asked.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    /// The recorded run's output directory (`log.csv`, `model.json`).
    pub recording: PathBuf,
    /// The configuration it ran (the substitute controller reads its parameters there).
    pub config: PathBuf,
    /// The substitute controller.
    pub controller: ControllerChoice,
    /// The recording was made without torque limits.
    pub no_torque_limits: bool,
    /// Closed loop (re-run with the plant) instead of open loop (recorded states only).
    pub closed_loop: bool,
    /// Largest difference that counts as none (0: bit for bit).
    pub tolerance: f64,
    /// Where the comparison (and, closed loop, the new run) is written.
    pub out: PathBuf,
    /// Replace an earlier replay's outputs there.
    pub force: bool,
}

/// Where the substitute first departs from the recording.
#[derive(Debug, Clone, PartialEq)]
pub struct Departure {
    /// The step.
    pub step: u64,
    /// The joint (from 1) with the largest difference at that step.
    pub joint: usize,
    /// The recorded value.
    pub recorded: f64,
    /// The substitute's value.
    pub replayed: f64,
}

/// What a replay found.
#[derive(Debug, Clone)]
pub struct ReplayReport {
    /// `"open-loop"` or `"closed-loop"`.
    pub kind: &'static str,
    /// What was compared: `"commanded torque"` or `"joint angle"`.
    pub quantity: &'static str,
    /// Steps compared.
    pub steps: usize,
    /// The tolerance used.
    pub tolerance: f64,
    /// The first step beyond the tolerance, if any.
    pub departure: Option<Departure>,
    /// Per joint: the largest |difference| and its step.
    pub max_per_joint: Vec<(f64, u64)>,
    /// The comparison's CSV (`step`, recorded, replayed and difference per joint).
    pub csv: PathBuf,
    /// The figure, or why there is none.
    pub figure: Result<PathBuf, String>,
}

impl fmt::Display for ReplayReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let tol = if self.tolerance == 0.0 {
            "bit for bit".to_string()
        } else {
            format!("beyond {:e}", self.tolerance)
        };
        match &self.departure {
            None => writeln!(
                f,
                "{} replay, {} steps: no {} differs {tol}",
                self.kind, self.steps, self.quantity
            )?,
            Some(d) => writeln!(
                f,
                "{} replay, {} steps: the {} first differs {tol} at step {}, joint {}: \
                 recorded {}, replayed {}",
                self.kind, self.steps, self.quantity, d.step, d.joint, d.recorded, d.replayed
            )?,
        }
        let per_joint: Vec<String> = self
            .max_per_joint
            .iter()
            .enumerate()
            .map(|(j, (d, k))| format!("joint {}: {d:.3e} (step {k})", j + 1))
            .collect();
        writeln!(f, "largest |difference|: {}", per_joint.join(", "))?;
        writeln!(f, "comparison: {}", self.csv.display())?;
        match &self.figure {
            Ok(p) => writeln!(f, "figure: {}", p.display()),
            Err(e) => writeln!(f, "figure not written: {e}"),
        }
    }
}

/// Runs the replay the options describe.
pub fn run_replay(opts: &ReplayOptions) -> anyhow::Result<ReplayReport> {
    if !(opts.tolerance.is_finite() && opts.tolerance >= 0.0) {
        bail!("--tolerance {}: must be finite and ≥ 0", opts.tolerance);
    }
    let mut cfg = RunConfig::from_file(&opts.config)?;
    if opts.no_torque_limits {
        cfg.remove_torque_limits();
    }
    let model = cfg.model()?;
    let described = opts.recording.join("model.json");
    let text = cosim_common::formats::read_back_text(&described, MAX_MODEL_JSON_BYTES)
        .with_context(|| format!("cannot read {}", described.display()))?;
    let recorded_model: ModelDescription = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a model description", described.display()))?;
    // The identity field alone proves nothing of the numbers beside it: the model they
    // describe must give that identity too.
    let described_model = recorded_model
        .to_model()
        .map_err(|e| anyhow::anyhow!("{}: not a valid model: {e}", described.display()))?;
    let of_numbers = format!("{:#018x}", described_model.hash());
    if of_numbers != recorded_model.identity {
        bail!(
            "{}: its numbers give model {of_numbers}, not the identity {} it states; the file \
             was changed after the run and cannot say what was recorded",
            described.display(),
            recorded_model.identity
        );
    }
    let identity = format!("{:#018x}", model.hash());
    if recorded_model.identity != identity {
        bail!(
            "{} was recorded with model {}, but {}{} gives {identity}: replay it with the \
             configuration (and --no-torque-limits) it ran with",
            opts.recording.display(),
            recorded_model.identity,
            opts.config.display(),
            if opts.no_torque_limits {
                " without torque limits"
            } else {
                ""
            }
        );
    }
    let log_path = opts.recording.join("log.csv");
    let log = read_log(&log_path).map_err(anyhow::Error::msg)?;
    let steps = recorded_steps(&log, model.dof())
        .map_err(|e| anyhow::anyhow!("{}: {e}", log_path.display()))?;
    // Claimed, locked and cleared as a run's directory is: earlier outputs (or links planted
    // in their place) are removed with --force, never written through.
    let _claim = out_dir::claim(&opts.out, &REPLAY_FILES, opts.force)?;
    let csv = opts.out.join("replay.csv");
    let t: Vec<f64> = log
        .column("t")
        .map(|c| log.rows.iter().map(|r| r[c]).collect())
        .unwrap_or_default();
    let (kind, quantity, recorded, replayed) = if opts.closed_loop {
        let (recorded, replayed) = closed_loop(opts, &log_path, model.dof())?;
        ("closed-loop", "joint angle", recorded, replayed)
    } else {
        let replayed = open_loop(opts, cfg, &steps)?;
        let recorded = steps.iter().map(|s| s.tau_cmd.clone()).collect();
        ("open-loop", "commanded torque", recorded, replayed)
    };
    let (departure, max_per_joint) = compare(&steps, &recorded, &replayed, opts.tolerance);
    write_csv(&csv, &steps, &recorded, &replayed)?;
    let by_joint = |rows: &[Vec<f64>]| -> Vec<Vec<f64>> {
        (0..model.dof())
            .map(|j| rows.iter().map(|r| r[j]).collect())
            .collect()
    };
    let figure_path = opts.out.join("replay.png");
    let figure = cosim_figures::plot_replay(
        &figure_path,
        &cosim_figures::ReplayFigure {
            title: format!(
                "{kind} replay of {} into {}",
                opts.recording.display(),
                opts.controller.describe()
            ),
            t: t[..recorded.len().min(t.len())].to_vec(),
            torque: !opts.closed_loop,
            recorded: by_joint(&recorded),
            replayed: by_joint(&replayed),
        },
    )
    .map(|()| figure_path)
    .map_err(|e| e.to_string());
    Ok(ReplayReport {
        kind,
        quantity,
        steps: recorded.len(),
        tolerance: opts.tolerance,
        departure,
        max_per_joint,
        csv,
        figure,
    })
}

/// The substitute's commands for the recorded states: in this process for a built-in
/// controller, over iceoryx2 to the command's process otherwise.
fn open_loop(
    opts: &ReplayOptions,
    cfg: RunConfig,
    steps: &[RecordedStep],
) -> anyhow::Result<Vec<Vec<f64>>> {
    let model = cfg.model()?;
    let n = model.dof();
    let run_id = fresh_run_id("replay");
    let spec = PlantSpec::new(&run_id, cfg.clone());
    let commands = match &opts.controller {
        ControllerChoice::Builtin(kind) => {
            let runtime = ControllerRuntime::new(&cfg, &model, *kind)?;
            let mut link = InProcessLink::new(runtime, run_id.clone());
            replay(&spec, &mut link, steps)?
        }
        ControllerChoice::Command(_) => {
            let wait = WaitStrategy::default();
            let mut link = open_plant_link(
                TransportKind::Iceoryx2,
                &run_id,
                &LinkOptions {
                    wait,
                    ..LinkOptions::default()
                },
            )?;
            let cosim = std::env::current_exe().context("cannot locate the cosim executable")?;
            let (program, args) = controller_process(
                &opts.controller,
                &cosim,
                &run_id,
                &opts.config,
                opts.no_torque_limits,
                wait,
                &cosim_common::transport::args::TransportArgs::default(),
            )?;
            let mut process = child(&program, &args, &cosim)?;
            let result = replay(&spec, link.as_mut(), steps);
            drop(link);
            // It ends with the replay's End; one that does not is stopped.
            let deadline = Instant::now() + Duration::from_secs(5);
            while process.try_wait()?.is_none() && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(5));
            }
            if process.try_wait()?.is_none() {
                let _ = process.kill();
                let _ = process.wait();
            }
            result?
        }
    };
    Ok(commands.iter().map(|c| c.tau[..n].to_vec()).collect())
}

/// The recording's joint angles and those of the configuration run again with the substitute
/// (over two processes, in `out/run`).
fn closed_loop(
    opts: &ReplayOptions,
    recorded_log: &Path,
    n: usize,
) -> anyhow::Result<(PerStep, PerStep)> {
    let out = out_dir::subdir(&opts.out, "run")?;
    let spec = RunSpec {
        run_id: fresh_run_id("replay"),
        config: opts.config.clone(),
        controller: opts.controller.clone(),
        out: out.clone(),
        label: format!("closed-loop replay: {}", opts.controller.describe()),
        no_torque_limits: opts.no_torque_limits,
        transport: RunTransport::Processes(TransportKind::Iceoryx2),
        mode: Mode::Lockstep,
        wait: None,
        cpus: Default::default(),
        quiet: false,
        force: opts.force,
    };
    crate::supervisor::run(&spec).context("the closed-loop run")?;
    let angles = |p: &Path| -> anyhow::Result<Vec<Vec<f64>>> {
        let log = read_log(p).map_err(anyhow::Error::msg)?;
        let cols: Vec<usize> = (1..=n)
            .map(|j| {
                log.column(&format!("q{j}"))
                    .with_context(|| format!("{}: no column q{j}", p.display()))
            })
            .collect::<anyhow::Result<_>>()?;
        Ok(log
            .rows
            .iter()
            .map(|r| cols.iter().map(|&c| r[c]).collect())
            .collect())
    };
    Ok((angles(recorded_log)?, angles(&out.join("log.csv"))?))
}

/// The first step where some joint differs by more than `tol` (for 0: differs at all), with
/// the joint that differs most there, and each joint's largest |difference| and its step.
fn compare(
    steps: &[RecordedStep],
    recorded: &[Vec<f64>],
    replayed: &[Vec<f64>],
    tol: f64,
) -> (Option<Departure>, Vec<(f64, u64)>) {
    let n = recorded.first().map_or(0, Vec::len);
    let mut max = vec![(0.0f64, 0u64); n];
    let mut departure = None;
    for ((st, a), b) in steps.iter().zip(recorded).zip(replayed) {
        let mut worst: Option<(usize, f64)> = None;
        for j in 0..n {
            let d = (b[j] - a[j]).abs();
            let d = if d.is_nan() { f64::INFINITY } else { d };
            if d > max[j].0 {
                max[j] = (d, st.step);
            }
            let differs = if tol == 0.0 { a[j] != b[j] } else { d > tol };
            if differs && worst.is_none_or(|(_, w)| d > w) {
                worst = Some((j, d));
            }
        }
        if let (None, Some((j, _))) = (&departure, worst) {
            departure = Some(Departure {
                step: st.step,
                joint: j + 1,
                recorded: a[j],
                replayed: b[j],
            });
        }
    }
    (departure, max)
}

fn write_csv(
    path: &Path,
    steps: &[RecordedStep],
    recorded: &[Vec<f64>],
    replayed: &[Vec<f64>],
) -> anyhow::Result<()> {
    use std::io::Write;
    let n = recorded.first().map_or(0, Vec::len);
    let mut w = std::io::BufWriter::new(out_dir::create_file(path)?);
    let names = |p: &'static str| (1..=n).map(move |j| format!("{p}{j}"));
    let header: Vec<String> = std::iter::once("step".to_string())
        .chain(names("recorded"))
        .chain(names("replayed"))
        .chain(names("difference"))
        .collect();
    writeln!(w, "{}", header.join(","))?;
    for ((st, a), b) in steps.iter().zip(recorded).zip(replayed) {
        let cells: Vec<String> = std::iter::once(st.step.to_string())
            .chain(a.iter().map(|x| x.to_string()))
            .chain(b.iter().map(|x| x.to_string()))
            .chain(a.iter().zip(b).map(|(a, b)| (b - a).to_string()))
            .collect();
        writeln!(w, "{}", cells.join(","))?;
    }
    w.flush()
        .with_context(|| format!("cannot write {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn steps(k: usize) -> Vec<RecordedStep> {
        (0..k)
            .map(|i| RecordedStep {
                step: i as u64,
                q: vec![],
                qd: vec![],
                tau_applied: vec![],
                tau_cmd: vec![],
            })
            .collect()
    }

    #[test]
    fn the_first_step_beyond_the_tolerance_and_the_largest_difference_per_joint() {
        let a = vec![vec![1.0, 2.0], vec![1.0, 2.0], vec![1.0, 2.0]];
        let b = vec![vec![1.0, 2.0], vec![1.0 + 1e-12, 2.5], vec![0.0, 2.0]];
        let (d, max) = compare(&steps(3), &a, &b, 1e-9);
        let d = d.unwrap();
        assert_eq!((d.step, d.joint, d.recorded, d.replayed), (1, 2, 2.0, 2.5));
        assert_eq!(max, vec![(1.0, 2), (0.5, 1)]);
        // Bit for bit, the 1e-12 of joint 1 at step 1 counts too (joint 2 differs more).
        let (d, _) = compare(&steps(3), &a, &b, 0.0);
        assert_eq!(d.unwrap().joint, 2);
        let (d, _) = compare(&steps(3), &a, &a, 0.0);
        assert_eq!(d, None);
    }
}
