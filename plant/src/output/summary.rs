//! `summary.json`: the figures of a whole run (errors, torques, limits, rejected and stale
//! commands, fallbacks, real-time counts), accumulated by [`SummaryRecorder`] step by step and
//! event by event.
//!
//! (About 630 lines of code and 190 of tests in one file: the types here are the format of
//! `summary.json`, which sweeps and compares read back, and [`SummaryRecorder`]
//! is the one thing that fills them; its tests check the figures against values worked out by
//! hand.)

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

use cosim_common::physics::model::RobotModel;
use cosim_common::physics::target::TaskTarget;
use cosim_common::placement::Placement;
use serde::{Deserialize, Serialize};

use super::timing::{Histogram, QuantileStats, TimingHistograms};
use super::{Event, Recorder, StepRecord, Timing};
use crate::out_dir::create_file;

/// Name of the summary in a run's output directory.
pub const SUMMARY_FILE: &str = "summary.json";

/// What produced a run: cosim's version and the commit its plant was built from.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct BuildInfo {
    /// The package version (`cosim --version`).
    pub version: String,
    /// `git rev-parse HEAD` when the plant was built ("unknown" outside a git checkout;
    /// uncommitted changes are not detected).
    pub revision: String,
}

impl BuildInfo {
    /// This build's.
    pub fn current() -> Self {
        Self {
            version: env!("CARGO_PKG_VERSION").into(),
            revision: env!("COSIM_REVISION").into(),
        }
    }
}

/// What `[effects]` did to the commands of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct EffectsCounts {
    /// Commands lost.
    pub lost: u64,
    /// Commands made one step late.
    pub late: u64,
}

/// One controller that drove a run, from `from_step` until the next one's (or the end).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ControllerSpan {
    /// The name its `Hello` announced.
    pub name: Option<String>,
    /// The first step it drove.
    pub from_step: u64,
}

/// Per-run figures written to `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Run id.
    pub run: String,
    /// Label of the run (scenario or controller name; for `cosim run --controller-cmd`, the
    /// command).
    pub label: String,
    /// The cosim that ran the plant.
    #[serde(default)]
    pub cosim: BuildInfo,
    /// The configuration's `[controller]` table, which the controller was given (the plant
    /// does not read it).
    #[serde(default)]
    pub controller_params: serde_json::Value,
    /// The controllers that drove the run, in order: each one's name (as its `Hello`
    /// announced it; `null` when it sent none) and the first step it drove. One entry unless
    /// a real-time run's controller was replaced or the run was handed over.
    #[serde(default)]
    pub controllers: Vec<ControllerSpan>,
    /// Commands `[effects]` lost or made late (both 0 without it).
    #[serde(default)]
    pub effects: EffectsCounts,
    /// Where the two processes ran and how they waited for each other, as the launcher
    /// chose or was told (`cosim run --wait`, `--cpus`); `null` for an in-process run and
    /// for a plant started by hand.
    #[serde(default)]
    pub placement: Option<Placement>,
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
    /// What the task errors are measured against: `"configured task"` (the run
    /// configuration's `[task]`, as the plant computes it) or, where the plant was given no
    /// task (a recorder used on its own), `"reported target"` (the `p_d`, `v_d` of each
    /// command).
    #[serde(default)]
    pub errors_against: String,
    /// Steps whose command reported a target (`p_d`, `v_d`) other than the configured task
    /// (by more than 1e-9 in any coordinate): the log's `p_d`/`v_d` columns then show what
    /// the controller pursued, not what the run asked. 0 for the built-in laws.
    #[serde(default)]
    pub reported_target_differs_steps: u64,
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
    /// What the torque allocation did and cost (docs/allocation.md).
    #[serde(default)]
    pub allocation: AllocationSummary,
    /// Rejected commands by reason (see docs/robustness.md).
    pub rejected: BTreeMap<String, u64>,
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
    /// Root mean square over the steps with a desired motion.
    pub rms: f64,
    /// Largest error over those steps.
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

/// The torque allocation over a run: what the controller reported (task scale, iterations,
/// its compute time) and what the applied torque cost against the nominal one, from the
/// plant's model (the `applied_*` columns of `log.csv`). Steps without a valid command count
/// in none of these.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AllocationSummary {
    /// Smallest task scale s (`None`: no command reported one).
    pub task_scale_min: Option<f64>,
    /// Mean task scale over the commands that reported one.
    pub task_scale_mean: Option<f64>,
    /// Steps whose task scale was below 1.
    pub scaled_steps: u64,
    /// Mean iterations per step.
    pub iterations_mean: f64,
    /// Most iterations at one step.
    pub iterations_max: u32,
    /// |J M⁻¹ (τ − τ_raw)| of the applied torque, m/s²: the task acceleration limit handling
    /// cost.
    pub applied_task_residual: ErrorStats,
    /// |Nᵀ M⁻¹ (τ − τ_raw)| of the applied torque, rad/s².
    pub applied_null_degradation: ErrorStats,
    /// The controller's compute time per command as it reported it, s (`None`: it reported
    /// none). Not deterministic, like `wall_time_s`.
    pub compute: Option<QuantileStats>,
}

impl Default for AllocationSummary {
    fn default() -> Self {
        Self {
            task_scale_min: None,
            task_scale_mean: None,
            scaled_steps: 0,
            iterations_mean: 0.0,
            iterations_max: 0,
            applied_task_residual: ErrorStats::default(),
            applied_null_degradation: ErrorStats::default(),
            compute: None,
        }
    }
}

/// Accumulates [`AllocationSummary`].
#[derive(Debug, Default)]
struct AllocAcc {
    steps: u64,
    scale_min: Option<f64>,
    scale_sum: f64,
    scaled: u64,
    iterations_sum: u64,
    iterations_max: u32,
    task: ErrAcc,
    null: ErrAcc,
    /// Sized when the recorder is made, so that no step allocates.
    compute: Box<Histogram>,
}

impl AllocAcc {
    fn add(&mut self, rec: &StepRecord) {
        self.task.add(rec.applied_task_residual);
        self.null.add(rec.applied_null_degradation);
        // A step without a valid command, or whose controller does not report a scale, has
        // a NaN scale.
        if rec.task_scale.is_nan() {
            return;
        }
        self.steps += 1;
        let s = rec.task_scale;
        self.scale_min = Some(self.scale_min.map_or(s, |m| m.min(s)));
        self.scale_sum += s;
        self.scaled += u64::from(s < 1.0);
        self.iterations_sum += u64::from(rec.iterations);
        self.iterations_max = self.iterations_max.max(rec.iterations);
    }

    fn summary(&self) -> AllocationSummary {
        let per_step = |x: f64| {
            if self.steps == 0 {
                0.0
            } else {
                x / self.steps as f64
            }
        };
        AllocationSummary {
            task_scale_min: self.scale_min,
            task_scale_mean: (self.steps > 0).then(|| per_step(self.scale_sum)),
            scaled_steps: self.scaled,
            iterations_mean: per_step(self.iterations_sum as f64),
            iterations_max: self.iterations_max,
            applied_task_residual: self.task.stats(),
            applied_null_degradation: self.null.stats(),
            compute: (self.compute.count() > 0).then(|| self.compute.stats()),
        }
    }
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

/// Writes `summary` to `path` (a new file) as pretty-printed JSON with a final line end.
pub fn write_summary(path: &Path, summary: &Summary) -> std::io::Result<()> {
    let json = serde_json::to_string_pretty(summary).map_err(std::io::Error::other)?;
    create_file(path)?.write_all((json + "\n").as_bytes())
}

/// Counts of the real-time part of the summary.
#[derive(Debug, Default)]
struct RealtimeCounts {
    missed: u64,
    lost_at: Vec<u64>,
    back_at: Vec<u64>,
    stalls: Vec<[u64; 2]>,
}

/// Accumulates the figures of [`Summary`] from every step and event. The real-time section
/// exists once a step was timed or a real-time event (missed step, lost or returning
/// controller, stall) happened; its quantiles come from the [`TimingHistograms`] given to
/// [`SummaryRecorder::summary`].
#[derive(Debug)]
pub struct SummaryRecorder {
    run: String,
    label: String,
    controller_params: serde_json::Value,
    controllers: Vec<ControllerSpan>,
    effects: EffectsCounts,
    placement: Option<Placement>,
    model: RobotModel,
    dt: f64,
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
    rejected: BTreeMap<String, u64>,
    stale: u64,
    foreign: u64,
    fallback: u64,
    realtime: Option<RealtimeCounts>,
    allocation: AllocAcc,
    rss_start: u64,
    target: Option<TaskTarget>,
    target_differs: u64,
}

impl SummaryRecorder {
    /// Nothing recorded yet, for run `run` (shown as `label`) of `model` with period `dt` s.
    pub fn new(run: &str, label: &str, model: &RobotModel, dt: f64) -> Self {
        let n = model.dof();
        Self {
            run: run.into(),
            label: label.into(),
            controller_params: serde_json::Value::Null,
            controllers: Vec::new(),
            effects: EffectsCounts::default(),
            placement: None,
            model: model.clone(),
            dt,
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
            rejected: BTreeMap::new(),
            stale: 0,
            foreign: 0,
            fallback: 0,
            realtime: None,
            allocation: AllocAcc::default(),
            rss_start: 0,
            target: None,
            target_differs: 0,
        }
    }

    /// Measures the task errors against `target`, the run's configured task, instead of
    /// the target each command reports.
    pub fn set_task_target(&mut self, target: TaskTarget) {
        self.target = Some(target);
    }

    /// Records the `[controller]` table the run's controller was given.
    pub fn set_controller_params(&mut self, params: serde_json::Value) {
        self.controller_params = params;
    }

    /// Records where the run's processes ran and how they waited.
    pub fn set_placement(&mut self, placement: Option<Placement>) {
        self.placement = placement;
    }

    /// The summary so far, with `error` for a failed run, the run's wall-clock time and the
    /// timing histograms of a real-time run. Reads the resident memory now for its second
    /// entry.
    pub fn summary(
        &self,
        error: Option<String>,
        wall_time_s: f64,
        timing: Option<&TimingHistograms>,
    ) -> Summary {
        let m = self.model.task_dim();
        let stats = |pick: fn(&TimingHistograms) -> &super::Histogram| {
            timing.map(|t| pick(t).stats()).unwrap_or_default()
        };
        let realtime = self.realtime.as_ref().map(|a| RealtimeSummary {
            latency: stats(|t| &t.latency),
            lateness: stats(|t| &t.lateness),
            busy: stats(|t| &t.busy),
            missed_steps: a.missed,
            // In real time a command for an earlier step is one that came too late.
            late_commands: self.stale,
            controller_lost_at: a.lost_at.clone(),
            controller_back_at: a.back_at.clone(),
            stalls: a.stalls.clone(),
        });
        Summary {
            run: self.run.clone(),
            label: self.label.clone(),
            cosim: BuildInfo::current(),
            controller_params: self.controller_params.clone(),
            controllers: self.controllers.clone(),
            effects: self.effects,
            placement: self.placement.clone(),
            status: if error.is_none() { "ok" } else { "failed" }.into(),
            error,
            steps: self.steps,
            dt: self.dt,
            model_hash: format!("{:#018x}", self.model.hash()),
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
            task_space: self.model.task_space().name().into(),
            errors_against: if self.target.is_some() {
                "configured task"
            } else {
                "reported target"
            }
            .into(),
            reported_target_differs_steps: self.target_differs,
            position_error: self.pos.stats(),
            velocity_error: self.vel.stats(),
            orientation_error: (m == 6).then(|| self.rot.stats()),
            angular_velocity_error: (m == 6).then(|| self.ang.stats()),
            task_not_held_steps: self.not_held,
            position_limit_steps: self.pos_limit.clone(),
            velocity_limit_steps: self.vel_limit.clone(),
            null_velocity_error: self.null.stats(),
            allocation: self.allocation.summary(),
            rejected: self.rejected.clone(),
            stale_commands: self.stale,
            foreign_messages: self.foreign,
            fallback_steps: self.fallback,
            realtime,
            rss_kib: [self.rss_start, rss_kib()],
            wall_time_s,
        }
    }

    fn realtime(&mut self) -> &mut RealtimeCounts {
        self.realtime.get_or_insert_with(Default::default)
    }
}

impl Recorder for SummaryRecorder {
    fn record(&mut self, rec: &StepRecord, _write_row: bool) -> std::io::Result<()> {
        let (n, m, r) = (rec.n, rec.m, rec.r);
        if self.steps == 0 {
            self.rss_start = rss_kib();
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
        // The target the errors are measured against: the configured task where the plant
        // has it, so that a controller reporting a target of its own cannot shrink them.
        let (mut p_d, mut v_d) = (rec.p_d, rec.v_d);
        if let Some(target) = &self.target {
            target.at_step(rec.step, &mut p_d, &mut v_d);
            let differs = |a: &[f64], b: &[f64]| {
                a.iter()
                    .zip(b)
                    .any(|(x, y)| x.is_finite() && (x - y).abs() > 1e-9)
            };
            if differs(&rec.p_d[..m], &p_d[..m]) || differs(&rec.v_d[..m], &v_d[..m]) {
                self.target_differs += 1;
            }
        }
        self.pos.add(norm(&rec.p[..lin], &p_d[..lin]));
        self.vel.add(norm(&rec.v[..lin], &v_d[..lin]));
        if m == 6 {
            self.rot.add(orientation_angle(&rec.p[3..6], &p_d[3..6]));
            self.ang.add(norm(&rec.v[3..6], &v_d[3..6]));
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
        self.allocation.add(rec);
        Ok(())
    }

    fn controller_compute(&mut self, seconds: f64) {
        self.allocation.compute.add(seconds);
    }

    fn event(&mut self, event: &Event<'_>) -> std::io::Result<()> {
        match event {
            Event::Rejected { reason, .. } => {
                *self.rejected.entry(reason.name().into()).or_default() += 1;
            }
            Event::Stale { .. } => self.stale += 1,
            Event::Missed { .. } => self.realtime().missed += 1,
            Event::Fallback { .. } => self.fallback += 1,
            Event::ControllerLost { step, .. } => self.realtime().lost_at.push(*step),
            Event::ControllerBack { step } => self.realtime().back_at.push(*step),
            Event::HandOver { .. } => {}
            Event::CommandLost { .. } => self.effects.lost += 1,
            Event::CommandLate { .. } => self.effects.late += 1,
            Event::ControllerBound { step, name } => self.controllers.push(ControllerSpan {
                name: name.map(str::to_string),
                from_step: *step,
            }),
            Event::Foreign { .. } => self.foreign += 1,
            Event::CaughtUp { from, to, .. } => self.realtime().stalls.push([*from, *to]),
            Event::Warning(_) => {}
        }
        Ok(())
    }

    fn timing(&mut self, _timing: &Timing) -> std::io::Result<()> {
        self.realtime();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::output::test_support::{record, temp_dir};
    use crate::output::Histogram;
    use crate::Rejection;
    use cosim_common::formats::config::MissPolicy;

    /// Four steps of the paper's 3R arm with position errors of length 5, 0 and 1 and one
    /// step without a desired motion (NaN, as on a fallback step), joint 1 at its limit twice.
    fn recorded() -> SummaryRecorder {
        let model = RobotModel::paper_3r();
        let mut s = SummaryRecorder::new("run-7", "a label", &model, 1e-3);
        let mut fallback = record(3, [0.0, 0.0], [-7.0, 0.5, 0.0], 0);
        fallback.p_d[..2].fill(f64::NAN);
        fallback.tau_raw[..3].fill(f64::NAN);
        for r in [
            record(0, [3.0, 4.0], [200.0, -1.0, 2.0], 0b001),
            record(1, [0.0, 0.0], [-200.0, 3.0, -2.5], 0b001),
            record(2, [1.0, 0.0], [10.0, 0.0, 0.0], 0),
            fallback,
        ] {
            s.record(&r, true).unwrap();
        }
        s
    }

    /// A controller that holds the arm still and reports where the tip is as its target: by
    /// its own report it has no error at all.
    #[test]
    fn errors_are_measured_against_the_configured_task_not_a_target_the_controller_reports() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/paper.toml");
        let cfg = cosim_common::formats::config::RunConfig::from_file(&path).unwrap();
        let model = cfg.model().unwrap();
        let start = cfg.task.start();
        let mut held = record(0, [0.0, 0.0], [0.0; 3], 0);
        held.p[..2].copy_from_slice(&[start[0] + 0.003, start[1] + 0.004]);
        held.p_d = held.p;
        held.v_d = held.v;

        let mut fooled = SummaryRecorder::new("r", "r", &model, cfg.sim.dt);
        fooled.record(&held, true).unwrap();
        let fooled = fooled.summary(None, 0.0, None);
        assert_eq!(fooled.position_error.max, 0.0);
        assert_eq!(fooled.errors_against, "reported target");

        let mut s = SummaryRecorder::new("r", "r", &model, cfg.sim.dt);
        s.set_task_target(cfg.task_target(&model).unwrap());
        s.record(&held, true).unwrap();
        let s = s.summary(None, 0.0, None);
        // |(3, 4)| mm from x_d(0), the trajectory's start.
        assert!(
            (s.position_error.max - 0.005).abs() < 1e-12,
            "{:?}",
            s.position_error
        );
        assert_eq!(s.errors_against, "configured task");
        assert_eq!(s.reported_target_differs_steps, 1);

        // A command that reports the configured target is not counted as differing.
        let mut honest = held;
        honest.p_d[..2].copy_from_slice(&start[..2]);
        let mut s = SummaryRecorder::new("r", "r", &model, cfg.sim.dt);
        s.set_task_target(cfg.task_target(&model).unwrap());
        s.record(&honest, true).unwrap();
        assert_eq!(s.summary(None, 0.0, None).reported_target_differs_steps, 0);
    }

    #[test]
    fn summary_figures_match_values_computed_by_hand() {
        let s = recorded().summary(None, 2.5, None);
        assert_eq!((s.run.as_str(), s.label.as_str()), ("run-7", "a label"));
        assert_eq!((s.status.as_str(), s.error.clone()), ("ok", None));
        assert_eq!(s.steps, 4);
        assert_eq!(s.dt, 1e-3);
        assert_eq!(s.task_space, "planar");
        assert_eq!(s.peak_abs_tau, [200.0, 3.0, 2.5]);
        // The fallback step's NaN nominal torque is skipped.
        assert_eq!(s.peak_abs_tau_raw, [200.0, 3.0, 2.5]);
        assert_eq!(s.saturated_fraction, [0.5, 0.0, 0.0]);
        // Errors 5, 0, 1; the NaN step has no desired motion and is skipped.
        assert_eq!(s.position_error.max, 5.0);
        assert!((s.position_error.rms - (26.0f64 / 3.0).sqrt()).abs() < 1e-15);
        assert_eq!(s.velocity_error, ErrorStats { rms: 0.0, max: 0.0 });
        assert_eq!(
            s.orientation_error, None,
            "a planar task has no orientation"
        );
        assert_eq!(s.wall_time_s, 2.5);
        assert_eq!(s.realtime, None, "no step was timed");
        assert_eq!(
            s.model_hash,
            format!("{:#018x}", RobotModel::paper_3r().hash())
        );
    }

    #[test]
    fn events_are_counted_by_kind() {
        let mut s = recorded();
        for e in [
            Event::Rejected {
                step: 1,
                reason: Rejection::NonFinite,
                detail: "",
            },
            Event::Rejected {
                step: 2,
                reason: Rejection::NonFinite,
                detail: "",
            },
            Event::Rejected {
                step: 2,
                reason: Rejection::FutureStep,
                detail: "",
            },
            Event::Stale {
                step: 3,
                answered: 2,
            },
            Event::Fallback {
                step: 3,
                policy: MissPolicy::Hold,
            },
            Event::Foreign {
                step: 3,
                detail: "",
            },
            Event::Warning("not counted"),
        ] {
            s.event(&e).unwrap();
        }
        let sum = s.summary(Some("it failed".into()), 0.0, None);
        assert_eq!(sum.status, "failed");
        assert_eq!(sum.error.as_deref(), Some("it failed"));
        let rejected: Vec<(&str, u64)> =
            sum.rejected.iter().map(|(k, v)| (k.as_str(), *v)).collect();
        assert_eq!(rejected, [("future_step", 1), ("non_finite_torque", 2)]);
        assert_eq!(
            (sum.stale_commands, sum.fallback_steps, sum.foreign_messages),
            (1, 1, 1)
        );
        assert_eq!(sum.realtime, None, "none of these is a real-time event");
    }

    /// Real-time events and timed steps open the real-time section; its quantiles are the
    /// histograms' and late commands are the stale ones.
    #[test]
    fn real_time_events_and_histograms_fill_the_real_time_section() {
        let mut s = recorded();
        s.event(&Event::Missed { step: 5 }).unwrap();
        s.event(&Event::Stale {
            step: 6,
            answered: 5,
        })
        .unwrap();
        s.event(&Event::ControllerLost {
            step: 20,
            detail: "",
        })
        .unwrap();
        s.event(&Event::ControllerBack { step: 31 }).unwrap();
        s.event(&Event::CaughtUp {
            from: 40,
            to: 45,
            max_late_s: 0.02,
        })
        .unwrap();
        let mut h = TimingHistograms::default();
        for x in [1e-4, 2e-4, 3e-4] {
            h.latency.add(x);
        }
        let rt = s.summary(None, 0.0, Some(&h)).realtime.unwrap();
        assert_eq!(rt.latency, h.latency.stats());
        assert_eq!(rt.latency.count, 3);
        assert_eq!(rt.lateness, Histogram::default().stats());
        assert_eq!((rt.missed_steps, rt.late_commands), (1, 1));
        assert_eq!(rt.controller_lost_at, [20]);
        assert_eq!(rt.controller_back_at, [31]);
        assert_eq!(rt.stalls, [[40, 45]]);
    }

    #[test]
    fn the_written_summary_reads_back_equal_and_ends_with_a_line_end() {
        let dir = temp_dir("summary-file");
        let path = dir.join(SUMMARY_FILE);
        let s = recorded().summary(None, 1.25, None);
        write_summary(&path, &s).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.ends_with("}\n"), "{text}");
        assert_eq!(serde_json::from_str::<Summary>(&text).unwrap(), s);
        let again = write_summary(&path, &s).unwrap_err();
        assert!(again.to_string().contains("already exists"), "{again}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
