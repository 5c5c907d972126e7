//! `volcano compare`: frame statistics of several finished runs over time, side by side: a chart (PNG and SVG,
//! one panel per statistic, one line per run) and a CSV of the same numbers. The slope and CASA experiments'
//! comparisons in the README are made with it.

use std::path::{Path, PathBuf};

use serde_json::Value;
use thiserror::Error;
use volcano_io::charts::{ChartError, RunSeries, time_series};
use volcano_io::run_log::{LogError, TOPIC_STATS, inspect, read_json};

#[derive(Debug, Error)]
pub enum CompareError {
    #[error(transparent)]
    Log(#[from] LogError),
    #[error(transparent)]
    Chart(#[from] ChartError),
    #[error("{log}: no frame statistic `{key}`; its statistics are: {known}")]
    UnknownStat { log: PathBuf, key: String, known: String },
    #[error("writing {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("name at least one run log and one --stat")]
    Nothing,
    #[error("{labels} --label for {logs} run logs: give one per log, in their order, or none")]
    Labels { labels: usize, logs: usize },
}

/// A statistic of one frame: a dotted path (`mean_speed_m_s.lava`, `extra.front_m`), or a bare name found at
/// the top level or among the stage statistics (`extra`). Maps of one entry (a per-phase value in a lava-only
/// scene) give that entry.
pub fn stat_value(frame: &Value, key: &str) -> Option<f64> {
    let found = if key.contains('.') {
        key.split('.').try_fold(frame, |v, k| v.get(k))
    } else {
        frame.get(key).or_else(|| frame.get("extra").and_then(|e| e.get(key)))
    }?;
    match found {
        Value::Object(m) if m.len() == 1 => m.values().next().and_then(Value::as_f64),
        v => v.as_f64(),
    }
}

/// The names a frame offers, for the error message.
fn known_stats(frame: &Value) -> String {
    let mut names = Vec::new();
    if let Value::Object(m) = frame {
        for (k, v) in m {
            match v {
                Value::Object(inner) if k == "extra" => names.extend(inner.keys().cloned()),
                Value::Object(inner) => names.extend(inner.keys().map(|i| format!("{k}.{i}"))),
                Value::Number(_) => names.push(k.clone()),
                _ => {}
            }
        }
    }
    names.join(", ")
}

/// The run's label: its pipeline file's stem, else its folder's name.
fn label(log: &Path) -> String {
    let from_meta = inspect(log).ok().and_then(|i| i.metadata.get("pipeline_file").cloned());
    from_meta
        .as_deref()
        .and_then(|f| Path::new(f).file_stem().map(|s| s.to_string_lossy().into_owned()))
        .or_else(|| log.parent().and_then(|p| p.file_name()).map(|s| s.to_string_lossy().into_owned()))
        .unwrap_or_else(|| log.display().to_string())
}

/// The runs' labels: `given` (one per log), else each pipeline file's stem, with the run's folder added where two
/// runs would share a label (runs of one file: `eruption (out/a)`).
fn labels(logs: &[PathBuf], given: &[String]) -> Result<Vec<String>, CompareError> {
    if !given.is_empty() {
        if given.len() != logs.len() {
            return Err(CompareError::Labels { labels: given.len(), logs: logs.len() });
        }
        return Ok(given.to_vec());
    }
    let names: Vec<String> = logs.iter().map(|l| label(l)).collect();
    Ok(names
        .iter()
        .zip(logs)
        .map(|(n, log)| {
            if names.iter().filter(|m| *m == n).count() > 1 {
                let dir = log.parent().map_or_else(|| log.display().to_string(), |d| d.display().to_string());
                format!("{n} ({dir})")
            } else {
                n.clone()
            }
        })
        .collect())
}

/// Reads `stats` from every log and writes `<stem>.png`, `<stem>.svg` and `<stem>.csv`; returns their paths.
/// `names` labels the runs in order (empty: their pipeline files', see [`labels`]).
pub fn compare(
    logs: &[PathBuf],
    names: &[String],
    stats: &[String],
    stem: &Path,
    title: &str,
) -> Result<Vec<PathBuf>, CompareError> {
    if logs.is_empty() || stats.is_empty() {
        return Err(CompareError::Nothing);
    }
    let names = labels(logs, names)?;
    let mut runs = Vec::new();
    let mut csv = String::from("run,time_s,stat,value\n");
    for (log, name) in logs.iter().zip(names) {
        let frames = read_json(log, TOPIC_STATS)?;
        let mut panels = Vec::new();
        for key in stats {
            let pts: Vec<(f64, f64)> =
                frames.iter().filter_map(|f| Some((f.get("time_s")?.as_f64()?, stat_value(f, key)?))).collect();
            if pts.is_empty() {
                return Err(CompareError::UnknownStat {
                    log: log.clone(),
                    key: key.clone(),
                    known: frames.last().map(known_stats).unwrap_or_else(|| "(no frames)".into()),
                });
            }
            let field =
                if name.contains([',', '"']) { format!("\"{}\"", name.replace('"', "\"\"")) } else { name.clone() };
            for (t, v) in &pts {
                csv += &format!("{field},{t},{key},{v}\n");
            }
            panels.push(pts);
        }
        runs.push(RunSeries { label: name, panels });
    }
    if let Some(dir) = stem.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| CompareError::Io { path: dir.into(), source })?;
    }
    let mut out = time_series(&runs, stats, title, stem)?;
    let csv_path = stem.with_extension("csv");
    std::fs::write(&csv_path, csv).map_err(|source| CompareError::Io { path: csv_path.clone(), source })?;
    out.push(csv_path);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_by_name_path_and_single_entry_map() {
        let f: Value = serde_json::json!({
            "time_s": 1.0,
            "max_speed_m_s": 2.5,
            "mean_speed_m_s": {"lava": 0.5},
            "counts": {"lava": 10, "boundary": 4},
            "extra": {"front_m": 1.25}
        });
        assert_eq!(stat_value(&f, "max_speed_m_s"), Some(2.5));
        assert_eq!(stat_value(&f, "front_m"), Some(1.25));
        assert_eq!(stat_value(&f, "mean_speed_m_s"), Some(0.5));
        assert_eq!(stat_value(&f, "counts.boundary"), Some(4.0));
        assert_eq!(stat_value(&f, "counts"), None, "two entries: name one");
        assert_eq!(stat_value(&f, "nothing"), None);
        let known = known_stats(&f);
        assert!(known.contains("front_m") && known.contains("counts.lava") && known.contains("max_speed_m_s"));
    }

    /// Given labels are taken in order, and a count that does not match the logs is an error (runs of one
    /// file told apart by their folders: `tests/cli.rs`).
    #[test]
    fn labels_are_taken_in_order() {
        let logs = [PathBuf::from("out/a/run.mcap"), PathBuf::from("out/b/run.mcap")];
        let given = ["coupled".to_string(), "split".to_string()];
        assert_eq!(labels(&logs, &given).expect("labels"), given);
        let e = labels(&logs, &given[..1]).expect_err("one label for two logs").to_string();
        assert!(e.contains("1 --label for 2 run logs"), "{e}");
    }
}
