//! The lava experiment scenes of the paper, run as shipped (shortened where a test need not wait): the slope of
//! Fig. 6 with constant and temperature-dependent viscosity, and the CASA mountain of Fig. 7 with and without
//! ground friction.

use crate::common;

use common::*;
use volcano_core::Phase;

/// Runs a shipped pipeline to its end time (every shipped file runs to its end in the suite: see
/// tests/scenes.rs); returns the frame statistics.
fn frames_to_end(file: &str) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(repo().join("pipelines").join(file)).expect("read");
    let out = temp_dir(file);
    let o = run_text(file, &text, &out).expect("run");
    assert!(!o.pipeline.store().phase(Phase::Lava).is_empty());
    assert!((o.time_s - o.pipeline.scene().end_time_s).abs() < 1e-9, "{file} ran to its end");
    volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STATS).expect("stats")
}

/// The frame at `t_s`.
fn at(frames: &[serde_json::Value], t_s: f64) -> &serde_json::Value {
    frames.iter().find(|f| (stat(f, "time_s") - t_s).abs() < 1e-9).unwrap_or_else(|| panic!("no frame at {t_s} s"))
}

fn stat(f: &serde_json::Value, key: &str) -> f64 {
    volcano_run::compare::stat_value(f, key).unwrap_or_else(|| panic!("no {key} in {f}"))
}

/// Fig. 6: the two slope files differ in one line (the viscosity law). Both start alike, but the lava whose
/// viscosity follows its temperature stiffens where it cools on the ground and stops early: after 1.5 s its
/// front is at least a fifth behind the constant-viscosity front, and it has nearly stopped while the other
/// still runs. Both run to their end (4 s), where the dynamic front still trails. (Measured at 1.5 s: fronts
/// 1.33 and 2.48 m, mean speeds 0.02 and 0.90 m/s; at 4 s 1.33 and 3.03 m.)
#[test]
fn slope_dynamic_viscosity_front_is_slower() {
    let a = std::fs::read_to_string(repo().join("pipelines/slope_constant.toml")).expect("read");
    let b = std::fs::read_to_string(repo().join("pipelines/slope_dynamic.toml")).expect("read");
    let body = |s: &str| -> Vec<String> {
        s.lines().filter(|l| !l.trim_start().starts_with('#')).map(str::to_string).collect()
    };
    let (ba, bb) = (body(&a), body(&b));
    let only_a: Vec<&String> = ba.iter().filter(|l| !bb.contains(l)).collect();
    let only_b: Vec<&String> = bb.iter().filter(|l| !ba.contains(l)).collect();
    assert_eq!(only_a, ["model = \"constant\"", "viscosity_pa_s = 10.0"], "constant file's own lines");
    assert_eq!(only_b, ["preset = \"artistic\""], "dynamic file's own lines");

    let constant = frames_to_end("slope_constant.toml");
    let dynamic = frames_to_end("slope_dynamic.toml");
    let (c, d) = (at(&constant, 1.5), at(&dynamic, 1.5));
    let (fc, fd) = (stat(c, "front_m"), stat(d, "front_m"));
    let (vc, vd) = (stat(c, "mean_speed_m_s"), stat(d, "mean_speed_m_s"));
    let (ec, ed) = (constant.last().expect("frames"), dynamic.last().expect("frames"));
    eprintln!(
        "slope at 4 s: front constant {:.3} m, dynamic {:.3} m; mean speed {:.3} vs {:.3} m/s",
        stat(ec, "front_m"),
        stat(ed, "front_m"),
        stat(ec, "mean_speed_m_s"),
        stat(ed, "mean_speed_m_s")
    );
    assert!(stat(ed, "front_m") < 0.8 * stat(ec, "front_m"), "at 4 s the dynamic front still trails");
    eprintln!("slope at 1.5 s: front constant {fc:.3} m, dynamic {fd:.3} m; mean speed {vc:.3} vs {vd:.3} m/s");
    assert!(fd < 0.8 * fc, "dynamic front {fd} m must trail the constant one {fc} m");
    assert!(vd < 0.2 * vc, "the dynamic lava has nearly stopped: {vd} m/s against {vc} m/s");
    // Same start: over the first 0.3 s (hot everywhere, both at 10 Pa*s) the fronts agree within 5 cm.
    for (c, d) in constant.iter().zip(&dynamic).take_while(|(c, _)| stat(c, "time_s") <= 0.3) {
        assert!((stat(c, "front_m") - stat(d, "front_m")).abs() < 0.05, "early fronts differ at {}", stat(c, "time_s"));
    }
}

/// Fig. 7: casa_basic is casa_friction without its friction stage. With friction the lava slows down soon after
/// it lands and stops on the flank; without, it runs down to the foot of the hill (2.1 m out, where the hill is
/// 0.08 m high) and crusts there. Both run to their end (3 s), the friction front still higher. Measured: at
/// 1.5 s fronts 1.82 and 2.12 m, mean speeds 0.000 and 0.11 m/s; at 3 s the same fronts. (Before the rock's
/// temperature held on its face, which cools the sheet through its first layer twice as fast: 1.72 and 2.72 m,
/// the basic lava still running at 0.35 m/s.) Band: the friction front at least 0.2 m higher.
#[test]
fn casa_friction_slows_the_lava() {
    let a = std::fs::read_to_string(repo().join("pipelines/casa_basic.toml")).expect("read");
    let b = std::fs::read_to_string(repo().join("pipelines/casa_friction.toml")).expect("read");
    let body = |s: &str| -> Vec<String> {
        s.lines().filter(|l| !l.trim_start().starts_with('#')).map(str::to_string).collect()
    };
    let (ba, bb) = (body(&a), body(&b));
    assert!(ba.iter().all(|l| bb.contains(l)), "casa_basic's lines are all in casa_friction");
    let extra: Vec<&String> = bb.iter().filter(|l| !ba.contains(l)).collect();
    assert_eq!(extra, ["type = \"friction\"", "lambda = 1.0"], "casa_friction adds the friction stage only");

    let basic = frames_to_end("casa_basic.toml");
    let friction = frames_to_end("casa_friction.toml");
    let (lb, lf) = (at(&basic, 1.5), at(&friction, 1.5));
    let (eb, ef) = (basic.last().expect("frames"), friction.last().expect("frames"));
    eprintln!("CASA at 3 s: front basic {:.3} m, friction {:.3} m", stat(eb, "front_x_m"), stat(ef, "front_x_m"));
    let (fb, ff) = (stat(lb, "front_x_m"), stat(lf, "front_x_m"));
    let (vb, vf) = (stat(lb, "mean_speed_m_s"), stat(lf, "mean_speed_m_s"));
    eprintln!("CASA at 1.5 s: front basic {fb:.3} m, friction {ff:.3} m; mean speed {vb:.3} vs {vf:.3} m/s");
    assert!(stat(ef, "front_x_m") < stat(eb, "front_x_m") - 0.2, "at 3 s the friction front is still higher");
    assert!(ff < fb - 0.2, "friction keeps the lava higher on the flank: {ff} m against {fb} m");
    assert!(vf < 0.2 * vb, "and slows it: {vf} m/s against {vb} m/s");
    // Nothing left the ground.
    for f in [lb, lf, eb, ef] {
        assert_eq!(stat(f, "counts.lava"), 1008.0, "lava lost");
    }
}

/// A scene allocates only what its stages and blocks use: the dam break's lava has no temperature, state,
/// conductivity or viscosity column (nor its walls a temperature); the slope's lava has them all.
#[test]
fn scenes_allocate_only_their_attributes() {
    let columns = |file: &str, phase: Phase| -> Vec<String> {
        let input = volcano_run::PipelineInput::File(repo().join("pipelines").join(file));
        let (p, _) = volcano_run::build(&input, Some(1)).expect("build");
        p.store().phase(phase).columns().map(|(d, _)| d.name.to_string()).collect()
    };
    let dam = columns("dam_break.toml", Phase::Lava);
    for a in ["temperature", "state", "conductivity", "viscosity"] {
        assert!(!dam.iter().any(|c| c == a), "the dam break allocates {a}: {dam:?}");
    }
    let slope = columns("slope_dynamic.toml", Phase::Lava);
    for a in ["temperature", "state", "conductivity", "viscosity", "contact_normal"] {
        assert!(slope.iter().any(|c| c == a), "the slope lacks {a}: {slope:?}");
    }
    assert!(!columns("dam_break.toml", Phase::Boundary).iter().any(|c| c == "temperature"));
}

/// The smoke plume to its end (3 s): hot lava smokes, the smoke rises above the tray, and none outlives its 2 s
/// lifetime.
#[test]
fn smoke_plume_rises_and_expires() {
    let text = std::fs::read_to_string(repo().join("pipelines/smoke_plume.toml")).expect("read");
    let input = volcano_run::PipelineInput::Text { name: "smoke_plume.toml".into(), text };
    let (mut p, _) = volcano_run::build(&input, Some(2)).expect("build");
    let mut removed = 0;
    while !p.finished() {
        removed += p.step().expect("step").removed;
    }
    let smoke = p.store().phase(Phase::Smoke);
    let (x, age) = (smoke.vec3("position").expect("x"), smoke.f32("lifetime").expect("lifetime"));
    let mean_y = x.iter().map(|v| f64::from(v.y)).sum::<f64>() / x.len() as f64;
    eprintln!("plume at 3 s: {} smoke particles, mean height {mean_y:.2} m, {removed} deleted", x.len());
    assert!(x.len() > 500, "the lava smokes: {}", x.len());
    assert!(mean_y > 0.3, "the smoke rises above the tray: mean height {mean_y} m");
    assert!(removed > 0 && age.iter().all(|&a| a <= 2.0 + 1e-6), "smoke older than 2 s is deleted");
}

/// `lava_block_scale.toml` (the scene for measuring cost at a size): the block on the summit slumps and flows
/// down the flanks, and cools against the rock: a flowing, cooling lava, not a uniformly falling block.
#[test]
fn the_lava_block_on_the_summit_flows_down_and_cools() {
    let text = std::fs::read_to_string(repo().join("pipelines/lava_block_scale.toml")).expect("read");
    let text = text.replacen("end_time_s = 2.0", "end_time_s = 0.6", 1);
    let o = run_text("lava_block_scale.toml", &text, &temp_dir("lava-block")).expect("run");
    let lava = o.pipeline.store().phase(Phase::Lava);
    let (x, t) = (lava.vec3("position").expect("x"), lava.f32("temperature").expect("T"));
    let radius = x.iter().map(|p| (p.x * p.x + p.z * p.z).sqrt()).fold(0.0f32, f32::max);
    let lowest = x.iter().map(|p| p.y).fold(f32::INFINITY, f32::min);
    let mean_t = t.iter().map(|&v| f64::from(v)).sum::<f64>() / t.len() as f64;
    let coldest = t.iter().copied().fold(f32::INFINITY, f32::min);
    // Height above the hill h(r) = exp(-r^2 / (2 * 0.7^2)) m: the lava runs on the rock, it does not fly.
    let above =
        x.iter().map(|p| p.y - (-(p.x * p.x + p.z * p.z) / (2.0 * 0.49)).exp()).fold(f32::NEG_INFINITY, f32::max);
    eprintln!(
        "{} lava: radius {radius:.3} m, lowest {lowest:.3} m, highest above the rock {above:.3} m, mean T {mean_t:.1} K, \
         coldest {coldest:.1} K",
        x.len()
    );
    // Measured at 0.6 s with the file's PCISPH warm start share of 0.7: radius 0.898 m, lowest 0.478 m, the rest
    // as before it. With the file's PCISPH momentum and relaxation: radius 0.950 m (0.42 at the start, what a
    // falling block keeps; its 99th percentile 0.825 m, rms 0.477 m), lowest 0.440 m (1.03 at the start; the hill
    // is 0.56 m high at r = 0.75 m), at most 0.14 m above the rock (the block was 0.33 m above the summit), mean
    // 1302 K and coldest 1013 K (1450 K at the start, the rock at 600 K). The front's few particles are what moves
    // with the pressure solve at this coarse spacing: without the momentum and relaxation, at the floor of 3
    // iterations, radius 0.750 m, 99th percentile 0.738 m, lowest 0.601 m; with one iteration more (4) 0.902,
    // 0.824 and 0.476 m, as with the momentum; the rms radius 0.472-0.477 m in all three. Split (uncoupled),
    // where the flow also slid on its bed as a plug of dt a_p: radius 0.78 m, lowest 0.58 m, mean 1298 K, coldest
    // 926 K. Before the rock's temperature held on its face: radius 0.98 m, lowest 0.42 m, mean 1355 K, coldest
    // 1184 K.
    assert!(radius > 0.7, "the lava spreads over the flanks: radius {radius} m");
    assert!(lowest < 0.65, "the lava runs down: lowest {lowest} m");
    assert!(above < 0.25, "a sheet on the rock, no spray: {above} m above it");
    assert!(
        (1200.0..1420.0).contains(&mean_t) && coldest < 1300.0,
        "it cools against the rock: {mean_t} K, {coldest} K"
    );
}

/// The pressure solvers' correction time (`correction_time_s`): at small CFL steps a solver used to undo the
/// compression left from earlier steps (lava squeezed between crust and rock) within each step, by a push that
/// grows as 1 / dt and shrinks the next CFL step further. The lava block at 2 cm with CFL 0.1 (and steps of up
/// to 9 ms, so that the CFL number, not the cap, sets them) blew up at 1.26 s that way under PCISPH (steps down to
/// 0.1 ms, 31 m/s, pressures of 28 MPa), and at 0.60 s under DFSPH (29 m/s). With the file's 2 ms both run its
/// 1.5 s, and no step is faster than the fastest the lava can fall: from the block's top (1.33 m) to the foot
/// of the hill, sqrt(2 g 1.33 m) = 5.1 m/s (measured: PCISPH 2.40 with the file's `warm_start_share = 0.7`,
/// 3.85 before it; from a share of 0.75 up single particles reached 4.4-4.9 m/s; DFSPH 4.09). The file's PCISPH,
/// and DFSPH's constant-density solver swapped in by `solver = dfsph` (which keeps the correction time; its
/// divergence-free solver bypasses the viscous solve, see `tests/viscosity.rs`).
#[test]
fn the_pressure_solvers_stay_stable_at_small_cfl_steps_with_a_correction_time() {
    let text = std::fs::read_to_string(repo().join("pipelines/lava_block_scale.toml")).expect("read");
    let text = text
        .replacen("\nspacing_m = 0.04\n", "\nspacing_m = 0.02\n", 1)
        .replacen("end_time_s = 2.0", "end_time_s = 1.5", 1)
        .replacen("cfl = 0.4, min_dt_s = 1e-5, max_dt_s = 2e-3", "cfl = 0.1, min_dt_s = 1e-5, max_dt_s = 9e-3", 1);
    assert!(
        text.contains("cfl = 0.1")
            && text.contains("\nspacing_m = 0.02\n")
            && text.contains("type = \"pcisph\"")
            && text.contains("correction_time_s = 2e-3")
    );
    let input = volcano_run::PipelineInput::Text { name: "lava_block_small_steps.toml".into(), text };
    for (solver, sets) in [("pcisph", &[][..]), ("dfsph", &["solver=dfsph", "dfsph.divergence_free=false"][..])] {
        let sets: Vec<_> = sets.iter().map(|s| volcano_io::sweep::parse_setting(s).expect("setting")).collect();
        let input = volcano_run::with_settings(&input, &sets).expect("swap");
        let dir = temp_dir(&format!("small-steps-{solver}"));
        let opts =
            volcano_run::RunOptions { out_dir: dir.to_path_buf(), threads: Some(2), force: true, ..Default::default() };
        let o = volcano_run::run(&input, &opts, &volcano_core::run::Interrupt::new()).expect("runs to its end");
        assert!((o.time_s - 1.5).abs() < 1e-9);
        let steps = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STEPS).expect("steps");
        // The CFL speed of each step (dt = 0.1 h / v), leaving out the two halves a step is split into to land on
        // an output time (every 0.1 s).
        let on_frame = |k: usize| {
            steps
                .get(k)
                .and_then(|s| s["time_s"].as_f64())
                .is_some_and(|t| (t * 10.0 - (t * 10.0).round()).abs() < 1e-6)
        };
        let fastest = (0..steps.len())
            .filter(|&k| !on_frame(k) && !on_frame(k + 1))
            .map(|k| 0.1 * 0.02 / steps[k]["dt_s"].as_f64().expect("dt"))
            .fold(0.0f64, f64::max);
        eprintln!("{solver}: {} steps, fastest lava {fastest:.2} m/s, {} retries", steps.len(), o.retries);
        // The file's `divergence_dt_factor` travels with the swap: steps at CFL 0.1 are never too long (measured:
        // none taken again by either solver; DFSPH's check against rho0 instead of its target kept this run going
        // for more than 14 minutes).
        assert_eq!(o.retries, 0, "{solver}: a step at CFL 0.1 was taken again");
        assert!(fastest < (2.0f64 * 9.81 * 1.33).sqrt(), "{solver}: a step at {fastest} m/s");
    }
}
