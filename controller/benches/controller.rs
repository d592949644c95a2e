//! Per-step cost of the controllers (issue 5): one `Controller::compute` for `nolimit`, `clip`,
//! `reconstruct` (at a state where joint 1 saturates and at one where nothing does) and
//! `resolved-acceleration` on the paper's arm; the pieces of the reconstruct step (eq. 5 alone,
//! eqs. 14–21 alone, the wire round of `ControllerRuntime::respond`); and the
//! resolved-acceleration controller on planar chains of n = 3, 7, 14, 28 links (the
//! kinematically decomposed controller supports only r = n − 2 ≤ 1, so it has no chain rows).
//!
//! The paper-arm states are taken from an in-process lockstep of the `reconstruct` scenario, so
//! they are the states a run really visits. `cargo bench -p cosim-controller --bench controller`.

use std::hint::black_box;
use std::path::Path;
use std::time::Duration;

use cosim_common::formats::config::RunConfig;
use cosim_common::msg::{Header, MsgKind, PlantState};
use cosim_common::physics::model::RobotModel;
use cosim_controller::kdc::Kdc;
use cosim_controller::runtime::ControllerRuntime;
use cosim_controller::{
    ControlInput, ControlOutput, Controller, ControllerKind, Reconstruction, ResolvedAcceleration,
};
use cosim_plant::Plant;
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use nalgebra::DVector;

const PAPER_TOML: &str = include_str!("../../configs/paper.toml");

fn paper_cfg() -> RunConfig {
    RunConfig::from_toml_str(PAPER_TOML, Path::new("configs/paper.toml")).expect("paper config")
}

/// A state of the paper scenario: step, q, q̇.
#[derive(Clone)]
struct Visited {
    step: u64,
    q: DVector<f64>,
    qd: DVector<f64>,
}

/// Runs the `reconstruct` scenario in process and returns the first state at which eq. 5
/// exceeds joint 1's limit (the reconstruction works) and a state at step 100 (nothing
/// saturates).
fn paper_states(cfg: &RunConfig) -> (Visited, Visited) {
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

fn input<'a>(cfg: &RunConfig, v: &'a Visited) -> ControlInput<'a> {
    ControlInput {
        step: v.step,
        t: v.step as f64 * cfg.dt_ns() as f64 * 1e-9,
        q: &v.q,
        qd: &v.qd,
    }
}

fn bench_paper(c: &mut Criterion) {
    let cfg = paper_cfg();
    let model = cfg.model().unwrap();
    let (sat, unsat) = paper_states(&cfg);
    let mut g = c.benchmark_group("controller_step/paper-3r");
    let cases: [(&str, ControllerKind, &Visited); 5] = [
        ("nolimit", ControllerKind::Nolimit, &unsat),
        ("clip", ControllerKind::Clip, &sat),
        (
            "reconstruct-unsaturated",
            ControllerKind::Reconstruct,
            &unsat,
        ),
        ("reconstruct-saturated", ControllerKind::Reconstruct, &sat),
        (
            "resolved-acceleration",
            ControllerKind::ResolvedAcceleration,
            &unsat,
        ),
    ];
    for (name, kind, state) in cases {
        let mut ctrl = kind.build(&cfg, &model).unwrap();
        let mut out = ControlOutput::new(&model);
        let inp = input(&cfg, state);
        ctrl.compute(&inp, &mut out).unwrap();
        if name == "reconstruct-saturated" {
            assert_ne!(out.saturated, 0, "the saturated case must saturate");
        }
        g.bench_function(name, |b| {
            b.iter(|| ctrl.compute(black_box(&inp), &mut out).unwrap())
        });
    }

    // The pieces of the saturated reconstruct step.
    let mut kdc = Kdc::new(
        &model,
        Kdc::gains_from(
            &cosim_controller::params::BuiltinParams::from_config(&cfg, &model).unwrap(),
        ),
        cfg.task.clone(),
    )
    .unwrap();
    let mut out = ControlOutput::new(&model);
    let inp = input(&cfg, &sat);
    g.bench_function("kdc-nominal-torque-eq5", |b| {
        b.iter(|| kdc.nominal_torque(black_box(&inp), &mut out).unwrap())
    });
    kdc.nominal_torque(&inp, &mut out).unwrap();
    let mut rec = Reconstruction::new(&model);
    let tau = out.tau_raw.clone();
    let mut tau_star = DVector::zeros(model.dof());
    g.bench_function("reconstruct-torque-saturated-eqs14-21", |b| {
        b.iter(|| {
            rec.reconstruct_torque(&model, kdc.data(), black_box(&tau), &mut tau_star)
                .unwrap()
        })
    });

    // The whole controller side of a step: decode the state, control, encode the command.
    let mut rt = ControllerRuntime::new(&cfg, &model, ControllerKind::Reconstruct).unwrap();
    let hello = Header::for_run(&model, cfg.dt_ns());
    let mut msg = PlantState::zeroed(Header::with(&hello, MsgKind::Step, sat.step));
    msg.q[..3].copy_from_slice(sat.q.as_slice());
    msg.qd[..3].copy_from_slice(sat.qd.as_slice());
    g.bench_function("runtime-respond-reconstruct-saturated", |b| {
        b.iter(|| rt.respond(black_box(&msg)).unwrap())
    });
    g.finish();
}

/// The paper configuration with its arm replaced by a planar chain of `n` equal links of total
/// reach 0.75 m, with gravity. Not validated (chains longer than the wire's 16 joints are allowed here, as
/// the controller never sees the wire).
fn chain_cfg(n: usize) -> RunConfig {
    let mut cfg = paper_cfg();
    cfg.set_robot(&RobotModel::uniform_chain(n).expect("valid chain"), 100.0);
    cfg
}

fn bench_chains(c: &mut Criterion) {
    let mut g = c.benchmark_group("controller_step/resolved-acceleration");
    for n in [3usize, 7, 14, 28] {
        let cfg = chain_cfg(n);
        let model = cfg.model().unwrap();
        let mut ctrl = ResolvedAcceleration::new(&cfg, &model).unwrap();
        let mut out = ControlOutput::new(&model);
        let v = Visited {
            step: 500,
            q: DVector::from_fn(n, |i, _| 0.3 + 0.7 * ((i as f64) * 1.3).sin()),
            qd: DVector::from_fn(n, |i, _| 0.5 * ((i as f64) * 0.7 + 0.2).cos()),
        };
        let inp = input(&cfg, &v);
        ctrl.compute(&inp, &mut out).unwrap();
        g.bench_function(BenchmarkId::new("chain", n), |b| {
            b.iter(|| ctrl.compute(black_box(&inp), &mut out).unwrap())
        });
    }
    g.finish();
}

fn config() -> Criterion {
    Criterion::default()
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_millis(800))
        .sample_size(40)
}

criterion_group! {
    name = benches;
    config = config();
    targets = bench_paper, bench_chains
}
criterion_main!(benches);
