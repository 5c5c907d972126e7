//! Scene statistics per output frame: counts per phase and state, max speed, density error, temperature range,
//! energy. Only what the scene has: a dam break reports no temperature. Reductions accumulate in f64.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::attr::attrs;
use crate::phase::Phase;
use crate::reduce::{map_reduce, max_f64, sum_f64};
use crate::scene::SceneConfig;
use crate::store::ParticleStore;

/// Statistics of one frame.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct SceneStats {
    pub time_s: f64,
    pub step: u64,
    /// Particle count per phase.
    pub counts: BTreeMap<String, u64>,
    /// Lava count per state (fluid / solid) when the scene has a state column.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub lava_states: BTreeMap<String, u64>,
    pub max_speed_m_s: f64,
    /// Mean speed per moving phase (lava, smoke) with particles, m/s.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub mean_speed_m_s: BTreeMap<String, f64>,
    /// Mean of the positive relative density errors (compression) of lava, when it has a density column.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub density_error_mean: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub density_error_max: Option<f64>,
    /// Temperature range per phase that has a temperature column, K.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub temperature_min_k: BTreeMap<String, f64>,
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub temperature_max_k: BTreeMap<String, f64>,
    /// Kinetic energy of moving phases, J.
    pub kinetic_energy_j: f64,
    /// Gravitational potential energy relative to the origin, J.
    pub potential_energy_j: f64,
    /// Scene-specific statistics added by stages (e.g. `front_x_m`).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub extra: BTreeMap<String, f64>,
}

impl SceneStats {
    pub fn compute(store: &ParticleStore, scene: &SceneConfig, time_s: f64, step: u64) -> Self {
        let mut s = SceneStats { time_s, step, ..Default::default() };
        let g = scene.gravity();
        for p in store.phases() {
            s.counts.insert(p.phase().name().into(), p.len() as u64);
            if let Ok(t) = p.f32(attrs::TEMPERATURE.name)
                && !t.is_empty()
            {
                let lo = -max_f64(t.len(), |i| -f64::from(t[i]));
                let hi = max_f64(t.len(), |i| f64::from(t[i]));
                s.temperature_min_k.insert(p.phase().name().into(), lo);
                s.temperature_max_k.insert(p.phase().name().into(), hi);
            }
            if p.phase() == Phase::Boundary {
                continue;
            }
            let (Ok(v), Ok(m), Ok(x)) =
                (p.vec3(attrs::VELOCITY.name), p.f32(attrs::MASS.name), p.vec3(attrs::POSITION.name))
            else {
                continue;
            };
            let (ke, pe, vmax, vsum) = map_reduce(
                p.len(),
                || (0.0f64, 0.0f64, 0.0f64, 0.0f64),
                |(ke, pe, vm, vs), i| {
                    let m = f64::from(m[i]);
                    let v2 = f64::from(v[i].length_squared());
                    (ke + 0.5 * m * v2, pe - m * f64::from(g.dot(x[i])), vm.max(v2), vs + v2.sqrt())
                },
                |a, b| (a.0 + b.0, a.1 + b.1, a.2.max(b.2), a.3 + b.3),
            );
            if !p.is_empty() {
                s.mean_speed_m_s.insert(p.phase().name().into(), vsum / p.len() as f64);
            }
            s.kinetic_energy_j += ke;
            s.potential_energy_j += pe;
            s.max_speed_m_s = s.max_speed_m_s.max(vmax.sqrt());
        }
        let lava = store.phase(Phase::Lava);
        if let Ok(st) = lava.u8(attrs::STATE.name) {
            let solid = st.iter().filter(|&&x| attrs::is_solid(x)).count() as u64;
            s.lava_states.insert("solid".into(), solid);
            s.lava_states.insert("fluid".into(), st.len() as u64 - solid);
        }
        if let Ok(rho) = lava.f32(attrs::DENSITY.name)
            && !rho.is_empty()
        {
            let rho0 = f64::from(scene.rest_density_kg_m3());
            let err = |i: usize| (f64::from(rho[i]) / rho0 - 1.0).max(0.0);
            let (sum, max) = (sum_f64(rho.len(), err), max_f64(rho.len(), err));
            s.density_error_mean = Some(sum / rho.len() as f64);
            s.density_error_max = Some(max);
        }
        s
    }

    /// Total mechanical energy, J.
    pub fn mechanical_energy_j(&self) -> f64 {
        self.kinetic_energy_j + self.potential_energy_j
    }
}
