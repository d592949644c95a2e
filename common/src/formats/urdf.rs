//! Import of a serial chain from a URDF file (parsed by `urdf-rs`).
//!
//! The chain runs from a base link (fixed to the world, its frame is the world frame) to a tip
//! link (the task frame). What is supported, and how:
//! - `revolute` and `prismatic` joints become model joints, with position limits from
//!   `<limit lower upper>` when lower < upper (lower = upper, as when both are absent, means
//!   none), a velocity limit when `velocity` > 0 and a torque (force) limit ±`effort` when
//!   `effort` > 0 (effort 0 or absent: unlimited);
//! - `continuous` joints are revolute joints without position limits;
//! - `fixed` joints are merged: links joined by them form one rigid body (masses, centres of
//!   mass and inertia tensors combined about the common centre of mass), and the placements of
//!   the next joint and of the tip are composed through them. Links hanging off the chain by
//!   fixed joints are merged into the body they hang from; links above the base are ignored;
//! - rejected, naming the element: `floating` and `planar` joints, `mimic` joints, joints with
//!   non-zero `<dynamics damping friction>` (not simulated), a movable joint that branches off the
//!   chain (not a serial chain), a zero axis, and a base or tip link that does not exist or a
//!   tip that is not below the base.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Rotation3, Vector3};

use crate::physics::model::{
    Body, Joint, JointKind, ModelError, ModelParts, RobotModel, TaskSpace, TorqueLimit,
};

/// A URDF file that cannot become a model.
#[derive(Debug, thiserror::Error)]
pub enum UrdfError {
    /// The file could not be read or parsed as URDF.
    #[error("URDF {path}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's message.
        message: String,
    },
    /// An element cosim does not support, or a chain that cannot be built.
    #[error("URDF {path}: {element}: {problem}")]
    Unsupported {
        /// The file.
        path: PathBuf,
        /// The element, e.g. `joint "finger_joint1"`.
        element: String,
        /// What cosim does not support about it, and what to do instead where there is a way.
        problem: String,
    },
    /// The chain breaks a model rule.
    #[error("URDF {path}: {source}")]
    Model {
        /// The file.
        path: PathBuf,
        /// The rule.
        source: ModelError,
    },
}

/// What to take from a URDF file.
#[derive(Debug, Clone, PartialEq)]
pub struct UrdfChain<'a> {
    /// Link fixed to the world.
    pub base: &'a str,
    /// Link whose frame is the task frame.
    pub tip: &'a str,
    /// What the task controls.
    pub task: TaskSpace,
    /// Gravity in the world (base) frame, m/s².
    pub gravity: Vector3<f64>,
}

/// A rigid transform (rotation, translation).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Iso {
    rot: Matrix3<f64>,
    pos: Vector3<f64>,
}

impl Iso {
    fn identity() -> Self {
        Self {
            rot: Matrix3::identity(),
            pos: Vector3::zeros(),
        }
    }

    fn from_pose(p: &urdf_rs::Pose) -> Self {
        let [r, pi, y] = p.rpy.0;
        let rot = if r == 0.0 && pi == 0.0 && y == 0.0 {
            Matrix3::identity()
        } else {
            *Rotation3::from_euler_angles(r, pi, y).matrix()
        };
        Self {
            rot,
            pos: Vector3::from(p.xyz.0),
        }
    }

    /// self ∘ other, exact when either is the identity.
    fn then(&self, other: &Iso) -> Iso {
        if *self == Iso::identity() {
            return *other;
        }
        if *other == Iso::identity() {
            return *self;
        }
        Iso {
            rot: self.rot * other.rot,
            pos: self.pos + self.rot * other.pos,
        }
    }
}

/// One link's inertial in the frame of the body it belongs to.
struct Piece {
    mass: f64,
    com: Vector3<f64>,
    inertia: Matrix3<f64>,
}

fn piece(link: &urdf_rs::Link, to_body: &Iso) -> Piece {
    let inertial = &link.inertial;
    let i = &inertial.inertia;
    let tensor = Matrix3::new(
        i.ixx, i.ixy, i.ixz, i.ixy, i.iyy, i.iyz, i.ixz, i.iyz, i.izz,
    );
    let frame = to_body.then(&Iso::from_pose(&inertial.origin));
    let inertia = if frame.rot == Matrix3::identity() {
        tensor
    } else {
        frame.rot * tensor * frame.rot.transpose()
    };
    Piece {
        mass: inertial.mass.value,
        com: frame.pos,
        inertia,
    }
}

/// Combines rigidly joined pieces about their common centre of mass. A single massive piece is
/// returned unchanged (no rounding), massless ones are dropped.
fn combine(pieces: &[Piece]) -> Body {
    let massive: Vec<&Piece> = pieces
        .iter()
        .filter(|p| p.mass != 0.0 || p.inertia != Matrix3::zeros())
        .collect();
    match massive.as_slice() {
        [] => Body {
            mass: 0.0,
            com: Vector3::zeros(),
            inertia: Matrix3::zeros(),
        },
        [one] => Body {
            mass: one.mass,
            com: one.com,
            inertia: one.inertia,
        },
        many => {
            let mass: f64 = many.iter().map(|p| p.mass).sum();
            let com = if mass > 0.0 {
                many.iter().map(|p| p.com * p.mass).sum::<Vector3<f64>>() / mass
            } else {
                Vector3::zeros()
            };
            let inertia = many
                .iter()
                .map(|p| {
                    let d = p.com - com;
                    p.inertia
                        + (Matrix3::from_diagonal_element(d.norm_squared()) - d * d.transpose())
                            * p.mass
                })
                .sum();
            Body { mass, com, inertia }
        }
    }
}

/// Largest URDF file read, bytes (meshes live in files of their own).
pub const MAX_URDF_BYTES: u64 = 64 << 20;

/// Reads and builds the chain `chain` from the URDF file `path` (a regular file of at most
/// [`MAX_URDF_BYTES`]).
pub fn load(path: &Path, chain: &UrdfChain<'_>) -> Result<RobotModel, UrdfError> {
    let text =
        crate::formats::read_text_file(path, MAX_URDF_BYTES).map_err(|e| UrdfError::Parse {
            path: path.to_owned(),
            message: format!("cannot read: {e}"),
        })?;
    from_str(&text, path, chain)
}

/// Why a URDF cannot be built: the element, and what is wrong with it.
type Problem = (String, String);

/// Builds the chain `chain` from URDF text; `path` is used in messages only.
pub fn from_str(text: &str, path: &Path, chain: &UrdfChain<'_>) -> Result<RobotModel, UrdfError> {
    let robot = urdf_rs::read_from_string(text).map_err(|e| UrdfError::Parse {
        path: path.to_owned(),
        message: e.to_string(),
    })?;
    let parts =
        chain_parts(&robot, chain).map_err(|(element, problem)| UrdfError::Unsupported {
            path: path.to_owned(),
            element,
            problem,
        })?;
    RobotModel::from_parts(parts).map_err(|source| UrdfError::Model {
        path: path.to_owned(),
        source,
    })
}

/// The parts of the model of `chain` in `robot`, after every check a URDF needs here: names
/// of their own, physical inertias, a tree, a serial chain from the base to the tip.
fn chain_parts(robot: &urdf_rs::Robot, chain: &UrdfChain<'_>) -> Result<ModelParts, Problem> {
    check_names(robot)?;
    check_inertias(robot)?;
    let links: HashMap<&str, &urdf_rs::Link> =
        robot.links.iter().map(|l| (l.name.as_str(), l)).collect();
    check_chain_ends(robot, &links, chain)?;
    let by_child: HashMap<&str, &urdf_rs::Joint> = robot
        .joints
        .iter()
        .map(|j| (j.child.link.as_str(), j))
        .collect();
    let mut children: HashMap<&str, Vec<&urdf_rs::Joint>> = HashMap::new();
    for j in &robot.joints {
        children.entry(j.parent.link.as_str()).or_default().push(j);
    }
    check_tree(robot, &by_child)?;
    let path_joints = chain_joints(robot, &by_child, chain)?;
    let on_chain: std::collections::HashSet<&str> = path_joints
        .iter()
        .map(|j| j.child.link.as_str())
        .chain([chain.base])
        .collect();

    let mut joints = Vec::new();
    let mut torque_limits = Vec::new();
    let mut bodies_pieces: Vec<Vec<Piece>> = Vec::new();
    // Placement of the current link in the current body's frame (world for the base).
    let mut in_body = Iso::identity();
    for j in &path_joints {
        let origin = in_body.then(&Iso::from_pose(&j.origin));
        if matches!(j.joint_type, urdf_rs::JointType::Fixed) {
            in_body = origin;
            if let Some(pieces) = bodies_pieces.last_mut() {
                add_rigid_subtree(
                    &links,
                    &children,
                    &on_chain,
                    j.child.link.as_str(),
                    &origin,
                    pieces,
                )?;
            }
            continue;
        }
        let (joint, limit) = movable_joint(j, &origin)?;
        joints.push(joint);
        torque_limits.push(limit);
        let mut pieces = Vec::new();
        add_rigid_subtree(
            &links,
            &children,
            &on_chain,
            j.child.link.as_str(),
            &Iso::identity(),
            &mut pieces,
        )?;
        bodies_pieces.push(pieces);
        in_body = Iso::identity();
    }
    if joints.is_empty() {
        return Err((
            format!("links {:?} to {:?}", chain.base, chain.tip),
            "the chain has no movable joint".into(),
        ));
    }
    Ok(ModelParts {
        name: robot.name.clone(),
        joints,
        bodies: bodies_pieces.iter().map(|p| combine(p)).collect(),
        tip_rotation: in_body.rot,
        tip_translation: in_body.pos,
        gravity: chain.gravity,
        task: chain.task,
        torque_limits,
    })
}

/// Names are keys: a second link or joint of one name would silently replace the first (and
/// drop its inertia).
fn check_names(robot: &urdf_rs::Robot) -> Result<(), Problem> {
    let link_names = robot.links.iter().map(|l| l.name.as_str());
    let joint_names = robot.joints.iter().map(|j| j.name.as_str());
    for (what, names) in [
        ("link", link_names.collect::<Vec<_>>()),
        ("joint", joint_names.collect()),
    ] {
        let mut seen = std::collections::HashSet::new();
        if let Some(name) = names.into_iter().find(|n| !seen.insert(*n)) {
            return Err((
                format!("{what} {name:?}"),
                format!("appears twice; every {what} needs a name of its own"),
            ));
        }
    }
    Ok(())
}

/// Every link's inertia is physical.
fn check_inertias(robot: &urdf_rs::Robot) -> Result<(), Problem> {
    for l in &robot.links {
        let i = &l.inertial.inertia;
        let tensor = Matrix3::new(
            i.ixx, i.ixy, i.ixz, i.ixy, i.iyy, i.iyz, i.ixz, i.iyz, i.izz,
        );
        crate::physics::model::check_inertia(l.inertial.mass.value, &tensor)
            .map_err(|problem| (format!("link {:?} <inertial>", l.name), problem))?;
    }
    Ok(())
}

/// The chain's base and tip are links of the file.
fn check_chain_ends(
    robot: &urdf_rs::Robot,
    links: &HashMap<&str, &urdf_rs::Link>,
    chain: &UrdfChain<'_>,
) -> Result<(), Problem> {
    for name in [chain.base, chain.tip] {
        if !links.contains_key(name) {
            return Err((
                format!("link {name:?}"),
                format!(
                    "no such link (links: {})",
                    robot
                        .links
                        .iter()
                        .map(|l| l.name.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            ));
        }
    }
    Ok(())
}

/// A URDF is a tree: each link the child of one joint at most, and no walk up the parents
/// comes back to where it started (a fixed joint from the tip back to the base, say).
fn check_tree(
    robot: &urdf_rs::Robot,
    by_child: &HashMap<&str, &urdf_rs::Joint>,
) -> Result<(), Problem> {
    for j in &robot.joints {
        if by_child
            .get(j.child.link.as_str())
            .is_some_and(|k| k.name != j.name)
        {
            return Err((
                format!("link {:?}", j.child.link),
                format!(
                    "is the child of two joints ({:?} and {:?}); a URDF describes a tree",
                    by_child[j.child.link.as_str()].name,
                    j.name
                ),
            ));
        }
    }
    for start in robot.joints.iter().map(|j| j.child.link.as_str()) {
        let mut at = start;
        let mut walked: Vec<&str> = Vec::new();
        while let Some(j) = by_child.get(at) {
            walked.push(j.name.as_str());
            at = j.parent.link.as_str();
            if at == start {
                walked.reverse();
                return Err((
                    "joints".into(),
                    format!(
                        "the kinematic tree has a loop through link {start:?} (joints {}); a \
                         URDF describes a tree",
                        walked
                            .iter()
                            .map(|n| format!("{n:?}"))
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                ));
            }
            if walked.len() > robot.joints.len() {
                break;
            }
        }
    }
    Ok(())
}

/// The joints from the base to the tip, walked up from the tip.
fn chain_joints<'r>(
    robot: &'r urdf_rs::Robot,
    by_child: &HashMap<&str, &'r urdf_rs::Joint>,
    chain: &UrdfChain<'_>,
) -> Result<Vec<&'r urdf_rs::Joint>, Problem> {
    let mut path_joints = Vec::new();
    let mut at = chain.tip;
    while at != chain.base {
        let Some(j) = by_child.get(at) else {
            return Err((
                format!("link {:?}", chain.tip),
                format!("is not below the base link {:?}", chain.base),
            ));
        };
        path_joints.push(*j);
        at = j.parent.link.as_str();
        if path_joints.len() > robot.joints.len() {
            return Err(("joints".into(), "the kinematic tree has a cycle".into()));
        }
    }
    path_joints.reverse();
    Ok(path_joints)
}

/// The model's joint for the movable URDF joint `j` at `origin` in its parent body's frame,
/// and its torque limit.
fn movable_joint(
    j: &urdf_rs::Joint,
    origin: &Iso,
) -> Result<(Joint, Option<TorqueLimit>), Problem> {
    let element = format!("joint {:?}", j.name);
    if j.mimic.is_some() {
        return Err((element, "mimic joints are not supported".into()));
    }
    if let Some(d) = &j.dynamics {
        if d.damping != 0.0 || d.friction != 0.0 {
            return Err((
                    element,
                    format!(
                        "joint damping {} / friction {} is not simulated; remove <dynamics> or set both to 0",
                        d.damping, d.friction
                    ),
                ));
        }
    }
    let kind = match &j.joint_type {
            urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous => JointKind::Revolute,
            urdf_rs::JointType::Prismatic => JointKind::Prismatic,
            other => {
                return Err((
                    element,
                    format!("{other:?} joints are not supported (serial chains of revolute, continuous, prismatic and fixed joints only)"),
                ))
            }
        };
    let axis = Vector3::from(j.axis.xyz.0);
    let norm = axis.norm();
    if !(norm > 0.0 && norm.is_finite()) {
        return Err((element, "axis must be a non-zero vector".into()));
    }
    let axis = if (norm - 1.0).abs() <= 1e-12 {
        axis
    } else {
        axis / norm
    };
    let lim = &j.limit;
    let continuous = matches!(j.joint_type, urdf_rs::JointType::Continuous);
    for (what, v) in [("effort", lim.effort), ("velocity", lim.velocity)] {
        // NaN fails this too: it must not read as "unlimited".
        if !(v.is_finite() && v >= 0.0) {
            return Err((
                element,
                format!("<limit {what}=\"{v}\"> must be a finite number ≥ 0 (0: unlimited)"),
            ));
        }
    }
    if !(lim.lower.is_finite() && lim.upper.is_finite()) {
        return Err((
            element,
            format!(
                "<limit lower=\"{}\" upper=\"{}\"> must be finite",
                lim.lower, lim.upper
            ),
        ));
    }
    let position_limit = if continuous || lim.lower == lim.upper {
        None
    } else if lim.lower < lim.upper {
        Some([lim.lower, lim.upper])
    } else {
        return Err((
            element,
            format!("limit lower {} > upper {}", lim.lower, lim.upper),
        ));
    };

    let joint = Joint {
        name: j.name.clone(),
        kind,
        rotation: origin.rot,
        translation: origin.pos,
        axis,
        position_limit,
        velocity_limit: (lim.velocity > 0.0).then_some(lim.velocity),
    };
    let limit = (lim.effort > 0.0).then_some(TorqueLimit {
        lower: -lim.effort,
        upper: lim.effort,
    });
    Ok((joint, limit))
}

/// Adds `link` and every link hanging off it by fixed joints (not on the chain) as pieces of
/// the body whose frame `link` sits at `placement` in. A movable joint leaving the chain is an
/// error (element, problem).
fn add_rigid_subtree(
    links: &HashMap<&str, &urdf_rs::Link>,
    children: &HashMap<&str, Vec<&urdf_rs::Joint>>,
    on_chain: &std::collections::HashSet<&str>,
    link: &str,
    placement: &Iso,
    pieces: &mut Vec<Piece>,
) -> Result<(), (String, String)> {
    if let Some(l) = links.get(link) {
        pieces.push(piece(l, placement));
    }
    for j in children.get(link).map(Vec::as_slice).unwrap_or(&[]) {
        let child = j.child.link.as_str();
        if on_chain.contains(child) {
            continue;
        }
        match j.joint_type {
            urdf_rs::JointType::Fixed => {
                let at = placement.then(&Iso::from_pose(&j.origin));
                add_rigid_subtree(links, children, on_chain, child, &at, pieces)?;
            }
            _ => {
                return Err((
                    format!("joint {:?}", j.name),
                    format!(
                        "a movable joint branches off the chain at link {link:?}; only serial chains are supported (make it fixed or choose it as the tip)"
                    ),
                ))
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn two_link(extra: &str) -> String {
        format!(
            r#"<robot name="t">
  <link name="base"/>
  <link name="a"><inertial><origin xyz="0.1 0 0" rpy="0 0 0"/><mass value="2"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.02"/></inertial></link>
  <link name="b"><inertial><origin xyz="0 0 0.1" rpy="0 0 0"/><mass value="1"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.005"/></inertial></link>
  <link name="tip"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="a"/>
    <origin xyz="0 0 0.5" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" effort="10" velocity="2"/></joint>
  <joint name="j2" type="prismatic"><parent link="a"/><child link="b"/>
    <origin xyz="0.2 0 0" rpy="1.5707963267948966 0 0"/><axis xyz="0 0 2"/>
    <limit lower="0" upper="0.3" effort="0" velocity="0"/></joint>
  <joint name="t" type="fixed"><parent link="b"/><child link="tip"/>
    <origin xyz="0 0 0.05" rpy="0 0 0"/></joint>
  {extra}
</robot>"#
        )
    }

    fn chain() -> UrdfChain<'static> {
        UrdfChain {
            base: "base",
            tip: "tip",
            task: TaskSpace::Position,
            gravity: Vector3::new(0.0, 0.0, -9.81),
        }
    }

    #[test]
    fn reads_joints_limits_and_tip() {
        let m = from_str(&two_link(""), Path::new("t.urdf"), &chain()).unwrap();
        assert_eq!(m.dof(), 2);
        let j = m.joints();
        assert_eq!(j[0].kind, JointKind::Revolute);
        assert_eq!(j[0].position_limit, Some([-1.0, 1.0]));
        assert_eq!(j[0].velocity_limit, Some(2.0));
        assert_eq!(j[1].kind, JointKind::Prismatic);
        assert_eq!(j[1].axis, Vector3::z());
        assert_eq!(j[1].velocity_limit, None);
        assert_eq!(
            m.torque_limits(),
            &[
                Some(TorqueLimit {
                    lower: -10.0,
                    upper: 10.0
                }),
                None
            ]
        );
        assert_eq!(*m.tip_translation(), Vector3::new(0.0, 0.0, 0.05));
        assert_eq!(m.bodies()[1].mass, 1.0);
    }

    #[test]
    fn continuous_joints_are_revolute_without_position_limits() {
        let text = two_link("").replace(r#"type="revolute""#, r#"type="continuous""#);
        let m = from_str(&text, Path::new("t.urdf"), &chain()).unwrap();
        assert_eq!(m.joints()[0].kind, JointKind::Revolute);
        assert_eq!(m.joints()[0].position_limit, None);
        assert_eq!(m.joints()[0].velocity_limit, Some(2.0));
        assert!(m.torque_limits()[0].is_some());
    }

    #[test]
    fn merges_fixed_children_about_the_common_centre_of_mass() {
        // A 1 kg point mass 0.2 m along x of body a, on a fixed joint.
        let extra = r#"<link name="lump"><inertial><origin xyz="0 0 0" rpy="0 0 0"/>
            <mass value="1"/><inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
            </inertial></link>
            <joint name="f" type="fixed"><parent link="a"/><child link="lump"/>
            <origin xyz="0.4 0 0" rpy="0 0 0"/></joint>"#;
        let m = from_str(&two_link(extra), Path::new("t.urdf"), &chain()).unwrap();
        let b = &m.bodies()[0];
        assert_eq!(b.mass, 3.0);
        // com = (2·0.1 + 1·0.4)/3 = 0.2.
        assert!((b.com - Vector3::new(0.2, 0.0, 0.0)).norm() < 1e-15);
        // Parallel axis: izz = 0.02 + 2·0.1² + 1·0.2² = 0.08; ixx unchanged (all on the x axis).
        assert!((b.inertia[(2, 2)] - 0.08).abs() < 1e-15);
        assert!((b.inertia[(0, 0)] - 0.01).abs() < 1e-15);
    }

    fn refusal(text: &str) -> String {
        from_str(text, Path::new("t.urdf"), &chain())
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn duplicate_link_and_joint_names_are_refused_by_name() {
        // A second link "b" would otherwise replace the first and drop its inertia.
        let dup_link = two_link(r#"<link name="b"/>"#);
        let e = refusal(&dup_link);
        assert!(
            e.contains("t.urdf") && e.contains("link \"b\"") && e.contains("twice"),
            "{e}"
        );
        let dup_joint = two_link(
            r#"<link name="x"/><joint name="j1" type="fixed"><parent link="tip"/><child link="x"/></joint>"#,
        );
        let e = refusal(&dup_joint);
        assert!(e.contains("joint \"j1\"") && e.contains("twice"), "{e}");
    }

    #[test]
    fn non_finite_or_negative_efforts_are_refused_not_unlimited() {
        for bad in ["NaN", "-5", "inf"] {
            let text = two_link("").replace(r#"effort="10""#, &format!(r#"effort="{bad}""#));
            let e = refusal(&text);
            assert!(
                e.contains("joint \"j1\"") && e.contains("effort"),
                "{bad}: {e}"
            );
        }
        let text = two_link("").replace(r#"velocity="2""#, r#"velocity="NaN""#);
        assert!(refusal(&text).contains("velocity"));
    }

    #[test]
    fn unphysical_masses_and_inertias_are_refused_with_the_link() {
        // Mass 0 with an inertia.
        let text = two_link("").replace(r#"<mass value="1"/>"#, r#"<mass value="0"/>"#);
        let e = refusal(&text);
        assert!(e.contains("link \"b\"") && e.contains("mass 0"), "{e}");
        // Negative mass.
        let text = two_link("").replace(r#"<mass value="1"/>"#, r#"<mass value="-1"/>"#);
        assert!(refusal(&text).contains("link \"b\""));
        // Principal moments 0.01, 0.01, 0.05 break the triangle inequality.
        let text = two_link("").replace(r#"izz="0.005""#, r#"izz="0.05""#);
        let e = refusal(&text);
        assert!(e.contains("link \"b\"") && e.contains("triangle"), "{e}");
        // A negative moment is not positive semi-definite.
        let text = two_link("").replace(r#"izz="0.005""#, r#"izz="-0.005""#);
        assert!(refusal(&text).contains("semi-definite"));
    }

    #[test]
    fn rejects_what_it_does_not_support() {
        let branch = r#"<link name="finger"/>
            <joint name="finger_joint" type="prismatic"><parent link="a"/><child link="finger"/>
            <axis xyz="1 0 0"/><limit lower="0" upper="0.04" effort="20" velocity="0.2"/></joint>"#;
        let e = from_str(&two_link(branch), Path::new("t.urdf"), &chain())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("\"finger_joint\"") && e.contains("serial chains"),
            "{e}"
        );
        let floating = two_link("").replace(r#"type="prismatic""#, r#"type="floating""#);
        let e = from_str(&floating, Path::new("t.urdf"), &chain())
            .unwrap_err()
            .to_string();
        assert!(e.contains("\"j2\"") && e.contains("not supported"), "{e}");
        let damped = two_link("").replace(
            r#"<axis xyz="0 0 1"/>"#,
            r#"<axis xyz="0 0 1"/><dynamics damping="0.5" friction="0"/>"#,
        );
        let e = from_str(&damped, Path::new("t.urdf"), &chain())
            .unwrap_err()
            .to_string();
        assert!(e.contains("\"j1\"") && e.contains("damping"), "{e}");
        let c = UrdfChain {
            tip: "nowhere",
            ..chain()
        };
        let e = from_str(&two_link(""), Path::new("t.urdf"), &c)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("\"nowhere\"") && e.contains("no such link"),
            "{e}"
        );
        let c = UrdfChain {
            base: "tip",
            tip: "a",
            ..chain()
        };
        let e = from_str(&two_link(""), Path::new("t.urdf"), &c)
            .unwrap_err()
            .to_string();
        assert!(e.contains("not below"), "{e}");
        let e = from_str("<robot", Path::new("t.urdf"), &chain()).unwrap_err();
        assert!(matches!(e, UrdfError::Parse { .. }), "{e}");
        let planar = UrdfChain {
            task: TaskSpace::Planar,
            ..chain()
        };
        let e = from_str(&two_link(""), Path::new("t.urdf"), &planar)
            .unwrap_err()
            .to_string();
        assert!(e.contains("x-y plane"), "{e}");
    }

    #[test]
    fn a_fixed_joint_from_the_tip_back_to_the_base_is_refused_as_a_loop() {
        let looped = two_link(
            r#"<joint name="back" type="fixed"><parent link="tip"/><child link="base"/></joint>"#,
        );
        let e = refusal(&looped);
        assert!(
            e.contains("loop") && e.contains("\"back\"") && e.contains("\"j1\""),
            "{e}"
        );
    }

    #[test]
    fn a_link_that_is_the_child_of_two_joints_is_refused() {
        let two_parents = two_link(
            r#"<joint name="again" type="fixed"><parent link="base"/><child link="b"/></joint>"#,
        );
        let e = refusal(&two_parents);
        assert!(e.contains("link \"b\"") && e.contains("two joints"), "{e}");
    }
}
