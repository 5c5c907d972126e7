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

/// Turns a mesh's vertices and normals from the axes of `from` to those of `to` (no work where they agree).
pub fn turn_mesh(m: &mut Mesh, from: volcano_core::UpAxis, to: volcano_core::UpAxis) {
    if from == to {
        return;
    }
    for v in m.positions.iter_mut().chain(m.normals.iter_mut()) {
        *v = glam::Vec3::from_array(to.apply(from.unapply(v.to_array())));
    }
}

/// A mesh of the scene's axes in the axes of `up`.
pub fn oriented_mesh(m: &Mesh, up: volcano_core::UpAxis) -> std::borrow::Cow<'_, Mesh> {
    if up == volcano_core::UpAxis::Y {
        return std::borrow::Cow::Borrowed(m);
    }
    let mut m = m.clone();
    turn_mesh(&mut m, volcano_core::UpAxis::Y, up);
    std::borrow::Cow::Owned(m)
}

/// Writes an artifact of output frame `frame` as `<out_dir>/<stage>/<frame:05>.ply|png`, a mesh in the axes of
/// `up` (the scene's `output_up`); returns the path.
pub fn write_artifact(
    out_dir: &Path,
    frame: u64,
    time_s: f64,
    a: &Artifact,
    up: volcano_core::UpAxis,
) -> Result<PathBuf, FrameFileError> {
    let dir = stage_path(out_dir, &a.stage, "")?;
    match &a.data {
        ArtifactData::Mesh(m) => {
            let path = dir.join(format!("{frame:05}.ply"));
            let comment = format!("Volcano surface `{}`, frame {frame}, t = {time_s} s, {up:?} up", a.stage);
            let bytes = mesh_ply(&oriented_mesh(m, up), &comment);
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

/// A surface mesh from the binary PLY [`mesh_ply`] writes (or any binary little-endian PLY of triangles with
/// `x y z` and optionally `nx ny nz`, `red green blue`, `temperature` and `solid_fraction` per vertex; other
/// properties are skipped, the faces' own properties too, as they follow from the vertices). Counts are
/// checked against the bytes there are before anything is allocated, and every index against the vertices.
pub fn read_mesh_ply(path: &Path) -> Result<Mesh, FrameFileError> {
    let bytes = std::fs::read(path).map_err(|source| FrameFileError::Io { path: path.into(), source })?;
    let bad = |message: String| FrameFileError::Encode { path: path.into(), message };
    let end = bytes.windows(11).position(|w| w == b"end_header\n").ok_or_else(|| bad("no `end_header` line".into()))?;
    let header = std::str::from_utf8(&bytes[..end]).map_err(|_| bad("the header is not text".into()))?;
    let body = &bytes[end + 11..];
    if !header.starts_with("ply\nformat binary_little_endian 1.0\n") {
        return Err(bad("not a binary little-endian PLY file".into()));
    }
    let size = |ty: &str| crate::particle_file::ply_type(ty).map(|t| t.0);
    // (element, count, properties as (name, type, list count type if a list)).
    type Property = (String, String, Option<String>);
    let mut elements: Vec<(String, usize, Vec<Property>)> = Vec::new();
    for (i, line) in header.lines().enumerate() {
        let f: Vec<&str> = line.split_whitespace().collect();
        let at = |m: &str| bad(format!("header line {}: {m}", i + 1));
        match f.as_slice() {
            ["element", name, n] => {
                elements.push((name.to_string(), n.parse().map_err(|_| at("bad count"))?, Vec::new()))
            }
            ["property", "list", count, ty, name] => {
                let e = elements.last_mut().ok_or_else(|| at("a property before any element"))?;
                e.2.push((name.to_string(), ty.to_string(), Some(count.to_string())));
            }
            ["property", ty, name] => {
                let e = elements.last_mut().ok_or_else(|| at("a property before any element"))?;
                e.2.push((name.to_string(), ty.to_string(), None));
            }
            _ => {}
        }
    }
    let [(vname, n, vprops), (fname, nf, fprops)] = elements.as_slice() else {
        return Err(bad("expected two elements, vertex and face".into()));
    };
    if vname != "vertex" || fname != "face" || vprops.iter().any(|p| p.2.is_some()) {
        return Err(bad("expected a vertex element without lists, then a face element".into()));
    }
    let mut offsets = std::collections::HashMap::new();
    let mut stride = 0;
    for (name, ty, _) in vprops {
        let s = size(ty).ok_or_else(|| bad(format!("vertex property {name}: unknown type {ty}")))?;
        offsets.insert(name.as_str(), (stride, ty.as_str()));
        stride += s;
    }
    // Faces: `list uchar int|uint vertex_indices` of 3, then fixed-size properties.
    let (first, rest) = fprops.split_first().ok_or_else(|| bad("the faces have no properties".into()))?;
    if first.0 != "vertex_indices" || first.2.as_deref() != Some("uchar") || size(&first.1) != Some(4) {
        return Err(bad("faces must start with `property list uchar int vertex_indices`".into()));
    }
    let mut face_extra = 0;
    for (name, ty, list) in rest {
        if list.is_some() {
            return Err(bad(format!("face property {name}: a second list is not supported")));
        }
        face_extra += size(ty).ok_or_else(|| bad(format!("face property {name}: unknown type {ty}")))?;
    }
    let face_stride = 1 + 12 + face_extra;
    let need = n.checked_mul(stride).and_then(|v| nf.checked_mul(face_stride).and_then(|f| v.checked_add(f)));
    if need != Some(body.len()) {
        return Err(bad(format!("{n} vertices and {nf} triangles announced, {} bytes after the header", body.len())));
    }
    let f32_at = |o: usize| f32::from_le_bytes([body[o], body[o + 1], body[o + 2], body[o + 3]]);
    let column = |name: &str| -> Result<Option<Vec<f32>>, FrameFileError> {
        match offsets.get(name) {
            None => Ok(None),
            Some((o, "float" | "float32")) => Ok(Some((0..*n).map(|v| f32_at(v * stride + o)).collect())),
            Some((_, ty)) => Err(bad(format!("vertex property {name} is {ty}, not float"))),
        }
    };
    let vec3 = |a: &str, b: &str, c: &str| -> Result<Option<Vec<glam::Vec3>>, FrameFileError> {
        Ok(match (column(a)?, column(b)?, column(c)?) {
            (Some(x), Some(y), Some(z)) => Some((0..*n).map(|v| glam::Vec3::new(x[v], y[v], z[v])).collect()),
            _ => None,
        })
    };
    let positions = vec3("x", "y", "z")?.ok_or_else(|| bad("the vertices need x, y and z".into()))?;
    let colors = match (offsets.get("red"), offsets.get("green"), offsets.get("blue")) {
        (Some((r, "uchar")), Some((g, "uchar")), Some((b, "uchar"))) => {
            (0..*n).map(|v| [body[v * stride + r], body[v * stride + g], body[v * stride + b]]).collect()
        }
        _ => Vec::new(),
    };
    let faces = &body[n * stride..];
    let mut triangles = Vec::with_capacity(*nf);
    for t in 0..*nf {
        let o = t * face_stride;
        if faces[o] != 3 {
            return Err(bad(format!("face {t} has {} vertices, not 3", faces[o])));
        }
        let idx = |k: usize| {
            u32::from_le_bytes([faces[o + 1 + 4 * k], faces[o + 2 + 4 * k], faces[o + 3 + 4 * k], faces[o + 4 + 4 * k]])
        };
        let tri = [idx(0), idx(1), idx(2)];
        if tri.iter().any(|&i| i as usize >= *n) {
            return Err(bad(format!("face {t} names vertex {:?} of {n}", tri)));
        }
        triangles.push(tri);
    }
    Ok(Mesh {
        positions,
        normals: vec3("nx", "ny", "nz")?.unwrap_or_default(),
        temperature_k: column("temperature")?.unwrap_or_default(),
        solid_fraction: column("solid_fraction")?.unwrap_or_default(),
        colors,
        triangles,
    })
}

/// The VTK XML PolyData bytes of a surface mesh (through `vtkio`): the triangles as polygons, per point the
/// normals, the colour (`color`, RGB bytes), `temperature` and `solid_fraction` where the mesh has them, per
/// cell `solid` (1 on the solid lava surface) and `temperature` (its vertices' mean, the paper's mesh
/// temperature), as in [`mesh_ply`].
pub fn mesh_vtp(mesh: &Mesh, title: &str) -> Result<Vec<u8>, String> {
    use vtkio::model::{Attribute, Attributes, DataArray, ElementType, IOBuffer, PolyDataPiece, VertexNumbers};
    let n = mesh.positions.len();
    let nt = mesh.triangles.len();
    let scalars = |name: &str, data: IOBuffer| {
        Attribute::DataArray(DataArray {
            name: name.into(),
            elem: ElementType::Scalars { num_comp: 1, lookup_table: None },
            data,
        })
    };
    let mut point = Vec::new();
    if mesh.normals.len() == n && n > 0 {
        let v: Vec<f32> = mesh.normals.iter().flat_map(|v| v.to_array()).collect();
        point.push(Attribute::DataArray(DataArray {
            name: "normals".into(),
            elem: ElementType::Normals,
            data: v.into(),
        }));
    }
    if mesh.colors.len() == n && n > 0 {
        let c: Vec<u8> = mesh.colors.iter().flatten().copied().collect();
        point.push(Attribute::DataArray(DataArray {
            name: "color".into(),
            elem: ElementType::Scalars { num_comp: 3, lookup_table: None },
            data: IOBuffer::U8(c),
        }));
    }
    if mesh.temperature_k.len() == n && n > 0 {
        point.push(scalars("temperature", IOBuffer::F32(mesh.temperature_k.clone())));
    }
    if mesh.solid_fraction.len() == n && n > 0 {
        point.push(scalars("solid_fraction", IOBuffer::F32(mesh.solid_fraction.clone())));
    }
    let mut cell = vec![scalars("solid", IOBuffer::U8((0..nt).map(|t| u8::from(mesh.triangle_is_solid(t))).collect()))];
    if mesh.temperature_k.len() == n && n > 0 {
        cell.push(scalars(
            "temperature",
            IOBuffer::F32((0..nt).map(|t| mesh.triangle_temperature_k(t).unwrap_or(f32::NAN)).collect()),
        ));
    }
    let polys = (nt > 0).then(|| VertexNumbers::XML {
        connectivity: mesh.triangles.iter().flatten().map(|&i| u64::from(i)).collect(),
        offsets: (1..=nt as u64).map(|t| 3 * t).collect(),
    });
    let piece = PolyDataPiece {
        points: IOBuffer::F32(mesh.positions.iter().flat_map(|p| p.to_array()).collect()),
        verts: None,
        lines: None,
        polys,
        strips: None,
        data: Attributes { point, cell },
    };
    polydata_xml(piece, title)
}

/// The VTK XML (`.vtp`, binary arrays, little endian) bytes of one PolyData piece, through `vtkio`.
pub fn polydata_xml(piece: vtkio::model::PolyDataPiece, title: &str) -> Result<Vec<u8>, String> {
    use vtkio::model::{ByteOrder, DataSet, Version, Vtk};
    let vtk = Vtk {
        version: Version::new_xml(1, 0),
        title: title.into(),
        byte_order: ByteOrder::LittleEndian,
        data: DataSet::inline(piece),
        file_path: None,
    };
    let mut out = Vec::new();
    vtk.write_xml(&mut out).map_err(|e| e.to_string())?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    /// A mesh written as PLY reads back the same; a file cut short, an index past the vertices, a face of four
    /// and a header announcing more than the file holds are errors naming the file, never a panic or an
    /// allocation of what the header claims.
    #[test]
    fn a_mesh_reads_back_and_bad_files_are_errors() {
        let mesh = Mesh {
            positions: vec![Vec3::ZERO, Vec3::X, Vec3::Y, Vec3::Z],
            normals: vec![Vec3::Z; 4],
            temperature_k: vec![1000.0, 1100.0, 1200.0, 1300.0],
            solid_fraction: vec![1.0, 1.0, 0.0, 0.5],
            colors: vec![[1, 2, 3]; 4],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
        };
        let dir = std::env::temp_dir().join(format!("volcano-mesh-ply-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("m.ply");
        let bytes = mesh_ply(&mesh, "test");
        std::fs::write(&path, &bytes).expect("write");
        let back = read_mesh_ply(&path).expect("read");
        assert_eq!(back, mesh);
        let vtp = String::from_utf8(mesh_vtp(&back, "t").expect("vtp")).expect("xml");
        assert!(vtp.contains("NumberOfPoints=\"4\"") && vtp.contains("NumberOfPolys=\"2\""), "{vtp}");
        let body = bytes.windows(11).position(|w| w == b"end_header\n").expect("header") + 11;
        // Four vertices of 35 bytes (position, normal, colour, temperature, solid share), then the first face.
        let face0 = body + 4 * 35 + 1;
        let mut bad_index = bytes.clone();
        bad_index[face0..face0 + 4].copy_from_slice(&9u32.to_le_bytes());
        let mut four = bytes.clone();
        four[face0 - 1] = 4;
        let huge = String::from_utf8_lossy(&bytes[..body])
            .replace("element vertex 4", "element vertex 99999999999999")
            .into_bytes();
        for (case, data, needle) in [
            ("short", bytes[..bytes.len() - 3].to_vec(), "bytes after the header"),
            ("index", bad_index, "names vertex"),
            ("four", four, "4 vertices"),
            ("huge", [huge, bytes[body..].to_vec()].concat(), "bytes after the header"),
            ("text", b"ply\nformat ascii 1.0\nend_header\n".to_vec(), "binary little-endian"),
        ] {
            std::fs::write(&path, data).expect("write");
            let e = read_mesh_ply(&path).expect_err(case).to_string();
            assert!(e.contains("m.ply") && e.contains(needle), "{case}: {e}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
