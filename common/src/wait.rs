//! How a side spends the time until something it waits for: the peer's next message (every
//! link), or the next period (the real-time plant). One choice for both, named the same on the
//! command line and in the configuration.

use serde::{Deserialize, Serialize};

/// How a waiting side spends its time.
///
/// Measured on a 2-core machine (docs/performance.md): a busy-polling round trip between two
/// processes on two cores costs about 1–2 µs, a wake-up from a blocking wait costs tens of µs
/// when the sleeping process sits on another core. A lockstep peer usually answers within
/// microseconds, so spinning first and blocking only when the answer is late keeps the fast
/// path without burning a core through long pauses.
///
/// | | waiting for a message (links) | waiting for the period (real-time plant) |
/// |---|---|---|
/// | `Spin` | busy-poll the subscriber, yielding now and then | busy-wait until the deadline |
/// | `Hybrid` | poll a number of times, then block on the listener | sleep until a margin before the deadline, then spin |
/// | `Block` | block on the listener at once | sleep until the deadline |
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WaitStrategy {
    /// Never sleep: the CPU stays busy while waiting. Lowest latency when each process has a
    /// core of its own.
    Spin,
    /// Spin while the wait is short, then sleep: what `Spin` costs while the peer answers
    /// quickly, and an idle CPU through long pauses.
    #[default]
    Hybrid,
    /// Sleep at once: the CPU stays idle while waiting, and every wake-up pays the scheduler's
    /// latency. `"sleep"` is accepted for it in a configuration file.
    #[serde(alias = "sleep")]
    Block,
}

impl WaitStrategy {
    /// Every strategy, in the order of the benchmark tables.
    pub const ALL: [WaitStrategy; 3] = [Self::Spin, Self::Hybrid, Self::Block];

    /// Lower-case name (`spin`, `hybrid`, `block`), as a command-line and configuration value.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Spin => "spin",
            Self::Hybrid => "hybrid",
            Self::Block => "block",
        }
    }
}

impl std::fmt::Display for WaitStrategy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for WaitStrategy {
    type Err = String;

    /// Parses `spin`, `hybrid` or `block` (case-insensitive; `sleep` for `block`, as in a
    /// configuration file).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        crate::named::parse_named_or_alias(
            s,
            "wait strategy",
            &Self::ALL,
            Self::as_str,
            &[("sleep", WaitStrategy::Block)],
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_strategy_parses_back_from_its_name_and_others_are_refused() {
        for w in WaitStrategy::ALL {
            assert_eq!(w.as_str().parse::<WaitStrategy>(), Ok(w));
            assert_eq!(w.as_str().to_uppercase().parse::<WaitStrategy>(), Ok(w));
        }
        assert_eq!("sleep".parse::<WaitStrategy>(), Ok(WaitStrategy::Block));
        let e = "nap".parse::<WaitStrategy>().unwrap_err();
        assert!(
            e.contains("\"nap\"") && e.contains("known: spin, hybrid, block"),
            "{e}"
        );
    }

    #[test]
    fn a_configuration_may_say_sleep_for_block() {
        #[derive(Deserialize)]
        struct W {
            wait: WaitStrategy,
        }
        let w: W = toml::from_str("wait = \"sleep\"").unwrap();
        assert_eq!(w.wait, WaitStrategy::Block);
        let w: W = toml::from_str("wait = \"hybrid\"").unwrap();
        assert_eq!(w.wait, WaitStrategy::Hybrid);
        assert!(toml::from_str::<W>("wait = \"nap\"").is_err());
    }
}
