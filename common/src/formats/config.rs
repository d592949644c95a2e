//! Run configuration, read from TOML (see `configs/paper.toml`, which documents every field).
//!
//! Unknown keys are refused; every value is checked, and an error names the file, the field and
//! the rule it breaks.
//!
//! (About 900 lines: one type per TOML table with its documentation, which is the format's
//! reference, and the rules that tie the tables together; its tests are in `tests/tests/`.)

use crate::formats::read_text_file;
use crate::wait::WaitStrategy;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::physics::ik::{max_manipulability_3r, solve_from_seed, Elbow};
use crate::physics::model::{Link, RobotModel, TaskSpace, TorqueLimit};
use crate::physics::target::TaskTarget;
use crate::physics::trajectory::Trajectory;

/// A configuration that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    // The I/O error is shown in the message and not chained as a source, so that printing
    // the chain does not repeat it.
    #[error("cannot read config {path}: {cause}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        cause: std::io::Error,
    },
    /// TOML syntax, unknown key, missing key or wrong type.
    #[error("config {path}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// The TOML parser's message (names line, column and key).
        message: String,
    },
    /// A value breaks a rule.
    #[error("config {path}: {field}: {rule}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// Dotted field name, e.g. `sim.dt`.
        field: String,
        /// What is wrong.
        rule: String,
    },
}

/// Largest configuration file read, bytes.
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// Shortest accepted `transport.step_timeout` and `connect_timeout`, s: the links wait in
/// slices of at least 1 ms, so a shorter timeout could not be honoured.
pub const MIN_TIMEOUT_S: f64 = 1e-3;

/// The whole run: robot, simulation timing, task, the controller's own parameters, initial
/// state, transport.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// The manipulator.
    pub robot: RobotConfig,
    /// Control period and duration.
    pub sim: SimConfig,
    /// Desired task trajectory.
    pub task: Trajectory,
    /// `[controller]`: the controller's own parameters, kept as written and read by the
    /// controller that runs (see [`ControllerSection`]).
    pub controller: ControllerSection,
    /// Initial state.
    #[serde(default)]
    pub initial: InitialConfig,
    /// Lockstep timeouts.
    #[serde(default)]
    pub transport: TransportConfig,
    /// Plant safety: state bounds and the policy for a step without a valid command.
    #[serde(default)]
    pub plant: PlantConfig,
    /// Real-time mode (`--mode realtime`): schedule, deadlines, fault policies, OS knobs.
    #[serde(default)]
    pub realtime: RealtimeConfig,
    /// What is written.
    #[serde(default)]
    pub output: OutputConfig,
    /// `[[handover]]`: the run passes from one controller to the next at these times.
    #[serde(default)]
    pub handover: Vec<Handover>,
    /// `[effects]`: command delay and seeded loss, applied by the plant in lockstep.
    #[serde(default)]
    pub effects: EffectsConfig,
    /// Where the configuration was read from (not part of the file).
    #[serde(skip)]
    pub source: PathBuf,
}

/// `[robot]`: a planar chain given link by link (`[[robot.link]]`), or a serial chain read from
/// a URDF file (`urdf`, `base`, `tip`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotConfig {
    /// Free-text name.
    #[serde(default = "default_name")]
    pub name: String,
    /// Gravity, m/s²: 2 entries (in the plane) or 3 (world frame). Default: zero for
    /// `[[robot.link]]` arms (horizontal), (0, 0, −9.81) for URDF arms.
    #[serde(default)]
    pub gravity: Option<Vec<f64>>,
    /// Links from the base outwards (`[[robot.link]]`), planar arms only.
    #[serde(default)]
    pub link: Vec<LinkConfig>,
    /// URDF file, relative to this configuration file's directory (or absolute).
    #[serde(default)]
    pub urdf: Option<PathBuf>,
    /// URDF link fixed to the world.
    #[serde(default)]
    pub base: Option<String>,
    /// URDF link whose frame is the task frame.
    #[serde(default)]
    pub tip: Option<String>,
    /// Task space: "planar" (tip x, y; m = 2; the default for `[[robot.link]]`), "position"
    /// (tip x, y, z; m = 3; the default for URDF arms) or "pose" (position and orientation;
    /// m = 6).
    #[serde(default)]
    pub task: Option<TaskSpace>,
    /// URDF arms: "urdf" (default) takes ±effort as each joint's torque limit (effort 0:
    /// unlimited), "none" removes them all; `torque_limit` then overrides single joints.
    #[serde(default)]
    pub torque_limits: LimitSource,
    /// URDF arms: per-joint torque limits `[lower, upper]` by joint name, over `torque_limits`.
    #[serde(default)]
    pub torque_limit: std::collections::BTreeMap<String, [f64; 2]>,
}

/// Where a URDF arm's torque limits come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum LimitSource {
    /// ±effort of each joint's `<limit>` (effort 0: unlimited).
    #[default]
    Urdf,
    /// No limits (before the per-joint overrides).
    None,
}

fn default_name() -> String {
    "robot".into()
}

/// `[[robot.link]]`: one link and the actuator of its joint.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkConfig {
    /// Joint-to-joint length, m.
    pub length: f64,
    /// Joint-to-centre-of-mass distance along the link, m.
    pub com: f64,
    /// Mass, kg.
    pub mass: f64,
    /// Inertia about the centre of mass, kg·m².
    pub inertia: f64,
    /// Feasible torque `[lower, upper]`, N·m; absent: unlimited.
    #[serde(default)]
    pub torque_limit: Option<[f64; 2]>,
}

/// `[sim]`: timing of the lockstep.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimConfig {
    /// Control period, s; the plant holds each command for this long.
    pub dt: f64,
    /// Length of the run, s (a whole number of periods).
    pub duration: f64,
    /// RK4 substeps per control period (default 1).
    #[serde(default = "one")]
    pub substeps: u32,
}

fn one() -> u32 {
    1
}

/// `[controller]`: the parameters of the controller that runs, which the configuration does
/// not interpret. The plant never reads them; each controller reads its own keys with
/// [`ControllerSection::parse`] into a type of its own that refuses unknown keys, and its
/// errors name the file, the line and the key as the configuration's own errors do.
///
/// The keys of `[controller]` itself are the built-in laws'. A controller of your own keeps its
/// keys in a table of its own name, `[controller.NAME]`, read with
/// [`ControllerSection::sub`]; [`ControllerSection::parse`] of `[controller]` passes over
/// such tables, so one file can hold the parameters of several controllers.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(transparent)]
pub struct ControllerSection {
    table: toml::Table,
    /// The file and its text, to point an error at the line of the key.
    #[serde(skip)]
    origin: Option<std::sync::Arc<(PathBuf, String)>>,
    /// The table's dotted name in messages and its header: empty for `controller`, else
    /// the name of the sub-table.
    #[serde(skip)]
    sub: String,
}

impl PartialEq for ControllerSection {
    /// Equal when the parameters are: where they were read from does not count.
    fn eq(&self, other: &Self) -> bool {
        self.table == other.table
    }
}

impl ControllerSection {
    /// The parameters as written.
    pub fn table(&self) -> &toml::Table {
        &self.table
    }

    /// The dotted name of this table: `controller` or `controller.NAME`.
    pub fn name(&self) -> String {
        if self.sub.is_empty() {
            "controller".into()
        } else {
            format!("controller.{}", self.sub)
        }
    }

    /// `[controller.NAME]`, the section of the controller called `name`: `None` where the file
    /// has none. A value of `controller.NAME` that is not a table is an error.
    pub fn sub(&self, name: &str) -> Result<Option<ControllerSection>, ConfigError> {
        match self.table.get(name) {
            None => Ok(None),
            Some(toml::Value::Table(t)) => Ok(Some(ControllerSection {
                table: t.clone(),
                origin: self.origin.clone(),
                sub: name.to_owned(),
            })),
            Some(_) => Err(self.invalid(name, "must be a table ([controller.NAME])")),
        }
    }

    /// Sets (or replaces) parameter `key`.
    pub fn set(&mut self, key: &str, value: impl Into<toml::Value>) {
        self.table.insert(key.to_owned(), value.into());
    }

    /// The error for parameter `key` breaking `rule`, naming the file and `controller.<key>`.
    pub fn invalid(&self, key: &str, rule: impl Into<String>) -> ConfigError {
        ConfigError::Invalid {
            path: self
                .origin
                .as_ref()
                .map(|o| o.0.clone())
                .unwrap_or_default(),
            field: format!("{}.{key}", self.name()),
            rule: rule.into(),
        }
    }

    /// Reads the section into `T`. A key `T` does not know, a missing one or a value of the
    /// wrong type is a [`ConfigError::Parse`] naming the file, the line of the key (or of the
    /// `[controller]` header) and the key, with the element of an array that is wrong
    /// (`controller.kv[1]`).
    pub fn parse<T: serde::de::DeserializeOwned>(&self) -> Result<T, ConfigError> {
        // `[controller]` passes over the tables of other controllers ([`Self::sub`]).
        let keys: toml::Table = self
            .table
            .iter()
            .filter(|(_, v)| !(self.sub.is_empty() && v.is_table()))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        serde_path_to_error::deserialize(toml::Value::Table(keys)).map_err(|e| {
            let message = e.inner().message().trim_end().to_string();
            // The key the error is at (empty for an unknown or missing key: the message names
            // it in backticks).
            let at = e.path().to_string();
            let at = at.trim_start_matches('.');
            let key = match e.path().iter().next() {
                Some(serde_path_to_error::Segment::Map { key }) => Some(key.as_str()),
                _ => None,
            };
            let (path, line) = match &self.origin {
                Some(o) => (o.0.clone(), self.line_of(&o.1, key, &message)),
                None => (PathBuf::new(), None),
            };
            let place = if at.is_empty() {
                format!("[{}]", self.name())
            } else {
                format!("{}.{at}", self.name())
            };
            ConfigError::Parse {
                path,
                message: match line {
                    Some(l) => format!("line {l}, {place}: {message}"),
                    None => format!("{place}: {message}"),
                },
            }
        })
    }

    /// The 1-based line of `key`, else of the key an error message names in backticks
    /// (`unknown field \`ki\``), or of the `[controller]` header when neither is written there.
    fn line_of(&self, text: &str, key: Option<&str>, message: &str) -> Option<usize> {
        let lines: Vec<&str> = text.lines().collect();
        let header_text = format!("[{}]", self.name());
        let header = lines
            .iter()
            .position(|l| l.trim_start().starts_with(&header_text))?;
        let end = lines[header + 1..]
            .iter()
            .position(|l| l.trim_start().starts_with('['))
            .map_or(lines.len(), |i| header + 1 + i);
        let key = key.or_else(|| message.split('`').nth(1).filter(|k| !k.is_empty()));
        let at = key.and_then(|k| {
            (header + 1..end).find(|&i| {
                let l = lines[i].trim_start();
                l.strip_prefix(k)
                    .is_some_and(|rest| rest.trim_start().starts_with('='))
            })
        });
        Some(at.unwrap_or(header) + 1)
    }
}

/// `[initial]`: state at t = 0.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitialConfig {
    /// `"max-manipulability"` (the maximum of m(q) on the self-motion manifold of p_d(0):
    /// closed-form elbow-down for planar 3R chains, a search from `seed` otherwise), `"ik"`
    /// (Newton steps from `seed` to p_d(0); any arm) or explicit joint positions, rad (m for
    /// prismatic joints).
    #[serde(default = "default_q")]
    pub q: InitialQ,
    /// Starting guess for `q = "ik"` and the search of `q = "max-manipulability"`, one entry
    /// per joint.
    #[serde(default)]
    pub seed: Option<Vec<f64>>,
    /// Joint velocities, rad/s (default zero).
    #[serde(default)]
    pub qd: Option<Vec<f64>>,
}

impl Default for InitialConfig {
    fn default() -> Self {
        Self {
            q: default_q(),
            seed: None,
            qd: None,
        }
    }
}

fn default_q() -> InitialQ {
    InitialQ::Rule("max-manipulability".into())
}

/// Initial joint angles: a named rule or explicit values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum InitialQ {
    /// Explicit joint angles, rad.
    Explicit(Vec<f64>),
    /// A rule: `"max-manipulability"` or `"ik"`.
    Rule(String),
}

/// `[transport]`: how long a side waits for the other.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransportConfig {
    /// Longest wait for the peer's answer during the run, s (default 10).
    #[serde(default = "default_step_timeout")]
    pub step_timeout: f64,
    /// Longest wait for the peer to appear at start-up, s (default 30).
    #[serde(default = "default_connect_timeout")]
    pub connect_timeout: f64,
}

fn default_step_timeout() -> f64 {
    10.0
}
fn default_connect_timeout() -> f64 {
    30.0
}

impl Default for TransportConfig {
    fn default() -> Self {
        Self {
            step_timeout: default_step_timeout(),
            connect_timeout: default_connect_timeout(),
        }
    }
}

/// What the plant applies over a step that has no valid command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum MissPolicy {
    /// Keep the torque applied over the previous step.
    #[default]
    Hold,
    /// Zero torque on every joint.
    Zero,
    /// Joint damping τ = −D q̇ (D = `plant.damping`), within the actuator limits.
    Damp,
    /// End the run with an error.
    Stop,
}

impl MissPolicy {
    /// Name as written in the configuration.
    pub fn name(self) -> &'static str {
        match self {
            MissPolicy::Hold => "hold",
            MissPolicy::Zero => "zero",
            MissPolicy::Damp => "damp",
            MissPolicy::Stop => "stop",
        }
    }
}

/// `[[handover]]`: at `at` s the plant tells the controller driving the run that the run
/// ended for it (`End`), and binds the next controller that answers its `Hello`; that one
/// drives from step `at / dt` on (docs/controllers.md, "Hand-over"). The plant reads only
/// `at`; `controller` or `command` tells `cosim run` what to start.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Handover {
    /// Time of the hand-over, s: a whole number of periods, after 0 and before the end, later
    /// than the previous hand-over's.
    pub at: f64,
    /// The built-in controller that takes over (for `cosim run`).
    pub controller: Option<String>,
    /// Or a command that takes over (for `cosim run`; split as a shell splits words).
    pub command: Option<String>,
}

/// `[effects]`: what a real bus does to the commands, reproduced deterministically by the
/// plant in lockstep (docs/determinism.md, "Communication effects"). Each command the plant
/// receives draws one number u in [0, 1) from a ChaCha8 generator seeded with `seed`: u <
/// `loss` loses it, u < `loss + late` makes it one step late; it is then applied
/// `delay_steps` (+1 when late) steps after the state it answers. A step with no command due
/// is integrated with `plant.on_miss`; of two due at once the newer is applied.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EffectsConfig {
    /// Steps between a state and the application of its command (default 0).
    pub delay_steps: u32,
    /// Probability that a command is lost (default 0).
    pub loss: f64,
    /// Probability that a command is one step late (default 0).
    pub late: f64,
    /// Seed of the draws (default 0).
    pub seed: u64,
}

impl EffectsConfig {
    /// Whether any effect is asked for (without one, the plant applies each command at once,
    /// as it always did).
    pub fn is_active(&self) -> bool {
        self.delay_steps > 0 || self.loss > 0.0 || self.late > 0.0
    }
}

/// `[plant]`: safety rules of the plant.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlantConfig {
    /// A joint speed beyond this ends the run as diverged, rad/s (default 1e4).
    pub max_joint_velocity: f64,
    /// A joint angle beyond this ends the run as diverged, rad (default 1e6).
    pub max_joint_position: f64,
    /// Torque over a step whose command was rejected (NaN/Inf, wrong dof, wrong step or
    /// protocol) or, in real-time mode, missed its deadline (default "hold").
    pub on_miss: MissPolicy,
    /// D of the "damp" policy, N·m·s/rad (default 5).
    pub damping: f64,
}

impl Default for PlantConfig {
    fn default() -> Self {
        Self {
            max_joint_velocity: 1e4,
            max_joint_position: 1e6,
            on_miss: MissPolicy::Hold,
            damping: 5.0,
        }
    }
}

/// `[realtime]`: the plant against the wall clock.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RealtimeConfig {
    /// Share of the period the plant waits for the command after publishing the state
    /// (default 0.5); a later command is counted late and the step uses `plant.on_miss`.
    pub command_budget: f64,
    /// Consecutive steps without a valid command after which the controller counts as lost
    /// (default 20).
    pub lost_after: u32,
    /// Steps over which the share of answered steps is judged (default 100; see
    /// `min_on_time`).
    pub on_time_window: u32,
    /// Least share of the last `on_time_window` steps (since the controller bound) that must
    /// have had a valid command in time; below it the controller counts as lost, however its
    /// misses are spread (default 0.5; 0 leaves only `lost_after`).
    pub min_on_time: f64,
    /// Times a lost controller may take the run back; the loss after that ends the run
    /// (default 3).
    pub max_rejoins: u32,
    /// Torque while the controller is lost (default "damp"; "stop" ends the run).
    pub on_lost: MissPolicy,
    /// Waiting strategy for the period (default "hybrid").
    pub wait: WaitStrategy,
    /// With `wait = "hybrid"`: spin for this long before each deadline, s (default 2e-4).
    pub spin_margin: f64,
    /// Pin the plant's thread to this CPU (warning if not permitted).
    pub cpu: Option<usize>,
    /// Run the plant with SCHED_FIFO at this priority, 1..=99 (warning if not permitted).
    pub fifo_priority: Option<u8>,
    /// Lock the plant's memory with mlockall (warning if not permitted).
    pub lock_memory: bool,
}

impl Default for RealtimeConfig {
    fn default() -> Self {
        Self {
            command_budget: 0.5,
            lost_after: 20,
            on_time_window: 100,
            min_on_time: 0.5,
            max_rejoins: 3,
            on_lost: MissPolicy::Damp,
            wait: WaitStrategy::Hybrid,
            spin_margin: 2e-4,
            cpu: None,
            fifo_priority: None,
            lock_memory: false,
        }
    }
}

/// `[output]`: what the plant writes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OutputConfig {
    /// Write every k-th step to log.csv (default 1: every step). The summary always covers
    /// every step.
    pub log_every: u64,
    /// Also write `arm.gif`, the arm moving over its desired and actual tip paths, after the
    /// run (default false: it takes a few seconds to encode).
    pub animation: bool,
    /// Also write `log.mcap` beside `log.csv`: the same rows, the link transforms and the
    /// robot description, for Foxglove and PlotJuggler (default false).
    pub mcap: bool,
}

impl Default for OutputConfig {
    fn default() -> Self {
        Self {
            log_every: 1,
            animation: false,
            mcap: false,
        }
    }
}

/// Smallest manipulability sqrt(det(J Jᵀ)) accepted at the start, m².
pub const MIN_START_MANIPULABILITY: f64 = 1e-6;

/// Tolerance on the initial tip position against p_d(0), m.
pub const START_TOLERANCE: f64 = 1e-6;

impl RunConfig {
    /// Reads and validates a configuration file.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = read_text_file(path, MAX_CONFIG_BYTES).map_err(|cause| ConfigError::Read {
            path: path.to_owned(),
            cause,
        })?;
        Self::from_toml_str(&text, path)
    }

    /// Parses and validates TOML text; `path` is used in messages only.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let mut cfg: RunConfig = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.to_owned(),
            message: e.to_string().trim_end().to_string(),
        })?;
        cfg.source = path.to_owned();
        cfg.controller.origin = Some(std::sync::Arc::new((path.to_owned(), text.to_owned())));
        // A relative URDF path is relative to the configuration file; store it resolved, so
        // that a copy of this configuration written elsewhere still finds the file.
        if let Some(urdf) = &cfg.robot.urdf {
            if urdf.is_relative() {
                let dir = path.parent().unwrap_or(Path::new(""));
                let joined = dir.join(urdf);
                cfg.robot.urdf = Some(std::path::absolute(&joined).unwrap_or(joined));
            }
        }
        cfg.validate()?;
        Ok(cfg)
    }

    fn invalid(&self, field: impl Into<String>, rule: impl Into<String>) -> ConfigError {
        ConfigError::Invalid {
            path: self.source.clone(),
            field: field.into(),
            rule: rule.into(),
        }
    }

    /// Checks every rule that parsing alone does not, table by table (the first rule broken
    /// is the error).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let model = self.model()?;
        self.check_model_fits(&model)?;
        let steps = self.check_sim()?;
        self.task
            .validate(model.task_space() == TaskSpace::Planar)
            .map_err(|e| self.invalid("task", e))?;
        self.check_transport()?;
        self.check_initial(model.dof())?;
        self.check_plant()?;
        self.check_realtime()?;
        self.check_handovers(steps)?;
        self.check_effects()?;
        if self.output.log_every == 0 {
            return Err(self.invalid("output.log_every", "must be ≥ 1"));
        }
        self.check_start(&model)
    }

    /// The arm fits the wire protocol and its task space.
    fn check_model_fits(&self, model: &RobotModel) -> Result<(), ConfigError> {
        let (n, m) = (model.dof(), model.task_dim());
        if n > crate::msg::MAX_DOF {
            return Err(self.invalid(
                "robot",
                format!(
                    "{n} joints; the wire protocol carries at most {} joints",
                    crate::msg::MAX_DOF
                ),
            ));
        }
        if m > n {
            return Err(self.invalid(
                "robot.task",
                format!(
                    "task space {:?} has m = {m} coordinates but the arm has only n = {n} joints",
                    model.task_space().name()
                ),
            ));
        }
        Ok(())
    }

    /// `[sim]`: a period of whole nanoseconds, a duration of whole periods; the step count.
    fn check_sim(&self) -> Result<f64, ConfigError> {
        let s = &self.sim;
        if !(s.dt.is_finite() && s.dt > 0.0) {
            return Err(self.invalid("sim.dt", format!("{} must be finite and > 0", s.dt)));
        }
        let dt_ns = (s.dt * 1e9).round();
        if dt_ns < 1.0 || ((dt_ns * 1e-9 - s.dt) / s.dt).abs() > 1e-9 {
            return Err(self.invalid(
                "sim.dt",
                format!("{} s is not a whole number of nanoseconds", s.dt),
            ));
        }
        if !(s.duration.is_finite() && s.duration > 0.0) {
            return Err(self.invalid(
                "sim.duration",
                format!("{} must be finite and > 0", s.duration),
            ));
        }
        let steps = (s.duration / s.dt).round();
        if steps < 1.0 || (steps * s.dt - s.duration).abs() > 1e-9 * s.duration.max(1.0) {
            return Err(self.invalid(
                "sim.duration",
                format!(
                    "{} s is not a whole number of periods dt = {} s",
                    s.duration, s.dt
                ),
            ));
        }
        if steps > 1e10 {
            return Err(self.invalid("sim.duration", "more than 1e10 steps"));
        }
        if s.substeps == 0 || s.substeps > 1000 {
            return Err(self.invalid(
                "sim.substeps",
                format!("{} must be in 1..=1000", s.substeps),
            ));
        }
        Ok(steps)
    }

    /// `[transport]`: timeouts a wait can resolve.
    fn check_transport(&self) -> Result<(), ConfigError> {
        let t = &self.transport;
        for (name, v) in [
            ("transport.step_timeout", t.step_timeout),
            ("transport.connect_timeout", t.connect_timeout),
        ] {
            if !(v.is_finite() && (MIN_TIMEOUT_S..=86_400.0).contains(&v)) {
                return Err(self.invalid(
                    name,
                    format!(
                        "{v} s must be in [{MIN_TIMEOUT_S}, 86400] (below 1 ms a wait cannot be \
                         resolved)"
                    ),
                ));
            }
        }
        Ok(())
    }

    /// `[initial]`: the explicit vectors have one finite entry per joint (`n`).
    fn check_initial(&self, n: usize) -> Result<(), ConfigError> {
        if let Some(seed) = &self.initial.seed {
            if seed.len() != n || seed.iter().any(|x| !x.is_finite()) {
                return Err(self.invalid("initial.seed", format!("needs {n} finite entries")));
            }
        }
        if let Some(qd) = &self.initial.qd {
            if qd.len() != n || qd.iter().any(|x| !x.is_finite()) {
                return Err(self.invalid("initial.qd", format!("needs {n} finite entries")));
            }
        }
        Ok(())
    }

    /// `[plant]`: the safety limits and the damping of the `damp` policy.
    fn check_plant(&self) -> Result<(), ConfigError> {
        let pc = &self.plant;
        for (name, v) in [
            ("plant.max_joint_velocity", pc.max_joint_velocity),
            ("plant.max_joint_position", pc.max_joint_position),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(self.invalid(name, format!("{v} must be finite and > 0")));
            }
        }
        if !(pc.damping.is_finite() && pc.damping >= 0.0) {
            return Err(self.invalid(
                "plant.damping",
                format!("{} must be finite and ≥ 0", pc.damping),
            ));
        }
        Ok(())
    }

    /// `[realtime]`: shares, counts and the OS knobs' ranges.
    fn check_realtime(&self) -> Result<(), ConfigError> {
        let rt = &self.realtime;
        if !(rt.command_budget > 0.0 && rt.command_budget <= 1.0) {
            return Err(self.invalid(
                "realtime.command_budget",
                format!(
                    "{} must be in (0, 1] (a share of the period)",
                    rt.command_budget
                ),
            ));
        }
        if rt.lost_after == 0 {
            return Err(self.invalid("realtime.lost_after", "must be ≥ 1"));
        }
        if rt.on_time_window == 0 {
            return Err(self.invalid("realtime.on_time_window", "must be ≥ 1 (steps)"));
        }
        if !(0.0..=1.0).contains(&rt.min_on_time) {
            return Err(self.invalid(
                "realtime.min_on_time",
                format!("{} must be in [0, 1] (a share of steps)", rt.min_on_time),
            ));
        }
        if !(rt.spin_margin.is_finite() && rt.spin_margin >= 0.0 && rt.spin_margin <= self.sim.dt) {
            return Err(self.invalid(
                "realtime.spin_margin",
                format!("{} s must be in [0, dt = {}]", rt.spin_margin, self.sim.dt),
            ));
        }
        if let Some(p) = rt.fifo_priority {
            if !(1..=99).contains(&p) {
                return Err(
                    self.invalid("realtime.fifo_priority", format!("{p} must be in 1..=99"))
                );
            }
        }
        Ok(())
    }

    /// `[[handover]]`: each at a whole period, in order, inside the run of `steps` steps, naming
    /// one controller.
    fn check_handovers(&self, steps: f64) -> Result<(), ConfigError> {
        let s = &self.sim;
        let mut previous = 0;
        for (i, h) in self.handover.iter().enumerate() {
            let key = format!("handover[{i}]");
            let k = (h.at / s.dt).round();
            if !(h.at.is_finite() && (k * s.dt - h.at).abs() <= 1e-9 * h.at.abs().max(1.0)) {
                return Err(self.invalid(
                    format!("{key}.at"),
                    format!(
                        "{} s is not a whole number of periods dt = {} s",
                        h.at, s.dt
                    ),
                ));
            }
            if !(k as u64 > previous && k < steps) {
                return Err(self.invalid(
                    format!("{key}.at"),
                    format!(
                        "{} s must be after 0 s and the previous hand-over, and before the end \
                         ({} s)",
                        h.at, s.duration
                    ),
                ));
            }
            previous = k as u64;
            if h.controller.is_some() == h.command.is_some() {
                return Err(self.invalid(
                    &key,
                    "needs exactly one of `controller` (a built-in name) or `command`",
                ));
            }
        }
        Ok(())
    }

    /// `[effects]`: probabilities and a bounded delay.
    fn check_effects(&self) -> Result<(), ConfigError> {
        let fx = &self.effects;
        if fx.delay_steps > 1000 {
            return Err(self.invalid(
                "effects.delay_steps",
                format!("{} must be at most 1000", fx.delay_steps),
            ));
        }
        for (key, p) in [("effects.loss", fx.loss), ("effects.late", fx.late)] {
            if !(p.is_finite() && (0.0..=1.0).contains(&p)) {
                return Err(self.invalid(key, format!("{p} must be a probability in [0, 1]")));
            }
        }
        if fx.loss + fx.late > 1.0 {
            return Err(self.invalid(
                "effects",
                format!("loss + late = {} must be at most 1", fx.loss + fx.late),
            ));
        }
        Ok(())
    }

    /// The start sits on the path (the controller's first error would otherwise be a jump)
    /// and is not singular.
    fn check_start(&self, model: &RobotModel) -> Result<(), ConfigError> {
        let n = model.dof();
        let q0 = self.initial_q(model)?;
        // The start must sit on the path: the controller's first error would otherwise be a jump.
        let mut data = crate::physics::dynamics::RobotData::new(model);
        let p = *crate::physics::dynamics::forward_kinematics(model, &mut data, &q0);
        let pd = self.task.sample(0.0).p;
        let dims = if model.task_space() == TaskSpace::Planar {
            2
        } else {
            3
        };
        let err = (0..dims)
            .map(|k| (p[k] - pd[k]).powi(2))
            .sum::<f64>()
            .sqrt();
        if err > START_TOLERANCE {
            return Err(self.invalid(
                "initial.q",
                format!("puts the tip at ({:.6}, {:.6}, {:.6}), {err:.3e} m from the path start ({}, {}, {}) (tolerance {START_TOLERANCE} m)", p.x, p.y, p.z, pd[0], pd[1], pd[2]),
            ));
        }
        let qd0 = nalgebra::DVector::zeros(n);
        crate::physics::dynamics::task_kinematics(model, &mut data, &q0, &qd0);
        let w = crate::physics::dynamics::manipulability(model, &mut data, &qd0).unwrap_or(0.0);
        if w < MIN_START_MANIPULABILITY {
            return Err(self.invalid(
                "initial.q",
                format!("the start configuration is singular (manipulability {w:.3e} < {MIN_START_MANIPULABILITY:e})"),
            ));
        }
        Ok(())
    }

    /// The robot model with its actuator limits (reads the URDF file for URDF arms).
    pub fn model(&self) -> Result<RobotModel, ConfigError> {
        let rc = &self.robot;
        let gravity = match rc.gravity.as_deref() {
            None => None,
            Some([x, y]) => Some(nalgebra::Vector3::new(*x, *y, 0.0)),
            Some([x, y, z]) => Some(nalgebra::Vector3::new(*x, *y, *z)),
            Some(other) => {
                return Err(self.invalid(
                    "robot.gravity",
                    format!("needs 2 or 3 entries, got {}", other.len()),
                ))
            }
        };
        match (&rc.urdf, rc.link.is_empty()) {
            (Some(_), false) => Err(self.invalid(
                "robot",
                "give either [[robot.link]] entries or a urdf file, not both",
            )),
            (None, true) => Err(self.invalid(
                "robot",
                "needs [[robot.link]] entries (planar arm) or urdf = \"file\" with base and tip",
            )),
            (None, false) => {
                for (field, set) in [
                    ("robot.base", rc.base.is_some()),
                    ("robot.tip", rc.tip.is_some()),
                    ("robot.torque_limit", !rc.torque_limit.is_empty()),
                    ("robot.torque_limits", rc.torque_limits != LimitSource::Urdf),
                ] {
                    if set {
                        return Err(self.invalid(
                            field,
                            "applies to URDF arms only; [[robot.link]] entries carry their own torque_limit",
                        ));
                    }
                }
                let g = gravity.unwrap_or_else(nalgebra::Vector3::zeros);
                let links = rc
                    .link
                    .iter()
                    .map(|l| Link {
                        length: l.length,
                        com: l.com,
                        mass: l.mass,
                        inertia: l.inertia,
                    })
                    .collect();
                let limits = rc
                    .link
                    .iter()
                    .map(|l| {
                        l.torque_limit
                            .map(|[lower, upper]| TorqueLimit { lower, upper })
                    })
                    .collect();
                if g.z != 0.0 {
                    return Err(self.invalid(
                        "robot.gravity",
                        "a [[robot.link]] arm moves in the x-y plane: gravity needs z = 0",
                    ));
                }
                let model = RobotModel::planar(rc.name.clone(), links, [g.x, g.y], limits)
                    .map_err(|e| self.invalid("robot", e.to_string()))?;
                match rc.task.unwrap_or(TaskSpace::Planar) {
                    TaskSpace::Planar => Ok(model),
                    other => model
                        .with_task_space(other)
                        .map_err(|e| self.invalid("robot.task", e.to_string())),
                }
            }
            (Some(path), true) => {
                let (Some(base), Some(tip)) = (&rc.base, &rc.tip) else {
                    return Err(self.invalid(
                        "robot",
                        "a URDF arm needs base = \"<link>\" and tip = \"<link>\"",
                    ));
                };
                let chain = crate::formats::urdf::UrdfChain {
                    base,
                    tip,
                    task: rc.task.unwrap_or(TaskSpace::Position),
                    gravity: gravity.unwrap_or(nalgebra::Vector3::new(0.0, 0.0, -9.81)),
                };
                let model = crate::formats::urdf::load(path, &chain).map_err(|e| {
                    if std::fs::symlink_metadata(path).is_err() {
                        let dir = self.source.parent().unwrap_or(Path::new(""));
                        return self.invalid(
                            "robot.urdf",
                            format!(
                                "{} does not exist. A relative urdf path is taken from the \
                                 directory of the configuration file ({}): a configuration \
                                 copied elsewhere needs the path from its new place, or an \
                                 absolute one (or use --set KEY=VALUE on the original instead \
                                 of a copy)",
                                path.display(),
                                if dir.as_os_str().is_empty() {
                                    Path::new(".")
                                } else {
                                    dir
                                }
                                .display()
                            ),
                        );
                    }
                    self.invalid("robot.urdf", e.to_string())
                })?;
                let mut limits = match rc.torque_limits {
                    LimitSource::Urdf => model.torque_limits().to_vec(),
                    LimitSource::None => vec![None; model.dof()],
                };
                for (name, [lower, upper]) in &rc.torque_limit {
                    let Some(i) = model.joints().iter().position(|j| &j.name == name) else {
                        return Err(self.invalid(
                            format!("robot.torque_limit.{name}"),
                            format!(
                                "no joint of that name in the chain (joints: {})",
                                model
                                    .joints()
                                    .iter()
                                    .map(|j| j.name.as_str())
                                    .collect::<Vec<_>>()
                                    .join(", ")
                            ),
                        ));
                    };
                    limits[i] = Some(TorqueLimit {
                        lower: *lower,
                        upper: *upper,
                    });
                }
                let mut model = model
                    .with_torque_limits(limits)
                    .map_err(|e| self.invalid("robot.torque_limit", e.to_string()))?;
                if rc.name != default_name() {
                    model = model.renamed(rc.name.clone());
                }
                Ok(model)
            }
        }
    }

    /// Control period in integer nanoseconds.
    pub fn dt_ns(&self) -> u64 {
        (self.sim.dt * 1e9).round() as u64
    }

    /// Number of control steps.
    pub fn steps(&self) -> u64 {
        (self.sim.duration / self.sim.dt).round() as u64
    }

    /// The steps at which the run passes to the next controller (`[[handover]]`), increasing.
    pub fn handover_steps(&self) -> Vec<u64> {
        self.handover
            .iter()
            .map(|h| (h.at / self.sim.dt).round() as u64)
            .collect()
    }

    /// The initial joint angles (computing the maximum-manipulability start if asked).
    pub fn initial_q(&self, model: &RobotModel) -> Result<nalgebra::DVector<f64>, ConfigError> {
        match &self.initial.q {
            InitialQ::Explicit(q) => {
                if q.len() != model.dof() || q.iter().any(|x| !x.is_finite()) {
                    return Err(
                        self.invalid("initial.q", format!("needs {} finite entries", model.dof()))
                    );
                }
                Ok(nalgebra::DVector::from_column_slice(q))
            }
            InitialQ::Rule(rule) if rule == "max-manipulability" => {
                let p = self.task.sample(0.0).p;
                match (&self.initial.seed, crate::physics::ik::planar_lengths(model)) {
                    // A planar 3R chain without a seed: the closed-form elbow-down maximum.
                    (None, Some(_)) => max_manipulability_3r(model, [p[0], p[1]], Elbow::Down),
                    (Some(seed), _) if seed.len() == model.dof() => {
                        crate::physics::ik::max_manipulability_from_seed(
                            model,
                            p,
                            &nalgebra::DVector::from_column_slice(seed),
                        )
                    }
                    (Some(_), _) => {
                        return Err(self.invalid(
                            "initial.seed",
                            format!("needs {} entries", model.dof()),
                        ))
                    }
                    (None, None) => {
                        return Err(self.invalid(
                            "initial.seed",
                            "initial.q = \"max-manipulability\" needs a seed for arms other than planar 3R chains (the search climbs from it)",
                        ))
                    }
                }
                .map_err(|e| self.invalid("initial.q", e.to_string()))
            }
            InitialQ::Rule(rule) if rule == "ik" => {
                let Some(seed) = &self.initial.seed else {
                    return Err(self.invalid(
                        "initial.seed",
                        "initial.q = \"ik\" needs a seed: one joint position per joint",
                    ));
                };
                if seed.len() != model.dof() {
                    return Err(self.invalid(
                        "initial.seed",
                        format!("needs {} entries", model.dof()),
                    ));
                }
                solve_from_seed(
                    model,
                    self.task.sample(0.0).p,
                    &nalgebra::DVector::from_column_slice(seed),
                )
                .map_err(|e| self.invalid("initial.q", e.to_string()))
            }
            InitialQ::Rule(other) => Err(self.invalid(
                "initial.q",
                format!("unknown rule {other:?}: use \"max-manipulability\", \"ik\" or a list of joint positions"),
            )),
        }
    }

    /// The tip orientation at the initial configuration: what a pose task holds.
    pub fn initial_tip_rotation(
        &self,
        model: &RobotModel,
    ) -> Result<nalgebra::Matrix3<f64>, ConfigError> {
        let q0 = self.initial_q(model)?;
        let mut data = crate::physics::dynamics::RobotData::new(model);
        crate::physics::dynamics::forward_kinematics(model, &mut data, &q0);
        Ok(data.tip_rot)
    }

    /// The task this run asks for ([`TaskTarget`]): the `[task]` trajectory and, for a pose
    /// task, the initial tip orientation held.
    pub fn task_target(&self, model: &RobotModel) -> Result<TaskTarget, ConfigError> {
        Ok(TaskTarget::new(
            self.task.clone(),
            &self.initial_tip_rotation(model)?,
            model.task_dim(),
            self.dt_ns(),
        ))
    }

    /// The initial joint velocities (zero unless given).
    pub fn initial_qd(&self, model: &RobotModel) -> nalgebra::DVector<f64> {
        match &self.initial.qd {
            Some(v) => nalgebra::DVector::from_column_slice(v),
            None => nalgebra::DVector::zeros(model.dof()),
        }
    }

    /// Replaces the robot by the planar `model` (links, gravity, limits, name) and sizes
    /// `knull` for its redundancy with `knull_each`. Does not validate: callers that bypass the
    /// wire (benchmarks on chains longer than 16 joints) use it on purpose.
    ///
    /// # Panics
    /// When `model` was not built by [`RobotModel::planar`] (it has no link list to write).
    pub fn set_robot(&mut self, model: &RobotModel, knull_each: f64) {
        let links = model
            .planar_links()
            .expect("set_robot takes models built from planar links");
        let g = model.gravity();
        self.robot = RobotConfig {
            name: model.name().to_string(),
            gravity: Some(vec![g.x, g.y]),
            link: Vec::new(),
            urdf: None,
            base: None,
            tip: None,
            task: None,
            torque_limits: LimitSource::Urdf,
            torque_limit: Default::default(),
        };
        self.robot.link = links
            .iter()
            .zip(model.torque_limits())
            .map(|(l, lim)| LinkConfig {
                length: l.length,
                com: l.com,
                mass: l.mass,
                inertia: l.inertia,
                torque_limit: lim.map(|t| [t.lower, t.upper]),
            })
            .collect();
        self.controller
            .set("knull", vec![knull_each; model.redundancy()]);
    }

    /// Removes every actuator limit (the paper's Fig. 1 setting).
    pub fn remove_torque_limits(&mut self) {
        for l in &mut self.robot.link {
            l.torque_limit = None;
        }
        if self.robot.urdf.is_some() {
            self.robot.torque_limits = LimitSource::None;
        }
        self.robot.torque_limit.clear();
    }
}
