//! Pipelines end to end: a real daemon (SQLite in a temp dir, REST and gRPC on 127.0.0.1:0, a
//! real wgpu device — lavapipe here), the synthetic `tiny` room uploaded as a tar and perceived
//! by the oracle (with the real MiniLM encoder), the chain ingest → perceive → reconstruct →
//! cluster → graph run as queue jobs; skipping by fingerprint, refused params, cancel, retry of
//! a failed stage and a restart mid-chain.
//!
//! Iterations are kept small (the tiny scene is 8 views of 96×72); every wait follows the
//! pipeline's event stream. GPU tests skip loudly without an adapter (and fail under
//! `CI=true`); so do tests that need MiniLM (`scripts/setup_models.sh`).

mod common;

use common::perceive::with_minilm;
use common::{TestDaemon, get_json, have_gpu, json, start_in, tiny_tar, upload_tar, upload_tiny};
use gaussiangraph::api::client::Client;
use gaussiangraph::api::grpc::pb;

const STAGES: [&str; 5] = ["ingest", "perceive", "reconstruct", "cluster", "graph"];

async fn create(
    http: &reqwest::Client,
    base: &str,
    scene: &str,
    params: &serde_json::Value,
) -> (u16, serde_json::Value) {
    json(
        http.post(format!("{base}/v1/scenes/{scene}/pipeline"))
            .json(params)
            .send()
            .await
            .unwrap(),
    )
    .await
}

/// Follows the pipeline's event stream to its end; returns every event.
async fn follow(base: &str, id: &str) -> Vec<serde_json::Value> {
    let mut out = Vec::new();
    Client::new(base, None)
        .watch_pipeline_until(id, |e| {
            out.push(e.clone());
            true
        })
        .await
        .expect("pipeline events");
    out
}

fn stage<'a>(p: &'a serde_json::Value, kind: &str) -> &'a serde_json::Value {
    p["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["kind"] == kind)
        .unwrap_or_else(|| panic!("no stage {kind} in {p}"))
}

async fn scene_jobs(http: &reqwest::Client, base: &str, scene: &str) -> Vec<serde_json::Value> {
    get_json(http, format!("{base}/v1/scenes/{scene}/jobs")).await["jobs"]
        .as_array()
        .unwrap()
        .clone()
}

/// The chain the tests run: oracle perception, a short reconstruct with instance features, the
/// paper's clustering preset (the default's merge joins this scene's weak features into one
/// cluster; see `tests/service_jobs.rs`).
fn chain_params(iterations: u32) -> serde_json::Value {
    serde_json::json!({
        "perceive": {"source": "oracle"},
        "reconstruct": {"iterations": iterations, "sh_degree": 0, "checkpoint_interval": 50},
        "cluster": {"preset": "paper"},
        "graph": {},
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn upload_with_pipeline_runs_every_stage_and_an_identical_pipeline_skips_them_by_fingerprint()
{
    if !have_gpu() {
        return;
    }
    let Some(model_dir) = common::perceive::model_dir() else {
        return;
    };
    let d = TestDaemon::start(|s| with_minilm(s, &model_dir)).await;
    let (_synth, tar) = tiny_tar(21);
    let params = chain_params(300);
    let query = format!(
        "?pipeline=true&pipeline_params={}",
        url_escape(&params.to_string())
    );
    let (status, up) = upload_tar(&d, tar, &query).await;
    assert_eq!(status, 201, "{up}");
    assert!(
        up["ingest_job"].is_null(),
        "the pipeline's ingest replaces the upload's: {up}"
    );
    let scene = up["scene"]["id"].as_str().unwrap().to_string();
    let p = &up["pipeline"];
    let id = p["id"].as_str().unwrap().to_string();
    assert_eq!(p["state"], "running", "{p}");
    let kinds: Vec<&str> = p["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["kind"].as_str().unwrap())
        .collect();
    assert_eq!(kinds, STAGES);
    assert!(started(stage(p, "ingest")), "{p}");
    assert_eq!(stage(p, "perceive")["state"], "pending", "{p}");
    assert_eq!(
        stage(p, "reconstruct")["params"]["instance_masks"],
        true,
        "{p}"
    );

    let events = follow(&d.base, &id).await;
    let p = get_json(&d.http, d.url(&format!("/v1/pipelines/{id}"))).await;
    assert_eq!(p["state"], "succeeded", "{p}");
    assert_eq!(p["progress"], 1.0, "{p}");
    // Each stage ran as its own job, and each started only after the one before had ended.
    let mut last_finished = 0;
    for kind in STAGES {
        let s = stage(&p, kind);
        assert_eq!(s["state"], "succeeded", "{kind}: {p}");
        let job = get_json(
            &d.http,
            d.url(&format!("/v1/jobs/{}", s["job_id"].as_str().unwrap())),
        )
        .await;
        assert_eq!(job["kind"], kind);
        assert_eq!(job["state"], "succeeded", "{job}");
        let started = job["started_at_ms"].as_i64().unwrap();
        assert!(
            started >= last_finished,
            "{kind} started before the previous stage ended"
        );
        last_finished = job["finished_at_ms"].as_i64().unwrap();
        // The stream carried the stage's end and its job's progress.
        assert!(
            events.iter().any(|e| e["source"] == "pipeline"
                && e["stage"] == kind
                && e["state"] == "succeeded"),
            "no end of {kind} in the events"
        );
        assert!(
            events
                .iter()
                .any(|e| e["source"] == "job" && e["stage"] == kind && e["state"] == "running"),
            "no progress of {kind} in the events"
        );
    }
    let last = events.last().unwrap();
    assert_eq!(
        (&last["source"], &last["state"]),
        (&"pipeline".into(), &"succeeded".into()),
        "{last}"
    );
    // The reconstruct trained instance features, and the scene has its graph.
    let rec = get_json(
        &d.http,
        d.url(&format!(
            "/v1/jobs/{}",
            stage(&p, "reconstruct")["job_id"].as_str().unwrap()
        )),
    )
    .await;
    assert_eq!(rec["metrics"]["feature_dim"], 6, "{rec}");
    let g = get_json(&d.http, d.url(&format!("/v1/scenes/{scene}/graph"))).await;
    assert!(!g["nodes"].as_array().unwrap().is_empty(), "{g}");
    let jobs_before = scene_jobs(&d.http, &d.base, &scene).await.len();
    assert_eq!(jobs_before, 5);

    // The same pipeline again: every stage is satisfied by its fingerprint, nothing is queued.
    let (status, again) = create(&d.http, &d.base, &scene, &params).await;
    assert_eq!(status, 201, "{again}");
    assert_eq!(again["state"], "succeeded", "{again}");
    for kind in STAGES {
        let s = stage(&again, kind);
        assert_eq!(s["state"], "skipped", "{kind}: {again}");
        assert!(s["job_id"].is_null(), "{again}");
        let why = s["skip_reason"].as_str().unwrap();
        assert!(why.contains("fingerprint"), "{kind}: {why}");
        assert_eq!(s["fingerprint"], stage(&p, kind)["fingerprint"]);
    }
    assert_eq!(
        scene_jobs(&d.http, &d.base, &scene).await.len(),
        jobs_before
    );
    // Its stream ends at once with the skips and the end.
    let events = follow(&d.base, again["id"].as_str().unwrap()).await;
    assert_eq!(events.iter().filter(|e| e["state"] == "skipped").count(), 5);

    // Other cluster params: the stages before it are still satisfied, cluster and graph run.
    let mut other = params.clone();
    other["cluster"] = serde_json::json!({"preset": "paper", "consensus": {"enabled": false}});
    let (status, third) = create(&d.http, &d.base, &scene, &other).await;
    assert_eq!(status, 201, "{third}");
    for kind in ["ingest", "perceive", "reconstruct"] {
        assert_eq!(stage(&third, kind)["state"], "skipped", "{third}");
    }
    follow(&d.base, third["id"].as_str().unwrap()).await;
    let third = get_json(
        &d.http,
        d.url(&format!("/v1/pipelines/{}", third["id"].as_str().unwrap())),
    )
    .await;
    assert_eq!(third["state"], "succeeded", "{third}");
    for kind in ["cluster", "graph"] {
        assert_eq!(stage(&third, kind)["state"], "succeeded", "{third}");
        assert_ne!(
            stage(&third, kind)["fingerprint"],
            stage(&p, kind)["fingerprint"]
        );
    }
    let cluster = get_json(
        &d.http,
        d.url(&format!(
            "/v1/jobs/{}",
            stage(&third, "cluster")["job_id"].as_str().unwrap()
        )),
    )
    .await;
    assert_eq!(
        cluster["metrics"]["consensus_skipped"], "disabled",
        "{cluster}"
    );

    // A standalone job that rewrites the Gaussians makes the recorded outputs stale: the first
    // params no longer skip reconstruct (nor what follows it).
    let (status, job) = common::submit(
        &d.http,
        &d.base,
        &scene,
        "reconstruct",
        serde_json::json!({"iterations": 5, "sh_degree": 0}),
    )
    .await;
    assert_eq!(status, 201, "{job}");
    d.events(job["id"].as_str().unwrap()).await;
    let (status, fourth) = create(&d.http, &d.base, &scene, &params).await;
    assert_eq!(status, 201, "{fourth}");
    assert_eq!(stage(&fourth, "perceive")["state"], "skipped", "{fourth}");
    assert!(started(stage(&fourth, "reconstruct")), "{fourth}");
    let (status, _) = json(
        d.http
            .delete(d.url(&format!("/v1/pipelines/{}", fourth["id"].as_str().unwrap())))
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_eq!(status, 200);
    follow(&d.base, fourth["id"].as_str().unwrap()).await;
    d.stop().await;
}

/// The stage's job was submitted (it may already run, or even have ended).
fn started(s: &serde_json::Value) -> bool {
    s["job_id"].is_string() && !["pending", "skipped"].contains(&s["state"].as_str().unwrap())
}

/// Percent-encodes a query value.
fn url_escape(s: &str) -> String {
    s.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => {
                (b as char).to_string()
            }
            _ => format!("%{b:02X}"),
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_pipeline_params_are_refused_naming_the_key_and_queue_nothing() {
    let d = TestDaemon::start(|_| {}).await;
    let (_synth, scene) = upload_tiny(&d, 22).await;
    for (params, key) in [
        (serde_json::json!({"perceiv": {}}), "params.perceiv"),
        (
            serde_json::json!({"reconstruct": {"iteratons": 5}}),
            "params.reconstruct.iteratons",
        ),
        (
            serde_json::json!({"reconstruct": {"iterations": 0}}),
            "params.reconstruct.iterations",
        ),
        (
            serde_json::json!({"perceive": {"source": "dreams"}}),
            "params.perceive.source",
        ),
        (
            serde_json::json!({"cluster": {"follow": {"jion": 1.0}}}),
            "jion",
        ),
        (
            serde_json::json!({"graph": {"adjacency": {"nope": 1}}}),
            "params.graph",
        ),
        (
            serde_json::json!({"ingest": {"threads": 0}}),
            "params.ingest.threads",
        ),
        (serde_json::json!({"graph": 3}), "params.graph"),
        (serde_json::json!([1]), "params"),
    ] {
        let (status, body) = create(&d.http, &d.base, &scene, &params).await;
        assert_eq!(status, 400, "{params}: {body}");
        let msg = body["error"]["message"].as_str().unwrap();
        assert!(msg.contains(key), "{params}: {msg}");
    }
    let r = d
        .http
        .post(d.url(&format!("/v1/scenes/{scene}/pipeline")))
        .body("{\"perceive\": ")
        .send()
        .await
        .unwrap();
    let (status, body) = json(r).await;
    assert_eq!(status, 400, "{body}");
    assert_eq!(body["error"]["code"], "bad_json", "{body}");
    // Nothing was queued or recorded.
    assert!(scene_jobs(&d.http, &d.base, &scene).await.is_empty());
    let list = get_json(&d.http, d.url(&format!("/v1/scenes/{scene}/pipelines"))).await;
    assert_eq!(list["pipelines"], serde_json::json!([]), "{list}");
    let (status, _) = create(&d.http, &d.base, "nope", &serde_json::json!({})).await;
    assert_eq!(status, 404);
    let (status, _) = json(
        d.http
            .get(d.url("/v1/pipelines/nope"))
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_eq!(status, 404);

    // An upload whose pipeline params are wrong stores no scene.
    let scenes_before = get_json(&d.http, d.url("/v1/scenes")).await["scenes"]
        .as_array()
        .unwrap()
        .len();
    let entries_before = d.blob_entries();
    for query in [
        format!(
            "?pipeline=true&pipeline_params={}",
            url_escape(r#"{"reconstruct": {"bogus": 1}}"#)
        ),
        "?pipeline=true&pipeline_params=%7Bnot".to_string(),
        format!("?pipeline_params={}", url_escape("{}")),
    ] {
        let (status, body) = upload_tar(&d, tiny_tar(23).1, &query).await;
        assert_eq!(status, 400, "{query}: {body}");
        assert!(
            body["error"]["message"]
                .as_str()
                .unwrap()
                .contains("params"),
            "{body}"
        );
    }
    let scenes_after = get_json(&d.http, d.url("/v1/scenes")).await["scenes"]
        .as_array()
        .unwrap()
        .len();
    assert_eq!(scenes_after, scenes_before);
    assert_eq!(d.blob_entries(), entries_before);

    // gRPC refuses the same way.
    let mut g = pb::pipeline_service_client::PipelineServiceClient::connect(d.grpc.clone())
        .await
        .unwrap();
    let err = g
        .create_pipeline(pb::CreatePipelineRequest {
            scene_id: scene.clone(),
            params_json: r#"{"cluster": {"methd": "kmeans"}}"#.into(),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument);
    assert!(
        err.message().contains("params.cluster") && err.message().contains("methd"),
        "{}",
        err.message()
    );
    let err = g
        .get_pipeline(pb::GetPipelineRequest { id: "nope".into() })
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::NotFound);
    assert!(scene_jobs(&d.http, &d.base, &scene).await.is_empty());
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancelling_a_pipeline_stops_its_running_stage_and_never_queues_the_rest() {
    if !have_gpu() {
        return;
    }
    let d = TestDaemon::start(|_| {}).await;
    let (_synth, scene) = upload_tiny(&d, 24).await;
    // No perception needed: perceive left out, a long reconstruct without features.
    let params = serde_json::json!({
        "perceive": false,
        "reconstruct": {"iterations": 20000, "sh_degree": 0, "instance_masks": false},
    });
    let (status, p) = create(&d.http, &d.base, &scene, &params).await;
    assert_eq!(status, 201, "{p}");
    let id = p["id"].as_str().unwrap().to_string();
    assert_eq!(stage(&p, "perceive")["state"], "skipped", "{p}");
    assert!(
        stage(&p, "perceive")["skip_reason"]
            .as_str()
            .unwrap()
            .contains("left out"),
        "{p}"
    );
    // Wait until reconstruct trains.
    Client::new(&d.base, None)
        .watch_pipeline_until(&id, |e| {
            !(e["stage"] == "reconstruct" && e["metrics"]["iteration"].as_u64().unwrap_or(0) > 0)
        })
        .await
        .unwrap();
    // One running pipeline per scene.
    let (status, body) = create(&d.http, &d.base, &scene, &serde_json::json!({})).await;
    assert_eq!(status, 409, "{body}");
    assert!(
        body["error"]["message"].as_str().unwrap().contains(&id),
        "{body}"
    );

    let (status, c) = json(
        d.http
            .delete(d.url(&format!("/v1/pipelines/{id}")))
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_eq!(status, 200, "{c}");
    assert_eq!(c["cancel_requested"], true, "{c}");
    for kind in ["cluster", "graph"] {
        assert_eq!(stage(&c, kind)["state"], "cancelled", "{c}");
    }
    let events = follow(&d.base, &id).await;
    assert_eq!(events.last().unwrap()["state"], "cancelled");
    let p = get_json(&d.http, d.url(&format!("/v1/pipelines/{id}"))).await;
    assert_eq!(p["state"], "cancelled", "{p}");
    assert_eq!(stage(&p, "ingest")["state"], "succeeded", "{p}");
    assert_eq!(stage(&p, "reconstruct")["state"], "cancelled", "{p}");
    for kind in ["cluster", "graph"] {
        assert_eq!(stage(&p, kind)["state"], "cancelled", "{p}");
        assert!(stage(&p, kind)["job_id"].is_null(), "{p}");
    }
    let jobs = scene_jobs(&d.http, &d.base, &scene).await;
    let kinds: Vec<&str> = jobs.iter().map(|j| j["kind"].as_str().unwrap()).collect();
    assert_eq!(kinds, ["ingest", "reconstruct"], "{jobs:?}");
    assert_eq!(jobs[1]["state"], "cancelled");
    // Ended: cancelling or retrying again is a conflict.
    let (status, _) = json(
        d.http
            .delete(d.url(&format!("/v1/pipelines/{id}")))
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_eq!(status, 409);
    let (status, _) = json(
        d.http
            .post(d.url(&format!("/v1/pipelines/{id}/retry")))
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_eq!(status, 409);
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_stage_is_retried_alone_and_the_rest_follow() {
    if !have_gpu() {
        return;
    }
    let Some(model_dir) = common::perceive::model_dir() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let http = reqwest::Client::new();
    // A daemon without [perceive.text]: the oracle cannot embed its texts.
    let (first, base) = start_in(dir.path(), |_| {}).await;
    let (_synth, tar) = tiny_tar(25);
    let scene = common::upload_tar_at(&http, &base, tar).await;
    let params = serde_json::json!({
        "perceive": {"source": "oracle"},
        "reconstruct": {"iterations": 40, "sh_degree": 0},
        "cluster": false,
        "graph": false,
    });
    // Over gRPC this time.
    let mut g = pb::pipeline_service_client::PipelineServiceClient::connect(format!(
        "http://{}",
        first.grpc_addr
    ))
    .await
    .unwrap();
    let p = g
        .create_pipeline(pb::CreatePipelineRequest {
            scene_id: scene.clone(),
            params_json: params.to_string(),
        })
        .await
        .unwrap()
        .into_inner();
    let id = p.id.clone();
    let mut watch = g
        .watch_pipeline(pb::WatchPipelineRequest { id: id.clone() })
        .await
        .unwrap()
        .into_inner();
    let mut last = None;
    while let Some(ev) = watch.message().await.unwrap() {
        last = Some(ev);
    }
    let last = last.unwrap();
    assert_eq!(
        (last.source.as_str(), last.state.as_str()),
        ("pipeline", "failed")
    );
    let p = get_json(&http, format!("{base}/v1/pipelines/{id}")).await;
    assert_eq!(p["state"], "failed", "{p}");
    assert!(
        p["error"].as_str().unwrap().contains("[perceive.text]"),
        "{p}"
    );
    assert_eq!(stage(&p, "ingest")["state"], "succeeded", "{p}");
    assert_eq!(stage(&p, "perceive")["state"], "failed", "{p}");
    assert_eq!(stage(&p, "reconstruct")["state"], "pending", "{p}");
    let ingest_job = stage(&p, "ingest")["job_id"].clone();
    let failed_job = stage(&p, "perceive")["job_id"].clone();
    first.shutdown().await;

    // Fixed configuration; retry the failed stage alone.
    let (second, base) = start_in(dir.path(), |s| with_minilm(s, &model_dir)).await;
    let (status, r) = json(
        http.post(format!("{base}/v1/pipelines/{id}/retry"))
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_eq!(status, 200, "{r}");
    assert_eq!(r["state"], "running", "{r}");
    assert!(started(stage(&r, "perceive")), "{r}");
    assert_eq!(stage(&r, "perceive")["retries"], 1, "{r}");
    assert_ne!(stage(&r, "perceive")["job_id"], failed_job);
    follow(&base, &id).await;
    let p = get_json(&http, format!("{base}/v1/pipelines/{id}")).await;
    assert_eq!(p["state"], "succeeded", "{p}");
    assert_eq!(
        stage(&p, "ingest")["job_id"],
        ingest_job,
        "ingest did not run again"
    );
    assert_eq!(stage(&p, "perceive")["state"], "succeeded", "{p}");
    assert_eq!(stage(&p, "reconstruct")["state"], "succeeded", "{p}");
    for kind in ["cluster", "graph"] {
        assert_eq!(stage(&p, kind)["state"], "skipped", "{p}");
    }
    let jobs = scene_jobs(&http, &base, &scene).await;
    let kinds: Vec<&str> = jobs.iter().map(|j| j["kind"].as_str().unwrap()).collect();
    assert_eq!(
        kinds,
        ["ingest", "perceive", "perceive", "reconstruct"],
        "{jobs:?}"
    );
    second.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pipeline_stopped_mid_chain_resumes_at_the_next_start() {
    if !have_gpu() {
        return;
    }
    let Some(model_dir) = common::perceive::model_dir() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let http = reqwest::Client::new();
    let (first, base) = start_in(dir.path(), |s| with_minilm(s, &model_dir)).await;
    let (_synth, tar) = tiny_tar(26);
    let scene = common::upload_tar_at(&http, &base, tar).await;
    let (status, p) = create(&http, &base, &scene, &chain_params(250)).await;
    assert_eq!(status, 201, "{p}");
    let id = p["id"].as_str().unwrap().to_string();
    let last = Client::new(&base, None)
        .watch_pipeline_until(&id, |e| {
            !(e["stage"] == "reconstruct" && e["metrics"]["iteration"].as_u64().unwrap_or(0) >= 60)
        })
        .await
        .unwrap();
    assert_eq!(last["state"], "running", "{last}");
    // Graceful shutdown mid-chain: the reconstruct job checkpoints and goes back to the queue.
    first.shutdown().await;

    let (second, base) = start_in(dir.path(), |s| with_minilm(s, &model_dir)).await;
    let mid = get_json(&http, format!("{base}/v1/pipelines/{id}")).await;
    assert_eq!(mid["state"], "running", "{mid}");
    assert_eq!(stage(&mid, "perceive")["state"], "succeeded", "{mid}");
    assert_eq!(stage(&mid, "cluster")["state"], "pending", "{mid}");
    follow(&base, &id).await;
    let p = get_json(&http, format!("{base}/v1/pipelines/{id}")).await;
    assert_eq!(p["state"], "succeeded", "{p}");
    for kind in STAGES {
        assert_eq!(stage(&p, kind)["state"], "succeeded", "{kind}: {p}");
    }
    let rec = get_json(
        &http,
        format!(
            "{base}/v1/jobs/{}",
            stage(&p, "reconstruct")["job_id"].as_str().unwrap()
        ),
    )
    .await;
    assert_eq!(rec["completions"], 1, "{rec}");
    assert!(
        rec["metrics"]["resumed_from"].as_u64().unwrap() >= 50,
        "{rec}"
    );
    // One job per stage: nothing was queued twice across the restart.
    let jobs = scene_jobs(&http, &base, &scene).await;
    let kinds: Vec<&str> = jobs.iter().map(|j| j["kind"].as_str().unwrap()).collect();
    assert_eq!(kinds, STAGES, "{jobs:?}");
    let g = get_json(&http, format!("{base}/v1/scenes/{scene}/graph")).await;
    assert!(!g["nodes"].as_array().unwrap().is_empty(), "{g}");
    second.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_uploaded_ply_satisfies_reconstruct_and_its_cluster_ids_satisfy_cluster() {
    let d = TestDaemon::start(|_| {}).await;
    let mut cloud = common::splat::ground_truth(60, 3);
    cloud.cluster_ids = (0..cloud.len() as u32).map(|i| i % 3).collect();
    let ply = gaussiangraph::scene::try_write_ply(&cloud).unwrap();
    let (status, up) = json(
        d.http
            .post(d.url("/v1/scenes?name=splats&pipeline=true"))
            .header("content-type", "application/octet-stream")
            .body(ply)
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_eq!(status, 201, "{up}");
    let p = &up["pipeline"];
    let id = p["id"].as_str().unwrap().to_string();
    for (kind, why) in [
        ("ingest", "no images"),
        ("perceive", "no images"),
        ("reconstruct", "uploaded"),
        ("cluster", "cluster ids"),
    ] {
        let s = stage(p, kind);
        assert_eq!(s["state"], "skipped", "{kind}: {p}");
        assert!(
            s["skip_reason"].as_str().unwrap().contains(why),
            "{kind}: {p}"
        );
    }
    assert!(started(stage(p, "graph")), "{p}");
    // The graph needs perception results this scene cannot have: the stage fails and says why.
    follow(&d.base, &id).await;
    let p = get_json(&d.http, d.url(&format!("/v1/pipelines/{id}"))).await;
    assert_eq!(p["state"], "failed", "{p}");
    assert_eq!(stage(&p, "graph")["state"], "failed", "{p}");
    assert!(p["error"].as_str().unwrap().contains("graph"), "{p}");
    // Params for cluster ask for clustering again: the stage is no longer skipped.
    let scene = up["scene"]["id"].as_str().unwrap();
    let (status, again) = create(
        &d.http,
        &d.base,
        scene,
        &serde_json::json!({"cluster": {"method": "kmeans"}, "graph": false}),
    )
    .await;
    assert_eq!(status, 201, "{again}");
    assert_eq!(stage(&again, "reconstruct")["state"], "skipped", "{again}");
    assert!(started(stage(&again, "cluster")), "{again}");
    follow(&d.base, again["id"].as_str().unwrap()).await;
    d.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_chain_without_perception_clusters_the_gaussians_on_their_colour() {
    if !have_gpu() {
        return;
    }
    let d = TestDaemon::start(|_| {}).await;
    let (_synth, scene) = upload_tiny(&d, 23).await;
    // ingest → reconstruct (no masks) → cluster, with these cluster params.
    let chain = |cluster: serde_json::Value| {
        serde_json::json!({
            "perceive": false,
            "graph": false,
            "reconstruct": {"instance_masks": false, "iterations": 60, "sh_degree": 0},
            "cluster": cluster,
        })
    };
    let (status, p) = create(&d.http, &d.base, &scene, &chain(serde_json::json!(true))).await;
    assert_eq!(status, 201, "{p}");
    assert_eq!(stage(&p, "reconstruct")["params"]["instance_masks"], false);
    let id = p["id"].as_str().unwrap().to_string();
    follow(&d.base, &id).await;
    let p = get_json(&d.http, d.url(&format!("/v1/pipelines/{id}"))).await;
    assert_eq!(p["state"], "succeeded", "{p}");
    for (kind, state) in [
        ("ingest", "succeeded"),
        ("perceive", "skipped"),
        ("reconstruct", "succeeded"),
        ("cluster", "succeeded"),
        ("graph", "skipped"),
    ] {
        assert_eq!(stage(&p, kind)["state"], state, "{kind}: {p}");
    }
    let rec = stage(&p, "reconstruct")["job_id"].as_str().unwrap();
    let rec = get_json(&d.http, d.url(&format!("/v1/jobs/{rec}"))).await;
    assert_eq!(rec["metrics"]["feature_dim"], 0, "{rec}");
    let job = stage(&p, "cluster")["job_id"].as_str().unwrap();
    let job = get_json(&d.http, d.url(&format!("/v1/jobs/{job}"))).await;
    assert_eq!(job["metrics"]["features"], "colour", "{job}");
    let n = job["metrics"]["n_gaussians"].as_u64().unwrap();
    let k = job["metrics"]["n_clusters"].as_u64().unwrap();
    assert!(k >= 1 && n > 0, "{job}");
    // The clusters are stored: one row per cluster, their sizes covering every Gaussian, and
    // each row's mean feature is a colour (3 channels in [0, 1]).
    let rows = get_json(&d.http, d.url(&format!("/v1/scenes/{scene}/clusters"))).await;
    let rows = rows["clusters"].as_array().unwrap().clone();
    assert_eq!(rows.len() as u64, k, "{job}");
    assert_eq!(
        rows.iter()
            .map(|r| r["size"].as_u64().unwrap())
            .sum::<u64>(),
        n
    );
    for r in &rows {
        let f = r["centre_feature"].as_array().unwrap();
        assert_eq!(f.len(), 3, "{r}");
        assert!(
            f.iter().all(|c| (0.0..=1.0).contains(&c.as_f64().unwrap())),
            "{r}"
        );
    }
    // Asking for instance features on these Gaussians (the same reconstruct, skipped by its
    // fingerprint) fails the cluster stage and says why.
    let (status, again) = create(
        &d.http,
        &d.base,
        &scene,
        &chain(serde_json::json!({"features": "instance"})),
    )
    .await;
    assert_eq!(status, 201, "{again}");
    assert_eq!(stage(&again, "reconstruct")["state"], "skipped", "{again}");
    let again_id = again["id"].as_str().unwrap().to_string();
    follow(&d.base, &again_id).await;
    let again = get_json(&d.http, d.url(&format!("/v1/pipelines/{again_id}"))).await;
    assert_eq!(again["state"], "failed", "{again}");
    assert!(
        again["error"]
            .as_str()
            .unwrap()
            .contains("instance features"),
        "{again}"
    );
    // A bad value is refused before anything is queued, naming the key.
    let (status, bad) = create(
        &d.http,
        &d.base,
        &scene,
        &serde_json::json!({"cluster": {"features": "rgb"}}),
    )
    .await;
    assert_eq!(status, 400, "{bad}");
    let msg = bad["error"]["message"].as_str().unwrap();
    assert!(msg.contains("features") && msg.contains("rgb"), "{msg}");
    d.stop().await;
}
