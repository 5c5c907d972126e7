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
        };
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
