//! incise-view: watch a session live, in Foxglove or in a browser.
//!
//! The view node subscribes to the bus (the same services the recorder takes) and serves them
//! over the Foxglove WebSocket protocol with the Foxglove SDK — the deformed surface and each
//! tool's shapes as `foxglove.SceneUpdate`, the tools' poses on `/tf` as
//! `foxglove.FrameTransforms` (`world` → `incise_tool_<id>`), the contacts, the force and the
//! fem's step time as plottable JSON, events as `foxglove.Log` ([`scene::topics`]) — and serves a
//! page of its own beside it (`web/`, no CDN: labs are often offline) that connects to the same
//! server: the surface and the tools in 3D, the force against time, the rates.
//!
//! Both bind to loopback unless told otherwise. The node runs at nice 10 in its own process: it
//! reads the bus like any subscriber and never blocks a publisher, so a viewer costs the 1 kHz
//! loop nothing but a share of the other core.

pub mod client;
pub mod node;
pub mod page;
pub mod scene;

use incise_msgs::viz::ToolShape;
pub use node::{run, View, ViewStats};
use std::net::SocketAddr;

/// The live view's configuration.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewConfig {
    /// The Foxglove WebSocket server (port 0: any free port).
    pub addr: SocketAddr,
    /// The page's HTTP server (`None`: no page).
    pub page: Option<SocketAddr>,
    /// The world frame (REP 103).
    pub frame_id: String,
    /// The most surfaces a second.
    pub surface_hz: f64,
    /// The most tool transforms a second.
    pub tf_hz: f64,
    /// The most force samples a second per tool (the loop's 1 kHz, decimated).
    pub force_hz: f64,
    /// Each tool's id and shapes (tool frame), from the scene.
    pub tools: Vec<(u32, Vec<ToolShape>)>,
}

/// The default address of the WebSocket server: Foxglove's own default port, on loopback.
pub const DEFAULT_ADDR: &str = "127.0.0.1:8765";

impl ViewConfig {
    /// The server at `addr`, the page on the port beside it.
    pub fn at(addr: SocketAddr) -> Self {
        let page = (addr.port() != 0 && addr.port() < u16::MAX)
            .then(|| SocketAddr::new(addr.ip(), addr.port() + 1));
        Self {
            addr,
            page,
            frame_id: "world".into(),
            surface_hz: 10.0,
            tf_hz: 60.0,
            force_hz: 100.0,
            tools: Vec::new(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ViewError {
    #[error(transparent)]
    Bus(#[from] incise_msgs::bus::BusError),
    #[error("view: cannot listen on {addr}: {message}")]
    Bind { addr: String, message: String },
    #[error("view: {0}")]
    Server(String),
}
