//! Emitter: a nozzle (a vent) that emits particles into a phase through a disc, layer after layer, so that the
//! emitted particles keep the scene spacing along the jet. Emission follows a schedule of [start, stop] pulses
//! (an intermittent eruption); particles get the jet velocity, mass rest_density * spacing^3 and optionally a
//! temperature.
//!
//! With `clearance = true` a layer is only placed where no particle of the phase lies within 0.8 spacings of
//! it (a vent under a pool of its own lava would otherwise stack particles into the pool and blow it apart);
//! the layers a blocked vent misses are dropped, so a blocked vent erupts less. Reported as `blocked_layers`.
//!
//! Accesses: emits `<phase>.position`, `.velocity`, `.mass` (and `.temperature` when set); reads
//! `<phase>.position` with `clearance`. New particles join the store at the step boundary.

use glam::Vec3A;
use serde::{Deserialize, Serialize};
use volcano_core::memory::Inserted;
use volcano_core::stage::{Access, StageInfo, Table2Column};
use volcano_core::{ParamProblem, Phase, SceneConfig, Stage, StageError, StageReport, StepContext, attrs};

/// `type = "emitter"`.
#[volcano_core::stage_params]
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Emitter {
    /// lava or smoke
    #[param(unit = "", default = Phase::Lava)]
    pub phase: Phase,
    /// Centre of the nozzle disc, m.
    #[param(unit = "m")]
    pub center_m: [f32; 3],
    /// Jet direction (normalised here).
    #[param(unit = "1")]
    pub direction: [f32; 3],
    /// Nozzle radius, m.
    #[param(unit = "m")]
    pub radius_m: f32,
    /// Jet speed, m/s.
    #[param(unit = "m/s")]
    pub speed_m_s: f32,
    /// Emission pulses as [start_s, stop_s] pairs, s.
    #[param(unit = "s", default = vec![[0.0, f64::MAX]])]
    pub pulses_s: Vec<[f64; 2]>,
    /// Temperature of emitted particles, K.
    #[param(unit = "K", default)]
    pub temperature_k: Option<f32>,
    /// Place a layer only where it does not overlap particles of the phase.
    #[param(unit = "", default)]
    pub clearance: bool,
    /// Layers emitted so far in the current pulse and that pulse's index (hidden state, checkpointed through
    /// `save_state`).
    #[serde(skip)]
    layers_emitted: u64,
    #[serde(skip)]
    pulse: Option<usize>,
}

/// The emitter's hidden state in checkpoints.
#[derive(Serialize, Deserialize)]
struct EmitterState {
    layers_emitted: u64,
    pulse: Option<usize>,
}

impl Emitter {
    fn basis(&self) -> (Vec3A, Vec3A, Vec3A) {
        let n = Vec3A::from_array(self.direction).normalize();
        let (e1, e2) = volcano_core::block::orthonormal_basis(n);
        (n, e1, e2)
    }

    /// Offsets of one layer: a square lattice at the spacing clipped to the disc.
    pub fn layer_offsets(&self, spacing_m: f32) -> Vec<(f32, f32)> {
        let m = (self.radius_m / spacing_m).floor() as i32;
        let mut out = Vec::new();
        for i in -m..=m {
            for j in -m..=m {
                let (u, v) = (i as f32 * spacing_m, j as f32 * spacing_m);
                if u * u + v * v <= self.radius_m * self.radius_m * (1.0 + 1e-5) {
                    out.push((u, v));
                }
            }
        }
        out
    }

    /// The index of the pulse active at time `t`, if any.
    fn active(&self, t: f64) -> Option<usize> {
        self.pulses_s.iter().position(|[a, b]| t >= *a && t < *b)
    }
}

#[typetag::serde(name = "emitter")]
impl Stage for Emitter {
    fn save_state(&self) -> serde_json::Value {
        serde_json::json!(EmitterState { layers_emitted: self.layers_emitted, pulse: self.pulse })
    }

    fn load_state(&mut self, state: &serde_json::Value) -> Result<(), StageError> {
        let s = EmitterState::deserialize(state).map_err(|e| StageError::Failed(format!("emitter state: {e}")))?;
        (self.layers_emitted, self.pulse) = (s.layers_emitted, s.pulse);
        Ok(())
    }

    fn accesses(&self) -> Vec<Access> {
        let mut v = vec![
            Access::emit(self.phase, attrs::POSITION),
            Access::emit(self.phase, attrs::VELOCITY),
            Access::emit(self.phase, attrs::MASS),
        ];
        if self.temperature_k.is_some() {
            v.push(Access::emit(self.phase, attrs::TEMPERATURE));
        }
        if self.clearance {
            v.push(Access::read(self.phase, attrs::POSITION));
        }
        v
    }

    /// Every layer of every pulse from `from_s` to the run's end: (stop - start) * speed / spacing layers a
    /// pulse (one more for the first), each of the disc's lattice points; a pulse under way at `from_s` (a
    /// resumed run) counts from there.
    fn max_inserted(&self, scene: &SceneConfig, from_s: f64) -> Option<(Phase, Inserted)> {
        let spacing = scene.spacing_m;
        if !(spacing > 0.0 && self.speed_m_s.is_finite() && self.radius_m.is_finite()) {
            return None;
        }
        // The disc's lattice points row by row (as `layer_offsets` places them, without allocating them).
        let m = (self.radius_m / spacing).floor().min(1e7) as i64;
        let r2 = f64::from(self.radius_m * self.radius_m) * (1.0 + 1e-5);
        let per_layer: f64 = (-m..=m)
            .map(|i| {
                let u = i as f64 * f64::from(spacing);
                let half = ((r2 - u * u).max(0.0).sqrt() / f64::from(spacing)).floor().min(m as f64);
                2.0 * half + 1.0
            })
            .sum();
        let layers: f64 = self
            .pulses_s
            .iter()
            .map(|&[start, stop]| {
                let d = stop.min(scene.end_time_s) - start.max(0.0).max(from_s);
                if d >= 0.0 { (d * f64::from(self.speed_m_s) / f64::from(spacing)).floor() + 1.0 } else { 0.0 }
            })
            .sum();
        Some((self.phase, Inserted::Adds((per_layer * layers).min(u64::MAX as f64) as u64)))
    }

    fn validate(&self, scene: &SceneConfig) -> Vec<ParamProblem> {
        let mut p = Vec::new();
        let mut bad = |ok: bool, key: &'static str, value: String, message: &str| {
            if !ok {
                p.push(ParamProblem { key, value, message: message.into() });
            }
        };
        bad(self.phase != Phase::Boundary, "phase", "\"boundary\"".into(), "boundary particles are placed by blocks");
        let d = Vec3A::from_array(self.direction);
        bad(
            d.is_finite() && d.length() > 1e-6,
            "direction",
            format!("{:?}", self.direction),
            "must be a finite non-zero vector",
        );
        bad(
            self.radius_m.is_finite() && self.radius_m >= 0.0,
            "radius_m",
            self.radius_m.to_string(),
            "must be a finite length >= 0",
        );
        bad(
            self.speed_m_s.is_finite() && self.speed_m_s > 0.0,
            "speed_m_s",
            self.speed_m_s.to_string(),
            "must be > 0 (a jet that does not move cannot emit spaced layers)",
        );
        bad(
            self.pulses_s.iter().all(|[a, b]| a.is_finite() && b > a && *a >= 0.0),
            "pulses_s",
            format!("{:?}", self.pulses_s),
            "every pulse must be [start_s, stop_s] with 0 <= start_s < stop_s",
        );
        if let Some(t) = self.temperature_k {
            bad(
                t > 0.0 && t <= volcano_core::scene::MAX_TEMPERATURE_K,
                "temperature_k",
                t.to_string(),
                "must be a temperature in (0, 1e4] K",
            );
        }
        let c = Vec3A::from_array(self.center_m);
        bad(
            scene.domain().contains(c),
            "center_m",
            format!("{:?}", self.center_m),
            "the nozzle lies outside the domain",
        );
        p
    }

    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        let Some(pulse) = self.active(ctx.time_s) else {
            self.pulse = None;
            return Ok(StageReport::default().counter("emitted", 0.0));
        };
        if self.pulse != Some(pulse) {
            self.pulse = Some(pulse);
            self.layers_emitted = 0;
        }
        let [start, stop] = self.pulses_s[pulse];
        let s = f64::from(ctx.scene.spacing_m);
        let speed = f64::from(self.speed_m_s);
        // Layer k (1-based) leaves the nozzle at start + k s / speed; count them in f64 from the pulse start so
        // the emitted total is exact whatever the time step. The f32 time step drifts by about 1e-7 relative:
        // a layer due within 1e-4 of a layer spacing counts as due.
        let t1 = ctx.time_s + f64::from(ctx.dt_s);
        let due = ((t1.min(stop) - start) * speed / s + 1e-4).floor().max(0.0) as u64;
        let (n, e1, e2) = self.basis();
        let offsets = self.layer_offsets(ctx.scene.spacing_m);
        let c = Vec3A::from_array(self.center_m);
        let vel = n * self.speed_m_s;
        let mass = ctx.scene.rest_density_kg_m3() * ctx.scene.particle_volume_m3();
        // The particles near the nozzle: the slab the layers of this step occupy, widened by the clearance.
        let clear = 0.8 * ctx.scene.spacing_m;
        let reach = self.radius_m + clear;
        let depth = self.speed_m_s * ctx.dt_s + clear;
        let near: Vec<Vec3A> = if self.clearance && due > self.layers_emitted {
            use rayon::prelude::*;
            let x = ctx.store.phase(self.phase).vec3(attrs::POSITION.name)?;
            x.par_iter()
                .filter(|p| {
                    let d = **p - c;
                    let along = d.dot(n);
                    along > -clear && along < depth && (d - n * along).length_squared() < reach * reach
                })
                .copied()
                .collect()
        } else {
            Vec::new()
        };
        let staging = ctx.store.staging(ctx.changes, self.phase);
        let mut emitted = 0usize;
        let mut blocked = 0u64;
        for k in self.layers_emitted + 1..=due {
            // Place the layer where it is at the end of the step.
            let travelled = (speed * (t1 - (start + k as f64 * s / speed))).max(0.0) as f32;
            let base = c + n * travelled;
            if offsets.iter().any(|(u, v)| {
                let q = base + e1 * *u + e2 * *v;
                near.iter().any(|p| p.distance_squared(q) < clear * clear)
            }) {
                blocked += due - k + 1;
                break;
            }
            let r = staging.push_default(offsets.len());
            let x = staging.vec3_mut(attrs::POSITION.name)?;
            for (j, (u, v)) in offsets.iter().enumerate() {
                x[r.start + j] = base + e1 * *u + e2 * *v;
            }
            staging.vec3_mut(attrs::VELOCITY.name)?[r.clone()].fill(vel);
            staging.f32_mut(attrs::MASS.name)?[r.clone()].fill(mass);
            if let Some(t) = self.temperature_k {
                staging.f32_mut(attrs::TEMPERATURE.name)?[r.clone()].fill(t);
            }
            emitted += r.len();
        }
        self.layers_emitted = self.layers_emitted.max(due);
        Ok(StageReport::default().counter("emitted", emitted as f64).counter("blocked_layers", blocked as f64))
    }
}

volcano_core::inventory::submit! {
    StageInfo {
        type_name: "emitter",
        table2: Table2Column::None,
        summary: "nozzle emitting layers of particles at the scene spacing on a schedule of pulses",
        params: Emitter::PARAMS,
        example: "center_m = [0.0, 0.0, 0.0]\ndirection = [0.0, 1.0, 0.0]\nradius_m = 0.05\nspeed_m_s = 1.0",
    }
}
