//! What is timed in this process: the per-step work on the paper arm and on the Panda-like
//! 7-DOF arm (pose and position task, saturated and not), at states a run really visits; and
//! the scaling study on planar chains.

use std::fmt::Write as _;
use std::path::Path;
use std::time::Duration;

use anyhow::{bail, Context};
use cosim_common::formats::config::RunConfig;
use cosim_common::msg::Header;
use cosim_common::physics::dynamics::{crba, forward_dynamics, nonlinear_effects, rnea, RobotData};
use cosim_common::physics::model::RobotModel;
use cosim_controller::runtime::ControllerRuntime;
use cosim_controller::{
    ControlInput, ControlOutput, Controller, ControllerKind, ResolvedAcceleration,
};
use cosim_plant::{Plant, Rk4};
use nalgebra::DVector;

use crate::report::{FnRow, ScalingRow};
use crate::timing::{exponent, time_all, Timed};

/// A state of a run: step, q, q̇.
struct Visited {
    step: u64,
    q: DVector<f64>,
    qd: DVector<f64>,
}

/// Runs the reconstruct scenario of `cfg` in process and returns the first state at which
/// eq. 5 exceeds a torque limit after step `at` (if any) and the state at step `at` (or the last
/// step of a shorter run).
fn run_states(cfg: &RunConfig, at: u64) -> anyhow::Result<(Option<Visited>, Visited)> {
    let model = cfg.model()?;
    let mut plant = Plant::from_config(cfg)?;
    let mut ctrl = ControllerRuntime::new(cfg, &model, ControllerKind::Reconstruct)?;
    let hello = Header::for_run(&model, cfg.dt_ns());
    let n = model.dof();
    let mut unsat = None;
    for k in 0..cfg.steps() {
        let visited = Visited {
            step: k,
            q: plant.q().clone(),
            qd: plant.qd().clone(),
        };
        let cmd = ctrl
            .respond(&plant.observe(&hello))
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        if k == at.min(cfg.steps() - 1) {
            unsat = Some(Visited {
                step: k,
                q: visited.q.clone(),
                qd: visited.qd.clone(),
            });
        }
        if model.limit_violations(&cmd.tau_raw[..n]) != 0 {
            if let Some(unsat) = unsat {
                return Ok((Some(visited), unsat));
            }
        }
        plant
            .advance(&cmd.tau[..n])
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    Ok((None, unsat.context("the run has no steps")?))
}

/// The Panda-like 7-DOF arm (`models/panda_like.urdf`), built into the executable so that
/// `cosim bench` runs from any directory.
const PANDA_URDF: &str = include_str!("../../../models/panda_like.urdf");
/// IK seed of the Panda-like scenarios (a "ready" pose, elbow up, wrist turned down).
const PANDA_SEED: [f64; 7] = [0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8];
/// Step of the Panda-like scenarios whose state is timed: mid-circle, moving fast.
const PANDA_STEP: u64 = 1000;
/// Radius of the Panda-like circle, m.
const PANDA_RADIUS: f64 = 0.1;

/// The Panda-like benchmark scenario: the URDF arm (base `panda_link0`, tip `panda_hand_tcp`,
/// gravity (0, 0, −9.81), the URDF's effort limits) with `task`, tracing a horizontal circle of
/// 0.1 m once in 2 s from the tip position at [`PANDA_SEED`] (`initial.q = "ik"`); `limit`
/// overrides one joint's torque limit with ±value.
fn panda_cfg(
    urdf: &Path,
    task: cosim_common::physics::model::TaskSpace,
    limit: Option<(&str, f64)>,
) -> anyhow::Result<RunConfig> {
    let model = cosim_common::formats::urdf::load(
        urdf,
        &cosim_common::formats::urdf::UrdfChain {
            base: "panda_link0",
            tip: "panda_hand_tcp",
            task,
            gravity: nalgebra::Vector3::new(0.0, 0.0, -9.81),
        },
    )?;
    let mut data = RobotData::new(&model);
    let p0 = *cosim_common::physics::dynamics::forward_kinematics(
        &model,
        &mut data,
        &DVector::from_column_slice(&PANDA_SEED),
    );
    let (m, r) = (model.task_dim(), model.redundancy());
    let list = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:?}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let mut toml = format!(
        "[robot]\nname = \"panda-like\"\nurdf = {urdf:?}\nbase = \"panda_link0\"\n\
         tip = \"panda_hand_tcp\"\ntask = \"{task}\"\n",
        urdf = urdf.display().to_string(),
        task = task.name()
    );
    if let Some((joint, value)) = limit {
        let _ = writeln!(
            toml,
            "[robot.torque_limit]\n{joint} = [{:?}, {value:?}]",
            -value
        );
    }
    let _ = write!(
        toml,
        "[sim]\ndt = 0.001\nduration = 2.0\n\
         [task]\ntype = \"circle\"\ncenter = [{}]\nradius = {PANDA_RADIUS:?}\nturns = 1.0\n\
         duration = 2.0\n\
         [controller]\nkp = [{}]\nkv = [{}]\nknull = [{}]\nkappa = 1.0\n\
         [initial]\nq = \"ik\"\nseed = [{}]\n",
        list(&[p0.x - PANDA_RADIUS, p0.y, p0.z]),
        list(&vec![400.0; m]),
        list(&vec![40.0; m]),
        list(&vec![10.0; r]),
        list(&PANDA_SEED),
    );
    Ok(RunConfig::from_toml_str(
        &toml,
        &urdf.with_file_name("panda-bench.toml"),
    )?)
}

/// The controllers timed on one arm: (row name, kind, configuration, state).
type Case<'a> = (&'static str, ControllerKind, &'a RunConfig, &'a Visited);

/// Times the per-step work on one arm: RNEA, M, forward dynamics, one RK4 step, the plant's
/// task state and the controller `cases`, into `names`/`fns` (arm label first).
fn arm_rows(
    arm: &str,
    cfg: &RunConfig,
    state: &Visited,
    cases: &[Case<'_>],
    names: &mut Vec<(String, String)>,
    fns: &mut Vec<Timed>,
) -> anyhow::Result<()> {
    use std::hint::black_box as bb;
    let model = cfg.model()?;
    let n = model.dof();
    let mut push = |name: &str, f: Timed| {
        names.push((arm.to_string(), name.to_string()));
        fns.push(f);
    };
    let (q0, qd0) = (state.q.clone(), state.qd.clone());
    let tau = DVector::from_fn(n, |i, _| 50.0 - 20.0 * i as f64);
    let qdd = DVector::from_fn(n, |i, _| 2.0 * ((i as f64) * 0.9 + 0.4).sin());
    {
        let (m, q, qd, x, mut d) = (
            model.clone(),
            q0.clone(),
            qd0.clone(),
            qdd.clone(),
            RobotData::new(&model),
        );
        push(
            "RNEA (inverse dynamics)",
            Timed::new(move || {
                bb(rnea(&m, &mut d, bb(&q), bb(&qd), bb(&x)));
            }),
        );
    }
    {
        let (m, q, mut d) = (model.clone(), q0.clone(), RobotData::new(&model));
        push(
            "M(q), CRBA",
            Timed::new(move || {
                bb(crba(&m, &mut d, bb(&q)));
            }),
        );
    }
    {
        let (m, q, qd, t, mut d) = (
            model.clone(),
            q0.clone(),
            qd0.clone(),
            tau.clone(),
            RobotData::new(&model),
        );
        forward_dynamics(&m, &mut d, &q, &qd, &t)?;
        push(
            "forward dynamics (prepare + solve)",
            Timed::new(move || {
                let _ = bb(forward_dynamics(&m, &mut d, bb(&q), bb(&qd), bb(&t)));
            }),
        );
    }
    {
        let (mut q, mut qd) = (q0.clone(), qd0.clone());
        let (q0, qd0) = (q0.clone(), qd0.clone());
        let mut data = RobotData::new(&model);
        let mut rk4 = Rk4::new(n);
        let h = cfg.dt_ns() as f64 * 1e-9 / f64::from(cfg.sim.substeps.max(1));
        let m = model.clone();
        push(
            "plant RK4 step",
            Timed::new(move || {
                q.copy_from(&q0);
                qd.copy_from(&qd0);
                let _ = bb(rk4.step(&m, &mut data, &mut q, &mut qd, &tau, h));
            }),
        );
    }
    let mut plant = Plant::from_config(cfg)?;
    push(
        "plant task state (p, ṗ, Nᵀq̇ for the log)",
        Timed::new(move || {
            bb(plant.task_state());
        }),
    );
    for &(name, kind, cfg, state) in cases {
        // The case's own model: its limits may differ from the arm's.
        let model = cfg.model()?;
        let mut ctrl = kind.build(cfg, &model)?;
        let mut out = ControlOutput::new(&model);
        let (step, q, qd) = (state.step, state.q.clone(), state.qd.clone());
        let t = step as f64 * cfg.dt_ns() as f64 * 1e-9;
        let mut call = move || {
            let inp = ControlInput {
                step,
                t,
                q: &q,
                qd: &qd,
            };
            bb(ctrl.compute(bb(&inp), &mut out)).map(|_| out.saturated)
        };
        let saturated = call()?;
        if name.ends_with(", saturated") && saturated == 0 {
            bail!("{arm}: the state for {name:?} does not saturate any joint");
        }
        push(
            name,
            Timed::new(move || {
                let _ = call();
            }),
        );
    }
    Ok(())
}

/// Arm label of the paper arm's rows in the steps section.
pub const PAPER_ARM: &str = "paper-3r";
/// Arm label of the Panda-like rows with a pose task.
pub const PANDA_POSE: &str = "panda-like, pose (m = 6, r = 1)";
/// Arm label of the Panda-like rows with a position task.
pub const PANDA_POSITION: &str = "panda-like, position (m = 3, r = 4)";

/// The steps section: the per-step work on the paper arm (the lockstep scenario `cfg`) and on
/// the Panda-like arm with both task spaces; the URDF is written into `work`.
pub(crate) fn step_rows(
    cfg: &RunConfig,
    work: &Path,
    budget: Duration,
) -> anyhow::Result<Vec<FnRow>> {
    use cosim_common::physics::model::TaskSpace;
    let mut names = Vec::new();
    let mut fns = Vec::new();
    // The paper arm: the lockstep scenario, step 100 (unsaturated) and the first state where
    // eq. 5 exceeds joint 1's limit.
    let (sat, unsat) = run_states(cfg, 100)?;
    let mut cases: Vec<Case<'_>> = vec![
        (
            "controller clip, unsaturated",
            ControllerKind::Clip,
            cfg,
            &unsat,
        ),
        (
            "controller reconstruct, unsaturated",
            ControllerKind::Reconstruct,
            cfg,
            &unsat,
        ),
        (
            "controller resolved-acceleration",
            ControllerKind::ResolvedAcceleration,
            cfg,
            &unsat,
        ),
    ];
    if let Some(sat) = &sat {
        cases.insert(
            1,
            ("controller clip, saturated", ControllerKind::Clip, cfg, sat),
        );
        cases.push((
            "controller reconstruct, saturated",
            ControllerKind::Reconstruct,
            cfg,
            sat,
        ));
    }
    arm_rows(PAPER_ARM, cfg, &unsat, &cases, &mut names, &mut fns)?;
    // The Panda-like arm, pose and position task: mid-circle, with the URDF's limits
    // (unsaturated), and the same state with panda_joint2 limited to 80 % of the torque eq. 5
    // asks of it there (saturated).
    let urdf = work.join("panda_like.urdf");
    std::fs::write(&urdf, PANDA_URDF)
        .with_context(|| format!("cannot write {}", urdf.display()))?;
    for (arm, task) in [
        (PANDA_POSE, TaskSpace::Pose),
        (PANDA_POSITION, TaskSpace::Position),
    ] {
        let base = panda_cfg(&urdf, task, None)?;
        let (_, state) = run_states(&base, PANDA_STEP)?;
        let model = base.model()?;
        let mut out = ControlOutput::new(&model);
        ControllerKind::Clip.build(&base, &model)?.compute(
            &ControlInput {
                step: state.step,
                t: state.step as f64 * base.dt_ns() as f64 * 1e-9,
                q: &state.q,
                qd: &state.qd,
            },
            &mut out,
        )?;
        let limited = panda_cfg(
            &urdf,
            task,
            Some(("panda_joint2", 0.8 * out.tau_raw[1].abs())),
        )?;
        let cases: Vec<Case<'_>> = vec![
            (
                "controller clip, unsaturated",
                ControllerKind::Clip,
                &base,
                &state,
            ),
            (
                "controller clip, saturated",
                ControllerKind::Clip,
                &limited,
                &state,
            ),
            (
                "controller reconstruct, unsaturated",
                ControllerKind::Reconstruct,
                &base,
                &state,
            ),
            (
                "controller resolved-acceleration",
                ControllerKind::ResolvedAcceleration,
                &base,
                &state,
            ),
            (
                "controller reconstruct, saturated",
                ControllerKind::Reconstruct,
                &limited,
                &state,
            ),
        ];
        arm_rows(arm, &base, &state, &cases, &mut names, &mut fns)?;
    }
    let stats = time_all(&mut fns, budget);
    Ok(names
        .into_iter()
        .zip(stats)
        .map(|((arm, name), stats)| FnRow { arm, name, stats })
        .collect())
}

/// The configuration `base` with its arm replaced by a planar chain of `n` equal links of total
/// reach 0.75 m, unlimited, with gravity; not validated (chains beyond the wire's 16 joints).
fn chain_cfg(base: &RunConfig, n: usize) -> RunConfig {
    let mut cfg = base.clone();
    cfg.set_robot(&RobotModel::uniform_chain(n).expect("valid chain"), 100.0);
    cfg
}

/// The scaling section: dynamics and controller cost on planar chains of growing n, with the
/// fitted exponents.
pub(crate) fn scaling_rows(base: &RunConfig, budget: Duration) -> anyhow::Result<Vec<ScalingRow>> {
    use std::hint::black_box as bb;
    const DYN_NS: [usize; 5] = [3, 7, 14, 28, 64];
    const CTRL_NS: [usize; 4] = [3, 7, 14, 28];
    let state = |n: usize| {
        (
            DVector::from_fn(n, |i, _| 0.3 + 0.7 * ((i as f64) * 1.3).sin()),
            DVector::from_fn(n, |i, _| 0.5 * ((i as f64) * 0.7 + 0.2).cos()),
            DVector::from_fn(n, |i, _| 2.0 * ((i as f64) * 0.9 + 0.4).sin()),
        )
    };
    // (quantity, expected exponent)
    let quantities: [(&str, f64); 6] = [
        ("M(q), CRBA", 2.0),
        ("h(q, q̇), RNEA", 1.0),
        ("forward dynamics (CRBA + RNEA + Cholesky)", 3.0),
        ("plant RK4 step", 3.0),
        ("controller resolved-acceleration", 2.0),
        ("controller + plant step", 3.0),
    ];
    // (quantity index, n) of each timed function.
    let mut keys: Vec<(usize, usize)> = Vec::new();
    let mut fns = Vec::new();
    for n in DYN_NS {
        let cfg = chain_cfg(base, n);
        let model = cfg.model()?;
        let (q0, qd0, x) = state(n);
        {
            let (m, q0, mut d) = (model.clone(), q0.clone(), RobotData::new(&model));
            keys.push((0, n));
            fns.push(Timed::new(move || {
                bb(crba(&m, &mut d, bb(&q0)));
            }));
        }
        {
            let (m, q0, qd0) = (model.clone(), q0.clone(), qd0.clone());
            let mut d = RobotData::new(&model);
            keys.push((1, n));
            fns.push(Timed::new(move || {
                bb(nonlinear_effects(&m, &mut d, bb(&q0), bb(&qd0)));
            }));
        }
        {
            let (m, q0, qd0, x) = (model.clone(), q0.clone(), qd0.clone(), x.clone());
            let mut d = RobotData::new(&model);
            keys.push((2, n));
            fns.push(Timed::new(move || {
                let _ = bb(forward_dynamics(&m, &mut d, bb(&q0), bb(&qd0), bb(&x)));
            }));
        }
        {
            let (m, q0, qd0, x) = (model.clone(), q0.clone(), qd0.clone(), x.clone());
            let (mut d, mut rk4) = (RobotData::new(&model), Rk4::new(n));
            let (mut q, mut qd) = (q0.clone(), qd0.clone());
            keys.push((3, n));
            fns.push(Timed::new(move || {
                q.copy_from(&q0);
                qd.copy_from(&qd0);
                let _ = bb(rk4.step(&m, &mut d, &mut q, &mut qd, bb(&x), 1e-3));
            }));
        }
        if !CTRL_NS.contains(&n) {
            continue;
        }
        let t = 500.0 * cfg.dt_ns() as f64 * 1e-9;
        for with_plant in [false, true] {
            let mut ctrl = ResolvedAcceleration::new(&cfg, &model)?;
            let mut out = ControlOutput::new(&model);
            let (m, q0, qd0) = (model.clone(), q0.clone(), qd0.clone());
            let (mut d, mut rk4) = (RobotData::new(&model), Rk4::new(n));
            let (mut q, mut qd) = (q0.clone(), qd0.clone());
            let mut call = move || {
                let inp = ControlInput {
                    step: 500,
                    t,
                    q: &q0,
                    qd: &qd0,
                };
                let r = bb(ctrl.compute(bb(&inp), &mut out));
                if with_plant {
                    q.copy_from(&q0);
                    qd.copy_from(&qd0);
                    let _ = bb(rk4.step(&m, &mut d, &mut q, &mut qd, &out.tau, 1e-3));
                }
                r
            };
            call()?;
            keys.push((if with_plant { 5 } else { 4 }, n));
            fns.push(Timed::new(move || {
                let _ = call();
            }));
        }
    }
    let stats = time_all(&mut fns, budget);
    Ok(quantities
        .iter()
        .enumerate()
        .map(|(qi, &(name, expected))| {
            let points: Vec<(usize, f64)> = keys
                .iter()
                .zip(&stats)
                .filter(|((k, _), _)| *k == qi)
                .map(|((_, n), st)| (*n, st.median_ns))
                .collect();
            let pick = |f: &dyn Fn(usize) -> bool| -> Vec<(usize, f64)> {
                points.iter().copied().filter(|p| f(p.0)).collect()
            };
            ScalingRow {
                name: name.into(),
                exponent_7_28: exponent(&pick(&|n| (7..=28).contains(&n))),
                exponent_large: exponent(&pick(&|n| n >= 14)),
                expected,
                points,
            }
        })
        .collect())
}
