//! The task a run was asked to perform, x_d(t) and ẋ_d(t), as the plant measures the task
//! errors of `summary.json` against it: from the run's configuration, never from what a
//! controller reports, so that a controller cannot make its errors small by reporting a
//! target of its own.

use nalgebra::Matrix3;

use super::dynamics::rotation_log;
use super::trajectory::Trajectory;

/// The configured task of a run: the `[task]` trajectory for the tip position and, for a pose
/// task (m = 6), the tip orientation held from the initial configuration, as the built-in laws
/// pursue them.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskTarget {
    trajectory: Trajectory,
    /// The held orientation as a rotation vector, rad (pose tasks).
    rv_d: [f64; 3],
    m: usize,
    dt_ns: u64,
}

impl TaskTarget {
    /// The target of `trajectory` for a task of dimension `task_dim`, holding the tip
    /// orientation `r_d` when `task_dim` is 6, for a control period of `dt_ns`.
    pub fn new(trajectory: Trajectory, r_d: &Matrix3<f64>, task_dim: usize, dt_ns: u64) -> Self {
        let rv = rotation_log(r_d);
        Self {
            trajectory,
            rv_d: [rv[0], rv[1], rv[2]],
            m: task_dim,
            dt_ns,
        }
    }

    /// The task dimension m.
    pub fn task_dim(&self) -> usize {
        self.m
    }

    /// x_d and ẋ_d of step k into the first m entries of `p_d` and `v_d`, at the step's time
    /// as every controller computes it, t_k = k · (dt_ns · 10⁻⁹) (docs/protocol.md §5): for the
    /// built-in laws these are bit for bit the targets they report. The position rows are the
    /// trajectory's; a pose task's orientation rows are the held orientation (rotation
    /// vector) and ω_d = 0. Allocates nothing.
    pub fn at_step(&self, k: u64, p_d: &mut [f64], v_d: &mut [f64]) {
        let t = k as f64 * (self.dt_ns as f64 * 1e-9);
        let des = self.trajectory.sample(t);
        let lin = self.m.min(3);
        p_d[..lin].copy_from_slice(&des.p[..lin]);
        v_d[..lin].copy_from_slice(&des.v[..lin]);
        if self.m == 6 {
            p_d[3..6].copy_from_slice(&self.rv_d);
            v_d[3..6].fill(0.0);
        }
    }
}
