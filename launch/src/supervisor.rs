//! Runs one plant/controller pair, as two child processes or in one process.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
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

    /// `in-process`, `ipc` (the default inter-process transport) or a transport's name.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "in-process" | "inprocess" => Ok(RunTransport::InProcess),
            "ipc" => Ok(RunTransport::default()),
            other => other
                .parse()
                .map(RunTransport::Processes)
                .map_err(|e: String| {
                    format!(
                        "{e}, in-process (one process) or ipc (the default, {})",
                        TransportKind::default()
                    )
                }),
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

/// Starts `exe args`, stdin closed, with `COSIM_BIN` set to `cosim`.
pub(crate) fn child(exe: &Path, args: &[String], cosim: &Path) -> anyhow::Result<Child> {
    Command::new(exe)
        .args(args)
        .env(COSIM_BIN_ENV, cosim)
        .stdin(Stdio::null())
        .spawn()
        .with_context(|| format!("cannot start {} {}", exe.display(), args.join(" ")))
}

/// Spawns `cosim plant` and `cosim controller` for the run and waits for both. If one fails,
/// the other is given the configured step timeout to notice and stop by itself, then killed,
/// so no child outlives the launcher.
fn run_processes(
    spec: &RunSpec,
    transport: TransportKind,
    cfg: &RunConfig,
) -> anyhow::Result<Summary> {
    // Refuse a model or controller parameters the controller would refuse, with the
    // configuration's own message, before anything is created or started.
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
    // Refuse outputs that cannot be written before any process starts (the plant claims the
    // directory itself, again before its link opens).
    cosim_plant::out_dir::check(&spec.out, &cosim_plant::out_dir::RUN_FILES, spec.force)?;
    let exe = std::env::current_exe().context("cannot locate the cosim executable")?;
    let config = spec.config.display().to_string();
    // The claims are held until both processes have exited.
    let (placement, _claims) = placement(spec)?;
    let mut plant_args = vec![
        "plant".to_string(),
        "--run".into(),
        spec.run_id.clone(),
        "--config".into(),
        config.clone(),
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
    let (plant_link, controller_link) = local_pair(transport)?;
    plant_args.extend(plant_link.to_args());
    plant_args.extend([
        "--placement".into(),
        serde_json::to_string(&placement).context("the placement as JSON")?,
    ]);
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
    };
    let (ctrl_exe, ctrl_args) = controller_command(&spec.controller)?;
    // The controllers that take over, in order; each starts when the one before has left
    // (the run's command service admits one publisher).
    let mut next: std::collections::VecDeque<(PathBuf, Vec<String>)> = successors
        .iter()
        .map(&controller_command)
        .collect::<anyhow::Result<_>>()?;
    let mut plant = child(&exe, &plant_args, &exe)?;
    pin(&plant, placement.plant_cpu, "plant");
    let controller = match child(&ctrl_exe, &ctrl_args, &exe) {
        Ok(c) => {
            pin(&c, placement.controller_cpu, "controller");
            c
        }
        Err(e) => {
            // No plant may be left waiting for a controller that never started.
            let _ = plant.kill();
            let _ = plant.wait();
            return Err(e);
        }
    };
    let mut children = [("plant", plant), ("controller", controller)];
    let grace = Duration::from_secs_f64(cfg.transport.step_timeout) + Duration::from_secs(2);
    let mut status: [Option<ExitStatus>; 2] = [None, None];
    let mut first_failure: Option<Instant> = None;
    let mut interrupted: Option<Instant> = None;
    let mut killed = [false; 2];
    // An error while watching (a failed wait, a successor that cannot start) must not leave a
    // child running, nor the CPU claims released while it runs.
    let watched = (|| -> anyhow::Result<()> {
        loop {
            for (i, (_, c)) in children.iter_mut().enumerate() {
                if status[i].is_none() {
                    if let Some(s) = c.try_wait()? {
                        status[i] = Some(s);
                        if !s.success() && first_failure.is_none() {
                            first_failure = Some(Instant::now());
                        }
                    }
                }
            }
            // A controller handed over from ends successfully while the plant goes on: start the
            // one that takes over.
            if status[0].is_none() && status[1].is_some_and(|s| s.success()) {
                if let Some((program, args)) = next.pop_front() {
                    children[1].1 = child(&program, &args, &exe)?;
                    pin(&children[1].1, placement.controller_cpu, "controller");
                    status[1] = None;
                }
            }
            if status.iter().all(Option::is_some) {
                break;
            }
            if cosim_plant::STOP.load(Ordering::Relaxed) && interrupted.is_none() {
                // Ctrl-C or SIGTERM: ask the plant to stop (it flushes its outputs and tells the
                // controller), then the controller; kill whatever is left after the grace period.
                interrupted = Some(Instant::now());
                // Only the plant: it stops at its next step and tells the controller, which then
                // exits by itself (a controller killed first would turn the stop into a fault).
                if status[0].is_none() {
                    let pid = nix::unistd::Pid::from_raw(children[0].1.id() as i32);
                    let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM);
                }
            }
            let expired =
                |t: Option<Instant>, limit: Duration| t.is_some_and(|t| t.elapsed() > limit);
            if expired(first_failure, grace) || expired(interrupted, Duration::from_secs(5)) {
                for (i, (_, c)) in children.iter_mut().enumerate() {
                    if status[i].is_none() {
                        let _ = c.kill();
                        status[i] = Some(c.wait()?);
                        killed[i] = true;
                    }
                }
                break;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        Ok(())
    })();
    if let Err(e) = watched {
        for (i, (_, c)) in children.iter_mut().enumerate() {
            if status[i].is_none() {
                let _ = c.kill();
                let _ = c.wait();
            }
        }
        return Err(e);
    }
    // The one that failed by itself first; one the launcher had to stop afterwards only
    // followed it.
    let failed: Vec<String> = children
        .iter()
        .zip(&status)
        .zip(killed)
        .filter(|((_, s), _)| !s.is_some_and(|s| s.success()))
        .map(|(((name, _), s), killed)| {
            if killed {
                format!("{name} (stopped by the launcher after the other failed)")
            } else {
                format!("{name} ({})", s.map_or("unknown".into(), |s| s.to_string()))
            }
        })
        .collect();
    if interrupted.is_some() {
        bail!("interrupted; outputs so far are in {}", spec.out.display());
    }
    if !failed.is_empty() {
        bail!(
            "run {}: {} failed; outputs so far are in {}",
            spec.run_id,
            failed.join(" and "),
            spec.out.display()
        );
    }
    let text = std::fs::read_to_string(spec.out.join("summary.json"))
        .with_context(|| format!("run {}: no summary.json", spec.run_id))?;
    serde_json::from_str(&text)
        .with_context(|| format!("run {}: unreadable summary.json", spec.run_id))
}
