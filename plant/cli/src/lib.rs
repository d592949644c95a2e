//! The plant process (`cosim-plant`, also `cosim plant`): its command line, the stop handler,
//! the outputs of a run and, after it, its figures. The simulation itself is the
//! `cosim-plant` library; this crate holds what only a process needs (argument parsing,
//! signal handling, error reports, plotting).
#![warn(missing_docs)]

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use cosim_common::formats::config::RunConfig;
use cosim_common::physics::model::RobotModel;
use cosim_common::transport::args::TransportArgs;
use cosim_common::transport::{open_plant_link, PlantLink};
use cosim_common::wait::WaitStrategy;
use cosim_figures::{plot_latency, plot_run, FigureData, HistogramSeries};
use cosim_plant::out_dir::{self, OutDirClaim};
use cosim_plant::output::{read_log, Histogram, RunOutputs, RunReport, Summary, LOG_FILE};
use cosim_plant::realtime::run_realtime;
use cosim_plant::session::{run_lockstep, PlantSpec};

pub use cosim_plant::Mode;

/// Arguments of the plant process.
#[derive(Debug, Clone, clap::Args)]
pub struct PlantArgs {
    /// Run id shared with the controller (letters, digits, '-' and '_'; at most 64).
    #[arg(long = "run", visible_alias = "run-id", value_name = "ID")]
    pub run: String,
    /// Run configuration (TOML).
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// Directory for log.csv, summary.json and figure.png [default: out/RUN_ID].
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Label of the run in the summary and the figure title [default: the run id].
    #[arg(long, value_name = "TEXT")]
    pub label: Option<String>,
    /// Remove every actuator torque limit from the configuration (must match the controller).
    #[arg(long)]
    pub no_torque_limits: bool,
    /// lockstep (deterministic) or realtime (against the wall clock).
    #[arg(long, value_name = "MODE", default_value_t)]
    pub mode: Mode,
    /// How the plant waits for each command: spin, hybrid (spin, then block) or block.
    #[arg(long, value_name = "STRATEGY", default_value_t)]
    pub wait: WaitStrategy,
    /// The transport to the controller, and for Zenoh where it is.
    #[command(flatten)]
    pub link: TransportArgs,
    /// Replace the outputs of an earlier run in the output directory (refused otherwise).
    #[arg(long)]
    pub force: bool,
    /// Stop when the process with this pid is no longer the parent (set by the launcher, so
    /// that no plant outlives it).
    #[arg(long, value_name = "PID", hide = true)]
    pub exit_with_parent: Option<u32>,
    /// Show nothing on stderr while running: no progress bar (drawn on a terminal for runs
    /// longer than 2 s), no line about waiting for a controller.
    #[arg(long)]
    pub quiet: bool,
    /// Where the launcher placed the run's processes, as JSON, for `summary.json` (set by
    /// the launcher).
    #[arg(long, value_name = "JSON", hide = true)]
    pub placement: Option<String>,
}

impl PlantArgs {
    /// The output directory.
    pub fn out_dir(&self) -> PathBuf {
        self.out
            .clone()
            .unwrap_or_else(|| PathBuf::from("out").join(&self.run))
    }
}

/// Loads the configuration named by the arguments, with limits removed if asked.
pub fn load_config(path: &Path, no_torque_limits: bool) -> anyhow::Result<RunConfig> {
    let mut cfg = RunConfig::from_file(path)?;
    if no_torque_limits {
        cfg.remove_torque_limits();
    }
    Ok(cfg)
}

/// Runs a lockstep plant against `link`, writing the outputs to `out`; the outputs are
/// finished (log flushed, summary written) whether the run succeeds or fails. `quiet` shows
/// no progress on stderr.
pub fn run_with_outputs(
    run_id: &str,
    cfg: RunConfig,
    label: &str,
    out: &Path,
    replace: bool,
    quiet: bool,
    link: &mut dyn PlantLink,
) -> anyhow::Result<Summary> {
    let mut spec = PlantSpec::new(run_id, cfg);
    spec.quiet = quiet;
    let claim = claim_out(out, replace)?;
    with_outputs(&spec, label, &claim, |spec, outputs| {
        run_lockstep(spec, link, outputs).map(|_| ())
    })
}

/// Claims the output directory of a run (see [`cosim_plant::out_dir`]); done before any link opens,
/// so that a run whose outputs cannot be written never starts.
pub fn claim_out(out: &Path, replace: bool) -> anyhow::Result<OutDirClaim> {
    Ok(out_dir::claim(out, &out_dir::RUN_FILES, replace)?)
}

/// Creates the outputs in the claimed directory, runs `body`, finishes the outputs whatever
/// happened and draws the figures of what was recorded (a figure that cannot be drawn is a
/// warning).
fn with_outputs(
    spec: &PlantSpec,
    label: &str,
    claim: &OutDirClaim,
    body: impl FnOnce(&PlantSpec, &mut RunOutputs) -> Result<(), cosim_plant::PlantError>,
) -> anyhow::Result<Summary> {
    let out = claim.dir();
    let run_id = &spec.run_id;
    let model = spec.cfg.model()?;
    let mut outputs = RunOutputs::create(out, run_id, label, &model, spec.cfg.sim.dt)
        .with_context(|| format!("cannot create outputs in {}", out.display()))?;
    // Errors against what the run asked, not what its controller says it pursued.
    outputs.set_task_target(spec.cfg.task_target(&model)?);
    cosim_plant::output::write_model_file(out, &model, spec.cfg.dt_ns())
        .with_context(|| format!("cannot write the model description in {}", out.display()))?;
    if spec.cfg.output.mcap {
        let mcap = cosim_plant::output::McapLog::create(
            &out.join(cosim_plant::output::MCAP_FILE),
            run_id,
            label,
            &model,
            spec.cfg.dt_ns(),
            // The writing thread may use both of the pair's CPUs.
            spec.placement.as_ref().and_then(|p| {
                let cpus: Vec<usize> = p.plant_cpu.into_iter().chain(p.controller_cpu).collect();
                (!cpus.is_empty()).then_some(cpus)
            }),
        )
        .with_context(|| {
            format!(
                "cannot create {} in {}",
                cosim_plant::output::MCAP_FILE,
                out.display()
            )
        })?;
        outputs.add(mcap);
    }
    outputs.set_controller_params(
        serde_json::to_value(spec.cfg.controller.table())
            .context("the [controller] table as JSON")?,
    );
    outputs.set_placement(spec.placement.clone());
    outputs.set_progress(cosim_plant::output::progress::Progress::new(
        run_id,
        spec.cfg.steps(),
        "cosim plant",
        spec.quiet,
    ));
    let start = Instant::now();
    let result = body(spec, &mut outputs);
    let wall = start.elapsed().as_secs_f64();
    let error = result.as_ref().err().map(|e| match e {
        // Transport errors already name the run.
        cosim_plant::PlantError::Transport { .. } => e.to_string(),
        _ => format!("run {run_id}: {e}"),
    });
    let report = outputs
        .finish(error.clone(), wall)
        .with_context(|| format!("cannot write outputs in {}", out.display()))?;
    for e in write_figures(out, label, &model, &report) {
        eprintln!("cosim-plant: warning: figure not written: {e}");
    }
    if spec.cfg.output.animation && report.summary.steps > 0 {
        let gif = out.join(ANIMATION_FILE);
        if !spec.quiet {
            // Drawing the frames takes a while; say what the process is doing meanwhile.
            eprintln!("cosim plant: run {run_id}: drawing {}", gif.display());
        }
        if let Err(e) = animation_from_log(&out.join(LOG_FILE), label, &model)
            .and_then(|a| cosim_figures::animate_arm(&gif, &a).map_err(|e| e.to_string()))
        {
            eprintln!("cosim-plant: warning: {ANIMATION_FILE} not written: {e}");
        }
    }
    match error {
        Some(e) => bail!("{e} (outputs up to the failure are in {})", out.display()),
        None => Ok(report.summary),
    }
}

/// Most samples per series in a run's figure; longer logs are decimated uniformly.
pub const FIGURE_POINTS: usize = 20_000;

/// Reads a `log.csv` back into the series of a figure titled `title` (at most
/// [`FIGURE_POINTS`] per series). `limits` are the actuator limits drawn in panel (a).
pub fn figure_data_from_log(
    path: &Path,
    title: &str,
    limits: &[Option<(f64, f64)>],
) -> Result<FigureData, String> {
    let s = read_log(path)?
        .figure_series(FIGURE_POINTS)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(FigureData {
        title: title.into(),
        tau_limits: (0..s.tau.len())
            .map(|i| limits.get(i).copied().flatten())
            .collect(),
        t: s.t,
        tau: s.tau,
        v: s.v,
        v_d: s.v_d,
        vnull: s.vnull,
        vnull_d: s.vnull_d,
    })
}

/// The animation of a run (`output.animation = true`).
pub const ANIMATION_FILE: &str = "arm.gif";

/// Frames per second of `arm.gif`.
pub const ANIMATION_FPS: u32 = 25;
/// Most frames of `arm.gif`; a longer run is shown faster than real time.
pub const ANIMATION_MAX_FRAMES: usize = 250;
/// Most path samples drawn per frame.
const ANIMATION_PATH_POINTS: usize = 2_000;

/// The arm animation of a run from its log: the joint origins and the tip by forward
/// kinematics of `model` at the logged joint angles, at [`ANIMATION_FPS`] frames per simulated
/// second (at most [`ANIMATION_MAX_FRAMES`], evenly spread), over the desired and actual tip
/// paths; saturated joints from the log's `saturated` mask.
pub fn animation_from_log(
    path: &Path,
    title: &str,
    model: &RobotModel,
) -> Result<cosim_figures::ArmAnimation, String> {
    use cosim_common::physics::dynamics::{forward_kinematics, RobotData};
    let log = read_log(path)?;
    let n = model.dof();
    let col = |name: &str| {
        log.column(name)
            .ok_or_else(|| format!("{}: no column {name}", path.display()))
    };
    let t_col = col("t")?;
    let q_cols: Vec<usize> = (1..=n)
        .map(|j| col(&format!("q{j}")))
        .collect::<Result<_, _>>()?;
    let task = log.count("p").min(3);
    let p_cols: Vec<usize> = (1..=task)
        .map(|i| col(&format!("p{i}")))
        .collect::<Result<_, _>>()?;
    let pd_cols: Vec<usize> = (1..=task)
        .map(|i| col(&format!("p_d{i}")))
        .collect::<Result<_, _>>()?;
    let sat_col = col("saturated")?;
    let rows = &log.rows;
    if rows.is_empty() {
        return Err(format!("{}: no step recorded", path.display()));
    }
    let cell = |r: &Vec<f64>, c: usize| r.get(c).copied().unwrap_or(f64::NAN);
    let point = |r: &Vec<f64>, cols: &[usize]| {
        let mut p = [0.0; 3];
        for (k, &c) in cols.iter().enumerate() {
            p[k] = cell(r, c);
        }
        p
    };
    let duration = cell(rows.last().unwrap_or(&rows[0]), t_col) - cell(&rows[0], t_col);
    let wanted =
        ((duration * f64::from(ANIMATION_FPS)).ceil() as usize + 1).clamp(1, ANIMATION_MAX_FRAMES);
    let mut data = RobotData::new(model);
    let mut q = nalgebra::DVector::zeros(n);
    let frames = (0..wanted)
        .map(|i| {
            let r = &rows[i * (rows.len() - 1) / (wanted - 1).max(1)];
            for (j, &c) in q_cols.iter().enumerate() {
                q[j] = cell(r, c);
            }
            forward_kinematics(model, &mut data, &q);
            cosim_figures::ArmFrame {
                t: cell(r, t_col),
                // The base frame is the world frame.
                base: [0.0; 3],
                points: data.origin.iter().map(|o| [o.x, o.y, o.z]).collect(),
                saturated: cell(r, sat_col) as u32,
            }
        })
        .collect();
    let stride = rows.len().div_ceil(ANIMATION_PATH_POINTS).max(1);
    let sampled = || rows.iter().step_by(stride);
    Ok(cosim_figures::ArmAnimation {
        title: title.into(),
        planar: model.task_dim() == 2,
        frames,
        desired: sampled().map(|r| point(r, &pd_cols)).collect(),
        actual: sampled().map(|r| point(r, &p_cols)).collect(),
        path_t: sampled().map(|r| cell(r, t_col)).collect(),
        frame_ms: 1000 / ANIMATION_FPS,
    })
}

/// The actuator torque limits of `model` as `(lower, upper)` per joint, N·m.
pub fn torque_limits(model: &RobotModel) -> Vec<Option<(f64, f64)>> {
    model
        .torque_limits()
        .iter()
        .map(|l| l.map(|l| (l.lower, l.upper)))
        .collect()
}

/// Draws `figure.png` from the log in `dir` and, for a real-time run, `latency.png` from its
/// timing histograms; returns why each figure that could not be drawn was not.
pub fn write_figures(
    dir: &Path,
    label: &str,
    model: &RobotModel,
    report: &RunReport,
) -> Vec<String> {
    let mut errors = Vec::new();
    if report.summary.steps == 0 {
        errors.push("no step recorded".to_string());
    } else if let Err(e) = figure_data_from_log(&dir.join(LOG_FILE), label, &torque_limits(model))
        .and_then(|fig| plot_run(&dir.join("figure.png"), &fig).map_err(|e| e.to_string()))
    {
        errors.push(e);
    }
    if let Some(t) = &report.timing {
        let (latency, lateness) = (t.latency.bins(), t.lateness.bins());
        let series = |name, h: &Histogram, bins| {
            let s = h.stats();
            HistogramSeries {
                name,
                bins,
                count: s.count,
                median: s.median,
                p99: s.p99,
                max: s.max,
            }
        };
        if let Err(e) = plot_latency(
            &dir.join("latency.png"),
            &format!("{label}: controller latency and step lateness"),
            &[
                series("controller latency", &t.latency, &latency),
                series("step lateness", &t.lateness, &lateness),
            ],
        ) {
            errors.push(e.to_string());
        }
    }
    errors
}

/// Runs the plant process: waits for the controller of run `--run` over `--transport`, steps the
/// dynamics with it (lockstep or real time) and writes the outputs.
pub fn main_with(args: &PlantArgs) -> anyhow::Result<Summary> {
    cosim_common::transport::install_stop_handler();
    let cfg = load_config(&args.config, args.no_torque_limits)?;
    if args.mode == Mode::Realtime && cfg.effects.is_active() {
        anyhow::bail!(
            "{}: [effects] delays and loses commands in lockstep only (in real time the bus \
             itself does): use --mode lockstep or remove the section",
            args.config.display()
        );
    }
    let label = args.label.clone().unwrap_or_else(|| args.run.clone());
    let mut spec = PlantSpec::new(&args.run, cfg);
    spec.parent = args.exit_with_parent;
    spec.quiet = args.quiet;
    spec.placement = args
        .placement
        .as_deref()
        .map(serde_json::from_str)
        .transpose()
        .context("--placement: not a placement (JSON)")?;
    let run_id = args.run.clone();
    // The outputs first: a run whose outputs cannot be written never opens its link.
    let claim = claim_out(&args.out_dir(), args.force)
        .with_context(|| format!("plant of run {}", args.run))?;
    let options = args
        .link
        .link_options(args.wait)
        .map_err(anyhow::Error::msg)?;
    let open = || open_plant_link(args.link.transport, &run_id, &options);
    match args.mode {
        Mode::Lockstep => {
            let mut link = open().with_context(|| format!("plant of run {}", args.run))?;
            with_outputs(&spec, &label, &claim, |spec, outputs| {
                run_lockstep(spec, link.as_mut(), outputs).map(|_| ())
            })
        }
        Mode::Realtime => {
            let mut open = open;
            with_outputs(&spec, &label, &claim, |spec, outputs| {
                run_realtime(spec, &mut open, outputs).map(|_| ())
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cosim_plant::output::{Recorder, StepRecord, Timing};

    fn temp_dir(name: &str) -> PathBuf {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        let dir = std::env::temp_dir().join(format!(
            "cosim-plant-cli-{}-{nanos}-{name}",
            std::process::id()
        ));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// A finished run's log becomes its figure data (with the model's torque limits), and a
    /// timed run also gets its latency figure.
    #[test]
    fn a_finished_run_gets_its_figures_from_its_own_files() {
        let dir = temp_dir("figures");
        let model = RobotModel::paper_3r();
        let mut out = RunOutputs::create(&dir, "r", "r", &model, 1e-3).unwrap();
        for k in 0..50u64 {
            let mut rec = StepRecord::new(3, 2, 1);
            rec.step = k;
            rec.t = k as f64 * 1e-3;
            rec.tau[0] = k as f64;
            rec.v[1] = 0.5;
            out.record(&rec, true).unwrap();
            out.timing(&Timing {
                step: k,
                lateness: 1e-6,
                latency: 1e-4,
                busy: 2e-4,
            })
            .unwrap();
        }
        let report = out.finish(None, 0.1).unwrap();
        let fig =
            figure_data_from_log(&dir.join(LOG_FILE), "title", &torque_limits(&model)).unwrap();
        assert_eq!(fig.title, "title");
        assert_eq!(fig.t.len(), 50);
        assert_eq!(fig.tau[0][49], 49.0);
        assert_eq!(fig.v[1], vec![0.5; 50]);
        assert_eq!(fig.tau_limits, [Some((-200.0, 200.0)), None, None]);
        assert_eq!(
            write_figures(&dir, "r", &model, &report),
            Vec::<String>::new()
        );
        assert!(dir.join("figure.png").exists() && dir.join("latency.png").exists());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_run_without_steps_explains_why_it_has_no_figure() {
        let dir = temp_dir("no-steps");
        let model = RobotModel::paper_3r();
        let report = RunOutputs::create(&dir, "r", "r", &model, 1e-3)
            .unwrap()
            .finish(None, 0.0)
            .unwrap();
        assert_eq!(
            write_figures(&dir, "r", &model, &report),
            ["no step recorded"]
        );
        assert!(!dir.join("figure.png").exists());
        std::fs::remove_dir_all(&dir).ok();
    }
}
