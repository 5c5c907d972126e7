//! Neighbour search: a uniform grid with cell size = support radius, built by a counting sort of particle
//! indices into cell order (one dense array of cell starts over the particles' bounding box, no hash map per
//! cell), and compact neighbour lists (CSR) for each query set against each grid, within a phase and across
//! phases. Deterministic: lists are built in particle order, neighbours in cell order.

use glam::Vec3A;
use rayon::prelude::*;
use thiserror::Error;

use crate::scene::Aabb;

/// Errors of the neighbour search.
#[derive(Debug, Error, PartialEq)]
pub enum NeighborError {
    #[error("particle at row {index} is at {position:?} m, outside the domain {min:?}..{max:?} m")]
    OutsideDomain { index: usize, position: [f32; 3], min: [f32; 3], max: [f32; 3] },
    #[error(
        "the grid would need {cells} cells (cell {cell_m} m over {extent:?} m); raise the spacing or shrink the domain"
    )]
    TooManyCells { cells: u64, cell_m: f32, extent: [f32; 3] },
}

/// Particles sorted into cells.
#[derive(Debug, Clone, Default)]
pub struct Grid {
    origin: Vec3A,
    cell_m: f32,
    inv_cell: f32,
    dims: [i32; 3],
    /// `cell_start[c]..cell_start[c + 1]` indexes `sorted` for cell c.
    cell_start: Vec<u32>,
    /// Particle rows in cell order (rows skipped by the build are absent).
    sorted: Vec<u32>,
}

const MAX_CELLS: u64 = 1 << 28;

impl Grid {
    /// Sorts `positions` into cells of `cell_m`. Rows with `skip[i]` set are left out. Every other row must lie
    /// inside `domain`.
    pub fn build(
        positions: &[Vec3A],
        skip: Option<&[bool]>,
        domain: &Aabb,
        cell_m: f32,
    ) -> Result<Grid, NeighborError> {
        let skipped = |i: usize| skip.is_some_and(|s| s[i]);
        if let Some(index) =
            (0..positions.len()).into_par_iter().find_first(|&i| !skipped(i) && !domain.contains(positions[i]))
        {
            return Err(NeighborError::OutsideDomain {
                index,
                position: positions[index].to_array(),
                min: domain.min.to_array(),
                max: domain.max.to_array(),
            });
        }
        let (lo, hi) = positions
            .par_iter()
            .enumerate()
            .filter(|(i, _)| !skipped(*i))
            .map(|(_, p)| (*p, *p))
            .reduce(|| (Vec3A::splat(f32::MAX), Vec3A::splat(f32::MIN)), |a, b| (a.0.min(b.0), a.1.max(b.1)));
        if lo.x > hi.x {
            return Ok(Grid { cell_m, inv_cell: 1.0 / cell_m, ..Default::default() });
        }
        let inv_cell = 1.0 / cell_m;
        let origin = lo;
        let ext = hi - lo;
        let dims = [0, 1, 2].map(|a| (ext[a] * inv_cell).floor() as i32 + 1);
        let cells = dims.iter().map(|&d| d as u64).product::<u64>();
        if cells > MAX_CELLS {
            return Err(NeighborError::TooManyCells { cells, cell_m, extent: ext.to_array() });
        }
        let mut g = Grid { origin, cell_m, inv_cell, dims, cell_start: Vec::new(), sorted: Vec::new() };
        let cell_of: Vec<u32> = positions
            .par_iter()
            .enumerate()
            .map(|(i, p)| if skipped(i) { u32::MAX } else { g.cell_index(*p) })
            .collect();
        // Counting sort: count, prefix sum, scatter in row order (deterministic order within a cell).
        let mut start = vec![0u32; cells as usize + 1];
        for &c in &cell_of {
            if c != u32::MAX {
                start[c as usize + 1] += 1;
            }
        }
        for c in 0..cells as usize {
            start[c + 1] += start[c];
        }
        let mut fill = start.clone();
        let mut sorted = vec![0u32; start[cells as usize] as usize];
        for (i, &c) in cell_of.iter().enumerate() {
            if c != u32::MAX {
                sorted[fill[c as usize] as usize] = i as u32;
                fill[c as usize] += 1;
            }
        }
        g.cell_start = start;
        g.sorted = sorted;
        Ok(g)
    }

    fn coords(&self, p: Vec3A) -> [i32; 3] {
        let c = ((p - self.origin) * self.inv_cell).floor();
        [c.x as i32, c.y as i32, c.z as i32]
    }

    fn cell_index(&self, p: Vec3A) -> u32 {
        let c = self.coords(p);
        let c = [0, 1, 2].map(|a| c[a].clamp(0, self.dims[a] - 1));
        (c[0] + self.dims[0] * (c[1] + self.dims[1] * c[2])) as u32
    }

    /// Cell edge, m.
    pub fn cell_m(&self) -> f32 {
        self.cell_m
    }

    /// Number of particles in the grid.
    pub fn len(&self) -> usize {
        self.sorted.len()
    }

    pub fn is_empty(&self) -> bool {
        self.sorted.is_empty()
    }

    /// Calls `f(j)` for every grid particle j in the 27 cells around `p` (a superset of those within one cell
    /// size); callers test the distance.
    #[inline]
    pub fn for_each_candidate(&self, p: Vec3A, mut f: impl FnMut(u32)) {
        if self.sorted.is_empty() {
            return;
        }
        let c = self.coords(p);
        for dz in -1..=1 {
            let z = c[2] + dz;
            if z < 0 || z >= self.dims[2] {
                continue;
            }
            for dy in -1..=1 {
                let y = c[1] + dy;
                if y < 0 || y >= self.dims[1] {
                    continue;
                }
                let row = self.dims[0] * (y + self.dims[1] * z);
                let x0 = (c[0] - 1).max(0);
                let x1 = (c[0] + 1).min(self.dims[0] - 1);
                if x0 > x1 {
                    continue;
                }
                // Cells x0..=x1 of this row are contiguous in `sorted`.
                let a = self.cell_start[(row + x0) as usize] as usize;
                let b = self.cell_start[(row + x1 + 1) as usize] as usize;
                for &j in &self.sorted[a..b] {
                    f(j);
                }
            }
        }
    }
}

/// Neighbour lists in compressed rows: the neighbours of query i are `indices[offsets[i]..offsets[i + 1]]`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct NeighborList {
    pub offsets: Vec<u32>,
    pub indices: Vec<u32>,
}

impl NeighborList {
    /// Neighbours of query row `i`.
    #[inline]
    pub fn of(&self, i: usize) -> &[u32] {
        &self.indices[self.offsets[i] as usize..self.offsets[i + 1] as usize]
    }

    /// Number of query rows.
    pub fn rows(&self) -> usize {
        self.offsets.len().saturating_sub(1)
    }

    /// Total number of pairs.
    pub fn pairs(&self) -> usize {
        self.indices.len()
    }

    /// The reverse lists: for each of the `grid_rows` grid particles, the queries that have it as a neighbour,
    /// in query order (deterministic counting sort, O(pairs)).
    pub fn transpose(&self, grid_rows: usize) -> NeighborList {
        let mut offsets = vec![0u32; grid_rows + 1];
        for &j in &self.indices {
            offsets[j as usize + 1] += 1;
        }
        for k in 0..grid_rows {
            offsets[k + 1] += offsets[k];
        }
        let mut fill = offsets.clone();
        let mut indices = vec![0u32; self.indices.len()];
        for i in 0..self.rows() {
            for &j in self.of(i) {
                indices[fill[j as usize] as usize] = i as u32;
                fill[j as usize] += 1;
            }
        }
        NeighborList { offsets, indices }
    }

    /// For every query position, the grid particles strictly within `radius` (excluding the query itself when
    /// `same_set`). Rows with `skip[i]` get no neighbours.
    pub fn build(
        queries: &[Vec3A],
        skip: Option<&[bool]>,
        grid: &Grid,
        grid_positions: &[Vec3A],
        radius: f32,
        same_set: bool,
    ) -> NeighborList {
        const CHUNK: usize = 1024;
        let r2 = radius * radius;
        let parts: Vec<(Vec<u32>, Vec<u32>)> = queries
            .par_chunks(CHUNK)
            .enumerate()
            .map(|(c, chunk)| {
                let mut counts = Vec::with_capacity(chunk.len());
                let mut idx = Vec::with_capacity(chunk.len() * 40);
                for (k, &p) in chunk.iter().enumerate() {
                    let i = c * CHUNK + k;
                    let before = idx.len();
                    if !skip.is_some_and(|s| s[i]) {
                        grid.for_each_candidate(p, |j| {
                            if (same_set && j as usize == i) || (p - grid_positions[j as usize]).length_squared() >= r2
                            {
                                return;
                            }
                            idx.push(j);
                        });
                    }
                    counts.push((idx.len() - before) as u32);
                }
                (counts, idx)
            })
            .collect();
        let total: usize = parts.iter().map(|p| p.1.len()).sum();
        let mut offsets = Vec::with_capacity(queries.len() + 1);
        let mut indices = Vec::with_capacity(total);
        offsets.push(0u32);
        for (counts, idx) in parts {
            for c in counts {
                let last = *offsets.last().expect("non-empty");
                offsets.push(last + c);
            }
            indices.extend_from_slice(&idx);
        }
        NeighborList { offsets, indices }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn domain() -> Aabb {
        Aabb { min: Vec3A::splat(-1.0), max: Vec3A::splat(1.0) }
    }

    #[test]
    fn outside_the_domain_is_an_error_not_a_panic() {
        let x = vec![Vec3A::ZERO, Vec3A::new(0.0, 1.5, 0.0)];
        let e = Grid::build(&x, None, &domain(), 0.1).expect_err("outside");
        assert!(matches!(e, NeighborError::OutsideDomain { index: 1, .. }));
        // Skipped rows may be anywhere.
        assert!(Grid::build(&x, Some(&[false, true]), &domain(), 0.1).is_ok());
    }

    #[test]
    fn transpose_reverses_every_pair() {
        let l = NeighborList { offsets: vec![0, 2, 2, 3], indices: vec![1, 3, 1] };
        let t = l.transpose(4);
        assert_eq!(t.of(0), &[] as &[u32]);
        assert_eq!(t.of(1), &[0, 2]);
        assert_eq!(t.of(2), &[] as &[u32]);
        assert_eq!(t.of(3), &[0]);
        assert_eq!(t.transpose(3), l);
    }

    #[test]
    fn an_empty_set_has_no_neighbours() {
        let g = Grid::build(&[], None, &domain(), 0.1).expect("grid");
        let l = NeighborList::build(&[Vec3A::ZERO], None, &g, &[], 0.1, false);
        assert_eq!(l.of(0), &[] as &[u32]);
    }
}

/// Name of the neighbour resource in [`crate::stage::Resources`].
pub const NEIGHBORS: &str = "neighbors";

/// The neighbour lists of one step, per (query phase, grid phase) pair, within the support radius.
#[derive(Debug, Clone, Default)]
pub struct Neighbors {
    /// Search radius (the kernel support), m.
    pub radius_m: f32,
    lists: Vec<((crate::Phase, crate::Phase), NeighborList)>,
}

impl Neighbors {
    pub fn new(radius_m: f32) -> Self {
        Neighbors { radius_m, lists: Vec::new() }
    }

    pub fn insert(&mut self, query: crate::Phase, grid: crate::Phase, list: NeighborList) {
        self.lists.retain(|(k, _)| *k != (query, grid));
        self.lists.push(((query, grid), list));
    }

    /// Neighbours in `grid` of each particle of `query`.
    pub fn get(&self, query: crate::Phase, grid: crate::Phase) -> Option<&NeighborList> {
        self.lists.iter().find(|(k, _)| *k == (query, grid)).map(|(_, l)| l)
    }

    /// Like [`Neighbors::get`], with an error that says which pair to add to the neighbour search.
    pub fn require(&self, query: crate::Phase, grid: crate::Phase) -> Result<&NeighborList, crate::StageError> {
        self.get(query, grid).ok_or_else(|| {
            crate::StageError::Failed(format!(
                "no {query}-{grid} neighbour lists: add [\"{query}\", \"{grid}\"] to the neighbor_search stage's pairs"
            ))
        })
    }
}
