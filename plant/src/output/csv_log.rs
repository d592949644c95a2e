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
/// (m each), `vnull`, `vnull_d` (r each), `saturated,task_not_held,task_residual`, then the
/// allocation columns `task_scale,allocation_iterations,applied_task_residual,
/// applied_null_degradation` (added after the others so that readers by position keep working).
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
    cols.extend(ALLOCATION_COLUMNS.map(String::from));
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
    let _ = write!(
        line,
        ",{},{},{},{}",
        rec.task_scale, rec.iterations, rec.applied_task_residual, rec.applied_null_degradation
    );
}

/// The last columns of `log.csv`: what the controller's torque allocation reported (task scale,
/// iterations) and what the applied torque cost, from the plant's model.
pub const ALLOCATION_COLUMNS: [&str; 4] = [
    "task_scale",
    "allocation_iterations",
    "applied_task_residual",
    "applied_null_degradation",
];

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

    /// The columns `names`, in that order, decimated uniformly to at most `max_points`
    /// samples each. An error names the first column that is missing.
    pub fn named_series(&self, names: &[&str], max_points: usize) -> Result<Vec<Vec<f64>>, String> {
        let stride = self.rows.len().div_ceil(max_points.max(1)).max(1);
        names
            .iter()
            .map(|name| {
                self.column(name)
                    .map(|i| self.series(i, stride))
                    .ok_or(format!("no column {name}"))
            })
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::output::test_support::temp_dir;

    #[test]
    fn the_header_names_every_column_in_row_order() {
        assert_eq!(
            csv_header(2, 2, 1),
            "step,t,q1,q2,qd1,qd2,tau_raw1,tau_raw2,tau_cmd1,tau_cmd2,tau1,tau2,\
             p1,p2,p_d1,p_d2,v1,v2,v_d1,v_d2,vnull1,vnull_d1,saturated,task_not_held,\
             task_residual,task_scale,allocation_iterations,applied_task_residual,\
             applied_null_degradation"
        );
        assert_eq!(
            csv_header(1, 1, 0),
            "step,t,q1,qd1,tau_raw1,tau_cmd1,tau1,p1,p_d1,v1,v_d1,saturated,task_not_held,\
             task_residual,task_scale,allocation_iterations,applied_task_residual,\
             applied_null_degradation"
        );
    }

    /// Values whose text is easy to get wrong: more digits than `{:.15}` keeps, the extremes
    /// of the range, subnormals, negative zero and the non-finite ones.
    const AWKWARD: [f64; 12] = [
        0.1 + 0.2,
        -1.0 / 3.0,
        std::f64::consts::PI,
        1e-300,
        f64::MIN_POSITIVE,
        5e-324,
        f64::MAX,
        -0.0,
        1.0 / 7.0,
        f64::NAN,
        f64::INFINITY,
        f64::NEG_INFINITY,
    ];

    /// A record of 2 joints, 2 task and 1 null coordinates whose every value is one of
    /// [`AWKWARD`], shifted by `k`.
    fn awkward(k: usize) -> StepRecord {
        let mut next = k;
        let mut take = || {
            next += 1;
            AWKWARD[next % AWKWARD.len()]
        };
        let mut r = StepRecord::new(2, 2, 1);
        r.step = k as u64;
        r.t = take();
        for arr in [
            &mut r.q,
            &mut r.qd,
            &mut r.tau_raw,
            &mut r.tau_cmd,
            &mut r.tau,
        ] {
            arr[..2].iter_mut().for_each(|x| *x = take());
        }
        for arr in [&mut r.p, &mut r.p_d, &mut r.v, &mut r.v_d] {
            arr[..2].iter_mut().for_each(|x| *x = take());
        }
        r.vnull[0] = take();
        r.vnull_d[0] = take();
        r.saturated = 0b10;
        r.task_not_held = k % 2 == 1;
        r.task_residual = take();
        r.task_scale = take();
        r.iterations = 7 * k as u32;
        r.applied_task_residual = take();
        r.applied_null_degradation = take();
        r
    }

    /// The cells of `r` in column order, gathered field by field.
    fn cells(r: &StepRecord) -> Vec<f64> {
        let mut v = vec![r.step as f64, r.t];
        for arr in [&r.q, &r.qd, &r.tau_raw, &r.tau_cmd, &r.tau] {
            v.extend_from_slice(&arr[..2]);
        }
        for arr in [&r.p, &r.p_d, &r.v, &r.v_d] {
            v.extend_from_slice(&arr[..2]);
        }
        v.extend([r.vnull[0], r.vnull_d[0], f64::from(r.saturated)]);
        v.extend([f64::from(u8::from(r.task_not_held)), r.task_residual]);
        v.extend([r.task_scale, f64::from(r.iterations)]);
        v.extend([r.applied_task_residual, r.applied_null_degradation]);
        v
    }

    /// Every value written reads back to the same bits (NaN as NaN), and only the rows asked
    /// for are written.
    #[test]
    fn a_logged_row_reads_back_to_the_same_bits() {
        let dir = temp_dir("csv-round-trip");
        let path = dir.join(LOG_FILE);
        let mut log = CsvLog::create(&path, 2, 2, 1).unwrap();
        let records: Vec<StepRecord> = (0..AWKWARD.len()).map(awkward).collect();
        for (k, r) in records.iter().enumerate() {
            log.record(r, k != 3).unwrap();
        }
        log.flush().unwrap();
        let table = read_log(&path).unwrap();
        assert_eq!(table.columns.join(","), csv_header(2, 2, 1));
        let written: Vec<&StepRecord> = records.iter().filter(|r| r.step != 3).collect();
        assert_eq!(table.rows.len(), written.len());
        for (row, r) in table.rows.iter().zip(written) {
            let want = cells(r);
            assert_eq!(row.len(), want.len(), "step {}", r.step);
            for (c, (got, want)) in row.iter().zip(&want).enumerate() {
                let same = got.to_bits() == want.to_bits() || (got.is_nan() && want.is_nan());
                assert!(
                    same,
                    "step {}, column {}: wrote {want:?}, read {got:?}",
                    r.step, table.columns[c]
                );
            }
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    /// The figure's series take every `stride`-th row, the stride being the smallest that
    /// keeps at most `max_points`; a short row reads NaN; a missing column is named.
    #[test]
    fn figure_series_are_decimated_uniformly_and_a_missing_column_is_named() {
        let columns = csv_header(1, 1, 1).split(',').map(str::to_owned).collect();
        let mut rows: Vec<Vec<f64>> = (0..10)
            .map(|k| {
                let mut row = vec![k as f64; 15];
                row[1] = k as f64 * 0.5;
                row
            })
            .collect();
        rows[8].truncate(3);
        let table = LogTable { columns, rows };
        let s = table.figure_series(3).unwrap();
        // ceil(10 / 3) = 4: rows 0, 4 and 8.
        assert_eq!(s.t, [0.0, 2.0, 4.0]);
        assert_eq!(s.tau.len(), 1);
        assert_eq!(s.tau[0][..2], [0.0, 4.0]);
        assert!(s.tau[0][2].is_nan(), "row 8 has no tau1 cell");
        assert_eq!(
            (s.v.len(), s.v_d.len(), s.vnull.len(), s.vnull_d.len()),
            (1, 1, 1, 1)
        );
        assert_eq!(table.figure_series(100).unwrap().t.len(), 10);

        let mut no_vd = table.clone();
        let i = no_vd.column("v_d1").unwrap();
        no_vd.columns[i] = "other".into();
        assert_eq!(no_vd.figure_series(3).unwrap_err(), "no column v_d1");
    }

    #[test]
    fn reading_a_missing_or_empty_log_is_an_error_that_names_the_file() {
        let dir = temp_dir("csv-bad");
        let missing = dir.join("missing.csv");
        let e = read_log(&missing).unwrap_err();
        assert!(e.contains("missing.csv"), "{e}");
        let empty = dir.join("empty.csv");
        std::fs::write(&empty, "").unwrap();
        let e = read_log(&empty).unwrap_err();
        assert!(e.contains("empty.csv") && e.contains("empty log"), "{e}");
        let garbage = dir.join("garbage.csv");
        std::fs::write(&garbage, "step,t\n1,x\n").unwrap();
        let t = read_log(&garbage).unwrap();
        assert_eq!(t.rows[0][0], 1.0);
        assert!(
            t.rows[0][1].is_nan(),
            "a cell that is no number reads as NaN"
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
