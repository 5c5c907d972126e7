//! Marching cubes over the SPH volume field of a particle set, with the paper's eq 12 temperature carried in the
//! same loop (section 5.1). Used by the `surface_extraction` stage and its benchmarks.
//!
//! The field at a grid vertex v is the unsmoothed SPH volume fraction f(v) = sum_j V_j W(|v - x_j|), with
//! V_j = (2 r)^3 (the volume of a particle of radius r in the lattice it was sampled on) and Monaghan's cubic
//! spline of compact support 2 l r (l, the smoothing length in radii: splashsurf's convention). The surface is
//! f = iso_threshold. In the same loop every vertex gets eq 12, T_v = sum_j T_j W_vj / sum_j W_vj, and the same
//! average of the particles' solid flag (so fluid and solid lava surfaces are told apart). The weights are
//! those of the field, V_j W_vj: eq 12 weighted by each particle's volume. On a uniform lattice (equal V_j) it
//! is the paper's eq 12 exactly; where the volumes differ (surface particles, which have fewer neighbours and
//! so count for a larger volume, splashsurf's convention) it is the temperature of the material around the
//! vertex, the same average that places the surface there, so a vertex's temperature comes from the particles
//! that make its surface, in proportion to how much of it they make.
//!
//! Sparse and parallel: the grid is cut into blocks of 32^3 cells; a block is evaluated only when a particle's
//! support reaches it, densely (no hashing), one block per rayon task. Each particle adds its kernel to the
//! rows of its support sphere in 4-lane SIMD chunks (glam `Vec4`) over the support's x range, a trip count
//! that is the same for every row of the particle; carrying the temperature costs about 5 % more (measured).
//! Block faces are shared by construction: both neighbours sum the same particles in the same (index) order,
//! so a shared vertex gets bitwise the same value and the mesh has no cracks; vertices on block faces are
//! merged by their global edge key, interior ones are numbered directly.
//!
//! Each block sums in two passes: first every particle's contributions within 0.7 of its support radius, then
//! the rest. Weights are never negative, so a block whose every vertex passes the threshold after the first
//! pass lies inside the fluid and is done (no surface) without the second, which is two thirds of the work: at
//! 1.35M particles of `wave_block` the reconstruction took 9.1 s instead of 12.1 s, with the same triangles.
//! The split is a test on each sample's own distance, so a shared vertex still gets the same sum from both
//! blocks.
//!
//! The case table is derived, not typed in: for each of the 256 corner configurations the crossing edges of
//! every cube face are joined into oriented segments (on an ambiguous face the inside corners are kept apart;
//! the rule depends on the face alone, so the two cubes that share a face agree), the segments chain into
//! closed loops and each loop is fanned into triangles. Every mesh edge then has exactly two triangles: the
//! surface is closed and manifold (away from the grid's bounds, which the field never reaches), and every
//! triangle faces out of the fluid.

use std::sync::OnceLock;

use glam::{Vec3, Vec3A, Vec4};
use rayon::prelude::*;
use volcano_core::Mesh;
use volcano_core::kernel::{CubicSpline, Kernel};
use volcano_core::neighbors::Grid;
use volcano_core::scene::Aabb;

/// Cells per block edge (32: a particle's support, 16 cells wide at the default settings, seldom straddles
/// blocks, and a block's sums stay in the L2 cache).
const B: usize = 32;
/// Vertices per block edge.
const BV: usize = B + 1;
/// Stride of a block row in the sample arrays: BV padded to a multiple of 4, so a row is processed in whole
/// 4-lane chunks (the padding samples get kernel weights too, which are never read).
const RS: usize = 36;
/// Stride of a block layer (z).
const LS: usize = RS * BV;

/// Index of block-local vertex (x, y, z) in the sample arrays.
#[inline(always)]
fn vidx(x: usize, y: usize, z: usize) -> usize {
    z * LS + y * RS + x
}

/// Surface reconstruction settings (splashsurf's parameters and defaults).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SurfaceParams {
    /// Particle radius r, m (half the sampling spacing).
    pub particle_radius_m: f32,
    /// Smoothing length in radii; the kernel's compact support is twice it.
    pub smoothing_length_radii: f32,
    /// Marching-cubes cell edge in radii.
    pub cube_size_radii: f32,
    /// Iso value of the volume fraction.
    pub iso_threshold: f32,
}

impl SurfaceParams {
    /// splashsurf's recommended settings: l = 2 r, cube 0.5 r, threshold 0.6.
    pub fn with_radius(particle_radius_m: f32) -> Self {
        SurfaceParams { particle_radius_m, smoothing_length_radii: 2.0, cube_size_radii: 0.5, iso_threshold: 0.6 }
    }

    /// What is wrong with the settings: (key, value, message) per problem.
    pub fn problems(&self) -> Vec<(&'static str, String, &'static str)> {
        let mut p = Vec::new();
        let r = self.particle_radius_m;
        if !(r.is_finite() && r > 0.0) {
            p.push(("particle_radius_m", r.to_string(), "must be > 0 m"));
        }
        let l = self.smoothing_length_radii;
        if !(l.is_finite() && l >= 0.5) {
            p.push(("smoothing_length_radii", l.to_string(), "must be >= 0.5 radii"));
        }
        let c = self.cube_size_radii;
        if !(c.is_finite() && c >= 0.05 && c <= 2.0 * l) {
            p.push((
                "cube_size_radii",
                c.to_string(),
                "must be between 0.05 radii and the kernel support (2 x smoothing_length_radii)",
            ));
        }
        let t = self.iso_threshold;
        if !(t.is_finite() && t > 0.0 && t < 1.0) {
            p.push(("iso_threshold", t.to_string(), "must be in (0, 1)"));
        }
        p
    }

    pub fn support_m(&self) -> f32 {
        2.0 * self.smoothing_length_radii * self.particle_radius_m
    }

    pub fn cube_m(&self) -> f32 {
        self.cube_size_radii * self.particle_radius_m
    }
}

/// The particles to mesh, with their optional temperature and solid flags (one per particle).
#[derive(Clone, Copy, Debug)]
pub struct SurfaceInput<'a> {
    pub positions: &'a [Vec3A],
    pub temperature_k: Option<&'a [f32]>,
    pub solid: Option<&'a [bool]>,
}

/// Cube edge e = 4 axis + k runs along `axis` from its base corner; k packs the other two coordinates (the lower
/// axis in bit 0).
fn edge(e: usize) -> (usize, [usize; 3]) {
    let axis = e / 4;
    let k = e % 4;
    let (u, v) = other_axes(axis);
    let mut base = [0; 3];
    base[u] = k & 1;
    base[v] = (k >> 1) & 1;
    (axis, base)
}

/// The two axes other than `axis`, ascending.
fn other_axes(axis: usize) -> (usize, usize) {
    match axis {
        0 => (1, 2),
        1 => (0, 2),
        _ => (0, 1),
    }
}

fn corner_index(c: [usize; 3]) -> usize {
    c[0] | (c[1] << 1) | (c[2] << 2)
}

fn edge_index(axis: usize, base: [usize; 3]) -> usize {
    let (u, v) = other_axes(axis);
    axis * 4 + base[u] + 2 * base[v]
}

fn to_vec(c: [usize; 3]) -> Vec3 {
    Vec3::new(c[0] as f32, c[1] as f32, c[2] as f32)
}

fn edge_mid(e: usize) -> Vec3 {
    let (axis, base) = edge(e);
    let mut p = to_vec(base);
    p[axis] += 0.5;
    p
}

/// The triangles (as cube-edge triples) of one corner configuration; bit c of `case` set = corner c inside.
fn triangulate_case(case: usize) -> Vec<[u8; 3]> {
    let inside = |c: usize| case >> c & 1 == 1;
    // next[e] = the crossing edge that follows e along its loop.
    let mut next = [usize::MAX; 12];
    for axis in 0..3 {
        let (u, v) = other_axes(axis);
        for side in 0..2 {
            let mut n = Vec3::ZERO;
            n[axis] = if side == 0 { -1.0 } else { 1.0 };
            // The face's corners in cyclic order, and the edge from each to the next.
            let cyc = [(0, 0), (1, 0), (1, 1), (0, 1)].map(|(a, b)| {
                let mut c = [0; 3];
                c[axis] = side;
                c[u] = a;
                c[v] = b;
                c
            });
            let face_edge = |i: usize| {
                let (p, q) = (cyc[i], cyc[(i + 1) % 4]);
                let ax = (0..3).find(|&d| p[d] != q[d]).unwrap_or(0);
                let mut base = p;
                base[ax] = p[ax].min(q[ax]);
                edge_index(ax, base)
            };
            let ins: Vec<bool> = cyc.iter().map(|&c| inside(corner_index(c))).collect();
            let crossings: Vec<usize> = (0..4).filter(|&i| ins[i] != ins[(i + 1) % 4]).collect();
            let mut segments: Vec<(usize, usize, [usize; 3])> = Vec::new();
            match crossings.len() {
                2 => {
                    let c = cyc[(0..4).find(|&i| ins[i]).unwrap_or(0)];
                    segments.push((face_edge(crossings[0]), face_edge(crossings[1]), c));
                }
                4 => {
                    // Ambiguous face: cut every inside corner off on its own.
                    for i in (0..4).filter(|&i| ins[i]) {
                        segments.push((face_edge((i + 3) % 4), face_edge(i), cyc[i]));
                    }
                }
                _ => {}
            }
            for (a, b, c) in segments {
                // Orient so that (q - p) x n points towards the inside corner.
                let (p, q) = (edge_mid(a), edge_mid(b));
                let (from, to) = if (q - p).cross(n).dot(to_vec(c) - p) > 0.0 { (a, b) } else { (b, a) };
                next[from] = to;
            }
        }
    }
    let mut tris = Vec::new();
    let mut seen = [false; 12];
    for start in 0..12 {
        if next[start] == usize::MAX || seen[start] {
            continue;
        }
        let mut lp = Vec::new();
        let mut e = start;
        while !seen[e] {
            seen[e] = true;
            lp.push(e);
            e = next[e];
        }
        tris.extend(triangulate_loop(&lp));
    }
    tris
}

/// The cube faces an edge lies on, one bit per face (bit 2 axis + side).
fn edge_faces(e: usize) -> u8 {
    let (axis, base) = edge(e);
    let (u, v) = other_axes(axis);
    1 << (2 * u + base[u]) | 1 << (2 * v + base[v])
}

/// A loop of crossing edges as a fan of triangles, none of which lies in a cube face (all three of its edges on
/// one face). A loop that crosses an ambiguous face twice has four of its vertices on that face; the fan from
/// its first vertex could join three of them, and the cube on the other side of the face, which crosses it the
/// same way, then made the same triangle facing the other way: two triangles back to back in the face, four
/// triangles on each of their edges (18 of the default run's 61 frames had them). The fan is taken from the
/// first vertex whose fan keeps out of the faces (the first vertex itself where the plain fan did, so those
/// cases keep their triangles); every loop of the 256 cases has one (the table test checks no triangle lies in
/// a face).
fn triangulate_loop(lp: &[usize]) -> Vec<[u8; 3]> {
    let in_face = |a: usize, b: usize, c: usize| edge_faces(a) & edge_faces(b) & edge_faces(c) != 0;
    let n = lp.len();
    let apex = (0..n)
        .find(|&r| (1..n.saturating_sub(1)).all(|i| !in_face(lp[r], lp[(r + i) % n], lp[(r + i + 1) % n])))
        .unwrap_or(0);
    let v = |i: usize| lp[(apex + i) % n] as u8;
    (1..n.saturating_sub(1)).map(|i| [v(0), v(i), v(i + 1)]).collect()
}

/// The 256 cases, derived once.
pub fn case_table() -> &'static [Vec<[u8; 3]>] {
    static TABLE: OnceLock<Vec<Vec<[u8; 3]>>> = OnceLock::new();
    TABLE.get_or_init(|| (0..256).map(triangulate_case).collect())
}

/// One block's mesh before merging. Vertex keys are global edge ids; `boundary` marks vertices on a block face
/// (the only ones another block can also create).
#[derive(Default)]
struct BlockMesh {
    keys: Vec<u64>,
    boundary: Vec<bool>,
    positions: Vec<Vec3>,
    temperature_k: Vec<f32>,
    solid: Vec<f32>,
    triangles: Vec<[u32; 3]>,
}

/// Reusable per-thread buffers of one block.
struct Scratch {
    w: Vec<f32>,
    wt: Vec<f32>,
    ws: Vec<f32>,
    inside: Vec<u8>,
    edge_vertex: Vec<u32>,
}

impl Scratch {
    fn new() -> Self {
        let n = LS * BV;
        Scratch {
            w: vec![0.0; n],
            wt: vec![0.0; n],
            ws: vec![0.0; n],
            inside: vec![0; n],
            edge_vertex: vec![u32::MAX; 3 * n],
        }
    }
}

/// floor(x) as an integer without a libm call (the baseline x86-64 target has no rounding instruction).
#[inline(always)]
fn floor_i(x: f32) -> i32 {
    let i = x as i32;
    i - i32::from(x < i as f32)
}

#[inline(always)]
fn ceil_i(x: f32) -> i32 {
    -floor_i(-x)
}

/// One particle's weights and the block's sums they go into.
struct Accumulators<'a> {
    w: &'a mut [f32],
    wt: &'a mut [f32],
    ws: &'a mut [f32],
    t: f32,
    s: f32,
    vf: f32,
}

/// The share of the support radius inside which a particle's contributions are summed first (the inner
/// pass): in a filled lattice they make at least 80 % of the field everywhere (65 % at 0.6, 32 % at 0.5), so
/// inside the fluid they alone pass the iso threshold and a block inside the fluid is told without its outer
/// pass.
const INNER: f32 = 0.7;

/// The part of each particle's support a pass adds: the samples nearer than [`INNER`] times the support, or
/// the others. Each sample's contribution goes into exactly one pass (the same test, `q < INNER`, on the same
/// `q`), so a vertex's sum is the same on both sides of a block face.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Part {
    Inner,
    Outer,
}

/// Adds one particle (at `g`, block-local cell units) to the vertices of its support, the `part` of them:
/// row by row, the x range inside the sphere is solved for and widened to whole 4-sample chunks of the padded
/// row, so the loop has no scalar tail; samples outside the part get weight 0. The inner part's rows and
/// chunks are those of the inner sphere widened by a hundredth of a cell (the lane test decides); the outer
/// part skips the chunks that lie a hundredth of a cell inside a row's inner chord (all their lanes are
/// inner, so they would add exact zeros).
#[inline(always)]
fn splat<const T: bool, const S: bool>(g: Vec3A, h: f32, len: [usize; 3], a: Accumulators<'_>, part: Part) {
    const MARGIN: f32 = 0.01;
    let h2 = h * h;
    let inv_h = 1.0 / h;
    let h_in = INNER * h;
    let reach = if part == Part::Inner { h_in + MARGIN } else { h };
    let z0 = ceil_i(g.z - reach).max(0);
    let z1 = floor_i(g.z + reach).min(len[2] as i32 - 1);
    let Accumulators { w, wt, ws, t, s, vf } = a;
    let lanes = Vec4::new(0.0, 1.0, 2.0, 3.0);
    let q_in = Vec4::splat(INNER);
    // The x range of the whole part within the block, in whole 4-sample chunks: the same for every row, a
    // trip count the branch predictor learns (samples outside a row's chord get weight 0).
    let x0 = ceil_i(g.x - reach).max(0);
    let x1 = floor_i(g.x + reach).min(len[0] as i32 - 1);
    if x1 < x0 {
        return;
    }
    let (c0, c1) = ((x0 as usize) & !3, ((x1 as usize) + 4) & !3);
    for z in z0..=z1 {
        let dz = z as f32 - g.z;
        // The disc of the part in this layer.
        let half_z = (reach * reach - dz * dz).max(0.0).sqrt();
        let y0 = ceil_i(g.y - half_z).max(0);
        let y1 = floor_i(g.y + half_z).min(len[1] as i32 - 1);
        for y in y0..=y1 {
            let dy = y as f32 - g.y;
            let r2yz = dy * dy + dz * dz;
            let left = h2 - r2yz;
            if left <= 0.0 {
                continue;
            }
            // The outer part skips the chunks within this row's inner chord (shrunk by the margin).
            let (skip_a, skip_b) = match part {
                Part::Outer if r2yz < h_in * h_in => {
                    let half = (h_in * h_in - r2yz).sqrt() - MARGIN;
                    (g.x - half, g.x + half)
                }
                _ => (f32::MAX, f32::MIN),
            };
            let row = z as usize * LS + y as usize * RS;
            // Monaghan's cubic spline without its constant (applied in the threshold), branch-free:
            // 2 (1 - q)^3 - 8 (1/2 - q)^3 with both powers clamped at 0.
            let r2 = Vec4::splat(r2yz * inv_h * inv_h);
            let kernel = |c: usize| {
                let dx = (Vec4::splat(c as f32 - g.x) + lanes) * inv_h;
                let q = (dx * dx + r2).sqrt();
                let a = (Vec4::ONE - q).max(Vec4::ZERO);
                let b = (Vec4::splat(0.5) - q).max(Vec4::ZERO);
                let k = vf * (2.0 * a * a * a - 8.0 * b * b * b);
                let inner = q.cmplt(q_in);
                match part {
                    Part::Inner => Vec4::select(inner, k, Vec4::ZERO),
                    Part::Outer => Vec4::select(inner, Vec4::ZERO, k),
                }
            };
            let add = |arr: &mut [f32], i: usize, k: Vec4| {
                (Vec4::from_slice(&arr[i..i + 4]) + k).write_to_slice(&mut arr[i..i + 4]);
            };
            for c in (c0..c1).step_by(4) {
                if c as f32 >= skip_a && (c + 3) as f32 <= skip_b {
                    continue;
                }
                let k = kernel(c);
                let i = row + c;
                add(w, i, k);
                if T {
                    add(wt, i, k * t);
                }
                if S {
                    add(ws, i, k * s);
                }
            }
        }
    }
}

/// The grid: origin (m), cell size (m), vertex counts per axis and blocks per axis.
#[derive(Clone, Copy)]
struct McGrid {
    origin: Vec3A,
    cube: f32,
    /// Vertices per axis.
    n: [usize; 3],
    /// Blocks per axis.
    nb: [usize; 3],
}

/// Reconstructs the surface of `input` (positions, normals, temperature, solid fraction and triangles; colours
/// are left to the caller). An empty input gives an empty mesh.
pub fn reconstruct(input: &SurfaceInput<'_>, params: &SurfaceParams) -> Result<Mesh, ExtentError> {
    let x = input.positions;
    if x.is_empty() {
        return Ok(Mesh::default());
    }
    let h = params.support_m();
    let cube = params.cube_m();
    let (lo, hi) = x
        .par_iter()
        .fold(|| (Vec3A::splat(f32::INFINITY), Vec3A::splat(f32::NEG_INFINITY)), |(a, b), p| (a.min(*p), b.max(*p)))
        .reduce(
            || (Vec3A::splat(f32::INFINITY), Vec3A::splat(f32::NEG_INFINITY)),
            |(a, b), (c, d)| (a.min(c), b.max(d)),
        );
    // One spare cell beyond the support on each side, so the outermost vertices are outside (f = 0).
    let i0 = ((lo - Vec3A::splat(h)) / cube).floor() - Vec3A::ONE;
    let i1 = ((hi + Vec3A::splat(h)) / cube).ceil() + Vec3A::ONE;
    let origin = i0 * cube;
    // Block ids are 32 bits and cell indices f32-exact: particles 1e30 m apart (a bad file) are an error.
    let span = (i1 - i0).to_array();
    let blocks: f64 = span.iter().map(|&c| (f64::from(c) / B as f64).ceil().max(1.0)).product();
    if !span.iter().all(|c| c.is_finite() && *c <= MAX_CELLS_PER_AXIS) || blocks > f64::from(u32::MAX) {
        return Err(ExtentError { lo: lo.to_array(), hi: hi.to_array(), cube_m: cube });
    }
    let cells = span.map(|c| c.max(1.0) as usize);
    let grid = McGrid { origin, cube, n: cells.map(|c| c + 1), nb: cells.map(|c| c.div_ceil(B)) };

    // (block, particle) pairs for every block a particle's support reaches, sorted by block then particle.
    let h_cells = h / cube;
    let pairs = {
        let mut pairs: Vec<u64> = x
            .par_iter()
            .enumerate()
            .flat_map_iter(|(j, p)| {
                let g = (*p - origin) / cube;
                let lo = (g - Vec3A::splat(h_cells)).ceil().max(Vec3A::ZERO).to_array().map(|v| v as usize);
                let hi = (g + Vec3A::splat(h_cells)).floor().to_array().map(|v| v as usize);
                let b_lo = lo.map(|v| v.saturating_sub(1) / B);
                let b_hi: [usize; 3] = std::array::from_fn(|d| (hi[d] / B).min(grid.nb[d] - 1));
                let nb = grid.nb;
                (b_lo[2]..=b_hi[2]).flat_map(move |bz| {
                    (b_lo[1]..=b_hi[1]).flat_map(move |by| {
                        (b_lo[0]..=b_hi[0]).map(move |bx| ((((bz * nb[1] + by) * nb[0] + bx) as u64) << 32) | j as u64)
                    })
                })
            })
            .collect();
        pairs.par_sort_unstable();
        pairs
    };
    // Runs of equal block ids.
    let mut runs: Vec<(usize, usize)> = Vec::new();
    let mut s = 0;
    for k in 1..=pairs.len() {
        if k == pairs.len() || pairs[k] >> 32 != pairs[s] >> 32 {
            runs.push((s, k));
            s = k;
        }
    }
    let norm = {
        let v = (2.0 * params.particle_radius_m).powi(3);
        v * 8.0 / (std::f32::consts::PI * h * h * h)
    };
    let threshold = params.iso_threshold / norm;
    let volume_factor = relative_volumes(x, lo, hi, h, norm);
    let table = case_table();
    let blocks: Vec<BlockMesh> = runs
        .par_iter()
        .map_init(Scratch::new, |scratch, &(a, b)| {
            let block = (pairs[a] >> 32) as usize;
            block_mesh(input, &volume_factor, &grid, h_cells, threshold, block, &pairs[a..b], scratch, table)
        })
        .collect();
    Ok(merge(blocks))
}

/// The most marching-cubes cells along an axis (2^22: cell indices stay exact in f32).
const MAX_CELLS_PER_AXIS: f32 = 4_194_304.0;

/// Particles spread too far for one marching-cubes grid.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error(
    "the particles span {lo:?} .. {hi:?} m: too far apart for a surface with {cube_m} m cubes (at most 4194304 a side); a particle far away (a bad coordinate?) or a cube too small"
)]
pub struct ExtentError {
    pub lo: [f32; 3],
    pub hi: [f32; 3],
    pub cube_m: f32,
}

/// Each particle's volume relative to (2 r)^3: rho_0 / rho_j with rho_j the SPH density of the particles
/// with the same kernel (splashsurf's convention: a particle at the surface, with fewer neighbours, counts for a
/// larger volume, so the iso surface sits where the particles' volume ends).
fn relative_volumes(x: &[Vec3A], lo: Vec3A, hi: Vec3A, h: f32, norm: f32) -> Vec<f32> {
    let domain = Aabb { min: lo - Vec3A::splat(h), max: hi + Vec3A::splat(h) };
    let Ok(grid) = Grid::build(x, None, &domain, h) else {
        return vec![1.0; x.len()];
    };
    let kernel = CubicSpline::new(h);
    let v = norm / kernel.w0();
    x.par_iter()
        .map(|p| {
            let mut sum = 0.0f32;
            grid.for_each_candidate(*p, h, |_, q| sum += kernel.w(p.distance(q)));
            1.0 / (v * sum).max(1e-6)
        })
        .collect()
}

/// Evaluates one block's field and marches its cells.
#[allow(clippy::too_many_arguments)]
fn block_mesh(
    input: &SurfaceInput<'_>,
    volume_factor: &[f32],
    grid: &McGrid,
    h_cells: f32,
    threshold: f32,
    block: usize,
    members: &[u64],
    scratch: &mut Scratch,
    table: &[Vec<[u8; 3]>],
) -> BlockMesh {
    let bx = block % grid.nb[0];
    let by = (block / grid.nb[0]) % grid.nb[1];
    let bz = block / (grid.nb[0] * grid.nb[1]);
    let base = [bx * B, by * B, bz * B];
    // Vertices of this block per axis (the last block may be cut by the grid).
    let len: [usize; 3] = std::array::from_fn(|d| (grid.n[d] - base[d]).min(BV));
    let Scratch { w, wt, ws, .. } = scratch;
    w.fill(0.0);
    let with_t = input.temperature_k.is_some();
    let with_s = input.solid.is_some();
    if with_t {
        wt.fill(0.0);
    }
    if with_s {
        ws.fill(0.0);
    }
    let base_f = Vec3A::new(base[0] as f32, base[1] as f32, base[2] as f32);
    let pass = |part: Part, w: &mut [f32], wt: &mut [f32], ws: &mut [f32]| {
        for j in members.iter().map(|p| (*p & 0xffff_ffff) as usize) {
            // The particle in block-local cell units.
            let g = (input.positions[j] - grid.origin) / grid.cube - base_f;
            let vf = volume_factor[j];
            let t = input.temperature_k.map_or(0.0, |t| t[j]);
            let s = input.solid.map_or(0.0, |s| if s[j] { 1.0 } else { 0.0 });
            let acc = Accumulators { w, wt, ws, t, s, vf };
            match (with_t, with_s) {
                (true, true) => splat::<true, true>(g, h_cells, len, acc, part),
                (true, false) => splat::<true, false>(g, h_cells, len, acc, part),
                (false, true) => splat::<false, true>(g, h_cells, len, acc, part),
                (false, false) => splat::<false, false>(g, h_cells, len, acc, part),
            }
        }
    };
    pass(Part::Inner, w, wt, ws);
    // The outer contributions only add (every weight is >= 0): a block whose every vertex already passes the
    // threshold lies inside the fluid and has no surface.
    let all_inside =
        (0..len[2]).all(|z| (0..len[1]).all(|y| w[vidx(0, y, z)..vidx(len[0], y, z)].iter().all(|&v| v >= threshold)));
    if all_inside {
        return BlockMesh::default();
    }
    pass(Part::Outer, w, wt, ws);

    // Inside flags per vertex; a block with all vertices on one side has no surface.
    let inside = &mut scratch.inside;
    let mut n_inside = 0usize;
    let mut n_all = 0usize;
    for z in 0..len[2] {
        for y in 0..len[1] {
            let row = vidx(0, y, z);
            for x in 0..len[0] {
                let v = u8::from(w[row + x] >= threshold);
                inside[row + x] = v;
                n_inside += usize::from(v);
            }
            n_all += len[0];
        }
    }
    if n_inside == 0 || n_inside == n_all {
        return BlockMesh::default();
    }

    let Scratch { w, wt, ws, edge_vertex, inside, .. } = scratch;
    let mut out = BlockMesh::default();
    edge_vertex.fill(u32::MAX);
    let cells: [usize; 3] = std::array::from_fn(|d| len[d].saturating_sub(1).min(B));
    let idx = vidx;
    for z in 0..cells[2] {
        for y in 0..cells[1] {
            for xc in 0..cells[0] {
                let i0 = idx(xc, y, z);
                let case = usize::from(inside[i0])
                    | usize::from(inside[i0 + 1]) << 1
                    | usize::from(inside[i0 + RS]) << 2
                    | usize::from(inside[i0 + RS + 1]) << 3
                    | usize::from(inside[i0 + LS]) << 4
                    | usize::from(inside[i0 + LS + 1]) << 5
                    | usize::from(inside[i0 + LS + RS]) << 6
                    | usize::from(inside[i0 + LS + RS + 1]) << 7;
                if case == 0 || case == 255 {
                    continue;
                }
                for tri in &table[case] {
                    let mut v = [0u32; 3];
                    for (slot, &e) in v.iter_mut().zip(tri) {
                        let (axis, eb) = edge(e as usize);
                        let (vx, vy, vz) = (xc + eb[0], y + eb[1], z + eb[2]);
                        let key_local = 3 * idx(vx, vy, vz) + axis;
                        if edge_vertex[key_local] == u32::MAX {
                            edge_vertex[key_local] = out.positions.len() as u32;
                            let a = idx(vx, vy, vz);
                            let mut q = [vx, vy, vz];
                            q[axis] += 1;
                            let b = idx(q[0], q[1], q[2]);
                            let (fa, fb) = (w[a], w[b]);
                            let f = ((threshold - fa) / (fb - fa)).clamp(0.0, 1.0);
                            let mut p = Vec3::new(vx as f32, vy as f32, vz as f32);
                            p[axis] += f;
                            out.positions.push(Vec3::from(grid.origin) + (p + Vec3::from(base_f)) * grid.cube);
                            // Eq 12 at both ends (an end without particles takes the other's value), then linear.
                            let avg = |num: &[f32]| {
                                let ta = if fa > 0.0 { num[a] / fa } else { num[b] / fb };
                                let tb = if fb > 0.0 { num[b] / fb } else { ta };
                                ta + f * (tb - ta)
                            };
                            if with_t {
                                out.temperature_k.push(avg(wt));
                            }
                            if with_s {
                                out.solid.push(avg(ws));
                            }
                            let gv = [base[0] + vx, base[1] + vy, base[2] + vz];
                            let global = (gv[2] * grid.n[1] + gv[1]) * grid.n[0] + gv[0];
                            out.keys.push(3 * global as u64 + axis as u64);
                            let local = [vx, vy, vz];
                            out.boundary.push((0..3).any(|d| d != axis && (local[d] == 0 || local[d] == B)));
                        }
                        *slot = edge_vertex[key_local];
                    }
                    out.triangles.push(v);
                }
            }
        }
    }
    out
}

/// Concatenates the blocks, merges vertices on block faces by key, and computes area-weighted normals.
fn merge(blocks: Vec<BlockMesh>) -> Mesh {
    let mut vstart = Vec::with_capacity(blocks.len() + 1);
    let mut tstart = Vec::with_capacity(blocks.len() + 1);
    let (mut nv, mut nt) = (0usize, 0usize);
    for b in &blocks {
        vstart.push(nv);
        tstart.push(nt);
        nv += b.positions.len();
        nt += b.triangles.len();
    }
    // canonical[v]: the first provisional vertex with v's key (itself for interior vertices).
    let mut canonical: Vec<u32> = (0..nv as u32).collect();
    let mut shared: Vec<(u64, u32)> = blocks
        .iter()
        .zip(&vstart)
        .flat_map(|(b, &s)| {
            b.keys
                .iter()
                .zip(&b.boundary)
                .enumerate()
                .filter(|(_, (_, on))| **on)
                .map(move |(i, (k, _))| (*k, (s + i) as u32))
        })
        .collect();
    shared.par_sort_unstable();
    for run in shared.chunk_by(|a, b| a.0 == b.0) {
        for &(_, v) in &run[1..] {
            canonical[v as usize] = run[0].1;
        }
    }
    let mut new_index = vec![u32::MAX; nv];
    let mut count = 0u32;
    for v in 0..nv {
        if canonical[v] as usize == v {
            new_index[v] = count;
            count += 1;
        }
    }
    let with_t = blocks.iter().any(|b| !b.temperature_k.is_empty());
    let with_s = blocks.iter().any(|b| !b.solid.is_empty());
    let mut mesh = Mesh {
        positions: Vec::with_capacity(count as usize),
        temperature_k: Vec::with_capacity(if with_t { count as usize } else { 0 }),
        solid_fraction: Vec::with_capacity(if with_s { count as usize } else { 0 }),
        triangles: Vec::with_capacity(nt),
        ..Default::default()
    };
    // Block by block, each freed once it is copied: the blocks and the mesh are never both whole in memory
    // (the same vertex and triangle order as copying all vertices first: both follow the blocks' order).
    for (b, &s) in blocks.into_iter().zip(&vstart) {
        for i in 0..b.positions.len() {
            if canonical[s + i] as usize == s + i {
                mesh.positions.push(b.positions[i]);
                if with_t {
                    mesh.temperature_k.push(b.temperature_k[i]);
                }
                if with_s {
                    mesh.solid_fraction.push(b.solid[i]);
                }
            }
        }
        for t in &b.triangles {
            let m = t.map(|v| new_index[canonical[s + v as usize] as usize]);
            if m[0] != m[1] && m[1] != m[2] && m[0] != m[2] {
                mesh.triangles.push(m);
            }
        }
    }
    drop((canonical, new_index));
    let mut normals = vec![Vec3::ZERO; mesh.positions.len()];
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|v| mesh.positions[v as usize]);
        let n = (b - a).cross(c - a);
        for &v in t {
            normals[v as usize] += n;
        }
    }
    mesh.normals = normals.into_iter().map(|n| n.normalize_or_zero()).collect();
    mesh
}

/// A synthetic free-surface fluid of about `n` particles at `spacing_m` for benchmarks and side-by-side
/// comparisons: a lattice block (jittered by 10 % of the spacing) whose top is a standing wave, with a
/// temperature from 1450 K at the bottom to 1000 K at the top, and a spray of droplets above it (1 % of the
/// particles). Deterministic.
pub fn wave_block(n: usize, spacing_m: f32) -> (Vec<Vec3A>, Vec<f32>) {
    let hash = |i: u64| {
        let mut x = i.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        x ^= x >> 31;
        x = x.wrapping_mul(0xBF58_476D_1CE4_E5B9);
        x ^= x >> 29;
        (x >> 40) as f32 / (1u64 << 24) as f32 - 0.5
    };
    // Footprint k x k, mean depth k / 2 (in spacings): about k^3 / 2 particles.
    let k = ((2.0 * n as f64).cbrt().ceil() as usize).max(4);
    let depth = 0.5 * k as f32;
    let mut x = Vec::with_capacity(n + n / 50);
    let mut t = Vec::with_capacity(n + n / 50);
    let mut id = 0u64;
    for i in 0..k {
        for j in 0..k {
            let (u, v) = (i as f32 / k as f32, j as f32 / k as f32);
            let top = depth * (1.0 + 0.3 * (std::f32::consts::TAU * u).sin() * (std::f32::consts::PI * v).cos());
            for l in 0..top as usize {
                id += 1;
                let jit = Vec3A::new(hash(3 * id), hash(3 * id + 1), hash(3 * id + 2)) * 0.2;
                x.push((Vec3A::new(i as f32, l as f32, j as f32) + jit) * spacing_m);
                t.push(1450.0 - 450.0 * l as f32 / top);
            }
        }
    }
    let droplets = x.len() / 100;
    for d in 0..droplets as u64 {
        let p = Vec3A::new(hash(7 * d + 11) + 0.5, hash(7 * d + 12) + 0.5, hash(7 * d + 13) + 0.5);
        x.push(Vec3A::new(p.x * k as f32, (1.4 + 0.6 * p.y) * depth, p.z * k as f32) * spacing_m);
        t.push(1200.0);
    }
    (x, t)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every case's triangles close up: each edge of the case's polygons is used once in each direction, except
    /// edges on the cube faces, which must appear once (their twin is in the neighbouring cube).
    #[test]
    fn case_table_polygons_are_closed_and_oriented() {
        for (case, tris) in case_table().iter().enumerate() {
            let crossing = (0..12)
                .filter(|&e| {
                    let (axis, b) = edge(e);
                    let mut q = b;
                    q[axis] += 1;
                    (case >> corner_index(b) & 1) != (case >> corner_index(q) & 1)
                })
                .count();
            // Each crossing point belongs to exactly one loop: the triangles use every crossing edge.
            let mut used = [false; 12];
            for t in tris {
                for &e in t {
                    used[e as usize] = true;
                }
            }
            assert_eq!(used.iter().filter(|u| **u).count(), crossing, "case {case}");
            if case == 0 || case == 255 {
                assert!(tris.is_empty());
            }
        }
        // No triangle lies in a cube face (all three of its edges on one face): the cube across that face would
        // make it too, back to back.
        for (case, tris) in case_table().iter().enumerate() {
            for t in tris {
                let common = t.iter().fold(0x3f, |m, &e| m & edge_faces(e as usize));
                assert_eq!(common, 0, "case {case}: triangle {t:?} lies in a cube face");
            }
        }
        // Corner 0 alone inside: one triangle facing away from it.
        let t = &case_table()[1];
        assert_eq!(t.len(), 1);
        let [a, b, c] = t[0].map(|e| edge_mid(e as usize));
        assert!((b - a).cross(c - a).dot(Vec3::ONE) > 0.0);
    }
}
