//! Shared set-up of the integration tests. Every test file says `mod common;` and takes what
//! it needs from here:
//!
//! - this module: the real data folder ([`data_dir`]), the one skip rule ([`skip`]), a real
//!   daemon ([`TestDaemon`]: SQLite file in a temp dir, REST and gRPC on 127.0.0.1:0) and the
//!   REST request helpers ([`json`], [`submit`], [`get_json`]);
//! - [`splat`]: a GPU context and synthetic splat scenes with exact renders;
//! - [`perceive`]: the model cache `scripts/setup_models.sh` prepared;
//! - [`eval`]: synthetic rooms and the real MiniLM encoder;
//! - [`scene`]: scratch copies of the fox dataset to corrupt;
//! - [`llm`]: a real OpenAI-compatible LLM server (SmolLM2 through llama.cpp);
//! - [`store`]: a store in a temp dir with empty scenes.
#![allow(dead_code)]

pub mod eval;
pub mod llm;
pub mod perceive;
pub mod scene;
pub mod splat;
pub mod store;

use std::path::{Path, PathBuf};

use gaussiangraph::api::server::Daemon;
use gaussiangraph::config::Settings;
use gaussiangraph::jobs::Registry;

/// The shared data folder (`GG_DATA_DIR`, default `../shared/data`).
pub fn data_dir() -> PathBuf {
    std::env::var_os("GG_DATA_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data")))
}

pub fn fox_dir() -> PathBuf {
    data_dir().join("fox")
}

/// True under `CI=true` (or `CI=1`), where a missing prerequisite fails the test.
pub fn ci() -> bool {
    std::env::var("CI")
        .map(|v| v == "true" || v == "1")
        .unwrap_or(false)
}

/// The one rule for a test whose prerequisite is missing (`what`; `fix` says how to get it):
/// under `CI=true` it panics, so CI cannot pass a test it did not run; elsewhere it prints a
/// loud banner and returns `None`, so callers write `let Some(x) = … else { return };`.
pub fn skip<T>(what: &str, fix: &str) -> Option<T> {
    if ci() {
        panic!("CI=true and a test prerequisite is missing: {what} ({fix})");
    }
    eprintln!("\n!!!!! SKIPPING: {what} ({fix}) !!!!!\n");
    None
}

/// The status and JSON body of a response (`null` when the body is not JSON).
pub async fn json(resp: reqwest::Response) -> (u16, serde_json::Value) {
    let status = resp.status().as_u16();
    (status, resp.json().await.unwrap_or(serde_json::Value::Null))
}

/// `GET url` → its JSON body (the status must be a success).
pub async fn get_json(http: &reqwest::Client, url: String) -> serde_json::Value {
    let (status, body) = json(http.get(&url).send().await.expect("GET")).await;
    assert!((200..300).contains(&status), "GET {url}: {status} {body}");
    body
}

/// Submits a job through the daemon at `base`; returns (status, body).
pub async fn submit(
    http: &reqwest::Client,
    base: &str,
    scene: &str,
    kind: &str,
    params: serde_json::Value,
) -> (u16, serde_json::Value) {
    json(
        http.post(format!("{base}/v1/scenes/{scene}/jobs"))
            .json(&serde_json::json!({ "kind": kind, "params": params }))
            .send()
            .await
            .expect("POST jobs"),
    )
    .await
}

/// Settings for a test daemon in `dir`: ephemeral ports, one worker, fast polling.
pub fn test_settings(dir: &Path) -> Settings {
    let mut s = Settings::default();
    s.server.http_addr = "127.0.0.1:0".parse().unwrap();
    s.server.grpc_addr = "127.0.0.1:0".parse().unwrap();
    s.server.shutdown_grace_secs = 5;
    s.storage.data_dir = dir.join("data");
    s.workers.gpu = 1;
    // A lease long enough that a worker on a loaded 2-core machine never misses its heartbeat
    // (one every lease / 3); no test waits for a lease to expire (they stop daemons gracefully,
    // which releases the lease).
    s.queue.lease_secs = 30.0;
    s.queue.poll_ms = 50;
    s.queue.retry_base_ms = 50;
    s
}

pub struct TestDaemon {
    pub daemon: Option<Daemon>,
    pub dir: tempfile::TempDir,
    pub base: String,
    pub grpc: String,
    pub http: reqwest::Client,
}

impl TestDaemon {
    pub async fn start(mutate: impl FnOnce(&mut Settings)) -> TestDaemon {
        Self::start_with(mutate, Registry::standard()).await
    }

    pub async fn start_with(mutate: impl FnOnce(&mut Settings), registry: Registry) -> TestDaemon {
        let dir = tempfile::tempdir().unwrap();
        let mut s = test_settings(dir.path());
        mutate(&mut s);
        let daemon = Daemon::start_with(s, registry)
            .await
            .expect("daemon starts");
        let base = format!("http://{}", daemon.http_addr);
        let grpc = format!("http://{}", daemon.grpc_addr);
        TestDaemon {
            daemon: Some(daemon),
            dir,
            base,
            grpc,
            // No pooled connections: the server may close an upload's connection after an
            // early answer (before reading the whole body), and reusing it would fail the
            // next request of the test with a spurious IncompleteMessage.
            http: reqwest::Client::builder()
                .pool_max_idle_per_host(0)
                .build()
                .expect("http client"),
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{}", self.base, path)
    }

    pub fn data(&self) -> PathBuf {
        self.dir.path().join("data")
    }

    pub async fn stop(mut self) {
        if let Some(d) = self.daemon.take() {
            d.shutdown().await;
        }
    }

    /// Follows `/v1/jobs/{id}/events` until the stream ends; returns every event.
    pub async fn events(&self, id: &str) -> Vec<serde_json::Value> {
        let client = gaussiangraph::api::client::Client::new(&self.base, None);
        let mut out = Vec::new();
        client
            .watch(id, |e| out.push(e.clone()))
            .await
            .expect("watch");
        out
    }

    /// Files and folders left under the data dir's `scenes/` and `tmp/` (for "store unchanged").
    pub fn blob_entries(&self) -> Vec<String> {
        let mut out = Vec::new();
        for sub in ["scenes", "tmp"] {
            let p = self.data().join(sub);
            if let Ok(rd) = std::fs::read_dir(&p) {
                for e in rd.flatten() {
                    out.push(format!("{sub}/{}", e.file_name().to_string_lossy()));
                }
            }
        }
        out.sort();
        out
    }
}

/// A tar of the fox dataset with one pose format: `"colmap"` (sparse/0) or `"transforms"`.
/// `max_images` keeps only the first N images (and their poses stay; missing ones warn).
pub fn fox_tar(format: &str) -> Vec<u8> {
    let fox = fox_dir();
    let mut b = tar::Builder::new(Vec::new());
    b.append_dir_all("images", fox.join("images")).unwrap();
    match format {
        "colmap" => b.append_dir_all("sparse", fox.join("sparse")).unwrap(),
        "transforms" => b
            .append_path_with_name(fox.join("transforms.json"), "transforms.json")
            .unwrap(),
        other => panic!("unknown format {other}"),
    }
    b.into_inner().unwrap()
}

/// Builds a tar from (path, bytes) entries.
pub fn tar_of(entries: &[(&str, Vec<u8>)]) -> Vec<u8> {
    let mut b = tar::Builder::new(Vec::new());
    for (path, data) in entries {
        let mut h = tar::Header::new_gnu();
        h.set_size(data.len() as u64);
        h.set_mode(0o644);
        h.set_cksum();
        b.append_data(&mut h, path, data.as_slice()).unwrap();
    }
    b.into_inner().unwrap()
}

/// Uploads a tar body; returns (status, JSON body).
pub async fn upload_tar(d: &TestDaemon, tar: Vec<u8>, query: &str) -> (u16, serde_json::Value) {
    let resp = d
        .http
        .post(d.url(&format!("/v1/scenes{query}")))
        .header("content-type", "application/x-tar")
        .body(tar)
        .send()
        .await
        .unwrap();
    let status = resp.status().as_u16();
    (status, resp.json().await.unwrap_or(serde_json::Value::Null))
}

/// Whether the daemon's workers will find a wgpu adapter; when not, a loud skip (a panic under
/// `CI=true`).
pub fn have_gpu() -> bool {
    gaussiangraph::jobs::gpu_count() > 0
        || skip::<()>("no wgpu adapter", "install mesa-vulkan-drivers (lavapipe)").is_some()
}

/// The synthetic tiny scene (8 views of 96×72, COLMAP + transforms + the ground truth the
/// oracle reads) as a tar; the folder lives as long as the returned guard.
pub fn tiny_tar(seed: u64) -> (tempfile::TempDir, Vec<u8>) {
    let (dir, _) = eval::synth_tiny(seed);
    let mut b = tar::Builder::new(Vec::new());
    b.append_dir_all(".", dir.path()).unwrap();
    let tar = b.into_inner().unwrap();
    (dir, tar)
}

/// Uploads the tiny scene of `seed` to `d` without ingest; returns the folder guard and the
/// scene id.
pub async fn upload_tiny(d: &TestDaemon, seed: u64) -> (tempfile::TempDir, String) {
    let (dir, tar) = tiny_tar(seed);
    let (status, body) = upload_tar(d, tar, "?ingest=false").await;
    assert_eq!(status, 201, "{body}");
    (dir, body["scene"]["id"].as_str().unwrap().to_string())
}

/// A daemon on the data directory under `dir` (the test settings, then `mutate`), for tests
/// that stop it and start another on the same data; returns it and its REST base URL.
pub async fn start_in(dir: &Path, mutate: impl FnOnce(&mut Settings)) -> (Daemon, String) {
    let mut s = test_settings(dir);
    mutate(&mut s);
    let daemon = Daemon::start_with(s, Registry::standard())
        .await
        .expect("daemon starts");
    let base = format!("http://{}", daemon.http_addr);
    (daemon, base)
}

/// Uploads `tar` (no ingest) to the daemon at `base`; returns the new scene's id.
pub async fn upload_tar_at(http: &reqwest::Client, base: &str, tar: Vec<u8>) -> String {
    upload_tar_with(http, base, "?ingest=false", tar).await
}

/// Uploads `tar` with the query string `query` (e.g. `"?name=tiny&ingest=false"`) through
/// `http` (a client with a token, where the daemon wants one); asserts 201 and returns the new
/// scene's id.
pub async fn upload_tar_with(
    http: &reqwest::Client,
    base: &str,
    query: &str,
    tar: Vec<u8>,
) -> String {
    let resp = http
        .post(format!("{base}/v1/scenes{query}"))
        .header("content-type", "application/x-tar")
        .body(tar)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 201);
    resp.json::<serde_json::Value>().await.unwrap()["scene"]["id"]
        .as_str()
        .unwrap()
        .to_string()
}

/// Uploads `ply` as scene `name` through `http` (`d.http`, or a client with a token) and
/// stores `graph` as its scene graph directly; returns the scene id.
pub async fn upload_with_graph(
    d: &TestDaemon,
    http: &reqwest::Client,
    name: &str,
    ply: Vec<u8>,
    graph: &gaussiangraph::graph::SceneGraph,
) -> String {
    let resp = http
        .post(d.url(&format!("/v1/scenes?name={name}")))
        .header("content-type", "application/octet-stream")
        .body(ply)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 201);
    let id = resp.json::<serde_json::Value>().await.unwrap()["scene"]["id"]
        .as_str()
        .unwrap()
        .to_string();
    d.daemon
        .as_ref()
        .unwrap()
        .app
        .store
        .replace_graph(&id, graph)
        .await
        .expect("graph stored");
    id
}

/// A JSON array of ids (e.g. a segmentation answer's `selected` Gaussians), sorted.
pub fn sorted_ids(v: &serde_json::Value) -> Vec<u64> {
    let mut out: Vec<u64> = v
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect();
    out.sort_unstable();
    out
}
