//! Software cost of the iceoryx2 links without any cross-core latency: both ends of a run in
//! one thread, one state → command round trip per iteration (publish, notify, receive, copy,
//! release, twice). The two-process round trip of `cosim bench` (section `pingpong`) adds the
//! cache-line transfers between cores and the waiting; the difference between the two is what
//! the transport costs beyond its own code. `cargo bench -p cosim-common --bench transport`.

use std::hint::black_box;
use std::time::{Duration, Instant};

use cosim_common::msg::{Header, JointCommand, MsgKind, PlantState};
use cosim_common::transport::iox2::{Iox2ControllerLink, Iox2PlantLink, Tuning};
use cosim_common::transport::{ControllerLink, PlantLink};
use cosim_common::wait::WaitStrategy;
use criterion::{criterion_group, criterion_main, Criterion};
use iceoryx2::prelude::{ipc, local};
use iceoryx2::service::Service;

fn round_trips<S: Service>(c: &mut Criterion, flavour: &str) {
    let run = format!("bench-{flavour}-{}", std::process::id());
    let opts = Tuning::with_wait(WaitStrategy::Spin);
    let mut plant = Iox2PlantLink::<S>::open_with(&run, &opts).expect("plant link");
    let mut ctrl = Iox2ControllerLink::<S>::open_with(&run, &opts).expect("controller link");
    let hello = Header::default();
    let mut state = PlantState::zeroed(Header::with(&hello, MsgKind::Step, 0));
    let mut cmd = JointCommand::zeroed(Header::with(&hello, MsgKind::Step, 0));
    let far = Instant::now() + Duration::from_secs(3600);
    c.bench_function(&format!("transport_round_trip_one_thread/{flavour}"), |b| {
        b.iter(|| {
            state.header.step += 1;
            plant.send_state(black_box(&state)).unwrap();
            let s = ctrl.recv_state(far).unwrap();
            cmd.header.step = s.header.step;
            ctrl.send_command(&cmd).unwrap();
            black_box(plant.recv_command(far).unwrap());
        })
    });
    let mut g = c.benchmark_group(format!("transport_one_way_one_thread/{flavour}"));
    g.bench_function("send_state", |b| {
        b.iter(|| {
            state.header.step += 1;
            plant.send_state(black_box(&state)).unwrap();
        })
    });
    // Drain what the loop above queued (the subscriber buffer keeps the latest 8).
    while ctrl.recv_state(Instant::now()).is_ok() {}
    g.finish();
}

fn bench_transport(c: &mut Criterion) {
    round_trips::<ipc::Service>(c, "ipc");
    round_trips::<local::Service>(c, "local");
}

criterion_group! {
    name = benches;
    config = cosim_bench_support::criterion();
    targets = bench_transport
}
criterion_main!(benches);
