//! A built pipeline: scene, initial particles, stages in schedule order, and the step loop.
//!
//! The pipeline (not each stage) times every stage, zeroes accumulated attributes at the start of a step,
//! optionally scans the columns a stage wrote for non-finite values and blames that stage, and applies queued
//! emission and deletion at the step boundary.

use std::collections::BTreeSet;
use std::time::Instant;

use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use serde::Serialize;
use thiserror::Error;

use crate::attr::{AttrDef, attrs};
use crate::block::Block;
use crate::phase::Phase;
use crate::scene::{SceneConfig, SceneProblem, TimeStepPolicy};
use crate::schedule::{self, Schedule, ScheduleError, StageNode};
use crate::stage::{
    Cadence, Mode, ParamProblem, Resources, SetupContext, Stage, StageError, StageReport, StepContext, Target,
};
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
    #[error("cannot start {threads} worker threads: {message}")]
    Threads { threads: usize, message: String },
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
        "unstable at step {step} (t = {time_s:.6} s): {quantity} = {value} exceeds scene.max_speed_m_s = {limit} after stage `{stage}`, which last wrote the velocity; reduce the time step (or the CFL number) or raise the limit"
    )]
    Unstable { stage: String, step: u64, time_s: f64, quantity: String, value: f64, limit: f64 },
    #[error("applying emission/deletion after step {step}: {source}")]
    Changes { step: u64, source: StoreError },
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

/// The run state a checkpoint saves besides the particles: the clock and, per stage, its random stream and
/// hidden state ([`Stage::save_state`]).
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct RunState {
    pub time_s: f64,
    pub step: u64,
    pub stages: Vec<StageState>,
}

/// One stage's part of a [`RunState`].
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct StageState {
    pub name: String,
    pub rng: Pcg64Mcg,
    #[serde(default)]
    pub state: serde_json::Value,
}

/// The saved particles of one phase: ids, id counter and the checkpointed columns.
#[derive(Clone, Debug)]
pub struct SavedPhase {
    pub phase: Phase,
    pub ids: Vec<u32>,
    pub next_id: u32,
    pub columns: Vec<(String, crate::column::Column)>,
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
    pub wall_s: f64,
    pub inserted: usize,
    pub removed: usize,
    pub stages: Vec<StageTiming>,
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
}

/// FNV-1a 64, streamed.
struct Fnv(u64);

impl Fnv {
    fn write(&mut self, bytes: &[u8]) {
        self.0 = bytes.iter().fold(self.0, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3));
    }
}

/// FNV-1a, to derive each stage's random stream from the seed and its name.
fn name_hash(name: &str) -> u64 {
    let mut h = Fnv(0xcbf2_9ce4_8422_2325);
    h.write(name.as_bytes());
    h.0
}

/// Stage types (from their registered examples) that write or accumulate `target`.
pub fn providers_of(target: &Target) -> Vec<String> {
    crate::stage::stage_infos()
        .into_iter()
        .filter(|info| {
            example_stage(info)
                .is_some_and(|s| s.accesses().iter().any(|a| a.mode != Mode::Read && a.target.key() == target.key()))
        })
        .map(|info| info.type_name.to_string())
        .collect()
}

/// The stage built from a registered example, if the example deserializes.
pub fn example_stage(info: &crate::stage::StageInfo) -> Option<Box<dyn Stage>> {
    let text = format!("type = \"{}\"\n{}", info.type_name, info.example);
    toml::from_str::<Box<dyn Stage>>(&text).ok()
}

impl Pipeline {
    /// Validates the spec, generates the initial particles, builds the schedule, allocates columns and
    /// prepares every stage. `threads` overrides `scene.threads` when given.
    pub fn build(spec: PipelineSpec, threads: Option<usize>) -> Result<Self, BuildError> {
        let PipelineSpec { scene, blocks, stages } = spec;
        if let Some(p) = scene.validate().into_iter().next() {
            return Err(BuildError::Scene(p));
        }
        for (index, b) in blocks.iter().enumerate() {
            if let Some(problem) = b.validate(&scene).into_iter().next() {
                return Err(BuildError::Block { index, problem });
            }
        }
        for (index, s) in stages.iter().enumerate() {
            if let Some(problem) = s.stage.validate(&scene).into_iter().next() {
                return Err(BuildError::StageParam { stage: s.name.clone(), index, problem });
            }
        }

        // Initial particles.
        let mut store = ParticleStore::new();
        let mut initialised = BTreeSet::new();
        let mut ranges = Vec::new();
        let domain = scene.domain();
        for (index, b) in blocks.iter().enumerate() {
            let (phase, defs) = b.initialises();
            for d in &defs {
                store
                    .phase_mut(phase)
                    .ensure(d)
                    .map_err(|source| BuildError::Store { stage: format!("block {index}"), source })?;
                initialised.insert((phase, d.name.to_string()));
            }
            let range = b
                .generate(&scene, &mut store)
                .map_err(|source| BuildError::Store { stage: format!("block {index}"), source })?;
            let x = store
                .phase(phase)
                .vec3(attrs::POSITION.name)
                .map_err(|source| BuildError::Store { stage: format!("block {index}"), source })?;
            if let Some(p) = x[range.clone()].iter().find(|p| !domain.contains(**p)) {
                return Err(BuildError::OutsideDomain {
                    index,
                    position: p.to_array(),
                    min: scene.domain_min_m,
                    max: scene.domain_max_m,
                });
            }
            ranges.push((phase, range));
        }
        check_overlaps(&scene, &blocks, &ranges, &store)?;
        if scene.reorder_every_steps > 0 {
            for ph in Phase::ALL {
                crate::reorder::reorder_by_cell(store.phase_mut(ph), scene.domain().min, scene.support_m());
            }
        }

        // Schedule.
        let nodes: Vec<StageNode> = stages
            .iter()
            .map(|s| StageNode {
                name: s.name.clone(),
                type_name: s.type_name().to_string(),
                accesses: s.stage.accesses(),
                after: s.after.clone(),
            })
            .collect();
        let schedule = schedule::build(&nodes, &initialised, scene.ambiguity, &providers_of)?;

        // Allocate every written or accumulated column.
        let mut slots = Vec::with_capacity(stages.len());
        for (entry, node) in stages.into_iter().zip(&nodes) {
            let mut written = Vec::new();
            for a in &node.accesses {
                if let Target::Attr { phase, attr } = a.target {
                    if matches!(a.mode, Mode::Write | Mode::Accumulate) {
                        written.push((phase, attr));
                    }
                    // Reads of initialised attributes have them; writes allocate; reads of attributes a later
                    // stage writes need the column too.
                    store
                        .phase_mut(phase)
                        .ensure(&attr)
                        .map_err(|source| BuildError::Store { stage: entry.name.clone(), source })?;
                }
            }
            let rng = Pcg64Mcg::seed_from_u64(scene.seed ^ name_hash(&entry.name));
            slots.push(Slot { entry, written, rng });
        }

        let threads = threads.unwrap_or(scene.threads);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map_err(|e| BuildError::Threads { threads, message: e.to_string() })?;
        let mut p = Pipeline {
            scene,
            store,
            changes: Changes::default(),
            resources: Resources::default(),
            slots,
            schedule,
            pool,
            time_s: 0.0,
            step: 0,
            check_finite: false,
            stop_at_s: None,
            current: None,
        };
        let Pipeline { slots, store, resources, scene, pool, schedule, .. } = &mut p;
        for &i in &schedule.order {
            let slot = &mut slots[i];
            let mut ctx = SetupContext { store, resources, scene };
            pool.install(|| slot.entry.stage.prepare(&mut ctx))
                .map_err(|source| BuildError::Prepare { stage: slot.entry.name.clone(), source })?;
        }
        Ok(p)
    }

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

    /// True once the simulated time has reached the scene's end time.
    pub fn finished(&self) -> bool {
        self.time_s >= self.scene.end_time_s - 1e-12
    }

    /// Fastest moving particle of the phases that move (lava, smoke), m/s.
    pub fn max_speed(&self) -> f32 {
        [Phase::Lava, Phase::Smoke]
            .iter()
            .filter_map(|&ph| self.store.phase(ph).vec3(attrs::VELOCITY.name).ok())
            .flat_map(|v| v.iter().map(|x| x.length()))
            .fold(0.0f32, f32::max)
    }

    /// The time step of the next step from the scene's policy, shortened so that no step passes the end time
    /// or [`Pipeline::stop_at_s`] (output frames land on their times exactly). When the stop is less than two
    /// steps away, the remaining interval is split evenly instead of leaving a sliver of a step. Returns the
    /// step and, when it lands on a stop, that time (the clock is set to it exactly).
    pub fn next_dt(&self) -> (f32, Option<f64>) {
        let dt = match self.scene.time_step {
            TimeStepPolicy::Fixed { dt_s } => dt_s,
            TimeStepPolicy::Cfl { cfl, min_dt_s, max_dt_s } => {
                let v = self.max_speed();
                let dt = if v > 0.0 { cfl * self.scene.spacing_m / v } else { max_dt_s };
                dt.clamp(min_dt_s, max_dt_s)
            }
        };
        let stop = self.stop_at_s.map_or(self.scene.end_time_s, |t| t.min(self.scene.end_time_s));
        let left = stop - self.time_s;
        let d = f64::from(dt);
        if left <= 0.0 {
            (dt, None)
        } else if left <= d * (1.0 + 1e-6) {
            (left as f32, Some(stop))
        } else if left < 2.0 * d {
            ((left / 2.0) as f32, None)
        } else {
            (dt, None)
        }
    }

    /// Runs one step of every stage in schedule order.
    /// Runs the one stage named `name` on the current state, with the next step's dt, without advancing the
    /// clock or applying emissions and deletions: per-stage benchmarks and diagnostics. Accumulated columns are
    /// not zeroed first.
    pub fn run_stage(&mut self, name: &str) -> Result<StageReport, RunError> {
        let (dt_s, _) = self.next_dt();
        let Pipeline { slots, store, changes, resources, scene, pool, time_s, step, .. } = self;
        let Some(slot) = slots.iter_mut().find(|s| s.entry.name == name) else {
            return Err(RunError::Stage {
                stage: name.to_string(),
                step: *step,
                time_s: *time_s,
                source: StageError::Failed(format!("no stage named `{name}` in this pipeline")),
            });
        };
        let env = Env { store, changes, resources, scene, pool, dt_s, time_s: *time_s, step: *step };
        let report = run_slot(slot, env, &mut Vec::new());
        *changes = Changes::default();
        report
    }

    pub fn step(&mut self) -> Result<StepRecord, RunError> {
        let (dt_s, lands_on) = self.next_dt();
        let t0 = Instant::now();
        for target in &self.schedule.accumulated {
            if let Target::Attr { phase, attr } = target
                && let Ok(c) = self.store.phase_mut(*phase).column_mut(attr.name)
            {
                c.fill_default(attr);
            }
        }
        let check = self.check_finite || self.scene.check_finite;
        let mut timings = Vec::with_capacity(self.slots.len());
        let Pipeline { slots, store, changes, resources, scene, pool, schedule, time_s, step, current, .. } = self;
        let mut artifacts = Vec::new();
        for &i in &schedule.order {
            let slot = &mut slots[i];
            if slot.entry.stage.cadence() != Cadence::Step {
                continue;
            }
            *current = Some(i);
            let start = Instant::now();
            let env = Env { store, changes, resources, scene, pool, dt_s, time_s: *time_s, step: *step };
            let report = run_slot(slot, env, &mut artifacts)?;
            let wall_s = start.elapsed().as_secs_f64();
            if check {
                for (phase, attr) in &slot.written {
                    let p = store.phase(*phase);
                    if let Ok(col) = p.column(attr.name)
                        && let Some((index, value)) = pool.install(|| col.first_non_finite())
                    {
                        return Err(RunError::NonFinite {
                            stage: slot.entry.name.clone(),
                            step: *step,
                            phase: *phase,
                            attribute: attr.name.to_string(),
                            particle_id: p.ids()[index],
                            index,
                            value,
                        });
                    }
                }
            }
            timings.push(StageTiming { name: slot.entry.name.clone(), wall_s, report });
        }
        *current = None;
        if let Some(limit) = scene.max_speed_m_s {
            let v = max_speed_nan(store);
            if v.is_nan() || v > limit {
                let stage = schedule
                    .order
                    .iter()
                    .rev()
                    .map(|&k| &slots[k])
                    .find(|s| s.written.iter().any(|(ph, a)| *ph != Phase::Boundary && a.name == attrs::VELOCITY.name))
                    .map_or_else(|| "(none)".to_string(), |s| s.entry.name.clone());
                return Err(RunError::Unstable {
                    stage,
                    step: *step,
                    time_s: *time_s,
                    quantity: "max speed (m/s)".into(),
                    value: f64::from(v),
                    limit: f64::from(limit),
                });
            }
        }
        let (removed, inserted) =
            store.apply_changes(changes).map_err(|source| RunError::Changes { step: *step, source })?;
        *time_s = lands_on.unwrap_or(*time_s + f64::from(dt_s));
        *step += 1;
        let every = u64::from(scene.reorder_every_steps);
        if every > 0 && *step % every == 0 {
            let (origin, cell) = (scene.domain().min, scene.support_m());
            pool.install(|| {
                for ph in [Phase::Lava, Phase::Smoke] {
                    crate::reorder::reorder_by_cell(store.phase_mut(ph), origin, cell);
                }
            });
        }
        Ok(StepRecord {
            step: *step,
            time_s: *time_s,
            dt_s,
            wall_s: t0.elapsed().as_secs_f64(),
            inserted,
            removed,
            stages: timings,
        })
    }

    /// Runs the frame stages ([`Cadence::Frame`]: surface extraction, rendering) once, in schedule order, on the
    /// current state, and returns their timings and artifacts. The driver calls it at every output frame. Frame
    /// stages only read particles (they may write resources for each other); emissions they queue are dropped.
    pub fn frame(&mut self) -> Result<FrameRecord, RunError> {
        let Pipeline { slots, store, changes, resources, scene, pool, schedule, time_s, step, current, .. } = self;
        let mut artifacts = Vec::new();
        let mut stages = Vec::new();
        for &i in &schedule.order {
            let slot = &mut slots[i];
            if slot.entry.stage.cadence() != Cadence::Frame {
                continue;
            }
            *current = Some(i);
            let start = Instant::now();
            let first = artifacts.len();
            let env = Env { store, changes, resources, scene, pool, dt_s: 0.0, time_s: *time_s, step: *step };
            let report = run_slot(slot, env, &mut artifacts)?;
            for a in &mut artifacts[first..] {
                a.stage.clone_from(&slot.entry.name);
            }
            stages.push(StageTiming { name: slot.entry.name.clone(), wall_s: start.elapsed().as_secs_f64(), report });
        }
        *current = None;
        *changes = Changes::default();
        Ok(FrameRecord { time_s: *time_s, step: *step, stages, artifacts })
    }

    /// Whether any stage runs per output frame.
    pub fn has_frame_stages(&self) -> bool {
        self.slots.iter().any(|s| s.entry.stage.cadence() == Cadence::Frame)
    }

    /// The clock, random streams and stage states (see [`RunState`]); with [`Pipeline::saved_phases`] it is a
    /// checkpoint.
    pub fn run_state(&self) -> RunState {
        RunState {
            time_s: self.time_s,
            step: self.step,
            stages: self
                .slots
                .iter()
                .map(|s| StageState {
                    name: s.entry.name.clone(),
                    rng: s.rng.clone(),
                    state: s.entry.stage.save_state(),
                })
                .collect(),
        }
    }

    /// The checkpointed columns of every phase (see [`crate::attr::AttrDef::checkpoint`]).
    pub fn saved_phases(&self) -> Vec<SavedPhase> {
        Phase::ALL
            .iter()
            .map(|&phase| {
                let p = self.store.phase(phase);
                SavedPhase {
                    phase,
                    ids: p.ids().to_vec(),
                    next_id: p.next_id(),
                    columns: p
                        .columns()
                        .filter(|(d, _)| d.checkpoint)
                        .map(|(d, c)| (d.name.to_string(), c.clone()))
                        .collect(),
                }
            })
            .collect()
    }

    /// Continues from a checkpoint: replaces the particles, prepares every stage again on them (caches follow
    /// the restored store), then restores each stage's random stream and hidden state and the clock. The
    /// pipeline must be built from the same pipeline file the checkpoint was written with.
    pub fn restore(&mut self, state: RunState, phases: Vec<SavedPhase>) -> Result<(), RestoreFailure> {
        for s in &state.stages {
            if !self.slots.iter().any(|slot| slot.entry.name == s.name) {
                return Err(RestoreFailure::UnknownStage(s.name.clone()));
            }
        }
        if let Some(slot) = self.slots.iter().find(|slot| !state.stages.iter().any(|s| s.name == slot.entry.name)) {
            return Err(RestoreFailure::MissingStage(slot.entry.name.clone()));
        }
        for saved in phases {
            self.store.phase_mut(saved.phase).restore(saved.ids, saved.next_id, saved.columns)?;
        }
        self.changes = Changes::default();
        let Pipeline { slots, store, resources, scene, pool, schedule, .. } = self;
        for &i in &schedule.order {
            let slot = &mut slots[i];
            let mut ctx = SetupContext { store, resources, scene };
            pool.install(|| slot.entry.stage.prepare(&mut ctx))
                .map_err(|source| RestoreFailure::Stage { stage: slot.entry.name.clone(), source })?;
        }
        for s in state.stages {
            let slot = self.slots.iter_mut().find(|slot| slot.entry.name == s.name).expect("checked above");
            slot.rng = s.rng;
            slot.entry
                .stage
                .load_state(&s.state)
                .map_err(|source| RestoreFailure::Stage { stage: s.name.clone(), source })?;
        }
        self.time_s = state.time_s;
        self.step = state.step;
        Ok(())
    }

    /// A 64-bit FNV-1a hash of everything a checkpoint saves: the clock, every phase's ids and checkpointed
    /// columns bit for bit, and every stage's random stream and hidden state. Equal hashes mean equal runs.
    pub fn state_hash(&self) -> u64 {
        let mut h = Fnv(0xcbf2_9ce4_8422_2325);
        h.write(&self.time_s.to_le_bytes());
        h.write(&self.step.to_le_bytes());
        for phase in Phase::ALL {
            h.write(phase.name().as_bytes());
            self.store.phase(phase).visit_state(|name, bytes| {
                h.write(name.as_bytes());
                h.write(&(bytes.len() as u64).to_le_bytes());
                h.write(bytes);
            });
        }
        for s in self.run_state().stages {
            h.write(s.name.as_bytes());
            h.write(serde_json::to_string(&s.rng).unwrap_or_default().as_bytes());
            h.write(s.state.to_string().as_bytes());
        }
        h.0
    }

    /// Scene statistics of the current state, with the statistics the stages contribute.
    pub fn stats(&self) -> SceneStats {
        let mut s = SceneStats::compute(&self.store, &self.scene, self.time_s, self.step);
        for slot in &self.slots {
            s.extra.extend(slot.entry.stage.frame_stats(&self.store, &self.scene));
        }
        s
    }
}

/// What a stage runs against, borrowed from the pipeline.
struct Env<'a> {
    store: &'a mut ParticleStore,
    changes: &'a mut Changes,
    resources: &'a mut Resources,
    scene: &'a SceneConfig,
    pool: &'a rayon::ThreadPool,
    dt_s: f32,
    time_s: f64,
    step: u64,
}

/// Runs one stage in the pipeline's thread pool; an error names the stage, step and time.
fn run_slot(
    slot: &mut Slot,
    env: Env<'_>,
    artifacts: &mut Vec<crate::artifact::Artifact>,
) -> Result<StageReport, RunError> {
    let Env { store, changes, resources, scene, pool, dt_s, time_s, step } = env;
    let mut ctx = StepContext { store, changes, resources, scene, dt_s, time_s, step, rng: &mut slot.rng, artifacts };
    pool.install(|| slot.entry.stage.run(&mut ctx)).map_err(|source| RunError::Stage {
        stage: slot.entry.name.clone(),
        step,
        time_s,
        source,
    })
}

/// The fastest lava or smoke particle, m/s; NaN when any speed is NaN.
fn max_speed_nan(store: &ParticleStore) -> f32 {
    use rayon::prelude::*;
    let nan_max = |a: f32, b: f32| {
        if a.is_nan() || b.is_nan() { f32::NAN } else { a.max(b) }
    };
    [Phase::Lava, Phase::Smoke]
        .iter()
        .filter_map(|&ph| store.phase(ph).vec3(attrs::VELOCITY.name).ok())
        .map(|v| v.par_iter().map(|x| x.length()).reduce(|| 0.0, nan_max))
        .fold(0.0, nan_max)
}

/// Fluid boxes must not overlap each other, and no fluid particle may sit closer than half a spacing to a
/// boundary particle (that start blows up the pressure solver at once).
fn check_overlaps(
    scene: &SceneConfig,
    blocks: &[Box<dyn Block>],
    ranges: &[(Phase, std::ops::Range<usize>)],
    store: &ParticleStore,
) -> Result<(), BuildError> {
    let regions: Vec<_> = blocks.iter().map(|b| b.fluid_region()).collect();
    for i in 0..regions.len() {
        for j in i + 1..regions.len() {
            if let (Some(a), Some(b)) = (regions[i], regions[j])
                && a.overlaps(&b)
            {
                return Err(BuildError::Overlap { first: i, second: j, what: "the fluid boxes intersect".into() });
            }
        }
    }
    let (Ok(fx), Ok(bx)) =
        (store.phase(Phase::Lava).vec3(attrs::POSITION.name), store.phase(Phase::Boundary).vec3(attrs::POSITION.name))
    else {
        return Ok(());
    };
    if bx.is_empty() || fx.is_empty() {
        return Ok(());
    }
    let r = 0.5 * scene.spacing_m * 0.999;
    let cell = |p: glam::Vec3A| ((p / r).floor()).as_ivec3().to_array();
    let mut grid: std::collections::HashMap<[i32; 3], Vec<usize>> = std::collections::HashMap::new();
    for (k, p) in bx.iter().enumerate() {
        grid.entry(cell(*p)).or_default().push(k);
    }
    let block_of = |phase: Phase, k: usize| ranges.iter().position(|(ph, rg)| *ph == phase && rg.contains(&k));
    for (k, p) in fx.iter().enumerate() {
        let c = cell(*p);
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    for &b in grid.get(&[c[0] + dx, c[1] + dy, c[2] + dz]).into_iter().flatten() {
                        if p.distance(bx[b]) < r {
                            return Err(BuildError::Overlap {
                                first: block_of(Phase::Lava, k).unwrap_or(0),
                                second: block_of(Phase::Boundary, b).unwrap_or(0),
                                what: format!(
                                    "fluid particle at {:?} m is within half a spacing of a boundary particle",
                                    p.to_array()
                                ),
                            });
                        }
                    }
                }
            }
        }
    }
    Ok(())
}
