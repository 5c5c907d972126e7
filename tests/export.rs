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
    let out = temp_dir("export");
    let o = run_pipeline_file("smoke_plume.toml", &["scene.end_time_s=0.1"], &out).expect("run");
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
    let out = temp_dir("export-static");
    let o = run_pipeline_file("smoke_plume.toml", &["scene.end_time_s=0.1"], &out).expect("run");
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
    let out = temp_dir("export-evolving");
    let o = run_pipeline_file("eruption_small.toml", &["scene.end_time_s=0.5"], &out).expect("run");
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

/// The `DataSet` entries of a `.pvd` collection: (time in seconds, file name).
fn read_pvd(path: &std::path::Path) -> Vec<(f64, String)> {
    let text = std::fs::read_to_string(path).expect("pvd");
    assert!(text.contains("<VTKFile type=\"Collection\"") && text.trim_end().ends_with("</VTKFile>"), "{text}");
    let attr = |line: &str, key: &str| -> String {
        let start = line.find(&format!("{key}=\"")).unwrap_or_else(|| panic!("no {key} in {line}")) + key.len() + 2;
        line[start..].split('"').next().expect("value").to_string()
    };
    text.lines()
        .filter(|l| l.contains("<DataSet "))
        .map(|l| (attr(l, "timestep").parse().expect("time"), attr(l, "file")))
        .collect()
}

/// A `.vtp` file read back with `vtkio`: its one piece.
fn read_vtp(path: &std::path::Path) -> vtkio::model::PolyDataPiece {
    use vtkio::model::{DataSet, Piece};
    let vtk = vtkio::Vtk::import(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let DataSet::PolyData { pieces, .. } = vtk.data else { panic!("{}: not PolyData", path.display()) };
    match pieces.into_iter().next() {
        Some(Piece::Inline(p)) => *p,
        _ => panic!("{}: no inline piece", path.display()),
    }
}

/// A named point array of a piece as f32 values, with its number of components.
fn vtp_array(piece: &vtkio::model::PolyDataPiece, name: &str) -> (u32, Vec<f64>) {
    use vtkio::model::Attribute;
    let a = piece
        .data
        .point
        .iter()
        .find_map(|a| match a {
            Attribute::DataArray(d) if d.name == name => Some(d),
            _ => None,
        })
        .unwrap_or_else(|| panic!("no array {name}"));
    (a.elem.num_comp(), a.data.cast_into::<f64>().expect("numbers"))
}

/// `volcano export --all --format vtp` on the small eruption's first 0.5 s (lava, an evolving mountain, smoke):
/// one pass writes every frame of every phase, and a `.pvd` collection per phase lists each frame (from the
/// phase's first) with the time of the statistics in seconds. The last lava file holds the store's particles in
/// order, bit for bit, with vertex cells and every attribute as a named array (velocity with three components);
/// the mountain is written only at the frames where it changed and its last file is the end state by id; the
/// run's surface meshes come as VTP with every attribute (normals, colour, temperature, solid share per point;
/// solid and temperature per triangle) and a collection of their own, and one that is gone is an error naming
/// it; a range writes just its frames. All frames in one pass give the same PLY bytes as one frame at a time.
#[test]
fn every_frame_in_one_pass_as_vtp_with_a_time_series_for_paraview() {
    use volcano_io::export::{Frames, Up, export};
    let out = temp_dir("export-vtp");
    let o = run_pipeline_file("eruption_small.toml", &["scene.end_time_s=0.5"], &out).expect("run");
    let stats = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STATS).expect("stats");
    let times: Vec<f64> = stats.iter().map(|f| f["time_s"].as_f64().expect("time")).collect();
    let calls = std::sync::Mutex::new(Vec::new());
    let vtp_dir = out.join("vtp");
    let done = export(&o.log_path, Frames::All, Format::Vtp, Up::Y, &vtp_dir, &|d, t| {
        calls.lock().expect("lock").push((d, t))
    })
    .expect("export");
    assert_eq!(done.frames, times.len());
    assert_eq!(calls.lock().expect("lock").last(), Some(&(times.len(), times.len())));
    let names: Vec<String> =
        done.collections.iter().map(|p| p.file_name().expect("name").to_string_lossy().into_owned()).collect();
    assert!(names.contains(&"lava.pvd".to_string()) && names.contains(&"boundary.pvd".to_string()), "{names:?}");

    let lava = read_pvd(&vtp_dir.join("lava.pvd"));
    // From the first frame with lava (the vent opens at t = 0: frame 0 has none), one time step per frame.
    let first = times.len() - lava.len();
    assert!(first <= 1, "{} of {} frames", lava.len(), times.len());
    assert_eq!(lava.iter().map(|e| e.0).collect::<Vec<_>>(), times[first..], "the frames' times in seconds");
    let last = times.len() - 1;
    let newest = &lava.last().expect("lava frames").1;
    assert_eq!(newest, &format!("lava_frame{last:04}.vtp"));
    let piece = read_vtp(&vtp_dir.join(newest));
    let store = o.pipeline.store().phase(Phase::Lava);
    let n = store.len();
    assert!(n > 100, "{n} lava particles");
    assert_eq!(piece.num_points(), n);
    assert_eq!(piece.verts.as_ref().map(|v| v.num_cells()), Some(n), "one vertex cell per particle");
    let points = piece.points.cast_into::<f32>().expect("points");
    let x = store.vec3("position").expect("x");
    for i in 0..n {
        assert_eq!(points[3 * i..3 * i + 3], x[i].to_array(), "particle {i}");
    }
    let (k, t) = vtp_array(&piece, "temperature");
    assert_eq!(k, 1);
    assert!(t.iter().zip(store.f32("temperature").expect("T")).all(|(a, b)| *a == f64::from(*b)));
    let (k, v) = vtp_array(&piece, "velocity");
    assert_eq!((k, v.len()), (3, 3 * n));
    let (_, ids) = vtp_array(&piece, "id");
    assert!(ids.iter().zip(store.ids()).all(|(a, b)| *a == f64::from(*b)));
    vtp_array(&piece, "state");

    let rock = read_pvd(&vtp_dir.join("boundary.pvd"));
    assert_eq!(rock.iter().map(|e| e.0).collect::<Vec<_>>(), times, "the mountain at every frame");
    let files: std::collections::BTreeSet<&String> = rock.iter().map(|e| &e.1).collect();
    let written = done.files.iter().filter(|f| f.to_string_lossy().contains("boundary_frame")).count();
    assert_eq!(files.len(), written, "each mountain file is named in the collection");
    let piece = read_vtp(&vtp_dir.join(&rock[last].1));
    let mountain = o.pipeline.store().phase(Phase::Boundary);
    let (_, ids) = vtp_array(&piece, "id");
    let (_, temp) = vtp_array(&piece, "temperature");
    let by_id: std::collections::HashMap<u32, f64> = ids.iter().map(|&i| i as u32).zip(temp).collect();
    let t = mountain.f32("temperature").expect("T");
    assert!(t.iter().filter(|&&t| t > 300.0).count() > 50, "the rock warmed");
    for (i, id) in mountain.ids().iter().enumerate() {
        assert_eq!(by_id[id], f64::from(t[i]), "mountain particle {id} at the last frame");
    }

    // The surfaces the run wrote (PLY, beside the log) as VTP with every attribute, and their collection.
    let surface = read_pvd(&vtp_dir.join("surface_extraction.pvd"));
    assert_eq!(surface.iter().map(|e| e.0).collect::<Vec<_>>(), times, "a surface at every frame");
    let ply = out.join("surface_extraction").join(format!("{last:05}.ply"));
    let mesh = volcano_io::frame_files::read_mesh_ply(&ply).expect("the run's PLY");
    let (props, verts, _) = read_ply(&ply);
    assert!(verts > 100 && mesh.positions.len() == verts && props.iter().any(|p| p.0 == "temperature"));
    let piece = read_vtp(&vtp_dir.join(&surface[last].1));
    assert_eq!(piece.num_points(), verts);
    assert_eq!(piece.polys.as_ref().map(|p| p.num_cells()), Some(mesh.triangles.len()));
    let points = piece.points.cast_into::<f32>().expect("points");
    assert!(mesh.positions.iter().enumerate().all(|(i, p)| points[3 * i..3 * i + 3] == p.to_array()));
    for (name, comps) in [("normals", 3), ("color", 3), ("temperature", 1), ("solid_fraction", 1)] {
        assert_eq!(vtp_array(&piece, name).0, comps, "{name}");
    }
    let (_, t) = vtp_array(&piece, "temperature");
    assert!(t.iter().zip(&mesh.temperature_k).all(|(a, b)| *a == f64::from(*b)));
    let cells: Vec<&str> = piece
        .data
        .cell
        .iter()
        .filter_map(|a| match a {
            vtkio::model::Attribute::DataArray(d) => Some(d.name.as_str()),
            _ => None,
        })
        .collect();
    assert_eq!(cells, ["solid", "temperature"]);

    // z-up: every position and vector turned about x, (x, y, z) -> (x, -z, y): the particles' positions, the
    // lava's velocity, the mountain's normals, the surface's vertices and normals.
    let z_dir = out.join("z");
    export(&o.log_path, Frames::Range(last, last), Format::Vtp, Up::Z, &z_dir, &|_, _| {}).expect("z-up");
    let turned = |name: &str, array: Option<&str>| {
        let (y_up, z_up) = (read_vtp(&vtp_dir.join(name)), read_vtp(&z_dir.join(name)));
        let pick = |p: &vtkio::model::PolyDataPiece| match array {
            None => p.points.cast_into::<f32>().expect("points").into_iter().map(f64::from).collect(),
            Some(a) => vtp_array(p, a).1,
        };
        let (a, b) = (pick(&y_up), pick(&z_up));
        assert!(a.len() == b.len() && a.len() > 3, "{name} {array:?}");
        for (p, q) in a.chunks(3).zip(b.chunks(3)) {
            assert_eq!([q[0], q[1], q[2]], [p[0], -p[2], p[1]], "{name} {array:?}");
        }
    };
    turned(newest, None);
    turned(newest, Some("velocity"));
    turned(&rock[last].1, Some("normal"));
    turned(&surface[last].1, None);
    turned(&surface[last].1, Some("normals"));

    let range =
        export(&o.log_path, Frames::Range(1, 2), Format::Ply, Up::Y, &out.join("range"), &|_, _| {}).expect("range");
    assert_eq!(range.frames, 2);
    assert!(range.files.iter().all(|f| {
        let f = f.to_string_lossy();
        f.contains("_frame0001.ply") || f.contains("_frame0002.ply")
    }));
    match export(&o.log_path, Frames::Range(last + 1, last + 3), Format::Ply, Up::Y, &out.join("none"), &|_, _| {}) {
        Err(e @ ExportError::NoFrame { .. }) => assert!(e.to_string().contains(&format!("last frame is {last}"))),
        other => panic!("a range past the end is an error: {other:?}"),
    }
    // A surface file the log names but that is gone is an error naming it.
    std::fs::remove_file(&ply).expect("remove a frame's mesh");
    match export(&o.log_path, Frames::All, Format::Vtp, Up::Y, &out.join("gone"), &|_, _| {}) {
        Err(e @ ExportError::Io { .. }) => assert!(e.to_string().contains(&format!("{last:05}.ply")), "{e}"),
        other => panic!("a missing surface file is an error: {other:?}"),
    }
    let all = export(&o.log_path, Frames::All, Format::Ply, Up::Y, &out.join("all"), &|_, _| {}).expect("all as PLY");
    for frame in 0..=last {
        for f in export_frame(&o.log_path, frame, Format::Ply, &out.join("one")).expect("one frame") {
            let same = out.join("all").join(f.file_name().expect("name"));
            assert!(all.files.contains(&same), "{} in the one-pass export", same.display());
            assert_eq!(std::fs::read(&f).expect("one"), std::fs::read(&same).expect("all"), "{}", f.display());
        }
    }
}

/// The command line: `--all` and `--frames A..B` write their frames and the collections and say how many;
/// `--frame` with `--all`, a backwards range and an unknown format are refused with a non-zero exit and a
/// message naming the flag.
#[test]
fn the_export_command_takes_one_frame_a_range_or_all() {
    let out = temp_dir("export-cli");
    let o = run_pipeline_file("ballistic.toml", &[] as &[&str], &out).expect("run");
    let frames = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STATS).expect("stats").len();
    let volcano = |args: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_volcano"))
            .arg("export")
            .arg(&o.log_path)
            .args(args)
            .output()
            .expect("volcano export")
    };
    let dir = out.join("vtp");
    let all = volcano(&["--all", "--format", "vtp", "--quiet", "--out", dir.to_str().expect("utf-8")]);
    let stdout = String::from_utf8_lossy(&all.stdout);
    let stderr = String::from_utf8_lossy(&all.stderr);
    assert!(all.status.success(), "{stderr}");
    assert!(stdout.lines().any(|l| l.ends_with("lava.pvd")), "{stdout}");
    assert_eq!(stdout.lines().filter(|l| l.ends_with(".vtp")).count(), frames, "{stdout}");
    assert!(stderr.contains(&format!("{frames} frames")), "{stderr}");
    let range = volcano(&["--frames", "1..2", "--quiet", "--out", out.join("ply").to_str().expect("utf-8")]);
    assert!(range.status.success());
    assert_eq!(String::from_utf8_lossy(&range.stdout).lines().count(), 2, "frames 1 and 2 of the lava");
    for (args, needle) in [
        (&["--frame", "1", "--all"][..], "--all"),
        (&["--frames", "3..1"][..], "--frames 3..1"),
        (&["--frames", "x"][..], "--frames x"),
        (&["--all", "--format", "obj"][..], "--format obj"),
        (&["--all", "--up", "w"][..], "--up w"),
    ] {
        let r = volcano(args);
        let err = String::from_utf8_lossy(&r.stderr);
        assert!(!r.status.success() && err.contains(needle), "{args:?}: {err}");
    }
}

/// Foxglove shows the y-up scene upright: the log has one `foxglove.FrameTransform` on `/tf` from the z-up
/// `world` to the scene's frame, a quarter turn about x, and the point clouds are in that frame (`scene`).
/// (Decoded with the official Python `mcap` and `mcap-protobuf-support` from the log's own schemas by hand: the
/// scene's +y is the world's +z.)
#[test]
fn the_log_stands_the_scene_upright_in_foxglove() {
    let out = temp_dir("export-tf");
    let o = run_pipeline_file("ballistic.toml", &[] as &[&str], &out).expect("run");
    let log = volcano_io::inspect(&o.log_path).expect("inspect");
    let tf = log.channels.iter().find(|c| c.topic == "/tf").expect("a /tf channel");
    assert_eq!((tf.schema.as_str(), tf.encoding.as_str(), tf.messages), ("foxglove.FrameTransform", "protobuf", 1));
    let bytes = std::fs::read(&o.log_path).expect("log");
    let mut tf_data = None;
    let mut cloud = None;
    for m in mcap::MessageStream::new(&bytes).expect("mcap") {
        let m = m.expect("message");
        match m.channel.topic.as_str() {
            "/tf" => tf_data = Some(m.data.to_vec()),
            "/volcano/particles/lava" if cloud.is_none() => cloud = Some(m.data.to_vec()),
            _ => {}
        }
    }
    let (tf_data, cloud) = (tf_data.expect("the transform"), cloud.expect("a point cloud"));
    // Protobuf: parent_frame_id (field 2) "world", child_frame_id (field 3) "scene"; the cloud's frame_id
    // (field 2) "scene"; the rotation's x and w (fields 1 and 4 of the quaternion) are both 1 / sqrt 2.
    let has = |data: &[u8], needle: &[u8]| data.windows(needle.len()).any(|w| w == needle);
    assert!(has(&tf_data, b"\x12\x05world") && has(&tf_data, b"\x1a\x05scene"), "{tf_data:?}");
    let half = std::f64::consts::FRAC_1_SQRT_2.to_le_bytes();
    assert!(has(&tf_data, &[&[0x09u8][..], &half].concat()) && has(&tf_data, &[&[0x21u8][..], &half].concat()));
    assert!(has(&cloud, b"\x12\x05scene"), "the point clouds are in the scene's frame");
}

/// `scene.output_up = "z"`: the run's own surface files are z-up (each vertex and normal turned about x,
/// (x, y, z) -> (x, -z, y), bit for bit against the same run y-up) while the simulation is the same (the same
/// state hash); `volcano export` takes the run's axes by default, and turns its surfaces back when asked for y.
#[test]
fn a_z_up_scene_writes_z_up_frame_files_and_exports_them() {
    use volcano_io::export::{Frames, Up, export, logged_up};
    use volcano_io::frame_files::read_mesh_ply;
    let (y_dir, z_dir) = (temp_dir("up-y"), temp_dir("up-z"));
    let short = "scene.end_time_s=0.3";
    let y = run_pipeline_file("eruption_small.toml", &[short], &y_dir).expect("y-up run");
    let z = run_pipeline_file("eruption_small.toml", &[short, "scene.output_up=z"], &z_dir).expect("z-up run");
    assert_eq!(y.state_hash, z.state_hash, "the files' axes do not change the simulation");
    let last = format!("{:05}.ply", y.frames - 1);
    let (ym, zm) = (
        read_mesh_ply(&y_dir.join("surface_extraction").join(&last)).expect("y mesh"),
        read_mesh_ply(&z_dir.join("surface_extraction").join(&last)).expect("z mesh"),
    );
    assert!(ym.positions.len() > 100 && ym.positions.len() == zm.positions.len());
    let turned =
        |a: &[glam::Vec3], b: &[glam::Vec3]| a.iter().zip(b).all(|(p, q)| q.to_array() == Up::Z.apply(p.to_array()));
    assert!(turned(&ym.positions, &zm.positions) && turned(&ym.normals, &zm.normals));
    assert_eq!((logged_up(&y.log_path).expect("y"), logged_up(&z.log_path).expect("z")), (Up::Y, Up::Z));
    let back = z_dir.join("back");
    export(&z.log_path, Frames::All, Format::Vtp, Up::Y, &back, &|_, _| {}).expect("export y-up");
    let name = format!("surface_extraction_frame{:04}.vtp", y.frames - 1);
    let points = read_vtp(&back.join(&name)).points.cast_into::<f32>().expect("points");
    assert!(ym.positions.iter().enumerate().all(|(i, p)| points[3 * i..3 * i + 3] == p.to_array()), "turned back");
}
