//! `cosim sweep`: the shipped paper sweep (3 gains × 3 limits × 2 controllers) end to end,
//! interrupted and resumed without redoing finished runs; failed runs recorded and retried;
//! bad sweeps refused before anything runs.

mod common;

use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

use common::*;

/// `sweep.csv` as one map per row, column name → cell.
fn table(dir: &Path) -> Vec<BTreeMap<String, String>> {
    let mut r = csv::Reader::from_path(dir.join("sweep.csv")).expect("sweep.csv");
    let header: Vec<String> = r.headers().unwrap().iter().map(String::from).collect();
    r.records()
        .map(|rec| {
            header
                .iter()
                .cloned()
                .zip(rec.unwrap().iter().map(String::from))
                .collect()
        })
        .collect()
}

/// The run id in the summary.json of each run marked done, by run directory.
fn run_ids(dir: &Path) -> BTreeMap<String, String> {
    let mut ids = BTreeMap::new();
    let Ok(entries) = std::fs::read_dir(dir.join("runs")) else {
        return ids;
    };
    for e in entries.flatten() {
        // A summary being written reads as no summary yet; a run counts once marked done.
        let text = std::fs::read_to_string(e.path().join("summary.json")).unwrap_or_default();
        if let Ok(s) = serde_json::from_str::<serde_json::Value>(&text) {
            if s["status"] == "ok" && e.path().join("sweep-run.json").exists() {
                ids.insert(
                    e.file_name().to_string_lossy().into_owned(),
                    s["run"].as_str().unwrap().to_string(),
                );
            }
        }
    }
    ids
}

fn paper_sweep() -> String {
    workspace()
        .join("configs/sweep-paper.toml")
        .display()
        .to_string()
}

#[test]
fn the_paper_sweep_is_interrupted_then_resumed_without_redoing_finished_runs_and_writes_its_table_and_figures(
) {
    let (dir, _) = scratch("sweep-paper");
    let out = dir.join("out");
    let out_s = out.to_str().unwrap();
    // One run at a time, so that the interruption falls between runs done and runs to do.
    let child = spawn(&["sweep", &paper_sweep(), "--out", out_s, "--parallel", "1"]);
    let start = Instant::now();
    while run_ids(&out).len() < 3 {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "three runs did not finish in a minute"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    let pid = nix::unistd::Pid::from_raw(child.id() as i32);
    nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGINT).unwrap();
    let (o, _) = wait_bounded(child, Duration::from_secs(30));
    assert!(!o.status.success(), "an interrupted sweep fails");
    assert!(stderr(&o).contains("interrupted"), "{}", stderr(&o));
    let before = run_ids(&out);
    let rows = table(&out);
    assert_eq!(rows.len(), 18);
    let ok = rows.iter().filter(|r| r["status"] == "ok").count();
    assert_eq!(ok, before.len(), "the table lists what is done");
    assert!(ok < 18, "interrupted before the end");
    assert!(rows.iter().any(|r| r["status"] == "not run"));

    let o = cosim(&["sweep", &paper_sweep(), "--out", out_s]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains(&format!("{ok} of 18 runs done before, {} to run", 18 - ok)),
        "{}",
        stderr(&o)
    );
    let after = run_ids(&out);
    assert_eq!(after.len(), 18);
    for (name, id) in &before {
        assert_eq!(&after[name], id, "{name} was run again");
    }
    // Every run has its own run id.
    let distinct: std::collections::BTreeSet<_> = after.values().collect();
    assert_eq!(distinct.len(), 18);

    // The table: every variation once, each row's metrics those of its run's summary, and
    // each run configured as its row says.
    let rows = table(&out);
    let mut seen = std::collections::BTreeSet::new();
    for r in &rows {
        assert_eq!(r["status"], "ok", "{r:?}");
        assert!(seen.insert((
            r["controller"].clone(),
            r["kp"].clone(),
            r["tau1_limit"].clone()
        )));
        let run = out.join("runs").join(&r["run"]);
        let s = summary(&run);
        let rms: f64 = r["velocity_error.rms"].parse().unwrap();
        assert_eq!(rms, s["velocity_error"]["rms"].as_f64().unwrap());
        let sat: f64 = r["saturated_fraction"].parse().unwrap();
        let most = s["saturated_fraction"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .fold(0.0, f64::max);
        assert_eq!(sat, most);
        let kp = s["controller_params"]["kp"][0].as_f64().unwrap();
        assert_eq!(r["kp"], format!("[{kp}, {kp}]"));
        let model = cosim_common::formats::config::RunConfig::from_file(&run.join("config.toml"))
            .unwrap()
            .model()
            .unwrap();
        let limit = model.torque_limits()[0].unwrap().upper;
        assert_eq!(r["tau1_limit"], format!("[-{limit}, {limit}]"));
        assert_eq!(s["label"].as_str(), Some(r["run"].as_str()));
    }
    assert_eq!(seen.len(), 18);
    // Physics the figures should show: a tighter limit saturates joint 1 longer, and the
    // reconstruction tracks the task better than clipping wherever the limit is reached.
    let cell = |c: &str, kp: &str, lim: &str, m: &str| -> f64 {
        rows.iter()
            .find(|r| r["controller"] == c && r["kp"] == kp && r["tau1_limit"] == lim)
            .unwrap()[m]
            .parse()
            .unwrap()
    };
    let kp = "[1000, 1000]";
    assert!(
        cell("clip", kp, "[-175, 175]", "saturated_fraction")
            > cell("clip", kp, "[-200, 200]", "saturated_fraction")
    );
    for lim in ["[-175, 175]", "[-200, 200]"] {
        assert!(
            cell("reconstruct", kp, lim, "velocity_error.rms")
                < cell("clip", kp, lim, "velocity_error.rms")
        );
    }
    for m in [
        "position_error.rms",
        "velocity_error.rms",
        "null_velocity_error.rms",
        "saturated_fraction",
        "task_not_held_steps",
    ] {
        let png = read(&out.join(format!("{m}.png")));
        assert_eq!(&png[1..4], b"PNG", "{m}.png");
    }
    let md = std::fs::read_to_string(out.join("sweep.md")).unwrap();
    assert_eq!(md.lines().filter(|l| l.starts_with("| clip")).count(), 9);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_failed_run_is_recorded_the_sweep_goes_on_and_the_next_invocation_retries_only_it() {
    let (dir, _) = scratch("sweep-fail");
    let config = dir.join("base.toml");
    std::fs::copy(paper_toml(), &config).unwrap();
    let out = dir.join("out");
    let args = [
        "sweep",
        "--config",
        config.to_str().unwrap(),
        "--vary",
        "plant.max_joint_velocity=[2.0, 10000.0]",
        "--controllers",
        "clip",
        "--transport",
        "in-process",
        "--out",
        out.to_str().unwrap(),
    ];
    for round in 0..2 {
        let o = cosim(&args);
        assert!(!o.status.success());
        assert!(
            stderr(&o).contains("1 of 2 runs failed"),
            "round {round}: {}",
            stderr(&o)
        );
        if round == 1 {
            assert!(
                stderr(&o).contains("1 of 2 runs done before, 1 to run"),
                "{}",
                stderr(&o)
            );
        }
        let rows = table(&out);
        assert_eq!(rows[0]["status"], "failed");
        assert!(rows[0]["error"].contains("diverged"), "{:?}", rows[0]);
        assert_eq!(rows[1]["status"], "ok");
        // Only a run that succeeded is marked done.
        let marked = |r: &BTreeMap<String, String>| {
            out.join("runs")
                .join(&r["run"])
                .join("sweep-run.json")
                .exists()
        };
        assert!(!marked(&rows[0]) && marked(&rows[1]));
    }
    // A changed base configuration changes every run: nothing counts as done.
    let text = std::fs::read_to_string(&config)
        .unwrap()
        .replace("kappa = 30.0", "kappa = 20.0");
    std::fs::write(&config, text).unwrap();
    let o = cosim(&args);
    assert!(
        !stderr(&o).contains("done before"),
        "a changed configuration reuses nothing: {}",
        stderr(&o)
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_sweeps_are_refused_before_any_run_naming_the_problem() {
    let (dir, _) = scratch("sweep-bad");
    let paper = paper_toml().display().to_string();
    let out = dir.join("out");
    let o_s = out.to_str().unwrap();
    for (args, says) in [
        (vec!["--vary", "controller.kappa"], "write KEY=VALUES"),
        (vec!["--vary", "controller.kappa=10"], "TOML array"),
        (vec!["--vary", "controller.kappa=[1,"], "not TOML"),
        (vec!["--vary", "sim.dt=[-1.0]"], "sim.dt"),
        (
            vec!["--vary", "robot.link[7].mass=[1.0]"],
            "index 7 is past the end",
        ),
        (vec!["--controllers", "nonesuch"], "nonesuch"),
        (
            vec!["--metrics", "speed"],
            "\"speed\" is not a field of summary.json",
        ),
        (vec!["--controller-cmd", "mine"], "NAME=COMMAND"),
        (vec!["--controller-cmd", "a__b=true"], "separates the parts"),
        // The controller's own check of its parameters, for every run, up front.
        (
            vec!["--vary", "controller.kp=[[1.0, 1.0], [1.0]]"],
            "run reconstruct__controller.kp=1: controller reconstruct",
        ),
    ] {
        let mut all = vec!["sweep", "--config", &paper, "--out", o_s, "--quiet"];
        all.extend(&args);
        let o = cosim(&all);
        assert!(!o.status.success(), "{args:?}");
        assert!(stderr(&o).contains(says), "{args:?}: {}", stderr(&o));
        assert!(!out.join("runs").exists(), "{args:?}: nothing ran");
    }
    let o = cosim(&["sweep"]);
    assert!(stderr(&o).contains("give a sweep file"), "{}", stderr(&o));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_controller_command_in_a_sweep_runs_like_the_built_in_law_it_wraps() {
    let (dir, _) = scratch("sweep-cmd");
    let out = dir.join("out");
    let cmd = format!("own={COSIM} controller --controller clip");
    let o = cosim(&[
        "sweep",
        "--config",
        paper_toml().to_str().unwrap(),
        "--controllers",
        "clip",
        "--controller-cmd",
        &cmd,
        "--vary",
        "controller.kappa=[20.0]",
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let rows = table(&out);
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[1]["controller"], "own");
    // The same law over the same protocol: the same log, byte for byte.
    let runs = out.join("runs");
    assert_eq!(
        read(&runs.join("clip__controller.kappa=20").join("log.csv")),
        read(&runs.join("own__controller.kappa=20").join("log.csv"))
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_controller_command_alone_replaces_the_default_law_and_an_empty_list_names_no_built_in_one() {
    let (dir, _) = scratch("sweep-own");
    let cmd = format!("own={COSIM} controller --controller clip");
    let config = paper_toml();
    let sweep = |out: &Path, extra: &[&str]| {
        let mut args = vec![
            "sweep",
            "--config",
            config.to_str().unwrap(),
            "--vary",
            "controller.kappa=[20.0, 30.0]",
            "--out",
            out.to_str().unwrap(),
            "--quiet",
        ];
        args.extend_from_slice(extra);
        cosim(&args)
    };
    // Neither a file nor --controllers names a controller: only the command runs.
    let out = dir.join("alone");
    let o = sweep(&out, &["--controller-cmd", &cmd]);
    assert!(o.status.success(), "{}", stderr(&o));
    let rows = table(&out);
    assert_eq!(rows.len(), 2, "{rows:?}");
    assert!(rows.iter().all(|r| r["controller"] == "own"), "{rows:?}");
    // `--controllers ''` says the same explicitly.
    let out = dir.join("empty");
    let o = sweep(&out, &["--controllers", "", "--controller-cmd", &cmd]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(table(&out).iter().all(|r| r["controller"] == "own"));
    // Nothing at all to run is refused before any run.
    let o = sweep(&dir.join("none"), &["--controllers", ""]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("controllers: is empty"),
        "{}",
        stderr(&o)
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_controller_that_dies_at_start_up_is_what_the_table_names_as_the_failure() {
    let (dir, _) = scratch("sweep-dies");
    let script = dir.join("fail.sh");
    std::fs::write(
        &script,
        "#!/bin/sh\necho 'fail.sh: no licence' >&2\nexit 3\n",
    )
    .unwrap();
    std::fs::set_permissions(&script, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    let out = dir.join("out");
    let cmd = format!("dies={}", script.display());
    let o = cosim(&[
        "sweep",
        "--config",
        paper_toml().to_str().unwrap(),
        "--vary",
        "controller.kappa=[20.0]",
        "--controller-cmd",
        &cmd,
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ]);
    assert!(!o.status.success());
    let rows = table(&out);
    assert_eq!(rows[0]["status"], "failed");
    assert!(
        rows[0]["error"].contains("exit status: 3") && rows[0]["error"].contains("no licence"),
        "{:?}",
        rows[0]
    );
    std::fs::remove_dir_all(&dir).ok();
}
