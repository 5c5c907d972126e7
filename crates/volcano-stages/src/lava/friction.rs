//! Ground friction (the paper's section 4.2, eq 8-9) on fluid lava in contact with the ground, after the
//! `collision` stage: from the normal load per mass N / m and the contact normal n, eq 9's friction
//! F_fri = -lambda N v / |v| changes the tangential velocity v_t by -lambda (N / m) dt v_t / |v_t|, but never by
//! more than |v_t|: friction stops a particle, it never reverses it in one step.
//!
//! The normal load is the ground's reaction on the particle: N / m = max(0, (f_col - a_other) . n), with f_col
//! the collision force per mass of eq 8 (the step's velocity change over dt, `collision_acceleration`) and
//! a_other every acceleration of the step that did not come from the ground: `lava.acceleration` less the
//! walls' share of the pressure (`wall_pressure_acceleration`, written by the pressure solvers). Without a
//! pressure solver a_other is gravity and this is the paper's eq 8-9 load, (F_col - m g) . n: a particle resting
//! on an incline of angle theta has f_col = 0 and N = m g cos(theta), one hitting the ground adds its impact.
//! With one, the bottom layer of a block carries the layers above through the pressure and the viscous stress,
//! and the ground holds all of it (by the walls' pressure push and the collision's projection): the load is the
//! block's weight, not each particle's own (measured on a sliding block of 8 layers: an eighth of Coulomb's
//! friction before, `tests/contact.rs`).
//!
//! Eq 9 as printed reads -lambda ((m g - F_col) . n) v / |v|; with n pointing out of the ground that factor is
//! the negative of the load, so the printed sign would accelerate the lava. The magnitude is the paper's. So a
//! particle or a block sliding on an incline decelerates at g (lambda cos(theta) - sin(theta)) (Coulomb's law),
//! which the tests check.
//!
//! Reports `sliding` (particles in contact with friction applied) and `stopped` (brought to rest this step).
//!
//! The integrator has moved the particle with the velocity before friction; the stage moves it back by
//! (v_after - v_before) dt, as a symplectic step with the final velocity would have (without it a held
//! particle crept by g sin(theta) dt^2 per step).
//!
//! Accesses: reads `lava.contact_normal`, `lava.collision_acceleration`, `lava.acceleration`,
//! `lava.wall_pressure_acceleration` (when a pressure solver writes it); reads and writes `lava.velocity`; writes
//! `lava.position`.

use glam::Vec3A;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use volcano_core::reduce::map_reduce;
use volcano_core::stage::{Access, StageInfo, Table2Column};
use volcano_core::{ParamProblem, Phase, SceneConfig, Stage, StageError, StageReport, StepContext, attrs};

use crate::lava::collision::{COLLISION_ACCELERATION, CONTACT_NORMAL};
use crate::sph::solver::WALL_PRESSURE_ACCELERATION;

/// `type = "friction"`.
#[volcano_core::stage_params]
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Friction {
    /// lambda of eq 9, the friction factor, 1.
    #[param(unit = "1")]
    pub lambda: f32,
}

#[typetag::serde(name = "friction")]
impl Stage for Friction {
    fn accesses(&self) -> Vec<Access> {
        vec![
            Access::read(Phase::Lava, CONTACT_NORMAL),
            Access::read(Phase::Lava, COLLISION_ACCELERATION),
            Access::read_if_present(Phase::Lava, WALL_PRESSURE_ACCELERATION),
            Access::read(Phase::Lava, attrs::ACCELERATION),
            Access::read(Phase::Lava, attrs::VELOCITY),
            Access::write(Phase::Lava, attrs::VELOCITY),
            Access::write(Phase::Lava, attrs::POSITION),
        ]
    }

    fn validate(&self, _scene: &SceneConfig) -> Vec<ParamProblem> {
        if !(self.lambda.is_finite() && self.lambda >= 0.0) {
            return vec![ParamProblem {
                key: "lambda",
                value: self.lambda.to_string(),
                message: "must be >= 0".into(),
            }];
        }
        Vec::new()
    }

    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        let dt = ctx.dt_s;
        let lambda = self.lambda;
        let lava = ctx.store.phase_mut(Phase::Lava);
        let normal = lava.vec3(CONTACT_NORMAL.name)?.to_vec();
        let f_col = lava.vec3(COLLISION_ACCELERATION.name)?.to_vec();
        // Every acceleration of the step that the ground did not give: the step's accelerations before the
        // collision (gravity, the fluid's pressure and viscosity) less the walls' share of the pressure (the
        // pressure solver's wall push; absent without one).
        let a = lava.vec3(attrs::ACCELERATION.name)?;
        let not_ground: Vec<Vec3A> = match lava.vec3(WALL_PRESSURE_ACCELERATION.name) {
            Ok(w) => a.par_iter().zip(w).map(|(a, w)| *a - *w).collect(),
            Err(_) => a.to_vec(),
        };
        let [xc, vc] = lava.columns_mut([attrs::POSITION.name, attrs::VELOCITY.name])?;
        let kind = || StageError::Failed("friction: position or velocity is not vec3".into());
        let x = xc.as_vec3_mut().ok_or_else(kind)?;
        let v = vc.as_vec3_mut().ok_or_else(kind)?;
        // 0: no contact, 1: slowed, 2: stopped.
        let outcome: Vec<u8> = x
            .par_iter_mut()
            .zip(v.par_iter_mut())
            .enumerate()
            .map(|(i, (xi, vi))| {
                let n = normal[i];
                if n == Vec3A::ZERO {
                    return 0;
                }
                let v_old = *vi;
                // The ground's reaction: the step's velocity change less what the ground did not give.
                let load = (f_col[i] - not_ground[i]).dot(n).max(0.0);
                // After eq 6 the velocity is tangential, unless the particle leaves the ground: its normal part
                // is no sliding and is kept.
                let vn = n * vi.dot(n);
                let vt = *vi - vn;
                let speed = vt.length();
                let dv = lambda * load * dt;
                let stopped = speed <= dv;
                *vi = if stopped { vn } else { vn + vt * (1.0 - dv / speed) };
                // The integrator moved the particle with the velocity before friction; move it as the
                // symplectic step would have with the velocity after (a held particle does not creep).
                *xi += (*vi - v_old) * dt;
                if stopped { 2 } else { 1 }
            })
            .collect();
        let [sliding, stopped] = map_reduce(
            outcome.len(),
            || [0u64; 2],
            |mut c, i| {
                c[0] += u64::from(outcome[i] == 1);
                c[1] += u64::from(outcome[i] == 2);
                c
            },
            |a, b| [a[0] + b[0], a[1] + b[1]],
        );
        Ok(StageReport::default().counter("sliding", sliding as f64).counter("stopped", stopped as f64))
    }
}

volcano_core::inventory::submit! {
    StageInfo {
        type_name: "friction",
        table2: Table2Column::None,
        summary: "ground friction (eq 8-9) against the ground's reaction: the collision force and the walls' pressure push, never reversing",
        params: Friction::PARAMS,
        example: "lambda = 0.5",
    }
}
