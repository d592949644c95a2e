//! Fault handling with real processes: real-time mode with a controller that is killed,
//! restarted, or misbehaves; signals to the launcher; a launcher that dies; many runs at once.

mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use common::*;
use cosim_common::msg::{Header, JointCommand, MsgKind, PROTOCOL_VERSION};
use cosim_common::transport::iox2::Iox2ControllerLink;
use cosim_common::transport::ControllerLink;
use iceoryx2::prelude::ipc;

/// The paper arm holding its start point (so a resumed controller starts with no error),
/// for `seconds` of simulated time.
fn hold_config(dir: &Path, seconds: f64) -> std::path::PathBuf {
    config_with(
        dir,
        &[
            ("duration = 2.0      # s, a", &format!("duration = {seconds:?}      # s, a")),
            (
                "type = \"circle\"\ncenter = [0.35, 0.0]   # m\nradius = 0.15          # m\nturns = 2.0\nstart_angle = 0.0      # rad\nduration = 2.0         # s",
                "type = \"hold\"\npoint = [0.5, 0.0]",
            ),
        ],
    )
}

fn events(dir: &Path) -> String {
    std::fs::read_to_string(dir.join("events.log")).unwrap_or_default()
}

/// Steps named in events.log lines that contain `what`.
fn event_steps(dir: &Path, what: &str) -> Vec<u64> {
    events(dir)
        .lines()
        .filter(|l| l.contains(what))
        .filter_map(|l| l.strip_prefix("step ")?.split(':').next()?.parse().ok())
        .collect()
}

fn log_rows(dir: &Path) -> usize {
    String::from_utf8(read(&dir.join("log.csv")))
        .unwrap()
        .lines()
        .count()
        - 1
}

#[test]
fn realtime_run_records_timing_and_tracks_like_lockstep() {
    let _alone = wall_clock_alone();
    let (dir, id) = scratch("rt");
    let cfg = config_with(
        &dir,
        &[("duration = 2.0      # s, a", "duration = 0.5      # s, a")],
    );
    let out = dir.join("out");
    let o = cosim(&[
        "run",
        "--config",
        cfg.to_str().unwrap(),
        "--mode",
        "realtime",
        "--out",
        out.to_str().unwrap(),
        "--run-id",
        &id,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = summary(&out);
    let rt = &s["realtime"];
    assert_eq!(
        rt["latency"]["count"].as_u64().unwrap() + rt["missed_steps"].as_u64().unwrap(),
        500
    );
    assert!(rt["latency"]["median"].as_f64().unwrap() > 0.0);
    assert!(rt["lateness"]["max"].as_f64().unwrap() >= rt["lateness"]["median"].as_f64().unwrap());
    assert_eq!(log_rows(&out), 500);
    let timing = String::from_utf8(read(&out.join("timing.csv"))).unwrap();
    assert_eq!(timing.lines().count(), 501);
    assert!(out.join("latency.png").is_file());
    // Real time on a quiet machine tracks as well as lockstep does.
    let lock = dir.join("lock");
    let o = cosim(&[
        "run",
        "--config",
        cfg.to_str().unwrap(),
        "--transport",
        "in-process",
        "--out",
        lock.to_str().unwrap(),
    ]);
    assert!(o.status.success());
    let v = |d: &Path| summary(d)["velocity_error"]["rms"].as_f64().unwrap();
    if rt["missed_steps"] == 0 {
        assert!(
            (v(&out) - v(&lock)).abs() <= 1e-9 * v(&lock).max(1.0),
            "{} vs {}",
            v(&out),
            v(&lock)
        );
    }
}

/// SIGKILL of the controller in real-time mode: the plant keeps stepping and logging, applies
/// the fallback torque from the first step without a command, declares the controller lost
/// within `lost_after` steps (20) of it, applies the safe "damp" torque from then on, and exits
/// non-zero at the end of the run with every step recorded.
#[test]
fn realtime_plant_survives_a_killed_controller() {
    let _alone = wall_clock_alone();
    let (dir, id) = scratch("rtkill");
    let cfg = hold_config(&dir, 2.0);
    let cfgs = cfg.to_str().unwrap();
    let out = dir.join("out");
    let mut pargs = plant_args(&id, cfgs, out.to_str().unwrap());
    pargs.extend(["--mode", "realtime"]);
    let plant = spawn(&pargs);
    let mut ctrl = spawn(&ctrl_args(&id, cfgs, "reconstruct"));
    std::thread::sleep(Duration::from_millis(700));
    ctrl.kill().unwrap();
    let _ = ctrl.wait();
    let (o, _) = wait_bounded(plant, Duration::from_secs(30));
    assert!(!o.status.success(), "a run that lost its controller fails");
    assert!(stderr(&o).contains("controller is lost"), "{}", stderr(&o));
    assert_eq!(log_rows(&out), 2000, "the plant kept logging every step");
    let s = summary(&out);
    assert_eq!(s["status"], "failed");
    let lost = event_steps(&out, "controller lost");
    assert_eq!(lost.len(), 1, "{}", events(&out));
    // The steps without a command that led to the loss are consecutive and fewer than
    // lost_after = 20 (a busy machine may add isolated misses earlier; they do not count).
    let fallbacks: std::collections::BTreeSet<u64> =
        event_steps(&out, "fallback torque").into_iter().collect();
    let mut run_start = lost[0];
    while run_start > 0 && fallbacks.contains(&(run_start - 1)) {
        run_start -= 1;
    }
    assert!(
        lost[0] - run_start < 20,
        "lost at {} after {} consecutive misses",
        lost[0],
        lost[0] - run_start
    );
    let damped = event_steps(&out, "fallback torque \"damp\"");
    assert_eq!(damped.first(), Some(&lost[0]));
    assert_eq!(
        damped.len() as u64,
        2000 - lost[0],
        "safe torque on every step after the loss"
    );
}

/// A controller restarted under the same run id reconnects to the real-time plant, which
/// resumes applying its commands; the run then ends successfully.
#[test]
fn realtime_plant_takes_back_a_restarted_controller() {
    let _alone = wall_clock_alone();
    let (dir, id) = scratch("rtback");
    let cfg = hold_config(&dir, 3.0);
    let cfgs = cfg.to_str().unwrap();
    let out = dir.join("out");
    let mut pargs = plant_args(&id, cfgs, out.to_str().unwrap());
    pargs.extend(["--mode", "realtime"]);
    let plant = spawn(&pargs);
    let mut ctrl = spawn(&ctrl_args(&id, cfgs, "reconstruct"));
    std::thread::sleep(Duration::from_millis(700));
    ctrl.kill().unwrap();
    let _ = ctrl.wait();
    std::thread::sleep(Duration::from_millis(300));
    let ctrl2 = spawn(&ctrl_args(&id, cfgs, "reconstruct"));
    let (o, _) = wait_bounded(plant, Duration::from_secs(30));
    let (oc, _) = wait_bounded(ctrl2, Duration::from_secs(30));
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(oc.status.success(), "{}", stderr(&oc));
    let s = summary(&out);
    let lost = s["realtime"]["controller_lost_at"][0].as_u64().unwrap();
    let back = s["realtime"]["controller_back_at"][0].as_u64().unwrap();
    assert!(back > lost);
    // After the reconnection the controller's torques are applied again: the tip stays put.
    assert!(
        s["position_error"]["max"].as_f64().unwrap() < 1e-2,
        "{}",
        s["position_error"]
    );
    assert_eq!(log_rows(&out), 3000);
}

/// Runs the paper's circle in real time with the controller descheduled as a loaded machine
/// would: stopped (SIGSTOP) for `stopped` out of every `stopped + running`, until the plant
/// ends. The plant's output and its output directory.
fn run_with_a_descheduled_controller(
    name: &str,
    edits: &[(&str, &str)],
    stopped: Duration,
    running: Duration,
) -> (std::process::Output, std::path::PathBuf) {
    use nix::sys::signal::{kill, Signal};
    use nix::unistd::Pid;
    let (dir, id) = scratch(name);
    let cfg = config_with(&dir, edits);
    let cfgs = cfg.to_str().unwrap();
    let out = dir.join("out");
    let mut pargs = plant_args(&id, cfgs, out.to_str().unwrap());
    pargs.extend(["--mode", "realtime"]);
    let mut plant = spawn(&pargs);
    let mut ctrl = spawn(&ctrl_args(&id, cfgs, "reconstruct"));
    let pid = Pid::from_raw(ctrl.id() as i32);
    // Let the pair bind and drive a little before the load starts.
    std::thread::sleep(Duration::from_millis(300));
    let limit = Instant::now() + Duration::from_secs(30);
    while plant.try_wait().unwrap().is_none() && Instant::now() < limit {
        let _ = kill(pid, Signal::SIGSTOP);
        std::thread::sleep(stopped);
        let _ = kill(pid, Signal::SIGCONT);
        std::thread::sleep(running);
    }
    let _ = kill(pid, Signal::SIGCONT);
    let (o, _) = wait_bounded(plant, Duration::from_secs(10));
    let _ = ctrl.kill();
    let _ = ctrl.wait();
    (o, out)
}

/// Largest |q̇| in the log.
fn fastest_joint(out: &Path) -> f64 {
    ["qd1", "qd2", "qd3"]
        .iter()
        .flat_map(|c| column(&out.join("log.csv"), c))
        .fold(0.0, |m: f64, v| m.max(v.abs()))
}

/// A controller that keeps coming back late (descheduled 25 ms of every 31) is lost each time
/// after `lost_after` missed steps and takes the run back when it runs again; the fourth loss,
/// with `max_rejoins = 3`, ends the run with an error that says so, with every step up to it
/// recorded — instead of the stale held torques driving the arm into divergence.
#[test]
fn a_controller_that_keeps_coming_back_late_ends_the_run_after_max_rejoins() {
    let _alone = wall_clock_alone();
    let (o, out) = run_with_a_descheduled_controller(
        "rtlate",
        &[("duration = 2.0      # s, a", "duration = 4.0      # s, a")],
        Duration::from_millis(25),
        Duration::from_millis(6),
    );
    let err = stderr(&o);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("lost for the 4th time") && err.contains("realtime.max_rejoins"),
        "{err}"
    );
    assert!(!err.contains("diverged"), "{err}");
    let s = summary(&out);
    assert_eq!(s["status"], "failed");
    let lost = s["realtime"]["controller_lost_at"].as_array().unwrap();
    let back = s["realtime"]["controller_back_at"].as_array().unwrap();
    assert_eq!((lost.len(), back.len()), (4, 3), "{}", s["realtime"]);
    let last = lost[3].as_u64().unwrap();
    assert_eq!(
        log_rows(&out) as u64,
        last,
        "every step before the last loss is recorded"
    );
    assert!(
        last < 2000,
        "the run ended at step {last}, well before its 4000 steps"
    );
    let v = fastest_joint(&out);
    eprintln!("fastest joint {v} rad/s");
    assert!(v < 50.0, "the arm was still held: fastest joint {v} rad/s");
}

/// A controller that misses most steps but never `lost_after` in a row (here `lost_after` =
/// 200, descheduled 10 ms of every 16) is lost by its share of answered steps: more than half
/// of the last `on_time_window` steps missed.
#[test]
fn a_controller_answering_less_than_min_on_time_is_lost_though_never_lost_after_in_a_row() {
    let _alone = wall_clock_alone();
    let (o, out) = run_with_a_descheduled_controller(
        "rtrate",
        &[
            ("duration = 2.0      # s, a", "duration = 4.0      # s, a"),
            ("lost_after = 20 ", "lost_after = 200 "),
        ],
        Duration::from_millis(10),
        Duration::from_millis(6),
    );
    let err = stderr(&o);
    assert!(!o.status.success(), "{err}");
    let ev = events(&out);
    let first = ev
        .lines()
        .find(|l| l.contains("controller lost"))
        .unwrap_or_else(|| panic!("no loss in\n{ev}"));
    assert!(
        first.contains("of the last 100 steps without a valid command in time"),
        "{first}"
    );
    assert!(!err.contains("diverged"), "{err}");
}

/// The paper's circle in real time while busy threads compete for every CPU (twice as many as
/// the machine has, spinning for the whole run): whatever the load does to the commands, the
/// run either completes or ends with the lost controller named, every step up to its end
/// recorded, and the arm never diverges.
#[test]
fn under_a_cpu_hog_a_realtime_run_completes_or_ends_on_a_lost_controller_never_diverging() {
    let _alone = wall_clock_alone();
    let (dir, id) = scratch("rthog");
    let out = dir.join("out");
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let cpus = std::thread::available_parallelism().map_or(2, |n| n.get());
    let hogs: Vec<_> = (0..2 * cpus)
        .map(|_| {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let mut x = 0u64;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
                }
            })
        })
        .collect();
    let o = cosim(&[
        "run",
        "--config",
        paper_toml().to_str().unwrap(),
        "--mode",
        "realtime",
        "--cpus",
        "none",
        "--out",
        out.to_str().unwrap(),
        "--run-id",
        &id,
    ]);
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    for h in hogs {
        h.join().unwrap();
    }
    let err = stderr(&o);
    assert!(!err.contains("diverged"), "{err}");
    let s = summary(&out);
    let rows = log_rows(&out) as u64;
    if o.status.success() || !err.contains("realtime.max_rejoins") {
        // Completed, or still lost at its end: every step ran.
        assert!(
            o.status.success() || err.contains("the controller is lost"),
            "{err}"
        );
        assert_eq!(rows, 2000, "{err}");
    } else {
        // Ended at the loss after the last rejoin allowed: every step before it recorded.
        let lost = s["realtime"]["controller_lost_at"].as_array().unwrap();
        assert_eq!(Some(rows), lost.last().and_then(|l| l.as_u64()), "{err}");
    }
    let v = fastest_joint(&out);
    eprintln!(
        "fastest joint {v} rad/s over {rows} steps: {}",
        s["realtime"]
    );
    assert!(
        v < 100.0,
        "fastest joint {v} rad/s; missed steps {}",
        s["realtime"]["missed_steps"]
    );
}

/// With two null coordinates (planar 4R, r = 2, gravity) a controller killed in real-time mode
/// and restarted picks the arm up again after it sagged under the damping fallback: by the end
/// of the run the tip is back on its point and the logged null velocity tracks the restarted
/// controller's desired one. The recovery from the sag saturates joint 1 and is violent (null
/// velocities of tens of rad/s for up to a second, longer the longer the arm sagged), so the
/// tracking is judged on the last second only (from 1.5 s after the return). That both sides restart their null basis at
/// the same state is checked exactly by
/// `plant::tests::restarting_the_null_basis_matches_a_fresh_tracker`.
#[test]
fn realtime_restart_with_two_null_coordinates_recovers_null_tracking() {
    let _alone = wall_clock_alone();
    let (dir, id) = scratch("rtnull");
    let text = std::fs::read_to_string(workspace().join("configs/planar-4r.toml"))
        .unwrap()
        .replace("../models/", &format!("{}/models/", workspace().display()))
        .replace("duration = 2.0\n", "duration = 4.0\n")
        .replace(
            "type = \"circle\"\ncenter = [0.24, 0.47]   # m\nradius = 0.1            # m\nturns = 2.0\nstart_angle = 0.0       # rad: the start point is (0.34, 0.47)\nduration = 2.0          # s",
            "type = \"hold\"\npoint = [0.34, 0.47]",
        );
    assert!(text.contains("type = \"hold\"") && text.contains("duration = 4.0"));
    assert!(!text.contains("[realtime]"));
    // Only the kill (seen dead in the node list within a wait slice) may count as a loss:
    // 20 late steps in a row, which a loaded 2-core machine can cause, must not. A plant at a
    // real-time priority (where permitted; a warning otherwise) wakes on time even when the
    // spinning controller and the test share its two cores.
    let text = text + "\n[realtime]\nlost_after = 200\nfifo_priority = 50\n";
    let cfg = dir.join("4r-hold.toml");
    std::fs::write(&cfg, text).unwrap();
    let cfgs = cfg.to_str().unwrap();
    let out = dir.join("out");
    let mut pargs = plant_args(&id, cfgs, out.to_str().unwrap());
    pargs.extend(["--mode", "realtime"]);
    let plant = spawn(&pargs);
    let mut ctrl = spawn(&ctrl_args(&id, cfgs, "reconstruct"));
    // Kill once the run is about 0.9 s in, whenever the processes got going (the log is
    // flushed in blocks, so the count lags a little).
    let started = Instant::now();
    while log_rows_or_zero(&out) < 900 && started.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(5));
    }
    ctrl.kill().unwrap();
    let _ = ctrl.wait();
    std::thread::sleep(Duration::from_millis(300));
    let ctrl2 = spawn(&ctrl_args(&id, cfgs, "reconstruct"));
    let (o, _) = wait_bounded(plant, Duration::from_secs(30));
    let (oc, _) = wait_bounded(ctrl2, Duration::from_secs(30));
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(oc.status.success(), "{}", stderr(&oc));
    let s = summary(&out);
    let lost = s["realtime"]["controller_lost_at"][0].as_u64().unwrap() as usize;
    let back = s["realtime"]["controller_back_at"][0].as_u64().unwrap() as usize;
    // Judged from 1.5 s after the return: the last second, or the last half second when the
    // controller took long to come back.
    let from = (back + 1500).max(3000);
    assert!(
        back > lost && from + 500 <= 4000,
        "lost {lost}, back {back}"
    );
    let log = String::from_utf8(read(&out.join("log.csv"))).unwrap();
    let mut lines = log.lines();
    let cols: Vec<&str> = lines.next().unwrap().split(',').collect();
    let at = |name: &str| cols.iter().position(|c| *c == name).unwrap();
    let (v1, v2, d1, d2) = (at("vnull1"), at("vnull2"), at("vnull_d1"), at("vnull_d2"));
    let (p1, p2, pd1, pd2) = (at("p1"), at("p2"), at("p_d1"), at("p_d2"));
    let rows: Vec<Vec<f64>> = lines
        .map(|l| {
            l.split(',')
                .map(|x| x.parse().unwrap_or(f64::NAN))
                .collect()
        })
        .collect();
    assert_eq!(rows.len(), 4000);
    let null_err = |r: &Vec<f64>| ((r[v1] - r[d1]).powi(2) + (r[v2] - r[d2]).powi(2)).sqrt();
    let tip_err = |r: &Vec<f64>| ((r[p1] - r[pd1]).powi(2) + (r[p2] - r[pd2]).powi(2)).sqrt();
    let worst = |range: std::ops::Range<usize>, e: &dyn Fn(&Vec<f64>) -> f64| {
        rows[range].iter().map(e).fold(0.0f64, f64::max)
    };
    assert!(lost >= 900, "lost at {lost}, before the kill");
    let before = worst(300..900, &null_err);
    let after = worst(from..4000, &null_err);
    let tip = worst(from..4000, &tip_err);
    eprintln!(
        "null tracking error before the loss {before:e}, from step {from} {after:e}; tip {tip:e} m"
    );
    // Tracking is a claim about a plant that kept real time: a command that misses its budget
    // is replaced by the held one, which perturbs the arm (and the recovery is sensitive to
    // it). Measured here, with the plant at SCHED_FIFO: 21–88 such steps in these windows and
    // every bound met; without it, 260–1800, and the last second's error up to 1 rad/s. Judge
    // it only when under 100 of these 1600 steps (the window before the loss and the two
    // seconds before the end) were held.
    let held = event_steps(&out, "fallback torque \"hold\"")
        .into_iter()
        .filter(|&k| (300..900).contains(&k) || k as usize >= from - 1000)
        .count();
    if held >= 100 {
        eprintln!(
            "tracking not judged: {held} steps of the measured windows had no command in \
             time (the machine did not keep real time)"
        );
        return;
    }
    // The recovery can wrap joints by whole turns (seen: q3 at -8 rad); the joint-centre goal
    // then pulls them back with a steady null speed of about 1 rad/s, which K_null tracks with
    // a lag of about 1 % of that speed. So the error is judged against the desired null speed:
    // a null basis that differed between plant and controller (a rotation within the null
    // space) would give an error of the order of the speed itself.
    let speed = worst(from..4000, &|r: &Vec<f64>| r[d1].hypot(r[d2]));
    let allowed = 5e-3_f64.max(0.03 * speed);
    assert!(
        before < 1e-3 && after < allowed && tip < 1e-3,
        "null tracking error before the loss {before:e}, from step {from} {after:e} \
         (allowed {allowed:e}: desired null speed up to {speed:e} rad/s); \
         tip error from step {from} {tip:e} m"
    );
}

/// Ctrl-C (SIGINT) to the launcher stops both children cleanly: the plant flushes its log and
/// writes a failed summary, nothing is left running.
#[test]
fn interrupting_the_launcher_stops_both_processes_with_outputs_flushed() {
    let (dir, id) = scratch("sigint");
    let cfg = config_with(
        &dir,
        &[("duration = 2.0      # s, a", "duration = 600.0      # s, a")],
    );
    let out = dir.join("out");
    let launcher = spawn(&[
        "run",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--run-id",
        &id,
    ]);
    // Interrupt a run that is under way: wait (bounded) until its log has rows, since a
    // loaded machine may take a while to start both processes.
    let started = Instant::now();
    while log_rows_or_zero(&out) < 10 && started.elapsed() < Duration::from_secs(15) {
        std::thread::sleep(Duration::from_millis(20));
    }
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(launcher.id() as i32),
        nix::sys::signal::Signal::SIGINT,
    )
    .unwrap();
    let (o, took) = wait_bounded(launcher, Duration::from_secs(20));
    assert!(!o.status.success());
    assert!(stderr(&o).contains("interrupted"), "{}", stderr(&o));
    eprintln!("stopped after {took:?}");
    let s = summary(&out);
    assert_eq!(s["status"], "failed");
    assert!(
        s["error"].as_str().unwrap().contains("interrupted"),
        "{}",
        s["error"]
    );
    assert_eq!(log_rows(&out) as u64, s["steps"].as_u64().unwrap());
    assert!(
        wait_until_gone(&id, Duration::from_secs(5)),
        "children left running"
    );
}

/// Rows written so far to `dir/log.csv` (0 while it does not exist).
fn log_rows_or_zero(dir: &Path) -> usize {
    std::fs::read_to_string(dir.join("log.csv"))
        .map(|t| t.lines().count().saturating_sub(1))
        .unwrap_or(0)
}

/// Processes whose command line names `run_id` are gone within `limit`.
fn wait_until_gone(run_id: &str, limit: Duration) -> bool {
    let start = Instant::now();
    loop {
        let alive = std::fs::read_dir("/proc")
            .unwrap()
            .filter_map(|e| std::fs::read(e.ok()?.path().join("cmdline")).ok())
            .any(|c| {
                String::from_utf8_lossy(&c).contains(run_id)
                    && String::from_utf8_lossy(&c).contains("--run")
            });
        if !alive {
            return true;
        }
        if start.elapsed() > limit {
            return false;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A launcher killed with SIGKILL cannot forward anything; its plant notices that its parent is
/// gone and stops (outputs flushed), and the controller follows: no orphan stays behind.
#[test]
fn no_orphans_when_the_launcher_is_killed() {
    let (dir, id) = scratch("orphan");
    let cfg = config_with(
        &dir,
        &[("duration = 2.0      # s, a", "duration = 600.0      # s, a")],
    );
    let out = dir.join("out");
    let mut launcher = spawn(&[
        "run",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--run-id",
        &id,
    ]);
    std::thread::sleep(Duration::from_millis(1000));
    launcher.kill().unwrap();
    let _ = launcher.wait();
    assert!(
        wait_until_gone(&id, Duration::from_secs(10)),
        "plant or controller outlived the launcher"
    );
    let s = summary(&out);
    assert!(
        s["error"].as_str().unwrap().contains("parent"),
        "{}",
        s["error"]
    );
}

/// Eight runs at once under different run ids: each log equals its solo in-process run.
#[test]
fn eight_concurrent_runs_do_not_cross_talk() {
    let _alone = wall_clock_alone();
    let (dir, id) = scratch("eight");
    let cfg = config_with(
        &dir,
        &[("duration = 2.0      # s, a", "duration = 0.3      # s, a")],
    );
    let cfgs = cfg.to_str().unwrap();
    let names = ["clip", "reconstruct", "resolved-acceleration"];
    let children: Vec<_> = (0..8)
        .map(|i| {
            let out = dir.join(format!("run{i}"));
            let c = spawn(&[
                "run",
                "--config",
                cfgs,
                "--controller",
                names[i % names.len()],
                "--out",
                out.to_str().unwrap(),
                "--run-id",
                &format!("{id}-{i}"),
            ]);
            (i, out, c)
        })
        .collect();
    for (i, out, c) in children {
        let (o, _) = wait_bounded(c, Duration::from_secs(120));
        assert!(o.status.success(), "run {i}: {}", stderr(&o));
        let solo = dir.join(format!("solo{i}"));
        let os = cosim(&[
            "run",
            "--config",
            cfgs,
            "--controller",
            names[i % names.len()],
            "--out",
            solo.to_str().unwrap(),
            "--transport",
            "in-process",
        ]);
        assert!(os.status.success());
        assert_logs_equal(&out.join("log.csv"), &solo.join("log.csv"));
    }
}

/// A controller that sends garbage: every kind of bad command is rejected with a counted,
/// logged reason, the step gets the fallback torque, NaN never reaches the integrator, and the
/// run goes on.
#[test]
fn bad_commands_are_rejected_counted_and_replaced_by_the_fallback() {
    let (dir, id) = scratch("rogue");
    let cfg = config_with(
        &dir,
        &[("duration = 2.0      # s, a", "duration = 0.05      # s, a")],
    );
    let out = dir.join("out");
    let plant = spawn(&plant_args(
        &id,
        cfg.to_str().unwrap(),
        out.to_str().unwrap(),
    ));
    let mut link = Iox2ControllerLink::<ipc::Service>::open(&id).unwrap();
    // The controller's handshake values must match the plant's to get past the handshake.
    let model = cosim_common::formats::config::RunConfig::from_file(&cfg)
        .unwrap()
        .model()
        .unwrap();
    let mut hello = Header {
        controller_token: cosim_common::msg::new_token(),
        ..Header::for_run(&model, 1_000_000)
    };
    let plant_hello = link
        .connect(
            &JointCommand::zeroed(hello),
            Instant::now() + Duration::from_secs(10),
        )
        .unwrap();
    // Commands carry the run token of the plant's Hello and this controller's own token.
    hello.run_token = plant_hello.header.run_token;
    let mut answered = 0;
    loop {
        let s = link
            .recv_state(Instant::now() + Duration::from_secs(10))
            .unwrap();
        let k = s.header.step;
        match s.header.msg_kind() {
            Some(MsgKind::Step) => {}
            Some(MsgKind::End) => {
                let _ =
                    link.send_command(&JointCommand::zeroed(Header::with(&hello, MsgKind::End, k)));
                break;
            }
            other => panic!("unexpected {other:?}"),
        }
        let mut cmd = JointCommand::zeroed(Header::with(&hello, MsgKind::Step, k));
        match k % 10 {
            0 => cmd.tau[0] = f64::NAN,
            1 => cmd.tau[2] = f64::INFINITY,
            2 => cmd.header.dof = 4,
            3 => cmd.header.protocol = PROTOCOL_VERSION + 1,
            4 => cmd.header.step = k + 5,
            5 => cmd.header.kind = 77,
            6 => cmd.header.model_hash ^= 1,
            7 => {
                // A duplicate of an older answer first, then the real one.
                let mut old = cmd;
                old.header.step = k.saturating_sub(1);
                if k > 0 {
                    link.send_command(&old).unwrap();
                }
            }
            8 if k % 20 == 8 => cmd.tau[1] = f64::NEG_INFINITY,
            8 => {
                cmd.flags |= cosim_common::msg::FLAG_ALLOCATION_REPORTED;
                cmd.task_scale = 1.5;
            }
            _ => cmd.header.dt_ns = 2_000_000,
        }
        link.send_command(&cmd).unwrap();
        answered += 1;
    }
    let (o, _) = wait_bounded(plant, Duration::from_secs(20));
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(answered, 50);
    let s = summary(&out);
    let r = &s["rejected"];
    assert_eq!(r["non_finite_torque"], 13, "{r}");
    assert_eq!(r["bad_task_scale"], 2, "{r}");
    assert_eq!(r["wrong_dof"], 5, "{r}");
    assert_eq!(r["wrong_header"], 15, "{r}");
    assert_eq!(r["future_step"], 5, "{r}");
    assert_eq!(r["unknown_kind"], 5, "{r}");
    assert_eq!(s["stale_commands"], 5);
    assert_eq!(s["fallback_steps"], 45);
    let log = String::from_utf8(read(&out.join("log.csv"))).unwrap();
    for line in log.lines().skip(1) {
        let cols: Vec<&str> = line.split(',').collect();
        // Applied torque columns (tau1..3) are finite on every step.
        for c in &cols[14..17] {
            assert!(c.parse::<f64>().unwrap().is_finite(), "{line}");
        }
    }
    let events = events(&out);
    assert!(events.contains("rejected command (non_finite_torque): torque NaN on joint 1"));
    assert!(
        events
            .contains("rejected command (bad_task_scale): task scale 1.5 (must be within [0, 1])"),
        "{events}"
    );
}

/// Soak: a long two-process lockstep run keeps a flat memory footprint. 10⁷ steps by default
/// (`COSIM_SOAK_STEPS` to change); run it with
/// `cargo test --release -p cosim-launch --test faults soak -- --ignored --nocapture`.
#[test]
#[ignore = "long: about 80 s in a release build"]
fn soak_long_lockstep_run_has_flat_memory() {
    let steps: u64 = std::env::var("COSIM_SOAK_STEPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10_000_000);
    let (dir, id) = scratch("soak");
    let cfg = config_with(
        &dir,
        &[
            (
                "duration = 2.0      # s, a",
                &format!("duration = {:?}      # s, a", steps as f64 * 1e-3),
            ),
            ("log_every = 1 ", "log_every = 100000 "),
        ],
    );
    let out = dir.join("out");
    let o = cosim(&[
        "run",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--run-id",
        &id,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = summary(&out);
    assert_eq!(s["steps"].as_u64().unwrap(), steps);
    let (start, end) = (
        s["rss_kib"][0].as_u64().unwrap(),
        s["rss_kib"][1].as_u64().unwrap(),
    );
    println!(
        "{steps} steps in {:.1} s; plant RSS {start} KiB at the first step, {end} KiB at the last",
        s["wall_time_s"].as_f64().unwrap()
    );
    assert!(
        end < start + 1024,
        "plant memory grew from {start} to {end} KiB"
    );
}
