//! `cosim paper`: the paper's three scenarios, their figures and a comparison table.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use cosim_common::config::RunConfig;
use cosim_controller::ControllerKind;
use cosim_plant::figures::plot_comparison;
use cosim_plant::output::{figure_data_from_log, Summary};

use crate::cli::{PaperArgs, Transport};
use crate::supervisor::{self, fresh_run_id, RunSpec};

/// The shipped paper configuration, used when `--config` is not given.
pub const PAPER_TOML: &str = include_str!("../../configs/paper.toml");

/// One of the paper's simulations.
#[derive(Debug, Clone, Copy)]
pub struct Scenario {
    /// Directory and row name.
    pub name: &'static str,
    /// Controller.
    pub controller: ControllerKind,
    /// Whether the actuators are unlimited.
    pub no_torque_limits: bool,
    /// Figure title.
    pub title: &'static str,
}

/// Figs. 1, 2 and 3 of the paper.
pub const SCENARIOS: [Scenario; 3] = [
    Scenario {
        name: "nolimit",
        controller: ControllerKind::Nolimit,
        no_torque_limits: true,
        title: "nolimit: no torque limit (Fig. 1)",
    },
    Scenario {
        name: "clip",
        controller: ControllerKind::Clip,
        no_torque_limits: false,
        title: "clip: joint 1 limited to ±200 N·m, no compensation (Fig. 2)",
    },
    Scenario {
        name: "reconstruct",
        controller: ControllerKind::Reconstruct,
        no_torque_limits: false,
        title: "reconstruct: torque reconstruction (Fig. 3)",
    },
];

/// What `cosim paper` produced.
#[derive(Debug, Clone)]
pub struct PaperReport {
    /// Summaries in scenario order.
    pub summaries: Vec<(Scenario, Summary)>,
    /// The comparison table (Markdown).
    pub table: String,
    /// Output directory.
    pub out: PathBuf,
    /// Wall time of the whole command, s.
    pub wall_time_s: f64,
    /// Figures that could not be drawn.
    pub figure_errors: Vec<String>,
}

/// Runs the three scenarios and writes every output under `args.out`.
pub fn run_paper(args: &PaperArgs) -> anyhow::Result<PaperReport> {
    let start = Instant::now();
    let out = &args.out;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    // Keep the exact configuration with the results.
    let text = match &args.config {
        Some(p) => {
            std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?
        }
        None => PAPER_TOML.to_string(),
    };
    let config = out.join("config.toml");
    std::fs::write(&config, &text).with_context(|| format!("cannot write {}", config.display()))?;
    let cfg = RunConfig::from_file(&config)?;
    let model = cfg.model()?;
    let mut summaries = Vec::new();
    for sc in SCENARIOS {
        let spec = RunSpec {
            run_id: fresh_run_id(&format!("paper-{}", sc.name)),
            config: config.clone(),
            controller: sc.controller,
            out: out.join(sc.name),
            label: sc.title.into(),
            no_torque_limits: sc.no_torque_limits,
            transport: args.transport,
            mode: cosim_plant::cli::Mode::Lockstep,
            wait: Default::default(),
        };
        let summary = supervisor::run(&spec).with_context(|| format!("scenario {}", sc.name))?;
        summaries.push((sc, summary));
    }
    let mut figure_errors = Vec::new();
    let limits: Vec<_> = model
        .torque_limits()
        .iter()
        .map(|l| l.map(|l| (l.lower, l.upper)))
        .collect();
    let mut figs = Vec::new();
    for sc in SCENARIOS {
        let lim = if sc.no_torque_limits {
            vec![None; limits.len()]
        } else {
            limits.clone()
        };
        match figure_data_from_log(&out.join(sc.name).join("log.csv"), sc.title, &lim) {
            Ok(f) => figs.push(f),
            Err(e) => figure_errors.push(format!("{}: {e}", sc.name)),
        }
    }
    if figs.len() == SCENARIOS.len() {
        let refs: Vec<_> = figs.iter().collect();
        if let Err(e) = plot_comparison(&out.join("comparison.png"), &refs) {
            figure_errors.push(format!("comparison.png: {e}"));
        }
    }
    let wall_time_s = start.elapsed().as_secs_f64();
    let table = table(&summaries, args.transport, wall_time_s);
    std::fs::write(out.join("summary.md"), &table)
        .with_context(|| format!("cannot write {}", out.join("summary.md").display()))?;
    Ok(PaperReport {
        summaries,
        table,
        out: out.clone(),
        wall_time_s,
        figure_errors,
    })
}

/// The comparison table in Markdown.
pub fn table(summaries: &[(Scenario, Summary)], transport: Transport, wall: f64) -> String {
    let mut s = String::new();
    s.push_str("| scenario | peak abs tau1 [N·m] | joint 1 saturated | task pos. err RMS [m] | task vel. err RMS [m/s] | task vel. err max [m/s] | null vel. err RMS [rad/s] | null vel. err max [rad/s] | wall [s] |\n");
    s.push_str("|---|---:|---:|---:|---:|---:|---:|---:|---:|\n");
    for (sc, m) in summaries {
        s.push_str(&format!(
            "| {} | {:.1} | {:.1} % | {:.3e} | {:.3e} | {:.3e} | {:.3e} | {:.3e} | {:.3} |\n",
            sc.name,
            m.peak_abs_tau.first().copied().unwrap_or(0.0),
            100.0 * m.saturated_fraction.first().copied().unwrap_or(0.0),
            m.position_error.rms,
            m.velocity_error.rms,
            m.velocity_error.max,
            m.null_velocity_error.rms,
            m.null_velocity_error.max,
            m.wall_time_s,
        ));
    }
    let t = match transport {
        Transport::Ipc => "two processes over iceoryx2",
        Transport::InProcess => "in one process",
    };
    s.push_str(&format!(
        "\n{} steps of {} s per scenario, plant and controller {t}; total wall time {wall:.2} s.\n",
        summaries.first().map_or(0, |(_, m)| m.steps),
        summaries.first().map_or(0.0, |(_, m)| m.dt)
    ));
    s
}
