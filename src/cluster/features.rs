//! Per-view instance-feature losses (the paper's eq. 3–4, and OpenGaussian's originals for the
//! ablation) with their exact gradients with respect to the rendered feature image, and the
//! per-view masks they read.
//!
//! Inputs are the renderer's feature planes (`F` planes of `width × height`, planar, channel
//! `c` of pixel `p` at `c * hw + p`) and one mask-id map at the training resolution (`-1` = no
//! mask) with a confidence per mask id. For mask `i` with pixel set `B_i` (`n_i` pixels), `M(p)`
//! the rendered feature of pixel `p`, `μ_i = (1/n_i) Σ_{p∈B_i} M(p)` and confidence `C_i`:
//!
//! **GaussianGraph** ([`InstanceLoss::GaussianGraph`]):
//! - smoothing `L_s = (1/P) Σ_i C_i Σ_{p∈B_i} ‖M(p) − μ_i‖²`, `P = Σ_i n_i` the masked pixel
//!   count. The paper's eq. 3 is the unnormalised sum; dividing by `P` makes the value a
//!   confidence-weighted per-pixel variance, independent of the training resolution.
//! - contrastive `L_c = 1/(m(m+1)) Σ_i Σ_{j≠i} (C_i + C_j) / (2 (‖μ_i − μ_j‖² + ε))`, `m` the
//!   number of masks present in the view. The paper's eq. 4 has no `ε`; it is config
//!   (`contrast_eps`) and defaults to 1, the constant of OpenGaussian's separation loss. A small
//!   `ε` is unstable in practice: at the start every mask mean is near the same point, the
//!   gradient is ~1/d³ and thousands of times larger than later, and Adam's second moment
//!   (β2 = 0.999) then shrinks the feature steps for thousands of iterations. Measured on the
//!   three-object test scene (`tests/splat_features.rs`, 600 iterations): ε = 1e-3 gives
//!   per-Gaussian inter/intra-object distance 1.09 / 0.81, ε = 0.1 gives 2.22 / 0.80, ε = 1
//!   gives 4.11 / 0.52.
//!
//! **OpenGaussian** ([`InstanceLoss::OpenGaussian`], no confidences):
//! - cohesion `L_s = (1/m) Σ_i (1/n_i) Σ_{p∈B_i} ‖M(p) − μ_i‖²` (per-mask mean, then the mean
//!   over masks, as its public code).
//! - separation `L_c = (1/m²) Σ_i Σ_{j≠i} 1 / (‖μ_i − μ_j‖² + 1)` (the mean of the m × m
//!   inverse-distance matrix with a zero diagonal).
//!
//! The total is `smooth_weight · L_s + contrast_weight · L_c` (defaults 0.1 and 1: OpenGaussian
//! weights cohesion by 0.1; the same weights are used for both kinds so that the ablation
//! changes only the loss forms).
//!
//! Gradients go through the means. For the smoothing terms the mean's contribution vanishes
//! identically: `∂/∂M(p) Σ_{q∈B_i} ‖M(q) − μ_i‖² = 2 (M(p) − μ_i) − (2/n_i) Σ_q (M(q) − μ_i)`
//! and the last sum is zero by the definition of `μ_i`. For the contrastive terms
//! `∂L_c/∂M(p) = (1/n_i) ∂L_c/∂μ_i` for `p ∈ B_i`. Everything is computed in f64
//! ([`instance_loss_f64`], the reference the finite-difference tests check) and the f32 entry
//! point [`instance_loss`] converts at the edges.
//!
//! Invariants: pixels with no mask get zero gradient; a view with fewer than two masks has no
//! contrastive term; masks are resampled (nearest) to the training resolution once, when a view
//! is first used ([`ViewMasks::from_perception`]).

use std::collections::HashMap;

use rand::Rng;

use crate::perceive::{ImagePerception, PerceiveError, PerceptionSource};
use crate::scene::Dataset;

/// Which pair of instance losses to train with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InstanceLoss {
    /// The paper's confidence-weighted smoothing and contrastive losses (eq. 3–4).
    #[default]
    GaussianGraph,
    /// OpenGaussian's cohesion and separation losses (no confidence), for the ablation.
    OpenGaussian,
}

/// Loss kind and weights.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LossConfig {
    pub kind: InstanceLoss,
    pub smooth_weight: f64,
    pub contrast_weight: f64,
    /// ε in the GaussianGraph contrastive denominator, `‖μ_i − μ_j‖² + ε` (OpenGaussian's is
    /// fixed at 1). See the module doc for why the default is 1 and not "small".
    pub contrast_eps: f64,
}

impl Default for LossConfig {
    fn default() -> Self {
        LossConfig {
            kind: InstanceLoss::GaussianGraph,
            smooth_weight: 0.1,
            contrast_weight: 1.0,
            contrast_eps: 1.0,
        }
    }
}

/// The value of one view's loss and its gradient.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureLoss<T> {
    /// `smooth_weight · smooth + contrast_weight · contrast`.
    pub loss: f64,
    /// Unweighted smoothing / cohesion term.
    pub smooth: f64,
    /// Unweighted contrastive / separation term.
    pub contrast: f64,
    /// Masks with at least one pixel in the map.
    pub masks: usize,
    /// d loss / d feature image, planar like the input.
    pub grad: Vec<T>,
}

/// Mean feature of every mask present in `ids`, in order of first appearance.
struct MaskStats {
    /// Mask id of each compact index.
    ids: Vec<i32>,
    /// Pixel counts.
    n: Vec<f64>,
    /// Means, `dim` per mask.
    mean: Vec<f64>,
    /// Compact index of each pixel (`usize::MAX` where no mask).
    of_pixel: Vec<usize>,
}

fn mask_stats(features: &[f64], dim: usize, ids: &[i32]) -> MaskStats {
    let hw = ids.len();
    let mut index: HashMap<i32, usize> = HashMap::new();
    let mut st = MaskStats {
        ids: Vec::new(),
        n: Vec::new(),
        mean: Vec::new(),
        of_pixel: vec![usize::MAX; hw],
    };
    for (p, &id) in ids.iter().enumerate() {
        if id < 0 {
            continue;
        }
        let k = *index.entry(id).or_insert_with(|| {
            st.ids.push(id);
            st.n.push(0.0);
            st.mean.extend(std::iter::repeat_n(0.0, dim));
            st.ids.len() - 1
        });
        st.of_pixel[p] = k;
        st.n[k] += 1.0;
        for c in 0..dim {
            st.mean[k * dim + c] += features[c * hw + p];
        }
    }
    for (k, &n) in st.n.iter().enumerate() {
        for c in 0..dim {
            st.mean[k * dim + c] /= n;
        }
    }
    st
}

/// The instance loss of one view and its exact gradient, in f64 (the reference).
///
/// `features`: `dim` planes of `ids.len()` pixels. `ids`: mask id per pixel (−1 = none).
/// `confidence[id]`: confidence of mask `id` (ignored by OpenGaussian; negative values count
/// as 0). Panics if a present id has no confidence or the lengths disagree.
pub fn instance_loss_f64(
    features: &[f64],
    dim: usize,
    ids: &[i32],
    confidence: &[f32],
    cfg: &LossConfig,
) -> FeatureLoss<f64> {
    let hw = ids.len();
    assert_eq!(features.len(), dim * hw, "feature planes vs mask map size");
    let st = mask_stats(features, dim, ids);
    let m = st.ids.len();
    let gg = cfg.kind == InstanceLoss::GaussianGraph;
    let conf: Vec<f64> = st
        .ids
        .iter()
        .map(|&id| {
            if gg {
                (confidence[id as usize] as f64).max(0.0)
            } else {
                1.0
            }
        })
        .collect();
    let mut grad = vec![0.0; dim * hw];
    if m == 0 {
        return FeatureLoss {
            loss: 0.0,
            smooth: 0.0,
            contrast: 0.0,
            masks: 0,
            grad,
        };
    }
    // Smoothing: per-mask weight a_k so that L_s = Σ_k a_k Σ_{p∈B_k} ‖M(p) − μ_k‖².
    let total_px: f64 = st.n.iter().sum();
    let a: Vec<f64> = (0..m)
        .map(|k| {
            if gg {
                conf[k] / total_px
            } else {
                1.0 / (m as f64 * st.n[k])
            }
        })
        .collect();
    let mut smooth = 0.0;
    for p in 0..hw {
        let k = st.of_pixel[p];
        if k == usize::MAX {
            continue;
        }
        for c in 0..dim {
            let d = features[c * hw + p] - st.mean[k * dim + c];
            smooth += a[k] * d * d;
            grad[c * hw + p] = cfg.smooth_weight * 2.0 * a[k] * d;
        }
    }
    // Contrastive: L_c = K Σ_{i<j} w_ij / (‖μ_i − μ_j‖² + e), over unordered pairs.
    let (k_norm, e) = if gg {
        (1.0 / (m as f64 * (m as f64 + 1.0)), cfg.contrast_eps)
    } else {
        (2.0 / (m as f64 * m as f64), 1.0)
    };
    let mut contrast = 0.0;
    let mut d_mean = vec![0.0; m * dim];
    for i in 0..m {
        for j in i + 1..m {
            let w = if gg { conf[i] + conf[j] } else { 1.0 };
            let mut d2 = 0.0;
            for c in 0..dim {
                let d = st.mean[i * dim + c] - st.mean[j * dim + c];
                d2 += d * d;
            }
            let den = d2 + e;
            contrast += k_norm * w / den;
            // ∂(w / den)/∂μ_i = −w / den² · 2 (μ_i − μ_j); μ_j gets the opposite.
            let s = -2.0 * k_norm * w / (den * den);
            for c in 0..dim {
                let d = st.mean[i * dim + c] - st.mean[j * dim + c];
                d_mean[i * dim + c] += s * d;
                d_mean[j * dim + c] -= s * d;
            }
        }
    }
    for p in 0..hw {
        let k = st.of_pixel[p];
        if k == usize::MAX {
            continue;
        }
        for c in 0..dim {
            grad[c * hw + p] += cfg.contrast_weight * d_mean[k * dim + c] / st.n[k];
        }
    }
    FeatureLoss {
        loss: cfg.smooth_weight * smooth + cfg.contrast_weight * contrast,
        smooth,
        contrast,
        masks: m,
        grad,
    }
}

/// [`instance_loss_f64`] on the renderer's f32 planes (computed in f64, gradient in f32).
pub fn instance_loss(
    features: &[f32],
    dim: usize,
    ids: &[i32],
    confidence: &[f32],
    cfg: &LossConfig,
) -> FeatureLoss<f32> {
    let f: Vec<f64> = features.iter().map(|&v| v as f64).collect();
    let r = instance_loss_f64(&f, dim, ids, confidence, cfg);
    FeatureLoss {
        loss: r.loss,
        smooth: r.smooth,
        contrast: r.contrast,
        masks: r.masks,
        grad: r.grad.iter().map(|&v| v as f32).collect(),
    }
}

/// One view's masks at the training resolution.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewMasks {
    pub width: u32,
    pub height: u32,
    /// Mask id per pixel per level (−1 = none), `width × height` each.
    pub levels: Vec<Vec<i32>>,
    /// Confidence of every mask id.
    pub confidence: Vec<f32>,
}

impl ViewMasks {
    /// Check `p`'s maps and resample them (nearest: training pixel `x` reads source pixel
    /// `⌊(x + ½) · W_src / W⌋`) to `width × height`.
    pub fn from_perception(
        p: &ImagePerception,
        width: u32,
        height: u32,
    ) -> Result<ViewMasks, PerceiveError> {
        let bad = |location: String, message: String| PerceiveError::Malformed {
            file: p.image.clone(),
            location,
            message,
        };
        if p.levels.is_empty() || p.width == 0 || p.height == 0 {
            return Err(bad(
                "levels".into(),
                format!(
                    "{} levels of {}×{}: need at least one non-empty level",
                    p.levels.len(),
                    p.width,
                    p.height
                ),
            ));
        }
        let (sw, sh) = (p.width as usize, p.height as usize);
        let (w, h) = (width as usize, height as usize);
        let n_masks = p.masks.len() as i32;
        let xs: Vec<usize> = (0..w)
            .map(|x| (((2 * x + 1) * sw) / (2 * w)).min(sw - 1))
            .collect();
        let ys: Vec<usize> = (0..h)
            .map(|y| (((2 * y + 1) * sh) / (2 * h)).min(sh - 1))
            .collect();
        let mut levels = Vec::with_capacity(p.levels.len());
        for (l, map) in p.levels.iter().enumerate() {
            if map.len() != sw * sh {
                return Err(bad(
                    format!("levels[{l}]"),
                    format!("{} ids for a {sw}×{sh} image", map.len()),
                ));
            }
            if let Some(i) = map.iter().position(|&v| v < -1 || v >= n_masks) {
                return Err(bad(
                    format!("levels[{l}][{i}]"),
                    format!("mask id {} is not in -1..{n_masks}", map[i]),
                ));
            }
            let out = if (sw, sh) == (w, h) {
                map.clone()
            } else {
                let mut out = Vec::with_capacity(w * h);
                for &sy in &ys {
                    out.extend(xs.iter().map(|&sx| map[sy * sw + sx]));
                }
                out
            };
            levels.push(out);
        }
        Ok(ViewMasks {
            width,
            height,
            levels,
            confidence: p.masks.iter().map(|m| m.confidence).collect(),
        })
    }

    /// Drop every level but the one `fixed` selects (memory: a run with a fixed level keeps one
    /// map per view); `None` keeps them all.
    pub fn retain_level(&mut self, fixed: Option<u32>) {
        if let Some(l) = fixed {
            let keep = (l as usize).min(self.levels.len() - 1);
            let map = self.levels.swap_remove(keep);
            self.levels = vec![map];
        }
    }

    /// The level to train on this iteration: `fixed` (clamped to the coarsest level this view
    /// has) or, when `None`, one drawn uniformly.
    pub fn pick_level(&self, fixed: Option<u32>, rng: &mut impl Rng) -> usize {
        let n = self.levels.len();
        match fixed {
            Some(l) => (l as usize).min(n - 1),
            None => rng.random_range(0..n),
        }
    }
}

/// Where the training loop gets each view's masks: dataset view index → its perception, or
/// `None` when the view has none (it is then trained on RGB alone, if at all). Any
/// `Fn(usize) -> Result<Option<ImagePerception>, PerceiveError>` is one.
pub trait MaskSource: Sync {
    fn masks(&self, view: usize) -> Result<Option<ImagePerception>, PerceiveError>;
}

impl<F> MaskSource for F
where
    F: Fn(usize) -> Result<Option<ImagePerception>, PerceiveError> + Sync,
{
    fn masks(&self, view: usize) -> Result<Option<ImagePerception>, PerceiveError> {
        self(view)
    }
}

/// Masks from any [`PerceptionSource`] (the ONNX pipeline, imported files, the ground-truth
/// oracle), asked per view with the view's image bytes. Nothing is kept here: the training
/// loop asks once per view and keeps the resampled maps itself.
pub struct PerceptionMasks<'a> {
    source: &'a dyn PerceptionSource,
    dataset: &'a Dataset,
}

impl<'a> PerceptionMasks<'a> {
    pub fn new(source: &'a dyn PerceptionSource, dataset: &'a Dataset) -> Self {
        PerceptionMasks { source, dataset }
    }
}

impl MaskSource for PerceptionMasks<'_> {
    fn masks(&self, view: usize) -> Result<Option<ImagePerception>, PerceiveError> {
        let Some(v) = self.dataset.views.get(view) else {
            return Ok(None);
        };
        let path = self.dataset.image_path(v);
        let bytes = std::fs::read(&path).map_err(|source| PerceiveError::Io {
            file: path.display().to_string(),
            source,
        })?;
        self.source.perceive(&v.name, &bytes).map(Some)
    }
}

/// A text embedder that gives every text the same unit vector: for running the oracle as a
/// mask source, where only masks and confidences matter, without a real text encoder.
pub struct ConstantEmbedder;

impl crate::perceive::TextEmbedder for ConstantEmbedder {
    fn dim(&self) -> usize {
        1
    }
    fn embed(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>, PerceiveError> {
        Ok(vec![vec![1.0]; texts.len()])
    }
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn cfgs() -> Vec<LossConfig> {
        vec![
            LossConfig::default(),
            LossConfig {
                kind: InstanceLoss::OpenGaussian,
                ..Default::default()
            },
            LossConfig {
                smooth_weight: 0.7,
                contrast_weight: 0.3,
                contrast_eps: 0.05,
                ..Default::default()
            },
        ]
    }

    fn random_case(seed: u64) -> (Vec<f64>, usize, Vec<i32>, Vec<f32>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let dim = rng.random_range(1..5);
        let hw = rng.random_range(6..40);
        let n_masks: i32 = rng.random_range(1..6);
        let ids: Vec<i32> = (0..hw).map(|_| rng.random_range(-1..n_masks)).collect();
        let conf: Vec<f32> = (0..n_masks).map(|_| rng.random_range(0.2..1.0)).collect();
        let f: Vec<f64> = (0..dim * hw).map(|_| rng.random_range(-1.0..1.0)).collect();
        (f, dim, ids, conf)
    }

    #[test]
    fn instance_loss_gradients_match_finite_differences() {
        for seed in 0..30 {
            let (f, dim, ids, conf) = random_case(seed);
            for cfg in cfgs() {
                let r = instance_loss_f64(&f, dim, &ids, &conf, &cfg);
                let h = 1e-6;
                for i in 0..f.len() {
                    let mut fp = f.clone();
                    fp[i] += h;
                    let mut fm = f.clone();
                    fm[i] -= h;
                    let lp = instance_loss_f64(&fp, dim, &ids, &conf, &cfg).loss;
                    let lm = instance_loss_f64(&fm, dim, &ids, &conf, &cfg).loss;
                    let fd = (lp - lm) / (2.0 * h);
                    let tol = 1e-6 * (1.0 + fd.abs().max(r.grad[i].abs()));
                    assert!(
                        (fd - r.grad[i]).abs() < tol,
                        "seed {seed} {cfg:?} element {i}: analytic {} fd {fd}",
                        r.grad[i]
                    );
                    if ids[i % ids.len()] < 0 {
                        assert_eq!(r.grad[i], 0.0);
                    }
                }
            }
        }
    }

    #[test]
    fn instance_loss_hand_computed_two_masks() {
        // 1 channel, 4 pixels: mask 0 = {0, 1} with values 0 and 2 (mean 1), mask 1 = {2} with
        // value 4, pixel 3 unmasked. Confidences 0.5 and 1.
        let f = [0.0, 2.0, 4.0, 9.0];
        let ids = [0, 0, 1, -1];
        let conf = [0.5, 1.0];
        let gg = LossConfig {
            smooth_weight: 1.0,
            contrast_weight: 1.0,
            contrast_eps: 0.0,
            kind: InstanceLoss::GaussianGraph,
        };
        let r = instance_loss_f64(&f, 1, &ids, &conf, &gg);
        // L_s = (1/3) · 0.5 · (1 + 1) = 1/3.
        assert!((r.smooth - 1.0 / 3.0).abs() < 1e-12, "{}", r.smooth);
        // L_c = 1/(2·3) · 2 · (0.5 + 1)/(2 · 9) = 1/36.
        assert!((r.contrast - 1.0 / 36.0).abs() < 1e-12, "{}", r.contrast);
        assert_eq!(r.masks, 2);
        // dL_c/dμ_0 = −2 · (1/6) · 1.5 · (1 − 4)/81 = 1/54; split over 2 pixels.
        // dL_s/dM(0) = 2 · (0.5/3) · (0 − 1) = −1/3.
        assert!((r.grad[0] - (-1.0 / 3.0 + 1.0 / 108.0)).abs() < 1e-12);
        assert!((r.grad[1] - (1.0 / 3.0 + 1.0 / 108.0)).abs() < 1e-12);
        // Mask 1 has one pixel: no smoothing, dL_c/dμ_1 = −1/54.
        assert!((r.grad[2] + 1.0 / 54.0).abs() < 1e-12);
        assert_eq!(r.grad[3], 0.0);

        let og = LossConfig {
            kind: InstanceLoss::OpenGaussian,
            ..gg
        };
        let r = instance_loss_f64(&f, 1, &ids, &conf, &og);
        // Cohesion: (1/2)(2/2 + 0) = 0.5; separation: (1/4) · 2 · 1/(9 + 1) = 0.05.
        assert!((r.smooth - 0.5).abs() < 1e-12);
        assert!((r.contrast - 0.05).abs() < 1e-12);
        // dL/dM(0) = 2 · (1/(2·2)) · (−1) + (1/2) · (−2 · (2/4) · (1 − 4)/10²) = −0.5 + 0.015.
        assert!((r.grad[0] - (-0.5 + 0.015)).abs() < 1e-12, "{}", r.grad[0]);
    }

    #[test]
    fn instance_loss_without_masks_or_with_one_mask_has_no_contrast() {
        let f = [1.0, 2.0, 3.0];
        let none = instance_loss_f64(&f, 1, &[-1, -1, -1], &[], &LossConfig::default());
        assert_eq!((none.loss, none.masks), (0.0, 0));
        assert!(none.grad.iter().all(|&g| g == 0.0));
        let one = instance_loss_f64(&f, 1, &[0, 0, -1], &[1.0], &LossConfig::default());
        assert_eq!((one.contrast, one.masks), (0.0, 1));
        assert!(one.smooth > 0.0);
    }

    #[test]
    fn uniform_masks_far_apart_have_zero_smoothing_and_small_contrast() {
        // Two constant masks 10 apart: smoothing 0, contrast tiny, gradient only pushes apart.
        let f = [0.0, 0.0, 10.0, 10.0];
        let r = instance_loss_f64(&f, 1, &[3, 3, 5, 5], &[0.0; 6], &LossConfig::default());
        assert_eq!(r.smooth, 0.0);
        let r = instance_loss_f64(
            &f,
            1,
            &[3, 3, 5, 5],
            &[1.0; 6],
            &LossConfig {
                kind: InstanceLoss::OpenGaussian,
                ..Default::default()
            },
        );
        assert_eq!(r.smooth, 0.0);
        assert!(r.contrast < 0.01);
        assert!(r.grad[0] > 0.0 && r.grad[2] < 0.0, "{:?}", r.grad);
    }

    fn perception(w: u32, h: u32, levels: Vec<Vec<i32>>, n_masks: usize) -> ImagePerception {
        ImagePerception {
            image: "a.png".into(),
            width: w,
            height: h,
            levels,
            masks: (0..n_masks)
                .map(|i| crate::perceive::MaskInfo {
                    level: 0,
                    bbox: [0.0; 4],
                    area: 1,
                    confidence: 0.1 * i as f32,
                    feature: vec![],
                })
                .collect(),
            objects: vec![],
            relations: vec![],
        }
    }

    #[test]
    fn view_masks_resample_nearest_and_validate_ids() {
        // 4×2 map, halved to 2×1: pixel x reads source ⌊(x + ½)·2⌋ = 1, 3 of row ⌊½·2⌋ = 1.
        let p = perception(4, 2, vec![vec![0, 1, 2, 3, 4, 5, 6, -1]], 7);
        let v = ViewMasks::from_perception(&p, 2, 1).unwrap();
        assert_eq!(v.levels, vec![vec![5, -1]]);
        assert_eq!(v.confidence.len(), 7);
        // Upsampled ×2: each source pixel covers a 2×2 block.
        let v = ViewMasks::from_perception(&p, 8, 4).unwrap();
        assert_eq!(&v.levels[0][..8], &[0, 0, 1, 1, 2, 2, 3, 3]);
        assert_eq!(&v.levels[0][16..24], &[4, 4, 5, 5, 6, 6, -1, -1]);
        let same = ViewMasks::from_perception(&p, 4, 2).unwrap();
        assert_eq!(same.levels, p.levels);
        let bad = perception(2, 1, vec![vec![0, 7]], 7);
        let e = ViewMasks::from_perception(&bad, 2, 1)
            .unwrap_err()
            .to_string();
        assert!(e.contains("levels[0][1]") && e.contains('7'), "{e}");
        let short = perception(2, 2, vec![vec![0, 1]], 7);
        assert!(ViewMasks::from_perception(&short, 2, 2).is_err());
        assert!(ViewMasks::from_perception(&perception(2, 2, vec![], 0), 2, 2).is_err());
    }

    #[test]
    fn pick_level_clamps_fixed_and_draws_all_levels() {
        let p = perception(1, 1, vec![vec![0], vec![0], vec![-1]], 1);
        let v = ViewMasks::from_perception(&p, 1, 1).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        assert_eq!(v.pick_level(Some(1), &mut rng), 1);
        assert_eq!(v.pick_level(Some(9), &mut rng), 2);
        let mut one = v.clone();
        one.retain_level(Some(2));
        assert_eq!(one.levels, vec![vec![-1]]);
        assert_eq!(one.pick_level(Some(2), &mut rng), 0);
        let mut seen = [false; 3];
        for _ in 0..100 {
            seen[v.pick_level(None, &mut rng)] = true;
        }
        assert_eq!(seen, [true; 3]);
    }

    #[test]
    fn f32_entry_point_agrees_with_f64_reference() {
        let (f, dim, ids, conf) = random_case(7);
        let f32s: Vec<f32> = f.iter().map(|&v| v as f32).collect();
        let back: Vec<f64> = f32s.iter().map(|&v| v as f64).collect();
        let a = instance_loss(&f32s, dim, &ids, &conf, &LossConfig::default());
        let b = instance_loss_f64(&back, dim, &ids, &conf, &LossConfig::default());
        assert_eq!(a.loss, b.loss);
        for (x, y) in a.grad.iter().zip(&b.grad) {
            assert_eq!(*x, *y as f32);
        }
    }
}
