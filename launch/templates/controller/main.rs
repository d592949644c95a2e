//! {{name}}: a cosim controller of your own, written by `cosim new controller {{name}}`.
//!
//! The law here is computed-torque joint control, a small model-based law to start from:
//!
//! ```text
//! q̈_ref = ω² (q_goal − q) − 2ω q̇          the acceleration each joint should have
//! τ     = M(q) q̈_ref + h(q, q̇)            = rnea(q, q̇, q̈_ref): one call
//! ```
//!
//! h holds the Coriolis, centrifugal and gravity torques, so with the model exact every
//! joint's error e = q_goal − q obeys ë + 2ω ė + ω² e = 0: critically damped, the coupling
//! between the joints and gravity cancelled. By default it holds the run's initial
//! configuration. Its parameters are the configuration's `[controller.{{name}}]` table:
//!
//! ```toml
//! [controller.{{name}}]
//! omega = 10.0               # rad/s, the bandwidth (default 10)
//! q_goal = [0.3, 0.6, 0.6]   # rad, one per joint (default: the run's initial q)
//! ```
//!
//! Your own law goes in `compute` (marked "YOUR LAW" below); what it needs from the run (the
//! model, the configuration, your parameters, buffers sized once) is built in `from_config`.
//! The API: `cargo doc --open -p cosim-common -p cosim-controller` in this directory, and the
//! checkout's docs/controllers.md.

use cosim_common::formats::config::{ConfigError, RunConfig};
use cosim_common::physics::dynamics::{forward_kinematics, rnea, RobotData};
use cosim_common::physics::model::RobotModel;
use cosim_controller::{ControlError, ControlInput, ControlOutput, Controller};
use nalgebra::DVector;
use serde::Deserialize;

/// The controller's name: in its messages, in the plant's `summary.json` and as the name of
/// its table in the configuration (`[controller.{{name}}]`). The package's name.
const NAME: &str = env!("CARGO_PKG_NAME");

/// `[controller.{{name}}]`; every key optional, a key not listed here is refused by name.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct Params {
    /// Bandwidth ω, rad/s (default 10).
    omega: Option<f64>,
    /// The configuration to hold, rad (m for prismatic joints); default the run's initial q.
    q_goal: Option<Vec<f64>>,
}

/// Everything a step needs, allocated once: `compute` allocates nothing.
struct ComputedTorque {
    model: RobotModel,
    /// Buffers of the dynamics algorithms (`crba`, `rnea`, `forward_kinematics`, …).
    data: RobotData,
    omega: f64,
    q_goal: DVector<f64>,
    /// The tip position at q_goal, reported to the plant as the desired task point.
    tip_goal: [f64; 3],
    /// q̈_ref of the current step.
    qdd_ref: DVector<f64>,
}

impl ComputedTorque {
    /// Builds the law for the run: `cfg` is the run's configuration, `model` its robot (with
    /// the torque limits of the run, none under `--no-torque-limits`).
    fn from_config(cfg: &RunConfig, model: &RobotModel) -> Result<Self, ControlError> {
        let config = |e: ConfigError| ControlError::Config(e.to_string());
        let n = model.dof();
        let params: Params = match cfg.controller.sub(NAME).map_err(config)? {
            Some(section) => section.parse().map_err(config)?,
            None => Params::default(),
        };
        let omega = params.omega.unwrap_or(10.0);
        if !(omega.is_finite() && omega > 0.0) {
            return Err(ControlError::Config(format!(
                "controller.{NAME}.omega: {omega} must be finite and > 0"
            )));
        }
        let q_goal = match params.q_goal {
            Some(q) if q.len() == n && q.iter().all(|x| x.is_finite()) => DVector::from_vec(q),
            Some(q) => {
                return Err(ControlError::Config(format!(
                    "controller.{NAME}.q_goal: needs {n} finite entries, got {q:?}"
                )))
            }
            // Where the plant starts the arm (explicit, or solved for as the file says).
            None => cfg.initial_q(model).map_err(config)?,
        };
        // Each command is held for one control period: the law is stable for ω dt well
        // under 1.
        let dt = cfg.dt_ns() as f64 * 1e-9;
        if omega * dt > 0.2 {
            return Err(ControlError::Config(format!(
                "controller.{NAME}.omega: {omega} rad/s is too fast for dt = {dt} s (keep ω·dt ≤ 0.2)"
            )));
        }
        let mut data = RobotData::new(model);
        let tip = *forward_kinematics(model, &mut data, &q_goal);
        Ok(Self {
            model: model.clone(),
            data,
            omega,
            q_goal,
            tip_goal: [tip.x, tip.y, tip.z],
            qdd_ref: DVector::zeros(n),
        })
    }
}

impl Controller for ComputedTorque {
    fn name(&self) -> &'static str {
        NAME
    }

    /// Called when the run starts afresh (a law with state, e.g. an integrator, clears it).
    fn reset(&mut self) {}

    /// One step: the measured state of step k (`input.q`, `input.qd`, `input.t`) in, the
    /// torque and its diagnostics out. Deterministic and allocation-free.
    fn compute(
        &mut self,
        input: &ControlInput<'_>,
        out: &mut ControlOutput,
    ) -> Result<(), ControlError> {
        // ---- YOUR LAW: replace from here … ----
        let w = self.omega;
        for i in 0..self.model.dof() {
            self.qdd_ref[i] = w * w * (self.q_goal[i] - input.q[i]) - 2.0 * w * input.qd[i];
        }
        let tau = rnea(
            &self.model,
            &mut self.data,
            input.q,
            input.qd,
            &self.qdd_ref,
        );
        out.tau_raw.copy_from(tau);
        // ---- … to here. Other pieces of the model at this state, each into `self.data`:
        //   crba(&self.model, &mut self.data, input.q)               M(q)
        //   nonlinear_effects(&self.model, &mut self.data, q, qd)    h(q, q̇)
        //   rnea(&self.model, &mut self.data, q, &zero, &zero)       g(q), gravity alone
        //   task_kinematics(&self.model, &mut self.data, q, qd)      tip p, J, J̇q̇ (data.jac, …)
        // (cosim_common::physics::dynamics; cfg.task in `from_config` is the run's trajectory.)

        // The command: the raw torque as it is; the plant clips it to the actuator limits
        // and logs the clipped value. A law that handles the limits itself writes its own τ.
        out.tau.copy_from(&out.tau_raw);
        // Diagnostics the plant logs: the desired task point (here the tip at q_goal), the
        // desired task and null velocities, and which joints are commanded past their limits.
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
            // The run fails with this message rather than sending the plant a NaN.
            Err(ControlError::NonFinite {
                step: input.step,
                tau: out.tau.iter().copied().collect(),
            })
        }
    }
}

/// The controller process: the flags every cosim controller takes (`--run`, `--config`,
/// `--no-torque-limits`, `--wait`, `--transport`), the meeting with the plant, Ctrl-C and
/// SIGTERM, and errors as `{{name}}: error: …` with exit status 1.
fn main() -> std::process::ExitCode {
    cosim_controller::cli::serve(NAME, |cfg, model| {
        Ok(Box::new(ComputedTorque::from_config(cfg, model)?))
    })
}
