//! Helpers shared by the integration tests, and two test-only stages that fail on purpose. They register like
//! any stage, without a change to the core (which is the point of the registry).
#![allow(dead_code)]

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use serde::{Deserialize, Serialize};
use volcano::{PipelineInput, RunFailure, RunOptions, RunOutcome};
use volcano_core::stage::{Access, StageInfo};
use volcano_core::{Phase, Stage, StageError, StageReport, StepContext, attrs};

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
    StageInfo { type_name: "test_poison", summary: "test only: NaN into a velocity", params: &[], example: "at_step = 1\nrow = 0" }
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
    StageInfo { type_name: "test_fail", summary: "test only: fails at a step", params: &[], example: "at_step = 1" }
}

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A fresh, empty temporary folder for one test.
pub fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("volcano-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

pub fn run_text(name: &str, text: &str, out: &std::path::Path) -> Result<RunOutcome, RunFailure> {
    let input = PipelineInput::Text { name: name.into(), text: text.into() };
    let opts = RunOptions { out_dir: out.into(), threads: Some(2), force: true, ..Default::default() };
    volcano::run(&input, &opts, &AtomicBool::new(false))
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
    StageInfo { type_name: "test_panic", summary: "test only: panics at a step", params: &[], example: "at_step = 1" }
}
