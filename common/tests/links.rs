//! Integration tests of every link, one generic suite instantiated per link kind.
//!
//! Each behaviour (lockstep in either start order and under every waiting strategy, isolation
//! of concurrent runs, connect and step timeouts naming the silent side, a peer that leaves or
//! is killed, a run id used again, repeated `Hello`s and `Abort`, refused run ids and a second
//! plant) is written once over the [`Link`] trait, and [`link_suite!`] instantiates it for
//! each kind, as iceoryx2 instantiates its own tests per service type: iceoryx2 between threads
//! (`local::Service`, the in-process link of this crate), iceoryx2 between processes
//! (`ipc::Service`) and Zenoh over TCP on 127.0.0.1 (cargo feature `zenoh`). A behaviour that
//! cannot apply to a kind is left out of its instantiation with the reason beside it. (The
//! controller crate's `InProcessLink`, which calls the controller directly and has no
//! controller end, is covered by `tests/tests/link_conformance.rs`.)
//!
//! Plant and controller run in two threads of this process, or the plant in a child process
//! (this test binary, running one ignored helper test). Every test uses its own run id
//! (process id + counter) and, for Zenoh, its own free port on 127.0.0.1, so tests running in
//! parallel, or a second `cargo test` at the same time, never share services. Every wait has a
//! deadline, so a broken link fails a test instead of hanging it.

use std::marker::PhantomData;
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Arc, Barrier};
use std::thread;
use std::time::{Duration, Instant};

use cosim_common::msg::{Header, JointCommand, MsgKind, PlantState, PROTOCOL_VERSION};
use cosim_common::transport::iox2::{Iox2ControllerLink, Iox2Names, Iox2PlantLink, MAX_RUN_ID_LEN};
use cosim_common::transport::port::Tuning;
use cosim_common::transport::{ControllerLink, PlantLink, Role, TransportError};
use cosim_common::wait::WaitStrategy;
use iceoryx2::prelude::{ipc, local};
use iceoryx2::service::Service;

/// Upper bound of any single test phase.
const GENEROUS: Duration = Duration::from_secs(10);

/// One run of a test: its id and the endpoint a Zenoh plant listens on and its controller
/// connects to (unused by iceoryx2).
#[derive(Debug, Clone)]
struct Run {
    id: String,
    endpoint: String,
}

/// Environment variables through which a child process receives its run.
const CHILD_RUN_ENV: &str = "COSIM_IOX2_TEST_CHILD_RUN";
const CHILD_ENDPOINT_ENV: &str = "COSIM_LINK_TEST_CHILD_ENDPOINT";

impl Run {
    fn new(tag: &str) -> Run {
        static COUNTER: AtomicU32 = AtomicU32::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let id = format!("t{}-{tag}-{n}", std::process::id());
        assert!(id.len() <= MAX_RUN_ID_LEN, "test run id too long: {id}");
        // A port of 127.0.0.1 that was free a moment ago (the listener closes at once).
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port on 127.0.0.1")
            .port();
        Run {
            id,
            endpoint: format!("tcp/127.0.0.1:{port}"),
        }
    }

    /// The run a parent process handed to this child, if any.
    fn from_env() -> Option<Run> {
        Some(Run {
            id: std::env::var(CHILD_RUN_ENV).ok()?,
            endpoint: std::env::var(CHILD_ENDPOINT_ENV).unwrap_or_default(),
        })
    }
}

/// A kind of link: how each side of a run opens its end.
trait Link {
    type Plant: PlantLink;
    type Controller: ControllerLink;
    fn plant(run: &Run, tuning: &Tuning) -> Result<Self::Plant, TransportError>;
    fn controller(run: &Run, tuning: &Tuning) -> Result<Self::Controller, TransportError>;
    /// A second plant of `run`, opened where it would meet the first one's controller.
    fn second_plant(run: &Run) -> Result<Self::Plant, TransportError> {
        Self::plant(run, &Tuning::default())
    }
    /// Checks, after a link of `run` was opened again, that nothing of a killed process of
    /// the run is left.
    fn assert_nothing_left_of_a_killed_plant(_run: &Run) {}
}

/// iceoryx2 with service type `S`.
struct Iox2<S>(PhantomData<S>);

impl<S: Service> Link for Iox2<S> {
    type Plant = Iox2PlantLink<S>;
    type Controller = Iox2ControllerLink<S>;
    fn plant(run: &Run, tuning: &Tuning) -> Result<Self::Plant, TransportError> {
        Iox2PlantLink::open_with(&run.id, tuning)
    }
    fn controller(run: &Run, tuning: &Tuning) -> Result<Self::Controller, TransportError> {
        Iox2ControllerLink::open_with(&run.id, tuning)
    }
    fn assert_nothing_left_of_a_killed_plant(run: &Run) {
        let names = Iox2Names::new(&run.id).expect("names");
        assert_eq!(dead_nodes_named::<S>(&names.plant_node), 0);
    }
}

/// Zenoh over TCP: the plant listens on the run's endpoint, the controller connects to it.
#[cfg(feature = "zenoh")]
struct Zenoh;

#[cfg(feature = "zenoh")]
impl Link for Zenoh {
    type Plant = cosim_common::transport::zenoh::ZenohPlantLink;
    type Controller = cosim_common::transport::zenoh::ZenohControllerLink;
    fn plant(run: &Run, tuning: &Tuning) -> Result<Self::Plant, TransportError> {
        let opts = cosim_common::transport::ZenohOptions {
            listen: vec![run.endpoint.clone()],
            ..Default::default()
        };
        Self::Plant::open(&run.id, tuning, &opts)
    }
    fn controller(run: &Run, tuning: &Tuning) -> Result<Self::Controller, TransportError> {
        let opts = cosim_common::transport::ZenohOptions {
            connect: vec![run.endpoint.clone()],
            ..Default::default()
        };
        Self::Controller::open(&run.id, tuning, &opts)
    }
    /// The first plant holds the listening endpoint: the second connects to it, as a
    /// second plant reaching the run would.
    fn second_plant(run: &Run) -> Result<Self::Plant, TransportError> {
        let opts = cosim_common::transport::ZenohOptions {
            connect: vec![run.endpoint.clone()],
            ..Default::default()
        };
        Self::Plant::open(&run.id, &Tuning::default(), &opts)
    }
}

fn dead_nodes_named<S: Service>(name: &str) -> usize {
    use iceoryx2::node::NodeView;
    use iceoryx2::prelude::{CallbackProgression, Node, NodeState};
    let mut n = 0;
    Node::<S>::list(cosim_common::transport::iox2::iox2_config(), |state| {
        if let NodeState::Dead(view) = &state {
            if view
                .details()
                .as_ref()
                .is_some_and(|d| d.name().as_str() == name)
            {
                n += 1;
            }
        }
        CallbackProgression::Continue
    })
    .expect("node list");
    n
}

fn plant_hello() -> Header {
    Header {
        protocol: PROTOCOL_VERSION,
        kind: MsgKind::Hello as u32,
        step: 0,
        dof: 7,
        task_dim: 3,
        dt_ns: 1_000_000,
        model_hash: 0x1234_5678_9abc_def0,
        run_token: 0x5eed_0003,
        controller_token: 0,
    }
}

fn controller_hello() -> Header {
    // Different from the plant's in one field, to see that each side gets the other's header.
    Header {
        model_hash: 0x0fed_cba9_8765_4321,
        run_token: 0,
        controller_token: 0xc0de_0003,
        ..plant_hello()
    }
}

fn kind(h: &Header) -> Option<MsgKind> {
    MsgKind::from_u32(h.kind)
}

/// The plant half of a lockstep session: handshake, `steps` steps, End. `offset` is added to
/// q[0] so that concurrent sessions can tell their messages apart. Returns the time the steps
/// took.
fn plant_session<L: Link>(
    run: &Run,
    tuning: &Tuning,
    steps: u64,
    offset: f64,
) -> Result<Duration, TransportError> {
    let deadline = Instant::now() + GENEROUS;
    let hello = plant_hello();
    let mut link = L::plant(run, tuning)?;
    let peer = link.connect(&PlantState::zeroed(hello), deadline)?.header;
    assert_eq!(kind(&peer), Some(MsgKind::Hello));
    // The controller's Hello, answering this plant's run token.
    assert_eq!(
        peer,
        Header {
            run_token: hello.run_token,
            ..controller_hello()
        }
    );
    let id = &run.id;
    let t0 = Instant::now();
    for k in 0..steps {
        let mut state = PlantState::zeroed(Header::with(&hello, MsgKind::Step, k));
        state.q[0] = offset + k as f64;
        link.send_state(&state)?;
        loop {
            let cmd = link.recv_command(deadline)?;
            match kind(&cmd.header) {
                // The controller answers every Hello the plant sent before seeing the reply.
                Some(MsgKind::Hello) => continue,
                Some(MsgKind::Step) => {
                    assert_eq!(cmd.header.step, k, "run {id}: command for the wrong step");
                    assert_eq!(
                        cmd.tau[0],
                        2.0 * (offset + k as f64),
                        "run {id}: wrong torque at step {k}"
                    );
                    break;
                }
                other => panic!("run {id}: unexpected command kind {other:?} at step {k}"),
            }
        }
    }
    let took = t0.elapsed();
    link.send_state(&PlantState::zeroed(Header::with(
        &hello,
        MsgKind::End,
        steps,
    )))?;
    Ok(took)
}

/// The controller half: handshake, answer Step k with tau[0] = 2·q[0], stop at End. Returns the
/// number of steps answered.
fn controller_session<L: Link>(
    run: &Run,
    tuning: &Tuning,
    offset: f64,
) -> Result<u64, TransportError> {
    let deadline = Instant::now() + GENEROUS;
    let hello = controller_hello();
    let mut link = L::controller(run, tuning)?;
    let peer = link.connect(&JointCommand::zeroed(hello), deadline)?.header;
    assert_eq!(kind(&peer), Some(MsgKind::Hello));
    assert_eq!(peer, plant_hello());
    let id = &run.id;
    let mut answered = 0;
    loop {
        let state = link.recv_state(deadline)?;
        match kind(&state.header) {
            Some(MsgKind::Step) => {
                let k = state.header.step;
                assert_eq!(k, answered, "run {id}: steps out of order");
                assert_eq!(
                    state.q[0] - offset,
                    k as f64,
                    "run {id}: state of another run?"
                );
                let mut cmd = JointCommand::zeroed(Header::with(&hello, MsgKind::Step, k));
                cmd.tau[0] = 2.0 * state.q[0];
                link.send_command(&cmd)?;
                answered += 1;
            }
            Some(MsgKind::End) => return Ok(answered),
            other => panic!("run {id}: unexpected state kind {other:?}"),
        }
    }
}

/// Runs a plant and a controller thread, waiting as `plant_wait` and `controller_wait` say;
/// the second starts 200 ms after the first.
fn lockstep_with<L: Link>(
    run: &Run,
    steps: u64,
    offset: f64,
    plant_first: bool,
    plant_wait: WaitStrategy,
    controller_wait: WaitStrategy,
) -> Duration {
    let (plant, controller) = {
        let (r1, r2) = (run.clone(), run.clone());
        let start_plant =
            move || plant_session::<L>(&r1, &Tuning::with_wait(plant_wait), steps, offset);
        let start_controller =
            move || controller_session::<L>(&r2, &Tuning::with_wait(controller_wait), offset);
        if plant_first {
            let p = thread::spawn(start_plant);
            thread::sleep(Duration::from_millis(200));
            (p, thread::spawn(start_controller))
        } else {
            let c = thread::spawn(start_controller);
            thread::sleep(Duration::from_millis(200));
            (thread::spawn(start_plant), c)
        }
    };
    let took = plant.join().expect("plant thread panicked");
    let answered = controller.join().expect("controller thread panicked");
    let took = took.unwrap_or_else(|e| panic!("plant failed: {e}"));
    let answered = answered.unwrap_or_else(|e| panic!("controller failed: {e}"));
    assert_eq!(answered, steps);
    eprintln!(
        "{}: {steps} lockstep steps in {:.1} ms ({:.1} µs per round trip)",
        run.id,
        took.as_secs_f64() * 1e3,
        took.as_secs_f64() * 1e6 / steps as f64
    );
    took
}

fn lockstep<L: Link>(run: &Run, steps: u64, offset: f64, plant_first: bool) -> Duration {
    let w = WaitStrategy::default();
    lockstep_with::<L>(run, steps, offset, plant_first, w, w)
}

fn every_wait_strategy_keeps_lockstep<L: Link>() {
    use WaitStrategy::{Block, Hybrid, Spin};
    for (p, c) in [
        (Spin, Spin),
        (Hybrid, Hybrid),
        (Block, Block),
        (Spin, Block),
        (Block, Spin),
    ] {
        lockstep_with::<L>(&Run::new("w"), 100, 0.0, true, p, c);
    }
}

fn concurrent_runs_are_isolated<L: Link>() {
    let (a, b) = (Run::new("ca"), Run::new("cb"));
    let ta = thread::spawn(move || lockstep::<L>(&a, 300, 0.0, true));
    let tb = thread::spawn(move || lockstep::<L>(&b, 300, 1.0e6, false));
    ta.join().expect("run a failed");
    tb.join().expect("run b failed");
}

fn connect_times_out<L: Link>() {
    let wait = Duration::from_millis(300);

    let mut plant = L::plant(&Run::new("tp"), &Tuning::default()).expect("open plant");
    let t0 = Instant::now();
    match plant.connect(&PlantState::zeroed(plant_hello()), t0 + wait) {
        Err(TransportError::Timeout {
            peer: Role::Controller,
            waited_ms,
            ..
        }) => assert!(waited_ms >= 300, "waited only {waited_ms} ms"),
        other => panic!("expected a Timeout naming the controller, got {other:?}"),
    }
    assert!(
        t0.elapsed() < wait + Duration::from_secs(2),
        "{:?}",
        t0.elapsed()
    );

    let mut controller =
        L::controller(&Run::new("tc"), &Tuning::default()).expect("open controller");
    let t0 = Instant::now();
    match controller.connect(&JointCommand::zeroed(controller_hello()), t0 + wait) {
        Err(
            e @ TransportError::Timeout {
                peer: Role::Plant, ..
            },
        ) => assert!(e.to_string().contains("plant"), "{e}"),
        other => panic!("expected a Timeout naming the plant, got {other:?}"),
    }
    assert!(
        t0.elapsed() < wait + Duration::from_secs(2),
        "{:?}",
        t0.elapsed()
    );
}

/// After the handshake both sides stay silent: each one's wait for the next message ends at
/// its deadline with a timeout naming the other (both are alive throughout).
fn a_silent_peer_times_out_a_step<L: Link>() {
    let run = Run::new("s");
    let wait = Duration::from_millis(300);
    let both_checked = Arc::new(Barrier::new(2));
    let controller = {
        let (run, both_checked) = (run.clone(), Arc::clone(&both_checked));
        thread::spawn(move || -> Result<(), TransportError> {
            let mut link = L::controller(&run, &Tuning::default())?;
            link.connect(
                &JointCommand::zeroed(controller_hello()),
                Instant::now() + GENEROUS,
            )?;
            let t0 = Instant::now();
            let r = link.recv_state(t0 + wait);
            both_checked.wait();
            match r {
                Err(TransportError::Timeout {
                    peer: Role::Plant,
                    waited_ms,
                    ..
                }) => assert!(waited_ms >= 300, "waited only {waited_ms} ms"),
                other => panic!("controller: expected a Timeout naming the plant, got {other:?}"),
            }
            Ok(())
        })
    };
    let mut plant = L::plant(&run, &Tuning::default()).expect("open plant");
    plant
        .connect(
            &PlantState::zeroed(plant_hello()),
            Instant::now() + GENEROUS,
        )
        .expect("connect");
    let t0 = Instant::now();
    let r = loop {
        match plant.recv_command(t0 + wait) {
            // Replies to Hellos sent before the first reply arrived.
            Ok(cmd) if kind(&cmd.header) == Some(MsgKind::Hello) => continue,
            other => break other,
        }
    };
    both_checked.wait();
    match r {
        Err(TransportError::Timeout {
            peer: Role::Controller,
            waited_ms,
            ..
        }) => assert!(waited_ms >= 300, "waited only {waited_ms} ms"),
        other => panic!("plant: expected a Timeout naming the controller, got {other:?}"),
    }
    controller
        .join()
        .expect("controller panicked")
        .expect("controller failed");
}

/// The controller answers 10 steps and then drops its link; the plant's next `recv_command`
/// must end promptly with `PeerGone`.
fn controller_vanishes<L: Link>() {
    let run = Run::new("v");
    let r = run.clone();
    let controller = thread::spawn(move || -> Result<(), TransportError> {
        let deadline = Instant::now() + GENEROUS;
        let hello = controller_hello();
        let mut link = L::controller(&r, &Tuning::default())?;
        link.connect(&JointCommand::zeroed(hello), deadline)?;
        for _ in 0..10 {
            let state = link.recv_state(deadline)?;
            let cmd = JointCommand::zeroed(Header::with(&hello, MsgKind::Step, state.header.step));
            link.send_command(&cmd)?;
        }
        // Take state 10 but never answer it, then leave.
        link.recv_state(deadline)?;
        Ok(())
    });

    let deadline = Instant::now() + GENEROUS;
    let hello = plant_hello();
    let mut plant = L::plant(&run, &Tuning::default()).expect("open plant");
    plant
        .connect(&PlantState::zeroed(hello), deadline)
        .expect("connect");
    for k in 0..=10 {
        plant
            .send_state(&PlantState::zeroed(Header::with(&hello, MsgKind::Step, k)))
            .expect("send");
        if k == 10 {
            break;
        }
        loop {
            let cmd = plant.recv_command(deadline).expect("command");
            if kind(&cmd.header) == Some(MsgKind::Step) {
                assert_eq!(cmd.header.step, k);
                break;
            }
        }
    }
    controller
        .join()
        .expect("controller panicked")
        .expect("controller failed");

    let t0 = Instant::now();
    let result = loop {
        match plant.recv_command(deadline) {
            Ok(cmd) if kind(&cmd.header) == Some(MsgKind::Hello) => continue,
            other => break other,
        }
    };
    let took = t0.elapsed();
    match result {
        Err(TransportError::PeerGone {
            peer: Role::Controller,
            ref detail,
            ..
        }) => eprintln!("{}: PeerGone after {took:?}: {detail}", run.id),
        other => panic!("expected PeerGone naming the controller, got {other:?}"),
    }
}

/// The plant drops its link after the handshake; the controller's `recv_state` must end with
/// `PeerGone`.
fn plant_vanishes<L: Link>() {
    let run = Run::new("pv");
    let r = run.clone();
    let plant = thread::spawn(move || -> Result<(), TransportError> {
        let mut link = L::plant(&r, &Tuning::default())?;
        link.connect(
            &PlantState::zeroed(plant_hello()),
            Instant::now() + GENEROUS,
        )?;
        Ok(())
    });
    let deadline = Instant::now() + GENEROUS;
    let mut controller = L::controller(&run, &Tuning::default()).expect("open controller");
    controller
        .connect(&JointCommand::zeroed(controller_hello()), deadline)
        .expect("connect");
    plant.join().expect("plant panicked").expect("plant failed");
    match controller.recv_state(deadline) {
        Err(TransportError::PeerGone {
            peer: Role::Plant, ..
        }) => {}
        other => panic!("expected PeerGone naming the plant, got {other:?}"),
    }
}

fn run_id_can_be_reused<L: Link>() {
    let run = Run::new("r");
    for (i, plant_first) in [true, false, true].into_iter().enumerate() {
        lockstep::<L>(&run, 50, i as f64 * 1000.0, plant_first);
    }
}

/// A plant `Hello` after the handshake is answered by `recv_state` (not returned to the
/// caller), and an `Abort` command reaches the plant.
fn repeated_hello_and_abort<L: Link>() {
    let run = Run::new("h");
    let r = run.clone();
    let controller = thread::spawn(move || -> Result<PlantState, TransportError> {
        let deadline = Instant::now() + GENEROUS;
        let hello = controller_hello();
        let mut link = L::controller(&r, &Tuning::default())?;
        link.connect(&JointCommand::zeroed(hello), deadline)?;
        let state = link.recv_state(deadline)?;
        link.send_command(&JointCommand::zeroed(Header::with(
            &hello,
            MsgKind::Abort,
            state.header.step,
        )))?;
        Ok(state)
    });

    let deadline = Instant::now() + GENEROUS;
    let hello = plant_hello();
    let mut plant = L::plant(&run, &Tuning::default()).expect("open plant");
    plant
        .connect(&PlantState::zeroed(hello), deadline)
        .expect("connect");
    plant
        .send_state(&PlantState::zeroed(hello))
        .expect("send hello again");
    plant
        .send_state(&PlantState::zeroed(Header::with(&hello, MsgKind::Step, 0)))
        .expect("send step");
    let mut hello_replies = 0;
    let abort = loop {
        let cmd = plant.recv_command(deadline).expect("command");
        match kind(&cmd.header) {
            Some(MsgKind::Hello) => hello_replies += 1,
            _ => break cmd,
        }
    };
    assert!(hello_replies >= 1, "the repeated Hello was not answered");
    assert_eq!(kind(&abort.header), Some(MsgKind::Abort));
    assert_eq!(abort.header.step, 0);
    let seen = controller
        .join()
        .expect("controller panicked")
        .expect("controller failed");
    assert_eq!(kind(&seen.header), Some(MsgKind::Step));
}

fn invalid_run_ids_are_rejected<L: Link>() {
    let long = "x".repeat(MAX_RUN_ID_LEN + 1);
    for bad in ["", "a/b", "with space", "dot.ted", "k*y", &long] {
        let run = Run {
            id: bad.to_owned(),
            endpoint: Run::new("x").endpoint,
        };
        match L::plant(&run, &Tuning::default()) {
            Err(TransportError::InvalidRunId { run, .. }) => assert_eq!(run, bad),
            other => panic!("{bad:?}: expected InvalidRunId, got {:?}", other.err()),
        }
        assert!(
            matches!(
                L::controller(&run, &Tuning::default()),
                Err(TransportError::InvalidRunId { .. })
            ),
            "{bad:?}"
        );
    }
}

/// A second plant of a run that has one is refused when it opens, naming the run, and the
/// first goes on.
fn a_second_plant_is_refused<L: Link>() {
    let run = Run::new("d");
    let controller = {
        let run = run.clone();
        thread::spawn(move || controller_session::<L>(&run, &Tuning::default(), 0.0))
    };
    let deadline = Instant::now() + GENEROUS;
    let hello = plant_hello();
    let mut first = L::plant(&run, &Tuning::default()).expect("open the first plant");
    first
        .connect(&PlantState::zeroed(hello), deadline)
        .expect("connect");
    match L::second_plant(&run) {
        Err(e @ TransportError::Setup { .. }) => {
            let text = e.to_string();
            assert!(
                text.contains(&run.id) && text.contains("already has a plant"),
                "{text}"
            );
        }
        other => panic!("expected the second plant refused, got {:?}", other.err()),
    }
    // The first plant's run goes on and ends.
    let mut state = PlantState::zeroed(Header::with(&hello, MsgKind::Step, 0));
    state.q[0] = 0.0;
    first.send_state(&state).expect("send");
    loop {
        let cmd = first.recv_command(deadline).expect("command");
        if kind(&cmd.header) == Some(MsgKind::Step) {
            break;
        }
    }
    first
        .send_state(&PlantState::zeroed(Header::with(&hello, MsgKind::End, 1)))
        .expect("send End");
    assert_eq!(
        controller.join().expect("controller").expect("controller"),
        1
    );
}

/// Runs test `name` of this binary in a child process and returns its stderr; the child must
/// pass.
fn child_stderr(name: &str) -> String {
    let exe = std::env::current_exe().expect("test binary path");
    let out = std::process::Command::new(exe)
        .args(["--exact", name, "--test-threads=1", "--quiet"])
        .env_remove("COSIM_IOX2_LOG")
        .env_remove("IOX2_LOG_LEVEL")
        .env_remove("RUST_LOG")
        .output()
        .expect("run child test");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(
        out.status.success(),
        "child failed: {}\n{stderr}",
        String::from_utf8_lossy(&out.stdout)
    );
    stderr
}

/// Helper run in a child process by the kill tests: a plant that connects, publishes Step 0
/// and then idles until it is killed (or gives up after 20 s). Does nothing when run directly.
fn child_plant<L: Link>() {
    let Some(run) = Run::from_env() else {
        return;
    };
    let hello = plant_hello();
    let mut link = L::plant(&run, &Tuning::default()).expect("child: open");
    link.connect(&PlantState::zeroed(hello), Instant::now() + GENEROUS)
        .expect("child: connect");
    link.send_state(&PlantState::zeroed(Header::with(&hello, MsgKind::Step, 0)))
        .expect("child: send");
    thread::sleep(Duration::from_secs(20));
}

/// Kills a child process when dropped, so that a failing test leaves none behind.
struct ChildPlant(std::process::Child);

impl ChildPlant {
    fn spawn(helper: &str, run: &Run) -> ChildPlant {
        ChildPlant(
            std::process::Command::new(std::env::current_exe().expect("test binary path"))
                .args(["--exact", helper, "--ignored", "--quiet"])
                .env(CHILD_RUN_ENV, &run.id)
                .env(CHILD_ENDPOINT_ENV, &run.endpoint)
                .stdout(std::process::Stdio::null())
                .spawn()
                .expect("spawn child plant"),
        )
    }

    fn kill(&mut self) {
        self.0.kill().expect("SIGKILL the child");
        self.0.wait().expect("reap the child");
    }
}

impl Drop for ChildPlant {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A SIGKILLed plant process is reported as `PeerGone` by the waiting controller, and the run
/// id works again right away.
fn killed_plant_is_detected_and_run_id_reusable<L: Link>(helper: &str) {
    let run = Run::new("k");
    let mut child = ChildPlant::spawn(helper, &run);
    {
        let deadline = Instant::now() + GENEROUS;
        let mut controller = L::controller(&run, &Tuning::default()).expect("open controller");
        controller
            .connect(&JointCommand::zeroed(controller_hello()), deadline)
            .expect("connect with the child plant");
        let state = loop {
            let s = controller.recv_state(deadline).expect("step 0");
            if kind(&s.header) != Some(MsgKind::Hello) {
                break s;
            }
        };
        assert_eq!(kind(&state.header), Some(MsgKind::Step));
        child.kill();
        let t0 = Instant::now();
        match controller.recv_state(deadline) {
            Err(TransportError::PeerGone {
                peer: Role::Plant,
                detail,
                ..
            }) => eprintln!("{}: PeerGone after {:?}: {detail}", run.id, t0.elapsed()),
            other => panic!("expected PeerGone naming the plant, got {other:?}"),
        }
    }
    L::assert_nothing_left_of_a_killed_plant(&run);
    lockstep::<L>(&run, 100, 0.0, true);
}

/// Both sides gone, one of them SIGKILLed without anybody noticing: opening the run id again
/// finds nothing of the dead process in the way, and the new session works.
fn run_id_reusable_after_unnoticed_kill<L: Link>(helper: &str) {
    let run = Run::new("ku");
    let mut child = ChildPlant::spawn(helper, &run);
    {
        let deadline = Instant::now() + GENEROUS;
        let mut controller = L::controller(&run, &Tuning::default()).expect("open controller");
        controller
            .connect(&JointCommand::zeroed(controller_hello()), deadline)
            .expect("connect with the child plant");
        child.kill();
    }
    {
        // Another test's link may already have cleaned up after the child; either way, after
        // opening a link no trace of it may remain.
        let _plant = L::plant(&run, &Tuning::default()).expect("reopen");
        L::assert_nothing_left_of_a_killed_plant(&run);
    }
    lockstep::<L>(&run, 100, 0.0, false);
}

/// The behaviours every link has, for link type `$link`, in module `$name`; `$extra` are
/// further tests of the module (those needing two processes).
macro_rules! link_suite {
    ($name:ident, $link:ty) => {
        link_suite!($name, $link, {});
    };
    ($name:ident, $link:ty, { $($extra:tt)* }) => {
        mod $name {
            use super::*;

            type L = $link;

            #[test]
            fn lockstep_holds_with_the_controller_started_first() {
                lockstep::<L>(&Run::new("lc"), 1000, 0.0, false);
            }

            #[test]
            fn lockstep_holds_with_the_plant_started_first() {
                lockstep::<L>(&Run::new("lp"), 1000, 0.0, true);
            }

            #[test]
            fn lockstep_holds_under_every_wait_strategy_on_either_side() {
                every_wait_strategy_keeps_lockstep::<L>();
            }

            #[test]
            fn concurrent_runs_do_not_see_each_other() {
                concurrent_runs_are_isolated::<L>();
            }

            #[test]
            fn a_connect_without_a_peer_times_out_naming_the_missing_side() {
                connect_times_out::<L>();
            }

            #[test]
            fn a_silent_peer_times_out_the_wait_for_the_next_message_naming_it() {
                a_silent_peer_times_out_a_step::<L>();
            }

            #[test]
            fn a_controller_that_leaves_is_reported_gone_to_the_plant() {
                controller_vanishes::<L>();
            }

            #[test]
            fn a_plant_that_leaves_is_reported_gone_to_the_controller() {
                plant_vanishes::<L>();
            }

            #[test]
            fn a_run_id_works_again_after_its_run_ended() {
                run_id_can_be_reused::<L>();
            }

            #[test]
            fn a_repeated_hello_is_answered_again_and_an_abort_reaches_the_plant() {
                repeated_hello_and_abort::<L>();
            }

            #[test]
            fn invalid_run_ids_are_refused_before_anything_is_opened() {
                invalid_run_ids_are_rejected::<L>();
            }

            #[test]
            fn a_second_plant_of_a_run_is_refused_and_the_first_goes_on() {
                a_second_plant_is_refused::<L>();
            }

            /// A run prints nothing on stderr: no "no config file" warning of iceoryx2, no
            /// log line of Zenoh, nothing at all at the default log levels.
            #[test]
            fn the_link_prints_nothing_on_stderr() {
                // With output capture on, the child test's own eprintln! is captured by
                // libtest; anything left on stderr comes from the transport.
                let stderr = child_stderr(concat!(
                    stringify!($name),
                    "::lockstep_holds_with_the_plant_started_first"
                ));
                assert!(stderr.trim().is_empty(), "unexpected stderr output:\n{stderr}");
            }

            $($extra)*
        }
    };
}

/// The tests with the plant in a child process, for the links between processes.
macro_rules! process_tests {
    ($name:ident) => {
        const CHILD_PLANT: &str = concat!(stringify!($name), "::sigkill_child_plant");

        #[test]
        #[ignore = "helper process for the kill tests"]
        fn sigkill_child_plant() {
            child_plant::<L>();
        }

        #[test]
        fn a_killed_plant_process_is_reported_gone_and_its_run_id_works_again() {
            killed_plant_is_detected_and_run_id_reusable::<L>(CHILD_PLANT);
        }

        #[test]
        fn a_run_id_works_again_after_a_kill_nobody_noticed() {
            run_id_reusable_after_unnoticed_kill::<L>(CHILD_PLANT);
        }
    };
}

// Between threads. No process tests: a `local::Service` lives in one process, so a plant in
// a child process could not reach it (and a thread cannot be killed alone).
link_suite!(iceoryx2_local, Iox2<local::Service>);

link_suite!(iceoryx2_ipc, Iox2<ipc::Service>, {
    process_tests!(iceoryx2_ipc);
});

#[cfg(feature = "zenoh")]
link_suite!(zenoh, Zenoh, {
    process_tests!(zenoh);
});

/// Manual cross-language check: a Rust plant (ipc) doing 1000 lockstep steps with whatever
/// controller serves run `$COSIM_IOX2_TEST_CHILD_RUN` (e.g. one written from
/// `docs/protocol.md` with the Python bindings, which speak iceoryx2 only). The controller
/// must send the header of `controller_hello()` in its Hello and answer Step k with
/// tau[0] = 2·q[0].
/// Run: `COSIM_IOX2_TEST_CHILD_RUN=<run> cargo test -p cosim-common --test links --
/// --ignored --exact external_controller_plant --nocapture`. Does nothing without the variable.
#[test]
#[ignore = "needs an external controller process"]
fn external_controller_plant() {
    let Some(run) = Run::from_env() else {
        return;
    };
    let took = plant_session::<Iox2<ipc::Service>>(&run, &Tuning::default(), 1000, 0.0)
        .unwrap_or_else(|e| panic!("plant failed: {e}"));
    eprintln!(
        "{}: 1000 steps with the external controller in {took:?}",
        run.id
    );
}

/// The byte layout tables of docs/protocol.md, field by field.
#[test]
fn wire_layout_matches_protocol_doc() {
    use core::mem::{align_of, offset_of, size_of};
    assert_eq!((size_of::<Header>(), align_of::<Header>()), (56, 8));
    let header = [
        offset_of!(Header, protocol),
        offset_of!(Header, kind),
        offset_of!(Header, step),
        offset_of!(Header, dof),
        offset_of!(Header, task_dim),
        offset_of!(Header, dt_ns),
        offset_of!(Header, model_hash),
        offset_of!(Header, run_token),
        offset_of!(Header, controller_token),
    ];
    assert_eq!(header, [0, 4, 8, 16, 20, 24, 32, 40, 48]);

    assert_eq!(
        (size_of::<PlantState>(), align_of::<PlantState>()),
        (440, 8)
    );
    let state = [
        offset_of!(PlantState, header),
        offset_of!(PlantState, q),
        offset_of!(PlantState, qd),
        offset_of!(PlantState, tau_applied),
    ];
    assert_eq!(state, [0, 56, 184, 312]);

    assert_eq!(
        (size_of::<JointCommand>(), align_of::<JointCommand>()),
        (568, 8)
    );
    let command = [
        offset_of!(JointCommand, header),
        offset_of!(JointCommand, saturated),
        offset_of!(JointCommand, flags),
        offset_of!(JointCommand, tau),
        offset_of!(JointCommand, tau_raw),
        offset_of!(JointCommand, p_d),
        offset_of!(JointCommand, v_d),
        offset_of!(JointCommand, vnull_d),
        offset_of!(JointCommand, task_residual),
        offset_of!(JointCommand, task_scale),
        offset_of!(JointCommand, iterations),
        offset_of!(JointCommand, compute_ns),
    ];
    assert_eq!(
        command,
        [0, 56, 60, 64, 192, 320, 368, 416, 544, 552, 560, 564]
    );
    assert_eq!(
        [
            MsgKind::Hello as u32,
            MsgKind::Step as u32,
            MsgKind::End as u32,
            MsgKind::Abort as u32
        ],
        [1, 2, 3, 4]
    );
}
