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
        && !(t.is_finite() && t > 0.0)
    {
        problems.push(ParamProblem {
            key: "temperature_k",
            value: t.to_string(),
            message: "must be a finite temperature > 0 K".into(),
        });
    }
}

/// A box of fluid particles on a cubic lattice at the scene spacing (cell-centred, so a box of width w holds
/// w/spacing particles per axis), with mass rest_density * spacing^3.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FluidBox {
    /// Lower corner, m.
    pub min_m: [f32; 3],
    /// Upper corner, m.
    pub max_m: [f32; 3],
    /// Initial velocity, m/s.
    #[serde(default = "zero3")]
    pub velocity_m_s: [f32; 3],
    /// Initial temperature, K; when set, the lava gets a temperature column.
    #[serde(default)]
    pub temperature_k: Option<f32>,
}

#[typetag::serde(name = "fluid_box")]
impl Block for FluidBox {
    fn initialises(&self) -> (Phase, Vec<AttrDef>) {
        let mut v = vec![attrs::POSITION, attrs::VELOCITY, attrs::MASS];
        if self.temperature_k.is_some() {
            v.push(attrs::TEMPERATURE);
        }
        (Phase::Lava, v)
    }

    fn validate(&self, _scene: &SceneConfig) -> Vec<ParamProblem> {
        let mut p = Vec::new();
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
        for i in 0..n[0] {
            for j in 0..n[1] {
                for k in 0..n[2] {
                    points.push(min + (Vec3A::new(i as f32, j as f32, k as f32) + 0.5) * s);
                }
            }
        }
        let lava = store.phase_mut(Phase::Lava);
        let range = lava.push_default(points.len());
        lava.vec3_mut(attrs::POSITION.name)?[range.clone()].copy_from_slice(&points);
        lava.vec3_mut(attrs::VELOCITY.name)?[range.clone()].fill(Vec3A::from_array(self.velocity_m_s));
        lava.f32_mut(attrs::MASS.name)?[range.clone()].fill(scene.rest_density_kg_m3 * scene.particle_volume_m3());
        if let Some(t) = self.temperature_k {
            lava.f32_mut(attrs::TEMPERATURE.name)?[range.clone()].fill(t);
        }
        Ok(range)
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

/// Appends boundary particles with normals (and optionally a temperature) to the store.
fn push_boundary(
    store: &mut ParticleStore,
    points: &[(Vec3A, Vec3A)],
    temperature_k: Option<f32>,
) -> Result<std::ops::Range<usize>, StoreError> {
    let b = store.phase_mut(Phase::Boundary);
    let range = b.push_default(points.len());
    let [x, n] = b.columns_mut([attrs::POSITION.name, attrs::NORMAL.name])?;
    let (x, n) = (x.as_vec3_mut().expect("vec3"), n.as_vec3_mut().expect("vec3"));
    for (k, (p, nn)) in points.iter().enumerate() {
        x[range.start + k] = *p;
        n[range.start + k] = *nn;
    }
    if let Some(t) = temperature_k {
        b.f32_mut(attrs::TEMPERATURE.name)?[range.clone()].fill(t);
    }
    Ok(range)
}

fn boundary_attrs(temperature_k: Option<f32>) -> (Phase, Vec<AttrDef>) {
    let mut v = vec![attrs::POSITION, attrs::NORMAL];
    if temperature_k.is_some() {
        v.push(attrs::TEMPERATURE);
    }
    (Phase::Boundary, v)
}

/// A closed (or open-top) tank: boundary particles in `layers` shells outside the interior box `min_m..max_m`,
/// normals pointing into the tank (towards the fluid).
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
                    // Normal: towards the interior, summed over the faces this cell lies beyond.
                    let mut nrm = Vec3A::ZERO;
                    for a in 0..3 {
                        if c[a] < 0 {
                            nrm[a] += 1.0;
                        } else if c[a] >= n[a] {
                            nrm[a] -= 1.0;
                        }
                    }
                    pts.push((p, nrm.normalize_or_zero()));
                }
            }
        }
        push_boundary(store, &pts, self.temperature_k)
    }
}

/// A square patch of a plane sampled with boundary particles, `layers` deep behind the plane, normal pointing
/// to the fluid side.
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
                    pts.push((p, n));
                }
            }
        }
        push_boundary(store, &pts, self.temperature_k)
    }
}
