//! Gravity-compensated joint PD control, a controller outside cosim's built-in set, written
//! against the public API only: implement [`Controller`], read the parameters from the
//! configuration's `[controller.joint-pd]` table, hand a constructor to
//! [`cosim_controller::cli::serve`] (see `src/main.rs`).
//!
//! Law: τ = g(q) + K_p (q_goal − q) − K_d q̇, with g(q) the gravity torque (RNEA at q̇ = q̈ = 0).
//! Inputs: the measured q, q̇ of step k. Output: τ, and as the desired task point the tip
//! position at q_goal (orientation rows, for pose tasks, 0), with zero desired task and null
//! velocities. Assumptions: K_p, K_d ≥ 0 diagonal; the goal is a configuration, not a task
//! point, so the task error the plant logs is the tip's distance from where q_goal puts it.
//! It holds the start configuration by default, so with no limits and no disturbance the arm
//! stays put: the tests check exactly that, and the PD step response against its closed form.
#![warn(missing_docs)]

use cosim_common::formats::config::{ConfigError, RunConfig};
use cosim_common::physics::dynamics::{crba, forward_kinematics, rnea, RobotData};
use cosim_common::physics::model::RobotModel;
use cosim_controller::{ControlError, ControlInput, ControlOutput, Controller};
use nalgebra::DVector;
use serde::Deserialize;

/// `[controller.joint-pd]`; every key optional.
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointPdParams {
    /// Bandwidth of the default gains, rad/s (default 20): joint i gets K_p = ω² M_ii and
    /// K_d = 2ω M_ii, M = M(q_goal), a critically damped joint where the others hold still.
    pub omega: Option<f64>,
    /// K_p per joint, N·m/rad (default from `omega`).
    pub kp: Option<Vec<f64>>,
    /// K_d per joint, N·m·s/rad (default from `omega`). At dt = 1 ms keep K_d/M_ii well
    /// under 1000 1/s: a stiffer joint is unstable under the zero-order hold.
    pub kd: Option<Vec<f64>>,
    /// The configuration to hold, rad (default: the run's initial configuration).
    pub q_goal: Option<Vec<f64>>,
}

/// The controller: model, gains, goal and the buffers of one step.
#[derive(Debug, Clone)]
pub struct JointPd {
    model: RobotModel,
    data: RobotData,
    kp: DVector<f64>,
    kd: DVector<f64>,
    q_goal: DVector<f64>,
    tip_goal: [f64; 3],
    zero: DVector<f64>,
}

impl JointPd {
    /// Its name on the command line and in messages.
    pub const NAME: &'static str = "joint-pd";

    /// Builds it for `model` with the parameters of `cfg`'s `[controller.joint-pd]`.
    pub fn from_config(cfg: &RunConfig, model: &RobotModel) -> Result<Self, ControlError> {
        let config = |e: ConfigError| ControlError::Config(e.to_string());
        let n = model.dof();
        let section = cfg.controller.sub(Self::NAME).map_err(config)?;
        let p: JointPdParams = match &section {
            Some(s) => s.parse().map_err(config)?,
            None => JointPdParams::default(),
        };
        let q_goal = match p.q_goal {
            Some(q) if q.len() == n && q.iter().all(|x| x.is_finite()) => DVector::from_vec(q),
            Some(q) => {
                return Err(ControlError::Config(format!(
                    "controller.joint-pd.q_goal: needs {n} finite entries, got {q:?}"
                )))
            }
            None => cfg.initial_q(model).map_err(config)?,
        };
        let omega = p.omega.unwrap_or(20.0);
        if !(omega.is_finite() && omega > 0.0) {
            return Err(ControlError::Config(format!(
                "controller.joint-pd.omega: {omega} must be finite and > 0"
            )));
        }
        let mut data = RobotData::new(model);
        let m_diag: Vec<f64> = {
            let m = crba(model, &mut data, &q_goal);
            (0..n).map(|i| m[(i, i)]).collect()
        };
        let per_joint = |key: &str, v: Option<Vec<f64>>, default: &dyn Fn(f64) -> f64| {
            let v = v.unwrap_or_else(|| m_diag.iter().map(|&m| default(m)).collect());
            let bad = |rule: String| match &section {
                Some(s) => ControlError::Config(s.invalid(key, rule).to_string()),
                None => ControlError::Config(format!("controller.joint-pd.{key}: {rule}")),
            };
            if v.len() != n {
                return Err(bad(format!(
                    "needs {n} entries (one per joint), got {}",
                    v.len()
                )));
            }
            if let Some(x) = v.iter().find(|x| !(x.is_finite() && **x >= 0.0)) {
                return Err(bad(format!("{x} must be finite and ≥ 0")));
            }
            Ok(DVector::from_vec(v))
        };
        let kp = per_joint("kp", p.kp, &|m| omega * omega * m)?;
        let kd = per_joint("kd", p.kd, &|m| 2.0 * omega * m)?;
        let tip = *forward_kinematics(model, &mut data, &q_goal);
        Ok(Self {
            model: model.clone(),
            data,
            kp,
            kd,
            q_goal,
            tip_goal: [tip.x, tip.y, tip.z],
            zero: DVector::zeros(n),
        })
    }
}

impl Controller for JointPd {
    fn name(&self) -> &'static str {
        Self::NAME
    }

    fn reset(&mut self) {}

    fn compute(
        &mut self,
        input: &ControlInput<'_>,
        out: &mut ControlOutput,
    ) -> Result<(), ControlError> {
        let g = rnea(&self.model, &mut self.data, input.q, &self.zero, &self.zero);
        for i in 0..self.model.dof() {
            out.tau_raw[i] =
                g[i] + self.kp[i] * (self.q_goal[i] - input.q[i]) - self.kd[i] * input.qd[i];
        }
        out.tau.copy_from(&out.tau_raw);
        let m = self.model.task_dim();
        out.p_d = [0.0; 6];
        out.p_d[..m.min(3)].copy_from_slice(&self.tip_goal[..m.min(3)]);
        out.v_d = [0.0; 6];
        out.vnull_d.fill(0.0);
        out.saturated = self.model.limit_violations(out.tau.as_slice());
        out.task_not_held = false;
        out.task_residual = 0.0;
        out.task_scale = 1.0;
        out.iterations = 0;
        if out.tau.iter().all(|x| x.is_finite()) {
            Ok(())
        } else {
            Err(ControlError::NonFinite {
                step: input.step,
                tau: out.tau.iter().copied().collect(),
            })
        }
    }
}
