//! SPH stages at 100k fluid particles: the density summation alone, one whole step (neighbour search, boundary,
//! gravity, pressure solver, integration) through the pipeline, as a user runs it, for each pressure solver, and
//! the effect of memory order on a WCSPH step.
//!
//! The solvers run at their own working time steps, at equal tolerance (mean compression 0.1 %): WCSPH at its
//! acoustic limit 3e-4 s, PCISPH and DFSPH at 2e-3 s. The scene is a 0.92 m cube of water at rest in a tank
//! (hydrostatic: the incompressible solvers carry the full hydrostatic pressure every step). Iterations per step
//! are printed next to the timings.

mod common;

use common::pipeline_with;
use criterion::{Criterion, criterion_group, criterion_main};
use volcano_core::kernel::{CubicSpline, Kernel};
use volcano_core::neighbors::{NEIGHBORS, Neighbors};
use volcano_core::{Phase, Pipeline, attrs};

/// A 0.92 m cube of water (46^3 = 97k particles at 0.02 m) in a closed tank, at rest.
const SCENE: &str = r#"
[scene]
domain_min_m = [-0.1, -0.1, -0.1]
domain_max_m = [1.1, 1.1, 1.1]
spacing_m = 0.02
end_time_s = 10.0
output_every_s = 1.0
time_step = { policy = "fixed", dt_s = 0.0003 }

[[block]]
type = "fluid_box"
min_m = [0.0, 0.0, 0.0]
max_m = [0.92, 0.92, 0.92]

[[block]]
type = "boundary_box"
min_m = [0.0, 0.0, 0.0]
max_m = [0.92, 1.0, 0.92]

[[stage]]
type = "neighbor_search"

[[stage]]
type = "boundary_volume"

[[stage]]
type = "gravity"

[[stage]]
type = "wcsph"

[[stage]]
type = "symplectic_euler"
"#;

/// Builds the pipeline from the TOML above.
fn pipeline() -> Pipeline {
    pipeline_with(SCENE)
}

/// The scene with the pressure solver swapped by its type line, at the solver's own time step.
fn solver_pipeline(solver: &str) -> Pipeline {
    let text = match solver {
        "wcsph" => SCENE.to_string(),
        s => SCENE
            .replace("type = \"wcsph\"", &format!("type = \"{s}\"\ntolerance = 0.001"))
            .replace("dt_s = 0.0003", "dt_s = 0.002"),
    };
    pipeline_with(&text)
}

fn sph(c: &mut Criterion) {
    let mut g = c.benchmark_group("sph_100k");
    g.sample_size(10);
    let mut p = pipeline();
    p.step().expect("first step builds the neighbour lists");
    let n = p.store().phase(Phase::Lava).len();
    assert!(n > 90_000, "{n} particles");
    {
        let lava = p.store().phase(Phase::Lava);
        let boundary = p.store().phase(Phase::Boundary);
        let nb = p.resources().get::<Neighbors>(NEIGHBORS).expect("neighbours");
        let x = lava.vec3(attrs::POSITION.name).expect("x").to_vec();
        let m = lava.f32(attrs::MASS.name).expect("m").to_vec();
        let bx = boundary.vec3(attrs::POSITION.name).expect("bx").to_vec();
        let bv = boundary.f32(attrs::VOLUME.name).expect("bv").to_vec();
        let k = CubicSpline::new(p.scene().support_m());
        let mut rho = vec![0.0f32; n];
        g.bench_function("density", |b| {
            b.iter(|| {
                volcano_stages::sph::solver::density(&k, &x, &m, nb, Some((&bx, &bv)), 1000.0, &mut rho)
                    .expect("density")
            })
        });
    }
    g.bench_function("wcsph_step", |b| b.iter(|| p.step().expect("step")));
    for solver in ["wcsph", "pcisph", "dfsph"] {
        let mut sp = solver_pipeline(solver);
        // Settle into the solver's steady state first (DFSPH's warm start, the CFL-free fixed step).
        for _ in 0..5 {
            sp.step().expect("warm-up step");
        }
        let mut iterations = Vec::new();
        g.bench_function(format!("{solver}_solver_step"), |b| {
            b.iter(|| {
                let rec = sp.step().expect("step");
                let st = rec.stages.iter().find(|s| s.name == solver).expect("solver stage");
                iterations.push(st.report.iterations.unwrap_or(0));
            })
        });
        let mean = iterations.iter().map(|&i| f64::from(i)).sum::<f64>() / iterations.len().max(1) as f64;
        eprintln!("{solver}: {mean:.1} pressure iterations per step (mean over the measured steps)");
    }

    // Memory order: the same fluid with its rows shuffled (what mixing does to a store that is never reordered)
    // against the rows sorted by cell (Morton order, what `reorder_every_steps` maintains).
    let shuffled = |p: &mut Pipeline| {
        let n = p.store().phase(Phase::Lava).len() as u64;
        let perm: Vec<u32> = {
            let mut v: Vec<(u64, u32)> =
                (0..n as u32).map(|i| (u64::from(i).wrapping_mul(0x9e37_79b9_7f4a_7c15) % 1_000_003, i)).collect();
            v.sort_unstable();
            v.into_iter().map(|(_, i)| i).collect()
        };
        p.store_mut().phase_mut(Phase::Lava).permute(&perm);
    };
    let mut unsorted = pipeline();
    shuffled(&mut unsorted);
    g.bench_function("wcsph_step_shuffled_rows", |b| b.iter(|| unsorted.step().expect("step")));
    let mut sorted = pipeline();
    shuffled(&mut sorted);
    let (origin, cell) = (sorted.scene().domain().min, sorted.scene().support_m());
    volcano_core::reorder::reorder_by_cell(sorted.store_mut().phase_mut(Phase::Lava), origin, cell);
    g.bench_function("wcsph_step_cell_sorted_rows", |b| b.iter(|| sorted.step().expect("step")));
    g.finish();
}

criterion_group!(benches, sph);
criterion_main!(benches);
