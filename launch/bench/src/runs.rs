//! The parent's side of the measurements in child processes: starting the children (pinned
//! with `taskset` or not), waiting for them, collecting their samples into rows; and `cosim
//! paper` end to end.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use cosim_common::wait::WaitStrategy;

use crate::child::{ChildResult, ChildRole, ChildSpec};
use crate::report::{BreakdownRow, PaperRow, TransportRow};
use crate::timing::Stats;
use crate::{fresh_run_id, BenchOptions, ChildCommand, PaperRunner, Pinning};

/// Where and how the parent measures.
pub(crate) struct Env {
    /// How to start a child.
    pub(crate) child: ChildCommand,
    /// Scratch directory.
    pub(crate) work: PathBuf,
    /// Configuration of the lockstep runs.
    pub(crate) config: PathBuf,
    /// Whether `taskset` was found.
    pub(crate) taskset: bool,
    /// CPUs available to this process.
    pub(crate) cpus: usize,
}

impl Env {
    fn pin_variants(&self, pin: Pinning) -> Vec<bool> {
        let can = self.taskset && self.cpus >= 2;
        match pin {
            Pinning::Off => vec![false],
            Pinning::On if can => vec![true],
            Pinning::Both if can => vec![false, true],
            _ => vec![false],
        }
    }
}

pub(crate) fn has_taskset() -> bool {
    Command::new("taskset")
        .arg("--version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// Starts the child doing `spec`, under `taskset -c cpu` when `cpu` is given.
fn spawn_child(env: &Env, spec: &ChildSpec, cpu: Option<usize>) -> anyhow::Result<Child> {
    let exe = &env.child.exe;
    let mut cmd = match cpu {
        Some(c) => {
            let mut cmd = Command::new("taskset");
            cmd.arg("-c").arg(c.to_string()).arg(exe);
            cmd
        }
        None => Command::new(exe),
    };
    let spec = serde_json::to_string(spec)?;
    cmd.args(&env.child.args)
        .arg(&spec)
        .stdin(Stdio::null())
        .spawn()
        .with_context(|| {
            format!(
                "cannot start {} {} {spec}",
                exe.display(),
                env.child.args.join(" ")
            )
        })
}

/// Waits for every child; kills the rest when one fails or `timeout` passes.
fn wait_children(children: &mut [Child], timeout: Duration) -> anyhow::Result<()> {
    let start = Instant::now();
    let mut done = vec![false; children.len()];
    let mut failed = None;
    while done.iter().any(|d| !d) {
        for (i, c) in children.iter_mut().enumerate() {
            if !done[i] {
                if let Some(s) = c.try_wait()? {
                    done[i] = true;
                    if !s.success() && failed.is_none() {
                        failed = Some(format!("a bench child exited with {s}"));
                    }
                }
            }
        }
        if failed.is_some() || start.elapsed() > timeout {
            for (i, c) in children.iter_mut().enumerate() {
                if !done[i] {
                    let _ = c.kill();
                    let _ = c.wait();
                }
            }
            bail!(
                "{}",
                failed.unwrap_or_else(|| format!("bench children still running after {timeout:?}"))
            );
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    Ok(())
}

fn read_result(path: &Path) -> anyhow::Result<ChildResult> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("no result in {}", path.display()))?;
    Ok(serde_json::from_str(&text)?)
}

/// Runs one measured child or a plant/controller pair (plant side on CPU 0, controller side
/// on CPU 1 when pinned) and returns the samples of the first, the timing side.
fn measure(
    env: &Env,
    args: &BenchOptions,
    roles: &[ChildRole],
    wait: WaitStrategy,
    pinned: bool,
    log: bool,
) -> anyhow::Result<Vec<f64>> {
    let mut r = measure_all(env, args, roles, wait, pinned, log, false)?;
    Ok(std::mem::take(&mut r[0].samples_ns))
}

/// [`measure`], returning what every child wrote (with `timed`, the busy times too).
fn measure_all(
    env: &Env,
    args: &BenchOptions,
    roles: &[ChildRole],
    wait: WaitStrategy,
    pinned: bool,
    log: bool,
    timed: bool,
) -> anyhow::Result<Vec<ChildResult>> {
    let run = fresh_run_id("bench");
    let mut children = Vec::new();
    let mut results = Vec::new();
    for (i, &role) in roles.iter().enumerate() {
        let result = env.work.join(format!("{run}-{}.json", role.name()));
        let spec = ChildSpec {
            role,
            run: run.clone(),
            config: env.config.clone(),
            controller: args.controller.name().into(),
            wait: wait.as_str().into(),
            pingpong_trips: (args.pingpong_trips / u64::from(args.reps.max(1))).max(1),
            result: result.clone(),
            log_dir: log.then(|| env.work.join("logs")),
            timed_links: timed,
        };
        children.push(spawn_child(env, &spec, pinned.then_some(i))?);
        results.push(result);
    }
    wait_children(&mut children, Duration::from_secs(600))?;
    let r = results
        .iter()
        .map(|p| read_result(p))
        .collect::<anyhow::Result<Vec<_>>>()?;
    for p in &results {
        let _ = std::fs::remove_file(p);
    }
    if log {
        let _ = std::fs::remove_dir_all(env.work.join("logs"));
    }
    Ok(r)
}

/// The in-process row and one two-process row per waiting strategy, for every pinning
/// variant. The rows are measured in [`BenchOptions::reps`] rounds, each round running every row once (one
/// run of the configuration, or 1/reps of the round trips), so that a noisy moment of the
/// machine spreads over all rows instead of spoiling one; the samples of a row are pooled.
pub(crate) fn transport_rows(
    env: &Env,
    args: &BenchOptions,
    in_process_role: ChildRole,
    pair: [ChildRole; 2],
    log: bool,
) -> anyhow::Result<Vec<TransportRow>> {
    let recorder = if log { "log.csv" } else { "times" };
    // (pinned, wait; None = in process)
    let mut specs: Vec<(bool, Option<WaitStrategy>)> = Vec::new();
    for pinned in env.pin_variants(args.pin) {
        specs.push((pinned, None));
        specs.extend(args.wait.iter().map(|&w| (pinned, Some(w))));
    }
    let mut samples: Vec<Vec<f64>> = vec![Vec::new(); specs.len()];
    for _round in 0..args.reps.max(1) {
        for (spec, acc) in specs.iter().zip(samples.iter_mut()) {
            let s = match spec {
                (pinned, None) => measure(
                    env,
                    args,
                    &[in_process_role],
                    WaitStrategy::default(),
                    *pinned,
                    log,
                )?,
                (pinned, Some(w)) => measure(env, args, &pair, *w, *pinned, log)?,
            };
            acc.extend(s);
        }
    }
    let mut rows = Vec::new();
    let (mut base, mut base_median) = (0.0, 0.0);
    for ((pinned, wait), mut s) in specs.into_iter().zip(samples) {
        let st = Stats::of(&mut s);
        if wait.is_none() {
            base = st.per_second();
            base_median = st.median_ns;
        }
        rows.push(TransportRow {
            transport: match wait {
                None => "in-process".into(),
                Some(_) => "iceoryx2, 2 processes".into(),
            },
            wait: wait.map_or("-".into(), |w| w.as_str().into()),
            pinned,
            recorder: recorder.into(),
            stats: st,
            per_second: st.per_second(),
            ratio_to_in_process: st.per_second() / base,
            median_ratio_to_in_process: base_median / st.median_ns,
        });
    }
    Ok(rows)
}

/// The lockstep rows again, with each side timing how long it is busy per step, in
/// [`BenchOptions::reps`] rounds as [`transport_rows`].
pub(crate) fn breakdown_rows(env: &Env, args: &BenchOptions) -> anyhow::Result<Vec<BreakdownRow>> {
    let mut specs: Vec<(bool, Option<WaitStrategy>)> = Vec::new();
    for pinned in env.pin_variants(args.pin) {
        specs.push((pinned, None));
        specs.extend(args.wait.iter().map(|&w| (pinned, Some(w))));
    }
    // (steps, plant busy, controller busy) per spec.
    let mut acc: Vec<[Vec<f64>; 3]> = vec![Default::default(); specs.len()];
    for _round in 0..args.reps.max(1) {
        for (&(pinned, wait), a) in specs.iter().zip(acc.iter_mut()) {
            let r = match wait {
                None => measure_all(
                    env,
                    args,
                    &[ChildRole::Inprocess],
                    WaitStrategy::default(),
                    pinned,
                    false,
                    true,
                )?,
                Some(w) => measure_all(
                    env,
                    args,
                    &[ChildRole::Plant, ChildRole::Controller],
                    w,
                    pinned,
                    false,
                    true,
                )?,
            };
            let mut r = r.into_iter();
            if let Some(p) = r.next() {
                a[0].extend(p.samples_ns);
                a[1].extend(p.busy_ns);
            }
            if let Some(c) = r.next() {
                a[2].extend(c.busy_ns);
            }
        }
    }
    Ok(specs
        .into_iter()
        .zip(acc)
        .map(|((pinned, wait), [mut st, mut pl, mut ct])| {
            let step_ns = Stats::of(&mut st).median_ns;
            let plant_ns = Stats::of(&mut pl).median_ns;
            let controller_ns = match wait {
                None => step_ns - plant_ns,
                Some(_) => Stats::of(&mut ct).median_ns,
            };
            BreakdownRow {
                transport: if wait.is_some() {
                    "iceoryx2, 2 processes".into()
                } else {
                    "in-process".into()
                },
                wait: wait.map_or("-".into(), |w| w.as_str().into()),
                pinned,
                step_ns,
                plant_ns,
                controller_ns,
                transport_ns: step_ns - plant_ns - controller_ns,
            }
        })
        .collect())
}

/// Runs `cosim paper` `reps` times (at least once) through `run_paper`, with its outputs
/// under the scratch directory, and keeps the wall times.
pub(crate) fn paper_row(
    env: &Env,
    reps: u32,
    run_paper: PaperRunner<'_>,
) -> anyhow::Result<PaperRow> {
    let mut wall_s = Vec::new();
    for i in 0..reps.max(1) {
        let out = env.work.join(format!("paper-{i}"));
        let t0 = Instant::now();
        let figure_errors = run_paper(&out)?;
        wall_s.push(t0.elapsed().as_secs_f64());
        if !figure_errors.is_empty() {
            eprintln!(
                "cosim bench: warning: figures not written: {}",
                figure_errors.join("; ")
            );
        }
    }
    let mut sorted = wall_s.clone();
    sorted.sort_by(f64::total_cmp);
    Ok(PaperRow {
        median_s: sorted[sorted.len() / 2],
        wall_s,
    })
}

// ---------------------------------------------------------------------------------------------
// Report.
