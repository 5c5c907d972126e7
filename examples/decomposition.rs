//! The numbers of `docs/scale-out.md`: what a domain decomposition of the paper-scale eruption over P ranks would
//! exchange per step, against the compute per step. Runs a pipeline file at a coarse spacing to its end (the lava
//! spread over the flank, the smoke in the air), splits the moving particles (lava and smoke) by recursive
//! coordinate bisection into P equal parts (the longest extent at the median, P a power of two), and counts per
//! rank the ghosts: other ranks' particles within one support radius of its region. The counts are scaled to the
//! target spacing: a coarse particle stands for (coarse / target)^3 lava or smoke particles and (coarse /
//! target)^2 mountain particles (the shell keeps its thickness in layers), and the ghost layer is one target
//! support radius thick (its coarse particles within one coarse support radius, times the ratio of the radii).
//!
//! usage: cargo run --release --example decomposition -- [FILE (pipelines/eruption_paper.toml)]
//!        [COARSE_SPACING_M (0.025)] [END_TIME_S (4.0)]

use std::path::PathBuf;

use glam::Vec3A;
use volcano_core::{Phase, attrs};

/// Bytes a ghost lava or smoke particle sends per step besides the iterations: position and velocity (24),
/// density, pressure, temperature, viscosity, mass and state (4 each).
const GHOST_BYTES: f64 = 48.0;
/// Per pressure-solver iteration (PCISPH: predicted position and pressure), per viscosity CG iteration (the
/// search direction, a velocity), per heat CG iteration (a temperature).
const PRESSURE_ITER_BYTES: f64 = 16.0;
const VISCOSITY_ITER_BYTES: f64 = 12.0;
const HEAT_ITER_BYTES: f64 = 4.0;
/// Measured cost per particle per step on this 2-core VM, 2 threads (README, Performance): a lava particle of
/// the flowing, cooling block at 1 cm, all its stages (298 ms per step over 108k lava), and a smoke particle
/// (`smoke_dynamics`, 24 ms per step over 101k).
const LAVA_COST_S: f64 = 0.298 / 108e3;
const SMOKE_COST_S: f64 = 0.024 / 101e3;
/// A mountain ghost once (position, volume, normal: 28) and its temperature every step (the rock warms).
const MOUNTAIN_ONCE_BYTES: f64 = 28.0;
const MOUNTAIN_STEP_BYTES: f64 = 4.0;

struct Region {
    lo: Vec3A,
    hi: Vec3A,
}

impl Region {
    fn distance(&self, p: Vec3A) -> f32 {
        (self.lo - p).max(p - self.hi).max(Vec3A::ZERO).length()
    }
    fn contains(&self, p: Vec3A) -> bool {
        p.cmpge(self.lo).all() && p.cmplt(self.hi).all()
    }
}

/// Recursive coordinate bisection of `points[idx]` into `parts` regions (a power of two) of equal total `weight`
/// within `region`.
fn bisect(points: &[Vec3A], weight: &[f64], mut idx: Vec<usize>, region: Region, parts: usize, out: &mut Vec<Region>) {
    if parts == 1 || idx.len() < 2 {
        out.push(region);
        return;
    }
    let (lo, hi) = idx.iter().fold((Vec3A::splat(f32::INFINITY), Vec3A::splat(f32::NEG_INFINITY)), |(a, b), &i| {
        (a.min(points[i]), b.max(points[i]))
    });
    let ext = hi - lo;
    let axis = if ext.x >= ext.y && ext.x >= ext.z {
        0
    } else if ext.y >= ext.z {
        1
    } else {
        2
    };
    idx.sort_by(|&a, &b| points[a][axis].total_cmp(&points[b][axis]).then(a.cmp(&b)));
    let total: f64 = idx.iter().map(|&i| weight[i]).sum();
    let mut acc = 0.0;
    let mut mid = idx.len() / 2;
    for (k, &i) in idx.iter().enumerate() {
        acc += weight[i];
        if acc >= 0.5 * total {
            mid = (k + 1).clamp(1, idx.len() - 1);
            break;
        }
    }
    let cut = 0.5 * (points[idx[mid - 1]][axis] + points[idx[mid]][axis]);
    let right = idx.split_off(mid);
    let (mut a, mut b) = (Region { lo: region.lo, hi: region.hi }, Region { lo: region.lo, hi: region.hi });
    a.hi[axis] = cut;
    b.lo[axis] = cut;
    bisect(points, weight, idx, a, parts / 2, out);
    bisect(points, weight, right, b, parts / 2, out);
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let file = PathBuf::from(args.get(1).map_or("pipelines/eruption_paper.toml", String::as_str));
    let coarse: f64 = args.get(2).map_or(Ok(0.025), |s| s.parse())?;
    let end: f64 = args.get(3).map_or(Ok(4.0), |s| s.parse())?;
    let input = volcano_run::PipelineInput::File(file.clone());
    let target = input.load()?.spec.scene.spacing_m as f64;
    let settings = [
        ("scene.spacing_m".to_string(), toml::Value::Float(coarse)),
        ("scene.end_time_s".to_string(), toml::Value::Float(end)),
    ];
    let coarse_input = volcano_run::with_settings(&input, &settings)?;
    let out = std::env::temp_dir().join(format!("volcano-decomposition-{}", std::process::id()));
    let opts = volcano_run::RunOptions {
        out_dir: out.clone(),
        force: true,
        snapshots: volcano_io::run_log::Snapshots { every_frames: 0, stride: 1 },
        ..Default::default()
    };
    eprintln!("running {} at {coarse} m to t = {end} s ...", file.display());
    let o = volcano_run::run_with(&coarse_input, &opts, &volcano_core::run::Interrupt::new(), &mut [])?;
    let _ = std::fs::remove_dir_all(&out);
    let p = &o.pipeline;
    let support = p.scene().support_m() as f64;
    let f = coarse / target;
    let positions = |phase: Phase| -> Vec<Vec3A> {
        p.store().phase(phase).vec3(attrs::POSITION.name).map(<[Vec3A]>::to_vec).unwrap_or_default()
    };
    let (lava, smoke, mountain) = (positions(Phase::Lava), positions(Phase::Smoke), positions(Phase::Boundary));
    let moving: Vec<Vec3A> = lava.iter().chain(&smoke).copied().collect();
    // Split by compute: a smoke particle weighs what it costs against a lava particle.
    let weight: Vec<f64> =
        (0..moving.len()).map(|i| if i < lava.len() { 1.0 } else { SMOKE_COST_S / LAVA_COST_S }).collect();
    let n_lava = lava.len();
    println!(
        "coarse state at t = {:.2} s: {} lava, {} smoke, {} mountain at {coarse} m (support {support:.4} m); \
         scaled to {target} m: {:.2}M lava, {:.2}M smoke, {:.2}M mountain (x{:.0} moving, x{:.0} mountain)",
        p.time_s(),
        n_lava,
        smoke.len(),
        mountain.len(),
        n_lava as f64 * f.powi(3) / 1e6,
        smoke.len() as f64 * f.powi(3) / 1e6,
        mountain.len() as f64 * f.powi(2) / 1e6,
        f.powi(3),
        f.powi(2)
    );
    println!();
    println!(
        "| ranks | moving per rank (mean) | ghosts per rank (mean / max) | ghost share | neighbour ranks (max) | mountain \
         ghosts once (max) |"
    );
    println!("| --- | --- | --- | --- | --- | --- |");
    let mut rows = Vec::new();
    for ranks in [2usize, 8, 64] {
        let world = Region { lo: Vec3A::splat(f32::NEG_INFINITY), hi: Vec3A::splat(f32::INFINITY) };
        let mut regions = Vec::new();
        bisect(&moving, &weight, (0..moving.len()).collect(), world, ranks, &mut regions);
        let scale_ghost = f.powi(3) * (1.0 / f); // particles per coarse particle, times the thinner layer
        let (mut ghost, mut neighbours, mut mountain_ghost) = (Vec::new(), Vec::new(), Vec::new());
        let mut compute = Vec::new();
        for (r, reg) in regions.iter().enumerate() {
            let own: f64 = moving
                .iter()
                .zip(&weight)
                .filter(|(q, _)| reg.contains(**q))
                .map(|(_, w)| w * LAVA_COST_S * f.powi(3))
                .sum();
            compute.push(own);
            let mut g = 0usize;
            let mut near = std::collections::BTreeSet::new();
            for q in &moving {
                let d = reg.distance(*q) as f64;
                if d > 0.0 && d <= support {
                    g += 1;
                    if let Some(owner) = regions.iter().position(|o| o.contains(*q)) {
                        near.insert(owner);
                    }
                }
            }
            near.remove(&r);
            let mg = mountain.iter().filter(|q| {
                let d = reg.distance(**q) as f64;
                d > 0.0 && d <= support
            });
            ghost.push(g as f64 * scale_ghost);
            neighbours.push(near.len());
            mountain_ghost.push(mg.count() as f64 * f.powi(2) / f);
        }
        let per_rank = moving.len() as f64 * f.powi(3) / ranks as f64;
        let mean = ghost.iter().sum::<f64>() / ranks as f64;
        let max = ghost.iter().copied().fold(0.0, f64::max);
        println!(
            "| {ranks} | {:.0}k | {:.1}k / {:.1}k | {:.1} % | {} | {:.0}k |",
            per_rank / 1e3,
            mean / 1e3,
            max / 1e3,
            100.0 * max / per_rank,
            neighbours.iter().max().unwrap_or(&0),
            mountain_ghost.iter().copied().fold(0.0, f64::max) / 1e3
        );
        let slowest = compute.iter().copied().fold(0.0, f64::max);
        rows.push((
            ranks,
            slowest,
            max,
            *neighbours.iter().max().unwrap_or(&0),
            mountain_ghost.iter().copied().fold(0.0, f64::max),
        ));
    }
    // Bytes per step at the paper scale's measured iteration counts (README, Performance): PCISPH 3-4, the
    // implicit viscosity 13-27 CG iterations in the flowing and cooling lava, the heat 5-6.
    let (pressure_iters, viscosity_iters, heat_iters) = (4.0, 20.0, 6.0);
    println!();
    println!(
        "per step per rank with {pressure_iters} PCISPH, {viscosity_iters} viscosity CG and {heat_iters} heat CG \
         iterations:"
    );
    println!(
        "| ranks | bytes per step (max rank) | messages per step | allreduces per step | exchange at 100 Gb/s, \
         2 us | at 10 Gb/s, 20 us | compute per step (slowest rank, 2 cores) | exchange / compute at 100 Gb/s \
         | mountain ghosts once |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    let serial = (n_lava as f64 * LAVA_COST_S + smoke.len() as f64 * SMOKE_COST_S) * f.powi(3);
    println!("(one 2-core rank: {serial:.2} s per step)");
    for (ranks, slowest, ghosts, neighbours, mountain_ghosts) in rows {
        let per_ghost = GHOST_BYTES
            + pressure_iters * PRESSURE_ITER_BYTES
            + viscosity_iters * VISCOSITY_ITER_BYTES
            + heat_iters * HEAT_ITER_BYTES;
        let bytes = ghosts * per_ghost + mountain_ghosts * MOUNTAIN_STEP_BYTES;
        let exchanges = 1.0 + pressure_iters + viscosity_iters + heat_iters;
        let messages = exchanges * neighbours as f64;
        // One for the time step, one per PCISPH iteration, two per CG iteration (the dot products).
        let allreduces = 1.0 + pressure_iters + 2.0 * (viscosity_iters + heat_iters);
        let tree = (ranks as f64).log2().ceil();
        let time = |bandwidth: f64, latency: f64| bytes / bandwidth + (messages + allreduces * tree) * latency;
        println!(
            "| {ranks} | {:.1} MB | {messages:.0} | {allreduces:.0} | {:.1} ms | {:.1} ms | {:.0} ms ({:.1}x of \
             {ranks}) | {:.1} % | {:.1} MB |",
            bytes / 1e6,
            1e3 * time(12.5e9, 2e-6),
            1e3 * time(1.25e9, 20e-6),
            1e3 * slowest,
            serial / slowest,
            100.0 * time(12.5e9, 2e-6) / slowest,
            mountain_ghosts * MOUNTAIN_ONCE_BYTES / 1e6
        );
    }
    Ok(())
}
