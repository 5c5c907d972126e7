//! Smoke emission from hot lava (the paper's section 4.3, eq 10-11): every fluid lava particle whose state
//! carries the smoke bit (T >= T_smoke, set by `state_transition`) emits smoke particles uniformly in a
//! cylinder around its position and velocity. With v_hat = v_i / |v_i| and (e1, e2) spanning the plane normal to
//! it, three uniform random numbers X_r, X_theta, X_h from the stage's seeded stream give
//!
//!   x_s = x_i + r cos(theta) e1 + r sin(theta) e2 + d v_hat,   r = R sqrt(X_r), theta = 2 pi X_theta,
//!                                                               d = |v_i| dt X_h        (eq 10)
//!   v_s = alpha (v_i + c (r cos(theta) e1 + r sin(theta) e2)) + (F_buo / m_s) dt         (eq 11)
//!
//! Eq 11 as printed adds the radial offset (m) to a velocity; the rate `spread_1_s` = c (1/s, default 1) makes
//! the units explicit and reproduces the printed formula at its default. The smoke is born at the temperature
//! T_i of its lava particle, and F_buo / m_s is the buoyant acceleration of smoke at that temperature, the
//! scene's one buoyancy law that `smoke_dynamics` applies afterwards: -g beta (T_i - T_air) (Boussinesq;
//! `scene.smoke_buoyancy_1_k` = beta, `scene.air_temperature_k` = T_air). A lava particle at rest emits with
//! v_hat pointing up (against gravity; +y without it) and d = 0.
//!
//! Rates: each hot particle emits `rate_hz` smoke particles per second on average (floor(rate dt + U) per
//! step, U uniform), and no emission takes the smoke count past `max_smoke`. Emission runs over the lava
//! particles in row order with one random stream, so the same pipeline, seed and thread count give the same
//! smoke. Smoke particles get mass `smoke_density_kg_m3` x spacing^3 and join the store at the step boundary.
//!
//! Reports `emitted` and `hot_particles` (lava particles that could emit).
//!
//! Accesses: reads `lava.position`, `lava.velocity`, `lava.state`, `lava.temperature`; emits `smoke.position`,
//! `smoke.velocity`, `smoke.mass`, `smoke.temperature`.

use glam::Vec3A;
use rand::RngExt;
use serde::{Deserialize, Serialize};
use volcano_core::memory::Inserted;
use volcano_core::stage::{Access, StageInfo, Table2Column};
use volcano_core::{ParamProblem, Phase, SceneConfig, Stage, StageError, StageReport, StepContext, attrs};

/// `type = "smoke_emitter"`.
#[volcano_core::stage_params]
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SmokeEmitter {
    /// Cylinder radius R, m (default: the scene spacing).
    #[param(unit = "m", default)]
    pub radius_m: Option<f32>,
    /// alpha of eq 11, 1.
    #[param(unit = "1", default = 0.5)]
    pub alpha: f32,
    /// c of eq 11: the radial offset's share of the initial velocity, 1/s.
    #[param(unit = "1/s", default = 1.0)]
    pub spread_1_s: f32,
    /// Mean smoke particles per second emitted by each hot lava particle, 1/s.
    #[param(unit = "1/s", default = 20.0)]
    pub rate_hz: f32,
    /// Smoke particles at most (the global cap).
    #[param(unit = "1", default = 200_000)]
    pub max_smoke: usize,
    /// Smoke particle mass = this x spacing^3, kg/m^3.
    #[param(unit = "kg/m^3", default = 1.2)]
    pub smoke_density_kg_m3: f32,
}

/// The frame of eq 10 for a particle moving with `v`: (v_hat, e1, e2, |v|); `up` when it is at rest.
fn frame(v: Vec3A, up: Vec3A) -> (Vec3A, Vec3A, Vec3A, f32) {
    let speed = v.length();
    let n = if speed > 1e-6 { v / speed } else { up };
    let (e1, e2) = volcano_core::block::orthonormal_basis(n);
    (n, e1, e2, if speed > 1e-6 { speed } else { 0.0 })
}

#[typetag::serde(name = "smoke_emitter")]
impl Stage for SmokeEmitter {
    fn accesses(&self) -> Vec<Access> {
        vec![
            Access::read(Phase::Lava, attrs::POSITION),
            Access::read(Phase::Lava, attrs::VELOCITY),
            Access::read(Phase::Lava, attrs::STATE),
            Access::read(Phase::Lava, attrs::TEMPERATURE),
            Access::emit(Phase::Smoke, attrs::POSITION),
            Access::emit(Phase::Smoke, attrs::VELOCITY),
            Access::emit(Phase::Smoke, attrs::MASS),
            Access::emit(Phase::Smoke, attrs::TEMPERATURE),
        ]
    }

    /// At most `max_smoke` smoke particles at a time (expired ones are removed, so this bounds the count).
    fn max_inserted(&self, _scene: &SceneConfig, _from_s: f64) -> Option<(Phase, Inserted)> {
        Some((Phase::Smoke, Inserted::UpTo(self.max_smoke as u64)))
    }

    fn validate(&self, _scene: &SceneConfig) -> Vec<ParamProblem> {
        let mut p = Vec::new();
        let mut bad = |ok: bool, key: &'static str, value: f32, message: &str| {
            if !ok {
                p.push(ParamProblem { key, value: value.to_string(), message: message.into() });
            }
        };
        if let Some(r) = self.radius_m {
            bad(r.is_finite() && r > 0.0, "radius_m", r, "must be > 0");
        }
        bad(self.alpha.is_finite() && self.alpha > 0.0, "alpha", self.alpha, "must be > 0 (eq 11)");
        bad(self.spread_1_s.is_finite() && self.spread_1_s >= 0.0, "spread_1_s", self.spread_1_s, "must be >= 0");
        bad(self.rate_hz.is_finite() && self.rate_hz >= 0.0, "rate_hz", self.rate_hz, "must be >= 0");
        bad(
            self.smoke_density_kg_m3.is_finite() && self.smoke_density_kg_m3 > 0.0,
            "smoke_density_kg_m3",
            self.smoke_density_kg_m3,
            "must be > 0",
        );
        p
    }

    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        let dt = ctx.dt_s;
        let r_max = self.radius_m.unwrap_or(ctx.scene.spacing_m);
        let g = ctx.scene.gravity();
        let up = if g.length() > 0.0 { -g.normalize() } else { Vec3A::Y };
        let (lift_per_k, t_air) = (ctx.scene.smoke_lift_per_k() * dt, ctx.scene.air_temperature_k);
        let mass = self.smoke_density_kg_m3 * ctx.scene.particle_volume_m3();
        let existing = ctx.store.phase(Phase::Smoke).len();
        let lava = ctx.store.phase(Phase::Lava);
        let x = lava.vec3(attrs::POSITION.name)?;
        let v = lava.vec3(attrs::VELOCITY.name)?;
        let st = lava.u8(attrs::STATE.name)?;
        let tl = lava.f32(attrs::TEMPERATURE.name)?;
        let expected = f64::from(self.rate_hz) * f64::from(dt);
        let mut pos = Vec::new();
        let mut vel = Vec::new();
        let mut temp = Vec::new();
        let mut hot = 0usize;
        for i in 0..x.len() {
            if st[i] & attrs::STATE_SMOKE == 0 || attrs::is_solid(st[i]) {
                continue;
            }
            hot += 1;
            let u: f64 = ctx.rng.random();
            let count = (expected + u).floor() as usize;
            let room = self.max_smoke.saturating_sub(existing + pos.len());
            let (n, e1, e2, speed) = frame(v[i], up);
            let buoyant = lift_per_k * (tl[i] - t_air);
            for _ in 0..count.min(room) {
                let (xr, xt, xh): (f32, f32, f32) = (ctx.rng.random(), ctx.rng.random(), ctx.rng.random());
                let r = r_max * xr.sqrt();
                let theta = std::f32::consts::TAU * xt;
                let radial = e1 * (r * theta.cos()) + e2 * (r * theta.sin());
                pos.push(x[i] + radial + n * (speed * dt * xh));
                vel.push((v[i] + radial * self.spread_1_s) * self.alpha + buoyant);
                temp.push(tl[i]);
            }
        }
        if !pos.is_empty() {
            let staging = ctx.store.staging(ctx.changes, Phase::Smoke);
            let rows = staging.push_default(pos.len());
            staging.vec3_mut(attrs::POSITION.name)?[rows.clone()].copy_from_slice(&pos);
            staging.vec3_mut(attrs::VELOCITY.name)?[rows.clone()].copy_from_slice(&vel);
            staging.f32_mut(attrs::MASS.name)?[rows.clone()].fill(mass);
            staging.f32_mut(attrs::TEMPERATURE.name)?[rows].copy_from_slice(&temp);
        }
        Ok(StageReport::default().counter("emitted", pos.len() as f64).counter("hot_particles", hot as f64))
    }
}

volcano_core::inventory::submit! {
    StageInfo {
        type_name: "smoke_emitter",
        table2: Table2Column::None,
        summary: "smoke from hot fluid lava in a cylinder around its velocity (eq 10-11), rate-limited and capped",
        params: SmokeEmitter::PARAMS,
        example: "rate_hz = 20.0\nalpha = 0.5",
    }
}
