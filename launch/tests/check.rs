//! `cosim check determinism` on the shipped configurations and built-in controllers, and on a
//! controller that reads the clock.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::*;

/// `target/<profile>/examples/noisy_clip` (cargo builds a crate's examples for its tests).
fn noisy_clip() -> PathBuf {
    let p = Path::new(COSIM)
        .parent()
        .unwrap()
        .join("examples/noisy_clip");
    assert!(p.exists(), "{} is not built", p.display());
    p
}

/// SHA-1 of a file by the system's `sha1sum`, a second implementation.
fn sha1sum(p: &Path) -> Option<String> {
    let o = Command::new("sha1sum").arg(p).output().ok()?;
    o.status
        .success()
        .then(|| String::from_utf8_lossy(&o.stdout)[..40].to_string())
}

/// Every built-in controller on every shipped configuration: two runs over iceoryx2 and one
/// in one process give one log, whose SHA-1 the check prints.
#[test]
fn the_check_passes_for_every_builtin_controller_on_every_shipped_configuration() {
    let (dir, _) = scratch("check-all");
    for config in ["paper", "paper-urdf", "planar-4r", "panda", "panda-pose"] {
        for controller in ["clip", "reconstruct", "resolved-acceleration", "sns", "qp"] {
            let out = dir.join(format!("{config}-{controller}"));
            let cfg = workspace().join(format!("configs/{config}.toml"));
            let o = cosim(&[
                "check",
                "determinism",
                "--config",
                cfg.to_str().unwrap(),
                "--controller",
                controller,
                "--runs",
                "2",
                "--out",
                out.to_str().unwrap(),
            ]);
            let text = stdout(&o);
            assert!(
                o.status.success(),
                "{config}/{controller}: {text}{}",
                stderr(&o)
            );
            assert!(
                text.starts_with("identical: 3 runs (ipc-1, ipc-2, in-process)"),
                "{text}"
            );
            if let Some(sha) = sha1sum(&out.join("ipc-1/log.csv")) {
                assert!(text.contains(&format!("SHA-1 {sha}")), "{text}");
            }
        }
    }
}

/// A controller that reads the clock is caught: the check fails and names the first step and
/// column in which its two runs differ, which is where a diff of the two logs finds it.
#[test]
fn a_controller_that_reads_the_clock_is_caught_at_its_first_differing_step() {
    let (dir, _) = scratch("check-noisy");
    let cfg = config_with(
        &dir,
        &[("duration = 2.0      # s, a", "duration = 0.3      # s, a")],
    );
    let out = dir.join("out");
    let cmd = noisy_clip();
    let o = cosim(&[
        "check",
        "determinism",
        "--config",
        cfg.to_str().unwrap(),
        "--controller-cmd",
        cmd.to_str().unwrap(),
        "--runs",
        "2",
        "--out",
        out.to_str().unwrap(),
    ]);
    let text = stdout(&o);
    assert!(!o.status.success(), "{text}");
    assert!(text.starts_with("NOT deterministic: step "), "{text}");
    assert!(text.contains("(no in-process run:"), "{text}");
    // Where a line-by-line comparison of the two logs finds the first difference.
    let (a, b) = (
        String::from_utf8(read(&out.join("ipc-1/log.csv"))).unwrap(),
        String::from_utf8(read(&out.join("ipc-2/log.csv"))).unwrap(),
    );
    let header: Vec<&str> = a.lines().next().unwrap().split(',').collect();
    let (ra, rb) = a
        .lines()
        .zip(b.lines())
        .find(|(x, y)| x != y)
        .expect("the logs differ");
    let (ca, cb): (Vec<&str>, Vec<&str>) = (ra.split(',').collect(), rb.split(',').collect());
    let i = (0..ca.len()).find(|&i| ca[i] != cb[i]).unwrap();
    let want = format!(
        "step {}, column {}: ipc-1 has {}, ipc-2 has {}",
        ca[0], header[i], ca[i], cb[i]
    );
    assert!(text.contains(&want), "{text}\nwanted: {want}");
    assert!(header[i].starts_with("tau"), "{want}");
}

/// One run of a controller command compares nothing: refused with the reason.
#[test]
fn a_check_of_one_run_is_refused() {
    let (dir, _) = scratch("check-one");
    let o = cosim(&[
        "check",
        "determinism",
        "--config",
        paper_toml().to_str().unwrap(),
        "--controller-cmd",
        "true",
        "--runs",
        "1",
        "--out",
        dir.join("out").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("at least two runs"), "{}", stderr(&o));
}
