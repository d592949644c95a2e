//! Bad input that is not a message from the plant: configuration values (each refused with
//! the file, the field and the rule), mutated configuration files (never a panic), and bad
//! states arriving at the controller.

use std::path::Path;

use cosim_common::formats::config::RunConfig;
use cosim_common::msg::{Header, MsgKind, PlantState};
use cosim_controller::params::BuiltinParams;
use cosim_controller::runtime::{ControllerError, ControllerRuntime};
use cosim_controller::ControllerKind;
use cosim_tests::workspace_file;
use proptest::prelude::*;

fn paper_text() -> String {
    std::fs::read_to_string(workspace_file("configs/paper.toml")).unwrap()
}

/// The configuration as a run reads it: the file, then the built-in controllers'
/// `[controller]` parameters.
fn load(text: &str) -> Result<RunConfig, String> {
    let cfg = RunConfig::from_toml_str(text, Path::new("bad.toml")).map_err(|e| e.to_string())?;
    BuiltinParams::from_config(&cfg, &cfg.model().map_err(|e| e.to_string())?)
        .map_err(|e| e.to_string())?;
    Ok(cfg)
}

/// Replaces `from` by `to` in paper.toml and expects an error mentioning every `expect`.
fn refused(from: &str, to: &str, expect: &[&str]) {
    let text = paper_text();
    assert!(text.contains(from), "fixture {from:?} not in paper.toml");
    let err = load(&text.replacen(from, to, 1)).expect_err(to);
    assert!(err.contains("bad.toml"), "{err}");
    for e in expect {
        assert!(err.contains(e), "{to:?}: {err:?} lacks {e:?}");
    }
}

#[test]
fn robot_values_are_checked() {
    refused("length = 0.3 ", "length = -0.3 ", &["link 1", "length"]);
    refused("length = 0.25", "length = 0.0", &["link 2", "length"]);
    refused(
        "mass = 10.0\ninertia = 0.0521",
        "mass = 0.0\ninertia = 0.0521",
        &["link 2", "mass"],
    );
    refused(
        "inertia = 0.0333",
        "inertia = -0.0333",
        &["link 3", "inertia"],
    );
    refused("inertia = 0.0333", "inertia = nan", &["link 3", "inertia"]);
    refused("com = 0.1\n", "com = inf\n", &["link 3", "com"]);
    refused(
        "torque_limit = [-200.0, 200.0]",
        "torque_limit = [-200.0, -300.0]",
        &["joint 1", "torque limit"],
    );
    refused(
        "torque_limit = [-200.0, 200.0]",
        "torque_limit = [5.0, 5.0]",
        &["joint 1"],
    );
    refused(
        "torque_limit = [-200.0, 200.0]",
        "torque_limit = [-inf, 200.0]",
        &["joint 1"],
    );
    refused(
        "torque_limit = [-200.0, 200.0]",
        "torque_limit = [-200.0]",
        &["torque_limit"],
    );
    refused("gravity = [0.0, 0.0]", "gravity = [0.0, nan]", &["gravity"]);
    refused("gravity = [0.0, 0.0]", "gravity = [0.0]", &["gravity"]);
    refused("name = \"paper-3r\"", "name = 3", &["name"]);
    let one_link = {
        let t = paper_text();
        let first = t.find("\n[[robot.link]]\n").unwrap();
        let second = t[first + 1..].find("\n[[robot.link]]\n").unwrap() + first + 1;
        let sim = t.find("[sim]").unwrap();
        format!("{}{}", &t[..second], &t[sim..])
    };
    let e = load(&one_link).unwrap_err();
    assert!(e.contains("2 to 64 joints, got 1"), "{e}");
    // More joints than the wire carries.
    let extra =
        "[[robot.link]]\nlength = 0.01\ncom = 0.005\nmass = 0.1\ninertia = 0.001\n\n".repeat(14);
    let e = load(&paper_text().replacen("[sim]", &format!("{extra}[sim]"), 1)).unwrap_err();
    assert!(e.contains("17 joints") && e.contains("at most 16"), "{e}");
}

#[test]
fn timing_task_gain_and_state_values_are_checked() {
    refused("dt = 0.001", "dt = 0.0", &["sim.dt"]);
    refused("dt = 0.001", "dt = 1e-10", &["sim.dt", "nanoseconds"]);
    refused("dt = 0.001", "dt = inf", &["sim.dt"]);
    refused(
        "duration = 2.0      # s, a",
        "duration = 0.0      # s, a",
        &["sim.duration"],
    );
    refused(
        "duration = 2.0      # s, a",
        "duration = 2.0005      # s, a",
        &["sim.duration", "whole number"],
    );
    refused("substeps = 1", "substeps = 0", &["sim.substeps"]);
    refused("substeps = 1", "substeps = -1", &["substeps"]);
    refused("radius = 0.15", "radius = 0.0", &["task.radius"]);
    refused(
        "duration = 2.0         # s",
        "duration = -2.0         # s",
        &["task.duration"],
    );
    refused("turns = 2.0", "turns = nan", &["task"]);
    refused("type = \"circle\"", "type = \"spiral\"", &["spiral"]);
    refused(
        "kp = [1000.0, 1000.0]",
        "kp = [1000.0, -1.0]",
        &["controller.kp"],
    );
    refused(
        "kv = [10.0, 10.0]",
        "kv = [10.0, 10.0, 10.0]",
        &["controller.kv", "2 entries"],
    );
    refused(
        "knull = [100.0]",
        "knull = []",
        &["controller.knull", "1 entries"],
    );
    refused("kappa = 30.0", "kappa = inf", &["controller.kappa"]);
    refused(
        "null_damping = 10.0",
        "null_damping = -1.0",
        &["controller.null_damping"],
    );
    refused(
        "q = \"max-manipulability\"",
        "q = [0.0, 0.0, 0.0]",
        &["initial.q", "from the path start"],
    );
    refused(
        "q = \"max-manipulability\"",
        "q = [0.1, nan, 0.0]",
        &["initial.q"],
    );
    refused(
        "qd = [0.0, 0.0, 0.0]",
        "qd = [0.0, inf, 0.0]",
        &["initial.qd"],
    );
    // The circle's start at full reach: the only configuration is the stretched, singular arm.
    refused(
        "center = [0.35, 0.0]",
        "center = [0.6, 0.0]",
        &["initial.q"],
    );
    refused(
        "step_timeout = 10.0",
        "step_timeout = -1.0",
        &["transport.step_timeout"],
    );
    refused(
        "connect_timeout = 30.0",
        "connect_timeout = 1e9",
        &["transport.connect_timeout"],
    );
}

/// An explicit start on the path but at a singular configuration is refused as singular.
#[test]
fn singular_start_is_refused() {
    // Stretched arm along +x: tip at 0.75 m. A hold task there makes the start consistent.
    let text = paper_text()
        .replacen(
            "type = \"circle\"\ncenter = [0.35, 0.0]   # m\nradius = 0.15          # m\nturns = 2.0\nstart_angle = 0.0      # rad\nduration = 2.0         # s",
            "type = \"hold\"\npoint = [0.75, 0.0]",
            1,
        )
        .replacen("q = \"max-manipulability\"", "q = [0.0, 0.0, 0.0]", 1);
    let err = load(&text).unwrap_err();
    assert!(
        err.contains("initial.q") && err.contains("singular"),
        "{err}"
    );
}

#[test]
fn safety_realtime_and_output_values_are_checked() {
    refused(
        "max_joint_velocity = 1e4",
        "max_joint_velocity = 0.0",
        &["plant.max_joint_velocity"],
    );
    refused(
        "max_joint_position = 1e6",
        "max_joint_position = nan",
        &["plant.max_joint_position"],
    );
    refused("on_miss = \"hold\"", "on_miss = \"pray\"", &["pray"]);
    refused("damping = 5.0", "damping = -5.0", &["plant.damping"]);
    refused(
        "command_budget = 0.5",
        "command_budget = 0.0",
        &["realtime.command_budget"],
    );
    refused(
        "command_budget = 0.5",
        "command_budget = 1.5",
        &["realtime.command_budget"],
    );
    refused(
        "lost_after = 20",
        "lost_after = 0",
        &["realtime.lost_after"],
    );
    refused(
        "on_time_window = 100",
        "on_time_window = 0",
        &["realtime.on_time_window"],
    );
    refused(
        "min_on_time = 0.5",
        "min_on_time = 1.5",
        &["realtime.min_on_time"],
    );
    refused(
        "min_on_time = 0.5",
        "min_on_time = nan",
        &["realtime.min_on_time"],
    );
    refused("max_rejoins = 3", "max_rejoins = -1", &["max_rejoins"]);
    refused("on_lost = \"damp\"", "on_lost = \"explode\"", &["explode"]);
    refused("wait = \"hybrid\"", "wait = \"nap\"", &["nap"]);
    refused(
        "spin_margin = 0.0002",
        "spin_margin = 0.5",
        &["realtime.spin_margin"],
    );
    refused(
        "# fifo_priority = 80",
        "fifo_priority = 0",
        &["realtime.fifo_priority"],
    );
    refused(
        "# fifo_priority = 80",
        "fifo_priority = 300",
        &["fifo_priority"],
    );
    refused("log_every = 1 ", "log_every = 0 ", &["output.log_every"]);
}

#[test]
fn unknown_keys_and_missing_tables_are_refused() {
    for (table, key) in [
        ("[robot]", "colour = \"red\""),
        ("[sim]", "speed = 2"),
        ("[controller]", "ki = [1.0, 1.0]"),
        ("[plant]", "friction = 0.1"),
        ("[realtime]", "deadline = 1"),
        ("[output]", "format = \"parquet\""),
        ("[transport]", "port = 80"),
        ("[initial]", "p = [0.5, 0.0]"),
    ] {
        refused(table, &format!("{table}\n{key}"), &["unknown field"]);
    }
    let text = paper_text();
    let no_sim = text.replacen("[sim]", "[simulation]", 1);
    assert!(load(&no_sim).unwrap_err().contains("simulation"));
    assert!(load("this is not toml").is_err());
    assert!(load("").unwrap_err().contains("missing field"));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(120))]
    /// Mutated configuration files (bytes replaced, lines dropped or duplicated) never make the
    /// loader panic: it returns a configuration that passed validation or an error naming the file.
    #[test]
    fn mutated_configs_never_panic(edits in prop::collection::vec((0usize..4000, 0u8..128, 0u8..3), 1..6)) {
        let mut text = paper_text().into_bytes();
        for (pos, byte, op) in edits {
            let pos = pos % text.len();
            match op {
                0 => text[pos] = byte,
                1 => { text.remove(pos); }
                _ => text.insert(pos, byte),
            }
        }
        let text = String::from_utf8_lossy(&text).into_owned();
        match load(&text) {
            Ok(cfg) => prop_assert!(cfg.validate().is_ok()),
            Err(e) => prop_assert!(e.contains("bad.toml")),
        }
    }
}

fn runtime() -> (ControllerRuntime, Header) {
    let cfg = RunConfig::from_file(&workspace_file("configs/paper.toml")).unwrap();
    let model = cfg.model().unwrap();
    let rt = ControllerRuntime::new(&cfg, &model, ControllerKind::Reconstruct).unwrap();
    let h = rt.hello();
    (rt, h)
}

#[test]
fn controller_refuses_bad_states() {
    let (mut rt, h) = runtime();
    let mut s = PlantState::zeroed(Header::with(&h, MsgKind::Step, 0));
    s.q[..3].copy_from_slice(&[-0.95, 1.2, 0.89]);
    assert!(rt.respond(&s).is_ok());
    for (i, bad) in [(0, f64::NAN), (1, f64::INFINITY), (2, f64::NEG_INFINITY)] {
        let mut b = s;
        b.qd[i] = bad;
        let e = rt.respond(&b).unwrap_err();
        assert!(matches!(e, ControllerError::BadState { .. }), "{e}");
        assert!(e.to_string().contains(&format!("joint {}", i + 1)), "{e}");
    }
    let mut b = s;
    b.header.dof = 7;
    assert!(rt.respond(&b).unwrap_err().to_string().contains("dof 7"));
    // A singular state is a clear error, not NaN torque.
    let mut b = s;
    b.q[..3].copy_from_slice(&[0.0, 0.0, 0.0]);
    let e = rt.respond(&b).unwrap_err();
    assert!(e.to_string().contains("singular"), "{e}");
}

fn panda_text() -> String {
    std::fs::read_to_string(workspace_file("configs/panda.toml")).unwrap()
}

/// Replaces `from` by `to` in configs/panda.toml (read as if it lived in configs/, so that its
/// relative URDF path resolves) and expects an error naming every `expect`.
fn panda_refused(from: &str, to: &str, expect: &[&str]) {
    let text = panda_text();
    assert!(text.contains(from), "fixture {from:?} not in panda.toml");
    let path = workspace_file("configs/bad-panda.toml");
    let read = || -> Result<(), String> {
        let cfg = RunConfig::from_toml_str(&text.replacen(from, to, 1), &path)
            .map_err(|e| e.to_string())?;
        BuiltinParams::from_config(&cfg, &cfg.model().map_err(|e| e.to_string())?)
            .map_err(|e| e.to_string())?;
        Ok(())
    };
    let err = read().expect_err(to);
    assert!(err.contains("bad-panda.toml"), "{err}");
    for e in expect {
        assert!(err.contains(e), "{to:?}: {err:?} lacks {e:?}");
    }
}

/// URDF arms: a missing file, unknown links and joints, a task the arm cannot serve, a missing
/// seed and contradictory robot descriptions are refused with the field and the element named.
#[test]
fn urdf_robot_values_are_checked() {
    let text = panda_text();
    assert!(RunConfig::from_toml_str(&text, &workspace_file("configs/panda.toml")).is_ok());
    panda_refused(
        "../models/panda_like.urdf",
        "../models/no_such.urdf",
        &[
            "robot.urdf",
            "no_such.urdf",
            "does not exist",
            "taken from the directory of the configuration file",
            "or an absolute one",
        ],
    );
    panda_refused(
        "tip = \"panda_hand_tcp\"",
        "tip = \"panda_finger\"",
        &["robot.urdf", "\"panda_finger\"", "no such link"],
    );
    panda_refused(
        "base = \"panda_link0\"",
        "base = \"panda_link8\"",
        &["robot.urdf", "no movable joint"],
    );
    panda_refused(
        "base = \"panda_link0\"\ntip = \"panda_hand_tcp\"",
        "base = \"panda_link4\"\ntip = \"panda_link2\"",
        &[
            "robot.urdf",
            "\"panda_link2\"",
            "is not below the base link",
        ],
    );
    panda_refused("tip = \"panda_hand_tcp\"\n", "", &["robot", "tip"]);
    panda_refused(
        "panda_joint2 = [-40.0, 40.0]",
        "panda_joint9 = [-40.0, 40.0]",
        &[
            "robot.torque_limit.panda_joint9",
            "no joint of that name",
            "panda_joint7",
        ],
    );
    panda_refused(
        "panda_joint2 = [-40.0, 40.0]",
        "panda_joint2 = [40.0, -40.0]",
        &["robot.torque_limit", "joint 2"],
    );
    panda_refused(
        "task = \"position\"",
        "task = \"planar\"",
        &["robot.urdf", "x-y plane"],
    );
    panda_refused(
        "task = \"position\"",
        "task = \"orbit\"",
        &["unknown variant"],
    );
    panda_refused(
        "seed = [0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8]",
        "",
        &["initial.seed", "needs a seed"],
    );
    panda_refused(
        "seed = [0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8]",
        "seed = [0.0, -0.3]",
        &["initial.seed", "7"],
    );
    panda_refused(
        "kp = [1000.0, 1000.0, 1000.0]",
        "kp = [1000.0, 1000.0]",
        &["controller.kp", "3 entries"],
    );
    panda_refused(
        "knull = [20.0, 20.0, 20.0, 20.0]",
        "knull = [20.0]",
        &["controller.knull", "4 entries"],
    );
    panda_refused(
        "gravity = [0.0, 0.0, -9.81]",
        "gravity = [0.0, 0.0, -9.81, 1.0]",
        &["robot.gravity", "2 or 3 entries"],
    );
    panda_refused(
        "normal = [1.0, 0.0, 1.0]",
        "normal = [0.0, 0.0, 0.0]",
        &["task", "normal"],
    );
    panda_refused(
        "center = [0.42, 0.0, 0.56]",
        "center = [5.0, 0.0, 0.56]",
        &["initial.q", "did not converge"],
    );
    panda_refused(
        "torque_limits = \"urdf\"",
        "torque_limits = \"urdf\"\n[[robot.link]]\nlength = 0.1\ncom = 0.05\nmass = 1.0\ninertia = 0.01",
        &["robot", "not both"],
    );
    // A pose task needs 6 joints at least: the planar 4R arm cannot serve it.
    let four = std::fs::read_to_string(workspace_file("configs/planar-4r.toml")).unwrap();
    let err = RunConfig::from_toml_str(
        &four.replacen("task = \"planar\"", "task = \"pose\"", 1),
        &workspace_file("configs/bad-4r.toml"),
    )
    .map(|_| ())
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("robot.task") && err.contains("only n = 4"),
        "{err}"
    );
}
