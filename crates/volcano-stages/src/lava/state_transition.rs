//! State transition of lava with hysteresis (the paper's Algorithm 1, section 3.4): a fluid particle turns
//! solid at T <= `solidify_k`, a solid one melts at T >= `melt_k` (> `solidify_k`); in the band between, a
//! particle keeps its previous state and its thermal diffusivity k is interpolated linearly between the solid
//! and the liquid values (k_solid at or below T_solidify, k_liquid at or above T_melt). The smoke bit of the
//! state is set while T >= `smoke_k`, for the smoke emitter.
//!
//! Solid particles are held in place by `symplectic_euler` with `skip_solid = true` and act as a rigid
//! boundary for the fluid through the pressure solver's density sums. A particle that starts in the band
//! starts fluid (the state column's default).
//!
//! Place it before `heat` in the file: heat reads the conductivities this stage writes (after it, the first
//! step would read the column's default 0).
//!
//! Logs every output frame `lava_fluid`, `lava_intermediate` and `lava_solid` in the statistics. Reports per
//! step: `fluid`, `intermediate` and `solid` particle counts (intermediate: in the band, of either
//! state; the three add up to the lava count), `solid_total` (every solid particle), `solidified` and `melted`
//! (transitions in this step), `smoke_flagged`.
//!
//! Accesses: reads `lava.temperature`; writes `lava.state`, `lava.conductivity`.

use serde::{Deserialize, Serialize};
use volcano_core::material::{unset_error, unset_problem};
use volcano_core::reduce::{map_reduce, update_chunks2};
use volcano_core::stage::{Access, StageInfo, Table2Column};
use volcano_core::{
    ParamProblem, ParticleStore, Phase, SceneConfig, Stage, StageError, StageReport, StepContext, attrs,
};

/// `type = "state_transition"`.
#[volcano_core::stage_params]
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateTransition {
    /// T_solidify: fluid lava at or below it turns solid, K.
    #[param(unit = "K")]
    pub solidify_k: f32,
    /// T_melt: solid lava at or above it turns fluid, K (> solidify_k).
    #[param(unit = "K")]
    pub melt_k: f32,
    /// T_smoke: fluid lava at or above it may emit smoke, K.
    #[param(unit = "K", default)]
    pub smoke_k: Option<f32>,
    /// Thermal diffusivity of fluid lava (at or above T_melt), m^2/s; without it the scene material's melt
    /// diffusivity k / (rho c).
    #[param(unit = "m^2/s", default)]
    pub liquid_conductivity_m2_s: Option<f32>,
    /// Thermal diffusivity of solid lava (at or below T_solidify), m^2/s; without it the scene material's.
    #[param(unit = "m^2/s", default)]
    pub solid_conductivity_m2_s: Option<f32>,
}

/// The liquid and solid diffusivities of Algorithm 1, m^2/s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Diffusivities {
    pub liquid_m2_s: f32,
    pub solid_m2_s: f32,
}

impl StateTransition {
    /// The stage's diffusivities: its own, else the scene material's; the key missing without either.
    pub fn diffusivities(&self, scene: &SceneConfig) -> Result<Diffusivities, &'static str> {
        let m = scene.material_properties();
        let liquid = self.liquid_conductivity_m2_s.or(m.map(|m| m.melt_diffusivity_m2_s));
        let solid = self.solid_conductivity_m2_s.or(m.map(|m| m.solid_diffusivity_m2_s));
        match (liquid, solid) {
            (Some(liquid_m2_s), Some(solid_m2_s)) => Ok(Diffusivities { liquid_m2_s, solid_m2_s }),
            (None, _) => Err("liquid_conductivity_m2_s"),
            (_, None) => Err("solid_conductivity_m2_s"),
        }
    }
}

/// One particle's step of Algorithm 1: the new state (smoke bit included) and k.
#[inline]
pub fn transition(s: &StateTransition, k: Diffusivities, state: u8, t: f32) -> (u8, f32) {
    let mut solid = attrs::is_solid(state);
    if !solid && t <= s.solidify_k {
        solid = true;
    } else if solid && t >= s.melt_k {
        solid = false;
    }
    let w = ((t - s.solidify_k) / (s.melt_k - s.solidify_k)).clamp(0.0, 1.0);
    let k = k.solid_m2_s + w * (k.liquid_m2_s - k.solid_m2_s);
    let smoke = if s.smoke_k.is_some_and(|ts| t >= ts && !solid) { attrs::STATE_SMOKE } else { 0 };
    (if solid { attrs::STATE_SOLID } else { attrs::STATE_FLUID } | smoke, k)
}

#[typetag::serde(name = "state_transition")]
impl Stage for StateTransition {
    fn accesses(&self) -> Vec<Access> {
        vec![
            Access::read(Phase::Lava, attrs::TEMPERATURE),
            Access::write(Phase::Lava, attrs::STATE),
            Access::write(Phase::Lava, attrs::CONDUCTIVITY),
        ]
    }

    /// k lies between the solid's and the liquid's diffusivity (a convex combination).
    fn column_max(&self, scene: &SceneConfig) -> Vec<(Phase, &'static str, f32)> {
        self.diffusivities(scene)
            .map(|k| vec![(Phase::Lava, attrs::CONDUCTIVITY.name, k.liquid_m2_s.max(k.solid_m2_s))])
            .unwrap_or_default()
    }

    fn validate(&self, scene: &SceneConfig) -> Vec<ParamProblem> {
        let mut p = Vec::new();
        if let Err(key) = self.diffusivities(scene) {
            p.push(unset_problem(key));
        }
        let mut bad = |ok: bool, key: &'static str, value: f32, message: &str| {
            if !ok {
                p.push(ParamProblem { key, value: value.to_string(), message: message.into() });
            }
        };
        let t = |v: f32| v.is_finite() && v > 0.0;
        bad(t(self.solidify_k), "solidify_k", self.solidify_k, "must be a temperature > 0 K");
        bad(
            t(self.melt_k) && self.melt_k > self.solidify_k,
            "melt_k",
            self.melt_k,
            "must be above solidify_k (the hysteresis band of Algorithm 1)",
        );
        if let Some(s) = self.smoke_k {
            bad(t(s), "smoke_k", s, "must be a temperature > 0 K");
        }
        if let Some(k) = self.liquid_conductivity_m2_s {
            bad(t(k), "liquid_conductivity_m2_s", k, "must be > 0");
        }
        if let Some(k) = self.solid_conductivity_m2_s {
            bad(t(k), "solid_conductivity_m2_s", k, "must be > 0");
        }
        p
    }

    /// Every output frame: `lava_fluid`, `lava_intermediate` and `lava_solid` (as in the step counters: in the
    /// band counts as intermediate, whatever the state).
    fn frame_stats(&self, store: &ParticleStore, _scene: &SceneConfig) -> Vec<(String, f64)> {
        let lava = store.phase(Phase::Lava);
        let (Ok(t), Ok(st)) = (lava.f32(attrs::TEMPERATURE.name), lava.u8(attrs::STATE.name)) else {
            return Vec::new();
        };
        let (ts, tm) = (self.solidify_k, self.melt_k);
        let [fluid, band, solid] = map_reduce(
            t.len(),
            || [0u64; 3],
            |mut c, i| {
                let in_band = t[i] > ts && t[i] < tm;
                c[if in_band {
                    1
                } else if attrs::is_solid(st[i]) {
                    2
                } else {
                    0
                }] += 1;
                c
            },
            |a, b| [a[0] + b[0], a[1] + b[1], a[2] + b[2]],
        );
        vec![
            ("lava_fluid".into(), fluid as f64),
            ("lava_intermediate".into(), band as f64),
            ("lava_solid".into(), solid as f64),
        ]
    }

    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        let kd = self.diffusivities(ctx.scene).map_err(unset_error)?;
        let lava = ctx.store.phase_mut(Phase::Lava);
        let ([tc], [st, k]) =
            lava.columns_split([attrs::TEMPERATURE.name], [attrs::STATE.name, attrs::CONDUCTIVITY.name])?;
        let kind = || StageError::Failed("temperature, state or conductivity column of an unexpected type".into());
        let t: &[f32] = tc.as_f32().ok_or_else(kind)?;
        let st = st.as_u8_mut().ok_or_else(kind)?;
        let k = k.as_f32_mut().ok_or_else(kind)?;
        let this = &*self;
        let (ts, tm) = (self.solidify_k, self.melt_k);
        // One pass over (state, k) with the counts [fluid, intermediate, solid, solid_total, solidified, melted,
        // smoke] and the first non-finite temperature, in plain per-chunk loops.
        type Acc = ([u64; 7], Option<usize>);
        let (counts, bad) = update_chunks2(
            st,
            k,
            ([0u64; 7], None),
            |start, st, k| -> Acc {
                let (mut fluid, mut band_c, mut solid_c, mut total, mut froze, mut melted, mut smoke) =
                    (0u64, 0u64, 0u64, 0u64, 0u64, 0u64, 0u64);
                let mut bad = None;
                for (r, (s, k)) in st.iter_mut().zip(k.iter_mut()).enumerate() {
                    let ti = t[start + r];
                    let was = attrs::is_solid(*s);
                    let (ns, nk) = transition(this, kd, *s, ti);
                    *s = ns;
                    *k = nk;
                    let solid = attrs::is_solid(ns);
                    let band = ti > ts && ti < tm;
                    fluid += u64::from(!band && !solid);
                    band_c += u64::from(band);
                    solid_c += u64::from(!band && solid);
                    total += u64::from(solid);
                    froze += u64::from(!was && solid);
                    melted += u64::from(was && !solid);
                    smoke += u64::from(ns & attrs::STATE_SMOKE != 0);
                    if bad.is_none() && !ti.is_finite() {
                        bad = Some(start + r);
                    }
                }
                ([fluid, band_c, solid_c, total, froze, melted, smoke], bad)
            },
            |a, b| (std::array::from_fn(|j| a.0[j] + b.0[j]), a.1.or(b.1)),
        );
        if let Some(i) = bad {
            return Err(StageError::Failed(format!("lava particle {i} has temperature {} K", t[i])));
        }
        let names = ["fluid", "intermediate", "solid", "solid_total", "solidified", "melted", "smoke_flagged"];
        Ok(names.iter().zip(counts).fold(StageReport::default(), |r, (n, c)| r.counter(n, c as f64)))
    }
}

volcano_core::inventory::submit! {
    StageInfo {
        type_name: "state_transition",
        table2: Table2Column::HeatTransition,
        summary: "fluid/solid lava with hysteresis and interpolated conductivity, smoke flag (Algorithm 1)",
        params: StateTransition::PARAMS,
        example: "solidify_k = 1100.0\nmelt_k = 1250.0\nsmoke_k = 1350.0\nliquid_conductivity_m2_s = 1e-4\nsolid_conductivity_m2_s = 5e-5",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn law() -> StateTransition {
        StateTransition {
            solidify_k: 1100.0,
            melt_k: 1250.0,
            smoke_k: Some(1350.0),
            liquid_conductivity_m2_s: Some(1e-4),
            solid_conductivity_m2_s: Some(4e-5),
        }
    }

    const K: Diffusivities = Diffusivities { liquid_m2_s: 1e-4, solid_m2_s: 4e-5 };

    /// Algorithm 1's hysteresis: a fluid particle cooling through the band stays fluid until T_solidify, a
    /// solid one heating through it stays solid until T_melt; k follows T, not the state.
    #[test]
    fn hysteresis_and_conductivity() {
        let s = law();
        let fluid = attrs::STATE_FLUID;
        let solid = attrs::STATE_SOLID;
        assert_eq!(transition(&s, K, fluid, 1200.0).0, fluid, "in the band a fluid particle stays fluid");
        assert_eq!(transition(&s, K, solid, 1200.0).0, solid, "in the band a solid particle stays solid");
        assert_eq!(transition(&s, K, fluid, 1100.0).0, solid, "at T_solidify it solidifies");
        assert_eq!(transition(&s, K, solid, 1249.9).0, solid);
        assert_eq!(transition(&s, K, solid, 1250.0).0, fluid, "at T_melt it melts");
        // k: solid value at and below T_solidify, liquid at and above T_melt, linear between.
        assert_eq!(transition(&s, K, fluid, 1000.0).1, 4e-5);
        assert_eq!(transition(&s, K, solid, 1300.0).1, 1e-4);
        let mid = transition(&s, K, fluid, 1175.0).1;
        assert!((mid - 7e-5).abs() < 1e-9, "k at the band's middle: {mid}");
        assert_eq!(transition(&s, K, fluid, 1175.0).1, transition(&s, K, solid, 1175.0).1, "k depends on T only");
    }

    /// Without its diffusivities the stage takes the scene material's k / (rho c) (basalt: 4.9e-7 and 7.1e-7
    /// m^2/s); one it sets is kept; with neither, the load names the missing key.
    #[test]
    fn diffusivities_come_from_the_material_unless_set() {
        let scene = crate::test_support::unit_scene;
        let basalt = scene("material = \"basalt\"\nrest_density_kg_m3 = 2650.0");
        assert_eq!(basalt.rest_density_kg_m3(), 2650.0, "the scene's own density is a departure it may make");
        let bare = StateTransition { liquid_conductivity_m2_s: None, solid_conductivity_m2_s: None, ..law() };
        let k = bare.diffusivities(&basalt).expect("from the material");
        let m = volcano_core::Material::Basalt.properties();
        assert_eq!(k, Diffusivities { liquid_m2_s: m.melt_diffusivity_m2_s, solid_m2_s: m.solid_diffusivity_m2_s });
        assert!((k.liquid_m2_s - 4.94e-7).abs() < 1e-9, "{k:?}");
        let own = StateTransition { liquid_conductivity_m2_s: Some(1e-6), ..bare.clone() };
        assert_eq!(own.diffusivities(&basalt).expect("mixed").liquid_m2_s, 1e-6);
        let plain = scene("");
        assert_eq!(plain.rest_density_kg_m3(), 1000.0);
        let p = bare.validate(&plain);
        assert!(p.iter().any(|p| p.key == "liquid_conductivity_m2_s" && p.message.contains("material")), "{p:?}");
        assert!(bare.validate(&basalt).is_empty());
    }

    /// The smoke bit: set for fluid lava at or above T_smoke, never for solid lava, and it does not disturb
    /// the state.
    #[test]
    fn smoke_flag() {
        let s = law();
        let (st, _) = transition(&s, K, attrs::STATE_FLUID, 1400.0);
        assert_eq!(st, attrs::STATE_FLUID | attrs::STATE_SMOKE);
        assert!(!attrs::is_solid(st));
        let (st, _) = transition(&s, K, st, 1300.0);
        assert_eq!(st, attrs::STATE_FLUID, "the flag clears below T_smoke");
        let no_smoke = StateTransition { smoke_k: None, ..law() };
        assert_eq!(transition(&no_smoke, K, attrs::STATE_FLUID, 2000.0).0, attrs::STATE_FLUID);
    }
}
