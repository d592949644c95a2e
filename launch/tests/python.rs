//! The Python package (`python/`) as a user gets it: installed into a virtual environment
//! with the PyPI iceoryx2 it pins, its example controller run by a real Python interpreter
//! against the real plant over iceoryx2, and compared with the Rust example of the same law.
//!
//! Needs `python3` with its `venv` module and access to PyPI (or a venv prepared by `.ci/run`
//! at `target/tmp/python-venv`).

mod common;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::Duration;

use common::*;

fn checked(what: &str, o: std::io::Result<Output>) -> Output {
    let o = o.unwrap_or_else(|e| panic!("{what}: {e}"));
    assert!(
        o.status.success(),
        "{what} failed:\n{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

/// The venv's interpreter, with the package freshly installed from `python/`.
fn python() -> &'static Path {
    static VENV: OnceLock<PathBuf> = OnceLock::new();
    VENV.get_or_init(|| {
        let venv = Path::new(env!("CARGO_TARGET_TMPDIR")).join("python-venv");
        let py = venv.join("bin/python");
        let ready = Command::new(&py)
            .args(["-c", "import iceoryx2, setuptools"])
            .output()
            .is_ok_and(|o| o.status.success());
        if !ready {
            let base = std::env::var("COSIM_PYTHON").unwrap_or_else(|_| "python3".into());
            checked(
                "python3 -m venv",
                Command::new(&base)
                    .args(["-m", "venv", "--clear"])
                    .arg(&venv)
                    .output(),
            );
            checked(
                "pip install (iceoryx2 and setuptools from PyPI)",
                Command::new(&py)
                    .args(["-m", "pip", "install", "--quiet", "setuptools>=70.1"])
                    .arg(format!("iceoryx2=={}", iceoryx2_of_cargo_lock()))
                    .output(),
            );
        }
        checked(
            "pip install ./python",
            Command::new(&py)
                .args([
                    "-m",
                    "pip",
                    "install",
                    "--quiet",
                    "--no-deps",
                    "--force-reinstall",
                    "--no-build-isolation",
                ])
                .arg(workspace().join("python"))
                .output(),
        );
        py
    })
}

/// The iceoryx2 version Cargo.lock pins.
fn iceoryx2_of_cargo_lock() -> String {
    let lock = String::from_utf8(read(&workspace().join("Cargo.lock"))).unwrap();
    let at = lock
        .find("name = \"iceoryx2\"\nversion = \"")
        .expect("iceoryx2 in Cargo.lock");
    let rest = &lock[at + "name = \"iceoryx2\"\nversion = \"".len()..];
    rest[..rest.find('"').unwrap()].to_string()
}

const EXAMPLE: &str = "python/examples/joint_pd.py";

/// A shipped configuration (URDF path made absolute) with `[controller.joint-pd]` `q_goal`
/// and `extra` appended.
fn shipped(dir: &Path, config: &str, urdf: &str, q_goal: &str, extra: &str) -> PathBuf {
    let text = String::from_utf8(read(&workspace().join("configs").join(config))).unwrap();
    let path = workspace().join("models").join(urdf);
    let text = text.replacen(
        &format!("urdf = \"../models/{urdf}\""),
        &format!("urdf = {:?}", path.to_str().unwrap()),
        1,
    );
    assert!(text.contains(&format!("{:?}", path.to_str().unwrap())));
    let p = dir.join("config.toml");
    std::fs::write(
        &p,
        format!("{text}\n[controller.joint-pd]\nq_goal = {q_goal}\n{extra}"),
    )
    .unwrap();
    p
}

/// configs/planar-4r.toml with a goal away from the start, so the arm moves.
fn planar_4r(dir: &Path, extra: &str) -> PathBuf {
    shipped(
        dir,
        "planar-4r.toml",
        "planar_4r.urdf",
        "[0.9, -0.4, 0.6, 0.2]",
        extra,
    )
}

fn spawn_cmd(program: &Path, args: &[&str]) -> Child {
    Command::new(program)
        .args(args)
        .current_dir(workspace())
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("{}: {e}", program.display()))
}

/// The plant process (`cosim plant`, the launcher's own, so that nothing beyond the binary
/// under test needs to be built).
fn plant(run: &str, cfg: &Path, out: &Path, extra: &[&str]) -> Child {
    let mut args = vec![
        "plant",
        "--run",
        run,
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    spawn_cmd(Path::new(COSIM), &args)
}

/// The Rust example's run of `cfg`, in this process (the same log as over two processes: the
/// e2e tests hold the launcher to that).
fn rust_reference(cfg: &Path, out: &Path, run: &str) {
    use cosim_controller::inprocess::InProcessLink;
    use cosim_controller::runtime::ControllerRuntime;
    use cosim_example_joint_pd::JointPd;
    let config = cosim_common::formats::config::RunConfig::from_file(cfg).unwrap();
    let model = config.model().unwrap();
    let law = JointPd::from_config(&config, &model).unwrap();
    let runtime = ControllerRuntime::with_controller(&config, &model, Box::new(law));
    let mut link = InProcessLink::new(runtime, run);
    cosim_plant_cli::run_with_outputs(run, config, run, out, false, true, &mut link)
        .expect("the Rust example's run");
}

/// The Python example as the controller of `run`; the model from `cosim model` through
/// COSIM_BIN, or from `model` when given.
fn python_controller(run: &str, cfg: &Path, model: Option<&Path>, extra: &[&str]) -> Child {
    let mut args = vec![EXAMPLE, "--run", run, "--config", cfg.to_str().unwrap()];
    if let Some(m) = model {
        args.extend(["--model", m.to_str().unwrap()]);
    }
    args.extend_from_slice(extra);
    let mut c = Command::new(python());
    c.args(&args)
        .current_dir(workspace())
        .env("COSIM_BIN", COSIM)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    c.spawn().expect("python starts")
}

fn both_succeed(a: Child, b: Child) -> (Output, Output) {
    let (oa, _) = wait_bounded(a, Duration::from_secs(60));
    let (ob, _) = wait_bounded(b, Duration::from_secs(60));
    assert!(
        oa.status.success() && ob.status.success(),
        "{}\n{}",
        stderr(&oa),
        stderr(&ob)
    );
    (oa, ob)
}

/// Largest |q_py − q_rust| over every joint and row; the logs must have the same rows.
fn max_q_difference(a: &Path, b: &Path, dof: usize) -> f64 {
    let mut worst = 0.0f64;
    for j in 1..=dof {
        let (x, y) = (column(a, &format!("q{j}")), column(b, &format!("q{j}")));
        assert_eq!(
            x.len(),
            y.len(),
            "rows of {} and {}",
            a.display(),
            b.display()
        );
        for (p, q) in x.iter().zip(&y) {
            worst = worst.max((p - q).abs());
        }
    }
    worst
}

#[test]
fn the_package_pins_the_iceoryx2_of_cargo_lock() {
    let pyproject = String::from_utf8(read(&workspace().join("python/pyproject.toml"))).unwrap();
    let pin = format!("\"iceoryx2=={}\"", iceoryx2_of_cargo_lock());
    assert!(
        pyproject.contains(&pin),
        "python/pyproject.toml lacks {pin}"
    );
}

/// The package's own tests (identity vectors of the doc, digests, SHA-1 tag, kinematics
/// against finite differences, parameters), run by the venv's interpreter.
#[test]
fn the_python_unit_tests_pass_in_the_venv() {
    let o = Command::new(python())
        .args(["-m", "unittest", "discover", "-s", "python/tests", "-v"])
        .current_dir(workspace())
        .env("COSIM_BIN", COSIM)
        .output()
        .unwrap();
    let err = stderr(&o);
    assert!(o.status.success(), "{err}");
    assert!(!err.contains("skipped="), "{err}");
    assert!(err.trim_end().ends_with("OK"), "{err}");
}

/// The Python example, started before or after the plant, gives the log of the Rust example
/// of the same law to 1e-9 rad, while the arm moves by a radian; the plant records its name.
#[test]
fn the_python_example_matches_the_rust_one_in_either_start_order() {
    let (dir, id) = scratch("py-order");
    let cfg = planar_4r(&dir, "");
    let model = dir.join("model.json");
    let o = cosim(&["model", "--config", cfg.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    std::fs::write(&model, &o.stdout).unwrap();

    let reference = dir.join("rust");
    rust_reference(&cfg, &reference, &format!("{id}-rs"));
    let q1 = column(&reference.join("log.csv"), "q1");
    assert!((q1[q1.len() - 1] - q1[0]).abs() > 0.5, "the arm moves");

    for (k, plant_first) in [true, false].into_iter().enumerate() {
        let run = format!("{id}-{k}");
        let out = dir.join(format!("py{k}"));
        // One order reads the model from model.json, the other asks `cosim model`.
        let m = plant_first.then_some(model.as_path());
        let (first, second) = if plant_first {
            let a = plant(&run, &cfg, &out, &[]);
            std::thread::sleep(Duration::from_millis(300));
            (a, python_controller(&run, &cfg, m, &[]))
        } else {
            let a = python_controller(&run, &cfg, m, &[]);
            std::thread::sleep(Duration::from_millis(300));
            (a, plant(&run, &cfg, &out, &[]))
        };
        let (oa, ob) = both_succeed(first, second);
        let py_err = if plant_first {
            stderr(&ob)
        } else {
            stderr(&oa)
        };
        assert!(py_err.contains("joint-pd: answered 2000 steps"), "{py_err}");
        let d = max_q_difference(&out.join("log.csv"), &reference.join("log.csv"), 4);
        assert!(d <= 1e-9, "order {k}: Python and Rust part by {d:e} rad");
        assert_eq!(
            summary(&out)["controllers"],
            serde_json::json!([{"name": "joint-pd", "from_step": 0}])
        );
    }
}

/// The same on the 7-DOF arm, whose joints turn about oblique axes in rotated frames: the
/// package's spatial kinematics and gravity against the Rust ones, through the whole run.
#[test]
fn the_python_example_matches_the_rust_one_on_the_7_dof_arm() {
    let (dir, id) = scratch("py-panda");
    let cfg = shipped(
        &dir,
        "panda.toml",
        "panda_like.urdf",
        "[0.2, -0.5, 0.3, -2.0, 0.1, 1.8, 0.6]",
        "",
    );
    let (rs, py) = (dir.join("rust"), dir.join("py"));
    rust_reference(&cfg, &rs, &format!("{id}-rs"));
    let p = plant(&format!("{id}-py"), &cfg, &py, &[]);
    let c = python_controller(&format!("{id}-py"), &cfg, None, &[]);
    both_succeed(p, c);
    let moved = (1..=7)
        .map(|j| {
            let q = column(&rs.join("log.csv"), &format!("q{j}"));
            (q[q.len() - 1] - q[0]).abs()
        })
        .fold(0.0, f64::max);
    assert!(moved > 0.1, "the arm moves: {moved} rad at most");
    let d = max_q_difference(&py.join("log.csv"), &rs.join("log.csv"), 7);
    assert!(d <= 1e-9, "Python and Rust part by {d:e} rad");
}

/// `cosim run --controller-cmd` with the Python example on configs/planar-4r.toml: the
/// launcher supervises it, and summary.json records the command and the controller's name.
#[test]
fn cosim_run_runs_a_python_command_and_records_it() {
    let (dir, id) = scratch("py-run");
    let cfg = planar_4r(&dir, "");
    let out = dir.join("out");
    let cmd = format!(
        "'{}' '{}'",
        python().display(),
        workspace().join(EXAMPLE).display()
    );
    let o = cosim(&[
        "run",
        "--config",
        cfg.to_str().unwrap(),
        "--controller-cmd",
        &cmd,
        "--out",
        out.to_str().unwrap(),
        "--run-id",
        &id,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = summary(&out);
    assert!(
        s["label"]
            .as_str()
            .unwrap()
            .contains("examples/joint_pd.py"),
        "{s}"
    );
    assert_eq!(s["controllers"][0]["name"], "joint-pd", "{s}");
    assert_eq!(s["steps"], 2000);
}

/// In real time the Python controller keeps a 1 kHz plant supplied: the run completes with
/// every step integrated and the controller named.
#[test]
fn the_python_example_runs_in_real_time() {
    let (dir, id) = scratch("py-rt");
    // The run judges the Python runtime against the wall clock, not a busy machine's lateness:
    // the rules for mostly late commands (docs/realtime.md, "Under load") are off.
    let cfg = planar_4r(&dir, "[realtime]\nmin_on_time = 0.0\nmax_rejoins = 1000\n");
    let out = dir.join("out");
    let p = plant(&id, &cfg, &out, &["--mode", "realtime"]);
    let c = python_controller(&id, &cfg, None, &["--wait", "block"]);
    both_succeed(p, c);
    let s = summary(&out);
    assert_eq!(s["status"], "ok", "{s}");
    assert_eq!(s["steps"], 2000, "{s}");
    assert!(s["realtime"].is_object(), "{s}");
    assert_eq!(s["controllers"][0]["name"], "joint-pd", "{s}");
}

/// SIGTERM to the Python controller mid-run: it says goodbye, the plant ends the run with that
/// reason and keeps its rows.
#[test]
fn the_python_controller_says_goodbye_on_sigterm() {
    let (dir, id) = scratch("py-term");
    let cfg = planar_4r(&dir, "");
    let text = std::fs::read_to_string(&cfg).unwrap();
    let text = text.replacen("duration = 2.0", "duration = 600.0", 1);
    std::fs::write(&cfg, text).unwrap();
    let out = dir.join("out");
    let p = plant(&id, &cfg, &out, &[]);
    let c = python_controller(&id, &cfg, None, &[]);
    std::thread::sleep(Duration::from_millis(1500));
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(c.id() as i32),
        nix::sys::signal::Signal::SIGTERM,
    )
    .unwrap();
    let (oc, _) = wait_bounded(c, Duration::from_secs(20));
    let (op, _) = wait_bounded(p, Duration::from_secs(20));
    assert!(!oc.status.success() && !op.status.success());
    assert!(
        stderr(&oc).contains("stopped by a signal"),
        "{}",
        stderr(&oc)
    );
    assert!(
        stderr(&op).contains("stopped by a signal"),
        "{}",
        stderr(&op)
    );
    let rows = column(&out.join("log.csv"), "q1").len();
    assert!(rows > 10, "rows kept: {rows}");
    assert_eq!(summary(&out)["status"], "failed");
}

/// A Python controller set up without the torque limits meets a plant with them: both refuse
/// the run and name the part that differs; a misspelt parameter is refused by name.
#[test]
fn the_python_controller_names_a_model_mismatch_and_a_bad_parameter() {
    let (dir, id) = scratch("py-bad");
    let cfg = planar_4r(&dir, "");
    let out = dir.join("out");
    let p = plant(&id, &cfg, &out, &[]);
    let c = python_controller(&id, &cfg, None, &["--no-torque-limits"]);
    let (oc, _) = wait_bounded(c, Duration::from_secs(30));
    let (op, _) = wait_bounded(p, Duration::from_secs(30));
    assert!(!oc.status.success() && !op.status.success());
    for e in [stderr(&oc), stderr(&op)] {
        assert!(
            e.contains("handshake mismatch on model hash")
                && e.contains("the models differ in joint 1 torque limit"),
            "{e}"
        );
    }

    let (dir, id) = scratch("py-param");
    let cfg = planar_4r(&dir, "kx = 3.0\n");
    let c = python_controller(&id, &cfg, None, &[]);
    let (oc, _) = wait_bounded(c, Duration::from_secs(30));
    assert!(!oc.status.success());
    assert!(
        stderr(&oc).contains("controller.joint-pd.kx: unknown parameter"),
        "{}",
        stderr(&oc)
    );
}
