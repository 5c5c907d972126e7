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
pub fn solve<const D: usize>(
    solver: LinearSolver,
    apply: impl FnMut(&[[f64; D]], &mut [[f64; D]]) + Send,
    b: &[[f64; D]],
    x: &mut [[f64; D]],
    inv_diag: &[f64],
    tol: &[f64],
    max_it: u32,
) -> PcgOutcome {
    match solver {
        LinearSolver::Pcg => pcg(apply, b, x, inv_diag, tol, max_it),
        #[cfg(feature = "faer")]
        LinearSolver::FaerCg => faer_cg::faer_cg(apply, b, x, inv_diag, tol, max_it),
        // Refused at load by `linear_solver_checks`; a stage that did not check still gets a solve.
        #[cfg(not(feature = "faer"))]
        LinearSolver::FaerCg => pcg(apply, b, x, inv_diag, tol, max_it),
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

/// Solves `apply(x) = b` from the initial `x`, until every row's preconditioned residual |r_i| / A_ii is at
/// most `tol[i]` (in the unknown's units), or `max_it` iterations. `inv_diag[i]` = 1 / A_ii.
///
/// Besides the matrix application, an iteration makes three passes over the vectors: p . Ap; the update of
/// x and r fused with r . z and the convergence measure (z = r / A_ii is never stored); and p = z + beta p.
/// The unfused form made seven, and at 10^5-10^6 rows, where a vector no longer fits in cache, the passes
/// cost about as much as the matrix application.
pub fn pcg<const D: usize>(
    mut apply: impl FnMut(&[[f64; D]], &mut [[f64; D]]),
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
    // (r . z per component, max_i |r_i| / A_ii / tol_i) of the current residual.
    let measure = |acc: ([f64; D], f64), i: usize, r: &[f64; D]| {
        let (mut rz, mut e) = acc;
        let mut m = 0.0f64;
        for c in 0..D {
            rz[c] += r[c] * (r[c] * inv_diag[i]);
            m = m.max(r[c].abs());
        }
        e = e.max(m * inv_diag[i] / tol[i]);
        (rz, e)
    };
    let combine = |a: ([f64; D], f64), b: ([f64; D], f64)| (std::array::from_fn(|c| a.0[c] + b.0[c]), a.1.max(b.1));
    let (mut rz, mut e) = map_reduce(n, || ([0.0; D], 0.0f64), |acc, i| measure(acc, i, &r[i]), combine);
    let mut p: Vec<[f64; D]> = (0..n).into_par_iter().map(|i| r[i].map(|v| v * inv_diag[i])).collect();
    let mut ap = vec![[0.0; D]; n];
    let mut it = 0;
    while e > 1.0 && it < max_it {
        apply(&p, &mut ap);
        let pap = dots(&p, &ap);
        // A component that has converged exactly (rz = 0) takes no step.
        let alpha: [f64; D] = std::array::from_fn(|c| if pap[c] > 0.0 { rz[c] / pap[c] } else { 0.0 });
        let (rz_new, e_new) = crate::reduce::update_chunks2(
            x,
            &mut r,
            ([0.0; D], 0.0f64),
            |first, xs, rs| {
                let mut acc = ([0.0; D], 0.0f64);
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
    }
    PcgOutcome { iterations: it, error: e, ..Default::default() }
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
        let out = pcg(apply, &b, &mut x, &inv, &vec![1e-12; n], 1000);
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
