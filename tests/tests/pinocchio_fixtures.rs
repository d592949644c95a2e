//! Dynamics and kinematics against an independent reference: fixtures generated once by
//! Pinocchio (`tests/fixtures/generate_pinocchio.py`) from the shipped URDF files, on random
//! states. Compares M, h, RNEA, gravity torque, tip placement, the geometric Jacobian, J̇q̇
//! and the energies, and prints the largest differences per model.

use cosim_common::formats::urdf::{load, UrdfChain};
use cosim_common::physics::dynamics::{
    crba, energy, nonlinear_effects, rnea, task_kinematics, RobotData,
};
use cosim_common::physics::model::{RobotModel, TaskSpace};
use cosim_tests::workspace_file;
use nalgebra::{DMatrix, DVector, Vector3};
use serde::Deserialize;

#[derive(Deserialize)]
struct Fixture {
    model: String,
    urdf: String,
    tip: String,
    gravity: [f64; 3],
    pinocchio_version: String,
    states: Vec<State>,
}

#[derive(Deserialize)]
struct State {
    q: Vec<f64>,
    qd: Vec<f64>,
    qdd: Vec<f64>,
    #[serde(rename = "M")]
    m: Vec<Vec<f64>>,
    h: Vec<f64>,
    tau: Vec<f64>,
    g: Vec<f64>,
    tip_position: [f64; 3],
    tip_rotation: [[f64; 3]; 3],
    tip_jacobian: Vec<Vec<f64>>,
    tip_acc_linear: [f64; 3],
    tip_acc_angular: [f64; 3],
    kinetic: f64,
    potential: f64,
}

fn load_fixture(name: &str, base: &str, task: TaskSpace) -> (Fixture, RobotModel) {
    let path = workspace_file(&format!("tests/data/pinocchio/{name}.json"));
    let text = std::fs::read_to_string(&path).unwrap();
    let fx: Fixture = serde_json::from_str(&text).unwrap();
    assert_eq!(fx.model, name);
    let model = load(
        &workspace_file(&fx.urdf),
        &UrdfChain {
            base,
            tip: &fx.tip,
            task,
            gravity: Vector3::from(fx.gravity),
        },
    )
    .unwrap();
    (fx, model)
}

/// Largest absolute differences, and the scale of the reference values.
#[derive(Default, Debug)]
struct Errors {
    m: f64,
    h: f64,
    tau: f64,
    g: f64,
    pos: f64,
    rot: f64,
    jac: f64,
    jdqd: f64,
    energy: f64,
    m_scale: f64,
    h_scale: f64,
}

fn compare(name: &str, base: &str, task: TaskSpace) -> Errors {
    let (fx, model) = load_fixture(name, base, task);
    let n = model.dof();
    let mut data = RobotData::new(&model);
    let mut e = Errors::default();
    let v = |x: &[f64]| DVector::from_column_slice(x);
    for s in &fx.states {
        assert_eq!(s.q.len(), n);
        let (q, qd, qdd) = (v(&s.q), v(&s.qd), v(&s.qdd));
        let m_ref = DMatrix::from_fn(n, n, |i, j| s.m[i][j]);
        let m = crba(&model, &mut data, &q).clone();
        e.m = e.m.max((&m - &m_ref).amax());
        e.m_scale = e.m_scale.max(m_ref.amax());
        let h = nonlinear_effects(&model, &mut data, &q, &qd).clone();
        e.h = e.h.max((&h - v(&s.h)).amax());
        e.h_scale = e.h_scale.max(v(&s.h).amax());
        let tau = rnea(&model, &mut data, &q, &qd, &qdd).clone();
        e.tau = e.tau.max((&tau - v(&s.tau)).amax());
        let zero = DVector::zeros(n);
        let g = rnea(&model, &mut data, &q, &zero, &zero).clone();
        e.g = e.g.max((&g - v(&s.g)).amax());
        task_kinematics(&model, &mut data, &q, &qd);
        e.pos = e.pos.max((data.p - Vector3::from(s.tip_position)).amax());
        for i in 0..3 {
            for j in 0..3 {
                e.rot = e
                    .rot
                    .max((data.tip_rot[(i, j)] - s.tip_rotation[i][j]).abs());
            }
        }
        for r in 0..6 {
            for c in 0..n {
                e.jac = e.jac.max((data.jac6[(r, c)] - s.tip_jacobian[r][c]).abs());
            }
        }
        let jdqd = &data.jac6_dot * &qd;
        for k in 0..3 {
            e.jdqd = e.jdqd.max((jdqd[k] - s.tip_acc_linear[k]).abs());
            e.jdqd = e.jdqd.max((jdqd[3 + k] - s.tip_acc_angular[k]).abs());
        }
        let en = energy(&model, &mut data, &q, &qd);
        e.energy = e.energy.max((en - (s.kinetic + s.potential)).abs());
    }
    eprintln!(
        "{name} vs Pinocchio {} ({} states): max |ΔM| {:.2e} (|M| ≤ {:.2e}), |Δh| {:.2e} (|h| ≤ {:.2e}), |Δτ_rnea| {:.2e}, |Δg| {:.2e}, |Δp| {:.2e} m, |ΔR| {:.2e}, |ΔJ| {:.2e}, |ΔJ̇q̇| {:.2e}, |ΔE| {:.2e} J",
        fx.pinocchio_version,
        fx.states.len(),
        e.m, e.m_scale, e.h, e.h_scale, e.tau, e.g, e.pos, e.rot, e.jac, e.jdqd, e.energy
    );
    e
}

fn assert_close(e: &Errors) {
    let tol = 1e-11;
    for (what, x) in [
        ("M", e.m),
        ("h", e.h),
        ("rnea", e.tau),
        ("gravity", e.g),
        ("tip position", e.pos),
        ("tip rotation", e.rot),
        ("Jacobian", e.jac),
        ("J̇q̇", e.jdqd),
        ("energy", e.energy),
    ] {
        assert!(x < tol, "{what}: {x:e} ≥ {tol:e} ({e:?})");
    }
}

#[test]
fn paper_arm_matches_pinocchio() {
    let e = compare("paper_3r", "base", TaskSpace::Planar);
    assert_close(&e);
}

#[test]
fn planar_4r_matches_pinocchio() {
    let e = compare("planar_4r", "base", TaskSpace::Planar);
    assert_close(&e);
}

#[test]
fn panda_like_matches_pinocchio() {
    let e = compare("panda_like", "panda_link0", TaskSpace::Pose);
    assert_close(&e);
}

/// Prismatic joints, rotated joint frames, oblique axes, products of inertia and fixed-joint
/// merging (a massive link inside the chain and one on a branch), against Pinocchio.
#[test]
fn mixed_revolute_prismatic_chain_matches_pinocchio() {
    let e = compare("mixed_5dof", "base", TaskSpace::Position);
    assert_close(&e);
}

/// The URDF paper arm is the built-in preset, to the bit (same joints, bodies, tip, limits).
#[test]
fn paper_urdf_is_the_builtin_preset() {
    let (_, model) = load_fixture("paper_3r", "base", TaskSpace::Planar);
    let preset = RobotModel::paper_3r();
    assert_eq!(model.hash(), preset.hash());
    assert_eq!(model.joints().len(), 3);
    for (a, b) in model.joints().iter().zip(preset.joints()) {
        assert_eq!(
            (a.kind, a.rotation, a.translation, a.axis, a.position_limit),
            (b.kind, b.rotation, b.translation, b.axis, b.position_limit)
        );
    }
    assert_eq!(model.bodies(), preset.bodies());
    assert_eq!(model.torque_limits(), preset.torque_limits());
}

/// Identities on the spatial arms, independent of any reference library: M q̈ + h = RNEA,
/// forward dynamics inverts RNEA, M is symmetric positive definite, and the energy of free
/// motion under gravity is conserved by a fine RK4 integration.
#[test]
fn spatial_identities_hold_on_the_4r_and_7dof_arms() {
    use cosim_common::physics::dynamics::{forward_dynamics, task_pinv};
    use cosim_tests::{random_vec, rng};
    for (name, base, task) in [
        ("planar_4r", "base", TaskSpace::Planar),
        ("panda_like", "panda_link0", TaskSpace::Position),
    ] {
        let (_, model) = load_fixture(name, base, task);
        let n = model.dof();
        let mut d = RobotData::new(&model);
        let mut r = rng(77);
        for _ in 0..200 {
            let q = random_vec(&mut r, n, 2.5);
            let qd = random_vec(&mut r, n, 2.0);
            let qdd = random_vec(&mut r, n, 20.0);
            let m = crba(&model, &mut d, &q).clone();
            assert!((&m - m.transpose()).amax() == 0.0, "{name}: M symmetric");
            let eig = m.clone().symmetric_eigenvalues();
            assert!(eig.min() > 0.0, "{name}: M positive definite {eig}");
            let h = nonlinear_effects(&model, &mut d, &q, &qd).clone();
            let tau = rnea(&model, &mut d, &q, &qd, &qdd).clone();
            let scale = 1.0 + tau.amax();
            assert!((&m * &qdd + &h - &tau).amax() < 1e-12 * scale, "{name}");
            let back = forward_dynamics(&model, &mut d, &q, &qd, &tau)
                .unwrap()
                .clone();
            assert!((&back - &qdd).amax() < 1e-9 * (1.0 + qdd.amax()), "{name}");
            // J⁺ is a right inverse of J where J has full rank.
            task_kinematics(&model, &mut d, &q, &qd);
            if task_pinv(&model, &mut d).is_ok() && d.manipulability > 1e-3 {
                let id = &d.jac * &d.jac_pinv;
                let m_dim = model.task_dim();
                assert!(
                    (id - DMatrix::identity(m_dim, m_dim)).amax() < 1e-9,
                    "{name}"
                );
            }
        }
        // Free motion (τ = 0) under gravity: RK4 at 0.2 ms for 1 s conserves energy.
        let zero = DVector::zeros(n);
        let mut q = DVector::from_fn(n, |i, _| 0.3 - 0.2 * i as f64);
        let mut qd = DVector::from_fn(n, |i, _| 0.5 * (-1.0f64).powi(i as i32));
        let e0 = energy(&model, &mut d, &q, &qd);
        let dt = 2e-4;
        let mut dd = RobotData::new(&model);
        let mut worst = 0.0f64;
        let mut f = |q: &DVector<f64>, qd: &DVector<f64>| {
            forward_dynamics(&model, &mut d, q, qd, &zero)
                .unwrap()
                .clone()
        };
        for k in 0..5_000 {
            let k1v = f(&q, &qd);
            let k1q = qd.clone();
            let k2v = f(&(&q + &k1q * (dt / 2.0)), &(&qd + &k1v * (dt / 2.0)));
            let k2q = &qd + &k1v * (dt / 2.0);
            let k3v = f(&(&q + &k2q * (dt / 2.0)), &(&qd + &k2v * (dt / 2.0)));
            let k3q = &qd + &k2v * (dt / 2.0);
            let k4v = f(&(&q + &k3q * dt), &(&qd + &k3v * dt));
            let k4q = &qd + &k3v * dt;
            q += (&k1q + &k2q * 2.0 + &k3q * 2.0 + &k4q) * (dt / 6.0);
            qd += (&k1v + &k2v * 2.0 + &k3v * 2.0 + &k4v) * (dt / 6.0);
            if k % 10 == 9 {
                worst = worst.max((energy(&model, &mut dd, &q, &qd) - e0).abs());
            }
        }
        let ke_scale = 1.0 + e0.abs();
        eprintln!("{name}: energy drift over 1 s of free motion {worst:.2e} J (E0 = {e0:.3} J)");
        assert!(worst < 1e-8 * ke_scale, "{name}: energy drift {worst:e}");
    }
}

/// ∇m, d/dt ∇m and J̇ on spatial arms (prismatic joints included, m = 3 and 6) against central
/// finite differences of m(q) and J(q).
#[test]
fn manipulability_gradient_and_jdot_match_finite_differences_on_spatial_arms() {
    use cosim_common::physics::dynamics::manipulability;
    use cosim_tests::{random_vec, rng};
    for (name, base, task) in [
        ("mixed_5dof", "base", TaskSpace::Position),
        ("panda_like", "panda_link0", TaskSpace::Position),
        ("panda_like", "panda_link0", TaskSpace::Pose),
    ] {
        let (_, model) = load_fixture(name, base, task);
        let n = model.dof();
        let (mut d, mut dd) = (RobotData::new(&model), RobotData::new(&model));
        let zero = DVector::zeros(n);
        let mut r = rng(5);
        let h = 1e-6;
        let mut checked = 0;
        while checked < 30 {
            let q = random_vec(&mut r, n, 1.5) * 0.2;
            let qd = random_vec(&mut r, n, 1.0);
            task_kinematics(&model, &mut d, &q, &qd);
            let Ok(w) = manipulability(&model, &mut d, &qd) else {
                continue;
            };
            if w < 1e-3 {
                continue;
            }
            checked += 1;
            let mut m_at = |x: &DVector<f64>| {
                task_kinematics(&model, &mut dd, x, &zero);
                manipulability(&model, &mut dd, &zero).unwrap()
            };
            for k in 0..n {
                let mut e = DVector::zeros(n);
                e[k] = h;
                let g = (m_at(&(&q + &e)) - m_at(&(&q - &e))) / (2.0 * h);
                assert!(
                    (g - d.manip_grad[k]).abs() < 1e-7 * (1.0 + g.abs()),
                    "{name} {task:?} ∂m/∂q{k}: {g} vs {}",
                    d.manip_grad[k]
                );
            }
            let mut grad_at = |x: &DVector<f64>| {
                task_kinematics(&model, &mut dd, x, &zero);
                manipulability(&model, &mut dd, &zero).unwrap();
                (dd.manip_grad.clone(), dd.jac.clone())
            };
            let (gp, jp) = grad_at(&(&q + &qd * h));
            let (gm, jm) = grad_at(&(&q - &qd * h));
            let gd = (gp - gm) / (2.0 * h);
            let jd = (jp - jm) / (2.0 * h);
            assert!(
                (&gd - &d.manip_grad_dot).amax() < 1e-6 * (1.0 + gd.amax()),
                "{name} {task:?} d/dt ∇m: {gd} vs {}",
                d.manip_grad_dot
            );
            assert!(
                (&jd - &d.jac_dot).amax() < 1e-7,
                "{name} {task:?} J̇: {jd} vs {}",
                d.jac_dot
            );
        }
    }
}
