//! Per-call cost of the rigid-body algorithms: M(q) (CRBA), h(q, q̇) (RNEA with q̈ = 0), inverse
//! dynamics (RNEA), forward dynamics (CRBA + RNEA + Cholesky), the task kinematics and the
//! manipulability gradient, for the paper's arm, the Panda-like 7-DOF arm of
//! `models/panda_like.urdf` (pose task, m = 6, and position task, m = 3; gravity (0, 0, −9.81))
//! and for planar chains of n = 3, 7, 14, 28 and 64 links (the scaling study;
//! docs/performance.md quotes the medians).
//!
//! `cargo bench -p cosim-common --bench dynamics` (add `-- --quick` for a faster, rougher run).

use std::hint::black_box;

use cosim_bench_support::{chain, panda, state, CHAIN_DOFS};
use cosim_common::physics::dynamics::{
    crba, forward_dynamics, manipulability, nonlinear_effects, rnea, task_kinematics, RobotData,
};
use cosim_common::physics::model::{RobotModel, TaskSpace};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use nalgebra::DVector;

/// (name, model, whether to time the task-independent dynamics too).
fn models() -> Vec<(String, RobotModel, bool)> {
    let mut v = vec![
        ("paper-3r".to_string(), RobotModel::paper_3r(), true),
        ("panda-like".to_string(), panda(TaskSpace::Pose, 9.81), true),
        // M, h, RNEA and forward dynamics do not depend on the task space.
        (
            "panda-like-position".to_string(),
            panda(TaskSpace::Position, 9.81),
            false,
        ),
    ];
    v.extend(
        CHAIN_DOFS
            .iter()
            .map(|&n| (format!("chain/{n}"), chain(n), true)),
    );
    v
}

type Group<'a> = criterion::BenchmarkGroup<'a, criterion::measurement::WallTime>;

/// M, h, RNEA and forward dynamics (they do not depend on the task space).
fn bench_task_independent(
    g: &mut Group<'_>,
    name: &str,
    model: &RobotModel,
    data: &mut RobotData,
    (q, qd, x): (&DVector<f64>, &DVector<f64>, &DVector<f64>),
) {
    g.bench_function(BenchmarkId::new("M_crba", name), |b| {
        b.iter(|| {
            crba(model, data, black_box(q));
        })
    });
    g.bench_function(BenchmarkId::new("h_nonlinear_effects", name), |b| {
        b.iter(|| {
            nonlinear_effects(model, data, black_box(q), black_box(qd));
        })
    });
    g.bench_function(BenchmarkId::new("rnea", name), |b| {
        b.iter(|| {
            rnea(model, data, black_box(q), black_box(qd), black_box(x));
        })
    });
    g.bench_function(BenchmarkId::new("forward_dynamics", name), |b| {
        b.iter(|| {
            forward_dynamics(model, data, black_box(q), black_box(qd), black_box(x))
                .expect("positive definite");
        })
    });
}

fn bench_dynamics(c: &mut Criterion) {
    let mut g = c.benchmark_group("dynamics");
    for (name, model, dynamics) in models() {
        let n = model.dof();
        let (q, qd, x) = state(n);
        let mut data = RobotData::new(&model);
        if dynamics {
            bench_task_independent(&mut g, &name, &model, &mut data, (&q, &qd, &x));
        }
        g.bench_function(BenchmarkId::new("task_kinematics", &name), |b| {
            b.iter(|| {
                task_kinematics(&model, &mut data, black_box(&q), black_box(&qd));
            })
        });
        task_kinematics(&model, &mut data, &q, &qd);
        g.bench_function(BenchmarkId::new("manipulability", &name), |b| {
            b.iter(|| {
                manipulability(&model, &mut data, black_box(&qd)).expect("regular");
            })
        });
    }
    g.finish();
}

criterion_group! {
    name = benches;
    config = cosim_bench_support::criterion();
    targets = bench_dynamics
}
criterion_main!(benches);
