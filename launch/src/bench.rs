//! `cosim bench`: benchmarks of whole lockstep runs and of the per-step work, printed as
//! Markdown tables (median, p99, steps/s, ratios) and optionally written as JSON.
//!
//! Sections (`--only`):
//!
//! - `lockstep`: the paper scenario (by default `reconstruct`, 2000 steps) through the real
//!   plant loop ([`cosim_plant::run`]) and controller runtime, in one process
//!   ([`InProcessLink`]) and as two processes over iceoryx2 with each waiting strategy
//!   ([`WaitStrategy`]), unpinned and with the two processes pinned to two CPUs. Every step is
//!   timed (the time between two consecutive recorded steps); the recorder keeps only the
//!   times, so the figures are the lockstep itself, not the cost of writing `log.csv`.
//! - `lockstep-log`: the same rows with the plant writing `log.csv` (the recorder of
//!   `cosim run`; no summary or figure at the end).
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
//! - `paper`: `cosim paper` end to end (three scenarios, six processes, figures), wall time.
//!
//! All measured runs happen in child processes (`cosim bench --role …`, hidden), spawned from
//! this executable, optionally under `taskset` for pinning, so that in-process and two-process
//! figures are taken the same way. The two-process children use the real
//! [`Iox2PlantLink`]/[`Iox2ControllerLink`] over `ipc::Service`. Rows are measured in rounds
//! (`--reps`), every round visiting every row, so that a noisy moment of a shared machine is
//! spread over all rows; ratios are only ever taken between rows of one invocation.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use cosim_common::config::RunConfig;
use cosim_common::dynamics::{crba, forward_dynamics, nonlinear_effects, rnea, RobotData};
use cosim_common::model::RobotModel;
use cosim_common::msg::{Header, JointCommand, MsgKind, PlantState};
use cosim_common::transport::iox2::{Iox2ControllerLink, Iox2Options, Iox2PlantLink, WaitStrategy};
use cosim_common::transport::{ControllerLink, PlantLink, TransportError};
use cosim_controller::inprocess::InProcessLink;
use cosim_controller::runtime::{ControllerRuntime, Timeouts};
use cosim_controller::{
    ControlInput, ControlOutput, Controller, ControllerKind, ResolvedAcceleration,
};
use cosim_plant::output::{Event, Recorder, RunOutputs, StepRecord};
use cosim_plant::{Plant, PlantSpec, Rk4};
use iceoryx2::prelude::ipc;
use nalgebra::DVector;
use serde::{Deserialize, Serialize};

use crate::paper::PAPER_TOML;
use crate::supervisor::fresh_run_id;

/// A part of the benchmark.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Section {
    /// Whole lockstep runs: in-process vs two processes per waiting strategy.
    Lockstep,
    /// The lockstep runs again, with the plant writing `log.csv` as `cosim run` does.
    LockstepLog,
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
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Pinning {
    /// Let the scheduler place the processes.
    Off,
    /// Pin the plant side to CPU 0 and the controller side to CPU 1 (with `taskset`).
    On,
    /// Both of the above, one row each.
    Both,
}

/// Role of a child process of `cosim bench` (internal).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ChildRole {
    /// In-process lockstep runs.
    Inprocess,
    /// The plant of two-process lockstep runs.
    Plant,
    /// The controller of two-process lockstep runs.
    Controller,
    /// In-process ping-pong through a trait object.
    EchoInprocess,
    /// The plant-like side of the iceoryx2 ping-pong.
    EchoPlant,
    /// The controller-like side of the iceoryx2 ping-pong (answers at once).
    EchoController,
}

fn parse_wait(s: &str) -> Result<WaitStrategy, String> {
    s.parse()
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
        default_value = "spin,hybrid,block",
        value_parser = parse_wait
    )]
    pub wait: Vec<WaitStrategy>,
    /// Pinning of the multi-process rows (needs `taskset` and two CPUs; otherwise off).
    #[arg(long, value_enum, default_value = "both")]
    pub pin: Pinning,
    /// Sections to run (comma-separated).
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "lockstep,lockstep-log,breakdown,pingpong,steps,scaling,paper"
    )]
    pub only: Vec<Section>,
    /// Round trips per ping-pong row (over all rounds).
    #[arg(long, value_name = "N", default_value_t = 20_000)]
    pub pingpong_trips: u64,
    /// Runs of `cosim paper` in the paper section.
    #[arg(long, value_name = "N", default_value_t = 3)]
    pub paper_reps: u32,
    /// Time spent measuring each function of the steps and scaling sections, s.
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
    /// Internal: run as a child of `cosim bench` in this role.
    #[arg(long, value_enum, hide = true)]
    pub role: Option<ChildRole>,
    /// Internal: run id prefix of a child.
    #[arg(long = "run", value_name = "ID", hide = true)]
    pub run: Option<String>,
    /// Internal: where a child writes its measurements.
    #[arg(long, value_name = "FILE", hide = true)]
    pub result: Option<PathBuf>,
    /// Internal: the plant of a lockstep child writes `log.csv` under this directory.
    #[arg(long, value_name = "DIR", hide = true)]
    pub log_dir: Option<PathBuf>,
    /// Internal: lockstep children time how long each side is busy per step.
    #[arg(long, hide = true)]
    pub timed_links: bool,
}

/// Median, 99th percentile and mean of a sample, ns.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    /// Number of samples.
    pub count: usize,
    /// Median, ns.
    pub median_ns: f64,
    /// 99th percentile, ns.
    pub p99_ns: f64,
    /// Mean, ns.
    pub mean_ns: f64,
}

impl Stats {
    /// Statistics of `samples` (sorted in place). All zero for an empty sample.
    pub fn of(samples: &mut [f64]) -> Self {
        if samples.is_empty() {
            return Self {
                count: 0,
                median_ns: 0.0,
                p99_ns: 0.0,
                mean_ns: 0.0,
            };
        }
        samples.sort_by(f64::total_cmp);
        let q = |p: f64| samples[((samples.len() - 1) as f64 * p).round() as usize];
        Self {
            count: samples.len(),
            median_ns: q(0.5),
            p99_ns: q(0.99),
            mean_ns: samples.iter().sum::<f64>() / samples.len() as f64,
        }
    }

    /// Rate implied by the mean, 1/s.
    pub fn per_second(&self) -> f64 {
        if self.mean_ns > 0.0 {
            1e9 / self.mean_ns
        } else {
            0.0
        }
    }
}

/// One row of the lockstep or ping-pong table.
#[derive(Debug, Clone, Serialize)]
pub struct TransportRow {
    /// `in-process` or `iceoryx2`.
    pub transport: String,
    /// Waiting strategy (`-` in process).
    pub wait: String,
    /// Whether the processes were pinned to CPUs.
    pub pinned: bool,
    /// What the plant records per step: `times` (only the step times) or `log.csv`.
    pub recorder: String,
    /// Per-step (or per-round-trip) times.
    pub stats: Stats,
    /// Steps (or round trips) per second, from the mean.
    pub per_second: f64,
    /// `per_second` over the in-process row with the same pinning and recorder.
    pub ratio_to_in_process: f64,
    /// The same ratio from the medians (in-process median over this row's median), which
    /// rare long preemptions of a shared machine do not move.
    pub median_ratio_to_in_process: f64,
}

/// Where the median step of a lockstep row goes.
#[derive(Debug, Clone, Serialize)]
pub struct BreakdownRow {
    /// `in-process` or `iceoryx2, 2 processes`.
    pub transport: String,
    /// Waiting strategy (`-` in process).
    pub wait: String,
    /// Whether the processes were pinned.
    pub pinned: bool,
    /// Median step, ns.
    pub step_ns: f64,
    /// Median time the plant is busy per step (command in → next state out), ns.
    pub plant_ns: f64,
    /// Median time the controller is busy per step (state in → command out), ns; in process,
    /// the step less the plant's part.
    pub controller_ns: f64,
    /// The step less both: moving the two messages and waking up, ns.
    pub transport_ns: f64,
}

/// A function timed in this process.
#[derive(Debug, Clone, Serialize)]
pub struct FnRow {
    /// The arm (and task space) it ran on.
    pub arm: String,
    /// What was timed.
    pub name: String,
    /// Per-call time over batches of calls (median and p99 of the batch means).
    pub stats: Stats,
}

/// One quantity of the scaling study.
#[derive(Debug, Clone, Serialize)]
pub struct ScalingRow {
    /// What was timed.
    pub name: String,
    /// (n, median ns per call).
    pub points: Vec<(usize, f64)>,
    /// Least-squares exponent p of t ∝ nᵖ over n = 7..=28.
    pub exponent_7_28: f64,
    /// The same over n ≥ 14 (closest to the asymptotic growth).
    pub exponent_large: f64,
    /// The exponent the algorithm should have.
    pub expected: f64,
}

/// `cosim paper` end to end.
#[derive(Debug, Clone, Serialize)]
pub struct PaperRow {
    /// Wall time of each run, s.
    pub wall_s: Vec<f64>,
    /// Median wall time, s.
    pub median_s: f64,
}

/// One target of issue 5 with the figure measured against it.
#[derive(Debug, Clone, Serialize)]
pub struct TargetRow {
    /// The target.
    pub target: String,
    /// The measured figure.
    pub measured: String,
    /// Met or not.
    pub met: bool,
}

/// The machine the benchmark ran on.
#[derive(Debug, Clone, Serialize)]
pub struct Machine {
    /// CPUs available to this process.
    pub cpus: usize,
    /// `model name` from /proc/cpuinfo.
    pub cpu_model: String,
    /// Kernel release.
    pub kernel: String,
    /// Whether `taskset` was found (pinned rows need it).
    pub taskset: bool,
}

/// Everything one `cosim bench` invocation measured.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    /// UTC date and time of the start.
    pub date: String,
    /// The command line.
    pub command: String,
    /// The machine.
    pub machine: Machine,
    /// Configuration and controller of the lockstep runs, and steps per run.
    pub scenario: String,
    /// Whole lockstep runs (times only, then with `log.csv`).
    pub lockstep: Vec<TransportRow>,
    /// Where the time of a lockstep step goes.
    pub breakdown: Vec<BreakdownRow>,
    /// The transport alone.
    pub pingpong: Vec<TransportRow>,
    /// Per-step work on the paper's arm and the Panda-like 7-DOF arm.
    pub steps: Vec<FnRow>,
    /// Cost growth with n.
    pub scaling: Vec<ScalingRow>,
    /// `cosim paper` end to end.
    pub paper: Option<PaperRow>,
    /// The targets of issue 5.
    pub targets: Vec<TargetRow>,
}

/// What a child writes back: every timed interval, ns.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct ChildResult {
    /// Step (or round-trip) times.
    samples_ns: Vec<f64>,
    /// With `--timed-links`: per step, the time this side was busy between receiving and
    /// sending (the plant: from the command to the next state; the controller: from the state
    /// to the command).
    busy_ns: Vec<f64>,
}

/// Runs the benchmarks (or, with the hidden `--role`, one child of them).
pub fn main_with(args: &BenchArgs) -> anyhow::Result<()> {
    if let Some(role) = args.role {
        return child_main(role, args);
    }
    let report = run_bench(args)?;
    let md = render_markdown(&report);
    print!("{md}");
    if let Some(p) = &args.markdown {
        std::fs::write(p, &md).with_context(|| format!("cannot write {}", p.display()))?;
    }
    if let Some(p) = &args.json {
        let text = serde_json::to_string_pretty(&report)?;
        std::fs::write(p, text).with_context(|| format!("cannot write {}", p.display()))?;
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Children.

/// Keeps the time between consecutive recorded steps, after passing each step to `inner`
/// (the `log.csv` writer of `cosim run`, if any); allocates nothing per step itself (the
/// buffer is sized for the run).
struct TimingRecorder {
    last: Option<Instant>,
    samples_ns: Vec<f64>,
    inner: Option<RunOutputs>,
}

impl TimingRecorder {
    /// For a run of `cfg`; with `log`, the steps also go to `log/log.csv`.
    fn new(cfg: &RunConfig, log: Option<&Path>, run: &str) -> anyhow::Result<Self> {
        let inner = match log {
            Some(dir) => {
                let model = cfg.model()?;
                Some(
                    RunOutputs::create(dir, run, run, &model, cfg.sim.dt)
                        .with_context(|| format!("cannot create {}", dir.display()))?,
                )
            }
            None => None,
        };
        Ok(Self {
            last: None,
            samples_ns: Vec::with_capacity(usize::try_from(cfg.steps()).unwrap_or(0)),
            inner,
        })
    }
}

impl Recorder for TimingRecorder {
    fn record(&mut self, rec: &StepRecord, write_row: bool) -> std::io::Result<()> {
        if let Some(o) = &mut self.inner {
            o.record(rec, write_row)?;
        }
        let now = Instant::now();
        if let Some(last) = self.last {
            self.samples_ns.push((now - last).as_nanos() as f64);
        }
        self.last = Some(now);
        Ok(())
    }

    fn event(&mut self, event: &Event<'_>) -> std::io::Result<()> {
        match &mut self.inner {
            Some(o) => o.event(event),
            None => Ok(()),
        }
    }
}

fn child_config(args: &BenchArgs) -> anyhow::Result<RunConfig> {
    let path = args
        .config
        .as_ref()
        .context("a bench child needs --config")?;
    Ok(RunConfig::from_file(path)?)
}

fn child_main(role: ChildRole, args: &BenchArgs) -> anyhow::Result<()> {
    let run = args.run.clone().context("a bench child needs --run")?;
    let out = args
        .result
        .clone()
        .context("a bench child needs --result")?;
    let wait = args.wait.first().copied().unwrap_or_default();
    let opts = Iox2Options::with_wait(wait);
    let reps = args.reps.max(1);
    let mut result = ChildResult::default();
    match role {
        ChildRole::Inprocess | ChildRole::Plant | ChildRole::Controller => {
            let cfg = child_config(args)?;
            let model = cfg.model()?;
            let kind = cosim_controller::cli::parse_kind(&args.controller)?;
            for i in 0..reps {
                let id = format!("{run}-{i}");
                match role {
                    ChildRole::Inprocess | ChildRole::Plant => {
                        let mut inproc;
                        let mut iox;
                        let link: &mut dyn PlantLink = if role == ChildRole::Inprocess {
                            let rt = ControllerRuntime::new(&cfg, &model, kind)?;
                            inproc = InProcessLink::new(rt, id.clone());
                            &mut inproc
                        } else {
                            iox = Iox2PlantLink::<ipc::Service>::open_with(&id, &opts)?;
                            &mut iox
                        };
                        let log = args.log_dir.as_ref().map(|d| d.join(&id));
                        let mut rec = TimingRecorder::new(&cfg, log.as_deref(), &id)?;
                        let spec = PlantSpec::new(id, cfg.clone());
                        if args.timed_links {
                            let mut timed = TimedPlantLink::new(link, cfg.steps());
                            cosim_plant::run(&spec, &mut timed, &mut rec)?;
                            result.busy_ns.extend(timed.busy_ns);
                        } else {
                            cosim_plant::run(&spec, link, &mut rec)?;
                        }
                        result.samples_ns.extend(rec.samples_ns);
                    }
                    _ => {
                        let mut rt = ControllerRuntime::new(&cfg, &model, kind)?;
                        let mut link = Iox2ControllerLink::<ipc::Service>::open_with(&id, &opts)?;
                        let timeouts = Timeouts::from_config(&cfg);
                        let answered = if args.timed_links {
                            let mut timed = TimedControllerLink::new(&mut link, cfg.steps());
                            let r = cosim_controller::runtime::run(&mut rt, &mut timed, timeouts);
                            result.busy_ns.extend(timed.busy_ns);
                            r
                        } else {
                            cosim_controller::runtime::run(&mut rt, &mut link, timeouts)
                        };
                        answered.map_err(|e| anyhow::anyhow!("{e}"))?;
                    }
                }
            }
        }
        ChildRole::EchoInprocess => {
            result.samples_ns = echo_in_process(args.pingpong_trips);
        }
        ChildRole::EchoPlant => {
            for i in 0..reps {
                let id = format!("{run}-{i}");
                let mut link = Iox2PlantLink::<ipc::Service>::open_with(&id, &opts)?;
                result
                    .samples_ns
                    .extend(echo_plant(&mut link, args.pingpong_trips.max(1))?);
            }
        }
        ChildRole::EchoController => {
            for i in 0..reps {
                let id = format!("{run}-{i}");
                let mut link = Iox2ControllerLink::<ipc::Service>::open_with(&id, &opts)?;
                echo_controller(&mut link)?;
            }
        }
    }
    std::fs::write(&out, serde_json::to_string(&result)?)
        .with_context(|| format!("cannot write {}", out.display()))?;
    Ok(())
}

/// The ping-pong's handshake header (both sides use the same; the links do not judge it).
fn echo_hello() -> Header {
    Header::for_run(&RobotModel::paper_3r(), 1_000_000)
}

const ECHO_TIMEOUT: Duration = Duration::from_secs(20);

/// Plant-like side: `trips` round trips state → command, each timed.
fn echo_plant(link: &mut dyn PlantLink, trips: u64) -> Result<Vec<f64>, TransportError> {
    let hello = echo_hello();
    link.connect(&hello, Instant::now() + ECHO_TIMEOUT)?;
    let mut samples = Vec::with_capacity(usize::try_from(trips).unwrap_or(0));
    for k in 0..trips {
        let state = PlantState::zeroed(Header::with(&hello, MsgKind::Step, k));
        let t0 = Instant::now();
        link.send_state(&state)?;
        loop {
            let cmd = link.recv_command(t0 + ECHO_TIMEOUT)?;
            if cmd.header.msg_kind() == Some(MsgKind::Step) && cmd.header.step == k {
                break;
            }
        }
        samples.push(t0.elapsed().as_nanos() as f64);
    }
    link.send_state(&PlantState::zeroed(Header::with(
        &hello,
        MsgKind::End,
        trips,
    )))?;
    // Wait for the acknowledgement, so that the peer has seen End before this side leaves.
    let deadline = Instant::now() + Duration::from_secs(2);
    while let Ok(c) = link.recv_command(deadline) {
        if c.header.msg_kind() == Some(MsgKind::End) {
            break;
        }
    }
    Ok(samples)
}

/// Controller-like side: answers every state at once with an empty command.
fn echo_controller(link: &mut dyn ControllerLink) -> Result<u64, TransportError> {
    // A controller's token is never 0 (the plant's link skips such replies).
    let hello = Header {
        controller_token: 1,
        ..echo_hello()
    };
    link.connect(&hello, Instant::now() + ECHO_TIMEOUT)?;
    let mut answered = 0;
    loop {
        let s = link.recv_state(Instant::now() + ECHO_TIMEOUT)?;
        match s.header.msg_kind() {
            Some(MsgKind::Step) => {
                link.send_command(&JointCommand::zeroed(Header::with(
                    &hello,
                    MsgKind::Step,
                    s.header.step,
                )))?;
                answered += 1;
            }
            Some(MsgKind::End) => {
                link.send_command(&JointCommand::zeroed(Header::with(
                    &hello,
                    MsgKind::End,
                    s.header.step,
                )))?;
                return Ok(answered);
            }
            _ => {}
        }
    }
}

/// A [`PlantLink`] whose peer answers every state at once, in the same thread.
struct EchoLink {
    pending: Option<JointCommand>,
}

impl PlantLink for EchoLink {
    fn connect(&mut self, hello: &Header, _deadline: Instant) -> Result<Header, TransportError> {
        Ok(*hello)
    }
    fn send_state(&mut self, state: &PlantState) -> Result<(), TransportError> {
        self.pending = Some(JointCommand::zeroed(state.header));
        Ok(())
    }
    fn recv_command(&mut self, _deadline: Instant) -> Result<JointCommand, TransportError> {
        Ok(self
            .pending
            .take()
            .unwrap_or_else(|| JointCommand::zeroed(Header::default())))
    }
}

/// A [`PlantLink`] that times how long the plant is busy between a command and the next
/// state (two clock reads per step; used only by the breakdown rows).
struct TimedPlantLink<'a> {
    inner: &'a mut dyn PlantLink,
    received: Option<Instant>,
    busy_ns: Vec<f64>,
}

impl<'a> TimedPlantLink<'a> {
    fn new(inner: &'a mut dyn PlantLink, steps: u64) -> Self {
        Self {
            inner,
            received: None,
            busy_ns: Vec::with_capacity(usize::try_from(steps).unwrap_or(0)),
        }
    }
}

impl PlantLink for TimedPlantLink<'_> {
    fn connect(&mut self, hello: &Header, deadline: Instant) -> Result<Header, TransportError> {
        self.inner.connect(hello, deadline)
    }
    fn send_state(&mut self, state: &PlantState) -> Result<(), TransportError> {
        if let Some(r) = self.received.take() {
            self.busy_ns.push(r.elapsed().as_nanos() as f64);
        }
        self.inner.send_state(state)
    }
    fn recv_command(&mut self, deadline: Instant) -> Result<JointCommand, TransportError> {
        let c = self.inner.recv_command(deadline);
        self.received = Some(Instant::now());
        c
    }
}

/// A [`ControllerLink`] that times how long the controller is busy between a state and its
/// command.
struct TimedControllerLink<'a> {
    inner: &'a mut dyn ControllerLink,
    received: Option<Instant>,
    busy_ns: Vec<f64>,
}

impl<'a> TimedControllerLink<'a> {
    fn new(inner: &'a mut dyn ControllerLink, steps: u64) -> Self {
        Self {
            inner,
            received: None,
            busy_ns: Vec::with_capacity(usize::try_from(steps).unwrap_or(0)),
        }
    }
}

impl ControllerLink for TimedControllerLink<'_> {
    fn connect(&mut self, hello: &Header, deadline: Instant) -> Result<Header, TransportError> {
        self.inner.connect(hello, deadline)
    }
    fn recv_state(&mut self, deadline: Instant) -> Result<PlantState, TransportError> {
        let s = self.inner.recv_state(deadline);
        self.received = Some(Instant::now());
        s
    }
    fn send_command(&mut self, cmd: &JointCommand) -> Result<(), TransportError> {
        if let Some(r) = self.received.take() {
            self.busy_ns.push(r.elapsed().as_nanos() as f64);
        }
        self.inner.send_command(cmd)
    }
}

/// In-process ping-pong through `&mut dyn PlantLink`: per-round-trip times from batches of
/// 1000 (a single call is too short to time alone).
fn echo_in_process(trips: u64) -> Vec<f64> {
    const BATCH: u64 = 1000;
    let hello = echo_hello();
    let mut echo = EchoLink { pending: None };
    let link: &mut dyn PlantLink = &mut echo;
    let mut samples = Vec::new();
    let mut k = 0u64;
    for _ in 0..(trips / BATCH).max(1) {
        let t0 = Instant::now();
        for _ in 0..BATCH {
            let state = PlantState::zeroed(Header::with(&hello, MsgKind::Step, k));
            let _ = std::hint::black_box(link.send_state(std::hint::black_box(&state)));
            let cmd = link.recv_command(t0);
            k = std::hint::black_box(cmd.map_or(k, |c| c.header.step)) + 1;
        }
        samples.push(t0.elapsed().as_nanos() as f64 / BATCH as f64);
    }
    samples
}

// ---------------------------------------------------------------------------------------------
// The parent.

struct Env {
    exe: PathBuf,
    work: PathBuf,
    config: PathBuf,
    taskset: bool,
    cpus: usize,
}

impl Env {
    fn pin_variants(&self, pin: Pinning) -> Vec<bool> {
        let can = self.taskset && self.cpus >= 2;
        match pin {
            Pinning::Off => vec![false],
            Pinning::On if can => vec![true],
            Pinning::Both if can => vec![false, true],
            _ => vec![false],
        }
    }
}

fn has_taskset() -> bool {
    Command::new("taskset")
        .arg("--version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// Spawns `cosim bench --role …`, under `taskset -c cpu` when `cpu` is given.
fn spawn_child(env: &Env, args: &[String], cpu: Option<usize>) -> anyhow::Result<Child> {
    let mut cmd = match cpu {
        Some(c) => {
            let mut cmd = Command::new("taskset");
            cmd.arg("-c").arg(c.to_string()).arg(&env.exe);
            cmd
        }
        None => Command::new(&env.exe),
    };
    cmd.arg("bench")
        .args(args)
        .stdin(Stdio::null())
        .spawn()
        .with_context(|| {
            format!(
                "cannot start {} bench {}",
                env.exe.display(),
                args.join(" ")
            )
        })
}

/// Waits for every child; kills the rest when one fails or `timeout` passes.
fn wait_children(children: &mut [Child], timeout: Duration) -> anyhow::Result<()> {
    let start = Instant::now();
    let mut done = vec![false; children.len()];
    let mut failed = None;
    while done.iter().any(|d| !d) {
        for (i, c) in children.iter_mut().enumerate() {
            if !done[i] {
                if let Some(s) = c.try_wait()? {
                    done[i] = true;
                    if !s.success() && failed.is_none() {
                        failed = Some(format!("a bench child exited with {s}"));
                    }
                }
            }
        }
        if failed.is_some() || start.elapsed() > timeout {
            for (i, c) in children.iter_mut().enumerate() {
                if !done[i] {
                    let _ = c.kill();
                    let _ = c.wait();
                }
            }
            bail!(
                "{}",
                failed.unwrap_or_else(|| format!("bench children still running after {timeout:?}"))
            );
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    Ok(())
}

fn read_result(path: &Path) -> anyhow::Result<ChildResult> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("no result in {}", path.display()))?;
    Ok(serde_json::from_str(&text)?)
}

/// Common arguments of a child; with `log`, the plant side writes `log.csv` files.
fn child_args(
    env: &Env,
    args: &BenchArgs,
    role: &str,
    run: &str,
    wait: WaitStrategy,
    result: &Path,
    log: bool,
    timed: bool,
) -> Vec<String> {
    let mut a = vec![
        "--role".into(),
        role.into(),
        "--run".into(),
        run.into(),
        "--config".into(),
        env.config.display().to_string(),
        "--controller".into(),
        args.controller.clone(),
        "--reps".into(),
        "1".into(),
        "--wait".into(),
        wait.as_str().into(),
        "--pingpong-trips".into(),
        (args.pingpong_trips / u64::from(args.reps.max(1)))
            .max(1)
            .to_string(),
        "--result".into(),
        result.display().to_string(),
    ];
    if log {
        a.push("--log-dir".into());
        a.push(env.work.join("logs").display().to_string());
    }
    if timed {
        a.push("--timed-links".into());
    }
    a
}

/// Runs one measured child or a plant/controller pair (plant side on CPU 0, controller side
/// on CPU 1 when pinned) and returns the samples of the first, the timing side.
fn measure(
    env: &Env,
    args: &BenchArgs,
    roles: &[&str],
    wait: WaitStrategy,
    pinned: bool,
    log: bool,
) -> anyhow::Result<Vec<f64>> {
    let mut r = measure_all(env, args, roles, wait, pinned, log, false)?;
    Ok(std::mem::take(&mut r[0].samples_ns))
}

/// [`measure`], returning what every child wrote (with `timed`, the busy times too).
fn measure_all(
    env: &Env,
    args: &BenchArgs,
    roles: &[&str],
    wait: WaitStrategy,
    pinned: bool,
    log: bool,
    timed: bool,
) -> anyhow::Result<Vec<ChildResult>> {
    let run = fresh_run_id("bench");
    let mut children = Vec::new();
    let mut results = Vec::new();
    for (i, role) in roles.iter().enumerate() {
        let result = env.work.join(format!("{run}-{role}.json"));
        let a = child_args(env, args, role, &run, wait, &result, log, timed);
        children.push(spawn_child(env, &a, pinned.then_some(i))?);
        results.push(result);
    }
    wait_children(&mut children, Duration::from_secs(600))?;
    let r = results
        .iter()
        .map(|p| read_result(p))
        .collect::<anyhow::Result<Vec<_>>>()?;
    for p in &results {
        let _ = std::fs::remove_file(p);
    }
    if log {
        let _ = std::fs::remove_dir_all(env.work.join("logs"));
    }
    Ok(r)
}

/// The in-process row and one two-process row per waiting strategy, for every pinning
/// variant. The rows are measured in `--reps` rounds, each round running every row once (one
/// run of the configuration, or 1/reps of the round trips), so that a noisy moment of the
/// machine spreads over all rows instead of spoiling one; the samples of a row are pooled.
fn transport_rows(
    env: &Env,
    args: &BenchArgs,
    in_process_role: &str,
    pair: [&str; 2],
    log: bool,
) -> anyhow::Result<Vec<TransportRow>> {
    let recorder = if log { "log.csv" } else { "times" };
    // (pinned, wait; None = in process)
    let mut specs: Vec<(bool, Option<WaitStrategy>)> = Vec::new();
    for pinned in env.pin_variants(args.pin) {
        specs.push((pinned, None));
        specs.extend(args.wait.iter().map(|&w| (pinned, Some(w))));
    }
    let mut samples: Vec<Vec<f64>> = vec![Vec::new(); specs.len()];
    for _round in 0..args.reps.max(1) {
        for (spec, acc) in specs.iter().zip(samples.iter_mut()) {
            let s = match spec {
                (pinned, None) => measure(
                    env,
                    args,
                    &[in_process_role],
                    WaitStrategy::default(),
                    *pinned,
                    log,
                )?,
                (pinned, Some(w)) => measure(env, args, &pair, *w, *pinned, log)?,
            };
            acc.extend(s);
        }
    }
    let mut rows = Vec::new();
    let (mut base, mut base_median) = (0.0, 0.0);
    for ((pinned, wait), mut s) in specs.into_iter().zip(samples) {
        let st = Stats::of(&mut s);
        if wait.is_none() {
            base = st.per_second();
            base_median = st.median_ns;
        }
        rows.push(TransportRow {
            transport: match wait {
                None => "in-process".into(),
                Some(_) => "iceoryx2, 2 processes".into(),
            },
            wait: wait.map_or("-".into(), |w| w.as_str().into()),
            pinned,
            recorder: recorder.into(),
            stats: st,
            per_second: st.per_second(),
            ratio_to_in_process: st.per_second() / base,
            median_ratio_to_in_process: base_median / st.median_ns,
        });
    }
    Ok(rows)
}

/// The lockstep rows again, with each side timing how long it is busy per step, in `--reps`
/// rounds as [`transport_rows`].
fn breakdown_rows(env: &Env, args: &BenchArgs) -> anyhow::Result<Vec<BreakdownRow>> {
    let mut specs: Vec<(bool, Option<WaitStrategy>)> = Vec::new();
    for pinned in env.pin_variants(args.pin) {
        specs.push((pinned, None));
        specs.extend(args.wait.iter().map(|&w| (pinned, Some(w))));
    }
    // (steps, plant busy, controller busy) per spec.
    let mut acc: Vec<[Vec<f64>; 3]> = vec![Default::default(); specs.len()];
    for _round in 0..args.reps.max(1) {
        for (&(pinned, wait), a) in specs.iter().zip(acc.iter_mut()) {
            let r = match wait {
                None => measure_all(
                    env,
                    args,
                    &["inprocess"],
                    WaitStrategy::default(),
                    pinned,
                    false,
                    true,
                )?,
                Some(w) => {
                    measure_all(env, args, &["plant", "controller"], w, pinned, false, true)?
                }
            };
            let mut r = r.into_iter();
            if let Some(p) = r.next() {
                a[0].extend(p.samples_ns);
                a[1].extend(p.busy_ns);
            }
            if let Some(c) = r.next() {
                a[2].extend(c.busy_ns);
            }
        }
    }
    Ok(specs
        .into_iter()
        .zip(acc)
        .map(|((pinned, wait), [mut st, mut pl, mut ct])| {
            let step_ns = Stats::of(&mut st).median_ns;
            let plant_ns = Stats::of(&mut pl).median_ns;
            let controller_ns = match wait {
                None => step_ns - plant_ns,
                Some(_) => Stats::of(&mut ct).median_ns,
            };
            BreakdownRow {
                transport: if wait.is_some() {
                    "iceoryx2, 2 processes".into()
                } else {
                    "in-process".into()
                },
                wait: wait.map_or("-".into(), |w| w.as_str().into()),
                pinned,
                step_ns,
                plant_ns,
                controller_ns,
                transport_ns: step_ns - plant_ns - controller_ns,
            }
        })
        .collect())
}

// ---------------------------------------------------------------------------------------------
// Functions timed in this process.

/// A function to time: called repeatedly, in batches long enough to time (≥ 20 µs).
struct Timed {
    f: Box<dyn FnMut()>,
    /// Calls per batch.
    k: u64,
    /// Per-call times of the batches, ns.
    samples: Vec<f64>,
}

impl Timed {
    fn new(f: impl FnMut() + 'static) -> Self {
        Self {
            f: Box::new(f),
            k: 1,
            samples: Vec::new(),
        }
    }

    fn batch(&mut self) -> Duration {
        let t = Instant::now();
        for _ in 0..self.k {
            (self.f)();
        }
        t.elapsed()
    }
}

/// Times every function for about `budget` each, in [`TIMING_ROUNDS`] rounds that each visit
/// every function (so that a noisy moment of the machine spreads over all of them); returns
/// per-call statistics over the batch means.
fn time_all(fns: &mut [Timed], budget: Duration) -> Vec<Stats> {
    for t in fns.iter_mut() {
        while t.batch() < Duration::from_micros(20) && t.k < 1 << 24 {
            t.k *= 2;
        }
    }
    let slice = budget / TIMING_ROUNDS;
    for _ in 0..TIMING_ROUNDS {
        for t in fns.iter_mut() {
            let start = Instant::now();
            let mut taken = 0;
            while taken < 10 || start.elapsed() < slice {
                let d = t.batch();
                t.samples.push(d.as_nanos() as f64 / t.k as f64);
                taken += 1;
            }
        }
    }
    fns.iter_mut().map(|t| Stats::of(&mut t.samples)).collect()
}

/// Rounds of [`time_all`].
const TIMING_ROUNDS: u32 = 5;

/// A state of a run: step, q, q̇.
struct Visited {
    step: u64,
    q: DVector<f64>,
    qd: DVector<f64>,
}

/// Runs the reconstruct scenario of `cfg` in process and returns the first state at which
/// eq. 5 exceeds a torque limit after step `at` (if any) and the state at step `at` (or the last
/// step of a shorter run).
fn run_states(cfg: &RunConfig, at: u64) -> anyhow::Result<(Option<Visited>, Visited)> {
    let model = cfg.model()?;
    let mut plant = Plant::from_config(cfg)?;
    let mut ctrl = ControllerRuntime::new(cfg, &model, ControllerKind::Reconstruct)?;
    let hello = Header::for_run(&model, cfg.dt_ns());
    let n = model.dof();
    let mut unsat = None;
    for k in 0..cfg.steps() {
        let visited = Visited {
            step: k,
            q: plant.q().clone(),
            qd: plant.qd().clone(),
        };
        let cmd = ctrl
            .respond(&plant.observe(&hello))
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        if k == at.min(cfg.steps() - 1) {
            unsat = Some(Visited {
                step: k,
                q: visited.q.clone(),
                qd: visited.qd.clone(),
            });
        }
        if model.limit_violations(&cmd.tau_raw[..n]) != 0 {
            if let Some(unsat) = unsat {
                return Ok((Some(visited), unsat));
            }
        }
        plant
            .advance(&cmd.tau[..n])
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    Ok((None, unsat.context("the run has no steps")?))
}

/// The Panda-like 7-DOF arm (`models/panda_like.urdf`), built into the executable so that
/// `cosim bench` runs from any directory.
const PANDA_URDF: &str = include_str!("../../models/panda_like.urdf");
/// IK seed of the Panda-like scenarios (a "ready" pose, elbow up, wrist turned down).
const PANDA_SEED: [f64; 7] = [0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8];
/// Step of the Panda-like scenarios whose state is timed: mid-circle, moving fast.
const PANDA_STEP: u64 = 1000;
/// Radius of the Panda-like circle, m.
const PANDA_RADIUS: f64 = 0.1;

/// The Panda-like benchmark scenario: the URDF arm (base `panda_link0`, tip `panda_hand_tcp`,
/// gravity (0, 0, −9.81), the URDF's effort limits) with `task`, tracing a horizontal circle of
/// 0.1 m once in 2 s from the tip position at [`PANDA_SEED`] (`initial.q = "ik"`); `limit`
/// overrides one joint's torque limit with ±value.
fn panda_cfg(
    urdf: &Path,
    task: cosim_common::model::TaskSpace,
    limit: Option<(&str, f64)>,
) -> anyhow::Result<RunConfig> {
    let model = cosim_common::urdf::load(
        urdf,
        &cosim_common::urdf::UrdfChain {
            base: "panda_link0",
            tip: "panda_hand_tcp",
            task,
            gravity: nalgebra::Vector3::new(0.0, 0.0, -9.81),
        },
    )?;
    let mut data = RobotData::new(&model);
    let p0 = *cosim_common::dynamics::forward_kinematics(
        &model,
        &mut data,
        &DVector::from_column_slice(&PANDA_SEED),
    );
    let (m, r) = (model.task_dim(), model.redundancy());
    let list = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:?}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let mut toml = format!(
        "[robot]\nname = \"panda-like\"\nurdf = {urdf:?}\nbase = \"panda_link0\"\n\
         tip = \"panda_hand_tcp\"\ntask = \"{task}\"\n",
        urdf = urdf.display().to_string(),
        task = task.name()
    );
    if let Some((joint, value)) = limit {
        let _ = writeln!(
            toml,
            "[robot.torque_limit]\n{joint} = [{:?}, {value:?}]",
            -value
        );
    }
    let _ = write!(
        toml,
        "[sim]\ndt = 0.001\nduration = 2.0\n\
         [task]\ntype = \"circle\"\ncenter = [{}]\nradius = {PANDA_RADIUS:?}\nturns = 1.0\n\
         duration = 2.0\n\
         [controller]\nkp = [{}]\nkv = [{}]\nknull = [{}]\nkappa = 1.0\n\
         [initial]\nq = \"ik\"\nseed = [{}]\n",
        list(&[p0.x - PANDA_RADIUS, p0.y, p0.z]),
        list(&vec![400.0; m]),
        list(&vec![40.0; m]),
        list(&vec![10.0; r]),
        list(&PANDA_SEED),
    );
    Ok(RunConfig::from_toml_str(
        &toml,
        &urdf.with_file_name("panda-bench.toml"),
    )?)
}

/// The controllers timed on one arm: (row name, kind, configuration, state).
type Case<'a> = (&'static str, ControllerKind, &'a RunConfig, &'a Visited);

/// Times the per-step work on one arm: RNEA, M, forward dynamics, one RK4 step, the plant's
/// task state and the controller `cases`, into `names`/`fns` (arm label first).
fn arm_rows(
    arm: &str,
    cfg: &RunConfig,
    state: &Visited,
    cases: &[Case<'_>],
    names: &mut Vec<(String, String)>,
    fns: &mut Vec<Timed>,
) -> anyhow::Result<()> {
    use std::hint::black_box as bb;
    let model = cfg.model()?;
    let n = model.dof();
    let mut push = |name: &str, f: Timed| {
        names.push((arm.to_string(), name.to_string()));
        fns.push(f);
    };
    let (q0, qd0) = (state.q.clone(), state.qd.clone());
    let tau = DVector::from_fn(n, |i, _| 50.0 - 20.0 * i as f64);
    let qdd = DVector::from_fn(n, |i, _| 2.0 * ((i as f64) * 0.9 + 0.4).sin());
    {
        let (m, q, qd, x, mut d) = (
            model.clone(),
            q0.clone(),
            qd0.clone(),
            qdd.clone(),
            RobotData::new(&model),
        );
        push(
            "RNEA (inverse dynamics)",
            Timed::new(move || {
                bb(rnea(&m, &mut d, bb(&q), bb(&qd), bb(&x)));
            }),
        );
    }
    {
        let (m, q, mut d) = (model.clone(), q0.clone(), RobotData::new(&model));
        push(
            "M(q), CRBA",
            Timed::new(move || {
                bb(crba(&m, &mut d, bb(&q)));
            }),
        );
    }
    {
        let (m, q, qd, t, mut d) = (
            model.clone(),
            q0.clone(),
            qd0.clone(),
            tau.clone(),
            RobotData::new(&model),
        );
        forward_dynamics(&m, &mut d, &q, &qd, &t)?;
        push(
            "forward dynamics (prepare + solve)",
            Timed::new(move || {
                let _ = bb(forward_dynamics(&m, &mut d, bb(&q), bb(&qd), bb(&t)));
            }),
        );
    }
    {
        let (mut q, mut qd) = (q0.clone(), qd0.clone());
        let (q0, qd0) = (q0.clone(), qd0.clone());
        let mut data = RobotData::new(&model);
        let mut rk4 = Rk4::new(n);
        let h = cfg.dt_ns() as f64 * 1e-9 / f64::from(cfg.sim.substeps.max(1));
        let m = model.clone();
        push(
            "plant RK4 step",
            Timed::new(move || {
                q.copy_from(&q0);
                qd.copy_from(&qd0);
                let _ = bb(rk4.step(&m, &mut data, &mut q, &mut qd, &tau, h));
            }),
        );
    }
    let mut plant = Plant::from_config(cfg)?;
    push(
        "plant task state (p, ṗ, Nᵀq̇ for the log)",
        Timed::new(move || {
            bb(plant.task_state());
        }),
    );
    for &(name, kind, cfg, state) in cases {
        // The case's own model: its limits may differ from the arm's.
        let model = cfg.model()?;
        let mut ctrl = kind.build(cfg, &model)?;
        let mut out = ControlOutput::new(&model);
        let (step, q, qd) = (state.step, state.q.clone(), state.qd.clone());
        let t = step as f64 * cfg.dt_ns() as f64 * 1e-9;
        let mut call = move || {
            let inp = ControlInput {
                step,
                t,
                q: &q,
                qd: &qd,
            };
            bb(ctrl.compute(bb(&inp), &mut out)).map(|_| out.saturated)
        };
        let saturated = call()?;
        if name.ends_with(", saturated") && saturated == 0 {
            bail!("{arm}: the state for {name:?} does not saturate any joint");
        }
        push(
            name,
            Timed::new(move || {
                let _ = call();
            }),
        );
    }
    Ok(())
}

/// Arm label of the paper arm's rows in the steps section.
const PAPER_ARM: &str = "paper-3r";
/// Arm labels of the Panda-like rows (pose task, position task).
const PANDA_POSE: &str = "panda-like, pose (m = 6, r = 1)";
const PANDA_POSITION: &str = "panda-like, position (m = 3, r = 4)";

fn step_rows(cfg: &RunConfig, work: &Path, budget: Duration) -> anyhow::Result<Vec<FnRow>> {
    use cosim_common::model::TaskSpace;
    let mut names = Vec::new();
    let mut fns = Vec::new();
    // The paper arm: the lockstep scenario, step 100 (unsaturated) and the first state where
    // eq. 5 exceeds joint 1's limit.
    let (sat, unsat) = run_states(cfg, 100)?;
    let mut cases: Vec<Case<'_>> = vec![
        ("controller nolimit", ControllerKind::Nolimit, cfg, &unsat),
        (
            "controller reconstruct, unsaturated",
            ControllerKind::Reconstruct,
            cfg,
            &unsat,
        ),
        (
            "controller resolved-acceleration",
            ControllerKind::ResolvedAcceleration,
            cfg,
            &unsat,
        ),
    ];
    if let Some(sat) = &sat {
        cases.insert(
            1,
            ("controller clip, saturated", ControllerKind::Clip, cfg, sat),
        );
        cases.push((
            "controller reconstruct, saturated",
            ControllerKind::Reconstruct,
            cfg,
            sat,
        ));
    }
    arm_rows(PAPER_ARM, cfg, &unsat, &cases, &mut names, &mut fns)?;
    // The Panda-like arm, pose and position task: mid-circle, with the URDF's limits
    // (unsaturated), and the same state with panda_joint2 limited to 80 % of the torque eq. 5
    // asks of it there (saturated).
    let urdf = work.join("panda_like.urdf");
    std::fs::write(&urdf, PANDA_URDF)
        .with_context(|| format!("cannot write {}", urdf.display()))?;
    for (arm, task) in [
        (PANDA_POSE, TaskSpace::Pose),
        (PANDA_POSITION, TaskSpace::Position),
    ] {
        let base = panda_cfg(&urdf, task, None)?;
        let (_, state) = run_states(&base, PANDA_STEP)?;
        let model = base.model()?;
        let mut out = ControlOutput::new(&model);
        ControllerKind::Nolimit.build(&base, &model)?.compute(
            &ControlInput {
                step: state.step,
                t: state.step as f64 * base.dt_ns() as f64 * 1e-9,
                q: &state.q,
                qd: &state.qd,
            },
            &mut out,
        )?;
        let limited = panda_cfg(
            &urdf,
            task,
            Some(("panda_joint2", 0.8 * out.tau_raw[1].abs())),
        )?;
        let cases: Vec<Case<'_>> = vec![
            ("controller nolimit", ControllerKind::Nolimit, &base, &state),
            (
                "controller clip, saturated",
                ControllerKind::Clip,
                &limited,
                &state,
            ),
            (
                "controller reconstruct, unsaturated",
                ControllerKind::Reconstruct,
                &base,
                &state,
            ),
            (
                "controller resolved-acceleration",
                ControllerKind::ResolvedAcceleration,
                &base,
                &state,
            ),
            (
                "controller reconstruct, saturated",
                ControllerKind::Reconstruct,
                &limited,
                &state,
            ),
        ];
        arm_rows(arm, &base, &state, &cases, &mut names, &mut fns)?;
    }
    let stats = time_all(&mut fns, budget);
    Ok(names
        .into_iter()
        .zip(stats)
        .map(|((arm, name), stats)| FnRow { arm, name, stats })
        .collect())
}

/// The configuration `base` with its arm replaced by a planar chain of `n` equal links of total
/// reach 0.75 m, unlimited, with gravity; not validated (chains beyond the wire's 16 joints).
fn chain_cfg(base: &RunConfig, n: usize) -> RunConfig {
    let mut cfg = base.clone();
    cfg.set_robot(&RobotModel::uniform_chain(n).expect("valid chain"), 100.0);
    cfg
}

/// Least-squares slope of ln t over ln n.
fn exponent(points: &[(usize, f64)]) -> f64 {
    let xs: Vec<f64> = points.iter().map(|p| (p.0 as f64).ln()).collect();
    let ys: Vec<f64> = points.iter().map(|p| p.1.ln()).collect();
    let m = xs.len() as f64;
    let (mx, my) = (xs.iter().sum::<f64>() / m, ys.iter().sum::<f64>() / m);
    let sxy: f64 = xs.iter().zip(&ys).map(|(x, y)| (x - mx) * (y - my)).sum();
    let sxx: f64 = xs.iter().map(|x| (x - mx).powi(2)).sum();
    if sxx > 0.0 {
        sxy / sxx
    } else {
        f64::NAN
    }
}

fn scaling_rows(base: &RunConfig, budget: Duration) -> anyhow::Result<Vec<ScalingRow>> {
    use std::hint::black_box as bb;
    const DYN_NS: [usize; 5] = [3, 7, 14, 28, 64];
    const CTRL_NS: [usize; 4] = [3, 7, 14, 28];
    let state = |n: usize| {
        (
            DVector::from_fn(n, |i, _| 0.3 + 0.7 * ((i as f64) * 1.3).sin()),
            DVector::from_fn(n, |i, _| 0.5 * ((i as f64) * 0.7 + 0.2).cos()),
            DVector::from_fn(n, |i, _| 2.0 * ((i as f64) * 0.9 + 0.4).sin()),
        )
    };
    // (quantity, expected exponent)
    let quantities: [(&str, f64); 6] = [
        ("M(q), CRBA", 2.0),
        ("h(q, q̇), RNEA", 1.0),
        ("forward dynamics (CRBA + RNEA + Cholesky)", 3.0),
        ("plant RK4 step", 3.0),
        ("controller resolved-acceleration", 2.0),
        ("controller + plant step", 3.0),
    ];
    // (quantity index, n) of each timed function.
    let mut keys: Vec<(usize, usize)> = Vec::new();
    let mut fns = Vec::new();
    for n in DYN_NS {
        let cfg = chain_cfg(base, n);
        let model = cfg.model()?;
        let (q0, qd0, x) = state(n);
        {
            let (m, q0, mut d) = (model.clone(), q0.clone(), RobotData::new(&model));
            keys.push((0, n));
            fns.push(Timed::new(move || {
                bb(crba(&m, &mut d, bb(&q0)));
            }));
        }
        {
            let (m, q0, qd0) = (model.clone(), q0.clone(), qd0.clone());
            let mut d = RobotData::new(&model);
            keys.push((1, n));
            fns.push(Timed::new(move || {
                bb(nonlinear_effects(&m, &mut d, bb(&q0), bb(&qd0)));
            }));
        }
        {
            let (m, q0, qd0, x) = (model.clone(), q0.clone(), qd0.clone(), x.clone());
            let mut d = RobotData::new(&model);
            keys.push((2, n));
            fns.push(Timed::new(move || {
                let _ = bb(forward_dynamics(&m, &mut d, bb(&q0), bb(&qd0), bb(&x)));
            }));
        }
        {
            let (m, q0, qd0, x) = (model.clone(), q0.clone(), qd0.clone(), x.clone());
            let (mut d, mut rk4) = (RobotData::new(&model), Rk4::new(n));
            let (mut q, mut qd) = (q0.clone(), qd0.clone());
            keys.push((3, n));
            fns.push(Timed::new(move || {
                q.copy_from(&q0);
                qd.copy_from(&qd0);
                let _ = bb(rk4.step(&m, &mut d, &mut q, &mut qd, bb(&x), 1e-3));
            }));
        }
        if !CTRL_NS.contains(&n) {
            continue;
        }
        let t = 500.0 * cfg.dt_ns() as f64 * 1e-9;
        for with_plant in [false, true] {
            let mut ctrl = ResolvedAcceleration::new(&cfg, &model)?;
            let mut out = ControlOutput::new(&model);
            let (m, q0, qd0) = (model.clone(), q0.clone(), qd0.clone());
            let (mut d, mut rk4) = (RobotData::new(&model), Rk4::new(n));
            let (mut q, mut qd) = (q0.clone(), qd0.clone());
            let mut call = move || {
                let inp = ControlInput {
                    step: 500,
                    t,
                    q: &q0,
                    qd: &qd0,
                };
                let r = bb(ctrl.compute(bb(&inp), &mut out));
                if with_plant {
                    q.copy_from(&q0);
                    qd.copy_from(&qd0);
                    let _ = bb(rk4.step(&m, &mut d, &mut q, &mut qd, &out.tau, 1e-3));
                }
                r
            };
            call()?;
            keys.push((if with_plant { 5 } else { 4 }, n));
            fns.push(Timed::new(move || {
                let _ = call();
            }));
        }
    }
    let stats = time_all(&mut fns, budget);
    Ok(quantities
        .iter()
        .enumerate()
        .map(|(qi, &(name, expected))| {
            let points: Vec<(usize, f64)> = keys
                .iter()
                .zip(&stats)
                .filter(|((k, _), _)| *k == qi)
                .map(|((_, n), st)| (*n, st.median_ns))
                .collect();
            let pick = |f: &dyn Fn(usize) -> bool| -> Vec<(usize, f64)> {
                points.iter().copied().filter(|p| f(p.0)).collect()
            };
            ScalingRow {
                name: name.into(),
                exponent_7_28: exponent(&pick(&|n| (7..=28).contains(&n))),
                exponent_large: exponent(&pick(&|n| n >= 14)),
                expected,
                points,
            }
        })
        .collect())
}

fn paper_row(env: &Env, reps: u32) -> anyhow::Result<PaperRow> {
    let mut wall_s = Vec::new();
    for i in 0..reps.max(1) {
        let out = env.work.join(format!("paper-{i}"));
        let options = crate::paper::PaperOptions {
            out,
            config: None,
            transport: crate::supervisor::TransportKind::Ipc,
            force: false,
        };
        let t0 = Instant::now();
        let report = crate::paper::run_paper(&options)?;
        wall_s.push(t0.elapsed().as_secs_f64());
        if !report.figure_errors.is_empty() {
            eprintln!(
                "cosim bench: warning: figures not written: {}",
                report.figure_errors.join("; ")
            );
        }
    }
    let mut sorted = wall_s.clone();
    sorted.sort_by(f64::total_cmp);
    Ok(PaperRow {
        median_s: sorted[sorted.len() / 2],
        wall_s,
    })
}

// ---------------------------------------------------------------------------------------------
// Report.

fn machine(taskset: bool) -> Machine {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let cpu_model = cpuinfo
        .lines()
        .find_map(|l| {
            l.strip_prefix("model name")
                .and_then(|r| r.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into());
    Machine {
        cpus: std::thread::available_parallelism().map_or(1, usize::from),
        cpu_model,
        kernel: std::fs::read_to_string("/proc/sys/kernel/osrelease")
            .map(|s| s.trim().to_string())
            .unwrap_or_else(|_| "unknown".into()),
        taskset,
    }
}

/// UTC date and time, `YYYY-MM-DD hh:mm UTC`.
fn utc_now() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let (days, rem) = (secs / 86_400, secs % 86_400);
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02} {:02}:{:02} UTC",
        rem / 3600,
        (rem % 3600) / 60
    )
}

fn find_fn<'a>(rows: &'a [FnRow], arm: &str, name: &str) -> Option<&'a FnRow> {
    rows.iter().find(|r| r.arm == arm && r.name == name)
}

fn targets(r: &BenchReport) -> Vec<TargetRow> {
    let mut t = Vec::new();
    let us = |ns: f64| format!("{:.2} µs", ns * 1e-3);
    // Two-process rate ≥ 50 % of in-process: the default strategy (hybrid) and the best.
    for pinned in [false, true] {
        let rows: Vec<_> = r
            .lockstep
            .iter()
            .filter(|x| x.pinned == pinned && x.wait != "-" && x.recorder == "times")
            .collect();
        if rows.is_empty() {
            continue;
        }
        let pin = if pinned { "pinned" } else { "unpinned" };
        if let Some(h) = rows.iter().find(|x| x.wait == "hybrid") {
            t.push(TargetRow {
                target: format!("two-process rate ≥ 50 % of in-process (default hybrid, {pin})"),
                measured: format!(
                    "{:.0} % of the steps/s ({:.0} % from medians)",
                    100.0 * h.ratio_to_in_process,
                    100.0 * h.median_ratio_to_in_process
                ),
                met: h.ratio_to_in_process >= 0.5,
            });
        }
        if let Some(b) = rows
            .iter()
            .max_by(|a, b| a.ratio_to_in_process.total_cmp(&b.ratio_to_in_process))
        {
            t.push(TargetRow {
                target: format!(
                    "two-process rate ≥ 50 % of in-process (best: {}, {pin})",
                    b.wait
                ),
                measured: format!(
                    "{:.0} % of the steps/s ({:.0} % from medians)",
                    100.0 * b.ratio_to_in_process,
                    100.0 * b.median_ratio_to_in_process
                ),
                met: b.ratio_to_in_process >= 0.5,
            });
        }
    }
    if let Some(c) = find_fn(&r.steps, PAPER_ARM, "controller reconstruct, saturated") {
        t.push(TargetRow {
            target: "controller step (KDC + reconstruction, saturated) ≤ 2 µs, paper arm".into(),
            measured: us(c.stats.median_ns),
            met: c.stats.median_ns <= 2000.0,
        });
    }
    if let Some(c) = find_fn(&r.steps, PAPER_ARM, "plant RK4 step") {
        t.push(TargetRow {
            target: "plant RK4 step ≤ 1 µs, paper arm".into(),
            measured: us(c.stats.median_ns),
            met: c.stats.median_ns <= 1000.0,
        });
    }
    // One RK4 step against the published figures of Pinocchio and MuJoCo (3R, 7-DOF).
    for (arm, label, pinocchio, mujoco) in [
        (PAPER_ARM, "paper arm", 1400.0, 3300.0),
        (PANDA_POSE, "7-DOF arm", 3700.0, 6000.0),
    ] {
        if let Some(c) = find_fn(&r.steps, arm, "plant RK4 step") {
            for (who, ns) in [("Pinocchio", pinocchio), ("MuJoCo", mujoco)] {
                t.push(TargetRow {
                    target: format!("plant RK4 step < {who}'s {:.1} µs, {label}", ns * 1e-3),
                    measured: us(c.stats.median_ns),
                    met: c.stats.median_ns < ns,
                });
            }
        }
    }
    // The slowest KDC step of the 7-DOF arm (either task space, saturated or not).
    if let Some(c) = r
        .steps
        .iter()
        .filter(|x| {
            x.arm.starts_with("panda-like")
                && x.name.starts_with("controller ")
                && x.name != "controller resolved-acceleration"
        })
        .max_by(|a, b| a.stats.median_ns.total_cmp(&b.stats.median_ns))
    {
        t.push(TargetRow {
            target: "controller step ≤ 8 µs, 7-DOF arm (slowest KDC row)".into(),
            measured: format!(
                "{} ({}, {})",
                us(c.stats.median_ns),
                c.name.trim_start_matches("controller "),
                c.arm
            ),
            met: c.stats.median_ns <= 8000.0,
        });
    }
    if let Some(p) = &r.paper {
        t.push(TargetRow {
            target: "`cosim paper` end to end ≤ 1 s".into(),
            measured: format!("{:.2} s (median of {})", p.median_s, p.wall_s.len()),
            met: p.median_s <= 1.0,
        });
    }
    for s in &r.scaling {
        t.push(TargetRow {
            target: format!("{}: growth ≤ O(n^{})", s.name, s.expected),
            measured: format!(
                "n^{:.2} (n = 7..28), n^{:.2} (n ≥ 14)",
                s.exponent_7_28, s.exponent_large
            ),
            met: s.exponent_7_28.max(s.exponent_large) <= s.expected + 0.25,
        });
    }
    t
}

fn run_bench(args: &BenchArgs) -> anyhow::Result<BenchReport> {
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
    cosim_controller::cli::parse_kind(&args.controller)?;
    let taskset = has_taskset();
    let env = Env {
        exe: std::env::current_exe().context("cannot locate the cosim executable")?,
        work: work.clone(),
        config: config.clone(),
        taskset,
        cpus: std::thread::available_parallelism().map_or(1, usize::from),
    };
    let budget = Duration::from_secs_f64(args.fn_time.clamp(0.01, 10.0));
    let mut report = BenchReport {
        date,
        command: std::env::args().collect::<Vec<_>>().join(" "),
        machine: machine(taskset),
        scenario: format!(
            "{} with controller {}, {} steps of {} s per run, {} runs per row",
            config.display(),
            args.controller,
            cfg.steps(),
            cfg.sim.dt,
            args.reps.max(1)
        ),
        lockstep: vec![],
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
        report.lockstep = transport_rows(&env, args, "inprocess", ["plant", "controller"], false)?;
    }
    if has(Section::LockstepLog) {
        eprintln!("cosim bench: lockstep runs writing log.csv …");
        let rows = transport_rows(&env, args, "inprocess", ["plant", "controller"], true)?;
        report.lockstep.extend(rows);
    }
    if has(Section::Breakdown) {
        eprintln!("cosim bench: breakdown of the lockstep step …");
        report.breakdown = breakdown_rows(&env, args)?;
    }
    if has(Section::Pingpong) {
        eprintln!("cosim bench: ping-pong …");
        report.pingpong = transport_rows(
            &env,
            args,
            "echo-inprocess",
            ["echo-plant", "echo-controller"],
            false,
        )?;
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
        report.paper = Some(paper_row(&env, args.paper_reps)?);
    }
    report.targets = targets(&report);
    if temporary {
        let _ = std::fs::remove_dir_all(&work);
    }
    Ok(report)
}

/// The report as Markdown tables.
pub fn render_markdown(r: &BenchReport) -> String {
    let mut s = String::new();
    let us = |ns: f64| format!("{:.2}", ns * 1e-3);
    let _ = writeln!(s, "## cosim bench, {}\n", r.date);
    let _ = writeln!(s, "Command: `{}`  ", r.command);
    let _ = writeln!(
        s,
        "Machine: {} CPUs, {}, Linux {}{}\n",
        r.machine.cpus,
        r.machine.cpu_model,
        r.machine.kernel,
        if r.machine.taskset {
            ""
        } else {
            " (no taskset: no pinned rows)"
        }
    );
    let transport_table = |s: &mut String, rows: &[TransportRow], unit: &str, ratio: bool| {
        let _ = writeln!(
            s,
            "| transport | wait | pinned | plant records | median [µs] | p99 [µs] | {unit}/s | ratio to in-process (rates) | ratio (medians) |"
        );
        let _ = writeln!(s, "|---|---|---|---|---:|---:|---:|---:|---:|");
        for x in rows {
            let ratio = if ratio {
                format!(
                    "{:.0} % | {:.0} %",
                    100.0 * x.ratio_to_in_process,
                    100.0 * x.median_ratio_to_in_process
                )
            } else {
                "– | –".into()
            };
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {:.0} | {ratio} |",
                x.transport,
                x.wait,
                if x.pinned { "yes" } else { "no" },
                x.recorder,
                us(x.stats.median_ns),
                us(x.stats.p99_ns),
                x.per_second,
            );
        }
        s.push('\n');
    };
    if !r.lockstep.is_empty() {
        let _ = writeln!(s, "### Whole lockstep runs\n\n{}.\n", r.scenario);
        transport_table(&mut s, &r.lockstep, "steps", true);
    }
    if !r.breakdown.is_empty() {
        let _ = writeln!(
            s,
            "### Where a lockstep step goes (medians [µs]; each side timed between its receive and its send)\n"
        );
        let _ = writeln!(
            s,
            "| transport | wait | pinned | step | plant busy | controller busy | transport and waking |"
        );
        let _ = writeln!(s, "|---|---|---|---:|---:|---:|---:|");
        for x in &r.breakdown {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} |",
                x.transport,
                x.wait,
                if x.pinned { "yes" } else { "no" },
                us(x.step_ns),
                us(x.plant_ns),
                us(x.controller_ns),
                us(x.transport_ns)
            );
        }
        s.push('\n');
    }
    if !r.pingpong.is_empty() {
        let _ = writeln!(
            s,
            "### Transport alone (state → command round trip, peer answers at once)\n"
        );
        transport_table(&mut s, &r.pingpong, "round trips", false);
    }
    if !r.steps.is_empty() {
        let _ = writeln!(
            s,
            "### Per-step work per arm (median and p99 of batch means)\n"
        );
        let _ = writeln!(s, "| arm | step | median [µs] | p99 [µs] |");
        let _ = writeln!(s, "|---|---|---:|---:|");
        for x in &r.steps {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} |",
                x.arm,
                x.name,
                us(x.stats.median_ns),
                us(x.stats.p99_ns)
            );
        }
        s.push('\n');
    }
    if !r.scaling.is_empty() {
        let _ = writeln!(
            s,
            "### Scaling with n, planar chains (median per call [µs]; exponent p of t ∝ nᵖ)\n"
        );
        let mut ns: Vec<usize> = r
            .scaling
            .iter()
            .flat_map(|x| x.points.iter().map(|p| p.0))
            .collect();
        ns.sort_unstable();
        ns.dedup();
        let _ = write!(s, "| quantity |");
        for n in &ns {
            let _ = write!(s, " n = {n} |");
        }
        let _ = writeln!(s, " p (n = 7..28) | p (n ≥ 14) | expected |");
        let _ = writeln!(s, "|---|{}---:|---:|---:|", "---:|".repeat(ns.len()));
        for x in &r.scaling {
            let _ = write!(s, "| {} |", x.name);
            for n in &ns {
                match x.points.iter().find(|p| p.0 == *n) {
                    Some(p) => {
                        let _ = write!(s, " {} |", us(p.1));
                    }
                    None => s.push_str(" – |"),
                }
            }
            let _ = writeln!(
                s,
                " {:.2} | {:.2} | {} |",
                x.exponent_7_28, x.exponent_large, x.expected
            );
        }
        s.push('\n');
    }
    if let Some(p) = &r.paper {
        let _ = writeln!(
            s,
            "### `cosim paper` end to end (three scenarios, six processes, figures)\n"
        );
        let _ = writeln!(s, "| runs | median [s] | each [s] |");
        let _ = writeln!(s, "|---:|---:|---|");
        let each: Vec<String> = p.wall_s.iter().map(|w| format!("{w:.3}")).collect();
        let _ = writeln!(
            s,
            "| {} | {:.3} | {} |\n",
            p.wall_s.len(),
            p.median_s,
            each.join(", ")
        );
    }
    if !r.targets.is_empty() {
        let _ = writeln!(s, "### Targets\n");
        let _ = writeln!(s, "| target | measured | |");
        let _ = writeln!(s, "|---|---|---|");
        for t in &r.targets {
            let _ = writeln!(
                s,
                "| {} | {} | {} |",
                t.target,
                t.measured,
                if t.met { "met" } else { "missed" }
            );
        }
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[test]
    fn stats_and_exponent() {
        let mut v: Vec<f64> = (1..=100).map(f64::from).collect();
        let s = Stats::of(&mut v);
        assert_eq!(s.count, 100);
        assert_eq!(s.median_ns, 51.0);
        assert_eq!(s.p99_ns, 99.0);
        assert!((s.mean_ns - 50.5).abs() < 1e-12);
        let pts: Vec<_> = [3usize, 7, 14, 28]
            .iter()
            .map(|&n| (n, 5.0 * (n as f64).powi(3)))
            .collect();
        assert!((exponent(&pts) - 3.0).abs() < 1e-9);
    }

    #[test]
    fn dates_are_civil() {
        let d = utc_now();
        assert_eq!(d.len(), "2026-01-01 00:00 UTC".len(), "{d}");
        assert!(d.starts_with("20"), "{d}");
    }

    #[test]
    fn arguments_parse() {
        let cli = crate::cli::Cli::try_parse_from([
            "cosim",
            "bench",
            "--wait",
            "spin,block",
            "--only",
            "lockstep,paper",
            "--pin",
            "off",
        ])
        .unwrap();
        let crate::cli::Cmd::Bench(b) = cli.cmd else {
            panic!("not the bench command")
        };
        assert_eq!(b.wait, [WaitStrategy::Spin, WaitStrategy::Block]);
        assert_eq!(b.only, [Section::Lockstep, Section::Paper]);
        assert_eq!(b.pin, Pinning::Off);
        assert!(crate::cli::Cli::try_parse_from(["cosim", "bench", "--wait", "poll"]).is_err());
    }
}
