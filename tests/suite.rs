//! The integration tests, one module per file of `tests/`, built as one binary: one compile and one link
//! instead of one per file (measured on the 2-core VM: 20 s against 143 s of build time for the 22 files, and
//! their run 244 s against 287 s, as the files' tests now overlap). `readme.rs` and `benches.rs` stay binaries of
//! their own: they compare the registered stage types with the README's table and the benches' scenes, and the
//! test-only stages of `common` register in this one.

mod common;

mod access;
mod checkpoint;
mod cli;
mod contact;
mod emission;
mod eruption;
mod export;
mod fuzz;
mod heat;
mod lava_scenes;
mod live;
mod pipeline_errors;
mod readers_proptest;
mod reliability;
mod run;
mod scenes;
mod sinks;
mod slurm;
mod smoke;
mod solidification;
mod sph;
mod surface;
mod sweep;
mod viscosity;
