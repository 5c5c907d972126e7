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
//! resource `neighbors`; writes `lava.density`, `lava.pressure`, `boundary.density`, `boundary.pressure`, the
//! pressure force's part of the acceleration alone (`lava.pressure_acceleration`, without the artificial and
//! Laplacian viscosity: the implicit viscosity's pressure coupling reads it in the next step) and the walls'
//! share of it (`lava.wall_pressure_acceleration`, for friction); accumulates `lava.acceleration`.

use glam::Vec3A;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use volcano_core::kernel::Kernel;
use volcano_core::neighbors::{NEIGHBORS, Neighbors};
use volcano_core::stage::{Access, SetupContext, StageInfo, Table2Column};
use volcano_core::{ParamProblem, Phase, SceneConfig, Stage, StageError, StageReport, StepContext, attrs, with_kernel};

use crate::sph::solver::{
    FluidColumns, PRESSURE_ACCELERATION, WALL_PRESSURE_ACCELERATION, compression, density, density_report,
    laplacian_viscosity_constant, solver_reads, wall_density, write_vec3_column,
};

/// `type = "wcsph"`.
#[volcano_core::stage_params]
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Wcsph {
    /// Tait stiffness B, Pa.
    #[param(unit = "Pa", default = 50_000.0)]
    pub stiffness_pa: f32,
    /// Tait exponent gamma.
    #[param(unit = "1", default = 7.0)]
    pub exponent: f32,
    /// Monaghan artificial viscosity alpha (dimensionless); 0 disables it.
    #[param(unit = "1", default = 0.02)]
    pub viscosity_alpha: f32,
    /// Physical kinematic viscosity nu of the standard SPH Laplacian form (Monaghan 2005):
    /// a_i += 2 (d + 2) nu sum_j (m_j / rho_j) (v_ij . x_ij) / (|x_ij|^2 + 0.01 h^2) grad W_ij, m^2/s; 0 disables it.
    #[param(unit = "m^2/s", default)]
    pub kinematic_viscosity_m2_s: f32,
    /// Stop as unstable when the largest relative compression exceeds this (0.5 = 50 %).
    #[param(unit = "1", default = 0.5)]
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
            Access::write(Phase::Lava, WALL_PRESSURE_ACCELERATION),
            Access::write(Phase::Lava, PRESSURE_ACCELERATION),
        ]);
        v
    }

    /// The walls' own density (kept), the transposed wall lists over the whole boundary and 64 bytes of
    /// vectors per lava particle.
    fn memory(&self, m: &volcano_core::memory::MemoryInputs<'_>) -> Vec<volcano_core::memory::MemoryItem> {
        use volcano_core::memory::{MemoryItem, list_bytes};
        let (n, nb) = (m.count(Phase::Lava), m.count(Phase::Boundary));
        let walls = if nb > 0 { m.pairs(Phase::Lava, Phase::Boundary) } else { 0 };
        vec![
            MemoryItem::resident("wall density", 4 * nb),
            MemoryItem::scratch("pressure forces", list_bytes(nb, walls, 4) + 12 * nb + 64 * n),
        ]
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
        let rho0 = ctx.scene.rest_density_kg_m3();
        let h = ctx.scene.support_m();
        let c = self.speed_of_sound(rho0);
        let (stiff, gamma, alpha) = (self.stiffness_pa, self.exponent, self.viscosity_alpha);
        let visc = laplacian_viscosity_constant(self.kinematic_viscosity_m2_s);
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
        let ([bx, bv], [brho, bp]) = boundary
            .columns_split([attrs::POSITION.name, attrs::VOLUME.name], [attrs::DENSITY.name, attrs::PRESSURE.name])?;
        let bx = bx.as_vec3().ok_or_else(kind_err)?;
        let bv = bv.as_f32().ok_or_else(kind_err)?;
        let brho = brho.as_f32_mut().ok_or_else(kind_err)?;
        let bp = bp.as_f32_mut().ok_or_else(kind_err)?;
        let bnd = (!bx.is_empty()).then_some((bx, bv));
        let FluidColumns { x, v, m, rho, p, a } = FluidColumns::borrow(lava)?;
        let wall = &self.wall_density;
        let mut a_wall = vec![Vec3A::ZERO; x.len()];
        let mut a_p = vec![Vec3A::ZERO; x.len()];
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
            let out = a.par_iter_mut().zip(a_wall.par_iter_mut()).zip(a_p.par_iter_mut());
            out.enumerate().for_each(|(i, ((ai, awi), api))| {
                let (xi, vi) = (x[i], v[i]);
                let pi = p_rho2[i];
                let mut acc = Vec3A::ZERO;
                // The pressure force alone (no artificial or Laplacian viscosity), summed beside the total.
                let mut pressure = Vec3A::ZERO;
                for &j in ll.of(i) {
                    let j = j as usize;
                    let xij = xi - x[j];
                    let g = k.grad(xij);
                    let pj = p_rho2[j];
                    pressure -= g * (m[j] * (pi + pj));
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
                // The walls' share is summed beside the total, which keeps its order of summation.
                let mut wall = Vec3A::ZERO;
                if let (Some(lb), Some((bx, bv))) = (lb, bnd) {
                    for &b in lb.of(i) {
                        let b = b as usize;
                        let term = pi + bp_rho2[b];
                        let f = k.grad(xi - bx[b]) * (rho0 * bv[b] * term);
                        acc -= f;
                        wall -= f;
                    }
                }
                *awi = wall;
                *api = pressure + wall;
                *ai += acc;
            });
            compression(rho, rho0)
        });
        write_vec3_column(lava, WALL_PRESSURE_ACCELERATION, &a_wall)?;
        write_vec3_column(lava, PRESSURE_ACCELERATION, &a_p)?;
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
        table2: Table2Column::None,
        summary: "weakly compressible SPH: density (eq 7), Tait pressure, pressure force (eq 2), artificial viscosity",
        params: Wcsph::PARAMS,
        example: "stiffness_pa = 50000.0",
    }
}
