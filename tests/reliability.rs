//! Hostile input and faults (issue 15): nothing written outside `--out`, every refusal naming file, line and
//! key, and runs stopped by signals or faults leaving complete outputs.

use std::path::Path;

use volcano_core::schedule::ScheduleError;
use volcano_io::pipeline_file::ErrorKind;
use volcano_run::{PipelineInput, RunFailure, RunOptions};

use crate::common;

use common::{
    SMALL_BLOCK as BLOCK, SMALL_SCENE as SCENE, SMALL_STAGES as STAGES, line_of, pipeline_error as load_error, temp_dir,
};

/// Names that would put a frame stage's folder (or its MP4) outside the output folder, or that no file system
/// takes, are refused when the file loads, on the `name` line.
#[test]
fn hostile_stage_names_are_refused_on_their_line() {
    let names = [
        "/tmp/volcano-escaped-absolute",
        "../../escaped",
        "..",
        ".",
        "",
        "a/b",
        "a\\\\b",
        "nul\\u0000byte",
        "new\\nline",
        "with space",
        "ü",
    ];
    for name in names {
        let text = format!("{SCENE}{BLOCK}{STAGES}\n[[stage]]\ntype = \"gravity\"\nname = \"{name}\"\n");
        let e = load_error(&text);
        assert!(matches!(e.kind, ErrorKind::Schedule(ScheduleError::BadName { .. })), "{name}: {e}");
        assert_eq!(e.line, line_of(&text, "name = "), "{name}: {e}");
        let m = e.to_string();
        assert!(m.starts_with(&format!("test.toml:{}:", e.line)) && m.contains("stage name \""), "{name}: {m}");
    }
    let long = "x".repeat(volcano_core::schedule::MAX_NAME_LEN + 1);
    let e = load_error(&format!("{SCENE}{BLOCK}{STAGES}\n[[stage]]\ntype = \"gravity\"\nname = \"{long}\"\n"));
    assert!(e.to_string().contains("too long"), "{e}");
}

#[test]
fn a_stage_after_itself_is_refused() {
    let text = format!("{SCENE}{BLOCK}{STAGES}").replace(
        "type = \"symplectic_euler\"",
        "type = \"symplectic_euler\"\nafter = [\"gravity\", \"symplectic_euler\"]",
    );
    let e = load_error(&text);
    assert!(matches!(e.kind, ErrorKind::Schedule(ScheduleError::AfterItself { .. })), "{e}");
    assert_eq!(e.line, line_of(&text, "after = "), "{e}");
}

/// The frame files refuse a stage name that is not an identifier even when a pipeline was built without the
/// loader (a library user's own spec).
#[test]
fn frame_files_stay_inside_the_output_folder() {
    let out = Path::new("/tmp/some-out");
    for bad in ["../x", "/abs", "", "a/b", ".."] {
        assert!(volcano_io::frame_files::stage_path(out, bad, ".mp4").is_err(), "{bad}");
    }
    assert_eq!(volcano_io::frame_files::stage_path(out, "render-2_b", ".mp4").ok(), Some(out.join("render-2_b.mp4")));
}

/// `volcano resume` rebuilds the run from the pipeline text stored in the checkpoint: a checkpoint whose text
/// was changed (here to name a stage `../../escaped`) is refused before anything is written, by the text's hash
/// (and, were the hash forged too, by the loader's name check above).
#[test]
fn a_checkpoint_with_a_hostile_stored_pipeline_is_refused() {
    let dir = temp_dir("hostile-checkpoint");
    let text = format!("{SCENE}{BLOCK}{STAGES}")
        .replace("type = \"symplectic_euler\"", "type = \"symplectic_euler\"\nname = \"stepper_one\"");
    let input = PipelineInput::Text { name: "test.toml".into(), text };
    let opts =
        RunOptions { out_dir: dir.join("run"), threads: Some(1), checkpoint_every_s: Some(0.05), ..Default::default() };
    let o = volcano_run::run(&input, &opts, &volcano_core::run::Interrupt::new()).expect("run");
    let ckpt = o.checkpoints.first().expect("a checkpoint").clone();
    let bytes = std::fs::read(&ckpt).expect("read");
    let tampered = tamper_header(&bytes, "stepper_one", "../../escaped");
    let bad = dir.join("tampered.ckpt");
    std::fs::write(&bad, tampered).expect("write");
    let out = dir.join("resumed");
    let ropts = RunOptions { out_dir: out.clone(), threads: Some(1), ..Default::default() };
    let e = volcano_run::resume(&bad, &ropts, &volcano_core::run::Interrupt::new()).expect_err("refused");
    assert!(matches!(e, RunFailure::Checkpoint(_)) && e.to_string().contains("was it edited"), "{e}");
    assert!(!out.exists(), "nothing written for a refused checkpoint");
    assert!(!dir.join("..").join("escaped").exists());
}

/// The checkpoint's bytes with `from` replaced by `to` in its JSON header (the header length fixed up).
fn tamper_header(bytes: &[u8], from: &str, to: &str) -> Vec<u8> {
    let magic = b"VOLCANO-CHECKPOINT 1\n".len();
    let len = u64::from_le_bytes(bytes[magic..magic + 8].try_into().expect("len")) as usize;
    let header = std::str::from_utf8(&bytes[magic + 8..magic + 8 + len]).expect("utf8").replace(from, to);
    let mut out = bytes[..magic].to_vec();
    out.extend_from_slice(&(header.len() as u64).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(&bytes[magic + 8 + len..]);
    out
}

/// The coarse dam break (1000 particles) for 0.1 s: 5 output frames.
fn short_dam() -> PipelineInput {
    let text = std::fs::read_to_string(common::repo().join("pipelines/dam_break.toml"))
        .expect("read")
        .replace("spacing_m = 0.01", "spacing_m = 0.02")
        .replace("end_time_s = 1.0", "end_time_s = 0.1");
    assert!(text.contains("end_time_s = 0.1") && text.contains("spacing_m = 0.02"));
    PipelineInput::Text { name: "dam.toml".into(), text }
}

/// A run into `out` on 2 threads, with or without a checkpoint at an interrupt.
fn interrupt_options(out: &Path, checkpoint_on_interrupt: bool) -> RunOptions {
    RunOptions { out_dir: out.to_path_buf(), threads: Some(2), checkpoint_on_interrupt, ..Default::default() }
}

/// Requests a stop (as the CLI's signal thread does on SIGTERM) after a given step.
struct StopAfter<'a> {
    step: u64,
    interrupt: &'a volcano_core::run::Interrupt,
}

impl volcano_core::run::Sink for StopAfter<'_> {
    fn on_step(
        &mut self,
        p: &volcano_core::Pipeline,
        _rec: &volcano_core::StepRecord,
    ) -> Result<(), volcano_core::run::SinkError> {
        if p.step_index() == self.step {
            self.interrupt.request("SIGTERM");
        }
        Ok(())
    }
}

/// `--checkpoint-on-term`: a run stopped between output frames writes a checkpoint of its last state, and the
/// run resumed from it ends in the uninterrupted run's state, bit for bit, with the same output frame numbers.
#[test]
fn a_checkpoint_at_an_interrupt_resumes_to_the_uninterrupted_state() {
    let dir = temp_dir("interrupt-checkpoint");
    let input = short_dam();
    let opts = |out: &str, on_interrupt| interrupt_options(&dir.join(out), on_interrupt);
    let none = volcano_core::run::Interrupt::new();
    let whole = volcano_run::run(&input, &opts("whole", false), &none).expect("uninterrupted");
    let interrupt = volcano_core::run::Interrupt::new();
    let mut stop = StopAfter { step: whole.steps / 2 + 1, interrupt: &interrupt };
    let e = volcano_run::run_with(&input, &opts("stopped", true), &interrupt, &mut [&mut stop]).expect_err("stopped");
    let RunFailure::Interrupted { cause, step, .. } = &e else { panic!("{e}") };
    assert_eq!((cause.as_str(), *step), ("SIGTERM", whole.steps / 2 + 1), "{e}");
    let events = volcano_io::read_json(&dir.join("stopped/run.mcap"), volcano_io::run_log::TOPIC_EVENTS).expect("log");
    let last = events.last().expect("events");
    assert_eq!((last["kind"].as_str(), last["message"].as_str()), (Some("interrupted"), Some("stopped by SIGTERM")));
    let ckpt = dir.join(format!("stopped/checkpoints/step-{:08}.ckpt", whole.steps / 2 + 1));
    let resumed = volcano_run::resume(&ckpt, &opts("resumed", false), &none).expect("resume");
    assert_eq!(resumed.state_hash, whole.state_hash, "resumed from the interrupt checkpoint");
    let frames = |run: &str| -> Vec<u64> {
        volcano_io::read_json(&dir.join(run).join("run.mcap"), volcano_io::run_log::TOPIC_FRAMES)
            .expect("frames")
            .iter()
            .filter_map(|f| f["frame"].as_u64())
            .collect()
    };
    let (all, after) = (frames("whole"), frames("resumed"));
    assert!(after.len() >= 2 && all.ends_with(&after[1..]), "frame numbers: {all:?} vs resumed {after:?}");
}

/// A log cut short (a kill or a full disk mid-run: no summary, a partial last chunk) is read up to its last
/// complete chunk by `inspect`, the JSON readers and `export`, which say it was cut short; `recover` rewrites it as
/// a finished log with every message of those chunks and a last event that says why.
#[test]
fn a_log_cut_short_is_read_and_recovered_from_its_complete_chunks() {
    let dir = temp_dir("cut-short");
    let text = std::fs::read_to_string(common::repo().join("pipelines/dam_break.toml"))
        .expect("read")
        .replace("spacing_m = 0.01", "spacing_m = 0.02")
        .replace("end_time_s = 1.0", "end_time_s = 0.2");
    let o = common::run_text("dam.toml", &text, &dir.join("run")).expect("run");
    let log = o.log_path.clone();
    let whole = std::fs::read(&log).expect("log");
    let full = volcano_io::inspect(&log).expect("inspect");
    assert!(full.cut_short.is_none());
    let frames_full = volcano_io::read_json(&log, volcano_io::run_log::TOPIC_FRAMES).expect("frames").len();
    assert!(frames_full >= 10, "{frames_full} frames");
    // Cut the file in the middle of its data (as a SIGKILL would: the summary and the last chunk's end missing).
    std::fs::write(&log, &whole[..whole.len() / 2]).expect("truncate");
    let cut = volcano_io::inspect(&log).expect("a log cut short is read");
    assert!(cut.cut_short.as_deref().is_some_and(|w| w.contains("cut short")), "{:?}", cut.cut_short);
    assert!(cut.steps > 0 && cut.steps < full.steps, "{} of {} steps", cut.steps, full.steps);
    assert_eq!(cut.metadata.get("pipeline_file"), full.metadata.get("pipeline_file"));
    let frames_cut = volcano_io::read_json(&log, volcano_io::run_log::TOPIC_FRAMES).expect("frames");
    assert!(!frames_cut.is_empty() && frames_cut.len() < frames_full, "{} of {frames_full}", frames_cut.len());
    // Every frame ends a chunk: the steps read are those up to a logged frame.
    let last_frame_step = frames_cut.last().and_then(|f| f["step"].as_u64()).expect("step");
    assert!(cut.steps >= last_frame_step, "{} steps read, last frame at step {last_frame_step}", cut.steps);
    let export = dir.join("export");
    std::fs::create_dir_all(&export).expect("dir");
    assert!(
        !volcano_io::export::export_frame(&log, 1, volcano_io::export::Format::Vtk, &export)
            .expect("export")
            .is_empty()
    );

    let charts = volcano_run::compare::compare(
        std::slice::from_ref(&log),
        &[],
        &["mean_speed_m_s".to_string()],
        &dir.join("compare"),
        "cut short",
    )
    .expect("compare reads a log cut short");
    assert!(!charts.is_empty());

    let messages: u64 = cut.channels.iter().map(|c| c.messages).sum();
    match volcano_io::run_log::recover(&log).expect("recover") {
        volcano_io::run_log::Recovery::Rewritten { messages: m, last_step } => {
            assert_eq!(m, messages);
            assert_eq!(last_step, Some(cut.steps));
        }
        other => panic!("{other:?}"),
    }
    let counts = common::channel_counts(&log);
    assert_eq!(counts["/volcano/steps"], cut.steps, "the recovered log has a summary with every step");
    let again = volcano_io::inspect(&log).expect("inspect");
    assert!(again.cut_short.is_none());
    let last = again.events.last().expect("events");
    assert_eq!(last["kind"], "error");
    assert!(last["message"].as_str().is_some_and(|m| m.contains("cut short")), "{last}");
    assert_eq!(volcano_io::run_log::recover(&log).expect("again"), volcano_io::run_log::Recovery::AlreadyFinished);
}

/// Values that stall the clock or flood the log are refused on their line: an output interval below the
/// smallest step (1e-30 s stalled time at 1e-28 s with a snapshot every step), a fixed step above the output
/// interval (clamped silently before), a million frames, a billion fixed steps, and a domain so far from the
/// origin in spacings that f32 positions no longer resolve a spacing.
#[test]
fn scene_values_that_stall_the_clock_or_flood_the_log_are_refused() {
    let base = format!("{SCENE}{BLOCK}{STAGES}");
    let cfl = base.replace(
        "time_step = { policy = \"fixed\", dt_s = 0.01 }",
        "time_step = { policy = \"cfl\", cfl = 0.4, min_dt_s = 1e-5, max_dt_s = 0.01 }",
    );
    let cases: Vec<(String, &str, &str)> = vec![
        (cfl.replace("output_every_s = 0.05", "output_every_s = 1e-30"), "output_every_s", "min_dt_s"),
        (base.replace("output_every_s = 0.05", "output_every_s = 0.001"), "output_every_s", "dt_s"),
        (base.replace("end_time_s = 0.1", "end_time_s = 1e5"), "output_every_s", "output frames"),
        (
            base.replace("end_time_s = 0.1", "end_time_s = 1e5")
                .replace("output_every_s = 0.05", "output_every_s = 1.0")
                .replace("dt_s = 0.01", "dt_s = 1e-5"),
            "time_step",
            "steps",
        ),
        (base.replace("domain_max_m = [1.0, 1.0, 1.0]", "domain_max_m = [1e6, 1.0, 1.0]"), "spacing_m", "origin"),
    ];
    for (text, key, needle) in cases {
        let e = load_error(&text);
        assert!(matches!(e.kind, ErrorKind::OutOfRange { .. }), "{key}: {e}");
        let m = e.to_string();
        assert!(m.contains(needle), "{key}: {m}");
        assert_eq!(e.line, line_of(&text, key), "{key}: {m}");
    }
    // The edges are accepted: an interval equal to the fixed step.
    let ok = base.replace("output_every_s = 0.05", "output_every_s = 0.01");
    PipelineInput::Text { name: "ok.toml".into(), text: ok }.load().and_then(|l| l.build(Some(1))).expect("valid");
}

/// A run whose lava all left the domain (deleted with `outside = "remove"`) stops with a named error instead
/// of simulating nothing to its end and exiting 0; a scene that means it says so.
#[test]
fn a_run_whose_lava_is_all_deleted_stops_unless_the_scene_allows_it() {
    let text = format!("{SCENE}may_lose_all_lava = false\n{BLOCK}\n[[stage]]\ntype = \"neighbor_search\"\npairs = [[\"lava\", \"lava\"]]\noutside = \"remove\"\n{STAGES}")
        .replace("end_time_s = 0.1", "end_time_s = 1.0");
    let dir = temp_dir("fluid-gone");
    let e = common::run_text("fall.toml", &text, &dir.join("a")).expect_err("all lava deleted");
    let RunFailure::Run { source: volcano_core::RunError::FluidGone { deleted, time_s, .. }, .. } = &e else {
        panic!("{e}")
    };
    // The block's top (0.6 m) falls out of the floor (0 m) at sqrt(2 0.6 / 9.81) = 0.35 s.
    assert!(*deleted > 0 && (0.3..0.45).contains(time_s), "{e}");
    assert!(e.to_string().contains("may_lose_all_lava"), "{e}");
    let events = volcano_io::read_json(&dir.join("a/run.mcap"), volcano_io::run_log::TOPIC_EVENTS).expect("log");
    assert_eq!(events.last().expect("event")["kind"], "error");
    let allowed = text.replace("may_lose_all_lava = false", "may_lose_all_lava = true");
    let o = common::run_text("fall.toml", &allowed, &dir.join("b")).expect("allowed");
    assert!((o.time_s - 1.0).abs() < 1e-9);
}

/// `--force` removes exactly the files the run would write (its log, its frame stages' frames and videos, its
/// checkpoints) before it starts, so no stale frame of an earlier, longer run is mixed into this one; anything
/// else in the folder stays. Without `--force` a folder holding any of them is refused, whatever is missing.
#[test]
fn force_replaces_only_the_runs_own_outputs() {
    let dir = temp_dir("force-clears");
    let text = |end: &str| {
        format!(
            "{SCENE}{BLOCK}{STAGES}\n[[stage]]\ntype = \"render\"\nname = \"frames\"\nlava = \"particles\"\nmountain = false\nsmoke = false\ntemperature = false\nwidth_px = 32\nheight_px = 24\nsupersample = 1\n"
        )
        .replace("end_time_s = 0.1", end)
    };
    let run = |end: &str, force: bool| {
        let input = PipelineInput::Text { name: "r.toml".into(), text: text(end) };
        let opts = RunOptions {
            out_dir: dir.to_path_buf(),
            threads: Some(1),
            force,
            checkpoint_every_s: Some(0.05),
            ..Default::default()
        };
        volcano_run::run(&input, &opts, &volcano_core::run::Interrupt::new())
    };
    run("end_time_s = 0.2", false).expect("long run");
    let frames = |d: &Path| -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(d.join("frames"))
            .expect("frames")
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    };
    assert_eq!(frames(&dir).len(), 5, "{:?}", frames(&dir));
    std::fs::write(dir.join("frames/notes.txt"), "mine").expect("user file");
    std::fs::write(dir.join("keep.txt"), "mine").expect("user file");
    // A folder holding only frames (the log removed) is still refused without --force.
    std::fs::remove_file(dir.join("run.mcap")).expect("rm");
    let e = run("end_time_s = 0.1", false).expect_err("refused");
    assert!(matches!(e, RunFailure::OutputExists { .. }) && e.to_string().contains("--force"), "{e}");
    let o = run("end_time_s = 0.1", true).expect("forced");
    assert_eq!(frames(&dir), ["00000.png", "00001.png", "00002.png", "notes.txt"]);
    assert_eq!(o.checkpoints.len(), 1);
    let ckpts = std::fs::read_dir(dir.join("checkpoints")).expect("checkpoints").count();
    assert_eq!(ckpts, 1, "the longer run's later checkpoints are gone");
    assert!(dir.join("keep.txt").is_file());
}

/// A frame file that cannot be written whole (here the rename fails; a full disk fails the write the same way)
/// is an error naming it, and leaves no temporary file.
#[test]
fn a_failed_frame_write_leaves_no_temporary_file() {
    let dir = temp_dir("failed-write");
    let target = dir.join("00001.png");
    std::fs::create_dir_all(target.join("occupied")).expect("a folder where the file should go");
    let e = volcano_io::frame_files::write_whole(&target, b"png bytes").expect_err("cannot replace a folder");
    assert!(e.to_string().contains("00001.png"), "{e}");
    assert!(!dir.join("00001.tmp").exists(), "the temporary file is removed");
}

fn build_within(
    text: &str,
    limit: Option<u64>,
) -> Result<volcano_core::Pipeline, volcano_io::pipeline_file::PipelineFileError> {
    let input = PipelineInput::Text { name: "test.toml".into(), text: text.into() };
    volcano_run::build_within(&input, Some(1), limit).map(|(p, _)| p)
}

/// Budgets before allocating: a spacing that would make hundreds of GiB (the dam break at 2e-4 m made `check`
/// allocate 16 GB and be OOM-killed), one beyond the u32 particle ids (1e-5 m aborted on a 128 TB allocation),
/// one beyond f32 positions (1e-30 m panicked) and an emitter with a 100 m nozzle are refused before anything is
/// allocated, naming the block or stage, the estimate and the budget.
#[test]
fn runs_beyond_the_memory_budget_are_refused_before_allocating() {
    let dam = std::fs::read_to_string(common::repo().join("pipelines/dam_break.toml")).expect("read");
    let gib = 1u64 << 30;
    let e = build_within(&dam.replace("spacing_m = 0.01", "spacing_m = 2e-4"), Some(16 * gib)).expect_err("refused");
    let m = e.to_string();
    assert!(
        matches!(e.kind, ErrorKind::Memory { .. }) && m.contains("over the memory budget of about 16.00 GiB"),
        "{m}"
    );
    assert!(m.starts_with("test.toml:") && m.contains("--memory-limit"), "{m}");
    let e = build_within(&dam.replace("spacing_m = 0.01", "spacing_m = 1e-5"), Some(u64::MAX)).expect_err("ids");
    let m = e.to_string();
    assert!(m.contains("block 0") && m.contains("2^32 particle ids"), "{m}");
    assert_eq!(e.line, line_of(&dam, "[[block]]"), "{m}");
    let e = build_within(&dam.replace("spacing_m = 0.01", "spacing_m = 1e-30"), None).expect_err("f32");
    assert!(matches!(e.kind, ErrorKind::OutOfRange { .. }) && e.to_string().contains("spacing_m"), "{e}");
    // The dam break itself fits in 1 GiB.
    build_within(&dam, Some(gib)).expect("the dam break fits");

    let eruption = std::fs::read_to_string(common::repo().join("pipelines/eruption_small.toml")).expect("read");
    let wide = eruption.replace("radius_m = 0.1\nspeed_m_s = 1.5", "radius_m = 100.0\nspeed_m_s = 1.5");
    assert_ne!(wide, eruption);
    let e = build_within(&wide, Some(16 * gib)).expect_err("a 100 m nozzle");
    let m = e.to_string();
    assert!(m.contains("stage `emitter`") && m.contains("can emit"), "{m}");
    assert_eq!(e.line, line_of(&wide, "type = \"emitter\"") - 1, "{m}");
}

/// The smoke emitter is bounded by `max_smoke` at run time whatever its rate (4e9 per second grew to 4 GB).
#[test]
fn the_smoke_emitter_stays_within_its_cap_at_any_rate() {
    let eruption = std::fs::read_to_string(common::repo().join("pipelines/eruption_small.toml")).expect("read");
    let text = eruption.replace("rate_hz = 2.0", "rate_hz = 4e9").replace("max_smoke = 20000", "max_smoke = 500");
    assert!(text.contains("rate_hz = 4e9") && text.contains("max_smoke = 500"));
    let mut p = build_within(&text, Some(1 << 30)).expect("builds");
    assert!(p.memory_estimate().peak[volcano_core::Phase::Smoke.index()] <= 500);
    for _ in 0..60 {
        p.step().expect("step");
        assert!(p.store().phase(volcano_core::Phase::Smoke).len() <= 500);
    }
    assert!(!p.store().phase(volcano_core::Phase::Smoke).is_empty(), "the emitter ran");
}

/// Far-away or huge coordinates are a named error in the neighbour grid, the surface reconstruction and
/// `volcano surface` (a PLY vertex at 1e30 m panicked with a clamp of min > max, once per thread).
#[test]
fn far_away_coordinates_are_named_errors_not_panics() {
    use glam::Vec3A;
    use volcano_stages::surface::marching_cubes::{SurfaceInput, SurfaceParams, reconstruct};
    let sets = [
        vec![Vec3A::ZERO, Vec3A::new(0.01, 0.0, 0.0), Vec3A::new(1e30, 0.0, 0.0)],
        vec![Vec3A::ZERO, Vec3A::splat(3e38), Vec3A::splat(-3e38)],
    ];
    let everywhere = volcano_core::scene::Aabb { min: Vec3A::splat(f32::MIN), max: Vec3A::splat(f32::MAX) };
    let params = SurfaceParams {
        particle_radius_m: 0.005,
        smoothing_length_radii: 2.0,
        cube_size_radii: 0.5,
        iso_threshold: 0.6,
    };
    for x in &sets {
        let e = volcano_core::neighbors::Grid::build(x, None, &everywhere, 0.02).expect_err("too far apart");
        assert!(e.to_string().contains("cells"), "{e}");
        let input = SurfaceInput { positions: x, temperature_k: None, solid: None };
        let e = reconstruct(&input, &params).expect_err("too far apart");
        assert!(e.to_string().contains("too far apart"), "{e}");
    }
    let dir = temp_dir("far-ply");
    let ply = dir.join("far.ply");
    std::fs::write(
        &ply,
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n0.01 0 0\n1e30 0 0\n",
    )
    .expect("write");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_volcano"))
        .args(["surface"])
        .arg(&ply)
        .args(["--particle-radius", "0.005", "--out"])
        .arg(dir.join("mesh.ply"))
        .output()
        .expect("run");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("far.ply") && err.contains("too far apart") && !err.contains("panicked"), "{err}");
    assert!(!dir.join("mesh.ply").exists());
}

/// What the fuzzer (`tests/fuzz.rs`) found, pinned: a kernel support of 1e9 spacings hung the build in its
/// neighbourhood count, an emitter speed of 1e30 m/s wrapped the memory estimate to 0.02 GiB and aborted on a
/// 1.7 GB allocation, a block at 1e30 K panicked in the viscosity table, and a PLY header announcing 10^14
/// vertices aborted on its allocation. Each is now a refusal on its line (or of its file).
#[test]
fn what_the_fuzzer_found_is_refused() {
    let read = |f: &str| std::fs::read_to_string(common::repo().join("pipelines").join(f)).expect("read");
    let cases = [
        (read("dam_break.toml").replace("support_factor = 2.0", "support_factor = 1e9"), "support_factor"),
        (read("fountain.toml").replace("speed_m_s = 2.0", "speed_m_s = 1e30"), "2^32 particle ids"),
        (read("slope_dynamic.toml").replace("temperature_k = 500.0", "temperature_k = 1e30"), "temperature_k"),
    ];
    for (text, needle) in cases {
        let e = build_within(&text, Some(1 << 30)).expect_err("refused");
        assert!(e.line > 0 && e.to_string().contains(needle), "{e}");
    }
    let dir = temp_dir("huge-ply");
    let ply = dir.join("huge.ply");
    std::fs::write(&ply, "ply\nformat binary_little_endian 1.0\nelement vertex 99999999999999\nproperty float x\nproperty float y\nproperty float z\nend_header\n\0\0\0\0").expect("write");
    let e = volcano_io::particle_file::read_ply_points(&ply).expect_err("refused");
    assert!(e.to_string().contains("huge.ply") && e.to_string().contains("announced"), "{e}");
}

/// Requests a stop while output frame `index` is being written (a Ctrl-C during its surface extraction).
struct StopDuringFrame<'a> {
    index: u64,
    interrupt: &'a volcano_core::run::Interrupt,
}

impl volcano_core::run::Sink for StopDuringFrame<'_> {
    fn on_frame(
        &mut self,
        _p: &volcano_core::Pipeline,
        frame: &mut volcano_core::run::Frame,
        _events: &mut Vec<volcano_core::run::Event>,
    ) -> Result<(), volcano_core::run::SinkError> {
        if frame.index == self.index && frame.cause == volcano_core::run::FrameCause::Output {
            self.interrupt.request("SIGINT (Ctrl-C)");
        }
        Ok(())
    }
}

/// A stop during an output frame writes that frame once (not again as the interrupt's frame), its checkpoint
/// resumes to the uninterrupted state, and frame N of the resumed run's log is frame N of the uninterrupted
/// one, in the log and through `export --frame N`.
#[test]
fn a_stop_during_a_frame_writes_it_once_and_frame_numbers_hold_across_a_resume() {
    let dir = temp_dir("stop-during-frame");
    let input = short_dam();
    let opts = |out: &str, on_interrupt| interrupt_options(&dir.join(out), on_interrupt);
    let none = volcano_core::run::Interrupt::new();
    let whole = volcano_run::run(&input, &opts("whole", false), &none).expect("uninterrupted");
    let interrupt = volcano_core::run::Interrupt::new();
    let mut stop = StopDuringFrame { index: 2, interrupt: &interrupt };
    volcano_run::run_with(&input, &opts("stopped", true), &interrupt, &mut [&mut stop]).expect_err("stopped");
    let stats = |run: &str| -> Vec<serde_json::Value> {
        volcano_io::read_json(&dir.join(run).join("run.mcap"), volcano_io::run_log::TOPIC_STATS).expect("stats")
    };
    let frames: Vec<u64> = stats("stopped").iter().filter_map(|f| f["frame"].as_u64()).collect();
    assert_eq!(frames, [0, 1, 2], "frame 2 once, no repeat of its state");
    let ckpt = std::fs::read_dir(dir.join("stopped/checkpoints")).expect("dir").flatten().next().expect("ckpt").path();
    let resumed = volcano_run::resume(&ckpt, &opts("resumed", false), &none).expect("resume");
    assert_eq!(resumed.state_hash, whole.state_hash);
    let (a, b) = (stats("whole"), stats("resumed"));
    assert_eq!(b.first().and_then(|f| f["frame"].as_u64()), Some(2), "the resumed log starts at frame 2");
    for f in &b {
        let n = f["frame"].as_u64().expect("n") as usize;
        assert_eq!(f["time_s"], a[n]["time_s"], "frame {n}");
    }
    let n = a.len() - 2;
    let export = |run: &str| {
        let out = dir.join(format!("export-{run}"));
        let files =
            volcano_io::export::export_frame(&dir.join(run).join("run.mcap"), n, volcano_io::export::Format::Ply, &out)
                .expect("export");
        files.iter().map(|f| std::fs::read(f).expect("read")).collect::<Vec<_>>()
    };
    assert_eq!(export("whole"), export("resumed"), "export --frame {n} of either log");
}
