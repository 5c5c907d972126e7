//! Rendering: once per output frame, a headless software rasteriser draws the scene from a camera into an
//! image (the driver writes it as `<out>/<stage name>/NNNNN.png`): the lava surface of `surface_extraction`
//! (the `surface` resource) shaded in its temperature colours, with hot lava glowing (its colour is emitted,
//! not lit: fully above `glow_full_k`, not at all below `glow_start_k`) and crust lit by a sun and the sky; the
//! mountain as lit surfels (oriented by its normals, back-facing ones culled, tinted by the colour map where it
//! is hot); smoke as translucent particles that fade over their lifetime. Without a surface the lava is drawn
//! as particles.
//!
//! The image is rendered at `supersample`^2 samples per pixel and box-filtered. Work is split in horizontal
//! strips, one rayon task each, with the primitives binned per strip; every strip draws its primitives in a
//! fixed order, so the image is deterministic. Smoke is order-independent: one smoke colour, so its cover is
//! the product of the particles' transmittances.
//!
//! The mountain is splatted once per camera into a kept layer (per sample its depth and the surfel seen there):
//! while the camera, the image size and the mountain's positions and normals stay the same, a frame only
//! recolours the surfels seen (their temperature changes) instead of splatting them all again, with the same
//! result bit for bit. At the paper's scale (3M mountain particles, 1920 x 1080) that took a frame from 1.24 s
//! to 0.53-0.65 s on the 2-core VM.
//!
//! Accesses: reads `boundary.position`, `boundary.normal` (`mountain = true`), resource `surface`
//! (`lava = "surface"`) or `lava.position` (`lava = "particles"`; and `lava.temperature` with `temperature`),
//! `smoke.position`, `smoke.lifetime` (`smoke = true`); temperatures of the boundary when it has them.

use std::sync::Arc;

use glam::{Vec3, Vec3A};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use volcano_core::stage::{Access, Cadence, SetupContext, StageInfo, Table2Column};
use volcano_core::{
    Artifact, ArtifactData, ColorMap, Image, Mesh, ParamProblem, Phase, SceneConfig, Stage, StageError, StageReport,
    StepContext, attrs,
};

use crate::surface::surface_extraction::SURFACE_RESOURCE;

/// How the lava is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LavaDraw {
    /// The `surface_extraction` mesh.
    Surface,
    /// Particles as lit discs.
    Particles,
    None,
}

/// `type = "render"`.
#[volcano_core::stage_params]
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Render {
    /// Camera position, m (default: looking at the domain centre from above one corner).
    #[param(unit = "m", default)]
    pub eye_m: Option<[f32; 3]>,
    /// Point the camera looks at, m (default: the domain centre).
    #[param(unit = "m", default)]
    pub look_at_m: Option<[f32; 3]>,
    /// Up direction (default: against gravity, or +y without gravity).
    #[param(unit = "1", default)]
    pub up: Option<[f32; 3]>,
    /// Vertical field of view, degrees.
    #[param(unit = "deg", default = 40.0)]
    pub fov_deg: f32,
    /// image width
    #[param(unit = "px", default = 960)]
    pub width_px: u32,
    /// image height
    #[param(unit = "px", default = 540)]
    pub height_px: u32,
    /// Samples per pixel along each axis (anti-aliasing).
    #[param(unit = "1", default = 2)]
    pub supersample: u32,
    /// Direction towards the sun (default: from above, behind the camera's left shoulder).
    #[param(unit = "1", default)]
    pub sun_direction: Option<[f32; 3]>,
    /// surface, particles or none
    #[param(unit = "", default = LavaDraw::Surface)]
    pub lava: LavaDraw,
    /// Colour the lava particles by temperature (`lava = "particles"`; reads `lava.temperature`).
    #[param(unit = "", default = true)]
    pub temperature: bool,
    /// draw boundary particles
    #[param(unit = "", default = true)]
    pub mountain: bool,
    /// draw smoke particles
    #[param(unit = "", default = true)]
    pub smoke: bool,
    /// Rock colour of the mountain (sRGB).
    #[param(unit = "sRGB", default = [112, 102, 94])]
    pub mountain_color: [u8; 3],
    /// Lava starts to glow at this temperature, K.
    #[param(unit = "K", default = 950.0)]
    pub glow_start_k: f32,
    /// Lava at or above this temperature emits its full colour, K.
    #[param(unit = "K", default = 1300.0)]
    pub glow_full_k: f32,
    /// Colour map of lava particles and of hot rock (default: the lava map).
    #[param(unit = "K, sRGB", default = ColorMap::lava())]
    pub color_map: ColorMap,
    /// Smoke fades out over this age, s (the smoke lifetime).
    #[param(unit = "s", default = 2.0)]
    pub smoke_lifetime_s: f32,
    /// Opacity of one fresh smoke particle.
    #[param(unit = "1", default = 0.07)]
    pub smoke_opacity: f32,
    /// The mountain's depth and visible particles of the last frame, reused while the camera and the mountain
    /// do not change (not state).
    #[serde(skip)]
    layer: MountainLayer,
}

/// The mountain drawn once for a camera: per sample the depth and which particle is seen there. Every frame
/// with the same camera, image size and mountain (positions and normals hashed) starts from it and only colours
/// the particles seen, by their current temperature, instead of projecting and splatting the whole mountain
/// (3M surfels at the paper's scale). The same samples win as when the mountain is splatted every frame: a
/// sample's winner is the nearest surfel, first in particle order among equal depths, whatever the colours.
#[derive(Debug, Clone, Default)]
struct MountainLayer {
    /// Hash of the camera, the sample grid, the spacing and the mountain's positions and normals.
    key: Option<u64>,
    /// Per sample (row-major, supersampled) the nearest surfel's depth, m (infinity: none).
    depth: Vec<f32>,
    /// Per sample the index into `visible` of the surfel seen, `u32::MAX` for none.
    seen: Vec<u32>,
    /// The mountain particles seen at one sample at least, ascending.
    visible: Vec<u32>,
}

/// A hash of points' coordinates bit for bit, in parallel chunks combined in order (deterministic).
fn points_hash(v: &[Vec3A]) -> u64 {
    let part = |c: &[Vec3A]| {
        let mut h = 0xcbf2_9ce4_8422_2325u64;
        for p in c {
            for w in p.to_array() {
                h = (h ^ u64::from(w.to_bits())).wrapping_mul(0x100_0000_01b3);
            }
        }
        h
    };
    let parts: Vec<u64> = v.par_chunks(1 << 16).map(part).collect();
    parts.iter().fold(v.len() as u64, |h, &p| mix(h, p))
}

fn mix(h: u64, w: u64) -> u64 {
    (h ^ w).wrapping_mul(0x9e37_79b9_7f4a_7c15).rotate_left(23)
}

/// Bins primitives by the strips of `strip` sample rows (of `h`) that their screen rows `range(i)` cover.
fn bin_strips(n: usize, h: u32, strip: u32, range: impl Fn(usize) -> Option<(f32, f32)>) -> Vec<Vec<u32>> {
    let strips = h.div_ceil(strip) as usize;
    let mut bins: Vec<Vec<u32>> = vec![Vec::new(); strips];
    for i in 0..n {
        if let Some((y0, y1)) = range(i)
            && y1 >= 0.0
            && y0 <= h as f32
        {
            let a = (y0.max(0.0) as u32 / strip) as usize;
            let b = (((y1.min(h as f32 - 1.0)).max(0.0) as u32 / strip) as usize).min(strips - 1);
            for bin in &mut bins[a..=b] {
                bin.push(i as u32);
            }
        }
    }
    bins
}

/// Whether a screen interval [x0, x1] meets a `w`-sample row.
fn on_screen_x(x0: f32, x1: f32, w: u32) -> bool {
    x1 >= 0.0 && x0 <= w as f32
}

/// Back-facing surfels (the far side of a wall, inner layers seen through a rim) are culled: the front surface
/// covers them, and flipped they would show as dark specks at silhouettes.
fn faces_camera(n: Vec3, view: Vec3) -> bool {
    n.dot(view) <= 0.25
}

impl MountainLayer {
    /// Splats the mountain's surfels (no colour) into depth and the particle seen per sample, strip by strip in
    /// particle order (the order the whole-frame splatting used).
    fn build(key: u64, cam: &Camera, x: &[Vec3A], n: &[Vec3A], spacing: f32, (w, h, strip): (u32, u32, u32)) -> Self {
        let (index, splats): (Vec<u32>, Vec<Splat>) = (0..x.len())
            .into_par_iter()
            .filter_map(|i| {
                let p = Vec3::from(x[i]);
                let (sx, sy, z) = cam.project(p)?;
                faces_camera(Vec3::from(n[i]), (p - cam.eye).normalize()).then_some((
                    i as u32,
                    Splat { x: sx, y: sy, r: 0.9 * spacing * cam.focal_px / z, z, color: Vec3::ZERO, alpha: 1.0 },
                ))
            })
            .unzip();
        let bins = bin_strips(splats.len(), h, strip, |i| {
            let s = &splats[i];
            on_screen_x(s.x - s.r, s.x + s.r, w).then_some((s.y - s.r, s.y + s.r))
        });
        let wu = w as usize;
        let samples = wu * h as usize;
        let mut depth = vec![f32::INFINITY; samples];
        let mut seen = vec![u32::MAX; samples];
        let rows = strip as usize * wu;
        depth.par_chunks_mut(rows).zip(seen.par_chunks_mut(rows)).enumerate().for_each(|(sidx, (d, sn))| {
            let y0 = (sidx * strip as usize) as f32;
            for &k in &bins[sidx] {
                let s = &splats[k as usize];
                raster_disc(s, y0, d.len() / wu, wu, |j, _| {
                    if s.z < d[j] {
                        d[j] = s.z;
                        sn[j] = index[k as usize];
                    }
                });
            }
        });
        // Number the particles seen, in particle order, and point the samples at those numbers.
        let mut slot = vec![u32::MAX; x.len()];
        for &i in &seen {
            if i != u32::MAX {
                slot[i as usize] = 0;
            }
        }
        let mut visible = Vec::new();
        for (i, s) in slot.iter_mut().enumerate() {
            if *s == 0 {
                *s = visible.len() as u32;
                visible.push(i as u32);
            }
        }
        seen.par_iter_mut().filter(|s| **s != u32::MAX).for_each(|s| *s = slot[*s as usize]);
        MountainLayer { key: Some(key), depth, seen, visible }
    }
}

/// A pinhole camera.
#[derive(Clone, Copy, Debug)]
struct Camera {
    eye: Vec3,
    /// The scene's up (for the sky light).
    world_up: Vec3,
    right: Vec3,
    up: Vec3,
    forward: Vec3,
    focal_px: f32,
    cx: f32,
    cy: f32,
}

impl Camera {
    /// The camera's numbers as words (for the mountain layer's key).
    fn words(&self) -> Vec<u32> {
        let v = [self.eye, self.world_up, self.right, self.up, self.forward];
        v.iter().flat_map(|v| v.to_array()).chain([self.focal_px, self.cx, self.cy]).map(f32::to_bits).collect()
    }

    /// Screen position (x right, y down, in samples) and view depth, m; None behind the near plane.
    #[inline]
    fn project(&self, p: Vec3) -> Option<(f32, f32, f32)> {
        let d = p - self.eye;
        let z = d.dot(self.forward);
        if z < 1e-3 {
            return None;
        }
        let k = self.focal_px / z;
        Some((self.cx + k * d.dot(self.right), self.cy - k * d.dot(self.up), z))
    }
}

/// A screen-space disc: centre, radius (samples), depth, linear colour and opacity.
#[derive(Clone, Copy, Debug)]
struct Splat {
    x: f32,
    y: f32,
    r: f32,
    z: f32,
    color: Vec3,
    alpha: f32,
}

/// Screen x, y (samples) and 1 / depth (1/m) of a point.
type Projected = (f32, f32, f32);

/// A projected triangle: screen x, y and 1/depth per corner, and the lit linear colour per corner.
#[derive(Clone, Copy, Debug)]
struct Tri {
    p: [Projected; 3],
    c: [Vec3; 3],
}

fn srgb_to_linear(c: [u8; 3]) -> Vec3 {
    let f = |v: u8| {
        let v = f32::from(v) / 255.0;
        if v <= 0.04045 { v / 12.92 } else { ((v + 0.055) / 1.055).powf(2.4) }
    };
    Vec3::new(f(c[0]), f(c[1]), f(c[2]))
}

fn linear_to_srgb(c: Vec3) -> [u8; 3] {
    let f = |v: f32| {
        let v = v.clamp(0.0, 1.0);
        let s = if v <= 0.003_130_8 { 12.92 * v } else { 1.055 * v.powf(1.0 / 2.4) - 0.055 };
        (s * 255.0 + 0.5) as u8
    };
    [f(c.x), f(c.y), f(c.z)]
}

fn smoothstep(a: f32, b: f32, t: f32) -> f32 {
    let x = ((t - a) / (b - a)).clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

impl Render {
    /// The sample grid of a frame: (width, height, rows per strip), supersampled.
    fn samples(&self) -> (u32, u32, u32) {
        let ss = self.supersample;
        // Rows of samples per strip: a multiple of the supersampling.
        (self.width_px * ss, self.height_px * ss, 8 * ss)
    }

    /// Makes the kept mountain layer the one of this camera, sample grid and mountain, splatting it when the
    /// kept one is of another (or none); returns whether it was built.
    fn keep_layer(&mut self, cam: &Camera, x: &[Vec3A], n: &[Vec3A], spacing: f32) -> bool {
        let grid = self.samples();
        let (w, h, strip) = grid;
        let (kx, kn) = rayon::join(|| points_hash(x), || points_hash(n));
        let key = cam
            .words()
            .into_iter()
            .chain([w, h, strip, spacing.to_bits()])
            .fold(mix(kx, kn), |k, v| mix(k, u64::from(v)));
        if self.layer.key == Some(key) {
            return false;
        }
        self.layer = MountainLayer::build(key, cam, x, n, spacing, grid);
        true
    }

    fn camera(&self, scene: &SceneConfig, w: u32, h: u32) -> Camera {
        let d = scene.domain();
        let centre = Vec3::from((d.min + d.max) * 0.5);
        let g = Vec3::from(scene.gravity());
        let up = self.up.map(Vec3::from).unwrap_or(if g.length() > 0.0 { -g } else { Vec3::Y }).normalize_or(Vec3::Y);
        let look = self.look_at_m.map_or(centre, Vec3::from);
        let eye = self.eye_m.map_or_else(
            || {
                // From above a corner, far enough to see the whole domain.
                let (e1, e2) = up.any_orthonormal_pair();
                let dir = (0.75 * e1 + 0.55 * e2 + 0.55 * up).normalize();
                let radius = Vec3::from(d.max - d.min).length() * 0.5;
                look + dir * radius / (0.5 * self.fov_deg.to_radians()).tan() * 0.9
            },
            Vec3::from,
        );
        let forward = (look - eye).normalize_or(Vec3::NEG_Z);
        let right = forward.cross(up).normalize_or(Vec3::X);
        let cam_up = right.cross(forward);
        Camera {
            eye,
            world_up: up,
            right,
            up: cam_up,
            forward,
            focal_px: 0.5 * h as f32 / (0.5 * self.fov_deg.to_radians()).tan(),
            cx: 0.5 * w as f32,
            cy: 0.5 * h as f32,
        }
    }

    fn sun(&self, cam: &Camera) -> Vec3 {
        self.sun_direction
            .map(Vec3::from)
            .unwrap_or(-0.7 * cam.right + 0.6 * cam.up + 0.25 * cam.forward)
            .normalize_or(Vec3::Y)
    }

    /// Lit colour of a surface point of base colour `base` (linear), normal `n` and glow `e` in 0..1, under a
    /// sun and a sky around `up`.
    fn shade(base: Vec3, n: Vec3, view: Vec3, sun: Vec3, up: Vec3, e: f32) -> Vec3 {
        // Two-sided: a normal that faces away from the camera is flipped.
        let n = if n.dot(view) > 0.0 { -n } else { n };
        let diffuse = n.dot(sun).max(0.0);
        let sky = 0.5 + 0.5 * n.dot(up);
        let lit = base * (0.9 * diffuse + 0.08 + 0.22 * sky);
        // Glowing lava keeps a little of its relief.
        lit * (1.0 - 0.85 * e) + base * e
    }
}

#[typetag::serde(name = "render")]
impl Stage for Render {
    fn accesses(&self) -> Vec<Access> {
        let mut a = Vec::new();
        if self.mountain {
            a.push(Access::read(Phase::Boundary, attrs::POSITION));
            a.push(Access::read(Phase::Boundary, attrs::NORMAL));
            // The rock glows where the mountain is hot, when the scene has a mountain temperature.
            a.push(Access::read_if_present(Phase::Boundary, attrs::TEMPERATURE));
        }
        match self.lava {
            LavaDraw::Surface => a.push(Access::read_resource(SURFACE_RESOURCE)),
            LavaDraw::Particles => {
                a.push(Access::read(Phase::Lava, attrs::POSITION));
                if self.temperature {
                    a.push(Access::read(Phase::Lava, attrs::TEMPERATURE));
                }
            }
            LavaDraw::None => {}
        }
        if self.smoke {
            a.push(Access::read(Phase::Smoke, attrs::POSITION));
            a.push(Access::read(Phase::Smoke, attrs::LIFETIME));
        }
        a
    }

    fn cadence(&self) -> Cadence {
        Cadence::Frame
    }

    /// Splats the mountain's layer for the camera before the first step, with the other static builds (the
    /// boundary's grid): a one-off cost of the run, reported as setup, not in its first frame (0.71 s at the
    /// eruption's 3.0M mountain particles and 1920 x 1080, 0.44 s at 2.7M). A frame rebuilds it only when the
    /// mountain moved.
    fn prepare(&mut self, ctx: &mut SetupContext<'_>) -> Result<(), StageError> {
        let b = ctx.store.phase(Phase::Boundary);
        if !self.mountain || b.is_empty() {
            return Ok(());
        }
        let (w, h, _) = self.samples();
        let cam = self.camera(ctx.scene, w, h);
        let (x, n) = (b.vec3(attrs::POSITION.name)?, b.vec3(attrs::NORMAL.name)?);
        self.keep_layer(&cam, x, n, ctx.scene.spacing_m);
        Ok(())
    }

    /// The mountain layer (8 bytes a sample, 4 a mountain particle seen: kept), the splats (36 bytes with their
    /// bin entry for every lava and smoke particle at most; 44 bytes a mountain particle while its layer is
    /// built), the mesh's projected and lit vertices (28 bytes each) and its triangles' bin entries (4 bytes
    /// each, a little more where one spans two strips): 110 bytes a lava particle for the paper-scale surface's
    /// 2.7 vertices and 5.4 triangles a particle (measured at 1.0M lava), and the image (samples of 20 bytes in
    /// the strips in flight, 3 bytes a pixel).
    fn memory(&self, m: &volcano_core::memory::MemoryInputs<'_>) -> Vec<volcano_core::memory::MemoryItem> {
        use volcano_core::memory::MemoryItem;
        let (w, h) = (u64::from(self.width_px), u64::from(self.height_px));
        let ss = u64::from(self.supersample.max(1));
        let image = 3 * w * h + 20 * w * ss * 8 * ss * 4;
        let mesh = if self.lava == LavaDraw::Surface { 110 * m.count(Phase::Lava) } else { 0 };
        let mut items = Vec::new();
        let mut frame = 36 * (m.count(Phase::Smoke) + m.count(Phase::Lava)) + mesh + image;
        if self.mountain {
            let b = m.count(Phase::Boundary);
            items.push(MemoryItem::resident("mountain layer", 8 * w * h * ss * ss + 4 * b));
            // Building it: a splat, its index and bin entry per surfel, the numbering; then a colour per surfel
            // seen.
            frame = (44 * b).max(frame + 12 * b);
        }
        items.push(MemoryItem::scratch("frame", frame));
        items
    }

    fn validate(&self, _scene: &SceneConfig) -> Vec<ParamProblem> {
        let mut p = Vec::new();
        let mut bad = |ok: bool, key: &'static str, value: String, message: &str| {
            if !ok {
                p.push(ParamProblem { key, value, message: message.into() });
            }
        };
        bad(self.fov_deg > 1.0 && self.fov_deg < 170.0, "fov_deg", self.fov_deg.to_string(), "must be in (1, 170)");
        let size_ok = |v: u32| (16..=8192).contains(&v);
        bad(size_ok(self.width_px), "width_px", self.width_px.to_string(), "must be 16 to 8192 pixels");
        bad(size_ok(self.height_px), "height_px", self.height_px.to_string(), "must be 16 to 8192 pixels");
        bad((1..=4).contains(&self.supersample), "supersample", self.supersample.to_string(), "must be 1 to 4");
        bad(
            self.glow_full_k > self.glow_start_k,
            "glow_full_k",
            self.glow_full_k.to_string(),
            "must be above glow_start_k",
        );
        bad(self.smoke_lifetime_s > 0.0, "smoke_lifetime_s", self.smoke_lifetime_s.to_string(), "must be > 0 s");
        bad(
            self.smoke_opacity > 0.0 && self.smoke_opacity <= 1.0,
            "smoke_opacity",
            self.smoke_opacity.to_string(),
            "must be in (0, 1]",
        );
        if let (Some(e), Some(l)) = (self.eye_m, self.look_at_m)
            && Vec3::from(e).distance(Vec3::from(l)) < 1e-6
        {
            bad(false, "eye_m", format!("{e:?}"), "must differ from look_at_m");
        }
        if let Some(m) = self.color_map.problem() {
            bad(false, "color_map", format!("{:?}", self.color_map.stops), &m);
        }
        p
    }

    fn run(&mut self, ctx: &mut StepContext<'_>) -> Result<StageReport, StageError> {
        let ss = self.supersample;
        let (w, h, strip) = self.samples();
        let cam = self.camera(ctx.scene, w, h);
        let sun = self.sun(&cam);
        let up = cam.world_up;
        let spacing = ctx.scene.spacing_m;
        let store = &*ctx.store;

        // The mountain: its layer (rebuilt when the camera, the samples or the mountain changed), coloured at its
        // visible particles.
        let mut mountain: Option<Vec<Vec3>> = None;
        let mut built = false;
        if self.mountain {
            let b = store.phase(Phase::Boundary);
            let x = b.vec3(attrs::POSITION.name)?;
            let n = b.vec3(attrs::NORMAL.name)?;
            let t = b.f32(attrs::TEMPERATURE.name).ok();
            built = self.keep_layer(&cam, x, n, spacing);
            let rock = srgb_to_linear(self.mountain_color);
            let this = &*self;
            mountain = Some(
                self.layer
                    .visible
                    .par_iter()
                    .map(|&i| {
                        let i = i as usize;
                        let p = Vec3::from(x[i]);
                        let view = (p - cam.eye).normalize();
                        let e = t.map_or(0.0, |t| smoothstep(this.glow_start_k, this.glow_full_k, t[i]));
                        // A little per-particle variation of the rock (a hash of the row), so the flanks read as
                        // rock.
                        let jitter = 0.88 + 0.24 * ((i as u32).wrapping_mul(2_654_435_761) >> 24) as f32 / 255.0;
                        let rock = rock * jitter;
                        let base = match t {
                            Some(t) if e > 0.0 => rock * (1.0 - e) + srgb_to_linear(this.color_map.color(t[i])) * e,
                            _ => rock,
                        };
                        Render::shade(base, Vec3::from(n[i]), view, sun, up, e)
                    })
                    .collect(),
            );
        }
        // Opaque splats: lava particles when drawn as such.
        let mut splats: Vec<Splat> = Vec::new();
        // The surface's vertices projected and lit; its triangles are assembled from them where binned and drawn
        // (not stored: 72 bytes a triangle, about 190 MB a frame at the paper's 1.0M lava).
        let mut lit: Vec<Option<(Projected, Vec3)>> = Vec::new();
        let mut mesh: Option<Arc<Mesh>> = None;
        match self.lava {
            LavaDraw::Surface => {
                let m: &Arc<Mesh> = ctx.resources.get(SURFACE_RESOURCE)?;
                let (gs, gf) = (self.glow_start_k, self.glow_full_k);
                lit = (0..m.positions.len())
                    .into_par_iter()
                    .map(|v| {
                        let p = m.positions[v];
                        let (sx, sy, z) = cam.project(p)?;
                        let e = m.temperature_k.get(v).map_or(0.0, |t| smoothstep(gs, gf, *t));
                        let base = srgb_to_linear(m.colors.get(v).copied().unwrap_or([200, 60, 20]));
                        let c = Render::shade(base, m.normals[v], (p - cam.eye).normalize(), sun, up, e);
                        Some(((sx, sy, 1.0 / z), c))
                    })
                    .collect();
                mesh = Some(Arc::clone(m));
            }
            LavaDraw::Particles => {
                let l = store.phase(Phase::Lava);
                let x = l.vec3(attrs::POSITION.name)?;
                let t = if self.temperature { Some(l.f32(attrs::TEMPERATURE.name)?) } else { None };
                let water = srgb_to_linear([40, 105, 190]);
                let this = &*self;
                splats.par_extend((0..x.len()).into_par_iter().filter_map(|i| {
                    let p = Vec3::from(x[i]);
                    let (sx, sy, z) = cam.project(p)?;
                    let (base, e) = match t {
                        Some(t) => (
                            srgb_to_linear(this.color_map.color(t[i])),
                            smoothstep(this.glow_start_k, this.glow_full_k, t[i]),
                        ),
                        None => (water, 0.0),
                    };
                    // A sphere seen from the camera: lit as its normal towards the eye.
                    let color = Render::shade(base, (cam.eye - p).normalize(), (p - cam.eye).normalize(), sun, up, e);
                    Some(Splat { x: sx, y: sy, r: 0.6 * spacing * cam.focal_px / z, z, color, alpha: 1.0 })
                }));
            }
            LavaDraw::None => {}
        }
        let mut smoke: Vec<Splat> = Vec::new();
        if self.smoke {
            let s = store.phase(Phase::Smoke);
            let x = s.vec3(attrs::POSITION.name)?;
            let age = s.f32(attrs::LIFETIME.name)?;
            let (life, op) = (self.smoke_lifetime_s, self.smoke_opacity);
            smoke.par_extend((0..x.len()).into_par_iter().filter_map(|i| {
                let (sx, sy, z) = cam.project(Vec3::from(x[i]))?;
                let fade = (1.0 - age[i] / life).clamp(0.0, 1.0);
                // Puffs grow as they age.
                let r = (2.0 + 3.0 * (1.0 - fade)) * spacing * cam.focal_px / z;
                Some(Splat { x: sx, y: sy, r, z, color: Vec3::ZERO, alpha: op * fade })
            }));
        }

        // Bin by strip.
        let strips = h.div_ceil(strip) as usize;
        let splat_bins = bin_strips(splats.len(), h, strip, |i| {
            let s = &splats[i];
            on_screen_x(s.x - s.r, s.x + s.r, w).then_some((s.y - s.r, s.y + s.r))
        });
        let triangles: &[[u32; 3]] = mesh.as_ref().map_or(&[], |m| &m.triangles);
        // Triangle `i` of the surface on screen: every corner in front of the camera.
        let tri = |i: usize| -> Option<Tri> {
            let [a, b, c] = triangles[i].map(|v| lit[v as usize]);
            let (a, b, c) = (a?, b?, c?);
            Some(Tri { p: [a.0, b.0, c.0], c: [a.1, b.1, c.1] })
        };
        // Counted while binned (every corner in front of the camera, on screen or not).
        let drawn_tris = std::cell::Cell::new(0usize);
        let tri_bins = bin_strips(triangles.len(), h, strip, |i| {
            let t = tri(i)?;
            drawn_tris.set(drawn_tris.get() + 1);
            let (x0, x1) = (t.p[0].0.min(t.p[1].0).min(t.p[2].0), t.p[0].0.max(t.p[1].0).max(t.p[2].0));
            let (y0, y1) = (t.p[0].1.min(t.p[1].1).min(t.p[2].1), t.p[0].1.max(t.p[1].1).max(t.p[2].1));
            on_screen_x(x0, x1, w).then_some((y0, y1))
        });
        let smoke_bins = bin_strips(smoke.len(), h, strip, |i| {
            let s = &smoke[i];
            on_screen_x(s.x - s.r, s.x + s.r, w).then_some((s.y - s.r, s.y + s.r))
        });
        let sky_top = srgb_to_linear([118, 150, 196]);
        let sky_low = srgb_to_linear([214, 218, 226]);
        let smoke_color = srgb_to_linear([88, 86, 88]);

        // Draw every strip, then box-filter into the image.
        let ow = self.width_px as usize;
        let layer = &self.layer;
        let strip_pixels: Vec<Vec<u8>> = (0..strips)
            .into_par_iter()
            .map(|sidx| {
                let y0 = sidx as u32 * strip;
                let rows = strip.min(h - y0) as usize;
                let wu = w as usize;
                let mut color: Vec<Vec3> = (0..rows)
                    .flat_map(|r| {
                        let f = (y0 as f32 + r as f32) / h as f32;
                        std::iter::repeat_n(sky_top * (1.0 - f) + sky_low * f, wu)
                    })
                    .collect();
                let mut depth = vec![f32::INFINITY; rows * wu];
                if let Some(colors) = &mountain {
                    let at = y0 as usize * wu..(y0 as usize + rows) * wu;
                    depth.copy_from_slice(&layer.depth[at.clone()]);
                    for (c, &s) in color.iter_mut().zip(&layer.seen[at]) {
                        if s != u32::MAX {
                            *c = colors[s as usize];
                        }
                    }
                }
                let mut trans = vec![1.0f32; rows * wu];
                let yf0 = y0 as f32;
                for &i in &splat_bins[sidx] {
                    let s = &splats[i as usize];
                    raster_disc(s, yf0, rows, wu, |k, _| {
                        if s.z < depth[k] {
                            depth[k] = s.z;
                            color[k] = s.color;
                        }
                    });
                }
                for t in tri_bins[sidx].iter().filter_map(|&i| tri(i as usize)) {
                    raster_triangle(&t, yf0, rows, wu, |k, inv_z, c| {
                        let z = 1.0 / inv_z;
                        if z < depth[k] {
                            depth[k] = z;
                            color[k] = c;
                        }
                    });
                }
                for &i in &smoke_bins[sidx] {
                    let s = &smoke[i as usize];
                    raster_disc(s, yf0, rows, wu, |k, d2| {
                        if s.z < depth[k] {
                            // Soft edge: full opacity in the middle, none at the rim.
                            let a = s.alpha * (1.0 - d2) * (1.0 - d2);
                            trans[k] *= 1.0 - a;
                        }
                    });
                }
                for k in 0..rows * wu {
                    color[k] = smoke_color * (1.0 - trans[k]) + color[k] * trans[k];
                }
                // Box filter ss x ss (strips are a multiple of ss rows, except a cut last one).
                let ssu = ss as usize;
                let out_rows = rows / ssu;
                let mut px = vec![0u8; out_rows * ow * 3];
                let norm = 1.0 / (ssu * ssu) as f32;
                for oy in 0..out_rows {
                    for ox in 0..ow {
                        let mut acc = Vec3::ZERO;
                        for dy in 0..ssu {
                            for dx in 0..ssu {
                                acc += color[(oy * ssu + dy) * wu + ox * ssu + dx];
                            }
                        }
                        let c = linear_to_srgb(acc * norm);
                        px[(oy * ow + ox) * 3..(oy * ow + ox) * 3 + 3].copy_from_slice(&c);
                    }
                }
                px
            })
            .collect();
        let rgb: Vec<u8> = strip_pixels.concat();
        let image = Image { width: self.width_px, height: (rgb.len() / (3 * ow)) as u32, rgb };
        let report = StageReport::default()
            .counter("mountain_seen", mountain.as_ref().map_or(0, Vec::len) as f64)
            .counter("mountain_layer_built", f64::from(u8::from(built)))
            .counter("splats", splats.len() as f64)
            .counter("triangles", drawn_tris.get() as f64)
            .counter("smoke", smoke.len() as f64);
        ctx.artifacts.push(Artifact { stage: String::new(), data: ArtifactData::Image(Arc::new(image)) });
        Ok(report)
    }
}

/// Calls `f(sample index in the strip, squared distance / r^2)` for the samples of the strip (rows from `y0`)
/// covered by a disc.
#[inline]
fn raster_disc(s: &Splat, y0: f32, rows: usize, w: usize, mut f: impl FnMut(usize, f32)) {
    let r = s.r.max(0.5);
    let ya = ((s.y - r - y0).floor().max(0.0)) as usize;
    let yb = ((s.y + r - y0).ceil().min(rows as f32 - 1.0)).max(-1.0);
    if yb < ya as f32 {
        return;
    }
    let inv_r2 = 1.0 / (r * r);
    for yy in ya..=yb as usize {
        let dy = yy as f32 + 0.5 + y0 - s.y;
        let left = r * r - dy * dy;
        if left < 0.0 {
            continue;
        }
        let half = left.sqrt();
        let xa = ((s.x - half - 0.5).ceil().max(0.0)) as usize;
        let xb = (s.x + half - 0.5).floor().min(w as f32 - 1.0);
        if xb < xa as f32 {
            continue;
        }
        for xx in xa..=xb as usize {
            let dx = xx as f32 + 0.5 - s.x;
            f(yy * w + xx, (dx * dx + dy * dy) * inv_r2);
        }
    }
}

/// Calls `f(sample index, 1/depth, colour)` for the samples of the strip whose centres the triangle covers
/// (either winding), interpolating linearly in screen space.
#[inline]
fn raster_triangle(t: &Tri, y0: f32, rows: usize, w: usize, mut f: impl FnMut(usize, f32, Vec3)) {
    let [(x0, y0p, z0), (x1, y1p, z1), (x2, y2p, z2)] = t.p;
    let area = (x1 - x0) * (y2p - y0p) - (x2 - x0) * (y1p - y0p);
    if area.abs() < 1e-12 {
        return;
    }
    let inv = 1.0 / area;
    let xa = (x0.min(x1).min(x2) - 0.5).ceil().max(0.0) as usize;
    let xb = (x0.max(x1).max(x2) - 0.5).floor().min(w as f32 - 1.0);
    let ya = (y0p.min(y1p).min(y2p) - y0 - 0.5).ceil().max(0.0) as usize;
    let yb = (y0p.max(y1p).max(y2p) - y0 - 0.5).floor().min(rows as f32 - 1.0);
    if xb < xa as f32 || yb < ya as f32 {
        return;
    }
    for yy in ya..=yb as usize {
        let py = yy as f32 + 0.5 + y0;
        for xx in xa..=xb as usize {
            let px = xx as f32 + 0.5;
            let w0 = ((x1 - px) * (y2p - py) - (x2 - px) * (y1p - py)) * inv;
            let w1 = ((x2 - px) * (y0p - py) - (x0 - px) * (y2p - py)) * inv;
            let w2 = 1.0 - w0 - w1;
            if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                continue;
            }
            let inv_z = w0 * z0 + w1 * z1 + w2 * z2;
            f(yy * w + xx, inv_z, t.c[0] * w0 + t.c[1] * w1 + t.c[2] * w2);
        }
    }
}

volcano_core::inventory::submit! {
    StageInfo {
        type_name: "render",
        table2: Table2Column::None,
        summary: "per frame: a PNG of the lava surface in temperature colours, the mountain and the smoke",
        params: Render::PARAMS,
        example: "lava = \"particles\"\ntemperature = false\nsmoke = false\nwidth_px = 64\nheight_px = 48",
    }
}
