//! Volcano's physical processes, one [`volcano_core::Stage`] per file in a folder of its physics, each registered by
//! its snake_case name.
//!
//! Stages know the core, never I/O. Link this crate by calling [`link`] (or naming it in code): a crate the
//! binary never names is dropped by the linker and its stages silently vanish from the registry.

/// The pressure solvers and what they share: `wcsph`, `pcisph`, `dfsph`, their common helpers
/// ([`sph::solver`]) and the wall pressure of the incompressible ones. A new solver goes here.
pub mod sph {
    pub mod dfsph;
    pub mod pcisph;
    pub mod solver;
    pub mod wall_pressure;
    pub mod wcsph;
}

/// Lava multiphysics: heat conduction, the viscosity law and the viscous force, the state transition, collision
/// and ground friction.
pub mod lava {
    pub mod collision;
    pub mod friction;
    pub mod heat;
    pub mod state_transition;
    pub mod viscosity;
    pub mod viscosity_law;
}

/// Smoke: emission from hot lava and the smoke dynamics.
pub mod smoke {
    pub mod smoke_dynamics;
    pub mod smoke_emitter;
}

/// Per-frame output stages: marching cubes, the surface extraction and the renderer.
pub mod surface {
    pub mod marching_cubes;
    pub mod render;
    pub mod surface_extraction;
}

/// What every particle scene uses: neighbour search, boundary volumes, gravity, time integration, emission,
/// lifetime and the front position.
pub mod particles {
    pub mod boundary_volume;
    pub mod emitter;
    pub mod front_position;
    pub mod gravity;
    pub mod lifetime;
    pub mod neighbor_search;
    pub mod probe;
    pub mod symplectic_euler;
}

/// Forces this crate (and so every stage registration in it) to be linked. Call it once from the binary.
#[inline(never)]
pub fn link() -> usize {
    volcano_core::stage::stage_infos().len()
}

/// What the stages' unit tests share.
#[cfg(test)]
pub(crate) mod test_support {
    /// A 1 m cube at 0.1 m spacing, fixed 0.01 s steps to 1 s, with `extra` lines of `[scene]` keys.
    pub fn unit_scene(extra: &str) -> volcano_core::SceneConfig {
        toml::from_str(&format!(
            "domain_min_m = [0.0, 0.0, 0.0]\ndomain_max_m = [1.0, 1.0, 1.0]\nspacing_m = 0.1\nend_time_s = 1.0\n\
             output_every_s = 1.0\ntime_step = {{ policy = \"fixed\", dt_s = 0.01 }}\n{extra}"
        ))
        .expect("scene")
    }
}

#[cfg(test)]
mod tests {
    /// The parameters a StageInfo documents are exactly the keys the stage accepts: serde's unknown-field
    /// message lists the accepted keys, which must equal the documented ones.
    #[test]
    fn documented_parameters_are_the_accepted_keys() {
        for info in volcano_core::stage::stage_infos() {
            let text = format!("type = \"{}\"\n{}\n__probe__ = 1", info.type_name, info.example);
            let err = toml::from_str::<Box<dyn volcano_core::Stage>>(&text).expect_err("probe key must be rejected");
            let msg = err.message().to_string();
            assert!(msg.starts_with("unknown field `__probe__`"), "{}: {msg}", info.type_name);
            let mut accepted: Vec<&str> = msg.split('`').skip(3).step_by(2).collect();
            let mut documented: Vec<&str> = info.params.iter().map(|p| p.name).collect();
            accepted.sort_unstable();
            documented.sort_unstable();
            assert_eq!(accepted, documented, "{}", info.type_name);
        }
    }

    /// Every documented default is valid TOML that the stage accepts for its key: the text `volcano stages`
    /// prints can be pasted into a pipeline file.
    #[test]
    fn documented_defaults_are_accepted_values() {
        for info in volcano_core::stage::stage_infos() {
            for p in info.params {
                let Some(text) = p.default.text() else { continue };
                if text == "unset" {
                    continue;
                }
                let example: String = info
                    .example
                    .lines()
                    .filter(|l| l.split('=').next().map(str::trim) != Some(p.name))
                    .map(|l| format!("{l}\n"))
                    .collect();
                let toml = format!("type = \"{}\"\n{example}{} = {text}", info.type_name, p.name);
                if let Err(e) = toml::from_str::<Box<dyn volcano_core::Stage>>(&toml) {
                    panic!("{}.{}: default {text} is not accepted: {e}", info.type_name, p.name);
                }
            }
        }
    }

    /// Every `#[typetag::serde(name = "...")]` in this crate's sources has a StageInfo, every StageInfo's
    /// example deserializes into its own type, and the registry has no other type.
    #[test]
    fn every_stage_in_the_sources_is_registered() {
        let mut files = Vec::new();
        let mut dirs = vec![std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src")];
        while let Some(dir) = dirs.pop() {
            for entry in std::fs::read_dir(dir).expect("src dir") {
                let path = entry.expect("entry").path();
                if path.is_dir() {
                    dirs.push(path);
                } else {
                    files.push(path);
                }
            }
        }
        let mut names = Vec::new();
        for file in files {
            let text = std::fs::read_to_string(file).expect("read");
            for line in text.lines() {
                if let Some(rest) = line.trim().strip_prefix("#[typetag::serde(name = \"") {
                    names.push(rest.split('"').next().expect("name").to_string());
                }
            }
        }
        assert!(names.len() >= 2, "found stage names {names:?}");
        for n in &names {
            let info = volcano_core::stage::stage_info(n).unwrap_or_else(|| panic!("no StageInfo for `{n}`"));
            let stage = volcano_core::pipeline::example_stage(info)
                .unwrap_or_else(|| panic!("example of `{n}` does not deserialize"));
            assert_eq!(stage.typetag_name(), *n);
        }
        // And the registry holds nothing else: the sources' names are the registered ones.
        names.sort();
        let registered: Vec<&str> = volcano_core::stage::stage_infos().iter().map(|i| i.type_name).collect();
        assert_eq!(names, registered);
    }
}
