//! Viscous force of lava with per-particle dynamic viscosity mu_i (the mu lap v term of the paper's eq 2, with
//! mu from eq 3): Morris et al. (1997)'s SPH form
//!
//!   m_i dv_i/dt = sum_j C_ij (v_j - v_i) + sum_b C_ib (v_b - v_i),
//!   C_ij = m_i m_j mu_ij G_ij / rho0^2,   C_ib = m_i V_b mu_i G_ib / rho0,
//!
//! with Brookshaw's weight G = -2 (x . grad W) / (|x|^2 + 0.01 h^2) divided by its lattice sum (the same as
//! in `heat`: `kernel::DiffusionWeight`), so that for a constant mu it is nu times the SPH Laplacian, exact for
//! a quadratic velocity inside the lattice (without the division the drag was 0.85 % short at every spacing).
//! The coefficients are symmetric, so the viscous forces conserve momentum between lava particles. Walls are
//! no-slip at their face (Morris et al. 1997): a wall particle b takes the velocity extrapolated from the fluid
//! particle through v = 0 on the face, v_b = -(d_b / d_i) v_i (d: distances to the face along b's normal,
//! `kernel::WallFace`), so C_ib (v_b - v_i) = -beta C_ib v_i with beta = 1 + d_b / d_i, with the fluid
//! particle's own viscosity. The kernel (support 2 spacings) couples only neighbouring layers of a lattice, so
//! the discrete problem is a three-point stencil; with v_b = 0 (beta = 1) its no-slip plane would lie on the
//! first wall layer, half a spacing behind the face (measured: Poiseuille's flow 12 % too fast at 8 layers,
//! measured from the faces). Volumes are the rest volumes m / rho0, as in `heat`.
//!
//! The pair viscosity is harmonic, mu_ij = 2 mu_i mu_j / (mu_i + mu_j) (Morris et al. take the arithmetic
//! mean): across a viscosity jump it keeps the shear stress continuous, as the heat stage's harmonic pair
//! diffusivity keeps the heat flux. Measured on a channel of two layers with a 4:1 jump (`tests/viscosity.rs`):
//! 1.75 % from the analytic two-layer profile, against 2.77 % with the arithmetic mean. Equal viscosities give
//! the same coefficient bit for bit either way.
//!
//! Time integration (`method`):
//! * `explicit`: the force from the velocity the step starts with, accumulated into the acceleration. Stable
//!   (and free of overshoot) while dt sum_j C_ij / m_i <= 1 for every particle; the limit is reported every
//!   step (`explicit_dt_limit_s`) and a step above it stops the run as unstable, naming the limit.
//! * `implicit` (backward Euler, in the spirit of Weiler et al. 2018, who solve the same kind of system for
//!   their strain-rate form): (m_i / dt) v'_i + sum_j C_ij (v'_i - v'_j) + sum_b C_ib v'_i = (m_i / dt) v_i,
//!   symmetric positive definite, solved by Jacobi-preconditioned conjugate gradients for the three
//!   components at once until every particle's velocity correction is under `tolerance_m_s`. It starts from
//!   v* = v + dt a with the forces accumulated before it (so it runs after them, and before the pressure
//!   solver) and adds (v' - v*) / dt to the acceleration. Unconditionally stable: highly viscous, cooling lava
//!   at the time step of the pressure solver.
//!   Warm start (default): the iteration starts from v* plus the last step's viscous velocity change v' - v*
//!   (a stored, checkpointed column). In a viscous flow that change is nearly the same from step to step (it
//!   cancels most of dt g), so the start is close to the answer. Measured over `eruption.toml`'s first 4 s
//!   (2000 steps): 15.4 iterations per step from v*, 13.5 warm-started, 12.7 with `solid_lava` alone, 11.3
//!   with both.
//!   Local finish (`local_finish`, default): the last iterations of the conjugate gradients serve a few rows
//!   (on the cooled 1 cm lava block, after 13 of 17-18 iterations 120-370 of 74k rows were over the tolerance),
//!   each a pass over every pair; once at most 1/64 of the rows fail the test, those rows are relaxed one at a
//!   time, Gauss-Seidel on a work list, until every row passes (`volcano_core::solve::pcg`): 12
//!   iterations and 1-4k relaxations a step there.
//!
//!   Pressure coupling (`pressure_coupling`, off by default; implicit steps only): the solve is split from the
//!   pressure solver that follows it, whose acceleration is then added uniformly in depth; where dt nu / h^2 is not
//!   small (a thin, very viscous current) that slides the flow on its bed as a plug of dt a_p, a mobility excess of
//!   about 3 nu dt / h^2 (a viscous current spreading on a plane ran 3 % ahead of Huppert's similarity solution at 5
//!   s with 2 ms steps, 1.6 % with 1 ms, and the excess grew as it thinned). Coupled, the solve also takes the
//!   pressure solver's acceleration of the last step (`lava.pressure_acceleration`, written by every pressure solver)
//!   as the pressure to come: its right-hand side is v* + dt a_p, its result less that is the viscous change, so in a
//!   steady flow the viscous stress balances the pressure gradient exactly, whatever the step (the spreading current:
//!   the same radius at 2 and 1 ms within 0.15 %, `pipelines/viscous_spreading.toml`). The lagged pressure is capped
//!   at `pressure_coupling_max_m_s2` (40, about 4 g): the quasi-static pressure of the weight and of a current's
//!   gradients enters, a collision's pressure impulse (a particle squeezed between crust and rock, 10^3 g and more)
//!   does not, as the stiff lava around such a particle would take it from the solve a second time (measured on
//!   `lava_solver_cfl.toml`: uncapped it blew up at 0.61 s, capped at 20 g at 0.68 s; at 2, 4 and 8 g it runs, and
//!   the spreading current's radius moves by 0.1 % between 4 g and no cap). The lava files take 1 g, the weight's
//!   own: in the sweep of `lava_solver_cfl.toml` at 4 g DFSPH at CFL 0.4 and PCISPH at 0.7 stopped at the block's
//!   landing, at 2 g the block at CFL 0.1 threw one particle at 24 m/s, at 1 g every run is as calm as split. On
//!   the spreading current, whose |a_p| is a little over g, 1 g keeps about four fifths of the correction (0.976 of
//!   the similarity radius at 3 s against 0.967 at 4 g and 1.016 split). Every shipped lava file couples (its
//!   viscosities put dt nu / h^2 far above 1); it changes their flow (`slope_constant.toml`: the front stops at
//!   2.11 m coupled, 2.34 m split; `eruption.toml` at 6 s: 426 against 429 solid particles). The CG iterations stay
//!   (`eruption_small.toml`: 6.56 against 6.54 a step); PCISPH's rise on the 2 cm lava block (6.5 against 5.2 at
//!   CFL 0.4) and stay at its floor of 3 in `eruption_small.toml`.
//!
//! * `auto`: explicit in the steps within the explicit limit, implicit in the others (the limit comes from the
//!   coefficients, before either); the explicit steps also store their velocity change as the warm start.
//!   Reports `implicit` (1 when the step solved the system). Lava as viscous as the paper's is over the limit in
//!   every step (0.93 ms at 1 cm for 65 Pa*s, falling as h^2 / mu); `auto` suits scenes that heat and thin.
//!
//! With `solid_lava`, solid lava (Algorithm 1) is rigid and at rest, as the integrator (`skip_solid`) keeps
//! it: a no-slip wall for the fluid and no unknown of its own. It is a wall of infinite viscosity: the
//! harmonic pair viscosity of a fluid particle with it is 2 mu_i (whatever the solid particle's own viscosity),
//! which puts the no-slip plane midway between the fluid and the solid particles, on the crust's face (the
//! distance at which the collision holds them apart), as the face correction does for the mountain. Without it,
//! solid lava at the law's cap (`max_pa_s`) is in the solve as a very viscous fluid: it drags its fluid
//! neighbours about the same way but makes the system stiffer and is moved by the flow it should stop.
//!
//! Accesses: reads `lava.position`, `lava.velocity`, `lava.mass`, `lava.viscosity` (unless `viscosity_pa_s` is
//! set), `boundary.position`, `boundary.normal`, `boundary.face_depth` and `boundary.volume` (with walls),
//! `lava.state` (with `solid_lava`), `lava.pressure_acceleration` (with `pressure_coupling`: the last step's,
//! as the stage runs before the pressure solver), the resource `neighbors`; accumulates `lava.acceleration`
//! (explicit) or reads and rewrites it (implicit), and rewrites `lava.viscous_velocity_change` (implicit with the
//! warm start).

use glam::{Vec3A, Vec4};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use volcano_core::kernel::{DiffusionWeight, Kernel, Offsets4, WallFace};
use volcano_core::memory::{MemoryInputs, MemoryItem, list_bytes};
use volcano_core::neighbors::{NEIGHBORS, NeighborList, Neighbors, PairData};
use volcano_core::reduce::max_f64;
use volcano_core::solve::{Integration, LinearSolver, OffDiagonal, implicit_checks, linear_solver_checks, solve};
use volcano_core::stage::{Access, StageInfo, Table2Column};
use volcano_core::{
    AttrDef, AttrKind, ParamProblem, Phase, SceneConfig, Stage, StageError, StageReport, StepContext, attrs,
    with_kernel,
};

/// The implicit solve's last velocity change v' - v* per particle, its warm start.
pub const VISCOUS_DV: AttrDef = AttrDef::state(
    "viscous_velocity_change",
    AttrKind::Vec3,
    "m/s",
    "the implicit viscosity's last velocity change (warm start)",
)
.exported(false);

/// `type = "viscosity"`.
#[volcano_core::stage_params]
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Viscosity {
    /// explicit (limit checked), implicit (backward Euler, conjugate gradients) or auto (explicit in the steps
    /// within the explicit limit, implicit in the others)
    #[param(unit = "", default)]
    pub method: Integration,
    /// One dynamic viscosity for all lava, Pa*s; without it the stage reads `lava.viscosity`
    /// (`viscosity_law`).
    #[param(unit = "Pa*s", default)]
    pub viscosity_pa_s: Option<f32>,
    /// No-slip walls (boundary particles at rest).
    #[param(unit = "", default = true)]
    pub walls: bool,
    /// Implicit: largest velocity correction left when the iteration stops, m/s.
    #[param(unit = "m/s", default = 1e-5)]
    pub tolerance_m_s: f32,
    /// Implicit: conjugate-gradient iterations at most.
    #[param(unit = "1", default = 500)]
    pub max_iterations: u32,
    /// Implicit: the conjugate gradients that solve the system: "pcg" (Volcano's own) or "faer_cg" (faer's, in
    /// a build with `--features faer`; the measuring instrument of `volcano_core::solve::LinearSolver`).
    #[param(unit = "", default)]
    pub linear_solver: LinearSolver,
    /// Implicit, own solver: once at most 1/64 of the rows fail the tolerance, relax those rows one at a time
    /// (Gauss-Seidel on a work list) instead of iterating over every pair (`volcano_core::solve::pcg`).
    /// The cooled 1 cm lava block: 12 instead of 17-18 iterations a step, with 1-4k relaxations.
    #[param(unit = "", default = true)]
    pub local_finish: bool,
    /// Implicit: start from v* plus the last step's viscous velocity change (a stored, checkpointed column)
    /// instead of v*.
    #[param(unit = "", default = true)]
    pub warm_start: bool,
    /// Solid lava is rigid and at rest: a no-slip wall for the fluid, not an unknown (reads `lava.state`).
    #[param(unit = "", default)]
    pub solid_lava: bool,
    /// Implicit: the solve includes the pressure solver's acceleration of the last step as the pressure to
    /// come (reads `lava.pressure_acceleration`, which every pressure solver writes), so that the viscous stress
    /// balances the pressure gradient within the step.
    #[param(unit = "", default)]
    pub pressure_coupling: bool,
    /// Pressure coupling: the largest pressure acceleration that enters the solve, m/s^2 (the quasi-static
    /// pressure: the weight's and a current's gradients; a collision's pressure impulse is left to the pressure
    /// solver).
    #[param(unit = "m/s^2", default = 40.0)]
    pub pressure_coupling_max_m_s2: f32,
    /// The pair coefficients of the step, kept so that their allocation is reused (not state).
    #[serde(skip)]
    c_ll: PairData<f32>,
}

/// The symmetric coefficients of one step.
struct Coefficients<'a> {
    ll: &'a NeighborList,
    c_ll: PairData<f32>,
    /// sum_b C_ib per particle (walls at rest, and solid lava with `solid_lava`, only add to the diagonal).
    c_wall: Vec<f64>,
    /// Rows without an unknown (solid lava with `solid_lava`): no force, no coupling.
    pinned: Option<&'a [bool]>,
}

/// The system's off-diagonal entries, -C_ij (zero with solid lava: none listed).
impl OffDiagonal for Coefficients<'_> {
    fn row(&self, i: usize, mut f: impl FnMut(usize, f64)) {
        for (&j, &c) in self.ll.of(i).iter().zip(self.c_ll.row(i)) {
            if c != 0.0 {
                f(j as usize, -f64::from(c));
            }
        }
    }
}

impl Coefficients<'_> {
    /// out_i = diag_i v_i - (sum_j C_ij (v_j - v_i) - sum_b C_ib v_i): with diag = m / dt the implicit
    /// system's matrix, with diag = 0 minus the viscous force (N). One pass over the neighbour lists.
    ///
    /// The pair sum is taken in f32 on an f32 copy of v (16 bytes a gathered neighbour instead of 24, four
    /// lanes at a time), the diagonal in f64: the sum's relative rounding (1e-7) stays five orders under the
    /// solve's stopping test (a velocity correction of 1e-5 m/s on velocities of order 1 m/s). `v32` is the
    /// caller's buffer for the copy, kept across a solve's iterations.
    fn apply(&self, diag: &[f64], v: &[[f64; 3]], out: &mut [[f64; 3]], v32: &mut Vec<Vec3A>) {
        v32.clear();
        v32.par_extend(v.par_iter().map(|v| Vec3A::new(v[0] as f32, v[1] as f32, v[2] as f32)));
        let v32: &[Vec3A] = v32;
        out.par_iter_mut().enumerate().for_each(|(i, o)| {
            let vi = v[i];
            let d = diag.get(i).copied().unwrap_or(0.0);
            if self.pinned.is_some_and(|p| p[i]) {
                *o = vi.map(|v| d * v);
                return;
            }
            let vi32 = v32[i];
            let mut acc = Vec3A::ZERO;
            for (&j, &c) in self.ll.of(i).iter().zip(self.c_ll.row(i)) {
                acc += (v32[j as usize] - vi32) * c;
            }
            let dw = d + self.c_wall[i];
            let acc = [acc.x, acc.y, acc.z].map(f64::from);
            *o = std::array::from_fn(|k| dw * vi[k] - acc[k]);
        });
    }
}

#[typetag::serde(name = "viscosity")]
impl Stage for Viscosity {
    fn accesses(&self) -> Vec<Access> {
        let mut v = vec![
            Access::read(Phase::Lava, attrs::POSITION),
            Access::read(Phase::Lava, attrs::VELOCITY),
            Access::read(Phase::Lava, attrs::MASS),
            Access::read_resource(NEIGHBORS),
        ];
        match self.method {
            Integration::Explicit => v.push(Access::accumulate(Phase::Lava, attrs::ACCELERATION)),
            // The implicit form starts from v* = v + dt a, so it reads (after) every force accumulated before
            // it and then rewrites the sum. The read comes first: it is what orders it after the accumulators.
            Integration::Implicit | Integration::Auto => {
                v.extend([
                    Access::read(Phase::Lava, attrs::ACCELERATION),
                    Access::write(Phase::Lava, attrs::ACCELERATION),
                ]);
                if self.warm_start {
                    v.push(Access::write(Phase::Lava, VISCOUS_DV));
                }
                if self.pressure_coupling {
                    v.push(Access::read(Phase::Lava, crate::sph::solver::PRESSURE_ACCELERATION));
                }
            }
        }
        if self.solid_lava {
            v.push(Access::read(Phase::Lava, attrs::STATE));
        }
        if self.viscosity_pa_s.is_none() {
            v.push(Access::read(Phase::Lava, attrs::VISCOSITY));
        }
        if self.walls {
            v.push(Access::read(Phase::Boundary, attrs::POSITION));
            v.push(Access::read(Phase::Boundary, attrs::NORMAL));
            v.push(Access::read(Phase::Boundary, attrs::FACE_DEPTH));
            v.push(Access::read(Phase::Boundary, attrs::VOLUME));
        }
        v
    }

    /// The pair coefficients (4 bytes a pair, 8 a row; their storage is kept between steps) and the solve's
    /// vectors: 33 f64 per particle in all (velocities, right-hand side, CG vectors, diagonal, tolerances, the
    /// correction).
    fn memory(&self, m: &MemoryInputs<'_>) -> Vec<MemoryItem> {
        let n = m.count(Phase::Lava);
        vec![
            MemoryItem::resident("pair coefficients", list_bytes(n, m.pairs(Phase::Lava, Phase::Lava), 4)),
            MemoryItem::scratch("solve", 33 * 8 * n),
        ]
    }

    fn validate(&self, _scene: &SceneConfig) -> Vec<ParamProblem> {
        let mut p = Vec::new();
        if let Some(mu) = self.viscosity_pa_s
            && !(mu.is_finite() && mu >= 0.0)
        {
            p.push(ParamProblem { key: "viscosity_pa_s", value: mu.to_string(), message: "must be >= 0".into() });
        }
        p.extend(implicit_checks("tolerance_m_s", self.tolerance_m_s, self.max_iterations));
        p.extend(linear_solver_checks(self.linear_solver));
        let cap = self.pressure_coupling_max_m_s2;
        if !(cap.is_finite() && cap >= 0.0) {
            p.push(ParamProblem {
                key: "pressure_coupling_max_m_s2",
                value: cap.to_string(),
                message: "must be a finite acceleration >= 0".into(),
            });
        }
        if self.pressure_coupling && self.method == Integration::Explicit {
            p.push(ParamProblem {
                key: "pressure_coupling",
                value: "true".into(),
                message: "couples the implicit solve with the pressure: set method = \"implicit\" or \"auto\"".into(),
            });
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
        let mu: Vec<f32> = match self.viscosity_pa_s {
            Some(mu) => vec![mu; n],
            None => lava.f32(attrs::VISCOSITY.name)?.to_vec(),
        };
        if let Some(i) = mu.iter().position(|m| !(m.is_finite() && *m >= 0.0)) {
            return Err(StageError::Failed(format!("lava particle {i} has viscosity {} Pa*s", mu[i])));
        }
        let x = lava.vec3(attrs::POSITION.name)?;
        let m = lava.f32(attrs::MASS.name)?;
        let v0: Vec<[f64; 3]> =
            lava.vec3(attrs::VELOCITY.name)?.par_iter().map(|v| [v.x, v.y, v.z].map(f64::from)).collect();
        let walls = self.walls && !boundary.is_empty();
        let pinned = crate::sph::solver::pinned(lava, self.solid_lava)?;
        let is_pinned = |i: usize| pinned.as_ref().is_some_and(|p| p[i]);
        let (co, sums) = with_kernel!(ctx.scene.kernel, K => {
            let k = DiffusionWeight::new(K::new(h), ctx.scene.spacing_m);
            let ll = nb.require(Phase::Lava, Phase::Lava)?;
            let with = |i: usize, j: usize, pair: f32| {
                let r = (x[i] - x[j]).length();
                m[i] * m[j] * (2.0 * pair) * k.weight(r) / (2.0 * rho0 * rho0)
            };
            // The harmonic pair viscosity, in the arithmetic form's factors (equal viscosities: bit for bit).
            let coefficient = |i: usize, j: usize| with(i, j, crate::lava::heat::harmonic(mu[i], mu[j]));
            // Pairs with a solid particle are no unknowns' coupling: the fluid side gets them on its diagonal
            // (a wall at rest), the solid side nothing. One pass gives the pair coefficients, each row's sum
            // over them and its sum over its solid neighbours; a solid row is all zeros and costs no arithmetic.
            // The coefficients are taken four pairs at a time: the distances as `Vec3A::length` takes them
            // (`Offsets4`), G, the harmonic mean and the products in the scalar form's order lane by lane, so
            // every coefficient is `coefficient(i, j)` bit for bit. The pass is bound by its arithmetic, not its
            // memory: at 1.26M lava (flowing, 4.4 mm) the scalar pass took 194 ms a step where one that writes
            // and sums the same entries without the arithmetic took 32.
            let inv_den = Vec4::splat(2.0 * rho0 * rho0);
            let coefficients4 = |i: usize, o: &Offsets4| {
                let mj = Vec4::from_array(o.j.map(|j| m[j]));
                let muj = Vec4::from_array(o.j.map(|j| mu[j]));
                let pair = crate::lava::heat::harmonic4(Vec4::splat(mu[i]), muj);
                Vec4::splat(m[i]) * mj * (2.0 * pair) * k.weight4_exact(o.r) / inv_den
            };
            let mut c_ll = std::mem::take(&mut self.c_ll);
            let per_row = c_ll.rebuild_rows(ll, |i, row| {
                let (mut sum, mut solid) = (0.0f64, 0.0f64);
                if is_pinned(i) {
                    // No unknown, no coupling: every entry 0 (the crust of a cooled flow: about half its rows).
                    row.fill(0.0);
                    return (sum, solid);
                }
                let js = ll.of(i);
                let mut put = |o: &mut f32, j: usize, c: f32| {
                    let pinned_j = is_pinned(j);
                    *o = if pinned_j { 0.0 } else { c };
                    sum += f64::from(*o);
                    if pinned_j {
                        // A wall of infinite viscosity: the harmonic pair viscosity's limit 2 mu_i.
                        solid += f64::from(with(i, j, 2.0 * mu[i]));
                    }
                };
                let whole = js.len() / 4 * 4;
                for (out, c) in row[..whole].chunks_exact_mut(4).zip(js.chunks_exact(4)) {
                    let o = Offsets4::new(x[i], x, c);
                    let c4 = coefficients4(i, &o).to_array();
                    for l in 0..4 {
                        put(&mut out[l], o.j[l], c4[l]);
                    }
                }
                for (out, &j) in row[whole..].iter_mut().zip(&js[whole..]) {
                    put(out, j as usize, coefficient(i, j as usize));
                }
                (sum, solid)
            });
            let mut c_wall: Vec<f64> = if walls {
                let bx = boundary.vec3(attrs::POSITION.name)?;
                let bn = boundary.vec3(attrs::NORMAL.name)?;
                let bd = boundary.f32(attrs::FACE_DEPTH.name)?;
                let bv = boundary.f32(attrs::VOLUME.name)?;
                let lb = nb.require(Phase::Lava, Phase::Boundary)?;
                let face = WallFace::new(ctx.scene.spacing_m);
                (0..n)
                    .into_par_iter()
                    .map(|i| {
                        if is_pinned(i) {
                            return 0.0; // zeroed below in any case
                        }
                        lb.of(i)
                            .iter()
                            .map(|&b| {
                                let b = b as usize;
                                let r = (x[i] - bx[b]).length();
                                let beta = face.factor(x[i], bx[b], bn[b], bd[b]);
                                f64::from(m[i] * bv[b] * mu[i] * k.weight(r) / rho0 * beta)
                            })
                            .sum()
                    })
                    .collect()
            } else {
                vec![0.0; n]
            };
            if let Some(p) = &pinned {
                c_wall.par_iter_mut().enumerate().for_each(|(i, c)| *c = if p[i] { 0.0 } else { *c + per_row[i].1 });
            }
            let sums: Vec<f64> = (0..n).into_par_iter().map(|i| per_row[i].0 + c_wall[i]).collect();
            (Coefficients { ll, c_ll, c_wall, pinned: pinned.as_deref() }, sums)
        });
        let rate_max = max_f64(n, |i| sums[i] / f64::from(m[i]));
        let dt_limit = if rate_max > 0.0 { 1.0 / rate_max } else { f64::INFINITY };
        let mut report = StageReport::default().counter("explicit_dt_limit_s", dt_limit);
        let explicit = match self.method {
            Integration::Explicit => true,
            Integration::Implicit => false,
            Integration::Auto => dt <= dt_limit,
        };
        report = self.method.report_choice(report, !explicit);
        let dv: Vec<[f64; 3]> =
            if explicit {
                if dt > dt_limit {
                    return Err(StageError::Unstable {
                        quantity: "viscosity time step".into(),
                        value: dt,
                        reason: format!(
                            "explicit viscosity is stable up to dt = {dt_limit:.3e} s here; lower the time step or \
                             set method = \"implicit\""
                        ),
                    });
                }
                let mut f = vec![[0.0; 3]; n];
                co.apply(&[], &v0, &mut f, &mut Vec::new());
                f.par_iter().zip(m).map(|(f, &m)| f.map(|v| -dt * v / f64::from(m))).collect()
            } else {
                // v* = v + dt a: the forces accumulated before (gravity) enter the solve, so that a steady
                // flow balances them exactly (splitting them off would leave dt L g at the walls).
                let a = lava.vec3(attrs::ACCELERATION.name)?;
                let a_p = if self.pressure_coupling {
                    Some(lava.vec3(crate::sph::solver::PRESSURE_ACCELERATION.name)?)
                } else {
                    None
                };
                let cap = self.pressure_coupling_max_m_s2;
                let v_star: Vec<[f64; 3]> = (0..n)
                    .into_par_iter()
                    .map(|i| {
                        let ai = a[i] + a_p.map_or(Vec3A::ZERO, |p| p[i].clamp_length_max(cap));
                        std::array::from_fn(|k| v0[i][k] + dt * f64::from(ai[k]))
                    })
                    .collect();
                let diag: Vec<f64> = m.par_iter().map(|&m| f64::from(m) / dt).collect();
                let inv: Vec<f64> = (0..n).into_par_iter().map(|i| 1.0 / (diag[i] + sums[i])).collect();
                let b: Vec<[f64; 3]> = (0..n).into_par_iter().map(|i| v_star[i].map(|v| diag[i] * v)).collect();
                let mut v32 = Vec::with_capacity(n);
                let apply = |v: &[[f64; 3]], out: &mut [[f64; 3]]| co.apply(&diag, v, out, &mut v32);
                let mut v = v_star.clone();
                if self.warm_start {
                    let last = lava.vec3(VISCOUS_DV.name)?;
                    v.par_iter_mut().enumerate().for_each(|(i, v)| {
                        if !is_pinned(i) {
                            *v = std::array::from_fn(|k| v[k] + f64::from(last[i][k]));
                        }
                    });
                }
                let tol = vec![f64::from(self.tolerance_m_s); n];
                let rows = self.local_finish.then_some(&co);
                report = solve(self.linear_solver, apply, rows, &b, &mut v, &inv, &tol, self.max_iterations)
                    .into_report(report, "viscosity", "tolerance_m_s")?;
                // The viscous part of the velocity change: v' - v*.
                (0..n).into_par_iter().map(|i| std::array::from_fn(|k| v[i][k] - v_star[i][k])).collect()
            };
        let inv_dt = (1.0 / dt) as f32;
        self.c_ll = co.c_ll;
        if self.method.may_solve() && self.warm_start {
            let last = ctx.store.phase_mut(Phase::Lava).vec3_mut(VISCOUS_DV.name)?;
            last.par_iter_mut().zip(&dv).for_each(|(l, d)| *l = Vec3A::new(d[0] as f32, d[1] as f32, d[2] as f32));
        }
        let a = ctx.store.phase_mut(Phase::Lava).vec3_mut(attrs::ACCELERATION.name)?;
        a.par_iter_mut().zip(&dv).for_each(|(a, d)| *a += Vec3A::new(d[0] as f32, d[1] as f32, d[2] as f32) * inv_dt);
        Ok(report)
    }
}

volcano_core::inventory::submit! {
    StageInfo {
        type_name: "viscosity",
        table2: Table2Column::None,
        summary: "viscous force with per-particle viscosity (Morris 1997 form of eq 2), explicit, implicit or auto",
        params: Viscosity::PARAMS,
        example: "method = \"implicit\"\nviscosity_pa_s = 100.0",
    }
}
