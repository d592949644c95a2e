//! `[effects]`: a deterministic command delay and seeded loss and lateness of commands,
//! applied by the plant in lockstep.

mod common;

use std::path::{Path, PathBuf};

use common::*;

/// configs/paper.toml shortened to 0.5 s with `effects` as its `[effects]` section.
fn with_effects(dir: &Path, name: &str, effects: &str) -> PathBuf {
    let text = std::fs::read_to_string(paper_toml()).unwrap().replacen(
        "duration = 2.0      # s, a",
        "duration = 0.5      # s, a",
        1,
    );
    let p = dir.join(name);
    std::fs::write(&p, format!("{text}\n[effects]\n{effects}\n")).unwrap();
    p
}

/// With a one-step delay the plant applies at step k the command that answered state k − 1:
/// the commands the controller gives for the recorded states (an open-loop replay), shifted
/// by one step by hand, are the logged ones to the bit; step 0 has none and uses on_miss.
#[test]
fn a_one_step_delay_applies_each_command_one_step_later() {
    let (dir, id) = scratch("fx-delay");
    let cfg = with_effects(&dir, "delay.toml", "delay_steps = 1");
    let out = dir.join("run");
    let o = run_cmd(&cfg, "clip", &out, "ipc", &id);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(summary(&out)["fallback_steps"], 1);
    let answers = dir.join("answers");
    let o = cosim(&[
        "replay",
        "--recording",
        out.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
        "--controller",
        "clip",
        "--out",
        answers.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    for j in 1..=3 {
        let applied = column(&out.join("log.csv"), &format!("tau_cmd{j}"));
        let answered = column(&answers.join("replay.csv"), &format!("replayed{j}"));
        assert_eq!(applied.len(), 500);
        for k in 1..applied.len() {
            assert_eq!(
                applied[k].to_bits(),
                answered[k - 1].to_bits(),
                "joint {j}, step {k}"
            );
        }
        // Without the delay the two would agree step for step: the shift is what is tested.
        assert!((1..500).any(|k| applied[k] != answered[k]), "joint {j}");
    }
}

/// Seeded loss and lateness: the same seed gives the same log to the byte and the same
/// counts, another seed another log; the counts are near the probabilities asked for.
#[test]
fn a_seed_reproduces_its_losses_and_another_seed_changes_them() {
    let (dir, id) = scratch("fx-seed");
    let fx = "loss = 0.2\nlate = 0.1\nseed = 7";
    let seven = with_effects(&dir, "seven.toml", fx);
    let eight = with_effects(&dir, "eight.toml", &fx.replace("seed = 7", "seed = 8"));
    let (a, b, c) = (dir.join("a"), dir.join("b"), dir.join("c"));
    for (cfg, out, run) in [(&seven, &a, "a"), (&seven, &b, "b"), (&eight, &c, "c")] {
        let o = run_cmd(cfg, "reconstruct", out, "ipc", &format!("{id}-{run}"));
        assert!(o.status.success(), "{}", stderr(&o));
    }
    assert_logs_equal(&a.join("log.csv"), &b.join("log.csv"));
    assert_ne!(read(&a.join("log.csv")), read(&c.join("log.csv")));
    let (sa, sb) = (summary(&a), summary(&b));
    assert_eq!(sa["effects"], sb["effects"]);
    let lost = sa["effects"]["lost"].as_u64().unwrap();
    let late = sa["effects"]["late"].as_u64().unwrap();
    // Binomial(500, 0.2) and (500, 0.1): mean 100 and 50, standard deviation 9 and 7.
    assert!((55..=145).contains(&lost), "{lost} lost");
    assert!((20..=80).contains(&late), "{late} late");
    // Over two processes and in one: the draws follow the commands, not the timing.
    let o = cosim(&[
        "check",
        "determinism",
        "--config",
        seven.to_str().unwrap(),
        "--runs",
        "2",
        "--out",
        dir.join("check").to_str().unwrap(),
    ]);
    assert!(
        stdout(&o).starts_with("identical: 3 runs"),
        "{}{}",
        stdout(&o),
        stderr(&o)
    );
    let events = String::from_utf8(read(&a.join("events.log"))).unwrap();
    assert_eq!(
        events
            .matches("effects: the command answering this step is lost")
            .count() as u64,
        lost
    );
}

/// In real time the bus makes its own delays: [effects] is refused there, by name.
#[test]
fn effects_are_refused_in_real_time() {
    let (dir, id) = scratch("fx-rt");
    let cfg = with_effects(&dir, "rt.toml", "delay_steps = 2");
    let out = dir.join("out");
    let o = cosim(&[
        "run",
        "--config",
        cfg.to_str().unwrap(),
        "--mode",
        "realtime",
        "--out",
        out.to_str().unwrap(),
        "--run-id",
        &id,
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("[effects]"), "{}", stderr(&o));
}
