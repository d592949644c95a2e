//! A conventional resolved-acceleration controller, as a baseline.

use cosim_common::config::RunConfig;
use cosim_common::dynamics::{
    crba_from_kinematics, nonlinear_effects_from_kinematics, task_kinematics, RobotData,
};
use cosim_common::model::RobotModel;
use cosim_common::trajectory::Trajectory;
use nalgebra::{DMatrix, DVector};

use crate::{ControlError, ControlInput, ControlOutput, Controller};

/// Resolved-acceleration control with joint damping of the null motion:
///
/// τ = M q̈_ref + h,  q̈_ref = J⁺ (u_p − J̇q̇) − (I − J⁺J) D q̇,
///
/// with u_p of eq. 22 and D = `null_damping` · I. It realises p̈ = u_p like eq. 5 but leaves the
/// null motion uncontrolled except for damping, the behaviour the paper contrasts its
/// controller with. Inputs: q, q̇, t. Output: τ. Ignores actuator limits. Reports a desired
/// null velocity of zero. Assumes a planar arm with n ≥ 2. Allocates nothing per step.
#[derive(Debug, Clone)]
pub struct ResolvedAcceleration {
    model: RobotModel,
    data: RobotData,
    trajectory: Trajectory,
    kp: [f64; 2],
    kv: [f64; 2],
    damping: f64,
    jpinv: DMatrix<f64>,
    qdd_ref: DVector<f64>,
    tmp: DVector<f64>,
}

impl ResolvedAcceleration {
    /// Builds the controller from a run configuration.
    pub fn new(cfg: &RunConfig, model: &RobotModel) -> Result<Self, ControlError> {
        let n = model.dof();
        Ok(Self {
            model: model.clone(),
            data: RobotData::new(model),
            trajectory: cfg.task.clone(),
            kp: [cfg.controller.kp[0], cfg.controller.kp[1]],
            kv: [cfg.controller.kv[0], cfg.controller.kv[1]],
            damping: cfg.controller.null_damping,
            jpinv: DMatrix::zeros(n, 2),
            qdd_ref: DVector::zeros(n),
            tmp: DVector::zeros(n),
        })
    }
}

impl Controller for ResolvedAcceleration {
    fn name(&self) -> &'static str {
        "resolved-acceleration"
    }

    fn reset(&mut self) {}

    fn compute(
        &mut self,
        input: &ControlInput<'_>,
        out: &mut ControlOutput,
    ) -> Result<(), ControlError> {
        let n = self.model.dof();
        let d = &mut self.data;
        task_kinematics(&self.model, d, input.q, input.qd);
        // M and h at the positions task_kinematics just computed.
        crba_from_kinematics(&self.model, d);
        nonlinear_effects_from_kinematics(&self.model, d, input.qd);
        let des = self.trajectory.sample(input.t);
        let mut rhs = [0.0; 2];
        for i in 0..2 {
            rhs[i] =
                des.a[i] + self.kv[i] * (des.v[i] - d.pdot[i]) + self.kp[i] * (des.p[i] - d.p[i])
                    - d.jdot_qdot[i];
        }
        let (mut a00, mut a01, mut a11) = (0.0, 0.0, 0.0);
        for j in 0..n {
            a00 += d.jac[(0, j)] * d.jac[(0, j)];
            a01 += d.jac[(0, j)] * d.jac[(1, j)];
            a11 += d.jac[(1, j)] * d.jac[(1, j)];
        }
        let det = a00 * a11 - a01 * a01;
        if !(det > 0.0 && det.is_finite()) {
            return Err(ControlError::Dynamics {
                step: input.step,
                source: cosim_common::dynamics::DynamicsError::Singular {
                    manipulability: det.max(0.0).sqrt(),
                },
            });
        }
        let (k00, k01, k11) = (a11 / det, -a01 / det, a00 / det);
        for j in 0..n {
            self.jpinv[(j, 0)] = d.jac[(0, j)] * k00 + d.jac[(1, j)] * k01;
            self.jpinv[(j, 1)] = d.jac[(0, j)] * k01 + d.jac[(1, j)] * k11;
        }
        // q̈_ref = J⁺ rhs − D (q̇ − J⁺ J q̇)
        let jqd = [d.pdot[0], d.pdot[1]];
        for j in 0..n {
            let proj = self.jpinv[(j, 0)] * jqd[0] + self.jpinv[(j, 1)] * jqd[1];
            self.tmp[j] = input.qd[j] - proj;
            self.qdd_ref[j] = self.jpinv[(j, 0)] * rhs[0] + self.jpinv[(j, 1)] * rhs[1]
                - self.damping * self.tmp[j];
        }
        out.tau_raw.copy_from(&d.h);
        out.tau_raw.gemv(1.0, &d.m, &self.qdd_ref, 1.0);
        out.tau.copy_from(&out.tau_raw);
        out.p_d = des.p;
        out.v_d = des.v;
        out.vnull_d.fill(0.0);
        out.saturated = 0;
        out.task_not_held = false;
        if out.tau.iter().any(|x| !x.is_finite()) {
            return Err(ControlError::NonFinite {
                step: input.step,
                tau: out.tau.iter().copied().collect(),
            });
        }
        Ok(())
    }
}
