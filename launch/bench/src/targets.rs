//! The performance targets as data, and how a report is judged against them
//! (docs/performance.md explains where each comes from).

use crate::cases::{PANDA_POSE, PAPER_ARM};
use crate::report::{BenchReport, FnRow, TargetRow};

/// Two-process steps per second with the launcher's default options, at least, as a fraction
/// of the in-process rate (the plant recording only step times).
pub const MIN_RATE_TO_IN_PROCESS: f64 = 0.5;

/// The same with `log.csv` written on both sides of the comparison.
pub const MIN_LOG_RATE_TO_IN_PROCESS: f64 = 0.9;

/// Steps per second, at least, of a pair blocking with both processes on one CPU.
pub const MIN_ONE_CPU_RATE: f64 = 80_000.0;

/// N pairs at once on C CPUs deliver at least this times min(N, C) the runs per second of one.
pub const MIN_MANY_SCALING: f64 = 0.8;

/// A bound on the median of one row of the steps section.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepTarget {
    /// Arm of the row.
    pub arm: &'static str,
    /// Name of the row.
    pub row: &'static str,
    /// The bound on the median, ns.
    pub bound_ns: f64,
    /// Whether the median must stay below the bound (a published figure to beat) rather than
    /// at or below it (a budget).
    pub strict: bool,
    /// The target as the report states it.
    pub text: &'static str,
}

/// Bounds on single rows of the steps section: budgets of the controller and plant steps,
/// then the RK4 step figures that Pinocchio and MuJoCo publish for a 3R and a 7-DOF arm.
pub const STEP_TARGETS: [StepTarget; 6] = [
    StepTarget {
        arm: PAPER_ARM,
        row: "controller reconstruct, saturated",
        bound_ns: 2000.0,
        strict: false,
        text: "controller step (KDC + reconstruction, saturated) ≤ 2 µs, paper arm",
    },
    StepTarget {
        arm: PAPER_ARM,
        row: "plant RK4 step",
        bound_ns: 1000.0,
        strict: false,
        text: "plant RK4 step ≤ 1 µs, paper arm",
    },
    StepTarget {
        arm: PAPER_ARM,
        row: "plant RK4 step",
        bound_ns: 1400.0,
        strict: true,
        text: "plant RK4 step < Pinocchio's 1.4 µs, paper arm",
    },
    StepTarget {
        arm: PAPER_ARM,
        row: "plant RK4 step",
        bound_ns: 3300.0,
        strict: true,
        text: "plant RK4 step < MuJoCo's 3.3 µs, paper arm",
    },
    StepTarget {
        arm: PANDA_POSE,
        row: "plant RK4 step",
        bound_ns: 3700.0,
        strict: true,
        text: "plant RK4 step < Pinocchio's 3.7 µs, 7-DOF arm",
    },
    StepTarget {
        arm: PANDA_POSE,
        row: "plant RK4 step",
        bound_ns: 6000.0,
        strict: true,
        text: "plant RK4 step < MuJoCo's 6.0 µs, 7-DOF arm",
    },
];

/// The slowest kinematically decomposed controller step of the 7-DOF arm (either task space,
/// saturated or not), at most, ns.
pub const MAX_7DOF_CONTROLLER_NS: f64 = 8000.0;

/// `cosim paper` end to end, median wall time at most, s.
pub const MAX_PAPER_S: f64 = 1.0;

/// How far a measured scaling exponent may exceed the algorithm's before the growth counts as
/// worse than it.
pub const GROWTH_SLACK: f64 = 0.25;

fn find_fn<'a>(rows: &'a [FnRow], arm: &str, name: &str) -> Option<&'a FnRow> {
    rows.iter().find(|r| r.arm == arm && r.name == name)
}

fn us(ns: f64) -> String {
    format!("{:.2} µs", ns * 1e-3)
}

/// The targets that `r` has figures for, met or missed, in the order of the report.
pub fn evaluate(r: &BenchReport) -> Vec<TargetRow> {
    let mut t = Vec::new();
    let pct = |x: f64| format!("{:.0} %", 100.0 * x);
    let default_row = |recorder: &str| {
        r.defaults
            .iter()
            .find(|x| x.transport.contains("default options") && x.recorder == recorder)
    };
    for (recorder, bound, with) in [
        ("times", MIN_RATE_TO_IN_PROCESS, ""),
        (
            "log.csv",
            MIN_LOG_RATE_TO_IN_PROCESS,
            ", both writing log.csv",
        ),
    ] {
        if let Some(x) = default_row(recorder) {
            t.push(TargetRow {
                target: format!(
                    "two-process rate with default options ≥ {} of in-process{with}",
                    pct(bound)
                ),
                measured: format!(
                    "{} of the steps/s ({} from medians; {}, CPUs {})",
                    pct(x.ratio_to_in_process),
                    pct(x.median_ratio_to_in_process),
                    x.wait,
                    x.cpus
                ),
                met: x.ratio_to_in_process >= bound,
            });
        }
    }
    if let Some(x) = r
        .defaults
        .iter()
        .find(|x| x.transport.contains("--wait block"))
    {
        t.push(TargetRow {
            target: format!(
                "block, both processes on one CPU ≥ {:.0} k steps/s",
                MIN_ONE_CPU_RATE * 1e-3
            ),
            measured: format!("{:.1} k steps/s (CPUs {})", x.per_second * 1e-3, x.cpus),
            met: x.per_second >= MIN_ONE_CPU_RATE,
        });
    }
    // The pairs one launcher starts are bounded by the CPUs; the rows with more pairs at once
    // than CPUs show what sharing costs and are not judged.
    for x in r.many.iter().filter(|x| x.pairs > 1 && x.at_once <= x.cpus) {
        let bound = MIN_MANY_SCALING * x.pairs.min(x.cpus) as f64;
        t.push(TargetRow {
            target: format!(
                "{} pairs, at most {} at once, on {} CPUs ≥ {bound:.1} × the runs/s of one",
                x.pairs, x.at_once, x.cpus
            ),
            measured: format!("{:.2} ×", x.speedup),
            met: x.speedup >= bound,
        });
    }
    for s in &STEP_TARGETS {
        if let Some(c) = find_fn(&r.steps, s.arm, s.row) {
            let m = c.stats.median_ns;
            t.push(TargetRow {
                target: s.text.into(),
                measured: us(m),
                met: if s.strict {
                    m < s.bound_ns
                } else {
                    m <= s.bound_ns
                },
            });
        }
    }
    if let Some(c) = r
        .steps
        .iter()
        .filter(|x| {
            x.arm.starts_with("panda-like")
                && x.name.starts_with("controller ")
                && x.name != "controller resolved-acceleration"
        })
        .max_by(|a, b| a.stats.median_ns.total_cmp(&b.stats.median_ns))
    {
        t.push(TargetRow {
            target: format!(
                "controller step ≤ {} µs, 7-DOF arm (slowest KDC row)",
                MAX_7DOF_CONTROLLER_NS * 1e-3
            ),
            measured: format!(
                "{} ({}, {})",
                us(c.stats.median_ns),
                c.name.trim_start_matches("controller "),
                c.arm
            ),
            met: c.stats.median_ns <= MAX_7DOF_CONTROLLER_NS,
        });
    }
    if let Some(p) = &r.paper {
        t.push(TargetRow {
            target: format!("`cosim paper` end to end ≤ {MAX_PAPER_S} s"),
            measured: format!("{:.2} s (median of {})", p.median_s, p.wall_s.len()),
            met: p.median_s <= MAX_PAPER_S,
        });
    }
    for s in &r.scaling {
        t.push(TargetRow {
            target: format!("{}: growth ≤ O(n^{})", s.name, s.expected),
            measured: format!(
                "n^{:.2} (n = 7..28), n^{:.2} (n ≥ 14)",
                s.exponent_7_28, s.exponent_large
            ),
            met: s.exponent_7_28.max(s.exponent_large) <= s.expected + GROWTH_SLACK,
        });
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::{Machine, ManyRow, PaperRow, ScalingRow, TransportRow};
    use crate::timing::Stats;

    fn stats(median_ns: f64) -> Stats {
        Stats {
            count: 1,
            median_ns,
            p99_ns: median_ns,
            mean_ns: median_ns,
        }
    }

    fn report() -> BenchReport {
        BenchReport {
            date: String::new(),
            command: String::new(),
            machine: Machine {
                cpus: 2,
                cpu_model: String::new(),
                kernel: String::new(),
                pinning: true,
            },
            scenario: String::new(),
            lockstep: vec![],
            defaults: vec![],
            many: vec![],
            breakdown: vec![],
            pingpong: vec![],
            steps: vec![],
            scaling: vec![],
            paper: None,
            targets: vec![],
        }
    }

    fn lockstep(wait: &str, ratio: f64) -> TransportRow {
        TransportRow {
            transport: "2 processes, default options".into(),
            wait: wait.into(),
            cpus: "0 / 1".into(),
            recorder: "times".into(),
            stats: stats(1.0),
            per_second: 1.0,
            ratio_to_in_process: ratio,
            median_ratio_to_in_process: ratio,
        }
    }

    #[test]
    fn every_step_target_states_its_own_bound() {
        for s in &STEP_TARGETS {
            let bound = format!("{} µs", s.bound_ns * 1e-3);
            let bound_1 = format!("{:.1} µs", s.bound_ns * 1e-3);
            assert!(
                s.text.contains(&bound) || s.text.contains(&bound_1),
                "{}",
                s.text
            );
            assert!(
                s.text.contains(if s.strict { " < " } else { " ≤ " }),
                "{}",
                s.text
            );
        }
    }

    #[test]
    fn a_report_without_figures_has_no_targets() {
        assert!(evaluate(&report()).is_empty());
    }

    #[test]
    fn a_bound_to_beat_is_missed_when_only_equalled() {
        let mut r = report();
        r.steps.push(FnRow {
            arm: PAPER_ARM.into(),
            name: "plant RK4 step".into(),
            stats: stats(1000.0),
        });
        let t = evaluate(&r);
        assert_eq!(t.len(), 3, "{t:?}");
        assert!(t[0].met, "1 µs meets the budget of 1 µs: {t:?}");
        assert!(t[1].met && t[2].met, "{t:?}");
        r.steps[0].stats = stats(1400.0);
        let t = evaluate(&r);
        assert!(!t[0].met && !t[1].met && t[2].met, "{t:?}");
    }

    #[test]
    fn the_rate_targets_judge_the_default_options_with_and_without_the_log() {
        let mut r = report();
        let mut logged = lockstep("hybrid", 0.95);
        logged.recorder = "log.csv".into();
        r.defaults = vec![lockstep("hybrid", 0.4), logged];
        let t = evaluate(&r);
        assert_eq!(t.len(), 2, "{t:?}");
        assert!(t[0].target.contains("default options ≥ 50 %"), "{t:?}");
        assert!(!t[0].met, "40 % is below 50 %");
        assert!(
            t[1].target
                .contains("≥ 90 % of in-process, both writing log.csv"),
            "{t:?}"
        );
        assert!(t[1].met, "95 % is above 90 %");
    }

    #[test]
    fn one_cpu_and_many_runs_targets_use_their_bounds() {
        let mut r = report();
        let mut one = lockstep("block", 0.2);
        one.transport = "2 processes, --wait block (one CPU)".into();
        one.per_second = 79_999.0;
        r.defaults = vec![one];
        let many = |pairs, at_once, speedup| ManyRow {
            pairs,
            at_once,
            cpus: 2,
            steps_per_run: 20_000,
            wall_s: vec![1.0],
            median_s: 1.0,
            runs_per_s: speedup,
            speedup,
        };
        r.many = vec![
            many(1, 1, 1.0),
            many(2, 2, 1.61),
            many(8, 2, 1.59),
            many(8, 8, 0.6),
        ];
        let t = evaluate(&r);
        assert_eq!(t.len(), 3, "{t:?}");
        assert!(t[0].target.contains("≥ 80 k steps/s") && !t[0].met, "{t:?}");
        assert!(
            t[1].target
                .contains("2 pairs, at most 2 at once, on 2 CPUs ≥ 1.6 ×"),
            "{t:?}"
        );
        assert!(t[1].met, "{t:?}");
        assert!(
            t[2].target
                .contains("8 pairs, at most 2 at once, on 2 CPUs ≥ 1.6 ×"),
            "{t:?}"
        );
        assert!(!t[2].met, "{t:?}");
    }

    #[test]
    fn paper_and_growth_targets_use_their_bounds() {
        let mut r = report();
        r.paper = Some(PaperRow {
            wall_s: vec![1.2],
            median_s: 1.2,
        });
        r.scaling.push(ScalingRow {
            name: "M(q), CRBA".into(),
            points: vec![],
            exponent_7_28: 2.2,
            exponent_large: 2.0,
            expected: 2.0,
        });
        let t = evaluate(&r);
        assert_eq!(t[0].target, "`cosim paper` end to end ≤ 1 s");
        assert!(!t[0].met);
        assert_eq!(t[1].target, "M(q), CRBA: growth ≤ O(n^2)");
        assert!(t[1].met, "2.2 is within the slack of 2: {t:?}");
    }
}
