//! `log.csv`, the file format: a header of column names ([`csv_header`]) and one row per
//! logged step, every f64 in its shortest text that parses back to the same number (Rust's
//! `Display`), so a log read back ([`read_log`]) gives the recorded values exactly. Written by
//! [`CsvLog`] as the run goes, in whole rows: a disk that fills leaves the log ending on its
//! last whole row.

use std::fs::File;
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};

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
///
/// Rows are gathered in a buffer of whole rows and written with `write(2)` directly, so the
/// writer always knows how far the file holds whole rows. When a write fails (a full disk, a
/// quota), the file is truncated back to the end of the last row written whole, the error
/// names the file, and the log takes no further row: it ends on a whole row, with no gap.
#[derive(Debug)]
pub struct CsvLog {
    file: File,
    path: PathBuf,
    /// Whole rows not yet written, each ending in `\n`.
    buf: Vec<u8>,
    line: String,
    /// Bytes of the file, all of them whole rows (and the header).
    written: u64,
    /// The step of the last row the file holds whole, if any.
    last_step: Option<u64>,
    /// The step of the last row in `buf`.
    buffered_step: Option<u64>,
    /// The error that ended the log: its kind and text, repeated to every later call.
    failed: Option<(std::io::ErrorKind, String)>,
}

/// Rows are written once this many bytes of them are buffered (and at every flush).
const CSV_BUFFER: usize = 8 << 10;

impl CsvLog {
    /// Creates the log at `path` (a new file; an existing one is an error) for n joints, m task
    /// coordinates and r null coordinates, and writes its header.
    pub fn create(path: &Path, n: usize, m: usize, r: usize) -> std::io::Result<Self> {
        let file = create_file(path)?;
        let mut buf = Vec::with_capacity(CSV_BUFFER + (16 << 10));
        buf.extend_from_slice(csv_header(n, m, r).as_bytes());
        buf.push(b'\n');
        let mut log = Self {
            file,
            path: path.to_owned(),
            buf,
            line: String::with_capacity(1024),
            written: 0,
            last_step: None,
            buffered_step: None,
            failed: None,
        };
        log.write_out()?;
        Ok(log)
    }

    /// The error that ended the log, again.
    fn failure(&self) -> Option<std::io::Error> {
        self.failed
            .as_ref()
            .map(|(kind, text)| std::io::Error::new(*kind, text.clone()))
    }

    /// Writes the buffered rows. On an error, truncates the file back to its last whole row,
    /// keeps the error (every later call returns it) and returns it naming the file.
    fn write_out(&mut self) -> std::io::Result<()> {
        if let Some(e) = self.failure() {
            return Err(e);
        }
        let mut done = 0;
        let result = loop {
            if done == self.buf.len() {
                break Ok(());
            }
            match self.file.write(&self.buf[done..]) {
                Ok(0) => break Err(std::io::Error::from(std::io::ErrorKind::WriteZero)),
                Ok(k) => done += k,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => break Err(e),
            }
        };
        match result {
            Ok(()) => {
                self.written += done as u64;
                self.last_step = self.buffered_step.or(self.last_step);
                self.buf.clear();
                Ok(())
            }
            Err(e) => Err(self.fail(e, done)),
        }
    }

    /// Ends the log after a write of `buf` failed with `e` once `done` of its bytes were
    /// written: cuts the file back to the last row written whole.
    fn fail(&mut self, e: std::io::Error, done: usize) -> std::io::Error {
        let whole = self.buf[..done]
            .iter()
            .rposition(|&b| b == b'\n')
            .map_or(0, |i| i + 1);
        if whole > 0 {
            // The step of the last row written whole: the first cell of the line that ends
            // at `whole` (none when that line is the header).
            let start = self.buf[..whole - 1]
                .iter()
                .rposition(|&b| b == b'\n')
                .map_or(0, |i| i + 1);
            let first = self.buf[start..whole].split(|&b| b == b',').next();
            if let Some(step) = first
                .and_then(|c| std::str::from_utf8(c).ok())
                .and_then(|c| c.parse::<u64>().ok())
            {
                self.last_step = Some(step);
            }
        }
        let keep = self.written + whole as u64;
        let ends = match (self.file.set_len(keep), self.last_step) {
            (Ok(()), Some(step)) => format!("it ends on the row of step {step}"),
            (Ok(()), None) => "it holds no row".to_string(),
            (Err(t), _) => format!("and cutting it back to its last whole row failed: {t}"),
        };
        self.written = keep;
        let text = format!("{}: {e}; {ends}", self.path.display());
        self.failed = Some((e.kind(), text.clone()));
        std::io::Error::new(e.kind(), text)
    }
}

impl Recorder for CsvLog {
    fn record(&mut self, rec: &StepRecord, write_row: bool) -> std::io::Result<()> {
        if let Some(e) = self.failure() {
            return Err(e);
        }
        if write_row {
            format_row(&mut self.line, rec);
            self.buf.extend_from_slice(self.line.as_bytes());
            self.buf.push(b'\n');
            self.buffered_step = Some(rec.step);
            if self.buf.len() >= CSV_BUFFER {
                self.write_out()?;
            }
        }
        Ok(())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.write_out()
    }
}

/// A log dropped without [`Recorder::flush`] still writes its rows (and loses the error).
impl Drop for CsvLog {
    fn drop(&mut self) {
        let _ = self.write_out();
    }
}

/// A `log.csv` read back: the column names and every row. Every cell is a number (`NaN`
/// and `inf` as the log writes them included); a row with fewer cells than the header is
/// kept as it is (readers that need a column say so), and a last line without its line end
/// (a writer killed mid-row) is left out.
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

/// The largest `log.csv` [`read_log`] reads: 2 GiB, about 30 simulated minutes of the
/// Panda arm logged at 1 kHz (64 cells, 1.1 kB a row), which take about 1 GB of memory read
/// back. A longer run is read back thinned (`output.log_every`).
pub const MAX_LOG_BYTES: u64 = 2 << 30;

/// Reads the `log.csv` at `path`, a regular file of at most [`MAX_LOG_BYTES`]: a FIFO, a
/// device or a symbolic link in its place is refused without waiting on it
/// ([`cosim_common::formats::open_read_back`]). Errors name the file, and for a cell that is
/// not a number its line and column.
pub fn read_log(path: &Path) -> Result<LogTable, String> {
    let at = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
    let file = cosim_common::formats::open_read_back(path, MAX_LOG_BYTES).map_err(|e| at(&e))?;
    // One byte past the bound tells a file that grew past it from one that ends there.
    let mut reader = BufReader::with_capacity(64 << 10, file.take(MAX_LOG_BYTES + 1));
    let mut read = 0u64;
    let mut line = String::with_capacity(1024);
    let mut next_line = |line: &mut String| -> Result<bool, String> {
        line.clear();
        let k = reader.read_line(line).map_err(|e| at(&e))?;
        read += k as u64;
        if read > MAX_LOG_BYTES {
            return Err(at(&format!(
                "grew past {MAX_LOG_BYTES} bytes while being read; at most that many are read"
            )));
        }
        Ok(k > 0)
    };
    if !next_line(&mut line)? {
        return Err(at(&"empty log"));
    }
    let columns: Vec<String> = strip_line_end(&line)
        .split(',')
        .map(str::to_owned)
        .collect();
    let mut rows = Vec::new();
    let mut number = 1usize;
    while next_line(&mut line)? {
        number += 1;
        if !line.ends_with('\n') {
            // Cut short: its last cell may have lost digits and still parse.
            break;
        }
        let mut row = Vec::with_capacity(columns.len());
        for (c, cell) in strip_line_end(&line).split(',').enumerate() {
            let Some(name) = columns.get(c) else {
                let cells = strip_line_end(&line).split(',').count();
                return Err(at(&format!(
                    "line {number} has {cells} cells, the header {}",
                    columns.len()
                )));
            };
            let value = cell.parse::<f64>().map_err(|_| {
                at(&format!(
                    "line {number}, column {name}: {cell:?} is not a number"
                ))
            })?;
            row.push(value);
        }
        rows.push(row);
    }
    Ok(LogTable { columns, rows })
}

/// `line` without its `\n` or `\r\n`.
fn strip_line_end(line: &str) -> &str {
    let line = line.strip_suffix('\n').unwrap_or(line);
    line.strip_suffix('\r').unwrap_or(line)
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
        std::fs::remove_dir_all(&dir).ok();
    }

    /// A recording edited by hand: the error names the file, the line and the column, not a
    /// NaN found later. `NaN` and `inf` as the log writes them are numbers.
    #[test]
    fn a_cell_that_is_no_number_is_an_error_naming_its_line_and_column() {
        let dir = temp_dir("csv-garbage");
        let garbage = dir.join(LOG_FILE);
        std::fs::write(&garbage, "step,t,q1\n0,0,NaN\n1,0.001,inf\n2,0.002,hello\n").unwrap();
        let e = read_log(&garbage).unwrap_err();
        assert!(e.contains(&garbage.display().to_string()), "{e}");
        assert!(
            e.contains("line 4") && e.contains("q1") && e.contains("hello"),
            "{e}"
        );

        let long = dir.join("long.csv");
        std::fs::write(&long, "step,t\n0,0,7\n").unwrap();
        let e = read_log(&long).unwrap_err();
        assert!(e.contains("line 2") && e.contains("3 cells"), "{e}");

        let ok = dir.join("ok.csv");
        std::fs::write(&ok, "step,t,q1\n0,0,NaN\n1,0.001,-inf\n").unwrap();
        let t = read_log(&ok).unwrap();
        assert!(t.rows[0][2].is_nan() && t.rows[1][2] == f64::NEG_INFINITY);
        std::fs::remove_dir_all(&dir).ok();
    }

    /// A log whose writer was killed mid-row: the rows before it are read, the cut one is
    /// left out (its last cell may have lost digits and still parse).
    #[test]
    fn a_last_row_cut_short_is_left_out() {
        let dir = temp_dir("csv-cut");
        let cut = dir.join(LOG_FILE);
        std::fs::write(&cut, "step,t,q1\n0,0,0.5\n1,0.001,0.2").unwrap();
        let t = read_log(&cut).unwrap();
        assert_eq!(t.rows, vec![vec![0.0, 0.0, 0.5]]);
        std::fs::remove_dir_all(&dir).ok();
    }

    /// `cosim replay` and the figures read a recording back: a FIFO in its place is refused
    /// at once rather than waited on for ever, and a link is not followed.
    #[test]
    fn reading_back_a_fifo_or_a_link_in_place_of_the_log_is_refused_at_once() {
        let dir = temp_dir("csv-fifo");
        let fifo = dir.join(LOG_FILE);
        nix::unistd::mkfifo(&fifo, nix::sys::stat::Mode::from_bits_truncate(0o600)).unwrap();
        let e = read_log(&fifo).unwrap_err();
        assert!(
            e.contains("log.csv") && e.contains("not a regular file"),
            "{e}"
        );

        let target = dir.join("elsewhere.csv");
        std::fs::write(&target, "step,t\n0,0\n").unwrap();
        let link = dir.join("linked.csv");
        std::os::unix::fs::symlink(&target, &link).unwrap();
        let e = read_log(&link).unwrap_err();
        assert!(
            e.contains("linked.csv") && e.contains("symbolic link"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
