//! End-to-end tests with real processes: `cosim` spawning plant and controller over iceoryx2,
//! and `cosim plant` / `cosim controller` started by hand, killed and mismatched.
//!
//! Every test uses its own run id and output directory, so the tests may run in parallel.

mod common;

use std::time::Duration;

use common::*;

/// The paper's claims, asserted on the outputs of `cosim paper` (two processes per scenario):
/// the unlimited torque exceeds 200 N·m on joint 1; the reconstruction keeps joint 1 within its
/// limit and the task-velocity error within a few percent of the unlimited run, while clipping
/// is at least ten times worse; the reconstruction's null-velocity error is below clipping's.
/// The two-process logs are byte-identical to in-process runs of the same scenarios.
#[test]
fn paper_reproduces_the_claims_and_is_deterministic() {
    let (dir, _) = scratch("paper");
    let out = dir.join("paper");
    let o = cosim(&["paper", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(table.contains("| reconstruct |"), "{table}");
    for f in ["summary.md", "comparison.png", "config.toml"] {
        assert!(out.join(f).is_file(), "{f}");
    }
    for s in ["nolimit", "clip", "reconstruct"] {
        for f in ["log.csv", "summary.json", "figure.png"] {
            assert!(out.join(s).join(f).is_file(), "{s}/{f}");
        }
    }
    let (nl, cl, rc) = (
        summary(&out.join("nolimit")),
        summary(&out.join("clip")),
        summary(&out.join("reconstruct")),
    );
    let num = |v: &serde_json::Value, path: &[&str]| -> f64 {
        let mut x = v;
        for p in path {
            x = &x[p];
        }
        x.as_f64().unwrap_or_else(|| panic!("{path:?} in {v}"))
    };
    let peak1 = |v: &serde_json::Value| v["peak_abs_tau"][0].as_f64().unwrap();
    assert!(peak1(&nl) > 200.0, "nolimit peak {}", peak1(&nl));
    assert!(
        peak1(&rc) <= 200.0 + 1e-9,
        "reconstruct peak {}",
        peak1(&rc)
    );
    assert!(
        rc["saturated_fraction"][0].as_f64().unwrap() > 0.0,
        "the limit must be active"
    );
    let vel = |v: &serde_json::Value| num(v, &["velocity_error", "rms"]);
    let null = |v: &serde_json::Value| num(v, &["null_velocity_error", "rms"]);
    assert!(
        vel(&rc) <= 1.05 * vel(&nl),
        "reconstruct {} vs nolimit {}",
        vel(&rc),
        vel(&nl)
    );
    assert!(
        vel(&cl) >= 10.0 * vel(&nl),
        "clip {} vs nolimit {}",
        vel(&cl),
        vel(&nl)
    );
    assert!(
        null(&rc) < null(&cl),
        "null: reconstruct {} vs clip {}",
        null(&rc),
        null(&cl)
    );
    assert_eq!(nl["steps"], 2000);

    // Byte-identical to the in-process reference.
    let inproc = dir.join("inproc");
    let o = cosim(&[
        "paper",
        "--out",
        inproc.to_str().unwrap(),
        "--transport",
        "in-process",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    for s in ["nolimit", "clip", "reconstruct"] {
        assert_logs_equal(
            &out.join(s).join("log.csv"),
            &inproc.join(s).join("log.csv"),
        );
    }
}

/// Two two-process runs of the same configuration give byte-identical logs.
#[test]
fn two_process_runs_are_byte_identical() {
    let (dir, id) = scratch("det");
    let cfg = config_with(
        &dir,
        &[("duration = 2.0      # s, a", "duration = 0.5      # s, a")],
    );
    let a = dir.join("a");
    let b = dir.join("b");
    let oa = run_cmd(&cfg, "reconstruct", &a, "ipc", &format!("{id}-a"));
    let ob = run_cmd(&cfg, "reconstruct", &b, "ipc", &format!("{id}-b"));
    assert!(
        oa.status.success() && ob.status.success(),
        "{} {}",
        stderr(&oa),
        stderr(&ob)
    );
    assert_logs_equal(&a.join("log.csv"), &b.join("log.csv"));
    let lines = String::from_utf8(read(&a.join("log.csv")))
        .unwrap()
        .lines()
        .count();
    assert_eq!(lines, 501);
}

/// Plant and controller started by hand find each other by run id in either order, and the
/// plant writes the same log as the launcher.
#[test]
fn manual_start_in_either_order_matches_the_launcher() {
    let (dir, id) = scratch("order");
    let cfg = config_with(
        &dir,
        &[("duration = 2.0      # s, a", "duration = 0.3      # s, a")],
    );
    let cfgs = cfg.to_str().unwrap();
    let reference = dir.join("ref");
    let o = run_cmd(&cfg, "clip", &reference, "in-process", &format!("{id}-ref"));
    assert!(o.status.success(), "{}", stderr(&o));
    for (k, plant_first) in [true, false].into_iter().enumerate() {
        let run = format!("{id}-{k}");
        let out = dir.join(format!("run{k}"));
        let outs = out.to_str().unwrap().to_string();
        let (first, second) = if plant_first {
            (plant_args(&run, cfgs, &outs), ctrl_args(&run, cfgs, "clip"))
        } else {
            (ctrl_args(&run, cfgs, "clip"), plant_args(&run, cfgs, &outs))
        };
        let a = spawn(&first);
        std::thread::sleep(Duration::from_millis(400));
        let b = spawn(&second);
        let (oa, _) = wait_bounded(a, Duration::from_secs(30));
        let (ob, _) = wait_bounded(b, Duration::from_secs(30));
        assert!(
            oa.status.success() && ob.status.success(),
            "{}\n{}",
            stderr(&oa),
            stderr(&ob)
        );
        assert_logs_equal(&out.join("log.csv"), &reference.join("log.csv"));
        // Started by hand, the plant still records which controller ran: the name its Hello
        // announced, from step 0.
        let s = summary(&out);
        assert_eq!(
            s["controllers"],
            serde_json::json!([{"name": "clip", "from_step": 0}]),
            "{s}"
        );
    }
}

/// A controller killed mid-run makes the plant stop with a clear error naming the run, the step
/// and the peer, well within the step timeout, keeping every recorded step.
#[test]
fn killed_controller_is_reported_by_the_plant_and_outputs_are_kept() {
    let (dir, id) = scratch("killc");
    // A long run (600 s of simulated time) that is killed after a moment.
    let cfg = config_with(
        &dir,
        &[
            ("duration = 2.0      # s, a", "duration = 600.0      # s, a"),
            ("step_timeout = 10.0", "step_timeout = 20.0"),
        ],
    );
    let cfgs = cfg.to_str().unwrap();
    let out = dir.join("out");
    let plant = spawn(&plant_args(&id, cfgs, out.to_str().unwrap()));
    let mut ctrl = spawn(&ctrl_args(&id, cfgs, "reconstruct"));
    std::thread::sleep(Duration::from_millis(800));
    ctrl.kill().unwrap(); // SIGKILL
    let _ = ctrl.wait();
    let (o, took) = wait_bounded(plant, Duration::from_secs(15));
    assert!(!o.status.success());
    let err = stderr(&o);
    // Found dead in the node list ("is gone"), not waited out: the step timeout is longer than
    // the bound above.
    assert!(
        err.contains(&id)
            && err.contains("controller")
            && err.contains("step")
            && err.contains("is gone"),
        "{err}"
    );
    eprintln!("detected after {took:?}");
    let s = summary(&out);
    assert_eq!(s["status"], "failed");
    let steps = s["steps"].as_u64().unwrap();
    assert!(steps > 0);
    let lines = String::from_utf8(read(&out.join("log.csv")))
        .unwrap()
        .lines()
        .count() as u64;
    assert_eq!(lines, steps + 1, "every recorded step is in the log");
}

/// A plant killed mid-run makes the controller exit non-zero promptly with a clear message.
#[test]
fn killed_plant_is_reported_by_the_controller() {
    let (dir, id) = scratch("killp");
    let cfg = config_with(
        &dir,
        &[
            ("duration = 2.0      # s, a", "duration = 600.0      # s, a"),
            ("step_timeout = 10.0", "step_timeout = 20.0"),
        ],
    );
    let cfgs = cfg.to_str().unwrap();
    let out = dir.join("out");
    let mut plant = spawn(&plant_args(&id, cfgs, out.to_str().unwrap()));
    let ctrl = spawn(&ctrl_args(&id, cfgs, "reconstruct"));
    std::thread::sleep(Duration::from_millis(800));
    plant.kill().unwrap();
    let _ = plant.wait();
    let (o, took) = wait_bounded(ctrl, Duration::from_secs(15));
    assert!(!o.status.success());
    let err = stderr(&o);
    // Found dead ("is gone"), not waited out: the step timeout (20 s) is longer than the bound.
    assert!(
        err.contains(&id) && err.contains("plant") && err.contains("is gone"),
        "{err}"
    );
    eprintln!("detected after {took:?}");
}

/// Plant and controller that disagree on the model (here: the torque limits) refuse each
/// other at the handshake, naming both hash values and the parts that differ, instead of
/// running.
#[test]
fn handshake_mismatch_is_refused_at_start() {
    let (dir, id) = scratch("hs");
    let cfgs = paper_toml();
    let cfgs = cfgs.to_str().unwrap();
    let out = dir.join("out");
    let plant = spawn(&plant_args(&id, cfgs, out.to_str().unwrap()));
    let mut c = ctrl_args(&id, cfgs, "reconstruct");
    c.push("--no-torque-limits");
    let ctrl = spawn(&c);
    let (op, _) = wait_bounded(plant, Duration::from_secs(20));
    let (oc, _) = wait_bounded(ctrl, Duration::from_secs(20));
    assert!(!op.status.success() && !oc.status.success());
    let all = stderr(&op) + &stderr(&oc);
    assert!(all.contains("handshake mismatch on model hash"), "{all}");
    assert!(all.matches("0x").count() >= 2, "both values named: {all}");
    // configs/paper.toml limits joint 1 only.
    assert!(
        all.contains("; the models differ in joint 1 torque limit\n")
            || all
                .trim_end()
                .ends_with("; the models differ in joint 1 torque limit"),
        "{all}"
    );
}

/// `--controller-cmd` runs a program of the user's as the controller process, with the flags
/// of every controller process appended; here that program is the built-in controller
/// process itself, so the log must equal the built-in run's to the byte. In one process, or as
/// a program that does not exist, it is refused by name.
#[test]
fn a_controller_command_runs_as_the_controller_process() {
    let (dir, id) = scratch("cmd");
    let cfg = paper_toml();
    let cfgs = cfg.to_str().unwrap();
    let own = dir.join("own");
    let cmd = format!("'{COSIM}' controller --controller reconstruct");
    let o = cosim(&[
        "run",
        "--config",
        cfgs,
        "--controller-cmd",
        &cmd,
        "--out",
        own.to_str().unwrap(),
        "--run-id",
        &id,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let builtin = dir.join("builtin");
    let o = run_cmd(
        &cfg,
        "reconstruct",
        &builtin,
        "in-process",
        &format!("{id}-b"),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert_logs_equal(&own.join("log.csv"), &builtin.join("log.csv"));
    let s = summary(&own);
    assert!(
        s["label"]
            .as_str()
            .unwrap()
            .contains("controller --controller reconstruct"),
        "{s}"
    );
    // What ran: cosim's version and commit, and the parameters the controller was given.
    assert_eq!(s["cosim"]["version"], env!("CARGO_PKG_VERSION"), "{s}");
    let head = std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .current_dir(workspace())
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map_or("unknown".to_string(), |o| {
            String::from_utf8_lossy(&o.stdout).trim().to_string()
        });
    assert_eq!(s["cosim"]["revision"], head.as_str(), "{s}");
    let text = std::fs::read_to_string(&cfg).unwrap();
    let table: toml::Table = toml::from_str(&text).unwrap();
    let params = serde_json::to_value(&table["controller"]).unwrap();
    assert_eq!(s["controller_params"], params, "{s}");
    // The model beside the outputs, for controllers that do not read TOML: its identity is
    // the run's, and it reads back into the same model.
    let text = std::fs::read_to_string(own.join("model.json")).unwrap();
    let d: cosim_common::formats::model_json::ModelDescription =
        serde_json::from_str(&text).unwrap();
    assert_eq!(d.identity, s["model_hash"].as_str().unwrap());
    assert_eq!(d.dt_ns, Some(1_000_000));
    let model = cosim_common::formats::config::RunConfig::from_file(&cfg)
        .unwrap()
        .model()
        .unwrap();
    assert_eq!(d.to_model().unwrap().hash(), model.hash());

    let o = cosim(&[
        "run",
        "--config",
        cfgs,
        "--controller-cmd",
        &cmd,
        "--transport",
        "in-process",
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("drop --transport in-process"),
        "{}",
        stderr(&o)
    );
    let missing = dir.join("no-such-controller");
    let o = cosim(&[
        "run",
        "--config",
        cfgs,
        "--controller-cmd",
        missing.to_str().unwrap(),
        "--out",
        dir.join("missing").to_str().unwrap(),
        "--run-id",
        &format!("{id}-m"),
    ]);
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("cannot start") && e.contains("no-such-controller"),
        "{e}"
    );
}

/// `cosim paper --config … --controller-cmd …` runs the user's controller as a fourth
/// scenario `own` under the configuration's limits, beside the paper's three, in the table and
/// the comparison figure; its log equals the same controller run on its own.
#[test]
fn paper_runs_a_controller_command_as_a_fourth_scenario() {
    let (dir, id) = scratch("paperown");
    let cfg = workspace().join("configs/planar-4r.toml");
    let out = dir.join("paper");
    let cmd = format!("'{COSIM}' controller --controller resolved-acceleration");
    let o = cosim(&[
        "paper",
        "--config",
        cfg.to_str().unwrap(),
        "--controller-cmd",
        &cmd,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    for s in ["nolimit", "clip", "reconstruct", "own"] {
        assert_eq!(summary(&out.join(s))["status"], "ok", "{s}");
    }
    let table = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert_eq!(
        table.lines().filter(|l| l.starts_with("| own ")).count(),
        1,
        "{table}"
    );
    assert!(out.join("comparison.png").exists());
    let solo = dir.join("solo");
    let o = run_cmd(&cfg, "resolved-acceleration", &solo, "in-process", &id);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_logs_equal(&out.join("own/log.csv"), &solo.join("log.csv"));
}

/// A controller parameter the controller refuses stops `cosim run` before any process starts:
/// the error names the file, line and key, and no output directory is created.
#[test]
fn a_bad_controller_parameter_is_refused_before_the_processes_start() {
    let (dir, id) = scratch("badparam");
    let cfg = config_with(&dir, &[("kv = [10.0, 10.0]", "kv = [10.0, \"ten\"]")]);
    let out = dir.join("out");
    for controller in ["clip", "reconstruct"] {
        let o = run_cmd(&cfg, controller, &out, "ipc", &id);
        let e = stderr(&o);
        assert!(!o.status.success(), "{e}");
        assert!(
            e.contains("config.toml") && e.contains("kv") && e.contains("line 74"),
            "{e}"
        );
        assert!(!out.exists(), "{controller}: an output directory was made");
    }
}

/// Two runs at the same time under different run ids do not see each other: each log equals
/// its solo run.
#[test]
fn concurrent_runs_are_isolated() {
    let (dir, id) = scratch("iso");
    let cfg = config_with(
        &dir,
        &[("duration = 2.0      # s, a", "duration = 0.4      # s, a")],
    );
    let cfgs = cfg.to_str().unwrap();
    let solo = |name: &str| {
        let out = dir.join(format!("solo-{name}"));
        let o = run_cmd(&cfg, name, &out, "in-process", &format!("{id}-solo-{name}"));
        assert!(o.status.success(), "{}", stderr(&o));
        out
    };
    let (ref_a, ref_b) = (solo("clip"), solo("reconstruct"));
    let (oa, ob) = (dir.join("a"), dir.join("b"));
    let (ra, rb) = (format!("{id}-a"), format!("{id}-b"));
    let ca = spawn(&[
        "run",
        "--config",
        cfgs,
        "--controller",
        "clip",
        "--out",
        oa.to_str().unwrap(),
        "--run-id",
        &ra,
    ]);
    let cb = spawn(&[
        "run",
        "--config",
        cfgs,
        "--controller",
        "reconstruct",
        "--out",
        ob.to_str().unwrap(),
        "--run-id",
        &rb,
    ]);
    let (xa, _) = wait_bounded(ca, Duration::from_secs(60));
    let (xb, _) = wait_bounded(cb, Duration::from_secs(60));
    assert!(
        xa.status.success() && xb.status.success(),
        "{}\n{}",
        stderr(&xa),
        stderr(&xb)
    );
    assert_logs_equal(&oa.join("log.csv"), &ref_a.join("log.csv"));
    assert_logs_equal(&ob.join("log.csv"), &ref_b.join("log.csv"));
}

/// A run id reused right after a run whose processes were SIGKILLed works without manual
/// cleanup of shared memory, every time: the new plant and controller open at once, and one of
/// them may still be removing the killed controller's node (and its one publisher slot) when
/// the other opens its publisher.
#[test]
fn run_id_reused_after_a_crash_works() {
    let (dir, id) = scratch("reuse");
    let long = config_with(
        &dir,
        &[("duration = 2.0      # s, a", "duration = 600.0      # s, a")],
    );
    let short = dir.join("short.toml");
    std::fs::write(
        &short,
        std::fs::read_to_string(&long).unwrap().replacen(
            "duration = 600.0      # s, a",
            "duration = 0.2      # s, a",
            1,
        ),
    )
    .unwrap();
    for round in 0..3 {
        let out = dir.join(format!("crashed-{round}"));
        let mut p = spawn(&plant_args(
            &id,
            long.to_str().unwrap(),
            out.to_str().unwrap(),
        ));
        let mut c = spawn(&ctrl_args(&id, long.to_str().unwrap(), "clip"));
        std::thread::sleep(Duration::from_millis(600));
        p.kill().unwrap();
        c.kill().unwrap();
        let _ = (p.wait(), c.wait());
        let o = run_cmd(
            &short,
            "clip",
            &dir.join(format!("again-{round}")),
            "ipc",
            &id,
        );
        assert!(o.status.success(), "round {round}: {}", stderr(&o));
    }
}

#[test]
fn help_documents_every_command_and_bad_arguments_are_refused() {
    for args in [
        vec!["--help"],
        vec!["paper", "--help"],
        vec!["run", "--help"],
        vec!["plant", "--help"],
        vec!["controller", "--help"],
    ] {
        let o = cosim(&args);
        assert!(o.status.success(), "{args:?}");
        assert!(
            String::from_utf8_lossy(&o.stdout).contains("Usage"),
            "{args:?}"
        );
    }
    let o = cosim(&["controller", "--list"]);
    let list = String::from_utf8_lossy(&o.stdout);
    for name in ["clip", "reconstruct", "resolved-acceleration", "sns", "qp"] {
        assert!(list.contains(name), "{list}");
    }
    assert!(!list.contains("nolimit"), "{list}");
    let o = cosim(&[
        "run",
        "--config",
        paper_toml().to_str().unwrap(),
        "--controller",
        "nolimit",
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("--controller clip --no-torque-limits"),
        "{}",
        stderr(&o)
    );
    let o = cosim(&[
        "run",
        "--config",
        paper_toml().to_str().unwrap(),
        "--controller",
        "pid",
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("unknown controller \"pid\""),
        "{}",
        stderr(&o)
    );
    let o = cosim(&[
        "run",
        "--config",
        paper_toml().to_str().unwrap(),
        "--mode",
        "realtime",
        "--transport",
        "in-process",
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("drop --transport in-process"),
        "{}",
        stderr(&o)
    );
    let o = cosim(&["run", "--config", "/nonexistent.toml"]);
    assert!(
        !o.status.success() && stderr(&o).contains("/nonexistent.toml"),
        "{}",
        stderr(&o)
    );
    let o = cosim(&[
        "run",
        "--config",
        paper_toml().to_str().unwrap(),
        "--run-id",
        "bad id!",
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("invalid run id"),
        "{}",
        stderr(&o)
    );
}
