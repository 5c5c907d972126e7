//! Heat conduction between lava particles and between lava and mountain (the paper's eq 4-5): dT/dt = k lap T
//! with the thermal diffusivity k (the paper's "thermal conductivity coefficient", m^2/s) of each particle.
//!
//! The Laplacian is Brookshaw's SPH form of eq 5, with the pair weight
//! G_ij = -2 (x_ij . grad W_ij) / (x_ij . x_ij + 0.01 h^2) >= 0 (the paper writes eq 5 with the opposite sign
//! convention for grad W; this is the diffusive sign), divided by its sum over the particle lattice
//! (`kernel::DiffusionWeight`: 0.9915 for the cubic spline at 2 spacings), so that the Laplacian of a quadratic
//! is exact inside the lattice and the conducted heat converges to the diffusivity k itself (without it, to
//! 0.9915 k: -0.87 % at every spacing, measured in `tests/heat.rs`). With thermal masses M_i (lava: m_i; mountain:
//! rho0 V_b, the same heat capacity per kilogram) every pair exchanges heat through one symmetric coefficient
//! C_ij = M_i M_j G_ij / rho0 (times a pair diffusivity), so that
//!
//!   M_i dT_i/dt = sum_j C_ij (u_j - u_i)            (u = T or u = k T, below)
//!
//! and the heat sum_i M_i T_i of a closed system is conserved to round-off (C_ij = C_ji bit for bit). The
//! volumes m_j / rho_j of eq 5 are the rest volumes m_j / rho0 (the pressure solvers keep rho within 0.1 % of
//! rho0), which keeps this stage independent of where the solver writes the density.
//!
//! Two forms (`form`):
//! * `harmonic` (default): u = T with the pair diffusivity k_ij = 2 k_i k_j / (k_i + k_j) (Cleary and
//!   Monaghan 1999). Particles of different k in contact equilibrate at one temperature.
//! * `paper`: eq 5 as printed, u = k T (the Laplacian of k T): where k jumps (solid crust against fluid lava)
//!   the equilibrium has equal k T, not equal T, so heat flows from fluid into solid at the same temperature.
//!   Kept for reproducing the paper.
//!
//! Time integration (`method`):
//! * `explicit` (forward Euler): T_i += dt / M_i sum_j C_ij (u_j - u_i). Stable and free of overshoot while
//!   dt s_i sum_j C_ij / M_i <= 1 for every particle (s_i = 1 or k_i; Gershgorin); the limit is reported every
//!   step (`explicit_dt_limit_s`) and a step above it stops the run as unstable, naming the limit. It is one
//!   fused pass over each lava particle's pairs (flux, row sum and new temperature, no per-pair storage), four
//!   lava neighbours at a time in SIMD (0.75-0.92 of a density pass at 100k lava particles, measured), and with
//!   an evolving mountain one more over the joined rock's rows (their rock-rock coefficients kept, the rock
//!   being static).
//! * `implicit` (backward Euler): (M_i / (s_i dt)) u_i + sum_j C_ij (u_i - u_j) = M_i T_i / dt, a symmetric
//!   positive definite system, solved matrix-free by Jacobi-preconditioned conjugate gradients in f64 until
//!   every particle's temperature correction is under `tolerance_k`. Unconditionally stable.
//! * `auto`: explicit, in as many equal substeps as the explicit limit asks (the fused pass measures the limit as
//!   it goes; the coefficients, and so the limit, do not change within the step), up to `AUTO_MAX_SUBSTEPS`;
//!   implicit past that. Forward Euler within its limit is a convex combination of the old temperatures (no
//!   overshoot) and first order like backward Euler, with a smaller error at the substeps' dt; where the
//!   step is within the limit the result is bit for bit `explicit`'s. Reports `explicit_substeps` and
//!   `implicit` (1 when the step solved the system).
//!
//! Latent heat (`latent_heat`, off by default: the paper's model has none): the lava releases L per kilogram
//! as it crystallises between `solidus_k` and `liquidus_k`, by the enthalpy method: H(T) = T + (L / c) phi(T)
//! with the melt fraction phi linear over the band; each explicit (sub)step adds the conducted heat to H and
//! takes T back from it, so the latent heat is exact whatever the step (no band can be stepped over), the
//! explicit limit of the plain equation holds (dT/dH <= 1) and sum m H is conserved (`heat_content_kg_k`
//! reports it). Explicit steps only: `implicit` is refused, `auto` past its substeps stops with a message.
//! Validated against the Stefan problem's similarity solution (`tests/solidification.rs`, `pipelines/stefan.toml`).
//!
//! The mountain (`mountain`): `fixed` temperature (it heats or cools the lava and never changes; the temperature
//! holds on the wall's face, not on its first particle layer half a spacing behind it: each lava-rock pair's
//! coefficient carries the face factor beta = 1 + d_b / d_i of `kernel::WallFace`, as the viscous walls do),
//! `evolving` (its temperature is updated too, with mountain-mountain conduction through the rock: Algorithm 2
//! updates lava and mountain alike; the lava-rock contact lies midway between the two, on the face, by itself),
//! or `insulated` (no exchange).
//!
//! Cost by what moves, for the evolving mountain: only the rock that heat has reached is an unknown. A rock
//! particle joins the conduction (and never leaves) when it touches lava, or when it neighbours a rock particle
//! that touches lava or differs from one of its rock neighbours by more than `tolerance_k`: one layer of rock at
//! rest around everything warmed. Pairs between joined rock and rock still at rest are left out (insulating,
//! so heat stays conserved exactly); across them the temperatures differ by at most `tolerance_k` at the step's
//! start. The rock's order of joining is the state column `boundary.heat_slot` (0: at rest, k: the k-th to
//! join), checkpointed, so a resumed run continues with the same unknowns in the same order. Reports
//! `active_rock`, the rock taking part. The rock's neighbours come from the mountain's grid that
//! `neighbor_search` builds once and shares (`Neighbors::static_grid`), not from a copy of its own (172 MiB at the
//! paper's 3.0M mountain).
//!
//! Accesses: reads `lava.position`, `lava.mass`, `lava.conductivity` (unless `conductivity_m2_s` is set),
//! `boundary.position` and `boundary.volume` (unless insulated), the resource `neighbors`; writes
//! `lava.temperature`; reads `boundary.temperature`, `boundary.normal` and `boundary.face_depth` (fixed) or
//! reads and writes `boundary.temperature` and `boundary.heat_slot` (evolving).

use glam::Vec4;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use volcano_core::kernel::{DiffusionWeight, Kernel, WallFace, lattice_diffusion_rate};
use volcano_core::material::{unset_error, unset_problem};
use volcano_core::memory::{MemoryInputs, MemoryItem, list_bytes};
use volcano_core::neighbors::{Grid, NEIGHBORS, NeighborList, Neighbors, PairData};
use volcano_core::reduce::{max_f64, sum_f64, update_reduce};
use volcano_core::solve::{Integration, LinearSolver, NoRows, implicit_checks, linear_solver_checks, solve};
use volcano_core::stage::{Access, StageInfo, Table2Column};
use volcano_core::{
    AttrDef, AttrKind, ParamProblem, Phase, PhaseStore, SceneConfig, Stage, StageError, StageReport, StepContext,
    attrs, with_kernel,
};

/// The evolving mountain's rock in the conduction: 0 at rest, k for the k-th rock particle to join (state: a
/// resumed run keeps its unknowns and their order).
pub const HEAT_SLOT: AttrDef =
    AttrDef::state("heat_slot", AttrKind::U32, "1", "order in which rock joined the heat conduction (0: at rest)")
        .exported(false);

/// Discretisation of the Laplacian where k varies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HeatForm {
    #[default]
    Harmonic,
    Paper,
}

/// What the mountain's temperature does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MountainHeat {
    #[default]
    Fixed,
    Evolving,
    Insulated,
}

/// `auto`'s largest number of explicit substeps in a step; past it the step is solved implicitly. An implicit
/// step (coefficients, a few CG iterations) cost about six fused explicit passes at 108k lava particles (50
/// against 8.5 ms a step, 2 ms steps at 1 cm; measured 2026-12-21).
pub const AUTO_MAX_SUBSTEPS: u32 = 4;

/// `type = "heat"`.
#[volcano_core::stage_params]
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Heat {
    /// explicit (forward Euler, limit checked), implicit (backward Euler) or auto (explicit, in substeps within
    /// the explicit limit, implicit past four of them)
    #[param(unit = "", default)]
    pub method: Integration,
    /// harmonic pair diffusivity, or paper (eq 5 as printed: Laplacian of k T)
    #[param(unit = "", default)]
    pub form: HeatForm,
    /// fixed, evolving or insulated mountain temperature
    #[param(unit = "", default)]
    pub mountain: MountainHeat,
    /// One thermal diffusivity for all lava, m^2/s; without it the stage reads `lava.conductivity` (written by
    /// `state_transition`).
    #[param(unit = "m^2/s", default)]
    pub conductivity_m2_s: Option<f32>,
    /// Thermal diffusivity of the mountain rock, m^2/s; without it the scene material's cold rock, else 1e-6
    /// (basalt rock).
    #[param(unit = "m^2/s", default)]
    pub mountain_conductivity_m2_s: Option<f32>,
    /// Implicit: largest temperature correction left when the iteration stops, K.
    #[param(unit = "K", default = 1e-4)]
    pub tolerance_k: f32,
    /// Implicit: conjugate-gradient iterations at most (more is reported as unstable).
    #[param(unit = "1", default = 500)]
    pub max_iterations: u32,
    /// Implicit: the conjugate gradients that solve the system: "pcg" (Volcano's own) or "faer_cg" (faer's, in
    /// a build with `--features faer`; the measuring instrument of `volcano_core::solve::LinearSolver`).
    #[param(unit = "", default)]
    pub linear_solver: LinearSolver,
    /// Latent heat of crystallisation released over a band of temperatures (the enthalpy method; explicit steps
    /// only): `{ latent_heat_j_kg, specific_heat_j_kg_k, solidus_k, liquidus_k }`, each taken from the scene's
    /// material where left out (`latent_heat = {}`: the material's). Off: the paper's model.
    #[param(unit = "", default)]
    pub latent_heat: Option<LatentHeatParams>,
    /// The evolving mountain's rock in the conduction (a cache of `boundary.heat_slot`).
    #[serde(skip)]
    rock: Option<ActiveRock>,
    /// The lava-lava and lava-mountain coefficients of the implicit step, kept so that their allocations are
    /// reused (not state; see `PairData::rebuild_rows`).
    #[serde(skip)]
    coefficients: (PairData<f32>, PairData<f32>),
}

/// Latent heat of crystallisation: the lava's specific enthalpy per heat capacity is
/// H(T) = T + (L / c) phi(T), phi the melt fraction, 0 below the solidus and 1 above the liquidus, linear
/// between. The explicit step adds the conducted heat to H and takes T back from it (H is strictly increasing),
/// so the latent heat is released exactly as the lava crosses the band, whatever the step, and sum m H is
/// conserved where sum m T was.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LatentHeat {
    /// L, J/kg (basaltic melts about 4e5).
    pub latent_heat_j_kg: f32,
    /// c, J/(kg K) (basalt about 1200).
    pub specific_heat_j_kg_k: f32,
    /// Below it the lava is all crystal, K.
    pub solidus_k: f32,
    /// Above it all melt, K.
    pub liquidus_k: f32,
}

/// The `latent_heat` table as written: what it leaves out comes from the scene's material.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LatentHeatParams {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub latent_heat_j_kg: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub specific_heat_j_kg_k: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub solidus_k: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub liquidus_k: Option<f32>,
}

impl LatentHeatParams {
    /// The latent heat with the material's values where the table leaves them out, or the first key that
    /// neither gives.
    pub fn resolve(&self, scene: &SceneConfig) -> Result<LatentHeat, &'static str> {
        let m = scene.material_properties();
        let ml = m.and_then(|m| m.latent_heat);
        Ok(LatentHeat {
            latent_heat_j_kg: self.latent_heat_j_kg.or(ml.map(|l| l.0)).ok_or("latent_heat.latent_heat_j_kg")?,
            specific_heat_j_kg_k: self
                .specific_heat_j_kg_k
                .or(m.map(|m| m.specific_heat_j_kg_k))
                .ok_or("latent_heat.specific_heat_j_kg_k")?,
            solidus_k: self.solidus_k.or(ml.map(|l| l.1)).ok_or("latent_heat.solidus_k")?,
            liquidus_k: self.liquidus_k.or(ml.map(|l| l.2)).ok_or("latent_heat.liquidus_k")?,
        })
    }
}

impl LatentHeat {
    /// L / c, K.
    fn scale_k(&self) -> f64 {
        f64::from(self.latent_heat_j_kg) / f64::from(self.specific_heat_j_kg_k)
    }

    /// H(T), K.
    pub fn enthalpy_k(&self, t: f64) -> f64 {
        let (lo, hi) = (f64::from(self.solidus_k), f64::from(self.liquidus_k));
        t + self.scale_k() * ((t - lo) / (hi - lo)).clamp(0.0, 1.0)
    }

    /// T(H), the inverse of [`Self::enthalpy_k`].
    pub fn temperature_k(&self, h: f64) -> f64 {
        let (lo, hi, s) = (f64::from(self.solidus_k), f64::from(self.liquidus_k), self.scale_k());
        if h <= lo {
            h
        } else if h >= hi + s {
            h - s
        } else {
            lo + (h - lo) / (1.0 + s / (hi - lo))
        }
    }

    fn problems(&self) -> Vec<ParamProblem> {
        let mut p = Vec::new();
        let positive = |x: f32| x.is_finite() && x > 0.0;
        for (key, v) in [
            ("latent_heat.latent_heat_j_kg", self.latent_heat_j_kg),
            ("latent_heat.specific_heat_j_kg_k", self.specific_heat_j_kg_k),
            ("latent_heat.solidus_k", self.solidus_k),
        ] {
            if !positive(v) {
                p.push(ParamProblem { key, value: v.to_string(), message: "must be > 0".into() });
            }
        }
        if !(self.liquidus_k.is_finite() && self.liquidus_k > self.solidus_k) {
            p.push(ParamProblem {
                key: "latent_heat.liquidus_k",
                value: self.liquidus_k.to_string(),
                message: format!("must be above the solidus ({} K)", self.solidus_k),
            });
        }
        p
    }
}

/// The evolving mountain's rock that takes part in the conduction: a cache of the `heat_slot` column, rebuilt
/// from it when absent (a resumed run) or when the mountain changed.
#[derive(Debug, Clone, Default)]
struct ActiveRock {
    /// The boundary count it was built for.
    count: usize,
    /// Boundary index of each joined rock particle, in the order of joining (slot k + 1).
    active: Vec<u32>,
    /// Every rock neighbour of each joined particle (boundary indices, itself excluded), joined or not.
    rows: NeighborList,
    /// The pair coefficients C_bc of `rows` (static: the rock neither moves nor changes its volume).
    coef: PairData<f32>,
    /// How many of each joined particle's rock neighbours (in `rows`) are still at rest: only where it is not
    /// zero can more rock join.
    open: Vec<u32>,
}

impl ActiveRock {
    /// Adds `new` (ascending boundary indices, none joined yet) to the conduction.
    /// `coef(b, c)`: the pair coefficient of rock particles b and c.
    fn join(
        &mut self,
        grid: &Grid,
        new: &[u32],
        bx: &[glam::Vec3A],
        slot: &mut [u32],
        h: f32,
        coef: &(impl Fn(usize, usize) -> f32 + Sync),
    ) {
        if new.is_empty() {
            return;
        }
        let at: Vec<glam::Vec3A> = new.iter().map(|&b| bx[b as usize]).collect();
        let found = NeighborList::build(&at, None, grid, h, false);
        let own = |k: usize| found.of(k).iter().copied().filter(move |&c| c != new[k]);
        let rows = NeighborList::from_row_fn(
            new.len(),
            |k| own(k).count(),
            |k, row| {
                for (o, c) in row.iter_mut().zip(own(k)) {
                    *o = c;
                }
            },
        );
        self.coef.append(&PairData::build(&rows, |k, c| coef(new[k] as usize, c as usize)));
        self.rows.append(&rows);
        let first = self.active.len();
        for &b in new {
            self.active.push(b);
            slot[b as usize] = self.active.len() as u32;
        }
        for (k, &b) in new.iter().enumerate() {
            let row = rows.of(k);
            self.open.push(row.iter().filter(|&&c| slot[c as usize] == 0).count() as u32);
            // Each earlier-joined neighbour that lists b has one neighbour fewer at rest. (The lists are
            // symmetric but for pairs at the support radius's rounding edge: count only where b is listed.)
            for &c in row {
                if let Some(j) = slot[c as usize].checked_sub(1).map(|j| j as usize).filter(|&j| j < first)
                    && self.rows.of(j).contains(&b)
                {
                    self.open[j] = self.open[j].saturating_sub(1);
                }
            }
        }
    }

    /// The joined rock's lava neighbours in slot order, from the transposed lava-rock lists `around` of the
    /// rock `touched` (ascending; every rock touching lava has joined).
    fn lava_rows(&self, around: &NeighborList, touched: &[u32]) -> NeighborList {
        around.select_rows(self.active.len(), |k| touched.binary_search(&self.active[k]).ok())
    }

    /// Rock neighbours of `seeds` that have not joined, ascending and once each.
    fn at_rest_around(&self, seeds: impl Iterator<Item = usize>, slot: &[u32]) -> Vec<u32> {
        let mut v: Vec<u32> =
            seeds.flat_map(|k| self.rows.of(k).iter().copied()).filter(|&c| slot[c as usize] == 0).collect();
        v.par_sort_unstable();
        v.dedup();
        v
    }
}

/// How the lava's rock neighbours enter the operator.
#[derive(Clone, Copy)]
enum RockU<'a> {
    /// A fixed mountain's temperatures and the scale s_b of u = s_b T. Read only at the lava's mountain
    /// neighbours: no per-step work over the whole mountain.
    Fixed(&'a [f32], f64),
    /// The evolving rock's slots (`heat_slot`): the unknown of boundary particle b is n + slot[b] - 1.
    Evolving(&'a [u32]),
}

/// The evolving rock's rows of the operator (see [`Conduction::rows_b`]).
struct RockOperator<'a> {
    /// Each joined rock particle's lava neighbours (slot order) and their coefficients.
    bl: &'a NeighborList,
    c_bl: PairData<f32>,
    /// Its rock neighbours (boundary indices) and their kept coefficients.
    bb: &'a NeighborList,
    c_bb: &'a PairData<f32>,
    /// `heat_slot`: 0 for rock at rest.
    slot: &'a [u32],
}

/// The linear operator of one step: symmetric pair coefficients C over the unknowns (lava, then the mountain
/// when it evolves), thermal masses and the scale s (u = s T).
struct Conduction<'a> {
    n: usize,
    ll: &'a NeighborList,
    c_ll: PairData<f32>,
    /// Lava-mountain pairs with their coefficients (absent when insulated or without mountain).
    lb: Option<(&'a NeighborList, PairData<f32>)>,
    /// Rock rows when the mountain evolves, one per joined rock particle in slot order: rock-lava (the transpose
    /// of `lb`), and the rock-rock pairs with their static coefficients (boundary indices; only pairs whose other
    /// end has a slot count, rock at rest insulates).
    rows_b: Option<RockOperator<'a>>,
    /// The mountain's temperatures where the lava meets it: fixed, or unknowns of the evolving rock.
    rock_u: Option<RockU<'a>>,
    mass: Vec<f64>,
    s: Vec<f64>,
}

impl Conduction<'_> {
    fn unknowns(&self) -> usize {
        self.mass.len()
    }

    /// out_i = sum_j C_ij (u_j - u_i) over unknown neighbours, plus sum_b C_ib (u_b - u_i) over a fixed mountain
    /// (its u_b times `fixed_scale`: 1 for the full flux, 0 for the homogeneous part of the implicit operator).
    fn flux(&self, u: &[f64], fixed_scale: f64, out: &mut [f64]) {
        let n = self.n;
        let (lava, rock) = out.split_at_mut(n);
        lava.par_iter_mut().enumerate().for_each(|(i, o)| {
            let ui = u[i];
            let mut acc = 0.0f64;
            for (&j, &c) in self.ll.of(i).iter().zip(self.c_ll.row(i)) {
                acc += f64::from(c) * (u[j as usize] - ui);
            }
            if let Some((lb, c_lb)) = &self.lb {
                for (&b, &c) in lb.of(i).iter().zip(c_lb.row(i)) {
                    let ub = match self.rock_u {
                        Some(RockU::Fixed(tb, scale)) => fixed_scale * (scale * f64::from(tb[b as usize])),
                        Some(RockU::Evolving(slot)) => u[n + slot[b as usize] as usize - 1],
                        None => 0.0,
                    };
                    acc += f64::from(c) * (ub - ui);
                }
            }
            *o = acc;
        });
        if let Some(RockOperator { bl, c_bl, bb, c_bb, slot }) = &self.rows_b {
            rock.par_iter_mut().enumerate().for_each(|(b, o)| {
                let ub = u[n + b];
                let mut acc = 0.0f64;
                for (&i, &c) in bl.of(b).iter().zip(c_bl.row(b)) {
                    acc += f64::from(c) * (u[i as usize] - ub);
                }
                for (&k, &c) in bb.of(b).iter().zip(c_bb.row(b)) {
                    if let Some(k) = slot[k as usize].checked_sub(1) {
                        acc += f64::from(c) * (u[n + k as usize] - ub);
                    }
                }
                *o = acc;
            });
        }
    }

    /// sum_j C_ij over every neighbour (fixed mountain included): the diagonal of the homogeneous operator.
    fn row_sums(&self) -> Vec<f64> {
        let n = self.n;
        (0..self.unknowns())
            .into_par_iter()
            .map(|i| {
                if i < n {
                    let mut s: f64 = self.c_ll.row(i).iter().map(|&c| f64::from(c)).sum();
                    if let Some((_, c_lb)) = &self.lb {
                        s += c_lb.row(i).iter().map(|&c| f64::from(c)).sum::<f64>();
                    }
                    s
                } else {
                    let RockOperator { c_bl, bb, c_bb, slot, .. } = self.rows_b.as_ref().expect("mountain rows");
                    let b = i - n;
                    let joined = bb.of(b).iter().zip(c_bb.row(b)).filter(|(k, _)| slot[**k as usize] > 0);
                    c_bl.row(b).iter().map(|&c| f64::from(c)).sum::<f64>()
                        + joined.map(|(_, &c)| f64::from(c)).sum::<f64>()
                }
            })
            .collect()
    }
}

#[inline]
/// [`harmonic`] in four lanes.
pub(crate) fn harmonic4(a: Vec4, b: Vec4) -> Vec4 {
    let s = a + b;
    let h = Vec4::select(s.cmpgt(Vec4::ZERO), 2.0 * a * b / s, Vec4::ZERO);
    Vec4::select(a.cmpeq(b), a, h)
}

/// The harmonic mean 2 a b / (a + b) of two pair properties (diffusivities here, viscosities in `viscosity`),
/// exactly `a` when they are equal; 0 when both are 0.
pub(crate) fn harmonic(a: f32, b: f32) -> f32 {
    // Equal values (most pairs) need no division.
    if a == b {
        a
    } else if a + b > 0.0 {
        2.0 * a * b / (a + b)
    } else {
        0.0
    }
}

/// The rock's diffusivity without `mountain_conductivity_m2_s` or a scene material, m^2/s (basalt rock).
pub const DEFAULT_ROCK_DIFFUSIVITY_M2_S: f32 = 1e-6;

impl Heat {
    fn uses_mountain(&self) -> bool {
        self.mountain != MountainHeat::Insulated
    }

    /// The rock's diffusivity: the stage's, else the scene material's, else basalt rock's, m^2/s.
    pub fn mountain_k(&self, scene: &SceneConfig) -> f32 {
        self.mountain_conductivity_m2_s
            .or(scene.material_properties().map(|m| m.rock_diffusivity_m2_s))
            .unwrap_or(DEFAULT_ROCK_DIFFUSIVITY_M2_S)
    }

    /// The latent heat with the material's values filled in (none without `latent_heat`).
    fn latent(&self, scene: &SceneConfig) -> Result<Option<LatentHeat>, StageError> {
        self.latent_heat.map(|l| l.resolve(scene).map_err(unset_error)).transpose()
    }

    /// Pair diffusivity factor of the coefficient: k_ij (harmonic) or 1 (paper: k sits in u).
    fn pair_k(&self, ki: f32, kj: f32) -> f32 {
        match self.form {
            HeatForm::Harmonic => harmonic(ki, kj),
            HeatForm::Paper => 1.0,
        }
    }

    /// Whether a step can be solved implicitly: always with `implicit`, never with `explicit`; with `auto` unless
    /// the time step's longest dt fits in half of its substeps at the lattice's explicit limit (that of a particle
    /// with a full lattice neighbourhood at the largest diffusivity the lava, bounded by the stages that write
    /// its conductivity, and the rock can have): a particle compressed, or beside a fixed wall's face (whose
    /// pairs count up to twice, [`WallFace`]), sees up to about twice the lattice's rate and still stays within
    /// them. Latent heat takes explicit steps only (past them the run stops). For the memory estimate.
    fn may_solve_implicitly(&self, m: &MemoryInputs<'_>) -> bool {
        match self.method {
            Integration::Explicit => false,
            Integration::Implicit => true,
            Integration::Auto if self.latent_heat.is_some() => false,
            Integration::Auto => {
                let lava = self.conductivity_m2_s.or_else(|| m.column_max(Phase::Lava, attrs::CONDUCTIVITY.name));
                let Some(k) = lava.filter(|k| k.is_finite()) else { return true };
                let k = if self.uses_mountain() { k.max(self.mountain_k(m.scene)) } else { k };
                let scene = m.scene;
                let rate = with_kernel!(scene.kernel, K => {
                    lattice_diffusion_rate(&K::new(scene.support_m()), scene.spacing_m)
                });
                let limit = 1.0 / (f64::from(k) * rate);
                let fits = f64::from(scene.time_step.max_dt_s()) <= limit * f64::from(AUTO_MAX_SUBSTEPS) / 2.0;
                !fits
            }
        }
    }

    /// How a step of `dt` is taken against its explicit limit: `Some(n)`, n equal explicit substeps (one
    /// within the limit); `None`, the implicit solve; an error for `explicit` over the limit.
    fn plan(&self, dt: f64, dt_limit: f64) -> Result<Option<u32>, StageError> {
        match self.method {
            Integration::Implicit => Ok(None),
            Integration::Explicit if dt > dt_limit => Err(explicit_limit(dt, dt_limit)),
            Integration::Explicit => Ok(Some(1)),
            Integration::Auto => {
                let n = ((dt / dt_limit).ceil() as u32).max(1);
                if n > AUTO_MAX_SUBSTEPS && self.latent_heat.is_some() {
                    return Err(StageError::Unstable {
                        quantity: "heat time step".into(),
                        value: dt,
                        reason: format!(
                            "latent_heat takes explicit steps, and this one needs {n} substeps of the limit \
                             {dt_limit:.3e} s (auto takes up to {AUTO_MAX_SUBSTEPS}); lower the time step"
                        ),
                    });
                }
                Ok((n <= AUTO_MAX_SUBSTEPS).then_some(n))
            }
        }
    }

    /// The report of an explicit step in `substeps` (with `auto`, their number and `implicit` = 0).
    fn explicit_report(&self, report: StageReport, substeps: u32) -> StageReport {
        let report = match self.method {
            Integration::Auto => report.counter("explicit_substeps", f64::from(substeps)),
            _ => report,
        };
        self.method.report_choice(report, false)
    }

    /// u = s T: s = 1 (harmonic) or k (paper).
    fn scale(&self, k: f32) -> f64 {
        match self.form {
            HeatForm::Harmonic => 1.0,
            HeatForm::Paper => f64::from(k),
        }
    }
}

impl Heat {
    /// Brings the evolving mountain's joined rock up to this step (see the module doc): the cache from the
    /// `heat_slot` column when absent, at the first step the rock that a mountain of uneven temperature already
    /// conducts through, then the rock touching lava (`touched`, ascending) and one layer at rest around every
    /// rock particle that touches lava or differs from a rock neighbour by more than `tolerance_k`.
    fn join_rock(
        &mut self,
        first_step: bool,
        scene: &SceneConfig,
        grid: &Grid,
        boundary: &mut PhaseStore,
        touched: &[u32],
    ) -> Result<(), StageError> {
        let h = scene.support_m();
        let ([xc, tc, vc], [sc]) = boundary
            .columns_split([attrs::POSITION.name, attrs::TEMPERATURE.name, attrs::VOLUME.name], [HEAT_SLOT.name])?;
        let kind = || StageError::Failed("heat: a rock column of an unexpected type".into());
        let (bx, tb, bv) =
            (xc.as_vec3().ok_or_else(kind)?, tc.as_f32().ok_or_else(kind)?, vc.as_f32().ok_or_else(kind)?);
        let slot = sc.as_u32_mut().ok_or_else(kind)?;
        let kr = self.mountain_k(scene);
        let (rho0, kb) = (scene.rest_density_kg_m3(), self.pair_k(kr, kr));
        with_kernel!(scene.kernel, K => {
            let w = DiffusionWeight::new(K::new(h), scene.spacing_m);
            let coef = |b: usize, c: usize| rho0 * bv[b] * bv[c] * w.weight((bx[b] - bx[c]).length()) * kb;
            self.join_rock_with(first_step, scene, grid, bx, tb, slot, touched, &coef)
        })
    }

    /// [`Heat::join_rock`] with the rock's columns and its pair coefficients.
    #[allow(clippy::too_many_arguments)]
    fn join_rock_with(
        &mut self,
        first_step: bool,
        scene: &SceneConfig,
        grid: &Grid,
        bx: &[glam::Vec3A],
        tb: &[f32],
        slot: &mut [u32],
        touched: &[u32],
        coef: &(impl Fn(usize, usize) -> f32 + Sync),
    ) -> Result<(), StageError> {
        let (h, tol) = (scene.support_m(), self.tolerance_k);
        if self.rock.as_ref().is_none_or(|r| r.count != bx.len()) {
            let mut joined: Vec<(u32, u32)> =
                slot.iter().enumerate().filter(|(_, s)| **s > 0).map(|(b, &s)| (s, b as u32)).collect();
            joined.sort_unstable();
            if joined.iter().enumerate().any(|(k, &(s, _))| s as usize != k + 1) {
                return Err(StageError::Failed(
                    "heat: the mountain's heat_slot column is not a numbering 1..n of the joined rock (a damaged \
                     checkpoint?)"
                        .into(),
                ));
            }
            let active: Vec<u32> = joined.iter().map(|&(_, b)| b).collect();
            slot.fill(0);
            let mut rock = ActiveRock { count: bx.len(), ..Default::default() };
            rock.join(grid, &active, bx, slot, h, coef);
            if first_step && active.is_empty() && tb.iter().any(|&t| t != tb[0]) {
                // Rock of uneven temperature conducts before any lava arrives: the particles with a rock
                // neighbour more than `tol` apart, once over the whole mountain.
                let all = NeighborList::build(bx, None, grid, h, true);
                let uneven: Vec<u32> = (0..bx.len() as u32)
                    .into_par_iter()
                    .filter(|&b| all.of(b as usize).iter().any(|&c| (tb[b as usize] - tb[c as usize]).abs() > tol))
                    .collect();
                rock.join(grid, &uneven, bx, slot, h, coef);
            }
            self.rock = Some(rock);
        }
        let Some(rock) = self.rock.as_mut() else { return Ok(()) };
        let new: Vec<u32> = touched.iter().copied().filter(|&b| slot[b as usize] == 0).collect();
        rock.join(grid, &new, bx, slot, h, coef);
        // Seeds: rock touching lava, and joined rock that differs from a neighbour; around them, rock at rest
        // joins. Only joined rock with neighbours at rest can seed.
        let open = &rock.open;
        let uneven: Vec<usize> = (0..rock.active.len())
            .into_par_iter()
            .filter(|&k| {
                let t = tb[rock.active[k] as usize];
                open[k] > 0 && rock.rows.of(k).iter().any(|&c| (t - tb[c as usize]).abs() > tol)
            })
            .collect();
        let touch_slots = touched.iter().map(|&b| slot[b as usize] as usize - 1).filter(|&k| open[k] > 0);
        let halo = rock.at_rest_around(touch_slots.chain(uneven), slot);
        rock.join(grid, &halo, bx, slot, h, coef);
        Ok(())
    }

    /// The explicit step in fused passes with no per-pair storage: one pass over each lava particle's pairs gives
    /// its flux, its row sum for the stability limit and its new temperature (the cost of a density pass plus
    /// the pair coefficients); with an evolving mountain (`evolving`) the same pass does the joined rock's rows
    /// (its lava pairs, whose coefficients it computes as the lava's rows do, bit for bit, and its rock pairs
    /// with their kept coefficients), both from the temperatures at the (sub)step's start; `rock_lava` is the
    /// joined rock's lava rows ([`ActiveRock::lava_rows`]). Over the limit: an error, or with `auto` equal
    /// substeps within it (a pass each), or past `AUTO_MAX_SUBSTEPS` nothing written and `None` (the implicit
    /// step follows).
    #[allow(clippy::too_many_arguments)]
    fn explicit_rows(
        &self,
        scene: &SceneConfig,
        nb: &Neighbors,
        lava: &mut volcano_core::PhaseStore,
        boundary: &mut volcano_core::PhaseStore,
        with_rock: bool,
        rock_lava: Option<&NeighborList>,
        dt: f64,
    ) -> Result<Option<StageReport>, StageError> {
        let (rho0, n) = (scene.rest_density_kg_m3(), lava.len());
        let kc = self.conductivity_m2_s.unwrap_or(0.0);
        let kb = self.mountain_k(scene);
        let latent = self.latent(scene)?;
        let lb = if with_rock { Some(nb.require(Phase::Lava, Phase::Boundary)?) } else { None };
        let ll = nb.require(Phase::Lava, Phase::Lava)?;
        let rock = rock_lava.zip(self.rock.as_ref()).map(|(bl, r)| (r, bl));
        let mut t_now = lava.f32(attrs::TEMPERATURE.name)?.to_vec();
        let mut t_rock: Vec<f32> = match &rock {
            Some((r, _)) => {
                let tb = boundary.f32(attrs::TEMPERATURE.name)?;
                r.active.iter().map(|&b| tb[b as usize]).collect()
            }
            None => Vec::new(),
        };
        let (dt_limit, substeps, heat) = {
            let x = lava.vec3(attrs::POSITION.name)?;
            let m = lava.f32(attrs::MASS.name)?;
            let kcol = if self.conductivity_m2_s.is_some() { None } else { Some(lava.f32(attrs::CONDUCTIVITY.name)?) };
            let (bx, bv, tb_start) = if with_rock {
                (
                    boundary.vec3(attrs::POSITION.name)?,
                    boundary.f32(attrs::VOLUME.name)?,
                    boundary.f32(attrs::TEMPERATURE.name)?,
                )
            } else {
                (&[][..], &[][..], &[][..])
            };
            let slot = if rock.is_some() { boundary.u32(HEAT_SLOT.name)? } else { &[][..] };
            let face = Face::of(self, boundary, scene)?;
            // One pass: each particle's flux from temperatures `t` (lava), `tb` (the mountain by boundary index)
            // and `tr` (the joined rock, slot order), the largest rate and the first bad k.
            let pass = |t: &[f32], tb: &[f32], tr: &[f32], flux: &mut [f32], rflux: &mut [f32]| {
                let cols = LavaRows { x, m, t, ll, rock: lb.map(|lb| (bx, bv, tb, lb)), face, rho0, kb };
                let rows = rock.as_ref().map(|(r, bl)| RockRows { r, bl, slot, tr });
                // Dispatch once on the kernel, the form and whether k is one value, so the pair loop inlines it
                // all.
                with_kernel!(scene.kernel, K => {
                    let w = DiffusionWeight::new(K::new(scene.support_m()), scene.spacing_m);
                    match (self.form, kcol) {
                        (HeatForm::Harmonic, Some(kc)) => {
                            cols.explicit(&w, flux, |i| kc[i], harmonic, harmonic4, |_| 1.0, rows, rflux)
                        }
                        (HeatForm::Harmonic, None) => {
                            cols.explicit(&w, flux, |_| kc, harmonic, harmonic4, |_| 1.0, rows, rflux)
                        }
                        (HeatForm::Paper, Some(kc)) => {
                            cols.explicit(&w, flux, |i| kc[i], |_, _| 1.0, |_, _| Vec4::ONE, |k| k, rows, rflux)
                        }
                        (HeatForm::Paper, None) => {
                            cols.explicit(&w, flux, |_| kc, |_, _| 1.0, |_, _| Vec4::ONE, |k| k, rows, rflux)
                        }
                    }
                })
            };
            let mut flux = vec![0.0f32; n];
            let mut rflux = vec![0.0f32; t_rock.len()];
            let (rate_max, bad) = pass(&t_now, tb_start, &t_rock, &mut flux, &mut rflux);
            if let Some((i, k)) = bad {
                return Err(bad_k(i, k));
            }
            let dt_limit = if rate_max > 0.0 { 1.0 / rate_max } else { f64::INFINITY };
            // The coefficients (and the conductivities checked above) do not change within the step, so neither
            // does the limit: the first pass plans the step, the later substeps only need its flux.
            let Some(substeps) = self.plan(dt, dt_limit)? else {
                return Ok(None);
            };
            let h = dt / f64::from(substeps);
            let mass_b: Vec<f32> = match &rock {
                Some((r, _)) => r.active.iter().map(|&b| rho0 * bv[b as usize]).collect(),
                None => Vec::new(),
            };
            // Later substeps read the joined rock's new temperatures by boundary index: a copy of the column
            // (only with an evolving mountain past one substep).
            let mut tb_now: Vec<f32> = Vec::new();
            for step in 0..substeps {
                if step > 0 {
                    if let Some((r, _)) = &rock {
                        if tb_now.is_empty() {
                            tb_now.extend_from_slice(tb_start);
                        }
                        for (&b, &t) in r.active.iter().zip(&t_rock) {
                            tb_now[b as usize] = t;
                        }
                    }
                    let tb = if tb_now.is_empty() { tb_start } else { &tb_now };
                    pass(&t_now, tb, &t_rock, &mut flux, &mut rflux);
                }
                match &latent {
                    None => t_now.par_iter_mut().enumerate().for_each(|(i, t)| {
                        *t = (f64::from(*t) + h * f64::from(flux[i]) / f64::from(m[i])) as f32;
                    }),
                    // The enthalpy method: the heat goes into H, T follows from it.
                    Some(l) => t_now.par_iter_mut().enumerate().for_each(|(i, t)| {
                        let hi = l.enthalpy_k(f64::from(*t)) + h * f64::from(flux[i]) / f64::from(m[i]);
                        *t = l.temperature_k(hi) as f32;
                    }),
                }
                t_rock.par_iter_mut().enumerate().for_each(|(k, t)| {
                    *t = (f64::from(*t) + h * f64::from(rflux[k]) / f64::from(mass_b[k])) as f32;
                });
            }
            // sum m T, or with latent heat sum m H (what the exchange conserves).
            let enthalpy = |t: f32| latent.map_or(f64::from(t), |l| l.enthalpy_k(f64::from(t)));
            let heat = sum_f64(n, |i| f64::from(m[i]) * enthalpy(t_now[i]))
                + sum_f64(t_rock.len(), |k| f64::from(mass_b[k]) * f64::from(t_rock[k]));
            (dt_limit, substeps, heat)
        };
        lava.f32_mut(attrs::TEMPERATURE.name)?.copy_from_slice(&t_now);
        let mut report =
            StageReport::default().counter("explicit_dt_limit_s", dt_limit).counter("heat_content_kg_k", heat);
        if let Some((r, _)) = &rock {
            let tb = boundary.f32_mut(attrs::TEMPERATURE.name)?;
            for (&b, &t) in r.active.iter().zip(&t_rock) {
                tb[b as usize] = t;
            }
            report = report.counter("active_rock", r.active.len() as f64);
        }
        Ok(Some(self.explicit_report(report, substeps)))
    }
}

/// The joined rock's rows for the fused explicit pass: its lava rows `bl` (slot order), the rock-rock lists and
/// kept coefficients of `r`, the slots and the joined rock's temperatures `tr` (slot order).
struct RockRows<'a> {
    r: &'a ActiveRock,
    bl: &'a NeighborList,
    slot: &'a [u32],
    tr: &'a [f32],
}

/// A fixed mountain's positions, volumes, temperatures and the lava-mountain lists.
type Rock<'a> = (&'a [glam::Vec3A], &'a [f32], &'a [f32], &'a NeighborList);

/// The fixed mountain's temperature on its face ([`WallFace`]): the rock's normals and face depths.
#[derive(Clone, Copy)]
struct Face<'a> {
    normal: &'a [glam::Vec3A],
    depth: &'a [f32],
    wall: WallFace,
}

impl<'a> Face<'a> {
    /// With a fixed mountain (the evolving rock conducts: its contact with the lava lies midway between them,
    /// on the face, by itself).
    fn of(heat: &Heat, boundary: &'a PhaseStore, scene: &SceneConfig) -> Result<Option<Self>, StageError> {
        if heat.mountain != MountainHeat::Fixed || boundary.is_empty() {
            return Ok(None);
        }
        Ok(Some(Face {
            normal: boundary.vec3(attrs::NORMAL.name)?,
            depth: boundary.f32(attrs::FACE_DEPTH.name)?,
            wall: WallFace::new(scene.spacing_m),
        }))
    }

    /// beta of the pair (lava particle at `x`, rock particle b at `xb`).
    #[inline]
    fn factor(face: Option<Self>, x: glam::Vec3A, xb: glam::Vec3A, b: usize) -> f32 {
        face.map_or(1.0, |f| f.wall.factor(x, xb, f.normal[b], f.depth[b]))
    }
}

/// The columns the explicit lava-row pass reads.
struct LavaRows<'a> {
    x: &'a [glam::Vec3A],
    m: &'a [f32],
    t: &'a [f32],
    ll: &'a NeighborList,
    rock: Option<Rock<'a>>,
    face: Option<Face<'a>>,
    rho0: f32,
    kb: f32,
}

impl LavaRows<'_> {
    /// Each particle's M_i dT_i/dt = sum_j C_ij (u_j - u_i) into `out` (kg K / s); returns (largest
    /// s_i sum_j C_ij / M_i, first particle with k <= 0 and its k). Pair terms in f32 (C_ij and u_j - u_i are
    /// exactly antisymmetric, so the exchange conserves heat up to the rows' rounding), each row summed in f32
    /// and applied in f64 by the caller.
    // The closures are the form's pair law, each inlined into the pair loop.
    #[allow(clippy::too_many_arguments)]
    fn explicit<K: Kernel>(
        &self,
        w: &DiffusionWeight<K>,
        out: &mut [f32],
        k_of: impl Fn(usize) -> f32 + Sync,
        pair_k: impl Fn(f32, f32) -> f32 + Sync,
        pair_k4: impl Fn(Vec4, Vec4) -> Vec4 + Sync,
        scale: impl Fn(f32) -> f32 + Sync,
        rock_rows: Option<RockRows<'_>>,
        rock_out: &mut [f32],
    ) -> (f64, Option<(usize, f32)>) {
        let LavaRows { x, m, t, ll, rock, face, rho0, kb } = *self;
        let (ub_scale, inv_rho0) = (scale(kb), 1.0 / rho0);
        // A neighbour in two loads: (x, y, z, u = s T) in 16 bytes, so that one SIMD subtraction gives both the
        // offset and u_j - u_i, and (m, k) in 8.
        let xu: Vec<glam::Vec4> = (0..x.len())
            .into_par_iter()
            .map(|j| {
                let p = x[j];
                glam::Vec4::new(p.x, p.y, p.z, scale(k_of(j)) * t[j])
            })
            .collect();
        let mk: Vec<[f32; 2]> = (0..x.len()).into_par_iter().map(|j| [m[j], k_of(j)]).collect();
        type Acc = (f64, Option<(usize, f32)>);
        let lava_rows = update_reduce(
            out,
            || (0.0f64, None),
            |(rm, bad): Acc, i, out| {
                let (pi, [mi, ki]) = (xu[i], mk[i]);
                let (xi, ui) = (x[i], pi.w);
                // Four pairs at a time: the four neighbours' (x, y, z, u) transposed into lanes, the kernel, the
                // division and the pair diffusivity in SIMD. The last chunk is padded with i itself (zero
                // distance: G = 0, no exchange). Every pair is evaluated by this one formula from both ends, and
                // (m_i m_j) / rho0, G(r^2) and pair_k are symmetric bit for bit: C_ij = C_ji.
                let (pix, piy, piz, piu) = (Vec4::splat(pi.x), Vec4::splat(pi.y), Vec4::splat(pi.z), Vec4::splat(ui));
                let (mi4, ki4) = (Vec4::splat(mi), Vec4::splat(ki));
                let (mut flux4, mut sum4) = (Vec4::ZERO, Vec4::ZERO);
                let row = ll.of(i);
                for c in (0..row.len()).step_by(4) {
                    let j: [usize; 4] = std::array::from_fn(|l| row.get(c + l).map_or(i, |&j| j as usize));
                    let t = glam::Mat4::from_cols(xu[j[0]], xu[j[1]], xu[j[2]], xu[j[3]]).transpose();
                    let (dx, dy, dz, du) = (t.x_axis - pix, t.y_axis - piy, t.z_axis - piz, t.w_axis - piu);
                    let r2 = dx * dx + dy * dy + dz * dz;
                    let mj = Vec4::new(mk[j[0]][0], mk[j[1]][0], mk[j[2]][0], mk[j[3]][0]);
                    let kj = Vec4::new(mk[j[0]][1], mk[j[1]][1], mk[j[2]][1], mk[j[3]][1]);
                    let c = mi4 * mj * inv_rho0 * w.weight4(r2) * pair_k4(ki4, kj);
                    flux4 += c * du;
                    sum4 += c;
                }
                let (mut flux, mut sum) = (flux4.element_sum(), sum4.element_sum());
                if let Some((bx, bv, tb, lb)) = rock {
                    let pk = pair_k(ki, kb);
                    for &b in lb.of(i) {
                        let b = b as usize;
                        let c = mi * bv[b] * w.weight((xi - bx[b]).length()) * pk * Face::factor(face, xi, bx[b], b);
                        flux += c * (ub_scale * tb[b] - ui);
                        sum += c;
                    }
                }
                *out = flux;
                let bad = bad.or((!(ki.is_finite() && ki > 0.0)).then_some((i, ki)));
                (rm.max(f64::from(scale(ki) * sum) / f64::from(mi)), bad)
            },
            |a, b| (a.0.max(b.0), a.1.or(b.1)),
        );
        let (Some(RockRows { r, bl, slot, tr }), Some((bx, bv, _, _))) = (rock_rows, rock) else {
            return lava_rows;
        };
        // The joined rock's rows: M_b dT_b/dt = sum_i C_bi (u_i - u_b) + sum_c C_bc (u_c - u_b), C_bi as the lava's
        // rows compute it, C_bc kept; rock at rest (no slot) insulates.
        let rock_rate = update_reduce(
            rock_out,
            || 0.0f64,
            |rm, k, out| {
                let b = r.active[k] as usize;
                let ub = ub_scale * tr[k];
                let (mut flux, mut sum) = (0.0f32, 0.0f32);
                for &i in bl.of(k) {
                    let i = i as usize;
                    let c = m[i] * bv[b] * w.weight((x[i] - bx[b]).length()) * pair_k(k_of(i), kb);
                    flux += c * (scale(k_of(i)) * t[i] - ub);
                    sum += c;
                }
                for (&j, &c) in r.rows.of(k).iter().zip(r.coef.row(k)) {
                    if let Some(j) = slot[j as usize].checked_sub(1) {
                        flux += c * (ub_scale * tr[j as usize] - ub);
                        sum += c;
                    }
                }
                *out = flux;
                rm.max(f64::from(ub_scale * sum) / f64::from(rho0 * bv[b]))
            },
            f64::max,
        );
        (lava_rows.0.max(rock_rate), lava_rows.1)
    }
}

/// A lava particle whose diffusivity is not positive.
fn bad_k(i: usize, k: f32) -> StageError {
    StageError::Failed(format!(
        "lava particle {i} has thermal diffusivity {k} m^2/s; heat needs k > 0 (put state_transition before heat in \
         the file, or set conductivity_m2_s)"
    ))
}

/// The explicit step is above its stability limit.
fn explicit_limit(dt: f64, dt_limit: f64) -> StageError {
    StageError::Unstable {
        quantity: "heat time step".into(),
        value: dt,
        reason: format!(
            "explicit heat conduction is stable up to dt = {dt_limit:.3e} s here; lower the time step or set \
             method = \"implicit\""
        ),
    }
}

#[typetag::serde(name = "heat")]
impl Stage for Heat {
    fn accesses(&self) -> Vec<Access> {
        let mut v = vec![
            Access::read(Phase::Lava, attrs::POSITION),
            Access::read(Phase::Lava, attrs::MASS),
            Access::write(Phase::Lava, attrs::TEMPERATURE),
            Access::read_resource(NEIGHBORS),
        ];
        if self.conductivity_m2_s.is_none() {
            v.push(Access::read(Phase::Lava, attrs::CONDUCTIVITY));
        }
        if self.uses_mountain() {
            v.push(Access::read(Phase::Boundary, attrs::POSITION));
            v.push(Access::read(Phase::Boundary, attrs::VOLUME));
            if self.mountain == MountainHeat::Evolving {
                v.push(Access::write(Phase::Boundary, attrs::TEMPERATURE));
                v.push(Access::read(Phase::Boundary, HEAT_SLOT));
                v.push(Access::write(Phase::Boundary, HEAT_SLOT));
            } else {
                v.push(Access::read(Phase::Boundary, attrs::TEMPERATURE));
                v.push(Access::read(Phase::Boundary, attrs::NORMAL));
                v.push(Access::read(Phase::Boundary, attrs::FACE_DEPTH));
            }
        }
        v
    }

    /// An explicit step's scratch (the lava's temperatures and fluxes; with an evolving mountain the transposed
    /// lava-rock lists, the dense transpose's three arrays over the mountain, and the joined rock's lava rows,
    /// temperatures and fluxes), or where the implicit solve can come ([`Heat::may_solve_implicitly`]) the
    /// operator's kept coefficients (4 bytes a pair) and the solve's vectors (about 17 f64 per unknown). An
    /// evolving mountain keeps its joined rock's order and lists between steps (rows and coefficients, 4 bytes a
    /// pair each): here every rock particle joined, the worst case (only the rock the heat reaches joins).
    fn memory(&self, m: &MemoryInputs<'_>) -> Vec<MemoryItem> {
        let (n, nb) = (m.count(Phase::Lava), m.count(Phase::Boundary));
        let walls = self.uses_mountain() && nb > 0;
        let evolving = walls && self.mountain == MountainHeat::Evolving;
        let lb = if walls { m.pairs(Phase::Lava, Phase::Boundary) } else { 0 };
        let mut items = Vec::new();
        let (mut pairs, mut unknowns, mut explicit) = (0, n, 8 * n);
        if evolving {
            let bb = m.pairs(Phase::Boundary, Phase::Boundary);
            items.push(MemoryItem::resident("rock lists", 8 * nb + 2 * list_bytes(nb, bb, 4)));
            // The transposed wall pairs with their coefficients, and the rock's own.
            pairs += 2 * lb + bb;
            unknowns += nb;
            explicit += 20 * nb + 4 * lb + list_bytes(nb, lb, 4);
        }
        if !self.may_solve_implicitly(m) {
            items.push(MemoryItem::scratch("explicit pass", explicit));
            return items;
        }
        // The lava's coefficients with lava and mountain: their storage is kept between steps.
        let kept = list_bytes(n, m.pairs(Phase::Lava, Phase::Lava), 4) + list_bytes(n, lb, 4);
        items.push(MemoryItem::resident("pair coefficients", kept));
        items.push(MemoryItem::scratch("solve", 4 * pairs + 8 * n + 17 * 8 * unknowns));
        items
    }

    fn validate(&self, scene: &SceneConfig) -> Vec<ParamProblem> {
        let mut p = Vec::new();
        let positive = |x: f32| x.is_finite() && x > 0.0;
        if let Some(k) = self.conductivity_m2_s
            && !positive(k)
        {
            p.push(ParamProblem { key: "conductivity_m2_s", value: k.to_string(), message: "must be > 0".into() });
        }
        if let Some(k) = self.mountain_conductivity_m2_s
            && !positive(k)
        {
            p.push(ParamProblem {
                key: "mountain_conductivity_m2_s",
                value: k.to_string(),
                message: "must be > 0".into(),
            });
        }
        p.extend(implicit_checks("tolerance_k", self.tolerance_k, self.max_iterations));
        p.extend(linear_solver_checks(self.linear_solver));
        if let Some(l) = &self.latent_heat {
            match l.resolve(scene) {
                Ok(l) => p.extend(l.problems()),
                Err(key) => p.push(unset_problem(key)),
            }
            if self.method == Integration::Implicit {
                p.push(ParamProblem {
                    key: "method",
                    value: "implicit".into(),
                    message: "latent_heat takes explicit steps (explicit, or auto within its substeps)".into(),
                });
            }
        }
        p
    }

    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        let rho0 = ctx.scene.rest_density_kg_m3();
        let h = ctx.scene.support_m();
        let dt = f64::from(ctx.dt_s);
        let nb = ctx.resources.get::<Neighbors>(NEIGHBORS)?;
        let [lava, boundary, _] = ctx.store.phases_mut();
        let n = lava.len();
        if n == 0 {
            return Ok(StageReport::default());
        }
        let kb = self.mountain_k(ctx.scene);
        let with_rock = self.uses_mountain() && !boundary.is_empty();
        let evolving = with_rock && self.mountain == MountainHeat::Evolving;
        // The evolving rock: the rock touching lava joins, and the joined rock's lava rows (slot order) serve the
        // explicit pass and the implicit operator alike.
        let rock_lava = if evolving {
            let (around, touched) = nb.require(Phase::Lava, Phase::Boundary)?.transpose_active(boundary.len());
            let grid = nb.static_grid(Phase::Boundary).ok_or_else(|| {
                StageError::Failed(
                    "heat: an evolving mountain needs the mountain's grid of neighbor_search (its pairs with \"boundary\")"
                        .into(),
                )
            })?;
            self.join_rock(ctx.step == 0, ctx.scene, grid, boundary, &touched)?;
            self.rock.as_ref().map(|r| r.lava_rows(&around, &touched))
        } else {
            None
        };
        // Auto tries the fused explicit pass first: it measures the step's limit as it goes.
        if self.method != Integration::Implicit
            && let Some(report) =
                self.explicit_rows(ctx.scene, nb, lava, boundary, with_rock, rock_lava.as_ref(), dt)?
        {
            return Ok(report);
        }
        let x = lava.vec3(attrs::POSITION.name)?;
        let m = lava.f32(attrs::MASS.name)?;
        let k_lava: Vec<f32> = match self.conductivity_m2_s {
            Some(k) => vec![k; n],
            None => lava.f32(attrs::CONDUCTIVITY.name)?.to_vec(),
        };
        if let Some(i) = k_lava.iter().position(|k| !(k.is_finite() && *k > 0.0)) {
            return Err(bad_k(i, k_lava[i]));
        }
        let (mut c_ll, mut c_lb) = std::mem::take(&mut self.coefficients);
        let this = &*self;
        let t_lava = lava.f32(attrs::TEMPERATURE.name)?.to_vec();
        let (op, t_rock) = with_kernel!(ctx.scene.kernel, K => {
            let w = DiffusionWeight::new(K::new(h), ctx.scene.spacing_m);
            let ll = nb.require(Phase::Lava, Phase::Lava)?;
            c_ll.rebuild(ll, |i, j| {
                let j = j as usize;
                m[i] * m[j] / rho0 * w.weight((x[i] - x[j]).length()) * this.pair_k(k_lava[i], k_lava[j])
            });
            let mut mass: Vec<f64> = m.iter().map(|&v| f64::from(v)).collect();
            let mut s: Vec<f64> = k_lava.iter().map(|&k| this.scale(k)).collect();
            let (lb, rows_b, rock_u, t_rock) = if with_rock {
                let bx = boundary.vec3(attrs::POSITION.name)?;
                let bv = boundary.f32(attrs::VOLUME.name)?;
                let tb = boundary.f32(attrs::TEMPERATURE.name)?;
                let lb = nb.require(Phase::Lava, Phase::Boundary)?;
                let face = Face::of(this, boundary, ctx.scene)?;
                let c_ib = |i: usize, b: usize| {
                    m[i] * bv[b] * w.weight((x[i] - bx[b]).length())
                        * this.pair_k(k_lava[i], kb)
                        * Face::factor(face, x[i], bx[b], b)
                };
                c_lb.rebuild(lb, |i, b| c_ib(i, b as usize));
                if evolving {
                    let no_cache = || StageError::Failed("heat: no rock cache".into());
                    let rock = this.rock.as_ref().ok_or_else(no_cache)?;
                    let bl = rock_lava.as_ref().ok_or_else(no_cache)?;
                    let slot = boundary.u32(HEAT_SLOT.name)?;
                    let (active, na) = (&rock.active, rock.active.len());
                    let c_bl = PairData::build(bl, |k, i| c_ib(i as usize, active[k] as usize));
                    mass.extend(active.iter().map(|&b| f64::from(rho0 * bv[b as usize])));
                    s.extend(std::iter::repeat_n(this.scale(kb), na));
                    let t_rock = active.iter().map(|&b| tb[b as usize]).collect();
                    let rows_b = RockOperator { bl, c_bl, bb: &rock.rows, c_bb: &rock.coef, slot };
                    (Some((lb, c_lb)), Some(rows_b), Some(RockU::Evolving(slot)), t_rock)
                } else {
                    (Some((lb, c_lb)), None, Some(RockU::Fixed(tb, this.scale(kb))), Vec::new())
                }
            } else {
                (None, None, None, Vec::new())
            };
            (Conduction { n, ll, c_ll, lb, rows_b, rock_u, mass, s }, t_rock)
        });
        let nu = op.unknowns();
        let t_old: Vec<f64> =
            t_lava.iter().chain(if evolving { t_rock.as_slice() } else { &[] }).map(|&t| f64::from(t)).collect();
        let u_old: Vec<f64> = (0..nu).map(|i| op.s[i] * t_old[i]).collect();
        let sums = op.row_sums();
        // The explicit limit: dt s_i sum_j C_ij / M_i <= 1 for every unknown.
        let rate_max = max_f64(nu, |i| op.s[i] * sums[i] / op.mass[i]);
        let dt_limit = if rate_max > 0.0 { 1.0 / rate_max } else { f64::INFINITY };
        // The fused explicit passes handled every explicit step (and found this one past auto's substeps): the
        // implicit solve.
        let mut report = StageReport::default();
        let t_new: Vec<f64> = {
            let diag: Vec<f64> = (0..nu).map(|i| op.mass[i] / (op.s[i] * dt)).collect();
            // b = M T / dt + the fixed mountain's flux into the lava.
            let mut b = vec![0.0; nu];
            if matches!(op.rock_u, Some(RockU::Fixed(..))) {
                let zero = vec![0.0; nu];
                op.flux(&zero, 1.0, &mut b);
            }
            b.par_iter_mut().enumerate().for_each(|(i, bi)| *bi += diag[i] * u_old[i]);
            let precond: Vec<f64> = (0..nu).map(|i| 1.0 / (diag[i] + sums[i])).collect();
            let mut scratch = vec![0.0; nu];
            let apply = |u: &[[f64; 1]], out: &mut [[f64; 1]]| {
                let u: &[f64] = u.as_flattened();
                op.flux(u, 0.0, &mut scratch);
                out.par_iter_mut().enumerate().for_each(|(i, o)| o[0] = diag[i] * u[i] - scratch[i]);
            };
            let tol: Vec<f64> = (0..nu).map(|i| f64::from(self.tolerance_k) * op.s[i]).collect();
            let b: Vec<[f64; 1]> = b.into_iter().map(|v| [v]).collect();
            let mut u: Vec<[f64; 1]> = u_old.iter().map(|&v| [v]).collect();
            report = solve(self.linear_solver, apply, None::<&NoRows>, &b, &mut u, &precond, &tol, self.max_iterations)
                .into_report(report, "heat", "tolerance_k")?;
            (0..nu).map(|i| u[i][0] / op.s[i]).collect()
        };
        let heat = sum_f64(nu, |i| op.mass[i] * t_new[i]);
        let Conduction { c_ll, lb, .. } = op;
        self.coefficients = (c_ll, lb.map(|(_, c)| c).unwrap_or_default());
        let [lava, boundary, _] = ctx.store.phases_mut();
        let t = lava.f32_mut(attrs::TEMPERATURE.name)?;
        t.par_iter_mut().zip(&t_new[..n]).for_each(|(t, v)| *t = *v as f32);
        let mut report = report.counter("explicit_dt_limit_s", dt_limit).counter("heat_content_kg_k", heat);
        if let (true, Some(rock)) = (evolving, &self.rock) {
            let tb = boundary.f32_mut(attrs::TEMPERATURE.name)?;
            for (&b, v) in rock.active.iter().zip(&t_new[n..]) {
                tb[b as usize] = *v as f32;
            }
            report = report.counter("active_rock", rock.active.len() as f64);
        }
        Ok(self.method.report_choice(report, true))
    }
}

volcano_core::inventory::submit! {
    StageInfo {
        type_name: "heat",
        table2: Table2Column::HeatTransition,
        summary: "heat conduction lava-lava and lava-mountain (eq 4-5), explicit, implicit (conjugate gradients) or auto (explicit within its limit)",
        params: Heat::PARAMS,
        example: "method = \"explicit\"\nconductivity_m2_s = 1e-4",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The four-lane harmonic mean is the scalar one bit for bit (the viscosity's four-lane coefficients rest on
    /// it): equal values, zeros, one zero, and values spread over ten orders.
    #[test]
    fn the_four_lane_harmonic_mean_is_the_scalar_bits() {
        let v = [0.0f32, 1e-6, 3e-3, 0.5, 1.0, 1.0, 65.0, 2e4, 1e5, 7.3e3, 1e-6, 0.0];
        for a in v {
            let b4 = Vec4::new(v[0], v[3], v[6], v[9]);
            for b in [b4, Vec4::new(v[1], v[4], v[7], v[10]), Vec4::new(v[2], v[5], v[8], v[11]), Vec4::splat(a)] {
                let h = harmonic4(Vec4::splat(a), b);
                for l in 0..4 {
                    assert_eq!(h[l].to_bits(), harmonic(a, b[l]).to_bits(), "harmonic({a}, {})", b[l]);
                }
            }
        }
    }

    fn latent() -> LatentHeat {
        LatentHeat { latent_heat_j_kg: 4e5, specific_heat_j_kg_k: 1200.0, solidus_k: 1170.0, liquidus_k: 1180.0 }
    }

    /// H(T) = T + (L / c) phi(T) and its inverse: the band holds L / c = 333.3 K of enthalpy over its 10 K, and
    /// T(H(T)) = T everywhere (within 1e-9 K), below, in and above the band.
    #[test]
    fn latent_heat_enthalpy_and_temperature_are_inverse() {
        let l = latent();
        assert_eq!(l.enthalpy_k(1000.0), 1000.0);
        assert!((l.enthalpy_k(1180.0) - (1180.0 + 4e5 / 1200.0)).abs() < 1e-9);
        assert!((l.enthalpy_k(1175.0) - (1175.0 + 0.5 * 4e5 / 1200.0)).abs() < 1e-9);
        for k in 0..4000 {
            let t = 900.0 + 0.1 * f64::from(k);
            assert!((l.temperature_k(l.enthalpy_k(t)) - t).abs() < 1e-9, "T(H({t}))");
        }
    }

    /// Bad latent heat parameters, and latent heat with the implicit method, are named at load.
    #[test]
    fn latent_heat_problems_are_named() {
        let scene = crate::test_support::unit_scene("");
        let heat = |extra: &str| -> Heat { toml::from_str(extra).expect("heat") };
        let band = "latent_heat = { latent_heat_j_kg = 4e5, specific_heat_j_kg_k = 1200.0, solidus_k = 1180.0, \
                    liquidus_k = 1170.0 }";
        let p = heat(band).validate(&scene);
        assert!(p.iter().any(|p| p.key == "latent_heat.liquidus_k" && p.value == "1170"), "{p:?}");
        let ok = "latent_heat = { latent_heat_j_kg = 4e5, specific_heat_j_kg_k = 1200.0, solidus_k = 1170.0, \
                  liquidus_k = 1180.0 }";
        assert!(heat(ok).validate(&scene).is_empty());
        let p = heat(&format!("method = \"implicit\"\n{ok}")).validate(&scene);
        assert!(p.iter().any(|p| p.key == "method"), "{p:?}");
        // An incomplete table without a material names what is missing; with one, it takes the rest from it.
        let p = heat("latent_heat = { latent_heat_j_kg = 3e5 }").validate(&scene);
        assert!(p.iter().any(|p| p.key == "latent_heat.specific_heat_j_kg_k" && p.value == "none"), "{p:?}");
        let basalt = SceneConfig { material: Some(volcano_core::Material::Basalt), ..scene.clone() };
        let h = heat("latent_heat = { latent_heat_j_kg = 3e5 }");
        assert!(h.validate(&basalt).is_empty());
        let l = h.latent(&basalt).expect("resolved").expect("latent heat");
        assert_eq!(
            (l.latent_heat_j_kg, l.specific_heat_j_kg_k, l.solidus_k, l.liquidus_k),
            (3e5, 1200.0, 1273.0, 1473.0),
            "the table's L, the rest basalt's"
        );
        assert!(toml::from_str::<Heat>("latent_heat = { latent_heat = 4e5 }").is_err(), "an unknown key");
    }

    /// `auto`'s estimate holds the implicit solve's memory only where a step can come past its substeps: the
    /// longest dt against half of its four substeps at the lattice's limit (0.232 s^2 / k at two spacings: at
    /// 0.1 m 2.32e-3 / k s, against the unit scene's 10 ms steps), k the largest of the stage's own, the bound
    /// of the stages that write the conductivity column, and the rock's.
    #[test]
    fn auto_estimates_the_implicit_solve_only_where_its_steps_can_need_it() {
        use volcano_core::memory::ColumnMax;
        let scene = crate::test_support::unit_scene("");
        let heat =
            |extra: &str| -> Heat { toml::from_str(&format!("mountain = \"insulated\"\n{extra}")).expect("heat") };
        let solves = |h: &Heat, column_max: &[ColumnMax]| {
            let m = MemoryInputs {
                scene: &scene,
                peak: [1000, 0, 0],
                full_neighbourhood: 26,
                boundary_extent: [0.0; 3],
                column_max,
            };
            let items = h.memory(&m);
            let solve = items.iter().any(|i| i.what == "solve");
            assert_eq!(solve, !items.iter().any(|i| i.what == "explicit pass"), "{items:?}");
            solve
        };
        let auto = |k: f32| heat(&format!("method = \"auto\"\nconductivity_m2_s = {k}"));
        // k = 0.4: two limits are 11.6 ms, over the step; 0.5: 9.3 ms; 0.8 (four limits 11.6 ms): the margin.
        assert!(!solves(&auto(0.4), &[]));
        assert!(solves(&auto(0.5), &[]));
        assert!(solves(&auto(0.8), &[]));
        let bound = |max: Option<f32>| [ColumnMax { phase: Phase::Lava, attr: attrs::CONDUCTIVITY.name, max }];
        let column = heat("method = \"auto\"");
        assert!(!solves(&column, &bound(Some(0.4))), "the writers' bound");
        assert!(solves(&column, &bound(Some(0.5))));
        assert!(solves(&column, &bound(None)), "a writer without a bound");
        assert!(solves(&column, &[]), "no stage writes it");
        assert!(solves(&heat("method = \"implicit\"\nconductivity_m2_s = 1e-6"), &[]));
        assert!(!solves(&heat("method = \"explicit\"\nconductivity_m2_s = 1.0"), &[]));
        let rock = |k: f32| -> Heat {
            let text = format!("method = \"auto\"\nconductivity_m2_s = 0.4\nmountain_conductivity_m2_s = {k}");
            toml::from_str(&text).expect("heat")
        };
        assert!(!solves(&rock(0.4), &[]));
        assert!(solves(&rock(0.5), &[]), "the rock's k counts");
    }

    /// The rock's diffusivity: the stage's own, else the material's cold rock, else basalt rock's 1e-6 m^2/s.
    #[test]
    fn the_rock_takes_the_material_diffusivity_unless_set() {
        let scene = crate::test_support::unit_scene("material = \"artistic\"");
        let heat = |extra: &str| -> Heat { toml::from_str(extra).expect("heat") };
        assert_eq!(heat("").mountain_k(&scene), 1.5e-3);
        assert_eq!(heat("mountain_conductivity_m2_s = 2e-6").mountain_k(&scene), 2e-6);
        let plain = SceneConfig { material: None, ..scene };
        assert_eq!(heat("").mountain_k(&plain), DEFAULT_ROCK_DIFFUSIVITY_M2_S);
        assert_eq!(plain.rest_density_kg_m3(), 1000.0);
    }
}
