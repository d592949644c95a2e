//! What a run leaves behind: `log.csv` (one row per control step, full f64 precision),
//! `summary.json` (error and torque figures) and `figure.png` (the paper's panels a/b/c).
//!
//! The log is written row by row and flushed when the run ends, successfully or not, so a run
//! that fails keeps every step it had recorded.

use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

use cosim_common::msg::{JointCommand, PlantState, MAX_DOF, MAX_TASK};
use cosim_common::physics::model::RobotModel;
use serde::{Deserialize, Serialize};

use crate::figures::{plot_run, FigureData};
use crate::out_dir::create_file;

/// Everything recorded about one control step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRecord {
    /// Number of joints n.
    pub n: usize,
    /// Task dimension m.
    pub m: usize,
    /// Null-space dimension r.
    pub r: usize,
    /// Step k.
    pub step: u64,
    /// t_k, s.
    pub t: f64,
    /// q(t_k), rad.
    pub q: [f64; MAX_DOF],
    /// q̇(t_k), rad/s.
    pub qd: [f64; MAX_DOF],
    /// Nominal torque before limit handling, N·m.
    pub tau_raw: [f64; MAX_DOF],
    /// Torque the controller commanded, N·m.
    pub tau_cmd: [f64; MAX_DOF],
    /// Torque the plant applied, N·m.
    pub tau: [f64; MAX_DOF],
    /// Task coordinates x(t_k) (m entries: position, m, then for a pose task the rotation
    /// vector of the tip orientation, rad).
    pub p: [f64; MAX_TASK],
    /// Desired x_d(t_k).
    pub p_d: [f64; MAX_TASK],
    /// Task velocity ẋ(t_k) (linear, m/s, then angular, rad/s).
    pub v: [f64; MAX_TASK],
    /// Desired ẋ_d(t_k).
    pub v_d: [f64; MAX_TASK],
    /// Null velocity Nᵀq̇, rad/s.
    pub vnull: [f64; MAX_DOF],
    /// Desired null velocity, rad/s.
    pub vnull_d: [f64; MAX_DOF],
    /// Joints at their torque limit (applied), bit i = joint i+1.
    pub saturated: u32,
    /// The controller reported that its reconstruction could not hold the task.
    pub task_not_held: bool,
    /// The task acceleration it could not deliver (0 when held).
    pub task_residual: f64,
}

impl StepRecord {
    /// A zeroed record for n joints, m task coordinates and r null coordinates.
    pub fn new(n: usize, m: usize, r: usize) -> Self {
        Self {
            n,
            m,
            r,
            step: 0,
            t: 0.0,
            q: [0.0; MAX_DOF],
            qd: [0.0; MAX_DOF],
            tau_raw: [0.0; MAX_DOF],
            tau_cmd: [0.0; MAX_DOF],
            tau: [0.0; MAX_DOF],
            p: [0.0; MAX_TASK],
            p_d: [0.0; MAX_TASK],
            v: [0.0; MAX_TASK],
            v_d: [0.0; MAX_TASK],
            vnull: [0.0; MAX_DOF],
            vnull_d: [0.0; MAX_DOF],
            saturated: 0,
            task_not_held: false,
            task_residual: 0.0,
        }
    }

    /// Fills the state and command part of step `k`.
    pub fn fill(
        &mut self,
        k: u64,
        t: f64,
        state: &PlantState,
        cmd: &JointCommand,
        p: [f64; MAX_TASK],
        v: [f64; MAX_TASK],
        vnull: &[f64; MAX_DOF],
    ) {
        self.step = k;
        self.t = t;
        self.q = state.q;
        self.qd = state.qd;
        self.tau_raw = cmd.tau_raw;
        self.tau_cmd = cmd.tau;
        self.p = p;
        self.v = v;
        self.p_d = cmd.p_d;
        self.v_d = cmd.v_d;
        self.vnull = *vnull;
        self.vnull_d = cmd.vnull_d;
        self.task_not_held = cmd.flags & cosim_common::msg::FLAG_TASK_NOT_HELD != 0;
        self.task_residual = cmd.task_residual;
    }

    /// Sets the applied torque and the at-limit mask.
    pub fn set_applied(&mut self, tau: &[f64], saturated: u32) {
        self.tau[..tau.len()].copy_from_slice(tau);
        self.saturated = saturated;
    }
}

/// Something that happened during a run besides the regular step.
#[derive(Debug, Clone, PartialEq)]
pub enum Event<'a> {
    /// A command was rejected (see [`crate::classify`]).
    Rejected {
        /// Pending step.
        step: u64,
        /// Why.
        reason: crate::Rejection,
        /// Details.
        detail: &'a str,
    },
    /// A command for an earlier step arrived (duplicate or late) and was skipped.
    Stale {
        /// Pending step.
        step: u64,
        /// The step it answered.
        answered: u64,
    },
    /// No command arrived within the real-time budget.
    Missed {
        /// Step.
        step: u64,
    },
    /// The step was integrated with a fallback torque.
    Fallback {
        /// Step.
        step: u64,
        /// The policy used.
        policy: cosim_common::formats::config::MissPolicy,
    },
    /// The controller counts as lost from this step on.
    ControllerLost {
        /// Step.
        step: u64,
        /// How it was noticed.
        detail: &'a str,
    },
    /// A controller (re)connected; its commands are applied from this step on.
    ControllerBack {
        /// Step.
        step: u64,
    },
    /// A message that is not from the run's controller (another run token or controller
    /// token: a stale, duplicated, replayed or forged message) was ignored while waiting.
    Foreign {
        /// Pending step.
        step: u64,
        /// Its kind, step and tokens.
        detail: &'a str,
    },
    /// The plant fell behind the wall clock (e.g. it was stopped or starved of CPU) and ran
    /// the overdue steps back to back until it caught up.
    CaughtUp {
        /// First step that started late by more than `realtime::STALL_AFTER`.
        from: u64,
        /// First step that started on time again.
        to: u64,
        /// Largest lateness of a step in between, s.
        max_late_s: f64,
    },
    /// A warning (e.g. a real-time knob that could not be applied).
    Warning(&'a str),
}

/// Foreign messages written to events.log per run; further ones are only counted.
pub const FOREIGN_EVENTS_LOGGED: u64 = 100;

/// Wall-clock timing of one real-time step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Timing {
    /// Step.
    pub step: u64,
    /// How late the step started against its deadline start + k·dt, s.
    pub lateness: f64,
    /// State published → its command received, s (NaN when none arrived in time).
    pub latency: f64,
    /// Work of the step from its start to the end of integration and recording, s.
    pub busy: f64,
}

/// Receives every step of a run.
pub trait Recorder {
    /// Records one step; `write_row` says whether it goes to the log (see `output.log_every`);
    /// summaries count every step either way.
    fn record(&mut self, rec: &StepRecord, write_row: bool) -> std::io::Result<()>;
    /// Records an event.
    fn event(&mut self, _event: &Event<'_>) -> std::io::Result<()> {
        Ok(())
    }
    /// Records the timing of a real-time step.
    fn timing(&mut self, _timing: &Timing) -> std::io::Result<()> {
        Ok(())
    }
}

/// Keeps the records in memory (tests).
impl Recorder for Vec<StepRecord> {
    fn record(&mut self, rec: &StepRecord, _write_row: bool) -> std::io::Result<()> {
        self.push(rec.clone());
        Ok(())
    }
}

/// A latency histogram of constant size: 0.1 µs bins up to 10 ms, then 10 µs bins up to 1 s,
/// and the maximum kept exactly. Quantiles are exact to the bin width.
#[derive(Debug, Clone, PartialEq)]
pub struct Histogram {
    fine: Vec<u64>,
    coarse: Vec<u64>,
    over: u64,
    count: u64,
    max: f64,
}

const FINE_BIN: f64 = 1e-7;
const FINE_BINS: usize = 100_000;
const COARSE_BIN: f64 = 1e-5;
const COARSE_BINS: usize = 100_000;

impl Default for Histogram {
    fn default() -> Self {
        Self {
            fine: vec![0; FINE_BINS],
            coarse: vec![0; COARSE_BINS],
            over: 0,
            count: 0,
            max: 0.0,
        }
    }
}

impl Histogram {
    /// Adds a duration in seconds (negative values count as 0; NaN is ignored).
    pub fn add(&mut self, x: f64) {
        if x.is_nan() {
            return;
        }
        let x = x.max(0.0);
        self.count += 1;
        self.max = self.max.max(x);
        let i = (x / FINE_BIN) as usize;
        if i < FINE_BINS {
            self.fine[i] += 1;
            return;
        }
        let j = (x / COARSE_BIN) as usize;
        if j < COARSE_BINS {
            self.coarse[j] += 1;
        } else {
            self.over += 1;
        }
    }

    /// Number of samples.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The q-quantile (0 ≤ q ≤ 1), s: the upper edge of the bin holding it (the maximum for
    /// q = 1); 0 when empty.
    pub fn quantile(&self, q: f64) -> f64 {
        if self.count == 0 {
            return 0.0;
        }
        if q >= 1.0 {
            return self.max;
        }
        let rank = ((q * self.count as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (i, c) in self.fine.iter().enumerate() {
            seen += c;
            if seen >= rank {
                return ((i + 1) as f64 * FINE_BIN).min(self.max);
            }
        }
        for (j, c) in self.coarse.iter().enumerate() {
            seen += c;
            if seen >= rank {
                return ((j + 1) as f64 * COARSE_BIN).min(self.max);
            }
        }
        self.max
    }

    /// Median, p99, p99.9 and maximum, s.
    pub fn stats(&self) -> QuantileStats {
        QuantileStats {
            count: self.count,
            median: self.quantile(0.5),
            p99: self.quantile(0.99),
            p999: self.quantile(0.999),
            max: self.max,
        }
    }

    /// Non-empty bins as (lower edge s, width s, count), for plotting.
    pub fn bins(&self) -> Vec<(f64, f64, u64)> {
        let mut out: Vec<(f64, f64, u64)> = Vec::new();
        for (i, &c) in self.fine.iter().enumerate() {
            if c > 0 {
                out.push((i as f64 * FINE_BIN, FINE_BIN, c));
            }
        }
        for (j, &c) in self.coarse.iter().enumerate() {
            if c > 0 {
                out.push((j as f64 * COARSE_BIN, COARSE_BIN, c));
            }
        }
        out
    }
}

/// Quantiles of a timing figure, s.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct QuantileStats {
    /// Samples.
    pub count: u64,
    /// Median.
    pub median: f64,
    /// 99th percentile.
    pub p99: f64,
    /// 99.9th percentile.
    pub p999: f64,
    /// Maximum.
    pub max: f64,
}

/// Real-time figures of a run, in `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct RealtimeSummary {
    /// Controller latency (state published → command received), s.
    pub latency: QuantileStats,
    /// Lateness of each step's start against its absolute deadline, s.
    pub lateness: QuantileStats,
    /// Work per step, s.
    pub busy: QuantileStats,
    /// Steps without a command in time.
    pub missed_steps: u64,
    /// Commands that arrived after their step's budget.
    pub late_commands: u64,
    /// Steps at which the controller was declared lost.
    pub controller_lost_at: Vec<u64>,
    /// Steps at which a controller (re)connected after being lost.
    pub controller_back_at: Vec<u64>,
    /// Stretches `[from, to)` of steps that started late (from `realtime::STALL_AFTER` on) and
    /// ran back to back to catch up with the wall clock.
    #[serde(default)]
    pub stalls: Vec<[u64; 2]>,
}

/// The `log.csv` column names for n joints, m task coordinates and r null coordinates.
pub fn csv_header(n: usize, m: usize, r: usize) -> String {
    let mut cols = vec!["step".to_string(), "t".to_string()];
    for prefix in [
        "q", "qd", "tau_raw", "tau_cmd", "tau", "p", "p_d", "v", "v_d",
    ] {
        let count = if prefix.starts_with('p') || prefix.starts_with('v') {
            m
        } else {
            n
        };
        cols.extend((1..=count).map(|i| format!("{prefix}{i}")));
    }
    cols.extend((1..=r).map(|i| format!("vnull{i}")));
    cols.extend((1..=r).map(|i| format!("vnull_d{i}")));
    cols.push("saturated".into());
    cols.push("task_not_held".into());
    cols.push("task_residual".into());
    cols.join(",")
}

/// Per-run figures written to `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Run id.
    pub run: String,
    /// Label of the run (scenario or controller name).
    pub label: String,
    /// `"ok"` or `"failed"`.
    pub status: String,
    /// The error of a failed run.
    pub error: Option<String>,
    /// Control steps recorded.
    pub steps: u64,
    /// Control period, s.
    pub dt: f64,
    /// Model hash (hex).
    pub model_hash: String,
    /// Per joint: peak |τ| applied, N·m.
    pub peak_abs_tau: Vec<f64>,
    /// Per joint: peak |τ| of the nominal law, N·m.
    pub peak_abs_tau_raw: Vec<f64>,
    /// Per joint: fraction of steps at the torque limit.
    pub saturated_fraction: Vec<f64>,
    /// Task space: "planar", "position" or "pose".
    #[serde(default)]
    pub task_space: String,
    /// Task position error |p_d − p| (the tip position part), m.
    pub position_error: ErrorStats,
    /// Task velocity error |ṗ_d − ṗ| (linear part), m/s.
    pub velocity_error: ErrorStats,
    /// Pose tasks: orientation error, the angle of R_d Rᵀ, rad.
    #[serde(default)]
    pub orientation_error: Option<ErrorStats>,
    /// Pose tasks: angular velocity error |ω_d − ω|, rad/s.
    #[serde(default)]
    pub angular_velocity_error: Option<ErrorStats>,
    /// Steps at which the controller reported that its reconstruction could not hold the
    /// task (n − s < m or an inconsistent constraint; least-squares fallback).
    #[serde(default)]
    pub task_not_held_steps: u64,
    /// Per joint: steps whose state was outside the joint's position limit (reported, not
    /// enforced: the plant simulates no end stops).
    #[serde(default)]
    pub position_limit_steps: Vec<u64>,
    /// Per joint: steps whose speed exceeded the joint's velocity limit.
    #[serde(default)]
    pub velocity_limit_steps: Vec<u64>,
    /// Null velocity error |q̇_null,d − q̇_null|, rad/s.
    pub null_velocity_error: ErrorStats,
    /// Rejected commands by reason (see docs/robustness.md).
    pub rejected: std::collections::BTreeMap<String, u64>,
    /// Commands for an earlier step that were skipped.
    pub stale_commands: u64,
    /// Messages that were not from the run's controller (wrong run or controller token) and
    /// were ignored (see docs/protocol.md, "Run token").
    #[serde(default)]
    pub foreign_messages: u64,
    /// Steps integrated with a fallback torque instead of a valid command.
    pub fallback_steps: u64,
    /// Real-time figures (`--mode realtime` only).
    pub realtime: Option<RealtimeSummary>,
    /// Resident memory of the plant process at the first and the last step, KiB (Linux).
    pub rss_kib: [u64; 2],
    /// Wall-clock duration of the run, s (not deterministic; not in the log).
    pub wall_time_s: f64,
}

/// Resident set size of this process, KiB (0 where /proc is not available).
pub fn rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1).and_then(|v| v.parse().ok()))
        })
        .unwrap_or(0)
}

/// RMS and maximum of an error norm over the run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct ErrorStats {
    /// Root mean square.
    pub rms: f64,
    /// Maximum.
    pub max: f64,
}

#[derive(Debug, Clone, Default)]
struct ErrAcc {
    n: u64,
    sum_sq: f64,
    max: f64,
}

impl ErrAcc {
    /// Adds a sample; NaN (a step without a valid command has no desired motion) is skipped.
    fn add(&mut self, e: f64) {
        if e.is_nan() {
            return;
        }
        self.n += 1;
        self.sum_sq += e * e;
        self.max = self.max.max(e);
    }
    fn stats(&self) -> ErrorStats {
        ErrorStats {
            rms: if self.n == 0 {
                0.0
            } else {
                (self.sum_sq / self.n as f64).sqrt()
            },
            max: self.max,
        }
    }
}

/// The angle of R_d Rᵀ for two rotation vectors (NaN when the desired one is NaN).
fn orientation_angle(rv: &[f64], rv_d: &[f64]) -> f64 {
    let rot = |v: &[f64]| {
        let v = nalgebra::Vector3::new(v[0], v[1], v[2]);
        let angle = v.norm();
        if angle == 0.0 {
            nalgebra::Matrix3::identity()
        } else {
            cosim_common::physics::dynamics::axis_rotation(&(v / angle), angle)
        }
    };
    if rv_d.iter().any(|x| x.is_nan()) {
        return f64::NAN;
    }
    cosim_common::physics::dynamics::rotation_log(&(rot(rv_d) * rot(rv).transpose())).norm()
}

fn norm(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// Writes `log.csv` as the run goes and `summary.json` and `figure.png` at the end.
#[derive(Debug)]
pub struct RunOutputs {
    dir: PathBuf,
    log: BufWriter<File>,
    label: String,
    run: String,
    n: usize,
    m: usize,
    r: usize,
    task_space: &'static str,
    model: RobotModel,
    dt: f64,
    model_hash: u64,
    limits: Vec<Option<(f64, f64)>>,
    steps: u64,
    peak: Vec<f64>,
    peak_raw: Vec<f64>,
    sat_count: Vec<u64>,
    pos: ErrAcc,
    vel: ErrAcc,
    rot: ErrAcc,
    ang: ErrAcc,
    null: ErrAcc,
    pos_limit: Vec<u64>,
    vel_limit: Vec<u64>,
    not_held: u64,
    line: String,
    events: Option<BufWriter<File>>,
    timing: Option<BufWriter<File>>,
    rejected: std::collections::BTreeMap<String, u64>,
    stale: u64,
    foreign: u64,
    fallback: u64,
    realtime: Option<RealtimeAcc>,
    rss_start: u64,
}

/// Accumulators of the real-time figures.
#[derive(Debug, Default)]
struct RealtimeAcc {
    latency: Histogram,
    lateness: Histogram,
    busy: Histogram,
    missed: u64,
    lost_at: Vec<u64>,
    back_at: Vec<u64>,
    stalls: Vec<[u64; 2]>,
}

impl RunOutputs {
    /// Creates `dir` and `dir/log.csv` for a run of `model`. Every output file is created
    /// anew ([`create_file`]): a file already there is an error, so claim the directory first
    /// ([`crate::out_dir::claim`]).
    pub fn create(
        dir: &Path,
        run: &str,
        label: &str,
        model: &RobotModel,
        dt: f64,
    ) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let mut log = BufWriter::new(create_file(&dir.join("log.csv"))?);
        let (n, m, r) = (model.dof(), model.task_dim(), model.redundancy());
        writeln!(log, "{}", csv_header(n, m, r))?;
        Ok(Self {
            dir: dir.to_owned(),
            log,
            label: label.into(),
            run: run.into(),
            n,
            m,
            r,
            task_space: model.task_space().name(),
            model: model.clone(),
            dt,
            model_hash: model.hash(),
            limits: model
                .torque_limits()
                .iter()
                .map(|l| l.map(|l| (l.lower, l.upper)))
                .collect(),
            steps: 0,
            peak: vec![0.0; n],
            peak_raw: vec![0.0; n],
            sat_count: vec![0; n],
            pos: ErrAcc::default(),
            vel: ErrAcc::default(),
            rot: ErrAcc::default(),
            ang: ErrAcc::default(),
            null: ErrAcc::default(),
            pos_limit: vec![0; n],
            vel_limit: vec![0; n],
            not_held: 0,
            line: String::with_capacity(1024),
            events: None,
            timing: None,
            rejected: Default::default(),
            stale: 0,
            foreign: 0,
            fallback: 0,
            realtime: None,
            rss_start: 0,
        })
    }

    fn open_side_file(&self, name: &str, header: Option<&str>) -> std::io::Result<BufWriter<File>> {
        let mut w = BufWriter::new(create_file(&self.dir.join(name))?);
        if let Some(h) = header {
            writeln!(w, "{h}")?;
        }
        Ok(w)
    }

    /// Output directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Flushes the log and writes `summary.json` (with `error` for a failed run) and
    /// `figure.png`. The figure is skipped, with its error returned in the second slot, when it
    /// cannot be drawn (e.g. no font); the log and summary are written regardless.
    pub fn finish(
        mut self,
        error: Option<String>,
        wall_time_s: f64,
    ) -> std::io::Result<(Summary, Option<String>)> {
        self.log.flush()?;
        for w in [&mut self.events, &mut self.timing].into_iter().flatten() {
            w.flush()?;
        }
        let realtime = self.realtime.as_ref().map(|a| RealtimeSummary {
            latency: a.latency.stats(),
            lateness: a.lateness.stats(),
            busy: a.busy.stats(),
            missed_steps: a.missed,
            // In real time a command for an earlier step is one that came too late.
            late_commands: self.stale,
            controller_lost_at: a.lost_at.clone(),
            controller_back_at: a.back_at.clone(),
            stalls: a.stalls.clone(),
        });
        let summary = Summary {
            run: self.run.clone(),
            label: self.label.clone(),
            status: if error.is_none() { "ok" } else { "failed" }.into(),
            error,
            steps: self.steps,
            dt: self.dt,
            model_hash: format!("{:#018x}", self.model_hash),
            peak_abs_tau: self.peak.clone(),
            peak_abs_tau_raw: self.peak_raw.clone(),
            saturated_fraction: self
                .sat_count
                .iter()
                .map(|&c| {
                    if self.steps == 0 {
                        0.0
                    } else {
                        c as f64 / self.steps as f64
                    }
                })
                .collect(),
            task_space: self.task_space.into(),
            position_error: self.pos.stats(),
            velocity_error: self.vel.stats(),
            orientation_error: (self.m == 6).then(|| self.rot.stats()),
            angular_velocity_error: (self.m == 6).then(|| self.ang.stats()),
            task_not_held_steps: self.not_held,
            position_limit_steps: self.pos_limit.clone(),
            velocity_limit_steps: self.vel_limit.clone(),
            null_velocity_error: self.null.stats(),
            rejected: self.rejected.clone(),
            stale_commands: self.stale,
            foreign_messages: self.foreign,
            fallback_steps: self.fallback,
            realtime,
            rss_kib: [self.rss_start, rss_kib()],
            wall_time_s,
        };
        let json = serde_json::to_string_pretty(&summary).map_err(std::io::Error::other)?;
        create_file(&self.dir.join("summary.json"))?.write_all((json + "\n").as_bytes())?;
        let fig_err = if self.steps > 0 {
            figure_data_from_log(&self.dir.join("log.csv"), &self.label, &self.limits)
                .and_then(|fig| {
                    plot_run(&self.dir.join("figure.png"), &fig).map_err(|e| e.to_string())
                })
                .err()
        } else {
            Some("no step recorded".into())
        };
        let fig_err = match (&self.realtime, fig_err) {
            (Some(a), e) => {
                let hist = crate::figures::plot_latency(
                    &self.dir.join("latency.png"),
                    &format!("{}: controller latency and step lateness", self.label),
                    &[
                        ("controller latency", &a.latency),
                        ("step lateness", &a.lateness),
                    ],
                );
                e.or(hist.err().map(|e| e.to_string()))
            }
            (None, e) => e,
        };
        Ok((summary, fig_err))
    }
}

impl Recorder for RunOutputs {
    fn record(&mut self, rec: &StepRecord, write_row: bool) -> std::io::Result<()> {
        use std::fmt::Write as _;
        let (n, m, r) = (self.n, self.m, self.r);
        if self.steps == 0 {
            self.rss_start = rss_kib();
        }
        if write_row {
            let l = &mut self.line;
            l.clear();
            // f64 Display prints the shortest text that parses back to the same number.
            let _ = write!(l, "{},{}", rec.step, rec.t);
            for arr in [&rec.q, &rec.qd, &rec.tau_raw, &rec.tau_cmd, &rec.tau] {
                for x in &arr[..n] {
                    let _ = write!(l, ",{x}");
                }
            }
            for arr in [&rec.p, &rec.p_d, &rec.v, &rec.v_d] {
                for x in &arr[..m] {
                    let _ = write!(l, ",{x}");
                }
            }
            for x in rec.vnull[..r].iter().chain(&rec.vnull_d[..r]) {
                let _ = write!(l, ",{x}");
            }
            let _ = write!(
                l,
                ",{},{},{}",
                rec.saturated,
                u8::from(rec.task_not_held),
                rec.task_residual
            );
            writeln!(self.log, "{l}")?;
        }
        self.steps += 1;
        for i in 0..n {
            self.peak[i] = self.peak[i].max(rec.tau[i].abs());
            if rec.tau_raw[i].is_finite() {
                self.peak_raw[i] = self.peak_raw[i].max(rec.tau_raw[i].abs());
            }
            if rec.saturated & (1 << i) != 0 {
                self.sat_count[i] += 1;
            }
        }
        if rec.task_not_held {
            self.not_held += 1;
        }
        let lin = m.min(3);
        self.pos.add(norm(&rec.p[..lin], &rec.p_d[..lin]));
        self.vel.add(norm(&rec.v[..lin], &rec.v_d[..lin]));
        if m == 6 {
            self.rot
                .add(orientation_angle(&rec.p[3..6], &rec.p_d[3..6]));
            self.ang.add(norm(&rec.v[3..6], &rec.v_d[3..6]));
        }
        let (pos_out, vel_out) = self.model.state_limit_violations(&rec.q[..n], &rec.qd[..n]);
        for i in 0..n {
            if pos_out & (1 << i) != 0 {
                self.pos_limit[i] += 1;
            }
            if vel_out & (1 << i) != 0 {
                self.vel_limit[i] += 1;
            }
        }
        self.null.add(norm(&rec.vnull[..r], &rec.vnull_d[..r]));
        Ok(())
    }

    fn event(&mut self, event: &Event<'_>) -> std::io::Result<()> {
        let text = match event {
            Event::Rejected {
                step,
                reason,
                detail,
            } => {
                *self.rejected.entry(reason.name().into()).or_default() += 1;
                format!(
                    "step {step}: rejected command ({}): {detail}",
                    reason.name()
                )
            }
            Event::Stale { step, answered } => {
                self.stale += 1;
                format!("step {step}: skipped a command for step {answered}")
            }
            Event::Missed { step } => {
                self.realtime.get_or_insert_with(Default::default).missed += 1;
                format!("step {step}: no command within the budget")
            }
            Event::Fallback { step, policy } => {
                self.fallback += 1;
                format!("step {step}: fallback torque \"{}\"", policy.name())
            }
            Event::ControllerLost { step, detail } => {
                self.realtime
                    .get_or_insert_with(Default::default)
                    .lost_at
                    .push(*step);
                format!("step {step}: controller lost ({detail})")
            }
            Event::ControllerBack { step } => {
                self.realtime
                    .get_or_insert_with(Default::default)
                    .back_at
                    .push(*step);
                format!("step {step}: controller connected; its commands apply again")
            }
            Event::Foreign { step, detail } => {
                self.foreign += 1;
                match self.foreign.cmp(&FOREIGN_EVENTS_LOGGED) {
                    std::cmp::Ordering::Less | std::cmp::Ordering::Equal => {
                        format!("step {step}: ignored a message not from this run's controller: {detail}")
                    }
                    std::cmp::Ordering::Greater if self.foreign == FOREIGN_EVENTS_LOGGED + 1 => {
                        format!(
                            "step {step}: more than {FOREIGN_EVENTS_LOGGED} foreign messages; \
                             further ones are only counted (summary.json: foreign_messages)"
                        )
                    }
                    std::cmp::Ordering::Greater => return Ok(()),
                }
            }
            Event::CaughtUp {
                from,
                to,
                max_late_s,
            } => {
                let rt = self.realtime.get_or_insert_with(Default::default);
                rt.stalls.push([*from, *to]);
                format!(
                    "step {from}: fell behind the wall clock by up to {:.1} ms; {} overdue steps \
                     ran back to back until step {to} started on time",
                    max_late_s * 1e3,
                    to - from
                )
            }
            Event::Warning(w) => format!("warning: {w}"),
        };
        if self.events.is_none() {
            self.events = Some(self.open_side_file("events.log", None)?);
        }
        if let Some(w) = self.events.as_mut() {
            writeln!(w, "{text}")?;
        }
        Ok(())
    }

    fn timing(&mut self, t: &Timing) -> std::io::Result<()> {
        if self.timing.is_none() {
            self.timing = Some(
                self.open_side_file("timing.csv", Some("step,lateness_us,latency_us,busy_us"))?,
            );
        }
        let a = self.realtime.get_or_insert_with(Default::default);
        a.latency.add(t.latency);
        a.lateness.add(t.lateness);
        a.busy.add(t.busy);
        if let Some(w) = self.timing.as_mut() {
            writeln!(
                w,
                "{},{},{},{}",
                t.step,
                t.lateness * 1e6,
                t.latency * 1e6,
                t.busy * 1e6
            )?;
        }
        Ok(())
    }
}

/// Reads a `log.csv` back into the series of a figure (at most ~20 000 points per series, by
/// uniform decimation). `limits` are the actuator limits drawn in panel (a).
pub fn figure_data_from_log(
    path: &Path,
    title: &str,
    limits: &[Option<(f64, f64)>],
) -> Result<FigureData, String> {
    let file = File::open(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut lines = BufReader::new(file).lines();
    let header = lines
        .next()
        .ok_or("empty log")?
        .map_err(|e| e.to_string())?;
    let cols: Vec<&str> = header.split(',').collect();
    let idx = |name: &str| cols.iter().position(|c| *c == name);
    let n = (1..)
        .take_while(|i| idx(&format!("tau{i}")).is_some())
        .count();
    let r = (1..)
        .take_while(|i| idx(&format!("vnull{i}")).is_some())
        .count();
    let col = |name: String| idx(&name).ok_or(format!("{}: no column {name}", path.display()));
    let t_i = col("t".into())?;
    let tau_i: Vec<usize> = (1..=n)
        .map(|i| col(format!("tau{i}")))
        .collect::<Result<_, _>>()?;
    let m = (1..)
        .take_while(|i| idx(&format!("v{i}")).is_some())
        .count();
    let v_i: Vec<usize> = (1..=m)
        .map(|i| col(format!("v{i}")))
        .collect::<Result<_, _>>()?;
    let vd_i: Vec<usize> = (1..=m)
        .map(|i| col(format!("v_d{i}")))
        .collect::<Result<_, _>>()?;
    let vn_i: Vec<usize> = (1..=r)
        .map(|i| col(format!("vnull{i}")))
        .collect::<Result<_, _>>()?;
    let vnd_i: Vec<usize> = (1..=r)
        .map(|i| col(format!("vnull_d{i}")))
        .collect::<Result<_, _>>()?;
    let rows: Vec<Vec<f64>> = lines
        .map(|l| {
            l.map_err(|e| e.to_string()).map(|l| {
                l.split(',')
                    .map(|x| x.parse().unwrap_or(f64::NAN))
                    .collect()
            })
        })
        .collect::<Result<_, _>>()?;
    let stride = rows.len().div_ceil(20_000).max(1);
    let rows: Vec<&Vec<f64>> = rows.iter().step_by(stride).collect();
    let series = |i: usize| {
        rows.iter()
            .map(|row| row.get(i).copied().unwrap_or(f64::NAN))
            .collect::<Vec<f64>>()
    };
    Ok(FigureData {
        title: title.into(),
        t: series(t_i),
        tau: tau_i.iter().map(|&i| series(i)).collect(),
        tau_limits: (0..n).map(|i| limits.get(i).copied().flatten()).collect(),
        v: v_i.iter().map(|&i| series(i)).collect(),
        v_d: vd_i.iter().map(|&i| series(i)).collect(),
        vnull: vn_i.iter().map(|&i| series(i)).collect(),
        vnull_d: vnd_i.iter().map(|&i| series(i)).collect(),
    })
}
