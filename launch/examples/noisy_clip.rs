//! A controller that is not deterministic, for the tests of `cosim check determinism`: the
//! built-in clip law plus a perturbation of joint 1's torque read from the wall clock (1 to
//! 997 pN·m, from the nanoseconds of the time of day), as a law that reads a clock or a random
//! source would behave.

use std::process::ExitCode;
use std::time::{SystemTime, UNIX_EPOCH};

use cosim_controller::{ControlError, ControlInput, ControlOutput, Controller, ControllerKind};

struct NoisyClip(Box<dyn Controller>);

impl Controller for NoisyClip {
    fn name(&self) -> &'static str {
        "noisy-clip"
    }

    fn reset(&mut self) {
        self.0.reset();
    }

    fn compute(
        &mut self,
        input: &ControlInput<'_>,
        out: &mut ControlOutput,
    ) -> Result<(), ControlError> {
        self.0.compute(input, out)?;
        let nanos = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.subsec_nanos())
            .unwrap_or(0);
        out.tau[0] += 1e-12 * f64::from(nanos % 997 + 1);
        Ok(())
    }
}

fn main() -> ExitCode {
    cosim_controller::cli::serve("noisy-clip", |cfg, model| {
        Ok(Box::new(NoisyClip(ControllerKind::Clip.build(cfg, model)?)))
    })
}
