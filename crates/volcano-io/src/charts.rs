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

/// A log axis range around the positive values, padded, with bounds on 1-2-5 values so that a labelled tick
/// lies at or beyond the smallest and the largest value plotted; values <= 0 are shown at the floor.
fn log_range(values: impl Iterator<Item = f64>, floor: f64) -> (f64, f64) {
    let v: Vec<f64> = values.filter(|x| x.is_finite() && *x > 0.0).collect();
    let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = v.iter().copied().fold(0.0, f64::max);
    if v.is_empty() {
        return (floor, floor * 100.0);
    }
    let (lo, hi) = (nice_floor(lo / 1.15), nice_ceil(hi * 1.15));
    (lo.max(floor * 0.9), hi.max(floor * 10.0))
}

/// The mantissa of a positive value, 1 <= m < 10, and its decade.
fn mantissa(v: f64) -> (f64, f64) {
    let decade = 10f64.powf(v.log10().floor());
    (v / decade, decade)
}

/// The largest 1, 2 or 5 times a power of ten at or below `v` (> 0).
fn nice_floor(v: f64) -> f64 {
    let (m, d) = mantissa(v);
    d * [5.0, 2.0, 1.0].into_iter().find(|&k| k <= m * (1.0 + 1e-9)).unwrap_or(1.0)
}

/// The smallest 1, 2 or 5 times a power of ten at or above `v` (> 0).
fn nice_ceil(v: f64) -> f64 {
    let (m, d) = mantissa(v);
    [1.0, 2.0, 5.0, 10.0].into_iter().find(|&k| k >= m * (1.0 - 1e-9)).map_or(10.0 * d, |k| k * d)
}

/// The 1-2-5 values of a log axis' range, its key points (grid lines and labels).
fn ticks_125((lo, hi): (f64, f64)) -> Vec<f64> {
    let mut out = Vec::new();
    let mut decade = 10f64.powf(lo.log10().floor());
    while decade <= hi * (1.0 + 1e-9) && out.len() < 200 {
        for k in [1.0, 2.0, 5.0] {
            let v = k * decade;
            if v >= lo * (1.0 - 1e-9) && v <= hi * (1.0 + 1e-9) {
                out.push(v);
            }
        }
        decade *= 10.0;
    }
    out
}

/// A log axis' tick label: 1, 2 and 5 times a power of ten written short ("0.002", "5", "20", "2e-5"), the
/// other ticks unlabelled (their grid lines stay), so labels never run into each other.
fn log_tick(v: &f64) -> String {
    let v = *v;
    if !(v.is_finite() && v > 0.0) {
        return String::new();
    }
    let (m, _) = mantissa(v);
    if ![1.0, 2.0, 5.0].iter().any(|k| (m - k).abs() < 1e-6 * k) {
        return String::new();
    }
    if (1e-3..1e5).contains(&v) {
        let text = format!("{v:.6}");
        text.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        format!("{v:.0e}")
    }
}

/// Places each point's label beside it where it overlaps no label placed before and no point: the first free
/// spot of right-above, right-below, left-above, left-below and further out; where none is free, the least
/// covered. `points` are pixel positions and label texts; returns each label's offset from its point.
fn place_labels(points: &[((i32, i32), &str)], font_px: i32) -> Vec<(i32, i32)> {
    let r = 7;
    let size = |t: &str| ((t.chars().count() as i32 * font_px * 11) / 20, font_px + 2);
    let overlap = |a: (i32, i32, i32, i32), b: (i32, i32, i32, i32)| {
        let w = (a.0 + a.2).min(b.0 + b.2) - a.0.max(b.0);
        let h = (a.1 + a.3).min(b.1 + b.3) - a.1.max(b.1);
        if w > 0 && h > 0 { w * h } else { 0 }
    };
    let dots: Vec<(i32, i32, i32, i32)> = points.iter().map(|((x, y), _)| (x - r, y - r, 2 * r, 2 * r)).collect();
    let mut placed: Vec<(i32, i32, i32, i32)> = Vec::new();
    let mut out = Vec::new();
    for ((x, y), text) in points {
        let (w, h) = size(text);
        let candidates = [
            (9, -h - 2),
            (9, 4),
            (-9 - w, -h - 2),
            (-9 - w, 4),
            (9, -2 * h - 4),
            (9, h + 6),
            (-9 - w, -2 * h - 4),
            (-9 - w, h + 6),
        ];
        let cost = |&(dx, dy): &(i32, i32)| {
            let b = (x + dx, y + dy, w, h);
            placed.iter().chain(&dots).map(|o| overlap(b, *o)).sum::<i32>()
        };
        let best = candidates.iter().copied().min_by_key(|c| cost(c)).unwrap_or((9, -h - 2));
        placed.push((x + best.0, y + best.1, w, h));
        out.push(best);
    }
    out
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
                .build_cartesian_2d(
                    (x_range.0..x_range.1).log_scale().with_key_points(ticks_125(x_range)),
                    (y_range.0..y_range.1).log_scale().with_key_points(ticks_125(y_range)),
                )
                .map_err(|e| e.to_string())?;
            chart
                .configure_mesh()
                .x_desc("wall time per simulated second (s/s)")
                .y_desc(*axis)
                .label_style(("sans-serif", 14))
                .axis_desc_style(("sans-serif", 15))
                .x_label_formatter(&log_tick)
                .y_label_formatter(&log_tick)
                .draw()
                .map_err(|e| e.to_string())?;
            let at = |p: &SpeedPoint| (p.wall_per_sim_s, get(p).unwrap_or(y_range.0).max(y_range.0));
            let shown: Vec<&SpeedPoint> = points.iter().filter(|p| get(p).is_some()).collect();
            let pixels: Vec<((i32, i32), &str)> =
                shown.iter().map(|p| (chart.backend_coord(&at(p)), p.label.as_str())).collect();
            let offsets = place_labels(&pixels, 13);
            for name in &series {
                let c = colour(name);
                let mine: Vec<(&SpeedPoint, (i32, i32))> =
                    shown.iter().zip(&offsets).filter(|(p, _)| p.series == *name).map(|(p, o)| (*p, *o)).collect();
                chart
                    .draw_series(mine.iter().map(|&(p, offset)| {
                        EmptyElement::at(at(p))
                            + Circle::new((0, 0), 6, c.filled())
                            + Text::new(p.label.clone(), offset, ("sans-serif", 13).into_font().color(&BLACK))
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
            .build_cartesian_2d(
                (x_range.0..x_range.1).log_scale().with_key_points(ticks_125(x_range)),
                -0.5f64..(n as f64 - 0.5),
            )
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .x_desc("time step dt (s)")
            .y_labels(2 * n + 1)
            .y_label_formatter(&label_of)
            .x_label_formatter(&log_tick)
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

    /// Log axes: 1-2-5 ticks labelled short, the others blank; the range's bounds on 1-2-5 values beyond the
    /// smallest and largest values; labels placed apart where there is room.
    #[test]
    fn log_axes_and_labels_read_at_a_glance() {
        let ticks: Vec<String> = [10.0, 20.0, 30.0, 50.0, 0.002, 3e-4, 2e-5, 1e5].iter().map(log_tick).collect();
        assert_eq!(ticks, ["10", "20", "", "50", "0.002", "", "2e-5", "1e5"]);
        let (lo, hi) = log_range([3.7e-5, 0.02].into_iter(), 1e-6);
        assert_eq!((lo, hi), (2e-5, 0.05));
        assert!(!log_tick(&lo).is_empty() && !log_tick(&hi).is_empty());
        let offsets = place_labels(&[((100, 100), "dt=0.002"), ((104, 102), "dt=0.001"), ((300, 100), "x")], 13);
        let boxes: Vec<(i32, i32)> =
            offsets.iter().zip([(100, 100), (104, 102)]).map(|(o, p)| (p.0 + o.0, p.1 + o.1)).collect();
        assert!((boxes[0].1 - boxes[1].1).abs() >= 15 || (boxes[0].0 - boxes[1].0).abs() >= 60, "{offsets:?}");
    }
}
