//! What the criterion benchmarks of the workspace share (`common/benches`, `plant/benches`,
//! `controller/benches`, `tests/benches`): one criterion configuration, the arms they time
//! (the paper arm, the Panda-like 7-DOF arm, planar chains) and the states they time them at,
//! so that the figures of different benches are taken the same way on the same inputs.
//!
//! With the `visited` feature, `visited::paper_states` gives states that a run of the paper
//! scenario really visits, saturated and not.
#![warn(missing_docs)]

use std::path::{Path, PathBuf};
use std::time::Duration;

use cosim_common::formats::config::RunConfig;
use cosim_common::formats::urdf::{load, UrdfChain};
use cosim_common::physics::model::{RobotModel, TaskSpace};
use criterion::Criterion;
use nalgebra::{DVector, Vector3};

/// The criterion configuration of every bench: 0.3 s warm-up, 0.8 s measurement, 40 samples
/// (a whole `cargo bench --workspace` in a few minutes on two cores).
pub fn criterion() -> Criterion {
    Criterion::default()
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_millis(800))
        .sample_size(40)
}

/// Chain lengths of the scaling study.
pub const CHAIN_DOFS: [usize; 5] = [3, 7, 14, 28, 64];

/// `path` relative to the workspace root.
pub fn workspace_file(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(path)
}

/// A planar chain of `n` equal links whose total reach is 0.75 m (the paper arm's reach).
pub fn chain(n: usize) -> RobotModel {
    RobotModel::uniform_chain(n).expect("valid chain")
}

/// A deterministic, non-singular state for `n` joints, the same formula for every arm:
/// (q, q̇, x) with q_i = 0.3 + 0.7 sin 1.3 i, q̇_i = 0.5 cos(0.7 i + 0.2) and
/// x_i = 2 sin(0.9 i + 0.4) (a q̈ or a τ).
pub fn state(n: usize) -> (DVector<f64>, DVector<f64>, DVector<f64>) {
    let q = DVector::from_fn(n, |i, _| 0.3 + 0.7 * ((i as f64) * 1.3).sin());
    let qd = DVector::from_fn(n, |i, _| 0.5 * ((i as f64) * 0.7 + 0.2).cos());
    let x = DVector::from_fn(n, |i, _| 2.0 * ((i as f64) * 0.9 + 0.4).sin());
    (q, qd, x)
}

/// The shipped Panda-like arm (`models/panda_like.urdf`), base `panda_link0`, tip
/// `panda_hand_tcp`, with `task` and gravity `g` m/s² along −z.
pub fn panda(task: TaskSpace, g: f64) -> RobotModel {
    load(
        &workspace_file("models/panda_like.urdf"),
        &UrdfChain {
            base: "panda_link0",
            tip: "panda_hand_tcp",
            task,
            gravity: Vector3::new(0.0, 0.0, -g),
        },
    )
    .expect("the shipped Panda-like URDF loads")
}

/// The shipped paper configuration (`configs/paper.toml`).
pub fn paper_cfg() -> RunConfig {
    RunConfig::from_toml_str(
        include_str!("../../configs/paper.toml"),
        &workspace_file("configs/paper.toml"),
    )
    .expect("the shipped paper configuration loads")
}

/// The paper configuration with its arm replaced by [`chain`]`(n)`, unlimited, with gravity.
/// Not validated: chains longer than the wire's 16 joints are allowed, for code that never
/// sees the wire.
pub fn chain_cfg(n: usize) -> RunConfig {
    let mut cfg = paper_cfg();
    cfg.set_robot(&chain(n), 100.0);
    cfg
}

/// States that a run of the paper scenario visits.
#[cfg(feature = "visited")]
pub mod visited {
    use cosim_common::formats::config::RunConfig;
    use cosim_common::msg::Header;
    use cosim_controller::runtime::ControllerRuntime;
    use cosim_controller::{ControlInput, ControllerKind};
    use cosim_plant::Plant;
    use nalgebra::DVector;

    /// A state of a run: step, q, q̇.
    #[derive(Debug, Clone)]
    pub struct Visited {
        /// Step.
        pub step: u64,
        /// Joint positions.
        pub q: DVector<f64>,
        /// Joint velocities.
        pub qd: DVector<f64>,
    }

    impl Visited {
        /// The controller's input at this state, for a run of `cfg`.
        pub fn input(&self, cfg: &RunConfig) -> ControlInput<'_> {
            ControlInput {
                step: self.step,
                t: self.step as f64 * cfg.dt_ns() as f64 * 1e-9,
                q: &self.q,
                qd: &self.qd,
            }
        }
    }

    /// Runs the `reconstruct` scenario of `cfg` in process and returns the first state at
    /// which eq. 5 exceeds a torque limit (the reconstruction works) and the state at step 100
    /// (nothing saturates). Panics when the run does not behave so.
    pub fn paper_states(cfg: &RunConfig) -> (Visited, Visited) {
        let model = cfg.model().expect("model");
        let mut plant = Plant::from_config(cfg).expect("plant");
        let mut ctrl = ControllerRuntime::new(cfg, &model, ControllerKind::Reconstruct).unwrap();
        let hello = Header::for_run(&model, cfg.dt_ns());
        let n = model.dof();
        let mut unsat = None;
        for k in 0..cfg.steps() {
            let visited = Visited {
                step: k,
                q: plant.q().clone(),
                qd: plant.qd().clone(),
            };
            let cmd = ctrl.respond(&plant.observe(&hello)).expect("control");
            if k == 100 {
                assert_eq!(cmd.saturated, 0, "step 100 is not saturated");
                unsat = Some(visited.clone());
            }
            if cmd.saturated != 0 && model.limit_violations(&cmd.tau_raw[..n]) != 0 {
                return (visited, unsat.expect("saturation comes after step 100"));
            }
            plant.advance(&cmd.tau[..n]).expect("plant");
        }
        panic!("the reconstruct scenario never saturates");
    }
}
