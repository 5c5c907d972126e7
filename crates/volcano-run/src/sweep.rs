//! `volcano sweep`: runs every combination of a sweep (see [`volcano_io::sweep`]), each with its own MCAP log,
//! judges each run stable or unstable, finds the largest stable time step per group, and writes
//! `results.csv`, `stability.csv` and the charts `speed_accuracy.{png,svg}` and `stability.{png,svg}`.
//!
//! A run is **unstable** when a stage reports an instability (NaN, a density error above the solver's
//! `max_density_error`, the scene's speed limit, a particle leaving the domain), when its density error exceeds
//! the sweep's `max_density_error` (any particle) or `mean_density_error` (a step's mean), or when lava particles end up outside the boundary particles'
//! bounding box (grown by one spacing). Unstable runs are results, not crashes: they are tabled and charted.

use std::path::{Path, PathBuf};

use volcano_core::run::{Event, Frame, FrameCause, Sink, SinkError};
use volcano_core::{Phase, Pipeline, RunError, StageError, StepRecord, attrs};
use volcano_io::charts::{self, SpeedPoint, StabilityPoint};
use volcano_io::sweep::{Axis, Combination, SweepSpec, combination, expand, show, sweep_spec, write_csv};

use crate::{PipelineInput, RunFailure, RunOptions};

/// Options of `volcano sweep`.
#[derive(Debug, Clone, Default)]
pub struct SweepOptions {
    pub out_dir: PathBuf,
    pub threads: Option<usize>,
    pub force: bool,
    /// `--set` axes, added to (or replacing) the file's `[sweep]` keys.
    pub sets: Vec<Axis>,
}

/// How a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    Stable,
    Unstable,
    /// It stopped for a reason that is not an instability (a stage failure, a panic).
    Failed,
}

impl Status {
    pub fn name(self) -> &'static str {
        match self {
            Status::Stable => "stable",
            Status::Unstable => "unstable",
            Status::Failed => "failed",
        }
    }
}

/// One run of a sweep and what it measured.
#[derive(Debug, Clone)]
pub struct SweepRun {
    pub combination: Combination,
    pub status: Status,
    /// Why it is unstable or failed (empty when stable).
    pub reason: String,
    /// Steps of the run (a resumed run's from its start) and the simulated time reached, s.
    pub steps: u64,
    pub simulated_s: f64,
    /// The sum of the steps' wall time, s (the frame stages and the log's writing are not in it; a resumed run's
    /// over all its parts).
    pub wall_s: f64,
    /// Mean pressure-solver iterations per step (solvers that iterate).
    pub iterations_mean: Option<f64>,
    /// Mean over steps of the mean compression, and the largest compression of any step.
    pub density_error_mean: Option<f64>,
    pub density_error_max: Option<f64>,
    /// The largest mean compression of any step.
    pub density_error_mean_peak: Option<f64>,
    /// Largest deviation of the front position from the reference run over the common frames (or from the
    /// reference curve over the frames in its time range), relative to the domain length along the front's axis.
    pub front_deviation: Option<f64>,
    pub escaped: usize,
    pub log_path: PathBuf,
    pub is_reference: bool,
    /// Added by the time-step bisection.
    pub refined: bool,
    /// [`volcano_core::Pipeline::state_hash`] at the end of a run that reached it.
    pub state_hash: Option<u64>,
    /// Front positions per frame (time, position), for the deviation, and the statistic's name.
    pub(crate) fronts: Vec<(f64, f64)>,
    pub(crate) front_key: Option<String>,
}

impl SweepRun {
    /// The front statistic the run logs (`front_x_m` ...), if any.
    pub fn front_key(&self) -> Option<&str> {
        self.front_key.as_deref()
    }

    /// The run's front positions per output frame: (time s, position m).
    pub fn fronts(&self) -> &[(f64, f64)] {
        &self.fronts
    }

    pub fn wall_per_simulated_s(&self) -> f64 {
        self.wall_s / self.simulated_s.max(1e-12)
    }

    /// The time step of the run, when it was swept.
    pub fn dt_s(&self) -> Option<f64> {
        self.combination.settings.iter().find(|(k, _)| k == "dt").and_then(|(_, v)| v.as_float())
    }

    /// Its stability group: the label without the time step.
    pub fn group(&self) -> String {
        let g: Vec<String> = self
            .combination
            .settings
            .iter()
            .filter(|(k, _)| k != "dt")
            .map(|(k, v)| format!("{k}={}", show(v)))
            .collect();
        if g.is_empty() { "all".into() } else { g.join(" ") }
    }
}

/// What a sweep produced.
#[derive(Debug)]
pub struct SweepOutcome {
    pub runs: Vec<SweepRun>,
    /// Per group, the largest stable time step (every smaller swept one stable too); empty without a `dt` axis.
    pub stability: Vec<(String, Option<f64>)>,
    pub results_csv: PathBuf,
    pub stability_csv: Option<PathBuf>,
    pub charts: Vec<PathBuf>,
}

/// Why a sweep could not run.
#[derive(Debug, thiserror::Error)]
pub enum SweepFailure {
    #[error(transparent)]
    Pipeline(#[from] volcano_io::PipelineFileError),
    #[error("{0}")]
    Spec(String),
    #[error("output folder {0} already holds a sweep (results.csv); pass --force to overwrite it")]
    OutputExists(PathBuf),
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error(transparent)]
    Chart(#[from] charts::ChartError),
    /// A run could not even start or write its log (not a property of the configuration).
    #[error("sweep run `{label}`: {source}")]
    Run { label: String, source: Box<RunFailure> },
    /// The scheduler refused or is absent.
    #[error("{0}")]
    Slurm(String),
    #[error("interrupted during `{label}`; the results so far are in {}", .csv.display())]
    Interrupted { label: String, csv: PathBuf },
}

/// A sweep's combinations and how to judge them, planned from its file and `--set` axes: what the local sweep
/// runs in turn and a Slurm job array runs one task each ([`crate::slurm`]).
#[derive(Debug, Clone)]
pub struct Plan {
    pub input: PipelineInput,
    file: String,
    text: String,
    scene: volcano_core::SceneConfig,
    spec: SweepSpec,
    /// The runs, in order (the reference first when it had to be added); a task's index is its place here.
    pub combos: Vec<Combination>,
    /// The index of the reference run (`usize::MAX` with a reference curve).
    reference: usize,
    curve: Option<volcano_io::sweep::ReferenceCurve>,
    pub threads: Option<usize>,
}

impl Plan {
    /// Plans the sweep of `input` with the `--set` axes `sets`: the combinations, the reference run or curve.
    pub fn new(input: &PipelineInput, sets: Vec<Axis>, threads: Option<usize>) -> Result<Plan, SweepFailure> {
        let base = input.load()?;
        let (file, text) = (base.source.file.clone(), base.source.text.clone());
        let scene = base.spec.scene.clone();
        let spec = sweep_spec(&file, &text, sets)?;
        if spec.axes.is_empty() {
            return Err(SweepFailure::Spec(format!(
                "{file}: nothing to sweep: add a [sweep] table (e.g. solver = [\"wcsph\", \"dfsph\"]) or --set KEY=V1,V2"
            )));
        }
        let mut combos = expand(&text, &spec).map_err(|e| SweepFailure::Spec(format!("{file}: {e}")))?;
        let curve = match &spec.reference_curve {
            None => None,
            Some(_) if !spec.reference.is_empty() => {
                return Err(SweepFailure::Spec(format!(
                    "{file}: [sweep] sets both reference and reference_curve: the fronts are compared with one of them"
                )));
            }
            Some(name) => Some(reference_curve(input, name)?),
        };
        let reference = if curve.is_some() {
            usize::MAX
        } else if spec.reference.is_empty() {
            0
        } else {
            let r = combination(&text, &spec.reference)
                .map_err(|e| SweepFailure::Spec(format!("{file}: reference: {e}")))?;
            match combos.iter().position(|c| c.text == r.text) {
                Some(i) => i,
                None => {
                    combos.insert(0, r);
                    0
                }
            }
        };
        Ok(Plan { input: input.clone(), file, text, scene, spec, combos, reference, curve, threads })
    }

    /// Every combination must build before any runs: a bad value is reported at once, naming the combination.
    pub fn check_builds(&self) -> Result<(), SweepFailure> {
        for c in &self.combos {
            self.combination_input(c).load()?.build(self.threads)?;
        }
        Ok(())
    }

    /// The file the sweep was planned from, as its errors name it.
    pub fn file(&self) -> &str {
        &self.file
    }

    /// The sweep's `refine_dt` (bisection steps after the swept runs).
    pub fn refine_dt(&self) -> u32 {
        self.spec.refine_dt
    }

    /// The index of the reference run among the combinations (none with a reference curve).
    pub fn reference_index(&self) -> usize {
        self.reference
    }

    /// The swept axes (the file's `[sweep]` keys with the `--set` ones).
    pub fn axes(&self) -> &[Axis] {
        &self.spec.axes
    }

    fn combination_input(&self, c: &Combination) -> PipelineInput {
        PipelineInput::Text { name: format!("{} [{}]", self.file, c.label), text: c.text.clone() }
    }

    pub(crate) fn judge(&self) -> Judge<'_> {
        Judge { plan: self, threads: self.threads, spacing: self.scene.spacing_m }
    }
}

/// Runs a sweep over the pipeline `input`. `on_run` sees every run as it finishes, with its number and the
/// number of runs planned so far.
pub fn sweep(
    input: &PipelineInput,
    opts: &SweepOptions,
    interrupt: &volcano_core::run::Interrupt,
    on_run: &mut dyn FnMut(&SweepRun, usize, usize),
) -> Result<SweepOutcome, SweepFailure> {
    let plan = Plan::new(input, opts.sets.clone(), opts.threads)?;
    plan.check_builds()?;
    let results_csv = opts.out_dir.join("results.csv");
    if results_csv.exists() && !opts.force {
        return Err(SweepFailure::OutputExists(opts.out_dir.clone()));
    }
    std::fs::create_dir_all(&opts.out_dir).map_err(|source| SweepFailure::Io { path: opts.out_dir.clone(), source })?;

    let ctx = plan.judge();
    let mut runs = Vec::new();
    let planned = plan.combos.len();
    let interrupted = |label: String, runs: &[SweepRun]| -> SweepFailure {
        match write_results(&results_csv, &plan.spec, runs) {
            Ok(()) => SweepFailure::Interrupted { label, csv: results_csv.clone() },
            Err(e) => e,
        }
    };
    for (i, c) in plan.combos.iter().enumerate() {
        let dir = opts.out_dir.join(c.folder());
        let mut run = match ctx.run(c.clone(), Start::Fresh, &dir, interrupt, false)? {
            Ran::Done(run) => run,
            Ran::Interrupted { label, .. } => return Err(interrupted(label, &runs)),
        };
        run.is_reference = i == plan.reference;
        on_run(&run, i + 1, planned);
        runs.push(run);
    }
    // Bisect the time step between the largest stable and the smallest unstable run of each group.
    for _ in 0..plan.spec.refine_dt {
        for (group, (lo, hi)) in brackets(&runs) {
            let template = runs.iter().find(|r| r.group() == group && r.dt_s() == Some(lo)).expect("bracket run");
            let mut settings = template.combination.settings.clone();
            let mid = (lo * hi).sqrt();
            let mid = format!("{mid:.3e}").parse::<f64>().unwrap_or(mid);
            for (k, v) in settings.iter_mut() {
                if k == "dt" {
                    *v = toml::Value::Float(mid);
                }
            }
            let c =
                combination(&plan.text, &settings).map_err(|e| SweepFailure::Spec(format!("{}: {e}", plan.file)))?;
            let dir = opts.out_dir.join(c.folder());
            let mut run = match ctx.run(c, Start::Fresh, &dir, interrupt, false)? {
                Ran::Done(run) => run,
                Ran::Interrupted { label, .. } => return Err(interrupted(label, &runs)),
            };
            run.refined = true;
            on_run(&run, runs.len() + 1, runs.len() + 1);
            runs.push(run);
        }
    }
    finish(&plan, runs, &opts.out_dir)
}

/// The sweep's files from its finished runs: the front deviations, `results.csv`, the charts and, with a `dt`
/// axis, `stability.csv` (what the local sweep writes at its end and `volcano sweep --collect` from a job
/// array's task folders).
pub fn finish(plan: &Plan, mut runs: Vec<SweepRun>, out_dir: &Path) -> Result<SweepOutcome, SweepFailure> {
    let (file, scene, spec, curve) = (&plan.file, &plan.scene, &plan.spec, &plan.curve);
    let results_csv = out_dir.join("results.csv");
    // Front deviation from the reference curve or run, relative to the domain length along the front's axis.
    let domain = |axis: usize| f64::from(scene.domain_max_m[axis] - scene.domain_min_m[axis]);
    let front_axis = front_axis(&runs);
    if let Some(curve) = &curve {
        if let Some(key) = runs.iter().find_map(|r| r.front_key.as_deref())
            && key != curve.stat
        {
            return Err(SweepFailure::Spec(format!(
                "{file}: reference_curve {}: its statistic is `{}`, the runs log `{key}` (the results so far are \
                 in {})",
                spec.reference_curve.as_deref().unwrap_or(""),
                curve.stat,
                results_csv.display()
            )));
        }
        for r in &mut runs {
            let dev = r.fronts.iter().filter_map(|(t, f)| curve.at(*t).map(|c| (f - c).abs())).reduce(f64::max);
            r.front_deviation = front_axis.zip(dev).map(|(axis, d)| d / domain(axis));
        }
    }
    let ref_fronts = runs.iter().find(|r| r.is_reference).map(|r| r.fronts.clone()).unwrap_or_default();
    for r in runs.iter_mut().filter(|_| curve.is_none()) {
        if let (Some(axis), false) = (front_axis, ref_fronts.is_empty() || r.fronts.is_empty()) {
            let dev = r
                .fronts
                .iter()
                .filter_map(|(t, f)| {
                    ref_fronts.iter().find(|(tr, _)| (tr - t).abs() < 1e-9).map(|(_, fr)| (f - fr).abs())
                })
                .fold(0.0, f64::max);
            r.front_deviation = Some(dev / domain(axis));
        }
    }
    write_results(&results_csv, spec, &runs)?;
    let mut charts_out = Vec::new();
    let stem = plan.input.stem();
    let points: Vec<SpeedPoint> = runs
        .iter()
        .filter(|r| r.status == Status::Stable)
        .map(|r| SpeedPoint {
            // The colour says the solver; the label the rest.
            label: short_label(r) + if r.is_reference { " (reference)" } else { "" },
            series: series_of(r),
            wall_per_sim_s: r.wall_per_simulated_s(),
            density_error_mean: r.density_error_mean.unwrap_or(0.0),
            density_error_max: r.density_error_max.unwrap_or(0.0),
            front_deviation: r.front_deviation,
        })
        .collect();
    let unstable = runs.iter().filter(|r| r.status != Status::Stable).count();
    let title =
        format!("{stem}: speed against accuracy ({} stable runs; {unstable} unstable, see stability)", points.len());
    let front = match &spec.reference_curve {
        Some(file) => format!("front: largest deviation from {file}"),
        None => "front: largest deviation from the reference run".to_string(),
    };
    charts_out.extend(charts::speed_accuracy(&points, &title, &front, &out_dir.join("speed_accuracy"))?);
    let has_dt = spec.axes.iter().any(|a| a.key == "dt");
    let (stability, stability_csv) = if has_dt {
        let table = largest_stable(&runs);
        let pts: Vec<StabilityPoint> = runs
            .iter()
            .filter_map(|r| {
                r.dt_s().map(|dt| StabilityPoint { group: r.group(), dt_s: dt, stable: r.status == Status::Stable })
            })
            .collect();
        let title = format!("{stem}: stability of the time step");
        charts_out.extend(charts::stability(&pts, &table, &title, &out_dir.join("stability"))?);
        let path = out_dir.join("stability.csv");
        let rows: Vec<Vec<String>> = table
            .iter()
            .map(|(g, dt)| {
                let smallest_unstable = runs
                    .iter()
                    .filter(|r| r.group() == *g && r.status != Status::Stable)
                    .filter_map(SweepRun::dt_s)
                    .fold(f64::INFINITY, f64::min);
                vec![
                    g.clone(),
                    dt.map_or(String::new(), |d| d.to_string()),
                    if smallest_unstable.is_finite() { smallest_unstable.to_string() } else { String::new() },
                ]
            })
            .collect();
        write_csv(&path, &["group", "largest_stable_dt_s", "smallest_unstable_dt_s"], &rows)
            .map_err(|source| SweepFailure::Io { path: path.clone(), source })?;
        (table, Some(path))
    } else {
        (Vec::new(), None)
    };
    Ok(SweepOutcome { runs, stability, results_csv, stability_csv, charts: charts_out })
}

/// How a run of a combination starts: afresh, or from the checkpoint an interrupted task left with what had been
/// measured up to it.
#[derive(Debug)]
pub(crate) enum Start {
    Fresh,
    Resume { checkpoint: PathBuf, measured: Measured },
}

/// How a run of a combination ended.
#[derive(Debug)]
pub(crate) enum Ran {
    Done(SweepRun),
    /// Stopped by a signal at `step`: what was measured up to there (the state of the checkpoint written then,
    /// when the run was asked to write one).
    Interrupted {
        label: String,
        step: u64,
        measured: Measured,
    },
}

/// Runs and judges one combination.
pub(crate) struct Judge<'a> {
    plan: &'a Plan,
    threads: Option<usize>,
    spacing: f32,
}

impl Judge<'_> {
    /// Runs `c` into `dir` (from `start`); with `checkpoint_on_interrupt` a signal leaves a checkpoint of the last
    /// state in `dir/checkpoints`.
    pub(crate) fn run(
        &self,
        c: Combination,
        start: Start,
        dir: &Path,
        interrupt: &volcano_core::run::Interrupt,
        checkpoint_on_interrupt: bool,
    ) -> Result<Ran, SweepFailure> {
        let spec = &self.plan.spec;
        let input = self.plan.combination_input(&c);
        // NaN is caught by the solvers' density-error reports and the scene's speed limit; the per-stage finite
        // scan (`check_finite` in the scene) stays the scene's choice, so timings compare with other tools.
        let opts = RunOptions {
            out_dir: dir.to_path_buf(),
            threads: self.threads,
            force: true,
            checkpoint_on_interrupt,
            ..Default::default()
        };
        let (result, mut measured) = match start {
            Start::Fresh => {
                let mut measured = Measured::default();
                (crate::run_with(&input, &opts, interrupt, &mut [&mut measured]), measured)
            }
            Start::Resume { checkpoint, mut measured } => {
                // The resumed log starts with the checkpoint's frame again: measured already.
                measured.skip_start = true;
                (crate::resume_with(&checkpoint, &[], &opts, interrupt, &mut [&mut measured]), measured)
            }
        };
        measured.skip_start = false;
        let mut run = SweepRun {
            combination: c,
            status: Status::Stable,
            reason: String::new(),
            steps: 0,
            simulated_s: 0.0,
            wall_s: 0.0,
            iterations_mean: None,
            density_error_mean: None,
            density_error_max: None,
            density_error_mean_peak: None,
            front_deviation: None,
            escaped: 0,
            log_path: opts.out_dir.join("run.mcap"),
            is_reference: false,
            refined: false,
            state_hash: None,
            fronts: Vec::new(),
            front_key: None,
        };
        match result {
            Ok(o) => {
                run.steps = o.pipeline.step_index();
                run.simulated_s = o.time_s;
                run.escaped = escaped(&o.pipeline, self.spacing);
                run.state_hash = Some(o.state_hash);
            }
            Err(RunFailure::Run { source, step, .. }) => {
                run.steps = step;
                run.status = match &source {
                    RunError::Stage { source: StageError::Unstable { .. } | StageError::Escaped { .. }, .. }
                    | RunError::Unstable { .. }
                    | RunError::NonFinite { .. } => Status::Unstable,
                    _ => Status::Failed,
                };
                run.reason = source.to_string();
            }
            Err(RunFailure::Panic { stage, message, step, .. }) => {
                run.steps = step;
                run.status = Status::Failed;
                run.reason = format!("stage `{stage}` panicked: {message}");
            }
            Err(RunFailure::Interrupted { step, .. }) => {
                return Ok(Ran::Interrupted { label: run.combination.label, step, measured });
            }
            Err(e) => return Err(SweepFailure::Run { label: run.combination.label, source: Box::new(e) }),
        }
        // The wall time is the steps' sum (a resumed run's over all its parts).
        measured.apply(&mut run);
        if run.status == Status::Stable {
            if let Some(max) = run.density_error_max.filter(|m| *m > spec.max_density_error) {
                run.status = Status::Unstable;
                run.reason = format!(
                    "max density error {max:.4} above the sweep's max_density_error = {}",
                    spec.max_density_error
                );
            } else if let Some(peak) = run.density_error_mean_peak.filter(|m| *m > spec.mean_density_error) {
                run.status = Status::Unstable;
                run.reason = format!(
                    "the mean density error of a step reached {peak:.4}, above the sweep's mean_density_error = {}",
                    spec.mean_density_error
                );
            } else if spec.check_escape && run.escaped > 0 {
                run.status = Status::Unstable;
                run.reason = format!("{} lava particles escaped the boundary's bounding box", run.escaped);
            }
        }
        Ok(Ran::Done(run))
    }
}

/// What a sweep judges a run by, recorded in memory as the run goes (a sink of the run loop): the solver's
/// iterations and density errors per step, the steps' wall time and the front per frame.
#[derive(Debug, Default, serde::Serialize, serde::Deserialize)]
pub(crate) struct Measured {
    iterations: f64,
    iterations_n: usize,
    mean: f64,
    n: usize,
    max: f64,
    peak: f64,
    wall_s: f64,
    simulated_s: f64,
    fronts: Vec<(f64, f64)>,
    front_key: Option<String>,
    /// Skip the first frame (a resumed run's start, measured before the interrupt).
    #[serde(skip)]
    skip_start: bool,
}

impl Sink for Measured {
    fn on_step(&mut self, _p: &Pipeline, rec: &StepRecord) -> Result<(), SinkError> {
        self.wall_s += rec.wall_s;
        for st in &rec.stages {
            let Some(&m) = st.report.counters.get("density_error_mean") else { continue };
            self.mean += m;
            self.peak = self.peak.max(m);
            self.max = self.max.max(st.report.counters.get("density_error_max").copied().unwrap_or(0.0));
            self.n += 1;
            if let Some(i) = st.report.iterations {
                self.iterations += f64::from(i);
                self.iterations_n += 1;
            }
        }
        self.simulated_s = self.simulated_s.max(rec.time_s);
        Ok(())
    }

    fn on_frame(&mut self, _p: &Pipeline, frame: &mut Frame, _events: &mut Vec<Event>) -> Result<(), SinkError> {
        // The state before an interrupt is not an output frame (the uninterrupted run has none there).
        let resumed_start = self.skip_start && frame.cause == FrameCause::Start;
        if resumed_start || frame.cause == FrameCause::Interrupt {
            return Ok(());
        }
        if let Some((k, v)) = frame.stats.extra.iter().find(|(k, _)| k.starts_with("front_")) {
            self.fronts.push((frame.stats.time_s, *v));
            self.front_key.get_or_insert_with(|| k.clone());
        }
        Ok(())
    }
}

impl Measured {
    fn apply(self, run: &mut SweepRun) {
        run.wall_s = self.wall_s;
        run.simulated_s = run.simulated_s.max(self.simulated_s);
        if self.n > 0 {
            run.density_error_mean = Some(self.mean / self.n as f64);
            run.density_error_max = Some(self.max);
            run.density_error_mean_peak = Some(self.peak);
        }
        if self.iterations_n > 0 {
            run.iterations_mean = Some(self.iterations / self.iterations_n as f64);
        }
        run.fronts = self.fronts;
        run.front_key = self.front_key;
    }
}

/// The sweep's reference curve: `name` relative to the pipeline file's folder (the working folder for a text),
/// at most 16 MiB.
fn reference_curve(input: &PipelineInput, name: &str) -> Result<volcano_io::sweep::ReferenceCurve, SweepFailure> {
    let path = match input {
        PipelineInput::File(p) => p.parent().unwrap_or(std::path::Path::new(".")).join(name),
        PipelineInput::Text { .. } => PathBuf::from(name),
    };
    let io = |source| SweepFailure::Io { path: path.clone(), source };
    let len = std::fs::metadata(&path).map_err(io)?.len();
    if len > 16 << 20 {
        return Err(SweepFailure::Spec(format!(
            "{}: {len} bytes; a reference curve is at most 16 MiB",
            path.display()
        )));
    }
    let text = std::fs::read_to_string(&path).map_err(io)?;
    volcano_io::sweep::ReferenceCurve::parse(&path.display().to_string(), &text).map_err(SweepFailure::Spec)
}

/// The axis (0, 1, 2) of the front statistic the runs log (`front_x_m` ...), if any.
fn front_axis(runs: &[SweepRun]) -> Option<usize> {
    let key = runs.iter().find_map(|r| r.front_key.as_deref())?;
    ["front_x", "front_y", "front_z"].iter().position(|p| key.starts_with(p))
}

/// Lava particles outside the boundary particles' bounding box grown by one spacing.
fn escaped(p: &volcano_core::Pipeline, spacing: f32) -> usize {
    let store = p.store();
    let Ok(b) = store.phase(Phase::Boundary).vec3(attrs::POSITION.name) else { return 0 };
    if b.is_empty() {
        return 0;
    }
    let lo = b.iter().fold(glam::Vec3A::splat(f32::INFINITY), |a, x| a.min(*x)) - spacing;
    let hi = b.iter().fold(glam::Vec3A::splat(f32::NEG_INFINITY), |a, x| a.max(*x)) + spacing;
    store
        .phase(Phase::Lava)
        .vec3(attrs::POSITION.name)
        .map_or(0, |x| x.iter().filter(|v| v.cmplt(lo).any() || v.cmpgt(hi).any()).count())
}

/// A run's label without its solver setting (the chart's colour carries it).
fn short_label(r: &SweepRun) -> String {
    let rest: Vec<String> =
        r.combination.settings.iter().filter(|(k, _)| k != "solver").map(|(k, v)| format!("{k}={}", show(v))).collect();
    if rest.is_empty() { r.combination.label.clone() } else { rest.join(" ") }
}

/// The colour series of a run: its solver if swept, else its group.
fn series_of(r: &SweepRun) -> String {
    r.combination.value("solver").unwrap_or_else(|| r.group())
}

/// Per group: the largest swept dt such that it and every smaller one are stable.
pub fn largest_stable(runs: &[SweepRun]) -> Vec<(String, Option<f64>)> {
    let mut groups: Vec<String> = Vec::new();
    for r in runs {
        if r.dt_s().is_some() && !groups.contains(&r.group()) {
            groups.push(r.group());
        }
    }
    groups
        .into_iter()
        .map(|g| {
            let mut dts: Vec<(f64, bool)> = runs
                .iter()
                .filter(|r| r.group() == g)
                .filter_map(|r| r.dt_s().map(|d| (d, r.status == Status::Stable)))
                .collect();
            dts.sort_by(|a, b| a.0.total_cmp(&b.0));
            let best = dts.iter().take_while(|(_, ok)| *ok).last().map(|(d, _)| *d);
            (g, best)
        })
        .collect()
}

/// Per group with a stable dt below an unstable one: (largest stable, smallest unstable above it).
fn brackets(runs: &[SweepRun]) -> Vec<(String, (f64, f64))> {
    largest_stable(runs)
        .into_iter()
        .filter_map(|(g, best)| {
            let lo = best?;
            let hi = runs
                .iter()
                .filter(|r| r.group() == g && r.status != Status::Stable)
                .filter_map(SweepRun::dt_s)
                .filter(|d| *d > lo)
                .fold(f64::INFINITY, f64::min);
            (hi.is_finite() && hi / lo > 1.05).then_some((g, (lo, hi)))
        })
        .collect()
}

/// Writes `results.csv`: one row per run.
fn write_results(path: &Path, spec: &SweepSpec, runs: &[SweepRun]) -> Result<(), SweepFailure> {
    let keys: Vec<&str> = spec.axes.iter().map(|a| a.key.as_str()).collect();
    let mut header = vec!["label"];
    header.extend(&keys);
    header.extend([
        "status",
        "reference",
        "refined",
        "steps",
        "simulated_s",
        "wall_s",
        "wall_per_simulated_s",
        "iterations_mean",
        "density_error_mean",
        "density_error_max",
        "front_deviation",
        "escaped",
        "state_hash",
        "reason",
        "notes",
        "log",
    ]);
    let opt = |v: Option<f64>| v.map_or(String::new(), |x| format!("{x:.6e}"));
    let rows: Vec<Vec<String>> = runs
        .iter()
        .map(|r| {
            let mut row = vec![r.combination.label.clone()];
            row.extend(keys.iter().map(|k| r.combination.value(k).unwrap_or_default()));
            row.extend([
                r.status.name().to_string(),
                r.is_reference.to_string(),
                r.refined.to_string(),
                r.steps.to_string(),
                format!("{:.6}", r.simulated_s),
                format!("{:.4}", r.wall_s),
                format!("{:.4}", r.wall_per_simulated_s()),
                r.iterations_mean.map_or(String::new(), |x| format!("{x:.2}")),
                opt(r.density_error_mean),
                opt(r.density_error_max),
                opt(r.front_deviation),
                r.escaped.to_string(),
                r.state_hash.map_or(String::new(), |h| format!("{h:#018x}")),
                r.reason.clone(),
                r.combination.notes.join("; "),
                r.log_path.display().to_string(),
            ]);
            row
        })
        .collect();
    write_csv(path, &header, &rows).map_err(|source| SweepFailure::Io { path: path.to_path_buf(), source })
}

/// The results as a text table for the terminal.
pub fn results_table(o: &SweepOutcome) -> String {
    let mut s = format!(
        "{:<44} {:>9} {:>7} {:>10} {:>7} {:>10} {:>10} {:>9}\n",
        "configuration", "status", "steps", "wall/sim", "iters", "rho err", "rho max", "front"
    );
    for r in &o.runs {
        let f = |v: Option<f64>, p: usize| v.map_or("-".to_string(), |x| format!("{x:.p$e}"));
        s += &format!(
            "{:<44} {:>9} {:>7} {:>10.3} {:>7} {:>10} {:>10} {:>9}\n",
            format!("{}{}", r.combination.label, if r.is_reference { " (ref)" } else { "" }),
            r.status.name(),
            r.steps,
            r.wall_per_simulated_s(),
            r.iterations_mean.map_or("-".to_string(), |x| format!("{x:.1}")),
            f(r.density_error_mean, 2),
            f(r.density_error_max, 2),
            r.front_deviation.map_or("-".to_string(), |x| format!("{:.2}%", 100.0 * x)),
        );
        if r.status != Status::Stable {
            s += &format!("    {}: {}\n", r.status.name(), r.reason.lines().next().unwrap_or(""));
        }
    }
    if !o.stability.is_empty() {
        s += "\nlargest stable time step per group:\n";
        for (g, dt) in &o.stability {
            s += &format!("  {g:<42} {}\n", dt.map_or("none of the swept steps".to_string(), |d| format!("{d:.3e} s")));
        }
    }
    s
}
