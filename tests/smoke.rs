//! Smoke emission (eq 10-11): where and how fast smoke leaves hot lava, how much, and only from hot fluid lava.

use glam::Vec3A;
use volcano_core::{Phase, Pipeline};
use volcano_run::PipelineInput;

const DT: f64 = 0.002;
const RATE: f64 = 50.0;
const R: f32 = 0.03;
const ALPHA: f32 = 0.5;
const SPREAD: f32 = 2.0;
/// The scenes' air (the default `air_temperature_k`) and gravity: smoke at T lifts at 9.81 (T - 300) / 300 m/s^2.
const T_AIR: f32 = 300.0;
const G: f32 = 9.81;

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
/// particle, between it and |v| dt ahead), its velocity is eq 11 of its own radial offset with the buoyancy of
/// smoke at the lava's temperature (an ideal gas: |g| (T - T_air) / T_air), it has that temperature, and the offsets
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
    let buoyant = Vec3A::new(0.0, G * (1400.0 - T_AIR) / T_AIR * DT as f32, 0.0);
    let temperature = p.store().phase(Phase::Smoke).f32("temperature").expect("T").to_vec();
    assert!(temperature.iter().all(|&t| t == 1400.0), "smoke is born at its lava's temperature");
    let (mut r2_sum, mut d_sum) = (0.0f64, 0.0f64);
    for (xs, vs) in x.iter().zip(&u) {
        let o = *xs - x0;
        let d = o.dot(axis);
        let radial = o - axis * d;
        assert!((-1e-6..reach + 1e-6).contains(&d), "along the axis {d} m, reach {reach} m");
        assert!(radial.length() <= R + 1e-6, "radius {}", radial.length());
        let want = (v + radial * SPREAD) * ALPHA + buoyant;
        assert!((*vs - want).length() < 2e-5, "eq 11: {vs:?} vs {want:?}");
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

/// A box of smoke (10 x 10 x 10 particles) at `temperature_k` under `dynamics` (a smoke_dynamics table body)
/// and `extra` stages, integrated for `end_s`; gravity on, but no gravity stage for smoke (the buoyancy is the
/// net lift).
fn puff(density: f32, temperature_k: f32, dynamics: &str, extra: &str, end_s: f64) -> Pipeline {
    let text = puff_text(density, temperature_k, dynamics, extra, end_s);
    let input = PipelineInput::Text { name: "puff.toml".into(), text };
    volcano_run::build(&input, Some(2)).expect("build").0
}

fn puff_text(density: f32, temperature_k: f32, dynamics: &str, extra: &str, end_s: f64) -> String {
    format!(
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
temperature_k = {temperature_k}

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
    )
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
/// 0.5 a t^2 = 0.25 m after 0.5 s at 2 m/s^2 (smoke 61.2 K above the air, neither cooling nor dragged), within
/// 0.1 %; the puff also spreads a little (its edge particles are under-dense, the core at rest density).
#[test]
fn buoyancy_lifts_the_puff_and_pressure_moves_no_momentum() {
    let t = T_AIR + 2.0 * T_AIR / G;
    let mut p = puff(1.2, t, "cooling_time_s = inf\ndrag_time_s = inf\nvorticity_epsilon = 0.0", "", 0.5);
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
    let mut p = puff(4.8, T_AIR, "drag_time_s = inf\nvorticity_epsilon = 0.0\nstiffness_pa = 5.0", "", 0.3);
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
    const STILL: &str = "drag_time_s = inf\nstiffness_pa = 0.0";
    let rotate = "\n[[stage]]\ntype = \"test_rotation\"\nphase = \"smoke\"\nomega_1_s = [0.0, 1.0, 0.0]\ncentre_m = [0.0, 0.1, 0.0]\n";
    let energy = |p: &Pipeline| {
        let (_, v) = smoke(p);
        v.iter().map(|v| f64::from(v.length_squared())).sum::<f64>()
    };
    let mut results = Vec::new();
    for eps in [0.0, 0.5] {
        let mut p = puff(1.2, T_AIR, &format!("{STILL}\nvorticity_epsilon = {eps}"), rotate, 0.2);
        let recs = run(&mut p);
        let e1 = energy(&p);
        let w = recs[1].stages.iter().find(|s| s.name == "smoke_dynamics").expect("s").report.counters["vorticity_mean_1_s"];
        results.push((eps, e1, w));
    }
    // The initial energy: sum |Omega x r|^2 over the lattice.
    let mut p0 = puff(1.2, T_AIR, &format!("{STILL}\nvorticity_epsilon = 0.0"), rotate, 0.002);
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

/// One smoke particle at `temperature_k` (alone: no pressure, no swirl) under `dynamics`, in 1 ms steps for
/// `end_s`; returns (t, vertical velocity, temperature) after every step.
fn lone_smoke(temperature_k: f32, dynamics: &str, end_s: f64) -> Vec<(f64, f64, f64)> {
    lone_smoke_stepped(temperature_k, dynamics, end_s, r#"{ policy = "fixed", dt_s = 0.001 }"#).0
}

/// [`lone_smoke`] under the given `time_step`; also returns each step's smoke substeps (the `substeps` counter of
/// `smoke_dynamics`, 1 where there is none).
fn lone_smoke_stepped(
    temperature_k: f32,
    dynamics: &str,
    end_s: f64,
    time_step: &str,
) -> (Vec<(f64, f64, f64)>, Vec<u32>) {
    let text = format!(
        r#"
[scene]
domain_min_m = [-1.0, -1.0, -1.0]
domain_max_m = [1.0, 6.0, 1.0]
spacing_m = 0.02
end_time_s = {end_s}
output_every_s = 1.0
time_step = {time_step}

[[block]]
type = "fluid_box"
phase = "smoke"
min_m = [0.0, 0.0, 0.0]
max_m = [0.02, 0.02, 0.02]
density_kg_m3 = 1.2
temperature_k = {temperature_k}

[[stage]]
type = "neighbor_search"
pairs = [["smoke", "smoke"]]

[[stage]]
type = "smoke_dynamics"
vorticity_epsilon = 0.0
{dynamics}

[[stage]]
type = "symplectic_euler"
phase = "smoke"
"#
    );
    let input = PipelineInput::Text { name: "lone.toml".into(), text };
    let mut p = volcano_run::build(&input, Some(1)).expect("build").0;
    let (mut out, mut substeps) = (Vec::new(), Vec::new());
    while !p.finished() {
        let record = p.step().expect("step");
        let dynamics = record.stages.iter().find(|t| t.name == "smoke_dynamics").expect("smoke_dynamics ran");
        substeps.push(dynamics.report.counters.get("substeps").map_or(1, |&k| k as u32));
        let s = p.store().phase(Phase::Smoke);
        assert_eq!(s.len(), 1);
        out.push((
            p.time_s(),
            f64::from(s.vec3("velocity").expect("v")[0].y),
            f64::from(s.f32("temperature").expect("T")[0]),
        ));
    }
    (out, substeps)
}

/// Hot smoke against the drag of the air: at a constant 600 K (lift A = 9.81 m/s^2, an ideal gas 300 K above
/// 300 K air) and drag time t_d = 0.2 s it approaches the terminal velocity A t_d = 1.962 m/s as
/// A t_d (1 - e^(-t / t_d)); cooling with t_c = 0.5 s its temperature falls as T_air + 300 K e^(-t / t_c) and
/// its speed follows dv/dt = A e^(-t / t_c) - v / t_d, v = A t_d t_c / (t_c - t_d) (e^(-t / t_c) - e^(-t / t_d)),
/// peaking and falling instead of growing for the smoke's whole life. The exact factors make the step a
/// left Riemann sum of that solution's integral (the lift of the step's start temperature), first order: a
/// relative error of dt / (2 t_d) = 0.25 % without cooling and dt / 2 (1 / t_d + 1 / t_c) = 0.35 % with it at
/// dt = 1 ms (measured after the first 50 ms: 0.2502 % and 0.3509 %); the bands are those predictions plus 5 %
/// of them. The temperature is exact at every step (1e-5 relative, f32).
#[test]
fn hot_smoke_reaches_its_terminal_velocity_and_slows_as_it_cools() {
    let (a, td, tc) = (f64::from(G), 0.2, 0.5);
    let still = lone_smoke(600.0, "cooling_time_s = inf\ndrag_time_s = 0.2", 1.5);
    let cooling = lone_smoke(600.0, "cooling_time_s = 0.5\ndrag_time_s = 0.2", 1.5);
    let mut worst = (0.0f64, 0.0f64);
    for (&(t, v, temp), &(_, vc, tempc)) in still.iter().zip(&cooling) {
        assert_eq!(temp, 600.0, "no cooling: the temperature stays");
        let want_t = 300.0 + 300.0 * (-t / tc).exp();
        assert!((tempc - want_t).abs() < 1e-5 * want_t, "cooling: {tempc} K at {t} s, want {want_t} K");
        if t < 0.05 {
            continue;
        }
        let want = a * td * (1.0 - (-t / td).exp());
        let want_c = a * td * tc / (tc - td) * ((-t / tc).exp() - (-t / td).exp());
        worst = (worst.0.max((v / want - 1.0).abs()), worst.1.max((vc / want_c - 1.0).abs()));
    }
    let (last, last_c) = (still.last().expect("steps").1, cooling.last().expect("steps").1);
    let peak = cooling.iter().map(|s| s.1).fold(0.0, f64::max);
    eprintln!(
        "lone smoke: terminal {last:.4} m/s (A t_d = {:.4}); cooling: peak {peak:.4}, at 1.5 s {last_c:.4} m/s; \
         worst relative deviation {:.3} % / {:.3} %",
        a * td,
        100.0 * worst.0,
        100.0 * worst.1
    );
    let predicted = (0.5e-3 / td, 0.5e-3 * (1.0 / td + 1.0 / tc));
    assert!(
        worst.0 < 1.05 * predicted.0 && worst.1 < 1.05 * predicted.1,
        "against the solutions: {worst:?}, first order {predicted:?}"
    );
    assert!(last < a * td * 1.003, "the terminal velocity bounds the rise: {last} m/s");
    assert!(last_c < 0.6 * peak, "cooling smoke slows down: peak {peak}, at 1.5 s {last_c} m/s");
}

/// Smoke on its own substeps (`time_step.subcycle = "smoke"`): with no other moving phase the step is the
/// policy's 8 ms cap, and the smoke's stages run in substeps of its own CFL limit, cfl spacing / |v| = 0.51 ms
/// at the terminal velocity of the test above (cfl 0.05, 2 cm). The drag's first-order error then follows the
/// substep, not the step: the velocity over the solution by dt_sub / (2 t_d) = 0.128 %, where 8 ms steps would
/// give 2.0 % (a step's substeps are that limit but for the last two, which share what is left evenly, and the
/// speed, so the limit, rose before; the band is 0.9-1.05 of the prediction). Each step's substeps cover it exactly: the clock lands
/// on the end after 1.5 s / 8 ms steps.
#[test]
fn subcycled_smoke_takes_the_substeps_of_its_own_speed() {
    let (a, td) = (f64::from(G), 0.2);
    let (cfl, spacing) = (0.05, 0.02);
    let (run, substeps) = lone_smoke_stepped(
        600.0,
        "cooling_time_s = inf\ndrag_time_s = 0.2",
        1.5,
        r#"{ policy = "cfl", cfl = 0.05, min_dt_s = 1e-5, max_dt_s = 0.008, subcycle = "smoke" }"#,
    );
    assert_eq!(run.len(), 188, "1.5 s in steps of the 8 ms cap (the last one shortened to land)");
    assert!((run.last().expect("steps").0 - 1.5).abs() < 1e-9);
    let (t_end, v_end, _) = *run.last().expect("steps");
    let sub_end = cfl * spacing / v_end;
    let last = *substeps.last().expect("steps");
    // The last full step (the two after it share the 12 ms left) is 8 ms in ceil(8 / 0.51) = 16 substeps.
    let full = substeps[substeps.len() - 3];
    assert_eq!(full, (0.008 / sub_end).ceil() as u32, "substeps of a full step at {v_end} m/s");
    assert!(substeps[0] >= 1 && last >= 1);
    // Against the solution at that time, A t_d (1 - e^(-t / t_d)); in steps of dt the scheme gives it times
    // dt / (t_d (1 - e^(-dt / t_d))) at every step, about 1 + dt / (2 t_d).
    let measured = v_end / (a * td * (1.0 - (-t_end / td).exp())) - 1.0;
    let predicted = sub_end / (td * (1.0 - (-sub_end / td).exp())) - 1.0;
    eprintln!(
        "subcycled lone smoke: {full} substeps a step at the end, terminal {v_end:.5} m/s, {:.4} % over A t_d \
         (predicted {:.4} %; one 8 ms step: {:.2} %)",
        100.0 * measured,
        100.0 * predicted,
        100.0 * 0.008 / (2.0 * td)
    );
    assert!(
        measured > 0.9 * predicted && measured < 1.05 * predicted,
        "terminal velocity {v_end} m/s: {measured} over A t_d, predicted {predicted} for its substeps"
    );
}

/// Smoke colder than the air sinks (Boussinesq), and a `collision` stage with `phase = "smoke"` keeps it out of
/// the ground: a puff at 200 K falls 0.15 m onto a plane (face at y = 0); with the collision every particle
/// centre ends at least half a spacing above the face, less 1 % of a spacing (the collision's r0 from the
/// first wall layer, which sits half a spacing behind the face), and it has spread sideways; without the
/// stage the same puff falls through the plane.
#[test]
fn cold_smoke_sinks_and_the_ground_stops_it() {
    let ground =
        "\n[[block]]\ntype = \"boundary_plane\"\npoint_m = [0.0, -0.15, 0.0]\nnormal = [0.0, 1.0, 0.0]\nsize_m = 1.6\n";
    let collide = "\n[[stage]]\ntype = \"collision\"\nphase = \"smoke\"\n";
    let lowest = |with_collision: bool| {
        let text =
            puff_text(1.2, 200.0, "vorticity_epsilon = 0.0", ground, 1.0) + if with_collision { collide } else { "" };
        let text = text
            .replace("pairs = [[\"smoke\", \"smoke\"]]", "pairs = [[\"smoke\", \"smoke\"], [\"smoke\", \"boundary\"]]");
        let input = PipelineInput::Text { name: "sink.toml".into(), text };
        let mut p = volcano_run::build(&input, Some(2)).expect("build").0;
        run(&mut p);
        let (x, _) = smoke(&p);
        let low = x.iter().map(|v| v.y).fold(f32::INFINITY, f32::min);
        let wide = x.iter().map(|v| v.x.abs()).fold(0.0f32, f32::max);
        (low + 0.15, wide)
    };
    let (through, _) = lowest(false);
    let (low, wide) = lowest(true);
    eprintln!(
        "cold smoke: lowest centre {low:.4} m above the face with the collision (wide {wide:.3} m), {through:.4} m without"
    );
    assert!(through < -0.1, "without the collision the smoke falls through the ground: {through} m");
    assert!(low > 0.5 * 0.02 * 0.99, "the ground holds the smoke: lowest centre {low} m above its face");
    assert!(wide > 0.15, "it spreads over the ground: {wide} m");
}
