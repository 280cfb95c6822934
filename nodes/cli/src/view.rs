//! `incise view`: the live view node ([`incise_view::View`]): a Foxglove WebSocket server and a
//! page of our own beside it, fed from the bus.

use anyhow::{anyhow, Context, Result};
use clap::Args;
use incise_msgs::bus::Bus;
use std::net::SocketAddr;

#[derive(Args)]
pub struct ViewArgs {
    /// The Foxglove WebSocket server's address (port 0: any free port). Loopback by default:
    /// another address makes the session visible to that network.
    #[arg(long, default_value = incise_view::DEFAULT_ADDR)]
    pub addr: SocketAddr,
    /// The page's address (default: the server's host, the port after its own); `off`: no page.
    #[arg(long)]
    pub page: Option<String>,
    /// The scene: each tool's shapes are drawn from it.
    #[arg(long)]
    pub scene: Option<String>,
    /// The most surfaces a second.
    #[arg(long, default_value_t = 10.0, value_parser = incise_launch::flags::within(0.0, 1000.0, "Hz"), allow_hyphen_values = true)]
    pub surface_hz: f64,
    /// The most tool transforms a second.
    #[arg(long, default_value_t = 60.0, value_parser = incise_launch::flags::within(0.0, 1000.0, "Hz"), allow_hyphen_values = true)]
    pub tf_hz: f64,
    /// The most force samples a second per tool.
    #[arg(long, default_value_t = 100.0, value_parser = incise_launch::flags::within(0.0, 1000.0, "Hz"), allow_hyphen_values = true)]
    pub force_hz: f64,
    #[arg(long, value_parser = incise_launch::flags::seconds, allow_hyphen_values = true)]
    pub duration: Option<f64>,
    /// Write what was sent (JSON) here at the end.
    #[arg(long)]
    pub summary: Option<std::path::PathBuf>,
}

/// The view's configuration from its flags (the scene's tools read here).
pub fn view_config(a: &ViewArgs) -> Result<incise_view::ViewConfig> {
    let mut cfg = incise_view::ViewConfig::at(a.addr);
    cfg.page = match a.page.as_deref() {
        None => cfg.page,
        Some("off") => None,
        Some(p) => Some(
            p.parse()
                .map_err(|e| anyhow!("--page `{p}`: expected ADDR:PORT or `off` ({e})"))?,
        ),
    };
    if a.addr.port() == 0 && a.page.is_none() {
        // the port beside an unknown one is unknown too: any free port
        cfg.page = Some(SocketAddr::new(a.addr.ip(), 0));
    }
    cfg.surface_hz = a.surface_hz;
    cfg.tf_hz = a.tf_hz;
    cfg.force_hz = a.force_hz;
    if let Some(sc) = &a.scene {
        let scene = incise_fem::scene::open(sc, None)?;
        cfg.tools = scene.tools.iter().map(|t| (t.id, t.viz_shapes())).collect();
    }
    Ok(cfg)
}

pub fn view(a: ViewArgs) -> Result<()> {
    incise_launch::install_stop_handler();
    let cfg = view_config(&a)?;
    for addr in std::iter::once(cfg.addr).chain(cfg.page) {
        if !addr.ip().is_loopback() {
            tracing::warn!(
                "view: serving on {addr}, not loopback: anyone on that network can watch"
            );
        }
    }
    // below the fem and far below the RT loop: a viewer waits, the haptic loop does not
    // SAFETY: nice has no memory-safety preconditions.
    unsafe { libc::nice(10) };
    let bus = Bus::new("incise-view")?;
    let done = incise_launch::until(a.duration);
    let stats = incise_view::run(&bus, cfg, &done)?;
    if let Some(p) = &a.summary {
        incise_msgs::output::write_bytes(p, &[], serde_json::to_string_pretty(&stats)?.as_bytes())
            .with_context(|| format!("{}", p.display()))?;
    }
    Ok(())
}
