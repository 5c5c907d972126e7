//! Initial particle blocks (`[[block]]` in a pipeline file): fluid boxes, box-shaped tanks and planes of boundary
//! particles. A block says which attributes it initialises, so the pipeline knows what exists before step 0.
//! New block types (a heightfield mountain, ...) register through typetag without a change here.

use glam::Vec3A;
use serde::{Deserialize, Serialize};

use crate::attr::{AttrDef, attrs};
use crate::phase::Phase;
use crate::scene::{Aabb, SceneConfig};
use crate::stage::ParamProblem;
use crate::store::{ParticleStore, StoreError};

/// A generator of initial particles.
#[typetag::serde(tag = "type")]
pub trait Block: std::fmt::Debug + Send + Sync {
    /// The phase it fills and the attributes it initialises there.
    fn initialises(&self) -> (Phase, Vec<AttrDef>);
    /// Range checks of its parameters.
    fn validate(&self, scene: &SceneConfig) -> Vec<ParamProblem>;
    /// Appends its particles to the store (columns of [`Block::initialises`] are allocated by the caller).
    fn generate(&self, scene: &SceneConfig, store: &mut ParticleStore) -> Result<std::ops::Range<usize>, StoreError>;
    /// How many particles [`Block::generate`] makes at most, computed without allocating (f64: a hostile spacing
    /// must give a large number, not an overflow), so that the memory budget is checked before anything is.
    fn max_particles(&self, scene: &SceneConfig) -> f64;
    /// The region the block fills with fluid (for overlap checks), if it is a fluid block.
    fn fluid_region(&self) -> Option<Aabb> {
        None
    }
}

fn zero3() -> [f32; 3] {
    [0.0; 3]
}
fn two() -> u32 {
    2
}

/// [`lattice_count`] as f64, without the cast to usize (which saturates or overflows a product).
fn lattice_count_f64(len: f32, spacing: f32) -> f64 {
    (f64::from(len) / f64::from(spacing) + 1e-4).floor().max(0.0)
}

/// Number of lattice points that fit in `[0, len]` at `spacing`, sampled at cell centres.
fn lattice_count(len: f32, spacing: f32) -> usize {
    ((len / spacing) + 1e-4).floor().max(0.0) as usize
}

fn check_box(min: [f32; 3], max: [f32; 3], problems: &mut Vec<ParamProblem>) {
    if !min.iter().chain(&max).all(|v| v.is_finite()) || (0..3).any(|a| max[a] <= min[a]) {
        problems.push(ParamProblem {
            key: "max_m",
            value: format!("{max:?} (min_m = {min:?})"),
            message: "the box is empty: every component of max_m must exceed min_m".into(),
        });
    }
}

fn check_temperature(t: Option<f32>, problems: &mut Vec<ParamProblem>) {
    if let Some(t) = t
        && !(t > 0.0 && t <= crate::scene::MAX_TEMPERATURE_K)
    {
        problems.push(ParamProblem {
            key: "temperature_k",
            value: t.to_string(),
            message: format!("must be a temperature in (0, {}] K", crate::scene::MAX_TEMPERATURE_K),
        });
    }
}

fn lava() -> Phase {
    Phase::Lava
}

/// A box of fluid particles on a cubic lattice at the scene spacing (cell-centred, so a box of width w holds
/// w/spacing particles per axis), with mass density * spacing^3: lava (the default) or smoke. With
/// `cylinder_axis`, only the lattice points inside the cylinder inscribed in the box along that axis (an
/// elliptic one where the box's other two sides differ): a column of lava for an axisymmetric flow.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FluidBox {
    /// `lava` or `smoke`.
    #[serde(default = "lava")]
    pub phase: Phase,
    /// Density that sets the particle mass, kg/m^3 (default: the scene's rest density).
    #[serde(default)]
    pub density_kg_m3: Option<f32>,
    /// Lower corner, m.
    pub min_m: [f32; 3],
    /// Upper corner, m.
    pub max_m: [f32; 3],
    /// Initial velocity, m/s.
    #[serde(default = "zero3")]
    pub velocity_m_s: [f32; 3],
    /// Initial temperature, K; when set, the lava gets a temperature column. Smoke always has one (without
    /// this, at the scene's `air_temperature_k`: neutrally buoyant).
    #[serde(default)]
    pub temperature_k: Option<f32>,
    /// Keep only the points inside the cylinder inscribed in the box along this axis (`x`, `y` or `z`).
    #[serde(default)]
    pub cylinder_axis: Option<CylinderAxis>,
}

/// The axis of a fluid box's inscribed cylinder.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CylinderAxis {
    X,
    Y,
    Z,
}

impl FluidBox {
    /// Whether a point is inside the inscribed cylinder (always, without one).
    fn keeps(&self) -> impl Fn(Vec3A) -> bool {
        let (min, max) = (Vec3A::from_array(self.min_m), Vec3A::from_array(self.max_m));
        let (centre, half) = ((min + max) * 0.5, (max - min) * 0.5);
        // The two axes across the cylinder's (none: every point is kept).
        let across = self.cylinder_axis.map(|axis| match axis {
            CylinderAxis::X => (1, 2),
            CylinderAxis::Y => (0, 2),
            CylinderAxis::Z => (0, 1),
        });
        move |p| {
            across.is_none_or(|(a, b)| {
                let q = (p - centre) / half;
                q[a] * q[a] + q[b] * q[b] <= 1.0
            })
        }
    }

    fn temperature(&self, scene: &SceneConfig) -> Option<f32> {
        match self.phase {
            Phase::Smoke => Some(self.temperature_k.unwrap_or(scene.air_temperature_k)),
            _ => self.temperature_k,
        }
    }
}

#[typetag::serde(name = "fluid_box")]
impl Block for FluidBox {
    fn initialises(&self) -> (Phase, Vec<AttrDef>) {
        let mut v = vec![attrs::POSITION, attrs::VELOCITY, attrs::MASS];
        if self.temperature_k.is_some() || self.phase == Phase::Smoke {
            v.push(attrs::TEMPERATURE);
        }
        (self.phase, v)
    }

    fn validate(&self, _scene: &SceneConfig) -> Vec<ParamProblem> {
        let mut p = Vec::new();
        if self.phase == Phase::Boundary {
            p.push(ParamProblem {
                key: "phase",
                value: "\"boundary\"".into(),
                message: "a fluid box holds lava or smoke; boundary particles come from the boundary blocks".into(),
            });
        }
        if let Some(d) = self.density_kg_m3
            && !(d.is_finite() && d > 0.0)
        {
            p.push(ParamProblem { key: "density_kg_m3", value: d.to_string(), message: "must be > 0".into() });
        }
        check_box(self.min_m, self.max_m, &mut p);
        check_temperature(self.temperature_k, &mut p);
        if !self.velocity_m_s.iter().all(|v| v.is_finite()) {
            p.push(ParamProblem {
                key: "velocity_m_s",
                value: format!("{:?}", self.velocity_m_s),
                message: "must be finite".into(),
            });
        }
        p
    }

    fn generate(&self, scene: &SceneConfig, store: &mut ParticleStore) -> Result<std::ops::Range<usize>, StoreError> {
        let s = scene.spacing_m;
        let min = Vec3A::from_array(self.min_m);
        let ext = Vec3A::from_array(self.max_m) - min;
        let n = [0, 1, 2].map(|a| lattice_count(ext[a], s));
        let mut points = Vec::with_capacity(n[0] * n[1] * n[2]);
        let keeps = self.keeps();
        for i in 0..n[0] {
            for j in 0..n[1] {
                for k in 0..n[2] {
                    let p = min + (Vec3A::new(i as f32, j as f32, k as f32) + 0.5) * s;
                    if keeps(p) {
                        points.push(p);
                    }
                }
            }
        }
        let lava = store.phase_mut(self.phase);
        let range = lava.push_default(points.len());
        lava.vec3_mut(attrs::POSITION.name)?[range.clone()].copy_from_slice(&points);
        lava.vec3_mut(attrs::VELOCITY.name)?[range.clone()].fill(Vec3A::from_array(self.velocity_m_s));
        let density = self.density_kg_m3.unwrap_or(scene.rest_density_kg_m3());
        lava.f32_mut(attrs::MASS.name)?[range.clone()].fill(density * scene.particle_volume_m3());
        if let Some(t) = self.temperature(scene) {
            lava.f32_mut(attrs::TEMPERATURE.name)?[range.clone()].fill(t);
        }
        Ok(range)
    }

    fn max_particles(&self, scene: &SceneConfig) -> f64 {
        (0..3).map(|a| lattice_count_f64(self.max_m[a] - self.min_m[a], scene.spacing_m)).product()
    }

    fn fluid_region(&self) -> Option<Aabb> {
        Some(Aabb { min: self.min_m.into(), max: self.max_m.into() })
    }
}

/// Two unit vectors that complete the unit vector `n` to a right-handed orthonormal basis (n, e1, e2).
pub fn orthonormal_basis(n: Vec3A) -> (Vec3A, Vec3A) {
    let helper = if n.x.abs() < 0.9 { Vec3A::X } else { Vec3A::Y };
    let e1 = n.cross(helper).normalize();
    (e1, n.cross(e1))
}

/// A boundary particle: position, normal (towards the fluid) and depth behind the wall's face along it, m.
type WallPoint = (Vec3A, Vec3A, f32);

/// Appends boundary particles with normals and face depths (and optionally a temperature) to the store.
fn push_boundary(
    store: &mut ParticleStore,
    points: &[WallPoint],
    temperature_k: Option<f32>,
) -> Result<std::ops::Range<usize>, StoreError> {
    let b = store.phase_mut(Phase::Boundary);
    let range = b.push_default(points.len());
    let [x, n, d] = b.columns_mut([attrs::POSITION.name, attrs::NORMAL.name, attrs::FACE_DEPTH.name])?;
    let (x, n, d) = (x.as_vec3_mut().expect("vec3"), n.as_vec3_mut().expect("vec3"), d.as_f32_mut().expect("f32"));
    for (k, (p, nn, depth)) in points.iter().enumerate() {
        x[range.start + k] = *p;
        n[range.start + k] = *nn;
        d[range.start + k] = *depth;
    }
    if let Some(t) = temperature_k {
        b.f32_mut(attrs::TEMPERATURE.name)?[range.clone()].fill(t);
    }
    Ok(range)
}

fn boundary_attrs(temperature_k: Option<f32>) -> (Phase, Vec<AttrDef>) {
    let mut v = vec![attrs::POSITION, attrs::NORMAL, attrs::FACE_DEPTH];
    if temperature_k.is_some() {
        v.push(attrs::TEMPERATURE);
    }
    (Phase::Boundary, v)
}

/// A closed (or open-top) tank: boundary particles in `layers` shells outside the interior box `min_m..max_m`,
/// normals pointing into the tank (towards the fluid); the interior's faces are the walls' faces (`face_depth`:
/// a particle's distance to the interior).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoundaryBox {
    /// Lower corner of the interior, m.
    pub min_m: [f32; 3],
    /// Upper corner of the interior, m.
    pub max_m: [f32; 3],
    /// Number of particle layers of the walls.
    #[serde(default = "two")]
    pub layers: u32,
    /// Leave the top (+y) open.
    #[serde(default)]
    pub open_top: bool,
    /// Wall temperature, K (adds a boundary temperature column).
    #[serde(default)]
    pub temperature_k: Option<f32>,
}

#[typetag::serde(name = "boundary_box")]
impl Block for BoundaryBox {
    fn initialises(&self) -> (Phase, Vec<AttrDef>) {
        boundary_attrs(self.temperature_k)
    }

    fn validate(&self, _scene: &SceneConfig) -> Vec<ParamProblem> {
        let mut p = Vec::new();
        check_box(self.min_m, self.max_m, &mut p);
        check_temperature(self.temperature_k, &mut p);
        if self.layers == 0 || self.layers > 16 {
            p.push(ParamProblem { key: "layers", value: self.layers.to_string(), message: "must be in 1..=16".into() });
        }
        p
    }

    fn generate(&self, scene: &SceneConfig, store: &mut ParticleStore) -> Result<std::ops::Range<usize>, StoreError> {
        let s = scene.spacing_m;
        let min = Vec3A::from_array(self.min_m);
        let max = Vec3A::from_array(self.max_m);
        let n = [0, 1, 2].map(|a| lattice_count(max[a] - min[a], s) as i64);
        let l = self.layers as i64;
        let mut pts = Vec::new();
        // Cell-centred lattice extended by `layers` cells on every side; keep the cells outside the interior.
        for i in -l..n[0] + l {
            for j in -l..n[1] + l {
                for k in -l..n[2] + l {
                    let c = [i, j, k];
                    let inside = (0..3).all(|a| c[a] >= 0 && c[a] < n[a]);
                    if inside || (self.open_top && j >= n[1]) {
                        continue;
                    }
                    let p = min + (Vec3A::new(i as f32, j as f32, k as f32) + 0.5) * s;
                    // Normal: towards the interior, summed over the faces this cell lies beyond; depth: the
                    // distance to the interior (to the face behind which it lies, (layer + 1/2) spacings; to
                    // the edge or corner beyond two or three faces).
                    let (mut nrm, mut depth2) = (Vec3A::ZERO, 0.0f32);
                    for a in 0..3 {
                        let beyond = if c[a] < 0 {
                            nrm[a] += 1.0;
                            (-c[a]) as f32 - 0.5
                        } else if c[a] >= n[a] {
                            nrm[a] -= 1.0;
                            (c[a] - n[a]) as f32 + 0.5
                        } else {
                            0.0
                        };
                        depth2 += beyond * beyond;
                    }
                    pts.push((p, nrm.normalize_or_zero(), depth2.sqrt() * s));
                }
            }
        }
        push_boundary(store, &pts, self.temperature_k)
    }

    fn max_particles(&self, scene: &SceneConfig) -> f64 {
        let n = [0, 1, 2].map(|a| lattice_count_f64(self.max_m[a] - self.min_m[a], scene.spacing_m));
        let l = 2.0 * f64::from(self.layers);
        n.iter().map(|k| k + l).product::<f64>() - n.iter().product::<f64>()
    }
}

/// A square patch of a plane sampled with boundary particles, `layers` deep behind the plane, normal pointing
/// to the fluid side; the plane is the wall's face (`face_depth`: (layer + 1/2) spacings).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoundaryPlane {
    /// A point on the plane (centre of the patch), m.
    pub point_m: [f32; 3],
    /// Normal towards the fluid (normalised here).
    pub normal: [f32; 3],
    /// Edge length of the square patch, m.
    pub size_m: f32,
    #[serde(default = "two")]
    pub layers: u32,
    #[serde(default)]
    pub temperature_k: Option<f32>,
}

#[typetag::serde(name = "boundary_plane")]
impl Block for BoundaryPlane {
    fn initialises(&self) -> (Phase, Vec<AttrDef>) {
        boundary_attrs(self.temperature_k)
    }

    fn validate(&self, _scene: &SceneConfig) -> Vec<ParamProblem> {
        let mut p = Vec::new();
        let n = Vec3A::from_array(self.normal);
        if !n.is_finite() || n.length() < 1e-6 {
            p.push(ParamProblem {
                key: "normal",
                value: format!("{:?}", self.normal),
                message: "must be a finite non-zero vector".into(),
            });
        }
        if !(self.size_m.is_finite() && self.size_m > 0.0) {
            p.push(ParamProblem { key: "size_m", value: self.size_m.to_string(), message: "must be > 0".into() });
        }
        if self.layers == 0 || self.layers > 16 {
            p.push(ParamProblem { key: "layers", value: self.layers.to_string(), message: "must be in 1..=16".into() });
        }
        check_temperature(self.temperature_k, &mut p);
        p
    }

    fn generate(&self, scene: &SceneConfig, store: &mut ParticleStore) -> Result<std::ops::Range<usize>, StoreError> {
        let s = scene.spacing_m;
        let n = Vec3A::from_array(self.normal).normalize();
        let (e1, e2) = orthonormal_basis(n);
        let m = lattice_count(self.size_m, s);
        let origin = Vec3A::from_array(self.point_m) - (e1 + e2) * (self.size_m * 0.5);
        let mut pts = Vec::with_capacity(m * m * self.layers as usize);
        for layer in 0..self.layers {
            for i in 0..m {
                for j in 0..m {
                    let p = origin + e1 * ((i as f32 + 0.5) * s) + e2 * ((j as f32 + 0.5) * s)
                        - n * ((layer as f32 + 0.5) * s);
                    pts.push((p, n, (layer as f32 + 0.5) * s));
                }
            }
        }
        push_boundary(store, &pts, self.temperature_k)
    }

    fn max_particles(&self, scene: &SceneConfig) -> f64 {
        lattice_count_f64(self.size_m, scene.spacing_m).powi(2) * f64::from(self.layers)
    }
}

/// The height of a [`BoundaryHeightfield`] over (x, z), m.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(tag = "shape", rename_all = "snake_case", deny_unknown_fields)]
pub enum Height {
    /// h = base_m + slope[0] (x - origin_m[0]) + slope[1] (z - origin_m[1]): an inclined plane.
    Plane {
        #[serde(default)]
        base_m: f32,
        /// dh/dx and dh/dz, 1.
        slope: [f32; 2],
        #[serde(default)]
        origin_m: [f32; 2],
    },
    /// A sloped channel: h = base_m + slope (x - origin_x_m) + curvature_1_m (z - centre_z_m)^2, an inclined
    /// plane along x with a parabolic cross-section that keeps a flow in its middle.
    Channel {
        #[serde(default)]
        base_m: f32,
        /// dh/dx, 1.
        slope: f32,
        #[serde(default)]
        origin_x_m: f32,
        centre_z_m: f32,
        /// Curvature of the cross-section, 1/m.
        curvature_1_m: f32,
    },
    /// A Gaussian hill h = base_m + peak_m exp(-r^2 / (2 sigma_m^2)), r the distance from centre_m, with an
    /// optional crater: minus crater_depth_m exp(-r^2 / (2 crater_sigma_m^2)).
    Gaussian {
        centre_m: [f32; 2],
        peak_m: f32,
        sigma_m: f32,
        #[serde(default)]
        base_m: f32,
        #[serde(default)]
        crater_depth_m: f32,
        #[serde(default)]
        crater_sigma_m: Option<f32>,
    },
}

impl Height {
    /// h(x, z) and its gradient (dh/dx, dh/dz).
    pub fn eval(&self, x: f32, z: f32) -> (f32, [f32; 2]) {
        match *self {
            Height::Plane { base_m, slope, origin_m } => {
                (base_m + slope[0] * (x - origin_m[0]) + slope[1] * (z - origin_m[1]), slope)
            }
            Height::Channel { base_m, slope, origin_x_m, centre_z_m, curvature_1_m } => {
                let dz = z - centre_z_m;
                (base_m + slope * (x - origin_x_m) + curvature_1_m * dz * dz, [slope, 2.0 * curvature_1_m * dz])
            }
            Height::Gaussian { centre_m, peak_m, sigma_m, base_m, crater_depth_m, crater_sigma_m } => {
                let (dx, dz) = (x - centre_m[0], z - centre_m[1]);
                let r2 = dx * dx + dz * dz;
                let g = peak_m * (-r2 / (2.0 * sigma_m * sigma_m)).exp();
                // d/dx of A exp(-r^2 / (2 s^2)) = -A exp(...) dx / s^2.
                let mut h = base_m + g;
                let mut grad = [-g * dx / (sigma_m * sigma_m), -g * dz / (sigma_m * sigma_m)];
                if let Some(cs) = crater_sigma_m
                    && crater_depth_m != 0.0
                {
                    let c = crater_depth_m * (-r2 / (2.0 * cs * cs)).exp();
                    h -= c;
                    grad[0] += c * dx / (cs * cs);
                    grad[1] += c * dz / (cs * cs);
                }
                (h, grad)
            }
        }
    }

    fn validate(&self, p: &mut Vec<ParamProblem>) {
        let mut bad = |ok: bool, key: &'static str, value: String, message: &str| {
            if !ok {
                p.push(ParamProblem { key, value, message: message.into() });
            }
        };
        match self {
            Height::Plane { base_m, slope, origin_m } => {
                let all = [*base_m, slope[0], slope[1], origin_m[0], origin_m[1]];
                bad(all.iter().all(|v| v.is_finite()), "height", format!("{self:?}"), "must be finite");
            }
            Height::Channel { base_m, slope, origin_x_m, centre_z_m, curvature_1_m } => {
                let all = [*base_m, *slope, *origin_x_m, *centre_z_m, *curvature_1_m];
                bad(all.iter().all(|v| v.is_finite()), "height", format!("{self:?}"), "must be finite");
            }
            Height::Gaussian { peak_m, sigma_m, crater_depth_m, crater_sigma_m, .. } => {
                bad(peak_m.is_finite(), "height.peak_m", peak_m.to_string(), "must be finite");
                bad(sigma_m.is_finite() && *sigma_m > 0.0, "height.sigma_m", sigma_m.to_string(), "must be > 0");
                bad(crater_depth_m.is_finite(), "height.crater_depth_m", crater_depth_m.to_string(), "must be finite");
                if let Some(cs) = crater_sigma_m {
                    bad(cs.is_finite() && *cs > 0.0, "height.crater_sigma_m", cs.to_string(), "must be > 0");
                }
                bad(
                    *crater_depth_m == 0.0 || crater_sigma_m.is_some(),
                    "height.crater_sigma_m",
                    "none".into(),
                    "a crater needs its width",
                );
            }
        }
    }
}

/// Ground given by a height function over a rectangle of (x, z): the lattice points of the scene's spacing in
/// a shell below the surface, `layers` spacings thick along the surface normal (so `layers / cos(slope)`
/// vertically: enough for the kernel support and the heat exchange, no solid volume), with the analytic
/// surface normal (pointing up, out of the ground) and an optional temperature. The points lie on the fluid
/// blocks' lattice, so the `lattice` boundary volume (spacing^3) applies. The wall's face (`face_depth`) is the
/// sampled surface, half a spacing above each column's top point along the normal, where the collision holds
/// the fluid; it lies within half a spacing of the height.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoundaryHeightfield {
    /// Lower (x, z) corner, m.
    pub min_m: [f32; 2],
    /// Upper (x, z) corner, m.
    pub max_m: [f32; 2],
    pub height: Height,
    #[serde(default = "two")]
    pub layers: u32,
    /// Ground temperature, K (adds a boundary temperature column).
    #[serde(default)]
    pub temperature_k: Option<f32>,
}

#[typetag::serde(name = "boundary_heightfield")]
impl Block for BoundaryHeightfield {
    fn initialises(&self) -> (Phase, Vec<AttrDef>) {
        boundary_attrs(self.temperature_k)
    }

    fn validate(&self, _scene: &SceneConfig) -> Vec<ParamProblem> {
        let mut p = Vec::new();
        check_box([self.min_m[0], 0.0, self.min_m[1]], [self.max_m[0], 1.0, self.max_m[1]], &mut p);
        self.height.validate(&mut p);
        check_temperature(self.temperature_k, &mut p);
        if self.layers == 0 || self.layers > 16 {
            p.push(ParamProblem { key: "layers", value: self.layers.to_string(), message: "must be in 1..=16".into() });
        }
        p
    }

    fn generate(&self, scene: &SceneConfig, store: &mut ParticleStore) -> Result<std::ops::Range<usize>, StoreError> {
        let s = scene.spacing_m;
        let nx = lattice_count(self.max_m[0] - self.min_m[0], s);
        let nz = lattice_count(self.max_m[1] - self.min_m[1], s);
        let mut pts = Vec::new();
        for i in 0..nx {
            for k in 0..nz {
                let x = self.min_m[0] + (i as f32 + 0.5) * s;
                let z = self.min_m[1] + (k as f32 + 0.5) * s;
                let (h, g) = self.height.eval(x, z);
                let n = Vec3A::new(-g[0], 1.0, -g[1]).normalize();
                let thick = self.layers as f32 * s / n.y;
                // Lattice heights y_j = (j + 0.5) s in (h - thick, h].
                let top = (h / s - 0.5).floor() as i64;
                let bottom = ((h - thick) / s - 0.5).floor() as i64 + 1;
                // The face is where the collision holds the fluid: half a spacing above the column's top
                // point along the normal (within half a spacing of the height h).
                for j in bottom..=top {
                    pts.push((Vec3A::new(x, (j as f32 + 0.5) * s, z), n, (0.5 + (top - j) as f32 * n.y) * s));
                }
            }
        }
        push_boundary(store, &pts, self.temperature_k)
    }

    /// Every column holds `layers / n_y + 1` lattice heights at most; `1 / n_y` is bounded by the steepest
    /// slope, sampled on a coarse grid (64 x 64 columns) of the patch with a margin of 2.
    fn max_particles(&self, scene: &SceneConfig) -> f64 {
        let s = scene.spacing_m;
        let columns =
            lattice_count_f64(self.max_m[0] - self.min_m[0], s) * lattice_count_f64(self.max_m[1] - self.min_m[1], s);
        let steepest = (0..64)
            .flat_map(|i| (0..64).map(move |k| (i, k)))
            .map(|(i, k)| {
                let x = self.min_m[0] + (self.max_m[0] - self.min_m[0]) * (i as f32 + 0.5) / 64.0;
                let z = self.min_m[1] + (self.max_m[1] - self.min_m[1]) * (k as f32 + 0.5) / 64.0;
                let (_, g) = self.height.eval(x, z);
                f64::from((1.0 + g[0] * g[0] + g[1] * g[1]).sqrt())
            })
            .fold(1.0f64, f64::max);
        columns * (f64::from(self.layers) * 2.0 * steepest + 1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The analytic gradients of the Gaussian hill with a crater and of the channel match central differences.
    #[test]
    fn heightfield_gradient_matches_differences() {
        let h = Height::Gaussian {
            centre_m: [0.5, 0.5],
            peak_m: 0.6,
            sigma_m: 0.3,
            base_m: 0.1,
            crater_depth_m: 0.2,
            crater_sigma_m: Some(0.08),
        };
        let e = 1e-3f32;
        let channel =
            Height::Channel { base_m: 0.8, slope: -0.4, origin_x_m: 0.1, centre_z_m: 0.3, curvature_1_m: 2.0 };
        for (x, z, h) in [(0.3f32, 0.45f32, &h), (0.55, 0.52, &h), (0.9, 0.2, &h), (0.5, 0.5, &h), (0.7, 0.1, &channel)]
        {
            let (_, g) = h.eval(x, z);
            let dx = (h.eval(x + e, z).0 - h.eval(x - e, z).0) / (2.0 * e);
            let dz = (h.eval(x, z + e).0 - h.eval(x, z - e).0) / (2.0 * e);
            assert!((g[0] - dx).abs() < 2e-3 && (g[1] - dz).abs() < 2e-3, "at ({x}, {z}): {g:?} vs [{dx}, {dz}]");
        }
    }

    /// On an inclined plane the shell is `layers` spacings thick along the normal: every point lies below the
    /// surface by at most layers x spacing (normal distance), the points of a column are consecutive lattice
    /// heights, and the normals point up, out of the ground.
    #[test]
    fn heightfield_shell_has_its_normal_thickness() {
        let block = BoundaryHeightfield {
            min_m: [0.0, 0.0],
            max_m: [1.0, 0.4],
            height: Height::Plane { base_m: 0.6, slope: [-0.5, 0.0], origin_m: [0.0, 0.0] },
            layers: 3,
            temperature_k: Some(500.0),
        };
        let store = generated(&block, 0.02);
        let b = store.phase(Phase::Boundary);
        let (x, n) = (b.vec3("position").expect("x"), b.vec3("normal").expect("n"));
        let normal = Vec3A::new(0.5, 1.0, 0.0).normalize();
        let columns = 50 * 20;
        assert!(x.len() >= columns * 3 && x.len() <= columns * 4, "{} points for {columns} columns", x.len());
        let face = b.f32(attrs::FACE_DEPTH.name).expect("face depth");
        for ((p, nn), d) in x.iter().zip(n).zip(face) {
            let (h, _) = block.height.eval(p.x, p.z);
            let depth = (h - p.y) * normal.y;
            assert!((-1e-5..3.0 * 0.02 + 1e-5).contains(&depth), "point {p:?} at normal depth {depth}");
            assert!((*nn - normal).length() < 1e-6, "normal {nn:?}");
            // The sampled face: half a spacing above the column's top point, within half a spacing of h
            // vertically (here along the normal: n_y times that).
            let top = (h / 0.02 - 0.5).floor() * 0.02 + 0.01;
            assert!((d - (0.01 + (top - p.y) * normal.y)).abs() < 1e-6, "face depth {d} at {p:?}");
            assert!((d - depth).abs() <= 0.01 * normal.y + 1e-6, "face {d} m vs the height's {depth} m");
        }
        assert!(b.f32("temperature").expect("T").iter().all(|&t| t == 500.0));
    }

    /// A cylinder inscribed in a box holds the lattice points within its radius (pi R^2 H / s^3 of them, to
    /// the lattice's rounding at the rim: 6320 against 6283 for R = 10 s, H = 20 s), centred on the box's axis;
    /// an elliptic one along x keeps its two half-widths; without the axis the box is full.
    #[test]
    fn cylinder_keeps_the_points_inside_its_radius() {
        let s = 0.01f32;
        let column = |axis, max_m| FluidBox {
            min_m: [-0.1, 0.0, -0.1],
            max_m,
            velocity_m_s: [0.0; 3],
            phase: Phase::Lava,
            density_kg_m3: None,
            temperature_k: None,
            cylinder_axis: axis,
        };
        let store = generated(&column(Some(CylinderAxis::Y), [0.1, 0.2, 0.1]), s);
        let x = store.phase(Phase::Lava).vec3("position").expect("x");
        let ideal = std::f32::consts::PI * 0.1 * 0.1 * 0.2 / (s * s * s);
        assert!((x.len() as f32 - ideal).abs() < 0.01 * ideal, "{} points for {ideal}", x.len());
        assert_eq!(x.len(), 6320);
        assert!(x.iter().all(|p| p.x * p.x + p.z * p.z <= 0.1 * 0.1 + 1e-6), "a point outside the radius");
        let mean = x.iter().fold(Vec3A::ZERO, |a, p| a + *p) / x.len() as f32;
        assert!(mean.x.abs() < 1e-5 && mean.z.abs() < 1e-5 && (mean.y - 0.1).abs() < 1e-5, "centred: {mean:?}");
        // Along x in a box 0.2 m long, 0.2 m high and 0.4 m deep: an ellipse of half-widths 0.1 and 0.2 m.
        let store = generated(&column(Some(CylinderAxis::X), [0.1, 0.2, 0.3]), s);
        let x = store.phase(Phase::Lava).vec3("position").expect("x");
        let ideal = std::f32::consts::PI * 0.1 * 0.2 * 0.2 / (s * s * s);
        assert!((x.len() as f32 - ideal).abs() < 0.01 * ideal, "{} points for {ideal}", x.len());
        let q = |p: &Vec3A| ((p.y - 0.1) / 0.1).powi(2) + ((p.z - 0.1) / 0.2).powi(2);
        assert!(x.iter().all(|p| q(p) <= 1.0 + 1e-5) && x.iter().any(|p| (p.z - 0.295).abs() < 1e-5));
        let store = generated(&column(None, [0.1, 0.2, 0.1]), s);
        assert_eq!(store.phase(Phase::Lava).len(), 20 * 20 * 20);
    }

    fn generated(block: &dyn Block, spacing: f32) -> ParticleStore {
        let scene: SceneConfig = toml::from_str(&format!(
            "domain_min_m = [-1.0, -1.0, -1.0]\ndomain_max_m = [2.0, 2.0, 2.0]\nspacing_m = {spacing}\n\
             end_time_s = 1.0\noutput_every_s = 1.0\ntime_step = {{ policy = \"fixed\", dt_s = 0.001 }}"
        ))
        .expect("scene");
        let mut store = ParticleStore::new();
        let (phase, defs) = block.initialises();
        for d in &defs {
            store.phase_mut(phase).ensure(d).expect("column");
        }
        block.generate(&scene, &mut store).expect("generate");
        store
    }

    /// The walls' faces: a plane's layers lie (k + 1/2) spacings behind it; a box's wall particles at their
    /// distance from the interior (their layer's (k + 1/2) spacings beyond one face; at an edge, the diagonal
    /// distance to it); and a fluid particle of the first layer in front of a wall gets the face factor 2 from
    /// the first wall layer (`WallFace`).
    #[test]
    fn walls_know_where_their_faces_are() {
        let s = 0.1f32;
        let plane = BoundaryPlane {
            point_m: [0.0, 0.0, 0.0],
            normal: [0.0, 2.0, 0.0],
            size_m: 0.4,
            layers: 3,
            temperature_k: None,
        };
        let store = generated(&plane, s);
        let b = store.phase(Phase::Boundary);
        let (x, d) = (b.vec3("position").expect("x"), b.f32(attrs::FACE_DEPTH.name).expect("depth"));
        for (p, d) in x.iter().zip(d) {
            assert!((d + p.y).abs() < 1e-6, "plane particle at y = {} with face depth {d}", p.y);
        }
        let face = crate::kernel::WallFace::new(s);
        let beta = face.factor(Vec3A::new(0.05, 0.05, 0.05), x[0], Vec3A::Y, d[0]);
        assert!((beta - 2.0).abs() < 1e-5, "first layers' face factor {beta}");

        let tank = BoundaryBox { min_m: [0.0; 3], max_m: [0.4; 3], layers: 2, open_top: false, temperature_k: None };
        let store = generated(&tank, s);
        let b = store.phase(Phase::Boundary);
        let (x, d) = (b.vec3("position").expect("x"), b.f32(attrs::FACE_DEPTH.name).expect("depth"));
        for (p, d) in x.iter().zip(d) {
            let beyond = Vec3A::from_array([0, 1, 2].map(|a| (-p[a]).max(p[a] - 0.4).max(0.0)));
            assert!((d - beyond.length()).abs() < 1e-5, "box particle {p:?} with face depth {d}");
        }
        assert!(d.iter().any(|&d| (d - 0.05).abs() < 1e-6) && d.iter().any(|&d| (d - 0.15).abs() < 1e-6));
        assert!(d.iter().any(|&d| (d - 0.05 * 2f32.sqrt()).abs() < 1e-6), "an edge particle");
    }
}
