//! The page of our own, for people without Foxglove: static files compiled into the binary
//! (`web/`, no CDN) and `config.json`, which tells the page the WebSocket server's port. The
//! page speaks the same Foxglove WebSocket protocol as any other client.

use crate::ViewError;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

const INDEX: &str = include_str!("../web/index.html");
const SCRIPT: &str = include_str!("../web/view.js");

/// The page's HTTP server, on its own thread.
pub struct Page {
    pub addr: SocketAddr,
    stop: Arc<AtomicBool>,
    requests: Arc<AtomicU64>,
    thread: Option<std::thread::JoinHandle<()>>,
}

fn header(name: &str, value: &str) -> tiny_http::Header {
    tiny_http::Header::from_bytes(name.as_bytes(), value.as_bytes())
        .expect("static header names and values are valid")
}

impl Page {
    /// Serve the page at `addr`; it connects to the WebSocket server on `ws_port` of the host it
    /// was loaded from.
    pub fn start(addr: SocketAddr, ws_port: u16) -> Result<Self, ViewError> {
        let server = tiny_http::Server::http(addr).map_err(|e| ViewError::Bind {
            addr: addr.to_string(),
            message: e.to_string(),
        })?;
        let addr = server
            .server_addr()
            .to_ip()
            .ok_or_else(|| ViewError::Server("the page's server has no IP address".into()))?;
        let stop = Arc::new(AtomicBool::new(false));
        let requests = Arc::new(AtomicU64::new(0));
        let config = serde_json::json!({ "ws_port": ws_port }).to_string();
        let (s, n) = (stop.clone(), requests.clone());
        let thread = std::thread::Builder::new()
            .name("view-page".into())
            .spawn(move || {
                while !s.load(Ordering::Relaxed) {
                    let Ok(Some(req)) = server.recv_timeout(std::time::Duration::from_millis(100))
                    else {
                        continue;
                    };
                    n.fetch_add(1, Ordering::Relaxed);
                    let path = req.url().split('?').next().unwrap_or("").to_string();
                    let (body, ty, status) = match path.as_str() {
                        "/" | "/index.html" => (INDEX.to_string(), "text/html; charset=utf-8", 200),
                        "/view.js" => (SCRIPT.to_string(), "text/javascript; charset=utf-8", 200),
                        "/config.json" => (config.clone(), "application/json", 200),
                        // browsers ask for it; no icon, and no error in their console
                        "/favicon.ico" => (String::new(), "image/x-icon", 204),
                        _ => (
                            format!("no such file: {path}\n"),
                            "text/plain; charset=utf-8",
                            404,
                        ),
                    };
                    let resp = tiny_http::Response::from_string(body)
                        .with_status_code(status)
                        .with_header(header("Content-Type", ty))
                        .with_header(header("Cache-Control", "no-store"));
                    // a client that went away is its own loss
                    let _ = req.respond(resp);
                }
            })
            .map_err(|e| ViewError::Server(format!("page thread: {e}")))?;
        Ok(Self {
            addr,
            stop,
            requests,
            thread: Some(thread),
        })
    }

    /// Requests served so far.
    pub fn requests(&self) -> u64 {
        self.requests.load(Ordering::Relaxed)
    }

    pub fn stop(mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
