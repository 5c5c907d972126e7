//! Smoke dynamics (the paper's section 3.1 and 4.3): smoke is SPH with buoyancy and a turbulent driving force,
//! without viscosity; here it also carries a temperature and feels the air it moves through.
//!
//! * Density rho_i = sum_j m_j W_ij over smoke neighbours (the paper's eq 1 for rho), and a gas pressure
//!   p_i = B max(rho_i / rho0 - 1, 0): smoke that crowds pushes itself apart, thin smoke does not pull together.
//!   The pressure acceleration is eq 2's -sum_j m_j (p_i / rho_i^2 + p_j / rho_j^2) grad W_ij, antisymmetric
//!   in a pair, so it moves no momentum in or out of the smoke.
//! * Buoyancy from the smoke's temperature T_i (Boussinesq): -g beta (T_i - T_air), with the scene's one
//!   buoyancy law (`scene.smoke_buoyancy_1_k` = beta, default 1 / T_air, an ideal gas; `scene.air_temperature_k`
//!   = T_air), the same that `smoke_emitter` gives at birth (eq 11). It is the net lift of hot smoke in the air
//!   it displaces: do not add a gravity stage for smoke. Smoke colder than the air sinks.
//! * Cooling: the smoke mixes with the air and relaxes toward its temperature with the time constant
//!   `cooling_time_s` (Newton's law, integrated exactly over the step: T_air + (T - T_air) e^(-dt / t_c)).
//! * Drag toward the air at rest with the time constant `drag_time_s`, integrated exactly over the step for
//!   any dt (the acceleration -v (1 - e^(-dt / t_d)) / dt). Hot smoke at constant temperature reaches the
//!   terminal velocity |g| beta (T - T_air) t_d; with cooling its speed peaks and falls (tested against the
//!   solution of dv/dt = A e^(-t / t_c) - v / t_d in `tests/smoke.rs`).
//! * Turbulence: vorticity confinement (Fedkiw et al. 2001; Macklin et al. 2014 use it for their smoke): the
//!   SPH vorticity omega_i = sum_j V_j grad W_ij x (v_j - v_i), the gradient of its magnitude
//!   eta_i = sum_j V_j (|omega_j| - |omega_i|) grad W_ij, N = eta / |eta|, and the acceleration
//!   epsilon h (N x omega_i): it feeds the small swirls that numerical diffusion would damp.
//!
//! Smoke needs its own neighbour lists: add ["smoke", "smoke"] to the neighbor_search stage's pairs (and
//! ["smoke", "boundary"] for a `collision` stage with `phase = "smoke"`, which keeps it out of the mountain).
//! The lifetime and deletion are the `lifetime` stage's; the time integration `symplectic_euler` with
//! `phase = "smoke"`.
//!
//! Reports the smoke's mean compression (positive density error), mean vorticity magnitude, and its mean
//! and largest temperature.
//!
//! Accesses: reads `smoke.position`, `smoke.velocity`, `smoke.mass`, the resource `neighbors`; reads and writes
//! `smoke.temperature`; writes `smoke.density`, `smoke.pressure`; accumulates `smoke.acceleration`.

use glam::Vec3A;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use volcano_core::kernel::Kernel;
use volcano_core::neighbors::{NEIGHBORS, Neighbors};
use volcano_core::reduce::{max_f64, sum_f64};
use volcano_core::stage::{Access, StageInfo, Table2Column};
use volcano_core::{ParamProblem, Phase, SceneConfig, Stage, StageError, StageReport, StepContext, attrs, with_kernel};

/// `type = "smoke_dynamics"`.
#[volcano_core::stage_params]
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SmokeDynamics {
    /// Rest density of smoke, kg/m^3.
    #[param(unit = "kg/m^3", default = 1.2)]
    pub rest_density_kg_m3: f32,
    /// B of the gas pressure p = B max(rho / rho0 - 1, 0), Pa.
    #[param(unit = "Pa", default = 5.0)]
    pub stiffness_pa: f32,
    /// Time constant of the smoke's cooling toward the air temperature, s (`inf`: it keeps its temperature).
    #[param(unit = "s", default = 1.0)]
    pub cooling_time_s: f32,
    /// Time constant of the drag toward the air at rest, s (`inf`: no drag).
    #[param(unit = "s", default = 0.5)]
    pub drag_time_s: f32,
    /// epsilon of the vorticity confinement (0 switches it off), 1.
    #[param(unit = "1", default = 0.3)]
    pub vorticity_epsilon: f32,
}

#[typetag::serde(name = "smoke_dynamics")]
impl Stage for SmokeDynamics {
    fn accesses(&self) -> Vec<Access> {
        vec![
            Access::read(Phase::Smoke, attrs::POSITION),
            Access::read(Phase::Smoke, attrs::VELOCITY),
            Access::read(Phase::Smoke, attrs::MASS),
            Access::read(Phase::Smoke, attrs::TEMPERATURE),
            Access::write(Phase::Smoke, attrs::TEMPERATURE),
            Access::read_resource(NEIGHBORS),
            Access::write(Phase::Smoke, attrs::DENSITY),
            Access::write(Phase::Smoke, attrs::PRESSURE),
            Access::accumulate(Phase::Smoke, attrs::ACCELERATION),
        ]
    }

    fn validate(&self, _scene: &SceneConfig) -> Vec<ParamProblem> {
        let mut p = Vec::new();
        let mut bad = |ok: bool, key: &'static str, value: f32, message: &str| {
            if !ok {
                p.push(ParamProblem { key, value: value.to_string(), message: message.into() });
            }
        };
        let pos = |v: f32| v.is_finite() && v > 0.0;
        bad(pos(self.rest_density_kg_m3), "rest_density_kg_m3", self.rest_density_kg_m3, "must be > 0");
        bad(
            self.stiffness_pa.is_finite() && self.stiffness_pa >= 0.0,
            "stiffness_pa",
            self.stiffness_pa,
            "must be >= 0",
        );
        bad(self.cooling_time_s > 0.0, "cooling_time_s", self.cooling_time_s, "must be > 0 s (inf: no cooling)");
        bad(self.drag_time_s > 0.0, "drag_time_s", self.drag_time_s, "must be > 0 s (inf: no drag)");
        bad(
            self.vorticity_epsilon.is_finite() && self.vorticity_epsilon >= 0.0,
            "vorticity_epsilon",
            self.vorticity_epsilon,
            "must be >= 0",
        );
        p
    }

    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        let h = ctx.scene.support_m();
        let (lift_per_k, t_air) = (ctx.scene.smoke_lift_per_k(), ctx.scene.air_temperature_k);
        let dt = ctx.dt_s;
        // Exact relaxation factors over the step (1 - e^(-dt / t); 0 for an infinite time constant).
        let relax = |t: f32| -(-dt / t).exp_m1();
        let (drag, cool) = (relax(self.drag_time_s) / dt, relax(self.cooling_time_s));
        let (rho0, b, eps) = (self.rest_density_kg_m3, self.stiffness_pa, self.vorticity_epsilon * h);
        let smoke = ctx.store.phase_mut(Phase::Smoke);
        let n = smoke.len();
        if n == 0 {
            return Ok(StageReport::default());
        }
        let nb = ctx.resources.get::<Neighbors>(NEIGHBORS)?;
        let ss = nb.require(Phase::Smoke, Phase::Smoke)?;
        let x = smoke.vec3(attrs::POSITION.name)?.to_vec();
        let v = smoke.vec3(attrs::VELOCITY.name)?.to_vec();
        let m = smoke.f32(attrs::MASS.name)?.to_vec();
        let temp = smoke.f32(attrs::TEMPERATURE.name)?;
        let (rho, p, acc, omega_mean) = with_kernel!(ctx.scene.kernel, K => {
            let k = K::new(h);
            let rho: Vec<f32> = (0..n)
                .into_par_iter()
                .map(|i| m[i] * k.w0() + ss.of(i).iter().map(|&j| m[j as usize] * k.w((x[i] - x[j as usize]).length())).sum::<f32>())
                .collect();
            let p: Vec<f32> = rho.par_iter().map(|&r| b * (r / rho0 - 1.0).max(0.0)).collect();
            let omega: Vec<Vec3A> = if eps > 0.0 {
                (0..n)
                    .into_par_iter()
                    .map(|i| {
                        ss.of(i).iter().fold(Vec3A::ZERO, |w, &j| {
                            let j = j as usize;
                            w + k.grad(x[i] - x[j]).cross(v[j] - v[i]) * (m[j] / rho[j])
                        })
                    })
                    .collect()
            } else {
                Vec::new()
            };
            // |omega| once per particle, not once per pair.
            let omega_len: Vec<f32> = omega.par_iter().map(|w| w.length()).collect();
            let acc: Vec<Vec3A> = (0..n)
                .into_par_iter()
                .map(|i| {
                    let pi = p[i] / (rho[i] * rho[i]);
                    let mut a = lift_per_k * (temp[i] - t_air) - v[i] * drag;
                    let mut eta = Vec3A::ZERO;
                    for &j in ss.of(i) {
                        let j = j as usize;
                        let gw = k.grad(x[i] - x[j]);
                        a -= gw * (m[j] * (pi + p[j] / (rho[j] * rho[j])));
                        if eps > 0.0 {
                            eta += gw * ((m[j] / rho[j]) * (omega_len[j] - omega_len[i]));
                        }
                    }
                    if eps > 0.0 && eta.length_squared() > 0.0 {
                        a += eta.normalize().cross(omega[i]) * eps;
                    }
                    a
                })
                .collect();
            let omega_mean =
                if omega.is_empty() { 0.0 } else { sum_f64(n, |i| f64::from(omega_len[i])) / n as f64 };
            (rho, p, acc, omega_mean)
        });
        let compression = sum_f64(n, |i| f64::from((rho[i] / rho0 - 1.0).max(0.0))) / n as f64;
        let temp = smoke.f32_mut(attrs::TEMPERATURE.name)?;
        temp.par_iter_mut().for_each(|t| *t -= (*t - t_air) * cool);
        let t_mean = sum_f64(n, |i| f64::from(temp[i])) / n as f64;
        let t_max = max_f64(n, |i| f64::from(temp[i]));
        smoke.f32_mut(attrs::DENSITY.name)?.copy_from_slice(&rho);
        smoke.f32_mut(attrs::PRESSURE.name)?.copy_from_slice(&p);
        let a = smoke.vec3_mut(attrs::ACCELERATION.name)?;
        a.par_iter_mut().zip(&acc).for_each(|(a, d)| *a += *d);
        Ok(StageReport::default()
            .counter("density_error_mean", compression)
            .counter("vorticity_mean_1_s", omega_mean)
            .counter("temperature_mean_k", t_mean)
            .counter("temperature_max_k", t_max))
    }
}

volcano_core::inventory::submit! {
    StageInfo {
        type_name: "smoke_dynamics",
        table2: Table2Column::None,
        summary: "smoke SPH: density, gas pressure, Boussinesq buoyancy, cooling, drag, vorticity confinement (sec 4.3)",
        params: SmokeDynamics::PARAMS,
        example: "cooling_time_s = 1.0\ndrag_time_s = 0.5",
    }
}
