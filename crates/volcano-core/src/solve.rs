//! Matrix-free Jacobi-preconditioned conjugate gradients for the symmetric positive definite systems of the
//! implicit stages (heat conduction, viscosity): D independent right-hand sides that share one matrix (D = 1
//! for a temperature, 3 for a velocity) iterate in lockstep, so each matrix application is one pass over the
//! neighbour lists. Vectors are f64; every dot product is a deterministic reduction ([`crate::reduce`]), so
//! the result does not depend on the thread count.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::reduce::map_reduce;
use crate::stage::ParamProblem;

/// Time integration of a diffusion-like term (heat conduction, viscosity): `method = "explicit"` (forward
/// Euler, with its stability limit checked), `"implicit"` (backward Euler, solved by [`pcg`]) or `"auto"`:
/// forward Euler in every step whose dt is within that step's explicit limit (the bound under which the update
/// is a convex combination of the old values: stable and free of overshoot), backward Euler in the others (heat
/// first splits a step of up to four limits into explicit substeps). Both are first order in dt; the explicit
/// step is one pass over the pairs where the implicit one builds and solves a system (at 108k lava particles
/// heat cost 8.5 against about 50 ms a step), and the choice depends only on the step's own state, so runs stay
/// deterministic and restarts bit for bit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Integration {
    #[default]
    Explicit,
    Implicit,
    Auto,
}

impl Integration {
    /// Whether a step may solve the implicit system (implicit, or auto over the explicit limit).
    pub fn may_solve(self) -> bool {
        self != Integration::Explicit
    }

    /// With `auto`, the step's report says which integration it took (`implicit` = 1 when it solved the
    /// system); the other methods' reports are left as they are.
    pub fn report_choice(self, report: crate::StageReport, implicit: bool) -> crate::StageReport {
        match self {
            Integration::Auto => report.counter("implicit", if implicit { 1.0 } else { 0.0 }),
            _ => report,
        }
    }
}

/// The settings of an implicit solve: a positive tolerance (under `tol_key`), at least one iteration.
pub fn implicit_checks(tol_key: &'static str, tolerance: f32, max_iterations: u32) -> Vec<ParamProblem> {
    let mut p = Vec::new();
    if !(tolerance.is_finite() && tolerance > 0.0) {
        p.push(ParamProblem { key: tol_key, value: tolerance.to_string(), message: "must be > 0".into() });
    }
    if max_iterations == 0 {
        p.push(ParamProblem { key: "max_iterations", value: "0".into(), message: "must be >= 1".into() });
    }
    p
}

/// Which conjugate gradients solve an implicit stage's system (`linear_solver`): Volcano's own [`pcg`] or,
/// in a build with the `faer` feature, faer's matrix-free (block) conjugate gradient with the same operator,
/// start, Jacobi preconditioner and row test, kept as the measuring instrument beside it. Measured on the
/// cooled lava block's viscosity (the README's "faer's conjugate gradient against the own"): at the row test both
/// take the same iterations, faer's cost 1.7x more each, and its own stopping test (a 2-norm, which has to fall
/// under min_i tol_i A_ii to guarantee the row test) takes 2.3x more of them; the own solver is the default.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LinearSolver {
    #[default]
    Pcg,
    FaerCg,
}

/// `linear_solver = "faer_cg"` in a build without the `faer` feature is refused at load.
pub fn linear_solver_checks(solver: LinearSolver) -> Vec<ParamProblem> {
    if solver == LinearSolver::FaerCg && !cfg!(feature = "faer") {
        return vec![ParamProblem {
            key: "linear_solver",
            value: "faer_cg".into(),
            message: "this build has no faer: build with `cargo build --release --features faer`, or take \"pcg\""
                .into(),
        }];
    }
    Vec::new()
}

/// [`pcg`] or faer's conjugate gradient (see [`LinearSolver`]) on the same system, start, preconditioner and
/// row test.
/// With `rows`, the own solver finishes locally (see [`pcg`]); faer's ignores them.
#[allow(clippy::too_many_arguments)]
pub fn solve<const D: usize, R: OffDiagonal>(
    solver: LinearSolver,
    apply: impl FnMut(&[[f64; D]], &mut [[f64; D]]) + Send,
    rows: Option<&R>,
    b: &[[f64; D]],
    x: &mut [[f64; D]],
    inv_diag: &[f64],
    tol: &[f64],
    max_it: u32,
) -> PcgOutcome {
    match solver {
        LinearSolver::Pcg => pcg(apply, rows, b, x, inv_diag, tol, max_it),
        #[cfg(feature = "faer")]
        LinearSolver::FaerCg => faer_cg::faer_cg(apply, b, x, inv_diag, tol, max_it),
        // Refused at load by `linear_solver_checks`; a stage that did not check still gets a solve.
        #[cfg(not(feature = "faer"))]
        LinearSolver::FaerCg => pcg(apply, rows, b, x, inv_diag, tol, max_it),
    }
}

#[cfg(feature = "faer")]
mod faer_cg;

/// How a solve ended.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct PcgOutcome {
    pub iterations: u32,
    /// max over rows and components of |r| / A_ii / tol_i at the end: <= 1 means converged.
    pub error: f64,
    /// faer only: the first iteration after which the row test held (faer stops on its own 2-norm test later).
    pub row_test_iterations: Option<u32>,
    /// faer only: seconds spent copying between faer's column-major matrices and the stage's rows.
    pub layout_copy_s: Option<f64>,
    /// With the local finish: the rows it relaxed.
    pub local_relaxations: Option<usize>,
}

impl PcgOutcome {
    pub fn converged(&self) -> bool {
        self.error <= 1.0
    }

    /// The solve's iterations and final error into the stage's `report`, or, when it did not converge, the
    /// step's instability error naming the solver (`heat`, `viscosity`) and its tolerance key.
    pub fn into_report(
        self,
        mut report: crate::StageReport,
        solver: &str,
        tol_key: &str,
    ) -> Result<crate::StageReport, crate::StageError> {
        if !self.converged() {
            return Err(crate::StageError::Unstable {
                quantity: format!("{solver} solver correction (in units of {tol_key})"),
                value: self.error,
                reason: format!("conjugate gradients did not converge in {} iterations", self.iterations),
            });
        }
        report.iterations = Some(self.iterations);
        report.residual = Some(self.error);
        if let Some(k) = self.row_test_iterations {
            report = report.counter("row_test_iterations", f64::from(k));
        }
        if let Some(k) = self.local_relaxations {
            report = report.counter("local_relaxations", k as f64);
        }
        if let Some(s) = self.layout_copy_s {
            report = report.counter("layout_copy_s", s);
        }
        Ok(report)
    }
}

fn dots<const D: usize>(a: &[[f64; D]], b: &[[f64; D]]) -> [f64; D] {
    map_reduce(
        a.len(),
        || [0.0; D],
        |mut acc, i| {
            for c in 0..D {
                acc[c] += a[i][c] * b[i][c];
            }
            acc
        },
        |x, y| std::array::from_fn(|c| x[c] + y[c]),
    )
}

/// The off-diagonal entries of a system's rows, for [`pcg`]'s local finish: `row(i, f)` calls
/// `f(j, a_ij)` for every j != i with a_ij != 0 (a symmetric matrix: row i's entries are column i's).
pub trait OffDiagonal: Sync {
    fn row(&self, i: usize, f: impl FnMut(usize, f64));
}

/// No rows: [`pcg`] without the local finish.
#[derive(Debug)]
pub struct NoRows;

impl OffDiagonal for NoRows {
    fn row(&self, _i: usize, _f: impl FnMut(usize, f64)) {}
}

/// The share of the rows under which [`pcg`] leaves the global iteration for the local finish.
/// Measured on the cooled lava block's viscosity (108k lava, 20 steps from 1.5 s; 17-18 iterations a step
/// without): at 1/256 13 iterations and 100-740 relaxations a step, at 1/128 12-13, at 1/64 12 iterations and
/// 1-4k relaxations, at 1/16 11 and 8-24k, at 1/4 8-9 and 80-107k (three steps over the budget, back to 15-17
/// global iterations). The relaxations are sequential, so the share stays where they cost a fraction of one
/// parallel iteration.
pub const FINISH_ROWS_SHARE: f64 = 1.0 / 64.0;

/// Solves `apply(x) = b` from the initial `x`, until every row's preconditioned residual |r_i| / A_ii is at
/// most `tol[i]` (in the unknown's units), or `max_it` iterations. `inv_diag[i]` = 1 / A_ii.
///
/// Besides the matrix application, an iteration makes three passes over the vectors: p . Ap; the update of
/// x and r fused with r . z and the convergence measure (z = r / A_ii is never stored); and p = z + beta p.
/// The unfused form made seven, and at 10^5-10^6 rows, where a vector no longer fits in cache, the passes
/// cost about as much as the matrix application.
///
/// With `rows` (the system's off-diagonal entries; `None::<&NoRows>` for none) it finishes locally. The last
/// iterations of a global conjugate gradient serve a handful of rows (the cooled lava block's viscosity at 108k
/// particles: after 13 of 17-18 iterations 120-370 of 74k rows were over the tolerance, after 15 under 15), yet
/// each is a pass over every pair. The stopping test is the same row test, so the answer meets the same
/// tolerance (its rows end nearer to it: a finished solve's largest row error is just under 1, a global one's
/// 0.6-0.97). At the paper's counts (the eruption at 2.7 s, 578k lava) the warm-started viscosity took 3.35
/// instead of 19.6 iterations a step, with 13-37k relaxations.
///
/// Once at most [`FINISH_ROWS_SHARE`] of the rows fail the row test, those rows are relaxed one at a time
/// (Gauss-Seidel in the order of a work list, each relaxation zeroing its row's residual and moving its
/// neighbours' by a_ji dx_i; a neighbour pushed over its tolerance joins the list) until every
/// row passes. Gauss-Seidel lowers the error's energy norm at every relaxation of a symmetric positive
/// definite system; should the list outgrow `n` relaxations, the global iteration resumes from where it is
/// (restarted conjugate gradients). Sequential in a fixed order: the same result for any thread count.
#[allow(clippy::too_many_arguments)]
pub fn pcg<const D: usize, R: OffDiagonal>(
    mut apply: impl FnMut(&[[f64; D]], &mut [[f64; D]]),
    rows: Option<&R>,
    b: &[[f64; D]],
    x: &mut [[f64; D]],
    inv_diag: &[f64],
    tol: &[f64],
    max_it: u32,
) -> PcgOutcome {
    let n = b.len();
    let mut r = vec![[0.0; D]; n];
    apply(x, &mut r);
    r.par_iter_mut().zip(b).for_each(|(r, b)| *r = std::array::from_fn(|c| b[c] - r[c]));
    // Row i's error: max_c |r_ic| / A_ii / tol_i (<= 1 passes the row test).
    let row_error = |i: usize, r: &[f64; D]| r.iter().fold(0.0f64, |m, v| m.max(v.abs())) * inv_diag[i] / tol[i];
    // (r . z per component, max_i of the row errors, rows failing the test) of the current residual.
    type Acc<const D: usize> = ([f64; D], f64, usize);
    let measure = |acc: Acc<D>, i: usize, r: &[f64; D]| {
        let (mut rz, e, failing) = acc;
        for c in 0..D {
            rz[c] += r[c] * (r[c] * inv_diag[i]);
        }
        let ei = row_error(i, r);
        (rz, e.max(ei), failing + usize::from(ei > 1.0))
    };
    let combine = |a: Acc<D>, b: Acc<D>| (std::array::from_fn(|c| a.0[c] + b.0[c]), a.1.max(b.1), a.2 + b.2);
    let restart = |r: &[[f64; D]]| {
        let (rz, e, failing) = map_reduce(n, || ([0.0; D], 0.0f64, 0), |acc, i| measure(acc, i, &r[i]), combine);
        let p: Vec<[f64; D]> = (0..n).into_par_iter().map(|i| r[i].map(|v| v * inv_diag[i])).collect();
        (rz, e, failing, p)
    };
    let (mut rz, mut e, mut failing, mut p) = restart(&r);
    let mut ap = vec![[0.0; D]; n];
    let mut it = 0;
    // Rows failing the test under which the local finish takes over (with rows).
    let finish_under = ((n as f64 * FINISH_ROWS_SHARE) as usize).max(1);
    let (mut local, mut may_finish) = (0usize, rows.is_some());
    while e > 1.0 && it < max_it {
        if let Some(rows) = rows
            && may_finish
            && failing <= finish_under
        {
            let (relaxed, done) = finish_locally(rows, x, &mut r, inv_diag, &row_error, n);
            local += relaxed;
            (rz, e, _, p) = restart(&r);
            if done && e <= 1.0 {
                break;
            }
            // Over its budget: the global iteration goes on from here, without another local finish.
            may_finish = false;
        }
        apply(&p, &mut ap);
        let pap = dots(&p, &ap);
        // A component that has converged exactly (rz = 0) takes no step.
        let alpha: [f64; D] = std::array::from_fn(|c| if pap[c] > 0.0 { rz[c] / pap[c] } else { 0.0 });
        let (rz_new, e_new, failing_new) = crate::reduce::update_chunks2(
            x,
            &mut r,
            ([0.0; D], 0.0f64, 0),
            |first, xs, rs| {
                let mut acc = ([0.0; D], 0.0f64, 0);
                for (k, (x, r)) in xs.iter_mut().zip(rs.iter_mut()).enumerate() {
                    let i = first + k;
                    for c in 0..D {
                        x[c] += alpha[c] * p[i][c];
                        r[c] -= alpha[c] * ap[i][c];
                    }
                    acc = measure(acc, i, r);
                }
                acc
            },
            combine,
        );
        let beta: [f64; D] = std::array::from_fn(|c| if rz[c] > 0.0 { rz_new[c] / rz[c] } else { 0.0 });
        rz = rz_new;
        p.par_iter_mut().zip(&r).zip(inv_diag).for_each(|((p, r), &inv)| {
            for c in 0..D {
                p[c] = r[c] * inv + beta[c] * p[c];
            }
        });
        it += 1;
        e = e_new;
        failing = failing_new;
    }
    PcgOutcome { iterations: it, error: e, local_relaxations: rows.is_some().then_some(local), ..Default::default() }
}

/// Gauss-Seidel relaxations of the failing rows of residual `r` (see [`pcg`]), at most `budget`:
/// (relaxations made, whether every row passes).
fn finish_locally<const D: usize, R: OffDiagonal>(
    rows: &R,
    x: &mut [[f64; D]],
    r: &mut [[f64; D]],
    inv_diag: &[f64],
    row_error: &(impl Fn(usize, &[f64; D]) -> f64 + Sync),
    budget: usize,
) -> (usize, bool) {
    let n = r.len();
    let r_ro: &[[f64; D]] = r;
    let mut queue: std::collections::VecDeque<usize> =
        (0..n).into_par_iter().filter(|&i| row_error(i, &r_ro[i]) > 1.0).collect::<Vec<_>>().into();
    let mut queued = vec![false; n];
    for &i in &queue {
        queued[i] = true;
    }
    let mut relaxed = 0usize;
    while let Some(i) = queue.pop_front() {
        queued[i] = false;
        if row_error(i, &r[i]) <= 1.0 {
            continue;
        }
        if relaxed >= budget {
            return (relaxed, false);
        }
        // x_i += r_i / a_ii zeroes row i's residual; row j's moves by -a_ji dx_i.
        let dx = r[i].map(|v| v * inv_diag[i]);
        for c in 0..D {
            x[i][c] += dx[c];
        }
        r[i] = [0.0; D];
        rows.row(i, |j, a| {
            for c in 0..D {
                r[j][c] -= a * dx[c];
            }
            if !queued[j] && row_error(j, &r[j]) > 1.0 {
                queued[j] = true;
                queue.push_back(j);
            }
        });
        relaxed += 1;
    }
    (relaxed, true)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The test system: a 1D Laplacian (coupling `C`) plus a diagonal `D` on `N` rows, the shape of a
    /// backward-Euler diffusion step, with two right-hand sides; its application, right-hand sides and diagonal.
    pub(crate) const N: usize = 200;
    pub(crate) const D: f64 = 1.5;
    pub(crate) const C: f64 = 1.0;

    pub(crate) fn diffusion_apply(x: &[[f64; 2]], out: &mut [[f64; 2]]) {
        let n = x.len();
        for i in 0..n {
            for k in 0..2 {
                let left = if i > 0 { x[i - 1][k] } else { 0.0 };
                let right = if i + 1 < n { x[i + 1][k] } else { 0.0 };
                let deg = f64::from(u8::from(i > 0) + u8::from(i + 1 < n));
                out[i][k] = (D + C * deg) * x[i][k] - C * (left + right);
            }
        }
    }

    pub(crate) fn diffusion_system() -> (Vec<[f64; 2]>, Vec<f64>) {
        let b = (0..N).map(|i| [(i as f64 * 0.1).sin(), if i == 50 { 1.0 } else { 0.0 }]).collect();
        let diag = (0..N).map(|i| D + C * f64::from(u8::from(i > 0) + u8::from(i + 1 < N))).collect();
        (b, diag)
    }

    /// The system above against a direct solve (Thomas algorithm), two right-hand sides at once.
    #[test]
    fn solves_a_diffusion_system_like_a_direct_solver() {
        let (n, c) = (N, C);
        let apply = diffusion_apply;
        let (b, diag) = diffusion_system();
        let inv: Vec<f64> = diag.iter().map(|v| 1.0 / v).collect();
        let mut x = vec![[0.0; 2]; n];
        let out = pcg(apply, None::<&NoRows>, &b, &mut x, &inv, &vec![1e-12; n], 1000);
        assert!(out.converged(), "{out:?}");
        for k in 0..2 {
            // Thomas algorithm on the same tridiagonal system.
            let (mut cp, mut dp) = (vec![0.0; n], vec![0.0; n]);
            for i in 0..n {
                let m = diag[i] - if i > 0 { -c * cp[i - 1] } else { 0.0 };
                cp[i] = -c / m;
                dp[i] = (b[i][k] - if i > 0 { -c * dp[i - 1] } else { 0.0 }) / m;
            }
            let mut y = vec![0.0; n];
            for i in (0..n).rev() {
                y[i] = dp[i] - if i + 1 < n { cp[i] * y[i + 1] } else { 0.0 };
            }
            for i in 0..n {
                assert!((x[i][k] - y[i]).abs() < 1e-10, "row {i} component {k}: {} vs {}", x[i][k], y[i]);
            }
        }
    }

    /// The 1D diffusion system's off-diagonal entries, -C to each neighbour.
    struct Chain(usize);

    impl OffDiagonal for Chain {
        fn row(&self, i: usize, mut f: impl FnMut(usize, f64)) {
            if i > 0 {
                f(i - 1, -C);
            }
            if i + 1 < self.0 {
                f(i + 1, -C);
            }
        }
    }

    /// The local finish stops on the same row test as the global iteration, and meets it on the true residual
    /// b - A x (recomputed here, not the solver's updated one), in fewer global iterations. A sharp source on a
    /// long chain leaves a few rows around it failing long after the rest pass.
    #[test]
    fn the_local_finish_meets_the_row_test_in_fewer_iterations() {
        let n = 8192;
        let b: Vec<[f64; 2]> =
            (0..n).map(|i| [(i as f64 * 0.01).sin() + if i % 1000 == 7 { 40.0 } else { 0.0 }, 1.0]).collect();
        let inv: Vec<f64> = (0..n).map(|i| 1.0 / (D + C * f64::from(u8::from(i > 0) + u8::from(i + 1 < n)))).collect();
        let tol = vec![1e-9; n];
        let (mut x_global, mut x_local) = (vec![[0.0; 2]; n], vec![[0.0; 2]; n]);
        let global = pcg(diffusion_apply, None::<&NoRows>, &b, &mut x_global, &inv, &tol, 1000);
        let local = pcg(diffusion_apply, Some(&Chain(n)), &b, &mut x_local, &inv, &tol, 1000);
        assert!(global.converged() && local.converged(), "{global:?} {local:?}");
        let relaxed = local.local_relaxations.expect("finished locally");
        assert!(relaxed > 0 && local.iterations < global.iterations, "{global:?} {local:?}");
        let mut ax = vec![[0.0; 2]; n];
        diffusion_apply(&x_local, &mut ax);
        for i in 0..n {
            for k in 0..2 {
                let e = (b[i][k] - ax[i][k]).abs() * inv[i] / tol[i];
                // The updated residual drifts from the true one by rounding only.
                assert!(e <= 1.0 + 1e-3, "row {i} component {k}: {e} of the tolerance");
            }
        }
        eprintln!(
            "global {} iterations; local finish {} iterations and {relaxed} relaxations",
            global.iterations, local.iterations
        );
    }

    /// Over its budget the local finish hands back (the global iteration goes on from its partial result),
    /// having relaxed only the rows the budget allowed, each to a zero residual.
    #[test]
    fn the_local_finish_stops_at_its_budget() {
        let n = 64;
        let inv: Vec<f64> = (0..n).map(|i| 1.0 / (D + C * f64::from(u8::from(i > 0) + u8::from(i + 1 < n)))).collect();
        let mut r: Vec<[f64; 1]> = (0..n).map(|i| [if i % 8 == 0 { 1.0 } else { 0.0 }]).collect();
        let mut x = vec![[0.0; 1]; n];
        let row_error = |i: usize, r: &[f64; 1]| r[0].abs() * inv[i] / 1e-6;
        let (relaxed, done) = finish_locally(&Chain(n), &mut x, &mut r, &inv, &row_error, 3);
        assert_eq!((relaxed, done), (3, false));
        assert_eq!(x.iter().filter(|v| v[0] != 0.0).count(), 3, "three rows moved");
        let (relaxed, done) = finish_locally(&Chain(n), &mut x, &mut r, &inv, &row_error, 10_000);
        assert!(done && relaxed > 5, "{relaxed}");
        assert!((0..n).all(|i| row_error(i, &r[i]) <= 1.0));
    }

    /// A converged solve reports its iterations and error; one that did not stops the step as unstable,
    /// naming the solver and its tolerance key.
    #[test]
    fn an_unconverged_solve_is_an_instability_naming_the_solver() {
        let done = PcgOutcome { iterations: 7, error: 0.4, ..Default::default() }.into_report(
            crate::StageReport::default(),
            "heat",
            "tolerance_k",
        );
        let done = done.expect("converged");
        assert_eq!((done.iterations, done.residual), (Some(7), Some(0.4)));
        let failed = PcgOutcome { iterations: 500, error: 3.0, ..Default::default() }.into_report(
            crate::StageReport::default(),
            "viscosity",
            "tolerance_m_s",
        );
        match failed {
            Err(crate::StageError::Unstable { quantity, value, reason }) => {
                assert_eq!(quantity, "viscosity solver correction (in units of tolerance_m_s)");
                assert_eq!(value, 3.0);
                assert!(reason.contains("500 iterations"), "{reason}");
            }
            other => panic!("not an instability: {other:?}"),
        }
    }
}
