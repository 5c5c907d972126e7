//! `volcano sweep` on a tiny dam break (1000 particles, 0.3 s): every combination runs with its own log, the
//! unstable one is reported as such, the time step is bisected, and the CSVs and charts are written.

use crate::common;

use common::*;
use volcano_io::sweep::parse_set;
use volcano_run::PipelineInput;
use volcano_run::sweep::{Status, SweepFailure, SweepOptions, sweep};

/// `pipelines/solver_comparison.toml` at twice the spacing, 0.3 s, two solvers and two time steps.
fn tiny() -> String {
    common::tiny_solver_comparison()
}

/// The sweep file in its own folder (removed with the returned guard).
fn write_tiny(name: &str, text: &str) -> (common::TempDir, std::path::PathBuf) {
    let dir = temp_dir(name);
    let path = dir.join("tiny_comparison.toml");
    std::fs::write(&path, text).expect("write");
    (dir, path)
}

#[test]
fn the_sweep_writes_results_stability_and_charts() {
    let (_in_dir, path) = write_tiny("sweep-in", &tiny());
    let out = temp_dir("sweep-out");
    let opts = SweepOptions { out_dir: out.to_path_buf(), threads: Some(2), force: false, sets: vec![] };
    let mut seen = 0;
    let o = sweep(&PipelineInput::File(path.clone()), &opts, &volcano_core::run::Interrupt::new(), &mut |_, _, _| {
        seen += 1
    })
    .expect("sweep");
    // The reference (WCSPH at 4e-4 s) is not in the grid: 1 + 2 x 2 runs, plus one bisection for WCSPH.
    assert_eq!(o.runs.len(), 6);
    assert_eq!(seen, 6);
    let find = |label: &str| o.runs.iter().find(|r| r.combination.label == label).unwrap_or_else(|| panic!("{label}"));
    assert!(find("solver=wcsph dt=0.0004").is_reference);
    let wc = find("solver=wcsph dt=0.003");
    assert_eq!(wc.status, Status::Unstable, "{}", wc.reason);
    assert!(wc.reason.contains("max density error"), "{}", wc.reason);
    for label in ["solver=wcsph dt=0.001", "solver=dfsph dt=0.001", "solver=dfsph dt=0.003"] {
        let r = find(label);
        assert_eq!(r.status, Status::Stable, "{label}: {}", r.reason);
        assert!((r.simulated_s - 0.3).abs() < 1e-9);
        // The front follows the reference within 5 % of the domain length (measured 0.7-3.6 %).
        let dev = r.front_deviation.expect("front deviation");
        assert!(dev > 0.0 && dev < 0.05, "{label}: {dev}");
        assert_eq!(channel_counts(&r.log_path)["/volcano/steps"], r.steps, "{label}: every run has its own log");
    }
    assert!(find("solver=dfsph dt=0.001").iterations_mean.expect("dfsph iterates") >= 2.0);
    assert!(
        find("solver=dfsph dt=0.001").combination.notes.iter().any(|n| n.contains("stiffness_pa")),
        "dropped keys noted"
    );
    let refined: Vec<_> = o.runs.iter().filter(|r| r.refined).collect();
    assert_eq!(refined.len(), 1);
    let mid = refined[0].dt_s().expect("dt");
    assert!((mid - (1e-3f64 * 3e-3).sqrt()).abs() < 1e-5, "bisected at the geometric mean: {mid}");
    // Largest stable dt: DFSPH 3 ms; WCSPH at least 1 ms, below 3 ms.
    let best = |g: &str| o.stability.iter().find(|(k, _)| k == g).and_then(|(_, d)| *d);
    assert_eq!(best("solver=dfsph"), Some(3e-3));
    let w = best("solver=wcsph").expect("wcsph has a stable step");
    assert!((1e-3..3e-3).contains(&w), "{w}");

    let csv = std::fs::read_to_string(&o.results_csv).expect("results.csv");
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    for col in ["label", "solver", "dt", "status", "wall_per_simulated_s", "density_error_mean", "front_deviation"] {
        assert!(header.contains(&col), "{col} in {header:?}");
    }
    assert_eq!(lines.count(), 6);
    assert!(csv.contains("unstable"));
    let stab = std::fs::read_to_string(o.stability_csv.as_ref().expect("stability.csv")).expect("read");
    assert!(stab.starts_with("group,largest_stable_dt_s,smallest_unstable_dt_s\n"), "{stab}");
    assert!(stab.contains("solver=dfsph,0.003,"), "{stab}");
    assert_eq!(o.charts.len(), 4);
    for c in &o.charts {
        let bytes = std::fs::read(c).expect("chart");
        if c.extension().is_some_and(|e| e == "png") {
            assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{}", c.display());
            assert!(bytes.len() > 10_000, "{} is {} bytes", c.display(), bytes.len());
        } else {
            let svg = String::from_utf8(bytes).expect("utf-8");
            assert!(svg.contains("<svg"), "{}", c.display());
            // The speed chart labels points by their time step and names the solvers in its legend.
            let wanted: &[&str] =
                if c.to_string_lossy().contains("stability") { &["largest stable dt"] } else { &["dt=0.003", "dfsph"] };
            for w in wanted {
                assert!(svg.contains(w), "{} lacks {w}", c.display());
            }
        }
    }

    // A second sweep into the same folder is refused without force; nothing is overwritten.
    let e = sweep(&PipelineInput::File(path), &opts, &volcano_core::run::Interrupt::new(), &mut |_, _, _| {})
        .expect_err("exists");
    assert!(matches!(e, SweepFailure::OutputExists(_)), "{e}");
    assert_eq!(std::fs::read_to_string(&o.results_csv).expect("csv"), csv);
}

#[test]
fn bad_sweep_settings_are_refused_before_anything_runs() {
    let (_in_dir, path) = write_tiny("sweep-bad", &tiny());
    let out = temp_dir("sweep-bad-out");
    let run = |sets: Vec<&str>| {
        let sets = sets.into_iter().map(|s| parse_set(s).expect("parse")).collect();
        let opts = SweepOptions { out_dir: out.to_path_buf(), threads: Some(2), force: true, sets };
        sweep(&PipelineInput::File(path.clone()), &opts, &volcano_core::run::Interrupt::new(), &mut |_, _, _| {})
            .expect_err("refused")
            .to_string()
    };
    let e = run(vec!["solver.stifness_pa=1e4"]);
    assert!(e.contains("`solver.stifness_pa` applies to no combination"), "{e}");
    let e = run(vec!["solver=wcsph,sphx"]);
    assert!(e.contains("solver = \"sphx\": no such stage type") && e.contains("dfsph"), "{e}");
    // A value the scene rejects: the error names the file, the combination and the key.
    let e = run(vec!["dt=-0.001"]);
    assert!(e.contains("tiny_comparison.toml [solver=wcsph dt=-0.001]") && e.contains("dt_s"), "{e}");
    assert!(!out.join("results.csv").exists(), "nothing ran");
    // A [sweep] table with a bad option names its line.
    let text = tiny().replace("refine_dt = 1", "refine_dt = \"once\"");
    let (_bad_dir, bad) = write_tiny("sweep-bad-file", &text);
    let opts = SweepOptions { out_dir: out.to_path_buf(), threads: Some(2), force: true, sets: vec![] };
    let e = sweep(&PipelineInput::File(bad), &opts, &volcano_core::run::Interrupt::new(), &mut |_, _, _| {})
        .expect_err("bad");
    let line = text[..text.find("refine_dt").expect("key")].matches('\n').count() + 1;
    assert!(
        e.to_string().contains(&format!("tiny_comparison.toml:{line}:")) && e.to_string().contains("refine_dt"),
        "{e}"
    );
}

/// A sweep against a reference curve (`[sweep] reference_curve`, a CSV of time_s and the front statistic) instead
/// of a reference run: the curve is the front one DFSPH run logs, shifted by 5 cm, so the deviation the sweep
/// reports must be 5 cm over the domain length along x (1.0 m), to round-off; a curve of another statistic, a bad line,
/// and a curve beside a reference run are refused, naming the file and line.
#[test]
fn a_sweep_measures_its_fronts_against_a_reference_curve() {
    let text = tiny().replace("reference = { solver = \"wcsph\", dt = 4e-4 }\n", "");
    assert!(!text.contains("reference ="), "the reference run is gone");
    let (dir, path) = write_tiny("sweep-curve", &text);
    let sets = || vec![parse_set("solver=dfsph").expect("set"), parse_set("dt=2e-3").expect("set")];
    let go = |path: &std::path::Path, out: &str| {
        let out = temp_dir(out);
        let opts = SweepOptions { out_dir: out.to_path_buf(), threads: Some(2), force: true, sets: sets() };
        let r = sweep(
            &PipelineInput::File(path.to_path_buf()),
            &opts,
            &volcano_core::run::Interrupt::new(),
            &mut |_, _, _| {},
        );
        (r, out)
    };
    let (first, _out) = go(&path, "sweep-curve-a");
    let first = first.expect("sweep");
    let fronts = first.runs[0].fronts().to_vec();
    assert!(fronts.len() >= 3, "frames: {fronts:?}");
    let mut csv = String::from("# the run's own front, 5 cm further\ntime_s,front_x_m\n");
    for (t, x) in &fronts {
        csv.push_str(&format!("{t},{}\n", x + 0.05));
    }
    std::fs::write(dir.join("curve.csv"), &csv).expect("curve");
    let with_curve = text.replace("[sweep]\n", "[sweep]\nreference_curve = \"curve.csv\"\n");
    let (_d2, curved) = write_tiny("sweep-curve-b", &with_curve);
    std::fs::write(curved.parent().expect("dir").join("curve.csv"), &csv).expect("curve");
    let (second, _out2) = go(&curved, "sweep-curve-out");
    let second = second.expect("sweep with a curve");
    assert_eq!(second.runs.len(), 1, "no reference run with a curve");
    let dev = second.runs[0].front_deviation.expect("deviation");
    assert!((dev - 0.05).abs() < 1e-6, "deviation {dev} against 0.05");

    let refuse = |curve: &str, file_text: &str| -> String {
        let (_d, p) = write_tiny("sweep-curve-bad", file_text);
        std::fs::write(p.parent().expect("dir").join("curve.csv"), curve).expect("curve");
        let (r, _o) = go(&p, "sweep-curve-bad-out");
        r.expect_err("refused").to_string()
    };
    let e = refuse(&csv.replace("front_x_m", "front_y_m"), &with_curve);
    assert!(e.contains("front_y_m") && e.contains("front_x_m"), "{e}");
    let e = refuse("time_s,front_x_m\n0.0,1.0\n0.1,one\n", &with_curve);
    assert!(e.contains("curve.csv:3") && e.contains("two numbers"), "{e}");
    let e = refuse(&csv, &with_curve.replace("[sweep]\n", "[sweep]\nreference = { dt = 1e-3 }\n"));
    assert!(e.contains("both reference and reference_curve"), "{e}");
}
