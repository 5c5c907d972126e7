//! What frame stages produce besides the store: triangle meshes and images, handed to the driver at each output
//! frame (which writes them as PLY and PNG through volcano-io), and a temperature colour map both use.

use std::sync::Arc;

use glam::Vec3;
use serde::{Deserialize, Serialize};

/// A triangle mesh with per-vertex data, indexed. Triangles are counter-clockwise seen from outside (their
/// normal points out of the enclosed volume).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    pub positions: Vec<Vec3>,
    /// Unit outward normals per vertex (the negative field gradient).
    pub normals: Vec<Vec3>,
    /// Interpolated temperature per vertex, K (eq 12); empty when the particles carry none.
    pub temperature_k: Vec<f32>,
    /// Share of solid lava in the SPH average at each vertex, 0..1; empty when the particles carry no state.
    pub solid_fraction: Vec<f32>,
    /// Display colour per vertex (sRGB), from the temperature colour map.
    pub colors: Vec<[u8; 3]>,
    pub triangles: Vec<[u32; 3]>,
}

impl Mesh {
    /// The triangle's mean vertex temperature, K (the paper's mesh temperature), when there is one.
    pub fn triangle_temperature_k(&self, t: usize) -> Option<f32> {
        if self.temperature_k.is_empty() {
            return None;
        }
        let [a, b, c] = self.triangles[t];
        Some((self.temperature_k[a as usize] + self.temperature_k[b as usize] + self.temperature_k[c as usize]) / 3.0)
    }

    /// Sets the vertex colours from the temperature colour map (the map's hot end without temperatures).
    pub fn color_by(&mut self, map: &ColorMap) {
        self.colors = if self.temperature_k.is_empty() {
            vec![map.color(f32::INFINITY); self.positions.len()]
        } else {
            self.temperature_k.iter().map(|t| map.color(*t)).collect()
        };
    }

    /// Whether the triangle belongs to the solid lava surface (mean solid fraction of its vertices above 1/2).
    pub fn triangle_is_solid(&self, t: usize) -> bool {
        if self.solid_fraction.is_empty() {
            return false;
        }
        let [a, b, c] = self.triangles[t];
        self.solid_fraction[a as usize] + self.solid_fraction[b as usize] + self.solid_fraction[c as usize] > 1.5
    }
}

/// Edge topology of a mesh: edges with one triangle (holes), edges with more than two triangles or traversed
/// twice in the same direction (non-manifold or inconsistently oriented). All zero: closed, manifold, oriented.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EdgeReport {
    pub edges: usize,
    pub open: usize,
    pub bad: usize,
}

impl Mesh {
    /// Counts open and bad edges (see [`EdgeReport`]) in linear time: the directed edges bucketed by their first
    /// vertex (a counting sort), then each vertex's few out-edges checked against their reverses: 0.41-0.52 s at
    /// 6.5M triangles on 2 threads, where sorting all directed edges (as before) added 1.3-2.1 s to
    /// `volcano surface --check`.
    pub fn edge_report(&self) -> EdgeReport {
        use rayon::prelude::*;
        let nv = self.triangles.iter().flatten().max().map_or(0, |&m| m as usize + 1);
        let mut start = vec![0u32; nv + 1];
        for t in &self.triangles {
            for &a in t {
                start[a as usize + 1] += 1;
            }
        }
        for v in 0..nv {
            start[v + 1] += start[v];
        }
        let mut fill = start.clone();
        let mut out = vec![0u32; 3 * self.triangles.len()];
        for t in &self.triangles {
            for (a, b) in [(t[0], t[1]), (t[1], t[2]), (t[2], t[0])] {
                out[fill[a as usize] as usize] = b;
                fill[a as usize] += 1;
            }
        }
        let of = |v: usize| &out[start[v] as usize..start[v + 1] as usize];
        let count = |v: usize, w: u32| of(v).iter().filter(|&&x| x == w).count();
        (0..nv)
            .into_par_iter()
            .map(|a| {
                let mut r = EdgeReport::default();
                let row = of(a);
                for (k, &b) in row.iter().enumerate() {
                    if row[..k].contains(&b) {
                        continue; // each distinct directed edge once
                    }
                    let m_ab = count(a, b);
                    if m_ab > 1 {
                        r.bad += 1;
                    }
                    // Each undirected edge once: from its smaller end, or from its only end.
                    let m_ba = count(b as usize, a as u32);
                    if (a as u32) < b || m_ba == 0 {
                        r.edges += 1;
                        match m_ab + if (a as u32) < b { m_ba } else { 0 } {
                            1 => r.open += 1,
                            2 => {}
                            _ => r.bad += 1,
                        }
                    }
                }
                r
            })
            .reduce(EdgeReport::default, |x, y| EdgeReport {
                edges: x.edges + y.edges,
                open: x.open + y.open,
                bad: x.bad + y.bad,
            })
    }
}

/// An 8-bit sRGB image, rows top to bottom.
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

/// One artifact's payload.
#[derive(Clone, Debug)]
pub enum ArtifactData {
    Mesh(Arc<Mesh>),
    Image(Arc<Image>),
}

/// An artifact of an output frame.
#[derive(Clone, Debug)]
pub struct Artifact {
    /// The stage that made it (the pipeline fills it in).
    pub stage: String,
    pub data: ArtifactData,
}

/// A piecewise-linear colour map over temperature: stops of (temperature K, sRGB colour), ascending. Below the
/// first stop and above the last the end colours hold.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct ColorMap {
    pub stops: Vec<(f32, [u8; 3])>,
}

impl ColorMap {
    /// The paper's Fig. 5 look: black-brown crust below 900 K, dark red at 1050 K, red, orange, yellow at
    /// 1450 K and yellow-white above 1500 K (the glow colours of cooling basalt).
    pub fn lava() -> Self {
        ColorMap {
            stops: vec![
                (800.0, [22, 17, 15]),
                (950.0, [58, 24, 16]),
                (1050.0, [140, 22, 8]),
                (1150.0, [210, 45, 8]),
                (1250.0, [245, 105, 15]),
                (1350.0, [255, 170, 40]),
                (1450.0, [255, 225, 120]),
                (1550.0, [255, 245, 200]),
            ],
        }
    }

    /// Checks the stops: at least one, finite, strictly ascending.
    pub fn problem(&self) -> Option<String> {
        if self.stops.is_empty() {
            return Some("needs at least one [temperature_k, [r, g, b]] stop".into());
        }
        for w in self.stops.windows(2) {
            if w[1].0.partial_cmp(&w[0].0) != Some(std::cmp::Ordering::Greater) {
                return Some(format!("stops must ascend in temperature: {} K then {} K", w[0].0, w[1].0));
            }
        }
        self.stops.iter().find(|s| !s.0.is_finite()).map(|s| format!("stop temperature {} is not finite", s.0))
    }

    /// The colour at `t_k`, linear in sRGB between stops.
    pub fn color(&self, t_k: f32) -> [u8; 3] {
        let s = &self.stops;
        let Some(first) = s.first() else { return [0, 0, 0] };
        if t_k.is_nan() || t_k <= first.0 {
            return first.1;
        }
        for w in s.windows(2) {
            if t_k <= w[1].0 {
                let f = (t_k - w[0].0) / (w[1].0 - w[0].0);
                let mix = |a: u8, b: u8| (f32::from(a) + f * (f32::from(b) - f32::from(a))).round() as u8;
                return [mix(w[0].1[0], w[1].1[0]), mix(w[0].1[1], w[1].1[1]), mix(w[0].1[2], w[1].1[2])];
            }
        }
        s[s.len() - 1].1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn edge_report_finds_holes_and_flipped_triangles() {
        // A tetrahedron, outward.
        let p = [Vec3::ZERO, Vec3::X, Vec3::Y, Vec3::Z];
        let mut m = Mesh {
            positions: p.to_vec(),
            triangles: vec![[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]],
            ..Default::default()
        };
        assert_eq!(m.edge_report(), EdgeReport { edges: 6, open: 0, bad: 0 });
        m.triangles[3] = [0, 2, 3];
        assert_eq!(m.edge_report().bad, 3);
        m.triangles.pop();
        assert_eq!(m.edge_report().open, 3);
        // A face doubled back to back on the closed tetrahedron (what two cubes made across an ambiguous face):
        // its three edges have four triangles, and each is traversed twice in both directions.
        m.triangles = vec![[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2], [0, 1, 2]];
        assert_eq!(m.edge_report(), EdgeReport { edges: 6, open: 0, bad: 6 });
        // Indices in any order, vertices without triangles: only the triangles count.
        m.triangles = vec![[7, 9, 8], [7, 8, 5], [8, 9, 5], [7, 5, 9]];
        assert_eq!(m.edge_report(), EdgeReport { edges: 6, open: 0, bad: 0 });
        m.triangles.clear();
        assert_eq!(m.edge_report(), EdgeReport::default());
    }

    #[test]
    fn color_map_interpolates_and_clamps() {
        let m = ColorMap { stops: vec![(1000.0, [0, 0, 0]), (1200.0, [200, 100, 50])] };
        assert_eq!(m.color(900.0), [0, 0, 0]);
        assert_eq!(m.color(1100.0), [100, 50, 25]);
        assert_eq!(m.color(1300.0), [200, 100, 50]);
        assert_eq!(m.color(f32::NAN), [0, 0, 0]);
        assert!(m.problem().is_none());
        let bad = ColorMap { stops: vec![(1000.0, [0, 0, 0]), (900.0, [1, 1, 1])] };
        assert!(bad.problem().is_some_and(|p| p.contains("ascend")));
        assert!(ColorMap::lava().problem().is_none());
        // Hotter is brighter along the lava map.
        let lum = |c: [u8; 3]| u32::from(c[0]) + u32::from(c[1]) + u32::from(c[2]);
        let l = ColorMap::lava();
        let mut last = 0;
        for t in (800..1500).step_by(50) {
            let v = lum(l.color(t as f32));
            assert!(v >= last, "luminance falls at {t} K");
            last = v;
        }
    }
}
