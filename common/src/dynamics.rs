//! Rigid-body kinematics and dynamics of a [`RobotModel`], with per-step buffers in
//! [`RobotData`].
//!
//! All functions take the model and the data first, write their result into the data and return
//! a reference to it (as Pinocchio's "stored in data.tau"). None of them allocates: every buffer
//! is sized once by [`RobotData::new`].
//!
//! Conventions: world frame, z out of the plane; θ_i = q_1 + … + q_i is the absolute angle of
//! link i; `origin[i]` is the position of joint i+1 (`origin[0]` = 0, `origin[n]` = the tip);
//! `S = [[0, −1], [1, 0]]` rotates a plane vector by +90° (S v = ẑ × v).

use nalgebra::{DMatrix, DVector, Matrix2, Vector2};

use crate::linalg;
use crate::model::RobotModel;

/// Per-step buffers for the algorithms of this module, sized for one model.
#[derive(Debug, Clone)]
pub struct RobotData {
    dof: usize,
    /// Absolute link angles θ_i, rad, (n).
    pub theta: Vec<f64>,
    /// Unit vector along link i, world frame, (n).
    pub axis: Vec<Vector2<f64>>,
    /// Joint positions o_1 … o_n and the tip o_{n+1}, world frame, m, (n+1).
    pub origin: Vec<Vector2<f64>>,
    /// Centre-of-mass positions c_i, world frame, m, (n).
    pub com: Vec<Vector2<f64>>,
    /// Absolute link angular velocities ω_i, rad/s, (n).
    pub omega: Vec<f64>,
    /// Velocities of the joint positions ȯ_i and of the tip, world frame, m/s, (n+1).
    pub origin_vel: Vec<Vector2<f64>>,
    /// Scratch of the recursive Newton–Euler passes, (n+1) each.
    acc_origin: Vec<Vector2<f64>>,
    acc_com: Vec<Vector2<f64>>,
    alpha: Vec<f64>,
    force: Vec<Vector2<f64>>,
    /// Scratch vector, (n).
    scratch: DVector<f64>,
    /// Torque from [`rnea`], N·m, (n).
    pub tau: DVector<f64>,
    /// Joint-space inertia M(q), kg·m², (n × n), symmetric positive definite.
    pub m: DMatrix<f64>,
    /// Cholesky factor L of M (lower triangle, M = L Lᵀ), (n × n).
    pub m_chol: DMatrix<f64>,
    /// Nonlinear effects h(q, q̇) = Coriolis/centrifugal + gravity torque, N·m, (n).
    pub h: DVector<f64>,
    /// Joint accelerations from [`forward_dynamics`], rad/s², (n).
    pub qdd: DVector<f64>,
    /// Task position p (tip), m, (2).
    pub p: Vector2<f64>,
    /// Task velocity ṗ = J q̇, m/s, (2).
    pub pdot: Vector2<f64>,
    /// Task Jacobian J = ∂p/∂q, (2 × n).
    pub jac: DMatrix<f64>,
    /// Its time derivative J̇ along the current motion, (2 × n).
    pub jac_dot: DMatrix<f64>,
    /// J̇ q̇, m/s², (2).
    pub jdot_qdot: Vector2<f64>,
    /// Manipulability m(q) = sqrt(det(J Jᵀ)), m².
    pub manipulability: f64,
    /// Its gradient ∇m = ∂m/∂q, (n).
    pub manip_grad: DVector<f64>,
    /// d/dt ∇m along the current motion, (n).
    pub manip_grad_dot: DVector<f64>,
    /// Null-space basis N (unit, J N = 0, det[J; Nᵀ] > 0), (n × r), only for r ≤ 1.
    pub null: DMatrix<f64>,
    /// Ṅ along the current motion, (n × r).
    pub null_dot: DMatrix<f64>,
}

/// A kinematic or dynamic quantity that does not exist at this state.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DynamicsError {
    /// M(q) failed its Cholesky factorisation (not positive definite or not finite).
    #[error("inertia matrix is not positive definite at this configuration")]
    InertiaNotPositiveDefinite,
    /// The task Jacobian lost rank: no null-space direction, manipulability 0.
    #[error("task Jacobian is singular (manipulability {manipulability:e})")]
    Singular {
        /// m(q) at the state.
        manipulability: f64,
    },
    /// The null-space basis is only built for r ≤ 1 so far.
    #[error("null-space basis for redundancy r = {r} is not supported (r must be 0 or 1)")]
    RedundancyUnsupported {
        /// r = n − m.
        r: usize,
    },
}

impl RobotData {
    /// Allocates every buffer for `model`.
    pub fn new(model: &RobotModel) -> Self {
        let n = model.dof();
        let r = model.redundancy().min(1);
        let v0 = Vector2::zeros();
        Self {
            dof: n,
            theta: vec![0.0; n],
            axis: vec![v0; n],
            origin: vec![v0; n + 1],
            com: vec![v0; n],
            omega: vec![0.0; n],
            origin_vel: vec![v0; n + 1],
            acc_origin: vec![v0; n + 1],
            acc_com: vec![v0; n],
            alpha: vec![0.0; n],
            force: vec![v0; n + 1],
            scratch: DVector::zeros(n),
            tau: DVector::zeros(n),
            m: DMatrix::zeros(n, n),
            m_chol: DMatrix::zeros(n, n),
            h: DVector::zeros(n),
            qdd: DVector::zeros(n),
            p: v0,
            pdot: v0,
            jac: DMatrix::zeros(2, n),
            jac_dot: DMatrix::zeros(2, n),
            jdot_qdot: v0,
            manipulability: 0.0,
            manip_grad: DVector::zeros(n),
            manip_grad_dot: DVector::zeros(n),
            null: DMatrix::zeros(n, r),
            null_dot: DMatrix::zeros(n, r),
        }
    }

    /// True when the buffers were sized for `model` (mirrors Pinocchio's `model.check(data)`).
    pub fn is_compatible(&self, model: &RobotModel) -> bool {
        self.dof == model.dof()
    }
}

/// S v: rotates a plane vector by +90° (ẑ × v).
#[inline]
fn perp(v: &Vector2<f64>) -> Vector2<f64> {
    Vector2::new(-v.y, v.x)
}

/// z component of the planar cross product a × b.
#[inline]
fn cross(a: &Vector2<f64>, b: &Vector2<f64>) -> f64 {
    a.x * b.y - a.y * b.x
}

/// Positions: θ, link axes, joint positions, centres of mass and the tip p(q).
pub fn forward_kinematics<'d>(
    model: &RobotModel,
    data: &'d mut RobotData,
    q: &DVector<f64>,
) -> &'d Vector2<f64> {
    debug_assert!(data.is_compatible(model) && q.len() == model.dof());
    let mut th = 0.0;
    data.origin[0] = Vector2::zeros();
    for (i, link) in model.links().iter().enumerate() {
        th += q[i];
        data.theta[i] = th;
        let u = Vector2::new(th.cos(), th.sin());
        data.axis[i] = u;
        data.com[i] = data.origin[i] + u * link.com;
        data.origin[i + 1] = data.origin[i] + u * link.length;
    }
    data.p = data.origin[model.dof()];
    &data.p
}

/// Task kinematics at (q, q̇): p, ṗ, J, J̇ and J̇q̇ (all stored in `data`).
///
/// Column a of J is S (p − o_a); column a of J̇ is S (ṗ − ȯ_a).
pub fn task_kinematics(
    model: &RobotModel,
    data: &mut RobotData,
    q: &DVector<f64>,
    qd: &DVector<f64>,
) {
    forward_kinematics(model, data, q);
    let n = model.dof();
    let mut w = 0.0;
    data.origin_vel[0] = Vector2::zeros();
    for (i, link) in model.links().iter().enumerate() {
        w += qd[i];
        data.omega[i] = w;
        data.origin_vel[i + 1] = data.origin_vel[i] + perp(&data.axis[i]) * (w * link.length);
    }
    let p = data.origin[n];
    let pd = data.origin_vel[n];
    data.pdot = pd;
    let mut jdq = Vector2::zeros();
    for a in 0..n {
        let c = perp(&(p - data.origin[a]));
        let cd = perp(&(pd - data.origin_vel[a]));
        data.jac[(0, a)] = c.x;
        data.jac[(1, a)] = c.y;
        data.jac_dot[(0, a)] = cd.x;
        data.jac_dot[(1, a)] = cd.y;
        jdq += cd * qd[a];
    }
    data.jdot_qdot = jdq;
}

/// Recursive Newton–Euler inverse dynamics: τ = M(q) q̈ + h(q, q̇), gravity included, stored
/// in `data.tau`. O(n).
pub fn rnea<'d>(
    model: &RobotModel,
    data: &'d mut RobotData,
    q: &DVector<f64>,
    qd: &DVector<f64>,
    qdd: &DVector<f64>,
) -> &'d DVector<f64> {
    forward_kinematics(model, data, q);
    rnea_passes(model, data, qd, Some(qdd));
    &data.tau
}

/// The two passes of [`rnea`] on the positions already in `data`; `qdd = None` is q̈ = 0 (the
/// same arithmetic as a zero vector, so results are bit-identical). Writes `data.tau`.
fn rnea_passes(
    model: &RobotModel,
    data: &mut RobotData,
    qd: &DVector<f64>,
    qdd: Option<&DVector<f64>>,
) {
    let n = model.dof();
    let g = model.gravity();
    // Gravity enters as an upward acceleration of the base.
    data.acc_origin[0] = Vector2::new(-g[0], -g[1]);
    let (mut w, mut a) = (0.0, 0.0);
    for (i, link) in model.links().iter().enumerate() {
        w += qd[i];
        a += qdd.map_or(0.0, |v| v[i]);
        data.alpha[i] = a;
        let u = data.axis[i];
        let radial = |r: f64| perp(&u) * (a * r) - u * (w * w * r);
        data.acc_com[i] = data.acc_origin[i] + radial(link.com);
        data.acc_origin[i + 1] = data.acc_origin[i] + radial(link.length);
    }
    // Backward pass: force[i] is exerted on link i by link i-1 at joint i; the moment about
    // joint i is the joint torque.
    data.force[n] = Vector2::zeros();
    let mut moment_next = 0.0;
    for i in (0..n).rev() {
        let link = &model.links()[i];
        let f_inert = data.acc_com[i] * link.mass;
        data.force[i] = f_inert + data.force[i + 1];
        let moment = link.inertia * data.alpha[i]
            + cross(&(data.com[i] - data.origin[i]), &f_inert)
            + cross(&(data.origin[i + 1] - data.origin[i]), &data.force[i + 1])
            + moment_next;
        data.tau[i] = moment;
        moment_next = moment;
    }
}

/// Nonlinear effects h(q, q̇) (Coriolis, centrifugal and gravity torque), stored in `data.h`.
pub fn nonlinear_effects<'d>(
    model: &RobotModel,
    data: &'d mut RobotData,
    q: &DVector<f64>,
    qd: &DVector<f64>,
) -> &'d DVector<f64> {
    forward_kinematics(model, data, q);
    nonlinear_effects_from_kinematics(model, data, qd)
}

/// [`nonlinear_effects`] at the configuration whose positions are already in `data`: call it
/// after [`forward_kinematics`] (or [`task_kinematics`]) at the same q, to skip recomputing them
/// (as Pinocchio's algorithms that take the kinematics from a previous pass). Stored in
/// `data.h` (and `data.tau`).
pub fn nonlinear_effects_from_kinematics<'d>(
    model: &RobotModel,
    data: &'d mut RobotData,
    qd: &DVector<f64>,
) -> &'d DVector<f64> {
    rnea_passes(model, data, qd, None);
    data.h.copy_from(&data.tau);
    &data.h
}

/// Composite-rigid-body inertia matrix M(q), stored in `data.m`. O(n²).
///
/// For j ≤ i, M_ij = Σ_{k≥i} [I_k + m_k (c_k − o_i)·(c_k − o_j)]
///              = J_i + D_i·(o_i − o_j), with the subtree inertia J_i about joint i and
/// D_i = Σ_{k≥i} m_k (c_k − o_i), both accumulated from the tip.
pub fn crba<'d>(model: &RobotModel, data: &'d mut RobotData, q: &DVector<f64>) -> &'d DMatrix<f64> {
    forward_kinematics(model, data, q);
    crba_from_kinematics(model, data)
}

/// [`crba`] at the configuration whose positions are already in `data`: call it after
/// [`forward_kinematics`] (or [`task_kinematics`]) at the same q. Stored in `data.m`. O(n²).
pub fn crba_from_kinematics<'d>(model: &RobotModel, data: &'d mut RobotData) -> &'d DMatrix<f64> {
    let n = model.dof();
    let (mut jc, mut dc, mut mc) = (0.0, Vector2::zeros(), 0.0);
    for i in (0..n).rev() {
        let link = &model.links()[i];
        let rc = data.com[i] - data.origin[i];
        if i + 1 < n {
            // Shift the subtree of joint i+1 to joint i.
            let s = data.origin[i + 1] - data.origin[i];
            jc += 2.0 * s.dot(&dc) + mc * s.norm_squared();
            dc += s * mc;
        }
        jc += link.inertia + link.mass * rc.norm_squared();
        dc += rc * link.mass;
        mc += link.mass;
        // Row i, columns j ≤ i.
        for j in 0..=i {
            let v = jc + dc.dot(&(data.origin[i] - data.origin[j]));
            data.m[(i, j)] = v;
            data.m[(j, i)] = v;
        }
    }
    &data.m
}

/// Forward dynamics q̈ = M(q)⁻¹ (τ − h(q, q̇)), stored in `data.qdd` (also leaves M, its
/// Cholesky factor and h in `data`). The same as [`forward_dynamics_prepare`] followed by
/// [`forward_dynamics_solve`]. O(n³) (the factorisation), O(n²) without it.
pub fn forward_dynamics<'d>(
    model: &RobotModel,
    data: &'d mut RobotData,
    q: &DVector<f64>,
    qd: &DVector<f64>,
    tau: &DVector<f64>,
) -> Result<&'d DVector<f64>, DynamicsError> {
    forward_dynamics_prepare(model, data, q, qd)?;
    Ok(forward_dynamics_solve(data, tau))
}

/// The part of [`forward_dynamics`] that does not depend on τ: positions (once), M, h and the
/// Cholesky factor of M at (q, q̇), stored in `data`. A caller that knows the state before the
/// torque (the plant, while the controller computes) can do this early and finish with
/// [`forward_dynamics_solve`].
pub fn forward_dynamics_prepare(
    model: &RobotModel,
    data: &mut RobotData,
    q: &DVector<f64>,
    qd: &DVector<f64>,
) -> Result<(), DynamicsError> {
    forward_kinematics(model, data, q);
    crba_from_kinematics(model, data);
    nonlinear_effects_from_kinematics(model, data, qd);
    data.m_chol.copy_from(&data.m);
    if !linalg::cholesky_mut(&mut data.m_chol) {
        return Err(DynamicsError::InertiaNotPositiveDefinite);
    }
    Ok(())
}

/// q̈ = M⁻¹ (τ − h) with M's factor and h from [`forward_dynamics_prepare`] (at the state it
/// was called with), stored in `data.qdd`. O(n²).
pub fn forward_dynamics_solve<'d>(data: &'d mut RobotData, tau: &DVector<f64>) -> &'d DVector<f64> {
    data.qdd.copy_from(tau);
    data.qdd -= &data.h;
    linalg::cholesky_solve_mut(&data.m_chol, &mut data.qdd);
    &data.qdd
}

/// Kinetic energy ½ q̇ᵀ M q̇ plus potential energy −Σ m_k g·c_k, J. Allocates nothing.
pub fn energy(
    model: &RobotModel,
    data: &mut RobotData,
    q: &DVector<f64>,
    qd: &DVector<f64>,
) -> f64 {
    crba(model, data, q);
    let n = model.dof();
    let mut kinetic = 0.0;
    for i in 0..n {
        for j in 0..n {
            kinetic += 0.5 * qd[i] * data.m[(i, j)] * qd[j];
        }
    }
    let g = Vector2::from(model.gravity());
    let potential: f64 = model
        .links()
        .iter()
        .zip(&data.com)
        .map(|(l, c)| -l.mass * g.dot(c))
        .sum();
    kinetic + potential
}

/// Manipulability m(q) = sqrt(det(J Jᵀ)), its gradient ∇m and d/dt ∇m along q̇, stored in
/// `data` (needs [`task_kinematics`] at the same state first). O(n²).
///
/// With K = (J Jᵀ)⁻¹ and ∂J_j/∂q_i = S J_max(i,j):
/// ∂m/∂q_i = m Σ_j J_jᵀ K S J_max(i,j); its time derivative follows from K̇ = −K (J̇Jᵀ + JJ̇ᵀ) K
/// and d/dt (S J_a) = S J̇_a.
pub fn manipulability(
    model: &RobotModel,
    data: &mut RobotData,
    qd: &DVector<f64>,
) -> Result<f64, DynamicsError> {
    let n = model.dof();
    let jac = &data.jac;
    let jd = &data.jac_dot;
    let (mut a, mut adot) = (Matrix2::zeros(), Matrix2::zeros());
    for j in 0..n {
        let (c, cd) = (
            Vector2::new(jac[(0, j)], jac[(1, j)]),
            Vector2::new(jd[(0, j)], jd[(1, j)]),
        );
        a += c * c.transpose();
        adot += cd * c.transpose() + c * cd.transpose();
    }
    let det = a.determinant();
    if det <= 0.0 || !det.is_finite() {
        data.manipulability = 0.0;
        return Err(DynamicsError::Singular {
            manipulability: 0.0,
        });
    }
    let w = det.sqrt();
    let k = Matrix2::new(a[(1, 1)], -a[(0, 1)], -a[(1, 0)], a[(0, 0)]) / det;
    let kdot = -(k * adot * k);
    let col = |m: &DMatrix<f64>, j: usize| Vector2::new(m[(0, j)], m[(1, j)]);
    // t[i] = Σ_j J_jᵀ K S J_max(i,j) and its pieces for the derivative.
    for i in 0..n {
        let (mut t, mut t_kdot, mut t_jd_left, mut t_jd_right) = (0.0, 0.0, 0.0, 0.0);
        for j in 0..n {
            let a_idx = i.max(j);
            let jj = col(jac, j);
            let sja = perp(&col(jac, a_idx));
            let sjda = perp(&col(jd, a_idx));
            t += jj.dot(&(k * sja));
            t_kdot += jj.dot(&(kdot * sja));
            t_jd_left += col(jd, j).dot(&(k * sja));
            t_jd_right += jj.dot(&(k * sjda));
        }
        data.manip_grad[i] = w * t;
        // Stash the bracket; ẇ is known only after the full gradient.
        data.manip_grad_dot[i] = t;
        data.scratch[i] = w * (t_kdot + t_jd_left + t_jd_right);
    }
    let wdot = data.manip_grad.dot(qd);
    for i in 0..n {
        data.manip_grad_dot[i] = wdot * data.manip_grad_dot[i] + data.scratch[i];
    }
    data.manipulability = w;
    Ok(w)
}

/// Null-space basis N and Ṅ for r = n − m ≤ 1, stored in `data` (needs [`task_kinematics`]).
///
/// For r = 1 (n = 3) N = ν/|ν| with ν = J₁ × J₂ the cross product of the two rows of J, so
/// det[J; Nᵀ] = |ν| > 0 and the sign never flips along a motion; Ṅ = (I − N Nᵀ) ν̇ / |ν|.
/// For r = 0 the basis is empty.
pub fn null_basis(model: &RobotModel, data: &mut RobotData) -> Result<(), DynamicsError> {
    match (model.dof(), model.redundancy()) {
        (_, 0) => Ok(()),
        (3, 1) => {
            let row = |m: &DMatrix<f64>, r: usize| {
                nalgebra::Vector3::new(m[(r, 0)], m[(r, 1)], m[(r, 2)])
            };
            let (j1, j2) = (row(&data.jac, 0), row(&data.jac, 1));
            let (jd1, jd2) = (row(&data.jac_dot, 0), row(&data.jac_dot, 1));
            let nu = j1.cross(&j2);
            let nu_dot = jd1.cross(&j2) + j1.cross(&jd2);
            let len = nu.norm();
            if !(len > 0.0 && len.is_finite()) {
                return Err(DynamicsError::Singular {
                    manipulability: len,
                });
            }
            let nn = nu / len;
            let nd = (nu_dot - nn * nn.dot(&nu_dot)) / len;
            for i in 0..3 {
                data.null[(i, 0)] = nn[i];
                data.null_dot[(i, 0)] = nd[i];
            }
            Ok(())
        }
        (_, r) => Err(DynamicsError::RedundancyUnsupported { r }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Link;

    /// The `_from_kinematics` variants and the prepare/solve split give exactly what the
    /// one-call functions give.
    #[test]
    fn split_entry_points_match_the_one_call_functions() {
        let link = Link {
            length: 0.1,
            com: 0.05,
            mass: 1.0,
            inertia: 0.001,
        };
        for model in [
            RobotModel::paper_3r(),
            RobotModel::new("c9", vec![link; 9], [0.0, -9.81], vec![None; 9]).unwrap(),
        ] {
            let n = model.dof();
            let q = DVector::from_fn(n, |i, _| 0.2 + 0.3 * i as f64);
            let qd = DVector::from_fn(n, |i, _| 0.5 - 0.1 * i as f64);
            let tau = DVector::from_fn(n, |i, _| 1.0 + i as f64);
            let mut a = RobotData::new(&model);
            let mut b = RobotData::new(&model);
            let m = crba(&model, &mut a, &q).clone();
            let h = nonlinear_effects(&model, &mut a, &q, &qd).clone();
            task_kinematics(&model, &mut b, &q, &qd);
            assert_eq!(crba_from_kinematics(&model, &mut b), &m);
            assert_eq!(nonlinear_effects_from_kinematics(&model, &mut b, &qd), &h);
            let qdd = forward_dynamics(&model, &mut a, &q, &qd, &tau)
                .unwrap()
                .clone();
            forward_dynamics_prepare(&model, &mut b, &q, &qd).unwrap();
            assert_eq!(forward_dynamics_solve(&mut b, &tau), &qdd);
            // h is rnea with q̈ = 0.
            let zero = DVector::zeros(n);
            assert_eq!(rnea(&model, &mut a, &q, &qd, &zero), &h);
        }
    }
}
