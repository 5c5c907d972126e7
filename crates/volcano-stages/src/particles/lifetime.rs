//! Lifetime: ages the particles of a phase by dt and deletes those older than the maximum lifetime (the smoke
//! lifetime of the paper's Table 1 and section 4.3). Deletion is queued and applied at the step boundary.
//!
//! Accesses: writes `<phase>.lifetime` (allocated with 0 for particles that had none).

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use volcano_core::stage::{Access, StageInfo, Table2Column};
use volcano_core::{ParamProblem, Phase, SceneConfig, Stage, StageError, StageReport, StepContext, attrs};

/// `type = "lifetime"`.
#[volcano_core::stage_params]
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Lifetime {
    /// lava or smoke
    #[param(unit = "", default = Phase::Smoke)]
    pub phase: Phase,
    /// Particles older than this are deleted, s.
    #[param(unit = "s")]
    pub max_lifetime_s: f32,
}

#[typetag::serde(name = "lifetime")]
impl Stage for Lifetime {
    fn accesses(&self) -> Vec<Access> {
        vec![Access::write(self.phase, attrs::LIFETIME)]
    }

    fn validate(&self, _scene: &SceneConfig) -> Vec<ParamProblem> {
        let mut p = Vec::new();
        if !(self.max_lifetime_s.is_finite() && self.max_lifetime_s > 0.0) {
            p.push(ParamProblem {
                key: "max_lifetime_s",
                value: self.max_lifetime_s.to_string(),
                message: "must be a finite time > 0".into(),
            });
        }
        if self.phase == Phase::Boundary {
            p.push(ParamProblem {
                key: "phase",
                value: "\"boundary\"".into(),
                message: "boundary particles never expire".into(),
            });
        }
        p
    }

    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        let dt = ctx.dt_s;
        let max = self.max_lifetime_s;
        let life = ctx.store.phase_mut(self.phase).f32_mut(attrs::LIFETIME.name)?;
        life.par_iter_mut().for_each(|l| *l += dt);
        let expired: Vec<usize> = life.iter().enumerate().filter(|(_, l)| **l > max).map(|(i, _)| i).collect();
        for &i in &expired {
            ctx.changes.remove(self.phase, i);
        }
        Ok(StageReport::default().counter("expired", expired.len() as f64))
    }
}

volcano_core::inventory::submit! {
    StageInfo {
        type_name: "lifetime",
        table2: Table2Column::None,
        summary: "ages particles and deletes those past their lifetime (smoke, section 4.3)",
        params: Lifetime::PARAMS,
        example: "max_lifetime_s = 2.0",
    }
}
