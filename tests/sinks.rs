//! The run loop's sink contract (`volcano_core::run`): every sink sees the start, each step, each output frame
//! and every event in order, and is closed however the run ends; a failing sink ends the run with its error and
//! the other sinks are still told and closed.

use crate::common;

use common::{SMALL_BLOCK, SMALL_SCENE, SMALL_STAGES};

use volcano_core::run::{Event, Frame, FrameCause, LoopOptions, RunStop, Sink, SinkError};
use volcano_core::{Pipeline, StepRecord};
use volcano_run::PipelineInput;

/// The small scene of the pipeline-error tests: frames every 0.05 s to 0.1 s, steps of 0.01 s.
fn small() -> String {
    format!("{SMALL_SCENE}{SMALL_BLOCK}{SMALL_STAGES}")
}

/// Records what it is told, as short strings.
#[derive(Default)]
struct Recorder {
    calls: Vec<String>,
    /// Fail in the frame with this index.
    fail_at_frame: Option<u64>,
}

#[derive(Debug, thiserror::Error)]
#[error("the recorder's disk is full")]
struct Full;

impl Sink for Recorder {
    fn on_start(&mut self, p: &Pipeline) -> Result<(), SinkError> {
        self.calls.push(format!("start {}", p.step_index()));
        Ok(())
    }
    fn on_step(&mut self, _p: &Pipeline, rec: &StepRecord) -> Result<(), SinkError> {
        self.calls.push(format!("step {}", rec.step));
        Ok(())
    }
    fn on_frame(&mut self, _p: &Pipeline, frame: &mut Frame, _events: &mut Vec<Event>) -> Result<(), SinkError> {
        self.calls.push(format!("frame {} {:?} t={:.3}", frame.index, frame.cause, frame.row.time_s));
        if self.fail_at_frame == Some(frame.index) {
            return Err(SinkError::new(Full));
        }
        Ok(())
    }
    fn on_event(&mut self, e: &Event) -> Result<(), SinkError> {
        self.calls.push(format!("event {}", e.kind.name()));
        Ok(())
    }
    fn on_end(&mut self, _p: &Pipeline, _events: &mut Vec<Event>) -> Result<(), SinkError> {
        self.calls.push("end".into());
        Ok(())
    }
    fn close(&mut self) -> Result<(), SinkError> {
        self.calls.push("close".into());
        Ok(())
    }
}

fn pipeline(text: &str) -> Pipeline {
    volcano_run::build(&PipelineInput::Text { name: "sinks.toml".into(), text: text.into() }, Some(1))
        .expect("builds")
        .0
}

#[test]
fn a_run_tells_every_sink_in_order_and_closes_it() {
    let mut p = pipeline(&small());
    let (mut a, mut b) = (Recorder::default(), Recorder::default());
    let s = volcano_core::run::run(
        &mut p,
        &LoopOptions::default(),
        None,
        &volcano_core::run::Interrupt::new(),
        &mut [&mut a, &mut b],
    )
    .expect("runs");
    assert_eq!(s.frames, 3);
    assert_eq!(s.state_hash, p.state_hash());
    let c = &a.calls;
    assert_eq!(c[..3], ["start 0", "event started", "frame 0 Start t=0.000"], "{c:?}");
    assert_eq!(c[c.len() - 3..], ["end", "event finished", "close"], "{c:?}");
    // Between the frames, the steps in order, landing on every frame time.
    let middle = &c[3..c.len() - 3];
    let steps: Vec<&String> = middle.iter().filter(|x| x.starts_with("step")).collect();
    assert_eq!(steps.len() as u64, s.steps);
    assert!(steps.iter().enumerate().all(|(k, x)| **x == format!("step {}", k + 1)), "{c:?}");
    let frames: Vec<&String> = middle.iter().filter(|x| x.starts_with("frame")).collect();
    let want: Vec<String> = (1..3).map(|k| format!("frame {k} Output t={:.3}", 0.05 * k as f64)).collect();
    assert_eq!(frames, want.iter().collect::<Vec<_>>(), "{c:?}");
    assert!(!middle[0].starts_with("frame") && middle.last().is_some_and(|x| x.starts_with("frame")), "{c:?}");
    assert_eq!(a.calls, b.calls, "every sink is told the same");
}

#[test]
fn a_failing_sink_stops_the_run_and_every_sink_is_still_told_and_closed() {
    let mut p = pipeline(&small());
    let mut failing = Recorder { fail_at_frame: Some(2), ..Default::default() };
    let mut other = Recorder::default();
    let e = volcano_core::run::run(
        &mut p,
        &LoopOptions::default(),
        None,
        &volcano_core::run::Interrupt::new(),
        &mut [&mut failing, &mut other],
    )
    .expect_err("the sink fails");
    assert!(matches!(&e, RunStop::Sink(s) if s.to_string() == "the recorder's disk is full"), "{e}");
    for r in [&failing, &other] {
        let tail: Vec<&str> = r.calls.iter().rev().take(2).map(String::as_str).collect();
        assert_eq!(tail, ["close", "event error"], "{:?}", r.calls);
        assert!(!r.calls.iter().any(|c| c == "end"), "{:?}", r.calls);
    }
}

#[test]
fn a_failing_stage_is_an_error_event_and_the_sinks_are_closed() {
    let text = format!("{}\n[[stage]]\ntype = \"test_fail\"\nat_step = 3\n", small());
    let mut p = pipeline(&text);
    let mut r = Recorder::default();
    let e = volcano_core::run::run(
        &mut p,
        &LoopOptions::default(),
        None,
        &volcano_core::run::Interrupt::new(),
        &mut [&mut r],
    )
    .expect_err("the stage fails");
    assert!(matches!(e, RunStop::Run { step: 3, .. }), "{e}");
    assert!(e.to_string().contains("deliberate failure"), "{e}");
    assert_eq!(r.calls.iter().rev().take(2).map(String::as_str).collect::<Vec<_>>(), ["close", "event error"]);
    assert_eq!(r.calls.iter().filter(|c| c.starts_with("step")).count(), 3);
}

#[test]
fn an_interrupt_writes_the_last_state_as_a_frame() {
    let mut p = pipeline(&small());
    let mut r = Recorder::default();
    let e = volcano_core::run::run(
        &mut p,
        &LoopOptions::default(),
        None,
        &volcano_core::run::Interrupt::requested("a test"),
        &mut [&mut r],
    )
    .expect_err("interrupted");
    assert!(matches!(e, RunStop::Interrupted { step: 0, .. }), "{e}");
    assert!(r.calls.iter().any(|c| c.contains(&format!("{:?}", FrameCause::Interrupt))), "{:?}", r.calls);
    assert_eq!(r.calls.iter().rev().take(2).map(String::as_str).collect::<Vec<_>>(), ["close", "event interrupted"]);
    assert!(r.calls.iter().all(|c| c != "event finished"));
}
