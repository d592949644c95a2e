//! Command-line interface of `cosim`: parses the arguments and turns them into the plain
//! types of [`crate::supervisor`], [`crate::paper`] and [`cosim_bench`]; it runs nothing
//! itself.
//!
//! One file for every subcommand's arguments, though it is long (about 600 lines of clap
//! structures and their `resolve`, 400 of tests): the flags several commands share (`--set`,
//! `--transport`, `--cpus`, `--out`, `--force`) are defined and resolved the same way side by
//! side, and the help texts the docs are checked against (launch/tests/docs_commands.rs) read
//! as one.

use std::path::PathBuf;

use std::time::Duration;

use anyhow::{bail, Context};
use clap::{Parser, Subcommand};
use cosim_bench::{BenchOptions, ChildCommand, Pinning, Section};
use cosim_common::placement::CpuRequest;
use cosim_common::transport::validate_run_id;
use cosim_common::wait::WaitStrategy;

use crate::paper::PaperOptions;
use crate::supervisor::{fresh_run_id, ControllerChoice, Mode, RunSpec, RunTransport};

/// Co-simulation of robot manipulators: a plant process integrates the dynamics, a controller
/// process computes joint torques, exchanging state and torque over iceoryx2 shared memory in
/// deterministic lockstep.
#[derive(Debug, Parser)]
#[command(name = "cosim", version, propagate_version = true)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub cmd: Cmd,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Cmd {
    /// Reproduce the paper's Figures 1-3: runs the nolimit (clip without torque limits), clip
    /// and reconstruct scenarios
    /// (plant and controller as two processes each) and writes logs, summaries, figures and a
    /// comparison table.
    Paper(PaperArgs),
    /// One run from a TOML configuration.
    Run(RunArgs),
    /// Benchmarks of whole lockstep runs: in-process vs two processes, waiting strategies,
    /// scaling with the number of joints.
    Bench(BenchArgs),
    /// Checks of a controller: `determinism` runs a configuration several times and compares
    /// the logs.
    Check(CheckArgs),
    /// Feed a recorded run to another controller and report where it departs: open loop (the
    /// recorded states, no plant; commands compared) or closed loop (the configuration run
    /// again; joint angles compared).
    Replay(ReplayArgs),
    /// Run a family of variations of one configuration (a grid of configuration keys, named
    /// cases, several controllers), one pair per CPU at a time, each in its own directory;
    /// resumable; writes a table (CSV, Markdown) and figures of the metrics against the
    /// varied parameters. See docs/sweeps.md.
    Sweep(SweepArgs),
    /// Several controllers on one configuration, side by side: a table (errors, saturation,
    /// steps not held, steps commanded outside the limits) and comparison.png. A sweep over
    /// the controllers, resumable like one. See docs/allocation.md.
    Compare(CompareArgs),
    /// Start a controller of your own: `cosim new controller NAME` writes a Rust crate with a
    /// model-based law to edit, which builds against this cosim checkout and reuses what its
    /// build compiled. See docs/controllers.md.
    New(NewArgs),
    /// Print the robot model of a configuration as JSON (model.json: joints, bodies, limits,
    /// gravity, task, dt and the identity both sides compare; docs/protocol.md, section 3.1).
    Model(ModelArgs),
    /// The plant process alone, to start by hand (as `cosim-plant`); `cosim run` starts it
    /// for you.
    Plant(cosim_plant_cli::PlantArgs),
    /// A controller process alone, to start by hand (as `cosim-controller`); `cosim run`
    /// starts it for you.
    Controller(cosim_controller::cli::ControllerArgs),
}

/// The current time in UTC as `YYYYMMDD-HHMMSS`, for default directory names.
fn utc_stamp() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    utc_stamp_of(secs)
}

/// [`utc_stamp`] of `secs` seconds since 1970-01-01 (the civil calendar from the day count,
/// H. Hinnant's algorithm).
fn utc_stamp_of(secs: u64) -> String {
    let (days, rem) = ((secs / 86_400) as i64, secs % 86_400);
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}{month:02}{day:02}-{:02}{:02}{:02}",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

/// `--controller NAME` or `--controller-cmd COMMAND`, for every command that runs one.
#[derive(Debug, Clone, clap::Args)]
pub struct ControllerSelection {
    /// Controller (see `cosim controller --list`).
    #[arg(long, value_name = "NAME", default_value = "reconstruct", help = cosim_controller::cli::controller_help())]
    pub controller: String,
    /// A controller program of your own instead of a built-in one: its command line, split
    /// as a shell splits words; the launcher appends `--run ID --config FILE` (and
    /// `--no-torque-limits`, `--wait`, `--transport`). See docs/controllers.md.
    #[arg(long, value_name = "COMMAND", conflicts_with = "controller")]
    pub controller_cmd: Option<String>,
}

impl ControllerSelection {
    /// The controller chosen: the built-in name checked, or the command split.
    pub fn choice(&self) -> anyhow::Result<ControllerChoice> {
        Ok(match &self.controller_cmd {
            None => ControllerChoice::Builtin(cosim_controller::cli::parse_kind(&self.controller)?),
            Some(cmd) => ControllerChoice::Command(split_command(cmd)?),
        })
    }
}

/// Arguments of `cosim new`.
#[derive(Debug, Clone, clap::Args)]
pub struct NewArgs {
    /// What to write.
    #[command(subcommand)]
    pub what: NewCmd,
}

/// What `cosim new` writes.
#[derive(Debug, Clone, Subcommand)]
pub enum NewCmd {
    /// A crate for a controller of your own (Cargo.toml, Cargo.lock, .cargo/config.toml,
    /// src/main.rs): computed-torque joint control to replace with your law, depending on the
    /// cosim crates of a checkout by path and building into its target directory, so that
    /// only the cosim crates and yours are compiled. Prints the commands to build and run it.
    Controller(NewControllerArgs),
}

/// Arguments of `cosim new controller`.
#[derive(Debug, Clone, clap::Args)]
pub struct NewControllerArgs {
    /// The crate's name, also its binary's and its parameter table's
    /// (`[controller.NAME]`): lower-case letters, digits, '-' and '_'.
    #[arg(value_name = "NAME")]
    pub name: String,
    /// The crate's directory, which must not exist [default: ./NAME].
    #[arg(long, value_name = "DIR")]
    pub dir: Option<PathBuf>,
    /// The cosim checkout to build against [default: the one this cosim was built from].
    #[arg(long, value_name = "PATH")]
    pub cosim: Option<PathBuf>,
}

impl NewControllerArgs {
    /// The options of [`crate::new::new_controller`]: the default directory and checkout
    /// filled in.
    pub fn options(&self) -> anyhow::Result<crate::new::NewControllerOptions> {
        Ok(crate::new::NewControllerOptions {
            name: self.name.clone(),
            dir: self
                .dir
                .clone()
                .unwrap_or_else(|| PathBuf::from(&self.name)),
            cosim: match &self.cosim {
                Some(p) => p.clone(),
                None => crate::new::default_checkout()?,
            },
        })
    }
}

/// Arguments of `cosim check`.
#[derive(Debug, Clone, clap::Args)]
pub struct CheckArgs {
    /// What to check.
    #[command(subcommand)]
    pub what: CheckCmd,
}

/// The checks.
#[derive(Debug, Clone, Subcommand)]
pub enum CheckCmd {
    /// Run one configuration with one controller N times over two processes (and once in one
    /// process for a built-in controller) and compare the logs: "identical" with their SHA-1,
    /// or the first step and column that differ with both values. Exit status 0 when
    /// identical, 1 otherwise.
    Determinism(DeterminismArgs),
}

/// Arguments of `cosim check determinism`.
#[derive(Debug, Clone, clap::Args)]
pub struct DeterminismArgs {
    /// Run configuration (TOML).
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// The controller.
    #[command(flatten)]
    pub controller: ControllerSelection,
    /// Runs over two processes.
    #[arg(long, value_name = "N", default_value_t = 3)]
    pub runs: u32,
    /// Remove every actuator torque limit.
    #[arg(long)]
    pub no_torque_limits: bool,
    /// Directory of the runs' outputs [default: out/check-CONFIG-YYYYMMDD-HHMMSS, in UTC].
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Replace the outputs of an earlier check in the output directory.
    #[arg(long)]
    pub force: bool,
    /// Configuration keys set for this invocation.
    #[command(flatten)]
    pub settings: Settings,
}

impl DeterminismArgs {
    /// The options of [`crate::check::check_determinism`].
    pub fn options(&self) -> anyhow::Result<crate::check::DeterminismOptions> {
        Ok(crate::check::DeterminismOptions {
            config: self.config.clone(),
            controller: self.controller.choice()?,
            runs: self.runs,
            no_torque_limits: self.no_torque_limits,
            out: self.out.clone().unwrap_or_else(|| {
                let stem = self
                    .config
                    .file_stem()
                    .map_or_else(|| "config".into(), |s| s.to_string_lossy().into_owned());
                PathBuf::from("out").join(format!("check-{stem}-{}", utc_stamp()))
            }),
            force: self.force,
        })
    }
}

/// Arguments of `cosim replay`.
#[derive(Debug, Clone, clap::Args)]
pub struct ReplayArgs {
    /// The recorded run's output directory (with its log.csv and model.json).
    #[arg(long, value_name = "DIR")]
    pub recording: PathBuf,
    /// The configuration the recording ran (the substitute reads its parameters there).
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// The substitute controller.
    #[command(flatten)]
    pub controller: ControllerSelection,
    /// Re-run the configuration with the substitute (closed loop) and compare the joint
    /// angles, instead of feeding it the recorded states (open loop) and comparing commands.
    #[arg(long)]
    pub closed_loop: bool,
    /// Largest difference that counts as none; 0 compares bit for bit.
    #[arg(long, value_name = "X", default_value_t = 0.0)]
    pub tolerance: f64,
    /// The recording was made with --no-torque-limits.
    #[arg(long)]
    pub no_torque_limits: bool,
    /// Where replay.csv, replay.png (and, closed loop, the new run) go [default: RECORDING/replay].
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Replace an earlier replay's outputs there.
    #[arg(long)]
    pub force: bool,
}

impl ReplayArgs {
    /// The options of [`crate::replay::run_replay`].
    pub fn options(&self) -> anyhow::Result<crate::replay::ReplayOptions> {
        Ok(crate::replay::ReplayOptions {
            recording: self.recording.clone(),
            config: self.config.clone(),
            controller: self.controller.choice()?,
            no_torque_limits: self.no_torque_limits,
            closed_loop: self.closed_loop,
            tolerance: self.tolerance,
            out: self
                .out
                .clone()
                .unwrap_or_else(|| self.recording.join("replay")),
            force: self.force,
        })
    }
}

/// Arguments of `cosim sweep`.
#[derive(Debug, Clone, clap::Args)]
pub struct SweepArgs {
    /// The sweep file (TOML; see docs/sweeps.md). Without it, --config and --vary say what
    /// to sweep.
    #[arg(value_name = "SWEEP")]
    pub file: Option<PathBuf>,
    /// The base configuration (instead of the file's `config`).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// A further axis of the grid: a configuration key and a TOML array of its values, e.g.
    /// `controller.kappa=[10.0, 30.0, 100.0]` or `robot.link[0].torque_limit=[[-150.0,
    /// 150.0], [-250.0, 250.0]]`. Repeatable.
    #[arg(long, value_name = "KEY=VALUES")]
    pub vary: Vec<String>,
    /// The built-in controllers, comma-separated (instead of the file's); `''` for none, so
    /// that only the --controller-cmd programs run.
    #[arg(long, value_name = "LIST", value_delimiter = ',')]
    pub controllers: Option<Vec<String>>,
    /// A controller program of your own, as NAME=COMMAND (the command as for `cosim run
    /// --controller-cmd`). Repeatable. Added to the controllers the file or --controllers
    /// names; where neither names any, it replaces the default `reconstruct`.
    #[arg(long, value_name = "NAME=COMMAND")]
    pub controller_cmd: Vec<String>,
    /// The summary.json fields to tabulate and plot, comma-separated, e.g.
    /// `velocity_error.rms,saturated_fraction` (an array counts as its largest element).
    #[arg(long, value_name = "LIST", value_delimiter = ',')]
    pub metrics: Option<Vec<String>>,
    /// Output directory [default: the file's `out`, else out/STEM for a file whose name
    /// starts with "sweep", out/sweep-STEM for another, out/vary-STEM of the configuration
    /// for a sweep made with --config and --vary].
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Runs at a time [default: the file's `parallel`, else one per CPU].
    #[arg(long, value_name = "N")]
    pub parallel: Option<usize>,
    /// Transport of every run: ipc (two processes), a transport's name, or in-process.
    #[arg(long, value_name = "NAME", default_value = "ipc")]
    pub transport: RunTransport,
    /// How each pair's processes wait for each other [default: block with one CPU per pair
    /// when more than one run goes at a time, else chosen with the CPUs as by `cosim run`].
    #[arg(long, value_name = "STRATEGY")]
    pub wait: Option<WaitStrategy>,
    /// Run every run again, also those done by an earlier invocation.
    #[arg(long)]
    pub redo: bool,
    /// No progress on stderr.
    #[arg(long)]
    pub quiet: bool,
}

impl SweepArgs {
    /// The options of [`crate::sweep::run_sweep`]: the file read (or a sweep made from the
    /// command line) with the command line's additions, checked.
    pub fn options(&self) -> anyhow::Result<crate::sweep::SweepOptions> {
        use cosim_common::formats::sweep::{Axis, SweepController, SweepFile};
        let mut sweep = match (&self.file, &self.config) {
            (Some(f), _) => SweepFile::from_file(f)?,
            (None, Some(c)) => SweepFile::from_toml_str(
                &format!("config = {:?}", c.display().to_string()),
                std::path::Path::new("command line"),
            )?,
            (None, None) => bail!("give a sweep file, or --config and --vary"),
        };
        if let (Some(_), Some(c)) = (&self.file, &self.config) {
            sweep.config = c.clone();
        }
        for v in &self.vary {
            let (key, values) = v.split_once('=').with_context(|| {
                format!("--vary {v:?}: write KEY=VALUES, e.g. controller.kappa=[10.0, 30.0]")
            })?;
            let table: toml::Table =
                toml::from_str(&format!("values = {values}")).map_err(|e| {
                    anyhow::anyhow!(
                        "--vary {v:?}: the values are not TOML: {}",
                        e.to_string().trim_end()
                    )
                })?;
            let Some(toml::Value::Array(values)) = table.get("values").cloned() else {
                bail!("--vary {v:?}: the values are a TOML array, e.g. [1.0, 2.0]");
            };
            sweep.vary.push(Axis {
                key: key.trim().to_string(),
                name: None,
                values,
            });
        }
        if let Some(names) = &self.controllers {
            // `--controllers ''` names none: only the commands below run.
            sweep.controllers = names
                .iter()
                .filter(|n| !n.trim().is_empty())
                .map(|n| SweepController::Builtin(n.trim().to_string()))
                .collect();
        } else if !sweep.controllers_given && !self.controller_cmd.is_empty() {
            // A controller of one's own is what the user came to sweep, not the default law.
            sweep.controllers.clear();
        }
        for c in &self.controller_cmd {
            let (name, command) = c
                .split_once('=')
                .with_context(|| format!("--controller-cmd {c:?}: write NAME=COMMAND"))?;
            sweep.controllers.push(SweepController::Command {
                name: name.trim().to_string(),
                command: command.to_string(),
            });
        }
        if let Some(m) = &self.metrics {
            sweep.metrics = Some(m.iter().map(|s| s.trim().to_string()).collect());
        }
        sweep.check()?;
        let stem = self
            .file
            .as_ref()
            .unwrap_or(&sweep.config)
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "sweep".into());
        // A sweep file's directory is named after it (once "sweep", not "sweep-sweep-…"); a
        // sweep made on the command line after its configuration, as a variation of it.
        let default_out = match &self.file {
            Some(_) if stem.starts_with("sweep") => stem,
            Some(_) => format!("sweep-{stem}"),
            None => format!("vary-{stem}"),
        };
        let out = self
            .out
            .clone()
            .or_else(|| sweep.out.clone())
            .unwrap_or_else(|| PathBuf::from("out").join(default_out));
        let parallel = self
            .parallel
            .or(sweep.parallel)
            .unwrap_or_else(crate::sweep::default_parallel);
        if parallel == 0 {
            bail!("--parallel must be ≥ 1");
        }
        Ok(crate::sweep::SweepOptions {
            sweep,
            out,
            parallel,
            transport: self.transport,
            wait: self.wait,
            redo: self.redo,
            quiet: self.quiet,
        })
    }
}

/// Arguments of `cosim compare`.
#[derive(Debug, Clone, clap::Args)]
pub struct CompareArgs {
    /// Run configuration (TOML).
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// The built-in controllers to compare, comma-separated.
    #[arg(
        long,
        value_name = "LIST",
        value_delimiter = ',',
        default_value = "clip,reconstruct,sns,qp"
    )]
    pub controllers: Vec<String>,
    /// A controller program of your own, as NAME=COMMAND. Repeatable; added to the list.
    #[arg(long, value_name = "NAME=COMMAND")]
    pub controller_cmd: Vec<String>,
    /// Output directory [default: out/compare-STEM].
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Runs at a time [default: one per CPU].
    #[arg(long, value_name = "N")]
    pub parallel: Option<usize>,
    /// Transport of every run: ipc (two processes), a transport's name, or in-process.
    #[arg(long, value_name = "NAME", default_value = "ipc")]
    pub transport: RunTransport,
    /// Run every controller again, also those done by an earlier invocation.
    #[arg(long)]
    pub redo: bool,
    /// No progress on stderr.
    #[arg(long)]
    pub quiet: bool,
    /// Configuration keys set for this invocation.
    #[command(flatten)]
    pub settings: Settings,
}

impl CompareArgs {
    /// The options of [`crate::compare::run_compare`].
    pub fn options(&self) -> anyhow::Result<crate::compare::CompareOptions> {
        use cosim_common::formats::sweep::SweepController;
        let mut controllers: Vec<SweepController> = self
            .controllers
            .iter()
            .filter(|n| !n.trim().is_empty())
            .map(|n| SweepController::Builtin(n.trim().to_string()))
            .collect();
        for c in &self.controller_cmd {
            let (name, command) = c
                .split_once('=')
                .with_context(|| format!("--controller-cmd {c:?}: write NAME=COMMAND"))?;
            controllers.push(SweepController::Command {
                name: name.trim().to_string(),
                command: command.to_string(),
            });
        }
        let stem = self
            .config
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "config".into());
        let parallel = self.parallel.unwrap_or_else(crate::sweep::default_parallel);
        if parallel == 0 {
            bail!("--parallel must be ≥ 1");
        }
        Ok(crate::compare::CompareOptions {
            config: self.config.clone(),
            controllers,
            out: self
                .out
                .clone()
                .unwrap_or_else(|| PathBuf::from("out").join(format!("compare-{stem}"))),
            parallel,
            transport: self.transport,
            redo: self.redo,
            quiet: self.quiet,
        })
    }
}

/// Arguments of `cosim model`.
#[derive(Debug, Clone, clap::Args)]
pub struct ModelArgs {
    /// Run configuration (TOML).
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// The model with every actuator torque limit removed (as `cosim run --no-torque-limits`).
    #[arg(long)]
    pub no_torque_limits: bool,
}

/// Arguments of `cosim paper`.
#[derive(Debug, Clone, clap::Args)]
pub struct PaperArgs {
    /// Output directory.
    #[arg(long, value_name = "DIR", default_value = "out/paper")]
    pub out: PathBuf,
    /// Configuration to use instead of the built-in copy of configs/paper.toml.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Transport of the three runs: ipc (two processes over the default transport), a
    /// transport's name, or in-process.
    #[arg(long, value_name = "NAME", default_value = "ipc")]
    pub transport: RunTransport,
    /// Also run a controller program of your own, as a fourth scenario `own` under the
    /// configuration's torque limits, compared with the paper's in the table and the figure
    /// (the command as for `cosim run --controller-cmd`).
    #[arg(long, value_name = "COMMAND")]
    pub controller_cmd: Option<String>,
    /// Also write each scenario's arm.gif: the arm moving over its desired and actual tip
    /// paths (`output.animation = true`; a few seconds more per scenario).
    #[arg(long)]
    pub animate: bool,
    /// Replace the outputs of an earlier `cosim paper` in the output directory (refused
    /// otherwise).
    #[arg(long)]
    pub force: bool,
    /// Configuration keys set for this invocation.
    #[command(flatten)]
    pub settings: Settings,
    /// Also write each scenario's log.mcap (as `output.mcap = true`).
    #[arg(long)]
    pub mcap: bool,
}

/// A `--controller-cmd` split as a shell splits words (quotes, backslashes), not empty.
fn split_command(cmd: &str) -> anyhow::Result<Vec<String>> {
    crate::supervisor::split_command("--controller-cmd", cmd)
}

/// Arguments of `cosim run`.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// Run configuration (TOML); see configs/paper.toml for every field.
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// The controller.
    #[command(flatten)]
    pub controller: ControllerSelection,
    /// Output directory [default: out/RUN_ID].
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Transport between plant and controller: ipc (two processes over the default
    /// transport), a transport's name, or in-process (one process).
    #[arg(long, value_name = "NAME", default_value = "ipc")]
    pub transport: RunTransport,
    /// Run id naming the iceoryx2 services [default: generated, unique per invocation].
    #[arg(long = "run-id", visible_alias = "run", value_name = "ID")]
    pub run_id: Option<String>,
    /// Remove every actuator torque limit (the paper's Fig. 1 setting).
    #[arg(long)]
    pub no_torque_limits: bool,
    /// Lockstep (deterministic) or real time against the wall clock (two processes only).
    #[arg(long, value_name = "MODE", default_value_t)]
    pub mode: Mode,
    /// How both processes wait for each other: spin, hybrid (spin, then block) or block
    /// [default: chosen with the CPUs, see --cpus].
    #[arg(long, value_name = "STRATEGY")]
    pub wait: Option<WaitStrategy>,
    /// CPUs of the two processes: auto (two free CPUs: one each, waiting hybrid; one: both on
    /// it, blocking; CPUs held by other runs are avoided), none (not pinned), A (both on CPU
    /// A) or A,B (plant on A, controller on B). See docs/performance.md.
    #[arg(long, value_name = "CPUS", default_value = "auto")]
    pub cpus: CpuRequest,
    /// Show nothing while the run goes: no progress bar (drawn on a terminal for runs longer
    /// than 2 s), no line about waiting for the controller.
    #[arg(long)]
    pub quiet: bool,
    /// Replace the outputs of an earlier run in the output directory (refused otherwise).
    #[arg(long)]
    pub force: bool,
    /// Configuration keys set for this invocation.
    #[command(flatten)]
    pub settings: Settings,
    /// Also write log.mcap, for Foxglove and PlotJuggler (as `output.mcap = true`).
    #[arg(long)]
    pub mcap: bool,
    /// Also write arm.gif, the arm moving (as `output.animation = true`).
    #[arg(long)]
    pub animate: bool,
}

/// `--set KEY=VALUE`, for every command that runs a configuration.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct Settings {
    /// Set a configuration key for this invocation, in the sweep's key syntax, e.g.
    /// `--set sim.duration=1.0 --set controller.kappa=20.0` or `--set
    /// 'robot.link[0].torque_limit=[-150.0, 150.0]'` (a value is TOML; a plain word is a
    /// string). Repeatable. The configuration used is written to the output directory as
    /// config.toml, with a relative urdf path made absolute.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

impl RunArgs {
    /// The `--set` settings with the output switches (`--mcap`, `--animate`) among them.
    pub fn settings(&self) -> Vec<String> {
        let mut all = self.settings.set.clone();
        if self.mcap {
            all.push("output.mcap=true".into());
        }
        if self.animate {
            all.push("output.animation=true".into());
        }
        all
    }
}

impl PaperArgs {
    /// The options of [`crate::paper::run_paper`] (the controller command split).
    pub fn options(&self) -> anyhow::Result<PaperOptions> {
        Ok(PaperOptions {
            out: self.out.clone(),
            config: self.config.clone(),
            transport: self.transport,
            controller_cmd: self
                .controller_cmd
                .as_deref()
                .map(split_command)
                .transpose()?,
            animate: self.animate,
            force: self.force,
            settings: {
                let mut all = self.settings.set.clone();
                if self.mcap {
                    all.push("output.mcap=true".into());
                }
                all
            },
        })
    }
}

impl RunArgs {
    /// The run these arguments describe: the controller name checked, the run id generated
    /// (or the given one checked) and the output directory defaulted.
    pub fn resolve(&self) -> anyhow::Result<RunSpec> {
        let controller = self.controller.choice()?;
        let label = format!("{} ({})", controller.describe(), self.config.display());
        let run_id = self.run_id.clone().unwrap_or_else(|| fresh_run_id("run"));
        validate_run_id(&run_id)?;
        let out = self
            .out
            .clone()
            .unwrap_or_else(|| PathBuf::from("out").join(&run_id));
        Ok(RunSpec {
            run_id,
            config: self.config.clone(),
            controller,
            out,
            label,
            no_torque_limits: self.no_torque_limits,
            transport: self.transport,
            mode: self.mode,
            wait: self.wait,
            cpus: self.cpus.clone(),
            quiet: self.quiet,
            force: self.force,
        })
    }
}

/// Arguments of `cosim bench`.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {
    /// Configuration of the lockstep runs [default: the built-in configs/paper.toml].
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Controller of the lockstep runs.
    #[arg(long, value_name = "NAME", default_value = "reconstruct")]
    pub controller: String,
    /// Rounds: each round runs every lockstep row once (a whole run of the configuration, every
    /// step timed) and every ping-pong row for 1/N of its round trips.
    #[arg(long, value_name = "N", default_value_t = 5)]
    pub reps: u32,
    /// Waiting strategies of the two-process rows (comma-separated: spin, hybrid, block).
    #[arg(
        long,
        value_name = "LIST",
        value_delimiter = ',',
        default_value = "spin,hybrid,block"
    )]
    pub wait: Vec<WaitStrategy>,
    /// Pinning of the multi-process rows of the lockstep, breakdown and ping-pong sections:
    /// off, on (plant on the first CPU this process may use, controller on the second; needs
    /// two CPUs, otherwise off) or both, one row each.
    #[arg(long, value_name = "WHICH", default_value = "both")]
    pub pin: Pinning,
    /// Sections to run (comma-separated): lockstep, lockstep-log (the same with `log.csv`
    /// written), defaults (the placement `cosim run` chooses, and --wait block on one CPU),
    /// many (many pairs, at most one per CPU at a time and all at once), breakdown (where a
    /// step's time goes), pingpong (the transport alone), steps (per-step work), scaling (with
    /// the number of joints), paper (`cosim paper` end to end).
    #[arg(
        long,
        value_name = "LIST",
        value_delimiter = ',',
        default_value = "lockstep,lockstep-log,defaults,many,breakdown,pingpong,steps,scaling,paper"
    )]
    pub only: Vec<Section>,
    /// Round trips per ping-pong row (over all rounds).
    #[arg(long, value_name = "N", default_value_t = 20_000)]
    pub pingpong_trips: u64,
    /// Runs of `cosim paper` in the paper section.
    #[arg(long, value_name = "N", default_value_t = 3)]
    pub paper_reps: u32,
    /// Time spent measuring each function of the steps and scaling sections, s (0.01 to 10).
    #[arg(long, value_name = "S", default_value_t = 0.2)]
    pub fn_time: f64,
    /// Write the results as JSON to this file.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Write the Markdown tables to this file (they are printed either way).
    #[arg(long, value_name = "FILE")]
    pub markdown: Option<PathBuf>,
    /// Scratch directory (configuration copy, child results, `cosim paper` outputs)
    /// [default: a fresh directory under the system's temp dir, removed at the end].
    #[arg(long, value_name = "DIR")]
    pub work_dir: Option<PathBuf>,
    /// Internal: run as a measured child of `cosim bench`, doing the work this JSON spec
    /// describes.
    #[arg(long, value_name = "SPEC", hide = true)]
    pub child: Option<String>,
}

/// The arguments that start a child of `cosim bench` after the executable.
pub const BENCH_CHILD_ARGS: [&str; 2] = ["bench", "--child"];

impl BenchArgs {
    /// The options of [`cosim_bench::run`]: the controller name and `--fn-time` checked, the
    /// children started as `cosim bench --child SPEC` from this executable.
    pub fn options(&self) -> anyhow::Result<BenchOptions> {
        let controller = cosim_controller::cli::parse_kind(&self.controller)?;
        if !(self.fn_time.is_finite() && self.fn_time > 0.0) {
            bail!(
                "--fn-time {}: need a positive number of seconds",
                self.fn_time
            );
        }
        let fn_time =
            Duration::from_secs_f64(self.fn_time.min(cosim_bench::MAX_FN_TIME.as_secs_f64()));
        Ok(BenchOptions {
            config: self.config.clone(),
            controller,
            reps: self.reps,
            wait: self.wait.clone(),
            pin: self.pin,
            only: self.only.clone(),
            pingpong_trips: self.pingpong_trips,
            paper_reps: self.paper_reps,
            fn_time,
            work_dir: self.work_dir.clone(),
            command: std::env::args().collect::<Vec<_>>().join(" "),
            child: ChildCommand {
                exe: std::env::current_exe().context("cannot locate the cosim executable")?,
                args: BENCH_CHILD_ARGS.map(String::from).to_vec(),
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_utc_stamp_is_the_calendar_date_and_time_of_its_second() {
        assert_eq!(utc_stamp_of(0), "19700101-000000");
        // 2000-02-29 (a leap day of a century leap year) 23:59:59.
        assert_eq!(utc_stamp_of(951_868_799), "20000229-235959");
        // 2026-12-24 15:16:43.
        assert_eq!(utc_stamp_of(1_798_125_403), "20261224-151643");
    }

    fn parse(args: &[&str]) -> Result<Cmd, clap::Error> {
        Cli::try_parse_from(std::iter::once("cosim").chain(args.iter().copied())).map(|c| c.cmd)
    }

    #[test]
    fn every_command_takes_the_run_id_as_run_id_and_as_run() {
        for flag in ["--run", "--run-id"] {
            let Cmd::Plant(p) =
                parse(&["plant", flag, "r1", "--config", "c.toml", "--out", "o"]).unwrap()
            else {
                panic!("not the plant command")
            };
            assert_eq!(p.run, "r1", "{flag}");
            let Cmd::Controller(c) =
                parse(&["controller", flag, "r2", "--config", "c.toml"]).unwrap()
            else {
                panic!("not the controller command")
            };
            assert_eq!(c.process.run.as_deref(), Some("r2"), "{flag}");
            let Cmd::Run(r) = parse(&["run", flag, "r3", "--config", "c.toml"]).unwrap() else {
                panic!("not the run command")
            };
            assert_eq!(r.run_id.as_deref(), Some("r3"), "{flag}");
        }
    }

    #[test]
    fn bench_arguments_resolve_into_harness_options() {
        let Cmd::Bench(b) = parse(&[
            "bench",
            "--wait",
            "spin,block",
            "--only",
            "lockstep,paper",
            "--pin",
            "off",
            "--fn-time",
            "0.05",
            "--controller",
            "clip",
        ])
        .unwrap() else {
            panic!("not the bench command")
        };
        let o = b.options().unwrap();
        assert_eq!(o.wait, [WaitStrategy::Spin, WaitStrategy::Block]);
        assert_eq!(
            o.only,
            [cosim_bench::Section::Lockstep, cosim_bench::Section::Paper]
        );
        assert_eq!(o.pin, cosim_bench::Pinning::Off);
        assert_eq!(o.fn_time, Duration::from_millis(50));
        assert_eq!(o.controller, cosim_controller::ControllerKind::Clip);
        assert_eq!(o.child.args, ["bench", "--child"]);
    }

    #[test]
    fn an_unknown_waiting_strategy_is_refused_by_the_parser() {
        let e = parse(&["bench", "--wait", "poll"]).unwrap_err();
        assert!(e.to_string().contains("poll"), "{e}");
    }

    #[test]
    fn bench_options_refuse_an_unknown_controller_and_a_time_that_is_not_positive() {
        let Cmd::Bench(b) = parse(&["bench", "--controller", "pid"]).unwrap() else {
            panic!("not the bench command")
        };
        let e = b.options().unwrap_err().to_string();
        assert!(e.contains("pid") && e.contains("reconstruct"), "{e}");
        for t in ["0", "-1", "NaN"] {
            let Cmd::Bench(b) = parse(&["bench", &format!("--fn-time={t}")]).unwrap() else {
                panic!("not the bench command")
            };
            let e = b.options().unwrap_err().to_string();
            assert!(e.contains("--fn-time"), "{t}: {e}");
        }
    }

    #[test]
    fn run_arguments_resolve_into_a_run_spec() {
        let Cmd::Run(r) = parse(&[
            "run",
            "--config",
            "configs/paper.toml",
            "--controller",
            "clip",
            "--run-id",
            "r1",
            "--transport",
            "in-process",
            "--mode",
            "realtime",
        ])
        .unwrap() else {
            panic!("not the run command")
        };
        let s = r.resolve().unwrap();
        assert_eq!(s.run_id, "r1");
        assert_eq!(s.out, PathBuf::from("out/r1"));
        assert_eq!(s.label, "clip (configs/paper.toml)");
        assert_eq!(s.transport, RunTransport::InProcess);
        assert_eq!(s.mode, Mode::Realtime);
        assert_eq!(s.wait, None);
        assert_eq!(s.cpus, CpuRequest::Auto);
    }

    #[test]
    fn run_arguments_with_a_bad_controller_or_run_id_are_refused_by_name() {
        let Cmd::Run(r) = parse(&["run", "--config", "c.toml", "--controller", "pid"]).unwrap()
        else {
            panic!("not the run command")
        };
        assert!(r.resolve().unwrap_err().to_string().contains("\"pid\""));
        let Cmd::Run(r) = parse(&["run", "--config", "c.toml", "--run-id", "a b"]).unwrap() else {
            panic!("not the run command")
        };
        assert!(r.resolve().is_err());
    }

    #[test]
    fn transport_names_ipc_and_the_transport_itself_mean_two_processes_over_it() {
        for name in ["ipc", "iceoryx2", "IceOryx2"] {
            let Cmd::Run(r) = parse(&["run", "--config", "c.toml", "--transport", name]).unwrap()
            else {
                panic!("not the run command")
            };
            assert_eq!(
                r.resolve().unwrap().transport,
                RunTransport::Processes(cosim_common::transport::TransportKind::Iceoryx2),
                "{name}"
            );
        }
        let e = parse(&["run", "--config", "c.toml", "--transport", "tcp"]).unwrap_err();
        let e = e.to_string();
        assert!(
            e.contains("\"tcp\"") && e.contains("iceoryx2") && e.contains("in-process"),
            "{e}"
        );
        let e = parse(&["run", "--config", "c.toml", "--mode", "warp"]).unwrap_err();
        let e = e.to_string();
        assert!(e.contains("\"warp\"") && e.contains("realtime"), "{e}");
    }

    #[test]
    fn a_controller_command_is_split_as_a_shell_splits_it() {
        let Cmd::Run(r) = parse(&[
            "run",
            "--config",
            "c.toml",
            "--controller-cmd",
            "python3 'my ctl.py' --gain 3",
        ])
        .unwrap() else {
            panic!("not the run command")
        };
        let s = r.resolve().unwrap();
        assert_eq!(
            s.controller,
            ControllerChoice::Command(vec![
                "python3".into(),
                "my ctl.py".into(),
                "--gain".into(),
                "3".into()
            ])
        );
        assert_eq!(s.label, "python3 my ctl.py --gain 3 (c.toml)");
        for bad in ["python3 'open", "", "  "] {
            let Cmd::Run(r) =
                parse(&["run", "--config", "c.toml", "--controller-cmd", bad]).unwrap()
            else {
                panic!("not the run command")
            };
            let e = r.resolve().unwrap_err().to_string();
            assert!(e.contains("--controller-cmd"), "{bad:?}: {e}");
        }
        let e = parse(&[
            "run",
            "--config",
            "c.toml",
            "--controller",
            "clip",
            "--controller-cmd",
            "x",
        ])
        .unwrap_err();
        assert!(e.to_string().contains("cannot be used with"), "{e}");
    }

    #[test]
    fn paper_arguments_become_paper_options() {
        let Cmd::Paper(p) = parse(&["paper", "--transport", "in-process", "--force"]).unwrap()
        else {
            panic!("not the paper command")
        };
        let o = p.options().unwrap();
        assert_eq!(o.out, PathBuf::from("out/paper"));
        assert_eq!(o.config, None);
        assert_eq!(o.transport, RunTransport::InProcess);
        assert!(o.force);
    }
}
