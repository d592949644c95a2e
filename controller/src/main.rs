//! `cosim-controller`: the controller process of a cosim run.

use clap::Parser;

/// Computes joint torques for the plant of a cosim run (over iceoryx2 shared memory unless
/// `--transport` says otherwise).
#[derive(Debug, Parser)]
#[command(name = "cosim-controller", version)]
struct Cli {
    #[command(flatten)]
    args: cosim_controller::cli::ControllerArgs,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    match cosim_controller::cli::main_with(&cli.args) {
        Ok(steps) => {
            if !cli.args.list {
                eprintln!(
                    "cosim-controller: {} answered {steps} steps",
                    cli.args.controller
                );
            }
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("cosim-controller: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
