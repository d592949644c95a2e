//! The benchmark harness behind `cosim bench`: whole lockstep runs and the per-step work,
//! measured into a [`BenchReport`] that renders as Markdown tables (median, p99, steps/s,
//! ratios) and serialises as JSON.
//!
//! Sections ([`Section`], `--only`):
//!
//! - `lockstep`: the paper scenario (by default `reconstruct`, 2000 steps) through the real
//!   plant loop ([`cosim_plant::run_lockstep`]) and controller runtime, in one process
//!   ([`cosim_controller::inprocess::InProcessLink`]) and as two processes over iceoryx2 with
//!   each waiting strategy ([`WaitStrategy`]), unpinned and with the two processes pinned to
//!   two CPUs. Every step is timed (the time between two consecutive recorded steps); the
//!   recorder keeps only the times, so the figures are the lockstep itself, not the cost of
//!   writing `log.csv`.
//! - `lockstep-log`: the same rows with the plant writing `log.csv` (the recorder of
//!   `cosim run`; no summary or figure at the end).
//! - `defaults`: the placement `cosim run` chooses with no options
//!   ([`cosim_common::placement`]) against in-process, recording times and then writing
//!   `log.csv`, and `--wait block` with both processes on one CPU.
//! - `many`: 1, C, 2C and 4C lockstep pairs at once on C CPUs, each placed as `cosim run
//!   --wait block` places it, each running ten times the configuration's steps: runs per
//!   second against one pair's.
//! - `breakdown`: the lockstep rows once more, each side timing how long it is busy between
//!   its receive and its send, so the step splits into plant, controller and transport.
//! - `pingpong`: the transport alone: a plant-like process sends a state, a controller-like
//!   process answers at once with a command (no dynamics, no control law), per waiting
//!   strategy, and the same exchange through a trait-object call in one process. These are the
//!   limits the lockstep rates are compared with.
//! - `steps`: the per-step work (RNEA, M, forward dynamics, one RK4 step, the plant's task
//!   state, the controller steps) on the paper's arm and on the Panda-like 7-DOF arm of
//!   `models/panda_like.urdf` (built in) with a pose and a position task, measured in this
//!   process.
//! - `scaling`: M, h, forward dynamics, RK4 step and the resolved-acceleration controller on
//!   planar chains of n = 3, 7, 14, 28 (64 for the dynamics), with the fitted exponent of
//!   t ∝ nᵖ.
//! - `paper`: `cosim paper` end to end (three scenarios, six processes, figures), wall time,
//!   through the [`PaperRunner`] the caller passes.
//!
//! The lockstep and ping-pong rows are measured in child processes ([`run_child`], started as
//! [`BenchOptions::child`] says: `cosim bench --child SPEC`), pinned right after the start
//! where a row says so (as the launcher pins its children), so that in-process and two-process figures are taken the same way. The two-process
//! children open the links the plant and controller processes open (the transport factory's,
//! iceoryx2 between processes). Rows are measured in rounds ([`BenchOptions::reps`]), every round visiting
//! every row, so that a noisy moment of a shared machine is spread over all rows; ratios are
//! only ever taken between rows of one invocation.
//!
//! Modules: [`timing`] (batches, warm-up, statistics), [`child`] (the measured processes),
//! [`report`] (rows and Markdown), [`targets`] (the performance targets as data); the parent's
//! side of the child processes and the timed cases are private.

#![warn(missing_docs)]

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;
use cosim_common::formats::config::RunConfig;
use cosim_common::named::parse_named;
use cosim_common::wait::WaitStrategy;
use cosim_controller::ControllerKind;

pub mod child;
pub mod report;
pub mod targets;
pub mod timing;

mod cases;
mod runs;

pub use cases::{PANDA_POSE, PANDA_POSITION, PAPER_ARM};
pub use child::{run_child, ChildRole, ChildSpec};
pub use report::{render_markdown, BenchReport};

use cases::{scaling_rows, step_rows};
use child::ChildRole::{Controller, EchoController, EchoInprocess, EchoPlant, Inprocess, Plant};
use report::{machine, utc_now};
use runs::{
    breakdown_rows, default_rows, many_rows, paper_row, transport_rows, Env, MANY_STEPS_FACTOR,
};

/// The shipped paper configuration, the lockstep scenario when [`BenchOptions::config`] is
/// not given.
pub const PAPER_TOML: &str = include_str!("../../../configs/paper.toml");

const IN_PROCESS: ChildRole = Inprocess;
const PAIR: [ChildRole; 2] = [Plant, Controller];
const ECHO_IN_PROCESS: ChildRole = EchoInprocess;
const ECHO_PAIR: [ChildRole; 2] = [EchoPlant, EchoController];

/// Shortest time spent measuring each function of the steps and scaling sections.
pub const MIN_FN_TIME: Duration = Duration::from_millis(10);
/// Longest time spent measuring each function of the steps and scaling sections.
pub const MAX_FN_TIME: Duration = Duration::from_secs(10);

/// A part of the benchmark.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Section {
    /// Whole lockstep runs: in-process vs two processes per waiting strategy.
    Lockstep,
    /// The lockstep runs again, with the plant writing `log.csv` as `cosim run` does.
    LockstepLog,
    /// The launcher's default placement and one-CPU blocking against in-process.
    Defaults,
    /// Many pairs at once against one.
    Many,
    /// Where the time of a lockstep step goes: plant busy, controller busy, the rest.
    Breakdown,
    /// The transport alone: state/command round trips with an answer-at-once peer.
    Pingpong,
    /// Per-step work on the paper's arm and the Panda-like 7-DOF arm (pose and position task).
    Steps,
    /// Cost growth with the number of joints.
    Scaling,
    /// `cosim paper` end to end.
    Paper,
}

/// Which pinning variants of the multi-process measurements to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pinning {
    /// Let the scheduler place the processes.
    Off,
    /// Pin the plant side to the first CPU this process may use, the controller side to the
    /// second.
    On,
    /// Both of the above, one row each.
    Both,
}

impl Section {
    /// Every section, in the order they run.
    pub const ALL: [Section; 9] = [
        Section::Lockstep,
        Section::LockstepLog,
        Section::Defaults,
        Section::Many,
        Section::Breakdown,
        Section::Pingpong,
        Section::Steps,
        Section::Scaling,
        Section::Paper,
    ];

    /// Lower-case name, as a command-line value.
    pub fn as_str(self) -> &'static str {
        match self {
            Section::Lockstep => "lockstep",
            Section::LockstepLog => "lockstep-log",
            Section::Defaults => "defaults",
            Section::Many => "many",
            Section::Breakdown => "breakdown",
            Section::Pingpong => "pingpong",
            Section::Steps => "steps",
            Section::Scaling => "scaling",
            Section::Paper => "paper",
        }
    }
}

impl Pinning {
    /// Every pinning choice.
    pub const ALL: [Pinning; 3] = [Pinning::Off, Pinning::On, Pinning::Both];

    /// Lower-case name, as a command-line value.
    pub fn as_str(self) -> &'static str {
        match self {
            Pinning::Off => "off",
            Pinning::On => "on",
            Pinning::Both => "both",
        }
    }
}

impl std::str::FromStr for Section {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        parse_named(s, "section", &Self::ALL, Self::as_str)
    }
}

impl std::str::FromStr for Pinning {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        parse_named(s, "pinning", &Self::ALL, Self::as_str)
    }
}

impl std::fmt::Display for Section {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::fmt::Display for Pinning {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// How to start a child process: `exe` with `args`, then the [`ChildSpec`] as JSON; the
/// program must hand that last argument to [`run_child`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChildCommand {
    /// The executable.
    pub exe: PathBuf,
    /// Arguments before the spec.
    pub args: Vec<String>,
}

/// Runs `cosim paper` once with its outputs in the given directory and returns the figures it
/// could not draw.
pub type PaperRunner<'a> = &'a dyn Fn(&Path) -> anyhow::Result<Vec<String>>;

/// What to measure and how.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// Configuration of the lockstep runs [default: [`PAPER_TOML`]].
    pub config: Option<PathBuf>,
    /// Controller of the lockstep runs.
    pub controller: ControllerKind,
    /// Rounds: each round runs every lockstep row once (a whole run of the configuration,
    /// every step timed) and every ping-pong row for 1/N of its round trips (at least one).
    pub reps: u32,
    /// Waiting strategies of the two-process rows.
    pub wait: Vec<WaitStrategy>,
    /// Pinning of the multi-process rows (needs two CPUs; otherwise off).
    pub pin: Pinning,
    /// Sections to run.
    pub only: Vec<Section>,
    /// Round trips per ping-pong row (over all rounds).
    pub pingpong_trips: u64,
    /// Runs of `cosim paper` in the paper section (at least one).
    pub paper_reps: u32,
    /// Time spent measuring each function of the steps and scaling sections, within
    /// [`MIN_FN_TIME`]..=[`MAX_FN_TIME`].
    pub fn_time: Duration,
    /// Scratch directory [default: a fresh directory under the system's temp dir, removed at
    /// the end].
    pub work_dir: Option<PathBuf>,
    /// The command line, as the report shows it.
    pub command: String,
    /// How to start a child process.
    pub child: ChildCommand,
}

/// A name unique to this invocation: `prefix`, the process id and wall-clock nanoseconds (a
/// valid iceoryx2 run id for a valid prefix).
fn fresh_run_id(prefix: &str) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() % 1_000_000_000_000)
        .unwrap_or(0);
    format!("{prefix}-{}-{nanos}", std::process::id())
}

/// Runs the sections of `args` and returns what they measured; `run_paper` runs `cosim paper`
/// for the paper section. The children are started with [`BenchOptions::child`].
pub fn run(args: &BenchOptions, run_paper: PaperRunner<'_>) -> anyhow::Result<BenchReport> {
    let date = utc_now();
    let (work, temporary) = match &args.work_dir {
        Some(d) => (d.clone(), false),
        None => (std::env::temp_dir().join(fresh_run_id("cosim-bench")), true),
    };
    std::fs::create_dir_all(&work).with_context(|| format!("cannot create {}", work.display()))?;
    let config = match &args.config {
        Some(p) => p.clone(),
        None => {
            let p = work.join("paper.toml");
            std::fs::write(&p, PAPER_TOML)?;
            p
        }
    };
    let cfg = RunConfig::from_file(&config)?;
    let cpus = cosim_common::placement::allowed_cpus();
    let pinning = cpus.len() >= 2;
    let many_config = work.join("many.toml");
    {
        let mut long = cfg.clone();
        long.sim.duration *= MANY_STEPS_FACTOR;
        let text = toml::to_string(&long).context("the many-runs configuration as TOML")?;
        std::fs::write(&many_config, text)
            .with_context(|| format!("cannot write {}", many_config.display()))?;
    }
    let env = Env {
        child: args.child.clone(),
        work: work.clone(),
        config: config.clone(),
        cpus,
        many_config,
    };
    let budget = args.fn_time.clamp(MIN_FN_TIME, MAX_FN_TIME);
    let mut report = BenchReport {
        date,
        command: args.command.clone(),
        machine: machine(pinning),
        scenario: format!(
            "{} with controller {}, {} steps of {} s per run, {} runs per row",
            config.display(),
            args.controller.name(),
            cfg.steps(),
            cfg.sim.dt,
            args.reps.max(1)
        ),
        lockstep: vec![],
        defaults: vec![],
        many: vec![],
        breakdown: vec![],
        pingpong: vec![],
        steps: vec![],
        scaling: vec![],
        paper: None,
        targets: vec![],
    };
    let has = |s| args.only.contains(&s);
    if has(Section::Lockstep) {
        eprintln!("cosim bench: lockstep runs …");
        report.lockstep = transport_rows(&env, args, IN_PROCESS, PAIR, false)?;
    }
    if has(Section::LockstepLog) {
        eprintln!("cosim bench: lockstep runs writing log.csv …");
        let rows = transport_rows(&env, args, IN_PROCESS, PAIR, true)?;
        report.lockstep.extend(rows);
    }
    if has(Section::Defaults) {
        eprintln!("cosim bench: the launcher's defaults …");
        report.defaults = default_rows(&env, args)?;
    }
    if has(Section::Many) {
        eprintln!("cosim bench: many runs at once …");
        report.many = many_rows(&env, args)?;
    }
    if has(Section::Breakdown) {
        eprintln!("cosim bench: breakdown of the lockstep step …");
        report.breakdown = breakdown_rows(&env, args)?;
    }
    if has(Section::Pingpong) {
        eprintln!("cosim bench: ping-pong …");
        report.pingpong = transport_rows(&env, args, ECHO_IN_PROCESS, ECHO_PAIR, false)?;
    }
    if has(Section::Steps) {
        eprintln!("cosim bench: per-step work …");
        report.steps = step_rows(&cfg, &work, budget)?;
    }
    if has(Section::Scaling) {
        eprintln!("cosim bench: scaling …");
        report.scaling = scaling_rows(&cfg, budget)?;
    }
    if has(Section::Paper) {
        eprintln!("cosim bench: cosim paper …");
        report.paper = Some(paper_row(&env, args.paper_reps, run_paper)?);
    }
    report.targets = targets::evaluate(&report);
    if temporary {
        let _ = std::fs::remove_dir_all(&work);
    }
    Ok(report)
}
