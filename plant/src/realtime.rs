//! The plant against the wall clock (`--mode realtime`).
//!
//! Step k starts at the absolute time start + k·dt (no drift), publishes the state and waits
//! for the command answering it until start + k·dt + `command_budget`·dt. A command that does
//! not arrive by then is a missed step: it is counted, and the step is integrated with the
//! `plant.on_miss` torque (zero-order hold of the last torque by default); the late command is
//! skipped when it arrives. After `lost_after` consecutive missed steps the controller counts
//! as lost and the plant applies `realtime.on_lost` (damping by default) until a controller
//! answers its `Hello` again — a controller restarted under the same run id resumes from the
//! current state. Every step is logged with its timing.

use std::time::{Duration, Instant};

use cosim_common::config::{MissPolicy, RealtimeConfig, RtWait};
use cosim_common::msg::{Header, MsgKind, PlantState};
use cosim_common::transport::{PlantLink, TransportError};

use crate::output::{Event, Recorder, Timing};
use crate::session::{PlantSpec, Received, RunStats, Session};
use crate::PlantError;

/// Opens a (new) link to the controller; called at start and after a dead peer.
pub type LinkOpener<'a> = dyn FnMut() -> Result<Box<dyn PlantLink>, TransportError> + 'a;

/// Waits until `deadline` with the configured strategy.
pub fn wait_until(deadline: Instant, wait: RtWait, spin_margin: Duration) {
    let sleep_until = |t: Instant| {
        let now = Instant::now();
        if t > now {
            std::thread::sleep(t - now);
        }
    };
    match wait {
        RtWait::Sleep => sleep_until(deadline),
        RtWait::Spin | RtWait::Hybrid => {
            if wait == RtWait::Hybrid {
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
    let mut link = open().map_err(|source| PlantError::Transport { step: 0, source })?;
    s.handshake(link.as_mut(), Instant::now() + spec.connect_timeout)?;
    let dt_ns = spec.cfg.dt_ns();
    let budget = Duration::from_nanos((dt_ns as f64 * rt.command_budget) as u64);
    let margin = Duration::from_secs_f64(rt.spin_margin);
    let on_miss = spec.cfg.plant.on_miss;
    let hello_state = PlantState::zeroed(Header::with(&s.hello, MsgKind::Hello, 0));
    let mut misses: u32 = 0;
    let mut lost_at: Option<u64> = None;
    let start = Instant::now();
    let result = (|| {
        for k in 0..spec.cfg.steps() {
            s.check_stop()?;
            let deadline = start + Duration::from_nanos(dt_ns.saturating_mul(k));
            wait_until(deadline, rt.wait, margin);
            let woke = Instant::now();
            let until = deadline + budget;
            let state = s.plant.observe(&s.hello);
            let mut latency = f64::NAN;
            let mut reason = String::from("no command in time");
            let mut peer_gone = false;
            let mut applied = false;
            let mut restart_basis = false;
            if lost_at.is_none() {
                let sent = Instant::now();
                if let Err(e) = link.send_state(&state) {
                    reason = e.to_string();
                    peer_gone = true;
                }
                if !peer_gone {
                    match s.receive(link.as_mut(), k, until, rec)? {
                        Received::Command(cmd) => {
                            latency = sent.elapsed().as_secs_f64();
                            s.apply(&state, &cmd, rec)?;
                            applied = true;
                        }
                        Received::Rejected(detail) => reason = detail,
                        Received::Aborted(step) => {
                            reason = format!("the controller aborted at step {step}");
                            misses = rt.lost_after;
                        }
                        Received::Link(TransportError::Timeout { .. }) => {
                            rec.event(&Event::Missed { step: k })?;
                        }
                        Received::Link(e) => {
                            reason = e.to_string();
                            peer_gone = true;
                        }
                    }
                }
            } else {
                // Invite a controller: every period a Hello; its Hello reply brings it back.
                let _ = link.send_state(&hello_state);
                while let Ok(cmd) = link.recv_command(until) {
                    if cmd.header.msg_kind() == Some(MsgKind::Hello) {
                        match s.hello.check_peer(&cmd.header, "plant", "controller") {
                            Ok(()) => {
                                lost_at = None;
                                misses = 0;
                                restart_basis = true;
                                rec.event(&Event::ControllerBack { step: k + 1 })?;
                            }
                            Err(e) => rec.event(&Event::Warning(&format!(
                                "a controller was refused: {e}"
                            )))?,
                        }
                        break;
                    }
                }
            }
            if applied {
                misses = 0;
            } else {
                misses = misses.saturating_add(1);
                if lost_at.is_none() && (peer_gone || misses >= rt.lost_after) {
                    lost_at = Some(k);
                    let detail = if peer_gone {
                        reason.clone()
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
                    if peer_gone {
                        // The old link's peer is dead; a fresh one cleans it up and waits for a new one.
                        drop(std::mem::replace(
                            &mut link,
                            open().map_err(|source| PlantError::Transport { step: k, source })?,
                        ));
                    }
                }
                let policy = if lost_at.is_some() {
                    rt.on_lost
                } else {
                    on_miss
                };
                s.apply_fallback(&state, policy, &reason, rec)?;
            }
            if restart_basis {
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
    s.close(link.as_mut(), result.is_ok() && lost_at.is_none());
    match (result, lost_at) {
        (Ok(()), Some(step)) => Err(PlantError::ControllerLost {
            step,
            detail: "still lost when the run ended".into(),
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
        for wait in [RtWait::Sleep, RtWait::Spin, RtWait::Hybrid] {
            let deadline = Instant::now() + Duration::from_millis(3);
            wait_until(deadline, wait, Duration::from_micros(500));
            assert!(Instant::now() >= deadline, "{wait:?}");
        }
    }
}
