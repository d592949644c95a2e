//! `cosim`: launcher of plant/controller co-simulations.

use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use cosim_launch::cli::{Cli, Cmd};
use cosim_launch::supervisor::{self, fresh_run_id, RunSpec};

fn main() -> ExitCode {
    let cli = Cli::parse();
    if matches!(cli.cmd, Cmd::Run(_) | Cmd::Paper(_)) {
        // The launcher forwards Ctrl-C/SIGTERM to its children and waits for their outputs.
        cosim_plant_cli::install_stop_handler();
    }
    let (who, result) = match &cli.cmd {
        Cmd::Plant(a) => ("cosim plant", cosim_plant_cli::main_with(a).map(|_| ())),
        Cmd::Controller(a) => (
            "cosim controller",
            cosim_controller::cli::main_with(a).map(|_| ()),
        ),
        Cmd::Run(a) => ("cosim run", run(a)),
        Cmd::Paper(a) => ("cosim paper", paper(a)),
        Cmd::Bench(a) => ("cosim bench", cosim_launch::bench::main_with(a)),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{who}: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(a: &cosim_launch::cli::RunArgs) -> anyhow::Result<()> {
    let controller = cosim_controller::cli::parse_kind(&a.controller)?;
    let run_id = a.run_id.clone().unwrap_or_else(|| fresh_run_id("run"));
    cosim_common::transport::iox2::validate_run_id(&run_id)?;
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| std::path::PathBuf::from("out").join(&run_id));
    let spec = RunSpec {
        run_id: run_id.clone(),
        config: a.config.clone(),
        controller,
        out: out.clone(),
        label: format!("{} ({})", controller.name(), a.config.display()),
        no_torque_limits: a.no_torque_limits,
        transport: a.transport,
        mode: a.mode,
        wait: a.wait,
        force: a.force,
    };
    let s = supervisor::run(&spec).with_context(|| format!("run {run_id}"))?;
    println!(
        "run {run_id}: {} steps; task velocity error RMS {:.3e} m/s, null velocity error RMS {:.3e} rad/s; outputs in {}",
        s.steps,
        s.velocity_error.rms,
        s.null_velocity_error.rms,
        out.display()
    );
    Ok(())
}

fn paper(a: &cosim_launch::cli::PaperArgs) -> anyhow::Result<()> {
    let report = cosim_launch::paper::run_paper(a)?;
    print!("{}", report.table);
    for e in &report.figure_errors {
        eprintln!("cosim paper: warning: figure not written: {e}");
    }
    println!(
        "figures: {}/<scenario>/figure.png and {}/comparison.png; table: {}/summary.md",
        report.out.display(),
        report.out.display(),
        report.out.display()
    );
    Ok(())
}
