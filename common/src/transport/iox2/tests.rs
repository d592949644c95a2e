use super::setup::*;
use super::*;
use crate::msg::{Header, MsgKind};
use crate::wait::WaitStrategy;

#[test]
fn run_id_rules() {
    assert!(validate_run_id("run_1-A").is_ok());
    assert!(validate_run_id(&"x".repeat(MAX_RUN_ID_LEN)).is_ok());
    for bad in ["", "a/b", "a b", "é", "a.b"] {
        assert!(matches!(
            validate_run_id(bad),
            Err(TransportError::InvalidRunId { .. })
        ));
    }
    assert!(validate_run_id(&"x".repeat(MAX_RUN_ID_LEN + 1)).is_err());
}

#[test]
fn names_follow_the_protocol() {
    let n = Iox2Names::new("r1").unwrap();
    assert_eq!(n.state, "cosim/r1/state");
    assert_eq!(n.command, "cosim/r1/command");
    assert_eq!(n.state_event, "cosim/r1/state/event");
    assert_eq!(n.command_event, "cosim/r1/command/event");
    assert_eq!(n.node(Role::Plant), "cosim/r1/plant");
    assert_eq!(n.node(Role::Controller), "cosim/r1/controller");
}

#[test]
fn wait_strategies_parse_and_print() {
    for w in WaitStrategy::ALL {
        assert_eq!(w.as_str().parse::<WaitStrategy>(), Ok(w));
        assert_eq!(w.to_string(), w.as_str());
    }
    assert_eq!(" SPIN ".parse::<WaitStrategy>(), Ok(WaitStrategy::Spin));
    assert!("poll".parse::<WaitStrategy>().is_err());
    assert_eq!(Tuning::default().wait, WaitStrategy::Hybrid);
    assert_eq!(
        Tuning::with_wait(WaitStrategy::Block).spin_tries,
        Tuning::default().spin_tries
    );
}

fn unit_run(tag: &str) -> String {
    use std::sync::atomic::{AtomicU32, Ordering};
    static COUNTER: AtomicU32 = AtomicU32::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    format!("u{}-{tag}-{n}", std::process::id())
}

fn unit_hello() -> Header {
    Header {
        protocol: crate::msg::PROTOCOL_VERSION,
        kind: MsgKind::Hello as u32,
        step: 0,
        dof: 3,
        task_dim: 2,
        dt_ns: 1_000_000,
        model_hash: 7,
        run_token: 0x5eed,
        controller_token: 0,
    }
}

/// A controller's Hello: its own non-zero token.
fn unit_controller_hello() -> Header {
    Header {
        run_token: 0,
        controller_token: 0xc0de,
        ..unit_hello()
    }
}

/// Plant and controller threads over `local::Service`, each side waiting with `plant_wait`
/// / `controller_wait`: every step is answered with τ₀ = 2 q₀, in order.
fn lockstep_with(plant_wait: WaitStrategy, controller_wait: WaitStrategy, steps: u64) {
    use iceoryx2::prelude::local;
    let run = unit_run(plant_wait.as_str());
    let deadline = Instant::now() + Duration::from_secs(20);
    let controller = {
        let run = run.clone();
        std::thread::spawn(move || -> Result<u64, TransportError> {
            let opts = Tuning::with_wait(controller_wait);
            let mut link = Iox2ControllerLink::<local::Service>::open_with(&run, &opts)?;
            let hello = unit_controller_hello();
            link.connect(&JointCommand::zeroed(hello), deadline)?;
            let mut answered = 0;
            loop {
                let state = link.recv_state(deadline)?;
                match state.header.msg_kind() {
                    Some(MsgKind::Step) => {
                        let mut cmd = JointCommand::zeroed(Header::with(
                            &hello,
                            MsgKind::Step,
                            state.header.step,
                        ));
                        cmd.tau[0] = 2.0 * state.q[0];
                        link.send_command(&cmd)?;
                        answered += 1;
                    }
                    Some(MsgKind::End) => return Ok(answered),
                    other => panic!("unexpected state kind {other:?}"),
                }
            }
        })
    };
    let opts = Tuning::with_wait(plant_wait);
    let mut link = Iox2PlantLink::<local::Service>::open_with(&run, &opts).unwrap();
    let hello = unit_hello();
    link.connect(&PlantState::zeroed(hello), deadline).unwrap();
    for k in 0..steps {
        let mut state = PlantState::zeroed(Header::with(&hello, MsgKind::Step, k));
        state.q[0] = k as f64;
        link.send_state(&state).unwrap();
        let cmd = loop {
            let cmd = link.recv_command(deadline).unwrap();
            if cmd.header.msg_kind() == Some(MsgKind::Step) {
                break cmd;
            }
        };
        assert_eq!(cmd.header.step, k);
        assert_eq!(cmd.tau[0], 2.0 * k as f64);
    }
    link.send_state(&PlantState::zeroed(Header::with(
        &hello,
        MsgKind::End,
        steps,
    )))
    .unwrap();
    assert_eq!(controller.join().unwrap().unwrap(), steps);
}

#[test]
fn every_wait_strategy_keeps_lockstep() {
    for w in WaitStrategy::ALL {
        lockstep_with(w, w, 300);
    }
    // Mixed strategies on the two sides work together.
    lockstep_with(WaitStrategy::Spin, WaitStrategy::Block, 100);
    lockstep_with(WaitStrategy::Block, WaitStrategy::Spin, 100);
}

/// A spinning receiver still notices a peer that left, and still honours its deadline.
#[test]
fn spinning_receiver_detects_a_gone_peer_and_times_out() {
    use iceoryx2::prelude::local;
    let opts = Tuning {
        wait_slice: Duration::from_millis(5),
        ..Tuning::with_wait(WaitStrategy::Spin)
    };
    // Timeout with no peer at all.
    let run = unit_run("spin-timeout");
    let mut plant = Iox2PlantLink::<local::Service>::open_with(&run, &opts).unwrap();
    let t0 = Instant::now();
    let e = plant
        .recv_command(t0 + Duration::from_millis(30))
        .unwrap_err();
    assert!(matches!(e, TransportError::Timeout { .. }), "{e}");
    assert!(t0.elapsed() >= Duration::from_millis(30));

    // A controller that connects, then closes its link.
    let run = unit_run("spin-gone");
    let deadline = Instant::now() + Duration::from_secs(20);
    let (connected, plant_connected) = std::sync::mpsc::channel::<()>();
    let controller = {
        let run = run.clone();
        std::thread::spawn(move || {
            let mut link = Iox2ControllerLink::<local::Service>::open(&run).unwrap();
            link.connect(&JointCommand::zeroed(unit_controller_hello()), deadline)
                .unwrap();
            // Leave only once the plant has seen this node alive (a node never seen cannot
            // be missed).
            plant_connected.recv().unwrap();
        })
    };
    let mut plant = Iox2PlantLink::<local::Service>::open_with(&run, &opts).unwrap();
    plant
        .connect(&PlantState::zeroed(unit_hello()), deadline)
        .unwrap();
    connected.send(()).unwrap();
    controller.join().unwrap();
    let t0 = Instant::now();
    let e = plant.recv_command(deadline).unwrap_err();
    assert!(matches!(e, TransportError::PeerGone { .. }), "{e}");
    assert!(t0.elapsed() < Duration::from_secs(5), "{:?}", t0.elapsed());
}

#[test]
fn log_levels_parse() {
    assert_eq!(parse_log_level("WARN"), Some(LogLevel::Warn));
    assert_eq!(parse_log_level(" trace "), Some(LogLevel::Trace));
    assert_eq!(parse_log_level("loud"), None);
}

#[test]
fn a_process_start_time_is_read_for_a_running_process_and_not_for_an_ended_one() {
    let me = std::process::id() as i32;
    let t = super::endpoint::process_start_time(me).expect("this process runs");
    assert_eq!(super::endpoint::process_start_time(me), Some(t));
    let mut child = std::process::Command::new("true").spawn().unwrap();
    let pid = child.id() as i32;
    // Ended but not yet reaped: a zombie counts as ended.
    let start = std::time::Instant::now();
    let zombie = || {
        std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| {
            s.rsplit_once(')')
                .is_some_and(|(_, r)| r.trim_start().starts_with('Z'))
        })
    };
    while !zombie() {
        assert!(start.elapsed().as_secs() < 30, "`true` did not end");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    assert_eq!(super::endpoint::process_start_time(pid), None);
    child.wait().unwrap();
    assert_eq!(super::endpoint::process_start_time(pid), None);
}

#[test]
fn a_process_is_matched_to_its_executable_and_not_to_another() {
    let me = std::process::id() as i32;
    let exe = std::env::current_exe().unwrap();
    let name = exe.file_name().unwrap().to_string_lossy().to_string();
    assert!(super::endpoint::runs_executable(me, &name));
    assert!(!super::endpoint::runs_executable(me, "not-this-program"));
}
