//! Evaluation of the queries on synthetic rooms: grounding accuracy A@0.1 / A@0.25 of the
//! Sr3D-style expressions the generator writes (by reference type and easy/hard, for each
//! grounding path), and 3D segmentation mIoU of category, synonym and attribute queries.
//!
//! [`gt_graph`] builds the scene graph exactly from the ground truth (one node per object with
//! its category, caption, tight box, front and the oracle's embedding of
//! `"<category>: <caption>"`; the GT relations as kept edges), which separates query errors
//! from graph errors; the `eval --synthetic` command scores the graph the chain built too.
//!
//! Rows are one JSON object per figure, e.g.
//! `{"metric":"A@0.25","path":"spatial","difficulty":"easy","reference_type":"superlative","value":0.81,"n":26}`
//! plus one row per difficulty and path without `reference_type`; segmentation rows read
//! `{"metric":"segmentation_miou","query_type":"category","value":0.92,"n":13}`.
//!
//! Invariants: the expressions' answers come from the generator's ground truth only; the
//! query code never sees it (it gets the text and the graph); an expression the path does not
//! answer counts as a miss; segmentation IoU is over Gaussians when their GT instances are
//! given, else over GT objects weighted by their surface samples.

use std::collections::BTreeMap;

use serde::Serialize;

use super::EvalError;
use super::oracle::object_text;
use super::synth::gt::GroundTruth;
use super::synth::scene::ObjectKind;
use crate::graph::{
    Edge, EdgeSource, FeatureSpace, GraphBox, GraphStats, Node, SceneFrame, SceneGraph,
};
use crate::perceive::TextEmbedder;
use crate::query::config::QueryConfig;
use crate::query::encoder::QueryEmbedder;
use crate::query::index::QueryGraph;
use crate::query::segment::{SegmentOptions, segment};
use crate::query::{GroundPath, Viewpoint, ground_spatial};
use crate::util::geom::{Obb, box_iou};

/// The A@k thresholds reported.
pub const KS: [f64; 2] = [0.1, 0.25];

/// One figure.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct QueryRow {
    pub metric: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub path: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub difficulty: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reference_type: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub query_type: Option<String>,
    pub value: f64,
    /// How many queries the figure is over.
    pub n: usize,
}

/// The scene graph of a synthetic room built exactly from its ground truth (module doc).
/// Node ids are the GT object ids; structure (floor, walls) gets no label, as under the
/// oracle's perception.
pub fn gt_graph(gt: &GroundTruth, embedder: &dyn TextEmbedder) -> Result<SceneGraph, EvalError> {
    let texts: Vec<String> = gt
        .objects
        .iter()
        .map(|o| object_text(&o.category, &o.caption))
        .collect();
    let refs: Vec<&str> = texts.iter().map(String::as_str).collect();
    let feats = embedder.embed(&refs)?;
    if feats.len() != refs.len() {
        return Err(EvalError::Invalid {
            what: "text embedder".into(),
            message: format!("{} vectors for {} texts", feats.len(), refs.len()),
        });
    }
    let nodes: Vec<Node> = gt
        .objects
        .iter()
        .zip(feats)
        .map(|(o, f)| {
            let structure = o.kind == ObjectKind::Structure;
            Node {
                id: o.id,
                label: (!structure).then(|| o.category.clone()),
                label_votes: vec![],
                caption: o.caption.clone(),
                captions: vec![o.caption.clone()],
                feature: crate::perceive::text::l2_normalize(f),
                bbox: GraphBox {
                    center: o.obb.center,
                    size: o.obb.size,
                    yaw: o.obb.yaw,
                },
                centroid: o.obb.center,
                n_gaussians: o.surface_points.len().max(1) as u64,
                views: vec![],
                front: o.front.map(|f| [f[0], f[1], 0.0]),
            }
        })
        .collect();
    let edges: Vec<Edge> = gt
        .relations
        .iter()
        .enumerate()
        .map(|(i, t)| Edge {
            id: i as u32,
            subject: t.subject,
            predicate: t.predicate.clone(),
            object: t.object,
            votes: 1,
            source_views: vec![],
            source: EdgeSource::Reported,
            kept: true,
            reason: None,
            corrections: vec![],
            reported: None,
            text_score: None,
        })
        .collect();
    let [sx, sy, sz] = gt.room_size;
    Ok(SceneGraph {
        scene_id: format!("gt-{}-{}", gt.preset, gt.seed),
        frame: SceneFrame::z_up((sx * sx + sy * sy + sz * sz).sqrt()),
        feature_space: FeatureSpace {
            encoder: "minilm".into(),
            dim: embedder.dim(),
            perception_source: "oracle".into(),
        },
        config: serde_json::Value::Null,
        stats: GraphStats::default(),
        nodes,
        edges,
        created_at_ms: 0,
    })
}

/// The ground truth of a synthetic room without rendering it (objects, boxes, relations,
/// expressions, surface samples; no views).
pub fn gt_without_render(preset: &str, seed: u64) -> Result<GroundTruth, EvalError> {
    use super::synth::{SynthOptions, ground_truth, layout, sample_surface_points};
    let opts = SynthOptions::new(preset, seed, "unused")?;
    let scene = layout::generate(&opts.preset, seed);
    let samples = sample_surface_points(&scene, opts.points_per_m2, seed);
    Ok(ground_truth(&scene, &[], vec![], &samples))
}

/// A graph box as a z-up world box: the yaw is turned by the bearing of the frame's x axis.
pub fn world_obb(frame: &SceneFrame, b: &GraphBox) -> Obb {
    let x = frame.x_axis;
    Obb {
        center: b.center,
        size: b.size,
        yaw: b.yaw + x[1].atan2(x[0]),
    }
}

/// One expression's outcome.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GroundingOutcome {
    pub expression: u32,
    pub utterance: String,
    pub reference_type: String,
    pub hard: bool,
    pub target: u32,
    pub predicted: Option<u32>,
    pub iou: f64,
    pub path: GroundPath,
}

/// The expression's reference type as its serialized name (`vertical`, `between`, …).
pub fn rt_name(e: &super::synth::relations::Expression) -> String {
    serde_json::to_value(e.reference_type)
        .ok()
        .and_then(|v| v.as_str().map(String::from))
        .unwrap_or_default()
}

/// Ground every expression of `gt` with the spatial reasoner.
pub fn ground_expressions_spatial(
    g: &SceneGraph,
    gt: &GroundTruth,
    emb: Option<&dyn QueryEmbedder>,
    cfg: &QueryConfig,
) -> Result<Vec<GroundingOutcome>, EvalError> {
    let q = QueryGraph::new(g);
    gt.expressions
        .iter()
        .map(|e| {
            let r =
                ground_spatial(&q, &e.utterance, emb, &Viewpoint::Auto, cfg).map_err(|err| {
                    EvalError::Invalid {
                        what: format!("expression {} ({:?})", e.id, e.utterance),
                        message: err.to_string(),
                    }
                })?;
            Ok(outcome(
                &g.frame,
                gt,
                e,
                r.node.map(|n| (n.id, n.bbox)),
                GroundPath::Spatial,
            ))
        })
        .collect()
}

/// At most `limit` expressions of `gt` (all of them with `None`), as indices into
/// `gt.expressions`, in order: the easy and the hard ones in proportion to their counts (each
/// stratum keeps at least one expression when it has any and the limit allows), evenly spaced
/// within each stratum, so that the generator's grouping by reference type and target is
/// sampled across. The same room and limit give the same subset.
pub fn expression_subset(gt: &GroundTruth, limit: Option<usize>) -> Vec<usize> {
    let n = gt.expressions.len();
    let limit = match limit {
        Some(l) if l < n => l,
        _ => return (0..n).collect(),
    };
    let (hard, easy): (Vec<usize>, Vec<usize>) = (0..n).partition(|&i| gt.expressions[i].hard);
    let mut n_hard = ((limit * hard.len()) as f64 / n as f64).round() as usize;
    if limit >= 2 {
        n_hard = n_hard.clamp(
            usize::from(!hard.is_empty()),
            limit - usize::from(!easy.is_empty()),
        );
    }
    let n_hard = n_hard.min(hard.len()).min(limit);
    let n_easy = (limit - n_hard).min(easy.len());
    let spaced = |v: &[usize], k: usize| -> Vec<usize> {
        (0..k)
            .map(|j| v[((2 * j + 1) * v.len()) / (2 * k)])
            .collect()
    };
    let mut out = spaced(&easy, n_easy);
    out.extend(spaced(&hard, n_hard));
    out.sort_unstable();
    out
}

/// What the LLM path did over a set of expressions.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LlmRun {
    /// One outcome per expression, recording the path that answered it.
    pub outcomes: Vec<GroundingOutcome>,
    /// Chat requests made, over all expressions.
    pub calls: u32,
    /// Wall-clock seconds of the whole run.
    pub seconds: f64,
}

/// Ground the expressions of `gt` at `indices` through the LLM path (falling back to the
/// spatial reasoner where the LLM fails), one after the other.
pub async fn ground_expressions_llm(
    g: &SceneGraph,
    gt: &GroundTruth,
    indices: &[usize],
    emb: Option<std::sync::Arc<dyn QueryEmbedder>>,
    cfg: &QueryConfig,
    llm: &dyn crate::query::llm::ChatModel,
    lcfg: &crate::query::LlmConfig,
) -> Result<LlmRun, EvalError> {
    let t = std::time::Instant::now();
    let q = std::sync::Arc::new(QueryGraph::new(g));
    let mut run = LlmRun::default();
    for &i in indices {
        let e = &gt.expressions[i];
        let r = crate::query::ground_llm(
            q.clone(),
            &e.utterance,
            emb.clone(),
            &Viewpoint::Auto,
            cfg,
            llm,
            lcfg,
        )
        .await
        .map_err(|err| EvalError::Invalid {
            what: format!("expression {} ({:?})", e.id, e.utterance),
            message: err.to_string(),
        })?;
        run.calls += r.llm.as_ref().map_or(0, |t| t.calls);
        let answer = r.grounding.node.map(|n| (n.id, n.bbox));
        run.outcomes.push(outcome(&g.frame, gt, e, answer, r.path));
    }
    run.seconds = t.elapsed().as_secs_f64();
    Ok(run)
}

/// The share of outcomes the LLM itself answered (the rest fell back), as a row.
pub fn llm_answer_rate(outcomes: &[GroundingOutcome]) -> QueryRow {
    let n = outcomes.len();
    let llm = outcomes
        .iter()
        .filter(|o| o.path == GroundPath::Llm)
        .count();
    QueryRow {
        metric: "llm_answered".into(),
        path: Some("llm".into()),
        difficulty: None,
        reference_type: None,
        query_type: None,
        value: if n == 0 { 0.0 } else { llm as f64 / n as f64 },
        n,
    }
}

/// The outcome of one expression given the answered node and its box.
pub fn outcome(
    frame: &crate::graph::SceneFrame,
    gt: &GroundTruth,
    e: &super::synth::relations::Expression,
    answer: Option<(u32, GraphBox)>,
    path: GroundPath,
) -> GroundingOutcome {
    let target = gt.object(e.target).map(|o| o.obb);
    let iou = match (answer, target) {
        (Some((_, b)), Some(t)) => box_iou(&world_obb(frame, &b), &t),
        _ => 0.0,
    };
    GroundingOutcome {
        expression: e.id,
        utterance: e.utterance.clone(),
        reference_type: rt_name(e),
        hard: e.hard,
        target: e.target,
        predicted: answer.map(|a| a.0),
        iou,
        path,
    }
}

/// A@k rows by path, difficulty and reference type, and one overall row per difficulty and
/// path. `path` names the rows (the path that was asked for; individual answers may have
/// fallen back).
pub fn grounding_rows(outcomes: &[GroundingOutcome], path: &str) -> Vec<QueryRow> {
    let mut groups: BTreeMap<(String, Option<String>), Vec<f64>> = BTreeMap::new();
    for o in outcomes {
        let d = if o.hard { "hard" } else { "easy" }.to_string();
        groups
            .entry((d.clone(), Some(o.reference_type.clone())))
            .or_default()
            .push(o.iou);
        groups.entry((d, None)).or_default().push(o.iou);
    }
    let mut rows = Vec::new();
    for ((difficulty, rt), ious) in groups {
        for k in KS {
            let hits = ious.iter().filter(|&&x| x >= k).count();
            rows.push(QueryRow {
                metric: format!("A@{k}"),
                path: Some(path.into()),
                difficulty: Some(difficulty.clone()),
                reference_type: rt.clone(),
                query_type: None,
                value: hits as f64 / ious.len() as f64,
                n: ious.len(),
            });
        }
    }
    rows
}

/// Synonyms the segmentation evaluation asks for each generator category.
pub fn synonym(category: &str) -> Option<&'static str> {
    Some(match category {
        "table" => "desk",
        "chair" => "seat",
        "shelf" => "bookcase",
        "cabinet" => "cupboard",
        "sofa" => "couch",
        "mug" => "coffee mug",
        "cup" => "tumbler",
        "book" => "novel",
        "bottle" => "flask",
        "bowl" => "dish",
        "lamp" => "light",
        "plant" => "houseplant",
        "box" => "carton",
        _ => return None,
    })
}

/// One segmentation query with its GT objects.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SegmentQuery {
    pub text: String,
    /// `category`, `synonym` or `attribute`.
    pub query_type: String,
    pub objects: Vec<u32>,
}

/// The segmentation queries of a room: every non-structure category by name and by synonym
/// (GT: all its objects), and "the \<colour\> \<category\>" / "the \<material\> \<category\>" for every
/// object whose colour or material is unique within its category of two or more (GT: that
/// object).
pub fn segmentation_queries(gt: &GroundTruth) -> Vec<SegmentQuery> {
    let mut out = Vec::new();
    let objs: Vec<&super::synth::gt::GtObject> = gt
        .objects
        .iter()
        .filter(|o| o.kind != ObjectKind::Structure)
        .collect();
    let mut cats: Vec<&str> = Vec::new();
    for o in &objs {
        if !cats.contains(&o.category.as_str()) {
            cats.push(&o.category);
        }
    }
    for c in &cats {
        let ids: Vec<u32> = objs
            .iter()
            .filter(|o| o.category == *c)
            .map(|o| o.id)
            .collect();
        out.push(SegmentQuery {
            text: c.to_string(),
            query_type: "category".into(),
            objects: ids.clone(),
        });
        if let Some(s) = synonym(c) {
            out.push(SegmentQuery {
                text: s.to_string(),
                query_type: "synonym".into(),
                objects: ids,
            });
        }
    }
    for c in &cats {
        let same: Vec<&&super::synth::gt::GtObject> =
            objs.iter().filter(|o| o.category == *c).collect();
        if same.len() < 2 {
            continue;
        }
        for o in &same {
            for (word, attr) in [(&o.colour, "colour"), (&o.material, "material")] {
                let unique = same
                    .iter()
                    .filter(|x| if attr == "colour" { &x.colour } else { &x.material } == word)
                    .count()
                    == 1;
                if unique && !word.is_empty() {
                    out.push(SegmentQuery {
                        text: format!("the {word} {c}"),
                        query_type: "attribute".into(),
                        objects: vec![o.id],
                    });
                }
            }
        }
    }
    out
}

/// Per-Gaussian data for segmentation IoU: each Gaussian's cluster (= node) id and GT object id.
pub struct GaussianTruth<'a> {
    pub cluster_ids: &'a [u32],
    pub gt_instances: &'a [u32],
}

/// IoU of a selection (node ids) with GT objects.
pub fn selection_iou(
    g: &SceneGraph,
    gt: &GroundTruth,
    selected: &[u32],
    objects: &[u32],
    gaussians: Option<&GaussianTruth<'_>>,
) -> f64 {
    match gaussians {
        Some(t) => {
            let (mut inter, mut union) = (0u64, 0u64);
            for (c, o) in t.cluster_ids.iter().zip(t.gt_instances) {
                let s = selected.contains(c);
                let gtruth = objects.contains(o);
                inter += (s && gtruth) as u64;
                union += (s || gtruth) as u64;
            }
            if union == 0 {
                0.0
            } else {
                inter as f64 / union as f64
            }
        }
        None => {
            // On the GT graph node ids are object ids: weigh each object by its samples.
            let w = |id: u32| {
                gt.object(id)
                    .map(|o| o.surface_points.len().max(1) as f64)
                    .or_else(|| g.node(id).map(|n| n.n_gaussians as f64))
                    .unwrap_or(0.0)
            };
            let mut inter = 0.0;
            let mut union = 0.0;
            let mut all: Vec<u32> = selected.iter().chain(objects).copied().collect();
            all.sort_unstable();
            all.dedup();
            for id in all {
                let (s, t) = (selected.contains(&id), objects.contains(&id));
                if s && t {
                    inter += w(id);
                }
                union += w(id);
            }
            if union == 0.0 { 0.0 } else { inter / union }
        }
    }
}

/// Segmentation outcome of one query.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SegmentOutcome {
    pub text: String,
    pub query_type: String,
    pub objects: Vec<u32>,
    pub selected: Vec<u32>,
    pub iou: f64,
}

/// Run every segmentation query of `gt` on `g`.
pub fn segment_queries(
    g: &SceneGraph,
    gt: &GroundTruth,
    emb: &dyn QueryEmbedder,
    cfg: &QueryConfig,
    gaussians: Option<&GaussianTruth<'_>>,
) -> Result<Vec<SegmentOutcome>, EvalError> {
    let q = QueryGraph::new(g);
    let opts = SegmentOptions::from_config(cfg);
    segmentation_queries(gt)
        .into_iter()
        .map(|sq| {
            let r = segment(&q, &sq.text, emb, &opts, cfg).map_err(|e| EvalError::Invalid {
                what: format!("segmentation query {:?}", sq.text),
                message: e.to_string(),
            })?;
            Ok(SegmentOutcome {
                iou: selection_iou(g, gt, &r.selected, &sq.objects, gaussians),
                text: sq.text,
                query_type: sq.query_type,
                objects: sq.objects,
                selected: r.selected,
            })
        })
        .collect()
}

/// mIoU rows per query type.
pub fn segmentation_rows(outcomes: &[SegmentOutcome]) -> Vec<QueryRow> {
    let mut by: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
    for o in outcomes {
        by.entry(o.query_type.as_str()).or_default().push(o.iou);
    }
    by.into_iter()
        .map(|(t, v)| QueryRow {
            metric: "segmentation_miou".into(),
            path: None,
            difficulty: None,
            reference_type: None,
            query_type: Some(t.into()),
            value: v.iter().sum::<f64>() / v.len() as f64,
            n: v.len(),
        })
        .collect()
}

/// A Gaussian cloud of `n` splats on the room's GT surfaces: each object gets a share of `n`
/// proportional to its surface samples, placed at its samples (cycling, with a deterministic
/// sub-centimetre jitter), 3 cm wide (the samples are about 6 cm apart), opaque, grey, with the object id as `cluster_id` — a
/// stand-in for a trained, clustered scene whose clusters are exactly the GT objects.
pub fn gt_cloud(gt: &GroundTruth, n: usize) -> crate::scene::GaussianCloud {
    let mut c = crate::scene::GaussianCloud {
        sh_degree: 0,
        ..Default::default()
    };
    let total: usize = gt.objects.iter().map(|o| o.surface_points.len()).sum();
    if total == 0 || n == 0 {
        return c;
    }
    let mut k = 0u64;
    for o in &gt.objects {
        if o.surface_points.is_empty() {
            continue;
        }
        let share = ((n as f64) * o.surface_points.len() as f64 / total as f64).round() as usize;
        for j in 0..share.max(1) {
            let p = o.surface_points[j % o.surface_points.len()];
            k += 1;
            // SplitMix-style hash of the splat index: a reproducible jitter of ±4 mm.
            let mut h = k.wrapping_mul(0x9E37_79B9_7F4A_7C15);
            h ^= h >> 31;
            let jitter = |s: u32| ((h >> s) & 0xFF) as f32 / 255.0 * 0.008 - 0.004;
            c.positions
                .push([p[0] + jitter(0), p[1] + jitter(8), p[2] + jitter(16)]);
            c.normals.push([0.0; 3]);
            c.sh_dc.push([0.0; 3]);
            c.opacity_logits.push(4.0);
            c.log_scales.push([(0.03f32).ln(); 3]);
            c.rotations.push([1.0, 0.0, 0.0, 0.0]);
            c.cluster_ids.push(o.id);
        }
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perceive::PerceiveError;

    /// Bag-of-words hashing into 64 buckets: texts sharing words are similar.
    struct Words;

    impl TextEmbedder for Words {
        fn dim(&self) -> usize {
            64
        }
        fn embed(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>, PerceiveError> {
            Ok(texts
                .iter()
                .map(|t| {
                    let mut v = vec![0f32; 64];
                    for w in t.to_lowercase().split(|c: char| !c.is_alphanumeric()) {
                        if !w.is_empty() {
                            let h = w.bytes().fold(7u64, |h, b| h.wrapping_mul(31) ^ b as u64);
                            v[(h % 64) as usize] += 1.0;
                        }
                    }
                    v
                })
                .collect())
        }
    }

    #[test]
    fn expression_subset_is_fixed_and_keeps_the_hard_share() {
        let gt = gt_without_render("room", 1).unwrap();
        let n = gt.expressions.len();
        let n_hard = gt.expressions.iter().filter(|e| e.hard).count();
        assert!(n_hard > 0 && n_hard < n, "{n_hard} of {n}");
        assert_eq!(expression_subset(&gt, None), (0..n).collect::<Vec<_>>());
        assert_eq!(expression_subset(&gt, Some(n + 5)).len(), n);
        for limit in [1, 2, 7, 20, n - 1] {
            let s = expression_subset(&gt, Some(limit));
            assert_eq!(s.len(), limit);
            assert!(s.windows(2).all(|w| w[0] < w[1]), "sorted, distinct: {s:?}");
            assert_eq!(s, expression_subset(&gt, Some(limit)), "deterministic");
            let hard = s.iter().filter(|&&i| gt.expressions[i].hard).count();
            if limit >= 2 {
                assert!(hard >= 1 && hard < limit, "both strata at {limit}: {hard}");
            }
            let want = limit as f64 * n_hard as f64 / n as f64;
            assert!(
                (hard as f64 - want).abs() <= 1.0,
                "{hard} hard of {limit}, want ~{want}"
            );
        }
        // Spread over the room's expressions, not its first ones.
        let s = expression_subset(&gt, Some(10));
        assert!(*s.last().unwrap() > n / 2, "{s:?}");
    }

    /// A chat model that always fails.
    struct Down;

    impl crate::query::llm::ChatModel for Down {
        fn complete<'a>(
            &'a self,
            _messages: &'a [serde_json::Value],
            _schema: &'a serde_json::Value,
        ) -> futures::future::BoxFuture<'a, Result<String, PerceiveError>> {
            Box::pin(async {
                Err(PerceiveError::Endpoint {
                    endpoint: "down".into(),
                    message: "refused".into(),
                    transient: true,
                })
            })
        }
    }

    #[tokio::test]
    async fn llm_run_over_a_subset_counts_calls_and_falls_back_to_the_spatial_answers() {
        let gt = gt_without_render("room", 1).unwrap();
        let g = gt_graph(&gt, &Words).unwrap();
        let cfg = QueryConfig::default();
        let subset = expression_subset(&gt, Some(9));
        let run = ground_expressions_llm(
            &g,
            &gt,
            &subset,
            None,
            &cfg,
            &Down,
            &crate::query::LlmConfig::default(),
        )
        .await
        .unwrap();
        assert_eq!(run.outcomes.len(), 9);
        assert_eq!(run.calls, 9, "one failed stage-1 request per expression");
        assert_eq!(llm_answer_rate(&run.outcomes).value, 0.0);
        let spatial = ground_expressions_spatial(&g, &gt, None, &cfg).unwrap();
        for (o, &i) in run.outcomes.iter().zip(&subset) {
            assert_eq!(o.expression, gt.expressions[i].id);
            assert_eq!(o.path, GroundPath::Spatial);
            let s = &spatial[i];
            assert_eq!(
                (o.predicted, o.iou),
                (s.predicted, s.iou),
                "{}",
                o.utterance
            );
        }
    }

    #[test]
    fn gt_graph_spatial_reasoner_grounds_the_generated_expressions() {
        let gt = gt_without_render("room", 1).unwrap();
        assert!(gt.expressions.len() >= 20, "{}", gt.expressions.len());
        let g = gt_graph(&gt, &Words).unwrap();
        assert_eq!(g.validate(), Ok(()));
        let out = ground_expressions_spatial(&g, &gt, None, &QueryConfig::default()).unwrap();
        let rows = grounding_rows(&out, "spatial");
        let overall = |d: &str| {
            rows.iter()
                .find(|r| {
                    r.metric == "A@0.25"
                        && r.difficulty.as_deref() == Some(d)
                        && r.reference_type.is_none()
                })
                .map(|r| r.value)
        };
        let misses: Vec<&GroundingOutcome> = out.iter().filter(|o| o.iou < 0.25).collect();
        for (d, v) in [("easy", overall("easy")), ("hard", overall("hard"))] {
            if let Some(v) = v {
                assert!(v >= 0.9, "{d}: A@0.25 = {v}; misses {misses:#?}");
            }
        }
    }

    #[test]
    fn segmentation_queries_cover_categories_synonyms_and_attributes() {
        let gt = gt_without_render("room", 1).unwrap();
        let qs = segmentation_queries(&gt);
        let chairs = qs
            .iter()
            .find(|q| q.text == "chair" && q.query_type == "category")
            .unwrap();
        assert_eq!(chairs.objects.len(), 4);
        assert!(
            qs.iter()
                .any(|q| q.text == "seat" && q.objects == chairs.objects)
        );
        for q in qs.iter().filter(|q| q.query_type == "attribute") {
            assert_eq!(q.objects.len(), 1, "{}", q.text);
        }
        assert!(qs.iter().any(|q| q.query_type == "attribute"));
    }

    #[test]
    fn selection_iou_weighs_objects_or_counts_gaussians() {
        let gt = gt_without_render("tiny", 2).unwrap();
        let g = gt_graph(&gt, &Words).unwrap();
        let id = gt
            .objects
            .iter()
            .find(|o| o.kind != ObjectKind::Structure)
            .unwrap()
            .id;
        assert_eq!(selection_iou(&g, &gt, &[id], &[id], None), 1.0);
        assert_eq!(selection_iou(&g, &gt, &[], &[id], None), 0.0);
        let t = GaussianTruth {
            cluster_ids: &[1, 1, 2, 2],
            gt_instances: &[5, 5, 5, 6],
        };
        // Selected cluster 1 = Gaussians 0, 1; GT object 5 = Gaussians 0, 1, 2.
        assert!((selection_iou(&g, &gt, &[1], &[5], Some(&t)) - 2.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn grounding_rows_have_overall_rows_per_difficulty() {
        let o = |rt: &str, hard, iou| GroundingOutcome {
            expression: 0,
            utterance: String::new(),
            reference_type: rt.into(),
            hard,
            target: 1,
            predicted: Some(1),
            iou,
            path: GroundPath::Spatial,
        };
        let rows = grounding_rows(
            &[
                o("superlative", false, 0.9),
                o("superlative", false, 0.2),
                o("between", true, 0.05),
            ],
            "spatial",
        );
        let find = |m: &str, d: &str, rt: Option<&str>| {
            rows.iter()
                .find(|r| {
                    r.metric == m
                        && r.difficulty.as_deref() == Some(d)
                        && r.reference_type.as_deref() == rt
                })
                .unwrap()
                .value
        };
        assert_eq!(find("A@0.25", "easy", Some("superlative")), 0.5);
        assert_eq!(find("A@0.1", "easy", None), 1.0);
        assert_eq!(find("A@0.1", "hard", None), 0.0);
        let json = serde_json::to_value(&rows[0]).unwrap();
        assert!(json.get("query_type").is_none(), "{json}");
    }
}
