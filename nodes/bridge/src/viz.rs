//! What RViz and Foxglove show of a session, on ROS 2: the deformed surface, the tool's shapes and
//! the contacts, as visualization_msgs (Humble-and-later layout, see `incise_msgs::ros::Marker`).
//!
//! RustDDS is slow with large messages (it fragments them and the writer's event loop does the
//! work), so the surface goes out only when the fem has published a new one, at most
//! `surface_hz`, and decimated to `max_triangles`. The tool's shapes are drawn in its own tf frame
//! (`incise_tool_<id>`, which the bridge publishes on `/tf`), so they follow the tool without
//! being re-sent; they are repeated once a second for viewers that join late.

use crate::names::{ros_now_ns, topic_name, BridgeError};
use incise_msgs::bus::{drain, Bus, Sub, SurfaceSub};
use incise_msgs::ros::{Marker, MarkerArray};
use incise_msgs::shm::{monotonic_ns, topic, ContactModel, SurfaceTriangle};
pub use incise_msgs::viz::{contact_markers, label_color, surface_marker, tool_markers, ToolShape};
use ros2_client::{
    qos::{History, WhenFull},
    MessageTypeName, Node, Publisher, QosProfile,
};

pub use incise_msgs::viz::{CONTACTS_TOPIC, SURFACE_TOPIC, TOOL_TOPIC};

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VizConfig {
    /// The world frame (REP 103: x forward, y left, z up).
    pub frame_id: String,
    pub tool_id: u32,
    /// The tool's shapes; the first is the one that pushes, the second (if any) cuts.
    pub tool_shapes: Vec<ToolShape>,
    /// The most surface markers a second (0: none).
    pub surface_hz: f64,
    /// Surfaces with more triangles are decimated to this many.
    pub max_triangles: usize,
}

impl Default for VizConfig {
    fn default() -> Self {
        Self {
            frame_id: "world".into(),
            tool_id: 0,
            tool_shapes: Vec::new(),
            surface_hz: 2.0,
            max_triangles: 20_000,
        }
    }
}

/// Viewers subscribe reliable by default (RViz, Foxglove bridge): a reliable publisher matches
/// them and best-effort subscribers alike. Depth 1: a viewer wants the newest.
pub fn viewer_qos() -> QosProfile {
    QosProfile::publisher_default()
        .history(History::KeepLast { depth: 1 })
        .reliability_reliable(WhenFull::DEFAULT)
}

/// The bridge's viewer side: bus subscriptions in, markers out.
pub struct Viz {
    cfg: VizConfig,
    surfaces: SurfaceSub,
    contacts: Sub<ContactModel>,
    surface_pub: Publisher<Marker>,
    tool_pub: Publisher<MarkerArray>,
    contacts_pub: Publisher<MarkerArray>,
    pending_surface: Option<(u64, Vec<SurfaceTriangle>)>,
    last_surface_seq: Option<u64>,
    last_surface_ns: u64,
    last_tool_ns: u64,
    last_contacts_ns: u64,
    newest_contacts: Option<ContactModel>,
    pub surfaces_sent: u64,
    pub contact_markers_sent: u64,
}

impl Viz {
    pub fn new(node: &mut Node, bus: &Bus, cfg: VizConfig) -> Result<Self, BridgeError> {
        let topic = |node: &mut Node, name: &str, ty: &str| {
            node.create_topic(
                &topic_name("/", name)?,
                MessageTypeName::new("visualization_msgs", ty),
                &viewer_qos(),
            )
            .map_err(|e| BridgeError::Topic {
                topic: name.into(),
                message: format!("{e:?}"),
            })
        };
        let err = |name: &str| {
            let name = name.to_string();
            move |e: ros2_client::CreateError| BridgeError::Topic {
                topic: name.clone(),
                message: format!("{e:?}"),
            }
        };
        let t = topic(node, SURFACE_TOPIC, "Marker")?;
        let surface_pub = node
            .create_publisher(&t, None)
            .map_err(err(SURFACE_TOPIC))?;
        let t = topic(node, TOOL_TOPIC, "MarkerArray")?;
        let tool_pub = node.create_publisher(&t, None).map_err(err(TOOL_TOPIC))?;
        let t = topic(node, CONTACTS_TOPIC, "MarkerArray")?;
        let contacts_pub = node
            .create_publisher(&t, None)
            .map_err(err(CONTACTS_TOPIC))?;
        Ok(Self {
            surfaces: bus.surface_subscriber()?,
            contacts: bus.subscriber(topic::SIM_CONTACT)?,
            cfg,
            surface_pub,
            tool_pub,
            contacts_pub,
            pending_surface: None,
            last_surface_seq: None,
            last_surface_ns: 0,
            last_tool_ns: 0,
            last_contacts_ns: 0,
            newest_contacts: None,
            surfaces_sent: 0,
            contact_markers_sent: 0,
        })
    }

    /// Take what the fem published and send what is due. Called from the bridge loop between
    /// poses; the surface copy and its publish take a few ms, so the loop calls this only when
    /// no pose waits for an answer.
    pub fn poll(&mut self) {
        let now = monotonic_ns();
        while let Ok(Some(s)) = self.surfaces.receive() {
            let seq = s.user_header().seq;
            if self.last_surface_seq != Some(seq) {
                self.pending_surface = Some((seq, s.payload().to_vec()));
            }
        }
        // this bridge's tool's contacts (one bridge per device)
        let id = self.cfg.tool_id;
        drain(&self.contacts, |m| {
            if m.tool_id == id {
                self.newest_contacts = Some(m)
            }
        });
        let surface_due = self.cfg.surface_hz > 0.0
            && now.saturating_sub(self.last_surface_ns) as f64 >= 1e9 / self.cfg.surface_hz;
        if surface_due {
            if let Some((seq, tris)) = self.pending_surface.take() {
                let m = surface_marker(
                    &tris,
                    ros_now_ns(),
                    &self.cfg.frame_id,
                    self.cfg.max_triangles,
                );
                if self.surface_pub.publish(m).is_ok() {
                    self.surfaces_sent += 1;
                }
                self.last_surface_seq = Some(seq);
                self.last_surface_ns = now;
            }
        }
        if !self.cfg.tool_shapes.is_empty() && now.saturating_sub(self.last_tool_ns) > 1_000_000_000
        {
            self.last_tool_ns = now;
            let _ = self.tool_pub.publish(tool_markers(
                &self.cfg.tool_shapes,
                self.cfg.tool_id,
                ros_now_ns(),
            ));
        }
        // contacts at 10 Hz: enough to see them, little traffic
        if now.saturating_sub(self.last_contacts_ns) > 100_000_000 {
            if let Some(m) = self.newest_contacts.take() {
                self.last_contacts_ns = now;
                if self
                    .contacts_pub
                    .publish(contact_markers(&m, ros_now_ns(), &self.cfg.frame_id))
                    .is_ok()
                {
                    self.contact_markers_sent += 1;
                }
            }
        }
    }
}
