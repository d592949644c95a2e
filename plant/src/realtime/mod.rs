//! The plant against the wall clock (`--mode realtime`).
//!
//! Step k starts at the absolute time start + k·dt (no drift), publishes the state and waits
//! for the command answering it until start + k·dt + `command_budget`·dt. A command that does
//! not arrive by then is a missed step: it is counted, and the step is integrated with the
//! `plant.on_miss` torque (zero-order hold of the last torque by default); the late command is
//! skipped when it arrives.
//!
//! The controller counts as lost after `lost_after` consecutive missed steps, or when more
//! than the share 1 − `min_on_time` of the last `on_time_window` steps were missed
//! ([`punctuality`]), or at once when its process is gone or it aborts. The plant then applies
//! `realtime.on_lost` (damping by default) until a controller answers its `Hello` again — a
//! controller restarted under the same run id resumes from the current state. A lost controller
//! may take the run back `max_rejoins` times; the loss after that ends the run, so that a
//! controller that keeps coming back late cannot drive the arm with stale torques to the end.
//!
//! The gap of a hand-over (`[[handover]]`) is bounded by the same count: the steps until the
//! next controller answers use `plant.on_miss`, and once `lost_after` consecutive steps have
//! passed without a command the run counts as having lost its controller and
//! `realtime.on_lost` applies until the next one binds. Every step is logged with its timing.
//!
//! The loop is a small state machine (`Phase`): *driving* (a controller is bound and answers
//! the states) or *inviting* (none is: after a loss, or in a hand-over's gap), with one method
//! per phase. Who a message is from is decided by [`crate::session::sender`] alone.
//!
//! In its steady state (a step whose command arrives in time, no event) the loop allocates
//! nothing, recorders included: text is only formatted for events and errors.

mod clock;
mod link;
mod os;
pub mod punctuality;

use std::borrow::Cow;
use std::time::{Duration, Instant};

use cosim_common::formats::config::{MissPolicy, RealtimeConfig};
use cosim_common::msg::{Header, MsgKind, PlantState};
use cosim_common::transport::{PlantLink, TransportError};

pub use clock::{wait_until, STALL_AFTER};
pub use link::LinkOpener;
pub use os::apply_os_knobs;

use crate::output::{Event, Recorder, Timing};
use crate::session::{sender, PlantSpec, Received, RunStats, Sender, Session};
use crate::PlantError;
use clock::Stalls;
use punctuality::Punctuality;

/// Runs the plant in real time. `open` gives the link (again after the controller died).
/// The run lasts its configured duration whatever the controller does; it fails when the
/// controller is still lost at the end, when it is lost once more than `max_rejoins` allows,
/// when a `stop` policy triggers, or when it is interrupted — with every step recorded either
/// way.
pub fn run_realtime(
    spec: &PlantSpec,
    open: &mut LinkOpener<'_>,
    rec: &mut dyn Recorder,
) -> Result<RunStats, PlantError> {
    let rt = spec.cfg.realtime;
    for w in apply_os_knobs(&rt) {
        eprintln!("cosim-plant: warning: {w}");
        rec.event(&Event::Warning(&w))?;
    }
    let mut s = Session::new(spec)?;
    let mut link = open().map_err(|e| PlantError::from_link(0, e))?;
    s.handshake(link.as_mut(), Instant::now() + spec.connect_timeout, rec)?;
    let mut run = Loop::new(spec, s, link, open, rec);
    let result = run.steps();
    run.finish(result)
}

/// Where the run stands with its controller.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    /// A controller is bound: each step publishes the state and waits for its command.
    Driving,
    /// No controller drives since step `since` (a loss, or the hand-over at `handover`): the
    /// plant invites one every period. `lost`: the loss is declared and `realtime.on_lost`
    /// applies; before that (a hand-over's gap) `plant.on_miss` does.
    Inviting {
        since: u64,
        handover: Option<u64>,
        lost: bool,
    },
}

/// A driving step that got no command to apply.
struct Miss {
    /// Why, in the words of events.log.
    reason: Cow<'static, str>,
    /// What makes the loss certain whatever the counts, if anything.
    certain: Option<Certain>,
}

enum Certain {
    /// The link reports the peer gone (`ended`: by its own end, which a link may get over
    /// without being opened anew) or failed.
    Gone { ended: bool },
    /// The controller aborted.
    Aborted,
}

impl Miss {
    fn counted(reason: impl Into<Cow<'static, str>>) -> Self {
        Self {
            reason: reason.into(),
            certain: None,
        }
    }

    fn gone(e: TransportError) -> Self {
        Self {
            certain: Some(Certain::Gone {
                ended: matches!(e, TransportError::PeerGone { .. }),
            }),
            reason: e.to_string().into(),
        }
    }
}

/// The real-time loop of one run: the session, the link, and where the run stands.
struct Loop<'a, 'o> {
    spec: &'a PlantSpec,
    rt: RealtimeConfig,
    s: Session,
    link: Box<dyn PlantLink>,
    open: &'a mut LinkOpener<'o>,
    rec: &'a mut dyn Recorder,
    phase: Phase,
    punctuality: Punctuality,
    stalls: Stalls,
    /// The `Hello` sent every period while inviting.
    invitation: PlantState,
    handovers: Vec<u64>,
    dt_ns: u64,
    budget: Duration,
    margin: Duration,
}

impl<'a, 'o> Loop<'a, 'o> {
    fn new(
        spec: &'a PlantSpec,
        s: Session,
        link: Box<dyn PlantLink>,
        open: &'a mut LinkOpener<'o>,
        rec: &'a mut dyn Recorder,
    ) -> Self {
        let rt = spec.cfg.realtime;
        let dt_ns = spec.cfg.dt_ns();
        Self {
            spec,
            rt,
            invitation: s.invitation(0),
            s,
            link,
            open,
            rec,
            phase: Phase::Driving,
            punctuality: Punctuality::new(&rt),
            stalls: Stalls::new(Duration::from_nanos(dt_ns)),
            handovers: spec.cfg.handover_steps(),
            dt_ns,
            budget: Duration::from_nanos((dt_ns as f64 * rt.command_budget) as u64),
            margin: Duration::from_secs_f64(rt.spin_margin),
        }
    }

    fn steps(&mut self) -> Result<(), PlantError> {
        let start = Instant::now();
        for k in 0..self.spec.cfg.steps() {
            self.step(k, start)?;
        }
        Ok(())
    }

    /// Step `k`: wait for its time, then drive or invite, and record its timing.
    fn step(&mut self, k: u64, start: Instant) -> Result<(), PlantError> {
        self.s.check_stop()?;
        let deadline = start + Duration::from_nanos(self.dt_ns.saturating_mul(k));
        wait_until(deadline, self.rt.wait, self.margin);
        let woke = Instant::now();
        self.stalls
            .observe(k, woke.saturating_duration_since(deadline), &mut *self.rec)?;
        if self.handovers.contains(&k) {
            self.hand_over(k)?;
        }
        let until = deadline + self.budget;
        let state = self.s.plant.observe(&self.s.hello);
        let latency = match self.phase {
            Phase::Driving => self.drive(k, &state, until)?,
            Phase::Inviting {
                since,
                handover,
                lost,
            } => {
                self.invite(k, &state, until, since, handover, lost)?;
                f64::NAN
            }
        };
        self.rec.timing(&Timing {
            step: k,
            lateness: woke.saturating_duration_since(deadline).as_secs_f64(),
            latency,
            busy: woke.elapsed().as_secs_f64(),
        })?;
        Ok(())
    }

    /// The run ended for the controller driving it at step `k`; the next one is invited like
    /// a controller after a loss, and the steps until it answers use `plant.on_miss`.
    fn hand_over(&mut self, k: u64) -> Result<(), PlantError> {
        let _ = self.link.send_state(&PlantState::zeroed(Header::with(
            &self.s.hello,
            MsgKind::End,
            k,
        )));
        self.rec.event(&Event::HandOver { step: k })?;
        self.phase = match self.phase {
            // A controller already lost stays lost: its on_lost torque goes on.
            Phase::Inviting { since, lost, .. } => Phase::Inviting {
                since,
                handover: Some(k),
                lost,
            },
            Phase::Driving => Phase::Inviting {
                since: k,
                handover: Some(k),
                lost: false,
            },
        };
        self.invitation = self.s.invitation(k);
        Ok(())
    }

    /// A step with a bound controller: publish the state, apply its command if it comes in
    /// time, else the fallback. Returns the command's latency (NaN without one).
    fn drive(&mut self, k: u64, state: &PlantState, until: Instant) -> Result<f64, PlantError> {
        let sent = Instant::now();
        // Text is only built when something failed, so a step that gets its command
        // allocates nothing.
        let miss = match self.link.send_state(state) {
            Err(e) => Miss::gone(e),
            Ok(()) => match self
                .s
                .receive(self.link.as_mut(), k, until, &mut *self.rec)?
            {
                Received::Command(cmd) => {
                    let latency = sent.elapsed().as_secs_f64();
                    self.s.apply(state, &cmd, &mut *self.rec)?;
                    self.punctuality.answered();
                    return Ok(latency);
                }
                Received::Rejected(detail) => Miss::counted(detail),
                Received::Aborted(step, why) => Miss {
                    reason: format!(
                        "the controller aborted at step {step}{}",
                        why.map(|r| format!(": {r}")).unwrap_or_default()
                    )
                    .into(),
                    certain: Some(Certain::Aborted),
                },
                Received::Link(TransportError::Timeout { .. }) => {
                    self.rec.event(&Event::Missed { step: k })?;
                    Miss::counted("no command in time")
                }
                Received::Link(TransportError::Interrupted { .. }) => {
                    return Err(PlantError::Interrupted { step: k });
                }
                Received::Link(e) => Miss::gone(e),
            },
        };
        // A step of a stall of the plant (its overdue steps run back to back): the miss is
        // the plant's.
        let plant_late = self.stalls.is_open();
        self.missed(k, state, miss, plant_late)?;
        Ok(f64::NAN)
    }

    /// A driving step without a command (`plant_late`: a step of a stall of the plant,
    /// [`punctuality`]): counted; when it makes the controller lost, the loss is declared and
    /// `on_lost` applies from this step on, else `on_miss` does.
    fn missed(
        &mut self,
        k: u64,
        state: &PlantState,
        miss: Miss,
        plant_late: bool,
    ) -> Result<(), PlantError> {
        let counted = self.punctuality.missed(plant_late);
        let loss = match miss.certain {
            Some(_) => Some(miss.reason.to_string()),
            None => counted.map(|l| l.to_string()),
        };
        let policy = if let Some(detail) = loss {
            // A controller that is gone or aborted is lost whoever was late.
            self.declare_lost(k, detail, plant_late && miss.certain.is_none())?;
            self.phase = Phase::Inviting {
                since: k,
                handover: None,
                lost: true,
            };
            self.invitation = self.s.invitation(k);
            if let Some(Certain::Gone { ended }) = miss.certain {
                if !(ended && self.link.ready_for_next_controller()) {
                    // The old link's peer is dead or the link failed; a fresh one cleans it up
                    // and waits for a new controller.
                    link::reopen(&mut self.link, self.open, k)?;
                }
            }
            self.rt.on_lost
        } else {
            self.spec.cfg.plant.on_miss
        };
        self.s
            .apply_fallback(state, policy, &miss.reason, &mut *self.rec)
    }

    /// Records the loss at step `k` (`plant_late`: on a step of a stall of the plant); ends
    /// the run when `on_lost` is `stop` or when the controller has taken the run back as often
    /// as `max_rejoins` allows.
    fn declare_lost(&mut self, k: u64, detail: String, plant_late: bool) -> Result<(), PlantError> {
        self.rec.event(&Event::ControllerLost {
            step: k,
            detail: &detail,
        })?;
        if self.rt.on_lost == MissPolicy::Stop {
            return Err(PlantError::ControllerLost { step: k, detail });
        }
        if !self.punctuality.lost(plant_late) {
            let m = self.rt.max_rejoins;
            let detail = if m == 0 {
                format!("{detail}; realtime.max_rejoins = 0: a lost controller does not take the run back")
            } else {
                format!(
                    "{detail}; lost for the {} time (losses while the plant itself ran late \
                     not counted), one more than realtime.max_rejoins = {m} allows: commands \
                     that keep coming late mean a machine too loaded for real time at dt = {} s \
                     or a controller too slow for it (docs/realtime.md, \"Under load\")",
                    ordinal(self.punctuality.counted_losses()),
                    self.spec.cfg.sim.dt
                )
            };
            return Err(PlantError::ControllerLost { step: k, detail });
        }
        Ok(())
    }

    /// A step without a bound controller: invite one, and integrate with `on_lost` (after a
    /// declared loss) or `on_miss` (in a hand-over's gap, until that lasts `lost_after` steps).
    fn invite(
        &mut self,
        k: u64,
        state: &PlantState,
        until: Instant,
        since: u64,
        handover: Option<u64>,
        mut lost: bool,
    ) -> Result<(), PlantError> {
        let _ = self.link.send_state(&self.invitation);
        let bound = self.take_back(k, until)?;
        if bound {
            self.punctuality.bound();
            // This step had no command from the new controller: it counts toward its first
            // `lost_after`, not toward a loss of its own.
            self.punctuality.gap_step();
        } else if let Some(at) = handover.filter(|_| !lost) {
            if self.punctuality.gap_step() {
                // No controller took over in time: the hold ends here, as after a loss; the
                // next controller is still invited every period.
                lost = true;
                let detail = format!(
                    "{} consecutive steps without a valid command; no controller took over \
                     after the hand-over at step {at}",
                    self.punctuality.consecutive()
                );
                self.declare_lost(k, detail, false)?;
            }
        }
        let policy = if lost {
            self.rt.on_lost
        } else {
            self.spec.cfg.plant.on_miss
        };
        self.s
            .apply_fallback(state, policy, "no command in time", &mut *self.rec)?;
        self.phase = if bound {
            // The rejoining controller builds its null basis from the next state (k + 1); the
            // logged one starts afresh there too, after this step's row.
            self.s.plant.restart_null_basis();
            Phase::Driving
        } else {
            Phase::Inviting {
                since,
                handover,
                lost,
            }
        };
        Ok(())
    }

    /// Reads what arrived until `until` while inviting: a controller of this run answering
    /// the `Hello` is checked and bound (its commands apply from step `k + 1`). Whether one
    /// was bound.
    fn take_back(&mut self, k: u64, until: Instant) -> Result<bool, PlantError> {
        loop {
            let cmd = match self.link.recv_command(until) {
                Ok(cmd) => cmd,
                Err(TransportError::Interrupted { .. }) => {
                    return Err(PlantError::Interrupted { step: k });
                }
                Err(TransportError::PeerGone { .. }) => {
                    // The lost controller is now known dead: the link forgets it, or a fresh
                    // one cleans it up and can see the next one.
                    if !self.link.ready_for_next_controller() {
                        link::reopen(&mut self.link, self.open, k)?;
                    }
                    return Ok(false);
                }
                Err(_) => return Ok(false),
            };
            let h = cmd.header;
            let from = sender(&h, &self.s.hello, self.s.controller);
            if from != Sender::Foreign && h.msg_kind() == Some(MsgKind::Hello) {
                return match self.s.check_hello(&cmd) {
                    Ok(()) => {
                        self.s.bind(h.controller_token);
                        self.link.controller_taken_back();
                        self.rec.event(&Event::ControllerBack { step: k + 1 })?;
                        self.rec.event(&Event::ControllerBound {
                            step: k + 1,
                            name: cmd.controller_name().as_deref(),
                        })?;
                        Ok(true)
                    }
                    Err(e) => {
                        self.rec
                            .event(&Event::Warning(&format!("a controller was refused: {e}")))?;
                        Ok(false)
                    }
                };
            }
            // Late answers of the lost controller are dropped; anything else is not from a
            // controller of this run.
            if from != Sender::Bound {
                self.s.stats.foreign_messages += 1;
                self.rec.event(&Event::Foreign {
                    step: k,
                    detail: &crate::session::foreign_detail(&h),
                })?;
            }
        }
    }

    /// Tells the controller how the run ended (a lost controller acknowledges nothing: tell
    /// whoever listens, but do not wait) and turns a run that ended without a controller into
    /// its error.
    fn finish(mut self, result: Result<(), PlantError>) -> Result<RunStats, PlantError> {
        let failure = match (&result, self.phase) {
            (Err(e), _) => Some(format!("plant: {e}")),
            (
                Ok(()),
                Phase::Inviting {
                    handover: Some(step),
                    ..
                },
            ) => Some(format!(
                "plant: the run was handed over at step {step} and no controller took over"
            )),
            (Ok(()), Phase::Inviting { since, .. }) => Some(format!(
                "plant: the controller was lost at step {since} and had not come back"
            )),
            (Ok(()), Phase::Driving) => None,
        };
        self.s.close(
            self.link.as_mut(),
            failure.as_deref(),
            self.phase == Phase::Driving,
        );
        self.stalls.close(self.s.plant.step(), &mut *self.rec);
        match (result, self.phase) {
            (
                Ok(()),
                Phase::Inviting {
                    since, handover, ..
                },
            ) => Err(PlantError::ControllerLost {
                step: handover.unwrap_or(since),
                detail: if handover.is_some() {
                    "no controller took over after the hand-over".into()
                } else {
                    "still lost when the run ended".into()
                },
            }),
            (r, _) => r.map(|()| self.s.stats),
        }
    }
}

/// "2nd", "3rd", "4th", … for the error that ends a run.
fn ordinal(n: u32) -> String {
    let suffix = match (n % 10, n % 100) {
        (_, 11..=13) => "th",
        (1, _) => "st",
        (2, _) => "nd",
        (3, _) => "rd",
        _ => "th",
    };
    format!("{n}{suffix}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ordinals_read_as_english() {
        let got: Vec<String> = [1, 2, 3, 4, 11, 12, 13, 21, 22, 101, 111]
            .into_iter()
            .map(ordinal)
            .collect();
        assert_eq!(
            got,
            [
                "1st", "2nd", "3rd", "4th", "11th", "12th", "13th", "21st", "22nd", "101st",
                "111th"
            ]
        );
    }
}
