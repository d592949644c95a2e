//! Dynamics and kinematics against an independent reference: fixtures generated once by
//! Pinocchio (`tests/fixtures/generate_pinocchio.py`) from the shipped URDF files, on random
//! states. Compares M, h, RNEA, gravity torque, tip placement, the geometric Jacobian, J̇q̇
//! and the energies, and prints the largest differences per model.

use cosim_common::dynamics::{crba, energy, nonlinear_effects, rnea, task_kinematics, RobotData};
use cosim_common::model::{RobotModel, TaskSpace};
use cosim_common::urdf::{load, UrdfChain};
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
