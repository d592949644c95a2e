//! cosim controllers: pure control laws behind one [`Controller`] trait, and the runtime that
//! connects a controller to a plant through a [`cosim_common::transport::ControllerLink`].
//!
//! Built-in controllers ([`ControllerKind`]): the kinematically decomposed dynamic controller
//! (eq. 5 with eqs. 22–24, [`kdc`]) with each torque allocator of [`allocate`], named after it:
//! - `clip`: eq. 5 sent as computed and flagged where it exceeds a limit; the plant's
//!   actuators clip it (the paper's Fig. 2; with the limits removed it is the paper's Fig. 1);
//! - `reconstruct`: eq. 5 followed by the torque reconstruction of eqs. 14–21 (Fig. 3);
//! - `sns`, `qp`: eq. 5 followed by saturation in the null space, or by the torque QP
//!   (docs/allocation.md);
//!
//! and `resolved-acceleration`, a conventional resolved-acceleration controller with joint
//! damping of the null motion, to compare against.
//!
//! Controllers are deterministic functions of their state and input: no clocks, no I/O.
#![warn(missing_docs)]

pub mod allocate;
pub mod cli;
pub mod inprocess;
pub mod kdc;
pub mod params;
pub mod rac;
pub mod runtime;

use cosim_common::formats::config::RunConfig;
use cosim_common::msg::MAX_TASK;
use cosim_common::physics::dynamics::DynamicsError;
use cosim_common::physics::model::RobotModel;
use nalgebra::DVector;

pub use allocate::reconstruct::{Reconstruction, SaturationReport};
use allocate::AllocatorKind;
pub use kdc::Kdc;
pub use rac::ResolvedAcceleration;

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
    /// The kinematically decomposed dynamic controller (eq. 5) with this torque allocator
    /// ([`kdc::KdcController`]); named after the allocator.
    Kdc(AllocatorKind),
    /// Resolved-acceleration control with joint damping of the null motion (baseline).
    ResolvedAcceleration,
}

/// The KDC controllers by their command-line names, as the rest of the workspace spells them.
#[allow(non_upper_case_globals)]
impl ControllerKind {
    /// `clip`: eq. 5 sent as computed; the plant's actuator limits clip it.
    pub const Clip: Self = Self::Kdc(AllocatorKind::Clip);
    /// `reconstruct`: eq. 5, the saturated torque reconstructed with the redundancy (eqs. 14–21).
    pub const Reconstruct: Self = Self::Kdc(AllocatorKind::Reconstruct);
    /// `sns`: eq. 5, then saturation in the null space with task scaling ([`allocate::sns`]).
    pub const Sns: Self = Self::Kdc(AllocatorKind::Sns);
    /// `qp`: eq. 5, then the torque QP: least null degradation with the task held and the
    /// limits met ([`allocate::qp`]).
    pub const Qp: Self = Self::Kdc(AllocatorKind::Qp);
}

impl ControllerKind {
    /// All built-in controllers, in the order `--list` and the help texts give them. Holds
    /// `Kdc(a)` for every `a` of [`AllocatorKind::ALL`] (tested).
    pub const ALL: [ControllerKind; 5] = [
        Self::Clip,
        Self::Reconstruct,
        Self::ResolvedAcceleration,
        Self::Sns,
        Self::Qp,
    ];

    /// Command-line name: the allocator's for the KDC controllers.
    pub fn name(self) -> &'static str {
        match self {
            Self::Kdc(a) => a.name(),
            Self::ResolvedAcceleration => "resolved-acceleration",
        }
    }

    /// One-line description for `--list`.
    pub fn describe(self) -> &'static str {
        match self {
            Self::Kdc(AllocatorKind::Clip) => "kinematically decomposed dynamic controller (eq. 5, eqs. 22-24) sent as computed; the plant's actuator limits clip it (paper Fig. 2; Fig. 1 with --no-torque-limits)",
            Self::Kdc(AllocatorKind::Reconstruct) => "eq. 5 with the saturated torque reconstructed through the redundancy (eqs. 14-21, paper Fig. 3)",
            Self::ResolvedAcceleration => "resolved-acceleration control, null motion only damped (baseline)",
            Self::Kdc(AllocatorKind::Sns) => "eq. 5 with saturation in the null space: the most critical joint saturated in turn, the task acceleration scaled when it cannot be met (docs/allocation.md)",
            Self::Kdc(AllocatorKind::Qp) => "eq. 5 with the torque QP: least null-space degradation subject to the task identity and the limits, clarabel (docs/allocation.md)",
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
    /// `qp` ([`AllocatorKind::allocation_free`]).
    pub fn allocation_free(self) -> bool {
        match self {
            Self::Kdc(a) => a.allocation_free(),
            Self::ResolvedAcceleration => true,
        }
    }

    /// Builds the controller for a configuration.
    pub fn build(
        self,
        cfg: &RunConfig,
        model: &RobotModel,
    ) -> Result<Box<dyn Controller>, ControlError> {
        Ok(match self {
            Self::Kdc(a) => Box::new(kdc::KdcController::new(cfg, model, a)?),
            Self::ResolvedAcceleration => Box::new(ResolvedAcceleration::new(cfg, model)?),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_allocator_is_a_built_in_controller_of_its_name() {
        let cfg = RunConfig::from_file(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/paper.toml"),
        )
        .unwrap();
        let model = cfg.model().unwrap();
        for a in AllocatorKind::ALL {
            let kind = ControllerKind::Kdc(a);
            assert!(
                ControllerKind::ALL.contains(&kind),
                "{} not listed",
                a.name()
            );
            assert_eq!(ControllerKind::from_name(a.name()), Some(kind));
            assert_eq!(kind.build(&cfg, &model).unwrap().name(), a.name());
            assert_eq!(kind.allocation_free(), a.allocation_free());
        }
        let names: Vec<_> = ControllerKind::ALL.map(ControllerKind::name).into();
        let mut unique = names.clone();
        unique.sort_unstable();
        unique.dedup();
        assert_eq!(unique.len(), names.len(), "{names:?}");
    }
}
