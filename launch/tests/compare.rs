//! `cosim compare`: the four allocators on the scenario that breaks one-shot redistribution,
//! side by side, with the counts the table adds checked against the logs themselves.

mod common;

use common::*;

#[test]
fn four_allocators_on_the_tight_4r_arm_are_tabulated_and_drawn_side_by_side() {
    let (dir, _) = scratch("compare");
    let out = dir.join("out");
    let config = workspace().join("configs/planar-4r-tight.toml");
    let o = cosim(&[
        "compare",
        "--config",
        config.to_str().unwrap(),
        "--transport",
        "in-process",
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let md = std::fs::read_to_string(out.join("compare.md")).unwrap();
    let (tracking, allocation) = md
        .split_once("## Torque allocation")
        .expect("an allocation table");
    let table = |text: &str| -> Vec<Vec<String>> {
        text.lines()
            .filter(|l| l.starts_with("| ") && !l.starts_with("| controller"))
            .map(|l| {
                l.trim_matches('|')
                    .split('|')
                    .map(|c| c.trim().to_string())
                    .collect()
            })
            .collect()
    };
    let (rows, alloc) = (table(tracking), table(allocation));
    for t in [&rows, &alloc] {
        let names: Vec<&str> = t.iter().map(|r| r[0].as_str()).collect();
        assert_eq!(names, ["clip", "reconstruct", "sns", "qp"]);
    }
    // Steps commanded outside the limits, counted here from each log independently.
    let model = cosim_common::formats::config::RunConfig::from_file(&config)
        .unwrap()
        .model()
        .unwrap();
    let limits: Vec<_> = model.torque_limits().to_vec();
    let mut vel = std::collections::BTreeMap::new();
    for r in &rows {
        assert_eq!(r[1], "ok", "{r:?}");
        let run = out.join("runs").join(&r[0]);
        let n = model.dof();
        let outside = (1..=n)
            .map(|j| column(&run.join("log.csv"), &format!("tau_cmd{j}")))
            .collect::<Vec<_>>();
        let steps = outside[0].len();
        let count = (0..steps)
            .filter(|&k| {
                (0..n).all(|j| outside[j][k].is_finite())
                    && (0..n).any(|j| {
                        limits[j]
                            .is_some_and(|l| outside[j][k] < l.lower || outside[j][k] > l.upper)
                    })
            })
            .count();
        assert_eq!(r[8], count.to_string(), "{}", r[0]);
        // The allocation table's steps with s < 1 and largest task acceleration lost, from
        // the log's own columns.
        let a = alloc.iter().find(|a| a[0] == r[0]).unwrap();
        let scale = column(&run.join("log.csv"), "task_scale");
        let scaled = scale.iter().filter(|s| **s < 1.0).count();
        assert_eq!(a[3], scaled.to_string(), "{}", r[0]);
        let lost = column(&run.join("log.csv"), "applied_task_residual")
            .into_iter()
            .fold(0.0, f64::max);
        let shown: f64 = a[4].parse().unwrap();
        assert!(
            (shown - lost).abs() <= 1e-3 * lost.max(1e-9),
            "{}: {shown} vs {lost}",
            r[0]
        );
        let s = summary(&run);
        vel.insert(r[0].clone(), s["velocity_error"]["rms"].as_f64().unwrap());
    }
    // clip commands the nominal torque and leaves the clamping to the plant; the allocators
    // that bring it within the limits themselves never command outside them.
    assert!(rows[0][8].parse::<u64>().unwrap() > 0);
    assert_eq!(rows[2][8], "0");
    assert_eq!(rows[3][8], "0");
    // The scenario's point (docs/allocation.md): where redistribution overflows a second
    // joint, SNS and the QP track the task better than the one-shot reconstruction.
    assert!(
        vel["sns"] < vel["reconstruct"] && vel["qp"] < vel["reconstruct"],
        "{vel:?}"
    );
    // Only SNS scales the task; the others report s = 1 and show their loss as a residual.
    let scaled: Vec<&str> = alloc.iter().map(|a| a[3].as_str()).collect();
    assert_eq!(scaled[0], "0");
    assert!(scaled[2].parse::<u64>().unwrap() > 0, "{scaled:?}");
    assert_eq!(scaled[3], "0");
    // Compute times are reported by every built-in controller.
    for a in &alloc {
        assert!(a[7].parse::<f64>().unwrap() > 0.0, "{a:?}");
    }
    assert_eq!(&read(&out.join("comparison.png"))[1..4], b"PNG");
    assert_eq!(&read(&out.join("allocation.png"))[1..4], b"PNG");
    std::fs::remove_dir_all(&dir).ok();
}
