//! The `volcano` binary: stage registration in the binary itself, exit codes and messages, check / graph /
//! stages / inspect, and Ctrl-C leaving a finished log.

use crate::common;

use std::process::{Command, Stdio};

use common::*;

fn volcano() -> Command {
    Command::new(env!("CARGO_BIN_EXE_volcano"))
}

/// The typetag trap: a stage crate the binary never names is dropped by the linker. The binary must list
/// every stage type the stage crate registers (which are exactly those its sources declare: the crate's own
/// test `every_stage_in_the_sources_is_registered` reads them); the test-only stages of this binary aside.
#[test]
fn every_stage_type_is_registered_in_the_binary() {
    let out = volcano().args(["stages", "--names"]).output().expect("run");
    assert!(out.status.success());
    let listed: Vec<String> = String::from_utf8_lossy(&out.stdout).lines().map(str::to_string).collect();
    let expected: Vec<String> =
        volcano_run::stage_type_names().into_iter().filter(|n| !n.starts_with("test_")).map(str::to_string).collect();
    assert!(expected.len() >= 2);
    assert_eq!(listed, expected);
}

#[test]
fn stages_lists_parameters_with_defaults_and_units() {
    let out = volcano().arg("stages").output().expect("run");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("symplectic_euler") && text.contains("skip_solid"), "{text}");
    assert!(text.contains("(default \"lava\")"), "{text}");
    assert!(text.contains("accesses (example): read lava.acceleration"), "{text}");
}

#[test]
fn a_bad_file_exits_non_zero_naming_file_line_stage_and_key() {
    let dir = temp_dir("cli-bad");
    let path = dir.join("bad.toml");
    let text = std::fs::read_to_string(repo().join("pipelines/ballistic.toml"))
        .expect("read")
        .replace("type = \"symplectic_euler\"", "type = \"symplectic_euler\"\nskip_solidd = true");
    std::fs::write(&path, &text).expect("write");
    let line = text[..text.find("skip_solidd").expect("key")].matches('\n').count() + 1;
    for sub in ["check", "run", "graph"] {
        let out = volcano()
            .args([sub, path.to_str().expect("path"), "--quiet"].iter().filter(|a| sub == "run" || **a != "--quiet"))
            .current_dir(&dir)
            .output()
            .expect("run");
        assert!(!out.status.success(), "{sub} must fail");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(&format!("bad.toml:{line}:")), "{sub}: {err}");
        assert!(
            err.contains("stage `symplectic_euler`")
                && err.contains("skip_solidd")
                && err.contains("did you mean `skip_solid`"),
            "{err}"
        );
    }
    assert!(!dir.join("out").exists(), "a pipeline that does not build writes nothing");
}

#[test]
fn check_and_graph_describe_the_default_pipeline() {
    let path = repo().join("pipelines/ballistic.toml");
    let out = volcano().arg("check").arg(&path).output().expect("check");
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("1. gravity")
            && text.contains("2. symplectic_euler")
            && text.contains("after gravity: reads lava.acceleration"),
        "{text}"
    );
    let out = volcano().arg("graph").arg(&path).output().expect("graph");
    let dot = String::from_utf8_lossy(&out.stdout);
    assert!(dot.starts_with("digraph pipeline {") && dot.contains("s0 -> s1"), "{dot}");
    assert!(dot.contains("s0 [label=\"gravity\"]"), "a stage named after its type is named once: {dot}");
    let out = volcano().arg("graph").arg(repo().join("pipelines/eruption_small.toml")).output().expect("graph");
    let dot = String::from_utf8_lossy(&out.stdout);
    assert!(dot.contains("[label=\"smoke_motion\\n(symplectic_euler)\"]"), "a renamed stage shows its type: {dot}");
}

/// `volcano check --set` builds the overridden pipeline and prints its particles and the estimated peak memory
/// of a run (the lava block at half the spacing has about 8x the lava).
#[test]
fn check_takes_settings_and_prints_the_memory_estimate() {
    let path = repo().join("pipelines/lava_block_scale.toml");
    let lava = |sets: &[&str]| {
        let mut cmd = volcano();
        cmd.arg("check").arg(&path);
        for s in sets {
            cmd.arg("--set").arg(s);
        }
        let out = cmd.output().expect("check");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let text = String::from_utf8_lossy(&out.stdout).to_string();
        assert!(text.contains("estimated peak memory") && text.contains("largest scratch"), "{text}");
        let line = text.lines().find(|l| l.starts_with("lava: ")).expect("lava line").to_string();
        line.split_whitespace().nth(1).expect("count").parse::<u64>().expect("number")
    };
    let coarse = lava(&[]);
    let fine = lava(&["scene.spacing_m=0.02"]);
    // 15 x 7 x 15 lattice points at 4 cm, 30 x 15 x 30 at 2 cm.
    assert_eq!((coarse, fine), (1575, 13500), "--set applies");
}

/// `volcano run` without a file runs the embedded default (the small eruption) and writes out/default/run.mcap
/// and the first frame's mesh and image.
#[test]
fn run_without_a_file_runs_the_embedded_default() {
    let dir = temp_dir("cli-default");
    let out = volcano().args(["run", "--quiet", "--max-steps", "3"]).current_dir(&dir).output().expect("run");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("pcisph") && text.contains("neighbor_search") && text.contains("ms/frame"), "{text}");
    // One table: the frame stages in it, and `all` their sum with the step stages, so the shares add up.
    let rows: Vec<Vec<&str>> = text
        .lines()
        .skip_while(|l| !l.starts_with("stage "))
        .skip(1)
        .take_while(|l| !l.starts_with("setup"))
        .map(|l| l.split_whitespace().collect())
        .collect();
    let total = |r: &Vec<&str>| r[r.len() - 4].parse::<f64>().expect("total s");
    let (all, stages) = rows.split_last().expect("rows");
    assert_eq!(all[0], "all", "{text}");
    assert!(stages.iter().any(|r| r[..2] == ["render", "(frame)"]), "{text}");
    let sum: f64 = stages.iter().map(total).sum();
    assert!((sum - total(all)).abs() < 1e-3 * stages.len() as f64, "{sum} against {}: {text}", total(all));
    assert!(dir.join("out/default/render/00000.png").is_file());
    assert!(dir.join("out/default/surface_extraction/00000.ply").is_file());
    let insp = volcano_io::inspect(&dir.join("out/default/run.mcap")).expect("log");
    assert_eq!(insp.steps, 3);
    assert!(insp.metadata["pipeline_file"].contains("embedded default"));
}

#[test]
fn run_writes_the_log_refuses_to_overwrite_and_inspect_reads_it() {
    let dir = temp_dir("cli-run");
    let ballistic = repo().join("pipelines/ballistic.toml");
    let b = ballistic.to_str().expect("path");
    let out = volcano().args(["run", b, "--quiet", "--out", "o"]).current_dir(&dir).output().expect("run");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(table.contains("ms/step") && table.contains("gravity") && table.contains("symplectic_euler"), "{table}");
    let again = volcano().args(["run", b, "--quiet", "--out", "o"]).current_dir(&dir).output().expect("run");
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("--force"));
    let forced =
        volcano().args(["run", b, "--quiet", "--out", "o", "--force"]).current_dir(&dir).output().expect("run");
    assert!(forced.status.success());
    let insp = volcano().arg("inspect").arg(dir.join("o/run.mcap")).output().expect("inspect");
    let text = String::from_utf8_lossy(&insp.stdout);
    assert!(
        text.contains("/volcano/steps") && text.contains("foxglove.PointCloud") && text.contains("symplectic_euler"),
        "{text}"
    );
    assert!(text.contains("event: finished"), "{text}");
}

/// `run --set` overrides keys of the file (one file serves every size); the log keeps the resulting pipeline; a
/// key that applies to nothing, or a bad value, is refused before anything is written.
#[test]
fn run_set_overrides_keys_and_refuses_what_does_not_apply() {
    let dir = temp_dir("cli-set");
    let b = repo().join("pipelines/ballistic.toml");
    let b = b.to_str().expect("path");
    let args = ["run", b, "--quiet", "--out", "o", "--set", "scene.end_time_s=0.04", "--set", "scene.spacing_m=0.04"];
    let out = volcano().args(args).current_dir(&dir).output().expect("run");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("to t = 0.0400 s"), "{text}");
    let log = dir.join("o/run.mcap");
    let meta = volcano_io::inspect(&log).expect("log").metadata;
    assert_eq!(meta["pipeline_file"], format!("{b} [scene.end_time_s=0.04 scene.spacing_m=0.04]"));
    assert!(meta["pipeline_text"].contains("spacing_m = 0.04"), "{}", meta["pipeline_text"]);
    // 0.2 m / 0.04 m = 5 particles per axis instead of 10.
    let p = volcano_run::build(
        &volcano_run::PipelineInput::Text { name: "t".into(), text: meta["pipeline_text"].clone() },
        Some(1),
    )
    .expect("the logged pipeline builds")
    .0;
    assert_eq!(p.store().phase(volcano_core::Phase::Lava).len(), 125);
    let before = std::fs::read(&log).expect("log");
    for (set, needle) in [
        ("wcsph.stiffness_pa=3", "--set wcsph.stiffness_pa=3: no stage of this pipeline takes it"),
        ("scene.spacing_m=abc", "spacing"),
        ("nokey", "expected KEY=VALUE"),
    ] {
        let out = volcano()
            .args(["run", b, "--quiet", "--out", "o", "--force", "--set", set])
            .current_dir(&dir)
            .output()
            .expect("run");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(needle), "{set}: {err}");
    }
    assert_eq!(std::fs::read(&log).expect("log"), before, "a refused run writes nothing");
}

/// Starts a long run, sends `signal` once it is stepping, and returns its output, log path and folder.
#[cfg(unix)]
fn signalled_run(name: &str, signal: &str, extra: &[&str]) -> (std::process::Output, std::path::PathBuf, TempDir) {
    let dir = temp_dir(name);
    let text = std::fs::read_to_string(repo().join("pipelines/ballistic.toml"))
        .expect("read")
        .replace("end_time_s = 0.8", "end_time_s = 10000.0")
        // At rest without gravity: the block stays in the domain however long the run.
        .replace("gravity_m_s2 = [0.0, -9.81, 0.0]", "gravity_m_s2 = [0.0, 0.0, 0.0]")
        .replace("velocity_m_s = [3.0, 3.0, 0.0]", "velocity_m_s = [0.0, 0.0, 0.0]");
    assert!(text.contains("gravity_m_s2 = [0.0, 0.0, 0.0]") && text.contains("velocity_m_s = [0.0, 0.0, 0.0]"));
    std::fs::write(dir.join("long.toml"), text).expect("write");
    let child = volcano()
        .args(["run", "long.toml", "--quiet", "--out", "o"])
        .args(extra)
        .current_dir(&dir)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn");
    // Wait until the log exists (the run has started), then signal.
    let log = dir.join("o/run.mcap");
    for _ in 0..200 {
        if log.exists() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(25));
    }
    std::thread::sleep(std::time::Duration::from_millis(300));
    let kill = Command::new("kill").args([signal, &child.id().to_string()]).status().expect("kill");
    assert!(kill.success());
    (child.wait_with_output().expect("wait"), log, dir)
}

/// Ctrl-C, SIGTERM (what `timeout`, Slurm and `docker stop` send) and SIGHUP all stop the run at the next step
/// with a finished log whose last event names the signal, and exit with 128 + the signal's number.
#[cfg(unix)]
#[test]
fn signals_stop_the_run_with_a_finished_log() {
    for (signal, code, name) in [("-INT", 130, "SIGINT (Ctrl-C)"), ("-TERM", 143, "SIGTERM"), ("-HUP", 129, "SIGHUP")] {
        let (out, log, _dir) = signalled_run(&format!("cli-sig{signal}"), signal, &[]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(code), "{signal}: {err}");
        assert!(err.contains(&format!("stopped by {name}")), "{signal}: {err}");
        let counts = channel_counts(&log);
        assert!(counts["/volcano/steps"] > 0);
        let ev = volcano_io::read_json(&log, volcano_io::run_log::TOPIC_EVENTS).expect("events");
        let last = ev.last().expect("event");
        assert_eq!(last["kind"], "interrupted", "{signal}");
        assert_eq!(last["message"], format!("stopped by {name}"), "{signal}");
    }
}

/// `--checkpoint-on-term`: SIGTERM writes a checkpoint of the last state, which `volcano resume` takes.
#[cfg(unix)]
#[test]
fn sigterm_with_checkpoint_on_term_leaves_a_resumable_checkpoint() {
    let (out, log, _dir) = signalled_run("cli-term-ckpt", "-TERM", &["--checkpoint-on-term"]);
    assert_eq!(out.status.code(), Some(143), "{}", String::from_utf8_lossy(&out.stderr));
    let dir = log.parent().expect("dir").join("checkpoints");
    let ckpts: Vec<_> = std::fs::read_dir(&dir).expect("checkpoints").flatten().map(|e| e.path()).collect();
    assert_eq!(ckpts.len(), 1, "{ckpts:?}");
    let resumed =
        volcano().args(["resume"]).arg(&ckpts[0]).args(["--quiet", "--max-steps", "3"]).output().expect("resume");
    assert!(resumed.status.success(), "{}", String::from_utf8_lossy(&resumed.stderr));
}

/// `volcano run --checkpoint-every` then `volcano resume`: both print the same state hash, and the resumed run
/// lands in `resume-<checkpoint>` beside the checkpoints by default.
#[test]
fn resume_from_the_cli_prints_the_uninterrupted_hash() {
    let dir = temp_dir("cli-resume");
    let out = volcano()
        .args(["run", "pipelines/fountain.toml", "--quiet", "--threads", "2", "--checkpoint-every", "0.5", "--out"])
        .arg(dir.join("run"))
        .current_dir(repo())
        .output()
        .expect("run");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    let hash = |t: &str| t.lines().find_map(|l| l.strip_prefix("state hash: ")).map(str::to_string);
    let ckpt = text.lines().find_map(|l| l.strip_prefix("checkpoint: ")).expect("a checkpoint is printed").to_string();
    let resumed = volcano().args(["resume", &ckpt, "--quiet"]).output().expect("resume");
    assert!(resumed.status.success(), "{}", String::from_utf8_lossy(&resumed.stderr));
    let rtext = String::from_utf8_lossy(&resumed.stdout).to_string();
    assert_eq!(hash(&rtext), hash(&text), "{text}\n{rtext}");
    let stem = std::path::Path::new(&ckpt).file_stem().expect("stem").to_string_lossy().to_string();
    assert!(dir.join("run").join(format!("resume-{stem}")).join("run.mcap").exists(), "{rtext}");
    let bad = volcano().args(["run", "pipelines/fountain.toml", "--checkpoint-every=0"]).current_dir(repo()).output();
    let bad = bad.expect("run");
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--checkpoint-every 0: must be positive"));
}

/// `volcano surface` meshes a particle file like splashsurf would (same parameters), carries the temperature
/// property, checks the topology on request, and names the file and line of a malformed input.
#[test]
fn surface_meshes_a_particle_file_and_rejects_a_bad_one() {
    let dir = temp_dir("cli-surface");
    let (x, t) = volcano_stages::surface::marching_cubes::wave_block(3000, 0.05);
    let input = dir.join("p.ply");
    std::fs::write(&input, volcano_io::particle_file::points_ply(&x, &[("temperature", &t)])).expect("write");
    let out = volcano()
        .args(["surface", "p.ply", "--out", "m.ply", "--particle-radius", "0.025", "--check", "--threads", "2"])
        .current_dir(&dir)
        .output()
        .expect("surface");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("with eq 12 temperatures") && text.contains("closed and manifold"), "{text}");
    let mesh = std::fs::read(dir.join("m.ply")).expect("mesh");
    assert!(mesh.starts_with(b"ply\nformat binary_little_endian 1.0\n"));
    std::fs::write(
        &input,
        "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n",
    )
    .expect("write");
    let bad = volcano()
        .args(["surface", "p.ply", "--out", "m2.ply", "--particle-radius", "0.025"])
        .current_dir(&dir)
        .output()
        .expect("surface");
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("p.ply") && err.contains("x, y and z"), "{err}");
    assert!(!dir.join("m2.ply").exists(), "no mesh for a bad input");
    let neg = volcano()
        .args(["surface", "m.ply", "--out", "m3.ply", "--particle-radius=-1"])
        .current_dir(&dir)
        .output()
        .expect("surface");
    assert!(String::from_utf8_lossy(&neg.stderr).contains("particle_radius_m"), "names the parameter");
}

/// With an `ffmpeg` on the PATH the rendered frames become `<out>/render.mp4` at the output frame rate; when
/// ffmpeg fails the run still succeeds, keeps its frames and logs a warning. (A stand-in ffmpeg records its
/// arguments; the real one is not needed here.)
#[cfg(unix)]
#[test]
fn rendered_frames_become_a_video_when_ffmpeg_is_present() {
    use std::os::unix::fs::PermissionsExt;
    let dir = temp_dir("cli-video");
    let bin = dir.join("bin");
    std::fs::create_dir_all(&bin).expect("bin");
    let fake = |exit: u8| {
        let script = format!(
            "#!/bin/sh\nif [ \"$1\" = \"-version\" ]; then exit 0; fi\nfor last; do :; done\n\
             echo \"$@\" > \"$(dirname \"$last\")/ffmpeg_args.txt\"\n[ {exit} = 0 ] && touch \"$last\"\nexit {exit}\n"
        );
        let f = bin.join("ffmpeg");
        std::fs::write(&f, script).expect("script");
        std::fs::set_permissions(&f, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    };
    let path = format!("{}:{}", bin.display(), std::env::var("PATH").unwrap_or_default());
    let eruption = repo().join("pipelines/eruption_small.toml");
    let run = |out: &str| {
        volcano()
            .arg("run")
            .arg(&eruption)
            .args(["--quiet", "--max-steps", "2", "--out", out])
            .env("PATH", &path)
            .current_dir(&dir)
            .output()
            .expect("run")
    };
    fake(0);
    let ok = run("a");
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    assert!(String::from_utf8_lossy(&ok.stdout).contains("video: a/render.mp4"));
    assert!(dir.join("a/render.mp4").is_file());
    let args = std::fs::read_to_string(dir.join("a/ffmpeg_args.txt")).expect("args");
    assert!(args.contains("-framerate 10") && args.contains("a/render/*.png"), "{args}");
    fake(1);
    let failed = run("b");
    assert!(failed.status.success(), "a failing ffmpeg does not fail the run");
    assert!(dir.join("b/render/00000.png").is_file() && !dir.join("b/render.mp4").exists());
    let insp = volcano_io::inspect(&dir.join("b/run.mcap")).expect("log");
    assert!(
        insp.events.iter().any(|e| e["message"].as_str().is_some_and(|m| m.contains("ffmpeg could not encode"))),
        "{:?}",
        insp.events
    );
}

/// `volcano compare` of two runs of one file: each run's label has its folder (both were `ballistic`), the
/// chart's files are written and the CSV has both runs; `--label` names them in order; a label count that does
/// not match the logs is refused.
#[test]
fn compare_tells_runs_of_one_file_apart_and_takes_labels() {
    let dir = temp_dir("cli-compare");
    let b = repo().join("pipelines/ballistic.toml");
    for run in ["a", "b"] {
        let out = volcano().arg("run").arg(&b).args(["--quiet", "--out", run]).current_dir(&dir).output().expect("run");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
    let compare = |extra: &[&str]| {
        volcano()
            .args(["compare", "a/run.mcap", "b/run.mcap", "--stat", "mean_speed_m_s", "--out", "c/chart"])
            .args(extra)
            .current_dir(&dir)
            .output()
            .expect("compare")
    };
    let out = compare(&[]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let csv = std::fs::read_to_string(dir.join("c/chart.csv")).expect("csv");
    assert!(csv.contains("\nballistic (a),") && csv.contains("\nballistic (b),"), "{csv}");
    assert!(dir.join("c/chart.png").is_file() && dir.join("c/chart.svg").is_file());
    let out = compare(&["--label", "first", "--label", "second"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let csv = std::fs::read_to_string(dir.join("c/chart.csv")).expect("csv");
    assert!(csv.contains("\nfirst,") && csv.contains("\nsecond,"), "{csv}");
    let out = compare(&["--label", "only"]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("1 --label for 2 run logs"));
}
