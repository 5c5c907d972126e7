//! Helpers shared by the integration tests, and two test-only stages that fail on purpose. They register like
//! any stage, without a change to the core (which is the point of the registry).
#![allow(dead_code)]

use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use volcano_core::stage::{Access, StageInfo, Table2Column};
use volcano_core::{Phase, Stage, StageError, StageReport, StepContext, attrs};
use volcano_run::{PipelineInput, RunFailure, RunOptions, RunOutcome};

/// Writes NaN into the velocity of one lava particle at a given step.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TestPoison {
    pub at_step: u64,
    pub row: usize,
}

#[typetag::serde(name = "test_poison")]
impl Stage for TestPoison {
    fn accesses(&self) -> Vec<Access> {
        vec![Access::write(Phase::Lava, attrs::VELOCITY)]
    }
    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        if ctx.step == self.at_step {
            ctx.store.phase_mut(Phase::Lava).vec3_mut("velocity")?[self.row].y = f32::NAN;
        }
        Ok(StageReport::default())
    }
}

volcano_core::inventory::submit! {
    StageInfo { type_name: "test_poison", table2: Table2Column::None, summary: "test only: NaN into a velocity", params: &[], example: "at_step = 1\nrow = 0" }
}

/// Returns an error at a given step.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TestFail {
    pub at_step: u64,
}

#[typetag::serde(name = "test_fail")]
impl Stage for TestFail {
    fn accesses(&self) -> Vec<Access> {
        vec![Access::read(Phase::Lava, attrs::POSITION)]
    }
    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        if ctx.step == self.at_step {
            return Err(StageError::Failed("deliberate failure".into()));
        }
        Ok(StageReport::default().counter("steps_seen", ctx.step as f64))
    }
}

volcano_core::inventory::submit! {
    StageInfo { type_name: "test_fail", table2: Table2Column::None, summary: "test only: fails at a step", params: &[], example: "at_step = 1" }
}

/// Warns at a given step (and carries on).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TestWarn {
    pub at_step: u64,
}

#[typetag::serde(name = "test_warn")]
impl Stage for TestWarn {
    fn accesses(&self) -> Vec<Access> {
        vec![Access::read(Phase::Lava, attrs::POSITION)]
    }
    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        let r = StageReport::default();
        Ok(if ctx.step == self.at_step { r.warning("deliberate warning") } else { r })
    }
}

volcano_core::inventory::submit! {
    StageInfo { type_name: "test_warn", table2: Table2Column::None, summary: "test only: warns at a step", params: &[], example: "at_step = 1" }
}

/// Writes one thermal diffusivity for lava left of x = 0 and another for the rest.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TestConductivitySplit {
    pub left_m2_s: f32,
    pub right_m2_s: f32,
}

#[typetag::serde(name = "test_conductivity_split")]
impl Stage for TestConductivitySplit {
    fn accesses(&self) -> Vec<Access> {
        vec![Access::read(Phase::Lava, attrs::POSITION), Access::write(Phase::Lava, attrs::CONDUCTIVITY)]
    }
    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        let lava = ctx.store.phase_mut(Phase::Lava);
        let x: Vec<f32> = lava.vec3("position")?.iter().map(|v| v.x).collect();
        for (k, x) in lava.f32_mut("conductivity")?.iter_mut().zip(x) {
            *k = if x < 0.0 { self.left_m2_s } else { self.right_m2_s };
        }
        Ok(StageReport::default())
    }
}

volcano_core::inventory::submit! {
    StageInfo {
        type_name: "test_conductivity_split",
        table2: Table2Column::None,
        summary: "test only: two lava diffusivities split at x = 0",
        params: &[],
        example: "left_m2_s = 1e-3\nright_m2_s = 1e-4",
    }
}

/// Sets the boundary temperature to the analytic solution of two half-spaces in contact at x = 0 (hot for
/// x < 0), T = (hot + cold) / 2 - (hot - cold) / 2 erf(x / (2 sqrt(k t))), at the start of every step: Dirichlet
/// data from the exact solution, so a finite bar of particles behaves like the infinite slab.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TestErfWalls {
    pub hot_k: f64,
    pub cold_k: f64,
    pub diffusivity_m2_s: f64,
}

#[typetag::serde(name = "test_erf_walls")]
impl Stage for TestErfWalls {
    fn accesses(&self) -> Vec<Access> {
        vec![
            Access::read(Phase::Boundary, attrs::POSITION),
            Access::write(Phase::Boundary, attrs::TEMPERATURE),
            Access::write(Phase::Boundary, attrs::FACE_DEPTH),
        ]
    }
    /// The walls continue the medium: each carries the exact temperature at its own position, so the face
    /// where a fixed wall's temperature holds passes through it (depth 0).
    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        let t = ctx.time_s;
        let b = ctx.store.phase_mut(Phase::Boundary);
        b.f32_mut(attrs::FACE_DEPTH.name)?.fill(0.0);
        let x: Vec<f64> = b.vec3("position")?.iter().map(|v| f64::from(v.x)).collect();
        for (tb, x) in b.f32_mut("temperature")?.iter_mut().zip(x) {
            *tb = contact_solution(x, t, self.hot_k, self.cold_k, self.diffusivity_m2_s) as f32;
        }
        Ok(StageReport::default())
    }
}

volcano_core::inventory::submit! {
    StageInfo {
        type_name: "test_erf_walls",
        table2: Table2Column::None,
        summary: "test only: boundary temperature from the analytic contact solution",
        params: &[],
        example: "hot_k = 1400.0\ncold_k = 1000.0\ndiffusivity_m2_s = 1e-3",
    }
}

/// T(x, t) of two half-spaces in contact at x = 0 (hot for x < 0); the step itself at t = 0.
pub fn contact_solution(x: f64, t: f64, hot: f64, cold: f64, k: f64) -> f64 {
    if t <= 0.0 {
        return if x < 0.0 { hot } else { cold };
    }
    0.5 * (hot + cold) - 0.5 * (hot - cold) * erf(x / (2.0 * (k * t).sqrt()))
}

/// The error function to 1e-15: Taylor series for |x| < 2.5, the continued fraction of erfc beyond.
pub fn erf(x: f64) -> f64 {
    if x.abs() < 2.5 {
        let mut sum = x;
        let mut term = x;
        for n in 1..200 {
            term *= -x * x / n as f64;
            let add = term / (2 * n + 1) as f64;
            sum += add;
            if add.abs() < 1e-17 {
                break;
            }
        }
        2.0 / std::f64::consts::PI.sqrt() * sum
    } else {
        let z = x.abs();
        // Lentz's method for erfc(z) = exp(-z^2) / sqrt(pi) / (z + 1/2 / (z + 1 / (z + 3/2 / (z + ...)))).
        let tiny = 1e-300;
        let mut f = z;
        let (mut c, mut d) = (z, 0.0);
        for n in 1..200 {
            let a = n as f64 / 2.0;
            d = z + a * d;
            d = if d.abs() < tiny { tiny } else { d };
            c = z + a / c;
            c = if c.abs() < tiny { tiny } else { c };
            d = 1.0 / d;
            let delta = c * d;
            f *= delta;
            if (delta - 1.0).abs() < 1e-16 {
                break;
            }
        }
        let erfc = (-z * z).exp() / (f * std::f64::consts::PI.sqrt());
        (1.0 - erfc).copysign(x)
    }
}

/// At the first step only, sets a phase's velocity to a rigid rotation Omega x (x - centre).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TestRotation {
    pub phase: Phase,
    pub omega_1_s: [f32; 3],
    pub centre_m: [f32; 3],
}

#[typetag::serde(name = "test_rotation")]
impl Stage for TestRotation {
    fn accesses(&self) -> Vec<Access> {
        vec![Access::read(self.phase, attrs::POSITION), Access::write(self.phase, attrs::VELOCITY)]
    }
    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        if ctx.step == 0 {
            let p = ctx.store.phase_mut(self.phase);
            let x = p.vec3("position")?.to_vec();
            let (w, c) = (glam::Vec3A::from_array(self.omega_1_s), glam::Vec3A::from_array(self.centre_m));
            for (v, x) in p.vec3_mut("velocity")?.iter_mut().zip(x) {
                *v = w.cross(x - c);
            }
        }
        Ok(StageReport::default())
    }
}

volcano_core::inventory::submit! {
    StageInfo {
        type_name: "test_rotation",
        table2: Table2Column::None,
        summary: "test only: a rigid rotation at the first step",
        params: &[],
        example: "phase = \"smoke\"\nomega_1_s = [0.0, 0.0, 1.0]\ncentre_m = [0.0, 0.0, 0.0]",
    }
}

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A fresh, empty temporary folder for one test, removed when the value is dropped, kept when the test
/// panicked (for looking at what it wrote; the path is printed). Bind it (`let dir = temp_dir(..)`) for as
/// long as its files are read: a temporary `&temp_dir(..)` is gone at the end of its statement.
#[must_use = "the folder is removed when this value is dropped"]
#[derive(Debug)]
pub struct TempDir(PathBuf);

impl std::ops::Deref for TempDir {
    type Target = std::path::Path;
    fn deref(&self) -> &std::path::Path {
        &self.0
    }
}

impl AsRef<std::path::Path> for TempDir {
    fn as_ref(&self) -> &std::path::Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("test output kept in {}", self.0.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

pub fn temp_dir(name: &str) -> TempDir {
    let d = std::env::temp_dir().join(format!("volcano-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    TempDir(d)
}

pub fn run_text(name: &str, text: &str, out: &std::path::Path) -> Result<RunOutcome, RunFailure> {
    let input = PipelineInput::Text { name: name.into(), text: text.into() };
    let opts = RunOptions { out_dir: out.into(), threads: Some(2), force: true, ..Default::default() };
    volcano_run::run(&input, &opts, &volcano_core::run::Interrupt::new())
}

/// Runs `pipelines/<file>` with `settings` (`KEY=VALUE`, as `volcano run --set` takes them) on top, on 2 threads,
/// into `out`.
pub fn run_pipeline_file(
    file: &str,
    settings: &[impl AsRef<str>],
    out: &std::path::Path,
) -> Result<RunOutcome, RunFailure> {
    let settings: Vec<(String, toml::Value)> =
        settings.iter().map(|s| volcano_io::sweep::parse_setting(s.as_ref()).expect("setting")).collect();
    let input = volcano_run::with_settings(&PipelineInput::File(repo().join("pipelines").join(file)), &settings)
        .expect("settings");
    let opts = RunOptions { out_dir: out.into(), threads: Some(2), force: true, ..Default::default() };
    volcano_run::run(&input, &opts, &volcano_core::run::Interrupt::new())
}

/// Topic -> message count, read with the mcap crate from the summary section (which exists only in a
/// finished file).
pub fn channel_counts(path: &std::path::Path) -> std::collections::BTreeMap<String, u64> {
    let bytes = std::fs::read(path).expect("read log");
    let summary = mcap::Summary::read(&bytes).expect("parse").expect("the log has a summary: it was finished");
    let stats = summary.stats.expect("statistics");
    summary
        .channels
        .values()
        .map(|c| {
            assert!(c.schema.is_some(), "channel {} has no schema", c.topic);
            (c.topic.clone(), stats.channel_message_counts.get(&c.id).copied().unwrap_or(0))
        })
        .collect()
}

/// Panics at a given step (a stage bug).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TestPanic {
    pub at_step: u64,
}

#[typetag::serde(name = "test_panic")]
impl Stage for TestPanic {
    fn accesses(&self) -> Vec<Access> {
        vec![Access::read(Phase::Lava, attrs::POSITION)]
    }
    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        assert!(ctx.step != self.at_step, "deliberate panic at step {}", ctx.step);
        Ok(StageReport::default())
    }
}

volcano_core::inventory::submit! {
    StageInfo { type_name: "test_panic", table2: Table2Column::None, summary: "test only: panics at a step", params: &[], example: "at_step = 1" }
}

/// The error of building pipeline text named `test.toml` on one thread (the test fails if it builds).
pub fn pipeline_error(text: &str) -> volcano_io::pipeline_file::PipelineFileError {
    let input = PipelineInput::Text { name: "test.toml".into(), text: text.into() };
    match input.load().and_then(|l| l.build(Some(1))) {
        Ok(_) => panic!("expected an error for:\n{text}"),
        Err(e) => e,
    }
}

/// 1-based line of the first occurrence of `needle` in `text`.
pub fn line_of(text: &str, needle: &str) -> usize {
    text[..text.find(needle).expect("needle")].matches('\n').count() + 1
}

/// A small scene: a 1 m box, 0.1 m spacing, 0.1 s at a fixed 0.01 s step.
pub const SMALL_SCENE: &str = r#"[scene]
domain_min_m = [0.0, 0.0, 0.0]
domain_max_m = [1.0, 1.0, 1.0]
spacing_m = 0.1
end_time_s = 0.1
output_every_s = 0.05
time_step = { policy = "fixed", dt_s = 0.01 }
"#;

/// A 0.4 m cube of lava in it (64 particles).
pub const SMALL_BLOCK: &str = r#"
[[block]]
type = "fluid_box"
min_m = [0.2, 0.2, 0.2]
max_m = [0.6, 0.6, 0.6]
"#;

/// Gravity and integration.
pub const SMALL_STAGES: &str = r#"
[[stage]]
type = "gravity"

[[stage]]
type = "symplectic_euler"
"#;

/// Least-squares slope of the points (x, y).
pub fn fitted_slope(points: &[(f64, f64)]) -> f64 {
    let n = points.len() as f64;
    let (mx, my) = (points.iter().map(|p| p.0).sum::<f64>() / n, points.iter().map(|p| p.1).sum::<f64>() / n);
    points.iter().map(|(x, y)| (x - mx) * (y - my)).sum::<f64>()
        / points.iter().map(|(x, _)| (x - mx).powi(2)).sum::<f64>()
}

/// `pipelines/solver_comparison.toml` at twice the spacing, 0.3 s, two solvers (WCSPH, DFSPH) and two time steps
/// (1 and 3 ms), the reference WCSPH at 0.4 ms: the sweeps of `tests/sweep.rs` and `tests/slurm.rs`.
pub fn tiny_solver_comparison() -> String {
    let text = std::fs::read_to_string(repo().join("pipelines/solver_comparison.toml"))
        .expect("read")
        .replace("spacing_m = 0.01", "spacing_m = 0.02")
        .replace("end_time_s = 1.0", "end_time_s = 0.3")
        .replace("solver = [\"wcsph\", \"pcisph\", \"dfsph\"]", "solver = [\"wcsph\", \"dfsph\"]")
        .replace("dt = [2e-4, 5e-4, 1e-3, 2e-3, 4e-3]", "dt = [1e-3, 3e-3]")
        .replace("dt = 2e-4 }", "dt = 4e-4 }");
    assert!(
        text.contains("dt = [1e-3, 3e-3]") && text.contains("dt = 4e-4 }") && text.contains("[\"wcsph\", \"dfsph\"]")
    );
    text
}
