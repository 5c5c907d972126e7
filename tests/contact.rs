//! Fluid-rigid collision (eq 6) and ground friction (eq 8-9) on their own: particles without pressure (so
//! nothing but the collision keeps them out of the ground), landing on a plate or on solid lava, and sliding
//! on an incline against Coulomb's law; and a block held up by a pressure solver sliding by Coulomb.

use crate::common;

use common::fitted_slope;
use volcano_core::{Phase, Pipeline};
use volcano_run::PipelineInput;

fn build(text: String) -> Pipeline {
    let input = PipelineInput::Text { name: "contact.toml".into(), text };
    volcano_run::build(&input, Some(2)).expect("build").0
}

const S: f64 = 0.05;

/// A 5 x 1 x 5 patch of lava, 0.2 m above a plate, thrown at (1, -2, 0) m/s; gravity and integration, then
/// `stages` (collision, friction) after the integrator. The lava particles do not interact with each other.
fn landing(stages: &str, floor: &str, end_s: f64) -> Pipeline {
    build(landing_text(stages, floor, end_s))
}

fn landing_text(stages: &str, floor: &str, end_s: f64) -> String {
    format!(
        r#"
[scene]
domain_min_m = [-1.0, -2.0, -2.0]
domain_max_m = [3.0, 1.0, 2.0]
spacing_m = {S}
end_time_s = {end_s}
output_every_s = 1.0
time_step = {{ policy = "fixed", dt_s = 0.002 }}

[[block]]
type = "fluid_box"
min_m = [0.0, 0.2, 0.0]
max_m = [0.25, 0.25, 0.25]
velocity_m_s = [1.0, -2.0, 0.0]

{floor}

[[stage]]
type = "gravity"

[[stage]]
type = "symplectic_euler"

{stages}
"#
    )
}

const PLATE: &str = r#"
[[block]]
type = "boundary_plane"
point_m = [0.5, 0.0, 0.125]
normal = [0.0, 1.0, 0.0]
size_m = 3.0

[[stage]]
type = "neighbor_search"
pairs = [["lava", "boundary"]]
"#;

fn lava(p: &Pipeline) -> (Vec<glam::Vec3A>, Vec<glam::Vec3A>) {
    let l = p.store().phase(Phase::Lava);
    (l.vec3("position").expect("x").to_vec(), l.vec3("velocity").expect("v").to_vec())
}

/// Without collision the particles fall through the plate; with it they land and stay at least the boundary
/// spacing r0 from every plate particle (the method's invariant for a flat wall, whose particles share one
/// normal: the correction by the deepest penetration along it clears all of them), with no velocity into it,
/// and at the first contact the tangential velocity is epsilon times the predicted one (eq 6).
#[test]
fn collision_keeps_particles_out_of_the_ground_and_applies_eq_6() {
    let mut free = landing("", PLATE, 0.4);
    while !free.finished() {
        free.step().expect("step");
    }
    assert!(lava(&free).0.iter().all(|x| x.y < -0.5), "without collision the lava falls through the plate");

    let eps = 0.8f32;
    let mut p = landing(&format!("[[stage]]\ntype = \"collision\"\nepsilon = {eps}"), PLATE, 0.4);
    let mut landed_at = None;
    while !p.finished() {
        let (_, v_before) = lava(&p);
        let rec = p.step().expect("step");
        let contacts =
            rec.stages.iter().find(|s| s.name == "collision").expect("collision").report.counters["contacts"];
        let (x, v) = lava(&p);
        let plate = p.store().phase(Phase::Boundary).vec3("position").expect("plate");
        for xi in &x {
            let d = plate.iter().map(|b| (*xi - *b).length()).fold(f32::INFINITY, f32::min);
            assert!(f64::from(d) >= S - 1e-5, "a particle is {d} m from the plate, within r0: {xi:?}");
        }
        if contacts > 0.0 && landed_at.is_none() {
            assert_eq!(contacts, 25.0, "the patch lands at once");
            // Predicted tangential velocity: the one before the step plus g dt (no tangential gravity).
            for (vb, va) in v_before.iter().zip(&v) {
                assert!((va.x - eps * vb.x).abs() < 1e-5, "eq 6: {} after {} with epsilon {eps}", va.x, vb.x);
                assert!(va.y.abs() < 1e-6, "no normal velocity into the plate: {}", va.y);
            }
            landed_at = Some(p.time_s());
        }
    }
    let t = landed_at.expect("the patch landed");
    // Free fall from 0.225 m at 2 m/s down to the contact height s/2: t = 0.09 s.
    assert!((0.07..0.11).contains(&t), "landed at {t} s");
}

/// A floor of solid lava (a cold layer that state_transition makes solid, held by skip_solid) stops the falling
/// patch when the collision treats solid lava as an obstacle, and lets it through when it does not.
#[test]
fn solid_lava_is_an_obstacle() {
    for solid_lava in [true, false] {
        let mut p = solid_floor_landing(solid_lava, 0.4);
        while !p.finished() {
            p.step().expect("step");
        }
        let (x, _) = lava(&p);
        let t = p.store().phase(Phase::Lava).f32("temperature").expect("T").to_vec();
        let lowest = x.iter().zip(&t).filter(|(_, t)| **t > 1200.0).map(|(x, _)| x.y).fold(f32::INFINITY, f32::min);
        eprintln!("solid_lava = {solid_lava}: lowest patch particle at y = {lowest:.3} m");
        if solid_lava {
            // The solid floor's top layer is at -s/2. A particle over a hollow of that layer (between four of
            // its particles) is clear of all of them from sqrt(r0^2 - 2 (s/2)^2) = 0.71 s above it.
            assert!(lowest > (0.707 * S - 0.5 * S) as f32 - 1e-4, "the patch went into the solid lava: {lowest}");
        } else {
            assert!(lowest < -0.2, "without solid_lava the patch passes through: {lowest}");
        }
    }
}

/// The correction is the least move along the average normal that clears every solid lava particle the
/// particle touched (the sphere test's depth): after each step a particle in contact is exactly r0 from the
/// nearest solid particle, none nearer. The plane depth r0 - (x_i - x_b) . n_ave moved a particle over a hollow
/// of the solid floor a whole r0 over the layer's centres, 1.22 r0 from its four particles (and at the 4.4 mm
/// lava block's landing pushed fluid beside fresh crust onto the fluid above it).
#[test]
fn the_correction_from_solid_lava_is_the_least_that_clears_it() {
    let mut p = solid_floor_landing(true, 0.3);
    let (mut contacts, mut worst) = (0usize, 0.0f32);
    while !p.finished() {
        p.step().expect("step");
        let l = p.store().phase(Phase::Lava);
        let (x, n) = (l.vec3("position").expect("x"), l.vec3("contact_normal").expect("contact normal"));
        let solid: Vec<glam::Vec3A> = x
            .iter()
            .zip(l.u8("state").expect("state"))
            .filter(|(_, s)| volcano_core::attrs::is_solid(**s))
            .map(|(x, _)| *x)
            .collect();
        for (xi, ni) in x.iter().zip(n) {
            if *ni == glam::Vec3A::ZERO {
                continue;
            }
            let d = solid.iter().map(|b| (*xi - *b).length()).fold(f32::INFINITY, f32::min);
            contacts += 1;
            worst = worst.max((d - S as f32).abs());
        }
    }
    eprintln!("{contacts} contacts with solid lava, nearest solid particle within {worst:e} m of r0");
    assert!(contacts >= 25, "the patch landed on the solid floor: {contacts} contacts");
    assert!(worst < 1e-5, "a particle in contact ended {worst} m from r0 of the nearest solid particle");
}

/// The hot patch landing on a floor of solid lava (a cold layer that state_transition makes solid), lava
/// against lava only, with the collision's `solid_lava` as given, for `end_s` seconds.
fn solid_floor_landing(solid_lava: bool, end_s: f64) -> Pipeline {
    let floor = r#"
[[block]]
type = "fluid_box"
min_m = [-0.5, -0.1, -0.5]
max_m = [1.0, 0.0, 0.75]
temperature_k = 900.0
"#;
    build_hot_patch(landing_text(
        &format!("[[stage]]\ntype = \"collision\"\nmountain = false\nsolid_lava = {solid_lava}"),
        &format!(
            "{floor}\n[[stage]]\ntype = \"neighbor_search\"\npairs = [[\"lava\", \"lava\"]]\n\n\
             [[stage]]\ntype = \"state_transition\"\nsolidify_k = 1000.0\nmelt_k = 1200.0\n\
             liquid_conductivity_m2_s = 1e-6\nsolid_conductivity_m2_s = 1e-6"
        ),
        end_s,
    ))
}

/// The landing scene's patch block with a temperature above T_melt, and skip_solid on the integrator.
fn build_hot_patch(text: String) -> Pipeline {
    let text = text
        .replace("velocity_m_s = [1.0, -2.0, 0.0]", "velocity_m_s = [1.0, -2.0, 0.0]\ntemperature_k = 1500.0")
        .replace("type = \"symplectic_euler\"", "type = \"symplectic_euler\"\nskip_solid = true");
    assert!(text.contains("temperature_k = 1500.0") && text.contains("skip_solid"));
    build(text)
}

/// A lava block 0.25 x `height` x 0.25 m at `spacing`, sliding at 2 m/s over a 6 m plate under gravity tilted by
/// 20 degrees (an incline), with the extra `[scene]` lines and the `stages`.
fn incline(spacing: f64, scene: &str, height: f64, stages: &str) -> String {
    let theta = 20f64.to_radians();
    let (gx, gy) = (9.81 * theta.sin(), -9.81 * theta.cos());
    format!(
        "[scene]\nspacing_m = {spacing}\ngravity_m_s2 = [{gx}, {gy}, 0.0]\noutput_every_s = 1.0\n\
         time_step = {{ policy = \"fixed\", dt_s = 0.001 }}\n{scene}\n\n\
         [[block]]\ntype = \"fluid_box\"\nmin_m = [0.0, 0.0, 0.0]\nmax_m = [0.25, {height}, 0.25]\nvelocity_m_s = [2.0, 0.0, 0.0]\n\n\
         [[block]]\ntype = \"boundary_plane\"\npoint_m = [2.0, 0.0, 0.125]\nnormal = [0.0, 1.0, 0.0]\nsize_m = 6.0\n\n{stages}"
    )
}

/// A patch sliding down an incline of 20 degrees (gravity tilted over a flat plate) at 2 m/s: with friction
/// factor lambda it accelerates at g (sin - lambda cos) (Coulomb); with lambda 0.6 > tan(20 deg) it decelerates,
/// stops when the formula says, and stays (friction never reverses it, and holds it against the slope).
///
/// With the default plane contact the plate is flat: the velocity follows the line within 0.5 % of v0 at
/// every step, the stop comes within 1 % of the predicted time, and the patch stays put to 0.1 mm.
///
/// With the paper's sphere test (`contact = "particles"`) a single particle touches the plate only now and
/// then: it slides over the bumps of the plate's lattice, falls into a hollow until it is within r0 of the
/// plate particles, and then gets the whole normal impulse of that fall at once (eq 8), so friction comes in
/// bursts whose impulse over time is still Coulomb's (measured: up to 15 % of v0 off the line between bursts).
/// Checked there: the fitted acceleration within 3 %, the stop at the first burst after the predicted time,
/// and a creep at rest under a spacing (measured 3.6 cm in 0.54 s, the free falls between contacts sliding
/// down the slope: the reason plane contact is the default).
#[test]
fn sliding_on_an_incline_follows_coulomb() {
    let theta = 20f64.to_radians();
    let g = 9.81;
    for (contact, lambda) in [("plane", 0.2f64), ("plane", 0.6), ("particles", 0.2), ("particles", 0.6)] {
        let exact = contact == "plane";
        let text = incline(
            S,
            "end_time_s = 1.5\ndomain_min_m = [-1.5, -0.5, -3.5]\ndomain_max_m = [5.5, 0.5, 3.5]",
            0.05,
            &format!(
                "[[stage]]\ntype = \"neighbor_search\"\npairs = [[\"lava\", \"boundary\"]]\n\n[[stage]]\ntype = \"gravity\"\n\n\
                 [[stage]]\ntype = \"symplectic_euler\"\n\n[[stage]]\ntype = \"collision\"\ncontact = \"{contact}\"\n\n\
                 [[stage]]\ntype = \"friction\"\nlambda = {lambda}\n"
            ),
        );
        let mut p = build(text);
        let a = g * (theta.sin() - lambda * theta.cos());
        let t_stop = if a < 0.0 { 2.0 / -a } else { f64::INFINITY };
        let (mut samples, mut stopped_at, mut creep, mut worst) = (Vec::new(), None, 0.0f64, 0.0f64);
        while !p.finished() {
            p.step().expect("step");
            let t = p.time_s();
            let (x, v) = lava(&p);
            assert!(v.iter().all(|v| v.x >= 0.0), "friction reversed a particle");
            let mean = v.iter().map(|v| f64::from(v.x)).sum::<f64>() / v.len() as f64;
            let x_mean = x.iter().map(|x| f64::from(x.x)).sum::<f64>() / x.len() as f64;
            if (t - t_stop).abs() > 0.002 {
                worst = worst.max((mean - (2.0 + a * t).max(0.0)).abs() / 2.0);
            }
            if stopped_at.is_none() && mean > 0.0 {
                samples.push((t, mean));
            } else if stopped_at.is_none() {
                stopped_at = Some((t, x_mean));
            }
            if let Some((_, xs)) = stopped_at {
                creep = x_mean - xs;
            }
        }
        let fit = fitted_slope(&samples);
        let stopped = stopped_at.map(|s| s.0);
        eprintln!(
            "incline, {contact} contact, lambda {lambda}: fitted acceleration {fit:.3} m/s^2 (Coulomb {a:.3}), largest deviation {:.2} % of v0, stopped at {stopped:?} (predicted {t_stop:.3} s), crept {creep:.4} m",
            100.0 * worst
        );
        assert!((fit - a).abs() < 0.03 * a.abs(), "{contact}, lambda {lambda}: acceleration {fit} vs {a}");
        if exact {
            assert!(worst < 0.005, "plane contact: velocity off Coulomb's line by {worst} of v0");
            assert!(creep.abs() < 1e-4, "plane contact: crept {creep} m");
        } else {
            assert!(creep.abs() < S, "particle contact: crept {creep} m");
        }
        match stopped {
            Some(ts) if a < 0.0 => {
                let late = if exact { 0.01 * t_stop } else { 0.06 };
                assert!(ts >= t_stop - 0.01 && ts < t_stop + late, "stopped at {ts} s, predicted {t_stop} s");
            }
            None if a > 0.0 => {}
            other => panic!("{contact}, lambda {lambda}: stop at {other:?}, predicted {t_stop}"),
        }
    }
}

/// A block of lava (0.25 x 0.2 x 0.25 m, 800 particles at 0.025 m, 2600 kg/m^3, stiff: 2.6e5 Pa*s in the
/// implicit viscosity, so that it slides as a block and does not slump) sliding down the 20 degree incline at
/// 2 m/s with a pressure solver holding it up: the whole block must follow Coulomb, a = g (sin - lambda cos),
/// since the ground carries all of its weight. The bottom layer holds its own weight and the weight of the
/// seven layers above, which reaches it through the pressure (and, as it settles, the viscous stress) and is
/// held by the walls' pressure push and the collision's projection: the friction's normal load is that ground
/// reaction (the step's velocity change less every acceleration that did not come from the ground). Before,
/// the load was the particle's velocity change less gravity, its own weight alone whatever pressed it down:
/// measured on this block, 3.11 m/s^2 against Coulomb's 1.51 (an eighth of the friction, the bottom layer's
/// own weight; with a 2600 Pa*s block, which slumps, 2.76). Measured now: PCISPH 1.493 / -2.137 m/s^2 and DFSPH 1.508 / -2.146 at lambda 0.2 / 0.6 (Coulomb
/// 1.512 / -2.176; without friction the block accelerates at 3.347 where g sin = 3.355). Band: 3 % of
/// Coulomb's acceleration.
#[test]
fn a_block_held_up_by_a_pressure_solver_slides_by_coulomb() {
    let theta = 20f64.to_radians();
    let g = 9.81;
    for (solver, lambda) in [("pcisph", 0.2f64), ("pcisph", 0.6), ("dfsph", 0.2), ("dfsph", 0.6)] {
        let text = incline(
            0.025,
            "end_time_s = 0.6\nrest_density_kg_m3 = 2600.0\ndomain_min_m = [-1.5, -0.3, -3.5]\ndomain_max_m = [5.5, 0.6, 3.5]",
            0.2,
            &format!(
                "[[stage]]\ntype = \"neighbor_search\"\n\n[[stage]]\ntype = \"boundary_volume\"\n\n[[stage]]\ntype = \"gravity\"\n\n\
                 [[stage]]\ntype = \"viscosity\"\nmethod = \"implicit\"\nviscosity_pa_s = 260000.0\nwalls = false\n\n\
                 [[stage]]\ntype = \"{solver}\"\n\n[[stage]]\ntype = \"symplectic_euler\"\n\n[[stage]]\ntype = \"collision\"\n\n\
                 [[stage]]\ntype = \"friction\"\nlambda = {lambda}\n"
            ),
        );
        let mut p = build(text);
        let a = g * (theta.sin() - lambda * theta.cos());
        // The mean downhill velocity from 0.1 s on (after the block has settled onto the plate), fitted.
        let mut samples = Vec::new();
        while !p.finished() {
            p.step().expect("step");
            let (_, v) = lava(&p);
            assert_eq!(v.len(), 800);
            if p.time_s() >= 0.1 {
                samples.push((p.time_s(), v.iter().map(|v| f64::from(v.x)).sum::<f64>() / v.len() as f64));
            }
        }
        let fit = fitted_slope(&samples);
        eprintln!("block under {solver}, lambda {lambda}: acceleration {fit:.3} m/s^2 (Coulomb {a:.3})");
        assert!((fit - a).abs() < 0.03 * a.abs(), "{solver}, lambda {lambda}: acceleration {fit} vs Coulomb's {a}");
    }
}

/// The neighbour search reports each list's pairs (`pairs_<query>_<grid>`) and their sum (`pairs`), what
/// `volcano inspect` tallies: on a patch of lava resting just over the plate (nothing moves it), the counts of a
/// brute-force search within the kernel's support (the lava-lava list holds both directions of a pair, without a
/// particle's own).
#[test]
fn neighbour_search_reports_each_lists_pairs() {
    let text = format!(
        r#"
[scene]
domain_min_m = [-1.0, -2.0, -2.0]
domain_max_m = [3.0, 1.0, 2.0]
spacing_m = {S}
end_time_s = 0.004
output_every_s = 1.0
time_step = {{ policy = "fixed", dt_s = 0.002 }}

[[block]]
type = "fluid_box"
min_m = [0.0, 0.03, 0.0]
max_m = [0.25, 0.13, 0.25]
{}"#,
        PLATE.replace(r#"[["lava", "boundary"]]"#, r#"[["lava", "lava"], ["lava", "boundary"]]"#)
    );
    let mut p = build(text);
    let rec = p.step().expect("step");
    let c = &rec.stages.iter().find(|s| s.name == "neighbor_search").expect("search").report.counters;
    let h = p.scene().support_m();
    let x = p.store().phase(Phase::Lava).vec3("position").expect("x");
    let b = p.store().phase(Phase::Boundary).vec3("position").expect("plate");
    let within = |a: &[glam::Vec3A], q: glam::Vec3A, skip: Option<usize>| {
        a.iter().enumerate().filter(|&(k, y)| Some(k) != skip && (q - *y).length() < h).count()
    };
    let ll: usize = x.iter().enumerate().map(|(i, q)| within(x, *q, Some(i))).sum();
    let lb: usize = x.iter().map(|q| within(b, *q, None)).sum();
    assert!(ll > 0 && lb > 0, "both lists hold pairs: {ll} lava-lava, {lb} lava-boundary");
    assert_eq!(c["pairs_lava_lava"], ll as f64, "{c:?}");
    assert_eq!(c["pairs_lava_boundary"], lb as f64, "{c:?}");
    assert_eq!(c["pairs"], (ll + lb) as f64, "{c:?}");
}
