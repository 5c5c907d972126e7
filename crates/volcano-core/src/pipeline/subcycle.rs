//! Substeps of one phase (`time_step = { policy = "cfl", ..., subcycle = "smoke" }`): the step's length follows
//! the CFL limit of the other moving phase alone, and the stages that work on the subcycled phase alone run as
//! one block, in their schedule order, in as many substeps of the step as that phase's own CFL limit asks for.
//!
//! Why: in the eruption the smoke rises at 1.3-1.4 m/s while the lava that pooled after a pulse moves at 0.2-0.5
//! m/s (`eruption.toml`'s frames); with one clock for both, the smoke sets the steps of those phases. The smoke is
//! one-way coupled (it is emitted by the lava and feels only itself and the rock), so it can keep its own,
//! shorter steps. Measured (README, "The smoke on its own substeps"): it halves the lava's steps of the 1/6-scale
//! eruption with smoke 13 times as buoyant; at the paper's counts the lava's steps grew from 1.2-1.3 to 1.5-2 ms
//! but PCISPH's iterations grew faster, and the run cost the same, so `eruption_paper.toml` keeps one clock.
//!
//! Which stages: a step stage whose attribute accesses (emission aside) touch the subcycled phase and no other
//! moving phase (the static boundary may be read). A step stage that touches both moving phases is refused at
//! load (split it: a neighbour search per phase, say); a stage that only emits the phase's particles (the smoke
//! emitter) stays in the step, its particles joining at the step boundary as before. The block runs where its
//! first stage is scheduled; a stage outside the block that one of its stages depends on must be scheduled
//! before that point, or the pipeline is refused with both names.

use std::collections::BTreeSet;

use crate::phase::Phase;
use crate::schedule::{EdgeReason, Schedule, StageNode};
use crate::stage::{Cadence, Mode, Target};

/// The most substeps one step may take: beyond, the run stops as unstable (a phase that fast needs steps no
/// file's `min_dt_s` should allow to be cut into so many pieces).
pub const MAX_SUBSTEPS: u32 = 10_000;

/// The stages that run in substeps, and where.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Subcycle {
    pub phase: Phase,
    /// Per stage (file order), whether it runs in the substeps.
    pub member: Vec<bool>,
    /// The position in the schedule's order where the substeps run (the first member's).
    pub at: usize,
}

/// Why a pipeline cannot subcycle its phase.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SubcycleError {
    #[error(
        "stage `{stage}` works on {phase} and {other} ({what}); with time_step.subcycle = \"{phase}\" a step stage may touch only one moving phase: split it into one stage per phase (e.g. a second neighbor_search with the {phase} pairs)"
    )]
    Mixed { stage: String, phase: Phase, other: Phase, what: String },
    #[error(
        "stage `{before}` must run before `{member}` ({why}), but it is scheduled after `{first}`, where the {phase} substeps run; order it earlier with `after` on the {phase} stages, or move `{before}` up in the file"
    )]
    Order { before: String, member: String, why: String, first: String, phase: Phase },
}

/// The moving phases a stage's accesses touch (reads, writes and accumulations; emission aside), each with the
/// first attribute that touches it.
fn moving_phases(node: &StageNode) -> Vec<(Phase, String)> {
    let mut seen = BTreeSet::new();
    let mut out = Vec::new();
    for a in &node.accesses {
        if let Target::Attr { phase, attr } = a.target
            && a.mode != Mode::Emit
            && phase != Phase::Boundary
            && seen.insert(phase)
        {
            out.push((phase, format!("{phase}.{}", attr.name)));
        }
    }
    out
}

/// The substep plan of `phase` over the stages (`cadence[i]` of stage i), or `None` when no step stage works on
/// it alone.
pub(crate) fn plan(
    phase: Phase,
    nodes: &[StageNode],
    cadence: &[Cadence],
    schedule: &Schedule,
) -> Result<Option<Subcycle>, SubcycleError> {
    let mut member = vec![false; nodes.len()];
    for (i, node) in nodes.iter().enumerate() {
        if cadence[i] != Cadence::Step {
            continue;
        }
        let touched = moving_phases(node);
        if !touched.iter().any(|(p, _)| *p == phase) {
            continue;
        }
        if let Some((other, at)) = touched.iter().find(|(p, _)| *p != phase) {
            let own = touched.iter().find(|(p, _)| *p == phase).map_or(String::new(), |t| t.1.clone());
            return Err(SubcycleError::Mixed {
                stage: node.name.clone(),
                phase,
                other: *other,
                what: format!("{own} and {at}"),
            });
        }
        member[i] = true;
    }
    let Some(at) = schedule.order.iter().position(|&i| member[i]) else { return Ok(None) };
    let pos = |i: usize| schedule.order.iter().position(|&k| k == i).unwrap_or(usize::MAX);
    for (a, b, reasons) in &schedule.edges {
        if !member[*a] && member[*b] && cadence[*a] == Cadence::Step && pos(*a) > at {
            let why = reasons.iter().map(EdgeReason::to_string).collect::<Vec<_>>().join(", ");
            return Err(SubcycleError::Order {
                before: nodes[*a].name.clone(),
                member: nodes[*b].name.clone(),
                why: format!("`{}` {why}", nodes[*b].name),
                first: nodes[schedule.order[at]].name.clone(),
                phase,
            });
        }
    }
    Ok(Some(Subcycle { phase, member, at }))
}

/// The next substep's length, s: the CFL limit `cfl * spacing / speed` of the subcycled phase (at least
/// `min_dt_s`), taken whole when it covers what is `left` of the step, halved evenly when it covers more than
/// half of it (no sliver of a substep), else as it is.
pub(crate) fn substep_dt(cfl: f32, spacing_m: f32, speed_m_s: f32, min_dt_s: f32, left_s: f64) -> f32 {
    let left = left_s as f32;
    // A NaN speed takes the shortest substep (the step's speed check then names the particle).
    let want = if speed_m_s.is_nan() {
        min_dt_s
    } else if speed_m_s > 0.0 {
        (cfl * spacing_m / speed_m_s).max(min_dt_s)
    } else {
        f32::INFINITY
    };
    if want >= left * (1.0 - 1e-6) {
        left
    } else if 2.0 * want > left {
        left / 2.0
    } else {
        want
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::attr::attrs;
    use crate::scene::Ambiguity;
    use crate::stage::Access;

    fn node(name: &str, accesses: Vec<Access>) -> StageNode {
        StageNode { name: name.into(), type_name: name.into(), accesses, after: Vec::new() }
    }

    fn schedule(nodes: &[StageNode]) -> Schedule {
        let init: BTreeSet<(Phase, String)> = [Phase::Lava, Phase::Smoke, Phase::Boundary]
            .iter()
            .flat_map(|&p| [attrs::POSITION, attrs::VELOCITY, attrs::TEMPERATURE].map(|a| (p, a.name.to_string())))
            .collect();
        crate::schedule::build(nodes, &init, Ambiguity::Ignore, &|_| Vec::new()).expect("schedule")
    }

    /// Smoke-only stages are members, a lava stage and a stage that only emits smoke are not, and the block
    /// runs at the first member's place.
    #[test]
    fn members_are_the_stages_of_the_phase_alone() {
        let nodes = vec![
            node(
                "lava_move",
                vec![Access::read(Phase::Lava, attrs::TEMPERATURE), Access::write(Phase::Lava, attrs::VELOCITY)],
            ),
            node("emit", vec![Access::read(Phase::Lava, attrs::POSITION), Access::emit(Phase::Smoke, attrs::POSITION)]),
            node(
                "smoke_move",
                vec![Access::read(Phase::Boundary, attrs::POSITION), Access::write(Phase::Smoke, attrs::VELOCITY)],
            ),
            node("smoke_heat", vec![Access::write(Phase::Smoke, attrs::TEMPERATURE)]),
        ];
        let s = schedule(&nodes);
        let plan = plan(Phase::Smoke, &nodes, &[Cadence::Step; 4], &s).expect("plan").expect("members");
        assert_eq!(plan.member, vec![false, false, true, true]);
        assert_eq!(s.order[plan.at], 2);
        // A frame stage that reads smoke is never a member; no member at all: no plan.
        let frame = plan_of(&nodes[2..3], &[Cadence::Frame]);
        assert_eq!(frame, Ok(None));
    }

    fn plan_of(nodes: &[StageNode], cadence: &[Cadence]) -> Result<Option<Subcycle>, SubcycleError> {
        plan(Phase::Smoke, nodes, cadence, &schedule(nodes))
    }

    /// A stage over both moving phases is refused, naming it and an attribute of each.
    #[test]
    fn a_stage_over_both_phases_is_refused() {
        let nodes = vec![node(
            "neighbor_search",
            vec![Access::read(Phase::Lava, attrs::POSITION), Access::read(Phase::Smoke, attrs::POSITION)],
        )];
        let err = plan_of(&nodes, &[Cadence::Step]).expect_err("mixed");
        let text = err.to_string();
        assert!(text.contains("`neighbor_search`") && text.contains("smoke.position and lava.position"), "{text}");
        assert!(text.contains("split it"), "{text}");
    }

    /// A step stage that a member depends on but that is scheduled after the block's start is refused: the
    /// block would run before it.
    #[test]
    fn a_dependency_scheduled_inside_the_block_is_refused() {
        let nodes = vec![
            node("smoke_a", vec![Access::write(Phase::Smoke, attrs::VELOCITY)]),
            node("lava_b", vec![Access::write(Phase::Lava, attrs::TEMPERATURE)]),
            node(
                "smoke_c",
                vec![Access::read(Phase::Smoke, attrs::VELOCITY), Access::write(Phase::Smoke, attrs::POSITION)],
            ),
        ];
        // lava_b has no edge to smoke_c: fine.
        assert!(plan_of(&nodes, &[Cadence::Step; 3]).expect("plan").is_some());
        let mut tied = nodes.clone();
        tied[2].after = vec!["lava_b".into()];
        let err = plan_of(&tied, &[Cadence::Step; 3]).expect_err("order");
        let text = err.to_string();
        assert!(text.contains("`lava_b` must run before `smoke_c`") && text.contains("after `smoke_a`"), "{text}");
    }

    /// Substeps follow the CFL limit, cover the step exactly, and never leave a sliver.
    #[test]
    fn substeps_cover_the_step_without_a_sliver() {
        let walk = |speed: f32, dt: f64| {
            let (mut done, mut steps) = (0.0f64, Vec::new());
            while done < dt * (1.0 - 1e-6) {
                let s = substep_dt(0.4, 0.01, speed, 1e-5, dt - done);
                steps.push(s);
                done += f64::from(s);
            }
            (steps, done)
        };
        // Slow smoke: one substep, the whole step.
        assert_eq!(walk(0.5, 2e-3).0, vec![2e-3f32]);
        // A 4 ms limit (1 m/s): 10 ms as 4 ms, then the 6 ms left evenly as 3 + 3.
        let near = |a: &[f32], b: &[f32]| a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-9);
        let (s, done) = walk(1.0, 1e-2);
        assert!(near(&s, &[4e-3, 3e-3, 3e-3]), "{s:?}");
        assert!((done - 1e-2).abs() < 1e-9, "{done}");
        // 7 ms at a 4 ms limit: 3.5 + 3.5, not 4 + 3.
        let (s, _) = walk(1.0, 7e-3);
        assert!(near(&s, &[3.5e-3, 3.5e-3]), "{s:?}");
        // At rest: the whole step; NaN speed: the floor.
        assert_eq!(substep_dt(0.4, 0.01, 0.0, 1e-5, 2e-3), 2e-3);
        assert_eq!(substep_dt(0.4, 0.01, f32::NAN, 1e-5, 2e-3), 1e-5);
    }
}
