//! Front position: the largest coordinate of a phase's particles along an axis (or a direction), reported as a
//! scene statistic at every output frame (the dam-break front `front_x_m`, a slope's `front_m`). Does no work
//! per step.
//!
//! Accesses: reads `<phase>.position`.

use serde::{Deserialize, Serialize};
use volcano_core::stage::{Access, StageInfo, Table2Column};
use volcano_core::{ParticleStore, Phase, SceneConfig, Stage, StageError, StageReport, StepContext, attrs};

/// A coordinate axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Axis {
    X,
    Y,
    Z,
}

/// `type = "front_position"`.
#[volcano_core::stage_params]
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrontPosition {
    /// phase to track
    #[param(unit = "", default = Phase::Lava)]
    pub phase: Phase,
    /// x, y or z
    #[param(unit = "", default = Axis::X)]
    pub axis: Axis,
    /// Track along this direction instead of an axis (normalised; a slope's downhill direction, say): the
    /// statistic is then `front_m`, the largest x . d.
    #[param(unit = "1", default)]
    pub direction: Option<[f32; 3]>,
}

impl FrontPosition {
    /// Name of the statistic, e.g. `front_x_m`, or `front_m` along a direction.
    pub fn stat_name(&self) -> String {
        if self.direction.is_some() {
            return "front_m".into();
        }
        format!("front_{}_m", format!("{:?}", self.axis).to_lowercase())
    }

    fn unit_direction(&self) -> glam::Vec3A {
        match self.direction {
            Some(d) => glam::Vec3A::from_array(d).normalize_or_zero(),
            None => {
                let mut d = glam::Vec3A::ZERO;
                d[self.axis as usize] = 1.0;
                d
            }
        }
    }
}

#[typetag::serde(name = "front_position")]
impl Stage for FrontPosition {
    fn accesses(&self) -> Vec<Access> {
        vec![Access::read(self.phase, attrs::POSITION)]
    }

    fn validate(&self, _scene: &SceneConfig) -> Vec<volcano_core::ParamProblem> {
        match self.direction {
            Some(d) if !(glam::Vec3A::from_array(d).is_finite() && glam::Vec3A::from_array(d).length() > 1e-6) => {
                vec![volcano_core::ParamProblem {
                    key: "direction",
                    value: format!("{d:?}"),
                    message: "must be a finite non-zero vector".into(),
                }]
            }
            _ => Vec::new(),
        }
    }

    fn run(&mut self, _ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        Ok(StageReport::default())
    }

    fn frame_stats(&self, store: &ParticleStore, _scene: &SceneConfig) -> Vec<(String, f64)> {
        let Ok(x) = store.phase(self.phase).vec3(attrs::POSITION.name) else {
            return Vec::new();
        };
        let d = self.unit_direction();
        let front = x.iter().map(|p| f64::from(p.dot(d))).fold(f64::NEG_INFINITY, f64::max);
        if front.is_finite() { vec![(self.stat_name(), front)] } else { Vec::new() }
    }
}

volcano_core::inventory::submit! {
    StageInfo {
        type_name: "front_position",
        table2: Table2Column::None,
        summary: "largest coordinate of a phase along an axis, logged as front_<axis>_m every output frame",
        params: FrontPosition::PARAMS,
        example: "axis = \"x\"",
    }
}
