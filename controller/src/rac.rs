//! A conventional resolved-acceleration controller, as a baseline.

use cosim_common::formats::config::RunConfig;
use cosim_common::physics::dynamics::{
    crba_from_kinematics, nonlinear_effects_from_kinematics, task_kinematics, task_pinv, RobotData,
};
use cosim_common::physics::model::{RobotModel, TaskSpace};
use cosim_common::physics::trajectory::Trajectory;
use nalgebra::{DVector, Matrix3};

use crate::kdc::{initial_orientation, task_command};
use crate::params::BuiltinParams;
use crate::{ControlError, ControlInput, ControlOutput, Controller};

/// Resolved-acceleration control with joint damping of the null motion:
///
/// τ = M q̈_ref + h,  q̈_ref = J⁺ (u_p − J̇q̇) − (I − J⁺J) D q̇,
///
/// with u_p of eq. 22 ([`task_command`]) and D = `null_damping` · I. It realises ẍ = u_p like
/// eq. 5 but leaves the null motion uncontrolled except for damping, the behaviour the paper
/// contrasts its controller with. Inputs: q, q̇, t. Output: τ. Ignores actuator limits.
/// Reports a desired null velocity of zero. Any n ≥ m. Allocates nothing per step.
#[derive(Debug, Clone)]
pub struct ResolvedAcceleration {
    model: RobotModel,
    data: RobotData,
    trajectory: Trajectory,
    kp: Vec<f64>,
    kv: Vec<f64>,
    damping: f64,
    r_d: Matrix3<f64>,
    u: DVector<f64>,
    qdd_ref: DVector<f64>,
}

impl ResolvedAcceleration {
    /// Builds the controller from a run configuration.
    pub fn new(cfg: &RunConfig, model: &RobotModel) -> Result<Self, ControlError> {
        let (n, m) = (model.dof(), model.task_dim());
        let params = BuiltinParams::from_config(cfg, model)
            .map_err(|e| ControlError::Config(e.to_string()))?;
        let r_d = if model.task_space() == TaskSpace::Pose {
            initial_orientation(cfg, model)?
        } else {
            Matrix3::identity()
        };
        Ok(Self {
            model: model.clone(),
            data: RobotData::new(model),
            trajectory: cfg.task.clone(),
            kp: params.kp,
            kv: params.kv,
            damping: params.null_damping,
            r_d,
            u: DVector::zeros(m),
            qdd_ref: DVector::zeros(n),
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
        let (n, m) = (self.model.dof(), self.model.task_dim());
        let d = &mut self.data;
        task_kinematics(&self.model, d, input.q, input.qd);
        task_pinv(&self.model, d).map_err(|source| ControlError::Dynamics {
            step: input.step,
            source,
        })?;
        // M and h at the positions task_kinematics just computed.
        crba_from_kinematics(&self.model, d);
        nonlinear_effects_from_kinematics(&self.model, d, input.qd);
        let des = self.trajectory.sample(input.t);
        task_command(
            &self.model,
            d,
            &des,
            &self.r_d,
            &self.kp,
            &self.kv,
            &mut self.u,
            out,
        );
        for i in 0..m {
            self.u[i] -= d.jdot_qdot[i];
        }
        // q̈_ref = J⁺ (u − J̇q̇) − D (q̇ − J⁺ J q̇)
        for j in 0..n {
            let (mut task, mut proj) = (0.0, 0.0);
            for i in 0..m {
                task += d.jac_pinv[(j, i)] * self.u[i];
                proj += d.jac_pinv[(j, i)] * d.xdot[i];
            }
            self.qdd_ref[j] = task - self.damping * (input.qd[j] - proj);
        }
        out.tau_raw.copy_from(&d.h);
        out.tau_raw.gemv(1.0, &d.m, &self.qdd_ref, 1.0);
        out.tau.copy_from(&out.tau_raw);
        out.vnull_d.fill(0.0);
        out.saturated = 0;
        out.task_not_held = false;
        out.task_residual = 0.0;
        out.task_scale = 1.0;
        out.iterations = 0;
        if out.tau.iter().any(|x| !x.is_finite()) {
            return Err(ControlError::NonFinite {
                step: input.step,
                tau: out.tau.iter().copied().collect(),
            });
        }
        Ok(())
    }
}
