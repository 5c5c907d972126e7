//! `volcano sweep --slurm` on a real one-node Slurm cluster (`tests/slurm/cluster.sh start`, which `.ci/run`
//! runs before the tests): a sweep of five short dam breaks submitted as a job array, collected, and compared
//! with the same sweep run locally (the same rows and, with one thread each, the same state hashes); a task
//! stopped by SIGTERM through the scheduler writes its checkpoint, is requeued, resumes from it and ends as the
//! uninterrupted run does.
//!
//! Without a cluster the tests say so on stderr and stop; with `VOLCANO_REQUIRE_SLURM=1` (set by `.ci/run`) a
//! missing cluster fails them.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use crate::common;

use common::*;

/// Whether the cluster answers; panics when it must (`VOLCANO_REQUIRE_SLURM=1`) and does not.
fn cluster() -> bool {
    let up = Command::new("sinfo")
        .args(["-h", "-o", "%T"])
        .output()
        .is_ok_and(|o| o.status.success() && String::from_utf8_lossy(&o.stdout).lines().any(|l| !l.contains("down")));
    if !up {
        assert!(
            std::env::var("VOLCANO_REQUIRE_SLURM").as_deref() != Ok("1"),
            "VOLCANO_REQUIRE_SLURM=1 but no Slurm cluster answers: tests/slurm/cluster.sh start"
        );
        eprintln!("SKIPPED: no Slurm cluster answers (sinfo); start one with `tests/slurm/cluster.sh start`");
    }
    up
}

fn volcano(args: &[&str]) -> std::process::Output {
    let o = Command::new(env!("CARGO_BIN_EXE_volcano")).args(args).output().expect("volcano");
    assert!(
        o.status.success(),
        "volcano {args:?}: {}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

/// `pipelines/solver_comparison.toml` at twice the spacing, 0.3 s, WCSPH and DFSPH at three time steps (one
/// WCSPH step unstable), no bisection: five runs with the reference.
fn tiny(dir: &Path) -> PathBuf {
    let text = tiny_solver_comparison().replace("refine_dt = 1", "refine_dt = 0");
    assert!(text.contains("refine_dt = 0"));
    let path = dir.join("tiny_comparison.toml");
    std::fs::write(&path, text).expect("write");
    path
}

/// The rows of a results.csv without what differs between equal runs (wall times, the log's path).
fn rows(csv: &Path) -> Vec<Vec<(String, String)>> {
    let text = std::fs::read_to_string(csv).expect("results.csv");
    let mut lines = text.lines();
    let header: Vec<String> = lines.next().expect("header").split(',').map(str::to_string).collect();
    lines
        .map(|l| {
            header
                .iter()
                .cloned()
                .zip(l.split(',').map(str::to_string))
                .filter(|(k, _)| !matches!(k.as_str(), "wall_s" | "wall_per_simulated_s" | "log"))
                .collect()
        })
        .collect()
}

/// Waits (at most `limit`) for `done`, polling.
fn wait_for(what: &str, limit: Duration, mut done: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !done() {
        assert!(t0.elapsed() < limit, "waited {limit:?} for {what}");
        std::thread::sleep(Duration::from_millis(250));
    }
}

/// The job id `--slurm` printed.
fn job_id(out: &std::process::Output) -> String {
    let text = String::from_utf8_lossy(&out.stdout);
    let id = text.split_whitespace().skip_while(|w| *w != "job").nth(1).expect("submitted job N");
    assert!(id.chars().all(|c| c.is_ascii_digit()), "{text}");
    id.to_string()
}

#[test]
fn a_sweep_submitted_to_slurm_gives_the_local_sweeps_results() {
    if !cluster() {
        return;
    }
    let dir = temp_dir("slurm-sweep");
    let file = tiny(&dir);
    let out = dir.join("array");
    let (f, o) = (file.to_str().expect("utf-8"), out.to_str().expect("utf-8"));
    // A dry run prints the script and writes nothing.
    let dry = volcano(&["sweep", f, "--slurm", "--dry-run", "--threads", "1", "--out", o, "--time", "10:00"]);
    let script = String::from_utf8_lossy(&dry.stdout);
    assert!(script.contains("#SBATCH --array=0-4") && script.contains("#SBATCH --time=10:00"), "{script}");
    assert!(script.contains("--task \"$SLURM_ARRAY_TASK_ID\""), "{script}");
    assert!(!out.exists(), "a dry run writes nothing");

    let submitted = volcano(&["sweep", f, "--slurm", "--threads", "1", "--out", o, "--max-running", "2"]);
    let job = job_id(&submitted);
    wait_for("the array's five results", Duration::from_secs(300), || {
        std::fs::read_dir(&out)
            .is_ok_and(|d| d.filter_map(Result::ok).filter(|e| e.path().join("result.json").exists()).count() == 5)
    });
    let status = volcano(&["sweep", "--status", o]);
    let text = String::from_utf8_lossy(&status.stdout);
    assert!(text.contains("5 of 5 done"), "{text}");
    let collected = volcano(&["sweep", "--collect", o]);
    let text = String::from_utf8_lossy(&collected.stdout);
    assert!(text.contains("largest stable time step per group"), "{text}");
    for f in ["results.csv", "stability.csv", "speed_accuracy.png", "stability.svg"] {
        assert!(out.join(f).exists(), "{f}");
    }
    // Submitting again submits nothing: every task is done.
    let again = volcano(&["sweep", f, "--slurm", "--threads", "1", "--out", o]);
    assert!(String::from_utf8_lossy(&again.stdout).contains("all 5 tasks are done"));

    let local = dir.join("local");
    let opts = volcano_run::sweep::SweepOptions { out_dir: local.clone(), threads: Some(1), ..Default::default() };
    let input = volcano_run::PipelineInput::File(file.clone());
    volcano_run::sweep::sweep(&input, &opts, &volcano_core::run::Interrupt::new(), &mut |_, _, _| {})
        .expect("local sweep");
    let (array_rows, local_rows) = (rows(&out.join("results.csv")), rows(&local.join("results.csv")));
    assert_eq!(array_rows.len(), 5);
    assert_eq!(array_rows, local_rows, "the array's results against the local sweep's");
    assert!(
        array_rows.iter().all(|r| r.iter().any(|(k, v)| k == "state_hash" && (v.is_empty() || v.starts_with("0x"))))
    );
    assert_eq!(
        std::fs::read_to_string(out.join("stability.csv")).expect("stability"),
        std::fs::read_to_string(local.join("stability.csv")).expect("stability")
    );
    let log = std::fs::read_to_string(out.join("slurm").join(format!("{job}_0.out"))).expect("task 0's output");
    assert!(log.contains("task 0 `"), "{log}");
}

#[test]
fn a_task_stopped_by_sigterm_resumes_from_its_checkpoint_when_requeued() {
    if !cluster() {
        return;
    }
    let dir = temp_dir("slurm-requeue");
    let file = tiny(&dir);
    let out = dir.join("array");
    let (f, o) = (file.to_str().expect("utf-8"), out.to_str().expect("utf-8"));
    // One task: WCSPH at 2e-4 s for 2 s, 10,000 steps.
    let sets = ["--set", "solver=wcsph", "--set", "dt=2e-4", "--set", "scene.end_time_s=2.0"];
    let mut args = vec!["sweep", f, "--slurm", "--threads", "1", "--out", o];
    args.extend(sets);
    let submitted = volcano(&args);
    let job = job_id(&submitted);
    let plan: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("sweep-plan.json")).expect("plan")).expect("json");
    let tasks = plan["tasks"].as_array().expect("tasks");
    let index = tasks.iter().position(|t| t["label"].as_str().is_some_and(|l| l.contains("dt=0.0002"))).expect("task");
    let task_dir = out.join(tasks[index]["folder"].as_str().expect("folder"));
    let task = format!("{job}_{index}");
    // Stop it mid-run, as a time limit or a preemption does: SIGTERM to the batch script (the run itself).
    wait_for("the task's log", Duration::from_secs(120), || task_dir.join("run.mcap").exists());
    std::thread::sleep(Duration::from_secs(2));
    let cancel = Command::new("scancel").args(["--batch", "-s", "TERM", &task]).status().expect("scancel");
    assert!(cancel.success());
    wait_for("the task's checkpoint state", Duration::from_secs(60), || task_dir.join("task-state.json").exists());
    assert!(!task_dir.join("result.json").exists(), "stopped before its end");
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(task_dir.join("task-state.json")).expect("state")).expect("json");
    let checkpoint = PathBuf::from(state["checkpoint"].as_str().expect("checkpoint"));
    assert!(checkpoint.exists() && state["step"].as_u64().expect("step") > 0);
    let text = String::from_utf8_lossy(&volcano(&["sweep", "--status", o]).stdout).to_string();
    assert!(text.contains("interrupted at step"), "{text}");

    // Requeue it, eligible at once (Slurm holds a requeued job for two minutes otherwise).
    wait_for("the stopped task to leave the node", Duration::from_secs(60), || {
        Command::new("squeue").args(["-h", "-t", "R", "-j", &task]).output().is_ok_and(|o| o.stdout.is_empty())
    });
    // slurmd refuses a launch whose credential is from the second it killed the job in (its revocation has a
    // resolution of one second; Slurm's own requeue delay of two minutes never meets it).
    std::thread::sleep(Duration::from_secs(2));
    assert!(Command::new("scontrol").args(["requeue", &task]).status().expect("requeue").success());
    assert!(
        Command::new("scontrol")
            .args(["update", &format!("jobid={task}"), "StartTime=now"])
            .status()
            .expect("update")
            .success()
    );
    wait_for("the requeued task's result", Duration::from_secs(300), || task_dir.join("result.json").exists());
    let result: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(task_dir.join("result.json")).expect("result")).expect("json");
    assert_eq!(result["resumed_from"][0].as_str(), checkpoint.to_str(), "{result}");
    assert_eq!(result["status"], "stable", "{result}");
    let output = std::fs::read_to_string(out.join("slurm").join(format!("{task}.out"))).expect("output");
    assert!(output.contains("stopped at step") && output.contains("resumed from"), "{output}");

    // The same combination run locally in one go: the same state and measurements.
    volcano(&["sweep", "--collect", o]);
    let local = dir.join("local");
    let mut args = vec!["sweep", f, "--threads", "1", "--out", local.to_str().expect("utf-8")];
    args.extend(sets);
    volcano(&args);
    assert_eq!(rows(&out.join("results.csv")), rows(&local.join("results.csv")));
}

/// Without a cluster: `--slurm` through a stand-in `sbatch` (a script that prints a job id) writes the plan and
/// the script; tasks run by hand (`--task I`, what the array runs) write their results; `--collect` with one task
/// missing writes the files of the others, names the missing one and exits 3; `--status` shows it not started;
/// a task index past the sweep and a folder without a plan are refused with messages naming them.
#[test]
fn tasks_run_by_hand_are_collected_and_a_missing_one_is_named() {
    let dir = temp_dir("slurm-by-hand");
    let file = tiny(&dir);
    let bin = dir.join("bin");
    std::fs::create_dir_all(&bin).expect("bin");
    let sbatch = bin.join("sbatch");
    std::fs::write(&sbatch, "#!/bin/sh\necho \"$@\" > \"$(dirname \"$0\")/args\"\necho 4242\n").expect("sbatch");
    let chmod = Command::new("chmod").args(["+x", sbatch.to_str().expect("utf-8")]).status().expect("chmod");
    assert!(chmod.success());
    let path = format!("{}:{}", bin.display(), std::env::var("PATH").unwrap_or_default());
    let out = dir.join("array");
    let (f, o) = (file.to_str().expect("utf-8"), out.to_str().expect("utf-8"));
    let run = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_volcano")).args(args).env("PATH", &path).output().expect("volcano")
    };
    let text = |o: &std::process::Output| {
        format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
    };
    let submitted = run(&["sweep", f, "--slurm", "--threads", "1", "--out", o, "--partition", "short"]);
    assert!(submitted.status.success(), "{}", text(&submitted));
    assert!(text(&submitted).contains("submitted job 4242 (5 tasks, 0 already done)"), "{}", text(&submitted));
    let args = std::fs::read_to_string(bin.join("args")).expect("sbatch's arguments");
    assert!(args.contains("--parsable") && args.contains("sweep.sbatch"), "{args}");
    let script = std::fs::read_to_string(out.join("slurm/sweep.sbatch")).expect("script");
    assert!(script.contains("#SBATCH --partition=short") && script.contains("#SBATCH --array=0-4"), "{script}");
    // An option that would add a line to the script is refused.
    let bad = run(&["sweep", f, "--slurm", "--out", o, "--time", "1:00\n#SBATCH --x"]);
    assert!(!bad.status.success() && text(&bad).contains("--time"), "{}", text(&bad));

    for i in ["0", "1", "2", "4"] {
        let t = run(&["sweep", "--task", i, "--out", o]);
        assert!(t.status.success(), "task {i}: {}", text(&t));
    }
    let again = run(&["sweep", "--task", "0", "--out", o]);
    assert!(text(&again).contains("already done"), "{}", text(&again));
    let past = run(&["sweep", "--task", "9", "--out", o]);
    assert!(!past.status.success() && text(&past).contains("tasks 0 to 4"), "{}", text(&past));
    let nowhere = run(&["sweep", "--collect", dir.to_str().expect("utf-8")]);
    assert!(!nowhere.status.success() && text(&nowhere).contains("sweep-plan.json"), "{}", text(&nowhere));

    let collected = run(&["sweep", "--collect", o]);
    assert_eq!(collected.status.code(), Some(3), "{}", text(&collected));
    assert!(text(&collected).contains("missing: task 3 `solver=dfsph dt=0.001`"), "{}", text(&collected));
    let rows = rows(&out.join("results.csv"));
    assert_eq!(rows.len(), 4, "the four results");
    let status = run(&["sweep", "--status", o]);
    let st = text(&status);
    assert!(
        st.contains("4 of 5 done") && st.lines().any(|l| l.contains("not started") && l.contains("dfsph dt=0.001")),
        "{st}"
    );
    // Resubmitting submits only the missing task.
    let resubmitted = run(&["sweep", f, "--slurm", "--threads", "1", "--out", o]);
    assert!(text(&resubmitted).contains("(1 task, 4 already done)"), "{}", text(&resubmitted));
    let script = std::fs::read_to_string(out.join("slurm/sweep.sbatch")).expect("script");
    assert!(script.contains("#SBATCH --array=3\n"), "{script}");
}
