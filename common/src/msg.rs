//! Wire messages exchanged between the plant and the controller.
//!
//! Every payload is a plain `#[repr(C)]` struct of fixed-size arrays with explicit padding, so that
//! it can live in iceoryx2 shared memory, be read by processes written in other languages (the
//! layout is documented in `docs/protocol.md`), and be compared byte for byte. Nothing here holds a
//! pointer, a `Vec` or a nalgebra type; conversion happens at the edges.

use iceoryx2::prelude::ZeroCopySend;

/// Largest number of joints a message can carry.
pub const MAX_DOF: usize = 16;
/// Largest task-space dimension a message can carry.
pub const MAX_TASK: usize = 6;
/// Version of the wire protocol; both sides must agree at the handshake.
pub const PROTOCOL_VERSION: u32 = 2;

/// What a [`PlantState`] or [`JointCommand`] message means.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum MsgKind {
    /// Handshake: carries the sender's [`Header`] values, no state.
    Hello = 1,
    /// A state to act on (plant) or the command answering it (controller).
    Step = 2,
    /// The plant ended the run; the controller should exit successfully.
    End = 3,
    /// The sender gives up (handshake mismatch or internal error); `step` tells where.
    Abort = 4,
}

impl MsgKind {
    /// Decodes the `kind` field of a received message.
    pub fn from_u32(v: u32) -> Option<Self> {
        match v {
            1 => Some(Self::Hello),
            2 => Some(Self::Step),
            3 => Some(Self::End),
            4 => Some(Self::Abort),
            _ => None,
        }
    }
}

/// Fields every message starts with; the handshake compares them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("CosimHeaderV2")]
#[repr(C)]
pub struct Header {
    /// [`PROTOCOL_VERSION`] of the sender.
    pub protocol: u32,
    /// A [`MsgKind`] as `u32`.
    pub kind: u32,
    /// Control step k this message belongs to; time is `step * dt_ns`.
    pub step: u64,
    /// Number of joints n of the robot model (≤ [`MAX_DOF`]).
    pub dof: u32,
    /// Task-space dimension m (≤ [`MAX_TASK`]).
    pub task_dim: u32,
    /// Control period in nanoseconds.
    pub dt_ns: u64,
    /// Hash of the robot model and its actuator limits (see `RobotModel::hash`).
    pub model_hash: u64,
}

impl Header {
    /// The `Hello` header of a run of `model` with control period `dt_ns`.
    pub fn for_run(model: &crate::model::RobotModel, dt_ns: u64) -> Header {
        Header {
            protocol: PROTOCOL_VERSION,
            kind: MsgKind::Hello as u32,
            step: 0,
            dof: model.dof() as u32,
            task_dim: model.task_dim() as u32,
            dt_ns,
            model_hash: model.hash(),
        }
    }

    /// A header of the given kind for `step`, copying the run constants from `base`.
    pub fn with(base: &Header, kind: MsgKind, step: u64) -> Header {
        Header {
            kind: kind as u32,
            step,
            ..*base
        }
    }

    /// The decoded kind, or `None` for an unknown value.
    pub fn msg_kind(&self) -> Option<MsgKind> {
        MsgKind::from_u32(self.kind)
    }
}

/// A handshake field on which the two sides of a run disagree.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("handshake mismatch on {field}: this {own_role} has {own}, the {peer_role} has {peer}")]
pub struct HandshakeMismatch {
    /// Which field differs.
    pub field: &'static str,
    /// Role of the checking side.
    pub own_role: &'static str,
    /// Its value.
    pub own: String,
    /// Role of the peer.
    pub peer_role: &'static str,
    /// The peer's value.
    pub peer: String,
}

impl Header {
    /// Checks the run constants of a peer's `Hello` against ours: protocol version, dof, task
    /// dimension, control period and model hash must all be equal.
    pub fn check_peer(
        &self,
        peer: &Header,
        own_role: &'static str,
        peer_role: &'static str,
    ) -> Result<(), HandshakeMismatch> {
        let fields: [(&'static str, u64, u64, bool); 5] = [
            (
                "protocol version",
                self.protocol.into(),
                peer.protocol.into(),
                false,
            ),
            ("dof", self.dof.into(), peer.dof.into(), false),
            (
                "task dimension",
                self.task_dim.into(),
                peer.task_dim.into(),
                false,
            ),
            ("dt_ns", self.dt_ns, peer.dt_ns, false),
            ("model hash", self.model_hash, peer.model_hash, true),
        ];
        for (field, own, theirs, hex) in fields {
            if own != theirs {
                let show = |v: u64| {
                    if hex {
                        format!("{v:#018x}")
                    } else {
                        v.to_string()
                    }
                };
                return Err(HandshakeMismatch {
                    field,
                    own_role,
                    own: show(own),
                    peer_role,
                    peer: show(theirs),
                });
            }
        }
        Ok(())
    }
}

/// State published by the plant at the start of control step k.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("CosimPlantStateV2")]
#[repr(C)]
pub struct PlantState {
    /// Common header; `header.step` is k.
    pub header: Header,
    /// Joint positions q(t_k), rad, first `dof` entries used.
    pub q: [f64; MAX_DOF],
    /// Joint velocities q̇(t_k), rad/s.
    pub qd: [f64; MAX_DOF],
    /// Torque the actuators applied over the previous step, N·m (after limits).
    pub tau_applied: [f64; MAX_DOF],
}

impl PlantState {
    /// An all-zero state with the given header.
    pub fn zeroed(header: Header) -> Self {
        Self {
            header,
            q: [0.0; MAX_DOF],
            qd: [0.0; MAX_DOF],
            tau_applied: [0.0; MAX_DOF],
        }
    }
}

/// Command answering [`PlantState`] k, held constant by the plant over `[t_k, t_k + dt]`.
///
/// Besides the torque it carries the controller's diagnostics so that the plant can record a
/// complete log: the torque before any limit handling, and the desired task and null motion.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("CosimJointCommandV2")]
#[repr(C)]
pub struct JointCommand {
    /// Common header; `header.step` must equal the answered state's step.
    pub header: Header,
    /// Bit i set: the controller predicted joint i+1 to be at its torque limit.
    pub saturated: u32,
    /// Bit 0: the reconstruction could not hold the task exactly (least-squares fallback).
    pub flags: u32,
    /// Commanded joint torque τ, N·m.
    pub tau: [f64; MAX_DOF],
    /// Torque of the nominal control law before any limit handling, N·m.
    pub tau_raw: [f64; MAX_DOF],
    /// Desired task coordinates x_d(t_k), first m entries: tip position, m; for a pose task
    /// (m = 6) then the rotation vector of the desired tip orientation, rad.
    pub p_d: [f64; MAX_TASK],
    /// Desired task velocity ẋ_d(t_k): linear, m/s; angular (pose tasks), rad/s.
    pub v_d: [f64; MAX_TASK],
    /// Desired null velocity q̇_null,d (first r = n − m entries), rad/s.
    pub vnull_d: [f64; MAX_DOF],
    /// With [`FLAG_TASK_NOT_HELD`]: the task acceleration the reconstruction could not deliver,
    /// |J M⁻¹ τ̃ − d| (m/s², rad/s² for orientation rows); 0 otherwise.
    pub task_residual: f64,
}

/// `JointCommand::flags` bit: the task constraint could not be met (n − s < m or inconsistent).
pub const FLAG_TASK_NOT_HELD: u32 = 1;

impl JointCommand {
    /// An all-zero command with the given header.
    pub fn zeroed(header: Header) -> Self {
        Self {
            header,
            saturated: 0,
            flags: 0,
            tau: [0.0; MAX_DOF],
            tau_raw: [0.0; MAX_DOF],
            p_d: [0.0; MAX_TASK],
            v_d: [0.0; MAX_TASK],
            vnull_d: [0.0; MAX_DOF],
            task_residual: 0.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::mem::{align_of, offset_of, size_of};

    /// The documented wire layout (docs/protocol.md) must not drift.
    #[test]
    fn layout_matches_protocol_doc() {
        assert_eq!(size_of::<Header>(), 40);
        assert_eq!(offset_of!(Header, step), 8);
        assert_eq!(offset_of!(Header, dof), 16);
        assert_eq!(offset_of!(Header, dt_ns), 24);
        assert_eq!(offset_of!(Header, model_hash), 32);
        assert_eq!(size_of::<PlantState>(), 40 + 3 * 8 * MAX_DOF);
        assert_eq!(offset_of!(PlantState, q), 40);
        assert_eq!(offset_of!(JointCommand, saturated), 40);
        assert_eq!(offset_of!(JointCommand, tau), 48);
        assert_eq!(
            offset_of!(JointCommand, vnull_d),
            48 + 2 * 8 * MAX_DOF + 2 * 8 * MAX_TASK
        );
        assert_eq!(
            offset_of!(JointCommand, task_residual),
            48 + 3 * 8 * MAX_DOF + 2 * 8 * MAX_TASK
        );
        assert_eq!(
            size_of::<JointCommand>(),
            48 + 3 * 8 * MAX_DOF + 2 * 8 * MAX_TASK + 8
        );
        assert_eq!(align_of::<JointCommand>(), 8);
    }

    #[test]
    fn handshake_names_both_values() {
        let a = Header {
            protocol: PROTOCOL_VERSION,
            dof: 3,
            task_dim: 2,
            dt_ns: 1_000_000,
            model_hash: 7,
            ..Header::default()
        };
        assert!(a.check_peer(&a, "plant", "controller").is_ok());
        let b = Header { dof: 4, ..a };
        let e = a
            .check_peer(&b, "plant", "controller")
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "handshake mismatch on dof: this plant has 3, the controller has 4"
        );
        let c = Header { model_hash: 8, ..a };
        assert!(a
            .check_peer(&c, "controller", "plant")
            .unwrap_err()
            .to_string()
            .contains("0x0000000000000008"));
        let d = Header { dt_ns: 2, ..a };
        assert!(a.check_peer(&d, "p", "c").unwrap_err().field == "dt_ns");
    }

    #[test]
    fn kind_round_trip_and_unknown() {
        for k in [MsgKind::Hello, MsgKind::Step, MsgKind::End, MsgKind::Abort] {
            assert_eq!(MsgKind::from_u32(k as u32), Some(k));
        }
        assert_eq!(MsgKind::from_u32(0), None);
        assert_eq!(MsgKind::from_u32(99), None);
    }
}
