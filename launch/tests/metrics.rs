//! The task errors of `summary.json` are measured against the configured task: for the
//! built-in laws, whose reported targets are the configured task bit for bit, they equal the
//! errors recomputed from the log's own `p`/`p_d` columns.

mod common;

use common::*;

fn rms_and_max(e: &[f64]) -> (f64, f64) {
    let rms = (e.iter().map(|x| x * x).sum::<f64>() / e.len() as f64).sqrt();
    (rms, e.iter().copied().fold(0.0, f64::max))
}

#[test]
fn the_built_in_laws_report_exactly_the_configured_task_and_the_summary_measures_against_it() {
    for (config, lin) in [
        ("configs/paper.toml", 2),
        ("configs/panda.toml", 3),
        ("configs/panda-pose.toml", 3),
    ] {
        let (dir, id) = scratch("metrics");
        let out = dir.join("out");
        let o = run_cmd(
            &workspace().join(config),
            "reconstruct",
            &out,
            "in-process",
            &id,
        );
        assert!(o.status.success(), "{config}: {}", stderr(&o));
        let s = summary(&out);
        assert_eq!(s["errors_against"], "configured task", "{config}");
        assert_eq!(s["reported_target_differs_steps"], 0, "{config}");
        let log = out.join("log.csv");
        let cols = |name: &str| -> Vec<Vec<f64>> {
            (1..=lin)
                .map(|i| column(&log, &format!("{name}{i}")))
                .collect()
        };
        let (p, p_d) = (cols("p"), cols("p_d"));
        let e: Vec<f64> = (0..p[0].len())
            .map(|k| {
                (0..lin)
                    .map(|i| (p[i][k] - p_d[i][k]).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
            .collect();
        let (rms, max) = rms_and_max(&e);
        let got = &s["position_error"];
        assert!(
            (got["rms"].as_f64().unwrap() - rms).abs() <= 1e-12 * (1.0 + rms)
                && (got["max"].as_f64().unwrap() - max).abs() <= 1e-12 * (1.0 + max),
            "{config}: summary {got}, from the log rms {rms} max {max}"
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
