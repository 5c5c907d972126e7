//! A Criterion bench for every stage type: the scenes of `benches/stages.toml`, each stepped to its warm-up time,
//! then each of its stages measured alone (`Pipeline::run_stage`: the next step's dt, without advancing the
//! clock). `cargo bench --bench stages -- eruption_small/render` runs one.

mod common;

use criterion::{Criterion, criterion_group, criterion_main};

fn stages(c: &mut Criterion) {
    for scene in common::stage_scenes() {
        let mut p = scene.pipeline();
        common::warm_up(&mut p, scene.warm_up_s);
        let counts: Vec<String> =
            volcano_core::Phase::ALL.iter().map(|&ph| format!("{} {ph}", p.store().phase(ph).len())).collect();
        eprintln!("{} at t = {:.3} s: {}", scene.label(), p.time_s(), counts.join(", "));
        let mut g = c.benchmark_group(scene.label());
        g.sample_size(10);
        let names: Vec<String> = p.stage_names().iter().map(|s| s.to_string()).collect();
        for name in names {
            g.bench_function(&name, |b| b.iter(|| p.run_stage(&name).expect("stage")));
        }
        g.finish();
    }
}

criterion_group!(benches, stages);
criterion_main!(benches);
