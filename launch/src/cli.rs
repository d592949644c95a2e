//! Command-line interface of `cosim`: parses the arguments and turns them into the plain
//! types of [`crate::supervisor`], [`crate::paper`] and the benchmark harness; it runs nothing
//! itself.

use std::path::PathBuf;

use clap::{Parser, Subcommand, ValueEnum};
use cosim_common::transport::iox2::{validate_run_id, WaitStrategy};

use crate::paper::PaperOptions;
use crate::supervisor::{fresh_run_id, Mode, RunSpec, TransportKind};

/// Co-simulation of robot manipulators: a plant process integrates the dynamics, a controller
/// process computes joint torques, exchanging state and torque over iceoryx2 shared memory in
/// deterministic lockstep.
#[derive(Debug, Parser)]
#[command(name = "cosim", version, propagate_version = true)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub cmd: Cmd,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Cmd {
    /// Reproduce the paper's Figures 1-3: runs the nolimit, clip and reconstruct scenarios
    /// (plant and controller as two processes each) and writes logs, summaries, figures and a
    /// comparison table.
    Paper(PaperArgs),
    /// One run from a TOML configuration.
    Run(RunArgs),
    /// Benchmarks of whole lockstep runs: in-process vs two processes, waiting strategies,
    /// scaling with the number of joints.
    Bench(crate::bench::BenchArgs),
    /// The plant process (same as `cosim-plant`).
    #[command(hide = true)]
    Plant(cosim_plant::cli::PlantArgs),
    /// The controller process (same as `cosim-controller`).
    #[command(hide = true)]
    Controller(cosim_controller::cli::ControllerArgs),
}

/// How plant and controller talk (`--transport`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Transport {
    /// Two processes over iceoryx2 shared memory.
    Ipc,
    /// One process, the plant calling the controller directly (the determinism reference).
    InProcess,
}

impl From<Transport> for TransportKind {
    fn from(t: Transport) -> Self {
        match t {
            Transport::Ipc => Self::Ipc,
            Transport::InProcess => Self::InProcess,
        }
    }
}

/// Arguments of `cosim paper`.
#[derive(Debug, Clone, clap::Args)]
pub struct PaperArgs {
    /// Output directory.
    #[arg(long, value_name = "DIR", default_value = "out/paper")]
    pub out: PathBuf,
    /// Configuration to use instead of the built-in copy of configs/paper.toml.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Transport of the three runs.
    #[arg(long, value_enum, default_value = "ipc")]
    pub transport: Transport,
    /// Replace the outputs of an earlier `cosim paper` in the output directory (refused
    /// otherwise).
    #[arg(long)]
    pub force: bool,
}

/// Arguments of `cosim run`.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// Run configuration (TOML); see configs/paper.toml for every field.
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// Controller (nolimit, clip, reconstruct, resolved-acceleration).
    #[arg(long, value_name = "NAME", default_value = "reconstruct")]
    pub controller: String,
    /// Output directory [default: out/RUN_ID].
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Transport between plant and controller.
    #[arg(long, value_enum, default_value = "ipc")]
    pub transport: Transport,
    /// Run id naming the iceoryx2 services [default: generated, unique per invocation].
    #[arg(long = "run-id", value_name = "ID")]
    pub run_id: Option<String>,
    /// Remove every actuator torque limit (the paper's Fig. 1 setting).
    #[arg(long)]
    pub no_torque_limits: bool,
    /// Lockstep (deterministic) or real time against the wall clock (two processes only).
    #[arg(long, value_enum, default_value = "lockstep")]
    pub mode: cosim_plant::cli::Mode,
    /// How both processes wait for each other: spin, hybrid (spin, then block) or block.
    #[arg(long, value_name = "STRATEGY", default_value = "hybrid", value_parser = cosim_plant::cli::parse_wait)]
    pub wait: WaitStrategy,
    /// Replace the outputs of an earlier run in the output directory (refused otherwise).
    #[arg(long)]
    pub force: bool,
}

impl PaperArgs {
    /// The options of [`crate::paper::run_paper`].
    pub fn options(&self) -> PaperOptions {
        PaperOptions {
            out: self.out.clone(),
            config: self.config.clone(),
            transport: self.transport.into(),
            force: self.force,
        }
    }
}

impl RunArgs {
    /// The run these arguments describe: the controller name checked, the run id generated
    /// (or the given one checked) and the output directory defaulted.
    pub fn resolve(&self) -> anyhow::Result<RunSpec> {
        let controller = cosim_controller::cli::parse_kind(&self.controller)?;
        let run_id = self.run_id.clone().unwrap_or_else(|| fresh_run_id("run"));
        validate_run_id(&run_id)?;
        let out = self
            .out
            .clone()
            .unwrap_or_else(|| PathBuf::from("out").join(&run_id));
        Ok(RunSpec {
            run_id,
            config: self.config.clone(),
            controller,
            out,
            label: format!("{} ({})", controller.name(), self.config.display()),
            no_torque_limits: self.no_torque_limits,
            transport: self.transport.into(),
            mode: match self.mode {
                cosim_plant::cli::Mode::Lockstep => Mode::Lockstep,
                cosim_plant::cli::Mode::Realtime => Mode::Realtime,
            },
            wait: self.wait,
            force: self.force,
        })
    }
}
