//! Per-cycle cost of the torque allocators (`controller::allocate`): `reconstruct` (one shot
//! and its extension), `sns` and `qp`, at states a run really visits: on the paper's arm and
//! on the 7-DOF arm of configs/panda-two-limited.toml, at the first saturated state and at the
//! visited state where SNS iterates the most. Each allocator starts from the same nominal
//! torque (eq. 5) and model quantities. `cargo bench -p cosim-controller --bench allocate`.

use std::hint::black_box;

use cosim_bench_support::visited::{paper_states, Visited};
use cosim_common::formats::config::RunConfig;
use cosim_controller::allocate::AllocatorKind;
use cosim_controller::kdc::Kdc;
use cosim_controller::ControlOutput;
use cosim_plant::Plant;
use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::DVector;

fn config(name: &str) -> RunConfig {
    let p =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../configs/{name}.toml"));
    RunConfig::from_file(&p).unwrap()
}

fn kdc(cfg: &RunConfig) -> Kdc {
    let model = cfg.model().unwrap();
    Kdc::new(
        &model,
        Kdc::gains_from(
            &cosim_controller::params::BuiltinParams::from_config(cfg, &model).unwrap(),
        ),
        cfg.task.clone(),
    )
    .unwrap()
}

/// The visited state (of a `reconstruct` run) at which SNS iterates the most.
fn hardest_state(cfg: &RunConfig) -> (Visited, u32) {
    let model = cfg.model().unwrap();
    let mut plant = Plant::from_config(cfg).unwrap();
    let mut k = kdc(cfg);
    let mut sns = AllocatorKind::Sns.build(&model);
    let mut rec = AllocatorKind::Reconstruct.build(&model);
    let mut out = ControlOutput::new(&model);
    let mut tau = DVector::zeros(model.dof());
    let mut best: Option<(Visited, u32)> = None;
    for step in 0..cfg.steps() {
        let v = Visited {
            step,
            q: plant.q().clone(),
            qd: plant.qd().clone(),
        };
        k.nominal_torque(&v.input(cfg), &mut out).unwrap();
        let a = sns
            .allocate(&model, k.data(), &out.tau_raw, &mut tau)
            .unwrap();
        if best.as_ref().is_none_or(|(_, it)| a.iterations > *it) {
            best = Some((v, a.iterations));
        }
        rec.allocate(&model, k.data(), &out.tau_raw, &mut tau)
            .unwrap();
        plant.advance(tau.as_slice()).unwrap();
    }
    best.unwrap()
}

fn bench_allocators(c: &mut Criterion) {
    for name in ["paper", "panda-two-limited"] {
        let cfg = config(name);
        let model = cfg.model().unwrap();
        let (first, _) = paper_states(&cfg);
        let (hard, iterations) = hardest_state(&cfg);
        let mut g = c.benchmark_group(format!("allocate/{name}"));
        for (state, at) in [("first-saturated", &first), ("most-sns-iterations", &hard)] {
            let mut k = kdc(&cfg);
            let mut out = ControlOutput::new(&model);
            k.nominal_torque(&at.input(&cfg), &mut out).unwrap();
            assert_ne!(
                model.limit_violations(out.tau_raw.as_slice()),
                0,
                "{name} {state}"
            );
            let tau_kdc = out.tau_raw.clone();
            let mut tau = DVector::zeros(model.dof());
            for kind in [
                AllocatorKind::Reconstruct,
                AllocatorKind::Sns,
                AllocatorKind::Qp,
            ] {
                let mut a = kind.build(&model);
                let r = a.allocate(&model, k.data(), &tau_kdc, &mut tau).unwrap();
                eprintln!(
                    "allocate/{name}/{state}/{}: {} iterations, s = {}, task held {}{}",
                    kind.name(),
                    r.iterations,
                    r.task_scale,
                    r.task_held,
                    if state == "most-sns-iterations" {
                        format!(" (the run's most: {iterations})")
                    } else {
                        String::new()
                    }
                );
                g.bench_function(format!("{state}/{}", kind.name()), |b| {
                    b.iter(|| {
                        a.allocate(&model, k.data(), black_box(&tau_kdc), &mut tau)
                            .unwrap()
                    })
                });
            }
        }
        g.finish();
    }
}

criterion_group! {
    name = benches;
    config = cosim_bench_support::criterion();
    targets = bench_allocators
}
criterion_main!(benches);
