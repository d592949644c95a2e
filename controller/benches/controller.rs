//! Per-step cost of the controllers: one `Controller::compute` for `clip`,
//! `reconstruct` (at a state where joint 1 saturates and at one where nothing does) and
//! `resolved-acceleration` on the paper's arm; the pieces of the reconstruct step (eq. 5 alone,
//! eqs. 14–21 alone, the wire round of `ControllerRuntime::respond`); and the
//! resolved-acceleration controller on planar chains of n = 3, 7, 14, 28 links (the
//! kinematically decomposed controller supports only r = n − 2 ≤ 1, so it has no chain rows).
//!
//! The paper-arm states are taken from an in-process lockstep of the `reconstruct` scenario, so
//! they are the states a run really visits. `cargo bench -p cosim-controller --bench controller`.

use std::hint::black_box;

use cosim_bench_support::visited::{paper_states, Visited};
use cosim_bench_support::{chain_cfg, paper_cfg, state};
use cosim_common::msg::{Header, MsgKind, PlantState};
use cosim_controller::kdc::Kdc;
use cosim_controller::runtime::ControllerRuntime;
use cosim_controller::{
    ControlOutput, Controller, ControllerKind, Reconstruction, ResolvedAcceleration,
};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use nalgebra::DVector;

fn bench_paper(c: &mut Criterion) {
    let cfg = paper_cfg();
    let model = cfg.model().unwrap();
    let (sat, unsat) = paper_states(&cfg);
    let mut g = c.benchmark_group("controller_step/paper-3r");
    let cases: [(&str, ControllerKind, &Visited); 5] = [
        ("clip-unsaturated", ControllerKind::Clip, &unsat),
        ("clip-saturated", ControllerKind::Clip, &sat),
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
    for (name, kind, at) in cases {
        let mut ctrl = kind.build(&cfg, &model).unwrap();
        let mut out = ControlOutput::new(&model);
        let inp = at.input(&cfg);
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
    let inp = sat.input(&cfg);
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

fn bench_chains(c: &mut Criterion) {
    let mut g = c.benchmark_group("controller_step/resolved-acceleration");
    for n in [3usize, 7, 14, 28] {
        let cfg = chain_cfg(n);
        let model = cfg.model().unwrap();
        let mut ctrl = ResolvedAcceleration::new(&cfg, &model).unwrap();
        let mut out = ControlOutput::new(&model);
        let (q, qd, _) = state(n);
        let v = Visited { step: 500, q, qd };
        let inp = v.input(&cfg);
        ctrl.compute(&inp, &mut out).unwrap();
        g.bench_function(BenchmarkId::new("chain", n), |b| {
            b.iter(|| ctrl.compute(black_box(&inp), &mut out).unwrap())
        });
    }
    g.finish();
}

criterion_group! {
    name = benches;
    config = cosim_bench_support::criterion();
    targets = bench_paper, bench_chains
}
criterion_main!(benches);
