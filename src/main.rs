//! `volcano`: run, resume, sweep, check, graph and inspect pipelines.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicI32, Ordering};

use anyhow::Context;
use clap::{Parser, Subcommand};
use volcano_core::run::{Event, EventKind, Frame, Interrupt, Sink, SinkError};
use volcano_core::{Pipeline, StepRecord};
use volcano_io::sinks::CheckpointCadence;
use volcano_run::{PipelineInput, RunFailure, RunOptions};

#[derive(Parser)]
#[command(name = "volcano", version, about = "Particle-based volcano animation: SPH lava, mountain and smoke")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// Options shared by `run` and `resume`.
#[derive(clap::Args)]
struct RunArgs {
    /// Output folder (run: default out/<file stem>; resume: default <run folder>/resume-<checkpoint name>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Worker threads (default: the scene's `threads`, 0 = all cores; resume: the checkpoint's).
    #[arg(long)]
    threads: Option<usize>,
    /// Overwrite an existing run in the output folder.
    #[arg(long)]
    force: bool,
    /// Scan every column a stage wrote for NaN/inf and stop naming the stage.
    #[arg(long)]
    check_finite: bool,
    /// Stop after this many steps.
    #[arg(long)]
    max_steps: Option<u64>,
    /// Write a checkpoint into <out>/checkpoints: a plain number is simulated seconds (at the first output frame
    /// at or after every multiple of it: 0.5), a number with a unit is wall-clock time (at the first output frame
    /// after every interval: 90s, 30min, 2h).
    #[arg(long, value_name = "T")]
    checkpoint_every: Option<String>,
    /// Particle snapshots in the log every N output frames (0: none; statistics and Table 2 rows stay every
    /// frame).
    #[arg(long, value_name = "N", default_value_t = 1)]
    snapshot_every: u64,
    /// Log every K-th particle of each phase in the snapshots.
    #[arg(long, value_name = "K", default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    snapshot_stride: u64,
    /// On SIGTERM, SIGINT or SIGHUP also write a checkpoint of the last state into <out>/checkpoints before
    /// stopping (what a batch job needs before its time limit); `volcano resume` continues from it.
    #[arg(long)]
    checkpoint_on_term: bool,
    /// Refuse the run before it allocates when its estimated peak memory exceeds this (512M, 8G, off; default:
    /// 80 % of the memory available now).
    #[arg(long, value_name = "SIZE", value_parser = volcano_run::parse_memory_limit)]
    memory_limit: Option<u64>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
    /// Serve the run to Foxglove while it runs (its WebSocket server: open connection, Foxglove WebSocket). Off
    /// by default; loopback (127.0.0.1:8765) unless another address is given (0.0.0.0:8765 serves every host
    /// that can reach this one). The address goes after `=` (`--live=0.0.0.0:9000`), so `--live FILE` still
    /// reads FILE as the pipeline.
    #[arg(
        long,
        value_name = "HOST:PORT",
        num_args = 0..=1,
        require_equals = true,
        default_missing_value = "127.0.0.1:8765"
    )]
    live: Option<String>,
}

/// `volcano sweep --slurm` and the commands for a submitted sweep.
#[derive(clap::Args)]
struct SlurmArgs {
    /// Submit the sweep as one Slurm job array (sbatch), one task per combination without a result yet.
    #[arg(long, conflicts_with_all = ["collect", "status", "task"])]
    slurm: bool,
    /// Slurm partition of the tasks.
    #[arg(long, requires = "slurm")]
    partition: Option<String>,
    /// Time limit of each task (sbatch --time: 30, 1:00:00, 1-12); a task stopped at it writes a checkpoint.
    #[arg(long, requires = "slurm")]
    time: Option<String>,
    /// Cores per task (default: --threads, else 1); the runs use as many threads unless --threads is given.
    #[arg(long, requires = "slurm")]
    cpus_per_task: Option<u32>,
    /// Memory per task (sbatch --mem: 4G).
    #[arg(long, requires = "slurm")]
    mem: Option<String>,
    /// At most this many tasks at once (--array=...%K).
    #[arg(long, value_name = "K", requires = "slurm")]
    max_running: Option<u32>,
    /// Another sbatch option, on its own #SBATCH line (repeatable: --sbatch-arg=--account=x).
    #[arg(long, value_name = "OPTION", allow_hyphen_values = true, requires = "slurm")]
    sbatch_arg: Vec<String>,
    /// Print the batch script; write and submit nothing.
    #[arg(long, requires = "slurm")]
    dry_run: bool,
    /// Build results.csv, stability.csv and the charts from the task folders of a submitted sweep.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["status", "task"])]
    collect: Option<PathBuf>,
    /// Show each task of a submitted sweep: pending, running, done, failed (folders, squeue and sacct).
    #[arg(long, value_name = "DIR", conflicts_with = "task")]
    status: Option<PathBuf>,
    /// Run task I of the sweep submitted into --out (what the job array's script runs).
    #[arg(long, value_name = "I", requires = "out")]
    task: Option<usize>,
}

impl RunArgs {
    /// The live view's server (`--live`), started and announced before the run.
    fn live_sink(&self) -> anyhow::Result<Option<volcano_io::live::LiveSink>> {
        let Some(address) = &self.live else {
            return Ok(None);
        };
        let (host, port) = volcano_io::live::parse_address(address).map_err(anyhow::Error::msg)?;
        let sink = volcano_io::live::LiveSink::start(&host, port, self.snapshot_stride as usize)?;
        let shown = if host.contains(':') { format!("[{host}]") } else { host.clone() };
        eprintln!("live: ws://{shown}:{} (Foxglove: open connection, Foxglove WebSocket)", sink.port());
        if !volcano_io::live::is_loopback(&host) {
            eprintln!("warning: the live view is served to every host that can reach {shown}:{}", sink.port());
        }
        Ok(Some(sink))
    }

    fn options(&self, default_out: PathBuf) -> anyhow::Result<RunOptions> {
        let cadence = match &self.checkpoint_every {
            Some(t) => Some(CheckpointCadence::parse(t).map_err(anyhow::Error::msg)?),
            None => None,
        };
        let (checkpoint_every_s, checkpoint_every_wall_s) = match cadence {
            Some(CheckpointCadence::Simulated(t)) => (Some(t), None),
            Some(CheckpointCadence::Wall(t)) => (None, Some(t)),
            None => (None, None),
        };
        Ok(RunOptions {
            out_dir: self.out.clone().unwrap_or(default_out),
            threads: self.threads,
            force: self.force,
            check_finite: self.check_finite,
            max_steps: self.max_steps,
            checkpoint_every_s,
            checkpoint_every_wall_s,
            snapshots: volcano_io::run_log::Snapshots {
                every_frames: self.snapshot_every,
                stride: usize::try_from(self.snapshot_stride).unwrap_or(usize::MAX),
            },
            checkpoint_on_interrupt: self.checkpoint_on_term,
            memory_limit_bytes: self.memory_limit,
        })
    }
}

#[derive(Subcommand)]
enum Command {
    /// Run a pipeline (the embedded default when no file is given) and write run.mcap to the output folder.
    Run {
        file: Option<PathBuf>,
        /// Override a key of the pipeline: `solver=dfsph`, `dt=1e-3`, `scene.spacing_m=0.02`, `STAGE.KEY=VALUE`
        /// (the keys of `sweep`; repeatable). The log and checkpoints keep the resulting pipeline.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        #[command(flatten)]
        args: RunArgs,
    },
    /// Continue a run from a checkpoint written with --checkpoint-every (bit for bit with the same threads).
    Resume {
        checkpoint: PathBuf,
        /// Override a key of the checkpoint's pipeline (as `run --set`; the state is restored as saved, and the
        /// run then differs from the uninterrupted one)
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        #[command(flatten)]
        args: RunArgs,
    },
    /// Run every combination of a sweep ([sweep] table in the file and/or --set), judge each stable or unstable,
    /// and write results.csv, stability.csv and speed-accuracy and stability charts (PNG, SVG); with --slurm as one
    /// Slurm job array (then --collect DIR and --status DIR).
    Sweep {
        /// The pipeline file with its [sweep] table (not with --collect, --status or --task).
        #[arg(required_unless_present_any = ["collect", "status", "task"])]
        file: Option<PathBuf>,
        /// KEY=V1,V2,... with KEY one of solver, dt, scene.KEY, STAGE.KEY (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUES")]
        sets: Vec<String>,
        /// Output folder (default out/<file stem>-sweep).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Worker threads of every run (default: the scene's).
        #[arg(long)]
        threads: Option<usize>,
        /// Overwrite an existing sweep in the output folder (with --slurm: plan and submit every task again).
        #[arg(long)]
        force: bool,
        #[command(flatten)]
        slurm: SlurmArgs,
    },
    /// Validate a pipeline and print its particles, the estimated peak memory of a run and its stages in order
    /// with their dependencies.
    Check {
        file: PathBuf,
        /// Override a key of the pipeline, as `run --set` does (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// The memory budget, as `run --memory-limit` (default: 80 % of the memory available now).
        #[arg(long, value_name = "SIZE", value_parser = volcano_run::parse_memory_limit)]
        memory_limit: Option<u64>,
    },
    /// Print the stage graph in Graphviz DOT.
    Graph { file: PathBuf },
    /// List every stage type with its parameters, defaults and units.
    Stages {
        /// Only the type names, one per line.
        #[arg(long)]
        names: bool,
        /// The README's stage table (Markdown).
        #[arg(long)]
        markdown: bool,
    },
    /// Print a run log's channels, message counts, per-stage time table and each stage's iterations and
    /// counters (mean, least and greatest a step); a log cut short by a kill or a full disk is read from its
    /// complete chunks.
    Inspect { log: PathBuf },
    /// Rewrite a run log that was cut short (killed, a full disk: no summary) as a finished one with everything
    /// of its complete chunks and a last event saying so; a finished log is left as it is.
    Recover { log: PathBuf },
    /// Write a run log's particles as PLY (binary), legacy VTK or VTK XML (`vtp`, with a `.pvd` time series per
    /// phase for ParaView) files, one per phase and frame: one frame (`--frame N`), a range (`--frames A..B`) or
    /// every frame with a snapshot (`--all`), in one pass over the log.
    Export {
        log: PathBuf,
        /// One output frame, from 0 (t = 0).
        #[arg(long, conflicts_with_all = ["frames", "all"], required_unless_present_any = ["frames", "all"])]
        frame: Option<usize>,
        /// Output frames A to B, both included (`A..B`, `A..` to the end).
        #[arg(long, conflicts_with = "all")]
        frames: Option<String>,
        /// Every frame that has a particle snapshot.
        #[arg(long)]
        all: bool,
        /// ply, vtk or vtp.
        #[arg(long, default_value = "ply")]
        format: String,
        /// The up axis of the files: y (the scene's own) or z (Blender, Houdini, Foxglove: positions and
        /// vectors turned 90 degrees about x); default: the run's `scene.output_up`.
        #[arg(long)]
        up: Option<String>,
        /// Output folder (default: the log's folder).
        #[arg(long)]
        out: Option<PathBuf>,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Reconstruct the surface of a particle file (PLY) with marching cubes, splashsurf's parameters and
    /// defaults, carrying eq 12 temperatures when the file has a `temperature` property (and the solid share
    /// with a `state` property); writes a PLY mesh and prints timings and the mesh's edge topology.
    Surface {
        /// Particles as PLY (x, y, z and optional scalars), e.g. from `volcano export`.
        input: PathBuf,
        /// Output mesh (PLY).
        #[arg(long)]
        out: PathBuf,
        /// Particle radius, m.
        #[arg(long)]
        particle_radius: f32,
        /// Smoothing length in radii (kernel support = 2x).
        #[arg(long, default_value_t = 2.0)]
        smoothing_length: f32,
        /// Marching-cubes cell size in radii.
        #[arg(long, default_value_t = 0.5)]
        cube_size: f32,
        /// Iso value of the particle volume fraction.
        #[arg(long, default_value_t = 0.6)]
        iso: f32,
        /// Worker threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        /// Also check the mesh's edge topology (closed, manifold, oriented) after the timing.
        #[arg(long)]
        check: bool,
    },
    /// Chart frame statistics of finished runs side by side over time (PNG, SVG) and write them as CSV.
    Compare {
        /// Run logs (run.mcap) to compare.
        #[arg(required = true)]
        logs: Vec<PathBuf>,
        /// A frame statistic: front_m, mean_speed_m_s, lava_states.solid, extra.front_x_m ... (repeatable).
        #[arg(long = "stat", required = true)]
        stats: Vec<String>,
        /// Output path without extension: writes STEM.png, STEM.svg and STEM.csv.
        #[arg(long)]
        out: PathBuf,
        /// Chart title.
        #[arg(long, default_value = "run comparison")]
        title: String,
        /// The runs' names on the chart and in the CSV, one per log in their order (repeatable; default: each
        /// pipeline file's name, with its folder where two runs share one).
        #[arg(long = "label")]
        labels: Vec<String>,
    },
}

/// One malloc arena for the whole process (glibc's `M_ARENA_MAX`), unless the user chose their own through
/// `MALLOC_ARENA_MAX` or `GLIBC_TUNABLES`. glibc gives threads arenas of their own (up to 8 a core), and memory
/// a stage frees in one arena is not reused by the next stage's allocations in another, so the peak resident
/// memory grew past the heap the memory estimate counts. Measured on the 2-vCPU VM (2 threads, 10 steps of
/// `lava_block_scale.toml`, interleaved, the same state hashes): at 1 cm (108k lava) peak RSS 222-225 MB with
/// the default arenas, 180-181 MB with two, 158 MB with one (the estimate: 161 MB); at 4.4 mm (1.26M lava)
/// 1.40-1.55 GB and 847-887 ms a step with the default or two arenas, 1.31-1.32 GB and 759-797 ms a step with
/// one, from half the page faults (0.77-0.79M against 1.39-1.48M). The stages allocate per pass and per chunk,
/// never per particle, so the one arena's lock is rarely taken (not measured past 2 threads; `MALLOC_ARENA_MAX=16`
/// restores the default); the small allocations keep glibc's per-thread cache.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
#[allow(unsafe_code)]
fn one_malloc_arena() {
    let chosen = std::env::var_os("MALLOC_ARENA_MAX").is_some()
        || std::env::var("GLIBC_TUNABLES").is_ok_and(|t| t.contains("arena_max"));
    if !chosen {
        // SAFETY: mallopt only sets a parameter of glibc's allocator; it is called before any other thread
        // exists, and a refusal (return 0) leaves the default, which is only slower.
        unsafe {
            libc::mallopt(libc::M_ARENA_MAX, 1);
        }
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn one_malloc_arena() {}

fn main() -> ExitCode {
    one_malloc_arena();
    match real_main() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", volcano_run::error_text(e.as_ref()));
            ExitCode::FAILURE
        }
    }
}

/// The pipeline with `--set KEY=VALUE` overrides applied.
fn settings_applied(input: &PipelineInput, sets: &[String]) -> anyhow::Result<PipelineInput> {
    Ok(volcano_run::with_settings(input, &parsed_settings(sets)?)?)
}

/// The run's extra sinks: the progress bar and, with `--live`, the live view.
fn sinks<'a>(
    progress: &'a mut Progress,
    live: &'a mut Option<volcano_io::live::LiveSink>,
) -> Vec<&'a mut dyn volcano_core::run::Sink> {
    let mut v: Vec<&'a mut dyn volcano_core::run::Sink> = vec![progress];
    if let Some(l) = live.as_mut() {
        v.push(l);
    }
    v
}

/// `volcano sweep`: the local sweep, or with --slurm, --task, --collect and --status the job array's parts.
fn sweep_command(
    file: Option<PathBuf>,
    sets: &[String],
    out: Option<PathBuf>,
    threads: Option<usize>,
    force: bool,
    slurm: SlurmArgs,
) -> anyhow::Result<ExitCode> {
    use volcano_run::slurm;
    if let Some(dir) = &slurm.collect {
        let c = slurm::collect(dir)?;
        print!("{}", volcano_run::sweep::results_table(&c.outcome));
        println!("results: {}", c.outcome.results_csv.display());
        if let Some(p) = &c.outcome.stability_csv {
            println!("stability: {}", p.display());
        }
        for p in &c.outcome.charts {
            println!("chart: {}", p.display());
        }
        let failed: Vec<_> = c.outcome.runs.iter().filter(|r| r.status == volcano_run::sweep::Status::Failed).collect();
        for r in &failed {
            eprintln!("failed: `{}`: {}", r.combination.label, r.reason.lines().next().unwrap_or(""));
        }
        if c.missing.is_empty() {
            return Ok(ExitCode::SUCCESS);
        }
        for (i, label) in &c.missing {
            eprintln!("missing: task {i} `{label}` has no result yet (volcano sweep --status {})", dir.display());
        }
        eprintln!(
            "{} of {} tasks have no result: the files above hold the others",
            c.missing.len(),
            c.missing.len() + c.outcome.runs.len()
        );
        return Ok(ExitCode::from(3));
    }
    if let Some(dir) = &slurm.status {
        let tasks = slurm::status(dir)?;
        println!("{:>5}  {:<12} {:<44} {:<12} folder", "task", "state", "configuration", "scheduler");
        for t in &tasks {
            println!(
                "{:>5}  {:<12} {:<44} {:<12} {}",
                t.index,
                t.summary(),
                t.label,
                t.scheduler_state.as_deref().unwrap_or("-"),
                t.folder_state
            );
        }
        let done = tasks.iter().filter(|t| t.summary() == "done").count();
        println!("{done} of {} done", tasks.len());
        return Ok(ExitCode::SUCCESS);
    }
    if let Some(index) = slurm.task {
        let dir = out.expect("clap requires --out with --task");
        let signals = Signals::watch()?;
        return match slurm::run_task(&dir, index, threads, &signals.interrupt)? {
            slurm::TaskEnd::Done { run, already, resumed_from } => {
                let how = if already { "already done" } else { "done" };
                println!(
                    "task {index} `{}`: {how}: {} ({} steps)",
                    run.combination.label,
                    run.status.name(),
                    run.steps
                );
                for c in &resumed_from {
                    println!("resumed from {}", c.display());
                }
                Ok(ExitCode::SUCCESS)
            }
            slurm::TaskEnd::Interrupted { label, step, checkpoint } => {
                match checkpoint {
                    Some(c) => eprintln!(
                        "task {index} `{label}`: stopped at step {step}; checkpoint {} (a requeued task resumes from it)",
                        c.display()
                    ),
                    None => eprintln!("task {index} `{label}`: stopped at step {step} without a checkpoint"),
                }
                Ok(signals.exit_code())
            }
        };
    }
    let file = file.expect("clap requires FILE without --collect, --status or --task");
    let sets = sets
        .iter()
        .map(|a| volcano_io::sweep::parse_set(a).map_err(anyhow::Error::msg))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let input = PipelineInput::File(file);
    let out_dir = out.unwrap_or_else(|| PathBuf::from("out").join(format!("{}-sweep", input.stem())));
    let opts = volcano_run::sweep::SweepOptions { out_dir, threads, force, sets };
    if slurm.slurm {
        let s = slurm::SlurmOptions {
            partition: slurm.partition,
            time: slurm.time,
            cpus_per_task: slurm.cpus_per_task,
            mem: slurm.mem,
            max_running: slurm.max_running,
            sbatch_args: slurm.sbatch_arg,
            dry_run: slurm.dry_run,
            exe: std::env::current_exe().context("the path of this volcano executable")?,
        };
        let sub = slurm::submit(&input, &opts, &s)?;
        for n in &sub.notes {
            eprintln!("note: {n}");
        }
        if sub.tasks.is_empty() {
            println!("all {} tasks are done: volcano sweep --collect {}", sub.done, opts.out_dir.display());
            return Ok(ExitCode::SUCCESS);
        }
        if s.dry_run {
            print!("{}", sub.script);
            return Ok(ExitCode::SUCCESS);
        }
        println!(
            "submitted job {} ({} task{}, {} already done); script {}",
            sub.job_id.as_deref().unwrap_or("?"),
            sub.tasks.len(),
            if sub.tasks.len() == 1 { "" } else { "s" },
            sub.done,
            sub.script_path.as_ref().map_or(String::new(), |p| p.display().to_string())
        );
        println!("then: volcano sweep --status {0}; volcano sweep --collect {0}", opts.out_dir.display());
        return Ok(ExitCode::SUCCESS);
    }
    let signals = Signals::watch()?;
    let o = volcano_run::sweep::sweep(&input, &opts, &signals.interrupt, &mut |r, i, n| {
        eprintln!(
            "[{i}/{n}] {}: {} ({} steps, {:.2} s wall){}",
            r.combination.label,
            r.status.name(),
            r.steps,
            r.wall_s,
            if r.reason.is_empty() { String::new() } else { format!(": {}", r.reason.lines().next().unwrap_or("")) }
        );
    });
    let o = match o {
        Err(e @ volcano_run::sweep::SweepFailure::Interrupted { .. }) => {
            eprintln!("{e}");
            return Ok(signals.exit_code());
        }
        other => other?,
    };
    print!("{}", volcano_run::sweep::results_table(&o));
    println!("results: {}", o.results_csv.display());
    if let Some(p) = &o.stability_csv {
        println!("stability: {}", p.display());
    }
    for c in &o.charts {
        println!("chart: {}", c.display());
    }
    Ok(ExitCode::SUCCESS)
}

/// `--set KEY=VALUE` arguments as keys and TOML values.
fn parsed_settings(sets: &[String]) -> anyhow::Result<Vec<(String, toml::Value)>> {
    sets.iter().map(|a| volcano_io::sweep::parse_setting(a).map_err(anyhow::Error::msg)).collect()
}

fn real_main() -> anyhow::Result<ExitCode> {
    let cli = Cli::parse();
    match cli.command {
        Command::Run { file, sets, args } => {
            let input = file.map_or_else(PipelineInput::default_pipeline, PipelineInput::File);
            let opts = args.options(volcano_run::default_out_dir(&input))?;
            let input = settings_applied(&input, &sets)?;
            let mut live = args.live_sink()?;
            let signals = Signals::watch()?;
            let mut progress = Progress::new(!args.quiet);
            let mut extra = sinks(&mut progress, &mut live);
            report(volcano_run::run_with(&input, &opts, &signals.interrupt, &mut extra), &signals)
        }
        Command::Resume { checkpoint, sets, args } => {
            let opts = args.options(volcano_run::default_resume_dir(&checkpoint))?;
            let settings = parsed_settings(&sets)?;
            let mut live = args.live_sink()?;
            let signals = Signals::watch()?;
            let mut progress = Progress::new(!args.quiet);
            let mut extra = sinks(&mut progress, &mut live);
            report(volcano_run::resume_with(&checkpoint, &settings, &opts, &signals.interrupt, &mut extra), &signals)
        }
        Command::Sweep { file, sets, out, threads, force, slurm } => {
            sweep_command(file, &sets, out, threads, force, slurm)
        }
        Command::Check { file, sets, memory_limit } => {
            let input = settings_applied(&PipelineInput::File(file.clone()), &sets)?;
            let (p, _) = volcano_run::build_within(&input, None, memory_limit)?;
            println!("{}: ok", file.display());
            print!("{}", volcano_run::describe(&p));
            Ok(ExitCode::SUCCESS)
        }
        Command::Graph { file } => {
            let (p, _) = volcano_run::build(&PipelineInput::File(file), None)?;
            print!("{}", volcano_run::dot(&p));
            Ok(ExitCode::SUCCESS)
        }
        Command::Stages { names, markdown } => {
            volcano_run::link_stages();
            if markdown {
                print!("{}", volcano_run::stage_table_markdown());
            } else if names {
                for i in volcano_core_infos() {
                    println!("{i}");
                }
            } else {
                print!("{}", volcano_run::stage_catalogue());
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Export { log, frame, frames, all, format, up, out, quiet } => {
            use volcano_io::export::{Format, Frames, Up};
            let format = Format::parse(&format).with_context(|| format!("--format {format}: use ply, vtk or vtp"))?;
            let up = match up {
                Some(up) => Up::parse(&up).with_context(|| format!("--up {up}: use y or z"))?,
                None => volcano_io::export::logged_up(&log)?,
            };
            let frames = match (frame, frames, all) {
                (Some(f), _, _) => Frames::One(f),
                (_, Some(r), _) => parse_frame_range(&r)?,
                _ => Frames::All,
            };
            warn_if_cut_short(&log);
            let dir = out.unwrap_or_else(|| log.parent().map_or_else(|| PathBuf::from("."), Path::to_path_buf));
            let bar = (!quiet && !matches!(frames, Frames::One(_)))
                .then(|| progress_bar(0, "{elapsed_precise} [{bar:30}] {pos}/{len} frames ETA {eta}"));
            let progress = |done: usize, total: usize| {
                if let Some(b) = &bar {
                    b.set_length(total as u64);
                    b.set_position(done as u64);
                }
            };
            let done = volcano_io::export::export(&log, frames, format, up, &dir, &progress)?;
            if let Some(b) = &bar {
                b.finish_and_clear();
            }
            for p in done.files.iter().chain(&done.collections) {
                println!("{}", p.display());
            }
            if !matches!(frames, Frames::One(_)) {
                eprintln!(
                    "{} frames, {} files{}",
                    done.frames,
                    done.files.len(),
                    if done.collections.is_empty() {
                        String::new()
                    } else {
                        format!(", {} collections", done.collections.len())
                    }
                );
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Surface { input, out, particle_radius, smoothing_length, cube_size, iso, threads, check } => {
            let params = volcano_stages::surface::marching_cubes::SurfaceParams {
                particle_radius_m: particle_radius,
                smoothing_length_radii: smoothing_length,
                cube_size_radii: cube_size,
                iso_threshold: iso,
            };
            let r = volcano_run::surface::surface_file(&input, &out, &params, threads, check)?;
            println!("{r}");
            Ok(ExitCode::SUCCESS)
        }
        Command::Compare { logs, stats, out, title, labels } => {
            logs.iter().for_each(|l| warn_if_cut_short(l));
            for p in volcano_run::compare::compare(&logs, &labels, &stats, &out, &title)? {
                println!("{}", p.display());
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Recover { log } => {
            match volcano_io::run_log::recover(&log)? {
                volcano_io::run_log::Recovery::AlreadyFinished => {
                    println!("{}: finished; nothing to do", log.display())
                }
                volcano_io::run_log::Recovery::Rewritten { messages, last_step } => println!(
                    "{}: rewritten with a summary: {messages} messages{}",
                    log.display(),
                    last_step.map_or(String::new(), |k| format!(", up to step {k}"))
                ),
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Inspect { log } => {
            let r = volcano_io::run_log::inspect(&log).with_context(|| format!("reading {}", log.display()))?;
            print!("{}", volcano_run::inspection_text(&r));
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// A progress bar of `len` steps drawn by `template` (the default bar if the template does not parse).
fn progress_bar(len: u64, template: &str) -> indicatif::ProgressBar {
    let style = indicatif::ProgressStyle::with_template(template)
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> ");
    let b = indicatif::ProgressBar::new(len);
    b.set_style(style);
    b
}

/// `A..B` (both included) or `A..` (to the last frame) as frames to export.
fn parse_frame_range(text: &str) -> anyhow::Result<volcano_io::export::Frames> {
    let bad = || anyhow::anyhow!("--frames {text}: expected A..B or A.. (output frames, from 0)");
    let (a, b) = text.split_once("..").ok_or_else(bad)?;
    let a: usize = a.trim().parse().map_err(|_| bad())?;
    let b: usize = if b.trim().is_empty() { usize::MAX } else { b.trim().parse().map_err(|_| bad())? };
    anyhow::ensure!(a <= b, "--frames {text}: the first frame {a} is after the last {b}");
    Ok(volcano_io::export::Frames::Range(a, b))
}

/// The run's progress on the terminal: a bar with the simulated time and steps per second, the paper's Table 2
/// row per output frame (scenes with frame stages), and warnings on stderr.
struct Progress {
    enabled: bool,
    bar: Option<indicatif::ProgressBar>,
    steps: u64,
    start: std::time::Instant,
    printed_header: bool,
}

impl Progress {
    fn new(enabled: bool) -> Self {
        Progress { enabled, bar: None, steps: 0, start: std::time::Instant::now(), printed_header: false }
    }
}

impl Sink for Progress {
    fn on_start(&mut self, p: &Pipeline) -> Result<(), SinkError> {
        println!("{}", p.memory_estimate().summary());
        if !self.enabled {
            return Ok(());
        }
        let len = (p.scene().end_time_s * 1000.0).ceil() as u64;
        self.bar = Some(progress_bar(len, "{elapsed_precise} [{bar:30}] {percent:>3}% ETA {eta} {msg}"));
        self.start = std::time::Instant::now();
        Ok(())
    }

    fn on_step(&mut self, p: &Pipeline, _rec: &StepRecord) -> Result<(), SinkError> {
        self.steps += 1;
        if let Some(b) = &self.bar {
            let el = self.start.elapsed().as_secs_f64().max(1e-9);
            b.set_position((p.time_s() * 1000.0) as u64);
            b.set_message(format!(
                "t = {:.3} s, step {}, {} particles, {:.1} steps/s",
                p.time_s(),
                p.step_index(),
                p.store().len(),
                self.steps as f64 / el
            ));
        }
        Ok(())
    }

    fn on_frame(&mut self, p: &Pipeline, frame: &mut Frame, _events: &mut Vec<Event>) -> Result<(), SinkError> {
        if !self.enabled || !p.has_frame_stages() || frame.repeat {
            return Ok(());
        }
        let mut text = String::new();
        if !self.printed_header {
            text += volcano_core::run::FrameRow::HEADER;
            text += "\n";
            self.printed_header = true;
        }
        text += &frame.row.line();
        match &self.bar {
            Some(b) if !b.is_hidden() => b.println(text),
            _ => println!("{text}"),
        }
        Ok(())
    }

    fn on_event(&mut self, e: &Event) -> Result<(), SinkError> {
        if e.kind == EventKind::Warning {
            eprintln!("warning: {}", e.message);
        }
        Ok(())
    }

    fn on_end(&mut self, _p: &Pipeline, _events: &mut Vec<Event>) -> Result<(), SinkError> {
        if let Some(b) = &self.bar {
            b.finish();
        }
        Ok(())
    }

    fn close(&mut self) -> Result<(), SinkError> {
        if let Some(b) = self.bar.take()
            && !b.is_finished()
        {
            b.abandon();
        }
        Ok(())
    }
}

/// SIGINT (Ctrl-C), SIGTERM (`timeout`, Slurm, `docker stop`) and SIGHUP (a closed terminal) stop the run at the
/// next step like the end of the run would: the last state written as a frame, the log finished with the signal
/// named in its last event. A second signal ends the process at once (a step can take seconds at scale); its log
/// then has no summary, and `volcano recover` rewrites it with one.
struct Signals {
    interrupt: Arc<Interrupt>,
    /// The first signal's number (0: none).
    first: Arc<AtomicI32>,
}

impl Signals {
    fn watch() -> anyhow::Result<Self> {
        use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
        let mut signals = signal_hook::iterator::Signals::new([SIGINT, SIGTERM, SIGHUP])
            .context("installing the handlers of SIGINT, SIGTERM and SIGHUP")?;
        let (interrupt, first) = (Arc::new(Interrupt::new()), Arc::new(AtomicI32::new(0)));
        let (i, f) = (interrupt.clone(), first.clone());
        std::thread::spawn(move || {
            for sig in signals.forever() {
                let name = match sig {
                    SIGINT => "SIGINT (Ctrl-C)",
                    SIGTERM => "SIGTERM",
                    SIGHUP => "SIGHUP",
                    _ => "a signal",
                };
                if f.compare_exchange(0, sig, Ordering::SeqCst, Ordering::SeqCst).is_err() {
                    eprintln!("{name} again: quitting now (`volcano recover` finishes the log)");
                    std::process::exit(128 + sig);
                }
                eprintln!("{name}: stopping after this step (again to quit now)");
                i.request(name);
            }
        });
        Ok(Signals { interrupt, first })
    }

    /// 128 + the first signal's number, the shell's convention (130 for Ctrl-C, 143 for SIGTERM, 129 for SIGHUP).
    fn exit_code(&self) -> ExitCode {
        let sig = match self.first.load(Ordering::SeqCst) {
            0 => signal_hook::consts::SIGINT,
            s => s,
        };
        ExitCode::from(u8::try_from(128 + sig).unwrap_or(1))
    }
}

/// Prints a finished run's summary and stage table; a signal exits with 128 + its number, other failures as
/// errors.
fn report(outcome: Result<volcano_run::RunOutcome, RunFailure>, signals: &Signals) -> anyhow::Result<ExitCode> {
    match outcome {
        Ok(o) => {
            println!(
                "{} steps to t = {:.4} s in {:.2} s wall ({} frames) on {} threads; log: {}",
                o.steps,
                o.time_s,
                o.wall_s,
                o.frames,
                o.pipeline.threads(),
                o.log_path.display()
            );
            if o.retries > 0 {
                println!(
                    "{} step attempts were taken again, shorter (a stage found them too long: see the warnings)",
                    o.retries
                );
            }
            for c in &o.checkpoints {
                println!("checkpoint: {}", c.display());
            }
            for v in &o.videos {
                println!("video: {}", v.display());
            }
            println!("state hash: {:#018x}", o.state_hash);
            if let Some(m) = volcano_io::process::process_memory() {
                let gib = |b: u64| b as f64 / f64::from(1u32 << 30);
                println!(
                    "peak resident memory {:.2} GiB (resident at the end {:.2} GiB)",
                    gib(m.peak_rss_bytes),
                    gib(m.rss_bytes)
                );
            }
            print!("{}", volcano_run::stage_table(&o.stages, o.steps, &o.frame_stages, o.frames));
            print!("{}", volcano_run::setup_table(&o.setup));
            Ok(ExitCode::SUCCESS)
        }
        Err(e @ RunFailure::Interrupted { .. }) => {
            eprintln!("{e}");
            Ok(signals.exit_code())
        }
        Err(e) => Err(e.into()),
    }
}

/// A warning on stderr when a log was cut short (it is then read up to its last complete chunk).
fn warn_if_cut_short(log: &Path) {
    if let Ok(Some(why)) = volcano_io::run_log::log_cut_short(log) {
        eprintln!("warning: {}: {why}", log.display());
    }
}

fn volcano_core_infos() -> Vec<&'static str> {
    volcano_run::stage_type_names()
}
