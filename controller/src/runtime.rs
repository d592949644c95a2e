//! The controller side of a run: decoding states, calling the [`Controller`], encoding commands,
//! and the lockstep loop over a [`ControllerLink`].

use std::time::{Duration, Instant};

use cosim_common::formats::config::RunConfig;
use cosim_common::msg::{
    controller_tag, is_task_scale, new_token, HandshakeMismatch, Header, JointCommand,
    ModelDigests, MsgKind, PlantState, FLAG_ALLOCATION_REPORTED, FLAG_TASK_NOT_HELD, MAX_DOF,
};
use cosim_common::physics::model::RobotModel;
use cosim_common::transport::{ControllerLink, TransportError};
use nalgebra::DVector;

use crate::{ControlError, ControlInput, ControlOutput, Controller, ControllerKind};

/// Why the controller side stopped.
#[derive(Debug, thiserror::Error)]
pub enum ControllerError {
    /// The link failed (timeout, dead plant, iceoryx2 error).
    #[error("controller at step {step}: {source}")]
    Transport {
        /// Last step answered + 1 (the one being waited for).
        step: u64,
        /// What failed.
        source: TransportError,
    },
    /// The plant runs another robot, period or protocol.
    #[error(transparent)]
    Handshake(#[from] HandshakeMismatch),
    /// The plant gave up.
    #[error(
        "the plant aborted the run at step {step}{}",
        reason.as_deref().map_or_else(
            || " (the plant's error and its summary.json say why)".into(),
            |r| format!(": {r}")
        )
    )]
    PlantAborted {
        /// Its step.
        step: u64,
        /// The reason its `Abort` carried, if any.
        reason: Option<String>,
    },
    /// The controller produced a command that cannot be sent.
    #[error("step {step}: the controller's output cannot be sent: {reason}")]
    BadOutput {
        /// Its step.
        step: u64,
        /// What is wrong with it.
        reason: String,
    },
    /// A state that cannot be acted on.
    #[error("step {step}: bad state from the plant: {reason}")]
    BadState {
        /// Its step.
        step: u64,
        /// What is wrong.
        reason: String,
    },
    /// The control law failed.
    #[error(transparent)]
    Control(#[from] ControlError),
    /// The plant of the run took another controller: this one is not part of the run.
    #[error(
        "step {step}: the plant drives this run with another controller; this one stops \
         (start each controller with a run id of its own)"
    )]
    Superseded {
        /// Step of the state that showed it.
        step: u64,
    },
}

/// Who a received state is from, as far as this controller can tell.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Origin {
    /// The plant this controller is bound to, addressing it.
    Own,
    /// Another run token: not the plant of this run (stale, replayed or forged).
    Foreign,
    /// The run's plant, bound to another controller.
    OtherController,
}

/// A controller wrapped for the wire: turns [`PlantState`]s into [`JointCommand`]s.
pub struct ControllerRuntime {
    controller: Box<dyn Controller>,
    hello: Header,
    /// The model's part digests, sent in the `Hello` (docs/protocol.md, section 4.2).
    parts: ModelDigests,
    dt: f64,
    q: DVector<f64>,
    qd: DVector<f64>,
    out: ControlOutput,
    answered: u64,
    foreign: u64,
    /// `controller_tag` of this controller's token: what the bound plant's states carry.
    tag: u64,
}

impl std::fmt::Debug for ControllerRuntime {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ControllerRuntime")
            .field("controller", &self.controller.name())
            .field("hello", &self.hello)
            .finish_non_exhaustive()
    }
}

impl ControllerRuntime {
    /// Builds the runtime for a built-in controller.
    pub fn new(
        cfg: &RunConfig,
        model: &RobotModel,
        kind: ControllerKind,
    ) -> Result<Self, ControlError> {
        Ok(Self::with_controller(cfg, model, kind.build(cfg, model)?))
    }

    /// Builds the runtime around any controller (e.g. a user's own).
    pub fn with_controller(
        cfg: &RunConfig,
        model: &RobotModel,
        mut controller: Box<dyn Controller>,
    ) -> Self {
        controller.reset();
        let token = new_token();
        Self {
            controller,
            hello: Header {
                controller_token: token,
                ..Header::for_run(model, cfg.dt_ns())
            },
            parts: ModelDigests::of(model),
            tag: controller_tag(token),
            dt: cfg.dt_ns() as f64 * 1e-9,
            q: DVector::zeros(model.dof()),
            qd: DVector::zeros(model.dof()),
            out: ControlOutput::new(model),
            answered: 0,
            foreign: 0,
        }
    }

    /// The handshake header of this side: its controller token, and the run token once bound.
    pub fn hello(&self) -> Header {
        self.hello
    }

    /// The `Hello` this side sends: [`ControllerRuntime::hello`], the model's part digests and
    /// the controller's name.
    pub fn hello_message(&self) -> JointCommand {
        JointCommand::hello(self.hello, &self.parts, self.controller.name())
    }

    /// Checks the plant's `Hello` against this side's; a model mismatch names the parts.
    pub fn check_plant_hello(&self, plant: &PlantState) -> Result<(), HandshakeMismatch> {
        self.hello.check_peer_hello(
            &self.parts,
            &plant.header,
            &plant.model_digests(),
            "controller",
            "plant",
        )
    }

    /// Joins the run of the plant whose `Hello` is `plant`: every command carries its run token
    /// from now on.
    pub fn bind(&mut self, plant: &Header) {
        self.hello.run_token = plant.run_token;
    }

    /// Whether `state` comes from the bound plant and addresses this controller. A `Hello` of
    /// the bound plant is `Own` (it invites any controller).
    pub fn origin(&self, state: &Header) -> Origin {
        if state.run_token != self.hello.run_token {
            Origin::Foreign
        } else if state.msg_kind() == Some(MsgKind::Hello) || state.controller_token == self.tag {
            Origin::Own
        } else {
            Origin::OtherController
        }
    }

    /// States ignored because they carried another run token.
    pub fn foreign(&self) -> u64 {
        self.foreign
    }

    /// Name of the wrapped controller.
    pub fn controller_name(&self) -> &'static str {
        self.controller.name()
    }

    /// Number of states answered so far.
    pub fn answered(&self) -> u64 {
        self.answered
    }

    /// Computes the command answering a `Step` state. Allocates nothing.
    pub fn respond(&mut self, state: &PlantState) -> Result<JointCommand, ControllerError> {
        let step = state.header.step;
        let n = self.q.len();
        let bad = |reason: String| ControllerError::BadState { step, reason };
        if state.header.dof as usize != n {
            return Err(bad(format!(
                "dof {} but the model has {n}",
                state.header.dof
            )));
        }
        for i in 0..n {
            if !(state.q[i].is_finite() && state.qd[i].is_finite()) {
                return Err(bad(format!(
                    "non-finite joint {} state q = {}, qd = {}",
                    i + 1,
                    state.q[i],
                    state.qd[i]
                )));
            }
            self.q[i] = state.q[i];
            self.qd[i] = state.qd[i];
        }
        let input = ControlInput {
            step,
            t: step as f64 * self.dt,
            q: &self.q,
            qd: &self.qd,
        };
        let started = std::time::Instant::now();
        self.controller.compute(&input, &mut self.out)?;
        let compute_ns = u32::try_from(started.elapsed().as_nanos()).unwrap_or(u32::MAX);
        let mut cmd = JointCommand::zeroed(Header::with(&self.hello, MsgKind::Step, step));
        let o = &self.out;
        cmd.tau[..n].copy_from_slice(o.tau.as_slice());
        cmd.tau_raw[..n].copy_from_slice(o.tau_raw.as_slice());
        cmd.p_d = o.p_d;
        cmd.v_d = o.v_d;
        cmd.task_residual = o.task_residual;
        cmd.task_scale = o.task_scale;
        cmd.iterations = o.iterations;
        cmd.compute_ns = compute_ns;
        let r = o.vnull_d.len().min(MAX_DOF);
        cmd.vnull_d[..r].copy_from_slice(&o.vnull_d.as_slice()[..r]);
        cmd.saturated = o.saturated;
        cmd.flags = FLAG_ALLOCATION_REPORTED;
        if o.task_not_held {
            cmd.flags |= FLAG_TASK_NOT_HELD;
        }
        if !is_task_scale(o.task_scale) {
            return Err(ControllerError::BadOutput {
                step,
                reason: format!("task scale {} outside [0, 1]", o.task_scale),
            });
        }
        self.answered += 1;
        Ok(cmd)
    }
}

/// How long the controller waits for the plant.
#[derive(Debug, Clone, Copy)]
pub struct Timeouts {
    /// For the plant's `Hello`.
    pub connect: Duration,
    /// For each following state.
    pub step: Duration,
}

impl Timeouts {
    /// The timeouts of a configuration.
    pub fn from_config(cfg: &RunConfig) -> Self {
        Self {
            connect: Duration::from_secs_f64(cfg.transport.connect_timeout),
            step: Duration::from_secs_f64(cfg.transport.step_timeout),
        }
    }
}

/// Longest wait for the plant to acknowledge an Abort.
const LINGER: Duration = Duration::from_secs(2);

/// Waits until the plant answers with `Abort`/`End` or disappears, or until `deadline`.
fn linger(link: &mut dyn ControllerLink, run_token: u64, deadline: Instant) {
    while let Ok(s) = link.recv_state(deadline) {
        if s.header.run_token == run_token
            && matches!(s.header.msg_kind(), Some(MsgKind::Abort | MsgKind::End))
        {
            return;
        }
    }
}

/// Runs the controller side of a lockstep run until the plant sends `End`; returns the number
/// of steps answered. On a handshake mismatch or a failing control law it sends `Abort` to the
/// plant before returning the error.
pub fn run(
    runtime: &mut ControllerRuntime,
    link: &mut dyn ControllerLink,
    timeouts: Timeouts,
) -> Result<u64, ControllerError> {
    run_noting(runtime, link, timeouts, || {})
}

/// [`run`], calling `notice` once when the plant has not appeared within
/// [`cosim_common::transport::WAIT_NOTICE_AFTER`] (the controller goes on waiting until the
/// connect timeout).
pub fn run_noting(
    runtime: &mut ControllerRuntime,
    link: &mut dyn ControllerLink,
    timeouts: Timeouts,
    notice: impl FnOnce(),
) -> Result<u64, ControllerError> {
    let transport = |step| move |source| ControllerError::Transport { step, source };
    let hello = runtime.hello_message();
    let plant = cosim_common::transport::connect_with_notice(
        Instant::now() + timeouts.connect,
        |until| link.connect(&hello, until),
        notice,
    )
    .map_err(transport(0))?;
    let peer = plant.header;
    runtime.bind(&peer);
    let hello = runtime.hello();
    let abort = |link: &mut dyn ControllerLink, step, reason: &dyn std::fmt::Display| {
        // Best effort: the plant may already be gone.
        let _ = link.send_command(&JointCommand::abort(
            Header::with(&hello, MsgKind::Abort, step),
            &format!("controller: {reason}"),
        ));
    };
    if let Err(e) = runtime.check_plant_hello(&plant) {
        abort(link, 0, &e);
        // Stay until the plant has read the Hello reply and answered with its own Abort (or
        // left): samples of a publisher that is gone can no longer be read.
        linger(link, hello.run_token, Instant::now() + LINGER);
        return Err(e.into());
    }
    loop {
        let next = runtime.answered();
        let state = match link.recv_state(Instant::now() + timeouts.step) {
            Ok(state) => state,
            Err(e @ TransportError::Interrupted { .. }) => {
                // An orderly goodbye: the plant ends the run at once and keeps its outputs,
                // instead of waiting for a controller that is gone.
                abort(link, next, &"stopped by a signal (SIGINT or SIGTERM)");
                return Err(transport(next)(e));
            }
            Err(e) => return Err(transport(next)(e)),
        };
        match runtime.origin(&state.header) {
            Origin::Own => {}
            Origin::Foreign => {
                runtime.foreign += 1;
                continue;
            }
            Origin::OtherController => {
                return Err(ControllerError::Superseded {
                    step: state.header.step,
                })
            }
        }
        match state.header.msg_kind() {
            Some(MsgKind::Step) => match runtime.respond(&state) {
                Ok(cmd) => link
                    .send_command(&cmd)
                    .map_err(transport(state.header.step))?,
                Err(e) => {
                    abort(link, state.header.step, &e);
                    return Err(e);
                }
            },
            Some(MsgKind::End) => {
                // Acknowledge, so the plant knows the end was seen before it leaves.
                let _ = link.send_command(&JointCommand::zeroed(Header::with(
                    &hello,
                    MsgKind::End,
                    state.header.step,
                )));
                return Ok(runtime.answered());
            }
            Some(MsgKind::Abort) => {
                return Err(ControllerError::PlantAborted {
                    step: state.header.step,
                    reason: state.reason(),
                })
            }
            Some(MsgKind::Hello) => continue,
            None => {
                return Err(ControllerError::BadState {
                    step: state.header.step,
                    reason: format!("unknown message kind {}", state.header.kind),
                })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use std::collections::VecDeque;

    use super::*;
    use cosim_common::transport::Role;

    /// A scripted plant: hands out queued states and keeps what the controller sends.
    struct Script {
        hello: Header,
        states: VecDeque<PlantState>,
        sent: Vec<JointCommand>,
    }

    impl ControllerLink for Script {
        fn connect(
            &mut self,
            _hello: &JointCommand,
            _deadline: Instant,
        ) -> Result<PlantState, TransportError> {
            Ok(PlantState::zeroed(self.hello))
        }
        fn recv_state(&mut self, _deadline: Instant) -> Result<PlantState, TransportError> {
            self.states.pop_front().ok_or(TransportError::Timeout {
                run: "script".into(),
                peer: Role::Plant,
                waited_ms: 0,
            })
        }
        fn send_command(&mut self, cmd: &JointCommand) -> Result<(), TransportError> {
            self.sent.push(*cmd);
            Ok(())
        }
    }

    /// A runtime and the header of a plant bound to it (run token P, tag of its token).
    fn setup() -> (ControllerRuntime, Header) {
        let text = include_str!("../../configs/paper.toml");
        let cfg = RunConfig::from_toml_str(text, std::path::Path::new("paper.toml")).unwrap();
        let model = cfg.model().unwrap();
        let rt = ControllerRuntime::new(&cfg, &model, ControllerKind::Clip).unwrap();
        let mine = rt.hello();
        let h = Header {
            run_token: 0x5eed_0002,
            controller_token: controller_tag(mine.controller_token),
            ..mine
        };
        (rt, h)
    }

    fn timeouts() -> Timeouts {
        Timeouts {
            connect: Duration::from_millis(10),
            step: Duration::from_millis(10),
        }
    }

    #[test]
    fn unknown_message_kind_is_an_error_and_the_plant_is_told() {
        let (mut rt, h) = setup();
        let mut bad = PlantState::zeroed(Header::with(&h, MsgKind::Step, 0));
        bad.header.kind = 99;
        let mut link = Script {
            hello: h,
            states: VecDeque::from([bad]),
            sent: vec![],
        };
        let e = run(&mut rt, &mut link, timeouts()).unwrap_err();
        assert!(e.to_string().contains("unknown message kind 99"), "{e}");
    }

    #[test]
    fn end_is_acknowledged_and_abort_is_an_error() {
        let (mut rt, h) = setup();
        let end = PlantState::zeroed(Header::with(&h, MsgKind::End, 0));
        let mut link = Script {
            hello: h,
            states: VecDeque::from([end]),
            sent: vec![],
        };
        assert_eq!(run(&mut rt, &mut link, timeouts()).unwrap(), 0);
        assert_eq!(link.sent.last().unwrap().header.kind, MsgKind::End as u32);
        let abort = PlantState::abort(
            Header::with(&h, MsgKind::Abort, 7),
            "plant: writing outputs: No space left on device",
        );
        let mut link = Script {
            hello: h,
            states: VecDeque::from([abort]),
            sent: vec![],
        };
        let e = run(&mut rt, &mut link, timeouts()).unwrap_err();
        assert!(
            matches!(e, ControllerError::PlantAborted { step: 7, .. }),
            "{e}"
        );
        assert!(e.to_string().contains("No space left on device"), "{e}");
    }

    /// States of another run are skipped; a state of the run's plant addressed to another
    /// controller stops this one with an error that says so; commands carry both tokens.
    #[test]
    fn foreign_states_are_ignored_and_another_controllers_run_is_left() {
        let (mut rt, h) = setup();
        let mut forged_end = PlantState::zeroed(Header::with(&h, MsgKind::End, 3));
        forged_end.header.run_token ^= 1;
        let mut step0 = PlantState::zeroed(Header::with(&h, MsgKind::Step, 0));
        // A bent arm (q = 0 is a singular, stretched pose).
        step0.q[..3].copy_from_slice(&[0.3, 0.9, 0.6]);
        let mut for_other = PlantState::zeroed(Header::with(&h, MsgKind::Step, 1));
        for_other.header.controller_token ^= 1;
        let mut link = Script {
            hello: h,
            states: VecDeque::from([forged_end, step0, for_other]),
            sent: vec![],
        };
        let e = run(&mut rt, &mut link, timeouts()).unwrap_err();
        assert!(matches!(e, ControllerError::Superseded { step: 1 }), "{e}");
        assert!(e.to_string().contains("another controller"), "{e}");
        assert_eq!(rt.foreign(), 1);
        assert_eq!(link.sent.len(), 1, "step 0 answered, nothing else");
        let c = link.sent[0].header;
        assert_eq!(c.run_token, h.run_token);
        assert_eq!(controller_tag(c.controller_token), h.controller_token);
    }

    #[test]
    fn a_mismatched_plant_is_refused_and_told() {
        let (mut rt, h) = setup();
        let other = Header { dof: 4, ..h };
        let mut link = Script {
            hello: other,
            states: VecDeque::new(),
            sent: vec![],
        };
        let e = run(&mut rt, &mut link, timeouts()).unwrap_err();
        assert!(e.to_string().contains("dof"), "{e}");
        assert_eq!(link.sent[0].header.kind, MsgKind::Abort as u32);
        // The Abort says why, as the controller's own error does.
        let why = link.sent[0].reason().unwrap();
        assert!(
            why.starts_with("controller: ") && why.contains("dof"),
            "{why}"
        );
    }
}
