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
use incise_msgs::ros::{
    ColorRGBA, Header, Marker, MarkerArray, Pose, Quaternion, Time, Vector3 as RosVector3,
};
use incise_msgs::shm::{monotonic_ns, topic, ContactModel, SurfaceTriangle};
use nalgebra::{UnitQuaternion, Vector3};
use ros2_client::{
    qos::{History, WhenFull},
    MessageTypeName, Node, Publisher, QosProfile,
};

pub const SURFACE_TOPIC: &str = "/incise/viz/surface";
pub const TOOL_TOPIC: &str = "/incise/viz/tool";
pub const CONTACTS_TOPIC: &str = "/incise/viz/contacts";

/// A tool shape in the tool's frame (m), as the scene defines it.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ToolShape {
    Sphere {
        centre: [f64; 3],
        radius: f64,
    },
    Capsule {
        a: [f64; 3],
        b: [f64; 3],
        radius: f64,
    },
    Box {
        centre: [f64; 3],
        half: [f64; 3],
    },
}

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

/// Tissue colours by label (label 0 is never on the surface): skin-, fat-, muscle-like tones,
/// then a repeating palette.
pub fn label_color(label: u32) -> ColorRGBA {
    const PALETTE: [[f32; 3]; 6] = [
        [0.91, 0.70, 0.60],
        [0.98, 0.87, 0.55],
        [0.75, 0.25, 0.25],
        [0.55, 0.65, 0.85],
        [0.60, 0.80, 0.55],
        [0.80, 0.60, 0.85],
    ];
    let c = PALETTE[(label.max(1) as usize - 1) % PALETTE.len()];
    ColorRGBA {
        r: c[0],
        g: c[1],
        b: c[2],
        a: 1.0,
    }
}

fn header(frame_id: &str) -> Header {
    Header {
        stamp: Time::from_ns(ros_now_ns()),
        frame_id: frame_id.into(),
    }
}

fn v(p: [f64; 3]) -> RosVector3 {
    RosVector3 {
        x: p[0],
        y: p[1],
        z: p[2],
    }
}

/// The surface as one TRIANGLE_LIST marker: 3 points per triangle, a colour per vertex (what
/// RViz and Foxglove both take), every `k`-th triangle when there are more than `max`.
pub fn surface_marker(tris: &[SurfaceTriangle], frame_id: &str, max: usize) -> Marker {
    let stride = tris.len().div_ceil(max.max(1)).max(1);
    let mut m = Marker::new(header(frame_id), "incise/surface", 0, Marker::TRIANGLE_LIST);
    let n = tris.len().div_ceil(stride);
    m.points.reserve(3 * n);
    m.colors.reserve(3 * n);
    for t in tris.iter().step_by(stride) {
        let c = label_color(t.label);
        for p in t.vertices {
            m.points.push(v([p[0] as f64, p[1] as f64, p[2] as f64]));
            m.colors.push(c);
        }
    }
    m
}

/// One marker per tool shape, in the tool's frame: the pushing shape grey and translucent, the
/// cutting shape red.
pub fn tool_markers(shapes: &[ToolShape], tool_id: u32) -> MarkerArray {
    let frame = format!("incise_tool_{tool_id}");
    let mut markers = Vec::new();
    for (i, s) in shapes.iter().enumerate() {
        let color = if i == 0 {
            ColorRGBA {
                r: 0.7,
                g: 0.7,
                b: 0.75,
                a: 0.6,
            }
        } else {
            ColorRGBA {
                r: 0.9,
                g: 0.1,
                b: 0.1,
                a: 0.9,
            }
        };
        let mut m = |ty: i32, centre: [f64; 3], q: UnitQuaternion<f64>, scale: [f64; 3]| {
            let id = markers.len() as i32;
            let mut m = Marker::new(header(&frame), "incise/tool", id, ty);
            m.frame_locked = true;
            m.pose = Pose {
                position: v(centre),
                orientation: Quaternion {
                    x: q.i,
                    y: q.j,
                    z: q.k,
                    w: q.w,
                },
            };
            m.scale = v(scale);
            m.color = color;
            markers.push(m);
        };
        let id = UnitQuaternion::identity();
        match *s {
            ToolShape::Sphere { centre, radius } => {
                m(Marker::SPHERE, centre, id, [2.0 * radius; 3])
            }
            ToolShape::Box { centre, half } => m(
                Marker::CUBE,
                centre,
                id,
                [2.0 * half[0], 2.0 * half[1], 2.0 * half[2]],
            ),
            ToolShape::Capsule { a, b, radius } => {
                let (a, b) = (Vector3::from(a), Vector3::from(b));
                let axis = b - a;
                // a cylinder marker's axis is its z
                let q =
                    UnitQuaternion::rotation_between(&Vector3::z(), &axis).unwrap_or_else(|| {
                        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
                    });
                let mid = (a + b) / 2.0;
                let d = 2.0 * radius;
                m(Marker::CYLINDER, mid.into(), q, [d, d, axis.norm()]);
                m(Marker::SPHERE, a.into(), id, [d; 3]);
                m(Marker::SPHERE, b.into(), id, [d; 3]);
            }
        }
    }
    MarkerArray { markers }
}

/// The contacts of a contact model, world frame: the points (SPHERE_LIST, 2 mm) and each
/// penetration as a line along its normal (LINE_LIST, length = depth). Empty lists when out of
/// contact, so that viewers clear them.
pub fn contact_markers(m: &ContactModel, frame_id: &str) -> MarkerArray {
    let mut points = Marker::new(header(frame_id), "incise/contacts", 0, Marker::SPHERE_LIST);
    points.scale = v([0.002; 3]);
    points.color = ColorRGBA {
        r: 1.0,
        g: 0.85,
        b: 0.1,
        a: 1.0,
    };
    let mut lines = Marker::new(header(frame_id), "incise/contacts", 1, Marker::LINE_LIST);
    lines.scale = v([0.0005, 0.0, 0.0]); // line width
    lines.color = ColorRGBA {
        r: 0.1,
        g: 0.9,
        b: 1.0,
        a: 1.0,
    };
    let n = (m.n_contacts as usize).min(m.contacts.len());
    for c in &m.contacts[..n] {
        let p = Vector3::from(c.point);
        let nrm = Vector3::from(c.normal);
        if !(p.iter().all(|x| x.is_finite()) && nrm.iter().all(|x| x.is_finite())) {
            continue;
        }
        points.points.push(v(c.point));
        lines.points.push(v(c.point));
        lines.points.push(v((p + nrm * c.depth.max(0.0)).into()));
    }
    MarkerArray {
        markers: vec![points, lines],
    }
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
                let m = surface_marker(&tris, &self.cfg.frame_id, self.cfg.max_triangles);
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
            let _ = self
                .tool_pub
                .publish(tool_markers(&self.cfg.tool_shapes, self.cfg.tool_id));
        }
        // contacts at 10 Hz: enough to see them, little traffic
        if now.saturating_sub(self.last_contacts_ns) > 100_000_000 {
            if let Some(m) = self.newest_contacts.take() {
                self.last_contacts_ns = now;
                if self
                    .contacts_pub
                    .publish(contact_markers(&m, &self.cfg.frame_id))
                    .is_ok()
                {
                    self.contact_markers_sent += 1;
                }
            }
        }
    }
}
