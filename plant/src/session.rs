//! The plant side of a run in lockstep: handshake, the step loop, command validation and the
//! fallback policies, and the end of the run.
//!
//! (About 770 lines of code and 200 of tests in one file on purpose: `Session` is what the
//! lockstep loop here, the real-time loop (`realtime`) and `replay` share, and its handshake,
//! hand-over, classification of commands and fallbacks work on one set of private fields; the
//! tests of those rules sit beside them. The lockstep loop with its `[effects]` queue, about
//! 120 lines, is the part only this mode uses.)

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use std::collections::VecDeque;

use cosim_common::formats::config::{EffectsConfig, MissPolicy, RunConfig};
use cosim_common::msg::{
    controller_tag, is_task_scale, new_token, Header, JointCommand, ModelDigests, MsgKind,
    PlantState, MAX_DOF, PROTOCOL_VERSION,
};
use cosim_common::transport::{PlantLink, TransportError};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::output::{Event, Recorder, StepRecord};
use crate::{Plant, PlantError};

/// Set by a SIGINT/SIGTERM handler (the plant process installs one): the plant stops at the next step, or within
/// one wait slice of a blocking wait, keeping its outputs.
pub use cosim_common::transport::STOP;

/// Everything a plant run needs besides the link and the recorder.
#[derive(Debug, Clone)]
pub struct PlantSpec {
    /// Run id (for messages).
    pub run_id: String,
    /// Configuration (limits already removed if asked).
    pub cfg: RunConfig,
    /// Wait for the controller to appear.
    pub connect_timeout: Duration,
    /// Wait for each command (lockstep).
    pub step_timeout: Duration,
    /// Stop when this process is no longer our parent (set by the launcher).
    pub parent: Option<u32>,
    /// Where the run's processes run and how they wait, for `summary.json` (set by the
    /// launcher).
    pub placement: Option<cosim_common::placement::Placement>,
    /// Show nothing on stderr while running: no progress bar, no line about waiting for a
    /// controller ([`crate::output::progress`]).
    pub quiet: bool,
}

impl PlantSpec {
    /// A spec with the timeouts of the configuration.
    pub fn new(run_id: impl Into<String>, cfg: RunConfig) -> Self {
        Self {
            run_id: run_id.into(),
            connect_timeout: Duration::from_secs_f64(cfg.transport.connect_timeout),
            step_timeout: Duration::from_secs_f64(cfg.transport.step_timeout),
            parent: None,
            placement: None,
            quiet: false,
            cfg,
        }
    }
}

/// Counts of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RunStats {
    /// Control steps integrated.
    pub steps: u64,
    /// Commands for an earlier step (duplicates, late answers) that were skipped.
    pub stale_commands: u64,
    /// Steps integrated with a fallback torque.
    pub fallback_steps: u64,
    /// Messages not from the run's controller that were ignored.
    pub foreign_messages: u64,
}

/// Why a command was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    /// A NaN or infinite torque.
    NonFinite,
    /// `dof` differs from the model's.
    WrongDof,
    /// Protocol version, task dimension, period or model hash differ from the handshake.
    WrongHeader,
    /// It answers a step that has not been published yet.
    FutureStep,
    /// The `kind` field holds no known value.
    UnknownKind,
    /// `End` is the plant's to send.
    UnexpectedEnd,
    /// A task scale outside [0, 1] or NaN.
    BadTaskScale,
}

impl Rejection {
    /// All reasons, in the order of the summary.
    pub const ALL: [Rejection; 7] = [
        Self::NonFinite,
        Self::WrongDof,
        Self::WrongHeader,
        Self::FutureStep,
        Self::UnknownKind,
        Self::UnexpectedEnd,
        Self::BadTaskScale,
    ];

    /// Short name used in the summary and events.log.
    pub fn name(self) -> &'static str {
        match self {
            Self::NonFinite => "non_finite_torque",
            Self::WrongDof => "wrong_dof",
            Self::WrongHeader => "wrong_header",
            Self::FutureStep => "future_step",
            Self::UnknownKind => "unknown_kind",
            Self::UnexpectedEnd => "unexpected_end",
            Self::BadTaskScale => "bad_task_scale",
        }
    }
}

/// What to do with a received command while step `k` is pending.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// Apply it.
    Apply,
    /// A repeated handshake reply: ignore.
    Skip,
    /// It answers an earlier step: ignore and count.
    Stale,
    /// It cannot be applied: count, log, and use the fallback policy for this step.
    Reject(Rejection, String),
    /// The controller gave up.
    Abort(u64),
    /// Not from this run's controller (another run token or controller token): ignore, count
    /// and log, and go on waiting for the real command.
    Foreign(String),
}

/// Whose a message is, by its two tokens (docs/protocol.md, "Run token"): the one rule the
/// plant's loops, its hand-over and its waits for an acknowledgement apply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sender {
    /// The controller bound to the run (token `controller`).
    Bound,
    /// Another controller of this run: a restarted one, or the next one of a hand-over.
    Other,
    /// Not a controller of this run: another run token, a controller token of 0 (never a
    /// controller's), or the tag the plant sends (a copy of one of its own headers).
    Foreign,
}

/// Who sent a message with header `h`, against the run's header `hello` (whose controller
/// token is the plant's tag) and the token `controller` of the bound controller (0: none).
pub fn sender(h: &Header, hello: &Header, controller: u64) -> Sender {
    if h.run_token != hello.run_token
        || h.controller_token == 0
        || h.controller_token == hello.controller_token
    {
        Sender::Foreign
    } else if h.controller_token == controller {
        Sender::Bound
    } else {
        Sender::Other
    }
}

/// Decides what a command received while step `k` is pending means, against the run's
/// handshake header `hello` and the token `controller` of the controller bound at the
/// handshake. A message without both tokens is [`Verdict::Foreign`] whatever its kind, so
/// neither a stray command nor an `Abort` of another process acts on the run. Never panics,
/// whatever the bytes.
pub fn classify(cmd: &JointCommand, k: u64, hello: &Header, controller: u64) -> Verdict {
    let h = &cmd.header;
    if sender(h, hello, controller) != Sender::Bound {
        return Verdict::Foreign(foreign_detail(h));
    }
    match h.msg_kind() {
        Some(MsgKind::Step) => {}
        Some(MsgKind::Hello) => return Verdict::Skip,
        Some(MsgKind::Abort) => return Verdict::Abort(h.step),
        Some(MsgKind::End) => {
            return Verdict::Reject(Rejection::UnexpectedEnd, "End from the controller".into())
        }
        None => return Verdict::Reject(Rejection::UnknownKind, format!("kind {}", h.kind)),
    }
    if h.protocol != PROTOCOL_VERSION {
        return Verdict::Reject(
            Rejection::WrongHeader,
            format!("protocol {} (expected {PROTOCOL_VERSION})", h.protocol),
        );
    }
    if h.dof != hello.dof {
        return Verdict::Reject(
            Rejection::WrongDof,
            format!("dof {} (model has {})", h.dof, hello.dof),
        );
    }
    if (h.task_dim, h.dt_ns, h.model_hash) != (hello.task_dim, hello.dt_ns, hello.model_hash) {
        return Verdict::Reject(
            Rejection::WrongHeader,
            format!(
                "task_dim {}, dt_ns {}, model hash {:#x} differ from the handshake",
                h.task_dim, h.dt_ns, h.model_hash
            ),
        );
    }
    if h.step < k {
        return Verdict::Stale;
    }
    if h.step > k {
        return Verdict::Reject(
            Rejection::FutureStep,
            format!("answers step {} while {k} is pending", h.step),
        );
    }
    let n = (hello.dof as usize).min(MAX_DOF);
    if let Some(i) = (0..n).find(|&i| !cmd.tau[i].is_finite()) {
        return Verdict::Reject(
            Rejection::NonFinite,
            format!("torque {} on joint {}", cmd.tau[i], i + 1),
        );
    }
    // A command that does not report a scale is not judged by what its field holds.
    if let Some((s, _)) = cmd
        .reported_allocation()
        .filter(|(s, _)| !is_task_scale(*s))
    {
        return Verdict::Reject(
            Rejection::BadTaskScale,
            format!("task scale {s} (must be within [0, 1])"),
        );
    }
    Verdict::Apply
}

/// How a message that is not the peer's is described in events.log.
pub fn foreign_detail(h: &Header) -> String {
    format!(
        "kind {}, step {}, run token {:#018x}, controller token {:#018x}",
        h.kind, h.step, h.run_token, h.controller_token
    )
}

/// What arrived for the pending step, after skipping repeated Hellos and stale commands.
// The command travels by value on the stack; boxing it would allocate at every step.
#[allow(clippy::large_enum_variant)]
pub(crate) enum Received {
    /// A command to apply.
    Command(JointCommand),
    /// A rejected command (already counted and logged); the details.
    Rejected(String),
    /// The controller gave up at this step.
    Aborted(u64, Option<String>),
    /// The link failed or the deadline passed.
    Link(TransportError),
}

/// State of one run shared by the lockstep and real-time loops: the plant, the record being
/// built and the fallback bookkeeping.
pub(crate) struct Session {
    pub plant: Plant,
    pub hello: Header,
    /// The model's part digests, sent in every `Hello` (docs/protocol.md, section 4.2).
    pub parts: ModelDigests,
    pub record: StepRecord,
    pub stats: RunStats,
    pub fallback: [f64; MAX_DOF],
    pub damping: f64,
    pub n: usize,
    pub log_every: u64,
    /// Token of the controller bound at the handshake (or at its rejoin); 0 before.
    pub controller: u64,
    /// Whether `record` holds a completed step the recorder has not had yet.
    unrecorded: bool,
    /// The compute time the command of `record`'s step reported, ns (0: none); not part of
    /// the record, which is deterministic.
    compute_ns: u32,
    parent: Option<u32>,
}

impl Session {
    pub fn new(spec: &PlantSpec) -> Result<Self, PlantError> {
        let plant = Plant::from_config(&spec.cfg).map_err(|e| PlantError::BadCommand {
            step: 0,
            reason: e.to_string(),
        })?;
        let model = plant.model();
        let (n, r) = (model.dof(), model.redundancy());
        Ok(Self {
            hello: Header {
                run_token: new_token(),
                ..Header::for_run(model, spec.cfg.dt_ns())
            },
            parts: ModelDigests::of(model),
            controller: 0,
            unrecorded: false,
            compute_ns: 0,
            record: StepRecord::new(n, model.task_dim(), r),
            stats: RunStats::default(),
            fallback: [0.0; MAX_DOF],
            damping: spec.cfg.plant.damping,
            n,
            log_every: spec.cfg.output.log_every,
            parent: spec.parent,
            plant,
        })
    }

    /// The `Hello` that invites a controller to drive the run from `step` on: the run token,
    /// no controller bound, the model's part digests.
    pub fn invitation(&self, step: u64) -> PlantState {
        PlantState::hello(
            Header {
                controller_token: 0,
                ..Header::with(&self.hello, MsgKind::Hello, step)
            },
            &self.parts,
        )
    }

    /// Checks a controller's `Hello` against the run's; a model mismatch names the parts.
    pub fn check_hello(&self, peer: &JointCommand) -> Result<(), PlantError> {
        self.hello
            .check_peer_hello(
                &self.parts,
                &peer.header,
                &peer.model_digests(),
                "plant",
                "controller",
            )
            .map_err(PlantError::from)
    }

    /// Binds the run to the controller whose token is `c`: only its commands apply from now
    /// on, and the plant's messages carry [`controller_tag`]`(c)`.
    pub fn bind(&mut self, c: u64) {
        self.controller = c;
        self.hello.controller_token = controller_tag(c);
    }

    /// Handshake: connects, binds the controller that answered, checks it, and refuses a
    /// mismatch (after telling the peer). Records the controller's name
    /// ([`Event::ControllerBound`] at step 0).
    pub fn handshake(
        &mut self,
        link: &mut dyn PlantLink,
        deadline: Instant,
        rec: &mut dyn Recorder,
    ) -> Result<(), PlantError> {
        self.take_controller(link, 0, deadline, rec)
    }

    /// Hands the run over at step `k` (`[[handover]]`): tells the controller driving it that
    /// the run ended for it (`End` at step `k`), waits for its acknowledgement, then connects
    /// the next controller, which drives from step `k` on.
    pub fn hand_over(
        &mut self,
        link: &mut dyn PlantLink,
        k: u64,
        deadline: Instant,
        rec: &mut dyn Recorder,
    ) -> Result<(), PlantError> {
        link.send_state(&PlantState::zeroed(Header::with(
            &self.hello,
            MsgKind::End,
            k,
        )))
        .map_err(|e| PlantError::from_link(k, e))?;
        self.linger(link, Instant::now() + LINGER);
        self.take_controller(link, k, deadline, rec)?;
        // The next controller builds its null basis from state k, as the log's does now.
        self.plant.restart_null_basis();
        Ok(())
    }

    /// Invites a controller to drive from step `k`, binds the first that answers (never the
    /// one bound before), checks its Hello and refuses a mismatch (after telling it).
    fn take_controller(
        &mut self,
        link: &mut dyn PlantLink,
        k: u64,
        deadline: Instant,
        rec: &mut dyn Recorder,
    ) -> Result<(), PlantError> {
        let invitation = self.invitation(k);
        let previous = self.controller;
        let reply = loop {
            let reply = cosim_common::transport::connect_with_notice(
                deadline,
                |until| link.connect(&invitation, until),
                || rec.waiting_for_controller(k),
            )
            .map_err(|e| PlantError::from_link(k, e))?;
            // A late Hello reply of the controller handed over from is not the next one.
            if previous == 0 || reply.header.controller_token != previous {
                break reply;
            }
            if Instant::now() >= deadline {
                return Err(PlantError::BadCommand {
                    step: k,
                    reason: "no other controller answered the hand-over's Hello".into(),
                });
            }
        };
        let peer = reply.header;
        self.bind(peer.controller_token);
        if peer.msg_kind() == Some(MsgKind::Abort) {
            return Err(PlantError::ControllerAborted {
                step: peer.step,
                reason: None,
            });
        }
        let checked = if peer.controller_token == 0 {
            Err(PlantError::BadCommand {
                step: k,
                reason: "the controller's Hello carries controller token 0 (see \
                         docs/protocol.md, \"Run token\")"
                    .into(),
            })
        } else {
            self.check_hello(&reply)
        };
        if let Err(e) = checked {
            let _ = link.send_state(&PlantState::abort(
                Header::with(&self.hello, MsgKind::Abort, k),
                &e.to_string(),
            ));
            self.linger(link, Instant::now() + LINGER);
            return Err(e);
        }
        rec.event(&Event::ControllerBound {
            step: k,
            name: reply.controller_name().as_deref(),
        })?;
        Ok(())
    }

    /// Stops on SIGINT/SIGTERM or when the launcher is gone (checked every 256 steps).
    pub fn check_stop(&self) -> Result<(), PlantError> {
        let step = self.plant.step();
        if STOP.load(Ordering::Relaxed) {
            return Err(PlantError::Interrupted { step });
        }
        if let Some(parent) = self.parent {
            if step.is_multiple_of(256) && std::os::unix::process::parent_id() != parent {
                return Err(PlantError::Orphaned { step, parent });
            }
        }
        Ok(())
    }

    /// Waits until `deadline` for what answers step `k`: repeated Hellos are skipped, stale
    /// commands and rejections are counted and logged.
    pub fn receive(
        &mut self,
        link: &mut dyn PlantLink,
        k: u64,
        deadline: Instant,
        rec: &mut dyn Recorder,
    ) -> Result<Received, PlantError> {
        loop {
            let cmd = match link.recv_command(deadline) {
                Ok(cmd) => cmd,
                Err(e) => return Ok(Received::Link(e)),
            };
            match classify(&cmd, k, &self.hello, self.controller) {
                Verdict::Apply => return Ok(Received::Command(cmd)),
                Verdict::Skip => {}
                Verdict::Foreign(detail) => {
                    self.stats.foreign_messages += 1;
                    rec.event(&Event::Foreign {
                        step: k,
                        detail: &detail,
                    })?;
                }
                Verdict::Stale => {
                    self.stats.stale_commands += 1;
                    rec.event(&Event::Stale {
                        step: k,
                        answered: cmd.header.step,
                    })?;
                }
                Verdict::Reject(reason, detail) => {
                    rec.event(&Event::Rejected {
                        step: k,
                        reason,
                        detail: &detail,
                    })?;
                    return Ok(Received::Rejected(detail));
                }
                Verdict::Abort(step) => return Ok(Received::Aborted(step, cmd.reason())),
            }
        }
    }

    /// Records and integrates step k with the command `cmd` (already classified `Apply`).
    pub fn apply(
        &mut self,
        state: &PlantState,
        cmd: &JointCommand,
        rec: &mut dyn Recorder,
    ) -> Result<(), PlantError> {
        self.begin_step(state);
        // A step whose integration fails (the state diverged) is still recorded.
        let done = self.complete(cmd);
        self.flush(rec)?;
        done
    }

    /// Records and integrates step k with the torque of `policy` (no valid command).
    pub fn apply_fallback(
        &mut self,
        state: &PlantState,
        policy: MissPolicy,
        reason: &str,
        rec: &mut dyn Recorder,
    ) -> Result<(), PlantError> {
        self.begin_step(state);
        let done = self.complete_fallback(policy, reason, rec);
        self.flush(rec)?;
        done
    }

    /// Starts the row of step k from `state`, the state just published: the task quantities
    /// it implies. Nothing here needs the command, so the lockstep loop does it while the
    /// controller computes.
    pub fn begin_step(&mut self, state: &PlantState) {
        let (p, v, vnull) = self.plant.task_state();
        self.record
            .fill_state(self.plant.step(), self.plant.time(), state, p, v, &vnull);
    }

    /// Completes the row begun by [`Session::begin_step`] with `cmd` (already classified
    /// `Apply`) and integrates the step; the row waits for [`Session::flush`].
    pub fn complete(&mut self, cmd: &JointCommand) -> Result<(), PlantError> {
        self.record.fill_command(cmd);
        let n = self.n;
        let effect = self
            .plant
            .allocation_effect(&cmd.tau_raw[..n], &cmd.tau[..n]);
        self.record.set_allocation_effect(effect);
        self.compute_ns = cmd.compute_ns;
        let at_limit = self.advance(&cmd.tau[..n])?;
        self.settle(at_limit);
        Ok(())
    }

    /// Completes the row begun by [`Session::begin_step`] with the torque of `policy` (no
    /// valid command) and integrates the step; the row waits for [`Session::flush`].
    pub fn complete_fallback(
        &mut self,
        policy: MissPolicy,
        reason: &str,
        rec: &mut dyn Recorder,
    ) -> Result<(), PlantError> {
        let k = self.plant.step();
        if policy == MissPolicy::Stop {
            return Err(PlantError::Missed {
                step: k,
                reason: reason.into(),
            });
        }
        let n = self.n;
        self.plant
            .fallback_torque(policy, self.damping, &mut self.fallback[..n]);
        let mut cmd = JointCommand::zeroed(Header::with(&self.hello, MsgKind::Step, k));
        cmd.tau[..n].copy_from_slice(&self.fallback[..n]);
        // Nothing valid was commanded: the log shows NaN for the controller's columns.
        cmd.tau_raw = [f64::NAN; MAX_DOF];
        cmd.p_d = [f64::NAN; cosim_common::msg::MAX_TASK];
        cmd.v_d = [f64::NAN; cosim_common::msg::MAX_TASK];
        cmd.vnull_d = [f64::NAN; MAX_DOF];
        cmd.task_scale = f64::NAN;
        self.record.fill_command(&cmd);
        self.record.tau_cmd[..n].fill(f64::NAN);
        self.record.set_allocation_effect((f64::NAN, f64::NAN));
        self.compute_ns = 0;
        let tau = self.fallback;
        let at_limit = self.advance(&tau[..n])?;
        self.stats.fallback_steps += 1;
        rec.event(&Event::Fallback { step: k, policy })?;
        self.settle(at_limit);
        Ok(())
    }

    /// Integrates the step with `tau`; when that fails (the state diverged), the row of the
    /// step is completed with the torque the plant applied, so that it is recorded with the
    /// state it started from.
    fn advance(&mut self, tau: &[f64]) -> Result<u32, PlantError> {
        self.plant.advance(tau).inspect_err(|_| {
            let at_limit = self.plant.model().at_limit(self.plant.applied_torque());
            self.settle(at_limit);
        })
    }

    fn settle(&mut self, at_limit: u32) {
        self.record
            .set_applied(self.plant.applied_torque(), at_limit);
        self.unrecorded = true;
    }

    /// Hands the completed row of the last step to the recorder (log row, summary
    /// statistics), if it has not had it yet. The lockstep loop calls it once the next state
    /// is on its way, so that this work overlaps the controller's; every exit path calls it
    /// too, so a failing run keeps every completed step.
    pub fn flush(&mut self, rec: &mut dyn Recorder) -> Result<(), PlantError> {
        if !std::mem::take(&mut self.unrecorded) {
            return Ok(());
        }
        let k = self.record.step;
        rec.record(&self.record, k.is_multiple_of(self.log_every))?;
        if self.compute_ns > 0 {
            rec.controller_compute(f64::from(self.compute_ns) * 1e-9);
        }
        self.stats.steps = k + 1;
        Ok(())
    }

    /// Tells the controller the run is over (`End`, or on a `failure` an `Abort` carrying it
    /// as its reason) and, when `wait_ack`, waits for its acknowledgement.
    pub fn close(&self, link: &mut dyn PlantLink, failure: Option<&str>, wait_ack: bool) {
        let step = self.plant.step();
        let msg = match failure {
            None => PlantState::zeroed(Header::with(&self.hello, MsgKind::End, step)),
            Some(reason) => {
                PlantState::abort(Header::with(&self.hello, MsgKind::Abort, step), reason)
            }
        };
        if link.send_state(&msg).is_ok() && wait_ack {
            self.linger(link, Instant::now() + LINGER);
        }
    }

    /// Waits until the bound controller answers with `End`/`Abort` or disappears, or until
    /// `deadline`: samples of a publisher that has gone can no longer be read, so the plant
    /// stays until its last message has been seen. Messages of other processes do not end
    /// the wait.
    fn linger(&self, link: &mut dyn PlantLink, deadline: Instant) {
        while let Ok(c) = link.recv_command(deadline) {
            let own = sender(&c.header, &self.hello, self.controller) == Sender::Bound;
            if own && matches!(c.header.msg_kind(), Some(MsgKind::Abort | MsgKind::End)) {
                return;
            }
        }
    }
}

/// `[effects]` in lockstep: the commands on their way, due at a later step, and the seeded
/// draws that lose some and delay others (see [`EffectsConfig`]). The queue holds at most
/// `delay_steps + 2` commands and is allocated once.
struct Effects {
    cfg: EffectsConfig,
    rng: ChaCha8Rng,
    pending: VecDeque<(u64, JointCommand)>,
}

impl Effects {
    fn new(cfg: &RunConfig) -> Self {
        let fx = cfg.effects;
        Self {
            cfg: fx,
            rng: ChaCha8Rng::seed_from_u64(fx.seed),
            pending: VecDeque::with_capacity(fx.delay_steps as usize + 2),
        }
    }

    /// Takes the command answering state `k` (one draw: lost, late or on time) and returns
    /// the command due at step `k`, the newest if several are, or `None`.
    fn pass(
        &mut self,
        k: u64,
        cmd: JointCommand,
        rec: &mut dyn Recorder,
    ) -> Result<Option<JointCommand>, PlantError> {
        let u: f64 = self.rng.random();
        if u < self.cfg.loss {
            rec.event(&Event::CommandLost { step: k })?;
        } else {
            let late = u < self.cfg.loss + self.cfg.late;
            if late {
                rec.event(&Event::CommandLate { step: k })?;
            }
            // Due steps never decrease along the queue: k + d (+ 1), then k + 1 + d, …
            self.pending
                .push_back((k + u64::from(self.cfg.delay_steps) + u64::from(late), cmd));
        }
        let mut due = None;
        while self.pending.front().is_some_and(|(d, _)| *d <= k) {
            due = self.pending.pop_front().map(|(_, c)| c);
        }
        Ok(due)
    }
}

/// Longest wait for the controller to acknowledge `End` or `Abort`.
const LINGER: Duration = Duration::from_secs(2);

/// Runs the plant side of a lockstep run: handshake, then for every step publish the state,
/// wait for the command answering it, record, integrate; finally tell the controller the run
/// ended. A rejected command (see [`classify`]) is counted, logged as an event and replaced by
/// the `plant.on_miss` policy for that step; silence beyond the step timeout is an error.
/// Every recorded step stays recorded when the run fails.
pub fn run_lockstep(
    spec: &PlantSpec,
    link: &mut dyn PlantLink,
    rec: &mut dyn Recorder,
) -> Result<RunStats, PlantError> {
    let mut s = Session::new(spec)?;
    s.handshake(link, Instant::now() + spec.connect_timeout, rec)?;
    let steps = spec.cfg.steps();
    let on_miss = spec.cfg.plant.on_miss;
    let handovers = spec.cfg.handover_steps();
    let mut effects = spec
        .cfg
        .effects
        .is_active()
        .then(|| Effects::new(&spec.cfg));
    let result = (|| {
        for k in 0..steps {
            if let Err(e) = s.check_stop() {
                s.flush(rec)?;
                return Err(e);
            }
            if handovers.contains(&k) {
                s.flush(rec)?;
                s.hand_over(link, k, Instant::now() + spec.connect_timeout, rec)?;
            }
            let state = s.plant.observe(&s.hello);
            let sent = link.send_state(&state);
            // While the controller computes the answer to state k: the row of step k − 1
            // (log, summary statistics), the task quantities of step k and the part of its
            // first RK4 stage that needs no torque. Same values, same order of records as
            // doing them after the command arrives.
            s.flush(rec)?;
            sent.map_err(|e| PlantError::from_link(k, e))?;
            s.begin_step(&state);
            s.plant.prepare_step();
            match s.receive(link, k, Instant::now() + spec.step_timeout, rec)? {
                Received::Command(cmd) => match effects.as_mut() {
                    None => s.complete(&cmd)?,
                    Some(fx) => match fx.pass(k, cmd, rec)? {
                        Some(due) => s.complete(&due)?,
                        None => s.complete_fallback(
                            on_miss,
                            "no command due ([effects]: delay or loss)",
                            rec,
                        )?,
                    },
                },
                Received::Rejected(detail) => s.complete_fallback(on_miss, &detail, rec)?,
                Received::Aborted(step, reason) => {
                    return Err(PlantError::ControllerAborted { step, reason })
                }
                Received::Link(e) => return Err(PlantError::from_link(k, e)),
            }
        }
        s.flush(rec)
    })();
    if result.is_err() {
        // The row of a step whose integration failed (completed by `advance`).
        let _ = s.flush(rec);
    }
    let failure = result.as_ref().err().map(|e| format!("plant: {e}"));
    s.close(link, failure.as_deref(), true);
    result.map(|()| s.stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use cosim_common::msg::FLAG_ALLOCATION_REPORTED;
    use cosim_common::physics::model::RobotModel;
    use proptest::prelude::*;

    /// The bound controller's token.
    const C: u64 = 0xc0de_0001;

    /// The plant's header once bound to the controller whose token is [`C`].
    fn hello() -> Header {
        Header {
            run_token: 0x5eed_0001,
            controller_token: controller_tag(C),
            ..Header::for_run(&RobotModel::paper_3r(), 1_000_000)
        }
    }

    /// What the bound controller sends: the run token and its own token.
    fn own(kind: MsgKind, k: u64) -> Header {
        Header {
            controller_token: C,
            ..Header::with(&hello(), kind, k)
        }
    }

    fn good(k: u64) -> JointCommand {
        let mut c = JointCommand::zeroed(own(MsgKind::Step, k));
        c.tau[..3].copy_from_slice(&[1.0, -2.0, 3.0]);
        c
    }

    fn rejected(c: &JointCommand, k: u64) -> Rejection {
        match classify(c, k, &hello(), C) {
            Verdict::Reject(r, _) => r,
            v => panic!("expected a rejection, got {v:?}"),
        }
    }

    #[test]
    fn a_valid_command_is_applied() {
        assert_eq!(classify(&good(7), 7, &hello(), C), Verdict::Apply);
    }

    #[test]
    fn non_finite_torques_are_rejected_on_every_joint() {
        for j in 0..3 {
            for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
                let mut c = good(3);
                c.tau[j] = bad;
                assert_eq!(rejected(&c, 3), Rejection::NonFinite);
            }
        }
        // Entries beyond dof are not the plant's business.
        let mut c = good(3);
        c.tau[5] = f64::NAN;
        assert_eq!(classify(&c, 3, &hello(), C), Verdict::Apply);
    }

    #[test]
    fn a_reported_task_scale_outside_zero_to_one_is_rejected_and_its_ends_are_not() {
        for bad in [f64::NAN, -1e-12, 1.0 + 1e-12, f64::INFINITY, -3.0] {
            let mut c = good(3);
            c.flags |= FLAG_ALLOCATION_REPORTED;
            c.task_scale = bad;
            assert_eq!(rejected(&c, 3), Rejection::BadTaskScale, "s = {bad}");
            // Not reported: the field is not the controller's word.
            c.flags &= !FLAG_ALLOCATION_REPORTED;
            assert_eq!(classify(&c, 3, &hello(), C), Verdict::Apply, "s = {bad}");
        }
        for fine in [0.0, 0.5, 1.0] {
            let mut c = good(3);
            c.flags |= FLAG_ALLOCATION_REPORTED;
            c.task_scale = fine;
            assert_eq!(classify(&c, 3, &hello(), C), Verdict::Apply, "s = {fine}");
        }
    }

    #[test]
    fn header_mismatches_are_rejected() {
        let mut c = good(1);
        c.header.dof = 4;
        assert_eq!(rejected(&c, 1), Rejection::WrongDof);
        c.header.dof = 0;
        assert_eq!(rejected(&c, 1), Rejection::WrongDof);
        c.header.dof = u32::MAX;
        assert_eq!(rejected(&c, 1), Rejection::WrongDof);
        let mut c = good(1);
        c.header.protocol = PROTOCOL_VERSION + 1;
        assert_eq!(rejected(&c, 1), Rejection::WrongHeader);
        let mut c = good(1);
        c.header.dt_ns = 999;
        assert_eq!(rejected(&c, 1), Rejection::WrongHeader);
        let mut c = good(1);
        c.header.model_hash ^= 1;
        assert_eq!(rejected(&c, 1), Rejection::WrongHeader);
        let mut c = good(1);
        c.header.task_dim = 3;
        assert_eq!(rejected(&c, 1), Rejection::WrongHeader);
    }

    #[test]
    fn steps_kinds_and_control_messages() {
        assert_eq!(classify(&good(4), 5, &hello(), C), Verdict::Stale);
        assert_eq!(rejected(&good(6), 5), Rejection::FutureStep);
        assert_eq!(rejected(&good(u64::MAX), 5), Rejection::FutureStep);
        let mut c = good(5);
        c.header.kind = 0;
        assert_eq!(rejected(&c, 5), Rejection::UnknownKind);
        c.header.kind = 99;
        assert_eq!(rejected(&c, 5), Rejection::UnknownKind);
        c.header.kind = MsgKind::End as u32;
        assert_eq!(rejected(&c, 5), Rejection::UnexpectedEnd);
        c.header.kind = MsgKind::Hello as u32;
        assert_eq!(classify(&c, 5, &hello(), C), Verdict::Skip);
        c.header.kind = MsgKind::Abort as u32;
        assert_eq!(classify(&c, 5, &hello(), C), Verdict::Abort(5));
    }

    #[test]
    fn messages_without_both_tokens_are_foreign_whatever_their_kind() {
        let kinds = [MsgKind::Hello, MsgKind::Step, MsgKind::End, MsgKind::Abort];
        for kind in kinds {
            let mut c = good(5);
            c.header = own(kind, 5);
            // Another run token, another controller's token, the plant's tag copied from a
            // state, or no token at all.
            for (run, ctl) in [
                (hello().run_token ^ 1, C),
                (hello().run_token, C ^ 1),
                (hello().run_token, controller_tag(C)),
                (0, 0),
            ] {
                c.header.run_token = run;
                c.header.controller_token = ctl;
                assert!(
                    matches!(classify(&c, 5, &hello(), C), Verdict::Foreign(_)),
                    "{kind:?} with tokens {run:#x}, {ctl:#x}"
                );
            }
        }
        // A copy of a state's header is not a command.
        let mut c = good(5);
        c.header = Header::with(&hello(), MsgKind::Step, 5);
        assert!(matches!(classify(&c, 5, &hello(), C), Verdict::Foreign(_)));
    }

    fn arb_command() -> impl Strategy<Value = JointCommand> {
        (
            any::<u32>(),
            prop_oneof![Just(2u32), any::<u32>()],
            0u64..20,
            prop_oneof![Just(3u32), any::<u32>()],
            prop::array::uniform16(any::<f64>()),
            any::<bool>(),
            prop_oneof![Just(C), any::<u64>()],
            (any::<u32>(), prop_oneof![0.0..=1.0, any::<f64>()]),
        )
            .prop_map(
                |(protocol, kind, step, dof, tau, keep_header, token, (flags, scale))| {
                    let h = own(MsgKind::Step, 0);
                    let mut c = JointCommand::zeroed(Header {
                        protocol: if keep_header { h.protocol } else { protocol },
                        kind,
                        step,
                        dof,
                        controller_token: token,
                        ..h
                    });
                    c.tau = tau;
                    c.flags = flags;
                    c.task_scale = scale;
                    c
                },
            )
    }

    proptest! {
        /// Whatever the bytes, classification never panics, and `Apply` is only ever given to
        /// a Step command of the pending step, with the run's header and finite torques.
        #[test]
        fn classification_accepts_only_valid_commands(c in arb_command(), k in 0u64..20) {
            let h = hello();
            if classify(&c, k, &h, C) == Verdict::Apply {
                prop_assert_eq!(c.header.controller_token, C);
                prop_assert_eq!(c.header.run_token, h.run_token);
                prop_assert_eq!(c.header.kind, MsgKind::Step as u32);
                prop_assert_eq!(c.header.step, k);
                prop_assert_eq!(c.header.protocol, PROTOCOL_VERSION);
                prop_assert_eq!(c.header.dof, 3);
                prop_assert!(c.tau[..3].iter().all(|x| x.is_finite()));
                prop_assert!(
                    c.reported_allocation().is_none_or(|(s, _)| is_task_scale(s))
                );
            }
        }
    }
}
