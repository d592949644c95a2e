//! The optional OS knobs of `[realtime]`: they act on the thread that runs the loop, so the
//! loop applies them itself. They are why the plant library depends on `nix` (CPU affinity,
//! `mlockall`) and `thread-priority` (SCHED_FIFO).

use cosim_common::formats::config::RealtimeConfig;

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
}
