//! Surface extraction (marching cubes with eq 12 temperatures, `volcano_stages::surface::marching_cubes`) at 100k and
//! 1M particles of a free-surface fluid (`wave_block`: a jittered block with a standing-wave top and spray), at
//! splashsurf's settings (particle radius 0.025 m, smoothing length 2 radii, cube 0.5 radii, threshold 0.6),
//! with and without the temperature, so the cost of eq 12 shows as a ratio.

use criterion::{Criterion, criterion_group, criterion_main};
use volcano_stages::surface::marching_cubes::{SurfaceInput, SurfaceParams, reconstruct, wave_block};

fn surface(c: &mut Criterion) {
    let params = SurfaceParams::with_radius(0.025);
    for (label, n) in [("100k", 100_000), ("1M", 1_000_000)] {
        let (x, t) = wave_block(n, 0.05);
        let mut g = c.benchmark_group(format!("surface_{label}"));
        g.sample_size(10);
        let with_t = SurfaceInput { positions: &x, temperature_k: Some(&t), solid: None };
        let without = SurfaceInput { positions: &x, temperature_k: None, solid: None };
        let m = reconstruct(&with_t, &params).expect("extent");
        eprintln!("surface_{label}: {} particles -> {} triangles", x.len(), m.triangles.len());
        g.bench_function("with_temperature", |b| b.iter(|| reconstruct(&with_t, &params).expect("extent")));
        g.bench_function("without_temperature", |b| b.iter(|| reconstruct(&without, &params).expect("extent")));
        g.finish();
    }
}

criterion_group!(benches, surface);
criterion_main!(benches);
