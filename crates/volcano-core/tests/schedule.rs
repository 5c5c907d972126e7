//! The stage graph: edges from declared accesses, and one test per build error, asserting the variant.

use std::collections::BTreeSet;

use volcano_core::attr::attrs;
use volcano_core::scene::Ambiguity;
use volcano_core::schedule::{EdgeReason, ScheduleError, StageNode, build};
use volcano_core::{Access, Phase};

fn node(name: &str, accesses: Vec<Access>) -> StageNode {
    StageNode { name: name.into(), type_name: name.into(), accesses, after: vec![] }
}

fn init() -> BTreeSet<(Phase, String)> {
    ["position", "velocity", "mass"].iter().map(|a| (Phase::Lava, a.to_string())).collect()
}

fn none(_: &volcano_core::stage::Target) -> Vec<String> {
    vec!["some_provider".into()]
}

const L: Phase = Phase::Lava;

#[test]
fn accumulators_need_no_order_and_readers_follow_all_of_them() {
    let nodes = vec![
        node("gravity", vec![Access::accumulate(L, attrs::ACCELERATION)]),
        node("viscosity", vec![Access::read(L, attrs::VELOCITY), Access::accumulate(L, attrs::ACCELERATION)]),
        node(
            "integrate",
            vec![
                Access::read(L, attrs::ACCELERATION),
                Access::write(L, attrs::VELOCITY),
                Access::write(L, attrs::POSITION),
            ],
        ),
    ];
    let s = build(&nodes, &init(), Ambiguity::Error, &none).expect("schedule");
    assert_eq!(s.order, vec![0, 1, 2]);
    let pairs: Vec<(usize, usize)> = s.edges.iter().map(|(a, b, _)| (*a, *b)).collect();
    assert!(!pairs.contains(&(0, 1)) && !pairs.contains(&(1, 0)), "accumulators are unordered: {pairs:?}");
    assert!(pairs.contains(&(0, 2)) && pairs.contains(&(1, 2)));
    // viscosity reads velocity that integrate overwrites: write-after-read.
    let war = s.edges.iter().find(|(a, b, _)| (*a, *b) == (1, 2)).expect("edge");
    assert!(war.2.contains(&EdgeReason::WriteAfterRead("lava.velocity".into())));
    assert_eq!(s.waves, vec![0, 0, 1]);
    assert_eq!(s.accumulated.len(), 1);
}

#[test]
fn explicit_after_reorders_independent_stages() {
    let mut b = node("b", vec![Access::read(L, attrs::MASS)]);
    let a = node("a", vec![Access::read(L, attrs::POSITION)]);
    b.after = vec![];
    let mut a2 = a.clone();
    a2.after = vec!["b".into()];
    let s = build(&[a2, b], &init(), Ambiguity::Error, &none).expect("schedule");
    assert_eq!(s.order, vec![1, 0]);
}

#[test]
fn cycle_names_every_stage_and_the_attributes() {
    let mut a = node("heat", vec![Access::write(L, attrs::TEMPERATURE)]);
    let b = node("viscosity_law", vec![Access::read(L, attrs::TEMPERATURE), Access::write(L, attrs::VISCOSITY)]);
    a.after = vec!["viscosity_law".into()];
    let e = build(&[a, b], &init(), Ambiguity::Error, &none).expect_err("cycle");
    match &e {
        ScheduleError::Cycle { stages, ties } => {
            assert_eq!(stages, &["heat", "viscosity_law", "heat"]);
            assert!(ties.contains(&"lava.temperature".to_string()), "{ties:?}");
        }
        other => panic!("expected a cycle, got {other:?}"),
    }
    assert!(e.to_string().starts_with("cycle: heat -> viscosity_law -> heat (via "), "{e}");
}

#[test]
fn two_unordered_writers_are_an_ambiguity_at_error_level_and_a_warning_otherwise() {
    let nodes =
        vec![node("a", vec![Access::write(L, attrs::DENSITY)]), node("b", vec![Access::write(L, attrs::DENSITY)])];
    let e = build(&nodes, &init(), Ambiguity::Error, &none).expect_err("ambiguity");
    assert!(matches!(e, ScheduleError::Ambiguity { ref first, ref second, .. } if first == "a" && second == "b"));
    let s = build(&nodes, &init(), Ambiguity::Warn, &none).expect("warn only");
    assert_eq!(s.warnings.len(), 1);
    assert_eq!(s.order, vec![0, 1]);
    assert!(build(&nodes, &init(), Ambiguity::Ignore, &none).expect("ignore").warnings.is_empty());
}

#[test]
fn writers_ordered_through_a_reader_are_not_ambiguous() {
    let nodes = vec![
        node("density", vec![Access::write(L, attrs::DENSITY)]),
        node("pressure", vec![Access::read(L, attrs::DENSITY), Access::write(L, attrs::PRESSURE)]),
        node("correct", vec![Access::read(L, attrs::PRESSURE), Access::write(L, attrs::DENSITY)]),
    ];
    let s = build(&nodes, &init(), Ambiguity::Error, &none).expect("no ambiguity");
    assert_eq!(s.order, vec![0, 1, 2]);
}

#[test]
fn unknown_after_is_an_error() {
    let mut a = node("a", vec![]);
    a.after = vec!["nope".into()];
    assert!(matches!(
        build(&[a], &init(), Ambiguity::Error, &none),
        Err(ScheduleError::UnknownAfter { ref missing, .. }) if missing == "nope"
    ));
}

#[test]
fn duplicate_names_are_an_error() {
    let nodes = vec![node("a", vec![]), node("a", vec![])];
    assert!(matches!(build(&nodes, &init(), Ambiguity::Error, &none), Err(ScheduleError::DuplicateName { .. })));
}

#[test]
fn reading_what_nothing_provides_names_reader_attribute_and_providers() {
    let nodes = vec![node("viscosity_law", vec![Access::read(L, attrs::TEMPERATURE)])];
    let e = build(&nodes, &init(), Ambiguity::Error, &none).expect_err("missing");
    match &e {
        ScheduleError::MissingInput { stage, target, providers } => {
            assert_eq!(stage, "viscosity_law");
            assert_eq!(target, "lava.temperature");
            assert_eq!(providers, &["some_provider"]);
        }
        other => panic!("{other:?}"),
    }
    // Initialised by a block: fine.
    let mut i = init();
    i.insert((L, "temperature".into()));
    assert!(build(&nodes, &i, Ambiguity::Error, &none).is_ok());
}
