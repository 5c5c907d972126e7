//! Declared access is enforced: a stage that reads or writes a column (or a resource) it did not declare fails
//! the step with an error naming the stage and the column, also when it swallows the lookup's error; a stage
//! that stays within its declarations runs as before.

use crate::common;

use common::{SMALL_BLOCK, SMALL_SCENE};
use serde::{Deserialize, Serialize};
use volcano_core::stage::{Access, StageInfo, Table2Column};
use volcano_core::{Phase, RunError, Stage, StageError, StageReport, StepContext, attrs};

/// Looks up what `what` says, having declared only a read of the lava position and a read of the velocity.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TestSneak {
    /// `read` (lava.mass, undeclared), `write` (lava.velocity, declared read), `swallowed` (lava.mass with `.ok()`),
    /// `resource` (an undeclared resource), `stats` (lava.mass in its frame statistics), `declared` (only what it
    /// declared).
    what: String,
}

#[typetag::serde(name = "test_sneak")]
impl Stage for TestSneak {
    fn accesses(&self) -> Vec<Access> {
        vec![Access::read(Phase::Lava, attrs::POSITION), Access::read(Phase::Lava, attrs::VELOCITY)]
    }
    fn frame_stats(&self, store: &volcano_core::ParticleStore, _: &volcano_core::SceneConfig) -> Vec<(String, f64)> {
        let mass = if self.what == "stats" { store.phase(Phase::Lava).f32(attrs::MASS.name).ok() } else { None };
        vec![("sneaked".into(), mass.map_or(0.0, |m| f64::from(m.iter().sum::<f32>())))]
    }
    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        let lava = ctx.store.phase_mut(Phase::Lava);
        match self.what.as_str() {
            "read" => {
                lava.f32(attrs::MASS.name)?;
            }
            "write" => {
                lava.vec3_mut(attrs::VELOCITY.name)?[0].x = 1.0;
            }
            "swallowed" => {
                let _ = lava.f32(attrs::MASS.name).ok();
            }
            "resource" => {
                ctx.resources.get::<u32>("secret")?;
            }
            _ => {
                let n = lava.vec3(attrs::POSITION.name)?.len() + lava.vec3(attrs::VELOCITY.name)?.len();
                return Ok(StageReport::default().counter("rows", n as f64));
            }
        }
        Ok(StageReport::default())
    }
}

volcano_core::inventory::submit! {
    StageInfo { type_name: "test_sneak", table2: Table2Column::None, summary: "test only: looks up what it did not declare", params: &[], example: "what = \"declared\"" }
}

/// The small scene with `test_sneak` (named `sneaky`, looking up `what`) between gravity and integration.
fn pipeline(what: &str) -> String {
    format!(
        "{SMALL_SCENE}{SMALL_BLOCK}\n[[stage]]\ntype = \"gravity\"\n\n[[stage]]\ntype = \"test_sneak\"\nname = \"sneaky\"\n\
         what = \"{what}\"\n\n[[stage]]\ntype = \"symplectic_euler\"\n"
    )
}

fn step_with(what: &str) -> Result<(), RunError> {
    volcano_stages::link();
    let text = pipeline(what);
    let (mut p, _) = volcano_io::parse("access.toml", &text).and_then(|l| l.build(Some(1))).expect("builds");
    p.step().map(|_| ())
}

fn undeclared(what: &str) -> volcano_core::Undeclared {
    match step_with(what) {
        Err(RunError::Undeclared { source, step, .. }) => {
            assert_eq!(step, 0);
            source
        }
        other => panic!("{what}: expected an undeclared-access error, got {other:?}"),
    }
}

#[test]
fn an_undeclared_read_fails_naming_the_stage_and_the_column() {
    let v = undeclared("read");
    assert_eq!((v.stage.as_str(), v.target.as_str(), v.write, v.declared), ("sneaky", "lava.mass", false, None));
    let msg = RunError::Undeclared { step: 0, time_s: 0.0, source: v }.to_string();
    assert!(msg.contains("stage `sneaky` reads lava.mass, which it does not declare"), "{msg}");
}

#[test]
fn a_write_of_a_column_declared_as_read_fails() {
    let v = undeclared("write");
    assert_eq!((v.target.as_str(), v.write, v.declared), ("lava.velocity", true, Some(volcano_core::Mode::Read)));
    assert!(v.to_string().contains("writes lava.velocity, which it declares only as read"), "{v}");
}

#[test]
fn a_swallowed_undeclared_lookup_still_fails_the_step() {
    assert_eq!(undeclared("swallowed").target, "lava.mass");
}

#[test]
fn an_undeclared_resource_fails() {
    assert_eq!(undeclared("resource").target, "resource:secret");
}

#[test]
fn a_stage_within_its_declarations_runs() {
    step_with("declared").expect("declared accesses run");
}

#[test]
fn the_store_is_unguarded_outside_stages() {
    volcano_stages::link();
    let text = pipeline("declared");
    let (mut p, _) = volcano_io::parse("access.toml", &text).and_then(|l| l.build(Some(1))).expect("builds");
    p.step().expect("step");
    // The driver, logs and tests read any column between steps.
    assert_eq!(p.store().phase(Phase::Lava).f32(attrs::MASS.name).expect("mass").len(), 64);
}

#[test]
fn frame_statistics_are_guarded_too() {
    volcano_stages::link();
    let build = |what: &str| {
        let text = pipeline(what);
        volcano_io::parse("access.toml", &text).and_then(|l| l.build(Some(1))).expect("builds").0
    };
    let mut p = build("stats");
    p.step().expect("its steps stay within the declarations");
    match p.stats() {
        Err(RunError::Undeclared { source, .. }) => {
            assert_eq!((source.stage.as_str(), source.target.as_str()), ("sneaky", "lava.mass"))
        }
        other => panic!("expected an undeclared-access error, got {other:?}"),
    }
    let mut p = build("declared");
    assert_eq!(p.stats().expect("stats").extra["sneaked"], 0.0);
}
