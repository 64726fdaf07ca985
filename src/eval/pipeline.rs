//! The whole chain on a synthetic room, scored at every step (`gaussiangraph eval --synthetic`):
//! generate the room → oracle perception (masks, MiniLM features, relation triples with the
//! chosen relation noise) → instance features trained on the oracle's masks → clusters
//! ([`chain_clustering`]: the ablation's best configuration) → scene graph (the `graph` job's build) →
//! queries (spatial grounding of the generator's Sr3D-style expressions, segmentation of
//! category / synonym / attribute queries; the LLM path on request).
//!
//! With [`ClusterSource::GroundTruth`] training and clustering are skipped: opaque splats on the
//! GT surface points carry the GT object id as their cluster, which separates query and graph
//! errors from clustering errors.
//!
//! Scoring:
//! - relations: [`crate::eval::graph`] (each node stands for its majority GT object), after
//!   every stage of [`crate::graph::build::STAGES`];
//! - grounding: the predicted node's box against the target's GT box ([`crate::eval::queries`]);
//! - segmentation: IoU over Gaussians, each Gaussian labelled with the nearest GT surface
//!   point's object within `label_radius` (unlabelled ones count as background);
//! - clustering (trained chain only): instance mIoU as in the ablation.
//!
//! Invariants: the query and graph code never see the ground truth; every row is computed from
//! the chain's outputs; the same options and seed give the same rows on the ground-truth path
//! (training on lavapipe is not bit-reproducible).

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use serde_json::{Value, json};

use super::ablation::{FeatureRecipe, UNLABELLED, label_gaussians};
use super::graph::{RelationScore, node_objects, relation_rows, score_stages};
use super::oracle::{Oracle, OracleNoise};
use super::queries::{
    GaussianTruth, GroundingOutcome, QueryRow, expression_subset, ground_expressions_llm,
    ground_expressions_spatial, grounding_rows, llm_answer_rate, segment_queries,
    segmentation_rows,
};
use super::synth::gt::GroundTruth;
use crate::cluster::ClusterConfig;
use crate::graph::GraphConfig;
use crate::graph::build::{GraphInput, Names};
use crate::perceive::TextEmbedder;
use crate::perceive::masks::PerceptionMasks;
use crate::query::QueryConfig;
use crate::query::encoder::{ModelEmbedder, QueryEmbedder};
use crate::scene::GaussianCloud;

type BoxError = Box<dyn std::error::Error + Send + Sync>;

/// Where the clusters the graph is built on come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ClusterSource {
    /// Train instance features on the oracle's masks and cluster them.
    Trained,
    /// Cluster Gaussians with instance features trained earlier on the same room (a
    /// `features.ply` written by `eval clusters --out`, with its `.grad_norm.npy` beside it).
    Features(PathBuf),
    /// Splats on the GT surface points, clustered by GT object (`--gt-clusters`).
    GroundTruth,
}

impl ClusterSource {
    pub fn name(&self) -> &'static str {
        match self {
            ClusterSource::Trained => "trained",
            ClusterSource::Features(_) => "features",
            ClusterSource::GroundTruth => "gt",
        }
    }
}

/// Everything one evaluation run reads.
#[derive(Debug, Clone)]
pub struct PipelineOptions {
    /// A synthetic preset (`tiny`, `room`, `cluttered`, …).
    pub preset: String,
    pub seed: u64,
    /// A relation-noise level of [`OracleNoise::relation_preset`] (`none`, `low`, `medium`,
    /// `high`).
    pub noise: String,
    pub clusters: ClusterSource,
    /// The feature training of the trained chain (the ablation's recipe; its seed is used for
    /// training).
    pub recipe: FeatureRecipe,
    /// A partial `ClusterConfig` laid over [`chain_clustering`].
    pub cluster_config: Option<Value>,
    /// A partial `GraphConfig` laid over the `graph` job's defaults.
    pub graph_config: Option<Value>,
    pub query: QueryConfig,
    /// Where to write the synthetic room (a temporary folder, removed afterwards, when `None`).
    pub out: Option<PathBuf>,
    /// Radius (metres) within which a Gaussian takes the nearest GT surface point's object.
    pub label_radius: f32,
    /// On the ground-truth path, each splat's scale as a multiple of the GT surface points'
    /// 3-NN RMS distance.
    pub gt_splat_scale: f32,
    /// Adapter index for training and the depth renders.
    pub adapter: Option<usize>,
}

impl PipelineOptions {
    /// The defaults for `preset` and `seed`: no relation noise, the trained chain.
    pub fn new(preset: &str, seed: u64) -> Self {
        PipelineOptions {
            preset: preset.to_string(),
            seed,
            noise: "none".into(),
            clusters: ClusterSource::Trained,
            recipe: FeatureRecipe::default(),
            cluster_config: None,
            graph_config: None,
            query: QueryConfig::default(),
            out: None,
            label_radius: 0.1,
            gt_splat_scale: 1.0,
            adapter: None,
        }
    }

    /// Refuses options no run can use, naming the option, before anything is generated.
    pub fn validate(&self) -> Result<(OracleNoise, ClusterConfig, GraphConfig), String> {
        super::synth::layout::Preset::by_name(&self.preset).map_err(|e| e.to_string())?;
        let noise = OracleNoise::relation_preset(&self.noise).map_err(|e| e.to_string())?;
        self.recipe
            .validate()
            .map_err(|(field, msg)| format!("{field}: {msg}"))?;
        let base = chain_clustering(self.recipe.seed);
        let cluster = match &self.cluster_config {
            Some(v) => crate::cluster::cloud::merge_config(&base, v)
                .map_err(|e| format!("cluster config: {e}"))?,
            None => base,
        };
        let graph = match &self.graph_config {
            Some(v) => GraphConfig::default()
                .overlay(v)
                .map_err(|e| format!("graph config: {e}"))?,
            None => GraphConfig::default(),
        };
        if !(self.label_radius > 0.0 && self.label_radius.is_finite()) {
            return Err(format!("label_radius: {} must be > 0", self.label_radius));
        }
        if !(self.gt_splat_scale > 0.0 && self.gt_splat_scale.is_finite()) {
            return Err(format!(
                "gt_splat_scale: {} must be > 0",
                self.gt_splat_scale
            ));
        }
        Ok((noise, cluster, graph))
    }
}

/// The clustering of the trained chain: Control-Follow + FPFH with the public code's settings
/// and the consensus stage, the best row of the clustering ablation on `room` (instance mIoU
/// 0.87, docs/results.md); the `cluster` job's compiled-in defaults score far lower there.
pub fn chain_clustering(seed: u64) -> ClusterConfig {
    ClusterConfig {
        seed,
        consensus: crate::cluster::consensus::ConsensusConfig::default(),
        ..ClusterConfig::public_code()
    }
}

/// What one run produced: the scored rows and what the rows were computed from.
pub struct Evaluation {
    pub gt: GroundTruth,
    pub graph: crate::graph::SceneGraph,
    /// Cluster id per Gaussian.
    pub labels: Vec<u32>,
    /// GT object per Gaussian ([`UNLABELLED`] beyond the radius).
    pub gt_instances: Vec<u32>,
    pub relations: Vec<RelationScore>,
    pub grounding: Vec<GroundingOutcome>,
    pub segmentation: Vec<super::queries::SegmentOutcome>,
    /// Instance quality of the clusters (trained chain only).
    pub clustering: Option<super::ablation::AblationRow>,
    /// Seconds per step, in order.
    pub seconds: Vec<(&'static str, f64)>,
    pub noise: String,
    pub clusters: ClusterSource,
    pub n_gaussians: usize,
}

impl Evaluation {
    /// One JSON object per figure: relation precision / recall per stage, grounding A@k by
    /// difficulty × reference type (and overall) for the spatial path, segmentation mIoU per
    /// query type, and the clusters' instance mIoU on the trained chain.
    pub fn rows(&self) -> Vec<Value> {
        let mut out = relation_rows(&self.relations, &self.noise);
        let mut push = |rows: Vec<QueryRow>| {
            out.extend(
                rows.into_iter()
                    .map(|r| serde_json::to_value(r).expect("rows serialise")),
            )
        };
        push(grounding_rows(&self.grounding, "spatial"));
        push(segmentation_rows(&self.segmentation));
        if let Some(c) = &self.clustering {
            out.push(json!({
                "metric": "instance_miou",
                "value": c.miou,
                "clusters": c.n_clusters,
                "gt_objects": c.n_gt,
            }));
        }
        out
    }
}

/// The synthetic room's folder: the caller's, or a temporary one kept alive by the guard.
fn room_dir(out: &Option<PathBuf>) -> Result<(PathBuf, Option<tempfile::TempDir>), BoxError> {
    match out {
        Some(p) => {
            std::fs::create_dir_all(p).map_err(|e| super::EvalError::io(p, e))?;
            Ok((p.clone(), None))
        }
        None => {
            let t = tempfile::Builder::new().prefix("gg-eval-").tempdir()?;
            Ok((t.path().to_path_buf(), Some(t)))
        }
    }
}

/// Opaque splats on the GT surface points with the GT object id as their cluster id.
pub fn gt_clustered_cloud(gt_points: &[[f32; 3]], instances: &[u32], scale: f32) -> GaussianCloud {
    let points: Vec<crate::scene::Point3> = gt_points
        .iter()
        .map(|p| crate::scene::Point3 {
            xyz: p.map(|v| v as f64),
            rgb: [128, 128, 128],
        })
        .collect();
    let mut cloud = super::ablation::surface_splats(&points, scale, 0.95, 1.0);
    cloud.cluster_ids = instances.to_vec();
    cloud
}

/// Runs the chain (module doc). `text` is the MiniLM encoder: the oracle's mask features, the
/// graph's eq. 6 check and the queries all use it. `log` sees one line per step.
pub fn run(
    opts: &PipelineOptions,
    text: Arc<dyn TextEmbedder>,
    log: &mut dyn FnMut(&str),
) -> Result<Evaluation, BoxError> {
    let (noise, cluster_cfg, graph_cfg) = opts.validate()?;
    let mut seconds = Vec::new();
    let (dir, _guard) = room_dir(&opts.out)?;

    let t = Instant::now();
    let synth = super::synth::synthesize(&super::synth::SynthOptions::new(
        &opts.preset,
        opts.seed,
        &dir,
    )?)?;
    seconds.push(("synth", t.elapsed().as_secs_f64()));
    log(&format!(
        "synth: {} {} seed {}: {} objects, {} views, {} expressions in {:.1} s",
        opts.preset,
        dir.display(),
        opts.seed,
        synth.gt.objects.len(),
        synth.views.len(),
        synth.gt.expressions.len(),
        t.elapsed().as_secs_f64()
    ));
    let ds = crate::scene::load_dataset(&dir, &crate::scene::LoadOptions::default())?;
    let t = Instant::now();
    let oracle = Oracle::from_dir(&dir, text.as_ref(), noise, opts.seed)?;
    let gt = oracle.ground_truth().clone();
    let gt_pts = super::labels::load_label_ply(&dir.join("gt_points.ply"))?;
    let gt_inst = gt_pts
        .instances
        .clone()
        .ok_or("gt_points.ply has no instance property")?;
    seconds.push(("oracle", t.elapsed().as_secs_f64()));

    let gpu = crate::splat::GpuContext::new(opts.adapter)?;
    let (cloud, labels, gt_instances, clustering) = match opts.clusters {
        ClusterSource::GroundTruth => {
            let cloud = gt_clustered_cloud(&gt_pts.positions, &gt_inst, opts.gt_splat_scale);
            let labels = cloud.cluster_ids.clone();
            (cloud, labels, gt_inst.clone(), None)
        }
        ClusterSource::Trained | ClusterSource::Features(_) => {
            let masks = PerceptionMasks::new(&oracle, &ds);
            let (cloud, grad) = match &opts.clusters {
                ClusterSource::Features(path) => {
                    let cloud = crate::scene::read_ply_file(path)?;
                    let grad = crate::cluster::cloud::read_grad_norm(
                        &crate::scene::folder::grad_norm_path(path),
                        cloud.len(),
                    )?;
                    if cloud.feature_dim == 0 {
                        return Err(format!(
                            "{}: the Gaussians have no instance features (feat_*)",
                            path.display()
                        )
                        .into());
                    }
                    (cloud, grad)
                }
                _ => {
                    let t = Instant::now();
                    let out = super::ablation::train_features(
                        &opts.recipe,
                        &gpu,
                        &ds,
                        &masks,
                        None,
                        None,
                    )?;
                    seconds.push(("train", t.elapsed().as_secs_f64()));
                    out
                }
            };
            let t = Instant::now();
            let mut c =
                crate::cluster::cloud::cluster_cloud(&cloud, grad.as_deref(), &cluster_cfg)?;
            if cluster_cfg.consensus.enabled {
                let views = crate::cluster::cloud::consensus_views(
                    &gpu,
                    &cloud,
                    &ds,
                    &masks,
                    &cluster_cfg.consensus,
                )?;
                c = crate::cluster::cloud::consensus_cloud(
                    &cloud,
                    grad.as_deref(),
                    c,
                    &views,
                    &cluster_cfg,
                )?;
            }
            let secs = t.elapsed().as_secs_f64();
            seconds.push(("cluster", secs));
            let gti = label_gaussians(
                &cloud.positions,
                &gt_pts.positions,
                &gt_inst,
                opts.label_radius,
            );
            let row = super::ablation::score("chain", &gti, &c.labels, secs)?;
            log(&format!(
                "cluster: {} Gaussians into {} clusters, instance mIoU {:.3} ({} GT objects) in {secs:.1} s",
                cloud.len(),
                c.clusters.len(),
                row.miou,
                row.n_gt
            ));
            (cloud, c.labels, gti, Some(row))
        }
    };

    // The graph job's build: perception per view, depth renders, association, corrections.
    let t = Instant::now();
    let mut cams = Vec::new();
    let mut perceptions = Vec::new();
    let mut all_cams = Vec::new();
    for (i, v) in ds.views.iter().enumerate() {
        let cam = crate::graph::associate::association_camera(v, &graph_cfg.association);
        all_cams.push(cam);
        perceptions.push(oracle.perceive_image(&v.name)?);
        cams.push((i as u32, v.name.clone(), cam));
    }
    let views = crate::graph::render::graph_views(
        &gpu,
        &cloud,
        cams,
        perceptions,
        graph_cfg.association.surface_transmittance,
    )?;
    let scene_id = format!("{}-{}", opts.preset, opts.seed);
    let input = GraphInput {
        scene_id: &scene_id,
        positions: &cloud.positions,
        labels: &labels,
        views: &views,
        cameras: &all_cams,
        feature_space: crate::graph::FeatureSpace {
            encoder: "minilm".into(),
            dim: text.dim(),
            perception_source: "oracle".into(),
        },
    };
    let built = crate::graph::build_graph(&input, &graph_cfg, Names::Encoder(text.as_ref()))?;
    seconds.push(("graph", t.elapsed().as_secs_f64()));
    let node_ids: Vec<u32> = built.graph.nodes.iter().map(|n| n.id).collect();
    let node_gt = node_objects(&labels, &gt_instances, &node_ids, UNLABELLED);
    let relations = score_stages(&built.stages, &node_gt, &gt.relations);
    log(&format!(
        "graph: {} nodes, {} edges ({} kept) in {:.1} s",
        built.graph.nodes.len(),
        built.graph.edges.len(),
        built.graph.edges.iter().filter(|e| e.kept).count(),
        t.elapsed().as_secs_f64()
    ));

    let t = Instant::now();
    let emb = ModelEmbedder::new("minilm", text.clone());
    let grounding = ground_expressions_spatial(&built.graph, &gt, Some(&emb), &opts.query)?;
    let truth = GaussianTruth {
        cluster_ids: &labels,
        gt_instances: &gt_instances,
    };
    let segmentation = segment_queries(&built.graph, &gt, &emb, &opts.query, Some(&truth))?;
    seconds.push(("queries", t.elapsed().as_secs_f64()));
    log(&format!(
        "queries: {} expressions, {} segmentation queries in {:.2} s",
        grounding.len(),
        segmentation.len(),
        t.elapsed().as_secs_f64()
    ));
    Ok(Evaluation {
        n_gaussians: cloud.len(),
        gt,
        graph: built.graph,
        labels,
        gt_instances,
        relations,
        grounding,
        segmentation,
        clustering,
        seconds,
        noise: opts.noise.clone(),
        clusters: opts.clusters.clone(),
    })
}

/// The LLM path on an evaluated room: the expressions of [`expression_subset`] (all of them
/// without `limit`) through [`crate::query::ground_llm`] (with its spatial fallback); rows are
/// named `path: "llm"`, plus the share the LLM itself answered (`llm_answered`) and the
/// seconds per chat request (`llm_seconds_per_call`, `n` = requests). With a limit that leaves
/// expressions out, the spatial path's rows over the same subset follow as
/// `path: "spatial_subset"`, for a side-by-side on equal footing.
pub async fn llm_rows(
    ev: &Evaluation,
    text: Arc<dyn TextEmbedder>,
    cfg: &QueryConfig,
    llm: &dyn crate::query::llm::ChatModel,
    lcfg: &crate::query::LlmConfig,
    limit: Option<usize>,
) -> Result<Vec<Value>, BoxError> {
    let emb: Arc<dyn QueryEmbedder> = Arc::new(ModelEmbedder::new("minilm", text));
    let subset = expression_subset(&ev.gt, limit);
    let run = ground_expressions_llm(&ev.graph, &ev.gt, &subset, Some(emb), cfg, llm, lcfg).await?;
    let mut rows = grounding_rows(&run.outcomes, "llm");
    rows.push(llm_answer_rate(&run.outcomes));
    rows.push(QueryRow {
        metric: "llm_seconds_per_call".into(),
        path: Some("llm".into()),
        difficulty: None,
        reference_type: None,
        query_type: None,
        value: if run.calls == 0 {
            0.0
        } else {
            run.seconds / f64::from(run.calls)
        },
        n: run.calls as usize,
    });
    if subset.len() < ev.grounding.len() {
        // `ev.grounding` holds one outcome per expression, in the expressions' order.
        let spatial: Vec<GroundingOutcome> =
            subset.iter().map(|&i| ev.grounding[i].clone()).collect();
        rows.extend(grounding_rows(&spatial, "spatial_subset"));
    }
    Ok(rows
        .into_iter()
        .map(|r| serde_json::to_value(r).expect("rows serialise"))
        .collect())
}

/// A markdown summary of the rows (for the terminal): relations per stage, grounding overall
/// and per reference type, segmentation per query type.
pub fn summary(ev: &Evaluation, extra: &[Value]) -> String {
    let mut s = String::new();
    let f = |v: &Value, k: &str| v.get(k).and_then(Value::as_str).unwrap_or("").to_string();
    s.push_str(&format!(
        "{} Gaussians, {} nodes, clusters: {}, relation noise: {}\n\n",
        ev.n_gaussians,
        ev.graph.nodes.len(),
        ev.clusters.name(),
        ev.noise
    ));
    s.push_str("| stage | precision | recall | kept | correct | GT |\n| --- | --- | --- | --- | --- | --- |\n");
    for r in &ev.relations {
        s.push_str(&format!(
            "| {} | {:.3} | {:.3} | {} | {} | {} |\n",
            r.stage, r.precision, r.recall, r.predicted, r.correct, r.gt
        ));
    }
    let rows: Vec<Value> = ev.rows().into_iter().chain(extra.iter().cloned()).collect();
    s.push_str("\n| path | difficulty | reference type | A@0.1 | A@0.25 | n |\n| --- | --- | --- | --- | --- | --- |\n");
    let mut seen = std::collections::BTreeSet::new();
    for r in rows.iter().filter(|r| f(r, "metric") == "A@0.1") {
        let key = (f(r, "path"), f(r, "difficulty"), f(r, "reference_type"));
        if !seen.insert(key.clone()) {
            continue;
        }
        let a25 = rows
            .iter()
            .find(|x| {
                f(x, "metric") == "A@0.25"
                    && (f(x, "path"), f(x, "difficulty"), f(x, "reference_type")) == key
            })
            .and_then(|x| x["value"].as_f64())
            .unwrap_or(f64::NAN);
        s.push_str(&format!(
            "| {} | {} | {} | {:.3} | {a25:.3} | {} |\n",
            key.0,
            key.1,
            if key.2.is_empty() { "**all**" } else { &key.2 },
            r["value"].as_f64().unwrap_or(f64::NAN),
            r["n"]
        ));
    }
    s.push_str("\n| query type | mIoU | n |\n| --- | --- | --- |\n");
    for r in rows
        .iter()
        .filter(|r| f(r, "metric") == "segmentation_miou")
    {
        s.push_str(&format!(
            "| {} | {:.3} | {} |\n",
            f(r, "query_type"),
            r["value"].as_f64().unwrap_or(f64::NAN),
            r["n"]
        ));
    }
    for r in rows.iter().filter(|r| f(r, "path") == "llm") {
        match f(r, "metric").as_str() {
            "llm_answered" => s.push_str(&format!(
                "\nLLM answered {:.3} of {} expressions (the rest fell back to the spatial path)\n",
                r["value"].as_f64().unwrap_or(f64::NAN),
                r["n"]
            )),
            "llm_seconds_per_call" => s.push_str(&format!(
                "LLM: {} chat requests, {:.2} s each\n",
                r["n"],
                r["value"].as_f64().unwrap_or(f64::NAN)
            )),
            _ => {}
        }
    }
    if let Some(c) = &ev.clustering {
        s.push_str(&format!(
            "\nclusters: instance mIoU {:.3}, {} clusters for {} GT objects\n",
            c.miou, c.n_clusters, c.n_gt
        ));
    }
    let t: Vec<String> = ev
        .seconds
        .iter()
        .map(|(k, v)| format!("{k} {v:.1} s"))
        .collect();
    s.push_str(&format!("\ntimings: {}\n", t.join(", ")));
    s
}
