//! `cosim sweep`: every run of a sweep file ([`cosim_common::formats::sweep`]), at most one
//! pair per CPU at a time, each in its own directory `OUT/runs/NAME/` with its own run id;
//! then `sweep.csv`, `sweep.md` and one figure per metric in `OUT`.
//!
//! A sweep resumes: a run whose directory holds a `summary.json` with status `ok` and a
//! `sweep-run.json` whose digest matches the run's configuration and controller is done and
//! is not run again (`--redo` runs everything). A run that fails is recorded in the table
//! with its error and the sweep goes on; the sweep then exits with an error naming how many
//! failed. Ctrl-C stops the runs in progress (their outputs flushed), starts no more, writes
//! the table of what is done, and the same command later goes on from there.

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{bail, Context};
use cosim_common::formats::config::RunConfig;
use cosim_common::formats::sweep::{
    display, parse_key, slug_name, KeyPart, PlannedRun, SweepController, SweepFile,
};
use cosim_common::wait::WaitStrategy;
use cosim_plant::out_dir;
use serde::{Deserialize, Serialize};

use crate::supervisor::{self, ControllerChoice, Mode, RunSpec, RunTransport};

/// Files `cosim sweep` writes at the top of its output directory (figures besides).
pub const SWEEP_FILES: [&str; 2] = ["sweep.csv", "sweep.md"];

/// The marker a sweep leaves in each run's directory.
pub const MARKER_FILE: &str = "sweep-run.json";

/// What `cosim sweep` is asked to do.
#[derive(Debug, Clone)]
pub struct SweepOptions {
    /// The sweep (read from a file, or made from the command line).
    pub sweep: SweepFile,
    /// Output directory.
    pub out: PathBuf,
    /// Runs at a time.
    pub parallel: usize,
    /// One process or two, and the transport.
    pub transport: RunTransport,
    /// How each pair waits (`None`: block with one CPU per pair when `parallel` > 1, else
    /// the launcher's choice).
    pub wait: Option<WaitStrategy>,
    /// Run everything again, done or not.
    pub redo: bool,
    /// No progress display.
    pub quiet: bool,
}

/// What the marker of a run says: which configuration and controller made its outputs.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
struct Marker {
    name: String,
    controller: String,
    digest: String,
}

/// How one run of the sweep went.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    /// It ran now and succeeded.
    Ran,
    /// It was done before (resumed).
    Done,
    /// It failed, with the error.
    Failed(String),
    /// It did not run (the sweep was interrupted first).
    NotRun,
}

impl Outcome {
    /// The table's `status` cell.
    pub fn status(&self) -> &'static str {
        match self {
            Outcome::Ran | Outcome::Done => "ok",
            Outcome::Failed(_) => "failed",
            Outcome::NotRun => "not run",
        }
    }
}

/// One row of the sweep's table.
#[derive(Debug, Clone)]
pub struct SweepRow {
    /// The planned run.
    pub run: PlannedRun,
    /// How it went.
    pub outcome: Outcome,
    /// Its `summary.json`, when it has one.
    pub summary: Option<serde_json::Value>,
    /// The metrics, in the sweep's order (NaN where there is none).
    pub metrics: Vec<f64>,
}

/// What a sweep did.
#[derive(Debug, Clone)]
pub struct SweepReport {
    /// Every run, in the plan's order.
    pub rows: Vec<SweepRow>,
    /// The metrics' names.
    pub metrics: Vec<String>,
    /// The Markdown table (also `sweep.md`).
    pub table: String,
    /// Runs done now, before (skipped), failed, not run.
    pub counts: [usize; 4],
    /// Wall time of the sweep, s.
    pub wall_time_s: f64,
    /// Figures that could not be drawn, and why.
    pub figure_errors: Vec<String>,
    /// Stopped by Ctrl-C or SIGTERM.
    pub interrupted: bool,
}

/// The default number of runs at a time: one pair per CPU this process may use.
pub fn default_parallel() -> usize {
    cosim_common::placement::allowed_cpus().len().max(1)
}

/// A digest of what makes a run's outputs: its configuration text and its controller.
fn digest(run: &PlannedRun, controller: &SweepController) -> String {
    let mut h = sha1_smol::Sha1::new();
    // Not the first line: it names the files as they were spelled on the command line.
    let body = run
        .config_text
        .split_once('\n')
        .map_or(run.config_text.as_str(), |(_, b)| b);
    h.update(body.as_bytes());
    h.update(b"\0");
    h.update(format!("{controller:?}").as_bytes());
    h.digest().to_string()
}

/// Whether `dir` holds a finished run of `marker` (a matching marker and an `ok` summary).
fn is_done(dir: &Path, marker: &Marker) -> Option<serde_json::Value> {
    // A run directory that is not a directory of its own (a link planted in the tree) holds
    // no finished run; running it refuses it (`out_dir::subdir`).
    if !std::fs::symlink_metadata(dir).is_ok_and(|m| m.is_dir()) {
        return None;
    }
    let m: Marker = serde_json::from_str(&read_back(&dir.join(MARKER_FILE))?).ok()?;
    if m != *marker {
        return None;
    }
    let s = read_summary(dir)?;
    (s["status"] == "ok").then_some(s)
}

/// The value at `path` (`a.b[0]`) of a summary: a number, a boolean as 0 or 1, an array as
/// its largest element (`saturated_fraction`: the most saturated joint), anything else NaN.
pub fn metric(summary: &serde_json::Value, path: &str) -> f64 {
    let Ok(parts) = parse_key(path) else {
        return f64::NAN;
    };
    let mut v = summary;
    for p in &parts {
        v = match p {
            KeyPart::Field(f) => &v[f.as_str()],
            KeyPart::Index(i) => &v[*i],
        };
    }
    scalar(v)
}

fn scalar(v: &serde_json::Value) -> f64 {
    match v {
        serde_json::Value::Number(n) => n.as_f64().unwrap_or(f64::NAN),
        serde_json::Value::Bool(b) => f64::from(u8::from(*b)),
        serde_json::Value::Array(a) => a.iter().map(scalar).fold(f64::NAN, f64::max),
        _ => f64::NAN,
    }
}

/// Checks the metrics against the summary a run of `cfg` writes: each must name a field of
/// it (an optional one such as `orientation_error` may be null for this task).
fn check_metrics(metrics: &[String], cfg: &RunConfig) -> anyhow::Result<()> {
    let model = cfg.model()?;
    let probe = cosim_plant::output::SummaryRecorder::new("probe", "probe", &model, cfg.sim.dt)
        .summary(None, 0.0, None);
    let probe = serde_json::to_value(probe)?;
    for m in metrics {
        let parts = parse_key(m).map_err(|e| anyhow::anyhow!("metric {m:?}: {e}"))?;
        let mut v = &probe;
        for p in &parts {
            v = match (p, v) {
                (KeyPart::Field(f), serde_json::Value::Object(o)) if o.contains_key(f) => &o[f],
                (KeyPart::Index(_), serde_json::Value::Array(_)) => break,
                (_, serde_json::Value::Null) => break,
                _ => {
                    let fields: Vec<&str> = probe
                        .as_object()
                        .map(|o| o.keys().map(String::as_str).collect())
                        .unwrap_or_default();
                    bail!(
                        "metric {m:?} is not a field of summary.json (its fields: {})",
                        fields.join(", ")
                    )
                }
            };
        }
    }
    Ok(())
}

/// Runs the sweep (see the module documentation).
pub fn run_sweep(opts: &SweepOptions) -> anyhow::Result<SweepReport> {
    let start = Instant::now();
    let sweep = &opts.sweep;
    let plan = sweep.plan()?;
    let metrics = sweep.metrics();
    let first = RunConfig::from_toml_str(&plan[0].config_text, Path::new("sweep run"))?;
    check_metrics(&metrics, &first)?;
    let choices = controller_choices(sweep)?;
    check_controllers(&plan, &choices, opts.transport)?;
    let out = &opts.out;
    // One sweep at a time in a directory; its table and figures are written anew each time.
    let _claim = out_dir::claim(out, &SWEEP_FILES, true)?;
    let runs_dir = out_dir::subdir(out, "runs")?;

    let (mut rows, todo) = rows_and_todo(sweep, &plan, metrics.len(), &runs_dir, opts.redo);
    let total = rows.len();
    let skipped = total - todo.len();
    let progress = Progress::new(total, skipped, opts.quiet);
    if skipped > 0 {
        progress.line(&format!(
            "cosim sweep: {skipped} of {total} runs done before, {} to run",
            todo.len()
        ));
    }
    let parallel = opts.parallel.clamp(1, todo.len().max(1));
    // One pair per CPU at a time: with more than one run at a time each pair shares one CPU,
    // blocking (docs/performance.md, "Many runs at once").
    let wait = opts.wait.or((parallel > 1).then_some(WaitStrategy::Block));
    let batch = Batch {
        plan: &plan,
        runs_dir: &runs_dir,
        choices: &choices,
        wait,
        opts,
        progress: &progress,
    };
    let results = batch.run(todo, parallel);
    progress.done();
    for (i, outcome, summary) in results {
        rows[i].outcome = outcome;
        rows[i].summary = summary;
    }
    for row in &mut rows {
        if let Some(s) = &row.summary {
            row.metrics = metrics.iter().map(|m| metric(s, m)).collect();
        }
    }
    let counts = counts(&rows);
    let interrupted = cosim_plant::STOP.load(Ordering::Relaxed);
    let wall_time_s = start.elapsed().as_secs_f64();
    let csv = table_csv(sweep, &metrics, &rows);
    let table = table_markdown(sweep, &metrics, &rows, counts, wall_time_s);
    for (name, text) in [("sweep.csv", &csv), ("sweep.md", &table)] {
        let p = out.join(name);
        out_dir::create_file(&p)
            .and_then(|mut f| f.write_all(text.as_bytes()))
            .with_context(|| format!("cannot write {}", p.display()))?;
    }
    let figure_errors = figures(sweep, &metrics, &rows, out);
    Ok(SweepReport {
        rows,
        metrics,
        table,
        counts,
        wall_time_s,
        figure_errors,
        interrupted,
    })
}

/// The sweep's controllers as the supervisor runs them: a built-in one by its name, a
/// program by its command line.
fn controller_choices(sweep: &SweepFile) -> anyhow::Result<Vec<ControllerChoice>> {
    sweep
        .controllers
        .iter()
        .map(|c| match c {
            SweepController::Builtin(name) => Ok(ControllerChoice::Builtin(
                cosim_controller::cli::parse_kind(name)
                    .with_context(|| format!("sweep {}: controllers", sweep.source.display()))?,
            )),
            SweepController::Command { name, command } => Ok(ControllerChoice::Command(
                supervisor::split_command(&format!("controller {name}: command"), command)?,
            )),
        })
        .collect()
}

/// The controllers' own checks of their parameters, for every run, before any starts; and
/// no controller program in process.
fn check_controllers(
    plan: &[PlannedRun],
    choices: &[ControllerChoice],
    transport: RunTransport,
) -> anyhow::Result<()> {
    for run in plan {
        if let ControllerChoice::Builtin(kind) = choices[run.controller] {
            let cfg = RunConfig::from_toml_str(&run.config_text, Path::new(&run.name))?;
            let model = cfg.model()?;
            kind.build(&cfg, &model)
                .with_context(|| format!("run {}: controller {}", run.name, kind.name()))?;
        }
    }
    if transport == RunTransport::InProcess
        && choices
            .iter()
            .any(|c| matches!(c, ControllerChoice::Command(_)))
    {
        bail!("a controller command runs as a process of its own: drop --transport in-process");
    }
    Ok(())
}

/// A row per planned run, those done before (and not to be redone) with their summary; and
/// the plan indices of the others with the marker each is to leave.
fn rows_and_todo(
    sweep: &SweepFile,
    plan: &[PlannedRun],
    metrics: usize,
    runs_dir: &Path,
    redo: bool,
) -> (Vec<SweepRow>, Vec<(usize, Marker)>) {
    let mut rows: Vec<SweepRow> = plan
        .iter()
        .map(|run| SweepRow {
            run: run.clone(),
            outcome: Outcome::NotRun,
            summary: None,
            metrics: vec![f64::NAN; metrics],
        })
        .collect();
    let mut todo = Vec::new();
    for (i, row) in rows.iter_mut().enumerate() {
        let marker = Marker {
            name: row.run.name.clone(),
            controller: sweep.controllers[row.run.controller].name().into(),
            digest: digest(&row.run, &sweep.controllers[row.run.controller]),
        };
        match is_done(&runs_dir.join(&row.run.name), &marker) {
            Some(s) if !redo => {
                row.outcome = Outcome::Done;
                row.summary = Some(s);
            }
            _ => todo.push((i, marker)),
        }
    }
    (rows, todo)
}

/// Runs now, done before (skipped), failed, not run.
fn counts(rows: &[SweepRow]) -> [usize; 4] {
    let mut counts = [0usize; 4];
    for row in rows {
        counts[match row.outcome {
            Outcome::Ran => 0,
            Outcome::Done => 1,
            Outcome::Failed(_) => 2,
            Outcome::NotRun => 3,
        }] += 1;
    }
    counts
}

/// What the runs of one invocation share.
struct Batch<'a> {
    plan: &'a [PlannedRun],
    runs_dir: &'a Path,
    choices: &'a [ControllerChoice],
    wait: Option<WaitStrategy>,
    opts: &'a SweepOptions,
    progress: &'a Progress,
}

/// How a run of the sweep went: its plan index, outcome and summary.
type RunResult = (usize, Outcome, Option<serde_json::Value>);

impl Batch<'_> {
    /// Runs `todo` on `parallel` threads, each taking the next run until none is left or a
    /// stop is requested; the results in the order the runs finished.
    fn run(&self, todo: Vec<(usize, Marker)>, parallel: usize) -> Vec<RunResult> {
        let queue = Mutex::new(todo.into_iter());
        let results: Mutex<Vec<RunResult>> = Mutex::new(Vec::new());
        std::thread::scope(|scope| {
            for _ in 0..parallel {
                scope.spawn(|| loop {
                    if cosim_plant::STOP.load(Ordering::Relaxed) {
                        return;
                    }
                    let Some((i, marker)) = queue.lock().map(|mut q| q.next()).ok().flatten()
                    else {
                        return;
                    };
                    let result = self.run_planned(i, &marker);
                    if let Ok(mut r) = results.lock() {
                        r.push(result);
                    }
                });
            }
        });
        results.into_inner().unwrap_or_default()
    }

    /// Runs the planned run `i` and judges how it went.
    fn run_planned(&self, i: usize, marker: &Marker) -> RunResult {
        let opts = self.opts;
        let run = &self.plan[i];
        let dir = self.runs_dir.join(&run.name);
        let t0 = Instant::now();
        let result = run_one(
            i,
            run,
            &dir,
            marker,
            &self.choices[run.controller],
            self.wait,
            opts,
        );
        let stopped = cosim_plant::STOP.load(Ordering::Relaxed);
        let (outcome, summary) = match result {
            Ok(s) => (Outcome::Ran, Some(s)),
            // A run that ended as the stop came is complete (an interrupted
            // plant records status "failed"), and a resumed sweep will skip it.
            Err(_) if stopped => match read_summary(&dir) {
                Some(s) if s["status"] == "ok" && write_marker(&dir, marker).is_ok() => {
                    (Outcome::Ran, Some(s))
                }
                s => (Outcome::NotRun, s),
            },
            Err(e) => {
                // The plant's own error (a diverged state, a refused command) says
                // more than which process exited; but a plant the launcher stopped
                // (its controller failed) says only that it was interrupted, and the
                // launcher's error leads with the controller's own failure.
                let summary = read_summary(&dir);
                let why = summary
                    .as_ref()
                    .and_then(|s| s["error"].as_str().map(str::to_string))
                    .filter(|plant| !plant.contains("interrupted"))
                    .unwrap_or_else(|| format!("{e:#}"));
                (Outcome::Failed(why), summary)
            }
        };
        self.progress
            .finished(&run.name, &outcome, t0.elapsed().as_secs_f64());
        (i, outcome, summary)
    }
}

/// Most bytes read back from a file of a run's directory (a marker, a summary).
const MAX_READ_BACK: u64 = 16 << 20;

/// A file of a run's directory as text, read back without following a link, waiting on a
/// FIFO or reading past [`MAX_READ_BACK`]; `None` for anything else.
fn read_back(path: &Path) -> Option<String> {
    cosim_common::formats::read_back_text(path, MAX_READ_BACK).ok()
}

pub(crate) fn read_summary(dir: &Path) -> Option<serde_json::Value> {
    serde_json::from_str(&read_back(&dir.join("summary.json"))?).ok()
}

/// Runs one planned run in `dir`: its configuration and marker first, then the run.
fn run_one(
    index: usize,
    run: &PlannedRun,
    dir: &Path,
    marker: &Marker,
    controller: &ControllerChoice,
    wait: Option<WaitStrategy>,
    opts: &SweepOptions,
) -> anyhow::Result<serde_json::Value> {
    // A link, file or FIFO planted at the run's place is refused, never written through.
    let parent = dir.parent().unwrap_or(Path::new("."));
    out_dir::subdir(parent, &run.name)?;
    // An earlier attempt's marker and summary go first: a run that fails before the plant
    // replaces its outputs must not leave them to answer for this one.
    for stale in [MARKER_FILE, "summary.json"] {
        match std::fs::remove_file(dir.join(stale)) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                return Err(e)
                    .with_context(|| format!("cannot remove {}", dir.join(stale).display()))
            }
            _ => {}
        }
    }
    let config = dir.join("config.toml");
    out_dir::replace_file(&config, run.config_text.as_bytes())?;
    let spec = RunSpec {
        // The plan index makes the id unique among the sweep's own concurrent runs.
        run_id: supervisor::fresh_run_id(&format!("sweep{index}")),
        config,
        controller: controller.clone(),
        out: dir.to_path_buf(),
        label: run.name.clone(),
        no_torque_limits: false,
        transport: opts.transport,
        mode: Mode::Lockstep,
        wait,
        cpus: Default::default(),
        quiet: true,
        // A run that failed or was interrupted before leaves outputs to replace.
        force: true,
    };
    supervisor::run(&spec)?;
    let summary = read_summary(dir).context("no readable summary.json")?;
    write_marker(dir, marker)?;
    Ok(summary)
}

/// Marks `dir` as the finished run of `marker`.
fn write_marker(dir: &Path, marker: &Marker) -> anyhow::Result<()> {
    out_dir::replace_file(
        &dir.join(MARKER_FILE),
        serde_json::to_string_pretty(marker)?.as_bytes(),
    )?;
    Ok(())
}

/// The table's parameter cells of a row: controller, case (if any), each axis' value.
fn parameters(sweep: &SweepFile, row: &SweepRow) -> Vec<String> {
    let mut cells = vec![sweep.controllers[row.run.controller].name().to_string()];
    if !sweep.cases.is_empty() {
        cells.push(row.run.case.clone().unwrap_or_default());
    }
    for (a, &i) in sweep.vary.iter().zip(&row.run.coords) {
        cells.push(display(&a.values[i]));
    }
    cells
}

fn header(sweep: &SweepFile, metrics: &[String]) -> Vec<String> {
    let mut h = vec!["run".to_string(), "controller".into()];
    if !sweep.cases.is_empty() {
        h.push("case".into());
    }
    h.extend(sweep.vary.iter().map(|a| a.column().to_string()));
    h.push("status".into());
    h.extend(metrics.iter().cloned());
    h.push("wall_time_s".into());
    h.push("error".into());
    h
}

fn number(x: f64) -> String {
    if x.is_finite() {
        x.to_string()
    } else {
        String::new()
    }
}

/// `sweep.csv`: one row per run, every number in full precision, empty where there is none.
pub fn table_csv(sweep: &SweepFile, metrics: &[String], rows: &[SweepRow]) -> String {
    let mut w = csv::Writer::from_writer(Vec::new());
    let _ = w.write_record(header(sweep, metrics));
    for row in rows {
        let mut rec = vec![row.run.name.clone()];
        rec.extend(parameters(sweep, row));
        rec.push(row.outcome.status().into());
        rec.extend(row.metrics.iter().map(|&m| number(m)));
        rec.push(
            row.summary
                .as_ref()
                .map(|s| number(metric(s, "wall_time_s")))
                .unwrap_or_default(),
        );
        rec.push(match &row.outcome {
            Outcome::Failed(e) => e.clone(),
            _ => String::new(),
        });
        let _ = w.write_record(rec);
    }
    String::from_utf8(w.into_inner().unwrap_or_default()).unwrap_or_default()
}

/// A number as the Markdown tables show it: four decimals in 10⁻³..10⁴, else three-digit
/// scientific, `–` for none.
pub fn short(x: f64) -> String {
    if !x.is_finite() {
        "–".into()
    } else if x == 0.0 || (1e-3..1e4).contains(&x.abs()) {
        format!("{}", (x * 1e4).round() / 1e4)
    } else {
        format!("{x:.3e}")
    }
}

/// `sweep.md`: the table, numbers to four significant places, and a line of counts.
pub fn table_markdown(
    sweep: &SweepFile,
    metrics: &[String],
    rows: &[SweepRow],
    counts: [usize; 4],
    wall_time_s: f64,
) -> String {
    let mut h = header(sweep, metrics);
    h.retain(|c| c != "run");
    let mut out = format!(
        "# Sweep {}\n\nBase configuration {}; {} runs: {} run now, {} done before, {} failed, {} not run; {:.1} s.\n\n",
        sweep.source.display(),
        sweep.config.display(),
        rows.len(),
        counts[0],
        counts[1],
        counts[2],
        counts[3],
        wall_time_s
    );
    out.push_str(&format!("| {} |\n", h.join(" | ")));
    out.push_str(&format!("|{}\n", "---|".repeat(h.len())));
    for row in rows {
        let mut cells = parameters(sweep, row);
        cells.push(row.outcome.status().into());
        cells.extend(row.metrics.iter().map(|&m| short(m)));
        cells.push(
            row.summary
                .as_ref()
                .map(|s| format!("{:.2}", metric(s, "wall_time_s")))
                .unwrap_or_else(|| "–".into()),
        );
        cells.push(match &row.outcome {
            Outcome::Failed(e) => e.replace('|', "\\|").replace('\n', " "),
            _ => String::new(),
        });
        out.push_str(&format!("| {} |\n", cells.join(" | ")));
    }
    out
}

/// The file name of a metric's figure.
pub fn figure_name(metric: &str) -> String {
    format!("{}.png", slug_name(metric))
}

/// One figure per metric (`figure_name`): the metric against each varied parameter, one
/// colour per controller; returns why each figure that could not be drawn was not.
fn figures(sweep: &SweepFile, metrics: &[String], rows: &[SweepRow], out: &Path) -> Vec<String> {
    use cosim_figures::{plot_sweep, SweepAxis, SweepFigure, SweepPoint};
    // With nothing varied but the controller (or the case), that is the axis.
    /// A row's index per axis of the figure.
    type Coords<'a> = Box<dyn Fn(&SweepRow) -> Vec<usize> + 'a>;
    let (axes, coords): (Vec<SweepAxis>, Coords) = if !sweep.vary.is_empty() {
        (
            sweep
                .vary
                .iter()
                .map(|a| SweepAxis {
                    name: a.column().into(),
                    values: a.values.iter().map(display).collect(),
                })
                .collect(),
            Box::new(|r: &SweepRow| r.run.coords.clone()),
        )
    } else if !sweep.cases.is_empty() {
        (
            vec![SweepAxis {
                name: "case".into(),
                values: sweep.cases.iter().map(|c| c.name.clone()).collect(),
            }],
            Box::new(|r: &SweepRow| {
                vec![sweep
                    .cases
                    .iter()
                    .position(|c| Some(&c.name) == r.run.case.as_ref())
                    .unwrap_or(0)]
            }),
        )
    } else {
        (
            vec![SweepAxis {
                name: "controller".into(),
                values: sweep.controllers.iter().map(|c| c.name().into()).collect(),
            }],
            Box::new(|r: &SweepRow| vec![r.run.controller]),
        )
    };
    let mut errors = Vec::new();
    for (mi, m) in metrics.iter().enumerate() {
        let fig = SweepFigure {
            title: {
                let source = sweep.source.file_name().map_or_else(
                    || sweep.source.display().to_string(),
                    |f| f.to_string_lossy().into_owned(),
                );
                // `cosim compare` (and `command line`) name no file: no "sweep" before them.
                if sweep.source.extension().is_some() {
                    format!("{m}: sweep {source}")
                } else {
                    format!("{m}: {source}")
                }
            },
            metric: m.clone(),
            axes: axes.clone(),
            points: rows
                .iter()
                .map(|r| SweepPoint {
                    group: sweep.controllers[r.run.controller].name().into(),
                    coords: coords(r),
                    value: r.metrics[mi],
                })
                .collect(),
        };
        let path = out.join(figure_name(m));
        let _ = std::fs::remove_file(&path);
        if let Err(e) = plot_sweep(&path, &fig) {
            errors.push(format!("{}: {e}", path.display()));
        }
    }
    errors
}

/// The sweep's progress on stderr: a bar where stderr is a terminal (not with `--quiet`),
/// otherwise a line per finished run.
struct Progress {
    bar: Option<indicatif::ProgressBar>,
    total: usize,
    done: Mutex<usize>,
    quiet: bool,
}

impl Progress {
    fn new(total: usize, done: usize, quiet: bool) -> Self {
        let bar = (!quiet && std::io::stderr().is_terminal()).then(|| {
            let bar = indicatif::ProgressBar::new(total as u64);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "cosim sweep {bar:30} {pos}/{len} runs, {elapsed} elapsed, about {eta} left",
                )
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            bar.set_position(done as u64);
            bar
        });
        Self {
            bar,
            total,
            done: Mutex::new(done),
            quiet,
        }
    }

    fn line(&self, text: &str) {
        match &self.bar {
            Some(b) => b.println(text),
            None if !self.quiet => eprintln!("{text}"),
            None => {}
        }
    }

    fn finished(&self, name: &str, outcome: &Outcome, seconds: f64) {
        let k = self.done.lock().map(|mut d| {
            *d += 1;
            *d
        });
        let k = k.unwrap_or(0);
        if let Some(b) = &self.bar {
            b.set_position(k as u64);
        }
        let what = match outcome {
            Outcome::Failed(e) => format!("failed: {}", e.lines().next().unwrap_or("")),
            other => other.status().to_string(),
        };
        self.line(&format!(
            "[{k}/{}] {name}: {what} ({seconds:.1} s)",
            self.total
        ));
    }

    fn done(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_metric_is_a_number_a_flag_or_the_largest_of_an_array() {
        let s = serde_json::json!({
            "velocity_error": {"rms": 0.5, "max": 2.0},
            "saturated_fraction": [0.1, 0.4, 0.0],
            "ok": true,
            "orientation_error": null
        });
        assert_eq!(metric(&s, "velocity_error.rms"), 0.5);
        assert_eq!(metric(&s, "saturated_fraction"), 0.4);
        assert_eq!(metric(&s, "saturated_fraction[2]"), 0.0);
        assert_eq!(metric(&s, "ok"), 1.0);
        assert!(metric(&s, "orientation_error.rms").is_nan());
        assert!(metric(&s, "nothing").is_nan());
    }
}
