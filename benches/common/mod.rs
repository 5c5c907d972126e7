//! What the benches share, and with the tests (`tests/benches.rs` includes this file): pipelines built by the same
//! builder as every run and test (`volcano_run::build`, the pipeline-file parser with located errors), and the
//! scenes of the per-stage benches (`benches/stages.toml`).
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use volcano_core::Pipeline;
use volcano_run::PipelineInput;

/// The repository root.
pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).to_path_buf()
}

/// A pipeline from pipeline-file text (named `name` in messages), on the scene's threads.
pub fn pipeline_named(name: &str, text: &str) -> Pipeline {
    let input = PipelineInput::Text { name: name.into(), text: text.into() };
    match volcano_run::build(&input, None) {
        Ok((p, _)) => p,
        Err(e) => panic!("{e}"),
    }
}

/// A pipeline from pipeline-file text.
pub fn pipeline_with(text: &str) -> Pipeline {
    pipeline_named("<bench>", text)
}

/// One scene of the per-stage benches: a pipeline file, optional sweep settings (`solver = "dfsph"`), and the
/// simulated time to step to before its stages are measured one by one.
#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageScene {
    pub file: String,
    #[serde(default)]
    pub set: toml::Table,
    pub warm_up_s: f64,
}

impl StageScene {
    /// A label: the file stem and the settings.
    pub fn label(&self) -> String {
        let stem = Path::new(&self.file).file_stem().map_or(String::new(), |s| s.to_string_lossy().into_owned());
        let sets: Vec<String> =
            self.set.iter().map(|(k, v)| format!("{k}={}", v.to_string().trim_matches('"'))).collect();
        if sets.is_empty() { stem } else { format!("{stem}[{}]", sets.join(",")) }
    }

    /// The scene's pipeline, built.
    pub fn pipeline(&self) -> Pipeline {
        let text = std::fs::read_to_string(repo().join(&self.file)).unwrap_or_else(|e| panic!("{}: {e}", self.file));
        let settings: Vec<(String, toml::Value)> = self.set.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        let text = if settings.is_empty() {
            text
        } else {
            volcano_io::sweep::combination(&text, &settings).unwrap_or_else(|e| panic!("{}: {e}", self.file)).text
        };
        pipeline_named(&self.file, &text)
    }
}

/// The scenes of `benches/stages.toml`.
pub fn stage_scenes() -> Vec<StageScene> {
    #[derive(serde::Deserialize)]
    struct Doc {
        scene: Vec<StageScene>,
    }
    let path = repo().join("benches/stages.toml");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    toml::from_str::<Doc>(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display())).scene
}

/// Steps `p` until the simulated time reaches `t_s` (the first step builds the neighbour lists and volumes).
pub fn warm_up(p: &mut Pipeline, t_s: f64) {
    p.step().expect("first step");
    while p.time_s() < t_s && !p.finished() {
        p.step().expect("warm-up step");
    }
}
