//! Neighbour search: rebuilds the uniform grid of every phase it is asked about (cell = kernel support) and
//! the neighbour lists of each requested (query, grid) phase pair, every step. Static boundary grids are built
//! once, before the first step (`prepare`: setup, not step time), and reused while the boundary count does not
//! change (and shared through the resource, `Neighbors::static_grid`, with stages that search the boundary
//! themselves); the `grids_built` counter says how many grids a step built, `pairs` how many neighbours the
//! lists hold in all and `pairs_<query>_<grid>` each list (`pairs_lava_boundary`). Particles outside the domain
//! are an error, or are deleted with `outside = "remove"` (left out of this step's lists and removed at the step
//! boundary).
//!
//! Accesses: reads `<phase>.position` of every phase named in `pairs`; writes the resource `neighbors`.

use serde::{Deserialize, Serialize};
use std::sync::Arc;
use volcano_core::memory::{MemoryInputs, MemoryItem, list_bytes};
use volcano_core::neighbors::{Grid, NEIGHBORS, NeighborError, Neighbors};
use volcano_core::stage::{Access, SetupContext, StageInfo, Table2Column};
use volcano_core::{ParamProblem, Phase, SceneConfig, Stage, StageError, StageReport, StepContext, attrs};

/// What to do with a particle outside the domain.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Outside {
    /// Stop the run, naming the particle.
    #[default]
    Error,
    /// Delete it at the step boundary.
    Remove,
}

/// `type = "neighbor_search"`.
#[volcano_core::stage_params]
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NeighborSearch {
    /// (query, grid) phase pairs, e.g. [["lava", "lava"], ["lava", "boundary"]].
    #[param(unit = "", default = vec![[Phase::Lava, Phase::Lava], [Phase::Lava, Phase::Boundary]])]
    pub pairs: Vec<[Phase; 2]>,
    /// particles outside the domain: "error" or "remove"
    #[param(unit = "", default)]
    pub outside: Outside,
    /// Grids per phase with the particle count they were built for (the boundary's also published in the
    /// resource, [`Neighbors::static_grid`]).
    #[serde(skip)]
    grids: Vec<(Phase, usize, Arc<Grid>)>,
}

impl NeighborSearch {
    fn phases(&self) -> Vec<Phase> {
        let mut v: Vec<Phase> = self.pairs.iter().flatten().copied().collect();
        v.sort();
        v.dedup();
        v
    }
}

/// The grid of one phase (cell = support); the static boundary's with the mask that lets far-away queries skip
/// it at once (it is reused for many steps).
fn grid(ph: Phase, x: &[glam::Vec3A], skip: Option<&[bool]>, scene: &SceneConfig) -> Result<Grid, StageError> {
    let h = scene.support_m();
    let mut g = Grid::build(x, skip, &scene.domain(), h).map_err(|e| match e {
        NeighborError::OutsideDomain { index, position, min, max } => StageError::Escaped {
            phase: ph,
            index,
            position,
            min,
            max,
            hint: " (set outside = \"remove\" to delete such particles)".into(),
        },
        e => StageError::Failed(format!("{ph}: {e}")),
    })?;
    if ph == Phase::Boundary {
        // Static and queried only by the moving phases (never by its own particles, see `validate`).
        g.compute_near_mask(h);
        g.forget_ranks();
    }
    Ok(g)
}

#[typetag::serde(name = "neighbor_search")]
impl Stage for NeighborSearch {
    fn accesses(&self) -> Vec<Access> {
        let mut v: Vec<Access> = self.phases().into_iter().map(|p| Access::read(p, attrs::POSITION)).collect();
        v.push(Access::write_resource(NEIGHBORS));
        v
    }

    fn validate(&self, _scene: &SceneConfig) -> Vec<ParamProblem> {
        let mut p = Vec::new();
        if self.pairs.is_empty() {
            p.push(ParamProblem {
                key: "pairs",
                value: "[]".into(),
                message: "name at least one [query, grid] pair".into(),
            });
        }
        if self.pairs.iter().any(|[q, _]| *q == Phase::Boundary) {
            p.push(ParamProblem {
                key: "pairs",
                value: format!("{:?}", self.pairs),
                message: "boundary particles are static and need no neighbour lists of their own as queries; \
                          boundary_volume searches its own"
                    .into(),
            });
        }
        p
    }

    /// Builds the static boundary grid once, before the first step (so its cost shows as setup, not in the
    /// first step), and the (empty) neighbour resource.
    ///
    /// A second neighbour search in the pipeline (the smoke's lists on their own substeps, see the scene's
    /// `time_step.subcycle`) adds its lists to the same resource and shares the boundary's grid the first built.
    fn prepare(&mut self, ctx: &mut SetupContext<'_>) -> Result<(), StageError> {
        if !ctx.resources.contains(NEIGHBORS) {
            ctx.resources.insert(NEIGHBORS, Neighbors::new(ctx.scene.support_m()));
        }
        self.grids.clear();
        if self.phases().contains(&Phase::Boundary) {
            let x = ctx.store.phase(Phase::Boundary).vec3(attrs::POSITION.name)?;
            let nb = ctx.resources.get_mut::<Neighbors>(NEIGHBORS)?;
            let g = match nb.shared_static_grid(Phase::Boundary) {
                Some(g) if g.len() == x.len() => g,
                _ => {
                    let g = Arc::new(grid(Phase::Boundary, x, None, ctx.scene)?);
                    nb.set_static_grid(Phase::Boundary, g.clone());
                    g
                }
            };
            self.grids.push((Phase::Boundary, x.len(), g));
        }
        Ok(())
    }

    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        let h = ctx.scene.support_m();
        let domain = ctx.scene.domain();
        let mut removed = 0usize;
        let mut built = 0usize;
        let mut skips: Vec<(Phase, Option<Vec<bool>>)> = Vec::new();
        for ph in self.phases() {
            let x = ctx.store.phase(ph).vec3(attrs::POSITION.name)?;
            // Static boundary grids are kept while the boundary count does not change (the boundary was inside
            // the domain when its grid was built, so it needs no check either: cost by what moves); moving phases
            // are sorted into a fresh grid every step (kept in the stage to reuse its allocations' owner).
            let reuse = ph == Phase::Boundary && self.grids.iter().any(|(p, n, _)| *p == ph && *n == x.len());
            let skip = if self.outside == Outside::Remove && !reuse {
                let out: Vec<bool> = x.iter().map(|p| !domain.contains(*p)).collect();
                for (i, _) in out.iter().enumerate().filter(|(_, o)| **o) {
                    ctx.changes.remove(ph, i);
                    removed += 1;
                }
                out.iter().any(|o| *o).then_some(out)
            } else {
                None
            };
            if !reuse {
                built += 1;
                let g = Arc::new(grid(ph, x, skip.as_deref(), ctx.scene)?);
                if ph == Phase::Boundary {
                    ctx.resources.get_mut::<Neighbors>(NEIGHBORS)?.set_static_grid(ph, g.clone());
                }
                self.grids.retain(|(p, _, _)| *p != ph);
                self.grids.push((ph, x.len(), g));
            }
            skips.push((ph, skip));
        }
        let (mut pairs, mut report) = (0usize, StageReport::default());
        let nb = ctx.resources.get_mut::<Neighbors>(NEIGHBORS)?;
        nb.radius_m = h;
        for &[q, g] in &self.pairs {
            let qx = ctx.store.phase(q).vec3(attrs::POSITION.name)?;
            let (_, _, grid) = self.grids.iter().find(|(p, _, _)| *p == g).expect("grid of every phase built");
            let skip = skips.iter().find(|(p, _)| *p == q).and_then(|(_, s)| s.as_deref());
            // Rebuilt in last step's storage: the same lists, without a fresh allocation's page faults.
            let mut list = nb.take(q, g).unwrap_or_default();
            list.rebuild(qx, skip, grid, h, q == g);
            pairs += list.pairs();
            report = report.counter(&format!("pairs_{}_{}", q.name(), g.name()), list.pairs() as f64);
            nb.insert(q, g, list);
        }
        Ok(report
            .counter("pairs", pairs as f64)
            .counter("removed_outside", removed as f64)
            .counter("grids_built", built as f64))
    }

    /// The grid of every phase it searches and the lists of every pair (kept between steps); within a step
    /// a grid's build holds its transient (freed before the lists are built), and a list is rebuilt in its
    /// own storage: a symmetric build holds its half lists, any other its per-chunk pieces before they are
    /// copied in (the whole list again).
    fn memory(&self, m: &MemoryInputs<'_>) -> Vec<MemoryItem> {
        let grids: Vec<(Phase, volcano_core::memory::GridBytes)> =
            self.phases().iter().map(|&ph| (ph, m.grid(ph))).collect();
        // The boundary's grid is built once and shared by every neighbour search of the pipeline.
        let mut items: Vec<MemoryItem> = grids
            .iter()
            .map(|(ph, g)| {
                let what = format!("{} grid", ph.name());
                if *ph == Phase::Boundary {
                    MemoryItem::shared(&what, g.kept)
                } else {
                    MemoryItem::resident(&what, g.kept)
                }
            })
            .collect();
        let lists: Vec<(bool, u64)> =
            self.pairs.iter().map(|&[q, g]| (q == g, list_bytes(m.count(q), m.pairs(q, g), 4))).collect();
        items.push(MemoryItem::resident("neighbour lists", lists.iter().map(|l| l.1).sum()));
        let rebuild = lists.iter().map(|&(sym, b)| if sym { b / 2 } else { b }).max().unwrap_or(0);
        let build = grids.iter().map(|(_, g)| g.build).max().unwrap_or(0);
        items.push(MemoryItem::scratch("list rebuild", rebuild.max(build)));
        items
    }
}

volcano_core::inventory::submit! {
    StageInfo {
        type_name: "neighbor_search",
        table2: Table2Column::None,
        summary: "uniform-grid neighbour search (counting sort, cell = support) and CSR neighbour lists per phase pair",
        params: NeighborSearch::PARAMS,
        example: "",
    }
}
