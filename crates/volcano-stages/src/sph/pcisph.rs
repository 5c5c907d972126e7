//! Predictive-corrective incompressible SPH (Solenthaler and Pajarola 2009), the paper's pressure solver
//! (section 3.1). Each step: from the velocities after the non-pressure forces (gravity, viscosity: whatever the
//! stages before it accumulated into the acceleration), predict positions, compute the predicted density with
//! fluid and boundary neighbours (the paper's eq 7), raise each pressure by delta times its density error, and
//! recompute the pressure acceleration, until the compression is under the tolerance.
//!
//! * delta is precomputed from a full prototype neighbourhood (a particle inside the scene's lattice):
//!   delta = 1 / (beta sum_j |grad W_0j|^2) with beta = 2 (dt m / rho0)^2 (the sum of gradients vanishes on the
//!   symmetric lattice), scaled by 1 / dt^2 for the step's dt. Each particle uses the smaller of it and the same
//!   factor from its own neighbourhood, rho0^2 / (2 dt^2 (|g_f + g_b|^2 + s_f)) with g_f = sum_j m_j grad W_ij,
//!   g_b = sum_b rho0 V_b grad W_ib, s_f = sum_j |m_j grad W_ij|^2 (equal to the prototype's inside the fluid;
//!   smaller where a particle is pressed against a wall with few fluid neighbours). Half the inverse of the
//!   exact Jacobi diagonal, with (g_f + g_b) . (g_f + 2 g_b) for the mirrored walls, was measured too: the
//!   8000-particle dam break then lost PCISPH's stability at 1 and 1.4 ms.
//! * Warm start (default): the iterations start from a share of the last step's pressure (a stored, checkpointed
//!   column; half by default, `warm_start_share`); the correction is signed, so an over-push is taken back. Half
//!   halves the iterations of the hydrostatic tank (31 against 57 per step at dt = 4 ms); 0.7, the scale files',
//!   takes a deep lava pool's from 6.47 to 4.12 a step (the share is also the damping of the carried pressure).
//! * Optional over-relaxation (`relaxation`) and momentum (`momentum`, a heavy ball restarted where the error
//!   rose) of the correction, for deep flows whose smooth compression the plain correction removes slowly.
//! * The stopping test measures compression only: the mean of the positive density errors must be under
//!   `tolerance` and their maximum under `max_tolerance`, after at least `min_iterations`. A signed average lets
//!   expanded surface particles cancel compressed ones and stops too early.
//! * Boundary particles (Akinci et al. 2012's wall volumes) push with the wall pressure of `wall_pressure`
//!   (see [`crate::sph::wall_pressure`]): by default the fluid pressure extrapolated to the wall with its hydrostatic
//!   part (Adami et al. 2012), recomputed every iteration from the current pressures. Measured alternatives:
//!   mirroring p_i (`mirrored`, the default before) drove a convection cell in the hydrostatic tank (pressure
//!   profile 5.3 % too steep) and put the peer dam break's front 4.4 % of the tank behind SPlisHSPlasH's; the
//!   one-sided term p_i / rho_i^2 (`one_sided`) lets the fluid into the wall (hydrostatic floor pressure +18 %,
//!   the peer dam break blew up at once); mirroring p_i at the rest density, p_i / rho_i^2 + p_i / rho0^2, blew
//!   up the peer dam break at 14k particles (a jet in the floor-wall corner).
//!
//! * A divergence guard: the iteration is a relaxed Jacobi on a nonlinear prediction and can diverge under an
//!   impulsive load (a 59k-particle block landing on the floor at dt = 5 ms diverged after 60 iterations). The
//!   best iterate is kept; after 20 iterations, when the error score doubles from it, the step goes on with the
//!   best iterate and its error is reported (`diverged` = 1 in the step's counters). Stopping also when the score
//!   stalls, or from the first iteration, cut the hydrostatic tank's slow settling iterations short, and the
//!   tank blew up a few steps later.
//!
//! Reports iterations, the final predicted mean compression as the residual (and `predicted_density_error` /
//! `_max`), and the compression of the state the step starts from as `density_error_mean` / `_max`, measured as
//! `wcsph` and `dfsph` measure theirs (the prediction is under the tolerances by construction, so comparing it
//! with the others' states flattered PCISPH: on the dam break at 2 ms 0.098 % / 9.3 % predicted, 0.10 % / 24 %
//! in the state). A step whose prediction ends above `max_density_error` (or NaN) stops the run as unstable (a
//! state's single particle pressed into the rock by the collision stage is for the iterations to resolve).
//!
//! * With `solid_lava`, solid lava (Algorithm 1) keeps its position in the prediction: it is in the density sums
//!   and pushes with its own pressure, a rigid boundary for the fluid (see `sph::solver::pinned`); nothing
//!   pushes it (its pressure acceleration is zero), and solid lava whose lava neighbours are all solid keeps
//!   its step-start density through the iterations, since nothing around it moves (`sph::solver::inert`):
//!   the same positions and velocities bit for bit, without the work on a crust that cannot change.
//!
//! Accesses: reads `lava.position`, `lava.velocity`, `lava.mass`, `boundary.position`, `boundary.volume`, the
//! resource `neighbors`, `lava.acceleration` (the non-pressure part) and `lava.state` (with `solid_lava`);
//! writes `lava.density`, `lava.pressure`, `lava.acceleration` (adding the pressure part), the pressure part alone
//! (`lava.pressure_acceleration`, kept for the viscosity's pressure coupling) and the walls' share of it
//! (`lava.wall_pressure_acceleration`, for friction).

use glam::Vec3A;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use volcano_core::kernel::{Kernel, Offsets4, lattice_neighbourhood};
use volcano_core::neighbors::{NEIGHBORS, Neighbors, PairData};
use volcano_core::stage::{Access, StageInfo, Table2Column};
use volcano_core::{ParamProblem, Phase, SceneConfig, Stage, StageError, StageReport, StepContext, attrs, with_kernel};

use crate::sph::solver::{
    FluidColumns, PRESSURE_ACCELERATION, WALL_PRESSURE_ACCELERATION, correction_time_checks, density_except,
    density_report, divergence_dt_checks, divergence_verdict, inert, iterative_checks, kept_compression,
    laplacian_viscosity, particle_density, write_vec3_column,
};
use crate::sph::wall_pressure::{ExtrapolatedWalls, WallPressure};

/// `type = "pcisph"`.
#[volcano_core::stage_params]
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pcisph {
    /// Mean compression (positive relative density error) to reach, 1 (0.001 = 0.1 %).
    #[param(unit = "1", default = 0.001)]
    pub tolerance: f32,
    /// Largest compression of any particle to reach, 1. The default 5 % only stops single particles from being
    /// crushed: at 1 % the iterations kept pumping one particle pressed into a corner at the dam break's impact
    /// until it was shot out at 20 m/s (coarse dam break, dt = 1 ms).
    #[param(unit = "1", default = 0.05)]
    pub max_tolerance: f32,
    /// iterations at least
    #[param(unit = "1", default = 3)]
    pub min_iterations: u32,
    /// iterations at most
    #[param(unit = "1", default = 100)]
    pub max_iterations: u32,
    /// Physical kinematic viscosity nu (the Laplacian form of `wcsph`), m^2/s.
    #[param(unit = "m^2/s", default)]
    pub kinematic_viscosity_m2_s: f32,
    /// Stop as unstable when a step ends with a compression above this.
    #[param(unit = "1", default = 0.5)]
    pub max_density_error: f32,
    /// Start each step's iterations from the last step's pressure instead of zero. The correction is signed
    /// (an expanded particle loses pressure), so a warm start that pushes too hard is taken back.
    #[param(unit = "", default = true)]
    pub warm_start: bool,
    /// The share of the last step's pressure the warm start begins from, in (0, 1]. 0.5 (the default, as
    /// SPlisHSPlasH halves its DFSPH stiffness) halves the hydrostatic tank's iterations against a cold start (31
    /// against 57 a step at dt = 4 ms). A deep, slowly changing pool rebuilds the dropped share every step, and
    /// the smooth, deep part is what the Jacobi correction removes slowest: 0.7 (the scale files') took the 4.4 mm
    /// lava block (1.26M lava, flowing, 40 steps from 0.2 s) from 6.47 to 4.12 iterations a step with the same
    /// compression of the state (0.75: 3.45). The share is also the damping of the pressure carried from step to
    /// step: at 0.9 and 1.0 the hydrostatic tank's settling grew until a step diverged (0.18-0.27 s; the same with
    /// 6 iterations at least or a tolerance of 0.03 %); from 0.75 up the 2 cm lava block at CFL 0.1
    /// (`tests/lava_scenes.rs`) threw single particles at 4.4-4.9 m/s where 0.5-0.7 kept them under 3 m/s.
    #[param(unit = "1", default = 0.5)]
    pub warm_start_share: f32,
    /// Time over which the compression a step starts with is removed, s; 0: within the step (Solenthaler and
    /// Pajarola). PCISPH predicts the end of the step and removes all of its compression there, so a
    /// compression left from earlier steps (a particle squeezed between crust and rock) is undone by a velocity
    /// of its displacement over dt, which the particle keeps: as the CFL step shrinks after a fast particle,
    /// the push grows as 1 / dt and throws more particles (the lava block at 2 cm, CFL 0.2 or 0.1, blew up at
    /// 1.4 / 1.26 s at 35 / 31 m/s with pressures of 3-28 MPa, 1000 times the hydrostatic; CFL 0.4 ran). With
    /// a correction time tau > dt only the fraction dt / tau of that initial compression is removed per step
    /// (the new compression of the step is removed whole), so the push stays bounded: with tau = 2 ms both
    /// runs reach 1.5 s. Set it to the scene's largest time step; it changes nothing at steps of tau or more.
    #[param(unit = "s", default)]
    pub correction_time_s: f32,
    /// Over-relaxation of the pressure correction, p += relaxation delta (rho* - rho0), in (0, 2). The
    /// iteration removes a deep flow's smooth compression slowly (at the paper's counts the mean fell 3-4 % an
    /// iteration, 13-15 iterations a step); measured from the eruption's checkpoint at 2.7 s, 6 steps: 1.5 took
    /// 9-10 iterations, 2.0 diverged within the first step.
    #[param(unit = "1", default = 1.0)]
    pub relaxation: f32,
    /// Momentum of the pressure correction (Polyak's heavy ball), in [0, 1): p += relaxation delta (rho* - rho0)
    /// + momentum (p - p_previous), the last correction carried on, which speeds up the slow, smooth part of a
    /// deep flow's compression that the Jacobi correction alone removes by a few per cent an iteration. Restarted
    /// (no momentum for that correction) in every iteration whose error score rose: without the restart 0.5
    /// overshot at the 1 cm lava block's landing and tripped the divergence guard for 21 steps in a row. With
    /// relaxation 1.5, 0.3 took 7.0 instead of 8.8 iterations a step on the paper-scale eruption at 2.7 s, 7.8
    /// instead of 9.7 at 5.7 s, 0.71 of the iterations on the hydrostatic tank, with the same compression of
    /// the state. 0 (the default): none, bit for bit the iteration without it.
    #[param(unit = "1", default)]
    pub momentum: f32,
    /// A step whose iterations diverged (the guard of the module doc) is taken again from its start, every
    /// stage, with this times its dt; the shorter step stays a limit that grows back by 10 % with every step that
    /// converges within 10 iterations, until the scene's `max_dt_s` (in the manner of Ihmsen et al. 2010's
    /// adaptive time-stepping for PCISPH; see [`crate::sph::solver::divergence_verdict`] and
    /// [`volcano_core::StepVerdict`]). Needs the `cfl` time step policy; each step then starts with a copy of the
    /// state the step stages write (in the memory estimate). Measured: the falling block of `tests/sph.rs` at
    /// CFL 1 stops as unstable without it and runs with 2 retries with 0.5; the 4.4 mm lava block (1.26M lava)
    /// at CFL 0.4 diverged in every step from its first contact and stopped 9 steps later. 1 (the default): off.
    #[param(unit = "1", default = 1.0)]
    pub divergence_dt_factor: f32,
    /// Solid lava is held in place and acts as a rigid boundary (reads `lava.state`).
    #[param(unit = "", default)]
    pub solid_lava: bool,
    /// The wall pressure of the boundary term: `extrapolated` (Adami et al. 2012), `mirrored` or `one_sided`.
    #[param(unit = "", default)]
    pub wall_pressure: WallPressure,
    /// The fluid pairs' kernel gradient factors (dW/dr) / r of the step, kept so that its allocation is reused
    /// (not state): 4 bytes a pair, m_j grad W_ij = (x_ij f_ij) m_j rebuilt where read from the step's positions
    /// and masses in the order the setup computes it, so bit for bit the same sums as storing the gradient (12
    /// bytes a pair; 16 as a `Vec3A` before that). At the paper's 1.0M lava that is 0.26 GB less. (Storing
    /// f_ij m_j instead, as `dfsph` does, multiplies in another order: that rounding moved the mirrored-wall
    /// tank's convection cell, `tests/sph.rs`, to 0.14 m/s instead of 0.23.)
    #[serde(skip)]
    gl: PairData<f32>,
}

/// The best iterate of a step, for the divergence guard: its error score (mean / tolerance + max /
/// max_tolerance), mean and max compression, pressure, pressure acceleration and predicted density.
struct Best {
    score: f64,
    mean: f64,
    max: f64,
    p: Vec<f32>,
    a_p: Vec<Vec3A>,
    rho: Vec<f32>,
}

/// Fills `row` with the gradient factors f_ij = (dW/dr) / r of i's neighbours `js` and returns (sum_j m_j grad
/// W_ij, sum_j |m_j grad W_ij|^2) with m_j grad W_ij = (x_ij f_ij) m_j, bit for bit as the plain loop over the
/// pairs (`k.grad(xi - x_j) * m_j`, summed pair after pair): the distances and gradient factors four at a time
/// ([`Kernel::grad_factor4`]), the sums in row order. [`pair_gradient`] rebuilds each term from its factor.
fn gradient_row<K: Kernel>(k: &K, xi: Vec3A, x: &[Vec3A], m: &[f32], js: &[u32], row: &mut [f32]) -> (Vec3A, f32) {
    use glam::Vec4;
    let (mut g_f, mut s_f) = (Vec3A::ZERO, 0.0f32);
    let mut out = row.chunks_exact_mut(4);
    let mut idx = js.chunks_exact(4);
    for (o, c) in (&mut out).zip(&mut idx) {
        let Offsets4 { j, dx, dy, dz, r } = Offsets4::new(xi, x, c);
        let f = k.grad_factor4(r);
        let mj = Vec4::from_array(j.map(|j| m[j]));
        let (gx, gy, gz) = (dx * f * mj, dy * f * mj, dz * f * mj);
        let s = gx * gx + gy * gy + gz * gz;
        o.copy_from_slice(&f.to_array());
        for l in 0..4 {
            g_f += Vec3A::new(gx[l], gy[l], gz[l]);
            s_f += s[l];
        }
    }
    for (o, &j) in out.into_remainder().iter_mut().zip(idx.remainder()) {
        let d = xi - x[j as usize];
        // `Kernel::grad`'s own form: x times the factor at |x|.
        let f = k.grad_factor(d.length());
        let gj = d * f * m[j as usize];
        *o = f;
        g_f += gj;
        s_f += gj.length_squared();
    }
    (g_f, s_f)
}

/// m_j grad W_ij from the pair's factor `f` (see [`gradient_row`]): the same operations in the same order.
#[inline]
fn pair_gradient(xi: Vec3A, xj: Vec3A, f: f32, mj: f32) -> Vec3A {
    (xi - xj) * f * mj
}

/// delta for dt = 1 s: 1 / (2 (m / rho0)^2 sum_j |grad W_0j|^2) over a full lattice neighbourhood.
pub fn delta_unit_dt<K: Kernel>(k: &K, spacing: f32, mass: f32, rho0: f32) -> f32 {
    let sum: f32 = lattice_neighbourhood(k.h(), spacing).iter().map(|x| k.grad(*x).length_squared()).sum();
    let beta = 2.0 * (mass / rho0) * (mass / rho0);
    1.0 / (beta * sum)
}

#[typetag::serde(name = "pcisph")]
impl Stage for Pcisph {
    fn accesses(&self) -> Vec<Access> {
        crate::sph::solver::iterative_solver_accesses(self.solid_lava, &[])
    }

    /// Per particle: the other forces, the prediction, the factors, pressure accelerations and the best iterate
    /// (128 bytes; with `momentum` the previous pressure, 4 more); see
    /// [`crate::sph::solver::iterative_solver_memory`].
    fn memory(&self, m: &volcano_core::memory::MemoryInputs<'_>) -> Vec<volcano_core::memory::MemoryItem> {
        crate::sph::solver::iterative_solver_memory(m, if self.momentum > 0.0 { 132 } else { 128 }, 4, true)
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
        p.extend(correction_time_checks(self.correction_time_s));
        p.extend(divergence_dt_checks(self.divergence_dt_factor, scene));
        if !(0.0..1.0).contains(&self.momentum) {
            p.push(ParamProblem {
                key: "momentum",
                value: self.momentum.to_string(),
                message: "must be in [0, 1)".into(),
            });
        }
        if !(self.warm_start_share > 0.0 && self.warm_start_share <= 1.0) {
            p.push(ParamProblem {
                key: "warm_start_share",
                value: self.warm_start_share.to_string(),
                message: "must be in (0, 1]".into(),
            });
        }
        if !(self.relaxation > 0.0 && self.relaxation < 2.0) {
            p.push(ParamProblem {
                key: "relaxation",
                value: self.relaxation.to_string(),
                message: "must be in (0, 2)".into(),
            });
        }
        p
    }

    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        let rho0 = ctx.scene.rest_density_kg_m3();
        let h = ctx.scene.support_m();
        let dt = ctx.dt_s;
        let visc = crate::sph::solver::laplacian_viscosity_constant(self.kinematic_viscosity_m2_s);
        let nb = ctx.resources.get::<Neighbors>(NEIGHBORS)?;
        let [lava, boundary, _] = ctx.store.phases_mut();
        let bx = boundary.vec3(attrs::POSITION.name)?;
        let bv = boundary.f32(attrs::VOLUME.name)?;
        let bnd = (!bx.is_empty()).then_some((bx, bv));
        let pin = crate::sph::solver::pinned(lava, self.solid_lava)?;
        let FluidColumns { x, v, m, rho, p, a } = FluidColumns::borrow(lava)?;
        let n = x.len();
        if n == 0 {
            return Ok(StageReport::default());
        }
        let (iterations, mean, max, diverged, start, a_wall, a_p) = with_kernel!(ctx.scene.kernel, K => {
            let k = K::new(h);
            let ll = nb.require(Phase::Lava, Phase::Lava)?;
            let lb = if bnd.is_some() { Some(nb.require(Phase::Lava, Phase::Boundary)?) } else { None };
            // Solid lava with only solid lava around it keeps its step-start density through the iterations.
            let inert = pin.as_deref().map(|p| inert(p, ll));
            // Non-pressure acceleration: what the force stages accumulated, plus the viscosity of this stage.
            let mut a_np: Vec<Vec3A> = a.to_vec();
            let warm = self.warm_start;
            // The warm start's first pressure acceleration divides by the density at the step's positions.
            // (Dividing by the density the last step predicted, its checkpointed last iterate, saves this pass
            // but was measured to lose 2 of casa_basic's 1008 lava particles out of the domain by 1.5 s.)
            let relax = self.correction_time_s > dt;
            // -sum_j m_j (p_i / rho_i^2 + p_j / rho_j^2) grad W_ij, and for the walls -rho0 V_b (p_i / rho_i^2 + p_b /
            // rho0^2) grad W_ib with p_b from `wall_pressure` (extrapolated from the fluid by default, p_i when
            // mirrored, 0 when one-sided). The gradients are taken at the step's positions, so they are computed
            // once (m_j grad W_ij per fluid pair; the walls' sum sum_b rho0 V_b grad W_ib per particle) and read by
            // every iteration; the same pass sums what each particle's factor needs, and the density of the state
            // the step starts from (reported, as `wcsph` and `dfsph` report theirs, and read by the viscosity, the
            // warm start and the correction time): one pass over the step's pairs for both.
            let mut gl = std::mem::take(&mut self.gl);
            let walls_of = lb.zip(bnd);
            let fluid_sums = gl.rebuild_rows(ll, |i, row| {
                let rho_i = particle_density(&k, i, x, m, ll, walls_of, rho0);
                let (g_f, s_f) = gradient_row(&k, x[i], x, m, ll.of(i), row);
                (g_f, s_f, rho_i)
            });
            rho.par_iter_mut().zip(&fluid_sums).for_each(|(r, s)| *r = s.2);
            let start = crate::sph::solver::fluid_compression(rho, rho0, pin.as_deref());
            // The compression the step starts with that this step leaves: all but dt / tau of it (see
            // `correction_time_s`); the iterations drive the predicted density to rho0 plus it.
            let kept = kept_compression(rho, rho0, dt, self.correction_time_s);
            let kept_at = |i: usize| kept.get(i).copied().unwrap_or(0.0);
            if visc > 0.0 {
                laplacian_viscosity(&k, x, v, m, rho, ll, visc, &mut a_np);
            }
            let delta = delta_unit_dt(&k, ctx.scene.spacing_m, m[0], rho0) / (dt * dt);
            let own = self.wall_pressure.own_pressure_factor();
            let g = ctx.scene.gravity_m_s2;
            let walls = ExtrapolatedWalls::for_mode(self.wall_pressure, &k, x, bnd, lb, g, rho0, pin.as_deref());
            let gb: Vec<Vec3A> = match (lb, bnd) {
                (Some(lb), Some((bx, bv))) => (0..n)
                    .into_par_iter()
                    .map(|i| lb.of(i).iter().map(|&b| k.grad(x[i] - bx[b as usize]) * (rho0 * bv[b as usize])).sum())
                    .collect(),
                _ => Vec::new(),
            };
            // Per particle: the factor of its own neighbourhood, capped at the prototype's (see the module doc).
            let deltas: Vec<f32> = (0..n)
                .into_par_iter()
                .map(|i| {
                    let (g_f, s_f, _) = fluid_sums[i];
                    let g_b = gb.get(i).copied().unwrap_or(Vec3A::ZERO);
                    let denom = 2.0 * dt * dt * ((g_f + g_b).length_squared() + s_f);
                    if denom > 0.0 { (rho0 * rho0 / denom).min(delta) } else { delta }
                })
                .collect();
            drop(fluid_sums);
            // The walls' own-pressure term only for the mirrored and one-sided forms.
            let gb = if own.is_some() { gb } else { Vec::new() };
            // p_b / rho0^2 per wall slot (extrapolated walls only).
            let mut pb = vec![0.0f32; walls.as_ref().map_or(0, |w| w.walls())];
            let c_own = own.unwrap_or(0.0);
            // The walls' share of the pressure acceleration of particle i, from pi = p_i / rho_i^2 and pb.
            let wall = |i: usize, pi: f32, pb: &[f32]| match &walls {
                Some(w) => -w.term(i, pi, pb),
                // Mirrored or one-sided: c p_i / rho_i^2 times the walls' gradient sum (none: no walls).
                None => gb.get(i).map_or(Vec3A::ZERO, |g| -*g * (c_own * pi)),
            };
            let mut pressure_accel = |p: &[f32], rho: &[f32], a_p: &mut [Vec3A]| {
                let p_rho2: Vec<f32> = (0..n).into_par_iter().map(|i| p[i] / (rho[i] * rho[i])).collect();
                if let Some(w) = &walls {
                    w.pressures_over_rho2(|f| p[f], true, rho0, &mut pb, None);
                }
                let pb: &[f32] = &pb;
                a_p.par_iter_mut().enumerate().for_each(|(i, api)| {
                    // Pinned solid lava does not move: its pressure pushes its neighbours, nothing pushes it.
                    if pin.as_ref().is_some_and(|p| p[i]) {
                        *api = Vec3A::ZERO;
                        return;
                    }
                    let pi = p_rho2[i];
                    let xi = x[i];
                    let mut acc = Vec3A::ZERO;
                    for (&j, &f) in ll.of(i).iter().zip(gl.row(i)) {
                        let j = j as usize;
                        acc -= pair_gradient(xi, x[j], f, m[j]) * (pi + p_rho2[j]);
                    }
                    *api = acc + wall(i, pi, pb);
                });
            };
            let mut a_p = vec![Vec3A::ZERO; n];
            if warm {
                // Start from a share of the last step's pressure (it follows its particles through reordering).
                let share = self.warm_start_share;
                p.par_iter_mut().for_each(|pi| *pi *= share);
                pressure_accel(p, rho, &mut a_p);
            } else {
                p.fill(0.0);
            }
            let mut xs = vec![Vec3A::ZERO; n];
            let mut p_prev: Vec<f32> = if self.momentum > 0.0 { p.to_vec() } else { Vec::new() };
            let mut last_score: Option<f64> = None;
            let mut it = 0u32;
            // The best iterate so far (score, mean compression, max, pressure, pressure acceleration, density): the
            // iteration is a relaxed Jacobi on a nonlinear prediction and can diverge on impulsive loads (a
            // 59k-particle block landing on the floor at dt = 5 ms diverged after 60 iterations). When the
            // score doubles from its best (after 20 iterations), the best iterate is kept and the step goes on
            // with its error reported.
            let mut best: Option<Best> = None;
            let mut diverged = false;
            let (mean, max) = loop {
                // Predict with the current pressure acceleration (the integrator's symplectic Euler).
                xs.par_iter_mut().enumerate().for_each(|(i, xi)| {
                    if pin.as_ref().is_some_and(|p| p[i]) {
                        *xi = x[i];
                        return;
                    }
                    let vs = v[i] + (a_np[i] + a_p[i]) * dt;
                    *xi = x[i] + vs * dt;
                });
                density_except(&k, &xs, m, nb, bnd, rho0, rho, inert.as_deref())?;
                // Against the step's target rho0 + kept (rho0 without a correction time: x - 0 is x).
                let (mean, max) = crate::sph::solver::fluid_compression_by(n, pin.as_deref(), |i| {
                    f64::from(rho[i] - kept_at(i)) / f64::from(rho0) - 1.0
                });
                let converged = mean <= f64::from(self.tolerance) && max <= f64::from(self.max_tolerance);
                if !max.is_finite() || it >= self.min_iterations && converged || it >= self.max_iterations {
                    break (mean, max);
                }
                // Both criteria in one score, each relative to its tolerance.
                let score = mean / f64::from(self.tolerance) + max / f64::from(self.max_tolerance);
                match &mut best {
                    // A better iterate is copied into the kept one's storage (no allocation an iteration).
                    Some(b) if score < b.score => {
                        (b.score, b.mean, b.max) = (score, mean, max);
                        b.p.copy_from_slice(p);
                        b.a_p.copy_from_slice(&a_p);
                        b.rho.copy_from_slice(rho);
                    }
                    Some(_) => {}
                    None => best = Some(Best { score, mean, max, p: p.to_vec(), a_p: a_p.clone(), rho: rho.to_vec() }),
                }
                // Early transients (a warm start settling in) are not divergence: the guard waits 20 iterations,
                // and a slow or non-monotonic iteration is left to run to max_iterations.
                if let Some(b) = &best
                    && it >= 20
                    && score > 2.0 * b.score
                {
                    p.copy_from_slice(&b.p);
                    a_p.copy_from_slice(&b.a_p);
                    rho.copy_from_slice(&b.rho);
                    diverged = true;
                    break (b.mean, b.max);
                }
                it += 1;
                let rho_s: &[f32] = rho;
                let omega = self.relaxation;
                let correction = |i: usize| omega * deltas[i] * (rho_s[i] - rho0 - kept_at(i));
                // Restarted (no momentum for this correction) when the score rose.
                let beta = if last_score.is_some_and(|l| score > l) { 0.0 } else { self.momentum };
                last_score = Some(score);
                if self.momentum > 0.0 {
                    p.par_iter_mut().zip(p_prev.par_iter_mut()).enumerate().for_each(|(i, (pi, pp))| {
                        let next = (*pi + correction(i) + beta * (*pi - *pp)).max(0.0);
                        *pp = *pi;
                        *pi = next;
                    });
                } else {
                    p.par_iter_mut().enumerate().for_each(|(i, pi)| *pi = (*pi + correction(i)).max(0.0));
                }
                pressure_accel(p, rho_s, &mut a_p);
            };
            a.par_iter_mut().enumerate().for_each(|(i, ai)| *ai = a_np[i] + a_p[i]);
            // The walls' share of the final pressure acceleration, for `friction`'s normal load.
            let p_rho2: Vec<f32> = (0..n).into_par_iter().map(|i| p[i] / (rho[i] * rho[i])).collect();
            if let Some(w) = &walls {
                w.pressures_over_rho2(|f| p[f], true, rho0, &mut pb, None);
            }
            let a_wall: Vec<Vec3A> = (0..n)
                .into_par_iter()
                .map(|i| if pin.as_ref().is_some_and(|p| p[i]) { Vec3A::ZERO } else { wall(i, p_rho2[i], &pb) })
                .collect();
            // Reported: the predicted compression itself, including what the correction time leaves.
            let (mean, max) =
                if relax { crate::sph::solver::fluid_compression(rho, rho0, pin.as_deref()) } else { (mean, max) };
            self.gl = gl;
            (it, mean, max, diverged, start, a_wall, a_p)
        });
        write_vec3_column(lava, WALL_PRESSURE_ACCELERATION, &a_wall)?;
        write_vec3_column(lava, PRESSURE_ACCELERATION, &a_p)?;
        // The step is judged by its prediction (what the iterations control); the compression of the state it
        // starts from is what is reported, as the other solvers report theirs (see the module doc).
        let (start_mean, start_max) = start;
        let verdict = divergence_verdict(dt, iterations, diverged, self.divergence_dt_factor, ctx.scene);
        if let volcano_core::StepVerdict::Retry(shorter) = verdict {
            // Taken again from its start (the pipeline restores it): this attempt's error does not stop the run.
            return Ok(StageReport { iterations: Some(iterations), residual: Some(mean), ..Default::default() }
                .counter("predicted_density_error_max", max)
                .counter("diverged", 1.0)
                .verdict(verdict)
                .warning(format!(
                    "the pressure iterations diverged at dt = {:.3} ms: the step is taken again at {:.3} ms ({})",
                    dt * 1e3,
                    shorter * 1e3,
                    crate::sph::solver::limit_growth_note()
                )));
        }
        let report = density_report(mean, max, self.max_density_error, Some(iterations), || {
            format!(
                "after {iterations} iterations: the time step is too large (lower the CFL number or max_dt_s) or \
                 max_iterations too small"
            )
        })?;
        Ok(report
            .counter("density_error_mean", start_mean)
            .counter("density_error_max", start_max)
            .counter("predicted_density_error", mean)
            .counter("predicted_density_error_max", max)
            .counter("diverged", if diverged { 1.0 } else { 0.0 })
            .verdict(verdict))
    }
}

volcano_core::inventory::submit! {
    StageInfo {
        type_name: "pcisph",
        table2: Table2Column::None,
        summary: "PCISPH (Solenthaler and Pajarola 2009): predict-correct pressure iterations to a compression tolerance (eq 7)",
        params: Pcisph::PARAMS,
        example: "tolerance = 0.001",
    }
}
