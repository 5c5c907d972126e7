//! Parameter sweeps: a `[sweep]` table in a pipeline file (or `--set` on the command line) names keys and the
//! values to try; every combination becomes its own pipeline text, built from the base file by overriding
//! those keys and nothing else.
//!
//! Keys:
//! * `solver`: the `type` of the pressure solver (the stage named `solver`, or else the stage that writes
//!   `lava.pressure`). Parameters the new type does not take are dropped (and reported), so one base file
//!   serves WCSPH, PCISPH and DFSPH;
//! * `dt`: a fixed time step, s (`scene.time_step = { policy = "fixed", dt_s = ... }`);
//! * `scene.KEY` (dotted for nested tables, e.g. `scene.time_step.cfl`): a scene key;
//! * `STAGE.KEY`: a parameter of the stage with that name, or else of every stage of that type. A key whose stage
//!   is absent in a combination (`wcsph.stiffness_pa` when the solver is DFSPH) does not apply there, and
//!   combinations that come out the same are run once.
//!
//! Other keys of `[sweep]`: `reference` (a table of settings: the run the front positions are compared with;
//! default the first combination), `max_density_error` and `mean_density_error` (a run is unstable when the
//! largest compression of any particle in a step, or the mean compression of a step, exceeds them; defaults
//! 0.5 and 0.01: single particles at an impact compress far more than the fluid does), `check_escape` (a run that loses particles out of the boundary's bounding box is
//! unstable; default true), `refine_dt` (bisection steps between the largest stable and the smallest unstable
//! `dt` of each group; default 0), `reference_curve` (a CSV file, relative to the pipeline file: the front
//! positions are compared with it instead of with a reference run; see [`ReferenceCurve`]).

use std::collections::BTreeSet;

use toml::de::DeTable;
use volcano_core::stage::Target;
use volcano_core::stage::{stage_info, stage_infos};
use volcano_core::{Mode, Phase, attrs};

use crate::pipeline_file::{ErrorKind, PipelineFileError};

/// Keys of `[sweep]` that are settings of the sweep itself, not swept keys.
const OPTIONS: [&str; 6] =
    ["reference", "max_density_error", "mean_density_error", "check_escape", "refine_dt", "reference_curve"];

/// One swept key and the values to try.
#[derive(Debug, Clone, PartialEq)]
pub struct Axis {
    pub key: String,
    pub values: Vec<toml::Value>,
}

/// What to sweep and how to judge the runs.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepSpec {
    pub axes: Vec<Axis>,
    /// Settings of the reference run (empty: the first combination).
    pub reference: Vec<(String, toml::Value)>,
    /// Bound on the largest compression of any particle in any step.
    pub max_density_error: f64,
    /// Bound on the mean compression of any step.
    pub mean_density_error: f64,
    pub check_escape: bool,
    pub refine_dt: u32,
    /// A curve the fronts are compared with (a file, relative to the pipeline file), instead of a reference run.
    pub reference_curve: Option<String>,
}

/// A reference curve from a CSV file: an experiment or an analytic solution of a statistic over time. The first
/// line that is not a comment (`#`, for the source) names the columns, `time_s` and the statistic with its unit,
/// as the runs log it (e.g. `time_s,front_x_m`); every further line holds two numbers, times increasing. At most
/// 1e6 points.
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceCurve {
    /// The statistic's name (the second column).
    pub stat: String,
    pub points: Vec<(f64, f64)>,
}

impl ReferenceCurve {
    /// Parses the text of `file`; errors name the file and the line.
    pub fn parse(file: &str, text: &str) -> Result<Self, String> {
        let mut lines =
            text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'));
        let (hl, header) = lines.next().ok_or_else(|| format!("{file}: no header line (time_s,<statistic>)"))?;
        let cols: Vec<&str> = header.split(',').map(str::trim).collect();
        if cols.len() != 2 || cols[0] != "time_s" || cols[1].is_empty() {
            return Err(format!("{file}:{}: the header must be `time_s,<statistic>`, got `{header}`", hl + 1));
        }
        let mut points: Vec<(f64, f64)> = Vec::new();
        for (i, line) in lines {
            let v: Vec<Option<f64>> = line.split(',').map(|c| c.trim().parse::<f64>().ok()).collect();
            let (Some(Some(t)), Some(Some(x)), 2) = (v.first(), v.get(1), v.len()) else {
                return Err(format!("{file}:{}: expected two numbers, got `{line}`", i + 1));
            };
            if !(t.is_finite() && x.is_finite()) || points.last().is_some_and(|p| *t <= p.0) {
                return Err(format!("{file}:{}: times must be finite and increasing, got `{line}`", i + 1));
            }
            if points.len() >= 1_000_000 {
                return Err(format!("{file}: more than 1e6 points"));
            }
            points.push((*t, *x));
        }
        if points.len() < 2 {
            return Err(format!("{file}: a curve needs at least two points"));
        }
        Ok(ReferenceCurve { stat: cols[1].to_string(), points })
    }

    /// The curve at time t (linear between points), or None outside its time range.
    pub fn at(&self, t: f64) -> Option<f64> {
        let k = self.points.partition_point(|p| p.0 < t);
        let (first, last) = (self.points[0], self.points[self.points.len() - 1]);
        if t < first.0 || t > last.0 {
            return None;
        }
        if k == 0 {
            return Some(first.1);
        }
        let ((t0, x0), (t1, x1)) = (self.points[k - 1], self.points[k.min(self.points.len() - 1)]);
        Some(if t1 > t0 { x0 + (t - t0) / (t1 - t0) * (x1 - x0) } else { x1 })
    }
}

/// One configuration of a sweep, ready to run.
#[derive(Debug, Clone, PartialEq)]
pub struct Combination {
    /// `solver=dfsph dt=0.002` (the settings that apply).
    pub label: String,
    /// The settings that apply, in axis order.
    pub settings: Vec<(String, toml::Value)>,
    /// The pipeline text.
    pub text: String,
    /// What applying the settings changed besides them (dropped parameters).
    pub notes: Vec<String>,
}

impl Combination {
    /// The value of a setting, as shown in labels and tables.
    pub fn value(&self, key: &str) -> Option<String> {
        self.settings.iter().find(|(k, _)| k == key).map(|(_, v)| show(v))
    }

    /// A folder name for the combination's run (letters, digits, `-`, `_`, `.`, `=`).
    pub fn folder(&self) -> String {
        let s: String =
            self.label.chars().map(|c| if c.is_ascii_alphanumeric() || "-_.=".contains(c) { c } else { '_' }).collect();
        // Never `.` or `..` (a label always holds `=`, but the folder must stay inside the sweep's whatever it is).
        if s.bytes().all(|b| b == b'.') { "base".into() } else { s }
    }
}

/// A value as text: strings without quotes.
pub fn show(v: &toml::Value) -> String {
    match v {
        toml::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// Parses a `--set KEY=V1,V2,...` argument. Values are TOML (numbers, booleans, quoted strings); bare words are
/// strings.
pub fn parse_set(arg: &str) -> Result<Axis, String> {
    let (key, values) = arg.split_once('=').ok_or_else(|| format!("--set {arg}: expected KEY=VALUE[,VALUE...]"))?;
    let key = key.trim();
    if key.is_empty() || OPTIONS.contains(&key) {
        return Err(format!("--set {arg}: `{key}` is not a key to sweep"));
    }
    let values: Vec<toml::Value> = values.split(',').map(|v| parse_value(v.trim())).collect();
    if values.iter().any(|v| matches!(v, toml::Value::String(s) if s.is_empty())) {
        return Err(format!("--set {arg}: an empty value"));
    }
    Ok(Axis { key: key.to_string(), values })
}

/// One `--set KEY=VALUE` of `volcano run`: a single value (arrays and inline tables as TOML, `[0.0, 1.0]`).
pub fn parse_setting(arg: &str) -> Result<(String, toml::Value), String> {
    let (key, value) = arg.split_once('=').ok_or_else(|| format!("--set {arg}: expected KEY=VALUE"))?;
    let (key, value) = (key.trim(), value.trim());
    if key.is_empty() || OPTIONS.contains(&key) {
        return Err(format!("--set {arg}: `{key}` is not a pipeline key"));
    }
    if value.is_empty() {
        return Err(format!("--set {arg}: an empty value"));
    }
    Ok((key.to_string(), parse_value(value)))
}

fn parse_value(text: &str) -> toml::Value {
    toml::from_str::<toml::Table>(&format!("v = {text}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(text.to_string()))
}

/// The sweep a pipeline file declares in `[sweep]`, with the command line's `--set` axes added (a key given on
/// both replaces the file's values). Errors name the file, line and key.
pub fn sweep_spec(file: &str, text: &str, cli: Vec<Axis>) -> Result<SweepSpec, PipelineFileError> {
    let err = |span: Option<std::ops::Range<usize>>, kind: ErrorKind| {
        let (line, column) = span.map_or((0, 0), |s| {
            let before = &text[..s.start.min(text.len())];
            (before.matches('\n').count() + 1, before.rfind('\n').map_or(before.len(), |p| before.len() - p - 1) + 1)
        });
        PipelineFileError { file: file.to_string(), line, column, section: Some("sweep".into()), kind }
    };
    let doc = DeTable::parse(text).map_err(|e| err(e.span(), ErrorKind::Syntax(e.message().trim().to_string())))?;
    let mut spec = SweepSpec {
        axes: Vec::new(),
        reference: Vec::new(),
        max_density_error: 0.5,
        mean_density_error: 0.01,
        check_escape: true,
        refine_dt: 0,
        reference_curve: None,
    };
    let table: toml::Table = toml::from_str(text).map_err(|e| err(e.span(), ErrorKind::Syntax(e.message().into())))?;
    if let Some(sweep) = table.get("sweep") {
        let spans = doc.get_ref().get("sweep").and_then(|v| v.get_ref().as_table());
        let span_of = |key: &str| spans.and_then(|t| t.iter().find(|(k, _)| k.get_ref() == key).map(|(k, _)| k.span()));
        let toml::Value::Table(sweep) = sweep else {
            return Err(err(span_of(""), ErrorKind::InvalidValue { message: "`sweep` must be a table".into() }));
        };
        for (key, value) in sweep {
            let bad = |message: String| {
                err(span_of(key), ErrorKind::OutOfRange { key: key.clone(), value: value.to_string(), message })
            };
            match (key.as_str(), value) {
                ("reference", toml::Value::Table(t)) => {
                    spec.reference = t.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
                }
                ("max_density_error" | "mean_density_error", v) => {
                    match v.as_float().or_else(|| v.as_integer().map(|i| i as f64)) {
                        Some(x) if x > 0.0 && x.is_finite() => {
                            *if key == "max_density_error" {
                                &mut spec.max_density_error
                            } else {
                                &mut spec.mean_density_error
                            } = x
                        }
                        _ => return Err(bad("must be a number > 0".into())),
                    }
                }
                ("check_escape", toml::Value::Boolean(b)) => spec.check_escape = *b,
                ("reference_curve", toml::Value::String(f)) if !f.is_empty() => spec.reference_curve = Some(f.clone()),
                ("refine_dt", toml::Value::Integer(n)) if (0..=10).contains(n) => spec.refine_dt = *n as u32,
                (k, _) if OPTIONS.contains(&k) => {
                    return Err(bad(match k {
                        "reference" => "must be a table of settings, e.g. { solver = \"wcsph\", dt = 1e-4 }".into(),
                        "check_escape" => "must be true or false".into(),
                        "reference_curve" => "must be the path of a CSV file (time_s,<statistic>)".into(),
                        _ => "must be an integer in 0..=10".into(),
                    }));
                }
                (_, toml::Value::Array(values)) if !values.is_empty() => {
                    spec.axes.push(Axis { key: key.clone(), values: values.clone() });
                }
                _ => return Err(bad("a swept key takes a non-empty list of values".into())),
            }
        }
    }
    for axis in cli {
        match spec.axes.iter_mut().find(|a| a.key == axis.key) {
            Some(a) => *a = axis,
            None => spec.axes.push(axis),
        }
    }
    Ok(spec)
}

/// The index of the stage a setting's prefix names: by `name`, else every stage of that `type`.
fn stages_named(stages: &[toml::Value], who: &str) -> Vec<usize> {
    let name_of = |t: &toml::Value| {
        t.get("name").and_then(|v| v.as_str()).or_else(|| t.get("type").and_then(|v| v.as_str())).map(str::to_string)
    };
    let by_name: Vec<usize> = (0..stages.len()).filter(|&i| name_of(&stages[i]).as_deref() == Some(who)).collect();
    if !by_name.is_empty() {
        return by_name;
    }
    (0..stages.len()).filter(|&i| stages[i].get("type").and_then(|v| v.as_str()) == Some(who)).collect()
}

/// Whether a stage type writes the lava pressure (a pressure solver).
fn writes_pressure(ty: &str) -> bool {
    stage_info(ty).and_then(volcano_core::pipeline::example_stage).is_some_and(|s| {
        s.accesses().iter().any(|a| {
            a.mode == Mode::Write
                && matches!(a.target, Target::Attr { phase: Phase::Lava, attr } if attr.name == attrs::PRESSURE.name)
        })
    })
}

/// Applies one setting to a parsed pipeline document. `Ok(false)`: the setting does not apply (its stage is
/// absent). Notes collect parameters dropped by a type change.
fn apply_one(doc: &mut toml::Table, key: &str, value: &toml::Value, notes: &mut Vec<String>) -> Result<bool, String> {
    let stages = || -> Vec<toml::Value> { doc.get("stage").and_then(|v| v.as_array()).cloned().unwrap_or_default() };
    match key {
        "solver" => {
            let ty = value.as_str().ok_or_else(|| format!("solver = {value}: must be a stage type name"))?;
            let info = stage_info(ty).ok_or_else(|| {
                let known: Vec<&str> =
                    stage_infos().iter().filter(|i| writes_pressure(i.type_name)).map(|i| i.type_name).collect();
                format!("solver = \"{ty}\": no such stage type (pressure solvers: {})", known.join(", "))
            })?;
            let list = stages();
            let mut idx = stages_named(&list, "solver");
            if idx.is_empty() {
                idx = (0..list.len())
                    .filter(|&i| list[i].get("type").and_then(|v| v.as_str()).is_some_and(writes_pressure))
                    .collect();
            }
            let [i] = idx[..] else {
                return Err(format!(
                    "solver: the pipeline has {} pressure solver stages; name the one to swap `solver`",
                    idx.len()
                ));
            };
            let arr = doc.get_mut("stage").and_then(|v| v.as_array_mut()).ok_or("no [[stage]] tables")?;
            let t = arr[i].as_table_mut().ok_or("a [[stage]] entry is not a table")?;
            let accepted: BTreeSet<&str> =
                info.params.iter().map(|p| p.name).chain(["type", "name", "after"]).collect();
            let dropped: Vec<String> = t.keys().filter(|k| !accepted.contains(k.as_str())).cloned().collect();
            for k in &dropped {
                t.remove(k);
                notes.push(format!("{ty} takes no `{k}`: dropped"));
            }
            t.insert("type".into(), toml::Value::String(ty.into()));
            Ok(true)
        }
        "dt" => {
            let dt = value.as_float().or_else(|| value.as_integer().map(|i| i as f64));
            let dt = dt.ok_or_else(|| format!("dt = {value}: must be a number of seconds"))?;
            let scene = doc.get_mut("scene").and_then(|v| v.as_table_mut()).ok_or("no [scene] table")?;
            let mut ts = toml::Table::new();
            ts.insert("policy".into(), "fixed".into());
            ts.insert("dt_s".into(), toml::Value::Float(dt));
            scene.insert("time_step".into(), toml::Value::Table(ts));
            Ok(true)
        }
        _ => {
            let (who, rest) =
                key.split_once('.').ok_or_else(|| format!("`{key}`: expected solver, dt, scene.KEY or STAGE.KEY"))?;
            let path: Vec<&str> = rest.split('.').collect();
            // A stage whose type does not take the parameter is not a target (`solver.stiffness_pa` applies while
            // the solver is WCSPH only); `expand` reports a key that applies nowhere.
            let list = stages();
            let accepts = |i: &usize| {
                let ty = list[*i].get("type").and_then(|v| v.as_str()).unwrap_or("");
                stage_info(ty).is_some_and(|info| info.params.iter().any(|p| p.name == path[0]))
            };
            let targets: Vec<usize> = if who == "scene" {
                vec![usize::MAX]
            } else {
                stages_named(&list, who).into_iter().filter(accepts).collect()
            };
            if targets.is_empty() {
                return Ok(false);
            }
            for i in targets {
                let mut t = if i == usize::MAX {
                    doc.get_mut("scene").and_then(|v| v.as_table_mut()).ok_or("no [scene] table")?
                } else {
                    doc.get_mut("stage")
                        .and_then(|v| v.as_array_mut())
                        .and_then(|a| a[i].as_table_mut())
                        .ok_or("a [[stage]] entry is not a table")?
                };
                for p in &path[..path.len() - 1] {
                    t = t
                        .entry(p.to_string())
                        .or_insert_with(|| toml::Value::Table(toml::Table::new()))
                        .as_table_mut()
                        .ok_or_else(|| format!("`{key}`: `{p}` is not a table"))?;
                }
                t.insert(path[path.len() - 1].to_string(), value.clone());
            }
            Ok(true)
        }
    }
}

/// The combination of the base file with `settings` applied (`solver` first); its label and settings are those
/// that apply.
pub fn combination(base: &str, settings: &[(String, toml::Value)]) -> Result<Combination, String> {
    let mut doc: toml::Table = toml::from_str(base).map_err(|e| e.message().to_string())?;
    doc.remove("sweep");
    let mut ordered: Vec<&(String, toml::Value)> = settings.iter().filter(|(k, _)| k == "solver").collect();
    ordered.extend(settings.iter().filter(|(k, _)| k != "solver"));
    let mut applied = Vec::new();
    let mut notes = Vec::new();
    for (k, v) in ordered {
        if apply_one(&mut doc, k, v, &mut notes)? {
            applied.push((k.clone(), v.clone()));
        }
    }
    // Keep the axis order in labels.
    applied.sort_by_key(|(k, _)| settings.iter().position(|(s, _)| s == k));
    let text = toml::to_string(&doc).map_err(|e| e.to_string())?;
    let label = applied.iter().map(|(k, v)| format!("{k}={}", show(v))).collect::<Vec<_>>().join(" ");
    Ok(Combination { label, settings: applied, text, notes })
}

/// Every combination of the axes (the cartesian product in axis order, the last axis fastest), each once:
/// combinations whose pipeline text comes out the same are merged.
pub fn expand(base: &str, spec: &SweepSpec) -> Result<Vec<Combination>, String> {
    let mut out: Vec<Combination> = Vec::new();
    let total: usize = spec.axes.iter().map(|a| a.values.len()).product();
    for n in 0..total {
        let mut rem = n;
        let mut settings = Vec::with_capacity(spec.axes.len());
        for a in spec.axes.iter().rev() {
            settings.push((a.key.clone(), a.values[rem % a.values.len()].clone()));
            rem /= a.values.len();
        }
        settings.reverse();
        let c = combination(base, &settings).map_err(|e| {
            let label = settings.iter().map(|(k, v)| format!("{k}={}", show(v))).collect::<Vec<_>>().join(" ");
            format!("sweep combination `{label}`: {e}")
        })?;
        if !out.iter().any(|o| o.text == c.text) {
            out.push(c);
        }
    }
    for a in &spec.axes {
        if !out.iter().any(|c| c.settings.iter().any(|(k, _)| *k == a.key)) {
            return Err(format!(
                "`{}` applies to no combination: STAGE.KEY must name a stage (by name or type) and one of its \
                 parameters (see `volcano stages`)",
                a.key
            ));
        }
    }
    Ok(out)
}

/// Writes rows as CSV (RFC 4180 quoting where needed).
pub fn write_csv(path: &std::path::Path, header: &[&str], rows: &[Vec<String>]) -> std::io::Result<()> {
    let field = |s: &str| {
        if s.contains([',', '"', '\n']) { format!("\"{}\"", s.replace('"', "\"\"")) } else { s.to_string() }
    };
    let mut text = header.iter().map(|h| field(h)).collect::<Vec<_>>().join(",") + "\n";
    for r in rows {
        text += &(r.iter().map(|c| field(c)).collect::<Vec<_>>().join(",") + "\n");
    }
    std::fs::write(path, text)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A curve with a comment, interpolated linearly inside its time range and absent outside; bad files named
    /// with their line.
    #[test]
    fn reference_curves_parse_and_interpolate() {
        let c = ReferenceCurve::parse("c.csv", "# Ritter\ntime_s, front_x_m\n0.0, 0.5\n0.2, 0.9\n\n0.4, 1.0\n")
            .expect("curve");
        assert_eq!(c.stat, "front_x_m");
        assert_eq!(c.at(0.0), Some(0.5));
        assert!((c.at(0.1).expect("inside") - 0.7).abs() < 1e-12);
        assert!((c.at(0.3).expect("inside") - 0.95).abs() < 1e-12);
        assert_eq!(c.at(0.4), Some(1.0));
        assert_eq!(c.at(0.41), None);
        assert_eq!(c.at(-0.01), None);
        let e = |t: &str| ReferenceCurve::parse("c.csv", t).expect_err("bad");
        assert!(e("t,x\n0,1\n1,2\n").contains("c.csv:1"));
        assert!(e("time_s,x\n0,1\n0,2\n").contains("c.csv:3: times must be finite and increasing"));
        assert!(e("time_s,x\n0,1\n1,2,3\n").contains("c.csv:3: expected two numbers"));
        assert!(e("time_s,x\n0,1\n").contains("at least two points"));
        assert!(e("# only a comment\n").contains("no header"));
    }

    #[test]
    fn set_arguments_parse_numbers_strings_and_booleans() {
        let a = parse_set("dt=0.001,2e-3").expect("dt");
        assert_eq!(a.values, vec![toml::Value::Float(0.001), toml::Value::Float(0.002)]);
        let s = parse_set("solver=wcsph,\"dfsph\"").expect("solver");
        assert_eq!(s.values, vec![toml::Value::String("wcsph".into()), toml::Value::String("dfsph".into())]);
        assert_eq!(parse_set("x.flag=true").expect("flag").values, vec![toml::Value::Boolean(true)]);
        assert!(parse_set("dt").is_err());
        assert!(parse_set("dt=1,").is_err());
        assert!(parse_set("refine_dt=2").is_err());
    }

    #[test]
    fn folder_names_are_safe() {
        let c = Combination {
            label: "solver=dfsph dt=0.002 a/b".into(),
            settings: vec![],
            text: String::new(),
            notes: vec![],
        };
        assert_eq!(c.folder(), "solver=dfsph_dt=0.002_a_b");
    }
}
