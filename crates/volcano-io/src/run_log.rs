//! The MCAP run log. One file per run with:
//! * `/volcano/steps` (JSON): per step the wall time and report of every stage;
//! * `/volcano/stats` (JSON): per output frame the scene statistics;
//! * `/volcano/particles/<phase>` (protobuf `foxglove.PointCloud`, with its descriptor as the schema): particle
//!   snapshots at the snapshot cadence (every `snapshot_every_frames`-th frame, every `snapshot_stride`-th particle) with
//!   position and every exported attribute the scene has, so Foxglove shows them in 3D; a phase is logged only
//!   when its particles changed since its last snapshot (a static mountain once, at the first frame; a phase that
//!   empties gets an empty snapshot), so a frame's state is each phase's latest snapshot at or before it
//!   (metadata `particles = on_change`);
//! * `/volcano/frames` (JSON): per output frame the paper's Table 2 columns (lava fluid / solid / total,
//!   mountain and smoke counts; heat + transition, simulation and surface extraction wall time since the
//!   previous frame), the frame stages' timings and reports, and the files written;
//! * `/volcano/events` (JSON): how the run started (fresh or resumed) and ended (finished, error, interrupted),
//!   warnings and checkpoints written;
//! * metadata `pipeline`: the pipeline file name and text, seed, threads and Volcano version.
//!
//! Every JSON channel has a JSON Schema; the particle channels carry Foxglove's protobuf descriptor set (what
//! Foxglove, the Python `mcap-protobuf-support` decoder and [`read_points`] read). Message log times are simulated time in ns. The file is finished (summary,
//! footer) by [`RunLog::finish`] or on drop, so it is complete after an error, a NaN or Ctrl-C.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use foxglove::schemas::packed_element_field::NumericType;
use foxglove::schemas::{FrameTransform, PackedElementField, PointCloud, Pose, Quaternion, Timestamp, Vector3};
use foxglove::{Decode, Encode};
use serde_json::json;
use thiserror::Error;
use volcano_core::pipeline::StepRecord;
use volcano_core::{Column, ParticleStore, Phase, PhaseStore, SceneStats, attrs};

/// Errors of the run log.
#[derive(Debug, Error)]
pub enum LogError {
    #[error("run log {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("run log {path}: {source}")]
    Mcap { path: PathBuf, source: mcap::McapError },
    #[error("run log {path}: {message}")]
    Format { path: PathBuf, message: String },
}

/// What the log records about the run's origin.
#[derive(Debug, Clone)]
pub struct RunMeta {
    pub pipeline_file: String,
    pub pipeline_text: String,
    pub seed: u64,
    pub threads: usize,
    /// Which frames carry particle snapshots, and which particles.
    pub snapshots: Snapshots,
}

/// The particle snapshots of a log: at every `every_frames`-th output frame (0: none; statistics and Table 2
/// rows are logged every frame regardless), every `stride`-th particle of each phase.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Snapshots {
    pub every_frames: u64,
    pub stride: usize,
}

impl Default for Snapshots {
    fn default() -> Self {
        Snapshots { every_frames: 1, stride: 1 }
    }
}

impl Snapshots {
    /// Whether output frame `frame` carries a snapshot.
    pub fn at(&self, frame: u64) -> bool {
        self.every_frames > 0 && frame.is_multiple_of(self.every_frames)
    }
}

pub const TOPIC_STEPS: &str = "/volcano/steps";
pub const TOPIC_STATS: &str = "/volcano/stats";
pub const TOPIC_EVENTS: &str = "/volcano/events";
pub const TOPIC_FRAMES: &str = "/volcano/frames";
pub const TOPIC_PARTICLES: &str = "/volcano/particles/";
/// The scene's frame in Foxglove's z-up `world`: one `foxglove.FrameTransform` at the log's start, turning the
/// y-up scene frame (`scene`, the point clouds' `frame_id`) 90 degrees about x, so the 3D panel shows it upright.
pub const TOPIC_TRANSFORM: &str = "/tf";
/// The point clouds' frame (the scene's y-up axes) and its parent, Foxglove's z-up world.
pub const SCENE_FRAME: &str = "scene";
pub const WORLD_FRAME: &str = "world";
/// The mountain's changed rows (an evolving mountain's temperatures): `foxglove.PointCloud` messages with the
/// fields of `/volcano/particles/boundary`, each holding only the particles that changed since the mountain's
/// previous message on either topic. Its state at a frame is its latest full snapshot with every later change
/// up to the frame applied by id ([`boundary_at`]).
pub const TOPIC_BOUNDARY_CHANGES: &str = "/volcano/particles/boundary/changes";

const STEP_SCHEMA: &str = r#"{"title":"volcano.Step","type":"object","properties":{"step":{"type":"integer"},"time_s":{"type":"number"},"dt_s":{"type":"number"},"wall_s":{"type":"number"},"inserted":{"type":"integer"},"removed":{"type":"integer"},"stages":{"type":"array","items":{"type":"object","properties":{"name":{"type":"string"},"wall_s":{"type":"number"},"iterations":{"type":"integer"},"residual":{"type":"number"},"counters":{"type":"object","additionalProperties":{"type":"number"}}},"required":["name","wall_s"]}}},"required":["step","time_s","dt_s","stages"]}"#;
pub(crate) const STATS_SCHEMA: &str = r#"{"title":"volcano.SceneStats","type":"object","properties":{"frame":{"type":"integer"},"time_s":{"type":"number"},"step":{"type":"integer"},"counts":{"type":"object","additionalProperties":{"type":"integer"}},"lava_states":{"type":"object","additionalProperties":{"type":"integer"}},"max_speed_m_s":{"type":"number"},"density_error_mean":{"type":"number"},"density_error_max":{"type":"number"},"temperature_min_k":{"type":"object","additionalProperties":{"type":"number"}},"temperature_max_k":{"type":"object","additionalProperties":{"type":"number"}},"kinetic_energy_j":{"type":"number"},"potential_energy_j":{"type":"number"},"extra":{"type":"object","additionalProperties":{"type":"number"}}},"required":["time_s","step","counts"]}"#;
const EVENT_SCHEMA: &str = r#"{"title":"volcano.Event","type":"object","properties":{"time_s":{"type":"number"},"step":{"type":"integer"},"kind":{"type":"string","enum":["started","finished","error","interrupted","warning","checkpoint","video"]},"message":{"type":"string"}},"required":["kind","message"]}"#;
/// The Table 2 row lives with its schema in the core's run loop.
const FRAME_SCHEMA: &str = volcano_core::run::FrameRow::SCHEMA;

/// The Foxglove numeric types a snapshot's fields use.
pub const UINT8: u32 = NumericType::Uint8 as u32;
pub const UINT32: u32 = NumericType::Uint32 as u32;
pub const FLOAT32: u32 = NumericType::Float32 as u32;

/// An open run log.
pub struct RunLog {
    path: PathBuf,
    writer: Option<mcap::Writer<BufWriter<File>>>,
    ch_steps: u16,
    ch_stats: u16,
    ch_events: u16,
    ch_frames: u16,
    points_schema: u16,
    ch_topics: BTreeMap<String, u16>,
    /// Per phase the hash of its last snapshot (phases are logged when they change).
    last_points: BTreeMap<Phase, u64>,
    /// The mountain's last logged state (stride, field names, packed rows): a later state with the same particles
    /// and fields is logged as the rows that changed (`TOPIC_BOUNDARY_CHANGES`).
    last_boundary: Option<(usize, Vec<String>, Vec<u8>)>,
    /// Every `stride`-th particle is written.
    stride: usize,
    seq: u32,
}

impl std::fmt::Debug for RunLog {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunLog").field("path", &self.path).field("open", &self.writer.is_some()).finish()
    }
}

/// A 64-bit hash of a packed snapshot (its stride and bytes, eight at a time), to tell whether it changed.
pub(crate) fn packed_hash(stride: usize, data: &[u8]) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64 ^ (stride as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    let mut chunks = data.chunks_exact(8);
    for c in &mut chunks {
        let w = u64::from_le_bytes(c.try_into().unwrap_or([0; 8]));
        h = (h ^ w).wrapping_mul(0x100_0000_01b3).rotate_left(29);
    }
    for &b in chunks.remainder() {
        h = (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3);
    }
    h ^ data.len() as u64
}

/// A time in seconds as the log's nanoseconds.
pub(crate) fn ns(time_s: f64) -> u64 {
    (time_s.max(0.0) * 1e9).round() as u64
}

/// A phase's particles packed as `foxglove.PointCloud` fields: position as x, y, z, the id, then every exported
/// attribute (vectors as `name_x`, `name_y`, `name_z`), every `every`-th particle. Returns the fields, the
/// point stride in bytes and the little-endian points.
pub(crate) fn packed_points(p: &PhaseStore, every: usize) -> (Vec<PackedElementField>, usize, Vec<u8>) {
    let field = |name: &str, offset: usize, kind: u32| PackedElementField {
        name: name.to_string(),
        offset: offset as u32,
        r#type: kind as i32,
    };
    let mut fields =
        vec![field("x", 0, FLOAT32), field("y", 4, FLOAT32), field("z", 8, FLOAT32), field("id", 12, UINT32)];
    let mut stride = 16usize;
    let mut cols: Vec<&Column> = Vec::new();
    for (def, col) in p.columns() {
        if !def.export || def.name == attrs::POSITION.name {
            continue;
        }
        match col {
            Column::F32(_) => {
                fields.push(field(def.name, stride, FLOAT32));
                stride += 4;
            }
            Column::U32(_) => {
                fields.push(field(def.name, stride, UINT32));
                stride += 4;
            }
            Column::U8(_) => {
                fields.push(field(def.name, stride, UINT8));
                stride += 1;
            }
            Column::Vec3(_) => {
                for (k, c) in ["x", "y", "z"].iter().enumerate() {
                    fields.push(field(&format!("{}_{c}", def.name), stride + 4 * k, FLOAT32));
                }
                stride += 12;
            }
        }
        cols.push(col);
    }
    let Ok(x) = p.vec3(attrs::POSITION.name) else {
        return (fields, stride, Vec::new());
    };
    let every = every.max(1);
    let mut data = Vec::with_capacity(stride * p.len().div_ceil(every));
    for i in (0..p.len()).step_by(every) {
        for c in x[i].to_array() {
            data.extend_from_slice(&c.to_le_bytes());
        }
        data.extend_from_slice(&p.ids()[i].to_le_bytes());
        for col in &cols {
            match col {
                Column::F32(v) => data.extend_from_slice(&v[i].to_le_bytes()),
                Column::U32(v) => data.extend_from_slice(&v[i].to_le_bytes()),
                Column::U8(v) => data.push(v[i]),
                Column::Vec3(v) => {
                    for c in v[i].to_array() {
                        data.extend_from_slice(&c.to_le_bytes());
                    }
                }
            }
        }
    }
    (fields, stride, data)
}

/// Packed points as a `foxglove.PointCloud` at simulated time `time_s`, in the scene's frame.
pub(crate) fn point_cloud(time_s: f64, fields: Vec<PackedElementField>, stride: usize, data: Vec<u8>) -> PointCloud {
    let t = ns(time_s);
    PointCloud {
        timestamp: Some(Timestamp::new(
            (t / 1_000_000_000).min(u64::from(u32::MAX)) as u32,
            (t % 1_000_000_000) as u32,
        )),
        frame_id: SCENE_FRAME.into(),
        pose: Some(Pose {
            position: Some(Vector3 { x: 0.0, y: 0.0, z: 0.0 }),
            orientation: Some(Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 }),
        }),
        point_stride: stride as u32,
        fields,
        data: data.into(),
    }
}

/// The scene's frame in Foxglove's z-up world: +90 degrees about x, so that the scene's +y (up) is the world's +z.
pub(crate) fn scene_in_world() -> FrameTransform {
    let half = std::f64::consts::FRAC_1_SQRT_2;
    FrameTransform {
        timestamp: Some(Timestamp::new(0, 0)),
        parent_frame_id: WORLD_FRAME.into(),
        child_frame_id: SCENE_FRAME.into(),
        translation: Some(Vector3 { x: 0.0, y: 0.0, z: 0.0 }),
        rotation: Some(Quaternion { x: half, y: 0.0, z: 0.0, w: half }),
    }
}

impl RunLog {
    /// Creates the log file (overwriting it) and writes the metadata.
    pub fn create(path: &Path, meta: &RunMeta) -> Result<Self, LogError> {
        let file = File::create(path).map_err(|source| LogError::Io { path: path.into(), source })?;
        let mcap_err = |source| LogError::Mcap { path: path.into(), source };
        let mut w = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Lz4))
            .profile("")
            .library(concat!("volcano ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::new(file))
            .map_err(mcap_err)?;
        let none = BTreeMap::new();
        let s_steps = w.add_schema("volcano.Step", "jsonschema", STEP_SCHEMA.as_bytes()).map_err(mcap_err)?;
        let s_stats = w.add_schema("volcano.SceneStats", "jsonschema", STATS_SCHEMA.as_bytes()).map_err(mcap_err)?;
        let s_events = w.add_schema("volcano.Event", "jsonschema", EVENT_SCHEMA.as_bytes()).map_err(mcap_err)?;
        let pc = PointCloud::get_schema().ok_or_else(|| LogError::Format {
            path: path.into(),
            message: "foxglove.PointCloud has no schema".into(),
        })?;
        let points_schema = w.add_schema(&pc.name, &pc.encoding, &pc.data).map_err(mcap_err)?;
        let ch_steps = w.add_channel(s_steps, TOPIC_STEPS, "json", &none).map_err(mcap_err)?;
        let ch_stats = w.add_channel(s_stats, TOPIC_STATS, "json", &none).map_err(mcap_err)?;
        let ch_events = w.add_channel(s_events, TOPIC_EVENTS, "json", &none).map_err(mcap_err)?;
        let s_frames = w.add_schema("volcano.Frame", "jsonschema", FRAME_SCHEMA.as_bytes()).map_err(mcap_err)?;
        let ch_frames = w.add_channel(s_frames, TOPIC_FRAMES, "json", &none).map_err(mcap_err)?;
        let mut m = BTreeMap::new();
        m.insert("pipeline_file".to_string(), meta.pipeline_file.clone());
        m.insert("pipeline_text".to_string(), meta.pipeline_text.clone());
        m.insert("seed".to_string(), meta.seed.to_string());
        m.insert("threads".to_string(), meta.threads.to_string());
        m.insert("volcano_version".to_string(), env!("CARGO_PKG_VERSION").to_string());
        // Snapshots are written when a phase's particles changed since its last one (see `log_particles`).
        m.insert("particles".to_string(), "on_change".to_string());
        m.insert("particles_encoding".to_string(), PointCloud::get_message_encoding());
        m.insert("snapshot_every_frames".to_string(), meta.snapshots.every_frames.to_string());
        m.insert("snapshot_stride".to_string(), meta.snapshots.stride.to_string());
        w.write_metadata(&mcap::records::Metadata { name: "pipeline".into(), metadata: m }).map_err(mcap_err)?;
        let tf = FrameTransform::get_schema().ok_or_else(|| LogError::Format {
            path: path.into(),
            message: "foxglove.FrameTransform has no schema".into(),
        })?;
        let tf_schema = w.add_schema(&tf.name, &tf.encoding, &tf.data).map_err(mcap_err)?;
        let ch_tf = w
            .add_channel(tf_schema, TOPIC_TRANSFORM, &FrameTransform::get_message_encoding(), &none)
            .map_err(mcap_err)?;
        let scene_in_world = scene_in_world();
        let mut bytes = Vec::with_capacity(scene_in_world.encoded_len().unwrap_or(0));
        scene_in_world
            .encode(&mut bytes)
            .map_err(|e| LogError::Format { path: path.into(), message: e.to_string() })?;
        let header = mcap::records::MessageHeader { channel_id: ch_tf, sequence: 0, log_time: 0, publish_time: 0 };
        w.write_to_known_channel(&header, &bytes).map_err(mcap_err)?;
        Ok(RunLog {
            path: path.into(),
            writer: Some(w),
            ch_steps,
            ch_stats,
            ch_events,
            ch_frames,
            points_schema,
            ch_topics: BTreeMap::new(),
            last_points: BTreeMap::new(),
            last_boundary: None,
            stride: meta.snapshots.stride.max(1),
            seq: 0,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write(&mut self, channel: u16, time_s: f64, data: &[u8]) -> Result<(), LogError> {
        let path = self.path.clone();
        let w =
            self.writer.as_mut().ok_or_else(|| LogError::Format { path, message: "log already finished".into() })?;
        self.seq += 1;
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: self.seq,
            log_time: ns(time_s),
            publish_time: ns(time_s),
        };
        w.write_to_known_channel(&header, data).map_err(|source| LogError::Mcap { path: self.path.clone(), source })
    }

    fn write_json(&mut self, channel: u16, time_s: f64, value: &serde_json::Value) -> Result<(), LogError> {
        let bytes = serde_json::to_vec(value)
            .map_err(|e| LogError::Format { path: self.path.clone(), message: e.to_string() })?;
        self.write(channel, time_s, &bytes)
    }

    /// Per-step stage timings and reports.
    pub fn log_step(&mut self, rec: &StepRecord) -> Result<(), LogError> {
        let v = serde_json::to_value(rec)
            .map_err(|e| LogError::Format { path: self.path.clone(), message: e.to_string() })?;
        self.write_json(self.ch_steps, rec.time_s, &v)
    }

    /// Scene statistics of an output frame.
    pub fn log_stats(&mut self, frame: u64, stats: &SceneStats) -> Result<(), LogError> {
        let mut v = serde_json::to_value(stats)
            .map_err(|e| LogError::Format { path: self.path.clone(), message: e.to_string() })?;
        v["frame"] = json!(frame);
        self.write_json(self.ch_stats, stats.time_s, &v)
    }

    /// An output frame's Table 2 row, frame stage timings and files (see the module doc).
    pub fn log_frame(&mut self, time_s: f64, value: &serde_json::Value) -> Result<(), LogError> {
        self.write_json(self.ch_frames, time_s, value)
    }

    /// A run event (`started`, `finished`, `error`, `interrupted`, `warning`).
    pub fn log_event(&mut self, time_s: f64, step: u64, kind: &str, message: &str) -> Result<(), LogError> {
        let v = json!({"time_s": time_s, "step": step, "kind": kind, "message": message});
        self.write_json(self.ch_events, time_s, &v)
    }

    /// Particle snapshots of every non-empty phase as `foxglove.PointCloud`: position as x, y, z, the id, then
    /// every exported attribute (vectors as `name_x`, `name_y`, `name_z`).
    ///
    /// A phase is written only when its packed particles (ids, positions, exported attributes) differ from its
    /// last snapshot in this log (compared by a 64-bit hash of the bytes): a static mountain is written once, at
    /// the first frame. A mountain whose attributes change (an evolving mountain's temperatures) is written as
    /// its changed rows on [`TOPIC_BOUNDARY_CHANGES`] while they are under half of it. A phase that was never written and is empty is skipped; one that empties later gets an
    /// empty snapshot, so the latest snapshot at or before a frame is always that frame's state.
    pub fn log_particles(&mut self, time_s: f64, store: &ParticleStore) -> Result<(), LogError> {
        for phase in Phase::ALL {
            let p = store.phase(phase);
            if p.vec3(attrs::POSITION.name).is_err() {
                continue;
            }
            if p.is_empty() && !self.last_points.contains_key(&phase) {
                continue;
            }
            let (fields, stride, data) = packed_points(p, self.stride);
            let mut data = data;
            let hash = packed_hash(stride, &data);
            if self.last_points.get(&phase) == Some(&hash) {
                continue;
            }
            self.last_points.insert(phase, hash);
            let mut topic = format!("{TOPIC_PARTICLES}{}", phase.name());
            if phase == Phase::Boundary {
                // The static mountain whose attributes change (an evolving mountain's temperatures): only its
                // changed rows, when they are under half of it and the particles and fields are the same.
                let names: Vec<String> = fields.iter().map(|f| f.name.clone()).collect();
                let changed = match &self.last_boundary {
                    Some((st, n, last)) if *st == stride && *n == names && last.len() == data.len() => {
                        let rows = || data.chunks_exact(stride).zip(last.chunks_exact(stride));
                        let same_points = rows().all(|(a, b)| a[..16] == b[..16]);
                        let changed: Vec<u8> =
                            rows().filter(|(a, b)| a != b).flat_map(|(a, _)| a.iter().copied()).collect();
                        (same_points && 2 * changed.len() < data.len()).then_some(changed)
                    }
                    _ => None,
                };
                self.last_boundary = Some((stride, names, data.clone()));
                if let Some(changed) = changed {
                    data = changed;
                    topic = TOPIC_BOUNDARY_CHANGES.to_string();
                }
            }
            let msg = point_cloud(time_s, fields, stride, data);
            let mut bytes = Vec::with_capacity(msg.encoded_len().unwrap_or(0));
            msg.encode(&mut bytes).map_err(|e| LogError::Format { path: self.path.clone(), message: e.to_string() })?;
            let ch = match self.ch_topics.get(&topic) {
                Some(&c) => c,
                None => {
                    let schema = self.points_schema;
                    let path = self.path.clone();
                    let w = self
                        .writer
                        .as_mut()
                        .ok_or_else(|| LogError::Format { path, message: "log already finished".into() })?;
                    let c = w
                        .add_channel(schema, &topic, &PointCloud::get_message_encoding(), &BTreeMap::new())
                        .map_err(|source| LogError::Mcap { path: self.path.clone(), source })?;
                    self.ch_topics.insert(topic, c);
                    c
                }
            };
            self.write(ch, time_s, &bytes)?;
        }
        Ok(())
    }

    /// Ends the current chunk and flushes it to the file, so a run killed later loses at most what came after
    /// (the log sink does it at every output frame; `volcano recover` reads up to the last complete chunk).
    pub fn flush(&mut self) -> Result<(), LogError> {
        match self.writer.as_mut() {
            Some(w) => w.flush().map_err(|source| LogError::Mcap { path: self.path.clone(), source }),
            None => Ok(()),
        }
    }

    /// Writes the summary and footer and closes the file. Idempotent.
    pub fn finish(&mut self) -> Result<(), LogError> {
        if let Some(mut w) = self.writer.take() {
            w.finish().map_err(|source| LogError::Mcap { path: self.path.clone(), source })?;
            let mut inner = w.into_inner();
            use std::io::Write;
            inner.flush().map_err(|source| LogError::Io { path: self.path.clone(), source })?;
        }
        Ok(())
    }
}

impl Drop for RunLog {
    fn drop(&mut self) {
        let _ = self.finish();
    }
}

/// A channel of a log with its message count.
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelInfo {
    pub topic: String,
    pub encoding: String,
    pub schema: String,
    pub messages: u64,
}

/// Per-stage time totals over a log's steps, with what the stage reported in them.
#[derive(Debug, Clone, PartialEq)]
pub struct StageTime {
    pub name: String,
    pub total_s: f64,
    pub steps: u64,
    /// The stage's iterations (a solver's, as "iterations") and counters by name, over the steps that reported
    /// them (values that are not finite left out).
    pub reported: BTreeMap<String, Tally>,
}

/// Sum, least, greatest and count of one reported number over a log's steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tally {
    pub sum: f64,
    pub min: f64,
    pub max: f64,
    pub steps: u64,
}

impl Tally {
    fn new(v: f64) -> Self {
        Tally { sum: v, min: v, max: v, steps: 1 }
    }

    fn add(&mut self, v: f64) {
        self.sum += v;
        self.min = self.min.min(v);
        self.max = self.max.max(v);
        self.steps += 1;
    }

    /// The mean over the steps that reported it.
    pub fn mean(&self) -> f64 {
        self.sum / self.steps.max(1) as f64
    }
}

impl StageTime {
    fn report(&mut self, name: &str, v: f64) {
        if !v.is_finite() {
            return;
        }
        match self.reported.get_mut(name) {
            Some(t) => t.add(v),
            None => {
                self.reported.insert(name.to_string(), Tally::new(v));
            }
        }
    }

    /// The tally of an iteration count or counter, if the stage reported it.
    pub fn tally(&self, name: &str) -> Option<&Tally> {
        self.reported.get(name)
    }
}

/// What `volcano inspect` prints.
#[derive(Debug, Clone)]
pub struct Inspection {
    pub channels: Vec<ChannelInfo>,
    pub metadata: BTreeMap<String, String>,
    pub stages: Vec<StageTime>,
    pub steps: u64,
    pub events: Vec<serde_json::Value>,
    /// Why the log is not finished, when it is not (it was then read up to its last complete chunk).
    pub cut_short: Option<String>,
}

/// Every JSON message of `topic` in a log, in order.
pub fn read_json(path: &Path, topic: &str) -> Result<Vec<serde_json::Value>, LogError> {
    read_topic(path, topic, |m| serde_json::from_slice(&m.data).map_err(|e| e.to_string()))
}

/// Every JSON message of each of `topics` in a log, in order, from one pass over it.
pub fn read_json_topics<const N: usize>(
    path: &Path,
    topics: [&str; N],
) -> Result<[Vec<serde_json::Value>; N], LogError> {
    let mut out: [Vec<serde_json::Value>; N] = std::array::from_fn(|_| Vec::new());
    visit_topics(
        path,
        |t| topics.contains(&t),
        |m| {
            let k = topics.iter().position(|t| *t == m.channel.topic).unwrap_or(0);
            out[k].push(serde_json::from_slice(&m.data).map_err(|e| e.to_string())?);
            Ok(())
        },
    )?;
    Ok(out)
}

/// Every message of `topic` in a log, in order, as `decode` makes it; a message it refuses is an error naming
/// the topic and the message's sequence number.
fn read_topic<T>(
    path: &Path,
    topic: &str,
    decode: impl Fn(&mcap::Message<'_>) -> Result<T, String>,
) -> Result<Vec<T>, LogError> {
    let mut out = Vec::new();
    visit_topics(path, |t| t == topic, |m| decode(m).map(|v| out.push(v)))?;
    Ok(out)
}

/// One pass over a log's messages in order: `visit` gets every message whose topic `wanted` accepts; an error
/// it returns stops the pass, as an error naming the topic and the message's sequence number. A log cut short
/// is read up to its last complete chunk.
fn visit_topics(
    path: &Path,
    wanted: impl Fn(&str) -> bool,
    mut visit: impl FnMut(&mcap::Message<'_>) -> Result<(), String>,
) -> Result<(), LogError> {
    let bytes = std::fs::read(path).map_err(|source| LogError::Io { path: path.into(), source })?;
    let short = cut_short(&bytes).is_some();
    let options = if short { mcap::read::Options::IgnoreEndMagic.into() } else { Default::default() };
    let stream = mcap::MessageStream::new_with_options(&bytes, options)
        .map_err(|source| LogError::Mcap { path: path.into(), source })?;
    for m in stream {
        let m = match m {
            Ok(m) => m,
            // A log cut short ends in a partial chunk: what came before it is the log.
            Err(_) if short => break,
            Err(source) => return Err(LogError::Mcap { path: path.into(), source }),
        };
        if wanted(&m.channel.topic) {
            visit(&m).map_err(|e| LogError::Format {
                path: path.into(),
                message: format!("{}, message {}: {e}", m.channel.topic, m.sequence),
            })?;
        }
    }
    Ok(())
}

/// One field of a particle snapshot: its name, byte offset within a point and Foxglove numeric type
/// ([`UINT8`], [`UINT32`] or [`FLOAT32`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PointField {
    pub name: String,
    pub offset: usize,
    pub kind: u32,
}

/// One particle snapshot (`foxglove.PointCloud`) of a log: simulated time, and packed little-endian points of
/// `stride` bytes laid out by `fields`.
#[derive(Debug, Clone)]
pub struct PointSnapshot {
    pub time_ns: u64,
    pub stride: usize,
    pub fields: Vec<PointField>,
    pub data: Vec<u8>,
}

impl PointSnapshot {
    /// The number of points.
    pub fn len(&self) -> usize {
        self.data.len() / self.stride.max(1)
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    pub fn field(&self, name: &str) -> Option<&PointField> {
        self.fields.iter().find(|f| f.name == name)
    }

    /// The `f32` at byte `offset` of point `i`.
    pub fn f32_at(&self, i: usize, offset: usize) -> f32 {
        let o = i * self.stride + offset;
        f32::from_le_bytes([self.data[o], self.data[o + 1], self.data[o + 2], self.data[o + 3]])
    }

    /// The `u32` at byte `offset` of point `i`.
    pub fn u32_at(&self, i: usize, offset: usize) -> u32 {
        let o = i * self.stride + offset;
        u32::from_le_bytes([self.data[o], self.data[o + 1], self.data[o + 2], self.data[o + 3]])
    }

    /// Checks what a reader relies on: a stride, whole points, known field types, fields inside a point.
    fn validate(self) -> Result<Self, String> {
        if self.stride == 0 && !self.data.is_empty() {
            return Err("point_stride is 0".into());
        }
        if self.stride > 0 && !self.data.len().is_multiple_of(self.stride) {
            return Err(format!("{} bytes are not a whole number of {}-byte points", self.data.len(), self.stride));
        }
        for f in &self.fields {
            let size = match f.kind {
                UINT8 => 1,
                UINT32 | FLOAT32 => 4,
                k => return Err(format!("field {} has numeric type {k}", f.name)),
            };
            if f.offset + size > self.stride {
                return Err(format!("field {} at byte {} overruns the {}-byte point", f.name, f.offset, self.stride));
            }
        }
        Ok(self)
    }

    /// A snapshot from its protobuf encoding.
    fn from_protobuf(bytes: &[u8]) -> Result<Self, String> {
        let pc = PointCloud::decode(bytes).map_err(|e| e.to_string())?;
        let time_ns = pc.timestamp.map_or(0, |t| t.total_nanos());
        let fields = pc
            .fields
            .iter()
            .map(|f| PointField { name: f.name.clone(), offset: f.offset as usize, kind: f.r#type.max(0) as u32 })
            .collect();
        PointSnapshot { time_ns, stride: pc.point_stride as usize, fields, data: pc.data.to_vec() }.validate()
    }

    /// A snapshot from the JSON encoding of logs before protobuf snapshots (base64 data).
    fn from_json(bytes: &[u8]) -> Result<Self, String> {
        use base64::Engine;
        let msg: serde_json::Value = serde_json::from_slice(bytes).map_err(|e| e.to_string())?;
        let time_ns =
            (|| Some(msg["timestamp"]["sec"].as_u64()? * 1_000_000_000 + msg["timestamp"]["nsec"].as_u64()?))()
                .ok_or("no timestamp")?;
        let stride = msg["point_stride"].as_u64().ok_or("no point_stride")? as usize;
        let fields = msg["fields"]
            .as_array()
            .ok_or("no fields")?
            .iter()
            .map(|f| {
                Some(PointField {
                    name: f["name"].as_str()?.to_string(),
                    offset: f["offset"].as_u64()? as usize,
                    kind: u32::try_from(f["type"].as_u64()?).ok()?,
                })
            })
            .collect::<Option<Vec<_>>>()
            .ok_or("a field without name, offset or type")?;
        let data = base64::engine::general_purpose::STANDARD
            .decode(msg["data"].as_str().ok_or("no data")?)
            .map_err(|e| e.to_string())?;
        PointSnapshot { time_ns, stride, fields, data }.validate()
    }
}

/// Every particle snapshot of `topic` (`/volcano/particles/<phase>`) in a log, in order; protobuf (this
/// version's logs) or JSON (older logs), as the channel says.
pub fn read_points(path: &Path, topic: &str) -> Result<Vec<PointSnapshot>, LogError> {
    read_topic(path, topic, decode_points)
}

/// One pass over every particle snapshot of a log (every phase, and the mountain's changes), in log order:
/// `visit` gets each with its topic. Memory holds one snapshot at a time, not the log's all.
pub fn visit_points(
    path: &Path,
    mut visit: impl FnMut(&str, PointSnapshot) -> Result<(), String>,
) -> Result<(), LogError> {
    visit_topics(path, |t| t.starts_with(TOPIC_PARTICLES), |m| visit(&m.channel.topic, decode_points(m)?))
}

/// A snapshot message, protobuf or JSON as its channel says.
fn decode_points(m: &mcap::Message<'_>) -> Result<PointSnapshot, String> {
    match m.channel.message_encoding.as_str() {
        "protobuf" => PointSnapshot::from_protobuf(&m.data),
        "json" => PointSnapshot::from_json(&m.data),
        other => Err(format!("message encoding {other:?}")),
    }
}

/// A snapshot's rows by particle id (the 4 bytes after x, y, z), for [`apply_change`].
pub fn rows_by_id(base: &PointSnapshot) -> Result<std::collections::HashMap<u32, usize>, String> {
    let stride = base.stride;
    if stride < 16 {
        return Err(format!("a snapshot of {stride} bytes a point has no id"));
    }
    Ok(base.data.chunks_exact(stride).enumerate().map(|(k, r)| (point_id(r), k)).collect())
}

/// Replaces the rows of `base` (found by id through `rows`, [`rows_by_id`]) with those of a logged change.
pub fn apply_change(
    base: &mut PointSnapshot,
    rows: &std::collections::HashMap<u32, usize>,
    change: &PointSnapshot,
) -> Result<(), String> {
    let stride = base.stride;
    if change.stride != stride || change.fields != base.fields {
        return Err("a change of the mountain has other fields than its snapshot".into());
    }
    for row in change.data.chunks_exact(stride) {
        let k = *rows
            .get(&point_id(row))
            .ok_or_else(|| format!("a change names particle {} not in the snapshot", point_id(row)))?;
        base.data[k * stride..(k + 1) * stride].copy_from_slice(row);
    }
    Ok(())
}

fn point_id(row: &[u8]) -> u32 {
    u32::from_le_bytes([row[12], row[13], row[14], row[15]])
}

/// Why a log is not a finished one (summary, footer and end magic), if it is not: a run killed (SIGKILL, out of
/// memory) or stopped by a full disk leaves its complete chunks and a partial one. Every reader here then reads
/// the complete chunks.
fn cut_short(bytes: &[u8]) -> Option<String> {
    match mcap::Summary::read(bytes) {
        Ok(Some(_)) => None,
        _ => Some(CUT_SHORT.into()),
    }
}

/// What the readers say of a log cut short.
const CUT_SHORT: &str = "it was cut short (no summary: the run was killed or its disk filled); read up to its last \
                         complete chunk (`volcano recover` rewrites it with a summary)";

/// Whether the log at `path` was cut short, and how it is read then (`None`: finished). Reads only the file's
/// last bytes: a finished log ends with the MCAP magic after its footer, one cut short does not (the readers,
/// which have the whole file, also check its summary).
pub fn log_cut_short(path: &Path) -> Result<Option<String>, LogError> {
    use std::io::{Read, Seek, SeekFrom};
    let io = |source| LogError::Io { path: path.into(), source };
    let mut f = File::open(path).map_err(io)?;
    let len = f.metadata().map_err(io)?.len();
    let mut tail = vec![0u8; mcap::MAGIC.len()];
    let ends_with_magic = len >= tail.len() as u64
        && f.seek(SeekFrom::End(-(tail.len() as i64))).and_then(|_| f.read_exact(&mut tail)).is_ok()
        && tail == mcap::MAGIC;
    Ok((!ends_with_magic).then(|| CUT_SHORT.to_string()))
}

/// The records of a log cut short, up to its last complete chunk: channels with their message counts, and the
/// metadata.
struct Scanned<'a> {
    schemas: BTreeMap<u16, (mcap::records::SchemaHeader, std::borrow::Cow<'a, [u8]>)>,
    channels: BTreeMap<u16, mcap::records::Channel>,
    counts: BTreeMap<u16, u64>,
    metadata: BTreeMap<String, String>,
    messages: Vec<(mcap::records::MessageHeader, std::borrow::Cow<'a, [u8]>)>,
}

fn scan(bytes: &[u8], keep_messages: bool) -> Result<Scanned<'_>, mcap::McapError> {
    let mut s = Scanned {
        schemas: BTreeMap::new(),
        channels: BTreeMap::new(),
        counts: BTreeMap::new(),
        metadata: BTreeMap::new(),
        messages: Vec::new(),
    };
    for rec in mcap::read::ChunkFlattener::new_with_options(bytes, mcap::read::Options::IgnoreEndMagic.into())? {
        let Ok(rec) = rec else { break };
        match rec {
            mcap::records::Record::Schema { header, data } => {
                s.schemas.insert(header.id, (header, data));
            }
            mcap::records::Record::Channel(c) => {
                s.channels.insert(c.id, c);
            }
            mcap::records::Record::Metadata(m) => s.metadata.extend(m.metadata),
            mcap::records::Record::Message { header, data } => {
                *s.counts.entry(header.channel_id).or_default() += 1;
                if keep_messages {
                    s.messages.push((header, data));
                }
            }
            _ => {}
        }
    }
    Ok(s)
}

/// The metadata records of a log (its `pipeline` record: file, text, seed, threads, version, static phases).
pub fn read_metadata(path: &Path) -> Result<BTreeMap<String, String>, LogError> {
    let bytes = std::fs::read(path).map_err(|source| LogError::Io { path: path.into(), source })?;
    match mcap::Summary::read(&bytes) {
        Ok(Some(summary)) => Ok(metadata_of(&bytes, &summary)),
        _ => Ok(scan(&bytes, false).map_err(|source| LogError::Mcap { path: path.into(), source })?.metadata),
    }
}

/// What [`recover`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Recovery {
    /// The log was finished: nothing to do.
    AlreadyFinished,
    /// Rewritten with a summary: the messages of its complete chunks, and an `error` event saying so.
    Rewritten { messages: u64, last_step: Option<u64> },
}

/// `volcano recover`: rewrites a log that was cut short (see [`log_cut_short`]) as a finished one with the
/// messages of its complete chunks, its schemas, channels and metadata, and a last `error` event that says the
/// run was cut short. The new file is written beside it and renamed over it only when complete.
pub fn recover(path: &Path) -> Result<Recovery, LogError> {
    let bytes = std::fs::read(path).map_err(|source| LogError::Io { path: path.into(), source })?;
    if cut_short(&bytes).is_none() {
        return Ok(Recovery::AlreadyFinished);
    }
    let mcap_err = |source| LogError::Mcap { path: path.into(), source };
    let s = scan(&bytes, true).map_err(mcap_err)?;
    let tmp = path.with_extension("mcap.recover");
    let file = File::create(&tmp).map_err(|source| LogError::Io { path: tmp.clone(), source })?;
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Lz4))
        .profile("")
        .library(concat!("volcano ", env!("CARGO_PKG_VERSION"), " (recovered)"))
        .create(BufWriter::new(file))
        .map_err(mcap_err)?;
    let mut schema_ids = BTreeMap::new();
    for (id, (header, data)) in &s.schemas {
        schema_ids.insert(*id, w.add_schema(&header.name, &header.encoding, data).map_err(mcap_err)?);
    }
    let mut channel_ids = BTreeMap::new();
    for (id, c) in &s.channels {
        let schema = schema_ids.get(&c.schema_id).copied().unwrap_or(0);
        channel_ids.insert(*id, w.add_channel(schema, &c.topic, &c.message_encoding, &c.metadata).map_err(mcap_err)?);
    }
    if !s.metadata.is_empty() {
        w.write_metadata(&mcap::records::Metadata { name: "pipeline".into(), metadata: s.metadata.clone() })
            .map_err(mcap_err)?;
    }
    let (mut last, mut seq, mut last_step) = ((0u64, 0.0f64), 0u32, None);
    let steps_channel = s.channels.iter().find(|(_, c)| c.topic == TOPIC_STEPS).map(|(id, _)| *id);
    for (header, data) in &s.messages {
        let Some(&channel_id) = channel_ids.get(&header.channel_id) else { continue };
        if Some(header.channel_id) == steps_channel
            && let Ok(v) = serde_json::from_slice::<serde_json::Value>(data)
        {
            last_step = v["step"].as_u64().or(last_step);
            last.1 = v["time_s"].as_f64().unwrap_or(last.1);
        }
        last.0 = last.0.max(header.log_time);
        seq = seq.max(header.sequence);
        w.write_to_known_channel(&mcap::records::MessageHeader { channel_id, ..*header }, data).map_err(mcap_err)?;
    }
    if let Some((&old, _)) = s.channels.iter().find(|(_, c)| c.topic == TOPIC_EVENTS)
        && let Some(&channel_id) = channel_ids.get(&old)
    {
        let step = last_step.map_or("its first step".into(), |k| format!("step {k}"));
        let v = json!({"time_s": last.1, "step": last_step.unwrap_or(0), "kind": "error",
            "message": format!("the run was cut short after {step} (killed, or its disk filled); this log was recovered from its complete chunks by `volcano recover`")});
        let header =
            mcap::records::MessageHeader { channel_id, sequence: seq + 1, log_time: last.0, publish_time: last.0 };
        w.write_to_known_channel(&header, v.to_string().as_bytes()).map_err(mcap_err)?;
    }
    w.finish().map_err(mcap_err)?;
    {
        use std::io::Write;
        w.into_inner().flush().map_err(|source| LogError::Io { path: tmp.clone(), source })?;
    }
    std::fs::rename(&tmp, path).map_err(|source| LogError::Io { path: path.into(), source })?;
    Ok(Recovery::Rewritten { messages: s.messages.len() as u64, last_step })
}

fn metadata_of(bytes: &[u8], summary: &mcap::Summary) -> BTreeMap<String, String> {
    let mut metadata = BTreeMap::new();
    for idx in &summary.metadata_indexes {
        let start = idx.offset as usize;
        let end = start + idx.length as usize;
        if let Some(rec) = bytes.get(start..end)
            && rec.len() > 9
            && let Ok(mcap::records::Record::Metadata(m)) = mcap::read::parse_record(rec[0], &rec[9..])
        {
            metadata.extend(m.metadata);
        }
    }
    metadata
}

/// Reads a log's channels, metadata, per-stage totals and events; a log cut short from its complete chunks
/// (and [`Inspection::cut_short`] says so).
pub fn inspect(path: &Path) -> Result<Inspection, LogError> {
    let bytes = std::fs::read(path).map_err(|source| LogError::Io { path: path.into(), source })?;
    let mcap_err = |source| LogError::Mcap { path: path.into(), source };
    let cut = cut_short(&bytes);
    let (mut channels, metadata): (Vec<ChannelInfo>, _) = match mcap::Summary::read(&bytes) {
        Ok(Some(summary)) => {
            let counts = summary.stats.as_ref().map(|s| s.channel_message_counts.clone()).unwrap_or_default();
            let channels = summary
                .channels
                .values()
                .map(|c| ChannelInfo {
                    topic: c.topic.clone(),
                    encoding: c.message_encoding.clone(),
                    schema: c.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default(),
                    messages: counts.get(&c.id).copied().unwrap_or(0),
                })
                .collect();
            (channels, metadata_of(&bytes, &summary))
        }
        _ => {
            let s = scan(&bytes, false).map_err(mcap_err)?;
            let channels = s
                .channels
                .values()
                .map(|c| ChannelInfo {
                    topic: c.topic.clone(),
                    encoding: c.message_encoding.clone(),
                    schema: s.schemas.get(&c.schema_id).map(|(h, _)| h.name.clone()).unwrap_or_default(),
                    messages: s.counts.get(&c.id).copied().unwrap_or(0),
                })
                .collect();
            (channels, s.metadata)
        }
    };
    channels.sort_by(|a, b| a.topic.cmp(&b.topic));
    let mut stages: Vec<StageTime> = Vec::new();
    let mut steps = 0;
    for rec in read_json(path, TOPIC_STEPS)? {
        steps += 1;
        for s in rec["stages"].as_array().into_iter().flatten() {
            let name = s["name"].as_str().unwrap_or("?").to_string();
            let t = s["wall_s"].as_f64().unwrap_or(0.0);
            let k = match stages.iter().position(|x| x.name == name) {
                Some(k) => {
                    stages[k].total_s += t;
                    stages[k].steps += 1;
                    k
                }
                None => {
                    stages.push(StageTime { name, total_s: t, steps: 1, reported: BTreeMap::new() });
                    stages.len() - 1
                }
            };
            let x = &mut stages[k];
            if let Some(v) = s["iterations"].as_f64() {
                x.report("iterations", v);
            }
            for (c, v) in s["counters"].as_object().into_iter().flatten() {
                if let Some(v) = v.as_f64() {
                    x.report(c, v);
                }
            }
        }
    }
    let events = read_json(path, TOPIC_EVENTS)?;
    Ok(Inspection { channels, metadata, stages, steps, events, cut_short: cut })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn log_with(path: &Path, encoding: &str, messages: &[Vec<u8>]) {
        let mut w = mcap::Writer::new(BufWriter::new(File::create(path).expect("create"))).expect("writer");
        let schema = w.add_schema("foxglove.PointCloud", "jsonschema", b"{}").expect("schema");
        let ch = w.add_channel(schema, "/volcano/particles/lava", encoding, &BTreeMap::new()).expect("channel");
        for (k, data) in messages.iter().enumerate() {
            let header =
                mcap::records::MessageHeader { channel_id: ch, sequence: k as u32, log_time: 0, publish_time: 0 };
            w.write_to_known_channel(&header, data).expect("write");
        }
        w.finish().expect("finish");
    }

    /// `inspect` tallies each stage's iterations and counters over the steps that report them: mean, least,
    /// greatest and how many steps (a stage that reports nothing in a step does not dilute its mean; a value
    /// that is not finite is left out).
    #[test]
    fn inspect_tallies_iterations_and_counters_per_stage() {
        let dir = std::env::temp_dir().join(format!("volcano-runlog-tally-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("steps.mcap");
        let mut w = mcap::Writer::new(BufWriter::new(File::create(&path).expect("create"))).expect("writer");
        let schema = w.add_schema("volcano.Step", "jsonschema", STEP_SCHEMA.as_bytes()).expect("schema");
        let ch = w.add_channel(schema, TOPIC_STEPS, "json", &BTreeMap::new()).expect("channel");
        let steps = [
            json!({"step": 1, "time_s": 0.001, "dt_s": 0.001, "stages": [
                {"name": "pcisph", "wall_s": 0.5, "iterations": 3, "counters": {"diverged": 0.0}},
                {"name": "heat", "wall_s": 0.25, "counters": {"explicit_substeps": 2.0}}]}),
            json!({"step": 2, "time_s": 0.002, "dt_s": 0.001, "stages": [
                {"name": "pcisph", "wall_s": 0.5, "iterations": 6},
                {"name": "heat", "wall_s": 0.25, "counters": {"explicit_substeps": 1.0, "odd": "x"}}]}),
        ];
        for (k, v) in steps.iter().enumerate() {
            let header =
                mcap::records::MessageHeader { channel_id: ch, sequence: k as u32, log_time: 0, publish_time: 0 };
            w.write_to_known_channel(&header, v.to_string().as_bytes()).expect("write");
        }
        w.finish().expect("finish");
        let r = inspect(&path).expect("inspect");
        assert_eq!(r.steps, 2);
        let pcisph = r.stages.iter().find(|s| s.name == "pcisph").expect("pcisph");
        assert_eq!(pcisph.tally("iterations"), Some(&Tally { sum: 9.0, min: 3.0, max: 6.0, steps: 2 }));
        assert_eq!(pcisph.tally("iterations").map(Tally::mean), Some(4.5));
        assert_eq!(pcisph.tally("diverged").map(|t| t.steps), Some(1));
        let heat = r.stages.iter().find(|s| s.name == "heat").expect("heat");
        assert_eq!(heat.tally("explicit_substeps").map(Tally::mean), Some(1.5));
        assert!(heat.tally("odd").is_none() && heat.tally("iterations").is_none());
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Logs written before protobuf snapshots (JSON with base64 data) still read, point for point.
    #[test]
    fn json_snapshots_of_older_logs_read_back() {
        let dir = std::env::temp_dir().join(format!("volcano-runlog-json-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("old.mcap");
        let mut data = Vec::new();
        for (x, id) in [(1.5f32, 7u32), (-2.0, 9)] {
            for c in [x, 0.0, 0.25] {
                data.extend_from_slice(&c.to_le_bytes());
            }
            data.extend_from_slice(&id.to_le_bytes());
        }
        use base64::Engine;
        let msg = json!({
            "timestamp": {"sec": 1, "nsec": 500},
            "point_stride": 16,
            "fields": [
                {"name": "x", "offset": 0, "type": 7}, {"name": "y", "offset": 4, "type": 7},
                {"name": "z", "offset": 8, "type": 7}, {"name": "id", "offset": 12, "type": 5}
            ],
            "data": base64::engine::general_purpose::STANDARD.encode(&data),
        });
        log_with(&path, "json", &[serde_json::to_vec(&msg).expect("json")]);
        let snaps = read_points(&path, "/volcano/particles/lava").expect("read");
        assert_eq!(snaps.len(), 1);
        let s = &snaps[0];
        assert_eq!((s.time_ns, s.stride, s.len()), (1_000_000_500, 16, 2));
        assert_eq!((s.f32_at(0, 0), s.u32_at(0, 12), s.f32_at(1, 0), s.u32_at(1, 12)), (1.5, 7, -2.0, 9));
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A snapshot that is not what it says (a truncated message, a field past the point's end) is an error
    /// naming the topic and message, not a panic or a read out of bounds.
    #[test]
    fn malformed_snapshots_are_errors_naming_topic_and_message() {
        let dir = std::env::temp_dir().join(format!("volcano-runlog-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let good = PointCloud {
            point_stride: 4,
            fields: vec![PackedElementField { name: "x".into(), offset: 0, r#type: FLOAT32 as i32 }],
            data: vec![0u8; 8].into(),
            ..Default::default()
        };
        let mut bytes = Vec::new();
        good.encode(&mut bytes).expect("encode");
        let over = PointCloud {
            fields: vec![PackedElementField { name: "y".into(), offset: 2, r#type: FLOAT32 as i32 }],
            ..good.clone()
        };
        let mut over_bytes = Vec::new();
        over.encode(&mut over_bytes).expect("encode");
        for (name, msg, expect) in [
            ("truncated", bytes[..bytes.len() - 3].to_vec(), "message 0"),
            ("overrun", over_bytes, "field y at byte 2 overruns the 4-byte point"),
        ] {
            let path = dir.join(format!("{name}.mcap"));
            log_with(&path, "protobuf", &[msg]);
            let e = read_points(&path, "/volcano/particles/lava").expect_err(name).to_string();
            assert!(e.contains("/volcano/particles/lava") && e.contains(expect), "{name}: {e}");
        }
        let path = dir.join("good.mcap");
        log_with(&path, "protobuf", &[bytes]);
        assert_eq!(read_points(&path, "/volcano/particles/lava").expect("good")[0].len(), 2);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
