//! Surface extraction (the paper's section 5.1): once per output frame, marching cubes over the lava particles'
//! SPH volume field, with every grid vertex's temperature from eq 12 (T_v = sum_j T_j W_vj / sum_j W_vj)
//! computed in the same loop, interpolated linearly to the surface vertices; the mean of a triangle's three
//! vertices is its temperature. Vertices are coloured by a temperature colour map like Fig. 5 (configurable).
//! Each vertex also carries the solid share of the same average, so the fluid and the solid lava surfaces are
//! told apart (a triangle is solid when its vertices' mean share is above 1/2). See [`crate::surface::marching_cubes`].
//!
//! Frame stage: runs after the last step of every output frame. The mesh goes to the driver (a binary PLY per
//! frame, `<out>/<stage name>/NNNNN.ply`) and to the resource `surface` for the `render` stage.
//!
//! Reports `vertices` and `triangles`, and the mesh's edge topology: `open_edges` (edges with one triangle) and
//! `bad_edges` (more than two triangles, or two in the same direction), both 0 for a closed, manifold, oriented
//! surface, which the case table guarantees; anything else is also a warning of the frame (the run goes on).
//! The check is linear in the triangles (`Mesh::edge_report`): measured 0.41-0.52 s at the 6.5M triangles of
//! the 1.4M-particle wave block on 2 threads, where the extraction takes 5.5-7.5 s.
//!
//! Accesses: reads `lava.position` (and `lava.temperature`, `lava.state` unless `temperature` / `state` are
//! false); writes resource `surface`.

use std::sync::Arc;

use serde::{Deserialize, Serialize};
use volcano_core::stage::{Access, Cadence, StageInfo, Table2Column};
use volcano_core::{
    Artifact, ArtifactData, ColorMap, Mesh, ParamProblem, Phase, SceneConfig, Stage, StageError, StageReport,
    StepContext, attrs,
};

use crate::surface::marching_cubes::{SurfaceInput, SurfaceParams, reconstruct};

/// The resource holding the latest frame's surface (`Arc<Mesh>`).
pub const SURFACE_RESOURCE: &str = "surface";

/// `type = "surface_extraction"`.
#[volcano_core::stage_params]
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SurfaceExtraction {
    /// Particle radius, m (default: half the scene spacing).
    #[param(unit = "m", default)]
    pub particle_radius_m: Option<f32>,
    /// Smoothing length in particle radii; the kernel support is twice it.
    #[param(unit = "1", default = 2.0)]
    pub smoothing_length_radii: f32,
    /// Marching-cubes cell size in particle radii (0.5 is splashsurf's recommendation; 1.0 is 8x cheaper).
    #[param(unit = "1", default = 0.5)]
    pub cube_size_radii: f32,
    /// Iso value of the particle volume fraction.
    #[param(unit = "1", default = 0.6)]
    pub iso_threshold: f32,
    /// Carry eq 12's temperature (reads `lava.temperature`).
    #[param(unit = "", default = true)]
    pub temperature: bool,
    /// Carry the solid share (reads `lava.state`).
    #[param(unit = "", default = true)]
    pub state: bool,
    /// Colour map stops as [[temperature_k, [r, g, b]], ...], ascending (default: the lava map of Fig. 5).
    #[param(unit = "K, sRGB", default = ColorMap::lava())]
    pub color_map: ColorMap,
    /// Hand the mesh to the driver to write as PLY (false: only for `render`).
    #[param(unit = "", default = true)]
    pub write_mesh: bool,
}

impl SurfaceExtraction {
    /// The reconstruction settings for a scene.
    pub fn params(&self, scene: &SceneConfig) -> SurfaceParams {
        SurfaceParams {
            particle_radius_m: self.particle_radius_m.unwrap_or(0.5 * scene.spacing_m),
            smoothing_length_radii: self.smoothing_length_radii,
            cube_size_radii: self.cube_size_radii,
            iso_threshold: self.iso_threshold,
        }
    }
}

#[typetag::serde(name = "surface_extraction")]
impl Stage for SurfaceExtraction {
    fn accesses(&self) -> Vec<Access> {
        let mut a = vec![Access::read(Phase::Lava, attrs::POSITION)];
        if self.temperature {
            a.push(Access::read(Phase::Lava, attrs::TEMPERATURE));
        }
        if self.state {
            a.push(Access::read(Phase::Lava, attrs::STATE));
        }
        a.push(Access::write_resource(SURFACE_RESOURCE));
        a
    }

    fn cadence(&self) -> Cadence {
        Cadence::Frame
    }

    /// The mesh (kept as a resource for `render` until the next frame) and the extraction's scratch. Vertices
    /// scale with the lava's surface: measured 20 per lava particle in `eruption.toml` at 4 s (3.7k lava,
    /// cubes of a quarter spacing), taken to fall as n^(-1/3) for a larger flow of the same shape and as
    /// cube^-2, with two triangles each. The mesh keeps 29 bytes a vertex (position, temperature, solid share,
    /// key, boundary flag) and 12 a triangle. The extraction holds 40 bytes a triangle on top of it (the
    /// blocks' meshes, freed block by block as they are merged, and the (particle, block) pairs): measured as the
    /// peak RSS of `volcano surface` right after the reconstruction, less the input, the process base and the
    /// mesh, 224 MB for 6.38M triangles from the 1.38M-particle wave block (35 bytes a triangle; 267 MB, 42,
    /// before the merge freed the blocks). The frame files' PLY of the mesh, written after the extraction, is 34
    /// bytes a triangle (214.6 MB for the same mesh), under this. (95 bytes a triangle before 2026-12-21: the
    /// whole `volcano surface` process, its PLY bytes included.)
    fn memory(&self, m: &volcano_core::memory::MemoryInputs<'_>) -> Vec<volcano_core::memory::MemoryItem> {
        use volcano_core::memory::MemoryItem;
        let n = m.count(Phase::Lava);
        if n == 0 {
            return Vec::new();
        }
        let p = self.params(m.scene);
        let per_quarter = (m.scene.spacing_m / (4.0 * p.cube_m())).powi(2);
        let vertices = 20.0 * f64::from(per_quarter) * (3745.0 / n as f64).cbrt() * n as f64;
        let triangles = 2.0 * vertices;
        let mesh = (vertices * 29.0 + triangles * 12.0) as u64;
        vec![MemoryItem::resident("mesh", mesh), MemoryItem::scratch("extraction", (40.0 * triangles) as u64)]
    }

    fn validate(&self, scene: &SceneConfig) -> Vec<ParamProblem> {
        let mut p: Vec<ParamProblem> = self
            .params(scene)
            .problems()
            .into_iter()
            .map(|(key, value, message)| ParamProblem { key, value, message: message.into() })
            .collect();
        if let Some(m) = self.color_map.problem() {
            p.push(ParamProblem { key: "color_map", value: format!("{:?}", self.color_map.stops), message: m });
        }
        p
    }

    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        let params = self.params(ctx.scene);
        let lava = ctx.store.phase(Phase::Lava);
        let positions = lava.vec3(attrs::POSITION.name)?;
        let temperature_k = if self.temperature { Some(lava.f32(attrs::TEMPERATURE.name)?) } else { None };
        let solid: Option<Vec<bool>> = if self.state {
            Some(lava.u8(attrs::STATE.name)?.iter().map(|s| attrs::is_solid(*s)).collect())
        } else {
            None
        };
        let input = SurfaceInput { positions, temperature_k, solid: solid.as_deref() };
        let mut mesh: Mesh = reconstruct(&input, &params).map_err(|e| StageError::Failed(e.to_string()))?;
        mesh.color_by(&self.color_map);
        let edges = mesh.edge_report();
        let mut report = StageReport::default()
            .counter("vertices", mesh.positions.len() as f64)
            .counter("triangles", mesh.triangles.len() as f64)
            .counter("open_edges", edges.open as f64)
            .counter("bad_edges", edges.bad as f64);
        if edges.open > 0 || edges.bad > 0 {
            report = report.warning(format!(
                "the lava surface is not closed: {} of its {} edges have one triangle, {} more than two or two in the same \
                 direction",
                edges.open, edges.edges, edges.bad
            ));
        }
        let mesh = Arc::new(mesh);
        if self.write_mesh {
            ctx.artifacts.push(Artifact { stage: String::new(), data: ArtifactData::Mesh(mesh.clone()) });
        }
        ctx.resources.insert(SURFACE_RESOURCE, mesh);
        Ok(report)
    }
}

volcano_core::inventory::submit! {
    StageInfo {
        type_name: "surface_extraction",
        table2: Table2Column::Surface,
        summary: "per frame: marching cubes over the lava with eq 12 temperatures and a colour map (sec. 5.1)",
        params: SurfaceExtraction::PARAMS,
        example: "cube_size_radii = 1.0",
    }
}
