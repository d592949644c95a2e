//! What a run leaves behind, written by [`Recorder`]s as the run goes: `log.csv` (one row per
//! logged control step, full f64 precision, [`csv_log`]), `summary.json` (error, torque and
//! timing figures, [`summary`]), `events.log` ([`events`]) and, in real time, `timing.csv`
//! with the timing histograms ([`timing`]); `log.mcap` when asked ([`mcap_log`]).
//! [`RunOutputs`] is the set a run writes, composed with a [`Tee`]; a further output format is
//! one more `Recorder` ([`RunOutputs::add`]).
//!
//! Every file is written as the run goes and flushed when the run ends, successfully or not,
//! so a run that fails keeps every step it had recorded.

pub mod csv_log;
pub mod events;
pub mod mcap_log;
pub mod progress;
pub mod summary;
pub mod tee;
pub mod timing;

use std::path::{Path, PathBuf};

use cosim_common::msg::{JointCommand, PlantState, MAX_DOF, MAX_TASK};
use cosim_common::physics::model::RobotModel;

pub use csv_log::{csv_header, read_log, CsvLog, LogSeries, LogTable, LOG_FILE};
pub use events::{EventText, EventsLog, EVENTS_FILE, FOREIGN_EVENTS_LOGGED};
pub use mcap_log::{McapLog, MCAP_FILE};
pub use summary::{
    rss_kib, write_summary, ErrorStats, RealtimeSummary, Summary, SummaryRecorder, SUMMARY_FILE,
};
pub use tee::Tee;

/// Name of the model description in a run's output directory.
pub const MODEL_FILE: &str = "model.json";

/// Writes `dir/model.json`, the model the run integrates in the JSON schema of
/// [`cosim_common::formats::model_json`] (with its identity and `dt_ns`), created anew
/// ([`crate::out_dir::create_file`]), so that a controller in any language can read the robot
/// it controls and compute the identity it must send.
pub fn write_model_file(dir: &Path, model: &RobotModel, dt_ns: u64) -> std::io::Result<()> {
    use std::io::Write as _;
    let text =
        cosim_common::formats::model_json::ModelDescription::of(model, Some(dt_ns)).to_json();
    let mut f = crate::out_dir::create_file(&dir.join(MODEL_FILE))?;
    f.write_all(text.as_bytes())?;
    f.sync_data()
}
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
    /// The task scale s the controller's allocation kept (NaN without a valid command, or
    /// from a controller that does not report it).
    pub task_scale: f64,
    /// Iterations of the controller's allocation.
    pub iterations: u32,
    /// |J M⁻¹ (τ − τ_raw)| of the applied torque τ, from the plant's model, m/s² (NaN without
    /// a valid command): the task acceleration limit handling cost.
    pub applied_task_residual: f64,
    /// |Nᵀ M⁻¹ (τ − τ_raw)| of the applied torque, rad/s²: the null acceleration it changed.
    pub applied_null_degradation: f64,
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
            task_scale: 1.0,
            iterations: 0,
            applied_task_residual: 0.0,
            applied_null_degradation: 0.0,
        }
    }

    /// Fills the state and command part of step `k`.
    #[allow(clippy::too_many_arguments)]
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
        self.fill_state(k, t, state, p, v, vnull);
        self.fill_command(cmd);
    }

    /// Fills the part of step `k` that the plant knows before the command arrives: the state
    /// and the task quantities computed from it.
    pub fn fill_state(
        &mut self,
        k: u64,
        t: f64,
        state: &PlantState,
        p: [f64; MAX_TASK],
        v: [f64; MAX_TASK],
        vnull: &[f64; MAX_DOF],
    ) {
        self.step = k;
        self.t = t;
        self.q = state.q;
        self.qd = state.qd;
        self.p = p;
        self.v = v;
        self.vnull = *vnull;
    }

    /// Fills the part of the step that the command brings: the torques, the desired task
    /// quantities and the controller's flags.
    pub fn fill_command(&mut self, cmd: &JointCommand) {
        self.tau_raw = cmd.tau_raw;
        self.tau_cmd = cmd.tau;
        self.p_d = cmd.p_d;
        self.v_d = cmd.v_d;
        self.vnull_d = cmd.vnull_d;
        self.task_not_held = cmd.flags & cosim_common::msg::FLAG_TASK_NOT_HELD != 0;
        self.task_residual = cmd.task_residual;
        (self.task_scale, self.iterations) = cmd.reported_allocation().unwrap_or((f64::NAN, 0));
    }

    /// Sets what limit handling cost, from [`crate::Plant::allocation_effect`].
    pub fn set_allocation_effect(&mut self, (task, null): (f64, f64)) {
        self.applied_task_residual = task;
        self.applied_null_degradation = null;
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
        /// The step pending when it arrived.
        step: u64,
        /// The class of the rejection (summary key).
        reason: crate::Rejection,
        /// The offending value, e.g. `dof 4 (model has 3)`.
        detail: &'a str,
    },
    /// A command for an earlier step arrived (duplicate or late) and was skipped.
    Stale {
        /// The step pending when it arrived.
        step: u64,
        /// The step it answered.
        answered: u64,
    },
    /// No command arrived within the real-time budget.
    Missed {
        /// The step left without a command.
        step: u64,
    },
    /// The step was integrated with a fallback torque.
    Fallback {
        /// The step integrated with it.
        step: u64,
        /// The policy used.
        policy: cosim_common::formats::config::MissPolicy,
    },
    /// The controller counts as lost from this step on.
    ControllerLost {
        /// The first step of the loss.
        step: u64,
        /// How it was noticed.
        detail: &'a str,
    },
    /// The run is bound to a controller (at the handshake, when one rejoins in real time, at a
    /// hand-over): its commands drive the run from `step` on.
    ControllerBound {
        /// The first step it drives.
        step: u64,
        /// The name its `Hello` announced; `None` when it sent none.
        name: Option<&'a str>,
    },
    /// `[effects]` lost the command answering state `step` (it is never applied).
    CommandLost {
        /// The step at which it arrived.
        step: u64,
    },
    /// `[effects]` made the command answering state `step` one step late.
    CommandLate {
        /// The step it answers.
        step: u64,
    },
    /// The run ended for the controller driving it (`[[handover]]`); the next one is invited.
    HandOver {
        /// The first step the next controller drives.
        step: u64,
    },
    /// A controller (re)connected; its commands are applied from this step on.
    ControllerBack {
        /// The first step whose command applies again.
        step: u64,
    },
    /// A message that is not from the run's controller (another run token or controller
    /// token: a stale, duplicated, replayed or forged message) was ignored while waiting.
    Foreign {
        /// The step pending when it arrived.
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
    /// The step timed.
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
    /// The controller's compute time for the step just recorded, as its command reported it,
    /// s (called only for commands that report one; not deterministic, so not part of
    /// [`StepRecord`]).
    fn controller_compute(&mut self, _seconds: f64) {}
    /// The plant has waited [`cosim_common::transport::WAIT_NOTICE_AFTER`] for a controller
    /// to drive the run from step `step` and goes on waiting (not an event of the run: nothing
    /// is logged).
    fn waiting_for_controller(&mut self, _step: u64) {}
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
    progress: Option<progress::Progress>,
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
            progress: None,
        })
    }

    /// Adds a further output, fed every step and event after those already there and
    /// flushed with them.
    pub fn add(&mut self, recorder: impl Recorder + Send + 'static) {
        self.files = std::mem::take(&mut self.files).with(recorder);
    }

    /// Shows the run's progress and what it waits for on stderr ([`progress::Progress`]).
    pub fn set_progress(&mut self, progress: progress::Progress) {
        self.progress = Some(progress);
    }

    /// Measures `summary.json`'s task errors against the run's configured task
    /// ([`SummaryRecorder::set_task_target`]).
    pub fn set_task_target(&mut self, target: cosim_common::physics::target::TaskTarget) {
        self.summary.set_task_target(target);
    }

    /// Records in `summary.json` the `[controller]` table the run's controller was given.
    pub fn set_controller_params(&mut self, params: serde_json::Value) {
        self.summary.set_controller_params(params);
    }

    /// Records in `summary.json` where the run's processes ran and how they waited.
    pub fn set_placement(&mut self, placement: Option<cosim_common::placement::Placement>) {
        self.summary.set_placement(placement);
    }

    /// The directory the outputs are written to.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Flushes every file and writes `summary.json` (with `error` for a failed run).
    pub fn finish(mut self, error: Option<String>, wall_time_s: f64) -> std::io::Result<RunReport> {
        // A file that cannot be finished (a full disk) does not cost the summary: it is
        // written all the same, with that error, and the error is returned after it.
        let flushed = self.flush();
        let error = match (&flushed, error) {
            (Ok(()), error) => error,
            (Err(e), None) => Some(format!("the outputs could not be finished: {e}")),
            (Err(e), Some(error)) if error.contains(&e.to_string()) => Some(error),
            (Err(e), Some(error)) => Some(format!(
                "{error}; and the outputs could not be finished: {e}"
            )),
        };
        let summary = self
            .summary
            .summary(error, wall_time_s, self.timing.histograms());
        let written = write_summary(&self.dir.join(SUMMARY_FILE), &summary);
        flushed?;
        written?;
        Ok(RunReport {
            summary,
            timing: self.timing.into_histograms(),
        })
    }
}

impl Recorder for RunOutputs {
    fn record(&mut self, rec: &StepRecord, write_row: bool) -> std::io::Result<()> {
        self.files.record(rec, write_row)?;
        if let Some(p) = &mut self.progress {
            p.record(rec, write_row)?;
        }
        self.summary.record(rec, write_row)
    }

    fn event(&mut self, event: &Event<'_>) -> std::io::Result<()> {
        self.summary.event(event)?;
        self.files.event(event)
    }

    fn waiting_for_controller(&mut self, step: u64) {
        if let Some(p) = &mut self.progress {
            p.waiting_for_controller(step);
        }
    }

    fn timing(&mut self, timing: &Timing) -> std::io::Result<()> {
        self.summary.timing(timing)?;
        self.timing.timing(timing)
    }

    fn controller_compute(&mut self, seconds: f64) {
        self.summary.controller_compute(seconds);
    }

    /// Flushes every file, even after one of them failed; returns the first error.
    fn flush(&mut self) -> std::io::Result<()> {
        let files = self.files.flush();
        let timing = self.timing.flush();
        if let Some(p) = &mut self.progress {
            let _ = p.flush();
        }
        files.and(timing)
    }
}

/// Helpers of the recorder tests: fresh directories and records with chosen values.
#[cfg(test)]
pub(crate) mod test_support {
    use std::path::PathBuf;

    use super::StepRecord;

    /// A fresh, empty directory under the system temp dir, unique to this process and `name`.
    pub fn temp_dir(name: &str) -> PathBuf {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        let dir = std::env::temp_dir().join(format!(
            "cosim-output-{}-{nanos}-{name}",
            std::process::id()
        ));
        std::fs::create_dir_all(&dir).expect("create temp dir");
        dir
    }

    /// A record of step `k` of the paper's 3R arm (n = 3, m = 2, r = 1) with task position
    /// error `dp` (p − p_d), applied torque `tau` and the at-limit mask `saturated`.
    pub fn record(k: u64, dp: [f64; 2], tau: [f64; 3], saturated: u32) -> StepRecord {
        let mut r = StepRecord::new(3, 2, 1);
        r.step = k;
        r.t = k as f64 * 1e-3;
        r.p[..2].copy_from_slice(&[0.5 + dp[0], 0.25 + dp[1]]);
        r.p_d[..2].copy_from_slice(&[0.5, 0.25]);
        r.tau[..3].copy_from_slice(&tau);
        r.tau_raw[..3].copy_from_slice(&tau);
        r.tau_cmd[..3].copy_from_slice(&tau);
        r.saturated = saturated;
        r
    }
}

#[cfg(test)]
mod tests {
    use super::test_support::{record, temp_dir};
    use super::*;
    use crate::Rejection;

    /// A run that fails still leaves every file it wrote flushed, and a summary that says it
    /// failed and why.
    #[test]
    fn a_failing_run_still_leaves_flushed_files_and_a_failed_summary() {
        let dir = temp_dir("failing");
        let model = RobotModel::paper_3r();
        let mut out = RunOutputs::create(&dir, "r1", "label", &model, 1e-3).unwrap();
        for k in 0..3 {
            out.record(&record(k, [0.0, 0.0], [1.0, 2.0, 3.0], 0), true)
                .unwrap();
        }
        out.event(&Event::Warning("something odd")).unwrap();
        out.timing(&Timing {
            step: 2,
            lateness: 0.0,
            latency: 1e-4,
            busy: 2e-4,
        })
        .unwrap();
        let report = out.finish(Some("run r1: it broke".into()), 0.5).unwrap();

        let log = std::fs::read_to_string(dir.join(LOG_FILE)).unwrap();
        assert_eq!(log.lines().count(), 1 + 3, "header and three rows:\n{log}");
        let events = std::fs::read_to_string(dir.join(EVENTS_FILE)).unwrap();
        assert_eq!(events, "warning: something odd\n");
        let timing = std::fs::read_to_string(dir.join(TIMING_FILE)).unwrap();
        assert_eq!(timing.lines().count(), 2, "{timing}");
        let written: Summary =
            serde_json::from_str(&std::fs::read_to_string(dir.join(SUMMARY_FILE)).unwrap())
                .unwrap();
        assert_eq!(written, report.summary);
        assert_eq!(written.status, "failed");
        assert_eq!(written.error.as_deref(), Some("run r1: it broke"));
        assert_eq!(written.steps, 3);
        assert_eq!(written.realtime.map(|r| r.latency.count), Some(1));
        assert_eq!(report.timing.map(|t| t.busy.count()), Some(1));
        std::fs::remove_dir_all(&dir).ok();
    }

    /// An output that cannot be finished (its disk full, say): the summary is written all
    /// the same, naming that error, and `finish` still reports it.
    #[test]
    fn a_file_that_cannot_be_finished_still_leaves_a_summary_naming_it() {
        struct Full;
        impl Recorder for Full {
            fn record(&mut self, _rec: &StepRecord, _write_row: bool) -> std::io::Result<()> {
                Ok(())
            }
            fn flush(&mut self) -> std::io::Result<()> {
                Err(std::io::Error::other("log.mcap: no more room on its disk"))
            }
        }
        let dir = temp_dir("unfinished");
        let model = RobotModel::paper_3r();
        let mut out = RunOutputs::create(&dir, "r1", "label", &model, 1e-3).unwrap();
        out.add(Full);
        out.record(&record(0, [0.0, 0.0], [1.0, 2.0, 3.0], 0), true)
            .unwrap();
        let Err(e) = out.finish(None, 0.5) else {
            panic!("the flush error is reported");
        };
        assert!(e.to_string().contains("no more room"), "{e}");
        let written: Summary =
            serde_json::from_str(&std::fs::read_to_string(dir.join(SUMMARY_FILE)).unwrap())
                .unwrap();
        assert_eq!(written.status, "failed");
        assert!(
            written.error.as_deref().unwrap().contains("no more room"),
            "{:?}",
            written.error
        );
        assert_eq!(written.steps, 1);
        std::fs::remove_dir_all(&dir).ok();
    }

    /// Outputs dropped without `finish` (a panic, an early return) still hold every row.
    #[test]
    fn outputs_dropped_without_finishing_keep_their_rows() {
        let dir = temp_dir("dropped");
        let model = RobotModel::paper_3r();
        let mut out = RunOutputs::create(&dir, "r2", "r2", &model, 1e-3).unwrap();
        for k in 0..5 {
            out.record(&record(k, [0.0, 0.0], [0.0; 3], 0), k % 2 == 0)
                .unwrap();
        }
        drop(out);
        let log = std::fs::read_to_string(dir.join(LOG_FILE)).unwrap();
        let steps: Vec<&str> = log.lines().skip(1).map(|l| &l[..1]).collect();
        assert_eq!(steps, ["0", "2", "4"], "only the rows asked for:\n{log}");
        assert!(
            !dir.join(SUMMARY_FILE).exists(),
            "no summary without finish"
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    /// Keeps what it is given and can be told to fail its flush.
    struct Probe {
        steps: Vec<u64>,
        events: usize,
        flushed: bool,
        fail_flush: bool,
    }

    impl Recorder for std::sync::Arc<std::sync::Mutex<Probe>> {
        fn record(&mut self, rec: &StepRecord, _write_row: bool) -> std::io::Result<()> {
            self.lock().unwrap().steps.push(rec.step);
            Ok(())
        }
        fn event(&mut self, _event: &Event<'_>) -> std::io::Result<()> {
            self.lock().unwrap().events += 1;
            Ok(())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            let mut p = self.lock().unwrap();
            p.flushed = true;
            if p.fail_flush {
                Err(std::io::Error::other("disk full"))
            } else {
                Ok(())
            }
        }
    }

    /// A tee gives every step and event to each recorder, and flushes all of them even when
    /// the first fails, returning that failure.
    #[test]
    fn a_tee_feeds_every_recorder_and_flushes_all_even_after_a_failure() {
        let probe = |fail_flush| {
            std::sync::Arc::new(std::sync::Mutex::new(Probe {
                steps: Vec::new(),
                events: 0,
                flushed: false,
                fail_flush,
            }))
        };
        let (a, b) = (probe(true), probe(false));
        let mut tee = Tee::new().with(a.clone()).with(b.clone());
        assert_eq!(tee.len(), 2);
        for k in [4, 5] {
            tee.record(&record(k, [0.0, 0.0], [0.0; 3], 0), true)
                .unwrap();
        }
        tee.event(&Event::Missed { step: 5 }).unwrap();
        let err = tee.flush().unwrap_err();
        assert_eq!(err.to_string(), "disk full");
        for p in [&a, &b] {
            let p = p.lock().unwrap();
            assert_eq!(p.steps, [4, 5]);
            assert_eq!(p.events, 1);
            assert!(p.flushed);
        }
        assert!(Tee::new().is_empty());
    }

    /// The events of a run reach the summary's counts through `RunOutputs` as well as
    /// `events.log`.
    #[test]
    fn events_are_counted_in_the_summary_and_written_to_the_log() {
        let dir = temp_dir("events-both");
        let model = RobotModel::paper_3r();
        let mut out = RunOutputs::create(&dir, "r3", "r3", &model, 1e-3).unwrap();
        out.event(&Event::Rejected {
            step: 1,
            reason: Rejection::WrongDof,
            detail: "dof 4 (model has 3)",
        })
        .unwrap();
        out.event(&Event::Stale {
            step: 2,
            answered: 1,
        })
        .unwrap();
        let report = out.finish(None, 0.0).unwrap();
        assert_eq!(report.summary.rejected.get("wrong_dof"), Some(&1));
        assert_eq!(report.summary.stale_commands, 1);
        assert_eq!(report.summary.status, "ok");
        assert!(report.timing.is_none() && report.summary.realtime.is_none());
        let events = std::fs::read_to_string(dir.join(EVENTS_FILE)).unwrap();
        assert_eq!(events.lines().count(), 2, "{events}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
