//! `cosim bench` runs end to end with real child processes and writes a well-formed report.
//! Only the shape of the report is checked: figures are measurements, never asserted here
//! (performance targets live in docs/performance.md, measured by the benchmarks themselves).

use std::process::Command;

#[test]
fn bench_runs_and_writes_json_and_markdown() {
    let dir = std::env::temp_dir().join(format!("cosim-bench-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let json = dir.join("bench.json");
    let md = dir.join("bench.md");
    let o = Command::new(env!("CARGO_BIN_EXE_cosim"))
        .args([
            "bench",
            "--only",
            "lockstep,breakdown,pingpong,steps",
            "--reps",
            "1",
            "--wait",
            "spin,block",
            "--pin",
            "off",
            "--pingpong-trips",
            "300",
            "--fn-time",
            "0.01",
            "--work-dir",
        ])
        .arg(dir.join("work"))
        .arg("--json")
        .arg(&json)
        .arg("--markdown")
        .arg(&md)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("### Whole lockstep runs"), "{stdout}");
    assert_eq!(std::fs::read_to_string(&md).unwrap(), stdout);
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows = v["lockstep"].as_array().unwrap();
    // In process, then one row per strategy.
    assert_eq!(rows.len(), 3, "{rows:?}");
    assert_eq!(rows[0]["transport"], "in-process");
    assert_eq!(rows[1]["wait"], "spin");
    assert_eq!(rows[2]["wait"], "block");
    for r in rows {
        // 2000 steps per run, the first of each run has no predecessor to be timed from.
        assert_eq!(r["stats"]["count"], 1999, "{r}");
        assert!(r["stats"]["median_ns"].as_f64().unwrap() > 0.0, "{r}");
        assert!(r["per_second"].as_f64().unwrap() > 0.0, "{r}");
    }
    assert_eq!(v["breakdown"].as_array().unwrap().len(), 3);
    assert_eq!(v["pingpong"].as_array().unwrap().len(), 3);
    assert_eq!(v["pingpong"][1]["stats"]["count"], 300);
    let steps = v["steps"].as_array().unwrap();
    // Every arm has the dynamics, the RK4 step and the saturated reconstruction.
    for arm in [
        "paper-3r",
        "panda-like, pose (m = 6, r = 1)",
        "panda-like, position (m = 3, r = 4)",
    ] {
        for name in [
            "RNEA (inverse dynamics)",
            "M(q), CRBA",
            "forward dynamics (prepare + solve)",
            "plant RK4 step",
            "controller clip, unsaturated",
            "controller reconstruct, saturated",
        ] {
            assert!(
                steps.iter().any(|r| r["arm"] == arm
                    && r["name"] == name
                    && r["stats"]["median_ns"].as_f64().unwrap() > 0.0),
                "{arm}: {name}: {steps:?}"
            );
        }
    }
    assert!(stdout.contains("| panda-like, pose (m = 6, r = 1) | plant RK4 step |"));
    let targets = v["targets"].as_array().unwrap();
    assert!(
        targets
            .iter()
            .any(|t| t["target"].as_str().unwrap().contains("7-DOF")),
        "{targets:?}"
    );
    assert!(v["machine"]["cpus"].as_u64().unwrap() >= 1);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_defaults_and_many_runs_sections_report_every_row_and_their_targets() {
    let dir = std::env::temp_dir().join(format!("cosim-bench-many-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let json = dir.join("bench.json");
    let o = Command::new(env!("CARGO_BIN_EXE_cosim"))
        .args([
            "bench",
            "--only",
            "defaults,many",
            "--reps",
            "1",
            "--work-dir",
        ])
        .arg(dir.join("work"))
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("### The launcher's defaults"), "{stdout}");
    assert!(stdout.contains("### Many runs"), "{stdout}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows = v["defaults"].as_array().unwrap();
    let what: Vec<_> = rows
        .iter()
        .map(|r| format!("{} {}", r["transport"], r["recorder"]))
        .collect();
    assert_eq!(
        what,
        [
            "\"in-process\" \"times\"",
            "\"2 processes, default options\" \"times\"",
            "\"2 processes, --wait block (one CPU)\" \"times\"",
            "\"in-process\" \"log.csv\"",
            "\"2 processes, default options\" \"log.csv\"",
        ]
    );
    // --wait block puts both processes on one CPU.
    let one = &rows[2]["cpus"].as_str().unwrap();
    let (p, c) = one.split_once(" / ").expect("plant / controller CPUs");
    assert_eq!(p, c, "{one}");
    for r in rows {
        assert_eq!(r["stats"]["count"], 1999, "{r}");
    }
    let cpus = v["machine"]["cpus"].as_u64().unwrap() as usize;
    let many = v["many"].as_array().unwrap();
    let mut counts = vec![1, cpus, 2 * cpus, 4 * cpus];
    counts.dedup();
    let at_once: Vec<(usize, usize)> = many
        .iter()
        .map(|r| {
            (
                r["pairs"].as_u64().unwrap() as usize,
                r["at_once"].as_u64().unwrap() as usize,
            )
        })
        .collect();
    let mut expect: Vec<(usize, usize)> = counts.iter().map(|&n| (n, n.min(cpus))).collect();
    expect.extend(counts.iter().filter(|&&n| n > cpus).map(|&n| (n, n)));
    assert_eq!(at_once, expect);
    for r in many {
        assert_eq!(r["steps_per_run"], 20000, "{r}");
        assert!(r["runs_per_s"].as_f64().unwrap() > 0.0, "{r}");
    }
    assert_eq!(many[0]["speedup"], 1.0);
    let targets: Vec<String> = v["targets"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["target"].as_str().unwrap().to_string())
        .collect();
    for t in [
        "two-process rate with default options ≥ 50 % of in-process",
        "≥ 90 % of in-process, both writing log.csv",
        "block, both processes on one CPU ≥ 80 k steps/s",
    ] {
        assert!(targets.iter().any(|x| x.contains(t)), "{t}: {targets:?}");
    }
    let judged = targets
        .iter()
        .filter(|t| t.contains("pairs, at most"))
        .count();
    assert_eq!(judged, counts.len() - 1, "{targets:?}");
    let _ = std::fs::remove_dir_all(&dir);
}
