//! Particle snapshots out of a run log, for other tools: output frames of every phase (each frame's latest
//! snapshot at or before it: a phase is logged when it changes) as binary PLY (little endian: opens in Blender,
//! ParaView, MeshLab, CloudCompare), legacy VTK (ParaView, VisIt) or VTK XML PolyData (`.vtp`, binary, through
//! `vtkio`: ParaView, VTK, PyVista, Houdini), with the position, the particle id and every exported attribute
//! (vectors as `name_x`, `name_y`, `name_z` in PLY, as three-component arrays in VTK). VTP points come with
//! vertex cells (so ParaView's surface view draws them) and every attribute as a named array, and each phase gets
//! a `.pvd` collection listing its frames with their times in seconds, so ParaView opens the run as a time
//! series. Frames are the run's output frames, numbered from 0 (t = 0) like the statistics.
//!
//! A range or all of the frames are written in one pass over the log (its snapshots are read once, one at a
//! time, not once per frame), and the files of several frames at once in parallel. In VTP a phase that did not
//! change between frames (the static mountain) is written once and its collection names that file at every
//! frame.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use rayon::prelude::*;
use thiserror::Error;

use crate::run_log::{
    FLOAT32, LogError, PointSnapshot, TOPIC_BOUNDARY_CHANGES, TOPIC_PARTICLES, TOPIC_STATS, UINT8, UINT32,
};

#[derive(Debug, Error)]
pub enum ExportError {
    #[error(transparent)]
    Log(#[from] LogError),
    #[error("{log}: frame {frame} does not exist; the log's last frame is {last}")]
    NoFrame { log: PathBuf, frame: usize, last: usize },
    #[error("{log}: frame {frame} has no particle snapshot: the run logged them {}", snapshot_cadence(*.every))]
    NotASnapshotFrame { log: PathBuf, frame: usize, every: u64 },
    #[error("{log}: no particle snapshot at frame {frame} (t = {time_s} s)")]
    NoParticles { log: PathBuf, frame: usize, time_s: f64 },
    #[error("{log}: no frame from {first} to {last} has a particle snapshot: the run logged them {}", snapshot_cadence(*.every))]
    NoSnapshots { log: PathBuf, first: usize, last: usize, every: u64 },
    #[error("writing {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("encoding {path}: {message}")]
    Encode { path: PathBuf, message: String },
}

impl From<crate::frame_files::FrameFileError> for ExportError {
    fn from(e: crate::frame_files::FrameFileError) -> Self {
        use crate::frame_files::FrameFileError;
        match e {
            FrameFileError::Io { path, source } => ExportError::Io { path, source },
            FrameFileError::Encode { path, message } => ExportError::Encode { path, message },
            FrameFileError::Outside { ref out_dir, .. } => {
                ExportError::Encode { path: out_dir.clone(), message: e.to_string() }
            }
        }
    }
}

fn snapshot_cadence(every: u64) -> String {
    if every == 0 { "never (snapshots off)".to_string() } else { format!("every {every} frames") }
}

/// Output format of [`export`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Ply,
    Vtk,
    Vtp,
}

impl Format {
    /// `ply`, `vtk` or `vtp`.
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "ply" => Some(Format::Ply),
            "vtk" => Some(Format::Vtk),
            "vtp" => Some(Format::Vtp),
            _ => None,
        }
    }

    fn extension(self) -> &'static str {
        match self {
            Format::Ply => "ply",
            Format::Vtk => "vtk",
            Format::Vtp => "vtp",
        }
    }
}

/// Which axis is up in the files [`export`] writes (the scene's `output_up`, [`volcano_core::UpAxis`]).
pub use volcano_core::UpAxis as Up;

/// The up axis the run of a log wrote its own frame files in: its pipeline's `scene.output_up` (y when unset or
/// unreadable). The logged particles are always in the scene's axes.
pub fn logged_up(log: &Path) -> Result<Up, ExportError> {
    Ok(up_of(&crate::run_log::read_metadata(log)?))
}

/// [`logged_up`] from a log's metadata.
fn up_of(meta: &std::collections::BTreeMap<String, String>) -> Up {
    meta.get("pipeline_text")
        .and_then(|t| toml::from_str::<toml::Table>(t).ok())
        .and_then(|t| t.get("scene")?.get("output_up")?.as_str().and_then(Up::parse))
        .unwrap_or_default()
}

/// A snapshot with its positions and every vector field (`name_x`, `name_y`, `name_z` in a row) in the axes of
/// `up`.
fn oriented(s: &PointSnapshot, up: Up) -> PointSnapshot {
    let position = ["x", "y", "z"].map(|c| s.field(c).map(|f| (f.offset, f.kind)));
    let mut triplets: Vec<usize> = arrays(s).into_iter().filter(|a| a.1 == 3).map(|a| a.2.offset).collect();
    if let [Some((ox, FLOAT32)), Some((oy, FLOAT32)), Some((oz, FLOAT32))] = position
        && oy == ox + 4
        && oz == ox + 8
    {
        triplets.push(ox);
    }
    let mut out = s.clone();
    for i in 0..s.len() {
        for &o in &triplets {
            let [x, y, z] = up.apply([s.f32_at(i, o), s.f32_at(i, o + 4), s.f32_at(i, o + 8)]);
            for (k, v) in [x, y, z].into_iter().enumerate() {
                let at = i * s.stride + o + 4 * k;
                out.data[at..at + 4].copy_from_slice(&v.to_le_bytes());
            }
        }
    }
    out
}

/// Which output frames [`export`] writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Frames {
    /// One frame; an error when it has no snapshot or no particles.
    One(usize),
    /// The frames from the first to the last (both included) that have a snapshot.
    Range(usize, usize),
    /// Every frame that has a snapshot.
    All,
}

/// What [`export`] wrote.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Exported {
    /// The particle files, in frame order.
    pub files: Vec<PathBuf>,
    /// VTP: the collections (`<phase>.pvd`), each frame's file with its time.
    pub collections: Vec<PathBuf>,
    /// The frames exported.
    pub frames: usize,
}

/// One phase's snapshot.
struct Snapshot {
    phase: String,
    points: Arc<PointSnapshot>,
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

/// A snapshot's attributes as arrays: every field but x, y, z, with `name_x`, `name_y`, `name_z` (f32, packed in
/// a row) as one three-component array named `name`; (name, components, the first field).
fn arrays(s: &PointSnapshot) -> Vec<(String, usize, &crate::run_log::PointField)> {
    let fields = &s.fields;
    let mut out = Vec::new();
    let mut k = 0;
    while k < fields.len() {
        let f = &fields[k];
        if ["x", "y", "z"].contains(&f.name.as_str()) {
            k += 1;
        } else if let Some(base) = f.name.strip_suffix("_x")
            && let (Some(fy), Some(fz)) = (fields.get(k + 1), fields.get(k + 2))
            && fy.name == format!("{base}_y")
            && fz.name == format!("{base}_z")
            && [f.kind, fy.kind, fz.kind] == [FLOAT32; 3]
            && (fy.offset, fz.offset) == (f.offset + 4, f.offset + 8)
        {
            out.push((base.to_string(), 3, f));
            k += 3;
        } else {
            out.push((f.name.clone(), 1, f));
            k += 1;
        }
    }
    out
}

/// The positions of a snapshot's points, x y z after each other.
fn positions(s: &PointSnapshot) -> Vec<f32> {
    let off = |name: &str| s.field(name).map(|f| f.offset);
    let (ox, oy, oz) = (off("x").unwrap_or(0), off("y").unwrap_or(4), off("z").unwrap_or(8));
    (0..s.len()).flat_map(|i| [s.f32_at(i, ox), s.f32_at(i, oy), s.f32_at(i, oz)]).collect()
}

fn vtk(snap: &Snapshot) -> String {
    let s = &snap.points;
    let n = s.len();
    let mut out = format!("# vtk DataFile Version 3.0\nVolcano particles: {}\nASCII\nDATASET POLYDATA\n", snap.phase);
    out += &format!("POINTS {n} float\n");
    for p in positions(s).chunks_exact(3) {
        out += &format!("{} {} {}\n", p[0], p[1], p[2]);
    }
    out += &format!("VERTICES {n} {}\n", 2 * n);
    for i in 0..n {
        out += &format!("1 {i}\n");
    }
    out += &format!("POINT_DATA {n}\n");
    for (name, comps, f) in arrays(s) {
        if comps == 3 {
            out += &format!("VECTORS {name} float\n");
            for i in 0..n {
                let o = f.offset;
                out += &format!("{} {} {}\n", s.f32_at(i, o), s.f32_at(i, o + 4), s.f32_at(i, o + 8));
            }
            continue;
        }
        let ty = if f.kind == FLOAT32 { "float" } else { "int" };
        out += &format!("SCALARS {name} {ty} 1\nLOOKUP_TABLE default\n");
        for i in 0..n {
            match f.kind {
                FLOAT32 => out += &format!("{}\n", s.f32_at(i, f.offset)),
                UINT32 => out += &format!("{}\n", s.u32_at(i, f.offset)),
                _ => out += &format!("{}\n", s.data[i * s.stride + f.offset]),
            }
        }
    }
    out
}

fn vtp(snap: &Snapshot) -> Result<Vec<u8>, String> {
    use vtkio::model::{Attribute, Attributes, DataArray, ElementType, IOBuffer, PolyDataPiece, VertexNumbers};
    let s = &snap.points;
    let n = s.len();
    let arrays = arrays(s)
        .into_iter()
        .map(|(name, comps, f)| {
            let o = f.offset;
            let (elem, data) = if comps == 3 {
                let v = (0..n).flat_map(|i| [s.f32_at(i, o), s.f32_at(i, o + 4), s.f32_at(i, o + 8)]).collect();
                (ElementType::Vectors, IOBuffer::F32(v))
            } else {
                let data = match f.kind {
                    FLOAT32 => IOBuffer::F32((0..n).map(|i| s.f32_at(i, o)).collect()),
                    UINT32 => IOBuffer::U32((0..n).map(|i| s.u32_at(i, o)).collect()),
                    _ => IOBuffer::U8((0..n).map(|i| s.data[i * s.stride + o]).collect()),
                };
                (ElementType::Scalars { num_comp: 1, lookup_table: None }, data)
            };
            Attribute::DataArray(DataArray { name, elem, data })
        })
        .collect();
    // One vertex cell per point, so that the points are drawn (points without cells are blank in ParaView).
    let verts = (n > 0)
        .then(|| VertexNumbers::XML { connectivity: (0..n as u64).collect(), offsets: (1..=n as u64).collect() });
    let piece = PolyDataPiece {
        points: IOBuffer::F32(positions(s)),
        verts,
        lines: None,
        polys: None,
        strips: None,
        data: Attributes { point: arrays, cell: Vec::new() },
    };
    crate::frame_files::polydata_xml(piece, &format!("Volcano particles: {}", snap.phase))
}

/// A ParaView collection (`.pvd`): each `(time in seconds, file name)` as one time step.
fn pvd(entries: &[(f64, String)]) -> String {
    let mut out = String::from(
        "<?xml version=\"1.0\"?>\n<VTKFile type=\"Collection\" version=\"0.1\" byte_order=\"LittleEndian\">\n  \
         <Collection>\n",
    );
    for (t, file) in entries {
        let file = file.replace('&', "&amp;").replace('"', "&quot;").replace('<', "&lt;");
        out += &format!("    <DataSet timestep=\"{t}\" group=\"\" part=\"0\" file=\"{file}\"/>\n");
    }
    out + "  </Collection>\n</VTKFile>\n"
}

/// The output frames of a log's statistics (its `/volcano/stats` messages), in order, with their times in seconds: by frame number (a resumed
/// run's log starts at the checkpoint's frame, under its number, and a frame logged twice counts with its
/// last record), by position in logs without numbers.
fn frame_times(stats: &[serde_json::Value]) -> Vec<(usize, f64)> {
    let numbered = stats.iter().all(|f| f["frame"].as_u64().is_some());
    let mut times = std::collections::BTreeMap::new();
    for (k, f) in stats.iter().enumerate() {
        let frame = if numbered { f["frame"].as_u64().map_or(k, |n| n as usize) } else { k };
        times.insert(frame, f["time_s"].as_f64().unwrap_or(0.0));
    }
    times.into_iter().collect()
}

/// A phase as the pass over the log has it: its latest snapshot, a count of its changes, and the file that
/// holds its state of that count (VTP writes an unchanged phase once).
#[derive(Default)]
struct PhaseState {
    snap: Option<Arc<PointSnapshot>>,
    version: u64,
    written: Option<(u64, String)>,
    /// The mountain's rows by id, for its logged changes.
    rows: Option<std::collections::HashMap<u32, usize>>,
}

const PHASES: [&str; 3] = ["lava", "boundary", "smoke"];

/// Writes output frames of every phase with particles into `out_dir` as `<phase>_frame<NNNN>.ply` (or
/// `.vtk`, `.vtp`), with VTP a `<phase>.pvd` collection per phase (and the run's surfaces), in the axes of `up`;
/// `progress(done, total)` is told the frames
/// written as they are. One pass over the log; the frames' files are written several frames at a time in
/// parallel. A collection is rewritten after each batch, so an export stopped by an error leaves whole files
/// and collections of the frames before it.
pub fn export(
    log: &Path,
    frames: Frames,
    format: Format,
    up: Up,
    out_dir: &Path,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Exported, ExportError> {
    let [stats, frame_records] = crate::run_log::read_json_topics(log, [TOPIC_STATS, crate::run_log::TOPIC_FRAMES])?;
    let times = frame_times(&stats);
    let last = times.last().map_or(0, |&(f, _)| f);
    let meta = crate::run_log::read_metadata(log)?;
    // Logs that write a phase when it changed (`particles = on_change`): its state at frame N is its latest
    // snapshot at or before N. Older logs have a snapshot at every frame, at its time.
    let on_change = meta.get("particles").is_some_and(|v| v == "on_change");
    let every: u64 = meta.get("snapshot_every_frames").and_then(|v| v.parse().ok()).unwrap_or(1);
    let snapshots = crate::run_log::Snapshots { every_frames: every, stride: 1 };
    let (first, end) = match frames {
        Frames::One(f) => (f, f),
        Frames::Range(a, b) => (a, b.min(last)),
        Frames::All => (0, last),
    };
    if let Frames::Range(a, _) = frames
        && a > last
    {
        return Err(ExportError::NoFrame { log: log.into(), frame: a, last });
    }
    if let Frames::One(f) = frames {
        if !times.iter().any(|&(g, _)| g == f) {
            return Err(ExportError::NoFrame { log: log.into(), frame: f, last });
        }
        if !snapshots.at(f as u64) {
            return Err(ExportError::NotASnapshotFrame { log: log.into(), frame: f, every });
        }
    }
    let chosen: Vec<(usize, f64, u64)> = times
        .iter()
        .filter(|&&(f, _)| f >= first && f <= end && snapshots.at(f as u64))
        .map(|&(f, t)| (f, t, crate::run_log::ns(t)))
        .collect();
    let surfaces =
        if format == Format::Vtp { surface_frames(log, &frame_records, &times, first, end) } else { Vec::new() };
    if chosen.is_empty() && surfaces.is_empty() {
        return Err(ExportError::NoSnapshots { log: log.into(), first, last: end, every });
    }
    std::fs::create_dir_all(out_dir).map_err(|source| ExportError::Io { path: out_dir.into(), source })?;
    let mut out = Exported::default();
    if !surfaces.is_empty() {
        export_surfaces(&surfaces, (up_of(&meta), up), out_dir, &mut out)?;
    }
    if chosen.is_empty() {
        return Ok(out);
    }

    let mut phases: [PhaseState; 3] = Default::default();
    let mut entries: [Vec<(f64, String)>; 3] = Default::default();
    let mut pending: Vec<(PathBuf, Snapshot)> = Vec::new();
    let batch = 2 * rayon::current_num_threads().max(1);
    let mut failed: Option<ExportError> = None;
    let mut next = 0;

    // The files of frame `chosen[k]` from the phases' state now (after every snapshot at or before it).
    let queue = |k: usize,
                 phases: &mut [PhaseState; 3],
                 entries: &mut [Vec<(f64, String)>; 3],
                 pending: &mut Vec<(PathBuf, Snapshot)>|
     -> Result<(), ExportError> {
        let (frame, time_s, t_ns) = chosen[k];
        let mut any = false;
        for (p, st) in phases.iter_mut().enumerate() {
            let Some(snap) = &st.snap else { continue };
            if !on_change && snap.time_ns.abs_diff(t_ns) > 1 {
                continue;
            }
            any |= !snap.is_empty();
            // A phase that emptied: nothing in PLY and VTK; an empty piece in VTP, so the time series does
            // not keep showing its last particles.
            if snap.is_empty() && format != Format::Vtp {
                continue;
            }
            let file = match &st.written {
                Some((v, file)) if format == Format::Vtp && *v == st.version => file.clone(),
                _ => {
                    let name = format!("{}_frame{frame:04}.{}", PHASES[p], format.extension());
                    let points = Arc::clone(snap);
                    pending.push((out_dir.join(&name), Snapshot { phase: PHASES[p].to_string(), points }));
                    st.written = Some((st.version, name.clone()));
                    name
                }
            };
            entries[p].push((time_s, file));
        }
        if !any && matches!(frames, Frames::One(_)) {
            return Err(ExportError::NoParticles { log: log.into(), frame, time_s });
        }
        Ok(())
    };
    // Writes the queued files in parallel, then the collections.
    let flush = |pending: &mut Vec<(PathBuf, Snapshot)>,
                 entries: &[Vec<(f64, String)>; 3],
                 out: &mut Exported|
     -> Result<(), ExportError> {
        pending.par_iter().try_for_each(|(path, snap)| {
            let rotated;
            let snap = if up == Up::Y {
                snap
            } else {
                rotated = Snapshot { phase: snap.phase.clone(), points: Arc::new(oriented(&snap.points, up)) };
                &rotated
            };
            let bytes = match format {
                Format::Ply => ply(snap),
                Format::Vtk => vtk(snap).into_bytes(),
                Format::Vtp => vtp(snap).map_err(|message| ExportError::Encode { path: path.clone(), message })?,
            };
            crate::frame_files::write_whole(path, &bytes).map_err(ExportError::from)
        })?;
        out.files.extend(pending.drain(..).map(|(path, _)| path));
        if format == Format::Vtp {
            for (p, e) in entries.iter().enumerate().filter(|(_, e)| !e.is_empty()) {
                let path = out_dir.join(format!("{}.pvd", PHASES[p]));
                crate::frame_files::write_whole(&path, pvd(e).as_bytes())?;
                if !out.collections.contains(&path) {
                    out.collections.push(path);
                }
            }
        }
        Ok(())
    };

    // Queues (and, a batch at a time, writes) every frame not yet written whose time is before `until`.
    type Entries = [Vec<(f64, String)>; 3];
    let advance = |until: u64,
                   next: &mut usize,
                   phases: &mut [PhaseState; 3],
                   entries: &mut Entries,
                   pending: &mut Vec<(PathBuf, Snapshot)>,
                   out: &mut Exported|
     -> Result<(), ExportError> {
        while *next < chosen.len() && until > chosen[*next].2 + 1 {
            queue(*next, phases, entries, pending)?;
            *next += 1;
            out.frames += 1;
            if pending.len() >= batch {
                flush(pending, entries, out)?;
                progress(out.frames, chosen.len());
            }
        }
        Ok(())
    };

    let pass = crate::run_log::visit_points(log, |topic, snap| {
        let step = || -> Result<(), ExportError> {
            advance(snap.time_ns, &mut next, &mut phases, &mut entries, &mut pending, &mut out)?;
            if topic == TOPIC_BOUNDARY_CHANGES {
                let st = &mut phases[1];
                if let (true, Some(base)) = (on_change, st.snap.as_mut()) {
                    if st.rows.is_none() {
                        st.rows = Some(crate::run_log::rows_by_id(base).map_err(|message| log_format(log, message))?);
                    }
                    let rows = st.rows.as_ref().expect("built above");
                    crate::run_log::apply_change(Arc::make_mut(base), rows, &snap)
                        .map_err(|message| log_format(log, message))?;
                    st.version += 1;
                }
            } else if let Some(p) =
                topic.strip_prefix(TOPIC_PARTICLES).and_then(|p| PHASES.iter().position(|q| *q == p))
            {
                let st = &mut phases[p];
                st.snap = Some(Arc::new(snap));
                st.version += 1;
                st.rows = None;
            }
            Ok(())
        };
        step().map_err(|e| {
            let message = e.to_string();
            failed = Some(e);
            message
        })
    });
    if let Some(e) = failed {
        return Err(e);
    }
    pass?;
    advance(u64::MAX, &mut next, &mut phases, &mut entries, &mut pending, &mut out)?;
    flush(&mut pending, &entries, &mut out)?;
    progress(out.frames, chosen.len());
    if out.files.is_empty() && out.collections.is_empty() {
        let (frame, time_s, _) = chosen[0];
        return Err(ExportError::NoParticles { log: log.into(), frame, time_s });
    }
    Ok(out)
}

/// One surface frame file of a run: its stage, frame, time and the PLY the run wrote.
struct SurfaceFrame {
    stage: String,
    frame: usize,
    time_s: f64,
    source: PathBuf,
}

/// The surface meshes of frames `first..=last` that the log's frame records (`/volcano/frames`) list, found
/// beside the log as `<stage>/<NNNNN>.ply` (only a stage name that is an identifier and a frame file's name are
/// taken from the log, whatever path it recorded: a log names no file outside its run's folder).
fn surface_frames(
    log: &Path,
    records: &[serde_json::Value],
    times: &[(usize, f64)],
    first: usize,
    last: usize,
) -> Vec<SurfaceFrame> {
    let dir = log.parent().unwrap_or(Path::new("."));
    let time_of: std::collections::HashMap<usize, f64> = times.iter().copied().collect();
    let mut found = std::collections::BTreeMap::new();
    for rec in records {
        let Some(frame) = rec["frame"].as_u64().map(|f| f as usize) else { continue };
        if frame < first || frame > last {
            continue;
        }
        for file in rec["files"].as_array().into_iter().flatten().filter_map(|f| f.as_str()) {
            let path = Path::new(file);
            let (Some(name), Some(stage)) = (
                path.file_name().and_then(|n| n.to_str()),
                path.parent().and_then(|p| p.file_name()).and_then(|n| n.to_str()),
            ) else {
                continue;
            };
            if !name.ends_with(".ply") || !crate::frame_files::is_frame_file(name) {
                continue;
            }
            let Ok(source) = crate::frame_files::stage_path(dir, stage, "") else { continue };
            let time_s = time_of.get(&frame).copied().or_else(|| rec["time_s"].as_f64()).unwrap_or(0.0);
            // A frame recorded twice (a resumed run's log): its last record.
            found.insert(
                (stage.to_string(), frame),
                SurfaceFrame { stage: stage.into(), frame, time_s, source: source.join(name) },
            );
        }
    }
    found.into_values().collect()
}

/// Writes each surface frame as `<stage>_frame<NNNN>.vtp` (in parallel) and a `<stage>.pvd` collection per stage,
/// turned from the axes the run wrote them in to those asked for (`(from, to)`).
fn export_surfaces(
    frames: &[SurfaceFrame],
    (from, up): (Up, Up),
    out_dir: &Path,
    out: &mut Exported,
) -> Result<(), ExportError> {
    let written: Vec<PathBuf> = frames
        .par_iter()
        .map(|f| {
            let mut mesh = crate::frame_files::read_mesh_ply(&f.source)?;
            crate::frame_files::turn_mesh(&mut mesh, from, up);
            let title = format!("Volcano surface `{}`, frame {}, t = {} s", f.stage, f.frame, f.time_s);
            let bytes = crate::frame_files::mesh_vtp(&mesh, &title)
                .map_err(|message| ExportError::Encode { path: f.source.clone(), message })?;
            let path = out_dir.join(format!("{}_frame{:04}.vtp", f.stage, f.frame));
            crate::frame_files::write_whole(&path, &bytes)?;
            Ok(path)
        })
        .collect::<Result<_, ExportError>>()?;
    let mut stages: Vec<&str> = frames.iter().map(|f| f.stage.as_str()).collect();
    stages.dedup();
    for stage in stages {
        let entries: Vec<(f64, String)> = frames
            .iter()
            .filter(|f| f.stage == stage)
            .map(|f| (f.time_s, format!("{}_frame{:04}.vtp", f.stage, f.frame)))
            .collect();
        let path = out_dir.join(format!("{stage}.pvd"));
        crate::frame_files::write_whole(&path, pvd(&entries).as_bytes())?;
        out.collections.push(path);
    }
    out.files.extend(written);
    Ok(())
}

fn log_format(log: &Path, message: String) -> ExportError {
    ExportError::Log(LogError::Format { path: log.into(), message })
}

/// Writes frame `frame` of every phase with particles at that frame into `out_dir` as
/// `<phase>_frame<NNNN>.ply` (or `.vtk`, `.vtp`); returns the files written ([`export`] of one frame).
pub fn export_frame(log: &Path, frame: usize, format: Format, out_dir: &Path) -> Result<Vec<PathBuf>, ExportError> {
    export(log, Frames::One(frame), format, Up::Y, out_dir, &|_, _| {}).map(|e| e.files)
}
