//! REST (axum) and gRPC (tonic) adapters over one set of library functions.

pub mod cli;
