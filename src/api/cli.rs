//! `serve` and the client subcommands (`scene …`, `job …`) that talk to a running daemon over
//! REST.

use std::io::Write;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use futures::StreamExt;

use crate::cli::CliResult;
use crate::config::{Overrides, Settings};

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// Optional TOML config file (layered over the defaults, under GG__* env and these flags).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// REST listen address (server.http_addr).
    #[arg(long)]
    pub http_addr: Option<SocketAddr>,
    /// gRPC listen address (server.grpc_addr).
    #[arg(long)]
    pub grpc_addr: Option<SocketAddr>,
    /// Data directory (storage.data_dir).
    #[arg(long)]
    pub data_dir: Option<PathBuf>,
    /// GPU workers (workers.gpu; 0 = one per adapter).
    #[arg(long)]
    pub workers: Option<usize>,
    /// Print the effective configuration as TOML and exit.
    #[arg(long)]
    pub print_config: bool,
}

/// Where the daemon is and how to authenticate.
#[derive(Debug, Clone, clap::Args)]
pub struct ClientArgs {
    /// Daemon REST address.
    #[arg(long, env = "GG_SERVER", default_value = "http://127.0.0.1:8080")]
    pub server: String,
    /// Bearer token, when the daemon has auth.tokens set.
    #[arg(long, env = "GG_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
}

#[derive(Debug, clap::Subcommand)]
pub enum SceneCommand {
    /// Upload a dataset folder (images/ + sparse/0 or transforms.json), an archive or a .ply.
    Upload {
        path: PathBuf,
        #[arg(long)]
        name: Option<String>,
        /// Refuse the dataset if a pose names a missing image.
        #[arg(long)]
        strict: bool,
        /// Do not queue the ingest job.
        #[arg(long)]
        no_ingest: bool,
        /// Watch the ingest job until it ends.
        #[arg(long)]
        watch: bool,
        #[command(flatten)]
        client: ClientArgs,
    },
    /// List scenes.
    List {
        #[command(flatten)]
        client: ClientArgs,
    },
    /// Show one scene.
    Get {
        id: String,
        #[command(flatten)]
        client: ClientArgs,
    },
    /// Delete a scene and its files.
    Delete {
        id: String,
        #[command(flatten)]
        client: ClientArgs,
    },
    /// Render the scene's Gaussians to a PNG (`--view I`, or `--eye x,y,z --target x,y,z`).
    Render {
        id: String,
        #[arg(long, default_value = "render.png")]
        out: PathBuf,
        #[arg(long)]
        view: Option<usize>,
        #[arg(long)]
        downscale: Option<u32>,
        #[arg(long)]
        eye: Option<String>,
        #[arg(long)]
        target: Option<String>,
        #[arg(long)]
        up: Option<String>,
        #[arg(long)]
        fov_deg: Option<f64>,
        #[arg(long)]
        width: Option<u32>,
        #[arg(long)]
        height: Option<u32>,
        /// Draw only this cluster.
        #[arg(long)]
        cluster: Option<u32>,
        #[arg(long)]
        antialias: bool,
        #[command(flatten)]
        client: ClientArgs,
    },
    /// Download the scene's Gaussians as an Inria .ply.
    Gaussians {
        id: String,
        #[arg(long, default_value = "gaussians.ply")]
        out: PathBuf,
        #[command(flatten)]
        client: ClientArgs,
    },
}

#[derive(Debug, clap::Subcommand)]
pub enum JobCommand {
    /// Submit a job for a scene.
    Submit {
        scene: String,
        kind: String,
        /// Parameters as a JSON object.
        #[arg(long, default_value = "{}")]
        params: String,
        #[command(flatten)]
        client: ClientArgs,
    },
    /// Show a job.
    Get {
        id: String,
        #[command(flatten)]
        client: ClientArgs,
    },
    /// Cancel a job.
    Cancel {
        id: String,
        #[command(flatten)]
        client: ClientArgs,
    },
    /// Watch a job with a live progress bar until it ends; exits non-zero unless it succeeded.
    Watch {
        id: String,
        #[command(flatten)]
        client: ClientArgs,
    },
}

/// Initialises `tracing` from the `[log]` settings (`RUST_LOG` wins when set).
pub fn init_tracing(log: &crate::config::LogSettings) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(&log.filter));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = if log.format == "json" {
        builder.json().try_init()
    } else {
        builder.try_init()
    };
}

fn runtime() -> std::io::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
}

pub fn serve(a: ServeArgs) -> CliResult {
    let overrides = Overrides {
        http_addr: a.http_addr,
        grpc_addr: a.grpc_addr,
        data_dir: a.data_dir,
        workers: a.workers,
    };
    let settings = Settings::load(a.config.as_deref(), &overrides)?;
    if a.print_config {
        println!("{}", toml::to_string_pretty(&settings)?);
        return Ok(());
    }
    init_tracing(&settings.log);
    runtime()?.block_on(async move {
        let daemon = super::server::Daemon::start(settings).await?;
        println!(
            "REST http://{}  gRPC {}",
            daemon.http_addr, daemon.grpc_addr
        );
        super::server::wait_for_signal().await;
        daemon.shutdown().await;
        Ok(())
    })
}

/// A small REST client for the CLI and the benchmarks.
#[derive(Clone, Debug)]
pub struct Client {
    base: String,
    token: Option<String>,
    http: reqwest::Client,
}

impl Client {
    pub fn new(base: &str, token: Option<String>) -> Client {
        Client {
            base: base.trim_end_matches('/').to_string(),
            token,
            http: reqwest::Client::new(),
        }
    }

    fn req(&self, method: reqwest::Method, path: &str) -> reqwest::RequestBuilder {
        let r = self.http.request(method, format!("{}{}", self.base, path));
        match &self.token {
            Some(t) => r.bearer_auth(t),
            None => r,
        }
    }

    /// The raw body of a successful response; an error body becomes the error's message.
    pub async fn bytes(
        &self,
        r: reqwest::RequestBuilder,
    ) -> Result<Vec<u8>, Box<dyn std::error::Error + Send + Sync>> {
        let resp = r.send().await?;
        let status = resp.status();
        let body = resp.bytes().await?;
        if !status.is_success() {
            let v: serde_json::Value = serde_json::from_slice(&body).unwrap_or_default();
            let msg = v["error"]["message"].as_str().unwrap_or("request failed");
            return Err(format!("{status}: {msg}").into());
        }
        Ok(body.to_vec())
    }

    async fn json(
        r: reqwest::RequestBuilder,
    ) -> Result<serde_json::Value, Box<dyn std::error::Error + Send + Sync>> {
        let resp = r.send().await?;
        let status = resp.status();
        let body: serde_json::Value = if status == reqwest::StatusCode::NO_CONTENT {
            serde_json::Value::Null
        } else {
            resp.json().await?
        };
        if !status.is_success() {
            let msg = body["error"]["message"]
                .as_str()
                .unwrap_or("request failed");
            return Err(format!("{status}: {msg}").into());
        }
        Ok(body)
    }

    /// Uploads a folder (as a tar stream), an archive or a `.ply`.
    pub async fn upload(
        &self,
        path: &Path,
        query: &[(&str, String)],
    ) -> Result<serde_json::Value, Box<dyn std::error::Error + Send + Sync>> {
        let (body, ct): (reqwest::Body, &str) = if path.is_dir() {
            let tar = tar_dataset(path)?;
            (reqwest::Body::from(tar), "application/x-tar")
        } else {
            let name = path.to_string_lossy().to_ascii_lowercase();
            let ct = if name.ends_with(".zip") {
                "application/zip"
            } else if name.ends_with(".tar") {
                "application/x-tar"
            } else if name.ends_with(".tar.gz") || name.ends_with(".tgz") {
                "application/gzip"
            } else if name.ends_with(".ply") {
                "application/octet-stream"
            } else {
                return Err(format!(
                    "{}: expected a folder, .zip, .tar, .tar.gz or .ply",
                    path.display()
                )
                .into());
            };
            let file = tokio::fs::File::open(path).await?;
            (
                reqwest::Body::wrap_stream(tokio_util::io::ReaderStream::new(file)),
                ct,
            )
        };
        Self::json(
            self.req(reqwest::Method::POST, "/v1/scenes")
                .query(query)
                .header("content-type", ct)
                .body(body),
        )
        .await
    }

    pub async fn get(
        &self,
        path: &str,
    ) -> Result<serde_json::Value, Box<dyn std::error::Error + Send + Sync>> {
        Self::json(self.req(reqwest::Method::GET, path)).await
    }

    pub async fn delete(
        &self,
        path: &str,
    ) -> Result<serde_json::Value, Box<dyn std::error::Error + Send + Sync>> {
        Self::json(self.req(reqwest::Method::DELETE, path)).await
    }

    pub async fn post_json(
        &self,
        path: &str,
        body: &serde_json::Value,
    ) -> Result<serde_json::Value, Box<dyn std::error::Error + Send + Sync>> {
        Self::json(self.req(reqwest::Method::POST, path).json(body)).await
    }

    /// Follows a job's SSE stream, calling `on_event` for each event, until the job ends.
    /// Returns the last event.
    pub async fn watch(
        &self,
        job_id: &str,
        mut on_event: impl FnMut(&serde_json::Value),
    ) -> Result<serde_json::Value, Box<dyn std::error::Error + Send + Sync>> {
        self.watch_until(job_id, |e| {
            on_event(e);
            true
        })
        .await
    }

    /// As [`Client::watch`], but stops early when `on_event` returns `false`.
    pub async fn watch_until(
        &self,
        job_id: &str,
        mut on_event: impl FnMut(&serde_json::Value) -> bool,
    ) -> Result<serde_json::Value, Box<dyn std::error::Error + Send + Sync>> {
        let resp = self
            .req(reqwest::Method::GET, &format!("/v1/jobs/{job_id}/events"))
            .send()
            .await?;
        if !resp.status().is_success() {
            let status = resp.status();
            let body: serde_json::Value = resp.json().await.unwrap_or_default();
            return Err(format!(
                "{status}: {}",
                body["error"]["message"]
                    .as_str()
                    .unwrap_or("request failed")
            )
            .into());
        }
        let mut stream = resp.bytes_stream();
        let mut buf = String::new();
        let mut last = serde_json::Value::Null;
        while let Some(chunk) = stream.next().await {
            buf.push_str(&String::from_utf8_lossy(&chunk?));
            while let Some(end) = buf.find("\n\n") {
                let block: String = buf.drain(..end + 2).collect();
                let data: String = block
                    .lines()
                    .filter_map(|l| l.strip_prefix("data:"))
                    .map(|l| l.strip_prefix(' ').unwrap_or(l))
                    .collect::<Vec<_>>()
                    .join("\n");
                if data.is_empty() {
                    continue;
                }
                if let Ok(ev) = serde_json::from_str::<serde_json::Value>(&data) {
                    let go_on = on_event(&ev);
                    last = ev;
                    if !go_on {
                        return Ok(last);
                    }
                }
            }
        }
        Ok(last)
    }
}

/// Packs a dataset folder's `images/`, `sparse/` and top-level `*.json` into a tar in memory.
pub fn tar_dataset(dir: &Path) -> std::io::Result<Vec<u8>> {
    let mut builder = tar::Builder::new(Vec::new());
    builder.follow_symlinks(true);
    for sub in ["images", "sparse"] {
        let p = dir.join(sub);
        if p.is_dir() {
            builder.append_dir_all(sub, &p)?;
        }
    }
    for e in std::fs::read_dir(dir)? {
        let e = e?;
        let name = e.file_name().to_string_lossy().into_owned();
        if e.file_type()?.is_file() && name.ends_with(".json") {
            builder.append_path_with_name(e.path(), &name)?;
        }
    }
    builder.into_inner()
}

fn print_json(v: &serde_json::Value) {
    println!("{}", serde_json::to_string_pretty(v).unwrap_or_default());
}

pub fn scene(c: SceneCommand) -> CliResult {
    runtime()?.block_on(async move {
        match c {
            SceneCommand::Upload {
                path,
                name,
                strict,
                no_ingest,
                watch,
                client,
            } => {
                let cl = Client::new(&client.server, client.token);
                let mut q = vec![
                    ("strict", strict.to_string()),
                    ("ingest", (!no_ingest).to_string()),
                ];
                if let Some(n) = name {
                    q.push(("name", n));
                }
                let res = cl.upload(&path, &q).await?;
                for w in res["warnings"].as_array().into_iter().flatten() {
                    eprintln!("warning: {}", w.as_str().unwrap_or_default());
                }
                print_json(&res["scene"]);
                if let Some(job) = res["ingest_job"]["id"].as_str() {
                    eprintln!("ingest job {job}");
                    if watch {
                        watch_job(&cl, job).await?;
                    }
                }
                Ok(())
            }
            SceneCommand::List { client } => {
                let cl = Client::new(&client.server, client.token);
                let res = cl.get("/v1/scenes").await?;
                println!(
                    "{:<36}  {:<10}  {:<14} {:>6} {:>9} {:>10}  name",
                    "id", "state", "format", "views", "points", "gaussians"
                );
                for s in res["scenes"].as_array().into_iter().flatten() {
                    println!(
                        "{:<36}  {:<10}  {:<14} {:>6} {:>9} {:>10}  {}",
                        s["id"].as_str().unwrap_or(""),
                        s["state"].as_str().unwrap_or(""),
                        s["format"].as_str().unwrap_or(""),
                        s["n_views"],
                        s["n_points"],
                        s["n_gaussians"],
                        s["name"].as_str().unwrap_or("")
                    );
                }
                Ok(())
            }
            SceneCommand::Get { id, client } => {
                print_json(
                    &Client::new(&client.server, client.token)
                        .get(&format!("/v1/scenes/{id}"))
                        .await?,
                );
                Ok(())
            }
            SceneCommand::Delete { id, client } => {
                Client::new(&client.server, client.token)
                    .delete(&format!("/v1/scenes/{id}"))
                    .await?;
                eprintln!("deleted {id}");
                Ok(())
            }
            SceneCommand::Render {
                id,
                out,
                view,
                downscale,
                eye,
                target,
                up,
                fov_deg,
                width,
                height,
                cluster,
                antialias,
                client,
            } => {
                let mut q: Vec<(&str, String)> = Vec::new();
                let mut add = |k, v: Option<String>| {
                    if let Some(v) = v {
                        q.push((k, v));
                    }
                };
                add("view", view.map(|v| v.to_string()));
                add("downscale", downscale.map(|v| v.to_string()));
                add("eye", eye);
                add("target", target);
                add("up", up);
                add("fov_deg", fov_deg.map(|v| v.to_string()));
                add("width", width.map(|v| v.to_string()));
                add("height", height.map(|v| v.to_string()));
                add("cluster", cluster.map(|v| v.to_string()));
                add("antialias", antialias.then(|| "true".to_string()));
                let cl = Client::new(&client.server, client.token);
                let png = cl
                    .bytes(
                        cl.req(reqwest::Method::GET, &format!("/v1/scenes/{id}/render"))
                            .query(&q),
                    )
                    .await?;
                write_file(&out, &png)?;
                eprintln!("wrote {} ({} bytes)", out.display(), png.len());
                Ok(())
            }
            SceneCommand::Gaussians { id, out, client } => {
                let cl = Client::new(&client.server, client.token);
                let ply = cl
                    .bytes(cl.req(reqwest::Method::GET, &format!("/v1/scenes/{id}/gaussians")))
                    .await?;
                write_file(&out, &ply)?;
                eprintln!("wrote {} ({} bytes)", out.display(), ply.len());
                Ok(())
            }
        }
    })
}

/// Writes via a temporary name and a rename.
fn write_file(path: &Path, bytes: &[u8]) -> CliResult {
    let tmp = path.with_extension("part");
    std::fs::write(&tmp, bytes).map_err(|e| format!("{}: {e}", tmp.display()))?;
    std::fs::rename(&tmp, path).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(())
}

async fn watch_job(cl: &Client, id: &str) -> CliResult {
    let bar = indicatif::ProgressBar::new(1000);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:40} {percent:>3}% {msg}",
        )
        .expect("valid template"),
    );
    let last = cl
        .watch(id, |ev| {
            bar.set_position((ev["progress"].as_f64().unwrap_or(0.0) * 1000.0) as u64);
            bar.set_message(format!(
                "{} {}",
                ev["state"].as_str().unwrap_or(""),
                ev["message"].as_str().unwrap_or("")
            ));
        })
        .await?;
    bar.finish();
    let job = cl.get(&format!("/v1/jobs/{id}")).await?;
    let state = job["state"].as_str().unwrap_or("");
    let _ = std::io::stderr().flush();
    if state != "succeeded" {
        let why = job["error"]
            .as_str()
            .or(last["message"].as_str())
            .unwrap_or("");
        return Err(format!("job {id} {state}: {why}").into());
    }
    print_json(&job["metrics"]);
    Ok(())
}

pub fn job(c: JobCommand) -> CliResult {
    runtime()?.block_on(async move {
        match c {
            JobCommand::Submit {
                scene,
                kind,
                params,
                client,
            } => {
                let params: serde_json::Value = serde_json::from_str(&params)
                    .map_err(|e| format!("--params: not JSON: {e}"))?;
                let cl = Client::new(&client.server, client.token);
                print_json(
                    &cl.post_json(
                        &format!("/v1/scenes/{scene}/jobs"),
                        &serde_json::json!({"kind": kind, "params": params}),
                    )
                    .await?,
                );
                Ok(())
            }
            JobCommand::Get { id, client } => {
                print_json(
                    &Client::new(&client.server, client.token)
                        .get(&format!("/v1/jobs/{id}"))
                        .await?,
                );
                Ok(())
            }
            JobCommand::Cancel { id, client } => {
                print_json(
                    &Client::new(&client.server, client.token)
                        .delete(&format!("/v1/jobs/{id}"))
                        .await?,
                );
                Ok(())
            }
            JobCommand::Watch { id, client } => {
                watch_job(&Client::new(&client.server, client.token), &id).await
            }
        }
    })
}
