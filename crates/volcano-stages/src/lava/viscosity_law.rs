//! Temperature-dependent dynamic viscosity (the paper's eq 3, Seeton's law): log10(log10(mu + gamma)) =
//! q - y log10(T), with T in kelvin and mu in Pa*s, clamped to [`min_pa_s`, `max_pa_s`]. Or the melt model of
//! Giordano, Russell and Dingwell (2008, EPSL 271: 123-134; `model = "giordano2008"`), a VFT law from the
//! melt's composition. Or one constant viscosity for comparison (the paper's Fig. 6 "constant" run).
//!
//! Giordano et al. (2008): log10 mu = A + B / (T - C) with A = -4.55 for every melt and B, C (K) linear in the
//! oxides' mole percents and three of their products (ten b and seven c coefficients, their Table 1), after
//! the anhydrous oxides are normalised to 100 - H2O wt%. The composition is a named melt (`melt`) or the
//! oxides in wt% (`composition_wt_pct`, all iron as FeO; F is not modelled). Named melts:
//! * `n_morb`: the N-MORB mean of Gale et al. (2013, G-cubed 14: 489-518), anhydrous: B = 5394 K,
//!   C = 616 K; 377, 136 and 55.5 Pa*s at 1100, 1150 and 1200 C, 12.2 Pa*s at 1300 C.
//!
//! Parameter sets of eq 3 (`preset`, each value overridable):
//! * `basalt`: gamma 0.7, q 9.7866, y 2.9580, fitted by least squares to the anhydrous melt viscosities of
//!   Etna's 2003 lava (a trachybasalt) computed with the modified VFT model (Geological Society Special
//!   Publication, Table 8: 400, 750 and 1600 Pa*s at 1200, 1150 and 1100 C). The fit reproduces them within
//!   1.1 %; it gives about 140 Pa*s at 1300 C and 1.0e4 Pa*s at 1000 C: 4.2 to 7.2 times the anhydrous
//!   N-MORB's viscosity of Giordano et al. at 1100 to 1200 C, and falling more slowly with temperature.
//! * `artistic`: gamma 0.7, q 12.7042, y 4.034: 10 Pa*s at 1400 K rising to 1e4 Pa*s at 1000 K (80 Pa*s at
//!   1200 K), a lava that runs when hot and visibly stiffens as it cools at the scale of a scene a few metres
//!   across (like the paper's slope scene).
//!
//! Seeton's form is the Walther/ASTM D341 correlation of kinematic viscosity; the paper applies it to mu, and
//! so does this stage. Since 10^(10^z) >= 1, mu >= 1 - gamma > 0 for gamma < 1.
//!
//! Accesses: reads `lava.temperature` (law only); writes `lava.viscosity`.

use serde::{Deserialize, Serialize};
use volcano_core::reduce::update_reduce;
use volcano_core::stage::{Access, StageInfo, Table2Column};
use volcano_core::{ParamProblem, Phase, SceneConfig, Stage, StageError, StageReport, StepContext, attrs};

/// Which viscosity the lava gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ViscosityModel {
    /// Eq 3 from the temperature.
    #[default]
    Seeton,
    /// `viscosity_pa_s` everywhere.
    Constant,
    /// Giordano et al. (2008)'s VFT law of the melt's composition, from the temperature.
    #[serde(rename = "giordano2008")]
    Giordano2008,
}

/// Named melt compositions for `giordano2008`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Melt {
    /// The N-MORB mean of Gale et al. (2013), anhydrous.
    NMorb,
}

impl Melt {
    pub fn oxides(self) -> Oxides {
        match self {
            Melt::NMorb => Oxides {
                sio2: 50.42,
                tio2: 1.53,
                al2o3: 15.13,
                feo: 9.81,
                mno: 0.171,
                mgo: 7.76,
                cao: 11.35,
                na2o: 2.83,
                k2o: 0.14,
                p2o5: 0.164,
                h2o: 0.0,
            },
        }
    }
}

/// A melt's major oxides, wt% (all iron as FeO); missing oxides are 0.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Oxides {
    pub sio2: f64,
    pub tio2: f64,
    pub al2o3: f64,
    pub feo: f64,
    pub mno: f64,
    pub mgo: f64,
    pub cao: f64,
    pub na2o: f64,
    pub k2o: f64,
    pub p2o5: f64,
    pub h2o: f64,
}

impl Oxides {
    /// (A, B, C) of Giordano et al. (2008): log10 mu = A + B / (T - C), mu in Pa*s, T and C in K; or what is
    /// wrong with the composition.
    pub fn giordano2008(&self) -> Result<(f64, f64, f64), String> {
        // Molar masses, g/mol, in the order of `list`.
        const MOLAR: [f64; 11] =
            [60.0843, 79.8658, 101.961276, 71.8444, 70.937449, 40.3044, 56.0774, 61.97894, 94.196, 141.9446, 18.01528];
        let o = self;
        let list = [o.sio2, o.tio2, o.al2o3, o.feo, o.mno, o.mgo, o.cao, o.na2o, o.k2o, o.p2o5, o.h2o];
        if let Some(v) = list.iter().find(|v| !(v.is_finite() && **v >= 0.0)) {
            return Err(format!("every oxide must be a finite wt% >= 0, got {v}"));
        }
        let dry: f64 = list[..10].iter().sum();
        if !(dry > 0.0 && o.h2o < 100.0) {
            return Err(format!("the anhydrous oxides sum to {dry} wt% with {} wt% H2O: no melt", o.h2o));
        }
        // The anhydrous oxides normalised to 100 - H2O wt%, then mole percents.
        let wt: Vec<f64> =
            list.iter().enumerate().map(|(k, &v)| if k < 10 { v * (100.0 - o.h2o) / dry } else { v }).collect();
        let moles: Vec<f64> = wt.iter().zip(MOLAR).map(|(w, m)| w / m).collect();
        let total: f64 = moles.iter().sum();
        let [si, ti, al, fe, mn, mg, ca, na, k, p, h]: [f64; 11] = std::array::from_fn(|i| 100.0 * moles[i] / total);
        let (siti, femnmg, alk) = (si + ti, fe + mn + mg, na + k);
        let b = 159.56 * siti - 173.34 * al + 72.13 * (fe + mn + p) + 75.69 * mg - 38.98 * ca - 84.08 * (na + h)
            + 141.54 * (h + (1.0 + h).ln())
            - 2.43 * siti * femnmg
            - 0.91 * (siti + al + p) * (alk + h)
            + 17.62 * al * alk;
        let c = 2.75 * si + 15.72 * (ti + al) + 8.32 * femnmg + 10.20 * ca - 12.29 * alk - 99.54 * (1.0 + h).ln()
            + 0.30 * (al + femnmg + ca - p) * (alk + h);
        if !(b > 0.0 && c.is_finite()) {
            return Err(format!("the model gives B = {b} K, C = {c} K: outside its calibration"));
        }
        Ok((-4.55, b, c))
    }
}

/// mu(T) of a VFT law log10 mu = a + b / (T - c), clamped to [lo, hi] (at and below c: hi, the glass).
#[inline]
pub fn vft(t_k: f32, (a, b, c): (f32, f32, f32), lo: f32, hi: f32) -> f32 {
    let over = t_k - c;
    if over > 0.0 { ((a + b / over) * std::f32::consts::LN_10).exp().clamp(lo, hi) } else { hi }
}

/// Named parameter sets of eq 3.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ViscosityPreset {
    Basalt,
    Artistic,
}

impl ViscosityPreset {
    /// (gamma, q, y).
    pub fn parameters(self) -> (f32, f32, f32) {
        match self {
            ViscosityPreset::Basalt => (0.7, 9.7866, 2.9580),
            ViscosityPreset::Artistic => (0.7, 12.7042, 4.034),
        }
    }
}

/// `type = "viscosity_law"`.
#[volcano_core::stage_params]
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViscosityLaw {
    /// seeton (eq 3) or constant
    #[param(unit = "", default)]
    pub model: ViscosityModel,
    /// Parameter set of eq 3; `gamma`, `q`, `y` override single values.
    #[param(unit = "", default)]
    pub preset: Option<ViscosityPreset>,
    /// Additive constant gamma of eq 3, Pa*s (0.6-0.9 in Seeton's data).
    #[param(unit = "Pa*s", default)]
    pub gamma: Option<f32>,
    /// q of eq 3, 1.
    #[param(unit = "1", default)]
    pub q: Option<f32>,
    /// y of eq 3, 1.
    #[param(unit = "1", default)]
    pub y: Option<f32>,
    /// The viscosity of the constant model, Pa*s.
    #[param(unit = "Pa*s", default)]
    pub viscosity_pa_s: Option<f32>,
    /// giordano2008: a named melt (n_morb), or set `composition_wt_pct`.
    #[param(unit = "", default)]
    pub melt: Option<Melt>,
    /// giordano2008: the melt's oxides, wt% (sio2, tio2, al2o3, feo, mno, mgo, cao, na2o, k2o, p2o5, h2o).
    #[param(unit = "wt%", default)]
    pub composition_wt_pct: Option<Oxides>,
    /// Clamp of the law, Pa*s.
    #[param(unit = "Pa*s", default = 1e-3)]
    pub min_pa_s: f32,
    /// upper clamp
    #[param(unit = "Pa*s", default = 1e7)]
    pub max_pa_s: f32,
    /// Eq 3 tabulated for these parameters (built on the first step).
    #[serde(skip)]
    table: Option<SeetonTable>,
}

/// Eq 3 with its clamp, tabulated on a uniform temperature grid with linear interpolation between entries:
/// from T_max_mu (where mu reaches `max_pa_s`; colder is the upper clamp) to 3 T_max_mu, with the exact law
/// beyond. mu changes by a factor e^(f' dT) between entries, f = ln(mu + gamma) = ln(10) 10^q T^-y, so over
/// 32768 entries 0.064 K apart (basalt; f' = 0.045/K at the upper clamp) linear interpolation is within 1e-5 of
/// the law (tested; 8192 entries gave 5.6e-5); and a lookup is a multiply and two loads from a 128 KB table
/// where the law costs two exponentials and a logarithm per particle.
#[derive(Debug, Clone)]
pub struct SeetonTable {
    t0: f32,
    inv_step: f32,
    mu: Vec<f32>,
    law: (f32, f32, f32),
    clamp: (f32, f32),
}

impl SeetonTable {
    const ENTRIES: usize = 32768;

    pub fn new(gamma: f32, q: f32, y: f32, lo: f32, hi: f32) -> Self {
        // ln(mu + gamma) = ln(10) 10^q T^-y: mu = hi at T_hi = (ln(10) 10^q / ln(hi + gamma))^(1/y).
        let (q64, y64) = (f64::from(q), f64::from(y));
        let a = std::f64::consts::LN_10 * 10f64.powf(q64);
        let lnhi = (f64::from(hi) + f64::from(gamma)).ln().max(1e-6);
        let t0 = ((a / lnhi).powf(1.0 / y64) as f32).max(1.0);
        let t1 = 3.0 * t0;
        let step = (t1 - t0) / (Self::ENTRIES - 1) as f32;
        let (g64, lo64, hi64) = (f64::from(gamma), f64::from(lo), f64::from(hi));
        let mu = (0..Self::ENTRIES)
            .map(|i| seeton_f64(f64::from(t0 + step * i as f32), g64, q64, y64).clamp(lo64, hi64) as f32)
            .collect();
        SeetonTable { t0, inv_step: 1.0 / step, mu, law: (gamma, q, y), clamp: (lo, hi) }
    }

    /// mu(T) with the clamp, Pa*s.
    #[inline]
    pub fn eval(&self, t: f32) -> f32 {
        let u = (t - self.t0) * self.inv_step;
        if u <= 0.0 {
            return self.mu[0];
        }
        // `u as usize` saturates (1e30 K gives usize::MAX): compare without adding to it.
        let i = u as usize;
        if i >= self.mu.len() - 1 {
            let (g, q, y) = self.law;
            return seeton(t, g, q, y).clamp(self.clamp.0, self.clamp.1);
        }
        let f = u - i as f32;
        self.mu[i] + f * (self.mu[i + 1] - self.mu[i])
    }
}

/// mu(T) of eq 3 before the clamp, Pa*s: 10^(10^(q - y log10 T)) - gamma, with the powers of ten as
/// exponentials (e^(a ln 10)), two exp and one ln per particle.
#[inline]
pub fn seeton(t_k: f32, gamma: f32, q: f32, y: f32) -> f32 {
    use std::f32::consts::{LN_10, LOG10_E};
    let z = q - y * t_k.ln() * LOG10_E;
    // Beyond 10^(10^1.6) the value overflows f32 anyway: the clamp takes it.
    ((z.min(1.6) * LN_10).exp() * LN_10).exp() - gamma
}

/// Eq 3 in f64 (the table's entries and the tests' reference): in f32 the exponent q - y log10 T cancels to
/// a small number and loses about 1e-5 of mu at the upper clamp.
pub fn seeton_f64(t_k: f64, gamma: f64, q: f64, y: f64) -> f64 {
    10f64.powf(10f64.powf((q - y * t_k.log10()).min(1.6))) - gamma
}

/// mu_i = law(T_i) for every lava particle (the law dispatched once, its loop inlined); returns (sum, max, first
/// particle with T not finite and > 0).
fn fill(
    lava: &mut volcano_core::PhaseStore,
    law: impl Fn(f32) -> f32 + Sync,
) -> Result<(f64, f32, Option<usize>), StageError> {
    let ([tc], [mc]) = lava.columns_split([attrs::TEMPERATURE.name], [attrs::VISCOSITY.name])?;
    let kind = || StageError::Failed("temperature or viscosity is not f32".into());
    let t: &[f32] = tc.as_f32().ok_or_else(kind)?;
    let mu = mc.as_f32_mut().ok_or_else(kind)?;
    Ok(update_reduce(
        mu,
        || (0.0f64, 0.0f32, None),
        |(s, m, bad), i, mu| {
            let ti = t[i];
            let v = law(ti);
            *mu = v;
            let bad = bad.or((!(ti.is_finite() && ti > 0.0)).then_some(i));
            (s + f64::from(v), m.max(v), bad)
        },
        |a: (f64, f32, Option<usize>), b| (a.0 + b.0, a.1.max(b.1), a.2.or(b.2)),
    ))
}

impl ViscosityLaw {
    /// Giordano et al. (2008)'s (A, B, C) of the melt, or the key and what is wrong.
    fn vft(&self) -> Result<(f64, f64, f64), (&'static str, String, String)> {
        let oxides = match (self.melt, self.composition_wt_pct) {
            (Some(m), None) => m.oxides(),
            (None, Some(o)) => o,
            (Some(m), Some(_)) => {
                return Err(("melt", format!("{m:?}"), "set melt or composition_wt_pct, not both".into()));
            }
            (None, None) => {
                return Err((
                    "melt",
                    "none".into(),
                    "model = \"giordano2008\" needs melt or composition_wt_pct".into(),
                ));
            }
        };
        oxides.giordano2008().map_err(|m| ("composition_wt_pct", format!("{oxides:?}"), m))
    }

    /// (gamma, q, y) after the preset and overrides, or the missing key.
    fn law(&self) -> Result<(f32, f32, f32), &'static str> {
        let base = self.preset.map(ViscosityPreset::parameters);
        let gamma = self.gamma.or(base.map(|b| b.0)).ok_or("gamma")?;
        let q = self.q.or(base.map(|b| b.1)).ok_or("q")?;
        let y = self.y.or(base.map(|b| b.2)).ok_or("y")?;
        Ok((gamma, q, y))
    }
}

#[typetag::serde(name = "viscosity_law")]
impl Stage for ViscosityLaw {
    fn accesses(&self) -> Vec<Access> {
        let mut v = vec![Access::write(Phase::Lava, attrs::VISCOSITY)];
        if self.model != ViscosityModel::Constant {
            v.push(Access::read(Phase::Lava, attrs::TEMPERATURE));
        }
        v
    }

    fn validate(&self, _scene: &SceneConfig) -> Vec<ParamProblem> {
        let mut p = Vec::new();
        let mut bad = |ok: bool, key: &'static str, value: String, message: &str| {
            if !ok {
                p.push(ParamProblem { key, value, message: message.into() });
            }
        };
        match self.model {
            ViscosityModel::Seeton => match self.law() {
                Err(key) => bad(false, key, "none".into(), "needed by model = \"seeton\" (or set a preset)"),
                Ok((g, q, y)) => {
                    bad(g.is_finite() && (0.0..1.0).contains(&g), "gamma", g.to_string(), "must be in [0, 1)");
                    bad(q.is_finite(), "q", q.to_string(), "must be finite");
                    bad(y.is_finite() && y > 0.0, "y", y.to_string(), "must be > 0 (viscosity falls as T rises)");
                }
            },
            ViscosityModel::Giordano2008 => {
                if let Err((key, value, message)) = self.vft() {
                    bad(false, key, value, &message);
                }
            }
            ViscosityModel::Constant => {
                let mu = self.viscosity_pa_s;
                bad(
                    mu.is_some_and(|m| m.is_finite() && m >= 0.0),
                    "viscosity_pa_s",
                    mu.map_or("none".into(), |m| m.to_string()),
                    "model = \"constant\" needs a viscosity >= 0 Pa*s",
                );
            }
        }
        bad(
            self.min_pa_s.is_finite() && self.min_pa_s >= 0.0 && self.min_pa_s <= self.max_pa_s,
            "min_pa_s",
            self.min_pa_s.to_string(),
            "must be >= 0 and <= max_pa_s",
        );
        bad(self.max_pa_s.is_finite(), "max_pa_s", self.max_pa_s.to_string(), "must be finite");
        p
    }

    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        let lava = ctx.store.phase_mut(Phase::Lava);
        let n = lava.len();
        let (lo, hi) = (self.min_pa_s, self.max_pa_s);
        // One pass: the viscosity, its sum and maximum, and the first bad temperature.
        let (sum, max, bad) = match self.model {
            ViscosityModel::Constant => {
                let mu = self.viscosity_pa_s.unwrap_or(0.0);
                lava.f32_mut(attrs::VISCOSITY.name)?.fill(mu);
                (f64::from(mu) * n as f64, mu, None)
            }
            ViscosityModel::Giordano2008 => {
                let (a, b, c) =
                    self.vft().map_err(|(k, _, m)| StageError::Failed(format!("viscosity_law: {k}: {m}")))?;
                let abc = (a as f32, b as f32, c as f32);
                fill(lava, |t| vft(t, abc, lo, hi))?
            }
            ViscosityModel::Seeton => {
                let (g, q, y) = self.law().map_err(|k| StageError::Failed(format!("viscosity_law: no `{k}`")))?;
                let table = self.table.get_or_insert_with(|| SeetonTable::new(g, q, y, lo, hi));
                fill(lava, |t| table.eval(t))?
            }
        };
        if let Some(i) = bad {
            let t = lava.f32(attrs::TEMPERATURE.name)?[i];
            return Err(StageError::Failed(format!(
                "lava particle {i} has temperature {t} K; the viscosity law needs T > 0 K"
            )));
        }
        let mean = sum / n.max(1) as f64;
        Ok(StageReport::default().counter("viscosity_mean_pa_s", mean).counter("viscosity_max_pa_s", f64::from(max)))
    }
}

volcano_core::inventory::submit! {
    StageInfo {
        type_name: "viscosity_law",
        table2: Table2Column::None,
        summary: "dynamic viscosity from temperature, Seeton's law (eq 3) or Giordano et al. 2008's melt model, or a constant",
        params: ViscosityLaw::PARAMS,
        example: "preset = \"basalt\"",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The basalt preset reproduces the data it was fitted to (Etna 2003 anhydrous melt, modified VFT) within
    /// 1.5 %, and the artistic one its two design points within 2 %.
    #[test]
    fn presets_reproduce_their_data() {
        let (g, q, y) = ViscosityPreset::Basalt.parameters();
        for (t_c, mu) in [(1200.0f32, 400.0f32), (1150.0, 750.0), (1100.0, 1600.0)] {
            let got = seeton(t_c + 273.15, g, q, y);
            assert!((got / mu - 1.0).abs() < 0.015, "basalt at {t_c} C: {got} Pa*s vs {mu}");
        }
        let (g, q, y) = ViscosityPreset::Artistic.parameters();
        for (t, mu) in [(1400.0f32, 10.0f32), (1000.0, 1e4)] {
            let got = seeton(t, g, q, y);
            assert!((got / mu - 1.0).abs() < 0.02, "artistic at {t} K: {got} Pa*s vs {mu}");
        }
    }

    /// Eq 3 inverted: the computed mu satisfies log10(log10(mu + gamma)) = q - y log10 T, and falls as T rises.
    #[test]
    fn law_satisfies_eq_3_and_is_monotone() {
        let (g, q, y) = (0.7, 9.7866, 2.958);
        let mut last = f32::INFINITY;
        for t in (1100..1800).step_by(50) {
            let t = t as f32;
            let mu = seeton(t, g, q, y);
            let lhs = f64::from(mu + g).log10().log10();
            let rhs = f64::from(q) - f64::from(y) * f64::from(t).log10();
            assert!((lhs - rhs).abs() < 1e-4, "eq 3 at {t} K: {lhs} vs {rhs}");
            assert!(mu < last, "mu must fall as T rises: {mu} at {t} K after {last}");
            last = mu;
        }
    }

    /// The table agrees with the law (in f64) and its clamp within 1e-5 over its range; beyond it the f32 law
    /// takes over, within 3e-5.
    #[test]
    fn the_table_takes_any_temperature() {
        let table = SeetonTable::new(0.0, 1.5, 0.4, 1e-3, 1e7);
        for t in [0.0, -1.0, 1e30, f32::MAX, f32::INFINITY] {
            let _ = table.eval(t);
        }
    }

    #[test]
    fn table_matches_the_law() {
        for preset in [ViscosityPreset::Basalt, ViscosityPreset::Artistic] {
            let (g, q, y) = preset.parameters();
            let table = SeetonTable::new(g, q, y, 1e-3, 1e7);
            let (mut inside, mut beyond) = (0.0f64, 0.0f64);
            for k in 0..20000 {
                let t = 600.0 + 0.2137 * k as f32;
                let exact = seeton_f64(f64::from(t), f64::from(g), f64::from(q), f64::from(y)).clamp(1e-3, 1e7);
                let err = (f64::from(table.eval(t)) / exact - 1.0).abs();
                if t < 3.0 * table.t0 - 1.0 { inside = inside.max(err) } else { beyond = beyond.max(err) }
            }
            assert!(inside < 1e-5 && beyond < 3e-5, "{preset:?}: table off the law by {inside:e}, beyond {beyond:e}");
        }
    }

    /// Giordano et al. (2008) for the anhydrous N-MORB of Gale et al. (2013), against the model's equations
    /// evaluated by hand (an independent script in f64 from the paper's coefficients and the oxides' molar
    /// masses): B = 5393.94 K, C = 616.207 K, so 55.51 Pa*s at 1200 C; with 1 wt% water B = 5505.50 K,
    /// C = 489.009 K and 11.07 Pa*s (water depolymerises the melt: five times more fluid). Within 1e-6 of B and
    /// C, 1e-4 of mu (the law runs in f32). And Seeton's `basalt` preset (Etna 2003) is 4.2-7.2 times the
    /// N-MORB at 1100-1200 C, the 4-7x of the issue that asked for this model.
    #[test]
    fn giordano_2008_for_mid_ocean_ridge_basalt() {
        let dry = Melt::NMorb.oxides();
        let (a, b, c) = dry.giordano2008().expect("n_morb");
        assert_eq!(a, -4.55);
        assert!((b / 5393.935681 - 1.0).abs() < 1e-6 && (c / 616.207039 - 1.0).abs() < 1e-6, "B {b} K, C {c} K");
        let mu = vft(1473.15, (a as f32, b as f32, c as f32), 1e-3, 1e7);
        assert!((f64::from(mu) / 55.512769 - 1.0).abs() < 1e-4, "N-MORB at 1200 C: {mu} Pa*s");
        let wet = Oxides { h2o: 1.0, ..dry };
        let (a, b, c) = wet.giordano2008().expect("wet");
        assert!((b / 5505.499270 - 1.0).abs() < 1e-6 && (c / 489.008949 - 1.0).abs() < 1e-6, "B {b} K, C {c} K");
        let mu_wet = vft(1473.15, (a as f32, b as f32, c as f32), 1e-3, 1e7);
        assert!((f64::from(mu_wet) / 11.071786 - 1.0).abs() < 1e-4, "wet N-MORB at 1200 C: {mu_wet} Pa*s");
        let (g, q, y) = ViscosityPreset::Basalt.parameters();
        let (a, b, c) = dry.giordano2008().expect("n_morb");
        let ratios: Vec<f32> = [1100.0f32, 1150.0, 1200.0]
            .iter()
            .map(|t| seeton(t + 273.15, g, q, y) / vft(t + 273.15, (a as f32, b as f32, c as f32), 1e-3, 1e7))
            .collect();
        assert!(ratios.iter().all(|r| (4.0..7.5).contains(r)), "basalt / N-MORB: {ratios:?}");
        assert!(ratios.windows(2).all(|w| w[1] > w[0]), "the preset falls more slowly with T: {ratios:?}");
        // Below C the melt is a glass: the upper clamp, never NaN.
        assert_eq!(vft(500.0, (a as f32, b as f32, c as f32), 1e-3, 1e7), 1e7);
    }

    #[test]
    fn missing_parameters_and_bad_values_are_named() {
        let s = crate::test_support::unit_scene("");
        let law: ViscosityLaw = toml::from_str("q = 1.0").expect("parse");
        assert_eq!(law.validate(&s)[0].key, "gamma");
        let law: ViscosityLaw = toml::from_str("preset = \"basalt\"\ny = -1.0").expect("parse");
        assert_eq!(law.validate(&s)[0].key, "y");
        let law: ViscosityLaw = toml::from_str("model = \"constant\"").expect("parse");
        assert_eq!(law.validate(&s)[0].key, "viscosity_pa_s");
        let law: ViscosityLaw =
            toml::from_str("preset = \"artistic\"\nmin_pa_s = 10.0\nmax_pa_s = 1.0").expect("parse");
        assert_eq!(law.validate(&s)[0].key, "min_pa_s");
        let law: ViscosityLaw = toml::from_str("model = \"giordano2008\"").expect("parse");
        assert_eq!(law.validate(&s)[0].key, "melt");
        let law: ViscosityLaw =
            toml::from_str("model = \"giordano2008\"\ncomposition_wt_pct = { sio2 = 50.0, mgo = -1.0 }")
                .expect("parse");
        let p = law.validate(&s);
        assert!(p[0].key == "composition_wt_pct" && p[0].message.contains("-1"), "{p:?}");
        let law: ViscosityLaw =
            toml::from_str("model = \"giordano2008\"\nmelt = \"n_morb\"\ncomposition_wt_pct = { sio2 = 50.0 }")
                .expect("parse");
        assert_eq!(law.validate(&s)[0].key, "melt");
        assert!(toml::from_str::<ViscosityLaw>("composition_wt_pct = { sio3 = 50.0 }").is_err(), "unknown oxide");
    }
}
