//! `model.json`: the robot a run's plant integrates, for a controller in any language that
//! should not have to read TOML or URDF (`cosim model --config FILE` prints it). Its schema is
//! [`ModelDescription`]; docs/protocol.md (section 3.1) defines the identity computed from
//! it. Every number is written so that reading it back gives the same f64 bits.

use serde::{Deserialize, Serialize};

use nalgebra::{Matrix3, Vector3};

use crate::physics::model::{
    Body, Joint, JointKind, ModelError, ModelParts, RobotModel, TaskSpace, TorqueLimit,
};

/// The model of a run, with the handshake values it implies.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelDescription {
    /// The schema's name and version: `"cosim-model-1"`.
    pub schema: String,
    /// The model's name (not part of the identity).
    pub name: String,
    /// `model_hash` of the handshake: FNV-1a 64 of the identity bytes, `0x` and 16 hex digits.
    pub identity: String,
    /// Number of joints n (the handshake's `dof`).
    pub dof: usize,
    /// Task dimension m (the handshake's `task_dim`).
    pub task_dim: usize,
    /// `"planar"` (m = 2), `"position"` (m = 3) or `"pose"` (m = 6).
    pub task: String,
    /// Control period, ns (the handshake's `dt_ns`), when the description comes from a run
    /// configuration.
    pub dt_ns: Option<u64>,
    /// Gravity in the world frame, m/s².
    pub gravity: [f64; 3],
    /// The joints, base outwards.
    pub joints: Vec<JointDescription>,
    /// The tip frame in the last body's frame.
    pub tip: Placement,
    /// The identity's parts with their 32-bit digests, as a `Hello` carries them
    /// (docs/protocol.md, section 4.2), for a peer to check its own computation against.
    #[serde(default)]
    pub parts: Vec<PartDigest>,
}

/// One part of the identity and its digest.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct PartDigest {
    /// What it covers, as a mismatch names it (`"joint 2 torque limit"`).
    pub part: String,
    /// Low 32 bits of FNV-1a 64 over its bytes: `0x` and 8 hex digits.
    pub digest: String,
}

/// A rotation and a translation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Placement {
    /// Rotation matrix, rows.
    pub rotation: [[f64; 3]; 3],
    /// Translation, m.
    pub translation: [f64; 3],
}

/// One joint with the body it moves and its actuator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointDescription {
    /// Name (not part of the identity).
    pub name: String,
    /// `"revolute"` or `"prismatic"`.
    pub kind: String,
    /// The joint frame in the parent body's frame.
    pub placement: Placement,
    /// Unit axis in the joint frame.
    pub axis: [f64; 3],
    /// `[lower, upper]`, rad or m; `null` when unbounded.
    pub position_limit: Option<[f64; 2]>,
    /// Largest speed, rad/s or m/s; `null` when unbounded.
    pub velocity_limit: Option<f64>,
    /// Mass of the body, kg.
    pub mass: f64,
    /// Its centre of mass in its frame, m.
    pub com: [f64; 3],
    /// Its inertia about the centre of mass, rows, kg·m².
    pub inertia: [[f64; 3]; 3],
    /// `[lower, upper]` actuator torque (force), N·m (N); `null` when unlimited.
    pub torque_limit: Option<[f64; 2]>,
}

fn rows(m: &nalgebra::Matrix3<f64>) -> [[f64; 3]; 3] {
    [0, 1, 2].map(|r| [m[(r, 0)], m[(r, 1)], m[(r, 2)]])
}

fn xyz(v: &nalgebra::Vector3<f64>) -> [f64; 3] {
    [v.x, v.y, v.z]
}

impl ModelDescription {
    /// The description of `model`, with `dt_ns` when known.
    pub fn of(model: &RobotModel, dt_ns: Option<u64>) -> Self {
        let joints = model
            .joints()
            .iter()
            .zip(model.bodies())
            .zip(model.torque_limits())
            .map(|((j, b), lim)| JointDescription {
                name: j.name.clone(),
                kind: match j.kind {
                    JointKind::Revolute => "revolute",
                    JointKind::Prismatic => "prismatic",
                }
                .into(),
                placement: Placement {
                    rotation: rows(&j.rotation),
                    translation: xyz(&j.translation),
                },
                axis: xyz(&j.axis),
                position_limit: j.position_limit,
                velocity_limit: j.velocity_limit,
                mass: b.mass,
                com: xyz(&b.com),
                inertia: rows(&b.inertia),
                torque_limit: lim.map(|l| [l.lower, l.upper]),
            })
            .collect();
        Self {
            schema: "cosim-model-1".into(),
            name: model.name().into(),
            identity: format!("{:#018x}", model.hash()),
            dof: model.dof(),
            task_dim: model.task_dim(),
            task: match model.task_space() {
                TaskSpace::Planar => "planar",
                TaskSpace::Position => "position",
                TaskSpace::Pose => "pose",
            }
            .into(),
            dt_ns,
            gravity: xyz(&model.gravity()),
            joints,
            tip: Placement {
                rotation: rows(model.tip_rotation()),
                translation: xyz(model.tip_translation()),
            },
            parts: model
                .identity_parts()
                .into_iter()
                .map(|(part, d)| PartDigest {
                    part: part.to_string(),
                    digest: format!("{d:#010x}"),
                })
                .collect(),
        }
    }

    /// The model this describes, checked as every model is ([`RobotModel::from_parts`]);
    /// a kind or task that is not one of the names above is refused by name.
    pub fn to_model(&self) -> Result<RobotModel, String> {
        let mat = |r: &[[f64; 3]; 3]| Matrix3::from_fn(|i, j| r[i][j]);
        let vec = |v: &[f64; 3]| Vector3::new(v[0], v[1], v[2]);
        let mut joints = Vec::new();
        let mut bodies = Vec::new();
        let mut torque_limits = Vec::new();
        for (i, j) in self.joints.iter().enumerate() {
            let kind = match j.kind.as_str() {
                "revolute" => JointKind::Revolute,
                "prismatic" => JointKind::Prismatic,
                other => return Err(format!("joint {}: unknown kind {other:?}", i + 1)),
            };
            joints.push(Joint {
                name: j.name.clone(),
                kind,
                rotation: mat(&j.placement.rotation),
                translation: vec(&j.placement.translation),
                axis: vec(&j.axis),
                position_limit: j.position_limit,
                velocity_limit: j.velocity_limit,
            });
            bodies.push(Body {
                mass: j.mass,
                com: vec(&j.com),
                inertia: mat(&j.inertia),
            });
            torque_limits.push(
                j.torque_limit
                    .map(|[lower, upper]| TorqueLimit { lower, upper }),
            );
        }
        let task = match self.task.as_str() {
            "planar" => TaskSpace::Planar,
            "position" => TaskSpace::Position,
            "pose" => TaskSpace::Pose,
            other => return Err(format!("unknown task {other:?}")),
        };
        RobotModel::from_parts(ModelParts {
            name: self.name.clone(),
            joints,
            bodies,
            tip_rotation: mat(&self.tip.rotation),
            tip_translation: vec(&self.tip.translation),
            gravity: vec(&self.gravity),
            task,
            torque_limits,
        })
        .map_err(|e: ModelError| e.to_string())
    }

    /// Pretty-printed JSON with a final line end.
    pub fn to_json(&self) -> String {
        let mut s = serde_json::to_string_pretty(self).expect("plain numbers and strings");
        s.push('\n');
        s
    }
}
