//! Dynamics and kinematics of the planar chain against independent derivations: the closed-form
//! Lagrangian of the 3R arm, finite differences of every derivative, and identities.

use cosim_common::physics::dynamics::{
    crba, energy, forward_dynamics, forward_kinematics, manipulability, rnea, task_kinematics,
    task_pinv, RobotData,
};
use cosim_common::physics::model::{Link, RobotModel};
use cosim_common::physics::null_space::NullSpace;
use cosim_tests::{random_vec, rng};
use nalgebra::{DMatrix, DVector, Vector2};

/// The paper arm with gravity, so the gravity terms are exercised too.
fn arm_with_gravity() -> RobotModel {
    let a = RobotModel::paper_3r();
    RobotModel::planar(
        "g",
        a.planar_links().unwrap().to_vec(),
        [0.3, -9.81],
        a.torque_limits().to_vec(),
    )
    .unwrap()
}

/// Entry (i, j) of the closed-form 3R inertia matrix as K0 + K2 c2 + K3 c3 + K23 c23, written out
/// by hand from the Lagrangian (link i: length a_i, centre of mass r_i, mass m_i, inertia I_i).
fn m_coeffs(l: &[Link]) -> [[[f64; 4]; 3]; 3] {
    let (a1, a2) = (l[0].length, l[1].length);
    let (r1, r2, r3) = (l[0].com, l[1].com, l[2].com);
    let (m1, m2, m3) = (l[0].mass, l[1].mass, l[2].mass);
    let (i1, i2, i3) = (l[0].inertia, l[1].inertia, l[2].inertia);
    let m11 = [
        i1 + i2 + i3 + m1 * r1 * r1 + m2 * (a1 * a1 + r2 * r2) + m3 * (a1 * a1 + a2 * a2 + r3 * r3),
        2.0 * (m2 * a1 * r2 + m3 * a1 * a2),
        2.0 * m3 * a2 * r3,
        2.0 * m3 * a1 * r3,
    ];
    let m12 = [
        i2 + i3 + m2 * r2 * r2 + m3 * (a2 * a2 + r3 * r3),
        m2 * a1 * r2 + m3 * a1 * a2,
        2.0 * m3 * a2 * r3,
        m3 * a1 * r3,
    ];
    let m13 = [i3 + m3 * r3 * r3, 0.0, m3 * a2 * r3, m3 * a1 * r3];
    let m22 = [
        i2 + i3 + m2 * r2 * r2 + m3 * (a2 * a2 + r3 * r3),
        0.0,
        2.0 * m3 * a2 * r3,
        0.0,
    ];
    let m23 = [i3 + m3 * r3 * r3, 0.0, m3 * a2 * r3, 0.0];
    let m33 = [i3 + m3 * r3 * r3, 0.0, 0.0, 0.0];
    [[m11, m12, m13], [m12, m22, m23], [m13, m23, m33]]
}

/// Closed-form M(q) and its partial derivatives ∂M/∂q_k (k = 0, 1, 2).
fn closed_form_m(l: &[Link], q: &DVector<f64>) -> (DMatrix<f64>, [DMatrix<f64>; 3]) {
    let k = m_coeffs(l);
    let (c2, c3, c23) = (q[1].cos(), q[2].cos(), (q[1] + q[2]).cos());
    let (s2, s3, s23) = (q[1].sin(), q[2].sin(), (q[1] + q[2]).sin());
    let m = DMatrix::from_fn(3, 3, |i, j| {
        let c = k[i][j];
        c[0] + c[1] * c2 + c[2] * c3 + c[3] * c23
    });
    let d1 = DMatrix::zeros(3, 3);
    let d2 = DMatrix::from_fn(3, 3, |i, j| -k[i][j][1] * s2 - k[i][j][3] * s23);
    let d3 = DMatrix::from_fn(3, 3, |i, j| -k[i][j][2] * s3 - k[i][j][3] * s23);
    (m, [d1, d2, d3])
}

/// Closed-form gravity torque G = ∂V/∂q with V = −g·Σ m_k c_k.
fn closed_form_gravity(l: &[Link], g: [f64; 2], q: &DVector<f64>) -> DVector<f64> {
    let g = Vector2::from(g);
    let th = [q[0], q[0] + q[1], q[0] + q[1] + q[2]];
    let up = |t: f64| Vector2::new(-t.sin(), t.cos());
    let (u1, u2, u3) = (up(th[0]), up(th[1]), up(th[2]));
    let (a1, a2) = (l[0].length, l[1].length);
    let (r1, r2, r3) = (l[0].com, l[1].com, l[2].com);
    let (m1, m2, m3) = (l[0].mass, l[1].mass, l[2].mass);
    let g1 = -g.dot(&(u1 * (m1 * r1 + (m2 + m3) * a1) + u2 * (m2 * r2 + m3 * a2) + u3 * (m3 * r3)));
    let g2 = -g.dot(&(u2 * (m2 * r2 + m3 * a2) + u3 * (m3 * r3)));
    let g3 = -g.dot(&(u3 * (m3 * r3)));
    DVector::from_vec(vec![g1, g2, g3])
}

/// Lagrangian inverse dynamics: M q̈ + Σ_jk Γ_ijk q̇_j q̇_k + G, Γ the Christoffel symbols.
fn lagrangian_tau(
    model: &RobotModel,
    q: &DVector<f64>,
    qd: &DVector<f64>,
    qdd: &DVector<f64>,
) -> DVector<f64> {
    let l = model.planar_links().unwrap();
    let g = model.gravity();
    let (m, dm) = closed_form_m(l, q);
    let mut tau = &m * qdd + closed_form_gravity(l, [g.x, g.y], q);
    for i in 0..3 {
        for j in 0..3 {
            for k in 0..3 {
                let gamma = 0.5 * (dm[k][(i, j)] + dm[j][(i, k)] - dm[i][(j, k)]);
                tau[i] += gamma * qd[j] * qd[k];
            }
        }
    }
    tau
}

fn max_abs(m: &DMatrix<f64>) -> f64 {
    m.iter().fold(0.0, |a, x| a.max(x.abs()))
}

#[test]
fn rnea_and_crba_match_the_closed_form_lagrangian() {
    let model = arm_with_gravity();
    let mut d = RobotData::new(&model);
    let mut r = rng(1);
    for _ in 0..200 {
        let q = random_vec(&mut r, 3, 3.2);
        let qd = random_vec(&mut r, 3, 5.0);
        let qdd = random_vec(&mut r, 3, 50.0);
        let expect = lagrangian_tau(&model, &q, &qd, &qdd);
        let got = rnea(&model, &mut d, &q, &qd, &qdd).clone();
        assert!(
            (&got - &expect).amax() < 1e-10 * (1.0 + expect.amax()),
            "{got} vs {expect}"
        );
        let m = crba(&model, &mut d, &q).clone();
        let (m_cf, _) = closed_form_m(model.planar_links().unwrap(), &q);
        assert!(max_abs(&(&m - &m_cf)) < 1e-13, "M {m} vs {m_cf}");
    }
}

#[test]
fn inertia_is_symmetric_positive_definite_and_consistent_with_rnea() {
    let model = arm_with_gravity();
    let mut d = RobotData::new(&model);
    let mut r = rng(2);
    for _ in 0..200 {
        let q = random_vec(&mut r, 3, 3.2);
        let qd = random_vec(&mut r, 3, 5.0);
        let qdd = random_vec(&mut r, 3, 50.0);
        let m = crba(&model, &mut d, &q).clone();
        assert_eq!(m, m.transpose());
        assert!(m.clone().cholesky().is_some());
        assert!(m.symmetric_eigenvalues().min() > 0.0);
        // M q̈ + h = RNEA(q, q̇, q̈)
        let h = cosim_common::physics::dynamics::nonlinear_effects(&model, &mut d, &q, &qd).clone();
        let tau = rnea(&model, &mut d, &q, &qd, &qdd).clone();
        assert!((&m * &qdd + &h - &tau).amax() < 1e-11);
        // forward(inverse) round trip
        let acc = forward_dynamics(&model, &mut d, &q, &qd, &tau)
            .unwrap()
            .clone();
        assert!(
            (&acc - &qdd).amax() < 1e-10 * (1.0 + qdd.amax()),
            "{acc} vs {qdd}"
        );
    }
}

#[test]
fn reusing_data_gives_identical_results() {
    let model = RobotModel::paper_3r();
    let mut d = RobotData::new(&model);
    let mut r = rng(3);
    let (q, qd, tau) = (
        random_vec(&mut r, 3, 2.0),
        random_vec(&mut r, 3, 2.0),
        random_vec(&mut r, 3, 50.0),
    );
    let first = forward_dynamics(&model, &mut d, &q, &qd, &tau)
        .unwrap()
        .clone();
    for _ in 0..3 {
        // Disturb the buffers with another state in between.
        forward_dynamics(&model, &mut d, &qd, &q, &q).unwrap();
        assert_eq!(
            forward_dynamics(&model, &mut d, &q, &qd, &tau).unwrap(),
            &first
        );
    }
}

/// Central difference of `f` along direction `dir` at `q`.
fn fd<F: FnMut(&DVector<f64>) -> DVector<f64>>(
    mut f: F,
    q: &DVector<f64>,
    dir: &DVector<f64>,
    h: f64,
) -> DVector<f64> {
    (f(&(q + dir * h)) - f(&(q - dir * h))) / (2.0 * h)
}

#[test]
fn task_derivatives_match_finite_differences() {
    let model = RobotModel::paper_3r();
    let mut d = RobotData::new(&model);
    let mut r = rng(4);
    let h = 1e-6;
    let mut checked = 0;
    while checked < 100 {
        let q = random_vec(&mut r, 3, 3.0);
        let qd = random_vec(&mut r, 3, 2.0);
        task_kinematics(&model, &mut d, &q, &qd);
        if manipulability(&model, &mut d, &qd).unwrap_or(0.0) < 1e-2 {
            continue; // stay away from singularities where FD is ill-conditioned
        }
        checked += 1;
        NullSpace::new(&model).update(&model, &mut d).unwrap();
        let (jac, jdot, jdq) = (d.jac.clone(), d.jac_dot.clone(), d.jdot_qdot.clone());
        let (grad, grad_dot, n, ndot) = (
            d.manip_grad.clone(),
            d.manip_grad_dot.clone(),
            d.null.clone(),
            d.null_dot.clone(),
        );
        let mut dd = RobotData::new(&model);
        let zero = DVector::zeros(3);
        // J: columns are derivatives of p.
        for k in 0..3 {
            let e = DVector::from_fn(3, |i, _| if i == k { 1.0 } else { 0.0 });
            let col = fd(
                |x| {
                    let p = forward_kinematics(&model, &mut dd, x);
                    DVector::from_vec(vec![p.x, p.y])
                },
                &q,
                &e,
                h,
            );
            assert!((col[0] - jac[(0, k)]).abs() < 1e-8 && (col[1] - jac[(1, k)]).abs() < 1e-8);
        }
        // J̇ = d/dt J along q̇, and J̇q̇.
        let jdot_fd = fd(
            |x| {
                task_kinematics(&model, &mut dd, x, &zero);
                DVector::from_column_slice(dd.jac.as_slice())
            },
            &q,
            &qd,
            h,
        );
        assert!((jdot_fd - DVector::from_column_slice(jdot.as_slice())).amax() < 1e-7);
        let jdq_expect = &jdot * &qd;
        assert!((jdq - Vector2::new(jdq_expect[0], jdq_expect[1])).amax() < 1e-12);
        // ∇m
        for k in 0..3 {
            let e = DVector::from_fn(3, |i, _| if i == k { 1.0 } else { 0.0 });
            let g = fd(
                |x| {
                    task_kinematics(&model, &mut dd, x, &zero);
                    DVector::from_element(1, manipulability(&model, &mut dd, &zero).unwrap())
                },
                &q,
                &e,
                h,
            );
            assert!(
                (g[0] - grad[k]).abs() < 1e-8,
                "grad {k}: {} vs {}",
                g[0],
                grad[k]
            );
        }
        // d/dt ∇m along q̇
        let gd = fd(
            |x| {
                task_kinematics(&model, &mut dd, x, &zero);
                manipulability(&model, &mut dd, &zero).unwrap();
                dd.manip_grad.clone()
            },
            &q,
            &qd,
            h,
        );
        assert!((&gd - &grad_dot).amax() < 1e-7, "{gd} vs {grad_dot}");
        // N: unit, in the null space, positively oriented; Ṅ along q̇.
        assert!((n.norm() - 1.0).abs() < 1e-14);
        assert!((&jac * &n).amax() < 1e-14);
        let b = DMatrix::from_fn(3, 3, |i, j| if i < 2 { jac[(i, j)] } else { n[(j, 0)] });
        assert!(b.determinant() > 0.0);
        let nd_fd = fd(
            |x| {
                task_kinematics(&model, &mut dd, x, &zero);
                task_pinv(&model, &mut dd).unwrap();
                NullSpace::new(&model).update(&model, &mut dd).unwrap();
                dd.null.column(0).into_owned()
            },
            &q,
            &qd,
            h,
        );
        assert!((&nd_fd - ndot.column(0)).amax() < 1e-7, "{nd_fd} vs {ndot}");
    }
}

/// Largest relative energy error of free motion (τ = 0) integrated by classical RK4 over 1 s.
fn rk4_energy_drift(model: &RobotModel, dt: f64) -> f64 {
    let mut d = RobotData::new(model);
    let mut q = DVector::from_vec(vec![0.3, -0.8, 1.1]);
    let mut qd = DVector::from_vec(vec![2.0, -1.0, 3.0]);
    let e0 = energy(model, &mut d, &q, &qd);
    let zero = DVector::zeros(3);
    let f = |d: &mut RobotData, q: &DVector<f64>, qd: &DVector<f64>| {
        forward_dynamics(model, d, q, qd, &zero).unwrap().clone()
    };
    let mut worst: f64 = 0.0;
    for _ in 0..(1.0 / dt).round() as usize {
        let k1v = f(&mut d, &q, &qd);
        let k1q = qd.clone();
        let k2q = &qd + &k1v * (dt / 2.0);
        let k2v = f(&mut d, &(&q + &k1q * (dt / 2.0)), &k2q);
        let k3q = &qd + &k2v * (dt / 2.0);
        let k3v = f(&mut d, &(&q + &k2q * (dt / 2.0)), &k3q);
        let k4q = &qd + &k3v * dt;
        let k4v = f(&mut d, &(&q + &k3q * dt), &k4q);
        q += (k1q + k2q * 2.0 + k3q * 2.0 + k4q) * (dt / 6.0);
        qd += (k1v + k2v * 2.0 + k3v * 2.0 + k4v) * (dt / 6.0);
        worst = worst.max(((energy(model, &mut d, &q, &qd) - e0) / e0).abs());
    }
    worst
}

/// Free motion conserves T + V: the drift is small and shrinks like dt⁴, the order of RK4, which
/// only holds when forward dynamics is the exact derivative of a conservative system.
#[test]
fn free_motion_conserves_energy_at_fourth_order() {
    for model in [RobotModel::paper_3r(), arm_with_gravity()] {
        let coarse = rk4_energy_drift(&model, 4e-3);
        let fine = rk4_energy_drift(&model, 2e-3);
        assert!(rk4_energy_drift(&model, 1e-3) < 1e-6, "drift at 1 ms");
        let ratio = coarse / fine;
        assert!(
            (8.0..32.0).contains(&ratio),
            "drift ratio {ratio} (coarse {coarse}, fine {fine}) is not ~16"
        );
    }
}
