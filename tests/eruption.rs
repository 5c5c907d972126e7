//! The eruption scene (the paper's Fig. 8 and Table 2), as the embedded default runs it: every output frame
//! writes a surface mesh (PLY) and an image (PNG) and logs the Table 2 columns; the lava crusts and solidifies
//! low on the flank, and the second eruption melts some of the crust again.

use crate::common;

use common::*;
use volcano_core::{Phase, attrs};

fn eruption_text() -> String {
    std::fs::read_to_string(repo().join("pipelines/eruption_small.toml")).expect("read")
}

/// A PLY element: name, count and properties as (type, name).
type Element = (String, usize, Vec<(String, String)>);

/// The header of a binary PLY: its elements, and the header's length.
fn ply_header(bytes: &[u8]) -> (Vec<Element>, usize) {
    let end = bytes.windows(11).position(|w| w == b"end_header\n").expect("end_header") + 11;
    let text = std::str::from_utf8(&bytes[..end]).expect("ascii header");
    let mut elements: Vec<Element> = Vec::new();
    for line in text.lines() {
        let f: Vec<&str> = line.split_whitespace().collect();
        match f.as_slice() {
            ["element", name, n] => elements.push((name.to_string(), n.parse().expect("count"), Vec::new())),
            ["property", "list", ..] => {
                elements.last_mut().expect("element").2.push(("list".into(), f[4].to_string()));
            }
            ["property", ty, name] => elements.last_mut().expect("element").2.push((ty.to_string(), name.to_string())),
            _ => {}
        }
    }
    (elements, end)
}

#[test]
fn every_frame_writes_a_mesh_an_image_and_the_table_2_columns() {
    let text = eruption_text().replacen("end_time_s = 6.0", "end_time_s = 0.8", 1).replacen(
        "output_every_s = 0.1",
        "output_every_s = 0.4",
        1,
    );
    let out = temp_dir("eruption-frames");
    let o = run_text("eruption_small.toml", &text, &out).expect("run");
    assert_eq!(o.frames, 3);
    let rows = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_FRAMES).expect("frames");
    assert_eq!(rows.len(), 3);
    let last = &rows[2];
    let lava = o.pipeline.store().phase(Phase::Lava).len() as u64;
    assert_eq!(last["lava_total"].as_u64(), Some(lava));
    assert_eq!(last["lava_fluid"].as_u64().expect("fluid") + last["lava_solid"].as_u64().expect("solid"), lava);
    assert_eq!(last["mountain"].as_u64(), Some(o.pipeline.store().phase(Phase::Boundary).len() as u64));
    assert!(last["smoke"].as_u64().expect("smoke") > 0, "hot lava smokes: {last}");
    for key in ["heat_transition_s", "simulation_s", "surface_s"] {
        assert!(last[key].as_f64().expect(key) > 0.0, "{key}: {last}");
    }
    assert!(last["simulation_s"].as_f64() > last["heat_transition_s"].as_f64());
    let files: Vec<&str> = last["files"].as_array().expect("files").iter().filter_map(|f| f.as_str()).collect();
    assert_eq!(files.len(), 2, "{files:?}");

    // The mesh: a valid binary PLY whose size matches its header, with temperatures in the lava's range.
    let ply = std::fs::read(out.join("surface_extraction/00002.ply")).expect("ply");
    let (elements, header) = ply_header(&ply);
    let (ref vname, nv, ref vprops) = elements[0];
    let (ref fname, nf, _) = elements[1];
    assert_eq!((vname.as_str(), fname.as_str()), ("vertex", "face"));
    assert!(nv > 100 && nf > 100, "{nv} vertices, {nf} faces");
    let stride: usize = vprops.iter().map(|(ty, _)| if ty == "uchar" { 1 } else { 4 }).sum();
    assert_eq!(ply.len(), header + nv * stride + nf * (1 + 12 + 1 + 4), "file size against header");
    let names: Vec<&str> = vprops.iter().map(|p| p.1.as_str()).collect();
    assert_eq!(names, ["x", "y", "z", "nx", "ny", "nz", "red", "green", "blue", "temperature", "solid_fraction"]);
    let t_off = 6 * 4 + 3;
    let t = o.pipeline.store().phase(Phase::Lava).f32(attrs::TEMPERATURE.name).expect("T");
    let (lo, hi) = t.iter().fold((f32::MAX, f32::MIN), |(a, b), v| (a.min(*v), b.max(*v)));
    for v in 0..nv {
        let o = header + v * stride + t_off;
        let tv = f32::from_le_bytes([ply[o], ply[o + 1], ply[o + 2], ply[o + 3]]);
        assert!(tv >= lo - 1e-2 && tv <= hi + 1e-2, "vertex {v}: {tv} K outside the lava's {lo}..{hi} K");
    }

    // Each face's temperature is the mean of its vertices' (the paper's mesh temperature).
    let f32_at = |o: usize| f32::from_le_bytes([ply[o], ply[o + 1], ply[o + 2], ply[o + 3]]);
    let faces = header + nv * stride;
    for f in [0, nf / 2, nf - 1] {
        let o = faces + f * 18;
        assert_eq!(ply[o], 3);
        let idx: Vec<usize> = (0..3)
            .map(|k| i32::from_le_bytes(ply[o + 1 + 4 * k..o + 5 + 4 * k].try_into().expect("4")) as usize)
            .collect();
        let mean = idx.iter().map(|&v| f32_at(header + v * stride + t_off)).sum::<f32>() / 3.0;
        assert!(
            (f32_at(o + 14) - mean).abs() < 1e-3,
            "face {f}: {} K against the vertex mean {mean} K",
            f32_at(o + 14)
        );
    }

    // The image: the configured size, sky at the top, glowing lava somewhere.
    let img = image::open(out.join("render/00002.png")).expect("png").to_rgb8();
    assert_eq!(img.dimensions(), (960, 540));
    let sky = img.get_pixel(5, 5);
    assert!(sky[2] > sky[0], "sky is blue at the top: {sky:?}");
    let glowing = img.pixels().filter(|p| p[0] > 200 && p[1] > 60 && p[2] < 120).count();
    assert!(glowing > 500, "{glowing} glowing lava pixels");
    let rock = img.pixels().filter(|p| p[0].abs_diff(p[1]) < 25 && p[0] > 40 && p[0] < 160).count();
    assert!(rock > 50_000, "{rock} rock pixels");
}

/// The whole small eruption (6 s): the lava stays bounded (no explosion), cools against the rock (at 300 K,
/// evolving) and solidifies where it has run furthest, low on the flank, while it stays fluid near the vent; the
/// second eruption (3.0-4.2 s) runs over the crust and melts some of it. The rock under the lava warms, the
/// rock away from it keeps its 300 K, and every frame logs the mountain's temperature range. (Measured: 217
/// solid of 1659 at 6 s, 9 particles re-melted, all after 3 s; the rock up to 967 K; the fastest particle under
/// 4 m/s. Over the fixed 600 K rock before: 379 solid, 17 re-melted.)
#[test]
fn the_lava_crusts_low_on_the_flank_and_the_second_eruption_remelts_some() {
    let out = temp_dir("eruption-full");
    let o = run_text("eruption_small.toml", &eruption_text(), &out).expect("run");
    let stats = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STATS).expect("stats");
    for f in &stats {
        assert!(f["max_speed_m_s"].as_f64().expect("speed") < 8.0, "a spray: {f}");
    }
    let lava = o.pipeline.store().phase(Phase::Lava);
    let x = lava.vec3(attrs::POSITION.name).expect("x");
    let st = lava.u8(attrs::STATE.name).expect("state");
    let solid: Vec<f32> = (0..x.len()).filter(|&i| attrs::is_solid(st[i])).map(|i| x[i].y).collect();
    let fluid: Vec<f32> = (0..x.len()).filter(|&i| !attrs::is_solid(st[i])).map(|i| x[i].y).collect();
    assert!(x.len() > 1000, "{} lava particles", x.len());
    assert!(solid.len() > 100, "{} solid", solid.len());
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
    assert!(mean(&solid) < mean(&fluid), "solid at {} m, fluid at {} m", mean(&solid), mean(&fluid));
    assert!(mean(&solid) < 0.7, "the crust lies low on the flank: {} m", mean(&solid));
    let steps = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STEPS).expect("steps");
    let (mut early, mut late) = (0.0, 0.0);
    for s in &steps {
        let t = s["time_s"].as_f64().expect("t");
        for st in s["stages"].as_array().expect("stages") {
            if st["name"] == "state_transition" {
                let m = st["counters"]["melted"].as_f64().expect("melted");
                if t < 3.0 { early += m } else { late += m }
            }
        }
    }
    eprintln!("eruption: {late} remelted after the second eruption, {early} before");
    assert!(late > 0.0, "the second eruption melts some crust");
    assert_eq!(early, 0.0, "nothing melts before the second eruption");
    // The rock warms under the lava and nowhere else: the frames' mountain range starts at 300 K, its top rises
    // toward the lava's contact temperature (about 970 K), its bottom stays at 300 K.
    let range = |f: &serde_json::Value| {
        (
            f["temperature_min_k"]["boundary"].as_f64().expect("min"),
            f["temperature_max_k"]["boundary"].as_f64().expect("max"),
        )
    };
    let (first, last) = (range(&stats[0]), range(stats.last().expect("frames")));
    eprintln!("eruption: {} solid of {}; rock range {first:?} K at 0 s, {last:?} K at 6 s", solid.len(), x.len());
    assert_eq!(first, (300.0, 300.0), "the rock starts at 300 K");
    assert!(last.0 == 300.0 && last.1 > 800.0 && last.1 < 1100.0, "the rock under the lava warms: {last:?} K");
    // Every frame's surface is closed, manifold and oriented (before the case table kept its triangles out of
    // the cube faces, 18 of these 61 frames had two triangles back to back in an ambiguous face).
    let frames = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_FRAMES).expect("frames");
    let mut meshed = 0;
    for f in &frames {
        for st in f["frame_stages"].as_array().expect("frame stages") {
            if st["name"] == "surface_extraction" && st["counters"]["triangles"].as_f64() > Some(0.0) {
                meshed += 1;
                let edges = (st["counters"]["open_edges"].as_f64(), st["counters"]["bad_edges"].as_f64());
                assert_eq!(edges, (Some(0.0), Some(0.0)), "frame {}: {st}", f["frame"]);
            }
        }
    }
    assert!(meshed >= 60, "{meshed} frames with a surface");
    let events = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_EVENTS).expect("events");
    assert!(events.iter().all(|e| e["kind"] != "warning"), "{events:?}");
}

/// Bad settings of the frame stages stop the build with the file, line, stage and key.
#[test]
fn bad_frame_stage_settings_name_stage_and_key() {
    let base = eruption_text();
    let cases = [
        ("fov_deg = 38.0", "fov_deg = 0.0", "render", "fov_deg"),
        ("cube_size_radii = 1.0", "cube_size_radii = 1.0\niso_threshold = 1.5", "surface_extraction", "iso_threshold"),
        (
            "cube_size_radii = 1.0",
            "cube_size_radii = 1.0\ncolor_map = [[1200.0, [0, 0, 0]], [1000.0, [255, 255, 255]]]",
            "surface_extraction",
            "ascend",
        ),
        ("fov_deg = 38.0", "fov_deg = 38.0\nsupersample = 9", "render", "supersample"),
    ];
    for (from, to, stage, key) in cases {
        assert!(base.contains(from), "{from}");
        let text = base.replacen(from, to, 1);
        let input = volcano_run::PipelineInput::Text { name: "eruption_small.toml".into(), text };
        let e = volcano_run::build(&input, Some(1)).expect_err("bad setting").to_string();
        assert!(e.contains("eruption_small.toml:") && e.contains(stage) && e.contains(key), "{e}");
    }
}

/// A scene without lava temperatures or a surface stage renders its fluid as lit particles: the dam break with a
/// `render` stage (`lava = "particles"`, `temperature = false`, `smoke = false`) writes water-blue frames.
#[test]
fn a_scene_without_surfaces_renders_its_particles() {
    let text = std::fs::read_to_string(repo().join("pipelines/dam_break.toml")).expect("read")
        + "\n[[stage]]\ntype = \"render\"\nlava = \"particles\"\ntemperature = false\nsmoke = false\n\
           width_px = 320\nheight_px = 180\n";
    let out = temp_dir("render-particles");
    let input = volcano_run::PipelineInput::Text { name: "dam_render.toml".into(), text };
    let opts = volcano_run::RunOptions {
        out_dir: out.to_path_buf(),
        threads: Some(2),
        max_steps: Some(3),
        ..Default::default()
    };
    volcano_run::run(&input, &opts, &volcano_core::run::Interrupt::new()).expect("run");
    let img = image::open(out.join("render/00000.png")).expect("png").to_rgb8();
    assert_eq!(img.dimensions(), (320, 180));
    // Water (sRGB 40, 105, 190 lit) and not sky (red 118 and above).
    let water = img.pixels().filter(|p| p[0] < 90 && p[2] > 60 && p[2] > p[0] + 50).count();
    assert!(water > 500, "{water} water pixels");
}

/// The render splats the mountain's depth and visible surfels before the first step (setup, not the first
/// frame) and keeps them between frames while the camera and the mountain do not change, only recolouring them:
/// a frame from the kept layer is byte for byte the frame of a layer splatted in that frame (the hot rock's glow
/// included), and moving a mountain particle rebuilds the layer.
#[test]
fn the_kept_mountain_layer_draws_the_same_frame_as_a_fresh_render() {
    use volcano_core::ArtifactData;
    let text = r#"
[scene]
domain_min_m = [-1.2, -0.2, -1.2]
domain_max_m = [1.2, 1.5, 1.2]
spacing_m = 0.03
end_time_s = 0.1
output_every_s = 0.1
time_step = { policy = "fixed", dt_s = 0.01 }

[[block]]
type = "boundary_heightfield"
min_m = [-1.0, -1.0]
max_m = [1.0, 1.0]
height = { shape = "gaussian", centre_m = [0.0, 0.0], peak_m = 0.8, sigma_m = 0.5, crater_depth_m = 0.2, crater_sigma_m = 0.12 }
layers = 2
temperature_k = 600.0

[[stage]]
type = "render"
lava = "none"
smoke = false
width_px = 160
height_px = 96
eye_m = [1.8, 1.4, 2.1]
look_at_m = [0.0, 0.3, 0.0]
"#;
    let build = || volcano_io::parse("layer.toml", text).and_then(|l| l.build(Some(2))).expect("builds").0;
    let render = |p: &mut volcano_core::Pipeline| {
        let f = p.frame().expect("frame");
        let built = f.stages[0].report.counters["mountain_layer_built"];
        let seen = f.stages[0].report.counters["mountain_seen"];
        match &f.artifacts[0].data {
            ArtifactData::Image(img) => (img.rgb.clone(), built, seen),
            other => panic!("not an image: {other:?}"),
        }
    };
    // Heat the rock within 0.25 m of the crater: it glows in the colour map.
    let heat = |p: &mut volcano_core::Pipeline| {
        let b = p.store_mut().phase_mut(Phase::Boundary);
        let x: Vec<f32> = b.vec3("position").expect("x").iter().map(|x| x.x * x.x + x.z * x.z).collect();
        let t = b.f32_mut("temperature").expect("t");
        for (t, r2) in t.iter_mut().zip(x) {
            if r2 < 0.0625 {
                *t = 1400.0;
            }
        }
    };
    // Moves one mountain particle a little, so that the layer splatted at setup no longer fits.
    let nudge = |p: &mut volcano_core::Pipeline| {
        p.store_mut().phase_mut(Phase::Boundary).vec3_mut("position").expect("x")[0].y += 0.01;
    };
    let mut kept = build();
    let (cold, built, seen) = render(&mut kept);
    assert_eq!(built, 0.0, "the layer was splatted at setup");
    let n = kept.store().phase(Phase::Boundary).len() as f64;
    assert!(seen > 0.05 * n && seen < 0.6 * n, "{seen} of {n} surfels seen");
    nudge(&mut kept);
    let (_, built, _) = render(&mut kept);
    assert_eq!(built, 1.0, "a moved mountain particle rebuilds the layer");
    heat(&mut kept);
    let (hot, built, _) = render(&mut kept);
    assert_eq!(built, 0.0, "same camera, same mountain: the layer is kept");
    let mut fresh = build();
    nudge(&mut fresh);
    heat(&mut fresh);
    let (hot_fresh, built, _) = render(&mut fresh);
    assert_eq!(built, 1.0);
    assert!(hot == hot_fresh, "the kept layer draws the frame of a layer splatted in the frame");
    let changed = cold.chunks(3).zip(hot.chunks(3)).filter(|(a, b)| a != b).count();
    assert!(changed > 100, "the hot rock shows: {changed} pixels changed");
}

/// `eruption_small.toml` with the smoke on its own substeps (`time_step.subcycle = "smoke"`, the smoke's lists
/// from a second neighbour search).
pub(crate) fn subcycled_eruption() -> String {
    let text = eruption_text();
    let split = text
        .replace(
            "pairs = [[\"lava\", \"lava\"], [\"lava\", \"boundary\"], [\"smoke\", \"smoke\"], [\"smoke\", \"boundary\"]]",
            "pairs = [[\"lava\", \"lava\"], [\"lava\", \"boundary\"]]",
        )
        .replace(
            "[[stage]]\ntype = \"smoke_dynamics\"",
            "[[stage]]\ntype = \"neighbor_search\"\nname = \"smoke_neighbors\"\npairs = [[\"smoke\", \"smoke\"], [\"smoke\", \"boundary\"]]\noutside = \"remove\"\n\n[[stage]]\ntype = \"smoke_dynamics\"",
        )
        .replace(
            "max_dt_s = 2e-3 }",
            "max_dt_s = 2e-3, subcycle = \"smoke\" }",
        );
    assert_ne!(split, text, "the file changed shape: {text}");
    split
}

/// Steps `text` to `end_s` (2 threads); returns the pipeline and each step's smoke substeps.
fn stepped(name: &str, text: &str, end_s: f64) -> (volcano_core::Pipeline, Vec<u32>) {
    let input = volcano_run::PipelineInput::Text {
        name: name.into(),
        text: text.replace("end_time_s = 6.0", &format!("end_time_s = {end_s}")),
    };
    let mut p = volcano_run::build(&input, Some(2)).expect("build").0;
    let mut substeps = Vec::new();
    while !p.finished() {
        let r = p.step().expect("step");
        let k = r.stages.iter().find(|t| t.name == "smoke_dynamics").and_then(|t| t.report.counters.get("substeps"));
        substeps.push(k.map_or(1, |&k| k as u32));
    }
    (p, substeps)
}

/// The columns that carry the scene's state, bit for bit.
fn state_bits(p: &volcano_core::Pipeline) -> Vec<(Phase, &'static str, Vec<u32>)> {
    let mut out = Vec::new();
    for ph in [Phase::Lava, Phase::Smoke, Phase::Boundary] {
        let s = p.store().phase(ph);
        for name in [attrs::POSITION.name, attrs::VELOCITY.name] {
            if let Ok(v) = s.vec3(name) {
                out.push((ph, name, v.iter().flat_map(|x| x.to_array().map(f32::to_bits)).collect()));
            }
        }
        for name in [attrs::TEMPERATURE.name, attrs::DENSITY.name] {
            if let Ok(v) = s.f32(name) {
                out.push((ph, name, v.iter().map(|x| x.to_bits()).collect()));
            }
        }
    }
    out
}

/// Smoke slower than the lava's CFL limit keeps one substep a step, and the split, subcycled file is then the
/// one-clock file bit for bit: every position, velocity, temperature and density of lava, smoke and rock after
/// the first 0.8 s (the first pulse, smoke rising from 0.05 s on).
#[test]
fn one_smoke_substep_a_step_is_the_one_clock_run_bit_for_bit() {
    let (one, _) = stepped("eruption_small.toml", &eruption_text(), 0.8);
    let (sub, substeps) = stepped("subcycled.toml", &subcycled_eruption(), 0.8);
    assert_eq!(one.step_index(), sub.step_index());
    assert!(substeps.iter().all(|&k| k == 1), "{substeps:?}");
    assert!(sub.store().phase(Phase::Smoke).len() > 100, "smoke rose: {}", sub.store().phase(Phase::Smoke).len());
    let (a, b) = (state_bits(&one), state_bits(&sub));
    assert_eq!(a.len(), b.len());
    for ((ph, name, x), (_, _, y)) in a.iter().zip(&b) {
        assert!(x == y, "{ph}.{name} differs");
    }
}

/// Smoke faster than the lava (13 times the file's buoyancy: an ideal gas's 1 / 300 K) sets the steps of the
/// one-clock run; subcycled, the lava keeps its own steps (the 2 ms cap: 400 for 0.8 s) while the smoke takes 2-3
/// substeps of its own limit in most of them. (Measured over the file's 6 s at 1/6 of the paper's counts the
/// same way: 1000 steps against 1981.)
#[test]
fn fast_smoke_takes_substeps_and_leaves_the_lava_its_steps() {
    let fast = "smoke_buoyancy_1_k = 3.3e-3";
    let one_clock = eruption_text().replace("smoke_buoyancy_1_k = 2.5e-4", fast);
    assert_ne!(one_clock, eruption_text(), "the file sets the buoyancy");
    let (one, _) = stepped("eruption_small.toml", &one_clock, 0.8);
    let sub_text = subcycled_eruption().replace("smoke_buoyancy_1_k = 2.5e-4", fast);
    let (sub, substeps) = stepped("subcycled.toml", &sub_text, 0.8);
    assert_eq!(sub.step_index(), 400, "the lava's steps at the cap");
    let many = substeps.iter().filter(|&&k| k >= 2).count();
    eprintln!("fast smoke: {many} steps of 2 substeps or more, the most {:?}", substeps.iter().max());
    assert!(one.step_index() > 440, "the smoke set the one-clock steps: {}", one.step_index());
    assert!(many > 40, "smoke substeps: {substeps:?}");
    // The smoke as a whole rose as far either way: its mean height within 5 % and its count within 5 % (the
    // lava's different steps move the smoke's sources a little).
    let mean_y = |p: &volcano_core::Pipeline| {
        let x = p.store().phase(Phase::Smoke).vec3(attrs::POSITION.name).expect("x");
        (x.iter().map(|x| f64::from(x.y)).sum::<f64>() / x.len() as f64, x.len())
    };
    let ((a, na), (b, nb)) = (mean_y(&one), mean_y(&sub));
    eprintln!(
        "fast smoke: {} one-clock steps, {} subcycled; mean smoke height {a:.3} / {b:.3} m, {na} / {nb} particles",
        one.step_index(),
        sub.step_index()
    );
    assert!((na as f64 / nb as f64 - 1.0).abs() < 0.05, "smoke particles {na} against {nb}");
    assert!((a - b).abs() < 0.05 * a.abs(), "mean smoke height {a} against {b} m");
}
