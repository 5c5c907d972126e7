//! The lava stages at 100k lava + 300k mountain particles (a 1.28 x 0.48 x 1.28 m block of lava resting on a
//! flat ground shell 6.3 m square and three spacings deep), one stage at a time on the same state, with the
//! density pass over the same particles for reference. At the end the bench prints each stage's cost as a
//! ratio to the density pass measured in the same run, the implicit solvers' iterations, and the store's bytes
//! per particle.
//!
//! The viscosity is 470 Pa*s at rho0 = 1000 kg/m^3 (nu = 0.47 m^2/s): the explicit form's stability limit is
//! then a tenth of the 2 ms step, so it would need 10 times smaller time steps; the implicit form runs at 2 ms.
//! (The explicit form is timed at a viscosity it can take at 2 ms: its cost does not depend on the value.)

use std::time::{Duration, Instant};

mod common;

use common::pipeline_with;
use criterion::{Criterion, criterion_group, criterion_main};
use volcano_core::column::Column;
use volcano_core::kernel::{CubicSpline, Kernel};
use volcano_core::neighbors::{NEIGHBORS, Neighbors};
use volcano_core::{Phase, Pipeline, attrs};

const SCENE: &str = r#"
[scene]
domain_min_m = [-3.3, -0.2, -3.3]
domain_max_m = [3.3, 1.0, 3.3]
spacing_m = 0.02
end_time_s = 10.0
output_every_s = 1.0
time_step = { policy = "fixed", dt_s = 0.002 }

[[block]]
type = "fluid_box"
min_m = [-0.64, 0.0, -0.64]
max_m = [0.64, 0.48, 0.64]
temperature_k = 1300.0

[[block]]
type = "boundary_heightfield"
min_m = [-3.16, -3.16]
max_m = [3.16, 3.16]
height = { shape = "plane", slope = [0.0, 0.0] }
layers = 3
temperature_k = 800.0

[[stage]]
type = "neighbor_search"

[[stage]]
type = "boundary_volume"

[[stage]]
type = "state_transition"
solidify_k = 1000.0
melt_k = 1150.0
liquid_conductivity_m2_s = 1e-3
solid_conductivity_m2_s = 5e-4

[[stage]]
name = "heat_explicit"
type = "heat"
mountain_conductivity_m2_s = 5e-4

[[stage]]
name = "heat_implicit"
type = "heat"
method = "implicit"
mountain_conductivity_m2_s = 5e-4

[[stage]]
type = "viscosity_law"
preset = "artistic"

[[stage]]
type = "gravity"

[[stage]]
name = "viscosity_explicit"
type = "viscosity"
viscosity_pa_s = 10.0

[[stage]]
name = "viscosity_implicit"
type = "viscosity"
method = "implicit"
viscosity_pa_s = 470.0

[[stage]]
type = "pcisph"
solid_lava = true

[[stage]]
type = "symplectic_euler"
skip_solid = true

[[stage]]
type = "collision"
solid_lava = true

[[stage]]
type = "friction"
lambda = 0.5
"#;

/// Mean time per iteration of a measured closure, recorded from Criterion's own loop.
fn timed(
    g: &mut criterion::BenchmarkGroup<'_, criterion::measurement::WallTime>,
    name: &str,
    mut f: impl FnMut(),
) -> f64 {
    let mut total = Duration::ZERO;
    let mut count = 0u64;
    g.bench_function(name, |b| {
        b.iter_custom(|iters| {
            let t = Instant::now();
            for _ in 0..iters {
                f();
            }
            let e = t.elapsed();
            total += e;
            count += iters;
            e
        })
    });
    total.as_secs_f64() / count.max(1) as f64
}

fn bytes_per_particle(p: &Pipeline, phase: Phase) -> (usize, Vec<String>) {
    let ph = p.store().phase(phase);
    let mut bytes = 0;
    let mut names = Vec::new();
    for (def, _) in ph.columns() {
        bytes += Column::element_bytes(def.kind);
        names.push(def.name.to_string());
    }
    (bytes, names)
}

fn lava(c: &mut Criterion) {
    let mut g = c.benchmark_group("lava_100k_300k");
    g.sample_size(10);
    let mut p = pipeline_with(SCENE);
    p.step().expect("first step (neighbour lists, volumes)");
    let n = p.store().phase(Phase::Lava).len();
    let nb_count = p.store().phase(Phase::Boundary).len();
    assert!(n > 95_000 && nb_count > 295_000, "{n} lava, {nb_count} mountain particles");

    let density = {
        let lava = p.store().phase(Phase::Lava);
        let boundary = p.store().phase(Phase::Boundary);
        let nb = p.resources().get::<Neighbors>(NEIGHBORS).expect("neighbours");
        let x = lava.vec3(attrs::POSITION.name).expect("x").to_vec();
        let m = lava.f32(attrs::MASS.name).expect("m").to_vec();
        let bx = boundary.vec3(attrs::POSITION.name).expect("bx").to_vec();
        let bv = boundary.f32(attrs::VOLUME.name).expect("bv").to_vec();
        let k = CubicSpline::new(p.scene().support_m());
        let mut rho = vec![0.0f32; n];
        timed(&mut g, "density", || {
            volcano_stages::sph::solver::density(&k, &x, &m, nb, Some((&bx, &bv)), 1000.0, &mut rho).expect("density")
        })
    };
    let mut rows = Vec::new();
    let mut iterations = Vec::new();
    for stage in [
        "heat_explicit",
        "heat_implicit",
        "viscosity_law",
        "state_transition",
        "viscosity_explicit",
        "viscosity_implicit",
        "collision",
        "friction",
    ] {
        let mut its = Vec::new();
        let mut limit = 0.0;
        let t = timed(&mut g, stage, || {
            let r = p.run_stage(stage).expect("stage");
            if let Some(i) = r.iterations {
                its.push(i);
            }
            limit = r.counters.get("explicit_dt_limit_s").copied().unwrap_or(0.0);
        });
        rows.push((stage, t));
        if !its.is_empty() {
            let mean = its.iter().map(|&i| f64::from(i)).sum::<f64>() / its.len() as f64;
            iterations.push((stage, mean, limit));
        }
    }
    let (collision, friction) = (rows[6].1, rows[7].1);
    g.finish();

    eprintln!("\n{n} lava + {nb_count} mountain particles; density pass {:.2} ms", density * 1e3);
    eprintln!("{:<22} {:>10} {:>14}", "stage", "ms", "x density");
    for (stage, t) in &rows {
        eprintln!("{stage:<22} {:>10.2} {:>14.3}", t * 1e3, t / density);
    }
    eprintln!(
        "{:<22} {:>10.2} {:>14.3}",
        "collision+friction",
        (collision + friction) * 1e3,
        (collision + friction) / density
    );
    for (stage, it, limit) in &iterations {
        eprintln!(
            "{stage}: {it:.1} conjugate-gradient iterations per step; explicit limit {limit:.2e} s (dt 2e-3 s: {:.1}x)",
            2e-3 / limit
        );
    }
    for phase in [Phase::Lava, Phase::Boundary] {
        let (bytes, names) = bytes_per_particle(&p, phase);
        eprintln!("{phase}: {bytes} bytes per particle in {} columns ({})", names.len(), names.join(", "));
    }
}

criterion_group!(benches, lava);
criterion_main!(benches);
