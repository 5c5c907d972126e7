//! Heat conduction (eq 4-5) against the analytic solution of two bodies in contact, explicit against implicit,
//! the explicit stability limit, the two forms where k jumps, and conservation in a closed box.

use crate::common;

use common::*;
use volcano_core::{Phase, Pipeline, RunError, StageError};
use volcano_run::PipelineInput;

/// Lava diffusivity of the contact tests, m^2/s: large enough that heat spreads a few spacings in a second.
const K: f64 = 1e-3;
const T_HOT: f64 = 1400.0;
const T_COLD: f64 = 1000.0;
/// Conduction time of the contact test, s.
const END_S: f64 = 2.0;

/// A bar along x, [-0.2, 0.2] m, of 10 x 10 particles in cross-section at `spacing`, hot for x < 0 and cold
/// for x > 0; static particles, heat only. Its walls (two layers, on the same lattice) carry the analytic
/// solution as fixed temperatures, updated every step: the bar's particles all have full neighbourhoods and
/// behave like the infinite slab. (With free sides instead, the sides' deficient neighbourhoods lower the
/// cross-section's mean diffusivity along x by several percent at every resolution: measured, the error then
/// stalls at 0.9 % of the step.)
fn bar(spacing: f64, dt: f64, end_s: f64, heat: &str) -> Pipeline {
    let w = 10.0 * spacing;
    let text = format!(
        r#"{blocks}
[[block]]
type = "boundary_box"
min_m = [-0.2, 0.0, 0.0]
max_m = [0.2, {w}, {w}]
temperature_k = 1200.0

[[stage]]
type = "neighbor_search"

[[stage]]
type = "boundary_volume"

[[stage]]
type = "test_erf_walls"
hot_k = {T_HOT}
cold_k = {T_COLD}
diffusivity_m2_s = {K}

[[stage]]
type = "heat"
conductivity_m2_s = {K}
mountain_conductivity_m2_s = {K}
{heat}
"#,
        blocks = two_blocks(spacing, dt, end_s, 0.2, w),
    );
    let input = PipelineInput::Text { name: "bar.toml".into(), text };
    volcano_run::build(&input, Some(2)).expect("build").0
}

/// The scene and the two blocks of a contact test: hot lava for -half_m < x < 0 and cold for 0 < x < half_m,
/// `width_m` square in cross-section, static, without gravity, at a fixed `dt`.
fn two_blocks(spacing: f64, dt: f64, end_s: f64, half_m: f64, width_m: f64) -> String {
    format!(
        r#"{hot}
[[block]]
type = "fluid_box"
min_m = [0.0, 0.0, 0.0]
max_m = [{half_m}, {width_m}, {width_m}]
temperature_k = {T_COLD}
"#,
        hot = hot_block(spacing, dt, end_s, half_m, width_m),
    )
}

/// The scene of a contact test and its hot block (-half_m < x < 0), the other side left to the caller.
fn hot_block(spacing: f64, dt: f64, end_s: f64, half_m: f64, width_m: f64) -> String {
    format!(
        r#"
[scene]
domain_min_m = [-0.3, -0.1, -0.1]
domain_max_m = [0.3, {d}, {d}]
spacing_m = {spacing}
gravity_m_s2 = [0.0, 0.0, 0.0]
end_time_s = {end_s}
output_every_s = 1.0
time_step = {{ policy = "fixed", dt_s = {dt} }}

[[block]]
type = "fluid_box"
min_m = [-{half_m}, 0.0, 0.0]
max_m = [0.0, {width_m}, {width_m}]
temperature_k = {T_HOT}
"#,
        d = width_m + 0.1,
    )
}

fn run_to_end(p: &mut Pipeline) -> Result<(), RunError> {
    while !p.finished() {
        p.step()?;
    }
    Ok(())
}

/// Every lava particle: (x, T).
fn profile(p: &Pipeline) -> Vec<(f64, f64)> {
    let lava = p.store().phase(Phase::Lava);
    let x = lava.vec3("position").expect("x");
    let t = lava.f32("temperature").expect("T");
    x.iter().zip(t).map(|(v, t)| (f64::from(v.x), f64::from(*t))).collect()
}

/// T(x, t) of two half-spaces in contact at x = 0.
fn analytic(x: f64, t: f64) -> f64 {
    contact_solution(x, t, T_HOT, T_COLD, K)
}

/// Largest deviation from the analytic profile over the central particles, relative to T_hot - T_cold.
fn max_error(p: &Pipeline) -> f64 {
    let t = p.time_s();
    profile(p).iter().map(|(x, v)| (v - analytic(*x, t)).abs()).fold(0.0, f64::max) / (T_HOT - T_COLD)
}

#[test]
fn erf_solution_helper_is_accurate() {
    assert!((erf(0.5) - 0.520_499_877_813_046_5).abs() < 1e-14);
    assert!((erf(3.0) - 0.999_977_909_503_001_4).abs() < 1e-14);
    assert!((erf(-1.0) + 0.842_700_792_949_714_9).abs() < 1e-14);
}

/// Two blocks in contact against the erf solution at three resolutions, 2 s of conduction (diffusion length
/// sqrt(k t) = 0.045 m). Measured: max error 0.22 %, 0.019 %, 0.0013 % of the temperature step at spacings 0.02,
/// 0.01, 0.005 m, observed orders 3.6 and 3.9 (at least second order, as the kernel's smoothing error h^2
/// predicts; the walls carry the exact solution, which helps). Before the Laplacian's weight was normalised on the
/// lattice (`kernel::DiffusionWeight`): 0.31 %, 0.061 %, 0.013 %, orders 2.3. The bands: each halving gains at
/// least 1.5 orders, and the finest is under 0.005 % (4 times the measured value; the old operator's was 2.5
/// times the band).
#[test]
fn two_blocks_in_contact_follow_the_erf_solution() {
    let mut errors = Vec::new();
    for &s in &[0.02, 0.01, 0.005] {
        // dt a fifth of the explicit limit (0.232 s^2 / k, measured below).
        let dt = 0.05 * s * s / K;
        let mut p = bar(s, dt, END_S, "method = \"explicit\"");
        run_to_end(&mut p).expect("run");
        errors.push(max_error(&p));
    }
    let orders: Vec<f64> = errors.windows(2).map(|e| (e[0] / e[1]).log2()).collect();
    eprintln!("heat contact: max error / dT at spacing 0.02, 0.01, 0.005 m: {errors:?}; observed orders {orders:?}");
    assert!(orders.iter().all(|&o| o > 1.5), "error must fall at second order: {errors:?}, orders {orders:?}");
    assert!(errors[2] < 5e-5, "finest error {} of the temperature step", errors[2]);
}

/// Explicit and implicit agree where both are stable (the implicit error is first order in dt, so at a tenth of
/// the explicit limit they differ by well under 0.5 % of the step); past the explicit limit the explicit run
/// stops as unstable and names the limit, while the implicit one runs at 10 times that limit and stays within
/// the initial temperatures (backward Euler is monotone).
#[test]
fn explicit_and_implicit_agree_and_only_implicit_survives_large_steps() {
    let s = 0.01;
    let dt = 0.01 * s * s / K;
    let mut ex = bar(s, dt, 1.0, "method = \"explicit\"");
    let mut im = bar(s, dt, 1.0, "method = \"implicit\"\ntolerance_k = 1e-5");
    run_to_end(&mut ex).expect("explicit");
    run_to_end(&mut im).expect("implicit");
    let te = ex.store().phase(Phase::Lava).f32("temperature").expect("T");
    let ti = im.store().phase(Phase::Lava).f32("temperature").expect("T");
    let diff = te.iter().zip(ti).map(|(a, b)| f64::from((a - b).abs())).fold(0.0, f64::max) / (T_HOT - T_COLD);
    eprintln!("heat: explicit vs implicit at dt {dt} s: max difference {diff:.2e} of the step");
    assert!(diff < 0.005, "explicit and implicit differ by {diff} of the step");
    let (err_ex, err_im) = (max_error(&ex), max_error(&im));
    assert!(err_ex < 0.01 && err_im < 0.01, "both against erf: {err_ex} {err_im}");

    // The explicit limit here, from the stage's own report.
    let mut probe = bar(s, dt, dt * 1.5, "method = \"explicit\"");
    let rec = probe.step().expect("step");
    let limit = rec.stages.iter().find(|r| r.name == "heat").expect("heat").report.counters["explicit_dt_limit_s"];
    eprintln!("heat: explicit limit {limit:.3e} s = {:.4} s^2 / k", limit * K / (s * s));
    // Every particle of the bar has a full lattice neighbourhood (lava, or the walls on the same lattice), so the
    // limit is 1 / (k sum_j V G'(r_j)) of the lattice: sum_j V G(r_j) = 4.27383 / s^2 for the cubic spline at 2
    // spacings, divided by its normalisation lambda = 0.99155, gives 0.232005 s^2 / k (0.233982 before the
    // normalisation, which this band, 0.1 %, tells apart).
    let predicted = 0.232005 * s * s / K;
    assert!((limit / predicted - 1.0).abs() < 1e-3, "limit {limit} s against the lattice's {predicted} s");

    let big = 10.0 * limit;
    let mut ex = bar(s, big, 20.0 * big, "method = \"explicit\"");
    match run_to_end(&mut ex) {
        Err(RunError::Stage { source: StageError::Unstable { reason, .. }, .. }) => {
            assert!(reason.contains("implicit") && reason.contains("stable up to"), "{reason}")
        }
        other => panic!("explicit heat past its limit must stop as unstable, got {other:?}"),
    }
    let mut im = bar(s, big, 20.0 * big, "method = \"implicit\"");
    run_to_end(&mut im).expect("implicit at 10x the explicit limit");
    let t = im.store().phase(Phase::Lava).f32("temperature").expect("T");
    for v in t {
        assert!(f64::from(*v) > T_COLD - 0.01 && f64::from(*v) < T_HOT + 0.01, "overshoot: {v} K");
    }
    assert!(max_error(&im) < 0.05, "implicit at large dt against erf: {}", max_error(&im));
}

/// `method = "auto"`: within the explicit limit bit for bit the explicit run; up to four limits in equal
/// explicit substeps (2.5 limits: 3 substeps), within the erf band of the other tests and within 0.5 % of the
/// step of an explicit run at the substeps' dt (measured 0.26 %; against erf 0.27 %, where the explicit run at
/// the substeps' dt has 0.07 % and the implicit run at the same 2.5 limits 0.80 %: the bar's walls take the
/// analytic temperature once a step, so a long step lags them); past four limits bit for bit the implicit run.
/// Its counters say which it took.
#[test]
fn auto_heat_is_explicit_within_the_limit_in_substeps_up_to_four_and_implicit_past_them() {
    let s = 0.01;
    let mut probe = bar(s, 1e-3, 1e-3, "method = \"explicit\"");
    let rec = probe.step().expect("step");
    let limit = rec.stages.iter().find(|r| r.name == "heat").expect("heat").report.counters["explicit_dt_limit_s"];
    let temperatures = |p: &Pipeline| p.store().phase(Phase::Lava).f32("temperature").expect("T").to_vec();
    // Runs auto to its end; returns (steps, implicit steps, substeps of the last step).
    let run_auto = |p: &mut Pipeline| {
        let (mut steps, mut implicit, mut substeps) = (0u32, 0u32, 0.0);
        while !p.finished() {
            let rec = p.step().expect("step");
            let c = &rec.stages.iter().find(|r| r.name == "heat").expect("heat").report.counters;
            steps += 1;
            implicit += c["implicit"] as u32;
            substeps = c.get("explicit_substeps").copied().unwrap_or(0.0);
        }
        (steps, implicit, substeps)
    };
    let steps = 20.0;

    let dt = 0.5 * limit;
    let mut ex = bar(s, dt, steps * dt, "method = \"explicit\"");
    run_to_end(&mut ex).expect("explicit");
    let mut au = bar(s, dt, steps * dt, "method = \"auto\"");
    let (_, implicit, substeps) = run_auto(&mut au);
    assert_eq!((implicit, substeps), (0, 1.0), "auto within the limit: one explicit step each");
    assert_eq!(temperatures(&au), temperatures(&ex), "auto within the limit is the explicit step");

    let dt = 2.5 * limit;
    let mut ex = bar(s, dt / 3.0, steps * dt, "method = \"explicit\"");
    run_to_end(&mut ex).expect("explicit at the substeps' dt");
    let mut au = bar(s, dt, steps * dt, "method = \"auto\"");
    let (_, implicit, substeps) = run_auto(&mut au);
    assert_eq!((implicit, substeps), (0, 3.0), "auto at 2.5 limits: three explicit substeps");
    let diff =
        temperatures(&au).iter().zip(temperatures(&ex)).map(|(a, b)| f64::from((a - b).abs())).fold(0.0, f64::max)
            / (T_HOT - T_COLD);
    eprintln!(
        "heat auto in 3 substeps against explicit at dt / 3: max difference {diff:.2e} of the step; against erf \
         {:.2e} and {:.2e}",
        max_error(&au),
        max_error(&ex)
    );
    assert!(diff < 0.005, "substeps differ from explicit at their dt by {diff} of the step");
    assert!(max_error(&au) < 0.01, "auto in substeps against erf: {}", max_error(&au));

    let dt = 10.0 * limit;
    let mut im = bar(s, dt, steps * dt, "method = \"implicit\"");
    run_to_end(&mut im).expect("implicit");
    let mut au = bar(s, dt, steps * dt, "method = \"auto\"");
    let (taken, implicit, _) = run_auto(&mut au);
    assert!(taken >= 20 && implicit == taken, "auto past four limits must solve every step: {implicit} of {taken}");
    assert_eq!(temperatures(&au), temperatures(&im), "auto past four limits is the implicit step");
}

/// A closed tank: hot lava inside an evolving, colder mountain (the tank walls). Nothing leaves, so the heat
/// sum m T + rho0 V T over lava and mountain is conserved: to f32 round-off explicitly (each step rounds every
/// temperature to 24 bits, a relative 6e-8, which random-walks over the steps), and to the solver tolerance
/// implicitly. The temperatures also move towards each other (the lava cools, the rock warms).
#[test]
fn heat_is_conserved_in_a_closed_box() {
    // Auto at 50 ms steps: past the explicit limit, so the evolving mountain's operator takes explicit
    // substeps.
    for (method, dt) in [("explicit", 0.002), ("implicit", 0.002), ("auto", 0.05)] {
        let text = format!(
            r#"
[scene]
domain_min_m = [-0.1, -0.1, -0.1]
domain_max_m = [0.2, 0.2, 0.2]
spacing_m = 0.01
gravity_m_s2 = [0.0, 0.0, 0.0]
end_time_s = 0.5
output_every_s = 1.0
time_step = {{ policy = "fixed", dt_s = {dt} }}

[[block]]
type = "fluid_box"
min_m = [0.0, 0.0, 0.0]
max_m = [0.1, 0.1, 0.1]
temperature_k = 1400.0

[[block]]
type = "boundary_box"
min_m = [0.0, 0.0, 0.0]
max_m = [0.1, 0.1, 0.1]
temperature_k = 600.0

[[stage]]
type = "neighbor_search"

[[stage]]
type = "boundary_volume"

[[stage]]
type = "heat"
method = "{method}"
mountain = "evolving"
conductivity_m2_s = 1e-3
mountain_conductivity_m2_s = 5e-4
tolerance_k = 1e-6
"#
        );
        let input = PipelineInput::Text { name: "closed.toml".into(), text };
        let mut p = volcano_run::build(&input, Some(2)).expect("build").0;
        let heat = |p: &Pipeline| {
            let lava = p.store().phase(Phase::Lava);
            let b = p.store().phase(Phase::Boundary);
            let (m, t) = (lava.f32("mass").expect("m"), lava.f32("temperature").expect("T"));
            let (v, tb) = (b.f32("volume").expect("V"), b.f32("temperature").expect("T"));
            let hl: f64 = m.iter().zip(t).map(|(m, t)| f64::from(*m) * f64::from(*t)).sum();
            let hb: f64 = v.iter().zip(tb).map(|(v, t)| 1000.0 * f64::from(*v) * f64::from(*t)).sum();
            (hl, hb)
        };
        p.step().expect("first step (boundary volumes)");
        let (l0, b0) = heat(&p);
        let mut substeps = 0.0f64;
        while !p.finished() {
            let rec = p.step().expect("step");
            let c = &rec.stages.iter().find(|r| r.name == "heat").expect("heat").report.counters;
            substeps = substeps.max(c.get("explicit_substeps").copied().unwrap_or(0.0));
        }
        if method == "auto" {
            assert!(substeps > 1.0 && substeps <= 4.0, "auto at 50 ms: {substeps} substeps");
        }
        let (l1, b1) = heat(&p);
        let drift = ((l1 + b1) - (l0 + b0)).abs() / (l0 + b0);
        eprintln!(
            "closed box ({method}, {substeps} substeps): heat moved {:.3e} kg K lava -> rock, relative drift {drift:.2e}",
            l0 - l1
        );
        assert!(l1 < l0 && b1 > b0, "the lava cools and the rock warms: {l0} -> {l1}, {b0} -> {b1}");
        assert!((l0 - l1) / l0 > 1e-3, "a real exchange: {} of the lava's heat", (l0 - l1) / l0);
        // Measured: 2.2e-9 explicit, 6.7e-8 implicit (tolerance 1e-6 K against 800 K of contrast), 9.6e-10 auto.
        assert!(drift < 2e-7, "{method}: heat drifts by {drift:e}");
    }
}

/// Lava alone (insulated: the explicit step's fused lava-row pass): two blocks at 1400 and 1000 K exchange
/// heat and the lava's heat sum m T is conserved to f32 round-off.
#[test]
fn lava_heat_is_conserved_without_a_mountain() {
    let mut p = bar(0.01, 0.001, 0.5, "method = \"explicit\"\nmountain = \"insulated\"");
    let heat = |p: &Pipeline| {
        let lava = p.store().phase(Phase::Lava);
        let (m, t) = (lava.f32("mass").expect("m"), lava.f32("temperature").expect("T"));
        m.iter().zip(t).map(|(m, t)| f64::from(*m) * f64::from(*t)).sum::<f64>()
    };
    let h0 = heat(&p);
    run_to_end(&mut p).expect("run");
    let h1 = heat(&p);
    let t = p.store().phase(Phase::Lava).f32("temperature").expect("T");
    let mixed = t.iter().filter(|v| (1001.0..1399.0).contains(*v)).count();
    eprintln!(
        "insulated lava: heat drift {:.2e}, {mixed} particles between the two temperatures",
        (h1 - h0).abs() / h0
    );
    assert!(mixed >= 400, "heat was exchanged across the contact: {mixed} particles changed");
    assert!((h1 - h0).abs() / h0 < 2e-7, "heat drifts by {}", (h1 - h0).abs() / h0);
}

/// With latent heat (L / c = 333 K over 1150-1250 K, the band between the two blocks' temperatures) the
/// exchange conserves the enthalpy sum m H, H = T + (L / c) phi(T) (computed here from its definition), to f32
/// round-off, while particles pass through the band.
#[test]
fn lava_enthalpy_is_conserved_with_latent_heat() {
    let latent = "latent_heat = { latent_heat_j_kg = 4e5, specific_heat_j_kg_k = 1200.0, solidus_k = 1150.0, \
                  liquidus_k = 1250.0 }";
    let mut p = bar(0.01, 0.001, 0.5, &format!("method = \"explicit\"\nmountain = \"insulated\"\n{latent}"));
    let enthalpy = |p: &Pipeline| {
        let lava = p.store().phase(Phase::Lava);
        let (m, t) = (lava.f32("mass").expect("m"), lava.f32("temperature").expect("T"));
        let h = |t: f64| t + 4e5 / 1200.0 * ((t - 1150.0) / 100.0).clamp(0.0, 1.0);
        m.iter().zip(t).map(|(m, t)| f64::from(*m) * h(f64::from(*t))).sum::<f64>()
    };
    let h0 = enthalpy(&p);
    run_to_end(&mut p).expect("run");
    let h1 = enthalpy(&p);
    let t = p.store().phase(Phase::Lava).f32("temperature").expect("T");
    let in_band = t.iter().filter(|v| (1150.5..1249.5).contains(*v)).count();
    eprintln!("latent heat: enthalpy drift {:.2e}, {in_band} particles in the band", (h1 - h0).abs() / h0);
    // Measured: 200, a layer on either side of the contact (100 particles each).
    assert!(in_band >= 100, "particles crystallise or melt at the contact: {in_band} in the band");
    assert!((h1 - h0).abs() / h0 < 2e-7, "enthalpy drifts by {}", (h1 - h0).abs() / h0);
}

/// Two lava bodies of different diffusivity at the same temperature, in contact (a crust against fluid):
/// the harmonic form keeps them at that temperature; the paper's eq 5 as printed (the Laplacian of k T) moves
/// heat from the higher-k body into the lower-k one, which is why it is not the default.
#[test]
fn harmonic_form_keeps_equal_temperatures_the_paper_form_does_not() {
    for (form, moves) in [("harmonic", false), ("paper", true)] {
        let text = format!(
            r#"
[scene]
domain_min_m = [-0.2, -0.1, -0.1]
domain_max_m = [0.2, 0.2, 0.2]
spacing_m = 0.01
gravity_m_s2 = [0.0, 0.0, 0.0]
end_time_s = 0.2
output_every_s = 1.0
time_step = {{ policy = "fixed", dt_s = 0.001 }}

[[block]]
type = "fluid_box"
min_m = [-0.1, 0.0, 0.0]
max_m = [0.1, 0.1, 0.1]
temperature_k = 1200.0

[[stage]]
type = "neighbor_search"
pairs = [["lava", "lava"]]

[[stage]]
type = "test_conductivity_split"
left_m2_s = 2e-3
right_m2_s = 5e-4

[[stage]]
type = "heat"
form = "{form}"
mountain = "insulated"
"#
        );
        let input = PipelineInput::Text { name: "split.toml".into(), text };
        let mut p = volcano_run::build(&input, Some(2)).expect("build").0;
        run_to_end(&mut p).expect("run");
        let t = p.store().phase(Phase::Lava).f32("temperature").expect("T");
        let spread = t.iter().map(|v| (f64::from(*v) - 1200.0).abs()).fold(0.0, f64::max);
        eprintln!("uniform T with a k jump, form {form}: largest change {spread:.3} K");
        if moves {
            assert!(spread > 1.0, "the paper form moves heat across the jump: {spread} K");
        } else {
            assert!(spread < 1e-3, "the harmonic form keeps a uniform temperature: {spread} K");
        }
    }
}

/// Conduction time of the free contact, s: the diffusion length 2 sqrt(k t) = 6.3 cm.
const FREE_END_S: f64 = 1.0;

/// Two lava blocks in contact with nothing around them: no walls, no imposed temperatures, free (insulated)
/// sides and ends. A bar along x, [-0.16, 0.16] m (its ends 2.5 diffusion lengths from the contact: the
/// reflected heat changes the solution by 3e-4 of the step there), 0.3 x 0.3 m in cross-section, hot for x < 0,
/// cold for x > 0. The sides' deficient neighbourhoods conduct along x more weakly, and that spreads inward:
/// measured at 1 cm, the fitted diffusivity of the central columns moved by 0.01 % from a 0.3 to a 0.4 m
/// cross-section (by 0.8 % from 0.2 to 0.4 m at 2 s of conduction), so 0.3 m keeps the sides out of it.
fn free_bar(spacing: f64) -> Pipeline {
    let dt = 0.05 * spacing * spacing / K;
    let text = format!(
        r#"{blocks}
[[stage]]
type = "neighbor_search"
pairs = [["lava", "lava"]]

[[stage]]
type = "heat"
conductivity_m2_s = {K}
mountain = "insulated"
method = "explicit"
"#,
        blocks = two_blocks(spacing, dt, FREE_END_S, 0.16, 0.3),
    );
    let input = PipelineInput::Text { name: "free_bar.toml".into(), text };
    volcano_run::build(&input, Some(2)).expect("build").0
}

/// The diffusivity whose erf solution fits the central columns of `p` best (least squares over the particles
/// within 2 cm of the bar's axis, golden-section search over 0.8-1.2 K), relative to K, minus 1.
fn fitted_diffusivity_error(p: &Pipeline) -> f64 {
    let lava = p.store().phase(Phase::Lava);
    let (x, t) = (lava.vec3("position").expect("x"), lava.f32("temperature").expect("T"));
    let central: Vec<(f64, f64)> = x
        .iter()
        .zip(t)
        .filter(|(v, _)| (v.y - 0.15).abs() < 0.02 && (v.z - 0.15).abs() < 0.02)
        .map(|(v, t)| (f64::from(v.x), f64::from(*t)))
        .collect();
    assert!(central.len() >= 32, "{} central particles", central.len());
    let time = p.time_s();
    let misfit = |k: f64| -> f64 {
        central.iter().map(|&(x, v)| (v - contact_solution(x, time, T_HOT, T_COLD, k)).powi(2)).sum()
    };
    let (mut a, mut b) = (0.8 * K, 1.2 * K);
    let g = (5f64.sqrt() - 1.0) / 2.0;
    for _ in 0..80 {
        let (c, d) = (b - g * (b - a), a + g * (b - a));
        if misfit(c) < misfit(d) {
            b = d;
        } else {
            a = c;
        }
    }
    let k = 0.5 * (a + b);
    assert!(k > 0.81 * K && k < 1.19 * K, "the fit ran into its bounds: {k}");
    k / K - 1.0
}

/// The free contact converges to the true diffusivity, at second order. Measured, the best-fitting diffusivity
/// of the central columns: -3.55 / -0.87 / -0.22 % of k at spacings 0.02 / 0.01 / 0.005 m (orders 2.0 and 2.0),
/// so the two coarser ones extrapolate (Richardson, second order) to +0.025 %. Before the Laplacian's weight was
/// normalised on the lattice (`kernel::DiffusionWeight`) the same runs gave -4.40 / -1.72 %: the same second-order
/// error on top of a floor of -0.85 % (the cubic spline's lattice sum 0.9915), extrapolating to -0.82 %, four
/// times the band (0.2 %), and falling by only 2.6x per halving. The suite runs the two coarser spacings (the
/// finest takes a minute).
#[test]
fn a_free_contact_converges_to_the_true_diffusivity() {
    let errors: Vec<f64> = [0.02, 0.01]
        .iter()
        .map(|&s| {
            let mut p = free_bar(s);
            run_to_end(&mut p).expect("run");
            fitted_diffusivity_error(&p)
        })
        .collect();
    let limit = (4.0 * errors[1] - errors[0]) / 3.0;
    let ratio = errors[0] / errors[1];
    eprintln!("free heat contact: fitted k / K - 1 at 0.02, 0.01 m: {errors:?}, ratio {ratio:.2}, limit {limit:.5}");
    assert!(ratio > 3.0, "the error falls at second order with the spacing: {errors:?}");
    assert!(limit.abs() < 0.002, "the fitted diffusivity converges to k itself: limit {limit} of K ({errors:?})");
}

/// Rock diffusivity of the lava-on-rock contact: a quarter of the lava's.
const K_ROCK: f64 = K / 4.0;

/// Lava (x in [-0.16, 0] m, 1400 K) against rock of the evolving mountain (a slab x in [0, 0.16] m sampled as
/// a boundary plane, 1000 K), 0.3 m cross-section with free sides, heat only: two half-spaces of equal
/// heat capacity and diffusivities K and K / 4, whose contact stays at T_c = (sqrt(K) T_hot + sqrt(K_rock)
/// T_cold) / (sqrt(K) + sqrt(K_rock)) = 1266.7 K, each side an erf profile of its own diffusivity.
fn lava_on_rock(spacing: f64, end_s: f64) -> Pipeline {
    let dt = 0.05 * spacing * spacing / K;
    let layers = (0.16 / spacing).round() as u32;
    let text = format!(
        r#"{hot}
[[block]]
type = "boundary_plane"
point_m = [0.0, 0.15, 0.15]
normal = [-1.0, 0.0, 0.0]
size_m = 0.3
layers = {layers}
temperature_k = {T_COLD}

[[stage]]
type = "neighbor_search"

[[stage]]
type = "boundary_volume"

[[stage]]
type = "heat"
method = "explicit"
mountain = "evolving"
conductivity_m2_s = {K}
mountain_conductivity_m2_s = {K_ROCK}
"#,
        hot = hot_block(spacing, dt, end_s, 0.16, 0.3),
    );
    let input = PipelineInput::Text { name: "lava_on_rock.toml".into(), text };
    volcano_run::build(&input, Some(2)).expect("build").0
}

/// The lava-on-rock contact at 1 s: the largest deviation of the central columns (within 2 cm of the axis) from
/// the two-diffusivity erf solution, relative to T_hot - T_cold, over lava and rock; the rock that joined the
/// conduction; and the rock's largest temperature change beyond 0.13 m (where the solution has risen by
/// under 1e-7 K).
fn lava_on_rock_error(spacing: f64) -> (f64, usize, usize, f64) {
    let mut p = lava_on_rock(spacing, 1.0);
    let mut active = 0.0;
    while !p.finished() {
        let rec = p.step().expect("step");
        active = rec.stages.iter().find(|r| r.name == "heat").expect("heat").report.counters["active_rock"];
    }
    let t = p.time_s();
    let (sl, sb) = (K.sqrt(), K_ROCK.sqrt());
    let tc = (sl * T_HOT + sb * T_COLD) / (sl + sb);
    let exact = |x: f64| {
        if x < 0.0 {
            tc + (T_HOT - tc) * erf(-x / (2.0 * (K * t).sqrt()))
        } else {
            tc - (tc - T_COLD) * erf(x / (2.0 * (K_ROCK * t).sqrt()))
        }
    };
    let mut worst = 0.0f64;
    let mut far = 0.0f64;
    for phase in [Phase::Lava, Phase::Boundary] {
        let s = p.store().phase(phase);
        for (v, &temp) in s.vec3("position").expect("x").iter().zip(s.f32("temperature").expect("T")) {
            let (x, temp) = (f64::from(v.x), f64::from(temp));
            if ((f64::from(v.y) - 0.15).powi(2) + (f64::from(v.z) - 0.15).powi(2)).sqrt() < 0.02 {
                worst = worst.max((temp - exact(x)).abs() / (T_HOT - T_COLD));
            }
            if phase == Phase::Boundary && x > 0.13 {
                far = far.max((temp - T_COLD).abs());
            }
        }
    }
    (worst, active as usize, p.store().phase(Phase::Boundary).len(), far)
}

/// Rock warms (Algorithm 2 updates lava and mountain): lava on a slab of evolving rock a quarter as diffusive
/// follows the two-diffusivity erf solution across the contact, and the error falls with the spacing. Measured:
/// 2.90 % and 0.660 % of the step at 0.02 and 0.01 m (order 2.1); bands: 0.8 % at 0.01 m and a halving gaining
/// a factor 3 (order 1.6). Wrong physics is far outside: a fixed rock keeps its face at 1000 K against the
/// contact's 1266.7 K (67 % of the step), rock as diffusive as the lava puts the contact at 1200 K (17 %).
/// Only the rock that heat has reached takes part (`active_rock`: 13496 of 14400 at 0.01 m, where the heat has
/// not reached the slab's far layers), and the rock beyond 0.13 m keeps its temperature.
#[test]
fn lava_warms_evolving_rock_as_the_contact_solution_says() {
    let coarse = lava_on_rock_error(0.02);
    let fine = lava_on_rock_error(0.01);
    eprintln!(
        "lava on rock: (max error of the step, active rock, rock, far rock change K) at 0.02 m {coarse:?}, at 0.01 m {fine:?}"
    );
    assert!(fine.0 < coarse.0 / 3.0, "the error falls with the spacing: {} -> {}", coarse.0, fine.0);
    assert!(fine.0 < 0.008, "against the contact solution at 0.01 m: {}", fine.0);
    assert!(fine.1 < fine.2, "only the warmed rock takes part: {} of {}", fine.1, fine.2);
    assert_eq!((coarse.3, fine.3), (0.0, 0.0), "rock beyond the heat keeps its temperature");
}

/// The memory estimate of `auto` heat follows what its steps can need: `eruption_small.toml` (2 ms steps at most,
/// the lattice's explicit limit 0.232 s^2 / k = 0.124 s at its 4 cm and the melt's 3e-3 m^2/s, the bound
/// `state_transition` gives its conductivity column) is estimated with the explicit pass and no implicit solve;
/// with steps of up to 0.3 s allowed (over two limits) the solve and its kept coefficients are in, and the peak
/// grows. And the run's heat stage never solved implicitly in its first steps (`implicit` 0).
#[test]
fn the_memory_estimate_of_auto_heat_follows_its_longest_step() {
    let text = std::fs::read_to_string(repo().join("pipelines/eruption_small.toml")).expect("file");
    let items = |text: &str| {
        let input = PipelineInput::Text { name: "eruption_small".into(), text: text.into() };
        let (p, _) = volcano_run::build(&input, Some(2)).expect("build");
        let est = p.memory_estimate();
        let heat: Vec<String> =
            est.items.iter().filter(|i| i.what.starts_with("heat ")).map(|i| i.what.clone()).collect();
        (heat, est.peak_bytes(), p)
    };
    let (capped, capped_bytes, mut p) = items(&text);
    assert!(
        capped.contains(&"heat explicit pass".to_string()) && !capped.iter().any(|w| w == "heat solve"),
        "{capped:?}"
    );
    let long = text.replace("max_dt_s = 2e-3", "max_dt_s = 0.3");
    assert_ne!(long, text);
    let (uncapped, uncapped_bytes, _) = items(&long);
    assert!(uncapped.contains(&"heat solve".to_string()), "{uncapped:?}");
    assert!(uncapped.contains(&"heat pair coefficients".to_string()), "{uncapped:?}");
    assert!(uncapped_bytes > capped_bytes);
    for _ in 0..5 {
        let rec = p.step().expect("step");
        let heat = rec.stages.iter().find(|r| r.name == "heat").expect("heat");
        assert_eq!(heat.report.counters.get("implicit").copied().unwrap_or(0.0), 0.0);
    }
}
