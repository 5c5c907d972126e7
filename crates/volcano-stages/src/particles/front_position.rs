//! Front position: the largest coordinate of a phase's particles along an axis (or a direction), or the fluid's
//! edge half a spacing beyond it, reported as a scene statistic at every output frame (the dam-break front
//! `front_x_m`, a slope's `front_m`). Does no work per step.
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
    /// Report the fluid's edge, half a spacing (`scene.spacing_m`) ahead of the leading particle's centre, as an
    /// experiment measures a front from the wall face (the particle's volume reaches that far); default the
    /// centre.
    #[param(unit = "", default)]
    pub edge: bool,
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

    fn frame_stats(&self, store: &ParticleStore, scene: &SceneConfig) -> Vec<(String, f64)> {
        let Ok(x) = store.phase(self.phase).vec3(attrs::POSITION.name) else {
            return Vec::new();
        };
        let d = self.unit_direction();
        let ahead = if self.edge { 0.5 * f64::from(scene.spacing_m) } else { 0.0 };
        let front = x.iter().map(|p| f64::from(p.dot(d))).fold(f64::NEG_INFINITY, f64::max) + ahead;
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

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3A;

    /// Three lava particles; the scene's spacing is 0.1 m (`unit_scene`).
    fn store() -> ParticleStore {
        let mut s = ParticleStore::new();
        let lava = s.phase_mut(Phase::Lava);
        lava.ensure(&attrs::POSITION).expect("column");
        let r = lava.push_default(3);
        for (k, i) in r.enumerate() {
            lava.vec3_mut(attrs::POSITION.name).expect("x")[i] = Vec3A::new([0.05, 0.45, 0.25][k], k as f32, 0.0);
        }
        s
    }

    #[test]
    fn the_front_is_the_leading_centre_or_the_edge_half_a_spacing_beyond() {
        let scene = crate::test_support::unit_scene("");
        let spacing = f64::from(scene.spacing_m);
        let stat = |extra: &str| {
            let f: FrontPosition = toml::from_str(extra).expect("stage");
            f.frame_stats(&store(), &scene)
        };
        let centre = stat("axis = \"x\"");
        assert_eq!(centre[0].0, "front_x_m");
        assert!((centre[0].1 - 0.45).abs() < 1e-6, "{centre:?}");
        let edge = stat("axis = \"x\"\nedge = true");
        assert!((edge[0].1 - (0.45 + 0.5 * spacing)).abs() < 1e-6, "{edge:?}");
        let up = stat("axis = \"y\"\nedge = true");
        assert_eq!(up[0].0, "front_y_m");
        assert!((up[0].1 - (2.0 + 0.5 * spacing)).abs() < 1e-6, "{up:?}");
    }
}
