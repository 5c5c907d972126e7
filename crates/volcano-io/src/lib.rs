//! Volcano I/O: pipeline files (parsing with located errors) and MCAP run logs (writing and inspecting).
//! I/O knows the core, never the stages.

pub mod pipeline_file;
pub mod run_log;

pub use pipeline_file::{ErrorKind, LoadedPipeline, PipelineFileError, PipelineSource, load, parse};
pub use run_log::{Inspection, LogError, RunLog, RunMeta, inspect, read_json};
