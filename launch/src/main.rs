//! `cosim`: launcher of plant/controller co-simulations.

use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use cosim_launch::cli::{Cli, Cmd};
use cosim_launch::supervisor;

fn main() -> ExitCode {
    let cli = Cli::parse();
    if matches!(
        cli.cmd,
        Cmd::Run(_)
            | Cmd::Paper(_)
            | Cmd::Check(_)
            | Cmd::Replay(_)
            | Cmd::Sweep(_)
            | Cmd::Compare(_)
    ) {
        // The launcher forwards Ctrl-C/SIGTERM to its children and waits for their outputs.
        cosim_common::transport::install_stop_handler();
        // What a controller detaches from itself stays the launcher's, to end with its run.
        supervisor::adopt_orphans();
    }
    let (who, result) = match &cli.cmd {
        Cmd::Plant(a) => (
            "cosim plant",
            cosim_plant_cli::main_with(a).map(|s| {
                // Started by hand (not by a launcher), it ends as cosim-plant does.
                if a.exit_with_parent.is_none() {
                    eprintln!(
                        "cosim plant: run {}: {} steps, outputs in {}",
                        s.run,
                        s.steps,
                        a.out_dir().display()
                    );
                }
            }),
        ),
        Cmd::Controller(a) => (
            "cosim controller",
            cosim_controller::cli::main_with(a).map(|steps| {
                // Started by hand at a terminal it ends as cosim-controller does; under a
                // launcher its stderr is the launcher's, which says how the run ended.
                if !a.list && std::io::IsTerminal::is_terminal(&std::io::stderr()) {
                    eprintln!("cosim controller: {} answered {steps} steps", a.controller);
                }
            }),
        ),
        Cmd::Run(a) => ("cosim run", run(a)),
        Cmd::Paper(a) => ("cosim paper", paper(a)),
        Cmd::Bench(a) => ("cosim bench", bench(a)),
        Cmd::Model(a) => ("cosim model", model(a)),
        Cmd::New(a) => ("cosim new", new(a)),
        Cmd::Check(a) => ("cosim check", check(a)),
        Cmd::Replay(a) => ("cosim replay", replay(a)),
        Cmd::Sweep(a) => ("cosim sweep", sweep(a)),
        Cmd::Compare(a) => ("cosim compare", compare(a)),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{who}: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(a: &cosim_launch::cli::RunArgs) -> anyhow::Result<()> {
    let mut spec = a.resolve()?;
    spec.config = supervisor::configuration_with_settings(
        &spec.config,
        &a.settings(),
        &spec.out,
        spec.force,
    )?;
    let s = supervisor::run(&spec).with_context(|| format!("run {}", spec.run_id))?;
    println!(
        "run {}: {} steps; task velocity error RMS {:.3e} m/s, null velocity error RMS {:.3e} rad/s; outputs in {}",
        spec.run_id,
        s.steps,
        s.velocity_error.rms,
        s.null_velocity_error.rms,
        spec.out.display()
    );
    Ok(())
}

fn check(a: &cosim_launch::cli::CheckArgs) -> anyhow::Result<()> {
    match &a.what {
        cosim_launch::cli::CheckCmd::Determinism(d) => {
            let mut opts = d.options()?;
            opts.config = supervisor::configuration_with_settings(
                &opts.config,
                &d.settings.set,
                &opts.out,
                opts.force,
            )?;
            let report = cosim_launch::check::check_determinism(&opts)?;
            print!("{report}");
            match report.outcome {
                cosim_launch::check::Determinism::Identical { .. } => Ok(()),
                cosim_launch::check::Determinism::Differs(_) => {
                    anyhow::bail!("the runs are not identical (see above)")
                }
            }
        }
    }
}

fn replay(a: &cosim_launch::cli::ReplayArgs) -> anyhow::Result<()> {
    let report = cosim_launch::replay::run_replay(&a.options()?)?;
    print!("{report}");
    Ok(())
}

fn sweep(a: &cosim_launch::cli::SweepArgs) -> anyhow::Result<()> {
    let opts = a.options()?;
    let report = cosim_launch::sweep::run_sweep(&opts)?;
    print!("{}", report.table);
    for e in &report.figure_errors {
        eprintln!("cosim sweep: warning: figure not written: {e}");
    }
    let out = opts.out.display();
    println!(
        "table: {out}/sweep.csv and {out}/sweep.md; figures: {out}/{}; runs: {out}/runs/",
        report
            .metrics
            .iter()
            .map(|m| cosim_launch::sweep::figure_name(m))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let [_, _, failed, not_run] = report.counts;
    if report.interrupted {
        anyhow::bail!(
            "interrupted with {not_run} of {} runs not done; the same command goes on from there",
            report.rows.len()
        );
    }
    if failed > 0 {
        anyhow::bail!(
            "{failed} of {} runs failed (their errors are in {out}/sweep.csv); the same command runs them again",
            report.rows.len()
        );
    }
    Ok(())
}

fn compare(a: &cosim_launch::cli::CompareArgs) -> anyhow::Result<()> {
    let mut opts = a.options()?;
    // The comparison's directory is resumable: its configuration is replaced each time.
    opts.config =
        supervisor::configuration_with_settings(&opts.config, &a.settings.set, &opts.out, true)?;
    let report = cosim_launch::compare::run_compare(&opts)?;
    print!("{}", report.table);
    for e in &report.figure_errors {
        eprintln!("cosim compare: warning: figure not written: {e}");
    }
    let out = opts.out.display();
    println!("table: {out}/compare.md; figure: {out}/comparison.png; runs: {out}/runs/");
    if report.interrupted {
        anyhow::bail!("interrupted; the same command goes on from there");
    }
    let failed = report.rows.iter().filter(|r| r.error.is_some()).count();
    if failed > 0 {
        anyhow::bail!(
            "{failed} of {} controllers failed (see above)",
            report.rows.len()
        );
    }
    Ok(())
}

fn new(a: &cosim_launch::cli::NewArgs) -> anyhow::Result<()> {
    let cosim_launch::cli::NewCmd::Controller(c) = &a.what;
    // The name is checked before the checkout is looked for, so that a bad name is the error.
    cosim_launch::new::check_crate_name(&c.name)?;
    let written = cosim_launch::new::new_controller(&c.options()?)?;
    let quote = |p: &std::path::Path| {
        let s = p.display().to_string();
        shlex::try_quote(&s).map_or(s.clone(), |q| q.into_owned())
    };
    let dir = &written.dir;
    println!(
        "wrote {}, a controller crate building against the cosim checkout {}:",
        dir.display(),
        written.cosim.display()
    );
    let width = written
        .files
        .iter()
        .map(|(p, _)| p.display().to_string().len())
        .max()
        .unwrap_or(0);
    for (p, what) in &written.files {
        println!("  {:width$}  {what}", p.display().to_string());
    }
    let cosim = std::env::current_exe()
        .ok()
        .filter(|p| p.exists())
        .unwrap_or_else(|| written.target_dir.join("release/cosim"));
    println!("build it (in its directory, where .cargo/config.toml applies), then run it:");
    println!("  cd {} && cargo build --release", quote(dir));
    println!(
        "  {} run --config {} --controller-cmd {}",
        quote(&cosim),
        quote(&written.cosim.join("configs/planar-4r.toml")),
        // The command is split as a shell splits words: quoted for it, then for the shell.
        {
            let bin = quote(&written.binary(&c.name));
            shlex::try_quote(&bin).map_or(bin.clone(), |q| q.into_owned())
        }
    );
    Ok(())
}

fn model(a: &cosim_launch::cli::ModelArgs) -> anyhow::Result<()> {
    let mut cfg = cosim_common::formats::config::RunConfig::from_file(&a.config)?;
    if a.no_torque_limits {
        cfg.remove_torque_limits();
    }
    let model = cfg.model()?;
    let description =
        cosim_common::formats::model_json::ModelDescription::of(&model, Some(cfg.dt_ns()));
    print!("{}", description.to_json());
    Ok(())
}

fn paper(a: &cosim_launch::cli::PaperArgs) -> anyhow::Result<()> {
    let report = cosim_launch::paper::run_paper(&a.options()?)?;
    print!("{}", report.table);
    for e in &report.figure_errors {
        eprintln!("cosim paper: warning: figure not written: {e}");
    }
    println!(
        "figures: {}/<scenario>/figure.png and {}/comparison.png; table: {}/summary.md",
        report.out.display(),
        report.out.display(),
        report.out.display()
    );
    Ok(())
}

fn bench(a: &cosim_launch::cli::BenchArgs) -> anyhow::Result<()> {
    if let Some(spec) = &a.child {
        return cosim_bench::run_child(spec);
    }
    let run_paper = |out: &std::path::Path| {
        let options = cosim_launch::paper::PaperOptions {
            out: out.to_path_buf(),
            config: None,
            transport: cosim_launch::supervisor::RunTransport::default(),
            controller_cmd: None,
            animate: false,
            force: false,
            settings: Vec::new(),
        };
        cosim_launch::paper::run_paper(&options).map(|r| r.figure_errors)
    };
    let report = cosim_bench::run(&a.options()?, &run_paper)?;
    let md = cosim_bench::render_markdown(&report);
    print!("{md}");
    if let Some(p) = &a.markdown {
        std::fs::write(p, &md).with_context(|| format!("cannot write {}", p.display()))?;
    }
    if let Some(p) = &a.json {
        let text = serde_json::to_string_pretty(&report)?;
        std::fs::write(p, text).with_context(|| format!("cannot write {}", p.display()))?;
    }
    Ok(())
}
