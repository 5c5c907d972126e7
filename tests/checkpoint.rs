//! Restart and determinism: a run resumed from a checkpoint ends in the same state, bit for bit, as the
//! uninterrupted run (the state hash covers every checkpointed column, the clock, every stage's random stream and
//! hidden state); the same pipeline, seed and thread count always give the same hash, pinned per solver in
//! `tests/golden/state_hashes.txt`; a damaged checkpoint is refused with a message naming the file.

use crate::common;

use std::path::Path;

use common::*;
use volcano_run::{PipelineInput, RunFailure, RunOptions, RunOutcome};

fn options(out: &Path, checkpoint_every_s: Option<f64>) -> RunOptions {
    RunOptions { out_dir: out.into(), threads: Some(2), force: true, checkpoint_every_s, ..Default::default() }
}

fn run(name: &str, text: &str, out: &Path, every: Option<f64>) -> RunOutcome {
    let input = PipelineInput::Text { name: name.into(), text: text.into() };
    volcano_run::run(&input, &options(out, every), &volcano_core::run::Interrupt::new()).expect("run")
}

/// The coarse dam break (1000 particles) for 0.3 s with `solver` in place of WCSPH.
fn dam_break(solver: &str) -> String {
    let lines = match solver {
        "wcsph" => "type = \"wcsph\"\nstiffness_pa = 50000.0\nviscosity_alpha = 0.02".to_string(),
        s => format!("type = \"{s}\"\nkinematic_viscosity_m2_s = 0.001"),
    };
    let text = std::fs::read_to_string(repo().join("pipelines/dam_break.toml"))
        .expect("read")
        .replace("spacing_m = 0.01", "spacing_m = 0.02")
        .replace("end_time_s = 1.0", "end_time_s = 0.3")
        .replace("max_dt_s = 2e-4", "max_dt_s = 1e-3")
        .replace("reorder_every_steps = 50", "reorder_every_steps = 7")
        .replace("type = \"wcsph\"\nstiffness_pa = 50000.0\nviscosity_alpha = 0.02", &lines);
    assert!(text.contains(&format!("type = \"{solver}\"")) && text.contains("end_time_s = 0.3"));
    text
}

/// Resumes from every checkpoint of `reference` and compares the end state's hash.
fn every_resume_matches(reference: &RunOutcome, label: &str) {
    assert!(reference.checkpoints.len() >= 2, "{label}: checkpoints {:?}", reference.checkpoints);
    for (k, ckpt) in reference.checkpoints.iter().enumerate() {
        let out = temp_dir(&format!("resume-{label}-{k}"));
        let resumed =
            volcano_run::resume(ckpt, &options(&out, None), &volcano_core::run::Interrupt::new()).expect("resume");
        assert!((resumed.time_s - reference.time_s).abs() < 1e-12);
        assert_eq!(
            resumed.state_hash,
            reference.state_hash,
            "{label}: resumed from {} ends in another state",
            ckpt.display()
        );
        assert!(resumed.steps > 0 && resumed.steps < reference.steps);
        // The resumed log starts where the checkpoint was taken and is finished.
        let counts = channel_counts(&resumed.log_path);
        assert_eq!(counts["/volcano/steps"], resumed.steps);
    }
}

/// DFSPH keeps per-particle warm starts in the store; reordering every 7 steps permutes them with the
/// particles; the CFL time step depends on the velocities. All of it must come back.
#[test]
fn a_resumed_dfsph_dam_break_equals_the_uninterrupted_run() {
    let dir = temp_dir("ckpt-dfsph");
    let reference = run("dam_dfsph.toml", &dam_break("dfsph"), &dir, Some(0.1));
    every_resume_matches(&reference, "dfsph");
}

/// `volcano resume --set`: the checkpoint's pipeline with a key changed runs on from the saved state. The same
/// value again ends bit for bit where the uninterrupted run does; a ten times stiffer viscosity ends elsewhere,
/// and the resumed run's own checkpoints keep the changed pipeline. A key no stage takes is refused, naming it.
/// A run whose steps are taken again when PCISPH diverges (the falling block at CFL 1, `tests/sph.rs`) resumes
/// bit for bit from every checkpoint, also from one taken while the step limit a retry left is growing back
/// (the limit is run state: without it the resumed run takes longer steps at once).
#[test]
fn a_resumed_run_with_retried_steps_equals_the_uninterrupted_run() {
    let text = crate::sph::falling_block(1.0, 0.01, "divergence_dt_factor = 0.5");
    let dir = temp_dir("retry-reference");
    let reference = run("drop_retry.toml", &text, &dir, Some(0.1));
    let limited = reference
        .checkpoints
        .iter()
        .filter(|c| volcano_io::checkpoint::read_checkpoint(c).expect("read").state.dt_limit_s.is_some())
        .count();
    assert!(limited >= 1, "no checkpoint was taken while a step limit was active: {:?}", reference.checkpoints);
    every_resume_matches(&reference, "retry");
}

#[test]
fn a_resume_with_a_setting_runs_the_changed_pipeline_from_the_saved_state() {
    let dir = temp_dir("ckpt-set");
    let reference = run("dam_dfsph.toml", &dam_break("dfsph"), &dir, Some(0.1));
    let ckpt = &reference.checkpoints[0];
    let resume = |key: &str, value: f64, out: &str| {
        let setting = vec![(key.to_string(), toml::Value::Float(value))];
        let opts = options(&temp_dir(out), Some(0.1));
        volcano_run::resume_with(ckpt, &setting, &opts, &volcano_core::run::Interrupt::new(), &mut [])
    };
    let same = resume("dfsph.kinematic_viscosity_m2_s", 0.001, "ckpt-set-same").expect("resume");
    assert_eq!(same.state_hash, reference.state_hash, "the same value again");
    let stiffer = resume("dfsph.kinematic_viscosity_m2_s", 0.01, "ckpt-set-stiffer").expect("resume");
    assert!((stiffer.time_s - reference.time_s).abs() < 1e-12);
    assert_ne!(stiffer.state_hash, reference.state_hash, "a ten times stiffer viscosity");
    let last = stiffer.checkpoints.last().expect("the resumed run checkpoints");
    let text = volcano_io::read_checkpoint(last).expect("read").meta.pipeline_text;
    assert!(text.contains("kinematic_viscosity_m2_s = 0.01"), "{text}");
    let e = resume("dfsph.no_such_key", 1.0, "ckpt-set-bad").expect_err("refused");
    assert!(e.to_string().contains("no_such_key"), "{e}");
}

/// The fountain's emitter counts layers per pulse (stage hidden state) and the lifetime stage deletes
/// particles: emission, deletion and the id counter must come back.
#[test]
fn a_resumed_fountain_equals_the_uninterrupted_run() {
    let text = std::fs::read_to_string(repo().join("pipelines/fountain.toml")).expect("read");
    let dir = temp_dir("ckpt-fountain");
    let reference = run("fountain.toml", &text, &dir, Some(0.4));
    // Checkpoints at 0.4 s (first pulse), 0.8 s (between pulses), 1.2 s (second pulse).
    assert_eq!(reference.checkpoints.len(), 3);
    every_resume_matches(&reference, "fountain");
}

/// Checkpoints on a wall-clock cadence (`--checkpoint-every 30min`) land on output frames too and resume bit
/// for bit. With an interval shorter than any frame, every output frame but the last gets one.
#[test]
fn wall_clock_checkpoints_land_on_frames_and_resume_bit_for_bit() {
    let text = std::fs::read_to_string(repo().join("pipelines/fountain.toml")).expect("read");
    let input = PipelineInput::Text { name: "fountain.toml".into(), text };
    let dir = temp_dir("ckpt-wall");
    let opts = RunOptions { checkpoint_every_wall_s: Some(1e-9), ..options(&dir, None) };
    let reference = volcano_run::run(&input, &opts, &volcano_core::run::Interrupt::new()).expect("run");
    assert_eq!(
        reference.checkpoints.len() as u64,
        reference.frames - 2,
        "every output frame but the first and the last"
    );
    every_resume_matches(&reference, "wall");
    assert_eq!(
        volcano_io::sinks::CheckpointCadence::parse("30min"),
        Ok(volcano_io::sinks::CheckpointCadence::Wall(1800.0))
    );
    assert_eq!(
        volcano_io::sinks::CheckpointCadence::parse("2h"),
        Ok(volcano_io::sinks::CheckpointCadence::Wall(7200.0))
    );
    assert_eq!(
        volcano_io::sinks::CheckpointCadence::parse("90s"),
        Ok(volcano_io::sinks::CheckpointCadence::Wall(90.0))
    );
    assert_eq!(
        volcano_io::sinks::CheckpointCadence::parse("0.5"),
        Ok(volcano_io::sinks::CheckpointCadence::Simulated(0.5))
    );
    for bad in ["0", "-1s", "abc", "10 days", ""] {
        assert!(volcano_io::sinks::CheckpointCadence::parse(bad).is_err(), "{bad}");
    }
}

/// The same pipeline, seed and thread count give the same state hash, run after run; the hash of each solver is
/// pinned in `tests/golden/state_hashes.txt`. A change that alters the numerics changes these on purpose: rerun
/// with `VOLCANO_BLESS=1` to write the new hashes, and say why in the commit.
#[test]
fn golden_state_hashes_per_solver() {
    let golden_path = repo().join("tests/golden/state_hashes.txt");
    let golden = std::fs::read_to_string(&golden_path).unwrap_or_default();
    let bless = std::env::var_os("VOLCANO_BLESS").is_some();
    let mut lines = Vec::new();
    for solver in ["wcsph", "pcisph", "dfsph"] {
        let text = dam_break(solver).replace("end_time_s = 0.3", "end_time_s = 0.1");
        let a = run("golden.toml", &text, &temp_dir(&format!("golden-a-{solver}")), None);
        let b = run("golden.toml", &text, &temp_dir(&format!("golden-b-{solver}")), None);
        assert_eq!(a.state_hash, b.state_hash, "{solver}: two runs of the same pipeline differ");
        let line = format!("{solver} {:#018x}", a.state_hash);
        if !bless {
            assert!(
                golden.lines().any(|l| l.trim() == line),
                "{solver}: state hash {:#018x} is not the golden one in {} (rerun with VOLCANO_BLESS=1 if the \
                 numerics changed on purpose)",
                a.state_hash,
                golden_path.display()
            );
        }
        lines.push(line);
    }
    if bless {
        std::fs::create_dir_all(golden_path.parent().expect("dir")).expect("mkdir");
        std::fs::write(&golden_path, lines.join("\n") + "\n").expect("write golden");
    }
}

/// A truncated checkpoint and one with a flipped data byte are refused, naming the file; nothing is written
/// over the original run.
#[test]
fn a_damaged_checkpoint_is_refused() {
    let reference_dir = temp_dir("ckpt-damaged");
    let reference = run("dam_wcsph.toml", &dam_break("wcsph"), &reference_dir, Some(0.1));
    let ckpt = &reference.checkpoints[0];
    let bytes = std::fs::read(ckpt).expect("read");
    let dir = temp_dir("damaged");

    let truncated = dir.join("truncated.ckpt");
    std::fs::write(&truncated, &bytes[..bytes.len() - 100]).expect("write");
    let e = volcano_run::resume(&truncated, &options(&dir.join("a"), None), &volcano_core::run::Interrupt::new())
        .expect_err("truncated");
    assert!(matches!(e, RunFailure::Checkpoint(_)), "{e}");
    assert!(e.to_string().contains("truncated.ckpt") && e.to_string().contains("beyond the file's end"), "{e}");

    let mut flipped = bytes.clone();
    let last = flipped.len() - 5;
    flipped[last] ^= 0x40;
    let path = dir.join("flipped.ckpt");
    std::fs::write(&path, &flipped).expect("write");
    let e = volcano_run::resume(&path, &options(&dir.join("b"), None), &volcano_core::run::Interrupt::new())
        .expect_err("flipped");
    assert!(matches!(e, RunFailure::Restore { .. }), "{e}");
    assert!(e.to_string().contains("flipped.ckpt") && e.to_string().contains("hashes to"), "{e}");

    let garbage = dir.join("garbage.ckpt");
    std::fs::write(&garbage, b"hello").expect("write");
    let e = volcano_run::resume(&garbage, &options(&dir.join("c"), None), &volcano_core::run::Interrupt::new())
        .expect_err("garbage");
    assert!(e.to_string().contains("not a Volcano checkpoint"), "{e}");
}

/// The small eruption's first 0.8 s: the evolving mountain's joined rock (the `heat_slot` column, its order of
/// joining) and its warmed temperatures, the smoke with its temperatures, and the solver's state must come back:
/// every resume ends on the uninterrupted run's state.
#[test]
fn a_resumed_eruption_with_evolving_rock_equals_the_uninterrupted_run() {
    let text = std::fs::read_to_string(repo().join("pipelines/eruption_small.toml")).expect("read").replacen(
        "end_time_s = 6.0",
        "end_time_s = 0.8",
        1,
    );
    assert!(text.contains("mountain = \"evolving\"") && text.contains("end_time_s = 0.8"));
    let dir = temp_dir("ckpt-eruption");
    let reference = run("eruption_small.toml", &text, &dir, Some(0.25));
    every_resume_matches(&reference, "eruption");
}

/// The eruption with its smoke on its own substeps, fast enough (13 times the file's buoyancy) to take two in
/// most steps: the substeps follow from the saved velocities, so a resumed run takes the same ones.
#[test]
fn a_resumed_eruption_with_smoke_substeps_equals_the_uninterrupted_run() {
    let text = crate::eruption::subcycled_eruption()
        .replacen("end_time_s = 6.0", "end_time_s = 0.8", 1)
        .replace("smoke_buoyancy_1_k = 2.5e-4", "smoke_buoyancy_1_k = 3.3e-3");
    assert!(text.contains("subcycle = \"smoke\"") && text.contains("smoke_buoyancy_1_k = 3.3e-3"));
    let dir = temp_dir("ckpt-eruption-substeps");
    let reference = run("subcycled.toml", &text, &dir, Some(0.25));
    every_resume_matches(&reference, "eruption-substeps");
}

/// The viscous current with the viscous solve coupled to the pressure: the pressure solver's last acceleration
/// (`lava.pressure_acceleration`, read by the next step's viscosity) is state, and comes back with the
/// particles, permuted by the reordering every 7 steps.
#[test]
fn a_resumed_coupled_viscous_current_equals_the_uninterrupted_run() {
    let text = std::fs::read_to_string(repo().join("pipelines/viscous_spreading.toml"))
        .expect("read")
        .replacen("spacing_m = 0.01", "spacing_m = 0.02", 1)
        .replacen("end_time_s = 5.0", "end_time_s = 0.3", 1)
        .replacen("reorder_every_steps = 50", "reorder_every_steps = 7", 1);
    assert!(text.contains("pressure_coupling = true") && text.contains("end_time_s = 0.3"));
    let dir = temp_dir("ckpt-coupled");
    let reference = run("viscous_spreading.toml", &text, &dir, Some(0.1));
    every_resume_matches(&reference, "coupled viscous current");
}
