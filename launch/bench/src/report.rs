//! What `cosim bench` reports: the rows of every section, the machine, the targets; and the
//! report as Markdown tables.

use std::fmt::Write as _;

use serde::Serialize;
use time::OffsetDateTime;

use crate::timing::Stats;

/// One row of the lockstep or ping-pong table.
#[derive(Debug, Clone, Serialize)]
pub struct TransportRow {
    /// `in-process` or `iceoryx2`.
    pub transport: String,
    /// Waiting strategy (`-` in process).
    pub wait: String,
    /// The CPUs the processes were pinned to: `plant / controller`, or one CPU for a single
    /// child; `-` when not pinned.
    pub cpus: String,
    /// What the plant records per step: `times` (only the step times) or `log.csv`.
    pub recorder: String,
    /// Per-step (or per-round-trip) times.
    pub stats: Stats,
    /// Steps (or round trips) per second, from the mean.
    pub per_second: f64,
    /// `per_second` over the in-process row with the same pinning and recorder.
    pub ratio_to_in_process: f64,
    /// The same ratio from the medians (in-process median over this row's median), which
    /// rare long preemptions of a shared machine do not move.
    pub median_ratio_to_in_process: f64,
}

/// Where the median step of a lockstep row goes.
#[derive(Debug, Clone, Serialize)]
pub struct BreakdownRow {
    /// `in-process` or `iceoryx2, 2 processes`.
    pub transport: String,
    /// Waiting strategy (`-` in process).
    pub wait: String,
    /// Whether the processes were pinned.
    pub pinned: bool,
    /// Median step, ns.
    pub step_ns: f64,
    /// Median time the plant is busy per step (command in → next state out), ns.
    pub plant_ns: f64,
    /// Median time the controller is busy per step (state in → command out), ns; in process,
    /// the step less the plant's part.
    pub controller_ns: f64,
    /// The step less both: moving the two messages and waking up, ns.
    pub transport_ns: f64,
}

/// Many lockstep pairs at once, each placed as `cosim run --wait block` places it.
#[derive(Debug, Clone, Serialize)]
pub struct ManyRow {
    /// Pairs run.
    pub pairs: usize,
    /// Most pairs running at one time (the next starts when one has finished).
    pub at_once: usize,
    /// CPUs this process may use.
    pub cpus: usize,
    /// Steps of each pair's run.
    pub steps_per_run: usize,
    /// Wall time from the first start to the last exit, per round, s (sorted).
    pub wall_s: Vec<f64>,
    /// Median of `wall_s`, s.
    pub median_s: f64,
    /// Runs per second: `pairs` over the median wall time.
    pub runs_per_s: f64,
    /// `runs_per_s` over that of one pair.
    pub speedup: f64,
}

/// A function timed in this process.
#[derive(Debug, Clone, Serialize)]
pub struct FnRow {
    /// The arm (and task space) it ran on.
    pub arm: String,
    /// What was timed.
    pub name: String,
    /// Per-call time over batches of calls (median and p99 of the batch means).
    pub stats: Stats,
}

/// One quantity of the scaling study.
#[derive(Debug, Clone, Serialize)]
pub struct ScalingRow {
    /// What was timed.
    pub name: String,
    /// (n, median ns per call).
    pub points: Vec<(usize, f64)>,
    /// Least-squares exponent p of t ∝ nᵖ over n = 7..=28.
    pub exponent_7_28: f64,
    /// The same over n ≥ 14 (closest to the asymptotic growth).
    pub exponent_large: f64,
    /// The exponent the algorithm should have.
    pub expected: f64,
}

/// `cosim paper` end to end.
#[derive(Debug, Clone, Serialize)]
pub struct PaperRow {
    /// Wall time of each run, s.
    pub wall_s: Vec<f64>,
    /// Median wall time, s.
    pub median_s: f64,
}

/// One performance target with the figure measured against it.
#[derive(Debug, Clone, Serialize)]
pub struct TargetRow {
    /// The target.
    pub target: String,
    /// The measured figure.
    pub measured: String,
    /// Met or not.
    pub met: bool,
}

/// The machine the benchmark ran on.
#[derive(Debug, Clone, Serialize)]
pub struct Machine {
    /// CPUs available to this process.
    pub cpus: usize,
    /// `model name` from /proc/cpuinfo.
    pub cpu_model: String,
    /// Kernel release.
    pub kernel: String,
    /// Whether processes can be pinned to two CPUs (the pinned rows need it).
    pub pinning: bool,
}

/// Everything one `cosim bench` invocation measured.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    /// UTC date and time of the start.
    pub date: String,
    /// The command line.
    pub command: String,
    /// The machine.
    pub machine: Machine,
    /// Configuration and controller of the lockstep runs, and steps per run.
    pub scenario: String,
    /// Whole lockstep runs (times only, then with `log.csv`).
    pub lockstep: Vec<TransportRow>,
    /// The launcher's default placement and one-CPU blocking against in-process.
    pub defaults: Vec<TransportRow>,
    /// Many pairs at once.
    pub many: Vec<ManyRow>,
    /// Where the time of a lockstep step goes.
    pub breakdown: Vec<BreakdownRow>,
    /// The transport alone.
    pub pingpong: Vec<TransportRow>,
    /// Per-step work on the paper's arm and the Panda-like 7-DOF arm.
    pub steps: Vec<FnRow>,
    /// Cost growth with n.
    pub scaling: Vec<ScalingRow>,
    /// `cosim paper` end to end.
    pub paper: Option<PaperRow>,
    /// The performance targets, met or missed.
    pub targets: Vec<TargetRow>,
}

/// This machine: CPUs, CPU model and kernel; whether pinning is possible, as the caller found.
pub fn machine(pinning: bool) -> Machine {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let cpu_model = cpuinfo
        .lines()
        .find_map(|l| {
            l.strip_prefix("model name")
                .and_then(|r| r.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into());
    Machine {
        cpus: std::thread::available_parallelism().map_or(1, usize::from),
        cpu_model,
        kernel: std::fs::read_to_string("/proc/sys/kernel/osrelease")
            .map(|s| s.trim().to_string())
            .unwrap_or_else(|_| "unknown".into()),
        pinning,
    }
}

/// `t` as `YYYY-MM-DD hh:mm UTC`.
pub fn utc_minute(t: OffsetDateTime) -> String {
    let t = t.to_offset(time::UtcOffset::UTC);
    format!(
        "{:04}-{:02}-{:02} {:02}:{:02} UTC",
        t.year(),
        u8::from(t.month()),
        t.day(),
        t.hour(),
        t.minute()
    )
}

/// The current UTC date and time, `YYYY-MM-DD hh:mm UTC`.
pub fn utc_now() -> String {
    utc_minute(OffsetDateTime::now_utc())
}

/// A GitHub-flavoured Markdown table, unpadded: a header, the alignment row (`---` or
/// `---:`), one line per row, and a blank line after it.
struct Table {
    head: Vec<String>,
    right: Vec<bool>,
    body: String,
}

impl Table {
    /// Columns as (header, right-aligned).
    fn new<S: Into<String>>(columns: impl IntoIterator<Item = (S, bool)>) -> Self {
        let (head, right) = columns.into_iter().map(|(h, r)| (h.into(), r)).unzip();
        Self {
            head,
            right,
            body: String::new(),
        }
    }

    fn row(&mut self, cells: impl IntoIterator<Item = String>) {
        self.body.push_str(&line(cells));
    }

    fn render(&self, s: &mut String) {
        s.push_str(&line(self.head.iter().cloned()));
        s.push('|');
        for &r in &self.right {
            s.push_str(if r { "---:|" } else { "---|" });
        }
        s.push('\n');
        s.push_str(&self.body);
        s.push('\n');
    }
}

/// `| a | b |`; an empty cell is `| |`.
fn line(cells: impl IntoIterator<Item = String>) -> String {
    let mut s = String::from("|");
    for c in cells {
        if c.is_empty() {
            s.push_str(" |");
        } else {
            let _ = write!(s, " {c} |");
        }
    }
    s.push('\n');
    s
}

/// µs with two decimals, from ns.
fn us(ns: f64) -> String {
    format!("{:.2}", ns * 1e-3)
}

fn yes_no(b: bool) -> String {
    if b { "yes" } else { "no" }.into()
}

fn transport_table(s: &mut String, rows: &[TransportRow], unit: &str, ratio: bool) {
    let mut t = Table::new([
        ("transport".to_string(), false),
        ("wait".into(), false),
        ("CPUs (plant / controller)".into(), false),
        ("plant records".into(), false),
        ("median [µs]".into(), true),
        ("p99 [µs]".into(), true),
        (format!("{unit}/s"), true),
        ("ratio to in-process (rates)".into(), true),
        ("ratio (medians)".into(), true),
    ]);
    for x in rows {
        let (rates, medians) = if ratio {
            (
                format!("{:.0} %", 100.0 * x.ratio_to_in_process),
                format!("{:.0} %", 100.0 * x.median_ratio_to_in_process),
            )
        } else {
            ("–".into(), "–".into())
        };
        t.row([
            x.transport.clone(),
            x.wait.clone(),
            x.cpus.clone(),
            x.recorder.clone(),
            us(x.stats.median_ns),
            us(x.stats.p99_ns),
            format!("{:.0}", x.per_second),
            rates,
            medians,
        ]);
    }
    t.render(s);
}

/// The report as Markdown: a heading with the date, command and machine, then one table per
/// section that has rows, then the targets.
pub fn render_markdown(r: &BenchReport) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "## cosim bench, {}\n", r.date);
    let _ = writeln!(s, "Command: `{}`  ", r.command);
    let _ = writeln!(
        s,
        "Machine: {} CPUs, {}, Linux {}{}\n",
        r.machine.cpus,
        r.machine.cpu_model,
        r.machine.kernel,
        if r.machine.pinning {
            ""
        } else {
            " (fewer than two CPUs: no pinned rows)"
        }
    );
    if !r.lockstep.is_empty() {
        let _ = writeln!(s, "### Whole lockstep runs\n\n{}.\n", r.scenario);
        transport_table(&mut s, &r.lockstep, "steps", true);
    }
    if !r.defaults.is_empty() {
        let _ = writeln!(
            s,
            "### The launcher's defaults (placement as `cosim run` chooses it)\n\n{}.\n",
            r.scenario
        );
        transport_table(&mut s, &r.defaults, "steps", true);
    }
    if !r.many.is_empty() {
        many_table(&mut s, &r.many);
    }
    if !r.breakdown.is_empty() {
        breakdown_table(&mut s, &r.breakdown);
    }
    if !r.pingpong.is_empty() {
        let _ = writeln!(
            s,
            "### Transport alone (state → command round trip, peer answers at once)\n"
        );
        transport_table(&mut s, &r.pingpong, "round trips", false);
    }
    if !r.steps.is_empty() {
        steps_table(&mut s, &r.steps);
    }
    if !r.scaling.is_empty() {
        scaling_table(&mut s, &r.scaling);
    }
    if let Some(p) = &r.paper {
        paper_table(&mut s, p);
    }
    if !r.targets.is_empty() {
        targets_table(&mut s, &r.targets);
    }
    s
}

/// The section of many runs at once, with its heading.
fn many_table(s: &mut String, rows: &[ManyRow]) {
    let _ = writeln!(
        s,
        "### Many runs (each pair placed as `cosim run --wait block` places it)\n"
    );
    let mut t = Table::new([
        ("pairs", true),
        ("at once", true),
        ("CPUs", true),
        ("steps per run", true),
        ("median wall [s]", true),
        ("runs/s", true),
        ("× one pair", true),
    ]);
    for x in rows {
        t.row([
            x.pairs.to_string(),
            x.at_once.to_string(),
            x.cpus.to_string(),
            x.steps_per_run.to_string(),
            format!("{:.3}", x.median_s),
            format!("{:.2}", x.runs_per_s),
            format!("{:.2}", x.speedup),
        ]);
    }
    t.render(s);
}

/// The section of where a lockstep step goes, with its heading.
fn breakdown_table(s: &mut String, rows: &[BreakdownRow]) {
    let _ = writeln!(
        s,
        "### Where a lockstep step goes (medians [µs]; each side timed between its receive and its send)\n"
    );
    let mut t = Table::new([
        ("transport", false),
        ("wait", false),
        ("pinned", false),
        ("step", true),
        ("plant busy", true),
        ("controller busy", true),
        ("transport and waking", true),
    ]);
    for x in rows {
        t.row([
            x.transport.clone(),
            x.wait.clone(),
            yes_no(x.pinned),
            us(x.step_ns),
            us(x.plant_ns),
            us(x.controller_ns),
            us(x.transport_ns),
        ]);
    }
    t.render(s);
}

/// The section of per-step work per arm, with its heading.
fn steps_table(s: &mut String, rows: &[FnRow]) {
    let _ = writeln!(
        s,
        "### Per-step work per arm (median and p99 of batch means)\n"
    );
    let mut t = Table::new([
        ("arm", false),
        ("step", false),
        ("median [µs]", true),
        ("p99 [µs]", true),
    ]);
    for x in rows {
        t.row([
            x.arm.clone(),
            x.name.clone(),
            us(x.stats.median_ns),
            us(x.stats.p99_ns),
        ]);
    }
    t.render(s);
}

/// The scaling section, with its heading: one column per n any quantity was timed at.
fn scaling_table(s: &mut String, rows: &[ScalingRow]) {
    let _ = writeln!(
        s,
        "### Scaling with n, planar chains (median per call [µs]; exponent p of t ∝ nᵖ)\n"
    );
    let mut ns: Vec<usize> = rows
        .iter()
        .flat_map(|x| x.points.iter().map(|p| p.0))
        .collect();
    ns.sort_unstable();
    ns.dedup();
    let mut columns = vec![("quantity".to_string(), false)];
    columns.extend(ns.iter().map(|n| (format!("n = {n}"), true)));
    columns.extend([
        ("p (n = 7..28)".into(), true),
        ("p (n ≥ 14)".into(), true),
        ("expected".into(), true),
    ]);
    let mut t = Table::new(columns);
    for x in rows {
        let mut cells = vec![x.name.clone()];
        cells.extend(ns.iter().map(|n| {
            x.points
                .iter()
                .find(|p| p.0 == *n)
                .map_or("–".into(), |p| us(p.1))
        }));
        cells.extend([
            format!("{:.2}", x.exponent_7_28),
            format!("{:.2}", x.exponent_large),
            x.expected.to_string(),
        ]);
        t.row(cells);
    }
    t.render(s);
}

/// The section of `cosim paper` end to end, with its heading.
fn paper_table(s: &mut String, p: &PaperRow) {
    let _ = writeln!(
        s,
        "### `cosim paper` end to end (three scenarios, six processes, figures)\n"
    );
    let mut t = Table::new([("runs", true), ("median [s]", true), ("each [s]", false)]);
    let each: Vec<String> = p.wall_s.iter().map(|w| format!("{w:.3}")).collect();
    t.row([
        p.wall_s.len().to_string(),
        format!("{:.3}", p.median_s),
        each.join(", "),
    ]);
    t.render(s);
}

/// The targets, met or missed, with their heading.
fn targets_table(s: &mut String, rows: &[TargetRow]) {
    let _ = writeln!(s, "### Targets\n");
    let mut t = Table::new([("target", false), ("measured", false), ("", false)]);
    for x in rows {
        t.row([
            x.target.clone(),
            x.measured.clone(),
            if x.met { "met" } else { "missed" }.into(),
        ]);
    }
    t.render(s);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats(median_ns: f64) -> Stats {
        Stats {
            count: 10,
            median_ns,
            p99_ns: 2.0 * median_ns,
            mean_ns: median_ns,
        }
    }

    fn empty_report() -> BenchReport {
        BenchReport {
            date: "2024-02-29 23:59 UTC".into(),
            command: "cosim bench".into(),
            machine: Machine {
                cpus: 2,
                cpu_model: "test CPU".into(),
                kernel: "6.0".into(),
                pinning: true,
            },
            scenario: "paper.toml".into(),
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

    #[test]
    fn dates_are_civil_utc_minutes() {
        // 2024-02-29 23:59:30 UTC, a leap day.
        let t = OffsetDateTime::from_unix_timestamp(1_709_251_170).unwrap();
        assert_eq!(utc_minute(t), "2024-02-29 23:59 UTC");
        let there = t.to_offset(time::UtcOffset::from_hms(2, 0, 0).unwrap());
        assert_eq!(utc_minute(there), "2024-02-29 23:59 UTC");
        assert_eq!(utc_now().len(), "2026-01-01 00:00 UTC".len());
    }

    #[test]
    fn tables_align_numbers_right_and_leave_empty_cells_empty() {
        let mut t = Table::new([("a", false), ("b", true), ("", false)]);
        t.row(["x".to_string(), "1.00".into(), "".into()]);
        let mut s = String::new();
        t.render(&mut s);
        assert_eq!(s, "| a | b | |\n|---|---:|---|\n| x | 1.00 | |\n\n");
    }

    #[test]
    fn an_empty_report_has_only_its_heading() {
        let md = render_markdown(&empty_report());
        assert_eq!(
            md,
            "## cosim bench, 2024-02-29 23:59 UTC\n\nCommand: `cosim bench`  \n\
             Machine: 2 CPUs, test CPU, Linux 6.0\n\n"
        );
    }

    #[test]
    fn the_report_has_a_table_for_each_section_with_rows() {
        let mut r = empty_report();
        r.machine.pinning = false;
        r.lockstep.push(TransportRow {
            transport: "in-process".into(),
            wait: "-".into(),
            cpus: "-".into(),
            recorder: "times".into(),
            stats: stats(2000.0),
            per_second: 500_000.0,
            ratio_to_in_process: 1.0,
            median_ratio_to_in_process: 1.0,
        });
        r.steps.push(FnRow {
            arm: "paper-3r".into(),
            name: "plant RK4 step".into(),
            stats: stats(1234.0),
        });
        r.scaling.push(ScalingRow {
            name: "M(q), CRBA".into(),
            points: vec![(3, 100.0), (7, 400.0)],
            exponent_7_28: 1.98,
            exponent_large: f64::NAN,
            expected: 2.0,
        });
        r.paper = Some(PaperRow {
            wall_s: vec![0.5, 0.4, 0.6],
            median_s: 0.5,
        });
        r.targets.push(TargetRow {
            target: "plant RK4 step ≤ 1 µs, paper arm".into(),
            measured: "1.23 µs".into(),
            met: false,
        });
        r.defaults.push(TransportRow {
            transport: "2 processes, default options".into(),
            wait: "hybrid".into(),
            cpus: "0 / 1".into(),
            recorder: "log.csv".into(),
            stats: stats(4000.0),
            per_second: 250_000.0,
            ratio_to_in_process: 0.5,
            median_ratio_to_in_process: 0.5,
        });
        r.many.push(ManyRow {
            pairs: 4,
            at_once: 2,
            cpus: 2,
            steps_per_run: 20000,
            wall_s: vec![0.2, 0.25, 0.3],
            median_s: 0.25,
            runs_per_s: 16.0,
            speedup: 1.9,
        });
        let md = render_markdown(&r);
        assert!(
            md.contains(" (fewer than two CPUs: no pinned rows)\n"),
            "{md}"
        );
        assert!(
            md.contains("| in-process | - | - | times | 2.00 | 4.00 | 500000 | 100 % | 100 % |\n"),
            "{md}"
        );
        assert!(
            md.contains("| 2 processes, default options | hybrid | 0 / 1 | log.csv | 4.00 | 8.00 | 250000 | 50 % | 50 % |\n"),
            "{md}"
        );
        assert!(
            md.contains("| 4 | 2 | 2 | 20000 | 0.250 | 16.00 | 1.90 |\n"),
            "{md}"
        );
        assert!(
            md.contains("| paper-3r | plant RK4 step | 1.23 | 2.47 |\n"),
            "{md}"
        );
        assert!(
            md.contains("| quantity | n = 3 | n = 7 | p (n = 7..28) | p (n ≥ 14) | expected |\n|---|---:|---:|---:|---:|---:|\n| M(q), CRBA | 0.10 | 0.40 | 1.98 | NaN | 2 |\n"),
            "{md}"
        );
        assert!(md.contains("| 3 | 0.500 | 0.500, 0.400, 0.600 |\n"), "{md}");
        assert!(
            md.contains("| plant RK4 step ≤ 1 µs, paper arm | 1.23 µs | missed |\n"),
            "{md}"
        );
        assert!(!md.contains("### Transport alone"), "{md}");
        assert!(!md.contains("### Where a lockstep step goes"), "{md}");
    }
}
