//! The sentence-embedding text encoder (all-MiniLM-L6-v2, int8 ONNX): tokenise with the model's
//! `tokenizer.json`, run the transformer, mean-pool the last hidden state over the attention
//! mask, L2-normalise. Used for captions and, when CLIP is not configured, as the semantic space.
//!
//! Invariants: outputs are unit vectors of [`TextEncoder::dim`] (384) floats; padding never
//! contributes to the mean (without the mask the cosines collapse towards 0.9); the same text
//! gives the same vector regardless of what else is in the batch.

use std::path::Path;

use ort::value::TensorElementType as Ty;
use tokenizers::{PaddingParams, PaddingStrategy, Tokenizer, TruncationParams};

use super::config::{PerceiveConfig, TextModelConfig};
use super::onnx::{OnnxModel, Port, int_tensor};
use super::{PerceiveError, TextEmbedder};

/// A loaded MiniLM-style encoder. Cheap to share (`Arc`); [`TextEmbedder::embed`] is `&self`.
#[derive(Debug)]
pub struct TextEncoder {
    model: OnnxModel,
    tokenizer: Tokenizer,
    dim: usize,
    has_type_ids: bool,
}

/// Texts per model call; bounds the padded batch's memory.
const BATCH: usize = 32;

pub(crate) fn load_tokenizer(path: &Path) -> Result<Tokenizer, PerceiveError> {
    if !path.is_file() {
        return Err(PerceiveError::Io {
            file: path.display().to_string(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "tokenizer file not found"),
        });
    }
    Tokenizer::from_file(path).map_err(|e| PerceiveError::Malformed {
        file: path.display().to_string(),
        location: "tokenizer.json".into(),
        message: e.to_string(),
    })
}

impl TextEncoder {
    /// Load from a model and tokenizer file, with the default runtime settings (CPU, the
    /// library named by `ORT_DYLIB_PATH`).
    pub fn load(model: &Path, tokenizer: &Path) -> Result<TextEncoder, PerceiveError> {
        let t = TextModelConfig {
            model: model.into(),
            tokenizer: tokenizer.into(),
            max_len: 128,
        };
        TextEncoder::from_config(&PerceiveConfig::default(), &t)
    }

    /// Load `<dir>/minilm/model.onnx` + `<dir>/minilm/tokenizer.json` (setup_models.sh's layout).
    pub fn from_model_dir(dir: &Path) -> Result<TextEncoder, PerceiveError> {
        TextEncoder::load(
            &dir.join("minilm/model.onnx"),
            &dir.join("minilm/tokenizer.json"),
        )
    }

    pub fn from_config(
        cfg: &PerceiveConfig,
        t: &TextModelConfig,
    ) -> Result<TextEncoder, PerceiveError> {
        let model = OnnxModel::load(cfg, &t.model)?;
        model.require(
            &[
                Port {
                    name: "input_ids",
                    ty: Ty::Int64,
                },
                Port {
                    name: "attention_mask",
                    ty: Ty::Int64,
                },
            ],
            &[],
        )?;
        let (out_name, out_ty, out_shape) =
            model
                .outputs
                .first()
                .cloned()
                .ok_or_else(|| PerceiveError::Model {
                    model: t.model.display().to_string(),
                    message: "model has no outputs".into(),
                })?;
        if out_ty != Ty::Float32 || out_shape.len() != 3 || out_shape[2] <= 0 {
            return Err(PerceiveError::Model {
                model: t.model.display().to_string(),
                message: format!(
                    "output {out_name:?} is {out_ty:?} {out_shape:?}, expected f32 [batch, seq, dim]"
                ),
            });
        }
        let has_type_ids = model.input_type("token_type_ids").is_some();
        let mut tokenizer = load_tokenizer(&t.tokenizer)?;
        // Pad to the batch's longest text, not the file's fixed 128: same result under the
        // attention mask, less work.
        tokenizer.with_padding(Some(PaddingParams {
            strategy: PaddingStrategy::BatchLongest,
            ..Default::default()
        }));
        tokenizer
            .with_truncation(Some(TruncationParams {
                max_length: t.max_len,
                ..Default::default()
            }))
            .map_err(|e| PerceiveError::Malformed {
                file: t.tokenizer.display().to_string(),
                location: "truncation".into(),
                message: e.to_string(),
            })?;
        Ok(TextEncoder {
            dim: out_shape[2] as usize,
            model,
            tokenizer,
            has_type_ids,
        })
    }

    fn embed_batch(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>, PerceiveError> {
        let enc = self
            .tokenizer
            .encode_batch(texts.to_vec(), true)
            .map_err(|e| PerceiveError::Model {
                model: self.model.path.display().to_string(),
                message: format!("tokenizer: {e}"),
            })?;
        let b = enc.len();
        let seq = enc
            .iter()
            .map(|e| e.get_ids().len())
            .max()
            .unwrap_or(0)
            .max(1);
        let mut ids = vec![0i64; b * seq];
        let mut mask = vec![0i64; b * seq];
        let mut types = vec![0i64; b * seq];
        for (i, e) in enc.iter().enumerate() {
            for (j, ((id, m), t)) in e
                .get_ids()
                .iter()
                .zip(e.get_attention_mask())
                .zip(e.get_type_ids())
                .enumerate()
            {
                ids[i * seq + j] = *id as i64;
                mask[i * seq + j] = *m as i64;
                types[i * seq + j] = *t as i64;
            }
        }
        let shape = [b, seq];
        let mut inputs = vec![
            ("input_ids", int_tensor(Ty::Int64, &shape, &ids)?),
            ("attention_mask", int_tensor(Ty::Int64, &shape, &mask)?),
        ];
        if self.has_type_ids {
            inputs.push(("token_type_ids", int_tensor(Ty::Int64, &shape, &types)?));
        }
        let out_name = self.model.outputs[0].0.clone();
        let (oshape, hidden) = self.model.run_f32(inputs, &[&out_name])?.remove(0);
        if oshape != [b, seq, self.dim] {
            return Err(PerceiveError::Model {
                model: self.model.path.display().to_string(),
                message: format!("output shape {oshape:?}, expected {:?}", [b, seq, self.dim]),
            });
        }
        Ok((0..b)
            .map(|i| {
                mean_pool(
                    &hidden[i * seq * self.dim..(i + 1) * seq * self.dim],
                    &mask[i * seq..(i + 1) * seq],
                    self.dim,
                )
            })
            .collect())
    }
}

/// Attention-mask mean pooling of one `[seq, dim]` block, then L2 normalisation.
pub fn mean_pool(hidden: &[f32], mask: &[i64], dim: usize) -> Vec<f32> {
    let mut acc = vec![0f64; dim];
    let mut n = 0f64;
    for (t, m) in mask.iter().enumerate() {
        if *m != 0 {
            n += 1.0;
            for (a, h) in acc.iter_mut().zip(&hidden[t * dim..(t + 1) * dim]) {
                *a += *h as f64;
            }
        }
    }
    let n = n.max(1e-9);
    let v: Vec<f32> = acc.iter().map(|a| (a / n) as f32).collect();
    l2_normalize(v)
}

/// Scale to unit length (a zero vector stays zero).
pub fn l2_normalize(mut v: Vec<f32>) -> Vec<f32> {
    let n = v
        .iter()
        .map(|x| (*x as f64) * (*x as f64))
        .sum::<f64>()
        .sqrt();
    if n > 1e-12 {
        for x in &mut v {
            *x = (*x as f64 / n) as f32;
        }
    }
    v
}

/// Cosine of two vectors (0 when either is zero).
pub fn cosine(a: &[f32], b: &[f32]) -> f32 {
    let (mut ab, mut aa, mut bb) = (0f64, 0f64, 0f64);
    for (x, y) in a.iter().zip(b) {
        ab += (*x as f64) * (*y as f64);
        aa += (*x as f64) * (*x as f64);
        bb += (*y as f64) * (*y as f64);
    }
    if aa <= 0.0 || bb <= 0.0 {
        0.0
    } else {
        (ab / (aa.sqrt() * bb.sqrt())) as f32
    }
}

impl TextEmbedder for TextEncoder {
    fn dim(&self) -> usize {
        self.dim
    }

    fn embed(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>, PerceiveError> {
        let mut out = Vec::with_capacity(texts.len());
        for chunk in texts.chunks(BATCH) {
            out.extend(self.embed_batch(chunk)?);
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_pool_ignores_masked_tokens() {
        // Two real tokens and one pad token with a huge value that must not count.
        let hidden = [1.0, 0.0, 3.0, 0.0, 100.0, 100.0];
        let v = mean_pool(&hidden, &[1, 1, 0], 2);
        assert_eq!(v, vec![1.0, 0.0]);
    }

    #[test]
    fn l2_normalize_gives_unit_length_and_keeps_zero() {
        let v = l2_normalize(vec![3.0, 4.0]);
        assert!((v[0] - 0.6).abs() < 1e-6 && (v[1] - 0.8).abs() < 1e-6);
        assert_eq!(l2_normalize(vec![0.0, 0.0]), vec![0.0, 0.0]);
    }

    #[test]
    fn cosine_matches_hand_computed_values() {
        assert!((cosine(&[1.0, 0.0], &[1.0, 1.0]) - std::f32::consts::FRAC_1_SQRT_2).abs() < 1e-6);
        assert_eq!(cosine(&[1.0, 0.0], &[0.0, 2.0]), 0.0);
        assert_eq!(cosine(&[0.0, 0.0], &[1.0, 0.0]), 0.0);
    }
}
