//! `incise record`: the recorder node ([`incise_recorder::node::Recorder`]) with ROS 2 topics
//! tapped in beside the bus.

use anyhow::{anyhow, Context, Result};
use clap::Args;
use incise_msgs::bus::Bus;
use incise_recorder::cdr;
use std::collections::BTreeMap;
use std::path::PathBuf;

#[derive(Args)]
pub struct RecordArgs {
    /// The bag to write (MCAP, ROS 2 profile).
    #[arg(short, long)]
    pub output: PathBuf,
    #[arg(long, value_parser = incise_launch::flags::seconds, allow_hyphen_values = true)]
    pub duration: Option<f64>,
    /// The scene of the session: its name and TOML go into the bag's metadata.
    #[arg(long)]
    pub scene: Option<String>,
    /// Extra metadata, `key=value` (repeatable).
    #[arg(long = "meta")]
    pub meta: Vec<String>,
    /// Also record this ROS 2 topic, `NAME:package/msg/Type` (repeatable; `ROS_DOMAIN_ID`
    /// honoured; types: incise_bridge::tap::SUPPORTED).
    #[arg(long = "ros-topic")]
    pub ros_topics: Vec<String>,
    /// Let DDS use this interface address instead of loopback only (with --ros-topic).
    #[arg(long)]
    pub interface: Option<std::net::IpAddr>,
    /// Surface markers (`/incise/viz/surface`, what RViz and Foxglove draw) a second of session
    /// time; 0: none (`/tf`, the tool and contact markers and the forces are always written).
    #[arg(long, default_value_t = 1.0, value_parser = incise_launch::flags::within(0.0, 1000.0, "Hz"), allow_hyphen_values = true)]
    pub viz_surface_hz: f64,
}

/// ROS 2 topics into the bag: the bridge's tap, its messages re-encoded as CDR.
struct RosTopics(incise_bridge::tap::RosTap);

impl incise_recorder::node::Tap for RosTopics {
    fn channels(&self) -> Vec<incise_recorder::ChannelSpec> {
        self.0
            .topics()
            .into_iter()
            .map(|(topic, ros_type)| incise_recorder::ChannelSpec {
                topic,
                ros_type,
                // what the recorder subscribed with; the publishers' own offers are not known
                qos: incise_recorder::bag::qos_yaml(false, 256),
            })
            .collect()
    }

    fn drain(&mut self, f: &mut incise_recorder::node::TapSink) {
        use incise_bridge::tap::TapMsg;
        self.0.drain(&mut |topic, received, m| {
            let stamp = |h: &incise_msgs::ros::Header| h.stamp.to_ns().max(0) as u64;
            let (publish, data) = match &m {
                TapMsg::Pose(m) => (Some(stamp(&m.header)), cdr::encode(m)),
                TapMsg::Wrench(m) => (Some(stamp(&m.header)), cdr::encode(m)),
                TapMsg::Omni(m) => (None, cdr::encode(m)),
                TapMsg::Array(m) => (None, cdr::encode(m)),
                TapMsg::Tf(m) => (
                    m.transforms.first().map(|t| stamp(&t.header)),
                    cdr::encode(m),
                ),
                TapMsg::Diagnostics(m) => (Some(stamp(&m.header)), cdr::encode(m)),
            };
            let log = received.max(0) as u64;
            if let Ok(data) = data {
                f(topic, log, publish.unwrap_or(log), data);
            }
        });
    }
}

/// `incise record`: every incise service on the bus into a bag, until Ctrl-C / SIGTERM or the
/// duration. Prints the messages written per topic (JSON, on stderr) at the end.
pub fn record(a: RecordArgs) -> Result<()> {
    incise_launch::install_stop_handler();
    let mut meta = BTreeMap::new();
    if let Some(s) = &a.scene {
        meta.insert("scene".to_string(), s.clone());
        let text = incise_fem::scene::source_text(s)
            .ok_or_else(|| anyhow!("--scene {s}: no such file and not a built-in scene"))?;
        meta.insert("scene_toml".to_string(), text);
    }
    for kv in &a.meta {
        let (k, v) = kv
            .split_once('=')
            .ok_or_else(|| anyhow!("--meta `{kv}`: expected key=value"))?;
        meta.insert(k.to_string(), v.to_string());
    }
    meta.insert(
        "command".into(),
        std::env::args().collect::<Vec<_>>().join(" "),
    );
    meta.insert("machine".into(), incise_bench::stats::machine());
    let mut topics = Vec::new();
    for t in &a.ros_topics {
        let (name, ty) = t
            .split_once(':')
            .ok_or_else(|| anyhow!("--ros-topic `{t}`: expected NAME:package/msg/Type"))?;
        topics.push((name.to_string(), ty.to_string()));
    }
    let mut tap = if topics.is_empty() {
        None
    } else {
        Some(RosTopics(incise_bridge::tap::RosTap::new(
            incise_bridge::dds::domain_id_from_env()?,
            a.interface,
            &topics,
        )?))
    };
    let bus = Bus::new("incise-record")?;
    let done = incise_launch::until(a.duration);
    let tap_ref = tap
        .as_mut()
        .map(|t| t as &mut dyn incise_recorder::node::Tap);
    let tools = match &a.scene {
        Some(sc) => incise_fem::scene::open(sc, None)?
            .tools
            .iter()
            .map(|t| (t.id, t.viz_shapes()))
            .collect(),
        None => Vec::new(),
    };
    let cfg = incise_recorder::node::RecorderConfig {
        output: a.output.clone(),
        metadata: meta,
        viz: Some(incise_recorder::viz::VizConfig {
            tools,
            surface_hz: a.viz_surface_hz,
            ..Default::default()
        }),
    };
    let summary = incise_recorder::node::record(&bus, &cfg, tap_ref, &done)
        .with_context(|| format!("recording to {}", a.output.display()))?;
    // stderr: in `incise run --record … --json` stdout is the run's report
    eprintln!(
        "recorded {}: {}",
        a.output.display(),
        serde_json::to_string(&summary)?
    );
    Ok(())
}
