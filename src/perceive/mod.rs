//! 2D perception: per-image masks at several granularities, a semantic feature per mask,
//! foreground categories, captions and relation triples, behind one trait so that ONNX models,
//! a VLM endpoint, imported precomputed files and the ground-truth oracle are interchangeable.

mod types;
pub use types::*;
