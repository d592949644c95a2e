//! Command line of the controller process (`cosim-controller`, also `cosim controller`).

use std::path::PathBuf;

use anyhow::{bail, Context};
use cosim_common::formats::config::RunConfig;
use cosim_common::transport::args::TransportArgs;
use cosim_common::transport::open_controller_link;
use cosim_common::wait::WaitStrategy;

use cosim_common::physics::model::RobotModel;

use crate::runtime::{run_noting, ControllerRuntime, Timeouts};
use crate::{ControlError, Controller, ControllerKind};

/// The flags of every controller process, built-in ([`ControllerArgs`]) or a user's own
/// ([`serve`]). `cosim run --controller-cmd` appends them to the command it starts.
#[derive(Debug, Clone, clap::Args)]
pub struct ProcessArgs {
    /// Run id shared with the plant (letters, digits, '-' and '_'; at most 64; required).
    #[arg(long = "run", visible_alias = "run-id", value_name = "ID")]
    pub run: Option<String>,
    /// Run configuration (TOML), the same file the plant uses (required).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Remove every actuator torque limit from the configuration (must match the plant).
    #[arg(long)]
    pub no_torque_limits: bool,
    /// How the controller waits for each state: spin, hybrid (spin, then block) or block.
    #[arg(long, value_name = "STRATEGY", default_value_t)]
    pub wait: WaitStrategy,
    /// The transport to the plant, and for Zenoh where it is.
    #[command(flatten)]
    pub link: TransportArgs,
}

/// Arguments of the built-in controller process (`cosim-controller`, `cosim controller`).
#[derive(Debug, Clone, clap::Args)]
pub struct ControllerArgs {
    /// The flags of every controller process.
    #[command(flatten)]
    pub process: ProcessArgs,
    /// Controller to run (see --list).
    #[arg(long, value_name = "NAME", default_value = "reconstruct", help = controller_help())]
    pub controller: String,
    /// List the built-in controllers and exit.
    #[arg(long)]
    pub list: bool,
}

/// The built-in controllers, one per line: name and description.
pub fn list_text() -> String {
    ControllerKind::ALL
        .iter()
        .map(|k| format!("{:<22} {}\n", k.name(), k.describe()))
        .collect()
}

/// Help text of a `--controller` option: the built-in names, from [`ControllerKind::ALL`].
pub fn controller_help() -> String {
    format!(
        "Controller to run: {} (see --list)",
        ControllerKind::names()
    )
}

/// Parses a controller name, with the list of valid names in the error (and the replacement
/// of a name that is gone).
pub fn parse_kind(name: &str) -> anyhow::Result<ControllerKind> {
    match ControllerKind::from_name(name) {
        Some(k) => Ok(k),
        None => match ControllerKind::replacement_hint(name) {
            Some(hint) => bail!("unknown controller {name:?}: {hint}"),
            None => bail!(
                "unknown controller {name:?}; available: {}",
                ControllerKind::names()
            ),
        },
    }
}

/// Runs the controller process: connects to the plant of run `--run` over `--transport` and answers
/// its states until the plant ends the run.
/// Returns the number of steps answered (0 for `--list`).
pub fn main_with(args: &ControllerArgs) -> anyhow::Result<u64> {
    if args.list {
        print!("{}", list_text());
        return Ok(0);
    }
    let kind = parse_kind(&args.controller)?;
    run_process(&args.process, |cfg, model| kind.build(cfg, model))
}

/// The controller process around the controller `build` makes from the run's configuration
/// and model: reads the configuration, opens the link, answers the plant until it ends the
/// run. A stop signal ends it with an `Abort` to the plant
/// ([`cosim_common::transport::install_stop_handler`]).
/// Returns the number of steps answered.
pub fn run_process<F>(args: &ProcessArgs, build: F) -> anyhow::Result<u64>
where
    F: FnOnce(&RunConfig, &RobotModel) -> Result<Box<dyn Controller>, ControlError>,
{
    cosim_common::transport::install_stop_handler();
    let (Some(run_id), Some(config)) = (&args.run, &args.config) else {
        bail!("--run and --config are required");
    };
    let mut cfg = RunConfig::from_file(config)?;
    if args.no_torque_limits {
        cfg.remove_torque_limits();
    }
    let model = cfg.model()?;
    let controller = build(&cfg, &model).with_context(|| format!("controller of run {run_id}"))?;
    let mut runtime = ControllerRuntime::with_controller(&cfg, &model, controller);
    let options = args
        .link
        .link_options(args.wait)
        .map_err(anyhow::Error::msg)?;
    let mut link = open_controller_link(args.link.transport, run_id, &options)
        .with_context(|| format!("controller of run {run_id}"))?;
    // The error's Display already tells the whole story; keep anyhow from repeating its sources.
    let name = runtime.controller_name();
    let result = run_noting(&mut runtime, &mut link, Timeouts::from_config(&cfg), || {
        eprintln!(
            "{name}: run {run_id}: waiting for the plant (one started with --run {run_id} and \
             the same configuration, e.g. `cosim plant --run {run_id} --config FILE`)"
        )
    });
    if runtime.foreign() > 0 {
        eprintln!(
            "{}: warning: run {run_id}: ignored {} messages on its state service \
             that were not from the run's plant (another run token)",
            runtime.controller_name(),
            runtime.foreign()
        );
    }
    let steps = result.map_err(|e| anyhow::anyhow!("controller of run {run_id}: {e}"))?;
    Ok(steps)
}

/// The whole `main` of a controller binary of your own: parses the flags of
/// [`ProcessArgs`] (the same as `cosim-controller`'s), builds your controller with `build`
/// from the run's configuration and model, and answers the plant until it ends the run. Ctrl-C
/// and SIGTERM end the run in order (the plant is told and keeps its outputs). Errors go to
/// stderr as `NAME: error: …`, with exit status 1.
///
/// ```no_run
/// use cosim_controller::{ControlError, ControlInput, ControlOutput, Controller};
///
/// /// Zero torque on every joint.
/// struct Limp;
///
/// impl Controller for Limp {
///     fn name(&self) -> &'static str {
///         "limp"
///     }
///     fn reset(&mut self) {}
///     fn compute(&mut self, _: &ControlInput<'_>, out: &mut ControlOutput) -> Result<(), ControlError> {
///         out.tau.fill(0.0);
///         out.tau_raw.fill(0.0);
///         Ok(())
///     }
/// }
///
/// fn main() -> std::process::ExitCode {
///     cosim_controller::cli::serve("limp", |_cfg, _model| Ok(Box::new(Limp)))
/// }
/// ```
pub fn serve<F>(name: &'static str, build: F) -> std::process::ExitCode
where
    F: FnOnce(&RunConfig, &RobotModel) -> Result<Box<dyn Controller>, ControlError>,
{
    use clap::{CommandFactory, FromArgMatches};

    /// The controller process's command line.
    #[derive(Debug, clap::Parser)]
    #[command(version)]
    struct Cli {
        #[command(flatten)]
        args: ProcessArgs,
    }
    let matches = Cli::command()
        .name(name)
        .about(format!(
            "The cosim controller {name}: answers the plant of a run"
        ))
        .get_matches();
    let cli = match Cli::from_arg_matches(&matches) {
        Ok(cli) => cli,
        Err(e) => e.exit(),
    };
    match run_process(&cli.args, build) {
        Ok(steps) => {
            eprintln!("{name}: answered {steps} steps");
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("{name}: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
