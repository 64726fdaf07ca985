//! The operator page (`GET /`) in a real headless Chromium, driven through chromedriver with the
//! W3C WebDriver HTTP protocol (plain `reqwest`), against a real daemon with a bearer token.
//!
//! One test walks what an operator does: the page loads and asks for the token (every data call
//! is refused without it); with the token it lists the scenes; a `reconstruct` job submitted on
//! the synthetic `tiny` scene shows its progress changing live (the page reads the job's event
//! stream); on the synthetic `room` (its graph built from the ground truth with real MiniLM
//! features, as in `tests/query.rs`) the graph appears as a picture and a list, and a
//! segmentation and a grounding query typed into the page show the daemon's answer and a
//! highlighted render.
//!
//! `GG_PAGE_SCREENSHOT=FILE` saves a screenshot of the page at the end.
//!
//! Needs Debian's `chromium` and `chromedriver` (override with `GG_CHROMIUM`,
//! `GG_CHROMEDRIVER`), a wgpu adapter (lavapipe), and MiniLM (`scripts/setup_models.sh`): a
//! missing one skips loudly, and fails under `CI=true`.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::TestDaemon;
use gaussiangraph::eval::queries::{gt_cloud, gt_graph, gt_without_render};
use gaussiangraph::perceive::config::TextModelConfig;
use serde_json::{Value, json};

const TOKEN: &str = "operator-page-token";

fn skip<T>(what: &str, fix: &str) -> Option<T> {
    common::skip(what, fix)
}

fn binary(env: &str, default: &str) -> Option<PathBuf> {
    let p = std::env::var_os(env)
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(default));
    if p.is_file() {
        Some(p)
    } else {
        skip(
            &format!("{} is missing (set {env} to another path)", p.display()),
            "apt-get install chromium chromium-driver",
        )
    }
}

fn minilm_config() -> Option<TextModelConfig> {
    let ort = std::env::var_os("ORT_DYLIB_PATH").is_some_and(|p| Path::new(&p).is_file());
    let dir = std::env::var_os("GG_MODEL_DIR").map(PathBuf::from);
    match (ort, dir) {
        (true, Some(d)) if d.join("minilm/model.onnx").is_file() => {
            Some(common::perceive::minilm_text(&d))
        }
        _ => skip(
            "MiniLM (GG_MODEL_DIR/minilm) or ONNX Runtime (ORT_DYLIB_PATH) is missing",
            "run scripts/setup_models.sh and source its env.sh",
        ),
    }
}

// ---------------------------------------------------------------- WebDriver over HTTP

/// A chromedriver process (its own process group, so Chromium goes with it) and one session.
struct Driver {
    child: Child,
    base: String,
    session: String,
    http: reqwest::Client,
    log: PathBuf,
    _dir: tempfile::TempDir,
}

/// The W3C web element reference key.
const ELEMENT: &str = "element-6066-11e4-a52e-4f735466cecf";

impl Driver {
    async fn start(chromedriver: &Path, chromium: &Path) -> Driver {
        use std::os::unix::process::CommandExt;
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("chromedriver.log");
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let child = Command::new(chromedriver)
            .arg(format!("--port={port}"))
            .arg(format!("--log-path={}", log.display()))
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .process_group(0)
            .spawn()
            .expect("chromedriver starts");
        let http = reqwest::Client::builder()
            .timeout(Duration::from_secs(120))
            .build()
            .unwrap();
        let base = format!("http://127.0.0.1:{port}");
        let mut d = Driver {
            child,
            base,
            session: String::new(),
            http,
            log,
            _dir: dir,
        };
        // Ready when /status says so.
        let http = d.http.clone();
        let status = format!("{}/status", d.base);
        d.wait("chromedriver ready", Duration::from_secs(60), || {
            let http = http.clone();
            let status = status.clone();
            async move {
                let r = http.get(&status).send().await.ok()?;
                let v: Value = r.json().await.ok()?;
                v["value"]["ready"].as_bool().filter(|r| *r).map(|_| ())
            }
        })
        .await;
        let profile = d._dir.path().join("profile");
        let caps = json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "goog:chromeOptions": {
                "binary": chromium.to_string_lossy(),
                "args": ["--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                         "--disable-gpu", "--window-size=1400,1100",
                         format!("--user-data-dir={}", profile.display())],
            },
        }}});
        let v = d.raw("POST", "/session", Some(caps)).await;
        d.session = v["sessionId"]
            .as_str()
            .unwrap_or_else(|| panic!("no session: {v}"))
            .to_string();
        d
    }

    /// One WebDriver command; the `value` of its answer, or a panic naming the error.
    async fn raw(&self, method: &str, path: &str, body: Option<Value>) -> Value {
        let url = format!("{}{}", self.base, path);
        let req = match method {
            "GET" => self.http.get(&url),
            "DELETE" => self.http.delete(&url),
            _ => self.http.post(&url).json(&body.unwrap_or(json!({}))),
        };
        let resp = req
            .send()
            .await
            .unwrap_or_else(|e| panic!("{method} {path}: {e}"));
        let status = resp.status();
        let v: Value = resp.json().await.unwrap_or(Value::Null);
        if !status.is_success() {
            panic!(
                "WebDriver {method} {path}: {status} {v}\n{}",
                self.log_tail()
            );
        }
        v["value"].clone()
    }

    async fn cmd(&self, method: &str, path: &str, body: Option<Value>) -> Value {
        let p = format!("/session/{}{}", self.session, path);
        self.raw(method, &p, body).await
    }

    async fn goto(&self, url: &str) {
        self.cmd("POST", "/url", Some(json!({ "url": url }))).await;
    }

    /// Runs `script` (a function body) in the page; its return value.
    async fn js(&self, script: &str, args: Value) -> Value {
        self.cmd(
            "POST",
            "/execute/sync",
            Some(json!({"script": script, "args": args})),
        )
        .await
    }

    async fn element(&self, css: &str) -> String {
        let v = self
            .cmd(
                "POST",
                "/element",
                Some(json!({"using": "css selector", "value": css})),
            )
            .await;
        v[ELEMENT]
            .as_str()
            .unwrap_or_else(|| panic!("no element {css}: {v}"))
            .to_string()
    }

    /// Finds and clicks `css`; an element the page replaced between the two (a "stale element
    /// reference") is found again, until a deadline.
    async fn click(&self, css: &str) {
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let e = self.element(css).await;
            let path = format!("/session/{}/element/{e}/click", self.session);
            let resp = self
                .http
                .post(format!("{}{}", self.base, path))
                .json(&json!({}))
                .send()
                .await
                .unwrap_or_else(|err| panic!("click {css}: {err}"));
            let status = resp.status();
            let v: Value = resp.json().await.unwrap_or(Value::Null);
            if status.is_success() {
                return;
            }
            let stale = v["value"]["error"] == "stale element reference";
            assert!(
                stale && Instant::now() < deadline,
                "click {css}: {status} {v}\n{}",
                self.log_tail()
            );
        }
    }

    /// Clears a text field and types into it, as a user would.
    async fn type_into(&self, css: &str, text: &str) {
        let e = self.element(css).await;
        self.cmd("POST", &format!("/element/{e}/clear"), None).await;
        self.cmd(
            "POST",
            &format!("/element/{e}/value"),
            Some(json!({ "text": text })),
        )
        .await;
    }

    /// Evaluates `script` until it returns something other than null, false or "" (or panics at
    /// the deadline with the page's text and error box).
    async fn wait_js(&self, what: &str, timeout: Duration, script: &str) -> Value {
        self.wait(what, timeout, || async move {
            let v = self.js(script, json!([])).await;
            match &v {
                Value::Null | Value::Bool(false) => None,
                Value::String(s) if s.is_empty() => None,
                _ => Some(v),
            }
        })
        .await
    }

    /// Polls `probe` every 100 ms until it gives `Some`, at most `timeout`.
    async fn wait<T, F, Fut>(&self, what: &str, timeout: Duration, mut probe: F) -> T
    where
        F: FnMut() -> Fut,
        Fut: std::future::Future<Output = Option<T>>,
    {
        let deadline = Instant::now() + timeout;
        let mut tick = tokio::time::interval(Duration::from_millis(100));
        loop {
            tick.tick().await;
            if let Some(v) = probe().await {
                return v;
            }
            if Instant::now() > deadline {
                let page = if self.session.is_empty() {
                    String::new()
                } else {
                    self.js(
                        "return document.querySelector('#error').textContent + '\\n---\\n' + document.body.innerText.slice(0, 1500);",
                        json!([]),
                    )
                    .await
                    .as_str()
                    .unwrap_or_default()
                    .to_string()
                };
                panic!(
                    "timed out after {timeout:?} waiting for {what}\npage:\n{page}\n{}",
                    self.log_tail()
                );
            }
        }
    }

    fn log_tail(&self) -> String {
        let text = std::fs::read_to_string(&self.log).unwrap_or_default();
        let tail: Vec<&str> = text.lines().rev().take(12).collect();
        let tail: Vec<&str> = tail.into_iter().rev().collect();
        format!("chromedriver log (tail):\n{}", tail.join("\n"))
    }

    async fn quit(mut self) {
        if !self.session.is_empty() {
            let p = format!("/session/{}", self.session);
            let _ = self.http.delete(format!("{}{}", self.base, p)).send().await;
            self.session.clear();
        }
    }
}

impl Drop for Driver {
    fn drop(&mut self) {
        // chromedriver and the Chromium it started share the process group we gave it.
        let _ = Command::new("kill")
            .arg("--")
            .arg(format!("-{}", self.child.id()))
            .status();
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

// ---------------------------------------------------------------- the daemon side

/// A client that sends the token.
fn authed() -> reqwest::Client {
    let mut h = reqwest::header::HeaderMap::new();
    h.insert(
        reqwest::header::AUTHORIZATION,
        format!("Bearer {TOKEN}").parse().unwrap(),
    );
    reqwest::Client::builder()
        .default_headers(h)
        .pool_max_idle_per_host(0)
        .build()
        .unwrap()
}

async fn post_json(http: &reqwest::Client, url: String, body: Value) -> Value {
    let r = http.post(&url).json(&body).send().await.unwrap();
    let status = r.status();
    let v: Value = r.json().await.unwrap_or(Value::Null);
    assert!(status.is_success(), "POST {url}: {status} {v}");
    v
}

/// The embedded page is self-contained and cannot bypass the token: it names only its own
/// assets, loads nothing from another host, and its one `fetch` is the one that adds the header.
#[test]
fn page_assets_are_self_contained_and_every_call_sends_the_token() {
    use gaussiangraph::api::page::{APP_JS, INDEX_HTML, STYLE_CSS};
    assert!(INDEX_HTML.contains("/ui/app.js") && INDEX_HTML.contains("/ui/style.css"));
    for text in [INDEX_HTML, APP_JS, STYLE_CSS] {
        // The SVG namespace is a name, not a request.
        let text = text.replace("\"http://www.w3.org/2000/svg\"", "");
        assert!(
            !text.contains("http://") && !text.contains("https://") && !text.contains("//cdn"),
            "no external URL"
        );
    }
    assert_eq!(
        APP_JS.matches("fetch(").count(),
        1,
        "one fetch, inside api()"
    );
    assert!(
        !APP_JS.contains("EventSource("),
        "EventSource cannot send the header"
    );
    assert!(APP_JS.contains("headers.set(\"Authorization\", \"Bearer \" + t)"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn operator_page_shows_scenes_live_job_progress_graph_and_query_answers() {
    let Some(chromium) = binary("GG_CHROMIUM", "/usr/bin/chromium") else {
        return;
    };
    let Some(chromedriver) = binary("GG_CHROMEDRIVER", "/usr/bin/chromedriver") else {
        return;
    };
    if gaussiangraph::jobs::gpu_count() == 0 {
        skip::<()>("no wgpu adapter", "install mesa-vulkan-drivers (lavapipe)");
        return;
    }
    let Some(text) = minilm_config() else { return };

    // The room: ground-truth graph with MiniLM node features, a Gaussian cloud whose clusters
    // are the objects (as tests/query.rs).
    let enc = gaussiangraph::perceive::text::TextEncoder::load(&text.model, &text.tokenizer)
        .expect("MiniLM loads");
    let gt = gt_without_render("room", 1).expect("room ground truth");
    let graph = gt_graph(&gt, &enc).expect("GT graph");
    let ply = gaussiangraph::scene::write_ply(&gt_cloud(&gt, 20_000));

    let d = TestDaemon::start(move |s| {
        s.auth.tokens = vec![TOKEN.into()];
        s.perceive.text = Some(text);
    })
    .await;
    let http = authed();

    // `/` is public and holds no data; the API behind it wants the token.
    let r = d.http.get(d.url("/")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert!(
        r.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("text/html")
    );
    assert!(r.text().await.unwrap().contains("/ui/app.js"));
    for asset in ["/ui/app.js", "/ui/style.css"] {
        let r = d.http.get(d.url(asset)).send().await.unwrap();
        assert_eq!(r.status(), 200, "{asset}");
    }
    let r = d.http.get(d.url("/v1/scenes")).send().await.unwrap();
    assert_eq!(r.status(), 401);

    // Two scenes: the room (Gaussians + graph) and tiny (posed images, to train).
    let room_id = common::upload_with_graph(&d, &http, "room", ply, &graph).await;
    let (_tiny_dir, tar) = common::tiny_tar(21);
    let tiny_id = common::upload_tar_with(&http, &d.base, "?name=tiny&ingest=false", tar).await;

    let t0 = Instant::now();
    let w = Driver::start(&chromedriver, &chromium).await;
    eprintln!("chromedriver + chromium session: {:?}", t0.elapsed());
    let long = Duration::from_secs(60);

    // Without a token the page says so and lists nothing.
    w.goto(&d.url("/")).await;
    w.wait_js(
        "the page to report 401",
        long,
        "const e = document.querySelector('#error'); return !e.hidden && e.dataset.status === '401' && e.textContent;",
    )
    .await;
    let listed = w
        .js(
            "return document.querySelectorAll('#scenes li').length;",
            json!([]),
        )
        .await;
    assert_eq!(listed, json!(0));

    // With the token the scenes appear.
    w.type_into("#token", TOKEN).await;
    w.click("#token-save").await;
    let names = w
        .wait_js(
            "both scenes listed",
            long,
            "const li = [...document.querySelectorAll('#scenes li[data-scene-id]')];
             return li.length === 2 && li.map(l => l.dataset.sceneId + ' ' + l.querySelector('.name').textContent);",
        )
        .await;
    let names = names.to_string();
    for (id, name) in [(&room_id, "room"), (&tiny_id, "tiny")] {
        assert!(names.contains(&format!("{id} {name}")), "{names}");
    }
    let stored = w
        .js("return localStorage.getItem('gg.token');", json!([]))
        .await;
    assert_eq!(stored, json!(TOKEN));

    // A reconstruct job on tiny: its row appears and its progress moves while it runs.
    let job = post_json(
        &http,
        d.url(&format!("/v1/scenes/{tiny_id}/jobs")),
        json!({"kind": "reconstruct", "params": {"iterations": 300, "sh_degree": 1}}),
    )
    .await;
    let job_id = job["id"].as_str().unwrap().to_string();
    let row = format!("[data-job-id=\"{job_id}\"]");
    let probe = format!(
        "const r = document.querySelector('{row}'); return r && [r.dataset.state, Number(r.dataset.progress), r.querySelector('.msg').textContent];"
    );
    w.wait_js("the job's row", long, &probe).await;
    let mut running: Vec<f64> = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(300);
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    let final_state = loop {
        tick.tick().await;
        let v = w.js(&probe, json!([])).await;
        let state = v[0].as_str().unwrap_or_default().to_string();
        let p = v[1].as_f64().unwrap_or(0.0);
        if state == "running" && running.last() != Some(&p) {
            running.push(p);
        }
        if matches!(state.as_str(), "succeeded" | "failed" | "cancelled") {
            break (state, v);
        }
        assert!(
            Instant::now() < deadline,
            "the job did not end on the page: {v}; progress seen {running:?}"
        );
    };
    eprintln!(
        "progress seen on the page while running: {} values, {:?} … {:?}",
        running.len(),
        running.first(),
        running.last()
    );
    assert_eq!(final_state.0, "succeeded", "{:?}", final_state.1);
    let moving: Vec<&f64> = running.iter().filter(|p| **p > 0.0 && **p < 1.0).collect();
    assert!(
        moving.len() >= 2 && moving.windows(2).all(|w| w[0] < w[1]),
        "the page showed the running job's progress change: {running:?}"
    );
    assert!(
        final_state.1[2].as_str().unwrap_or_default().contains(':'),
        "stage and message shown: {:?}",
        final_state.1
    );

    // The room: its graph as a picture and as a list.
    w.click(&format!("#scenes li[data-scene-id=\"{room_id}\"]"))
        .await;
    let n_nodes = graph.nodes.len();
    let n_kept = graph.edges.iter().filter(|e| e.kept).count();
    let drawn = w
        .wait_js(
            "the room's graph",
            long,
            "const s = document.querySelector('#graph-picture');
             return s && [Number(s.dataset.nodes), Number(s.dataset.edges), s.querySelectorAll('g.node').length,
                          s.querySelectorAll('line.edge').length, document.querySelectorAll('#graph-nodes tbody tr').length];",
        )
        .await;
    assert_eq!(
        drawn,
        json!([n_nodes, n_kept, n_nodes, n_kept, n_nodes]),
        "graph drawn"
    );

    // A segmentation query typed into the page: the same selection as the API gives, and a
    // render with the selection highlighted.
    w.type_into("#query-text", "chair").await;
    w.click("#btn-segment").await;
    let seg = w
        .wait_js(
            "the segmentation answer and its render",
            Duration::from_secs(120),
            "const a = document.querySelector('#segment-answer'); const c = document.querySelector('#segment-render');
             const err = document.querySelector('#query-error');
             if (err) return ['error', err.textContent];
             return a && c && c.dataset.ready === '1' &&
               [a.dataset.selected, c.width, c.height, Number(c.dataset.covered),
                document.querySelectorAll('#graph-picture g.node.hit').length, a.textContent];",
        )
        .await;
    assert_ne!(
        seg[0],
        json!("error"),
        "the page's segmentation failed: {seg}"
    );
    let body = json!({"text": "chair"});
    let api = post_json(&http, d.url(&format!("/v1/scenes/{room_id}/segment")), body).await;
    let want = common::sorted_ids(&api["selected"]);
    assert!(!want.is_empty(), "{api}");
    let shown: Vec<u64> = seg[0]
        .as_str()
        .unwrap()
        .split(',')
        .map(|s| s.parse().unwrap())
        .collect::<Vec<u64>>();
    let mut shown_sorted = shown.clone();
    shown_sorted.sort_unstable();
    assert_eq!(shown_sorted, want, "page {seg}");
    assert_eq!(
        (seg[1].as_u64(), seg[2].as_u64()),
        (Some(480), Some(360)),
        "{seg}"
    );
    assert_eq!(
        seg[4].as_u64(),
        Some(want.len() as u64),
        "hits in the picture"
    );
    assert!(seg[3].as_u64().unwrap() > 0, "selection highlighted: {seg}");
    eprintln!("segment 'chair' on the page: {seg}");

    // A grounding expression: the page shows the API's node and a render highlighting it.
    let utterance = gt.expressions[0].utterance.clone();
    w.type_into("#query-text", &utterance).await;
    w.click("#ground-path option[value=\"spatial\"]").await;
    w.click("#btn-ground").await;
    let gr = w
        .wait_js(
            "the grounding answer and its render",
            Duration::from_secs(120),
            "const a = document.querySelector('#ground-answer'); const c = document.querySelector('#ground-render');
             const err = document.querySelector('#query-error');
             if (err) return ['error', err.textContent];
             return a && c && c.dataset.ready === '1' && [a.dataset.node, c.width, Number(c.dataset.covered), a.textContent];",
        )
        .await;
    assert_ne!(gr[0], json!("error"), "the page's grounding failed: {gr}");
    let api = post_json(
        &http,
        d.url(&format!("/v1/scenes/{room_id}/ground")),
        json!({"text": utterance, "path": "spatial"}),
    )
    .await;
    let node = api["node"]["id"].as_u64().expect("a grounded node");
    assert_eq!(gr[0], json!(node.to_string()), "page {gr} api {api}");
    assert_eq!(gr[1].as_u64(), Some(480));
    assert!(gr[2].as_u64().unwrap() > 0, "answer highlighted: {gr}");
    eprintln!("ground {utterance:?} on the page: {gr}");

    // The page made no call the daemon refused after the token was set.
    let err = w
        .js(
            "const e = document.querySelector('#error'); return e.hidden ? '' : e.textContent;",
            json!([]),
        )
        .await;
    assert_eq!(err, json!(""), "error box");

    // GG_PAGE_SCREENSHOT=FILE keeps a picture of the page as the test left it (for the docs).
    if let Some(path) = std::env::var_os("GG_PAGE_SCREENSHOT") {
        use base64::Engine;
        w.js("window.scrollTo(0, 0);", json!([])).await;
        let png = w.cmd("GET", "/screenshot", None).await;
        let png = base64::engine::general_purpose::STANDARD
            .decode(png.as_str().unwrap())
            .unwrap();
        std::fs::write(&path, png).unwrap();
    }

    w.quit().await;
    d.stop().await;
}
