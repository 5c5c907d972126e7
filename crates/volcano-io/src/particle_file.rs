//! Particle files in: the vertices of a PLY file (binary little endian or ASCII; `volcano export` writes them,
//! and so do SPlisHSPlasH, splashsurf and most tools) as positions plus every scalar property, for
//! `volcano surface`. And a minimal writer of positions with optional scalars.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use glam::Vec3A;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum ParticleFileError {
    #[error("reading {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {message}")]
    Format { path: PathBuf, message: String },
}

/// The particles of a file.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Points {
    pub positions: Vec<Vec3A>,
    /// Every other vertex property, as f32, by name.
    pub scalars: BTreeMap<String, Vec<f32>>,
}

/// Reads one little-endian PLY scalar as f32.
type ReadScalar = fn(&[u8]) -> f32;

/// PLY scalar types: (size in bytes, reader of little-endian bytes).
pub(crate) fn ply_type(name: &str) -> Option<(usize, ReadScalar)> {
    Some(match name {
        "char" | "int8" => (1, |b| f32::from(b[0] as i8)),
        "uchar" | "uint8" => (1, |b| f32::from(b[0])),
        "short" | "int16" => (2, |b| f32::from(i16::from_le_bytes([b[0], b[1]]))),
        "ushort" | "uint16" => (2, |b| f32::from(u16::from_le_bytes([b[0], b[1]]))),
        "int" | "int32" => (4, |b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32),
        "uint" | "uint32" => (4, |b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32),
        "float" | "float32" => (4, |b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        "double" | "float64" => (8, |b| f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f32),
        _ => return None,
    })
}

/// Reads the `vertex` element of a PLY file (it must come first and have x, y, z).
pub fn read_ply_points(path: &Path) -> Result<Points, ParticleFileError> {
    let bytes = std::fs::read(path).map_err(|source| ParticleFileError::Io { path: path.into(), source })?;
    let bad = |message: String| ParticleFileError::Format { path: path.into(), message };
    let end = bytes
        .windows(10)
        .position(|w| w == b"end_header")
        .ok_or_else(|| bad("no `end_header` line: not a PLY file".into()))?;
    let body_start = bytes[end..].iter().position(|&b| b == b'\n').map_or(bytes.len(), |p| end + p + 1);
    let header = std::str::from_utf8(&bytes[..end]).map_err(|_| bad("the header is not text".into()))?;
    let mut lines = header.lines().enumerate();
    if lines.next().map(|(_, l)| l.trim()) != Some("ply") {
        return Err(bad("line 1 must be `ply`".into()));
    }
    let mut binary = None;
    let mut count = None;
    let mut props: Vec<(String, usize, ReadScalar)> = Vec::new();
    let mut in_vertex = false;
    for (i, line) in lines {
        let f: Vec<&str> = line.split_whitespace().collect();
        match f.as_slice() {
            ["format", "binary_little_endian", _] => binary = Some(true),
            ["format", "ascii", _] => binary = Some(false),
            ["format", other, _] => {
                return Err(bad(format!(
                    "line {}: format `{other}` is not supported (binary_little_endian, ascii)",
                    i + 1
                )));
            }
            ["element", name, n] => {
                if count.is_none() && *name != "vertex" {
                    return Err(bad(format!("line {}: the first element must be `vertex`, not `{name}`", i + 1)));
                }
                in_vertex = *name == "vertex" && count.is_none();
                if in_vertex {
                    count = Some(n.parse::<usize>().map_err(|_| bad(format!("line {}: bad count `{n}`", i + 1)))?);
                }
            }
            ["property", "list", ..] if in_vertex => {
                return Err(bad(format!("line {}: list properties of vertices are not supported", i + 1)));
            }
            ["property", ty, name] if in_vertex => {
                let (size, read) =
                    ply_type(ty).ok_or_else(|| bad(format!("line {}: unknown property type `{ty}`", i + 1)))?;
                props.push((name.to_string(), size, read));
            }
            _ => {}
        }
    }
    let binary = binary.ok_or_else(|| bad("no `format` line".into()))?;
    let n = count.ok_or_else(|| bad("no `element vertex` line".into()))?;
    let col = |name: &str| props.iter().position(|p| p.0 == name);
    let (Some(ix), Some(iy), Some(iz)) = (col("x"), col("y"), col("z")) else {
        return Err(bad("the vertices need x, y and z properties".into()));
    };
    // No allocation before the count is checked against the bytes there are (a header announcing 10^14
    // vertices aborted on its allocation): a binary vertex takes its stride, an ASCII one at least two bytes a
    // value (a digit and a separator).
    let stride: usize = props.iter().map(|p| p.1).sum();
    let body_len = bytes.len() - body_start;
    let least = if binary { stride } else { 2 * props.len() };
    if n.checked_mul(least).is_none_or(|need| need > body_len) {
        return Err(bad(format!(
            "{n} vertices announced, but the {body_len} bytes after the header hold at most {}",
            body_len / least.max(1)
        )));
    }
    let mut values: Vec<Vec<f32>> = vec![Vec::with_capacity(n); props.len()];
    if binary {
        let body = &bytes[body_start..];
        for v in 0..n {
            let mut o = v * stride;
            for (k, p) in props.iter().enumerate() {
                values[k].push((p.2)(&body[o..o + p.1]));
                o += p.1;
            }
        }
    } else {
        let text = std::str::from_utf8(&bytes[body_start..]).map_err(|_| bad("the ASCII body is not text".into()))?;
        let header_lines = header.lines().count() + 1;
        for (v, line) in text.lines().take(n).enumerate() {
            let f: Vec<&str> = line.split_whitespace().collect();
            if f.len() < props.len() {
                return Err(bad(format!(
                    "line {}: {} values, expected {}",
                    header_lines + v + 1,
                    f.len(),
                    props.len()
                )));
            }
            for (k, s) in f.iter().take(props.len()).enumerate() {
                let x = s
                    .parse::<f32>()
                    .map_err(|_| bad(format!("line {}: `{s}` is not a number", header_lines + v + 1)))?;
                values[k].push(x);
            }
        }
        if values[0].len() < n {
            return Err(bad(format!("{n} vertices announced, {} found", values[0].len())));
        }
    }
    let positions: Vec<Vec3A> = (0..n).map(|v| Vec3A::new(values[ix][v], values[iy][v], values[iz][v])).collect();
    let mut scalars = BTreeMap::new();
    for (k, p) in props.iter().enumerate() {
        if k != ix && k != iy && k != iz {
            scalars.insert(p.0.clone(), std::mem::take(&mut values[k]));
        }
    }
    if let Some(i) = positions.iter().position(|p: &Vec3A| !p.is_finite()) {
        return Err(bad(format!("vertex {i} is at {:?}: not a finite position", positions[i].to_array())));
    }
    Ok(Points { positions, scalars })
}

/// Binary PLY bytes of points with optional float scalars (each as long as the positions).
pub fn points_ply(positions: &[Vec3A], scalars: &[(&str, &[f32])]) -> Vec<u8> {
    let mut h = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\n",
        positions.len()
    );
    for (name, _) in scalars {
        h += &format!("property float {name}\n");
    }
    h += "end_header\n";
    let mut out = h.into_bytes();
    for (i, p) in positions.iter().enumerate() {
        for c in p.to_array() {
            out.extend_from_slice(&c.to_le_bytes());
        }
        for (_, v) in scalars {
            out.extend_from_slice(&v[i].to_le_bytes());
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn binary_and_ascii_points_read_back() {
        let dir = std::env::temp_dir().join(format!("volcano-points-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let x = vec![Vec3A::new(1.0, 2.0, 3.0), Vec3A::new(-1.0, 0.5, 0.25)];
        let t = [1000.0f32, 1200.0];
        let bin = dir.join("p.ply");
        std::fs::write(&bin, points_ply(&x, &[("temperature", &t)])).expect("write");
        let p = read_ply_points(&bin).expect("read");
        assert_eq!(p.positions, x);
        assert_eq!(p.scalars["temperature"], t);
        let ascii = dir.join("a.ply");
        let text = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n\
                    property uchar state\nend_header\n1 2 3 1\n-1 0.5 0.25 0\n";
        std::fs::write(&ascii, text).expect("write");
        let q = read_ply_points(&ascii).expect("read");
        assert_eq!(q.positions, x);
        assert_eq!(q.scalars["state"], [1.0, 0.0]);
        std::fs::write(&ascii, text.replace("-1 0.5 0.25 0", "-1 oops 0.25 0")).expect("write");
        let e = read_ply_points(&ascii).expect_err("bad number").to_string();
        assert!(e.contains("a.ply") && e.contains("line 10") && e.contains("`oops`"), "{e}");
        std::fs::write(&ascii, "not a ply").expect("write");
        assert!(read_ply_points(&ascii).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
