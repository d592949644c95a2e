//! Command line of the controller process (`cosim-controller`, also `cosim controller`).

use std::path::PathBuf;

use anyhow::{bail, Context};
use cosim_common::formats::config::RunConfig;
use cosim_common::transport::{open_controller_link, LinkOptions, TransportKind};
use cosim_common::wait::WaitStrategy;

use crate::runtime::{run, ControllerRuntime, Timeouts};
use crate::ControllerKind;

/// Arguments of the controller process.
#[derive(Debug, Clone, clap::Args)]
pub struct ControllerArgs {
    /// Run id shared with the plant (letters, digits, '-' and '_'; at most 64).
    #[arg(long = "run", value_name = "ID", required_unless_present = "list")]
    pub run: Option<String>,
    /// Run configuration (TOML), the same file the plant uses.
    #[arg(long, value_name = "FILE", required_unless_present = "list")]
    pub config: Option<PathBuf>,
    /// Controller to run (see --list).
    #[arg(long, value_name = "NAME", default_value = "reconstruct", help = controller_help())]
    pub controller: String,
    /// Remove every actuator torque limit from the configuration (must match the plant).
    #[arg(long)]
    pub no_torque_limits: bool,
    /// How the controller waits for each state: spin, hybrid (spin, then block) or block.
    #[arg(long, value_name = "STRATEGY", default_value_t)]
    pub wait: WaitStrategy,
    /// Transport to the plant; the plant must use the same.
    #[arg(long, value_name = "NAME", default_value_t)]
    pub transport: TransportKind,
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
    let (Some(run_id), Some(config)) = (&args.run, &args.config) else {
        bail!("--run and --config are required");
    };
    let kind = parse_kind(&args.controller)?;
    let mut cfg = RunConfig::from_file(config)?;
    if args.no_torque_limits {
        cfg.remove_torque_limits();
    }
    let model = cfg.model()?;
    let mut runtime = ControllerRuntime::new(&cfg, &model, kind)?;
    let mut link = open_controller_link(args.transport, run_id, &LinkOptions { wait: args.wait })
        .with_context(|| format!("controller of run {run_id}"))?;
    // The error's Display already tells the whole story; keep anyhow from repeating its sources.
    let result = run(&mut runtime, &mut link, Timeouts::from_config(&cfg));
    if runtime.foreign() > 0 {
        eprintln!(
            "cosim-controller: warning: run {run_id}: ignored {} messages on its state service \
             that were not from the run's plant (another run token)",
            runtime.foreign()
        );
    }
    let steps = result.map_err(|e| anyhow::anyhow!("controller of run {run_id}: {e}"))?;
    Ok(steps)
}
