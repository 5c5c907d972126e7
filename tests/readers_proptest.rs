//! Property tests (proptest) of the three readers of outside input: the pipeline parser, the PLY particle reader
//! and the checkpoint reader. Any text or bytes, and valid inputs with bytes changed, cut or inserted, give a
//! value or an error naming the file, never a panic (`tests/fuzz.rs` mutates the shipped pipelines at the level
//! of keys and values; this shrinks failures to a minimal input).

use proptest::prelude::*;

use crate::common;

/// A valid input with a few bytes replaced, a cut, and an insertion, from the strategy's numbers.
fn mutated(valid: &[u8], edits: &[(usize, u8)], cut: Option<usize>, insert: Option<(usize, Vec<u8>)>) -> Vec<u8> {
    let mut b = valid.to_vec();
    for &(at, byte) in edits {
        let i = at % b.len().max(1);
        if let Some(x) = b.get_mut(i) {
            *x = byte;
        }
    }
    if let Some((at, bytes)) = insert {
        let i = at % (b.len() + 1);
        b.splice(i..i, bytes);
    }
    if let Some(c) = cut {
        b.truncate(c % (b.len() + 1));
    }
    b
}

fn pipeline_text() -> String {
    format!("{}{}{}", common::SMALL_SCENE, common::SMALL_BLOCK, common::SMALL_STAGES)
}

/// Bytes replaced (position, byte), a cut, an insertion (position, bytes).
type Edits = (Vec<(usize, u8)>, Option<usize>, Option<(usize, Vec<u8>)>);

fn edits() -> impl Strategy<Value = Edits> {
    (
        prop::collection::vec((any::<usize>(), any::<u8>()), 0..4),
        prop::option::of(any::<usize>()),
        prop::option::of((any::<usize>(), prop::collection::vec(any::<u8>(), 1..12))),
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn the_pipeline_parser_takes_any_text(text in "\\PC{0,400}") {
        volcano_run::link_stages();
        if let Err(e) = volcano_io::parse("any.toml", &text) {
            prop_assert!(e.to_string().starts_with("any.toml"), "{}", e);
        }
    }

    #[test]
    fn the_pipeline_parser_and_build_take_mutated_pipelines((e, cut, ins) in edits()) {
        let bytes = mutated(pipeline_text().as_bytes(), &e, cut, ins);
        let text = String::from_utf8_lossy(&bytes).into_owned();
        let input = volcano_run::PipelineInput::Text { name: "m.toml".into(), text };
        if let Err(e) = volcano_run::build_within(&input, Some(1), Some(64 << 20)) {
            prop_assert!(e.to_string().starts_with("m.toml"), "{}", e);
        }
    }

    #[test]
    fn the_ply_reader_takes_mutated_files((e, cut, ins) in edits()) {
        let mut valid = b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n".to_vec();
        for c in [0.0f32, 0.0, 0.0, 0.01, 0.0, 0.0] {
            valid.extend_from_slice(&c.to_le_bytes());
        }
        let dir = common::temp_dir("prop-ply");
        let path = dir.join("m.ply");
        std::fs::write(&path, mutated(&valid, &e, cut, ins)).expect("write");
        if let Err(e) = volcano_io::particle_file::read_ply_points(&path) {
            prop_assert!(e.to_string().contains("m.ply"), "{}", e);
        }
    }
}

/// A real checkpoint, written once for every case of the checkpoint property.
fn checkpoint_bytes() -> &'static [u8] {
    static BYTES: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
    BYTES.get_or_init(|| {
        let dir = common::temp_dir("prop-ckpt");
        let input = volcano_run::PipelineInput::Text { name: "small.toml".into(), text: pipeline_text() };
        let opts = volcano_run::RunOptions {
            out_dir: dir.join("run"),
            threads: Some(1),
            checkpoint_every_s: Some(0.05),
            ..Default::default()
        };
        let o = volcano_run::run(&input, &opts, &volcano_core::run::Interrupt::new()).expect("run");
        std::fs::read(o.checkpoints.first().expect("a checkpoint")).expect("read")
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn the_checkpoint_reader_takes_mutated_checkpoints((e, cut, ins) in edits()) {
        let dir = common::temp_dir("prop-ckpt-case");
        let path = dir.join("m.ckpt");
        std::fs::write(&path, mutated(checkpoint_bytes(), &e, cut, ins)).expect("write");
        if let Err(e) = volcano_io::read_checkpoint(&path) {
            prop_assert!(e.to_string().contains("m.ckpt"), "{}", e);
        }
    }
}
