//! Particle snapshots out of a run log, for other tools: frame N of every phase (its latest snapshot at or before
//! the frame: a phase is logged when it changes) as a binary PLY
//! (little endian: opens in Blender, ParaView, MeshLab, CloudCompare) or a legacy VTK file (ParaView, VisIt),
//! with the position, the particle id and every exported attribute (vectors as `name_x`, `name_y`, `name_z` in
//! PLY, as VTK vectors in VTK). Frames are the run's output frames, numbered from 0 (t = 0) like the statistics.

use std::path::{Path, PathBuf};

use thiserror::Error;

use crate::run_log::{
    FLOAT32, LogError, PointSnapshot, TOPIC_BOUNDARY_CHANGES, TOPIC_PARTICLES, TOPIC_STATS, UINT8, UINT32, read_json,
    read_points,
};

#[derive(Debug, Error)]
pub enum ExportError {
    #[error(transparent)]
    Log(#[from] LogError),
    #[error("{log}: frame {frame} does not exist; the log's last frame is {last}")]
    NoFrame { log: PathBuf, frame: usize, last: usize },
    #[error("{log}: frame {frame} has no particle snapshot: the run logged them {}", if *.every == 0 { "never (snapshots off)".to_string() } else { format!("every {} frames", .every) })]
    NotASnapshotFrame { log: PathBuf, frame: usize, every: u64 },
    #[error("{log}: no particle snapshot at frame {frame} (t = {time_s} s)")]
    NoParticles { log: PathBuf, frame: usize, time_s: f64 },
    #[error("writing {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
}

/// Output format of [`export_frame`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Ply,
    Vtk,
}

/// One phase's snapshot.
struct Snapshot {
    phase: String,
    points: PointSnapshot,
}

fn ply(s: &Snapshot) -> Vec<u8> {
    let mut header = format!("ply\nformat binary_little_endian 1.0\ncomment Volcano particles: {}\n", s.phase);
    let p = &s.points;
    header += &format!("element vertex {}\n", p.len());
    for f in &p.fields {
        let ty = match f.kind {
            UINT8 => "uchar",
            UINT32 => "uint",
            _ => "float",
        };
        header += &format!("property {ty} {}\n", f.name);
    }
    header += "end_header\n";
    // The snapshot's points are packed in field order without padding: exactly PLY's binary vertex layout.
    let mut out = header.into_bytes();
    out.extend_from_slice(&p.data);
    out
}

fn vtk(snap: &Snapshot) -> String {
    let s = &snap.points;
    let n = s.len();
    let off = |name: &str| s.field(name).map(|f| f.offset);
    let mut out = format!("# vtk DataFile Version 3.0\nVolcano particles: {}\nASCII\nDATASET POLYDATA\n", snap.phase);
    out += &format!("POINTS {n} float\n");
    let (ox, oy, oz) = (off("x").unwrap_or(0), off("y").unwrap_or(4), off("z").unwrap_or(8));
    for i in 0..n {
        out += &format!("{} {} {}\n", s.f32_at(i, ox), s.f32_at(i, oy), s.f32_at(i, oz));
    }
    out += &format!("VERTICES {n} {}\n", 2 * n);
    for i in 0..n {
        out += &format!("1 {i}\n");
    }
    out += &format!("POINT_DATA {n}\n");
    let mut k = 0;
    let fields = &s.fields;
    while k < fields.len() {
        let f = &fields[k];
        if ["x", "y", "z"].contains(&f.name.as_str()) {
            k += 1;
            continue;
        }
        // name_x, name_y, name_z in a row: one VTK vector.
        if let Some(base) = f.name.strip_suffix("_x")
            && fields.get(k + 2).is_some_and(|z| z.name == format!("{base}_z"))
        {
            out += &format!("VECTORS {base} float\n");
            for i in 0..n {
                let o = f.offset;
                out += &format!("{} {} {}\n", s.f32_at(i, o), s.f32_at(i, o + 4), s.f32_at(i, o + 8));
            }
            k += 3;
            continue;
        }
        let ty = if f.kind == FLOAT32 { "float" } else { "int" };
        out += &format!("SCALARS {} {ty} 1\nLOOKUP_TABLE default\n", f.name);
        for i in 0..n {
            match f.kind {
                FLOAT32 => out += &format!("{}\n", s.f32_at(i, f.offset)),
                UINT32 => out += &format!("{}\n", s.u32_at(i, f.offset)),
                _ => out += &format!("{}\n", s.data[i * s.stride + f.offset]),
            }
        }
        k += 1;
    }
    out
}

/// Writes frame `frame` of every phase with particles at that frame into `out_dir` as
/// `<phase>_frame<NNNN>.ply` (or `.vtk`); returns the files written.
pub fn export_frame(log: &Path, frame: usize, format: Format, out_dir: &Path) -> Result<Vec<PathBuf>, ExportError> {
    let stats = read_json(log, TOPIC_STATS)?;
    // By frame number (a resumed run's log starts at the checkpoint's frame, under its number; the same
    // numbers in every log of a run), by position in logs without numbers.
    let numbered = |f: &serde_json::Value| f["frame"].as_u64();
    let found = if stats.iter().all(|f| numbered(f).is_some()) {
        stats.iter().rev().find(|f| numbered(f) == Some(frame as u64))
    } else {
        stats.get(frame)
    };
    let Some(f) = found else {
        let last = stats.iter().enumerate().map(|(k, f)| numbered(f).map_or(k, |n| n as usize)).max().unwrap_or(0);
        return Err(ExportError::NoFrame { log: log.into(), frame, last });
    };
    let time_s = f["time_s"].as_f64().unwrap_or(0.0);
    let t_ns = (time_s.max(0.0) * 1e9).round() as u64;
    std::fs::create_dir_all(out_dir).map_err(|source| ExportError::Io { path: out_dir.into(), source })?;
    let mut written = Vec::new();
    // Logs that write a phase when it changed (`particles = on_change`): its state at frame N is its latest
    // snapshot at or before N (an empty one: no file). Older logs have a snapshot at every frame.
    let meta = crate::run_log::read_metadata(log)?;
    let on_change = meta.get("particles").is_some_and(|v| v == "on_change");
    let every: u64 = meta.get("snapshot_every_frames").and_then(|v| v.parse().ok()).unwrap_or(1);
    if !(crate::run_log::Snapshots { every_frames: every, stride: 1 }).at(frame as u64) {
        return Err(ExportError::NotASnapshotFrame { log: log.into(), frame, every });
    }
    for phase in ["lava", "boundary", "smoke"] {
        let snaps = read_points(log, &format!("{TOPIC_PARTICLES}{phase}"))?;
        let at = |m: &PointSnapshot| if on_change { m.time_ns <= t_ns + 1 } else { m.time_ns.abs_diff(t_ns) <= 1 };
        let Some(mut points) = snaps.into_iter().rev().find(at) else {
            continue;
        };
        if phase == "boundary" && on_change {
            let changes = read_points(log, TOPIC_BOUNDARY_CHANGES)?;
            points = crate::run_log::with_changes(points, &changes, t_ns)
                .map_err(|message| LogError::Format { path: log.into(), message })?;
        }
        if points.is_empty() {
            continue;
        }
        let snap = Snapshot { phase: phase.to_string(), points };
        let (path, bytes) = match format {
            Format::Ply => (out_dir.join(format!("{phase}_frame{frame:04}.ply")), ply(&snap)),
            Format::Vtk => (out_dir.join(format!("{phase}_frame{frame:04}.vtk")), vtk(&snap).into_bytes()),
        };
        std::fs::write(&path, bytes).map_err(|source| ExportError::Io { path: path.clone(), source })?;
        written.push(path);
    }
    if written.is_empty() {
        return Err(ExportError::NoParticles { log: log.into(), frame, time_s });
    }
    Ok(written)
}
