//! What the pressure solvers (`wcsph`, `pcisph`, `dfsph`) share: the lava columns they borrow together, the
//! density summation over fluid and walls (eq 7), the wall density, the Laplacian viscosity of eq 2 and its
//! constant, the compression measures, the checks of iterative settings, the common accesses, the solid lava that
//! stays pinned, and the density-error report. A fourth solver starts from these.

use glam::Vec3A;
use rayon::prelude::*;
use volcano_core::kernel::{Kernel, kernel_sum};
use volcano_core::neighbors::{Grid, NEIGHBORS, NeighborList, Neighbors};
use volcano_core::reduce::map_reduce;
use volcano_core::stage::Access;
use volcano_core::{ParamProblem, Phase, SceneConfig, StageError, StageReport, StepVerdict, attrs, with_kernel};

/// The constant of the Laplacian viscosity, 2 (d + 2) nu with d = 3 (Monaghan 2005): what
/// [`laplacian_viscosity`] takes as `visc` for a kinematic viscosity `nu_m2_s`.
pub fn laplacian_viscosity_constant(nu_m2_s: f32) -> f32 {
    10.0 * nu_m2_s
}

/// The walls' share of the pressure acceleration of a fluid particle, m/s^2: the push of the ground (or any
/// boundary) through the pressure solver, written by every pressure solver and read by `friction` as the normal
/// load the walls carry (a particle in a resting layer is held by it, not by the collision stage).
pub const WALL_PRESSURE_ACCELERATION: volcano_core::AttrDef = volcano_core::AttrDef::scratch(
    "wall_pressure_acceleration",
    volcano_core::AttrKind::Vec3,
    "m/s^2",
    "the walls' share of the pressure acceleration (the ground's push), read by friction",
);

/// The pressure solver's acceleration of the step, m/s^2 (PCISPH's and WCSPH's pressure force, DFSPH's two
/// solvers' velocity change over dt): kept to the next step, where the implicit viscosity's `pressure_coupling`
/// enters it in its solve as the pressure to come, so that the viscous stress balances the pressure gradient
/// within the step instead of the pressure riding on the viscous solution as a plug. Checkpointed (a restart
/// continues bit for bit), not exported.
pub const PRESSURE_ACCELERATION: volcano_core::AttrDef = volcano_core::AttrDef::state(
    "pressure_acceleration",
    volcano_core::AttrKind::Vec3,
    "m/s^2",
    "the pressure solver's last acceleration (the implicit viscosity's pressure coupling)",
)
.exported(false);

/// Writes a solver's per-particle vectors (`a_p` into [`PRESSURE_ACCELERATION`], `a_wall` into
/// [`WALL_PRESSURE_ACCELERATION`]: one vector per lava particle) into their lava columns.
pub fn write_vec3_column(
    lava: &mut volcano_core::PhaseStore,
    attr: volcano_core::AttrDef,
    values: &[Vec3A],
) -> Result<(), StageError> {
    lava.vec3_mut(attr.name)?.copy_from_slice(values);
    Ok(())
}

/// The lava columns a pressure solver works on, borrowed together.
#[derive(Debug)]
pub struct FluidColumns<'a> {
    pub x: &'a [Vec3A],
    pub v: &'a [Vec3A],
    pub m: &'a [f32],
    pub rho: &'a mut [f32],
    pub p: &'a mut [f32],
    pub a: &'a mut [Vec3A],
}

impl<'a> FluidColumns<'a> {
    /// The attributes read (position, velocity, mass), in the order of [`FluidColumns::from_columns`].
    pub const READS: [&'static str; 3] = [attrs::POSITION.name, attrs::VELOCITY.name, attrs::MASS.name];
    /// The attributes written (density, pressure, acceleration), in that order.
    pub const WRITES: [&'static str; 3] = [attrs::DENSITY.name, attrs::PRESSURE.name, attrs::ACCELERATION.name];

    /// Borrows position, velocity and mass to read, density, pressure and acceleration to write.
    pub fn borrow(lava: &'a mut volcano_core::PhaseStore) -> Result<Self, StageError> {
        let (reads, writes) = lava.columns_split(Self::READS, Self::WRITES)?;
        Self::from_columns(reads, writes)
    }

    /// The same from columns borrowed by the caller (in the order of [`FluidColumns::READS`] and
    /// [`FluidColumns::WRITES`]), for solvers that borrow further lava columns in the same call.
    pub fn from_columns(
        reads: [&'a volcano_core::Column; 3],
        writes: [&'a mut volcano_core::Column; 3],
    ) -> Result<Self, StageError> {
        let kind_err = || StageError::Failed("lava column of an unexpected type".into());
        let ([x, v, m], [rho, p, a]) = (reads, writes);
        Ok(FluidColumns {
            x: x.as_vec3().ok_or_else(kind_err)?,
            v: v.as_vec3().ok_or_else(kind_err)?,
            m: m.as_f32().ok_or_else(kind_err)?,
            rho: rho.as_f32_mut().ok_or_else(kind_err)?,
            p: p.as_f32_mut().ok_or_else(kind_err)?,
            a: a.as_vec3_mut().ok_or_else(kind_err)?,
        })
    }
}

/// Density of each boundary particle from the wall alone: rho0 sum_b' V_b' W_bb' (itself included). Static.
pub fn wall_density(scene: &SceneConfig, x: &[Vec3A], vol: &[f32]) -> Result<Vec<f32>, StageError> {
    let h = scene.support_m();
    let rho0 = scene.rest_density_kg_m3();
    let grid = Grid::build(x, None, &scene.domain(), h).map_err(|e| StageError::Failed(format!("boundary: {e}")))?;
    let list = NeighborList::build(x, None, &grid, h, true);
    Ok(with_kernel!(scene.kernel, K => {
        let k = K::new(h);
        (0..x.len())
            .into_par_iter()
            .map(|b| {
                let own = vol[b] * k.w0();
                rho0 * list.of(b).iter().fold(own, |acc, &c| acc + vol[c as usize] * k.w((x[b] - x[c as usize]).length()))
            })
            .collect()
    }))
}

/// Density by summation (eq 7) over fluid and boundary neighbours.
pub fn density<K: Kernel>(
    k: &K,
    x: &[Vec3A],
    m: &[f32],
    nb: &Neighbors,
    boundary: Option<(&[Vec3A], &[f32])>,
    rho0: f32,
    out: &mut [f32],
) -> Result<(), StageError> {
    density_except(k, x, m, nb, boundary, rho0, out, None)
}

/// [`density`], leaving `out[i]` as it is for the rows with `skip[i]` (rows whose neighbourhood cannot have
/// changed since it was computed).
#[allow(clippy::too_many_arguments)]
pub fn density_except<K: Kernel>(
    k: &K,
    x: &[Vec3A],
    m: &[f32],
    nb: &Neighbors,
    boundary: Option<(&[Vec3A], &[f32])>,
    rho0: f32,
    out: &mut [f32],
    skip: Option<&[bool]>,
) -> Result<(), StageError> {
    let ll = nb.require(Phase::Lava, Phase::Lava)?;
    let lb = match boundary {
        Some(_) => Some(nb.require(Phase::Lava, Phase::Boundary)?),
        None => None,
    };
    let walls = lb.zip(boundary);
    out.par_iter_mut().enumerate().for_each(|(i, rho)| {
        if skip.is_some_and(|s| s[i]) {
            return;
        }
        *rho = particle_density(k, i, x, m, ll, walls, rho0);
    });
    Ok(())
}

/// The fluid-boundary lists with the boundary's positions and volumes.
pub type WallLists<'a> = (&'a NeighborList, (&'a [Vec3A], &'a [f32]));

/// The density of fluid particle `i` (eq 7): its own and its fluid neighbours' m W, then the walls' rho0 V_b W,
/// in row order.
#[inline]
pub fn particle_density<K: Kernel>(
    k: &K,
    i: usize,
    x: &[Vec3A],
    m: &[f32],
    ll: &NeighborList,
    walls: Option<WallLists<'_>>,
    rho0: f32,
) -> f32 {
    let xi = x[i];
    let r = kernel_sum(k, xi, x, ll.of(i), |j| m[j], m[i] * k.w0());
    match walls {
        Some((lb, (bx, bv))) => kernel_sum(k, xi, bx, lb.of(i), |b| rho0 * bv[b], r),
        None => r,
    }
}

/// Adds the standard SPH Laplacian viscosity (Monaghan 2005, the mu lap v term of eq 2) to `a`:
/// visc sum_j (m_j / rho_j) (v_ij . x_ij) / (|x_ij|^2 + 0.01 h^2) grad W_ij with visc = 2 (d + 2) nu.
#[allow(clippy::too_many_arguments)]
pub fn laplacian_viscosity<K: Kernel>(
    k: &K,
    x: &[Vec3A],
    v: &[Vec3A],
    m: &[f32],
    rho: &[f32],
    ll: &NeighborList,
    visc: f32,
    a: &mut [Vec3A],
) {
    let eps = 0.01 * k.h() * k.h();
    a.par_iter_mut().enumerate().for_each(|(i, ai)| {
        let mut acc = Vec3A::ZERO;
        for &j in ll.of(i) {
            let j = j as usize;
            let xij = x[i] - x[j];
            let vx = (v[i] - v[j]).dot(xij);
            acc += k.grad(xij) * (m[j] * visc * vx / (rho[j] * (xij.length_squared() + eps)));
        }
        *ai += acc;
    });
}

/// Mean and maximum of the positive relative density errors (compression), deterministic.
pub fn compression(rho: &[f32], rho0: f32) -> (f64, f64) {
    compression_by(rho.len(), |i| f64::from(rho[i]) / f64::from(rho0) - 1.0)
}

/// [`compression`] of the moving fluid only: pinned particles (solid lava, see [`pinned`]) are boundary, and a
/// pinned particle pressed into the wall or into other solid lava cannot be decompressed by any pressure; it
/// would hold an iterative solver at its maximum iterations every step (measured in the eruption: one trapped
/// solid particle at 8.2 % for 1.2 s of steps, 100 PCISPH iterations each).
pub fn fluid_compression(rho: &[f32], rho0: f32, pinned: Option<&[bool]>) -> (f64, f64) {
    fluid_compression_by(rho.len(), pinned, |i| f64::from(rho[i]) / f64::from(rho0) - 1.0)
}

/// [`compression_by`] over the particles that are not pinned (the mean is over those).
pub fn fluid_compression_by(n: usize, pinned: Option<&[bool]>, error: impl Fn(usize) -> f64 + Sync) -> (f64, f64) {
    let (sum, max, fluid) = positive_errors(n, pinned, error);
    let mean = sum / n.max(1) as f64;
    match pinned {
        Some(_) => (mean * n as f64 / fluid.max(1) as f64, max),
        None => (mean, max),
    }
}

/// Mean and maximum over `n` particles of the positive part of the relative density error `error(i)`
/// (deterministic); the maximum is NaN when any error is not finite.
pub fn compression_by(n: usize, error: impl Fn(usize) -> f64 + Sync) -> (f64, f64) {
    fluid_compression_by(n, None, error)
}

/// One pass over `n` particles: the sum and the maximum of the positive parts of `error(i)` (pinned particles
/// count 0; the maximum NaN when any error is not finite: f64::max would ignore it, and a blow-up must never be
/// reported as calm) and the particles not pinned. The sum and the maximum fold in [`map_reduce`]'s order, the
/// order of `sum_f64` and `max_f64`, so the result is theirs bit for bit. (Four passes before: a NaN scan, the
/// maximum, the sum and the count of the fluid; 6 ms of each PCISPH iteration at 1.26M lava.)
fn positive_errors(n: usize, pinned: Option<&[bool]>, error: impl Fn(usize) -> f64 + Sync) -> (f64, f64, usize) {
    let (sum, max, finite, fluid) = map_reduce(
        n,
        || (0.0f64, f64::NEG_INFINITY, true, 0usize),
        |(sum, max, finite, fluid), i| {
            if pinned.is_some_and(|p| p[i]) {
                return (sum + 0.0, max.max(0.0), finite, fluid);
            }
            let err = error(i);
            let e = err.max(0.0);
            (sum + e, max.max(e), finite && err.is_finite(), fluid + 1)
        },
        |a, b| (a.0 + b.0, a.1.max(b.1), a.2 && b.2, a.3 + b.3),
    );
    (sum, if finite { max.max(0.0) } else { f64::NAN }, fluid)
}

/// The compression a step starts with that the step leaves, per particle, for a correction time `tau_s` (the
/// iterative solvers' `correction_time_s`, see `pcisph`): when dt < tau, all but dt / tau of each particle's
/// density excess (rho - rho0)+, which the solver adds to its target rho0; an empty vector otherwise (the
/// target is rho0, bit for bit as without: x - 0 is x).
pub fn kept_compression(rho: &[f32], rho0: f32, dt: f32, tau_s: f32) -> Vec<f32> {
    if tau_s > dt {
        let f = 1.0 - dt / tau_s;
        rho.par_iter().map(|&r| (r - rho0).max(0.0) * f).collect()
    } else {
        Vec::new()
    }
}

/// `correction_time_s` must be a duration >= 0.
pub fn correction_time_checks(tau_s: f32) -> Vec<ParamProblem> {
    if tau_s.is_finite() && tau_s >= 0.0 {
        return Vec::new();
    }
    vec![ParamProblem { key: "correction_time_s", value: tau_s.to_string(), message: "must be >= 0".into() }]
}

/// Iterations within which a pressure solve counts as easy (half of the divergence guard's 20): only after
/// such steps does a limit left by a retried step grow back.
pub const EASY_ITERATIONS: u32 = 10;

/// What a retried step's warning says of the limit it leaves (both solvers'), from the constants that set it.
pub fn limit_growth_note() -> String {
    let percent = ((volcano_core::pipeline::STEP_LIMIT_GROWTH - 1.0) * 100.0).round();
    format!("the limit grows back {percent} % a step whose solve takes at most {EASY_ITERATIONS} iterations")
}

/// An iterative pressure solver's verdict on its step's length with `divergence_dt_factor` below 1, in the
/// manner of Ihmsen et al. 2010's adaptive time-stepping for PCISPH (the step follows how hard the density
/// error is to reach): a step whose iterations diverged is taken again with `factor` times its dt (while it is
/// above the policy's `min_dt_s`); one that needed more than [`EASY_ITERATIONS`] holds the limit a retry left;
/// others let it grow back ([`volcano_core::StepVerdict`]). Off (always `Fine`) at factor 1 or under a fixed step.
pub fn divergence_verdict(dt_s: f32, iterations: u32, diverged: bool, factor: f32, scene: &SceneConfig) -> StepVerdict {
    let volcano_core::scene::TimeStepPolicy::Cfl { min_dt_s, .. } = scene.time_step else {
        return StepVerdict::Fine;
    };
    if factor >= 1.0 {
        StepVerdict::Fine
    } else if diverged && dt_s > min_dt_s {
        StepVerdict::Retry((factor * dt_s).max(min_dt_s))
    } else if diverged || iterations > EASY_ITERATIONS {
        StepVerdict::Hold
    } else {
        StepVerdict::Fine
    }
}

/// The check of a solver's `divergence_dt_factor`: in (0, 1], and below 1 only with a step that can shorten.
pub fn divergence_dt_checks(factor: f32, scene: &SceneConfig) -> Vec<ParamProblem> {
    let key = "divergence_dt_factor";
    if !(factor > 0.0 && factor <= 1.0) {
        return vec![ParamProblem { key, value: factor.to_string(), message: "must be in (0, 1] (1: off)".into() }];
    }
    if factor < 1.0 && matches!(scene.time_step, volcano_core::scene::TimeStepPolicy::Fixed { .. }) {
        return vec![ParamProblem {
            key,
            value: factor.to_string(),
            message: "shortens the time step after a diverged step, which needs scene.time_step's policy \"cfl\" \
                      (a fixed step cannot shorten): set the policy or leave this at 1"
                .into(),
        }];
    }
    Vec::new()
}

/// Range checks of the settings the iterative solvers (PCISPH, DFSPH) share.
pub fn iterative_checks(
    tolerance: f32,
    max_tolerance: f32,
    min_iterations: u32,
    max_iterations: u32,
    kinematic_viscosity_m2_s: f32,
    max_density_error: f32,
) -> Vec<ParamProblem> {
    let mut p = Vec::new();
    let mut bad = |ok: bool, key: &'static str, v: String, m: &str| {
        if !ok {
            p.push(ParamProblem { key, value: v, message: m.into() });
        }
    };
    bad(tolerance.is_finite() && tolerance > 0.0, "tolerance", tolerance.to_string(), "must be > 0");
    bad(
        max_tolerance.is_finite() && max_tolerance >= tolerance,
        "max_tolerance",
        max_tolerance.to_string(),
        "must be >= tolerance",
    );
    bad(
        min_iterations >= 1 && min_iterations <= max_iterations,
        "min_iterations",
        min_iterations.to_string(),
        "must be in 1..=max_iterations",
    );
    bad(
        kinematic_viscosity_m2_s.is_finite() && kinematic_viscosity_m2_s >= 0.0,
        "kinematic_viscosity_m2_s",
        kinematic_viscosity_m2_s.to_string(),
        "must be >= 0",
    );
    bad(
        max_density_error.is_finite() && max_density_error > 0.0,
        "max_density_error",
        max_density_error.to_string(),
        "must be > 0",
    );
    p
}

/// What every pressure solver reads: the fluid's positions, velocities and masses, the walls and the
/// neighbour lists.
pub fn solver_reads() -> Vec<Access> {
    vec![
        Access::read(Phase::Lava, attrs::POSITION),
        Access::read(Phase::Lava, attrs::VELOCITY),
        Access::read(Phase::Lava, attrs::MASS),
        Access::read(Phase::Boundary, attrs::POSITION),
        Access::read(Phase::Boundary, attrs::VOLUME),
        Access::read_resource(NEIGHBORS),
    ]
}

/// The accesses of an iterative (incompressible) solver, PCISPH or DFSPH: [`solver_reads`], the other forces'
/// acceleration (read for the prediction), density, pressure and the acceleration written, `lava.state` when
/// solid lava is pinned, and the solver's own columns.
pub fn iterative_solver_accesses(solid_lava: bool, own: &[volcano_core::AttrDef]) -> Vec<Access> {
    let mut v = solver_reads();
    v.extend([
        Access::read(Phase::Lava, attrs::ACCELERATION),
        Access::write(Phase::Lava, attrs::DENSITY),
        Access::write(Phase::Lava, attrs::PRESSURE),
        Access::write(Phase::Lava, attrs::ACCELERATION),
        Access::write(Phase::Lava, WALL_PRESSURE_ACCELERATION),
        Access::write(Phase::Lava, PRESSURE_ACCELERATION),
    ]);
    v.extend(own.iter().map(|&a| Access::write(Phase::Lava, a)));
    if solid_lava {
        v.push(Access::read(Phase::Lava, attrs::STATE));
    }
    v
}

/// Solid lava (Algorithm 1) held in place: per particle whether it is pinned, when `solid_lava` is on (the
/// solvers then read `lava.state`). A pinned particle keeps its position in the solver's prediction and gets no
/// velocity change, but it is in every density sum and its own pressure pushes the fluid: solid lava acts as a
/// rigid boundary with pressure, and the integrator (`skip_solid`) keeps it still.
pub fn pinned(lava: &volcano_core::PhaseStore, solid_lava: bool) -> Result<Option<Vec<bool>>, StageError> {
    if !solid_lava {
        return Ok(None);
    }
    let s = lava.u8(attrs::STATE.name)?;
    Ok(Some(s.par_iter().map(|&s| attrs::is_solid(s)).collect()))
}

/// The pinned particles whose fluid neighbours are all pinned too (inside a crust or a solid flow): nothing
/// near them moves within a step, so their density at the step's predicted positions is the one at its start.
pub fn inert(pinned: &[bool], ll: &NeighborList) -> Vec<bool> {
    (0..pinned.len()).into_par_iter().map(|i| pinned[i] && ll.of(i).iter().all(|&j| pinned[j as usize])).collect()
}

/// A pressure solver's step report: the mean compression as residual, mean and max as counters. A maximum
/// above `limit` (or NaN) is an instability, explained by `hint`.
pub fn density_report(
    mean: f64,
    max: f64,
    limit: f32,
    iterations: Option<u32>,
    hint: impl FnOnce() -> String,
) -> Result<StageReport, StageError> {
    if !max.is_finite() || max > f64::from(limit) {
        return Err(StageError::Unstable {
            quantity: "max density error".into(),
            value: max,
            reason: format!("above max_density_error = {limit}: {}", hint()),
        });
    }
    Ok(StageReport { iterations, residual: Some(mean), ..Default::default() }
        .counter("density_error_mean", mean)
        .counter("density_error_max", max))
}

/// The memory estimate of an iterative pressure solver (PCISPH, DFSPH): `per_particle` bytes of vectors per
/// lava particle, the fluid pairs' gradient data of the step (`pair_bytes` a pair and 8 a row: resident when
/// the stage keeps their storage between steps, `keeps_pairs`), and the wall extrapolation's transposed lists
/// and weights (16 bytes a wall pair, with the sort's keys).
pub fn iterative_solver_memory(
    m: &volcano_core::memory::MemoryInputs<'_>,
    per_particle: u64,
    pair_bytes: u64,
    keeps_pairs: bool,
) -> Vec<volcano_core::memory::MemoryItem> {
    use volcano_core::memory::{MemoryItem, list_bytes};
    let n = m.count(Phase::Lava);
    let pairs = list_bytes(n, m.pairs(Phase::Lava, Phase::Lava), pair_bytes);
    let walls = if m.count(Phase::Boundary) > 0 { m.pairs(Phase::Lava, Phase::Boundary) } else { 0 };
    let step = per_particle * n + 16 * walls;
    if keeps_pairs {
        vec![MemoryItem::resident("pair gradients", pairs), MemoryItem::scratch("solve", step)]
    } else {
        vec![MemoryItem::scratch("solve", pairs + step)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The compression's one pass gives the four passes' mean and maximum bit for bit, with and without pinned
    /// rows, and a non-finite error still makes the maximum NaN (unless its row is pinned).
    #[test]
    fn the_one_pass_compression_is_the_four_pass_one_bit_for_bit() {
        use volcano_core::reduce::{max_f64, sum_f64};
        // The form it replaced: a NaN scan, the maximum, the sum (each over the pinned rows' 0), the fluid count.
        let four_pass = |n: usize, pin: Option<&[bool]>, error: &(dyn Fn(usize) -> f64 + Sync)| {
            let err = |i: usize| if pin.is_some_and(|p| p[i]) { 0.0 } else { error(i) };
            let e = |i: usize| err(i).max(0.0);
            let nan = (0..n).any(|i| !err(i).is_finite());
            let max = if nan { f64::NAN } else { max_f64(n, e).max(0.0) };
            let mean = sum_f64(n, e) / n.max(1) as f64;
            let fluid = (0..n).filter(|&i| !pin.is_some_and(|p| p[i])).count();
            (if pin.is_some() { mean * n as f64 / fluid.max(1) as f64 } else { mean }, max)
        };
        // Several of map_reduce's chunks, irregular errors of both signs, a quarter of the rows pinned.
        let n = 3 * volcano_core::reduce::CHUNK + 77;
        let rho: Vec<f32> =
            (0..n).map(|i| 1000.0 + 30.0 * ((i as f32) * 0.37).sin() * ((i % 13) as f32 / 13.0)).collect();
        let pin: Vec<bool> = (0..n).map(|i| i % 4 == 1).collect();
        let error = |i: usize| f64::from(rho[i]) / 1000.0 - 1.0;
        for p in [None, Some(pin.as_slice())] {
            let (a, b) = (fluid_compression_by(n, p, error), four_pass(n, p, &error));
            assert_eq!((a.0.to_bits(), a.1.to_bits()), (b.0.to_bits(), b.1.to_bits()), "{a:?} {b:?}");
        }
        // A non-finite error makes the maximum NaN, unless its row is pinned (pinned rows count 0).
        let bad = |i: usize| {
            if i == 4097 {
                f64::INFINITY
            } else if i == 5 {
                f64::NAN
            } else {
                error(i)
            }
        };
        assert!(fluid_compression_by(n, None, bad).1.is_nan());
        let pin_bad: Vec<bool> = (0..n).map(|i| i == 5 || i == 4097).collect();
        let calm = fluid_compression_by(n, Some(&pin_bad), bad);
        assert!(calm.1.is_finite() && calm.0.is_finite(), "{calm:?}");
        assert_eq!(calm, four_pass(n, Some(&pin_bad), &bad));
    }

    /// The retry warnings' note reads the limit's growth and the easy iterations as whole numbers.
    #[test]
    fn the_limit_growth_note_names_the_constants() {
        assert_eq!(limit_growth_note(), "the limit grows back 10 % a step whose solve takes at most 10 iterations");
    }

    /// A pinned (solid) particle pressed into the wall counts neither in the mean nor in the maximum of the
    /// fluid's compression, and the mean is over the fluid particles.
    #[test]
    fn pinned_particles_are_left_out_of_the_fluid_compression() {
        let rho = [1000.0, 1010.0, 990.0, 1082.0];
        let all = compression(&rho, 1000.0);
        assert!((all.1 - 0.082).abs() < 1e-6 && (all.0 - 0.092 / 4.0).abs() < 1e-6, "{all:?}");
        let pin = [false, false, false, true];
        let fluid = fluid_compression(&rho, 1000.0, Some(&pin));
        assert!((fluid.1 - 0.01).abs() < 1e-6, "{fluid:?}");
        assert!((fluid.0 - 0.01 / 3.0).abs() < 1e-6, "{fluid:?}");
        assert_eq!(fluid_compression(&rho, 1000.0, None), all);
    }
}
