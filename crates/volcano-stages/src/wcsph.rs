//! Weakly compressible SPH (Becker and Teschner 2007): density by summation over fluid and boundary
//! neighbours (the paper's eq 7, boundary particles weighted by their volume V_b from `boundary_volume`), the Tait
//! equation p = B ((rho / rho0)^gamma - 1) clamped at 0 (free surface), the symmetric pressure acceleration
//! (the -grad p / rho term of eq 2), Monaghan's artificial viscosity and optionally a physical kinematic
//! viscosity in the standard Laplacian form (the mu lap v term of eq 2).
//!
//! Boundary particles act as pinned SPH particles of mass rho0 V_b: each gets its own density (its wall
//! neighbours, computed once, plus the fluid around it) and Tait pressure, and the pair force is the same
//! symmetric term as between fluid particles, -m_b (p_i / rho_i^2 + p_b / rho_b^2) grad W_ib. This is the
//! gradient of the system's internal energy with the wall particles held in place, so walls do no net work
//! (energy is conserved), and the wall pushes back with the local fluid pressure (hydrostatics come out right).
//! Two alternatives were measured and rejected: Akinci's one-sided term -m_b (p_i / rho_i^2) grad W_ib treats the
//! wall as fluid at zero pressure, so the fluid sinks into it (bottom pressure 16 % high in the hydrostatic
//! test); the "mirrored" term with p_b = p_i is not the gradient of anything and fed 46 % extra energy into the
//! dam break.
//!
//! Time integration is a separate stage (`symplectic_euler`); the time step comes from the scene
//! (for WCSPH keep dt below the acoustic limit 0.4 spacing / c with c = sqrt(gamma B / rho0); the spacing is the
//! cubic spline's smoothing length, half its support).
//!
//! Reports the density error (compression only, relative to rho0) every step: mean as the residual and
//! `density_error_mean` / `density_error_max` counters. A maximum above `max_density_error` (or NaN) stops the
//! run as unstable.
//!
//! Accesses: reads `lava.position`, `lava.velocity`, `lava.mass`, `boundary.position`, `boundary.volume`, the
//! resource `neighbors`; writes `lava.density`, `lava.pressure`, `boundary.density`, `boundary.pressure`;
//! accumulates `lava.acceleration`.

use glam::Vec3A;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use volcano_core::kernel::Kernel;
use volcano_core::neighbors::{Grid, NEIGHBORS, NeighborList, Neighbors};
use volcano_core::reduce::{max_f64, sum_f64};
use volcano_core::stage::{Access, ParamInfo, SetupContext, StageInfo};
use volcano_core::{ParamProblem, Phase, SceneConfig, Stage, StageError, StageReport, StepContext, attrs, with_kernel};

fn stiffness() -> f32 {
    50_000.0
}
fn seven() -> f32 {
    7.0
}
fn alpha() -> f32 {
    0.02
}
fn half() -> f32 {
    0.5
}

/// `type = "wcsph"`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Wcsph {
    /// Tait stiffness B, Pa.
    #[serde(default = "stiffness")]
    pub stiffness_pa: f32,
    /// Tait exponent gamma.
    #[serde(default = "seven")]
    pub exponent: f32,
    /// Monaghan artificial viscosity alpha (dimensionless); 0 disables it.
    #[serde(default = "alpha")]
    pub viscosity_alpha: f32,
    /// Physical kinematic viscosity nu of the standard SPH Laplacian form (Monaghan 2005):
    /// a_i += 2 (d + 2) nu sum_j (m_j / rho_j) (v_ij . x_ij) / (|x_ij|^2 + 0.01 h^2) grad W_ij, m^2/s; 0 disables it.
    #[serde(default)]
    pub kinematic_viscosity_m2_s: f32,
    /// Stop as unstable when the largest relative compression exceeds this (0.5 = 50 %).
    #[serde(default = "half")]
    pub max_density_error: f32,
    /// Density of each boundary particle from its wall neighbours alone (static), kg/m^3.
    #[serde(skip)]
    wall_density: Vec<f32>,
}

impl Wcsph {
    /// Speed of sound of the Tait equation, m/s.
    pub fn speed_of_sound(&self, rho0: f32) -> f32 {
        (self.exponent * self.stiffness_pa / rho0).sqrt()
    }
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
    /// The attribute names, in the order of [`FluidColumns::from_columns`].
    pub const NAMES: [&'static str; 6] = [
        attrs::POSITION.name,
        attrs::VELOCITY.name,
        attrs::MASS.name,
        attrs::DENSITY.name,
        attrs::PRESSURE.name,
        attrs::ACCELERATION.name,
    ];

    /// Borrows position, velocity and mass to read, density, pressure and acceleration to write.
    pub fn borrow(lava: &'a mut volcano_core::PhaseStore) -> Result<Self, StageError> {
        Self::from_columns(lava.columns_mut(Self::NAMES)?)
    }

    /// The same from columns borrowed by the caller (in the order of [`FluidColumns::NAMES`]), for solvers that
    /// borrow further lava columns in the same call.
    pub fn from_columns(cols: [&'a mut volcano_core::Column; 6]) -> Result<Self, StageError> {
        let kind_err = || StageError::Failed("lava column of an unexpected type".into());
        let [x, v, m, rho, p, a] = cols;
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
    let rho0 = scene.rest_density_kg_m3;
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
    let ll = nb.require(Phase::Lava, Phase::Lava)?;
    let lb = match boundary {
        Some(_) => Some(nb.require(Phase::Lava, Phase::Boundary)?),
        None => None,
    };
    out.par_iter_mut().enumerate().for_each(|(i, rho)| {
        let xi = x[i];
        let mut r = m[i] * k.w0();
        for &j in ll.of(i) {
            r += m[j as usize] * k.w((xi - x[j as usize]).length());
        }
        if let (Some(lb), Some((bx, bv))) = (lb, boundary) {
            for &b in lb.of(i) {
                r += rho0 * bv[b as usize] * k.w((xi - bx[b as usize]).length());
            }
        }
        *rho = r;
    });
    Ok(())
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
    let Some(pin) = pinned else {
        return compression_by(n, error);
    };
    let fluid = pin.par_iter().filter(|p| !**p).count();
    let (mean, max) = compression_by(n, |i| if pin[i] { 0.0 } else { error(i) });
    (mean * n as f64 / fluid.max(1) as f64, max)
}

/// Mean and maximum over `n` particles of the positive part of the relative density error `error(i)`
/// (deterministic); the maximum is NaN when any error is not finite.
pub fn compression_by(n: usize, error: impl Fn(usize) -> f64 + Sync) -> (f64, f64) {
    let e = |i: usize| error(i).max(0.0);
    // max_f64 ignores NaN through f64::max; catch it explicitly so a blow-up is never reported as calm.
    let nan = (0..n).into_par_iter().any(|i| !error(i).is_finite());
    let max = if nan { f64::NAN } else { max_f64(n, e).max(0.0) };
    (sum_f64(n, e) / n.max(1) as f64, max)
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
    Ok(StageReport { iterations, residual: Some(mean), counters: Default::default() }
        .counter("density_error_mean", mean)
        .counter("density_error_max", max))
}

#[typetag::serde(name = "wcsph")]
impl Stage for Wcsph {
    fn accesses(&self) -> Vec<Access> {
        let mut v = solver_reads();
        v.extend([
            Access::write(Phase::Lava, attrs::DENSITY),
            Access::write(Phase::Lava, attrs::PRESSURE),
            Access::write(Phase::Boundary, attrs::DENSITY),
            Access::write(Phase::Boundary, attrs::PRESSURE),
            Access::accumulate(Phase::Lava, attrs::ACCELERATION),
        ]);
        v
    }

    fn validate(&self, _scene: &SceneConfig) -> Vec<ParamProblem> {
        let mut p = Vec::new();
        let mut bad = |ok: bool, key: &'static str, v: f32, m: &str| {
            if !ok {
                p.push(ParamProblem { key, value: v.to_string(), message: m.into() });
            }
        };
        bad(self.stiffness_pa.is_finite() && self.stiffness_pa > 0.0, "stiffness_pa", self.stiffness_pa, "must be > 0");
        bad(self.exponent.is_finite() && self.exponent >= 1.0, "exponent", self.exponent, "must be >= 1");
        bad(
            self.viscosity_alpha.is_finite() && self.viscosity_alpha >= 0.0,
            "viscosity_alpha",
            self.viscosity_alpha,
            "must be >= 0",
        );
        bad(
            self.max_density_error.is_finite() && self.max_density_error > 0.0,
            "max_density_error",
            self.max_density_error,
            "must be > 0",
        );
        p
    }

    fn prepare(&mut self, ctx: &mut SetupContext<'_>) -> Result<(), StageError> {
        let b = ctx.store.phase(Phase::Boundary);
        self.wall_density = wall_density(ctx.scene, b.vec3(attrs::POSITION.name)?, b.f32(attrs::VOLUME.name)?)?;
        Ok(())
    }

    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        let rho0 = ctx.scene.rest_density_kg_m3;
        let h = ctx.scene.support_m();
        let c = self.speed_of_sound(rho0);
        let (stiff, gamma, alpha) = (self.stiffness_pa, self.exponent, self.viscosity_alpha);
        // 2 (d + 2) nu with d = 3.
        let visc = 10.0 * self.kinematic_viscosity_m2_s;
        // Tait EOS; the usual integer exponent (7) by multiplications, far cheaper than powf.
        let int_gamma = (gamma.fract() == 0.0 && (1.0..=16.0).contains(&gamma)).then_some(gamma as i32);
        let eos = move |r: f32| {
            let q = r / rho0;
            let qg = match int_gamma {
                Some(n) => q.powi(n),
                None => q.powf(gamma),
            };
            (stiff * (qg - 1.0)).max(0.0)
        };
        let nb = ctx.resources.get::<Neighbors>(NEIGHBORS)?;
        let [lava, boundary, _] = ctx.store.phases_mut();
        if self.wall_density.len() != boundary.len() {
            self.wall_density =
                wall_density(ctx.scene, boundary.vec3(attrs::POSITION.name)?, boundary.f32(attrs::VOLUME.name)?)?;
        }
        let kind_err = || StageError::Failed("column of an unexpected type".into());
        let [bx, bv, brho, bp] = boundary.columns_mut([
            attrs::POSITION.name,
            attrs::VOLUME.name,
            attrs::DENSITY.name,
            attrs::PRESSURE.name,
        ])?;
        let bx = bx.as_vec3().ok_or_else(kind_err)?;
        let bv = bv.as_f32().ok_or_else(kind_err)?;
        let brho = brho.as_f32_mut().ok_or_else(kind_err)?;
        let bp = bp.as_f32_mut().ok_or_else(kind_err)?;
        let bnd = (!bx.is_empty()).then_some((bx, bv));
        let FluidColumns { x, v, m, rho, p, a } = FluidColumns::borrow(lava)?;
        let wall = &self.wall_density;
        let (mean, max) = with_kernel!(ctx.scene.kernel, K => {
            let k = K::new(h);
            density(&k, x, m, nb, bnd, rho0, rho)?;
            let rho: &[f32] = rho;
            p.par_iter_mut().enumerate().for_each(|(i, p)| *p = eos(rho[i]));
            let p: &[f32] = p;
            let ll = nb.require(Phase::Lava, Phase::Lava)?;
            let lb = if bnd.is_some() { Some(nb.require(Phase::Lava, Phase::Boundary)?) } else { None };
            // Boundary particles as pinned SPH particles: wall part plus the fluid around them.
            if let Some(lb) = lb {
                let bl = lb.transpose(bx.len());
                brho.par_iter_mut().zip(bp.par_iter_mut()).enumerate().for_each(|(b, (r, pb))| {
                    let fluid: f32 = bl.of(b).iter().map(|&i| m[i as usize] * k.w((bx[b] - x[i as usize]).length())).sum();
                    *r = wall[b] + fluid;
                    *pb = eos(*r);
                });
            }
            let (brho, bp): (&[f32], &[f32]) = (brho, bp);
            // Per-particle factors of the pair terms, computed once instead of per pair.
            let p_rho2: Vec<f32> = (0..rho.len()).into_par_iter().map(|i| p[i] / (rho[i] * rho[i])).collect();
            let inv_rho: Vec<f32> = rho.par_iter().map(|r| 1.0 / r).collect();
            let bp_rho2: Vec<f32> = (0..brho.len()).into_par_iter().map(|b| bp[b] / (brho[b] * brho[b])).collect();
            a.par_iter_mut().enumerate().for_each(|(i, ai)| {
                let (xi, vi) = (x[i], v[i]);
                let pi = p_rho2[i];
                let mut acc = Vec3A::ZERO;
                for &j in ll.of(i) {
                    let j = j as usize;
                    let xij = xi - x[j];
                    let g = k.grad(xij);
                    let pj = p_rho2[j];
                    let mut term = pi + pj;
                    let vx = (vi - v[j]).dot(xij);
                    let r2h = xij.length_squared() + 0.01 * h * h;
                    if alpha > 0.0 && vx < 0.0 {
                        let rho_bar = 0.5 * (rho[i] + rho[j]);
                        term += -alpha * c * h * vx / (rho_bar * r2h);
                    }
                    // Laplacian viscosity: -visc (v_ij . x_ij) / (rho_j r2h) enters with the same -m_j grad W.
                    term -= visc * vx * inv_rho[j] / r2h;
                    acc -= g * (m[j] * term);
                }
                if let (Some(lb), Some((bx, bv))) = (lb, bnd) {
                    for &b in lb.of(i) {
                        let b = b as usize;
                        let term = pi + bp_rho2[b];
                        acc -= k.grad(xi - bx[b]) * (rho0 * bv[b] * term);
                    }
                }
                *ai += acc;
            });
            compression(rho, rho0)
        });
        let spacing = ctx.scene.spacing_m;
        density_report(mean, max, self.max_density_error, None, || {
            format!(
                "the time step is too large for the stiffness (dt should stay below the acoustic limit \
                 0.4 spacing / c = {:.2e} s) or the fluid is compressed against a wall",
                0.4 * spacing / c
            )
        })
    }
}

volcano_core::inventory::submit! {
    StageInfo {
        type_name: "wcsph",
        summary: "weakly compressible SPH: density (eq 7), Tait pressure, pressure force (eq 2), artificial viscosity",
        params: &[
            ParamInfo { name: "stiffness_pa", unit: "Pa", default: Some("50000"), doc: "Tait stiffness B" },
            ParamInfo { name: "exponent", unit: "1", default: Some("7"), doc: "Tait exponent gamma" },
            ParamInfo { name: "viscosity_alpha", unit: "1", default: Some("0.02"), doc: "Monaghan artificial viscosity alpha" },
            ParamInfo { name: "max_density_error", unit: "1", default: Some("0.5"), doc: "stop as unstable above this compression" },
            ParamInfo { name: "kinematic_viscosity_m2_s", unit: "m^2/s", default: Some("0"), doc: "physical viscosity nu (Laplacian form)" },
        ],
        example: "stiffness_pa = 50000.0",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
