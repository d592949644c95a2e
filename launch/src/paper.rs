//! `cosim paper`: the paper's three scenarios, their figures and a comparison table.

use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use cosim_common::formats::config::RunConfig;
use cosim_controller::ControllerKind;
use cosim_figures::plot_comparison;
use cosim_plant::out_dir;
use cosim_plant::output::Summary;
use cosim_plant_cli::figure_data_from_log;

use crate::supervisor::{self, fresh_run_id, ControllerChoice, Mode, RunSpec, RunTransport};

/// Files `cosim paper` writes at the top of its output directory.
pub const PAPER_FILES: [&str; 3] = ["config.toml", "summary.md", "comparison.png"];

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
    /// Figure title; `{limits}` stands for the configuration's torque limits (see
    /// [`limits_phrase`]).
    pub title: &'static str,
}

/// Figs. 1, 2 and 3 of the paper.
pub const SCENARIOS: [Scenario; 3] = [
    Scenario {
        name: "nolimit",
        controller: ControllerKind::Clip,
        no_torque_limits: true,
        title: "nolimit: no torque limit (Fig. 1)",
    },
    Scenario {
        name: "clip",
        controller: ControllerKind::Clip,
        no_torque_limits: false,
        title: "clip: {limits}, no compensation (Fig. 2)",
    },
    Scenario {
        name: "reconstruct",
        controller: ControllerKind::Reconstruct,
        no_torque_limits: false,
        title: "reconstruct: torque reconstruction (Fig. 3)",
    },
];

/// What `cosim paper` is asked to do.
#[derive(Debug, Clone)]
pub struct PaperOptions {
    /// Output directory.
    pub out: PathBuf,
    /// Configuration to use instead of [`PAPER_TOML`].
    pub config: Option<PathBuf>,
    /// Transport of the runs.
    pub transport: RunTransport,
    /// A controller program of the user's, run as a fourth scenario `own` under the
    /// configuration's torque limits beside the paper's three (see `cosim run
    /// --controller-cmd`).
    pub controller_cmd: Option<Vec<String>>,
    /// Also write each scenario's `arm.gif` (`output.animation = true`).
    pub animate: bool,
    /// Replace the outputs of an earlier `cosim paper` in `out` (refused otherwise).
    pub force: bool,
    /// `--set KEY=VALUE` settings applied to the configuration.
    pub settings: Vec<String>,
}

/// What `cosim paper` produced.
#[derive(Debug, Clone)]
pub struct PaperReport {
    /// Summaries in scenario order (the paper's three, then `own` if asked).
    pub summaries: Vec<(Run, Summary)>,
    /// The comparison table (Markdown).
    pub table: String,
    /// Output directory.
    pub out: PathBuf,
    /// Wall time of the whole command, s.
    pub wall_time_s: f64,
    /// Figures that could not be drawn.
    pub figure_errors: Vec<String>,
}

/// One run of `cosim paper`: a scenario of the paper, or the user's own controller.
#[derive(Debug, Clone)]
pub struct Run {
    /// Directory and row name.
    pub name: String,
    /// Controller.
    pub controller: ControllerChoice,
    /// Whether the actuators are unlimited.
    pub no_torque_limits: bool,
    /// Figure title, with `{limits}` as in [`Scenario::title`].
    pub title: String,
}

/// The runs of `cosim paper`: [`SCENARIOS`], then `own` for a controller command.
pub fn runs(controller_cmd: Option<&[String]>) -> Vec<Run> {
    let mut runs: Vec<Run> = SCENARIOS
        .iter()
        .map(|sc| Run {
            name: sc.name.into(),
            controller: sc.controller.into(),
            no_torque_limits: sc.no_torque_limits,
            title: sc.title.into(),
        })
        .collect();
    if let Some(argv) = controller_cmd {
        runs.push(Run {
            name: "own".into(),
            controller: ControllerChoice::Command(argv.to_vec()),
            no_torque_limits: false,
            // The program by its file name: a full path would not fit a figure's title.
            title: {
                let program = argv.first().map(|p| {
                    std::path::Path::new(p)
                        .file_name()
                        .map_or(p.clone(), |f| f.to_string_lossy().into_owned())
                });
                let rest = argv.iter().skip(1).cloned();
                let shown: Vec<String> = program.into_iter().chain(rest).collect();
                format!("own: {} under {{limits}}", shown.join(" "))
            },
        });
    }
    runs
}

/// Runs the three scenarios (and the user's controller, if asked) and writes every output
/// under `args.out`.
pub fn run_paper(args: &PaperOptions) -> anyhow::Result<PaperReport> {
    let runs = runs(args.controller_cmd.as_deref());
    let start = Instant::now();
    let out = &args.out;
    // Keep the exact configuration with the results.
    let text = match &args.config {
        Some(p) => cosim_common::formats::read_text_file(
            p,
            cosim_common::formats::config::MAX_CONFIG_BYTES,
        )
        .with_context(|| format!("cannot read {}", p.display()))?,
        None => PAPER_TOML.to_string(),
    };
    let config = out.join("config.toml");
    // A URDF path in the configuration is relative to the file it was written in: check the
    // configuration where it is, and keep it resolved (absolute URDF path) with the results.
    // With --animate the copy also sets output.animation. Either way it is written back as
    // TOML, with a first line that says why.
    let source = args
        .config
        .clone()
        .unwrap_or_else(|| PathBuf::from("configs/paper.toml"));
    // `--set` keys first, as if the file had said them.
    let text = if args.settings.is_empty() {
        text
    } else {
        cosim_common::formats::sweep::apply_settings(&text, &source, &args.settings)
            .map_err(anyhow::Error::msg)?
    };
    let mut cfg = RunConfig::from_toml_str(&text, &source)?;
    let mut changes = Vec::new();
    let set = args.settings.join(", ");
    if !args.settings.is_empty() {
        changes.push(set.as_str());
    }
    if args.config.is_some() && cfg.robot.urdf.is_some() {
        changes.push("its URDF path resolved");
    }
    if args.animate {
        cfg.output.animation = true;
        changes.push("output.animation = true");
    }
    let text = if changes.is_empty() {
        text
    } else {
        let written = toml::to_string(&cfg)
            .with_context(|| format!("cannot write {} back as TOML", source.display()))?;
        format!(
            "# {} with {}, as used by `cosim paper`.\n{written}",
            source.display(),
            changes.join(" and ")
        )
    };
    // Every output directory is checked before the first run starts, so that a refusal
    // (earlier outputs without --force, another live run) leaves nothing half done.
    let _claim = out_dir::claim(out, &PAPER_FILES, args.force)?;
    for sc in &runs {
        // A link planted at a scenario's place is refused, never written through.
        out_dir::check(
            &out_dir::subdir(out, &sc.name)?,
            &out_dir::RUN_FILES,
            args.force,
        )?;
    }
    out_dir::create_file(&config)
        .and_then(|mut f| f.write_all(text.as_bytes()))
        .with_context(|| format!("cannot write {}", config.display()))?;
    let cfg = RunConfig::from_file(&config)?;
    let model = cfg.model()?;
    let limits_text = limits_phrase(&model);
    let title = |sc: &Run| sc.title.replace("{limits}", &limits_text);
    let mut summaries = Vec::new();
    for sc in runs {
        let spec = RunSpec {
            run_id: fresh_run_id(&format!("paper-{}", sc.name)),
            config: config.clone(),
            controller: sc.controller.clone(),
            out: out.join(&sc.name),
            label: title(&sc),
            no_torque_limits: sc.no_torque_limits,
            transport: args.transport,
            mode: Mode::Lockstep,
            wait: None,
            cpus: Default::default(),
            quiet: false,
            force: args.force,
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
    for (sc, _) in &summaries {
        let lim = if sc.no_torque_limits {
            vec![None; limits.len()]
        } else {
            limits.clone()
        };
        match figure_data_from_log(&out.join(&sc.name).join("log.csv"), &title(sc), &lim) {
            Ok(f) => figs.push(f),
            Err(e) => figure_errors.push(format!("{}: {e}", sc.name)),
        }
    }
    if figs.len() == summaries.len() {
        let refs: Vec<_> = figs.iter().collect();
        if let Err(e) = plot_comparison(&out.join("comparison.png"), &refs) {
            figure_errors.push(format!("comparison.png: {e}"));
        }
    }
    let wall_time_s = start.elapsed().as_secs_f64();
    let table = table(
        &summaries,
        reported_joint(&model, &summaries),
        args.transport,
        wall_time_s,
    );
    out_dir::create_file(&out.join("summary.md"))
        .and_then(|mut f| f.write_all(table.as_bytes()))
        .with_context(|| format!("cannot write {}", out.join("summary.md").display()))?;
    Ok(PaperReport {
        summaries,
        table,
        out: out.clone(),
        wall_time_s,
        figure_errors,
    })
}

/// "joint 1 limited to ±200 N·m" when one joint has a (symmetric) torque limit, otherwise
/// "joints 2, 5 limited" or "actuator torque limits" for many.
pub fn limits_phrase(model: &cosim_common::physics::model::RobotModel) -> String {
    let limited: Vec<(usize, cosim_common::physics::model::TorqueLimit)> = model
        .torque_limits()
        .iter()
        .enumerate()
        .filter_map(|(i, l)| l.map(|l| (i + 1, l)))
        .collect();
    match limited.as_slice() {
        [] => "no torque limit".into(),
        [(j, l)] if l.lower == -l.upper => format!("joint {j} limited to ±{} N·m", l.upper),
        [(j, l)] => format!("joint {j} limited to [{}, {}] N·m", l.lower, l.upper),
        many if many.len() <= 3 => format!(
            "joints {} limited",
            many.iter()
                .map(|(j, _)| j.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
        _ => "actuator torque limits".into(),
    }
}

/// The joint the table reports (0-based): the one that is at its limit most often in the
/// limited scenarios, or the first limited joint, or joint 1.
pub fn reported_joint(
    model: &cosim_common::physics::model::RobotModel,
    summaries: &[(Run, Summary)],
) -> usize {
    let n = model.dof();
    let mut best = (0, 0.0);
    for (_, m) in summaries.iter().filter(|(sc, _)| !sc.no_torque_limits) {
        for j in 0..n {
            let f = m.saturated_fraction.get(j).copied().unwrap_or(0.0);
            if f > best.1 {
                best = (j, f);
            }
        }
    }
    if best.1 > 0.0 {
        best.0
    } else {
        model
            .torque_limits()
            .iter()
            .position(Option::is_some)
            .unwrap_or(0)
    }
}

/// The comparison table in Markdown, reporting the peak torque and saturation of joint
/// `joint` (0-based).
pub fn table(
    summaries: &[(Run, Summary)],
    joint: usize,
    transport: RunTransport,
    wall: f64,
) -> String {
    let mut s = String::new();
    let j = joint + 1;
    s.push_str(&format!("| scenario | peak abs tau{j} [N·m] | joint {j} saturated | task pos. err RMS [m] | task vel. err RMS [m/s] | task vel. err max [m/s] | null vel. err RMS [rad/s] | null vel. err max [rad/s] | wall [s] |\n"));
    s.push_str("|---|---:|---:|---:|---:|---:|---:|---:|---:|\n");
    for (sc, m) in summaries {
        s.push_str(&format!(
            "| {} | {:.1} | {:.1} % | {:.3e} | {:.3e} | {:.3e} | {:.3e} | {:.3e} | {:.3} |\n",
            sc.name,
            m.peak_abs_tau.get(joint).copied().unwrap_or(0.0),
            100.0 * m.saturated_fraction.get(joint).copied().unwrap_or(0.0),
            m.position_error.rms,
            m.velocity_error.rms,
            m.velocity_error.max,
            m.null_velocity_error.rms,
            m.null_velocity_error.max,
            m.wall_time_s,
        ));
    }
    let t = match transport {
        RunTransport::Processes(kind) => format!("two processes over {kind}"),
        RunTransport::InProcess => "in one process".to_string(),
    };
    s.push_str(&format!(
        "\n{} steps of {} s per scenario, plant and controller {t}; total wall time {wall:.2} s.\n",
        summaries.first().map_or(0, |(_, m)| m.steps),
        summaries.first().map_or(0.0, |(_, m)| m.dt)
    ));
    s
}
