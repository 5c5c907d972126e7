//! Neighbour search at 100k and 1M particles: grid build (counting sort) and a full neighbour query (CSR lists
//! of every particle within the support radius h = 2 spacings), on a jittered lattice like a settled fluid.

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use glam::Vec3A;
use volcano_core::neighbors::{Grid, NeighborList};
use volcano_core::scene::Aabb;

fn lattice(n_side: usize, spacing: f32) -> Vec<Vec3A> {
    let mut v = Vec::with_capacity(n_side.pow(3));
    for i in 0..n_side {
        for j in 0..n_side {
            for k in 0..n_side {
                let f = (i * 7919 + j * 104_729 + k * 1_299_709) as f32;
                let jitter = Vec3A::new((f * 0.618).fract(), (f * 0.414).fract(), (f * 0.732).fract()) - 0.5;
                v.push((Vec3A::new(i as f32, j as f32, k as f32) + 0.5 + 0.2 * jitter) * spacing);
            }
        }
    }
    v
}

fn neighbors(c: &mut Criterion) {
    let mut g = c.benchmark_group("neighbors");
    g.sample_size(10);
    for n_side in [47usize, 100] {
        let n = n_side.pow(3);
        let s = 0.01f32;
        let h = 2.0 * s;
        let x = lattice(n_side, s);
        let domain = Aabb { min: Vec3A::ZERO, max: Vec3A::splat(n_side as f32 * s) };
        g.bench_with_input(BenchmarkId::new("grid_build", n), &x, |b, x| {
            b.iter(|| Grid::build(x, None, &domain, h).expect("grid"))
        });
        let grid = Grid::build(&x, None, &domain, h).expect("grid");
        g.bench_with_input(BenchmarkId::new("full_query", n), &x, |b, x| {
            b.iter(|| NeighborList::build(x, None, &grid, h, true))
        });
    }
    g.finish();
}

criterion_group!(benches, neighbors);
criterion_main!(benches);
