//! Charts of sweeps, as PNG and SVG (plotters, pure Rust, with the DejaVu Sans font shipped in `assets/`):
//! speed against accuracy (one labelled point per configuration) and the stability map (stable and unstable
//! time steps per group, with the largest stable one).

use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;
use thiserror::Error;

static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
static REGISTER: Once = Once::new();

/// A chart could not be drawn or written.
#[derive(Debug, Error)]
#[error("chart {path}: {message}")]
pub struct ChartError {
    pub path: PathBuf,
    pub message: String,
}

/// One configuration on the speed-accuracy chart.
#[derive(Debug, Clone)]
pub struct SpeedPoint {
    pub label: String,
    /// Points of one series share a colour (e.g. the solver).
    pub series: String,
    /// Wall-clock seconds per simulated second.
    pub wall_per_sim_s: f64,
    /// Time average of the mean compression, and its maximum over the run (relative, 1).
    pub density_error_mean: f64,
    pub density_error_max: f64,
    /// Largest front-position deviation from the reference run or curve, relative to the domain length along the front's
    /// axis; `None` without a front statistic.
    pub front_deviation: Option<f64>,
}

/// One run on the stability chart.
#[derive(Debug, Clone)]
pub struct StabilityPoint {
    pub group: String,
    pub dt_s: f64,
    pub stable: bool,
}

const COLOURS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(23, 190, 207),
];

fn register_font() {
    REGISTER.call_once(|| {
        // The bytes are the shipped, valid TTF; a failure here would show as missing text, not a crash.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// A log axis range around the positive values, padded; values <= 0 are shown at the floor.
fn log_range(values: impl Iterator<Item = f64>, floor: f64) -> (f64, f64) {
    let v: Vec<f64> = values.filter(|x| x.is_finite() && *x > 0.0).collect();
    let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = v.iter().copied().fold(0.0, f64::max);
    if v.is_empty() {
        return (floor, floor * 100.0);
    }
    let (lo, hi) = if hi / lo < 3.0 { (lo / 2.0, hi * 2.0) } else { (lo / 1.6, hi * 1.6) };
    (lo.max(floor * 0.9), hi.max(floor * 10.0))
}

fn draw_err<E: std::error::Error>(path: &Path) -> impl Fn(E) -> ChartError + '_ {
    move |e| ChartError { path: path.to_path_buf(), message: e.to_string() }
}

/// The series legend every chart here uses: a framed, slightly translucent box.
fn legend<'a, DB: DrawingBackend + 'a, CT: plotters::coord::CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
    position: SeriesLabelPosition,
) -> Result<(), String> {
    chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()
        .map_err(|e| e.to_string())
}

/// A chart that can draw itself on any plotters backend.
trait Drawing {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String>;
}

/// Writes `<stem>.png` and `<stem>.svg` of the drawing.
fn both(stem: &Path, size: (u32, u32), d: &impl Drawing) -> Result<Vec<PathBuf>, ChartError> {
    register_font();
    let png = stem.with_extension("png");
    let svg = stem.with_extension("svg");
    {
        let root = BitMapBackend::new(&png, size).into_drawing_area();
        d.draw(&root).map_err(|message| ChartError { path: png.clone(), message })?;
        root.present().map_err(draw_err(&png))?;
    }
    {
        let root = SVGBackend::new(&svg, size).into_drawing_area();
        d.draw(&root).map_err(|message| ChartError { path: svg.clone(), message })?;
        root.present().map_err(draw_err(&svg))?;
    }
    Ok(vec![png, svg])
}

/// The speed-accuracy chart: three panels (mean density error, max density error, front deviation) against
/// wall time per simulated second, log-log, one labelled point per configuration, coloured by series. `front` is
/// the third panel's caption: what the fronts were compared with.
pub fn speed_accuracy(
    points: &[SpeedPoint],
    title: &str,
    front: &str,
    stem: &Path,
) -> Result<Vec<PathBuf>, ChartError> {
    both(stem, (1800, 640), &SpeedChart { points, title, front })
}

struct SpeedChart<'a> {
    points: &'a [SpeedPoint],
    title: &'a str,
    front: &'a str,
}

type Get = fn(&SpeedPoint) -> Option<f64>;

impl Drawing for SpeedChart<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String> {
        let points = self.points;
        let series: Vec<String> = points.iter().fold(Vec::new(), |mut v, p| {
            if !v.contains(&p.series) {
                v.push(p.series.clone());
            }
            v
        });
        let colour = |s: &str| COLOURS[series.iter().position(|x| x == s).unwrap_or(0) % COLOURS.len()];
        let x_range = log_range(points.iter().map(|p| p.wall_per_sim_s), 1e-3);
        let panels: [(&str, &str, Get); 3] = [
            ("mean density error (time average)", "mean density error", |p| Some(p.density_error_mean)),
            ("max density error", "max density error", |p| Some(p.density_error_max)),
            (self.front, "front deviation / domain length", |p| p.front_deviation),
        ];
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let (top, body) = root.split_vertically(50);
        top.titled(self.title, ("sans-serif", 26)).map_err(|e| e.to_string())?;
        for ((name, axis, get), area) in panels.iter().zip(body.split_evenly((1, 3))) {
            let y_range = log_range(points.iter().filter_map(get), 1e-6);
            let mut chart = ChartBuilder::on(&area)
                .margin(16)
                .x_label_area_size(48)
                .y_label_area_size(72)
                .caption(*name, ("sans-serif", 20))
                .build_cartesian_2d((x_range.0..x_range.1).log_scale(), (y_range.0..y_range.1).log_scale())
                .map_err(|e| e.to_string())?;
            chart
                .configure_mesh()
                .x_desc("wall time per simulated second (s/s)")
                .y_desc(*axis)
                .label_style(("sans-serif", 14))
                .axis_desc_style(("sans-serif", 15))
                .y_label_formatter(&|y| format!("{y:.0e}"))
                .draw()
                .map_err(|e| e.to_string())?;
            for name in &series {
                let c = colour(name);
                let mine: Vec<(usize, &SpeedPoint)> =
                    points.iter().enumerate().filter(|(_, p)| p.series == *name && get(p).is_some()).collect();
                chart
                    .draw_series(mine.iter().map(|&(k, p)| {
                        let y = get(p).unwrap_or(y_range.0).max(y_range.0);
                        // Alternate labels above and below their points, so neighbours overlap less.
                        let dy = if k % 2 == 0 { -16 } else { 6 };
                        EmptyElement::at((p.wall_per_sim_s, y))
                            + Circle::new((0, 0), 6, c.filled())
                            + Text::new(p.label.clone(), (9, dy), ("sans-serif", 13).into_font().color(&BLACK))
                    }))
                    .map_err(|e| e.to_string())?
                    .label(name.as_str())
                    .legend(move |(x, y)| Circle::new((x + 8, y), 6, c.filled()));
            }
            legend(&mut chart, SeriesLabelPosition::LowerLeft)?;
        }
        Ok(())
    }
}

/// The stability chart: per group (a row), every run's time step as a green dot (stable) or a red cross
/// (unstable), log time axis, with the largest stable time step written on the row.
pub fn stability(
    points: &[StabilityPoint],
    largest: &[(String, Option<f64>)],
    title: &str,
    stem: &Path,
) -> Result<Vec<PathBuf>, ChartError> {
    let height = 160 + 70 * largest.len().max(1) as u32;
    both(stem, (1100, height), &StabilityChart { points, largest, title })
}

struct StabilityChart<'a> {
    points: &'a [StabilityPoint],
    largest: &'a [(String, Option<f64>)],
    title: &'a str,
}

impl Drawing for StabilityChart<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String> {
        let groups: Vec<String> = self.largest.iter().map(|(g, _)| g.clone()).collect();
        let n = groups.len().max(1);
        let x_range = log_range(self.points.iter().map(|p| p.dt_s), 1e-7);
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let label_of = |y: &f64| {
            let i = y.round();
            if (y - i).abs() < 1e-6 && i >= 0.0 {
                groups.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        };
        let mut chart = ChartBuilder::on(root)
            .margin(20)
            .caption(self.title, ("sans-serif", 24))
            .x_label_area_size(50)
            .y_label_area_size(260)
            .build_cartesian_2d((x_range.0..x_range.1).log_scale(), -0.5f64..(n as f64 - 0.5))
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .x_desc("time step dt (s)")
            .y_labels(2 * n + 1)
            .y_label_formatter(&label_of)
            .x_label_formatter(&|x| format!("{x:.1e}"))
            .label_style(("sans-serif", 15))
            .axis_desc_style(("sans-serif", 16))
            .disable_y_mesh()
            .draw()
            .map_err(|e| e.to_string())?;
        let green = RGBColor(44, 160, 44);
        let red = RGBColor(214, 39, 40);
        for p in self.points {
            let Some(row) = groups.iter().position(|g| *g == p.group) else { continue };
            let at = (p.dt_s, row as f64);
            if p.stable {
                chart.draw_series(std::iter::once(Circle::new(at, 7, green.filled()))).map_err(|e| e.to_string())?;
            } else {
                chart
                    .draw_series(std::iter::once(Cross::new(at, 7, red.stroke_width(3))))
                    .map_err(|e| e.to_string())?;
            }
        }
        for (row, (_, best)) in self.largest.iter().enumerate() {
            let text = match best {
                Some(dt) => format!("largest stable dt {dt:.2e} s"),
                None => "no stable run".into(),
            };
            let at = (x_range.0 * 1.05, row as f64 + 0.32);
            chart
                .draw_series(std::iter::once(Text::new(text, at, ("sans-serif", 14).into_font().color(&BLACK))))
                .map_err(|e| e.to_string())?;
        }
        Ok(())
    }
}

/// A frame statistic's key as an axis label a person reads: words instead of underscores, the unit its SI
/// suffix names in parentheses (`mean_speed_m_s.lava` -> "mean speed, lava (m/s)", `extra.front_x_m` ->
/// "front x (m)", `lava_states.solid` -> "lava states, solid").
pub fn describe_stat(key: &str) -> String {
    const UNITS: [(&str, &str); 12] = [
        ("_m_s2", "m/s^2"),
        ("_m2_s", "m^2/s"),
        ("_kg_m3", "kg/m^3"),
        ("_m_s", "m/s"),
        ("_pa_s", "Pa*s"),
        ("_1_k", "1/K"),
        ("_m", "m"),
        ("_s", "s"),
        ("_k", "K"),
        ("_pa", "Pa"),
        ("_kg", "kg"),
        ("_mb", "MB"),
    ];
    let mut unit = None;
    let words: Vec<String> = key
        .split('.')
        .filter(|p| *p != "extra")
        .map(|part| {
            let mut part = part;
            if unit.is_none()
                && let Some((suffix, u)) =
                    UNITS.iter().find(|(suffix, _)| part.ends_with(suffix) && part.len() > suffix.len())
            {
                unit = Some(*u);
                part = &part[..part.len() - suffix.len()];
            }
            part.replace('_', " ")
        })
        .collect();
    let text = words.join(", ");
    match unit {
        Some(u) => format!("{text} ({u})"),
        None => text,
    }
}

/// Tick labels for values that are all whole numbers (particle counts): integers, not `2000.0`.
fn whole(values: impl Iterator<Item = f64>) -> bool {
    let mut any = false;
    for v in values {
        if v.fract() != 0.0 || v.abs() > 1e15 {
            return false;
        }
        any = true;
    }
    any
}

/// One run on a time-series chart: its label and, per panel, its (time, value) points.
#[derive(Debug, Clone)]
pub struct RunSeries {
    pub label: String,
    pub panels: Vec<Vec<(f64, f64)>>,
}

/// Statistics of several runs over time: one panel per statistic (named in `panels`), one line per run.
pub fn time_series(
    runs: &[RunSeries],
    panels: &[String],
    title: &str,
    stem: &Path,
) -> Result<Vec<PathBuf>, ChartError> {
    let width = 160 + 620 * panels.len().max(1) as u32;
    both(stem, (width, 560), &SeriesChart { runs, panels, title })
}

struct SeriesChart<'a> {
    runs: &'a [RunSeries],
    panels: &'a [String],
    title: &'a str,
}

impl Drawing for SeriesChart<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String> {
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let (top, body) = root.split_vertically(50);
        top.titled(self.title, ("sans-serif", 26)).map_err(|e| e.to_string())?;
        let areas = body.split_evenly((1, self.panels.len().max(1)));
        for (k, (name, area)) in self.panels.iter().zip(areas).enumerate() {
            let all = || self.runs.iter().flat_map(|r| r.panels.get(k).into_iter().flatten());
            let (t0, t1) = all().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.0), b.max(p.0)));
            let (v0, v1) = all().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.1), b.max(p.1)));
            if !(t0.is_finite() && v0.is_finite()) {
                continue;
            }
            let pad = ((v1 - v0) * 0.08).max(1e-9);
            let label = describe_stat(name);
            let integers = whole(all().map(|p| p.1));
            let mut chart = ChartBuilder::on(&area)
                .margin(16)
                .x_label_area_size(48)
                .y_label_area_size(72)
                .caption(label.as_str(), ("sans-serif", 20))
                .build_cartesian_2d(t0..t1.max(t0 + 1e-9), (v0 - pad)..(v1 + pad))
                .map_err(|e| e.to_string())?;
            let ticks = |v: &f64| format!("{v:.0}");
            let mut mesh = chart.configure_mesh();
            mesh.x_desc("time (s)")
                .y_desc(label.as_str())
                .label_style(("sans-serif", 14))
                .axis_desc_style(("sans-serif", 15));
            if integers {
                mesh.y_label_formatter(&ticks);
            }
            mesh.draw().map_err(|e| e.to_string())?;
            for (r, run) in self.runs.iter().enumerate() {
                let c = COLOURS[r % COLOURS.len()];
                let pts = run.panels.get(k).cloned().unwrap_or_default();
                chart
                    .draw_series(LineSeries::new(pts, c.stroke_width(3)))
                    .map_err(|e| e.to_string())?
                    .label(run.label.as_str())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(3)));
            }
            legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn statistics_read_as_words_with_units() {
        assert_eq!(describe_stat("front_m"), "front (m)");
        assert_eq!(describe_stat("mean_speed_m_s"), "mean speed (m/s)");
        assert_eq!(describe_stat("mean_speed_m_s.lava"), "mean speed, lava (m/s)");
        assert_eq!(describe_stat("extra.front_x_m"), "front x (m)");
        assert_eq!(describe_stat("lava_states.solid"), "lava states, solid");
        assert_eq!(describe_stat("extra.mountain_max_k"), "mountain max (K)");
        assert_eq!(describe_stat("counts.smoke"), "counts, smoke");
        assert!(whole([0.0, 2000.0, 13.0].into_iter()) && !whole([1.0, 0.5].into_iter()) && !whole([].into_iter()));
    }
}
