//! End-to-end runs of the shipped arms (`configs/*.toml` with the URDF files of `models/`),
//! plant and controller as two processes over iceoryx2.

mod common;

use common::*;

fn config(name: &str) -> std::path::PathBuf {
    workspace().join("configs").join(name)
}

fn num(v: &serde_json::Value, path: &[&str]) -> f64 {
    let mut x = v;
    for p in path {
        x = &x[p];
    }
    x.as_f64().unwrap_or_else(|| panic!("{path:?} in {v}"))
}

/// The paper arm read from its URDF file gives, over iceoryx2, the same log to the byte as the
/// built-in `[[robot.link]]` description of configs/paper.toml, and the same model hash.
#[test]
fn paper_arm_from_urdf_runs_bit_identical_to_the_preset() {
    let (dir, id) = scratch("urdf3r");
    let (a, b) = (dir.join("preset"), dir.join("urdf"));
    let o = run_cmd(&paper_toml(), "reconstruct", &a, "ipc", &format!("{id}-a"));
    assert!(o.status.success(), "{}", stderr(&o));
    let o = run_cmd(
        &config("paper-urdf.toml"),
        "reconstruct",
        &b,
        "ipc",
        &format!("{id}-b"),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert_logs_equal(&a.join("log.csv"), &b.join("log.csv"));
    assert_eq!(summary(&a)["model_hash"], summary(&b)["model_hash"]);
}

/// The 7-DOF arm traces its circle with joint 2 held at its torque limit for part of the path:
/// the reconstruction keeps the task (every step held, position error far below clipping's),
/// and the two-process run is deterministic: byte-identical to a second two-process run and
/// to the in-process reference.
#[test]
fn seven_dof_circle_under_a_torque_limit_is_held_and_deterministic() {
    let (dir, id) = scratch("panda");
    let cfg = config("panda.toml");
    let run = |name: &str, controller: &str, transport: &str| {
        let out = dir.join(name);
        let o = run_cmd(&cfg, controller, &out, transport, &format!("{id}-{name}"));
        assert!(o.status.success(), "{name}: {}", stderr(&o));
        out
    };
    let r1 = run("rc1", "reconstruct", "ipc");
    let r2 = run("rc2", "reconstruct", "ipc");
    let ri = run("rci", "reconstruct", "in-process");
    assert_logs_equal(&r1.join("log.csv"), &r2.join("log.csv"));
    assert_logs_equal(&r1.join("log.csv"), &ri.join("log.csv"));
    let cl = run("clip", "clip", "in-process");
    let (rc, cl) = (summary(&r1), summary(&cl));
    assert_eq!(rc["task_space"], "position");
    let frac = rc["saturated_fraction"][1].as_f64().unwrap();
    assert!(frac > 0.02, "joint 2 must saturate: {frac}");
    assert!(rc["peak_abs_tau"][1].as_f64().unwrap() <= 40.0 + 1e-9);
    assert_eq!(rc["task_not_held_steps"], 0);
    let pos = |v: &serde_json::Value| num(v, &["position_error", "rms"]);
    let vel = |v: &serde_json::Value| num(v, &["velocity_error", "rms"]);
    assert!(pos(&rc) < 5e-5, "reconstruct position error {}", pos(&rc));
    assert!(
        10.0 * vel(&rc) < vel(&cl),
        "reconstruct {} vs clip {}",
        vel(&rc),
        vel(&cl)
    );
    for f in ["figure.png", "summary.json", "log.csv"] {
        assert!(r1.join(f).is_file(), "{f}");
    }
    // 7 joints, 3 task axes, 4 null coordinates in the log.
    let log = String::from_utf8_lossy(&read(&r1.join("log.csv"))).into_owned();
    let header = log.lines().next().unwrap();
    for col in ["q7", "p3", "v_d3", "vnull4", "task_residual"] {
        assert!(header.split(',').any(|c| c == col), "{col} in {header}");
    }
    assert!(!header.split(',').any(|c| c == "vnull5"), "{header}");
}

/// The other shipped arms run from their configurations and hold their tasks: the planar 4R
/// (r = 2, joint 1 saturating) and the 7-DOF pose task (m = 6).
#[test]
fn planar_4r_and_pose_task_configs_run() {
    let (dir, id) = scratch("arms");
    let out4 = dir.join("4r");
    let o = run_cmd(
        &config("planar-4r.toml"),
        "reconstruct",
        &out4,
        "ipc",
        &format!("{id}-4r"),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let s = summary(&out4);
    assert!(s["saturated_fraction"][0].as_f64().unwrap() > 0.01, "{s}");
    assert!(num(&s, &["position_error", "rms"]) < 2e-4, "{s}");
    assert!(out4.join("figure.png").is_file());
    let outp = dir.join("pose");
    let o = run_cmd(
        &config("panda-pose.toml"),
        "reconstruct",
        &outp,
        "ipc",
        &format!("{id}-pose"),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let s = summary(&outp);
    assert_eq!(s["task_space"], "pose");
    assert!(num(&s, &["position_error", "max"]) < 1e-4, "{s}");
    assert!(num(&s, &["orientation_error", "max"]) < 1e-4, "{s}");
    assert!(outp.join("figure.png").is_file());
}

/// `cosim paper --config` runs the three scenarios on another arm: the table reports the joint
/// that saturates (joint 2 of the 7-DOF arm), and the configuration kept with the results
/// names the URDF by an absolute path, so it runs again from the output directory.
#[test]
fn paper_scenarios_run_on_the_7dof_arm() {
    let (dir, _) = scratch("paper7");
    let out = dir.join("p");
    let o = cosim(&[
        "paper",
        "--config",
        config("panda.toml").to_str().unwrap(),
        "--transport",
        "in-process",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(
        table.contains("peak abs tau2") && table.contains("| reconstruct |"),
        "{table}"
    );
    assert!(out.join("comparison.png").is_file());
    let kept = out.join("config.toml");
    let text = String::from_utf8_lossy(&read(&kept)).into_owned();
    assert!(text.contains("panda_like.urdf"), "{text}");
    let again = dir.join("again");
    let o = run_cmd(&kept, "reconstruct", &again, "in-process", "again");
    assert!(o.status.success(), "{}", stderr(&o));
    assert_logs_equal(
        &out.join("reconstruct").join("log.csv"),
        &again.join("log.csv"),
    );
}
