//! `volcano export`: a frame's particles as PLY and VTK files that carry exactly the logged state.

use crate::common;

use common::*;
use volcano_core::Phase;
use volcano_io::export::{ExportError, Format, export_frame};

/// Reads a binary little-endian PLY written by the exporter: (property names and types, vertex count, data).
fn read_ply(path: &std::path::Path) -> (Vec<(String, String)>, usize, Vec<u8>) {
    let bytes = std::fs::read(path).expect("read");
    let end = bytes.windows(11).position(|w| w == b"end_header\n").expect("end_header") + 11;
    let header = std::str::from_utf8(&bytes[..end]).expect("ascii header");
    assert!(header.starts_with("ply\nformat binary_little_endian 1.0\n"), "{header}");
    let mut props = Vec::new();
    let mut count = 0;
    for line in header.lines() {
        let w: Vec<&str> = line.split_whitespace().collect();
        match w.as_slice() {
            ["element", "vertex", n] => count = n.parse().expect("count"),
            ["property", ty, name] => props.push((ty.to_string(), name.to_string())),
            _ => {}
        }
    }
    (props.into_iter().map(|(t, n)| (n, t)).collect(), count, bytes[end..].to_vec())
}

/// The last frame of a short lava run, exported as PLY, holds every lava particle in store order with its
/// position, id and temperature bit for bit; the VTK file has the same points; a missing frame is an error that
/// names the log and the frames it has.
#[test]
fn ply_and_vtk_carry_the_logged_particles() {
    let text = std::fs::read_to_string(repo().join("pipelines/smoke_plume.toml")).expect("read").replacen(
        "end_time_s = 3.0",
        "end_time_s = 0.1",
        1,
    );
    let out = temp_dir("export");
    let o = run_text("smoke_plume.toml", &text, &out).expect("run");
    let frames = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STATS).expect("stats");
    let last = frames.len() - 1;
    let files = export_frame(&o.log_path, last, Format::Ply, &out.join("ply")).expect("export");
    assert!(files.iter().any(|f| f.ends_with(format!("lava_frame{last:04}.ply"))), "{files:?}");
    let (props, n, data) = read_ply(&out.join("ply").join(format!("lava_frame{last:04}.ply")));
    let lava = o.pipeline.store().phase(Phase::Lava);
    assert_eq!(n, lava.len());
    let size = |t: &str| match t {
        "float" | "uint" => 4,
        "uchar" => 1,
        other => panic!("type {other}"),
    };
    let stride: usize = props.iter().map(|(_, t)| size(t)).sum();
    assert_eq!(data.len(), n * stride);
    let offset = |name: &str| {
        let k = props.iter().position(|(p, _)| p == name).unwrap_or_else(|| panic!("no {name} in {props:?}"));
        props[..k].iter().map(|(_, t)| size(t)).sum::<usize>()
    };
    let f32_at =
        |i: usize, o: usize| f32::from_le_bytes(data[i * stride + o..i * stride + o + 4].try_into().expect("4"));
    let (x, t, ids) = (lava.vec3("position").expect("x"), lava.f32("temperature").expect("T"), lava.ids());
    for i in 0..n {
        assert_eq!([f32_at(i, offset("x")), f32_at(i, offset("y")), f32_at(i, offset("z"))], x[i].to_array());
        assert_eq!(f32_at(i, offset("temperature")), t[i]);
        assert_eq!(u32::from_le_bytes(data[i * stride + offset("id")..][..4].try_into().expect("4")), ids[i]);
    }
    let files = export_frame(&o.log_path, last, Format::Vtk, &out.join("vtk")).expect("vtk");
    let vtk = std::fs::read_to_string(files.iter().find(|f| f.to_string_lossy().contains("lava")).expect("lava"))
        .expect("read");
    assert!(vtk.starts_with("# vtk DataFile Version 3.0\n"));
    assert!(vtk.contains(&format!("POINTS {n} float\n")) && vtk.contains("VECTORS velocity float\n"));
    assert!(vtk.contains("SCALARS temperature float 1\n"));
    match export_frame(&o.log_path, last + 5, Format::Ply, &out) {
        Err(e @ ExportError::NoFrame { .. }) => {
            let msg = e.to_string();
            assert!(msg.contains("run.mcap") && msg.contains(&format!("last frame is {last}")), "{msg}");
        }
        other => panic!("a missing frame must be an error: {other:?}"),
    }
}

/// A phase that does not change (the tray of the smoke plume) is logged once, at the first frame; every frame
/// still exports it whole from that snapshot. A phase that moves is logged at every frame.
#[test]
fn a_static_phase_is_logged_once_and_every_frame_exports_it() {
    let text = std::fs::read_to_string(repo().join("pipelines/smoke_plume.toml")).expect("read").replacen(
        "end_time_s = 3.0",
        "end_time_s = 0.1",
        1,
    );
    let out = temp_dir("export-static");
    let o = run_text("smoke_plume.toml", &text, &out).expect("run");
    let meta = volcano_io::run_log::read_metadata(&o.log_path).expect("metadata");
    assert_eq!(meta["particles"], "on_change");
    let frames = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STATS).expect("stats").len();
    assert!(frames >= 3, "{frames} frames");
    let count = |phase: &str| {
        volcano_io::read_points(&o.log_path, &format!("/volcano/particles/{phase}")).expect("points").len()
    };
    assert_eq!(count("boundary"), 1);
    assert_eq!(count("lava"), frames);
    let last = frames - 1;
    let files = export_frame(&o.log_path, last, Format::Ply, &out.join("ply")).expect("export");
    let b = out.join("ply").join(format!("boundary_frame{last:04}.ply"));
    assert!(files.contains(&b), "{files:?}");
    let (_, n, _) = read_ply(&b);
    assert_eq!(n, o.pipeline.store().phase(Phase::Boundary).len());
}

/// A phase that empties after it was logged gets an empty snapshot, so a later frame exports no stale particles;
/// an unchanged phase is not written again.
#[test]
fn a_phase_that_empties_exports_nothing_at_later_frames() {
    use volcano_core::{ParticleStore, SceneStats, attrs};
    let dir = temp_dir("export-empty");
    let path = dir.join("run.mcap");
    let meta = volcano_io::RunMeta {
        pipeline_file: "t".into(),
        pipeline_text: String::new(),
        seed: 0,
        threads: 1,
        snapshots: Default::default(),
    };
    let mut log = volcano_io::RunLog::create(&path, &meta).expect("log");
    let mut store = ParticleStore::new();
    let smoke = store.phase_mut(Phase::Smoke);
    smoke.ensure(&attrs::POSITION).expect("position");
    smoke.push_default(5);
    for (frame, keep) in [(0u64, true), (1, true), (2, false), (3, false)] {
        if !keep {
            let n = store.phase(Phase::Smoke).len();
            store.phase_mut(Phase::Smoke).retain_mask(&vec![false; n]);
        }
        let t = 0.1 * frame as f64;
        log.log_stats(frame, &SceneStats { time_s: t, step: frame, ..Default::default() }).expect("stats");
        log.log_particles(t, &store).expect("particles");
    }
    log.finish().expect("finish");
    let snaps = volcano_io::read_points(&path, "/volcano/particles/smoke").expect("points");
    assert_eq!(snaps.len(), 2, "written at frame 0 and when it emptied at frame 2");
    assert!(snaps[1].is_empty());
    let files = export_frame(&path, 1, Format::Ply, &dir.join("f1")).expect("frame 1 has the smoke");
    assert_eq!(read_ply(&files[0]).1, 5);
    match export_frame(&path, 3, Format::Ply, &dir.join("f3")) {
        Err(ExportError::NoParticles { .. }) => {}
        other => panic!("frame 3 has no particles: {other:?}"),
    }
}

/// Snapshots with their own cadence and stride: every second frame, every third particle; the statistics stay
/// every frame; a frame without a snapshot is refused by export naming the cadence; with snapshots off the log
/// has no particles at all.
#[test]
fn snapshots_have_their_own_cadence_and_stride() {
    use volcano_io::run_log::Snapshots;
    let text = std::fs::read_to_string(repo().join("pipelines/ballistic.toml")).expect("read");
    let input = volcano_run::PipelineInput::Text { name: "ballistic.toml".into(), text };
    let run = |dir: &std::path::Path, snapshots: Snapshots| {
        let opts =
            volcano_run::RunOptions { out_dir: dir.to_path_buf(), threads: Some(1), snapshots, ..Default::default() };
        volcano_run::run(&input, &opts, &volcano_core::run::Interrupt::new()).expect("run")
    };
    let (cadence_dir, off_dir) = (temp_dir("snap-cadence"), temp_dir("snap-off"));
    let o = run(&cadence_dir, Snapshots { every_frames: 2, stride: 3 });
    let stats = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STATS).expect("stats");
    let snaps = volcano_io::read_points(&o.log_path, "/volcano/particles/lava").expect("points");
    assert_eq!(stats.len() as u64, o.frames);
    assert_eq!(snaps.len() as u64, o.frames.div_ceil(2), "every second frame (the lava moves every frame)");
    let n = o.pipeline.store().phase(Phase::Lava).len();
    let dir = temp_dir("snap-cadence-export");
    let files = export_frame(&o.log_path, 2, Format::Ply, &dir).expect("frame 2 has a snapshot");
    assert_eq!(read_ply(&files[0]).1, n.div_ceil(3), "every third particle");
    match export_frame(&o.log_path, 1, Format::Ply, &dir) {
        Err(e @ ExportError::NotASnapshotFrame { .. }) => assert!(e.to_string().contains("every 2 frames"), "{e}"),
        other => panic!("frame 1 has no snapshot: {other:?}"),
    }
    let off = run(&off_dir, Snapshots { every_frames: 0, stride: 1 });
    let counts = channel_counts(&off.log_path);
    assert!(!counts.keys().any(|k| k.starts_with("/volcano/particles/")), "{counts:?}");
    assert_eq!(counts["/volcano/stats"], off.frames);
}

/// An evolving mountain (the small eruption's first 0.5 s): the log writes the mountain once in full and then
/// only the rows whose temperature changed, and every frame's export is that frame's mountain: the last
/// frame's boundary PLY has each particle's temperature of the end state, found by id, bit for bit.
#[test]
fn an_evolving_mountain_is_logged_as_its_changes_and_exports_whole() {
    let text = std::fs::read_to_string(repo().join("pipelines/eruption_small.toml")).expect("read").replacen(
        "end_time_s = 6.0",
        "end_time_s = 0.5",
        1,
    );
    let out = temp_dir("export-evolving");
    let o = run_text("eruption_small.toml", &text, &out).expect("run");
    let full = volcano_io::run_log::read_points(&o.log_path, "/volcano/particles/boundary").expect("full");
    let changes =
        volcano_io::run_log::read_points(&o.log_path, volcano_io::run_log::TOPIC_BOUNDARY_CHANGES).expect("changes");
    let rock = o.pipeline.store().phase(Phase::Boundary);
    let changed_rows: usize = changes.iter().map(|c| c.len()).sum();
    eprintln!(
        "evolving mountain: {} full snapshot(s) of {} particles, {} changes of {changed_rows} rows",
        full.len(),
        rock.len(),
        changes.len()
    );
    assert_eq!(full.len(), 1, "one full snapshot of the mountain");
    assert!(changes.len() >= 2 && changed_rows < rock.len(), "{} changes, {changed_rows} rows", changes.len());
    let frames = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STATS).expect("stats");
    let last = frames.len() - 1;
    export_frame(&o.log_path, last, Format::Ply, &out.join("ply")).expect("export");
    let (props, n, data) = read_ply(&out.join("ply").join(format!("boundary_frame{last:04}.ply")));
    assert_eq!(n, rock.len());
    let stride: usize = props.iter().map(|(_, t)| if t == "uchar" { 1 } else { 4 }).sum();
    let offset = |name: &str| {
        let k = props.iter().position(|(p, _)| p == name).unwrap_or_else(|| panic!("no {name} in {props:?}"));
        props[..k].iter().map(|(_, t)| if t == "uchar" { 1 } else { 4 }).sum::<usize>()
    };
    let at = |i: usize, o: usize| -> [u8; 4] { data[i * stride + o..i * stride + o + 4].try_into().expect("4") };
    let by_id: std::collections::HashMap<u32, f32> = (0..n)
        .map(|i| (u32::from_le_bytes(at(i, offset("id"))), f32::from_le_bytes(at(i, offset("temperature")))))
        .collect();
    let (ids, t) = (rock.ids(), rock.f32("temperature").expect("T"));
    let warmed = (0..rock.len()).filter(|&i| t[i] > 300.0).count();
    assert!(warmed > 50, "the rock warmed: {warmed} particles");
    for i in 0..rock.len() {
        assert_eq!(by_id[&ids[i]], t[i], "particle {} at the last frame", ids[i]);
    }
}
