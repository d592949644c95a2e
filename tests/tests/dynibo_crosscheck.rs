//! A second, independent rigid-body library as reference: dynibo (spatial-algebra RNEA and
//! CRBA from a URDF) must give the same inverse dynamics and inertia matrix as cosim's spatial
//! recursions, for the paper arm and for the Panda-like 7-DOF arm; on the Panda-like arm both
//! are also held against the Pinocchio fixture (`tests/data/pinocchio/panda_like.json`). Prints
//! the largest differences (`cargo test -p cosim-tests --test dynibo_crosscheck -- --nocapture`;
//! docs/performance.md and ARCHITECTURE.md quote them).
//!
//! dynibo's gravity is fixed at 9.80665 m/s² along −z. The paper arm moves in the x-y plane
//! (gravity along z does no work there); for the Panda-like arm cosim is loaded with the same
//! gravity for the random-state comparison, and dynibo's gravity torque is rescaled to the
//! fixture's 9.81 m/s² for the comparison with Pinocchio (gravity torque is linear in g).

use cosim_common::formats::urdf::{load, UrdfChain};
use cosim_common::physics::dynamics::{crba, rnea, RobotData};
use cosim_common::physics::model::{RobotModel, TaskSpace};
use cosim_tests::{random_vec, rng, workspace_file};
use nalgebra::{DMatrix, DVector, Vector3};
use serde::Deserialize;

/// dynibo's standard gravity, m/s².
const DYNIBO_G: f64 = 9.80665;

/// The paper arm's URDF for dynibo: the shipped description (the same numbers as the built-in
/// preset), or the older copy under tests/data.
fn paper_urdf() -> std::path::PathBuf {
    let shipped = workspace_file("models/paper_3r.urdf");
    if shipped.exists() {
        shipped
    } else {
        workspace_file("tests/data/paper_3r.urdf")
    }
}

/// The Panda-like arm (base `panda_link0`, tip `panda_hand_tcp`) with gravity `g` along −z.
fn panda(g: f64) -> RobotModel {
    load(
        &workspace_file("models/panda_like.urdf"),
        &UrdfChain {
            base: "panda_link0",
            tip: "panda_hand_tcp",
            task: TaskSpace::Pose,
            gravity: Vector3::new(0.0, 0.0, -g),
        },
    )
    .unwrap()
}

/// Largest |τ − τ_dynibo| and |M − M_dynibo| over `states` random states, and the largest |τ|.
fn random_state_errors(
    model: &RobotModel,
    robot: &mut dynibo::Robot,
    seed: u64,
    states: usize,
    (sq, sqd, sqdd): (f64, f64, f64),
) -> (f64, f64, f64) {
    let n = model.dof();
    let mut data = RobotData::new(model);
    let mut r = rng(seed);
    let (mut err_tau, mut err_m, mut scale_tau) = (0.0f64, 0.0f64, 0.0f64);
    let mut tau_ref = vec![0.0; n];
    let mut m_ref = vec![0.0; n * n];
    for _ in 0..states {
        let q = random_vec(&mut r, n, sq);
        let qd = random_vec(&mut r, n, sqd);
        let qdd = random_vec(&mut r, n, sqdd);
        robot
            .inverse_dynamics(
                q.as_slice(),
                qd.as_slice(),
                qdd.as_slice(),
                &[],
                &mut tau_ref,
            )
            .unwrap();
        robot.mass_matrix(q.as_slice(), &mut m_ref).unwrap();
        let tau = rnea(model, &mut data, &q, &qd, &qdd);
        for i in 0..n {
            err_tau = err_tau.max((tau[i] - tau_ref[i]).abs());
            scale_tau = scale_tau.max(tau_ref[i].abs());
        }
        let m = crba(model, &mut data, &q);
        // dynibo writes column-major.
        let m_ref = DMatrix::from_column_slice(n, n, &m_ref);
        err_m = err_m.max((m - m_ref).amax());
    }
    (err_tau, err_m, scale_tau)
}

#[test]
fn paper_arm_matches_dynibo() {
    let model = RobotModel::paper_3r();
    let mut robot = dynibo::Robot::from_urdf(paper_urdf()).unwrap();
    assert_eq!(robot.joint_count(), 3);
    let (err_tau, err_m, scale_tau) =
        random_state_errors(&model, &mut robot, 30, 500, (3.1, 5.0, 50.0));
    println!("paper arm: max |tau - tau_dynibo| = {err_tau:e} N·m (largest |tau| {scale_tau:.1}), max |M - M_dynibo| = {err_m:e} kg·m²");
    assert!(err_tau < 1e-10 * scale_tau.max(1.0), "{err_tau}");
    assert!(err_m < 1e-12, "{err_m}");
}

#[derive(Deserialize)]
struct Fixture {
    gravity: [f64; 3],
    states: Vec<FixtureState>,
}

#[derive(Deserialize)]
struct FixtureState {
    q: Vec<f64>,
    qd: Vec<f64>,
    qdd: Vec<f64>,
    #[serde(rename = "M")]
    m: Vec<Vec<f64>>,
    tau: Vec<f64>,
}

/// dynibo's joints are the URDF's movable joints in chain order, as cosim's.
fn assert_same_joints(model: &RobotModel, robot: &dynibo::Robot) {
    assert_eq!(robot.joint_count(), model.dof());
    for (i, j) in model.joints().iter().enumerate() {
        assert_eq!(robot.joint_name(i).unwrap(), j.name);
    }
}

#[test]
fn panda_like_matches_dynibo_at_random_states() {
    let model = panda(DYNIBO_G);
    let mut robot = dynibo::Robot::from_urdf(workspace_file("models/panda_like.urdf")).unwrap();
    assert_same_joints(&model, &robot);
    let (err_tau, err_m, scale_tau) =
        random_state_errors(&model, &mut robot, 32, 500, (2.8, 3.0, 20.0));
    println!("panda-like, 500 random states (g = {DYNIBO_G}): max |tau - tau_dynibo| = {err_tau:e} N·m (largest |tau| {scale_tau:.1}), max |M - M_dynibo| = {err_m:e} kg·m²");
    assert!(err_tau < 1e-10 * scale_tau.max(1.0), "{err_tau}");
    assert!(err_m < 1e-12, "{err_m}");
}

/// Both libraries against Pinocchio on the fixture's 40 states: max |Δτ| (RNEA) and max |ΔM|.
#[test]
fn panda_like_cosim_and_dynibo_against_pinocchio() {
    let text =
        std::fs::read_to_string(workspace_file("tests/data/pinocchio/panda_like.json")).unwrap();
    let fx: Fixture = serde_json::from_str(&text).unwrap();
    assert_eq!(fx.gravity, [0.0, 0.0, -9.81]);
    let model = panda(9.81);
    let n = model.dof();
    let mut data = RobotData::new(&model);
    let mut robot = dynibo::Robot::from_urdf(workspace_file("models/panda_like.urdf")).unwrap();
    assert_same_joints(&model, &robot);
    let (mut tau_d, mut g_d, mut m_d) = (vec![0.0; n], vec![0.0; n], vec![0.0; n * n]);
    // (cosim, dynibo) × (τ, M)
    let (mut e_cosim, mut e_dynibo) = ((0.0f64, 0.0f64), (0.0f64, 0.0f64));
    let (mut tau_scale, mut m_scale) = (0.0f64, 0.0f64);
    for s in &fx.states {
        let v = |x: &[f64]| DVector::from_column_slice(x);
        let (q, qd, qdd, tau_ref) = (v(&s.q), v(&s.qd), v(&s.qdd), v(&s.tau));
        let m_ref = DMatrix::from_fn(n, n, |i, j| s.m[i][j]);
        tau_scale = tau_scale.max(tau_ref.amax());
        m_scale = m_scale.max(m_ref.amax());
        let tau = rnea(&model, &mut data, &q, &qd, &qdd);
        e_cosim.0 = e_cosim.0.max((tau - &tau_ref).amax());
        let m = crba(&model, &mut data, &q);
        e_cosim.1 = e_cosim.1.max((m - &m_ref).amax());
        robot
            .inverse_dynamics(&s.q, &s.qd, &s.qdd, &[], &mut tau_d)
            .unwrap();
        robot.gravity(&s.q, &[], &mut g_d).unwrap();
        // τ at 9.81 m/s² = τ at dynibo's gravity + the gravity torque's share of the difference.
        let tau_d = DVector::from_fn(n, |i, _| tau_d[i] + g_d[i] * (9.81 / DYNIBO_G - 1.0));
        e_dynibo.0 = e_dynibo.0.max((tau_d - &tau_ref).amax());
        robot.mass_matrix(&s.q, &mut m_d).unwrap();
        e_dynibo.1 = e_dynibo
            .1
            .max((DMatrix::from_column_slice(n, n, &m_d) - &m_ref).amax());
    }
    println!(
        "panda-like vs Pinocchio ({} states, |tau| ≤ {tau_scale:.1} N·m, |M| ≤ {m_scale:.2} kg·m²): \
         cosim max |Δtau| = {:.2e}, max |ΔM| = {:.2e}; dynibo max |Δtau| = {:.2e}, max |ΔM| = {:.2e}",
        fx.states.len(),
        e_cosim.0,
        e_cosim.1,
        e_dynibo.0,
        e_dynibo.1
    );
    assert!(e_cosim.0 < 1e-11 && e_cosim.1 < 1e-11, "{e_cosim:?}");
    assert!(
        e_dynibo.0 < 1e-9 * tau_scale && e_dynibo.1 < 1e-9 * m_scale,
        "{e_dynibo:?}"
    );
}

/// The plant's `applied_task_residual` and `applied_null_degradation` (log.csv), recomputed
/// at logged states with dynibo's M, a central-difference Jacobian of the tip position and the
/// basis-free null projector I − J⁺J: with a = M⁻¹ (τ − τ_raw), |J a| and |(I − J⁺J) a|.
/// On the Panda-like arm with two weak joints, under `clip` (the plant clamps what the
/// controller commands) and `sns` (the controller allocates within the limits itself).
#[test]
fn the_plant_measures_what_limit_handling_costs_as_a_second_library_does() {
    use cosim_common::physics::dynamics::forward_kinematics;
    use cosim_controller::inprocess::InProcessLink;
    use cosim_controller::runtime::ControllerRuntime;
    use cosim_controller::ControllerKind;
    use cosim_plant::output::StepRecord;
    use cosim_plant::{run_lockstep, PlantSpec};

    let cfg = cosim_common::formats::config::RunConfig::from_file(&workspace_file(
        "configs/panda-two-limited.toml",
    ))
    .unwrap();
    let model = cfg.model().unwrap();
    let mut robot = dynibo::Robot::from_urdf(workspace_file("models/panda_like.urdf")).unwrap();
    assert_same_joints(&model, &robot);
    let n = model.dof();
    let mut data = RobotData::new(&model);
    let mut tip = |q: &DVector<f64>| *forward_kinematics(&model, &mut data, q);
    for kind in [ControllerKind::Clip, ControllerKind::Sns] {
        let runtime = ControllerRuntime::new(&cfg, &model, kind).unwrap();
        let mut link = InProcessLink::new(runtime, "allocation-effect");
        let mut records: Vec<StepRecord> = Vec::new();
        run_lockstep(
            &PlantSpec::new("allocation-effect", cfg.clone()),
            &mut link,
            &mut records,
        )
        .unwrap();
        let (mut checked, mut nonzero, mut worst) = (0, 0, 0.0f64);
        for rec in records.iter().step_by(7) {
            let q = DVector::from_column_slice(&rec.q[..n]);
            let delta: DVector<f64> =
                DVector::from_iterator(n, (0..n).map(|i| rec.tau[i] - rec.tau_raw[i]));
            let mut m = vec![0.0; n * n];
            robot.mass_matrix(q.as_slice(), &mut m).unwrap();
            let m = DMatrix::from_row_slice(n, n, &m);
            let a = m.cholesky().unwrap().solve(&delta);
            let h = 1e-6;
            let mut jac = DMatrix::zeros(3, n);
            for j in 0..n {
                let (mut qp, mut qm) = (q.clone(), q.clone());
                qp[j] += h;
                qm[j] -= h;
                let d = (tip(&qp) - tip(&qm)) / (2.0 * h);
                jac.set_column(j, &d);
            }
            let task = (&jac * &a).norm();
            let pinv = jac.clone().pseudo_inverse(1e-12).unwrap();
            let null = (&a - &pinv * (&jac * &a)).norm();
            for (got, want, what) in [
                (rec.applied_task_residual, task, "task residual"),
                (rec.applied_null_degradation, null, "null degradation"),
            ] {
                let err = (got - want).abs() / (1.0 + want);
                worst = worst.max(err);
                assert!(
                    err < 1e-6,
                    "{}, step {}: {what} {got} logged, {want} recomputed",
                    kind.name(),
                    rec.step
                );
            }
            checked += 1;
            nonzero += usize::from(rec.applied_null_degradation > 1e-6);
        }
        println!(
            "{}: {checked} steps checked ({nonzero} with limit handling), largest relative \
             difference {worst:e}",
            kind.name()
        );
        assert!(
            nonzero > 10,
            "{}: too few steps with limit handling",
            kind.name()
        );
    }
}
