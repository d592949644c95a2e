//! `cosim replay`: a recorded `reconstruct` run fed back open loop into `reconstruct` (bit for
//! bit, in this process and as a command over iceoryx2) and into `clip` (it departs at the
//! first saturated step), and closed loop into `clip` (where the trajectories part).

mod common;

use std::path::Path;

use common::*;

/// `cosim replay` of the recording `rec` (of configs/paper.toml) into `controller` (the
/// controller flags and any others), writing to `out`.
fn replay(rec: &Path, controller: &[&str], out: &Path) -> std::process::Output {
    let cfg = paper_toml();
    let mut all = vec![
        "replay",
        "--recording",
        rec.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    all.extend_from_slice(controller);
    cosim(&all)
}

#[test]
fn a_recorded_run_replays_bit_for_bit_into_its_controller_and_departs_where_another_differs() {
    let (dir, id) = scratch("replay");
    let rec = dir.join("rec");
    let o = run_cmd(&paper_toml(), "reconstruct", &rec, "ipc", &id);
    assert!(o.status.success(), "{}", stderr(&o));

    // Open loop into the controller that made it: no difference at all.
    let same = dir.join("same");
    let o = replay(&rec, &["--controller", "reconstruct"], &same);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o)
            .contains("open-loop replay, 2000 steps: no commanded torque differs bit for bit"),
        "{}",
        stdout(&o)
    );
    for j in 1..=3 {
        let d = column(&same.join("replay.csv"), &format!("difference{j}"));
        assert!(d.iter().all(|&x| x == 0.0), "joint {j}");
        assert_eq!(
            column(&same.join("replay.csv"), &format!("recorded{j}")),
            column(&rec.join("log.csv"), &format!("tau_cmd{j}"))
        );
    }

    // The same, the controller a command over iceoryx2.
    let cmd_out = dir.join("cmd");
    let command = format!("'{COSIM}' controller --controller reconstruct");
    let o = replay(&rec, &["--controller-cmd", &command], &cmd_out);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("no commanded torque differs bit for bit"),
        "{}",
        stdout(&o)
    );

    // Into clip: its command is eq. 5 as computed, reconstruct's differs once the
    // reconstruction acts, at the first step the recording marks saturated.
    let first_saturated = column(&rec.join("log.csv"), "saturated")
        .iter()
        .position(|&s| s != 0.0)
        .expect("the paper's run saturates");
    let clip = dir.join("clip");
    let o = replay(&rec, &["--controller", "clip"], &clip);
    assert!(o.status.success(), "{}", stderr(&o));
    let want = format!("first differs bit for bit at step {first_saturated}, joint ");
    assert!(stdout(&o).contains(&want), "{}\nwanted: {want}", stdout(&o));
    if fonts_present() {
        assert!(clip.join("replay.png").exists(), "{}", stdout(&o));
    }

    // Closed loop into clip: the trajectories part where a diff of the two logs finds it.
    let closed = dir.join("closed");
    let o = replay(
        &rec,
        &[
            "--controller",
            "clip",
            "--closed-loop",
            "--tolerance",
            "1e-9",
        ],
        &closed,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let new_log = closed.join("run/log.csv");
    let parted = (0..2000)
        .find(|&k| {
            (1..=3).any(|j| {
                let (a, b) = (
                    column(&rec.join("log.csv"), &format!("q{j}"))[k],
                    column(&new_log, &format!("q{j}"))[k],
                );
                (a - b).abs() > 1e-9
            })
        })
        .expect("clip and reconstruct part");
    assert!(parted > first_saturated, "{parted} vs {first_saturated}");
    let want = format!("joint angle first differs beyond 1e-9 at step {parted}, joint ");
    assert!(stdout(&o).contains(&want), "{}\nwanted: {want}", stdout(&o));

    // A configuration of another model is refused by name.
    let o = replay(
        &rec,
        &["--controller", "clip", "--no-torque-limits"],
        &dir.join("bad"),
    );
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("was recorded with model"),
        "{}",
        stderr(&o)
    );
}

fn fonts_present() -> bool {
    std::env::var_os("COSIM_FONT").is_some()
        || Path::new("/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf").exists()
}
