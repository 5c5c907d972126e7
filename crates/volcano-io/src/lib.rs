//! Volcano I/O: pipeline files (parsing with located errors), MCAP run logs (writing and inspecting),
//! checkpoints, particle exports, meshes (PLY), frames (PNG), charts, and the run's sinks (log, frame files,
//! checkpoints) for the core's run loop.
//! I/O knows the core, never the stages.

pub mod charts;
pub mod checkpoint;
pub mod export;
pub mod frame_files;
pub mod live;
pub mod particle_file;
pub mod pipeline_file;
pub mod process;
pub mod run_log;
pub mod sinks;
pub mod sweep;

pub use checkpoint::{Checkpoint, CheckpointError, CheckpointMeta, read_checkpoint, write_checkpoint};
pub use pipeline_file::{ErrorKind, LoadedPipeline, PipelineFileError, PipelineSource, load, parse};
pub use run_log::{Inspection, LogError, PointField, PointSnapshot, RunLog, RunMeta, inspect, read_json, read_points};
