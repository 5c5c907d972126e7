//! `volcano`: run, check, graph and inspect pipelines.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context;
use clap::{Parser, Subcommand};
use volcano::{PipelineInput, RunFailure, RunOptions};

#[derive(Parser)]
#[command(name = "volcano", version, about = "Particle-based volcano animation: SPH lava, mountain and smoke")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a pipeline (the embedded default when no file is given) and write run.mcap to the output folder.
    Run {
        file: Option<PathBuf>,
        /// Output folder (default out/<file stem>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Worker threads (default: the scene's `threads`, 0 = all cores).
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
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Validate a pipeline and print its stages in order with their dependencies.
    Check { file: PathBuf },
    /// Print the stage graph in Graphviz DOT.
    Graph { file: PathBuf },
    /// List every stage type with its parameters, defaults and units.
    Stages {
        /// Only the type names, one per line.
        #[arg(long)]
        names: bool,
    },
    /// Print a run log's channels, message counts and per-stage time table.
    Inspect { log: PathBuf },
}

fn main() -> ExitCode {
    match real_main() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", error_text(&e));
            ExitCode::FAILURE
        }
    }
}

/// The error with its causes, each cause only if its text is not already part of the message (our error
/// messages embed their source, so a plain chain would repeat it).
fn error_text(e: &anyhow::Error) -> String {
    let mut text = e.to_string();
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !text.contains(&c) {
            text = format!("{text}\n  caused by: {c}");
        }
    }
    text
}

fn real_main() -> anyhow::Result<ExitCode> {
    let cli = Cli::parse();
    match cli.command {
        Command::Run { file, out, threads, force, check_finite, max_steps, quiet } => {
            let input = file.map_or_else(PipelineInput::default_pipeline, PipelineInput::File);
            let out_dir = out.unwrap_or_else(|| volcano::default_out_dir(&input));
            let interrupt = Arc::new(AtomicBool::new(false));
            let flag = interrupt.clone();
            ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst)).context("installing the Ctrl-C handler")?;
            let opts = RunOptions { out_dir, threads, force, progress: !quiet, check_finite, max_steps };
            match volcano::run(&input, &opts, &interrupt) {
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
                    print!("{}", volcano::stage_table(&o.stages, o.steps));
                    Ok(ExitCode::SUCCESS)
                }
                Err(e @ RunFailure::Interrupted { .. }) => {
                    eprintln!("{e}");
                    Ok(ExitCode::from(130))
                }
                Err(e) => Err(e.into()),
            }
        }
        Command::Check { file } => {
            let (p, _) = volcano::build(&PipelineInput::File(file.clone()), None)?;
            println!("{}: ok", file.display());
            print!("{}", volcano::describe(&p));
            Ok(ExitCode::SUCCESS)
        }
        Command::Graph { file } => {
            let (p, _) = volcano::build(&PipelineInput::File(file), None)?;
            print!("{}", volcano::dot(&p));
            Ok(ExitCode::SUCCESS)
        }
        Command::Stages { names } => {
            volcano::link_stages();
            if names {
                for i in volcano_core_infos() {
                    println!("{i}");
                }
            } else {
                print!("{}", volcano::stage_catalogue());
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Inspect { log } => {
            let r = volcano_io::run_log::inspect(&log).with_context(|| format!("reading {}", log.display()))?;
            print!("{}", volcano::inspection_text(&r));
            Ok(ExitCode::SUCCESS)
        }
    }
}

fn volcano_core_infos() -> Vec<&'static str> {
    volcano::stage_type_names()
}
