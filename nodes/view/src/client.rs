//! A viewer that subscribes to every channel and counts what arrives: the load a connected
//! Foxglove or page puts on the view, for the latency bench. It speaks just enough of the
//! protocol (github.com/foxglove/ws-protocol docs/spec.md: `advertise` → `subscribe`); the
//! tests check the view against independent clients instead.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

/// A connected viewer, on its own thread until dropped.
pub struct Watcher {
    stop: Arc<AtomicBool>,
    pub messages: Arc<AtomicU64>,
    pub bytes: Arc<AtomicU64>,
    pub channels: Arc<AtomicU64>,
    thread: Option<std::thread::JoinHandle<Result<(), String>>>,
}

impl Watcher {
    /// Connect to `ws://addr` and subscribe to each channel as it is advertised.
    pub fn connect(addr: std::net::SocketAddr) -> Result<Self, String> {
        use tungstenite::client::IntoClientRequest;
        let mut req = format!("ws://{addr}")
            .into_client_request()
            .map_err(|e| e.to_string())?;
        req.headers_mut().insert(
            "Sec-WebSocket-Protocol",
            tungstenite::http::HeaderValue::from_static("foxglove.sdk.v1"),
        );
        let stream = std::net::TcpStream::connect_timeout(&addr, std::time::Duration::from_secs(5))
            .map_err(|e| format!("{addr}: {e}"))?;
        let (mut ws, _) = tungstenite::client(req, stream).map_err(|e| format!("{addr}: {e}"))?;
        ws.get_ref()
            .set_read_timeout(Some(std::time::Duration::from_millis(50)))
            .map_err(|e| e.to_string())?;
        let stop = Arc::new(AtomicBool::new(false));
        let (messages, bytes, channels) = (
            Arc::new(AtomicU64::new(0)),
            Arc::new(AtomicU64::new(0)),
            Arc::new(AtomicU64::new(0)),
        );
        let (s, m, b, c) = (
            stop.clone(),
            messages.clone(),
            bytes.clone(),
            channels.clone(),
        );
        let thread = std::thread::Builder::new()
            .name("view-watcher".into())
            .spawn(move || -> Result<(), String> {
                let mut next_id = 1u64;
                while !s.load(Ordering::Relaxed) {
                    match ws.read() {
                        Ok(tungstenite::Message::Text(t)) => {
                            let v: serde_json::Value =
                                serde_json::from_str(t.as_str()).map_err(|e| e.to_string())?;
                            if v["op"] == "advertise" {
                                let subs: Vec<serde_json::Value> = v["channels"]
                                    .as_array()
                                    .into_iter()
                                    .flatten()
                                    .map(|ch| {
                                        next_id += 1;
                                        serde_json::json!({"id": next_id, "channelId": ch["id"]})
                                    })
                                    .collect();
                                c.fetch_add(subs.len() as u64, Ordering::Relaxed);
                                let msg =
                                    serde_json::json!({"op": "subscribe", "subscriptions": subs});
                                ws.send(tungstenite::Message::text(msg.to_string()))
                                    .map_err(|e| e.to_string())?;
                            }
                        }
                        Ok(tungstenite::Message::Binary(d)) => {
                            m.fetch_add(1, Ordering::Relaxed);
                            b.fetch_add(d.len() as u64, Ordering::Relaxed);
                        }
                        Ok(_) => {}
                        Err(tungstenite::Error::Io(e))
                            if matches!(
                                e.kind(),
                                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                            ) => {}
                        Err(e) => return Err(e.to_string()),
                    }
                }
                let _ = ws.close(None);
                Ok(())
            })
            .map_err(|e| e.to_string())?;
        Ok(Self {
            stop,
            messages,
            bytes,
            channels,
            thread: Some(thread),
        })
    }

    /// Disconnect; what went wrong on the connection, if anything did.
    pub fn finish(mut self) -> Result<(), String> {
        self.stop.store(true, Ordering::Relaxed);
        self.thread
            .take()
            .map(|t| {
                t.join()
                    .unwrap_or_else(|_| Err("the watcher panicked".into()))
            })
            .unwrap_or(Ok(()))
    }
}

impl Drop for Watcher {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
