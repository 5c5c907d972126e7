//! The `volcano` application: wires pipeline files (volcano-io), the core pipeline and the stages together.
//! `volcano run` is [`run`]; the CLI in `main.rs` is a thin layer over this module.

pub mod compare;
pub mod surface;
pub mod sweep;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use volcano_core::{Pipeline, RunError};
use volcano_io::checkpoint::{CheckpointError, CheckpointMeta};
use volcano_io::pipeline_file::{LoadedPipeline, PipelineFileError, PipelineSource};
use volcano_io::run_log::{LogError, RunLog, RunMeta};

/// The pipeline `volcano run` uses without a file.
pub const DEFAULT_PIPELINE: &str = include_str!("../pipelines/eruption_small.toml");
/// The name it has in messages and logs.
pub const DEFAULT_PIPELINE_NAME: &str = "<embedded default: pipelines/eruption_small.toml>";

/// Links every stage crate, so all stage types are registered. Returns the number of stage types.
pub fn link_stages() -> usize {
    volcano_stages::link()
}

/// Where a pipeline comes from.
#[derive(Debug, Clone)]
pub enum PipelineInput {
    File(PathBuf),
    Text { name: String, text: String },
}

impl PipelineInput {
    pub fn default_pipeline() -> Self {
        PipelineInput::Text { name: DEFAULT_PIPELINE_NAME.into(), text: DEFAULT_PIPELINE.into() }
    }

    /// Output folder name: the file stem, or `default`.
    pub fn stem(&self) -> String {
        match self {
            PipelineInput::File(p) => p.file_stem().map_or("run".into(), |s| s.to_string_lossy().into_owned()),
            PipelineInput::Text { .. } => "default".into(),
        }
    }

    /// Parses the pipeline.
    pub fn load(&self) -> Result<LoadedPipeline, PipelineFileError> {
        link_stages();
        match self {
            PipelineInput::File(p) => volcano_io::load(p),
            PipelineInput::Text { name, text } => volcano_io::parse(name, text),
        }
    }
}

/// Options of `volcano run`.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    pub out_dir: PathBuf,
    pub threads: Option<usize>,
    pub force: bool,
    pub progress: bool,
    pub check_finite: bool,
    /// Stop after this many steps (used to smoke-test every pipeline file).
    pub max_steps: Option<u64>,
    /// Write a checkpoint at the first output frame at or after every multiple of this simulated time, s.
    pub checkpoint_every_s: Option<f64>,
}

/// Per-stage total time of a run.
#[derive(Debug, Clone)]
pub struct StageTotal {
    pub name: String,
    pub total_s: f64,
}

/// What a run produced.
#[derive(Debug)]
pub struct RunOutcome {
    pub log_path: PathBuf,
    pub steps: u64,
    pub time_s: f64,
    pub frames: u64,
    pub wall_s: f64,
    pub stages: Vec<StageTotal>,
    /// Per frame stage (surface extraction, rendering) its total over all output frames.
    pub frame_stages: Vec<StageTotal>,
    /// [`Pipeline::state_hash`] at the end: equal for equal runs (same pipeline, seed and thread count).
    pub state_hash: u64,
    /// Checkpoints written, in order.
    pub checkpoints: Vec<PathBuf>,
    /// MP4 videos of the rendered frames (when ffmpeg is on the PATH), one per rendering stage.
    pub videos: Vec<PathBuf>,
    pub pipeline: Pipeline,
}

/// Why `volcano run` failed. Every variant after the log was opened leaves a finished log behind.
#[derive(Debug, thiserror::Error)]
pub enum RunFailure {
    #[error(transparent)]
    Pipeline(#[from] PipelineFileError),
    #[error("output folder {0} already holds a run (run.mcap); pass --force to overwrite it")]
    OutputExists(PathBuf),
    #[error("cannot create output folder {path}: {source}")]
    OutputDir { path: PathBuf, source: std::io::Error },
    #[error(transparent)]
    Log(#[from] LogError),
    #[error("{source}\n  the run log up to step {step} is in {log}", log = .log_path.display())]
    Run { source: RunError, step: u64, log_path: PathBuf },
    #[error("stage `{stage}` panicked at step {step}: {message} (a bug: please report it); the run log is complete in {}", .log_path.display())]
    Panic { stage: String, step: u64, message: String, log_path: PathBuf },
    #[error("interrupted at step {step} (t = {time_s:.4} s); the run log is complete in {}", .log_path.display())]
    Interrupted { step: u64, time_s: f64, log_path: PathBuf },
    #[error("{source}; the run log is complete in {}", .log_path.display())]
    FrameFile { source: volcano_io::frame_files::FrameFileError, log_path: PathBuf },
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error("checkpoint {}: {message}", .path.display())]
    Restore { path: PathBuf, message: String },
}

/// Builds a pipeline from its input (for `check`, `graph` and tests).
pub fn build(input: &PipelineInput, threads: Option<usize>) -> Result<(Pipeline, PipelineSource), PipelineFileError> {
    input.load()?.build(threads)
}

/// Runs a pipeline to its end time, writing `run.mcap` into the output folder.
pub fn run(input: &PipelineInput, opts: &RunOptions, interrupt: &AtomicBool) -> Result<RunOutcome, RunFailure> {
    let (pipeline, source) = build(input, opts.threads)?;
    drive(pipeline, &source, opts, interrupt, None)
}

/// Continues a run from a checkpoint written by `run` with `checkpoint_every_s`: rebuilds the pipeline from the
/// text saved in it, restores the particles, the stages' state and the clock, checks the state hash, and runs to
/// the end time, writing a new `run.mcap` into the output folder. With the same thread count (the checkpoint's,
/// unless `opts.threads` overrides it) the end state equals the uninterrupted run's bit for bit.
pub fn resume(checkpoint: &Path, opts: &RunOptions, interrupt: &AtomicBool) -> Result<RunOutcome, RunFailure> {
    let c = volcano_io::read_checkpoint(checkpoint)?;
    let input = PipelineInput::Text { name: c.meta.pipeline_file.clone(), text: c.meta.pipeline_text.clone() };
    let (mut pipeline, source) = build(&input, opts.threads.or(Some(c.meta.threads)))?;
    let restore_err = |message: String| RunFailure::Restore { path: checkpoint.to_path_buf(), message };
    pipeline.restore(c.state, c.phases).map_err(|e| restore_err(e.to_string()))?;
    let hash = pipeline.state_hash();
    if hash != c.meta.state_hash {
        return Err(restore_err(format!(
            "the restored state hashes to {hash:#018x}, the checkpoint says {:#018x} (a corrupt file?)",
            c.meta.state_hash
        )));
    }
    let from = Resumed {
        path: checkpoint.to_path_buf(),
        frames_written: c.meta.frames_written,
        next_frame: c.meta.next_frame,
    };
    drive(pipeline, &source, opts, interrupt, Some(from))
}

/// Where a resumed run picks up the driver's counters.
struct Resumed {
    path: PathBuf,
    frames_written: u64,
    next_frame: u64,
}

/// The step loop of `run` and `resume`: output frames, checkpoints, progress, and a finished log on every exit.
fn drive(
    mut pipeline: Pipeline,
    source: &PipelineSource,
    opts: &RunOptions,
    interrupt: &AtomicBool,
    resumed: Option<Resumed>,
) -> Result<RunOutcome, RunFailure> {
    pipeline.check_finite |= opts.check_finite;
    let log_path = opts.out_dir.join("run.mcap");
    if log_path.exists() && !opts.force {
        return Err(RunFailure::OutputExists(opts.out_dir.clone()));
    }
    std::fs::create_dir_all(&opts.out_dir)
        .map_err(|source| RunFailure::OutputDir { path: opts.out_dir.clone(), source })?;
    let meta = RunMeta {
        pipeline_file: source.file.clone(),
        pipeline_text: source.text.clone(),
        seed: pipeline.scene().seed,
        threads: pipeline.threads(),
    };
    let mut log = RunLog::create(&log_path, &meta)?;
    let (t0, step0) = (pipeline.time_s(), pipeline.step_index());
    for w in &pipeline.schedule().warnings {
        eprintln!("warning: {}", w.0);
        log.log_event(t0, step0, "warning", &w.0)?;
    }
    let started = match &resumed {
        Some(r) => format!("resumed from {} at t = {t0} s, step {step0}; ", r.path.display()),
        None => String::new(),
    };
    log.log_event(
        t0,
        step0,
        "started",
        &format!("{started}{} particles, stages: {}", pipeline.store().len(), pipeline.stage_names().join(", ")),
    )?;
    let bar = progress_bar(opts.progress, pipeline.scene().end_time_s);
    let start = Instant::now();
    let every = pipeline.scene().output_every_s;
    let mut book = FrameBook::new(&pipeline, opts);
    // Output frame k is due at k * every (a product, not a running sum, so the times do not drift). A resumed
    // log starts with the checkpoint's frame again, under its number.
    let (mut frames, mut next_k) = match &resumed {
        Some(r) => {
            book.write(&mut log, &mut pipeline, bar.as_ref(), r.frames_written.saturating_sub(1))?;
            (r.frames_written, r.next_frame)
        }
        None => {
            book.write(&mut log, &mut pipeline, bar.as_ref(), 0)?;
            (1, 1)
        }
    };
    let ckpt_every = opts.checkpoint_every_s.filter(|t| *t > 0.0);
    let ckpt_dir = opts.out_dir.join("checkpoints");
    let mut next_ckpt_k = ckpt_every.map_or(u64::MAX, |t| (pipeline.time_s() / t + 1e-9).floor() as u64 + 1);
    let mut checkpoints = Vec::new();
    let mut steps = 0u64;
    while !pipeline.finished() && opts.max_steps.is_none_or(|m| steps < m) {
        if interrupt.load(Ordering::SeqCst) {
            let (step, time_s) = (pipeline.step_index(), pipeline.time_s());
            book.write(&mut log, &mut pipeline, bar.as_ref(), frames)?;
            log.log_event(time_s, step, "interrupted", "interrupted by the user (Ctrl-C)")?;
            log.finish()?;
            return Err(RunFailure::Interrupted { step, time_s, log_path });
        }
        let next_output = next_k as f64 * every;
        pipeline.stop_at_s = Some(next_output);
        let stepped = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| pipeline.step()));
        let rec = match stepped {
            Ok(Ok(r)) => r,
            Err(panic) => {
                let what = panic_text(&*panic);
                let stage = pipeline.current_stage().unwrap_or("(between stages)").to_string();
                let (step, time_s) = (pipeline.step_index(), pipeline.time_s());
                log.log_event(time_s, step, "error", &format!("stage `{stage}` panicked: {what}"))?;
                log.finish()?;
                if let Some(b) = &bar {
                    b.abandon();
                }
                return Err(RunFailure::Panic { stage, step, message: what, log_path });
            }
            Ok(Err(e)) => {
                let (step, time_s) = (pipeline.step_index(), pipeline.time_s());
                log.log_event(time_s, step, "error", &e.to_string())?;
                log.finish()?;
                if let Some(b) = &bar {
                    b.abandon();
                }
                return Err(RunFailure::Run { source: e, step, log_path });
            }
        };
        steps += 1;
        book.add_step(&rec);
        log.log_step(&rec)?;
        if pipeline.time_s() >= next_output - 1e-9 * every || pipeline.finished() {
            book.write(&mut log, &mut pipeline, bar.as_ref(), frames)?;
            frames += 1;
            while next_k as f64 * every <= pipeline.time_s() + 1e-9 * every {
                next_k += 1;
            }
            if let Some(t) = ckpt_every
                && !pipeline.finished()
                && pipeline.time_s() >= next_ckpt_k as f64 * t - 1e-9 * t
            {
                let path = ckpt_dir.join(format!("step-{:08}.ckpt", pipeline.step_index()));
                let meta = CheckpointMeta {
                    pipeline_file: source.file.clone(),
                    pipeline_text: source.text.clone(),
                    threads: pipeline.threads(),
                    frames_written: frames,
                    next_frame: next_k,
                    state_hash: pipeline.state_hash(),
                };
                let written = std::fs::create_dir_all(&ckpt_dir)
                    .map_err(|source| CheckpointError::Io { path: ckpt_dir.clone(), source })
                    .and_then(|()| volcano_io::write_checkpoint(&path, &meta, &pipeline));
                if let Err(e) = written {
                    log.log_event(pipeline.time_s(), pipeline.step_index(), "error", &e.to_string())?;
                    log.finish()?;
                    return Err(e.into());
                }
                log.log_event(pipeline.time_s(), pipeline.step_index(), "checkpoint", &path.display().to_string())?;
                checkpoints.push(path);
                while next_ckpt_k as f64 * t <= pipeline.time_s() + 1e-9 * t {
                    next_ckpt_k += 1;
                }
            }
        }
        if let Some(b) = &bar {
            let el = start.elapsed().as_secs_f64().max(1e-9);
            b.set_position((pipeline.time_s() * 1000.0) as u64);
            b.set_message(format!(
                "t = {:.3} s, step {}, {} particles, {:.1} steps/s",
                pipeline.time_s(),
                pipeline.step_index(),
                pipeline.store().len(),
                steps as f64 / el
            ));
        }
    }
    if let Some(b) = &bar {
        b.finish();
    }
    let state_hash = pipeline.state_hash();
    let mut videos = Vec::new();
    for stage in &book.image_stages {
        match encode_video(&opts.out_dir, stage, 1.0 / every) {
            Ok(Some(v)) => {
                log.log_event(pipeline.time_s(), pipeline.step_index(), "video", &v.display().to_string())?;
                videos.push(v);
            }
            Ok(None) => {}
            Err(message) => log.log_event(pipeline.time_s(), pipeline.step_index(), "warning", &message)?,
        }
    }
    log.log_event(
        pipeline.time_s(),
        pipeline.step_index(),
        "finished",
        &format!("{steps} steps, state hash {state_hash:#018x}"),
    )?;
    log.finish()?;
    Ok(RunOutcome {
        log_path,
        steps,
        time_s: pipeline.time_s(),
        frames,
        wall_s: start.elapsed().as_secs_f64(),
        stages: book.step_totals,
        frame_stages: book.frame_totals,
        state_hash,
        checkpoints,
        videos,
        pipeline,
    })
}

/// Encodes `<out>/<stage>/*.png` as `<out>/<stage>.mp4` (H.264, `fps` frames per second: real time at the
/// output cadence) when `ffmpeg` is on the PATH; `Ok(None)` without ffmpeg, `Err` (a warning, the frames stay)
/// when it fails.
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
    let video = out_dir.join(format!("{stage}.mp4"));
    let pattern = out_dir.join(stage).join("*.png");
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

/// The driver's bookkeeping between output frames: steps and stage wall time since the last frame, for the
/// paper's Table 2 columns, and the writing of a frame (frame stages, their files, statistics, particles).
struct FrameBook {
    out_dir: PathBuf,
    print: bool,
    steps: u64,
    simulation_s: f64,
    stage_s: std::collections::BTreeMap<String, f64>,
    /// Stage names by role in Table 2.
    heat_transition: Vec<String>,
    surface: Vec<String>,
    printed_header: bool,
    /// Whole-run totals per step stage and per frame stage, in first-run order.
    step_totals: Vec<StageTotal>,
    frame_totals: Vec<StageTotal>,
    /// Stages that wrote images.
    image_stages: std::collections::BTreeSet<String>,
}

impl FrameBook {
    fn new(p: &Pipeline, opts: &RunOptions) -> Self {
        let named = |types: &[&str]| {
            p.stages().filter(|e| types.contains(&e.type_name())).map(|e| e.name.clone()).collect::<Vec<_>>()
        };
        FrameBook {
            out_dir: opts.out_dir.clone(),
            print: opts.progress,
            steps: 0,
            simulation_s: 0.0,
            stage_s: Default::default(),
            heat_transition: named(&["heat", "state_transition"]),
            surface: named(&["surface_extraction"]),
            printed_header: false,
            step_totals: Vec::new(),
            frame_totals: Vec::new(),
            image_stages: Default::default(),
        }
    }

    fn add_step(&mut self, rec: &volcano_core::StepRecord) {
        self.steps += 1;
        self.simulation_s += rec.wall_s;
        for s in &rec.stages {
            *self.stage_s.entry(s.name.clone()).or_default() += s.wall_s;
            add_total(&mut self.step_totals, &s.name, s.wall_s);
        }
    }

    /// Runs the frame stages, writes their files, and logs the statistics, the particles and the Table 2 row.
    /// A failing frame stage or file ends the run with the log finished.
    fn write(
        &mut self,
        log: &mut RunLog,
        p: &mut Pipeline,
        bar: Option<&indicatif::ProgressBar>,
        frame: u64,
    ) -> Result<(), RunFailure> {
        let log_path = log.path().to_path_buf();
        let mut files = Vec::new();
        let mut frame_stages = Vec::new();
        if p.has_frame_stages() {
            let ran = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| p.frame()));
            let (step, time_s) = (p.step_index(), p.time_s());
            let rec = match ran {
                Ok(Ok(r)) => r,
                Ok(Err(e)) => {
                    log.log_event(time_s, step, "error", &e.to_string())?;
                    log.finish()?;
                    return Err(RunFailure::Run { source: e, step, log_path });
                }
                Err(panic) => {
                    let message = panic_text(&*panic);
                    let stage = p.current_stage().unwrap_or("(frame)").to_string();
                    log.log_event(time_s, step, "error", &format!("stage `{stage}` panicked: {message}"))?;
                    log.finish()?;
                    return Err(RunFailure::Panic { stage, step, message, log_path });
                }
            };
            for a in &rec.artifacts {
                if matches!(a.data, volcano_core::ArtifactData::Image(_)) {
                    self.image_stages.insert(a.stage.clone());
                }
                match volcano_io::frame_files::write_artifact(&self.out_dir, frame, time_s, a) {
                    Ok(path) => files.push(path),
                    Err(e) => {
                        log.log_event(time_s, step, "error", &e.to_string())?;
                        log.finish()?;
                        return Err(RunFailure::FrameFile { source: e, log_path });
                    }
                }
            }
            for t in &rec.stages {
                add_total(&mut self.frame_totals, &t.name, t.wall_s);
            }
            frame_stages = rec.stages;
        }
        let stats = p.stats();
        log.log_stats(frame, &stats)?;
        log.log_particles(p.time_s(), p.store())?;
        let count = |m: &std::collections::BTreeMap<String, u64>, k: &str| m.get(k).copied().unwrap_or(0);
        let heat_s: f64 = self.heat_transition.iter().filter_map(|n| self.stage_s.get(n)).sum();
        let surface_s: f64 = frame_stages.iter().filter(|t| self.surface.contains(&t.name)).map(|t| t.wall_s).sum();
        let lava_total = count(&stats.counts, "lava");
        let row = serde_json::json!({
            "frame": frame,
            "time_s": p.time_s(),
            "step": p.step_index(),
            "steps": self.steps,
            "lava_fluid": stats.lava_states.get("fluid").copied().unwrap_or(lava_total),
            "lava_solid": count(&stats.lava_states, "solid"),
            "lava_total": lava_total,
            "mountain": count(&stats.counts, "boundary"),
            "smoke": count(&stats.counts, "smoke"),
            "heat_transition_s": heat_s,
            "simulation_s": self.simulation_s,
            "surface_s": surface_s,
            "frame_stages": frame_stages,
            "files": files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>(),
        });
        log.log_frame(p.time_s(), &row)?;
        if self.print && p.has_frame_stages() {
            let mut text = String::new();
            if !self.printed_header {
                text += "frame   time s  lava fluid  lava solid  lava total  mountain   smoke  heat+trans s  simulation s  surface s\n";
                self.printed_header = true;
            }
            text += &format!(
                "{frame:>5} {:>8.3} {:>11} {:>11} {:>11} {:>9} {:>7} {heat_s:>13.3} {:>13.3} {surface_s:>10.3}",
                p.time_s(),
                row["lava_fluid"].as_u64().unwrap_or(0),
                row["lava_solid"].as_u64().unwrap_or(0),
                lava_total,
                row["mountain"].as_u64().unwrap_or(0),
                row["smoke"].as_u64().unwrap_or(0),
                self.simulation_s,
            );
            match bar {
                Some(b) if !b.is_hidden() => b.println(text),
                _ => println!("{text}"),
            }
        }
        self.steps = 0;
        self.simulation_s = 0.0;
        self.stage_s.clear();
        Ok(())
    }
}

/// Adds `s` seconds to the stage `name` in `totals` (appended on its first run).
fn add_total(totals: &mut Vec<StageTotal>, name: &str, s: f64) {
    match totals.iter_mut().find(|t| t.name == name) {
        Some(t) => t.total_s += s,
        None => totals.push(StageTotal { name: name.to_string(), total_s: s }),
    }
}

fn panic_text(panic: &(dyn std::any::Any + Send)) -> String {
    panic
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_else(|| "unknown panic".into())
}

fn progress_bar(enabled: bool, end_time_s: f64) -> Option<indicatif::ProgressBar> {
    if !enabled {
        return None;
    }
    let b = indicatif::ProgressBar::new((end_time_s * 1000.0).ceil() as u64);
    let style = indicatif::ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {percent:>3}% {msg}")
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> ");
    b.set_style(style);
    Some(b)
}

/// The table of time per stage printed after a run: total, share and per step.
pub fn stage_table(stages: &[StageTotal], steps: u64) -> String {
    let total: f64 = stages.iter().map(|s| s.total_s).sum();
    let width = stages.iter().map(|s| s.name.len()).max().unwrap_or(5).max(5);
    let mut out = format!("{:<width$}  {:>10}  {:>7}  {:>12}\n", "stage", "total s", "share", "ms/step");
    for s in stages {
        out += &format!(
            "{:<width$}  {:>10.4}  {:>6.1}%  {:>12.4}\n",
            s.name,
            s.total_s,
            if total > 0.0 { 100.0 * s.total_s / total } else { 0.0 },
            if steps > 0 { 1000.0 * s.total_s / steps as f64 } else { 0.0 }
        );
    }
    out += &format!(
        "{:<width$}  {:>10.4}  {:>6.1}%  {:>12.4}\n",
        "all",
        total,
        100.0,
        if steps > 0 { 1000.0 * total / steps as f64 } else { 0.0 }
    );
    out
}

/// The table of the frame stages after a run: total and per output frame.
pub fn frame_stage_table(stages: &[StageTotal], frames: u64) -> String {
    if stages.is_empty() {
        return String::new();
    }
    let width = stages.iter().map(|s| s.name.len()).max().unwrap_or(11).max(11);
    let mut out = format!("{:<width$}  {:>10}  {:>12}\n", "frame stage", "total s", "ms/frame");
    for s in stages {
        let per = if frames > 0 { 1000.0 * s.total_s / frames as f64 } else { 0.0 };
        out += &format!("{:<width$}  {:>10.4}  {per:>12.2}\n", s.name, s.total_s);
    }
    out
}

/// `volcano check`: stages in order with their dependencies.
pub fn describe(p: &Pipeline) -> String {
    let names: Vec<String> = p.stages().map(|s| s.name.clone()).collect();
    let types: Vec<&str> = p.stages().map(|s| s.type_name()).collect();
    let sched = p.schedule();
    let mut out = String::new();
    for ph in volcano_core::Phase::ALL {
        let st = p.store().phase(ph);
        if st.is_empty() && st.defs().is_empty() {
            continue;
        }
        let attrs: Vec<String> = st.defs().iter().map(|d| format!("{} [{}]", d.name, d.unit)).collect();
        out += &format!("{ph}: {} particles; attributes: {}\n", st.len(), attrs.join(", "));
    }
    out += &format!("{} stages in order:\n", names.len());
    for (k, &i) in sched.order.iter().enumerate() {
        out += &format!("{:>3}. {} (type {}, wave {})\n", k + 1, names[i], types[i], sched.waves[i]);
        for (a, b, reasons) in &sched.edges {
            if *b == i {
                let r: Vec<String> = reasons.iter().map(ToString::to_string).collect();
                out += &format!("       after {}: {}\n", names[*a], r.join("; "));
            }
        }
    }
    for w in &sched.warnings {
        out += &format!("warning: {}\n", w.0);
    }
    out
}

/// `volcano graph`: the stage graph in Graphviz DOT.
pub fn dot(p: &Pipeline) -> String {
    let mut out = String::from("digraph pipeline {\n  rankdir=LR;\n  node [shape=box, fontname=\"Helvetica\"];\n");
    for (i, s) in p.stages().enumerate() {
        out += &format!("  s{i} [label=\"{}\\n({})\"];\n", s.name, s.type_name());
    }
    for (a, b, reasons) in &p.schedule().edges {
        let r: Vec<String> = reasons.iter().map(ToString::to_string).collect();
        out += &format!("  s{a} -> s{b} [label=\"{}\"];\n", r.join("\\n").replace('"', "'"));
    }
    out += "}\n";
    out
}

/// `volcano stages`: every stage type with its parameters, defaults and units.
pub fn stage_catalogue() -> String {
    link_stages();
    let mut out = String::new();
    for info in volcano_core::stage::stage_infos() {
        out += &format!("{}\n    {}\n", info.type_name, info.summary);
        for p in info.params {
            let unit = if p.unit.is_empty() { String::new() } else { format!(" [{}]", p.unit) };
            let default = p.default.map_or("required".to_string(), |d| format!("default {d}"));
            out += &format!("    {}{unit}: {} ({default})\n", p.name, p.doc);
        }
        if let Some(s) = volcano_core::pipeline::example_stage(info) {
            let acc: Vec<String> = s
                .accesses()
                .iter()
                .map(|a| format!("{} {}", format!("{:?}", a.mode).to_lowercase(), a.target.label()))
                .collect();
            out += &format!("    accesses (example): {}\n", acc.join(", "));
        }
    }
    out
}

/// The output folder used when `--out` is not given.
/// `volcano resume`'s output folder: `resume-<checkpoint stem>` in the run folder that holds `checkpoints/`.
pub fn default_resume_dir(checkpoint: &Path) -> PathBuf {
    let stem = checkpoint.file_stem().map_or("checkpoint".into(), |s| s.to_string_lossy().into_owned());
    let dir = checkpoint.parent().unwrap_or(Path::new("."));
    let run_dir = if dir.file_name().is_some_and(|n| n == "checkpoints") { dir.parent().unwrap_or(dir) } else { dir };
    run_dir.join(format!("resume-{stem}"))
}

pub fn default_out_dir(input: &PipelineInput) -> PathBuf {
    Path::new("out").join(input.stem())
}

/// `volcano inspect`: channels, message counts, metadata and a per-stage time table.
pub fn inspection_text(r: &volcano_io::Inspection) -> String {
    let mut out = String::new();
    if let Some(f) = r.metadata.get("pipeline_file") {
        out += &format!(
            "pipeline: {f}  seed {}  threads {}  volcano {}\n",
            r.metadata.get("seed").map_or("?", String::as_str),
            r.metadata.get("threads").map_or("?", String::as_str),
            r.metadata.get("volcano_version").map_or("?", String::as_str)
        );
    }
    out += &format!("{:<32} {:<10} {:<22} {:>9}\n", "channel", "encoding", "schema", "messages");
    for c in &r.channels {
        out += &format!("{:<32} {:<10} {:<22} {:>9}\n", c.topic, c.encoding, c.schema, c.messages);
    }
    let totals: Vec<StageTotal> =
        r.stages.iter().map(|s| StageTotal { name: s.name.clone(), total_s: s.total_s }).collect();
    out += &format!("\n{} steps\n", r.steps);
    out += &stage_table(&totals, r.steps);
    for e in &r.events {
        out += &format!(
            "event: {} at step {}: {}\n",
            e["kind"].as_str().unwrap_or("?"),
            e["step"],
            e["message"].as_str().unwrap_or("")
        );
    }
    out
}

/// Names of every registered stage type, sorted.
pub fn stage_type_names() -> Vec<&'static str> {
    link_stages();
    volcano_core::stage::stage_infos().iter().map(|i| i.type_name).collect()
}
