//! Checkpoints: everything a run needs to continue bit for bit, in one file.
//!
//! Layout: the magic line `VOLCANO-CHECKPOINT 1\n`, a little-endian `u64` header length, the header as JSON
//! (the pipeline file's name and text, the thread count, the driver's frame counters, the state hash, the
//! [`RunState`] with every stage's random stream and hidden state, and a table of contents), then the particle
//! data: per phase the ids and every checkpointed column as little-endian bytes (vectors as three `f32`).
//! The file is written to a temporary name and renamed, so a crash never leaves half a checkpoint.

use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;
use volcano_core::{AttrKind, Column, Phase, Pipeline, RunState, SavedPhase};

const MAGIC: &[u8] = b"VOLCANO-CHECKPOINT 1\n";

/// Errors reading or writing a checkpoint.
#[derive(Debug, Error)]
pub enum CheckpointError {
    #[error("checkpoint {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("checkpoint {path}: {message}")]
    Format { path: PathBuf, message: String },
}

/// What the driver of a run keeps besides the pipeline state.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct CheckpointMeta {
    /// The pipeline file's name as the run reported it, and its full text (the resumed run rebuilds from it).
    pub pipeline_file: String,
    pub pipeline_text: String,
    pub threads: usize,
    /// Output frames written so far, and the index k of the next frame (due at k times the output interval).
    pub frames_written: u64,
    pub next_frame: u64,
    /// [`Pipeline::state_hash`] at the checkpoint; checked after restoring.
    pub state_hash: u64,
    /// Written at an interrupt (between output frames) rather than at an output frame.
    #[serde(default)]
    pub at_interrupt: bool,
}

#[derive(Serialize, Deserialize)]
struct Header {
    meta: CheckpointMeta,
    /// FNV-1a of `meta.pipeline_text`: a checkpoint whose stored pipeline was edited is refused (the state hash
    /// covers only the particles and the stages' state). Absent in checkpoints of before 2026-12-21.
    #[serde(default)]
    pipeline_text_hash: Option<u64>,
    state: RunState,
    phases: Vec<PhaseToc>,
}

#[derive(Serialize, Deserialize)]
struct PhaseToc {
    phase: Phase,
    len: usize,
    next_id: u32,
    /// Byte range of the ids in the data section.
    ids: [u64; 2],
    columns: Vec<ColumnToc>,
}

#[derive(Serialize, Deserialize)]
struct ColumnToc {
    name: String,
    kind: AttrKind,
    bytes: [u64; 2],
}

/// A checkpoint read back.
#[derive(Debug)]
pub struct Checkpoint {
    pub meta: CheckpointMeta,
    pub state: RunState,
    pub phases: Vec<SavedPhase>,
}

/// Writes the pipeline's state to `path` (atomically: a temporary file renamed into place).
pub fn write_checkpoint(path: &Path, meta: &CheckpointMeta, pipeline: &Pipeline) -> Result<(), CheckpointError> {
    let io = |source| CheckpointError::Io { path: path.to_path_buf(), source };
    // The table of contents from the columns' lengths, then the columns streamed from the store (a copy of
    // them took 0.4 GB more at the paper's scale).
    let saved = pipeline.saved_phases();
    let mut at = 0u64;
    let mut range = |len: usize, kind: AttrKind| {
        let start = at;
        at += (len * Column::element_bytes(kind)) as u64;
        [start, at]
    };
    let phases: Vec<PhaseToc> = saved
        .iter()
        .map(|s| PhaseToc {
            phase: s.phase,
            len: s.ids.len(),
            next_id: s.next_id,
            ids: range(s.ids.len(), AttrKind::U32),
            columns: s
                .columns
                .iter()
                .map(|(name, col)| ColumnToc {
                    name: name.to_string(),
                    kind: col.kind(),
                    bytes: range(col.len(), col.kind()),
                })
                .collect(),
        })
        .collect();
    let header = Header {
        meta: meta.clone(),
        pipeline_text_hash: Some(text_hash(&meta.pipeline_text)),
        state: pipeline.run_state(),
        phases,
    };
    let json = serde_json::to_vec(&header).map_err(|e| CheckpointError::Format {
        path: path.to_path_buf(),
        message: format!("cannot encode the header: {e}"),
    })?;
    let tmp = path.with_extension("tmp");
    let written = std::fs::File::create(&tmp).and_then(|f| {
        let mut f = std::io::BufWriter::with_capacity(1 << 20, f);
        f.write_all(MAGIC)?;
        f.write_all(&(json.len() as u64).to_le_bytes())?;
        f.write_all(&json)?;
        for s in &saved {
            Column::write_u32s_le_to(s.ids, &mut f)?;
            for (_, col) in &s.columns {
                col.write_le_to(&mut f)?;
            }
        }
        f.flush()?;
        drop(f);
        std::fs::rename(&tmp, path)
    });
    // A failed write (a full disk) leaves no temporary file behind.
    written.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io(e)
    })
}

/// Whether `name` is a checkpoint file [`write_checkpoint`] writes into a run's `checkpoints/` folder
/// (`step-NNNNNNNN.ckpt`) or its temporary file.
pub fn is_checkpoint_file(name: &str) -> bool {
    name.strip_prefix("step-")
        .and_then(|r| r.split_once('.'))
        .is_some_and(|(n, ext)| n.len() >= 8 && n.bytes().all(|b| b.is_ascii_digit()) && matches!(ext, "ckpt" | "tmp"))
}

/// FNV-1a, 64 bits.
fn text_hash(text: &str) -> u64 {
    text.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3))
}

/// Reads a checkpoint written by [`write_checkpoint`].
pub fn read_checkpoint(path: &Path) -> Result<Checkpoint, CheckpointError> {
    let bytes = std::fs::read(path).map_err(|source| CheckpointError::Io { path: path.to_path_buf(), source })?;
    let bad = |message: String| CheckpointError::Format { path: path.to_path_buf(), message };
    let rest = bytes
        .strip_prefix(MAGIC)
        .ok_or_else(|| bad("not a Volcano checkpoint (it does not start with `VOLCANO-CHECKPOINT 1`)".into()))?;
    let (len, rest) = rest.split_at_checked(8).ok_or_else(|| bad("truncated before the header".into()))?;
    let len = u64::from_le_bytes(len.try_into().map_err(|_| bad("truncated header length".into()))?) as usize;
    let (json, data) = rest.split_at_checked(len).ok_or_else(|| bad(format!("truncated header ({len} bytes)")))?;
    let header: Header = serde_json::from_slice(json).map_err(|e| bad(format!("header: {e}")))?;
    if header.pipeline_text_hash.is_some_and(|h| h != text_hash(&header.meta.pipeline_text)) {
        return Err(bad("the stored pipeline text does not match its hash (was it edited?)".into()));
    }
    let slice = |[a, b]: [u64; 2], what: &str| -> Result<&[u8], CheckpointError> {
        data.get(a as usize..b as usize).ok_or_else(|| bad(format!("{what}: bytes {a}..{b} beyond the file's end")))
    };
    let mut phases = Vec::new();
    for p in header.phases {
        let ids = match Column::read_le(AttrKind::U32, slice(p.ids, "ids")?) {
            Some(Column::U32(v)) if v.len() == p.len => v,
            _ => return Err(bad(format!("{} ids: not {} u32 values", p.phase, p.len))),
        };
        let mut columns = Vec::new();
        for c in p.columns {
            let what = format!("{}.{}", p.phase, c.name);
            let col = Column::read_le(c.kind, slice(c.bytes, &what)?)
                .filter(|col| col.len() == p.len)
                .ok_or_else(|| bad(format!("{what}: not {} values of {}", p.len, c.kind.name())))?;
            columns.push((c.name, col));
        }
        phases.push(SavedPhase { phase: p.phase, ids, next_id: p.next_id, columns });
    }
    Ok(Checkpoint { meta: header.meta, state: header.state, phases })
}
