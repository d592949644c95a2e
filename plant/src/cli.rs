//! Command line of the plant process (`cosim-plant`, also `cosim plant`).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};
use cosim_common::config::RunConfig;
use cosim_common::transport::iox2::Iox2PlantLink;
use cosim_common::transport::PlantLink;

use crate::output::{RunOutputs, Summary};
use crate::{run, PlantSpec};

/// Arguments of the plant process.
#[derive(Debug, Clone, clap::Args)]
pub struct PlantArgs {
    /// Run id shared with the controller (letters, digits, '-' and '_'; at most 64).
    #[arg(long = "run", value_name = "ID")]
    pub run: String,
    /// Run configuration (TOML).
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// Directory for log.csv, summary.json and figure.png [default: out/RUN_ID].
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Label of the run in the summary and the figure title [default: the run id].
    #[arg(long, value_name = "TEXT")]
    pub label: Option<String>,
    /// Remove every actuator torque limit from the configuration (must match the controller).
    #[arg(long)]
    pub no_torque_limits: bool,
}

impl PlantArgs {
    /// The output directory.
    pub fn out_dir(&self) -> PathBuf {
        self.out
            .clone()
            .unwrap_or_else(|| PathBuf::from("out").join(&self.run))
    }
}

/// Loads the configuration named by the arguments, with limits removed if asked.
pub fn load_config(path: &std::path::Path, no_torque_limits: bool) -> anyhow::Result<RunConfig> {
    let mut cfg = RunConfig::from_file(path)?;
    if no_torque_limits {
        cfg.remove_torque_limits();
    }
    Ok(cfg)
}

/// Runs a plant against `link`, writing the outputs to `out`; the outputs are finished (log
/// flushed, summary written) whether the run succeeds or fails.
pub fn run_with_outputs(
    run_id: &str,
    cfg: RunConfig,
    label: &str,
    out: &std::path::Path,
    link: &mut dyn PlantLink,
) -> anyhow::Result<Summary> {
    let model = cfg.model()?;
    let mut outputs = RunOutputs::create(out, run_id, label, &model, cfg.sim.dt)
        .with_context(|| format!("cannot create outputs in {}", out.display()))?;
    let spec = PlantSpec::new(run_id, cfg);
    let start = Instant::now();
    let result = run(&spec, link, &mut outputs);
    let wall = start.elapsed().as_secs_f64();
    let error = result.as_ref().err().map(|e| match e {
        // Transport errors already name the run.
        crate::PlantError::Transport { .. } => e.to_string(),
        _ => format!("run {run_id}: {e}"),
    });
    let (summary, fig_err) = outputs
        .finish(error.clone(), wall)
        .with_context(|| format!("cannot write outputs in {}", out.display()))?;
    if let Some(e) = fig_err {
        eprintln!("cosim-plant: warning: figure not written: {e}");
    }
    match error {
        Some(e) => bail!("{e} (outputs up to the failure are in {})", out.display()),
        None => Ok(summary),
    }
}

/// Runs the plant process: waits for the controller of run `--run` over iceoryx2, steps the
/// dynamics in lockstep with it and writes the outputs.
pub fn main_with(args: &PlantArgs) -> anyhow::Result<Summary> {
    let cfg = load_config(&args.config, args.no_torque_limits)?;
    let mut link = Iox2PlantLink::<iceoryx2::prelude::ipc::Service>::open(&args.run)
        .with_context(|| format!("plant of run {}", args.run))?;
    let label = args.label.clone().unwrap_or_else(|| args.run.clone());
    run_with_outputs(&args.run, cfg, &label, &args.out_dir(), &mut link)
}
