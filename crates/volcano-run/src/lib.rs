//! Volcano's run driver as a library: wires pipeline files (volcano-io), the stages and the core's run loop
//! ([`volcano_core::run`]) with the run's sinks (the MCAP log, frame files and checkpoints of volcano-io).
//! `volcano run` is [`run`], `volcano resume` is [`resume`], `volcano sweep` is [`sweep::sweep`]; the CLI only
//! parses arguments, shows progress and prints. Tests and benches get a full run with outputs from here.

pub mod compare;
pub mod slurm;
pub mod surface;
pub mod sweep;

use std::path::{Path, PathBuf};

use volcano_core::run::{Interrupt, Resume, RunStop, Sink};
use volcano_core::{Pipeline, RunError};
use volcano_io::checkpoint::CheckpointError;
use volcano_io::frame_files::FrameFileError;
use volcano_io::pipeline_file::{LoadedPipeline, PipelineFileError, PipelineSource};
use volcano_io::run_log::{LogError, RunLog, RunMeta};
use volcano_io::sinks::{CheckpointCadence, CheckpointSink, FrameFilesSink, LogSink};

pub use volcano_core::run::StageTotal;

/// The pipeline `volcano run` uses without a file.
pub const DEFAULT_PIPELINE: &str = include_str!("../../../pipelines/eruption_small.toml");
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
    pub check_finite: bool,
    /// Stop after this many steps (used to smoke-test every pipeline file).
    pub max_steps: Option<u64>,
    /// Write a checkpoint at the first output frame at or after every multiple of this simulated time, s.
    pub checkpoint_every_s: Option<f64>,
    /// Instead, at the first output frame after every this much wall-clock time, s (long runs under a time
    /// limit); it takes precedence over `checkpoint_every_s`.
    pub checkpoint_every_wall_s: Option<f64>,
    /// Particle snapshots in the log: every how many output frames (0: none) and every how many particles.
    pub snapshots: volcano_io::run_log::Snapshots,
    /// Refuse the run before allocating when its estimated peak memory exceeds this many bytes (`None`: the
    /// default budget, [`default_memory_limit`]; `Some(u64::MAX)`: none).
    pub memory_limit_bytes: Option<u64>,
    /// Also write a checkpoint of the last state when the run is interrupted (`--checkpoint-on-term`: a batch
    /// job's SIGTERM before its time limit), resumable like any other.
    pub checkpoint_on_interrupt: bool,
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
    /// The one-off setup before the first step, per stage (static grids, volumes): not in the per-step table.
    pub setup: Vec<StageTotal>,
    /// [`Pipeline::state_hash`] at the end: equal for equal runs (same pipeline, seed and thread count).
    pub state_hash: u64,
    /// Step attempts a stage sent back as too long and that were taken again, shorter.
    pub retries: u64,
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
    #[error("output folder {} already holds {count} file(s) this run would write ({}); pass --force to replace them (only those are removed)", .dir.display(), .first.display())]
    OutputExists { dir: PathBuf, first: PathBuf, count: usize },
    #[error("cannot create output folder {path}: {source}")]
    OutputDir { path: PathBuf, source: std::io::Error },
    #[error(transparent)]
    Log(#[from] LogError),
    #[error("{source}\n  the run log up to step {step} is in {log}", log = .log_path.display())]
    Run { source: RunError, step: u64, log_path: PathBuf },
    #[error("stage `{stage}` panicked at step {step}: {message} (a bug: please report it); the run log is complete in {}", .log_path.display())]
    Panic { stage: String, step: u64, message: String, log_path: PathBuf },
    #[error("stopped by {cause} at step {step} (t = {time_s:.4} s); the run log is complete in {}", .log_path.display())]
    Interrupted { step: u64, time_s: f64, cause: String, log_path: PathBuf },
    #[error("{source}; the run log is complete in {}", .log_path.display())]
    FrameFile { source: volcano_io::frame_files::FrameFileError, log_path: PathBuf },
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error("checkpoint {}: {message}", .path.display())]
    Restore { path: PathBuf, message: String },
    #[error("{message}; the run log is complete in {}", .log_path.display())]
    Sink { message: String, log_path: PathBuf },
    #[error("{file}: {message}")]
    Settings { file: String, message: String },
    /// The run stopped with `message` and its log could not be finished either (the disk full): it is readable up
    /// to its last complete chunk.
    #[error(
        "{message}\n  the run log could not be finished (a full disk?): it is read up to its last complete chunk, and `volcano recover {}` finishes it",
        .log_path.display()
    )]
    LogUnfinished { message: String, log_path: PathBuf },
}

impl RunFailure {
    /// The driver's failure for a stopped run loop, with the log's path in its message.
    fn stopped(e: RunStop, log_path: PathBuf) -> Self {
        match e {
            RunStop::Run { source, step } => RunFailure::Run { source, step, log_path },
            RunStop::Panic { stage, step, message } => RunFailure::Panic { stage, step, message, log_path },
            RunStop::Interrupted { step, time_s, cause } => RunFailure::Interrupted { step, time_s, cause, log_path },
            RunStop::Sink(s) => match s.source.downcast::<FrameFileError>() {
                Ok(f) => RunFailure::FrameFile { source: *f, log_path },
                Err(b) => match b.downcast::<CheckpointError>() {
                    Ok(c) => RunFailure::Checkpoint(*c),
                    Err(b) => match b.downcast::<LogError>() {
                        Ok(l) => RunFailure::Log(*l),
                        Err(b) => RunFailure::Sink { message: b.to_string(), log_path },
                    },
                },
            },
        }
    }
}

/// The pipeline with `settings` applied (`volcano run --set KEY=VALUE`, the keys of a sweep: `solver`, `dt`,
/// `scene.KEY`, `STAGE.KEY`), so one file serves every size or variant. The base file must load as it is (its
/// errors name its own lines); every setting must apply to it. The result is named `FILE [KEY=VALUE ...]`, and
/// its text (what the log and checkpoints keep) is the file with the settings in.
pub fn with_settings(input: &PipelineInput, settings: &[(String, toml::Value)]) -> Result<PipelineInput, RunFailure> {
    if settings.is_empty() {
        return Ok(input.clone());
    }
    let base = input.load()?;
    let (file, text) = (base.source.file, base.source.text);
    let c = volcano_io::sweep::combination(&text, settings)
        .map_err(|message| RunFailure::Settings { file: file.clone(), message })?;
    if let Some((k, v)) = settings.iter().find(|(k, _)| !c.settings.iter().any(|(a, _)| a == k)) {
        return Err(RunFailure::Settings {
            file,
            message: format!("--set {k}={}: no stage of this pipeline takes it", volcano_io::sweep::show(v)),
        });
    }
    Ok(PipelineInput::Text { name: format!("{file} [{}]", c.label), text: c.text })
}

/// Builds a pipeline from its input (for `check`, `graph` and tests), within the default memory budget.
pub fn build(input: &PipelineInput, threads: Option<usize>) -> Result<(Pipeline, PipelineSource), PipelineFileError> {
    build_within(input, threads, None)
}

/// [`build`] within a memory budget (`None`: [`default_memory_limit`]): refused, naming the largest block or
/// stage, before anything is allocated when the estimated peak exceeds it.
pub fn build_within(
    input: &PipelineInput,
    threads: Option<usize>,
    limit_bytes: Option<u64>,
) -> Result<(Pipeline, PipelineSource), PipelineFileError> {
    input.load()?.build_within(threads, limit_bytes.or_else(default_memory_limit))
}

/// The default memory budget: 80 % of the memory the machine has available now (`MemAvailable` of
/// /proc/meminfo), so a mistyped spacing is refused instead of taking the machine down; `None` where the
/// machine does not say.
pub fn default_memory_limit() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let kib: u64 = text
        .lines()
        .find_map(|l| l.strip_prefix("MemAvailable:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kib.saturating_mul(1024) / 10 * 8)
}

/// `--memory-limit`: bytes with an optional unit (`512M`, `8G`, `2.5GiB`, `1T`; powers of 1024), or `off`.
pub fn parse_memory_limit(text: &str) -> Result<u64, String> {
    let t = text.trim();
    if t.eq_ignore_ascii_case("off") || t.eq_ignore_ascii_case("none") {
        return Ok(u64::MAX);
    }
    let lower = t.to_ascii_lowercase();
    let digits = lower.trim_end_matches(|c: char| c.is_ascii_alphabetic());
    let scale = match lower[digits.len()..].trim_end_matches('b').trim_end_matches('i') {
        "" => 1.0,
        "k" => 1024.0,
        "m" => 1024.0f64.powi(2),
        "g" => 1024.0f64.powi(3),
        "t" => 1024.0f64.powi(4),
        _ => return Err(format!("--memory-limit {text}: expected bytes with an optional unit (512M, 8G) or `off`")),
    };
    match digits.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok((v * scale).min(u64::MAX as f64) as u64),
        _ => Err(format!("--memory-limit {text}: expected a positive size (512M, 8G) or `off`")),
    }
}

/// Runs a pipeline to its end time, writing `run.mcap`, the frame files and the checkpoints into the output folder.
pub fn run(input: &PipelineInput, opts: &RunOptions, interrupt: &Interrupt) -> Result<RunOutcome, RunFailure> {
    run_with(input, opts, interrupt, &mut [])
}

/// [`run`] that also reports to `extra` sinks (a progress bar, in-memory records), after the run's own.
pub fn run_with(
    input: &PipelineInput,
    opts: &RunOptions,
    interrupt: &Interrupt,
    extra: &mut [&mut dyn Sink],
) -> Result<RunOutcome, RunFailure> {
    let (pipeline, source) = build_within(input, opts.threads, opts.memory_limit_bytes)?;
    drive(pipeline, &source, opts, interrupt, None, extra)
}

/// Continues a run from a checkpoint written by `run` with `checkpoint_every_s`: rebuilds the pipeline from the
/// text saved in it, restores the particles, the stages' state and the clock, checks the state hash, and runs to
/// the end time, writing a new `run.mcap` into the output folder. With the same thread count (the checkpoint's,
/// unless `opts.threads` overrides it) the end state equals the uninterrupted run's bit for bit.
pub fn resume(checkpoint: &Path, opts: &RunOptions, interrupt: &Interrupt) -> Result<RunOutcome, RunFailure> {
    resume_with(checkpoint, &[], opts, interrupt, &mut [])
}

/// [`resume`] with `settings` applied to the checkpoint's pipeline (as [`with_settings`]: `volcano resume --set`,
/// e.g. another linear solver from a cooled state), reporting also to `extra` sinks. The particles and the
/// stages' state are restored as saved; with settings the continuation is no longer the uninterrupted run's.
pub fn resume_with(
    checkpoint: &Path,
    settings: &[(String, toml::Value)],
    opts: &RunOptions,
    interrupt: &Interrupt,
    extra: &mut [&mut dyn Sink],
) -> Result<RunOutcome, RunFailure> {
    let c = volcano_io::read_checkpoint(checkpoint)?;
    let input = PipelineInput::Text { name: c.meta.pipeline_file.clone(), text: c.meta.pipeline_text.clone() };
    let input = if settings.is_empty() { input } else { with_settings(&input, settings)? };
    let (mut pipeline, source) = build_within(&input, opts.threads.or(Some(c.meta.threads)), opts.memory_limit_bytes)?;
    let restore_err = |message: String| RunFailure::Restore { path: checkpoint.to_path_buf(), message };
    pipeline.restore(c.state, c.phases).map_err(|e| restore_err(e.to_string()))?;
    let hash = pipeline.state_hash();
    if hash != c.meta.state_hash {
        return Err(restore_err(format!(
            "the restored state hashes to {hash:#018x}, the checkpoint says {:#018x} (a corrupt file?)",
            c.meta.state_hash
        )));
    }
    let from = Resume {
        from: checkpoint.display().to_string(),
        frames_written: c.meta.frames_written,
        next_frame: c.meta.next_frame,
        at_interrupt: c.meta.at_interrupt,
    };
    drive(pipeline, &source, opts, interrupt, Some(from), extra)
}

/// `run` and `resume`: the output folder, the run's sinks (frame files, log, checkpoints, then `extra`) and the
/// core's run loop; every exit leaves a finished log.
fn drive(
    mut pipeline: Pipeline,
    source: &PipelineSource,
    opts: &RunOptions,
    interrupt: &Interrupt,
    resume: Option<Resume>,
    extra: &mut [&mut dyn Sink],
) -> Result<RunOutcome, RunFailure> {
    let log_path = opts.out_dir.join("run.mcap");
    // The files this run would write that are there already: refused, or with --force removed (only those).
    let frame_stages: Vec<&str> = pipeline
        .stages()
        .filter(|s| s.stage.cadence() == volcano_core::stage::Cadence::Frame)
        .map(|s| s.name.as_str())
        .collect();
    let existing = volcano_io::sinks::existing_outputs(&opts.out_dir, &frame_stages);
    if let Some(first) = existing.first()
        && !opts.force
    {
        return Err(RunFailure::OutputExists {
            dir: opts.out_dir.clone(),
            first: first.clone(),
            count: existing.len(),
        });
    }
    for f in &existing {
        std::fs::remove_file(f).map_err(|source| RunFailure::OutputDir { path: f.clone(), source })?;
    }
    std::fs::create_dir_all(&opts.out_dir)
        .map_err(|source| RunFailure::OutputDir { path: opts.out_dir.clone(), source })?;
    let meta = RunMeta {
        pipeline_file: source.file.clone(),
        pipeline_text: source.text.clone(),
        seed: pipeline.scene().seed,
        threads: pipeline.threads(),
        snapshots: opts.snapshots,
    };
    let mut log = LogSink::new(RunLog::create(&log_path, &meta)?, opts.snapshots);
    let mut files = FrameFilesSink::new(&opts.out_dir, pipeline.scene().output_every_s);
    let cadence =
        match (opts.checkpoint_every_wall_s.filter(|t| *t > 0.0), opts.checkpoint_every_s.filter(|t| *t > 0.0)) {
            (Some(w), _) => Some(CheckpointCadence::Wall(w)),
            (None, Some(t)) => Some(CheckpointCadence::Simulated(t)),
            (None, None) => None,
        };
    let mut checkpoints = (cadence.is_some() || opts.checkpoint_on_interrupt)
        .then(|| CheckpointSink::new(&opts.out_dir, cadence, opts.checkpoint_on_interrupt, source));
    let loop_opts = volcano_core::run::LoopOptions { check_finite: opts.check_finite, max_steps: opts.max_steps };
    let summary = {
        let mut sinks: Vec<&mut dyn Sink> = vec![&mut files, &mut log];
        if let Some(c) = checkpoints.as_mut() {
            sinks.push(c);
        }
        sinks.extend(extra.iter_mut().map(|s| &mut **s as &mut dyn Sink));
        volcano_core::run::run(&mut pipeline, &loop_opts, resume.as_ref(), interrupt, &mut sinks)
    }
    .map_err(|e| {
        let failure = RunFailure::stopped(e, log_path.clone());
        match volcano_io::run_log::log_cut_short(&log_path) {
            // The message must not say the log is complete when finishing it failed too.
            Ok(Some(_)) => {
                // With its causes (the OS error of a full disk), each once.
                let text = error_text(&failure);
                let message = text
                    .split_once("; the run log is complete in")
                    .or_else(|| text.split_once("\n  the run log up to step"))
                    .map_or(text.as_str(), |(head, _)| head)
                    .to_string();
                RunFailure::LogUnfinished { message, log_path: log_path.clone() }
            }
            _ => failure,
        }
    })?;
    Ok(RunOutcome {
        log_path,
        steps: summary.steps,
        time_s: summary.time_s,
        frames: summary.frames,
        wall_s: summary.wall_s,
        stages: summary.stages,
        frame_stages: summary.frame_stages,
        setup: summary.setup,
        state_hash: summary.state_hash,
        retries: summary.retries,
        checkpoints: checkpoints.map(|c| c.written).unwrap_or_default(),
        videos: files.videos,
        pipeline,
    })
}

/// An error with its causes, each cause only if its text is not already part of the message (our messages embed
/// their source, so a plain chain would repeat it): what the CLI prints.
pub fn error_text(e: &(dyn std::error::Error + 'static)) -> String {
    let mut text = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        let c_text = c.to_string();
        if !text.contains(&c_text) {
            text = format!("{text}\n  caused by: {c_text}");
        }
        cause = c.source();
    }
    text
}

/// The table of time per stage printed after a run: the step stages, then the frame stages (marked
/// `(frame)`: they run once per output frame), each with its total, its share of them all, and per step and per
/// output frame; `all` sums both, so the shares are of the run's whole stage time and `all`'s ms/frame is the
/// stage time an output frame costs. Without frames (a log's `inspect`) the frame columns are left out.
pub fn stage_table(stages: &[StageTotal], steps: u64, frame_stages: &[StageTotal], frames: u64) -> String {
    let total: f64 = stages.iter().chain(frame_stages).map(|s| s.total_s).sum();
    let label = |s: &StageTotal, frame: bool| if frame { format!("{} (frame)", s.name) } else { s.name.clone() };
    let rows: Vec<(String, f64)> = stages
        .iter()
        .map(|s| (label(s, false), s.total_s))
        .chain(frame_stages.iter().map(|s| (label(s, true), s.total_s)))
        .chain([("all".to_string(), total)])
        .collect();
    let width = rows.iter().map(|r| r.0.len()).max().unwrap_or(5).max(5);
    let per = |t: f64, n: u64| if n > 0 { 1000.0 * t / n as f64 } else { 0.0 };
    let mut out = format!("{:<width$}  {:>10}  {:>7}  {:>12}", "stage", "total s", "share", "ms/step");
    out += &if frames > 0 { format!("  {:>12}\n", "ms/frame") } else { "\n".to_string() };
    for (name, t) in &rows {
        let share = if total > 0.0 { 100.0 * t / total } else { 0.0 };
        out += &format!("{name:<width$}  {t:>10.4}  {share:>6.1}%  {:>12.4}", per(*t, steps));
        out += &if frames > 0 { format!("  {:>12.2}\n", per(*t, frames)) } else { "\n".to_string() };
    }
    out
}

/// The one-off setup after a run's table (only the stages whose `prepare` took at least a millisecond).
pub fn setup_table(setup: &[StageTotal]) -> String {
    let total: f64 = setup.iter().map(|s| s.total_s).sum();
    let shown: Vec<String> =
        setup.iter().filter(|s| s.total_s >= 1e-3).map(|s| format!("{} {:.3} s", s.name, s.total_s)).collect();
    let detail = if shown.is_empty() { String::new() } else { format!(" ({})", shown.join(", ")) };
    format!("setup before the first step: {total:.3} s{detail}\n")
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
    out += &format!("{}\n", p.memory_estimate().summary());
    out += &format!("{} stages in order:\n", names.len());
    for (k, &i) in sched.order.iter().enumerate() {
        let sub = p.subcycled(i).map_or(String::new(), |ph| format!(", in {ph} substeps"));
        out += &format!("{:>3}. {} (type {}, wave {}{sub})\n", k + 1, names[i], types[i], sched.waves[i]);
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

/// `volcano graph`: the stage graph in Graphviz DOT; a node is labelled with its stage's name, and its type in
/// parentheses where the two differ (`smoke_motion (symplectic_euler)`).
pub fn dot(p: &Pipeline) -> String {
    let mut out = String::from("digraph pipeline {\n  rankdir=LR;\n  node [shape=box, fontname=\"Helvetica\"];\n");
    for (i, s) in p.stages().enumerate() {
        let label =
            if s.name == s.type_name() { s.name.to_string() } else { format!("{}\\n({})", s.name, s.type_name()) };
        out += &format!("  s{i} [label=\"{label}\"];\n");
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
            let default = p.default.text().map_or("required".to_string(), |d| format!("default {d}"));
            out += &format!("    {}{unit}: {} ({default})\n", p.name, p.doc);
        }
        if let Some(s) = volcano_core::pipeline::example_stage(info) {
            let acc: Vec<String> =
                s.accesses().iter().map(|a| format!("{} {}", a.mode.name(), a.target.label())).collect();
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
    if let Some(why) = &r.cut_short {
        out += &format!("warning: this log is not finished: {why}\n");
    }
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
    out += &stage_table(&totals, r.steps, &[], 0);
    out += &reported_table(&r.stages);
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

/// What the stages reported over a log's steps (solver iterations, counters): mean, least and greatest per
/// step over the steps that reported each; nothing when no stage reported anything.
fn reported_table(stages: &[volcano_io::run_log::StageTime]) -> String {
    // Per stage its iterations first, then its counters by name.
    let rows: Vec<_> = stages
        .iter()
        .flat_map(|s| {
            let first = s.reported.get_key_value("iterations");
            first
                .into_iter()
                .chain(s.reported.iter().filter(|(c, _)| *c != "iterations"))
                .map(move |(c, t)| (&s.name, c, t))
        })
        .collect();
    if rows.is_empty() {
        return String::new();
    }
    let mut out =
        format!("{:<20} {:<32} {:>12} {:>12} {:>12} {:>7}\n", "stage", "reported", "mean", "min", "max", "steps");
    for (stage, name, t) in rows {
        out += &format!(
            "{:<20} {:<32} {:>12} {:>12} {:>12} {:>7}\n",
            stage,
            name,
            number(t.mean()),
            number(t.min),
            number(t.max),
            t.steps
        );
    }
    out
}

/// A reported number with five significant digits: fixed point in its usual range (trailing zeros dropped),
/// else scientific.
fn number(v: f64) -> String {
    let a = v.abs();
    if !(1e-4..1e9).contains(&a) {
        return if v == 0.0 { "0".into() } else { format!("{v:.4e}") };
    }
    let decimals = (4 - a.log10().floor() as i32).max(0) as usize;
    let s = format!("{v:.decimals$}");
    if s.contains('.') { s.trim_end_matches('0').trim_end_matches('.').to_string() } else { s }
}

/// The README's stage table in Markdown, generated from the registered [`volcano_core::StageInfo`]s: type,
/// what it computes (the summary, with its equations) and its parameters with units. The
/// README holds it between `<!-- stages:begin -->` and `<!-- stages:end -->`; a test fails when it is stale.
pub fn stage_table_markdown() -> String {
    link_stages();
    let mut out = String::from("| type | what it does | parameters |\n| --- | --- | --- |\n");
    for info in volcano_core::stage::stage_infos() {
        let params: Vec<String> = info
            .params
            .iter()
            .map(|p| match p.unit {
                "" | "1" => format!("`{}`", p.name),
                u => format!("`{}` [{u}]", p.name),
            })
            .collect();
        out += &format!("| `{}` | {} | {} |\n", info.type_name, info.summary.replace('|', "\\|"), params.join(", "));
    }
    out
}

/// Names of every registered stage type, sorted.
pub fn stage_type_names() -> Vec<&'static str> {
    link_stages();
    volcano_core::stage::stage_infos().iter().map(|i| i.type_name).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Reported numbers keep five significant digits in the table's columns, whatever their size.
    #[test]
    fn reported_numbers_keep_five_significant_digits() {
        let cases = [
            (0.0, "0"),
            (3.0, "3"),
            (4.5, "4.5"),
            (0.0147384, "0.014738"),
            (43_123_456.0, "43123456"),
            (-2.5, "-2.5"),
            (1.2583e-6, "1.2583e-6"),
            (2.0e10, "2.0000e10"),
        ];
        for (v, text) in cases {
            assert_eq!(number(v), text, "{v}");
        }
    }

    /// The table names stage and counter with mean, least, greatest and steps, a stage's iterations before its
    /// counters, and is empty when nothing was reported.
    #[test]
    fn reported_table_lists_each_stage_counter() {
        use volcano_io::run_log::{StageTime, Tally};
        let t = Tally { sum: 9.0, min: 3.0, max: 6.0, steps: 2 };
        let one = Tally { sum: 0.5, min: 0.5, max: 0.5, steps: 1 };
        let reported = [("diverged".to_string(), one), ("iterations".to_string(), t)].into_iter().collect();
        let s = StageTime { name: "pcisph".into(), total_s: 1.0, steps: 2, reported };
        let text = reported_table(std::slice::from_ref(&s));
        let rows: Vec<Vec<&str>> = text.lines().skip(1).map(|l| l.split_whitespace().collect()).collect();
        assert_eq!(
            rows,
            [["pcisph", "iterations", "4.5", "3", "6", "2"], ["pcisph", "diverged", "0.5", "0.5", "0.5", "1"]]
        );
        assert_eq!(reported_table(&[StageTime { reported: Default::default(), ..s }]), "");
    }
}
