//! Runs one plant/controller pair, as two child processes or in one process.
//!
//! (About 1,150 lines of code and 70 of tests in one file: starting the two processes,
//! watching and signalling them (`Watched`, `Pair`), the registry of the launcher's children
//! and the clean-up of what a run leaves behind (`left_behind`, `end_leftovers`, the orphan
//! reaper) follow one set of rules about process groups and who reaps whom, which must agree
//! for nothing to outlive a run. The clean-up, about 280 lines from `Registry` to
//! `end_leftovers`, is the part that could become a module of its own.)

use std::collections::{BTreeMap, HashSet, VecDeque};
use std::io::{Read, Write};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStderr, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use cosim_common::formats::config::RunConfig;
use cosim_common::placement::{pin_process, place, CpuClaims, CpuRequest, Placement};
use cosim_common::transport::args::TransportArgs;
use cosim_common::transport::TransportKind;
use cosim_common::wait::WaitStrategy;
use cosim_controller::inprocess::InProcessLink;
use cosim_controller::runtime::ControllerRuntime;
use cosim_controller::ControllerKind;
use cosim_plant::output::Summary;
pub use cosim_plant::Mode;
use nix::sys::signal::{kill, killpg, Signal};
use nix::sys::wait::{waitpid, WaitPidFlag};
use nix::unistd::Pid;
use std::sync::atomic::Ordering;

/// Where the controller runs and, in its own process, how the plant reaches it
/// (`--transport`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunTransport {
    /// One process, the plant calling the controller directly (the determinism reference).
    InProcess,
    /// Plant and controller as two processes over this transport.
    Processes(TransportKind),
}

impl Default for RunTransport {
    fn default() -> Self {
        RunTransport::Processes(TransportKind::default())
    }
}

impl std::fmt::Display for RunTransport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RunTransport::InProcess => f.write_str("in-process"),
            RunTransport::Processes(kind) => kind.fmt(f),
        }
    }
}

impl std::str::FromStr for RunTransport {
    type Err = String;

    /// `in-process`, or a transport between two processes by its name (`ipc`: the default
    /// one), as the plant and controller processes parse it.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "in-process" | "inprocess" => Ok(RunTransport::InProcess),
            _ => s
                .parse()
                .map(RunTransport::Processes)
                .map_err(|e: String| format!("{e}; or in-process (one process)")),
        }
    }
}

/// Which controller a run uses.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ControllerChoice {
    /// A built-in law, run by `cosim controller` (or in this process).
    Builtin(ControllerKind),
    /// A program of the user's: `argv[0]` and its arguments, to which the launcher appends the
    /// flags every controller process takes (`--run ID --config FILE`, `--no-torque-limits`
    /// when asked, `--wait`, `--transport`); see docs/controllers.md.
    Command(Vec<String>),
}

impl ControllerChoice {
    /// How the run's label and messages name it: the built-in name, or the command line.
    pub fn describe(&self) -> String {
        match self {
            ControllerChoice::Builtin(kind) => kind.name().to_string(),
            ControllerChoice::Command(argv) => argv.join(" "),
        }
    }
}

impl From<ControllerKind> for ControllerChoice {
    fn from(kind: ControllerKind) -> Self {
        ControllerChoice::Builtin(kind)
    }
}

/// One fully resolved run.
#[derive(Debug, Clone)]
pub struct RunSpec {
    /// Run id (names the iceoryx2 services).
    pub run_id: String,
    /// Configuration file given to both sides.
    pub config: PathBuf,
    /// Controller: built-in or a command of the user's.
    pub controller: ControllerChoice,
    /// Output directory.
    pub out: PathBuf,
    /// Label in summary and figure.
    pub label: String,
    /// Remove the actuator limits on both sides.
    pub no_torque_limits: bool,
    /// One process, or two and the transport between them.
    pub transport: RunTransport,
    /// Lockstep or real time.
    pub mode: Mode,
    /// How the two processes wait for each other; `None`: chosen with the CPUs
    /// ([`cosim_common::placement`]).
    pub wait: Option<WaitStrategy>,
    /// Which CPUs the two processes go to.
    pub cpus: CpuRequest,
    /// Show no progress on stderr (the plant's `--quiet`).
    pub quiet: bool,
    /// Replace the outputs of an earlier run in `out`.
    pub force: bool,
}

/// A run id unique to this invocation: process id and wall-clock nanoseconds.
pub fn fresh_run_id(prefix: &str) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() % 1_000_000_000_000)
        .unwrap_or(0);
    format!("{prefix}-{}-{nanos}", std::process::id())
}

/// The configuration a command runs with `settings` (`KEY=VALUE`, `--set`) applied: `config`
/// itself when there are none; otherwise the configuration with them, checked, written to
/// `out/config.toml` (the output directory checked as a run's first; an earlier
/// `config.toml` is replaced only with `force`), and that file's path.
pub fn configuration_with_settings(
    config: &Path,
    settings: &[String],
    out: &Path,
    force: bool,
) -> anyhow::Result<PathBuf> {
    if settings.is_empty() {
        return Ok(config.to_path_buf());
    }
    let text = cosim_common::formats::read_text_file(
        config,
        cosim_common::formats::config::MAX_CONFIG_BYTES,
    )
    .with_context(|| format!("cannot read {}", config.display()))?;
    let text = cosim_common::formats::sweep::apply_settings(&text, config, settings)
        .map_err(anyhow::Error::msg)?;
    let written = out.join("config.toml");
    RunConfig::from_toml_str(&text, &written)?;
    cosim_plant::out_dir::check(out, &["config.toml"], force)?;
    cosim_plant::out_dir::replace_file(&written, text.as_bytes())?;
    Ok(written)
}

/// Runs the spec and returns the plant's summary.
pub fn run(spec: &RunSpec) -> anyhow::Result<Summary> {
    let mut cfg = RunConfig::from_file(&spec.config)?;
    if spec.no_torque_limits {
        cfg.remove_torque_limits();
    }
    if spec.mode == Mode::Realtime && spec.transport == RunTransport::InProcess {
        bail!("real-time mode needs plant and controller in two processes: drop --transport in-process (or use --mode lockstep)");
    }
    if spec.mode == Mode::Realtime && cfg.effects.is_active() {
        bail!(
            "{}: [effects] delays and loses commands in lockstep only (in real time the bus \
             itself does): use --mode lockstep or remove the section",
            spec.config.display()
        );
    }
    if !cfg.handover.is_empty() && spec.transport == RunTransport::InProcess {
        bail!(
            "{}: [[handover]] passes the run to other controller processes: drop --transport \
             in-process",
            spec.config.display()
        );
    }
    match spec.transport {
        RunTransport::InProcess => {
            let ControllerChoice::Builtin(kind) = spec.controller else {
                bail!("a controller command runs as a process of its own: drop --transport in-process");
            };
            let model = cfg.model()?;
            let runtime = ControllerRuntime::new(&cfg, &model, kind)?;
            let mut link = InProcessLink::new(runtime, spec.run_id.clone());
            cosim_plant_cli::run_with_outputs(
                &spec.run_id,
                cfg,
                &spec.label,
                &spec.out,
                spec.force,
                spec.quiet,
                &mut link,
            )
        }
        RunTransport::Processes(kind) => run_processes(spec, kind, &cfg),
    }
}

/// A controller command (`what` names where it was given, for the error) split as a shell
/// splits words (quotes, backslashes), not empty.
pub fn split_command(what: &str, cmd: &str) -> anyhow::Result<Vec<String>> {
    match shlex::split(cmd) {
        Some(argv) if !argv.is_empty() => Ok(argv),
        Some(_) => bail!("{what} is empty"),
        None => bail!("{what} {cmd:?}: unbalanced quotes or a trailing backslash"),
    }
}

/// The program and arguments of the controller process `choice` for run `run_id`: a
/// built-in one as `cosim controller --controller NAME` (`cosim` being the executable at
/// `cosim`), a command as given; both with the flags of every controller process appended
/// (`--run`, `--config`, `--no-torque-limits` when asked, `--wait`, `--transport`).
pub fn controller_process(
    choice: &ControllerChoice,
    cosim: &Path,
    run_id: &str,
    config: &Path,
    no_torque_limits: bool,
    wait: WaitStrategy,
    link: &TransportArgs,
) -> anyhow::Result<(PathBuf, Vec<String>)> {
    let (program, mut args) = match choice {
        ControllerChoice::Builtin(kind) => (
            cosim.to_path_buf(),
            vec![
                "controller".to_string(),
                "--controller".into(),
                kind.name().into(),
            ],
        ),
        ControllerChoice::Command(argv) => {
            let Some((program, args)) = argv.split_first() else {
                bail!("the controller command is empty");
            };
            (PathBuf::from(program), args.to_vec())
        }
    };
    args.extend([
        "--run".into(),
        run_id.into(),
        "--config".into(),
        config.display().to_string(),
    ]);
    if no_torque_limits {
        args.push("--no-torque-limits".into());
    }
    args.extend(["--wait".into(), wait.as_str().into()]);
    args.extend(link.to_args());
    Ok((program, args))
}

/// The transport flags of a plant and a controller that `cosim run` starts on this host: for
/// Zenoh, the plant listens on a free port of 127.0.0.1 and the controllers connect to it.
pub fn local_pair(transport: TransportKind) -> anyhow::Result<(TransportArgs, TransportArgs)> {
    let plain = TransportArgs {
        transport,
        ..TransportArgs::default()
    };
    if transport != TransportKind::Zenoh {
        return Ok((plain.clone(), plain));
    }
    // The port is free now; the plant binds it a moment later (another program taking it in
    // between makes the plant fail, naming the endpoint).
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .context("cannot find a free TCP port on 127.0.0.1 for the Zenoh link")?
        .port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    Ok((
        TransportArgs {
            listen: vec![endpoint.clone()],
            ..plain.clone()
        },
        TransportArgs {
            connect: vec![endpoint],
            ..plain
        },
    ))
}

/// Where the two processes of `spec` go and how they wait ([`cosim_common::placement`]).
/// In real time the launcher pins nothing unless `--cpus` names CPUs: the period, not the
/// peer, sets the pace there, and `[realtime] cpu` pins the plant.
fn placement(spec: &RunSpec) -> anyhow::Result<(Placement, CpuClaims)> {
    if spec.mode == Mode::Realtime && spec.cpus == CpuRequest::Auto {
        let wait = spec.wait.unwrap_or_default();
        return Ok((
            Placement {
                wait,
                plant_cpu: None,
                controller_cpu: None,
                chosen_by: "launcher".into(),
                reason: format!(
                    "real time: not pinned by the launcher ([realtime] cpu pins the plant), \
                     waiting {wait}"
                ),
            },
            CpuClaims::default(),
        ));
    }
    place(spec.wait, &spec.cpus).map_err(anyhow::Error::msg)
}

/// Pins `child` to `cpu`; a failure is a warning (the run goes on unpinned).
fn pin(child: &Child, cpu: Option<usize>, who: &str) {
    if let Some(cpu) = cpu {
        if let Err(e) = pin_process(child.id(), cpu) {
            eprintln!("cosim: warning: the {who} runs unpinned: {e}");
        }
    }
}

/// The controllers `[[handover]]` names, in order.
pub fn handover_controllers(cfg: &RunConfig) -> anyhow::Result<Vec<ControllerChoice>> {
    cfg.handover
        .iter()
        .enumerate()
        .map(|(i, h)| {
            let at = || format!("{}: handover[{i}]", cfg.source.display());
            Ok(match (&h.controller, &h.command) {
                (Some(name), _) => ControllerChoice::Builtin(
                    cosim_controller::cli::parse_kind(name).with_context(at)?,
                ),
                (None, Some(cmd)) => {
                    ControllerChoice::Command(split_command(&format!("{}.command", at()), cmd)?)
                }
                (None, None) => bail!("{}: needs `controller` or `command`", at()),
            })
        })
        .collect()
}

/// The environment variable that tells a child which `cosim` started it, so that a controller
/// in another language can ask it for the model (`$COSIM_BIN model --config FILE`).
pub const COSIM_BIN_ENV: &str = "COSIM_BIN";

/// How long a lockstep plant is given to end by itself once its controller has failed: past
/// the handshake it sees a dead controller within about 0.1 s and ends with its own error;
/// still waiting for its controller, it would wait out `transport.connect_timeout`. Then the
/// launcher sends it SIGTERM (it stops with its outputs flushed).
pub const PLANT_NOTICE: Duration = Duration::from_millis(300);

/// How long a controller is given to end by itself once the plant has ended (the plant's
/// `End` or `Abort` tells it at once); then its process group gets SIGTERM.
pub const CONTROLLER_NOTICE: Duration = Duration::from_secs(2);

/// From SIGTERM to SIGKILL, for a controller's process group and for the processes a run
/// leaves behind.
pub const STOP_GRACE: Duration = Duration::from_secs(3);

/// From the stop request (Ctrl-C, SIGTERM) to SIGKILL for whatever of a run still runs.
const INTERRUPT_GRACE: Duration = Duration::from_secs(5);

/// Makes this process a child subreaper (Linux): a process that a controller orphans (a
/// double fork, a `setsid` child) is reparented to the launcher instead of init, so that the
/// end of its run finds it, ends it and reaps it. Called once at start by the commands that
/// run processes; a failure is a warning.
pub fn adopt_orphans() {
    #[cfg(target_os = "linux")]
    if let Err(e) = nix::sys::prctl::set_child_subreaper(true) {
        eprintln!(
            "cosim: warning: cannot become a child subreaper ({e}): a process a controller \
             detaches from itself may outlive its run"
        );
    }
}

/// Starts `exe args`, stdin closed, with `COSIM_BIN` set to `cosim`.
pub(crate) fn child(exe: &Path, args: &[String], cosim: &Path) -> anyhow::Result<Child> {
    Command::new(exe)
        .args(args)
        .env(COSIM_BIN_ENV, cosim)
        .stdin(Stdio::null())
        .spawn()
        .with_context(|| format!("cannot start {} {}", exe.display(), args.join(" ")))
}

/// A controller process: as [`child`], but the leader of a process group of its own (the
/// launcher ends the group, whatever the controller started), and with its stderr passed on
/// through the launcher, which keeps the end of it for its error message.
fn controller_child(
    exe: &Path,
    args: &[String],
    cosim: &Path,
) -> anyhow::Result<(Child, StderrTail)> {
    let mut c = Command::new(exe)
        .args(args)
        .env(COSIM_BIN_ENV, cosim)
        .stdin(Stdio::null())
        .stderr(Stdio::piped())
        .process_group(0)
        .spawn()
        .with_context(|| format!("cannot start {} {}", exe.display(), args.join(" ")))?;
    let tail = StderrTail::relay(c.stderr.take());
    Ok((c, tail))
}

/// How many bytes of a controller's stderr the launcher keeps.
const TAIL_BYTES: usize = 4096;

/// The end of what a controller wrote on stderr, which a thread passes on to the launcher's
/// stderr as it comes.
struct StderrTail {
    bytes: Arc<Mutex<VecDeque<u8>>>,
    relay: Option<std::thread::JoinHandle<()>>,
}

impl StderrTail {
    fn relay(pipe: Option<ChildStderr>) -> Self {
        let bytes = Arc::new(Mutex::new(VecDeque::with_capacity(TAIL_BYTES)));
        let kept = Arc::clone(&bytes);
        let relay = pipe.and_then(|mut pipe| {
            std::thread::Builder::new()
                .name("controller stderr".into())
                .spawn(move || {
                    let mut buf = [0u8; 4096];
                    loop {
                        match pipe.read(&mut buf) {
                            Ok(0) => break,
                            Ok(n) => {
                                // The launcher's own stderr may be closed; the controller's
                                // must still be drained.
                                let _ = std::io::stderr().write_all(&buf[..n]);
                                let mut t = kept.lock().unwrap_or_else(|e| e.into_inner());
                                t.extend(&buf[..n]);
                                let extra = t.len().saturating_sub(TAIL_BYTES);
                                t.drain(..extra);
                            }
                            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                            Err(_) => break,
                        }
                    }
                })
                .ok()
        });
        StderrTail { bytes, relay }
    }

    /// The last `n` lines that are not blank (control characters dropped, at most 200
    /// characters each), once the pipe has ended or after at most 200 ms.
    fn last_lines(&self, n: usize) -> Vec<String> {
        let deadline = Instant::now() + Duration::from_millis(200);
        while self.relay.as_ref().is_some_and(|h| !h.is_finished()) && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(5));
        }
        let bytes: Vec<u8> = {
            let t = self.bytes.lock().unwrap_or_else(|e| e.into_inner());
            t.iter().copied().collect()
        };
        let text = String::from_utf8_lossy(&bytes);
        let lines: Vec<String> = text
            .lines()
            .map(|l| {
                l.chars()
                    .filter(|c| !c.is_control())
                    .take(200)
                    .collect::<String>()
                    .trim()
                    .to_string()
            })
            .filter(|l| !l.is_empty())
            .collect();
        lines[lines.len().saturating_sub(n)..].to_vec()
    }
}

/// The children the runs of this process watch, and how many runs are under way (a sweep
/// runs several at once). A child is spawned and registered under the lock, and every look
/// for what a run left behind holds it, so that the clean-up of one run never signals or
/// reaps the plant or controller of another.
struct Registry {
    watched: Vec<u32>,
    runs: usize,
}

static REGISTRY: Mutex<Registry> = Mutex::new(Registry {
    watched: Vec::new(),
    runs: 0,
});

fn registry() -> MutexGuard<'static, Registry> {
    REGISTRY.lock().unwrap_or_else(|e| e.into_inner())
}

/// One run under way in this process, counted while it lives.
struct ActiveRun;

impl ActiveRun {
    fn start() -> Self {
        registry().runs += 1;
        ActiveRun
    }
}

impl Drop for ActiveRun {
    fn drop(&mut self) {
        let mut r = registry();
        r.runs = r.runs.saturating_sub(1);
    }
}

/// Runs `spawn` and registers the child it starts as watched, under the registry's lock.
fn spawn_watched<T>(
    spawn: impl FnOnce() -> anyhow::Result<T>,
    pid: impl Fn(&T) -> u32,
) -> anyhow::Result<T> {
    let mut r = registry();
    let started = spawn()?;
    r.watched.push(pid(&started));
    Ok(started)
}

fn unwatch(pid: u32) {
    registry().watched.retain(|&p| p != pid);
}

/// A process as /proc/PID/stat shows it.
#[derive(Debug, Clone, PartialEq, Eq)]
struct ProcStat {
    pid: i32,
    ppid: i32,
    pgrp: i32,
    /// Exited, not yet reaped.
    zombie: bool,
    name: String,
}

/// Parses /proc/PID/stat: `pid (comm) state ppid pgrp …`, the command name possibly holding
/// spaces and parentheses.
fn parse_stat(text: &str) -> Option<ProcStat> {
    let open = text.find('(')?;
    let close = text.rfind(')')?;
    let pid = text.get(..open)?.trim().parse().ok()?;
    let name = text.get(open + 1..close)?.to_string();
    let mut fields = text.get(close + 1..)?.split_whitespace();
    let state = fields.next()?;
    let ppid = fields.next()?.parse().ok()?;
    let pgrp = fields.next()?.parse().ok()?;
    Some(ProcStat {
        pid,
        ppid,
        pgrp,
        zombie: state == "Z" || state == "X",
        name,
    })
}

/// Every process of the system (Linux: /proc; elsewhere none is found).
fn processes() -> Vec<ProcStat> {
    #[cfg(target_os = "linux")]
    if let Ok(dir) = std::fs::read_dir("/proc") {
        return dir
            .filter_map(|e| {
                let e = e.ok()?;
                if !e.file_name().to_str()?.bytes().all(|b| b.is_ascii_digit()) {
                    return None;
                }
                parse_stat(&std::fs::read_to_string(e.path().join("stat")).ok()?)
            })
            .collect();
    }
    Vec::new()
}

/// What a run left behind, among `all`: the members of its controllers' process `groups`
/// and, when it is `alone` (no other run of this launcher under way), every child of the
/// launcher `me`; with all their descendants. Never the launcher, a watched child, nor what
/// descends from one.
fn left_behind(
    all: &[ProcStat],
    me: i32,
    watched: &[u32],
    groups: &[i32],
    alone: bool,
) -> Vec<ProcStat> {
    let eligible =
        |p: &ProcStat| p.pid != me && p.pid > 0 && !watched.iter().any(|&w| w as i32 == p.pid);
    let mut found: BTreeMap<i32, &ProcStat> = all
        .iter()
        .filter(|p| eligible(p) && (groups.contains(&p.pgrp) || (alone && p.ppid == me)))
        .map(|p| (p.pid, p))
        .collect();
    loop {
        let before = found.len();
        for p in all {
            if eligible(p) && !found.contains_key(&p.pid) && found.contains_key(&p.ppid) {
                found.insert(p.pid, p);
            }
        }
        if found.len() == before {
            break;
        }
    }
    found.into_values().cloned().collect()
}

/// Reaps the zombies among `all` that are children of the launcher `me` and not watched:
/// orphans it adopted as a subreaper (a watched child is reaped by its `Child`).
fn reap(all: &[ProcStat], me: i32, watched: &[u32]) {
    for p in all
        .iter()
        .filter(|p| p.zombie && p.ppid == me && !watched.contains(&(p.pid as u32)))
    {
        let _ = waitpid(Pid::from_raw(p.pid), Some(WaitPidFlag::WNOHANG));
    }
}

/// Reaps the orphans the launcher adopted that have exited.
fn reap_orphans() {
    let r = registry();
    reap(&processes(), std::process::id() as i32, &r.watched);
}

/// What [`end_leftovers`] found and did.
#[derive(Debug, Default)]
struct Ended {
    /// Pid and name of every process it signalled.
    found: BTreeMap<i32, String>,
    /// How many of them needed SIGKILL.
    killed: usize,
    /// Those still there when it gave up.
    left: Vec<i32>,
}

/// Ends what a run left behind once its plant and controller have exited ([`left_behind`]):
/// SIGTERM to its controllers' process groups and to each process found, found again every
/// 10 ms (a process that dies hands its children to the launcher), SIGKILL to what is still
/// there after [`STOP_GRACE`], everything reaped; it gives up 2 s after that.
fn end_leftovers(groups: &[i32]) -> Ended {
    let me = std::process::id() as i32;
    let start = Instant::now();
    let mut ended = Ended::default();
    let mut termed = HashSet::new();
    let mut killed = HashSet::new();
    let mut groups_termed = false;
    loop {
        let alive: Vec<ProcStat> = {
            let r = registry();
            let all = processes();
            reap(&all, me, &r.watched);
            left_behind(&all, me, &r.watched, groups, r.runs <= 1)
                .into_iter()
                .filter(|p| !p.zombie)
                .collect()
        };
        if alive.is_empty() {
            break;
        }
        let late = start.elapsed() >= STOP_GRACE;
        if start.elapsed() >= STOP_GRACE + Duration::from_secs(2) {
            ended.left = alive.iter().map(|p| p.pid).collect();
            break;
        }
        if !groups_termed {
            groups_termed = true;
            for &g in groups {
                if alive.iter().any(|p| p.pgrp == g) {
                    let _ = killpg(Pid::from_raw(g), Signal::SIGTERM);
                }
            }
        }
        for p in &alive {
            ended.found.entry(p.pid).or_insert_with(|| p.name.clone());
            let pid = Pid::from_raw(p.pid);
            if late {
                if killed.insert(p.pid) {
                    ended.killed += 1;
                }
                let _ = kill(pid, Signal::SIGKILL);
            } else if termed.insert(p.pid) {
                let _ = kill(pid, Signal::SIGTERM);
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    ended
}

/// A child of a run (the plant, or the controller of the moment) and what the launcher did
/// to it.
struct Watched {
    name: &'static str,
    child: Child,
    /// What it is in messages: the controller's name or command.
    what: String,
    /// The process group it leads (a controller).
    group: Option<Pid>,
    /// The end of its stderr (a controller).
    tail: Option<StderrTail>,
    status: Option<ExitStatus>,
    ended_at: Option<Instant>,
    /// When the launcher sends it SIGTERM, and SIGKILL.
    term_at: Option<Instant>,
    kill_at: Option<Instant>,
    termed: bool,
    killed: bool,
}

impl Watched {
    fn plant(child: Child) -> Self {
        Watched::new("plant", child, String::new(), None, None)
    }

    /// A controller, which leads a process group of its own.
    fn controller(child: Child, what: String, tail: StderrTail) -> Self {
        let group = Pid::from_raw(child.id() as i32);
        Watched::new("controller", child, what, Some(group), Some(tail))
    }

    fn new(
        name: &'static str,
        child: Child,
        what: String,
        group: Option<Pid>,
        tail: Option<StderrTail>,
    ) -> Self {
        Watched {
            name,
            child,
            what,
            group,
            tail,
            status: None,
            ended_at: None,
            term_at: None,
            kill_at: None,
            termed: false,
            killed: false,
        }
    }

    fn running(&self) -> bool {
        self.status.is_none()
    }

    /// Signalled by the launcher rather than ended by itself.
    fn stopped(&self) -> bool {
        self.termed || self.killed
    }

    /// When it failed by itself (exited unsuccessfully before the launcher signalled it).
    fn failed_at(&self) -> Option<Instant> {
        match self.status {
            Some(s) if !s.success() && !self.stopped() => self.ended_at,
            _ => None,
        }
    }

    fn ended(&mut self, status: ExitStatus) {
        self.status = Some(status);
        self.ended_at = Some(Instant::now());
        unwatch(self.child.id());
    }

    fn poll(&mut self) -> std::io::Result<()> {
        if self.running() {
            if let Some(s) = self.child.try_wait()? {
                self.ended(s);
            }
        }
        Ok(())
    }

    /// SIGTERM at `term` (if given) and SIGKILL at `kill`, or earlier if already planned.
    fn stop_at(&mut self, term: Option<Instant>, kill: Instant) {
        if let Some(t) = term {
            self.term_at = Some(self.term_at.map_or(t, |u| u.min(t)));
        }
        self.kill_at = Some(self.kill_at.map_or(kill, |u| u.min(kill)));
    }

    /// `signal` to the process, or to its whole group.
    fn signal(&self, signal: Signal) {
        let _ = match self.group {
            Some(g) => killpg(g, signal),
            None => kill(Pid::from_raw(self.child.id() as i32), signal),
        };
    }

    /// Sends what is due at `now`.
    fn enforce(&mut self, now: Instant) -> std::io::Result<()> {
        if !self.running() {
            return Ok(());
        }
        if self.kill_at.is_some_and(|t| t <= now) {
            self.signal(Signal::SIGKILL);
            let _ = self.child.kill();
            self.killed = true;
            let s = self.child.wait()?;
            self.ended(s);
        } else if !self.termed && self.term_at.is_some_and(|t| t <= now) {
            self.signal(Signal::SIGTERM);
            self.termed = true;
        }
        Ok(())
    }

    /// Kills it (and its group) and reaps it, for a run that ends in an error.
    fn abandon(&mut self) {
        if self.running() {
            self.signal(Signal::SIGKILL);
            let _ = self.child.kill();
            if let Ok(s) = self.child.wait() {
                self.ended(s);
            }
        }
    }

    /// How it failed by itself, for the run's error: its exit status and, for a controller,
    /// the last lines of its stderr.
    fn failure(&self) -> String {
        let status = self.status.map_or("unknown".into(), |s| s.to_string());
        let who = if self.what.is_empty() {
            format!("the {}", self.name)
        } else {
            format!("the {} ({})", self.name, self.what)
        };
        let said = self
            .tail
            .as_ref()
            .map(|t| t.last_lines(3))
            .unwrap_or_default();
        if said.is_empty() {
            format!("{who} failed ({status})")
        } else {
            format!(
                "{who} failed ({status}); its stderr ended with: {}",
                said.join(" | ")
            )
        }
    }
}

/// Spawns `cosim plant` and the controller for the run and watches both. A controller that
/// fails ends a lockstep run: the plant is given [`PLANT_NOTICE`] to end by itself, then
/// SIGTERM (in real time, where a plant rides out a lost controller, the step timeout plus
/// 2 s). A controller still running [`CONTROLLER_NOTICE`] after the plant has ended gets
/// SIGTERM to its process group, and SIGKILL [`STOP_GRACE`] later. Then whatever the run's
/// processes left behind is ended ([`end_leftovers`]), so nothing outlives the run.
fn run_processes(
    spec: &RunSpec,
    transport: TransportKind,
    cfg: &RunConfig,
) -> anyhow::Result<Summary> {
    let successors = check_controllers(spec, cfg)?;
    // Refuse outputs that cannot be written before any process starts (the plant claims the
    // directory itself, again before its link opens).
    cosim_plant::out_dir::check(&spec.out, &cosim_plant::out_dir::RUN_FILES, spec.force)?;
    let exe = std::env::current_exe().context("cannot locate the cosim executable")?;
    // The claims are held until both processes have exited.
    let (placement, _claims) = placement(spec)?;
    let (plant_link, controller_link) = local_pair(transport)?;
    let plant_args = plant_args(spec, &placement, &plant_link)?;
    let controller_command = |choice: &ControllerChoice| {
        controller_process(
            choice,
            &exe,
            &spec.run_id,
            &spec.config,
            spec.no_torque_limits,
            placement.wait,
            &controller_link,
        )
        .map(|(program, args)| (program, args, choice.describe()))
    };
    let (ctrl_exe, ctrl_args, ctrl_what) = controller_command(&spec.controller)?;
    // The controllers that take over, in order; each starts when the one before has left
    // (the run's command service admits one publisher).
    let mut next: VecDeque<ControllerCommand> = successors
        .iter()
        .map(&controller_command)
        .collect::<anyhow::Result<_>>()?;
    let _active = ActiveRun::start();
    let start_controller = |program: &Path, args: &[String], what: String| {
        spawn_watched(|| controller_child(program, args, &exe), |(c, _)| c.id()).map(|(c, tail)| {
            pin(&c, placement.controller_cpu, "controller");
            Watched::controller(c, what, tail)
        })
    };
    let plant = spawn_watched(|| child(&exe, &plant_args, &exe), Child::id)?;
    pin(&plant, placement.plant_cpu, "plant");
    let mut plant = Watched::plant(plant);
    let controller = match start_controller(&ctrl_exe, &ctrl_args, ctrl_what) {
        Ok(c) => c,
        Err(e) => {
            // No plant may be left waiting for a controller that never started.
            plant.abandon();
            end_leftovers(&[]);
            return Err(e);
        }
    };
    let mut pair = Pair {
        groups: controller.group.iter().map(|g| g.as_raw()).collect(),
        plant,
        controller,
        interrupted: None,
    };
    let grace = Duration::from_secs_f64(cfg.transport.step_timeout) + Duration::from_secs(2);
    // An error while watching (a failed wait, a successor that cannot start) must not leave a
    // child running, nor the CPU claims released while it runs.
    let watched = pair.watch(spec.mode, grace, &mut next, &start_controller);
    if watched.is_err() {
        pair.plant.abandon();
        pair.controller.abandon();
    }
    let ended = end_leftovers(&pair.groups);
    warn_left_behind(&spec.run_id, &ended);
    watched?;
    pair.outcome(spec)?;
    let path = spec.out.join("summary.json");
    let text = cosim_common::formats::read_back_text(&path, 16 << 20)
        .with_context(|| format!("run {}: cannot read {}", spec.run_id, path.display()))?;
    serde_json::from_str(&text)
        .with_context(|| format!("run {}: unreadable {}", spec.run_id, path.display()))
}

/// A controller process to start: its program, its arguments and what errors call it.
type ControllerCommand = (PathBuf, Vec<String>, String);

/// Starts a controller process (program, arguments, what errors call it), pinned and watched.
type StartController<'a> = dyn Fn(&Path, &[String], String) -> anyhow::Result<Watched> + 'a;

/// Refuses a model or controller parameters the controller would refuse, with the
/// configuration's own message, before anything is created or started; returns the
/// controllers that take over, in order.
fn check_controllers(spec: &RunSpec, cfg: &RunConfig) -> anyhow::Result<Vec<ControllerChoice>> {
    let model = cfg.model()?;
    if let ControllerChoice::Builtin(kind) = spec.controller {
        kind.build(cfg, &model)
            .with_context(|| format!("controller {}", kind.name()))?;
    }
    let successors = handover_controllers(cfg)?;
    for choice in &successors {
        if let ControllerChoice::Builtin(kind) = choice {
            kind.build(cfg, &model)
                .with_context(|| format!("controller {}", kind.name()))?;
        }
    }
    Ok(successors)
}

/// The arguments of `cosim plant` for the run.
fn plant_args(
    spec: &RunSpec,
    placement: &Placement,
    plant_link: &TransportArgs,
) -> anyhow::Result<Vec<String>> {
    let mut plant_args = vec![
        "plant".to_string(),
        "--run".into(),
        spec.run_id.clone(),
        "--config".into(),
        spec.config.display().to_string(),
        "--out".into(),
        spec.out.display().to_string(),
        "--label".into(),
        spec.label.clone(),
    ];
    if spec.no_torque_limits {
        plant_args.push("--no-torque-limits".into());
    }
    if spec.mode == Mode::Realtime {
        plant_args.extend(["--mode".into(), "realtime".into()]);
    }
    if spec.force {
        plant_args.push("--force".into());
    }
    if spec.quiet {
        plant_args.push("--quiet".into());
    }
    plant_args.extend(["--exit-with-parent".into(), std::process::id().to_string()]);
    plant_args.extend(["--wait".into(), placement.wait.as_str().into()]);
    plant_args.extend(plant_link.to_args());
    plant_args.extend([
        "--placement".into(),
        serde_json::to_string(placement).context("the placement as JSON")?,
    ]);
    Ok(plant_args)
}

/// The warning about processes the run's processes left behind, if any.
fn warn_left_behind(run_id: &str, ended: &Ended) {
    if ended.found.is_empty() {
        return;
    }
    let list: Vec<String> = ended
        .found
        .iter()
        .map(|(pid, name)| format!("{pid} ({name})"))
        .collect();
    eprintln!(
        "cosim: warning: run {}: ended {} process(es) left behind by the run's processes: \
         {}{}{}",
        run_id,
        ended.found.len(),
        list.join(", "),
        if ended.killed > 0 {
            format!("; {} of them with SIGKILL", ended.killed)
        } else {
            String::new()
        },
        if ended.left.is_empty() {
            String::new()
        } else {
            format!("; still there: {:?}", ended.left)
        }
    );
}

/// The run's plant and its controller of the moment, as the launcher watches them.
struct Pair {
    plant: Watched,
    controller: Watched,
    /// Every controller's process group, for the clean-up at the end.
    groups: Vec<i32>,
    /// When Ctrl-C or SIGTERM asked the run to stop.
    interrupted: Option<Instant>,
}

impl Pair {
    /// Watches both processes until both have exited: starts the controller that takes over
    /// when one hands over, plans and sends the signals that are due, reaps orphans.
    fn watch(
        &mut self,
        mode: Mode,
        grace: Duration,
        next: &mut VecDeque<ControllerCommand>,
        start_controller: &StartController,
    ) -> anyhow::Result<()> {
        let mut reaped_at = Instant::now();
        loop {
            // The controller first: of two seen ended at once, a plant that noticed a dead
            // controller only followed it.
            self.controller.poll()?;
            self.plant.poll()?;
            // A controller handed over from ends successfully while the plant goes on: start the
            // one that takes over (what the one before left running is told to stop).
            if self.plant.running() && self.controller.status.is_some_and(|s| s.success()) {
                if let Some((program, args, what)) = next.pop_front() {
                    self.controller.signal(Signal::SIGTERM);
                    self.controller = start_controller(&program, &args, what)?;
                    self.groups
                        .extend(self.controller.group.map(|g| g.as_raw()));
                }
            }
            if !self.plant.running() && !self.controller.running() {
                break;
            }
            let now = Instant::now();
            self.plan_stops(mode, grace, now);
            self.plant.enforce(now)?;
            self.controller.enforce(now)?;
            if reaped_at.elapsed() >= Duration::from_millis(500) {
                reap_orphans();
                reaped_at = Instant::now();
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        Ok(())
    }

    /// When each process is to be signalled, as of `now`: after a stop request, a failed
    /// controller or an ended plant.
    fn plan_stops(&mut self, mode: Mode, grace: Duration, now: Instant) {
        let (plant, controller) = (&mut self.plant, &mut self.controller);
        if cosim_plant::STOP.load(Ordering::Relaxed) && self.interrupted.is_none() {
            // Ctrl-C or SIGTERM: ask the plant to stop (it flushes its outputs and tells the
            // controller, which then exits by itself: a controller stopped first would
            // turn the stop into a fault); kill whatever is left after the grace period.
            self.interrupted = Some(now);
            plant.stop_at(Some(now), now + INTERRUPT_GRACE);
            controller.stop_at(None, now + INTERRUPT_GRACE);
        }
        if plant.running() {
            if let Some(t) = controller.failed_at() {
                match mode {
                    // Without its controller a lockstep plant cannot go on.
                    Mode::Lockstep => plant.stop_at(Some(t + PLANT_NOTICE), t + grace),
                    // A real-time plant rides out a lost controller (docs/realtime.md).
                    Mode::Realtime => plant.stop_at(Some(t + grace), t + grace + INTERRUPT_GRACE),
                }
            }
        }
        if controller.running() {
            if let Some(t) = plant.ended_at {
                let term = t + CONTROLLER_NOTICE;
                controller.stop_at(Some(term), term + STOP_GRACE);
            }
        }
    }

    /// The run's error once both have exited: interrupted, a process that failed by itself,
    /// or a plant the launcher had to stop; a warning for a controller it had to stop.
    fn outcome(&self, spec: &RunSpec) -> anyhow::Result<()> {
        let (plant, controller) = (&self.plant, &self.controller);
        if self.interrupted.is_some() {
            bail!("interrupted; outputs so far are in {}", spec.out.display());
        }
        // The ones that failed by themselves, first first; the one the launcher had to stop
        // afterwards only followed.
        let mut failed: Vec<&Watched> = [plant, controller]
            .into_iter()
            .filter(|w| w.failed_at().is_some())
            .collect();
        failed.sort_by_key(|w| w.failed_at());
        if !failed.is_empty() {
            let mut parts: Vec<String> = failed.iter().map(|w| w.failure()).collect();
            for w in [plant, controller] {
                if w.stopped() && !w.status.is_some_and(|s| s.success()) {
                    parts.push(format!("the {} was stopped by the launcher", w.name));
                }
            }
            bail!(
                "run {}: {}; outputs so far are in {}",
                spec.run_id,
                parts.join("; "),
                spec.out.display()
            );
        }
        if controller.stopped() {
            eprintln!(
                "cosim: warning: run {}: the controller was still running {} s after the plant \
                 had ended: its process group was sent SIGTERM{}",
                spec.run_id,
                CONTROLLER_NOTICE.as_secs_f64(),
                if controller.killed {
                    format!(", and SIGKILL {} s later", STOP_GRACE.as_secs_f64())
                } else {
                    String::new()
                }
            );
        }
        if plant.stopped() {
            bail!(
                "run {}: the plant was stopped by the launcher ({}); outputs so far are in {}",
                spec.run_id,
                plant.status.map_or("unknown".into(), |s| s.to_string()),
                spec.out.display()
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(pid: i32, ppid: i32, pgrp: i32, zombie: bool) -> ProcStat {
        ProcStat {
            pid,
            ppid,
            pgrp,
            zombie,
            name: format!("p{pid}"),
        }
    }

    #[test]
    fn a_stat_line_is_parsed_whatever_the_command_name_holds() {
        let s = parse_stat("4242 (a (b) c) S 17 4242 4242 0 -1 4194560 99 0").unwrap();
        assert_eq!(
            s,
            ProcStat {
                pid: 4242,
                ppid: 17,
                pgrp: 4242,
                zombie: false,
                name: "a (b) c".into()
            }
        );
        assert!(parse_stat("7 (sleep) Z 1 7 7").unwrap().zombie);
        assert_eq!(parse_stat("7 (sleep"), None);
        assert_eq!(parse_stat("x (sleep) S 1 7"), None);
        assert_eq!(parse_stat(""), None);
    }

    /// The launcher is 100; 200 is a watched plant (with a child 201), 300 a controller's
    /// group: 301 its member reparented to the launcher, 302 a setsid child of 301, 303 a
    /// child of 302; 400 an orphan of no group, 500 someone else's process.
    fn tree() -> Vec<ProcStat> {
        vec![
            p(100, 1, 100, false),
            p(200, 100, 100, false),
            p(201, 200, 100, false),
            p(301, 100, 300, false),
            p(302, 301, 302, false),
            p(303, 302, 302, true),
            p(400, 100, 400, false),
            p(500, 1, 500, false),
        ]
    }

    fn pids(v: Vec<ProcStat>) -> Vec<i32> {
        v.into_iter().map(|p| p.pid).collect()
    }

    #[test]
    fn what_a_run_left_behind_is_its_groups_and_their_descendants_never_a_watched_child() {
        let all = tree();
        assert_eq!(
            pids(left_behind(&all, 100, &[200], &[300], false)),
            vec![301, 302, 303],
            "beside another run: its own group and what descends from it"
        );
        assert_eq!(
            pids(left_behind(&all, 100, &[200], &[300], true)),
            vec![301, 302, 303, 400],
            "alone: every child of the launcher too, but not the watched one"
        );
        assert_eq!(
            pids(left_behind(&all, 100, &[], &[], true)),
            vec![200, 201, 301, 302, 303, 400]
        );
        assert!(left_behind(&all, 100, &[200], &[], false).is_empty());
    }
}
