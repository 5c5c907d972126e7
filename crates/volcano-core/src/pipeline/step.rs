//! Stepping: the time step policy, one step of every stage in schedule order (timed, checked for non-finite
//! values and for speed), a single stage for benchmarks, and the frame stages of an output frame.

use std::time::Instant;

use super::{FrameRecord, Pipeline, RunError, Slot, StageTiming, StepRecord};
use crate::attr::attrs;
use crate::phase::Phase;
use crate::scene::{SceneConfig, TimeStepPolicy};
use crate::stage::{Cadence, Resources, StageError, StageReport, StepContext, StepVerdict, Target};
use crate::store::{Changes, ParticleStore};

impl Pipeline {
    /// The time step of the next step from the scene's policy (under `cfl` also no longer than the limit a
    /// retried step left, [`crate::StepVerdict`]), shortened so that no step passes the end time or
    /// [`Pipeline::stop_at_s`] (output frames land on their times exactly). When the stop is less than two
    /// steps away, the remaining interval is split evenly instead of leaving a sliver of a step, unless the
    /// halves would be shorter than the CFL policy's `min_dt_s` (then it is one step of at most twice it): with an
    /// output interval of at least `min_dt_s` (checked at load) no stop forces a step below it. Returns the
    /// step and, when it lands on a stop, that time (the clock is set to it exactly).
    pub fn next_dt(&self) -> (f32, Option<f64>) {
        let (dt, floor) = match self.scene.time_step {
            TimeStepPolicy::Fixed { dt_s } => (dt_s, 0.0),
            TimeStepPolicy::Cfl { cfl, min_dt_s, max_dt_s, .. } => {
                // The subcycled phase keeps its own substeps (`attempt`): only the other moving phase sets the step.
                let v = self.max_speed_except(self.subcycle.as_ref().map(|s| s.phase));
                let dt = if v > 0.0 { cfl * self.scene.spacing_m / v } else { max_dt_s };
                let dt = self.dt_limit_s.map_or(dt, |l| dt.min(l));
                (dt.clamp(min_dt_s, max_dt_s), f64::from(min_dt_s))
            }
        };
        let stop = self.stop_at_s.map_or(self.scene.end_time_s, |t| t.min(self.scene.end_time_s));
        let left = stop - self.time_s;
        let d = f64::from(dt);
        if left <= 0.0 {
            (dt, None)
        } else if left <= d * (1.0 + 1e-6) || (left < 2.0 * d && left < 2.0 * floor) {
            (left as f32, Some(stop))
        } else if left < 2.0 * d {
            ((left / 2.0) as f32, None)
        } else {
            (dt, None)
        }
    }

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

    /// Runs one step: zeroes the accumulated columns, runs every step stage in schedule order (timed; written
    /// columns checked for non-finite values when asked), checks the speed limit, applies the queued emission and
    /// deletion, advances the clock and reorders the moving phases on the scene's cadence. A step a stage sends
    /// back as too long ([`crate::StepVerdict::Retry`], under the `cfl` policy, while it can still shorten) is
    /// taken again from its start state with the shorter dt.
    pub fn step(&mut self) -> Result<StepRecord, RunError> {
        let t0 = Instant::now();
        let start = self.retries.then(|| self.start_copy());
        let (mut retries, mut spent) = (0u32, Vec::new());
        loop {
            let (dt_s, lands_on) = self.next_dt();
            let mut timings = self.attempt(dt_s)?;
            let retry = timings
                .iter()
                .filter_map(|t| match t.report.step_verdict {
                    StepVerdict::Retry(d) => Some(d),
                    _ => None,
                })
                .reduce(f32::min);
            let floor = match self.scene.time_step {
                TimeStepPolicy::Cfl { min_dt_s, .. } => Some(min_dt_s),
                TimeStepPolicy::Fixed { .. } => None,
            };
            if let (Some(d), Some(start), Some(floor)) = (retry, start.as_ref(), floor)
                && dt_s > floor
                && d < dt_s
            {
                spent.resize(timings.len(), (0.0, Vec::new()));
                for ((s, w), t) in spent.iter_mut().zip(&mut timings) {
                    *s += t.wall_s;
                    w.append(&mut t.report.warnings);
                }
                self.restore_start(start)?;
                self.dt_limit_s = Some(d.max(floor));
                retries += 1;
                continue;
            }
            // The discarded attempts' time and warnings go with the accepted one.
            for (t, (s, w)) in timings.iter_mut().zip(spent.iter_mut()) {
                t.wall_s += *s;
                w.append(&mut t.report.warnings);
                t.report.warnings = std::mem::take(w);
            }
            let hold = timings.iter().any(|t| t.report.step_verdict != StepVerdict::Fine);
            let mut record = self.finish_step(dt_s, lands_on, timings, t0)?;
            record.retries = retries;
            if let TimeStepPolicy::Cfl { max_dt_s, .. } = self.scene.time_step
                && !hold
            {
                self.dt_limit_s = self.dt_limit_s.map(|l| l * super::STEP_LIMIT_GROWTH).filter(|&l| l < max_dt_s);
            }
            return Ok(record);
        }
    }

    /// The checkpointed columns step stages write, and every stage's random stream and hidden state: the start
    /// of a step that may be taken again.
    fn start_copy(&self) -> StartCopy {
        StartCopy {
            columns: self
                .step_state
                .iter()
                .filter_map(|&(ph, name)| self.store.phase(ph).column(name).ok().map(|c| (ph, name, c.clone())))
                .collect(),
            stages: self.slots.iter().map(|s| (s.rng.clone(), s.entry.stage.save_state())).collect(),
        }
    }

    /// Goes back to a step's start ([`Pipeline::start_copy`]); the queued emission and deletion are dropped.
    fn restore_start(&mut self, start: &StartCopy) -> Result<(), RunError> {
        for (ph, name, c) in &start.columns {
            if let Ok(col) = self.store.phase_mut(*ph).column_mut(name) {
                col.clone_from(c);
            }
        }
        for (slot, (rng, state)) in self.slots.iter_mut().zip(&start.stages) {
            slot.rng = rng.clone();
            slot.entry.stage.load_state(state).map_err(|source| RunError::Stage {
                stage: slot.entry.name.clone(),
                step: self.step,
                time_s: self.time_s,
                source,
            })?;
        }
        self.changes = Changes::default();
        Ok(())
    }

    /// Runs every step stage once with `dt_s`, timed, with the finite check when asked; the stages of a
    /// subcycled phase run where the first of them is scheduled, in substeps of the phase's own CFL limit that
    /// cover the step (their accumulated columns zeroed before each substep after the first), each stage's time
    /// summed over its substeps, its report the last substep's with a `substeps` counter (and every substep's
    /// warnings, and the weightiest verdict).
    fn attempt(&mut self, dt_s: f32) -> Result<Vec<StageTiming>, RunError> {
        zero_accumulated(&mut self.store, &self.schedule, None);
        let check = self.check_finite || self.scene.check_finite;
        let mut timings = Vec::with_capacity(self.slots.len());
        let Pipeline {
            slots, store, changes, resources, scene, pool, schedule, time_s, step, current, subcycle, ..
        } = self;
        let mut artifacts = Vec::new();
        for (at, &i) in schedule.order.iter().enumerate() {
            if slots[i].entry.stage.cadence() != Cadence::Step {
                continue;
            }
            if let Some(sub) = subcycle.as_ref().filter(|s| s.member[i]) {
                if at != sub.at {
                    continue;
                }
                // Members are step stages only (the plan's).
                let members: Vec<usize> = schedule.order[at..].iter().copied().filter(|&k| sub.member[k]).collect();
                let TimeStepPolicy::Cfl { cfl, min_dt_s, .. } = scene.time_step else {
                    unreachable!("a subcycle plan exists only under the cfl policy")
                };
                let mut merged: Vec<Option<StageTiming>> = vec![None; members.len()];
                let (mut done, mut substeps) = (0.0f64, 0u32);
                while done < f64::from(dt_s) * (1.0 - 1e-6) {
                    let v = pool.install(|| max_speed_nan_of(store, &[sub.phase]));
                    let sub_dt = super::subcycle::substep_dt(cfl, scene.spacing_m, v, min_dt_s, f64::from(dt_s) - done);
                    if substeps == super::MAX_SUBSTEPS {
                        return Err(RunError::Unstable {
                            stage: slots[members[0]].entry.name.clone(),
                            step: *step,
                            time_s: *time_s + done,
                            quantity: format!("{} substeps of a {dt_s} s step", sub.phase),
                            value: f64::from(super::MAX_SUBSTEPS),
                            limit: f64::from(super::MAX_SUBSTEPS),
                            fastest: fastest_particle(store, sub_dt),
                        });
                    }
                    if substeps > 0 {
                        zero_accumulated(store, schedule, Some(sub.phase));
                    }
                    for (m, &k) in members.iter().enumerate() {
                        *current = Some(k);
                        let env = Env {
                            store,
                            changes,
                            resources,
                            scene,
                            pool,
                            dt_s: sub_dt,
                            time_s: *time_s + done,
                            step: *step,
                        };
                        let t = run_timed(&mut slots[k], env, check, &mut artifacts)?;
                        merged[m] = Some(match merged[m].take() {
                            None => t,
                            Some(before) => merge_substeps(before, t),
                        });
                    }
                    done += f64::from(sub_dt);
                    substeps += 1;
                }
                for mut t in merged.into_iter().flatten() {
                    t.report.counters.insert("substeps".into(), f64::from(substeps));
                    timings.push(t);
                }
                continue;
            }
            *current = Some(i);
            let env = Env { store, changes, resources, scene, pool, dt_s, time_s: *time_s, step: *step };
            timings.push(run_timed(&mut slots[i], env, check, &mut artifacts)?);
        }
        *current = None;
        Ok(timings)
    }

    /// The end of an accepted step: the speed limit, the queued emission and deletion, the clock, reordering.
    fn finish_step(
        &mut self,
        dt_s: f32,
        lands_on: Option<f64>,
        timings: Vec<StageTiming>,
        t0: Instant,
    ) -> Result<StepRecord, RunError> {
        let Pipeline { slots, store, changes, scene, pool, schedule, time_s, step, .. } = self;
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
                    fastest: fastest_particle(store, dt_s),
                });
            }
        }
        let lava_before = store.phase(Phase::Lava).len();
        let (removed, inserted) =
            store.apply_changes(changes).map_err(|source| RunError::Changes { step: *step, source })?;
        if lava_before > 0 && store.phase(Phase::Lava).is_empty() && !scene.may_lose_all_lava {
            return Err(RunError::FluidGone { step: *step, time_s: *time_s, deleted: lava_before });
        }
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
            retries: 0,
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
}

/// A step's start state, to take the step again ([`Pipeline::start_copy`]).
struct StartCopy {
    columns: Vec<(Phase, &'static str, crate::column::Column)>,
    stages: Vec<(rand_pcg::Pcg64Mcg, serde_json::Value)>,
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

/// Zeroes the attributes some stage accumulates into (of `phase` only, when given): at the start of a step and
/// of each substep after a subcycled phase's first.
fn zero_accumulated(store: &mut ParticleStore, schedule: &crate::schedule::Schedule, phase: Option<Phase>) {
    for target in &schedule.accumulated {
        if let Target::Attr { phase: ph, attr } = target
            && phase.is_none_or(|p| p == *ph)
            && let Ok(c) = store.phase_mut(*ph).column_mut(attr.name)
        {
            c.fill_default(attr);
        }
    }
}

/// [`run_slot`], timed, and with the finite check of the columns the stage wrote when `check`.
fn run_timed(
    slot: &mut Slot,
    env: Env<'_>,
    check: bool,
    artifacts: &mut Vec<crate::artifact::Artifact>,
) -> Result<StageTiming, RunError> {
    let Env { store, changes, resources, scene, pool, dt_s, time_s, step } = env;
    let start = Instant::now();
    let env = Env { store: &mut *store, changes, resources, scene, pool, dt_s, time_s, step };
    let report = run_slot(slot, env, artifacts)?;
    let wall_s = start.elapsed().as_secs_f64();
    if check {
        for (phase, attr) in &slot.written {
            let p = store.phase(*phase);
            if let Ok(col) = p.column(attr.name)
                && let Some((index, value)) = pool.install(|| col.first_non_finite())
            {
                return Err(RunError::NonFinite {
                    stage: slot.entry.name.clone(),
                    step,
                    phase: *phase,
                    attribute: attr.name.to_string(),
                    particle_id: p.ids()[index],
                    index,
                    value,
                });
            }
        }
    }
    Ok(StageTiming { name: slot.entry.name.clone(), wall_s, report })
}

/// One stage's timing over two substeps: the times summed, the later report with both substeps' warnings and
/// the weightier verdict (a retry's shortest dt over a hold over fine).
fn merge_substeps(before: StageTiming, mut later: StageTiming) -> StageTiming {
    later.wall_s += before.wall_s;
    let mut warnings = before.report.warnings;
    warnings.append(&mut later.report.warnings);
    later.report.warnings = warnings;
    later.report.step_verdict = match (before.report.step_verdict, later.report.step_verdict) {
        (StepVerdict::Retry(a), StepVerdict::Retry(b)) => StepVerdict::Retry(a.min(b)),
        (StepVerdict::Retry(a), _) | (_, StepVerdict::Retry(a)) => StepVerdict::Retry(a),
        (StepVerdict::Hold, _) | (_, StepVerdict::Hold) => StepVerdict::Hold,
        _ => StepVerdict::Fine,
    };
    later
}

/// Runs one stage in the pipeline's thread pool with its access guard armed; an error names the stage, step and
/// time.
fn run_slot(
    slot: &mut Slot,
    env: Env<'_>,
    artifacts: &mut Vec<crate::artifact::Artifact>,
) -> Result<StageReport, RunError> {
    let Env { store, changes, resources, scene, pool, dt_s, time_s, step } = env;
    let ran = slot.guarded(store, resources, |slot, store, resources| {
        let rng = &mut slot.rng;
        let mut ctx = StepContext { store, changes, resources, scene, dt_s, time_s, step, rng, artifacts };
        pool.install(|| slot.entry.stage.run(&mut ctx))
    });
    match ran {
        Err(source) => Err(RunError::Undeclared { step, time_s, source }),
        Ok(Err(source)) => Err(RunError::Stage { stage: slot.entry.name.clone(), step, time_s, source }),
        Ok(Ok(report)) => Ok(report),
    }
}

/// The fastest moving particle in words, for the max-speed error: its phase, id and position, and the speed
/// this step's accumulated acceleration gave it (|a| dt), which tells a force or pressure spike from a speed
/// carried over. A NaN speed counts as the fastest.
fn fastest_particle(store: &ParticleStore, dt_s: f32) -> String {
    let mut best: Option<(f32, Phase, usize)> = None;
    for ph in [Phase::Lava, Phase::Smoke] {
        let Ok(v) = store.phase(ph).vec3(attrs::VELOCITY.name) else { continue };
        for (i, x) in v.iter().enumerate() {
            let s = x.length();
            let s = if s.is_nan() { f32::INFINITY } else { s };
            if best.is_none_or(|(b, _, _)| s > b) {
                best = Some((s, ph, i));
            }
        }
    }
    let Some((_, ph, i)) = best else { return "no moving particle".into() };
    let p = store.phase(ph);
    let mut text = format!("{} particle {}", ph.name(), p.ids()[i]);
    if let Ok(x) = p.vec3(attrs::POSITION.name) {
        text += &format!(" at ({:.4}, {:.4}, {:.4}) m", x[i].x, x[i].y, x[i].z);
    }
    if let Ok(a) = p.vec3(attrs::ACCELERATION.name) {
        text += &format!(", {:.3} m/s from this step's accelerations (|a| dt)", a[i].length() * dt_s);
    }
    text
}

/// The fastest lava or smoke particle, m/s; NaN when any speed is NaN.
fn max_speed_nan(store: &ParticleStore) -> f32 {
    max_speed_nan_of(store, &[Phase::Lava, Phase::Smoke])
}

/// [`max_speed_nan`] over the given phases.
fn max_speed_nan_of(store: &ParticleStore, phases: &[Phase]) -> f32 {
    use rayon::prelude::*;
    let nan_max = |a: f32, b: f32| {
        if a.is_nan() || b.is_nan() { f32::NAN } else { a.max(b) }
    };
    phases
        .iter()
        .filter_map(|&ph| store.phase(ph).vec3(attrs::VELOCITY.name).ok())
        .map(|v| v.par_iter().map(|x| x.length()).reduce(|| 0.0, nan_max))
        .fold(0.0, nan_max)
}
