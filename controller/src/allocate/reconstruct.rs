//! `reconstruct`: reconstruction of a saturated control torque using the redundancy
//! (eqs. 14–21).

use cosim_common::msg::MAX_DOF;
use cosim_common::physics::dynamics::{DynamicsError, RobotData};
use cosim_common::physics::linalg::{solve_lse, LseWorkspace, Mat, RANK_TOL};
use cosim_common::physics::model::RobotModel;
use nalgebra::{DMatrix, DVector};

use super::{inverse_inertia, Allocation, Allocator};

/// What the reconstruction did at one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SaturationReport {
    /// Joints held at a torque limit in τ*, bit i = joint i+1.
    pub saturated: u32,
    /// Passes of the active-set loop (0 when nothing saturated).
    pub passes: u32,
    /// True when J M⁻¹ τ* = J M⁻¹ τ holds (constraint consistent, n − s ≥ m).
    pub task_held: bool,
    /// |J M̂⁻¹ τ̃ − d|, m/s²: the task-acceleration error left (0 when held).
    pub task_residual: f64,
    /// |N^T M̂⁻¹ τ̃ − f|, rad/s²: the null-acceleration change the reconstruction causes (eq. 17).
    pub null_residual: f64,
}

/// Torque reconstruction under saturation (eqs. 14–21).
///
/// Given the nominal torque τ (eq. 5), the joints outside their limits form the saturated set
/// S (s joints); τ̂ is τ with those entries at the violated bound and Δτ = τ_S − τ̂_S (eq. 9).
/// The unsaturated joints receive the extra torque τ̃ ∈ R^{n−s} that solves the LSE problem
/// (eqs. 18–19)
///
///   min |Nᵀ M̂⁻¹ τ̃ − f|  subject to  J M̂⁻¹ τ̃ = d,
///   d = (J M⁻¹)_S Δτ,  f = Nᵀ (M⁻¹)_S Δτ,
///
/// by the closed form of eqs. 20–21 (appendix eqs. 27–28, [`solve_lse`]), and
/// τ* = τ̂ + τ̃₀ (eq. 15), so that J M⁻¹ τ* = J M⁻¹ τ: the task closed loop p̈ = u_p is kept.
///
/// Beyond the paper: if τ* drives further joints past their limits, they join S and the
/// problem is solved again (at most n passes). When n − s < m, or the constraint is
/// inconsistent, the task cannot be held: τ̃ is then the least-squares choice of the solver
/// (minimal |J M̂⁻¹ τ̃ − d|, then minimal length) and the report says so; the result is never NaN.
///
/// Inputs: τ and M, J, N at the current state (from [`crate::Kdc`]). Output: τ*, within the
/// limits: every pass leaves the saturated joints at a bound, and the loop ends only when no
/// free joint is past one (or none is free). Allocates nothing per step.
#[derive(Debug, Clone)]
pub struct Reconstruction {
    m_inv: DMatrix<f64>,
    chol: DMatrix<f64>,
    col: DVector<f64>,
    /// J M⁻¹, (m × n).
    jm: DMatrix<f64>,
    /// Nᵀ M⁻¹, (r × n).
    nm: DMatrix<f64>,
    c: Mat,
    e: Mat,
    d: Vec<f64>,
    f: Vec<f64>,
    x: Vec<f64>,
    free: Vec<usize>,
    ws: LseWorkspace,
}

impl Reconstruction {
    /// Buffers for `model`.
    pub fn new(model: &RobotModel) -> Self {
        let (n, m, r) = (model.dof(), model.task_dim(), model.redundancy());
        Self {
            m_inv: DMatrix::zeros(n, n),
            chol: DMatrix::zeros(n, n),
            col: DVector::zeros(n),
            jm: DMatrix::zeros(m, n),
            nm: DMatrix::zeros(r, n),
            c: Mat::with_capacity(m.max(n), n),
            e: Mat::with_capacity(n, n),
            d: vec![0.0; m.max(n)],
            f: vec![0.0; n],
            x: vec![0.0; n],
            free: Vec::with_capacity(n),
            ws: LseWorkspace::new(n),
        }
    }

    /// Eqs. 14–21: writes τ* into `tau_star` given the nominal `tau` and the model quantities
    /// at the same state in `data` (M in `data.m`, J in `data.jac`, N in `data.null`).
    pub fn reconstruct_torque(
        &mut self,
        model: &RobotModel,
        data: &RobotData,
        tau: &DVector<f64>,
        tau_star: &mut DVector<f64>,
    ) -> Result<SaturationReport, DynamicsError> {
        let (n, m, r) = (model.dof(), model.task_dim(), model.redundancy());
        let mut report = SaturationReport {
            saturated: 0,
            passes: 0,
            task_held: true,
            task_residual: 0.0,
            null_residual: 0.0,
        };
        tau_star.copy_from(tau);
        // τ̂: saturated entries at their violated bound.
        let mut sat = model.limit_violations(tau.as_slice());
        if sat == 0 {
            return Ok(report);
        }
        // M⁻¹ by Cholesky, then J M⁻¹ and Nᵀ M⁻¹.
        inverse_inertia(data, &mut self.chol, &mut self.col, &mut self.m_inv)?;
        self.jm.gemm(1.0, &data.jac, &self.m_inv, 0.0);
        if r > 0 {
            self.nm.gemm_tr(1.0, &data.null, &self.m_inv, 0.0);
        }
        let limits = model.torque_limits();
        let mut hat = [0.0; MAX_DOF];
        debug_assert!(n <= MAX_DOF);
        for pass in 1..=n as u32 {
            report.passes = pass;
            for k in 0..n {
                hat[k] = tau[k];
                if sat & (1 << k) != 0 {
                    let lim = limits[k].expect("only limited joints saturate");
                    // A joint added in a later pass is held at the bound its τ* crossed.
                    hat[k] = lim.clamp(tau_star[k]).0;
                }
            }
            self.free.clear();
            self.free.extend((0..n).filter(|k| sat & (1 << k) == 0));
            let nf = self.free.len();
            // d = (J M⁻¹)_S Δτ, f = Nᵀ (M⁻¹)_S Δτ (eqs. 14, 17).
            for i in 0..m {
                self.d[i] = (0..n)
                    .filter(|k| sat & (1 << k) != 0)
                    .map(|k| self.jm[(i, k)] * (tau[k] - hat[k]))
                    .sum();
            }
            for i in 0..r {
                self.f[i] = (0..n)
                    .filter(|k| sat & (1 << k) != 0)
                    .map(|k| self.nm[(i, k)] * (tau[k] - hat[k]))
                    .sum();
            }
            // C = J M̂⁻¹ (eq. 19), E = Nᵀ M̂⁻¹ (eq. 18).
            self.c.reshape_zeroed(m, nf);
            self.e.reshape_zeroed(r, nf);
            for (jf, &k) in self.free.iter().enumerate() {
                for i in 0..m {
                    self.c[(i, jf)] = self.jm[(i, k)];
                }
                for i in 0..r {
                    self.e[(i, jf)] = self.nm[(i, k)];
                }
            }
            let lse = solve_lse(
                &self.c,
                &self.d,
                &self.e,
                &self.f,
                RANK_TOL,
                &mut self.ws,
                &mut self.x,
            );
            // τ* = τ̂ + τ̃₀ (eq. 15).
            for k in 0..n {
                tau_star[k] = hat[k];
            }
            for (jf, &k) in self.free.iter().enumerate() {
                tau_star[k] += self.x[jf];
            }
            let scale = self.d[..m].iter().fold(1.0f64, |a, x| a.max(x.abs()));
            report.task_residual = lse.constraint_residual;
            report.task_held = nf >= m && lse.constraint_residual <= 1e-9 * scale;
            let mut null_res2 = 0.0;
            for i in 0..r {
                let mut e_x = 0.0;
                for jf in 0..nf {
                    e_x += self.e[(i, jf)] * self.x[jf];
                }
                null_res2 += (e_x - self.f[i]).powi(2);
            }
            report.null_residual = null_res2.sqrt();
            let newly = model.limit_violations(tau_star.as_slice()) & !sat;
            if newly == 0 || nf == 0 {
                break;
            }
            sat |= newly;
        }
        report.saturated = sat | model.at_limit(tau_star.as_slice());
        if tau_star.iter().any(|x| !x.is_finite()) {
            // Never hand NaN to the plant: fall back to the clipped nominal torque.
            tau_star.copy_from(tau);
            model.clamp_torque_mut(tau_star.as_mut_slice());
            report.task_held = false;
        }
        Ok(report)
    }
}

/// The `reconstruct` allocator: τ* as [`Reconstruction::reconstruct_torque`] computes it, with
/// its report: the passes as iterations, and the LSE problem's residuals, |J M̂⁻¹ τ̃ − d| =
/// |J M⁻¹ (τ* − τ)| and |Nᵀ M̂⁻¹ τ̃ − f| = |Nᵀ M⁻¹ (τ* − τ)|, as the task residual and the null
/// degradation. It does not scale the task (s = 1).
impl Allocator for Reconstruction {
    fn allocate(
        &mut self,
        model: &RobotModel,
        data: &RobotData,
        tau_kdc: &DVector<f64>,
        tau: &mut DVector<f64>,
    ) -> Result<Allocation, DynamicsError> {
        let r = self.reconstruct_torque(model, data, tau_kdc, tau)?;
        Ok(Allocation {
            saturated: r.saturated,
            iterations: r.passes,
            task_scale: 1.0,
            task_held: r.task_held,
            task_residual: r.task_residual,
            null_degradation: r.null_residual,
        })
    }
}
