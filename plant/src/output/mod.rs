//! What a run leaves behind, written by [`Recorder`]s as the run goes: `log.csv` (one row per
//! logged control step, full f64 precision, [`csv_log`]), `summary.json` (error, torque and
//! timing figures, [`summary`]), `events.log` ([`events`]) and, in real time, `timing.csv`
//! with the timing histograms ([`timing`]). [`RunOutputs`] is the set a run writes, composed
//! with a [`Tee`]; a further output format is one more `Recorder` added where that tee is
//! built.
//!
//! Every file is written as the run goes and flushed when the run ends, successfully or not,
//! so a run that fails keeps every step it had recorded.

pub mod csv_log;
pub mod events;
pub mod summary;
pub mod tee;
pub mod timing;

use std::path::{Path, PathBuf};

use cosim_common::model::RobotModel;
use cosim_common::msg::{JointCommand, PlantState, MAX_DOF, MAX_TASK};

pub use csv_log::{csv_header, read_log, CsvLog, LogSeries, LogTable, LOG_FILE};
pub use events::{EventsLog, EVENTS_FILE, FOREIGN_EVENTS_LOGGED};
pub use summary::{
    rss_kib, write_summary, ErrorStats, RealtimeSummary, Summary, SummaryRecorder, SUMMARY_FILE,
};
pub use tee::Tee;
pub use timing::{Histogram, QuantileStats, TimingHistograms, TimingRecorder, TIMING_FILE};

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
        policy: cosim_common::config::MissPolicy,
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

/// Receives every step of a run, its events and (in real time) its timing. Each output of a
/// run is one implementation; [`Tee`] passes everything to several.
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
    /// Writes out whatever is still buffered. Called when the run ends, whether it succeeded
    /// or failed; a recorder dropped without it still flushes, but loses the error.
    fn flush(&mut self) -> std::io::Result<()> {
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

/// The outputs of a run in its directory: `log.csv` and `events.log` through a [`Tee`], the
/// statistics of `summary.json` and the timing (`timing.csv`, histograms), which
/// [`RunOutputs::finish`] combines into the summary.
#[derive(Debug)]
pub struct RunOutputs {
    dir: PathBuf,
    files: Tee,
    summary: SummaryRecorder,
    timing: TimingRecorder,
}

/// What [`RunOutputs::finish`] hands back: the summary it wrote and, for a real-time run, the
/// timing histograms (e.g. for a latency figure).
#[derive(Debug, Clone, PartialEq)]
pub struct RunReport {
    /// The content of `summary.json`.
    pub summary: Summary,
    /// Controller latency, step lateness and work per step; `None` when no step was timed.
    pub timing: Option<TimingHistograms>,
}

impl RunOutputs {
    /// Creates `dir` and `dir/log.csv` for a run of `model`. Every output file is created
    /// anew ([`crate::out_dir::create_file`]): a file already there is an error, so claim the
    /// directory first ([`crate::out_dir::claim`]). `events.log` and `timing.csv` appear with
    /// their first line.
    pub fn create(
        dir: &Path,
        run: &str,
        label: &str,
        model: &RobotModel,
        dt: f64,
    ) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let (n, m, r) = (model.dof(), model.task_dim(), model.redundancy());
        // Every output that needs nothing but the records goes here.
        let files = Tee::new()
            .with(CsvLog::create(&dir.join(LOG_FILE), n, m, r)?)
            .with(EventsLog::new(dir.join(EVENTS_FILE)));
        Ok(Self {
            dir: dir.to_owned(),
            files,
            summary: SummaryRecorder::new(run, label, model, dt),
            timing: TimingRecorder::new(dir.join(TIMING_FILE)),
        })
    }

    /// Output directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Flushes every file and writes `summary.json` (with `error` for a failed run).
    pub fn finish(mut self, error: Option<String>, wall_time_s: f64) -> std::io::Result<RunReport> {
        self.flush()?;
        let summary = self
            .summary
            .summary(error, wall_time_s, self.timing.histograms());
        write_summary(&self.dir.join(SUMMARY_FILE), &summary)?;
        Ok(RunReport {
            summary,
            timing: self.timing.into_histograms(),
        })
    }
}

impl Recorder for RunOutputs {
    fn record(&mut self, rec: &StepRecord, write_row: bool) -> std::io::Result<()> {
        self.files.record(rec, write_row)?;
        self.summary.record(rec, write_row)
    }

    fn event(&mut self, event: &Event<'_>) -> std::io::Result<()> {
        self.summary.event(event)?;
        self.files.event(event)
    }

    fn timing(&mut self, timing: &Timing) -> std::io::Result<()> {
        self.summary.timing(timing)?;
        self.timing.timing(timing)
    }

    /// Flushes every file, even after one of them failed; returns the first error.
    fn flush(&mut self) -> std::io::Result<()> {
        let files = self.files.flush();
        let timing = self.timing.flush();
        files.and(timing)
    }
}
