//! `gaussiangraph demo`: the whole product on a generated room, end to end through REST.
//!
//! Generates the synthetic `room` preset (smaller than the preset's 320×240 × 60 views by
//! default, so the demo fits in a few minutes on a 2-core CPU with lavapipe), starts a daemon
//! in-process on 127.0.0.1:0 (or talks to `--url`), uploads the room, runs the pipeline
//! (ingest → perceive with the oracle → reconstruct with instance features → cluster → graph)
//! following its event stream with one progress bar per stage, then asks segmentation and
//! grounding queries taken from the room's ground truth, prints each answer and whether it is
//! right, the scene-graph summary and the evaluation table (segmentation mIoU, grounding
//! A@0.1 / A@0.25, scored with [`crate::eval`]), and writes PNG renders to `--out`.
//!
//! The query code in the daemon never sees the ground truth: the demo keeps the generator's
//! folder on the client side and scores the daemon's answers with it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use base64::Engine;
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use serde_json::{Value, json};

use super::{BoxError, CliResult, runtime};
use crate::api::client::Client;
use crate::eval::ablation::{UNLABELLED, label_gaussians};
use crate::eval::queries::{
    GroundingOutcome, KS, QueryRow, SegmentOutcome, SegmentQuery, grounding_rows,
    segmentation_queries, segmentation_rows,
};
use crate::eval::synth::gt::GroundTruth;
use crate::graph::{GraphBox, SceneFrame};

const STAGES: [&str; 5] = ["ingest", "perceive", "reconstruct", "cluster", "graph"];

/// `gaussiangraph demo [--url URL] [--out DIR] [--seed N] [--width W --height H --views V]
/// [--iterations N]`
#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// A running daemon's REST address; without it a daemon is started in-process on
    /// 127.0.0.1:0 with the embedded defaults (and MiniLM from GG_MODEL_DIR).
    #[arg(long)]
    pub url: Option<String>,
    /// Bearer token for `--url`, when the daemon has auth.tokens set.
    #[arg(long, env = "GG_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Data directory of the in-process daemon (default: a temporary one, removed at the end).
    #[arg(long)]
    pub data_dir: Option<PathBuf>,
    /// Folder for the PNG renders (created; files of the same names are replaced).
    #[arg(long, default_value = "demo-out")]
    pub out: PathBuf,
    /// Seed of the generated room.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Image width of the generated views.
    #[arg(long, default_value_t = 128)]
    pub width: u32,
    /// Image height of the generated views.
    #[arg(long, default_value_t = 96)]
    pub height: u32,
    /// Number of generated views.
    #[arg(long, default_value_t = 20)]
    pub views: usize,
    /// Reconstruct iterations (RGB and instance features).
    #[arg(long, default_value_t = 600)]
    pub iterations: u32,
    /// How many segmentation and how many grounding answers to print and render (the
    /// evaluation table is over all of the room's queries).
    #[arg(long, default_value_t = 5)]
    pub show: usize,
    /// Model cache with minilm/ (default: $GG_MODEL_DIR, else ~/.cache/gaussiangraph/models).
    #[arg(long)]
    pub model_dir: Option<PathBuf>,
}

pub fn demo(a: DemoArgs) -> CliResult {
    let t0 = Instant::now();
    let work = tempfile::tempdir()?;
    let room = work.path().join("room");
    std::fs::create_dir_all(&a.out)?;
    let out = a.out.canonicalize()?;

    // 1. The room.
    let spin = spinner("synth");
    let mut opts = crate::eval::synth::SynthOptions::new("room", a.seed, &room)?;
    opts.preset.width = a.width;
    opts.preset.height = a.height;
    opts.preset.views = a.views;
    let synth = crate::eval::synth::synthesize(&opts)?;
    spin.finish_and_clear();
    let gt = synth.gt;
    eprintln!(
        "room seed {}: {} objects, {} expressions, {} views at {}x{} ({:.1} s)",
        a.seed,
        gt.objects.len(),
        gt.expressions.len(),
        synth.views.len(),
        a.width,
        a.height,
        t0.elapsed().as_secs_f64()
    );

    // 2. The text encoder (the oracle embeds its texts with it, segmentation needs it).
    let minilm = find_minilm(a.model_dir.as_deref());
    if a.url.is_none() && minilm.is_none() {
        eprintln!(
            "MiniLM is missing: the in-process daemon needs [perceive.text] for the oracle \
             perception and for segmentation. Run `scripts/setup_models.sh` and \
             `source $GG_MODEL_DIR/env.sh` (ORT_DYLIB_PATH must name libonnxruntime), or pass \
             --url to a daemon that has it. Continuing: segmentation is left out and the \
             pipeline's perceive stage will say what it lacks."
        );
    }

    runtime()?.block_on(async move {
        let (daemon, base, _data_guard) = match &a.url {
            Some(u) => (None, u.clone(), None),
            None => {
                let (d, guard) = start_daemon(a.data_dir.clone(), minilm.as_deref()).await?;
                let base = format!("http://{}", d.http_addr);
                eprintln!("daemon started in-process at {base}");
                (Some(d), base, guard)
            }
        };
        let client = Client::new(&base, a.token.clone());
        let result = run_demo(
            &client,
            &a,
            &room,
            &gt,
            &out,
            minilm.is_some() || a.url.is_some(),
        )
        .await;
        if let Some(d) = daemon {
            d.shutdown().await;
        }
        result?;
        println!(
            "\nrenders: {}\ndemo finished in {:.1} s",
            out.display(),
            t0.elapsed().as_secs_f64()
        );
        Ok::<(), BoxError>(())
    })?;
    drop(work);
    Ok(())
}

fn spinner(what: &str) -> ProgressBar {
    let p = ProgressBar::new_spinner();
    p.set_message(what.to_string());
    p.enable_steady_tick(std::time::Duration::from_millis(200));
    p
}

/// `(minilm/model.onnx, minilm/tokenizer.json)` when they and ONNX Runtime are there.
fn find_minilm(dir: Option<&Path>) -> Option<PathBuf> {
    let dir = match dir {
        Some(d) => d.to_path_buf(),
        None => match std::env::var_os("GG_MODEL_DIR") {
            Some(d) => PathBuf::from(d),
            None => PathBuf::from(std::env::var_os("HOME")?).join(".cache/gaussiangraph/models"),
        },
    };
    let ort = std::env::var_os("ORT_DYLIB_PATH")
        .map(|p| PathBuf::from(p).is_file())
        .unwrap_or(false);
    let ok = ort
        && dir.join("minilm/model.onnx").is_file()
        && dir.join("minilm/tokenizer.json").is_file();
    ok.then_some(dir)
}

async fn start_daemon(
    data_dir: Option<PathBuf>,
    minilm: Option<&Path>,
) -> Result<(crate::api::server::Daemon, Option<tempfile::TempDir>), BoxError> {
    let (dir, guard) = match data_dir {
        Some(d) => (d, None),
        None => {
            let t = tempfile::tempdir()?;
            (t.path().join("data"), Some(t))
        }
    };
    let overrides = crate::config::Overrides {
        http_addr: Some("127.0.0.1:0".parse()?),
        grpc_addr: Some("127.0.0.1:0".parse()?),
        data_dir: Some(dir),
        workers: Some(1),
    };
    let mut s = crate::config::Settings::load(None, &overrides)?;
    if let Some(m) = minilm {
        s.perceive.text = Some(crate::perceive::config::TextModelConfig {
            model: m.join("minilm/model.onnx"),
            tokenizer: m.join("minilm/tokenizer.json"),
            max_len: 128,
        });
    }
    let d = crate::api::server::Daemon::start(s).await?;
    Ok((d, guard))
}

/// The whole room folder (images, poses and the ground truth the oracle reads) as a tar.
fn tar_room(dir: &Path) -> std::io::Result<Vec<u8>> {
    let mut b = tar::Builder::new(Vec::new());
    b.append_dir_all(".", dir)?;
    b.into_inner()
}

async fn run_demo(
    client: &Client,
    a: &DemoArgs,
    room: &Path,
    gt: &GroundTruth,
    out: &Path,
    text: bool,
) -> CliResult {
    // 3. Upload.
    let t = Instant::now();
    let spin = spinner("upload");
    let tar = tar_room(room)?;
    let mb = tar.len() as f64 / 1e6;
    let body = client
        .bytes(
            client
                .req(reqwest::Method::POST, "/v1/scenes")
                .query(&[("ingest", "false")])
                .header("content-type", "application/x-tar")
                .body(tar),
        )
        .await?;
    spin.finish_and_clear();
    let up: Value = serde_json::from_slice(&body)?;
    let scene = up["scene"]["id"]
        .as_str()
        .ok_or("the upload's answer has no scene.id")?
        .to_string();
    eprintln!(
        "uploaded {mb:.1} MB as scene {scene} ({:.1} s)",
        t.elapsed().as_secs_f64()
    );

    // 4. The pipeline.
    let params = json!({
        "perceive": {"source": "oracle"},
        "reconstruct": {"iterations": a.iterations, "sh_degree": 0,
                        "checkpoint_interval": a.iterations.max(1)},
        // The ablation's best chain on `room` (`eval::pipeline::chain_clustering`): the public
        // code's settings with the consensus stage.
        "cluster": {"preset": "public_code", "consensus": {"enabled": true}, "seed": a.seed},
        "graph": {},
    });
    let created = client
        .post_json(&format!("/v1/scenes/{scene}/pipeline"), &params)
        .await?;
    let pid = created["id"]
        .as_str()
        .ok_or_else(|| format!("the pipeline's answer has no id: {created}"))?
        .to_string();
    let t = Instant::now();
    // The bars (or, without a terminal, one line per stage) already say how each stage ended,
    // with its skip reason or error: no second summary here.
    follow_pipeline(client, &pid).await?;
    let p = client.get(&format!("/v1/pipelines/{pid}")).await?;
    if p["state"] != "succeeded" {
        return Err(format!(
            "pipeline {pid} ended {}: {}",
            p["state"],
            p["error"].as_str().unwrap_or("no error given")
        )
        .into());
    }
    eprintln!(
        "pipeline {pid} succeeded ({:.1} s)",
        t.elapsed().as_secs_f64()
    );

    // 5. What the daemon built, and each Gaussian's GT object (client side).
    let graph = client.get(&format!("/v1/scenes/{scene}/graph")).await?;
    let frame: SceneFrame = serde_json::from_value(graph["frame"].clone())?;
    let ply = client
        .bytes(client.req(
            reqwest::Method::GET,
            &format!("/v1/scenes/{scene}/gaussians"),
        ))
        .await?;
    let cloud = crate::scene::read_ply(&ply, "gaussians.ply")?;
    let gt_pts = crate::eval::labels::load_label_ply(&room.join("gt_points.ply"))?;
    let gt_inst = gt_pts
        .instances
        .clone()
        .ok_or("gt_points.ply has no instance ids")?;
    let gaussian_gt = label_gaussians(&cloud.positions, &gt_pts.positions, &gt_inst, 0.1);
    print_graph_summary(&graph, gt);
    let node_views = best_views(&graph);

    // 6. Renders of the scene. The answers below often share a view: each (view, highlight)
    // is rendered once.
    let mut renders = RenderCache::default();
    let n_views = a.views.max(1);
    let scene_views: Vec<usize> = [0, n_views / 3, 2 * n_views / 3]
        .into_iter()
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    for v in &scene_views {
        let png = renders.get(client, &scene, &format!("view={v}")).await?;
        std::fs::write(out.join(format!("scene_view{v:02}.png")), &png)?;
    }

    // 7. Segmentation.
    let mut seg_outcomes: Vec<SegmentOutcome> = Vec::new();
    if text {
        println!("\n## Segmentation (selected nodes; IoU over Gaussians against the GT objects)\n");
        let queries = segmentation_queries(gt);
        let shown = shown_segment_queries(&queries, a.show);
        for (i, q) in queries.iter().enumerate() {
            let show = shown.contains(&i);
            let view = pick_view(
                &node_views,
                &clusters_of(q, &gaussian_gt, &cloud.cluster_ids),
            );
            let mut body = json!({"text": q.text});
            if show {
                body["render"] = json!({"view": view});
            }
            let r = client
                .post_json(&format!("/v1/scenes/{scene}/segment"), &body)
                .await?;
            let selected: Vec<u32> = r["selected"]
                .as_array()
                .into_iter()
                .flatten()
                .filter_map(|v| v.as_u64().map(|x| x as u32))
                .collect();
            let pred: Vec<bool> = cloud
                .cluster_ids
                .iter()
                .map(|c| selected.contains(c))
                .collect();
            let truth: Vec<bool> = gaussian_gt.iter().map(|o| q.objects.contains(o)).collect();
            let iou = crate::eval::metrics::mask_iou(&pred, &truth);
            if show {
                let labels: Vec<String> =
                    selected.iter().map(|id| node_label(&graph, *id)).collect();
                println!(
                    "{:<28} -> {:<40} IoU {iou:.2} {}",
                    format!("{:?}", q.text),
                    if labels.is_empty() {
                        "nothing".to_string()
                    } else {
                        labels.join(", ")
                    },
                    if iou >= 0.5 { "right" } else { "WRONG" }
                );
                if let Some(m) = r["mask"]["png_base64"].as_str() {
                    let mask = base64::engine::general_purpose::STANDARD.decode(m)?;
                    let scene_png = renders.get(client, &scene, &format!("view={view}")).await?;
                    let name = format!("segment_{:02}_{}.png", i, slug(&q.text));
                    write_highlight(&out.join(&name), &scene_png, &mask, [255, 60, 40])?;
                }
            }
            seg_outcomes.push(SegmentOutcome {
                text: q.text.clone(),
                query_type: q.query_type.clone(),
                objects: q.objects.clone(),
                selected,
                iou,
            });
        }
    } else {
        println!(
            "\n## Segmentation: left out — no MiniLM text encoder (run scripts/setup_models.sh)"
        );
    }

    // 8. Grounding (the spatial reasoner unless the daemon has an LLM).
    println!(
        "\n## Grounding (answered node; right when its box has IoU >= 0.25 with the target's)\n"
    );
    let shown = shown_expressions(gt, a.show);
    let mut ground_outcomes: Vec<GroundingOutcome> = Vec::new();
    for (i, e) in gt.expressions.iter().enumerate() {
        let r = client
            .post_json(
                &format!("/v1/scenes/{scene}/ground"),
                &json!({"text": e.utterance}),
            )
            .await?;
        let node: Option<(u32, GraphBox)> = if r["node"].is_object() {
            Some((
                r["node"]["id"].as_u64().unwrap_or(0) as u32,
                serde_json::from_value(r["node"]["box"].clone())?,
            ))
        } else {
            None
        };
        let path: crate::query::GroundPath =
            serde_json::from_value(r["path"].clone()).unwrap_or(crate::query::GroundPath::Spatial);
        let o = crate::eval::queries::outcome(&frame, gt, e, node, path);
        let iou = o.iou;
        if shown.contains(&i) {
            println!(
                "{:<52} -> {:<24} IoU {iou:.2} {}",
                format!("{:?}", e.utterance),
                node.map(|(id, _)| node_label(&graph, id))
                    .unwrap_or_else(|| "nothing".into()),
                if iou >= 0.25 { "right" } else { "WRONG" }
            );
            if let Some((id, _)) = node {
                let view = pick_view(&node_views, &[id]);
                let scene_png = renders.get(client, &scene, &format!("view={view}")).await?;
                let only = renders
                    .get(client, &scene, &format!("view={view}&cluster={id}"))
                    .await?;
                let name = format!("ground_{:02}_{}.png", i, slug(&e.utterance));
                write_highlight(&out.join(&name), &scene_png, &only, [40, 220, 80])?;
            }
        }
        ground_outcomes.push(o);
    }

    eprintln!(
        "{} renders from the daemon for the PNGs in {}",
        renders.fetched(),
        out.display()
    );

    // 9. The evaluation table.
    print_evaluation(&seg_outcomes, &ground_outcomes);
    Ok(())
}

/// Which of the queries to print and render: alternating kinds, `n` in all.
fn shown_segment_queries(qs: &[SegmentQuery], n: usize) -> Vec<usize> {
    let mut by: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
    for (i, q) in qs.iter().enumerate() {
        by.entry(q.query_type.as_str()).or_default().push(i);
    }
    round_robin(by.into_values().collect(), n)
}

/// Which expressions to print and render: alternating reference types, `n` in all.
fn shown_expressions(gt: &GroundTruth, n: usize) -> Vec<usize> {
    let mut by: BTreeMap<String, Vec<usize>> = BTreeMap::new();
    for (i, e) in gt.expressions.iter().enumerate() {
        by.entry(crate::eval::queries::rt_name(e))
            .or_default()
            .push(i);
    }
    round_robin(by.into_values().collect(), n)
}

fn round_robin(groups: Vec<Vec<usize>>, n: usize) -> Vec<usize> {
    let mut out = Vec::new();
    let mut k = 0;
    while out.len() < n && groups.iter().any(|g| g.len() > k) {
        for g in &groups {
            if let Some(&i) = g.get(k)
                && out.len() < n
            {
                out.push(i);
            }
        }
        k += 1;
    }
    out.sort_unstable();
    out
}

/// The clusters most of whose Gaussians belong to the query's GT objects (to choose a view
/// that shows them).
fn clusters_of(q: &SegmentQuery, gaussian_gt: &[u32], cluster_ids: &[u32]) -> Vec<u32> {
    let mut n: BTreeMap<u32, (usize, usize)> = BTreeMap::new();
    for (&c, &o) in cluster_ids.iter().zip(gaussian_gt) {
        let e = n.entry(c).or_default();
        e.1 += 1;
        if o != UNLABELLED && q.objects.contains(&o) {
            e.0 += 1;
        }
    }
    n.into_iter()
        .filter(|(_, (hit, all))| 2 * hit > *all)
        .map(|(c, _)| c)
        .collect()
}

/// For every node, its views with their association IoU.
fn best_views(graph: &Value) -> BTreeMap<u32, Vec<(u32, f64)>> {
    let mut out = BTreeMap::new();
    for n in graph["nodes"].as_array().into_iter().flatten() {
        let id = n["id"].as_u64().unwrap_or(0) as u32;
        let views = n["views"]
            .as_array()
            .into_iter()
            .flatten()
            .map(|v| {
                (
                    v["view"].as_u64().unwrap_or(0) as u32,
                    v["iou"].as_f64().unwrap_or(0.0),
                )
            })
            .collect();
        out.insert(id, views);
    }
    out
}

/// The view where the nodes together are best seen (sum of association IoU); view 0 if none.
fn pick_view(views: &BTreeMap<u32, Vec<(u32, f64)>>, nodes: &[u32]) -> u32 {
    let mut score: BTreeMap<u32, f64> = BTreeMap::new();
    for n in nodes {
        for (v, iou) in views.get(n).into_iter().flatten() {
            *score.entry(*v).or_default() += iou;
        }
    }
    score
        .into_iter()
        .max_by(|a, b| a.1.total_cmp(&b.1).then(b.0.cmp(&a.0)))
        .map(|(v, _)| v)
        .unwrap_or(0)
}

fn node_label(graph: &Value, id: u32) -> String {
    let label = graph["nodes"]
        .as_array()
        .into_iter()
        .flatten()
        .find(|n| n["id"].as_u64() == Some(id as u64))
        .and_then(|n| n["label"].as_str())
        .unwrap_or("unlabelled");
    format!("{label}#{id}")
}

fn slug(s: &str) -> String {
    let mut out = String::new();
    for c in s.chars() {
        if c.is_ascii_alphanumeric() {
            out.push(c.to_ascii_lowercase());
        } else if !out.ends_with('_') {
            out.push('_');
        }
        if out.len() >= 40 {
            break;
        }
    }
    out.trim_matches('_').to_string()
}

/// The daemon's renders by their query (`view=3`, `view=3&cluster=7`): each is fetched once.
#[derive(Default)]
struct RenderCache {
    pngs: BTreeMap<String, Vec<u8>>,
}

impl RenderCache {
    /// Renders fetched from the daemon so far (one per distinct query).
    fn fetched(&self) -> usize {
        self.pngs.len()
    }

    /// The render of `scene` for the query `q`, fetched from the daemon the first time.
    async fn get(&mut self, client: &Client, scene: &str, q: &str) -> Result<Vec<u8>, BoxError> {
        self.get_with(q, || render(client, scene, q)).await
    }

    /// The PNG cached under `q`, or what `fetch` gives (then cached).
    async fn get_with<F: std::future::Future<Output = Result<Vec<u8>, BoxError>>>(
        &mut self,
        q: &str,
        fetch: impl FnOnce() -> F,
    ) -> Result<Vec<u8>, BoxError> {
        if let Some(png) = self.pngs.get(q) {
            return Ok(png.clone());
        }
        let png = fetch().await?;
        self.pngs.insert(q.to_string(), png.clone());
        Ok(png)
    }
}

async fn render(client: &Client, scene: &str, q: &str) -> Result<Vec<u8>, BoxError> {
    client
        .bytes(client.req(
            reqwest::Method::GET,
            &format!("/v1/scenes/{scene}/render?{q}&background=1,1,1"),
        ))
        .await
}

/// The scene render with the highlighted pixels (`mask`: grey 255 or alpha ≥ ½) tinted in
/// `colour` and the rest dimmed; `mask` of another size is scaled to the scene's.
fn write_highlight(path: &Path, scene: &[u8], mask: &[u8], colour: [u8; 3]) -> CliResult {
    let base = image::load_from_memory(scene)?.to_rgb8();
    let m = image::load_from_memory(mask)?;
    let m = if m.color().has_alpha() {
        let a = m.to_rgba8();
        image::GrayImage::from_fn(a.width(), a.height(), |x, y| {
            image::Luma([a.get_pixel(x, y)[3]])
        })
    } else {
        m.to_luma8()
    };
    let m = if m.dimensions() != base.dimensions() {
        image::imageops::resize(
            &m,
            base.width(),
            base.height(),
            image::imageops::FilterType::Nearest,
        )
    } else {
        m
    };
    let mut img = base;
    for (x, y, p) in img.enumerate_pixels_mut() {
        let on = m.get_pixel(x, y)[0] >= 128;
        for (c, tint) in p.0.iter_mut().zip(colour) {
            let v = *c as f32;
            *c = if on {
                (0.45 * v + 0.55 * tint as f32) as u8
            } else {
                (0.55 * v) as u8
            };
        }
    }
    img.save(path)?;
    Ok(())
}

/// Follows the pipeline's events with a bar per stage until it ends.
async fn follow_pipeline(client: &Client, pid: &str) -> CliResult {
    use std::io::IsTerminal;
    // Without a terminal the bars are hidden; a line per finished stage says it instead.
    let lines = !std::io::stderr().is_terminal();
    let started = Instant::now();
    let multi = MultiProgress::new();
    let style = ProgressStyle::with_template(
        "{prefix:>12} [{bar:30}] {percent:>3}% {elapsed:>4} {wide_msg}",
    )?
    .progress_chars("=> ");
    let bars: BTreeMap<&str, ProgressBar> = STAGES
        .iter()
        .map(|s| {
            let b = multi.add(ProgressBar::new(1000));
            b.set_style(style.clone());
            b.set_prefix(s.to_string());
            b.set_message("pending");
            (*s, b)
        })
        .collect();
    client
        .watch_pipeline_until(pid, |e| {
            let Some(b) = e["stage"].as_str().and_then(|s| bars.get(s)) else {
                return true;
            };
            if let Some(p) = e["progress"].as_f64() {
                b.set_position((p.clamp(0.0, 1.0) * 1000.0) as u64);
            }
            let state = e["state"].as_str().unwrap_or("");
            let msg = e["message"].as_str().unwrap_or("");
            match state {
                "succeeded" | "skipped" | "failed" | "cancelled" if e["source"] == "pipeline" => {
                    if state != "failed" && state != "cancelled" {
                        b.set_position(1000);
                    }
                    b.finish_with_message(format!("{state} {msg}"));
                    if lines {
                        eprintln!(
                            "  [{:>6.1} s] {:<12} {state} {msg}",
                            started.elapsed().as_secs_f64(),
                            e["stage"].as_str().unwrap_or("")
                        );
                    }
                }
                _ => b.set_message(if msg.is_empty() {
                    state.to_string()
                } else {
                    msg.to_string()
                }),
            }
            true
        })
        .await?;
    for b in bars.values() {
        if !b.is_finished() {
            b.abandon();
        }
    }
    Ok(())
}

/// Nodes by label and edge counts, as the daemon's graph says.
fn print_graph_summary(graph: &Value, gt: &GroundTruth) {
    let nodes = graph["nodes"].as_array().cloned().unwrap_or_default();
    let edges = graph["edges"].as_array().cloned().unwrap_or_default();
    let mut by: BTreeMap<String, usize> = BTreeMap::new();
    for n in &nodes {
        *by.entry(n["label"].as_str().unwrap_or("(unlabelled)").to_string())
            .or_default() += 1;
    }
    let mut gt_by: BTreeMap<String, usize> = BTreeMap::new();
    for o in &gt.objects {
        if o.kind != crate::eval::synth::scene::ObjectKind::Structure {
            *gt_by.entry(o.category.clone()).or_default() += 1;
        }
    }
    let kept = edges.iter().filter(|e| e["kept"] == true).count();
    let mut preds: BTreeMap<String, usize> = BTreeMap::new();
    for e in edges.iter().filter(|e| e["kept"] == true) {
        *preds
            .entry(e["predicate"].as_str().unwrap_or("?").to_string())
            .or_default() += 1;
    }
    println!("## Scene graph\n");
    println!(
        "{} nodes, {} edges ({} kept, {} dropped by the 3D corrections)\n",
        nodes.len(),
        edges.len(),
        kept,
        edges.len() - kept
    );
    println!("| label | nodes | GT objects |\n| --- | ---: | ---: |");
    let mut labels: Vec<&String> = by.keys().chain(gt_by.keys()).collect();
    labels.sort();
    labels.dedup();
    for l in labels {
        println!(
            "| {l} | {} | {} |",
            by.get(l).copied().unwrap_or(0),
            gt_by.get(l).copied().unwrap_or(0)
        );
    }
    let p: Vec<String> = preds.iter().map(|(k, v)| format!("{k} {v}")).collect();
    println!("\nkept edges by predicate: {}", p.join(", "));
}

fn print_evaluation(seg: &[SegmentOutcome], ground: &[GroundingOutcome]) {
    println!("\n## Evaluation against ground truth\n");
    println!("| metric | over | value | n |\n| --- | --- | ---: | ---: |");
    let row = |r: &QueryRow, over: &str| {
        println!("| {} | {over} | {:.3} | {} |", r.metric, r.value, r.n);
    };
    if !seg.is_empty() {
        for r in segmentation_rows(seg) {
            row(&r, r.query_type.as_deref().unwrap_or(""));
        }
        let all = seg.iter().map(|o| o.iou).sum::<f64>() / seg.len() as f64;
        println!("| segmentation_miou | all | {all:.3} | {} |", seg.len());
    }
    let path = ground
        .first()
        .map(|o| match o.path {
            crate::query::GroundPath::Llm => "llm",
            crate::query::GroundPath::Spatial => "spatial",
        })
        .unwrap_or("spatial");
    for r in grounding_rows(ground, path)
        .iter()
        .filter(|r| r.reference_type.is_none())
    {
        row(
            r,
            &format!("{} {}", path, r.difficulty.as_deref().unwrap_or("")),
        );
    }
    for k in KS {
        let hits = ground.iter().filter(|o| o.iou >= k).count();
        println!(
            "| A@{k} | {path} all | {:.3} | {} |",
            if ground.is_empty() {
                0.0
            } else {
                hits as f64 / ground.len() as f64
            },
            ground.len()
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn render_cache_fetches_each_query_once() {
        let mut cache = RenderCache::default();
        let mut calls = Vec::new();
        for q in ["view=1", "view=2", "view=1", "view=1&cluster=4", "view=2"] {
            let png = cache
                .get_with(q, || {
                    calls.push(q.to_string());
                    async move { Ok(q.as_bytes().to_vec()) }
                })
                .await
                .unwrap();
            assert_eq!(png, q.as_bytes(), "{q}");
        }
        assert_eq!(calls, ["view=1", "view=2", "view=1&cluster=4"]);
        assert_eq!(cache.fetched(), 3);
    }
}
