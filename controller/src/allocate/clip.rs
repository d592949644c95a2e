//! `clip`: τ_kdc sent as computed. The plant's actuators clip it to their limits (the paper's
//! Fig. 2; with the limits removed, Fig. 1).

use cosim_common::physics::dynamics::{DynamicsError, RobotData};
use cosim_common::physics::model::RobotModel;
use nalgebra::DVector;

use super::{Allocation, Allocator};

/// Passes τ_kdc through unchanged and flags the joints it drives past their limits: the task
/// is "held" and nothing is lost as far as the command goes; what the plant's clip costs shows
/// in the plant's `applied_task_residual`.
#[derive(Debug, Clone, Copy, Default)]
pub struct Clip;

impl Allocator for Clip {
    fn allocate(
        &mut self,
        model: &RobotModel,
        _data: &RobotData,
        tau_kdc: &DVector<f64>,
        tau: &mut DVector<f64>,
    ) -> Result<Allocation, DynamicsError> {
        tau.copy_from(tau_kdc);
        Ok(Allocation {
            saturated: model.limit_violations(tau.as_slice()),
            ..Allocation::untouched()
        })
    }
}
