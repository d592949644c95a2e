//! The rank-aware pseudo-inverse and the LSE solver of the appendix (eqs. 27–28), against
//! nalgebra's SVD and against the optimality conditions of the problem.

use cosim_common::physics::linalg::{
    pinv_mut, solve_lse, LseWorkspace, Mat, SvdWorkspace, RANK_TOL,
};
use cosim_tests::rng;
use nalgebra::{DMatrix, DVector};
use rand::Rng;

fn random_matrix(r: &mut impl Rng, rows: usize, cols: usize, rank: usize) -> DMatrix<f64> {
    let a = DMatrix::from_fn(rows, rank, |_, _| r.random_range(-1.0..1.0));
    let b = DMatrix::from_fn(rank, cols, |_, _| r.random_range(-1.0..1.0));
    a * b
}

fn mat(m: &DMatrix<f64>) -> Mat {
    let mut out = Mat::with_capacity(8, 8);
    out.copy_from_dmatrix(m);
    out
}

#[test]
fn pinv_matches_nalgebra_and_the_penrose_conditions() {
    let mut r = rng(10);
    let mut ws = SvdWorkspace::new(8);
    let mut out = Mat::with_capacity(8, 8);
    for _ in 0..300 {
        let rows = r.random_range(1..=6);
        let cols = r.random_range(1..=6);
        let rank = r.random_range(0..=rows.min(cols));
        let a = random_matrix(&mut r, rows, cols, rank);
        let got_rank = pinv_mut(&mat(&a), RANK_TOL, &mut ws, &mut out);
        assert_eq!(got_rank, rank, "{a}");
        let p = out.to_dmatrix();
        let reference = a.clone().pseudo_inverse(1e-9).unwrap();
        assert!(
            (&p - &reference).amax() < 1e-9 * (1.0 + reference.amax()),
            "{p} vs {reference}"
        );
        // Penrose: A A⁺ A = A, A⁺ A A⁺ = A⁺, A A⁺ and A⁺ A symmetric.
        assert!((&a * &p * &a - &a).amax() < 1e-10);
        assert!((&p * &a * &p - &p).amax() < 1e-9 * (1.0 + p.amax()));
        let ap = &a * &p;
        let pa = &p * &a;
        assert!((&ap - ap.transpose()).amax() < 1e-10 && (&pa - pa.transpose()).amax() < 1e-10);
    }
}

/// Reference solution from the optimality (KKT) system [EᵀE Cᵀ; C 0] (x; λ) = (Eᵀf; d), solved
/// by nalgebra's SVD. Its x part is unique exactly when the LSE solution is.
fn kkt_solution(
    c: &DMatrix<f64>,
    d: &DVector<f64>,
    e: &DMatrix<f64>,
    f: &DVector<f64>,
) -> DVector<f64> {
    let (nx, mc) = (c.ncols(), c.nrows());
    let ete = e.transpose() * e;
    let k = DMatrix::from_fn(nx + mc, nx + mc, |i, j| match (i < nx, j < nx) {
        (true, true) => ete[(i, j)],
        (true, false) => c[(j - nx, i)],
        (false, true) => c[(i - nx, j)],
        (false, false) => 0.0,
    });
    let etf = e.transpose() * f;
    let rhs = DVector::from_fn(nx + mc, |i, _| if i < nx { etf[i] } else { d[i - nx] });
    let sol = k.pseudo_inverse(1e-10).unwrap() * rhs;
    sol.rows(0, nx).into_owned()
}

#[test]
fn lse_solution_is_feasible_optimal_minimal_and_matches_the_null_space_method() {
    let mut r = rng(11);
    let mut ws = LseWorkspace::new(8);
    let mut x = vec![0.0; 8];
    let mut unique_seen = [0, 0];
    for _ in 0..400 {
        let nx = r.random_range(2..=7);
        let mc = r.random_range(1..=nx.min(4));
        let me = r.random_range(1..=4);
        let rank_c = r.random_range(1..=mc);
        let c = random_matrix(&mut r, mc, nx, rank_c);
        let rank_e = r.random_range(1..=me.min(nx));
        let e = random_matrix(&mut r, me, nx, rank_e);
        // Consistent right-hand side.
        let d = &c * DVector::from_fn(nx, |_, _| r.random_range(-1.0..1.0));
        let f = DVector::from_fn(me, |_, _| r.random_range(-1.0..1.0));
        let rep = solve_lse(
            &mat(&c),
            d.as_slice(),
            &mat(&e),
            f.as_slice(),
            RANK_TOL,
            &mut ws,
            &mut x,
        );
        let xs = DVector::from_column_slice(&x[..nx]);
        // Feasible.
        assert!(
            (&c * &xs - &d).amax() < 1e-10,
            "constraint {} {c} {e}",
            (&c * &xs - &d).amax()
        );
        assert!(rep.constraint_residual < 1e-10);
        assert_eq!(rep.rank_c, rank_c);
        // KKT: the objective gradient Eᵀ(Ex − f) lies in range(Cᵀ), i.e. vanishes on null(C).
        let cp = c.clone().pseudo_inverse(1e-9).unwrap();
        let z = DMatrix::identity(nx, nx) - &cp * &c;
        let g = e.transpose() * (&e * &xs - &f);
        assert!((&z * &g).amax() < 1e-9, "KKT {}", (&z * &g).amax());
        // Minimal length: x lies in the row space of [C; E].
        let stacked =
            DMatrix::from_fn(
                mc + me,
                nx,
                |i, j| if i < mc { c[(i, j)] } else { e[(i - mc, j)] },
            );
        let proj = stacked.clone().pseudo_inverse(1e-9).unwrap() * &stacked;
        assert!((&proj * &xs - &xs).amax() < 1e-9, "not minimal length");
        // Uniqueness exactly when rank [C; E] = n (Theorem A.1).
        let rank_stacked = stacked
            .svd(false, false)
            .singular_values
            .iter()
            .filter(|s| **s > 1e-9)
            .count();
        assert_eq!(rep.unique, rank_stacked == nx);
        unique_seen[rep.unique as usize] += 1;
        // Where the solution is unique, a second algorithm gives the same x.
        if !rep.unique {
            continue;
        }
        let reference = kkt_solution(&c, &d, &e, &f);
        assert!(
            (&reference - &xs).amax() < 1e-6 * (1.0 + xs.amax()),
            "diff {} obj {} {} norm {} {} cons {} unique {} ranks {:?} {} {} {}",
            (&reference - &xs).amax(),
            (&e * &xs - &f).norm(),
            (&e * &reference - &f).norm(),
            xs.norm(),
            reference.norm(),
            (&c * &reference - &d).amax(),
            rep.unique,
            rep,
            nx,
            mc,
            me
        );
    }
    assert!(
        unique_seen[0] > 20 && unique_seen[1] > 20,
        "{unique_seen:?}"
    );
}

/// When C has full column rank, Z = I − C⁺C is zero in theory but rounding noise in practice; a
/// relative-cutoff pseudo-inverse of E Z would amplify that noise without bound. The solver must
/// return exactly C⁻¹d.
#[test]
fn full_column_rank_constraint_is_not_amplified_by_rounding_noise() {
    let mut r = rng(12);
    let mut ws = LseWorkspace::new(8);
    let mut x = vec![0.0; 8];
    for _ in 0..200 {
        let c = random_matrix(&mut r, 2, 2, 2) * 1e-2;
        let e = random_matrix(&mut r, 1, 2, 1) * 10.0;
        let d = DVector::from_fn(2, |_, _| r.random_range(-1.0..1.0));
        let f = DVector::from_element(1, 1e3);
        let rep = solve_lse(
            &mat(&c),
            d.as_slice(),
            &mat(&e),
            f.as_slice(),
            RANK_TOL,
            &mut ws,
            &mut x,
        );
        let exact = c.clone().try_inverse().unwrap() * &d;
        assert_eq!(rep.rank_ez, 0);
        assert!(rep.unique);
        assert!(
            (DVector::from_column_slice(&x[..2]) - &exact).amax() < 1e-9 * (1.0 + exact.amax())
        );
    }
}
