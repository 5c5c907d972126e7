//! Probe: one statistic of a phase's particles, logged at every output frame under its own name (`stat`), so
//! that a validation is one line of a pipeline file. Particles are taken inside an optional box (`region_min_m`,
//! `region_max_m`); the statistic (`measure`) is
//! * `mean`, `min`, `max` of a quantity, or `count` (the particles in the region);
//! * `crossing`: where the quantity's profile along `direction` first crosses `value` (an isotherm, say), m
//!   from `origin_m` along it. The profile is the mean of each bin of `bin_m` (default: the scene spacing)
//!   along the direction from the origin (bin k holds k bin <= (x - origin) . d < (k + 1) bin, centred at
//!   (k + 1/2) bin); the crossing is linear between the first two neighbouring non-empty bins on either side;
//! * `profile`: those bin means, as `<stat>.<k>` for the `bins` first bins (empty bins left out);
//! * `radial_front`: the largest distance of a particle from the axis through `origin_m` along `direction`, m
//!   (a spreading current's radius).
//! * `radial_rms`: the mass-weighted root mean square distance from that axis, m: a spreading current's size
//!   from all of its mass, not from its outermost particle (for Huppert's similarity profile it is
//!   sqrt(3/7) of the front's radius).
//!
//! Does no work per step; a frame costs one pass over the phase.
//!
//! Accesses: reads `<phase>.position` and the quantity's attribute (`temperature`, `viscosity`, `density`,
//! `pressure`, `velocity` for `speed`, `lifetime`).

use glam::Vec3A;
use serde::{Deserialize, Serialize};
use volcano_core::stage::{Access, StageInfo, Table2Column};
use volcano_core::{
    AttrDef, ParamProblem, ParticleStore, Phase, SceneConfig, Stage, StageError, StageReport, StepContext, attrs,
};

/// What a probe measures of each particle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Quantity {
    /// K.
    #[default]
    Temperature,
    /// Pa*s.
    Viscosity,
    /// kg/m^3.
    Density,
    /// Pa.
    Pressure,
    /// |v|, m/s.
    Speed,
    /// s.
    Lifetime,
}

impl Quantity {
    fn attr(self) -> AttrDef {
        match self {
            Quantity::Temperature => attrs::TEMPERATURE,
            Quantity::Viscosity => attrs::VISCOSITY,
            Quantity::Density => attrs::DENSITY,
            Quantity::Pressure => attrs::PRESSURE,
            Quantity::Speed => attrs::VELOCITY,
            Quantity::Lifetime => attrs::LIFETIME,
        }
    }
}

/// The statistic a probe logs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Measure {
    #[default]
    Mean,
    Min,
    Max,
    Count,
    Crossing,
    Profile,
    RadialFront,
    RadialRms,
}

/// `type = "probe"`.
#[volcano_core::stage_params]
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Probe {
    /// Name of the logged statistic (with its unit, say `isotherm_1100k_m`).
    #[param(unit = "")]
    pub stat: String,
    /// The particles' phase.
    #[param(unit = "", default = Phase::Lava)]
    pub phase: Phase,
    /// temperature, viscosity, density, pressure, speed or lifetime
    #[param(unit = "", default)]
    pub quantity: Quantity,
    /// mean, min, max, count, crossing, profile, radial_front or radial_rms
    #[param(unit = "", default)]
    pub measure: Measure,
    /// Lower corner of the region, m (without it, and `region_max_m`, every particle of the phase).
    #[param(unit = "m", default)]
    pub region_min_m: Option<[f32; 3]>,
    /// Upper corner of the region, m.
    #[param(unit = "m", default)]
    pub region_max_m: Option<[f32; 3]>,
    /// crossing and profile: the direction of the profile; radial_front: the axis (normalised).
    #[param(unit = "1", default = [0.0, 1.0, 0.0])]
    pub direction: [f32; 3],
    /// Where the profile starts, or a point of the axis, m.
    #[param(unit = "m", default = [0.0, 0.0, 0.0])]
    pub origin_m: [f32; 3],
    /// Bin width of the profile, m (default: the scene spacing).
    #[param(unit = "m", default)]
    pub bin_m: Option<f32>,
    /// profile: the bins logged.
    #[param(unit = "1", default = 16)]
    pub bins: u32,
    /// crossing: the value crossed, in the quantity's unit.
    #[param(unit = "", default)]
    pub value: Option<f32>,
}

/// The probe's box (unbounded where no corner is given).
#[derive(Clone, Copy)]
struct Region {
    lo: Vec3A,
    hi: Vec3A,
}

impl Region {
    fn contains(&self, x: Vec3A) -> bool {
        x.cmpge(self.lo).all() && x.cmplt(self.hi).all()
    }
}

/// Bins a profile may have at most (from the scene's domain and the bin width).
const MAX_BINS: f64 = 1e6;

impl Probe {
    fn axis(&self) -> Vec3A {
        Vec3A::from_array(self.direction).normalize_or_zero()
    }

    fn region(&self) -> Region {
        Region {
            lo: self.region_min_m.map_or(Vec3A::splat(f32::NEG_INFINITY), Vec3A::from_array),
            hi: self.region_max_m.map_or(Vec3A::splat(f32::INFINITY), Vec3A::from_array),
        }
    }

    /// Each bin's (sum, count) of the quantity along the direction, over the region.
    fn bins_of(&self, region: Region, x: &[Vec3A], q: &[f32], bin: f32, count: usize) -> Vec<(f64, usize)> {
        let (o, d) = (Vec3A::from_array(self.origin_m), self.axis());
        let mut bins = vec![(0.0f64, 0usize); count];
        for (p, v) in x.iter().zip(q) {
            if !region.contains(*p) {
                continue;
            }
            let s = (*p - o).dot(d) / bin;
            if s >= 0.0 && (s as usize) < count {
                let b = &mut bins[s as usize];
                b.0 += f64::from(*v);
                b.1 += 1;
            }
        }
        bins
    }
}

#[typetag::serde(name = "probe")]
impl Stage for Probe {
    fn accesses(&self) -> Vec<Access> {
        let mut v = vec![Access::read(self.phase, attrs::POSITION)];
        match self.measure {
            Measure::Count | Measure::RadialFront => {}
            Measure::RadialRms => v.push(Access::read(self.phase, attrs::MASS)),
            _ => v.push(Access::read(self.phase, self.quantity.attr())),
        }
        v
    }

    fn validate(&self, scene: &SceneConfig) -> Vec<ParamProblem> {
        let mut p = Vec::new();
        let mut bad = |ok: bool, key: &'static str, value: String, message: &str| {
            if !ok {
                p.push(ParamProblem { key, value, message: message.into() });
            }
        };
        bad(!self.stat.is_empty(), "stat", "\"\"".into(), "needs a name");
        let d = Vec3A::from_array(self.direction);
        bad(d.is_finite() && d.length() > 1e-6, "direction", format!("{:?}", self.direction), "must be non-zero");
        bad(Vec3A::from_array(self.origin_m).is_finite(), "origin_m", format!("{:?}", self.origin_m), "must be finite");
        for (key, c) in [("region_min_m", self.region_min_m), ("region_max_m", self.region_max_m)] {
            if let Some(c) = c {
                bad(Vec3A::from_array(c).is_finite(), key, format!("{c:?}"), "must be finite");
            }
        }
        let bin = self.bin_m.unwrap_or(scene.spacing_m);
        let extent = f64::from((scene.domain_max_m[0] - scene.domain_min_m[0]).abs())
            + f64::from((scene.domain_max_m[1] - scene.domain_min_m[1]).abs())
            + f64::from((scene.domain_max_m[2] - scene.domain_min_m[2]).abs());
        bad(
            bin.is_finite() && bin > 0.0 && extent / f64::from(bin) <= MAX_BINS,
            "bin_m",
            bin.to_string(),
            "must be > 0 and give at most 1e6 bins across the domain",
        );
        bad(
            self.measure != Measure::Profile || (1..=4096).contains(&self.bins),
            "bins",
            self.bins.to_string(),
            "must be in 1..=4096",
        );
        bad(
            self.measure != Measure::Crossing || self.value.is_some_and(f32::is_finite),
            "value",
            self.value.map_or("none".into(), |v| v.to_string()),
            "measure = \"crossing\" needs a finite value to cross",
        );
        p
    }

    fn run(&mut self, _ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        Ok(StageReport::default())
    }

    fn frame_stats(&self, store: &ParticleStore, scene: &SceneConfig) -> Vec<(String, f64)> {
        let ph = store.phase(self.phase);
        let Ok(x) = ph.vec3(attrs::POSITION.name) else {
            return Vec::new();
        };
        let one = |v: f64| if v.is_finite() { vec![(self.stat.clone(), v)] } else { Vec::new() };
        let region = self.region();
        if self.measure == Measure::Count {
            return one(x.iter().filter(|p| region.contains(**p)).count() as f64);
        }
        let (o, a) = (Vec3A::from_array(self.origin_m), self.axis());
        let radius = |p: Vec3A| {
            let r = p - o;
            f64::from((r - a * r.dot(a)).length())
        };
        if self.measure == Measure::RadialFront {
            return one(x
                .iter()
                .filter(|p| region.contains(**p))
                .map(|p| radius(*p))
                .fold(f64::NEG_INFINITY, f64::max));
        }
        if self.measure == Measure::RadialRms {
            let Ok(m) = ph.f32(attrs::MASS.name) else {
                return Vec::new();
            };
            let (mut mr2, mut mass) = (0.0f64, 0.0f64);
            for (p, &m) in x.iter().zip(m).filter(|(p, _)| region.contains(**p)) {
                mr2 += f64::from(m) * radius(*p).powi(2);
                mass += f64::from(m);
            }
            return if mass > 0.0 { one((mr2 / mass).sqrt()) } else { Vec::new() };
        }
        let q: std::borrow::Cow<[f32]> = match self.quantity {
            Quantity::Speed => match ph.vec3(attrs::VELOCITY.name) {
                Ok(v) => v.iter().map(|v| v.length()).collect(),
                Err(_) => return Vec::new(),
            },
            other => match ph.f32(other.attr().name) {
                Ok(v) => v.into(),
                Err(_) => return Vec::new(),
            },
        };
        let inside = || x.iter().zip(q.iter()).filter(|(p, _)| region.contains(**p)).map(|(_, v)| f64::from(*v));
        let bin = self.bin_m.unwrap_or(scene.spacing_m);
        match self.measure {
            Measure::Mean => {
                let (s, n) = inside().fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
                if n == 0 { Vec::new() } else { one(s / n as f64) }
            }
            Measure::Min => one(inside().fold(f64::INFINITY, f64::min)),
            Measure::Max => one(inside().fold(f64::NEG_INFINITY, f64::max)),
            Measure::Profile => self
                .bins_of(region, x, &q, bin, self.bins as usize)
                .iter()
                .enumerate()
                .filter(|(_, b)| b.1 > 0)
                .map(|(k, b)| (format!("{}.{k}", self.stat), b.0 / b.1 as f64))
                .collect(),
            Measure::Crossing => {
                // Bins up to the farthest particle of the region along the direction (bounded by validate).
                let (o, d) = (Vec3A::from_array(self.origin_m), self.axis());
                let far = x.iter().filter(|p| region.contains(**p)).map(|p| (*p - o).dot(d)).fold(0.0f32, f32::max);
                let count = ((f64::from(far) / f64::from(bin)).floor() + 1.0).min(MAX_BINS) as usize;
                let means: Vec<(f64, f64)> = self
                    .bins_of(region, x, &q, bin, count)
                    .iter()
                    .enumerate()
                    .filter(|(_, b)| b.1 > 0)
                    .map(|(k, b)| ((k as f64 + 0.5) * f64::from(bin), b.0 / b.1 as f64))
                    .collect();
                let v = f64::from(self.value.unwrap_or(0.0));
                means
                    .windows(2)
                    .find(|w| (w[0].1 - v) * (w[1].1 - v) <= 0.0 && w[0].1 != w[1].1)
                    .map_or_else(Vec::new, |w| one(w[0].0 + (v - w[0].1) / (w[1].1 - w[0].1) * (w[1].0 - w[0].0)))
            }
            Measure::Count | Measure::RadialFront | Measure::RadialRms => Vec::new(),
        }
    }
}

volcano_core::inventory::submit! {
    StageInfo {
        type_name: "probe",
        table2: Table2Column::None,
        summary: "a statistic of a region every output frame: mean / min / max / count, a crossing (isotherm), a profile, a radial front or rms radius",
        params: Probe::PARAMS,
        example: "stat = \"isotherm_1100k_m\"\nmeasure = \"crossing\"\nvalue = 1100.0",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene() -> SceneConfig {
        toml::from_str(
            "domain_min_m = [-2.0, -2.0, -2.0]\ndomain_max_m = [2.0, 2.0, 2.0]\nspacing_m = 0.1\nend_time_s = 1.0\n\
             output_every_s = 1.0\ntime_step = { policy = \"fixed\", dt_s = 0.01 }",
        )
        .expect("scene")
    }

    /// Four particles on the x axis at 0.05, 0.15, 0.25, 0.35 m with 1000, 1100, 1200, 1300 K, and one far
    /// away (x = 1.5 m, 2000 K) outside the region x < 1 m.
    fn store() -> ParticleStore {
        let mut s = ParticleStore::new();
        let lava = s.phase_mut(Phase::Lava);
        for d in [attrs::POSITION, attrs::TEMPERATURE, attrs::MASS] {
            lava.ensure(&d).expect("column");
        }
        let r = lava.push_default(5);
        let xs = [0.05f32, 0.15, 0.25, 0.35, 1.5];
        let ts = [1000.0f32, 1100.0, 1200.0, 1300.0, 2000.0];
        for (k, i) in r.enumerate() {
            lava.vec3_mut(attrs::POSITION.name).expect("x")[i] = Vec3A::new(xs[k], 0.0, 0.3);
            lava.f32_mut(attrs::TEMPERATURE.name).expect("T")[i] = ts[k];
            lava.f32_mut(attrs::MASS.name).expect("m")[i] = if k == 3 { 3.0 } else { 1.0 };
        }
        s
    }

    fn probe(extra: &str) -> Probe {
        let p: Probe = toml::from_str(&format!(
            "stat = \"s\"\nregion_min_m = [-1.0, -1.0, -1.0]\nregion_max_m = [1.0, 1.0, 1.0]\n{extra}"
        ))
        .expect("probe");
        assert!(p.validate(&scene()).is_empty(), "{:?}", p.validate(&scene()));
        p
    }

    fn stat(p: &Probe) -> Vec<(String, f64)> {
        p.frame_stats(&store(), &scene())
    }

    /// Each measure on a case worked by hand: mean 1150 K, min 1000, max 1300, count 4 (the far particle is
    /// outside the region); the 1125 K crossing along x at 0.175 m (between the bins centred at 0.15 and 0.25);
    /// the profile's bins 0..3; the radial front from the z axis through the origin 0.35 m (the farthest x),
    /// from the x axis 0.3 m (every particle's z); the mass-weighted rms radius from the z axis.
    #[test]
    fn probes_measure_what_they_say() {
        assert_eq!(stat(&probe("")), [("s".to_string(), 1150.0)]);
        assert_eq!(stat(&probe("measure = \"min\"")), [("s".to_string(), 1000.0)]);
        assert_eq!(stat(&probe("measure = \"max\"")), [("s".to_string(), 1300.0)]);
        assert_eq!(stat(&probe("measure = \"count\"")), [("s".to_string(), 4.0)]);
        let c = stat(&probe("measure = \"crossing\"\nvalue = 1125.0\ndirection = [1.0, 0.0, 0.0]"));
        assert!((c[0].1 - 0.175).abs() < 1e-6, "{c:?}");
        let prof = stat(&probe("measure = \"profile\"\nbins = 8\ndirection = [1.0, 0.0, 0.0]"));
        let names: Vec<&str> = prof.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["s.0", "s.1", "s.2", "s.3"]);
        assert_eq!(prof[2].1, 1200.0);
        let r = stat(&probe("measure = \"radial_front\"\ndirection = [0.0, 0.0, 1.0]"));
        assert!((r[0].1 - 0.35).abs() < 1e-6, "from the z axis: {r:?}");
        let r = stat(&probe("measure = \"radial_front\"\ndirection = [1.0, 0.0, 0.0]"));
        assert!((r[0].1 - 0.3).abs() < 1e-6, "from the x axis: {r:?}");
        // From the z axis, the particle at 0.35 m three times as heavy: (0.05^2 + 0.15^2 + 0.25^2 + 3 0.35^2) / 6.
        let r = stat(&probe("measure = \"radial_rms\"\ndirection = [0.0, 0.0, 1.0]"));
        let expected = ((0.05f64.powi(2) + 0.15f64.powi(2) + 0.25f64.powi(2) + 3.0 * 0.35f64.powi(2)) / 6.0).sqrt();
        assert!((r[0].1 - expected).abs() < 1e-6, "rms from the z axis: {r:?} against {expected}");
        // Nothing crosses 5000 K: no statistic rather than a made-up one.
        assert!(stat(&probe("measure = \"crossing\"\nvalue = 5000.0\ndirection = [1.0, 0.0, 0.0]")).is_empty());
    }

    #[test]
    fn bad_probes_are_named() {
        let bad = |extra: &str| -> Vec<&'static str> {
            let p: Probe = toml::from_str(&format!("stat = \"s\"\n{extra}")).expect("probe");
            p.validate(&scene()).iter().map(|p| p.key).collect()
        };
        assert_eq!(bad("measure = \"crossing\""), ["value"]);
        assert_eq!(bad("direction = [0.0, 0.0, 0.0]"), ["direction"]);
        assert_eq!(bad("bin_m = 1e-9"), ["bin_m"]);
        assert_eq!(bad("measure = \"profile\"\nbins = 0"), ["bins"]);
        assert!(toml::from_str::<Probe>("measure = \"mean\"").is_err(), "stat is required");
    }
}
