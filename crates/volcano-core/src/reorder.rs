//! Spatial reorder: sorts a phase's rows by the Morton (Z-order) code of their grid cell, so that particles
//! near in space are near in memory. Every column moves together and ids travel with their data. The pipeline
//! applies it at step boundaries every `scene.reorder_every_steps` steps (and once to static boundaries).

use glam::Vec3A;
use rayon::prelude::*;

use crate::attr::attrs;
use crate::store::PhaseStore;

/// Spreads the low 21 bits of `v` to every third bit.
fn spread(v: u64) -> u64 {
    let mut x = v & 0x1f_ffff;
    x = (x | x << 32) & 0x1f_0000_0000_ffff;
    x = (x | x << 16) & 0x1f_0000_ff00_00ff;
    x = (x | x << 8) & 0x100f_00f0_0f00_f00f;
    x = (x | x << 4) & 0x10c3_0c30_c30c_30c3;
    x = (x | x << 2) & 0x1249_2492_4924_9249;
    x
}

/// Morton code of the cell of `p` in a grid of `cell_m` cells anchored at `origin` (coordinates clamped to the
/// 2^21 cells per axis the code holds).
pub fn morton_key(p: Vec3A, origin: Vec3A, cell_m: f32) -> u64 {
    let c = ((p - origin) / cell_m).floor().max(Vec3A::ZERO).min(Vec3A::splat(2_097_151.0));
    spread(c.x as u64) | spread(c.y as u64) << 1 | spread(c.z as u64) << 2
}

/// Sorts `phase` by cell (stable within a cell). A phase without positions is left alone.
pub fn reorder_by_cell(phase: &mut PhaseStore, origin: Vec3A, cell_m: f32) {
    let Ok(x) = phase.vec3(attrs::POSITION.name) else {
        return;
    };
    let keys: Vec<u64> = x.par_iter().map(|p| morton_key(*p, origin, cell_m)).collect();
    if keys.windows(2).all(|w| w[0] <= w[1]) {
        return;
    }
    phase.sort_by_key(&keys);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn morton_interleaves_axes() {
        let o = Vec3A::ZERO;
        assert_eq!(morton_key(Vec3A::new(0.5, 0.5, 0.5), o, 1.0), 0);
        assert_eq!(morton_key(Vec3A::new(1.5, 0.0, 0.0), o, 1.0), 0b001);
        assert_eq!(morton_key(Vec3A::new(0.0, 1.5, 0.0), o, 1.0), 0b010);
        assert_eq!(morton_key(Vec3A::new(0.0, 0.0, 1.5), o, 1.0), 0b100);
        assert_eq!(morton_key(Vec3A::new(3.5, 3.5, 3.5), o, 1.0), 0b111_111);
        assert_eq!(spread(0x1f_ffff).count_ones(), 21);
    }
}
