//! Boundary volume: the volume V_b of each static boundary particle, so that it contributes rho0 V_b W_ib to the
//! fluid density (the boundary term of the paper's eq 7) and mirrors the pressure force.
//!
//! * `method = "lattice"` (default): V_b = spacing^3. Exact for walls of several layers sampled on the fluid's
//!   lattice (what the box and plane blocks generate): fluid and wall then form one lattice whose kernel sum is 1.
//! * `method = "akinci"` (Akinci et al. 2012): V_b = 1 / sum_k W(x_b - x_k) over the boundary neighbours k
//!   (itself included), which adapts to irregular sampling of a *single* layer. On a multi-layer wall the
//!   surface layer sees only half a neighbourhood and gets about twice its volume, over-counting the wall.
//!
//! Computed once (boundary particles never move) and again if their count changes.
//!
//! Accesses: reads `boundary.position`; writes `boundary.volume`.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use volcano_core::kernel::Kernel;
use volcano_core::memory::{MemoryInputs, MemoryItem, list_bytes};
use volcano_core::neighbors::{Grid, NeighborList};
use volcano_core::stage::{Access, SetupContext, StageInfo, Table2Column};
use volcano_core::{Phase, SceneConfig, Stage, StageError, StageReport, StepContext, attrs, with_kernel};

/// How boundary volumes are computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VolumeMethod {
    #[default]
    Lattice,
    Akinci,
}

/// `type = "boundary_volume"`.
#[volcano_core::stage_params]
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoundaryVolume {
    /// "lattice" (spacing^3, multi-layer walls) or "akinci" (1 / sum W, one irregular layer)
    #[param(unit = "", default)]
    pub method: VolumeMethod,
    #[serde(skip)]
    computed_for: Option<usize>,
}

fn compute(
    store: &mut volcano_core::ParticleStore,
    scene: &SceneConfig,
    method: VolumeMethod,
) -> Result<usize, StageError> {
    let b = store.phase_mut(Phase::Boundary);
    if method == VolumeMethod::Lattice {
        b.f32_mut(attrs::VOLUME.name)?.fill(scene.particle_volume_m3());
        return Ok(b.len());
    }
    let x = b.vec3(attrs::POSITION.name)?.to_vec();
    let h = scene.support_m();
    let grid = Grid::build(&x, None, &scene.domain(), h).map_err(|e| StageError::Failed(format!("boundary: {e}")))?;
    let list = NeighborList::build(&x, None, &grid, h, true);
    let vol = b.f32_mut(attrs::VOLUME.name)?;
    with_kernel!(scene.kernel, K => {
        let k = K::new(h);
        vol.par_iter_mut().enumerate().for_each(|(i, v)| {
            let sum: f32 = k.w0() + list.of(i).iter().map(|&j| k.w((x[i] - x[j as usize]).length())).sum::<f32>();
            *v = 1.0 / sum;
        });
    });
    Ok(x.len())
}

#[typetag::serde(name = "boundary_volume")]
impl Stage for BoundaryVolume {
    fn accesses(&self) -> Vec<Access> {
        vec![Access::read(Phase::Boundary, attrs::POSITION), Access::write(Phase::Boundary, attrs::VOLUME)]
    }

    fn prepare(&mut self, ctx: &mut SetupContext<'_>) -> Result<(), StageError> {
        self.computed_for = Some(compute(ctx.store, ctx.scene, self.method)?);
        Ok(())
    }

    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        let n = ctx.store.phase(Phase::Boundary).len();
        if self.computed_for != Some(n) {
            self.computed_for = Some(compute(ctx.store, ctx.scene, self.method)?);
            return Ok(StageReport::default().counter("recomputed", 1.0));
        }
        Ok(StageReport::default())
    }

    /// Akinci's volumes: a copy of the positions, a grid and the wall's own lists while they are computed.
    fn memory(&self, m: &MemoryInputs<'_>) -> Vec<MemoryItem> {
        if self.method == VolumeMethod::Lattice {
            return Vec::new();
        }
        let n = m.count(Phase::Boundary);
        let bytes =
            16 * n + m.grid(Phase::Boundary).total() + list_bytes(n, m.pairs(Phase::Boundary, Phase::Boundary), 4);
        vec![MemoryItem::scratch("wall lists", bytes)]
    }
}

volcano_core::inventory::submit! {
    StageInfo {
        type_name: "boundary_volume",
        table2: Table2Column::None,
        summary: "boundary particle volumes (lattice spacing^3 or Akinci 2012 1 / sum W) for the boundary term of eq 7",
        params: BoundaryVolume::PARAMS,
        example: "method = \"lattice\"",
    }
}
