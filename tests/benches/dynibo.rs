//! cosim's planar recursions against dynibo's spatial ones on the paper arm: inverse dynamics
//! and the inertia matrix at seeded random states (`cargo bench -p cosim-tests --bench dynibo`).

use std::hint::black_box;

use cosim_common::dynamics::{crba, rnea, RobotData};
use cosim_common::model::RobotModel;
use cosim_tests::{random_vec, rng, workspace_file};
use criterion::{criterion_group, criterion_main, Criterion};

fn compare(c: &mut Criterion) {
    let model = RobotModel::paper_3r();
    let mut data = RobotData::new(&model);
    let mut robot = dynibo::Robot::from_urdf(workspace_file("tests/data/paper_3r.urdf")).unwrap();
    let mut r = rng(31);
    let (q, qd, qdd) = (
        random_vec(&mut r, 3, 3.0),
        random_vec(&mut r, 3, 3.0),
        random_vec(&mut r, 3, 30.0),
    );
    let mut out = vec![0.0; 9];
    let mut g = c.benchmark_group("paper_arm");
    g.bench_function("inverse_dynamics/cosim", |b| {
        b.iter(|| black_box(rnea(&model, &mut data, &q, &qd, &qdd)[0]))
    });
    g.bench_function("inverse_dynamics/dynibo", |b| {
        b.iter(|| {
            robot
                .inverse_dynamics(
                    q.as_slice(),
                    qd.as_slice(),
                    qdd.as_slice(),
                    &[],
                    &mut out[..3],
                )
                .unwrap();
            black_box(out[0])
        })
    });
    g.bench_function("mass_matrix/cosim", |b| {
        b.iter(|| black_box(crba(&model, &mut data, &q)[(0, 0)]))
    });
    g.bench_function("mass_matrix/dynibo", |b| {
        b.iter(|| {
            robot.mass_matrix(q.as_slice(), &mut out).unwrap();
            black_box(out[0])
        })
    });
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().warm_up_time(std::time::Duration::from_secs(1)).measurement_time(std::time::Duration::from_secs(2));
    targets = compare
}
criterion_main!(benches);
