//! Run integrity with real processes: whatever a second, stale, foreign or dead peer does, a
//! run either is the run the user asked for (log identical to a solo run) or fails with a
//! message that names the run, the peer or the file; nothing hangs.

mod common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::*;
use cosim_common::msg::{Header, JointCommand, MsgKind, PlantState};
use cosim_common::transport::iox2::{iox2_config, Iox2Names};
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;

/// The paper arm holding its start point for `seconds`, with a short connect timeout.
fn hold_config(dir: &Path, seconds: f64) -> PathBuf {
    let duration = format!("duration = {seconds:?}      # s, a");
    let mut edits = vec![
        ("duration = 2.0      # s, a", duration.as_str()),
        (
            "type = \"circle\"\ncenter = [0.35, 0.0]   # m\nradius = 0.15          # m\nturns = 2.0\nstart_angle = 0.0      # rad\nduration = 2.0         # s",
            "type = \"hold\"\npoint = [0.5, 0.0]",
        ),
        ("connect_timeout = 30.0", "connect_timeout = 5.0"),
    ];
    // The real-time runs here judge kills, stalls and rejoins, not a busy machine's lateness
    // (the file's other tests run beside them).
    edits.extend(LOAD_RULES_OFF);
    config_with(dir, &edits)
}

/// The paper configuration with its trajectory lasting `seconds`.
fn paper_config(dir: &Path, seconds: f64) -> PathBuf {
    config_with(
        dir,
        &[(
            "duration = 2.0      # s, a",
            &format!("duration = {seconds:?}      # s, a"),
        )],
    )
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Waits until a node named `name` is alive (bounded); false if it never appeared.
fn wait_for_node(name: &str, limit: Duration) -> bool {
    let start = Instant::now();
    while start.elapsed() < limit {
        let mut found = false;
        let _ = Node::<ipc::Service>::list(iox2_config(), |state| {
            if let NodeState::Alive(v) = state {
                if v.details()
                    .as_ref()
                    .is_some_and(|d| d.name().as_str() == name)
                {
                    found = true;
                }
            }
            CallbackProgression::Continue
        });
        if found {
            return true;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    false
}

/// Runs `cfg` with `controller` in one process: the reference log of a solo run.
fn solo(dir: &Path, cfg: &Path, controller: &str) -> PathBuf {
    let out = dir.join(format!("solo-{controller}"));
    let o = cosim(&[
        "run",
        "--config",
        s(cfg),
        "--controller",
        controller,
        "--transport",
        "in-process",
        "--out",
        s(&out),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    out
}

/// SIGKILL of a real-time controller, 20 times with each waiting strategy: the plant always
/// ends within its duration plus the documented bound, with its summary written.
#[test]
fn a_realtime_plant_always_ends_after_its_controller_is_sigkilled() {
    let duration = 0.3;
    let threads: Vec<_> = ["spin", "hybrid", "block"]
        .into_iter()
        .map(|wait| {
            std::thread::spawn(move || {
                let (dir, _) = scratch(&format!("kill-{wait}"));
                let cfg = hold_config(&dir, duration);
                for i in 0..20u64 {
                    let id = format!("{}-{i}", dir.file_name().unwrap().to_str().unwrap());
                    let out = dir.join(format!("out{i}"));
                    let mut pargs = plant_args(&id, s(&cfg), s(&out));
                    pargs.extend(["--mode", "realtime", "--wait", wait]);
                    let plant = spawn(&pargs);
                    let mut cargs = ctrl_args(&id, s(&cfg), "reconstruct");
                    cargs.extend(["--wait", wait]);
                    let mut ctrl = spawn(&cargs);
                    // Kill at a different point of the run each time (some before the
                    // handshake on a slow machine: then the connect timeout ends the plant).
                    std::thread::sleep(Duration::from_millis(30 + (i * 37) % 250));
                    ctrl.kill().unwrap();
                    let _ = ctrl.wait();
                    // Bound: connect timeout (5 s) + duration + flushing, with room for a
                    // loaded machine; a hang fails here.
                    let (o, took) = wait_bounded(plant, Duration::from_secs(30));
                    assert!(
                        !o.status.success(),
                        "{wait} #{i}: a lost controller fails the run"
                    );
                    eprintln!("{wait} #{i}: ended after {took:?}");
                    let sm = summary(&out);
                    assert_eq!(sm["status"], "failed", "{wait} #{i}");
                }
            })
        })
        .collect();
    for t in threads {
        t.join().unwrap();
    }
}

/// SIGTERM ends a real-time plant whose controller is gone, whatever the waiting strategy,
/// with its outputs flushed.
#[test]
fn sigterm_ends_a_realtime_plant_whose_controller_is_gone() {
    for wait in ["spin", "hybrid", "block"] {
        let (dir, id) = scratch(&format!("term-{wait}"));
        let cfg = hold_config(&dir, 60.0);
        let out = dir.join("out");
        let mut pargs = plant_args(&id, s(&cfg), s(&out));
        pargs.extend(["--mode", "realtime", "--wait", wait]);
        let plant = spawn(&pargs);
        let mut cargs = ctrl_args(&id, s(&cfg), "reconstruct");
        cargs.extend(["--wait", wait]);
        let mut ctrl = spawn(&cargs);
        assert!(wait_for_node(
            &format!("cosim/{id}/controller"),
            Duration::from_secs(10)
        ));
        std::thread::sleep(Duration::from_millis(300));
        ctrl.kill().unwrap();
        let _ = ctrl.wait();
        std::thread::sleep(Duration::from_millis(300));
        let t0 = Instant::now();
        nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(plant.id() as i32),
            nix::sys::signal::Signal::SIGTERM,
        )
        .unwrap();
        let (o, _) = wait_bounded(plant, Duration::from_secs(20));
        eprintln!("{wait}: ended {:?} after SIGTERM", t0.elapsed());
        assert!(!o.status.success());
        let sm = summary(&out);
        assert_eq!(sm["status"], "failed");
        assert!(
            sm["error"].as_str().unwrap().contains("interrupted"),
            "{}",
            sm["error"]
        );
        let rows = String::from_utf8(read(&out.join("log.csv")))
            .unwrap()
            .lines()
            .count()
            - 1;
        assert_eq!(rows as u64, sm["steps"].as_u64().unwrap(), "{wait}");
    }
}

/// A second controller for a run, waiting before the plant starts or arriving during the run,
/// is refused at once with a message naming the run; the run goes on untouched.
#[test]
fn a_second_controller_is_refused_at_once_and_the_run_goes_on() {
    let (dir, id) = scratch("twoctl");
    let cfg = paper_config(&dir, 2.0);
    let reference = solo(&dir, &cfg, "reconstruct");
    let out = dir.join("out");
    // Before the run starts: the first controller waits for the plant, the second is refused.
    let first = spawn(&ctrl_args(&id, s(&cfg), "reconstruct"));
    assert!(wait_for_node(
        &format!("cosim/{id}/controller"),
        Duration::from_secs(10)
    ));
    std::thread::sleep(Duration::from_millis(200));
    let (o, took) = wait_bounded(
        spawn(&ctrl_args(&id, s(&cfg), "clip")),
        Duration::from_secs(20),
    );
    assert!(!o.status.success());
    eprintln!("refused after {took:?}");
    let e = stderr(&o);
    assert!(
        e.contains(&id) && e.contains("already has a controller"),
        "{e}"
    );
    // During the run: a third one is refused too.
    let plant = spawn(&plant_args(&id, s(&cfg), s(&out)));
    let (o, _) = wait_bounded(
        spawn(&ctrl_args(&id, s(&cfg), "clip")),
        Duration::from_secs(20),
    );
    assert!(
        stderr(&o).contains("already has a controller"),
        "{}",
        stderr(&o)
    );
    let (p, _) = wait_bounded(plant, Duration::from_secs(120));
    let (c, _) = wait_bounded(first, Duration::from_secs(20));
    assert!(p.status.success(), "{}", stderr(&p));
    assert!(c.status.success(), "{}", stderr(&c));
    assert_logs_equal(&out.join("log.csv"), &reference.join("log.csv"));
}

/// A second plant for a run is refused at once; the first plant's run is the solo run.
#[test]
fn a_second_plant_is_refused_at_once_and_the_run_goes_on() {
    let (dir, id) = scratch("twoplant");
    let cfg = paper_config(&dir, 2.0);
    let reference = solo(&dir, &cfg, "clip");
    let out = dir.join("out");
    let plant = spawn(&plant_args(&id, s(&cfg), s(&out)));
    assert!(wait_for_node(
        &format!("cosim/{id}/plant"),
        Duration::from_secs(10)
    ));
    std::thread::sleep(Duration::from_millis(200));
    let other = dir.join("other");
    let (o, took) = wait_bounded(
        spawn(&plant_args(&id, s(&cfg), s(&other))),
        Duration::from_secs(20),
    );
    assert!(!o.status.success());
    eprintln!("refused after {took:?}");
    let e = stderr(&o);
    assert!(e.contains(&id) && e.contains("already has a plant"), "{e}");
    let ctrl = spawn(&ctrl_args(&id, s(&cfg), "clip"));
    let (p, _) = wait_bounded(plant, Duration::from_secs(120));
    let (c, _) = wait_bounded(ctrl, Duration::from_secs(20));
    assert!(p.status.success(), "{}", stderr(&p));
    assert!(c.status.success(), "{}", stderr(&c));
    assert_logs_equal(&out.join("log.csv"), &reference.join("log.csv"));
}

/// The four services of run `id`, created first by this process with room for `publishers`
/// publishers each, as a squatter would; dropped, they go.
struct Squat {
    state: iceoryx2::service::port_factory::publish_subscribe::PortFactory<
        ipc::Service,
        PlantState,
        (),
    >,
    command: iceoryx2::service::port_factory::publish_subscribe::PortFactory<
        ipc::Service,
        JointCommand,
        (),
    >,
    _events: [iceoryx2::service::port_factory::event::PortFactory<ipc::Service>; 2],
    _node: Node<ipc::Service>,
}

fn squat(id: &str, publishers: usize) -> Squat {
    let names = Iox2Names::new(id).unwrap();
    let node = squatter_node();
    Squat {
        state: pubsub::<PlantState>(&node, &names.state, publishers),
        command: pubsub::<JointCommand>(&node, &names.command, publishers),
        _events: [
            event(&node, &names.state_event),
            event(&node, &names.command_event),
        ],
        _node: node,
    }
}

fn squatter_node() -> Node<ipc::Service> {
    NodeBuilder::new()
        .config(iox2_config())
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .unwrap()
}

/// Opens or creates a run's pub/sub service with room for `publishers` publishers, as a
/// process that created the services first (a squatter) would, so that an intruder can
/// publish on them.
fn pubsub<T: std::fmt::Debug + ZeroCopySend + Copy + 'static>(
    node: &Node<ipc::Service>,
    name: &str,
    publishers: usize,
) -> iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()> {
    node.service_builder(&ServiceName::new(name).unwrap())
        .publish_subscribe::<T>()
        .history_size(cosim_common::transport::iox2::HISTORY_SIZE)
        .subscriber_max_buffer_size(cosim_common::transport::iox2::SUBSCRIBER_BUFFER_SIZE)
        .enable_safe_overflow(true)
        .max_publishers(publishers)
        .max_subscribers(8)
        .max_nodes(16)
        .open_or_create()
        .unwrap()
}

fn event(
    node: &Node<ipc::Service>,
    name: &str,
) -> iceoryx2::service::port_factory::event::PortFactory<ipc::Service> {
    node.service_builder(&ServiceName::new(name).unwrap())
        .event()
        .max_notifiers(8)
        .max_listeners(8)
        .max_nodes(16)
        .open_or_create()
        .unwrap()
}

/// A tiny deterministic generator for the intruder's garbage.
fn xorshift(x: &mut u64) -> u64 {
    *x ^= *x << 13;
    *x ^= *x >> 7;
    *x ^= *x << 17;
    *x
}

/// An intruder of the same user publishes, for the whole run, random commands, Aborts and
/// Ends with random tokens, and copies of the plant's state headers as commands, on services
/// it created first with room for its publishers: none of it acts on the run (the log is the
/// solo run's, both processes exit 0), and the plant counts what it ignored.
#[test]
fn forged_and_foreign_messages_never_act_on_a_run() {
    let (dir, id) = scratch("forge");
    let cfg = paper_config(&dir, 1.0);
    let reference = solo(&dir, &cfg, "reconstruct");
    let out = dir.join("out");
    let sq = squat(&id, 4);
    let forge_cmd = sq.command.publisher_builder().create().unwrap();
    let forge_state = sq.state.publisher_builder().create().unwrap();
    let spy = sq.state.subscriber_builder().create().unwrap();

    let plant = spawn(&plant_args(&id, s(&cfg), s(&out)));
    let ctrl = spawn(&ctrl_args(&id, s(&cfg), "reconstruct"));
    let mut x = 0x9e37_79b9_7f4a_7c15u64;
    let mut sent = 0u64;
    let watchdog = Instant::now();
    while !out.join("summary.json").exists() && watchdog.elapsed() < Duration::from_secs(120) {
        // A copy of the newest state header as a Step command (no controller token).
        let mut copied = None;
        while let Ok(Some(st)) = spy.receive() {
            copied = Some(st.header);
        }
        let mut cmds = Vec::new();
        if let Some(h) = copied {
            let mut c = JointCommand::zeroed(Header::with(&h, MsgKind::Step, h.step));
            c.tau[0] = 1e4;
            cmds.push(c);
        }
        // Random bytes in every field.
        let mut c = JointCommand::zeroed(Header::default());
        c.header.protocol = (xorshift(&mut x) % 4) as u32;
        c.header.kind = (xorshift(&mut x) % 5) as u32;
        c.header.step = xorshift(&mut x) % 3000;
        c.header.dof = 3;
        c.header.run_token = xorshift(&mut x);
        c.header.controller_token = xorshift(&mut x);
        for t in c.tau.iter_mut() {
            *t = f64::from_bits(xorshift(&mut x));
        }
        cmds.push(c);
        // A forged Abort whose header is the copied state's but for the kind.
        if let Some(h) = copied {
            cmds.push(JointCommand::zeroed(Header::with(
                &h,
                MsgKind::Abort,
                h.step,
            )));
        }
        for c in cmds {
            if forge_cmd.send_copy(c).is_ok() {
                sent += 1;
            }
        }
        // A forged End and a forged state with random tokens to the controller.
        let mut end = PlantState::zeroed(Header::default());
        end.header.kind = MsgKind::End as u32;
        end.header.run_token = xorshift(&mut x);
        let _ = forge_state.send_copy(end);
        std::thread::sleep(Duration::from_micros(300));
    }
    let (p, _) = wait_bounded(plant, Duration::from_secs(60));
    let (c, _) = wait_bounded(ctrl, Duration::from_secs(20));
    assert!(p.status.success(), "{}", stderr(&p));
    assert!(c.status.success(), "{}", stderr(&c));
    assert!(sent > 100, "the intruder sent {sent} messages");
    assert_logs_equal(&out.join("log.csv"), &reference.join("log.csv"));
    let sm = summary(&out);
    assert!(sm["foreign_messages"].as_u64().unwrap() > 0, "{sm}");
    assert_eq!(sm["fallback_steps"], 0);
    assert!(
        sm["rejected"].as_object().unwrap().is_empty(),
        "{}",
        sm["rejected"]
    );
    assert!(stderr(&c).contains("ignored"), "{}", stderr(&c));
}

/// A real-time plant re-opens its link after its controller died without needing a spare
/// publisher slot (another process holds the only spare one), and a restarted controller
/// rejoins: the run ends ok.
#[test]
fn a_killed_realtime_controller_can_rejoin_with_no_spare_slot() {
    let (dir, id) = scratch("noslot");
    let cfg = hold_config(&dir, 3.0);
    let out = dir.join("out");
    // Room for exactly two publishers per service; the squatter takes one on each.
    let sq = squat(&id, 2);
    let _holders = (
        sq.state.publisher_builder().create().unwrap(),
        sq.command.publisher_builder().create().unwrap(),
    );
    let mut pargs = plant_args(&id, s(&cfg), s(&out));
    pargs.extend(["--mode", "realtime"]);
    let plant = spawn(&pargs);
    let mut ctrl = spawn(&ctrl_args(&id, s(&cfg), "reconstruct"));
    std::thread::sleep(Duration::from_millis(700));
    ctrl.kill().unwrap();
    let _ = ctrl.wait();
    std::thread::sleep(Duration::from_millis(500));
    let back = spawn(&ctrl_args(&id, s(&cfg), "reconstruct"));
    let (p, _) = wait_bounded(plant, Duration::from_secs(60));
    let (c, _) = wait_bounded(back, Duration::from_secs(20));
    assert!(p.status.success(), "{}", stderr(&p));
    assert!(c.status.success(), "{}", stderr(&c));
    let sm = summary(&out);
    assert!(!sm["realtime"]["controller_back_at"]
        .as_array()
        .unwrap()
        .is_empty());
}

/// Another user's process cannot join a run: iceoryx2's files are owner-only, and the refusal
/// says whose they are and what to do. Needs root (to run a process as `nobody`); skipped
/// with a message otherwise.
/// A skipped check passes outside CI; under CI only when its key is declared.
#[test]
fn a_skipped_check_fails_under_ci_unless_its_skip_is_declared() {
    let fails = |ci: bool, declared: &'static str, what: &'static str| {
        std::panic::catch_unwind(|| skip_under(ci, declared, what, "a test")).is_err()
    };
    assert!(!fails(false, "", "root"));
    assert!(fails(true, "", "root"));
    assert!(fails(true, "netem", "root"));
    assert!(!fails(true, "netem, root", "root"));
    assert!(!fails(true, "netem", "netem"));
}

#[test]
fn another_users_process_cannot_join_a_run() {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    use std::os::unix::process::CommandExt;
    if std::fs::metadata("/proc/self").map(|m| m.uid()).ok() != Some(0) {
        skip("root", "needs root to start a process as another user");
        return;
    }
    let (dir, id) = scratch("otheruser");
    let cfg = paper_config(&dir, 0.2);
    let out = dir.join("out");
    // A copy of the binary and the configuration that the other user may read.
    let shared = std::env::temp_dir().join(format!("cosim-otheruser-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&shared);
    std::fs::create_dir_all(&shared).unwrap();
    let exe = shared.join("cosim");
    std::fs::copy(COSIM, &exe).unwrap();
    let cfg_copy = shared.join("config.toml");
    std::fs::copy(&cfg, &cfg_copy).unwrap();
    for p in [&shared, &exe, &cfg_copy] {
        std::fs::set_permissions(p, std::fs::Permissions::from_mode(0o755)).unwrap();
    }
    let plant = spawn(&plant_args(&id, s(&cfg), s(&out)));
    assert!(wait_for_node(
        &format!("cosim/{id}/plant"),
        Duration::from_secs(10)
    ));
    let intruder = std::process::Command::new(&exe)
        .args(["controller", "--run", &id, "--config", s(&cfg_copy)])
        .current_dir(&shared)
        .uid(65534)
        .gid(65534)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let (o, took) = wait_bounded(intruder, Duration::from_secs(20));
    assert!(!o.status.success());
    eprintln!("refused after {took:?}");
    let e = stderr(&o);
    assert!(e.contains(&id) && e.contains("belongs to user 0"), "{e}");
    // The run of the owner is untouched.
    let ctrl = spawn(&ctrl_args(&id, s(&cfg), "reconstruct"));
    let (p, _) = wait_bounded(plant, Duration::from_secs(60));
    let (c, _) = wait_bounded(ctrl, Duration::from_secs(20));
    assert!(p.status.success(), "{}", stderr(&p));
    assert!(c.status.success(), "{}", stderr(&c));
    std::fs::remove_dir_all(&shared).unwrap();
}

/// A service of the run created first by another program with another payload type is
/// refused with a message that says so and what to do.
#[test]
fn a_squatted_service_is_refused_with_a_hint() {
    let (dir, id) = scratch("squat");
    let cfg = paper_config(&dir, 0.2);
    let names = Iox2Names::new(&id).unwrap();
    let node = squatter_node();
    let _squat = node
        .service_builder(&ServiceName::new(&names.state).unwrap())
        .publish_subscribe::<u64>()
        .open_or_create()
        .unwrap();
    let (o, _) = wait_bounded(
        spawn(&plant_args(&id, s(&cfg), s(&dir.join("out")))),
        Duration::from_secs(20),
    );
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains(&names.state) && e.contains("another payload type") && e.contains("run id"),
        "{e}"
    );
}

/// Outputs: a directory with a live run is refused; earlier outputs need --force; a symlink
/// at an output path is never written through; an output path that cannot be a directory
/// stops the launcher before any process starts.
#[test]
fn output_directories_are_claimed_checked_and_never_written_through_symlinks() {
    let (dir, id) = scratch("outdir");
    let cfg = paper_config(&dir, 0.3);
    let out = dir.join("out");
    let run = |extra: &[&str]| {
        let mut a = vec!["run", "--config", s(&cfg), "--out", s(&out)];
        a.extend_from_slice(extra);
        cosim(&a)
    };
    // Two live runs on one directory: a plant waiting for its controller holds the lock.
    let plant = spawn(&plant_args(&id, s(&cfg), s(&out)));
    assert!(wait_for_node(
        &format!("cosim/{id}/plant"),
        Duration::from_secs(10)
    ));
    let o = run(&[]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("another run is writing"),
        "{}",
        stderr(&o)
    );
    let ctrl = spawn(&ctrl_args(&id, s(&cfg), "reconstruct"));
    let (p, _) = wait_bounded(plant, Duration::from_secs(60));
    let _ = wait_bounded(ctrl, Duration::from_secs(20));
    assert!(p.status.success(), "{}", stderr(&p));
    let first = read(&out.join("log.csv"));
    // Earlier outputs: refused without --force, naming the run, replaced with it.
    let o = run(&[]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains("--force") && e.contains(&id), "{e}");
    assert_eq!(read(&out.join("log.csv")), first, "nothing was touched");
    // A symlink planted at an output path: removed with --force, its target untouched.
    let target = dir.join("precious.txt");
    std::fs::write(&target, "keep").unwrap();
    std::fs::remove_file(out.join("summary.json")).unwrap();
    std::os::unix::fs::symlink(&target, out.join("summary.json")).unwrap();
    let o = run(&["--force"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(&target).unwrap(), "keep");
    assert!(!std::fs::symlink_metadata(out.join("summary.json"))
        .unwrap()
        .file_type()
        .is_symlink());
    // An output path under a regular file: the launcher refuses before starting anything.
    let blocker = dir.join("file");
    std::fs::write(&blocker, "x").unwrap();
    let t0 = Instant::now();
    let o = cosim(&["run", "--config", s(&cfg), "--out", s(&blocker.join("out"))]);
    assert!(!o.status.success());
    assert!(t0.elapsed() < Duration::from_secs(5), "{:?}", t0.elapsed());
    assert!(stderr(&o).contains(s(&blocker)), "{}", stderr(&o));
}

fn signal(child: &std::process::Child, sig: nix::sys::signal::Signal) {
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(child.id() as i32), sig).unwrap();
}

/// A real-time plant stopped for a second (SIGSTOP) runs its overdue steps back to back and
/// logs the stall with its length; a stopped controller does not freeze the plant, which
/// applies the fallback and takes the controller back when it resumes.
#[test]
fn realtime_stalls_are_logged_and_a_stopped_controller_freezes_nothing() {
    use nix::sys::signal::Signal::{SIGCONT, SIGSTOP};
    let (dir, id) = scratch("stall");
    let cfg = hold_config(&dir, 3.0);
    let out = dir.join("out");
    let mut pargs = plant_args(&id, s(&cfg), s(&out));
    pargs.extend(["--mode", "realtime"]);
    let plant = spawn(&pargs);
    let ctrl = spawn(&ctrl_args(&id, s(&cfg), "reconstruct"));
    assert!(wait_for_node(
        &format!("cosim/{id}/controller"),
        Duration::from_secs(10)
    ));
    std::thread::sleep(Duration::from_millis(400));
    signal(&ctrl, SIGSTOP);
    std::thread::sleep(Duration::from_millis(500));
    signal(&ctrl, SIGCONT);
    std::thread::sleep(Duration::from_millis(400));
    signal(&plant, SIGSTOP);
    std::thread::sleep(Duration::from_millis(800));
    signal(&plant, SIGCONT);
    let (p, took) = wait_bounded(plant, Duration::from_secs(60));
    let _ = wait_bounded(ctrl, Duration::from_secs(20));
    assert!(took < Duration::from_secs(15), "{took:?}");
    assert_eq!(
        String::from_utf8(read(&out.join("log.csv")))
            .unwrap()
            .lines()
            .count(),
        3001,
        "every step logged; {}",
        stderr(&p)
    );
    let events = std::fs::read_to_string(out.join("events.log")).unwrap();
    // "... by up to X ms": the longest stall is at least most of the 0.8 s stop.
    let ms = events
        .lines()
        .filter(|l| l.contains("fell behind the wall clock"))
        .filter_map(|l| {
            l.split("by up to ")
                .nth(1)?
                .split(" ms")
                .next()?
                .parse::<f64>()
                .ok()
        })
        .fold(0.0f64, f64::max);
    assert!(ms > 500.0, "{events}");
    let sm = summary(&out);
    assert!(!sm["realtime"]["stalls"].as_array().unwrap().is_empty());
    assert!(
        sm["realtime"]["missed_steps"].as_u64().unwrap() > 0,
        "the stopped controller missed steps"
    );
}

/// A plant that fails tells its controller why: the controller ends at once with the plant's
/// reason in its own error (here SIGTERM to a plant started by hand).
#[test]
fn a_failing_plant_tells_its_controller_why() {
    let (dir, id) = scratch("why");
    let cfg = paper_config(&dir, 600.0);
    let out = dir.join("out");
    let plant = spawn(&plant_args(&id, s(&cfg), s(&out)));
    let ctrl = spawn(&ctrl_args(&id, s(&cfg), "reconstruct"));
    assert!(wait_for_node(
        &format!("cosim/{id}/controller"),
        Duration::from_secs(10)
    ));
    std::thread::sleep(Duration::from_millis(300));
    signal(&plant, nix::sys::signal::Signal::SIGTERM);
    let (p, _) = wait_bounded(plant, Duration::from_secs(20));
    let (c, took) = wait_bounded(ctrl, Duration::from_secs(20));
    assert!(!p.status.success() && !c.status.success());
    eprintln!("refused after {took:?}");
    let e = stderr(&c);
    assert!(
        e.contains("the plant aborted the run") && e.contains("plant: interrupted at step"),
        "{e}"
    );
}
