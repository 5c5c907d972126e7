//! Solidification and melting (Algorithm 1 driven by heat conduction, eq 4-5): a hot layer cooled from below,
//! whose solid front follows the conduction solution and advances like sqrt(t); solid particles that stop
//! moving while the fluid flows; a solid block that melts again next to hot lava.

use crate::common;

use common::*;
use volcano_core::{Phase, Pipeline, attrs};
use volcano_run::PipelineInput;

const T_PLATE: f64 = 800.0;
const T_LAVA: f64 = 1400.0;
const T_SOLIDIFY: f64 = 1100.0;
const T_MELT: f64 = 1250.0;
const K_LIQUID: f64 = 1e-3;
const SPACING: f64 = 0.01;
/// The central column of the cooled layer (0.1 m from its free sides) as a probe's region.
const COLUMN: &str = "region_min_m = [0.1, -1.0, 0.1]\nregion_max_m = [0.2, 1.0, 0.2]";

fn build(text: String) -> Pipeline {
    let input = PipelineInput::Text { name: "solidification.toml".into(), text };
    volcano_run::build(&input, Some(2)).expect("build").0
}

/// A lava layer 0.3 x 0.15 x 0.3 m at T_LAVA on a plate at T_PLATE (two boundary layers below y = 0, fixed
/// temperature); static particles: heat conduction and state transition only.
fn cooled_layer(k_solid: f64) -> Pipeline {
    build(format!(
        r#"
[scene]
domain_min_m = [-0.2, -0.1, -0.2]
domain_max_m = [0.5, 0.3, 0.5]
spacing_m = {SPACING}
gravity_m_s2 = [0.0, 0.0, 0.0]
end_time_s = 4.0
output_every_s = 1.0
time_step = {{ policy = "fixed", dt_s = 0.01 }}

[[block]]
type = "fluid_box"
min_m = [0.0, 0.0, 0.0]
max_m = [0.3, 0.15, 0.3]
temperature_k = {T_LAVA}

[[block]]
type = "boundary_plane"
point_m = [0.15, 0.0, 0.15]
normal = [0.0, 1.0, 0.0]
size_m = 0.5
temperature_k = {T_PLATE}

[[stage]]
type = "neighbor_search"

[[stage]]
type = "boundary_volume"

[[stage]]
type = "state_transition"
solidify_k = {T_SOLIDIFY}
melt_k = {T_MELT}
liquid_conductivity_m2_s = {K_LIQUID}
solid_conductivity_m2_s = {k_solid}

[[stage]]
type = "heat"
mountain_conductivity_m2_s = {k_solid}

# The checks below as probes of the central column: its solidus crossing, its layer profile and count.
[[stage]]
type = "probe"
stat = "front_m"
measure = "crossing"
value = {T_SOLIDIFY}
{COLUMN}

[[stage]]
type = "probe"
name = "column_profile"
stat = "column_k"
measure = "profile"
bins = 15
{COLUMN}

[[stage]]
type = "probe"
name = "column_count"
stat = "column_particles"
measure = "count"
{COLUMN}
"#
    ))
}

/// The central column (0.1 m from the layer's free sides): per layer, (y, mean T, all solid, any solid).
fn column(p: &Pipeline) -> Vec<(f64, f64, bool, bool)> {
    let lava = p.store().phase(Phase::Lava);
    let x = lava.vec3("position").expect("x");
    let t = lava.f32("temperature").expect("T");
    let s = lava.u8("state").expect("state");
    let mut layers = vec![(0.0f64, 0usize, true, false); 15];
    for ((x, t), s) in x.iter().zip(t).zip(s) {
        if (f64::from(x.x) - 0.15).abs() < 0.05 && (f64::from(x.z) - 0.15).abs() < 0.05 {
            let k = (f64::from(x.y) / SPACING).floor() as usize;
            let solid = attrs::is_solid(*s);
            layers[k] = (layers[k].0 + f64::from(*t), layers[k].1 + 1, layers[k].2 && solid, layers[k].3 || solid);
        }
    }
    layers.iter().enumerate().map(|(k, l)| ((k as f64 + 0.5) * SPACING, l.0 / l.1 as f64, l.2, l.3)).collect()
}

/// Where the column crosses T_solidify (linear between layers), m; and checks that the state agrees: every
/// layer colder than T_solidify is solid, every layer hotter than T_melt (never cooled into the band) fluid.
fn front(p: &Pipeline) -> f64 {
    let c = column(p);
    for (y, t, all_solid, any_solid) in &c {
        if *t < T_SOLIDIFY - 1.0 {
            assert!(*all_solid, "layer at y = {y} m is at {t} K but not all solid");
        }
        if *t > T_MELT {
            assert!(!*any_solid, "layer at y = {y} m is at {t} K but holds solid particles");
        }
    }
    let k = c.iter().position(|l| l.1 > T_SOLIDIFY).expect("a fluid part is left");
    assert!(k > 0, "the bottom layer must have solidified");
    let ((y0, t0, ..), (y1, t1, ..)) = (c[k - 1], c[k]);
    y0 + (T_SOLIDIFY - t0) / (t1 - t0) * (y1 - y0)
}

/// [`front`], after checking that the pipeline's probes of the column (`probe` stages) log what this file
/// computes by hand: the crossing within 1e-7 m (the probe's bin is the f32 spacing, 2.2e-8 short of 0.01 m),
/// every layer's mean temperature within 1e-9 K, the count exactly.
fn front_checked_by_probes(p: &mut Pipeline) -> f64 {
    let want = front(p);
    let stats = p.stats().expect("stats").extra;
    let got = stats["front_m"];
    assert!((got - want).abs() < 1e-7, "probe crossing {got} m, by hand {want} m");
    for (k, (_, t, ..)) in column(p).iter().enumerate() {
        let probe = stats[&format!("column_k.{k}")];
        assert!((probe - t).abs() < 1e-9, "layer {k}: probe {probe} K, by hand {t} K");
    }
    assert_eq!(stats["column_particles"], 1500.0, "the column holds 10 x 10 x 15 particles");
    want
}

/// Runs `p` to its end and samples `f` at every whole second (after the first half second): (t, f).
fn each_second(mut p: Pipeline, f: impl Fn(&mut Pipeline) -> f64) -> Vec<(f64, f64)> {
    let mut samples = Vec::new();
    while !p.finished() {
        p.step().expect("step");
        let t = p.time_s();
        if (t + 1e-9).fract() < 0.01 && t > 0.5 {
            samples.push((t, f(&mut p)));
        }
    }
    samples
}

fn erf_inverse(v: f64) -> f64 {
    // Bisection on the series erf of the common helpers: plenty for a test constant.
    let (mut lo, mut hi) = (0.0, 3.0);
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if erf(mid) < v { lo = mid } else { hi = mid }
    }
    0.5 * (lo + hi)
}

/// With one diffusivity for both states the front is the T_solidify isotherm of the conduction solution of a
/// half-space on a plate, T = T_p + (T_l - T_p) erf(y' / (2 sqrt(k t))), at y' = 2 eta sqrt(k t) with
/// erf(eta) = (T_s - T_p) / (T_l - T_p); y' is measured from the plate's face, y = 0, where the fixed plate's
/// temperature holds (heat's face factor, `kernel::WallFace`). Measured: 0.3, 0.2, 0.2 and 1.5 % ahead of the
/// solution at 1, 2, 3 and 4 s (at 4 s the layer's insulated top, 2.4 diffusion lengths up, starts to keep the
/// heat in); band 2 % of the front's distance. With the plate's temperature on its first particle layer, half
/// a spacing behind the face (heat before the face factor), the front lags by 12.4 % at this spacing. With a solid diffusivity half the liquid's, the problem is still self-similar (k depends
/// on T alone), so the front still goes like sqrt(t): the fitted exponent is 0.5 within 0.03; and it is
/// slower, since the crust conducts less.
#[test]
fn solid_front_advances_like_sqrt_t() {
    let eta = erf_inverse((T_SOLIDIFY - T_PLATE) / (T_LAVA - T_PLATE));
    for (k_solid, analytic) in [(K_LIQUID, true), (0.5 * K_LIQUID, false)] {
        let samples = each_second(cooled_layer(k_solid), front_checked_by_probes);
        assert_eq!(samples.len(), 4, "samples at 1..4 s: {samples:?}");
        if analytic {
            for (t, yf) in &samples {
                let want = 2.0 * eta * (K_LIQUID * t).sqrt();
                eprintln!("front at {t:.1} s: {yf:.4} m, conduction solution {want:.4} m");
                assert!((yf - want).abs() / want < 0.02, "front {yf} m vs {want} m at {t} s");
            }
        }
        let logs: Vec<(f64, f64)> = samples.iter().map(|(t, y)| (t.ln(), y.ln())).collect();
        let slope = fitted_slope(&logs);
        eprintln!("k_solid {k_solid}: front exponent {slope:.3}, front at 4 s {:.4} m", samples[3].1);
        assert!((slope - 0.5).abs() < 0.03, "front exponent {slope}");
        if !analytic {
            assert!(samples[3].1 < 2.0 * eta * (K_LIQUID * 4.0).sqrt(), "a less conductive crust is slower");
        }
    }
}

/// The crystallised thickness of the central column, m from the plate's face: the sum over its layers of a
/// spacing times the crystal fraction 1 - phi(T) of the layer's mean temperature (phi linear over
/// `solidus..liquidus`). The enthalpy method's front: a layer in the band holds its temperature while it releases
/// its latent heat, so an isotherm interpolated between layers moves in steps, the crystal it leaves does not.
fn crystal_thickness(p: &Pipeline, solidus: f64, liquidus: f64) -> f64 {
    column(p).iter().map(|(_, t, ..)| SPACING * (1.0 - ((t - solidus) / (liquidus - solidus)).clamp(0.0, 1.0))).sum()
}

/// The Stefan problem (`pipelines/stefan.toml`): with latent heat (L / c = 333 K released over 1170-1180 K)
/// the crystallised thickness is the front of Neumann's two-phase similarity solution X = 2 lambda sqrt(k t),
/// lambda = 0.46040 from the transcendental equation (St_s = 1.125, St_l = 0.675; solved by bisection here).
/// Measured from the plate's face: +2.52, -2.91, -1.03, +1.13 % at 1, 2, 3, 4 s. The enthalpy method's front
/// advances a layer at a time (a layer in the band holds its temperature while it crystallises), so the
/// deviation swings either way as the front crosses a layer (2.9 % of X at 2 s is 1.2 mm, an eighth of a
/// spacing); band 4 %. Without latent heat (the same file, its `latent_heat` line
/// removed) the front runs to 0.0800 m at 4 s (the conduction solution's 1175 K isotherm: 0.0793 m), 36 %
/// further: the test asks for 25 %.
#[test]
fn a_front_with_latent_heat_follows_the_stefan_solution() {
    let text = std::fs::read_to_string(repo().join("pipelines/stefan.toml")).expect("stefan.toml");
    let (t_w, t_m, t_l, stefan_k) = (800.0, 1175.0, 1400.0, 4e5 / 1200.0);
    let (st_s, st_l) = ((t_m - t_w) / stefan_k, (t_l - t_m) / stefan_k);
    let f = |l: f64| {
        st_s / ((l * l).exp() * erf(l)) - st_l / ((l * l).exp() * (1.0 - erf(l))) - l * std::f64::consts::PI.sqrt()
    };
    let (mut lo, mut hi) = (1e-6, 3.0);
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if f(mid) > 0.0 { lo = mid } else { hi = mid }
    }
    let lambda = 0.5 * (lo + hi);
    assert!((lambda - 0.460405).abs() < 1e-5, "lambda {lambda}");
    let without: String = text.lines().filter(|l| !l.starts_with("latent_heat")).collect::<Vec<_>>().join("\n");
    assert_ne!(without.len(), text.len(), "stefan.toml has a latent_heat line");
    let mut fronts = Vec::new();
    for text in [text, without] {
        let at = each_second(build(text), |p| crystal_thickness(p, 1170.0, 1180.0));
        assert_eq!(at.len(), 4, "samples at 1..4 s: {at:?}");
        fronts.push(at);
    }
    for (t, x) in &fronts[0] {
        let want = 2.0 * lambda * (K_LIQUID * t).sqrt();
        eprintln!(
            "Stefan front at {t:.1} s: {x:.4} m, similarity solution {want:.4} m ({:+.2} %)",
            100.0 * (x / want - 1.0)
        );
        assert!((x / want - 1.0).abs() < 0.04, "front {x} m vs {want} m at {t} s");
    }
    let (with, without) = (fronts[0][3].1, fronts[1][3].1);
    eprintln!("front at 4 s: {with:.4} m with latent heat, {without:.4} m without");
    assert!(without > 1.25 * with, "latent heat holds the front back: {with} m against {without} m");
}

/// Lava flowing over a cold floor (PCISPH and collision with solid lava as a boundary, gravity): particles that
/// have solidified stay exactly where they are, with zero velocity, step after step, while the fluid above them
/// still moves.
#[test]
fn solid_particles_stop_moving_while_fluid_flows() {
    let mut p = build(format!(
        r#"
[scene]
domain_min_m = [-0.1, -0.1, -0.1]
domain_max_m = [0.5, 0.4, 0.2]
spacing_m = 0.02
end_time_s = 0.6
output_every_s = 0.1
time_step = {{ policy = "cfl", cfl = 0.4, min_dt_s = 1e-5, max_dt_s = 2e-3 }}

[[block]]
type = "fluid_box"
min_m = [0.0, 0.0, 0.0]
max_m = [0.16, 0.16, 0.1]
temperature_k = {T_LAVA}

[[block]]
type = "boundary_box"
min_m = [0.0, 0.0, 0.0]
max_m = [0.4, 0.3, 0.1]
temperature_k = 300.0

[[stage]]
type = "neighbor_search"

[[stage]]
type = "boundary_volume"

[[stage]]
type = "state_transition"
solidify_k = {T_SOLIDIFY}
melt_k = {T_MELT}
liquid_conductivity_m2_s = 0.02
solid_conductivity_m2_s = 0.02

[[stage]]
type = "heat"
method = "implicit"
mountain_conductivity_m2_s = 0.02

[[stage]]
type = "gravity"

[[stage]]
type = "pcisph"
kinematic_viscosity_m2_s = 0.01
solid_lava = true

[[stage]]
type = "symplectic_euler"
skip_solid = true

[[stage]]
type = "collision"
solid_lava = true
"#
    ));
    let mut prev: Option<(Vec<glam::Vec3A>, Vec<u8>)> = None;
    let (mut checked, mut fluid_moving) = (0usize, 0usize);
    while !p.finished() {
        p.step().expect("step");
        let lava = p.store().phase(Phase::Lava);
        let x = lava.vec3("position").expect("x").to_vec();
        let v = lava.vec3("velocity").expect("v");
        let s = lava.u8("state").expect("state").to_vec();
        if let Some((x0, s0)) = &prev {
            for i in 0..x.len() {
                if attrs::is_solid(s0[i]) && attrs::is_solid(s[i]) {
                    assert_eq!(x[i], x0[i], "solid particle {i} moved");
                    assert_eq!(v[i], glam::Vec3A::ZERO, "solid particle {i} has a velocity");
                    checked += 1;
                } else if !attrs::is_solid(s[i]) && v[i].length() > 0.05 {
                    fluid_moving += 1;
                }
            }
        }
        prev = Some((x, s));
    }
    let solid = prev.expect("steps").1.iter().filter(|s| attrs::is_solid(**s)).count();
    eprintln!("solid at the end: {solid}; solid particle-steps checked {checked}, moving fluid {fluid_moving}");
    assert!(solid > 20 && checked > 1000, "the floor crust formed: {solid} solid, {checked} checks");
    assert!(fluid_moving > 1000, "the fluid still flowed: {fluid_moving}");
}

/// A solid block (1000 K, below T_solidify, so solid from the first step) against hot lava (1600 K): the
/// contact region heats past T_melt and melts again, counted by the stage; block particles that warm into
/// the band but not to T_melt stay solid (the hysteresis of Algorithm 1). Measured after 3 s: 200 block
/// particles (two layers) melted again, 500 hold solid in the band.
#[test]
fn solid_lava_melts_again_next_to_hot_lava() {
    let mut p = build(format!(
        r#"
[scene]
domain_min_m = [-0.3, -0.1, -0.1]
domain_max_m = [0.3, 0.2, 0.2]
spacing_m = {SPACING}
gravity_m_s2 = [0.0, 0.0, 0.0]
end_time_s = 3.0
output_every_s = 1.0
time_step = {{ policy = "fixed", dt_s = 0.01 }}

[[block]]
type = "fluid_box"
min_m = [-0.2, 0.0, 0.0]
max_m = [0.0, 0.1, 0.1]
temperature_k = 1000.0

[[block]]
type = "fluid_box"
min_m = [0.0, 0.0, 0.0]
max_m = [0.2, 0.1, 0.1]
temperature_k = 1600.0

[[stage]]
type = "neighbor_search"
pairs = [["lava", "lava"]]

[[stage]]
type = "state_transition"
solidify_k = {T_SOLIDIFY}
melt_k = {T_MELT}
liquid_conductivity_m2_s = {K_LIQUID}
solid_conductivity_m2_s = {K_LIQUID}

[[stage]]
type = "heat"
mountain = "insulated"
"#
    ));
    let rec = p.step().expect("first step");
    let tr = &rec.stages.iter().find(|s| s.name == "state_transition").expect("transition").report;
    assert_eq!(tr.counters["solid"], 2000.0, "the cold block (20 x 10 x 10) is solid from the start");
    assert_eq!(tr.counters["solidified"], 2000.0);
    assert_eq!(tr.counters["fluid"], 2000.0);
    let mut melted = 0.0;
    while !p.finished() {
        let rec = p.step().expect("step");
        let tr = &rec.stages.iter().find(|s| s.name == "state_transition").expect("transition").report;
        melted += tr.counters["melted"];
        let c = &tr.counters;
        assert_eq!(c["fluid"] + c["intermediate"] + c["solid"], 4000.0, "the counts cover every particle");
    }
    let lava = p.store().phase(Phase::Lava);
    let (x, t, s) =
        (lava.vec3("position").expect("x"), lava.f32("temperature").expect("T"), lava.u8("state").expect("s"));
    let (mut remelted, mut held) = (0, 0);
    for i in 0..x.len() {
        if x[i].x < 0.0 {
            let (ti, solid) = (f64::from(t[i]), attrs::is_solid(s[i]));
            if ti >= T_MELT {
                assert!(!solid, "block particle at {ti} K must have melted");
                remelted += 1;
            } else {
                // Below T_melt a block particle never melted: it is still solid, in the band or not.
                assert!(solid, "block particle at {ti} K (below T_melt) must still be solid");
                held += usize::from(ti > T_SOLIDIFY);
            }
        }
    }
    eprintln!("remelted {remelted} block particles (melt events {melted}), {held} held solid in the band");
    // The frame statistics carry the same three counts.
    let band = t.iter().filter(|v| f64::from(**v) > T_SOLIDIFY && f64::from(**v) < T_MELT).count() as f64;
    let stats = p.stats().expect("statistics");
    assert_eq!(stats.extra["lava_intermediate"], band);
    assert_eq!(stats.extra["lava_fluid"] + stats.extra["lava_intermediate"] + stats.extra["lava_solid"], 4000.0);
    assert!(remelted >= 100 && melted >= remelted as f64, "a real remelting: {remelted}");
    assert!(held >= 100, "the hysteresis keeps band particles solid: {held}");
}
