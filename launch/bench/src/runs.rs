//! The parent's side of the measurements in child processes: starting the children (pinned
//! to CPUs or not), waiting for them, collecting their samples into rows; the launcher's
//! default placement and many pairs at once; and `cosim paper` end to end.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use cosim_common::wait::WaitStrategy;

use crate::child::{ChildResult, ChildRole, ChildSpec};
use crate::report::{BreakdownRow, ManyRow, PaperRow, TransportRow};
use crate::timing::Stats;
use crate::{fresh_run_id, BenchOptions, ChildCommand, PaperRunner, Pinning};
use cosim_common::placement::{pin_process, place, CpuRequest, Placement};

/// Where and how the parent measures.
pub(crate) struct Env {
    /// How to start a child.
    pub(crate) child: ChildCommand,
    /// Scratch directory.
    pub(crate) work: PathBuf,
    /// Configuration of the lockstep runs.
    pub(crate) config: PathBuf,
    /// CPUs this process may use (its affinity mask).
    pub(crate) cpus: Vec<usize>,
    /// Configuration of the many-runs rows: the lockstep one with [`MANY_STEPS_FACTOR`]
    /// times the steps.
    pub(crate) many_config: PathBuf,
}

/// Steps of a many-runs pair, as a multiple of the configuration's.
pub(crate) const MANY_STEPS_FACTOR: f64 = 10.0;

impl Env {
    fn pin_variants(&self, pin: Pinning) -> Vec<bool> {
        let can = self.cpus.len() >= 2;
        match pin {
            Pinning::Off => vec![false],
            Pinning::On if can => vec![true],
            Pinning::Both if can => vec![false, true],
            _ => vec![false],
        }
    }

    /// The plant and controller CPUs of the pinned rows: the first two this process may use.
    fn pinned_pair(&self, pinned: bool) -> [Option<usize>; 2] {
        match (pinned, self.cpus.as_slice()) {
            (true, [a, b, ..]) => [Some(*a), Some(*b)],
            _ => [None, None],
        }
    }
}

/// Starts the child doing `spec`, pinned to `cpu` when given (as the launcher pins its
/// children: right after the start).
fn spawn_child(env: &Env, spec: &ChildSpec, cpu: Option<usize>) -> anyhow::Result<Child> {
    let exe = &env.child.exe;
    let spec = serde_json::to_string(spec)?;
    let mut child = Command::new(exe)
        .args(&env.child.args)
        .arg(&spec)
        .stdin(Stdio::null())
        .spawn()
        .with_context(|| {
            format!(
                "cannot start {} {} {spec}",
                exe.display(),
                env.child.args.join(" ")
            )
        })?;
    if let Some(cpu) = cpu {
        if let Err(e) = pin_process(child.id(), cpu) {
            let _ = child.kill();
            let _ = child.wait();
            bail!("{e}");
        }
    }
    Ok(child)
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

/// Runs one measured child or a plant/controller pair (child i on `cpus[i]` where given) and
/// returns the samples of the first, the timing side.
fn measure(
    env: &Env,
    args: &BenchOptions,
    roles: &[ChildRole],
    wait: WaitStrategy,
    cpus: [Option<usize>; 2],
    log: bool,
) -> anyhow::Result<Vec<f64>> {
    let mut r = measure_all(env, args, roles, wait, cpus, log, false)?;
    Ok(std::mem::take(&mut r[0].samples_ns))
}

/// [`measure`], returning what every child wrote (with `timed`, the busy times too).
fn measure_all(
    env: &Env,
    args: &BenchOptions,
    roles: &[ChildRole],
    wait: WaitStrategy,
    cpus: [Option<usize>; 2],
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
        match spawn_child(env, &spec, cpus[i]) {
            Ok(c) => children.push(c),
            Err(e) => {
                kill_all(&mut children);
                return Err(e);
            }
        }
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
                    env.pinned_pair(*pinned),
                    log,
                )?,
                (pinned, Some(w)) => measure(env, args, &pair, *w, env.pinned_pair(*pinned), log)?,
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
            cpus: cpus_text(env.pinned_pair(pinned), wait.is_some()),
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
                    env.pinned_pair(pinned),
                    false,
                    true,
                )?,
                Some(w) => measure_all(
                    env,
                    args,
                    &[ChildRole::Plant, ChildRole::Controller],
                    w,
                    env.pinned_pair(pinned),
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

/// The CPUs of a row as the tables show them: `plant / controller`, one number for a child
/// in process, `-` when not pinned.
fn cpus_text(cpus: [Option<usize>; 2], pair: bool) -> String {
    match (cpus, pair) {
        ([Some(p), Some(c)], true) => format!("{p} / {c}"),
        ([Some(p), _], false) => p.to_string(),
        _ => "-".into(),
    }
}

/// The placement `cosim run` would choose now (for `wait`, or with its own choice of wait),
/// with its claims held until the returned guard drops.
fn launcher_placement(
    wait: Option<WaitStrategy>,
) -> anyhow::Result<(Placement, cosim_common::placement::CpuClaims)> {
    place(wait, &CpuRequest::Auto).map_err(anyhow::Error::msg)
}

/// The launcher's defaults against in-process: the placement `cosim run` chooses with no
/// options (rows `default options`, with the plant recording only times and then writing
/// `log.csv`), and `--wait block` with both processes on one CPU; in
/// [`BenchOptions::reps`] rounds as [`transport_rows`].
pub(crate) fn default_rows(env: &Env, args: &BenchOptions) -> anyhow::Result<Vec<TransportRow>> {
    // (what, recorder writes log.csv, placement: None = in process, Some(None) = the
    // launcher's own choice of wait, Some(Some(w)) = with --wait w)
    type Spec = (&'static str, bool, Option<Option<WaitStrategy>>);
    let specs: [Spec; 5] = [
        ("in-process", false, None),
        ("2 processes, default options", false, Some(None)),
        (
            "2 processes, --wait block (one CPU)",
            false,
            Some(Some(WaitStrategy::Block)),
        ),
        ("in-process", true, None),
        ("2 processes, default options", true, Some(None)),
    ];
    let mut samples: Vec<Vec<f64>> = vec![Vec::new(); specs.len()];
    let mut placements: Vec<Option<Placement>> = vec![None; specs.len()];
    for _round in 0..args.reps.max(1) {
        for (i, &(_, log, placed)) in specs.iter().enumerate() {
            let s = match placed {
                None => measure(
                    env,
                    args,
                    &[ChildRole::Inprocess],
                    WaitStrategy::default(),
                    [None, None],
                    log,
                )?,
                Some(wait) => {
                    let (p, _claims) = launcher_placement(wait)?;
                    let s = measure(
                        env,
                        args,
                        &[ChildRole::Plant, ChildRole::Controller],
                        p.wait,
                        [p.plant_cpu, p.controller_cpu],
                        log,
                    )?;
                    placements[i] = Some(p);
                    s
                }
            };
            samples[i].extend(s);
        }
    }
    let mut rows = Vec::new();
    let (mut base, mut base_median) = (0.0, 0.0);
    for (((what, log, _), mut s), p) in specs.into_iter().zip(samples).zip(placements) {
        let st = Stats::of(&mut s);
        if p.is_none() {
            base = st.per_second();
            base_median = st.median_ns;
        }
        rows.push(TransportRow {
            transport: what.into(),
            wait: p.as_ref().map_or("-".into(), |p| p.wait.as_str().into()),
            cpus: p.as_ref().map_or("-".into(), |p| {
                cpus_text([p.plant_cpu, p.controller_cpu], true)
            }),
            recorder: if log { "log.csv" } else { "times" }.into(),
            stats: st,
            per_second: st.per_second(),
            ratio_to_in_process: st.per_second() / base,
            median_ratio_to_in_process: base_median / st.median_ns,
        });
    }
    Ok(rows)
}

/// One pair of a many-runs row, running: its two children, its CPU claim, its result files.
struct RunningPair {
    children: Vec<Child>,
    _claims: cosim_common::placement::CpuClaims,
    results: Vec<PathBuf>,
}

/// Starts one lockstep pair of the many-runs rows, placed as `cosim run --wait block` places
/// it.
fn start_pair(env: &Env, args: &BenchOptions) -> anyhow::Result<RunningPair> {
    let (p, claims) = launcher_placement(Some(WaitStrategy::Block))?;
    let run = fresh_run_id("many");
    let mut children = Vec::new();
    let mut results = Vec::new();
    for (role, cpu) in [
        (ChildRole::Plant, p.plant_cpu),
        (ChildRole::Controller, p.controller_cpu),
    ] {
        let result = env.work.join(format!("{run}-{}.json", role.name()));
        let spec = ChildSpec {
            role,
            run: run.clone(),
            config: env.many_config.clone(),
            controller: args.controller.name().into(),
            wait: p.wait.as_str().into(),
            pingpong_trips: 1,
            result: result.clone(),
            log_dir: None,
            timed_links: false,
        };
        match spawn_child(env, &spec, cpu) {
            Ok(c) => children.push(c),
            Err(e) => {
                kill_all(&mut children);
                return Err(e);
            }
        }
        results.push(result);
    }
    Ok(RunningPair {
        children,
        _claims: claims,
        results,
    })
}

/// Kills and reaps every child of `children` still running.
fn kill_all(children: &mut [Child]) {
    for c in children {
        if c.try_wait().ok().flatten().is_none() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Runs `n` pairs, at most `at_once` at a time (the next starts when one has finished), and
/// returns the wall time from the first start to the last exit and the steps of a run.
fn run_pairs(
    env: &Env,
    args: &BenchOptions,
    n: usize,
    at_once: usize,
) -> anyhow::Result<(f64, usize)> {
    let limit = Duration::from_secs(600);
    let t0 = Instant::now();
    let (mut pending, mut running, mut steps) = (n, Vec::<RunningPair>::new(), 0);
    let result = (|| -> anyhow::Result<()> {
        while pending > 0 || !running.is_empty() {
            while pending > 0 && running.len() < at_once.max(1) {
                running.push(start_pair(env, args)?);
                pending -= 1;
            }
            let mut i = 0;
            while i < running.len() {
                let mut done = true;
                for c in &mut running[i].children {
                    match c.try_wait()? {
                        Some(s) if !s.success() => {
                            bail!("a bench child of the many-runs rows exited with {s}")
                        }
                        Some(_) => {}
                        None => done = false,
                    }
                }
                if done {
                    let pair = running.swap_remove(i);
                    steps = read_result(&pair.results[0])?.samples_ns.len() + 1;
                    for r in &pair.results {
                        let _ = std::fs::remove_file(r);
                    }
                } else {
                    i += 1;
                }
            }
            if t0.elapsed() > limit {
                bail!("many-runs pairs still running after {limit:?}");
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        Ok(())
    })();
    if let Err(e) = result {
        for p in &mut running {
            kill_all(&mut p.children);
        }
        return Err(e);
    }
    Ok((t0.elapsed().as_secs_f64(), steps))
}

/// The pair counts of the many-runs rows on `c` CPUs: 1, c, 2c and 4c.
pub(crate) fn pair_counts(c: usize) -> Vec<usize> {
    let mut n = vec![1, c, 2 * c, 4 * c];
    n.dedup();
    n
}

/// Many lockstep pairs, each placed as `cosim run --wait block` places it (a CPU of its own
/// while one is free, else one shared with another pair) and running [`MANY_STEPS_FACTOR`]
/// times the configuration's steps (so that start-up does not hide the stepping): for every
/// pair count of [`pair_counts`], at most one pair per CPU at a time, and for counts above the
/// CPUs also all at once; the wall time from the first start to the last exit, in
/// [`BenchOptions::reps`] rounds.
pub(crate) fn many_rows(env: &Env, args: &BenchOptions) -> anyhow::Result<Vec<ManyRow>> {
    let c = env.cpus.len().max(1);
    let mut specs: Vec<(usize, usize)> = pair_counts(c).into_iter().map(|n| (n, c)).collect();
    specs.extend(
        pair_counts(c)
            .into_iter()
            .filter(|&n| n > c)
            .map(|n| (n, n)),
    );
    let mut walls: Vec<Vec<f64>> = vec![Vec::new(); specs.len()];
    let mut steps = 0;
    for _round in 0..args.reps.max(1) {
        for (&(n, at_once), w) in specs.iter().zip(walls.iter_mut()) {
            let (wall, s) = run_pairs(env, args, n, at_once)?;
            w.push(wall);
            steps = s;
        }
    }
    let mut rows: Vec<ManyRow> = Vec::new();
    let mut one = 0.0;
    for (&(n, at_once), mut w) in specs.iter().zip(walls) {
        w.sort_by(f64::total_cmp);
        let median = w[w.len() / 2];
        let runs_per_s = n as f64 / median;
        if n == 1 {
            one = runs_per_s;
        }
        rows.push(ManyRow {
            pairs: n,
            at_once: at_once.min(n),
            cpus: c,
            steps_per_run: steps,
            wall_s: w,
            median_s: median,
            runs_per_s,
            speedup: runs_per_s / one,
        });
    }
    Ok(rows)
}
