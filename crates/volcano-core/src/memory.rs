//! The estimated peak memory of a run, printed by `volcano check` and `volcano run` before the run allocates
//! its emitted particles, neighbour lists and solver scratch.
//!
//! The peak is the sum of what lives through the whole run (the store's columns at the peak particle counts,
//! the neighbour lists and grids of `neighbor_search`, and what stages keep between steps) plus the largest
//! scratch of any one stage (a stage's scratch is freed before the next stage runs). The peak counts are the
//! particles the blocks made plus what every emitter can add ([`crate::Stage::max_inserted`]). Pair counts
//! follow from the lattice: a particle inside a phase has the full lattice neighbourhood within the kernel's
//! support (26 for a support of two spacings), a lava particle on a wall half as many wall particles (the
//! eruption's thin flow lies on the mountain; a thick block on the ground has fewer: then the estimate is
//! high).

use crate::phase::Phase;
use crate::scene::SceneConfig;

/// What an emitting stage can add to a phase ([`crate::Stage::max_inserted`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Inserted {
    /// Up to this many particles more than the phase holds.
    Adds(u64),
    /// Particles while the phase holds fewer than this many (removal, a lifetime, keeps it there): the phase's
    /// peak is this cap or what it holds, whichever is more, not their sum.
    UpTo(u64),
}

impl Inserted {
    /// The peak counts of a run that starts with `now` per phase, with what each stage inserts: every cap (or
    /// what the phase holds, if more) plus every addition.
    pub fn peak(now: [u64; 3], inserted: impl IntoIterator<Item = (Phase, Inserted)>) -> [u64; 3] {
        let (mut base, mut adds) = (now, [0u64; 3]);
        for (ph, i) in inserted {
            let k = ph.index();
            match i {
                Inserted::Adds(n) => adds[k] = adds[k].saturating_add(n),
                Inserted::UpTo(n) => base[k] = base[k].max(n),
            }
        }
        std::array::from_fn(|k| base[k].saturating_add(adds[k]))
    }

    /// The particles it can bring in at most (for naming the largest source).
    pub fn count(&self) -> u64 {
        match *self {
            Inserted::Adds(n) | Inserted::UpTo(n) => n,
        }
    }
}

/// Bytes of one item of an estimate.
#[derive(Clone, Debug, PartialEq)]
pub struct MemoryItem {
    /// What it is: `"lava columns"`, `"neighbour lists"`, `"viscosity solve"`.
    pub what: String,
    pub bytes: u64,
    /// Lives through the run (else: stage scratch, of which only the largest counts).
    pub resident: bool,
    /// Held once by the run whichever stages name it (the static boundary's grid that every neighbour search
    /// shares): the estimate counts the first stage's item of this `what` only.
    pub shared: bool,
}

impl MemoryItem {
    /// Kept between steps (lists, grids, caches).
    pub fn resident(what: &str, bytes: u64) -> Self {
        MemoryItem { what: what.to_string(), bytes, resident: true, shared: false }
    }

    /// [`MemoryItem::resident`], held once however many stages name it (see [`MemoryItem::shared`]).
    pub fn shared(what: &str, bytes: u64) -> Self {
        MemoryItem { shared: true, ..Self::resident(what, bytes) }
    }

    /// Allocated and freed within one call of the stage.
    pub fn scratch(what: &str, bytes: u64) -> Self {
        MemoryItem { what: what.to_string(), bytes, resident: false, shared: false }
    }
}

/// What the stages' estimates depend on.
#[derive(Clone, Copy, Debug)]
pub struct MemoryInputs<'a> {
    pub scene: &'a SceneConfig,
    /// Peak particle count per phase (index [`Phase::index`]).
    pub peak: [u64; 3],
    /// Neighbours of a particle inside its phase: the lattice neighbourhood within the kernel's support.
    pub full_neighbourhood: u64,
    /// The box the boundary particles span (they do not move), m.
    pub boundary_extent: [f32; 3],
    /// The largest value of each column the stages write, where every stage that writes it bounds it
    /// ([`crate::Stage::column_max`]).
    pub column_max: &'a [ColumnMax],
}

/// The largest value the stages write into one column.
#[derive(Clone, Debug, PartialEq)]
pub struct ColumnMax {
    pub phase: Phase,
    pub attr: &'static str,
    /// `None` when a stage writes it without a bound.
    pub max: Option<f32>,
}

impl MemoryInputs<'_> {
    pub fn count(&self, phase: Phase) -> u64 {
        self.peak[phase.index()]
    }

    /// The largest value a column can hold during the run: known only where stages write it and every one of
    /// them bounds what it writes (a column no stage writes holds what the blocks or a checkpoint put there).
    pub fn column_max(&self, phase: Phase, attr: &str) -> Option<f32> {
        self.column_max.iter().find(|c| c.phase == phase && c.attr == attr).and_then(|c| c.max)
    }

    /// Estimated pairs of `a`'s particles with `b`'s (see the module documentation).
    pub fn pairs(&self, a: Phase, b: Phase) -> u64 {
        if a == b {
            self.count(a) * self.full_neighbourhood
        } else if b == Phase::Boundary {
            self.count(a) * self.full_neighbourhood.div_ceil(2)
        } else {
            // Lava among smoke and the like: both present only where they meet.
            self.count(a).min(self.count(b)) * self.full_neighbourhood.div_ceil(2)
        }
    }

    /// Bytes the grid of a phase keeps at its peak count, and bytes its build needs on top while it runs: the
    /// boundary's over the box it spans; a moving phase's at 2 cells of half the support per particle (1 for a
    /// block at rest; a spread flow up to 8 of them, or up to 16 of the support).
    pub fn grid(&self, phase: Phase) -> GridBytes {
        let n = self.count(phase);
        if phase == Phase::Boundary {
            return grid_bytes(self.scene, n, self.boundary_extent);
        }
        dense_grid(2 * n, n, false)
    }
}

/// A grid's bytes: what it keeps, and what its build holds on top while it runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct GridBytes {
    pub kept: u64,
    pub build: u64,
}

impl GridBytes {
    /// Both: the peak of a grid that is built and dropped within one stage.
    pub fn total(&self) -> u64 {
        self.kept + self.build
    }
}

/// A dense grid of `cells` cells and `n` particles: kept, a start (4 bytes) per cell and the sorted rows and
/// their positions (20) per particle, and for a moving phase the ranks (4 a particle), for the static boundary
/// the near mask instead (a bit a cell, marked in place); the build's cell of each particle (4) and its copy of
/// the starts (4 a cell).
fn dense_grid(cells: u64, n: u64, static_boundary: bool) -> GridBytes {
    if n == 0 {
        return GridBytes::default();
    }
    let (mask, ranks) = if static_boundary { (cells.div_ceil(8), 0) } else { (0, 4 * n) };
    GridBytes { kept: 4 * cells + mask + 20 * n + ranks, build: 4 * cells + 4 * n }
}

/// Bytes of a [`crate::neighbors::Grid`] of `n` particles spanning a box of `extent` (m) for queries of the
/// kernel's support, in the layout the grid chooses: dense cells (see [`dense_grid`]) of half the support while
/// they take at most 8 cells a particle or of the support while at most 16, else only the occupied cells (kept:
/// at most one a particle, 8 bytes, and 32 for its row in the hash table at most half full, and 20 for the sorted
/// row and position, and the near mask's bit a cell where it is kept; the build: its sort's 24 bytes a particle).
pub fn grid_bytes(scene: &SceneConfig, n: u64, extent: [f32; 3]) -> GridBytes {
    if n == 0 {
        return GridBytes::default();
    }
    let h = f64::from(scene.support_m());
    let cells = |c: f64| {
        extent.iter().map(|&e| (f64::from(e.max(0.0)) / c).floor() as u64 + 1).fold(1u64, |a, d| a.saturating_mul(d))
    };
    let (share, dense) = crate::neighbors::layout(cells(0.5 * h), cells(h), n);
    if dense {
        dense_grid(cells(f64::from(share) * h), n, true)
    } else {
        // Its near mask: a bit a cell of the support, where that stays within 8 bytes a particle.
        let mask = Some(cells(h))
            .filter(|&c| c <= crate::neighbors::SPARSE_MASK_BITS_PER_PARTICLE * n)
            .map_or(0, |c| c.div_ceil(8));
        GridBytes { kept: (8 + 32 + 20) * n + mask, build: 24 * n }
    }
}

/// A run's estimate: its items and the peak they add up to.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MemoryEstimate {
    /// The peak particle counts it assumes, per phase (index [`Phase::index`]).
    pub peak: [u64; 3],
    pub items: Vec<MemoryItem>,
}

/// What the process holds beside its data (binary, thread stacks, allocator): 12-20 MB measured for small
/// runs.
pub const BASE_BYTES: u64 = 16 << 20;

impl MemoryEstimate {
    /// The estimated peak: the process base, every resident item and the largest scratch.
    pub fn peak_bytes(&self) -> u64 {
        // Saturating: a hostile count gives u64::MAX (refused by any budget), not a wrapped small sum.
        let resident = self.items.iter().filter(|i| i.resident).fold(0u64, |a, i| a.saturating_add(i.bytes));
        let scratch = self.items.iter().filter(|i| !i.resident).map(|i| i.bytes).max().unwrap_or(0);
        BASE_BYTES.saturating_add(resident).saturating_add(scratch)
    }

    /// The largest stage scratch.
    pub fn largest_scratch(&self) -> Option<&MemoryItem> {
        self.items.iter().filter(|i| !i.resident).max_by_key(|i| i.bytes)
    }

    /// One line for the CLI: `estimated peak memory 1.52 GiB (lava columns 312 MiB, ..., largest scratch:
    /// pcisph solve 640 MiB)`.
    pub fn summary(&self) -> String {
        let mib = |b: u64| (b as f64 / f64::from(1u32 << 20)).round();
        let mut parts: Vec<String> = self
            .items
            .iter()
            .filter(|i| i.resident && i.bytes >= 1 << 20)
            .map(|i| format!("{} {} MiB", i.what, mib(i.bytes)))
            .collect();
        if let Some(s) = self.largest_scratch() {
            parts.push(format!("largest scratch: {} {} MiB", s.what, mib(s.bytes)));
        }
        format!(
            "estimated peak memory {:.2} GiB ({})",
            self.peak_bytes() as f64 / f64::from(1u32 << 30),
            parts.join(", ")
        )
    }
}

/// Bytes of a row-indexed list with `rows` rows and `pairs` entries of `entry` bytes (start and length per row).
pub fn list_bytes(rows: u64, pairs: u64, entry: u64) -> u64 {
    rows * 8 + pairs * entry
}

/// Bytes of one element of a column.
pub fn kind_bytes(kind: crate::attr::AttrKind) -> u64 {
    match kind {
        crate::attr::AttrKind::F32 | crate::attr::AttrKind::U32 => 4,
        crate::attr::AttrKind::Vec3 => 16,
        crate::attr::AttrKind::U8 => 1,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A cap counts once, against what the phase already holds (a resumed run's 620k smoke at a cap of 620k is
    /// 620k, not 1.24M); additions add on top.
    #[test]
    fn caps_bound_the_count_and_additions_add() {
        let (lava, smoke) = (Phase::Lava, Phase::Smoke);
        let now = [1_000_000, 0, 620_000];
        assert_eq!(Inserted::peak(now, [(smoke, Inserted::UpTo(620_000))]), now);
        assert_eq!(Inserted::peak([0, 0, 10], [(smoke, Inserted::UpTo(500))]), [0, 0, 500]);
        let both = [(lava, Inserted::Adds(300)), (lava, Inserted::Adds(5)), (smoke, Inserted::UpTo(700_000))];
        assert_eq!(Inserted::peak(now, both), [1_000_305, 0, 700_000]);
        let capped_and_added = [(smoke, Inserted::UpTo(100)), (smoke, Inserted::Adds(7))];
        assert_eq!(Inserted::peak([0, 0, 40], capped_and_added), [0, 0, 107]);
        assert_eq!(Inserted::peak([u64::MAX, 0, 0], [(lava, Inserted::Adds(1))])[0], u64::MAX);
    }
}
