//! Timing functions in this process: calls in batches long enough for the clock, the batch
//! size chosen after a warm-up, every function visited in rounds; and the statistics of the
//! samples.

use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

/// Median, 99th percentile and mean of a sample, ns.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    /// Number of samples.
    pub count: usize,
    /// Median, ns.
    pub median_ns: f64,
    /// 99th percentile, ns.
    pub p99_ns: f64,
    /// Mean, ns.
    pub mean_ns: f64,
}

impl Stats {
    /// Statistics of `samples` (sorted in place). All zero for an empty sample.
    pub fn of(samples: &mut [f64]) -> Self {
        if samples.is_empty() {
            return Self {
                count: 0,
                median_ns: 0.0,
                p99_ns: 0.0,
                mean_ns: 0.0,
            };
        }
        samples.sort_by(f64::total_cmp);
        let q = |p: f64| samples[((samples.len() - 1) as f64 * p).round() as usize];
        Self {
            count: samples.len(),
            median_ns: q(0.5),
            p99_ns: q(0.99),
            mean_ns: samples.iter().sum::<f64>() / samples.len() as f64,
        }
    }

    /// Rate implied by the mean, 1/s.
    pub fn per_second(&self) -> f64 {
        if self.mean_ns > 0.0 {
            1e9 / self.mean_ns
        } else {
            0.0
        }
    }
}

/// Least-squares slope of ln t over ln n: the exponent p of t ∝ nᵖ. NaN for fewer than two
/// distinct n.
pub fn exponent(points: &[(usize, f64)]) -> f64 {
    let xs: Vec<f64> = points.iter().map(|p| (p.0 as f64).ln()).collect();
    let ys: Vec<f64> = points.iter().map(|p| p.1.ln()).collect();
    let m = xs.len() as f64;
    let (mx, my) = (xs.iter().sum::<f64>() / m, ys.iter().sum::<f64>() / m);
    let sxy: f64 = xs.iter().zip(&ys).map(|(x, y)| (x - mx) * (y - my)).sum();
    let sxx: f64 = xs.iter().map(|x| (x - mx).powi(2)).sum();
    if sxx > 0.0 {
        sxy / sxx
    } else {
        f64::NAN
    }
}

/// Shortest batch worth timing: the clock's own cost and resolution are small against it.
const BATCH_TARGET: Duration = Duration::from_micros(20);
/// Largest batch, in calls.
const MAX_BATCH: u64 = 1 << 24;
/// Calls of the warm-up, at least (it also lasts at least a tenth of the budget).
const WARM_UP_CALLS: u32 = 10;
/// Batches timed at each candidate batch size; the fastest decides.
const CALIBRATION_BATCHES: usize = 3;
/// Rounds of [`time_all`].
const TIMING_ROUNDS: u32 = 5;
/// Batches each function gets per round, at least.
const MIN_BATCHES_PER_ROUND: u32 = 10;

/// A function to time: called repeatedly, in batches long enough to time.
pub struct Timed {
    f: Box<dyn FnMut()>,
    /// Calls per batch.
    k: u64,
    /// Per-call times of the batches, ns.
    samples: Vec<f64>,
}

impl Timed {
    /// Times `f`, which should do the same work at every call.
    pub fn new(f: impl FnMut() + 'static) -> Self {
        Self {
            f: Box::new(f),
            k: 1,
            samples: Vec::new(),
        }
    }

    /// Calls per batch, as chosen by [`time_all`].
    pub fn calls_per_batch(&self) -> u64 {
        self.k
    }

    fn batch(&mut self) -> Duration {
        let t = Instant::now();
        for _ in 0..self.k {
            (self.f)();
        }
        t.elapsed()
    }

    /// Warms the function up (caches, branch predictors, buffers allocated on first use) for
    /// `warm_up` and at least [`WARM_UP_CALLS`] calls, then doubles the batch while the fastest
    /// of [`CALIBRATION_BATCHES`] batches is shorter than [`BATCH_TARGET`]: a slow first call,
    /// or one preempted batch, cannot keep the batch at one call.
    fn calibrate(&mut self, warm_up: Duration) {
        let start = Instant::now();
        let mut calls = 0;
        while calls < WARM_UP_CALLS || start.elapsed() < warm_up {
            (self.f)();
            calls += 1;
        }
        self.k = 1;
        while self.k < MAX_BATCH {
            let fastest = (0..CALIBRATION_BATCHES)
                .map(|_| self.batch())
                .min()
                .unwrap_or_default();
            if fastest >= BATCH_TARGET {
                break;
            }
            self.k *= 2;
        }
    }
}

/// Times every function for about `budget` each (after a warm-up of a tenth of it), in five
/// rounds that each visit every function (so that a noisy moment of the
/// machine spreads over all of them); returns per-call statistics over the batch means.
pub fn time_all(fns: &mut [Timed], budget: Duration) -> Vec<Stats> {
    for t in fns.iter_mut() {
        t.calibrate(budget / 10);
    }
    let slice = budget / TIMING_ROUNDS;
    for _ in 0..TIMING_ROUNDS {
        for t in fns.iter_mut() {
            let start = Instant::now();
            let mut taken = 0;
            while taken < MIN_BATCHES_PER_ROUND || start.elapsed() < slice {
                let d = t.batch();
                t.samples.push(d.as_nanos() as f64 / t.k as f64);
                taken += 1;
            }
        }
    }
    fns.iter_mut().map(|t| Stats::of(&mut t.samples)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_are_the_median_p99_and_mean_of_the_sample() {
        let mut v: Vec<f64> = (1..=100).rev().map(f64::from).collect();
        let s = Stats::of(&mut v);
        assert_eq!(s.count, 100);
        assert_eq!(s.median_ns, 51.0);
        assert_eq!(s.p99_ns, 99.0);
        assert!((s.mean_ns - 50.5).abs() < 1e-12);
        assert!((s.per_second() - 1e9 / 50.5).abs() < 1e-3);
    }

    #[test]
    fn an_empty_sample_has_zero_statistics_and_no_rate() {
        let s = Stats::of(&mut []);
        assert_eq!(s.count, 0);
        assert_eq!(s.per_second(), 0.0);
    }

    #[test]
    fn the_exponent_of_a_cubic_law_is_three() {
        let pts: Vec<_> = [3usize, 7, 14, 28]
            .iter()
            .map(|&n| (n, 5.0 * (n as f64).powi(3)))
            .collect();
        assert!((exponent(&pts) - 3.0).abs() < 1e-9);
        assert!(exponent(&pts[..1]).is_nan());
    }

    #[test]
    fn a_slow_first_call_does_not_freeze_the_batch_at_one_call() {
        let mut first = true;
        let mut fns = [Timed::new(move || {
            if std::mem::take(&mut first) {
                std::thread::sleep(Duration::from_millis(2));
            }
            std::hint::black_box(0u64);
        })];
        let stats = time_all(&mut fns, Duration::from_millis(10));
        assert!(fns[0].calls_per_batch() > 1, "{}", fns[0].calls_per_batch());
        assert!(stats[0].count >= (TIMING_ROUNDS * MIN_BATCHES_PER_ROUND) as usize);
    }

    #[test]
    fn a_call_longer_than_a_batch_target_is_timed_alone() {
        let mut fns = [Timed::new(|| std::thread::sleep(BATCH_TARGET * 2))];
        let stats = time_all(&mut fns, Duration::from_millis(10));
        assert_eq!(fns[0].calls_per_batch(), 1);
        assert!(stats[0].median_ns >= (BATCH_TARGET * 2).as_nanos() as f64);
    }
}
