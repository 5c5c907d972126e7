//! Whole runs: analytic validation of the integrator, the MCAP log (read back with the mcap crate, also after
//! failures), the finite check, output safety, determinism and every pipeline file.

use crate::common;

use common::*;
use volcano_core::{Phase, RunError};
use volcano_run::{PipelineInput, RunFailure, RunOptions};

const FIXED: &str = r#"[scene]
domain_min_m = [-1.0, -2.0, -1.0]
domain_max_m = [3.0, 2.0, 1.0]
spacing_m = 0.05
end_time_s = 0.5
output_every_s = 0.1
seed = 3
time_step = { policy = "fixed", dt_s = 0.001 }

[[block]]
type = "fluid_box"
min_m = [0.0, 0.0, 0.0]
max_m = [0.1, 0.1, 0.1]
velocity_m_s = [2.0, 3.0, 0.0]

[[stage]]
type = "gravity"

[[stage]]
type = "symplectic_euler"
"#;

/// Symplectic Euler with constant g: v_n = v0 + n g dt and x_n = x0 + n dt v0 + g dt^2 n (n + 1) / 2, i.e. the
/// exact parabola plus g dt t / 2. The run must match the closed form to f32 round-off (1e-4 m relative to a
/// 1 m flight over 500 steps) and the parabola within |g| dt t / 2 plus the same round-off.
#[test]
fn ballistic_flight_matches_the_analytic_solution() {
    let out = temp_dir("ballistic");
    let o = run_text("fixed.toml", FIXED, &out).expect("run");
    assert_eq!(o.steps, 500);
    let lava = o.pipeline.store().phase(Phase::Lava);
    let x = lava.vec3("position").expect("x");
    let (t, dt, g, v0) = (0.5f64, 0.001f64, -9.81f64, [2.0f64, 3.0]);
    let n = 500.0;
    // The particle initially at the lattice cell centre (0.025, 0.025, 0.025).
    let x0 = 0.025;
    let exact_se_y = x0 + n * dt * v0[1] + g * dt * dt * n * (n + 1.0) / 2.0;
    let parabola_y = x0 + v0[1] * t + 0.5 * g * t * t;
    let y = f64::from(x[0].y);
    assert!((y - exact_se_y).abs() < 1e-4, "y {y} vs symplectic closed form {exact_se_y}");
    assert!((y - parabola_y).abs() < (g.abs() * dt * t / 2.0) + 1e-4, "y {y} vs parabola {parabola_y}");
    let xs = f64::from(x[0].x);
    assert!((xs - (x0 + v0[0] * t)).abs() < 1e-4, "x {xs}");
    // Energy: the symplectic integrator keeps KE + PE within O(dt) of its start.
    let frames = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STATS).expect("stats");
    let e0 =
        frames[0]["kinetic_energy_j"].as_f64().expect("ke") + frames[0]["potential_energy_j"].as_f64().expect("pe");
    for f in &frames {
        let e = f["kinetic_energy_j"].as_f64().expect("ke") + f["potential_energy_j"].as_f64().expect("pe");
        assert!((e - e0).abs() / e0.abs() < 0.01, "energy drifted: {e} vs {e0}");
    }
}

#[test]
fn the_log_has_every_channel_with_schemas_and_the_frames_land_on_output_times() {
    let out = temp_dir("log");
    let o = run_text("fixed.toml", FIXED, &out).expect("run");
    let counts = channel_counts(&o.log_path);
    assert_eq!(counts["/volcano/steps"], 500);
    assert_eq!(counts["/volcano/stats"], 6, "frames at 0, 0.1, ..., 0.5 s");
    assert_eq!(counts["/volcano/particles/lava"], 6);
    assert_eq!(counts["/volcano/events"], 2);
    let frames = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STATS).expect("stats");
    for (k, f) in frames.iter().enumerate() {
        let t = f["time_s"].as_f64().expect("t");
        assert!((t - 0.1 * k as f64).abs() < 1e-6, "frame {k} at {t}");
        assert_eq!(f["counts"]["lava"], 8);
        assert!(f.get("temperature_min_k").is_none(), "a scene without temperature reports none");
    }
    let steps = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STEPS).expect("steps");
    let names: Vec<&str> =
        steps[0]["stages"].as_array().expect("stages").iter().map(|s| s["name"].as_str().expect("n")).collect();
    assert_eq!(names, ["gravity", "symplectic_euler"]);
    let insp = volcano_io::inspect(&o.log_path).expect("inspect");
    assert_eq!(insp.metadata["pipeline_text"], FIXED);
    assert_eq!(insp.metadata["seed"], "3");
    assert_eq!(insp.steps, 500);
    // The point cloud carries x, y, z, id and the exported attributes, in Foxglove's layout.
    // Binary protobuf snapshots with Foxglove's descriptor as the schema.
    assert_eq!(insp.metadata["particles_encoding"], "protobuf");
    let ch = insp.channels.iter().find(|c| c.topic == "/volcano/particles/lava").expect("lava channel");
    assert_eq!(ch.schema, "foxglove.PointCloud");
    let pc = volcano_io::read_points(&o.log_path, "/volcano/particles/lava").expect("points");
    let fields: Vec<&str> = pc[0].fields.iter().map(|f| f.name.as_str()).collect();
    assert_eq!(&fields[..4], ["x", "y", "z", "id"]);
    assert!(fields.contains(&"velocity_x") && fields.contains(&"mass"));
    assert!(!fields.contains(&"acceleration_x"), "scratch is not exported");
    assert_eq!(pc[0].len(), 8);
    assert_eq!(pc[0].time_ns, 0);
    // The last snapshot (t = 0.5 s) holds the final state bit for bit: the store's ids and positions.
    let last = pc.last().expect("snapshots");
    assert_eq!(last.time_ns, 500_000_000);
    let lava = o.pipeline.store().phase(Phase::Lava);
    let x = lava.vec3("position").expect("x");
    for (i, (&id, xi)) in lava.ids().iter().zip(x).enumerate() {
        assert_eq!(last.u32_at(i, 12), id);
        assert_eq!([last.f32_at(i, 0), last.f32_at(i, 4), last.f32_at(i, 8)], xi.to_array());
    }
}

fn poisoned(check_scene: bool) -> String {
    let mut t = FIXED.replace("type = \"symplectic_euler\"", "type = \"symplectic_euler\"\n\n[[stage]]\ntype = \"test_poison\"\nat_step = 3\nrow = 5\nafter = [\"symplectic_euler\"]");
    if check_scene {
        t = t.replace("seed = 3", "seed = 3\ncheck_finite = true");
    }
    t
}

#[test]
fn the_finite_check_names_stage_step_attribute_and_particle_and_the_log_is_complete() {
    let out = temp_dir("nan");
    let e = run_text("poison.toml", &poisoned(true), &out).expect_err("must fail");
    match &e {
        RunFailure::Run {
            source: RunError::NonFinite { stage, step, phase, attribute, particle_id, .. },
            step: at,
            log_path,
        } => {
            assert_eq!(stage, "test_poison");
            assert_eq!(*step, 3);
            assert_eq!(*phase, Phase::Lava);
            assert_eq!(attribute, "velocity");
            assert_eq!(*particle_id, 5);
            assert_eq!(*at, 3);
            let counts = channel_counts(log_path);
            assert_eq!(counts["/volcano/steps"], 3, "steps 0, 1, 2 completed and are logged");
            let ev = volcano_io::read_json(log_path, volcano_io::run_log::TOPIC_EVENTS).expect("events");
            let last = ev.last().expect("event");
            assert_eq!(last["kind"], "error");
            assert!(last["message"].as_str().expect("msg").contains("test_poison"));
        }
        other => panic!("{other:?}"),
    }
    assert!(e.to_string().contains("particle id 5"), "{e}");
}

#[test]
fn without_the_check_the_nan_is_not_blamed_on_a_stage() {
    let out = temp_dir("nan-unchecked");
    let o = run_text("poison.toml", &poisoned(false), &out).expect("the run itself does not fail");
    let v = o.pipeline.store().phase(Phase::Lava).vec3("velocity").expect("v");
    assert!(v[5].y.is_nan(), "the poison stage did write NaN, so the checked run above caught a real value");
}

#[test]
fn a_failing_stage_stops_the_run_and_leaves_a_finished_log() {
    let out = temp_dir("fail");
    let text =
        FIXED.replace("type = \"gravity\"", "type = \"test_fail\"\nat_step = 7\n\n[[stage]]\ntype = \"gravity\"");
    let e = run_text("fail.toml", &text, &out).expect_err("fails");
    match &e {
        RunFailure::Run { source: RunError::Stage { stage, step, .. }, log_path, .. } => {
            assert_eq!(stage, "test_fail");
            assert_eq!(*step, 7);
            assert_eq!(channel_counts(log_path)["/volcano/steps"], 7);
            let steps = volcano_io::read_json(log_path, volcano_io::run_log::TOPIC_STEPS).expect("steps");
            assert_eq!(steps[6]["stages"][0]["counters"]["steps_seen"], 6.0, "stage reports are logged");
        }
        other => panic!("{other:?}"),
    }
}

/// A stage's warning is logged as a warning event naming the stage, the step and its time, and the run goes on
/// to its end (the surface stage warns this way of a mesh that is not closed).
#[test]
fn a_stage_warning_is_logged_and_the_run_goes_on() {
    let out = temp_dir("warn");
    let text =
        FIXED.replace("type = \"gravity\"", "type = \"test_warn\"\nat_step = 4\n\n[[stage]]\ntype = \"gravity\"");
    let o = run_text("warn.toml", &text, &out).expect("runs to its end");
    assert!(o.pipeline.finished());
    let ev = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_EVENTS).expect("events");
    let warnings: Vec<&str> =
        ev.iter().filter(|e| e["kind"] == "warning").map(|e| e["message"].as_str().expect("message")).collect();
    assert_eq!(warnings.len(), 1, "{ev:?}");
    assert!(warnings[0].starts_with("step (t = ") && warnings[0].ends_with("stage `test_warn`: deliberate warning"));
    let steps = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STEPS).expect("steps");
    // In the stage's report of that step (the fifth: records count the steps done, so it is step 5) as well.
    let warned: Vec<&serde_json::Value> = steps
        .iter()
        .filter(|s| s["stages"].as_array().expect("stages").iter().any(|t| t["warnings"][0] == "deliberate warning"))
        .collect();
    assert_eq!(warned.len(), 1);
    assert_eq!(warned[0]["step"], 5);
    assert_eq!(ev.iter().filter(|e| e["step"] == 5 && e["kind"] == "warning").count(), 1);
}

#[test]
fn an_existing_run_is_not_overwritten_without_force() {
    let out = temp_dir("force");
    run_text("fixed.toml", FIXED, &out).expect("first run");
    let before = std::fs::read(out.join("run.mcap")).expect("log");
    let input = PipelineInput::Text { name: "fixed.toml".into(), text: FIXED.into() };
    let opts = RunOptions { out_dir: out.to_path_buf(), threads: Some(1), force: false, ..Default::default() };
    let e = volcano_run::run(&input, &opts, &volcano_core::run::Interrupt::new()).expect_err("refuses");
    assert!(matches!(e, RunFailure::OutputExists { .. }));
    assert_eq!(std::fs::read(out.join("run.mcap")).expect("log"), before, "the earlier output is intact");
}

/// Hash of every column of every phase, ids included.
fn state_hash(p: &volcano_core::Pipeline) -> u64 {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    for ph in p.store().phases() {
        ph.ids().hash(&mut h);
        for (d, c) in ph.columns() {
            d.name.hash(&mut h);
            match c {
                volcano_core::Column::F32(v) => v.iter().for_each(|x| x.to_bits().hash(&mut h)),
                volcano_core::Column::Vec3(v) => v.iter().for_each(|x| x.to_array().map(f32::to_bits).hash(&mut h)),
                volcano_core::Column::U32(v) => v.hash(&mut h),
                volcano_core::Column::U8(v) => v.hash(&mut h),
            }
        }
    }
    h.finish()
}

#[test]
fn the_same_pipeline_seed_and_threads_give_the_same_state() {
    let a = run_text("fixed.toml", FIXED, &temp_dir("det-a")).expect("a");
    let b = run_text("fixed.toml", FIXED, &temp_dir("det-b")).expect("b");
    assert_eq!(state_hash(&a.pipeline), state_hash(&b.pipeline));
    let c = run_text("fixed.toml", &FIXED.replace("dt_s = 0.001", "dt_s = 0.0011"), &temp_dir("det-c")).expect("c");
    assert_ne!(state_hash(&a.pipeline), state_hash(&c.pipeline), "the hash sees the state");
}

#[test]
fn every_pipeline_file_checks_and_runs_a_few_steps() {
    let dir = repo().join("pipelines");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).expect("pipelines/") {
        let path = entry.expect("entry").path();
        if path.extension().is_none_or(|e| e != "toml") {
            continue;
        }
        n += 1;
        let input = PipelineInput::File(path.clone());
        let out = temp_dir(&format!("pipe-{}", input.stem()));
        let opts = RunOptions {
            out_dir: out.to_path_buf(),
            threads: Some(2),
            force: true,
            max_steps: Some(5),
            check_finite: true,
            ..Default::default()
        };
        let o = volcano_run::run(&input, &opts, &volcano_core::run::Interrupt::new())
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert_eq!(o.steps, 5, "{}", path.display());
        assert!(!o.pipeline.store().is_empty(), "{} has particles", path.display());
    }
    assert!(n >= 1);
}

#[test]
fn the_embedded_default_is_the_small_eruption_pipeline_file() {
    assert_eq!(
        volcano_run::DEFAULT_PIPELINE,
        std::fs::read_to_string(repo().join("pipelines/eruption_small.toml")).expect("file")
    );
}

/// Output times that the time step does not divide: frames land on them exactly, and no step shrinks below
/// half the policy's dt (the interval before a stop is split evenly instead of leaving a sliver).
#[test]
fn frames_land_on_output_times_without_sliver_steps() {
    let text = FIXED.replace("dt_s = 0.001", "dt_s = 0.003").replace("output_every_s = 0.1", "output_every_s = 0.01");
    let dir = temp_dir("uneven");
    let o = run_text("uneven.toml", &text, &dir).expect("run");
    let steps = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STEPS).expect("steps");
    for s in &steps {
        let dt = s["dt_s"].as_f64().expect("dt");
        assert!((0.0015 * 0.999..=0.003 * 1.000_01).contains(&dt), "step {} has dt {dt}", s["step"]);
    }
    let frames = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STATS).expect("stats");
    assert_eq!(frames.len(), 51);
    for (k, f) in frames.iter().enumerate() {
        let t = f["time_s"].as_f64().expect("t");
        assert!((t - k as f64 * 0.01).abs() < 1e-12, "frame {k} at {t}");
    }
}

/// Reordering every step permutes the rows (Morton order of support-radius cells) but every particle, found by
/// its id, ends exactly where it ends without reordering: particles here do not interact, so the order cannot
/// change the arithmetic.
#[test]
fn spatial_reorder_permutes_rows_and_keeps_every_id_with_its_data() {
    let text = FIXED.replace("spacing_m = 0.05", "spacing_m = 0.02");
    let plain = run_text("plain.toml", &text, &temp_dir("reorder-a")).expect("plain");
    let sorted =
        run_text("sorted.toml", &text.replace("seed = 3", "seed = 3\nreorder_every_steps = 1"), &temp_dir("reorder-b"))
            .expect("sorted");
    let (a, b) = (plain.pipeline.store().phase(Phase::Lava), sorted.pipeline.store().phase(Phase::Lava));
    assert_eq!(a.len(), 125);
    assert_ne!(a.ids(), b.ids(), "the reorder changed the row order");
    let (xa, xb) = (a.vec3("position").expect("x"), b.vec3("position").expect("x"));
    let (va, vb) = (a.vec3("velocity").expect("v"), b.vec3("velocity").expect("v"));
    for (j, &id) in b.ids().iter().enumerate() {
        let i = a.index_of_id(id).expect("same ids");
        assert_eq!(xa[i], xb[j], "id {id}");
        assert_eq!(va[i], vb[j], "id {id}");
    }
    let scene = sorted.pipeline.scene();
    let keys: Vec<u64> =
        xb.iter().map(|p| volcano_core::reorder::morton_key(*p, scene.domain().min, scene.support_m())).collect();
    assert!(keys.windows(2).all(|w| w[0] <= w[1]), "rows are in cell order");
}

#[test]
fn a_panicking_stage_is_named_and_the_log_is_finished_with_the_reason() {
    let out = temp_dir("panic");
    let text =
        FIXED.replace("type = \"gravity\"", "type = \"test_panic\"\nat_step = 4\n\n[[stage]]\ntype = \"gravity\"");
    let e = run_text("panic.toml", &text, &out).expect_err("panics");
    match &e {
        RunFailure::Panic { stage, step, message, log_path } => {
            assert_eq!(stage, "test_panic");
            assert_eq!(*step, 4);
            assert!(message.contains("deliberate panic at step 4"), "{message}");
            assert_eq!(channel_counts(log_path)["/volcano/steps"], 4);
            let ev = volcano_io::read_json(log_path, volcano_io::run_log::TOPIC_EVENTS).expect("events");
            assert!(ev.last().expect("event")["message"].as_str().expect("m").contains("test_panic"));
        }
        other => panic!("{other:?}"),
    }
}

/// The static mountain's grid is built once, in the setup before the first step (timed per stage and reported
/// apart from the steps): the first step builds only the moving lava's grid, and a restore rebuilds the setup.
#[test]
fn the_static_boundary_grid_is_setup_not_step_time() {
    let text = std::fs::read_to_string(repo().join("pipelines/dam_break.toml")).expect("dam break");
    let input = PipelineInput::Text { name: "dam_break.toml".into(), text };
    let (mut p, _) = volcano_run::build(&input, Some(1)).expect("builds");
    let setup: Vec<&str> = p.setup_timings().iter().map(|t| t.name.as_str()).collect();
    assert_eq!(setup, p.stage_names(), "every stage's prepare is timed, in schedule order");
    assert!(p.setup_timings().iter().all(|t| t.wall_s.is_finite() && t.wall_s >= 0.0));
    for _ in 0..3 {
        let rec = p.step().expect("step");
        let ns = rec.stages.iter().find(|s| s.name == "neighbor_search").expect("neighbour search");
        assert_eq!(ns.report.counters["grids_built"], 1.0, "only the lava's grid is built in a step");
    }
    let dir = temp_dir("setup-apart");
    let opts = RunOptions { out_dir: dir.join("o"), threads: Some(1), max_steps: Some(2), ..Default::default() };
    let o = volcano_run::run(&input, &opts, &volcano_core::run::Interrupt::new()).expect("runs");
    assert_eq!(o.setup.len(), o.pipeline.stage_names().len());
    assert!(volcano_run::setup_table(&o.setup).starts_with("setup before the first step: "));
}

/// A speed over `scene.max_speed_m_s` stops the run naming the fastest particle (phase, id, position) and the
/// speed this step's accelerations gave it, besides the last stage that wrote the velocity (which may only have
/// carried it): the ballistic block leaves at 4.24 m/s, over a limit of 4, with only gravity, g dt of it.
#[test]
fn the_max_speed_error_names_the_fastest_particle_and_its_push() {
    let text = std::fs::read_to_string(repo().join("pipelines/ballistic.toml")).expect("read");
    let line = "time_step = { policy = \"cfl\", cfl = 0.4, min_dt_s = 1e-5, max_dt_s = 2e-3 }";
    assert!(text.contains(line));
    let text = text.replacen(line, &format!("{line}\nmax_speed_m_s = 4.0"), 1);
    let dir = temp_dir("max-speed");
    match run_text("fast.toml", &text, &dir) {
        Err(RunFailure::Run { source: RunError::Unstable { stage, value, fastest, .. }, .. }) => {
            assert_eq!(stage, "symplectic_euler");
            assert!((value - 18f64.sqrt()).abs() < 0.05, "{value}");
            assert!(fastest.starts_with("lava particle ") && fastest.contains(") m, "), "{fastest}");
            // |a| dt = g dt: the CFL step at 4.24 m/s is 0.4 * spacing / v.
            let push: f64 = fastest
                .split(", ")
                .last()
                .and_then(|s| s.split(' ').next())
                .and_then(|s| s.parse().ok())
                .expect("the push in m/s");
            assert!(push > 0.0 && push < 0.1, "{fastest}");
        }
        other => panic!("must stop at the speed limit: {:?}", other.map(|o| o.steps)),
    }
}
