//! The `[scene]` section of a pipeline file: domain, resolution, kernel, gravity, time-step policy, run length,
//! output cadence, seed and threads. All values in SI units.

use serde::{Deserialize, Serialize};

use crate::material::{Material, MaterialProperties};
use crate::phase::Phase;

/// Smoothing kernel of the scene (the SPH foundation implements both in 3D).
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum KernelKind {
    /// Monaghan's cubic spline.
    #[default]
    CubicSpline,
    /// Wendland C2.
    WendlandC2,
}

/// How the time step is chosen each step.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "policy", rename_all = "snake_case", deny_unknown_fields)]
pub enum TimeStepPolicy {
    /// The same dt every step.
    Fixed { dt_s: f32 },
    /// dt = cfl * spacing / max speed (lava and smoke), clamped to [min_dt_s, max_dt_s].
    ///
    /// With `subcycle = "smoke"` the step follows the other moving phase alone (the lava), and the stages that
    /// work on smoke alone run in as many substeps of the step as the smoke's own CFL limit asks for (see
    /// [`crate::Pipeline`]'s step): smoke rising faster than the lava flows no longer shortens the lava's steps.
    Cfl {
        cfl: f32,
        min_dt_s: f32,
        max_dt_s: f32,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        subcycle: Option<Phase>,
    },
}

impl TimeStepPolicy {
    /// The longest step the policy can take, s.
    pub fn max_dt_s(&self) -> f32 {
        match *self {
            TimeStepPolicy::Fixed { dt_s } => dt_s,
            TimeStepPolicy::Cfl { max_dt_s, .. } => max_dt_s,
        }
    }
}

/// How to treat two stages that write the same attribute with no order between them but file order.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Ambiguity {
    Ignore,
    #[default]
    Warn,
    Error,
}

fn default_support_factor() -> f32 {
    2.0
}
fn default_gravity() -> [f32; 3] {
    [0.0, -9.81, 0.0]
}
/// The rest density without `rest_density_kg_m3` or a material, kg/m^3 (water).
pub const DEFAULT_REST_DENSITY_KG_M3: f32 = 1000.0;
fn default_air_temperature() -> f32 {
    300.0
}

/// Scene parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneConfig {
    /// Lower corner of the simulation domain, m.
    pub domain_min_m: [f32; 3],
    /// Upper corner of the simulation domain, m.
    pub domain_max_m: [f32; 3],
    /// Particle spacing (diameter), m.
    pub spacing_m: f32,
    #[serde(default)]
    pub kernel: KernelKind,
    /// Kernel support radius h as a multiple of the spacing (2 = the usual 4 particle radii).
    #[serde(default = "default_support_factor")]
    pub support_factor: f32,
    /// Gravity, m/s^2 (y up by convention).
    #[serde(default = "default_gravity")]
    pub gravity_m_s2: [f32; 3],
    /// Rest density of the fluid, kg/m^3; without it the material's, or 1000 (read it with
    /// [`SceneConfig::rest_density_kg_m3`]).
    #[serde(default)]
    pub rest_density_kg_m3: Option<f32>,
    /// The lava's material (`basalt`, `andesite`, `artistic`): the density, diffusivities and latent heat that
    /// the scene and its stages do not set themselves ([`crate::material`]).
    #[serde(default)]
    pub material: Option<Material>,
    pub time_step: TimeStepPolicy,
    /// Simulated end time, s.
    pub end_time_s: f64,
    /// Interval between output frames (statistics, snapshots), s.
    pub output_every_s: f64,
    /// Seed of every stage's random stream.
    #[serde(default)]
    pub seed: u64,
    /// Worker threads; 0 = all cores.
    #[serde(default)]
    pub threads: usize,
    /// Reaction to write-write ambiguities in the stage graph.
    #[serde(default)]
    pub ambiguity: Ambiguity,
    /// Scan the columns every stage wrote for NaN/inf after it runs.
    #[serde(default)]
    pub check_finite: bool,
    /// Sort moving particles by spatial cell (support radius) every this many steps; 0 = never. Static
    /// boundary particles are sorted once at the start whenever this is non-zero.
    #[serde(default)]
    pub reorder_every_steps: u32,
    /// Stability limit: a run whose fastest lava or smoke particle exceeds this speed (or whose speed is NaN)
    /// stops as unstable, naming the stage that last wrote the velocity, m/s.
    #[serde(default)]
    pub max_speed_m_s: Option<f32>,
    /// A run whose lava particles are all deleted (out of the domain, end of lifetime) stops with an error,
    /// unless this is set.
    #[serde(default)]
    pub may_lose_all_lava: bool,
    /// Temperature of the ambient air, K: what smoke cools toward and the reference of its buoyancy.
    #[serde(default = "default_air_temperature")]
    pub air_temperature_k: f32,
    /// The smoke's buoyancy per kelvin above the air, beta, 1/K: smoke at temperature T accelerates against
    /// gravity at |g| beta (T - T_air) (Boussinesq). Without it beta = 1 / air_temperature_k, an ideal gas's
    /// expansion coefficient. The one buoyancy parameter of a scene: the smoke emitter's eq 11 and the smoke
    /// dynamics both use it.
    #[serde(default)]
    pub smoke_buoyancy_1_k: Option<f32>,
    /// The up axis of the files the run and `volcano export` write (the simulation itself is y-up): `y`, or
    /// `z` for z-up tools (Blender, Houdini, Foxglove): positions and vectors turned 90 degrees about x.
    #[serde(default)]
    pub output_up: UpAxis,
}

/// Which axis is up in written files. The scenes are y-up (gravity along -y); Blender, Houdini's default
/// export and Foxglove are z-up: `Z` turns every position and vector (velocity, normals) by 90 degrees about
/// x, (x, y, z) -> (x, -z, y), a rotation (right-handed axes stay right-handed), so a scene stands upright.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum UpAxis {
    #[default]
    Y,
    Z,
}

impl UpAxis {
    /// `y` or `z`.
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "y" => Some(UpAxis::Y),
            "z" => Some(UpAxis::Z),
            _ => None,
        }
    }

    /// A vector of the scene in the file's axes.
    pub fn apply(self, [x, y, z]: [f32; 3]) -> [f32; 3] {
        match self {
            UpAxis::Y => [x, y, z],
            UpAxis::Z => [x, -z, y],
        }
    }

    /// A vector of a file in these axes back in the scene's ([`UpAxis::apply`] undone).
    pub fn unapply(self, [x, y, z]: [f32; 3]) -> [f32; 3] {
        match self {
            UpAxis::Y => [x, y, z],
            UpAxis::Z => [x, z, -y],
        }
    }
}

/// The hottest temperature a block or emitter may set, K (lava erupts at 1300-1500 K; 10^4 K is plasma).
pub const MAX_TEMPERATURE_K: f32 = 1e4;

/// The largest kernel support in spacings (2 is the usual 4 particle radii).
pub const MAX_SUPPORT_FACTOR: f32 = 4.0;

/// The most output frames a scene may ask for (end_time_s / output_every_s): a million frames of statistics
/// alone fill gigabytes of log.
pub const MAX_FRAMES: f64 = 1e6;
/// The most steps a fixed time step may give.
pub const MAX_STEPS: f64 = 1e9;
/// How far from the origin, in spacings, the domain may reach: an f32 position there is rounded to 2^-23 of
/// its value, 6 % of a spacing at 10^6 spacings.
pub const MAX_SPACINGS_FROM_ORIGIN: f32 = 1e6;

/// A scene value out of range: the `[scene]` key, its value and why.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneProblem {
    pub key: &'static str,
    pub value: String,
    pub message: String,
}

impl SceneConfig {
    /// Kernel support radius h, m.
    pub fn support_m(&self) -> f32 {
        self.spacing_m * self.support_factor
    }

    /// Rest density of the fluid, kg/m^3: `rest_density_kg_m3`, else the material's, else 1000.
    pub fn rest_density_kg_m3(&self) -> f32 {
        self.rest_density_kg_m3
            .or(self.material.map(|m| m.properties().density_kg_m3))
            .unwrap_or(DEFAULT_REST_DENSITY_KG_M3)
    }

    /// The values of the scene's material, if it names one.
    pub fn material_properties(&self) -> Option<MaterialProperties> {
        self.material.map(Material::properties)
    }

    /// Volume of one particle (spacing^3), m^3.
    pub fn particle_volume_m3(&self) -> f32 {
        self.spacing_m.powi(3)
    }

    pub fn gravity(&self) -> glam::Vec3A {
        glam::Vec3A::from_array(self.gravity_m_s2)
    }

    /// The smoke's buoyant acceleration per kelvin above the air, m/s^2/K: -g beta (zero without gravity).
    pub fn smoke_lift_per_k(&self) -> glam::Vec3A {
        -self.gravity() * self.smoke_buoyancy_1_k.unwrap_or(1.0 / self.air_temperature_k)
    }

    pub fn domain(&self) -> Aabb {
        Aabb { min: self.domain_min_m.into(), max: self.domain_max_m.into() }
    }

    /// Every out-of-range value (empty when the scene is valid).
    pub fn validate(&self) -> Vec<SceneProblem> {
        let mut out = Vec::new();
        let mut check = |ok: bool, key: &'static str, value: String, message: &str| {
            if !ok {
                out.push(SceneProblem { key, value, message: message.to_string() });
            }
        };
        let pos = |x: f64| x.is_finite() && x > 0.0;
        check(pos(self.spacing_m.into()), "spacing_m", self.spacing_m.to_string(), "must be a finite number > 0");
        check(
            self.support_factor.is_finite() && (1.0..=MAX_SUPPORT_FACTOR).contains(&self.support_factor),
            "support_factor",
            self.support_factor.to_string(),
            "must be in 1..=4 (spacings): a particle's neighbours grow as its cube, 257 at 4 (1e9 hung the build)",
        );
        check(
            self.end_time_s.is_finite() && self.end_time_s >= 0.0,
            "end_time_s",
            self.end_time_s.to_string(),
            "must be a finite number >= 0",
        );
        check(
            pos(self.output_every_s),
            "output_every_s",
            self.output_every_s.to_string(),
            "must be a finite number > 0",
        );
        check(
            (0.01..=1e5).contains(&self.rest_density_kg_m3()),
            "rest_density_kg_m3",
            self.rest_density_kg_m3().to_string(),
            "must be in 0.01..=1e5 kg/m^3 (air 1.2, water 1000, lava 2600)",
        );
        check(
            self.gravity_m_s2.iter().all(|g| g.is_finite())
                && glam::Vec3A::from_array(self.gravity_m_s2).length() <= 1000.0,
            "gravity_m_s2",
            format!("{:?}", self.gravity_m_s2),
            "must be finite and at most 1000 m/s^2 (100 g)",
        );
        let finite = self.domain_min_m.iter().chain(&self.domain_max_m).all(|v| v.is_finite());
        check(
            finite && (0..3).all(|a| self.domain_max_m[a] > self.domain_min_m[a]),
            "domain_max_m",
            format!("{:?} (domain_min_m = {:?})", self.domain_max_m, self.domain_min_m),
            "the domain is empty: every component of domain_max_m must exceed domain_min_m",
        );
        check(
            self.air_temperature_k.is_finite()
                && self.air_temperature_k > 0.0
                && self.air_temperature_k <= MAX_TEMPERATURE_K,
            "air_temperature_k",
            self.air_temperature_k.to_string(),
            &format!("must be a temperature in (0, {MAX_TEMPERATURE_K}] K"),
        );
        if let Some(b) = self.smoke_buoyancy_1_k {
            check(
                b.is_finite() && (0.0..=0.1).contains(&b),
                "smoke_buoyancy_1_k",
                b.to_string(),
                "must be in [0, 0.1] 1/K (an ideal gas at 300 K: 1/300 = 0.0033)",
            );
        }
        if let Some(v) = self.max_speed_m_s {
            check(pos(v.into()), "max_speed_m_s", v.to_string(), "must be a finite speed > 0");
        }
        // The smallest step the policy may take: the output cadence may not force a shorter one (an interval of
        // 1e-30 s stalled the clock at 1e-28 s with a snapshot every step).
        let floor = match self.time_step {
            TimeStepPolicy::Fixed { dt_s } => dt_s,
            TimeStepPolicy::Cfl { min_dt_s, .. } => min_dt_s,
        };
        if pos(self.output_every_s) && pos(floor.into()) {
            check(
                self.output_every_s >= f64::from(floor) * (1.0 - 1e-6),
                "output_every_s",
                self.output_every_s.to_string(),
                &format!(
                    "must be at least the {} ({floor} s): output frames land on their times by shortening steps",
                    if matches!(self.time_step, TimeStepPolicy::Fixed { .. }) {
                        "fixed time step time_step.dt_s"
                    } else {
                        "smallest time step time_step.min_dt_s"
                    }
                ),
            );
            check(
                self.end_time_s / self.output_every_s <= MAX_FRAMES,
                "output_every_s",
                self.output_every_s.to_string(),
                &format!("gives more than {MAX_FRAMES:.0} output frames up to end_time_s = {} s", self.end_time_s),
            );
        }
        if let TimeStepPolicy::Fixed { dt_s } = self.time_step
            && pos(dt_s.into())
        {
            check(
                self.end_time_s / f64::from(dt_s) <= MAX_STEPS,
                "time_step.dt_s",
                dt_s.to_string(),
                &format!("gives more than {MAX_STEPS:.0} steps up to end_time_s = {} s", self.end_time_s),
            );
        }
        if pos(self.spacing_m.into()) && finite {
            let far = self.domain_min_m.iter().chain(&self.domain_max_m).fold(0.0f32, |a, v| a.max(v.abs()));
            check(
                far / self.spacing_m <= MAX_SPACINGS_FROM_ORIGIN,
                "spacing_m",
                format!("{} (the domain reaches {far} m from the origin)", self.spacing_m),
                &format!(
                    "is too fine for the domain: positions are f32, and beyond {MAX_SPACINGS_FROM_ORIGIN:.0} spacings \
                     from the origin they are rounded by more than 6 % of a spacing (move the domain's origin to the \
                     scene)"
                ),
            );
        }
        match self.time_step {
            TimeStepPolicy::Fixed { dt_s } => {
                check(pos(dt_s.into()), "time_step.dt_s", dt_s.to_string(), "must be a finite number > 0")
            }
            TimeStepPolicy::Cfl { cfl, min_dt_s, max_dt_s, subcycle } => {
                check(
                    subcycle != Some(Phase::Boundary),
                    "time_step.subcycle",
                    "\"boundary\"".into(),
                    "names the phase whose stages run in substeps of their own: \"smoke\" or \"lava\" (the boundary does not move)",
                );
                check(
                    pos(cfl.into()) && cfl <= 1.0,
                    "time_step.cfl",
                    cfl.to_string(),
                    "must be in (0, 1]: beyond 1 a particle crosses more than a spacing in a step",
                );
                check(pos(min_dt_s.into()), "time_step.min_dt_s", min_dt_s.to_string(), "must be a finite number > 0");
                check(
                    pos(max_dt_s.into()) && max_dt_s >= min_dt_s,
                    "time_step.max_dt_s",
                    max_dt_s.to_string(),
                    "must be a finite number >= min_dt_s",
                );
            }
        }
        out
    }
}

/// Axis-aligned box.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Aabb {
    pub min: glam::Vec3A,
    pub max: glam::Vec3A,
}

impl Aabb {
    pub fn contains(&self, p: glam::Vec3A) -> bool {
        p.cmpge(self.min).all() && p.cmple(self.max).all()
    }

    /// True when the interiors of the two boxes intersect (touching faces do not count).
    pub fn overlaps(&self, o: &Aabb) -> bool {
        self.min.cmplt(o.max).all() && o.min.cmplt(self.max).all()
    }
}
