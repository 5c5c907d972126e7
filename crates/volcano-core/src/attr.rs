//! The attribute registry: every per-particle attribute has a definition with its name, element type, unit and
//! whether it is exported (logs, snapshots) and checkpointed. The store keeps each column together with its
//! definition, so logs and checkpoints iterate the store instead of hand-written lists.

use serde::{Deserialize, Serialize};

/// Element type of a column.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AttrKind {
    /// `f32` scalar.
    F32,
    /// `glam::Vec3A` vector (16 bytes, SIMD aligned).
    Vec3,
    /// `u32` integer.
    U32,
    /// `u8` small integer or flag set (e.g. the lava state).
    U8,
}

impl AttrKind {
    pub fn name(self) -> &'static str {
        match self {
            AttrKind::F32 => "f32",
            AttrKind::Vec3 => "vec3",
            AttrKind::U32 => "u32",
            AttrKind::U8 => "u8",
        }
    }
}

/// Definition of one per-particle attribute.
#[derive(Copy, Clone, Debug, PartialEq, Serialize)]
pub struct AttrDef {
    /// snake_case name, unique within a phase.
    pub name: &'static str,
    pub kind: AttrKind,
    /// SI unit, e.g. `"m/s"`, `"kg/m^3"`, `"K"`; `"1"` when dimensionless.
    pub unit: &'static str,
    /// Value of a newly allocated or newly emitted particle that nobody set (every component for vectors).
    pub default: f32,
    /// Written to particle snapshots in the run log.
    pub export: bool,
    /// Saved in checkpoints (hidden state is checkpointed; per-step scratch is not).
    pub checkpoint: bool,
    pub doc: &'static str,
}

impl AttrDef {
    /// A checkpointed, exported attribute.
    pub const fn state(name: &'static str, kind: AttrKind, unit: &'static str, doc: &'static str) -> Self {
        AttrDef { name, kind, unit, default: 0.0, export: true, checkpoint: true, doc }
    }

    /// Per-step scratch: recomputed every step, so neither exported nor checkpointed.
    pub const fn scratch(name: &'static str, kind: AttrKind, unit: &'static str, doc: &'static str) -> Self {
        AttrDef { name, kind, unit, default: 0.0, export: false, checkpoint: false, doc }
    }

    pub const fn with_default(mut self, default: f32) -> Self {
        self.default = default;
        self
    }

    pub const fn exported(mut self, export: bool) -> Self {
        self.export = export;
        self
    }
}

/// The attributes of the paper's Table 1 that several stages share. A stage may define further attributes of its
/// own (scratch columns) as `const AttrDef` next to its code; they live in the same store.
pub mod attrs {
    use super::{AttrDef, AttrKind};

    pub const POSITION: AttrDef = AttrDef::state("position", AttrKind::Vec3, "m", "particle position x");
    pub const VELOCITY: AttrDef = AttrDef::state("velocity", AttrKind::Vec3, "m/s", "particle velocity v");
    /// Accumulated every step by force stages (zeroed by the pipeline at the start of a step), so it is scratch.
    pub const ACCELERATION: AttrDef =
        AttrDef::scratch("acceleration", AttrKind::Vec3, "m/s^2", "acceleration a, sum of the force stages");
    pub const MASS: AttrDef = AttrDef::state("mass", AttrKind::F32, "kg", "particle mass m");
    pub const DENSITY: AttrDef = AttrDef::state("density", AttrKind::F32, "kg/m^3", "SPH density rho");
    pub const PRESSURE: AttrDef = AttrDef::state("pressure", AttrKind::F32, "Pa", "pressure p");
    pub const TEMPERATURE: AttrDef = AttrDef::state("temperature", AttrKind::F32, "K", "temperature T");
    pub const CONDUCTIVITY: AttrDef =
        AttrDef::state("conductivity", AttrKind::F32, "m^2/s", "thermal diffusivity k of eq 4-5");
    pub const VISCOSITY: AttrDef = AttrDef::state("viscosity", AttrKind::F32, "Pa*s", "dynamic viscosity mu (eq 3)");
    /// Lava state: 0 fluid, 1 solid (Algorithm 1); bit 7 flags T >= T_smoke.
    pub const STATE: AttrDef = AttrDef::state("state", AttrKind::U8, "1", "lava state: 0 fluid, 1 solid");
    pub const NORMAL: AttrDef = AttrDef::state("normal", AttrKind::Vec3, "1", "outward unit surface normal n");
    pub const VOLUME: AttrDef = AttrDef::state("volume", AttrKind::F32, "m^3", "boundary volume psi (Akinci 2012)");
    /// How far a boundary particle lies behind its wall's face, along its normal (the blocks set it; see
    /// [`crate::kernel::WallFace`]).
    pub const FACE_DEPTH: AttrDef =
        AttrDef::state("face_depth", AttrKind::F32, "m", "distance behind the wall face along the normal")
            .exported(false);
    pub const LIFETIME: AttrDef = AttrDef::state("lifetime", AttrKind::F32, "s", "time since the particle was emitted");

    /// Lava state values stored in [`STATE`].
    pub const STATE_FLUID: u8 = 0;
    pub const STATE_SOLID: u8 = 1;
    /// Bit of [`STATE`] set while T >= T_smoke (read by the smoke emitter).
    pub const STATE_SMOKE: u8 = 0x80;

    /// Whether a [`STATE`] value is solid (the smoke bit aside).
    #[inline]
    pub fn is_solid(state: u8) -> bool {
        state & !STATE_SMOKE == STATE_SOLID
    }
}
