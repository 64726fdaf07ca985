//! `[perceive]` configuration: which models to load, their input sizes and the thresholds of
//! mask generation, detection, pair selection and the VLM client.
//!
//! Invariants: every field has a default (the public code's values where the paper is silent),
//! so an empty `[perceive]` section is valid; [`PerceiveConfig::validate`] rejects values that
//! would make the pipeline misbehave (zero grid density, thresholds outside [0, 1], …) and names
//! the offending field.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use super::PerceiveError;

/// Which ONNX Runtime execution provider sessions use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Provider {
    #[default]
    Cpu,
    /// CUDA; session creation fails (it does not fall back silently) when the loaded ONNX
    /// Runtime has no CUDA provider, e.g. the CPU-only `onnxruntime` wheel.
    Cuda,
}

/// All of the perception stage's settings. Model entries left as `None` are not loaded, and the
/// steps that need them are skipped (e.g. no detector → no objects).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PerceiveConfig {
    pub provider: Provider,
    pub cuda_device: i32,
    /// Intra-op threads per session; 0 lets ONNX Runtime choose.
    pub intra_threads: usize,
    /// ONNX Runtime shared library; when unset, the `ORT_DYLIB_PATH` environment variable.
    pub ort_dylib: Option<PathBuf>,
    /// Longest side of the mask maps in pixels; 0 keeps the image's resolution.
    pub mask_max_side: u32,
    pub text: Option<TextModelConfig>,
    pub sam: Option<SamConfig>,
    pub clip: Option<ClipConfig>,
    pub detector: Option<DetectorConfig>,
    pub vlm: Option<VlmConfig>,
    pub pairs: PairConfig,
    /// Categories for the detector when no VLM is configured (or in addition to none found).
    pub fixed_categories: Vec<String>,
}

impl Default for PerceiveConfig {
    fn default() -> Self {
        PerceiveConfig {
            provider: Provider::Cpu,
            cuda_device: 0,
            intra_threads: 0,
            ort_dylib: None,
            mask_max_side: 0,
            text: None,
            sam: None,
            clip: None,
            detector: None,
            vlm: None,
            pairs: PairConfig::default(),
            fixed_categories: Vec::new(),
        }
    }
}

/// A sentence-transformers style text encoder (all-MiniLM-L6-v2 int8 by default).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TextModelConfig {
    pub model: PathBuf,
    pub tokenizer: PathBuf,
    /// Token limit; longer texts are truncated.
    #[serde(default = "default_text_len")]
    pub max_len: usize,
}

fn default_text_len() -> usize {
    128
}

/// The granularity levels written to [`super::ImagePerception::levels`], in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Level {
    /// Every mask that survives filtering (SAM's "default" output).
    All,
    /// Masks from the decoder's first (smallest) multimask output.
    Small,
    /// The second output.
    Medium,
    /// The third (largest) output.
    Large,
}

/// SAM / SAM 2 encoder + prompt decoder pair and automatic mask generation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SamConfig {
    pub encoder: PathBuf,
    pub decoder: PathBuf,
    /// Square encoder input side (1024 for SAM 2 exports).
    pub input_size: u32,
    /// Point grid density: `points_per_side²` prompts per crop.
    pub points_per_side: u32,
    /// Prompts per decoder call.
    pub points_per_batch: u32,
    pub pred_iou_thresh: f32,
    pub stability_score_thresh: f32,
    pub stability_score_offset: f32,
    pub mask_threshold: f32,
    pub box_nms_thresh: f32,
    /// Extra crop layers (0 = the whole image only); layer `i` has `(2^i)²` crops.
    pub crop_n_layers: u32,
    pub crop_nms_thresh: f32,
    pub crop_overlap_ratio: f32,
    pub crop_n_points_downscale_factor: u32,
    /// Holes and islands smaller than this (pixels of the mask map) are removed; 0 = off.
    pub min_mask_region_area: u32,
    pub levels: Vec<Level>,
}

impl Default for SamConfig {
    fn default() -> Self {
        SamConfig {
            encoder: PathBuf::new(),
            decoder: PathBuf::new(),
            input_size: 1024,
            points_per_side: 32,
            points_per_batch: 64,
            pred_iou_thresh: 0.88,
            stability_score_thresh: 0.95,
            stability_score_offset: 1.0,
            mask_threshold: 0.0,
            box_nms_thresh: 0.7,
            crop_n_layers: 0,
            crop_nms_thresh: 0.7,
            crop_overlap_ratio: 512.0 / 1500.0,
            crop_n_points_downscale_factor: 1,
            min_mask_region_area: 100,
            levels: vec![Level::All, Level::Small, Level::Medium, Level::Large],
        }
    }
}

/// OpenCLIP image + text encoders (the Immich-style `visual` / `textual` exports).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ClipConfig {
    pub visual: PathBuf,
    pub textual: PathBuf,
    pub tokenizer: PathBuf,
    pub image_size: u32,
    pub context_length: usize,
    pub mean: [f32; 3],
    pub std: [f32; 3],
    /// Crops per visual-encoder call.
    pub batch: usize,
}

impl Default for ClipConfig {
    fn default() -> Self {
        ClipConfig {
            visual: PathBuf::new(),
            textual: PathBuf::new(),
            tokenizer: PathBuf::new(),
            image_size: 224,
            context_length: 77,
            mean: [0.481_454_66, 0.457_827_5, 0.408_210_73],
            std: [0.268_629_54, 0.261_302_6, 0.275_777_1],
            batch: 16,
        }
    }
}

/// Grounding DINO (HF-transformers ONNX export) as the category → box detector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DetectorConfig {
    pub model: PathBuf,
    pub tokenizer: PathBuf,
    pub box_threshold: f32,
    pub text_threshold: f32,
    /// Used for a category that found nothing at the first thresholds.
    pub fallback_box_threshold: f32,
    pub fallback_text_threshold: f32,
    pub nms_threshold: f32,
    /// Resize so the shorter side is this, unless the longer would exceed `longest_edge`.
    pub shortest_edge: u32,
    pub longest_edge: u32,
    /// Boxes kept per category after NMS.
    pub max_per_category: usize,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        DetectorConfig {
            model: PathBuf::new(),
            tokenizer: PathBuf::new(),
            box_threshold: 0.5,
            text_threshold: 0.4,
            fallback_box_threshold: 0.2,
            fallback_text_threshold: 0.2,
            nms_threshold: 0.2,
            shortest_edge: 800,
            longest_edge: 1333,
            max_per_category: 3,
        }
    }
}

/// How the VLM client asks for structured answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ResponseFormat {
    /// No `response_format`; free-form answers are parsed.
    #[default]
    None,
    /// `{"type": "json_object", "schema": …}` (llama.cpp server, vLLM's guided JSON).
    JsonObject,
    /// OpenAI's `{"type": "json_schema", "json_schema": {"name", "schema", "strict"}}`.
    JsonSchema,
}

/// An OpenAI-compatible `/v1/chat/completions` endpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VlmConfig {
    /// Base URL, e.g. `http://127.0.0.1:8080` (the client appends `/v1/chat/completions`).
    pub endpoint: String,
    pub model: String,
    /// Name of an environment variable holding a bearer token, if the server wants one.
    pub api_key_env: Option<String>,
    pub timeout_s: f64,
    pub max_concurrency: usize,
    /// Extra attempts after a transient failure (timeout, connection error, 429, 5xx).
    pub retries: u32,
    pub retry_backoff_ms: u64,
    pub response_format: ResponseFormat,
    pub max_tokens: u32,
    pub temperature: f32,
    pub max_categories: usize,
    /// Longest side of images sent to the VLM (they are re-encoded as JPEG).
    pub image_max_side: u32,
    /// Attach images; off for text-only models (the prompts still go out, without pixels).
    pub send_images: bool,
}

impl Default for VlmConfig {
    fn default() -> Self {
        VlmConfig {
            endpoint: "http://127.0.0.1:8080".into(),
            model: "default".into(),
            api_key_env: None,
            timeout_s: 60.0,
            max_concurrency: 4,
            retries: 2,
            retry_backoff_ms: 200,
            response_format: ResponseFormat::None,
            max_tokens: 256,
            temperature: 0.0,
            max_categories: 10,
            image_max_side: 672,
            send_images: true,
        }
    }
}

/// Eq. 2: which object pairs are sent to the VLM for a relation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PairConfig {
    /// θ: CLIP cosine above which two objects form a pair.
    pub clip_threshold: f32,
    /// Also pair objects whose box centres are closer than this × the image diagonal.
    pub centre_distance_ratio: Option<f32>,
    /// Upper bound on pairs per image (closest first), to bound VLM calls.
    pub max_pairs: usize,
}

impl Default for PairConfig {
    fn default() -> Self {
        PairConfig {
            clip_threshold: 0.8,
            centre_distance_ratio: Some(0.3),
            max_pairs: 20,
        }
    }
}

fn bad(field: &str, message: impl Into<String>) -> PerceiveError {
    PerceiveError::Malformed {
        file: "[perceive] config".into(),
        location: field.into(),
        message: message.into(),
    }
}

fn unit(field: &str, v: f32) -> Result<(), PerceiveError> {
    if (0.0..=1.0).contains(&v) {
        Ok(())
    } else {
        Err(bad(field, format!("{v} is outside [0, 1]")))
    }
}

impl PerceiveConfig {
    /// Reject settings that cannot work, naming the field.
    pub fn validate(&self) -> Result<(), PerceiveError> {
        if let Some(t) = &self.text
            && t.max_len == 0
        {
            return Err(bad("text.max_len", "must be > 0"));
        }
        if let Some(s) = &self.sam {
            if s.points_per_side == 0 {
                return Err(bad("sam.points_per_side", "must be > 0"));
            }
            if s.points_per_batch == 0 {
                return Err(bad("sam.points_per_batch", "must be > 0"));
            }
            if s.input_size < 16 {
                return Err(bad("sam.input_size", "must be >= 16"));
            }
            if s.crop_n_points_downscale_factor == 0 {
                return Err(bad("sam.crop_n_points_downscale_factor", "must be > 0"));
            }
            unit("sam.pred_iou_thresh", s.pred_iou_thresh)?;
            unit("sam.stability_score_thresh", s.stability_score_thresh)?;
            unit("sam.box_nms_thresh", s.box_nms_thresh)?;
            unit("sam.crop_nms_thresh", s.crop_nms_thresh)?;
            if !(0.0..1.0).contains(&s.crop_overlap_ratio) {
                return Err(bad("sam.crop_overlap_ratio", "must be in [0, 1)"));
            }
            if s.levels.is_empty() {
                return Err(bad("sam.levels", "needs at least one level"));
            }
        }
        if let Some(c) = &self.clip {
            if c.image_size == 0 || c.context_length < 2 || c.batch == 0 {
                return Err(bad(
                    "clip",
                    "image_size, batch must be > 0 and context_length >= 2",
                ));
            }
            if c.std.iter().any(|s| *s <= 0.0) {
                return Err(bad("clip.std", "must be positive"));
            }
        }
        if let Some(d) = &self.detector {
            unit("detector.box_threshold", d.box_threshold)?;
            unit("detector.text_threshold", d.text_threshold)?;
            unit("detector.fallback_box_threshold", d.fallback_box_threshold)?;
            unit(
                "detector.fallback_text_threshold",
                d.fallback_text_threshold,
            )?;
            unit("detector.nms_threshold", d.nms_threshold)?;
            if d.shortest_edge == 0 || d.longest_edge < d.shortest_edge {
                return Err(bad(
                    "detector.shortest_edge",
                    "need 0 < shortest_edge <= longest_edge",
                ));
            }
        }
        if let Some(v) = &self.vlm {
            if !(v.endpoint.starts_with("http://") || v.endpoint.starts_with("https://")) {
                return Err(bad(
                    "vlm.endpoint",
                    format!("{:?} is not an http(s) URL", v.endpoint),
                ));
            }
            if v.timeout_s.is_nan() || v.timeout_s <= 0.0 || v.max_concurrency == 0 {
                return Err(bad("vlm", "timeout_s and max_concurrency must be > 0"));
            }
        }
        unit("pairs.clip_threshold", self.pairs.clip_threshold.abs())?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_empty_toml_gives_defaults() {
        let c: PerceiveConfig = toml::from_str("").unwrap();
        assert_eq!(c, PerceiveConfig::default());
        c.validate().unwrap();
    }

    #[test]
    fn config_sections_parse_and_fill_defaults() {
        let c: PerceiveConfig = toml::from_str(
            "provider = \"cuda\"\n[sam]\nencoder = \"e.onnx\"\ndecoder = \"d.onnx\"\npoints_per_side = 8\n\
             [vlm]\nendpoint = \"http://127.0.0.1:1\"\nresponse_format = \"json_schema\"\n",
        )
        .unwrap();
        assert_eq!(c.provider, Provider::Cuda);
        let sam = c.sam.as_ref().unwrap();
        assert_eq!(sam.points_per_side, 8);
        assert_eq!(sam.pred_iou_thresh, 0.88);
        assert_eq!(
            c.vlm.as_ref().unwrap().response_format,
            ResponseFormat::JsonSchema
        );
        c.validate().unwrap();
    }

    #[test]
    fn config_unknown_field_is_rejected() {
        let e = toml::from_str::<PerceiveConfig>("[sam]\npoint_per_side = 8\n").unwrap_err();
        assert!(e.to_string().contains("point_per_side"), "{e}");
    }

    #[test]
    fn config_validate_names_bad_field() {
        let mut c = PerceiveConfig {
            sam: Some(SamConfig {
                pred_iou_thresh: 1.5,
                ..Default::default()
            }),
            ..Default::default()
        };
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("sam.pred_iou_thresh"), "{e}");
        c.sam = Some(SamConfig {
            points_per_side: 0,
            ..Default::default()
        });
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .contains("points_per_side")
        );
        c.sam = None;
        c.vlm = Some(VlmConfig {
            endpoint: "ftp://x".into(),
            ..Default::default()
        });
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .contains("vlm.endpoint")
        );
    }
}
