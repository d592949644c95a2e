//! The Zenoh transport: lockstep gives the log bytes of iceoryx2 and of one process; a second
//! plant of a run is refused; and with plant and controller on two "hosts" (network
//! namespaces made here, joined by a veth pair with addresses in 127.0.0.0/8), lockstep keeps
//! its bytes, real time survives a killed remote controller and takes back a restarted one,
//! and added delay or loss (`tc netem`, where the kernel has it) changes timing, not results.
//!
//! The namespace tests need root (CI runs as root); without it, or without `ip`, they say so
//! on stderr and pass without running.
#![cfg(feature = "zenoh")]

mod common;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use common::*;

fn cosim_exe() -> &'static str {
    env!("CARGO_BIN_EXE_cosim")
}

/// A free TCP port on 127.0.0.1 (free now; the test binds it a moment later).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The paper configuration holding the tip at (0.5, 0) for `seconds`, without the rules for
/// mostly late commands (these runs judge a host that fails, not the machine's load).
fn hold_config(dir: &Path, seconds: f64) -> PathBuf {
    let duration = format!("duration = {seconds:?}      # s, a");
    let mut edits = vec![
        ("duration = 2.0      # s, a", duration.as_str()),
        (
            "type = \"circle\"\ncenter = [0.35, 0.0]   # m\nradius = 0.15          # m\nturns = 2.0\nstart_angle = 0.0      # rad\nduration = 2.0         # s",
            "type = \"hold\"\npoint = [0.5, 0.0]",
        ),
    ];
    edits.extend(LOAD_RULES_OFF);
    config_with(dir, &edits)
}

/// `--transport zenoh` and one endpoint flag (`--listen` or `--connect`).
fn zenoh_flags<'a>(flag: &'a str, endpoint: &'a str) -> [&'a str; 4] {
    ["--transport", "zenoh", flag, endpoint]
}

fn short_paper(dir: &Path, seconds: f64) -> PathBuf {
    config_with(
        dir,
        &[(
            "duration = 2.0      # s, a",
            &format!("duration = {seconds:?}      # s, a"),
        )],
    )
}

#[test]
fn lockstep_over_zenoh_gives_the_log_bytes_of_iceoryx2_and_of_one_process() {
    // Not timed itself, but its processes would load the CPUs of this file's real-time runs.
    let _alone = wall_clock_alone();
    let (dir, id) = scratch("zenoh-bytes");
    let cfg = paper_toml();
    let mut outs = Vec::new();
    for (i, transport) in ["zenoh", "ipc", "in-process"].iter().enumerate() {
        let out = dir.join(format!("out-{transport}"));
        let o = run_cmd(&cfg, "reconstruct", &out, transport, &format!("{id}-{i}"));
        assert!(o.status.success(), "{transport}: {}", stderr(&o));
        outs.push(out);
    }
    let s = summary(&outs[0]);
    assert_eq!(s["status"], "ok");
    assert_eq!(s["steps"], 2000);
    for other in &outs[1..] {
        assert_logs_equal(&outs[0].join("log.csv"), &other.join("log.csv"));
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// A plant started under a run id whose plant is alive and reachable is refused, naming the
/// other, and the run in progress is not disturbed.
#[test]
fn a_second_zenoh_plant_of_a_run_is_refused_and_the_first_goes_on() {
    let _alone = wall_clock_alone();
    let (dir, id) = scratch("zenoh-dup");
    let cfg = short_paper(&dir, 1.0);
    let cfgs = cfg.to_str().unwrap();
    let port = free_port().to_string();
    let listen = format!("tcp/127.0.0.1:{port}");
    let out = dir.join("out");
    let mut p = plant_args(&id, cfgs, out.to_str().unwrap());
    p.extend(["--transport", "zenoh", "--listen", &listen]);
    let plant = spawn(&p);
    // Wait until the plant listens.
    let t0 = Instant::now();
    while std::net::TcpStream::connect(format!("127.0.0.1:{port}")).is_err() {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the plant never listened"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let out2 = dir.join("out2");
    let mut p2 = plant_args(&id, cfgs, out2.to_str().unwrap());
    p2.extend(["--transport", "zenoh", "--connect", &listen]);
    let (o2, _) = wait_bounded(spawn(&p2), Duration::from_secs(20));
    assert!(!o2.status.success());
    let e = stderr(&o2);
    assert!(e.contains("already has a plant"), "{e}");
    let mut c = ctrl_args(&id, cfgs, "reconstruct");
    c.extend(["--transport", "zenoh", "--connect", &listen]);
    let (oc, _) = wait_bounded(spawn(&c), Duration::from_secs(30));
    let (op, _) = wait_bounded(plant, Duration::from_secs(30));
    assert!(op.status.success(), "{}", stderr(&op));
    assert!(oc.status.success(), "{}", stderr(&oc));
    assert_eq!(summary(&out)["steps"], 1000);
    std::fs::remove_dir_all(&dir).ok();
}

/// Two network namespaces joined by a veth pair: "host" A at 127.77.x.1, "host" B at
/// 127.77.x.2, loopback addresses routed between them (`route_localnet`). Removed on drop.
struct TwoHosts {
    a: String,
    b: String,
    a_addr: String,
    b_dev: String,
}

impl TwoHosts {
    /// `None` (and a note on stderr) where namespaces cannot be made: not root, no `ip`.
    fn new(tag: &str) -> Option<Self> {
        if !is_root() {
            skip("root", "network namespaces need root");
            return None;
        }
        if Command::new("ip").arg("-V").output().is_err() {
            skip("ip", "no `ip` command (iproute2)");
            return None;
        }
        let n = std::process::id() % 200 + 20;
        let (a, b) = (format!("cz{tag}{n}a"), format!("cz{tag}{n}b"));
        let (va, vb) = (format!("cz{tag}{n}x"), format!("cz{tag}{n}y"));
        let (a_addr, b_addr) = (format!("127.77.{n}.1"), format!("127.77.{n}.2"));
        let hosts = Self {
            a: a.clone(),
            b: b.clone(),
            a_addr: a_addr.clone(),
            b_dev: vb.clone(),
        };
        let ip = |args: &[&str]| {
            let o = Command::new("ip").args(args).output().unwrap();
            assert!(
                o.status.success(),
                "ip {}: {}",
                args.join(" "),
                String::from_utf8_lossy(&o.stderr)
            );
        };
        ip(&["netns", "add", &a]);
        ip(&["netns", "add", &b]);
        ip(&["link", "add", &va, "type", "veth", "peer", "name", &vb]);
        ip(&["link", "set", &va, "netns", &a]);
        ip(&["link", "set", &vb, "netns", &b]);
        for (ns, dev, addr) in [(&a, &va, &a_addr), (&b, &vb, &b_addr)] {
            for key in [
                "net.ipv4.conf.all.route_localnet=1".to_string(),
                format!("net.ipv4.conf.{dev}.route_localnet=1"),
            ] {
                ip(&["netns", "exec", ns, "sysctl", "-qw", &key]);
            }
            ip(&["-n", ns, "addr", "add", &format!("{addr}/24"), "dev", dev]);
            ip(&["-n", ns, "link", "set", dev, "up"]);
        }
        Some(hosts)
    }

    /// `cosim ARGS` started in namespace `ns`.
    fn spawn(&self, ns: &str, args: &[&str]) -> Child {
        Command::new("ip")
            .args(["netns", "exec", ns, cosim_exe()])
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    }

    /// Adds `tc netem` with `spec` (e.g. `delay 1ms`) on B's side; `false` (and a note) where
    /// the kernel has no netem.
    fn netem(&self, spec: &[&str]) -> bool {
        let mut args = vec![
            "-n",
            &self.b,
            "qdisc",
            "add",
            "dev",
            &self.b_dev,
            "root",
            "netem",
        ];
        args.extend(spec);
        let o = Command::new("tc").args(&args).output();
        match o {
            Ok(o) if o.status.success() => true,
            Ok(o) => {
                skip(
                    "netem",
                    &format!(
                        "tc netem {}: {}",
                        spec.join(" "),
                        String::from_utf8_lossy(&o.stderr).trim()
                    ),
                );
                false
            }
            Err(e) => {
                skip("netem", &format!("no tc: {e}"));
                false
            }
        }
    }
}

impl Drop for TwoHosts {
    fn drop(&mut self) {
        for ns in [&self.a, &self.b] {
            let _ = Command::new("ip").args(["netns", "del", ns]).output();
        }
    }
}

/// Whether this process runs as root (its effective uid, from /proc).
fn is_root() -> bool {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("Uid:"))
                .and_then(|l| l.split_whitespace().nth(2).map(|u| u == "0"))
        })
        .unwrap_or(false)
}

fn finish(c: Child, limit: Duration) -> Output {
    wait_bounded(c, limit).0
}

/// The plant in namespace A listening on its address, the controller in B connecting to it:
/// the log is byte for byte the one-process run's.
#[test]
fn lockstep_between_two_hosts_gives_the_log_bytes_of_one_process() {
    let Some(h) = TwoHosts::new("l") else { return };
    let _alone = wall_clock_alone();
    let (dir, id) = scratch("zenoh-2h");
    let cfg = paper_toml();
    let cfgs = cfg.to_str().unwrap();
    let endpoint = format!("tcp/{}:7447", h.a_addr);
    let out = dir.join("out");
    let mut p = plant_args(&id, cfgs, out.to_str().unwrap());
    p.extend(zenoh_flags("--listen", &endpoint));
    let plant = h.spawn(&h.a, &p);
    let mut c = ctrl_args(&id, cfgs, "reconstruct");
    c.extend(zenoh_flags("--connect", &endpoint));
    let ctrl = h.spawn(&h.b, &c);
    let op = finish(plant, Duration::from_secs(60));
    let oc = finish(ctrl, Duration::from_secs(60));
    assert!(op.status.success(), "{}", stderr(&op));
    assert!(oc.status.success(), "{}", stderr(&oc));
    let reference = dir.join("ref");
    let o = run_cmd(
        &cfg,
        "reconstruct",
        &reference,
        "in-process",
        &format!("{id}-ref"),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert_logs_equal(&out.join("log.csv"), &reference.join("log.csv"));
    // With delay and loss on the link, lockstep waits longer and gives the same bytes.
    if h.netem(&["delay", "1ms", "loss", "1%"]) {
        let out2 = dir.join("out-netem");
        let mut p = plant_args(&id, cfgs, out2.to_str().unwrap());
        p.extend(zenoh_flags("--listen", &endpoint));
        let plant = h.spawn(&h.a, &p);
        let ctrl = h.spawn(&h.b, &c);
        let op = finish(plant, Duration::from_secs(120));
        let oc = finish(ctrl, Duration::from_secs(120));
        assert!(op.status.success(), "{}", stderr(&op));
        assert!(oc.status.success(), "{}", stderr(&oc));
        assert_logs_equal(&out2.join("log.csv"), &reference.join("log.csv"));
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// Real time across the two hosts: the controller in B is SIGKILLed; the plant in A notices,
/// damps the arm (the lost-controller policy) and goes on stepping; a controller restarted in
/// B is taken back, and the tip returns to its point.
#[test]
fn a_killed_remote_controller_is_damped_and_a_restarted_one_taken_back() {
    let Some(h) = TwoHosts::new("r") else { return };
    let _alone = wall_clock_alone();
    let (dir, id) = scratch("zenoh-rt");
    let cfg = hold_config(&dir, 3.0);
    let cfgs = cfg.to_str().unwrap();
    let endpoint = format!("tcp/{}:7447", h.a_addr);
    let out = dir.join("out");
    let mut p = plant_args(&id, cfgs, out.to_str().unwrap());
    p.extend(["--mode", "realtime"]);
    p.extend(zenoh_flags("--listen", &endpoint));
    let plant = h.spawn(&h.a, &p);
    let mut c = ctrl_args(&id, cfgs, "reconstruct");
    c.extend(zenoh_flags("--connect", &endpoint));
    let mut ctrl = h.spawn(&h.b, &c);
    std::thread::sleep(Duration::from_millis(1200));
    // `ip netns exec` execs the controller in its own process: this is the controller.
    ctrl.kill().unwrap();
    let _ = ctrl.wait();
    std::thread::sleep(Duration::from_millis(400));
    let ctrl2 = h.spawn(&h.b, &c);
    let op = finish(plant, Duration::from_secs(60));
    let oc = finish(ctrl2, Duration::from_secs(60));
    assert!(op.status.success(), "{}", stderr(&op));
    assert!(oc.status.success(), "{}", stderr(&oc));
    let s = summary(&out);
    let rt = &s["realtime"];
    let lost = rt["controller_lost_at"][0].as_u64().expect("a loss");
    let back = rt["controller_back_at"][0].as_u64().expect("a return");
    assert!(back > lost, "{rt}");
    let events = std::fs::read_to_string(out.join("events.log")).unwrap();
    assert!(events.contains("fallback torque \"damp\""), "{events}");
    // Back on its point by the end.
    let px = column(&out.join("log.csv"), "p1");
    let py = column(&out.join("log.csv"), "p2");
    let (x, y) = (px[px.len() - 1], py[py.len() - 1]);
    assert!(
        ((x - 0.5).powi(2) + y * y).sqrt() < 1e-2,
        "tip at ({x}, {y}) at the end"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// A real-time run of `seconds` across the two hosts whose controller's host falls silent (its
/// interface goes down: no reset, no answer, as a cable pulled) `down_after` after the plant's
/// first steps reached its log. Checks what holds whenever that happens: the run fails (its
/// controller never came back), every step is logged, the controller was counted lost as soon as `lost_after` steps
/// in a row had no command, the arm was damped, and neither the plant's loop nor its exit
/// waited on the dead link (Zenoh's close did, for up to 15 s: its 5 s wait for room in the
/// link's queue and its 10 s `SO_LINGER`). Returns the step the controller was lost at, or
/// `None` where the namespaces cannot be made (the test is then skipped).
fn silent_host_run(tag: &str, seconds: f64, down_after: Duration) -> Option<u64> {
    let h = TwoHosts::new(tag)?;
    let _alone = wall_clock_alone();
    let (dir, id) = scratch(&format!("zenoh-silent-{tag}"));
    let cfg = hold_config(&dir, seconds);
    let cfgs = cfg.to_str().unwrap();
    let endpoint = format!("tcp/{}:7447", h.a_addr);
    let out = dir.join("out");
    let mut p = plant_args(&id, cfgs, out.to_str().unwrap());
    p.extend(["--mode", "realtime"]);
    p.extend(zenoh_flags("--listen", &endpoint));
    let started = Instant::now();
    let plant = h.spawn(&h.a, &p);
    let mut c = ctrl_args(&id, cfgs, "reconstruct");
    c.extend(zenoh_flags("--connect", &endpoint));
    let mut ctrl = h.spawn(&h.b, &c);
    // The run's start, within the log's write buffer (a few steps): the first data row.
    let log = out.join("log.csv");
    let begun = Instant::now();
    while std::fs::read_to_string(&log).map_or(0, |t| t.lines().count()) < 2 {
        assert!(
            begun.elapsed() < Duration::from_secs(30),
            "the run did not start"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(down_after);
    let down = Command::new("ip")
        .args(["-n", &h.b, "link", "set", &h.b_dev, "down"])
        .output()
        .unwrap();
    assert!(
        down.status.success(),
        "{}",
        String::from_utf8_lossy(&down.stderr)
    );
    let op = finish(plant, Duration::from_secs(30));
    let took = started.elapsed();
    let _ = ctrl.kill();
    let _ = ctrl.wait();
    assert!(!op.status.success(), "a run that lost its controller fails");
    let rows = std::fs::read_to_string(out.join("log.csv"))
        .unwrap()
        .lines()
        .count()
        - 1;
    let steps = (seconds * 1000.0).round() as usize;
    assert_eq!(rows, steps, "every step logged");
    let s = summary(&out);
    // `wall_time_s` runs from the plant's start (its link's open and the handshake) to its
    // link's close, after its last step.
    let run_s = s["wall_time_s"].as_f64().expect("wall_time_s");
    assert!(
        run_s < seconds + 6.0,
        "the {seconds} s run took {run_s} s: it waited on the dead link"
    );
    // No step started much late: nothing on the loop waited on the link either (a session
    // closed and opened anew there waited 1-10 s).
    let late = s["realtime"]["lateness"]["max"].as_f64().expect("lateness");
    assert!(late < 0.5, "a step started {late} s late");
    assert!(
        took.as_secs_f64() - run_s < 5.0,
        "the plant took {took:?} for a run of {run_s} s: its start or its exit stalled"
    );
    // The last loss is the silence's (the run ended with it); a stall of this shared machine
    // may have cost an earlier one.
    let lost = s["realtime"]["controller_lost_at"]
        .as_array()
        .and_then(|a| a.last())
        .and_then(|v| v.as_u64())
        .expect("a loss");
    let events = std::fs::read_to_string(out.join("events.log")).unwrap();
    let lost_after: u64 = std::fs::read_to_string(&cfg)
        .unwrap()
        .lines()
        .find_map(|l| l.trim().strip_prefix("lost_after = "))
        .and_then(|v| v.split('#').next()?.trim().parse().ok())
        .expect("the configuration's lost_after");
    for k in lost + 1 - lost_after..=lost {
        assert!(
            events.contains(&format!("step {k}: no command within the budget\n")),
            "step {k}, before the loss at {lost}, had a command: {events}"
        );
    }
    assert!(
        events.contains(&format!(
            "step {lost}: controller lost ({lost_after} consecutive steps"
        )),
        "{events}"
    );
    assert!(events.contains("fallback torque \"damp\""), "{events}");
    std::fs::remove_dir_all(&dir).ok();
    Some(lost)
}

/// The host falls silent early in the run: the lease runs out while the plant goes on, the
/// plant stops waiting for the lost controller's token and invites the next controller on the
/// same session (closing it there stalled the loop for 10 s), and ends on time.
#[test]
fn a_silent_remote_host_does_not_stall_a_realtime_plant() {
    let Some(lost) = silent_host_run("s", 4.0, Duration::from_millis(1200)) else {
        return;
    };
    // Silent about 1.2 s into the run, so that the lease runs out well before the end.
    assert!((1000..2000).contains(&lost), "lost at step {lost}");
}

/// The host falls silent shortly before the end, so the plant closes its session while the
/// link still looks alive to Zenoh and its queue is full: the close gives up within a bound
/// instead of Zenoh's 15 s.
#[test]
fn a_remote_host_silent_at_the_end_does_not_hold_the_plant_s_exit() {
    let Some(lost) = silent_host_run("e", 4.0, Duration::from_millis(3400)) else {
        return;
    };
    // Silent about 0.6 s before the end: the lease of 2 s runs out after it.
    assert!((3000..4000).contains(&lost), "lost at step {lost}");
}
