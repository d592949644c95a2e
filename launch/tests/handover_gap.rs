//! The gap of a `[[handover]]`: in real time, the steps between the hand-over and the next
//! controller's first command fall under the rule of a lost controller (`plant.on_miss` for
//! at most `realtime.lost_after` periods, then `realtime.on_lost`), and a next controller that
//! binds after that drives the run from the state it finds; in lockstep, what a hand-over of
//! a law to a second process of itself changes in the log; and `cosim check determinism` on
//! a configuration with a hand-over.

mod common;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use common::*;

/// The step of the hand-over in the configurations below (at = 1.0 s, dt = 1 ms).
const HANDOVER: u64 = 1000;

fn events(dir: &Path) -> String {
    std::fs::read_to_string(dir.join("events.log")).unwrap_or_default()
}

/// Steps named in events.log lines that contain `what`.
fn event_steps(dir: &Path, what: &str) -> Vec<u64> {
    events(dir)
        .lines()
        .filter(|l| l.contains(what))
        .filter_map(|l| l.strip_prefix("step ")?.split(':').next()?.parse().ok())
        .collect()
}

/// The paper configuration with `realtime.lost_after` set and a hand-over at 1.0 s to
/// `successor` (a `[[handover]]` line: `controller = …` or `command = …`). A `lost_after`
/// well above the stalls of this shared machine (tens of ms, seen when a process starts)
/// keeps the first controller from being lost before the hand-over, and the next one after
/// it bound.
fn handed_over(dir: &Path, lost_after: u64, edits: &[(&str, &str)], successor: &str) -> PathBuf {
    let lost = format!("lost_after = {lost_after} ");
    // These runs judge the hand-over's gap, not how a loaded machine's late commands are
    // judged: a busy machine's lateness must not end them.
    let mut all = vec![("lost_after = 20 ", lost.as_str())];
    all.extend(LOAD_RULES_OFF);
    all.extend_from_slice(edits);
    let text = paper_text_with(&all);
    let cfg = dir.join("handed.toml");
    std::fs::write(
        &cfg,
        format!("{text}\n[[handover]]\nat = 1.0\n{successor}\n"),
    )
    .unwrap();
    cfg
}

fn run_realtime(cfg: &Path, out: &Path, id: &str) -> std::process::Output {
    cosim(&[
        "run",
        "--config",
        cfg.to_str().unwrap(),
        "--controller",
        "clip",
        "--mode",
        "realtime",
        "--out",
        out.to_str().unwrap(),
        "--run-id",
        id,
    ])
}

/// The first step of the run of consecutive fallback steps that holds `step`.
fn first_of_fallback_run(fallbacks: &BTreeSet<u64>, step: u64) -> u64 {
    let mut s = step;
    while s > 0 && fallbacks.contains(&(s - 1)) {
        s -= 1;
    }
    s
}

/// A hand-over whose next controller never answers (it exits at once) holds the last torque
/// (`plant.on_miss` = hold) for at most `lost_after` periods from the last command applied,
/// then counts the controller lost (events.log, `realtime.controller_lost_at`) and damps the
/// arm (`realtime.on_lost` = damp) on every later step, instead of holding to the end of the
/// run; the run fails, saying no controller took over.
#[test]
fn a_realtime_handover_nobody_answers_damps_the_arm_after_lost_after_periods() {
    let _alone = wall_clock_alone();
    let (dir, id) = scratch("hogap-none");
    let lost_after = 100;
    let cfg = handed_over(&dir, lost_after, &[], "command = \"true\"");
    let out = dir.join("out");
    let o = run_realtime(&cfg, &out, &id);
    assert!(
        !o.status.success(),
        "no controller took over: the run fails"
    );
    assert!(
        stderr(&o).contains("no controller took over"),
        "{}",
        stderr(&o)
    );
    let s = summary(&out);
    assert_eq!(s["status"], "failed", "{s}");
    assert_eq!(s["steps"], 2000, "every step is logged");
    let lost = event_steps(&out, "controller lost");
    assert_eq!(lost.len(), 1, "{}", events(&out));
    let l = lost[0];
    assert_eq!(s["realtime"]["controller_lost_at"], serde_json::json!([l]));
    assert!(
        events(&out).contains(&format!("hand-over at step {HANDOVER}")),
        "the loss names the hand-over: {}",
        events(&out)
    );
    // The hold of the gap ends within lost_after periods of the last command applied (a busy
    // machine may add misses of the first controller just before the hand-over; they count).
    let fallbacks: BTreeSet<u64> = event_steps(&out, "fallback torque").into_iter().collect();
    let from = first_of_fallback_run(&fallbacks, HANDOVER);
    assert!(l >= HANDOVER, "lost at {l}, in the gap");
    assert!(
        l - from < lost_after,
        "lost at {l}, {} periods after the last command (step {})",
        l - from + 1,
        from.saturating_sub(1)
    );
    let held = event_steps(&out, "fallback torque \"hold\"");
    assert!(
        held.iter().all(|&k| k < l),
        "no hold after the loss: {held:?}"
    );
    let damped = event_steps(&out, "fallback torque \"damp\"");
    assert_eq!(damped.first(), Some(&l));
    assert_eq!(
        damped.len() as u64,
        2000 - l,
        "the safe torque on every step from the loss to the end"
    );
}

/// A next controller that starts late (0.3 s after the hand-over, so after the gap turned
/// into a loss) binds, and drives the run from the state it gets: the steps from the loss
/// until its commands apply are damped, its commands apply from the step after its Hello,
/// the summary lists it, and the run ends ok. The circle is traced once in 1.1 s, so the arm
/// is slowing down to its end point at the hand-over and the next controller finds it a few
/// centimetres off (holding the last torque of the paper's circle over such a gap drove
/// joint 2 to 2e5 rad/s: "the state diverged"; no law is asked here to recover from that).
#[test]
fn a_successor_binding_after_the_gap_became_a_loss_drives_the_run_from_there() {
    let _alone = wall_clock_alone();
    let (dir, id) = scratch("hogap-late");
    let lost_after = 150;
    let cfg = handed_over(
        &dir,
        lost_after,
        &[(
            "turns = 2.0\nstart_angle = 0.0      # rad\nduration = 2.0 ",
            "turns = 1.0\nstart_angle = 0.0      # rad\nduration = 1.1 ",
        )],
        "command = \"sh -c 'sleep 0.3; exec \\\"$COSIM_BIN\\\" controller --controller clip \
         \\\"$@\\\"' late-clip\"",
    );
    let out = dir.join("out");
    let o = run_realtime(&cfg, &out, &id);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = summary(&out);
    assert_eq!(s["status"], "ok", "{s}");
    let rt = &s["realtime"];
    let lost = rt["controller_lost_at"].as_array().unwrap().clone();
    let back = rt["controller_back_at"].as_array().unwrap().clone();
    assert_eq!((lost.len(), back.len()), (1, 1), "{rt}");
    let (l, b) = (lost[0].as_u64().unwrap(), back[0].as_u64().unwrap());
    assert!(
        (HANDOVER..HANDOVER + lost_after).contains(&l) && b > l,
        "lost at {l}, back at {b}"
    );
    let c = s["controllers"].as_array().unwrap();
    assert_eq!(c.len(), 2, "{s}");
    assert_eq!(c[1], serde_json::json!({"name": "clip", "from_step": b}));
    let damped: BTreeSet<u64> = event_steps(&out, "fallback torque \"damp\"")
        .into_iter()
        .collect();
    assert_eq!(
        damped,
        (l..b).collect::<BTreeSet<u64>>(),
        "damped from the loss until the next controller's commands apply"
    );
}

/// `cosim check determinism` on a configuration with a `[[handover]]` runs it over iceoryx2
/// only (there is no second process in one process) and finds the runs identical.
#[test]
fn the_determinism_check_runs_a_handover_over_processes_only() {
    let (dir, _) = scratch("hogap-check");
    let text = std::fs::read_to_string(paper_toml()).unwrap().replacen(
        "duration = 2.0      # s, a",
        "duration = 0.3      # s, a",
        1,
    );
    let cfg = dir.join("handed.toml");
    std::fs::write(
        &cfg,
        format!("{text}\n[[handover]]\nat = 0.15\ncontroller = \"clip\"\n"),
    )
    .unwrap();
    let out = dir.join("out");
    let o = cosim(&[
        "check",
        "determinism",
        "--config",
        cfg.to_str().unwrap(),
        "--controller",
        "clip",
        "--runs",
        "2",
        "--out",
        out.to_str().unwrap(),
    ]);
    let text = stdout(&o);
    assert!(o.status.success(), "{text}{}", stderr(&o));
    assert!(
        text.starts_with("identical: 2 runs (ipc-1, ipc-2), log.csv of 300 rows"),
        "{text}"
    );
    assert!(
        text.contains(
            "(no in-process run: [[handover]] passes the run to other controller processes)"
        ),
        "{text}"
    );
    assert_eq!(
        summary(&out.join("ipc-2"))["controllers"],
        serde_json::json!([
            {"name": "clip", "from_step": 0},
            {"name": "clip", "from_step": 150}
        ])
    );
    // One run compares nothing.
    let o = cosim(&[
        "check",
        "determinism",
        "--config",
        cfg.to_str().unwrap(),
        "--controller",
        "clip",
        "--runs",
        "1",
        "--out",
        dir.join("one").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("at least two runs"), "{}", stderr(&o));
}

/// The paper configuration with `edits`, the same with a hand-over at 1.0 s to `clip`, run
/// with clip in lockstep over iceoryx2; the two logs, as text.
fn lockstep_solo_and_handed_over(
    name: &str,
    base: &Path,
    edits: &[(&str, &str)],
) -> (PathBuf, String, String) {
    let (dir, id) = scratch(name);
    // The shipped configurations name their models relative to configs/.
    let models = format!("\"{}/", workspace().join("models").display());
    let mut text = std::fs::read_to_string(base)
        .unwrap()
        .replace("\"../models/", &models);
    for (from, to) in edits {
        assert!(text.contains(from), "{from:?}");
        text = text.replacen(from, to, 1);
    }
    let (solo, handed) = (dir.join("solo.toml"), dir.join("handed.toml"));
    std::fs::write(&solo, &text).unwrap();
    std::fs::write(
        &handed,
        format!("{text}\n[[handover]]\nat = 1.0\ncontroller = \"clip\"\n"),
    )
    .unwrap();
    let (a, b) = (dir.join("solo"), dir.join("handed"));
    let ran = [
        run_cmd(&solo, "clip", &a, "iceoryx2", &format!("{id}-a")),
        run_cmd(&handed, "clip", &b, "iceoryx2", &format!("{id}-b")),
    ];
    for o in ran {
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let text = |p: PathBuf| String::from_utf8(read(&p)).unwrap();
    (dir, text(a.join("log.csv")), text(b.join("log.csv")))
}

/// Largest |a − b| / max(1, |a|) per column, from row `from` on (0 where the text is equal).
fn largest_relative_differences(a: &str, b: &str, from: usize) -> Vec<(String, f64)> {
    let header: Vec<&str> = a.lines().next().unwrap().split(',').collect();
    let mut worst = vec![0.0f64; header.len()];
    for (ra, rb) in a.lines().zip(b.lines()).skip(1 + from) {
        for (i, (x, y)) in ra.split(',').zip(rb.split(',')).enumerate() {
            if x != y {
                let (x, y): (f64, f64) = (x.parse().unwrap(), y.parse().unwrap());
                worst[i] = worst[i].max((x - y).abs() / x.abs().max(1.0));
            }
        }
    }
    header.iter().map(|h| h.to_string()).zip(worst).collect()
}

/// What a lockstep hand-over of clip to a second clip process changes: the log's rows before
/// the hand-over are the solo run's to the byte; from the hand-over step on the two differ,
/// because the built-in laws propagate their null-space basis from step to step
/// (`NullSpace`: P N_prev, re-orthonormalised) and the new process builds it from state k
/// (Gram–Schmidt on P). On the paper's arm (r = 1) that is the same unit vector to rounding,
/// so every column stays within 1e-12 (relative) of the solo run. On an arm with r = 2 the
/// fresh basis is another orthonormal basis of the null space: with equal null gains the
/// torques still agree to rounding (the law does not depend on the basis), with unequal ones
/// the law itself changes at the hand-over.
#[test]
fn a_lockstep_handover_of_clip_to_clip_differs_from_the_solo_run_only_through_the_fresh_null_basis()
{
    let (dir, a, b) = lockstep_solo_and_handed_over("hogap-ls-3r", &paper_toml(), &[]);
    let rows: Vec<(&str, &str)> = a.lines().zip(b.lines()).collect();
    assert_eq!(a.lines().count(), b.lines().count());
    let first = rows.iter().position(|(x, y)| x != y);
    assert_eq!(
        first,
        Some(1 + HANDOVER as usize),
        "identical to the byte up to the hand-over, then the fresh basis shows"
    );
    for (column, d) in largest_relative_differences(&a, &b, HANDOVER as usize) {
        assert!(d <= 1e-12, "{column}: {d:e}");
    }

    // The cause: along the solo run's states, the basis propagated from step 0 and one built
    // afresh at the hand-over's state are not the same bits, but the same vector to rounding.
    let cfg = cosim_common::formats::config::RunConfig::from_file(&paper_toml()).unwrap();
    let model = cfg.model().unwrap();
    let log = cosim_plant::output::read_log(&dir.join("solo/log.csv")).unwrap();
    let col = |name: &str| log.column(name).unwrap();
    let (q_cols, qd_cols): (Vec<usize>, Vec<usize>) = (
        (1..=3).map(|i| col(&format!("q{i}"))).collect(),
        (1..=3).map(|i| col(&format!("qd{i}"))).collect(),
    );
    let mut data = cosim_common::physics::dynamics::RobotData::new(&model);
    let mut propagated = cosim_common::physics::null_space::NullSpace::new(&model);
    let mut at = |k: usize, tracker: &mut cosim_common::physics::null_space::NullSpace| {
        let q = nalgebra::DVector::from_iterator(3, q_cols.iter().map(|&c| log.rows[k][c]));
        let qd = nalgebra::DVector::from_iterator(3, qd_cols.iter().map(|&c| log.rows[k][c]));
        cosim_common::physics::dynamics::task_kinematics(&model, &mut data, &q, &qd);
        cosim_common::physics::dynamics::task_pinv(&model, &mut data).unwrap();
        tracker.update(&model, &mut data).unwrap();
        data.null.clone()
    };
    let mut n_propagated = None;
    for k in 0..=HANDOVER as usize {
        n_propagated = Some(at(k, &mut propagated));
    }
    let n_propagated = n_propagated.unwrap();
    let n_fresh = at(
        HANDOVER as usize,
        &mut cosim_common::physics::null_space::NullSpace::new(&model),
    );
    assert_ne!(n_propagated, n_fresh, "not the same bits");
    assert!(
        (&n_propagated - &n_fresh).amax() <= 1e-15,
        "the same unit vector: {n_propagated} {n_fresh}"
    );

    // r = 2: equal null gains give the solo torques to rounding, unequal ones another law.
    let four = workspace().join("configs/planar-4r.toml");
    let gains = "knull = [20.0, 20.0]";
    for (knull, torques_agree) in [(gains, true), ("knull = [20.0, 5.0]", false)] {
        let (_, a, b) = lockstep_solo_and_handed_over("hogap-ls-4r", &four, &[(gains, knull)]);
        let before: Vec<&str> = a.lines().take(1 + HANDOVER as usize).collect();
        assert_eq!(
            before,
            b.lines().take(1 + HANDOVER as usize).collect::<Vec<_>>()
        );
        let d = largest_relative_differences(&a, &b, HANDOVER as usize);
        let tau = d
            .iter()
            .filter(|(c, _)| c.starts_with("tau") && !c.starts_with("tau_"))
            .map(|(_, d)| *d)
            .fold(0.0, f64::max);
        if torques_agree {
            assert!(tau <= 1e-11, "{knull}: torques differ by {tau:e}");
        } else {
            assert!(tau > 1e-6, "{knull}: torques differ by only {tau:e}");
        }
    }
}
