//! One conformance suite for every plant link. The plant loop is written against
//! [`PlantLink`] alone, so whatever carries the messages must behave the same: the in-process
//! link (the controller called directly), and iceoryx2 between threads (`local::Service`) and
//! with the inter-process service type (`ipc::Service`, both ends in this process, the
//! controller on a thread of its own), and Zenoh over TCP on 127.0.0.1. `conformance!` instantiates every case for each link, as
//! iceoryx2 instantiates its own tests per service type; a new link is one more line at the
//! bottom.

use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use cosim_common::formats::config::RunConfig;
use cosim_common::msg::{controller_tag, new_token, Header, ModelDigests, MsgKind, PlantState};
use cosim_common::transport::iox2::{Iox2ControllerLink, Iox2PlantLink};
use cosim_common::transport::PlantLink;
use cosim_controller::inprocess::InProcessLink;
use cosim_controller::runtime::{
    run as controller_run, ControllerError, ControllerRuntime, Timeouts,
};
use cosim_controller::ControllerKind;
use cosim_plant::output::StepRecord;
use cosim_plant::{run_lockstep, PlantSpec};
use cosim_tests::paper_config as config;
use iceoryx2::prelude::{ipc, local, Service};

fn runtime(cfg: &RunConfig) -> ControllerRuntime {
    let model = cfg.model().unwrap();
    ControllerRuntime::new(cfg, &model, ControllerKind::Reconstruct).unwrap()
}

fn unique_run(tag: &str) -> String {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "conf-{tag}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// A plant link with a controller answering at its other end; `finish` waits for that
/// controller (if it runs apart from the link) and returns the steps it answered.
struct Pair {
    link: Box<dyn PlantLink>,
    controller: Option<JoinHandle<Result<u64, ControllerError>>>,
}

impl Pair {
    fn finish(self) -> Option<Result<u64, ControllerError>> {
        drop(self.link);
        self.controller
            .map(|h| h.join().expect("controller thread"))
    }
}

fn in_process(cfg: &RunConfig, run: &str) -> Pair {
    Pair {
        link: Box::new(InProcessLink::new(runtime(cfg), run)),
        controller: None,
    }
}

fn iceoryx2<S: Service + 'static>(cfg: &RunConfig, run: &str) -> Pair {
    let link = Iox2PlantLink::<S>::open(run).expect("plant link");
    let mut rt = runtime(cfg);
    let timeouts = Timeouts {
        connect: Duration::from_secs(10),
        step: Duration::from_secs(10),
    };
    let run = run.to_owned();
    let controller = std::thread::spawn(move || {
        let mut link = Iox2ControllerLink::<S>::open(&run).expect("controller link");
        controller_run(&mut rt, &mut link, timeouts)
    });
    Pair {
        link: Box::new(link),
        controller: Some(controller),
    }
}
/// Zenoh between threads of this process: the plant listens on a free port of 127.0.0.1, the
/// controller connects to it.
#[cfg(feature = "zenoh")]
fn zenoh(cfg: &RunConfig, run: &str) -> Pair {
    use cosim_common::transport::port::Tuning;
    use cosim_common::transport::zenoh::{ZenohControllerLink, ZenohPlantLink};
    use cosim_common::transport::ZenohOptions;
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let plant = ZenohOptions {
        listen: vec![endpoint.clone()],
        ..ZenohOptions::default()
    };
    let link = ZenohPlantLink::open(run, &Tuning::default(), &plant).expect("plant link");
    let mut rt = runtime(cfg);
    let timeouts = Timeouts {
        connect: Duration::from_secs(10),
        step: Duration::from_secs(10),
    };
    let run = run.to_owned();
    let controller = std::thread::spawn(move || {
        let opts = ZenohOptions {
            connect: vec![endpoint],
            ..ZenohOptions::default()
        };
        let mut link =
            ZenohControllerLink::open(&run, &Tuning::default(), &opts).expect("controller link");
        controller_run(&mut rt, &mut link, timeouts)
    });
    Pair {
        link: Box::new(link),
        controller: Some(controller),
    }
}

fn lockstep(pair: &mut Pair, cfg: &RunConfig, run: &str) -> Vec<StepRecord> {
    let mut records = Vec::new();
    let stats = run_lockstep(
        &PlantSpec::new(run, cfg.clone()),
        &mut pair.link,
        &mut records,
    )
    .expect("plant run");
    assert_eq!(stats.steps, cfg.steps());
    records
}

macro_rules! conformance {
    ($name:ident, $open:expr) => {
        mod $name {
            use super::*;

            fn open(cfg: &RunConfig, run: &str) -> Pair {
                $open(cfg, run)
            }

            /// The connect reply is the controller's `Hello` for this run: the plant's run
            /// token, a controller token of its own (never 0, never the plant's), and the
            /// plant's dof, period and model.
            #[test]
            fn connect_returns_the_controllers_hello_for_the_plants_run_token() {
                let cfg = config(0.01);
                let run = unique_run(stringify!($name));
                let mut pair = open(&cfg, &run);
                let model = cfg.model().unwrap();
                let hello = Header {
                    run_token: new_token(),
                    ..Header::for_run(&model, cfg.dt_ns())
                };
                let parts = ModelDigests::of(&model);
                let answer = pair
                    .link
                    .connect(
                        &PlantState::hello(hello, &parts),
                        Instant::now() + Duration::from_secs(10),
                    )
                    .expect("connect");
                let reply = answer.header;
                assert_eq!(reply.msg_kind(), Some(MsgKind::Hello));
                assert_eq!(reply.run_token, hello.run_token);
                assert_ne!(reply.controller_token, 0);
                assert_ne!(reply.controller_token, hello.controller_token);
                assert!(hello.check_peer(&reply, "plant", "controller").is_ok());
                // It names the controller and carries the model's part digests.
                assert_eq!(answer.controller_name().as_deref(), Some("reconstruct"));
                assert_eq!(answer.model_digests(), parts);
                // End the run as the plant does (addressed to the controller that answered),
                // so the controller side finishes.
                let bound = Header {
                    controller_token: controller_tag(reply.controller_token),
                    ..hello
                };
                let end = PlantState::zeroed(Header::with(&bound, MsgKind::End, 0));
                pair.link.send_state(&end).expect("send End");
                if let Some(r) = pair.finish() {
                    assert_eq!(r.expect("controller ends cleanly"), 0);
                }
            }

            /// A whole lockstep run answers every step, and the controller side ends with
            /// every step answered.
            #[test]
            fn a_lockstep_run_answers_every_step_and_both_sides_end_cleanly() {
                let cfg = config(0.2);
                let run = unique_run(stringify!($name));
                let mut pair = open(&cfg, &run);
                let records = lockstep(&mut pair, &cfg, &run);
                assert_eq!(records.len() as u64, cfg.steps());
                for (k, r) in records.iter().enumerate() {
                    assert_eq!(r.step, k as u64);
                }
                if let Some(r) = pair.finish() {
                    assert_eq!(r.expect("controller ends cleanly"), cfg.steps());
                }
            }

            /// The link carries the messages and nothing else: its run is bit-identical to
            /// the in-process one.
            #[test]
            fn a_lockstep_run_is_bit_identical_to_the_in_process_run() {
                let cfg = config(0.3);
                let run = unique_run(stringify!($name));
                let mut pair = open(&cfg, &run);
                let got = lockstep(&mut pair, &cfg, &run);
                let _ = pair.finish();
                let mut reference = in_process(&cfg, "reference");
                let want = lockstep(&mut reference, &cfg, "reference");
                if let Some(k) = got.iter().zip(&want).position(|(a, b)| a != b) {
                    panic!("the run departs from the in-process one at step {k}");
                }
                assert_eq!(got.len(), want.len());
            }
        }
    };
}

conformance!(in_process_link, in_process);
conformance!(iceoryx2_local, iceoryx2::<local::Service>);
conformance!(iceoryx2_ipc, iceoryx2::<ipc::Service>);
#[cfg(feature = "zenoh")]
conformance!(zenoh_link, zenoh);
