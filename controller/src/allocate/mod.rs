//! Torque allocation under actuator limits: given the nominal torque τ_kdc of eq. 5 at a
//! state, the torque to command. One trait, [`Allocator`], one factory, [`AllocatorKind::build`];
//! each method is one file. Every KDC controller holds one: `--controller NAME` is the KDC
//! with the allocator of that name ([`crate::ControllerKind::Kdc`]).
//!
//! | name | method | guarantees |
//! |---|---|---|
//! | `clip` | τ_kdc sent as computed, the joints past a limit flagged; the plant's actuators clip it ([`clip::Clip`]) | none: the only allocator that leaves the limits to the plant |
//! | `reconstruct` | the paper's reconstruction (eqs. 14–21), extended to joints it pushes past a limit ([`crate::Reconstruction`]) | within the limits; task identity J M⁻¹ τ = J M⁻¹ τ_kdc where n − s ≥ m and the constraint is consistent; null degradation minimal for the saturated set it ends with |
//! | `sns` | saturation in the null space: saturate the most critical joint, repeat; scale the task acceleration when it cannot be met ([`sns::Sns`]) | within the limits; the task direction kept, scaled by the largest s ∈ [0, 1] it finds; s = 1 and the reconstruction's result where the one-shot reconstruction is within the limits |
//! | `qp` | the quadratic program over τ: least null degradation subject to the task identity and the limits; where the identity is infeasible, the least task change first ([`qp::Qp`], clarabel) | within the limits; the optimum of that program, to the solver's tolerance; the reference the others are measured against |
//!
//! Every allocator reports per cycle ([`Allocation`]): the joints left at a limit, its
//! iterations, the task scale s, and what the result costs: the task-acceleration residual
//! |J M⁻¹ (τ − τ_kdc)| and the null-space degradation |Nᵀ M⁻¹ (τ − τ_kdc)|. `sns` and `qp`
//! compute these with [`Measure`]; `reconstruct` reports the residuals of its own LSE
//! problem, which are the same quantities (eqs. 18–19); `clip` changes nothing and reports 0.
//! The tests every allocator runs (`tests.rs`) hold each of them to these definitions.
//!
//! A new allocator: a file here with a type implementing [`Allocator`], a variant of
//! [`AllocatorKind`] (its name, and an arm in each of its matches), and its entry in
//! [`crate::ControllerKind::ALL`] with a description.

pub mod clip;
pub mod qp;
pub mod reconstruct;
pub mod sns;

use cosim_common::physics::dynamics::{DynamicsError, RobotData};
use cosim_common::physics::linalg::{cholesky_mut, cholesky_solve_mut};
use cosim_common::physics::model::RobotModel;
use nalgebra::{DMatrix, DVector};

use crate::Reconstruction;

/// What an allocator did at one cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Allocation {
    /// Joints at a torque limit in the result (for `clip`: past one), bit i = joint i+1.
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

/// What to command in place of τ_kdc, given the actuator limits.
///
/// `data` holds the quantities of the state the nominal torque was computed at: M
/// (`data.m`), h (`data.h`), J (`data.jac`), J̇ q̇ (`data.jdot_qdot`) and the null basis N
/// (`data.null`). The result goes into `tau`: finite, and within the limits whatever the
/// input for every allocator whose [`AllocatorKind::within_limits`] says so. Deterministic
/// (the same input gives the same bits, whatever came before) and, but for the ones
/// [`AllocatorKind::allocation_free`] names, allocation-free.
pub trait Allocator: Send {
    /// Writes the torque to command into `tau` and says what it did, every field of
    /// [`Allocation`] filled.
    fn allocate(
        &mut self,
        model: &RobotModel,
        data: &RobotData,
        tau_kdc: &DVector<f64>,
        tau: &mut DVector<f64>,
    ) -> Result<Allocation, DynamicsError>;
}

/// The allocators, selectable by name; each is the KDC controller of that name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AllocatorKind {
    /// τ_kdc as computed; the plant's actuators clip it.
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

    /// Its name, which is also the name of its controller on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Clip => "clip",
            Self::Reconstruct => "reconstruct",
            Self::Sns => "sns",
            Self::Qp => "qp",
        }
    }

    /// Whether every torque it returns is within the limits: all but `clip`, which leaves
    /// them to the plant.
    pub fn within_limits(self) -> bool {
        match self {
            Self::Clip => false,
            Self::Reconstruct | Self::Sns | Self::Qp => true,
        }
    }

    /// Whether [`Allocator::allocate`] allocates nothing: all but `qp`, whose solver sets
    /// itself up, with allocations, at every cycle it solves.
    pub fn allocation_free(self) -> bool {
        match self {
            Self::Qp => false,
            Self::Clip | Self::Reconstruct | Self::Sns => true,
        }
    }

    /// Buffers and solver for `model`.
    pub fn build(self, model: &RobotModel) -> Box<dyn Allocator> {
        match self {
            Self::Clip => Box::new(clip::Clip),
            Self::Reconstruct => Box::new(Reconstruction::new(model)),
            Self::Sns => Box::new(sns::Sns::new(model)),
            Self::Qp => Box::new(qp::Qp::new(model)),
        }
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
