//! The measured side of `cosim bench`: a child process that runs one lockstep run (in process,
//! or one side of two processes over iceoryx2) or one ping-pong, times it, and writes the
//! samples back as JSON. The parent describes the child's work in a [`ChildSpec`], passed as
//! one JSON argument.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context;
use cosim_common::formats::config::RunConfig;
use cosim_common::msg::{Header, JointCommand, MsgKind, PlantState};
use cosim_common::physics::model::RobotModel;
use cosim_common::transport::{
    open_controller_link, open_plant_link, ControllerLink, LinkOptions, PlantLink, TransportError,
    TransportKind,
};
use cosim_common::wait::WaitStrategy;
use cosim_controller::inprocess::InProcessLink;
use cosim_controller::runtime::{ControllerRuntime, Timeouts};
use cosim_plant::output::{Event, Recorder, RunOutputs, StepRecord};
use cosim_plant::PlantSpec;
use serde::{Deserialize, Serialize};

/// What a child process does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ChildRole {
    /// An in-process lockstep run.
    Inprocess,
    /// The plant of a two-process lockstep run.
    Plant,
    /// The controller of a two-process lockstep run.
    Controller,
    /// In-process ping-pong through a trait object.
    EchoInprocess,
    /// The plant-like side of the iceoryx2 ping-pong.
    EchoPlant,
    /// The controller-like side of the iceoryx2 ping-pong (answers at once).
    EchoController,
}

impl ChildRole {
    /// The role's name in file names.
    pub fn name(self) -> &'static str {
        match self {
            Self::Inprocess => "inprocess",
            Self::Plant => "plant",
            Self::Controller => "controller",
            Self::EchoInprocess => "echo-inprocess",
            Self::EchoPlant => "echo-plant",
            Self::EchoController => "echo-controller",
        }
    }
}

/// The work of one child process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChildSpec {
    /// What the child does.
    pub role: ChildRole,
    /// Run id (names the iceoryx2 services; both sides of a pair get the same).
    pub run: String,
    /// Configuration of the lockstep run.
    pub config: PathBuf,
    /// Controller of the lockstep run, by name.
    pub controller: String,
    /// Waiting strategy of the iceoryx2 links, by name.
    pub wait: String,
    /// Round trips of a ping-pong.
    pub pingpong_trips: u64,
    /// Where the child writes its [`ChildResult`].
    pub result: PathBuf,
    /// The plant of a lockstep run writes `log.csv` under this directory.
    pub log_dir: Option<PathBuf>,
    /// Each side of a lockstep run also times how long it is busy per step.
    pub timed_links: bool,
}

/// What a child writes back: every timed interval, ns.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ChildResult {
    /// Step (or round-trip) times.
    pub samples_ns: Vec<f64>,
    /// With [`ChildSpec::timed_links`]: per step, the time this side was busy between
    /// receiving and sending (the plant: from the command to the next state; the controller:
    /// from the state to the command).
    pub busy_ns: Vec<f64>,
}

/// Runs the child described by `spec` (a [`ChildSpec`] as JSON) and writes its result.
pub fn run_child(spec: &str) -> anyhow::Result<()> {
    let spec: ChildSpec =
        serde_json::from_str(spec).context("a bench child needs its work as a JSON ChildSpec")?;
    let result = measure(&spec)?;
    std::fs::write(&spec.result, serde_json::to_string(&result)?)
        .with_context(|| format!("cannot write {}", spec.result.display()))?;
    Ok(())
}

fn measure(spec: &ChildSpec) -> anyhow::Result<ChildResult> {
    let wait: WaitStrategy = spec
        .wait
        .parse()
        .map_err(|e| anyhow::anyhow!("bench child: {e}"))?;
    // The links the product opens: the transport factory's, over iceoryx2 between processes.
    let opts = LinkOptions {
        wait,
        ..LinkOptions::default()
    };
    let transport = TransportKind::Iceoryx2;
    let id = spec.run.clone();
    let mut result = ChildResult::default();
    match spec.role {
        ChildRole::Inprocess | ChildRole::Plant | ChildRole::Controller => {
            let cfg = RunConfig::from_file(&spec.config)?;
            let model = cfg.model()?;
            let kind = cosim_controller::cli::parse_kind(&spec.controller)?;
            if spec.role == ChildRole::Controller {
                let mut rt = ControllerRuntime::new(&cfg, &model, kind)?;
                let mut link = open_controller_link(transport, &id, &opts)?;
                let timeouts = Timeouts::from_config(&cfg);
                let answered = if spec.timed_links {
                    let mut timed = TimedControllerLink::new(&mut *link, cfg.steps());
                    let r = cosim_controller::runtime::run(&mut rt, &mut timed, timeouts);
                    result.busy_ns.extend(timed.busy_ns);
                    r
                } else {
                    cosim_controller::runtime::run(&mut rt, &mut *link, timeouts)
                };
                answered.map_err(|e| anyhow::anyhow!("{e}"))?;
            } else {
                let mut inproc;
                let mut iox;
                let link: &mut dyn PlantLink = if spec.role == ChildRole::Inprocess {
                    let rt = ControllerRuntime::new(&cfg, &model, kind)?;
                    inproc = InProcessLink::new(rt, id.clone());
                    &mut inproc
                } else {
                    iox = open_plant_link(transport, &id, &opts)?;
                    &mut *iox
                };
                let log = spec.log_dir.as_ref().map(|d| d.join(&id));
                let mut rec = TimingRecorder::new(&cfg, log.as_deref(), &id)?;
                let plant = PlantSpec::new(id, cfg.clone());
                if spec.timed_links {
                    let mut timed = TimedPlantLink::new(link, cfg.steps());
                    cosim_plant::run_lockstep(&plant, &mut timed, &mut rec)?;
                    result.busy_ns.extend(timed.busy_ns);
                } else {
                    cosim_plant::run_lockstep(&plant, link, &mut rec)?;
                }
                result.samples_ns.extend(rec.samples_ns);
            }
        }
        ChildRole::EchoInprocess => {
            result.samples_ns = echo_in_process(spec.pingpong_trips);
        }
        ChildRole::EchoPlant => {
            let mut link = open_plant_link(transport, &id, &opts)?;
            result.samples_ns = echo_plant(&mut *link, spec.pingpong_trips.max(1))?;
        }
        ChildRole::EchoController => {
            let mut link = open_controller_link(transport, &id, &opts)?;
            echo_controller(&mut *link)?;
        }
    }
    Ok(result)
}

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

    fn controller_compute(&mut self, seconds: f64) {
        if let Some(o) = &mut self.inner {
            o.controller_compute(seconds);
        }
    }
}

/// The ping-pong's handshake header (both sides use the same; the links do not judge it).
fn echo_hello() -> Header {
    Header::for_run(&RobotModel::paper_3r(), 1_000_000)
}

const ECHO_TIMEOUT: Duration = Duration::from_secs(20);

/// Plant-like side: `trips` round trips state → command, each timed.
fn echo_plant(link: &mut dyn PlantLink, trips: u64) -> Result<Vec<f64>, TransportError> {
    let hello = echo_hello();
    link.connect(&PlantState::zeroed(hello), Instant::now() + ECHO_TIMEOUT)?;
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
    link.connect(&JointCommand::zeroed(hello), Instant::now() + ECHO_TIMEOUT)?;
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
    fn connect(
        &mut self,
        hello: &PlantState,
        _deadline: Instant,
    ) -> Result<JointCommand, TransportError> {
        Ok(JointCommand::zeroed(hello.header))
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
    fn ready_for_next_controller(&mut self) -> bool {
        false
    }
    fn controller_taken_back(&mut self) {}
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
    fn connect(
        &mut self,
        hello: &PlantState,
        deadline: Instant,
    ) -> Result<JointCommand, TransportError> {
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
    fn ready_for_next_controller(&mut self) -> bool {
        self.inner.ready_for_next_controller()
    }
    fn controller_taken_back(&mut self) {
        self.inner.controller_taken_back()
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
    fn connect(
        &mut self,
        hello: &JointCommand,
        deadline: Instant,
    ) -> Result<PlantState, TransportError> {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_child_spec_survives_its_trip_through_json() {
        let spec = ChildSpec {
            role: ChildRole::EchoPlant,
            run: "bench-1-2".into(),
            config: "/tmp/paper.toml".into(),
            controller: "reconstruct".into(),
            wait: "spin".into(),
            pingpong_trips: 300,
            result: "/tmp/r.json".into(),
            log_dir: None,
            timed_links: true,
        };
        let text = serde_json::to_string(&spec).unwrap();
        assert!(text.contains("\"echo-plant\""), "{text}");
        assert_eq!(serde_json::from_str::<ChildSpec>(&text).unwrap(), spec);
    }

    #[test]
    fn the_in_process_ping_pong_gives_one_sample_per_thousand_trips() {
        let s = echo_in_process(3000);
        assert_eq!(s.len(), 3);
        assert!(s.iter().all(|&x| x > 0.0), "{s:?}");
        assert_eq!(echo_in_process(10).len(), 1);
    }

    #[test]
    fn a_child_without_a_spec_says_what_it_needs() {
        let e = run_child("--role plant").unwrap_err();
        assert!(format!("{e:#}").contains("ChildSpec"), "{e:#}");
    }
}
