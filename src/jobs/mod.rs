//! Persistent job queue, worker pool and the per-scene pipeline.

pub mod bench;
