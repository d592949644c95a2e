//! The cosim plant: integrates the manipulator dynamics τ = M(q) q̈ + h(q, q̇) (eq. 1) under the
//! actuator torque limits, one control period at a time, in lockstep with a controller.
//!
//! Sampling semantics: at step k the plant publishes the state at t_k = k·dt, receives the
//! command τ_k answering it, clamps τ_k to the actuator limits (the physical truth, reported back
//! as `tau_applied`) and integrates [t_k, t_k + dt] with that torque held constant at every RK4
//! stage (zero-order hold). Time is the integer `step · dt_ns`; it is never accumulated in
//! floating point.
#![warn(missing_docs)]

pub mod cli;
pub mod figures;
pub mod output;

use std::time::{Duration, Instant};

use cosim_common::config::RunConfig;
use cosim_common::dynamics::{
    forward_dynamics, null_basis, task_kinematics, DynamicsError, RobotData,
};
use cosim_common::model::RobotModel;
use cosim_common::msg::{HandshakeMismatch, Header, JointCommand, MsgKind, PlantState, MAX_DOF};
use cosim_common::transport::{PlantLink, TransportError};
use nalgebra::DVector;

use output::{Recorder, StepRecord};

/// Why a plant run stopped early.
#[derive(Debug, thiserror::Error)]
pub enum PlantError {
    /// The link failed: timeout, dead controller, iceoryx2 error.
    #[error("plant at step {step}: {source}")]
    Transport {
        /// Step being waited for.
        step: u64,
        /// What failed.
        source: TransportError,
    },
    /// The controller runs another robot, period or protocol.
    #[error(transparent)]
    Handshake(#[from] HandshakeMismatch),
    /// The controller gave up.
    #[error("the controller aborted the run at step {step}")]
    ControllerAborted {
        /// Its step.
        step: u64,
    },
    /// A command that cannot be applied.
    #[error("step {step}: rejected command from the controller: {reason}")]
    BadCommand {
        /// Step.
        step: u64,
        /// What is wrong.
        reason: String,
    },
    /// The state became non-finite.
    #[error("step {step}: the state diverged ({reason})")]
    Diverged {
        /// Step.
        step: u64,
        /// Which value.
        reason: String,
    },
    /// The dynamics could not be evaluated.
    #[error("step {step}: {source}")]
    Dynamics {
        /// Step.
        step: u64,
        /// What failed.
        source: DynamicsError,
    },
    /// Writing the outputs failed.
    #[error("writing outputs: {0}")]
    Output(#[from] std::io::Error),
}

/// Classical fourth-order Runge–Kutta for (q, q̇) with the torque held over the step.
#[derive(Debug, Clone)]
pub struct Rk4 {
    kq: [DVector<f64>; 4],
    kv: [DVector<f64>; 4],
    q_stage: DVector<f64>,
    v_stage: DVector<f64>,
}

impl Rk4 {
    /// Buffers for `n` joints.
    pub fn new(n: usize) -> Self {
        let z = || DVector::zeros(n);
        Self {
            kq: [z(), z(), z(), z()],
            kv: [z(), z(), z(), z()],
            q_stage: z(),
            v_stage: z(),
        }
    }

    /// Advances (q, q̇) by `h` seconds with `tau_held` constant at every stage. Allocates nothing.
    pub fn step(
        &mut self,
        model: &RobotModel,
        data: &mut RobotData,
        q: &mut DVector<f64>,
        qd: &mut DVector<f64>,
        tau_held: &DVector<f64>,
        h: f64,
    ) -> Result<(), DynamicsError> {
        const C: [f64; 4] = [0.0, 0.5, 0.5, 1.0];
        for s in 0..4 {
            self.q_stage.copy_from(q);
            self.v_stage.copy_from(qd);
            if s > 0 {
                self.q_stage.axpy(C[s] * h, &self.kq[s - 1], 1.0);
                self.v_stage.axpy(C[s] * h, &self.kv[s - 1], 1.0);
            }
            let acc = forward_dynamics(model, data, &self.q_stage, &self.v_stage, tau_held)?;
            self.kv[s].copy_from(acc);
            self.kq[s].copy_from(&self.v_stage);
        }
        for (s, w) in [1.0, 2.0, 2.0, 1.0].into_iter().enumerate() {
            q.axpy(w * h / 6.0, &self.kq[s], 1.0);
            qd.axpy(w * h / 6.0, &self.kv[s], 1.0);
        }
        Ok(())
    }
}

/// The simulated manipulator: model, state and integrator.
#[derive(Debug, Clone)]
pub struct Plant {
    model: RobotModel,
    data: RobotData,
    kin: RobotData,
    rk4: Rk4,
    q: DVector<f64>,
    qd: DVector<f64>,
    tau: DVector<f64>,
    step: u64,
    dt_ns: u64,
    substeps: u32,
}

impl Plant {
    /// A plant at step 0 in state (q0, q̇0).
    pub fn new(
        model: RobotModel,
        q0: DVector<f64>,
        qd0: DVector<f64>,
        dt_ns: u64,
        substeps: u32,
    ) -> Self {
        let n = model.dof();
        Self {
            data: RobotData::new(&model),
            kin: RobotData::new(&model),
            rk4: Rk4::new(n),
            q: q0,
            qd: qd0,
            tau: DVector::zeros(n),
            step: 0,
            dt_ns,
            substeps: substeps.max(1),
            model,
        }
    }

    /// The plant of a configuration (initial state computed from its rule).
    pub fn from_config(cfg: &RunConfig) -> Result<Self, cosim_common::config::ConfigError> {
        let model = cfg.model()?;
        let q0 = cfg.initial_q(&model)?;
        let qd0 = cfg.initial_qd(&model);
        Ok(Self::new(model, q0, qd0, cfg.dt_ns(), cfg.sim.substeps))
    }

    /// The model.
    pub fn model(&self) -> &RobotModel {
        &self.model
    }

    /// Current step k.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// Joint positions.
    pub fn q(&self) -> &DVector<f64> {
        &self.q
    }

    /// Joint velocities.
    pub fn qd(&self) -> &DVector<f64> {
        &self.qd
    }

    /// Time t_k = k · dt in seconds, from the integer clock.
    pub fn time(&self) -> f64 {
        (u128::from(self.step) * u128::from(self.dt_ns)) as f64 * 1e-9
    }

    /// The state message of the current step.
    pub fn observe(&self, base: &Header) -> PlantState {
        let mut s = PlantState::zeroed(Header::with(base, MsgKind::Step, self.step));
        let n = self.model.dof();
        s.q[..n].copy_from_slice(self.q.as_slice());
        s.qd[..n].copy_from_slice(self.qd.as_slice());
        s.tau_applied[..n].copy_from_slice(self.tau.as_slice());
        s
    }

    /// Applies `tau_cmd` (clamped to the actuator limits) over one control period and advances
    /// the step. Returns the mask of joints at a limit. Allocates nothing.
    pub fn advance(&mut self, tau_cmd: &[f64]) -> Result<u32, PlantError> {
        let step = self.step;
        self.tau.copy_from_slice(tau_cmd);
        self.model.clamp_torque_mut(self.tau.as_mut_slice());
        let at_limit = self.model.at_limit(self.tau.as_slice());
        let h = self.dt_ns as f64 * 1e-9 / f64::from(self.substeps);
        for _ in 0..self.substeps {
            self.rk4
                .step(
                    &self.model,
                    &mut self.data,
                    &mut self.q,
                    &mut self.qd,
                    &self.tau,
                    h,
                )
                .map_err(|source| PlantError::Dynamics { step, source })?;
        }
        if let Some(i) =
            (0..self.q.len()).find(|&i| !(self.q[i].is_finite() && self.qd[i].is_finite()))
        {
            return Err(PlantError::Diverged {
                step,
                reason: format!("joint {} q = {}, qd = {}", i + 1, self.q[i], self.qd[i]),
            });
        }
        self.step += 1;
        Ok(at_limit)
    }

    /// Torque the actuators applied during the last step (after limits), N·m.
    pub fn applied_torque(&self) -> &[f64] {
        self.tau.as_slice()
    }

    /// Task position, velocity and null velocity of the current state (for the log):
    /// (p, ṗ, Nᵀq̇); the null velocity is NaN where the Jacobian is singular.
    pub fn task_state(&mut self) -> ([f64; 2], [f64; 2], [f64; MAX_DOF]) {
        task_kinematics(&self.model, &mut self.kin, &self.q, &self.qd);
        let mut vnull = [0.0; MAX_DOF];
        let r = self.model.redundancy();
        if null_basis(&self.model, &mut self.kin).is_ok() {
            for (k, v) in vnull
                .iter_mut()
                .enumerate()
                .take(r.min(self.kin.null.ncols()))
            {
                *v = self.kin.null.column(k).dot(&self.qd);
            }
        } else {
            vnull[..r].fill(f64::NAN);
        }
        (
            [self.kin.p.x, self.kin.p.y],
            [self.kin.pdot.x, self.kin.pdot.y],
            vnull,
        )
    }
}

/// Everything a plant run needs besides the link and the recorder.
#[derive(Debug, Clone)]
pub struct PlantSpec {
    /// Run id (for messages).
    pub run_id: String,
    /// Configuration (limits already removed if asked).
    pub cfg: RunConfig,
    /// Wait for the controller to appear.
    pub connect_timeout: Duration,
    /// Wait for each command.
    pub step_timeout: Duration,
}

impl PlantSpec {
    /// A spec with the timeouts of the configuration.
    pub fn new(run_id: impl Into<String>, cfg: RunConfig) -> Self {
        Self {
            run_id: run_id.into(),
            connect_timeout: Duration::from_secs_f64(cfg.transport.connect_timeout),
            step_timeout: Duration::from_secs_f64(cfg.transport.step_timeout),
            cfg,
        }
    }
}

/// Counts of a finished run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunStats {
    /// Control steps integrated.
    pub steps: u64,
    /// Stale commands (answering an earlier step) that were skipped.
    pub stale_commands: u64,
}

/// Runs the plant side of a lockstep run: handshake, then for every step publish the state,
/// wait for the command answering it, record, integrate; finally tell the controller the run
/// ended. Every recorded step stays recorded when the run fails; the caller finishes the
/// recorder either way.
pub fn run(
    spec: &PlantSpec,
    link: &mut dyn PlantLink,
    rec: &mut dyn Recorder,
) -> Result<RunStats, PlantError> {
    let mut plant = Plant::from_config(&spec.cfg).map_err(|e| PlantError::BadCommand {
        step: 0,
        reason: e.to_string(),
    })?;
    let model = plant.model().clone();
    let n = model.dof();
    let hello = Header::for_run(&model, spec.cfg.dt_ns());
    let transport = |step| move |source| PlantError::Transport { step, source };
    let peer = link
        .connect(&hello, Instant::now() + spec.connect_timeout)
        .map_err(transport(0))?;
    if peer.msg_kind() == Some(MsgKind::Abort) {
        return Err(PlantError::ControllerAborted { step: 0 });
    }
    if let Err(e) = hello.check_peer(&peer, "plant", "controller") {
        let _ = link.send_state(&PlantState::zeroed(Header::with(&hello, MsgKind::Abort, 0)));
        return Err(e.into());
    }
    let steps = spec.cfg.steps();
    let mut stats = RunStats {
        steps: 0,
        stale_commands: 0,
    };
    let mut record = StepRecord::new(n, model.redundancy());
    let result = (|| {
        for k in 0..steps {
            let state = plant.observe(&hello);
            link.send_state(&state).map_err(transport(k))?;
            let cmd = loop {
                let cmd = link
                    .recv_command(Instant::now() + spec.step_timeout)
                    .map_err(transport(k))?;
                match validate(&cmd, k, n)? {
                    Some(cmd) => break cmd,
                    None => {
                        stats.stale_commands +=
                            u64::from(cmd.header.msg_kind() == Some(MsgKind::Step))
                    }
                }
            };
            let (p, v, vnull) = plant.task_state();
            record.fill(k, plant.time(), &state, &cmd, p, v, &vnull);
            let at_limit = plant.advance(&cmd.tau[..n])?;
            record.set_applied(plant.applied_torque(), at_limit);
            rec.record(&record)?;
            stats.steps = k + 1;
        }
        Ok::<(), PlantError>(())
    })();
    let end_kind = if result.is_ok() {
        MsgKind::End
    } else {
        MsgKind::Abort
    };
    let _ = link.send_state(&PlantState::zeroed(Header::with(
        &hello,
        end_kind,
        plant.step(),
    )));
    result.map(|()| stats)
}

/// Accepts the command answering step `k`; `Ok(None)` skips a stale one (a repeated handshake
/// reply or a command for an earlier step).
fn validate(cmd: &JointCommand, k: u64, n: usize) -> Result<Option<JointCommand>, PlantError> {
    let bad = |reason: String| PlantError::BadCommand { step: k, reason };
    match cmd.header.msg_kind() {
        Some(MsgKind::Step) => {}
        Some(MsgKind::Hello) => return Ok(None),
        Some(MsgKind::Abort) => {
            return Err(PlantError::ControllerAborted {
                step: cmd.header.step,
            })
        }
        Some(MsgKind::End) => return Err(bad("unexpected End from the controller".into())),
        None => return Err(bad(format!("unknown message kind {}", cmd.header.kind))),
    }
    if cmd.header.step < k {
        return Ok(None);
    }
    if cmd.header.step > k {
        return Err(bad(format!(
            "answers step {} but step {k} is pending",
            cmd.header.step
        )));
    }
    if cmd.header.dof as usize != n {
        return Err(bad(format!("dof {} but the model has {n}", cmd.header.dof)));
    }
    if let Some(i) = (0..n).find(|&i| !cmd.tau[i].is_finite()) {
        return Err(bad(format!(
            "non-finite torque {} on joint {}",
            cmd.tau[i],
            i + 1
        )));
    }
    Ok(Some(*cmd))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Zero-order hold: one control period with RK4 substeps equals integrating the same held
    /// torque with the substep size, and time comes from the integer clock.
    #[test]
    fn substeps_integrate_the_held_torque_and_time_is_integer() {
        let model = RobotModel::paper_3r().without_torque_limits();
        let q0 = DVector::from_vec(vec![0.1, 0.5, -0.3]);
        let qd0 = DVector::from_vec(vec![0.2, -0.1, 0.4]);
        let mut a = Plant::new(model.clone(), q0.clone(), qd0.clone(), 1_000_000, 4);
        let mut b = Plant::new(model.clone(), q0, qd0, 250_000, 1);
        let tau = [3.0, -2.0, 0.5];
        for _ in 0..10 {
            a.advance(&tau).unwrap();
            for _ in 0..4 {
                b.advance(&tau).unwrap();
            }
        }
        assert!((a.q() - b.q()).amax() < 1e-15 && (a.qd() - b.qd()).amax() < 1e-15);
        assert_eq!(a.step(), 10);
        assert_eq!(a.time(), 0.01);
        let mut c = Plant::new(model, DVector::zeros(3), DVector::zeros(3), 1_000_000, 1);
        for _ in 0..3_000_000 {
            c.step += 1;
        }
        assert_eq!(c.time(), 3000.0, "no drift from accumulating dt");
    }

    #[test]
    fn plant_clamps_and_reports_the_applied_torque() {
        let model = RobotModel::paper_3r();
        let mut p = Plant::new(model, DVector::zeros(3), DVector::zeros(3), 1_000_000, 1);
        let mask = p.advance(&[500.0, 7.0, -1.0]).unwrap();
        assert_eq!(mask, 1);
        assert_eq!(p.applied_torque(), &[200.0, 7.0, -1.0]);
        let s = p.observe(&Header::default());
        assert_eq!(s.tau_applied[..3], [200.0, 7.0, -1.0]);
        assert_eq!(s.header.step, 1);
        let mask = p.advance(&[-200.0, 0.0, 0.0]).unwrap();
        assert_eq!(mask, 1, "at the bound counts as saturated");
    }

    #[test]
    fn diverging_state_is_an_error_not_garbage() {
        let model = RobotModel::paper_3r().without_torque_limits();
        let mut p = Plant::new(model, DVector::zeros(3), DVector::zeros(3), 1_000_000, 1);
        let e = p.advance(&[1e308, 1e308, 1e308]).unwrap_err();
        assert!(
            matches!(
                e,
                PlantError::Diverged { step: 0, .. } | PlantError::Dynamics { step: 0, .. }
            ),
            "{e}"
        );
    }
}
