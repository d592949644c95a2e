//! Where the two processes of a run execute and how they wait for each other, chosen from the
//! CPUs this process may use and the CPUs other runs already hold.
//!
//! Measured on a 2-core machine (docs/performance.md): a lockstep pair on two CPUs of its own
//! that polls before it blocks ([`WaitStrategy::Hybrid`]) steps at about half the in-process
//! rate; the same pair blocking on two CPUs pays a cross-core wake-up per message (about 13 k
//! steps/s), and blocking with both processes on one CPU costs one CPU's time in all and steps
//! at about 90 k steps/s. Spinning on a CPU that another process needs starves that process.
//! Hence the rule of [`decide`]:
//!
//! | CPUs free for this run | waiting | where |
//! |---|---|---|
//! | two or more | hybrid | plant on one, controller on another |
//! | one | block | both on it |
//! | none (other runs hold them all) | block | both on one CPU shared with another run |
//!
//! A CPU is *held* by a run while a launcher keeps an exclusive lock on its claim file
//! ([`claim_dir`]`/cpuN.lock`, see [`CpuClaims`]); the kernel drops the lock when the
//! launcher exits, however it exits, so a crashed run never keeps a CPU. A run that shares a
//! CPU holds one of its share files (`cpuN.shareK.lock`, the lowest free K) and goes to the
//! CPU with the fewest sharers; a CPU counts as free only with neither an owner nor a sharer. Runs of different launchers on one machine thereby spread over
//! the CPUs instead of spinning against each other or piling onto one.
//!
//! Sharing costs more than the CPU time it divides (the processes evict each other's caches
//! at every wake-up): measured on 2 CPUs, 8 pairs all at once deliver about two thirds of the
//! runs per second of the same pairs started at most one per CPU at a time (`cosim bench
//! --only many`, docs/performance.md). A launcher that starts several pairs itself should
//! start at most one per CPU at a time.
//!
//! A waiting strategy or CPUs given on the command line override the choice ([`place`]).
//! The outcome is a [`Placement`], which the plant writes into `summary.json`.
//!
//! (About 560 lines of code and 240 of tests in one file: the claim files, [`decide`] and
//! [`place`] are one rule, who holds which CPU, and the tests, most of them on claim
//! directories of their own, cover the rule and the claim files' refusals together.)

use std::fs::{File, OpenOptions, TryLockError};
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::wait::WaitStrategy;

/// Environment variable naming the directory of the claim files (default: see
/// [`claim_dir`]).
pub const CLAIM_DIR_ENV: &str = "COSIM_CPU_CLAIMS";

/// Which CPUs a run's processes go to, as asked on the command line (`--cpus`).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum CpuRequest {
    /// The launcher chooses ([`decide`]).
    #[default]
    Auto,
    /// No pinning: the scheduler places the processes.
    Unpinned,
    /// The plant on the first CPU, the controller on the second (on the first when only one
    /// is given).
    Cpus(Vec<usize>),
}

impl std::str::FromStr for CpuRequest {
    type Err = String;

    /// Parses `auto`, `none`, `A` or `A,B` (CPU numbers).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let s = s.trim();
        match s {
            "auto" => return Ok(Self::Auto),
            "none" => return Ok(Self::Unpinned),
            _ => {}
        }
        let cpus = s
            .split(',')
            .map(|c| {
                c.trim().parse::<usize>().map_err(|_| {
                    format!("{c:?} is not a CPU number; use auto, none, A or A,B (e.g. 0,1)")
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        if cpus.len() > 2 {
            return Err(format!(
                "{s:?} names {} CPUs; a run has two processes: give A (both on CPU A) or A,B",
                cpus.len()
            ));
        }
        Ok(Self::Cpus(cpus))
    }
}

impl std::fmt::Display for CpuRequest {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Auto => f.write_str("auto"),
            Self::Unpinned => f.write_str("none"),
            Self::Cpus(c) => {
                let s: Vec<String> = c.iter().map(usize::to_string).collect();
                f.write_str(&s.join(","))
            }
        }
    }
}

/// Where a run's two processes execute and how they wait, as `summary.json` records it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Placement {
    /// How both processes wait for each other.
    pub wait: WaitStrategy,
    /// The CPU the plant process is pinned to; `None`: not pinned.
    pub plant_cpu: Option<usize>,
    /// The CPU the controller process is pinned to; `None`: not pinned.
    pub controller_cpu: Option<usize>,
    /// `"launcher"` when the launcher chose the CPUs, `"command line"` when they were given.
    pub chosen_by: String,
    /// Why, in words: the CPUs that were free and the rule that applied.
    pub reason: String,
}

/// Claims on CPUs, held until dropped (or until the process exits).
#[derive(Debug, Default)]
pub struct CpuClaims {
    held: Vec<(usize, File)>,
}

impl CpuClaims {
    /// The CPUs claimed.
    pub fn cpus(&self) -> Vec<usize> {
        self.held.iter().map(|(c, _)| *c).collect()
    }
}

/// The directory of the claim files: `$COSIM_CPU_CLAIMS`; else `cosim-cpus` in the user's
/// runtime directory (`$XDG_RUNTIME_DIR`, which only the user may enter); else
/// `cosim-cpus-UID` in the system's temporary directory.
///
/// Claims coordinate the runs of one user: the directory and its files belong to that user
/// and nobody else may write them ([`try_claim_in`] refuses them otherwise). Runs of other
/// users do not see these claims; dividing a machine's CPUs between users is the
/// scheduler's or a batch system's job.
pub fn claim_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os(CLAIM_DIR_ENV) {
        return PathBuf::from(dir);
    }
    match std::env::var_os("XDG_RUNTIME_DIR").map(PathBuf::from) {
        Some(run) if run.is_absolute() => run.join("cosim-cpus"),
        _ => std::env::temp_dir().join(format!("cosim-cpus-{}", nix::unistd::geteuid())),
    }
}

/// Tries to claim `cpu` for this process in [`claim_dir`]: `Ok(Some(file))` holds it,
/// `Ok(None)` means another run holds it, an error that the claim files cannot be used here.
pub fn try_claim(cpu: usize) -> std::io::Result<Option<File>> {
    try_claim_in(&claim_dir(), cpu)
}

/// [`try_claim`] with the claim files in `dir`.
///
/// Refused with an error, so that the run goes unpinned and says why: a `dir` that is a
/// symbolic link, not a directory, owned by another user or writable by group or others;
/// a claim file that is a link, not a regular file, has other names (hard links), is owned
/// by another user or is writable by group or others. Nothing is ever followed, created
/// through a link or has its mode changed: a missing `dir` is made `0700`, a missing claim
/// file `0600`, and an existing one is only opened and locked.
pub fn try_claim_in(dir: &std::path::Path, cpu: usize) -> std::io::Result<Option<File>> {
    try_lock_in(dir, &format!("cpu{cpu}.lock"))
}

fn refused(what: String) -> std::io::Error {
    std::io::Error::new(std::io::ErrorKind::PermissionDenied, what)
}

/// Checks that `md` (of `what`, with `lstat`'s view) belongs to this user and that no other
/// user may write it.
fn owned_and_private(md: &std::fs::Metadata, what: &std::path::Path) -> std::io::Result<()> {
    use std::os::unix::fs::MetadataExt;
    let me = nix::unistd::geteuid().as_raw();
    if md.uid() != me {
        return Err(refused(format!(
            "{} belongs to user {}, not to this user ({me})",
            what.display(),
            md.uid()
        )));
    }
    if md.mode() & 0o022 != 0 {
        return Err(refused(format!(
            "{} may be written by other users (mode {:o})",
            what.display(),
            md.mode() & 0o7777
        )));
    }
    Ok(())
}

/// Makes `dir` (mode `0700`) where it is missing, then checks it as [`try_claim_in`] says.
fn claim_dir_checked(dir: &std::path::Path) -> std::io::Result<()> {
    use std::os::unix::fs::DirBuilderExt;
    if std::fs::symlink_metadata(dir).is_err() {
        if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent)?;
        }
        // mkdir(2) never follows a link at the last component; another process that made it
        // first is checked below like any existing directory.
        match std::fs::DirBuilder::new().mode(0o700).create(dir) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
            Err(e) => return Err(e),
        }
    }
    let md = std::fs::symlink_metadata(dir)?;
    if md.file_type().is_symlink() {
        return Err(refused(format!(
            "{} is a symbolic link, which claims never follow",
            dir.display()
        )));
    }
    if !md.is_dir() {
        return Err(refused(format!("{} is not a directory", dir.display())));
    }
    owned_and_private(&md, dir)
}

/// Opens (creating them where missing) `dir` and its file `name`, as [`try_claim_in`] says,
/// and tries an exclusive lock on the file: `Ok(Some(file))` holds it, `Ok(None)` means
/// another holder has it.
fn try_lock_in(dir: &std::path::Path, name: &str) -> std::io::Result<Option<File>> {
    use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
    claim_dir_checked(dir)?;
    let path = dir.join(name);
    let file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .mode(0o600)
        // O_NOFOLLOW: a link in the claim file's place fails the open (ELOOP) instead of
        // creating or opening its target; O_NONBLOCK: a FIFO there does not hold the open.
        .custom_flags((nix::fcntl::OFlag::O_NOFOLLOW | nix::fcntl::OFlag::O_NONBLOCK).bits())
        .open(&path)
        .map_err(|e| {
            if e.raw_os_error() == Some(nix::libc::ELOOP) {
                refused(format!(
                    "{} is a symbolic link, which claims never follow",
                    path.display()
                ))
            } else {
                std::io::Error::new(e.kind(), format!("{}: {e}", path.display()))
            }
        })?;
    let md = file.metadata()?;
    if !md.is_file() {
        return Err(refused(format!("{} is not a regular file", path.display())));
    }
    if md.nlink() != 1 {
        return Err(refused(format!(
            "{} has {} names (hard links); a claim file has one",
            path.display(),
            md.nlink()
        )));
    }
    owned_and_private(&md, &path)?;
    match file.try_lock() {
        Ok(()) => Ok(Some(file)),
        Err(TryLockError::WouldBlock) => Ok(None),
        Err(TryLockError::Error(e)) => Err(e),
    }
}

/// Most runs counted sharing one CPU (share files per CPU).
pub const MAX_SHARERS: usize = 64;

/// Joins the CPU of `allowed` with the fewest sharers, by holding its lowest free share file
/// in `dir`; ties go to the earlier CPU in `allowed` from position `start` on. `Ok(None)` when
/// every share file of every CPU is held.
pub fn share_least_used_in(
    dir: &std::path::Path,
    allowed: &[usize],
    start: usize,
) -> std::io::Result<Option<(usize, File)>> {
    let mut best: Option<(usize, usize, File)> = None;
    let n = allowed.len().max(1);
    for i in 0..allowed.len() {
        let cpu = allowed[(start + i) % n];
        let (held, free) = sharers_in(dir, cpu)?;
        if let Some(file) = free {
            if best.as_ref().is_none_or(|b| held < b.1) {
                // The earlier candidate's lock is released as it drops.
                best = Some((cpu, held, file));
            }
        }
    }
    Ok(best.map(|(cpu, _, f)| (cpu, f)))
}

/// How many runs share `cpu` (share files held by others), and the lowest free share file,
/// held.
fn sharers_in(dir: &std::path::Path, cpu: usize) -> std::io::Result<(usize, Option<File>)> {
    let (mut held, mut free) = (0, None);
    for k in 1..=MAX_SHARERS {
        match try_lock_in(dir, &format!("cpu{cpu}.share{k}.lock"))? {
            None => held += 1,
            Some(f) if free.is_none() => free = Some(f),
            Some(_) => {}
        }
    }
    Ok((held, free))
}

/// The CPUs this process may run on (its affinity mask), in increasing order; all online CPUs
/// where the mask cannot be read.
pub fn allowed_cpus() -> Vec<usize> {
    match nix::sched::sched_getaffinity(nix::unistd::Pid::from_raw(0)) {
        Ok(set) => (0..nix::sched::CpuSet::count())
            .filter(|&c| set.is_set(c).unwrap_or(false))
            .collect(),
        Err(_) => (0..std::thread::available_parallelism().map_or(1, usize::from)).collect(),
    }
}

/// Pins process `pid` (all threads it creates from now on) to `cpu`.
pub fn pin_process(pid: u32, cpu: usize) -> Result<(), String> {
    let mut set = nix::sched::CpuSet::new();
    set.set(cpu).map_err(|e| format!("CPU {cpu}: {e}"))?;
    let pid = i32::try_from(pid).map_err(|_| format!("process id {pid} out of range"))?;
    nix::sched::sched_setaffinity(nix::unistd::Pid::from_raw(pid), &set)
        .map_err(|e| format!("cannot pin process {pid} to CPU {cpu}: {e}"))
}

/// Lets the calling thread run on any of `cpus` (e.g. a helper thread of a pinned process
/// that should also use its peer's CPU).
pub fn allow_this_thread(cpus: &[usize]) -> Result<(), String> {
    let mut set = nix::sched::CpuSet::new();
    for &cpu in cpus {
        set.set(cpu).map_err(|e| format!("CPU {cpu}: {e}"))?;
    }
    nix::sched::sched_setaffinity(nix::unistd::Pid::from_raw(0), &set)
        .map_err(|e| format!("cannot move this thread to CPUs {}: {e}", cpu_list(cpus)))
}

/// `0-3`, `0,2`: a list of CPUs as `taskset` and the kernel write them.
fn cpu_list(cpus: &[usize]) -> String {
    let mut parts: Vec<String> = Vec::new();
    let mut i = 0;
    while i < cpus.len() {
        let mut j = i;
        while j + 1 < cpus.len() && cpus[j + 1] == cpus[j] + 1 {
            j += 1;
        }
        parts.push(if j > i + 1 {
            format!("{}-{}", cpus[i], cpus[j])
        } else if j == i + 1 {
            format!("{},{}", cpus[i], cpus[j])
        } else {
            cpus[i].to_string()
        });
        i = j + 1;
    }
    parts.join(",")
}

/// The launcher's rule (see the module documentation): with `wait` given, the placement that
/// suits it; otherwise hybrid on two CPUs when `free` holds two, else block on one CPU — a
/// free one, or when none is free `shared`, the CPU to share with other runs.
pub fn decide(
    wait: Option<WaitStrategy>,
    allowed: &[usize],
    free: &[usize],
    shared: usize,
) -> Placement {
    let launcher = |wait, plant_cpu, controller_cpu, reason: String| Placement {
        wait,
        plant_cpu,
        controller_cpu,
        chosen_by: "launcher".into(),
        reason,
    };
    let given = if wait.is_some() {
        " (--wait given)"
    } else {
        ""
    };
    let of = cpu_list(allowed);
    match (wait, free) {
        (None | Some(WaitStrategy::Spin | WaitStrategy::Hybrid), [a, b, ..]) => {
            let w = wait.unwrap_or(WaitStrategy::Hybrid);
            launcher(
                w,
                Some(*a),
                Some(*b),
                format!(
                    "CPUs {a} and {b} of {of} were free: the plant on {a}, the controller on \
                     {b}, waiting {w}{given}"
                ),
            )
        }
        (None | Some(WaitStrategy::Block), [a, ..]) => launcher(
            WaitStrategy::Block,
            Some(*a),
            Some(*a),
            format!(
                "CPU {a} of {of} was free{}: both processes on it, blocking{given}",
                if wait.is_none() {
                    " and no second one"
                } else {
                    ""
                }
            ),
        ),
        (Some(w @ (WaitStrategy::Spin | WaitStrategy::Hybrid)), _) => launcher(
            w,
            None,
            None,
            format!(
                "fewer than two CPUs of {of} were free for two processes that poll: not \
                 pinned, waiting {w}{given}"
            ),
        ),
        (None | Some(WaitStrategy::Block), []) => launcher(
            WaitStrategy::Block,
            Some(shared),
            Some(shared),
            format!(
                "no CPU of {of} was free (other runs hold them): both processes share CPU \
                 {shared}, the one with the fewest other runs, blocking{given}"
            ),
        ),
    }
}

/// The placement of one run: `cpus` as asked (checked against the CPUs this process may use)
/// and `wait` when given; otherwise [`decide`] over the CPUs that could be claimed. Returns
/// the claims, to be held for the run's duration. Claims that cannot be made (a claim
/// directory of another user, say) leave every allowed CPU counted free, and the reason says
/// so.
pub fn place(
    wait: Option<WaitStrategy>,
    cpus: &CpuRequest,
) -> Result<(Placement, CpuClaims), String> {
    let allowed = allowed_cpus();
    let mut claims = CpuClaims::default();
    match cpus {
        CpuRequest::Unpinned => Ok((
            Placement {
                wait: wait.unwrap_or(WaitStrategy::Hybrid),
                plant_cpu: None,
                controller_cpu: None,
                chosen_by: "command line".into(),
                reason: "not pinned (--cpus none)".into(),
            },
            claims,
        )),
        CpuRequest::Cpus(list) => {
            let (Some(&p), c) = (list.first(), list.get(1).copied()) else {
                return Err("--cpus names no CPU".into());
            };
            let c = c.unwrap_or(p);
            for cpu in [p, c] {
                if !allowed.contains(&cpu) {
                    return Err(format!(
                        "--cpus: CPU {cpu} is not one this process may use ({})",
                        cpu_list(&allowed)
                    ));
                }
            }
            // Held where possible, so that runs placed by the launcher keep off them.
            for cpu in if p == c { vec![p] } else { vec![p, c] } {
                if let Ok(Some(f)) = try_claim(cpu) {
                    claims.held.push((cpu, f));
                }
            }
            let w = wait.unwrap_or(if p == c {
                WaitStrategy::Block
            } else {
                WaitStrategy::Hybrid
            });
            Ok((
                Placement {
                    wait: w,
                    plant_cpu: Some(p),
                    controller_cpu: Some(c),
                    chosen_by: "command line".into(),
                    reason: format!("--cpus {}: the plant on {p}, the controller on {c}", cpus),
                },
                claims,
            ))
        }
        CpuRequest::Auto => {
            let want = if wait == Some(WaitStrategy::Block) {
                1
            } else {
                2
            };
            let spread = std::process::id() as usize;
            let n = allowed.len().max(1);
            let dir = claim_dir();
            let mut unavailable = None;
            // Start at a CPU that depends on the process id, so that runs started at once
            // try different CPUs first.
            for i in 0..allowed.len() {
                if claims.held.len() == want {
                    break;
                }
                let cpu = allowed[(spread + i) % n];
                // Free: no owner, and no run sharing it (an owner may leave its sharers behind).
                let claim = try_claim_in(&dir, cpu).and_then(|f| match f {
                    Some(f) => Ok(sharers_in(&dir, cpu)?.0.eq(&0).then_some(f)),
                    None => Ok(None),
                });
                match claim {
                    Ok(Some(f)) => claims.held.push((cpu, f)),
                    Ok(None) => {}
                    Err(e) => {
                        unavailable = Some(e);
                        break;
                    }
                }
            }
            let fallback = allowed.get(spread % n).copied().unwrap_or(0);
            let p = match &unavailable {
                None if claims.held.is_empty()
                    && wait != Some(WaitStrategy::Spin)
                    && wait != Some(WaitStrategy::Hybrid) =>
                {
                    let shared = match share_least_used_in(&dir, &allowed, spread) {
                        Ok(Some((cpu, f))) => {
                            claims.held.push((cpu, f));
                            cpu
                        }
                        _ => fallback,
                    };
                    decide(wait, &allowed, &[], shared)
                }
                None => {
                    let free = claims.cpus();
                    decide(wait, &allowed, &free, fallback)
                }
                Some(e) => {
                    // Other runs cannot be seen: pinning every run to the same CPUs would make
                    // them poll against each other, so the scheduler places them.
                    claims.held.clear();
                    let w = wait.unwrap_or(WaitStrategy::Hybrid);
                    Placement {
                        wait: w,
                        plant_cpu: None,
                        controller_cpu: None,
                        chosen_by: "launcher".into(),
                        reason: format!(
                            "the CPU claims in {} cannot be used ({e}), so other runs are not \
                             seen: not pinned, waiting {w}",
                            dir.display()
                        ),
                    }
                }
            };
            if p.plant_cpu == p.controller_cpu {
                // One CPU for the run: keep one claim (or share), let any other go.
                claims.held.truncate(1);
            }
            if p.plant_cpu.is_none() {
                claims.held.clear();
            }
            Ok((p, claims))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_free_cpus_give_each_process_its_own_and_hybrid_waiting() {
        let p = decide(None, &[0, 1, 2, 3], &[2, 3], 7);
        assert_eq!(p.wait, WaitStrategy::Hybrid);
        assert_eq!((p.plant_cpu, p.controller_cpu), (Some(2), Some(3)));
        assert_eq!(p.chosen_by, "launcher");
        assert!(p.reason.contains("CPUs 2 and 3 of 0-3"), "{}", p.reason);
    }

    #[test]
    fn one_free_cpu_puts_both_processes_on_it_blocking() {
        let p = decide(None, &[0, 1], &[1], 0);
        assert_eq!(p.wait, WaitStrategy::Block);
        assert_eq!((p.plant_cpu, p.controller_cpu), (Some(1), Some(1)));
    }

    #[test]
    fn no_free_cpu_shares_the_given_one_and_blocks() {
        let p = decide(None, &[4, 5, 6], &[], 5);
        assert_eq!(p.wait, WaitStrategy::Block);
        assert_eq!((p.plant_cpu, p.controller_cpu), (Some(5), Some(5)));
        assert!(p.reason.contains("other runs hold them"), "{}", p.reason);
    }

    #[test]
    fn sharers_are_counted_wherever_their_slots_are() {
        let dir = std::env::temp_dir().join(format!("cosim-count-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // CPU 0: slots 2 and 3 held (slot 1's sharer left); CPU 1: slot 1 held.
        let _a = try_lock_in(&dir, "cpu0.share2.lock").unwrap().unwrap();
        let _b = try_lock_in(&dir, "cpu0.share3.lock").unwrap().unwrap();
        let _c = try_lock_in(&dir, "cpu1.share1.lock").unwrap().unwrap();
        assert_eq!(sharers_in(&dir, 0).unwrap().0, 2);
        assert_eq!(sharers_in(&dir, 1).unwrap().0, 1);
        let (cpu, _f) = share_least_used_in(&dir, &[0, 1], 0).unwrap().unwrap();
        assert_eq!(cpu, 1, "one sharer is fewer than two");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn sharers_go_to_the_cpu_with_the_fewest_and_leave_when_dropped() {
        let dir = std::env::temp_dir().join(format!("cosim-share-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let allowed = [0, 1, 2];
        let mut held = Vec::new();
        // Six sharers spread two per CPU, whatever CPU each starts looking at.
        for start in [0, 0, 1, 1, 2, 0] {
            let (cpu, f) = share_least_used_in(&dir, &allowed, start).unwrap().unwrap();
            held.push((cpu, f));
        }
        let mut count = [0; 3];
        for (cpu, _) in &held {
            count[*cpu] += 1;
        }
        assert_eq!(count, [2, 2, 2], "{held:?}");
        // Two leave CPU 1: the next sharer goes there.
        held.retain(|(cpu, _)| *cpu != 1);
        let (cpu, _f) = share_least_used_in(&dir, &allowed, 0).unwrap().unwrap();
        assert_eq!(cpu, 1);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_given_wait_is_kept_and_placed_to_suit_it() {
        let p = decide(Some(WaitStrategy::Block), &[0, 1], &[0, 1], 0);
        assert_eq!(p.wait, WaitStrategy::Block);
        assert_eq!((p.plant_cpu, p.controller_cpu), (Some(0), Some(0)));
        let p = decide(Some(WaitStrategy::Spin), &[0, 1], &[0, 1], 0);
        assert_eq!(p.wait, WaitStrategy::Spin);
        assert_eq!((p.plant_cpu, p.controller_cpu), (Some(0), Some(1)));
        // Polling processes are never put together on one CPU.
        let p = decide(Some(WaitStrategy::Hybrid), &[0, 1], &[1], 0);
        assert_eq!(p.wait, WaitStrategy::Hybrid);
        assert_eq!((p.plant_cpu, p.controller_cpu), (None, None));
        assert!(p.reason.contains("--wait given"), "{}", p.reason);
    }

    #[test]
    fn cpu_lists_are_written_as_ranges() {
        assert_eq!(cpu_list(&[0, 1, 2, 3]), "0-3");
        assert_eq!(cpu_list(&[0, 1]), "0,1");
        assert_eq!(cpu_list(&[0, 2, 3, 4, 7]), "0,2-4,7");
        assert_eq!(cpu_list(&[5]), "5");
    }

    #[test]
    fn cpu_requests_parse_and_bad_ones_are_refused_by_name() {
        assert_eq!("auto".parse(), Ok(CpuRequest::Auto));
        assert_eq!("none".parse(), Ok(CpuRequest::Unpinned));
        assert_eq!("3".parse(), Ok(CpuRequest::Cpus(vec![3])));
        assert_eq!(" 0, 1 ".parse(), Ok(CpuRequest::Cpus(vec![0, 1])));
        let e = "0,x".parse::<CpuRequest>().unwrap_err();
        assert!(e.contains("\"x\" is not a CPU number"), "{e}");
        let e = "0,1,2".parse::<CpuRequest>().unwrap_err();
        assert!(e.contains("names 3 CPUs"), "{e}");
        for r in ["auto", "none", "3", "0,1"] {
            assert_eq!(r.parse::<CpuRequest>().unwrap().to_string(), r);
        }
    }

    #[test]
    fn a_claimed_cpu_is_refused_to_a_second_claim_until_released() {
        let dir = std::env::temp_dir().join(format!("cosim-claims-test-{}", std::process::id()));
        let cpu = allowed_cpus()[0];
        let first = try_claim_in(&dir, cpu).unwrap();
        assert!(first.is_some());
        // A second open of the file is a second claimant, even in this process.
        assert!(try_claim_in(&dir, cpu).unwrap().is_none());
        drop(first);
        assert!(try_claim_in(&dir, cpu).unwrap().is_some());
        let _ = std::fs::remove_dir_all(&dir);
    }

    fn private_scratch(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("cosim-claims-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn mode_of(p: &std::path::Path) -> u32 {
        use std::os::unix::fs::PermissionsExt;
        std::fs::symlink_metadata(p).unwrap().permissions().mode() & 0o7777
    }

    #[test]
    fn a_claim_file_that_is_a_link_is_refused_and_its_target_keeps_its_mode() {
        use std::os::unix::fs::PermissionsExt;
        let d = private_scratch("file-link");
        let victim = d.join("secret");
        std::fs::write(&victim, b"keep").unwrap();
        std::fs::set_permissions(&victim, std::fs::Permissions::from_mode(0o600)).unwrap();
        let claims = d.join("claims");
        std::fs::create_dir(&claims).unwrap();
        std::fs::set_permissions(&claims, std::fs::Permissions::from_mode(0o700)).unwrap();
        std::os::unix::fs::symlink(&victim, claims.join("cpu0.lock")).unwrap();
        let e = try_claim_in(&claims, 0).unwrap_err();
        assert!(e.to_string().contains("symbolic link"), "{e}");
        assert_eq!(mode_of(&victim), 0o600);
        assert_eq!(std::fs::read(&victim).unwrap(), b"keep");
        // A dangling link's target is not created.
        let absent = d.join("absent");
        std::os::unix::fs::symlink(&absent, claims.join("cpu1.lock")).unwrap();
        assert!(try_claim_in(&claims, 1).is_err());
        assert!(std::fs::symlink_metadata(&absent).is_err());
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_claim_directory_that_is_a_link_or_writable_by_others_is_refused() {
        use std::os::unix::fs::PermissionsExt;
        let d = private_scratch("dir");
        let real = d.join("real");
        std::fs::create_dir(&real).unwrap();
        let link = d.join("claims");
        std::os::unix::fs::symlink(&real, &link).unwrap();
        let e = try_claim_in(&link, 0).unwrap_err();
        assert!(e.to_string().contains("symbolic link"), "{e}");
        assert!(
            std::fs::read_dir(&real).unwrap().next().is_none(),
            "nothing made in it"
        );
        std::fs::set_permissions(&real, std::fs::Permissions::from_mode(0o1777)).unwrap();
        let e = try_claim_in(&real, 0).unwrap_err();
        assert!(e.to_string().contains("written by other users"), "{e}");
        // The claims never change a mode they did not set.
        assert_eq!(mode_of(&real), 0o1777);
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_missing_claim_directory_and_its_files_are_made_for_this_user_only() {
        let d = private_scratch("fresh");
        let claims = d.join("a").join("claims");
        let held = try_claim_in(&claims, 3).unwrap();
        assert!(held.is_some());
        assert_eq!(mode_of(&claims), 0o700);
        assert_eq!(mode_of(&claims.join("cpu3.lock")), 0o600);
        drop(held);
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_claim_file_writable_by_others_or_with_a_second_name_is_refused() {
        use std::os::unix::fs::PermissionsExt;
        let d = private_scratch("file-mode");
        let claims = d.join("claims");
        drop(try_claim_in(&claims, 0).unwrap());
        let f = claims.join("cpu0.lock");
        std::fs::set_permissions(&f, std::fs::Permissions::from_mode(0o666)).unwrap();
        let e = try_claim_in(&claims, 0).unwrap_err();
        assert!(e.to_string().contains("written by other users"), "{e}");
        assert_eq!(mode_of(&f), 0o666, "left as found");
        std::fs::set_permissions(&f, std::fs::Permissions::from_mode(0o600)).unwrap();
        std::fs::hard_link(&f, d.join("other-name")).unwrap();
        let e = try_claim_in(&claims, 0).unwrap_err();
        assert!(e.to_string().contains("hard links"), "{e}");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_claim_file_or_directory_of_another_user_is_refused() {
        use std::os::unix::fs::PermissionsExt;
        if !nix::unistd::geteuid().is_root() {
            eprintln!("skipped: giving a file to another user needs root");
            return;
        }
        let nobody = Some(nix::unistd::Uid::from_raw(65534));
        let d = private_scratch("owner");
        let claims = d.join("claims");
        drop(try_claim_in(&claims, 0).unwrap());
        nix::unistd::chown(&claims.join("cpu0.lock"), nobody, None).unwrap();
        let e = try_claim_in(&claims, 0).unwrap_err();
        assert!(e.to_string().contains("belongs to user 65534"), "{e}");
        let theirs = d.join("theirs");
        std::fs::create_dir(&theirs).unwrap();
        std::fs::set_permissions(&theirs, std::fs::Permissions::from_mode(0o755)).unwrap();
        nix::unistd::chown(&theirs, nobody, None).unwrap();
        let e = try_claim_in(&theirs, 0).unwrap_err();
        assert!(e.to_string().contains("belongs to user 65534"), "{e}");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn the_default_claim_directory_is_one_of_this_user() {
        let d = claim_dir();
        if std::env::var_os(CLAIM_DIR_ENV).is_none() {
            let name = d.file_name().unwrap().to_string_lossy().into_owned();
            let uid = nix::unistd::geteuid().to_string();
            assert!(
                name == "cosim-cpus" && d.starts_with(std::env::var_os("XDG_RUNTIME_DIR").unwrap())
                    || name == format!("cosim-cpus-{uid}"),
                "{}",
                d.display()
            );
        }
    }
}
