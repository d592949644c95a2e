//! A model written out as URDF, for viewers that draw a robot from its description (Foxglove's
//! 3-D panel, RViz): the chain as [`RobotModel`] holds it, whatever it was built from.
//!
//! The links are `base` (the world frame), `link1` … `linkn` (the body each joint moves) and
//! `tip` (the task frame, fixed to `linkn`); the joints keep the model's names. Each link's
//! inertial block is the model's body, so the file reads back ([`super::urdf`]) into the same
//! dynamics, up to the rounding of the joint rotations through roll-pitch-yaw angles. Each
//! moving link is drawn as a cylinder from its origin to the next joint (or the tip) with a
//! sphere at its joint, sized to the arm's reach. What URDF cannot say is written as near as it
//! can: an asymmetric torque limit becomes the symmetric `effort` of its larger magnitude.

use std::fmt::Write as _;

use nalgebra::{Matrix3, Rotation3, Vector3};

use crate::physics::model::{JointKind, RobotModel};

/// The name of link `i` (0: the base, n + 1: the tip) in [`to_urdf`]'s description.
pub fn link_name(model: &RobotModel, i: usize) -> String {
    match i {
        0 => "base".into(),
        i if i > model.dof() => "tip".into(),
        i => format!("link{i}"),
    }
}

/// `s` as XML attribute text.
fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            c => out.push(c),
        }
    }
    out
}

/// The name of the fixed joint from the last link to the tip: `tip_joint`, with `_` added
/// until no joint of the model has it.
pub fn tip_joint_name(model: &RobotModel) -> String {
    let mut name = "tip_joint".to_string();
    while model.joints().iter().any(|j| j.name == name) {
        name.push('_');
    }
    name
}

/// Roll, pitch and yaw of a rotation matrix in URDF's convention (R = Rz(yaw) Ry(pitch) Rx(roll)).
fn rpy(rot: &Matrix3<f64>) -> [f64; 3] {
    if *rot == Matrix3::identity() {
        return [0.0; 3];
    }
    let (r, p, y) = Rotation3::from_matrix_unchecked(*rot).euler_angles();
    [r, p, y]
}

fn origin(out: &mut String, rot: &Matrix3<f64>, pos: &Vector3<f64>) {
    let [r, p, y] = rpy(rot);
    let _ = write!(
        out,
        r#"<origin xyz="{} {} {}" rpy="{r} {p} {y}"/>"#,
        pos.x, pos.y, pos.z
    );
}

/// The segment drawn for body `i` (0-based): from its origin to the next joint, or to the tip
/// for the last body, in its own frame.
fn segment(model: &RobotModel, i: usize) -> Vector3<f64> {
    match model.joints().get(i + 1) {
        Some(next) => next.translation,
        None => *model.tip_translation(),
    }
}

/// The model as URDF text (see the module documentation).
pub fn to_urdf(model: &RobotModel) -> String {
    let n = model.dof();
    let reach: f64 = (0..n).map(|i| segment(model, i).norm()).sum::<f64>()
        + model.joints().first().map_or(0.0, |j| j.translation.norm());
    let radius = (0.025 * reach).clamp(0.005, 0.05);
    let name = escape(model.name());
    let mut out = String::new();
    let _ = writeln!(out, r#"<?xml version="1.0"?>"#);
    let _ = writeln!(
        out,
        "<!-- Written by cosim from the model it simulates: links base, link1..link{n}, tip. -->"
    );
    let _ = writeln!(out, r#"<robot name="{name}">"#);
    let _ = writeln!(
        out,
        r#"  <material name="link"><color rgba="0.55 0.6 0.7 1"/></material>"#
    );
    let _ = writeln!(
        out,
        r#"  <material name="joint"><color rgba="0.2 0.25 0.35 1"/></material>"#
    );
    let _ = writeln!(out, r#"  <link name="base"/>"#);
    for (i, body) in model.bodies().iter().enumerate() {
        let _ = writeln!(out, r#"  <link name="{}">"#, link_name(model, i + 1));
        let _ = write!(out, "    <inertial>");
        origin(&mut out, &Matrix3::identity(), &body.com);
        let c = &body.inertia;
        let _ = writeln!(
            out,
            r#"<mass value="{}"/><inertia ixx="{}" ixy="{}" ixz="{}" iyy="{}" iyz="{}" izz="{}"/></inertial>"#,
            body.mass,
            c[(0, 0)],
            c[(0, 1)],
            c[(0, 2)],
            c[(1, 1)],
            c[(1, 2)],
            c[(2, 2)]
        );
        let _ = write!(out, "    <visual>");
        origin(&mut out, &Matrix3::identity(), &Vector3::zeros());
        let _ = writeln!(
            out,
            r#"<geometry><sphere radius="{}"/></geometry><material name="joint"/></visual>"#,
            1.4 * radius
        );
        let seg = segment(model, i);
        let length = seg.norm();
        if length > 1e-9 {
            // A cylinder lies along its frame's z axis, centred on its origin.
            let rot = Rotation3::rotation_between(&Vector3::z(), &seg).unwrap_or_else(|| {
                Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
            });
            let _ = write!(out, "    <visual>");
            origin(&mut out, rot.matrix(), &(seg / 2.0));
            let _ = writeln!(
                out,
                r#"<geometry><cylinder radius="{radius}" length="{length}"/></geometry><material name="link"/></visual>"#
            );
        }
        let _ = writeln!(out, "  </link>");
    }
    let _ = writeln!(out, r#"  <link name="tip"/>"#);
    for (i, j) in model.joints().iter().enumerate() {
        let kind = match j.kind {
            JointKind::Revolute if j.position_limit.is_none() => "continuous",
            JointKind::Revolute => "revolute",
            JointKind::Prismatic => "prismatic",
        };
        let jname = escape(&j.name);
        let _ = write!(out, r#"  <joint name="{jname}" type="{kind}">"#);
        let _ = write!(
            out,
            r#"<parent link="{}"/><child link="{}"/>"#,
            link_name(model, i),
            link_name(model, i + 1)
        );
        origin(&mut out, &j.rotation, &j.translation);
        let _ = write!(
            out,
            r#"<axis xyz="{} {} {}"/>"#,
            j.axis.x, j.axis.y, j.axis.z
        );
        let effort = model.torque_limits()[i].map_or(0.0, |l| l.lower.abs().max(l.upper.abs()));
        let [lower, upper] = j.position_limit.unwrap_or([0.0, 0.0]);
        let _ = writeln!(
            out,
            r#"<limit lower="{lower}" upper="{upper}" effort="{effort}" velocity="{}"/></joint>"#,
            j.velocity_limit.unwrap_or(0.0)
        );
    }
    let _ = write!(
        out,
        r#"  <joint name="{}" type="fixed"><parent link="{}"/><child link="tip"/>"#,
        escape(&tip_joint_name(model)),
        link_name(model, n)
    );
    origin(&mut out, model.tip_rotation(), model.tip_translation());
    let _ = writeln!(out, "</joint>");
    let _ = writeln!(out, "</robot>");
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::urdf::{from_str, UrdfChain};
    use crate::physics::dynamics::{forward_kinematics, RobotData};
    use crate::physics::model::TaskSpace;
    use nalgebra::DVector;
    use std::path::Path;

    fn read_back(model: &RobotModel) -> RobotModel {
        let text = to_urdf(model);
        from_str(
            &text,
            Path::new("written.urdf"),
            &UrdfChain {
                base: "base",
                tip: "tip",
                task: model.task_space(),
                gravity: model.gravity(),
            },
        )
        .unwrap_or_else(|e| panic!("{e}\n{text}"))
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-12 * (1.0 + a.abs().max(b.abs()))
    }

    /// Reading the written URDF back with the URDF importer gives the model's dynamics: the
    /// same inertia matrix, bias torques and tip position at an arbitrary state (two readers
    /// of one chain, compared by what they compute, not by their fields).
    #[test]
    fn a_written_urdf_reads_back_into_the_same_dynamics() {
        let panda = crate::formats::urdf::load(
            &Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/panda_like.urdf"),
            &UrdfChain {
                base: "panda_link0",
                tip: "panda_hand_tcp",
                task: TaskSpace::Position,
                gravity: Vector3::new(0.0, 0.0, -9.81),
            },
        )
        .unwrap();
        for model in [RobotModel::paper_3r(), panda] {
            let back = read_back(&model);
            let n = model.dof();
            assert_eq!(back.dof(), n);
            let q = DVector::from_fn(n, |i, _| 0.3 + 0.17 * i as f64);
            let qd = DVector::from_fn(n, |i, _| -0.4 + 0.11 * i as f64);
            let (mut a, mut b) = (RobotData::new(&model), RobotData::new(&back));
            for (m, d) in [(&model, &mut a), (&back, &mut b)] {
                crate::physics::dynamics::crba(m, d, &q);
                crate::physics::dynamics::nonlinear_effects(m, d, &q, &qd);
            }
            for (x, y) in a.m.iter().zip(b.m.iter()).chain(a.h.iter().zip(b.h.iter())) {
                assert!(close(*x, *y), "{}: {x} vs {y}", model.name());
            }
            forward_kinematics(&model, &mut a, &q);
            forward_kinematics(&back, &mut b, &q);
            assert!(
                (a.p - b.p).norm() < 1e-12,
                "{}: tip {} vs {}",
                model.name(),
                a.p,
                b.p
            );
            for (i, l) in model.torque_limits().iter().enumerate() {
                let effort = l.map(|l| l.upper);
                assert_eq!(back.torque_limits()[i].map(|l| l.upper), effort);
            }
        }
    }

    /// The links are named base, link1..linkn and tip, each joint joins consecutive links,
    /// and every moving link is drawn; names that XML or the file's own tip joint would trip
    /// over come through as they are.
    #[test]
    fn the_description_names_its_links_as_the_transforms_do() {
        let mut parts = RobotModel::paper_3r().parts();
        parts.name = "arm -- \"<&>\"".into();
        parts.joints[0].name = "tip_joint".into();
        parts.joints[1].name = "a<b>&\"c'".into();
        let model = RobotModel::from_parts(parts).unwrap();
        let text = to_urdf(&model);
        let robot = urdf_rs::read_from_string(&text).unwrap();
        let names: Vec<&str> = robot.links.iter().map(|l| l.name.as_str()).collect();
        assert_eq!(names, ["base", "link1", "link2", "link3", "tip"]);
        for (i, j) in robot.joints.iter().enumerate() {
            assert_eq!(j.parent.link, link_name(&model, i));
            assert_eq!(j.child.link, link_name(&model, i + 1));
        }
        for l in &robot.links[1..4] {
            assert_eq!(l.visual.len(), 2, "{}: a sphere and a cylinder", l.name);
        }
        assert_eq!(robot.name, model.name());
        assert_eq!(robot.joints[0].name, "tip_joint");
        assert_eq!(robot.joints[1].name, "a<b>&\"c'");
        assert_eq!(robot.joints[3].name, "tip_joint_");
        assert_eq!(read_back(&model).dof(), 3);
    }
}
