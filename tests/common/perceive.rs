//! Shared set-up of the perception tests: find ONNX Runtime and the model cache that
//! `scripts/setup_models.sh` prepared. When they are missing a test fails under `CI=true`
//! and otherwise skips with a loud message on stderr.
#![allow(dead_code)]

use std::path::PathBuf;

/// Report a missing prerequisite through [`super::skip`].
pub fn missing<T>(what: &str) -> Option<T> {
    super::skip(
        what,
        "run `scripts/setup_models.sh` and `source $GG_MODEL_DIR/env.sh` (or \
         ~/.cache/gaussiangraph/models/env.sh) before the tests",
    )
}

/// The model cache directory with ONNX Runtime available, or `None` (after [`missing`]).
pub fn model_dir() -> Option<PathBuf> {
    let ort_ok = std::env::var_os("ORT_DYLIB_PATH")
        .map(|p| PathBuf::from(p).is_file())
        .unwrap_or(false);
    if !ort_ok {
        return missing("ORT_DYLIB_PATH does not name the onnxruntime shared library");
    }
    let dir = match std::env::var_os("GG_MODEL_DIR") {
        Some(d) => PathBuf::from(d),
        None => return missing("GG_MODEL_DIR is not set"),
    };
    if !dir.join("minilm/model.onnx").is_file() || !dir.join("tiny/sam2/encoder.onnx").is_file() {
        return missing(&format!("{} lacks minilm/ or tiny/ models", dir.display()));
    }
    Some(dir)
}

/// A `[perceive]` config that uses every tiny model in `dir/tiny`.
pub fn tiny_config(dir: &std::path::Path) -> gaussiangraph::perceive::PerceiveConfig {
    use gaussiangraph::perceive::config::*;
    let t = dir.join("tiny");
    PerceiveConfig {
        intra_threads: 1,
        mask_max_side: 256,
        text: Some(TextModelConfig {
            model: dir.join("minilm/model.onnx"),
            tokenizer: dir.join("minilm/tokenizer.json"),
            max_len: 128,
        }),
        sam: Some(SamConfig {
            encoder: t.join("sam2/encoder.onnx"),
            decoder: t.join("sam2/decoder.onnx"),
            points_per_side: 8,
            points_per_batch: 16,
            min_mask_region_area: 20,
            ..Default::default()
        }),
        clip: Some(ClipConfig {
            visual: t.join("clip/visual.onnx"),
            textual: t.join("clip/textual.onnx"),
            tokenizer: t.join("clip/tokenizer.json"),
            ..Default::default()
        }),
        detector: Some(DetectorConfig {
            model: t.join("gdino/model.onnx"),
            tokenizer: t.join("gdino/tokenizer.json"),
            shortest_edge: 240,
            longest_edge: 400,
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// The `[perceive.text]` settings of the real MiniLM in the model cache `dir` (`dir/minilm`).
pub fn minilm_text(dir: &std::path::Path) -> gaussiangraph::perceive::config::TextModelConfig {
    gaussiangraph::perceive::config::TextModelConfig {
        model: dir.join("minilm/model.onnx"),
        tokenizer: dir.join("minilm/tokenizer.json"),
        max_len: 128,
    }
}

/// Sets `s`'s `[perceive.text]` to the real MiniLM in the model cache `dir`.
pub fn with_minilm(s: &mut gaussiangraph::config::Settings, dir: &std::path::Path) {
    s.perceive.text = Some(minilm_text(dir));
}
