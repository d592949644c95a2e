//! `events.log`: one line of text per event of a run (rejected, stale and foreign commands,
//! missed steps, fallbacks, a lost or returning controller, stalls, warnings), written by
//! [`EventsLog`]. The file appears with the first event: a run without events has none.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;

use super::{Event, Recorder, StepRecord};
use crate::out_dir::create_file;

/// Name of the event log in a run's output directory.
pub const EVENTS_FILE: &str = "events.log";

/// Foreign messages written to events.log per run; further ones are only counted.
pub const FOREIGN_EVENTS_LOGGED: u64 = 100;

/// Writes `events.log`.
#[derive(Debug)]
pub struct EventsLog {
    path: PathBuf,
    out: Option<BufWriter<File>>,
    text: EventText,
}

/// The one-line text of each event, as `events.log` and the MCAP log's `/events` write it;
/// counts the foreign messages to stop describing them after the first
/// [`FOREIGN_EVENTS_LOGGED`].
#[derive(Debug, Default)]
pub struct EventText {
    foreign: u64,
}

impl EventsLog {
    /// A log that will be created at `path` with the first event.
    pub fn new(path: PathBuf) -> Self {
        Self {
            path,
            out: None,
            text: EventText::default(),
        }
    }
}

impl EventText {
    /// The line of `event`, or `None` for a foreign message beyond the first
    /// [`FOREIGN_EVENTS_LOGGED`] + 1 (the last of those says that further ones are only
    /// counted).
    pub fn line(&mut self, event: &Event<'_>) -> Option<String> {
        Some(match event {
            Event::Rejected {
                step,
                reason,
                detail,
            } => format!(
                "step {step}: rejected command ({}): {detail}",
                reason.name()
            ),
            Event::Stale { step, answered } => {
                format!("step {step}: skipped a command for step {answered}")
            }
            Event::Missed { step } => format!("step {step}: no command within the budget"),
            Event::Fallback { step, policy } => {
                format!("step {step}: fallback torque \"{}\"", policy.name())
            }
            Event::ControllerLost { step, detail } => {
                format!("step {step}: controller lost ({detail})")
            }
            // Every run binds a controller at step 0; summary.json names it.
            Event::ControllerBound { step: 0, .. } => return None,
            Event::ControllerBound { step, name } => format!(
                "step {step}: controller {} drives the run from here",
                name.map_or("(no name sent)".to_string(), |n| format!("\"{n}\""))
            ),
            Event::CommandLost { step } => {
                format!("step {step}: effects: the command answering this step is lost")
            }
            Event::CommandLate { step } => {
                format!("step {step}: effects: the command answering this step is one step late")
            }
            Event::HandOver { step } => format!(
                "step {step}: hand-over: the run ended for the controller driving it; inviting \
                 the next"
            ),
            Event::ControllerBack { step } => {
                format!("step {step}: controller connected; its commands apply again")
            }
            Event::Foreign { step, detail } => {
                self.foreign += 1;
                if self.foreign <= FOREIGN_EVENTS_LOGGED {
                    format!(
                        "step {step}: ignored a message not from this run's controller: {detail}"
                    )
                } else if self.foreign == FOREIGN_EVENTS_LOGGED + 1 {
                    format!(
                        "step {step}: more than {FOREIGN_EVENTS_LOGGED} foreign messages; \
                         further ones are only counted (summary.json: foreign_messages)"
                    )
                } else {
                    return None;
                }
            }
            Event::CaughtUp {
                from,
                to,
                max_late_s,
            } => format!(
                "step {from}: fell behind the wall clock by up to {:.1} ms; {} overdue steps \
                 ran back to back until step {to} started on time",
                max_late_s * 1e3,
                to.saturating_sub(*from)
            ),
            Event::Warning(w) => format!("warning: {w}"),
        })
    }
}

impl Recorder for EventsLog {
    fn record(&mut self, _rec: &StepRecord, _write_row: bool) -> std::io::Result<()> {
        Ok(())
    }

    fn event(&mut self, event: &Event<'_>) -> std::io::Result<()> {
        let Some(text) = self.text.line(event) else {
            return Ok(());
        };
        let out = match &mut self.out {
            Some(out) => out,
            None => self.out.insert(BufWriter::new(create_file(&self.path)?)),
        };
        writeln!(out, "{text}")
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
    use crate::Rejection;
    use cosim_common::formats::config::MissPolicy;

    #[test]
    fn a_run_without_events_leaves_no_event_log() {
        let dir = temp_dir("no-events");
        let mut log = EventsLog::new(dir.join(EVENTS_FILE));
        log.flush().unwrap();
        drop(log);
        assert!(!dir.join(EVENTS_FILE).exists());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn every_event_is_one_line_and_foreign_messages_beyond_the_cap_are_only_counted() {
        let dir = temp_dir("events");
        let path = dir.join(EVENTS_FILE);
        let mut log = EventsLog::new(path.clone());
        let events = [
            Event::Rejected {
                step: 4,
                reason: Rejection::WrongDof,
                detail: "dof 4 (model has 3)",
            },
            Event::Stale {
                step: 5,
                answered: 3,
            },
            Event::Missed { step: 6 },
            Event::Fallback {
                step: 6,
                policy: MissPolicy::Damp,
            },
            Event::ControllerLost {
                step: 7,
                detail: "20 consecutive steps without a valid command",
            },
            Event::ControllerBack { step: 9 },
            Event::CaughtUp {
                from: 10,
                to: 13,
                max_late_s: 0.0123,
            },
            Event::Warning("cannot lock the plant's memory"),
        ];
        for e in &events {
            log.event(e).unwrap();
        }
        for _ in 0..FOREIGN_EVENTS_LOGGED + 5 {
            log.event(&Event::Foreign {
                step: 11,
                detail: "kind 2",
            })
            .unwrap();
        }
        log.flush().unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(
            lines[..8],
            [
                "step 4: rejected command (wrong_dof): dof 4 (model has 3)",
                "step 5: skipped a command for step 3",
                "step 6: no command within the budget",
                "step 6: fallback torque \"damp\"",
                "step 7: controller lost (20 consecutive steps without a valid command)",
                "step 9: controller connected; its commands apply again",
                "step 10: fell behind the wall clock by up to 12.3 ms; 3 overdue steps ran back \
                 to back until step 13 started on time",
                "warning: cannot lock the plant's memory",
            ]
        );
        let foreign = &lines[8..];
        assert_eq!(foreign.len() as u64, FOREIGN_EVENTS_LOGGED + 1);
        assert!(foreign[..foreign.len() - 1]
            .iter()
            .all(|l| *l == "step 11: ignored a message not from this run's controller: kind 2"));
        assert_eq!(
            foreign[foreign.len() - 1],
            "step 11: more than 100 foreign messages; further ones are only counted \
             (summary.json: foreign_messages)"
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
