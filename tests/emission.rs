//! Emission and deletion through the step-boundary queue, on `pipelines/fountain.toml`: the particle count
//! follows the emission rate and the lifetime, ids are never reused, and every column stays in step.

use crate::common;

use common::*;
use volcano_core::Phase;
use volcano_run::{PipelineInput, RunOptions};

#[test]
fn the_fountain_count_follows_rate_and_lifetime() {
    let input = PipelineInput::File(repo().join("pipelines/fountain.toml"));
    let dir = temp_dir("fountain");
    let opts = RunOptions {
        out_dir: dir.to_path_buf(),
        threads: Some(2),
        force: true,
        check_finite: true,
        ..Default::default()
    };
    let o = volcano_run::run(&input, &opts, &volcano_core::run::Interrupt::new()).expect("run");
    // Nozzle radius 0.1 m at spacing 0.05 m: 13 lattice points per layer; a layer every spacing / speed =
    // 0.025 s, so 40 layers/s; a particle lives 0.31 s: the layers of (t - 0.31, t], 13 of them = 169 particles
    // alive on the plateau. (0.31 keeps every expiry off the frame times, where f32 ages would be ambiguous.)
    let per_layer = 13.0;
    let layers_per_s = 2.0 / 0.05;
    let life = 0.31;
    let pulses = [(0.0, 0.5), (1.0, 1.25)];
    let expected = |t: f64| -> f64 {
        // Layers emitted in (t - life, t], each pulse emitting from its start.
        pulses
            .iter()
            .map(|&(a, b)| {
                let emitted_by = |u: f64| (layers_per_s * (u.clamp(a, b) - a)).floor();
                emitted_by(t) - emitted_by(t - life)
            })
            .sum::<f64>()
            * per_layer
    };
    let frames = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STATS).expect("stats");
    assert_eq!(frames.len(), 31);
    for f in &frames {
        let t = f["time_s"].as_f64().expect("t");
        let n = f["counts"]["smoke"].as_f64().expect("count");
        // One layer of slack: a layer or an expiry that falls exactly on a frame time may land one step either
        // side of it through f32 round-off of the accumulated distance and age.
        assert!((n - expected(t)).abs() <= per_layer, "t = {t}: {n} particles, expected {}", expected(t));
        if (0.9..=1.0).contains(&t) {
            assert_eq!(n, 0.0, "between the pulses every particle has expired");
        }
    }
    let plateau = frames.iter().find(|f| (f["time_s"].as_f64().expect("t") - 0.45).abs() < 1e-9).expect("frame");
    assert_eq!(plateau["counts"]["smoke"], 169);

    // Totals from the per-step records: everything emitted was counted, ids are never reused.
    let steps = volcano_io::read_json(&o.log_path, volcano_io::run_log::TOPIC_STEPS).expect("steps");
    let inserted: u64 = steps.iter().map(|s| s["inserted"].as_u64().expect("inserted")).sum();
    let removed: u64 = steps.iter().map(|s| s["removed"].as_u64().expect("removed")).sum();
    assert_eq!(inserted as f64, per_layer * (20.0 + 10.0), "20 layers in the first pulse, 10 in the second");
    // The memory estimate's peak count bounds what the emitter emits over the run, by one layer per pulse
    // (it counts a pulse's last layer as emitted; lifetimes are not counted, so it is the total, not the
    // 169 alive at once), and its smoke columns are that count times the bytes of the phase's columns.
    let (fresh, _) = volcano_run::build(&input, Some(2)).expect("build");
    let est = fresh.memory_estimate();
    let peak = est.peak[Phase::Smoke.index()];
    assert!(inserted <= peak && peak <= inserted + 2 * per_layer as u64, "estimated {peak}, emitted {inserted}");
    // From a later time (a resumed run) only the rest counts: between the pulses the second pulse's 10 layers
    // (within a layer), after both nothing, and the particles alive once.
    let mut mid = fresh;
    while mid.time_s() < 0.7 {
        mid.step().expect("step");
    }
    let now = mid.store().phase(Phase::Smoke).len() as u64;
    let rest = mid.memory_estimate().peak[Phase::Smoke.index()] - now;
    let second = 10 * per_layer as u64;
    assert!(second <= rest && rest <= second + per_layer as u64, "{rest} more at {} s", mid.time_s());
    let end = o.pipeline.store().phase(Phase::Smoke).len() as u64;
    assert_eq!(o.pipeline.memory_estimate().peak[Phase::Smoke.index()], end, "the finished run emits nothing more");
    let smoke = o.pipeline.store().phase(Phase::Smoke);
    let per_particle: u64 = 4 + smoke.defs().iter().map(|d| volcano_core::memory::kind_bytes(d.kind)).sum::<u64>();
    let columns = est.items.iter().find(|i| i.what == "smoke columns").expect("smoke columns");
    assert_eq!(columns.bytes, per_particle * peak);
    let smoke = o.pipeline.store().phase(Phase::Smoke);
    assert_eq!(smoke.len() as u64, inserted - removed);
    assert_eq!(u64::from(smoke.next_id()), inserted);
    let life_col = smoke.f32("lifetime").expect("lifetime");
    assert!(life_col.iter().all(|&l| l <= 0.31 + 1e-4), "nobody outlives the lifetime");
    for (_, c) in smoke.columns() {
        assert_eq!(c.len(), smoke.len());
    }
    // Every particle's height is the ballistic height for its own age (its lifetime column): position and
    // lifetime travel together through removals. Its true age exceeds the lifetime by less than one step (it
    // joins at the step boundary), so allow speed * dt plus the integrator's g dt age.
    let x = smoke.vec3("position").expect("x");
    assert!(!x.is_empty());
    for (i, p) in x.iter().enumerate() {
        let a = f64::from(life_col[i]);
        let y = 2.0 * a - 0.5 * 9.81 * a * a;
        let tol = 2.0 * 0.005 + 9.81 * 0.005 * a + 1e-4;
        assert!((f64::from(p.y) - y).abs() < tol + 2.0 * 0.005, "id {}: y {} vs {y} at age {a}", smoke.ids()[i], p.y);
    }
}
