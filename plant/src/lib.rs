//! The cosim plant: integrates the manipulator dynamics τ = M(q) q̈ + h(q, q̇) (eq. 1) under the
//! actuator torque limits, one control period at a time, in lockstep with a controller.
//!
//! Sampling semantics: at step k the plant publishes the state at t_k = k·dt, receives the
//! command τ_k answering it, clamps τ_k to the actuator limits (the physical truth, reported back
//! as `tau_applied`) and integrates [t_k, t_k + dt] with that torque held constant at every RK4
//! stage (zero-order hold). Time is the integer `step · dt_ns`; it is never accumulated in
//! floating point.
#![warn(missing_docs)]

pub mod out_dir;
pub mod output;
pub mod realtime;
pub mod replay;
pub mod session;

use cosim_common::formats::config::{MissPolicy, RunConfig};
use cosim_common::msg::{HandshakeMismatch, Header, MsgKind, PlantState, MAX_DOF, MAX_TASK};
use cosim_common::physics::dynamics::{
    crba, forward_dynamics, forward_dynamics_prepare, forward_dynamics_solve, rotation_log,
    task_kinematics, task_pinv, DynamicsError, RobotData,
};
use cosim_common::physics::linalg::cholesky_solve_mut;
use cosim_common::physics::model::{RobotModel, TaskSpace};
use cosim_common::physics::null_space::NullSpace;
use cosim_common::transport::TransportError;
use nalgebra::DVector;

/// How the plant paces its steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Mode {
    /// Wait for the command answering each step (deterministic; the default).
    #[default]
    Lockstep,
    /// Step against the wall clock; late or missing commands get the fallback policies (two
    /// processes only).
    Realtime,
}

impl Mode {
    /// Every mode, in the order of the help texts.
    pub const ALL: [Mode; 2] = [Mode::Lockstep, Mode::Realtime];

    /// Lower-case name, as a command-line value.
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Lockstep => "lockstep",
            Mode::Realtime => "realtime",
        }
    }
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Mode {
    type Err = String;

    /// Parses a mode's name (case-insensitive, `real-time` accepted); the error lists the
    /// known ones.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        cosim_common::named::parse_named_or_alias(
            s,
            "mode",
            &Self::ALL,
            Self::as_str,
            &[("real-time", Mode::Realtime)],
        )
    }
}

/// Why a plant run stopped early.
#[derive(Debug, thiserror::Error)]
pub enum PlantError {
    /// The link failed: timeout, dead controller, iceoryx2 error.
    #[error("plant at step {step}: {source}")]
    Transport {
        /// The step whose command was being waited for.
        step: u64,
        /// The link's error.
        source: TransportError,
    },
    /// The controller runs another robot, period or protocol.
    #[error(transparent)]
    Handshake(#[from] HandshakeMismatch),
    /// The controller gave up.
    #[error(
        "the controller aborted the run at step {step}{}",
        reason.as_deref().map(|r| format!(": {r}")).unwrap_or_default()
    )]
    ControllerAborted {
        /// The step the controller's `Abort` carried.
        step: u64,
        /// The reason its `Abort` carried, if any.
        reason: Option<String>,
    },
    /// A command that cannot be applied.
    #[error("step {step}: rejected command from the controller: {reason}")]
    BadCommand {
        /// The pending step (0 for a configuration the plant cannot be built from).
        step: u64,
        /// What is wrong with it.
        reason: String,
    },
    /// The state became non-finite.
    #[error("step {step}: the state diverged ({reason})")]
    Diverged {
        /// The step whose integration left the bounds.
        step: u64,
        /// The joint, its position and velocity, and the bounds.
        reason: String,
    },
    /// The dynamics could not be evaluated.
    #[error("step {step}: {source}")]
    Dynamics {
        /// The step being integrated.
        step: u64,
        /// The dynamics' error.
        source: DynamicsError,
    },
    /// A step had no valid command and the policy is `stop`.
    #[error("step {step}: no valid command ({reason}) and the policy is \"stop\"")]
    Missed {
        /// The step without a valid command.
        step: u64,
        /// Why it had none (rejection detail, timeout, link error).
        reason: String,
    },
    /// The controller was lost in real-time mode and the policy is `stop`, or it was still
    /// lost when the run ended.
    #[error("step {step}: the controller is lost ({detail})")]
    ControllerLost {
        /// Step at which it was declared lost.
        step: u64,
        /// How the loss was noticed.
        detail: String,
    },
    /// SIGINT/SIGTERM asked the plant to stop.
    #[error("interrupted at step {step}")]
    Interrupted {
        /// The step at which the stop request was seen.
        step: u64,
    },
    /// The launcher that started this plant is gone.
    #[error("step {step}: the parent process {parent} is gone; stopping")]
    Orphaned {
        /// The step at which the parent was found gone.
        step: u64,
        /// The pid the plant was told to stay with.
        parent: u32,
    },
    /// Writing the outputs failed.
    #[error("writing outputs: {0}")]
    Output(#[from] std::io::Error),
}

impl PlantError {
    /// The error for a failed link while step `step` was pending: a stop request that ended
    /// the wait is [`PlantError::Interrupted`], anything else [`PlantError::Transport`].
    pub fn from_link(step: u64, source: TransportError) -> Self {
        match source {
            TransportError::Interrupted { .. } => PlantError::Interrupted { step },
            source => PlantError::Transport { step, source },
        }
    }
}

/// Classical fourth-order Runge–Kutta for (q, q̇) with the torque held over the step.
#[derive(Debug, Clone)]
pub struct Rk4 {
    kq: [DVector<f64>; 4],
    kv: [DVector<f64>; 4],
    q_stage: DVector<f64>,
    v_stage: DVector<f64>,
    /// Whether `data` holds the τ-independent part of the first stage at the state of the
    /// next [`Rk4::step`] ([`Rk4::prepare`]).
    prepared: bool,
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
            prepared: false,
        }
    }

    /// Computes the part of the first stage that does not depend on the torque (positions, M,
    /// h and M's factor at (q, q̇), [`forward_dynamics_prepare`]) into `data`, for the next
    /// [`Rk4::step`] from this same (q, q̇) with `data` untouched in between. The step then
    /// only solves for q̈: the same operations in the same order, so the same bits. A failure
    /// leaves nothing prepared (the step recomputes, and reports it).
    pub fn prepare(
        &mut self,
        model: &RobotModel,
        data: &mut RobotData,
        q: &DVector<f64>,
        qd: &DVector<f64>,
    ) {
        self.prepared = forward_dynamics_prepare(model, data, q, qd).is_ok();
    }

    /// Forgets a [`Rk4::prepare`]: `data` was used for something else.
    pub fn unprepare(&mut self) {
        self.prepared = false;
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
            let acc = if s == 0 && std::mem::take(&mut self.prepared) {
                forward_dynamics_solve(data, tau_held)
            } else {
                forward_dynamics(model, data, &self.q_stage, &self.v_stage, tau_held)?
            };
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
    null: NullSpace,
    rk4: Rk4,
    q: DVector<f64>,
    qd: DVector<f64>,
    tau: DVector<f64>,
    /// Scratch of [`Plant::allocation_effect`], (n).
    effect: DVector<f64>,
    /// `kin.null` holds N at the state of the last [`Plant::task_state`].
    null_valid: bool,
    step: u64,
    dt_ns: u64,
    substeps: u32,
    max_q: f64,
    max_qd: f64,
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
            null: NullSpace::new(&model),
            rk4: Rk4::new(n),
            q: q0,
            qd: qd0,
            tau: DVector::zeros(n),
            effect: DVector::zeros(n),
            null_valid: false,
            step: 0,
            dt_ns,
            substeps: substeps.max(1),
            max_q: f64::INFINITY,
            max_qd: f64::INFINITY,
            model,
        }
    }

    /// Sets the state bounds beyond which [`Plant::advance`] reports divergence.
    #[must_use]
    pub fn with_bounds(mut self, max_q: f64, max_qd: f64) -> Self {
        self.max_q = max_q;
        self.max_qd = max_qd;
        self
    }

    /// The plant of a configuration (initial state computed from its rule).
    pub fn from_config(
        cfg: &RunConfig,
    ) -> Result<Self, cosim_common::formats::config::ConfigError> {
        let model = cfg.model()?;
        let q0 = cfg.initial_q(&model)?;
        let qd0 = cfg.initial_qd(&model);
        Ok(Self::new(model, q0, qd0, cfg.dt_ns(), cfg.sim.substeps)
            .with_bounds(cfg.plant.max_joint_position, cfg.plant.max_joint_velocity))
    }

    /// The robot model being simulated.
    pub fn model(&self) -> &RobotModel {
        &self.model
    }

    /// Current step k.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// Joint positions q(t_k), rad.
    pub fn q(&self) -> &DVector<f64> {
        &self.q
    }

    /// Joint velocities q̇(t_k), rad/s.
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
            if let Err(source) = self.rk4.step(
                &self.model,
                &mut self.data,
                &mut self.q,
                &mut self.qd,
                &self.tau,
                h,
            ) {
                // A stage state that is no longer finite (a torque of 1e308, say) makes M(q)
                // fail its factorisation: that is the state diverging, not the model.
                let stage = (0..self.q.len()).find(|&i| {
                    !(self.rk4.q_stage[i].is_finite() && self.rk4.v_stage[i].is_finite())
                });
                return Err(match stage {
                    Some(i) => PlantError::Diverged {
                        step,
                        reason: format!(
                            "joint {}: within the step q = {} rad, qd = {} rad/s under \
                             τ = {:e} N·m (from q = {} rad, qd = {} rad/s)",
                            i + 1,
                            self.rk4.q_stage[i],
                            self.rk4.v_stage[i],
                            self.tau[i],
                            self.q[i],
                            self.qd[i]
                        ),
                    },
                    None => PlantError::Dynamics { step, source },
                });
            }
        }
        // NaN fails both comparisons, so it is caught here too.
        if let Some(i) = (0..self.q.len())
            .find(|&i| !(self.q[i].abs() <= self.max_q && self.qd[i].abs() <= self.max_qd))
        {
            return Err(PlantError::Diverged {
                step,
                reason: format!(
                    "joint {}: q = {} rad, qd = {} rad/s (bounds {} rad, {} rad/s)",
                    i + 1,
                    self.q[i],
                    self.qd[i],
                    self.max_q,
                    self.max_qd
                ),
            });
        }
        self.step += 1;
        Ok(at_limit)
    }

    /// Computes the torque-independent part of the next step's first RK4 stage now
    /// ([`Rk4::prepare`]): the lockstep loop calls it while the controller computes.
    pub fn prepare_step(&mut self) {
        self.rk4
            .prepare(&self.model, &mut self.data, &self.q, &self.qd);
    }

    /// Writes the torque of a fallback `policy` into `out` (n entries): the previous applied
    /// torque (`hold`), zero, or the damping torque −D q̇⁺ (`damp`, q̇⁺ the implicitly damped
    /// velocity, see below). `stop` is handled by the caller.
    pub fn fallback_torque(&mut self, policy: MissPolicy, damping: f64, out: &mut [f64]) {
        match policy {
            MissPolicy::Hold => out.copy_from_slice(self.tau.as_slice()),
            MissPolicy::Zero | MissPolicy::Stop => out.fill(0.0),
            MissPolicy::Damp => {
                // −D q̇(t_k) held over a step overshoots wherever h·D exceeds twice a link's
                // effective inertia: the velocity then alternates in sign from step to step
                // instead of decaying (seen on the 4R arm's light distal link with D = 5).
                // The damper is taken implicitly instead: τ = −D q̇⁺ with (M + h D) q̇⁺ = M q̇,
                // which shrinks every velocity mode by m/(m + h D) per step, never reverses
                // it, and tends to −D q̇ as h → 0.
                let h = self.dt_ns as f64 * 1e-9;
                self.rk4.unprepare();
                let m = crba(&self.model, &mut self.data, &self.q).clone();
                let mq = &m * &self.qd;
                let mut a = m;
                for i in 0..a.nrows() {
                    a[(i, i)] += h * damping;
                }
                let v = a
                    .cholesky()
                    .map_or_else(|| self.qd.clone(), |c| c.solve(&mq));
                for (o, v) in out.iter_mut().zip(v.iter()) {
                    *o = -damping * v;
                }
            }
        }
    }

    /// What limit handling costs at the current state, from the plant's own model: with
    /// Δ = clamp(τ_cmd) − τ_raw (the torque the actuators will apply against the nominal
    /// one), the task-acceleration residual |J M⁻¹ Δ| (m/s², rad/s² for orientation rows) and
    /// the null-space degradation |Nᵀ M⁻¹ Δ| (rad/s²), with J and N of the last
    /// [`Plant::task_state`] (call that first, at this state). NaN where τ_raw is not finite,
    /// M is not positive definite or N is undefined.
    ///
    /// M's factor is the one the next [`Plant::advance`] integrates with (computed here when
    /// [`Plant::prepare_step`] has not), so this costs one O(n²) solve and the two products.
    /// Allocates nothing.
    pub fn allocation_effect(&mut self, tau_raw: &[f64], tau_cmd: &[f64]) -> (f64, f64) {
        let n = self.model.dof();
        if tau_raw[..n].iter().any(|x| !x.is_finite()) {
            return (f64::NAN, f64::NAN);
        }
        if !self.rk4.prepared {
            self.prepare_step();
            if !self.rk4.prepared {
                return (f64::NAN, f64::NAN);
            }
        }
        self.effect.copy_from_slice(&tau_cmd[..n]);
        self.model.clamp_torque_mut(self.effect.as_mut_slice());
        for (e, r) in self.effect.iter_mut().zip(tau_raw) {
            *e -= r;
        }
        cholesky_solve_mut(&self.data.m_chol, &mut self.effect);
        let a = &self.effect;
        let dot =
            |x: &mut dyn Iterator<Item = &f64>| x.zip(a.iter()).map(|(x, y)| x * y).sum::<f64>();
        let task = (0..self.kin.jac.nrows())
            .map(|i| dot(&mut self.kin.jac.row(i).iter()).powi(2))
            .sum::<f64>()
            .sqrt();
        let null = if self.null_valid {
            (0..self.kin.null.ncols())
                .map(|k| dot(&mut self.kin.null.column(k).iter()).powi(2))
                .sum::<f64>()
                .sqrt()
        } else {
            f64::NAN
        };
        (task, null)
    }

    /// Torque the actuators applied during the last step (after limits), N·m.
    pub fn applied_torque(&self) -> &[f64] {
        self.tau.as_slice()
    }

    /// Task position, velocity and null velocity of the current state (for the log):
    /// (x, ẋ, Nᵀq̇), first m (task) and r (null) entries used. For a pose task the last three
    /// entries of x are the rotation vector of the tip orientation and those of ẋ its angular
    /// velocity. N is propagated along the states this is called with (the same rule as the
    /// controller's, see `cosim_common::physics::null_space`), so call it at every step; the null
    /// velocity is NaN where the Jacobian is singular.
    pub fn task_state(&mut self) -> ([f64; MAX_TASK], [f64; MAX_TASK], [f64; MAX_DOF]) {
        task_kinematics(&self.model, &mut self.kin, &self.q, &self.qd);
        let mut vnull = [0.0; MAX_DOF];
        let r = self.model.redundancy();
        let ok = task_pinv(&self.model, &mut self.kin).is_ok()
            && self.null.update(&self.model, &mut self.kin).is_ok();
        self.null_valid = ok;
        if ok {
            for (k, v) in vnull.iter_mut().enumerate().take(r) {
                *v = self.kin.null.column(k).dot(&self.qd);
            }
        } else {
            vnull[..r].fill(f64::NAN);
        }
        let (mut x, mut xd) = ([0.0; MAX_TASK], [0.0; MAX_TASK]);
        let m = self.model.task_dim();
        for k in 0..m.min(3) {
            x[k] = self.kin.p[k];
        }
        xd[..m].copy_from_slice(self.kin.xdot.as_slice());
        if self.model.task_space() == TaskSpace::Pose {
            let rv = rotation_log(&self.kin.tip_rot);
            x[3..6].copy_from_slice(rv.as_slice());
        }
        (x, xd, vnull)
    }

    /// Starts the logged null-space basis afresh at the next [`Plant::task_state`], as a
    /// controller does when it (re)starts: called when a restarted controller rejoins a
    /// real-time run, so that both sides build the same basis from the same state again.
    pub fn restart_null_basis(&mut self) {
        self.null.reset();
    }

    /// Bit masks of the joints outside their position (first) and velocity (second) limits at
    /// the current state.
    pub fn state_limit_violations(&self) -> (u32, u32) {
        self.model
            .state_limit_violations(self.q.as_slice(), self.qd.as_slice())
    }
}

pub use session::{classify, run_lockstep, PlantSpec, Rejection, RunStats, Verdict, STOP};

#[cfg(test)]
mod tests {
    use super::*;

    /// A step whose first stage was prepared while waiting for the torque gives the bits of
    /// one computed all at once, with substeps and after a fallback that used the dynamics
    /// buffers in between.
    #[test]
    fn a_prepared_step_gives_the_bits_of_an_unprepared_one() {
        let model = RobotModel::paper_3r().without_torque_limits();
        let q0 = DVector::from_vec(vec![0.1, 0.5, -0.3]);
        let qd0 = DVector::from_vec(vec![0.2, -0.1, 0.4]);
        for substeps in [1, 3] {
            let mut a = Plant::new(model.clone(), q0.clone(), qd0.clone(), 1_000_000, substeps);
            let mut b = a.clone();
            let mut out = [0.0; 3];
            for k in 0..50 {
                let tau = [3.0 * (k as f64 * 0.1).sin(), -2.0, 0.5];
                b.prepare_step();
                if k % 7 == 3 {
                    // A fallback between the preparation and the step uses the buffers.
                    a.fallback_torque(MissPolicy::Damp, 5.0, &mut out);
                    b.fallback_torque(MissPolicy::Damp, 5.0, &mut out);
                }
                a.advance(&tau).unwrap();
                b.advance(&tau).unwrap();
                assert_eq!(a.q(), b.q(), "substeps {substeps}, step {k}");
                assert_eq!(a.qd(), b.qd(), "substeps {substeps}, step {k}");
            }
        }
    }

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
        // Ten thousand real steps of 1 ms: adding 0.001 s up that often drifts away from 10 s
        // (checked below, so the comparison can tell the two rules apart), the integer clock
        // does not.
        let mut c = Plant::new(model, DVector::zeros(3), DVector::zeros(3), 1_000_000, 1);
        let mut accumulated = 0.0_f64;
        for _ in 0..10_000 {
            c.advance(&[0.0; 3]).unwrap();
            accumulated += 0.001;
        }
        assert_eq!(c.step(), 10_000);
        assert_ne!(
            accumulated, 10.0,
            "accumulating dt must drift for this check to mean anything"
        );
        assert_eq!(c.time(), 10.0, "no drift from accumulating dt");
    }

    /// After `restart_null_basis` the logged null velocity uses the basis a freshly started
    /// tracker (a restarted controller) builds from the same state, not the propagated one.
    #[test]
    fn restarting_the_null_basis_matches_a_fresh_tracker() {
        let model = RobotModel::uniform_chain(4).unwrap(); // planar, r = 2
        let q0 = DVector::from_vec(vec![0.3, 0.8, -0.6, 0.9]);
        let qd0 = DVector::from_vec(vec![1.0, -2.0, 3.0, -1.5]);
        let mut p = Plant::new(model.clone(), q0, qd0, 1_000_000, 1);
        for _ in 0..1500 {
            let _ = p.task_state();
            p.advance(&[0.0; 4]).unwrap();
        }
        let fresh = |p: &Plant| {
            let mut d = RobotData::new(&model);
            task_kinematics(&model, &mut d, p.q(), p.qd());
            task_pinv(&model, &mut d).unwrap();
            NullSpace::new(&model).update(&model, &mut d).unwrap();
            let v = d.null.transpose() * p.qd();
            [v[0], v[1]]
        };
        let expect = fresh(&p);
        let propagated = p.clone().task_state().2;
        assert!(
            (propagated[0] - expect[0]).abs() + (propagated[1] - expect[1]).abs() > 1e-6,
            "the free motion must have turned the propagated basis: {propagated:?} vs {expect:?}"
        );
        p.restart_null_basis();
        let restarted = p.task_state().2;
        assert_eq!(restarted[..2], expect);
    }

    /// With no gravity the `damp` fallback only dissipates: the kinetic energy ½ q̇ᵀ M q̇
    /// falls at every step and the arm comes to rest, even for a damping D far above what
    /// −D q̇ held over a step could take (h·D = 5 N·m·s/rad against link inertias below 1
    /// kg·m², where the explicit rule makes the velocity alternate and grow).
    #[test]
    fn the_damp_fallback_dissipates_energy_at_every_step_for_any_damping() {
        let model = RobotModel::paper_3r().without_torque_limits();
        assert_eq!(model.gravity(), nalgebra::Vector3::zeros());
        let q0 = DVector::from_vec(vec![0.3, 0.9, 0.6]);
        let qd0 = DVector::from_vec(vec![1.0, -2.0, 3.0]);
        for damping in [5.0, 5000.0] {
            let mut p = Plant::new(model.clone(), q0.clone(), qd0.clone(), 1_000_000, 1);
            let mut d = RobotData::new(&model);
            let energy = |p: &Plant, d: &mut RobotData| {
                let m = crba(&model, d, p.q()).clone();
                0.5 * p.qd().dot(&(&m * p.qd()))
            };
            let e0 = energy(&p, &mut d);
            let mut last = e0;
            let mut tau = [0.0; 3];
            for k in 0..400 {
                p.fallback_torque(MissPolicy::Damp, damping, &mut tau);
                p.advance(&tau).unwrap();
                let e = energy(&p, &mut d);
                assert!(
                    e < last,
                    "D = {damping}: energy rose at step {k}: {last} -> {e}"
                );
                last = e;
            }
            if damping > 100.0 {
                assert!(last < 1e-3 * e0, "D = {damping}: {last} of {e0} left");
            }
        }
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
        assert!(matches!(e, PlantError::Diverged { step: 0, .. }), "{e}");
        let text = e.to_string();
        assert!(
            text.contains("the state diverged")
                && text.contains("joint ")
                && text.contains("1e308"),
            "{text}"
        );
        // The state before the step is kept: it is what the log's row of step 0 shows.
        assert_eq!(p.step(), 0);
        assert!(p.q().iter().chain(p.qd().iter()).all(|x| *x == 0.0));
    }
}
