//! The kinematically decomposed dynamic controller (eq. 5) with the outer loops of eqs. 22–24.

use cosim_common::config::RunConfig;
use cosim_common::dynamics::{
    crba_from_kinematics, manipulability, nonlinear_effects_from_kinematics, null_basis,
    task_kinematics, RobotData,
};
use cosim_common::model::RobotModel;
use cosim_common::trajectory::Trajectory;
use nalgebra::{DMatrix, DVector};

use crate::reconstruct::Reconstruction;
use crate::{ControlError, ControlInput, ControlOutput, Controller};

/// Gains of the outer loops (diagonal matrices as vectors).
#[derive(Debug, Clone, PartialEq)]
pub struct KdcGains {
    /// K_p of eq. 22, per task axis.
    pub kp: [f64; 2],
    /// K_v of eq. 22, per task axis.
    pub kv: [f64; 2],
    /// K_null of eq. 23, per null coordinate (r entries).
    pub knull: Vec<f64>,
    /// κ of eq. 24.
    pub kappa: f64,
}

/// The kinematically decomposed dynamic controller of eq. 5:
///
/// τ = M [J⁺ | N] (u_p; u_null) + M d/dt[J⁺ | N] (ṗ; q̇_null) + h,
///
/// with u_p = p̈_d + K_v(ṗ_d − ṗ) + K_p(p_d − p) (eq. 22),
/// u_null = q̈_null,d + K_null(q̇_null,d − q̇_null) (eq. 23) and q̇_null,d = κ Nᵀ∇m (eq. 24).
///
/// Conventions: R(JR)⁻¹ = J⁺ = Jᵀ(JJᵀ)⁻¹; for r = 1, N = ν/|ν| with ν the cross product of the
/// rows of J (det[J; Nᵀ] > 0, no sign flips); q̇_null = Nᵀq̇. Since [J⁺ | N] = B⁻¹ with
/// B = [J; Nᵀ], the d/dt term is evaluated analytically as −M B⁻¹ Ḃ q̇ = −M B⁻¹ (J̇q̇; Ṅᵀq̇), using
/// the actual ṗ = Jq̇ and q̇_null = Nᵀq̇. q̈_null,d is the exact time derivative of κ Nᵀ∇m along the
/// actual motion: κ (Ṅᵀ∇m + Nᵀ d/dt ∇m).
///
/// Inputs: measured q, q̇ and time; the trajectory p_d(t). Output: τ (N·m).
/// It computes τ with no consideration for actuator limits; [`Reconstruction`] handles those.
/// Assumes a fully actuated fixed-base planar arm with r = n − 2 ∈ {0, 1} and exact model
/// knowledge. Allocates nothing per step.
#[derive(Debug, Clone)]
pub struct Kdc {
    model: RobotModel,
    data: RobotData,
    gains: KdcGains,
    trajectory: Trajectory,
    /// B = [J; Nᵀ], (n × n).
    b: DMatrix<f64>,
    /// B⁻¹ = [J⁺ | N], (n × n).
    b_inv: DMatrix<f64>,
    /// (u_p − J̇q̇; u_null − Ṅᵀq̇), (n).
    rhs: DVector<f64>,
    /// Reference joint acceleration B⁻¹ rhs, (n).
    qdd_ref: DVector<f64>,
    /// Last outer-loop commands, for diagnostics and tests.
    pub u_p: [f64; 2],
    /// Last u_null, (r).
    pub u_null: DVector<f64>,
}

impl Kdc {
    /// Builds the controller; fails when r = n − 2 is not 0 or 1 or the gain counts are wrong.
    pub fn new(
        model: &RobotModel,
        gains: KdcGains,
        trajectory: Trajectory,
    ) -> Result<Self, ControlError> {
        let (n, r) = (model.dof(), model.redundancy());
        if r > 1 {
            return Err(ControlError::Config(format!(
                "the kinematically decomposed controller supports r = n - m of 0 or 1 so far; this arm has n = {n}, m = 2, r = {r}"
            )));
        }
        if gains.knull.len() != r {
            return Err(ControlError::Config(format!(
                "knull needs {r} entries, got {}",
                gains.knull.len()
            )));
        }
        Ok(Self {
            model: model.clone(),
            data: RobotData::new(model),
            gains,
            trajectory,
            b: DMatrix::zeros(n, n),
            b_inv: DMatrix::zeros(n, n),
            rhs: DVector::zeros(n),
            qdd_ref: DVector::zeros(n),
            u_p: [0.0; 2],
            u_null: DVector::zeros(r),
        })
    }

    /// The gains from a run configuration.
    pub fn gains_from(cfg: &RunConfig) -> KdcGains {
        let c = &cfg.controller;
        KdcGains {
            kp: [c.kp[0], c.kp[1]],
            kv: [c.kv[0], c.kv[1]],
            knull: c.knull.clone(),
            kappa: c.kappa,
        }
    }

    /// The robot model.
    pub fn model(&self) -> &RobotModel {
        &self.model
    }

    /// Buffers of the last step (M, h, J, N, … at the last input state).
    pub fn data(&self) -> &RobotData {
        &self.data
    }

    /// Evaluates eq. 5 at the input state into `out.tau_raw` (and fills the desired motion).
    /// Leaves M, its Cholesky factor, J and N of this state in [`Kdc::data`].
    pub fn nominal_torque(
        &mut self,
        input: &ControlInput<'_>,
        out: &mut ControlOutput,
    ) -> Result<(), ControlError> {
        let (n, r) = (self.model.dof(), self.model.redundancy());
        let step = input.step;
        let err = |source| ControlError::Dynamics { step, source };
        let (q, qd) = (input.q, input.qd);
        let d = &mut self.data;
        task_kinematics(&self.model, d, q, qd);
        manipulability(&self.model, d, qd).map_err(err)?;
        null_basis(&self.model, d).map_err(err)?;
        // M and h at the positions task_kinematics just computed (no second pass over q).
        crba_from_kinematics(&self.model, d);
        nonlinear_effects_from_kinematics(&self.model, d, qd);

        // Eq. 22.
        let des = self.trajectory.sample(input.t);
        let g = &self.gains;
        for i in 0..2 {
            self.u_p[i] =
                des.a[i] + g.kv[i] * (des.v[i] - d.pdot[i]) + g.kp[i] * (des.p[i] - d.p[i]);
            self.rhs[i] = self.u_p[i] - d.jdot_qdot[i];
        }
        out.p_d = des.p;
        out.v_d = des.v;
        // Eqs. 23–24 (r ≤ 1).
        for k in 0..r {
            let (mut qn, mut grad_n, mut grad_dot_n, mut ndot_grad, mut ndot_qd) =
                (0.0, 0.0, 0.0, 0.0, 0.0);
            for i in 0..n {
                qn += d.null[(i, k)] * qd[i];
                grad_n += d.null[(i, k)] * d.manip_grad[i];
                grad_dot_n += d.null[(i, k)] * d.manip_grad_dot[i];
                ndot_grad += d.null_dot[(i, k)] * d.manip_grad[i];
                ndot_qd += d.null_dot[(i, k)] * qd[i];
            }
            let vnull_d = g.kappa * grad_n;
            let anull_d = g.kappa * (ndot_grad + grad_dot_n);
            self.u_null[k] = anull_d + g.knull[k] * (vnull_d - qn);
            out.vnull_d[k] = vnull_d;
            self.rhs[2 + k] = self.u_null[k] - ndot_qd;
        }
        // B = [J; Nᵀ] and B⁻¹ = [J⁺ | N] with J⁺ = Jᵀ (J Jᵀ)⁻¹.
        let (mut a00, mut a01, mut a11) = (0.0, 0.0, 0.0);
        for j in 0..n {
            a00 += d.jac[(0, j)] * d.jac[(0, j)];
            a01 += d.jac[(0, j)] * d.jac[(1, j)];
            a11 += d.jac[(1, j)] * d.jac[(1, j)];
        }
        let det = a00 * a11 - a01 * a01;
        let (k00, k01, k11) = (a11 / det, -a01 / det, a00 / det);
        for j in 0..n {
            self.b[(0, j)] = d.jac[(0, j)];
            self.b[(1, j)] = d.jac[(1, j)];
            self.b_inv[(j, 0)] = d.jac[(0, j)] * k00 + d.jac[(1, j)] * k01;
            self.b_inv[(j, 1)] = d.jac[(0, j)] * k01 + d.jac[(1, j)] * k11;
            for k in 0..r {
                self.b[(2 + k, j)] = d.null[(j, k)];
                self.b_inv[(j, 2 + k)] = d.null[(j, k)];
            }
        }
        // τ = M B⁻¹ rhs + h.
        self.qdd_ref.gemv(1.0, &self.b_inv, &self.rhs, 0.0);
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

/// How [`KdcController`] treats actuator limits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TorqueHandling {
    /// Send eq. 5 unchanged, no saturation reported.
    AsComputed,
    /// Send eq. 5 unchanged and report which joints it drives past their limits.
    Clip,
    /// Reconstruct the torque under saturation (eqs. 14–21).
    Reconstruct,
}

/// [`Kdc`] composed with a [`TorqueHandling`]: the `nolimit`, `clip` and `reconstruct`
/// controllers.
#[derive(Debug, Clone)]
pub struct KdcController {
    kdc: Kdc,
    handling: TorqueHandling,
    reconstruction: Reconstruction,
}

impl KdcController {
    /// Builds the controller from a run configuration.
    pub fn new(
        cfg: &RunConfig,
        model: &RobotModel,
        handling: TorqueHandling,
    ) -> Result<Self, ControlError> {
        Ok(Self {
            kdc: Kdc::new(model, Kdc::gains_from(cfg), cfg.task.clone())?,
            handling,
            reconstruction: Reconstruction::new(model),
        })
    }

    /// The inner controller.
    pub fn kdc(&self) -> &Kdc {
        &self.kdc
    }
}

impl Controller for KdcController {
    fn name(&self) -> &'static str {
        match self.handling {
            TorqueHandling::AsComputed => "nolimit",
            TorqueHandling::Clip => "clip",
            TorqueHandling::Reconstruct => "reconstruct",
        }
    }

    fn reset(&mut self) {}

    fn compute(
        &mut self,
        input: &ControlInput<'_>,
        out: &mut ControlOutput,
    ) -> Result<(), ControlError> {
        self.kdc.nominal_torque(input, out)?;
        out.task_not_held = false;
        match self.handling {
            TorqueHandling::AsComputed => {
                out.tau.copy_from(&out.tau_raw);
                out.saturated = 0;
            }
            TorqueHandling::Clip => {
                out.tau.copy_from(&out.tau_raw);
                out.saturated = self.kdc.model.limit_violations(out.tau.as_slice());
            }
            TorqueHandling::Reconstruct => {
                let report = self
                    .reconstruction
                    .reconstruct_torque(&self.kdc.model, &self.kdc.data, &out.tau_raw, &mut out.tau)
                    .map_err(|source| ControlError::Dynamics {
                        step: input.step,
                        source,
                    })?;
                out.saturated = report.saturated;
                out.task_not_held = !report.task_held;
            }
        }
        Ok(())
    }
}
