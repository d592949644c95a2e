//! Per-step cost of the plant: one RK4 step (four forward dynamics) for the paper's
//! arm and planar chains of n = 3, 7, 14, 28 links; and for the paper's arm the whole
//! `Plant::advance` (clamp + RK4 + finiteness check), `Plant::observe` (the state message) and
//! `Plant::task_state` (p, ṗ, Nᵀq̇ for the log), i.e. everything the plant computes per step.
//! `cargo bench -p cosim-plant --bench plant`.

use std::hint::black_box;

use cosim_bench_support::{chain, state};
use cosim_common::msg::Header;
use cosim_common::physics::dynamics::RobotData;
use cosim_common::physics::model::RobotModel;
use cosim_plant::{Plant, Rk4};
use criterion::{criterion_group, criterion_main, BatchSize, BenchmarkId, Criterion};
use nalgebra::DVector;

fn bench_rk4(c: &mut Criterion) {
    let mut g = c.benchmark_group("plant_rk4_step");
    let mut models = vec![("paper-3r".to_string(), RobotModel::paper_3r())];
    models.extend([3usize, 7, 14, 28].map(|n| (format!("chain/{n}"), chain(n))));
    for (name, model) in models {
        let n = model.dof();
        let (q0, qd0, tau) = state(n);
        let mut data = RobotData::new(&model);
        let mut rk4 = Rk4::new(n);
        let (mut q, mut qd) = (q0.clone(), qd0.clone());
        g.bench_function(BenchmarkId::from_parameter(&name), |b| {
            b.iter(|| {
                // Restart from the same state so that every iteration integrates the same step.
                q.copy_from(&q0);
                qd.copy_from(&qd0);
                rk4.step(&model, &mut data, &mut q, &mut qd, black_box(&tau), 1e-3)
                    .unwrap();
            })
        });
    }
    g.finish();
}

fn bench_plant(c: &mut Criterion) {
    let mut g = c.benchmark_group("plant_step/paper-3r");
    let model = RobotModel::paper_3r();
    let q0 = DVector::from_vec(vec![-0.949687, 1.200819, 0.890288]);
    let qd0 = DVector::from_vec(vec![0.3, -0.2, 0.5]);
    let mut plant = Plant::new(model, q0, qd0, 1_000_000, 1);
    // Joint 1 above its ±200 N·m limit, so the clamp works as in the saturated phase. Each
    // iteration advances a fresh copy (the copy is not timed), so the state never runs away.
    let tau = [250.0, 10.0, -5.0];
    g.bench_function("advance-clamp-rk4", |b| {
        b.iter_batched_ref(
            || plant.clone(),
            |p| p.advance(black_box(&tau)).unwrap(),
            BatchSize::SmallInput,
        )
    });
    let hello = Header::default();
    g.bench_function("observe", |b| b.iter(|| plant.observe(black_box(&hello))));
    g.bench_function("task_state", |b| b.iter(|| plant.task_state()));
    g.finish();
}

criterion_group! {
    name = benches;
    config = cosim_bench_support::criterion();
    targets = bench_rk4, bench_plant
}
criterion_main!(benches);
