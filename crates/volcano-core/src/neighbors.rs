//! Neighbour search: a uniform grid with cell size = support radius, built by a counting sort of particle
//! indices into cell order (one dense array of cell starts over the particles' bounding box, no hash map per
//! cell), and compact neighbour lists (CSR) for each query set against each grid, within a phase and across
//! phases. Deterministic: lists are built in particle order, neighbours in cell order.
//!
//! Where the particles fill too little of their bounding box for a dense array (more than 16 cells a particle
//! even with cells of the full radius: a tall, thin smoke plume, a few particles far from the rest), the grid
//! keeps only its occupied cells: the particles sorted by (cell, row) and a hash table from each occupied row
//! of cells to its cells, so memory and build time follow the particle count, never the volume. Both layouts
//! give the same particle order and the same candidates, in the same order.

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
        "the grid would need {cells} cells (cell {cell_m} m over {extent:?} m: particles that far apart); raise the spacing or shrink the domain"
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
    /// Where each cell's particles are in `sorted`.
    cells: Cells,
    /// Particle rows in cell order (rows skipped by the build are absent).
    sorted: Vec<u32>,
    /// Their positions, in the same order, so candidate loops stream contiguous memory.
    sorted_pos: Vec<Vec3A>,
    /// Per row of the input, its index in `sorted` (u32::MAX for skipped rows).
    rank: Vec<u32>,
    /// Optional: per cell, one bit, whether any particle lies within the query radius of it (see
    /// [`Grid::compute_near_mask`]); queries from cells without are answered at once.
    near: Option<Vec<u64>>,
}

const MAX_CELLS: u64 = 1 << 28;
/// Cells per axis at most (a sparse grid's cell keys then fit 63 bits).
const MAX_DIM: u64 = 1 << 21;

/// The cells of a grid.
#[derive(Debug, Clone)]
enum Cells {
    /// `start[c]..start[c + 1]` indexes `sorted` for cell c, over every cell of the bounding box.
    Dense(Vec<u32>),
    /// Only the occupied cells.
    Sparse(SparseCells),
}

impl Default for Cells {
    fn default() -> Self {
        Cells::Dense(Vec::new())
    }
}

/// The occupied cells of a sparse grid, in cell order (x fastest, then y, then z, as the dense index).
#[derive(Debug, Clone, Default)]
struct SparseCells {
    /// Per occupied cell its x; `start[k]..start[k + 1]` indexes `sorted` for occupied cell k.
    x: Vec<i32>,
    start: Vec<u32>,
    /// Open addressing by row key (y + ny z): (key, first occupied cell of the row, one past its last);
    /// `u64::MAX` marks an empty slot. At most half full.
    rows: Vec<(u64, u32, u32)>,
}

impl SparseCells {
    fn slot(key: u64, len: usize) -> usize {
        (key.wrapping_mul(0x9e37_79b9_7f4a_7c15) >> 20) as usize & (len - 1)
    }

    /// Builds the cells from the particles' cell keys in sorted order (`keys[k]`: key of `sorted[k]`).
    fn new(keys: &[u64], nx: u64) -> Self {
        let (mut x, mut start) = (Vec::new(), Vec::new());
        // Per occupied row: its key and first occupied cell (the next row's first ends it).
        let mut row_first: Vec<(u64, u32)> = Vec::new();
        for (k, &key) in keys.iter().enumerate() {
            if k == 0 || key != keys[k - 1] {
                let row = key / nx;
                if row_first.last().is_none_or(|r| r.0 != row) {
                    row_first.push((row, x.len() as u32));
                }
                x.push((key % nx) as i32);
                start.push(k as u32);
            }
        }
        start.push(keys.len() as u32);
        let len = (2 * row_first.len()).next_power_of_two().max(2);
        let mut rows = vec![(u64::MAX, 0u32, 0u32); len];
        for (r, &(row, first)) in row_first.iter().enumerate() {
            let end = row_first.get(r + 1).map_or(x.len() as u32, |next| next.1);
            let mut s = Self::slot(row, len);
            while rows[s].0 != u64::MAX {
                s = (s + 1) & (len - 1);
            }
            rows[s] = (row, first, end);
        }
        SparseCells { x, start, rows }
    }

    /// The range of `sorted` holding cells x0..=x1 of row `row`.
    #[inline]
    fn range(&self, row: u64, x0: i32, x1: i32) -> (usize, usize) {
        let len = self.rows.len();
        let mut s = Self::slot(row, len);
        loop {
            let (key, a, b) = self.rows[s];
            if key == row {
                let xs = &self.x[a as usize..b as usize];
                let ia = a as usize + xs.partition_point(|&c| c < x0);
                let ib = a as usize + xs.partition_point(|&c| c <= x1);
                return (self.start[ia] as usize, self.start[ib] as usize);
            }
            if key == u64::MAX {
                return (0, 0);
            }
            s = (s + 1) & (len - 1);
        }
    }

    fn bytes(&self) -> usize {
        self.x.len() * 4 + self.start.len() * 4 + self.rows.len() * 16
    }
}

/// Most mask bits a particle of a sparse grid pays for (8 bytes): past that, its queries get no mask (a dense
/// grid's mask is at most its cell array's size over 32).
pub(crate) const SPARSE_MASK_BITS_PER_PARTICLE: u64 = 64;

/// The near mask of [`Grid::compute_near_mask`]: one bit per cell of a grid of `dims` cells, set for every cell
/// within `k` cells along each axis of an `occupied` one (each occupied cell marks its (2k + 1)^3
/// neighbourhood: work by occupied cell, and no byte a cell while it runs). A sparse grid gets it too: without
/// it every query from the flow walks the rows of cells around it through the hash table. Measured while the
/// paper-scale mountain's grid was still sparse (24.8M cells of the support, a 3 MiB mask, for 3.0M
/// particles; since dense, see [`layout`]): the eruption's neighbour search at 5.7 s took 421-444 ms a step
/// without it, 367-372 with it.
fn near_bits(occupied: impl Iterator<Item = [usize; 3]>, dims: [usize; 3], k: usize) -> Vec<u64> {
    let [nx, ny, nz] = dims;
    let mut bits = vec![0u64; (nx * ny * nz).div_ceil(64)];
    for [x, y, z] in occupied {
        let (x0, x1) = (x.saturating_sub(k), (x + k).min(nx - 1));
        for zz in z.saturating_sub(k)..=(z + k).min(nz - 1) {
            for yy in y.saturating_sub(k)..=(y + k).min(ny - 1) {
                let base = nx * (yy + ny * zz);
                for c in base + x0..=base + x1 {
                    bits[c / 64] |= 1 << (c % 64);
                }
            }
        }
    }
    bits
}

/// How a grid over `n` particles lays out its cells, from the cell counts of its bounding box at half and at
/// the full radius: (cell edge as a share of the radius, dense).
pub(crate) fn layout(cells_half: u64, cells_full: u64, n: u64) -> (f32, bool) {
    // Cells of half the search radius visit about half as many candidates as cells of the radius; use them
    // when the dense cell array stays within a budget of 8 cells per particle; past that, dense cells of the
    // radius while they fit twice that budget (64 bytes a particle), else only the occupied cells. The sparse
    // layout answers each row of cells through its hash table: at the paper's counts (3.8 s of the eruption) the
    // 620k smoke particles' own lists took 106-123 ms a step sparse (6.1M cells of the radius, 9.8 a particle)
    // and 67-80 ms dense, their grid 24-29 against 14-18 ms. (Half cells past 8 a particle were not faster: the
    // eruption's lava at 5.7 s, 8.0 a particle, took as long with them.)
    let budget = (8 * n).clamp(1 << 16, MAX_CELLS);
    if cells_half <= budget { (0.5, true) } else { (1.0, cells_full <= (2 * budget).min(MAX_CELLS)) }
}

impl Grid {
    /// Sorts `positions` into cells for queries of radius up to `radius_m` (cells of radius/2 where memory allows,
    /// else of the radius). Rows with `skip[i]` set are left out. Every other row must lie inside `domain`.
    pub fn build(
        positions: &[Vec3A],
        skip: Option<&[bool]>,
        domain: &Aabb,
        radius_m: f32,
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
            return Ok(Grid { cell_m: radius_m, inv_cell: 1.0 / radius_m, ..Default::default() });
        }
        let origin = lo;
        let ext = hi - lo;
        // Cells per axis exactly as `coords` computes them (ext * (1 / c), not ext / c: the two round
        // differently, and a mismatch put particles past the cell array).
        let dims_for = |c: f32| {
            let inv = 1.0 / c;
            // Saturating: particles 1e30 m apart give u64::MAX cells (refused below), not a wrapped 0.
            [0, 1, 2].map(|a| ((ext[a] * inv).floor() as u64).saturating_add(1))
        };
        let count_cells = |c: f32| dims_for(c).iter().fold(1u64, |a, &d| a.saturating_mul(d));
        let n_in = positions.len() as u64;
        let (share, dense) = layout(count_cells(radius_m * 0.5), count_cells(radius_m), n_in);
        Self::build_as(positions, skip, origin, ext, radius_m * share, dense)
    }

    /// [`Grid::build`] with the cell edge and layout given (the particles already checked and bounded).
    fn build_as(
        positions: &[Vec3A],
        skip: Option<&[bool]>,
        origin: Vec3A,
        ext: Vec3A,
        cell_m: f32,
        dense: bool,
    ) -> Result<Grid, NeighborError> {
        let skipped = |i: usize| skip.is_some_and(|s| s[i]);
        let inv_cell = 1.0 / cell_m;
        let dims_u = [0, 1, 2].map(|a| ((ext[a] * inv_cell).floor() as u64).saturating_add(1));
        let cells = dims_u.iter().fold(1u64, |a, &d| a.saturating_mul(d));
        if (dense && cells > MAX_CELLS) || dims_u.iter().any(|&d| d > MAX_DIM) || !ext.is_finite() {
            return Err(NeighborError::TooManyCells { cells, cell_m, extent: ext.to_array() });
        }
        let dims = dims_u.map(|d| d as i32);
        let mut g = Grid {
            origin,
            cell_m,
            inv_cell,
            dims,
            cells: Cells::default(),
            sorted: Vec::new(),
            sorted_pos: Vec::new(),
            rank: Vec::new(),
            near: None,
        };
        if !dense {
            // Sparse: sort (cell key, row) pairs, which orders rows within a cell as the counting sort does.
            let mut kv: Vec<(u64, u32)> = positions
                .par_iter()
                .enumerate()
                .filter(|(i, _)| !skipped(*i))
                .map(|(i, p)| (g.cell_key(*p), i as u32))
                .collect();
            kv.par_sort_unstable();
            let keys: Vec<u64> = kv.par_iter().map(|k| k.0).collect();
            let sorted: Vec<u32> = kv.par_iter().map(|k| k.1).collect();
            drop(kv);
            g.cells = Cells::Sparse(SparseCells::new(&keys, dims_u[0]));
            g.finish(positions, sorted);
            return Ok(g);
        }
        let cell_of: Vec<u32> = positions
            .par_iter()
            .enumerate()
            .map(|(i, p)| if skipped(i) { u32::MAX } else { g.cell_key(*p) as u32 })
            .collect();
        // Counting sort: count, prefix sum, scatter in row order (deterministic order within a cell).
        let (start, sorted) = counting_sort(&cell_of, cells as usize);
        g.cells = Cells::Dense(start);
        g.finish(positions, sorted);
        Ok(g)
    }

    /// Stores the particles in cell order with their positions and ranks.
    fn finish(&mut self, positions: &[Vec3A], sorted: Vec<u32>) {
        self.sorted_pos = sorted.par_iter().map(|&i| positions[i as usize]).collect();
        self.rank = vec![u32::MAX; positions.len()];
        // The inverse permutation in parallel over disjoint ranges of rows: every part reads all of `sorted`
        // and writes only its own rows' ranks.
        let n = positions.len();
        let parts = scan_parts(n, sorted.len(), 16);
        split_parts(&mut self.rank, &parts, n).into_par_iter().for_each(|(lo, seg)| {
            for (k, &i) in sorted.iter().enumerate() {
                if let Some(r) = own(seg, lo, i) {
                    *r = k as u32;
                }
            }
        });
        self.sorted = sorted;
    }

    /// Whether the grid keeps only its occupied cells.
    pub fn is_sparse(&self) -> bool {
        matches!(self.cells, Cells::Sparse(_))
    }

    /// Bytes of the cell index (the dense starts or the sparse cells and rows).
    pub fn cell_bytes(&self) -> usize {
        match &self.cells {
            Cells::Dense(s) => s.len() * 4,
            Cells::Sparse(s) => s.bytes(),
        }
    }

    fn coords(&self, p: Vec3A) -> [i32; 3] {
        let c = ((p - self.origin) * self.inv_cell).floor();
        [c.x as i32, c.y as i32, c.z as i32]
    }

    /// The linear index of `p`'s cell, x fastest (clamped into the grid).
    fn cell_key(&self, p: Vec3A) -> u64 {
        let c = self.coords(p);
        let c = [0, 1, 2].map(|a| c[a].clamp(0, self.dims[a] - 1) as u64);
        let [nx, ny, _] = self.dims.map(|d| d as u64);
        c[0] + nx * (c[1] + ny * c[2])
    }

    /// Marks every cell within ceil(radius / cell) cells along each axis of an occupied cell (see [`near_bits`]),
    /// so that queries far from every particle skip the row scan. Worth it for grids reused over many steps
    /// (static boundaries).
    pub fn compute_near_mask(&mut self, radius: f32) {
        let [nx, ny, nz] = self.dims.map(|d| d as usize);
        if nx * ny * nz == 0 {
            return;
        }
        let k = (radius * self.inv_cell).ceil() as usize;
        self.near = match &self.cells {
            Cells::Dense(start) => {
                let occupied = (0..nx * ny * nz)
                    .filter(|&c| start[c + 1] > start[c])
                    .map(|c| [c % nx, (c / nx) % ny, c / (nx * ny)]);
                Some(near_bits(occupied, [nx, ny, nz], k))
            }
            Cells::Sparse(sp) => {
                // One bit a cell of the bounding box, while that stays within the mask's bytes a particle.
                let cells = (nx * ny * nz) as u64;
                (cells <= SPARSE_MASK_BITS_PER_PARTICLE * self.sorted.len() as u64).then(|| {
                    let occupied = sp.rows.iter().filter(|r| r.0 != u64::MAX).flat_map(|&(row, a, b)| {
                        let (y, z) = ((row % ny as u64) as usize, (row / ny as u64) as usize);
                        sp.x[a as usize..b as usize].iter().map(move |&x| [x as usize, y, z])
                    });
                    near_bits(occupied, [nx, ny, nz], k)
                })
            }
        };
    }

    /// Drops the per-row ranks, which only queries of the grid's own particles read ([`NeighborList::rebuild`]
    /// with `same_set`): for a grid that only other phases query (the static boundary's, 4 bytes a particle).
    pub fn forget_ranks(&mut self) {
        self.rank = Vec::new();
    }

    /// False when the mask says no particle lies within the query radius of `p`'s cell.
    #[inline]
    fn maybe_near(&self, p: Vec3A) -> bool {
        let Some(m) = &self.near else { return true };
        let c = ((p - self.origin) * self.inv_cell).floor();
        let c = [c.x as i32, c.y as i32, c.z as i32];
        if (0..3).any(|a| c[a] < 0 || c[a] >= self.dims[a]) {
            return true;
        }
        let c = (c[0] + self.dims[0] * (c[1] + self.dims[1] * c[2])) as usize;
        m[c / 64] >> (c % 64) & 1 == 1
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

    /// Calls `f(j, x_j)` for every grid particle j in the cells that intersect the ball of radius `r` around `p`
    /// (a superset of the particles within `r`; callers test the distance). `r` must not exceed the radius the
    /// grid was built for.
    #[inline]
    pub fn for_each_candidate(&self, p: Vec3A, r: f32, mut f: impl FnMut(u32, Vec3A)) {
        self.scan(p, r, None, |js, xs| js.iter().zip(xs).for_each(|(&j, &xj)| f(j, xj)));
    }

    /// Like [`Grid::for_each_candidate`] for the grid particle of sorted index `k` at `p`, but only the
    /// candidates after it in grid order (later rows of cells, later cells of its row, later particles of its
    /// cell): each pair of the set is visited once.
    #[cfg(test)]
    fn for_each_forward_candidate(&self, k: usize, p: Vec3A, r: f32, mut f: impl FnMut(u32, Vec3A)) {
        self.scan(p, r, Some(k), |js, xs| js.iter().zip(xs).for_each(|(&j, &xj)| f(j, xj)));
    }

    /// Appends to `out` the grid particles strictly within `r` of `p`, in candidate order
    /// ([`Grid::for_each_candidate`], or only the forward ones of sorted index `k`), leaving out `own` (the
    /// query itself, where it is in the grid). Branch-free per candidate: each candidate is pushed and taken back
    /// when it is outside, so the test's outcome, irregular in a flow, costs no mispredicted branch (the same
    /// lists as a conditional push). Measured on the 1 cm lava block (2-vCPU VM, 2 threads, interleaved, the same
    /// state hashes): 60 steps from its state at 1 s (3.05M pairs, the lava's own lists 22-24 ms a step with the
    /// conditional push, against 7 ms for as many pairs in the lattice it starts as) the neighbour search took
    /// 24.9-26.9 ms a step with the conditional push and 19.9-21.8 ms with this; at 6.4 mm (398k lava), 20 steps
    /// from 0.3 s, 128-134 against 108-110 ms. The lattice a block starts as is the exception: there the test's
    /// pattern repeats and the branch was predicted (the 1 cm block's first 30 steps 8.9-10.7 against 10.9-11.0
    /// ms, the 4.4 mm block's first 10 steps 128-132 against 162-166 ms), a state no flow stays in.
    #[inline]
    fn push_within(&self, p: Vec3A, r: f32, forward_of: Option<usize>, own: Option<u32>, out: &mut Vec<u32>) {
        let r2 = r * r;
        let own = own.unwrap_or(u32::MAX);
        self.scan(p, r, forward_of, |js, xs| {
            out.reserve(js.len());
            for (&j, &xj) in js.iter().zip(xs) {
                out.push(j);
                let outside = ((p - xj).length_squared() >= r2) | (j == own);
                out.truncate(out.len() - usize::from(outside));
            }
        });
    }

    /// Calls `f(js, xs)` with the grid particles (and their positions) of every row of cells that intersects the
    /// ball of radius `r` around `p`, or only those after sorted index `k` with `forward_of`.
    #[inline]
    fn scan(&self, p: Vec3A, r: f32, forward_of: Option<usize>, mut f: impl FnMut(&[u32], &[Vec3A])) {
        if self.sorted.is_empty() {
            return;
        }
        let rel = (p - self.origin) * self.inv_cell;
        let rc = r * self.inv_cell;
        let lo = (rel - rc).floor();
        let hi = (rel + rc).floor();
        let clamp = |v: f32, a: usize| (v as i32).clamp(-1, self.dims[a]);
        let (x0, x1) = (clamp(lo.x, 0).max(0), clamp(hi.x, 0).min(self.dims[0] - 1));
        let (y0, y1) = (clamp(lo.y, 1).max(0), clamp(hi.y, 1).min(self.dims[1] - 1));
        let (mut z0, z1) = (clamp(lo.z, 2).max(0), clamp(hi.z, 2).min(self.dims[2] - 1));
        if x0 > x1 {
            return;
        }
        // Forward scans start at the particle's own row of cells.
        let own = rel.floor();
        let (cy, cz) = (own.y as i32, own.z as i32);
        if forward_of.is_some() {
            z0 = cz;
        }
        let rc2 = rc * rc;
        // Distance (in cells) from the query to the nearest point of cell interval [c, c + 1] along one axis.
        let gap = |q: f32, c: i32| {
            let c = c as f32;
            if q < c {
                c - q
            } else if q > c + 1.0 {
                q - c - 1.0
            } else {
                0.0
            }
        };
        for z in z0..=z1 {
            let dz = gap(rel.z, z);
            let ys = if forward_of.is_some() && z == cz { cy } else { y0 };
            for y in ys..=y1 {
                let dy = gap(rel.y, y);
                if dy * dy + dz * dz >= rc2 {
                    continue;
                }
                // Cells x0..=x1 of this row are contiguous in `sorted`; a forward scan of its own row starts
                // right after the particle.
                let (a, b) = match &self.cells {
                    Cells::Dense(start) => {
                        let row = (self.dims[0] * (y + self.dims[1] * z)) as usize;
                        (start[row + x0 as usize] as usize, start[row + x1 as usize + 1] as usize)
                    }
                    Cells::Sparse(sp) => sp.range(y as u64 + self.dims[1] as u64 * z as u64, x0, x1),
                };
                let a = match forward_of {
                    Some(k) if z == cz && y == cy => k + 1,
                    _ => a,
                };
                if a >= b {
                    continue;
                }
                f(&self.sorted[a..b], &self.sorted_pos[a..b]);
            }
        }
    }
}

/// Neighbour lists: the neighbours of query i are
/// `indices[start[i]..start[i] + len[i]]`: segments are stored in the order the build visits the queries (grid
/// cell order), which need not be row order.
#[derive(Debug, Clone, Default)]
pub struct NeighborList {
    start: Vec<u32>,
    len: Vec<u32>,
    indices: Vec<u32>,
}

impl PartialEq for NeighborList {
    /// Equal when every row has the same neighbours in the same order (whatever the storage layout).
    fn eq(&self, o: &Self) -> bool {
        self.rows() == o.rows() && (0..self.rows()).all(|i| self.of(i) == o.of(i))
    }
}

impl NeighborList {
    /// Builds lists from per-row neighbour vectors (row order), for tests and small cases.
    pub fn from_rows(rows: &[Vec<u32>]) -> Self {
        let mut l = NeighborList::default();
        for r in rows {
            l.start.push(l.indices.len() as u32);
            l.len.push(r.len() as u32);
            l.indices.extend_from_slice(r);
        }
        l
    }

    /// Lists with `rows` rows, row k holding `count(k)` neighbours written by `fill(k, row)`; rows are filled in
    /// parallel into one contiguous store (the same lists whatever the thread count).
    pub fn from_row_fn(
        rows: usize,
        count: impl Fn(usize) -> usize + Sync,
        fill: impl Fn(usize, &mut [u32]) + Sync,
    ) -> NeighborList {
        let len: Vec<u32> = (0..rows).into_par_iter().with_min_len(256).map(|k| count(k) as u32).collect();
        let mut start = Vec::with_capacity(rows);
        let mut total = 0u32;
        for &l in &len {
            start.push(total);
            total += l;
        }
        let mut indices = vec![0u32; total as usize];
        split_at_lengths(&mut indices, len.iter().map(|&l| l as usize))
            .into_par_iter()
            .enumerate()
            .with_min_len(256)
            .for_each(|(k, row)| fill(k, row));
        NeighborList { start, len, indices }
    }

    /// `rows` rows, row k a copy of row `pick(k)` of this list (empty where `pick` gives `None`).
    pub fn select_rows(&self, rows: usize, pick: impl Fn(usize) -> Option<usize> + Sync) -> NeighborList {
        let of = |k: usize| pick(k).map_or(&[][..], |i| self.of(i));
        NeighborList::from_row_fn(rows, |k| of(k).len(), |k, row| row.copy_from_slice(of(k)))
    }

    /// Appends the rows of `other` after this list's rows.
    pub fn append(&mut self, other: &NeighborList) {
        for i in 0..other.rows() {
            self.start.push(self.indices.len() as u32);
            self.len.push(other.len[i]);
            self.indices.extend_from_slice(other.of(i));
        }
    }

    /// Neighbours of query row `i`.
    #[inline]
    pub fn of(&self, i: usize) -> &[u32] {
        let s = self.start[i] as usize;
        &self.indices[s..s + self.len[i] as usize]
    }

    /// Number of query rows.
    pub fn rows(&self) -> usize {
        self.len.len()
    }

    /// Total number of pairs.
    pub fn pairs(&self) -> usize {
        self.indices.len()
    }

    /// The reverse lists: for each of the `grid_rows` grid particles, the queries that have it as a neighbour,
    /// in query order (deterministic counting sort, O(pairs)).
    pub fn transpose(&self, grid_rows: usize) -> NeighborList {
        let mut start = vec![0u32; grid_rows + 1];
        for &j in &self.indices {
            start[j as usize + 1] += 1;
        }
        for k in 0..grid_rows {
            start[k + 1] += start[k];
        }
        let len: Vec<u32> = (0..grid_rows).map(|k| start[k + 1] - start[k]).collect();
        let mut fill = start.clone();
        let mut indices = vec![0u32; self.indices.len()];
        for i in 0..self.rows() {
            for &j in self.of(i) {
                indices[fill[j as usize] as usize] = i as u32;
                fill[j as usize] += 1;
            }
        }
        start.pop();
        NeighborList { start, len, indices }
    }

    /// [`Self::transpose`] restricted to the grid particles that some query has as a neighbour: row k of the
    /// result belongs to grid particle `active[k]` (ascending), with its queries in query order. Returns the
    /// lists and `active`. For a large static set of which only a band takes part (walls near the fluid).
    ///
    /// Cost by what moves: when the grid set is much larger than the pairs (a 3M-particle mountain under a small
    /// flow), the active rows come from sorting the pairs' grid indices (O(pairs log pairs)) instead of arrays
    /// over the whole grid set (O(grid rows)); both give the same lists.
    pub fn transpose_active(&self, grid_rows: usize) -> (NeighborList, Vec<u32>) {
        let pairs = self.indices.len();
        if grid_rows <= 8 * pairs.max(1) {
            // Dense: the full transpose, its empty rows dropped. (A serial binary search of the active rows per
            // pair, as before, took 1.9 s for 17M pairs into a 3M-particle mountain on 2 cores; this 0.21 s.)
            let t = self.transpose(grid_rows);
            let active: Vec<u32> = (0..grid_rows as u32).filter(|&j| t.len[j as usize] > 0).collect();
            let start = active.iter().map(|&j| t.start[j as usize]).collect();
            let len = active.iter().map(|&j| t.len[j as usize]).collect();
            return (NeighborList { start, len, indices: t.indices }, active);
        }
        // Sparse: sort the pairs as (grid particle, query) keys; a grid particle's queries come out in query
        // order, as in the dense transpose.
        let mut keys: Vec<u64> = (0..self.rows())
            .into_par_iter()
            .flat_map_iter(|i| self.of(i).iter().map(move |&j| (u64::from(j) << 32) | i as u64))
            .collect();
        keys.par_sort_unstable();
        let indices: Vec<u32> = keys.par_iter().map(|&k| k as u32).collect();
        let mut active = Vec::new();
        let mut start = Vec::new();
        let mut len: Vec<u32> = Vec::new();
        for (at, k) in keys.iter().enumerate() {
            let j = (k >> 32) as u32;
            if active.last() == Some(&j) {
                *len.last_mut().unwrap_or_else(|| unreachable!("a row per active particle")) += 1;
            } else {
                active.push(j);
                start.push(at as u32);
                len.push(1);
            }
        }
        (NeighborList { start, len, indices }, active)
    }

    /// Lists of a set against its own grid: each pair is found once by scanning only the cells after a particle
    /// in grid order (about half the candidates), then written into both rows. Rows keep a deterministic order:
    /// a row's own forward neighbours in scan order, then the rows that found it, in row order.
    fn rebuild_symmetric(&mut self, positions: &[Vec3A], grid: &Grid, radius: f32) {
        let n = positions.len();
        let half = gather_chunks(positions, 20, |i, p, idx| {
            let rk = grid.rank[i];
            if rk != u32::MAX {
                grid.push_within(p, radius, Some(rk as usize), None, idx);
            }
        });
        // Row sizes: own forward pairs plus the times the row was found by others.
        let NeighborList { start, len, indices } = self;
        len.clear();
        len.extend(half.iter().flat_map(|(counts, _)| counts.iter().copied()));
        // The found-by counts and, below, the found-by entries, each in parallel over disjoint ranges of target
        // rows: every part reads all the half lists in row order and handles only its own targets, so each row
        // gets its finders in row order whatever the number of parts (the same lists as a serial pass; at 970k
        // particles and 16M half pairs the two serial passes took 35 + 85 ms of a 300 ms search on 2 cores).
        let parts = target_parts(n);
        split_parts(len, &parts, n).into_par_iter().for_each(|(lo, seg)| {
            for_each_half_pair(&half, |_, j| {
                if let Some(l) = own(seg, lo, j) {
                    *l += 1;
                }
            });
        });
        start.clear();
        let mut total = 0u32;
        for &l in len.iter() {
            start.push(total);
            total += l;
        }
        let mut fill = start.clone();
        // Every entry is written below; the kept allocation spares the page faults of a fresh one.
        indices.clear();
        indices.resize(total as usize, 0);
        // Where row `row`'s entries begin (`total` past the last row).
        let at = |row: usize| start.get(row).copied().unwrap_or(total) as usize;
        // Own forward neighbours first, for every row, so that each row's order does not depend on others: in
        // parallel by chunk of the half lists, whose rows are consecutive and whose entries lie in
        // indices[start[first row]..start[one past its last]].
        {
            let mut first = 0usize;
            let spans: Vec<(usize, usize)> = half
                .iter()
                .map(|(counts, _)| {
                    let span = (first, counts.len());
                    first += counts.len();
                    span
                })
                .collect();
            let entry_lens = spans.iter().map(|&(r, k)| at(r + k) - at(r));
            let outs = split_at_lengths(indices, entry_lens);
            let fills = split_at_lengths(&mut fill, spans.iter().map(|s| s.1));
            half.par_iter().zip(spans.par_iter()).zip(outs.into_par_iter().zip(fills)).for_each(
                |(((counts, idx), &(r0, _)), (out, fill))| {
                    let base = at(r0);
                    let mut from = 0usize;
                    for (&c, f) in counts.iter().zip(fill.iter_mut()) {
                        let to = *f as usize - base;
                        out[to..to + c as usize].copy_from_slice(&idx[from..from + c as usize]);
                        *f += c;
                        from += c as usize;
                    }
                },
            );
        }
        // The entries of target rows lo..hi lie in indices[start[lo]..start[hi]]: disjoint per part.
        let entry_lens = part_ranges(&parts, n).map(|(lo, hi)| at(hi) - at(lo));
        let slots: Vec<_> =
            split_parts(&mut fill, &parts, n).into_iter().zip(split_at_lengths(indices, entry_lens)).collect();
        slots.into_par_iter().for_each(|((lo, fill), out)| {
            let base = at(lo);
            for_each_half_pair(&half, |row, j| {
                if let Some(f) = own(fill, lo, j) {
                    out[*f as usize - base] = row as u32;
                    *f += 1;
                }
            });
        });
    }

    /// For every query position, the grid particles strictly within `radius` (excluding the query itself when
    /// `same_set`); `radius` must not exceed the grid's build radius. Rows with `skip[i]` get no neighbours.
    /// Rows are processed in order in parallel chunks and concatenated in order (deterministic).
    pub fn build(queries: &[Vec3A], skip: Option<&[bool]>, grid: &Grid, radius: f32, same_set: bool) -> NeighborList {
        let mut list = NeighborList::default();
        list.rebuild(queries, skip, grid, radius, same_set);
        list
    }

    /// [`Self::build`] into this list's storage, reusing its allocations (the same lists as a fresh build): for
    /// lists rebuilt every step. Measured at 970k fluid particles (32M pairs, 2-core VM): writing a fresh 128 MB
    /// index array cost about 100 ms a step in page faults alone, more than the copy itself.
    pub fn rebuild(&mut self, queries: &[Vec3A], skip: Option<&[bool]>, grid: &Grid, radius: f32, same_set: bool) {
        if same_set && grid.rank.len() == queries.len() {
            return self.rebuild_symmetric(queries, grid, radius);
        }
        let parts = gather_chunks(queries, 40, |i, p, idx| {
            if !skip.is_some_and(|s| s[i]) && grid.maybe_near(p) {
                grid.push_within(p, radius, None, same_set.then_some(i as u32), idx);
            }
        });
        let n = queries.len();
        let NeighborList { start, len, indices } = self;
        start.clear();
        len.clear();
        indices.clear();
        start.reserve(n);
        len.reserve(n);
        indices.reserve(parts.iter().map(|p| p.1.len()).sum());
        for (counts, idx) in parts {
            let mut at = indices.len() as u32;
            for c in counts {
                start.push(at);
                len.push(c);
                at += c;
            }
            indices.extend_from_slice(&idx);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points in a few dense clusters and a scatter between them, in [-1, 1]^3.
    fn clustered(n: usize, seed: u64) -> Vec<Vec3A> {
        let mut state = seed;
        let mut next = move || {
            state = state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
            ((state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        };
        let centres = [Vec3A::new(-0.7, -0.6, -0.7), Vec3A::new(0.6, 0.7, 0.5), Vec3A::new(0.1, -0.2, 0.3)];
        (0..n)
            .map(|i| match i % 5 {
                4 => Vec3A::new(next(), next(), next()) * 0.99,
                k => centres[k % 3] + Vec3A::new(next(), next(), next()) * 0.08,
            })
            .collect()
    }

    fn candidates(g: &Grid, p: Vec3A, r: f32) -> Vec<u32> {
        let mut v = Vec::new();
        g.for_each_candidate(p, r, |j, _| v.push(j));
        v
    }

    /// The sparse layout holds the same particles in the same order and answers every query (plain and
    /// forward) with the same candidates in the same order as the dense one, so results do not depend on it.
    #[test]
    fn sparse_cells_give_the_dense_candidates_in_the_same_order() {
        let x = clustered(3000, 7);
        let (lo, hi) =
            x.iter().fold((Vec3A::splat(f32::MAX), Vec3A::splat(f32::MIN)), |(a, b), p| (a.min(*p), b.max(*p)));
        for cell in [0.05f32, 0.1] {
            let dense = Grid::build_as(&x, None, lo, hi - lo, cell, true).expect("dense");
            let sparse = Grid::build_as(&x, None, lo, hi - lo, cell, false).expect("sparse");
            assert!(sparse.is_sparse() && !dense.is_sparse());
            assert_eq!(dense.sorted, sparse.sorted);
            assert!(sparse.cell_bytes() < dense.cell_bytes(), "{} vs {}", sparse.cell_bytes(), dense.cell_bytes());
            let mut total = 0;
            for (k, &p) in dense.sorted_pos.iter().enumerate().step_by(7) {
                let (a, b) = (candidates(&dense, p, cell), candidates(&sparse, p, cell));
                assert_eq!(a, b, "query {k}");
                total += a.len();
                let (mut fa, mut fb) = (Vec::new(), Vec::new());
                dense.for_each_forward_candidate(k, p, cell, |j, _| fa.push(j));
                sparse.for_each_forward_candidate(k, p, cell, |j, _| fb.push(j));
                assert_eq!(fa, fb, "forward query {k}");
            }
            // Queries off the particles, outside the bounding box included.
            for q in clustered(400, 11) {
                assert_eq!(candidates(&dense, q * 1.2, cell), candidates(&sparse, q * 1.2, cell));
            }
            assert!(total > 10_000, "the clusters have neighbours: {total}");
        }
    }

    /// The near mask of a sparse grid and of a dense one is the brute-force mask bit for bit (a cell is marked
    /// when an occupied cell lies within k cells along each axis), and either mask changes no list: queries near
    /// the particles and far from them (outside the box too) get the lists the unmasked grid gives.
    #[test]
    fn sparse_near_mask_is_the_dense_one_and_changes_no_list() {
        let x = clustered(3000, 5);
        let (lo, hi) =
            x.iter().fold((Vec3A::splat(f32::MAX), Vec3A::splat(f32::MIN)), |(a, b), p| (a.min(*p), b.max(*p)));
        let queries: Vec<Vec3A> = clustered(2000, 13).into_iter().map(|q| q * 1.3).collect();
        for (cell, r) in [(0.05f32, 0.05f32), (0.05, 0.1), (0.1, 0.1)] {
            let plain = Grid::build_as(&x, None, lo, hi - lo, cell, true).expect("dense");
            let mut dense = plain.clone();
            let mut sparse = Grid::build_as(&x, None, lo, hi - lo, cell, false).expect("sparse");
            dense.compute_near_mask(r);
            sparse.compute_near_mask(r);
            let (dm, sm) = (dense.near.as_ref().expect("dense mask"), sparse.near.as_ref().expect("sparse mask"));
            assert_eq!(dm, sm, "cell {cell} radius {r}");
            let Cells::Dense(start) = &plain.cells else { panic!("dense") };
            let [nx, ny, nz] = plain.dims.map(|d| d as usize);
            let k = (r / cell).ceil() as usize;
            let occupied =
                |x: usize, y: usize, z: usize| start[x + nx * (y + ny * z) + 1] > start[x + nx * (y + ny * z)];
            let near = |c: usize| {
                let (x, y, z) = (c % nx, (c / nx) % ny, c / (nx * ny));
                let span = |v: usize, n: usize| v.saturating_sub(k)..=(v + k).min(n - 1);
                span(z, nz).any(|zz| span(y, ny).any(|yy| span(x, nx).any(|xx| occupied(xx, yy, zz))))
            };
            for c in 0..nx * ny * nz {
                assert_eq!(dm[c / 64] >> (c % 64) & 1 == 1, near(c), "cell {c} (cell {cell}, radius {r})");
            }
            let marked: u32 = dm.iter().map(|w| w.count_ones()).sum();
            let cells = dense.dims.iter().product::<i32>() as u32;
            assert!(marked > 0 && marked < cells, "the mask marks some cells and not all: {marked} of {cells}");
            let want = NeighborList::build(&queries, None, &plain, r, false);
            assert!(want.pairs() > 1000, "the queries have neighbours: {}", want.pairs());
            assert_eq!(NeighborList::build(&queries, None, &dense, r, false), want);
            assert_eq!(NeighborList::build(&queries, None, &sparse, r, false), want);
        }
        // A box with more cells than the mask's bits a particle allow gets no mask (and every query scans).
        let mut far = Grid::build_as(&x[..4], None, lo, hi - lo, 0.01, false).expect("sparse");
        far.compute_near_mask(0.01);
        assert!(far.near.is_none());
    }

    /// Two clusters at opposite corners of a 200 m domain with a 2 cm radius: a dense array would need about
    /// 10^12 cells (refused before); the grid keeps only the occupied cells, within a few bytes per particle, and
    /// finds exactly the neighbours a brute-force search finds.
    #[test]
    fn far_apart_clusters_cost_memory_by_particle() {
        let domain = Aabb { min: Vec3A::splat(-100.0), max: Vec3A::splat(100.0) };
        let x: Vec<Vec3A> = clustered(2000, 3)
            .into_iter()
            .enumerate()
            .map(|(i, p)| p * 0.05 + if i % 2 == 0 { Vec3A::splat(-99.0) } else { Vec3A::splat(99.0) })
            .collect();
        let r = 0.02;
        let g = Grid::build(&x, None, &domain, r).expect("a sparse grid");
        assert!(g.is_sparse());
        assert!(g.cell_bytes() < 64 * x.len(), "{} bytes of cells for {} particles", g.cell_bytes(), x.len());
        for (i, &p) in x.iter().enumerate().step_by(13) {
            let mut found: Vec<u32> =
                candidates(&g, p, r).into_iter().filter(|&j| x[j as usize].distance(p) < r).collect();
            found.sort_unstable();
            let brute: Vec<u32> = (0..x.len() as u32).filter(|&j| x[j as usize].distance(p) < r).collect();
            assert_eq!(found, brute, "particle {i}");
        }
    }

    fn domain() -> Aabb {
        Aabb { min: Vec3A::splat(-1.0), max: Vec3A::splat(1.0) }
    }

    /// The incline test's plate (a `boundary_plane` block, 120 x 120 x 2 at spacing 0.05): its extent times
    /// the inverse cell size and divided by the cell size round to different integers in f32, which once sized
    /// the cell array one layer short of the cell indices (an index panic in the build).
    #[test]
    fn cell_count_matches_cell_indices() {
        use crate::block::{Block, BoundaryPlane};
        let scene: crate::SceneConfig = toml::from_str(
            "domain_min_m = [-1.5, -0.5, -3.5]\ndomain_max_m = [5.5, 0.5, 3.5]\nspacing_m = 0.05\n\
             end_time_s = 1.0\noutput_every_s = 1.0\ntime_step = { policy = \"fixed\", dt_s = 0.001 }",
        )
        .expect("scene");
        let plane = BoundaryPlane {
            point_m: [2.0, 0.0, 0.125],
            normal: [0.0, 1.0, 0.0],
            size_m: 6.0,
            layers: 2,
            temperature_k: None,
        };
        let mut store = crate::ParticleStore::new();
        let (phase, defs) = plane.initialises();
        for d in &defs {
            store.phase_mut(phase).ensure(d).expect("column");
        }
        plane.generate(&scene, &mut store).expect("plate");
        let x = store.phase(phase).vec3("position").expect("x").to_vec();
        assert_eq!(x.len(), 28800);
        let g = Grid::build(&x, None, &scene.domain(), 0.1).expect("grid");
        let list = NeighborList::build(&x, None, &g, 0.1, true);
        assert_eq!(list.rows(), x.len());
        assert!((0..x.len()).all(|i| !list.of(i).is_empty()));
    }

    /// Every list build finds exactly the pairs within the radius, the query itself left out of its own set:
    /// the symmetric build, the plain one over the same set (a grid without ranks) and one over another set
    /// (brute force, row by row, as sets).
    #[test]
    fn every_build_finds_the_pairs_within_the_radius_and_not_itself() {
        let x = clustered(4000, 3);
        let q: Vec<Vec3A> = clustered(1500, 17);
        let r = 0.05;
        let g = Grid::build(&x, None, &domain(), r).expect("grid");
        let mut unranked = g.clone();
        unranked.forget_ranks();
        let brute = |queries: &[Vec3A], i: usize, own: bool| -> Vec<u32> {
            (0..x.len() as u32)
                .filter(|&j| x[j as usize].distance_squared(queries[i]) < r * r && !(own && j as usize == i))
                .collect()
        };
        let sorted = |l: &NeighborList, i: usize| {
            let mut v = l.of(i).to_vec();
            v.sort_unstable();
            v
        };
        let (sym, plain) =
            (NeighborList::build(&x, None, &g, r, true), NeighborList::build(&x, None, &unranked, r, true));
        let other = NeighborList::build(&q, None, &g, r, false);
        for i in 0..x.len() {
            assert_eq!(sorted(&sym, i), brute(&x, i, true), "symmetric, row {i}");
            assert_eq!(sorted(&plain, i), brute(&x, i, true), "plain over the same set, row {i}");
        }
        for i in 0..q.len() {
            assert_eq!(sorted(&other, i), brute(&q, i, false), "another set, row {i}");
        }
        assert!(sym.pairs() > 20_000 && other.pairs() > 5_000, "{} and {} pairs", sym.pairs(), other.pairs());
    }

    #[test]
    fn outside_the_domain_is_an_error_not_a_panic() {
        let x = vec![Vec3A::ZERO, Vec3A::new(0.0, 1.5, 0.0)];
        let e = Grid::build(&x, None, &domain(), 0.1).expect_err("outside");
        assert!(matches!(e, NeighborError::OutsideDomain { index: 1, .. }));
        // Skipped rows may be anywhere.
        assert!(Grid::build(&x, Some(&[false, true]), &domain(), 0.1).is_ok());
    }

    /// A dense grid's counting sort and ranks run in parallel over ranges of cells and rows, one per thread: on
    /// 1, 2, 3 and 5 threads (1 to 5 parts) its cell starts, rows in cell order and ranks are those of the serial
    /// counting sort written out here. The rows: a jittered 70^3 lattice in a scrambled order (consecutive rows
    /// land all over the grid), every 25th row left out.
    #[test]
    fn grids_do_not_depend_on_the_thread_count() {
        let side = 70usize;
        let n = side * side * side;
        let pts: Vec<Vec3A> = (0..n)
            .map(|i| {
                let k = (i * 7919) % n;
                let (a, b, c) = (k % side, (k / side) % side, k / (side * side));
                let f = (k as f32 * 0.618_034).fract() - 0.5;
                (Vec3A::new(a as f32, b as f32, c as f32) + 0.5 + 0.3 * f) * 0.01 - 0.35
            })
            .collect();
        let skip: Vec<bool> = (0..n).map(|i| i % 25 == 7).collect();
        let r = 0.02;
        let on = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
            pool.install(|| Grid::build(&pts, Some(&skip), &domain(), r).expect("grid"))
        };
        let one = on(1);
        let Cells::Dense(start) = &one.cells else { panic!("the lattice should give a dense grid") };
        let cells = start.len() - 1;
        assert!(cells > 4 << 16, "{cells} cells: too few for parallel parts");
        let cell_of: Vec<u32> =
            pts.iter().zip(&skip).map(|(p, &s)| if s { u32::MAX } else { one.cell_key(*p) as u32 }).collect();
        let (mut want_start, mut fill) = (vec![0u32; cells + 1], vec![0u32; cells]);
        for &c in cell_of.iter().filter(|&&c| c != u32::MAX) {
            want_start[c as usize + 1] += 1;
        }
        for c in 0..cells {
            want_start[c + 1] += want_start[c];
            fill[c] = want_start[c];
        }
        let mut want_sorted = vec![0u32; want_start[cells] as usize];
        for (i, &c) in cell_of.iter().enumerate().filter(|(_, c)| **c != u32::MAX) {
            want_sorted[fill[c as usize] as usize] = i as u32;
            fill[c as usize] += 1;
        }
        for threads in [1, 2, 3, 5] {
            let g = on(threads);
            let Cells::Dense(s) = &g.cells else { panic!("dense on {threads} threads") };
            assert!(*s == want_start, "cell starts on {threads} threads");
            assert!(g.sorted == want_sorted, "rows in cell order on {threads} threads");
            assert!(g.sorted.iter().enumerate().all(|(k, &i)| g.rank[i as usize] == k as u32), "ranks on {threads}");
            assert_eq!(g.rank.iter().filter(|&&k| k == u32::MAX).count(), n.div_ceil(25), "skipped rows");
        }
    }

    /// The symmetric build's found-by passes run in parallel over ranges of target rows, one per thread: with 1,
    /// 2, 3 and 5 threads (1 to 5 parts of 300k clustered rows) the lists are identical, every pair is in both rows, each
    /// row's found-by part is in row order, and a rebuild into the old storage gives the same lists.
    #[test]
    fn symmetric_lists_do_not_depend_on_the_thread_count() {
        // Rows interleave the clusters (i % 5), so every part's targets lie all over the set.
        let pts = clustered(300_000, 11);
        let r = 0.006;
        let g = Grid::build(&pts, None, &domain(), r).expect("grid");
        let on = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
            pool.install(|| (target_parts(pts.len()).len(), NeighborList::build(&pts, None, &g, r, true)))
        };
        let (parts, one) = on(1);
        assert_eq!(parts, 1);
        for threads in [2, 3, 5] {
            let (parts, l) = on(threads);
            assert_eq!(parts, threads);
            assert!(l == one, "lists on {threads} threads differ from 1 thread's");
        }
        assert!(one.pairs() > 5 * pts.len(), "{} pairs", one.pairs());
        for i in (0..pts.len()).step_by(97) {
            let row = one.of(i);
            for &j in row {
                assert!(one.of(j as usize).contains(&(i as u32)), "pair ({i}, {j}) in one row only");
            }
            // Found by others: the entries after the own forward ones, in row order.
            let found: Vec<u32> = row.iter().copied().filter(|&j| g.rank[j as usize] < g.rank[i]).collect();
            assert!(found.windows(2).all(|w| w[0] < w[1]), "row {i}'s finders out of row order: {found:?}");
        }
        let mut again = one.clone();
        let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().expect("pool");
        pool.install(|| again.rebuild(&pts, None, &g, r, true));
        assert!(again == one, "a rebuild in the old storage differs");
    }

    #[test]
    fn transpose_reverses_every_pair() {
        let l = NeighborList::from_rows(&[vec![1, 3], vec![], vec![1]]);
        let t = l.transpose(4);
        assert_eq!(t.of(0), &[] as &[u32]);
        assert_eq!(t.of(1), &[0, 2]);
        assert_eq!(t.of(2), &[] as &[u32]);
        assert_eq!(t.of(3), &[0]);
        assert_eq!(t.transpose(3), l);
        // Only the grid rows that are someone's neighbour, with the same queries in the same order.
        let (a, active) = l.transpose_active(4);
        assert_eq!(active, vec![1, 3]);
        assert_eq!(a.rows(), 2);
        assert_eq!(a.of(0), t.of(1));
        assert_eq!(a.of(1), t.of(3));
        // A grid set far larger than the pairs takes the sorting path: the same lists.
        assert_eq!(l.transpose_active(1000), (a, active));
    }

    #[test]
    fn an_empty_set_has_no_neighbours() {
        let g = Grid::build(&[], None, &domain(), 0.1).expect("grid");
        let l = NeighborList::build(&[Vec3A::ZERO], None, &g, 0.1, false);
        assert_eq!(l.of(0), &[] as &[u32]);
    }
}

/// First indices of the parts that split `n` targets (cells, rows) for a pass in which every part reads all of
/// `reads` sources and handles only its own targets: one part per thread, at most `most`, each with at least
/// 64k targets and 64k sources to read, so that a small grid is one serial pass.
fn scan_parts(n: usize, reads: usize, most: usize) -> Vec<usize> {
    let parts =
        rayon::current_num_threads().clamp(1, most).min(n.div_ceil(1 << 16)).min(reads.div_ceil(1 << 16)).max(1);
    (0..parts).map(|k| k * n / parts).collect()
}

/// Counting sort of rows by cell (`u32::MAX`: left out) over `cells` cells: the cell starts (`cells + 1`
/// entries) and the rows in cell order, rows in row order within a cell. The serial form (count, prefix sum,
/// scatter) in parallel over disjoint ranges of cells ([`scan_parts`], at most 16): each part counts, sums and
/// scatters only its own cells, reading every row's cell, and its rows land in its own slice of the output. The
/// same result on any number of threads.
fn counting_sort(cell_of: &[u32], cells: usize) -> (Vec<u32>, Vec<u32>) {
    let parts = scan_parts(cells, cell_of.len(), 16);
    let mut start = vec![0u32; cells + 1];
    // Per part: its cells' counts, then their exclusive prefix sum within the part; the part's total.
    let totals: Vec<u32> = split_parts(&mut start, &parts, cells)
        .into_par_iter()
        .map(|(lo, seg)| {
            for &c in cell_of {
                if let Some(s) = own(seg, lo, c) {
                    *s += 1;
                }
            }
            let mut total = 0u32;
            for s in seg.iter_mut() {
                let count = *s;
                *s = total;
                total += count;
            }
            total
        })
        .collect();
    // Each part's first row in the output: the rows of the parts before it.
    let bases: Vec<u32> = totals.iter().scan(0u32, |acc, &t| Some(std::mem::replace(acc, *acc + t))).collect();
    let all: u32 = totals.iter().sum();
    start[cells] = all;
    let mut sorted = vec![0u32; all as usize];
    let outs = split_at_lengths(&mut sorted, totals.iter().map(|&t| t as usize));
    split_parts(&mut start, &parts, cells)
        .into_iter()
        .zip(bases)
        .zip(outs)
        .collect::<Vec<_>>()
        .into_par_iter()
        .for_each(|(((lo, seg), base), out)| {
            // The part's starts within its slice fill the cells; each ends as the start of the next cell, so the
            // starts are the ends moved one cell on (no copy of the counts), then offset by the part's base.
            for (i, &c) in cell_of.iter().enumerate() {
                if let Some(f) = own(seg, lo, c) {
                    out[*f as usize] = i as u32;
                    *f += 1;
                }
            }
            if !seg.is_empty() {
                seg.copy_within(..seg.len() - 1, 1);
                seg[0] = 0;
            }
            seg.iter_mut().for_each(|s| *s += base);
        });
    (start, sorted)
}

/// First rows of the parts that split `n` target rows for the parallel passes of the symmetric build
/// ([`scan_parts`]): at most 8 (each part reads every half pair once, several times the rows).
fn target_parts(n: usize) -> Vec<usize> {
    scan_parts(n, n, 8)
}

/// The (first, end) targets of each part of [`scan_parts`] over `n` targets.
fn part_ranges(parts: &[usize], n: usize) -> impl Iterator<Item = (usize, usize)> + '_ {
    parts.iter().enumerate().map(move |(k, &lo)| (lo, parts.get(k + 1).copied().unwrap_or(n)))
}

/// `v` split into consecutive pieces of the given lengths (which must not exceed it in sum).
fn split_at_lengths<T>(v: &mut [T], lens: impl IntoIterator<Item = usize>) -> Vec<&mut [T]> {
    let mut rest = v;
    lens.into_iter()
        .map(|l| {
            let (a, b) = std::mem::take(&mut rest).split_at_mut(l);
            rest = b;
            a
        })
        .collect()
}

/// `v` cut into the parts of `parts` (first indices over `n` targets, see [`scan_parts`]), each with its first
/// target: the disjoint slices the parallel "every part reads all, writes its own" passes write into.
fn split_parts<'a, T>(v: &'a mut [T], parts: &[usize], n: usize) -> Vec<(usize, &'a mut [T])> {
    parts.iter().copied().zip(split_at_lengths(v, part_ranges(parts, n).map(|(lo, hi)| hi - lo))).collect()
}

/// Target `i`'s entry in the part `seg` whose first target is `lo`, if the part holds it.
#[inline]
fn own<T>(seg: &mut [T], lo: usize, i: u32) -> Option<&mut T> {
    (i as usize).checked_sub(lo).and_then(|o| seg.get_mut(o))
}

/// Calls `f(row, j)` for every half pair of [`gather_chunks`]' output, in row order.
fn for_each_half_pair(half: &[(Vec<u32>, Vec<u32>)], mut f: impl FnMut(usize, u32)) {
    let mut row = 0usize;
    for (counts, idx) in half {
        let mut at = 0usize;
        for &c in counts {
            for &j in &idx[at..at + c as usize] {
                f(row, j);
            }
            at += c as usize;
            row += 1;
        }
    }
}

/// Runs `per_query(i, p_i, out)` for every query in parallel chunks of 1024 (in row order within a chunk) and
/// returns per chunk the neighbour count of each query and the neighbours it pushed, in chunk order
/// (deterministic for any thread count). `expect` is the expected neighbours per query, for capacity.
fn gather_chunks(
    queries: &[Vec3A],
    expect: usize,
    per_query: impl Fn(usize, Vec3A, &mut Vec<u32>) + Sync,
) -> Vec<(Vec<u32>, Vec<u32>)> {
    const CHUNK: usize = 1024;
    queries
        .par_chunks(CHUNK)
        .enumerate()
        .map(|(c, chunk)| {
            let mut counts = Vec::with_capacity(chunk.len());
            let mut idx = Vec::with_capacity(chunk.len() * expect);
            for (k, &p) in chunk.iter().enumerate() {
                let before = idx.len();
                per_query(c * CHUNK + k, p, &mut idx);
                counts.push((idx.len() - before) as u32);
            }
            (counts, idx)
        })
        .collect()
}

/// Per-pair values of a neighbour list (kernel gradients, say), computed once in parallel and then read row by
/// row in the list's neighbour order: `row(i)[k]` belongs to the pair (i, `list.of(i)[k]`). Iterative solvers
/// that sweep the same pairs many times per step read these instead of re-evaluating the kernel.
#[derive(Debug, Clone, Default)]
pub struct PairData<T> {
    offs: Vec<usize>,
    data: Vec<T>,
}

impl<T: Copy + Default + Send + Sync> PairData<T> {
    /// `f(i, j)` for every pair of `list`.
    pub fn build(list: &NeighborList, f: impl Fn(usize, u32) -> T + Sync) -> Self {
        Self::build_rows(list, |i, row| {
            for (o, &j) in row.iter_mut().zip(list.of(i)) {
                *o = f(i, j);
            }
        })
        .0
    }

    /// `f(i, row)` fills row `i` (its pairs in `list.of(i)` order) and returns a per-row value, collected in
    /// row order: one pass over the pairs can yield both the pair data and a row sum (say, the density).
    pub fn build_rows<R: Send>(list: &NeighborList, f: impl Fn(usize, &mut [T]) -> R + Sync) -> (Self, Vec<R>) {
        let mut data = PairData { offs: Vec::new(), data: Vec::new() };
        let per_row = data.rebuild_rows(list, f);
        (data, per_row)
    }

    /// [`PairData::build_rows`] into this storage, reusing its allocation: for a stage that keeps its pair data
    /// between steps. `f` must write every value of its row (the storage holds the last step's values).
    ///
    /// Measured on the 2-core VM (lava block, 398k lava, 11.2M pairs): a fresh 16-byte-a-pair array took
    /// 150-240 ms to allocate and fill with zeros before the pass wrote it, more than the pass itself; reused,
    /// only the pass remains.
    pub fn rebuild_rows<R: Send>(&mut self, list: &NeighborList, f: impl Fn(usize, &mut [T]) -> R + Sync) -> Vec<R> {
        let n = list.rows();
        self.offs.clear();
        self.offs.reserve(n + 1);
        self.offs.push(0);
        for i in 0..n {
            let next = self.offs[i] + list.len[i] as usize;
            self.offs.push(next);
        }
        // Only growth is written here; every kept value is overwritten by `f`.
        self.data.resize(self.offs[n], T::default());
        let mut rows: Vec<&mut [T]> = Vec::with_capacity(n);
        let mut rest = self.data.as_mut_slice();
        for i in 0..n {
            let (row, tail) = rest.split_at_mut(list.len[i] as usize);
            rows.push(row);
            rest = tail;
        }
        rows.into_par_iter().enumerate().with_min_len(64).map(|(i, row)| f(i, row)).collect()
    }

    /// [`PairData::build`] into this storage, reusing its allocation.
    pub fn rebuild(&mut self, list: &NeighborList, f: impl Fn(usize, u32) -> T + Sync) {
        self.rebuild_rows(list, |i, row| {
            for (o, &j) in row.iter_mut().zip(list.of(i)) {
                *o = f(i, j);
            }
        });
    }

    /// The values of row `i`'s pairs.
    #[inline]
    pub fn row(&self, i: usize) -> &[T] {
        &self.data[self.offs[i]..self.offs[i + 1]]
    }

    /// Appends the rows of `other` after this data's rows (for lists grown with [`NeighborList::append`]).
    pub fn append(&mut self, other: &PairData<T>) {
        if self.offs.is_empty() {
            self.offs.push(0);
        }
        let base = self.data.len();
        self.offs.extend(other.offs.iter().skip(1).map(|&o| base + o));
        self.data.extend_from_slice(&other.data);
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
    /// The grids of phases that do not move (the boundary), built once and shared with the stages that search
    /// them on their own (the evolving mountain's heat conduction) instead of a copy each.
    static_grids: Vec<(crate::Phase, std::sync::Arc<Grid>)>,
}

impl Neighbors {
    pub fn new(radius_m: f32) -> Self {
        Neighbors { radius_m, lists: Vec::new(), static_grids: Vec::new() }
    }

    /// The grid of a phase that does not move, at the search radius, when the neighbour search built one.
    pub fn static_grid(&self, phase: crate::Phase) -> Option<&Grid> {
        self.static_grids.iter().find(|(p, _)| *p == phase).map(|(_, g)| g.as_ref())
    }

    /// [`Neighbors::static_grid`], shared: for another neighbour search that needs the same grid.
    pub fn shared_static_grid(&self, phase: crate::Phase) -> Option<std::sync::Arc<Grid>> {
        self.static_grids.iter().find(|(p, _)| *p == phase).map(|(_, g)| g.clone())
    }

    /// Publishes (or replaces) the grid of a phase that does not move.
    pub fn set_static_grid(&mut self, phase: crate::Phase, grid: std::sync::Arc<Grid>) {
        self.static_grids.retain(|(p, _)| *p != phase);
        self.static_grids.push((phase, grid));
    }

    /// Takes the lists of (query, grid) out (to rebuild them in their own storage), leaving none.
    pub fn take(&mut self, query: crate::Phase, grid: crate::Phase) -> Option<NeighborList> {
        let at = self.lists.iter().position(|(k, _)| *k == (query, grid))?;
        Some(self.lists.swap_remove(at).1)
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
