//! `gaussiangraph bench cluster`: Control-Follow (FPFH and FPS control points) and the k-means
//! baseline on synthetic rooms of 100k and 1M Gaussians. Rows: seconds per stage, total
//! seconds, peak resident memory during the run, and instance mIoU / purity against the known
//! objects, each row carrying `n_gaussians` and `method`.
//!
//! Peak memory is the kernel's RSS high-water mark (`VmHWM` in /proc/self/status), reset
//! before each run by writing 5 to /proc/self/clear_refs, so each row's peak belongs to its own
//! run (it includes the input arrays, which are allocated before the reset).
//!
//! With `GG_CLUSTER_DEBUG` set, the per-object matches (size, matched cluster, IoU) go to
//! stderr.

use std::time::Instant;

use super::{BenchRow, emit};
use crate::cli::CliResult;

use crate::cluster::{ClusterConfig, Method, Sampling, cluster};
use crate::eval::synth::cloud::{FeatureNoise, room_cloud};

/// `gaussiangraph bench cluster`
#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// A run of a few seconds: 100k Gaussians only.
    #[arg(long)]
    pub quick: bool,
    /// Gaussian counts (default 100000,1000000; quick: 100000).
    #[arg(long, value_delimiter = ',')]
    pub sizes: Option<Vec<usize>>,
    /// Synthetic room preset the Gaussians are sampled on.
    #[arg(long, default_value = "room")]
    pub preset: String,
    /// Seed of the room, the sampling and the clustering.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Skip the k-means baseline.
    #[arg(long)]
    pub no_kmeans: bool,
    /// A TOML file with a `ClusterConfig` for the Control-Follow runs (sampling is still set
    /// per run).
    #[arg(long)]
    pub config: Option<std::path::PathBuf>,
    /// `surface` (points sampled on the room's surfaces, every object alike) or `scan` (the
    /// room's depth maps back-projected, per-object unit features + noise; see
    /// `cli::bench::cluster_scan`).
    #[arg(long, default_value = "surface")]
    pub input: String,
    /// Scan input: per-dimension feature noise levels (default 0.05,0.15,0.3).
    #[arg(long, value_delimiter = ',')]
    pub sigmas: Option<Vec<f32>>,
    /// Scan input: configurations to run, presets (`default`, `paper`, `public_code`) or
    /// `name=JSON` partial configs laid over the defaults (default: default).
    #[arg(long, value_delimiter = ';')]
    pub configs: Option<Vec<String>>,
    /// Scan input: runs per input and configuration.
    #[arg(long, default_value_t = 1)]
    pub repeat: usize,
    /// Scan input: run the consensus stage over the scan's views (exact depth and masks).
    #[arg(long)]
    pub views: bool,
    /// Scan input: write each input and its rows to DIR/<input>/ (for
    /// scripts/compare_public_cluster.py).
    #[arg(long)]
    pub export: Option<std::path::PathBuf>,
}

/// `--configs` entries: a preset name, or `name=JSON` laid over the defaults.
fn scan_configs(
    list: &[String],
    base: &ClusterConfig,
    seed: u64,
) -> Result<Vec<(String, ClusterConfig)>, String> {
    list.iter()
        .map(|e| {
            let (name, cfg) = match e.split_once('=') {
                Some((name, json)) => {
                    let v: serde_json::Value = serde_json::from_str(json)
                        .map_err(|err| format!("--configs {name}: {err}"))?;
                    let cfg = crate::cluster::cloud::merge_config(base, &v)
                        .map_err(|err| format!("--configs {name}: {err}"))?;
                    (name.to_string(), cfg)
                }
                None => {
                    let p: crate::cluster::ClusterPreset =
                        serde_json::from_value(e.as_str().into())
                            .map_err(|err| format!("--configs {e}: {err}"))?;
                    (e.clone(), p.config())
                }
            };
            Ok((name, ClusterConfig { seed, ..cfg }))
        })
        .collect()
}

fn status_kib(key: &str) -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with(key))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

fn reset_peak() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

pub fn bench(args: BenchArgs) -> CliResult {
    let sizes = args.sizes.clone().unwrap_or(if args.quick {
        vec![100_000]
    } else {
        vec![100_000, 1_000_000]
    });
    let base: ClusterConfig = match &args.config {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
            toml::from_str(&text).map_err(|e| format!("{}: {e}", p.display()))?
        }
        None => ClusterConfig::default(),
    };
    if args.input == "scan" {
        let configs = scan_configs(
            args.configs.as_deref().unwrap_or(&["default".to_string()]),
            &base,
            args.seed,
        )?;
        let sizes = args.sizes.clone().unwrap_or(if args.quick {
            vec![100_000]
        } else {
            vec![100_000, 1_000_000, 3_000_000]
        });
        return super::cluster_scan::run(&super::cluster_scan::ScanBench {
            preset: args.preset.clone(),
            seed: args.seed,
            sizes,
            sigmas: args.sigmas.clone().unwrap_or(vec![0.05, 0.15, 0.3]),
            configs,
            repeat: args.repeat,
            views: args.views,
            export: args.export.clone(),
        });
    }
    if args.input != "surface" {
        return Err(format!("--input {}: expected surface or scan", args.input).into());
    }
    let threads = rayon::current_num_threads();
    let adapter = format!("cpu x{threads}");
    eprintln!("cluster bench on {adapter}, preset {}", args.preset);
    let mut runs: Vec<(&str, ClusterConfig)> = vec![
        (
            "control_follow_fpfh",
            ClusterConfig {
                method: Method::ControlFollow,
                sampling: Sampling::Fpfh,
                seed: args.seed,
                ..base.clone()
            },
        ),
        (
            "control_follow_fps",
            ClusterConfig {
                method: Method::ControlFollow,
                sampling: Sampling::Fps,
                seed: args.seed,
                ..base.clone()
            },
        ),
    ];
    if !args.no_kmeans {
        runs.push((
            "kmeans",
            ClusterConfig {
                method: Method::Kmeans,
                seed: args.seed,
                ..base.clone()
            },
        ));
    }
    for n in sizes {
        if n == 0 {
            return Err("--sizes: counts must be positive".into());
        }
        let t = Instant::now();
        let cloud = room_cloud(&args.preset, n, args.seed, &FeatureNoise::default())?;
        eprintln!(
            "{n} Gaussians on {} objects sampled in {:.2} s",
            cloud.n_objects,
            t.elapsed().as_secs_f64()
        );
        for (name, cfg) in &runs {
            let peak_ok = reset_peak();
            let out = cluster(&cloud.input(), cfg)?;
            let peak = status_kib("VmHWM:").map(|k| k as f64 * 1024.0);
            let q = crate::eval::metrics::instance_quality(&cloud.object, &out.labels, None)?;
            let s = &out.stats;
            if std::env::var_os("GG_CLUSTER_DEBUG").is_some() {
                for (g, m, iou) in &q.matches {
                    let size = cloud.object.iter().filter(|&&o| o == *g).count();
                    eprintln!("  object {g}: {size} Gaussians, cluster {m:?}, IoU {iou:.3}");
                }
            }
            let row = |metric: &str, v: f64, unit: &str| {
                BenchRow::new("cluster", metric, v, unit, &adapter)
                    .with("n_gaussians", n)
                    .with("method", *name)
                    .with("preset", args.preset.as_str())
                    .with("threads", threads)
            };
            emit(
                &row("seconds_total", s.seconds_total, "s")
                    .with("n_clusters", out.clusters.len())
                    .with("n_objects", q.n_gt),
            );
            let stages: &[(&str, f64)] = if cfg.method == Method::Kmeans {
                &[("seconds_kmeans", s.seconds_kmeans)]
            } else {
                &[
                    ("seconds_stable", s.seconds_stable),
                    ("seconds_sample", s.seconds_sample),
                    ("seconds_birch", s.seconds_birch),
                    ("seconds_follow", s.seconds_follow),
                    ("seconds_refine", s.seconds_refine),
                ]
            };
            for &(m, v) in stages {
                emit(&row(m, v, "s"));
            }
            if let Some(p) = peak {
                emit(&row("peak_rss_bytes", p, "B").with("peak_reset", peak_ok));
            }
            emit(
                &row("instance_miou", q.miou, "1")
                    .with("purity", q.purity)
                    .with("n_clusters", q.n_pred)
                    .with("n_objects", q.n_gt),
            );
            if cfg.method == Method::ControlFollow {
                emit(
                    &row("counts", s.n_control as f64, "control points")
                        .with("n_stable", s.n_stable)
                        .with("n_subclusters", s.n_subclusters)
                        .with("n_birch_runs", s.n_birch_runs)
                        .with("birch_threshold", s.birch_threshold)
                        .with("n_initial_clusters", s.n_initial_clusters)
                        .with("n_follow_new", s.n_follow_new)
                        .with("n_after_follow", s.n_after_follow)
                        .with("n_after_refine", s.n_after_refine)
                        .with("birch_threshold", s.birch_threshold as f64)
                        .with("feature_weight", s.feature_weight as f64),
                );
            }
        }
    }
    Ok(())
}
