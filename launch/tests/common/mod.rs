//! Helpers shared by the end-to-end tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

pub const COSIM: &str = env!("CARGO_BIN_EXE_cosim");

pub fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

pub fn paper_toml() -> PathBuf {
    workspace().join("configs/paper.toml")
}

/// A fresh directory and run id for one test.
pub fn scratch(name: &str) -> (PathBuf, String) {
    static N: AtomicU32 = AtomicU32::new(0);
    let id = format!(
        "t-{name}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    );
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(&id);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    (dir, id)
}

pub fn cosim(args: &[&str]) -> Output {
    Command::new(COSIM)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .expect("cosim runs")
}

pub fn spawn(args: &[&str]) -> Child {
    Command::new(COSIM)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("cosim starts")
}

/// Waits for a child at most `limit`; kills it and fails the test if it is still running.
pub fn wait_bounded(mut c: Child, limit: Duration) -> (Output, Duration) {
    let start = Instant::now();
    loop {
        if c.try_wait().unwrap().is_some() {
            return (c.wait_with_output().unwrap(), start.elapsed());
        }
        if start.elapsed() > limit {
            let _ = c.kill();
            let out = c.wait_with_output().unwrap();
            panic!(
                "process still running after {limit:?}; stderr: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Column `name` of a log (or any CSV of numbers with a header), every row.
pub fn column(p: &Path, name: &str) -> Vec<f64> {
    let t = cosim_plant::output::read_log(p).unwrap();
    let i = t
        .column(name)
        .unwrap_or_else(|| panic!("no column {name} in {}", p.display()));
    t.rows.iter().map(|r| r[i]).collect()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

pub fn read(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

pub fn summary(dir: &Path) -> serde_json::Value {
    serde_json::from_slice(&read(&dir.join("summary.json"))).unwrap()
}

/// The text of the paper config with each `from` replaced by its `to` once (each must be there).
pub fn paper_text_with(edits: &[(&str, &str)]) -> String {
    let mut text = std::fs::read_to_string(paper_toml()).unwrap();
    for (from, to) in edits {
        assert!(text.contains(from), "{from:?} not in paper.toml");
        text = text.replacen(from, to, 1);
    }
    text
}

/// A copy of the paper config with some text replaced, written into `dir`.
pub fn config_with(dir: &Path, edits: &[(&str, &str)]) -> PathBuf {
    let text = paper_text_with(edits);
    let p = dir.join("config.toml");
    std::fs::write(&p, text).unwrap();
    p
}

pub fn run_cmd(
    config: &Path,
    controller: &str,
    out: &Path,
    transport: &str,
    run_id: &str,
) -> Output {
    cosim(&[
        "run",
        "--config",
        config.to_str().unwrap(),
        "--controller",
        controller,
        "--out",
        out.to_str().unwrap(),
        "--transport",
        transport,
        "--run-id",
        run_id,
    ])
}

pub fn assert_logs_equal(a: &Path, b: &Path) {
    let (x, y) = (read(a), read(b));
    if x != y {
        let (xs, ys) = (String::from_utf8_lossy(&x), String::from_utf8_lossy(&y));
        let first = xs.lines().zip(ys.lines()).position(|(p, q)| p != q);
        panic!(
            "{} and {} differ (first differing line {first:?})",
            a.display(),
            b.display()
        );
    }
}

pub fn plant_args<'a>(id: &'a str, cfg: &'a str, out: &'a str) -> Vec<&'a str> {
    vec!["plant", "--run", id, "--config", cfg, "--out", out]
}

pub fn ctrl_args<'a>(id: &'a str, cfg: &'a str, name: &'a str) -> Vec<&'a str> {
    vec![
        "controller",
        "--run",
        id,
        "--config",
        cfg,
        "--controller",
        name,
    ]
}

/// Held by each real-time test and by the tests of its file that would run beside it: a
/// real-time test measures what a plant does against the wall clock, which busy lockstep
/// pairs on the machine's two cores would distort. (Tests of one file run in parallel
/// otherwise.)
pub fn wall_clock_alone() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// A check this machine cannot make (`what`: a short key, `why`: the reason). Outside CI the
/// skip is noted on stderr and the test passes; with `CI` set it fails unless `what` is one of
/// the comma-separated keys of `COSIM_DECLARED_SKIPS` (.ci/run declares those its machines are
/// known to lack), so that CI never passes a check it did not make without saying so.
pub fn skip(what: &str, why: &str) {
    skip_under(
        std::env::var_os("CI").is_some(),
        &std::env::var("COSIM_DECLARED_SKIPS").unwrap_or_default(),
        what,
        why,
    );
}

/// [`skip`] with the environment given: `ci` whether `CI` is set, `declared` the keys.
pub fn skip_under(ci: bool, declared: &str, what: &str, why: &str) {
    if ci && !declared.split(',').any(|d| d.trim() == what) {
        panic!(
            "a check was skipped under CI ({what}: {why}); make it possible on this machine, or \
             declare the skip in COSIM_DECLARED_SKIPS"
        );
    }
    eprintln!("skipped ({what}): {why}");
}

/// Edits of configs/paper.toml that switch off the real-time rules for a controller whose
/// commands are mostly late (`min_on_time`, `max_rejoins`; docs/realtime.md, "Under load"),
/// for the tests that judge something else (a hand-over's gap, a host falling silent): a busy
/// machine's lateness must not end those runs. launch/tests/faults.rs tests the rules.
pub const LOAD_RULES_OFF: [(&str, &str); 2] = [
    ("min_on_time = 0.5 ", "min_on_time = 0.0 "),
    ("max_rejoins = 3 ", "max_rejoins = 1000 "),
];
