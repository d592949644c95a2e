//! `cosim new controller`: the crates it writes build against this checkout in its target
//! directory, a second one compiling nothing but itself, and run as the controller of a
//! lockstep run: it holds a vertical arm against gravity and moves each joint to its goal as its
//! computed-torque law says. Bad names, existing directories and a directory that is not a
//! checkout are refused by name.

mod common;

use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use common::*;

/// Runs `cmd` at most `limit`, its stdout and stderr through files (a pipe that fills would
/// stall a long build); kills it and fails the test past the limit.
fn run_bounded(mut cmd: Command, dir: &Path, what: &str, limit: Duration) -> (Output, Duration) {
    let (out_path, err_path) = (
        dir.join(format!("{what}.out")),
        dir.join(format!("{what}.err")),
    );
    let mut child = cmd
        .stdin(Stdio::null())
        .stdout(File::create(&out_path).unwrap())
        .stderr(File::create(&err_path).unwrap())
        .spawn()
        .unwrap_or_else(|e| panic!("{what}: cannot start: {e}"));
    let start = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if start.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "{what}: still running after {limit:?}; stderr:\n{}",
                std::fs::read_to_string(&err_path).unwrap_or_default()
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let output = Output {
        status,
        stdout: read(&out_path),
        stderr: read(&err_path),
    };
    (output, start.elapsed())
}

fn cosim_bounded(args: &[&str], dir: &Path, what: &str) -> Output {
    let mut cmd = Command::new(COSIM);
    cmd.args(args);
    run_bounded(cmd, dir, what, Duration::from_secs(60)).0
}

/// The target directory this test's `cosim` was built in (`<target>/<profile>/cosim`).
fn target_dir() -> PathBuf {
    Path::new(COSIM)
        .parent()
        .and_then(Path::parent)
        .expect("cosim sits in <target>/<profile>/")
        .to_path_buf()
}

/// The registry dependencies and cosim's own crates a build compiled: the names of its
/// `Compiling NAME vX (…)` lines.
fn compiled(stderr: &str) -> Vec<String> {
    stderr
        .lines()
        .filter_map(|l| l.trim_start().strip_prefix("Compiling "))
        .filter_map(|l| l.split_whitespace().next())
        .map(String::from)
        .collect()
}

/// Writes a controller crate called `name` into `dir` with `cosim new controller` and builds
/// it offline; returns the crates the build compiled.
fn new_and_build(dir: &Path, name: &str) -> Vec<String> {
    let krate = dir.join(name);
    let o = cosim_bounded(
        &["new", "controller", name, "--dir", krate.to_str().unwrap()],
        dir,
        &format!("new-{name}"),
    );
    let said = stdout(&o);
    assert!(o.status.success(), "{}", stderr(&o));
    for f in [
        "Cargo.toml",
        "Cargo.lock",
        ".cargo/config.toml",
        "src/main.rs",
    ] {
        assert!(krate.join(f).is_file(), "{f} not written");
        assert!(said.contains(f), "the message does not name {f}:\n{said}");
    }
    assert!(
        said.contains("cargo build --release") && said.contains("--controller-cmd"),
        "{said}"
    );
    // nalgebra as cosim's workspace has it (the API's types are that version's), and
    // cosim's release profile.
    let ws: toml::Table =
        toml::from_str(&std::fs::read_to_string(workspace().join("Cargo.toml")).unwrap()).unwrap();
    let manifest: toml::Table =
        toml::from_str(&std::fs::read_to_string(krate.join("Cargo.toml")).unwrap()).unwrap();
    assert_eq!(
        manifest["dependencies"]["nalgebra"],
        ws["workspace"]["dependencies"]["nalgebra"]
    );
    assert_eq!(
        manifest["profile"]["release"]["debug"],
        ws["profile"]["release"]["debug"]
    );

    // Offline, into the target directory this test's cosim was built in: the checkout's,
    // which the crate's .cargo/config.toml names, unless CARGO_TARGET_DIR moved it.
    let target = target_dir();
    let mut build = Command::new(std::env::var_os("CARGO").unwrap_or("cargo".into()));
    build
        .args(["build", "--release", "--offline"])
        .current_dir(&krate)
        .env_remove("CARGO_TARGET_DIR");
    let checkout_target = std::fs::canonicalize(workspace().join("target")).ok();
    if std::fs::canonicalize(&target).ok() != checkout_target {
        build.env("CARGO_TARGET_DIR", &target);
    }
    let (o, took) = run_bounded(
        build,
        dir,
        &format!("build-{name}"),
        Duration::from_secs(900),
    );
    let err = stderr(&o);
    assert!(o.status.success(), "cargo build failed:\n{err}");
    let names = compiled(&err);
    eprintln!(
        "{name} built in {took:.1?}, compiling {}: {names:?}",
        names.len()
    );
    assert!(names.iter().any(|n| n == name), "{err}");
    names
}

/// Removes what the build of `name` left in the shared target directory (each run of this
/// test builds crates of new names, so that each is compiled).
fn remove_artifacts(name: &str) {
    let release = target_dir().join("release");
    let _ = std::fs::remove_file(release.join(name));
    let _ = std::fs::remove_file(release.join(format!("{name}.d")));
    let stem = name.replace('-', "_");
    for dir in ["deps", ".fingerprint"] {
        let Ok(entries) = std::fs::read_dir(release.join(dir)) else {
            continue;
        };
        for e in entries.flatten() {
            let f = e.file_name().to_string_lossy().into_owned();
            if f.starts_with(&format!("{stem}-")) || f.starts_with(&format!("{name}-")) {
                let p = e.path();
                let _ = std::fs::remove_dir_all(&p).or_else(|_| std::fs::remove_file(&p));
            }
        }
    }
}

#[test]
fn a_generated_crate_builds_on_the_shared_target_and_drives_a_run_as_its_law_says() {
    let (dir, id) = scratch("newctl");
    let first = format!("law-a{}", std::process::id());
    let second = format!("law-b{}", std::process::id());
    let name = second.as_str();
    // The first crate built against a checkout may compile dependencies (see
    // docs/controllers.md); whatever it compiled, the next compiles only itself.
    new_and_build(&dir, &first);
    let names = new_and_build(&dir, name);
    remove_artifacts(&first);
    assert_eq!(
        names,
        [name],
        "a second controller crate compiled more than itself"
    );
    let target = target_dir();
    let binary = target.join("release").join(name);
    assert!(binary.is_file(), "no {}", binary.display());

    // Held against gravity: the planar 4R arm is vertical, so only g(q) keeps it still.
    let config = workspace().join("configs/planar-4r.toml");
    let hold = dir.join("hold");
    let o = cosim_bounded(
        &[
            "run",
            "--config",
            config.to_str().unwrap(),
            "--controller-cmd",
            binary.to_str().unwrap(),
            "--out",
            hold.to_str().unwrap(),
            "--run-id",
            &format!("{id}-hold"),
            "--set",
            "sim.duration=0.3",
            "--quiet",
        ],
        &dir,
        "hold",
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let log = hold.join("log.csv");
    let lines = String::from_utf8(read(&log)).unwrap().lines().count();
    assert_eq!(lines, 301, "a header and one row per step of 0.3 s at 1 ms");
    let s = summary(&hold);
    assert_eq!(s["status"], "ok", "{s}");
    assert_eq!(s["controllers"][0]["name"], name, "{s}");
    let mut q0 = Vec::new();
    for j in 1..=4 {
        let q = column(&log, &format!("q{j}"));
        let drift = q.iter().map(|x| (x - q[0]).abs()).fold(0.0, f64::max);
        assert!(drift < 1e-9, "joint {j} drifted by {drift:e} rad");
        q0.push(q[0]);
    }
    let tau1 = column(&log, "tau1");
    assert!(
        tau1[0].abs() > 1.0,
        "joint 1 holds the arm's weight: τ1 = {}",
        tau1[0]
    );

    // To a goal 0.05 rad away on every joint (no torque limits, so that nothing clips the
    // law): each joint's error follows e(t) = e0 (1 + ωt) e^(−ωt), ω = 10 rad/s.
    let goal: Vec<String> = q0.iter().map(|q| format!("{:?}", q + 0.05)).collect();
    let step = dir.join("step");
    let o = cosim_bounded(
        &[
            "run",
            "--config",
            config.to_str().unwrap(),
            "--controller-cmd",
            binary.to_str().unwrap(),
            "--out",
            step.to_str().unwrap(),
            "--run-id",
            &format!("{id}-step"),
            "--no-torque-limits",
            "--set",
            "sim.duration=0.5",
            "--set",
            &format!("controller.{name}.q_goal=[{}]", goal.join(", ")),
            "--quiet",
        ],
        &dir,
        "step",
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let log = step.join("log.csv");
    let t = column(&log, "t");
    for j in 1..=4 {
        let q = column(&log, &format!("q{j}"));
        let worst = t
            .iter()
            .zip(&q)
            .map(|(t, q)| {
                let e = q0[j - 1] + 0.05 - q;
                let want = 0.05 * (1.0 + 10.0 * t) * (-10.0 * t).exp();
                (e - want).abs()
            })
            .fold(0.0, f64::max);
        assert!(
            worst < 1e-3,
            "joint {j}: the error departs from the closed form by {worst:e} rad"
        );
        let last = q0[j - 1] + 0.05 - q[q.len() - 1];
        assert!(
            last.abs() < 0.1 * 0.05,
            "joint {j}: error {last} rad at the end"
        );
    }
    remove_artifacts(name);
}

#[test]
fn a_bad_name_an_existing_directory_and_a_directory_that_is_no_checkout_are_refused() {
    let (dir, _) = scratch("newbad");
    let krate = dir.join("x");
    for (name, says) in [
        ("My Law", "lower-case"),
        ("9lives", "start with a letter"),
        ("fn", "keyword"),
        ("cosim-plant", "a package cosim builds"),
        ("joint-pd", "a binary of cosim's"),
    ] {
        let o = cosim(&["new", "controller", name, "--dir", krate.to_str().unwrap()]);
        let err = stderr(&o);
        assert!(!o.status.success(), "{name:?} was accepted");
        assert!(
            err.starts_with("cosim new: error:") && err.contains(says),
            "{name:?}: {err}"
        );
        assert!(!krate.exists(), "{name:?}: a directory was written");
    }

    std::fs::create_dir_all(&krate).unwrap();
    std::fs::write(krate.join("keep.txt"), "mine").unwrap();
    let o = cosim(&[
        "new",
        "controller",
        "fine",
        "--dir",
        krate.to_str().unwrap(),
    ]);
    let err = stderr(&o);
    assert!(
        !o.status.success() && err.contains("exists already"),
        "{err}"
    );
    assert_eq!(
        std::fs::read_to_string(krate.join("keep.txt")).unwrap(),
        "mine"
    );
    assert!(!krate.join("Cargo.toml").exists());

    let elsewhere = dir.join("y");
    let o = cosim(&[
        "new",
        "controller",
        "fine",
        "--dir",
        elsewhere.to_str().unwrap(),
        "--cosim",
        dir.to_str().unwrap(),
    ]);
    let err = stderr(&o);
    assert!(
        !o.status.success() && err.contains("not a cosim checkout"),
        "{err}"
    );
    assert!(!elsewhere.exists());
}
