//! `joint-pd`: a cosim controller binary of its own, in a few lines: the law is in
//! [`cosim_example_joint_pd::JointPd`], and [`cosim_controller::cli::serve`] makes it a
//! controller process with the flags of `cosim-controller` (`--run`, `--config`,
//! `--no-torque-limits`, `--wait`, `--transport`), Ctrl-C and SIGTERM handling and clear errors.

use cosim_example_joint_pd::JointPd;

fn main() -> std::process::ExitCode {
    cosim_controller::cli::serve(JointPd::NAME, |cfg, model| {
        Ok(Box::new(JointPd::from_config(cfg, model)?))
    })
}
