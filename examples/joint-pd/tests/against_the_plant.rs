//! The `joint-pd` binary as the controller process of a real plant over iceoryx2: the plant
//! runs in this test's process (the `cosim-plant` library), the controller is the example's
//! own binary, started the way a user starts it.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use cosim_plant::output::read_log;
use cosim_plant_cli::{main_with, Mode, PlantArgs};

const JOINT_PD: &str = env!("CARGO_BIN_EXE_joint-pd");

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// A fresh directory and run id.
fn scratch(name: &str) -> (PathBuf, String) {
    let id = format!("t-jpd-{name}-{}", std::process::id());
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(&id);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    (dir, id)
}

/// configs/planar-4r.toml with `extra` appended, in `dir` (the URDF path made absolute).
fn config(dir: &Path, edits: &[(&str, &str)], extra: &str) -> PathBuf {
    let mut text = std::fs::read_to_string(workspace().join("configs/planar-4r.toml")).unwrap();
    let urdf = workspace().join("models/planar_4r.urdf");
    text = text.replacen(
        "urdf = \"../models/planar_4r.urdf\"",
        &format!("urdf = {:?}", urdf.to_str().unwrap()),
        1,
    );
    for (from, to) in edits {
        assert!(text.contains(from), "{from:?} not in planar-4r.toml");
        text = text.replacen(from, to, 1);
    }
    text.push_str(extra);
    let p = dir.join("config.toml");
    std::fs::write(&p, text).unwrap();
    p
}

fn plant_args(id: &str, cfg: &Path, out: &Path) -> PlantArgs {
    PlantArgs {
        run: id.into(),
        config: cfg.to_path_buf(),
        out: Some(out.to_path_buf()),
        label: None,
        no_torque_limits: false,
        mode: Mode::Lockstep,
        wait: Default::default(),
        link: Default::default(),
        force: false,
        exit_with_parent: None,
        placement: None,
        quiet: true,
    }
}

fn controller(id: &str, cfg: &Path) -> Child {
    Command::new(JOINT_PD)
        .args(["--run", id, "--config", cfg.to_str().unwrap()])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("joint-pd starts")
}

fn finish(mut c: Child, limit: Duration) -> std::process::Output {
    let start = Instant::now();
    while c.try_wait().unwrap().is_none() {
        if start.elapsed() > limit {
            let _ = c.kill();
            panic!("joint-pd still running after {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    c.wait_with_output().unwrap()
}

/// Gravity-compensated PD holding the start: with the arm at rest in a vertical plane, the
/// gravity term cancels the weight, so the joints stay where they are to rounding. Without the
/// compensation (or with its sign wrong) the arm would sag by g/K_p, about 0.01 rad and more.
#[test]
fn joint_pd_holds_a_vertical_arm_at_its_start_against_gravity() {
    let (dir, id) = scratch("hold");
    let cfg = config(&dir, &[], "\n[controller.joint-pd]\nomega = 25.0\n");
    let out = dir.join("out");
    let ctrl = controller(&id, &cfg);
    let summary = main_with(&plant_args(&id, &cfg, &out)).expect("the run completes");
    let o = finish(ctrl, Duration::from_secs(30));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(summary.steps, 2000);
    let log = read_log(&out.join("log.csv")).unwrap();
    let q: Vec<usize> = (1..=4)
        .map(|i| log.column(&format!("q{i}")).expect("q columns"))
        .collect();
    let first = &log.rows[0];
    let drift = log
        .rows
        .iter()
        .flat_map(|row| q.iter().map(move |&c| (row[c] - first[c]).abs()))
        .fold(0.0, f64::max);
    assert!(drift < 1e-9, "the arm moved by {drift} rad");
    // joint-pd reports the start as its target, so by its own report it tracks perfectly;
    // the configured task circles (radius 0.1 m from the start point) and the summary's
    // errors are measured against it: 2 R = 0.2 m when the circle passes opposite the start.
    assert_eq!(summary.errors_against, "configured task");
    let e = summary.position_error.max;
    assert!((0.199..=0.2 + 1e-9).contains(&e), "position error {e} m");
    assert!(
        summary.reported_target_differs_steps > 1900,
        "{}",
        summary.reported_target_differs_steps
    );
    let tau1 = log.column("tau1").unwrap();
    assert!(
        first[tau1].abs() > 1.0,
        "joint 1 carries the arm's weight: {}",
        first[tau1]
    );
}

/// A goal away from the start: the PD pulls the arm there (it settles within a few K_d/K_p
/// time constants), and an unknown key in its section is refused by name and line.
#[test]
fn joint_pd_reaches_its_goal_and_refuses_an_unknown_parameter() {
    let (dir, id) = scratch("goal");
    let goal = [0.8, 0.2, 0.9, -0.3];
    let cfg = config(
        &dir,
        &[("torque_limits = \"urdf\"", "torque_limits = \"none\"")],
        &format!("\n[controller.joint-pd]\nq_goal = {goal:?}\n"),
    );
    let out = dir.join("out");
    let ctrl = controller(&id, &cfg);
    main_with(&plant_args(&id, &cfg, &out)).expect("the run completes");
    let o = finish(ctrl, Duration::from_secs(30));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let log = read_log(&out.join("log.csv")).unwrap();
    let last = log.rows.last().unwrap();
    let first = &log.rows[0];
    for (i, goal) in goal.into_iter().enumerate() {
        let c = log.column(&format!("q{}", i + 1)).unwrap();
        assert!(
            (first[c] - goal).abs() > 0.1,
            "joint {}: the start is already at the goal",
            i + 1
        );
        assert!(
            (last[c] - goal).abs() < 1e-3,
            "joint {}: {} rad, goal {goal}",
            i + 1,
            last[c]
        );
    }

    let (dir, id) = scratch("unknown");
    let cfg = config(&dir, &[], "\n[controller.joint-pd]\nki = [1.0]\n");
    let o = finish(controller(&id, &cfg), Duration::from_secs(30));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        e.starts_with("joint-pd: error:") && e.contains("`ki`") && e.contains("config.toml"),
        "{e}"
    );
}

/// SIGTERM to the controller mid-run: it says goodbye, and the plant ends the run with the
/// reason and keeps the rows it had.
#[test]
fn a_stopped_joint_pd_tells_the_plant_which_keeps_its_outputs() {
    let (dir, id) = scratch("stop");
    let cfg = config(
        &dir,
        &[
            ("duration = 2.0\n", "duration = 600.0\n"),
            (
                "duration = 2.0          # s",
                "duration = 600.0          # s",
            ),
        ],
        "",
    );
    let out = dir.join("out");
    let ctrl = controller(&id, &cfg);
    let pid = ctrl.id();
    let plant = {
        let (id, cfg, out) = (id.clone(), cfg.clone(), out.clone());
        std::thread::spawn(move || main_with(&plant_args(&id, &cfg, &out)))
    };
    // Wait until the run is under way, then stop the controller.
    let start = Instant::now();
    while std::fs::metadata(out.join("log.csv")).map_or(0, |m| m.len()) < 100_000 {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "the run did not start"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    let status = Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let o = finish(ctrl, Duration::from_secs(30));
    assert!(!o.status.success());
    let e = plant
        .join()
        .unwrap()
        .expect_err("the plant reports the stop");
    let e = format!("{e:#}");
    assert!(e.contains("stopped by a signal"), "{e}");
    let log = read_log(&out.join("log.csv")).unwrap();
    assert!(log.rows.len() > 100, "{} rows kept", log.rows.len());
}

/// `[[handover]]` from one joint-pd process to a second at step 1000 is invisible in the
/// dynamics of a stateless law: the log equals the run without a hand-over, so no step was
/// lost, repeated or answered by the wrong process. The first process ends at the
/// hand-over ("answered 1000 steps"), the second is started by hand after it, and the summary
/// and events.log say who drove when.
#[test]
fn a_handover_to_a_second_joint_pd_process_leaves_the_log_unchanged() {
    let goal = "\n[controller.joint-pd]\nq_goal = [0.9, -0.4, 0.6, 0.2]\n";
    let (dir_a, id_a) = scratch("ho-plain");
    let plain = config(&dir_a, &[], goal);
    let (a, b) = (dir_a.join("out"), dir_a.join("handed"));
    let ctrl = controller(&id_a, &plain);
    main_with(&plant_args(&id_a, &plain, &a)).expect("the plain run completes");
    assert!(finish(ctrl, Duration::from_secs(30)).status.success());

    let (dir_b, id_b) = scratch("ho-handed");
    let handed = config(
        &dir_b,
        &[],
        &format!("{goal}\n[[handover]]\nat = 1.0\ncommand = \"joint-pd\"\n"),
    );
    let plant = {
        let (id, cfg, out) = (id_b.clone(), handed.clone(), b.clone());
        std::thread::spawn(move || main_with(&plant_args(&id, &cfg, &out)))
    };
    let first = finish(controller(&id_b, &handed), Duration::from_secs(30));
    let err = String::from_utf8_lossy(&first.stderr);
    assert!(
        first.status.success() && err.contains("answered 1000 steps"),
        "{err}"
    );
    let second = finish(controller(&id_b, &handed), Duration::from_secs(30));
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(
        second.status.success() && err.contains("answered 1000 steps"),
        "{err}"
    );
    let summary = plant
        .join()
        .unwrap()
        .expect("the handed-over run completes");
    // Every column as text, but the null velocity: the plant logs it in a null basis that
    // starts afresh with the new controller (as the controller's own does), so it is the same
    // vector in another orthonormal basis of the same null space: the same length.
    let (x, y) = (
        std::fs::read_to_string(a.join("log.csv")).unwrap(),
        std::fs::read_to_string(b.join("log.csv")).unwrap(),
    );
    let (x, y): (Vec<&str>, Vec<&str>) = (x.lines().collect(), y.lines().collect());
    assert_eq!(x.len(), y.len());
    let header: Vec<&str> = x[0].split(',').collect();
    let vnull: Vec<usize> = (0..header.len())
        .filter(|&i| header[i].starts_with("vnull") && !header[i].starts_with("vnull_d"))
        .collect();
    assert_eq!(vnull.len(), 2);
    for (row, (p, q)) in x.iter().zip(&y).enumerate().skip(1) {
        let (p, q): (Vec<&str>, Vec<&str>) = (p.split(',').collect(), q.split(',').collect());
        for i in (0..header.len()).filter(|i| !vnull.contains(i)) {
            assert_eq!(p[i], q[i], "row {row}, column {}", header[i]);
        }
        let norm = |r: &[&str]| {
            vnull
                .iter()
                .map(|&i| r[i].parse::<f64>().unwrap().powi(2))
                .sum::<f64>()
                .sqrt()
        };
        let (np, nq) = (norm(&p), norm(&q));
        assert!(
            (np - nq).abs() <= 1e-12 * (1e-9 + np),
            "row {row}: |vnull| {np} against {nq}"
        );
    }
    let drivers: Vec<(Option<&str>, u64)> = summary
        .controllers
        .iter()
        .map(|c| (c.name.as_deref(), c.from_step))
        .collect();
    assert_eq!(drivers, [(Some("joint-pd"), 0), (Some("joint-pd"), 1000)]);
    let events = std::fs::read_to_string(b.join("events.log")).unwrap();
    assert!(
        events.contains("step 1000: controller \"joint-pd\" drives the run from here"),
        "{events}"
    );
}
