//! The loop's clock: waiting for a step's start, and noticing when the plant itself fell
//! behind its schedule (a stall).

use std::time::{Duration, Instant};

use cosim_common::wait::WaitStrategy;

use crate::output::{Event, Recorder};
use crate::PlantError;

/// Lateness of a step's start from which the plant counts as stalled (or 10 periods, if
/// longer); the stall is logged as one event with its length once the plant caught up.
pub const STALL_AFTER: Duration = Duration::from_millis(10);

/// Waits until `deadline` with the configured strategy.
pub fn wait_until(deadline: Instant, wait: WaitStrategy, spin_margin: Duration) {
    let sleep_until = |t: Instant| {
        let now = Instant::now();
        if t > now {
            std::thread::sleep(t - now);
        }
    };
    match wait {
        WaitStrategy::Block => sleep_until(deadline),
        WaitStrategy::Spin | WaitStrategy::Hybrid => {
            if wait == WaitStrategy::Hybrid {
                if let Some(t) = deadline.checked_sub(spin_margin) {
                    sleep_until(t);
                }
            }
            while Instant::now() < deadline {
                std::hint::spin_loop();
            }
        }
    }
}

/// The stall in progress, if any: a step that starts more than [`STALL_AFTER`] late opens
/// one; the overdue steps run back to back until one starts within a period of its time,
/// which ends it.
pub(super) struct Stalls {
    after: Duration,
    dt: Duration,
    /// First step of the open stall and the largest lateness in it.
    open: Option<(u64, Duration)>,
}

impl Stalls {
    pub fn new(dt: Duration) -> Self {
        Self {
            after: STALL_AFTER.max(dt * 10),
            dt,
            open: None,
        }
    }

    /// Step `k` starts `late` after its time; a stall that ends here is recorded.
    pub fn observe(
        &mut self,
        k: u64,
        late: Duration,
        rec: &mut dyn Recorder,
    ) -> Result<(), PlantError> {
        if late > self.after || (self.open.is_some() && late > self.dt) {
            let st = self.open.get_or_insert((k, Duration::ZERO));
            st.1 = st.1.max(late);
        } else if let Some((from, max_late)) = self.open.take() {
            rec.event(&Event::CaughtUp {
                from,
                to: k,
                max_late_s: max_late.as_secs_f64(),
            })?;
        }
        Ok(())
    }

    /// Whether the step just observed is part of a stall.
    pub fn is_open(&self) -> bool {
        self.open.is_some()
    }

    /// The run ended at step `to`: a stall still open is recorded as lasting until then.
    pub fn close(&mut self, to: u64, rec: &mut dyn Recorder) {
        if let Some((from, max_late)) = self.open.take() {
            let _ = rec.event(&Event::CaughtUp {
                from,
                to,
                max_late_s: max_late.as_secs_f64(),
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn waiting_reaches_the_deadline() {
        for wait in [
            WaitStrategy::Block,
            WaitStrategy::Spin,
            WaitStrategy::Hybrid,
        ] {
            let deadline = Instant::now() + Duration::from_millis(3);
            wait_until(deadline, wait, Duration::from_micros(500));
            assert!(Instant::now() >= deadline, "{wait:?}");
        }
    }
}
