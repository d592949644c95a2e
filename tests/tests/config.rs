//! The shipped configuration and the configuration rules.

use std::path::Path;

use cosim_common::formats::config::RunConfig;
use cosim_common::physics::dynamics::{manipulability, task_kinematics, RobotData};
use cosim_common::physics::model::RobotModel;
use cosim_common::physics::null_space::NullSpace;
use cosim_controller::params::BuiltinParams;
use cosim_tests::workspace_file;
use nalgebra::DVector;

fn paper() -> RunConfig {
    RunConfig::from_file(&workspace_file("configs/paper.toml")).unwrap()
}

#[test]
fn paper_config_is_table_1_with_the_paper_setup() {
    let cfg = paper();
    let model = cfg.model().unwrap();
    let preset = RobotModel::paper_3r();
    assert_eq!(model.hash(), preset.hash());
    assert_eq!(cfg.dt_ns(), 1_000_000);
    assert_eq!(cfg.steps(), 2000);
    let gains = BuiltinParams::from_config(&cfg, &model).unwrap();
    assert_eq!(gains.kp, vec![1000.0, 1000.0]);
    assert_eq!(gains.knull, vec![100.0]);
}

/// The start is the elbow-down maximum of m(q) on the self-motion manifold of p_d(0): the tip is
/// on the path start, the gradient of m has no null-space component, m is a local maximum along
/// the manifold, and the values agree with the ones quoted for the paper's setup.
#[test]
fn initial_configuration_maximises_manipulability_on_the_self_motion_manifold() {
    let cfg = paper();
    let model = cfg.model().unwrap();
    let q0 = cfg.initial_q(&model).unwrap();
    let expect = [-0.949687, 1.200819, 0.890288];
    for i in 0..3 {
        assert!((q0[i] - expect[i]).abs() < 5e-6, "q0 = {q0}");
    }
    let mut d = RobotData::new(&model);
    let zero = DVector::zeros(3);
    task_kinematics(&model, &mut d, &q0, &zero);
    assert!((d.p.x - 0.5).abs() < 1e-12 && d.p.y.abs() < 1e-12);
    let m0 = manipulability(&model, &mut d, &zero).unwrap();
    NullSpace::new(&model).update(&model, &mut d).unwrap();
    let n = d.null.column(0).into_owned();
    assert!(
        n.dot(&d.manip_grad).abs() < 1e-9,
        "Nᵀ∇m = {}",
        n.dot(&d.manip_grad)
    );
    // Walk along the manifold both ways (step along N, then pull the tip back with J⁺).
    for sign in [-1.0, 1.0] {
        let mut q = q0.clone() + &n * (sign * 1e-3);
        for _ in 0..20 {
            task_kinematics(&model, &mut d, &q, &zero);
            let err = nalgebra::Vector2::new(0.5 - d.p.x, -d.p.y);
            let jp = d.jac.clone().pseudo_inverse(1e-12).unwrap();
            q += jp * DVector::from_column_slice(err.as_slice());
        }
        task_kinematics(&model, &mut d, &q, &zero);
        assert!(manipulability(&model, &mut d, &zero).unwrap() < m0);
    }
}

/// The edited paper.toml as a run would read it: the configuration, then the built-in
/// controllers' `[controller]` parameters.
fn with(edit: &str, replace: &str) -> Result<RunConfig, String> {
    let text = std::fs::read_to_string(workspace_file("configs/paper.toml")).unwrap();
    assert!(
        text.contains(edit),
        "fixture text {edit:?} not in paper.toml"
    );
    let cfg = RunConfig::from_toml_str(&text.replacen(edit, replace, 1), Path::new("test.toml"))
        .map_err(|e| e.to_string())?;
    BuiltinParams::from_config(&cfg, &cfg.model().map_err(|e| e.to_string())?)
        .map_err(|e| e.to_string())?;
    Ok(cfg)
}

#[test]
fn bad_values_are_refused_naming_file_field_and_rule() {
    let cases = [
        ("dt = 0.001", "dt = -0.001", "sim.dt"),
        ("dt = 0.001", "dt = 0.0", "sim.dt"),
        (
            "duration = 2.0      # s, a",
            "duration = 2.0005      # s, a",
            "sim.duration",
        ),
        ("mass = 20.0", "mass = -20.0", "mass = -20"),
        ("inertia = 0.15", "inertia = 0.0", "inertia"),
        (
            "torque_limit = [-200.0, 200.0]",
            "torque_limit = [200.0, -200.0]",
            "joint 1",
        ),
        ("kp = [1000.0, 1000.0]", "kp = [1000.0]", "controller.kp"),
        (
            "knull = [100.0]",
            "knull = [100.0, 1.0]",
            "controller.knull",
        ),
        ("radius = 0.15", "radius = -0.15", "task.radius"),
        (
            "q = \"max-manipulability\"",
            "q = [0.0, 0.0, 0.0]",
            "initial.q",
        ),
        ("q = \"max-manipulability\"", "q = \"best\"", "unknown rule"),
        ("q = \"max-manipulability\"", "q = [0.1, 0.2]", "initial.q"),
        ("qd = [0.0, 0.0, 0.0]", "qd = [0.0]", "initial.qd"),
        ("substeps = 1", "substeps = 0", "sim.substeps"),
        (
            "step_timeout = 10.0",
            "step_timeout = 0.0",
            "transport.step_timeout",
        ),
        (
            "step_timeout = 10.0",
            "step_timeout = 1e-9",
            "transport.step_timeout",
        ),
        (
            "connect_timeout = 30.0",
            "connect_timeout = 0.0005",
            "below 1 ms",
        ),
        (
            "gravity = [0.0, 0.0]",
            "gravity = [0.0, 0.0]\ncolour = \"red\"",
            "unknown field",
        ),
        ("type = \"circle\"", "type = \"spiral\"", "spiral"),
        ("center = [0.35, 0.0]", "center = [3.35, 0.0]", "initial.q"),
    ];
    for (from, to, expect) in cases {
        let err = with(from, to).expect_err(to);
        assert!(err.contains("test.toml"), "{err}");
        assert!(
            err.contains(expect),
            "{to}: {err} does not mention {expect}"
        );
    }
}

/// A FIFO, a device or an oversized file as the configuration is refused before it is read
/// (no hang waiting for a writer, no reading /dev/zero until the memory is gone).
#[test]
fn configurations_that_are_not_small_regular_files_are_refused_at_once() {
    let dir = std::env::temp_dir().join(format!("cosim-cfg-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let fifo = dir.join("fifo.toml");
    let made = std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap();
    assert!(made.success());
    let big = dir.join("big.toml");
    std::fs::write(
        &big,
        vec![b'#'; (cosim_common::formats::config::MAX_CONFIG_BYTES + 1) as usize],
    )
    .unwrap();
    for (path, expect) in [
        (fifo.as_path(), "not a regular file"),
        (Path::new("/dev/zero"), "not a regular file"),
        (dir.as_path(), "not a regular file"),
        (big.as_path(), "at most"),
    ] {
        let err = RunConfig::from_file(path).unwrap_err().to_string();
        assert!(
            err.contains(&path.display().to_string()) && err.contains(expect),
            "{}: {err}",
            path.display()
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn missing_file_is_a_clear_error() {
    let err = RunConfig::from_file(Path::new("/nonexistent/cosim.toml"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("/nonexistent/cosim.toml"), "{err}");
}

/// The general maximum-manipulability search (projected gradient ascent from a seed) finds,
/// on the paper arm, the configuration of the closed-form 3R rule; on the planar 4R arm its
/// result is a maximum on the self-motion manifold: Nᵀ∇m vanishes and nearby configurations
/// on the manifold have lower manipulability.
#[test]
fn general_max_manipulability_search_matches_the_closed_form_and_is_a_maximum() {
    use cosim_common::physics::ik::{max_manipulability_3r, max_manipulability_from_seed, Elbow};
    let model = RobotModel::paper_3r();
    let closed = max_manipulability_3r(&model, [0.5, 0.0], Elbow::Down).unwrap();
    let seed = DVector::from_vec(vec![-0.6, 1.0, 0.5]);
    let found = max_manipulability_from_seed(&model, [0.5, 0.0, 0.0], &seed).unwrap();
    assert!((&found - &closed).amax() < 1e-6, "{found} vs {closed}");

    let cfg = RunConfig::from_file(&workspace_file("configs/planar-4r.toml")).unwrap();
    let four = cfg.model().unwrap();
    let p = cfg.task.sample(0.0).p;
    let seed = DVector::from_column_slice(cfg.initial.seed.as_ref().unwrap());
    let q = max_manipulability_from_seed(&four, p, &seed).unwrap();
    let zero = DVector::zeros(4);
    let mut d = RobotData::new(&four);
    task_kinematics(&four, &mut d, &q, &zero);
    assert!(((d.p.x - p[0]).powi(2) + (d.p.y - p[1]).powi(2)).sqrt() < 1e-10);
    let w = manipulability(&four, &mut d, &zero).unwrap();
    NullSpace::new(&four).update(&four, &mut d).unwrap();
    let proj = d.null.transpose() * &d.manip_grad;
    assert!(
        proj.amax() < 1e-6 * d.manip_grad.amax().max(1.0),
        "Nᵀ∇m = {proj}"
    );
    // Move along the manifold (null directions, back onto the path start) and compare.
    let n = d.null.clone();
    for (a, b) in [(1.0, 0.0), (0.0, 1.0), (0.7, -0.7), (-0.6, -0.8)] {
        for s in [1e-3, 1e-2] {
            let trial = &q + (n.column(0) * a + n.column(1) * b) * s;
            let back = cosim_common::physics::ik::solve_from_seed(&four, p, &trial).unwrap();
            task_kinematics(&four, &mut d, &back, &zero);
            let wt = manipulability(&four, &mut d, &zero).unwrap();
            assert!(
                wt <= w + 1e-12,
                "m rises to {wt} from {w} along ({a}, {b})·{s}"
            );
        }
    }
}

/// `[[handover]]` gives the steps at which the run passes on; one that is not at a step, not
/// inside the run, not after the previous one, or names neither or both kinds of controller
/// is refused naming the table.
#[test]
fn handovers_are_steps_inside_the_run_in_order() {
    let text = std::fs::read_to_string(workspace_file("configs/paper.toml")).unwrap();
    let parse = |extra: &str| {
        RunConfig::from_toml_str(&format!("{text}\n{extra}"), Path::new("test.toml"))
            .map_err(|e| e.to_string())
    };
    let cfg = parse(
        "[[handover]]\nat = 0.5\ncontroller = \"clip\"\n\
         [[handover]]\nat = 1.5\ncommand = \"joint-pd --x\"\n",
    )
    .unwrap();
    assert_eq!(cfg.handover_steps(), vec![500, 1500]);
    assert!(paper().handover_steps().is_empty());
    for (extra, expect) in [
        ("[[handover]]\nat = 0.5\ncontroller = \"clip\"\n[[handover]]\nat = 0.5\ncontroller = \"clip\"\n", "handover[1].at"),
        ("[[handover]]\nat = 0.0\ncontroller = \"clip\"\n", "handover[0].at"),
        ("[[handover]]\nat = 2.0\ncontroller = \"clip\"\n", "before the end"),
        ("[[handover]]\nat = 0.0015\ncontroller = \"clip\"\n", "whole number of periods"),
        ("[[handover]]\nat = 1.0\ncontroller = \"clip\"\ncommand = \"x\"\n", "exactly one of"),
        ("[[handover]]\nat = 1.0\nkontroller = \"clip\"\n", "unknown field"),
    ] {
        let e = parse(extra).unwrap_err();
        assert!(e.contains("test.toml") && e.contains(expect), "{extra}: {e}");
    }
}

/// `[effects]` takes probabilities in [0, 1] that add up to at most 1 and a bounded delay,
/// and refuses anything else naming the key.
#[test]
fn effects_take_probabilities_and_a_bounded_delay() {
    let text = std::fs::read_to_string(workspace_file("configs/paper.toml")).unwrap();
    let parse = |fx: &str| {
        RunConfig::from_toml_str(
            &format!("{text}\n[effects]\n{fx}\n"),
            Path::new("test.toml"),
        )
        .map_err(|e| e.to_string())
    };
    let cfg = parse("delay_steps = 2\nloss = 0.1\nlate = 0.2\nseed = 9").unwrap();
    assert!(cfg.effects.is_active());
    assert_eq!((cfg.effects.delay_steps, cfg.effects.seed), (2, 9));
    assert!(!paper().effects.is_active());
    assert!(!parse("seed = 3").unwrap().effects.is_active());
    for (fx, expect) in [
        ("loss = 1.5", "effects.loss"),
        ("late = -0.1", "effects.late"),
        ("loss = 0.6\nlate = 0.6", "at most 1"),
        ("delay_steps = 5000", "effects.delay_steps"),
        ("jitter = 0.1", "unknown field"),
    ] {
        let e = parse(fx).unwrap_err();
        assert!(e.contains("test.toml") && e.contains(expect), "{fx}: {e}");
    }
}
