//! Smoke emission (eq 10-11): where and how fast smoke leaves hot lava, how much, and only from hot fluid lava.

mod common;

use glam::Vec3A;
use volcano_core::{Phase, Pipeline};
use volcano_run::PipelineInput;

const DT: f64 = 0.002;
const RATE: f64 = 50.0;
const R: f32 = 0.03;
const ALPHA: f32 = 0.5;
const SPREAD: f32 = 2.0;
const BUOYANCY: f32 = 3.0;

/// One lava particle (a 1 x 1 x 1 block) at (0.05, 0.05, 0.05) moving at `v`, at `temperature`, emitting
/// smoke at `rate_hz` for `steps` steps; nothing moves (no integrator), so every smoke particle stays where it was born.
fn source(v: [f32; 3], temperature: f32, steps: usize, rate_hz: f64, extra: &str) -> Pipeline {
    let text = format!(
        r#"
[scene]
domain_min_m = [-1.0, -1.0, -1.0]
domain_max_m = [1.0, 1.0, 1.0]
spacing_m = 0.1
end_time_s = {end}
output_every_s = 1.0
seed = 7
time_step = {{ policy = "fixed", dt_s = {DT} }}

[[block]]
type = "fluid_box"
min_m = [0.0, 0.0, 0.0]
max_m = [0.1, 0.1, 0.1]
velocity_m_s = {v:?}
temperature_k = {temperature}

[[stage]]
type = "state_transition"
solidify_k = 1000.0
melt_k = 1150.0
smoke_k = 1300.0
liquid_conductivity_m2_s = 1e-4
solid_conductivity_m2_s = 1e-4

[[stage]]
type = "smoke_emitter"
radius_m = {R}
alpha = {ALPHA}
spread_1_s = {SPREAD}
buoyancy_m_s2 = {BUOYANCY}
rate_hz = {rate_hz}
{extra}
"#,
        end = DT * steps as f64,
    );
    let input = PipelineInput::Text { name: "smoke.toml".into(), text };
    let mut p = volcano_run::build(&input, Some(2)).expect("build").0;
    while !p.finished() {
        p.step().expect("step");
    }
    p
}

fn smoke(p: &Pipeline) -> (Vec<Vec3A>, Vec<Vec3A>) {
    let s = p.store().phase(Phase::Smoke);
    (s.vec3("position").expect("x").to_vec(), s.vec3("velocity").expect("v").to_vec())
}

/// Every smoke particle lies in the cylinder of eq 10 (within R of the velocity axis through the lava
/// particle, between it and |v| dt ahead), its velocity is eq 11 of its own radial offset, and the offsets
/// fill the cylinder uniformly: the mean of r^2 is R^2 / 2 and the mean along the axis |v| dt / 2, within four
/// standard errors.
#[test]
fn smoke_is_born_in_the_cylinder_with_eq_11_velocity() {
    let v = Vec3A::new(1.0, 2.0, -0.5);
    let p = source(v.to_array(), 1400.0, 400, 50_000.0, "");
    let (x, u) = smoke(&p);
    let n = x.len();
    assert!(n > 30_000, "{n} smoke particles");
    let x0 = Vec3A::splat(0.05);
    let axis = v.normalize();
    let reach = v.length() * DT as f32;
    let buoyant = Vec3A::new(0.0, BUOYANCY * DT as f32, 0.0);
    let (mut r2_sum, mut d_sum) = (0.0f64, 0.0f64);
    for (xs, vs) in x.iter().zip(&u) {
        let o = *xs - x0;
        let d = o.dot(axis);
        let radial = o - axis * d;
        assert!((-1e-6..reach + 1e-6).contains(&d), "along the axis {d} m, reach {reach} m");
        assert!(radial.length() <= R + 1e-6, "radius {}", radial.length());
        let want = (v + radial * SPREAD) * ALPHA + buoyant;
        assert!((*vs - want).length() < 1e-5, "eq 11: {vs:?} vs {want:?}");
        r2_sum += f64::from(radial.length_squared());
        d_sum += f64::from(d);
    }
    let (r2_mean, d_mean) = (r2_sum / n as f64, d_sum / n as f64);
    let r2_want = f64::from(R * R) / 2.0;
    // Uniform in the disc: r^2 is uniform on [0, R^2] (sd R^2 / sqrt 12); d uniform on [0, reach].
    let se_r2 = f64::from(R * R) / 12f64.sqrt() / (n as f64).sqrt();
    let se_d = f64::from(reach) / 12f64.sqrt() / (n as f64).sqrt();
    assert!((r2_mean - r2_want).abs() < 4.0 * se_r2, "mean r^2 {r2_mean} vs {r2_want}");
    assert!((d_mean - f64::from(reach) / 2.0).abs() < 4.0 * se_d, "mean d {d_mean} vs {}", reach / 2.0);
}

/// The emission rate: rate x time particles on average (Poisson-like spread: within four standard deviations
/// of a Bernoulli step count); the global cap holds; cold, solid or sub-T_smoke lava emits nothing; and the
/// same seed gives the same smoke.
#[test]
fn smoke_rate_cap_and_sources() {
    let steps = 500;
    let p = source([0.0, 0.0, 0.0], 1400.0, steps, RATE, "");
    let n = smoke(&p).0.len() as f64;
    let want = RATE * DT * steps as f64;
    // Per step floor(0.1 + U) is 1 with probability 0.1: variance steps x 0.09.
    let sd = (steps as f64 * 0.09).sqrt();
    assert!((n - want).abs() < 4.0 * sd, "{n} smoke particles, expected {want}");
    // A particle at rest emits along +y (against gravity) with no offset along it beyond zero.
    let (x, _) = smoke(&p);
    assert!(x.iter().all(|s| ((*s - Vec3A::splat(0.05)).y).abs() < 1e-6), "at rest: no offset along the axis");

    let capped = source([1.0, 0.0, 0.0], 1400.0, 400, RATE, "max_smoke = 25");
    assert_eq!(smoke(&capped).0.len(), 25, "the cap holds");
    for t in [1250.0f32, 900.0] {
        let cold = source([1.0, 0.0, 0.0], t, 200, RATE, "");
        assert!(smoke(&cold).0.is_empty(), "lava at {t} K (below T_smoke or solid) emits no smoke");
    }
    let a = source([1.0, 2.0, 0.0], 1400.0, 100, RATE, "");
    let b = source([1.0, 2.0, 0.0], 1400.0, 100, RATE, "");
    assert_eq!(smoke(&a), smoke(&b), "same seed, same smoke");
}

/// A box of smoke (10 x 10 x 10 particles) under `dynamics` (a smoke_dynamics table body) and `extra` stages,
/// integrated for `end_s`; gravity on, but no gravity stage for smoke (the buoyancy is the net lift).
fn puff(density: f32, dynamics: &str, extra: &str, end_s: f64) -> Pipeline {
    let text = format!(
        r#"
[scene]
domain_min_m = [-1.0, -1.0, -1.0]
domain_max_m = [1.0, 2.0, 1.0]
spacing_m = 0.02
end_time_s = {end_s}
output_every_s = 1.0
time_step = {{ policy = "fixed", dt_s = 0.002 }}

[[block]]
type = "fluid_box"
phase = "smoke"
min_m = [-0.1, 0.0, -0.1]
max_m = [0.1, 0.2, 0.1]
density_kg_m3 = {density}

[[stage]]
type = "neighbor_search"
pairs = [["smoke", "smoke"]]
{extra}
[[stage]]
type = "smoke_dynamics"
{dynamics}

[[stage]]
type = "symplectic_euler"
phase = "smoke"
"#
    );
    let input = PipelineInput::Text { name: "puff.toml".into(), text };
    volcano_run::build(&input, Some(2)).expect("build").0
}

fn run(p: &mut Pipeline) -> Vec<volcano_core::StepRecord> {
    let mut recs = Vec::new();
    while !p.finished() {
        recs.push(p.step().expect("step"));
    }
    recs
}

fn centroid(x: &[Vec3A]) -> Vec3A {
    x.iter().copied().sum::<Vec3A>() / x.len() as f32
}

/// Buoyancy lifts the puff's centre of mass at exactly its acceleration (the pressure forces cancel in pairs):
/// 0.5 a t^2 = 0.25 m after 0.5 s at 2 m/s^2, within 0.1 %; the puff also spreads a little (its edge particles
/// are under-dense, the core at rest density).
#[test]
fn buoyancy_lifts_the_puff_and_pressure_moves_no_momentum() {
    let mut p = puff(1.2, "buoyancy_m_s2 = 2.0\nvorticity_epsilon = 0.0", "", 0.5);
    let c0 = centroid(&smoke(&p).0);
    run(&mut p);
    let c1 = centroid(&smoke(&p).0);
    let rise = f64::from(c1.y - c0.y);
    // Symplectic Euler: sum over steps of (k dt) dt a = a dt^2 n (n + 1) / 2 = 0.5 a t (t + dt).
    let want = 0.5 * 2.0 * 0.5 * (0.5 + 0.002);
    eprintln!("puff rose {rise:.5} m (want {want:.5} m); sideways {:?}", c1 - c0);
    assert!((rise - want).abs() < 1e-3 * want, "rise {rise} m vs {want} m");
    assert!((c1.x - c0.x).abs() < 1e-5 && (c1.z - c0.z).abs() < 1e-5, "sideways drift {:?}", c1 - c0);
}

/// Smoke packed at four times its rest density pushes itself apart: the puff grows, its compression falls,
/// its centre stays where it was.
#[test]
fn crowded_smoke_spreads() {
    let mut p = puff(4.8, "buoyancy_m_s2 = 0.0\nvorticity_epsilon = 0.0\nstiffness_pa = 5.0", "", 0.3);
    let (x0, _) = smoke(&p);
    let width = |x: &[Vec3A]| {
        x.iter().map(|v| v.x).fold(f32::NEG_INFINITY, f32::max) - x.iter().map(|v| v.x).fold(f32::INFINITY, f32::min)
    };
    let recs = run(&mut p);
    let (x1, _) = smoke(&p);
    let err = |r: &volcano_core::StepRecord| {
        r.stages.iter().find(|s| s.name == "smoke_dynamics").expect("s").report.counters["density_error_mean"]
    };
    let (e0, e1) = (err(&recs[0]), err(recs.last().expect("steps")));
    eprintln!("crowded smoke: width {:.3} -> {:.3} m, compression {e0:.3} -> {e1:.3}", width(&x0), width(&x1));
    assert!(width(&x1) > 1.3 * width(&x0), "the puff spreads");
    assert!(e1 < 0.5 * e0, "its compression falls: {e0} -> {e1}");
    assert!((centroid(&x1) - centroid(&x0)).length() < 1e-4, "momentum: the centre moved");
}

/// A rotating puff (1 rad/s about +y): the SPH vorticity of a rigid rotation is 2 Omega (the puff's mean is
/// lower, its edges having fewer neighbours), and vorticity confinement feeds the rotation: after 0.2 s the
/// kinetic energy has grown with epsilon 0.5 and stayed (within 1 %) without.
#[test]
fn vorticity_confinement_feeds_the_swirl() {
    let rotate = "\n[[stage]]\ntype = \"test_rotation\"\nphase = \"smoke\"\nomega_1_s = [0.0, 1.0, 0.0]\ncentre_m = [0.0, 0.1, 0.0]\n";
    let energy = |p: &Pipeline| {
        let (_, v) = smoke(p);
        v.iter().map(|v| f64::from(v.length_squared())).sum::<f64>()
    };
    let mut results = Vec::new();
    for eps in [0.0, 0.5] {
        let mut p =
            puff(1.2, &format!("buoyancy_m_s2 = 0.0\nstiffness_pa = 0.0\nvorticity_epsilon = {eps}"), rotate, 0.2);
        let recs = run(&mut p);
        let e1 = energy(&p);
        let w = recs[1].stages.iter().find(|s| s.name == "smoke_dynamics").expect("s").report.counters["vorticity_mean_1_s"];
        results.push((eps, e1, w));
    }
    // The initial energy: sum |Omega x r|^2 over the lattice.
    let mut p0 = puff(1.2, "buoyancy_m_s2 = 0.0\nstiffness_pa = 0.0\nvorticity_epsilon = 0.0", rotate, 0.002);
    p0.step().expect("step");
    let e0 = energy(&p0);
    eprintln!("swirl: energy at start {e0:.4}, after 0.2 s {results:?} (eps, energy, mean vorticity)");
    let (_, e_off, _) = results[0];
    let (_, e_on, w_on) = results[1];
    assert!((e_off / e0 - 1.0).abs() < 0.01, "without confinement the rotation keeps its energy: {e0} -> {e_off}");
    assert!(e_on > 1.05 * e0, "confinement feeds it: {e0} -> {e_on}");
    // Measured 1.87 rad/s at the first step: 2 Omega inside, less at the faces.
    assert!(w_on > 1.6 && w_on < 2.05, "mean vorticity {w_on} against 2 Omega = 2 rad/s in the interior");
}
