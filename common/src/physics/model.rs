//! The immutable robot description.
//!
//! (About 800 lines of code and its tests: the model, its checks and the planar and URDF
//! builders share one set of invariants, stated once here.)
//!
//! A [`RobotModel`] is a fixed-base serial chain of revolute and prismatic joints in space. Joint
//! i (1-based) has a frame placed in the frame of body i−1 (body 0 is the world) by a constant
//! rotation and translation, and moves along or about a unit axis given in that joint frame;
//! body i's frame is the joint frame moved by q_i. Each body has a mass, a centre of mass and a
//! 3×3 rotational inertia about its centre of mass, both in its own frame. The task frame (the
//! "tip") sits at a constant placement in the last body's frame. This is the URDF convention
//! (joint origin xyz/rpy, axis, link inertial) after fixed joints have been merged.
//!
//! A planar arm ([`RobotModel::planar`], the paper's Table 1 and `[[robot.link]]` in a
//! configuration) is the special case with every axis along z and every link along its frame's
//! x axis: it runs through the same code as every other arm. Per-step buffers live in
//! [`crate::physics::dynamics::RobotData`], never here.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// Largest number of joints a model may have. Runs are further limited by the wire format to
/// [`crate::msg::MAX_DOF`] joints (checked by the configuration); longer chains serve the
/// dynamics benchmarks.
pub const MAX_LINKS: usize = 64;

/// One link of a planar serial chain (SI units); see [`RobotModel::planar`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Link {
    /// Distance from this link's joint to the next joint (or the tip), m.
    pub length: f64,
    /// Distance from this link's joint to its centre of mass, along the link, m.
    pub com: f64,
    /// Mass, kg.
    pub mass: f64,
    /// Rotational inertia about the centre of mass, about z, kg·m².
    pub inertia: f64,
}

/// Feasible actuator torque (or force, for a prismatic joint) interval of one joint.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TorqueLimit {
    /// Lowest torque the actuator can apply, N·m (N).
    pub lower: f64,
    /// Highest torque the actuator can apply, N·m (N).
    pub upper: f64,
}

impl TorqueLimit {
    /// Clamps `tau` into the interval; returns the clamped value and whether it was outside.
    #[inline]
    pub fn clamp(&self, tau: f64) -> (f64, bool) {
        if tau > self.upper {
            (self.upper, true)
        } else if tau < self.lower {
            (self.lower, true)
        } else {
            (tau, false)
        }
    }
}

/// How a joint moves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum JointKind {
    /// Rotation about the axis by q rad.
    Revolute,
    /// Translation along the axis by q m.
    Prismatic,
}

/// One joint: its placement in the parent body, its axis and its limits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Joint {
    /// Name (from the URDF, or `joint<i>`); not part of the model hash.
    pub name: String,
    /// Revolute or prismatic.
    pub kind: JointKind,
    /// Rotation of the joint frame relative to the parent body frame.
    pub rotation: Matrix3<f64>,
    /// Position of the joint frame origin in the parent body frame, m.
    pub translation: Vector3<f64>,
    /// Unit axis of motion in the joint frame.
    pub axis: Vector3<f64>,
    /// Position range `[lower, upper]`, rad or m (`None`: unbounded). The plant reports a
    /// state outside it; it does not simulate an end stop.
    pub position_limit: Option<[f64; 2]>,
    /// Largest speed, rad/s or m/s (`None`: unbounded). Reported by the plant, not enforced.
    pub velocity_limit: Option<f64>,
}

/// The rigid body moved by one joint.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Body {
    /// Mass, kg (≥ 0).
    pub mass: f64,
    /// Centre of mass in the body frame, m.
    pub com: Vector3<f64>,
    /// Rotational inertia about the centre of mass, in the body frame, kg·m² (symmetric,
    /// positive semi-definite).
    pub inertia: Matrix3<f64>,
}

/// Which coordinates of the tip frame the task controls.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum TaskSpace {
    /// Tip position in the world x-y plane, m = 2 (planar arms moving in that plane).
    #[default]
    Planar,
    /// Tip position in space, m = 3.
    Position,
    /// Tip position and orientation, m = 6 (rows: linear x, y, z, then angular x, y, z).
    Pose,
}

impl TaskSpace {
    /// Task dimension m.
    #[inline]
    pub fn dim(self) -> usize {
        match self {
            TaskSpace::Planar => 2,
            TaskSpace::Position => 3,
            TaskSpace::Pose => 6,
        }
    }

    /// Name as written in a configuration.
    pub fn name(self) -> &'static str {
        match self {
            TaskSpace::Planar => "planar",
            TaskSpace::Position => "position",
            TaskSpace::Pose => "pose",
        }
    }

    /// Row indices of the 6-row geometric Jacobian (linear xyz, angular xyz) the task uses.
    #[inline]
    pub fn rows(self) -> &'static [usize] {
        match self {
            TaskSpace::Planar => &[0, 1],
            TaskSpace::Position => &[0, 1, 2],
            TaskSpace::Pose => &[0, 1, 2, 3, 4, 5],
        }
    }
}

/// A model that cannot be simulated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelError {
    /// Too few or too many joints.
    #[error("a robot needs {min} to {max} joints, got {got}")]
    DofOutOfRange {
        /// Joints given.
        got: usize,
        /// Smallest supported count (2 for a planar link list).
        min: usize,
        /// Largest supported count.
        max: usize,
    },
    /// A planar link parameter breaks a physical rule.
    #[error("link {link}: {field} = {value} is invalid: {rule}")]
    BadLink {
        /// 1-based link index.
        link: usize,
        /// Field name.
        field: &'static str,
        /// Value given.
        value: f64,
        /// The rule it breaks.
        rule: &'static str,
    },
    /// A joint or body parameter breaks a rule.
    #[error("joint {joint} ({name}): {problem}")]
    BadJoint {
        /// 1-based joint index.
        joint: usize,
        /// Joint name.
        name: String,
        /// What is wrong.
        problem: String,
    },
    /// A torque limit with lower > upper or a non-finite bound.
    #[error(
        "joint {joint}: torque limit [{lower}, {upper}] is invalid: need finite lower < upper"
    )]
    BadLimit {
        /// 1-based joint index.
        joint: usize,
        /// Lower bound given.
        lower: f64,
        /// Upper bound given.
        upper: f64,
    },
    /// A list does not have one entry per joint.
    #[error("{got} {what} given for {dof} joints")]
    Count {
        /// What was counted.
        what: &'static str,
        /// Entries given.
        got: usize,
        /// Joints in the model.
        dof: usize,
    },
    /// Gravity or tip placement with a non-finite component.
    #[error("{0} must be finite")]
    NotFinite(&'static str),
    /// The task space does not suit the chain.
    #[error("task space {task:?}: {problem}")]
    BadTask {
        /// The task space asked for.
        task: &'static str,
        /// Why it does not suit.
        problem: String,
    },
}

/// Everything a spatial model is built from; see [`RobotModel::from_parts`].
#[derive(Debug, Clone, PartialEq)]
pub struct ModelParts {
    /// Free-text name (not hashed).
    pub name: String,
    /// Joints from the base outwards.
    pub joints: Vec<Joint>,
    /// The body moved by each joint.
    pub bodies: Vec<Body>,
    /// Rotation of the tip frame in the last body's frame.
    pub tip_rotation: Matrix3<f64>,
    /// Position of the tip frame in the last body's frame, m.
    pub tip_translation: Vector3<f64>,
    /// Gravity acceleration in the world frame, m/s².
    pub gravity: Vector3<f64>,
    /// What the task controls.
    pub task: TaskSpace,
    /// Per-joint actuator limits (`None`: unlimited).
    pub torque_limits: Vec<Option<TorqueLimit>>,
}

/// Immutable description of a fixed-base serial manipulator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotModel {
    name: String,
    joints: Vec<Joint>,
    bodies: Vec<Body>,
    tip_rotation: Matrix3<f64>,
    tip_translation: Vector3<f64>,
    gravity: Vector3<f64>,
    task: TaskSpace,
    torque_limits: Vec<Option<TorqueLimit>>,
    /// The planar links the model was built from, if it was (for reports and benchmarks).
    planar_links: Option<Vec<Link>>,
}

fn finite3(v: &Vector3<f64>) -> bool {
    v.iter().all(|x| x.is_finite())
}

impl RobotModel {
    /// Builds and validates a spatial model.
    ///
    /// Fails when there are no joints or more than [`MAX_LINKS`], when lists do not have one
    /// entry per joint, when a joint rotation is not orthonormal (to 1e-9) or an axis not a unit
    /// vector (to 1e-9), when a mass or inertia is negative or not finite, when an inertia
    /// tensor is not symmetric or breaks the triangle inequality, when the whole chain has no
    /// mass beyond a joint (M would be singular), when a limit is inverted, or when a planar
    /// task is asked of a chain that does not move in the x-y plane.
    pub fn from_parts(parts: ModelParts) -> Result<Self, ModelError> {
        let n = parts.joints.len();
        if n == 0 || n > MAX_LINKS {
            return Err(ModelError::DofOutOfRange {
                got: n,
                min: 1,
                max: MAX_LINKS,
            });
        }
        let count = |what, got| {
            if got == n {
                Ok(())
            } else {
                Err(ModelError::Count { what, got, dof: n })
            }
        };
        count("bodies", parts.bodies.len())?;
        count("torque limits", parts.torque_limits.len())?;
        for (i, (j, b)) in parts.joints.iter().zip(&parts.bodies).enumerate() {
            let bad = |problem: String| ModelError::BadJoint {
                joint: i + 1,
                name: j.name.clone(),
                problem,
            };
            if !(j.rotation.iter().all(|x| x.is_finite()) && finite3(&j.translation)) {
                return Err(bad("origin must be finite".into()));
            }
            let ortho = (j.rotation.transpose() * j.rotation - Matrix3::identity())
                .abs()
                .max();
            if ortho > 1e-9 || j.rotation.determinant() < 0.0 {
                return Err(bad(format!(
                    "origin rotation is not a rotation (|RᵀR − I| = {ortho:.1e})"
                )));
            }
            if !(finite3(&j.axis) && (j.axis.norm() - 1.0).abs() <= 1e-9) {
                return Err(bad(format!(
                    "axis {:?} must be a unit vector",
                    j.axis.as_slice()
                )));
            }
            if let Some([lo, hi]) = j.position_limit {
                if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                    return Err(bad(format!(
                        "position limit [{lo}, {hi}] needs finite lower < upper"
                    )));
                }
            }
            if let Some(v) = j.velocity_limit {
                if !(v.is_finite() && v > 0.0) {
                    return Err(bad(format!("velocity limit {v} must be finite and > 0")));
                }
            }
            if !finite3(&b.com) {
                return Err(bad("body centre of mass must be finite".into()));
            }
            check_inertia(b.mass, &b.inertia).map_err(|p| bad(format!("body {p}")))?;
        }
        if parts.bodies.last().is_some_and(|b| b.mass == 0.0) {
            let outboard: f64 = parts.bodies.iter().map(|b| b.mass).sum();
            if outboard == 0.0 {
                return Err(ModelError::BadJoint {
                    joint: n,
                    name: parts.joints[n - 1].name.clone(),
                    problem: "the chain has no mass: the inertia matrix would be singular".into(),
                });
            }
        }
        for (j, lim) in parts.torque_limits.iter().enumerate() {
            if let Some(lim) = lim {
                if !(lim.lower.is_finite() && lim.upper.is_finite() && lim.lower < lim.upper) {
                    return Err(ModelError::BadLimit {
                        joint: j + 1,
                        lower: lim.lower,
                        upper: lim.upper,
                    });
                }
            }
        }
        if !finite3(&parts.gravity) {
            return Err(ModelError::NotFinite("gravity"));
        }
        if !(finite3(&parts.tip_translation) && parts.tip_rotation.iter().all(|x| x.is_finite())) {
            return Err(ModelError::NotFinite("tip placement"));
        }
        if parts.task == TaskSpace::Planar {
            // Every joint frame must keep z along ±z, revolute axes along z, prismatic axes
            // in the plane, and all origins in z = 0: then the chain stays in the x-y plane.
            let mut rot = Matrix3::identity();
            let mut z0 = 0.0;
            for (i, j) in parts.joints.iter().enumerate() {
                z0 += (rot * j.translation).z;
                rot *= j.rotation;
                let zaxis = rot * Vector3::z();
                let axis = rot * j.axis;
                let ok_axis = match j.kind {
                    JointKind::Revolute => (axis.z.abs() - 1.0).abs() < 1e-12,
                    JointKind::Prismatic => axis.z.abs() < 1e-12,
                };
                if (zaxis.z.abs() - 1.0).abs() > 1e-12 || !ok_axis || z0.abs() > 1e-12 {
                    return Err(ModelError::BadTask {
                        task: "planar",
                        problem: format!(
                            "joint {} ({}) does not keep the chain in the x-y plane; use task space \"position\" or \"pose\"",
                            i + 1,
                            j.name
                        ),
                    });
                }
            }
            if parts.gravity.z != 0.0 {
                return Err(ModelError::BadTask {
                    task: "planar",
                    problem: "gravity must lie in the x-y plane".into(),
                });
            }
        }
        Ok(Self {
            name: parts.name,
            joints: parts.joints,
            bodies: parts.bodies,
            tip_rotation: parts.tip_rotation,
            tip_translation: parts.tip_translation,
            gravity: parts.gravity,
            task: parts.task,
            torque_limits: parts.torque_limits,
            planar_links: None,
        })
    }

    /// A planar chain of revolute joints about z: joint i sits at the tip of link i−1 (joint 1
    /// at the world origin) and carries link i along its frame's x axis, with centre of mass at
    /// distance `com` along the link and inertia `inertia` about it (the body tensor is
    /// `inertia`·I₃, as in `models/paper_3r.urdf`; only the z moment acts in the plane). The
    /// tip is the end of the last link; the task space is planar.
    ///
    /// Fails when there are fewer than 2 links or more than [`MAX_LINKS`], when a length, mass
    /// or inertia is not finite and positive (a centre of mass may sit anywhere on the link
    /// line, but must be finite), or when a limit is inverted.
    pub fn planar(
        name: impl Into<String>,
        links: Vec<Link>,
        gravity: [f64; 2],
        torque_limits: Vec<Option<TorqueLimit>>,
    ) -> Result<Self, ModelError> {
        if links.len() < 2 || links.len() > MAX_LINKS {
            return Err(ModelError::DofOutOfRange {
                got: links.len(),
                min: 2,
                max: MAX_LINKS,
            });
        }
        for (i, l) in links.iter().enumerate() {
            let bad = |field, value, rule| ModelError::BadLink {
                link: i + 1,
                field,
                value,
                rule,
            };
            if !(l.length.is_finite() && l.length > 0.0) {
                return Err(bad("length", l.length, "must be finite and > 0"));
            }
            if !l.com.is_finite() {
                return Err(bad("com", l.com, "must be finite"));
            }
            if !(l.mass.is_finite() && l.mass > 0.0) {
                return Err(bad("mass", l.mass, "must be finite and > 0"));
            }
            if !(l.inertia.is_finite() && l.inertia > 0.0) {
                return Err(bad("inertia", l.inertia, "must be finite and > 0"));
            }
        }
        let joints = (0..links.len())
            .map(|i| Joint {
                name: format!("joint{}", i + 1),
                kind: JointKind::Revolute,
                rotation: Matrix3::identity(),
                translation: Vector3::new(if i == 0 { 0.0 } else { links[i - 1].length }, 0.0, 0.0),
                axis: Vector3::z(),
                position_limit: None,
                velocity_limit: None,
            })
            .collect();
        let bodies = links
            .iter()
            .map(|l| Body {
                mass: l.mass,
                com: Vector3::new(l.com, 0.0, 0.0),
                inertia: Matrix3::from_diagonal_element(l.inertia),
            })
            .collect();
        let last = links[links.len() - 1].length;
        let mut model = Self::from_parts(ModelParts {
            name: name.into(),
            joints,
            bodies,
            tip_rotation: Matrix3::identity(),
            tip_translation: Vector3::new(last, 0.0, 0.0),
            gravity: Vector3::new(gravity[0], gravity[1], 0.0),
            task: TaskSpace::Planar,
            torque_limits,
        })?;
        model.planar_links = Some(links);
        Ok(model)
    }

    /// The planar 3-DOF arm of the paper's Table 1, horizontal (g = 0), joint 1 limited to
    /// ±200 N·m as in the paper's Figs. 2–3.
    pub fn paper_3r() -> Self {
        let link = |length, com, mass, inertia| Link {
            length,
            com,
            mass,
            inertia,
        };
        Self::planar(
            "paper-3r",
            vec![
                link(0.3, 0.15, 20.0, 0.15),
                link(0.25, 0.125, 10.0, 0.0521),
                link(0.2, 0.1, 10.0, 0.0333),
            ],
            [0.0, 0.0],
            vec![
                Some(TorqueLimit {
                    lower: -200.0,
                    upper: 200.0,
                }),
                None,
                None,
            ],
        )
        .expect("Table 1 parameters are valid")
    }

    /// A benchmark arm: `n` equal slender planar links (inertia m l²/12, centre of mass at
    /// mid-length) of total reach 0.75 m and total mass 40 kg, gravity (0, −9.81) m/s², no
    /// torque limits. Fails like [`RobotModel::planar`] for n outside 2..=[`MAX_LINKS`].
    pub fn uniform_chain(n: usize) -> Result<Self, ModelError> {
        let length = 0.75 / n as f64;
        let mass = 40.0 / n as f64;
        let link = Link {
            length,
            com: 0.5 * length,
            mass,
            inertia: mass * length * length / 12.0,
        };
        Self::planar(
            format!("chain-{n}"),
            vec![link; n],
            [0.0, -9.81],
            vec![None; n],
        )
    }

    /// The same model under another name (the name is not hashed).
    #[must_use]
    pub fn renamed(&self, name: impl Into<String>) -> Self {
        Self {
            name: name.into(),
            ..self.clone()
        }
    }

    /// Model name (free text from the configuration).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Number of joints n.
    #[inline]
    pub fn dof(&self) -> usize {
        self.joints.len()
    }

    /// What the task controls.
    #[inline]
    pub fn task_space(&self) -> TaskSpace {
        self.task
    }

    /// Task-space dimension m.
    #[inline]
    pub fn task_dim(&self) -> usize {
        self.task.dim()
    }

    /// Degree of redundancy r = n − m (0 when the arm is not redundant).
    #[inline]
    pub fn redundancy(&self) -> usize {
        self.dof().saturating_sub(self.task_dim())
    }

    /// The same arm with another task space (validated like [`RobotModel::from_parts`]).
    pub fn with_task_space(&self, task: TaskSpace) -> Result<Self, ModelError> {
        self.rebuilt(ModelParts {
            task,
            ..self.parts()
        })
    }

    /// Everything the model was built from.
    pub fn parts(&self) -> ModelParts {
        ModelParts {
            name: self.name.clone(),
            joints: self.joints.clone(),
            bodies: self.bodies.clone(),
            tip_rotation: self.tip_rotation,
            tip_translation: self.tip_translation,
            gravity: self.gravity,
            task: self.task,
            torque_limits: self.torque_limits.clone(),
        }
    }

    /// [`RobotModel::from_parts`] on changed parts, keeping the planar link list.
    fn rebuilt(&self, parts: ModelParts) -> Result<Self, ModelError> {
        let mut m = Self::from_parts(parts)?;
        m.planar_links = self.planar_links.clone();
        Ok(m)
    }

    /// The joints, base first.
    pub fn joints(&self) -> &[Joint] {
        &self.joints
    }

    /// The bodies, base first (body i is moved by joint i).
    pub fn bodies(&self) -> &[Body] {
        &self.bodies
    }

    /// The planar links the model was built from by [`RobotModel::planar`], if it was.
    pub fn planar_links(&self) -> Option<&[Link]> {
        self.planar_links.as_deref()
    }

    /// Rotation of the tip frame in the last body's frame.
    pub fn tip_rotation(&self) -> &Matrix3<f64> {
        &self.tip_rotation
    }

    /// Position of the tip frame in the last body's frame, m.
    pub fn tip_translation(&self) -> &Vector3<f64> {
        &self.tip_translation
    }

    /// Gravity acceleration in the world frame, m/s².
    pub fn gravity(&self) -> Vector3<f64> {
        self.gravity
    }

    /// Total mass of the moving bodies, kg.
    pub fn total_mass(&self) -> f64 {
        self.bodies.iter().map(|b| b.mass).sum()
    }

    /// Per-joint torque limits (`None`: unlimited).
    pub fn torque_limits(&self) -> &[Option<TorqueLimit>] {
        &self.torque_limits
    }

    /// True when at least one joint has a torque limit.
    pub fn has_torque_limits(&self) -> bool {
        self.torque_limits.iter().any(Option::is_some)
    }

    /// The same arm with every actuator unlimited.
    #[must_use]
    pub fn without_torque_limits(&self) -> Self {
        Self {
            torque_limits: vec![None; self.dof()],
            ..self.clone()
        }
    }

    /// The same arm with these actuator limits (one per joint, validated).
    pub fn with_torque_limits(&self, limits: Vec<Option<TorqueLimit>>) -> Result<Self, ModelError> {
        self.rebuilt(ModelParts {
            torque_limits: limits,
            ..self.parts()
        })
    }

    /// Clamps `tau` (length n) in place to the actuator limits; returns the bit mask of the
    /// joints that were outside their interval (bit i: joint i+1). Allocates nothing.
    pub fn clamp_torque_mut(&self, tau: &mut [f64]) -> u32 {
        debug_assert_eq!(tau.len(), self.dof());
        let mut mask = 0;
        for (i, (t, lim)) in tau.iter_mut().zip(&self.torque_limits).enumerate() {
            if let Some(lim) = lim {
                let (c, sat) = lim.clamp(*t);
                *t = c;
                if sat {
                    mask |= 1 << i;
                }
            }
        }
        mask
    }

    /// Bit mask of the joints whose torque in `tau` lies outside their interval. Allocates
    /// nothing.
    pub fn limit_violations(&self, tau: &[f64]) -> u32 {
        let mut mask = 0;
        for (i, (t, lim)) in tau.iter().zip(&self.torque_limits).enumerate() {
            if let Some(lim) = lim {
                if lim.clamp(*t).1 {
                    mask |= 1 << i;
                }
            }
        }
        mask
    }

    /// Bit mask of the joints whose torque in `tau` sits at or beyond a bound of their interval.
    pub fn at_limit(&self, tau: &[f64]) -> u32 {
        let mut mask = 0;
        for (i, (t, lim)) in tau.iter().zip(&self.torque_limits).enumerate() {
            if let Some(lim) = lim {
                if *t >= lim.upper || *t <= lim.lower {
                    mask |= 1 << i;
                }
            }
        }
        mask
    }

    /// Bit masks of the joints whose position (first) or speed (second) is outside its limit.
    pub fn state_limit_violations(&self, q: &[f64], qd: &[f64]) -> (u32, u32) {
        let (mut pos, mut vel) = (0, 0);
        for (i, j) in self.joints.iter().enumerate() {
            if let Some([lo, hi]) = j.position_limit {
                if !(lo..=hi).contains(&q[i]) {
                    pos |= 1 << i;
                }
            }
            if let Some(v) = j.velocity_limit {
                if qd[i].abs() > v {
                    vel |= 1 << i;
                }
            }
        }
        (pos, vel)
    }

    /// The model's identity, compared by both sides of a run at the handshake: 64-bit FNV-1a
    /// ([`fnv1a`]) over [`RobotModel::identity_bytes`]. Equal for equal dynamics, kinematics,
    /// limits, gravity and task, whatever the name or how the model was described (a planar
    /// `[[robot.link]]` arm and the same arm from URDF have one identity).
    pub fn hash(&self) -> u64 {
        fnv1a(&self.identity_bytes())
    }

    /// The canonical rendering of the model that [`RobotModel::hash`] hashes, defined to the
    /// byte in docs/protocol.md (section 3.1), so that a peer in any language can compute it
    /// from the model description: the ASCII text `cosim-model-1` and a NUL byte; the number
    /// of joints as u32; per joint (base outwards) its kind (u8: 0 revolute, 1 prismatic), its
    /// rotation (9 × f64, row-major), translation (3), axis (3), position limit (u8 present,
    /// then lower and upper, 0 when absent), velocity limit (u8, then the value), the body's
    /// mass, centre of mass (3) and inertia (9, row-major), the torque limit (u8, lower,
    /// upper); then the tip rotation (9) and translation (3), gravity (3) and the task (u8: 0
    /// planar, 1 position, 2 pose). Integers and f64 (IEEE 754 bits) are little-endian.
    pub fn identity_bytes(&self) -> Vec<u8> {
        self.identity_rendering().0
    }

    /// The parts of the identity, in the order of [`RobotModel::identity_bytes`], each with
    /// its 32-bit digest: the low 32 bits of [`fnv1a`] over the part's bytes in that rendering
    /// (docs/protocol.md, section 4.2). Two models with the same number of joints differ in
    /// exactly the parts whose digests differ (up to a 2⁻³² chance per part).
    pub fn identity_parts(&self) -> Vec<(ModelPart, u32)> {
        let (bytes, parts) = self.identity_rendering();
        parts
            .into_iter()
            .map(|(part, range)| (part, fnv1a(&bytes[range]) as u32))
            .collect()
    }

    /// The identity bytes and where each [`ModelPart`] lies in them.
    fn identity_rendering(&self) -> (Vec<u8>, Vec<(ModelPart, std::ops::Range<usize>)>) {
        fn f(out: &mut Vec<u8>, xs: &[f64]) {
            for x in xs {
                out.extend_from_slice(&x.to_le_bytes());
            }
        }
        fn mat(out: &mut Vec<u8>, m: &Matrix3<f64>) {
            for r in 0..3 {
                f(out, &[m[(r, 0)], m[(r, 1)], m[(r, 2)]]);
            }
        }
        fn opt(out: &mut Vec<u8>, v: Option<&[f64]>, len: usize) {
            match v {
                Some(v) => {
                    out.push(1);
                    f(out, v);
                }
                None => {
                    out.push(0);
                    f(out, &vec![0.0; len]);
                }
            }
        }
        let mut out = Vec::with_capacity(64 + self.dof() * 220);
        let mut parts = Vec::with_capacity(4 * self.dof() + 3);
        let mut mark = |out: &Vec<u8>, part: ModelPart, start: usize| {
            parts.push((part, start..out.len()));
            out.len()
        };
        out.extend_from_slice(IDENTITY_MAGIC);
        out.extend_from_slice(&(self.dof() as u32).to_le_bytes());
        let mut start = out.len();
        for (i, ((j, b), lim)) in self
            .joints
            .iter()
            .zip(&self.bodies)
            .zip(&self.torque_limits)
            .enumerate()
        {
            out.push(match j.kind {
                JointKind::Revolute => 0,
                JointKind::Prismatic => 1,
            });
            mat(&mut out, &j.rotation);
            f(&mut out, j.translation.as_slice());
            f(&mut out, j.axis.as_slice());
            start = mark(&out, ModelPart::JointKinematics(i), start);
            opt(&mut out, j.position_limit.as_ref().map(|l| &l[..]), 2);
            opt(
                &mut out,
                j.velocity_limit.as_ref().map(std::slice::from_ref),
                1,
            );
            start = mark(&out, ModelPart::JointLimits(i), start);
            f(&mut out, &[b.mass]);
            f(&mut out, b.com.as_slice());
            mat(&mut out, &b.inertia);
            start = mark(&out, ModelPart::Body(i), start);
            let lim = lim.map(|l| [l.lower, l.upper]);
            opt(&mut out, lim.as_ref().map(|l| &l[..]), 2);
            start = mark(&out, ModelPart::TorqueLimit(i), start);
        }
        mat(&mut out, &self.tip_rotation);
        f(&mut out, self.tip_translation.as_slice());
        start = mark(&out, ModelPart::Tip, start);
        f(&mut out, self.gravity.as_slice());
        start = mark(&out, ModelPart::Gravity, start);
        out.push(match self.task {
            TaskSpace::Planar => 0,
            TaskSpace::Position => 1,
            TaskSpace::Pose => 2,
        });
        mark(&out, ModelPart::Task, start);
        (out, parts)
    }
}

/// A part of the model's identity that a handshake can tell apart (docs/protocol.md, section
/// 4.2); joints and bodies are counted from 0 here and from 1 in the text.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelPart {
    /// Joint i's kind, placement in its parent and axis.
    JointKinematics(usize),
    /// Joint i's position and velocity limits.
    JointLimits(usize),
    /// Body i's mass, centre of mass and inertia.
    Body(usize),
    /// Joint i's actuator torque limit.
    TorqueLimit(usize),
    /// The tip frame in the last body.
    Tip,
    /// Gravity.
    Gravity,
    /// The task space.
    Task,
}

impl ModelPart {
    /// The part at `index` of the identity parts of a model with `dof` joints.
    pub fn at(index: usize, dof: usize) -> Option<Self> {
        let joint = index / 4;
        Some(match (joint < dof, index % 4, index.checked_sub(4 * dof)) {
            (true, 0, _) => Self::JointKinematics(joint),
            (true, 1, _) => Self::JointLimits(joint),
            (true, 2, _) => Self::Body(joint),
            (true, _, _) => Self::TorqueLimit(joint),
            (false, _, Some(0)) => Self::Tip,
            (false, _, Some(1)) => Self::Gravity,
            (false, _, Some(2)) => Self::Task,
            _ => return None,
        })
    }
}

impl std::fmt::Display for ModelPart {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::JointKinematics(i) => write!(f, "joint {} kind, placement or axis", i + 1),
            Self::JointLimits(i) => write!(f, "joint {} position or velocity limit", i + 1),
            Self::Body(i) => write!(f, "body {} mass, centre of mass or inertia", i + 1),
            Self::TorqueLimit(i) => write!(f, "joint {} torque limit", i + 1),
            Self::Tip => f.write_str("tip frame"),
            Self::Gravity => f.write_str("gravity"),
            Self::Task => f.write_str("task space"),
        }
    }
}

/// The first bytes of [`RobotModel::identity_bytes`]: the rendering's name and version.
pub const IDENTITY_MAGIC: &[u8] = b"cosim-model-1\0";

/// 64-bit FNV-1a over `bytes`.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// Checks that a rigid body's mass and rotational inertia about its centre of mass are
/// physical: mass finite and ≥ 0; inertia finite, symmetric, positive semi-definite and
/// satisfying the triangle inequality of its principal moments; and no inertia without mass.
/// The error says which rule fails, with the values.
pub fn check_inertia(mass: f64, inertia: &Matrix3<f64>) -> Result<(), String> {
    if !(mass.is_finite() && mass >= 0.0) {
        return Err(format!("mass {mass} must be finite and ≥ 0"));
    }
    if !inertia.iter().all(|x| x.is_finite()) {
        return Err("inertia tensor must be finite".into());
    }
    let i3 = inertia;
    if mass == 0.0 && i3.iter().any(|&x| x != 0.0) {
        return Err(
            "mass 0 with a non-zero inertia tensor is not physical (give the mass, or zero the \
             inertia of a massless link)"
                .into(),
        );
    }
    let asym = (i3 - i3.transpose()).abs().max();
    let scale = i3.abs().max().max(f64::MIN_POSITIVE);
    if asym > 1e-12 * scale {
        return Err("inertia tensor must be symmetric".into());
    }
    let eig = i3.symmetric_eigenvalues();
    let (e0, e1, e2) = (eig[0], eig[1], eig[2]);
    let tol = 1e-9 * scale;
    if e0 < -tol
        || e1 < -tol
        || e2 < -tol
        || e0 > e1 + e2 + tol
        || e1 > e0 + e2 + tol
        || e2 > e0 + e1 + tol
    {
        return Err(format!(
            "inertia tensor (principal moments {e0}, {e1}, {e2}) must be positive \
             semi-definite and satisfy the triangle inequality"
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_arm_matches_table_1() {
        let m = RobotModel::paper_3r();
        assert_eq!(m.dof(), 3);
        assert_eq!(m.redundancy(), 1);
        assert_eq!(m.planar_links().unwrap()[1].inertia, 0.0521);
        assert_eq!(m.bodies()[1].inertia[(2, 2)], 0.0521);
        assert_eq!(m.joints()[2].translation.x, 0.25);
        assert_eq!(m.tip_translation().x, 0.2);
        assert_eq!(
            m.torque_limits()[0],
            Some(TorqueLimit {
                lower: -200.0,
                upper: 200.0
            })
        );
    }

    #[test]
    fn hash_changes_with_limits_and_parameters_not_name() {
        let a = RobotModel::paper_3r();
        let b = a.without_torque_limits();
        assert_ne!(a.hash(), b.hash());
        let mut links = a.planar_links().unwrap().to_vec();
        links[2].mass += 1e-12;
        let c = RobotModel::planar("x", links, [0.0; 2], a.torque_limits().to_vec()).unwrap();
        assert_ne!(a.hash(), c.hash());
        let d = RobotModel::planar(
            "other",
            a.planar_links().unwrap().to_vec(),
            [0.0; 2],
            a.torque_limits().to_vec(),
        )
        .unwrap();
        assert_eq!(a.hash(), d.hash());
        assert_ne!(
            a.hash(),
            a.with_task_space(TaskSpace::Position).unwrap().hash()
        );
    }

    #[test]
    fn rejects_bad_models() {
        let a = RobotModel::paper_3r();
        let links = a.planar_links().unwrap();
        let mut bad = links.to_vec();
        bad[1].mass = -1.0;
        let e = RobotModel::planar("x", bad, [0.0; 2], vec![None; 3]).unwrap_err();
        assert!(e.to_string().contains("link 2: mass = -1"), "{e}");
        let e = RobotModel::planar(
            "x",
            links.to_vec(),
            [0.0; 2],
            vec![
                Some(TorqueLimit {
                    lower: 5.0,
                    upper: -5.0,
                }),
                None,
                None,
            ],
        )
        .unwrap_err();
        assert!(matches!(e, ModelError::BadLimit { joint: 1, .. }));
        assert!(RobotModel::planar("x", links[..1].to_vec(), [0.0; 2], vec![None]).is_err());
        assert!(RobotModel::planar("x", links.to_vec(), [f64::NAN, 0.0], vec![None; 3]).is_err());
    }

    fn parts_of(m: &RobotModel) -> ModelParts {
        m.parts()
    }

    #[test]
    fn rejects_bad_spatial_parts() {
        let a = RobotModel::paper_3r();
        let mut p = parts_of(&a);
        p.joints[1].axis = Vector3::new(0.0, 0.0, 2.0);
        let e = RobotModel::from_parts(p).unwrap_err().to_string();
        assert!(
            e.contains("joint 2 (joint2)") && e.contains("unit vector"),
            "{e}"
        );
        let mut p = parts_of(&a);
        p.bodies[0].inertia = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, 3.0));
        let e = RobotModel::from_parts(p).unwrap_err().to_string();
        assert!(e.contains("triangle inequality"), "{e}");
        let mut p = parts_of(&a);
        p.joints[2].axis = Vector3::x();
        let e = RobotModel::from_parts(p).unwrap_err().to_string();
        assert!(e.contains("x-y plane"), "{e}");
        let mut p = parts_of(&a);
        p.joints[2].axis = Vector3::x();
        p.task = TaskSpace::Position;
        assert!(RobotModel::from_parts(p).is_ok());
        let mut p = parts_of(&a);
        p.joints[0].rotation = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
        assert!(RobotModel::from_parts(p).is_err());
        let mut p = parts_of(&a);
        p.joints[0].position_limit = Some([1.0, -1.0]);
        assert!(RobotModel::from_parts(p).is_err());
    }

    #[test]
    fn uniform_chain_has_the_stated_reach_and_mass() {
        let m = RobotModel::uniform_chain(7).unwrap();
        let reach: f64 = m.planar_links().unwrap().iter().map(|l| l.length).sum();
        assert!((reach - 0.75).abs() < 1e-15 && (m.total_mass() - 40.0).abs() < 1e-12);
        assert!(!m.has_torque_limits());
        assert!(RobotModel::uniform_chain(1).is_err());
    }

    #[test]
    fn clamp_reports_mask() {
        let m = RobotModel::paper_3r();
        let mut tau = [250.0, 1e6, -3.0];
        assert_eq!(m.clamp_torque_mut(&mut tau), 0b001);
        assert_eq!(tau, [200.0, 1e6, -3.0]);
        let mut tau = [-250.0, 0.0, 0.0];
        assert_eq!(m.clamp_torque_mut(&mut tau), 0b001);
        assert_eq!(tau[0], -200.0);
    }
}
