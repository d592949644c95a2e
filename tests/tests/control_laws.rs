//! Closed-loop properties of the control laws, checked in-process through the dynamics:
//! eq. 5 decouples the task and null motions (eqs. 6–7), and the reconstruction keeps the task
//! acceleration under saturation (eq. 16).

use cosim_common::formats::config::RunConfig;
use cosim_common::physics::dynamics::{forward_dynamics, task_kinematics, task_pinv, RobotData};
use cosim_common::physics::model::{RobotModel, TorqueLimit};
use cosim_common::physics::null_space::NullSpace;
use cosim_controller::kdc::{Kdc, KdcGains};
use cosim_controller::{ControlInput, ControlOutput, ControllerKind, Reconstruction};
use cosim_tests::{random_vec, rng, workspace_file};
use nalgebra::DVector;
use rand::Rng;

fn gains() -> KdcGains {
    KdcGains {
        kp: vec![1000.0, 1000.0],
        kv: vec![10.0, 10.0],
        knull: vec![100.0],
        kappa: 30.0,
        goal: cosim_controller::params::NullGoal::Manipulability,
    }
}

fn paper_cfg() -> RunConfig {
    RunConfig::from_file(&workspace_file("configs/paper.toml")).unwrap()
}

/// Applies τ to the plant dynamics and returns (p̈, q̈_null) with q̈_null = d/dt(Nᵀq̇) = Nᵀq̈ + Ṅᵀq̇.
fn closed_loop(
    model: &RobotModel,
    q: &DVector<f64>,
    qd: &DVector<f64>,
    tau: &DVector<f64>,
) -> ([f64; 2], f64) {
    let mut d = RobotData::new(model);
    let qdd = forward_dynamics(model, &mut d, q, qd, tau).unwrap().clone();
    task_kinematics(model, &mut d, q, qd);
    task_pinv(model, &mut d).unwrap();
    NullSpace::new(model).update(model, &mut d).unwrap();
    let pdd = &d.jac * &qdd + DVector::from_column_slice(d.jdot_qdot.as_slice());
    let qnull_dd = d.null.column(0).dot(&qdd) + d.null_dot.column(0).dot(qd);
    ([pdd[0], pdd[1]], qnull_dd)
}

fn well_conditioned(model: &RobotModel, q: &DVector<f64>) -> bool {
    let mut d = RobotData::new(model);
    task_kinematics(model, &mut d, q, &DVector::zeros(3));
    cosim_common::physics::dynamics::manipulability(model, &mut d, &DVector::zeros(3))
        .unwrap_or(0.0)
        > 0.02
}

/// Eqs. 6–7: with no limits, p̈ = u_p and q̈_null = u_null at random states and times.
#[test]
fn kdc_decouples_task_and_null_motion() {
    let cfg = paper_cfg();
    for model in [
        RobotModel::paper_3r(),
        RobotModel::planar(
            "g",
            RobotModel::paper_3r().planar_links().unwrap().to_vec(),
            [0.0, -9.81],
            vec![None; 3],
        )
        .unwrap(),
    ] {
        let mut kdc = Kdc::new(&model, gains(), cfg.task.clone()).unwrap();
        let mut out = ControlOutput::new(&model);
        let mut r = rng(20);
        let mut checked = 0;
        while checked < 300 {
            let q = random_vec(&mut r, 3, 3.0);
            if !well_conditioned(&model, &q) {
                continue;
            }
            checked += 1;
            let qd = random_vec(&mut r, 3, 3.0);
            let t = r.random_range(0.0..2.0);
            // Unrelated random states are not a motion: start the null basis afresh.
            kdc.reset();
            kdc.nominal_torque(
                &ControlInput {
                    step: 0,
                    t,
                    q: &q,
                    qd: &qd,
                },
                &mut out,
            )
            .unwrap();
            let (pdd, qndd) = closed_loop(&model, &q, &qd, &out.tau_raw);
            let scale = 1.0 + kdc.u_p[0].abs().max(kdc.u_p[1].abs()) + kdc.u_null[0].abs();
            assert!(
                (pdd[0] - kdc.u_p[0]).abs() < 1e-9 * scale,
                "p̈x {} vs {}",
                pdd[0],
                kdc.u_p[0]
            );
            assert!((pdd[1] - kdc.u_p[1]).abs() < 1e-9 * scale);
            assert!(
                (qndd - kdc.u_null[0]).abs() < 1e-9 * scale,
                "q̈null {qndd} vs {}",
                kdc.u_null[0]
            );
        }
    }
}

/// q̈_null,d in u_null is the exact time derivative of q̇_null,d = κNᵀ∇m along the motion.
#[test]
fn desired_null_acceleration_is_the_derivative_of_the_desired_null_velocity() {
    let model = RobotModel::paper_3r();
    let cfg = paper_cfg();
    let mut kdc = Kdc::new(&model, gains(), cfg.task.clone()).unwrap();
    let mut out = ControlOutput::new(&model);
    let mut r = rng(21);
    let h = 1e-6;
    let mut checked = 0;
    while checked < 100 {
        let q = random_vec(&mut r, 3, 3.0);
        if !well_conditioned(&model, &q) {
            continue;
        }
        checked += 1;
        let qd = random_vec(&mut r, 3, 2.0);
        let mut vnd = |x: &DVector<f64>| {
            kdc.nominal_torque(
                &ControlInput {
                    step: 0,
                    t: 0.5,
                    q: x,
                    qd: &qd,
                },
                &mut out,
            )
            .unwrap();
            out.vnull_d[0]
        };
        let fd = (vnd(&(&q + &qd * h)) - vnd(&(&q - &qd * h))) / (2.0 * h);
        kdc.nominal_torque(
            &ControlInput {
                step: 0,
                t: 0.5,
                q: &q,
                qd: &qd,
            },
            &mut out,
        )
        .unwrap();
        let qn: f64 = kdc.data().null.column(0).dot(&qd);
        // u_null = q̈_null,d + K_null (q̇_null,d − q̇_null)  ⇒  q̈_null,d = u_null − K_null(…)
        let anull_d = kdc.u_null[0] - 100.0 * (out.vnull_d[0] - qn);
        assert!(
            (anull_d - fd).abs() < 1e-6 * (1.0 + fd.abs()),
            "{anull_d} vs {fd}"
        );
    }
}

fn limited(limit: f64, joints: &[usize]) -> RobotModel {
    let base = RobotModel::paper_3r();
    let mut lims = vec![None; 3];
    for &j in joints {
        lims[j] = Some(TorqueLimit {
            lower: -limit,
            upper: limit,
        });
    }
    RobotModel::planar(
        "lim",
        base.planar_links().unwrap().to_vec(),
        [0.0, 0.0],
        lims,
    )
    .unwrap()
}

/// Eq. 16: J M⁻¹ τ* = J M⁻¹ τ, joint 1 stays within its limit, and the closed-loop task
/// acceleration is still u_p.
#[test]
fn reconstruction_keeps_the_task_acceleration_under_saturation() {
    let cfg = paper_cfg();
    let model = limited(20.0, &[0]);
    let mut kdc = Kdc::new(&model, gains(), cfg.task.clone()).unwrap();
    let mut rec = Reconstruction::new(&model);
    let mut out = ControlOutput::new(&model);
    let mut tau_star = DVector::zeros(3);
    let mut r = rng(22);
    let mut saturated = 0;
    while saturated < 200 {
        let q = random_vec(&mut r, 3, 3.0);
        if !well_conditioned(&model, &q) {
            continue;
        }
        let qd = random_vec(&mut r, 3, 3.0);
        kdc.nominal_torque(
            &ControlInput {
                step: 0,
                t: r.random_range(0.0..2.0),
                q: &q,
                qd: &qd,
            },
            &mut out,
        )
        .unwrap();
        let rep = rec
            .reconstruct_torque(&model, kdc.data(), &out.tau_raw, &mut tau_star)
            .unwrap();
        if out.tau_raw[0].abs() <= 20.0 {
            assert_eq!(tau_star, out.tau_raw, "nothing to reconstruct");
            continue;
        }
        saturated += 1;
        assert!(rep.task_held);
        assert_eq!(rep.saturated & 1, 1);
        assert!(
            (tau_star[0].abs() - 20.0).abs() < 1e-12,
            "joint 1 at its bound: {}",
            tau_star[0]
        );
        let d = kdc.data();
        let minv = d.m.clone().try_inverse().unwrap();
        let a = &d.jac * &minv * &out.tau_raw;
        let b = &d.jac * &minv * &tau_star;
        assert!((&a - &b).amax() <= 1e-12 * a.amax().max(1.0), "{a} vs {b}");
        let (pdd, _) = closed_loop(&model, &q, &qd, &tau_star);
        assert!((pdd[0] - kdc.u_p[0]).abs() < 1e-9 * (1.0 + kdc.u_p[0].abs()));
    }
}

/// When τ* pushes an unsaturated joint past its own limit, the active-set pass adds it; with two
/// of three joints fixed the task cannot be held and the result is flagged, finite and within
/// the limits of the fixed joints.
#[test]
fn reconstruction_with_too_few_free_joints_is_flagged_and_finite() {
    let cfg = paper_cfg();
    let model = limited(5.0, &[0, 1]);
    let mut kdc = Kdc::new(&model, gains(), cfg.task.clone()).unwrap();
    let mut rec = Reconstruction::new(&model);
    let mut out = ControlOutput::new(&model);
    let mut tau_star = DVector::zeros(3);
    let mut r = rng(23);
    let mut flagged = 0;
    for _ in 0..500 {
        let q = random_vec(&mut r, 3, 3.0);
        if !well_conditioned(&model, &q) {
            continue;
        }
        let qd = random_vec(&mut r, 3, 3.0);
        kdc.nominal_torque(
            &ControlInput {
                step: 0,
                t: 1.0,
                q: &q,
                qd: &qd,
            },
            &mut out,
        )
        .unwrap();
        let rep = rec
            .reconstruct_torque(&model, kdc.data(), &out.tau_raw, &mut tau_star)
            .unwrap();
        assert!(tau_star.iter().all(|x| x.is_finite()));
        if rep.saturated & 0b11 == 0b11 {
            assert!(!rep.task_held || rep.task_residual < 1e-9);
            flagged += !rep.task_held as usize;
            assert!(tau_star[0].abs() <= 5.0 + 1e-12 && tau_star[1].abs() <= 5.0 + 1e-12);
        }
    }
    assert!(flagged > 10, "{flagged}");
}

#[test]
fn every_builtin_controller_runs_the_paper_start() {
    let cfg = paper_cfg();
    let model = cfg.model().unwrap();
    let q = cfg.initial_q(&model).unwrap();
    let qd = DVector::zeros(3);
    for kind in ControllerKind::ALL {
        let mut c = kind.build(&cfg, &model).unwrap();
        assert_eq!(c.name(), kind.name());
        let mut out = ControlOutput::new(&model);
        c.compute(
            &ControlInput {
                step: 0,
                t: 0.0,
                q: &q,
                qd: &qd,
            },
            &mut out,
        )
        .unwrap();
        assert!(out.tau.iter().all(|x| x.is_finite()));
        assert_eq!(out.p_d[..2], [0.5, 0.0]);
    }
}
