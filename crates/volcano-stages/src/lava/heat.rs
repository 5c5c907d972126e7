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
//!   step (`explicit_dt_limit_s`) and a step above it stops the run as unstable, naming the limit. With a
//!   fixed or insulated mountain it is one fused pass over each lava particle's pairs (flux, row sum and new
//!   temperature, no per-pair storage), four lava neighbours at a time in SIMD (0.75-0.92 of a density pass at
//!   100k lava particles, measured); with an evolving mountain it goes through the same operator as the
//!   implicit solve.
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
//! The mountain (`mountain`): `fixed` temperature (it heats or cools the lava and never changes), `evolving`
//! (its temperature is updated too, with mountain-mountain conduction through the rock, whose static neighbour
//! lists are built once), or `insulated` (no exchange).
//!
//! Accesses: reads `lava.position`, `lava.mass`, `lava.conductivity` (unless `conductivity_m2_s` is set),
//! `boundary.position` and `boundary.volume` (unless insulated), the resource `neighbors`; writes
//! `lava.temperature`; reads `boundary.temperature` (fixed) or writes it (evolving).

use glam::Vec4;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use volcano_core::kernel::{DiffusionWeight, Kernel};
use volcano_core::memory::{MemoryInputs, MemoryItem, list_bytes};
use volcano_core::neighbors::{Grid, NEIGHBORS, NeighborList, Neighbors, PairData};
use volcano_core::reduce::{max_f64, sum_f64, update_reduce};
use volcano_core::solve::{Integration, implicit_checks, pcg};
use volcano_core::stage::{Access, StageInfo, Table2Column};
use volcano_core::{ParamProblem, Phase, SceneConfig, Stage, StageError, StageReport, StepContext, attrs, with_kernel};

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
    /// Thermal diffusivity of the mountain rock, m^2/s (basalt rock about 1e-6).
    #[param(unit = "m^2/s", default = 1e-6)]
    pub mountain_conductivity_m2_s: f32,
    /// Implicit: largest temperature correction left when the iteration stops, K.
    #[param(unit = "K", default = 1e-4)]
    pub tolerance_k: f32,
    /// Implicit: conjugate-gradient iterations at most (more is reported as unstable).
    #[param(unit = "1", default = 500)]
    pub max_iterations: u32,
    /// Mountain-mountain lists (static) and the boundary count they were built for.
    #[serde(skip)]
    rock: Option<(usize, NeighborList)>,
    /// The lava-lava and lava-mountain coefficients of the implicit step, kept so that their allocations are
    /// reused (not state; see `PairData::rebuild_rows`).
    #[serde(skip)]
    coefficients: (PairData<f32>, PairData<f32>),
}

/// The linear operator of one step: symmetric pair coefficients C over the unknowns (lava, then the mountain
/// when it evolves), thermal masses and the scale s (u = s T).
struct Conduction<'a> {
    n: usize,
    ll: &'a NeighborList,
    c_ll: PairData<f32>,
    /// Lava-mountain pairs with their coefficients (absent when insulated or without mountain).
    lb: Option<(&'a NeighborList, PairData<f32>)>,
    /// Mountain rows when it evolves: mountain-lava (the transpose of `lb`) and mountain-mountain pairs.
    rows_b: Option<(NeighborList, PairData<f32>, &'a NeighborList, PairData<f32>)>,
    /// A fixed mountain's temperatures and the scale s_b of u = s_b T (None when it evolves: then it is part of
    /// the unknowns). Read only at the lava's mountain neighbours: no per-step work over the whole mountain.
    fixed_u: Option<(&'a [f32], f64)>,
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
                    let ub = match self.fixed_u {
                        Some((tb, scale)) => fixed_scale * (scale * f64::from(tb[b as usize])),
                        None => u[n + b as usize],
                    };
                    acc += f64::from(c) * (ub - ui);
                }
            }
            *o = acc;
        });
        if let Some((bl, c_bl, bb, c_bb)) = &self.rows_b {
            rock.par_iter_mut().enumerate().for_each(|(b, o)| {
                let ub = u[n + b];
                let mut acc = 0.0f64;
                for (&i, &c) in bl.of(b).iter().zip(c_bl.row(b)) {
                    acc += f64::from(c) * (u[i as usize] - ub);
                }
                for (&k, &c) in bb.of(b).iter().zip(c_bb.row(b)) {
                    acc += f64::from(c) * (u[n + k as usize] - ub);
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
                    let (_, c_bl, _, c_bb) = self.rows_b.as_ref().expect("mountain rows");
                    let b = i - n;
                    c_bl.row(b).iter().chain(c_bb.row(b)).map(|&c| f64::from(c)).sum()
                }
            })
            .collect()
    }
}

#[inline]
/// [`harmonic`] in four lanes.
fn harmonic4(a: Vec4, b: Vec4) -> Vec4 {
    let s = a + b;
    let h = Vec4::select(s.cmpgt(Vec4::ZERO), 2.0 * a * b / s, Vec4::ZERO);
    Vec4::select(a.cmpeq(b), a, h)
}

fn harmonic(a: f32, b: f32) -> f32 {
    // Equal diffusivities (most pairs) need no division.
    if a == b {
        a
    } else if a + b > 0.0 {
        2.0 * a * b / (a + b)
    } else {
        0.0
    }
}

impl Heat {
    fn uses_mountain(&self) -> bool {
        self.mountain != MountainHeat::Insulated
    }

    /// Pair diffusivity factor of the coefficient: k_ij (harmonic) or 1 (paper: k sits in u).
    fn pair_k(&self, ki: f32, kj: f32) -> f32 {
        match self.form {
            HeatForm::Harmonic => harmonic(ki, kj),
            HeatForm::Paper => 1.0,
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
    /// The explicit step when only lava temperatures change (fixed or insulated mountain): one fused pass over
    /// each lava particle's pairs gives its flux, its row sum for the stability limit and its new temperature,
    /// with no per-pair storage (the cost of a density pass plus the pair coefficients). Over the limit: an
    /// error, or with `auto` equal substeps within it (a pass each), or past `AUTO_MAX_SUBSTEPS` nothing written
    /// and `None` (the implicit step follows).
    fn explicit_lava_rows(
        &self,
        scene: &SceneConfig,
        nb: &Neighbors,
        lava: &mut volcano_core::PhaseStore,
        boundary: &volcano_core::PhaseStore,
        with_rock: bool,
        dt: f64,
    ) -> Result<Option<StageReport>, StageError> {
        let (rho0, n) = (scene.rest_density_kg_m3, lava.len());
        let kc = self.conductivity_m2_s.unwrap_or(0.0);
        let kb = self.mountain_conductivity_m2_s;
        let (t_now, dt_limit, substeps, heat) = {
            let x = lava.vec3(attrs::POSITION.name)?;
            let m = lava.f32(attrs::MASS.name)?;
            let kcol = if self.conductivity_m2_s.is_some() { None } else { Some(lava.f32(attrs::CONDUCTIVITY.name)?) };
            let rock = if with_rock {
                Some((
                    boundary.vec3(attrs::POSITION.name)?,
                    boundary.f32(attrs::VOLUME.name)?,
                    boundary.f32(attrs::TEMPERATURE.name)?,
                    nb.require(Phase::Lava, Phase::Boundary)?,
                ))
            } else {
                None
            };
            let ll = nb.require(Phase::Lava, Phase::Lava)?;
            // One pass: each particle's flux from temperatures `t`, the largest rate and the first bad k.
            let pass = |t: &[f32], flux: &mut [f32]| {
                let cols = LavaRows { x, m, t, ll, rock, rho0, kb };
                // Dispatch once on the kernel, the form and whether k is one value, so the pair loop inlines it
                // all.
                with_kernel!(scene.kernel, K => {
                    let w = DiffusionWeight::new(K::new(scene.support_m()), scene.spacing_m);
                    match (self.form, kcol) {
                        (HeatForm::Harmonic, Some(kc)) => cols.explicit(&w, flux, |i| kc[i], harmonic, harmonic4, |_| 1.0),
                        (HeatForm::Harmonic, None) => cols.explicit(&w, flux, |_| kc, harmonic, harmonic4, |_| 1.0),
                        (HeatForm::Paper, Some(kc)) => {
                            cols.explicit(&w, flux, |i| kc[i], |_, _| 1.0, |_, _| Vec4::ONE, |k| k)
                        }
                        (HeatForm::Paper, None) => cols.explicit(&w, flux, |_| kc, |_, _| 1.0, |_, _| Vec4::ONE, |k| k),
                    }
                })
            };
            let mut t_now = lava.f32(attrs::TEMPERATURE.name)?.to_vec();
            let mut flux = vec![0.0f32; n];
            let (rate_max, bad) = pass(&t_now, &mut flux);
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
            for step in 0..substeps {
                if step > 0 {
                    pass(&t_now, &mut flux);
                }
                t_now.par_iter_mut().enumerate().for_each(|(i, t)| {
                    *t = (f64::from(*t) + h * f64::from(flux[i]) / f64::from(m[i])) as f32;
                });
            }
            let heat = sum_f64(n, |i| f64::from(m[i]) * f64::from(t_now[i]));
            (t_now, dt_limit, substeps, heat)
        };
        lava.f32_mut(attrs::TEMPERATURE.name)?.copy_from_slice(&t_now);
        let report = StageReport::default().counter("explicit_dt_limit_s", dt_limit).counter("heat_content_kg_k", heat);
        Ok(Some(self.explicit_report(report, substeps)))
    }
}

/// A fixed mountain's positions, volumes, temperatures and the lava-mountain lists.
type Rock<'a> = (&'a [glam::Vec3A], &'a [f32], &'a [f32], &'a NeighborList);

/// The columns the explicit lava-row pass reads.
struct LavaRows<'a> {
    x: &'a [glam::Vec3A],
    m: &'a [f32],
    t: &'a [f32],
    ll: &'a NeighborList,
    rock: Option<Rock<'a>>,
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
    ) -> (f64, Option<(usize, f32)>) {
        let LavaRows { x, m, t, ll, rock, rho0, kb } = *self;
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
        update_reduce(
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
                        let c = mi * bv[b] * w.weight((xi - bx[b]).length()) * pk;
                        flux += c * (ub_scale * tb[b] - ui);
                        sum += c;
                    }
                }
                *out = flux;
                let bad = bad.or((!(ki.is_finite() && ki > 0.0)).then_some((i, ki)));
                (rm.max(f64::from(scale(ki) * sum) / f64::from(mi)), bad)
            },
            |a, b| (a.0.max(b.0), a.1.or(b.1)),
        )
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
            v.push(match self.mountain {
                MountainHeat::Evolving => Access::write(Phase::Boundary, attrs::TEMPERATURE),
                _ => Access::read(Phase::Boundary, attrs::TEMPERATURE),
            });
        }
        v
    }

    /// The operator's coefficients (4 bytes a pair) and the solve's vectors (about 17 f64 per unknown); an
    /// evolving mountain adds its rock as unknowns, with its static lists kept between steps.
    fn memory(&self, m: &MemoryInputs<'_>) -> Vec<MemoryItem> {
        let (n, nb) = (m.count(Phase::Lava), m.count(Phase::Boundary));
        let walls = self.uses_mountain() && nb > 0;
        let evolving = walls && self.mountain == MountainHeat::Evolving;
        if self.method == Integration::Explicit && !evolving {
            return vec![MemoryItem::scratch("scratch", 8 * n)];
        }
        let lb = if walls { m.pairs(Phase::Lava, Phase::Boundary) } else { 0 };
        // The lava's coefficients with lava and mountain: their storage is kept between steps.
        let kept = list_bytes(n, m.pairs(Phase::Lava, Phase::Lava), 4) + list_bytes(n, lb, 4);
        let mut items = vec![MemoryItem::resident("pair coefficients", kept)];
        let (mut pairs, mut unknowns) = (0, n);
        if evolving {
            let bb = m.pairs(Phase::Boundary, Phase::Boundary);
            items.push(MemoryItem::resident("rock lists", list_bytes(nb, bb, 4)));
            // The transposed wall pairs with their coefficients, and the rock's own.
            pairs += 2 * lb + bb;
            unknowns += nb;
        }
        items.push(MemoryItem::scratch("solve", 4 * pairs + 8 * n + 17 * 8 * unknowns));
        items
    }

    fn validate(&self, _scene: &SceneConfig) -> Vec<ParamProblem> {
        let mut p = Vec::new();
        let positive = |x: f32| x.is_finite() && x > 0.0;
        if let Some(k) = self.conductivity_m2_s
            && !positive(k)
        {
            p.push(ParamProblem { key: "conductivity_m2_s", value: k.to_string(), message: "must be > 0".into() });
        }
        if !positive(self.mountain_conductivity_m2_s) {
            p.push(ParamProblem {
                key: "mountain_conductivity_m2_s",
                value: self.mountain_conductivity_m2_s.to_string(),
                message: "must be > 0".into(),
            });
        }
        p.extend(implicit_checks("tolerance_k", self.tolerance_k, self.max_iterations));
        p
    }

    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        let rho0 = ctx.scene.rest_density_kg_m3;
        let h = ctx.scene.support_m();
        let dt = f64::from(ctx.dt_s);
        let nb = ctx.resources.get::<Neighbors>(NEIGHBORS)?;
        let [lava, boundary, _] = ctx.store.phases_mut();
        let n = lava.len();
        if n == 0 {
            return Ok(StageReport::default());
        }
        let kb = self.mountain_conductivity_m2_s;
        let with_rock = self.uses_mountain() && !boundary.is_empty();
        let evolving = with_rock && self.mountain == MountainHeat::Evolving;
        // Auto tries the fused explicit pass first: it measures the step's limit as it goes.
        if self.method != Integration::Implicit
            && !evolving
            && let Some(report) = self.explicit_lava_rows(ctx.scene, nb, lava, boundary, with_rock, dt)?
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
        if evolving && self.rock.as_ref().is_none_or(|(c, _)| *c != boundary.len()) {
            let bx = boundary.vec3(attrs::POSITION.name)?;
            let grid = Grid::build(bx, None, &ctx.scene.domain(), h)
                .map_err(|e| StageError::Failed(format!("mountain neighbour grid: {e}")))?;
            self.rock = Some((boundary.len(), NeighborList::build(bx, None, &grid, h, true)));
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
            let (lb, rows_b, fixed_u, t_rock) = if with_rock {
                let bx = boundary.vec3(attrs::POSITION.name)?;
                let bv = boundary.f32(attrs::VOLUME.name)?;
                let tb = boundary.f32(attrs::TEMPERATURE.name)?;
                let lb = nb.require(Phase::Lava, Phase::Boundary)?;
                let c_ib = |i: usize, b: usize| {
                    m[i] * bv[b] * w.weight((x[i] - bx[b]).length()) * this.pair_k(k_lava[i], kb)
                };
                c_lb.rebuild(lb, |i, b| c_ib(i, b as usize));
                if evolving {
                    let bl = lb.transpose(bx.len());
                    let c_bl = PairData::build(&bl, |b, i| c_ib(i as usize, b));
                    let (_, bb) = this.rock.as_ref().expect("rock lists built above");
                    let c_bb = PairData::build(bb, |b, c| {
                        let c = c as usize;
                        rho0 * bv[b] * bv[c] * w.weight((bx[b] - bx[c]).length()) * this.pair_k(kb, kb)
                    });
                    mass.extend(bv.iter().map(|&v| f64::from(rho0 * v)));
                    s.extend(std::iter::repeat_n(this.scale(kb), bx.len()));
                    (Some((lb, c_lb)), Some((bl, c_bl, bb, c_bb)), None, tb.to_vec())
                } else {
                    (Some((lb, c_lb)), None, Some((tb, this.scale(kb))), Vec::new())
                }
            } else {
                (None, None, None, Vec::new())
            };
            (Conduction { n, ll, c_ll, lb, rows_b, fixed_u, mass, s }, t_rock)
        });
        let nu = op.unknowns();
        let t_old: Vec<f64> =
            t_lava.iter().chain(if evolving { t_rock.as_slice() } else { &[] }).map(|&t| f64::from(t)).collect();
        let u_old: Vec<f64> = (0..nu).map(|i| op.s[i] * t_old[i]).collect();
        let sums = op.row_sums();
        // The explicit limit: dt s_i sum_j C_ij / M_i <= 1 for every unknown.
        let rate_max = max_f64(nu, |i| op.s[i] * sums[i] / op.mass[i]);
        let dt_limit = if rate_max > 0.0 { 1.0 / rate_max } else { f64::INFINITY };
        let mut report = StageReport::default();
        let plan = match self.method {
            // With lava rows alone the fused pass has already found this step past auto's substeps.
            Integration::Auto if !evolving => None,
            _ => self.plan(dt, dt_limit)?,
        };
        let t_new: Vec<f64> = if let Some(substeps) = plan {
            let h = dt / f64::from(substeps);
            let (mut t, mut u, mut f) = (t_old.clone(), u_old.clone(), vec![0.0; nu]);
            for _ in 0..substeps {
                op.flux(&u, 1.0, &mut f);
                t.par_iter_mut().zip(&mut u).enumerate().for_each(|(i, (t, u))| {
                    *t += h * f[i] / op.mass[i];
                    *u = op.s[i] * *t;
                });
            }
            t
        } else {
            let diag: Vec<f64> = (0..nu).map(|i| op.mass[i] / (op.s[i] * dt)).collect();
            // b = M T / dt + the fixed mountain's flux into the lava.
            let mut b = vec![0.0; nu];
            if op.fixed_u.is_some() {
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
            report = pcg(apply, &b, &mut u, &precond, &tol, self.max_iterations).into_report(
                report,
                "heat",
                "tolerance_k",
            )?;
            (0..nu).map(|i| u[i][0] / op.s[i]).collect()
        };
        let heat = sum_f64(nu, |i| op.mass[i] * t_new[i]);
        let Conduction { c_ll, lb, .. } = op;
        self.coefficients = (c_ll, lb.map(|(_, c)| c).unwrap_or_default());
        let [lava, boundary, _] = ctx.store.phases_mut();
        let t = lava.f32_mut(attrs::TEMPERATURE.name)?;
        t.par_iter_mut().zip(&t_new[..n]).for_each(|(t, v)| *t = *v as f32);
        if evolving {
            let tb = boundary.f32_mut(attrs::TEMPERATURE.name)?;
            tb.par_iter_mut().zip(&t_new[n..]).for_each(|(t, v)| *t = *v as f32);
        }
        let report = report.counter("explicit_dt_limit_s", dt_limit).counter("heat_content_kg_k", heat);
        Ok(match plan {
            Some(substeps) => self.explicit_report(report, substeps),
            None => self.method.report_choice(report, true),
        })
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
