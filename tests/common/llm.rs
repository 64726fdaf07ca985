//! A real OpenAI-compatible LLM server for tests: llama-cpp-python's server running
//! SmolLM2-135M-Instruct (both installed by `scripts/setup_models.sh`). Started on a free
//! 127.0.0.1 port, ready once `/v1/models` answers 200 (polled, with a deadline), killed on drop.
//! Any test file: `mod common;` then `common::llm::LlmServer::start()` or `common::llm::shared()`.
//!
//! The server runs under a small shell watchdog that also stops it when the test process exits,
//! so a shared instance (never dropped) does not outlive the test binary.
#![allow(dead_code)]

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

pub struct LlmServer {
    child: Child,
    pub port: u16,
    /// `http://127.0.0.1:PORT`
    pub base_url: String,
    pub model: PathBuf,
    pub log: PathBuf,
}

fn missing(what: &str) -> Option<LlmServer> {
    super::skip(
        &format!("the LLM server cannot start: {what}"),
        "run scripts/setup_models.sh and source its env.sh",
    )
}

fn http_status(port: u16, path: &str) -> Option<u16> {
    let mut s =
        TcpStream::connect_timeout(&([127, 0, 0, 1], port).into(), Duration::from_millis(500))
            .ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    write!(s, "GET {path} HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n").ok()?;
    let mut buf = [0u8; 64];
    let n = s.read(&mut buf).ok()?;
    let head = String::from_utf8_lossy(&buf[..n]);
    head.split_whitespace().nth(1)?.parse().ok()
}

impl LlmServer {
    /// Start a server, or skip (`None`, loud) / panic under CI when it is not installed.
    pub fn start() -> Option<LlmServer> {
        let Some(model) = std::env::var_os("GG_LLM_MODEL")
            .map(PathBuf::from)
            .filter(|p| p.is_file())
        else {
            return missing("GG_LLM_MODEL does not name the SmolLM2 .gguf");
        };
        let python = std::env::var("GG_PYTHON").unwrap_or_else(|_| "python3".into());
        let ok = Command::new(&python)
            .args(["-c", "import llama_cpp.server"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status();
        if !ok.map(|s| s.success()).unwrap_or(false) {
            return missing(&format!("{python} cannot import llama_cpp.server"));
        }
        let port = TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .map(|a| a.port())
            .expect("free port");
        let log = std::env::temp_dir().join(format!("gg-llm-{}-{port}.log", std::process::id()));
        let script = format!(
            "\"$0\" -m llama_cpp.server --model \"$1\" --host 127.0.0.1 --port {port} --n_ctx 2048 >\"$2\" 2>&1 & c=$!; \
             trap 'kill $c 2>/dev/null; exit 0' TERM INT; \
             while kill -0 {parent} 2>/dev/null && kill -0 $c 2>/dev/null; do sleep 1; done; kill $c 2>/dev/null; wait $c",
            parent = std::process::id()
        );
        let child = Command::new("sh")
            .args(["-c", &script, &python])
            .arg(&model)
            .arg(&log)
            .stdin(Stdio::null())
            .spawn()
            .expect("spawn sh");
        let mut server = LlmServer {
            child,
            port,
            base_url: format!("http://127.0.0.1:{port}"),
            model,
            log,
        };
        let deadline = Instant::now() + Duration::from_secs(120);
        loop {
            if http_status(port, "/v1/models") == Some(200) {
                return Some(server);
            }
            if let Ok(Some(status)) = server.child.try_wait() {
                let log = std::fs::read_to_string(&server.log).unwrap_or_default();
                panic!("LLM server exited ({status}) before it was ready; log:\n{log}");
            }
            if Instant::now() > deadline {
                let log = std::fs::read_to_string(&server.log).unwrap_or_default();
                panic!("LLM server not ready after 120 s; log:\n{log}");
            }
            // The poll interval between readiness checks (the server's own signal), not a wait
            // that stands in for readiness.
            #[allow(clippy::disallowed_methods)]
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Drop for LlmServer {
    fn drop(&mut self) {
        // SIGTERM to the watchdog shell, which kills the server and exits.
        let _ = Command::new("kill")
            .arg(self.child.id().to_string())
            .status();
        let _ = self.child.wait();
    }
}

/// One server per test process, started on first use.
pub fn shared() -> Option<&'static LlmServer> {
    static SERVER: OnceLock<Option<LlmServer>> = OnceLock::new();
    SERVER.get_or_init(LlmServer::start).as_ref()
}
