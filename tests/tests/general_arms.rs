//! The control laws on spatial and more redundant arms (the Panda-like 7-DOF arm from
//! `models/panda_like.urdf`, the planar 4R arm from `models/planar_4r.urdf`): the propagated
//! null-space basis of r > 1 is orthonormal, smooth and differentiated consistently; eq. 5
//! decouples task and null motion for position (m = 3) and pose (m = 6) tasks; the torque
//! reconstruction meets its constraint and minimises its objective (eqs. 18–19) when spare
//! redundancy remains, and is flagged when it does not; and a pose task holds the orientation
//! in closed loop. Reference values come from nalgebra (LU, SVD, eigen, pseudo-inverse) and
//! finite differences, not from the code under test.

use cosim_common::formats::urdf::{load, UrdfChain};
use cosim_common::physics::dynamics::{
    forward_dynamics, forward_kinematics, task_kinematics, task_pinv, RobotData,
};
use cosim_common::physics::model::{RobotModel, TaskSpace, TorqueLimit};
use cosim_common::physics::null_space::NullSpace;
use cosim_common::physics::trajectory::{Point3, Trajectory};
use cosim_controller::kdc::{Kdc, KdcGains};
use cosim_controller::params::NullGoal;
use cosim_controller::{ControlInput, ControlOutput, Reconstruction};
use cosim_plant::Plant;
use cosim_tests::{random_vec, rng, workspace_file};
use nalgebra::{DMatrix, DVector, Matrix3, Rotation3, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// The Panda-like arm (base `panda_link0`, tip `panda_hand_tcp`), gravity −z, no torque limits.
fn panda(task: TaskSpace) -> RobotModel {
    load(
        &workspace_file("models/panda_like.urdf"),
        &UrdfChain {
            base: "panda_link0",
            tip: "panda_hand_tcp",
            task,
            gravity: Vector3::new(0.0, 0.0, -9.81),
        },
    )
    .unwrap()
    .without_torque_limits()
}

/// The planar 4R arm in its vertical plane (gravity −y), planar task, no torque limits.
fn planar_4r() -> RobotModel {
    load(
        &workspace_file("models/planar_4r.urdf"),
        &UrdfChain {
            base: "base",
            tip: "tip",
            task: TaskSpace::Planar,
            gravity: Vector3::new(0.0, -9.81, 0.0),
        },
    )
    .unwrap()
    .without_torque_limits()
}

/// The well-inside-the-limits Panda configuration the smooth paths and the closed loop start from.
const PANDA_Q0: [f64; 7] = [0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8];

fn gains(m: usize, r: usize) -> KdcGains {
    KdcGains {
        kp: vec![400.0; m],
        kv: vec![40.0; m],
        knull: vec![20.0; r],
        kappa: 1.0,
        goal: NullGoal::Manipulability,
    }
}

fn hold() -> Trajectory {
    Trajectory::Hold {
        point: Point3([0.4, 0.1, 0.5]),
    }
}

/// The task rows (of the 6-row geometric Jacobian) as a fresh m × n matrix at q.
fn task_jacobian(model: &RobotModel, q: &DVector<f64>) -> DMatrix<f64> {
    let mut d = RobotData::new(model);
    task_kinematics(model, &mut d, q, &DVector::zeros(model.dof()));
    d.jac.clone()
}

/// sqrt(det(J Jᵀ)) by nalgebra's LU.
fn manipulability_of(model: &RobotModel, q: &DVector<f64>) -> f64 {
    let j = task_jacobian(model, q);
    (&j * j.transpose()).determinant().max(0.0).sqrt()
}

/// A random configuration in the central 80 % of every joint's position range.
fn random_q(model: &RobotModel, r: &mut ChaCha8Rng) -> DVector<f64> {
    DVector::from_iterator(
        model.dof(),
        model.joints().iter().map(|j| {
            let [lo, hi] = j.position_limit.unwrap_or([-3.0, 3.0]);
            let pad = 0.1 * (hi - lo);
            r.random_range(lo + pad..=hi - pad)
        }),
    )
}

/// Tip position (first three task rows) and orientation at q, by forward kinematics.
fn tip(model: &RobotModel, q: &DVector<f64>) -> (Vector3<f64>, Matrix3<f64>) {
    let mut d = RobotData::new(model);
    forward_kinematics(model, &mut d, q);
    (d.p, d.tip_rot)
}

/// Largest errors seen along one smooth path.
#[derive(Debug, Default)]
struct NullPathErrors {
    orth: f64,
    jn: f64,
    jn_fd: f64,
    nt_ndot: f64,
    step: f64,
    step_bound: f64,
    fd_total: f64,
    fd_row: f64,
    fd_span: f64,
    min_manip: f64,
}

/// Feeds one tracker the states q(t) = q0 + A sin(ω t + φ), t = 0, h, …, 1 s, and measures the
/// basis against its defining properties and against finite differences.
fn null_along_path(
    model: &RobotModel,
    q0: &[f64],
    amp: &[f64],
    omega: &[f64],
    phase: &[f64],
    h: f64,
) -> NullPathErrors {
    let (n, r) = (model.dof(), model.redundancy());
    assert_ne!(model.task_space(), TaskSpace::Pose, "position rows only");
    let steps = (1.0 / h).round() as usize;
    let mut d = RobotData::new(model);
    let mut tracker = NullSpace::new(model);
    let mut bases = Vec::with_capacity(steps + 1);
    let mut dots = Vec::with_capacity(steps + 1);
    let mut e = NullPathErrors {
        min_manip: f64::INFINITY,
        ..Default::default()
    };
    let mut max_qd = 0.0f64;
    for k in 0..=steps {
        let t = k as f64 * h;
        let q = DVector::from_fn(n, |i, _| q0[i] + amp[i] * (omega[i] * t + phase[i]).sin());
        let qd = DVector::from_fn(n, |i, _| {
            amp[i] * omega[i] * (omega[i] * t + phase[i]).cos()
        });
        max_qd = max_qd.max(qd.norm());
        task_kinematics(model, &mut d, &q, &qd);
        task_pinv(model, &mut d).unwrap();
        tracker.update(model, &mut d).unwrap();
        let nb = d.null.clone();
        e.orth = e
            .orth
            .max((nb.transpose() * &nb - DMatrix::identity(r, r)).amax());
        e.jn = e.jn.max((&d.jac * &nb).amax());
        e.nt_ndot = e.nt_ndot.max((nb.transpose() * &d.null_dot).amax());
        e.min_manip = e.min_manip.min(manipulability_of(model, &q));
        if k % 100 == 0 {
            // J N = 0 without the analytic Jacobian: the tip does not move along N to first
            // order (central difference of the forward kinematics, ε = 1e-6).
            let eps = 1e-6;
            let rows = model.task_space().rows();
            for c in 0..r {
                let (pp, _) = tip(model, &(&q + nb.column(c) * eps));
                let (pm, _) = tip(model, &(&q - nb.column(c) * eps));
                let v = (pp - pm) / (2.0 * eps);
                for &row in rows {
                    e.jn_fd = e.jn_fd.max(v[row].abs());
                }
            }
        }
        bases.push(nb);
        dots.push(d.null_dot.clone());
    }
    assert_eq!(
        tracker.rebuilds(),
        0,
        "{}: the basis was rebuilt",
        model.name()
    );
    let max_ndot = dots.iter().map(|x| x.norm()).fold(0.0, f64::max);
    e.step_bound = 10.0 * h * max_qd;
    for k in 0..steps {
        e.step = e.step.max((&bases[k + 1] - &bases[k]).norm());
    }
    for k in 1..steps {
        let fd = (&bases[k + 1] - &bases[k - 1]) / (2.0 * h);
        let err = &fd - &dots[k];
        // Split the error into its part within the null space (a turning of the basis) and its
        // part in the row space of J (where Ṅ = −J⁺J̇N lives).
        let span = bases[k].transpose() * &err;
        let row = &err - &bases[k] * &span;
        e.fd_total = e.fd_total.max(err.norm() / max_ndot);
        e.fd_row = e.fd_row.max(row.norm() / max_ndot);
        e.fd_span = e.fd_span.max(span.norm() / max_ndot);
    }
    eprintln!(
        "{} (n = {n}, r = {r}, h = {h:e}, {steps} steps): |NᵀN − I| {:.1e}, |JN| {:.1e}, |J N| by FD {:.1e}, |NᵀṄ| {:.1e}, max |N_k+1 − N_k| {:.2e} (bound {:.2e}), central FD vs Ṅ: total {:.2e}, row-space part {:.2e}, in-span part {:.2e} (relative to max |Ṅ| = {max_ndot:.3}), min manipulability {:.3e}",
        model.name(),
        e.orth,
        e.jn,
        e.jn_fd,
        e.nt_ndot,
        e.step,
        e.step_bound,
        e.fd_total,
        e.fd_row,
        e.fd_span,
        e.min_manip
    );
    e
}

/// Along a smooth joint path the propagated basis of an r > 1 null space stays orthonormal and
/// in the null space, moves by O(h) per step (no sign or order jumps), and its stored Ṅ is the
/// derivative of the stored bases.
///
/// The derivative check is also split: the row-space part of the central difference must match
/// Ṅ = −J⁺J̇N, and its in-span part (Ṅ has none, NᵀṄ = 0: the basis must not turn within the
/// null space) must vanish, both to 1e-6 of max |Ṅ| at h = 1e-4. A Gram–Schmidt
/// re-orthonormalisation at every step would fail the second: it turns the basis at O(h)
/// (2e-5 of max |Ṅ| here); the symmetric one of `NullSpace` does not.
#[test]
fn null_basis_is_smooth_and_its_derivative_matches_finite_differences() {
    let h = 1e-4;
    let panda_path = null_along_path(
        &panda(TaskSpace::Position),
        &PANDA_Q0,
        &[0.4, 0.3, 0.4, 0.3, 0.5, 0.3, 0.5],
        &[2.1, 3.3, 2.7, 3.9, 1.9, 4.4, 3.1],
        &[0.1, 0.7, 1.3, 2.0, 2.6, 3.1, 4.0],
        h,
    );
    let planar_path = null_along_path(
        &planar_4r(),
        &[0.3, 0.8, -0.6, 0.9],
        &[0.4, 0.4, 0.5, 0.5],
        &[2.3, 3.1, 3.7, 2.9],
        &[0.2, 1.1, 2.3, 0.5],
        h,
    );
    for (name, e, min_manip) in [
        ("panda", panda_path, 0.05),
        ("planar 4R", planar_path, 0.02),
    ] {
        assert!(
            e.min_manip > min_manip,
            "{name}: path too near a singularity {e:?}"
        );
        assert!(e.orth < 1e-12, "{name}: NᵀN ≠ I {e:?}");
        assert!(e.jn < 1e-12, "{name}: J N ≠ 0 {e:?}");
        assert!(e.jn_fd < 1e-8, "{name}: the tip moves along N {e:?}");
        assert!(
            e.nt_ndot < 1e-12,
            "{name}: Ṅ has a part within the span {e:?}"
        );
        assert!(e.step < e.step_bound, "{name}: the basis jumps {e:?}");
        assert!(e.fd_row < 1e-6, "{name}: row-space part of Ṅ {e:?}");
        assert!(
            e.fd_span < 1e-6,
            "{name}: the basis turns within the null space {e:?}"
        );
        assert!(e.fd_total < 1e-6, "{name}: central difference vs Ṅ {e:?}");
    }
}

/// (ẍ, q̈_null) that τ produces: ẍ = J q̈ + J̇q̇ from a fresh evaluation of the dynamics, and the
/// same ẍ by a central difference (ε = 1e-6 s) of ẋ = J(q) q̇ along the motion (no J̇ used).
fn task_acceleration(
    model: &RobotModel,
    q: &DVector<f64>,
    qd: &DVector<f64>,
    tau: &DVector<f64>,
) -> (DVector<f64>, DVector<f64>, DVector<f64>) {
    let mut d = RobotData::new(model);
    let qdd = forward_dynamics(model, &mut d, q, qd, tau).unwrap().clone();
    task_kinematics(model, &mut d, q, qd);
    let xdd = &d.jac * &qdd + &d.jdot_qdot;
    let eps = 1e-6;
    let xdot_at = |s: f64| {
        let qs = q + qd * s + &qdd * (0.5 * s * s);
        let qds = qd + &qdd * s;
        task_jacobian(model, &qs) * qds
    };
    let xdd_fd = (xdot_at(eps) - xdot_at(-eps)) / (2.0 * eps);
    (xdd, xdd_fd, qdd)
}

/// Eqs. 6–7 on the 7-DOF arm: with no limits, ẍ = u_p in every task row and
/// q̈_null = Nᵀq̈ + Ṅᵀq̇ = u_null, for a position task (m = 3, r = 4) and a pose task (m = 6,
/// r = 1), at random well-conditioned states.
#[test]
fn kdc_decouples_task_and_null_motion_on_the_7dof_arm() {
    for (task, min_manip, seed) in [(TaskSpace::Position, 0.05, 30), (TaskSpace::Pose, 0.01, 31)] {
        let model = panda(task);
        let (m, r) = (model.task_dim(), model.redundancy());
        let r_d = *Rotation3::from_euler_angles(3.0, 0.2, -0.4).matrix();
        let mut kdc = Kdc::new(&model, gains(m, r), hold())
            .unwrap()
            .with_orientation(r_d);
        let mut out = ControlOutput::new(&model);
        let mut rg = rng(seed);
        let (mut checked, mut skipped) = (0, 0);
        let (mut task_err, mut null_err, mut fd_err) = (0.0f64, 0.0f64, 0.0f64);
        while checked < 200 {
            let q = random_q(&model, &mut rg);
            if manipulability_of(&model, &q) < min_manip {
                skipped += 1;
                continue;
            }
            checked += 1;
            let qd = random_vec(&mut rg, 7, 1.0);
            let t = rg.random_range(0.0..2.0);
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
            let (xdd, xdd_fd, qdd) = task_acceleration(&model, &q, &qd, &out.tau_raw);
            let (nb, nd) = (&kdc.data().null, &kdc.data().null_dot);
            let qnull_dd = nb.transpose() * &qdd + nd.transpose() * &qd;
            let scale = 1.0 + kdc.u_p.amax() + kdc.u_null.amax();
            let (et, en, ef) = (
                (&xdd - &kdc.u_p).amax() / scale,
                (&qnull_dd - &kdc.u_null).amax() / scale,
                (&xdd_fd - &kdc.u_p).amax() / scale,
            );
            task_err = task_err.max(et);
            null_err = null_err.max(en);
            fd_err = fd_err.max(ef);
            assert!(et < 1e-8, "{task:?}: ẍ {xdd} vs u_p {}", kdc.u_p);
            assert!(
                en < 1e-8,
                "{task:?}: q̈_null {qnull_dd} vs u_null {}",
                kdc.u_null
            );
            assert!(ef < 1e-6, "{task:?}: FD ẍ {xdd_fd} vs u_p {}", kdc.u_p);
        }
        eprintln!(
            "{task:?} (m = {m}, r = {r}): {checked} states ({skipped} below manipulability {min_manip} skipped), max relative |ẍ − u_p| {task_err:.2e}, by FD {fd_err:.2e}, |q̈_null − u_null| {null_err:.2e}"
        );
    }
}

/// The torque of `tau` with `limited` joints limited to ±|τ_k| / `shrink` (so each violates it).
fn tight_limits(tau: &DVector<f64>, limited: &[usize], shrink: f64) -> Vec<Option<TorqueLimit>> {
    let mut lims = vec![None; tau.len()];
    for &k in limited {
        let b = tau[k].abs() / shrink;
        lims[k] = Some(TorqueLimit {
            lower: -b,
            upper: b,
        });
    }
    lims
}

/// The reconstruction's LSE problem (eqs. 18–19) written out independently of its code: over the
/// extra torque x on the free joints F (τ' = τ̂ + x on F), minimise |P M⁻¹ (τ' − τ)| subject to
/// J M⁻¹ (τ' − τ) = 0, with P = I − J⁺J from nalgebra's pseudo-inverse (|P v| = |Nᵀ v| for every
/// orthonormal basis N of null(J)). Returns (C, d, E, f): C x = d, minimise |E x − f|.
fn lse_problem(
    m_inv: &DMatrix<f64>,
    jac: &DMatrix<f64>,
    free: &[usize],
    tau: &DVector<f64>,
    tau_hat: &DVector<f64>,
) -> (DMatrix<f64>, DVector<f64>, DMatrix<f64>, DVector<f64>) {
    let n = tau.len();
    let proj = DMatrix::identity(n, n) - jac.clone().pseudo_inverse(1e-12).unwrap() * jac;
    let jm = jac * m_inv;
    let pm = &proj * m_inv;
    let cols = |a: &DMatrix<f64>| DMatrix::from_fn(a.nrows(), free.len(), |i, c| a[(i, free[c])]);
    let delta = tau - tau_hat;
    (cols(&jm), &jm * &delta, cols(&pm), &pm * &delta)
}

/// The equality-constrained least-squares solution by its KKT system
/// [EᵀE Cᵀ; C 0] (x; λ) = (Eᵀf; d), solved by full-pivot LU.
fn kkt_solution(
    c: &DMatrix<f64>,
    d: &DVector<f64>,
    e: &DMatrix<f64>,
    f: &DVector<f64>,
) -> DVector<f64> {
    let (m, nx) = c.shape();
    let mut k = DMatrix::zeros(nx + m, nx + m);
    k.view_mut((0, 0), (nx, nx)).copy_from(&(e.transpose() * e));
    k.view_mut((0, nx), (nx, m)).copy_from(&c.transpose());
    k.view_mut((nx, 0), (m, nx)).copy_from(c);
    let mut rhs = DVector::zeros(nx + m);
    rhs.rows_mut(0, nx).copy_from(&(e.transpose() * f));
    rhs.rows_mut(nx, m).copy_from(d);
    let sol = k.full_piv_lu().solve(&rhs).expect("KKT system is regular");
    sol.rows(0, nx).into_owned()
}

/// Eqs. 14–21 on the 7-DOF arm with a position task (n = 7, m = 3): with one and with two joints
/// limited to half their nominal torque (n − s > m) the saturated joints sit at their bounds,
/// J M⁻¹ τ* = J M⁻¹ τ, the closed loop still gives ẍ = u_p, and the null-acceleration change
/// |Nᵀ M̂⁻¹ τ̃ − f| is the minimum of the LSE problem (against the KKT solution and random
/// feasible perturbations). With five of seven joints limited (n − s < m) the task cannot be
/// held: it is flagged, τ* is finite, the five sit at their bounds, and the free torques are the
/// least-squares choice for the task with a positive residual.
#[test]
fn reconstruction_with_spare_redundancy_meets_the_constraint_and_minimises_the_objective() {
    let model = panda(TaskSpace::Position);
    let (n, m, r) = (7, 3, 4);
    assert_eq!(
        (model.dof(), model.task_dim(), model.redundancy()),
        (n, m, r)
    );
    let mut kdc = Kdc::new(&model, gains(m, r), hold()).unwrap();
    let mut rec = Reconstruction::new(&model);
    let mut out = ControlOutput::new(&model);
    let mut tau_star = DVector::zeros(n);
    let mut rg = rng(32);
    let mut worst = [0.0f64; 7];
    let mut states = 0;
    while states < 30 {
        let q = random_q(&model, &mut rg);
        if manipulability_of(&model, &q) < 0.05 {
            continue;
        }
        let qd = random_vec(&mut rg, n, 1.0);
        kdc.reset();
        kdc.nominal_torque(
            &ControlInput {
                step: 0,
                t: rg.random_range(0.0..2.0),
                q: &q,
                qd: &qd,
            },
            &mut out,
        )
        .unwrap();
        let tau = out.tau_raw.clone();
        let five = [0, 1, 2, 3, 5];
        if five.iter().any(|&k| tau[k].abs() < 0.5) {
            continue;
        }
        states += 1;
        let (mass, jac) = (kdc.data().m.clone(), kdc.data().jac.clone());
        let m_inv = mass.clone().full_piv_lu().try_inverse().unwrap();
        for limited in [&[1usize][..], &[1, 3][..], &five[..]] {
            let lim_model = model
                .with_torque_limits(tight_limits(&tau, limited, 2.0))
                .unwrap();
            let rep = rec
                .reconstruct_torque(&lim_model, kdc.data(), &tau, &mut tau_star)
                .unwrap();
            let mask = limited.iter().fold(0u32, |a, &k| a | 1 << k);
            let mut tau_hat = tau.clone();
            for &k in limited {
                tau_hat[k] = tau[k] / 2.0;
            }
            assert!(tau_star.iter().all(|x| x.is_finite()), "{tau_star}");
            assert_eq!(rep.saturated, mask, "{limited:?}: {rep:?}");
            for &k in limited {
                assert!(
                    (tau_star[k] - tau_hat[k]).abs() <= 1e-12 * tau_hat[k].abs(),
                    "joint {} not at its bound: {} vs {}",
                    k + 1,
                    tau_star[k],
                    tau_hat[k]
                );
            }
            let free: Vec<usize> = (0..n).filter(|k| !limited.contains(k)).collect();
            let x = DVector::from_iterator(free.len(), free.iter().map(|&k| tau_star[k] - tau[k]));
            let (c, d, e, f) = lse_problem(&m_inv, &jac, &free, &tau, &tau_hat);
            let a_nom = &jac * &m_inv * &tau;
            let a_rec = &jac * &m_inv * &tau_star;
            let task_change = (&a_rec - &a_nom).norm();
            if free.len() > m {
                assert!(rep.task_held, "{limited:?}: {rep:?}");
                let rel = task_change / a_nom.norm();
                worst[0] = worst[0].max(rel);
                assert!(
                    rel < 1e-9,
                    "{limited:?}: J M⁻¹ τ* {a_rec} vs J M⁻¹ τ {a_nom}"
                );
                let (xdd, _, _) = task_acceleration(&model, &q, &qd, &tau_star);
                let rel = (&xdd - &kdc.u_p).amax() / (1.0 + kdc.u_p.amax());
                worst[1] = worst[1].max(rel);
                assert!(rel < 1e-8, "{limited:?}: ẍ {xdd} vs u_p {}", kdc.u_p);
                // The objective, its KKT optimum, and the reported null residual.
                let objective = |x: &DVector<f64>| (&e * x - &f).norm();
                let x_kkt = kkt_solution(&c, &d, &e, &f);
                let (obj, obj_kkt) = (objective(&x), objective(&x_kkt));
                let rel = (&x - &x_kkt).norm() / x_kkt.norm();
                worst[2] = worst[2].max(rel);
                assert!(rel < 1e-9, "{limited:?}: τ̃ {x} vs KKT {x_kkt}");
                let rel = (obj - obj_kkt) / obj_kkt;
                worst[3] = worst[3].max(rel);
                assert!(rel < 1e-9, "{limited:?}: objective {obj} vs KKT {obj_kkt}");
                let rel = (rep.null_residual - obj).abs() / obj;
                worst[4] = worst[4].max(rel);
                assert!(
                    rel < 1e-9,
                    "{limited:?}: null residual {} vs {obj}",
                    rep.null_residual
                );
                // No feasible move x + Z y lowers it (Z: the null space of C).
                let z = DMatrix::identity(free.len(), free.len())
                    - c.clone().pseudo_inverse(1e-12).unwrap() * &c;
                for _ in 0..50 {
                    let y = random_vec(&mut rg, free.len(), 1.0);
                    let dir = &z * y;
                    let dir = &dir * (x.norm() / dir.norm());
                    for s in [1e-4, 1e-2, 1.0] {
                        let moved = objective(&(&x + &dir * s));
                        assert!(
                            moved >= obj * (1.0 - 1e-12),
                            "{limited:?}: a feasible step of {s} lowers the objective {obj} to {moved}"
                        );
                    }
                }
            } else {
                assert!(!rep.task_held, "{limited:?}: {rep:?}");
                assert!(rep.task_residual > 0.0, "{rep:?}");
                // Least squares for the task: Cᵀ (C x − d) = 0, and the reported residual is
                // |J M⁻¹ (τ* − τ)|.
                let grad = c.transpose() * (&c * &x - &d);
                let rel = grad.norm() / (c.norm() * d.norm());
                worst[5] = worst[5].max(rel);
                assert!(rel < 1e-9, "{limited:?}: not least squares {grad}");
                let x_ls = c.clone().svd(true, true).solve(&d, 1e-12).unwrap();
                assert!((&x - &x_ls).norm() < 1e-7 * x_ls.norm(), "{x} vs {x_ls}");
                let rel = (rep.task_residual - task_change).abs() / task_change;
                worst[6] = worst[6].max(rel);
                assert!(
                    rel < 1e-9 && task_change > 1e-6 * a_nom.norm(),
                    "{limited:?}: residual {} vs {task_change}",
                    rep.task_residual
                );
            }
        }
    }
    eprintln!(
        "reconstruction ({states} states, s = 1, 2, 5): relative |J M⁻¹ (τ* − τ)| {:.2e}, |ẍ − u_p| {:.2e}, |τ̃ − τ̃_KKT| {:.2e}, objective above KKT {:.2e}, null residual vs objective {:.2e}; s = 5: task normal equations {:.2e}, residual vs |J M⁻¹ (τ* − τ)| {:.2e}",
        worst[0], worst[1], worst[2], worst[3], worst[4], worst[5], worst[6]
    );
}

/// A pose task (m = 6, r = 1) in closed loop with the plant's integrator: started 0.01 rad off
/// on joint 4, the arm returns to the held point and orientation. The position error follows the
/// critically damped response e(t) = e₀ (1 + 20 t) e^(−20 t) of K_p = 400, K_v = 40 (to the
/// zero-order-hold error), and the orientation error angle (from nalgebra, R_d Rᵀ) decays below
/// 1e-3 rad within 0.5 s.
#[test]
fn pose_task_holds_orientation() {
    let model = panda(TaskSpace::Pose);
    let q0 = DVector::from_column_slice(&PANDA_Q0);
    let (p0, r0) = tip(&model, &q0);
    let traj = Trajectory::Hold {
        point: Point3([p0.x, p0.y, p0.z]),
    };
    let mut kdc = Kdc::new(&model, gains(6, 1), traj)
        .unwrap()
        .with_orientation(r0);
    let mut start = q0.clone();
    start[3] += 0.01;
    let mut plant = Plant::new(model.clone(), start, DVector::zeros(7), 1_000_000, 1);
    let mut out = ControlOutput::new(&model);
    let angle = |r: &Matrix3<f64>| Rotation3::from_matrix_unchecked(r0 * r.transpose()).angle();
    let (p_start, r_start) = tip(&model, plant.q());
    let (e0, a0) = (p_start - p0, angle(&r_start));
    assert!(e0.norm() > 1e-3 && a0 > 5e-3, "the start is off: {e0} {a0}");
    kdc.reset();
    let mut worst_shape = 0.0f64;
    let (mut pos_err, mut ang_err) = (e0.norm(), a0);
    for k in 0..500u64 {
        kdc.nominal_torque(
            &ControlInput {
                step: k,
                t: plant.time(),
                q: plant.q(),
                qd: plant.qd(),
            },
            &mut out,
        )
        .unwrap();
        plant.advance(out.tau_raw.as_slice()).unwrap();
        let t = plant.time();
        let (p, rot) = tip(&model, plant.q());
        let expected = e0 * ((1.0 + 20.0 * t) * (-20.0 * t).exp());
        worst_shape = worst_shape.max((p - p0 - expected).norm() / e0.norm());
        (pos_err, ang_err) = ((p - p0).norm(), angle(&rot));
        if k == 99 {
            // 0.1 s: (1 + 2) e^−2 ≈ 0.41 of the start.
            assert!(
                pos_err < 0.5 * e0.norm() && ang_err < 0.5 * a0,
                "{pos_err} {ang_err}"
            );
        }
    }
    eprintln!(
        "pose hold: position error {:.2e} m → {pos_err:.2e} m, orientation error {a0:.2e} rad → {ang_err:.2e} rad in 0.5 s; largest deviation from the critically damped response {worst_shape:.2e} of |e₀|",
        e0.norm()
    );
    assert!(
        ang_err < 1e-3 && ang_err < 1e-2 * a0,
        "orientation error {ang_err}"
    );
    assert!(pos_err < 1e-2 * e0.norm(), "position error {pos_err}");
    assert!(worst_shape < 0.05, "response shape {worst_shape}");
}
