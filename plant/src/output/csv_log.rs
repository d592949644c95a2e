//! `log.csv`, the file format: a header of column names ([`csv_header`]) and one row per
//! logged step, every f64 in its shortest text that parses back to the same number (Rust's
//! `Display`), so a log read back ([`read_log`]) gives the recorded values exactly. Written by
//! [`CsvLog`] as the run goes.

use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::Path;

use super::{Recorder, StepRecord};
use crate::out_dir::create_file;

/// Name of the log in a run's output directory.
pub const LOG_FILE: &str = "log.csv";

/// The `log.csv` column names for n joints, m task coordinates and r null coordinates:
/// `step,t`, then `q1..qn`, `qd`, `tau_raw`, `tau_cmd`, `tau` (n each), `p`, `p_d`, `v`, `v_d`
/// (m each), `vnull`, `vnull_d` (r each), `saturated,task_not_held,task_residual`.
pub fn csv_header(n: usize, m: usize, r: usize) -> String {
    let mut cols = vec!["step".to_string(), "t".to_string()];
    for prefix in [
        "q", "qd", "tau_raw", "tau_cmd", "tau", "p", "p_d", "v", "v_d",
    ] {
        let count = if prefix.starts_with('p') || prefix.starts_with('v') {
            m
        } else {
            n
        };
        cols.extend((1..=count).map(|i| format!("{prefix}{i}")));
    }
    cols.extend((1..=r).map(|i| format!("vnull{i}")));
    cols.extend((1..=r).map(|i| format!("vnull_d{i}")));
    cols.push("saturated".into());
    cols.push("task_not_held".into());
    cols.push("task_residual".into());
    cols.join(",")
}

/// Writes the row of `rec` (without the line end) into `line`, which is cleared first; with a
/// buffer of sufficient capacity this allocates nothing.
pub fn format_row(line: &mut String, rec: &StepRecord) {
    use std::fmt::Write as _;
    let (n, m, r) = (rec.n, rec.m, rec.r);
    line.clear();
    // Writing into a String cannot fail.
    let _ = write!(line, "{},{}", rec.step, rec.t);
    for arr in [&rec.q, &rec.qd, &rec.tau_raw, &rec.tau_cmd, &rec.tau] {
        for x in &arr[..n] {
            let _ = write!(line, ",{x}");
        }
    }
    for arr in [&rec.p, &rec.p_d, &rec.v, &rec.v_d] {
        for x in &arr[..m] {
            let _ = write!(line, ",{x}");
        }
    }
    for x in rec.vnull[..r].iter().chain(&rec.vnull_d[..r]) {
        let _ = write!(line, ",{x}");
    }
    let _ = write!(
        line,
        ",{},{},{}",
        rec.saturated,
        u8::from(rec.task_not_held),
        rec.task_residual
    );
}

/// Writes `log.csv`: the header when created, then the row of every step recorded with
/// `write_row`.
#[derive(Debug)]
pub struct CsvLog {
    out: BufWriter<File>,
    line: String,
}

impl CsvLog {
    /// Creates the log at `path` (a new file; an existing one is an error) for n joints, m task
    /// coordinates and r null coordinates, and writes its header.
    pub fn create(path: &Path, n: usize, m: usize, r: usize) -> std::io::Result<Self> {
        let mut out = BufWriter::new(create_file(path)?);
        writeln!(out, "{}", csv_header(n, m, r))?;
        Ok(Self {
            out,
            line: String::with_capacity(1024),
        })
    }
}

impl Recorder for CsvLog {
    fn record(&mut self, rec: &StepRecord, write_row: bool) -> std::io::Result<()> {
        if write_row {
            format_row(&mut self.line, rec);
            writeln!(self.out, "{}", self.line)?;
        }
        Ok(())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}

/// A `log.csv` read back: the column names and every row. A cell that is not a number (a
/// line cut short by a crash) reads as NaN, a missing cell is absent from its row.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LogTable {
    /// Column names, as in the header.
    pub columns: Vec<String>,
    /// One entry per row, one value per cell.
    pub rows: Vec<Vec<f64>>,
}

/// The series a run's figure shows, read from its log: everything indexed
/// `[component][sample]`, samples paired with `t`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LogSeries {
    /// Time, s.
    pub t: Vec<f64>,
    /// Applied torque per joint, N·m.
    pub tau: Vec<Vec<f64>>,
    /// Task velocity per coordinate.
    pub v: Vec<Vec<f64>>,
    /// Desired task velocity per coordinate.
    pub v_d: Vec<Vec<f64>>,
    /// Null velocity per component, rad/s.
    pub vnull: Vec<Vec<f64>>,
    /// Desired null velocity per component, rad/s.
    pub vnull_d: Vec<Vec<f64>>,
}

impl LogTable {
    /// The index of the column `name`.
    pub fn column(&self, name: &str) -> Option<usize> {
        self.columns.iter().position(|c| c == name)
    }

    /// How many columns `prefix1`, `prefix2`, … there are, counting from 1 until one is
    /// missing (e.g. `tau` gives the number of joints).
    pub fn count(&self, prefix: &str) -> usize {
        (1..)
            .take_while(|i| self.column(&format!("{prefix}{i}")).is_some())
            .count()
    }

    /// Column `index` of the rows `0, stride, 2·stride, …` (NaN where a row is short).
    fn series(&self, index: usize, stride: usize) -> Vec<f64> {
        self.rows
            .iter()
            .step_by(stride)
            .map(|row| row.get(index).copied().unwrap_or(f64::NAN))
            .collect()
    }

    /// The figure's series (time, applied torques, task and null velocities, actual and
    /// desired), decimated uniformly to at most `max_points` samples each. An error names the
    /// first column that is missing.
    pub fn figure_series(&self, max_points: usize) -> Result<LogSeries, String> {
        let stride = self.rows.len().div_ceil(max_points.max(1)).max(1);
        let col = |name: String| {
            self.column(&name)
                .map(|i| self.series(i, stride))
                .ok_or(format!("no column {name}"))
        };
        let group = |prefix: &str, count: usize| {
            (1..=count)
                .map(|i| col(format!("{prefix}{i}")))
                .collect::<Result<Vec<_>, _>>()
        };
        let (n, m, r) = (self.count("tau"), self.count("v"), self.count("vnull"));
        Ok(LogSeries {
            t: col("t".into())?,
            tau: group("tau", n)?,
            v: group("v", m)?,
            v_d: group("v_d", m)?,
            vnull: group("vnull", r)?,
            vnull_d: group("vnull_d", r)?,
        })
    }
}

/// Reads the `log.csv` at `path`. Errors name the file.
pub fn read_log(path: &Path) -> Result<LogTable, String> {
    let file = File::open(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut lines = BufReader::new(file).lines();
    let header = lines
        .next()
        .ok_or(format!("{}: empty log", path.display()))?
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let rows = lines
        .map(|l| {
            l.map(|l| {
                l.split(',')
                    .map(|x| x.parse().unwrap_or(f64::NAN))
                    .collect()
            })
            .map_err(|e| format!("{}: {e}", path.display()))
        })
        .collect::<Result<_, _>>()?;
    Ok(LogTable {
        columns: header.split(',').map(str::to_owned).collect(),
        rows,
    })
}
