//! `incise bridge`: a device profile's ROS 2 topics ↔ the shared-memory bus
//! ([`incise_bridge::Bridge`]).

use anyhow::{Context, Result};
use clap::Args;
use incise_launch::{install_stop_handler, until};
use std::path::PathBuf;

#[derive(Args, Clone)]
pub struct BridgeArgs {
    /// Device profile: generic, omni, touch-wrench, forcedimension, forcedimension-omega7,
    /// dvrk-mtm (crtk), or a profile TOML file (config/devices/README.md). Default: the
    /// `--scene` tool's (of `--tool-id`), else generic.
    #[arg(long)]
    pub profile: Option<String>,
    /// Override one of the profile's QoS settings: TOPIC.KEY=VALUE with TOPIC pose, force or
    /// grip, KEY reliability (reliable|best_effort), durability (volatile|transient_local) or
    /// depth (e.g. --qos force.reliability=best_effort). Repeatable.
    #[arg(long = "qos")]
    pub qos: Vec<String>,
    /// ROS namespace the profile's relative topics resolve in (e.g. /MTMR). Default: the
    /// `--scene` tool's, else `/`.
    #[arg(long)]
    pub namespace: Option<String>,
    /// Let DDS use this interface address instead of loopback only (a device on another host).
    #[arg(long)]
    pub interface: Option<std::net::IpAddr>,
    #[arg(long, default_value_t = 0)]
    pub tool_id: u32,
    /// No pose for this long (ms): the driver is gone and its force fades out.
    #[arg(long, default_value_t = 50, value_parser = clap::value_parser!(u64).range(1..=60_000))]
    pub pose_timeout_ms: u64,
    #[arg(long, value_parser = incise_launch::flags::seconds, allow_hyphen_values = true)]
    pub duration: Option<f64>,
    /// Write the bridge's counters (JSON) here at exit.
    #[arg(long)]
    pub summary: Option<PathBuf>,
    /// Scene whose tool shapes the viewers are shown (/incise/viz/tool); none: no tool markers.
    #[arg(long)]
    pub scene: Option<String>,
    /// The most surface markers per second on /incise/viz/surface (0: none).
    #[arg(long, default_value_t = 2.0, value_parser = incise_launch::flags::within(0.0, 1000.0, "Hz"), allow_hyphen_values = true)]
    pub surface_hz: f64,
    /// Decimate surface markers to at most this many triangles.
    #[arg(long, default_value_t = 20_000)]
    pub max_triangles: usize,
    /// Run at this nice value (−20 … 19; negative needs root or CAP_SYS_NICE): a larger share
    /// of a busy CPU for the bridge's hop on the haptic path, which stays off SCHED_FIFO (its
    /// DDS threads would starve a driver at normal priority). Refused: a warning, and on.
    #[arg(long, allow_hyphen_values = true, value_parser = clap::value_parser!(i32).range(-20..=19))]
    pub nice: Option<i32>,
}

/// `incise bridge`: ROS 2 device topics ↔ the shared-memory bus (`ROS_DOMAIN_ID` honoured).
pub fn bridge(a: BridgeArgs) -> Result<()> {
    install_stop_handler();
    // before DDS starts its threads: they inherit it
    if let Some(n) = a.nice {
        if let Err(w) = incise_haptic::rt::set_nice(n) {
            tracing::warn!("incise bridge: {w}");
        }
    }
    // the scene's tool of this device: its driver's profile and namespace
    let tool = match &a.scene {
        Some(sc) => incise_fem::scene::open(sc, None)?
            .tools
            .into_iter()
            .find(|t| t.id == a.tool_id),
        None => None,
    };
    let profile = a
        .profile
        .clone()
        .or_else(|| tool.as_ref().map(|t| t.profile.clone()))
        .unwrap_or_else(|| "generic".into());
    let namespace = a
        .namespace
        .clone()
        .or_else(|| tool.as_ref().map(|t| t.namespace.clone()))
        .unwrap_or_else(|| "/".into());
    let setup = incise_bridge::BridgeSetup {
        profile,
        qos: a.qos.clone(),
        namespace,
        domain_id: incise_bridge::dds::domain_id_from_env()?,
        interface: a.interface,
        tool_id: a.tool_id,
        pose_timeout: std::time::Duration::from_millis(a.pose_timeout_ms),
        fade: std::time::Duration::from_millis(10),
        viz: incise_bridge::viz::VizConfig {
            frame_id: "world".into(),
            tool_id: a.tool_id,
            // the scene's tool of this device (none without --scene)
            tool_shapes: tool.as_ref().map(|t| t.viz_shapes()).unwrap_or_default(),
            surface_hz: a.surface_hz,
            max_triangles: a.max_triangles,
        },
    };
    let cfg = setup.config()?;
    let done = until(a.duration);
    let st = incise_bridge::run(&cfg, &done)?;
    if let Some(p) = &a.summary {
        incise_msgs::output::write_bytes(p, &[], serde_json::to_string_pretty(&st)?.as_bytes())
            .with_context(|| format!("{}", p.display()))?;
    }
    Ok(())
}
