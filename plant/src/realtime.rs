//! The plant against the wall clock (`--mode realtime`).
//!
//! Step k starts at the absolute time start + k·dt (no drift), publishes the state and waits
//! for the command answering it until start + k·dt + `command_budget`·dt. A command that does
//! not arrive by then is a missed step: it is counted, and the step is integrated with the
//! `plant.on_miss` torque (zero-order hold of the last torque by default); the late command is
//! skipped when it arrives. After `lost_after` consecutive missed steps the controller counts
//! as lost and the plant applies `realtime.on_lost` (damping by default) until a controller
//! answers its `Hello` again — a controller restarted under the same run id resumes from the
//! current state. The gap of a hand-over (`[[handover]]`) is bounded by the same count: the
//! steps until the next controller answers use `plant.on_miss`, and once `lost_after`
//! consecutive steps have passed without a command the run counts as having lost its
//! controller and `realtime.on_lost` applies until the next one binds. Every step is logged
//! with its timing.
//!
//! In its steady state (a step whose command arrives in time, no event) the loop allocates
//! nothing, recorders included: text is only formatted for events and errors.
//!
//! The optional OS knobs ([`apply_os_knobs`]) are why the plant library depends on `nix`
//! (CPU affinity, `mlockall`) and `thread-priority` (SCHED_FIFO): they act on the thread that
//! runs the loop, so the loop applies them itself.

use std::borrow::Cow;
use std::time::{Duration, Instant};

use cosim_common::formats::config::{MissPolicy, RealtimeConfig};
use cosim_common::msg::{MsgKind, PlantState};
use cosim_common::transport::{PlantLink, TransportError};
use cosim_common::wait::WaitStrategy;

use crate::output::{Event, Recorder, Timing};
use crate::session::{PlantSpec, Received, RunStats, Session};
use crate::PlantError;

/// Opens a (new) link to the controller; called at start, and after a dead peer or a failed
/// link where the link cannot take the next controller itself
/// ([`PlantLink::ready_for_next_controller`]).
pub type LinkOpener<'a> = dyn FnMut() -> Result<Box<dyn PlantLink>, TransportError> + 'a;

/// Lateness of a step's start from which the plant counts as stalled (or 10 periods, if
/// longer); the stall is logged as one event with its length once the plant caught up.
pub const STALL_AFTER: Duration = Duration::from_millis(10);

/// Stands in for the link between closing a dead controller's link and opening the next one.
struct Closed;

impl PlantLink for Closed {
    fn connect(
        &mut self,
        _: &PlantState,
        _: Instant,
    ) -> Result<cosim_common::msg::JointCommand, TransportError> {
        Err(Closed::gone())
    }
    fn send_state(&mut self, _: &PlantState) -> Result<(), TransportError> {
        Err(Closed::gone())
    }
    fn recv_command(
        &mut self,
        _: Instant,
    ) -> Result<cosim_common::msg::JointCommand, TransportError> {
        Err(Closed::gone())
    }
    fn ready_for_next_controller(&mut self) -> bool {
        false
    }
    fn controller_taken_back(&mut self) {}
}

impl Closed {
    fn gone() -> TransportError {
        TransportError::PeerGone {
            run: String::new(),
            peer: cosim_common::transport::Role::Controller,
            detail: "the link is being re-opened".into(),
        }
    }
}

/// Closes `link` and opens a fresh one in its place, at step `k`. The old link is closed first,
/// so that the new one needs no spare publisher or subscriber slot.
fn reopen(
    link: &mut Box<dyn PlantLink>,
    open: &mut LinkOpener<'_>,
    k: u64,
) -> Result<(), PlantError> {
    drop(std::mem::replace(link, Box::new(Closed)));
    *link = open().map_err(|e| PlantError::from_link(k, e))?;
    Ok(())
}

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

/// Applies the optional OS knobs; each one that fails is a warning, not an error. Returns the
/// warnings.
pub fn apply_os_knobs(rt: &RealtimeConfig) -> Vec<String> {
    let mut warnings = Vec::new();
    if let Some(cpu) = rt.cpu {
        let mut set = nix::sched::CpuSet::new();
        let r = set
            .set(cpu)
            .and_then(|()| nix::sched::sched_setaffinity(nix::unistd::Pid::from_raw(0), &set));
        if let Err(e) = r {
            warnings.push(format!("cannot pin the plant to CPU {cpu}: {e}"));
        }
    }
    if let Some(prio) = rt.fifo_priority {
        use thread_priority::{
            RealtimeThreadSchedulePolicy, ThreadPriority, ThreadPriorityValue, ThreadSchedulePolicy,
        };
        let r = ThreadPriorityValue::try_from(prio)
            .map_err(|e| e.to_string())
            .and_then(|v| {
                thread_priority::set_thread_priority_and_policy(
                    thread_priority::thread_native_id(),
                    ThreadPriority::Crossplatform(v),
                    ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
                )
                .map_err(|e| format!("{e:?}"))
            });
        if let Err(e) = r {
            warnings.push(format!(
                "cannot run the plant with SCHED_FIFO priority {prio}: {e}"
            ));
        }
    }
    if rt.lock_memory {
        use nix::sys::mman::{mlockall, MlockAllFlags};
        if let Err(e) = mlockall(MlockAllFlags::MCL_CURRENT | MlockAllFlags::MCL_FUTURE) {
            warnings.push(format!("cannot lock the plant's memory: {e}"));
        }
    }
    warnings
}

/// Runs the plant in real time. `open` gives the link (again after the controller died).
/// The run lasts its configured duration whatever the controller does; it fails when the
/// controller is still lost at the end, when a `stop` policy triggers, or when it is
/// interrupted — with every step recorded either way.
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
    let dt_ns = spec.cfg.dt_ns();
    let budget = Duration::from_nanos((dt_ns as f64 * rt.command_budget) as u64);
    let margin = Duration::from_secs_f64(rt.spin_margin);
    let on_miss = spec.cfg.plant.on_miss;
    let mut hello_state = s.invitation(0);
    let handovers = spec.cfg.handover_steps();
    // The step of the hand-over whose next controller has not answered yet. Its first
    // `lost_after` steps without a command are misses (plant.on_miss), not a loss.
    let mut handing_over: Option<u64> = None;
    // Consecutive steps without a valid command since the last one applied, whichever
    // controller sent it: a hand-over does not restart the count.
    let mut misses: u32 = 0;
    // The first step without a bound controller (lost, or handed over from): the plant
    // invites the next one from there.
    let mut lost_at: Option<u64> = None;
    // Whether the loss has been declared (realtime.on_lost applies), after a loss or a
    // hand-over gap of `lost_after` steps.
    let mut declared_lost = false;
    let mut stall: Option<(u64, Duration)> = None;
    let dt = Duration::from_nanos(dt_ns);
    let stall_after = STALL_AFTER.max(dt * 10);
    let start = Instant::now();
    let result = (|| {
        for k in 0..spec.cfg.steps() {
            s.check_stop()?;
            let deadline = start + Duration::from_nanos(dt_ns.saturating_mul(k));
            wait_until(deadline, rt.wait, margin);
            let woke = Instant::now();
            // A step that starts more than STALL_AFTER late opens a stall: the overdue steps
            // run back to back until one starts within a period of its time, which ends it.
            let late = woke.saturating_duration_since(deadline);
            if late > stall_after || (stall.is_some() && late > dt) {
                let st = stall.get_or_insert((k, Duration::ZERO));
                st.1 = st.1.max(late);
            } else if let Some((from, max_late)) = stall.take() {
                rec.event(&Event::CaughtUp {
                    from,
                    to: k,
                    max_late_s: max_late.as_secs_f64(),
                })?;
            }
            if handovers.contains(&k) {
                // The run ended for the controller driving it; the next one is invited like a
                // controller after a loss, and the steps until it answers use plant.on_miss.
                let _ = link.send_state(&PlantState::zeroed(cosim_common::msg::Header::with(
                    &s.hello,
                    MsgKind::End,
                    k,
                )));
                rec.event(&Event::HandOver { step: k })?;
                // A controller already lost stays lost: its on_lost torque goes on.
                if lost_at.is_none() {
                    lost_at = Some(k);
                }
                handing_over = Some(k);
                hello_state = s.invitation(k);
            }
            let until = deadline + budget;
            let state = s.plant.observe(&s.hello);
            let mut latency = f64::NAN;
            // Why the step has no valid command; text is only built when something failed,
            // so a step that gets its command allocates nothing.
            let mut reason: Cow<'static, str> = Cow::Borrowed("no command in time");
            let mut peer_gone = false;
            // Whether that failure was the peer's own end (its node or token gone), which a
            // link may get over without being opened anew; any other link error reopens it.
            let mut peer_ended = false;
            let mut applied = false;
            let mut restart_basis = false;
            if lost_at.is_none() {
                let sent = Instant::now();
                if let Err(e) = link.send_state(&state) {
                    peer_ended = matches!(e, TransportError::PeerGone { .. });
                    reason = e.to_string().into();
                    peer_gone = true;
                }
                if !peer_gone {
                    match s.receive(link.as_mut(), k, until, rec)? {
                        Received::Command(cmd) => {
                            latency = sent.elapsed().as_secs_f64();
                            s.apply(&state, &cmd, rec)?;
                            applied = true;
                        }
                        Received::Rejected(detail) => reason = detail.into(),
                        Received::Aborted(step, why) => {
                            reason = format!(
                                "the controller aborted at step {step}{}",
                                why.map(|r| format!(": {r}")).unwrap_or_default()
                            )
                            .into();
                            misses = rt.lost_after;
                        }
                        Received::Link(TransportError::Timeout { .. }) => {
                            rec.event(&Event::Missed { step: k })?;
                        }
                        Received::Link(TransportError::Interrupted { .. }) => {
                            return Err(PlantError::Interrupted { step: k });
                        }
                        Received::Link(e) => {
                            peer_ended = matches!(e, TransportError::PeerGone { .. });
                            reason = e.to_string().into();
                            peer_gone = true;
                        }
                    }
                }
            } else {
                // Invite a controller: every period a Hello; its Hello reply brings it back.
                let _ = link.send_state(&hello_state);
                loop {
                    let cmd = match link.recv_command(until) {
                        Ok(cmd) => cmd,
                        Err(TransportError::Interrupted { .. }) => {
                            return Err(PlantError::Interrupted { step: k });
                        }
                        Err(TransportError::PeerGone { .. }) => {
                            // The lost controller is now known dead: the link forgets it, or a
                            // fresh one cleans it up and can see the next one.
                            if !link.ready_for_next_controller() {
                                reopen(&mut link, open, k)?;
                            }
                            break;
                        }
                        Err(_) => break,
                    };
                    let h = cmd.header;
                    // A controller's token is never 0, and never the tag the plant has been
                    // sending (that would be a copy of one of its own headers).
                    let ours = h.run_token == s.hello.run_token
                        && h.controller_token != 0
                        && h.controller_token != s.hello.controller_token;
                    if ours && h.msg_kind() == Some(MsgKind::Hello) {
                        match s.check_hello(&cmd) {
                            Ok(()) => {
                                s.bind(h.controller_token);
                                link.controller_taken_back();
                                lost_at = None;
                                handing_over = None;
                                misses = 0;
                                restart_basis = true;
                                rec.event(&Event::ControllerBack { step: k + 1 })?;
                                rec.event(&Event::ControllerBound {
                                    step: k + 1,
                                    name: cmd.controller_name().as_deref(),
                                })?;
                            }
                            Err(e) => rec.event(&Event::Warning(&format!(
                                "a controller was refused: {e}"
                            )))?,
                        }
                        break;
                    }
                    // Late answers of the lost controller are dropped; anything else is not
                    // from a controller of this run.
                    if !(ours && h.controller_token == s.controller) {
                        s.stats.foreign_messages += 1;
                        rec.event(&Event::Foreign {
                            step: k,
                            detail: &crate::session::foreign_detail(&h),
                        })?;
                    }
                }
            }
            if applied {
                misses = 0;
            } else {
                misses = misses.saturating_add(1);
                if lost_at.is_none() && (peer_gone || misses >= rt.lost_after) {
                    lost_at = Some(k);
                    declared_lost = true;
                    hello_state = s.invitation(k);
                    let detail = if peer_gone {
                        reason.to_string()
                    } else {
                        format!("{misses} consecutive steps without a valid command")
                    };
                    rec.event(&Event::ControllerLost {
                        step: k,
                        detail: &detail,
                    })?;
                    if rt.on_lost == MissPolicy::Stop {
                        return Err(PlantError::ControllerLost { step: k, detail });
                    }
                    if peer_gone && !(peer_ended && link.ready_for_next_controller()) {
                        // The old link's peer is dead or the link failed; a fresh one cleans
                        // it up and waits for a new controller.
                        reopen(&mut link, open, k)?;
                    }
                } else if let Some(at) = handing_over.filter(|_| !declared_lost) {
                    if misses >= rt.lost_after {
                        // No controller took over in time: the hold ends here, as after a
                        // loss; the next controller is still invited every period.
                        declared_lost = true;
                        let detail = format!(
                            "{misses} consecutive steps without a valid command; no controller \
                             took over after the hand-over at step {at}"
                        );
                        rec.event(&Event::ControllerLost {
                            step: k,
                            detail: &detail,
                        })?;
                        if rt.on_lost == MissPolicy::Stop {
                            return Err(PlantError::ControllerLost { step: k, detail });
                        }
                    }
                }
                let policy = if declared_lost { rt.on_lost } else { on_miss };
                s.apply_fallback(&state, policy, &reason, rec)?;
            }
            if restart_basis {
                // This step had no command from it yet (on_lost after a loss); its commands
                // apply from the next one.
                declared_lost = false;
                // The rejoining controller builds its null basis from the next state (k + 1);
                // the logged one starts afresh there too, after this step's row.
                s.plant.restart_null_basis();
            }
            rec.timing(&Timing {
                step: k,
                lateness: woke.saturating_duration_since(deadline).as_secs_f64(),
                latency,
                busy: woke.elapsed().as_secs_f64(),
            })?;
        }
        Ok::<(), PlantError>(())
    })();
    // A lost controller acknowledges nothing: tell whoever listens, but do not wait.
    let failure = match (&result, lost_at, handing_over) {
        (Err(e), _, _) => Some(format!("plant: {e}")),
        (Ok(()), Some(_), Some(step)) => Some(format!(
            "plant: the run was handed over at step {step} and no controller took over"
        )),
        (Ok(()), Some(step), None) => Some(format!(
            "plant: the controller was lost at step {step} and had not come back"
        )),
        (Ok(()), None, _) => None,
    };
    s.close(link.as_mut(), failure.as_deref(), lost_at.is_none());
    if let Some((from, max_late)) = stall {
        let _ = rec.event(&Event::CaughtUp {
            from,
            to: s.plant.step(),
            max_late_s: max_late.as_secs_f64(),
        });
    }
    match (result, lost_at) {
        (Ok(()), Some(step)) => Err(PlantError::ControllerLost {
            step: handing_over.unwrap_or(step),
            detail: if handing_over.is_some() {
                "no controller took over after the hand-over".into()
            } else {
                "still lost when the run ended".into()
            },
        }),
        (r, _) => r.map(|()| s.stats),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A knob the OS cannot honour (a CPU that does not exist) is a warning, not a failure.
    #[test]
    fn impossible_os_knobs_are_warnings() {
        let rt = RealtimeConfig {
            cpu: Some(100_000),
            ..RealtimeConfig::default()
        };
        let w = apply_os_knobs(&rt);
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(w[0].contains("CPU 100000"), "{w:?}");
        assert!(apply_os_knobs(&RealtimeConfig::default()).is_empty());
    }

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
