//! Ground-truth scenes, metrics and benchmark loaders. (Filled in by the ground-truth issue.)

pub mod cli;
