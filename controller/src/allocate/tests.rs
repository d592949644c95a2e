//! Tests every allocator must pass, run for each [`AllocatorKind`] as the controllers build
//! it, and the properties that single out each one; the QP's result is checked against its
//! own KKT conditions.

use super::qp::{solve, Qp};
use super::*;
use cosim_common::formats::urdf::{load, UrdfChain};
use cosim_common::physics::dynamics::{
    crba_from_kinematics, nonlinear_effects_from_kinematics, task_kinematics,
};
use cosim_common::physics::model::{TaskSpace, TorqueLimit};
use cosim_common::physics::null_space::NullSpace;
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn panda() -> RobotModel {
    load(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/panda_like.urdf"),
        &UrdfChain {
            base: "panda_link0",
            tip: "panda_hand_tcp",
            task: TaskSpace::Position,
            gravity: Vector3::new(0.0, 0.0, -9.81),
        },
    )
    .unwrap()
}

/// A random state of `model` with M, h, J, J̇q̇ and N in its data, a random nominal torque
/// and limits at a random fraction of it on some joints (so that some, or all, saturate).
struct Case {
    model: RobotModel,
    data: RobotData,
    tau_kdc: DVector<f64>,
}

fn case(base: &RobotModel, rng: &mut ChaCha8Rng) -> Case {
    let n = base.dof();
    let q = DVector::from_fn(n, |_, _| rng.random_range(-1.5..1.5));
    let qd = DVector::from_fn(n, |_, _| rng.random_range(-1.0..1.0));
    let tau_kdc: DVector<f64> = DVector::from_fn(n, |_, _| rng.random_range(-80.0..80.0));
    let limits = (0..n)
        .map(|k| {
            (rng.random_bool(0.6)).then(|| {
                let hi = tau_kdc[k].abs() * rng.random_range(0.2..1.3) + 0.5;
                let lo = -tau_kdc[k].abs() * rng.random_range(0.2..1.3) - 0.5;
                TorqueLimit {
                    lower: lo,
                    upper: hi,
                }
            })
        })
        .collect();
    let model = base.with_torque_limits(limits).unwrap();
    let mut data = RobotData::new(&model);
    task_kinematics(&model, &mut data, &q, &qd);
    crba_from_kinematics(&model, &mut data);
    nonlinear_effects_from_kinematics(&model, &mut data, &qd);
    NullSpace::new(&model).update(&model, &mut data).unwrap();
    Case {
        model,
        data,
        tau_kdc,
    }
}

fn models() -> [RobotModel; 2] {
    [RobotModel::paper_3r(), panda()]
}

/// |J M⁻¹ (τ − τ_kdc)| relative to |J M⁻¹ τ_kdc|-ish scale, and the null degradation.
fn residuals(c: &Case, tau: &DVector<f64>) -> (f64, f64) {
    let mut a = Allocation::untouched();
    measure(&c.data, &c.tau_kdc, tau, &mut a).unwrap();
    (a.task_residual, a.null_degradation)
}

/// The same case with every limit wide enough for τ_kdc.
fn within_limits(c: &Case) -> Case {
    let limits = (0..c.model.dof())
        .map(|k| {
            c.model.torque_limits()[k].map(|_| TorqueLimit {
                lower: -2.0 * c.tau_kdc[k].abs() - 1.0,
                upper: 2.0 * c.tau_kdc[k].abs() + 1.0,
            })
        })
        .collect();
    Case {
        model: c.model.with_torque_limits(limits).unwrap(),
        data: c.data.clone(),
        tau_kdc: c.tau_kdc.clone(),
    }
}

fn bits(v: &DVector<f64>) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn every_allocator_returns_a_finite_torque_and_s_in_0_1_and_all_but_clip_stay_within_the_limits() {
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    for base in models() {
        for kind in AllocatorKind::ALL {
            let mut alloc = kind.build(&base);
            let mut outside = 0;
            for _ in 0..300 {
                let c = case(&base, &mut rng);
                let mut tau = DVector::zeros(base.dof());
                let a = alloc
                    .allocate(&c.model, &c.data, &c.tau_kdc, &mut tau)
                    .unwrap();
                let violations = c.model.limit_violations(tau.as_slice());
                if kind.within_limits() {
                    assert_eq!(
                        violations,
                        0,
                        "{} on {}: {tau} outside the limits",
                        kind.name(),
                        base.name()
                    );
                }
                outside += usize::from(violations != 0);
                assert!(tau.iter().all(|x| x.is_finite()));
                assert!((0.0..=1.0).contains(&a.task_scale), "{}", a.task_scale);
            }
            // The cases do saturate: `clip`, which leaves the limits to the plant, leaves them.
            if !kind.within_limits() {
                assert!(
                    outside > 200,
                    "{}: only {outside} cases outside",
                    kind.name()
                );
            }
        }
    }
}

#[test]
fn every_allocator_flags_exactly_the_joints_at_a_limit_or_for_clip_past_one() {
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    for base in models() {
        for kind in AllocatorKind::ALL {
            let mut alloc = kind.build(&base);
            for _ in 0..300 {
                let c = case(&base, &mut rng);
                let mut tau = DVector::zeros(base.dof());
                let a = alloc
                    .allocate(&c.model, &c.data, &c.tau_kdc, &mut tau)
                    .unwrap();
                let want = if kind.within_limits() {
                    c.model.at_limit(tau.as_slice())
                } else {
                    c.model.limit_violations(tau.as_slice())
                };
                assert_eq!(
                    a.saturated,
                    want,
                    "{} on {}: flagged {:b}, τ {tau}",
                    kind.name(),
                    base.name(),
                    a.saturated
                );
            }
        }
    }
}

#[test]
fn every_allocator_reports_the_task_residual_and_null_degradation_that_measure_computes() {
    let mut rng = ChaCha8Rng::seed_from_u64(14);
    let mut worst = 0.0f64;
    for base in models() {
        for kind in AllocatorKind::ALL {
            let mut alloc = kind.build(&base);
            for _ in 0..300 {
                let c = case(&base, &mut rng);
                let mut tau = DVector::zeros(base.dof());
                let a = alloc
                    .allocate(&c.model, &c.data, &c.tau_kdc, &mut tau)
                    .unwrap();
                let (t, nd) = residuals(&c, &tau);
                // Relative to the task and null accelerations the nominal torque commands.
                let (ts, ns) = residuals(&c, &DVector::zeros(base.dof()));
                let (dt, dn) = (
                    (a.task_residual - t).abs() / ts.max(1.0),
                    (a.null_degradation - nd).abs() / ns.max(1.0),
                );
                worst = worst.max(dt).max(dn);
                assert!(
                    dt <= 1e-9 && dn <= 1e-9,
                    "{} on {}: reported ({}, {}), measured ({t}, {nd})",
                    kind.name(),
                    base.name(),
                    a.task_residual,
                    a.null_degradation
                );
            }
        }
    }
    eprintln!("largest relative difference to the measure: {worst:e}");
}

#[test]
fn every_allocator_returns_the_nominal_torque_bit_for_bit_and_reports_nothing_done_within_the_limits(
) {
    let mut rng = ChaCha8Rng::seed_from_u64(15);
    for base in models() {
        for kind in AllocatorKind::ALL {
            let mut alloc = kind.build(&base);
            for _ in 0..100 {
                let c = within_limits(&case(&base, &mut rng));
                assert_eq!(c.model.limit_violations(c.tau_kdc.as_slice()), 0);
                let mut tau = DVector::zeros(base.dof());
                let a = alloc
                    .allocate(&c.model, &c.data, &c.tau_kdc, &mut tau)
                    .unwrap();
                assert_eq!(bits(&tau), bits(&c.tau_kdc), "{}", kind.name());
                assert_eq!(a, Allocation::untouched(), "{}", kind.name());
            }
        }
    }
}

#[test]
fn every_allocator_gives_the_same_bits_for_the_same_input_whatever_it_allocated_before() {
    let mut rng = ChaCha8Rng::seed_from_u64(16);
    for base in models() {
        let n = base.dof();
        let cases: Vec<Case> = (0..60).map(|_| case(&base, &mut rng)).collect();
        for kind in AllocatorKind::ALL {
            let mut used = kind.build(&base);
            for c in cases.iter().rev() {
                used.allocate(&c.model, &c.data, &c.tau_kdc, &mut DVector::zeros(n))
                    .unwrap();
            }
            for c in &cases {
                let (mut a, mut b) = (DVector::zeros(n), DVector::zeros(n));
                let ra = used
                    .allocate(&c.model, &c.data, &c.tau_kdc, &mut a)
                    .unwrap();
                let rb = kind
                    .build(&base)
                    .allocate(&c.model, &c.data, &c.tau_kdc, &mut b)
                    .unwrap();
                assert_eq!(bits(&a), bits(&b), "{} on {}", kind.name(), base.name());
                assert_eq!(ra, rb, "{} on {}", kind.name(), base.name());
            }
        }
    }
}

#[test]
fn sns_equals_the_reconstruction_bit_for_bit_where_the_one_shot_result_is_within_the_limits() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut compared = 0;
    for base in models() {
        let (mut sns, mut rec) = (sns::Sns::new(&base), Reconstruction::new(&base));
        for _ in 0..400 {
            let c = case(&base, &mut rng);
            let n = base.dof();
            let (mut a, mut b) = (DVector::zeros(n), DVector::zeros(n));
            let r = rec
                .reconstruct_torque(&c.model, &c.data, &c.tau_kdc, &mut b)
                .unwrap();
            if r.passes > 1 || !r.task_held || c.model.limit_violations(b.as_slice()) != 0 {
                continue;
            }
            let s = sns.allocate(&c.model, &c.data, &c.tau_kdc, &mut a).unwrap();
            assert_eq!(s.task_scale, 1.0);
            assert!(s.task_held);
            assert_eq!(
                a.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                b.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
            );
            compared += 1;
        }
    }
    assert!(compared > 100, "only {compared} one-shot cases");
}

/// Feasible: the QP meets the task identity (its first program is solved).
fn qp_feasible(c: &Case) -> Option<(DVector<f64>, f64)> {
    let mut qp = Qp::new(&c.model);
    let mut tau = DVector::zeros(c.model.dof());
    let a = qp
        .allocate(&c.model, &c.data, &c.tau_kdc, &mut tau)
        .unwrap();
    let (t, nd) = residuals(c, &tau);
    let scale = residuals(c, &DVector::zeros(c.model.dof())).0.max(1.0);
    (a.task_held && t <= 1e-7 * scale).then_some((tau, nd))
}

#[test]
fn where_the_task_is_feasible_sns_mostly_holds_it_to_1e_9_with_s_1_and_often_at_the_qps_null_optimum(
) {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let (mut feasible, mut held, mut excess, mut least_s) = (0, 0, Vec::new(), 1.0f64);
    let mut searched = 0;
    for base in models() {
        let mut sns = sns::Sns::new(&base);
        for _ in 0..400 {
            let c = case(&base, &mut rng);
            if c.model.limit_violations(c.tau_kdc.as_slice()) == 0 {
                continue;
            }
            let Some((_, qp_null)) = qp_feasible(&c) else {
                continue;
            };
            feasible += 1;
            let mut tau = DVector::zeros(base.dof());
            let a = sns
                .allocate(&c.model, &c.data, &c.tau_kdc, &mut tau)
                .unwrap();
            if a.task_scale < 1.0 {
                least_s = least_s.min(a.task_scale);
                continue;
            }
            held += 1;
            // Beyond the one-shot reconstruction: SNS searched its saturated sets.
            let mut one_shot = DVector::zeros(base.dof());
            let r = Reconstruction::new(&base)
                .reconstruct_torque(&c.model, &c.data, &c.tau_kdc, &mut one_shot)
                .unwrap();
            if r.passes > 1 || !r.task_held || c.model.limit_violations(one_shot.as_slice()) != 0 {
                searched += 1;
            }
            let (t, nd) = residuals(&c, &tau);
            let scale = residuals(&c, &DVector::zeros(base.dof())).0.max(1.0);
            assert!(a.task_held);
            assert!(t <= 1e-9 * scale, "{}: task residual {t:e}", base.name());
            // The QP is the optimum: SNS cannot beat it by more than the QP's tolerance
            // (relative to the null acceleration the nominal torque commands).
            let null_scale = residuals(&c, &DVector::zeros(base.dof())).1.max(1e-9);
            assert!(nd >= qp_null - 1e-7 * null_scale, "{nd} < QP {qp_null}");
            excess.push((nd - qp_null) / null_scale);
        }
    }
    excess.sort_by(f64::total_cmp);
    let at_optimum = excess.iter().filter(|&&e| e <= 1e-9).count();
    eprintln!(
        "SNS on {feasible} feasible saturated states: s = 1 in {held}, least s {least_s}; \
         {searched} of them beyond the one-shot reconstruction; at the QP's null optimum \
         (1e-9) in {at_optimum}; excess p90 {:e}, max {:e}",
        excess[excess.len() * 9 / 10],
        excess[excess.len() - 1]
    );
    assert!(feasible > 300, "only {feasible} feasible saturated cases");
    assert!(
        searched > 50,
        "only {searched} cases beyond the one-shot reconstruction"
    );
    // docs/allocation.md: measured 446 of 447, the other at s = 0.72.
    assert!(
        held * 100 >= feasible * 99,
        "s = 1 in only {held} of {feasible}"
    );
    assert!(least_s >= 0.5, "a feasible task scaled to {least_s}");
    assert!(
        at_optimum * 2 >= held,
        "at the optimum in only {at_optimum} of {held}"
    );
}

/// Stationarity, primal feasibility, cone membership and complementarity of a solution, each
/// to 1e-8 (relative to the problem's scale).
fn check_kkt(p: &super::qp::QpProblem, s: &super::qp::QpSolution) {
    let x = DVector::from_column_slice(&s.x);
    let z = DVector::from_column_slice(&s.z);
    let sl = DVector::from_column_slice(&s.s);
    let b = DVector::from_column_slice(&p.b);
    let scale = |v: f64| 1.0 + v.abs();
    // Stationarity: P x + Aᵀ z = 0 (q = 0).
    let stat = &p.p * &x + p.a.transpose() * &z;
    let norm = (p.p.abs().max() * x.amax()).max(p.a.abs().max() * z.amax());
    assert!(
        stat.amax() <= 1e-8 * scale(norm),
        "stationarity {:e}",
        stat.amax()
    );
    // Primal feasibility: A x + s = b, s = 0 on the task rows, s ≥ 0 on the bounds.
    let prim = &p.a * &x + &sl - &b;
    assert!(
        prim.amax() <= 1e-8 * scale(b.amax()),
        "primal {:e}",
        prim.amax()
    );
    for i in 0..p.equalities {
        assert!(sl[i].abs() <= 1e-12, "zero cone slack {}", sl[i]);
    }
    for i in p.equalities..p.b.len() {
        assert!(
            sl[i] >= -1e-12 && z[i] >= -1e-12,
            "cone: s {} z {}",
            sl[i],
            z[i]
        );
        // Complementarity.
        assert!(
            (sl[i] * z[i]).abs() <= 1e-8 * scale(z.amax()),
            "s·z {:e}",
            sl[i] * z[i]
        );
    }
}

#[test]
fn the_qp_solution_satisfies_its_kkt_conditions_to_1e_8() {
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let (mut solved, mut identity, mut first_stage, mut second_stage) = (0, 0, 0, 0);
    for base in models() {
        let mut qp = Qp::new(&base);
        for _ in 0..200 {
            let c = case(&base, &mut rng);
            if c.model.limit_violations(c.tau_kdc.as_slice()) == 0 {
                continue;
            }
            // The identity program where it is feasible; otherwise the task-first stage, and
            // the identity program at the task change that stage reached.
            let zero = vec![0.0; base.task_dim()];
            let hard = qp
                .problem(&c.model, &c.data, &c.tau_kdc, Some(&zero))
                .unwrap();
            let (p, s) = match solve(&hard) {
                Some(s) => {
                    identity += 1;
                    (hard, s)
                }
                None => {
                    first_stage += 1;
                    let first = qp.problem(&c.model, &c.data, &c.tau_kdc, None).unwrap();
                    let s =
                        solve(&first).unwrap_or_else(|| panic!("{}: no first stage", base.name()));
                    check_kkt(&first, &s);
                    let x = DVector::from_column_slice(&s.x);
                    let mut m_inv = c.data.m.clone();
                    assert!(m_inv.try_inverse_mut());
                    let reached: Vec<f64> = (&c.data.jac * (m_inv * x)).iter().copied().collect();
                    let second = qp
                        .problem(&c.model, &c.data, &c.tau_kdc, Some(&reached))
                        .unwrap();
                    match solve(&second) {
                        Some(s2) => {
                            second_stage += 1;
                            (second, s2)
                        }
                        None => (first, s),
                    }
                }
            };
            check_kkt(&p, &s);
            solved += 1;
        }
    }
    eprintln!(
        "QP: {solved} solved, {identity} with the identity, {first_stage} infeasible of which \
         {second_stage} through the second program"
    );
    assert!(
        solved > 50 && identity > 20,
        "only {solved}, {identity} with the identity"
    );
    // Both programs of an infeasible identity are exercised, and the second one succeeds.
    assert!(
        first_stage > 10 && second_stage * 10 >= first_stage * 9,
        "{first_stage} {second_stage}"
    );
}

#[test]
fn clip_sends_the_nominal_torque_unchanged_and_reports_nothing_lost() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    for base in models() {
        let mut clip = AllocatorKind::Clip.build(&base);
        for _ in 0..100 {
            let c = case(&base, &mut rng);
            let mut tau = DVector::zeros(base.dof());
            let a = clip
                .allocate(&c.model, &c.data, &c.tau_kdc, &mut tau)
                .unwrap();
            assert_eq!(bits(&tau), bits(&c.tau_kdc));
            assert_eq!(
                a,
                Allocation {
                    saturated: c.model.limit_violations(c.tau_kdc.as_slice()),
                    ..Allocation::untouched()
                }
            );
        }
    }
}

#[test]
fn reconstruct_as_an_allocator_is_the_papers_reconstruction_bit_for_bit_with_its_report() {
    let mut rng = ChaCha8Rng::seed_from_u64(22);
    let (mut passes, mut not_held) = (0, 0);
    for base in models() {
        let mut rec = Reconstruction::new(&base);
        let mut alloc = AllocatorKind::Reconstruct.build(&base);
        for _ in 0..100 {
            let c = case(&base, &mut rng);
            let n = base.dof();
            let (mut tau, mut direct) = (DVector::zeros(n), DVector::zeros(n));
            let a = alloc
                .allocate(&c.model, &c.data, &c.tau_kdc, &mut tau)
                .unwrap();
            let r = rec
                .reconstruct_torque(&c.model, &c.data, &c.tau_kdc, &mut direct)
                .unwrap();
            assert_eq!(bits(&tau), bits(&direct));
            assert_eq!(
                a,
                Allocation {
                    saturated: r.saturated,
                    iterations: r.passes,
                    task_scale: 1.0,
                    task_held: r.task_held,
                    task_residual: r.task_residual,
                    null_degradation: r.null_residual,
                }
            );
            passes += usize::from(r.passes > 1);
            not_held += usize::from(!r.task_held);
        }
    }
    // Both the extension's further passes and the least-squares fallback are among the cases.
    assert!(passes > 10 && not_held > 10, "{passes} {not_held}");
}
