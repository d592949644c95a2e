//! The quadratic program over the torque: the optimality reference.
//!
//! With δ = τ − τ_kdc:
//!
//!   min  |Nᵀ M⁻¹ δ|² + ε |δ|²
//!   s.t. J M⁻¹ δ = 0,   τ_min − τ_kdc ≤ δ ≤ τ_max − τ_kdc (limited joints)
//!
//! The first term is the null-space degradation, the second a small regularisation of the
//! torque change (ε = 10⁻¹⁰ × the mean diagonal of M⁻¹NNᵀM⁻¹). On the constraint's subspace,
//! δ = M N y, the first term is |y|², so the problem is strictly convex without ε; ε only
//! keeps the solver's steps well defined. The objective is divided by that mean diagonal, so
//! that its scale does not depend on the arm's inertia.
//!
//! When the identity cannot be met within the limits (the solver reports the program
//! infeasible), the task comes first, as SNS and the reconstruction put it: a first program
//! finds the task acceleration closest to the commanded one within the limits,
//! min |J M⁻¹ δ|² + ε |δ|² over the same bounds, and the program above is then solved with
//! J M⁻¹ δ equal to what that first one reached. Lexicographic, not weighted: no weight
//! trades task acceleration for null motion.
//!
//! Solved by clarabel's interior-point method (tolerances 10⁻¹⁰; a result is accepted when
//! the solver says solved, or stops early (almost solved, insufficient progress) with its
//! primal and dual residuals within 10⁻⁸). τ_kdc within
//! the limits is returned as it is, without a solve. A torque within 10⁻⁷ (relative) of a
//! bound is put on it (the interior point stops a hair inside an active bound), and the
//! result is clamped to the limits. Unlike the other allocators this one
//! allocates per cycle (the solver's setup).

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};
use cosim_common::physics::dynamics::{DynamicsError, RobotData};
use cosim_common::physics::model::RobotModel;
use nalgebra::{DMatrix, DVector};

use super::{inverse_inertia, Allocation, Allocator, Measure};

/// Relative distance to a bound within which the solver's torque is put on the bound.
pub const ON_BOUND: f64 = 1e-7;
/// Torque-change regularisation, relative to the null term's scale.
pub const REGULARISATION: f64 = 1e-10;

/// One QP as clarabel takes it: min ½ xᵀ P x + qᵀ x s.t. A x + s = b, s ∈ cones (the zero
/// cone for the m task rows, then the non-negative cone for the bounds).
#[derive(Debug, Clone)]
pub struct QpProblem {
    /// The Hessian, dense, n × n.
    pub p: DMatrix<f64>,
    /// The constraint matrix, dense.
    pub a: DMatrix<f64>,
    /// The right-hand side.
    pub b: Vec<f64>,
    /// Rows of the zero cone (the first ones).
    pub equalities: usize,
}

/// A solved [`QpProblem`].
#[derive(Debug, Clone)]
pub struct QpSolution {
    /// x = δ.
    pub x: Vec<f64>,
    /// The constraints' multipliers.
    pub z: Vec<f64>,
    /// The constraints' slacks.
    pub s: Vec<f64>,
    /// Interior-point iterations.
    pub iterations: u32,
}

/// The QP allocator (see the module documentation).
#[derive(Debug, Clone)]
pub struct Qp {
    chol: DMatrix<f64>,
    m_inv: DMatrix<f64>,
    col: DVector<f64>,
    measure: Measure,
}

impl Qp {
    /// Buffers for `model`.
    pub fn new(model: &RobotModel) -> Self {
        let n = model.dof();
        Self {
            chol: DMatrix::zeros(n, n),
            m_inv: DMatrix::zeros(n, n),
            col: DVector::zeros(n),
            measure: Measure::new(model),
        }
    }

    /// The program at the state in `data` for the nominal `tau_kdc`: the least null
    /// degradation with J M⁻¹ δ = `task` (zero: the task identity) or, with `task` `None`,
    /// the first stage for an infeasible identity: the least task-acceleration change.
    pub fn problem(
        &mut self,
        model: &RobotModel,
        data: &RobotData,
        tau_kdc: &DVector<f64>,
        task: Option<&[f64]>,
    ) -> Result<QpProblem, DynamicsError> {
        let (n, m) = (model.dof(), model.task_dim());
        inverse_inertia(data, &mut self.chol, &mut self.col, &mut self.m_inv)?;
        let jm = &data.jac * &self.m_inv;
        let objective = match task {
            Some(_) => {
                let nm = data.null.transpose() * &self.m_inv;
                nm.transpose() * &nm
            }
            None => jm.transpose() * &jm,
        };
        let scale = (objective.trace() / n as f64).max(f64::MIN_POSITIVE);
        let mut p = DMatrix::zeros(n, n);
        for i in 0..n {
            for j in 0..n {
                p[(i, j)] = 2.0 * objective[(i, j)] / scale;
            }
            p[(i, i)] += 2.0 * REGULARISATION;
        }
        let limited: Vec<(usize, f64, f64)> = model
            .torque_limits()
            .iter()
            .enumerate()
            .filter_map(|(k, l)| l.map(|l| (k, l.lower, l.upper)))
            .collect();
        let equalities = if task.is_some() { m } else { 0 };
        let rows = equalities + 2 * limited.len();
        let mut a = DMatrix::zeros(rows, n);
        let mut b = vec![0.0; rows];
        if let Some(task) = task {
            for i in 0..m {
                for k in 0..n {
                    a[(i, k)] = jm[(i, k)];
                }
                b[i] = task[i];
            }
        }
        for (j, &(k, lo, hi)) in limited.iter().enumerate() {
            let row = equalities + 2 * j;
            a[(row, k)] = 1.0;
            b[row] = hi - tau_kdc[k];
            a[(row + 1, k)] = -1.0;
            b[row + 1] = tau_kdc[k] - lo;
        }
        Ok(QpProblem {
            p,
            a,
            b,
            equalities,
        })
    }

    /// J M⁻¹ δ at the state of the last [`Qp::problem`] (its M⁻¹) and `data`'s J.
    fn task_change(&self, data: &RobotData, delta: &[f64]) -> Vec<f64> {
        let d = DVector::from_column_slice(delta);
        (&data.jac * (&self.m_inv * d)).iter().copied().collect()
    }
}

/// A dense matrix as CSC, keeping the upper triangle only when `upper`.
fn csc(a: &DMatrix<f64>, upper: bool) -> CscMatrix<f64> {
    let (rows, cols) = a.shape();
    let (mut colptr, mut rowval, mut nzval) = (vec![0], Vec::new(), Vec::new());
    for j in 0..cols {
        for i in 0..rows {
            if (!upper || i <= j) && a[(i, j)] != 0.0 {
                rowval.push(i);
                nzval.push(a[(i, j)]);
            }
        }
        colptr.push(rowval.len());
    }
    CscMatrix::new(rows, cols, colptr, rowval, nzval)
}

/// Solves `problem` with clarabel; `None` when the solver does not reach its tolerance.
pub fn solve(problem: &QpProblem) -> Option<QpSolution> {
    let n = problem.p.nrows();
    let p = csc(&problem.p, true);
    let a = csc(&problem.a, false);
    let q = vec![0.0; n];
    let mut cones = Vec::new();
    if problem.equalities > 0 {
        cones.push(SupportedConeT::ZeroConeT(problem.equalities));
    }
    let bounds = problem.b.len() - problem.equalities;
    if bounds > 0 {
        cones.push(SupportedConeT::NonnegativeConeT(bounds));
    }
    let settings = DefaultSettingsBuilder::default()
        .verbose(false)
        .tol_gap_abs(1e-10)
        .tol_gap_rel(1e-10)
        .tol_feas(1e-10)
        .tol_ktratio(1e-8)
        .max_iter(100)
        .build()
        .ok()?;
    let mut solver = DefaultSolver::new(&p, &q, &a, &problem.b, &cones, settings).ok()?;
    solver.solve();
    let sol = &solver.solution;
    let x = DVector::from_column_slice(&sol.x);
    let b = DVector::from_column_slice(&problem.b);
    let primal = (&problem.a * &x + DVector::from_column_slice(&sol.s) - &b).amax();
    let accepted = match sol.status {
        SolverStatus::Solved => true,
        // Stopped early: accepted only when the solver's own residuals say it is there.
        SolverStatus::AlmostSolved | SolverStatus::InsufficientProgress => {
            primal <= 1e-8 * (1.0 + b.amax()) && sol.r_prim <= 1e-8 && sol.r_dual <= 1e-8
        }
        _ => false,
    };
    accepted.then(|| QpSolution {
        x: sol.x.clone(),
        z: sol.z.clone(),
        s: sol.s.clone(),
        iterations: sol.iterations,
    })
}

impl Qp {
    /// The allocated torque and what the method did, the residuals not yet measured.
    fn allocate_unmeasured(
        &mut self,
        model: &RobotModel,
        data: &RobotData,
        tau_kdc: &DVector<f64>,
        tau: &mut DVector<f64>,
    ) -> Result<Allocation, DynamicsError> {
        tau.copy_from(tau_kdc);
        if model.limit_violations(tau_kdc.as_slice()) == 0 {
            return Ok(Allocation {
                saturated: model.at_limit(tau.as_slice()),
                ..Allocation::untouched()
            });
        }
        let n = model.dof();
        // The identity as a constraint; where it cannot be met, the task first.
        let mut held = true;
        let zero = vec![0.0; model.task_dim()];
        let mut sol = solve(&self.problem(model, data, tau_kdc, Some(&zero))?);
        if sol.is_none() {
            held = false;
            sol = solve(&self.problem(model, data, tau_kdc, None)?).map(|first| {
                let reached = self.task_change(data, &first.x[..n]);
                self.problem(model, data, tau_kdc, Some(&reached))
                    .ok()
                    .and_then(|p| solve(&p))
                    .unwrap_or(first)
            });
        }
        let Some(sol) = sol else {
            // No solution to tolerance: the clamped nominal torque, said to lose the task (the
            // QP does not scale the task; what is lost shows in the residual).
            model.clamp_torque_mut(tau.as_mut_slice());
            return Ok(Allocation {
                saturated: model.at_limit(tau.as_slice()),
                iterations: 0,
                task_scale: 1.0,
                task_held: false,
                task_residual: 0.0,
                null_degradation: 0.0,
            });
        };
        let limits = model.torque_limits();
        for k in 0..n {
            tau[k] += sol.x[k];
            // The interior point ends a hair inside an active bound: put it on the bound, so
            // that the joint counts as saturated.
            if let Some(l) = limits[k] {
                for bound in [l.lower, l.upper] {
                    if (tau[k] - bound).abs() <= ON_BOUND * bound.abs().max(1.0) {
                        tau[k] = bound;
                    }
                }
            }
        }
        if tau.iter().any(|x| !x.is_finite()) {
            // Never hand NaN on: the clamped nominal torque.
            tau.copy_from(tau_kdc);
            held = false;
        }
        model.clamp_torque_mut(tau.as_mut_slice());
        Ok(Allocation {
            saturated: model.at_limit(tau.as_slice()),
            iterations: sol.iterations,
            // The QP does not scale the task.
            task_scale: 1.0,
            task_held: held,
            task_residual: 0.0,
            null_degradation: 0.0,
        })
    }
}

impl Allocator for Qp {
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
