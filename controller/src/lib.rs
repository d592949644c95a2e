//! cosim controllers: pure control laws behind one [`Controller`] trait, and the runtime that
//! connects a controller to a plant through a [`cosim_common::transport::ControllerLink`].
//!
//! Built-in controllers ([`ControllerKind`]):
//! - `clip`: the kinematically decomposed dynamic controller (eq. 5 with eqs. 22–24), sent as
//!   computed and flagged where it exceeds a limit; the plant's actuators clip it (the paper's
//!   Fig. 2; with the limits removed it is the paper's Fig. 1);
//! - `reconstruct`: eq. 5 followed by the torque reconstruction of eqs. 14–21 (Fig. 3);
//! - `resolved-acceleration`: a conventional resolved-acceleration controller with joint damping
//!   of the null motion, to compare against.
//!
//! Controllers are deterministic functions of their state and input: no clocks, no I/O.
#![warn(missing_docs)]

pub mod allocate;
pub mod cli;
pub mod inprocess;
pub mod kdc;
pub mod params;
pub mod rac;
pub mod reconstruct;
pub mod runtime;

use cosim_common::formats::config::RunConfig;
use cosim_common::msg::MAX_TASK;
use cosim_common::physics::dynamics::DynamicsError;
use cosim_common::physics::model::RobotModel;
use nalgebra::DVector;

pub use kdc::Kdc;
pub use rac::ResolvedAcceleration;
pub use reconstruct::{Reconstruction, SaturationReport};

/// What a controller sees at control step k.
#[derive(Debug, Clone, Copy)]
pub struct ControlInput<'a> {
    /// Step k.
    pub step: u64,
    /// t_k = k · dt, s.
    pub t: f64,
    /// Measured joint positions q(t_k), rad.
    pub q: &'a DVector<f64>,
    /// Measured joint velocities q̇(t_k), rad/s.
    pub qd: &'a DVector<f64>,
}

/// What a controller produces at one step: the command and its diagnostics.
#[derive(Debug, Clone, PartialEq)]
pub struct ControlOutput {
    /// Torque to command, N·m, (n).
    pub tau: DVector<f64>,
    /// Torque of the nominal law before any limit handling, N·m, (n).
    pub tau_raw: DVector<f64>,
    /// Desired task coordinates x_d (first m entries: position, m; for a pose task then the
    /// rotation vector of the desired orientation, rad).
    pub p_d: [f64; MAX_TASK],
    /// Desired task velocity ẋ_d (linear, m/s; angular, rad/s).
    pub v_d: [f64; MAX_TASK],
    /// Desired null velocity, rad/s, (r).
    pub vnull_d: DVector<f64>,
    /// Joints the controller found (or left) at their torque limit, bit i = joint i+1.
    pub saturated: u32,
    /// The task could not be held exactly by the reconstruction.
    pub task_not_held: bool,
    /// |J M⁻¹ τ − J M⁻¹ τ_cmd|-type residual of the reconstruction: the task acceleration it
    /// could not deliver, m/s² (0 when held or not reconstructing).
    pub task_residual: f64,
    /// Task scale s ∈ [0, 1] of the torque allocation: the share of the task acceleration kept
    /// (1 for every law that does not scale its task).
    pub task_scale: f64,
    /// Iterations of the torque allocation (0 when none were needed).
    pub iterations: u32,
}

impl ControlOutput {
    /// Zeroed buffers for `model`.
    pub fn new(model: &RobotModel) -> Self {
        Self {
            tau: DVector::zeros(model.dof()),
            tau_raw: DVector::zeros(model.dof()),
            p_d: [0.0; MAX_TASK],
            v_d: [0.0; MAX_TASK],
            vnull_d: DVector::zeros(model.redundancy()),
            saturated: 0,
            task_not_held: false,
            task_residual: 0.0,
            task_scale: 1.0,
            iterations: 0,
        }
    }
}

/// A controller that cannot produce a torque.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ControlError {
    /// The state is singular or otherwise outside what the law handles.
    #[error("step {step}: {source}")]
    Dynamics {
        /// Step at which it happened.
        step: u64,
        /// What failed.
        source: DynamicsError,
    },
    /// The law produced a non-finite torque.
    #[error("step {step}: the control law produced a non-finite torque {tau:?}")]
    NonFinite {
        /// The step whose state the law was answering.
        step: u64,
        /// The torque.
        tau: Vec<f64>,
    },
    /// The configuration does not suit this controller.
    #[error("{0}")]
    Config(String),
}

/// A control law: state in, torque out.
///
/// Implementations own their model and per-step buffers and allocate nothing in
/// [`Controller::compute`] (the built-in `qp` is the one exception, see
/// [`ControllerKind::allocation_free`]). They must be deterministic: the same sequence of inputs after
/// [`Controller::reset`] gives bit-identical outputs.
pub trait Controller: Send {
    /// Name as used on the command line.
    fn name(&self) -> &'static str;
    /// Clears all internal state; called before step 0.
    fn reset(&mut self);
    /// Computes the command for one step into `out`.
    fn compute(
        &mut self,
        input: &ControlInput<'_>,
        out: &mut ControlOutput,
    ) -> Result<(), ControlError>;
}

/// The built-in controllers, selectable by name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ControllerKind {
    /// Kinematically decomposed dynamic controller (eq. 5) sent as computed; the plant's
    /// actuator limits clip it (saturation flagged).
    Clip,
    /// Eq. 5, then the saturated torque is reconstructed with the redundancy (eqs. 14–21).
    Reconstruct,
    /// Resolved-acceleration control with joint damping of the null motion (baseline).
    ResolvedAcceleration,
    /// Eq. 5, then saturation in the null space with task scaling ([`allocate::sns`]).
    Sns,
    /// Eq. 5, then the torque QP: least null degradation with the task held and the limits
    /// met ([`allocate::qp`]).
    Qp,
}

impl ControllerKind {
    /// All built-in controllers.
    pub const ALL: [ControllerKind; 5] = [
        Self::Clip,
        Self::Reconstruct,
        Self::ResolvedAcceleration,
        Self::Sns,
        Self::Qp,
    ];

    /// Command-line name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Clip => "clip",
            Self::Reconstruct => "reconstruct",
            Self::ResolvedAcceleration => "resolved-acceleration",
            Self::Sns => "sns",
            Self::Qp => "qp",
        }
    }

    /// One-line description for `--list`.
    pub fn describe(self) -> &'static str {
        match self {
            Self::Clip => "kinematically decomposed dynamic controller (eq. 5, eqs. 22-24) sent as computed; the plant's actuator limits clip it (paper Fig. 2; Fig. 1 with --no-torque-limits)",
            Self::Reconstruct => "eq. 5 with the saturated torque reconstructed through the redundancy (eqs. 14-21, paper Fig. 3)",
            Self::ResolvedAcceleration => "resolved-acceleration control, null motion only damped (baseline)",
            Self::Sns => "eq. 5 with saturation in the null space: the most critical joint saturated in turn, the task acceleration scaled when it cannot be met (docs/allocation.md)",
            Self::Qp => "eq. 5 with the torque QP: least null-space degradation subject to the task identity and the limits, clarabel (docs/allocation.md)",
        }
    }

    /// Parses a command-line name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == name)
    }

    /// The names, comma-separated, for help texts and errors.
    pub fn names() -> String {
        Self::ALL.map(Self::name).join(", ")
    }

    /// What to use instead of a name that once named a built-in controller.
    pub fn replacement_hint(name: &str) -> Option<&'static str> {
        (name == "nolimit").then_some(
            "`nolimit` sent the same torque as `clip`: use --controller clip --no-torque-limits \
             (the paper's Fig. 1)",
        )
    }

    /// Whether its `compute` allocates nothing (the contract of [`Controller`]): all but
    /// `qp`, whose solver sets itself up, with allocations, at every cycle it solves.
    pub fn allocation_free(self) -> bool {
        self != Self::Qp
    }

    /// Builds the controller for a configuration.
    pub fn build(
        self,
        cfg: &RunConfig,
        model: &RobotModel,
    ) -> Result<Box<dyn Controller>, ControlError> {
        Ok(match self {
            Self::Clip => Box::new(kdc::KdcController::new(
                cfg,
                model,
                kdc::TorqueHandling::Clip,
            )?),
            Self::Reconstruct => Box::new(kdc::KdcController::new(
                cfg,
                model,
                kdc::TorqueHandling::Reconstruct,
            )?),
            Self::ResolvedAcceleration => Box::new(ResolvedAcceleration::new(cfg, model)?),
            Self::Sns => Box::new(kdc::KdcController::new(
                cfg,
                model,
                kdc::TorqueHandling::Sns,
            )?),
            Self::Qp => Box::new(kdc::KdcController::new(
                cfg,
                model,
                kdc::TorqueHandling::Qp,
            )?),
        })
    }
}
