//! `volcano surface`: the surface extraction of a particle file, as a standalone tool (and the instrument of
//! the side-by-side comparison with splashsurf: same file, same parameters).

use std::path::Path;
use std::time::Instant;

use volcano_core::{ColorMap, EdgeReport, attrs};
use volcano_stages::surface::marching_cubes::{SurfaceInput, SurfaceParams, reconstruct};

/// What `volcano surface` did.
#[derive(Debug, Clone)]
pub struct SurfaceRun {
    pub particles: usize,
    pub vertices: usize,
    pub triangles: usize,
    pub with_temperature: bool,
    pub threads: usize,
    pub read_s: f64,
    pub reconstruct_s: f64,
    pub write_s: f64,
    /// The edge topology, when checked.
    pub edges: Option<EdgeReport>,
}

impl std::fmt::Display for SurfaceRun {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "{} particles -> {} vertices, {} triangles{}",
            self.particles,
            self.vertices,
            self.triangles,
            if self.with_temperature { ", with eq 12 temperatures" } else { "" }
        )?;
        if let Some(e) = self.edges {
            writeln!(
                f,
                "edges: {} ({} open, {} non-manifold or flipped){}",
                e.edges,
                e.open,
                e.bad,
                if e.open == 0 && e.bad == 0 { ": closed and manifold" } else { "" }
            )?;
        }
        write!(
            f,
            "reconstruction {:.3} s on {} threads (read {:.3} s, write {:.3} s)",
            self.reconstruct_s, self.threads, self.read_s, self.write_s
        )
    }
}

/// Why `volcano surface` failed.
#[derive(Debug, thiserror::Error)]
pub enum SurfaceError {
    #[error("{key} = {value}: {message}")]
    Param { key: &'static str, value: String, message: String },
    #[error(transparent)]
    Read(#[from] volcano_io::particle_file::ParticleFileError),
    #[error("starting {threads} worker threads: {message}")]
    Threads { threads: usize, message: String },
    #[error(transparent)]
    Write(#[from] volcano_io::frame_files::FrameFileError),
    #[error("{file}: {source}")]
    Extent { file: String, source: volcano_stages::surface::marching_cubes::ExtentError },
}

/// Reads `input`, reconstructs its surface with `params` on `threads` (all cores when None) and writes the mesh
/// to `out`; with `check`, also reports the mesh's edge topology.
pub fn surface_file(
    input: &Path,
    out: &Path,
    params: &SurfaceParams,
    threads: Option<usize>,
    check: bool,
) -> Result<SurfaceRun, SurfaceError> {
    if let Some((key, value, message)) = params.problems().into_iter().next() {
        return Err(SurfaceError::Param { key, value: value.to_string(), message: message.to_string() });
    }
    let t0 = Instant::now();
    let points = volcano_io::particle_file::read_ply_points(input)?;
    let read_s = t0.elapsed().as_secs_f64();
    let temperature = points.scalars.get(attrs::TEMPERATURE.name);
    let solid: Option<Vec<bool>> =
        points.scalars.get(attrs::STATE.name).map(|s| s.iter().map(|v| attrs::is_solid(*v as u8)).collect());
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads.unwrap_or(0))
        .build()
        .map_err(|e| SurfaceError::Threads { threads: threads.unwrap_or(0), message: e.to_string() })?;
    let t1 = Instant::now();
    let mut mesh = pool
        .install(|| {
            reconstruct(
                &SurfaceInput {
                    positions: &points.positions,
                    temperature_k: temperature.map(Vec::as_slice),
                    solid: solid.as_deref(),
                },
                params,
            )
        })
        .map_err(|source| SurfaceError::Extent { file: input.display().to_string(), source })?;
    mesh.color_by(&ColorMap::lava());
    let reconstruct_s = t1.elapsed().as_secs_f64();
    let t2 = Instant::now();
    let bytes = volcano_io::frame_files::mesh_ply(&mesh, &format!("volcano surface of {}", input.display()));
    volcano_io::frame_files::write_whole(out, &bytes)?;
    let write_s = t2.elapsed().as_secs_f64();
    Ok(SurfaceRun {
        particles: points.positions.len(),
        vertices: mesh.positions.len(),
        triangles: mesh.triangles.len(),
        with_temperature: temperature.is_some(),
        threads: pool.current_num_threads(),
        read_s,
        reconstruct_s,
        write_s,
        edges: check.then(|| mesh.edge_report()),
    })
}
