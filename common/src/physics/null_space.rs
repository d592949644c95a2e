//! A null-space basis N(q) of the task Jacobian that is smooth along the motion, with Ṅ
//! consistent with it, for any degree of redundancy r = n − m.
//!
//! For r = 1 the unit null vector is unique up to sign; for r > 1 any rotation of a basis is
//! another basis, and bases from an SVD jump in sign and order from one state to the next. The
//! decomposition of eq. 5 needs one basis that varies smoothly, so [`NullSpace`] propagates it:
//!
//! 1. The first state (after [`NullSpace::reset`]) takes a basis from the projector
//!    P = I − J⁺J by Gram–Schmidt on its columns, largest remaining column first, and flips
//!    the last column so that det[J; Nᵀ] > 0 (for the paper's 3R arm this is N = ν/|ν| with
//!    ν = J₁ × J₂, the convention of the paper's example).
//! 2. Every later state projects the previous basis onto the new null space, A = P N_prev, and
//!    re-orthonormalises it symmetrically, N = A (AᵀA)^(−1/2) (the orthonormal matrix closest
//!    to A; (AᵀA)^(−1/2) by Newton–Schulz iteration, AᵀA = I − O(Δt²)). A is N_prev up to a
//!    change of order Δt in the row space of J and the symmetric factor adds no rotation within
//!    the null space, so the basis turns within the null space only at O(Δt²) per step (a
//!    Gram–Schmidt re-orthonormalisation would turn it at O(Δt²)·(1/Δt) = O(Δt) over a unit
//!    time): in the limit of small steps this is the parallel transport of the basis along q(t).
//! 3. Ṅ is the derivative of that transported basis: J N = 0 gives J Ṅ = −J̇ N, and no turning
//!    within the null space means Nᵀ Ṅ = 0, so Ṅ = −J⁺ J̇ N.
//!
//! The basis therefore depends on the path, not only on q, for r > 1 (for r = 1 it is a function
//! of q). A tracker is deterministic: the same sequence of states after a reset gives the same
//! bases to the bit, so the plant's log and the controller see the same N. If a step turns the
//! null space so far that a projected column vanishes (|A_c| < 1e-6, a jump rather than a
//! motion), the basis is rebuilt as in step 1.

use nalgebra::DMatrix;

use crate::physics::dynamics::{DynamicsError, RobotData};
use crate::physics::model::RobotModel;

/// Below this column norm a projected basis vector counts as lost.
const LOST_COLUMN: f64 = 1e-6;

/// Propagates a smooth orthonormal null-space basis; see the module documentation.
#[derive(Debug, Clone)]
pub struct NullSpace {
    n: usize,
    r: usize,
    has_prev: bool,
    prev: DMatrix<f64>,
    proj: DMatrix<f64>,
    a: DMatrix<f64>,
    lu: DMatrix<f64>,
    jdn: DMatrix<f64>,
    // r × r scratch of the Newton–Schulz iteration.
    ns: [DMatrix<f64>; 5],
    rebuilds: u64,
}

impl NullSpace {
    /// A tracker for `model` (no basis yet).
    pub fn new(model: &RobotModel) -> Self {
        let (n, m, r) = (model.dof(), model.task_dim(), model.redundancy());
        Self {
            n,
            r,
            has_prev: false,
            prev: DMatrix::zeros(n, r),
            proj: DMatrix::zeros(n, n),
            a: DMatrix::zeros(n, r),
            lu: DMatrix::zeros(n, n),
            jdn: DMatrix::zeros(m, r),
            ns: std::array::from_fn(|_| DMatrix::zeros(r, r)),
            rebuilds: 0,
        }
    }

    /// Forgets the previous basis: the next [`NullSpace::update`] starts afresh.
    pub fn reset(&mut self) {
        self.has_prev = false;
        self.rebuilds = 0;
    }

    /// How many times the basis was rebuilt after a jump since the last reset.
    pub fn rebuilds(&self) -> u64 {
        self.rebuilds
    }

    /// N and Ṅ at the state in `data`, stored in `data.null` and `data.null_dot`. Needs
    /// [`crate::physics::dynamics::task_kinematics`] and [`crate::physics::dynamics::task_pinv`] (or
    /// [`crate::physics::dynamics::manipulability`]) at the same state first. Allocates nothing.
    pub fn update(
        &mut self,
        model: &RobotModel,
        data: &mut RobotData,
    ) -> Result<(), DynamicsError> {
        debug_assert_eq!(model.dof(), self.n);
        let (n, r) = (self.n, self.r);
        if r == 0 {
            return Ok(());
        }
        // P = I − J⁺ J.
        self.proj.gemm(-1.0, &data.jac_pinv, &data.jac, 0.0);
        for i in 0..n {
            self.proj[(i, i)] += 1.0;
        }
        let mut ok = false;
        if self.has_prev {
            self.a.gemm(1.0, &self.proj, &self.prev, 0.0);
            ok = if r == 1 {
                // The closest unit vector: A/|A| (the same as the symmetric factor for r = 1).
                orthonormalise(&mut self.a)
            } else {
                self.symmetric_orthonormalise()
            };
            if !ok {
                self.rebuilds += 1;
            }
        }
        if !ok {
            self.initial_basis()?;
            if self.det_sign(data) < 0.0 {
                let mut last = self.a.column_mut(r - 1);
                last.neg_mut();
            }
        }
        data.null.copy_from(&self.a);
        // Ṅ = −J⁺ J̇ N.
        self.jdn.gemm(1.0, &data.jac_dot, &self.a, 0.0);
        data.null_dot.gemm(-1.0, &data.jac_pinv, &self.jdn, 0.0);
        self.prev.copy_from(&self.a);
        self.has_prev = true;
        Ok(())
    }

    /// `a ← a (aᵀa)^(−1/2)` by the coupled Newton–Schulz iteration Y₀ = aᵀa, Z₀ = I,
    /// T = (3I − Z Y)/2, Y ← Y T, Z ← T Z (Z → (aᵀa)^(−1/2)), for aᵀa within 0.25 of I; false
    /// otherwise or when it does not converge (the caller rebuilds the basis).
    fn symmetric_orthonormalise(&mut self) -> bool {
        let r = self.r;
        let [y, z, t, y2, z2] = &mut self.ns;
        y.gemm_tr(1.0, &self.a, &self.a, 0.0);
        let mut dev = 0.0f64;
        for i in 0..r {
            for j in 0..r {
                let id = if i == j { 1.0 } else { 0.0 };
                dev = dev.max((y[(i, j)] - id).abs());
            }
        }
        if dev.is_nan() || dev > 0.25 {
            return false;
        }
        z.fill_with_identity();
        for _ in 0..20 {
            // T = (3I − Z Y) / 2
            t.gemm(-0.5, z, y, 0.0);
            let mut off = 0.0f64;
            for i in 0..r {
                t[(i, i)] += 1.5;
                for j in 0..r {
                    let id = if i == j { 1.0 } else { 0.0 };
                    off = off.max((t[(i, j)] - id).abs());
                }
            }
            y2.gemm(1.0, y, t, 0.0);
            z2.gemm(1.0, t, z, 0.0);
            std::mem::swap(y, y2);
            std::mem::swap(z, z2);
            // Quadratic convergence: after a correction of size `off` the error left is
            // O(off²), below rounding once off < 1e-8.
            if off < 1e-8 {
                break;
            }
            if !off.is_finite() {
                return false;
            }
        }
        // a ← a Z, through the projector buffer's first r columns as scratch.
        let n = self.n;
        for i in 0..n {
            for j in 0..r {
                let mut x = 0.0;
                for k in 0..r {
                    x += self.a[(i, k)] * z[(k, j)];
                }
                self.lu[(i, j)] = x;
            }
        }
        for i in 0..n {
            for j in 0..r {
                self.a[(i, j)] = self.lu[(i, j)];
            }
        }
        true
    }

    /// Gram–Schmidt on the columns of P, largest remaining column first, into `a`.
    fn initial_basis(&mut self) -> Result<(), DynamicsError> {
        let (n, r) = (self.n, self.r);
        // Work on a copy of P in `lu`: subtract chosen directions from every column.
        self.lu.copy_from(&self.proj);
        for c in 0..r {
            let mut best = (0, -1.0);
            for k in 0..n {
                let norm2 = self.lu.column(k).norm_squared();
                if norm2 > best.1 {
                    best = (k, norm2);
                }
            }
            let norm = best.1.sqrt();
            if !(norm > LOST_COLUMN && norm.is_finite()) {
                return Err(DynamicsError::Singular {
                    manipulability: 0.0,
                });
            }
            for i in 0..n {
                self.a[(i, c)] = self.lu[(i, best.0)] / norm;
            }
            for k in 0..n {
                let mut dot = 0.0;
                for i in 0..n {
                    dot += self.a[(i, c)] * self.lu[(i, k)];
                }
                for i in 0..n {
                    self.lu[(i, k)] -= dot * self.a[(i, c)];
                }
            }
        }
        // Re-orthonormalise once more against rounding.
        if !orthonormalise(&mut self.a) {
            return Err(DynamicsError::Singular {
                manipulability: 0.0,
            });
        }
        Ok(())
    }

    /// Sign of det[J; Nᵀ] with N = `a`, by Gaussian elimination with partial pivoting.
    fn det_sign(&mut self, data: &RobotData) -> f64 {
        let n = self.n;
        let m = n - self.r;
        for j in 0..n {
            for i in 0..m {
                self.lu[(i, j)] = data.jac[(i, j)];
            }
            for k in 0..self.r {
                self.lu[(m + k, j)] = self.a[(j, k)];
            }
        }
        let mut sign = 1.0;
        for c in 0..n {
            let mut piv = c;
            for i in c + 1..n {
                if self.lu[(i, c)].abs() > self.lu[(piv, c)].abs() {
                    piv = i;
                }
            }
            if self.lu[(piv, c)] == 0.0 {
                return 0.0;
            }
            if piv != c {
                self.lu.swap_rows(piv, c);
                sign = -sign;
            }
            let d = self.lu[(c, c)];
            if d < 0.0 {
                sign = -sign;
            }
            for i in c + 1..n {
                let f = self.lu[(i, c)] / d;
                for j in c..n {
                    let x = self.lu[(c, j)];
                    self.lu[(i, j)] -= f * x;
                }
            }
        }
        sign
    }
}

/// Modified Gram–Schmidt on the columns of `a`, in place; false when a column (nearly)
/// vanishes.
fn orthonormalise(a: &mut DMatrix<f64>) -> bool {
    let (n, r) = a.shape();
    for c in 0..r {
        for d in 0..c {
            let mut dot = 0.0;
            for i in 0..n {
                dot += a[(i, d)] * a[(i, c)];
            }
            for i in 0..n {
                let x = a[(i, d)];
                a[(i, c)] -= dot * x;
            }
        }
        let norm = a.column(c).norm();
        if !(norm > LOST_COLUMN && norm.is_finite()) {
            return false;
        }
        for i in 0..n {
            a[(i, c)] /= norm;
        }
    }
    true
}
