//! `gaussiangraph bench cluster --input scan`: clustering at scale on realistic features.
//!
//! The input is [`crate::eval::scan::room_scan`]: a `synth` room's depth maps back-projected
//! (about 70 % of the points on the floor and the walls), each point its object's unit
//! feature plus Gaussian noise of σ per dimension. For every size × σ × configuration, one JSON
//! row (`metric = "seconds_total"`, the clustering seconds) carries the per-stage seconds
//! (control and its parts, BIRCH and its global step, follow, refine, merge, consensus when
//! the views are given), the counts after each stage (BIRCH subclusters included), the
//! instance mIoU, ARI and purity against the points' true objects, the peak resident memory,
//! the thread count, the load average when the run began and the CPU seconds the run used
//! (on a shared machine the wall time grows with the load, the CPU time much less); speed and
//! quality side by side.
//!
//! `--views` runs the consensus stage over the scan's own cameras with exact depth and object
//! masks ([`crate::eval::scan::scan_views`]); its seconds exclude tracing the views, as the
//! job's exclude the depth renders. `--export DIR` writes each input (`points.npy`,
//! `features.npy`, `object.npy`) and its rows (`bench.json`) to `DIR/<input>/`, for
//! `scripts/compare_public_cluster.py`.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use super::{BenchRow, emit};
use crate::eval::scan::{ScanOptions, room_scan, scan_views};

use crate::cluster::{ClusterConfig, apply_consensus, cluster};

type BoxError = Box<dyn std::error::Error + Send + Sync>;

/// What to run.
#[derive(Debug, Clone)]
pub struct ScanBench {
    pub preset: String,
    pub seed: u64,
    pub sizes: Vec<usize>,
    pub sigmas: Vec<f32>,
    /// (name, config) per configuration.
    pub configs: Vec<(String, ClusterConfig)>,
    /// Runs per input and configuration.
    pub repeat: usize,
    /// Run the consensus stage over the scan's views.
    pub views: bool,
    pub export: Option<PathBuf>,
}

fn load_average() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/loadavg").ok()?;
    s.split_whitespace().next()?.parse().ok()
}

fn peak_rss_bytes() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace()
        .nth(1)?
        .parse::<f64>()
        .ok()
        .map(|k| k * 1024.0)
}

/// User + system CPU seconds of this process so far (from /proc/self/stat, in clock ticks of
/// 1/100 s).
fn cpu_seconds() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the command name (which is in parentheses and may hold spaces).
    let rest = &s[s.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = f.get(11)?.parse().ok()?;
    let stime: f64 = f.get(12)?.parse().ok()?;
    Some((utime + stime) / 100.0)
}

fn reset_peak() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

fn write_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<(), BoxError> {
    crate::splat::gradnorm::write_npy_f32(path, shape, data)?;
    Ok(())
}

/// Runs every size × σ × configuration and emits one row each.
pub fn run(b: &ScanBench) -> Result<(), BoxError> {
    if b.sizes.is_empty() || b.sizes.contains(&0) {
        return Err("--sizes: counts must be positive".into());
    }
    if b.sigmas.iter().any(|s| !(s.is_finite() && *s >= 0.0)) {
        return Err("--sigmas: noise levels must be non-negative numbers".into());
    }
    if b.repeat == 0 {
        return Err("--repeat must be at least 1".into());
    }
    let threads = rayon::current_num_threads();
    let adapter = format!("cpu x{threads}");
    for &n in &b.sizes {
        for &sigma in &b.sigmas {
            let t = Instant::now();
            let scan = room_scan(&ScanOptions::new(&b.preset, b.seed, n, sigma))?;
            let input_name = format!("{}_seed{}_n{n}_sigma{sigma}", b.preset, b.seed);
            eprintln!(
                "{input_name}: {n} points on {} objects ({:.1} % floor and walls) in {:.2} s",
                scan.n_objects,
                100.0 * scan.structure_fraction,
                t.elapsed().as_secs_f64()
            );
            let views = if b.views {
                let t = Instant::now();
                let cc = b
                    .configs
                    .first()
                    .map(|c| c.1.consensus.clone())
                    .unwrap_or_default();
                let v = scan_views(&scan, &cc);
                eprintln!(
                    "{} views traced in {:.2} s",
                    v.len(),
                    t.elapsed().as_secs_f64()
                );
                v
            } else {
                Vec::new()
            };
            let dir = match &b.export {
                Some(root) => {
                    let d = root.join(&input_name);
                    std::fs::create_dir_all(&d).map_err(|e| format!("{}: {e}", d.display()))?;
                    let flat: Vec<f32> = scan.positions.iter().flatten().copied().collect();
                    write_f32(&d.join("points.npy"), &[n, 3], &flat)?;
                    write_f32(
                        &d.join("features.npy"),
                        &[n, scan.feature_dim],
                        &scan.features,
                    )?;
                    let obj: Vec<f32> = scan.object.iter().map(|&o| o as f32).collect();
                    write_f32(&d.join("object.npy"), &[n], &obj)?;
                    Some(d)
                }
                None => None,
            };
            let mut lines = Vec::new();
            for (name, cfg) in &b.configs {
                for rep in 0..b.repeat {
                    let load = load_average();
                    reset_peak();
                    let cpu0 = cpu_seconds();
                    let input = scan.input();
                    let mut out = cluster(&input, cfg)?;
                    if b.views {
                        out = apply_consensus(&input, out, &views, &cfg.consensus)?;
                    }
                    let cpu = cpu_seconds().zip(cpu0).map(|(a, b)| a - b);
                    let peak = peak_rss_bytes();
                    let q =
                        crate::eval::metrics::instance_quality(&scan.object, &out.labels, None)?;
                    let ari =
                        crate::eval::metrics::adjusted_rand_index(&scan.object, &out.labels, None)?;
                    let s = &out.stats;
                    let mut row =
                        BenchRow::new("cluster", "seconds_total", s.seconds_total, "s", &adapter)
                            .with("input", "room_scan")
                            .with("preset", b.preset.as_str())
                            .with("seed", b.seed)
                            .with("n_gaussians", n)
                            .with("sigma", sigma as f64)
                            .with("config", name.as_str())
                            .with("rep", rep)
                            .with("threads", threads)
                            .with("seconds_control", s.seconds_stable + s.seconds_sample)
                            .with("seconds_voxel", s.seconds_voxel)
                            .with("seconds_neighbours", s.seconds_neighbours)
                            .with("seconds_normals", s.seconds_normals)
                            .with("seconds_fpfh", s.seconds_fpfh)
                            .with("seconds_birch", s.seconds_birch)
                            .with("seconds_birch_global", s.seconds_birch_global)
                            .with("seconds_follow", s.seconds_follow)
                            .with("seconds_refine", s.seconds_refine)
                            .with("seconds_merge", s.seconds_merge)
                            .with("seconds_merge_contacts", s.seconds_merge_contacts)
                            .with("seconds_consensus", s.seconds_consensus)
                            .with("n_voxels", s.n_voxels)
                            .with("n_control", s.n_control)
                            .with("n_subclusters", s.n_subclusters)
                            .with("n_birch_runs", s.n_birch_runs)
                            .with("birch_threshold", s.birch_threshold)
                            .with("n_initial_clusters", s.n_initial_clusters)
                            .with("n_follow_new", s.n_follow_new)
                            .with("n_follow_opened", s.n_follow_opened)
                            .with("n_after_follow", s.n_after_follow)
                            .with("n_after_refine", s.n_after_refine)
                            .with("n_after_merge", s.n_after_merge)
                            .with("consensus_views", s.consensus_views)
                            .with("n_clusters", out.clusters.len())
                            .with("n_objects", q.n_gt)
                            .with("instance_miou", q.miou)
                            .with("ari", ari)
                            .with("purity", q.purity)
                            .with("structure_fraction", scan.structure_fraction);
                    if let Some(l) = load {
                        row = row.with("load_average", l);
                    }
                    if let Some(p) = peak {
                        row = row.with("peak_rss_bytes", p);
                    }
                    if let Some(c) = cpu {
                        row = row.with("cpu_seconds", c);
                    }
                    emit(&row);
                    lines.push(serde_json::to_string(&row)?);
                }
            }
            if let Some(d) = dir {
                let path = d.join("bench.json");
                let mut f =
                    std::fs::File::create(&path).map_err(|e| format!("{}: {e}", path.display()))?;
                for l in &lines {
                    writeln!(f, "{l}").map_err(|e| format!("{}: {e}", path.display()))?;
                }
            }
        }
    }
    Ok(())
}
