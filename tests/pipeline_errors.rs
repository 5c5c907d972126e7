//! Bad pipeline input: one test per case, each asserting the error variant and that the message names the file,
//! line, stage and key at fault.

use volcano_io::pipeline_file::{ErrorKind, PipelineFileError};
use volcano_run::PipelineInput;

use crate::common;

use common::{SMALL_BLOCK as BLOCK, SMALL_SCENE as SCENE, SMALL_STAGES as STAGES, line_of, pipeline_error as error};

fn valid() -> String {
    format!("{SCENE}{BLOCK}{STAGES}")
}

#[test]
fn the_valid_base_pipeline_builds() {
    let input = PipelineInput::Text { name: "test.toml".into(), text: valid() };
    let (p, _) = input.load().and_then(|l| l.build(Some(1))).expect("valid");
    assert_eq!(p.store().phase(volcano_core::Phase::Lava).len(), 64);
}

#[test]
fn toml_syntax_error_names_file_and_line() {
    let text = valid().replace("spacing_m = 0.1", "spacing_m = = 0.1");
    let e = error(&text);
    assert!(matches!(e.kind, ErrorKind::Syntax(_)), "{e}");
    assert_eq!(e.line, line_of(&text, "spacing_m"));
    assert!(e.to_string().starts_with(&format!("test.toml:{}:", e.line)), "{e}");
}

#[test]
fn unknown_stage_type_lists_known_types_and_suggests_the_nearest() {
    let text = valid().replace("type = \"symplectic_euler\"", "type = \"symplectic_eulr\"");
    let e = error(&text);
    match &e.kind {
        ErrorKind::UnknownType { what, found, known, suggestion } => {
            assert_eq!(*what, "stage");
            assert_eq!(found, "symplectic_eulr");
            assert!(known.contains(&"gravity".to_string()));
            assert_eq!(suggestion.as_deref(), Some("symplectic_euler"));
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(e.line, line_of(&text, "type = \"symplectic_eulr\""));
    assert!(e.to_string().contains("did you mean `symplectic_euler`"), "{e}");
}

#[test]
fn unknown_stage_parameter_names_stage_key_and_line() {
    let text = valid().replace("type = \"symplectic_euler\"", "type = \"symplectic_euler\"\nskip_solids = true");
    let e = error(&text);
    match &e.kind {
        ErrorKind::UnknownKey { key, suggestion, expected } => {
            assert_eq!(key, "skip_solids");
            assert_eq!(suggestion.as_deref(), Some("skip_solid"));
            assert!(expected.contains(&"phase".to_string()));
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(e.line, line_of(&text, "skip_solids"));
    assert!(e.section.as_deref().is_some_and(|s| s.contains("symplectic_euler")), "{e}");
}

#[test]
fn wrong_parameter_type_points_at_the_key() {
    let text = valid().replace("type = \"symplectic_euler\"", "type = \"symplectic_euler\"\nskip_solid = \"yes\"");
    let e = error(&text);
    assert!(matches!(e.kind, ErrorKind::InvalidValue { .. }), "{e}");
    assert_eq!(e.line, line_of(&text, "skip_solid ="));
}

#[test]
fn missing_scene_parameter_is_named() {
    let text = valid().replace("spacing_m = 0.1\n", "");
    let e = error(&text);
    assert!(matches!(e.kind, ErrorKind::MissingKey { ref key } if key == "spacing_m"), "{e}");
}

#[test]
fn missing_block_parameter_is_named_with_the_block() {
    let text = valid().replace("max_m = [0.6, 0.6, 0.6]\n", "");
    let e = error(&text);
    assert!(matches!(e.kind, ErrorKind::MissingKey { ref key } if key == "max_m"), "{e}");
    assert_eq!(e.line, line_of(&text, "[[block]]"));
    assert!(e.section.as_deref().is_some_and(|s| s.contains("fluid_box")));
}

#[test]
fn unknown_scene_key_suggests_the_nearest() {
    let text = valid().replace("spacing_m = 0.1", "spacing_m = 0.1\nspaceing = 0.2");
    let e = error(&text);
    assert!(matches!(e.kind, ErrorKind::UnknownKey { ref key, .. } if key == "spaceing"), "{e}");
    assert_eq!(e.line, line_of(&text, "spaceing"));
}

#[test]
fn unknown_material_lists_the_known_ones() {
    let text = valid().replace("spacing_m = 0.1", "spacing_m = 0.1\nmaterial = \"granite\"");
    let e = error(&text);
    assert!(matches!(e.kind, ErrorKind::InvalidValue { .. }), "{e}");
    assert_eq!(e.line, line_of(&text, "material ="));
    assert!(e.to_string().contains("`basalt`, `andesite`, `artistic`"), "{e}");
}

/// A state transition without its diffusivities and a scene without a material: the load names the stage and
/// the key, and says where the value may come from; naming a material makes the same file valid.
#[test]
fn a_value_neither_the_stage_nor_the_material_gives_is_named() {
    let stage = "[[stage]]\ntype = \"state_transition\"\nsolidify_k = 1000.0\nmelt_k = 1150.0\n";
    let block = BLOCK.replace("max_m = [0.6, 0.6, 0.6]", "max_m = [0.6, 0.6, 0.6]\ntemperature_k = 1400.0");
    let text = format!("{SCENE}{block}{STAGES}\n{stage}");
    let e = error(&text);
    assert!(matches!(e.kind, ErrorKind::OutOfRange { ref key, .. } if key == "liquid_conductivity_m2_s"), "{e}");
    // The stage's `[[stage]]` line, the one above its type.
    assert_eq!(e.line, line_of(&text, "type = \"state_transition\"") - 1);
    assert!(e.section.as_deref().is_some_and(|s| s.contains("state_transition")), "{e}");
    assert!(e.to_string().contains("material"), "{e}");
    let with_material = text.replace("spacing_m = 0.1", "spacing_m = 0.1\nmaterial = \"basalt\"");
    let input = PipelineInput::Text { name: "test.toml".into(), text: with_material };
    input.load().and_then(|l| l.build(Some(1))).expect("the material gives the diffusivities");
}

#[test]
fn a_cycle_names_every_stage_on_it() {
    let text = valid().replace("type = \"gravity\"", "type = \"gravity\"\nafter = [\"symplectic_euler\"]");
    let e = error(&text);
    match &e.kind {
        ErrorKind::Schedule(volcano_core::schedule::ScheduleError::Cycle { stages, ties }) => {
            assert_eq!(stages, &["gravity", "symplectic_euler", "gravity"]);
            assert!(ties.iter().any(|t| t == "lava.acceleration"), "{ties:?}");
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(e.line, line_of(&text, "[[stage]]"));
}

#[test]
fn reading_an_attribute_nothing_provides_names_reader_and_providers() {
    // Integrating smoke: nothing creates smoke acceleration... gravity could. Drop gravity so nothing writes it
    // and no block initialises smoke.
    let text = format!("{SCENE}{BLOCK}\n[[stage]]\ntype = \"symplectic_euler\"\nphase = \"smoke\"\n");
    let e = error(&text);
    match &e.kind {
        ErrorKind::Schedule(volcano_core::schedule::ScheduleError::MissingInput { stage, target, providers }) => {
            assert_eq!(stage, "symplectic_euler");
            assert_eq!(target, "smoke.acceleration");
            // The registered gravity example writes lava acceleration, not smoke: no false hint; smoke_dynamics
            // accumulates smoke acceleration and is named.
            assert_eq!(providers, &["smoke_dynamics".to_string()], "{providers:?}");
        }
        other => panic!("{other:?}"),
    }
    let text = format!("{SCENE}{BLOCK}\n[[stage]]\ntype = \"symplectic_euler\"\n");
    let e = error(&text);
    match &e.kind {
        ErrorKind::Schedule(volcano_core::schedule::ScheduleError::MissingInput { target, providers, .. }) => {
            assert_eq!(target, "lava.acceleration");
            assert!(
                providers.contains(&"gravity".to_string()) && providers.contains(&"wcsph".to_string()),
                "{providers:?}"
            );
        }
        other => panic!("{other:?}"),
    }
    assert!(e.to_string().contains("stage types that write it: dfsph, gravity, pcisph, viscosity, wcsph"), "{e}");
}

fn out_of_range(text: &str, key: &str) -> PipelineFileError {
    let e = error(text);
    assert!(matches!(e.kind, ErrorKind::OutOfRange { key: ref k, .. } if k == key), "expected {key}: {e}");
    e
}

#[test]
fn non_positive_dt_is_rejected() {
    let text = valid().replace("dt_s = 0.01", "dt_s = 0.0");
    let e = out_of_range(&text, "time_step.dt_s");
    assert_eq!(e.line, line_of(&text, "time_step"));
}

#[test]
fn non_positive_spacing_is_rejected() {
    let text = valid().replace("spacing_m = 0.1", "spacing_m = -0.1");
    let e = out_of_range(&text, "spacing_m");
    assert_eq!(e.line, line_of(&text, "spacing_m"));
}

#[test]
fn nan_is_rejected() {
    let text = valid().replace("spacing_m = 0.1", "spacing_m = nan");
    out_of_range(&text, "spacing_m");
}

#[test]
fn negative_end_time_is_rejected() {
    let text = valid().replace("end_time_s = 0.1", "end_time_s = -1.0");
    let e = out_of_range(&text, "end_time_s");
    assert_eq!(e.line, line_of(&text, "end_time_s"));
}

#[test]
fn an_empty_domain_is_rejected() {
    let text = valid().replace("domain_max_m = [1.0, 1.0, 1.0]", "domain_max_m = [1.0, 0.0, 1.0]");
    out_of_range(&text, "domain_max_m");
}

#[test]
fn particles_outside_the_domain_are_rejected() {
    let text = valid().replace("max_m = [0.6, 0.6, 0.6]", "max_m = [1.6, 0.6, 0.6]");
    let e = error(&text);
    assert!(matches!(e.kind, ErrorKind::OutsideDomain { .. }), "{e}");
    assert_eq!(e.line, line_of(&text, "[[block]]"));
}

#[test]
fn overlapping_fluid_blocks_are_rejected() {
    let second = BLOCK.replace("[0.2, 0.2, 0.2]", "[0.4, 0.4, 0.4]").replace("[0.6, 0.6, 0.6]", "[0.8, 0.8, 0.8]");
    let text = format!("{SCENE}{BLOCK}{second}{STAGES}");
    let e = error(&text);
    assert!(matches!(e.kind, ErrorKind::Overlap { .. }), "{e}");
    assert!(e.section.as_deref().is_some_and(|s| s.starts_with("block 1")), "{e}");
}

#[test]
fn fluid_inside_a_boundary_wall_is_an_overlap() {
    let wall =
        "\n[[block]]\ntype = \"boundary_plane\"\npoint_m = [0.5, 0.36, 0.5]\nnormal = [0.0, 1.0, 0.0]\nsize_m = 0.8\n";
    let text = format!("{SCENE}{BLOCK}{wall}{STAGES}");
    let e = error(&text);
    assert!(matches!(e.kind, ErrorKind::Overlap { .. }), "{e}");
}

#[test]
fn an_empty_block_is_out_of_range() {
    let text = valid().replace("max_m = [0.6, 0.6, 0.6]", "max_m = [0.6, 0.1, 0.6]");
    let e = out_of_range(&text, "max_m");
    assert_eq!(e.line, line_of(&text, "\nmax_m") + 1);
}

#[test]
fn unknown_block_type_suggests_the_nearest() {
    let text = valid().replace("type = \"fluid_box\"", "type = \"fluid_bx\"");
    let e = error(&text);
    assert!(
        matches!(e.kind, ErrorKind::UnknownType { what: "block", ref suggestion, .. } if suggestion.as_deref() == Some("fluid_box")),
        "{e}"
    );
}

#[test]
fn stage_parameter_out_of_range_names_stage_and_key() {
    let text = valid().replace("type = \"symplectic_euler\"", "type = \"symplectic_euler\"\nphase = \"boundary\"");
    let e = out_of_range(&text, "phase");
    assert_eq!(e.line, line_of(&text, "phase = \"boundary\""));
    assert!(e.to_string().contains("stage `symplectic_euler`"), "{e}");
}

#[test]
fn duplicate_stage_names_point_at_the_second() {
    let text = format!("{SCENE}{BLOCK}{STAGES}\n[[stage]]\ntype = \"gravity\"\n");
    let e = error(&text);
    assert!(matches!(e.kind, ErrorKind::Schedule(volcano_core::schedule::ScheduleError::DuplicateName { .. })), "{e}");
    assert_eq!(e.line, text.rfind("[[stage]]").map(|o| text[..o].matches('\n').count() + 1).expect("line"));
}

#[test]
fn a_missing_file_is_an_io_error_naming_it() {
    let e = PipelineInput::File("no/such/pipeline.toml".into()).load().expect_err("missing");
    assert!(matches!(e.kind, ErrorKind::Io(_)));
    assert!(e.to_string().starts_with("no/such/pipeline.toml"), "{e}");
}

/// A wrong value of an enumeration nested in a block (a heightfield's shape) is a bad value on its key's line,
/// with the path and the accepted names; not an unknown block type.
#[test]
fn unknown_nested_variant_in_a_block_names_its_key() {
    let ground = "\n[[block]]\ntype = \"boundary_heightfield\"\nmin_m = [0.0, 0.0]\nmax_m = [1.0, 1.0]\n\
                  height = { shape = \"chanel\", slope = -0.4, centre_z_m = 0.5, curvature_1_m = 1.0 }\n";
    let text = format!("{SCENE}{BLOCK}{ground}{STAGES}");
    let e = error(&text);
    assert!(matches!(e.kind, ErrorKind::InvalidValue { .. }), "{e}");
    assert_eq!(e.line, line_of(&text, "height = "));
    let msg = e.to_string();
    assert!(msg.contains("`chanel`") && msg.contains("`channel`") && msg.contains("(in height.shape)"), "{msg}");
    assert!(msg.contains("block 1 (type boundary_heightfield)"), "{msg}");
}

/// An unknown wall pressure of a pressure solver names the line, the stage, the key and the accepted choices.
#[test]
fn unknown_wall_pressure_names_stage_key_and_choices() {
    let text = valid().replace(
        "type = \"gravity\"",
        "type = \"gravity\"\n\n[[stage]]\ntype = \"pcisph\"\nwall_pressure = \"mirror\"",
    );
    let e = error(&text);
    assert!(matches!(e.kind, ErrorKind::InvalidValue { .. }), "{e}");
    assert_eq!(e.line, line_of(&text, "wall_pressure ="));
    let msg = e.to_string();
    assert!(msg.contains("pcisph") && msg.contains("`mirror`") && msg.contains("(in wall_pressure)"), "{msg}");
    assert!(msg.contains("`extrapolated`") && msg.contains("`mirrored`") && msg.contains("`one_sided`"), "{msg}");
}

/// The viscosity's pressure coupling: a negative cap and coupling an explicit viscosity are named with stage, key
/// and line; a coupled viscosity takes the pressure acceleration of whichever pressure solver the file has (WCSPH
/// too: the solver swaps by one line), and one without a pressure solver is refused naming the column and the
/// stage types that write it.
#[test]
fn a_bad_pressure_coupling_is_named() {
    let file = std::fs::read_to_string(common::repo().join("pipelines/viscous_spreading.toml")).expect("read");
    assert!(file.contains("pressure_coupling = true") && file.contains("type = \"pcisph\""));
    let text = file.replace("pressure_coupling = true", "pressure_coupling = true\npressure_coupling_max_m_s2 = -1.0");
    let e = out_of_range(&text, "pressure_coupling_max_m_s2");
    assert_eq!(e.line, line_of(&text, "pressure_coupling_max_m_s2"));
    assert!(e.to_string().contains("stage `viscosity`") && e.to_string().contains("-1"), "{e}");
    let text = file.replacen("method = \"implicit\"", "method = \"explicit\"", 1);
    assert!(text.contains("method = \"explicit\"\nviscosity_pa_s = 100.0\npressure_coupling = true"), "{text}");
    let e = out_of_range(&text, "pressure_coupling");
    assert!(e.to_string().contains("set method = \"implicit\" or \"auto\""), "{e}");
    for solver in ["wcsph", "dfsph"] {
        let text = file.replace("type = \"pcisph\"", &format!("type = \"{solver}\""));
        let input = volcano_run::PipelineInput::Text { name: "coupled.toml".into(), text };
        assert!(volcano_run::build(&input, Some(1)).is_ok(), "a coupled viscosity beside {solver}");
    }
    let text = file.replace("[[stage]]\ntype = \"pcisph\"\n", "");
    assert!(!text.contains("pcisph"));
    let e = error(&text);
    match &e.kind {
        ErrorKind::Schedule(volcano_core::schedule::ScheduleError::MissingInput { stage, target, providers }) => {
            assert_eq!((stage.as_str(), target.as_str()), ("viscosity", "lava.pressure_acceleration"));
            assert_eq!(providers, &["dfsph".to_string(), "pcisph".to_string(), "wcsph".to_string()]);
        }
        other => panic!("{other:?}"),
    }
}

/// The iterative solvers' correction time and PCISPH's over-relaxation, momentum and warm start share out of range
/// are named with stage, key, value and line.
#[test]
fn a_bad_correction_time_or_relaxation_is_named() {
    let file = std::fs::read_to_string(common::repo().join("pipelines/viscous_spreading.toml")).expect("read");
    let with = |solver: &str, line: &str| file.replace("type = \"pcisph\"", &format!("type = \"{solver}\"\n{line}"));
    for solver in ["pcisph", "dfsph"] {
        let text = with(solver, "correction_time_s = -0.002");
        let e = out_of_range(&text, "correction_time_s");
        assert_eq!(e.line, line_of(&text, "correction_time_s"));
        assert!(e.to_string().contains(&format!("stage `{solver}`")) && e.to_string().contains("-0.002"), "{e}");
    }
    for bad in ["2.0", "0.0", "nan"] {
        let text = with("pcisph", &format!("relaxation = {bad}"));
        let e = out_of_range(&text, "relaxation");
        assert_eq!(e.line, line_of(&text, "relaxation"));
        assert!(e.to_string().contains("stage `pcisph`") && e.to_string().contains("(0, 2)"), "{e}");
    }
    for bad in ["1.0", "-0.1", "nan"] {
        let text = with("pcisph", &format!("momentum = {bad}"));
        let e = out_of_range(&text, "momentum");
        assert_eq!(e.line, line_of(&text, "momentum"));
        assert!(e.to_string().contains("stage `pcisph`") && e.to_string().contains("[0, 1)"), "{e}");
    }
    for bad in ["1.5", "0.0", "-0.5", "nan"] {
        let text = with("pcisph", &format!("warm_start_share = {bad}"));
        let e = out_of_range(&text, "warm_start_share");
        assert_eq!(e.line, line_of(&text, "warm_start_share"));
        assert!(e.to_string().contains("stage `pcisph`") && e.to_string().contains("(0, 1]"), "{e}");
    }
}

/// A bad value inside an inline table that spans lines points at its own key's line, not at the table's
/// first: in the scene's `time_step` and in a block's `height`.
#[test]
fn a_bad_value_inside_an_inline_table_points_at_its_own_line() {
    let text = valid().replace(
        "time_step = { policy = \"fixed\", dt_s = 0.01 }",
        "time_step = { policy = \"cfl\",\n    cfl = \"fast\", min_dt_s = 1e-5, max_dt_s = 1e-3 }",
    );
    let e = error(&text);
    assert_eq!(e.line, line_of(&text, "cfl = \"fast\""), "{e}");
    assert!(e.to_string().contains("\"fast\""), "{e}");
    let text = format!(
        "{SCENE}\n[[block]]\ntype = \"boundary_heightfield\"\nmin_m = [0.0, 0.0]\nmax_m = [1.0, 1.0]\n\
         height = {{ shape = \"gaussian\", centre_m = [0.5, 0.5],\n    peak_m = \"tall\", sigma_m = 0.2 }}\n{STAGES}"
    );
    let e = error(&text);
    assert_eq!(e.line, line_of(&text, "peak_m = \"tall\""), "{e}");
}

/// faer's conjugate gradient is a build option (`--features faer`); a build without it refuses the choice at load,
/// naming the stage, the key and what to do, and takes the own solver by default.
#[test]
fn faer_cg_in_a_build_without_faer_names_the_feature() {
    let text = valid().replace(
        "type = \"gravity\"",
        "type = \"gravity\"\n\n[[stage]]\ntype = \"viscosity\"\nviscosity_pa_s = 10.0\nwalls = false\nlinear_solver = \"faer_cg\"",
    );
    if cfg!(feature = "faer") {
        let input = PipelineInput::Text { name: "test.toml".into(), text };
        let built = input.load().and_then(|l| l.build(Some(1)));
        assert!(built.err().is_none_or(|e| !e.to_string().contains("linear_solver")), "a build with faer takes it");
        return;
    }
    let e = out_of_range(&text, "linear_solver");
    assert_eq!(e.line, line_of(&text, "linear_solver = \"faer_cg\""));
    let message = e.to_string();
    assert!(message.contains("stage `viscosity`") && message.contains("--features faer"), "{message}");
}

#[test]
fn retries_under_a_fixed_step_are_refused_naming_the_policy() {
    for solver in ["pcisph", "dfsph"] {
        let text = format!("{SCENE}{BLOCK}{STAGES}\n[[stage]]\ntype = \"{solver}\"\ndivergence_dt_factor = 0.5\n");
        let e = out_of_range(&text, "divergence_dt_factor");
        assert_eq!(e.line, line_of(&text, "divergence_dt_factor"));
        let msg = e.to_string();
        assert!(msg.contains(&format!("stage `{solver}`")) && msg.contains("0.5") && msg.contains("\"cfl\""), "{msg}");
        let zero = out_of_range(&text.replace("= 0.5", "= 0.0"), "divergence_dt_factor");
        assert!(zero.to_string().contains("(0, 1]"), "{zero}");
    }
}

/// `time_step.subcycle`: a stage over both moving phases is refused at its own line, naming both phases and
/// what to do; a phase that does not move is refused at the key.
#[test]
fn subcycling_smoke_needs_stages_of_one_phase() {
    let cfl = "time_step = { policy = \"cfl\", cfl = 0.4, min_dt_s = 1e-5, max_dt_s = 1e-2, subcycle = \"smoke\" }";
    let scene = SCENE.replace("time_step = { policy = \"fixed\", dt_s = 0.01 }", cfl);
    let smoke = "\n[[block]]\ntype = \"fluid_box\"\nphase = \"smoke\"\nmin_m = [0.2, 0.7, 0.2]\nmax_m = [0.4, 0.9, 0.4]\n\
                 density_kg_m3 = 1.2\ntemperature_k = 600.0\n";
    let search = "\n[[stage]]\ntype = \"neighbor_search\"\npairs = [[\"lava\", \"lava\"], [\"smoke\", \"smoke\"]]\n";
    let text = format!("{scene}{BLOCK}{smoke}{search}{STAGES}");
    let e = error(&text);
    assert_eq!(e.line, line_of(&text, "type = \"neighbor_search\"") - 1, "{e}");
    let msg = e.to_string();
    assert!(msg.contains("test.toml") && msg.contains("stage `neighbor_search`"), "{msg}");
    assert!(msg.contains("smoke.position and lava.position") && msg.contains("split it"), "{msg}");
    // Split, it builds.
    let split = "\n[[stage]]\ntype = \"neighbor_search\"\npairs = [[\"lava\", \"lava\"]]\n\n[[stage]]\n\
                 type = \"neighbor_search\"\nname = \"smoke_neighbors\"\npairs = [[\"smoke\", \"smoke\"]]\n";
    let input = PipelineInput::Text { name: "test.toml".into(), text: format!("{scene}{BLOCK}{smoke}{split}{STAGES}") };
    input.load().and_then(|l| l.build(Some(1))).expect("one search per phase builds");
    let text = valid()
        .replace("time_step = { policy = \"fixed\", dt_s = 0.01 }", &cfl.replace("\"smoke\" }", "\"boundary\" }"));
    let e = error(&text);
    assert!(matches!(&e.kind, ErrorKind::OutOfRange { key, .. } if key == "time_step.subcycle"), "{e}");
    assert!(e.to_string().contains("the boundary does not move"), "{e}");
}
