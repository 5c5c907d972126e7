//! Every shipped pipeline file runs to its end time, so that no shipped scene can rot (issue 16: the slope of
//! Fig. 6 once blew up at 3.43 s of its 4 s while the tests ran it to 1.5 s). A file runs here at its own
//! resolution, or coarser (`--set` keys) where it is too big for the suite, or in the test named for it that
//! already runs it to its end and checks its physics there.

use crate::common;

use common::*;

/// How a file is run to its end.
enum Plan {
    /// As shipped, with these `--set` settings (coarser spacing, smaller frames) where the file is too big.
    Here(&'static [&'static str]),
    /// In this test (file, function), to the file's end time.
    Elsewhere(&'static str, &'static str),
}

/// Every file of `pipelines/`; the comments give wall times measured here (2-core VM, optimised, 2 threads).
const PLANS: &[(&str, Plan)] = &[
    ("ballistic.toml", Plan::Here(&[])),
    ("casa_basic.toml", Plan::Elsewhere("lava_scenes.rs", "casa_friction_slows_the_lava")),
    ("casa_friction.toml", Plan::Elsewhere("lava_scenes.rs", "casa_friction_slows_the_lava")),
    // 40 s at its 0.01 m, 9.9 s at 0.02 m.
    ("dam_break.toml", Plan::Here(&["scene.spacing_m=0.04"])),
    ("dam_break_martin_moyce.toml", Plan::Elsewhere("sph.rs", "the_dam_break_follows_martin_and_moyce")),
    // 28 s at its 0.05 m (6859 particles, 6000 fixed steps).
    ("dam_break_peer.toml", Plan::Here(&["scene.spacing_m=0.1"])),
    // Minutes at 0.025 m with 1280 x 720 frames; 13.5 s at 0.05 m.
    ("eruption.toml", Plan::Here(&["scene.spacing_m=0.06", "render.width_px=320", "render.height_px=180"])),
    // About a minute at 0.025 m with 1280 x 720 frames.
    ("eruption_basalt.toml", Plan::Here(&["scene.spacing_m=0.06", "render.width_px=320", "render.height_px=180"])),
    // A day at the paper's counts; 10.2 s at 0.05 m.
    ("eruption_paper.toml", Plan::Here(&["scene.spacing_m=0.06", "render.width_px=320", "render.height_px=180"])),
    (
        "eruption_small.toml",
        Plan::Elsewhere("eruption.rs", "the_lava_crusts_low_on_the_flank_and_the_second_eruption_remelts_some"),
    ),
    ("fountain.toml", Plan::Here(&[])),
    ("hydrostatic.toml", Plan::Elsewhere("sph.rs", "hydrostatic_tank_settles_to_rho_g_h")),
    ("lava_block_scale.toml", Plan::Here(&[])),
    // 6.4 s at its 0.02 m.
    ("lava_solver_cfl.toml", Plan::Here(&["scene.spacing_m=0.03"])),
    ("peer_incompressible.toml", Plan::Here(&[])),
    ("slope_constant.toml", Plan::Elsewhere("lava_scenes.rs", "slope_dynamic_viscosity_front_is_slower")),
    ("slope_dynamic.toml", Plan::Elsewhere("lava_scenes.rs", "slope_dynamic_viscosity_front_is_slower")),
    ("smoke_plume.toml", Plan::Elsewhere("lava_scenes.rs", "smoke_plume_rises_and_expires")),
    // 33 s at its 0.01 m, 8.2 s at 0.02 m.
    ("solver_comparison.toml", Plan::Here(&["scene.spacing_m=0.04"])),
    ("stefan.toml", Plan::Elsewhere("solidification.rs", "a_front_with_latent_heat_follows_the_stefan_solution")),
    // 21 s at its 0.01 m to 5 s; 790 particles for 1 s here.
    ("viscous_spreading.toml", Plan::Here(&["scene.spacing_m=0.02", "scene.end_time_s=1.0"])),
];

#[test]
fn every_shipped_pipeline_runs_to_its_end() {
    let dir = repo().join("pipelines");
    let mut files: Vec<String> = std::fs::read_dir(&dir)
        .expect("pipelines/")
        .flatten()
        .filter_map(|e| e.file_name().to_str().map(str::to_string))
        .filter(|n| n.ends_with(".toml"))
        .collect();
    files.sort();
    let planned: Vec<&str> = PLANS.iter().map(|(f, _)| *f).collect();
    assert_eq!(files, planned, "every file in pipelines/ has a plan here, and every plan a file");
    for (file, plan) in PLANS {
        let sets = match plan {
            Plan::Elsewhere(test, function) => {
                let body = std::fs::read_to_string(repo().join("tests").join(test)).expect("test file");
                assert!(
                    body.contains(&format!("fn {function}()")) && body.contains(file),
                    "{file}: {test} has no test {function} naming it"
                );
                continue;
            }
            Plan::Here(sets) => sets,
        };
        let out = temp_dir(&format!("end-{file}"));
        let o = run_pipeline_file(file, sets, &out).unwrap_or_else(|e| panic!("{file} {sets:?}: {e}"));
        let end = o.pipeline.scene().end_time_s;
        eprintln!("{file} {sets:?}: {} steps to {:.4} s in {:.2} s wall", o.steps, o.time_s, o.wall_s);
        assert!((o.time_s - end).abs() < 1e-9 * end.max(1.0), "{file}: stopped at {} s of {end} s", o.time_s);
    }
}
