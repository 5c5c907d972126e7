//! faer's matrix-free conjugate gradient on an implicit stage's system (`linear_solver = "faer_cg"`, with the
//! `faer` feature): the measuring instrument beside [`super::pcg`].
//!
//! The same operator (the stage's closure, behind faer's `LinOp`), the same start and the same Jacobi
//! preconditioner. faer's CG treats the D right-hand sides as one block (block CG: the D components share one
//! Krylov space, with a D x D Cholesky a step), and stops when the Frobenius norm of the residual is under an
//! absolute threshold. The stage's test is per row, |r_i| / A_ii <= tol_i; the 2-norm threshold that guarantees
//! it is min_i tol_i A_ii (each |r_i| is at most the norm), so that is the threshold given. The preconditioner
//! sees every iteration's residual, so it also records the first iteration after which the row test held
//! (`row_test_iterations`): what faer would take with the stage's own test. The row test is checked again on
//! the result (one more operator application), so a wrong answer cannot pass as converged.

use std::fmt;
use std::sync::Mutex;
use std::time::Instant;

use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::matrix_free::conjugate_gradient::{CgParams, conjugate_gradient, conjugate_gradient_scratch};
use faer::matrix_free::{InitialGuessStatus, LinOp, Precond};
use faer::{Mat, MatMut, MatRef, Par};
use rayon::prelude::*;

use super::PcgOutcome;
use crate::reduce::map_reduce;

/// The stage's operator, its input and output rows of D components, and the seconds spent copying.
type OpState<F, const D: usize> = (F, Vec<[f64; D]>, Vec<[f64; D]>, f64);

/// The stage's operator on rows of D components behind faer's `LinOp`.
struct Op<F, const D: usize> {
    state: Mutex<OpState<F, D>>,
    n: usize,
}

impl<F, const D: usize> fmt::Debug for Op<F, D> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Op {{ n: {}, d: {D} }}", self.n)
    }
}

fn col<'a>(m: MatRef<'a, f64>, c: usize) -> &'a [f64] {
    m.col(c).try_as_col_major().map(|c| c.as_slice()).unwrap_or(&[])
}

impl<F: FnMut(&[[f64; D]], &mut [[f64; D]]) + Send, const D: usize> Op<F, D> {
    fn run(&self, mut out: MatMut<'_, f64>, rhs: MatRef<'_, f64>) {
        let mut guard = self.state.lock().unwrap_or_else(|e| e.into_inner());
        let (f, x, y, copy_s) = &mut *guard;
        let t = Instant::now();
        let cols: [&[f64]; D] = std::array::from_fn(|c| col(rhs, c));
        x.par_iter_mut().enumerate().for_each(|(i, v)| *v = std::array::from_fn(|c| cols[c][i]));
        *copy_s += t.elapsed().as_secs_f64();
        f(x, y);
        let t = Instant::now();
        for c in 0..D {
            if let Some(o) = out.as_mut().col_mut(c).try_as_col_major_mut() {
                o.as_slice_mut().par_iter_mut().zip(&*y).for_each(|(o, y)| *o = y[c]);
            }
        }
        *copy_s += t.elapsed().as_secs_f64();
    }
}

impl<F: FnMut(&[[f64; D]], &mut [[f64; D]]) + Send, const D: usize> LinOp<f64> for Op<F, D> {
    fn apply_scratch(&self, _rhs_ncols: usize, _par: Par) -> StackReq {
        StackReq::EMPTY
    }
    fn nrows(&self) -> usize {
        self.n
    }
    fn ncols(&self) -> usize {
        self.n
    }
    fn apply(&self, out: MatMut<'_, f64>, rhs: MatRef<'_, f64>, _par: Par, _stack: &mut MemStack) {
        self.run(out, rhs);
    }
    fn conj_apply(&self, out: MatMut<'_, f64>, rhs: MatRef<'_, f64>, _par: Par, _stack: &mut MemStack) {
        self.run(out, rhs);
    }
}

/// z = r / A_ii, recording after how many applications (the first is the start's) the row test held.
struct Jacobi<'a> {
    inv: &'a [f64],
    tol: &'a [f64],
    /// (applications so far, the first application at which the row test held)
    seen: Mutex<(u32, Option<u32>)>,
}

impl fmt::Debug for Jacobi<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Jacobi {{ n: {} }}", self.inv.len())
    }
}

impl Jacobi<'_> {
    fn run(&self, mut out: MatMut<'_, f64>, rhs: MatRef<'_, f64>) {
        let d = rhs.ncols();
        let mut e = 0.0f64;
        for c in 0..d {
            let r = col(rhs, c);
            let ec = map_reduce(r.len(), || 0.0f64, |m, i| m.max(r[i].abs() * self.inv[i] / self.tol[i]), f64::max);
            e = e.max(ec);
            if let Some(o) = out.as_mut().col_mut(c).try_as_col_major_mut() {
                o.as_slice_mut().par_iter_mut().zip(r).zip(self.inv).for_each(|((o, r), inv)| *o = r * inv);
            }
        }
        let mut seen = self.seen.lock().unwrap_or_else(|e| e.into_inner());
        if e <= 1.0 && seen.1.is_none() {
            seen.1 = Some(seen.0);
        }
        seen.0 += 1;
    }
}

impl LinOp<f64> for Jacobi<'_> {
    fn apply_scratch(&self, _rhs_ncols: usize, _par: Par) -> StackReq {
        StackReq::EMPTY
    }
    fn nrows(&self) -> usize {
        self.inv.len()
    }
    fn ncols(&self) -> usize {
        self.inv.len()
    }
    fn apply(&self, out: MatMut<'_, f64>, rhs: MatRef<'_, f64>, _par: Par, _stack: &mut MemStack) {
        self.run(out, rhs);
    }
    fn conj_apply(&self, out: MatMut<'_, f64>, rhs: MatRef<'_, f64>, _par: Par, _stack: &mut MemStack) {
        self.run(out, rhs);
    }
}

impl Precond<f64> for Jacobi<'_> {}

/// faer's CG on `apply(x) = b` from `x`, with the row test of [`super::pcg`] checked on its result.
pub(super) fn faer_cg<const D: usize>(
    apply: impl FnMut(&[[f64; D]], &mut [[f64; D]]) + Send,
    b: &[[f64; D]],
    x: &mut [[f64; D]],
    inv_diag: &[f64],
    tol: &[f64],
    max_it: u32,
) -> PcgOutcome {
    let n = b.len();
    let op = Op { state: Mutex::new((apply, vec![[0.0; D]; n], vec![[0.0; D]; n], 0.0)), n };
    let jacobi = Jacobi { inv: inv_diag, tol, seen: Mutex::new((0, None)) };
    let t = Instant::now();
    let bm = Mat::<f64>::from_fn(n, D, |i, c| b[i][c]);
    let mut xm = Mat::<f64>::from_fn(n, D, |i, c| x[i][c]);
    let mut copy_s = t.elapsed().as_secs_f64();
    // |r_ic| <= ||r||_F, so a norm under min_i tol_i A_ii passes every row's test.
    let threshold = map_reduce(n, || f64::INFINITY, |m, i| m.min(tol[i] / inv_diag[i]), f64::min);
    // (MaybeNonZero also for a zero start: `Zero` fails on valid systems in 0.24.4, see CRATES.md.)
    let params = CgParams::<f64> {
        initial_guess: InitialGuessStatus::MaybeNonZero,
        abs_tolerance: threshold,
        rel_tolerance: 0.0,
        max_iters: max_it as usize,
        ..Default::default()
    };
    // Sequential: faer's parallel block updates (n x D by D x D) cost more than they save at D <= 3 (measured on
    // the cooled block: 347 against 236 ms a step of the viscosity on 2 threads, the same result bit for bit).
    let par = Par::Seq;
    let mut mem = MemBuffer::new(conjugate_gradient_scratch(&jacobi, &op, D, par));
    let result =
        conjugate_gradient(xm.as_mut(), &jacobi, &op, bm.as_ref(), params, |_| {}, par, MemStack::new(&mut mem));
    let iterations = match result {
        Ok(info) => info.iter_count as u32,
        // No convergence in max_it (or a breakdown): the row test below says how far it got.
        Err(_) => max_it,
    };
    let t = Instant::now();
    x.par_iter_mut().enumerate().for_each(|(i, v)| *v = std::array::from_fn(|c| xm[(i, c)]));
    copy_s += t.elapsed().as_secs_f64();
    // The row test on the result: r = b - A x.
    let (mut f, _, mut ax, op_copy_s) = op.state.into_inner().unwrap_or_else(|e| e.into_inner());
    f(x, &mut ax);
    let error = map_reduce(
        n,
        || 0.0f64,
        |m, i| (0..D).fold(m, |m, c| m.max((b[i][c] - ax[i][c]).abs() * inv_diag[i] / tol[i])),
        f64::max,
    );
    let (_, first) = jacobi.seen.into_inner().unwrap_or_else(|e| e.into_inner());
    // The preconditioner is applied once at the start and after every iteration but the last.
    let row_test_iterations = first.or((error <= 1.0).then_some(iterations));
    PcgOutcome {
        iterations,
        error,
        row_test_iterations,
        layout_copy_s: Some(copy_s + op_copy_s),
        local_relaxations: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The 1D diffusion system of `pcg`'s test, two right-hand sides: faer's answer passes the row test and
    /// agrees with the own solver's.
    #[test]
    fn solves_the_system_pcg_solves() {
        use crate::solve::tests::{N as n, diffusion_apply as apply, diffusion_system};
        let (b, diag) = diffusion_system();
        let inv: Vec<f64> = diag.iter().map(|v| 1.0 / v).collect();
        let tol = vec![1e-10; n];
        let mut x = vec![[0.0; 2]; n];
        let out = faer_cg(apply, &b, &mut x, &inv, &tol, 1000);
        assert!(out.converged(), "{out:?}");
        let k = out.row_test_iterations.expect("the row test held");
        assert!(k >= 1 && k <= out.iterations, "{out:?}");
        let mut y = vec![[0.0; 2]; n];
        assert!(super::super::pcg(apply, None::<&super::super::NoRows>, &b, &mut y, &inv, &tol, 1000).converged());
        for i in 0..n {
            for k in 0..2 {
                assert!((x[i][k] - y[i][k]).abs() < 1e-8, "row {i}: {} vs {}", x[i][k], y[i][k]);
            }
        }
    }
}
