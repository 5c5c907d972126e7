//! SPH validation at fast resolutions (optimised test build): hydrostatic equilibrium against rho g H, the dam
//! break's front and energy, and detection of an unstable time step.

use crate::common;

use common::*;
use volcano_core::{Phase, RunError};
use volcano_run::PipelineInput;
use volcano_run::RunFailure;

/// Runs `pipelines/hydrostatic.toml` (2000 particles, 2 s) and checks the settled state. The pressure at the
/// bottom is the interior pressure profile p(y), fitted by least squares over 0.05 < y < 0.3 m on every step of
/// the last 0.5 s and extrapolated to the floor y = 0. The fit takes the central particles only, whose kernel
/// support (2 spacings) never crosses a side wall: near a wall each solver's boundary term carries its own
/// discretisation bias (with the side-wall particles in, the fits move by 1-20 %, most for DFSPH), and the
/// comparison with rho g H is a statement about the fluid. Single particles carry the acoustic noise of WCSPH (a
/// 0.3 % density error is a 20 % pressure error at this stiffness), which the fit and the time average remove. H
/// is the free surface: the top particle centre plus half a spacing. Measured: p(0) -0.7 %, dp/dy -0.1 %; the
/// band is the 2 %.
#[test]
fn hydrostatic_tank_settles_to_rho_g_h() {
    let input = PipelineInput::File(repo().join("pipelines/hydrostatic.toml"));
    hydrostatic(input, "wcsph", 2.0, 0.02, 0.01);
}

/// The tank with the pressure solver swapped by its `type` line (plus `extra` settings of it), a 13 times larger
/// time step (4 ms, which the incompressible solvers allow) and 4 s to settle.
fn incompressible_tank(solver: &str, extra: &str) -> PipelineInput {
    let text = std::fs::read_to_string(repo().join("pipelines/hydrostatic.toml"))
        .expect("read")
        .replace(
            "type = \"wcsph\"\nstiffness_pa = 100000.0\nviscosity_alpha = 0.5",
            &format!("type = \"{solver}\"\nkinematic_viscosity_m2_s = 0.01\n{extra}"),
        )
        .replace("max_dt_s = 3e-4", "max_dt_s = 4e-3")
        .replace("end_time_s = 2.0", "end_time_s = 4.0");
    assert!(text.contains(solver) && text.contains("4e-3") && text.contains("4.0"));
    PipelineInput::Text { name: format!("hydrostatic_{solver}.toml"), text }
}

/// The tank's checks (see [`hydrostatic`]) with `extra` settings of the solver; returns its iterations. Each
/// tank runs once in the suite: the plain PCISPH tank is both its own test and the warm start's base (25 s of
/// the suite's CPU on the 2-core VM), so a second caller waits for the first's run and takes its iterations (a
/// run whose checks failed is run, and fails, again).
fn incompressible_hydrostatic(solver: &str, extra: &str, pressure_tol: f64) -> u64 {
    use std::collections::BTreeMap;
    use std::sync::{Arc, Mutex, OnceLock};
    type Runs = Mutex<BTreeMap<(String, String, u64), Arc<OnceLock<u64>>>>;
    static RUNS: Runs = Mutex::new(BTreeMap::new());
    let key = (solver.to_string(), extra.to_string(), pressure_tol.to_bits());
    let run = RUNS.lock().unwrap_or_else(|e| e.into_inner()).entry(key).or_default().clone();
    // The mean compression stays under the solver's 0.1 % tolerance (plus 10 % for the final iteration's rounding).
    *run.get_or_init(|| hydrostatic(incompressible_tank(solver, extra), solver, 4.0, pressure_tol, 0.0011))
}

/// PCISPH with the default extrapolated wall pressure: p(0) +1.1 %, dp/dy +0.6 %, max speed 0.016 m/s. Band 2 %
/// (the issue's). With `wall_pressure = "mirrored"` (the earlier default) the side walls drove a convection cell
/// (0.23 m/s) and the profile was 5.3 % too steep (`mirrored_walls_drive_a_convection_cell`).
#[test]
fn hydrostatic_tank_with_pcisph_meets_its_tolerance() {
    incompressible_hydrostatic("pcisph", "", 0.02);
}

/// PCISPH's momentum (heavy ball, restarted where the error rose; the scale files' `momentum = 0.3`) meets the
/// same checks of the settled tank in fewer iterations than the over-relaxation alone. Measured over the 4 s (1000
/// steps): 14,793 against 20,743 iterations (0.71), p(0) +1.1 % and dp/dy +0.6 % as without it. The bound, 0.85,
/// fails a momentum that keeps less than half of that gain (none at all gives 1).
#[test]
fn pcisph_momentum_settles_the_tank_in_fewer_iterations() {
    pcisph_settles_the_tank_in_fewer_iterations("relaxation = 1.5", "relaxation = 1.5\nmomentum = 0.3", 0.85);
}

/// PCISPH's tank with `tried` settings meets the tank's checks (2 % bands) in under `bound` times the iterations
/// of the tank with `base` settings.
fn pcisph_settles_the_tank_in_fewer_iterations(base: &str, tried: &str, bound: f64) {
    let before = incompressible_hydrostatic("pcisph", base, 0.02);
    let after = incompressible_hydrostatic("pcisph", tried, 0.02);
    eprintln!("tank iterations: {before} with {base:?}, {after} with {tried:?}");
    assert!((after as f64) < bound * before as f64, "{after} against {before} iterations");
}

/// PCISPH's warm start from 0.7 of the last step's pressure (`warm_start_share`, the scale files') meets the same
/// checks of the settled tank in fewer iterations than the default half. Measured over the 4 s: 17,888 against
/// 30,756 iterations (0.58), but the settling rings on: p(0) +1.8 % and dp/dy +1.5 % at 4 s (half: +1.1 %, +0.6 %),
/// the fastest particle at 0.094 m/s against 0.016, so the stage's default stays half for water. 0.9 and 1.0 blow
/// the tank up within 0.3 s, with more iterations or a tighter tolerance too (see the parameter's doc). The bound,
/// 0.75, fails a share that keeps less than 60 % of the gain.
#[test]
fn pcisph_larger_warm_start_settles_the_tank_in_fewer_iterations() {
    pcisph_settles_the_tank_in_fewer_iterations("", "warm_start_share = 0.7", 0.75);
}

/// DFSPH: p(0) +1.4 %, dp/dy +1.5 % after 4 s, max speed 0.056 m/s (one-sided walls, the earlier default: -2.7 %
/// and -2.4 %). Band 2 %.
#[test]
fn hydrostatic_tank_with_dfsph_meets_its_tolerance() {
    incompressible_hydrostatic("dfsph", "", 0.02);
}

/// The mirrored wall pressure (p_b = p_i) is a force field with a curl where the hydrostatic gradient runs along
/// a side wall (see `wall_pressure`): PCISPH's tank then never comes to rest. This pins the mechanism the default
/// avoids, and shows that the at-rest and pressure checks above can fail: measured max speed 0.23 m/s, dp/dy
/// +5.3 %.
#[test]
fn mirrored_walls_drive_a_convection_cell() {
    let m = tank_state(incompressible_tank("pcisph", "wall_pressure = \"mirrored\""), "pcisph", 4.0);
    let c = (9.81 * m.height_m).sqrt();
    assert!(m.max_speed > 0.075 * c, "max speed {} m/s: the circulation is gone", m.max_speed);
    assert!(-m.slope / 9810.0 - 1.0 > 0.03, "dp/dy = {:.0} Pa/m", m.slope);
}

/// What the settled tank gives: the fitted pressure profile p(y) = p0 + slope y over the central particles
/// (see `hydrostatic_tank_settles_to_rho_g_h`), the free-surface height, the largest mean compression and speed
/// of the last 0.5 s, and the final pipeline.
struct Tank {
    p0: f64,
    slope: f64,
    height_m: f64,
    max_error: f64,
    max_speed: f64,
    /// The solver's iterations over the whole run.
    iterations: u64,
    pipeline: volcano_core::Pipeline,
}

fn tank_state(input: PipelineInput, solver: &str, end_s: f64) -> Tank {
    let (mut p, _) = volcano_run::build(&input, Some(2)).expect("build");
    p.check_finite = true;
    let (mut sxx, mut sx, mut sy, mut sxy, mut n) = (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0.0f64);
    let mut top = 0.0f64;
    let mut max_speed_late = 0.0f64;
    let mut max_error_late = 0.0f64;
    let mut iterations = 0u64;
    while !p.finished() {
        let rec = p.step().expect("step");
        let solver_iterations = rec.stages.iter().find(|s| s.name == solver).and_then(|s| s.report.iterations);
        iterations += u64::from(solver_iterations.unwrap_or(0));
        if p.time_s() < end_s - 0.5 {
            continue;
        }
        let lava = p.store().phase(Phase::Lava);
        let x = lava.vec3("position").expect("x");
        let pr = lava.f32("pressure").expect("p");
        for (xi, pi) in x.iter().zip(pr) {
            let y = f64::from(xi.y);
            let central = (0.05..0.15).contains(&xi.x) && (0.05..0.15).contains(&xi.z);
            if (0.05..0.3).contains(&y) && central {
                let q = f64::from(*pi);
                sxx += y * y;
                sx += y;
                sy += q;
                sxy += y * q;
                n += 1.0;
            }
        }
        top = top.max(x.iter().map(|v| f64::from(v.y)).fold(0.0, f64::max));
        max_speed_late = max_speed_late.max(f64::from(p.max_speed()));
        let wc = rec.stages.iter().find(|s| s.name == solver).expect("solver");
        max_error_late = max_error_late.max(wc.report.residual.expect("mean density error"));
    }
    let slope = (n * sxy - sx * sy) / (n * sxx - sx * sx);
    let p0 = (sy - slope * sx) / n;
    Tank {
        p0,
        slope,
        height_m: top + 0.01,
        max_error: max_error_late,
        max_speed: max_speed_late,
        iterations,
        pipeline: p,
    }
}

fn hydrostatic(input: PipelineInput, solver: &str, end_s: f64, pressure_tol: f64, error_tol: f64) -> u64 {
    let Tank { p0, slope, height_m: h, max_error: max_error_late, max_speed: max_speed_late, iterations, pipeline: p } =
        tank_state(input, solver, end_s);
    let rho_g_h = 1000.0 * 9.81 * h;
    eprintln!(
        "hydrostatic ({solver}): p(0) = {p0:.0} Pa, rho g H = {rho_g_h:.0} Pa, dp/dy = {slope:.0} Pa/m, mean density error {max_error_late:.4}, max speed {max_speed_late:.3} m/s"
    );
    assert!((p0 - rho_g_h).abs() / rho_g_h < pressure_tol, "bottom pressure {p0:.0} Pa vs rho g H = {rho_g_h:.0} Pa");
    assert!((slope + 9810.0).abs() / 9810.0 < pressure_tol.max(0.05), "dp/dy = {slope:.0} Pa/m vs -rho g = -9810 Pa/m");
    assert!(max_error_late < error_tol, "mean density error {max_error_late} must stay under {error_tol}");
    // At rest: the fastest particle stays far below the wave speed sqrt(g H) = 2 m/s. Measured 0.016-0.056 m/s; a
    // spurious wall force drives a circulation of 0.2 m/s and more (PCISPH with mirrored walls: 0.23 m/s), which
    // the bound of 0.075 sqrt(g H) = 0.15 m/s catches.
    let c = (9.81 * h).sqrt();
    assert!(max_speed_late < 0.075 * c, "max speed {max_speed_late} m/s against sqrt(gH) = {c} m/s");
    // No particle left the tank (interior 0.2 x 0.5 x 0.2 m; half a spacing of penetration tolerated).
    let x = p.store().phase(Phase::Lava).vec3("position").expect("x");
    assert_eq!(x.len(), 2000);
    for v in x {
        assert!(v.x > -0.01 && v.x < 0.21 && v.y > -0.01 && v.z > -0.01 && v.z < 0.21, "escaped: {v:?}");
    }
    iterations
}

/// The default dam break at twice its spacing (1000 particles), 0.6 s.
fn coarse_dam_break() -> String {
    std::fs::read_to_string(repo().join("pipelines/dam_break.toml"))
        .expect("read")
        .replace("spacing_m = 0.01", "spacing_m = 0.02")
        .replace("end_time_s = 1.0", "end_time_s = 0.6")
        .replace("max_dt_s = 2e-4", "max_dt_s = 4e-4")
}

#[test]
fn dam_break_front_advances_and_energy_does_not_grow() {
    let out = temp_dir("dam");
    let text = coarse_dam_break().replace("seed = 1", "seed = 1\ncheck_finite = true");
    let o = run_text("dam_break.toml", &text, &out).expect("run");
    let frames = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STATS).expect("stats");
    assert_eq!(frames.len(), 31, "50 frames per second over 0.6 s, plus t = 0");
    let front: Vec<f64> = frames.iter().map(|f| f["extra"]["front_x_m"].as_f64().expect("front_x_m")).collect();
    assert!((front[0] - 0.19).abs() < 0.011, "starts at the column's edge: {}", front[0]);
    let wall = 0.8 - 0.02;
    let reach = front.iter().position(|&f| f >= wall).expect("the front reaches the far wall");
    for k in 1..=reach {
        assert!(front[k] >= front[k - 1] - 1e-3, "front retreats at frame {k}: {front:?}");
    }
    // Ritter's ideal front moves at 2 sqrt(g 2a) = 5.6 m/s and would reach the far wall (0.6 m away) at 0.11 s;
    // real fronts are slower (about 2 sqrt(g a) at first). Measured: 0.30 s, the frame after the front passed
    // 0.78 m. The band, 0.26-0.34 s, is two frames (0.02 s each) either side: a front 12 % faster or slower than
    // this one leaves it.
    let t_reach = frames[reach]["time_s"].as_f64().expect("t");
    eprintln!("dam break: the front reached the far wall at {t_reach} s");
    assert!((0.259..0.341).contains(&t_reach), "front reached the wall at {t_reach} s");
    let e: Vec<f64> = frames
        .iter()
        .map(|f| f["kinetic_energy_j"].as_f64().expect("ke") + f["potential_energy_j"].as_f64().expect("pe"))
        .collect();
    let e0 = e[0];
    let scale = frames[0]["potential_energy_j"].as_f64().expect("pe").abs();
    for (k, ek) in e.iter().enumerate() {
        // 1 % of the initial potential energy absorbs the elastic energy stored in the weakly compressible fluid.
        assert!(*ek <= e0 + 0.01 * scale, "energy grew at frame {k}: {ek} vs {e0}");
    }
    assert!(e.last().expect("e") < &(e0 - 0.05 * scale), "the flow dissipates energy");
    let lava = o.pipeline.store().phase(Phase::Lava);
    for v in lava.vec3("position").expect("x") {
        assert!(v.x > -0.01 && v.x < 0.81 && v.y > -0.01 && v.y < 0.61 && v.z > -0.01 && v.z < 0.11, "escaped: {v:?}");
    }
}

/// dt = 10 ms, 12 times the acoustic limit, with the CFL limit disabled: the run must stop as unstable, naming the
/// stage, the step and the quantity, with the log intact up to that step.
#[test]
fn an_unstable_time_step_is_detected_and_named() {
    let out = temp_dir("unstable");
    let text = coarse_dam_break().replace(
        "time_step = { policy = \"cfl\", cfl = 0.4, min_dt_s = 1e-6, max_dt_s = 4e-4 }",
        "time_step = { policy = \"fixed\", dt_s = 0.01 }",
    );
    assert!(text.contains("dt_s = 0.01"));
    let e = run_text("unstable.toml", &text, &out).expect_err("must blow up");
    let (step, log_path, msg) = match &e {
        RunFailure::Run { source, step, log_path } => {
            match source {
                RunError::Stage { stage, source: volcano_core::StageError::Unstable { quantity, .. }, .. } => {
                    assert_eq!(stage, "wcsph");
                    assert_eq!(quantity, "max density error");
                }
                RunError::Unstable { stage, quantity, fastest, .. } => {
                    assert_eq!(stage, "symplectic_euler");
                    assert!(quantity.contains("speed"));
                    // The fastest particle is named with what this step's forces gave it.
                    assert!(
                        fastest.starts_with("lava particle ") && fastest.contains("m/s from this step's accelerations"),
                        "{fastest}"
                    );
                }
                other => panic!("not reported as unstable: {other}"),
            }
            (*step, log_path.clone(), e.to_string())
        }
        other => panic!("{other:?}"),
    };
    assert!(step > 0 && step < 60, "detected within the blow-up, at step {step}");
    assert!(msg.contains(&format!("step {step}")), "{msg}");
    assert_eq!(channel_counts(&log_path)["/volcano/steps"], step);
    let ev = volcano_io::read_json(&log_path, volcano_io::run_log::TOPIC_EVENTS).expect("events");
    assert_eq!(ev.last().expect("event")["kind"], "error");
}

/// The coarse dam break's tank with its 1000-particle block raised, 0.2 m wide, to fall 0.3 m onto the floor
/// (2.4 m/s at impact), under PCISPH with the CFL policy at `cfl` up to `max_dt_s`, and `extra` pcisph lines.
pub fn falling_block(cfl: f64, max_dt_s: f64, extra: &str) -> String {
    falling_block_with("pcisph", cfl, max_dt_s, extra)
}

/// [`falling_block`] under `solver` (`pcisph`, `dfsph`), `extra` lines of its stage.
pub fn falling_block_with(solver: &str, cfl: f64, max_dt_s: f64, extra: &str) -> String {
    let text = coarse_dam_break()
        .replace("min_m = [0.0, 0.0, 0.0]\nmax_m = [0.2, 0.4, 0.1]", "min_m = [0.2, 0.3, 0.0]\nmax_m = [0.6, 0.5, 0.1]")
        .replace(
            "time_step = { policy = \"cfl\", cfl = 0.4, min_dt_s = 1e-6, max_dt_s = 4e-4 }",
            &format!("time_step = {{ policy = \"cfl\", cfl = {cfl}, min_dt_s = 1e-5, max_dt_s = {max_dt_s} }}"),
        )
        .replace(
            "type = \"wcsph\"\nstiffness_pa = 50000.0\nviscosity_alpha = 0.02",
            &format!("type = \"{solver}\"\nkinematic_viscosity_m2_s = 0.001\n{extra}"),
        );
    assert!(
        text.contains("min_m = [0.2, 0.3, 0.0]") && text.contains(&format!("cfl = {cfl}")) && text.contains(solver)
    );
    text
}

/// A step the pressure iterations cannot converge in is taken again, shorter (`divergence_dt_factor`): the
/// falling block at CFL 1 (10 ms steps in the fall, a spacing a step at impact) stops as unstable without it
/// (measured: PCISPH's prediction 109 % compressed at step 27); with 0.5 its diverged attempts are taken again
/// at half the step (measured: 2 retries), no accepted step diverged, and the pool it makes follows a run at
/// CFL 0.2 (2.5 ms steps at most, no divergence): the potential energy from the impact on within 3 % of the
/// fall's 26.5 J (measured: 0.36 J, 1.4 %; the run at CFL 0.4 is 0.39 J from it, the same).
#[test]
fn a_diverged_step_is_taken_again_shorter() {
    a_too_long_step_is_taken_again_shorter("pcisph");
}

/// DFSPH's verdict comes from the density where the step leads, not from its iterations: the falling block at
/// CFL 1 stops as unstable without it (measured: the state at step 28 compressed by 0.59 after a solve that had
/// converged in 4 iterations); with `divergence_dt_factor = 0.5` it lands (measured: 4 retries, 164 steps) and its
/// pool follows DFSPH's own run at CFL 0.2 within 3 % of the fall (measured: 0.72 J of 26.4, 2.7 %; DFSPH's run at
/// CFL 0.4 without retries is 0.83 J from it, so the retried run is as close as an ordinary step makes it).
#[test]
fn dfsph_takes_a_step_again_that_would_leave_the_fluid_compressed() {
    a_too_long_step_is_taken_again_shorter("dfsph");
}

/// The falling block at CFL 1 under `solver`: stops as unstable without retries; with them lands with at least
/// one retry, no accepted step marked diverged, and the pool's potential energy within 3 % of the fall of the
/// same solver's run at CFL 0.2.
fn a_too_long_step_is_taken_again_shorter(solver: &str) {
    let plain = run_text(
        &format!("drop_cfl1_{solver}.toml"),
        &falling_block_with(solver, 1.0, 0.01, ""),
        &temp_dir(&format!("drop-plain-{solver}")),
    );
    match plain {
        Err(RunFailure::Run { source: RunError::Stage { stage, .. } | RunError::Unstable { stage, .. }, .. }) => {
            assert!(stage == solver || stage == "symplectic_euler", "{stage}")
        }
        other => panic!("{solver} at CFL 1 without retries must stop as unstable: {:?}", other.map(|o| o.steps)),
    }
    let (dir, ref_dir) = (temp_dir(&format!("drop-retry-{solver}")), temp_dir(&format!("drop-ref-{solver}")));
    let text = falling_block_with(solver, 1.0, 0.01, "divergence_dt_factor = 0.5");
    let o = run_text(&format!("drop_retry_{solver}.toml"), &text, &dir).expect("with retries the block lands");
    let steps = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STEPS).expect("steps");
    let retries: u64 = steps.iter().map(|s| s["retries"].as_u64().unwrap_or(0)).sum();
    let diverged = steps
        .iter()
        .filter(|s| {
            s["stages"]
                .as_array()
                .expect("stages")
                .iter()
                .any(|t| t["name"] == solver && t["counters"]["diverged"] != 0.0)
        })
        .count();
    eprintln!(
        "{solver}: falling block at CFL 1: {retries} retries, {diverged} accepted steps diverged, {} steps",
        steps.len()
    );
    assert!(retries >= 1, "the impact was taken again");
    assert_eq!(o.retries, retries, "the run's summary counts the log's retries");
    assert_eq!(diverged, 0, "an accepted step diverged");
    let reference =
        run_text(&format!("drop_ref_{solver}.toml"), &falling_block_with(solver, 0.2, 0.0025, ""), &ref_dir)
            .expect("reference");
    let pe = |o: &volcano_run::RunOutcome| -> Vec<(f64, f64)> {
        volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STATS)
            .expect("stats")
            .iter()
            .map(|f| (f["time_s"].as_f64().expect("t"), f["potential_energy_j"].as_f64().expect("pe")))
            .collect()
    };
    let (a, b) = (pe(&reference), pe(&o));
    assert_eq!(a.len(), b.len());
    let fall = a[0].1 - a.iter().map(|f| f.1).fold(f64::INFINITY, f64::min);
    let worst = a.iter().zip(&b).filter(|(f, _)| f.0 >= 0.26).map(|(f, g)| (f.1 - g.1).abs()).fold(0.0, f64::max);
    eprintln!("pool's potential energy within {worst:.3} J of the CFL 0.2 run (fall {fall:.2} J)");
    assert!(worst < 0.03 * fall, "the retried run's pool is {worst} J from the reference's (fall {fall} J)");
    let lava = o.pipeline.store().phase(Phase::Lava);
    for v in lava.vec3("position").expect("x") {
        assert!(v.x > -0.01 && v.x < 0.81 && v.y > -0.01 && v.y < 0.61 && v.z > -0.01 && v.z < 0.11, "escaped: {v:?}");
    }
}

/// Swapping WCSPH for an incompressible solver by the `type` line: at dt = 1 ms (WCSPH's reference runs at its
/// CFL-limited 4e-4 s) the fronts agree within 3 % of the tank length at every frame (measured: PCISPH 1.1 %,
/// DFSPH see its test), and the iterations are logged.
fn front_agrees_with_wcsph(solver: &str) {
    let (dir_a, dir_b) = (temp_dir(&format!("front-wcsph-{solver}")), temp_dir(&format!("front-{solver}")));
    let reference = run_text("dam_wcsph.toml", &coarse_dam_break(), &dir_a).expect("wcsph");
    let text = coarse_dam_break()
        .replace(
            "time_step = { policy = \"cfl\", cfl = 0.4, min_dt_s = 1e-6, max_dt_s = 4e-4 }",
            "time_step = { policy = \"fixed\", dt_s = 0.001 }",
        )
        .replace(
            "type = \"wcsph\"\nstiffness_pa = 50000.0\nviscosity_alpha = 0.02",
            &format!("type = \"{solver}\"\nkinematic_viscosity_m2_s = 0.001"),
        );
    assert!(text.contains(solver) && text.contains("dt_s = 0.001"));
    let out = run_text(&format!("dam_{solver}.toml"), &text, &dir_b).expect(solver);
    let fronts = |o: &volcano_run::RunOutcome| -> Vec<(f64, f64)> {
        volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STATS)
            .expect("stats")
            .iter()
            .map(|f| (f["time_s"].as_f64().expect("t"), f["extra"]["front_x_m"].as_f64().expect("front")))
            .collect()
    };
    let (a, b) = (fronts(&reference), fronts(&out));
    assert_eq!(a.len(), b.len());
    let mut worst = 0.0f64;
    for ((ta, fa), (tb, fb)) in a.iter().zip(&b) {
        assert!((ta - tb).abs() < 1e-9);
        worst = worst.max((fa - fb).abs() / 0.8);
        assert!((fa - fb).abs() < 0.03 * 0.8, "t = {ta}: wcsph {fa} vs {solver} {fb}");
    }
    eprintln!("{solver}: largest front deviation from wcsph {:.2} % of the tank", 100.0 * worst);
    let steps = volcano_io::read_json(&out.log_path, volcano_io::run_log::TOPIC_STEPS).expect("steps");
    let it = steps[100]["stages"].as_array().expect("stages").iter().find(|s| s["name"] == solver).expect(solver)
        ["iterations"]
        .as_u64()
        .expect("iterations are logged");
    assert!((2..=100).contains(&it), "{it} iterations");
}

#[test]
fn pcisph_front_agrees_with_wcsph() {
    front_agrees_with_wcsph("pcisph");
}

#[test]
fn dfsph_front_agrees_with_wcsph() {
    front_agrees_with_wcsph("dfsph");
}

/// The stability advantage: at dt = 2 ms (4.7 times WCSPH's acoustic limit of 4.3e-4 s) WCSPH fails, reported
/// as such (here a particle shot through the wall and out of the domain), while PCISPH and DFSPH run the whole
/// 0.6 s and keep every particle in the tank. Measured on this scene (fixed dt, 1 ms to 5 ms): WCSPH survives up
/// to 1.5 ms, PCISPH and DFSPH up to 4 ms (PCISPH with the mirrored walls of before: 2 ms).
#[test]
fn incompressible_solvers_survive_a_time_step_wcsph_cannot() {
    let with = |solver_lines: &str| {
        coarse_dam_break()
            .replace(
                "time_step = { policy = \"cfl\", cfl = 0.4, min_dt_s = 1e-6, max_dt_s = 4e-4 }",
                "time_step = { policy = \"fixed\", dt_s = 0.002 }",
            )
            .replace("type = \"wcsph\"\nstiffness_pa = 50000.0\nviscosity_alpha = 0.02", solver_lines)
    };
    let wc = run_text("wcsph_2ms.toml", &with("type = \"wcsph\""), &temp_dir("stab-wcsph"));
    match wc {
        Err(RunFailure::Run { source: RunError::Stage { source, .. }, .. }) => {
            assert!(
                matches!(source, volcano_core::StageError::Unstable { .. } | volcano_core::StageError::Escaped { .. }),
                "{source}"
            );
        }
        Err(RunFailure::Run { source: RunError::Unstable { .. } | RunError::NonFinite { .. }, .. }) => {}
        other => panic!("WCSPH at 2 ms must stop as unstable: {:?}", other.map(|o| o.steps)),
    }
    for solver in ["pcisph", "dfsph"] {
        let text = with(&format!("type = \"{solver}\"\nkinematic_viscosity_m2_s = 0.001"));
        assert!(text.contains(solver) && text.contains("dt_s = 0.002"));
        let o = run_text(&format!("{solver}_2ms.toml"), &text, &temp_dir(&format!("stab-{solver}")))
            .unwrap_or_else(|e| panic!("{solver} at 2 ms: {e}"));
        assert!((o.time_s - 0.6).abs() < 1e-9, "{solver} ran to {} s", o.time_s);
        for v in o.pipeline.store().phase(Phase::Lava).vec3("position").expect("x") {
            assert!(
                v.x > -0.01 && v.x < 0.81 && v.y > -0.01 && v.y < 0.61 && v.z > -0.01 && v.z < 0.11,
                "{solver}: escaped: {v:?}"
            );
        }
    }
}

/// The dimensionless front Z = x / a of a run of `pipelines/dam_break_martin_moyce.toml` at the experiment's times
/// T = t sqrt(2 g / a) of `pipelines/data/martin_moyce_1952_n2.csv` (linear between the 5 ms frames, the
/// sweeps' `ReferenceCurve::at`), `shift_t`
/// later in T (a run started that much later).
fn martin_moyce_fronts(o: &volcano_run::RunOutcome, experiment: &[(f64, f64)], a: f64, shift_t: f64) -> Vec<f64> {
    let k = (2.0 * 9.81 / a).sqrt();
    let points = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STATS)
        .expect("stats")
        .iter()
        .map(|f| (f["time_s"].as_f64().expect("t") * k + shift_t, f["extra"]["front_x_m"].as_f64().expect("front") / a))
        .collect();
    let run = volcano_io::sweep::ReferenceCurve { stat: "Z".into(), points };
    // Before the shifted run starts its front is the column's edge, Z at its first frame.
    experiment.iter().map(|&(t, _)| run.at(t * k).unwrap_or(run.points[0].1)).collect()
}

fn rms(a: &[f64], b: &[f64]) -> f64 {
    (a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>() / a.len() as f64).sqrt()
}

/// The dam break against Martin and Moyce (1952), Table 2 (n^2 = 2), with each solver at 0.02 m (1000
/// particles, to the file's end; the README gives 8k / 30k / 64k and SPlisHSPlasH). Three numbers per solver,
/// each checked against what was measured with a margin that a wrong front leaves:
/// * the RMS deviation of Z from the experiment's 15 points: WCSPH 0.199, PCISPH 0.293, DFSPH 0.301 (band +-0.05,
///   2 % of the mean Z);
/// * the same after the best time shift (searched over 0-0.8 in T): 0.038-0.042 at shifts of 0.16-0.24, i.e. the
///   lead is a time offset (the experiment released its column by taking its restraint away, which takes time;
///   a run releases it at once), with the shape of Z(T) the experiment's. Band: under 0.06 with the shift in 0.1-0.35;
/// * the front speed dZ/dT over the last 9 points (T >= 1.98) against the experiment's 1.361: WCSPH 1.004,
///   PCISPH 1.039, DFSPH 1.070 times it (band +-0.025).
///
/// Checked that the bands catch a wrong flow: WCSPH with gravity 5 % low gives RMS 0.132 (out), 0.047 after a
/// shift of 0.10 (at the edge), late speed 0.987.
#[test]
fn the_dam_break_follows_martin_and_moyce() {
    let dir = repo().join("pipelines");
    let csv = std::fs::read_to_string(dir.join("data/martin_moyce_1952_n2.csv")).expect("experiment");
    let experiment = volcano_io::sweep::ReferenceCurve::parse("martin_moyce_1952_n2.csv", &csv).expect("csv");
    assert_eq!(experiment.stat, "front_x_m");
    assert_eq!(experiment.points.len(), 15);
    let a = 0.2;
    let z_exp: Vec<f64> = experiment.points.iter().map(|p| p.1 / a).collect();
    let t_exp: Vec<f64> = experiment.points.iter().map(|p| p.0 * (2.0 * 9.81 / a).sqrt()).collect();
    let late: Vec<usize> = (0..t_exp.len()).filter(|&i| t_exp[i] >= 1.95).collect();
    assert_eq!(late.len(), 9);
    let late_points = |z: &[f64]| late.iter().map(|&i| (t_exp[i], z[i])).collect::<Vec<(f64, f64)>>();
    let speed_exp = fitted_slope(&late_points(&z_exp));
    assert!((speed_exp - 1.361).abs() < 2e-3, "{speed_exp}");
    for (solver, raw, speed, max_dt) in
        [("wcsph", 0.199, 1.004, "4e-4"), ("pcisph", 0.293, 1.039, "1e-3"), ("dfsph", 0.301, 1.070, "1e-3")]
    {
        let settings =
            [format!("solver={solver}"), "scene.spacing_m=0.02".into(), format!("scene.time_step.max_dt_s={max_dt}")];
        let out = temp_dir(&format!("martin-moyce-{solver}"));
        let o = run_pipeline_file("dam_break_martin_moyce.toml", &settings, &out).expect(solver);
        assert!((o.time_s - 0.36).abs() < 1e-9, "{solver} ran to its end");
        let z = martin_moyce_fronts(&o, &experiment.points, a, 0.0);
        let e_raw = rms(&z, &z_exp);
        let (e_shift, shift) = (0..=80)
            .map(|k| {
                let s = 0.01 * f64::from(k);
                (rms(&martin_moyce_fronts(&o, &experiment.points, a, s), &z_exp), s)
            })
            .fold((f64::INFINITY, 0.0), |best, x| if x.0 < best.0 { x } else { best });
        let ratio = fitted_slope(&late_points(&z)) / speed_exp;
        eprintln!(
            "Martin-Moyce {solver} at 0.02 m: RMS dZ {e_raw:.3}, {e_shift:.3} after a shift of {shift:.2} in T; late \
             front speed {ratio:.3} x the experiment's"
        );
        assert!((e_raw - raw).abs() < 0.05, "{solver}: RMS {e_raw} against the measured {raw}");
        assert!(e_shift < 0.06 && (0.1..0.35).contains(&shift), "{solver}: {e_shift} after shifting by {shift}");
        assert!(
            (ratio - speed).abs() < 0.025,
            "{solver}: late front speed {ratio} x the experiment's, measured {speed}"
        );
    }
}
