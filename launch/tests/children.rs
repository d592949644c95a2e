//! What a controller command leaves behind, and a controller that dies at start-up, through
//! the launcher: the processes a controller command starts (a double fork, a `setsid` child,
//! those of a hand-over's command, those of a controller that ignores SIGTERM) end with the
//! run, and a controller that fails at once ends the run at once, with its own error first.

mod common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::*;

/// The paper configuration for `seconds` of simulated time (a short lockstep run).
fn short_config(dir: &Path, seconds: f64, extra: &str) -> PathBuf {
    let cfg = config_with(
        dir,
        &[(
            "duration = 2.0      # s, a",
            &format!("duration = {seconds:?}      # s, a"),
        )],
    );
    if !extra.is_empty() {
        let text = std::fs::read_to_string(&cfg).unwrap();
        std::fs::write(&cfg, format!("{text}\n{extra}\n")).unwrap();
    }
    cfg
}

/// `sh -c '…'` that runs `before` (a command ending with `;` or `&`), then `exec`s the built-in clip controller with the flags
/// the launcher appends (as a controller command, split as a shell splits words).
fn shell_controller(before: &str) -> String {
    format!("sh -c '{before} exec \"$COSIM_BIN\" controller --controller clip \"$@\"' x")
}

/// A `sleep SECONDS` started in the background by a subshell that exits at once (a double
/// fork), its stdio detached from the run's; its pid is written to `pidfile`.
fn double_fork(seconds: u32, pidfile: &Path) -> String {
    format!(
        "(sleep {seconds} </dev/null >/dev/null 2>&1 & echo $! > {});",
        pidfile.display()
    )
}

/// The pid written to `pidfile`, waited for at most 10 s (a background child writes it).
fn read_pid(pidfile: &Path) -> i32 {
    let start = Instant::now();
    loop {
        if let Some(pid) = std::fs::read_to_string(pidfile)
            .ok()
            .and_then(|t| t.trim().parse().ok())
        {
            return pid;
        }
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "{} was never written",
            pidfile.display()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Fields of /proc/PID/stat after the command name: state, ppid (None: no such process).
fn proc_state(pid: i32) -> Option<(char, i32)> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = &stat[stat.rfind(')')? + 2..];
    let mut f = rest.split_whitespace();
    let state = f.next()?.chars().next()?;
    let ppid = f.next()?.parse().ok()?;
    Some((state, ppid))
}

/// `pid` is a live `sleep SECONDS` (not a zombie, not a process that reused the pid).
fn sleeping(pid: i32, seconds: u32) -> bool {
    let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
    cmdline == format!("sleep\0{seconds}\0").as_bytes()
        && proc_state(pid).is_some_and(|(s, _)| s != 'Z')
}

/// Waits at most `limit` for the `sleep SECONDS` of `pid` to be gone; one still running is
/// killed (so a failing test leaves nothing behind) and reported.
fn gone_within(pid: i32, seconds: u32, limit: Duration) -> bool {
    let start = Instant::now();
    while sleeping(pid, seconds) {
        if start.elapsed() > limit {
            let _ = nix::sys::signal::kill(
                nix::unistd::Pid::from_raw(pid),
                nix::sys::signal::Signal::SIGKILL,
            );
            return false;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    true
}

fn run_with(cfg: &Path, controller_cmd: &str, out: &Path, id: &str) -> std::process::Output {
    let launcher = spawn(&[
        "run",
        "--config",
        cfg.to_str().unwrap(),
        "--controller-cmd",
        controller_cmd,
        "--out",
        out.to_str().unwrap(),
        "--run-id",
        id,
        "--quiet",
    ]);
    wait_bounded(launcher, Duration::from_secs(40)).0
}

#[test]
fn a_double_forked_child_of_a_controller_command_ends_with_the_run() {
    let (dir, id) = scratch("kids-fork");
    let cfg = short_config(&dir, 0.3, "");
    let pidfile = dir.join("sleep.pid");
    let cmd = shell_controller(&double_fork(120, &pidfile));
    let o = run_with(&cfg, &cmd, &dir.join("out"), &id);
    assert!(o.status.success(), "{}", stderr(&o));
    let pid = read_pid(&pidfile);
    assert!(
        gone_within(pid, 120, Duration::from_secs(5)),
        "sleep 120 (pid {pid}) outlived the run"
    );
    assert!(
        stderr(&o).contains("left behind"),
        "the launcher says what it ended: {}",
        stderr(&o)
    );
}

#[test]
fn a_setsid_child_of_a_controller_command_ends_with_the_run() {
    let (dir, id) = scratch("kids-setsid");
    let cfg = short_config(&dir, 0.3, "");
    let pidfile = dir.join("sleep.pid");
    // A new session and process group of its own: only the launcher's subreaper keeps it.
    let cmd = shell_controller(&format!(
        "setsid sh -c \"echo \\$\\$ > {}; exec sleep 120\" </dev/null >/dev/null 2>&1 &",
        pidfile.display()
    ));
    let o = run_with(&cfg, &cmd, &dir.join("out"), &id);
    assert!(o.status.success(), "{}", stderr(&o));
    let pid = read_pid(&pidfile);
    assert!(
        gone_within(pid, 120, Duration::from_secs(5)),
        "setsid sleep 120 (pid {pid}) outlived the run"
    );
}

#[test]
fn a_child_of_a_handover_command_ends_with_the_run() {
    let (dir, id) = scratch("kids-handover");
    let pidfile = dir.join("sleep.pid");
    let successor = shell_controller(&double_fork(120, &pidfile));
    let cfg = short_config(
        &dir,
        0.3,
        &format!("[[handover]]\nat = 0.1\ncommand = '''{successor}'''"),
    );
    let out = dir.join("out");
    let o = cosim(&[
        "run",
        "--config",
        cfg.to_str().unwrap(),
        "--controller",
        "clip",
        "--out",
        out.to_str().unwrap(),
        "--run-id",
        &id,
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        summary(&out)["controllers"][1]["from_step"],
        100,
        "the command took over"
    );
    let pid = read_pid(&pidfile);
    assert!(
        gone_within(pid, 120, Duration::from_secs(5)),
        "the hand-over command's sleep 120 (pid {pid}) outlived the run"
    );
}

/// A controller command that ignores SIGTERM and does not end after the plant's `End` (it
/// goes on sleeping), with a child that ignores it too: both are killed a bounded time after
/// the plant has ended, and the run, whose plant ended ok, succeeds with a warning.
#[test]
fn a_controller_that_ignores_sigterm_is_killed_with_its_children() {
    let (dir, id) = scratch("kids-term");
    let cfg = short_config(&dir, 0.3, "");
    let (child_pid, self_pid) = (dir.join("sleep.pid"), dir.join("self.pid"));
    let cmd = format!(
        "sh -c 'trap \"\" TERM; {} \"$COSIM_BIN\" controller --controller clip \"$@\"; \
         echo $$ > {}; exec sleep 60' x",
        double_fork(120, &child_pid),
        self_pid.display()
    );
    let o = run_with(&cfg, &cmd, &dir.join("out"), &id);
    let err = stderr(&o);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("still running") && err.contains("SIGKILL"),
        "the launcher says how it stopped the controller: {err}"
    );
    let (child, controller) = (read_pid(&child_pid), read_pid(&self_pid));
    assert!(
        gone_within(controller, 60, Duration::from_secs(5)),
        "the controller (pid {controller}) outlived the run"
    );
    assert!(
        gone_within(child, 120, Duration::from_secs(5)),
        "its sleep 120 (pid {child}) outlived the run"
    );
}

/// While a run goes on, a process its controller orphaned is the launcher's child (the
/// launcher is a child subreaper), and once it exits the launcher reaps it: no zombie
/// accumulates over a long run (or a sweep).
#[test]
fn orphans_of_a_controller_are_adopted_and_reaped_while_the_run_goes_on() {
    let (dir, id) = scratch("kids-reap");
    let cfg = short_config(&dir, 600.0, "");
    let pidfile = dir.join("sleep.pid");
    let cmd = shell_controller(&double_fork(1, &pidfile));
    let out = dir.join("out");
    let launcher = spawn(&[
        "run",
        "--config",
        cfg.to_str().unwrap(),
        "--controller-cmd",
        &cmd,
        "--out",
        out.to_str().unwrap(),
        "--run-id",
        &id,
        "--quiet",
    ]);
    let launcher_pid = launcher.id() as i32;
    let pid = read_pid(&pidfile);
    // Its parent is the subshell until that exits, then the launcher; once it exits after its
    // second it is reaped (not left a zombie of the launcher).
    let start = Instant::now();
    let (mut adopted, mut reaped) = (false, false);
    while start.elapsed() < Duration::from_secs(10) {
        match proc_state(pid) {
            Some((_, ppid)) => adopted |= ppid == launcher_pid,
            None => {
                reaped = true;
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let running = proc_state(launcher_pid).is_some_and(|(s, _)| s != 'Z');
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(launcher_pid),
        nix::sys::signal::Signal::SIGINT,
    )
    .unwrap();
    let (o, _) = wait_bounded(launcher, Duration::from_secs(20));
    assert!(running, "the run ended too early: {}", stderr(&o));
    assert!(adopted, "the orphan's parent became the launcher");
    assert!(reaped, "the orphan (pid {pid}) was left a zombie");
}

/// A controller that exits with status 3 at once: the launcher stops the plant at once (it
/// does not wait for the plant's connect timeout) and its error starts with the controller's
/// exit status and what it wrote on stderr.
#[test]
fn a_controller_that_dies_at_start_up_ends_the_run_at_once_with_its_own_error() {
    let (dir, id) = scratch("kids-fail");
    let cfg = config_with(&dir, &[("connect_timeout = 30.0", "connect_timeout = 5.0")]);
    let script = dir.join("fail.sh");
    std::fs::write(
        &script,
        "#!/bin/sh\necho 'fail.sh: no licence for this arm' >&2\nexit 3\n",
    )
    .unwrap();
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&script, std::fs::Permissions::from_mode(0o755)).unwrap();
    }
    let out = dir.join("out");
    let o = run_with(&cfg, script.to_str().unwrap(), &out, &id);
    assert!(!o.status.success());
    let err = stderr(&o);
    let line = err
        .lines()
        .find(|l| l.starts_with("cosim run: error:"))
        .unwrap_or_else(|| panic!("no error line: {err}"));
    let (controller, plant) = (line.find("controller"), line.find("plant"));
    assert!(
        controller.is_some() && (plant.is_none() || controller < plant),
        "the controller's failure comes first: {line}"
    );
    assert!(line.contains("exit status: 3"), "{line}");
    assert!(
        line.contains("fail.sh: no licence for this arm"),
        "its last stderr line: {line}"
    );
    assert!(line.contains("stopped by the launcher"), "{line}");
    // The plant was stopped by the launcher, not by its own connect timeout.
    assert!(!err.contains("no message from the controller"), "{err}");
    if let Ok(text) = std::fs::read_to_string(out.join("summary.json")) {
        let s: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert!(
            s["error"].as_str().unwrap_or("").contains("interrupted"),
            "{s}"
        );
    }
}
