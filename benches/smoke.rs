//! Smoke at 100k particles: `smoke_dynamics` (density, gas pressure, buoyancy, vorticity confinement) over a
//! 46^3 block of smoke, and `smoke_emitter` over 100k hot lava particles emitting at 20 Hz each (about 4000 new
//! smoke particles per 2 ms step), one stage at a time on the same state.

mod common;

use common::pipeline_with;
use criterion::{Criterion, criterion_group, criterion_main};
use volcano_core::Phase;

const SCENE: &str = r#"
[scene]
domain_min_m = [-1.0, -1.0, -1.0]
domain_max_m = [2.0, 3.0, 2.0]
spacing_m = 0.02
end_time_s = 10.0
output_every_s = 1.0
time_step = { policy = "fixed", dt_s = 0.002 }

[[block]]
type = "fluid_box"
phase = "smoke"
min_m = [0.0, 1.0, 0.0]
max_m = [0.92, 1.92, 0.92]
density_kg_m3 = 1.2

[[block]]
type = "fluid_box"
min_m = [0.0, 0.0, 0.0]
max_m = [0.92, 0.92, 0.92]
temperature_k = 1400.0

[[stage]]
type = "neighbor_search"
pairs = [["smoke", "smoke"]]

[[stage]]
type = "state_transition"
solidify_k = 1000.0
melt_k = 1150.0
smoke_k = 1300.0
liquid_conductivity_m2_s = 1e-4
solid_conductivity_m2_s = 1e-4

[[stage]]
type = "smoke_emitter"
rate_hz = 20.0
max_smoke = 1000000

[[stage]]
type = "smoke_dynamics"
"#;

fn smoke(c: &mut Criterion) {
    let mut g = c.benchmark_group("smoke_100k");
    g.sample_size(10);
    let mut p = pipeline_with(SCENE);
    p.step().expect("first step (states; its emission joins the store)");
    p.run_stage("neighbor_search").expect("lists for the store as it is now");
    let (n_smoke, n_lava) = (p.store().phase(Phase::Smoke).len(), p.store().phase(Phase::Lava).len());
    assert!(n_smoke > 95_000 && n_lava > 95_000, "{n_smoke} smoke, {n_lava} lava");
    let mut emitted = 0.0;
    g.bench_function("smoke_dynamics", |b| b.iter(|| p.run_stage("smoke_dynamics").expect("dynamics")));
    g.bench_function("smoke_emitter", |b| {
        b.iter(|| emitted = p.run_stage("smoke_emitter").expect("emitter").counters["emitted"])
    });
    g.finish();
    eprintln!("{n_smoke} smoke and {n_lava} hot lava particles; the emitter staged {emitted} smoke particles per step");
}

criterion_group!(benches, smoke);
criterion_main!(benches);
