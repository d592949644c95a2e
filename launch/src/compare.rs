//! `cosim compare`: several controllers on one configuration, side by side. It is a sweep
//! whose only axis is the controller ([`crate::sweep`]: the same run directories, resuming and
//! placement), plus what a comparison of torque-limit handling needs: how often each
//! controller commanded a torque outside the limits (the plant clamps it; the applied torque
//! never is), and the runs' figures side by side in `comparison.png`, as `cosim paper` draws.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use cosim_common::formats::config::RunConfig;
use cosim_common::formats::sweep::{SweepController, SweepFile};
use cosim_plant::out_dir;
use cosim_plant::output::read_log;

use crate::supervisor::RunTransport;
use crate::sweep::{run_sweep, short as cell, Outcome, SweepOptions};

/// The metrics of the comparison table (fields of `summary.json`).
pub const COMPARE_METRICS: [&str; 6] = [
    "position_error.rms",
    "position_error.max",
    "velocity_error.rms",
    "null_velocity_error.rms",
    "saturated_fraction",
    "task_not_held_steps",
];

/// The metrics of the allocation table (fields of `summary.json`, read from each run's
/// summary rather than passed to the sweep, whose figures they would crowd).
pub const ALLOCATION_METRICS: [&str; 8] = [
    "allocation.task_scale_min",
    "allocation.task_scale_mean",
    "allocation.scaled_steps",
    "allocation.applied_task_residual.max",
    "allocation.applied_null_degradation.rms",
    "allocation.iterations_max",
    "allocation.compute.median",
    "allocation.compute.p99",
];

/// The per-step allocation columns `allocation.png` shows, with their axis labels.
const ALLOCATION_TRACES: [(&str, &str); 3] = [
    ("task_scale", "task scale s"),
    ("applied_task_residual", "|J M⁻¹(τ − τ_raw)|, m/s²"),
    ("applied_null_degradation", "|Nᵀ M⁻¹(τ − τ_raw)|, rad/s²"),
];

/// What `cosim compare` is asked to do.
#[derive(Debug, Clone)]
pub struct CompareOptions {
    /// The configuration.
    pub config: PathBuf,
    /// The controllers, in the table's order.
    pub controllers: Vec<SweepController>,
    /// Output directory.
    pub out: PathBuf,
    /// Runs at a time.
    pub parallel: usize,
    /// One process or two, and the transport.
    pub transport: RunTransport,
    /// Run everything again.
    pub redo: bool,
    /// No progress display.
    pub quiet: bool,
}

/// One controller's row.
#[derive(Debug, Clone)]
pub struct CompareRow {
    /// The controller's name.
    pub controller: String,
    /// `ok`, `failed` or `not run`.
    pub status: &'static str,
    /// The metrics, in [`COMPARE_METRICS`]' order (NaN where there is none).
    pub metrics: Vec<f64>,
    /// The allocation metrics, in [`ALLOCATION_METRICS`]' order (NaN where there is none).
    pub allocation: Vec<f64>,
    /// Logged steps whose commanded torque was outside a limit (the plant clamped it).
    pub commanded_outside: Option<u64>,
    /// The run's error, if it failed.
    pub error: Option<String>,
}

/// What `cosim compare` did.
#[derive(Debug, Clone)]
pub struct CompareReport {
    /// One row per controller.
    pub rows: Vec<CompareRow>,
    /// The Markdown table (also `compare.md`).
    pub table: String,
    /// Figures that could not be drawn, and why.
    pub figure_errors: Vec<String>,
    /// Stopped by Ctrl-C or SIGTERM.
    pub interrupted: bool,
}

/// The traces of `allocation.png` from a run's log.
fn allocation_traces(log: &Path, name: &str) -> Result<cosim_figures::TraceRun, String> {
    let table = read_log(log)?;
    let mut names = vec!["t"];
    names.extend(ALLOCATION_TRACES.iter().map(|(c, _)| *c));
    let mut series = table
        .named_series(&names, cosim_plant_cli::FIGURE_POINTS)
        .map_err(|e| format!("{}: {e}", log.display()))?;
    let t = series.remove(0);
    Ok(cosim_figures::TraceRun {
        name: name.into(),
        t,
        values: series,
    })
}

/// Logged steps of `log` whose commanded torque (`tau_cmd`) is outside the limits of `cfg`'s
/// model.
fn commanded_outside(log: &Path, cfg: &RunConfig) -> Result<u64, String> {
    let model = cfg.model().map_err(|e| e.to_string())?;
    let table = read_log(log)?;
    let cols: Vec<usize> = (1..=model.dof())
        .map(|j| {
            table
                .column(&format!("tau_cmd{j}"))
                .ok_or_else(|| format!("{}: no column tau_cmd{j}", log.display()))
        })
        .collect::<Result<_, _>>()?;
    let mut tau = vec![0.0; model.dof()];
    let mut count = 0;
    for row in &table.rows {
        for (t, &c) in tau.iter_mut().zip(&cols) {
            *t = row.get(c).copied().unwrap_or(f64::NAN);
        }
        // A step without a valid command (NaN) commanded nothing.
        if tau.iter().all(|x| x.is_finite()) && model.limit_violations(&tau) != 0 {
            count += 1;
        }
    }
    Ok(count)
}

/// Runs the comparison (see the module documentation).
pub fn run_compare(opts: &CompareOptions) -> anyhow::Result<CompareReport> {
    let mut sweep = SweepFile::from_toml_str(
        &format!("config = {:?}", opts.config.display().to_string()),
        Path::new("cosim compare"),
    )?;
    sweep.controllers = opts.controllers.clone();
    sweep.metrics = Some(COMPARE_METRICS.iter().map(|s| s.to_string()).collect());
    sweep.check()?;
    let report = run_sweep(&SweepOptions {
        sweep,
        out: opts.out.clone(),
        parallel: opts.parallel,
        transport: opts.transport,
        wait: None,
        redo: opts.redo,
        quiet: opts.quiet,
    })?;
    let cfg = RunConfig::from_file(&opts.config)?;
    let model = cfg.model()?;
    let limits = cosim_plant_cli::torque_limits(&model);
    let mut rows = Vec::new();
    let mut figs = Vec::new();
    let mut traces = Vec::new();
    let mut figure_errors = report.figure_errors.clone();
    for r in &report.rows {
        let dir = opts.out.join("runs").join(&r.run.name);
        let name = opts.controllers[r.run.controller].name().to_string();
        let ok = matches!(r.outcome, Outcome::Ran | Outcome::Done);
        let log = dir.join("log.csv");
        let commanded = if ok {
            let run_cfg = RunConfig::from_file(&dir.join("config.toml"))?;
            Some(commanded_outside(&log, &run_cfg).map_err(anyhow::Error::msg)?)
        } else {
            None
        };
        if ok {
            match cosim_plant_cli::figure_data_from_log(&log, &name, &limits) {
                Ok(f) => figs.push(f),
                Err(e) => figure_errors.push(format!("{name}: {e}")),
            }
            match allocation_traces(&log, &name) {
                Ok(t) => traces.push(t),
                Err(e) => figure_errors.push(format!("allocation.png, {name}: {e}")),
            }
        }
        rows.push(CompareRow {
            controller: name,
            status: r.outcome.status(),
            metrics: r.metrics.clone(),
            allocation: if ok {
                let summary = crate::sweep::read_summary(&dir).unwrap_or_default();
                ALLOCATION_METRICS
                    .iter()
                    .map(|m| crate::sweep::metric(&summary, m))
                    .collect()
            } else {
                vec![f64::NAN; ALLOCATION_METRICS.len()]
            },
            commanded_outside: commanded,
            error: match &r.outcome {
                Outcome::Failed(e) => Some(e.clone()),
                _ => None,
            },
        });
    }
    let png = opts.out.join("comparison.png");
    let _ = std::fs::remove_file(&png);
    if !figs.is_empty() {
        let refs: Vec<_> = figs.iter().collect();
        if let Err(e) = cosim_figures::plot_comparison(&png, &refs) {
            figure_errors.push(format!("comparison.png: {e}"));
        }
    }
    let png = opts.out.join("allocation.png");
    let _ = std::fs::remove_file(&png);
    if !traces.is_empty() {
        let fig = cosim_figures::TraceFigure {
            title: format!("Torque allocation on {}", opts.config.display()),
            panels: ALLOCATION_TRACES
                .iter()
                .map(|(_, l)| l.to_string())
                .collect(),
            runs: traces,
        };
        if let Err(e) = cosim_figures::plot_traces(&png, &fig) {
            figure_errors.push(format!("allocation.png: {e}"));
        }
    }
    let table = table(&opts.config, &rows);
    let md = opts.out.join("compare.md");
    let _ = std::fs::remove_file(&md);
    out_dir::create_file(&md)
        .and_then(|mut f| f.write_all(table.as_bytes()))
        .with_context(|| format!("cannot write {}", md.display()))?;
    Ok(CompareReport {
        rows,
        table,
        figure_errors,
        interrupted: report.interrupted,
    })
}

/// `compare.md`: the tracking table and the allocation table, one row per controller each.
pub fn table(config: &Path, rows: &[CompareRow]) -> String {
    let mut out = format!(
        "# Controllers on {}\n\n\
         | controller | status | position error RMS, m | position error max, m | velocity error RMS, m/s | null velocity error RMS, rad/s | saturated fraction (most saturated joint) | steps not held | steps commanded outside the limits |\n\
         |---|---|---:|---:|---:|---:|---:|---:|---:|\n",
        config.display()
    );
    for r in rows {
        let m = |i: usize| cell(r.metrics.get(i).copied().unwrap_or(f64::NAN));
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.controller,
            r.status,
            m(0),
            m(1),
            m(2),
            m(3),
            m(4),
            m(5),
            r.commanded_outside.map_or("–".into(), |c| c.to_string())
        ));
    }
    out.push_str(
        "\nThe applied torque is always within the limits: the plant's actuators clamp what is \
         commanded outside them.\n",
    );
    out.push_str(
        "\n## Torque allocation\n\n\
         | controller | task scale s, min | s, mean | steps with s < 1 | task acceleration lost, max, m/s² | null degradation RMS, rad/s² | iterations, max | compute per cycle, median µs | p99 µs |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        let m = |i: usize| r.allocation.get(i).copied().unwrap_or(f64::NAN);
        let us = |i: usize| cell(m(i) * 1e6);
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.controller,
            cell(m(0)),
            cell(m(1)),
            cell(m(2)),
            cell(m(3)),
            cell(m(4)),
            cell(m(5)),
            us(6),
            us(7)
        ));
    }
    out.push_str(
        "\nThe task acceleration lost and the null degradation are those of the applied torque \
         against the nominal one, |J M⁻¹(τ − τ_raw)| and |Nᵀ M⁻¹(τ − τ_raw)|, computed by the \
         plant from its model. The compute time is the controller's own, as it reports it per \
         command (– when it reports none); runs of a comparison share the machine, so compare \
         medians rather than tails.\n",
    );
    for r in rows {
        if let Some(e) = &r.error {
            out.push_str(&format!(
                "\n{} failed: {}\n",
                r.controller,
                e.replace('\n', " ")
            ));
        }
    }
    out
}
