//! Links, FIFOs and devices planted in the trees cosim writes and reads back: a sweep never
//! writes through a link inside its output tree, no file cosim reads back is followed, waited
//! on or read without bound, and a recording's model description must be what it states.

mod common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use common::*;

/// A bound for commands that, before these checks, hung for ever or read until killed.
const BOUND: Duration = Duration::from_secs(120);

fn sweep_args<'a>(config: &'a str, out: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut a = vec![
        "sweep",
        "--config",
        config,
        "--vary",
        "plant.max_joint_velocity=[1000.0, 10000.0]",
        "--controllers",
        "clip",
        "--transport",
        "in-process",
        "--out",
        out,
    ];
    a.extend_from_slice(extra);
    a
}

fn run_names(out: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(out.join("runs"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

fn mkfifo(p: &Path) {
    let o = std::process::Command::new("mkfifo")
        .arg(p)
        .output()
        .unwrap();
    assert!(o.status.success(), "mkfifo {}", p.display());
}

/// A scratch directory with a copy of the paper configuration swept once into `out`: the
/// directory, the configuration, `out` and the names of the runs.
fn swept_once(name: &str) -> (PathBuf, PathBuf, PathBuf, Vec<String>) {
    let (dir, _) = scratch(name);
    let config = dir.join("base.toml");
    std::fs::copy(paper_toml(), &config).unwrap();
    let out = dir.join("out");
    let first = cosim(&sweep_args(
        config.to_str().unwrap(),
        out.to_str().unwrap(),
        &[],
    ));
    assert!(first.status.success(), "{}", stderr(&first));
    let names = run_names(&out);
    (dir, config, out, names)
}

#[test]
fn a_sweep_never_writes_through_a_link_planted_in_its_tree() {
    let (dir, config, out, names) = swept_once("planted-sweep");
    let (c, o) = (config.to_str().unwrap(), out.to_str().unwrap());
    assert_eq!(names.len(), 2, "{names:?}");

    // A run's directory replaced by a link to a directory outside the tree.
    let victim = dir.join("victim");
    std::fs::create_dir(&victim).unwrap();
    std::fs::write(victim.join("log.csv"), b"precious").unwrap();
    let planted = out.join("runs").join(&names[0]);
    std::fs::remove_dir_all(&planted).unwrap();
    std::os::unix::fs::symlink(&victim, &planted).unwrap();
    let redo = cosim(&sweep_args(c, o, &["--redo"]));
    assert!(!redo.status.success(), "a run that cannot be written fails");
    assert_eq!(std::fs::read(victim.join("log.csv")).unwrap(), b"precious");
    assert_eq!(
        std::fs::read_dir(&victim).unwrap().count(),
        1,
        "nothing added"
    );
    let table = std::fs::read_to_string(out.join("sweep.csv")).unwrap();
    assert!(
        table.contains("symbolic link") && stderr(&redo).contains("1 of 2 runs failed"),
        "{table}\n{}",
        stderr(&redo)
    );

    // The whole runs/ directory a link: refused before any run.
    std::fs::remove_dir_all(out.join("runs")).unwrap();
    std::os::unix::fs::symlink(&victim, out.join("runs")).unwrap();
    let again = cosim(&sweep_args(c, o, &["--redo"]));
    assert!(!again.status.success());
    assert!(
        stderr(&again).contains("symbolic link"),
        "{}",
        stderr(&again)
    );
    assert_eq!(
        std::fs::read_dir(&victim).unwrap().count(),
        1,
        "nothing added"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_sweep_resumes_past_fifos_and_devices_planted_as_its_markers_and_summaries() {
    let (dir, config, out, names) = swept_once("planted-resume");
    let (c, o) = (config.to_str().unwrap(), out.to_str().unwrap());
    // One run's marker a FIFO (an open for reading would wait for a writer for ever), the
    // other's summary a link to /dev/zero (a read would never end).
    let marker = out.join("runs").join(&names[0]).join("sweep-run.json");
    std::fs::remove_file(&marker).unwrap();
    mkfifo(&marker);
    let summary = out.join("runs").join(&names[1]).join("summary.json");
    std::fs::remove_file(&summary).unwrap();
    std::os::unix::fs::symlink("/dev/zero", &summary).unwrap();
    let (resumed, _) = wait_bounded(spawn(&sweep_args(c, o, &[])), BOUND);
    assert!(resumed.status.success(), "{}", stderr(&resumed));
    // Neither counts as done: both ran again, and their files are regular ones now.
    assert!(
        !stderr(&resumed).contains("done before"),
        "{}",
        stderr(&resumed)
    );
    for p in [&marker, &summary] {
        assert!(
            std::fs::symlink_metadata(p).unwrap().is_file(),
            "{}",
            p.display()
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_summary_planted_as_a_device_in_an_output_directory_is_refused_without_being_read() {
    let (dir, id) = scratch("planted-summary");
    let out = dir.join("out");
    std::fs::create_dir(&out).unwrap();
    std::os::unix::fs::symlink("/dev/zero", out.join("summary.json")).unwrap();
    let run = spawn(&[
        "run",
        "--config",
        paper_toml().to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--run-id",
        &id,
    ]);
    let (o, _) = wait_bounded(run, BOUND);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("already holds the outputs of an earlier run"),
        "{}",
        stderr(&o)
    );
    // With --force the link is removed, not followed, and the run writes a summary of its own.
    let (o, _) = wait_bounded(
        spawn(&[
            "run",
            "--config",
            paper_toml().to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--run-id",
            &id,
            "--force",
        ]),
        BOUND,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(summary(&out)["status"], "ok");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_recording_whose_model_numbers_were_edited_is_refused_by_replay() {
    let (dir, id) = scratch("planted-model");
    let rec = dir.join("rec");
    let o = run_cmd(&paper_toml(), "clip", &rec, "in-process", &id);
    assert!(o.status.success(), "{}", stderr(&o));
    let path = rec.join("model.json");
    let mut model: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let mass = model["joints"][1]["mass"].as_f64().unwrap();
    model["joints"][1]["mass"] = serde_json::json!(mass * 1.5);
    std::fs::write(&path, serde_json::to_string_pretty(&model).unwrap()).unwrap();
    let o = cosim(&[
        "replay",
        "--recording",
        rec.to_str().unwrap(),
        "--config",
        paper_toml().to_str().unwrap(),
        "--controller",
        "clip",
        "--out",
        dir.join("replay").to_str().unwrap(),
    ]);
    assert!(!o.status.success(), "{}", stdout(&o));
    assert!(
        stderr(&o).contains("its numbers give model") && stderr(&o).contains("model.json"),
        "{}",
        stderr(&o)
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_replay_never_writes_through_a_link_planted_at_its_outputs() {
    let (dir, id) = scratch("planted-replay");
    let rec = dir.join("rec");
    let o = run_cmd(&paper_toml(), "clip", &rec, "in-process", &id);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = dir.join("replay");
    std::fs::create_dir(&out).unwrap();
    let victim = dir.join("victim.csv");
    std::fs::write(&victim, b"precious").unwrap();
    std::os::unix::fs::symlink(&victim, out.join("replay.csv")).unwrap();
    let config = paper_toml();
    let args = [
        "replay",
        "--recording",
        rec.to_str().unwrap(),
        "--config",
        config.to_str().unwrap(),
        "--controller",
        "clip",
        "--out",
        out.to_str().unwrap(),
    ];
    let o = cosim(&args);
    assert!(!o.status.success(), "an earlier output without --force");
    assert!(stderr(&o).contains("--force"), "{}", stderr(&o));
    let mut forced = args.to_vec();
    forced.push("--force");
    let o = cosim(&forced);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(std::fs::read(&victim).unwrap(), b"precious");
    assert!(std::fs::symlink_metadata(out.join("replay.csv"))
        .unwrap()
        .is_file());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_determinism_check_never_writes_a_run_through_a_link_planted_in_its_directory() {
    let (dir, _) = scratch("planted-check");
    let out = dir.join("out");
    std::fs::create_dir(&out).unwrap();
    let victim = dir.join("victim");
    std::fs::create_dir(&victim).unwrap();
    std::os::unix::fs::symlink(&victim, out.join("ipc-1")).unwrap();
    let o = cosim(&[
        "check",
        "determinism",
        "--config",
        paper_toml().to_str().unwrap(),
        "--controller",
        "clip",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("symbolic link"), "{}", stderr(&o));
    assert_eq!(
        std::fs::read_dir(&victim).unwrap().count(),
        0,
        "nothing written"
    );
    std::fs::remove_dir_all(&dir).ok();
}
