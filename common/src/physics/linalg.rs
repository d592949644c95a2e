//! Small dense linear algebra on preallocated buffers: Cholesky, a rank-revealing SVD with an
//! absolute rank tolerance, pseudo-inverses and the equality-constrained least-squares solver of
//! the paper's appendix (eqs. 27–28).
//!
//! nalgebra's decompositions allocate for dynamic sizes; these routines work in place on
//! matrices of at most [`crate::msg::MAX_DOF`] rows/columns, allocating nothing after their
//! workspace is built, so that controller steps stay allocation-free.

use nalgebra::{DMatrix, DVector};

/// In-place Cholesky factorisation A = L Lᵀ of a symmetric positive definite matrix: on
/// success the lower triangle holds L and the strict upper triangle is zeroed. Returns `false`
/// (leaving garbage) when A is not positive definite or not finite. Allocates nothing.
///
/// Left-looking by columns on the column-major storage: column j of L is A's column j less
/// Σ_{k<j} L_jk · (column k of L), subtracted in increasing k, then scaled by 1/L_jj. Every
/// entry sees the same operations in the same order as the textbook
/// L_ij = (A_ij − Σ_{k<j} L_ik L_jk) / L_jj, so the result is bit-identical to it. Sizes up to
/// [`FIXED_MAX`] run a copy of the loops compiled for that size (unrolled, no bounds checks).
pub fn cholesky_mut(a: &mut DMatrix<f64>) -> bool {
    let n = a.nrows();
    debug_assert_eq!(n, a.ncols());
    let s = a.as_mut_slice();
    match n {
        2 => cholesky_cols::<2>(s.as_chunks_mut().0),
        3 => cholesky_cols::<3>(s.as_chunks_mut().0),
        4 => cholesky_cols::<4>(s.as_chunks_mut().0),
        5 => cholesky_cols::<5>(s.as_chunks_mut().0),
        6 => cholesky_cols::<6>(s.as_chunks_mut().0),
        7 => cholesky_cols::<7>(s.as_chunks_mut().0),
        _ => cholesky_dyn(s, n),
    }
}

/// Largest n for which [`cholesky_mut`] and [`cholesky_solve_mut`] use size-specialised loops.
pub const FIXED_MAX: usize = 7;

/// [`cholesky_mut`] for n = N, on the N columns of the storage.
#[inline(always)]
fn cholesky_cols<const N: usize>(cols: &mut [[f64; N]]) -> bool {
    for j in 0..N {
        let (done, rest) = cols.split_at_mut(j);
        let col = &mut rest[0];
        for ck in done.iter() {
            let ljk = ck[j];
            for i in j..N {
                col[i] -= ck[i] * ljk;
            }
        }
        let d = col[j];
        if !(d > 0.0 && d.is_finite()) {
            return false;
        }
        let d = d.sqrt();
        col[j] = d;
        for x in &mut col[j + 1..] {
            *x /= d;
        }
        col[..j].fill(0.0);
    }
    true
}

/// [`cholesky_mut`] for any n, on the column-major storage `s`.
fn cholesky_dyn(s: &mut [f64], n: usize) -> bool {
    for j in 0..n {
        let (done, rest) = s.split_at_mut(j * n);
        let col = &mut rest[..n];
        for k in 0..j {
            let ck = &done[k * n..(k + 1) * n];
            let ljk = ck[j];
            for (x, l) in col[j..].iter_mut().zip(&ck[j..]) {
                *x -= *l * ljk;
            }
        }
        let d = col[j];
        if !(d > 0.0 && d.is_finite()) {
            return false;
        }
        let d = d.sqrt();
        col[j] = d;
        for x in &mut col[j + 1..] {
            *x /= d;
        }
        col[..j].fill(0.0);
    }
    true
}

/// Solves L Lᵀ x = b in place (`b` becomes x) with L from [`cholesky_mut`]. Allocates nothing.
///
/// Both substitutions walk columns of L (contiguous); each x_i sees the same operations in the
/// same order as the row-wise textbook form, so the result is bit-identical to it. Sizes up to
/// [`FIXED_MAX`] use size-specialised loops.
pub fn cholesky_solve_mut(l: &DMatrix<f64>, b: &mut DVector<f64>) {
    let n = l.nrows();
    let ls = l.as_slice();
    let x = b.as_mut_slice();
    match n {
        2 => solve_cols::<2>(ls.as_chunks().0, x.as_chunks_mut().0),
        3 => solve_cols::<3>(ls.as_chunks().0, x.as_chunks_mut().0),
        4 => solve_cols::<4>(ls.as_chunks().0, x.as_chunks_mut().0),
        5 => solve_cols::<5>(ls.as_chunks().0, x.as_chunks_mut().0),
        6 => solve_cols::<6>(ls.as_chunks().0, x.as_chunks_mut().0),
        7 => solve_cols::<7>(ls.as_chunks().0, x.as_chunks_mut().0),
        _ => solve_dyn(ls, x, n),
    }
}

/// [`cholesky_solve_mut`] for n = N.
#[inline(always)]
fn solve_cols<const N: usize>(cols: &[[f64; N]], x: &mut [[f64; N]]) {
    let x = &mut x[0];
    for k in 0..N {
        let col = &cols[k];
        let yk = x[k] / col[k];
        x[k] = yk;
        for i in k + 1..N {
            x[i] -= col[i] * yk;
        }
    }
    for i in (0..N).rev() {
        let col = &cols[i];
        let mut s = x[i];
        for k in i + 1..N {
            s -= col[k] * x[k];
        }
        x[i] = s / col[i];
    }
}

/// [`cholesky_solve_mut`] for any n.
fn solve_dyn(ls: &[f64], x: &mut [f64], n: usize) {
    // L y = b: y_k is final once every earlier column has been subtracted; then it is removed
    // from the entries below.
    for k in 0..n {
        let col = &ls[k * n..(k + 1) * n];
        let yk = x[k] / col[k];
        x[k] = yk;
        for (xi, l) in x[k + 1..].iter_mut().zip(&col[k + 1..]) {
            *xi -= *l * yk;
        }
    }
    // Lᵀ x = y: row i of Lᵀ is column i of L.
    for i in (0..n).rev() {
        let col = &ls[i * n..(i + 1) * n];
        let mut s = x[i];
        for (l, xk) in col[i + 1..].iter().zip(&x[i + 1..]) {
            s -= *l * *xk;
        }
        x[i] = s / col[i];
    }
}

/// A dense row-major matrix with fixed capacity and variable logical shape, so that problems
/// whose size changes from step to step (the number of saturated joints) reuse one buffer.
#[derive(Debug, Clone, PartialEq)]
pub struct Mat {
    data: Vec<f64>,
    cap_rows: usize,
    cap_cols: usize,
    rows: usize,
    cols: usize,
}

impl Mat {
    /// A zero matrix with room for `cap_rows × cap_cols` entries and that logical shape.
    pub fn with_capacity(cap_rows: usize, cap_cols: usize) -> Self {
        Self {
            data: vec![0.0; cap_rows * cap_cols],
            cap_rows,
            cap_cols,
            rows: cap_rows,
            cols: cap_cols,
        }
    }

    /// Sets the logical shape and zeroes the entries. Panics when it exceeds the capacity
    /// (a programming error: capacities are fixed at construction from the model).
    pub fn reshape_zeroed(&mut self, rows: usize, cols: usize) {
        assert!(
            rows <= self.cap_rows && cols <= self.cap_cols,
            "Mat capacity {}x{} exceeded by {rows}x{cols}",
            self.cap_rows,
            self.cap_cols
        );
        self.rows = rows;
        self.cols = cols;
        self.data[..rows * self.cap_cols].fill(0.0);
    }

    /// Number of rows.
    #[inline]
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Number of columns.
    #[inline]
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Copies a nalgebra matrix in (capacity permitting).
    pub fn copy_from_dmatrix(&mut self, m: &DMatrix<f64>) {
        self.reshape_zeroed(m.nrows(), m.ncols());
        for i in 0..m.nrows() {
            for j in 0..m.ncols() {
                self[(i, j)] = m[(i, j)];
            }
        }
    }

    /// A nalgebra copy (allocates; for tests and diagnostics).
    pub fn to_dmatrix(&self) -> DMatrix<f64> {
        DMatrix::from_fn(self.rows, self.cols, |i, j| self[(i, j)])
    }

    /// self ← a · b (shapes must agree; `self` is reshaped).
    pub fn set_product(&mut self, a: &Mat, b: &Mat) {
        debug_assert_eq!(a.cols, b.rows);
        self.reshape_zeroed(a.rows, b.cols);
        let cols = b.cols;
        for i in 0..a.rows {
            let row = &mut self.data[i * self.cap_cols..i * self.cap_cols + cols];
            for (k, &aik) in a.row(i).iter().enumerate() {
                if aik != 0.0 {
                    for (x, bkj) in row.iter_mut().zip(b.row(k)) {
                        *x += aik * bkj;
                    }
                }
            }
        }
    }

    /// Row `i` of the logical matrix (`cols` entries, contiguous).
    #[inline]
    fn row(&self, i: usize) -> &[f64] {
        &self.data[i * self.cap_cols..i * self.cap_cols + self.cols]
    }

    /// y ← self · x for the first `cols` entries of `x` (y gets `rows` entries).
    pub fn mul_vec(&self, x: &[f64], y: &mut [f64]) {
        let x = &x[..self.cols];
        for (i, yi) in y[..self.rows].iter_mut().enumerate() {
            let mut s = 0.0;
            for (a, xj) in self.row(i).iter().zip(x) {
                s += a * xj;
            }
            *yi = s;
        }
    }
}

impl std::ops::Index<(usize, usize)> for Mat {
    type Output = f64;
    #[inline]
    fn index(&self, (i, j): (usize, usize)) -> &f64 {
        debug_assert!(i < self.rows && j < self.cols);
        &self.data[i * self.cap_cols + j]
    }
}

impl std::ops::IndexMut<(usize, usize)> for Mat {
    #[inline]
    fn index_mut(&mut self, (i, j): (usize, usize)) -> &mut f64 {
        debug_assert!(i < self.rows && j < self.cols);
        &mut self.data[i * self.cap_cols + j]
    }
}

/// Absolute singular-value threshold below which a direction counts as rank-deficient.
///
/// The quantities passed through pseudo-inverses here (J M̂⁻¹ and Nᵀ M̂⁻¹ Z) have entries of order
/// 1e-3…1e2 in SI units for arms of laboratory size, and exact rank deficiencies show up as
/// rounding noise of order 1e-16 times those. A *relative* cutoff would keep such noise when
/// every true singular value is zero (Z = I − C⁺C vanishes in theory when C has full column rank)
/// and turn it into torques of 1e14 N·m; an absolute cutoff of 1e-9 removes it.
pub const RANK_TOL: f64 = 1e-9;

/// Workspace of [`pinv_mut`]: one-sided Jacobi SVD buffers for matrices up to `cap × cap`.
#[derive(Debug, Clone)]
pub struct SvdWorkspace {
    cap: usize,
    /// W, column-major (column j at `j * rows`).
    work: Vec<f64>,
    /// V, column-major (column j at `j * cols`).
    v: Vec<f64>,
}

impl SvdWorkspace {
    /// Buffers for matrices with at most `cap` rows and `cap` columns.
    pub fn new(cap: usize) -> Self {
        Self {
            cap,
            work: vec![0.0; cap * cap],
            v: vec![0.0; cap * cap],
        }
    }
}

/// Two distinct columns `p < q` of the column-major `data` (columns of `len` entries).
#[inline(always)]
fn column_pair(data: &mut [f64], len: usize, p: usize, q: usize) -> (&mut [f64], &mut [f64]) {
    let (left, right) = data.split_at_mut(q * len);
    (&mut left[p * len..p * len + len], &mut right[..len])
}

/// Moore–Penrose pseudo-inverse `out ← a⁺` by a one-sided (Hestenes) Jacobi SVD, keeping the
/// singular values above `tol` (absolute, see [`RANK_TOL`]). Returns the numerical rank.
/// Allocates nothing.
///
/// W and V are kept by columns (contiguous), so the rotations run over contiguous memory; every
/// entry sees the same operations in the same order as on the row-major [`Mat`].
pub fn pinv_mut(a: &Mat, tol: f64, ws: &mut SvdWorkspace, out: &mut Mat) -> usize {
    let (m, n) = (a.rows(), a.cols());
    assert!(
        m <= ws.cap && n <= ws.cap,
        "SvdWorkspace capacity {0}x{0} exceeded by {m}x{n}",
        ws.cap
    );
    // Columns of `w` are orthogonalised by plane rotations accumulated in `v`: A V = W, with
    // W's columns mutually orthogonal, so A = Σ_j w_j v_jᵀ and A⁺ = Σ_j v_j w_jᵀ / |w_j|².
    let w = &mut ws.work[..m * n];
    let v = &mut ws.v[..n * n];
    let mut frob2 = 0.0;
    for i in 0..m {
        for j in 0..n {
            let x = a[(i, j)];
            w[j * m + i] = x;
            frob2 += x * x;
        }
    }
    // A column whose squared norm is at most this is zero to rounding (|w_j| ≤ 16 ε |A|_F): it
    // takes part in no rotation. Rotating such columns against each other (or against the
    // others) only shuffles rounding noise and never meets the relative test below, so without
    // this a rank-deficient A ran all 60 sweeps.
    let negligible = frob2 * (16.0 * f64::EPSILON) * (16.0 * f64::EPSILON);
    v.fill(0.0);
    for j in 0..n {
        v[j * n + j] = 1.0;
    }
    for _sweep in 0..60 {
        let mut rotated = false;
        for p in 0..n {
            for q in (p + 1)..n {
                let (wp, wq) = column_pair(w, m, p, q);
                let (mut alpha, mut beta, mut gamma) = (0.0, 0.0, 0.0);
                for (x, y) in wp.iter().zip(wq.iter()) {
                    alpha += x * x;
                    beta += y * y;
                    gamma += x * y;
                }
                if gamma == 0.0
                    || alpha <= negligible
                    || beta <= negligible
                    || gamma.abs() <= 1e-15 * (alpha * beta).sqrt()
                {
                    continue;
                }
                rotated = true;
                let zeta = (beta - alpha) / (2.0 * gamma);
                let t = zeta.signum() / (zeta.abs() + (1.0 + zeta * zeta).sqrt());
                let c = 1.0 / (1.0 + t * t).sqrt();
                let s = c * t;
                for (xp, yq) in wp.iter_mut().zip(wq.iter_mut()) {
                    let (x, y) = (*xp, *yq);
                    *xp = c * x - s * y;
                    *yq = s * x + c * y;
                }
                let (vp, vq) = column_pair(v, n, p, q);
                for (xp, yq) in vp.iter_mut().zip(vq.iter_mut()) {
                    let (x, y) = (*xp, *yq);
                    *xp = c * x - s * y;
                    *yq = s * x + c * y;
                }
            }
        }
        if !rotated {
            break;
        }
    }
    out.reshape_zeroed(n, m);
    let stride = out.cap_cols;
    let mut rank = 0;
    for j in 0..n {
        let wj = &w[j * m..j * m + m];
        let mut s2 = 0.0;
        for x in wj {
            s2 += x * x;
        }
        if s2.sqrt() <= tol {
            continue;
        }
        rank += 1;
        for r in 0..n {
            let vr = v[j * n + r] / s2;
            if vr != 0.0 {
                let row = &mut out.data[r * stride..r * stride + m];
                for (o, x) in row.iter_mut().zip(wj) {
                    *o += vr * x;
                }
            }
        }
    }
    rank
}

/// What [`solve_lse`] found out about its problem.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LseReport {
    /// Numerical rank of C.
    pub rank_c: usize,
    /// Numerical rank of E Z.
    pub rank_ez: usize,
    /// |C x − d|: zero (to rounding) when the constraint is consistent.
    pub constraint_residual: f64,
    /// True when rank [C; E] = number of unknowns, i.e. x is the unique LSE solution
    /// (Theorem A.1); otherwise it is the minimal-length one.
    pub unique: bool,
}

/// Workspace of [`solve_lse`] for problems with at most `cap` rows in C and E and `cap` unknowns.
#[derive(Debug, Clone)]
pub struct LseWorkspace {
    svd: SvdWorkspace,
    c_pinv: Mat,
    z: Mat,
    ez: Mat,
    ez_pinv: Mat,
    x0: Vec<f64>,
    rhs: Vec<f64>,
    tmp: Vec<f64>,
}

impl LseWorkspace {
    /// Buffers for problems up to `cap` rows/unknowns.
    pub fn new(cap: usize) -> Self {
        Self {
            svd: SvdWorkspace::new(cap),
            c_pinv: Mat::with_capacity(cap, cap),
            z: Mat::with_capacity(cap, cap),
            ez: Mat::with_capacity(cap, cap),
            ez_pinv: Mat::with_capacity(cap, cap),
            x0: vec![0.0; cap],
            rhs: vec![0.0; cap],
            tmp: vec![0.0; cap],
        }
    }
}

/// Linear equality-constrained least squares (appendix, Theorem A.1): among the x with C x = d,
/// the one minimising |E x − f|, as x* = C⁺d + (EZ)⁺(f − E C⁺d), Z = I − C⁺C (eqs. 27–28).
///
/// Ranks are decided with the absolute tolerance `tol` ([`RANK_TOL`]); when C has full column
/// rank Z is set to exactly zero. If the constraint is inconsistent x minimises |C x − d| first
/// (the report's residual says by how much it misses). Writes `x[..C.cols()]`; allocates nothing.
pub fn solve_lse(
    c: &Mat,
    d: &[f64],
    e: &Mat,
    f: &[f64],
    tol: f64,
    ws: &mut LseWorkspace,
    x: &mut [f64],
) -> LseReport {
    let nx = c.cols();
    debug_assert_eq!(e.cols(), nx);
    let rank_c = pinv_mut(c, tol, &mut ws.svd, &mut ws.c_pinv);
    ws.c_pinv.mul_vec(d, &mut ws.x0);
    // Z = I − C⁺C, exactly zero when C has full column rank (then C⁺C is not formed).
    if rank_c == nx {
        ws.z.reshape_zeroed(nx, nx);
    } else {
        ws.z.set_product(&ws.c_pinv, c);
        for i in 0..nx {
            for j in 0..nx {
                let id = if i == j { 1.0 } else { 0.0 };
                ws.z[(i, j)] = id - ws.z[(i, j)];
            }
        }
    }
    let rank_ez = if rank_c == nx {
        // Z = 0, so E Z = 0 and (E Z)⁺ = 0 exactly: no second SVD is needed.
        ws.ez_pinv.reshape_zeroed(nx, e.rows());
        0
    } else {
        ws.ez.set_product(e, &ws.z);
        pinv_mut(&ws.ez, tol, &mut ws.svd, &mut ws.ez_pinv)
    };
    let constraint_residual = apply_lse(c, d, e, f, ws, x);
    LseReport {
        rank_c,
        rank_ez,
        constraint_residual,
        // rank [C; E] = rank C + rank(E Z).
        unique: rank_c + rank_ez == nx,
    }
}

/// [`solve_lse`] for another right-hand side `d`, `f` of the C and E the last `solve_lse` on
/// `ws` factorised: the same C⁺, Z and (EZ)⁺, so only products (no SVD). The solution is
/// linear in (d, f), and this gives what `solve_lse` would give, bit for bit. Returns
/// |C x − d|.
pub fn resolve_lse(
    c: &Mat,
    d: &[f64],
    e: &Mat,
    f: &[f64],
    ws: &mut LseWorkspace,
    x: &mut [f64],
) -> f64 {
    ws.c_pinv.mul_vec(d, &mut ws.x0);
    apply_lse(c, d, e, f, ws, x)
}

/// x = x₀ + Z (EZ)⁺ (f − E x₀) with x₀ = C⁺d already in `ws.x0`; returns |C x − d|.
fn apply_lse(c: &Mat, d: &[f64], e: &Mat, f: &[f64], ws: &mut LseWorkspace, x: &mut [f64]) -> f64 {
    let nx = c.cols();
    e.mul_vec(&ws.x0, &mut ws.tmp);
    for i in 0..e.rows() {
        ws.rhs[i] = f[i] - ws.tmp[i];
    }
    ws.ez_pinv.mul_vec(&ws.rhs, &mut ws.tmp);
    // (EZ)⁺ = Z (EZ)⁺ in exact arithmetic; applying Z again keeps the correction inside null(C)
    // to rounding even when E Z is ill-conditioned, so C x = d holds to machine precision.
    ws.z.mul_vec(&ws.tmp, x);
    for i in 0..nx {
        x[i] += ws.x0[i];
    }
    c.mul_vec(x, &mut ws.tmp);
    let mut res2 = 0.0;
    for i in 0..c.rows() {
        res2 += (ws.tmp[i] - d[i]).powi(2);
    }
    res2.sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A second right-hand side through the factorisations of the first gives what a solve
    /// from scratch gives, bit for bit, for full and deficient ranks.
    #[test]
    fn resolving_with_the_last_factorisations_equals_solving_again() {
        let mut rng = 7u64;
        let mut next = || {
            rng = rng
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((rng >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        };
        for (m, r, nx) in [(2, 1, 3), (3, 4, 5), (3, 2, 3), (2, 3, 7)] {
            let (mut c, mut e) = (Mat::with_capacity(m, nx), Mat::with_capacity(r, nx));
            c.reshape_zeroed(m, nx);
            e.reshape_zeroed(r, nx);
            for i in 0..m {
                for j in 0..nx {
                    c[(i, j)] = next();
                }
            }
            for i in 0..r {
                for j in 0..nx {
                    e[(i, j)] = next();
                }
            }
            let d1: Vec<f64> = (0..m).map(|_| next()).collect();
            let d2: Vec<f64> = (0..m).map(|_| next()).collect();
            let f: Vec<f64> = (0..r).map(|_| next()).collect();
            let mut ws = LseWorkspace::new(nx.max(m).max(r));
            let (mut x1, mut x2, mut x3) = (vec![0.0; nx], vec![0.0; nx], vec![0.0; nx]);
            solve_lse(&c, &d1, &e, &f, RANK_TOL, &mut ws, &mut x1);
            let res = resolve_lse(&c, &d2, &e, &f, &mut ws, &mut x2);
            let report = solve_lse(&c, &d2, &e, &f, RANK_TOL, &mut ws, &mut x3);
            assert_eq!(x2, x3, "m {m} r {r} n {nx}");
            assert_eq!(res, report.constraint_residual);
        }
    }

    /// The row-wise textbook Cholesky and substitutions the column-oriented code replaced.
    fn cholesky_textbook(a: &mut DMatrix<f64>) -> bool {
        let n = a.nrows();
        for j in 0..n {
            let mut d = a[(j, j)];
            for k in 0..j {
                d -= a[(j, k)] * a[(j, k)];
            }
            if !(d > 0.0 && d.is_finite()) {
                return false;
            }
            let d = d.sqrt();
            a[(j, j)] = d;
            for i in (j + 1)..n {
                let mut s = a[(i, j)];
                for k in 0..j {
                    s -= a[(i, k)] * a[(j, k)];
                }
                a[(i, j)] = s / d;
            }
            for i in 0..j {
                a[(i, j)] = 0.0;
            }
        }
        true
    }

    fn solve_textbook(l: &DMatrix<f64>, b: &mut DVector<f64>) {
        let n = l.nrows();
        for i in 0..n {
            let mut s = b[i];
            for k in 0..i {
                s -= l[(i, k)] * b[k];
            }
            b[i] = s / l[(i, i)];
        }
        for i in (0..n).rev() {
            let mut s = b[i];
            for k in (i + 1)..n {
                s -= l[(k, i)] * b[k];
            }
            b[i] = s / l[(i, i)];
        }
    }

    /// A deterministic symmetric positive definite matrix and right-hand side.
    fn spd(n: usize, seed: u64) -> (DMatrix<f64>, DVector<f64>) {
        let mut state = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let g = DMatrix::from_fn(n, n, |_, _| next());
        let a = &g * g.transpose() + DMatrix::identity(n, n) * 0.1;
        let b = DVector::from_fn(n, |_, _| next());
        (a, b)
    }

    /// The specialised (n ≤ FIXED_MAX) and general paths give bit for bit what the textbook
    /// form gives, and refuse the same matrices.
    #[test]
    fn cholesky_is_bit_identical_to_the_textbook_form() {
        for n in 1..=20 {
            for seed in 0..5 {
                let (a, b) = spd(n, seed + 100 * n as u64);
                let (mut l1, mut l2) = (a.clone(), a.clone());
                assert!(
                    cholesky_mut(&mut l1) && cholesky_textbook(&mut l2),
                    "n = {n}"
                );
                assert_eq!(l1, l2, "factor, n = {n}");
                let (mut x1, mut x2) = (b.clone(), b.clone());
                cholesky_solve_mut(&l1, &mut x1);
                solve_textbook(&l2, &mut x2);
                assert_eq!(x1, x2, "solution, n = {n}");
                assert!((&a * &x1 - &b).amax() < 1e-9, "residual, n = {n}");
            }
            let mut bad = -DMatrix::<f64>::identity(n, n);
            assert!(!cholesky_mut(&mut bad), "n = {n}");
        }
    }

    /// The SVD before columns of rounding size were left out of the rotations: every pair is
    /// rotated until the relative test holds, or for 60 sweeps.
    fn pinv_reference(a: &DMatrix<f64>, tol: f64) -> (DMatrix<f64>, usize) {
        let (m, n) = a.shape();
        let mut w = a.clone();
        let mut v = DMatrix::<f64>::identity(n, n);
        for _sweep in 0..60 {
            let mut rotated = false;
            for p in 0..n {
                for q in (p + 1)..n {
                    let (mut alpha, mut beta, mut gamma) = (0.0, 0.0, 0.0);
                    for i in 0..m {
                        let (x, y) = (w[(i, p)], w[(i, q)]);
                        alpha += x * x;
                        beta += y * y;
                        gamma += x * y;
                    }
                    if gamma == 0.0 || gamma.abs() <= 1e-15 * (alpha * beta).sqrt() {
                        continue;
                    }
                    rotated = true;
                    let zeta = (beta - alpha) / (2.0 * gamma);
                    let t = zeta.signum() / (zeta.abs() + (1.0 + zeta * zeta).sqrt());
                    let c = 1.0 / (1.0 + t * t).sqrt();
                    let s = c * t;
                    for i in 0..m {
                        let (x, y) = (w[(i, p)], w[(i, q)]);
                        w[(i, p)] = c * x - s * y;
                        w[(i, q)] = s * x + c * y;
                    }
                    for i in 0..n {
                        let (x, y) = (v[(i, p)], v[(i, q)]);
                        v[(i, p)] = c * x - s * y;
                        v[(i, q)] = s * x + c * y;
                    }
                }
            }
            if !rotated {
                break;
            }
        }
        let mut out = DMatrix::zeros(n, m);
        let mut rank = 0;
        for j in 0..n {
            let mut s2 = 0.0;
            for i in 0..m {
                s2 += w[(i, j)] * w[(i, j)];
            }
            if s2.sqrt() <= tol {
                continue;
            }
            rank += 1;
            for r in 0..n {
                let vr = v[(r, j)] / s2;
                if vr != 0.0 {
                    for c in 0..m {
                        out[(r, c)] += vr * w[(c, j)];
                    }
                }
            }
        }
        (out, rank)
    }

    /// Rank-deficient wide and tall matrices (the reconstruction's J M̂⁻¹ and Nᵀ M̂⁻¹ Z when
    /// the task leaves spare redundancy): the pseudo-inverse agrees with the exhaustive SVD to
    /// rounding, has the same rank and meets the Moore–Penrose conditions; full-rank matrices
    /// give the same bits.
    #[test]
    fn pinv_leaves_rounding_columns_out_without_changing_the_result() {
        let mut ws = SvdWorkspace::new(8);
        let mut out = Mat::with_capacity(8, 8);
        let mut a_mat = Mat::with_capacity(8, 8);
        for (rows, cols, rank) in [
            (3, 6, 3),
            (4, 6, 3),
            (6, 6, 4),
            (7, 6, 5),
            (3, 3, 1),
            (6, 6, 6),
            (2, 2, 2),
        ] {
            for seed in 0..5 {
                let (g, _) = spd(rows.max(cols), seed + 7 * rows as u64 + 31 * rank as u64);
                let a = g.view((0, 0), (rows, rank)) * g.view((0, 0), (rank, cols));
                a_mat.copy_from_dmatrix(&a);
                let got_rank = pinv_mut(&a_mat, RANK_TOL, &mut ws, &mut out);
                let p = out.to_dmatrix();
                let (p_ref, rank_ref) = pinv_reference(&a, RANK_TOL);
                assert_eq!((got_rank, rank_ref), (rank, rank), "{rows}x{cols}");
                let scale = p_ref.amax();
                assert!(
                    (&p - &p_ref).amax() <= 1e-12 * scale,
                    "{rows}x{cols} rank {rank}"
                );
                assert!((&a * &p * &a - &a).amax() <= 1e-12 * a.amax(), "A A+ A = A");
                assert!((&p * &a * &p - &p).amax() <= 1e-12 * scale, "A+ A A+ = A+");
                if rank == rows.min(cols) && rows == cols {
                    assert_eq!(p, p_ref, "full rank: bit-identical");
                }
            }
        }
    }
}
