//! Gravity: adds the scene's gravity to the acceleration of one phase (the body force of eq 2).
//!
//! Accesses: accumulates `<phase>.acceleration`.

use serde::{Deserialize, Serialize};
use volcano_core::stage::{Access, StageInfo, Table2Column};
use volcano_core::{Phase, Stage, StageError, StageReport, StepContext, attrs};

/// `type = "gravity"`.
#[volcano_core::stage_params]
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gravity {
    /// Phase that falls (lava or smoke).
    #[param(unit = "", default = Phase::Lava)]
    pub phase: Phase,
}

#[typetag::serde(name = "gravity")]
impl Stage for Gravity {
    fn accesses(&self) -> Vec<Access> {
        vec![Access::accumulate(self.phase, attrs::ACCELERATION)]
    }

    fn validate(&self, _scene: &volcano_core::SceneConfig) -> Vec<volcano_core::ParamProblem> {
        if self.phase == Phase::Boundary {
            return vec![volcano_core::ParamProblem {
                key: "phase",
                value: "\"boundary\"".into(),
                message: "boundary particles are static; gravity acts on lava or smoke".into(),
            }];
        }
        Vec::new()
    }

    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        use rayon::prelude::*;
        let g = ctx.scene.gravity();
        let a = ctx.store.phase_mut(self.phase).vec3_mut(attrs::ACCELERATION.name)?;
        a.par_iter_mut().for_each(|a| *a += g);
        Ok(StageReport::default())
    }
}

volcano_core::inventory::submit! {
    StageInfo {
        type_name: "gravity",
        table2: Table2Column::None,
        summary: "adds the scene gravity to a phase's acceleration (body force of eq 2)",
        params: Gravity::PARAMS,
        example: "phase = \"lava\"",
    }
}
