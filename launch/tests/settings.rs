//! `--set KEY=VALUE` and the output switches: one key changed without copying the
//! configuration (whose relative URDF path would then break), for `run`, `paper`, `check` and
//! `compare`; the configuration used kept with the results; a bad setting refused by name.

mod common;

use common::*;

fn panda() -> String {
    workspace().join("configs/panda.toml").display().to_string()
}

#[test]
fn a_run_with_settings_and_switches_runs_the_changed_configuration_and_keeps_it() {
    let (dir, id) = scratch("set-run");
    let out = dir.join("out");
    let o = cosim(&[
        "run",
        "--config",
        &panda(),
        "--set",
        "sim.duration=0.2",
        "--set",
        "controller.kappa=7.5",
        "--mcap",
        "--animate",
        "--transport",
        "in-process",
        "--out",
        out.to_str().unwrap(),
        "--run-id",
        &id,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(summary(&out)["steps"], 200);
    for f in ["log.mcap", "arm.gif", "config.toml"] {
        assert!(out.join(f).is_file(), "{f}");
    }
    let used = std::fs::read_to_string(out.join("config.toml")).unwrap();
    assert!(used.contains("kappa = 7.5"), "{used}");
    assert_eq!(summary(&out)["controller_params"]["kappa"], 7.5);
    // The same run again needs --force, as every output does.
    let o = cosim(&[
        "run",
        "--config",
        &panda(),
        "--set",
        "sim.duration=0.2",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--force"), "{}", stderr(&o));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_bad_setting_is_refused_by_name_before_anything_runs() {
    let (dir, _) = scratch("set-bad");
    for (set, says) in [
        ("sim.duration", "write KEY=VALUE"),
        ("sim.durration=1.0", "durration"),
        ("sim.duration=-1.0", "sim.duration"),
    ] {
        let out = dir.join("out");
        let o = cosim(&[
            "run",
            "--config",
            &panda(),
            "--set",
            set,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(!o.status.success(), "{set}");
        assert!(stderr(&o).contains(says), "{set}: {}", stderr(&o));
        assert!(!out.join("log.csv").exists(), "{set}: nothing ran");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn paper_check_and_compare_take_settings_too() {
    let (dir, _) = scratch("set-others");
    let paper = dir.join("paper");
    let o = cosim(&[
        "paper",
        "--config",
        &panda(),
        "--set",
        "sim.duration=0.1",
        "--mcap",
        "--out",
        paper.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    for sc in ["nolimit", "clip", "reconstruct"] {
        assert_eq!(summary(&paper.join(sc))["steps"], 100, "{sc}");
        assert!(paper.join(sc).join("log.mcap").is_file(), "{sc}");
    }
    let check = dir.join("check");
    let o = cosim(&[
        "check",
        "determinism",
        "--config",
        &panda(),
        "--controller",
        "clip",
        "--runs",
        "2",
        "--set",
        "sim.duration=0.1",
        "--out",
        check.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(summary(&check.join("ipc-1"))["steps"], 100);
    let compare = dir.join("compare");
    let o = cosim(&[
        "compare",
        "--config",
        &panda(),
        "--controllers",
        "clip",
        "--set",
        "sim.duration=0.1",
        "--out",
        compare.to_str().unwrap(),
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let runs: Vec<_> = std::fs::read_dir(compare.join("runs")).unwrap().collect();
    assert_eq!(runs.len(), 1);
    let run = runs[0].as_ref().unwrap().path();
    assert_eq!(summary(&run)["steps"], 100);
    std::fs::remove_dir_all(&dir).ok();
}
