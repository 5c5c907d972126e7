//! The files of an output frame's artifacts: a surface mesh as binary PLY (little endian; opens in Blender,
//! ParaView, MeshLab) with per-vertex position, normal, colour, temperature and solid share, and per-face
//! `solid` (1 on the solid lava surface) and `temperature` (the mean of its vertices, the paper's mesh
//! temperature); an image as PNG. Files are written to a temporary name and renamed,
//! so a frame file on disk is always whole.

use std::path::{Path, PathBuf};

use thiserror::Error;
use volcano_core::{Artifact, ArtifactData, Image, Mesh};

#[derive(Debug, Error)]
pub enum FrameFileError {
    #[error("writing {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("encoding {path}: {message}")]
    Encode { path: PathBuf, message: String },
    #[error("stage name {name:?} {problem}: refused as a path in {}", .out_dir.display())]
    Outside { name: String, problem: &'static str, out_dir: PathBuf },
}

/// `<out_dir>/<stage><suffix>`, refused unless the stage name is an identifier
/// ([`volcano_core::schedule::name_problem`]): every file a run writes for a stage stays inside its output folder,
/// whatever a pipeline (or a checkpoint's stored pipeline) names its stages.
pub fn stage_path(out_dir: &Path, stage: &str, suffix: &str) -> Result<PathBuf, FrameFileError> {
    match volcano_core::schedule::name_problem(stage) {
        Some(problem) => Err(FrameFileError::Outside { name: stage.into(), problem, out_dir: out_dir.to_path_buf() }),
        None => Ok(out_dir.join(format!("{stage}{suffix}"))),
    }
}

/// The PLY bytes of a mesh. Vertex properties: x y z nx ny nz (float), red green blue (uchar), and
/// temperature (float, K) / solid_fraction (float) when the mesh has them; faces: vertex_indices (uchar count,
/// int indices), solid (uchar) and temperature (float, K, with vertex temperatures).
pub fn mesh_ply(mesh: &Mesh, comment: &str) -> Vec<u8> {
    let n = mesh.positions.len();
    let with_t = mesh.temperature_k.len() == n && n > 0;
    let with_s = mesh.solid_fraction.len() == n && n > 0;
    let with_c = mesh.colors.len() == n && n > 0;
    let with_n = mesh.normals.len() == n && n > 0;
    let mut h = format!("ply\nformat binary_little_endian 1.0\ncomment {comment}\nelement vertex {n}\n");
    h += "property float x\nproperty float y\nproperty float z\n";
    if with_n {
        h += "property float nx\nproperty float ny\nproperty float nz\n";
    }
    if with_c {
        h += "property uchar red\nproperty uchar green\nproperty uchar blue\n";
    }
    if with_t {
        h += "property float temperature\n";
    }
    if with_s {
        h += "property float solid_fraction\n";
    }
    h += &format!(
        "element face {}\nproperty list uchar int vertex_indices\nproperty uchar solid\n",
        mesh.triangles.len()
    );
    if with_t {
        h += "property float temperature\n";
    }
    h += "end_header\n";
    let mut out = h.into_bytes();
    out.reserve(n * 33 + mesh.triangles.len() * 14);
    for v in 0..n {
        for c in mesh.positions[v].to_array() {
            out.extend_from_slice(&c.to_le_bytes());
        }
        if with_n {
            for c in mesh.normals[v].to_array() {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
        if with_c {
            out.extend_from_slice(&mesh.colors[v]);
        }
        if with_t {
            out.extend_from_slice(&mesh.temperature_k[v].to_le_bytes());
        }
        if with_s {
            out.extend_from_slice(&mesh.solid_fraction[v].to_le_bytes());
        }
    }
    for (t, tri) in mesh.triangles.iter().enumerate() {
        out.push(3);
        for &i in tri {
            out.extend_from_slice(&(i as i32).to_le_bytes());
        }
        out.push(u8::from(mesh.triangle_is_solid(t)));
        if with_t {
            out.extend_from_slice(&mesh.triangle_temperature_k(t).unwrap_or(f32::NAN).to_le_bytes());
        }
    }
    out
}

/// The PNG bytes of an image.
pub fn image_png(image: &Image) -> Result<Vec<u8>, String> {
    use image::ImageEncoder;
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(&image.rgb, image.width, image.height, image::ColorType::Rgb8)
        .map_err(|e| e.to_string())?;
    Ok(out)
}

/// Writes `bytes` to `path` whole: to `path.tmp` first, then renamed; a failed write (a full disk) removes
/// its temporary file.
pub fn write_whole(path: &Path, bytes: &[u8]) -> Result<(), FrameFileError> {
    let io = |source| FrameFileError::Io { path: path.to_path_buf(), source };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).and_then(|()| std::fs::rename(&tmp, path)).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io(e)
    })
}

/// Whether `name` is one of the frame files [`write_artifact`] writes (`NNNNN.ply`, `NNNNN.png`) or their
/// temporary files.
pub fn is_frame_file(name: &str) -> bool {
    name.split_once('.').is_some_and(|(stem, ext)| {
        stem.len() == 5 && stem.bytes().all(|b| b.is_ascii_digit()) && matches!(ext, "ply" | "png" | "tmp")
    })
}

/// Writes an artifact of output frame `frame` as `<out_dir>/<stage>/<frame:05>.ply|png`; returns the path.
pub fn write_artifact(out_dir: &Path, frame: u64, time_s: f64, a: &Artifact) -> Result<PathBuf, FrameFileError> {
    let dir = stage_path(out_dir, &a.stage, "")?;
    match &a.data {
        ArtifactData::Mesh(m) => {
            let path = dir.join(format!("{frame:05}.ply"));
            let bytes = mesh_ply(m, &format!("Volcano surface `{}`, frame {frame}, t = {time_s} s", a.stage));
            write_whole(&path, &bytes)?;
            Ok(path)
        }
        ArtifactData::Image(im) => {
            let path = dir.join(format!("{frame:05}.png"));
            let bytes = image_png(im).map_err(|message| FrameFileError::Encode { path: path.clone(), message })?;
            write_whole(&path, &bytes)?;
            Ok(path)
        }
    }
}
