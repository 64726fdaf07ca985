//! `gaussiangraph eval clusters`: the clustering ablation (the paper's Table 4) on a synthetic
//! scene, through [`crate::eval::ablation::run`]; prints one JSON row per method and a markdown
//! table.

use std::path::PathBuf;

use super::CliResult;
use crate::eval::ablation::{AblationOptions, FeatureRecipe, RgbInit};

/// `gaussiangraph eval clusters --gt DIR`
#[derive(Debug, clap::Args)]
pub struct EvalClustersArgs {
    /// A folder written by `gaussiangraph synth` (images, poses, masks, gt.json, gt_points.ply).
    #[arg(long)]
    pub gt: PathBuf,
    /// Reuse Gaussians with instance features (and `<stem>.grad_norm.npy` beside them) instead
    /// of training.
    #[arg(long)]
    pub gaussians: Option<PathBuf>,
    /// Start the feature phase from these Gaussians' geometry and colour (an Inria .ply, e.g.
    /// a `features.ply` written by an earlier run with RGB iterations); their features, if
    /// any, are dropped and drawn afresh.
    #[arg(long, conflicts_with = "gaussians")]
    pub init: Option<PathBuf>,
    /// Where to write the trained Gaussians (`features.ply` + `features.grad_norm.npy`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// RGB iterations before the feature phase (300). From the surface splats (`--rgb-init
    /// splats`, below) without densification they close the splats' gaps (held-out PSNR
    /// 13 → 25 dB on `room`) while keeping one Gaussian per surface point; 0 trains the
    /// features on the splats as they are.
    #[arg(long, default_value_t = FeatureRecipe::default().rgb_iterations)]
    pub rgb_iterations: u32,
    /// What the RGB phase starts from: `splats` (the surface splats below) or `points` (3DGS's
    /// initialisation of the sparse points, with densification).
    #[arg(long, default_value = "splats")]
    pub rgb_init: RgbInit,
    /// Last densification iteration of the RGB phase (default: none from `splats`, the whole
    /// phase from `points`).
    #[arg(long)]
    pub densify_until: Option<u32>,
    /// Each surface splat's scale as a multiple of the RMS distance to
    /// its 3 nearest points.
    #[arg(long, default_value_t = FeatureRecipe::default().splat_scale)]
    pub splat_scale: f32,
    /// Each surface splat's opacity.
    #[arg(long, default_value_t = FeatureRecipe::default().splat_opacity)]
    pub splat_opacity: f32,
    /// Each surface splat's extent along the surface normal (PCA over
    /// 8 neighbours) as a fraction of its extent in the surface (1 = a ball, < 1 a disc).
    #[arg(long, default_value_t = FeatureRecipe::default().splat_flatness)]
    pub splat_flatness: f32,
    /// Instance-feature iterations (geometry frozen); the Control statistic is collected over
    /// their second half.
    #[arg(long, default_value_t = FeatureRecipe::default().feature_iterations)]
    pub feature_iterations: u32,
    /// Instance-feature channels (the paper's 6; at most 16).
    #[arg(long, default_value_t = FeatureRecipe::default().feature_dim)]
    pub feature_dim: usize,
    /// Image scale 1/N for training.
    #[arg(long, default_value_t = FeatureRecipe::default().downscale)]
    pub downscale: u32,
    /// Adam learning rate of the instance features. The public code's 0.001 moves a feature
    /// at most ~0.001 per iteration, which its 40k feature iterations can afford; a run of a
    /// few hundred iterations needs a larger step.
    #[arg(long, default_value_t = FeatureRecipe::default().feature_lr)]
    pub feature_lr: f32,
    /// A partial `InstanceConfig` (JSON) laid over the feature phase's: loss weights
    /// (`{"loss": {"smooth_weight": 1.0}}`), `feature_init`, mask level.
    #[arg(long)]
    pub instance: Option<String>,
    /// Oracle noise as JSON (an `OracleNoise`; default: exact masks).
    #[arg(long)]
    pub noise: Option<String>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// A Gaussian farther than this (metres) from every GT surface point is not scored.
    #[arg(long, default_value_t = 0.1)]
    pub label_radius: f32,
    /// A partial `ClusterConfig` (JSON) laid over every row's config (the public-code rows'
    /// included), e.g. `{"merge": {"enabled": true}}`.
    #[arg(long)]
    pub cluster_config: Option<String>,
    /// Adapter index for training.
    #[arg(long)]
    pub adapter: Option<usize>,
}

/// A JSON flag's value, or a message naming the flag.
fn json_flag<T: serde::de::DeserializeOwned>(
    flag: &str,
    v: &Option<String>,
) -> Result<Option<T>, String> {
    v.as_deref()
        .map(serde_json::from_str)
        .transpose()
        .map_err(|e| format!("--{flag}: {e}"))
}

impl EvalClustersArgs {
    /// The library's options; bad values are refused here, naming the flag, before anything
    /// is loaded or trained.
    fn options(&self) -> Result<AblationOptions, String> {
        let recipe = FeatureRecipe {
            rgb_iterations: self.rgb_iterations,
            rgb_init: self.rgb_init,
            densify_until: self.densify_until,
            splat_scale: self.splat_scale,
            splat_opacity: self.splat_opacity,
            splat_flatness: self.splat_flatness,
            feature_iterations: self.feature_iterations,
            feature_dim: self.feature_dim,
            downscale: self.downscale,
            feature_lr: self.feature_lr,
            instance: json_flag("instance", &self.instance)?,
            seed: self.seed,
        };
        recipe
            .validate()
            .map_err(|(field, msg)| format!("--{} {msg}", field.replace('_', "-")))?;
        let opts = AblationOptions {
            gt: self.gt.clone(),
            gaussians: self.gaussians.clone(),
            init: self.init.clone(),
            out: self.out.clone(),
            recipe,
            noise: json_flag("noise", &self.noise)?,
            label_radius: self.label_radius,
            cluster_config: json_flag("cluster-config", &self.cluster_config)?,
            adapter: self.adapter,
        };
        // A bad partial config is refused now rather than after the training.
        crate::eval::ablation::methods(opts.recipe.seed, opts.cluster_config.as_ref())
            .map_err(|e| format!("--cluster-config: {e}"))?;
        Ok(opts)
    }
}

/// Runs the ablation and prints each row as JSON as it is scored, then the markdown table.
pub fn eval_clusters(args: EvalClustersArgs) -> CliResult {
    let opts = args.options()?;
    let rows = crate::eval::ablation::run(&opts, &mut |row| {
        println!(
            "{}",
            serde_json::to_string(row).expect("ablation rows serialise")
        );
    })?;
    println!();
    println!(
        "| method | instance mIoU | Acc@0.5 | purity | clusters (GT {}) | seconds |",
        rows.first().map(|r| r.n_gt).unwrap_or(0)
    );
    println!("| --- | --- | --- | --- | --- | --- |");
    for r in &rows {
        println!(
            "| {} | {:.4} | {:.4} | {:.4} | {} | {:.2} |",
            r.method, r.miou, r.acc50, r.purity, r.n_clusters, r.seconds
        );
    }
    if let Some(r) = rows.first() {
        println!(
            "\n{} Gaussians, {} scored (within {} m of a GT surface point)",
            r.n_gaussians, r.n_scored, opts.label_radius
        );
    }
    Ok(())
}

/// `gaussiangraph eval --synthetic PRESET --seed N [--noise LEVEL] [--json] [--gt-clusters]`:
/// the whole chain on a generated room ([`crate::eval::pipeline`]).
#[derive(Debug, clap::Args)]
pub struct EvalSyntheticArgs {
    /// The synthetic preset to generate (`tiny`, `room`, `cluttered`).
    #[arg(long, value_name = "PRESET")]
    pub synthetic: Option<String>,
    /// The room's seed (layout, oracle noise and training).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Relation noise of the oracle: `none`, `low`, `medium` or `high` (flipped directions,
    /// wrong pairs, dropped and spurious relations; masks stay exact).
    #[arg(long, default_value = "none")]
    pub noise: String,
    /// One JSON object per figure on stdout instead of the tables.
    #[arg(long)]
    pub json: bool,
    /// Build the graph on ground-truth clusters (splats on the GT surface points) instead of
    /// training and clustering: separates query errors from clustering errors.
    #[arg(long)]
    pub gt_clusters: bool,
    /// Skip the feature training: cluster these Gaussians with instance features, trained
    /// earlier on the same room (`eval clusters --out DIR` writes `DIR/features.ply` and its
    /// `.grad_norm.npy`).
    #[arg(long, conflicts_with = "gt_clusters")]
    pub gaussians: Option<PathBuf>,
    /// RGB iterations of the feature training (trained chain).
    #[arg(long, default_value_t = FeatureRecipe::default().rgb_iterations)]
    pub rgb_iterations: u32,
    /// Instance-feature iterations of the feature training (trained chain).
    #[arg(long, default_value_t = FeatureRecipe::default().feature_iterations)]
    pub feature_iterations: u32,
    /// Image scale 1/N for the feature training.
    #[arg(long, default_value_t = FeatureRecipe::default().downscale)]
    pub downscale: u32,
    /// A partial `ClusterConfig` (JSON) over the chain's clustering (Control-Follow + FPFH,
    /// public-code settings, consensus: the ablation's best row).
    #[arg(long)]
    pub cluster_config: Option<String>,
    /// A partial `GraphConfig` (JSON) over the graph job's defaults, e.g.
    /// `{"direction": {"enabled": false}}`.
    #[arg(long)]
    pub graph_config: Option<String>,
    /// Keep the generated room in this folder (default: a temporary folder, removed).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// The model folder with MiniLM (`scripts/setup_models.sh`).
    #[arg(long, env = "GG_MODEL_DIR")]
    pub model_dir: Option<PathBuf>,
    /// Also ground every expression through the LLM path at this OpenAI-compatible base URL
    /// (e.g. `http://127.0.0.1:8080`).
    #[arg(long)]
    pub llm_url: Option<String>,
    /// The model name sent to the LLM endpoint.
    #[arg(long, default_value = "default")]
    pub llm_model: String,
    /// Ground only this many expressions through the LLM path: a fixed subset, easy and hard
    /// in proportion, evenly spread over the room's expressions; the spatial path's rows over
    /// the same subset are printed beside them (`spatial_subset`).
    #[arg(long, value_name = "N", requires = "llm_url")]
    pub llm_limit: Option<usize>,
    /// Seconds per LLM request. A local CPU server answers one request at a time and keeps
    /// working on one the client gave up on, so a short timeout only queues the retry behind it.
    #[arg(long, default_value_t = 120.0, value_name = "SECONDS")]
    pub llm_timeout: f64,
    /// Adapter index for training and the depth renders.
    #[arg(long)]
    pub adapter: Option<usize>,
}

impl EvalSyntheticArgs {
    fn options(&self, preset: &str) -> Result<crate::eval::pipeline::PipelineOptions, String> {
        use crate::eval::pipeline::{ClusterSource, PipelineOptions};
        let mut o = PipelineOptions::new(preset, self.seed);
        o.noise = self.noise.clone();
        o.clusters = match (&self.gaussians, self.gt_clusters) {
            (_, true) => ClusterSource::GroundTruth,
            (Some(p), false) => ClusterSource::Features(p.clone()),
            (None, false) => ClusterSource::Trained,
        };
        o.recipe.rgb_iterations = self.rgb_iterations;
        o.recipe.feature_iterations = self.feature_iterations;
        o.recipe.downscale = self.downscale;
        o.recipe.seed = self.seed;
        o.cluster_config = json_flag("cluster-config", &self.cluster_config)?;
        o.graph_config = json_flag("graph-config", &self.graph_config)?;
        o.out = self.out.clone();
        o.adapter = self.adapter;
        o.validate().map_err(|e| {
            let flag = e.split(':').next().unwrap_or("").replace('_', "-");
            match flag.as_str() {
                "noise level" => format!("--noise {e}"),
                _ => e,
            }
        })?;
        Ok(o)
    }
}

/// Runs the chain and prints the rows (`--json`) or the tables; progress goes to stderr.
pub fn eval_synthetic(args: EvalSyntheticArgs) -> CliResult {
    let preset = args
        .synthetic
        .clone()
        .ok_or("eval needs --synthetic PRESET or a subcommand (see --help)")?;
    let opts = args.options(&preset)?;
    let llm = match &args.llm_url {
        Some(url) => {
            let l = crate::query::LlmConfig {
                base_url: url.clone(),
                model: args.llm_model.clone(),
                timeout_s: args.llm_timeout,
                ..Default::default()
            };
            if args.llm_limit == Some(0) {
                return Err("--llm-limit: must be at least 1".into());
            }
            l.validate().map_err(|e| {
                let flag = if e.starts_with("llm.timeout_s") {
                    "--llm-timeout"
                } else {
                    "--llm-url"
                };
                format!("{flag}: {e}")
            })?;
            Some(l)
        }
        None => None,
    };
    let dir = args.model_dir.clone().ok_or(
        "--model-dir (or GG_MODEL_DIR) must name the folder with MiniLM (scripts/setup_models.sh)",
    )?;
    let text: std::sync::Arc<dyn crate::perceive::TextEmbedder> =
        std::sync::Arc::new(crate::perceive::text::TextEncoder::from_model_dir(&dir)?);
    let ev = crate::eval::pipeline::run(&opts, text.clone(), &mut |line| eprintln!("{line}"))?;
    let mut extra = Vec::new();
    if let Some(l) = &llm {
        let chat = crate::perceive::vlm::ChatClient::new(&l.chat_settings())?;
        let t = std::time::Instant::now();
        extra = super::runtime()?.block_on(crate::eval::pipeline::llm_rows(
            &ev,
            text.clone(),
            &opts.query,
            &chat,
            l,
            args.llm_limit,
        ))?;
        eprintln!(
            "llm: {} expressions in {:.1} s",
            crate::eval::queries::expression_subset(&ev.gt, args.llm_limit).len(),
            t.elapsed().as_secs_f64()
        );
    }
    if args.json {
        for r in ev.rows().iter().chain(&extra) {
            println!("{r}");
        }
    } else {
        print!("{}", crate::eval::pipeline::summary(&ev, &extra));
    }
    Ok(())
}
