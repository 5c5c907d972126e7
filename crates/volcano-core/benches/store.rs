//! Store operations at 1M particles with the columns of a lava scene: bulk insert through the staging queue,
//! bulk removal of 10 %, and a reorder by spatial cell that permutes every column.

use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use glam::Vec3A;
use volcano_core::{Changes, ParticleStore, Phase, attrs};

const N: usize = 1_000_000;

fn lava_store(n: usize) -> ParticleStore {
    let mut s = ParticleStore::new();
    let p = s.phase_mut(Phase::Lava);
    for d in [
        attrs::POSITION,
        attrs::VELOCITY,
        attrs::ACCELERATION,
        attrs::MASS,
        attrs::DENSITY,
        attrs::TEMPERATURE,
        attrs::STATE,
    ] {
        p.ensure(&d).expect("ensure");
    }
    let r = p.push_default(n);
    let x = p.vec3_mut("position").expect("x");
    for i in r {
        let f = i as f32;
        x[i] = Vec3A::new((f * 0.618_034).fract(), (f * 0.414_213).fract(), (f * 0.732_05).fract());
    }
    s
}

fn store(c: &mut Criterion) {
    let mut g = c.benchmark_group("store_1m");
    g.sample_size(10);
    g.bench_function("insert_staged", |b| {
        b.iter_batched(
            || (lava_store(0), Changes::default()),
            |(mut s, mut ch)| {
                s.staging(&mut ch, Phase::Lava).push_default(N);
                s.apply_changes(&mut ch).expect("apply");
                s
            },
            BatchSize::LargeInput,
        )
    });
    g.bench_function("remove_10_percent", |b| {
        b.iter_batched(
            || (lava_store(N), Changes::default()),
            |(mut s, mut ch)| {
                for i in (0..N).step_by(10) {
                    ch.remove(Phase::Lava, i);
                }
                s.apply_changes(&mut ch).expect("apply");
                s
            },
            BatchSize::LargeInput,
        )
    });
    g.bench_function("reorder_by_cell", |b| {
        b.iter_batched(
            || {
                let s = lava_store(N);
                let keys: Vec<u32> = s
                    .phase(Phase::Lava)
                    .vec3("position")
                    .expect("x")
                    .iter()
                    .map(|p| {
                        let c = (*p * 100.0).as_uvec3();
                        c.x + 100 * (c.y + 100 * c.z)
                    })
                    .collect();
                (s, keys)
            },
            |(mut s, keys)| {
                s.phase_mut(Phase::Lava).sort_by_key(&keys);
                s
            },
            BatchSize::LargeInput,
        )
    });
    g.finish();
}

criterion_group!(benches, store);
criterion_main!(benches);
