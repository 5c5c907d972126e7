//! Viscous flow against analytic solutions: plane Poiseuille flow between no-slip plates, explicit and
//! implicit, and the explicit limit detected where the implicit form carries on.

use crate::common;

use volcano_core::{Phase, Pipeline, RunError, StageError};
use volcano_run::PipelineInput;

const SPACING: f64 = 0.01;
/// Channel: 8 layers between the plates.
const H: f64 = 0.08;
/// Body force along x, m/s^2.
const G: f64 = 10.0;
/// Dynamic viscosity, Pa*s (nu = 0.1 m^2/s at rho0 = 1000).
const MU: f64 = 100.0;
const NU: f64 = MU / 1000.0;
/// Two viscous times H^2 / nu: the slowest mode of the start-up has decayed by exp(-2 pi^2) = 3e-9.
const END_S: f64 = 2.0 * H * H / NU;

/// The `[scene]` of the channel tests: the domain up to `max_x_m` along the flow, the body force G along x,
/// fixed steps of `dt` up to `end_s`.
fn scene(max_x_m: f64, end_s: f64, dt: f64) -> String {
    scene_at(SPACING, max_x_m, end_s, dt)
}

/// [`scene`] at another spacing.
fn scene_at(spacing: f64, max_x_m: f64, end_s: f64, dt: f64) -> String {
    format!(
        r#"
[scene]
domain_min_m = [-0.2, -0.1, -0.2]
domain_max_m = [{max_x_m}, 0.2, 0.9]
spacing_m = {spacing}
gravity_m_s2 = [{G}, 0.0, 0.0]
end_time_s = {end_s}
output_every_s = 1.0
time_step = {{ policy = "fixed", dt_s = {dt} }}
"#
    )
}

/// A slab of lava 0.4 x H x 0.4 m between two plates (boundary layers below y = 0 and above y = H), driven
/// along x by a body force; viscosity, gravity and integration only. A pure shear flow compresses nothing, so
/// no pressure solver is needed and the particles stay in their layers.
fn channel(dt: f64, end_s: f64, viscosity: &str) -> Pipeline {
    channel_with(dt, end_s, viscosity, false)
}

/// The channel; with `solid_lid` its upper plate is three layers of solid lava (a slab at 500 K above the
/// fluid at 1400 K, made solid by `state_transition`, held still by the integrator) instead of boundary
/// particles.
fn channel_with(dt: f64, end_s: f64, viscosity: &str, solid_lid: bool) -> Pipeline {
    let lid = if solid_lid {
        format!(
            r#"
[[block]]
type = "fluid_box"
min_m = [0.0, {H}, 0.0]
max_m = [0.6, {top}, 0.6]
temperature_k = 500.0

[[stage]]
type = "state_transition"
solidify_k = 1000.0
melt_k = 1150.0
liquid_conductivity_m2_s = 1e-6
solid_conductivity_m2_s = 1e-6
"#,
            top = H + 3.0 * SPACING
        )
    } else {
        format!(
            r#"
[[block]]
type = "boundary_plane"
point_m = [0.3, {H}, 0.3]
normal = [0.0, -1.0, 0.0]
size_m = 0.8
"#
        )
    };
    let fluid_t = if solid_lid { "temperature_k = 1400.0" } else { "" };
    let integrate = if solid_lid { "skip_solid = true" } else { "" };
    let text = format!(
        r#"{scene}
[[block]]
type = "fluid_box"
min_m = [0.0, 0.0, 0.0]
max_m = [0.6, {H}, 0.6]
{fluid_t}

[[block]]
type = "boundary_plane"
point_m = [0.3, 0.0, 0.3]
normal = [0.0, 1.0, 0.0]
size_m = 0.8
{lid}

[[stage]]
type = "neighbor_search"

[[stage]]
type = "boundary_volume"

[[stage]]
type = "gravity"

[[stage]]
type = "viscosity"
viscosity_pa_s = {MU}
{viscosity}

[[stage]]
type = "symplectic_euler"
{integrate}
"#,
        scene = scene(0.9, end_s, dt)
    );
    let input = PipelineInput::Text { name: "channel.toml".into(), text };
    volcano_run::build(&input, Some(2)).expect("build").0
}

fn run_to_end(p: &mut Pipeline) -> Result<(), RunError> {
    while !p.finished() {
        p.step()?;
    }
    Ok(())
}

/// Steady plane Poiseuille flow u(y) = g / (2 nu) y (H - y) with the no-slip planes at the plates' faces,
/// y = 0 and y = H (the walls' face correction; see the viscosity stage's documentation).
fn poiseuille(y: f64) -> f64 {
    G / (2.0 * NU) * y * (H - y)
}

/// Largest deviation of the layer-mean velocity from Poiseuille's, relative to the centre-line velocity, over
/// the central columns (0.1 m from the slab's free ends and sides, beyond the sqrt(2) H that their deficient
/// neighbourhoods' influence spreads in two viscous times).
fn profile_error(p: &Pipeline) -> f64 {
    layer_deviation(p, poiseuille, poiseuille(0.5 * H), "Poiseuille")
}

/// Largest deviation of the fluid's layer-mean velocity from `profile(y)`, relative to `u_ref`, over the central
/// columns of the fluid (its particles with 0 < y < H, not a solid lid or bed: those within 0.05 m of their mean
/// x and of the slab's middle z).
fn layer_deviation(p: &Pipeline, profile: impl Fn(f64) -> f64, u_ref: f64, name: &str) -> f64 {
    let s = f64::from(p.scene().spacing_m);
    let n = (H / s).round() as usize;
    let lava = p.store().phase(Phase::Lava);
    let (x, v) = (lava.vec3("position").expect("x"), lava.vec3("velocity").expect("v"));
    let fluid: Vec<usize> = (0..x.len()).filter(|&i| x[i].y > 0.0 && f64::from(x[i].y) < H).collect();
    let x_mean = fluid.iter().map(|&i| f64::from(x[i].x)).sum::<f64>() / fluid.len() as f64;
    let mut layers = vec![(0.0f64, 0usize); n];
    for &i in &fluid {
        if (f64::from(x[i].x) - x_mean).abs() < 0.05 && (f64::from(x[i].z) - 0.3).abs() < 0.05 {
            let k = ((f64::from(x[i].y) / s).floor() as usize).min(n - 1);
            layers[k].0 += f64::from(v[i].x);
            layers[k].1 += 1;
        }
    }
    let mut worst = 0.0f64;
    for (k, (sum, count)) in layers.iter().enumerate() {
        assert!(*count > 0, "layer {k} has no central particles");
        let y = (k as f64 + 0.5) * s;
        let u = sum / *count as f64;
        eprintln!("  y = {y:.4} m: u = {u:.5} m/s, {name} {:.5} m/s", profile(y));
        worst = worst.max((u - profile(y)).abs() / u_ref);
    }
    worst
}

/// Explicit viscosity at half its limit reaches the Poiseuille profile with the no-slip planes on the plates'
/// faces: measured 2.47 % above it. 1.56 % of it is the face condition's own truncation at 8 layers: the
/// three-point stencil with the mirrored wall value (v_b = -v_1) solved exactly gives a centre line 1.56 % fast
/// and falls as s^2 (0.39 % at 16 layers); the rest, about 0.9 %, is the layers sliding past each other (by up to
/// half a spacing here), which changes their registration and with it the kernel sums between neighbouring
/// layers (enlarging the slab from 0.4 to 0.6 m changed it by 0.1 %, so the free ends are not the cause).
/// Band: 2.8 %. With the no-slip plane on the first wall layers, half a spacing behind the faces (the walls
/// before the face correction), the centre line runs (9/8)^2 - 1 = 27 % fast; without the lattice normalisation
/// of the Laplacian's weight (`kernel::DiffusionWeight`) the drag is 0.85 % short as well.
#[test]
fn plane_poiseuille_flow_explicit() {
    let mut p = channel(1.2e-4, END_S, "method = \"explicit\"");
    run_to_end(&mut p).expect("run");
    let err = profile_error(&p);
    eprintln!("Poiseuille, explicit: max deviation {:.2} % of the centre-line velocity", 100.0 * err);
    assert!(err < 0.028, "explicit Poiseuille profile off by {err}");
}

/// The explicit viscosity's stability limit in the channel, from the stage's own report of one step.
fn explicit_limit() -> f64 {
    let mut probe = channel(1e-4, 1e-4, "method = \"explicit\"");
    let rec = probe.step().expect("step");
    rec.stages.iter().find(|r| r.name == "viscosity").expect("viscosity").report.counters["explicit_dt_limit_s"]
}

/// Past its limit the explicit form stops as unstable and names the limit; the implicit form runs the same
/// flow at 10 times that limit and reaches the same steady profile.
#[test]
fn explicit_viscosity_fails_where_implicit_carries_on() {
    let limit = explicit_limit();
    eprintln!("viscosity: explicit limit {limit:.3e} s = {:.4} s^2 / nu", limit * NU / (SPACING * SPACING));
    let big = 10.0 * limit;
    let mut ex = channel(big, END_S, "method = \"explicit\"");
    match run_to_end(&mut ex) {
        Err(RunError::Stage { source: StageError::Unstable { reason, .. }, .. }) => {
            assert!(reason.contains("implicit") && reason.contains("stable up to"), "{reason}")
        }
        other => panic!("explicit viscosity past its limit must stop as unstable, got {other:?}"),
    }
    let mut im = channel(big, END_S, "method = \"implicit\"\ntolerance_m_s = 1e-6");
    let mut iterations = Vec::new();
    while !im.finished() {
        let rec = im.step().expect("implicit step");
        iterations.push(rec.stages.iter().find(|r| r.name == "viscosity").expect("v").report.iterations.expect("it"));
    }
    let err = profile_error(&im);
    eprintln!(
        "Poiseuille, implicit at dt = {big:.2e} s: max deviation {:.2} %, {}..{} iterations per step",
        100.0 * err,
        iterations.iter().min().expect("steps"),
        iterations.iter().max().expect("steps")
    );
    assert!(err < 0.028, "implicit Poiseuille profile off by {err}");
}

/// Solid lava is a no-slip wall at rest (`solid_lava` in the viscosity): with the channel's upper plate made
/// of three layers of solid lava instead of boundary particles, the implicit solve reaches the same Poiseuille
/// profile with the lid's no-slip plane on its face, y = H (the pair coefficient of a solid neighbour, with the
/// infinite-viscosity pair mean 2 mu_i, equals a lattice wall particle's with its face factor 2). Band: 2.8 %,
/// the boundary plates' band above. Without `solid_lava` the solid lid is an unknown of the solve: it is pulled
/// along within every step (and only stopped by the integrator after it), so the fluid under it runs faster
/// than Poiseuille's. Measured: 2.45 % with `solid_lava` (the plates' figure), 82 % without (the test asks for
/// over twice the first).
#[test]
fn solid_lava_is_a_no_slip_wall_for_the_viscous_solve() {
    let dt = 2e-3;
    let mut errors = Vec::new();
    for solid in [true, false] {
        let mut p = channel_with(
            dt,
            END_S,
            &format!("method = \"implicit\"\ntolerance_m_s = 1e-6\nsolid_lava = {solid}"),
            true,
        );
        run_to_end(&mut p).expect("run");
        let lava = p.store().phase(Phase::Lava);
        let (x, v) = (lava.vec3("position").expect("x"), lava.vec3("velocity").expect("v"));
        let lid_speed =
            x.iter().zip(v).filter(|(p, _)| f64::from(p.y) > H).map(|(_, v)| v.length()).fold(0.0f32, f32::max);
        assert_eq!(lid_speed, 0.0, "the solid lid must stay still");
        let err = profile_error(&p);
        eprintln!("Poiseuille under a solid lid, solid_lava = {solid}: max deviation {:.2} %", 100.0 * err);
        errors.push(err);
    }
    assert!(errors[0] < 0.028, "Poiseuille profile under a solid lid off by {}", errors[0]);
    assert!(errors[1] > 2.0 * errors[0], "without solid_lava the lid should drag the flow: {errors:?}");
}

/// `method = "auto"` takes the explicit step within the explicit limit and the implicit one past it: bit for bit
/// the velocities of the explicit run at half the limit and of the implicit run at ten times it, with its
/// `implicit` counter saying which it took.
#[test]
fn auto_viscosity_is_explicit_within_the_limit_and_implicit_past_it() {
    let limit = explicit_limit();
    let velocities = |p: &Pipeline| p.store().phase(Phase::Lava).vec3("velocity").expect("v").to_vec();
    for (dt, method, implicit) in [(0.5 * limit, "explicit", 0.0), (10.0 * limit, "implicit", 1.0)] {
        let end = 20.0 * dt;
        let mut reference = channel(dt, end, &format!("method = \"{method}\""));
        run_to_end(&mut reference).expect("reference");
        let mut auto = channel(dt, end, "method = \"auto\"");
        while !auto.finished() {
            let rec = auto.step().expect("auto step");
            let report = &rec.stages.iter().find(|r| r.name == "viscosity").expect("viscosity").report;
            assert_eq!(report.counters["implicit"], implicit, "auto at dt = {dt:.2e} s took the wrong integration");
        }
        assert_eq!(velocities(&auto), velocities(&reference), "auto at dt = {dt:.2e} s differs from {method}");
    }
}

/// A film flowing over solid lava: 8 fluid layers (1400 K) on a bed of three layers of solid lava (500 K, made
/// solid by `state_transition`, held still by the integrator), no wall particles at all and a free upper
/// surface, driven along x by the body force. The steady profile is half Poiseuille's,
/// u(y) = g / (2 nu) y (2 H - y), with the crust as the wall: the no-slip plane on the crust's face, y = 0
/// (midway between the solid and the fluid layers, as on the boundary plates' faces) and the stress-free plane at
/// the film's face, y = H (the top layer has no neighbours above, so no flux crosses the midpoint to the missing
/// layer). Eight viscous
/// times H^2 / nu in 4 ms steps (backward Euler's steady state does not depend on the step): the film's
/// slowest start-up mode, pi^2 nu / (4 H'^2) = 34 / s, has then decayed by 0.88 a step to 1e-7.
fn film_over_crust(solid_lava: bool) -> Pipeline {
    let end_s = 8.0 * H * H / NU;
    let text = format!(
        r#"{scene}
[[block]]
type = "fluid_box"
min_m = [0.0, 0.0, 0.0]
max_m = [0.6, {H}, 0.6]
temperature_k = 1400.0

[[block]]
type = "fluid_box"
min_m = [-0.1, -0.03, 0.0]
max_m = [1.3, 0.0, 0.6]
temperature_k = 500.0

[[stage]]
type = "neighbor_search"
pairs = [["lava", "lava"]]

[[stage]]
type = "state_transition"
solidify_k = 1000.0
melt_k = 1150.0
liquid_conductivity_m2_s = 1e-6
solid_conductivity_m2_s = 1e-6

[[stage]]
type = "gravity"

[[stage]]
type = "viscosity"
viscosity_pa_s = {MU}
method = "implicit"
tolerance_m_s = 1e-6
solid_lava = {solid_lava}
walls = false

[[stage]]
type = "symplectic_euler"
skip_solid = true
"#,
        scene = scene(1.4, end_s, 4e-3)
    );
    let input = PipelineInput::Text { name: "film.toml".into(), text };
    volcano_run::build(&input, Some(2)).expect("build").0
}

/// Half Poiseuille over the crust (see [`film_over_crust`]): the largest deviation of the central columns'
/// layer means from it, relative to the surface velocity.
fn film_error(p: &Pipeline) -> f64 {
    let half = |y: f64| G / (2.0 * NU) * y * (2.0 * H - y);
    layer_deviation(p, half, half(H), "half Poiseuille")
}

/// Solid lava is the wall of a film flowing over it (issue 16's test of the crust in the viscous solve).
/// Measured: 2.05 % above half Poiseuille at the surface (0.4 % at the bed; the face condition's truncation,
/// which is a channel of 16 layers' 0.39 %, and the layers sliding past each other, as in the channel, where the
/// faster film slides further), 71 % with the crust an unknown of the solve (`solid_lava = false`: it is pulled
/// along within each step and only stopped by the integrator). Band: 2.4 %; with the no-slip plane on the first
/// solid layer the surface would run (8.5/8)^2 - 1 = 13 % fast.
#[test]
fn a_film_over_solid_lava_flows_with_the_crust_as_its_wall() {
    let mut errors = Vec::new();
    for solid in [true, false] {
        let mut p = film_over_crust(solid);
        run_to_end(&mut p).expect("run");
        let lava = p.store().phase(Phase::Lava);
        let (x, v) = (lava.vec3("position").expect("x"), lava.vec3("velocity").expect("v"));
        let bed_speed = x.iter().zip(v).filter(|(p, _)| p.y < 0.0).map(|(_, v)| v.length()).fold(0.0f32, f32::max);
        assert_eq!(bed_speed, 0.0, "the crust must stay still");
        let err = film_error(&p);
        eprintln!("film over a solid bed, solid_lava = {solid}: max deviation {:.2} %", 100.0 * err);
        errors.push(err);
    }
    assert!(errors[0] < 0.024, "half Poiseuille over the crust off by {}", errors[0]);
    assert!(errors[1] > 2.0 * errors[0], "without solid_lava the crust is an unknown of the solve: {errors:?}");
}

/// The channel in two layers of different viscosity: lava at 1112.5 K below y = H/2 and at 1187.1 K above it,
/// whose Seeton viscosities (the artistic preset) are about 400 and 100 Pa*s; no heat stage, so the layers
/// keep them. Implicit viscosity at 1 ms steps (the steady state does not depend on the step), for two viscous
/// times of the fluid layer, at `spacing` (H / spacing layers).
fn two_layer_channel(spacing: f64) -> Pipeline {
    let half = 0.5 * H;
    let text = format!(
        r#"{scene}
[[block]]
type = "fluid_box"
min_m = [0.0, 0.0, 0.0]
max_m = [0.6, {half}, 0.6]
temperature_k = 1112.4884

[[block]]
type = "fluid_box"
min_m = [0.0, {half}, 0.0]
max_m = [0.6, {H}, 0.6]
temperature_k = 1187.1209

[[block]]
type = "boundary_plane"
point_m = [0.3, 0.0, 0.3]
normal = [0.0, 1.0, 0.0]
size_m = 0.8

[[block]]
type = "boundary_plane"
point_m = [0.3, {H}, 0.3]
normal = [0.0, -1.0, 0.0]
size_m = 0.8

[[stage]]
type = "neighbor_search"

[[stage]]
type = "boundary_volume"

[[stage]]
type = "viscosity_law"
preset = "artistic"

[[stage]]
type = "gravity"

[[stage]]
type = "viscosity"
method = "implicit"
tolerance_m_s = 1e-7

[[stage]]
type = "symplectic_euler"
"#,
        scene = scene_at(spacing, 0.9, END_S, 1e-3)
    );
    let input = PipelineInput::Text { name: "two_layer.toml".into(), text };
    volcano_run::build(&input, Some(2)).expect("build").0
}

/// Steady two-layer Poiseuille flow: mu1 below the interface y = a, mu2 above, no slip at y = 0 and H (the
/// plates' faces, as in `poiseuille`): the shear stress mu du/dy = rho g (c - y) is continuous, and so is
/// u at a, which fixes c = (mu1 (a^2 - H^2) - mu2 a^2) / (2 (mu1 (a - H) - mu2 a)); u = g / nu_k (c y - y^2 / 2)
/// below and g / nu2 ((H^2 - y^2) / 2 - c (H - y)) above.
fn two_layer_poiseuille(y: f64, mu1: f64, mu2: f64) -> f64 {
    let (yp, hp) = (y, H);
    let a = 0.5 * hp;
    let c = (mu1 * (a * a - hp * hp) - mu2 * a * a) / (2.0 * (mu1 * (a - hp) - mu2 * a));
    let rho = 1000.0;
    if yp < a {
        rho * G / mu1 * (c * yp - 0.5 * yp * yp)
    } else {
        rho * G / mu2 * (0.5 * (hp * hp - yp * yp) - c * (hp - yp))
    }
}

/// Variable viscosity: a channel of two layers with a 4:1 viscosity jump at mid-height against the analytic
/// two-layer profile (the stress continuous across the jump, the slow stiff layer under the fast one), at 4, 8
/// and 16 layers (0.02 / 0.01 / 0.005 m). Measured, the largest deviation of a layer's mean velocity, % of the
/// peak velocity: 13.02 / 3.55 / 1.24 (order 1.9, then 1.5). At 8 layers the fast upper layer runs 3.4-3.6 %
/// above the profile all through (at its plate the curvature g / nu2 is four times the lower layer's, and with
/// it the face condition's truncation: the ideal stencil's first node is 6.7 % fast for one viscosity at 8
/// layers), the slow lower layer within 1 %. Bands: 4 % at 8 layers, 1.6 % at 16, and at least a factor 2.5 per
/// halving of the spacing; the one-viscosity profile is 56-65 % off, so the jump is resolved. The series
/// separates the pair means, which 8 layers alone do not: Morris's arithmetic mean gives 9.96 / 2.58 / 1.60 %
/// (checked by hand), its too stiff coupling across the jump (the fast layer lags) cancelling part of the walls'
/// error at 8 layers, but its error stops falling at 16 (a factor 1.6), which fails the test.
#[test]
fn a_two_layer_channel_follows_the_piecewise_profile_across_the_viscosity_jump() {
    let mut errors = Vec::new();
    for spacing in [0.02, SPACING, 0.005] {
        let mut p = two_layer_channel(spacing);
        run_to_end(&mut p).expect("run");
        let lava = p.store().phase(Phase::Lava);
        let (x, mu) = (lava.vec3("position").expect("x"), lava.f32("viscosity").expect("mu"));
        let layer_mu = |lower: bool| {
            let v: Vec<f64> =
                (0..x.len()).filter(|&i| (f64::from(x[i].y) < 0.5 * H) == lower).map(|i| f64::from(mu[i])).collect();
            v.iter().sum::<f64>() / v.len() as f64
        };
        let (mu1, mu2) = (layer_mu(true), layer_mu(false));
        let profile = |y: f64| two_layer_poiseuille(y, mu1, mu2);
        let u_max = (0..=80).map(|k| profile(f64::from(k) * H / 80.0)).fold(0.0, f64::max);
        let err = layer_deviation(&p, profile, u_max, "two-layer");
        let single = layer_deviation(&p, |y| two_layer_poiseuille(y, mu1, mu1), u_max, "one viscosity");
        eprintln!(
            "two-layer channel at {spacing} m ({} layers): mu {mu1:.1} / {mu2:.1} Pa*s, max deviation {:.2} % of the peak velocity ({:.1} % from the one-viscosity profile)",
            (H / spacing).round(),
            100.0 * err,
            100.0 * single
        );
        assert!(single > 0.3, "the layers differ: {single} from one viscosity");
        errors.push(err);
    }
    assert!(errors[1] < 0.04, "two-layer profile off by {} at 8 layers", errors[1]);
    assert!(errors[2] < 0.016, "two-layer profile off by {} at 16 layers", errors[2]);
    assert!(errors[0] > 2.5 * errors[1] && errors[1] > 2.5 * errors[2], "the error falls with the spacing: {errors:?}");
}

/// The rms radius of `pipelines/viscous_spreading.toml` over Huppert's (1982) sqrt(3/7) r_N(t) at every
/// logged frame, with `settings` (`--set` pairs) on top of the file and `nu` its kinematic viscosity.
fn spreading_ratios(name: &str, settings: &[&str], nu: f64) -> Vec<(f64, f64)> {
    let out = common::temp_dir(name);
    let o = common::run_pipeline_file("viscous_spreading.toml", settings, &out).expect(name);
    let particles = 6320.0;
    let volume = particles * SPACING.powi(3);
    let eta_n = (1024.0 / (81.0 * std::f64::consts::PI.powi(3))).powf(0.125);
    volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STATS)
        .expect("stats")
        .iter()
        .filter(|f| f["time_s"].as_f64().is_some_and(|t| t > 0.0))
        .map(|f| {
            let t = f["time_s"].as_f64().expect("t");
            assert_eq!(f["counts"]["lava"].as_f64(), Some(particles), "every particle stays");
            let r_n = eta_n * (9.81 * volume.powi(3) * t / (3.0 * nu)).powf(0.125);
            (t, f["extra"]["radius_rms_m"].as_f64().expect("radius_rms_m") / ((3.0f64 / 7.0).sqrt() * r_n))
        })
        .collect()
}

/// A viscous gravity current on a plane (Huppert 1982) with the viscous solve coupled to the pressure, and the
/// defect it mends (issue 16): split from the pressure, whose acceleration is added after the viscous solve
/// uniformly in depth, the current slides on its bed as a plug of dt a_p and runs ahead of the similarity
/// solution, the more the longer the step. 0.01 m, 2 ms steps, to 3 s; the size is the rms radius (all of the
/// mass, not the outermost particle; see the pipeline file). Measured, rms radius over sqrt(3/7) r_N:
/// coupled 0.956 at 1 s, 0.967 at 3 s (1 ms steps: 0.956 / 0.968); split 1.016 at 3 s (1.031 at 5 s; with 1 and
/// 0.5 ms steps 1.016 and 1.001 at 5 s). Bands: the coupled ratio at 3 s within 0.01 of the measured 0.967 (the
/// radius goes as nu^(-1/8), so the band catches a mobility 8 % off), rising from 1 s (the current, which starts
/// as tall as wide, closes in on the thin-current solution as its aspect ratio falls: see the pipeline file);
/// the split one at least 3 % above it.
#[test]
fn a_viscous_current_spreads_as_huppert_with_the_pressure_coupled() {
    let at = |r: &[(f64, f64)], t: f64| r.iter().find(|p| (p.0 - t).abs() < 1e-6).map(|p| p.1).expect("frame");
    let coupled = spreading_ratios("spreading-coupled", &["scene.end_time_s=3.0"], NU);
    let split = spreading_ratios("spreading-split", &["scene.end_time_s=3.0", "viscosity.pressure_coupling=false"], NU);
    let (c1, c3, s3) = (at(&coupled, 1.0), at(&coupled, 3.0), at(&split, 3.0));
    eprintln!(
        "viscous current, rms radius over Huppert's: coupled {c1:.4} at 1 s, {c3:.4} at 3 s; split {s3:.4} at 3 s"
    );
    assert!((c3 - 0.967).abs() < 0.01, "coupled: {c3} at 3 s against the measured 0.967");
    assert!(c3 > c1 + 0.005, "coupled: the current closes in on the similarity solution ({c1} -> {c3})");
    assert!(s3 > c3 + 0.03, "split: {s3} at 3 s, the plug's excess over the coupled {c3}");
}

/// DFSPH under the implicit viscosity: its constant-density solver alone spreads the viscous current as PCISPH
/// does (measured 0.956 / 0.967 / 0.978 of Huppert's at 1 / 3 / 5 s, PCISPH 0.956 / 0.967 / 0.977), with or
/// without the lava files' correction time. Its divergence-free solver, whose velocity change bypasses the
/// viscous solve (see `dfsph`'s module doc), put the same current 30 % ahead (1.285 at 3 s), which is why a
/// viscous scene under DFSPH turns it off. Band: within 0.01 of the 0.967 of PCISPH at 3 s (the
/// radius goes as nu^(-1/8): the band catches a mobility 8 % off), and rising from 1 s as PCISPH's does.
#[test]
fn dfsph_without_its_divergence_solver_spreads_the_viscous_current_as_pcisph() {
    let at = |r: &[(f64, f64)], t: f64| r.iter().find(|p| (p.0 - t).abs() < 1e-6).map(|p| p.1).expect("frame");
    let settings =
        ["scene.end_time_s=3.0", "solver=dfsph", "dfsph.divergence_free=false", "dfsph.correction_time_s=2e-3"];
    let r = spreading_ratios("spreading-dfsph", &settings, NU);
    let (c1, c3) = (at(&r, 1.0), at(&r, 3.0));
    eprintln!("viscous current under DFSPH's constant-density solver: {c1:.4} at 1 s, {c3:.4} at 3 s of Huppert's");
    assert!((c3 - 0.967).abs() < 0.01, "DFSPH: {c3} at 3 s against PCISPH's 0.967");
    assert!(c3 > c1 + 0.005, "DFSPH: the current closes in on the similarity solution ({c1} -> {c3})");
}

/// The exponent of the spread, r ~ t^(1/8) (Huppert 1982), where the thin-current theory holds. The file's
/// current (nu = 0.1 m^2/s) is not thin: its aspect ratio h0 / r_N is 0.30 at 1 s and 0.13 at 10 s, it lags the
/// similarity solution by about 0.2 times that aspect ratio at every resolution (0.01 / 0.007 / 0.005 m), a lag
/// that shrinks as it thins, so its fitted exponent is 0.137-0.145 at 1-10 s (the front's correction, which the
/// theory drops). At nu = 0.01 m^2/s (10 Pa*s) the same volume is 2.4 times thinner for its radius (0.13 at 1 s,
/// 0.08 at 4 s): measured at 0.01 m, 2 ms steps, to 4 s: exponent 0.1242 over 1-4 s (0.128 over 4-8 s run by
/// hand), the rms radius 1.018 of sqrt(3/7) r_N at 4 s. Bands: the exponent within 0.006 of 1/8 (the file's
/// current, 0.137, is outside it), the radius within 0.01 of the measured (the radius goes as nu^(-1/8): the
/// band catches a mobility 8 % off).
#[test]
fn a_thin_viscous_current_spreads_as_t_to_the_one_eighth() {
    let r = spreading_ratios("spreading-thin", &["scene.end_time_s=4.0", "viscosity.viscosity_pa_s=10"], 0.01);
    let window: Vec<(f64, f64)> =
        r.iter().filter(|p| p.0 > 1.0 - 1e-6 && p.0 < 4.0 + 1e-6).map(|p| (p.0.ln(), p.1.ln())).collect();
    // ln r = ln(ratio) + ln(r_N), and r_N goes as t^(1/8).
    let exponent = 0.125 + common::fitted_slope(&window);
    let at4 = r.iter().find(|p| (p.0 - 4.0).abs() < 1e-6).map(|p| p.1).expect("frame at 4 s");
    eprintln!("thin viscous current: exponent {exponent:.4} over 1-4 s, rms radius over Huppert's {at4:.4} at 4 s");
    assert!((exponent - 0.125).abs() < 0.006, "exponent {exponent} against Huppert's 1/8");
    assert!((at4 - 1.018).abs() < 0.01, "rms radius {at4} of the similarity solution's at 4 s (measured 1.018)");
}
