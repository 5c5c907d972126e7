//! The run's outputs as [`Sink`]s of the core's run loop ([`volcano_core::run`]): the MCAP log, the frame files
//! (meshes, images, and an MP4 per rendering stage when ffmpeg is present) and the checkpoints. Give them to the
//! loop in this order: [`FrameFilesSink`] first (it adds its files to the frame's Table 2 row), then [`LogSink`],
//! then [`CheckpointSink`] (its events reach the log).

use std::path::{Path, PathBuf};

use volcano_core::run::{Event, EventKind, Frame, FrameCause, Sink, SinkError};
use volcano_core::{ArtifactData, Pipeline, StepRecord};

use crate::checkpoint::{CheckpointError, CheckpointMeta, write_checkpoint};
use crate::frame_files::write_artifact;
use crate::pipeline_file::PipelineSource;
use crate::run_log::{LogError, RunLog};

/// The MCAP run log: steps, statistics, particles, the Table 2 rows and every event.
#[derive(Debug)]
pub struct LogSink {
    log: RunLog,
    snapshots: crate::run_log::Snapshots,
}

impl LogSink {
    /// A sink over `log`, with particle snapshots at the frames `snapshots` names.
    pub fn new(log: RunLog, snapshots: crate::run_log::Snapshots) -> Self {
        LogSink { log, snapshots }
    }
    pub fn path(&self) -> &Path {
        self.log.path()
    }
}

impl Sink for LogSink {
    fn on_step(&mut self, _p: &Pipeline, rec: &StepRecord) -> Result<(), SinkError> {
        self.log.log_step(rec).map_err(SinkError::new)
    }

    fn on_frame(&mut self, p: &Pipeline, frame: &mut Frame, _events: &mut Vec<Event>) -> Result<(), SinkError> {
        if frame.repeat {
            return Ok(());
        }
        let log = |e: LogError| SinkError::new(e);
        self.log.log_stats(frame.index, &frame.stats).map_err(log)?;
        if self.snapshots.at(frame.index) {
            self.log.log_particles(p.time_s(), p.store()).map_err(log)?;
        }
        let mut row = serde_json::to_value(&frame.row)
            .map_err(|e| LogError::Format { path: self.log.path().to_path_buf(), message: e.to_string() })
            .map_err(log)?;
        // The process's resident and peak resident memory at the frame (what the memory estimate is checked
        // against, and whether a long run's memory grows with its frames).
        if let Some(m) = crate::process::process_memory() {
            row["rss_bytes"] = serde_json::json!(m.rss_bytes);
            row["peak_rss_bytes"] = serde_json::json!(m.peak_rss_bytes);
        }
        self.log.log_frame(p.time_s(), &row).map_err(log)?;
        // Every output frame ends a chunk on disk: a run killed later loses at most the steps since.
        self.log.flush().map_err(log)
    }

    fn on_event(&mut self, e: &Event) -> Result<(), SinkError> {
        self.log.log_event(e.time_s, e.step, e.kind.name(), &e.message).map_err(SinkError::new)
    }

    fn close(&mut self) -> Result<(), SinkError> {
        self.log.finish().map_err(SinkError::new)
    }
}

/// The frame stages' artifacts as files, `<out>/<stage>/<frame:05>.ply|png`, and at the end an MP4 per stage that
/// rendered images (`<out>/<stage>.mp4`, when ffmpeg is on the PATH; a failing ffmpeg is a warning, the frames
/// stay).
#[derive(Debug)]
pub struct FrameFilesSink {
    out_dir: PathBuf,
    /// Stages that wrote images, for the videos.
    image_stages: std::collections::BTreeSet<String>,
    /// Frames per second of the videos: real time at the output cadence.
    fps: f64,
    pub videos: Vec<PathBuf>,
}

impl FrameFilesSink {
    pub fn new(out_dir: &Path, output_every_s: f64) -> Self {
        FrameFilesSink {
            out_dir: out_dir.to_path_buf(),
            image_stages: Default::default(),
            fps: 1.0 / output_every_s,
            videos: Vec::new(),
        }
    }
}

impl Sink for FrameFilesSink {
    fn on_frame(&mut self, p: &Pipeline, frame: &mut Frame, _events: &mut Vec<Event>) -> Result<(), SinkError> {
        let Some(rec) = &frame.record else { return Ok(()) };
        for a in &rec.artifacts {
            if matches!(a.data, ArtifactData::Image(_)) {
                self.image_stages.insert(a.stage.clone());
            }
            let path = write_artifact(&self.out_dir, frame.index, p.time_s(), a, p.scene().output_up)
                .map_err(SinkError::new)?;
            frame.row.files.push(path.display().to_string());
        }
        Ok(())
    }

    fn on_end(&mut self, p: &Pipeline, events: &mut Vec<Event>) -> Result<(), SinkError> {
        for stage in &self.image_stages {
            let (kind, message) = match encode_video(&self.out_dir, stage, self.fps) {
                Ok(Some(v)) => {
                    let m = v.display().to_string();
                    self.videos.push(v);
                    (EventKind::Video, m)
                }
                Ok(None) => continue,
                Err(message) => (EventKind::Warning, message),
            };
            events.push(Event { time_s: p.time_s(), step: p.step_index(), kind, message });
        }
        Ok(())
    }
}

/// Encodes `<out>/<stage>/*.png` as `<out>/<stage>.mp4` (H.264, `fps` frames per second) when `ffmpeg` is on the
/// PATH; `Ok(None)` without ffmpeg, `Err` (a warning, the frames stay) when it fails.
fn encode_video(out_dir: &Path, stage: &str, fps: f64) -> Result<Option<PathBuf>, String> {
    let found = std::process::Command::new("ffmpeg")
        .arg("-version")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !found {
        return Ok(None);
    }
    let path = |suffix| crate::frame_files::stage_path(out_dir, stage, suffix).map_err(|e| e.to_string());
    let (video, pattern) = (path(".mp4")?, path("")?.join("*.png"));
    let out = std::process::Command::new("ffmpeg")
        .args(["-y", "-loglevel", "error", "-framerate", &format!("{fps}"), "-pattern_type", "glob", "-i"])
        .arg(&pattern)
        .args(["-c:v", "libx264", "-pix_fmt", "yuv420p", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2"])
        .arg(&video)
        .output()
        .map_err(|e| format!("running ffmpeg for {}: {e}", video.display()))?;
    if out.status.success() && video.is_file() {
        Ok(Some(video))
    } else {
        Err(format!(
            "ffmpeg could not encode {} (the PNG frames are kept): {}",
            video.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

/// The files a run into `out_dir` would write that are there already: its log (`run.mcap`), the frame files
/// and videos of its frame stages (`<stage>/NNNNN.ply|png`, `<stage>.mp4`) and its checkpoints
/// (`checkpoints/step-NNNNNNNN.ckpt`), with their temporary files. Nothing else in the folder is listed: `--force`
/// removes exactly these before a run, so no stale frame of an earlier run is mixed into this one's video.
pub fn existing_outputs(out_dir: &Path, frame_stages: &[&str]) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> =
        ["run.mcap", "run.mcap.recover"].iter().map(|f| out_dir.join(f)).filter(|p| p.is_file()).collect();
    let listed = |dir: &Path, keep: &dyn Fn(&str) -> bool| -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
            .into_iter()
            .flatten()
            .flatten()
            .filter(|e| e.file_type().is_ok_and(|t| t.is_file()) && e.file_name().to_str().is_some_and(keep))
            .map(|e| e.path())
            .collect();
        v.sort();
        v
    };
    for stage in frame_stages {
        if let Ok(dir) = crate::frame_files::stage_path(out_dir, stage, "") {
            out.extend(listed(&dir, &crate::frame_files::is_frame_file));
        }
        if let Ok(video) = crate::frame_files::stage_path(out_dir, stage, ".mp4")
            && video.is_file()
        {
            out.push(video);
        }
    }
    out.extend(listed(&out_dir.join("checkpoints"), &crate::checkpoint::is_checkpoint_file));
    out
}

/// How often a run writes checkpoints.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum CheckpointCadence {
    /// At the first output frame at or after every multiple of this simulated time, s (the same frames in every
    /// run of the pipeline).
    Simulated(f64),
    /// At the first output frame after every this much wall-clock time, s (for long runs under a time limit).
    Wall(f64),
}

impl CheckpointCadence {
    /// `--checkpoint-every`: a plain number is simulated seconds (`0.5`); with a unit it is wall-clock time
    /// (`90s`, `30min`, `2h`).
    pub fn parse(text: &str) -> Result<Self, String> {
        let t = text.trim();
        let (number, scale) = match t {
            _ if t.ends_with("min") => (&t[..t.len() - 3], Some(60.0)),
            _ if t.ends_with('h') => (&t[..t.len() - 1], Some(3600.0)),
            _ if t.ends_with('s') => (&t[..t.len() - 1], Some(1.0)),
            _ => (t, None),
        };
        let v: f64 = number.trim().parse().map_err(|_| {
            format!("--checkpoint-every {text}: expected simulated seconds (0.5) or a wall time (90s, 30min, 2h)")
        })?;
        if !(v.is_finite() && v > 0.0) {
            return Err(format!("--checkpoint-every {text}: must be positive"));
        }
        Ok(match scale {
            None => CheckpointCadence::Simulated(v),
            Some(k) => CheckpointCadence::Wall(v * k),
        })
    }
}

/// Where a run in `out_dir` writes its checkpoint of step `step`: `<out>/checkpoints/step-NNNNNNNN.ckpt`.
pub fn checkpoint_path(out_dir: &Path, step: u64) -> PathBuf {
    out_dir.join("checkpoints").join(format!("step-{step:08}.ckpt"))
}

/// Checkpoints on a [`CheckpointCadence`], as `<out>/checkpoints/step-NNNNNNNN.ckpt` (none at the end time: the
/// run is complete there), and optionally one of the last state when the run is interrupted.
#[derive(Debug)]
pub struct CheckpointSink {
    out_dir: PathBuf,
    cadence: Option<CheckpointCadence>,
    on_interrupt: bool,
    source: PipelineSource,
    /// Simulated cadence: the index k of the next multiple due. Wall cadence: the start and the next due time.
    next_k: Option<u64>,
    wall: Option<(std::time::Instant, f64)>,
    /// Checkpoints written, in order.
    pub written: Vec<PathBuf>,
}

impl CheckpointSink {
    pub fn new(
        out_dir: &Path,
        cadence: Option<CheckpointCadence>,
        on_interrupt: bool,
        source: &PipelineSource,
    ) -> Self {
        CheckpointSink {
            out_dir: out_dir.to_path_buf(),
            cadence,
            on_interrupt,
            source: source.clone(),
            next_k: None,
            wall: None,
            written: Vec::new(),
        }
    }

    /// Whether a checkpoint is due at this output frame (and advances the cadence when it is).
    fn due(&mut self, p: &Pipeline) -> bool {
        match self.cadence {
            None => false,
            Some(CheckpointCadence::Simulated(t)) => {
                let Some(next_k) = self.next_k.as_mut() else { return false };
                if p.time_s() < *next_k as f64 * t - 1e-9 * t {
                    return false;
                }
                while *next_k as f64 * t <= p.time_s() + 1e-9 * t {
                    *next_k += 1;
                }
                true
            }
            Some(CheckpointCadence::Wall(every)) => {
                let Some((start, next)) = self.wall.as_mut() else { return false };
                let elapsed = start.elapsed().as_secs_f64();
                if elapsed < *next {
                    return false;
                }
                *next = elapsed + every;
                true
            }
        }
    }
}

impl Sink for CheckpointSink {
    fn on_start(&mut self, p: &Pipeline) -> Result<(), SinkError> {
        match self.cadence {
            Some(CheckpointCadence::Simulated(t)) => self.next_k = Some((p.time_s() / t + 1e-9).floor() as u64 + 1),
            Some(CheckpointCadence::Wall(every)) => self.wall = Some((std::time::Instant::now(), every)),
            None => {}
        }
        Ok(())
    }

    fn on_frame(&mut self, p: &Pipeline, frame: &mut Frame, events: &mut Vec<Event>) -> Result<(), SinkError> {
        // A repeated frame's state is the last output frame's: resumed as from that frame.
        let at_interrupt = frame.cause == FrameCause::Interrupt && !frame.repeat;
        let wanted = match frame.cause {
            FrameCause::Interrupt => self.on_interrupt,
            FrameCause::Output => !p.finished() && self.due(p),
            FrameCause::Start => false,
        };
        if !wanted {
            return Ok(());
        }
        let path = checkpoint_path(&self.out_dir, p.step_index());
        let meta = CheckpointMeta {
            pipeline_file: self.source.file.clone(),
            pipeline_text: self.source.text.clone(),
            threads: p.threads(),
            frames_written: frame.frames_written,
            next_frame: frame.next_frame,
            state_hash: p.state_hash(),
            at_interrupt,
        };
        let dir = self.out_dir.join("checkpoints");
        std::fs::create_dir_all(&dir)
            .map_err(|source| CheckpointError::Io { path: dir.clone(), source })
            .and_then(|()| write_checkpoint(&path, &meta, p))
            .map_err(SinkError::new)?;
        events.push(Event {
            time_s: p.time_s(),
            step: p.step_index(),
            kind: EventKind::Checkpoint,
            message: path.display().to_string(),
        });
        self.written.push(path);
        Ok(())
    }
}
