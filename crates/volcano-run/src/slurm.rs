//! A sweep on a Slurm cluster: `volcano sweep FILE --slurm` plans the sweep, writes its plan and a batch script
//! into the sweep's folder and submits one job array with one task per combination; each task
//! (`volcano sweep --task I --out DIR`) runs exactly its combination into its own folder, as the local sweep
//! does, and writes its result there; `volcano sweep --collect DIR` builds the local sweep's `results.csv`,
//! `stability.csv` and charts from those folders; `volcano sweep --status DIR` says where each task is.
//!
//! The sweep's folder:
//! * `sweep-plan.json`: the pipeline file (absolute), its text when planned, the `--set` axes, the threads and
//!   the tasks (index, label, folder). A task refuses to run when the file changed since.
//! * `<combination>/`: the task's run (`run.mcap` ...), its `result.json` when done (stable, unstable and failed
//!   runs alike: results, not errors), `task-state.json` while it is interrupted: the checkpoint written at the
//!   signal and what had been measured up to it, so a requeued task resumes and its result is the
//!   uninterrupted run's (with the same threads the same state hash); each resumed part runs in `resume-N/`.
//! * `slurm/sweep.sbatch`, `slurm/jobs` (the submitted job ids) and `slurm/<job>_<task>.out`.
//!
//! Submitting again submits only the tasks without a result. The scheduler's exit codes: 0 when the task wrote
//! its result (whatever the run's status), 128 + the signal when it was stopped (after writing its checkpoint),
//! 1 when it could not run.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde::{Deserialize, Serialize};
use volcano_io::sweep::Axis;

use crate::PipelineInput;
use crate::sweep::{Measured, Plan, Ran, Start, Status, SweepFailure, SweepOptions, SweepOutcome, SweepRun, finish};

/// The plan file in a sweep's folder.
pub const PLAN_FILE: &str = "sweep-plan.json";
/// A task's result in its folder.
pub const RESULT_FILE: &str = "result.json";
/// An interrupted task's checkpoint and measurements in its folder.
pub const TASK_STATE_FILE: &str = "task-state.json";
const PLAN_VERSION: u32 = 1;

#[derive(Debug, Serialize, Deserialize)]
struct PlanFile {
    version: u32,
    file: PathBuf,
    text: String,
    axes: Vec<PlanAxis>,
    threads: Option<usize>,
    tasks: Vec<PlanTask>,
}

#[derive(Debug, Serialize, Deserialize)]
struct PlanAxis {
    key: String,
    values: Vec<toml::Value>,
}

#[derive(Debug, Serialize, Deserialize, PartialEq)]
struct PlanTask {
    index: usize,
    label: String,
    folder: String,
}

/// A task's result file: what the local sweep measures of a run.
#[derive(Debug, Serialize, Deserialize)]
struct TaskRecord {
    index: usize,
    label: String,
    status: Status,
    reason: String,
    steps: u64,
    simulated_s: f64,
    wall_s: f64,
    iterations_mean: Option<f64>,
    density_error_mean: Option<f64>,
    density_error_max: Option<f64>,
    density_error_mean_peak: Option<f64>,
    escaped: usize,
    log: PathBuf,
    state_hash: Option<u64>,
    fronts: Vec<(f64, f64)>,
    front_key: Option<String>,
    /// The checkpoints the task resumed from, in order (empty: it ran in one go).
    resumed_from: Vec<PathBuf>,
}

/// What an interrupted task leaves for its requeued self.
#[derive(Debug, Serialize, Deserialize)]
struct TaskState {
    checkpoint: PathBuf,
    step: u64,
    measured: Measured,
    resumed_from: Vec<PathBuf>,
}

/// The `sbatch` settings of `volcano sweep --slurm`.
#[derive(Debug, Clone, Default)]
pub struct SlurmOptions {
    pub partition: Option<String>,
    /// `--time` (`30`, `1:00:00`, `1-12`).
    pub time: Option<String>,
    /// Cores per task; the runs use as many threads unless `--threads` says otherwise (default 1).
    pub cpus_per_task: Option<u32>,
    /// `--mem` per task (`4G`).
    pub mem: Option<String>,
    /// At most this many tasks at once (`--array=...%K`).
    pub max_running: Option<u32>,
    /// Further `sbatch` options, one per `#SBATCH` line (`--account=x`, `--qos=y`).
    pub sbatch_args: Vec<String>,
    /// Print the script and submit nothing (and write nothing).
    pub dry_run: bool,
    /// The `volcano` executable the tasks run.
    pub exe: PathBuf,
}

/// What `--slurm` did.
#[derive(Debug)]
pub struct Submission {
    pub script: String,
    /// Where the script was written (none on a dry run).
    pub script_path: Option<PathBuf>,
    /// The tasks submitted (those without a result).
    pub tasks: Vec<usize>,
    /// Tasks skipped because they are done.
    pub done: usize,
    /// The job id `sbatch` returned (none on a dry run or when every task is done).
    pub job_id: Option<String>,
    /// Things the user should know (a `refine_dt` the array does not do).
    pub notes: Vec<String>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> SweepFailure + '_ {
    move |source| SweepFailure::Io { path: path.to_path_buf(), source }
}

/// Writes `bytes` to `path` through a temporary file, so a reader never sees half of it.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), SweepFailure> {
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, bytes).map_err(io(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io(path))
}

/// Reads a JSON file of this module (at most 64 MiB: the fronts of a long run).
fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, SweepFailure> {
    let len = std::fs::metadata(path).map_err(io(path))?.len();
    if len > 64 << 20 {
        return Err(SweepFailure::Spec(format!("{}: {len} bytes, more than a sweep file holds", path.display())));
    }
    let text = std::fs::read_to_string(path).map_err(io(path))?;
    serde_json::from_str(&text).map_err(|e| SweepFailure::Spec(format!("{}: {e}", path.display())))
}

/// A sweep planned into its folder: the plan and the folder.
struct Planned {
    plan: Plan,
    out: PathBuf,
}

impl Planned {
    /// The plan of the sweep in `out`, rebuilt from its file; refused when the file changed since.
    fn open(out: &Path) -> Result<Planned, SweepFailure> {
        let path = out.join(PLAN_FILE);
        if !path.exists() {
            return Err(SweepFailure::Spec(format!(
                "{}: no {PLAN_FILE} here: not the folder of a sweep submitted with --slurm",
                out.display()
            )));
        }
        let f: PlanFile = read_json(&path)?;
        if f.version != PLAN_VERSION {
            return Err(SweepFailure::Spec(format!(
                "{}: plan version {}, this volcano reads {PLAN_VERSION}",
                path.display(),
                f.version
            )));
        }
        let text = std::fs::read_to_string(&f.file).map_err(io(&f.file))?;
        if text != f.text {
            return Err(SweepFailure::Spec(format!(
                "{}: the file changed since the sweep in {} was planned; submit it again into another folder \
                 (or restore the file)",
                f.file.display(),
                out.display()
            )));
        }
        let axes = f.axes.into_iter().map(|a| Axis { key: a.key, values: a.values }).collect();
        let plan = Plan::new(&PipelineInput::File(f.file.clone()), axes, f.threads)?;
        if tasks(&plan) != f.tasks {
            return Err(SweepFailure::Spec(format!(
                "{}: its combinations differ from those {} lists (another volcano version?)",
                f.file.display(),
                path.display()
            )));
        }
        Ok(Planned { plan, out: out.to_path_buf() })
    }

    fn task_dir(&self, index: usize) -> PathBuf {
        self.out.join(self.plan.combos[index].folder())
    }

    fn result(&self, index: usize) -> Result<Option<SweepRun>, SweepFailure> {
        let path = self.task_dir(index).join(RESULT_FILE);
        if !path.exists() {
            return Ok(None);
        }
        let r: TaskRecord = read_json(&path)?;
        let c = &self.plan.combos[index];
        if r.index != index || r.label != c.label {
            return Err(SweepFailure::Spec(format!(
                "{}: the result of `{}` (task {}), not of task {index} `{}`",
                path.display(),
                r.label,
                r.index,
                c.label
            )));
        }
        Ok(Some(SweepRun {
            combination: c.clone(),
            status: r.status,
            reason: r.reason,
            steps: r.steps,
            simulated_s: r.simulated_s,
            wall_s: r.wall_s,
            iterations_mean: r.iterations_mean,
            density_error_mean: r.density_error_mean,
            density_error_max: r.density_error_max,
            density_error_mean_peak: r.density_error_mean_peak,
            front_deviation: None,
            escaped: r.escaped,
            log_path: r.log,
            is_reference: index == self.plan.reference_index(),
            refined: false,
            state_hash: r.state_hash,
            fronts: r.fronts,
            front_key: r.front_key,
        }))
    }
}

fn tasks(plan: &Plan) -> Vec<PlanTask> {
    plan.combos
        .iter()
        .enumerate()
        .map(|(index, c)| PlanTask { index, label: c.label.clone(), folder: c.folder() })
        .collect()
}

/// `0-3,5,7-9`: the indices as Slurm's `--array` ranges.
fn array_ranges(indices: &[usize]) -> String {
    let mut parts = Vec::new();
    let mut i = 0;
    while i < indices.len() {
        let mut j = i;
        while j + 1 < indices.len() && indices[j + 1] == indices[j] + 1 {
            j += 1;
        }
        parts.push(if j == i { indices[i].to_string() } else { format!("{}-{}", indices[i], indices[j]) });
        i = j + 1;
    }
    parts.join(",")
}

/// A word for a POSIX shell, in single quotes.
fn sh_quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

/// An `sbatch` option's value: no whitespace or control characters (each goes on one `#SBATCH` line).
fn checked_value(option: &str, v: &str) -> Result<(), SweepFailure> {
    if v.is_empty() || v.chars().any(|c| c.is_whitespace() || c.is_control()) {
        return Err(SweepFailure::Spec(format!("--{option} {v:?}: a value without spaces or control characters")));
    }
    Ok(())
}

/// The batch script of the array over `indices`.
fn script(p: &Planned, indices: &[usize], s: &SlurmOptions, threads: usize) -> Result<String, SweepFailure> {
    let stem = p.plan.input.stem();
    let name: String =
        stem.chars().map(|c| if c.is_ascii_alphanumeric() || "-_.".contains(c) { c } else { '_' }).collect();
    let out = p.out.display().to_string();
    let mut lines = vec![
        "#!/bin/bash".to_string(),
        format!("# volcano sweep of {} ({} of {} tasks)", p.plan.file(), indices.len(), p.plan.combos.len()),
        format!("#SBATCH --job-name=volcano-{name}"),
        format!(
            "#SBATCH --array={}{}",
            array_ranges(indices),
            s.max_running.map_or(String::new(), |k| format!("%{}", k.max(1)))
        ),
        format!("#SBATCH --cpus-per-task={}", s.cpus_per_task.unwrap_or(threads as u32).max(1)),
        format!("#SBATCH --output={}/slurm/%A_%a.out", out),
        "#SBATCH --open-mode=append".to_string(),
        // A preempted or requeued task runs again and resumes from its checkpoint.
        "#SBATCH --requeue".to_string(),
    ];
    // Slurm reads `%` in --output as a pattern (`%A`, `%a`) and a space ends the option.
    if out.chars().any(|c| c.is_whitespace() || c.is_control() || c == '%') {
        return Err(SweepFailure::Spec(format!(
            "--out {out:?}: Slurm's #SBATCH --output cannot hold spaces or `%`; choose a folder without them"
        )));
    }
    for (option, v) in [("partition", &s.partition), ("time", &s.time), ("mem", &s.mem)] {
        if let Some(v) = v {
            checked_value(option, v)?;
            lines.push(format!("#SBATCH --{option}={v}"));
        }
    }
    for a in &s.sbatch_args {
        if !a.starts_with('-') || a.chars().any(char::is_control) {
            return Err(SweepFailure::Spec(format!(
                "--sbatch-arg {a:?}: an sbatch option (`--account=x`), on one line"
            )));
        }
        lines.push(format!("#SBATCH {a}"));
    }
    lines.push("set -eu".to_string());
    lines.push(format!(
        "exec {} sweep --task \"$SLURM_ARRAY_TASK_ID\" --out {}",
        sh_quote(&s.exe.display().to_string()),
        sh_quote(&out)
    ));
    Ok(lines.join("\n") + "\n")
}

/// `volcano sweep FILE --slurm`: plans the sweep into `opts.out_dir` and submits one array task per combination
/// without a result (with `dry_run`, only the script, writing nothing).
pub fn submit(input: &PipelineInput, opts: &SweepOptions, s: &SlurmOptions) -> Result<Submission, SweepFailure> {
    let PipelineInput::File(file) = input else {
        return Err(SweepFailure::Spec("--slurm needs a pipeline file (the tasks read it)".into()));
    };
    let file = std::fs::canonicalize(file).map_err(io(file))?;
    let threads = opts.threads.unwrap_or(s.cpus_per_task.unwrap_or(1) as usize).max(1);
    let plan = Plan::new(&PipelineInput::File(file.clone()), opts.sets.clone(), Some(threads))?;
    plan.check_builds()?;
    let out = std::path::absolute(&opts.out_dir).map_err(io(&opts.out_dir))?;
    let plan_path = out.join(PLAN_FILE);
    let text = std::fs::read_to_string(&file).map_err(io(&file))?;
    let record = PlanFile {
        version: PLAN_VERSION,
        file: file.clone(),
        text,
        axes: plan.axes().iter().map(|a| PlanAxis { key: a.key.clone(), values: a.values.clone() }).collect(),
        threads: Some(threads),
        tasks: tasks(&plan),
    };
    if plan_path.exists() && !opts.force {
        let old: PlanFile = read_json(&plan_path)?;
        if old.file != record.file
            || old.text != record.text
            || old.tasks != record.tasks
            || old.threads != record.threads
        {
            return Err(SweepFailure::Spec(format!(
                "{}: holds another sweep (another file, text, combinations or threads); choose another --out or \
                 pass --force to plan this one there",
                out.display()
            )));
        }
    }
    let planned = Planned { plan, out: out.clone() };
    let mut pending = Vec::new();
    for i in 0..planned.plan.combos.len() {
        if planned.result(i)?.is_none() || opts.force {
            pending.push(i);
        }
    }
    let done = planned.plan.combos.len() - pending.len();
    let mut notes = Vec::new();
    if planned.plan.refine_dt() > 0 {
        notes.push(format!(
            "refine_dt = {} is not done by the array (each bisection needs the runs before it): after --collect, \
             sweep the dt values between the largest stable and the smallest unstable step",
            planned.plan.refine_dt()
        ));
    }
    let script = if pending.is_empty() { String::new() } else { script(&planned, &pending, s, threads)? };
    if s.dry_run || pending.is_empty() {
        return Ok(Submission { script, script_path: None, tasks: pending, done, job_id: None, notes });
    }
    std::fs::create_dir_all(&out).map_err(io(&out))?;
    if opts.force {
        for &i in &pending {
            for f in [RESULT_FILE, TASK_STATE_FILE] {
                let path = planned.task_dir(i).join(f);
                if path.exists() {
                    std::fs::remove_file(&path).map_err(io(&path))?;
                }
            }
        }
    }
    write_atomic(&plan_path, serde_json::to_string_pretty(&record).expect("plan serialises").as_bytes())?;
    let slurm_dir = out.join("slurm");
    std::fs::create_dir_all(&slurm_dir).map_err(io(&slurm_dir))?;
    let script_path = slurm_dir.join("sweep.sbatch");
    std::fs::write(&script_path, &script).map_err(io(&script_path))?;
    let output = Command::new("sbatch").arg("--parsable").arg(&script_path).output().map_err(|e| {
        SweepFailure::Slurm(format!(
            "sbatch: {e} (is Slurm installed and on the PATH? --dry-run prints the script; {} holds it)",
            script_path.display()
        ))
    })?;
    if !output.status.success() {
        return Err(SweepFailure::Slurm(format!(
            "sbatch {} failed ({}): {}",
            script_path.display(),
            output.status,
            String::from_utf8_lossy(&output.stderr).trim()
        )));
    }
    let job_id = String::from_utf8_lossy(&output.stdout).trim().split(';').next().unwrap_or("").to_string();
    let jobs = slurm_dir.join("jobs");
    let mut list = std::fs::read_to_string(&jobs).unwrap_or_default();
    list += &format!("{job_id}\n");
    std::fs::write(&jobs, list).map_err(io(&jobs))?;
    Ok(Submission { script, script_path: Some(script_path), tasks: pending, done, job_id: Some(job_id), notes })
}

/// How a task ended.
#[derive(Debug)]
pub enum TaskEnd {
    /// It ran (or had run) its combination: the result is in its folder.
    Done { run: Box<SweepRun>, already: bool, resumed_from: Vec<PathBuf> },
    /// A signal stopped it; the checkpoint it wrote is where a requeued task resumes.
    Interrupted { label: String, step: u64, checkpoint: Option<PathBuf> },
}

/// `volcano sweep --task INDEX --out DIR`: runs task `index` of the sweep planned in `out` (resuming from its
/// checkpoint when an earlier attempt was stopped) and writes its result.
pub fn run_task(
    out: &Path,
    index: usize,
    threads: Option<usize>,
    interrupt: &volcano_core::run::Interrupt,
) -> Result<TaskEnd, SweepFailure> {
    let mut p = Planned::open(out)?;
    let n = p.plan.combos.len();
    if index >= n {
        return Err(SweepFailure::Spec(format!(
            "--task {index}: the sweep in {} has tasks 0 to {}",
            out.display(),
            n - 1
        )));
    }
    if let Some(t) = threads {
        p.plan.threads = Some(t);
    }
    if let Some(run) = p.result(index)? {
        return Ok(TaskEnd::Done { run: Box::new(run), already: true, resumed_from: Vec::new() });
    }
    let dir = p.task_dir(index);
    let state_path = dir.join(TASK_STATE_FILE);
    let state: Option<TaskState> = if state_path.exists() { Some(read_json(&state_path)?) } else { None };
    let (start, run_dir, resumed_from) = match state {
        Some(st) if st.checkpoint.exists() => {
            let mut resumed = st.resumed_from;
            resumed.push(st.checkpoint.clone());
            let run_dir = dir.join(format!("resume-{}", resumed.len()));
            (Start::Resume { checkpoint: st.checkpoint, measured: st.measured }, run_dir, resumed)
        }
        // Killed without a checkpoint (SIGKILL, a node failure): from the start.
        _ => (Start::Fresh, dir.clone(), Vec::new()),
    };
    let c = p.plan.combos[index].clone();
    match p.plan.judge().run(c, start, &run_dir, interrupt, true)? {
        Ran::Done(mut run) => {
            run.is_reference = index == p.plan.reference_index();
            let record = TaskRecord {
                index,
                label: run.combination.label.clone(),
                status: run.status,
                reason: run.reason.clone(),
                steps: run.steps,
                simulated_s: run.simulated_s,
                wall_s: run.wall_s,
                iterations_mean: run.iterations_mean,
                density_error_mean: run.density_error_mean,
                density_error_max: run.density_error_max,
                density_error_mean_peak: run.density_error_mean_peak,
                escaped: run.escaped,
                log: run.log_path.clone(),
                state_hash: run.state_hash,
                fronts: run.fronts().to_vec(),
                front_key: run.front_key().map(str::to_string),
                resumed_from: resumed_from.clone(),
            };
            let json = serde_json::to_string_pretty(&record).expect("result serialises");
            write_atomic(&dir.join(RESULT_FILE), json.as_bytes())?;
            if state_path.exists() {
                std::fs::remove_file(&state_path).map_err(io(&state_path))?;
            }
            Ok(TaskEnd::Done { run: Box::new(run), already: false, resumed_from })
        }
        Ran::Interrupted { label, step, measured } => {
            let checkpoint = volcano_io::sinks::checkpoint_path(&run_dir, step);
            if !checkpoint.exists() {
                return Ok(TaskEnd::Interrupted { label, step, checkpoint: None });
            }
            // This checkpoint joins `resumed_from` when it is resumed.
            let st = TaskState { checkpoint: checkpoint.clone(), step, measured, resumed_from };
            write_atomic(&state_path, serde_json::to_string(&st).expect("state serialises").as_bytes())?;
            Ok(TaskEnd::Interrupted { label, step, checkpoint: Some(checkpoint) })
        }
    }
}

/// What `--collect` found.
#[derive(Debug)]
pub struct Collected {
    pub outcome: SweepOutcome,
    /// Tasks without a result: (index, label).
    pub missing: Vec<(usize, String)>,
}

/// `volcano sweep --collect DIR`: the local sweep's files from the task folders of the sweep in `out`.
pub fn collect(out: &Path) -> Result<Collected, SweepFailure> {
    let p = Planned::open(out)?;
    let mut runs = Vec::new();
    let mut missing = Vec::new();
    for (i, c) in p.plan.combos.iter().enumerate() {
        match p.result(i)? {
            Some(run) => runs.push(run),
            None => missing.push((i, c.label.clone())),
        }
    }
    let outcome = finish(&p.plan, runs, out)?;
    Ok(Collected { outcome, missing })
}

/// Where a task is, from its folder and the scheduler.
#[derive(Debug, Clone)]
pub struct TaskStatus {
    pub index: usize,
    pub label: String,
    /// `done (stable)`, `interrupted at step N`, `started`, `not started`.
    pub folder_state: String,
    /// The scheduler's state (`PENDING`, `RUNNING`, `FAILED` ...) when squeue or sacct knows the task.
    pub scheduler_state: Option<String>,
}

impl TaskStatus {
    /// One word: pending, running, done, failed, interrupted or not started.
    pub fn summary(&self) -> &'static str {
        if self.folder_state.starts_with("done") {
            return "done";
        }
        match self.scheduler_state.as_deref() {
            Some("PENDING" | "REQUEUED" | "CONFIGURING") => "pending",
            Some("RUNNING" | "COMPLETING") => "running",
            Some("FAILED" | "TIMEOUT" | "OUT_OF_MEMORY" | "NODE_FAIL" | "CANCELLED" | "BOOT_FAIL" | "DEADLINE") => {
                "failed"
            }
            _ if self.folder_state.starts_with("interrupted") => "interrupted",
            _ if self.folder_state == "started" => "started",
            _ => "not started",
        }
    }
}

/// The scheduler's state per task index of the given jobs: squeue for those queued or running, then the
/// controller's record of finished ones (scontrol), then sacct (when accounting is on).
fn scheduler_states(jobs: &[String]) -> std::collections::BTreeMap<usize, String> {
    let mut states = std::collections::BTreeMap::new();
    if jobs.is_empty() {
        return states;
    }
    let list = jobs.join(",");
    let parse = |text: &str, states: &mut std::collections::BTreeMap<usize, String>| {
        for line in text.lines() {
            let mut it = line.split(['|', ' ']).filter(|w| !w.is_empty());
            let (Some(id), Some(state)) = (it.next(), it.next()) else { continue };
            let Some((_, task)) = id.split_once('_') else { continue };
            if let Ok(i) = task.parse::<usize>() {
                // The first answer for a task wins: squeue (the live state), then sacct's latest job.
                states.entry(i).or_insert_with(|| state.trim_end_matches('+').to_string());
            }
        }
    };
    if let Ok(o) = Command::new("squeue").args(["-h", "-r", "-o", "%i %T", "-j", &list]).output()
        && o.status.success()
    {
        parse(&String::from_utf8_lossy(&o.stdout), &mut states);
    }
    // Later jobs (a resubmission) first: their state is the newer one.
    let mut reversed: Vec<&String> = jobs.iter().collect();
    reversed.reverse();
    // Finished tasks the controller still holds (for its MinJobAge): `JobState=FAILED` of each `ArrayTaskId`.
    for job in &reversed {
        if let Ok(o) = Command::new("scontrol").args(["-o", "show", "job", job.as_str()]).output()
            && o.status.success()
        {
            for line in String::from_utf8_lossy(&o.stdout).lines() {
                let field =
                    |name: &str| line.split(' ').find_map(|w| w.strip_prefix(name).and_then(|v| v.strip_prefix('=')));
                if let (Some(task), Some(state)) = (field("ArrayTaskId"), field("JobState"))
                    && let Ok(i) = task.parse::<usize>()
                {
                    states.entry(i).or_insert_with(|| state.to_string());
                }
            }
        }
    }
    for job in reversed {
        if let Ok(o) = Command::new("sacct").args(["-n", "-P", "-X", "-o", "JobID,State", "-j", job]).output()
            && o.status.success()
        {
            parse(&String::from_utf8_lossy(&o.stdout), &mut states);
        }
    }
    states
}

/// `volcano sweep --status DIR`: each task's state.
pub fn status(out: &Path) -> Result<Vec<TaskStatus>, SweepFailure> {
    let p = Planned::open(out)?;
    let jobs: Vec<String> = std::fs::read_to_string(out.join("slurm").join("jobs"))
        .unwrap_or_default()
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && l.chars().all(|c| c.is_ascii_digit()))
        .map(str::to_string)
        .collect();
    let scheduler = scheduler_states(&jobs);
    let mut v = Vec::new();
    for (i, c) in p.plan.combos.iter().enumerate() {
        let dir = p.task_dir(i);
        let folder_state = match p.result(i)? {
            Some(r) => format!("done ({})", r.status.name()),
            None => match read_json::<TaskState>(&dir.join(TASK_STATE_FILE)) {
                Ok(st) => format!("interrupted at step {} (resumes from its checkpoint when requeued)", st.step),
                Err(_) if dir.join("run.mcap").exists() => "started".to_string(),
                Err(_) => "not started".to_string(),
            },
        };
        v.push(TaskStatus {
            index: i,
            label: c.label.clone(),
            folder_state,
            scheduler_state: scheduler.get(&i).cloned(),
        });
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn array_ranges_compress_runs_of_indices() {
        assert_eq!(array_ranges(&[0, 1, 2, 3]), "0-3");
        assert_eq!(array_ranges(&[0, 2, 3, 4, 7, 9, 10]), "0,2-4,7,9-10");
        assert_eq!(array_ranges(&[5]), "5");
    }

    #[test]
    fn shell_words_are_quoted() {
        assert_eq!(sh_quote("/a b/volcano"), "'/a b/volcano'");
        assert_eq!(sh_quote("it's"), r"'it'\''s'");
        assert!(checked_value("time", "1:00:00").is_ok());
        assert!(checked_value("time", "1:00\n#SBATCH --x").is_err());
        assert!(checked_value("partition", "a b").is_err());
    }
}
