//! A second, independent rigid-body library as reference: dynibo (spatial-algebra RNEA and
//! CRBA from a URDF) must give the same inverse dynamics and inertia matrix for the paper arm
//! as cosim's planar recursions. Prints the largest differences.

use cosim_common::dynamics::{crba, rnea, RobotData};
use cosim_common::model::RobotModel;
use cosim_tests::{random_vec, rng, workspace_file};

#[test]
fn paper_arm_matches_dynibo() {
    let model = RobotModel::paper_3r();
    let mut data = RobotData::new(&model);
    let mut robot = dynibo::Robot::from_urdf(workspace_file("tests/data/paper_3r.urdf")).unwrap();
    assert_eq!(robot.joint_count(), 3);
    let mut r = rng(30);
    let (mut err_tau, mut err_m, mut scale_tau) = (0.0f64, 0.0f64, 0.0f64);
    let mut tau_ref = vec![0.0; 3];
    let mut m_ref = vec![0.0; 9];
    for _ in 0..500 {
        let q = random_vec(&mut r, 3, 3.1);
        let qd = random_vec(&mut r, 3, 5.0);
        let qdd = random_vec(&mut r, 3, 50.0);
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
        let tau = rnea(&model, &mut data, &q, &qd, &qdd);
        for i in 0..3 {
            err_tau = err_tau.max((tau[i] - tau_ref[i]).abs());
            scale_tau = scale_tau.max(tau_ref[i].abs());
        }
        let m = crba(&model, &mut data, &q);
        for j in 0..3 {
            for i in 0..3 {
                // dynibo writes column-major.
                err_m = err_m.max((m[(i, j)] - m_ref[i + 3 * j]).abs());
            }
        }
    }
    println!("max |tau - tau_dynibo| = {err_tau:e} N·m (largest |tau| {scale_tau:.1}), max |M - M_dynibo| = {err_m:e} kg·m²");
    assert!(err_tau < 1e-10 * scale_tau.max(1.0), "{err_tau}");
    assert!(err_m < 1e-12, "{err_m}");
}
