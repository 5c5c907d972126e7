//! Particle phases: every particle belongs to exactly one phase, and each phase owns its own set of columns.

use serde::{Deserialize, Serialize};

/// The three kinds of particles of the paper (Table 1).
///
/// * `Lava`: the fluid (water in a dam break), fluid, intermediate or solid by its `state` attribute.
/// * `Boundary`: static particles with normals: the mountain, tank walls and planes. They never move.
/// * `Smoke`: particles with a lifetime, emitted by hot lava.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    Lava,
    Boundary,
    Smoke,
}

impl Phase {
    /// Every phase, in storage order.
    pub const ALL: [Phase; 3] = [Phase::Lava, Phase::Boundary, Phase::Smoke];

    /// The snake_case name used in pipeline files and logs.
    pub fn name(self) -> &'static str {
        match self {
            Phase::Lava => "lava",
            Phase::Boundary => "boundary",
            Phase::Smoke => "smoke",
        }
    }

    /// Index into per-phase arrays.
    pub fn index(self) -> usize {
        self as usize
    }
}

impl std::fmt::Display for Phase {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}
