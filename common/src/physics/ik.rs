//! Inverse kinematics used to choose initial configurations.

use nalgebra::DVector;

use crate::physics::dynamics::{
    forward_kinematics, manipulability, rotation_log, task_kinematics, task_pinv, RobotData,
};
use crate::physics::model::{RobotModel, TaskSpace};

/// Why no configuration was found.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IkError {
    /// The rule is implemented for 3-joint planar arms only.
    #[error("the closed-form maximum-manipulability start is available for planar 3R chains only (this arm has {0} joints); give initial.seed to search from it")]
    Unsupported(usize),
    /// The Newton iteration did not reach the point.
    #[error("inverse kinematics from the seed did not converge to ({0}, {1}, {2}): {3}")]
    NoConvergence(f64, f64, f64, String),
    /// No configuration of the chosen branch reaches the point.
    #[error("point ({0}, {1}) is out of reach of the arm")]
    Unreachable(f64, f64),
}

/// Elbow branch of the first two links of a 3R arm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Elbow {
    /// q2 ≥ 0 ("elbow down" for the paper's start point: the elbow lies below the base–wrist line).
    Down,
    /// q2 ≤ 0.
    Up,
}

/// The link lengths of a planar 3R chain in the x-y plane: revolute joints about +z whose
/// frames are not rotated and sit along the previous link's x axis (joint 1 at the origin),
/// the tip along the last link's x axis — the shape of [`RobotModel::planar`] and of
/// `models/paper_3r.urdf`. `None` for any other chain.
pub fn planar_lengths(model: &RobotModel) -> Option<[f64; 3]> {
    use nalgebra::{Matrix3, Vector3};
    let j = model.joints();
    if j.len() != 3 || model.task_space() != TaskSpace::Planar {
        return None;
    }
    let along_x = |v: &Vector3<f64>| v.y == 0.0 && v.z == 0.0;
    let joints_ok = j.iter().enumerate().all(|(i, j)| {
        j.kind == crate::physics::model::JointKind::Revolute
            && j.axis == Vector3::z()
            && j.rotation == Matrix3::identity()
            && along_x(&j.translation)
            && (i > 0 || j.translation.x == 0.0)
    });
    let tip = model.tip_translation();
    if !(joints_ok && along_x(tip)) {
        return None;
    }
    Some([j[1].translation.x, j[2].translation.x, tip.x])
}

/// The configuration of a planar 3R arm that puts the tip at `p` and maximises the
/// manipulability m(q) = sqrt(det(J Jᵀ)) over the one-dimensional self-motion manifold, on the
/// chosen elbow branch.
///
/// The manifold is parametrised by the absolute angle φ of the last link: the wrist is at
/// p − l₃(cos φ, sin φ) and the first two joints follow from the two-link closed form. m is
/// sampled on 3600 values of φ and the best sample refined by golden-section search to 1e-14
/// rad, so Nᵀ∇m = 0 at the result up to that precision.
pub fn max_manipulability_3r(
    model: &RobotModel,
    p: [f64; 2],
    elbow: Elbow,
) -> Result<DVector<f64>, IkError> {
    let Some([l1, l2, l3]) = planar_lengths(model) else {
        return Err(IkError::Unsupported(model.dof()));
    };
    let mut data = RobotData::new(model);
    let zero = DVector::zeros(3);
    let config = |phi: f64| -> Option<DVector<f64>> {
        let (wx, wy) = (p[0] - l3 * phi.cos(), p[1] - l3 * phi.sin());
        let c2 = (wx * wx + wy * wy - l1 * l1 - l2 * l2) / (2.0 * l1 * l2);
        if !(-1.0..=1.0).contains(&c2) {
            return None;
        }
        let q2 = match elbow {
            Elbow::Down => c2.acos(),
            Elbow::Up => -c2.acos(),
        };
        let q1 = wy.atan2(wx) - (l2 * q2.sin()).atan2(l1 + l2 * q2.cos());
        let q3 = phi - q1 - q2;
        Some(DVector::from_vec(vec![q1, q2, q3]))
    };
    let mut score = |phi: f64| -> f64 {
        match config(phi) {
            Some(q) => {
                task_kinematics(model, &mut data, &q, &zero);
                manipulability(model, &mut data, &zero).unwrap_or(0.0)
            }
            None => -1.0,
        }
    };
    let samples = 3600;
    let step = std::f64::consts::TAU / samples as f64;
    let (mut best, mut best_val) = (0.0, -1.0);
    for k in 0..samples {
        let phi = -std::f64::consts::PI + k as f64 * step;
        let v = score(phi);
        if v > best_val {
            best_val = v;
            best = phi;
        }
    }
    if best_val <= 0.0 {
        return Err(IkError::Unreachable(p[0], p[1]));
    }
    // Golden-section refinement on [best − step, best + step].
    let g = (5f64.sqrt() - 1.0) / 2.0;
    let (mut a, mut b) = (best - step, best + step);
    let (mut c, mut d) = (b - g * (b - a), a + g * (b - a));
    let (mut fc, mut fd) = (score(c), score(d));
    while b - a > 1e-14 {
        if fc > fd {
            b = d;
            d = c;
            fd = fc;
            c = b - g * (b - a);
            fc = score(c);
        } else {
            a = c;
            c = d;
            fc = fd;
            d = a + g * (b - a);
            fd = score(d);
        }
    }
    let mut q = config(0.5 * (a + b)).ok_or(IkError::Unreachable(p[0], p[1]))?;
    // Wrap every joint into (−π, π].
    for x in q.iter_mut() {
        *x = (*x + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    }
    Ok(q)
}

/// The configuration nearest `seed` (in the sense of Newton steps with the pseudo-inverse, which
/// move no joint in the null space) that puts the tip at `p`; a pose task also keeps the tip
/// orientation the seed has. Converges to |error| < 1e-12 m (and rad) or fails after 100
/// steps; a step is scaled down to at most 0.2 rad (or m) per joint.
pub fn solve_from_seed(
    model: &RobotModel,
    p: [f64; 3],
    seed: &DVector<f64>,
) -> Result<DVector<f64>, IkError> {
    let mut data = RobotData::new(model);
    forward_kinematics(model, &mut data, seed);
    solve_towards(model, p, &data.tip_rot, seed)
}

/// [`solve_from_seed`] with the orientation a pose task keeps given explicitly.
fn solve_towards(
    model: &RobotModel,
    p: [f64; 3],
    r_target: &nalgebra::Matrix3<f64>,
    seed: &DVector<f64>,
) -> Result<DVector<f64>, IkError> {
    let n = model.dof();
    let m = model.task_dim();
    let mut data = RobotData::new(model);
    let zero = DVector::zeros(n);
    let mut q = seed.clone();
    let fail = |why: String| IkError::NoConvergence(p[0], p[1], p[2], why);
    let mut err = DVector::zeros(m);
    for _ in 0..100 {
        task_kinematics(model, &mut data, &q, &zero);
        for k in 0..m.min(3) {
            err[k] = p[k] - data.p[k];
        }
        if model.task_space() == TaskSpace::Pose {
            let e = rotation_log(&(r_target * data.tip_rot.transpose()));
            for k in 0..3 {
                err[3 + k] = e[k];
            }
        }
        if model.task_space() == TaskSpace::Planar && p[2] != 0.0 {
            return Err(fail("a planar task needs z = 0".into()));
        }
        let e = err.norm();
        if !e.is_finite() {
            return Err(fail("the error is not finite".into()));
        }
        if e < 1e-12 {
            return Ok(q);
        }
        task_pinv(model, &mut data).map_err(|e| fail(e.to_string()))?;
        let mut step = &data.jac_pinv * &err;
        let big = step.amax();
        if big > 0.2 {
            step *= 0.2 / big;
        }
        q += step;
    }
    Err(fail(format!("error {:.3e} after 100 steps", err.norm())))
}

/// The configuration that puts the tip at `p` (a pose task: with the seed's orientation) and
/// maximises the manipulability m(q) = sqrt(det(J Jᵀ)) on the self-motion manifold, reached
/// from `seed` by projected gradient ascent: steps along the null-space part (I − J⁺J)∇m of
/// the gradient, each followed by Newton steps back onto the manifold, accepted when m grows
/// and every joint stays within its position limits; the step halves on refusal and the
/// search ends when it falls below 1e-10 rad (a local maximum, or a maximum on a joint
/// limit). For a planar 3R chain it reaches the maximum that [`max_manipulability_3r`]
/// computes in closed form, on the branch of the seed.
pub fn max_manipulability_from_seed(
    model: &RobotModel,
    p: [f64; 3],
    seed: &DVector<f64>,
) -> Result<DVector<f64>, IkError> {
    let n = model.dof();
    let mut data = RobotData::new(model);
    forward_kinematics(model, &mut data, seed);
    let r_target = data.tip_rot;
    let mut q = solve_towards(model, p, &r_target, seed)?;
    let zero = DVector::zeros(n);
    let within = |q: &DVector<f64>| {
        model.joints().iter().zip(q.iter()).all(|(j, x)| {
            j.position_limit
                .is_none_or(|[lo, hi]| (lo..=hi).contains(x))
        })
    };
    let score = |q: &DVector<f64>, data: &mut RobotData| -> Option<f64> {
        task_kinematics(model, data, q, &zero);
        manipulability(model, data, &zero).ok()
    };
    let fail = |why: &str| IkError::NoConvergence(p[0], p[1], p[2], why.into());
    let mut w = score(&q, &mut data).ok_or_else(|| fail("the start is singular"))?;
    let mut trial_data = RobotData::new(model);
    let mut step = 0.05;
    for _ in 0..20_000 {
        // Null-space part of ∇m.
        let g = data.manip_grad.clone();
        let pg = &g - &data.jac_pinv * (&data.jac * &g);
        let norm = pg.norm();
        if norm <= 1e-14 || step < 1e-10 {
            return Ok(q);
        }
        let trial = &q + &pg * (step / norm);
        // The trial is scored into `trial_data`; on acceptance the buffers swap, so `data`
        // holds the kinematics of the current q without a second evaluation.
        let accepted = solve_towards(model, p, &r_target, &trial)
            .ok()
            .filter(within)
            .and_then(|c| {
                score(&c, &mut trial_data)
                    .filter(|wc| *wc > w)
                    .map(|wc| (c, wc))
            });
        match accepted {
            Some((c, wc)) => {
                q = c;
                w = wc;
                step = (step * 1.5).min(0.2);
                std::mem::swap(&mut data, &mut trial_data);
            }
            None => step *= 0.5,
        }
    }
    Err(fail(
        "the manipulability search did not settle in 20000 steps",
    ))
}
