//! Lava materials in physical units (`[scene] material = "basalt"`): the density, thermal conductivity and
//! heat capacity of a lava, and so its thermal diffusivity kappa = k / (rho c), which is what the conduction
//! (eq 4-5) uses, plus the latent heat of crystallisation and the interval it is released over, and the
//! diffusivity of the cold rock it flows on. A scene that names a material takes from it every one of these it
//! does not set itself (`rest_density_kg_m3`, `state_transition`'s liquid and solid diffusivities, `heat`'s
//! mountain diffusivity and latent heat); a value the file sets is a departure, which the file's comment says.
//! The viscosity is not here: `viscosity_law` computes it from the temperature (Seeton's eq 3 presets, or
//! Giordano et al. 2008 from the melt's composition).
//!
//! * `basalt`: a tholeiitic basalt lava near its eruption temperature (1100-1200 C). Melt density 2700 kg/m^3
//!   (basaltic liquids at 1200 C are 2650-2750 kg/m^3 from their oxides' partial molar volumes, Lange and
//!   Carmichael 1987); heat capacity 1200 J/(kg K) (1000-1100 for the rock, about 1400-1500 for the liquid,
//!   Lange and Navrotsky 1992: a flow is a mixture); conductivity 1.6 W/(m K) for the melt and 2.3 for the
//!   crystallised lava (basalt at high temperature 1.5-2.5 W/(m K), the glass and melt at the lower end), so
//!   kappa = 4.9e-7 and 7.1e-7 m^2/s; latent heat 4e5 J/kg (3.5-4.2e5 J/kg for basaltic melts) released between
//!   a solidus of 1273 K (1000 C) and a liquidus of 1473 K (1200 C); cold rock 1e-6 m^2/s (basalt at ambient
//!   temperature: k about 2.5 W/(m K), rho c about 2.5e6 J/(m^3 K)).
//! * `andesite`: an andesite lava (about 60 wt% SiO2), cooler and less dense: melt density 2450 kg/m^3, heat
//!   capacity 1300 J/(kg K), conductivity 1.4 W/(m K) melt and 2.0 crystallised (kappa = 4.4e-7 and
//!   6.3e-7 m^2/s), latent heat 3.5e5 J/kg between a solidus of 1173 K (900 C) and a liquidus of 1423 K
//!   (1150 C); cold rock 9e-7 m^2/s.
//! * `artistic`: the paper's kind of scene, a lava that visibly crusts within seconds on a volcano a few metres
//!   across: density 2600 kg/m^3, diffusivities 3e-3 m^2/s for the melt and 1.5e-3 for the solid and the rock,
//!   1500-6000 times basalt's (conduction time scaled by that much: a crust that takes basalt hours forms in
//!   seconds), heat capacity 1200 J/(kg K) (so k = kappa rho c = 9.4e3 and 4.7e3 W/(m K), which no rock has),
//!   no latent heat (the paper's model).

use serde::{Deserialize, Serialize};

use crate::stage::{ParamProblem, StageError};

/// A named lava material (see the module doc for the values and their sources).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Material {
    Basalt,
    Andesite,
    Artistic,
}

/// The values of a material.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MaterialProperties {
    /// Density of the lava, kg/m^3.
    pub density_kg_m3: f32,
    /// Specific heat capacity c, J/(kg K).
    pub specific_heat_j_kg_k: f32,
    /// Thermal diffusivity kappa = k / (rho c) of the melt, m^2/s.
    pub melt_diffusivity_m2_s: f32,
    /// Thermal diffusivity of the crystallised (solid) lava, m^2/s.
    pub solid_diffusivity_m2_s: f32,
    /// Thermal diffusivity of the cold rock under the flow, m^2/s.
    pub rock_diffusivity_m2_s: f32,
    /// Latent heat of crystallisation and the interval it is released over, (L J/kg, solidus K, liquidus K);
    /// none for a material without it.
    pub latent_heat: Option<(f32, f32, f32)>,
}

impl MaterialProperties {
    /// A material from its conductivities k (melt, solid; W/(m K)): kappa = k / (rho c).
    fn from_conductivities(
        density_kg_m3: f32,
        specific_heat_j_kg_k: f32,
        melt_w_m_k: f32,
        solid_w_m_k: f32,
        rock_diffusivity_m2_s: f32,
        latent_heat: Option<(f32, f32, f32)>,
    ) -> Self {
        let rho_c = density_kg_m3 * specific_heat_j_kg_k;
        MaterialProperties {
            density_kg_m3,
            specific_heat_j_kg_k,
            melt_diffusivity_m2_s: melt_w_m_k / rho_c,
            solid_diffusivity_m2_s: solid_w_m_k / rho_c,
            rock_diffusivity_m2_s,
            latent_heat,
        }
    }

    /// k = kappa rho c of the melt, W/(m K).
    pub fn melt_conductivity_w_m_k(&self) -> f32 {
        self.melt_diffusivity_m2_s * self.density_kg_m3 * self.specific_heat_j_kg_k
    }

    /// k of the crystallised lava, W/(m K).
    pub fn solid_conductivity_w_m_k(&self) -> f32 {
        self.solid_diffusivity_m2_s * self.density_kg_m3 * self.specific_heat_j_kg_k
    }
}

impl Material {
    /// The material's values.
    pub fn properties(self) -> MaterialProperties {
        match self {
            Material::Basalt => {
                MaterialProperties::from_conductivities(2700.0, 1200.0, 1.6, 2.3, 1e-6, Some((4e5, 1273.0, 1473.0)))
            }
            Material::Andesite => {
                MaterialProperties::from_conductivities(2450.0, 1300.0, 1.4, 2.0, 9e-7, Some((3.5e5, 1173.0, 1423.0)))
            }
            // Set by its diffusivities (the scene's look), not by conductivities.
            Material::Artistic => MaterialProperties {
                density_kg_m3: 2600.0,
                specific_heat_j_kg_k: 1200.0,
                melt_diffusivity_m2_s: 3e-3,
                solid_diffusivity_m2_s: 1.5e-3,
                rock_diffusivity_m2_s: 1.5e-3,
                latent_heat: None,
            },
        }
    }
}

/// The load's problem for a value that neither the stage nor the scene's material gives.
pub fn unset_problem(key: &'static str) -> ParamProblem {
    ParamProblem {
        key,
        value: "none".into(),
        message: "set it, or name the scene's material (`[scene] material = \"basalt\"`)".into(),
    }
}

/// The run's error for such a value (the load refuses it first).
pub fn unset_error(key: &'static str) -> StageError {
    StageError::Failed(format!("{key} is not set and the scene names no material that gives it"))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The diffusivities the module doc states follow from k / (rho c), and each material's numbers are in
    /// the ranges it cites: basalt's melt 4.9e-7 m^2/s, artistic's 3e-3.
    #[test]
    fn diffusivities_follow_from_conductivity_density_and_heat_capacity() {
        let close = |a: f32, b: f32| (a / b - 1.0).abs() < 0.01;
        let b = Material::Basalt.properties();
        assert!(close(b.melt_diffusivity_m2_s, 4.94e-7) && close(b.solid_diffusivity_m2_s, 7.10e-7));
        let a = Material::Andesite.properties();
        assert!(close(a.melt_diffusivity_m2_s, 4.40e-7) && close(a.solid_diffusivity_m2_s, 6.28e-7));
        let art = Material::Artistic.properties();
        assert!(close(art.melt_diffusivity_m2_s, 3e-3) && close(art.solid_diffusivity_m2_s, 1.5e-3));
        assert!(close(b.melt_conductivity_w_m_k(), 1.6) && close(art.melt_conductivity_w_m_k(), 9360.0));
        for m in [b, a, art] {
            assert!((2000.0..3000.0).contains(&m.density_kg_m3));
            if let Some((l, solidus, liquidus)) = m.latent_heat {
                assert!((3e5..5e5).contains(&l) && solidus < liquidus);
            }
        }
        let parsed: Material =
            toml::from_str::<toml::Value>("m = \"andesite\"").expect("toml")["m"].clone().try_into().expect("material");
        assert_eq!(parsed, Material::Andesite);
    }
}
