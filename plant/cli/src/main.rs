//! `cosim-plant`: the plant process of a cosim run.

use clap::Parser;

/// Integrates the manipulator dynamics in lockstep with a controller process over iceoryx2
/// shared memory, and writes log.csv, summary.json and figure.png.
#[derive(Debug, Parser)]
#[command(name = "cosim-plant", version)]
struct Cli {
    #[command(flatten)]
    args: cosim_plant_cli::PlantArgs,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    match cosim_plant_cli::main_with(&cli.args) {
        Ok(s) => {
            eprintln!(
                "cosim-plant: run {}: {} steps, outputs in {}",
                s.run,
                s.steps,
                cli.args.out_dir().display()
            );
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("cosim-plant: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
