//! Wire messages exchanged between the plant and the controller.
//!
//! Every payload is a plain `#[repr(C)]` struct of fixed-size arrays with explicit padding, so that
//! it can live in shared memory, be read by processes written in other languages (the layout is
//! documented in `docs/protocol.md`), and be compared byte for byte. Nothing here holds a
//! pointer, a `Vec` or a nalgebra type; conversion happens at the edges. `bytemuck::Pod`
//! (derived, so the compiler checks that no padding is implicit) gives a transport that
//! sends bytes the message's bytes, without `unsafe`. Which transport
//! carries the messages is not this module's concern: each transport declares for itself that
//! these types may be sent as they are (see [`crate::transport`]).

use crate::physics::model::ModelPart;

/// The name under which [`Header`] is registered with a transport; a peer in another language
/// declares its own struct under the same name. The trailing number is the protocol version
/// that changed the layout last.
pub const HEADER_TYPE_NAME: &str = "CosimHeaderV3";
/// The name under which [`PlantState`] is registered with a transport (see
/// [`HEADER_TYPE_NAME`]).
pub const PLANT_STATE_TYPE_NAME: &str = "CosimPlantStateV3";
/// The name under which [`JointCommand`] is registered with a transport (see
/// [`HEADER_TYPE_NAME`]).
pub const JOINT_COMMAND_TYPE_NAME: &str = "CosimJointCommandV4";

/// Largest number of joints a message can carry.
pub const MAX_DOF: usize = 16;
/// Largest task-space dimension a message can carry.
pub const MAX_TASK: usize = 6;
/// Size of [`Header`] on the wire, bytes.
pub const HEADER_SIZE: usize = 56;
/// Version of the wire protocol; both sides must agree at the handshake.
pub const PROTOCOL_VERSION: u32 = 4;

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
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, bytemuck::Pod, bytemuck::Zeroable)]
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
    /// The run token P: a random non-zero number the plant draws when it starts. Every
    /// message of the plant carries it, and a controller echoes it in every message it sends,
    /// beginning with its reply to the plant's `Hello`.
    pub run_token: u64,
    /// In a controller's message: its own random non-zero token C, the same in every message
    /// it sends. In the plant's messages: [`controller_tag`]`(C)` of the controller it is bound
    /// to, or 0 in a `Hello` that invites any controller. The plant never sends C itself, so a
    /// copy of a state's header cannot pass for a command.
    pub controller_token: u64,
}

/// A fresh random non-zero token (run token or controller token) from the operating system's
/// random source.
pub fn new_token() -> u64 {
    loop {
        // getrandom fails only where the OS has no random source at all; fall back to the
        // address-space randomisation and the clock mixed together rather than stop a run.
        let t = getrandom::u64().unwrap_or_else(|_| fallback_entropy());
        if t != 0 {
            return t;
        }
    }
}

fn fallback_entropy() -> u64 {
    use std::hash::{BuildHasher, RandomState};
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    RandomState::new().hash_one((nanos, std::process::id()))
}

/// What the plant puts in `controller_token` for the controller whose token is `c`: the first
/// 8 bytes, read little-endian, of SHA-1 over the 8 little-endian bytes of `c` (in Python:
/// `int.from_bytes(hashlib.sha1(c.to_bytes(8, "little")).digest()[:8], "little")`). A
/// controller recognises states meant for it by this tag; it cannot be turned back into `c`.
pub fn controller_tag(c: u64) -> u64 {
    let d = sha1_smol::Sha1::from(c.to_le_bytes()).digest().bytes();
    let mut b = [0u8; 8];
    b.copy_from_slice(&d[..8]);
    u64::from_le_bytes(b)
}

impl Header {
    /// The `Hello` header of a run of `model` with control period `dt_ns`.
    pub fn for_run(model: &crate::physics::model::RobotModel, dt_ns: u64) -> Header {
        Header {
            protocol: PROTOCOL_VERSION,
            kind: MsgKind::Hello as u32,
            step: 0,
            dof: model.dof() as u32,
            task_dim: model.task_dim() as u32,
            dt_ns,
            model_hash: model.hash(),
            run_token: 0,
            controller_token: 0,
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
#[error(
    "handshake mismatch on {field}: this {own_role} has {own}, the {peer_role} has {peer}{detail}"
)]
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
    /// For the model hash: `"; the models differ in …"` naming the parts, when both sides
    /// sent their part digests; empty otherwise.
    pub detail: String,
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
                    detail: String::new(),
                });
            }
        }
        Ok(())
    }
}

impl Header {
    /// [`Header::check_peer`] with the part digests both `Hello`s carried: a model-hash
    /// mismatch names the parts that differ (`…; the models differ in joint 2 torque limit,
    /// gravity`), or says that the peer sent none.
    pub fn check_peer_hello(
        &self,
        own: &ModelDigests,
        peer: &Header,
        peer_parts: &ModelDigests,
        own_role: &'static str,
        peer_role: &'static str,
    ) -> Result<(), HandshakeMismatch> {
        self.check_peer(peer, own_role, peer_role).map_err(|mut e| {
            if e.field == "model hash" {
                e.detail = match own.differing(peer_parts, self.dof as usize) {
                    Some(parts) if !parts.is_empty() => {
                        let names: Vec<String> = parts.iter().map(|p| p.to_string()).collect();
                        format!("; the models differ in {}", names.join(", "))
                    }
                    Some(_) => "; its part digests are the same (a collision, or a peer that \
                                computes them from another model than its hash)"
                        .into(),
                    None if peer_parts.as_slice().is_empty() => {
                        format!("; the {peer_role} sent no part digests to tell where")
                    }
                    None => format!(
                        "; the {peer_role} sent {} part digests, this {own_role} has {}",
                        peer_parts.as_slice().len(),
                        own.as_slice().len()
                    ),
                };
            }
            e
        })
    }
}

/// State published by the plant at the start of control step k.
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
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
    /// An `Abort` with `header` (kind set to `Abort`) carrying `reason` in `q` and `qd`.
    pub fn abort(header: Header, reason: &str) -> Self {
        let mut s = Self::zeroed(Header {
            kind: MsgKind::Abort as u32,
            ..header
        });
        pack_reason(reason, &mut s.q, &mut s.qd);
        s
    }

    /// The reason an `Abort` state carries.
    pub fn reason(&self) -> Option<String> {
        unpack_reason(&self.q, &self.qd)
    }

    /// A plant `Hello` with `header` (kind set to `Hello`) carrying `parts` in `q`, `qd` and
    /// `tau_applied` (docs/protocol.md, section 4.2).
    pub fn hello(header: Header, parts: &ModelDigests) -> Self {
        let mut s = Self::zeroed(Header {
            kind: MsgKind::Hello as u32,
            ..header
        });
        parts.write(&mut [&mut s.q[..], &mut s.qd[..], &mut s.tau_applied[..]]);
        s
    }

    /// The part digests a plant `Hello` carries (none from a plant that sends zeros).
    pub fn model_digests(&self) -> ModelDigests {
        ModelDigests::read(&[&self.q[..], &self.qd[..], &self.tau_applied[..]])
    }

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
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct JointCommand {
    /// Common header; `header.step` must equal the answered state's step.
    pub header: Header,
    /// Bit i set: the controller predicted joint i+1 to be at its torque limit.
    pub saturated: u32,
    /// Bit 0 ([`FLAG_TASK_NOT_HELD`]): the reconstruction could not hold the task exactly
    /// (least-squares fallback). Bit 1 ([`FLAG_ALLOCATION_REPORTED`]): `task_scale` and
    /// `iterations` are set.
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
    /// Task scale s ∈ [0, 1]: the share of the commanded task acceleration the controller's
    /// torque allocation kept (1: all of it; what a controller that does not scale its task
    /// sends). Read only with [`FLAG_ALLOCATION_REPORTED`]; the plant then refuses a command
    /// with s outside [0, 1] or NaN.
    pub task_scale: f64,
    /// Iterations of the controller's torque allocation at this step (active-set passes,
    /// solver iterations; 0 when none were needed or the controller does not say).
    pub iterations: u32,
    /// The controller's time to compute this command from the state, ns (0: not measured;
    /// saturates at `u32::MAX`, 4.29 s). Goes to `summary.json`, never to the log.
    pub compute_ns: u32,
}

/// Longest reason text an `Abort` carries, bytes of UTF-8 (see [`pack_reason`]).
pub const MAX_REASON_BYTES: usize = 2 * 8 * MAX_DOF - 1;

/// Writes `reason` into the 32 `f64` slots of two arrays of an `Abort` message, which carry no
/// state (see [`pack_text`]). Truncated at a character boundary to [`MAX_REASON_BYTES`].
pub fn pack_reason(reason: &str, a: &mut [f64; MAX_DOF], b: &mut [f64; MAX_DOF]) {
    pack_text(reason, &mut [&mut a[..], &mut b[..]]);
}

/// The reason text [`pack_reason`] wrote, up to the first NUL; `None` when there is none.
/// Bytes that are not UTF-8 are replaced, so whatever a peer sent reads as text.
pub fn unpack_reason(a: &[f64; MAX_DOF], b: &[f64; MAX_DOF]) -> Option<String> {
    unpack_text(&[&a[..], &b[..]])
}

/// Writes `text` into `slots` (taken in order as one run of bytes): UTF-8, NUL-padded, 8
/// bytes per `f64` slot in little-endian order (the slot holds those bytes as its bit pattern,
/// not as a number). Truncated at a character boundary so that at least one NUL remains.
pub fn pack_text(text: &str, slots: &mut [&mut [f64]]) {
    let cap = 8 * slots.iter().map(|s| s.len()).sum::<usize>();
    let mut end = text.len().min(cap.saturating_sub(1));
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    let mut bytes = text.as_bytes()[..end].iter().copied();
    for slot in slots.iter_mut().flat_map(|s| s.iter_mut()) {
        let mut w = [0u8; 8];
        for b in w.iter_mut() {
            *b = bytes.next().unwrap_or(0);
        }
        *slot = f64::from_bits(u64::from_le_bytes(w));
    }
}

/// The text [`pack_text`] wrote into `slots`, up to the first NUL; `None` when empty.
pub fn unpack_text(slots: &[&[f64]]) -> Option<String> {
    let bytes: Vec<u8> = slots
        .iter()
        .flat_map(|s| s.iter())
        .flat_map(|x| x.to_bits().to_le_bytes())
        .collect();
    let end = bytes.iter().position(|&c| c == 0).unwrap_or(bytes.len());
    (end > 0).then(|| String::from_utf8_lossy(&bytes[..end]).into_owned())
}

/// Largest number of model parts a `Hello` can carry: four per joint, then tip, gravity, task.
pub const MAX_MODEL_PARTS: usize = 4 * MAX_DOF + 3;

/// Longest controller name a controller's `Hello` carries, bytes of UTF-8.
pub const MAX_NAME_BYTES: usize = 8 * 2 * MAX_TASK - 1;

/// The 32-bit digests of a model's identity parts ([`RobotModel::identity_parts`]), as a
/// `Hello` carries them so that a mismatch can be named (docs/protocol.md, section 4.2): a
/// u32 count, then that many u32 digests, little-endian, filling the slots' bytes in order.
/// A peer that sends none leaves the slots zero (count 0).
///
/// [`RobotModel::identity_parts`]: crate::physics::model::RobotModel::identity_parts
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ModelDigests {
    count: usize,
    words: [u32; MAX_MODEL_PARTS],
}

impl Default for ModelDigests {
    fn default() -> Self {
        Self {
            count: 0,
            words: [0; MAX_MODEL_PARTS],
        }
    }
}

impl ModelDigests {
    /// The digests of `model`'s parts.
    pub fn of(model: &crate::physics::model::RobotModel) -> Self {
        let mut d = Self::default();
        for (i, (_, w)) in model.identity_parts().into_iter().enumerate() {
            d.words[i] = w;
            d.count = i + 1;
        }
        d
    }

    /// The digests, in the order of the identity's parts; empty when the peer sent none.
    pub fn as_slice(&self) -> &[u32] {
        &self.words[..self.count]
    }

    /// Writes the block into `slots` (48 slots hold the largest one).
    pub fn write(&self, slots: &mut [&mut [f64]]) {
        let mut words = std::iter::once(self.count as u32).chain(self.as_slice().iter().copied());
        for slot in slots.iter_mut().flat_map(|s| s.iter_mut()) {
            let lo = words.next().unwrap_or(0);
            let hi = words.next().unwrap_or(0);
            *slot = f64::from_bits(u64::from(lo) | (u64::from(hi) << 32));
        }
    }

    /// Reads the block [`ModelDigests::write`] wrote; a count larger than the slots or than
    /// [`MAX_MODEL_PARTS`] reads as none.
    pub fn read(slots: &[&[f64]]) -> Self {
        let words: Vec<u32> = slots
            .iter()
            .flat_map(|s| s.iter())
            .flat_map(|x| {
                let b = x.to_bits();
                [b as u32, (b >> 32) as u32]
            })
            .collect();
        let count = words.first().copied().unwrap_or(0) as usize;
        let mut d = Self::default();
        if count <= MAX_MODEL_PARTS && count < words.len() {
            d.count = count;
            d.words[..count].copy_from_slice(&words[1..=count]);
        }
        d
    }

    /// The parts in which a model with these digests and `dof` joints differs from one with
    /// `other`'s; `None` when either side sent none or their counts differ.
    pub fn differing(&self, other: &Self, dof: usize) -> Option<Vec<ModelPart>> {
        if self.count == 0 || self.count != other.count {
            return None;
        }
        Some(
            (0..self.count)
                .filter(|&i| self.words[i] != other.words[i])
                .filter_map(|i| ModelPart::at(i, dof))
                .collect(),
        )
    }
}

/// `JointCommand::flags` bit: the task constraint could not be met (n − s < m or inconsistent).
pub const FLAG_TASK_NOT_HELD: u32 = 1;
/// `JointCommand::flags` bit: `task_scale` and `iterations` are the controller's report. A
/// command without it (e.g. a zero-filled one of a controller that knows nothing of torque
/// allocation) has its task scale recorded as not reported (NaN) and is not judged by it.
pub const FLAG_ALLOCATION_REPORTED: u32 = 2;

/// Whether `s` is a task scale: within [0, 1] (NaN is not).
pub fn is_task_scale(s: f64) -> bool {
    (0.0..=1.0).contains(&s)
}

impl JointCommand {
    /// An `Abort` with `header` (kind set to `Abort`) carrying `reason` in `tau` and `tau_raw`.
    pub fn abort(header: Header, reason: &str) -> Self {
        let mut c = Self::zeroed(Header {
            kind: MsgKind::Abort as u32,
            ..header
        });
        pack_reason(reason, &mut c.tau, &mut c.tau_raw);
        c
    }

    /// The task scale and iterations the command reports; `None` without
    /// [`FLAG_ALLOCATION_REPORTED`], whatever its fields hold.
    pub fn reported_allocation(&self) -> Option<(f64, u32)> {
        (self.flags & FLAG_ALLOCATION_REPORTED != 0).then_some((self.task_scale, self.iterations))
    }

    /// The reason an `Abort` command carries.
    pub fn reason(&self) -> Option<String> {
        unpack_reason(&self.tau, &self.tau_raw)
    }

    /// A controller `Hello` with `header` (kind set to `Hello`) carrying `parts` in `tau`,
    /// `tau_raw` and `vnull_d` and the controller's `name` (at most [`MAX_NAME_BYTES`]) in
    /// `p_d` and `v_d` (docs/protocol.md, section 4.2).
    pub fn hello(header: Header, parts: &ModelDigests, name: &str) -> Self {
        let mut c = Self::zeroed(Header {
            kind: MsgKind::Hello as u32,
            ..header
        });
        parts.write(&mut [&mut c.tau[..], &mut c.tau_raw[..], &mut c.vnull_d[..]]);
        pack_text(name, &mut [&mut c.p_d[..], &mut c.v_d[..]]);
        c
    }

    /// The part digests a controller `Hello` carries (none from a controller that sends zeros).
    pub fn model_digests(&self) -> ModelDigests {
        ModelDigests::read(&[&self.tau[..], &self.tau_raw[..], &self.vnull_d[..]])
    }

    /// The name a controller `Hello` carries; `None` when it sent none.
    pub fn controller_name(&self) -> Option<String> {
        unpack_text(&[&self.p_d[..], &self.v_d[..]])
    }

    /// A command with the given header, zero torques and diagnostics, and the task kept
    /// whole (`task_scale` 1).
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
            task_scale: 1.0,
            iterations: 0,
            compute_ns: 0,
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
        assert_eq!(size_of::<Header>(), HEADER_SIZE);
        assert_eq!(offset_of!(Header, step), 8);
        assert_eq!(offset_of!(Header, dof), 16);
        assert_eq!(offset_of!(Header, dt_ns), 24);
        assert_eq!(offset_of!(Header, model_hash), 32);
        assert_eq!(offset_of!(Header, run_token), 40);
        assert_eq!(offset_of!(Header, controller_token), 48);
        assert_eq!(HEADER_SIZE, 56);
        assert_eq!(size_of::<PlantState>(), 56 + 3 * 8 * MAX_DOF);
        assert_eq!(size_of::<PlantState>(), 440);
        assert_eq!(offset_of!(PlantState, q), 56);
        assert_eq!(offset_of!(JointCommand, saturated), 56);
        assert_eq!(offset_of!(JointCommand, tau), 64);
        assert_eq!(
            offset_of!(JointCommand, vnull_d),
            64 + 2 * 8 * MAX_DOF + 2 * 8 * MAX_TASK
        );
        assert_eq!(
            offset_of!(JointCommand, task_residual),
            64 + 3 * 8 * MAX_DOF + 2 * 8 * MAX_TASK
        );
        let task_scale = 64 + 3 * 8 * MAX_DOF + 2 * 8 * MAX_TASK + 8;
        assert_eq!(offset_of!(JointCommand, task_scale), task_scale);
        assert_eq!(offset_of!(JointCommand, iterations), task_scale + 8);
        assert_eq!(offset_of!(JointCommand, compute_ns), task_scale + 12);
        assert_eq!(size_of::<JointCommand>(), task_scale + 16);
        assert_eq!(size_of::<JointCommand>(), 568);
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

    /// The tag is SHA-1's first 8 bytes: SHA-1 of eight zero bytes is
    /// 05fe405753166f125559e7c9ac558654f107c7e9 (Python: `hashlib.sha1(bytes(8)).hexdigest()`).
    #[test]
    fn controller_tag_is_the_documented_sha1_prefix() {
        assert_eq!(
            controller_tag(0),
            u64::from_le_bytes([0x05, 0xfe, 0x40, 0x57, 0x53, 0x16, 0x6f, 0x12])
        );
        assert_ne!(controller_tag(1), controller_tag(2));
        assert_ne!(controller_tag(7), 7);
    }

    #[test]
    fn an_abort_carries_its_reason_as_text() {
        let h = Header::default();
        let s = PlantState::abort(h, "writing outputs: No space left on device");
        assert_eq!(s.header.kind, MsgKind::Abort as u32);
        assert_eq!(
            s.reason().as_deref(),
            Some("writing outputs: No space left on device")
        );
        // The bytes are where the doc says: little-endian, 8 per slot, starting at q[0].
        assert_eq!(s.q[0].to_bits().to_le_bytes(), *b"writing ");
        let c = JointCommand::abort(h, "é".repeat(200).as_str());
        let r = c.reason().unwrap();
        assert!(
            r.len() <= MAX_REASON_BYTES && r.chars().all(|ch| ch == 'é'),
            "{r}"
        );
        assert_eq!(r.chars().count(), MAX_REASON_BYTES / 2);
        assert_eq!(JointCommand::zeroed(h).reason(), None);
    }

    /// The part digests travel as the doc says: a u32 count, then the digests, two per slot
    /// (low word first); zero slots read as none.
    #[test]
    fn a_hello_carries_the_part_digests_and_the_controller_name() {
        let model = crate::physics::model::RobotModel::paper_3r();
        let parts = ModelDigests::of(&model);
        assert_eq!(parts.as_slice().len(), 4 * 3 + 3);
        let s = PlantState::hello(Header::default(), &parts);
        assert_eq!(s.header.kind, MsgKind::Hello as u32);
        assert_eq!(s.model_digests(), parts);
        let d = parts.as_slice();
        assert_eq!(s.q[0].to_bits(), u64::from(15u32) | (u64::from(d[0]) << 32));
        assert_eq!(s.q[1].to_bits(), u64::from(d[1]) | (u64::from(d[2]) << 32));
        let c = JointCommand::hello(Header::default(), &parts, "joint-pd");
        assert_eq!(c.model_digests(), parts);
        assert_eq!(c.controller_name().as_deref(), Some("joint-pd"));
        assert_eq!(c.p_d[0].to_bits().to_le_bytes(), *b"joint-pd");
        // A peer that sends zeros sends neither.
        let z = JointCommand::zeroed(Header::default());
        assert!(z.model_digests().as_slice().is_empty());
        assert_eq!(z.controller_name(), None);
        assert_eq!(z.model_digests().differing(&parts, 3), None);
        // A name longer than the room is cut at a character boundary.
        let long = JointCommand::hello(Header::default(), &parts, &"ü".repeat(80));
        let name = long.controller_name().unwrap();
        assert!(name.len() <= MAX_NAME_BYTES && name.chars().all(|ch| ch == 'ü'));
        // A count beyond the slots reads as none rather than as garbage.
        let mut bad = s;
        bad.q[0] = f64::from_bits(1000);
        assert!(bad.model_digests().as_slice().is_empty());
    }

    #[test]
    fn tokens_are_non_zero_and_differ() {
        let a: Vec<u64> = (0..64).map(|_| new_token()).collect();
        assert!(a.iter().all(|&t| t != 0));
        let distinct: std::collections::BTreeSet<_> = a.iter().collect();
        assert_eq!(distinct.len(), a.len());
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
