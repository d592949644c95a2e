//! Per-call cost of the rigid-body algorithms: M(q) (CRBA), h(q, q̇) (RNEA with q̈ = 0), inverse
//! dynamics (RNEA), forward dynamics (CRBA + RNEA + Cholesky), the task kinematics and the
//! manipulability gradient, for the paper's arm, the Panda-like 7-DOF arm of
//! `models/panda_like.urdf` (pose task, m = 6, and position task, m = 3; gravity (0, 0, −9.81))
//! and for planar chains of n = 3, 7, 14, 28 and 64 links (the scaling study of issue 5;
//! docs/performance.md quotes the medians).
//!
//! `cargo bench -p cosim-common --bench dynamics` (add `-- --quick` for a faster, rougher run).

use std::hint::black_box;
use std::time::Duration;

use cosim_common::formats::urdf::{load, UrdfChain};
use cosim_common::physics::dynamics::{
    crba, forward_dynamics, manipulability, nonlinear_effects, rnea, task_kinematics, RobotData,
};
use cosim_common::physics::model::{RobotModel, TaskSpace};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use nalgebra::{DVector, Vector3};

/// Chain lengths of the scaling study.
const CHAIN_DOFS: [usize; 5] = [3, 7, 14, 28, 64];

/// A planar chain of `n` equal links whose total reach is 0.75 m (the paper arm's reach).
fn chain(n: usize) -> RobotModel {
    RobotModel::uniform_chain(n).expect("valid chain")
}

/// A deterministic, non-singular state for `n` joints.
fn state(n: usize) -> (DVector<f64>, DVector<f64>, DVector<f64>) {
    let q = DVector::from_fn(n, |i, _| 0.3 + 0.7 * ((i as f64) * 1.3).sin());
    let qd = DVector::from_fn(n, |i, _| 0.5 * ((i as f64) * 0.7 + 0.2).cos());
    let x = DVector::from_fn(n, |i, _| 2.0 * ((i as f64) * 0.9 + 0.4).sin());
    (q, qd, x)
}

/// The shipped Panda-like arm, base `panda_link0`, tip `panda_hand_tcp`.
fn panda(task: TaskSpace) -> RobotModel {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/panda_like.urdf");
    load(
        &path,
        &UrdfChain {
            base: "panda_link0",
            tip: "panda_hand_tcp",
            task,
            gravity: Vector3::new(0.0, 0.0, -9.81),
        },
    )
    .expect("the shipped Panda-like URDF loads")
}

/// (name, model, whether to time the task-independent dynamics too).
fn models() -> Vec<(String, RobotModel, bool)> {
    let mut v = vec![
        ("paper-3r".to_string(), RobotModel::paper_3r(), true),
        ("panda-like".to_string(), panda(TaskSpace::Pose), true),
        // M, h, RNEA and forward dynamics do not depend on the task space.
        (
            "panda-like-position".to_string(),
            panda(TaskSpace::Position),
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

fn config() -> Criterion {
    Criterion::default()
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_millis(800))
        .sample_size(40)
}

criterion_group! {
    name = benches;
    config = config();
    targets = bench_dynamics
}
criterion_main!(benches);
