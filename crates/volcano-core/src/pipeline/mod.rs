//! A built pipeline: scene, initial particles, stages in schedule order, and the step loop.
//!
//! The pipeline (not each stage) times every stage, zeroes accumulated attributes at the start of a step,
//! optionally scans the columns a stage wrote for non-finite values and blames that stage, and applies queued
//! emission and deletion at the step boundary.
//!
//! The code is split by concern: [`build`] (validation, initial particles, schedule, allocation, overlap checks),
//! [`step`] (the time step policy, stepping and frame stages) and [`state`] (checkpoint state and the state hash).

mod build;
mod state;
mod step;
mod subcycle;

pub use build::{example_stage, providers_of};
pub use state::{RunState, SavedPhase, SavedPhaseRef, StageState};
pub use subcycle::{MAX_SUBSTEPS, SubcycleError};

use std::sync::Arc;

use rand_pcg::Pcg64Mcg;
use serde::Serialize;
use thiserror::Error;

use crate::access::{AccessGuard, Undeclared};
use crate::attr::{AttrDef, attrs};
use crate::block::Block;
use crate::phase::Phase;
use crate::scene::{SceneConfig, SceneProblem};
use crate::schedule::{Schedule, ScheduleError};
use crate::stage::{ParamProblem, Resources, SetupContext, Stage, StageError, StageReport};
use crate::stats::SceneStats;
use crate::store::{Changes, ParticleStore, StoreError};

/// A stage with its pipeline-level settings.
#[derive(Debug)]
pub struct StageEntry {
    /// Unique name in the pipeline (defaults to the type name).
    pub name: String,
    /// Stages this one must run after, besides data dependencies.
    pub after: Vec<String>,
    pub stage: Box<dyn Stage>,
}

impl StageEntry {
    pub fn type_name(&self) -> &'static str {
        self.stage.typetag_name()
    }
}

/// Everything a pipeline file describes, already deserialized.
#[derive(Debug)]
pub struct PipelineSpec {
    pub scene: SceneConfig,
    pub blocks: Vec<Box<dyn Block>>,
    pub stages: Vec<StageEntry>,
}

/// Why a pipeline could not be built. Indices refer to file order of `[[block]]` and `[[stage]]`.
#[derive(Debug, Error)]
pub enum BuildError {
    #[error("scene.{}: {} (value {})", .0.key, .0.message, .0.value)]
    Scene(SceneProblem),
    #[error("block {index}: {}: {} (value {})", .problem.key, .problem.message, .problem.value)]
    Block { index: usize, problem: ParamProblem },
    #[error("block {index}: particle at {position:?} m lies outside the domain {min:?}..{max:?} m")]
    OutsideDomain { index: usize, position: [f32; 3], min: [f32; 3], max: [f32; 3] },
    #[error("blocks {first} and {second} overlap: {what}")]
    Overlap { first: usize, second: usize, what: String },
    #[error("stage `{stage}`: {}: {} (value {})", .problem.key, .problem.message, .problem.value)]
    StageParam { stage: String, index: usize, problem: ParamProblem },
    #[error(transparent)]
    Schedule(#[from] ScheduleError),
    #[error("stage `{stage}`: {source}")]
    Store { stage: String, source: StoreError },
    #[error("stage `{stage}` failed to prepare: {source}")]
    Prepare { stage: String, source: StageError },
    #[error("scene.time_step.subcycle: {0}")]
    Subcycle(#[from] SubcycleError),
    #[error("cannot start {threads} worker threads: {message}")]
    Threads { threads: usize, message: String },
    /// The estimate before anything is allocated exceeds the budget; `block` or `stage` (indices) is the
    /// largest contributor.
    #[error(
        "the run would need {}, over the memory budget of {} ({largest}); use a coarser scene.spacing_m or smaller blocks and emitters, or raise the budget with --memory-limit",
        gib_text(*.estimate_bytes), gib_text(*.limit_bytes)
    )]
    Memory { estimate_bytes: u64, limit_bytes: u64, largest: String, block: Option<usize>, stage: Option<usize> },
}

/// `about 3.12 GiB`, or what u64::MAX stands for (a count beyond any machine).
fn gib_text(bytes: u64) -> String {
    if bytes == u64::MAX {
        "more than any machine has".into()
    } else {
        format!("about {:.2} GiB", bytes as f64 / 1073741824.0)
    }
}

/// Why a run stopped early.
#[derive(Debug, Error)]
pub enum RunError {
    #[error("stage `{stage}` failed at step {step} (t = {time_s:.6} s): {source}")]
    Stage { stage: String, step: u64, time_s: f64, source: StageError },
    #[error(
        "non-finite value after stage `{stage}` at step {step}: {phase}.{attribute} of particle id {particle_id} (row {index}) is {value}"
    )]
    NonFinite {
        stage: String,
        step: u64,
        phase: Phase,
        attribute: String,
        particle_id: u32,
        index: usize,
        value: String,
    },
    #[error(
        "unstable at step {step} (t = {time_s:.6} s): {quantity} = {value} exceeds scene.max_speed_m_s = {limit} at the end of the step: {fastest}; the last stage to write the velocity was `{stage}` (it may only have carried a speed that a force or pressure stage gave); reduce the time step (or the CFL number) or raise the limit"
    )]
    Unstable {
        stage: String,
        step: u64,
        time_s: f64,
        quantity: String,
        value: f64,
        limit: f64,
        /// The fastest particle: phase, id, position and what this step's accelerations gave it.
        fastest: String,
    },
    #[error("{source} (step {step}, t = {time_s:.6} s)")]
    Undeclared { step: u64, time_s: f64, source: Undeclared },
    #[error("applying emission/deletion after step {step}: {source}")]
    Changes { step: u64, source: StoreError },
    #[error(
        "every lava particle is gone after step {step} (t = {time_s:.6} s): the last {deleted} were deleted (left the domain, or their lifetime ended); the run would go on simulating nothing. Enlarge the domain, or set scene.may_lose_all_lava = true if the scene means it"
    )]
    FluidGone { step: u64, time_s: f64, deleted: usize },
}

/// Why a saved state could not be restored into a pipeline.
#[derive(Debug, Error)]
pub enum RestoreFailure {
    #[error(transparent)]
    Store(#[from] crate::store::RestoreError),
    #[error("the checkpoint has no state for stage `{0}` (it was saved by another pipeline)")]
    MissingStage(String),
    #[error("the checkpoint has state for stage `{0}`, which this pipeline does not have")]
    UnknownStage(String),
    #[error("stage `{stage}`: {source}")]
    Stage { stage: String, source: StageError },
}

/// Timing and report of one stage in one step.
#[derive(Clone, Debug, Serialize)]
pub struct StageTiming {
    pub name: String,
    pub wall_s: f64,
    #[serde(flatten)]
    pub report: StageReport,
}

/// What happened in one step.
#[derive(Clone, Debug, Serialize)]
pub struct StepRecord {
    pub step: u64,
    /// Simulated time at the end of the step, s.
    pub time_s: f64,
    pub dt_s: f32,
    /// Attempts of this step that a stage sent back as too long ([`crate::StepVerdict::Retry`]); their stage
    /// times are added into `stages`.
    #[serde(skip_serializing_if = "is_zero")]
    pub retries: u32,
    pub wall_s: f64,
    pub inserted: usize,
    pub removed: usize,
    pub stages: Vec<StageTiming>,
}

fn is_zero(n: &u32) -> bool {
    *n == 0
}

/// What the frame stages produced at one output frame.
#[derive(Clone, Debug)]
pub struct FrameRecord {
    pub time_s: f64,
    pub step: u64,
    pub stages: Vec<StageTiming>,
    pub artifacts: Vec<crate::artifact::Artifact>,
}

#[derive(Debug)]
struct Slot {
    entry: StageEntry,
    /// Written or accumulated attributes, scanned by the finite check.
    written: Vec<(Phase, AttrDef)>,
    rng: Pcg64Mcg,
    /// The stage's declared accesses, armed on the store and the resources while it prepares and runs.
    guard: Arc<AccessGuard>,
}

impl Slot {
    /// Runs `f` with the stage's access guard armed on the store and the resources (disarmed again even when
    /// `f` panics); a lookup outside the declarations, swallowed by the stage or not, is the error.
    fn guarded<T>(
        &mut self,
        store: &mut ParticleStore,
        resources: &mut Resources,
        f: impl FnOnce(&mut Self, &mut ParticleStore, &mut Resources) -> T,
    ) -> Result<T, Undeclared> {
        store.set_guard(Some(&self.guard));
        resources.set_guard(Some(&self.guard));
        let out = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(self, store, resources)));
        store.set_guard(None);
        resources.set_guard(None);
        let out = out.unwrap_or_else(|panic| std::panic::resume_unwind(panic));
        match self.guard.take_violation() {
            Some(v) => Err(v),
            None => Ok(out),
        }
    }

    /// The stage's `prepare`, guarded, in the pipeline's thread pool; returns its timing.
    fn prepare(
        &mut self,
        store: &mut ParticleStore,
        resources: &mut Resources,
        scene: &SceneConfig,
        pool: &rayon::ThreadPool,
    ) -> Result<StageTiming, StageError> {
        let start = std::time::Instant::now();
        self.guarded(store, resources, |slot, store, resources| {
            let mut ctx = SetupContext { store, resources, scene };
            pool.install(|| slot.entry.stage.prepare(&mut ctx))
        })
        .map_err(StageError::Undeclared)??;
        let wall_s = start.elapsed().as_secs_f64();
        Ok(StageTiming { name: self.entry.name.clone(), wall_s, report: StageReport::default() })
    }
}

/// A runnable pipeline.
#[derive(Debug)]
pub struct Pipeline {
    scene: SceneConfig,
    store: ParticleStore,
    changes: Changes,
    resources: Resources,
    slots: Vec<Slot>,
    schedule: Schedule,
    pool: rayon::ThreadPool,
    time_s: f64,
    step: u64,
    /// Force the finite check on (in addition to `scene.check_finite`).
    pub check_finite: bool,
    /// A time the next steps must land on exactly (the next output frame), s.
    pub stop_at_s: Option<f64>,
    /// The stage running now (so a caller that catches a panic can name it).
    current: Option<usize>,
    /// Each stage's `prepare` (static grids, volumes, caches), timed: the one-off setup, kept apart from the steps.
    setup: Vec<StageTiming>,
    /// The limit on the next steps a retried step left ([`crate::StepVerdict`]), s; checkpointed.
    dt_limit_s: Option<f32>,
    /// The checkpointed columns step stages write: what a retried step goes back to.
    step_state: Vec<(Phase, &'static str)>,
    /// Whether a stage may ask for a retry (then each step starts with a copy of `step_state`).
    retries: bool,
    /// The stages that run in substeps of their own (`time_step.subcycle`), if any.
    subcycle: Option<subcycle::Subcycle>,
}

/// The growth per step of a limit a retried step left, while no stage says the step was hard: 10 %, back from
/// half in 8 steps.
pub const STEP_LIMIT_GROWTH: f32 = 1.1;

/// FNV-1a 64, streamed.
struct Fnv(u64);

impl Fnv {
    fn write(&mut self, bytes: &[u8]) {
        self.0 = bytes.iter().fold(self.0, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3));
    }
}

/// The largest particle count of a phase an estimate works with (2^36, beyond the 2^32 ids a phase can have).
pub const MAX_ESTIMATED_PARTICLES: u64 = 1 << 36;

/// The estimate of a run of `stages` that starts at `from_s` with `particles` per phase of `per_particle` bytes
/// each (ids and columns) and a boundary spanning `boundary_extent`: the peak counts add what every emitter can
/// insert from then on ([`crate::memory::Inserted::peak`]).
/// The built pipeline's [`Pipeline::memory_estimate`] and the budget checked before a build allocates use it.
pub(crate) fn estimate(
    scene: &SceneConfig,
    stages: &[&StageEntry],
    from_s: f64,
    particles: [u64; 3],
    per_particle: [u64; 3],
    boundary_extent: [f32; 3],
) -> crate::memory::MemoryEstimate {
    use crate::memory::{Inserted, MemoryInputs, MemoryItem};
    let peak = Inserted::peak(particles, stages.iter().filter_map(|s| s.stage.max_inserted(scene, from_s)));
    // Counts beyond the u32 ids are refused anyway; capped here so that no stage's arithmetic (counts times
    // bytes times neighbours) can overflow and wrap to a small estimate.
    let peak = peak.map(|p| p.min(MAX_ESTIMATED_PARTICLES));
    let full = crate::kernel::lattice_neighbourhood(scene.support_m(), scene.spacing_m).len() as u64;
    let column_max = column_bounds(scene, stages);
    let inputs = MemoryInputs { scene, peak, full_neighbourhood: full, boundary_extent, column_max: &column_max };
    let mut items: Vec<MemoryItem> = Phase::ALL
        .iter()
        .filter(|&&ph| peak[ph.index()] > 0)
        .map(|&ph| MemoryItem {
            what: format!("{} columns", ph.name()),
            bytes: per_particle[ph.index()].saturating_mul(peak[ph.index()]),
            resident: true,
            shared: false,
        })
        .collect();
    let mut shared = std::collections::BTreeSet::new();
    for s in stages {
        items.extend(s.stage.memory(&inputs).into_iter().filter(|i| !i.shared || shared.insert(i.what.clone())).map(
            |mut i| {
                i.what = format!("{} {}", s.name, i.what);
                i
            },
        ));
    }
    if stages.iter().any(|s| s.stage.retries_steps()) {
        let state = step_state(stages.iter().map(|s| (s.stage.cadence(), s.stage.accesses())));
        let bytes = state
            .iter()
            .map(|&(ph, a)| peak[ph.index()].saturating_mul(crate::memory::kind_bytes(a.kind)))
            .fold(0u64, u64::saturating_add);
        items.push(MemoryItem::resident("step start copy (retries)", bytes));
    }
    crate::memory::MemoryEstimate { peak, items }
}

/// The checkpointed attributes that step stages write or accumulate, once each, in stage order: what a step
/// changes of the state, and what a retried step restores.
pub(crate) fn step_state(
    stages: impl IntoIterator<Item = (crate::stage::Cadence, Vec<crate::stage::Access>)>,
) -> Vec<(Phase, AttrDef)> {
    use crate::stage::{Mode, Target};
    let mut out: Vec<(Phase, AttrDef)> = Vec::new();
    for (cadence, accesses) in stages {
        if cadence != crate::stage::Cadence::Step {
            continue;
        }
        for a in accesses {
            if let Target::Attr { phase, attr } = a.target
                && matches!(a.mode, Mode::Write | Mode::Accumulate)
                && attr.checkpoint
                && !out.iter().any(|(p, d)| *p == phase && d.name == attr.name)
            {
                out.push((phase, attr));
            }
        }
    }
    out
}

/// The largest value of every column the stages write: the largest any writer names, or none where one writer
/// names no bound or adds into it (a bound on what it adds is none on the sum).
fn column_bounds(scene: &SceneConfig, stages: &[&StageEntry]) -> Vec<crate::memory::ColumnMax> {
    use crate::stage::{Mode, Target};
    let mut out: Vec<crate::memory::ColumnMax> = Vec::new();
    for s in stages {
        let named = s.stage.column_max(scene);
        for a in s.stage.accesses() {
            let Target::Attr { phase, attr } = a.target else { continue };
            if !matches!(a.mode, Mode::Write | Mode::Accumulate | Mode::Emit) {
                continue;
            }
            let max = named
                .iter()
                .find(|&&(p, n, _)| p == phase && n == attr.name && a.mode != Mode::Accumulate)
                .map(|&(_, _, m)| m);
            match out.iter_mut().find(|c| c.phase == phase && c.attr == attr.name) {
                Some(c) => c.max = c.max.zip(max).map(|(a, b)| a.max(b)),
                None => out.push(crate::memory::ColumnMax { phase, attr: attr.name, max }),
            }
        }
    }
    out
}

/// FNV-1a, to derive each stage's random stream from the seed and its name.
fn name_hash(name: &str) -> u64 {
    let mut h = Fnv(0xcbf2_9ce4_8422_2325);
    h.write(name.as_bytes());
    h.0
}

impl Pipeline {
    pub fn scene(&self) -> &SceneConfig {
        &self.scene
    }
    pub fn store(&self) -> &ParticleStore {
        &self.store
    }
    pub fn store_mut(&mut self) -> &mut ParticleStore {
        &mut self.store
    }
    pub fn schedule(&self) -> &Schedule {
        &self.schedule
    }
    pub fn time_s(&self) -> f64 {
        self.time_s
    }
    pub fn step_index(&self) -> u64 {
        self.step
    }
    pub fn threads(&self) -> usize {
        self.pool.current_num_threads()
    }
    pub fn resources(&self) -> &Resources {
        &self.resources
    }

    /// The wall time of each stage's `prepare` (in schedule order) when the pipeline was built or last restored:
    /// the one-off setup (a static mountain's grid and volumes), which is not part of any step.
    pub fn setup_timings(&self) -> &[StageTiming] {
        &self.setup
    }

    /// The name of the stage that is running (set during [`Pipeline::step`]; after a panic it names the stage
    /// that panicked).
    pub fn current_stage(&self) -> Option<&str> {
        self.current.map(|i| self.slots[i].entry.name.as_str())
    }

    /// Stage names in execution order.
    pub fn stage_names(&self) -> Vec<&str> {
        self.schedule.order.iter().map(|&i| self.slots[i].entry.name.as_str()).collect()
    }

    /// The stage entries in file order.
    pub fn stages(&self) -> impl Iterator<Item = &StageEntry> {
        self.slots.iter().map(|s| &s.entry)
    }

    /// The estimated peak memory of the run from its current time on (see [`crate::memory`]): the store's
    /// columns at the peak counts (the particles now plus what every emitter can still add: a resumed run counts
    /// only the rest of its pulses) and each stage's own estimate.
    pub fn memory_estimate(&self) -> crate::memory::MemoryEstimate {
        let boundary_extent =
            self.store.phase(Phase::Boundary).vec3(attrs::POSITION.name).ok().filter(|x| !x.is_empty()).map_or(
                [0.0; 3],
                |x| {
                    let (lo, hi) =
                        x.iter().fold((glam::Vec3A::splat(f32::MAX), glam::Vec3A::splat(f32::MIN)), |(lo, hi), p| {
                            (lo.min(*p), hi.max(*p))
                        });
                    (hi - lo).to_array()
                },
            );
        let particles = Phase::ALL.map(|ph| self.store.phase(ph).len() as u64);
        // Ids (u32) and every allocated column.
        let per_particle = Phase::ALL
            .map(|ph| 4 + self.store.phase(ph).defs().iter().map(|d| crate::memory::kind_bytes(d.kind)).sum::<u64>());
        let entries: Vec<&StageEntry> = self.stages().collect();
        estimate(&self.scene, &entries, self.time_s, particles, per_particle, boundary_extent)
    }

    /// True once the simulated time has reached the scene's end time.
    pub fn finished(&self) -> bool {
        self.time_s >= self.scene.end_time_s - 1e-12
    }

    /// The phase whose substeps stage `index` (file order) runs in (`time_step.subcycle`), if it does.
    pub fn subcycled(&self, index: usize) -> Option<Phase> {
        self.subcycle.as_ref().filter(|s| s.member.get(index) == Some(&true)).map(|s| s.phase)
    }

    /// Fastest moving particle of the phases that move (lava, smoke), m/s.
    pub fn max_speed(&self) -> f32 {
        self.max_speed_except(None)
    }

    /// [`Pipeline::max_speed`] without the particles of `skip` (a phase on its own substeps).
    pub fn max_speed_except(&self, skip: Option<Phase>) -> f32 {
        [Phase::Lava, Phase::Smoke]
            .iter()
            .filter(|&&ph| Some(ph) != skip)
            .filter_map(|&ph| self.store.phase(ph).vec3(attrs::VELOCITY.name).ok())
            .flat_map(|v| v.iter().map(|x| x.length()))
            .fold(0.0f32, f32::max)
    }

    /// Scene statistics of the current state, with the statistics the stages contribute (each stage's
    /// `frame_stats` with its access guard armed, like its steps).
    pub fn stats(&mut self) -> Result<SceneStats, RunError> {
        let mut s = SceneStats::compute(&self.store, &self.scene, self.time_s, self.step);
        let Pipeline { slots, store, resources, scene, time_s, step, .. } = self;
        for slot in slots.iter_mut() {
            let extra = slot
                .guarded(store, resources, |slot, store, _| slot.entry.stage.frame_stats(store, scene))
                .map_err(|source| RunError::Undeclared { step: *step, time_s: *time_s, source })?;
            s.extra.extend(extra);
        }
        Ok(s)
    }
}
