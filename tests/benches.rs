//! The per-stage benches cover every stage type and their scenes run: each scene of `benches/stages.toml` builds,
//! takes a step, and runs every one of its stages once the way the bench measures it. So a new stage type without
//! a bench fails here, and a bench scene cannot rot unnoticed.

#[path = "../benches/common/mod.rs"]
mod common;

use std::collections::BTreeSet;

#[test]
fn the_stage_benches_cover_every_stage_type_and_run() {
    let mut covered = BTreeSet::new();
    for scene in common::stage_scenes() {
        let mut p = scene.pipeline();
        p.step().expect("first step");
        let names: Vec<String> = p.stage_names().iter().map(|s| s.to_string()).collect();
        for name in &names {
            p.run_stage(name).unwrap_or_else(|e| panic!("{}: {e}", scene.label()));
        }
        covered.extend(p.stages().map(|e| e.type_name()));
    }
    let registered: BTreeSet<&str> = volcano_run::stage_type_names().into_iter().collect();
    let missing: Vec<&&str> = registered.difference(&covered).collect();
    assert!(missing.is_empty(), "stage types without a bench scene in benches/stages.toml: {missing:?}");
    assert!(registered.len() >= 20, "{registered:?}");
}
