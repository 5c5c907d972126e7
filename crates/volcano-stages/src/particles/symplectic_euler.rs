//! Symplectic (semi-implicit) Euler time integration: v += a dt, then x += v dt, for one phase.
//!
//! Accesses: reads `<phase>.acceleration`; writes `<phase>.velocity` and `<phase>.position`.
//! With `skip_solid`, lava particles whose state is solid (Algorithm 1) do not move; it then reads `lava.state`.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use volcano_core::stage::{Access, StageInfo, Table2Column};
use volcano_core::{Phase, Stage, StageError, StageReport, StepContext, attrs};

/// `type = "symplectic_euler"`.
#[volcano_core::stage_params]
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SymplecticEuler {
    /// Phase to integrate (lava or smoke; boundary particles never move).
    #[param(unit = "", default = Phase::Lava)]
    pub phase: Phase,
    /// Keep solid lava in place (reads `lava.state`).
    #[param(unit = "", default)]
    pub skip_solid: bool,
}

#[typetag::serde(name = "symplectic_euler")]
impl Stage for SymplecticEuler {
    fn accesses(&self) -> Vec<Access> {
        let mut v = vec![
            Access::read(self.phase, attrs::ACCELERATION),
            Access::write(self.phase, attrs::VELOCITY),
            Access::write(self.phase, attrs::POSITION),
        ];
        if self.skip_solid {
            v.push(Access::read(self.phase, attrs::STATE));
        }
        v
    }

    fn validate(&self, _scene: &volcano_core::SceneConfig) -> Vec<volcano_core::ParamProblem> {
        let mut p = Vec::new();
        if self.phase == Phase::Boundary {
            p.push(volcano_core::ParamProblem {
                key: "phase",
                value: "\"boundary\"".into(),
                message: "boundary particles are static; integrate lava or smoke".into(),
            });
        }
        if self.skip_solid && self.phase != Phase::Lava {
            p.push(volcano_core::ParamProblem {
                key: "skip_solid",
                value: "true".into(),
                message: "only lava has a solid state".into(),
            });
        }
        p
    }

    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        let dt = ctx.dt_s;
        let p = ctx.store.phase_mut(self.phase);
        let state = if self.skip_solid { Some(p.u8(attrs::STATE.name)?.to_vec()) } else { None };
        let ([a], [x, v]) =
            p.columns_split([attrs::ACCELERATION.name], [attrs::POSITION.name, attrs::VELOCITY.name])?;
        let (x, v, a) = (
            x.as_vec3_mut().ok_or(StageError::Failed("position is not vec3".into()))?,
            v.as_vec3_mut().ok_or(StageError::Failed("velocity is not vec3".into()))?,
            a.as_vec3().ok_or(StageError::Failed("acceleration is not vec3".into()))?,
        );
        x.par_iter_mut().zip(v.par_iter_mut()).enumerate().for_each(|(i, (x, v))| {
            if state.as_ref().is_some_and(|s| attrs::is_solid(s[i])) {
                *v = glam::Vec3A::ZERO;
                return;
            }
            *v += a[i] * dt;
            *x += *v * dt;
        });
        Ok(StageReport::default())
    }
}

volcano_core::inventory::submit! {
    StageInfo {
        type_name: "symplectic_euler",
        table2: Table2Column::None,
        summary: "semi-implicit Euler: v += a dt, x += v dt",
        params: SymplecticEuler::PARAMS,
        example: "phase = \"lava\"",
    }
}
