//! The wall term of the incompressible solvers' pressure acceleration: how hard a static boundary particle b
//! pushes a fluid particle i. The pair term is the fluid's symmetric one with the wall's mass rho0 V_b,
//! -rho0 V_b (p_i / rho_i^2 + p_b / rho0^2) grad W_ib; the choices differ in the wall pressure p_b:
//!
//! * `extrapolated` (default; Adami, Hu and Adams 2012, "A generalized wall boundary condition for SPH"):
//!   p_b = (sum_f p_f W_bf + rho0 g . sum_f (x_b - x_f) W_bf) / sum_f W_bf over the fluid particles f around b,
//!   clamped at 0. The walls carry one smooth pressure field, continued from the fluid's with its hydrostatic
//!   gradient, so the wall force is the discrete -grad p of that field.
//! * `mirrored` (Akinci et al. 2012 with pressure mirroring): p_b / rho0^2 = p_i / rho_i^2, each fluid particle
//!   sees the walls at its own pressure.
//! * `one_sided` (Akinci et al. 2012, SPlisHSPlasH's default): p_b = 0.
//!
//! Why `extrapolated` is the default (hydrostatic tank, 2000 particles, dt 4 ms, last 0.5 s of 4 s; dam breaks):
//! a per-particle wall pressure is a force field -c p(x) grad rho_wall(x) whose curl, c grad p x grad rho_wall,
//! does not vanish where the hydrostatic gradient runs along a side wall. With `mirrored` PCISPH it drove a
//! steady convection cell (fluid sinking along the side walls at 1.9 cm/s, rising in the middle at 1.3-1.8
//! cm/s, max speed 0.23 m/s at rest) and the central pressure profile was 5.3 % too steep; extrapolated, the
//! fluid rests (max 0.016 m/s) and the profile is within 1.1 %. The same change moved PCISPH's dam-break front
//! from 4.4 % to 2.0 % of the tank from SPlisHSPlasH's and made dt = 2 ms stable on the 8000-particle dam
//! break (`mirrored` blew up there).
//!
//! The extrapolation weights and the fluid-wall gradients are computed once per step ([`ExtrapolatedWalls`])
//! and read by every solver iteration.

use glam::Vec3A;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use volcano_core::kernel::Kernel;
use volcano_core::neighbors::{NeighborList, PairData};

/// How boundary particles take part in the pressure force (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WallPressure {
    #[default]
    Extrapolated,
    Mirrored,
    OneSided,
}

impl WallPressure {
    /// The walls' term as c (p_i / rho_i^2) sum_b rho0 V_b grad W_ib: c = 2 mirrored, 1 one-sided; `None` for
    /// the extrapolated pressure (a per-pair term, [`ExtrapolatedWalls`]).
    pub fn own_pressure_factor(self) -> Option<f32> {
        match self {
            WallPressure::Mirrored => Some(2.0),
            WallPressure::OneSided => Some(1.0),
            WallPressure::Extrapolated => None,
        }
    }
}

/// One step's extrapolation of the fluid pressure to the walls (Adami et al. 2012) and the fluid-wall pair
/// gradients rho0 V_b grad W_ib.
#[derive(Debug)]
pub struct ExtrapolatedWalls {
    /// Per slot (a boundary particle with fluid around it, the only ones whose pressure is needed; the pressure
    /// arrays are indexed by slot), the fluid particles around it: the fluid-boundary lists transposed.
    around: NeighborList,
    /// W_bf / sum_f W_bf per (slot, fluid) pair of `around`.
    weight: PairData<f32>,
    /// The boundary particle of each slot.
    active: Vec<u32>,
    /// The hydrostatic part rho0 g . sum_f (x_b - x_f) W_bf / sum_f W_bf per slot, Pa.
    hydrostatic_pa: Vec<f32>,
    /// The slot of b per (fluid, boundary) pair (i, b) of the fluid's boundary list.
    slot: PairData<u32>,
    /// rho0 V_b grad W_ib per (fluid, boundary) pair of the fluid's boundary list.
    grad: PairData<Vec3A>,
    /// Per fluid particle i: sum_b rho0 V_b (W_bi / sum_f W_bf) grad W_ib, the walls' push per unit of i's own
    /// p_i / rho0^2 (i's share in its walls' pressures), for the solvers' diagonal.
    pub own_share: Vec<Vec3A>,
}

impl ExtrapolatedWalls {
    /// The extrapolated walls of a solver's step when `mode` asks for them and the scene has walls (`walls`:
    /// boundary positions and volumes, `lb` the fluid's boundary lists); `None` otherwise (the solver then uses
    /// [`WallPressure::own_pressure_factor`]).
    #[allow(clippy::too_many_arguments)]
    pub fn for_mode<K: Kernel>(
        mode: WallPressure,
        k: &K,
        x: &[Vec3A],
        walls: Option<(&[Vec3A], &[f32])>,
        lb: Option<&NeighborList>,
        gravity_m_s2: [f32; 3],
        rho0: f32,
        pinned: Option<&[bool]>,
    ) -> Option<Self> {
        match (mode, walls, lb) {
            (WallPressure::Extrapolated, Some((bx, bv)), Some(lb)) => {
                Some(Self::new(k, x, bx, bv, lb, Vec3A::from_array(gravity_m_s2), rho0, pinned))
            }
            _ => None,
        }
    }

    /// `lb`: the fluid particles' boundary neighbours; `x`: fluid positions; `bx`, `bv`: boundary positions and
    /// volumes; `gravity`: the body acceleration the walls hold against, m/s^2; `pinned`: fluid-phase particles
    /// held in place (solid lava), left out of the extrapolation: they are rigid boundary themselves, and their
    /// pressure, which cannot relieve a compression by moving, is no fluid pressure to continue.
    ///
    /// Each fluid value is carried to the wall particle's own position, p_f + rho0 g . (x_b - x_f), so a
    /// hydrostatic field comes out exact at every wall particle whatever the weights (a side-wall particle near
    /// the floor or the surface has its fluid on one side). Projecting the lever on the wall normal instead
    /// averages the side walls' values at the weights' centroid; it was measured too and changed neither the
    /// tank's pressure nor the dam breaks' stability beyond run-to-run chance.
    #[allow(clippy::too_many_arguments)]
    pub fn new<K: Kernel>(
        k: &K,
        x: &[Vec3A],
        bx: &[Vec3A],
        bv: &[f32],
        lb: &NeighborList,
        gravity: Vec3A,
        rho0: f32,
        pinned: Option<&[bool]>,
    ) -> Self {
        let (around, active) = lb.transpose_active(bx.len());
        // Per slot: the normalised weights, and (1 / sum_f W_bf, the hydrostatic part).
        let (weight, per_slot) = PairData::build_rows(&around, |slot, row| {
            let b = active[slot] as usize;
            let mut sum_w = 0.0f32;
            let mut lever = 0.0f32;
            for (o, &f) in row.iter_mut().zip(around.of(slot)) {
                if pinned.is_some_and(|p| p[f as usize]) {
                    *o = 0.0;
                    continue;
                }
                let d = bx[b] - x[f as usize];
                let w = k.w(d.length());
                *o = w;
                sum_w += w;
                lever += gravity.dot(d) * w;
            }
            if sum_w > 0.0 {
                let inv = 1.0 / sum_w;
                row.iter_mut().for_each(|w| *w *= inv);
                (inv, rho0 * lever * inv)
            } else {
                (0.0, 0.0)
            }
        });
        let hydrostatic_pa = per_slot.iter().map(|w| w.1).collect();
        // Every boundary neighbour of a fluid particle has that particle around it, so it has a slot (found in the
        // ascending `active` by bisection: no array over the whole boundary, whose cost would not follow the flow).
        let slot = PairData::build(lb, |_, b| active.binary_search(&b).map_or(u32::MAX, |k| k as u32));
        // The pair gradients and, in the same pass, i's share W_bi / sum_f W_bf of each wall's pressure.
        let (grad, own_share) = PairData::build_rows(lb, |i, row| {
            let mut share = Vec3A::ZERO;
            let own = !pinned.is_some_and(|p| p[i]);
            for ((o, &b), &sl) in row.iter_mut().zip(lb.of(i)).zip(slot.row(i)) {
                let b = b as usize;
                let d = x[i] - bx[b];
                let r = d.length();
                *o = d * (k.grad_factor(r) * rho0 * bv[b]);
                if own {
                    share += *o * (k.w(r) * per_slot[sl as usize].0);
                }
            }
            share
        });
        ExtrapolatedWalls { around, weight, active, hydrostatic_pa, slot, grad, own_share }
    }

    /// Number of wall slots (boundary particles with fluid around them): the length of the pressure arrays.
    pub fn walls(&self) -> usize {
        self.active.len()
    }

    /// The wall pressures over rho0^2 (the p_b / rho0^2 of the pair term, m^5/(kg s^2)) from the fluid pressures
    /// `p_fluid(f)`, Pa, with the hydrostatic part when `hydrostatic`; written into `out` (one entry per slot,
    /// [`Self::walls`]). With `change`, the difference from the values `out` held before is written there (for
    /// incremental velocity updates).
    pub fn pressures_over_rho2(
        &self,
        p_fluid: impl Fn(usize) -> f32 + Sync,
        hydrostatic: bool,
        rho0: f32,
        out: &mut [f32],
        change: Option<&mut [f32]>,
    ) {
        let inv = 1.0 / (rho0 * rho0);
        let value = |k: usize| {
            let mut p: f32 =
                self.around.of(k).iter().zip(self.weight.row(k)).map(|(&f, w)| p_fluid(f as usize) * w).sum();
            if hydrostatic {
                p += self.hydrostatic_pa[k];
            }
            p.max(0.0) * inv
        };
        match change {
            Some(change) => {
                out.par_iter_mut().zip(change.par_iter_mut()).enumerate().with_min_len(256).for_each(|(k, (o, c))| {
                    let v = value(k);
                    *c = v - *o;
                    *o = v;
                })
            }
            None => out.par_iter_mut().enumerate().with_min_len(256).for_each(|(k, o)| *o = value(k)),
        }
    }

    /// sum_b rho0 V_b (pi + pb_b) grad W_ib for fluid particle `i` over its boundary neighbours, with
    /// `pi` = p_i / rho_i^2 and `pb` (per slot) from [`Self::pressures_over_rho2`].
    #[inline]
    pub fn term(&self, i: usize, pi: f32, pb: &[f32]) -> Vec3A {
        let mut acc = Vec3A::ZERO;
        for (&k, g) in self.slot.row(i).iter().zip(self.grad.row(i)) {
            acc += *g * (pi + pb[k as usize]);
        }
        acc
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use volcano_core::kernel::CubicSpline;

    /// Fluid at rest on a floor in a hydrostatic field p = rho0 g (H - y): the extrapolated wall pressure
    /// continues the field below the floor (the floor layer at y = -s/2 gets rho0 g (H + s/2) within the
    /// kernel's averaging, a linear field is reproduced exactly by a normalised weighted mean).
    #[test]
    fn extrapolation_continues_a_hydrostatic_field() {
        let s = 0.02f32;
        let k = CubicSpline::new(2.0 * s);
        let (rho0, g, height) = (1000.0f32, 9.81f32, 0.2f32);
        let mut x = Vec::new();
        for i in 0..10 {
            for j in 0..10 {
                for l in 0..10 {
                    x.push(Vec3A::new((i as f32 + 0.5) * s, (j as f32 + 0.5) * s, (l as f32 + 0.5) * s));
                }
            }
        }
        let bx: Vec<Vec3A> = (0..10)
            .flat_map(|i| (0..10).map(move |l| Vec3A::new((i as f32 + 0.5) * s, -0.5 * s, (l as f32 + 0.5) * s)))
            .collect();
        let bv = vec![s * s * s; bx.len()];
        let rows: Vec<Vec<u32>> = x
            .iter()
            .map(|xi| (0..bx.len() as u32).filter(|&b| (*xi - bx[b as usize]).length() < 2.0 * s).collect())
            .collect();
        let lb = NeighborList::from_rows(&rows);
        let walls = ExtrapolatedWalls::new(&k, &x, &bx, &bv, &lb, Vec3A::new(0.0, -g, 0.0), rho0, None);
        let p: Vec<f32> = x.iter().map(|v| rho0 * g * (height - v.y)).collect();
        let mut pb = vec![-1.0f32; walls.walls()];
        assert_eq!(walls.walls(), bx.len(), "every floor particle has fluid above it");
        walls.pressures_over_rho2(|f| p[f], true, rho0, &mut pb, None);
        let centre = bx.iter().position(|b| (b.x - 0.09).abs() < 1e-4 && (b.z - 0.09).abs() < 1e-4).expect("centre");
        let expected = rho0 * g * (height + 0.5 * s);
        let got = pb[centre] * rho0 * rho0;
        assert!((got - expected).abs() < 1e-3 * expected, "wall pressure {got} Pa vs {expected} Pa");
        // Without the hydrostatic part the wall only averages the fluid above it: lower by rho0 g times the
        // weighted mean lever arm (at least half a spacing).
        walls.pressures_over_rho2(|f| p[f], false, rho0, &mut pb, None);
        assert!(pb[centre] * rho0 * rho0 < expected - rho0 * g * 0.5 * s);
    }
}
