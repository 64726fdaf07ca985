//! Gaussians → objects: the paper's Control-Follow clustering (Sec. III-B) and OpenGaussian's
//! two-level k-means codebook as the baseline, behind one entry point, [`cluster`].
//!
//! Control-Follow, stage by stage:
//! 1. [`control`]: stable points (mean instance-feature gradient norm below ε, or below a
//!    quantile of it), down-sampled to `m` control points by [`fpfh`] (edge-aware) or [`fps`];
//! 2. [`birch`]: a CF-tree over the control points in G = [w·I, XYZ]; its leaf subclusters,
//!    grouped by an optional global step, are the initial clusters (their number is found);
//! 3. [`follow`]: every Gaussian joins the nearest subcluster centre if close enough, or starts
//!    a new one; centres are running means; new clusters close to any other are merged;
//! 4. [`refine`]: a cluster whose instance features fall into two well separated groups is
//!    split, recursively;
//! 5. [`merge`]: touching clusters whose features are not separated (pieces of one large
//!    object that the follow stage cut apart) are joined.
//!
//! Invariants of a [`Clustering`]: one label per input Gaussian; labels are `0..clusters.len()`
//! with no gaps, numbered by decreasing size (ties: the cluster holding the lower Gaussian
//! index first); `clusters[i].id == i` and `clusters[i].size` counts the Gaussians labelled
//! `i`. The result depends only on the input and the config (the seed included), never on the
//! number of threads.

pub mod birch;
pub mod cloud;
pub mod consensus;
pub mod control;
pub mod follow;
pub mod fpfh;
pub mod fps;
pub mod grid;
pub mod kdtree;
pub mod kmeans;
pub mod merge;
pub mod refine;
pub mod scan;

use std::time::Instant;

use serde::{Deserialize, Serialize};

/// Errors of the clustering stage: every one is caused by the caller's input or config.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ClusterError {
    #[error("no Gaussians to cluster")]
    Empty,
    #[error("feature_dim must be at least 1")]
    ZeroFeatureDim,
    #[error("features hold {got} values but {n} Gaussians × feature_dim {dim} needs {expected}")]
    FeatureLength {
        got: usize,
        n: usize,
        dim: usize,
        expected: usize,
    },
    #[error("grad_norm holds {got} values for {n} Gaussians")]
    GradLength { got: usize, n: usize },
    #[error("{what} of Gaussian {index} is not finite")]
    NonFinite { what: &'static str, index: usize },
    #[error("grad_norm of Gaussian {index} is negative")]
    NegativeGrad { index: usize },
    #[error(
        "the Gaussians have no instance features (feat_*), and features = \"instance\" needs them"
    )]
    NoInstanceFeatures,
    #[error("config {field}: {message}")]
    Config {
        field: &'static str,
        message: String,
    },
}

/// Which algorithm groups the Gaussians.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    #[default]
    ControlFollow,
    /// OpenGaussian's two-level codebook (the ablation baseline).
    Kmeans,
}

/// How control points are drawn from the stable points.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Sampling {
    #[default]
    Fpfh,
    Fps,
}

/// Which Gaussians count as stable (paper eq. 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StableConfig {
    /// Absolute ε on the mean gradient norm; when set, `quantile` is ignored.
    pub epsilon: Option<f32>,
    /// Scale-free form: ε is this quantile of the gradient norms (0.5 = the calmer half).
    pub quantile: f32,
}

impl Default for StableConfig {
    fn default() -> Self {
        StableConfig {
            epsilon: None,
            quantile: 0.5,
        }
    }
}

/// Which points FPFH ranks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum FpfhCandidates {
    /// The paper: only stable points are described and ranked.
    #[default]
    Stable,
    /// The public code: every Gaussian is described and ranked; stability is not used.
    All,
}

/// How "edge-like" a point's FPFH is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum EdgeScore {
    /// L1 distance of the normalised FPFH from the histogram of a flat surface (all mass in
    /// the centre bin of each of α, φ, θ). 0 on a plane, up to 6 far from it.
    #[default]
    FlatDistance,
    /// The public code's ranking: the summed mass of the un-normalised histogram (SPFH counts
    /// plus neighbour SPFHs weighted by inverse distance), which favours dense, busy regions.
    Mass,
}

/// FPFH description and selection of control points.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FpfhConfig {
    /// Voxel edge for the down-sampling before FPFH (and before FPS); `None` = the smallest
    /// voxel that leaves at most `max_points` points (scale-free).
    pub voxel: Option<f32>,
    /// Bound on the voxel-grid point count when `voxel` is automatic.
    pub max_points: usize,
    /// FPFH neighbourhood radius; `None` = 5 voxels (the public code's 0.1 / 0.02).
    pub radius: Option<f32>,
    /// At most this many neighbours inside the radius (the public code: 50).
    pub max_neighbours: usize,
    /// Neighbours for the PCA normal.
    pub normal_k: usize,
    pub candidates: FpfhCandidates,
    pub score: EdgeScore,
}

impl Default for FpfhConfig {
    fn default() -> Self {
        FpfhConfig {
            voxel: None,
            max_points: 20_000,
            radius: None,
            max_neighbours: 50,
            normal_k: 20,
            candidates: FpfhCandidates::Stable,
            score: EdgeScore::FlatDistance,
        }
    }
}

/// BIRCH's optional global step over the leaf subclusters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum GlobalStep {
    /// Each leaf subcluster is a cluster.
    None,
    /// Agglomerative single-link merge of subclusters whose centroids are closer than
    /// `global_scale × threshold`.
    #[default]
    SingleLink,
}

/// The CF-tree.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BirchConfig {
    /// Subcluster radius bound T in G-space; `None` = `threshold_scale ×` the public code's
    /// (mean feature std · w + mean xyz std) / 2, measured on the control points.
    pub threshold: Option<f32>,
    pub threshold_scale: f32,
    /// Most entries of a non-leaf node (B; the public code: 100).
    pub branching_factor: usize,
    /// Most subclusters of a leaf (L); `None` = `branching_factor`.
    pub leaf_capacity: Option<usize>,
    pub global: GlobalStep,
    /// Single-link distance in units of T. Neighbouring subclusters tiling one surface have
    /// centroids about 2√2·T apart (a disc of RMS radius T has radius √2·T), so 3 chains
    /// them, while distinct objects differ by a whole feature distance (≈ 1.4·w for unit
    /// features, several T).
    pub global_scale: f32,
    /// Most leaf subclusters; `None` = no bound. When BIRCH leaves more, it runs again with T
    /// raised by a quarter until it leaves at most this many (T then sets the follow stage's
    /// radii too). The follow stage searches every subcluster for every Gaussian, so this
    /// bounds its cost when noisy features make BIRCH shatter (docs/clustering-scale.md).
    pub max_subclusters: Option<usize>,
}

impl Default for BirchConfig {
    fn default() -> Self {
        BirchConfig {
            threshold: None,
            threshold_scale: 0.5,
            branching_factor: 100,
            leaf_capacity: None,
            global: GlobalStep::SingleLink,
            global_scale: 3.0,
            max_subclusters: None,
        }
    }
}

/// Distance rule of the follow stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum FollowMode {
    /// Plain G-space distances; `join` and `merge` are multiples of the BIRCH threshold T.
    #[default]
    Absolute,
    /// The public code: squared distances min-max normalised over each chunk × centres
    /// matrix; `join` and `merge` are thresholds on those normalised values (0.1 / 0.1).
    Normalised,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FollowConfig {
    pub mode: FollowMode,
    /// Gaussians per chunk; centres are updated between chunks (the public code: 10,000).
    pub chunk: usize,
    /// Join threshold; `None` = 2.0 (absolute, × T) or 0.1 (normalised).
    pub join: Option<f32>,
    /// Merge threshold for new clusters; `None` = 3.0 (absolute, × T) or 0.1 (normalised).
    pub merge: Option<f32>,
    /// Clusters smaller than this are dissolved into the nearest centre of a larger one;
    /// `None` = max(10, n / 20000); 0 or 1 keeps every cluster.
    pub min_cluster_size: Option<usize>,
}

impl Default for FollowConfig {
    fn default() -> Self {
        FollowConfig {
            mode: FollowMode::Absolute,
            chunk: 10_000,
            join: None,
            merge: None,
            min_cluster_size: None,
        }
    }
}

/// Feature-only splitting of clusters that hold several objects.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RefineConfig {
    pub enabled: bool,
    /// Split when the two 2-means centres are farther apart than this many pooled standard
    /// deviations of the features along the line joining them.
    pub separation: f32,
    /// Neither side of a split may hold fewer Gaussians than this.
    pub min_points: usize,
    /// … nor less than this fraction of the cluster.
    pub min_fraction: f32,
    /// Recursion depth bound (each level can at most double a cluster's pieces).
    pub max_depth: u32,
}

impl Default for RefineConfig {
    fn default() -> Self {
        RefineConfig {
            enabled: true,
            separation: 4.0,
            min_points: 20,
            min_fraction: 0.01,
            max_depth: 4,
        }
    }
}

/// Merging of touching clusters whose features are not separated (see [`merge`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MergeConfig {
    pub enabled: bool,
    /// Nearest neighbours each queried Gaussian looks at for contacts.
    pub neighbours: usize,
    /// Contact distance; `None` = 3 × the median nearest-neighbour distance.
    pub radius: Option<f32>,
    /// Two clusters touch when they have at least this many contacts.
    pub min_contacts: usize,
    /// Merge while the least separated touching pair is closer than this many pooled
    /// standard deviations.
    pub separation: f32,
    /// The contact graph is built over at most this many Gaussians (an evenly strided sample,
    /// each looking up its neighbours within the sample).
    pub max_queries: usize,
    /// Whether the consensus stage, when it runs, starts from the merged clusters (`true`)
    /// or from the clusters before the merge (`false`: the merge then only shapes the result
    /// where no views and masks are at hand). Consensus joins the pieces of one object from
    /// the masks and cannot split, so a merge of two touching objects before it is final.
    pub before_consensus: bool,
}

impl Default for MergeConfig {
    fn default() -> Self {
        MergeConfig {
            before_consensus: true,
            enabled: false,
            neighbours: 8,
            radius: None,
            min_contacts: 3,
            separation: 4.0,
            max_queries: 50_000,
        }
    }
}

/// OpenGaussian's codebook: coarse k-means on [w·I, XYZ], then fine k-means on I per coarse
/// cluster.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KmeansConfig {
    pub k_coarse: usize,
    pub k_fine: usize,
    /// Lloyd iterations at most (stops early when no label changes).
    pub iterations: usize,
    /// Centroids are fitted on at most this many Gaussians (a seeded sample), then every
    /// Gaussian is assigned; 0 = fit on all.
    pub fit_sample: usize,
}

impl Default for KmeansConfig {
    fn default() -> Self {
        KmeansConfig {
            k_coarse: 64,
            k_fine: 10,
            iterations: 20,
            fit_sample: 200_000,
        }
    }
}

/// Which per-Gaussian vectors the clustering reads as features (`features = "…"` in
/// `[cluster]` or the job params).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum FeatureChoice {
    /// The instance features when the cloud has them, otherwise the base colour.
    #[default]
    Auto,
    /// The instance features (`feat_*`); a cloud without them is refused.
    Instance,
    /// The base colour, RGB from the SH DC term, even when instance features exist.
    Colour,
}

impl<'de> Deserialize<'de> for FeatureChoice {
    /// By hand, so that a bad value names the key (serde's own message does not).
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        match s.as_str() {
            "auto" => Ok(FeatureChoice::Auto),
            "instance" => Ok(FeatureChoice::Instance),
            "colour" => Ok(FeatureChoice::Colour),
            other => Err(serde::de::Error::custom(format!(
                "features: unknown value {other:?}, expected \"auto\", \"instance\" or \"colour\""
            ))),
        }
    }
}

/// The features a clustering actually used (reported in the `cluster` job's result).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FeatureSource {
    Instance,
    Colour,
}

impl FeatureSource {
    /// The name the job result and the CLI print (`"instance"`, `"colour"`).
    pub fn as_str(self) -> &'static str {
        match self {
            FeatureSource::Instance => "instance",
            FeatureSource::Colour => "colour",
        }
    }
}

/// A named starting point for a [`ClusterConfig`] (`preset = "…"` in the `[cluster]` section
/// or the job params); the other keys of the section are laid over it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ClusterPreset {
    /// The best measured configuration ([`ClusterConfig::default`]).
    #[default]
    Default,
    /// The paper's version ([`ClusterConfig::paper`]).
    Paper,
    /// The authors' public code ([`ClusterConfig::public_code`]).
    PublicCode,
}

impl ClusterPreset {
    pub fn config(self) -> ClusterConfig {
        match self {
            ClusterPreset::Default => ClusterConfig::default(),
            ClusterPreset::Paper => ClusterConfig::paper(),
            ClusterPreset::PublicCode => ClusterConfig::public_code(),
        }
    }
}

/// Everything [`cluster`] needs to know beyond the data. Unknown keys are refused.
///
/// Serde form: `preset` (default `"default"`) names the base and every other key is laid
/// over it, nested sections key by key; a config serialises as its preset plus the keys whose
/// values differ from the preset's, so a serialised config read back, or overlaid with more
/// keys (job params over the daemon's `[cluster]`), keeps its preset and what was set on it.
#[derive(Debug, Clone, PartialEq)]
pub struct ClusterConfig {
    /// The preset this config was built from.
    pub preset: ClusterPreset,
    pub method: Method,
    pub sampling: Sampling,
    /// The feature vectors: instance features, base colour, or whichever the cloud has.
    pub features: FeatureChoice,
    pub seed: u64,
    /// w in G = [w·I, XYZ]; `None` = mean xyz std / mean feature std, so both halves weigh
    /// alike whatever the feature scale.
    pub feature_weight: Option<f32>,
    /// m, the number of control points.
    pub control_points: usize,
    pub stable: StableConfig,
    pub fpfh: FpfhConfig,
    pub birch: BirchConfig,
    pub follow: FollowConfig,
    pub refine: RefineConfig,
    pub merge: MergeConfig,
    pub kmeans: KmeansConfig,
    /// Relabelling by the masks across views ([`consensus`]), after either method.
    pub consensus: consensus::ConsensusConfig,
}

/// The fields of a [`ClusterConfig`] without its preset: the serde form of one whole config.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ClusterFields {
    method: Method,
    sampling: Sampling,
    features: FeatureChoice,
    seed: u64,
    feature_weight: Option<f32>,
    control_points: usize,
    stable: StableConfig,
    fpfh: FpfhConfig,
    birch: BirchConfig,
    follow: FollowConfig,
    refine: RefineConfig,
    merge: MergeConfig,
    kmeans: KmeansConfig,
    consensus: consensus::ConsensusConfig,
}

impl ClusterFields {
    fn of(c: &ClusterConfig) -> ClusterFields {
        let c = c.clone();
        ClusterFields {
            method: c.method,
            sampling: c.sampling,
            features: c.features,
            seed: c.seed,
            feature_weight: c.feature_weight,
            control_points: c.control_points,
            stable: c.stable,
            fpfh: c.fpfh,
            birch: c.birch,
            follow: c.follow,
            refine: c.refine,
            merge: c.merge,
            kmeans: c.kmeans,
            consensus: c.consensus,
        }
    }

    fn with_preset(self, preset: ClusterPreset) -> ClusterConfig {
        ClusterConfig {
            preset,
            method: self.method,
            sampling: self.sampling,
            features: self.features,
            seed: self.seed,
            feature_weight: self.feature_weight,
            control_points: self.control_points,
            stable: self.stable,
            fpfh: self.fpfh,
            birch: self.birch,
            follow: self.follow,
            refine: self.refine,
            merge: self.merge,
            kmeans: self.kmeans,
            consensus: self.consensus,
        }
    }
}

/// `full` without what equals `base`, recursively (objects key by key).
fn json_diff(full: &serde_json::Value, base: &serde_json::Value) -> Option<serde_json::Value> {
    match (full, base) {
        (serde_json::Value::Object(f), serde_json::Value::Object(b)) => {
            let mut out = serde_json::Map::new();
            for (k, v) in f {
                match b.get(k) {
                    Some(bv) => {
                        if let Some(d) = json_diff(v, bv) {
                            out.insert(k.clone(), d);
                        }
                    }
                    None => {
                        out.insert(k.clone(), v.clone());
                    }
                }
            }
            (!out.is_empty()).then_some(serde_json::Value::Object(out))
        }
        _ => (full != base).then(|| full.clone()),
    }
}

/// `src`'s keys laid over `dst`, objects merging key by key.
fn json_overlay(dst: &mut serde_json::Value, src: serde_json::Value) {
    match (dst, src) {
        (serde_json::Value::Object(d), serde_json::Value::Object(s)) => {
            for (k, v) in s {
                match d.get_mut(&k) {
                    Some(slot) if slot.is_object() && v.is_object() => json_overlay(slot, v),
                    Some(slot) => *slot = v,
                    None => {
                        d.insert(k, v);
                    }
                }
            }
        }
        (d, s) => *d = s,
    }
}

/// Serialises a JSON value with `null` as a missing option (TOML has no null and skips
/// missing options).
struct NullAsNone<'a>(&'a serde_json::Value);

impl Serialize for NullAsNone<'_> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        match self.0 {
            serde_json::Value::Null => s.serialize_none(),
            serde_json::Value::Object(m) => {
                let mut map = s.serialize_map(Some(m.len()))?;
                for (k, v) in m {
                    map.serialize_entry(k, &NullAsNone(v))?;
                }
                map.end()
            }
            other => other.serialize(s),
        }
    }
}

impl Serialize for ClusterConfig {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::Error;
        let full = serde_json::to_value(ClusterFields::of(self)).map_err(S::Error::custom)?;
        let base = serde_json::to_value(ClusterFields::of(&self.preset.config()))
            .map_err(S::Error::custom)?;
        let mut out = serde_json::Map::new();
        out.insert(
            "preset".into(),
            serde_json::to_value(self.preset).map_err(S::Error::custom)?,
        );
        if let Some(serde_json::Value::Object(d)) = json_diff(&full, &base) {
            out.extend(d);
        }
        NullAsNone(&serde_json::Value::Object(out)).serialize(s)
    }
}

impl<'de> Deserialize<'de> for ClusterConfig {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        let v = serde_json::Value::deserialize(d)?;
        let serde_json::Value::Object(mut keys) = v else {
            return Err(D::Error::custom(
                "the cluster config must be a table of keys",
            ));
        };
        let preset: ClusterPreset = match keys.remove("preset") {
            None | Some(serde_json::Value::Null) => ClusterPreset::Default,
            Some(p) => {
                serde_json::from_value(p).map_err(|e| D::Error::custom(format!("preset: {e}")))?
            }
        };
        let mut merged =
            serde_json::to_value(ClusterFields::of(&preset.config())).map_err(D::Error::custom)?;
        json_overlay(&mut merged, serde_json::Value::Object(keys));
        let fields: ClusterFields = serde_json::from_value(merged).map_err(D::Error::custom)?;
        Ok(fields.with_preset(preset))
    }
}

/// The `default` preset's `birch.max_subclusters`: the trained rooms and the scan input up to
/// σ = 0.15 leave 40–140 subclusters, so the bound only acts where the features are noise.
pub const DEFAULT_MAX_SUBCLUSTERS: usize = 256;

impl Default for ClusterConfig {
    /// The best measured configuration (docs/clustering-scale.md): the paper's version with
    /// BIRCH at the public code's threshold, without the global step and with at most
    /// [`DEFAULT_MAX_SUBCLUSTERS`] subclusters, and the merge stage at separation 3. BIRCH
    /// then over-segments (each subcluster is a cluster), and the objects are put back
    /// together by what is not fooled by a shared position: the merge stage from the features
    /// of touching clusters and, where views are at hand, the consensus stage from the masks.
    /// The paper's single-link step at 3 T chains trained features into a dozen clusters. The
    /// consensus stage starts from the clusters before the merge (`merge.before_consensus =
    /// false`): consensus cannot split, and features trained briefly are not separated enough
    /// for the merge to tell touching objects apart.
    fn default() -> Self {
        let paper = ClusterConfig::paper();
        ClusterConfig {
            preset: ClusterPreset::Default,
            birch: BirchConfig {
                threshold_scale: 1.0,
                global: GlobalStep::None,
                max_subclusters: Some(DEFAULT_MAX_SUBCLUSTERS),
                ..paper.birch
            },
            merge: MergeConfig {
                enabled: true,
                separation: 3.0,
                before_consensus: false,
                ..paper.merge
            },
            ..paper
        }
    }
}

impl ClusterConfig {
    /// A preset's configuration.
    pub fn preset(p: ClusterPreset) -> Self {
        p.config()
    }

    /// The paper's version: FPFH control points among the stable Gaussians ranked by their
    /// distance from a plane's histogram, w from the std ratio, BIRCH with a single-link
    /// global step at 3 T, the absolute follow, refine on, merge and consensus as their
    /// section defaults.
    pub fn paper() -> Self {
        ClusterConfig {
            preset: ClusterPreset::Paper,
            method: Method::ControlFollow,
            sampling: Sampling::Fpfh,
            features: FeatureChoice::Auto,
            seed: 0,
            feature_weight: None,
            control_points: 5000,
            stable: StableConfig::default(),
            fpfh: FpfhConfig::default(),
            birch: BirchConfig::default(),
            follow: FollowConfig::default(),
            refine: RefineConfig::default(),
            merge: MergeConfig::default(),
            kmeans: KmeansConfig::default(),
            consensus: consensus::ConsensusConfig::default(),
        }
    }

    /// The authors' public code, as far as it differs from the paper's version: FPFH over
    /// every Gaussian at voxel 0.02 / radius 0.1 ranked by histogram mass, BIRCH threshold
    /// (feature std + xyz std) / 2 with w = 1 and no global step, min-max normalised follow,
    /// and none of the later stages (refine, merge, consensus).
    pub fn public_code() -> Self {
        ClusterConfig {
            preset: ClusterPreset::PublicCode,
            feature_weight: Some(1.0),
            fpfh: FpfhConfig {
                voxel: Some(0.02),
                radius: Some(0.1),
                candidates: FpfhCandidates::All,
                score: EdgeScore::Mass,
                ..FpfhConfig::default()
            },
            birch: BirchConfig {
                threshold_scale: 1.0,
                global: GlobalStep::None,
                ..BirchConfig::default()
            },
            follow: FollowConfig {
                mode: FollowMode::Normalised,
                ..FollowConfig::default()
            },
            refine: RefineConfig {
                enabled: false,
                ..RefineConfig::default()
            },
            merge: MergeConfig {
                enabled: false,
                ..MergeConfig::default()
            },
            consensus: consensus::ConsensusConfig {
                enabled: false,
                ..Default::default()
            },
            ..ClusterConfig::paper()
        }
    }

    /// Refuses values no stage can work with, naming the key.
    pub fn validate(&self) -> Result<(), ClusterError> {
        let bad = |field: &'static str, message: &str| {
            Err(ClusterError::Config {
                field,
                message: message.into(),
            })
        };
        let positive = |v: Option<f32>| v.is_none_or(|v| v.is_finite() && v > 0.0);
        if !positive(self.feature_weight) {
            return bad("feature_weight", "must be a positive number");
        }
        if self.control_points == 0 {
            return bad("control_points", "must be at least 1");
        }
        if self
            .stable
            .epsilon
            .is_some_and(|e| !e.is_finite() || e < 0.0)
        {
            return bad("stable.epsilon", "must be a non-negative number");
        }
        if !(self.stable.quantile > 0.0 && self.stable.quantile <= 1.0) {
            return bad("stable.quantile", "must lie in (0, 1]");
        }
        if !positive(self.fpfh.voxel) {
            return bad("fpfh.voxel", "must be a positive number");
        }
        if !positive(self.fpfh.radius) {
            return bad("fpfh.radius", "must be a positive number");
        }
        if self.fpfh.max_points == 0 {
            return bad("fpfh.max_points", "must be at least 1");
        }
        if self.fpfh.max_neighbours < 2 {
            return bad("fpfh.max_neighbours", "must be at least 2");
        }
        if self.fpfh.normal_k < 3 {
            return bad("fpfh.normal_k", "must be at least 3");
        }
        if !positive(self.birch.threshold) {
            return bad("birch.threshold", "must be a positive number");
        }
        if !positive(Some(self.birch.threshold_scale)) {
            return bad("birch.threshold_scale", "must be a positive number");
        }
        if self.birch.max_subclusters == Some(0) {
            return bad(
                "birch.max_subclusters",
                "must be at least 1 (or null for no bound)",
            );
        }
        if self.birch.branching_factor < 2 {
            return bad("birch.branching_factor", "must be at least 2");
        }
        if self.birch.leaf_capacity.is_some_and(|l| l < 2) {
            return bad("birch.leaf_capacity", "must be at least 2");
        }
        if !positive(Some(self.birch.global_scale)) {
            return bad("birch.global_scale", "must be a positive number");
        }
        if self.follow.chunk == 0 {
            return bad("follow.chunk", "must be at least 1");
        }
        if !positive(self.follow.join) {
            return bad("follow.join", "must be a positive number");
        }
        if !positive(self.follow.merge) {
            return bad("follow.merge", "must be a positive number");
        }
        if !positive(Some(self.refine.separation)) {
            return bad("refine.separation", "must be a positive number");
        }
        if !(0.0..0.5).contains(&self.refine.min_fraction) {
            return bad("refine.min_fraction", "must lie in [0, 0.5)");
        }
        if self.merge.neighbours == 0 {
            return bad("merge.neighbours", "must be at least 1");
        }
        if !positive(self.merge.radius) {
            return bad("merge.radius", "must be a positive number");
        }
        if self.merge.min_contacts == 0 {
            return bad("merge.min_contacts", "must be at least 1");
        }
        if !(self.merge.separation.is_finite() && self.merge.separation >= 0.0) {
            return bad("merge.separation", "must be a non-negative number");
        }
        if self.merge.max_queries == 0 {
            return bad("merge.max_queries", "must be at least 1");
        }
        if self.kmeans.k_coarse == 0 {
            return bad("kmeans.k_coarse", "must be at least 1");
        }
        if self.kmeans.k_fine == 0 {
            return bad("kmeans.k_fine", "must be at least 1");
        }
        if self.kmeans.iterations == 0 {
            return bad("kmeans.iterations", "must be at least 1");
        }
        self.consensus.validate()
    }
}

/// The Gaussians to cluster. `features` is `n × feature_dim`, row-major.
#[derive(Debug, Clone, Copy)]
pub struct ClusterInput<'a> {
    pub positions: &'a [[f32; 3]],
    pub features: &'a [f32],
    pub feature_dim: usize,
    /// Mean instance-feature gradient norm over iterations k1..k2; `None` = all stable.
    pub grad_norm: Option<&'a [f32]>,
}

impl ClusterInput<'_> {
    pub fn len(&self) -> usize {
        self.positions.len()
    }
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }
    pub fn feature(&self, i: usize) -> &[f32] {
        &self.features[i * self.feature_dim..(i + 1) * self.feature_dim]
    }

    /// Checks lengths and finiteness.
    pub fn validate(&self) -> Result<(), ClusterError> {
        let n = self.positions.len();
        if n == 0 {
            return Err(ClusterError::Empty);
        }
        if self.feature_dim == 0 {
            return Err(ClusterError::ZeroFeatureDim);
        }
        let expected = n * self.feature_dim;
        if self.features.len() != expected {
            return Err(ClusterError::FeatureLength {
                got: self.features.len(),
                n,
                dim: self.feature_dim,
                expected,
            });
        }
        if let Some(k) = first_non_finite(self.positions.as_flattened()) {
            return Err(ClusterError::NonFinite {
                what: "position",
                index: k / 3,
            });
        }
        if let Some(k) = first_non_finite(self.features) {
            return Err(ClusterError::NonFinite {
                what: "instance feature",
                index: k / self.feature_dim,
            });
        }
        if let Some(g) = self.grad_norm {
            if g.len() != n {
                return Err(ClusterError::GradLength { got: g.len(), n });
            }
            if let Some(i) = first_non_finite(g) {
                return Err(ClusterError::NonFinite {
                    what: "grad_norm",
                    index: i,
                });
            }
            if let Some(i) = g.iter().position(|&v| v < 0.0) {
                return Err(ClusterError::NegativeGrad { index: i });
            }
        }
        Ok(())
    }
}

/// The index of the first value that is not finite. The usual answer, none, comes from a
/// check of every value in parallel blocks (a fold that vectorises, not a search that stops
/// at each value); only then is the first one looked for.
fn first_non_finite(values: &[f32]) -> Option<usize> {
    use rayon::prelude::*;
    let finite = |c: &[f32]| c.iter().fold(true, |ok, v| ok & v.is_finite());
    if values.par_chunks(1 << 16).all(finite) {
        return None;
    }
    values.iter().position(|v| !v.is_finite())
}

/// One output cluster.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClusterInfo {
    pub id: u32,
    pub size: usize,
    pub centre_xyz: [f32; 3],
    /// Mean instance feature (unweighted).
    pub centre_feature: Vec<f32>,
    pub bbox_min: [f32; 3],
    pub bbox_max: [f32; 3],
}

/// Counts and seconds per stage. Stages a method does not run stay 0.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ClusterStats {
    pub n_gaussians: usize,
    pub n_stable: usize,
    pub n_control: usize,
    /// BIRCH leaf subclusters.
    pub n_subclusters: usize,
    /// Clusters after BIRCH's global step (k_c).
    pub n_initial_clusters: usize,
    /// Clusters after the follow stage and its merge.
    pub n_after_follow: usize,
    /// New centres the follow stage kept searchable (opened by two or more Gaussians and
    /// not merged into an existing centre).
    pub n_follow_new: usize,
    /// Centres the follow stage opened for Gaussians no centre took, before its merges.
    pub n_follow_opened: usize,
    pub n_after_refine: usize,
    /// Clusters after merging touching, unseparated ones.
    pub n_after_merge: usize,
    pub feature_weight: f32,
    /// The BIRCH threshold T the stage ended with.
    pub birch_threshold: f32,
    /// BIRCH runs (more than 1 when `birch.max_subclusters` raised T).
    pub n_birch_runs: usize,
    /// Points on the voxel grid the control points were drawn from.
    pub n_voxels: usize,
    pub seconds_stable: f64,
    /// Drawing the control points, in all; the next four are its parts (FPFH sampling: the
    /// voxel grid, the one radius search shared by normals and histograms, the normals, and
    /// SPFH + FPFH + the score; FPS: the voxel grid).
    pub seconds_sample: f64,
    pub seconds_voxel: f64,
    pub seconds_neighbours: f64,
    pub seconds_normals: f64,
    pub seconds_fpfh: f64,
    /// BIRCH in all; its global step (single link over the subclusters) on its own.
    pub seconds_birch: f64,
    pub seconds_birch_global: f64,
    pub seconds_follow: f64,
    pub seconds_refine: f64,
    /// The part of the merge stage before it (the contact graph, which needs no labels),
    /// searched alongside the control, follow and refine stages: wall seconds overlapping
    /// theirs, not counted in `seconds_merge`.
    pub seconds_merge_contacts: f64,
    pub seconds_merge: f64,
    pub seconds_kmeans: f64,
    /// The consensus stage: views it read (0 = not run), clusters after it, Gaussians it
    /// moved, and its time (the depth renders not included).
    pub consensus_views: usize,
    pub n_after_consensus: usize,
    pub consensus_changed: usize,
    pub consensus_seen: usize,
    /// Gaussians seen in no view that took their seen neighbours' label.
    pub consensus_filled: usize,
    pub seconds_consensus: f64,
    pub seconds_total: f64,
}

/// Labels per Gaussian plus a row per cluster.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Clustering {
    pub labels: Vec<u32>,
    pub clusters: Vec<ClusterInfo>,
    pub stats: ClusterStats,
    /// The labels before the merge stage, kept when `merge.before_consensus` is false so that
    /// [`apply_consensus`] can start from them.
    #[serde(skip)]
    pub unmerged: Option<Vec<u32>>,
}

/// The G-space rows [w·I, XYZ] of a set of Gaussians, row-major, `dim = feature_dim + 3`.
#[derive(Debug, Clone)]
pub struct GSpace {
    pub dim: usize,
    pub data: Vec<f32>,
}

impl GSpace {
    pub fn build(input: &ClusterInput<'_>, w: f32) -> GSpace {
        let fd = input.feature_dim;
        let dim = fd + 3;
        let mut data = vec![0.0f32; input.len() * dim];
        use rayon::prelude::*;
        data.par_chunks_mut(dim * 4096)
            .enumerate()
            .for_each(|(c, rows)| {
                for (r, row) in rows.chunks_exact_mut(dim).enumerate() {
                    let i = c * 4096 + r;
                    for (d, &f) in row[..fd].iter_mut().zip(input.feature(i)) {
                        *d = w * f;
                    }
                    row[fd..].copy_from_slice(&input.positions[i]);
                }
            });
        GSpace { dim, data }
    }
    pub fn len(&self) -> usize {
        self.data.len() / self.dim
    }
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }
}

/// Squared Euclidean distance.
#[inline]
pub fn dist2(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// A (squared distance, index) pair as one integer that orders as the pair does (by
/// distance, ties by index): for a distance ≥ +0 (a sum of squares, or +∞) the bits of an
/// f32 order as its value. Sorting and selecting by these keys is an integer comparison
/// instead of a float comparison and a tie-break.
#[inline]
pub(crate) fn distance_key(d2: f32, id: u32) -> u64 {
    debug_assert!(
        d2 >= 0.0 && d2.is_sign_positive(),
        "a distance below +0: {d2}"
    );
    ((d2.to_bits() as u64) << 32) | id as u64
}

/// Keeps the `k` least of `keys` ([`distance_key`]s), in order: the `k` nearest by
/// (distance, index), as a k-nearest search ranks them.
#[inline]
pub(crate) fn keep_least_in_order(keys: &mut Vec<u64>, k: usize) {
    if keys.len() > k {
        keys.select_nth_unstable(k);
        keys.truncate(k);
    }
    keys.sort_unstable();
}

/// The (squared distance, index) of a [`distance_key`].
#[inline]
pub(crate) fn from_distance_key(key: u64) -> (f32, u32) {
    (f32::from_bits((key >> 32) as u32), key as u32)
}

/// Mean over dimensions of the per-dimension standard deviation of `rows` (stride `dim`,
/// columns `cols`), on the listed row indices (all when `None`).
pub fn mean_std(
    data: &[f32],
    dim: usize,
    cols: std::ops::Range<usize>,
    idx: Option<&[usize]>,
) -> f64 {
    use rayon::prelude::*;
    let k = cols.len();
    // Sums per block of rows in parallel, then added block by block in order: the same
    // figures whatever the thread count (one block below `BLOCK` rows: the serial sums).
    const BLOCK: usize = 1 << 16;
    let parts: Vec<(Vec<f64>, usize)> = match idx {
        Some(idx) => idx
            .par_chunks(BLOCK)
            .map(|b| {
                let rows = b.iter().map(|&i| &data[i * dim..(i + 1) * dim]);
                column_sums(rows, cols.clone())
            })
            .collect(),
        None => data
            .par_chunks(BLOCK * dim)
            .map(|b| column_sums(b.chunks_exact(dim), cols.clone()))
            .collect(),
    };
    let mut s = vec![0.0f64; k];
    let mut s2 = vec![0.0f64; k];
    let mut n = 0usize;
    for (p, c) in parts {
        for j in 0..k {
            s[j] += p[j];
            s2[j] += p[k + j];
        }
        n += c;
    }
    if n == 0 {
        return 0.0;
    }
    let nf = n as f64;
    (0..k)
        .map(|j| (s2[j] / nf - (s[j] / nf).powi(2)).max(0.0).sqrt())
        .sum::<f64>()
        / k as f64
}

/// [`mean_std`]'s sums over `rows` of the columns `cols`: the values, then their squares
/// (`2 · cols.len()` entries), and the number of rows.
fn column_sums<'a>(
    rows: impl Iterator<Item = &'a [f32]>,
    cols: std::ops::Range<usize>,
) -> (Vec<f64>, usize) {
    let k = cols.len();
    let mut s = vec![0.0f64; 2 * k];
    let mut n = 0usize;
    for row in rows {
        for (j, &v) in row[cols.clone()].iter().enumerate() {
            let v = v as f64;
            s[j] += v;
            s[k + j] += v * v;
        }
        n += 1;
    }
    (s, n)
}

/// Groups the Gaussians into objects with the configured method.
pub fn cluster(input: &ClusterInput<'_>, cfg: &ClusterConfig) -> Result<Clustering, ClusterError> {
    cfg.validate()?;
    input.validate()?;
    let t0 = Instant::now();
    let mut stats = ClusterStats {
        n_gaussians: input.len(),
        ..ClusterStats::default()
    };
    let fd = input.feature_dim;
    let sx = mean_std(bytemuck::cast_slice(input.positions), 3, 0..3, None);
    let sf = mean_std(input.features, fd, 0..fd, None);
    let w = cfg.feature_weight.unwrap_or(if sf > 1e-12 && sx > 1e-12 {
        (sx / sf) as f32
    } else {
        1.0
    });
    stats.feature_weight = w;
    let g = GSpace::build(input, w);
    let (labels, unmerged) = match cfg.method {
        Method::Kmeans => {
            let t = Instant::now();
            let l = kmeans::two_level(&g, fd, &cfg.kmeans, cfg.seed);
            stats.seconds_kmeans = t.elapsed().as_secs_f64();
            (l, None)
        }
        Method::ControlFollow => control_follow(input, &g, cfg, &mut stats)?,
    };
    let (labels, clusters) = finish(input, labels);
    stats.seconds_total = t0.elapsed().as_secs_f64();
    Ok(Clustering {
        labels,
        clusters,
        stats,
        unmerged,
    })
}

/// `clustering` (of `input`) relabelled by mask consensus over `views` ([`consensus`]), with
/// the clusters renumbered and their rows recomputed; a no-op when the stage is disabled or
/// there are no views. With `merge.before_consensus` false the stage starts from the labels
/// before the merge ([`Clustering::unmerged`]).
pub fn apply_consensus(
    input: &ClusterInput<'_>,
    clustering: Clustering,
    views: &[consensus::ConsensusView],
    cfg: &consensus::ConsensusConfig,
) -> Result<Clustering, ClusterError> {
    if !cfg.enabled || views.is_empty() {
        return Ok(clustering);
    }
    let t = Instant::now();
    let start = clustering.unmerged.as_deref().unwrap_or(&clustering.labels);
    let (labels, st) = consensus::relabel(input.positions, start, views, cfg)?;
    let (labels, clusters) = finish(input, labels);
    let mut stats = clustering.stats;
    stats.consensus_views = st.views;
    stats.consensus_changed = st.changed;
    stats.consensus_seen = st.seen;
    stats.consensus_filled = st.filled;
    stats.n_after_consensus = clusters.len();
    stats.seconds_consensus = t.elapsed().as_secs_f64();
    stats.seconds_total += stats.seconds_consensus;
    Ok(Clustering {
        unmerged: None,
        labels,
        clusters,
        stats,
    })
}

/// Labels after the last stage, and the labels before the merge when the consensus stage is
/// to start from those.
type StageLabels = (Vec<u32>, Option<Vec<u32>>);

fn control_follow(
    input: &ClusterInput<'_>,
    g: &GSpace,
    cfg: &ClusterConfig,
    stats: &mut ClusterStats,
) -> Result<StageLabels, ClusterError> {
    let fd = input.feature_dim;
    // The merge's contact graph depends on the positions only: it is searched alongside the
    // control, follow and refine stages, filling the cores their serial passes leave idle.
    let (graph, labels) = rayon::join(
        || {
            cfg.merge.enabled.then(|| {
                let t = Instant::now();
                let graph = merge::contact_graph(input.positions, &cfg.merge);
                (graph, t.elapsed().as_secs_f64())
            })
        },
        || {
            let ctrl = control::control_stage(input, g, cfg, stats);
            let t = Instant::now();
            let follow = follow::follow(g, &ctrl, &cfg.follow);
            stats.seconds_follow = t.elapsed().as_secs_f64();
            stats.n_follow_new = follow.n_new;
            stats.n_follow_opened = follow.n_opened;
            stats.n_after_follow = count_distinct(&follow.labels);
            let mut labels = follow.labels;
            let t = Instant::now();
            if cfg.refine.enabled {
                labels = refine::refine(input.features, fd, &labels, &cfg.refine, cfg.seed);
            }
            stats.seconds_refine = t.elapsed().as_secs_f64();
            stats.n_after_refine = count_distinct(&labels);
            labels
        },
    );
    let mut labels = labels;
    let t = Instant::now();
    let mut unmerged = None;
    if let Some((graph, seconds)) = graph {
        stats.seconds_merge_contacts = seconds;
        let merged = merge::merge_with(&graph, input.features, fd, &labels, &cfg.merge);
        if !cfg.merge.before_consensus && cfg.consensus.enabled {
            unmerged = Some(std::mem::replace(&mut labels, merged));
        } else {
            labels = merged;
        }
    }
    stats.seconds_merge = t.elapsed().as_secs_f64();
    stats.n_after_merge = count_distinct(&labels);
    Ok((labels, unmerged))
}

/// Number of distinct labels (one flag per label value: labels are dense, so no sort).
fn count_distinct(labels: &[u32]) -> usize {
    let max = labels.iter().copied().max().map_or(0, |m| m as usize + 1);
    let mut seen = vec![false; max];
    let mut n = 0;
    for &l in labels {
        let s = &mut seen[l as usize];
        n += usize::from(!*s);
        *s = true;
    }
    n
}

/// Renumbers labels to `0..k` by decreasing size and computes the per-cluster rows.
fn finish(input: &ClusterInput<'_>, labels: Vec<u32>) -> (Vec<u32>, Vec<ClusterInfo>) {
    use rayon::prelude::*;
    // Blocks of Gaussians run in parallel and are combined block by block in order, so the
    // figures do not depend on the thread count; with many labels (a table per block would
    // be large) one block covers everything.
    const BLOCK: usize = 1 << 16;
    let fd = input.feature_dim;
    let max = labels.iter().copied().max().unwrap_or(0) as usize;
    let nl = max + 1;
    let block = if nl * (3 + fd) <= 1 << 18 {
        BLOCK
    } else {
        labels.len().max(1)
    };
    let (size, first) = labels
        .par_chunks(block)
        .enumerate()
        .map(|(c, ls)| {
            let mut size = vec![0usize; nl];
            let mut first = vec![usize::MAX; nl];
            for (r, &l) in ls.iter().enumerate() {
                size[l as usize] += 1;
                if first[l as usize] == usize::MAX {
                    first[l as usize] = c * block + r;
                }
            }
            (size, first)
        })
        .reduce(
            || (vec![0usize; nl], vec![usize::MAX; nl]),
            |(mut s, mut f), (s2, f2)| {
                s.iter_mut().zip(&s2).for_each(|(a, b)| *a += b);
                f.iter_mut().zip(&f2).for_each(|(a, &b)| *a = (*a).min(b));
                (s, f)
            },
        );
    let mut order: Vec<usize> = (0..=max).filter(|&l| size[l] > 0).collect();
    order.sort_by_key(|&l| (std::cmp::Reverse(size[l]), first[l]));
    let mut remap = vec![u32::MAX; max + 1];
    for (new, &old) in order.iter().enumerate() {
        remap[old] = new as u32;
    }
    let labels: Vec<u32> = labels
        .par_iter()
        .with_min_len(1 << 14)
        .map(|&l| remap[l as usize])
        .collect();
    let k = order.len();
    struct Part {
        xyz: Vec<[f64; 3]>,
        f: Vec<f64>,
        lo: Vec<[f32; 3]>,
        hi: Vec<[f32; 3]>,
    }
    let parts: Vec<Part> = labels
        .par_chunks(block)
        .enumerate()
        .map(|(c, ls)| {
            let mut p = Part {
                xyz: vec![[0.0f64; 3]; k],
                f: vec![0.0f64; k * fd],
                lo: vec![[f32::INFINITY; 3]; k],
                hi: vec![[f32::NEG_INFINITY; 3]; k],
            };
            for (r, &l) in ls.iter().enumerate() {
                let i = c * block + r;
                let l = l as usize;
                for (a, &v) in input.positions[i].iter().enumerate() {
                    p.xyz[l][a] += v as f64;
                    p.lo[l][a] = p.lo[l][a].min(v);
                    p.hi[l][a] = p.hi[l][a].max(v);
                }
                for (s, &f) in p.f[l * fd..(l + 1) * fd].iter_mut().zip(input.feature(i)) {
                    *s += f as f64;
                }
            }
            p
        })
        .collect();
    let mut sum_xyz = vec![[0.0f64; 3]; k];
    let mut sum_f = vec![0.0f64; k * fd];
    let mut lo = vec![[f32::INFINITY; 3]; k];
    let mut hi = vec![[f32::NEG_INFINITY; 3]; k];
    for p in parts {
        for l in 0..k {
            for a in 0..3 {
                sum_xyz[l][a] += p.xyz[l][a];
                lo[l][a] = lo[l][a].min(p.lo[l][a]);
                hi[l][a] = hi[l][a].max(p.hi[l][a]);
            }
        }
        sum_f.iter_mut().zip(&p.f).for_each(|(a, b)| *a += b);
    }
    let clusters = (0..k)
        .map(|l| {
            let n = size[order[l]];
            let nf = n as f64;
            ClusterInfo {
                id: l as u32,
                size: n,
                centre_xyz: sum_xyz[l].map(|s| (s / nf) as f32),
                centre_feature: sum_f[l * fd..(l + 1) * fd]
                    .iter()
                    .map(|s| (s / nf) as f32)
                    .collect(),
                bbox_min: lo[l],
                bbox_max: hi[l],
            }
        })
        .collect();
    (labels, clusters)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;

    #[test]
    fn distance_keys_order_as_distance_then_index() {
        let mut ds = vec![
            0.0f32,
            f32::MIN_POSITIVE,
            1e-40,
            1e-30,
            0.5,
            1.0,
            1.0,
            2.0,
            3e38,
        ];
        ds.extend([f32::INFINITY, 1.0f32.next_up(), 1.0f32.next_down(), 7.25]);
        let mut pairs: Vec<(f32, u32)> = Vec::new();
        for (k, &d) in ds.iter().enumerate() {
            pairs.extend([(d, k as u32), (d, 3), (d, u32::MAX)]);
        }
        for &(d, i) in &pairs {
            assert_eq!(from_distance_key(distance_key(d, i)), (d, i));
            for &(e, j) in &pairs {
                let want = d.total_cmp(&e).then(i.cmp(&j));
                assert_eq!(
                    distance_key(d, i).cmp(&distance_key(e, j)),
                    want,
                    "{d} {i} / {e} {j}"
                );
            }
        }
    }

    /// Two touching objects on the plane z = 2 (x < 0 and x > 0), seen by one camera at the
    /// origin (consensus's flat test view) whose masks split the image at x = 0.
    fn two_objects() -> (Vec<[f32; 3]>, Vec<f32>, consensus::ConsensusView) {
        let (w, h) = (40u32, 20u32);
        let positions: Vec<[f32; 3]> = (0..20)
            .map(|i| [-0.475 + 0.05 * i as f32, 0.0, 2.0])
            .collect();
        let features = vec![1.0; positions.len()];
        let masks = (0..w * h)
            .map(|p| i32::from(p % w >= w / 2))
            .collect::<Vec<i32>>();
        let view = consensus::tests::flat_view(w, h, DVec3::ZERO, masks);
        (positions, features, view)
    }

    #[test]
    fn count_distinct_counts_each_label_once() {
        assert_eq!(count_distinct(&[]), 0);
        assert_eq!(count_distinct(&[3, 1, 3, 0, 1]), 3);
        assert_eq!(count_distinct(&[7; 5]), 1);
    }

    #[test]
    fn feature_source_names_are_its_serialised_names() {
        for f in [FeatureSource::Instance, FeatureSource::Colour] {
            assert_eq!(serde_json::to_value(f).unwrap(), f.as_str());
        }
    }

    #[test]
    fn consensus_starts_from_the_clusters_before_the_merge_when_they_are_kept() {
        let (positions, features, view) = two_objects();
        let input = ClusterInput {
            positions: &positions,
            features: &features,
            feature_dim: 1,
            grad_norm: None,
        };
        let pieces: Vec<u32> = positions.iter().map(|p| u32::from(p[0] > 0.0)).collect();
        // The merge joined the two objects; the masks tell them apart.
        let merged = Clustering {
            labels: vec![0; positions.len()],
            unmerged: Some(pieces.clone()),
            ..Clustering::default()
        };
        let cfg = consensus::ConsensusConfig::default();
        let out =
            apply_consensus(&input, merged.clone(), std::slice::from_ref(&view), &cfg).unwrap();
        assert_eq!(out.clusters.len(), 2, "{:?}", out.labels);
        for (l, p) in out.labels.iter().zip(&pieces) {
            assert_eq!(l == &out.labels[0], p == &pieces[0]);
        }
        // Without the labels before the merge, consensus cannot undo it.
        let final_merge = Clustering {
            unmerged: None,
            ..merged
        };
        let out = apply_consensus(&input, final_merge, &[view], &cfg).unwrap();
        assert_eq!(out.clusters.len(), 1);
    }

    #[test]
    fn the_default_preset_keeps_the_clusters_before_the_merge_for_consensus() {
        let cfg = ClusterConfig::default();
        assert!(cfg.merge.enabled && !cfg.merge.before_consensus && cfg.consensus.enabled);
        // Two blobs of one feature value: whatever the merge does, the labels before it are kept.
        let positions: Vec<[f32; 3]> = (0..400)
            .map(|i| {
                let (j, side) = (i % 200, (i / 200) as f32);
                [
                    side * 3.0 + (j % 20) as f32 * 0.05,
                    (j / 20) as f32 * 0.05,
                    0.0,
                ]
            })
            .collect();
        let features: Vec<f32> = (0..400).map(|i| 1.0 + 0.01 * (i % 7) as f32).collect();
        let input = ClusterInput {
            positions: &positions,
            features: &features,
            feature_dim: 1,
            grad_norm: None,
        };
        let c = cluster(&input, &cfg).unwrap();
        let before = c
            .unmerged
            .as_ref()
            .expect("labels before the merge are kept");
        assert_eq!(before.len(), positions.len());
        let paper = cluster(&input, &ClusterConfig::paper()).unwrap();
        assert!(paper.unmerged.is_none(), "the paper's preset has no merge");
    }
}
