//! Integration tests of the iceoryx2 links (`cosim_common::transport::iox2`).
//!
//! Plant and controller run in two threads of this process, over `local::Service` and over
//! `ipc::Service`. Every test uses its own run id (process id + counter), so tests running in
//! parallel, or a second `cargo test` at the same time, never share services. Every wait has a
//! deadline, so a broken link fails a test instead of hanging it.

use std::sync::atomic::{AtomicU32, Ordering};
use std::thread;
use std::time::{Duration, Instant};

use cosim_common::msg::{Header, JointCommand, MsgKind, PlantState, PROTOCOL_VERSION};
use cosim_common::transport::iox2::{Iox2ControllerLink, Iox2Names, Iox2PlantLink, MAX_RUN_ID_LEN};
use cosim_common::transport::{ControllerLink, PlantLink, Role, TransportError};
use iceoryx2::prelude::{ipc, local};
use iceoryx2::service::Service;

/// Upper bound of any single test phase.
const GENEROUS: Duration = Duration::from_secs(10);

fn unique_run(tag: &str) -> String {
    static COUNTER: AtomicU32 = AtomicU32::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let run = format!("t{}-{tag}-{n}", std::process::id());
    assert!(run.len() <= MAX_RUN_ID_LEN, "test run id too long: {run}");
    run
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

/// A Hello message of either side with `h` as its header and nothing else.
trait FromHeader {
    fn from_header(h: Header) -> Self;
}
impl FromHeader for PlantState {
    fn from_header(h: Header) -> Self {
        PlantState::zeroed(h)
    }
}
impl FromHeader for JointCommand {
    fn from_header(h: Header) -> Self {
        JointCommand::zeroed(h)
    }
}
fn wrap<M: FromHeader>(h: Header) -> M {
    M::from_header(h)
}

fn kind(h: &Header) -> Option<MsgKind> {
    MsgKind::from_u32(h.kind)
}

/// The plant half of a lockstep session: handshake, `steps` steps, End. `offset` is added to
/// q[0] so that concurrent sessions can tell their messages apart. Returns the time the steps
/// took.
fn plant_session<S: Service>(
    run: &str,
    steps: u64,
    offset: f64,
) -> Result<Duration, TransportError> {
    let deadline = Instant::now() + GENEROUS;
    let hello = plant_hello();
    let mut link = Iox2PlantLink::<S>::open(run)?;
    let peer = link.connect(&wrap(hello), deadline)?.header;
    assert_eq!(kind(&peer), Some(MsgKind::Hello));
    // The controller's Hello, answering this plant's run token.
    assert_eq!(
        peer,
        Header {
            run_token: hello.run_token,
            ..controller_hello()
        }
    );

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
                    assert_eq!(cmd.header.step, k, "run {run}: command for the wrong step");
                    assert_eq!(
                        cmd.tau[0],
                        2.0 * (offset + k as f64),
                        "run {run}: wrong torque at step {k}"
                    );
                    break;
                }
                other => panic!("run {run}: unexpected command kind {other:?} at step {k}"),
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
fn controller_session<S: Service>(run: &str, offset: f64) -> Result<u64, TransportError> {
    let deadline = Instant::now() + GENEROUS;
    let hello = controller_hello();
    let mut link = Iox2ControllerLink::<S>::open(run)?;
    let peer = link.connect(&wrap(hello), deadline)?.header;
    assert_eq!(kind(&peer), Some(MsgKind::Hello));
    assert_eq!(peer, plant_hello());

    let mut answered = 0;
    loop {
        let state = link.recv_state(deadline)?;
        match kind(&state.header) {
            Some(MsgKind::Step) => {
                let k = state.header.step;
                assert_eq!(k, answered, "run {run}: steps out of order");
                assert_eq!(
                    state.q[0] - offset,
                    k as f64,
                    "run {run}: state of another run?"
                );
                let mut cmd = JointCommand::zeroed(Header::with(&hello, MsgKind::Step, k));
                cmd.tau[0] = 2.0 * state.q[0];
                link.send_command(&cmd)?;
                answered += 1;
            }
            Some(MsgKind::End) => return Ok(answered),
            other => panic!("run {run}: unexpected state kind {other:?}"),
        }
    }
}

/// Runs a plant and a controller thread; the second starts 200 ms after the first.
fn lockstep<S: Service>(run: &str, steps: u64, offset: f64, plant_first: bool) -> Duration {
    let (plant, controller) = {
        let (r1, r2) = (run.to_owned(), run.to_owned());
        let start_plant = move || plant_session::<S>(&r1, steps, offset);
        let start_controller = move || controller_session::<S>(&r2, offset);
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
        "{run}: {steps} lockstep steps in {:.1} ms ({:.1} µs per round trip)",
        took.as_secs_f64() * 1e3,
        took.as_secs_f64() * 1e6 / steps as f64
    );
    took
}

#[test]
fn local_lockstep_controller_first() {
    lockstep::<local::Service>(&unique_run("lc"), 1000, 0.0, false);
}

#[test]
fn local_lockstep_plant_first() {
    lockstep::<local::Service>(&unique_run("lp"), 1000, 0.0, true);
}

#[test]
fn ipc_lockstep_controller_first() {
    lockstep::<ipc::Service>(&unique_run("ic"), 1000, 0.0, false);
}

#[test]
fn ipc_lockstep_plant_first() {
    lockstep::<ipc::Service>(&unique_run("ip"), 1000, 0.0, true);
}

fn concurrent_runs_are_isolated<S: Service>(tag: &str) {
    let (a, b) = (unique_run(tag), unique_run(tag));
    let ta = thread::spawn(move || lockstep::<S>(&a, 300, 0.0, true));
    let tb = thread::spawn(move || lockstep::<S>(&b, 300, 1.0e6, false));
    ta.join().expect("run a failed");
    tb.join().expect("run b failed");
}

#[test]
fn local_concurrent_runs_are_isolated() {
    concurrent_runs_are_isolated::<local::Service>("li");
}

#[test]
fn ipc_concurrent_runs_are_isolated() {
    concurrent_runs_are_isolated::<ipc::Service>("ii");
}

fn connect_times_out<S: Service>(tag: &str) {
    let wait = Duration::from_millis(300);

    let run = unique_run(tag);
    let mut plant = Iox2PlantLink::<S>::open(&run).expect("open plant");
    let t0 = Instant::now();
    match plant.connect(&wrap(plant_hello()), t0 + wait) {
        Err(TransportError::Timeout {
            peer: Role::Controller,
            waited_ms,
            ..
        }) => assert!(waited_ms >= 300, "waited only {waited_ms} ms"),
        other => panic!("expected a Timeout naming the controller, got {other:?}"),
    }

    let run = unique_run(tag);
    let mut controller = Iox2ControllerLink::<S>::open(&run).expect("open controller");
    let t0 = Instant::now();
    match controller.connect(&wrap(controller_hello()), t0 + wait) {
        Err(
            e @ TransportError::Timeout {
                peer: Role::Plant, ..
            },
        ) => assert!(e.to_string().contains("plant"), "{e}"),
        other => panic!("expected a Timeout naming the plant, got {other:?}"),
    }
}

#[test]
fn local_connect_times_out() {
    connect_times_out::<local::Service>("lt");
}

#[test]
fn ipc_connect_times_out() {
    connect_times_out::<ipc::Service>("it");
}

/// The controller answers 10 steps and then drops its link; the plant's next `recv_command`
/// must end promptly with `PeerGone`.
fn controller_vanishes<S: Service>(tag: &str) {
    let run = unique_run(tag);
    let r = run.clone();
    let controller = thread::spawn(move || -> Result<(), TransportError> {
        let deadline = Instant::now() + GENEROUS;
        let hello = controller_hello();
        let mut link = Iox2ControllerLink::<S>::open(&r)?;
        link.connect(&wrap(hello), deadline)?;
        for _ in 0..10 {
            let state = link.recv_state(deadline)?;
            let cmd = JointCommand::zeroed(Header::with(&hello, MsgKind::Step, state.header.step));
            link.send_command(&cmd)?;
        }
        // Take state 10 but never answer it, then leave (drops the node).
        link.recv_state(deadline)?;
        Ok(())
    });

    let deadline = Instant::now() + GENEROUS;
    let hello = plant_hello();
    let mut plant = Iox2PlantLink::<S>::open(&run).expect("open plant");
    plant.connect(&wrap(hello), deadline).expect("connect");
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
        }) => eprintln!("{run}: PeerGone after {took:?}: {detail}"),
        other => panic!("expected PeerGone naming the controller, got {other:?}"),
    }
}

#[test]
fn local_controller_vanishing_is_detected() {
    controller_vanishes::<local::Service>("lv");
}

#[test]
fn ipc_controller_vanishing_is_detected() {
    controller_vanishes::<ipc::Service>("iv");
}

/// The plant drops its link after the handshake; the controller's `recv_state` must end with
/// `PeerGone`.
fn plant_vanishes<S: Service>(tag: &str) {
    let run = unique_run(tag);
    let r = run.clone();
    let plant = thread::spawn(move || -> Result<(), TransportError> {
        let mut link = Iox2PlantLink::<S>::open(&r)?;
        link.connect(&wrap(plant_hello()), Instant::now() + GENEROUS)?;
        Ok(())
    });
    let deadline = Instant::now() + GENEROUS;
    let mut controller = Iox2ControllerLink::<S>::open(&run).expect("open controller");
    controller
        .connect(&wrap(controller_hello()), deadline)
        .expect("connect");
    plant.join().expect("plant panicked").expect("plant failed");
    match controller.recv_state(deadline) {
        Err(TransportError::PeerGone {
            peer: Role::Plant, ..
        }) => {}
        other => panic!("expected PeerGone naming the plant, got {other:?}"),
    }
}

#[test]
fn local_plant_vanishing_is_detected() {
    plant_vanishes::<local::Service>("lpv");
}

#[test]
fn ipc_plant_vanishing_is_detected() {
    plant_vanishes::<ipc::Service>("ipv");
}

fn run_id_can_be_reused<S: Service>(tag: &str) {
    let run = unique_run(tag);
    for (i, plant_first) in [true, false, true].into_iter().enumerate() {
        lockstep::<S>(&run, 50, i as f64 * 1000.0, plant_first);
    }
}

#[test]
fn local_run_id_can_be_reused() {
    run_id_can_be_reused::<local::Service>("lr");
}

#[test]
fn ipc_run_id_can_be_reused() {
    run_id_can_be_reused::<ipc::Service>("ir");
}

/// A plant `Hello` after the handshake is answered by `recv_state` (not returned to the
/// caller), and an `Abort` command reaches the plant.
fn repeated_hello_and_abort<S: Service>(tag: &str) {
    let run = unique_run(tag);
    let r = run.clone();
    let controller = thread::spawn(move || -> Result<PlantState, TransportError> {
        let deadline = Instant::now() + GENEROUS;
        let hello = controller_hello();
        let mut link = Iox2ControllerLink::<S>::open(&r)?;
        link.connect(&wrap(hello), deadline)?;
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
    let mut plant = Iox2PlantLink::<S>::open(&run).expect("open plant");
    plant.connect(&wrap(hello), deadline).expect("connect");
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

#[test]
fn local_repeated_hello_and_abort() {
    repeated_hello_and_abort::<local::Service>("lh");
}

#[test]
fn ipc_repeated_hello_and_abort() {
    repeated_hello_and_abort::<ipc::Service>("ih");
}

#[test]
fn invalid_run_ids_are_rejected() {
    for bad in [
        "",
        "a/b",
        "with space",
        "dot.ted",
        &"x".repeat(MAX_RUN_ID_LEN + 1),
    ] {
        match Iox2PlantLink::<local::Service>::open(bad) {
            Err(TransportError::InvalidRunId { run, .. }) => assert_eq!(run, bad),
            other => panic!("{bad:?}: expected InvalidRunId, got {other:?}"),
        }
        assert!(matches!(
            Iox2ControllerLink::<ipc::Service>::open(bad),
            Err(TransportError::InvalidRunId { .. })
        ));
    }
    let names = Iox2Names::new("ok_run-1").expect("valid");
    assert_eq!(names.state, "cosim/ok_run-1/state");
}

/// Runs one ipc test in a child process and checks that iceoryx2 printed nothing on stderr
/// (no "no config file" warning, nothing at all at the default log level).
#[test]
fn iceoryx2_is_silent_on_stderr() {
    let exe = std::env::current_exe().expect("test binary path");
    let out = std::process::Command::new(exe)
        .args([
            "--exact",
            "ipc_lockstep_plant_first",
            "--test-threads=1",
            "--quiet",
        ])
        .env_remove("COSIM_IOX2_LOG")
        .env_remove("IOX2_LOG_LEVEL")
        .output()
        .expect("run child test");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "child failed: {}\n{stderr}",
        String::from_utf8_lossy(&out.stdout)
    );
    // With output capture on, the child test's own eprintln! is captured by libtest; anything
    // left on stderr comes from iceoryx2's logger.
    assert!(
        stderr.trim().is_empty(),
        "unexpected stderr output:\n{stderr}"
    );
}

/// Environment variable through which [`sigkill_child_plant`] receives its run id.
const CHILD_RUN_ENV: &str = "COSIM_IOX2_TEST_CHILD_RUN";

/// Helper run in a child process by the SIGKILL tests: a plant that connects, publishes Step 0
/// and then idles until it is killed (or gives up after 20 s). Does nothing when run directly.
#[test]
#[ignore = "helper process for the SIGKILL tests"]
fn sigkill_child_plant() {
    let Ok(run) = std::env::var(CHILD_RUN_ENV) else {
        return;
    };
    let hello = plant_hello();
    let mut link = Iox2PlantLink::<ipc::Service>::open(&run).expect("child: open");
    link.connect(&wrap(hello), Instant::now() + GENEROUS)
        .expect("child: connect");
    link.send_state(&PlantState::zeroed(Header::with(&hello, MsgKind::Step, 0)))
        .expect("child: send");
    thread::sleep(Duration::from_secs(20));
}

/// Manual cross-language check: a Rust plant (ipc) doing 1000 lockstep steps with whatever
/// controller serves run `$COSIM_IOX2_TEST_CHILD_RUN` (e.g. one written from
/// `docs/protocol.md` with the Python bindings). The controller must send the header of
/// `controller_hello()` in its Hello and answer Step k with tau[0] = 2·q[0].
/// Run: `COSIM_IOX2_TEST_CHILD_RUN=<run> cargo test -p cosim-common --test iox2_link --
/// --ignored --exact external_controller_plant --nocapture`. Does nothing without the variable.
#[test]
#[ignore = "needs an external controller process"]
fn external_controller_plant() {
    let Ok(run) = std::env::var(CHILD_RUN_ENV) else {
        return;
    };
    let took = plant_session::<ipc::Service>(&run, 1000, 0.0)
        .unwrap_or_else(|e| panic!("plant failed: {e}"));
    eprintln!("{run}: 1000 steps with the external controller in {took:?}");
}

fn spawn_child_plant(run: &str) -> std::process::Child {
    std::process::Command::new(std::env::current_exe().expect("test binary path"))
        .args(["--exact", "sigkill_child_plant", "--ignored", "--quiet"])
        .env(CHILD_RUN_ENV, run)
        .stdout(std::process::Stdio::null())
        .spawn()
        .expect("spawn child plant")
}

fn dead_nodes_named(name: &str) -> usize {
    use iceoryx2::node::NodeView;
    use iceoryx2::prelude::{CallbackProgression, Node, NodeState};
    let mut n = 0;
    Node::<ipc::Service>::list(cosim_common::transport::iox2::iox2_config(), |state| {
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

/// A SIGKILLed plant process is reported as `PeerGone` by the waiting controller, and the run
/// id works again right away.
#[test]
fn ipc_sigkilled_plant_is_detected_and_run_id_reusable() {
    let run = unique_run("k");
    let mut child = spawn_child_plant(&run);
    {
        let deadline = Instant::now() + GENEROUS;
        let mut controller =
            Iox2ControllerLink::<ipc::Service>::open(&run).expect("open controller");
        controller
            .connect(&wrap(controller_hello()), deadline)
            .expect("connect with the child plant");
        let state = controller.recv_state(deadline).expect("step 0");
        assert_eq!(kind(&state.header), Some(MsgKind::Step));
        child.kill().expect("SIGKILL the child");
        child.wait().expect("reap the child");
        let t0 = Instant::now();
        match controller.recv_state(deadline) {
            Err(TransportError::PeerGone {
                peer: Role::Plant,
                detail,
                ..
            }) => eprintln!("{run}: PeerGone after {:?}: {detail}", t0.elapsed()),
            other => panic!("expected PeerGone naming the plant, got {other:?}"),
        }
    }
    let names = Iox2Names::new(&run).expect("names");
    assert_eq!(dead_nodes_named(&names.plant_node), 0);
    lockstep::<ipc::Service>(&run, 100, 0.0, true);
}

/// Both sides gone, one of them SIGKILLed without anybody noticing: opening the run id again
/// removes the dead node's stale resources and the new session works.
#[test]
fn ipc_run_id_reusable_after_unnoticed_sigkill() {
    let run = unique_run("ku");
    let mut child = spawn_child_plant(&run);
    {
        let deadline = Instant::now() + GENEROUS;
        let mut controller =
            Iox2ControllerLink::<ipc::Service>::open(&run).expect("open controller");
        controller
            .connect(&wrap(controller_hello()), deadline)
            .expect("connect with the child plant");
        child.kill().expect("SIGKILL the child");
        child.wait().expect("reap the child");
    }
    let names = Iox2Names::new(&run).expect("names");
    // Another test's node creation may already have cleaned it up; either way, after opening
    // a link no dead plant node of this run may remain.
    let _plant = Iox2PlantLink::<ipc::Service>::open(&run).expect("reopen");
    assert_eq!(dead_nodes_named(&names.plant_node), 0);
    drop(_plant);
    lockstep::<ipc::Service>(&run, 100, 0.0, false);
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
