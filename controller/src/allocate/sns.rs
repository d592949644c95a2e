//! Saturation in the null space (the SNS family of Flacco, De Luca and Khatib), at the torque
//! level, for one task and the null motion beneath it.
//!
//! Let a = J M⁻¹ τ_kdc be the task's share of the nominal torque and u = J M⁻¹ (τ_kdc − h) +
//! J̇ q̇ the task acceleration it commands. A torque τ = τ_kdc + δ moves the task by
//! J M⁻¹ δ; keeping the direction of u and scaling it by s ∈ [0, 1] asks
//! J M⁻¹ δ = −(1 − s) u. The algorithm:
//!
//! 1. The one-shot reconstruction ([`crate::Reconstruction`]) first: if it holds the task
//!    (consistent constraint, n − s ≥ m) with every joint within its limits in one pass, that
//!    is the result, bit for bit, s = 1.
//! 2. Otherwise S, the set of joints held at a bound, starts empty. With S fixed, the free joints' δ that meets J M⁻¹ δ = −(1 − s) u with the least
//!    null degradation |Nᵀ M⁻¹ δ| is the LSE problem of eqs. 18–19 with its right-hand side
//!    moved by −(1 − s) u; being linear in that right-hand side, it is δ(s) = δ₀ + s (δ₁ − δ₀)
//!    from two solves (s = 0 and s = 1).
//! 3. The limits of the free joints bound s to an interval. If it contains 1, δ(1) is the
//!    result (s = 1). Otherwise the largest feasible s is remembered with its torque if it
//!    beats the best so far, and a joint past a limit at s = 1 joins S at the bound it
//!    crosses: first the most critical one (the one whose limit bounds s first), as SNS
//!    does, and, if that path ends without s = 1, the others after it (a depth-first search
//!    over which joint saturates next, each saturated set visited once).
//! 4. A path ends when fewer free joints than task rows would remain, or when the free joints
//!    cannot move the task in every direction. The search visits **at most n² saturated sets**
//!    (one LSE solve and one re-solve with its factorisations each); the first path is plain SNS, at most n sets. The result is
//!    the first s = 1 torque found, else the best scaled one, or, if no set gave a feasible
//!    s, the one-shot reconstruction's own result clamped (reported as s = 0).
//!
//! The result is clamped to the limits at the end (the bound a joint is scaled onto is met up
//! to rounding), so no torque outside them is ever returned. Allocates nothing per cycle.

use cosim_common::msg::MAX_DOF;
use cosim_common::physics::dynamics::{DynamicsError, RobotData};
use cosim_common::physics::linalg::{resolve_lse, solve_lse, LseWorkspace, Mat, RANK_TOL};
use cosim_common::physics::model::{RobotModel, TorqueLimit};
use nalgebra::{DMatrix, DVector};

use super::{inverse_inertia, Allocation, Allocator, Measure};
use crate::Reconstruction;

/// The SNS allocator (see the module documentation).
#[derive(Debug, Clone)]
pub struct Sns {
    one_shot: Reconstruction,
    chol: DMatrix<f64>,
    m_inv: DMatrix<f64>,
    col: DVector<f64>,
    jm: DMatrix<f64>,
    nm: DMatrix<f64>,
    u: Vec<f64>,
    c: Mat,
    e: Mat,
    d: Vec<f64>,
    d0: Vec<f64>,
    f: Vec<f64>,
    x1: Vec<f64>,
    x0: Vec<f64>,
    free: Vec<usize>,
    best: DVector<f64>,
    ws: LseWorkspace,
    /// Search nodes still to visit: a saturated set and its bounds.
    stack: Vec<(u32, [f64; MAX_DOF])>,
    visited: Vec<u64>,
    candidates: Vec<(u8, f64, usize, f64)>,
    measure: Measure,
}

impl Sns {
    /// Buffers for `model`.
    pub fn new(model: &RobotModel) -> Self {
        let (n, m, r) = (model.dof(), model.task_dim(), model.redundancy());
        Self {
            one_shot: Reconstruction::new(model),
            chol: DMatrix::zeros(n, n),
            m_inv: DMatrix::zeros(n, n),
            col: DVector::zeros(n),
            jm: DMatrix::zeros(m, n),
            nm: DMatrix::zeros(r, n),
            u: vec![0.0; m],
            c: Mat::with_capacity(m.max(n), n),
            e: Mat::with_capacity(n, n),
            d: vec![0.0; m.max(n)],
            d0: vec![0.0; m.max(n)],
            f: vec![0.0; n],
            x1: vec![0.0; n],
            x0: vec![0.0; n],
            free: Vec::with_capacity(n),
            best: DVector::zeros(n),
            ws: LseWorkspace::new(n),
            stack: Vec::with_capacity(n * n * n + 1),
            visited: Vec::with_capacity(n * n + 1),
            candidates: Vec::with_capacity(n),
            measure: Measure::new(model),
        }
    }

    /// The allocated torque and what the method did, the residuals not yet measured.
    fn allocate_unmeasured(
        &mut self,
        model: &RobotModel,
        data: &RobotData,
        tau_kdc: &DVector<f64>,
        tau: &mut DVector<f64>,
    ) -> Result<Allocation, DynamicsError> {
        // 1. The one-shot reconstruction, when it is enough.
        let one = self
            .one_shot
            .reconstruct_torque(model, data, tau_kdc, tau)?;
        if one.passes <= 1 && one.task_held && model.limit_violations(tau.as_slice()) == 0 {
            return Ok(Allocation {
                saturated: one.saturated,
                iterations: one.passes,
                ..Allocation::untouched()
            });
        }
        self.task_maps(model, data, tau_kdc)?;
        let Scaled {
            best_s,
            mut best_sat,
            iterations,
        } = match self.search(model, tau_kdc, tau) {
            Searched::Held(allocation) => return Ok(allocation),
            Searched::Scaled(scaled) => scaled,
        };
        // 4. The best scaled torque found, or the one-shot reconstruction's own result (still
        //    in `tau`: its least-squares torque where the task cannot be held), clamped.
        let task_scale = if best_s >= 0.0 {
            tau.copy_from(&self.best);
            best_s
        } else {
            best_sat = 0;
            0.0
        };
        if tau.iter().any(|x| !x.is_finite()) {
            // Never hand NaN on: the clamped nominal torque.
            tau.copy_from(tau_kdc);
        }
        model.clamp_torque_mut(tau.as_mut_slice());
        Ok(Allocation {
            saturated: best_sat | model.at_limit(tau.as_slice()),
            iterations,
            task_scale,
            task_held: false,
            task_residual: 0.0,
            null_degradation: 0.0,
        })
    }

    /// Step 2's start: M⁻¹, J M⁻¹, Nᵀ M⁻¹ and the commanded task acceleration u, into
    /// `m_inv`, `jm`, `nm` and `u`.
    fn task_maps(
        &mut self,
        model: &RobotModel,
        data: &RobotData,
        tau_kdc: &DVector<f64>,
    ) -> Result<(), DynamicsError> {
        let (n, m, r) = (model.dof(), model.task_dim(), model.redundancy());
        inverse_inertia(data, &mut self.chol, &mut self.col, &mut self.m_inv)?;
        self.jm.gemm(1.0, &data.jac, &self.m_inv, 0.0);
        if r > 0 {
            self.nm.gemm_tr(1.0, &data.null, &self.m_inv, 0.0);
        }
        for i in 0..m {
            self.u[i] = (0..n)
                .map(|k| self.jm[(i, k)] * (tau_kdc[k] - data.h[k]))
                .sum::<f64>()
                + data.jdot_qdot[i];
        }
        Ok(())
    }

    /// The depth-first search over saturated sets (steps 2 and 3 of the module
    /// documentation), within its budget of n² sets: a set that holds the task at s = 1
    /// ends it with its torque in `tau`, clamped; otherwise the best scaled set found, its
    /// torque in `best`.
    fn search(
        &mut self,
        model: &RobotModel,
        tau_kdc: &DVector<f64>,
        tau: &mut DVector<f64>,
    ) -> Searched {
        let (n, m) = (model.dof(), model.task_dim());
        let limits = model.torque_limits();
        // Every joint free to start with: the scaling, not the nominal torque, decides which
        // joint saturates first.
        let mut hat = [0.0; MAX_DOF];
        for k in 0..n {
            hat[k] = tau_kdc[k];
        }
        let mut best_s = -1.0f64;
        let mut best_sat = 0u32;
        let mut iterations = 0u32;
        let budget = (n * n).max(1);
        self.stack.clear();
        self.visited.clear();
        self.stack.push((0u32, hat));
        while let Some((sat, hat)) = self.stack.pop() {
            if iterations as usize >= budget {
                break;
            }
            if !self.first_visit(n, limits, sat, &hat) {
                continue;
            }
            iterations += 1;
            self.free.clear();
            self.free.extend((0..n).filter(|k| sat & (1 << k) == 0));
            let nf = self.free.len();
            if nf < m {
                continue;
            }
            if !self.solve_set(model, tau_kdc, sat, &hat) {
                // The free joints cannot move the task in every direction any more.
                continue;
            }
            let (lo_s, hi_s) = self.scaling_interval(limits, tau_kdc);
            let feasible = lo_s <= hi_s;
            if feasible && hi_s >= 1.0 {
                // s = 1: the task held within the limits.
                for k in 0..n {
                    tau[k] = hat[k];
                }
                for (jf, &k) in self.free.iter().enumerate() {
                    tau[k] = tau_kdc[k] + self.x1[jf];
                }
                model.clamp_torque_mut(tau.as_mut_slice());
                return Searched::Held(Allocation {
                    saturated: sat | model.at_limit(tau.as_slice()),
                    iterations,
                    ..Allocation::untouched()
                });
            }
            if feasible && hi_s > best_s {
                best_s = hi_s;
                best_sat = sat;
                for k in 0..n {
                    self.best[k] = hat[k];
                }
                for (jf, &k) in self.free.iter().enumerate() {
                    self.best[k] = tau_kdc[k] + self.x0[jf] + hi_s * (self.x1[jf] - self.x0[jf]);
                }
            }
            if nf > m {
                self.push_children(sat, &hat);
            }
        }
        Searched::Scaled(Scaled {
            best_s,
            best_sat,
            iterations,
        })
    }

    /// Whether the saturated set `sat` with the bounds `hat` is seen for the first time (it is
    /// then marked as visited).
    fn first_visit(
        &mut self,
        n: usize,
        limits: &[Option<TorqueLimit>],
        sat: u32,
        hat: &[f64; MAX_DOF],
    ) -> bool {
        // A set is the joints held and, for each, which bound: bit 32 + k for an upper one.
        let upper = (0..n)
            .filter(|&k| sat & (1 << k) != 0 && limits[k].is_some_and(|l| hat[k] == l.upper))
            .fold(0u64, |acc, k| acc | 1 << k);
        let key = u64::from(sat) | upper << 32;
        if self.visited.contains(&key) {
            return false;
        }
        self.visited.push(key);
        true
    }

    /// The free joints' δ for the saturated set `sat` held at `hat` (the joints of `free`),
    /// at s = 1 into `x1` and at s = 0 into `x0`; false when the free joints cannot move the
    /// task in every direction.
    fn solve_set(
        &mut self,
        model: &RobotModel,
        tau_kdc: &DVector<f64>,
        sat: u32,
        hat: &[f64; MAX_DOF],
    ) -> bool {
        let (n, m, r) = (model.dof(), model.task_dim(), model.redundancy());
        let nf = self.free.len();
        // d = (J M⁻¹)_S Δτ, f = Nᵀ (M⁻¹)_S Δτ (eqs. 14, 17); d₀ = d − u for s = 0.
        for i in 0..m {
            self.d[i] = (0..n)
                .filter(|k| sat & (1 << k) != 0)
                .map(|k| self.jm[(i, k)] * (tau_kdc[k] - hat[k]))
                .sum();
            self.d0[i] = self.d[i] - self.u[i];
        }
        for i in 0..r {
            self.f[i] = (0..n)
                .filter(|k| sat & (1 << k) != 0)
                .map(|k| self.nm[(i, k)] * (tau_kdc[k] - hat[k]))
                .sum();
        }
        self.c.reshape_zeroed(m, nf);
        self.e.reshape_zeroed(r, nf);
        for (jf, &k) in self.free.iter().enumerate() {
            for i in 0..m {
                self.c[(i, jf)] = self.jm[(i, k)];
            }
            for i in 0..r {
                self.e[(i, jf)] = self.nm[(i, k)];
            }
        }
        let lse1 = solve_lse(
            &self.c,
            &self.d,
            &self.e,
            &self.f,
            RANK_TOL,
            &mut self.ws,
            &mut self.x1,
        );
        if lse1.rank_c < m {
            return false;
        }
        // s = 0 with the same factorisations.
        resolve_lse(
            &self.c,
            &self.d0,
            &self.e,
            &self.f,
            &mut self.ws,
            &mut self.x0,
        );
        true
    }

    /// Step 3: the interval of s the free joints' limits allow; for each joint past a limit
    /// at s = 1, the s its limit allows (its criticality) and its bound, into `candidates`.
    fn scaling_interval(
        &mut self,
        limits: &[Option<TorqueLimit>],
        tau_kdc: &DVector<f64>,
    ) -> (f64, f64) {
        let (mut lo_s, mut hi_s) = (0.0f64, 1.0f64);
        self.candidates.clear();
        for (jf, &k) in self.free.iter().enumerate() {
            let Some(l) = limits[k] else { continue };
            let (t0, slope) = (tau_kdc[k] + self.x0[jf], self.x1[jf] - self.x0[jf]);
            let t1 = t0 + slope;
            // lower ≤ t0 + s·slope ≤ upper.
            let (a, b) = if slope > 0.0 {
                ((l.lower - t0) / slope, (l.upper - t0) / slope)
            } else if slope < 0.0 {
                ((l.upper - t0) / slope, (l.lower - t0) / slope)
            } else if t0 >= l.lower && t0 <= l.upper {
                (f64::NEG_INFINITY, f64::INFINITY)
            } else {
                (f64::INFINITY, f64::NEG_INFINITY)
            };
            lo_s = lo_s.max(a);
            hi_s = hi_s.min(b);
            let past = (t1 - l.upper).max(l.lower - t1);
            if past > 0.0 {
                // A joint no s in [0, 1] brings within its limits comes first, furthest
                // past first; then the others, the one allowing the smallest s first.
                let (class, key) = if a.max(0.0) > b.min(1.0) {
                    (0, -past)
                } else {
                    (1, b)
                };
                self.candidates.push((class, key, k, l.clamp(t1).0));
            }
        }
        (lo_s, hi_s)
    }

    /// Next, each joint past a limit joins S at the bound it crosses: the most critical
    /// first (the SNS choice; pushed last, so popped first), the others after it.
    fn push_children(&mut self, sat: u32, hat: &[f64; MAX_DOF]) {
        // Unstable sort: it never allocates.
        self.candidates
            .sort_unstable_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)).then(a.2.cmp(&b.2)));
        for &(_, _, k, bound) in self.candidates.iter().rev() {
            let mut child = *hat;
            child[k] = bound;
            self.stack.push((sat | 1 << k, child));
        }
    }
}

/// How the search over saturated sets ended.
enum Searched {
    /// A set held the task at s = 1: the allocation, its torque in `tau`.
    Held(Allocation),
    /// None did within the budget.
    Scaled(Scaled),
}

/// The best scaled set of a search that held no set at s = 1.
struct Scaled {
    /// Its largest feasible s, −1 when no set gave a feasible s.
    best_s: f64,
    /// Its saturated joints.
    best_sat: u32,
    /// Saturated sets visited.
    iterations: u32,
}

impl Allocator for Sns {
    fn allocate(
        &mut self,
        model: &RobotModel,
        data: &RobotData,
        tau_kdc: &DVector<f64>,
        tau: &mut DVector<f64>,
    ) -> Result<Allocation, DynamicsError> {
        let mut a = self.allocate_unmeasured(model, data, tau_kdc, tau)?;
        self.measure.measure(data, tau_kdc, tau, &mut a)?;
        Ok(a)
    }
}
