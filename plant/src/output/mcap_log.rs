//! `log.mcap` (`[output] mcap = true`): the run in MCAP, the log format Foxglove and
//! PlotJuggler open and ROS 2 bags use, written by [`McapLog`] beside `log.csv`.
//!
//! (About 1,250 lines in one file, its tests in `launch/tests/mcap.rs` and
//! `plant/tests/disk_full.rs`: the message types, their JSON Schemas, the room reserved on the
//! disk and the writing thread are one format's writer, and the byte budgets the room is
//! reserved by (`MESSAGE_RECORD`, `CHUNK_INDEX`, the start's estimate in `Writer::start`) are
//! worked out from the records those schemas and topics produce, next to them.)
//!
//! Every message is JSON (`message_encoding` "json") with a JSON Schema (`jsonschema`), which
//! both viewers decode without plugins. Message times are simulated time, step k × dt in
//! nanoseconds. One message per topic for every row `log.csv` has (`output.log_every`):
//!
//! | topic | schema | content |
//! |---|---|---|
//! | `/joint_states` | `cosim.JointState` | `step`, `t`, `q`, `qd`, `tau_raw`, `tau_cmd`, `tau`, `saturated` (the mask) and `at_limit` (per joint) |
//! | `/task` | `cosim.Task` | `p`, `p_d`, `v`, `v_d`, `vnull`, `vnull_d` |
//! | `/controller` | `cosim.ControllerDiagnostics` | `task_not_held`, `task_residual`, `task_scale`, `allocation_iterations`, `applied_task_residual`, `applied_null_degradation` |
//! | `/tf` | `foxglove.FrameTransforms` | link i−1 → link i for every joint at q(t_k), and linkn → tip |
//! | `/scene` | `foxglove.SceneUpdate` | spheres at the tip and its target; the desired and actual tip paths, drawn as they are travelled |
//!
//! plus `/robot_description` (`std_msgs/String`, one message at t = 0: the URDF of
//! [`cosim_common::formats::urdf_write`], which Foxglove's 3-D panel draws and moves with
//! `/tf`), `/events` (`foxglove.Log`: the lines of `events.log`), the attachments `robot.urdf`
//! and `model.json`, and a metadata record `cosim` (run id, label, model, joint names, dt).
//! The values are the log's own f64s, written as the shortest text that reads back to the
//! same number, so the file holds exactly what `log.csv` holds.
//!
//! The file is written on a thread of its own: the run hands each record over a bounded
//! queue (no allocation on the run's side) and the thread computes the transforms, encodes
//! and compresses (zstd chunks). A full queue makes the run wait rather than lose a record.
//! [`Recorder::flush`] finishes the file (summary and index); a run that ends in an error
//! finishes it too, and a process killed outright leaves every completed chunk readable
//! (`mcap recover`).
//!
//! # A disk that fills
//!
//! The file keeps room reserved on its disk ahead of what it has written (`Room`: blocks
//! allocated past the end of the file with `fallocate(FALLOC_FL_KEEP_SIZE)`, which tmpfs,
//! ext4, XFS and Btrfs support), enough for the rest of the chunk being written whatever
//! zstd makes of it, the chunk's message indexes, the summary section and the footer. Rows
//! go into the file only once the room for them and for the file's end is reserved; when it
//! cannot be (the disk or the quota is full), the file is finished at once into the room
//! already reserved: the open chunk with every row before, the summary and the footer. So
//! a standard reader reads every row the file took, and the run gets the error, naming the
//! file, at its next record. A row goes in whole (all its topics) or not at all. When the
//! file is finished the room left over is given back (`FALLOC_FL_PUNCH_HOLE`).
//!
//! Why a reservation and not a truncation after a failed write: once a write of the `mcap`
//! crate's writer fails, the writer refuses every further call, so its summary can no longer
//! be written, and the room a truncation gives back (part of one chunk) need not hold the
//! summary, which repeats the schemas. The reservation costs one `fallocate` per
//! `RESERVE_STEP` (64 KiB) of file and, on a disk that fills, the part of the disk it holds
//! at that moment: at most a chunk (`CHUNK_TARGET`, 256 KiB before compression), the summary
//! and a step, so the file ends at about 0.8 MiB on a 1 MiB disk. A process killed outright
//! leaves that room allocated past the end of the file until the file is removed. Where the
//! file system cannot reserve (no `fallocate`), the file is written as before: a write that
//! fails leaves the chunks completed before it, for `mcap recover`.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::Arc;
use std::thread::JoinHandle;

use cosim_common::formats::urdf_write::{link_name, to_urdf};
use cosim_common::physics::dynamics::axis_rotation;
use cosim_common::physics::model::{JointKind, RobotModel};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use serde::Serialize;
use serde_json::json;

use super::{Event, EventText, Recorder, StepRecord};
use crate::out_dir::create_file;

/// Name of the MCAP log in a run's output directory.
pub const MCAP_FILE: &str = "log.mcap";

/// Records queued between the run and the writing thread.
const QUEUE: usize = 1024;

/// Rows per drawn piece of the tip paths on `/scene`.
const PATH_PIECE: usize = 100;

/// Uncompressed bytes after which the writer finishes a chunk. The room kept reserved ahead
/// of the file's end is about this much (a chunk may not compress at all), so it is the part
/// of a disk that fills which the file leaves unused; 256 KiB compresses about as well as
/// the `mcap` crate's 1 MiB on these rows.
const CHUNK_TARGET: u64 = 256 << 10;

/// The reservation grows by at least this much at a time.
const RESERVE_STEP: u64 = 64 << 10;

/// What the run hands to the writing thread.
enum Msg {
    Step(Box<StepRecord>),
    Event { step: u64, level: u8, text: String },
}

/// Writes `log.mcap` (see the module documentation) on a thread of its own.
pub struct McapLog {
    tx: Option<SyncSender<Msg>>,
    thread: Option<JoinHandle<std::io::Result<()>>>,
    text: EventText,
    last_step: u64,
    /// One boxed record per queue slot, reused: the run moves records into these, so handing
    /// one over allocates nothing once the queue has cycled.
    spare: Receiver<Box<StepRecord>>,
    result: Option<std::io::Result<()>>,
}

impl std::fmt::Debug for McapLog {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("McapLog")
    }
}

fn io_err(e: mcap::McapError) -> std::io::Error {
    std::io::Error::other(format!("{MCAP_FILE}: {e}"))
}

impl McapLog {
    /// Creates the log at `path` (a new file; an existing one is an error) for a run of
    /// `model` with control period `dt_ns`, writes its description (schemas, channels, robot
    /// description, attachments, metadata) and starts the writing thread, on `cpus` when
    /// given (the CPUs of the run's two processes, so that the thread can use the
    /// controller's while the plant's is busy) and otherwise where the plant runs.
    pub fn create(
        path: &Path,
        run: &str,
        label: &str,
        model: &RobotModel,
        dt_ns: u64,
        cpus: Option<Vec<usize>>,
    ) -> std::io::Result<Self> {
        let file = create_file(path)?;
        let mut writer = Writer::start(file, run, label, model, dt_ns)?;
        let (tx, rx) = sync_channel::<Msg>(QUEUE);
        let (spare_tx, spare) = sync_channel::<Box<StepRecord>>(QUEUE + 2);
        for _ in 0..QUEUE + 2 {
            let _ = spare_tx.try_send(Box::new(StepRecord::new(0, 0, 0)));
        }
        let back = spare_tx.clone();
        let thread = std::thread::Builder::new()
            .name("cosim-mcap".into())
            .spawn(move || {
                if let Some(cpus) = cpus {
                    // Best effort: a thread that stays on the plant's CPU only runs slower.
                    let _ = cosim_common::placement::allow_this_thread(&cpus);
                }
                let mut result = Ok(());
                for msg in rx {
                    result = match msg {
                        Msg::Step(rec) => {
                            let r = writer.step(&rec);
                            let _ = back.try_send(rec);
                            r
                        }
                        Msg::Event { step, level, text } => writer.event(step, level, &text),
                    };
                    if result.is_err() {
                        // The queue closes with the receiver: the run's next record
                        // fails with this error (see `send`).
                        break;
                    }
                }
                result.and_then(|()| writer.finish())
            })?;
        Ok(Self {
            tx: Some(tx),
            thread: Some(thread),
            text: EventText::default(),
            last_step: 0,
            spare,
            result: None,
        })
    }

    /// Ends the queue, waits for the thread to finish the file and keeps its result.
    fn finish(&mut self) -> std::io::Result<()> {
        self.tx = None;
        if let Some(t) = self.thread.take() {
            self.result = Some(match t.join() {
                Ok(r) => r,
                Err(_) => Err(std::io::Error::other(format!(
                    "{MCAP_FILE}: the writing thread panicked"
                ))),
            });
        }
        match &self.result {
            Some(Err(e)) => Err(std::io::Error::new(e.kind(), e.to_string())),
            _ => Ok(()),
        }
    }

    fn send(&mut self, msg: Msg) -> std::io::Result<()> {
        let sent = match &self.tx {
            Some(tx) => tx.send(msg).is_ok(),
            None => false,
        };
        if sent {
            Ok(())
        } else {
            // The thread has stopped (a write failed): report why.
            self.finish()?;
            Err(std::io::Error::other(format!(
                "{MCAP_FILE}: already finished"
            )))
        }
    }
}

impl Recorder for McapLog {
    fn record(&mut self, rec: &StepRecord, write_row: bool) -> std::io::Result<()> {
        self.last_step = rec.step;
        if !write_row {
            return Ok(());
        }
        let mut slot = self
            .spare
            .try_recv()
            .unwrap_or_else(|_| Box::new(StepRecord::new(0, 0, 0)));
        (*slot).clone_from(rec);
        self.send(Msg::Step(slot))
    }

    fn event(&mut self, event: &Event<'_>) -> std::io::Result<()> {
        let Some(text) = self.text.line(event) else {
            return Ok(());
        };
        let step = event_step(event).unwrap_or(self.last_step);
        self.send(Msg::Event {
            step,
            level: event_level(event),
            text,
        })
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.finish()
    }
}

impl Drop for McapLog {
    fn drop(&mut self) {
        let _ = self.finish();
    }
}

/// The step an event belongs to, where it names one.
fn event_step(event: &Event<'_>) -> Option<u64> {
    Some(match *event {
        Event::Rejected { step, .. }
        | Event::Stale { step, .. }
        | Event::Missed { step }
        | Event::Fallback { step, .. }
        | Event::ControllerLost { step, .. }
        | Event::ControllerBound { step, .. }
        | Event::CommandLost { step }
        | Event::CommandLate { step }
        | Event::HandOver { step }
        | Event::ControllerBack { step }
        | Event::Foreign { step, .. } => step,
        Event::CaughtUp { from, .. } => from,
        Event::Warning(_) => return None,
    })
}

/// `foxglove.Log` level of an event: 2 info, 3 warning, 4 error.
fn event_level(event: &Event<'_>) -> u8 {
    match event {
        Event::ControllerLost { .. } => 4,
        Event::Rejected { .. }
        | Event::Missed { .. }
        | Event::Fallback { .. }
        | Event::Foreign { .. }
        | Event::CaughtUp { .. }
        | Event::Warning(_) => 3,
        _ => 2,
    }
}

/// A time as Foxglove's schemas write it.
#[derive(Debug, Clone, Copy, Serialize)]
struct Time {
    sec: u64,
    nsec: u64,
}

impl Time {
    fn of_ns(ns: u64) -> Self {
        Self {
            sec: ns / 1_000_000_000,
            nsec: ns % 1_000_000_000,
        }
    }
}

#[derive(Serialize)]
struct JointStateMsg<'a> {
    timestamp: Time,
    step: u64,
    t: f64,
    q: &'a [f64],
    qd: &'a [f64],
    tau_raw: &'a [f64],
    tau_cmd: &'a [f64],
    tau: &'a [f64],
    saturated: u32,
    at_limit: &'a [bool],
}

#[derive(Serialize)]
struct TaskMsg<'a> {
    timestamp: Time,
    step: u64,
    t: f64,
    p: &'a [f64],
    p_d: &'a [f64],
    v: &'a [f64],
    v_d: &'a [f64],
    vnull: &'a [f64],
    vnull_d: &'a [f64],
}

#[derive(Serialize)]
struct ControllerMsg {
    timestamp: Time,
    step: u64,
    t: f64,
    task_not_held: bool,
    task_residual: f64,
    task_scale: f64,
    allocation_iterations: u32,
    applied_task_residual: f64,
    applied_null_degradation: f64,
}

#[derive(Serialize, Clone, Copy)]
struct Xyz {
    x: f64,
    y: f64,
    z: f64,
}

impl From<Vector3<f64>> for Xyz {
    fn from(v: Vector3<f64>) -> Self {
        Self {
            x: v.x,
            y: v.y,
            z: v.z,
        }
    }
}

#[derive(Serialize, Clone, Copy)]
struct Quat {
    x: f64,
    y: f64,
    z: f64,
    w: f64,
}

impl From<&Matrix3<f64>> for Quat {
    fn from(m: &Matrix3<f64>) -> Self {
        let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*m));
        Self {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        }
    }
}

#[derive(Serialize)]
struct FrameTransform<'a> {
    timestamp: Time,
    parent_frame_id: &'a str,
    child_frame_id: &'a str,
    translation: Xyz,
    rotation: Quat,
}

#[derive(Serialize)]
struct FrameTransforms<'a> {
    transforms: &'a [FrameTransform<'a>],
}

#[derive(Serialize, Clone, Copy)]
struct Rgba {
    r: f64,
    g: f64,
    b: f64,
    a: f64,
}

const DESIRED: Rgba = Rgba {
    r: 0.1,
    g: 0.45,
    b: 0.95,
    a: 1.0,
};
const ACTUAL: Rgba = Rgba {
    r: 0.9,
    g: 0.3,
    b: 0.1,
    a: 1.0,
};

#[derive(Serialize, Clone, Copy)]
struct Pose {
    position: Xyz,
    orientation: Quat,
}

impl Pose {
    /// At `p`, not rotated.
    fn at(p: Xyz) -> Self {
        Self {
            position: p,
            orientation: Quat {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w: 1.0,
            },
        }
    }
}

/// Serialises as an empty JSON array (a primitive list this file does not use).
type None0 = [(); 0];

#[derive(Serialize)]
struct Sphere {
    pose: Pose,
    size: Xyz,
    color: Rgba,
}

fn sphere(p: Xyz, size: f64, color: Rgba) -> Sphere {
    Sphere {
        pose: Pose::at(p),
        size: Xyz {
            x: size,
            y: size,
            z: size,
        },
        color,
    }
}

#[derive(Serialize)]
struct Line<'a> {
    /// 0: line strip.
    #[serde(rename = "type")]
    kind: u8,
    pose: Pose,
    thickness: f64,
    scale_invariant: bool,
    points: &'a [Xyz],
    color: Rgba,
    colors: None0,
    indices: None0,
}

fn line_strip(points: &[Xyz], color: Rgba, thickness: f64) -> Line<'_> {
    Line {
        kind: 0,
        pose: Pose::at(Xyz {
            x: 0.0,
            y: 0.0,
            z: 0.0,
        }),
        thickness,
        scale_invariant: true,
        points,
        color,
        colors: [],
        indices: [],
    }
}

/// A scene entity in the base frame; `lifetime` zero keeps it until it is replaced.
#[derive(Serialize)]
struct Entity<'a> {
    timestamp: Time,
    frame_id: &'static str,
    id: &'a str,
    lifetime: Time,
    frame_locked: bool,
    metadata: None0,
    arrows: None0,
    cubes: None0,
    spheres: &'a [Sphere],
    cylinders: None0,
    lines: &'a [Line<'a>],
    triangles: None0,
    texts: None0,
    models: None0,
}

fn entity<'a>(ts: Time, id: &'a str, spheres: &'a [Sphere], lines: &'a [Line<'a>]) -> Entity<'a> {
    Entity {
        timestamp: ts,
        frame_id: "base",
        id,
        lifetime: Time::of_ns(0),
        frame_locked: true,
        metadata: [],
        arrows: [],
        cubes: [],
        spheres,
        cylinders: [],
        lines,
        triangles: [],
        texts: [],
        models: [],
    }
}

#[derive(Serialize)]
struct SceneUpdate<'a> {
    deletions: None0,
    entities: &'a [Entity<'a>],
}

/// The tip position of a task vector: its first three entries; a planar task has two, and
/// its plane's height is `z` (the tip's, by forward kinematics).
fn tip_point(x: &[f64], z: f64) -> Xyz {
    let c = |i: usize| x.get(i).copied().unwrap_or(0.0);
    Xyz {
        x: c(0),
        y: c(1),
        z: if x.len() >= 3 { c(2) } else { z },
    }
}

fn finite(p: &Xyz) -> bool {
    p.x.is_finite() && p.y.is_finite() && p.z.is_finite()
}

/// The JSON Schemas of the file, by name.
fn schemas() -> Vec<(&'static str, serde_json::Value)> {
    let time = json!({"type": "object", "title": "time", "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}});
    let duration = json!({"type": "object", "title": "duration", "properties": {
        "sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}});
    let num = json!({"type": "number"});
    let array =
        |what: &str| json!({"type": "array", "items": {"type": "number"}, "description": what});
    let xyz = json!({"type": "object", "properties": {"x": num, "y": num, "z": num}});
    let quat = json!({"type": "object", "properties": {"x": num, "y": num, "z": num, "w": num}});
    let color = json!({"type": "object", "properties": {"r": num, "g": num, "b": num, "a": num}});
    let pose = json!({"type": "object", "properties": {"position": xyz, "orientation": quat}});
    let step = json!({"type": "integer", "description": "control step k"});
    let t = json!({"type": "number", "description": "t_k, s"});
    let transform = json!({"type": "object", "title": "foxglove.FrameTransform", "properties": {
        "timestamp": time, "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
        "translation": xyz, "rotation": quat}});
    let list = |item: serde_json::Value| json!({"type": "array", "items": item});
    let sphere = json!({"type": "object", "title": "foxglove.SpherePrimitive", "properties": {
        "pose": pose, "size": xyz, "color": color}});
    let line = json!({"type": "object", "title": "foxglove.LinePrimitive", "properties": {
        "type": {"type": "integer", "description": "0 line strip, 1 line loop, 2 line list"},
        "pose": pose, "thickness": num, "scale_invariant": {"type": "boolean"},
        "points": list(xyz.clone()), "color": color, "colors": list(color.clone()),
        "indices": list(json!({"type": "integer"}))}});
    let empty = list(json!({"type": "object"}));
    let entity = json!({"type": "object", "title": "foxglove.SceneEntity", "properties": {
        "timestamp": time, "frame_id": {"type": "string"}, "id": {"type": "string"},
        "lifetime": duration, "frame_locked": {"type": "boolean"},
        "metadata": list(json!({"type": "object", "properties": {"key": {"type": "string"}, "value": {"type": "string"}}})),
        "arrows": empty, "cubes": empty, "spheres": list(sphere), "cylinders": empty,
        "lines": list(line), "triangles": empty, "texts": empty, "models": empty}});
    let object = |title: &str, props: serde_json::Value| {
        json!({"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title,
               "type": "object", "properties": props})
    };
    vec![
        (
            "cosim.JointState",
            object(
                "cosim.JointState",
                json!({
            "timestamp": time, "step": step, "t": t,
            "q": array("joint positions q, rad (m for prismatic joints)"),
            "qd": array("joint velocities, rad/s"),
            "tau_raw": array("nominal torque before limit handling, N m"),
            "tau_cmd": array("torque the controller commanded, N m"),
            "tau": array("torque the plant applied, N m"),
            "saturated": {"type": "integer", "description": "bit i: joint i+1 at its torque limit"},
            "at_limit": {"type": "array", "items": {"type": "boolean"}}}),
            ),
        ),
        (
            "cosim.Task",
            object(
                "cosim.Task",
                json!({
            "timestamp": time, "step": step, "t": t,
            "p": array("task coordinates x(t_k): tip position, m, then for a pose task the rotation vector, rad"),
            "p_d": array("desired task coordinates"), "v": array("task velocity"),
            "v_d": array("desired task velocity"), "vnull": array("null velocity N^T qd, rad/s"),
            "vnull_d": array("desired null velocity, rad/s")}),
            ),
        ),
        (
            "cosim.ControllerDiagnostics",
            object(
                "cosim.ControllerDiagnostics",
                json!({
            "timestamp": time, "step": step, "t": t,
            "task_not_held": {"type": "boolean", "description": "the controller could not hold the task within the limits"},
            "task_residual": {"type": ["number", "null"], "description": "task acceleration it could not deliver"},
            "task_scale": {"type": ["number", "null"], "description": "share s of the task acceleration its torque allocation kept"},
            "allocation_iterations": {"type": "integer", "description": "iterations of its torque allocation"},
            "applied_task_residual": {"type": ["number", "null"], "description": "|J M^-1 (tau - tau_raw)| of the applied torque, from the plant's model"},
            "applied_null_degradation": {"type": ["number", "null"], "description": "|N^T M^-1 (tau - tau_raw)| of the applied torque, from the plant's model"}}),
            ),
        ),
        (
            "foxglove.FrameTransforms",
            object(
                "foxglove.FrameTransforms",
                json!({"transforms": list(transform)}),
            ),
        ),
        (
            "foxglove.SceneUpdate",
            object(
                "foxglove.SceneUpdate",
                json!({
            "deletions": list(json!({"type": "object", "properties": {
                "timestamp": time, "type": {"type": "integer"}, "id": {"type": "string"}}})),
            "entities": list(entity)}),
            ),
        ),
        (
            "foxglove.Log",
            object(
                "foxglove.Log",
                json!({
            "timestamp": time, "level": {"type": "integer", "description": "1 debug, 2 info, 3 warning, 4 error, 5 fatal"},
            "message": {"type": "string"}, "name": {"type": "string"}, "file": {"type": "string"},
            "line": {"type": "integer"}}),
            ),
        ),
        (
            "std_msgs/String",
            object("std_msgs/String", json!({"data": {"type": "string"}})),
        ),
    ]
}

/// The topics of the file and their schemas.
const TOPICS: [(&str, &str); 7] = [
    ("/joint_states", "cosim.JointState"),
    ("/task", "cosim.Task"),
    ("/controller", "cosim.ControllerDiagnostics"),
    ("/tf", "foxglove.FrameTransforms"),
    ("/scene", "foxglove.SceneUpdate"),
    ("/events", "foxglove.Log"),
    ("/robot_description", "std_msgs/String"),
];

/// Where the file stands on its disk, shared by the [`Tracked`] stream the `mcap` writer
/// writes to and the [`Room`] the writing thread reserves with.
#[derive(Debug, Default)]
struct Extent {
    /// Bytes of the file written (to the stream; the file's size once flushed).
    end: AtomicU64,
    /// Bytes of the disk allocated to the file from its start, written or reserved.
    reserved: AtomicU64,
    /// The furthest a reservation reached for, granted or not: a file system may keep part
    /// of one that failed, and that part is given back too.
    touched: AtomicU64,
}

/// `log.mcap` as the `mcap` writer writes it: buffered, and counting where the file ends.
struct Tracked {
    inner: BufWriter<File>,
    pos: u64,
    extent: Arc<Extent>,
}

impl Write for Tracked {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let k = self.inner.write(buf)?;
        self.pos += k as u64;
        self.extent.end.fetch_max(self.pos, Ordering::Relaxed);
        Ok(k)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

impl Seek for Tracked {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        self.pos = self.inner.seek(to)?;
        Ok(self.pos)
    }

    /// Without a flush of the buffer (the default asks the file).
    fn stream_position(&mut self) -> std::io::Result<u64> {
        Ok(self.pos)
    }
}

impl Tracked {
    /// Flushes the file and gives back the room reserved past its end. A hole that cannot be
    /// punched only leaves the room allocated until the file is removed.
    fn release(&mut self) -> std::io::Result<()> {
        use nix::fcntl::{fallocate, FallocateFlags};
        self.inner.flush()?;
        let end = self.extent.end.load(Ordering::Relaxed);
        let reserved = self
            .extent
            .reserved
            .swap(end, Ordering::Relaxed)
            .max(self.extent.touched.swap(end, Ordering::Relaxed));
        if reserved > end {
            let (Ok(at), Ok(len)) = (i64::try_from(end), i64::try_from(reserved - end)) else {
                return Ok(());
            };
            let _ = fallocate(
                self.inner.get_ref(),
                FallocateFlags::FALLOC_FL_PUNCH_HOLE | FallocateFlags::FALLOC_FL_KEEP_SIZE,
                at,
                len,
            );
        }
        Ok(())
    }
}

impl Drop for Tracked {
    fn drop(&mut self) {
        let _ = self.release();
    }
}

/// The room reserved on the disk ahead of the file's end (see the module documentation).
struct Room {
    /// A second handle on the file, to reserve with.
    file: File,
    extent: Arc<Extent>,
    /// False once the file system said it cannot reserve: the file is then written as it
    /// goes, without room kept for its end.
    can_reserve: bool,
}

impl Room {
    /// Makes the first `need` bytes of the file allocated on the disk. An error means the
    /// disk cannot give them (full, or over the quota).
    fn ensure(&mut self, need: u64) -> Result<(), nix::errno::Errno> {
        use nix::errno::Errno;
        use nix::fcntl::{fallocate, FallocateFlags};
        let reserved = self.extent.reserved.load(Ordering::Relaxed);
        if !self.can_reserve || need <= reserved {
            return Ok(());
        }
        let mut last = Errno::ENOSPC;
        // A step more when the disk has it, so that reserving stays rare; else what is needed.
        for to in [need.saturating_add(RESERVE_STEP), need] {
            let (Ok(at), Ok(len)) = (i64::try_from(reserved), i64::try_from(to - reserved)) else {
                return Err(Errno::EFBIG);
            };
            self.extent.touched.fetch_max(to, Ordering::Relaxed);
            let r = loop {
                match fallocate(&self.file, FallocateFlags::FALLOC_FL_KEEP_SIZE, at, len) {
                    Err(Errno::EINTR) => {}
                    r => break r,
                }
            };
            match r {
                Ok(()) => {
                    self.extent.reserved.store(to, Ordering::Relaxed);
                    return Ok(());
                }
                Err(Errno::EOPNOTSUPP | Errno::ENOSYS) => {
                    self.can_reserve = false;
                    return Ok(());
                }
                Err(e) => last = e,
            }
        }
        Err(last)
    }
}

/// zstd's bound on what `n` bytes compress to, with room to spare: incompressible data grows
/// by a block header per 128 KiB and a frame header.
fn compress_bound(n: u64) -> u64 {
    n + n / 128 + 1024
}

/// Bytes of a message record beyond its data: opcode, length, channel, sequence, two times.
const MESSAGE_RECORD: u64 = 1 + 8 + 2 + 4 + 8 + 8;

/// Bytes of a chunk record beyond its compressed data (opcode, length, times, sizes, CRC,
/// compression name), rounded up.
const CHUNK_RECORD: u64 = 64;

/// Bytes of the summary's index of one chunk (for 7 channels), rounded up.
const CHUNK_INDEX: u64 = 192;

/// Bytes of a chunk's message indexes beyond 16 per message: one record per channel.
const MESSAGE_INDEX_RECORDS: u64 = 7 * (1 + 8 + 2 + 4);

/// The writing thread's state.
struct Writer {
    /// `None` once the file is finished.
    out: Option<mcap::Writer<Tracked>>,
    room: Room,
    /// Where the open chunk starts (or the next one will).
    chunk_start: u64,
    /// Uncompressed bytes and messages in the open chunk.
    chunk_bytes: u64,
    chunk_messages: u64,
    /// Chunks finished.
    chunks: u64,
    /// The summary section and the footer without the chunk indexes, at most.
    summary_bytes: u64,
    /// The messages encoded into `buf` and not yet written: channel index and end in `buf`.
    pending: Vec<(usize, usize)>,
    /// The last step whose row the file holds.
    last_row: Option<u64>,
    channels: [u16; 7],
    sequence: u32,
    model: RobotModel,
    dt_ns: u64,
    frames: Vec<String>,
    buf: Vec<u8>,
    at_limit: Vec<bool>,
    desired: Vec<Xyz>,
    actual: Vec<Xyz>,
    pieces: usize,
    last_ts: Time,
    /// The tip's height at the last transforms (the plane of a planar task).
    tip_z: f64,
}

impl Writer {
    fn start(
        file: File,
        run: &str,
        label: &str,
        model: &RobotModel,
        dt_ns: u64,
    ) -> std::io::Result<Self> {
        let schemas = schemas();
        let urdf = to_urdf(model);
        let model_json =
            cosim_common::formats::model_json::ModelDescription::of(model, Some(dt_ns)).to_json();
        let names: Vec<&str> = model.joints().iter().map(|j| j.name.as_str()).collect();
        let metadata = BTreeMap::from([
            ("run".to_string(), run.to_string()),
            ("label".into(), label.into()),
            ("model".into(), model.name().into()),
            ("model_hash".into(), format!("{:016x}", model.hash())),
            ("joints".into(), serde_json::to_string(&names)?),
            ("dt_ns".into(), dt_ns.to_string()),
            ("task".into(), model.task_space().name().into()),
            ("fixed_frame".into(), "base".into()),
        ]);
        // The schema and channel records, written in the first chunk and again in the
        // summary; the attachments and the metadata, written once.
        let schema_bytes: u64 = schemas
            .iter()
            .map(|(name, schema)| 64 + (name.len() + schema.to_string().len()) as u64)
            .sum();
        let channel_bytes: u64 = TOPICS.iter().map(|(t, _)| 64 + t.len() as u64).sum();
        let once = (urdf.len() + model_json.len()) as u64
            + metadata
                .iter()
                .map(|(k, v)| 8 + (k.len() + v.len()) as u64)
                .sum::<u64>()
            + 1024;
        let summary_bytes = schema_bytes + channel_bytes + 4096;
        let extent = Arc::new(Extent::default());
        let mut room = Room {
            file: file.try_clone()?,
            extent: extent.clone(),
            can_reserve: true,
        };
        room.ensure(
            1024 + CHUNK_RECORD
                + compress_bound(schema_bytes + channel_bytes)
                + once
                + summary_bytes
                + CHUNK_INDEX,
        )
        .map_err(|e| {
            std::io::Error::new(
                std::io::Error::from(e).kind(),
                format!("{MCAP_FILE}: no room on the disk for its start and end: {e}"),
            )
        })?;
        let tracked = Tracked {
            inner: BufWriter::new(file),
            pos: 0,
            extent: extent.clone(),
        };
        let mut out = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            // No worker threads beside this one: the run's processes have the CPUs. Level 1:
            // about as small as the default level on these rows, in less time.
            .compression_threads(0)
            .compression_level(1)
            // Chunks are finished here, where the room they need is known (`commit`).
            .chunk_size(None)
            .create(tracked)
            .map_err(io_err)?;
        let mut ids = BTreeMap::new();
        for (name, schema) in schemas {
            let id = out
                .add_schema(name, "jsonschema", schema.to_string().as_bytes())
                .map_err(io_err)?;
            ids.insert(name, id);
        }
        let mut channels = [0u16; 7];
        for (c, (topic, schema)) in channels.iter_mut().zip(TOPICS) {
            *c = out
                .add_channel(ids[schema], topic, "json", &BTreeMap::new())
                .map_err(io_err)?;
        }
        for (name, media_type, data) in [
            ("robot.urdf", "application/xml", urdf.as_bytes()),
            ("model.json", "application/json", model_json.as_bytes()),
        ] {
            out.attach(&mcap::Attachment {
                log_time: 0,
                create_time: 0,
                name: name.into(),
                media_type: media_type.into(),
                data: std::borrow::Cow::Borrowed(data),
            })
            .map_err(io_err)?;
        }
        out.write_metadata(&mcap::records::Metadata {
            name: "cosim".into(),
            metadata,
        })
        .map_err(io_err)?;
        let n = model.dof();
        let mut w = Self {
            out: Some(out),
            room,
            // The metadata record finished the chunk of schemas and channels.
            chunk_start: extent.end.load(Ordering::Relaxed),
            chunk_bytes: 0,
            chunk_messages: 0,
            chunks: 1,
            summary_bytes,
            pending: Vec::with_capacity(8),
            last_row: None,
            channels,
            sequence: 0,
            model: model.clone(),
            dt_ns,
            frames: (0..=n + 1).map(|i| link_name(model, i)).collect(),
            buf: Vec::with_capacity(16 << 10),
            at_limit: vec![false; n],
            desired: Vec::with_capacity(PATH_PIECE + 1),
            actual: Vec::with_capacity(PATH_PIECE + 1),
            pieces: 0,
            last_ts: Time::of_ns(0),
            tip_z: 0.0,
        };
        w.begin();
        w.encode(&json!({ "data": urdf }))?;
        w.push(6);
        w.commit(0)?;
        Ok(w)
    }

    /// Starts a group of messages written together ([`Writer::commit`]).
    fn begin(&mut self) {
        self.buf.clear();
        self.pending.clear();
    }

    /// Makes the bytes encoded into `buf` since the last message one more message, of
    /// channel `c`.
    fn push(&mut self, c: usize) {
        self.pending.push((c, self.buf.len()));
    }

    /// Writes the messages pushed since [`Writer::begin`], all at `ns`, once the room for
    /// them and for the end of the file is reserved; when it cannot be, finishes the file
    /// without them and returns the error. Finishes the chunk once it holds
    /// [`CHUNK_TARGET`] bytes.
    fn commit(&mut self, ns: u64) -> std::io::Result<()> {
        let mut bytes = 0;
        let mut start = 0;
        for &(_, end) in &self.pending {
            bytes += MESSAGE_RECORD + (end - start) as u64;
            start = end;
        }
        let messages = self.chunk_messages + self.pending.len() as u64;
        let need = self.chunk_start
            + CHUNK_RECORD
            + compress_bound(self.chunk_bytes + bytes)
            + 16 * messages
            + MESSAGE_INDEX_RECORDS
            + self.summary_bytes
            + CHUNK_INDEX * (self.chunks + 1);
        if let Err(e) = self.room.ensure(need) {
            return Err(self.end_early(e));
        }
        let Some(out) = self.out.as_mut() else {
            return Err(std::io::Error::other(format!(
                "{MCAP_FILE}: already finished"
            )));
        };
        let mut start = 0;
        for &(c, end) in &self.pending {
            self.sequence = self.sequence.wrapping_add(1);
            out.write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: self.channels[c],
                    sequence: self.sequence,
                    log_time: ns,
                    publish_time: ns,
                },
                &self.buf[start..end],
            )
            .map_err(io_err)?;
            start = end;
        }
        self.chunk_bytes += bytes;
        self.chunk_messages = messages;
        if self.chunk_bytes >= CHUNK_TARGET {
            out.flush().map_err(io_err)?;
            self.chunk_start = self.room.extent.end.load(Ordering::Relaxed);
            self.chunk_bytes = 0;
            self.chunk_messages = 0;
            self.chunks += 1;
        }
        Ok(())
    }

    /// The disk cannot give the room for more (`e`): finishes the file with what it holds,
    /// into the room reserved for that, and says so.
    fn end_early(&mut self, e: nix::errno::Errno) -> std::io::Error {
        let kind = std::io::Error::from(e).kind();
        let rows = match self.last_row {
            Some(k) => format!("every row up to step {k}"),
            None => "no row".to_string(),
        };
        let text = match self.close() {
            Ok(()) => format!(
                "{MCAP_FILE}: no more room on its disk ({e}); the file is finished, with {rows}"
            ),
            Err(c) => {
                format!("{MCAP_FILE}: no more room on its disk ({e}), and finishing it failed: {c}")
            }
        };
        std::io::Error::new(kind, text)
    }

    /// Finishes the file (the open chunk, the summary, the footer), flushes it and gives back
    /// the room left reserved. Does nothing once it is finished.
    fn close(&mut self) -> std::io::Result<()> {
        let Some(mut out) = self.out.take() else {
            return Ok(());
        };
        out.finish().map_err(io_err)?;
        out.into_inner().release()
    }

    /// Appends `value` as JSON to `buf`.
    fn encode(&mut self, value: &impl Serialize) -> std::io::Result<()> {
        serde_json::to_writer(&mut self.buf, value).map_err(std::io::Error::other)
    }

    fn step(&mut self, rec: &StepRecord) -> std::io::Result<()> {
        let ns = rec.step.saturating_mul(self.dt_ns);
        let ts = Time::of_ns(ns);
        self.last_ts = ts;
        let (n, m, r) = (rec.n, rec.m, rec.r);
        for (i, a) in self.at_limit.iter_mut().enumerate() {
            *a = rec.saturated & (1 << i) != 0;
        }
        let at_limit = std::mem::take(&mut self.at_limit);
        self.begin();
        self.encode(&JointStateMsg {
            timestamp: ts,
            step: rec.step,
            t: rec.t,
            q: &rec.q[..n],
            qd: &rec.qd[..n],
            tau_raw: &rec.tau_raw[..n],
            tau_cmd: &rec.tau_cmd[..n],
            tau: &rec.tau[..n],
            saturated: rec.saturated,
            at_limit: &at_limit,
        })?;
        self.at_limit = at_limit;
        self.push(0);
        self.encode(&TaskMsg {
            timestamp: ts,
            step: rec.step,
            t: rec.t,
            p: &rec.p[..m],
            p_d: &rec.p_d[..m],
            v: &rec.v[..m],
            v_d: &rec.v_d[..m],
            vnull: &rec.vnull[..r],
            vnull_d: &rec.vnull_d[..r],
        })?;
        self.push(1);
        self.encode(&ControllerMsg {
            timestamp: ts,
            step: rec.step,
            t: rec.t,
            task_not_held: rec.task_not_held,
            task_residual: rec.task_residual,
            task_scale: rec.task_scale,
            allocation_iterations: rec.iterations,
            applied_task_residual: rec.applied_task_residual,
            applied_null_degradation: rec.applied_null_degradation,
        })?;
        self.push(2);
        self.transforms(ts, &rec.q[..n])?;
        self.push(3);
        self.scene(ts, rec)?;
        self.push(4);
        self.commit(ns)?;
        self.last_row = Some(rec.step);
        Ok(())
    }

    /// `/tf` at joint positions `q` appended to `self.buf`: parent link → child link, the joint's
    /// placement composed with its motion, as the URDF's joints say.
    fn transforms(&mut self, ts: Time, q: &[f64]) -> std::io::Result<()> {
        let n = q.len();
        let joints = self.model.joints();
        let mut list = Vec::with_capacity(n + 1);
        // The tip in the base frame, composed along the way.
        let (mut world_rot, mut world_pos) = (Matrix3::identity(), Vector3::zeros());
        for (i, j) in joints.iter().enumerate() {
            let (rot, pos) = match j.kind {
                JointKind::Revolute => (j.rotation * axis_rotation(&j.axis, q[i]), j.translation),
                JointKind::Prismatic => (j.rotation, j.translation + j.rotation * j.axis * q[i]),
            };
            world_pos += world_rot * pos;
            world_rot *= rot;
            list.push(FrameTransform {
                timestamp: ts,
                parent_frame_id: &self.frames[i],
                child_frame_id: &self.frames[i + 1],
                translation: pos.into(),
                rotation: (&rot).into(),
            });
        }
        list.push(FrameTransform {
            timestamp: ts,
            parent_frame_id: &self.frames[n],
            child_frame_id: &self.frames[n + 1],
            translation: (*self.model.tip_translation()).into(),
            rotation: self.model.tip_rotation().into(),
        });
        self.tip_z = (world_pos + world_rot * self.model.tip_translation()).z;
        serde_json::to_writer(&mut self.buf, &FrameTransforms { transforms: &list })
            .map_err(std::io::Error::other)
    }

    /// `/scene` appended to `self.buf`: the tip and its target, and a further piece of each
    /// path every [`PATH_PIECE`] rows.
    fn scene(&mut self, ts: Time, rec: &StepRecord) -> std::io::Result<()> {
        let z = self.tip_z;
        let (p, p_d) = (
            tip_point(&rec.p[..rec.m], z),
            tip_point(&rec.p_d[..rec.m], z),
        );
        // A step without a valid command has no target (NaN): no sphere, no path point.
        let mut spheres = Vec::with_capacity(2);
        if finite(&p_d) {
            self.desired.push(p_d);
            spheres.push(sphere(p_d, 0.02, DESIRED));
        }
        if finite(&p) {
            self.actual.push(p);
            spheres.push(sphere(p, 0.015, ACTUAL));
        }
        let tip = entity(ts, "tip", &spheres, &[]);
        if self.desired.len().max(self.actual.len()) > PATH_PIECE {
            self.path_piece(ts, Some(tip))
        } else {
            self.encode(&SceneUpdate {
                deletions: [],
                entities: &[tip],
            })
        }
    }

    /// Encodes the rows since the last piece as one more path entity (after `also`, if
    /// given); the next piece starts at this one's last point, so the drawn paths have no
    /// gaps.
    fn path_piece(&mut self, ts: Time, also: Option<Entity<'_>>) -> std::io::Result<()> {
        let id = format!("paths/{}", self.pieces);
        let lines = [
            line_strip(&self.desired, DESIRED, 2.0),
            line_strip(&self.actual, ACTUAL, 2.0),
        ];
        let piece = entity(ts, &id, &[], &lines);
        let entities: Vec<Entity<'_>> = also.into_iter().chain([piece]).collect();
        serde_json::to_writer(
            &mut self.buf,
            &SceneUpdate {
                deletions: [],
                entities: &entities,
            },
        )
        .map_err(std::io::Error::other)?;
        drop(entities);
        self.pieces += 1;
        for path in [&mut self.desired, &mut self.actual] {
            let last = path.last().copied();
            path.clear();
            path.extend(last);
        }
        Ok(())
    }

    fn event(&mut self, step: u64, level: u8, text: &str) -> std::io::Result<()> {
        let ns = step.saturating_mul(self.dt_ns);
        self.begin();
        self.encode(&json!({
            "timestamp": Time::of_ns(ns), "level": level, "message": text,
            "name": "cosim-plant", "file": "", "line": 0
        }))?;
        self.push(5);
        self.commit(ns)
    }

    fn finish(mut self) -> std::io::Result<()> {
        if self.desired.len().max(self.actual.len()) > 1 {
            let ts = self.last_ts;
            self.begin();
            self.path_piece(ts, None)?;
            self.push(4);
            let ns = ts.sec * 1_000_000_000 + ts.nsec;
            self.commit(ns)?;
        }
        self.close()
    }
}
