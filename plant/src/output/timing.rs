//! Real-time timing: `timing.csv` (one row per timed step: lateness, controller latency and
//! work, in µs) and the [`Histogram`]s of those figures whose quantiles go into
//! `summary.json`, kept by [`TimingRecorder`].

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use super::{Recorder, StepRecord, Timing};
use crate::out_dir::create_file;

/// Name of the timing table in a run's output directory.
pub const TIMING_FILE: &str = "timing.csv";

/// The header line of `timing.csv`.
pub const TIMING_HEADER: &str = "step,lateness_us,latency_us,busy_us";

/// A latency histogram of constant size: 0.1 µs bins up to 10 ms, then 10 µs bins up to 1 s,
/// and the maximum kept exactly. Quantiles are exact to the bin width.
#[derive(Debug, Clone, PartialEq)]
pub struct Histogram {
    fine: Vec<u64>,
    coarse: Vec<u64>,
    over: u64,
    count: u64,
    max: f64,
}

const FINE_BIN: f64 = 1e-7;
const FINE_BINS: usize = 100_000;
const COARSE_BIN: f64 = 1e-5;
const COARSE_BINS: usize = 100_000;

impl Default for Histogram {
    fn default() -> Self {
        Self {
            fine: vec![0; FINE_BINS],
            coarse: vec![0; COARSE_BINS],
            over: 0,
            count: 0,
            max: 0.0,
        }
    }
}

impl Histogram {
    /// Adds a duration in seconds (negative values count as 0; NaN is ignored).
    pub fn add(&mut self, x: f64) {
        if x.is_nan() {
            return;
        }
        let x = x.max(0.0);
        self.count += 1;
        self.max = self.max.max(x);
        let i = (x / FINE_BIN) as usize;
        if i < FINE_BINS {
            self.fine[i] += 1;
            return;
        }
        let j = (x / COARSE_BIN) as usize;
        if j < COARSE_BINS {
            self.coarse[j] += 1;
        } else {
            self.over += 1;
        }
    }

    /// Number of samples.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The q-quantile (0 ≤ q ≤ 1), s: the upper edge of the bin holding it (the maximum for
    /// q = 1); 0 when empty.
    pub fn quantile(&self, q: f64) -> f64 {
        if self.count == 0 {
            return 0.0;
        }
        if q >= 1.0 {
            return self.max;
        }
        let rank = ((q * self.count as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (i, c) in self.fine.iter().enumerate() {
            seen += c;
            if seen >= rank {
                return ((i + 1) as f64 * FINE_BIN).min(self.max);
            }
        }
        for (j, c) in self.coarse.iter().enumerate() {
            seen += c;
            if seen >= rank {
                return ((j + 1) as f64 * COARSE_BIN).min(self.max);
            }
        }
        self.max
    }

    /// Median, p99, p99.9 and maximum, s.
    pub fn stats(&self) -> QuantileStats {
        QuantileStats {
            count: self.count,
            median: self.quantile(0.5),
            p99: self.quantile(0.99),
            p999: self.quantile(0.999),
            max: self.max,
        }
    }

    /// Non-empty bins as (lower edge s, width s, count), for plotting.
    pub fn bins(&self) -> Vec<(f64, f64, u64)> {
        let mut out: Vec<(f64, f64, u64)> = Vec::new();
        for (i, &c) in self.fine.iter().enumerate() {
            if c > 0 {
                out.push((i as f64 * FINE_BIN, FINE_BIN, c));
            }
        }
        for (j, &c) in self.coarse.iter().enumerate() {
            if c > 0 {
                out.push((j as f64 * COARSE_BIN, COARSE_BIN, c));
            }
        }
        out
    }
}

/// Quantiles of a timing figure, s.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct QuantileStats {
    /// Number of samples.
    pub count: u64,
    /// Median (upper edge of its bin).
    pub median: f64,
    /// 99th percentile (upper edge of its bin).
    pub p99: f64,
    /// 99.9th percentile (upper edge of its bin).
    pub p999: f64,
    /// Largest sample, exact.
    pub max: f64,
}

/// The histograms of a real-time run.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TimingHistograms {
    /// Controller latency (state published → command received), s.
    pub latency: Histogram,
    /// Lateness of each step's start against its absolute deadline, s.
    pub lateness: Histogram,
    /// Work per step, s.
    pub busy: Histogram,
}

/// Writes `timing.csv` (created with the first timed step) and keeps the histograms of the
/// timed steps. Both are sized at the first timed step, so later steps allocate nothing.
#[derive(Debug)]
pub struct TimingRecorder {
    path: PathBuf,
    out: Option<BufWriter<File>>,
    histograms: Option<Box<TimingHistograms>>,
}

impl TimingRecorder {
    /// A recorder that will write `path` once a step is timed.
    pub fn new(path: PathBuf) -> Self {
        Self {
            path,
            out: None,
            histograms: None,
        }
    }

    /// The histograms so far; `None` before the first timed step.
    pub fn histograms(&self) -> Option<&TimingHistograms> {
        self.histograms.as_deref()
    }

    /// The histograms, ending the recorder.
    pub fn into_histograms(self) -> Option<TimingHistograms> {
        self.histograms.map(|h| *h)
    }
}

impl Recorder for TimingRecorder {
    fn record(&mut self, _rec: &StepRecord, _write_row: bool) -> std::io::Result<()> {
        Ok(())
    }

    fn timing(&mut self, t: &Timing) -> std::io::Result<()> {
        let out = match &mut self.out {
            Some(out) => out,
            None => {
                let mut out = BufWriter::new(create_file(&self.path)?);
                writeln!(out, "{TIMING_HEADER}")?;
                self.out.insert(out)
            }
        };
        let h = self.histograms.get_or_insert_with(Default::default);
        h.latency.add(t.latency);
        h.lateness.add(t.lateness);
        h.busy.add(t.busy);
        writeln!(
            out,
            "{},{},{},{}",
            t.step,
            t.lateness * 1e6,
            t.latency * 1e6,
            t.busy * 1e6
        )
    }

    fn flush(&mut self) -> std::io::Result<()> {
        match &mut self.out {
            Some(out) => out.flush(),
            None => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::output::test_support::temp_dir;

    /// The sample 50 ns, 150 ns, …, 99.95 µs (one per 0.1 µs bin, at its centre), 20.055 ms
    /// (the centre of a 10 µs bin) and 2 s (beyond the last bin), plus a negative value (counts as 0) and a
    /// NaN (ignored).
    fn known() -> Histogram {
        let mut h = Histogram::default();
        for k in 0..1000 {
            h.add((k as f64 + 0.5) * 1e-7);
        }
        h.add(20.055e-3);
        h.add(2.0);
        h.add(-1.0);
        h.add(f64::NAN);
        h
    }

    #[test]
    fn histogram_quantiles_are_the_upper_edge_of_the_bin_holding_the_rank() {
        let h = known();
        assert_eq!(h.count(), 1003);
        // Sorted: 0, then the 1000 fine samples, then 20.055 ms and 2 s.
        // Median: rank ceil(0.5 · 1003) = 502 is fine sample 500 (k = 500), bin [50, 50.1) µs.
        assert_eq!(h.quantile(0.5), 501.0 * 1e-7);
        // p99: rank 993 is k = 991.
        assert_eq!(h.quantile(0.99), 992.0 * 1e-7);
        // p99.9: rank ceil(1001.997) = 1002 is 20.055 ms, in the 10 µs bin [20.05, 20.06) ms.
        assert_eq!(h.quantile(0.999), 2006.0 * 1e-5);
        // The maximum is kept exactly, beyond the bins.
        assert_eq!(h.quantile(1.0), 2.0);
        assert_eq!(h.quantile(0.0), 1e-7, "the zero sample is in the first bin");
        let s = h.stats();
        assert_eq!((s.count, s.median, s.max), (1003, 501.0 * 1e-7, 2.0));
        assert_eq!(Histogram::default().stats(), QuantileStats::default());
    }

    #[test]
    fn histogram_bins_list_the_non_empty_ones_with_their_counts() {
        let bins = known().bins();
        // The zero sample shares bin 0 with the first fine sample; 2 s is in no bin.
        assert_eq!(bins.len(), 1000 + 1);
        assert_eq!(bins[0], (0.0, 1e-7, 2));
        assert_eq!(bins[1], (1e-7, 1e-7, 1));
        assert_eq!(bins[1000], (2005.0 * 1e-5, 1e-5, 1));
        assert_eq!(bins.iter().map(|b| b.2).sum::<u64>(), 1002);
    }

    #[test]
    fn timing_csv_has_one_row_per_timed_step_in_microseconds() {
        let dir = temp_dir("timing");
        let path = dir.join(TIMING_FILE);
        let mut t = TimingRecorder::new(path.clone());
        t.flush().unwrap();
        assert!(
            !path.exists() && t.histograms().is_none(),
            "nothing timed yet"
        );
        let steps = [(0, 2e-6, 3.5e-4, 4e-4), (1, 0.0, f64::NAN, 1.25e-4)];
        for (step, lateness, latency, busy) in steps {
            t.timing(&Timing {
                step,
                lateness,
                latency,
                busy,
            })
            .unwrap();
        }
        t.flush().unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let mut lines = text.lines();
        assert_eq!(lines.next(), Some(TIMING_HEADER));
        for (line, (step, lateness, latency, busy)) in lines.by_ref().zip(steps) {
            let cells: Vec<f64> = line.split(',').map(|c| c.parse().unwrap()).collect();
            assert_eq!(cells[0], step as f64);
            for (got, s) in cells[1..].iter().zip([lateness, latency, busy]) {
                let want = s * 1e6;
                assert!(
                    (got.is_nan() && want.is_nan()) || (got - want).abs() <= 1e-9 * want.abs(),
                    "{line}: {got} for {want} µs"
                );
            }
        }
        assert_eq!(lines.next(), None);
        let h = t.into_histograms().unwrap();
        assert_eq!(h.latency.count(), 1, "the NaN latency is no sample");
        assert_eq!((h.lateness.count(), h.busy.count()), (2, 2));
        assert_eq!(h.busy.quantile(1.0), 4e-4);
        std::fs::remove_dir_all(&dir).ok();
    }
}
