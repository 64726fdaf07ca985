//! The `reconstruct` and `perceive` jobs and the render endpoint end to end: a real daemon
//! (SQLite in a temp dir, servers on 127.0.0.1:0, a real wgpu device — lavapipe here), the
//! synthetic `tiny` scene uploaded as a tar, a real HTTP client.
//!
//! GPU tests skip loudly when no adapter exists (and fail under `CI=true`); the oracle test
//! needs the real MiniLM text encoder (`scripts/setup_models.sh`).

mod common;

use std::path::Path;

use common::{TestDaemon, get_json, have_gpu, start_in, submit, tiny_tar, upload_tiny};

/// Runs a job to its end; returns (final job record, events seen).
async fn run_job(
    d: &TestDaemon,
    scene: &str,
    kind: &str,
    params: serde_json::Value,
) -> (serde_json::Value, Vec<serde_json::Value>) {
    let (status, job) = submit(&d.http, &d.base, scene, kind, params).await;
    assert_eq!(status, 201, "{job}");
    let id = job["id"].as_str().unwrap().to_string();
    let events = d.events(&id).await;
    (
        get_json(&d.http, d.url(&format!("/v1/jobs/{id}"))).await,
        events,
    )
}

/// How far the reconstruct job's fits must clear the mean-colour image (see
/// [`mean_colour_psnr`]). Measured (400 iterations, SH 1, tiny seed 3): the held-out view
/// 17.9 dB against 13.8 dB for its mean colour (+4.1), training view 1 26.6 dB against 13.0 dB
/// (+13.5). The held-out margin is about half the measured one (one view, a few hundred
/// iterations: it moves between runs); a fit of the training views that learned nothing of the
/// scene's layout stays within a few dB of the mean colour.
const HELD_OUT_MARGIN_DB: f64 = 2.0;
const TRAIN_VIEW_MARGIN_DB: f64 = 8.0;

fn psnr_rgb(a: &image::RgbaImage, b: &image::RgbImage) -> f64 {
    assert_eq!(a.dimensions(), b.dimensions());
    let mut se = 0.0;
    let mut n = 0.0;
    for (pa, pb) in a.pixels().zip(b.pixels()) {
        for k in 0..3 {
            let d = (pa[k] as f64 - pb[k] as f64) / 255.0;
            se += d * d;
            n += 1.0;
        }
    }
    -10.0 * (se / n).log10()
}

/// PSNR of the best constant image (the photo's mean colour) against the photo: what a fit
/// that learned nothing about the scene scores.
fn mean_colour_psnr(b: &image::RgbImage) -> f64 {
    let n = (b.width() * b.height()) as f64;
    let mut mean = [0.0f64; 3];
    for p in b.pixels() {
        for k in 0..3 {
            mean[k] += p[k] as f64 / n;
        }
    }
    let flat = image::RgbaImage::from_pixel(
        b.width(),
        b.height(),
        image::Rgba([
            mean[0].round() as u8,
            mean[1].round() as u8,
            mean[2].round() as u8,
            255,
        ]),
    );
    psnr_rgb(&flat, b)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reconstruct_job_trains_stores_gaussians_and_renders_them() {
    if !have_gpu() {
        return;
    }
    let d = TestDaemon::start(|_| {}).await;
    let (synth, scene) = upload_tiny(&d, 3).await;

    // Bad params: 400 naming the key, nothing queued.
    for (params, key) in [
        (serde_json::json!({"iteratons": 5}), "params.iteratons"),
        (serde_json::json!({"iterations": "x"}), "params.iterations"),
        (
            serde_json::json!({"checkpoint_dir": "/tmp"}),
            "params.checkpoint_dir",
        ),
    ] {
        let (status, body) = submit(&d.http, &d.base, &scene, "reconstruct", params).await;
        assert_eq!(status, 400, "{body}");
        assert!(
            body["error"]["message"].as_str().unwrap().contains(key),
            "{body}"
        );
    }
    // No Gaussians yet: render and download are 404.
    let r = d
        .http
        .get(d.url(&format!("/v1/scenes/{scene}/render?view=0")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);

    let (job, events) = run_job(
        &d,
        &scene,
        "reconstruct",
        serde_json::json!({"iterations": 400, "sh_degree": 1, "eval_interval": 100}),
    )
    .await;
    assert_eq!(job["state"], "succeeded", "{job}");
    let m = &job["metrics"];
    assert_eq!(m["iterations"], 400);
    assert_eq!(m["test_views"], 1, "every 8th of 8 views is held out");
    let test_psnr = m["test_psnr"].as_f64().unwrap();
    // The held-out view (view 0) against what its mean colour alone scores.
    let flat0 = mean_colour_psnr(
        &image::open(synth.path().join("images/frame_00000.png"))
            .unwrap()
            .to_rgb8(),
    );
    eprintln!(
        "reconstruct 400 iterations: held-out PSNR {test_psnr:.2} dB (mean colour {flat0:.2} dB)"
    );
    assert!(
        test_psnr > flat0 + HELD_OUT_MARGIN_DB,
        "held-out PSNR {test_psnr:.2} dB, mean colour {flat0:.2} dB"
    );
    // Progress events carry the training figures, and training improved the fit.
    let psnrs: Vec<f64> = events
        .iter()
        .filter_map(|e| e["metrics"]["psnr"].as_f64())
        .collect();
    assert!(psnrs.len() >= 2, "progress events: {events:?}");
    assert!(
        psnrs.last().unwrap() > &(psnrs[0] + 3.0),
        "training PSNR {psnrs:?}"
    );
    assert!(
        events
            .iter()
            .any(|e| e["metrics"]["n_gaussians"].as_u64().is_some_and(|n| n > 0))
    );

    // The scene now has its Gaussians, downloadable as an Inria PLY.
    let s = get_json(&d.http, d.url(&format!("/v1/scenes/{scene}"))).await;
    let n = m["n_gaussians"].as_u64().unwrap();
    assert_eq!(s["n_gaussians"], n, "{s}");
    let ply = d
        .http
        .get(d.url(&format!("/v1/scenes/{scene}/gaussians")))
        .send()
        .await
        .unwrap();
    assert_eq!(ply.status(), 200);
    let cloud = gaussiangraph::scene::read_ply(&ply.bytes().await.unwrap(), "download").unwrap();
    assert_eq!(cloud.len() as u64, n);
    // Checkpoints are removed once the Gaussians are stored.
    assert!(
        !d.data()
            .join("scenes")
            .join(&scene)
            .join("splat")
            .join(job["id"].as_str().unwrap())
            .exists()
    );

    // A training view renders close to its photo.
    let r = d
        .http
        .get(d.url(&format!("/v1/scenes/{scene}/render?view=1")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "image/png");
    let png = image::load_from_memory(&r.bytes().await.unwrap())
        .unwrap()
        .to_rgba8();
    let photo = image::open(synth.path().join("images/frame_00001.png"))
        .unwrap()
        .to_rgb8();
    let p = psnr_rgb(&png, &photo);
    let flat1 = mean_colour_psnr(&photo);
    eprintln!("render of view 1 vs its photo: {p:.2} dB (mean colour {flat1:.2} dB)");
    assert!(
        p > flat1 + TRAIN_VIEW_MARGIN_DB,
        "render of view 1 vs its photo: {p:.2} dB, mean colour {flat1:.2} dB"
    );
    // Half size.
    let r = d
        .http
        .get(d.url(&format!("/v1/scenes/{scene}/render?view=1&downscale=2")))
        .send()
        .await
        .unwrap();
    let half = image::load_from_memory(&r.bytes().await.unwrap()).unwrap();
    assert_eq!((half.width(), half.height()), (48, 36));
    // A look-at camera from the room's centre at eye height, at the asked size.
    let r = d
        .http
        .get(d.url(&format!(
            "/v1/scenes/{scene}/render?eye=2,1.75,1.5&target=0.5,0.5,0.8&up=0,0,1&fov_deg=70&width=64&height=40"
        )))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let img = image::load_from_memory(&r.bytes().await.unwrap())
        .unwrap()
        .to_rgba8();
    assert_eq!(img.dimensions(), (64, 40));
    assert!(img.pixels().any(|p| p[3] > 0), "the room is in view");

    // The same over gRPC.
    {
        use gaussiangraph::api::grpc::pb;
        let mut g = pb::scene_service_client::SceneServiceClient::connect(d.grpc.clone())
            .await
            .unwrap();
        let r = g
            .render_view(pb::RenderViewRequest {
                scene_id: scene.clone(),
                camera: Some(pb::render_view_request::Camera::View(pb::SceneCamera {
                    index: 1,
                    downscale: 2,
                })),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!((r.width, r.height), (48, 36));
        let grpc_png = image::load_from_memory(&r.png).unwrap();
        assert_eq!(
            grpc_png.to_rgba8(),
            half.to_rgba8(),
            "gRPC and REST render the same"
        );
        let err = g
            .render_view(pb::RenderViewRequest {
                scene_id: scene.clone(),
                camera: Some(pb::render_view_request::Camera::LookAt(pb::LookAt {
                    eye: Some(pb::Vec3 {
                        x: 1.0,
                        y: 1.0,
                        z: 1.0,
                    }),
                    ..Default::default()
                })),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), tonic::Code::InvalidArgument);
        assert!(err.message().contains("target"), "{}", err.message());
        let err = g
            .render_view(pb::RenderViewRequest {
                scene_id: "nope".into(),
                camera: Some(pb::render_view_request::Camera::View(
                    pb::SceneCamera::default(),
                )),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), tonic::Code::NotFound);
    }

    // Bad render queries: 400 naming the parameter.
    for (q, key) in [
        ("view=99", "view"),
        ("eye=1,2,3", "view=I"),
        ("view=0&eye=1,2,3&target=0,0,0", "eye"),
        ("eye=1,2&target=0,0,0", "eye"),
        ("eye=1,1,1&target=1,1,1", "camera"),
        ("eye=0,0,3&target=0,0,0&width=0", "width"),
        ("view=0&downscale=0", "downscale"),
        ("view=0&cluster=2", "cluster"),
        ("view=0&bogus=1", "bogus"),
        ("view=abc", "view"),
    ] {
        let r = d
            .http
            .get(d.url(&format!("/v1/scenes/{scene}/render?{q}")))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 400, "{q}");
        let body: serde_json::Value = r.json().await.unwrap();
        let msg = body["error"]["message"].as_str().unwrap();
        assert!(msg.contains(key), "{q}: {msg}");
    }
    d.stop().await;
}

/// A daemon whose `[perceive.text]` is the real MiniLM in `model_dir`.
async fn minilm_daemon(model_dir: &Path) -> TestDaemon {
    let model_dir = model_dir.to_path_buf();
    TestDaemon::start(move |s| common::perceive::with_minilm(s, &model_dir)).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reconstruct_job_resumes_from_its_checkpoint_after_a_restart() {
    if !have_gpu() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let http = reqwest::Client::new();
    let (first, base) = start_in(dir.path(), |_| {}).await;
    let (_synth, tar) = tiny_tar(5);
    let scene = common::upload_tar_at(&http, &base, tar).await;
    let (status, job) = submit(
        &http,
        &base,
        &scene,
        "reconstruct",
        serde_json::json!({"iterations": 300, "sh_degree": 0, "checkpoint_interval": 25}),
    )
    .await;
    assert_eq!(status, 201, "{job}");
    let id = job["id"].as_str().unwrap().to_string();
    let client = gaussiangraph::api::client::Client::new(&base, None);
    let last = client
        .watch_until(&id, |e| {
            e["metrics"]["iteration"].as_u64().unwrap_or(0) < 60
        })
        .await
        .unwrap();
    assert_eq!(last["state"], "running", "{last}");
    // Graceful shutdown: the job writes a checkpoint and releases its lease.
    first.shutdown().await;

    let (second, base) = start_in(dir.path(), |_| {}).await;
    let client = gaussiangraph::api::client::Client::new(&base, None);
    client.watch(&id, |_| {}).await.unwrap();
    let job = get_json(&http, format!("{base}/v1/jobs/{id}")).await;
    assert_eq!(job["state"], "succeeded", "{job}");
    assert_eq!(job["completions"], 1);
    let m = &job["metrics"];
    assert_eq!(m["iterations"], 300);
    let resumed = m["resumed_from"].as_u64().unwrap();
    assert!(resumed >= 60, "resumed from iteration {resumed}");

    // The same job on the same scene, never interrupted (same seed, same schedule): the resumed
    // run ends as well as it. The checkpoint holds parameters and Adam moments but not the
    // densification statistics, so the two runs are close, not identical.
    let scene2 = common::upload_tar_at(&http, &base, tiny_tar(5).1).await;
    let (status, whole) = submit(
        &http,
        &base,
        &scene2,
        "reconstruct",
        serde_json::json!({"iterations": 300, "sh_degree": 0, "checkpoint_interval": 25}),
    )
    .await;
    assert_eq!(status, 201, "{whole}");
    let wid = whole["id"].as_str().unwrap().to_string();
    client.watch(&wid, |_| {}).await.unwrap();
    let whole = get_json(&http, format!("{base}/v1/jobs/{wid}")).await;
    assert_eq!(whole["state"], "succeeded", "{whole}");
    assert_eq!(whole["metrics"]["resumed_from"], 0, "{whole}");
    let (a, b) = (
        m["test_psnr"].as_f64().unwrap(),
        whole["metrics"]["test_psnr"].as_f64().unwrap(),
    );
    eprintln!("held-out PSNR: resumed {a:.2} dB, uninterrupted {b:.2} dB");
    assert!(
        (a - b).abs() <= 1.0,
        "resumed run {a:.2} dB vs uninterrupted {b:.2} dB (tolerance 1 dB)"
    );
    second.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn perceive_job_with_the_oracle_caches_per_image_and_reruns_for_free() {
    let Some(model_dir) = common::perceive::model_dir() else {
        return;
    };
    let d = minilm_daemon(&model_dir).await;
    let (_synth, scene) = upload_tiny(&d, 7).await;
    let (job, events) = run_job(
        &d,
        &scene,
        "perceive",
        serde_json::json!({"source": "oracle"}),
    )
    .await;
    assert_eq!(job["state"], "succeeded", "{job}");
    let m = &job["metrics"];
    assert_eq!(m["images"], 8);
    assert_eq!(m["computed"], 8);
    assert!(m["masks"].as_u64().unwrap() > 8, "{m}");
    assert!(m["objects"].as_u64().unwrap() > 0, "{m}");
    assert!(events.iter().any(|e| e["metrics"]["images_done"] == 8));

    let scene_dir = d.data().join("scenes").join(&scene);
    let index = gaussiangraph::jobs::perceive::PerceptionIndex::read(&scene_dir)
        .unwrap()
        .unwrap();
    assert_eq!(index.images.len(), 8);
    let first =
        gaussiangraph::perceive::pipeline::load_cached(&scene_dir.join(&index.images[0].path))
            .unwrap();
    assert_eq!((first.width, first.height), (96, 72));
    assert_eq!(first.levels[0].len(), 96 * 72);

    // The same source again recomputes nothing; other noise is another source.
    let (job, _) = run_job(
        &d,
        &scene,
        "perceive",
        serde_json::json!({"source": "oracle"}),
    )
    .await;
    assert_eq!(job["metrics"]["computed"], 0, "{job}");
    assert_eq!(job["metrics"]["cached"], 8);
    let (job, _) = run_job(
        &d,
        &scene,
        "perceive",
        serde_json::json!({"source": "oracle", "noise": {"drop_mask": 0.3}, "seed": 2}),
    )
    .await;
    assert_eq!(job["state"], "succeeded", "{job}");
    assert_eq!(job["metrics"]["computed"], 8);
    let s = get_json(&d.http, d.url(&format!("/v1/scenes/{scene}"))).await;
    // Blobs: the upload's files plus 2 per image and the index.
    assert!(s["blobs"].as_u64().unwrap() > 17, "{s}");
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn perceive_job_with_tiny_onnx_models_runs_the_model_pipeline() {
    let Some(model_dir) = common::perceive::model_dir() else {
        return;
    };
    let cfg = common::perceive::tiny_config(&model_dir);
    let d = TestDaemon::start(move |s| s.perceive = cfg).await;
    let (_synth, scene) = upload_tiny(&d, 8).await;
    let (job, _) = run_job(&d, &scene, "perceive", serde_json::json!({})).await;
    assert_eq!(job["state"], "succeeded", "{job}");
    assert_eq!(job["metrics"]["images"], 8);
    assert_eq!(job["metrics"]["source"], "models");
    let index =
        gaussiangraph::jobs::perceive::PerceptionIndex::read(&d.data().join("scenes").join(&scene))
            .unwrap()
            .unwrap();
    assert!(
        index.fingerprint.starts_with("onnx:"),
        "{}",
        index.fingerprint
    );
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn perceive_job_refuses_what_it_cannot_do() {
    let d = TestDaemon::start(|_| {}).await;
    let (_synth, scene) = upload_tiny(&d, 9).await;
    // Params errors at submission.
    for (params, key) in [
        (serde_json::json!({"source": "dreams"}), "params.source"),
        (
            serde_json::json!({"source": "import", "import_dir": "/etc"}),
            "params.import_dir",
        ),
        (serde_json::json!({"noise": {}}), "params.noise"),
    ] {
        let (status, body) = submit(&d.http, &d.base, &scene, "perceive", params).await;
        assert_eq!(status, 400, "{body}");
        assert!(
            body["error"]["message"].as_str().unwrap().contains(key),
            "{body}"
        );
    }
    // Accepted but impossible here: a clear failure, not a retry loop.
    for (params, needle) in [
        (serde_json::json!({}), "[perceive.sam]"),
        (serde_json::json!({"source": "oracle"}), "[perceive.text]"),
        (
            serde_json::json!({"source": "import"}),
            "language_features/",
        ),
    ] {
        let (job, _) = run_job(&d, &scene, "perceive", params).await;
        assert_eq!(job["state"], "failed", "{job}");
        assert_eq!(job["attempts"], 1, "user errors are not retried: {job}");
        assert!(job["error"].as_str().unwrap().contains(needle), "{job}");
    }
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn perceive_reconstruct_with_instance_features_then_cluster() {
    if !have_gpu() {
        return;
    }
    let Some(model_dir) = common::perceive::model_dir() else {
        return;
    };
    let d = minilm_daemon(&model_dir).await;
    let (_synth, scene) = upload_tiny(&d, 11).await;

    // Before anything: clustering has nothing to work on, and says so.
    let (job, _) = run_job(&d, &scene, "cluster", serde_json::json!({})).await;
    assert_eq!(job["state"], "failed", "{job}");
    assert!(
        job["error"].as_str().unwrap().contains("reconstruct"),
        "{job}"
    );
    // Instance features need perception results first.
    let (job, _) = run_job(
        &d,
        &scene,
        "reconstruct",
        serde_json::json!({"iterations": 20, "instance_masks": true}),
    )
    .await;
    assert_eq!(job["state"], "failed", "{job}");
    assert!(job["error"].as_str().unwrap().contains("perceive"), "{job}");
    // Bad cluster params are refused at submission, naming the key.
    for (params, key) in [
        (serde_json::json!({"follow": {"jion": 1.0}}), "jion"),
        (
            serde_json::json!({"consensus": {"depth_tolerance": 0}}),
            "consensus.depth_tolerance",
        ),
    ] {
        let (status, body) = submit(&d.http, &d.base, &scene, "cluster", params).await;
        assert_eq!(status, 400, "{body}");
        assert!(
            body["error"]["message"].as_str().unwrap().contains(key),
            "{body}"
        );
    }

    let (job, _) = run_job(
        &d,
        &scene,
        "perceive",
        serde_json::json!({"source": "oracle"}),
    )
    .await;
    assert_eq!(job["state"], "succeeded", "{job}");
    let (job, _) = run_job(
        &d,
        &scene,
        "reconstruct",
        serde_json::json!({"iterations": 350, "sh_degree": 0, "instance_masks": true}),
    )
    .await;
    assert_eq!(job["state"], "succeeded", "{job}");
    assert_eq!(job["metrics"]["feature_dim"], 6, "{job}");
    assert!(
        job["metrics"]["feature_iterations"].as_u64().unwrap() > 100,
        "{job}"
    );
    assert_eq!(job["metrics"]["grad_norm"], true, "{job}");
    let scene_dir = d.data().join("scenes").join(&scene);
    assert!(scene_dir.join("gaussians.grad_norm.npy").is_file());

    // The paper's preset: the default's merge stage (separation 3) joins every cluster of this
    // scene's briefly trained features into one (43 after follow → 1), which is a known open
    // problem of the default on weak features, not what this test is about (the job's chain:
    // stored masks, grad-norm statistic, consensus, stored clusters).
    let (job, _) = run_job(
        &d,
        &scene,
        "cluster",
        serde_json::json!({"preset": "paper"}),
    )
    .await;
    assert_eq!(job["state"], "succeeded", "{job}");
    let n = job["metrics"]["n_gaussians"].as_u64().unwrap();
    let k = job["metrics"]["n_clusters"].as_u64().unwrap();
    assert!(k > 1, "{job}");
    assert_eq!(job["metrics"]["grad_norm"], true);
    // The consensus stage ran over the views with the stored oracle masks, and the cluster
    // count it reports is the one stored.
    let stats = &job["metrics"]["stats"];
    assert!(job["metrics"]["consensus_skipped"].is_null(), "{job}");
    assert!(stats["consensus_views"].as_u64().unwrap() > 1, "{job}");
    assert!(stats["consensus_seen"].as_u64().unwrap() > n / 2, "{job}");
    assert_eq!(stats["n_after_consensus"].as_u64().unwrap(), k, "{job}");
    assert!(k <= stats["n_after_merge"].as_u64().unwrap(), "{job}");
    let rows = get_json(&d.http, d.url(&format!("/v1/scenes/{scene}/clusters"))).await;
    let rows = rows["clusters"].as_array().unwrap().clone();
    assert_eq!(rows.len() as u64, k);
    assert_eq!(
        rows.iter()
            .map(|r| r["size"].as_u64().unwrap())
            .sum::<u64>(),
        n
    );
    // The PLY carries the labels, consistent with the rows.
    let ply = d
        .http
        .get(d.url(&format!("/v1/scenes/{scene}/gaussians")))
        .send()
        .await
        .unwrap();
    let cloud = gaussiangraph::scene::read_ply(&ply.bytes().await.unwrap(), "download").unwrap();
    assert_eq!(cloud.cluster_ids.len() as u64, n);
    assert_eq!(cloud.feature_dim, 6);
    for r in &rows {
        let id = r["id"].as_u64().unwrap() as u32;
        let size = cloud.cluster_ids.iter().filter(|&&c| c == id).count() as u64;
        assert_eq!(size, r["size"].as_u64().unwrap(), "cluster {id}");
    }
    // One cluster alone covers less of the view than the whole scene.
    let coverage = |q: String| {
        let http = d.http.clone();
        let url = d.url(&format!("/v1/scenes/{scene}/render?{q}"));
        async move {
            let r = http.get(url).send().await.unwrap();
            assert_eq!(r.status(), 200);
            let img = image::load_from_memory(&r.bytes().await.unwrap())
                .unwrap()
                .to_rgba8();
            img.pixels().map(|p| p[3] as u64).sum::<u64>()
        }
    };
    let all = coverage("view=2".into()).await;
    let one = coverage("view=2&cluster=0".into()).await;
    assert!(one < all, "cluster 0 alone {one} vs all {all}");
    let (job, _) = run_job(
        &d,
        &scene,
        "cluster",
        serde_json::json!({"method": "kmeans", "kmeans": {"k_coarse": 4, "k_fine": 2}}),
    )
    .await;
    assert_eq!(job["state"], "succeeded", "{job}");
    assert!(job["metrics"]["n_clusters"].as_u64().unwrap() <= 8, "{job}");
    let (job, _) = run_job(
        &d,
        &scene,
        "cluster",
        serde_json::json!({"consensus": {"enabled": false}}),
    )
    .await;
    assert_eq!(job["state"], "succeeded", "{job}");
    assert_eq!(job["metrics"]["consensus_skipped"], "disabled", "{job}");
    assert_eq!(job["metrics"]["stats"]["consensus_views"], 0, "{job}");
    d.stop().await;
}
