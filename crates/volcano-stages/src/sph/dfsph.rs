//! Divergence-free SPH (Bender and Koschier 2015, 2017), the state-of-the-art alternative to the paper's PCISPH
//! (section 3.1). Two solvers per step, each a Jacobi-style iteration on a per-particle stiffness kappa, each
//! with its own tolerance and warm start:
//!
//! 1. **Divergence-free solver** on the velocity the step starts with, at the current positions (where the
//!    original runs it at the end of the previous step: the same state): drives the density rate
//!    D rho_i / Dt = sum_j m_j (v_i - v_j) . grad W_ij (+ walls rho0 V_b v_i . grad W_ib) towards zero, until the
//!    mean positive rate times dt / rho0 is under `divergence_tolerance`. Particles with fewer than 60 % of a full
//!    neighbourhood are left out (a free surface would otherwise be pulled together).
//! 2. **Constant-density solver** on v* = v + dt a_np (a_np: what the force stages before it accumulated): the
//!    predicted density rho*_i = rho_i + dt sum_j m_j (v*_i - v*_j) . grad W_ij is driven to rho0 (plus what a
//!    `correction_time_s` leaves of the step's start compression, as in `pcisph`), until the mean compression
//!    is under `tolerance` and the largest under `max_tolerance`, exactly PCISPH's stopping test.
//!
//! **With an implicit viscosity stage before it** (the lava files), the divergence-free solver's velocity change
//! bypasses the viscous solve: that solve ran on the step-start velocity, before this stage corrects it, so the
//! correction is never damped by the viscosity, the way a pressure added after a split viscous solve slides a
//! flow on its bed (see the viscosity stage's `pressure_coupling`). Measured on the viscous current of
//! `pipelines/viscous_spreading.toml` (Huppert 1982; rms radius over sqrt(3/7) r_N at 1 / 3 / 5 s): PCISPH 0.956
//! / 0.967 / 0.977, DFSPH 1.212 / 1.285 / 1.290 (the current 30 % ahead), DFSPH with `divergence_free = false`
//! 0.956 / 0.967 / 0.978 (`tests/viscosity.rs` checks it). A viscous scene under DFSPH takes `divergence_free =
//! false`; the water scenes (dam break, tank, the peer's) keep both solvers. The lava files keep PCISPH: see
//! `warm_start` for what DFSPH's warm start does to the coarse lava block, and the README (DFSPH for the lava,
//! again) for the costs.
//!
//! Both use kappa_i = b_i alpha_i / dt^2 with the DFSPH factor alpha_i = rho_i / (|sum_j m_j grad W_ij|^2 +
//! sum_j |m_j grad W_ij|^2) (walls in the first sum, as pinned particles with mass rho0 V_b and no velocity
//! change), and the velocity update dv_i = -dt [sum_j m_j (kappa_i / rho_i + kappa_j / rho_j) grad W_ij +
//! sum_b rho0 V_b (kappa_i / rho_i + p_b / rho0^2) grad W_ib]. This is the pressure acceleration of eq 2 with
//! p = kappa rho; the constant-density solver's total kappa times rho is written as the pressure.
//!
//! Walls (`wall_pressure`, see [`crate::sph::wall_pressure`]): by default p_b is the fluid's pressure (kappa rho)
//! extrapolated to each wall particle, with the hydrostatic part in the constant-density solver (Adami et al.
//! 2012); as the velocity update is incremental, each sweep applies the change of the walls' pressure, the first
//! one the warm start's and the hydrostatic part. A wall that answers i's own push (i's share of its pressure)
//! enters the factor alpha_i below. In the hydrostatic tank the one-sided walls (p_b = 0, the earlier default
//! and SPlisHSPlasH's) left the central pressure profile 2.7 % low, extrapolated +1.4 %; the 8000-particle dam
//! break stays stable at 2 ms (at that margin the outcome is chaotic: one build of the scheme failed at 2 ms in
//! one particle order and survived it in another).
//!
//! Warm start: each solver starts from half its total kappa of the previous step (as SPlisHSPlasH does). Only
//! compressed particles add stiffness, so a warm start cannot be taken back within the step: a full warm start
//! over-pushed and blew up the hydrostatic tank at dt = 4 ms in 11 steps, half of it needs about half the
//! iterations of a cold start (12 against 28 there). The totals live in the store
//! as the checkpointed attributes `dfsph_kappa` and `dfsph_kappa_v`, so they follow reordering, emission and
//! restarts.
//!
//! The stage writes the whole velocity change as an acceleration: a_i = (v_new_i - v_i) / dt, which the
//! `symplectic_euler` stage integrates.
//!
//! Reports the constant-density iterations (and `divergence_iterations`), the density error of the state the
//! step starts from (compression, mean as residual, `density_error_mean` / `_max`) and the solvers' final
//! predicted errors (`predicted_density_error`, `divergence_error`). A step that starts above
//! `max_density_error` (or NaN) stops the run as unstable.
//!
//! With `solid_lava`, solid lava (Algorithm 1) gets no velocity change: it is in the density sums and pushes
//! with its own stiffness, a rigid boundary for the fluid (see `sph::solver::pinned`).
//!
//! Accesses: reads `lava.position`, `lava.velocity`, `lava.mass`, `boundary.position`, `boundary.volume`, the
//! resource `neighbors`, `lava.acceleration` (the non-pressure part) and `lava.state` (with `solid_lava`);
//! writes `lava.density`,
//! `lava.pressure`, `lava.acceleration` (the whole velocity change), `lava.dfsph_kappa`, `lava.dfsph_kappa_v`,
//! the two solvers' share of the acceleration (`lava.pressure_acceleration`, kept for the viscosity's pressure
//! coupling) and the walls' share (`lava.wall_pressure_acceleration`, for friction).

use glam::Vec3A;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use volcano_core::kernel::{Kernel, Offsets4, lattice_neighbourhood};
use volcano_core::neighbors::{NEIGHBORS, NeighborList, Neighbors, PairData};
use volcano_core::reduce::sum_f64;
use volcano_core::stage::{Access, StageInfo, Table2Column};
use volcano_core::{
    AttrDef, AttrKind, ParamProblem, Phase, SceneConfig, Stage, StageError, StageReport, StepContext, attrs,
    with_kernel,
};

use crate::sph::solver::{
    FluidColumns, PRESSURE_ACCELERATION, WALL_PRESSURE_ACCELERATION, density_except, density_report,
    divergence_dt_checks, divergence_verdict, iterative_checks, write_vec3_column,
};
use crate::sph::wall_pressure::{ExtrapolatedWalls, WallPressure};

/// Total stiffness of the constant-density solver in the last step (its warm start), m^2/s^2.
pub const KAPPA: AttrDef =
    AttrDef::state("dfsph_kappa", AttrKind::F32, "m^2/s^2", "DFSPH constant-density stiffness (warm start)")
        .exported(false);
/// Total stiffness of the divergence-free solver in the last step (its warm start), m^2/s^2.
pub const KAPPA_V: AttrDef =
    AttrDef::state("dfsph_kappa_v", AttrKind::F32, "m^2/s^2", "DFSPH divergence-free stiffness (warm start)")
        .exported(false);

/// With `divergence_dt_factor`, a step is too long when the density where it leads is compressed by more than
/// this many times `max_tolerance` at some fluid particle: the solve converged on its linearised prediction, and
/// the nonlinear outcome is that far from it. (At the run's own limit, `max_density_error`, the accepted steps
/// came too close to it: the falling block of `tests/sph.rs` at CFL 1 took a step retried down to 0.499 and the
/// next step started at 0.504, past the limit: the collision and the walls move the particles after the solve.)
pub const END_TOLERANCE_FACTOR: f32 = 10.0;

/// `type = "dfsph"`.
#[volcano_core::stage_params]
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Dfsph {
    /// Mean predicted compression to reach in the constant-density solver, 1 (0.001 = 0.1 %).
    #[param(unit = "1", default = 0.001)]
    pub tolerance: f32,
    /// Largest predicted compression of any particle to reach, 1.
    #[param(unit = "1", default = 0.01)]
    pub max_tolerance: f32,
    /// constant-density iterations at least
    #[param(unit = "1", default = 2)]
    pub min_iterations: u32,
    /// constant-density iterations at most
    #[param(unit = "1", default = 100)]
    pub max_iterations: u32,
    /// Run the divergence-free solver (off for a viscous flow solved implicitly before this stage: see the
    /// module doc).
    #[param(unit = "", default = true)]
    pub divergence_free: bool,
    /// Mean positive density rate times dt / rho0 to reach in the divergence-free solver, 1.
    #[param(unit = "1", default = 0.001)]
    pub divergence_tolerance: f32,
    /// divergence iterations at least
    #[param(unit = "1", default = 1)]
    pub divergence_min_iterations: u32,
    /// divergence iterations at most
    #[param(unit = "1", default = 100)]
    pub divergence_max_iterations: u32,
    /// Physical kinematic viscosity nu (the Laplacian form of `wcsph`), m^2/s.
    #[param(unit = "m^2/s", default)]
    pub kinematic_viscosity_m2_s: f32,
    /// Stop as unstable when a step starts with a compression above this.
    #[param(unit = "1", default = 0.5)]
    pub max_density_error: f32,
    /// Start each solver from half its last step's total stiffness (see the module doc). Only compressed
    /// particles add stiffness within a step, so a warm start is never taken back: a particle that has left
    /// the compressed region since is still pushed. Measured on the coarse lava block (`lava_block_scale.toml`
    /// at 4 cm, 0.6 s, constant-density solver alone): warm-started, lava flew to 0.85 m above the rock and the
    /// flow reached r = 1.18 m, against 0.14 m and 0.75 m under PCISPH (whose warm start is signed); cold, 0.15
    /// m and 0.82 m, at 11-12 instead of 5-7 iterations a step at the paper's scale.
    #[param(unit = "", default = true)]
    pub warm_start: bool,
    /// Time over which the compression a step starts with is removed, s; 0: within the step (Bender and
    /// Koschier). As in `pcisph` (see its `correction_time_s`): the constant-density solver predicts the end of
    /// the step and removes the whole compression there, including what earlier steps left (lava squeezed
    /// between crust and rock), by a push that grows as 1 / dt; with tau > dt only dt / tau of that start
    /// compression is removed per step (the step's own compression whole). Measured on the lava block at 2 cm
    /// with CFL 0.1 (`tests/lava_scenes.rs`): without it a particle reached 29 m/s at 0.60 s; with 2 ms the
    /// block runs its 1.5 s. Set it to the scene's largest time step; it changes nothing at steps of tau or more.
    #[param(unit = "s", default)]
    pub correction_time_s: f32,
    /// A step that would leave a fluid particle compressed past 10 `max_tolerance` where it leads (the density at
    /// x + dt v*, one more density sum a step while this is on, against the step's target: rho0 plus what
    /// `correction_time_s` keeps) is taken again from its start, every stage,
    /// with this times its dt; the shorter step stays a limit that grows back by 10 % with every step whose
    /// constant-density solve took at most 10 iterations, up to the scene's `max_dt_s` (as `pcisph`'s, see
    /// [`crate::sph::solver::divergence_verdict`]). The iterations cannot tell such a step: they converge on a
    /// linearised prediction (measured: the falling block of `tests/sph.rs` at CFL 1 stopped as unstable on the
    /// compression its step 28 started from, 0.59, after a step whose solve had converged in 4 iterations).
    /// Needs the `cfl` time step policy; each step then starts with a copy of the state the step stages write
    /// (in the memory estimate). 1 (the default): off.
    #[param(unit = "1", default = 1.0)]
    pub divergence_dt_factor: f32,
    /// Solid lava is held in place and acts as a rigid boundary (reads `lava.state`).
    #[param(unit = "", default)]
    pub solid_lava: bool,
    /// The wall pressure of the boundary term: `extrapolated` (Adami et al. 2012), `mirrored` or `one_sided`.
    #[param(unit = "", default)]
    pub wall_pressure: WallPressure,
    /// The fluid pairs' m_j (dW/dr) / r of the last step, kept so that each step rebuilds them in the same
    /// storage (a fresh 4-byte-a-pair array at 32M pairs cost about 100 ms a step in page faults).
    #[serde(skip)]
    gl: PairData<f32>,
}

/// What one Jacobi sweep needs: the lists, with the weighted kernel gradients of every fluid pair computed once
/// per step (m_j grad W_ij: every sweep of both solvers reads them, so the kernel is evaluated once instead of
/// once per sweep), the walls' sum per particle (walls do not move, so only sum_b rho0 V_b grad W_ib enters),
/// and the densities.
struct System<'a> {
    rho: &'a [f32],
    x: &'a [Vec3A],
    ll: &'a NeighborList,
    lb: Option<&'a NeighborList>,
    /// m_j (dW/dr)(r_ij) / r_ij per pair: m_j grad W_ij = (x_i - x_j) times it. Four bytes a pair instead of a
    /// gradient's sixteen: the sweeps read the positions (cache-resident) and this stream.
    gl: &'a PairData<f32>,
    /// sum_b rho0 V_b grad W_ib per particle (zero without walls).
    gb: Vec<Vec3A>,
    /// Per particle, from the pass that stores `gl`: sum_j m_j grad W_ij over the fluid pairs and
    /// sum_j |m_j grad W_ij|^2, the DFSPH factor's two sums (one pass over the pairs less than a separate one).
    grad_sums: Vec<(Vec3A, f32)>,
    dt: f32,
    /// Solid lava held in place (no velocity change), when the stage's `solid_lava` is on.
    pinned: Option<Vec<bool>>,
    /// The wall term: extrapolated wall pressures, or the factor c of c kr_i (mirrored 2, one-sided 1).
    walls: Walls,
    /// The rest density, kg/m^3.
    rho0: f32,
}

/// The wall term of [`System::apply`] (see [`crate::sph::wall_pressure`]).
enum Walls {
    Extrapolated(Box<ExtrapolatedWalls>),
    Own(f32),
}

/// Over i's fluid neighbours `js`: fills `row` with m_j (dW/dr) / r and returns (rho_i from the fluid, (sum_j
/// m_j grad W_ij, sum_j |m_j grad W_ij|^2)), bit for bit as the plain loop over the pairs: the distances,
/// kernel values and gradient factors four at a time ([`Kernel::w4`], [`Kernel::grad_factor4`]), every sum
/// taken pair after pair in row order.
#[allow(clippy::type_complexity)]
fn density_row<K: Kernel>(
    k: &K,
    (xi, mi): (Vec3A, f32),
    x: &[Vec3A],
    m: &[f32],
    js: &[u32],
    row: &mut [f32],
) -> (f32, (Vec3A, f32)) {
    use glam::Vec4;
    let mut r = mi * k.w0();
    let (mut sum, mut sum2) = (Vec3A::ZERO, 0.0f32);
    let mut out = row.chunks_exact_mut(4);
    let mut idx = js.chunks_exact(4);
    for (o, c) in (&mut out).zip(&mut idx) {
        let Offsets4 { j, dx, dy, dz, r: dist } = Offsets4::new(xi, x, c);
        let mj = Vec4::from_array(j.map(|j| m[j]));
        let w = mj * k.w4(dist);
        let f = k.grad_factor4(dist) * mj;
        let (gx, gy, gz) = (dx * f, dy * f, dz * f);
        let s2 = gx * gx + gy * gy + gz * gz;
        for l in 0..4 {
            r += w[l];
            o[l] = f[l];
            sum += Vec3A::new(gx[l], gy[l], gz[l]);
            sum2 += s2[l];
        }
    }
    for (o, &j) in out.into_remainder().iter_mut().zip(idx.remainder()) {
        let j = j as usize;
        let xij = xi - x[j];
        let d = xij.length();
        r += m[j] * k.w(d);
        let f = k.grad_factor(d) * m[j];
        *o = f;
        let g = xij * f;
        sum += g;
        sum2 += g.length_squared();
    }
    (r, (sum, sum2))
}

impl<'a> System<'a> {
    /// One pass over the pairs: the density (eq 7, fluid and walls) into `rho`, the fluid pairs' weighted
    /// gradients and the walls' gradient sum, each distance computed once.
    #[allow(clippy::too_many_arguments)]
    fn new<K: Kernel>(
        k: &K,
        x: &'a [Vec3A],
        m: &[f32],
        rho: &'a mut [f32],
        ll: &'a NeighborList,
        lb: Option<&'a NeighborList>,
        walls: Option<(&[Vec3A], &[f32])>,
        rho0: f32,
        dt: f32,
        gl: &'a mut PairData<f32>,
    ) -> Self {
        let fluid = gl.rebuild_rows(ll, |i, row| density_row(k, (x[i], m[i]), x, m, ll.of(i), row));
        let wall: Vec<(f32, Vec3A)> = match (lb, walls) {
            (Some(lb), Some((bx, bv))) => (0..x.len())
                .into_par_iter()
                .map(|i| {
                    let (mut r, mut g) = (0.0f32, Vec3A::ZERO);
                    for &b in lb.of(i) {
                        let xib = x[i] - bx[b as usize];
                        let d = xib.length();
                        let psi = rho0 * bv[b as usize];
                        r += psi * k.w(d);
                        g += xib * (k.grad_factor(d) * psi);
                    }
                    (r, g)
                })
                .collect(),
            _ => vec![(0.0, Vec3A::ZERO); x.len()],
        };
        rho.par_iter_mut().enumerate().for_each(|(i, r)| *r = fluid[i].0 + wall[i].0);
        let gb = wall.into_iter().map(|(_, g)| g).collect();
        let grad_sums = fluid.into_iter().map(|(_, s)| s).collect();
        System { rho, x, ll, lb, gl, gb, grad_sums, dt, pinned: None, walls: Walls::Own(1.0), rho0 }
    }

    /// Extrapolated walls: their pressures (over rho0^2) from the fluid's total stiffness `kappa` (p_f = kappa_f
    /// rho_f), with the hydrostatic part when `hydrostatic`, into `total`, and the change from its previous values
    /// into `change`. Nothing for mirrored or one-sided walls.
    fn update_walls(&self, kappa: &[f32], hydrostatic: bool, total: &mut [f32], change: &mut [f32]) {
        if let Walls::Extrapolated(w) = &self.walls {
            w.pressures_over_rho2(|f| kappa[f] * self.rho[f], hydrostatic, self.rho0, total, Some(change));
        }
    }

    /// Number of boundary particles with a pressure of their own (extrapolated walls), else 0.
    fn wall_count(&self) -> usize {
        match &self.walls {
            Walls::Extrapolated(w) => w.walls(),
            Walls::Own(_) => 0,
        }
    }

    /// The density rate sum_j m_j (v_i - v_j) . grad W_ij + sum_b rho0 V_b v_i . grad W_ib, kg/(m^3 s).
    fn density_rate(&self, v: &[Vec3A], out: &mut [f32]) {
        out.par_iter_mut().enumerate().for_each(|(i, o)| {
            let (vi, xi) = (v[i], self.x[i]);
            let mut r = 0.0;
            for (&j, f) in self.ll.of(i).iter().zip(self.gl.row(i)) {
                let j = j as usize;
                r += (vi - v[j]).dot((xi - self.x[j]) * *f);
            }
            *o = r + vi.dot(self.gb[i]);
        });
    }

    /// v_i -= dt [sum_j m_j (kr_i + kr_j) grad W_ij + sum_b rho0 V_b (kr_i + kb_b) grad W_ib] with
    /// kr = kappa / rho and the walls' kb = p_b / rho0^2 (extrapolated; mirrored and one-sided walls use
    /// kb_b = kr_i and 0).
    fn apply(&self, kr: &[f32], kb: &[f32], v: &mut [Vec3A]) {
        v.par_iter_mut().enumerate().for_each(|(i, vi)| {
            if self.pinned.as_ref().is_some_and(|p| p[i]) {
                return;
            }
            let (xi, kri) = (self.x[i], kr[i]);
            let mut acc = Vec3A::ZERO;
            for (&j, f) in self.ll.of(i).iter().zip(self.gl.row(i)) {
                let j = j as usize;
                acc += push_term(xi - self.x[j], *f, kri + kr[j]);
            }
            *vi -= (acc + self.wall_term(i, kri, kb)) * self.dt;
        });
    }

    /// [`System::apply`] and, in the same pass over the pairs, [`System::viscosity`] of the step-start velocity
    /// `v0` added to `a`: each reads the same pairs and factors, so one pass loads them once (the viscosity was
    /// a pass of its own, 32 of the 412 ms of a step at 970k particles). Bit for bit the two passes: each sum
    /// keeps its operations and its order.
    #[allow(clippy::too_many_arguments)]
    fn apply_with_viscosity(
        &self,
        kr: &[f32],
        kb: &[f32],
        v: &mut [Vec3A],
        v0: &[Vec3A],
        visc: f32,
        eps: f32,
        a: &mut [Vec3A],
    ) {
        v.par_iter_mut().zip(a.par_iter_mut()).enumerate().for_each(|(i, (vi, ai))| {
            let pinned = self.pinned.as_ref().is_some_and(|p| p[i]);
            let (xi, kri, v0i) = (self.x[i], kr[i], v0[i]);
            let (mut acc, mut visc_acc) = (Vec3A::ZERO, Vec3A::ZERO);
            for (&j, f) in self.ll.of(i).iter().zip(self.gl.row(i)) {
                let j = j as usize;
                let xij = xi - self.x[j];
                acc += push_term(xij, *f, kri + kr[j]);
                visc_acc += viscosity_term(xij, *f, v0i - v0[j], self.rho[j], visc, eps);
            }
            *ai += visc_acc;
            if !pinned {
                *vi -= (acc + self.wall_term(i, kri, kb)) * self.dt;
            }
        });
    }

    /// sum_b rho0 V_b (kr_i + kb_b) grad W_ib: the walls' part of `apply`'s sum for particle i.
    fn wall_term(&self, i: usize, kri: f32, kb: &[f32]) -> Vec3A {
        match &self.walls {
            Walls::Extrapolated(w) => w.term(i, kri, kb),
            Walls::Own(c) => self.gb[i] * (c * kri),
        }
    }

    /// The Laplacian viscosity of `sph::solver::laplacian_viscosity` (the mu lap v term of eq 2) from the stored pair
    /// factors: visc sum_j (m_j / rho_j) (v_ij . x_ij) / (|x_ij|^2 + eps) grad W_ij added to `a`.
    fn viscosity(&self, v: &[Vec3A], visc: f32, eps: f32, a: &mut [Vec3A]) {
        a.par_iter_mut().enumerate().for_each(|(i, ai)| {
            let (xi, vi) = (self.x[i], v[i]);
            let mut acc = Vec3A::ZERO;
            for (&j, f) in self.ll.of(i).iter().zip(self.gl.row(i)) {
                let j = j as usize;
                acc += viscosity_term(xi - self.x[j], *f, vi - v[j], self.rho[j], visc, eps);
            }
            *ai += acc;
        });
    }

    /// The DFSPH factor rho_i / (|sum_j m_j grad W_ij|^2 + sum_j |m_j grad W_ij|^2), 0 for an
    /// isolated particle; and whether the particle has at least `min_neighbours` neighbours.
    fn factors(&self, min_neighbours: usize) -> (Vec<f32>, Vec<bool>) {
        (0..self.rho.len())
            .into_par_iter()
            .map(|i| {
                let (mut sum, sum2) = self.grad_sums[i];
                sum += self.gb[i];
                let count = self.ll.of(i).len() + self.lb.map_or(0, |lb| lb.of(i).len());
                // Walls that answer i's own push (extrapolated: i's share of their pressure, p_i = kappa_i rho_i;
                // mirrored: all of it) stiffen the diagonal, (g_f + g_b) . (g_f + g_b + g_own) + sum_j |m_j
                // grad W_ij|^2; where g_own opposes g_f + g_b the one-sided diagonal is kept (never a larger
                // step than one-sided walls take).
                let own = match &self.walls {
                    Walls::Extrapolated(w) => w.own_share[i] * (self.rho[i] * self.rho[i] / (self.rho0 * self.rho0)),
                    Walls::Own(c) => self.gb[i] * (c - 1.0),
                };
                let denom = sum.dot(sum + own).max(sum.length_squared()) + sum2;
                let alpha = if denom > 1e-12 * self.rho[i] { self.rho[i] / denom } else { 0.0 };
                (alpha, count >= min_neighbours)
            })
            .unzip()
    }
}

/// A pair's term of [`System::apply`]'s sum: m_j grad W_ij (kr_i + kr_j) from x_ij, the pair's factor and the
/// sum of the two kr.
#[inline]
fn push_term(xij: Vec3A, f: f32, kr_sum: f32) -> Vec3A {
    (xij * f) * kr_sum
}

/// A pair's term of [`System::viscosity`]: (v_ij . x_ij) / (rho_j (|x_ij|^2 + eps)) m_j grad W_ij times visc.
#[inline]
fn viscosity_term(xij: Vec3A, f: f32, vij: Vec3A, rho_j: f32, visc: f32, eps: f32) -> Vec3A {
    xij * (f * visc * vij.dot(xij) / (rho_j * (xij.length_squared() + eps)))
}

/// The viscosity [`solve`] adds in its warm-start push: of the step-start velocity `v0`, into `a`.
struct Viscosity<'a> {
    v0: &'a [Vec3A],
    visc: f32,
    eps: f32,
    a: &'a mut [Vec3A],
}

/// One solver: warm start, then sweeps until `converged(errors)`; returns the iterations and the final errors.
/// `residual(v, b)` writes the signed per-particle source b_i (kappa = b alpha, so kg/(m^3 s^2)) and returns the
/// (mean, max) error measure of its positive part.
#[allow(clippy::too_many_arguments)]
fn solve(
    sys: &System<'_>,
    alpha: &[f32],
    kappa: &mut [f32],
    warm: f32,
    hydrostatic: bool,
    v: &mut [Vec3A],
    min_it: u32,
    max_it: u32,
    mut residual: impl FnMut(&[Vec3A], &mut [f32]) -> (f64, f64),
    converged: impl Fn(f64, f64) -> bool,
    viscosity: Option<Viscosity<'_>>,
) -> (u32, f64, f64) {
    let n = v.len();
    let mut kr = vec![0.0f32; n];
    kr.par_iter_mut().zip(kappa.par_iter_mut()).enumerate().for_each(|(i, (kr, k))| {
        *k *= warm;
        *kr = *k / sys.rho[i];
    });
    // Extrapolated walls: their pressure follows the fluid's total stiffness, and each sweep applies its change
    // (the velocity update is incremental); the first application carries the warm start's and the hydrostatic
    // part.
    let walls = sys.wall_count();
    let (mut kb_total, mut kb) = (vec![0.0f32; walls], vec![0.0f32; walls]);
    sys.update_walls(kappa, hydrostatic, &mut kb_total, &mut kb);
    match viscosity {
        // The warm-start push with the viscosity in its pass (see `System::apply_with_viscosity`).
        Some(Viscosity { v0, visc, eps, a }) => sys.apply_with_viscosity(&kr, &kb, v, v0, visc, eps, a),
        None if warm > 0.0 || walls > 0 && hydrostatic => sys.apply(&kr, &kb, v),
        None => {}
    }
    let mut b = vec![0.0f32; n];
    let mut it = 0;
    loop {
        let (mean, max) = residual(v, &mut b);
        if !max.is_finite() || it >= min_it && converged(mean, max) || it >= max_it {
            return (it, mean, max);
        }
        it += 1;
        // Only compressed particles push (increments >= 0): a signed Jacobi update without relaxation diverges on
        // this system (measured: the hydrostatic tank exploded in its second step).
        kr.par_iter_mut().zip(kappa.par_iter_mut()).enumerate().for_each(|(i, (kr, k))| {
            let inc = b[i].max(0.0) * alpha[i];
            *k += inc;
            *kr = inc / sys.rho[i];
        });
        sys.update_walls(kappa, hydrostatic, &mut kb_total, &mut kb);
        sys.apply(&kr, &kb, v);
    }
}

#[typetag::serde(name = "dfsph")]
impl Stage for Dfsph {
    fn accesses(&self) -> Vec<Access> {
        crate::sph::solver::iterative_solver_accesses(self.solid_lava, &[KAPPA, KAPPA_V])
    }

    /// Per particle: the other forces, factors, stiffnesses, source terms and the wall sums (112 bytes; 20 more
    /// for the end positions and their density with `divergence_dt_factor`); see
    /// [`crate::sph::solver::iterative_solver_memory`].
    fn memory(&self, m: &volcano_core::memory::MemoryInputs<'_>) -> Vec<volcano_core::memory::MemoryItem> {
        let end = if self.retries_steps() { 20 } else { 0 };
        crate::sph::solver::iterative_solver_memory(m, 112 + end, 4, false)
    }

    fn retries_steps(&self) -> bool {
        self.divergence_dt_factor < 1.0
    }

    fn validate(&self, scene: &SceneConfig) -> Vec<ParamProblem> {
        let mut p = iterative_checks(
            self.tolerance,
            self.max_tolerance,
            self.min_iterations,
            self.max_iterations,
            self.kinematic_viscosity_m2_s,
            self.max_density_error,
        );
        if !(self.divergence_tolerance.is_finite() && self.divergence_tolerance > 0.0) {
            p.push(ParamProblem {
                key: "divergence_tolerance",
                value: self.divergence_tolerance.to_string(),
                message: "must be > 0".into(),
            });
        }
        p.extend(crate::sph::solver::correction_time_checks(self.correction_time_s));
        p.extend(divergence_dt_checks(self.divergence_dt_factor, scene));
        if self.divergence_min_iterations > self.divergence_max_iterations {
            p.push(ParamProblem {
                key: "divergence_min_iterations",
                value: self.divergence_min_iterations.to_string(),
                message: "must be <= divergence_max_iterations".into(),
            });
        }
        p
    }

    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        let rho0 = ctx.scene.rest_density_kg_m3();
        let h = ctx.scene.support_m();
        let dt = ctx.dt_s;
        let visc = crate::sph::solver::laplacian_viscosity_constant(self.kinematic_viscosity_m2_s);
        let min_neighbours = (0.6 * lattice_neighbourhood(h, ctx.scene.spacing_m).len() as f32) as usize;
        let nb = ctx.resources.get::<Neighbors>(NEIGHBORS)?;
        let [lava, boundary, _] = ctx.store.phases_mut();
        let bx = boundary.vec3(attrs::POSITION.name)?;
        let bv = boundary.f32(attrs::VOLUME.name)?;
        let bnd = (!bx.is_empty()).then_some((bx, bv));
        let pin = crate::sph::solver::pinned(lava, self.solid_lava)?;
        let [w0, w1, w2] = FluidColumns::WRITES;
        let (reads, [c0, c1, c2, kap, kap_v]) =
            lava.columns_split(FluidColumns::READS, [w0, w1, w2, KAPPA.name, KAPPA_V.name])?;
        let FluidColumns { x, v, m, rho, p, a } = FluidColumns::from_columns(reads, [c0, c1, c2])?;
        let kind_err = || StageError::Failed("dfsph kappa column of an unexpected type".into());
        let kappa = kap.as_f32_mut().ok_or_else(kind_err)?;
        let kappa_v = kap_v.as_f32_mut().ok_or_else(kind_err)?;
        let n = x.len();
        if n == 0 {
            return Ok(StageReport::default());
        }
        let (tol, max_tol, tol_v) =
            (f64::from(self.tolerance), f64::from(self.max_tolerance), self.divergence_tolerance);
        let retries = self.retries_steps();
        let out = with_kernel!(ctx.scene.kernel, K => {
            let k = K::new(h);
            let ll = nb.require(Phase::Lava, Phase::Lava)?;
            let lb = if bnd.is_some() { Some(nb.require(Phase::Lava, Phase::Boundary)?) } else { None };
            let mut sys = System::new(&k, x, m, rho, ll, lb, bnd, rho0, dt, &mut self.gl);
            sys.pinned = pin;
            let mode = self.wall_pressure;
            let g = ctx.scene.gravity_m_s2;
            sys.walls = match ExtrapolatedWalls::for_mode(mode, &k, x, bnd, lb, g, rho0, sys.pinned.as_deref()) {
                Some(w) => Walls::Extrapolated(Box::new(w)),
                None => Walls::Own(mode.own_pressure_factor().unwrap_or(1.0)),
            };
            let rho: &[f32] = sys.rho;
            let (err_mean, err_max) = crate::sph::solver::fluid_compression(rho, rho0, sys.pinned.as_deref());
            let (alpha, full) = sys.factors(min_neighbours);
            // The compression the step starts with that it leaves (`correction_time_s`): the constant-density
            // solver's target is rho0 plus it.
            let kept = crate::sph::solver::kept_compression(rho, rho0, dt, self.correction_time_s);
            let kept_at = |i: usize| kept.get(i).copied().unwrap_or(0.0);
            let mut vs = v.to_vec();
            // Non-pressure forces: a_np from the stages before, plus this stage's viscosity (of the step-start
            // velocity: in the divergence-free solver's first pass over the pairs when there is one).
            let mut a_np: Vec<Vec3A> = a.to_vec();
            let eps = 0.01 * h * h;
            let fuse_viscosity = self.divergence_free && visc > 0.0;
            // Both solvers start from half their last stiffness (`warm_start`), or from none.
            let warm = if self.warm_start { 0.5 } else { 0.0 };
            // 1. Divergence-free solver on the velocity the step starts with.
            let (div_it, div_err) = if self.divergence_free {
                let (it, mean, _) = solve(
                    &sys,
                    &alpha,
                    kappa_v,
                    warm,
                    false,
                    &mut vs,
                    self.divergence_min_iterations,
                    self.divergence_max_iterations,
                    |v, b| {
                        sys.density_rate(v, b);
                        b.par_iter_mut().enumerate().for_each(|(i, bi)| *bi = if full[i] { *bi / dt } else { 0.0 });
                        let scale = f64::from(dt * dt / rho0);
                        (sum_f64(n, |i| f64::from(b[i].max(0.0))) * scale / n as f64, 0.0)
                    },
                    |mean, _| mean <= f64::from(tol_v),
                    fuse_viscosity.then(|| Viscosity { v0: v, visc, eps, a: &mut a_np }),
                );
                (it, mean)
            } else {
                kappa_v.fill(0.0);
                (0, 0.0)
            };
            // 2. The viscosity, unless the divergence-free solver added it.
            if visc > 0.0 && !fuse_viscosity {
                sys.viscosity(v, visc, eps, &mut a_np);
            }
            vs.par_iter_mut().zip(a_np.par_iter()).enumerate().for_each(|(i, (vi, ai))| {
                *vi = if sys.pinned.as_ref().is_some_and(|p| p[i]) { Vec3A::ZERO } else { *vi + *ai * dt };
            });
            // 3. Constant-density solver on v*.
            let (it, pred_mean, _) = solve(
                &sys,
                &alpha,
                kappa,
                warm,
                true,
                &mut vs,
                self.min_iterations,
                self.max_iterations,
                |v, b| {
                    sys.density_rate(v, b);
                    b.par_iter_mut().enumerate().for_each(|(i, bi)| *bi = rho[i] + dt * *bi - rho0 - kept_at(i));
                    // b_i = rho*_i - rho0 - kept_i: the relative error against the step's target is b_i / rho0.
                    let (mean, max) = crate::sph::solver::fluid_compression_by(b.len(), sys.pinned.as_deref(), |i| {
                        f64::from(b[i]) / f64::from(rho0)
                    });
                    b.par_iter_mut().for_each(|bi| *bi /= dt * dt);
                    (mean, max)
                },
                |mean, max| mean <= tol && max <= max_tol,
                None,
            );
            // With retries: the largest compression of the fluid where the step leads (the integrator's
            // x + dt v, pinned lava in place), the nonlinear density the linearised solve could not see.
            let end_max = if retries {
                let xs: Vec<Vec3A> = (0..n).into_par_iter().map(|i| x[i] + vs[i] * dt).collect();
                let mut rho_end = vec![0.0f32; n];
                density_except(&k, &xs, m, nb, bnd, rho0, &mut rho_end, None)?;
                // Against the step's own target rho0 + kept (what `correction_time_s` leaves is not an error).
                let err = |i: usize| f64::from(rho_end[i] - kept_at(i)) / f64::from(rho0) - 1.0;
                Some(crate::sph::solver::fluid_compression_by(n, sys.pinned.as_deref(), err).1)
            } else {
                None
            };
            let inv_dt = 1.0 / dt;
            a.par_iter_mut().enumerate().for_each(|(i, ai)| *ai = (vs[i] - v[i]) * inv_dt);
            // Both solvers' pushes act in this step: p / rho^2 = (kappa + kappa_v) / rho.
            p.par_iter_mut().enumerate().for_each(|(i, pi)| *pi = (kappa[i] + kappa_v[i]) * rho[i]);
            // In one pass (none for pinned lava, which nothing moves): the walls' share of that push, for
            // `friction`'s normal load (the pressure acceleration's wall term at the step's total pressure), and
            // the two solvers' share of the acceleration, for the viscosity's pressure coupling in the next step.
            let p: &[f32] = p;
            let mut pb = Vec::new();
            if let Walls::Extrapolated(w) = &sys.walls {
                pb = vec![0.0f32; w.walls()];
                w.pressures_over_rho2(|f| p[f], true, rho0, &mut pb, None);
            }
            let (a_wall, a_p): (Vec<Vec3A>, Vec<Vec3A>) = (0..n)
                .into_par_iter()
                .map(|i| {
                    if sys.pinned.as_ref().is_some_and(|p| p[i]) {
                        (Vec3A::ZERO, Vec3A::ZERO)
                    } else {
                        (-sys.wall_term(i, p[i] / (rho[i] * rho[i]), &pb), a[i] - a_np[i])
                    }
                })
                .unzip();
            (it, div_it, err_mean, err_max, pred_mean, div_err, a_wall, a_p, end_max)
        });
        let (it, div_it, err_mean, err_max, pred_mean, div_err, a_wall, a_p, end_max) = out;
        write_vec3_column(ctx.store.phase_mut(Phase::Lava), WALL_PRESSURE_ACCELERATION, &a_wall)?;
        write_vec3_column(ctx.store.phase_mut(Phase::Lava), PRESSURE_ACCELERATION, &a_p)?;
        // Past END_TOLERANCE_FACTOR times the solve's own largest error where it leads (or not finite): the
        // step is too long.
        let limit = f64::from(END_TOLERANCE_FACTOR * self.max_tolerance);
        let too_long = end_max.is_some_and(|e| e.is_nan() || e > limit);
        let verdict = divergence_verdict(dt, it, too_long, self.divergence_dt_factor, ctx.scene);
        if let volcano_core::StepVerdict::Retry(shorter) = verdict {
            // Taken again from its start (the pipeline restores it): this attempt's error does not stop the run.
            return Ok(StageReport { iterations: Some(it), residual: Some(pred_mean), ..Default::default() }
                .counter("end_density_error_max", end_max.unwrap_or(f64::NAN))
                .counter("diverged", 1.0)
                .verdict(verdict)
                .warning(format!(
                    "the step would leave a particle compressed by {:.3} ({END_TOLERANCE_FACTOR} max_tolerance = \
                     {limit:.3}) at dt = {:.3} ms: it is taken again at {:.3} ms ({})",
                    end_max.unwrap_or(f64::NAN),
                    dt * 1e3,
                    shorter * 1e3,
                    crate::sph::solver::limit_growth_note()
                )));
        }
        let report = density_report(err_mean, err_max, self.max_density_error, Some(it), || {
            format!(
                "after {it} iterations: the time step is too large (lower the CFL number or max_dt_s) or \
                 max_iterations too small"
            )
        })?;
        let report = match end_max {
            Some(e) => report.counter("end_density_error_max", e).counter("diverged", if too_long { 1.0 } else { 0.0 }),
            None => report,
        };
        Ok(report
            .counter("predicted_density_error", pred_mean)
            .counter("divergence_iterations", f64::from(div_it))
            .counter("divergence_error", div_err)
            .verdict(verdict))
    }
}

volcano_core::inventory::submit! {
    StageInfo {
        type_name: "dfsph",
        table2: Table2Column::None,
        summary: "DFSPH (Bender and Koschier 2017): divergence-free and constant-density solvers with warm starts (eq 2, 7)",
        params: Dfsph::PARAMS,
        example: "tolerance = 0.001",
    }
}
