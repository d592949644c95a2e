//! Rigid-body kinematics and dynamics of a [`RobotModel`], with per-step buffers in
//! [`RobotData`].
//!
//! (One file of about 1,000 lines on purpose: the kinematics, RNEA, CRBA and the task-space
//! derivatives read and write the same world-frame buffers of [`RobotData`], in an order that
//! each function's doc states; split apart, those contracts would span files.)
//!
//! All functions take the model and the data first, write their result into the data and return
//! a reference to it (as Pinocchio's "stored in data.tau"). None of them allocates: every buffer
//! is sized once by [`RobotData::new`].
//!
//! Conventions: every vector is in the world frame. `origin[i]` is the origin of body i's frame
//! (for a revolute joint a point on its axis; `origin[n]` is the tip p), `axis[i]` the world
//! joint axis z_i. The geometric Jacobian `jac6` has rows (linear x, y, z, angular x, y, z) of
//! the tip: column j is (z_j × (p − o_j); z_j) for a revolute joint and (z_j; 0) for a
//! prismatic one. The task Jacobian `jac` is the rows of `jac6` the task space selects
//! ([`crate::physics::model::TaskSpace::rows`]).
//!
//! Algorithms: forward kinematics by composing joint placements; inverse dynamics by the
//! recursive Newton–Euler algorithm with world-frame velocities and accelerations (O(n)); the
//! joint-space inertia by the composite-rigid-body algorithm with composite inertias summed
//! about the world origin (O(n²)); forward dynamics by a Cholesky factorisation of M.
//!
//! A controller builds its [`RobotData`] once, from the run's model, and calls the algorithms
//! on it at each step. Gravity compensation with joint damping, τ = g(q) − K_d q̇, on a
//! vertical 4-link arm:
//!
//! ```
//! use cosim_common::physics::dynamics::{rnea, RobotData};
//! use cosim_common::physics::model::RobotModel;
//! use nalgebra::DVector;
//!
//! // In a controller the model comes from the run (`cfg.model()`, or `serve`'s argument).
//! let model = RobotModel::uniform_chain(4).unwrap(); // planar, g = (0, −9.81) m/s²
//! let mut data = RobotData::new(&model); // every buffer, allocated here and only here
//! let zero = DVector::zeros(model.dof());
//! let (q, qd) = (DVector::from_vec(vec![0.3, 0.6, 0.6, 0.4]), DVector::from_element(4, 0.1));
//! let g = rnea(&model, &mut data, &q, &zero, &zero); // q̇ = q̈ = 0: the gravity torque
//! let tau: Vec<f64> = (0..4).map(|i| g[i] - 2.0 * qd[i]).collect();
//! // Joint 1 carries the whole arm: at q1 = 0.3 rad its weight pulls it down (τ1 > 0 holds it).
//! assert!(tau[0] > 50.0, "{tau:?}");
//! ```

use nalgebra::{DMatrix, DVector, Matrix3, Vector3};

use crate::physics::linalg;
use crate::physics::model::{JointKind, RobotModel};

/// Calls `$f(m)` with `m` a literal for each task dimension (2, 3, 6), so that the inlined
/// body's loops over the task rows are unrolled for that size (the operations are the same).
macro_rules! with_task_dim {
    ($m:expr, $f:expr) => {
        match $m {
            2 => $f(2),
            3 => $f(3),
            6 => $f(6),
            m => $f(m),
        }
    };
}

/// Calls `$f(n)` with `n` a literal for 2 ≤ n ≤ 7 joints, so that the inlined body's loops over
/// the joints are unrolled for that size (the operations are the same); larger n at run time.
macro_rules! with_small_dof {
    ($n:expr, $f:expr) => {
        match $n {
            2 => $f(2),
            3 => $f(3),
            4 => $f(4),
            5 => $f(5),
            6 => $f(6),
            7 => $f(7),
            n => $f(n),
        }
    };
}

/// Per-step buffers for the algorithms of this module, sized for one model.
///
/// Each algorithm writes its result into its field here and returns a reference to it, so a
/// result is read either from the return value or later from the field (`data.m` after
/// [`crba`], `data.jac` after [`task_kinematics`]) until the next call overwrites it.
///
/// ```
/// use cosim_common::physics::dynamics::{crba, RobotData};
/// use cosim_common::physics::model::RobotModel;
/// use nalgebra::DVector;
///
/// let model = RobotModel::paper_3r();
/// let mut data = RobotData::new(&model);
/// assert!(data.is_compatible(&model));
/// let m00 = crba(&model, &mut data, &DVector::zeros(3))[(0, 0)];
/// assert_eq!(data.m[(0, 0)], m00); // the same matrix, kept in `data`
/// assert!(!data.is_compatible(&RobotModel::uniform_chain(4).unwrap()));
/// ```
#[derive(Debug, Clone)]
pub struct RobotData {
    dof: usize,
    task_dim: usize,
    /// World rotation of each body frame, (n).
    pub rot: Vec<Matrix3<f64>>,
    /// Body frame origins o_1 … o_n and the tip p, world frame, m, (n+1).
    pub origin: Vec<Vector3<f64>>,
    /// World joint axes z_i, (n).
    pub axis: Vec<Vector3<f64>>,
    /// Centre-of-mass positions c_i, world frame, m, (n).
    pub com: Vec<Vector3<f64>>,
    /// Rotational inertia of each body about its centre of mass, world frame, (n).
    pub inertia: Vec<Matrix3<f64>>,
    /// Body angular velocities ω_i, rad/s, (n).
    pub omega: Vec<Vector3<f64>>,
    /// Velocities of the body origins and of the tip, m/s, (n+1).
    pub origin_vel: Vec<Vector3<f64>>,
    // Scratch of the recursive Newton–Euler passes.
    rn_omega: Vec<Vector3<f64>>,
    alpha: Vec<Vector3<f64>>,
    acc_com: Vec<Vector3<f64>>,
    // Spatial joint axes at the world origin: angular part z_j (or 0), linear part o_j × z_j
    // (or z_j), (n) each.
    s_ang: Vec<Vector3<f64>>,
    s_lin: Vec<Vector3<f64>>,
    /// Scratch vector, (n).
    scratch: DVector<f64>,
    /// Torque from [`rnea`], N·m, (n).
    pub tau: DVector<f64>,
    /// Joint-space inertia M(q), (n × n), symmetric positive definite.
    pub m: DMatrix<f64>,
    /// Cholesky factor L of M (lower triangle, M = L Lᵀ), (n × n).
    pub m_chol: DMatrix<f64>,
    /// Nonlinear effects h(q, q̇) = Coriolis/centrifugal + gravity torque, N·m, (n).
    pub h: DVector<f64>,
    /// Joint accelerations from [`forward_dynamics`], (n).
    pub qdd: DVector<f64>,
    /// Tip position p, m.
    pub p: Vector3<f64>,
    /// Tip orientation (world rotation of the tip frame).
    pub tip_rot: Matrix3<f64>,
    /// Tip linear velocity ṗ, m/s.
    pub pdot: Vector3<f64>,
    /// Tip angular velocity, rad/s.
    pub tip_omega: Vector3<f64>,
    /// Geometric Jacobian of the tip, (6 × n).
    pub jac6: DMatrix<f64>,
    /// Its time derivative along the current motion, (6 × n).
    pub jac6_dot: DMatrix<f64>,
    /// Task Jacobian J (rows of `jac6`), (m × n).
    pub jac: DMatrix<f64>,
    /// Its time derivative J̇, (m × n).
    pub jac_dot: DMatrix<f64>,
    /// Task velocity J q̇, (m).
    pub xdot: DVector<f64>,
    /// J̇ q̇, (m).
    pub jdot_qdot: DVector<f64>,
    /// Cholesky factor of J Jᵀ from [`task_pinv`], (m × m).
    pub jjt_chol: DMatrix<f64>,
    /// J⁺ = Jᵀ (J Jᵀ)⁻¹ from [`task_pinv`], (n × m).
    pub jac_pinv: DMatrix<f64>,
    /// Manipulability m(q) = sqrt(det(J Jᵀ)).
    pub manipulability: f64,
    /// Its gradient ∇m = ∂m/∂q, (n).
    pub manip_grad: DVector<f64>,
    /// d/dt ∇m along the current motion, (n).
    pub manip_grad_dot: DVector<f64>,
    // (J Jᵀ)⁻¹ and its time derivative, (m × m); J⁺ time derivative helper, (n × m).
    k: DMatrix<f64>,
    k_dot: DMatrix<f64>,
    a_dot: DMatrix<f64>,
    jk_dot: DMatrix<f64>,
    // Rows of J⁺ and of J̇ᵀK + JᵀK̇ paired for the gradient loop of `manipulability`, (n).
    pinv_rows: Vec<[(f64, f64); 6]>,
    /// Null-space basis N (orthonormal columns, J N = 0), (n × r); see
    /// [`crate::physics::null_space::NullSpace`].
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
}

impl RobotData {
    /// Allocates every buffer for `model`.
    pub fn new(model: &RobotModel) -> Self {
        let n = model.dof();
        let m = model.task_dim();
        let r = model.redundancy();
        let v0 = Vector3::zeros();
        let m0 = Matrix3::zeros();
        Self {
            dof: n,
            task_dim: m,
            rot: vec![m0; n],
            origin: vec![v0; n + 1],
            axis: vec![v0; n],
            com: vec![v0; n],
            inertia: vec![m0; n],
            omega: vec![v0; n],
            origin_vel: vec![v0; n + 1],
            rn_omega: vec![v0; n],
            alpha: vec![v0; n],
            acc_com: vec![v0; n],
            s_ang: vec![v0; n],
            s_lin: vec![v0; n],
            scratch: DVector::zeros(n),
            tau: DVector::zeros(n),
            m: DMatrix::zeros(n, n),
            m_chol: DMatrix::zeros(n, n),
            h: DVector::zeros(n),
            qdd: DVector::zeros(n),
            p: v0,
            tip_rot: m0,
            pdot: v0,
            tip_omega: v0,
            jac6: DMatrix::zeros(6, n),
            jac6_dot: DMatrix::zeros(6, n),
            jac: DMatrix::zeros(m, n),
            jac_dot: DMatrix::zeros(m, n),
            xdot: DVector::zeros(m),
            jdot_qdot: DVector::zeros(m),
            jjt_chol: DMatrix::zeros(m, m),
            jac_pinv: DMatrix::zeros(n, m),
            manipulability: 0.0,
            manip_grad: DVector::zeros(n),
            manip_grad_dot: DVector::zeros(n),
            k: DMatrix::zeros(m, m),
            k_dot: DMatrix::zeros(m, m),
            a_dot: DMatrix::zeros(m, m),
            jk_dot: DMatrix::zeros(n, m),
            pinv_rows: vec![[(0.0, 0.0); 6]; n],
            null: DMatrix::zeros(n, r),
            null_dot: DMatrix::zeros(n, r),
        }
    }

    /// True when the buffers were sized for `model` (mirrors Pinocchio's `model.check(data)`).
    pub fn is_compatible(&self, model: &RobotModel) -> bool {
        self.dof == model.dof() && self.task_dim == model.task_dim()
    }
}

/// Rotation by `q` about the unit `axis` (exact for axes along ±x, ±y, ±z, Rodrigues otherwise).
#[inline]
pub fn axis_rotation(axis: &Vector3<f64>, q: f64) -> Matrix3<f64> {
    let (s, c) = q.sin_cos();
    let (x, y, z) = (axis.x, axis.y, axis.z);
    if x == 0.0 && y == 0.0 {
        let s = s * z;
        Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
    } else if x == 0.0 && z == 0.0 {
        let s = s * y;
        Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
    } else if y == 0.0 && z == 0.0 {
        let s = s * x;
        Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
    } else {
        let t = 1.0 - c;
        Matrix3::new(
            t * x * x + c,
            t * x * y - s * z,
            t * x * z + s * y,
            t * x * y + s * z,
            t * y * y + c,
            t * y * z - s * x,
            t * x * z - s * y,
            t * y * z + s * x,
            t * z * z + c,
        )
    }
}

/// `a * b`, skipping the product when `b` is exactly the identity (joint placements usually are).
#[inline]
fn mul_rot(a: &Matrix3<f64>, b: &Matrix3<f64>) -> Matrix3<f64> {
    if *b == Matrix3::identity() {
        *a
    } else {
        a * b
    }
}

/// `rj · R(axis, q)` and the world axis `rj · axis` for a revolute joint. For an axis along ±z
/// (every joint of the shipped arms) only the two columns the rotation mixes are computed: the
/// products with the zero and unit entries of R are exact, so the result equals the full
/// product (up to the sign of an exact zero).
#[inline(always)]
fn revolute_frame(rj: &Matrix3<f64>, axis: &Vector3<f64>, q: f64) -> (Matrix3<f64>, Vector3<f64>) {
    if axis.x == 0.0 && axis.y == 0.0 {
        let (s, c) = q.sin_cos();
        let s = s * axis.z;
        let (c0, c1, c2) = (rj.column(0), rj.column(1), rj.column(2));
        (
            Matrix3::from_columns(&[c0 * c + c1 * s, c0 * (-s) + c1 * c, c2.into_owned()]),
            c2 * axis.z,
        )
    } else {
        (rj * axis_rotation(axis, q), rj * axis)
    }
}

/// `r I rᵀ`; a diagonal `I` (planar arms) skips the products with its zero entries, which are
/// exact (the result is the full product up to the sign of an exact zero).
#[inline(always)]
fn world_inertia(r: &Matrix3<f64>, inertia: &Matrix3<f64>) -> Matrix3<f64> {
    let i = inertia;
    let diagonal = i[(1, 0)] == 0.0
        && i[(2, 0)] == 0.0
        && i[(0, 1)] == 0.0
        && i[(2, 1)] == 0.0
        && i[(0, 2)] == 0.0
        && i[(1, 2)] == 0.0;
    let ri = if diagonal {
        Matrix3::from_columns(&[
            r.column(0) * i[(0, 0)],
            r.column(1) * i[(1, 1)],
            r.column(2) * i[(2, 2)],
        ])
    } else {
        r * i
    };
    ri * r.transpose()
}

/// Positions: body frames, joint axes, centres of mass, world inertias and the tip p(q) with
/// its orientation.
///
/// Returns the tip position p (also `data.p`; its rotation is `data.tip_rot`, the body frame
/// origins `data.origin`).
///
/// ```
/// use cosim_common::physics::dynamics::{forward_kinematics, RobotData};
/// use cosim_common::physics::model::RobotModel;
/// use nalgebra::DVector;
///
/// let model = RobotModel::paper_3r(); // links of 0.3, 0.25 and 0.2 m
/// let mut data = RobotData::new(&model);
/// let p = *forward_kinematics(&model, &mut data, &DVector::zeros(3));
/// assert!((p.x - 0.75).abs() < 1e-15 && p.y.abs() < 1e-15); // stretched along x
/// let half_pi = std::f64::consts::FRAC_PI_2;
/// let p = *forward_kinematics(&model, &mut data, &DVector::from_vec(vec![half_pi, -half_pi, 0.0]));
/// assert!((p.x - 0.45).abs() < 1e-12 && (p.y - 0.3).abs() < 1e-12); // up 0.3 m, then along x
/// ```
pub fn forward_kinematics<'d>(
    model: &RobotModel,
    data: &'d mut RobotData,
    q: &DVector<f64>,
) -> &'d Vector3<f64> {
    debug_assert!(data.is_compatible(model) && q.len() == model.dof());
    let n = model.dof();
    let (joints, bodies, q) = (
        &model.joints()[..n],
        &model.bodies()[..n],
        &q.as_slice()[..n],
    );
    let (rots, origins, axes) = (
        &mut data.rot[..n],
        &mut data.origin[..n],
        &mut data.axis[..n],
    );
    let (coms, inertias) = (&mut data.com[..n], &mut data.inertia[..n]);
    let (s_ang, s_lin) = (&mut data.s_ang[..n], &mut data.s_lin[..n]);
    let mut rot = Matrix3::identity();
    let mut o = Vector3::zeros();
    for i in 0..n {
        let (joint, body) = (&joints[i], &bodies[i]);
        let rj = mul_rot(&rot, &joint.rotation);
        let oj = if joint.translation == Vector3::zeros() {
            o
        } else {
            o + rot * joint.translation
        };
        let z;
        match joint.kind {
            JointKind::Revolute => {
                (rot, z) = revolute_frame(&rj, &joint.axis, q[i]);
                o = oj;
                s_ang[i] = z;
                s_lin[i] = o.cross(&z);
            }
            JointKind::Prismatic => {
                z = rj * joint.axis;
                rot = rj;
                o = oj + z * q[i];
                s_ang[i] = Vector3::zeros();
                s_lin[i] = z;
            }
        }
        rots[i] = rot;
        origins[i] = o;
        axes[i] = z;
        coms[i] = o + rot * body.com;
        inertias[i] = world_inertia(&rot, &body.inertia);
    }
    data.p = o + rot * model.tip_translation();
    data.tip_rot = mul_rot(&rot, model.tip_rotation());
    data.origin[n] = data.p;
    &data.p
}

/// Task kinematics at (q, q̇): p, ṗ, the tip's angular velocity, the geometric Jacobian and
/// its derivative, the task rows J, J̇, J q̇ and J̇ q̇ (all stored in `data`).
///
/// The fields: `data.p`, `data.pdot`, `data.tip_omega`, `data.jac6`, `data.jac6_dot`, and
/// for the task's m rows `data.jac` (m × n), `data.jac_dot`, `data.xdot` (J q̇) and
/// `data.jdot_qdot` (J̇ q̇).
///
/// ```
/// use cosim_common::physics::dynamics::{forward_kinematics, task_kinematics, RobotData};
/// use cosim_common::physics::model::RobotModel;
/// use nalgebra::DVector;
///
/// let model = RobotModel::paper_3r(); // a planar task: m = 2 rows (x, y)
/// let mut data = RobotData::new(&model);
/// let q = DVector::from_vec(vec![-0.95, 1.2, 0.89]);
/// let qd = DVector::from_vec(vec![0.4, -0.3, 0.2]);
/// task_kinematics(&model, &mut data, &q, &qd);
/// let (jac, xdot) = (data.jac.clone(), data.xdot.clone());
/// assert_eq!(jac.shape(), (2, 3));
/// // J q̇ is the tip's velocity: the tip's motion over a short time, by central differences.
/// let h = 1e-6;
/// let ahead = *forward_kinematics(&model, &mut data, &(&q + &qd * h));
/// let behind = *forward_kinematics(&model, &mut data, &(&q - &qd * h));
/// for r in 0..2 {
///     let fd = (ahead[r] - behind[r]) / (2.0 * h);
///     assert!((xdot[r] - fd).abs() < 1e-8, "row {r}: {} vs {fd}", xdot[r]);
///     assert!((xdot[r] - (jac.row(r) * &qd)[0]).abs() < 1e-14);
/// }
/// ```
pub fn task_kinematics(
    model: &RobotModel,
    data: &mut RobotData,
    q: &DVector<f64>,
    qd: &DVector<f64>,
) {
    forward_kinematics(model, data, q);
    let n = model.dof();
    let joints = &model.joints()[..n];
    let qd = &qd.as_slice()[..n];
    let (origins, axes) = (&data.origin[..=n], &data.axis[..n]);
    let (omega, origin_vel) = (&mut data.omega[..n], &mut data.origin_vel[..=n]);
    let (mut w, mut v, mut o_prev) = (Vector3::zeros(), Vector3::zeros(), Vector3::zeros());
    for i in 0..n {
        let o = origins[i];
        let z = axes[i];
        v += w.cross(&(o - o_prev));
        match joints[i].kind {
            JointKind::Revolute => w += z * qd[i],
            JointKind::Prismatic => v += z * qd[i],
        }
        omega[i] = w;
        origin_vel[i] = v;
        o_prev = o;
    }
    let p = data.p;
    let pd = v + w.cross(&(p - o_prev));
    origin_vel[n] = pd;
    data.pdot = pd;
    data.tip_omega = w;
    // Column j of the 6-row Jacobians is contiguous (linear x, y, z, angular x, y, z).
    let j6 = &mut data.jac6.as_mut_slice()[..6 * n];
    let j6d = &mut data.jac6_dot.as_mut_slice()[..6 * n];
    let mut w_parent = Vector3::zeros();
    for j in 0..n {
        let z = axes[j];
        let zd = w_parent.cross(&z);
        let (lin, ang, lin_d, ang_d) = match joints[j].kind {
            JointKind::Revolute => {
                let r = p - origins[j];
                let rd = pd - origin_vel[j];
                (z.cross(&r), z, zd.cross(&r) + z.cross(&rd), zd)
            }
            JointKind::Prismatic => (z, Vector3::zeros(), zd, Vector3::zeros()),
        };
        let (c, cd) = (&mut j6[6 * j..6 * j + 6], &mut j6d[6 * j..6 * j + 6]);
        c[..3].copy_from_slice(lin.as_slice());
        c[3..].copy_from_slice(ang.as_slice());
        cd[..3].copy_from_slice(lin_d.as_slice());
        cd[3..].copy_from_slice(ang_d.as_slice());
        w_parent = omega[j];
    }
    // The task rows, and J q̇, J̇ q̇ summed over j in order.
    let rows = model.task_space().rows();
    let m = rows.len();
    let (jac, jac_dot) = (data.jac.as_mut_slice(), data.jac_dot.as_mut_slice());
    let (mut x, mut xd) = ([0.0; 6], [0.0; 6]);
    for j in 0..n {
        let (c, cd) = (&j6[6 * j..6 * j + 6], &j6d[6 * j..6 * j + 6]);
        let (t, td) = (&mut jac[m * j..m * j + m], &mut jac_dot[m * j..m * j + m]);
        for (r, &row) in rows.iter().enumerate() {
            let (a, b) = (c[row], cd[row]);
            t[r] = a;
            td[r] = b;
            x[r] += a * qd[j];
            xd[r] += b * qd[j];
        }
    }
    data.xdot.as_mut_slice()[..m].copy_from_slice(&x[..m]);
    data.jdot_qdot.as_mut_slice()[..m].copy_from_slice(&xd[..m]);
}

/// Recursive Newton–Euler inverse dynamics: τ = M(q) q̈ + h(q, q̇), gravity included, stored
/// in `data.tau`. O(n).
///
/// The torque that gives the arm the acceleration q̈ at (q, q̇): a computed-torque law is one
/// call with its reference acceleration as q̈, and with q̇ = q̈ = 0 it is the gravity torque
/// g(q), the gradient of the potential energy (checked here against [`energy`] at q̇ = 0):
///
/// ```
/// use cosim_common::physics::dynamics::{energy, rnea, RobotData};
/// use cosim_common::physics::model::RobotModel;
/// use nalgebra::DVector;
///
/// let model = RobotModel::uniform_chain(4).unwrap(); // vertical: g = (0, −9.81) m/s²
/// let mut data = RobotData::new(&model);
/// let zero = DVector::zeros(4);
/// let q = DVector::from_vec(vec![0.3, 0.6, 0.6, 0.4]);
/// let g = rnea(&model, &mut data, &q, &zero, &zero).clone();
/// let h = 1e-6;
/// for i in 0..4 {
///     let mut up = q.clone();
///     up[i] += h;
///     let mut down = q.clone();
///     down[i] -= h;
///     let dv = (energy(&model, &mut data, &up, &zero) - energy(&model, &mut data, &down, &zero))
///         / (2.0 * h);
///     assert!((g[i] - dv).abs() < 1e-6, "joint {i}: g = {}, dV/dq = {dv}", g[i]);
/// }
/// assert!(g[0] > 50.0); // joint 1 carries the arm's weight (40 kg) against gravity
/// ```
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
/// z q̈ terms, exact zeros, are skipped, so results equal those with a zero vector). Writes
/// `data.tau`.
///
/// Forward: angular velocity ω_i and acceleration α_i of each body and the linear acceleration
/// of its origin, with gravity entering as an upward acceleration of the base. Backward: the
/// force f_i and moment n_i (about o_i) that body i−1 exerts on body i; τ_i = z_i·n_i
/// (revolute) or z_i·f_i (prismatic).
fn rnea_passes(
    model: &RobotModel,
    data: &mut RobotData,
    qd: &DVector<f64>,
    qdd: Option<&DVector<f64>>,
) {
    let n = model.dof();
    let (joints, bodies) = (&model.joints()[..n], &model.bodies()[..n]);
    let qd = &qd.as_slice()[..n];
    let qdd = qdd.map(|v| &v.as_slice()[..n]);
    let (origins, axes, coms) = (&data.origin[..=n], &data.axis[..n], &data.com[..n]);
    let (rn_omega, alpha) = (&mut data.rn_omega[..n], &mut data.alpha[..n]);
    let acc_com = &mut data.acc_com[..n];
    let (mut w, mut al, mut a) = (Vector3::zeros(), Vector3::zeros(), -model.gravity());
    let mut o_prev = Vector3::zeros();
    for i in 0..n {
        let o = origins[i];
        let z = axes[i];
        let r = o - o_prev;
        a += al.cross(&r) + w.cross(&w.cross(&r));
        let zqd = z * qd[i];
        // With q̈ = 0 the z q̈_i terms are exact zeros and skipped.
        match (joints[i].kind, qdd) {
            (JointKind::Revolute, Some(qdd)) => {
                al += z * qdd[i] + w.cross(&zqd);
                w += zqd;
            }
            (JointKind::Revolute, None) => {
                al += w.cross(&zqd);
                w += zqd;
            }
            (JointKind::Prismatic, Some(qdd)) => {
                a += z * qdd[i] + w.cross(&zqd) * 2.0;
            }
            (JointKind::Prismatic, None) => {
                a += w.cross(&zqd) * 2.0;
            }
        }
        let rc = coms[i] - o;
        rn_omega[i] = w;
        alpha[i] = al;
        acc_com[i] = a + al.cross(&rc) + w.cross(&w.cross(&rc));
        o_prev = o;
    }
    let inertias = &data.inertia[..n];
    let tau = &mut data.tau.as_mut_slice()[..n];
    let (mut f, mut nm) = (Vector3::zeros(), Vector3::zeros());
    for i in (0..n).rev() {
        let o = origins[i];
        let f_in = acc_com[i] * bodies[i].mass;
        let iw = &inertias[i];
        let w = rn_omega[i];
        // Moment of the outboard force about o_i, then this body's own terms.
        if i + 1 < n {
            nm += (origins[i + 1] - o).cross(&f);
        }
        nm += iw * alpha[i] + w.cross(&(iw * w)) + (coms[i] - o).cross(&f_in);
        f += f_in;
        tau[i] = match joints[i].kind {
            JointKind::Revolute => axes[i].dot(&nm),
            JointKind::Prismatic => axes[i].dot(&f),
        };
    }
}

/// Nonlinear effects h(q, q̇) (Coriolis, centrifugal and gravity torque), stored in `data.h`.
/// The same as [`rnea`] with q̈ = 0; with [`crba`], τ = M q̈ + h for a law that needs M and h
/// apart.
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
/// M is symmetric positive definite, and column i is the torque that accelerates joint i
/// alone at 1 rad/s² from rest, gravity taken off: M e_i = rnea(q, 0, e_i) − rnea(q, 0, 0).
///
/// ```
/// use cosim_common::physics::dynamics::{crba, rnea, RobotData};
/// use cosim_common::physics::model::RobotModel;
/// use nalgebra::DVector;
///
/// let model = RobotModel::uniform_chain(4).unwrap();
/// let mut data = RobotData::new(&model);
/// let q = DVector::from_vec(vec![0.3, 0.6, 0.6, 0.4]);
/// let m = crba(&model, &mut data, &q).clone();
/// assert_eq!(m, m.transpose());
/// assert!(m.clone().cholesky().is_some(), "positive definite");
/// let zero = DVector::zeros(4);
/// let g = rnea(&model, &mut data, &q, &zero, &zero).clone();
/// for i in 0..4 {
///     let mut e = DVector::zeros(4);
///     e[i] = 1.0;
///     let column = rnea(&model, &mut data, &q, &zero, &e) - &g;
///     assert!((column - m.column(i)).amax() < 1e-12, "column {i}");
/// }
/// ```
pub fn crba<'d>(model: &RobotModel, data: &'d mut RobotData, q: &DVector<f64>) -> &'d DMatrix<f64> {
    forward_kinematics(model, data, q);
    crba_from_kinematics(model, data)
}

/// [`crba`] at the configuration whose positions are already in `data`: call it after
/// [`forward_kinematics`] (or [`task_kinematics`]) at the same q. Stored in `data.m`. O(n²).
///
/// The composite inertia of bodies i … n about the world origin is kept as (Ī, h, m): Ī the
/// rotational inertia about the origin, h = Σ m_k c_k, m = Σ m_k. Applied to joint i's spatial
/// axis S_i = (ω; v) it gives the force (Ī ω + h × v; m v − h × ω), and
/// M_ji = S_j · (that force) for j ≤ i.
pub fn crba_from_kinematics<'d>(model: &RobotModel, data: &'d mut RobotData) -> &'d DMatrix<f64> {
    with_small_dof!(model.dof(), |n| crba_body(model, data, n));
    &data.m
}

/// [`crba_from_kinematics`] for n joints.
#[inline(always)]
fn crba_body(model: &RobotModel, data: &mut RobotData, n: usize) {
    let bodies = &model.bodies()[..n];
    let (coms, inertias) = (&data.com[..n], &data.inertia[..n]);
    let (s_ang, s_lin) = (&data.s_ang[..n], &data.s_lin[..n]);
    // Column-major: column i holds M_ji for j = 0..n, contiguous.
    let m = &mut data.m.as_mut_slice()[..n * n];
    let (mut ic, mut hc, mut mc) = (Matrix3::zeros(), Vector3::zeros(), 0.0);
    for i in (0..n).rev() {
        let c = coms[i];
        let mass = bodies[i].mass;
        ic += inertias[i]
            + (Matrix3::from_diagonal_element(c.norm_squared()) - c * c.transpose()) * mass;
        hc += c * mass;
        mc += mass;
        let (w, v) = (s_ang[i], s_lin[i]);
        let fn_ = ic * w + hc.cross(&v);
        let ff = v * mc - hc.cross(&w);
        let col = &mut m[i * n..i * n + i + 1];
        for ((x, sa), sl) in col.iter_mut().zip(&s_ang[..=i]).zip(&s_lin[..=i]) {
            *x = sa.dot(&fn_) + sl.dot(&ff);
        }
    }
    // The strict lower triangle from the upper one (M_ij = M_ji).
    for j in 0..n {
        for i in j + 1..n {
            m[j * n + i] = m[i * n + j];
        }
    }
}

/// Forward dynamics q̈ = M(q)⁻¹ (τ − h(q, q̇)), stored in `data.qdd` (also leaves M, its
/// Cholesky factor and h in `data`). The same as [`forward_dynamics_prepare`] followed by
/// [`forward_dynamics_solve`]. O(n³) (the factorisation), O(n²) without it.
///
/// The inverse of [`rnea`] (what the plant integrates; a law can use it to predict the
/// motion its torque gives):
///
/// ```
/// use cosim_common::physics::dynamics::{forward_dynamics, rnea, RobotData};
/// use cosim_common::physics::model::RobotModel;
/// use nalgebra::DVector;
///
/// let model = RobotModel::uniform_chain(4).unwrap();
/// let mut data = RobotData::new(&model);
/// let q = DVector::from_vec(vec![0.3, 0.6, 0.6, 0.4]);
/// let qd = DVector::from_vec(vec![0.5, -0.2, 0.1, 0.3]);
/// let qdd = DVector::from_vec(vec![1.0, -2.0, 0.5, 3.0]);
/// let tau = rnea(&model, &mut data, &q, &qd, &qdd).clone();
/// let back = forward_dynamics(&model, &mut data, &q, &qd, &tau).unwrap();
/// assert!((back - &qdd).amax() < 1e-10);
/// ```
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

/// Kinetic energy ½ q̇ᵀ M q̇ plus potential energy −Σ m_k g·c_k (zero at the world origin), J.
/// Allocates nothing.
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
    let g = model.gravity();
    let potential: f64 = model
        .bodies()
        .iter()
        .zip(&data.com)
        .map(|(b, c)| -b.mass * g.dot(c))
        .sum();
    kinetic + potential
}

/// J⁺ = Jᵀ (J Jᵀ)⁻¹ and the Cholesky factor of J Jᵀ, stored in `data` (needs
/// [`task_kinematics`] at the same state first). Fails when J J ᵀ is not positive definite.
pub fn task_pinv(model: &RobotModel, data: &mut RobotData) -> Result<(), DynamicsError> {
    let (n, m) = (model.dof(), model.task_dim());
    if m > n {
        // J Jᵀ has rank ≤ n < m.
        return Err(DynamicsError::Singular {
            manipulability: 0.0,
        });
    }
    with_task_dim!(m, |m| task_pinv_body(data, n, m))
}

/// [`task_pinv`] for n joints and m ≤ n task rows.
#[inline(always)]
fn task_pinv_body(data: &mut RobotData, n: usize, m: usize) -> Result<(), DynamicsError> {
    // The lower triangle of J Jᵀ, each entry summed over j in order (the factorisation reads
    // only the lower triangle and zeroes the upper one).
    {
        let jac = &data.jac.as_slice()[..m * n];
        let jjt = &mut data.jjt_chol.as_mut_slice()[..m * m];
        jjt.fill(0.0);
        for col in jac.chunks_exact(m) {
            for b in 0..m {
                let cb = col[b];
                for (x, ca) in jjt[b * m + b..b * m + m].iter_mut().zip(&col[b..]) {
                    *x += ca * cb;
                }
            }
        }
    }
    if m > 1 && !linalg::cholesky_mut(&mut data.jjt_chol) {
        return Err(DynamicsError::Singular {
            manipulability: 0.0,
        });
    }
    if m == 1 {
        let x = data.jjt_chol[(0, 0)];
        if !(x > 0.0 && x.is_finite()) {
            return Err(DynamicsError::Singular {
                manipulability: 0.0,
            });
        }
        data.jjt_chol[(0, 0)] = x.sqrt();
    }
    // K = (J Jᵀ)⁻¹ column by column (L Lᵀ k_c = e_c), then J⁺ = Jᵀ K.
    {
        let l = &data.jjt_chol.as_slice()[..m * m];
        let k = &mut data.k.as_mut_slice()[..m * m];
        for (c, kc) in k.chunks_exact_mut(m).enumerate() {
            kc.fill(0.0);
            kc[c] = 1.0;
            solve_lower_upper(l, kc);
        }
    }
    tr_mul(
        data.jac.as_slice(),
        data.k.as_slice(),
        data.jac_pinv.as_mut_slice(),
        (m, n),
        false,
    );
    let mut det = 1.0;
    for a in 0..m {
        det *= data.jjt_chol[(a, a)];
    }
    data.manipulability = det;
    Ok(())
}

/// Solves L Lᵀ x = b in place for the m × m factor `l` (column-major, m = `b.len()`).
#[inline(always)]
fn solve_lower_upper(l: &[f64], b: &mut [f64]) {
    let m = b.len();
    for k in 0..m {
        let col = &l[k * m..k * m + m];
        let yk = b[k] / col[k];
        b[k] = yk;
        for (bi, lik) in b[k + 1..].iter_mut().zip(&col[k + 1..]) {
            *bi -= lik * yk;
        }
    }
    for i in (0..m).rev() {
        let col = &l[i * m..i * m + m];
        let mut s = b[i];
        for (lki, bk) in col[i + 1..].iter().zip(&b[i + 1..]) {
            s -= lki * bk;
        }
        b[i] = s / col[i];
    }
}

/// `out ← aᵀ b` (or `out ← aᵀ b + out` with `accumulate`) for `a` m × n and `b` m × m, all
/// column-major (`out` n × m): every entry is its m products summed in order from zero, then
/// added to the old entry, as nalgebra's `gemm_tr` does for m < 8.
#[inline(always)]
fn tr_mul(a: &[f64], b: &[f64], out: &mut [f64], (m, n): (usize, usize), accumulate: bool) {
    debug_assert!(m < 8);
    let (a, b, out) = (&a[..m * n], &b[..m * m], &mut out[..n * m]);
    for (bc, oc) in b.chunks_exact(m).zip(out.chunks_exact_mut(n)) {
        for (aj, o) in a.chunks_exact(m).zip(oc) {
            let mut s = 0.0;
            for (x, y) in aj.iter().zip(bc) {
                s += x * y;
            }
            *o = if accumulate { s + *o } else { s };
        }
    }
}

/// Column j of ∂J₆/∂q_i and of its time derivative, as 6-vectors (linear; angular), from the
/// columns i and j of J₆ and J̇₆ (`ci`, `cj`, `cid`, `cjd`; linear then angular). Only the
/// linear halves are computed unless `angular` (they are all a position task uses).
///
/// For i ≤ j and joint i revolute both z_j and p − o_j turn with joint i: the column turns,
/// ∂J_j/∂q_i = z_i × J_j (each half). For i > j only p moves, by J_i's linear part:
/// ∂J_j/∂q_i = (J_j,ang × J_i,lin; 0). A prismatic joint i ≤ j changes nothing.
#[inline(always)]
fn jacobian_derivative(
    i_le_j: bool,
    i_revolute: bool,
    angular: bool,
    (ci, cid): (&[f64; 6], &[f64; 6]),
    (cj, cjd): (&[f64; 6], &[f64; 6]),
) -> ([f64; 6], [f64; 6]) {
    let v = |c: &[f64; 6], off: usize| Vector3::new(c[off], c[off + 1], c[off + 2]);
    let (mut h, mut hd) = ([0.0; 6], [0.0; 6]);
    let mut put = |off: usize, a: Vector3<f64>, ad: Vector3<f64>| {
        h[off..off + 3].copy_from_slice(a.as_slice());
        hd[off..off + 3].copy_from_slice(ad.as_slice());
    };
    if i_le_j {
        if i_revolute {
            let (zi, zdi) = (v(ci, 3), v(cid, 3));
            let (jl, jld) = (v(cj, 0), v(cjd, 0));
            put(0, zi.cross(&jl), zdi.cross(&jl) + zi.cross(&jld));
            if angular {
                let (ja, jad) = (v(cj, 3), v(cjd, 3));
                put(3, zi.cross(&ja), zdi.cross(&ja) + zi.cross(&jad));
            }
        }
    } else {
        let (ja, jad) = (v(cj, 3), v(cjd, 3));
        let (il, ild) = (v(ci, 0), v(cid, 0));
        put(0, ja.cross(&il), jad.cross(&il) + ja.cross(&ild));
    }
    (h, hd)
}

/// Manipulability m(q) = sqrt(det(J Jᵀ)), its gradient ∇m and d/dt ∇m along q̇, stored in
/// `data` (needs [`task_kinematics`] at the same state first; computes [`task_pinv`]). O(m n²).
///
/// With K = (J Jᵀ)⁻¹ and H_i = ∂J/∂q_i: ∂m/∂q_i = m tr(Jᵀ K H_i) = m Σ_j H_i,j · (J⁺)_j
/// (J⁺ = Jᵀ K, rows j); its time derivative uses K̇ = −K (J̇Jᵀ + JJ̇ᵀ) K and Ḣ_i.
pub fn manipulability(
    model: &RobotModel,
    data: &mut RobotData,
    qd: &DVector<f64>,
) -> Result<f64, DynamicsError> {
    let (n, m) = (model.dof(), model.task_dim());
    if let Err(e) = task_pinv(model, data) {
        data.manipulability = 0.0;
        return Err(e);
    }
    let w = data.manipulability;
    if !(w > 0.0 && w.is_finite()) {
        data.manipulability = 0.0;
        return Err(DynamicsError::Singular {
            manipulability: 0.0,
        });
    }
    with_task_dim!(m, |m| manipulability_body(model, data, qd, n, m));
    Ok(w)
}

/// The gradient part of [`manipulability`] (after [`task_pinv`]), for n joints and m task rows.
#[inline(always)]
fn manipulability_body(
    model: &RobotModel,
    data: &mut RobotData,
    qd: &DVector<f64>,
    n: usize,
    m: usize,
) {
    let w = data.manipulability;
    // Ȧ = J̇Jᵀ + JJ̇ᵀ, each entry summed over j in order.
    {
        let (jac, jd) = (
            &data.jac.as_slice()[..m * n],
            &data.jac_dot.as_slice()[..m * n],
        );
        let a_dot = &mut data.a_dot.as_mut_slice()[..m * m];
        a_dot.fill(0.0);
        for (c, cd) in jac.chunks_exact(m).zip(jd.chunks_exact(m)) {
            for b in 0..m {
                let (cb, cdb) = (c[b], cd[b]);
                for ((x, ca), cda) in a_dot[b * m..b * m + m].iter_mut().zip(c).zip(cd) {
                    *x += cda * cb + ca * cdb;
                }
            }
        }
    }
    // K̇ = −K Ȧ K: for each (a, b) the terms (K_ac Ȧ_cd) K_db are summed over c, then d, in that
    // order (as the quadruple loop it replaces), the product K_ac Ȧ_cd formed once for every b.
    {
        let k = &data.k.as_slice()[..m * m];
        let a_dot = &data.a_dot.as_slice()[..m * m];
        // Row d of K, contiguous: kt[d * m + b] = K_db.
        let mut kt = [0.0; 36];
        for d in 0..m {
            for b in 0..m {
                kt[d * m + b] = k[b * m + d];
            }
        }
        let k_dot = &mut data.k_dot.as_mut_slice()[..m * m];
        for a in 0..m {
            let mut s = [0.0; 6];
            for c in 0..m {
                let kac = k[c * m + a];
                for d in 0..m {
                    let p = kac * a_dot[d * m + c];
                    for (sb, kdb) in s[..m].iter_mut().zip(&kt[d * m..d * m + m]) {
                        *sb += p * kdb;
                    }
                }
            }
            for b in 0..m {
                k_dot[b * m + a] = -s[b];
            }
        }
    }
    // J̇ᵀK + JᵀK̇.
    tr_mul(
        data.jac_dot.as_slice(),
        data.k.as_slice(),
        data.jk_dot.as_mut_slice(),
        (m, n),
        false,
    );
    tr_mul(
        data.jac.as_slice(),
        data.k_dot.as_slice(),
        data.jk_dot.as_mut_slice(),
        (m, n),
        true,
    );
    let rows = &model.task_space().rows()[..m];
    let angular = m > 3;
    let joints = &model.joints()[..n];
    let (j6, j6d) = (
        &data.jac6.as_slice()[..6 * n],
        &data.jac6_dot.as_slice()[..6 * n],
    );
    let col = |s: &'_ [f64], j: usize| -> [f64; 6] {
        let mut c = [0.0; 6];
        c.copy_from_slice(&s[6 * j..6 * j + 6]);
        c
    };
    let (pinv, jk_dot) = (
        &data.jac_pinv.as_slice()[..n * m],
        &data.jk_dot.as_slice()[..n * m],
    );
    // Row j of J⁺ and of J̇ᵀK + JᵀK̇ side by side, contiguous: pj_rows[j][r] = (J⁺_jr, ·_jr).
    let pj_rows = &mut data.pinv_rows[..n];
    for (j, row) in pj_rows.iter_mut().enumerate() {
        for r in 0..m {
            row[r] = (pinv[r * n + j], jk_dot[r * n + j]);
        }
    }
    let (grad, grad_dot) = (
        &mut data.manip_grad.as_mut_slice()[..n],
        &mut data.manip_grad_dot.as_mut_slice()[..n],
    );
    let scratch = &mut data.scratch.as_mut_slice()[..n];
    for i in 0..n {
        let (ci, cid) = (col(j6, i), col(j6d, i));
        let i_revolute = joints[i].kind == JointKind::Revolute;
        let (mut g, mut gd) = (0.0, 0.0);
        for j in 0..n {
            let (cj, cjd) = (col(j6, j), col(j6d, j));
            let (h, hd) =
                jacobian_derivative(i <= j, i_revolute, angular, (&ci, &cid), (&cj, &cjd));
            for (&row, &(pj, kj)) in rows.iter().zip(&pj_rows[j]) {
                g += h[row] * pj;
                gd += hd[row] * pj + h[row] * kj;
            }
        }
        grad[i] = w * g;
        // Stash g; ẇ is known only after the full gradient.
        grad_dot[i] = g;
        scratch[i] = w * gd;
    }
    let wdot = data.manip_grad.dot(qd);
    for i in 0..n {
        data.manip_grad_dot[i] = wdot * data.manip_grad_dot[i] + data.scratch[i];
    }
}

/// The rotation vector θ·u of a rotation matrix (its matrix logarithm), |θ| ≤ π.
pub fn rotation_log(r: &Matrix3<f64>) -> Vector3<f64> {
    let v = Vector3::new(
        r[(2, 1)] - r[(1, 2)],
        r[(0, 2)] - r[(2, 0)],
        r[(1, 0)] - r[(0, 1)],
    );
    let cos = ((r.trace() - 1.0) * 0.5).clamp(-1.0, 1.0);
    let sin = 0.5 * v.norm();
    let theta = sin.atan2(cos);
    if theta < 1e-8 {
        // θ/sin θ → 1.
        return v * 0.5;
    }
    if std::f64::consts::PI - theta > 1e-6 {
        return v * (theta / (2.0 * sin));
    }
    // Near π: the axis from the diagonal of (R + I)/2 = u uᵀ (up to sin terms).
    let b = (r + Matrix3::identity()) * 0.5;
    let k = (0..3)
        .max_by(|&a, &c| b[(a, a)].total_cmp(&b[(c, c)]))
        .unwrap_or(0);
    let mut u = b.column(k).into_owned() / b[(k, k)].max(f64::MIN_POSITIVE).sqrt();
    u /= u.norm();
    if u.dot(&v) < 0.0 {
        u = -u;
    }
    u * theta
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::model::Link;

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
            RobotModel::planar("c9", vec![link; 9], [0.0, -9.81], vec![None; 9]).unwrap(),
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

    #[test]
    fn axis_rotation_matches_rodrigues_for_principal_axes() {
        for axis in [Vector3::x(), Vector3::y(), Vector3::z(), -Vector3::y()] {
            let r = axis_rotation(&axis, 0.7);
            let reference =
                nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), 0.7);
            assert!((r - reference.matrix()).abs().max() < 1e-15, "{axis:?}");
        }
        let axis = Vector3::new(1.0, 2.0, -0.5).normalize();
        let reference =
            nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), -1.3);
        assert!(
            (axis_rotation(&axis, -1.3) - reference.matrix())
                .abs()
                .max()
                < 1e-15
        );
    }

    #[test]
    fn rotation_log_inverts_the_exponential() {
        for (axis, angle) in [
            (Vector3::new(1.0, 2.0, 3.0), 0.4),
            (Vector3::new(0.0, 0.0, 1.0), 1e-10),
            (Vector3::new(-1.0, 0.5, 0.2), 3.0),
            (Vector3::new(0.3, -0.2, 0.9), std::f64::consts::PI - 1e-9),
        ] {
            let u = axis.normalize();
            let r = axis_rotation(&u, angle);
            let v = rotation_log(&r);
            assert!((v - u * angle).norm() < 1e-7, "{axis:?} {angle}: {v:?}");
        }
    }
}
