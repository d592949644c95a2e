//! `[[handover]]` through the launcher: a run passes from one controller process to the next
//! at a chosen step, in lockstep and in real time; the outputs say which controller drove
//! which steps. (By hand, with the log unchanged to the byte: examples/joint-pd's tests.)

mod common;

use std::path::Path;

use common::*;

fn lines(p: &Path) -> Vec<String> {
    String::from_utf8(read(p))
        .unwrap()
        .lines()
        .map(str::to_string)
        .collect()
}

/// From clip to reconstruct on the paper's arm: the rows before the hand-over are the clip
/// run's, the summary names both, and the run differs from clip alone afterwards only if the
/// laws differ there (they do: reconstruct keeps the task under saturation).
#[test]
fn a_handover_from_one_builtin_law_to_another_switches_at_the_step() {
    let _alone = wall_clock_alone();
    let (dir, id) = scratch("ho-switch");
    let plain = config_with(&dir, &[]);
    let text = std::fs::read_to_string(&plain).unwrap();
    let handed = dir.join("handed.toml");
    std::fs::write(
        &handed,
        format!("{text}\n[[handover]]\nat = 0.8\ncontroller = \"reconstruct\"\n"),
    )
    .unwrap();
    let (a, b) = (dir.join("clip"), dir.join("handed"));
    let o = run_cmd(&plain, "clip", &a, "iceoryx2", &format!("{id}-a"));
    assert!(o.status.success(), "{}", stderr(&o));
    let o = run_cmd(&handed, "clip", &b, "iceoryx2", &format!("{id}-b"));
    assert!(o.status.success(), "{}", stderr(&o));
    let (x, y) = (lines(&a.join("log.csv")), lines(&b.join("log.csv")));
    assert_eq!(x.len(), y.len());
    // Header and steps 0..799 are clip's, to the byte.
    assert_eq!(x[..801], y[..801]);
    assert_ne!(x[801..], y[801..], "reconstruct drives from step 800");
    assert_eq!(
        summary(&b)["controllers"],
        serde_json::json!([
            {"name": "clip", "from_step": 0},
            {"name": "reconstruct", "from_step": 800}
        ])
    );
    // In one process there is no second process to hand over to.
    let o = run_cmd(&handed, "clip", &dir.join("inproc"), "in-process", &id);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("[[handover]]"), "{}", stderr(&o));
}

/// In real time the plant tells the first controller at the hand-over step, keeps the clock
/// with plant.on_miss until the next one answers its Hello, and records both.
#[test]
fn a_handover_works_in_real_time() {
    handover_in_real_time("iceoryx2");
}

/// The same over Zenoh, where the first controller's liveliness token may still be alive when
/// the next one's Hello is taken: its disappearance afterwards is not the new one's loss.
#[test]
fn a_handover_works_in_real_time_over_zenoh() {
    handover_in_real_time("zenoh");
}

fn handover_in_real_time(transport: &str) {
    let _alone = wall_clock_alone();
    let (dir, id) = scratch(&format!("ho-rt-{transport}"));
    // A controller counts as lost only after half a second without commands: the test is
    // about the hand-over, and a stall of this shared machine (several ms, seen in CI) must
    // not turn into a loss and a third controller span (nor, with the rules for mostly late
    // commands off, a share of late steps).
    let mut edits = vec![("lost_after = 20 ", "lost_after = 500 ")];
    edits.extend(LOAD_RULES_OFF);
    let text = paper_text_with(&edits);
    let cfg = dir.join("handed.toml");
    std::fs::write(
        &cfg,
        format!("{text}\n[[handover]]\nat = 1.0\ncontroller = \"reconstruct\"\n"),
    )
    .unwrap();
    let out = dir.join("out");
    let o = cosim(&[
        "run",
        "--config",
        cfg.to_str().unwrap(),
        "--controller",
        "clip",
        "--mode",
        "realtime",
        "--transport",
        transport,
        "--out",
        out.to_str().unwrap(),
        "--run-id",
        &id,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = summary(&out);
    assert_eq!(s["status"], "ok", "{s}");
    assert_eq!(s["steps"], 2000);
    assert_eq!(
        s["realtime"]["controller_lost_at"],
        serde_json::json!([]),
        "{s}"
    );
    let c = s["controllers"].as_array().unwrap();
    assert_eq!(c.len(), 2, "{s}");
    assert_eq!(c[0], serde_json::json!({"name": "clip", "from_step": 0}));
    assert_eq!(c[1]["name"], "reconstruct", "{s}");
    let from = c[1]["from_step"].as_u64().unwrap();
    assert!((1000..2000).contains(&from), "{s}");
    let events = String::from_utf8(read(&out.join("events.log"))).unwrap();
    assert!(events.contains("step 1000: hand-over"), "{events}");
}

/// A hand-over that is not at a step, or after the end, is refused by name before anything
/// starts.
#[test]
fn a_bad_handover_is_refused_by_name() {
    let (dir, id) = scratch("ho-bad");
    for (extra, want) in [
        (
            "[[handover]]\nat = 0.0005\ncontroller = \"clip\"\n",
            "handover[0].at",
        ),
        (
            "[[handover]]\nat = 5.0\ncontroller = \"clip\"\n",
            "handover[0].at",
        ),
        ("[[handover]]\nat = 1.0\n", "handover[0]"),
        (
            "[[handover]]\nat = 1.0\ncontroller = \"nolimit-x\"\n",
            "nolimit-x",
        ),
    ] {
        let cfg = dir.join("bad.toml");
        let text = std::fs::read_to_string(paper_toml()).unwrap();
        std::fs::write(&cfg, format!("{text}\n{extra}")).unwrap();
        let out = dir.join("out");
        let o = run_cmd(&cfg, "clip", &out, "iceoryx2", &id);
        assert!(!o.status.success(), "{extra}");
        assert!(stderr(&o).contains(want), "{extra}: {}", stderr(&o));
        assert!(!out.exists(), "nothing written for {extra}");
    }
}
