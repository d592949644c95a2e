//! In-process lockstep runs through the real plant loop and controller runtime: every built-in
//! controller swaps in, runs are repeatable bit for bit, and replaying the recorded states into a
//! fresh controller reproduces the recorded commands.

use cosim_common::formats::config::RunConfig;
use cosim_common::msg::{Header, MsgKind, PlantState};
use cosim_controller::inprocess::InProcessLink;
use cosim_controller::runtime::ControllerRuntime;
use cosim_controller::ControllerKind;
use cosim_plant::output::StepRecord;
use cosim_plant::{run_lockstep, PlantSpec};
use cosim_tests::paper_config as cfg;

fn lockstep(cfg: &RunConfig, kind: ControllerKind) -> Vec<StepRecord> {
    let model = cfg.model().unwrap();
    let runtime = ControllerRuntime::new(cfg, &model, kind).unwrap();
    let mut link = InProcessLink::new(runtime, "test");
    let mut records = Vec::new();
    let stats = run_lockstep(
        &PlantSpec::new("test", cfg.clone()),
        &mut link,
        &mut records,
    )
    .unwrap();
    assert_eq!(stats.steps, cfg.steps());
    records
}

#[test]
fn every_controller_swaps_in_and_tracks_the_circle() {
    let mut c = cfg(2.0);
    c.remove_torque_limits();
    for kind in ControllerKind::ALL {
        let recs = lockstep(&c, kind);
        let worst = recs
            .iter()
            .map(|r| ((r.p[0] - r.p_d[0]).powi(2) + (r.p[1] - r.p_d[1]).powi(2)).sqrt())
            .fold(0.0, f64::max);
        assert!(worst < 1e-3, "{}: position error {worst} m", kind.name());
    }
}

#[test]
fn repeated_runs_are_bit_identical_and_replay_reproduces_commands() {
    let c = cfg(1.0);
    let a = lockstep(&c, ControllerKind::Reconstruct);
    let b = lockstep(&c, ControllerKind::Reconstruct);
    if let Some(k) = a.iter().zip(&b).position(|(x, y)| x != y) {
        panic!("runs differ first at step {k}");
    }
    // Replay the recorded states into a fresh controller.
    let model = c.model().unwrap();
    let mut fresh = ControllerRuntime::new(&c, &model, ControllerKind::Reconstruct).unwrap();
    let hello = Header::for_run(&model, c.dt_ns());
    for r in &a {
        let mut s = PlantState::zeroed(Header::with(&hello, MsgKind::Step, r.step));
        s.q = r.q;
        s.qd = r.qd;
        let cmd = fresh.respond(&s).unwrap();
        assert_eq!(cmd.tau, r.tau_cmd, "step {}", r.step);
        assert_eq!(cmd.tau_raw, r.tau_raw, "step {}", r.step);
    }
}

/// What the SNS allocator reports (task scale, iterations) reaches the log unchanged, on the
/// Panda-like arm whose task is infeasible for part of the run; and the plant's own measure
/// of the task acceleration the command gives up, from its model, agrees with the
/// controller's, computed by other code on the controller's side.
#[test]
fn the_log_carries_the_allocators_task_scale_and_the_plant_measures_the_same_residual() {
    let c = RunConfig::from_file(&cosim_tests::workspace_file(
        "configs/panda-infeasible.toml",
    ))
    .unwrap();
    let recs = lockstep(&c, ControllerKind::Sns);
    let model = c.model().unwrap();
    let mut fresh = ControllerRuntime::new(&c, &model, ControllerKind::Sns).unwrap();
    let hello = Header::for_run(&model, c.dt_ns());
    let (mut scaled, mut iterated) = (0, 0);
    for r in &recs {
        let mut s = PlantState::zeroed(Header::with(&hello, MsgKind::Step, r.step));
        s.q = r.q;
        s.qd = r.qd;
        let cmd = fresh.respond(&s).unwrap();
        assert_eq!(
            cmd.task_scale.to_bits(),
            r.task_scale.to_bits(),
            "step {}",
            r.step
        );
        assert_eq!(cmd.iterations, r.iterations, "step {}", r.step);
        assert!((0.0..=1.0).contains(&r.task_scale), "step {}", r.step);
        scaled += usize::from(r.task_scale < 1.0);
        iterated += usize::from(r.iterations > 0);
        let err = (r.applied_task_residual - cmd.task_residual).abs();
        assert!(
            err <= 1e-9 * (1.0 + cmd.task_residual),
            "step {}: the plant measures {}, the controller {}",
            r.step,
            r.applied_task_residual,
            cmd.task_residual
        );
    }
    assert!(
        scaled > 10 && scaled < recs.len() / 2,
        "{scaled} scaled steps"
    );
    assert!(iterated > scaled, "{iterated} steps with iterations");
}

/// The plant enforces the limit whatever the controller sends, and reports what it applied.
#[test]
fn plant_clamps_to_the_actuator_limit_and_reports_it() {
    let c = cfg(2.0);
    let recs = lockstep(&c, ControllerKind::Clip);
    let over: Vec<_> = recs.iter().filter(|r| r.tau_cmd[0].abs() > 200.0).collect();
    assert!(!over.is_empty(), "the clip run must exceed the limit");
    for r in &recs {
        assert!(r.tau[0].abs() <= 200.0);
        assert_eq!(r.tau[1], r.tau_cmd[1]);
        assert_eq!(
            r.saturated & 1 == 1,
            r.tau_cmd[0].abs() >= 200.0,
            "step {}",
            r.step
        );
    }
    for r in over {
        assert_eq!(r.tau[0], 200.0f64.copysign(r.tau_cmd[0]));
    }
}

/// A controller behind an in-process link that vanishes once it has been sent state `at`.
struct VanishesAt {
    inner: InProcessLink,
    at: u64,
    last_sent: Option<u64>,
}

impl cosim_common::transport::PlantLink for VanishesAt {
    fn connect(
        &mut self,
        hello: &PlantState,
        deadline: std::time::Instant,
    ) -> Result<cosim_common::msg::JointCommand, cosim_common::transport::TransportError> {
        self.inner.connect(hello, deadline)
    }

    fn send_state(
        &mut self,
        state: &PlantState,
    ) -> Result<(), cosim_common::transport::TransportError> {
        self.last_sent = Some(state.header.step);
        self.inner.send_state(state)
    }

    fn recv_command(
        &mut self,
        deadline: std::time::Instant,
    ) -> Result<cosim_common::msg::JointCommand, cosim_common::transport::TransportError> {
        if self.last_sent == Some(self.at) {
            return Err(cosim_common::transport::TransportError::PeerGone {
                run: "test".into(),
                peer: cosim_common::transport::Role::Controller,
                detail: "vanished in the test".into(),
            });
        }
        self.inner.recv_command(deadline)
    }

    fn ready_for_next_controller(&mut self) -> bool {
        self.inner.ready_for_next_controller()
    }

    fn controller_taken_back(&mut self) {
        self.inner.controller_taken_back()
    }
}

#[test]
fn a_run_whose_controller_vanishes_keeps_every_step_completed_before() {
    // The plant records step k − 1 only after it has sent state k: a controller lost while
    // computing the answer to state k must still leave steps 0..k recorded, equal to a
    // full run's.
    let c = cfg(0.3);
    let full = lockstep(&c, ControllerKind::Reconstruct);
    for at in [0u64, 1, 137] {
        let model = c.model().unwrap();
        let runtime = ControllerRuntime::new(&c, &model, ControllerKind::Reconstruct).unwrap();
        let mut link = VanishesAt {
            inner: InProcessLink::new(runtime, "test"),
            at,
            last_sent: None,
        };
        let mut records: Vec<StepRecord> = Vec::new();
        let err =
            run_lockstep(&PlantSpec::new("test", c.clone()), &mut link, &mut records).unwrap_err();
        assert!(err.to_string().contains("vanished in the test"), "{err}");
        assert_eq!(
            records.len() as u64,
            at,
            "rows recorded when lost at step {at}"
        );
        for (a, b) in records.iter().zip(&full) {
            assert_eq!(a.step, b.step);
            assert_eq!(a.q, b.q);
            assert_eq!(a.tau, b.tau);
            assert_eq!(a.p, b.p);
        }
    }
}

/// A law that commands 1e308 N·m on joint 1 from step 5 on.
struct Runaway;

impl cosim_controller::Controller for Runaway {
    fn name(&self) -> &'static str {
        "runaway"
    }
    fn reset(&mut self) {}
    fn compute(
        &mut self,
        input: &cosim_controller::ControlInput<'_>,
        out: &mut cosim_controller::ControlOutput,
    ) -> Result<(), cosim_controller::ControlError> {
        out.tau.fill(0.0);
        if input.step >= 5 {
            out.tau[0] = 1e308;
        }
        out.tau_raw.copy_from(&out.tau);
        Ok(())
    }
}

#[test]
fn a_torque_that_drives_the_state_to_infinity_is_a_divergence_naming_the_joint_and_its_step_is_kept(
) {
    let mut c = cfg(1.0);
    c.remove_torque_limits();
    let model = c.model().unwrap();
    let runtime = ControllerRuntime::with_controller(&c, &model, Box::new(Runaway));
    let mut link = InProcessLink::new(runtime, "test");
    let mut records: Vec<StepRecord> = Vec::new();
    let e = run_lockstep(&PlantSpec::new("test", c.clone()), &mut link, &mut records).unwrap_err();
    let text = e.to_string();
    assert!(
        text.starts_with("step 5: the state diverged") && text.contains("joint "),
        "{text}"
    );
    assert!(!text.contains("positive definite"), "{text}");
    // Steps 0 to 5 are recorded, the last with the torque that made it diverge and the
    // (finite) state it started from.
    assert_eq!(
        records.iter().map(|r| r.step).collect::<Vec<_>>(),
        [0, 1, 2, 3, 4, 5]
    );
    let last = records.last().unwrap();
    assert_eq!(last.tau[0], 1e308);
    assert!(last.q[..3]
        .iter()
        .chain(&last.qd[..3])
        .all(|x| x.is_finite()));
}
