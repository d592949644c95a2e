//! When a real-time controller counts as lost, and when it may no longer come back.
//!
//! The plant judges a controller by the steps that had a valid command in time (its
//! *answered* steps) and those that had none (its *missed* steps: late, rejected or absent).
//! It counts as lost after `realtime.lost_after` consecutive missed steps, or when more than
//! (1 − `realtime.min_on_time`) · `realtime.on_time_window` of the last `on_time_window` steps
//! since it bound were missed: a controller that answers one step in ten never misses twenty in
//! a row, yet drives the arm with stale torques nine steps in ten. A lost controller may take
//! the run back `realtime.max_rejoins` times; the loss after that ends the run.
//!
//! A step of a stall of the plant (one that started more than `STALL_AFTER` late, and the
//! overdue steps after it, run back to back) is the plant's miss, not the controller's: it counts toward `lost_after` (the arm gets the safe torque all the same) but
//! not toward the share, and a loss on such a step does not count toward `max_rejoins`.
//!
//! Pure bookkeeping: no clock, no I/O, no allocation after [`Punctuality::new`].

use cosim_common::formats::config::RealtimeConfig;

/// Why a controller counts as lost, in the words of events.log and the run's error.
#[derive(Debug, Clone, PartialEq)]
pub enum Loss {
    /// `lost_after` consecutive steps without a valid command.
    Consecutive(u32),
    /// `missed` of the last `window` steps without a valid command, more than the share
    /// `min_on_time` allows.
    Rate {
        /// Steps without a valid command in the window.
        missed: u32,
        /// Steps in the window (`realtime.on_time_window`).
        window: u32,
        /// `realtime.min_on_time`.
        min_on_time: f64,
    },
}

impl std::fmt::Display for Loss {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Consecutive(n) => write!(f, "{n} consecutive steps without a valid command"),
            Self::Rate {
                missed,
                window,
                min_on_time,
            } => write!(
                f,
                "{missed} of the last {window} steps without a valid command in time \
                 (realtime.min_on_time = {min_on_time} asks for at least {:.0} answered)",
                (min_on_time * f64::from(*window)).ceil()
            ),
        }
    }
}

/// The missed-step counts of the controller driving the run (see the module's doc).
#[derive(Debug)]
pub struct Punctuality {
    lost_after: u32,
    min_on_time: f64,
    /// The most missed steps the window may hold: ⌊(1 − min_on_time) · window⌋.
    allowed: u32,
    /// Ring of the last `window` steps since the bind, true where missed; steps before the
    /// bind count as answered.
    window: Vec<bool>,
    at: usize,
    missed_in_window: u32,
    /// Consecutive steps without a valid command since the last one applied, whichever
    /// controller sent it: a hand-over does not restart the count.
    consecutive: u32,
    /// Losses that count toward `max_rejoins` (not those on the plant's own late steps).
    counted_losses: u32,
    max_rejoins: u32,
}

impl Punctuality {
    /// Counts as `rt` asks; `rt` has been validated (window ≥ 1, share within [0, 1]).
    pub fn new(rt: &RealtimeConfig) -> Self {
        let window = rt.on_time_window.max(1);
        let allowed = ((1.0 - rt.min_on_time) * f64::from(window)).floor();
        Self {
            lost_after: rt.lost_after,
            min_on_time: rt.min_on_time,
            allowed: allowed.clamp(0.0, f64::from(window)) as u32,
            window: vec![false; window as usize],
            at: 0,
            missed_in_window: 0,
            consecutive: 0,
            counted_losses: 0,
            max_rejoins: rt.max_rejoins,
        }
    }

    /// A step of the driving controller had its command applied.
    pub fn answered(&mut self) {
        self.consecutive = 0;
        self.push(false);
    }

    /// A step of the driving controller had no valid command in time (`plant_late`: a step of a
    /// stall of the plant, see the module's doc): whether it now counts as lost.
    pub fn missed(&mut self, plant_late: bool) -> Option<Loss> {
        self.consecutive = self.consecutive.saturating_add(1);
        if !plant_late {
            self.push(true);
        }
        if self.consecutive >= self.lost_after {
            Some(Loss::Consecutive(self.consecutive))
        } else if !plant_late && self.missed_in_window > self.allowed {
            Some(Loss::Rate {
                missed: self.missed_in_window,
                window: self.window.len() as u32,
                min_on_time: self.min_on_time,
            })
        } else {
            None
        }
    }

    /// A step without a bound controller (after a hand-over, before the next one answers):
    /// whether the gap has now lasted `lost_after` steps counted from the last command applied.
    pub fn gap_step(&mut self) -> bool {
        self.consecutive = self.consecutive.saturating_add(1);
        self.consecutive >= self.lost_after
    }

    /// The controller was declared lost (`plant_late`: on a step of a stall of the plant):
    /// whether it may still take the run back (`realtime.max_rejoins`).
    pub fn lost(&mut self, plant_late: bool) -> bool {
        if !plant_late {
            self.counted_losses += 1;
        }
        self.counted_losses <= self.max_rejoins
    }

    /// Losses counted toward `max_rejoins` so far.
    pub fn counted_losses(&self) -> u32 {
        self.counted_losses
    }

    /// Consecutive steps without a valid command so far.
    pub fn consecutive(&self) -> u32 {
        self.consecutive
    }

    /// A controller bound (at a hand-over, or after a loss): its record starts clean; the
    /// misses before are forgotten.
    pub fn bound(&mut self) {
        self.consecutive = 0;
        self.window.fill(false);
        self.missed_in_window = 0;
        self.at = 0;
    }

    fn push(&mut self, missed: bool) {
        let slot = &mut self.window[self.at];
        self.missed_in_window = self.missed_in_window - u32::from(*slot) + u32::from(missed);
        *slot = missed;
        self.at = (self.at + 1) % self.window.len();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn counting(lost_after: u32, window: u32, min_on_time: f64, max_rejoins: u32) -> Punctuality {
        Punctuality::new(&RealtimeConfig {
            lost_after,
            on_time_window: window,
            min_on_time,
            max_rejoins,
            ..RealtimeConfig::default()
        })
    }

    /// Drives `p` with a pattern of answered (false) and missed (true) steps; the step index
    /// of the first loss and its reason.
    fn first_loss(
        p: &mut Punctuality,
        pattern: impl Iterator<Item = bool>,
    ) -> Option<(usize, Loss)> {
        for (k, missed) in pattern.enumerate() {
            if missed {
                if let Some(l) = p.missed(false) {
                    return Some((k, l));
                }
            } else {
                p.answered();
            }
        }
        None
    }

    #[test]
    fn lost_after_consecutive_misses_counts_the_controller_lost_at_that_miss() {
        let mut p = counting(5, 100, 0.0, 3);
        let pattern = [false, true, true, false]
            .into_iter()
            .chain(std::iter::repeat(true));
        assert_eq!(first_loss(&mut p, pattern), Some((8, Loss::Consecutive(5))));
    }

    #[test]
    fn a_controller_answering_one_step_in_ten_is_lost_by_its_rate_though_never_twenty_in_a_row() {
        let mut p = counting(20, 100, 0.5, 3);
        let pattern = (0..).map(|k| k % 10 != 0);
        let (k, loss) = first_loss(&mut p, pattern).expect("lost");
        // Missed steps 1–9, 11–19, …: the 51st miss (more than 50 of 100) is at step 56.
        assert_eq!(k, 56);
        assert_eq!(
            loss,
            Loss::Rate {
                missed: 51,
                window: 100,
                min_on_time: 0.5
            }
        );
        assert!(
            loss.to_string().contains("51 of the last 100 steps"),
            "{loss}"
        );
    }

    #[test]
    fn a_controller_missing_just_under_the_allowed_share_is_never_lost() {
        // 4 misses in every 10 steps: 40 of any 100, at most 50 allowed.
        let mut p = counting(20, 100, 0.5, 3);
        let pattern = (0..100_000).map(|k| k % 10 < 4);
        assert_eq!(first_loss(&mut p, pattern), None);
    }

    #[test]
    fn the_window_forgets_misses_older_than_its_length() {
        let mut p = counting(1000, 10, 0.7, 3);
        // 3 misses allowed in any 10 steps: bursts of 3 every 10 steps never exceed it, a 4th
        // in the same window does.
        let pattern = (0..1000).map(|k| k % 10 < 3);
        assert_eq!(first_loss(&mut p, pattern), None);
        let pattern = (0..).map(|k| k % 10 < 3 || k == 1004);
        let mut p = counting(1000, 10, 0.7, 3);
        assert_eq!(first_loss(&mut p, pattern).map(|(k, _)| k), Some(1004));
    }

    #[test]
    fn min_on_time_zero_leaves_only_the_consecutive_rule() {
        let mut p = counting(20, 10, 0.0, 3);
        let pattern = (0..10_000).map(|k| k % 20 != 0);
        assert_eq!(first_loss(&mut p, pattern), None);
    }

    #[test]
    fn min_on_time_one_loses_the_controller_at_its_first_miss() {
        let mut p = counting(20, 10, 1.0, 3);
        let pattern = [false, false, true].into_iter();
        assert!(matches!(
            first_loss(&mut p, pattern),
            Some((2, Loss::Rate { .. }))
        ));
    }

    #[test]
    fn a_rejoin_starts_the_controller_with_a_clean_record_and_counts_toward_the_limit() {
        let mut p = counting(20, 100, 0.5, 2);
        let lossy = || (0..).map(|k| k % 10 != 0);
        assert!(first_loss(&mut p, lossy()).is_some());
        assert!(p.lost(false), "the first loss may be taken back");
        p.bound();
        // The misses before the rejoin are forgotten: the same pattern takes as long again.
        assert_eq!(first_loss(&mut p, lossy()).map(|(k, _)| k), Some(56));
        assert!(p.lost(false));
        p.bound();
        assert!(first_loss(&mut p, lossy()).is_some());
        assert!(!p.lost(false), "two rejoins were allowed, and used");
        assert_eq!(p.counted_losses(), 3);
    }

    #[test]
    fn the_plants_own_late_steps_count_toward_lost_after_only_and_their_losses_are_free() {
        let mut p = counting(20, 100, 0.5, 1);
        // 19 of the plant's misses in a row, then the controller's: no share is exceeded.
        for _ in 0..19 {
            assert_eq!(p.missed(true), None);
        }
        assert_eq!(p.missed(true), Some(Loss::Consecutive(20)));
        // Losses on the plant's own late steps do not use up the rejoins.
        for _ in 0..5 {
            assert!(p.lost(true));
        }
        p.bound();
        // 60 of the plant's misses among answered steps: the window holds none of them.
        for k in 0..200 {
            if k % 5 == 0 {
                p.answered();
            } else {
                assert_eq!(p.missed(k % 5 != 4), None, "step {k}");
            }
        }
        assert!(p.lost(false), "the first counted loss may be taken back");
        assert!(
            !p.lost(false),
            "the second is one more than max_rejoins = 1"
        );
    }

    #[test]
    fn a_hand_over_gap_continues_the_consecutive_count_of_the_controller_before_it() {
        let mut p = counting(5, 100, 0.5, 3);
        p.answered();
        assert_eq!(p.missed(false), None);
        assert_eq!(p.missed(false), None);
        // Two misses before the hand-over, then the gap: the fifth step overall is the loss.
        assert!(!p.gap_step());
        assert!(!p.gap_step());
        assert!(p.gap_step());
    }
}
