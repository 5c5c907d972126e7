//! Building a pipeline: parameter validation, the initial particles (with the domain and overlap checks), the
//! schedule from the declared accesses, column allocation and every stage's `prepare`.

use std::collections::BTreeSet;

use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;

use super::{BuildError, Pipeline, PipelineSpec, Slot, name_hash};
use crate::access::AccessGuard;
use crate::attr::attrs;
use crate::block::Block;
use crate::neighbors::{Grid, NeighborList};
use crate::phase::Phase;
use crate::scene::SceneConfig;
use crate::schedule::{self, StageNode};
use crate::stage::{Mode, Resources, Stage, Target};
use crate::store::{Changes, ParticleStore};

/// The run's estimated peak memory before anything is allocated (the blocks' particle counts from
/// [`Block::max_particles`], the columns the blocks and stages declare, every stage's estimate), refused over
/// `limit_bytes`. Particle counts beyond the u32 ids are refused whatever the budget.
fn check_budget(
    scene: &SceneConfig,
    blocks: &[Box<dyn Block>],
    stages: &[super::StageEntry],
    limit_bytes: Option<u64>,
) -> Result<(), BuildError> {
    let mut defs: [std::collections::BTreeMap<&str, crate::attr::AttrKind>; 3] = Default::default();
    for b in blocks {
        let (ph, d) = b.initialises();
        defs[ph.index()].extend(d.iter().map(|d| (d.name, d.kind)));
    }
    for s in stages {
        for a in s.stage.accesses() {
            if let Target::Attr { phase, attr } = a.target {
                defs[phase.index()].insert(attr.name, attr.kind);
            }
        }
    }
    let per_particle =
        Phase::ALL.map(|ph| 4 + defs[ph.index()].values().map(|&k| crate::memory::kind_bytes(k)).sum::<u64>());
    let mut particles = [0u64; 3];
    let mut largest_block: Option<(usize, f64)> = None;
    for (index, b) in blocks.iter().enumerate() {
        let ph = b.initialises().0.index();
        // f64 to u64 saturates: a hostile count stays huge (the estimate caps it beyond the ids).
        let n = b.max_particles(scene);
        particles[ph] = particles[ph].saturating_add(n as u64);
        let bytes = n * per_particle[ph] as f64;
        if largest_block.is_none_or(|(_, b)| bytes > b) {
            largest_block = Some((index, bytes));
        }
    }
    let limit = limit_bytes.unwrap_or(u64::MAX);
    let domain = scene.domain();
    let entries: Vec<&super::StageEntry> = stages.iter().collect();
    let est = super::estimate(scene, &entries, 0.0, particles, per_particle, (domain.max - domain.min).to_array());
    // Blocks' and emitters' particles count against the u32 ids of their phase.
    let too_many = est.peak.iter().any(|&p| p > u64::from(u32::MAX));
    let bytes = if too_many { u64::MAX } else { est.peak_bytes() };
    if !too_many && bytes <= limit {
        return Ok(());
    }
    // The cause: the particle source (a block, or a stage that emits) whose particles take the most bytes; the
    // stages' lists and solves grow with those particles.
    let emitted = stages
        .iter()
        .enumerate()
        .filter_map(|(k, s)| {
            s.stage.max_inserted(scene, 0.0).map(|(ph, n)| (k, ph, n.count() as f64 * per_particle[ph.index()] as f64))
        })
        .max_by(|a, b| a.2.total_cmp(&b.2));
    let gib = |b: f64| b / f64::from(1u32 << 30);
    let (source, block, stage) = match (largest_block, emitted) {
        (Some((i, b)), e) if e.is_none_or(|e| e.2 <= b) => {
            let ph = blocks[i].initialises().0;
            let n = b / per_particle[ph.index()] as f64;
            (format!("block {i} makes {n:.3e} {ph} particles, {:.2} GiB of columns", gib(b)), Some(i), None)
        }
        (_, Some((k, ph, b))) => {
            let n = b / per_particle[ph.index()] as f64;
            let what =
                format!("stage `{}` can emit {n:.3e} {ph} particles, {:.2} GiB of columns", stages[k].name, gib(b));
            (what, None, Some(k))
        }
        _ => ("the scene's particles".into(), None, None),
    };
    let largest = match est.items.iter().max_by_key(|i| i.bytes) {
        _ if too_many => format!("{source}; more than the 2^32 particle ids of a phase"),
        Some(i) => format!("{source}; the largest item: {} {:.2} GiB", i.what, gib(i.bytes as f64)),
        None => source,
    };
    Err(BuildError::Memory { estimate_bytes: bytes, limit_bytes: limit, largest, block, stage })
}

/// Stage types (from their registered examples) that write or accumulate `target`.
pub fn providers_of(target: &Target) -> Vec<String> {
    crate::stage::stage_infos()
        .into_iter()
        .filter(|info| {
            example_stage(info)
                .is_some_and(|s| s.accesses().iter().any(|a| !a.mode.is_read() && a.target.key() == target.key()))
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
        Self::build_within(spec, threads, None)
    }

    /// [`Pipeline::build`] that first estimates the run's peak memory from the blocks' and emitters' particle
    /// counts, without allocating them, and refuses with [`BuildError::Memory`] when it exceeds `limit_bytes`.
    pub fn build_within(
        spec: PipelineSpec,
        threads: Option<usize>,
        limit_bytes: Option<u64>,
    ) -> Result<Self, BuildError> {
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

        check_budget(&scene, &blocks, &stages, limit_bytes)?;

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
        let subcycle = match scene.time_step {
            crate::scene::TimeStepPolicy::Cfl { subcycle: Some(phase), .. } => {
                let cadence: Vec<_> = stages.iter().map(|s| s.stage.cadence()).collect();
                super::subcycle::plan(phase, &nodes, &cadence, &schedule)?
            }
            _ => None,
        };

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
                    // stage writes need the column too. Optional reads allocate nothing.
                    if a.mode == Mode::ReadIfPresent {
                        continue;
                    }
                    store
                        .phase_mut(phase)
                        .ensure(&attr)
                        .map_err(|source| BuildError::Store { stage: entry.name.clone(), source })?;
                }
            }
            let rng = Pcg64Mcg::seed_from_u64(scene.seed ^ name_hash(&entry.name));
            let guard = AccessGuard::new(&entry.name, &node.accesses);
            slots.push(Slot { entry, written, rng, guard });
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
            setup: Vec::new(),
            dt_limit_s: None,
            step_state: Vec::new(),
            retries: false,
            subcycle,
        };
        p.retries = p.slots.iter().any(|s| s.entry.stage.retries_steps());
        p.step_state = super::step_state(p.slots.iter().map(|s| (s.entry.stage.cadence(), s.entry.stage.accesses())))
            .into_iter()
            .map(|(ph, a)| (ph, a.name))
            .collect();
        let Pipeline { slots, store, resources, scene, pool, schedule, setup, .. } = &mut p;
        for &i in &schedule.order {
            let t = slots[i]
                .prepare(store, resources, scene, pool)
                .map_err(|source| BuildError::Prepare { stage: slots[i].entry.name.clone(), source })?;
            setup.push(t);
        }
        Ok(p)
    }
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
    // The neighbour lists of the fluid in the boundary's grid within half a spacing (every block particle lies
    // in the domain: checked before), built in parallel; the first fluid particle in row order with one is
    // reported. (A hash map of cells with a vector each took 1-2 s of serial setup at 970k fluid and 453k
    // boundary particles.)
    let grid = Grid::build(bx, None, &scene.domain(), r).map_err(|e| BuildError::Overlap {
        first: 0,
        second: 0,
        what: format!("the boundary particles could not be sorted into a grid: {e}"),
    })?;
    let near = NeighborList::build(fx, None, &grid, r, false);
    let hit = (0..fx.len()).find_map(|k| near.of(k).first().map(|&b| (k, b as usize)));
    if let Some((k, b)) = hit {
        let block_of = |phase: Phase, k: usize| ranges.iter().position(|(ph, rg)| *ph == phase && rg.contains(&k));
        return Err(BuildError::Overlap {
            first: block_of(Phase::Lava, k).unwrap_or(0),
            second: block_of(Phase::Boundary, b).unwrap_or(0),
            what: format!("fluid particle at {:?} m is within half a spacing of a boundary particle", fx[k].to_array()),
        });
    }
    Ok(())
}
