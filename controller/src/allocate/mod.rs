//! Torque allocation under actuator limits: given the nominal torque τ_kdc of eq. 5 at a
//! state, a torque within the limits that keeps as much of the task, and then of the null
//! motion, as the method can. One trait, [`Allocator`], one factory, [`AllocatorKind::build`];
//! each method is one file.
//!
//! | name | method | guarantees |
//! |---|---|---|
//! | `clip` | τ_kdc clamped to the limits | within the limits; nothing else |
//! | `reconstruct` | the paper's reconstruction (eqs. 14–21), extended to joints it pushes past a limit ([`crate::Reconstruction`]) | task identity J M⁻¹ τ = J M⁻¹ τ_kdc where n − s ≥ m and the constraint is consistent; null degradation minimal for the saturated set it ends with |
//! | `sns` | saturation in the null space: saturate the most critical joint, repeat; scale the task acceleration when it cannot be met ([`sns::Sns`]) | within the limits; the task direction kept, scaled by the largest s ∈ [0, 1] it finds; s = 1 and the reconstruction's result where the one-shot reconstruction is within the limits |
//! | `qp` | the quadratic program over τ: least null degradation subject to the task identity and the limits; where the identity is infeasible, the least task change first ([`qp::Qp`], clarabel) | the optimum of that program, to the solver's tolerance; the reference the others are measured against |
//!
//! Every allocator reports per cycle ([`Allocation`]): the joints left at a limit, its
//! iterations and the task scale s; [`measure`] adds what the result costs, computed the same
//! way for all: the task-acceleration residual |J M⁻¹ (τ − τ_kdc)| and the null-space
//! degradation |Nᵀ M⁻¹ (τ − τ_kdc)|.

pub mod qp;
pub mod sns;

use cosim_common::physics::dynamics::{DynamicsError, RobotData};
use cosim_common::physics::linalg::{cholesky_mut, cholesky_solve_mut};
use cosim_common::physics::model::RobotModel;
use nalgebra::{DMatrix, DVector};

use crate::Reconstruction;

/// What an allocator did at one cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Allocation {
    /// Joints at a torque limit in the result, bit i = joint i+1.
    pub saturated: u32,
    /// Iterations of the method (active-set passes, SNS iterations, solver iterations; 0 when
    /// τ_kdc was within the limits).
    pub iterations: u32,
    /// Task scale s ∈ [0, 1]: the share of the commanded task acceleration kept (1: all; 1
    /// for the allocators that do not scale the task).
    pub task_scale: f64,
    /// The method met the task identity at s = 1 (to its own tolerance: 1e-9 relative for the
    /// reconstruction and SNS, the solver's for the QP).
    pub task_held: bool,
    /// |J M⁻¹ (τ − τ_kdc)|, m/s² (rad/s² for orientation rows): the task acceleration lost.
    pub task_residual: f64,
    /// |Nᵀ M⁻¹ (τ − τ_kdc)|, rad/s²: the null acceleration changed.
    pub null_degradation: f64,
}

impl Allocation {
    /// Nothing to do: τ_kdc within the limits.
    pub fn untouched() -> Self {
        Self {
            saturated: 0,
            iterations: 0,
            task_scale: 1.0,
            task_held: true,
            task_residual: 0.0,
            null_degradation: 0.0,
        }
    }
}

/// A way to bring τ_kdc within the actuator limits.
///
/// `data` holds the quantities of the state the nominal torque was computed at: M
/// (`data.m`), h (`data.h`), J (`data.jac`), J̇ q̇ (`data.jdot_qdot`) and the null basis N
/// (`data.null`). The result goes into `tau`; it must be within the limits whatever the input.
pub trait Allocator: Send {
    /// The name it is selected by.
    fn name(&self) -> &'static str;
    /// Writes the allocated torque into `tau` and says what it did ([`measure`] fills the
    /// residuals).
    fn allocate(
        &mut self,
        model: &RobotModel,
        data: &RobotData,
        tau_kdc: &DVector<f64>,
        tau: &mut DVector<f64>,
    ) -> Result<Allocation, DynamicsError>;
}

/// The allocators, selectable by name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AllocatorKind {
    /// τ_kdc clamped to the limits.
    Clip,
    /// The paper's reconstruction (eqs. 14–21) with its extension.
    Reconstruct,
    /// Saturation in the null space with task scaling.
    Sns,
    /// The quadratic program (clarabel).
    Qp,
}

impl AllocatorKind {
    /// Every allocator.
    pub const ALL: [AllocatorKind; 4] = [Self::Clip, Self::Reconstruct, Self::Sns, Self::Qp];

    /// Its name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Clip => "clip",
            Self::Reconstruct => "reconstruct",
            Self::Sns => "sns",
            Self::Qp => "qp",
        }
    }

    /// Buffers and solver for `model`.
    pub fn build(self, model: &RobotModel) -> Box<dyn Allocator> {
        match self {
            Self::Clip => Box::new(Clamp),
            Self::Reconstruct => Box::new(ReconstructAllocator(Reconstruction::new(model))),
            Self::Sns => Box::new(sns::Sns::new(model)),
            Self::Qp => Box::new(qp::Qp::new(model)),
        }
    }
}

/// τ_kdc clamped to the limits: what the plant's actuators do to it anyway.
#[derive(Debug, Clone, Copy)]
pub struct Clamp;

impl Allocator for Clamp {
    fn name(&self) -> &'static str {
        "clip"
    }

    fn allocate(
        &mut self,
        model: &RobotModel,
        _data: &RobotData,
        tau_kdc: &DVector<f64>,
        tau: &mut DVector<f64>,
    ) -> Result<Allocation, DynamicsError> {
        tau.copy_from(tau_kdc);
        let clamped = model.clamp_torque_mut(tau.as_mut_slice());
        Ok(Allocation {
            saturated: clamped | model.at_limit(tau.as_slice()),
            task_held: clamped == 0,
            ..Allocation::untouched()
        })
    }
}

/// [`Reconstruction`] as an allocator. Where it cannot hold the task its least-squares torque
/// may leave the limits; it is clamped then, and the report says the task was not held.
#[derive(Debug, Clone)]
pub struct ReconstructAllocator(pub Reconstruction);

impl Allocator for ReconstructAllocator {
    fn name(&self) -> &'static str {
        "reconstruct"
    }

    fn allocate(
        &mut self,
        model: &RobotModel,
        data: &RobotData,
        tau_kdc: &DVector<f64>,
        tau: &mut DVector<f64>,
    ) -> Result<Allocation, DynamicsError> {
        let r = self.0.reconstruct_torque(model, data, tau_kdc, tau)?;
        let clamped = model.clamp_torque_mut(tau.as_mut_slice());
        Ok(Allocation {
            saturated: r.saturated | clamped | model.at_limit(tau.as_slice()),
            iterations: r.passes,
            task_scale: 1.0,
            task_held: r.task_held && clamped == 0,
            task_residual: 0.0,
            null_degradation: 0.0,
        })
    }
}

/// M⁻¹ of the state in `data` into `m_inv` (by Cholesky, `chol` as scratch).
pub(crate) fn inverse_inertia(
    data: &RobotData,
    chol: &mut DMatrix<f64>,
    col: &mut DVector<f64>,
    m_inv: &mut DMatrix<f64>,
) -> Result<(), DynamicsError> {
    chol.copy_from(&data.m);
    if !cholesky_mut(chol) {
        return Err(DynamicsError::InertiaNotPositiveDefinite);
    }
    for j in 0..data.m.ncols() {
        col.fill(0.0);
        col[j] = 1.0;
        cholesky_solve_mut(chol, col);
        m_inv.set_column(j, col);
    }
    Ok(())
}

/// Computes the residuals of [`Allocation`] the same way for every allocator.
#[derive(Debug, Clone)]
pub struct Measure {
    chol: DMatrix<f64>,
    m_inv: DMatrix<f64>,
    col: DVector<f64>,
    qdd: DVector<f64>,
}

impl Measure {
    /// Buffers for `model`.
    pub fn new(model: &RobotModel) -> Self {
        Self::for_dof(model.dof())
    }

    fn for_dof(n: usize) -> Self {
        Self {
            chol: DMatrix::zeros(n, n),
            m_inv: DMatrix::zeros(n, n),
            col: DVector::zeros(n),
            qdd: DVector::zeros(n),
        }
    }

    /// Fills `a.task_residual` = |J M⁻¹ (τ − τ_kdc)| and `a.null_degradation` =
    /// |Nᵀ M⁻¹ (τ − τ_kdc)| at the state in `data`.
    pub fn measure(
        &mut self,
        data: &RobotData,
        tau_kdc: &DVector<f64>,
        tau: &DVector<f64>,
        a: &mut Allocation,
    ) -> Result<(), DynamicsError> {
        inverse_inertia(data, &mut self.chol, &mut self.col, &mut self.m_inv)?;
        self.col.copy_from(tau);
        self.col -= tau_kdc;
        self.qdd.gemv(1.0, &self.m_inv, &self.col, 0.0);
        let (m, r) = (data.jac.nrows(), data.null.ncols());
        let mut t2 = 0.0;
        for i in 0..m {
            let x: f64 = (0..self.qdd.len())
                .map(|k| data.jac[(i, k)] * self.qdd[k])
                .sum();
            t2 += x * x;
        }
        let mut n2 = 0.0;
        for j in 0..r {
            let x: f64 = (0..self.qdd.len())
                .map(|k| data.null[(k, j)] * self.qdd[k])
                .sum();
            n2 += x * x;
        }
        a.task_residual = t2.sqrt();
        a.null_degradation = n2.sqrt();
        Ok(())
    }
}

/// [`Measure::measure`] with buffers of its own (allocates; for one-off use).
pub fn measure(
    data: &RobotData,
    tau_kdc: &DVector<f64>,
    tau: &DVector<f64>,
    a: &mut Allocation,
) -> Result<(), DynamicsError> {
    Measure::for_dof(data.m.nrows()).measure(data, tau_kdc, tau, a)
}

#[cfg(test)]
mod tests;
