//! The kinematically decomposed dynamic controller (eq. 5) with the outer loops of eqs. 22–24.

use cosim_common::formats::config::RunConfig;
use cosim_common::physics::dynamics::{
    crba_from_kinematics, manipulability, nonlinear_effects_from_kinematics, rotation_log,
    task_kinematics, task_pinv, RobotData,
};
use cosim_common::physics::model::{RobotModel, TaskSpace};
use cosim_common::physics::null_space::NullSpace;
use cosim_common::physics::trajectory::{TaskPoint, Trajectory};
use nalgebra::{DVector, Matrix3};

use crate::allocate::{Allocator, AllocatorKind};
use crate::params::{BuiltinParams, NullGoal};
use crate::{ControlError, ControlInput, ControlOutput, Controller};

/// Gains of the outer loops (diagonal matrices as vectors).
#[derive(Debug, Clone, PartialEq)]
pub struct KdcGains {
    /// K_p of eq. 22, per task axis (m entries).
    pub kp: Vec<f64>,
    /// K_v of eq. 22, per task axis (m entries).
    pub kv: Vec<f64>,
    /// K_null of eq. 23, per null coordinate (r entries).
    pub knull: Vec<f64>,
    /// κ of eq. 24.
    pub kappa: f64,
    /// What the null motion pursues.
    pub goal: NullGoal,
}

/// The task-space command of eq. 22, u = ẍ_d + K_v (ẋ_d − ẋ) + K_p e, into `u` (m entries),
/// with the desired motion written to `out.p_d`/`out.v_d`. The position rows use
/// e = p_d − p; the orientation rows of a pose task hold the orientation `r_d` (ω_d = 0) with
/// e = log(R_d Rᵀ), the rotation vector from the actual to the desired orientation (world
/// frame), and report the desired orientation as the rotation vector of R_d. Needs
/// [`task_kinematics`] at the current state in `d`.
pub fn task_command(
    model: &RobotModel,
    d: &RobotData,
    des: &TaskPoint,
    r_d: &Matrix3<f64>,
    kp: &[f64],
    kv: &[f64],
    u: &mut DVector<f64>,
    out: &mut ControlOutput,
) {
    let m = model.task_dim();
    let lin = m.min(3);
    for i in 0..lin {
        u[i] = des.a[i] + kv[i] * (des.v[i] - d.xdot[i]) + kp[i] * (des.p[i] - d.p[i]);
        out.p_d[i] = des.p[i];
        out.v_d[i] = des.v[i];
    }
    if model.task_space() == TaskSpace::Pose {
        let e = rotation_log(&(r_d * d.tip_rot.transpose()));
        let rv_d = rotation_log(r_d);
        for k in 0..3 {
            u[3 + k] = kv[3 + k] * (0.0 - d.xdot[3 + k]) + kp[3 + k] * e[k];
            out.p_d[3 + k] = rv_d[k];
            out.v_d[3 + k] = 0.0;
        }
    }
}

/// The kinematically decomposed dynamic controller of eq. 5:
///
/// τ = M [J⁺ | N] (u_p; u_null) + M d/dt[J⁺ | N] (ẋ; q̇_null) + h,
///
/// with u_p = ẍ_d + K_v(ẋ_d − ẋ) + K_p(x_d − x) (eq. 22, see [`task_command`]),
/// u_null = q̈_null,d + K_null(q̇_null,d − q̇_null) (eq. 23) and q̇_null,d = κ Nᵀ∇g (eq. 24 with
/// g = the manipulability m(q); or the joint-centring potential; or q̇_null,d = 0).
///
/// Conventions: R(JR)⁻¹ = J⁺ = Jᵀ(JJᵀ)⁻¹; N (n × r) is the orthonormal null-space basis
/// propagated along the motion by [`NullSpace`] (for the paper's 3R arm N = ν/|ν| with ν the
/// cross product of the rows of J); q̇_null = Nᵀq̇. Since [J⁺ | N] = B⁻¹ with B = [J; Nᵀ], the
/// d/dt term is evaluated analytically as −M B⁻¹ Ḃ q̇ = −M B⁻¹ (J̇q̇; Ṅᵀq̇), using the actual
/// ẋ = Jq̇ and q̇_null = Nᵀq̇. q̈_null,d is the exact time derivative of κ Nᵀ∇g along the actual
/// motion: κ (Ṅᵀ∇g + Nᵀ d/dt ∇g).
///
/// Inputs: measured q, q̇ and time; the trajectory x_d(t). Output: τ (N·m).
/// It computes τ with no consideration for actuator limits; the allocator of
/// [`KdcController`] handles those.
/// Assumes a fully actuated fixed-base arm with n ≥ m, any r = n − m, and exact model
/// knowledge. Stateful only through the propagated null basis (cleared by [`Kdc::reset`]).
/// Allocates nothing per step.
#[derive(Debug, Clone)]
pub struct Kdc {
    model: RobotModel,
    data: RobotData,
    null: NullSpace,
    gains: KdcGains,
    trajectory: Trajectory,
    r_d: Matrix3<f64>,
    /// (u_p − J̇q̇; u_null − Ṅᵀq̇), (n).
    rhs: DVector<f64>,
    /// Reference joint acceleration B⁻¹ rhs, (n).
    qdd_ref: DVector<f64>,
    /// ∇g and d/dt ∇g of the null goal, (n).
    goal_grad: DVector<f64>,
    goal_grad_dot: DVector<f64>,
    /// Last task command u_p (eq. 22), (m).
    pub u_p: DVector<f64>,
    /// Last u_null (eq. 23), (r).
    pub u_null: DVector<f64>,
}

impl Kdc {
    /// Builds the controller; fails when n < m or the gain counts are wrong. A pose task holds
    /// the identity orientation until [`Kdc::with_orientation`] sets another.
    pub fn new(
        model: &RobotModel,
        gains: KdcGains,
        trajectory: Trajectory,
    ) -> Result<Self, ControlError> {
        let (n, m, r) = (model.dof(), model.task_dim(), model.redundancy());
        if n < m {
            return Err(ControlError::Config(format!(
                "the task has m = {m} coordinates but the arm only n = {n} joints"
            )));
        }
        for (name, v, len) in [
            ("kp", &gains.kp, m),
            ("kv", &gains.kv, m),
            ("knull", &gains.knull, r),
        ] {
            if v.len() != len {
                return Err(ControlError::Config(format!(
                    "{name} needs {len} entries, got {}",
                    v.len()
                )));
            }
        }
        Ok(Self {
            model: model.clone(),
            data: RobotData::new(model),
            null: NullSpace::new(model),
            gains,
            trajectory,
            r_d: Matrix3::identity(),
            rhs: DVector::zeros(n),
            qdd_ref: DVector::zeros(n),
            goal_grad: DVector::zeros(n),
            goal_grad_dot: DVector::zeros(n),
            u_p: DVector::zeros(m),
            u_null: DVector::zeros(r),
        })
    }

    /// The same controller holding orientation `r_d` (world rotation of the tip) in a pose task.
    #[must_use]
    pub fn with_orientation(mut self, r_d: Matrix3<f64>) -> Self {
        self.r_d = r_d;
        self
    }

    /// The gains of the built-in parameters (`[controller]`).
    pub fn gains_from(p: &BuiltinParams) -> KdcGains {
        KdcGains {
            kp: p.kp.clone(),
            kv: p.kv.clone(),
            knull: p.knull.clone(),
            kappa: p.kappa,
            goal: p.null_goal,
        }
    }

    /// The robot model.
    pub fn model(&self) -> &RobotModel {
        &self.model
    }

    /// Buffers of the last step (M, h, J, J⁺, N, … at the last input state).
    pub fn data(&self) -> &RobotData {
        &self.data
    }

    /// Forgets the propagated null basis (call before step 0 of a run).
    pub fn reset(&mut self) {
        self.null.reset();
    }

    /// Evaluates eq. 5 at the input state into `out.tau_raw` (and fills the desired motion).
    /// Leaves M, J, J⁺ and N of this state in [`Kdc::data`].
    pub fn nominal_torque(
        &mut self,
        input: &ControlInput<'_>,
        out: &mut ControlOutput,
    ) -> Result<(), ControlError> {
        let (n, m, r) = (
            self.model.dof(),
            self.model.task_dim(),
            self.model.redundancy(),
        );
        let step = input.step;
        let err = |source| ControlError::Dynamics { step, source };
        let (q, qd) = (input.q, input.qd);
        let d = &mut self.data;
        let g = &self.gains;
        task_kinematics(&self.model, d, q, qd);
        match g.goal {
            NullGoal::Manipulability if r > 0 => {
                manipulability(&self.model, d, qd).map_err(err)?;
                self.goal_grad.copy_from(&d.manip_grad);
                self.goal_grad_dot.copy_from(&d.manip_grad_dot);
            }
            NullGoal::JointCentre => {
                task_pinv(&self.model, d).map_err(err)?;
                for (i, j) in self.model.joints().iter().enumerate() {
                    (self.goal_grad[i], self.goal_grad_dot[i]) = match j.position_limit {
                        Some([lo, hi]) => {
                            let w = 1.0 / ((hi - lo) * (hi - lo));
                            (-(q[i] - 0.5 * (lo + hi)) * w, -qd[i] * w)
                        }
                        None => (0.0, 0.0),
                    };
                }
            }
            _ => {
                task_pinv(&self.model, d).map_err(err)?;
                self.goal_grad.fill(0.0);
                self.goal_grad_dot.fill(0.0);
            }
        }
        self.null.update(&self.model, d).map_err(err)?;
        // M and h at the positions task_kinematics just computed (no second pass over q).
        crba_from_kinematics(&self.model, d);
        nonlinear_effects_from_kinematics(&self.model, d, qd);

        // Eq. 22.
        let des = self.trajectory.sample(input.t);
        task_command(
            &self.model,
            d,
            &des,
            &self.r_d,
            &g.kp,
            &g.kv,
            &mut self.u_p,
            out,
        );
        for i in 0..m {
            self.rhs[i] = self.u_p[i] - d.jdot_qdot[i];
        }
        // Eqs. 23–24.
        for k in 0..r {
            let (mut qn, mut grad_n, mut grad_dot_n, mut ndot_grad, mut ndot_qd) =
                (0.0, 0.0, 0.0, 0.0, 0.0);
            for i in 0..n {
                let (nk, ndk) = (d.null[(i, k)], d.null_dot[(i, k)]);
                qn += nk * qd[i];
                grad_n += nk * self.goal_grad[i];
                grad_dot_n += nk * self.goal_grad_dot[i];
                ndot_grad += ndk * self.goal_grad[i];
                ndot_qd += ndk * qd[i];
            }
            let vnull_d = g.kappa * grad_n;
            let anull_d = g.kappa * (ndot_grad + grad_dot_n);
            self.u_null[k] = anull_d + g.knull[k] * (vnull_d - qn);
            out.vnull_d[k] = vnull_d;
            self.rhs[m + k] = self.u_null[k] - ndot_qd;
        }
        // q̈_ref = B⁻¹ rhs = J⁺ rhs_task + N rhs_null; τ = M q̈_ref + h.
        for j in 0..n {
            let mut x = 0.0;
            for i in 0..m {
                x += d.jac_pinv[(j, i)] * self.rhs[i];
            }
            for k in 0..r {
                x += d.null[(j, k)] * self.rhs[m + k];
            }
            self.qdd_ref[j] = x;
        }
        out.tau_raw.copy_from(&d.h);
        out.tau_raw.gemv(1.0, &d.m, &self.qdd_ref, 1.0);
        if out.tau_raw.iter().any(|x| !x.is_finite()) {
            return Err(ControlError::NonFinite {
                step,
                tau: out.tau_raw.iter().copied().collect(),
            });
        }
        Ok(())
    }
}

/// The tip orientation at the run's initial configuration: what a pose task holds
/// ([`RunConfig::initial_tip_rotation`], the one the plant measures errors against).
pub fn initial_orientation(
    cfg: &RunConfig,
    model: &RobotModel,
) -> Result<Matrix3<f64>, ControlError> {
    cfg.initial_tip_rotation(model)
        .map_err(|e| ControlError::Config(e.to_string()))
}

/// [`Kdc`] composed with an [`Allocator`]: the `clip`, `reconstruct`, `sns` and `qp`
/// controllers, one per [`AllocatorKind`].
pub struct KdcController {
    kdc: Kdc,
    kind: AllocatorKind,
    allocator: Box<dyn Allocator>,
}

impl std::fmt::Debug for KdcController {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KdcController")
            .field("allocator", &self.kind)
            .finish_non_exhaustive()
    }
}

impl KdcController {
    /// Builds the controller from a run configuration, its torque brought to the limits by
    /// the allocator `kind`.
    pub fn new(
        cfg: &RunConfig,
        model: &RobotModel,
        kind: AllocatorKind,
    ) -> Result<Self, ControlError> {
        let params = BuiltinParams::from_config(cfg, model)
            .map_err(|e| ControlError::Config(e.to_string()))?;
        let mut kdc = Kdc::new(model, Kdc::gains_from(&params), cfg.task.clone())?;
        if model.task_space() == TaskSpace::Pose {
            kdc = kdc.with_orientation(initial_orientation(cfg, model)?);
        }
        Ok(Self {
            kdc,
            kind,
            allocator: kind.build(model),
        })
    }

    /// The inner controller.
    pub fn kdc(&self) -> &Kdc {
        &self.kdc
    }
}

impl Controller for KdcController {
    fn name(&self) -> &'static str {
        self.kind.name()
    }

    fn reset(&mut self) {
        self.kdc.reset();
    }

    /// Eq. 5 into `out.tau_raw`, the allocator's torque into `out.tau` and its report into
    /// the diagnostics.
    fn compute(
        &mut self,
        input: &ControlInput<'_>,
        out: &mut ControlOutput,
    ) -> Result<(), ControlError> {
        self.kdc.nominal_torque(input, out)?;
        let a = self
            .allocator
            .allocate(&self.kdc.model, &self.kdc.data, &out.tau_raw, &mut out.tau)
            .map_err(|source| ControlError::Dynamics {
                step: input.step,
                source,
            })?;
        out.saturated = a.saturated;
        out.task_not_held = !a.task_held;
        out.task_residual = a.task_residual;
        out.task_scale = a.task_scale;
        out.iterations = a.iterations;
        Ok(())
    }
}
