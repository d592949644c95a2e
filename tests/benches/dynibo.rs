//! cosim's spatial recursions against dynibo's on the paper arm and on the Panda-like 7-DOF arm
//! (`models/panda_like.urdf`): inverse dynamics (RNEA), the inertia matrix (CRBA) and forward
//! dynamics (cosim: CRBA + RNEA + Cholesky; dynibo: articulated-body algorithm) at seeded
//! random states, in one criterion run (`cargo bench -p cosim-tests --bench dynibo`; medians in
//! `target/criterion/<arm>/<quantity>/<library>/new/estimates.json`).

use std::hint::black_box;

use std::time::Duration;

use cosim_bench_support::panda;
use cosim_common::physics::dynamics::{crba, forward_dynamics, rnea, RobotData};
use cosim_common::physics::model::{RobotModel, TaskSpace};
use cosim_tests::{random_vec, rng, workspace_file};
use criterion::{criterion_group, criterion_main, Criterion};

/// dynibo's gravity (fixed at standard gravity along −z).
const DYNIBO_G: f64 = 9.80665;

/// The paper arm's URDF (the shipped one, or the older copy under tests/data).
fn paper_urdf() -> std::path::PathBuf {
    let shipped = workspace_file("models/paper_3r.urdf");
    if shipped.exists() {
        shipped
    } else {
        workspace_file("tests/data/paper_3r.urdf")
    }
}

fn compare_arm(
    c: &mut Criterion,
    group: &str,
    model: &RobotModel,
    urdf: &std::path::Path,
    seed: u64,
) {
    let n = model.dof();
    let mut data = RobotData::new(model);
    let mut robot = dynibo::Robot::from_urdf(urdf).unwrap();
    assert_eq!(robot.joint_count(), n);
    let mut r = rng(seed);
    let (q, qd, qdd) = (
        random_vec(&mut r, n, 2.8),
        random_vec(&mut r, n, 3.0),
        random_vec(&mut r, n, 20.0),
    );
    let tau = random_vec(&mut r, n, 20.0);
    let mut out = vec![0.0; n * n];
    let mut g = c.benchmark_group(group);
    g.bench_function("inverse_dynamics/cosim", |b| {
        b.iter(|| black_box(rnea(model, &mut data, &q, &qd, &qdd)[0]))
    });
    g.bench_function("inverse_dynamics/dynibo", |b| {
        b.iter(|| {
            robot
                .inverse_dynamics(
                    q.as_slice(),
                    qd.as_slice(),
                    qdd.as_slice(),
                    &[],
                    &mut out[..n],
                )
                .unwrap();
            black_box(out[0])
        })
    });
    g.bench_function("mass_matrix/cosim", |b| {
        b.iter(|| black_box(crba(model, &mut data, &q)[(0, 0)]))
    });
    g.bench_function("mass_matrix/dynibo", |b| {
        b.iter(|| {
            robot.mass_matrix(q.as_slice(), &mut out).unwrap();
            black_box(out[0])
        })
    });
    g.bench_function("forward_dynamics/cosim", |b| {
        b.iter(|| black_box(forward_dynamics(model, &mut data, &q, &qd, &tau).unwrap()[0]))
    });
    g.bench_function("forward_dynamics/dynibo", |b| {
        b.iter(|| {
            robot
                .forward_dynamics(
                    q.as_slice(),
                    qd.as_slice(),
                    tau.as_slice(),
                    &[],
                    &mut out[..n],
                )
                .unwrap();
            black_box(out[0])
        })
    });
    g.finish();
}

fn compare(c: &mut Criterion) {
    compare_arm(c, "paper_arm", &RobotModel::paper_3r(), &paper_urdf(), 31);
    let urdf = workspace_file("models/panda_like.urdf");
    compare_arm(
        c,
        "panda_like",
        &panda(TaskSpace::Pose, DYNIBO_G),
        &urdf,
        33,
    );
}

/// The shared configuration, measured longer and with criterion's default 100 samples: the
/// two libraries' medians are compared with each other, not only tracked over time.
fn config() -> Criterion {
    cosim_bench_support::criterion()
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(2))
        .sample_size(100)
}

criterion_group! {
    name = benches;
    config = config();
    targets = compare
}
criterion_main!(benches);
