//! What viewers show, derived from incise's own messages as standard ROS 2 types, so that
//! Foxglove and RViz open a bag and see the session: `/tf` (tf2_msgs/TFMessage, `world` →
//! `incise_tool_<id>` at every pose), the surface, the tools and the contacts as
//! visualization_msgs (the markers the bridge publishes live: RViz shows them, Foxglove too,
//! where neither shows foxglove.SceneUpdate in a ROS bag and RViz never), and each tool's force
//! as geometry_msgs/WrenchStamped on `/incise/tool_<id>/wrench`. Every header is stamped with the
//! source message's ROS time (its publish time in the bag) and logged at its log time.
//!
//! The recorder derives them as it records; `incise bag upgrade` derives them from an older bag.

use crate::bag::{qos_yaml, BagError, BagWriter, ChannelSpec};
use crate::cdr;
use incise_msgs::ros::{
    Header, Quaternion, TFMessage, Time, Transform, TransformStamped, Vector3, Wrench,
    WrenchStamped,
};
use incise_msgs::shm::{ContactModel, Surface, ToolPose, ToolWrench};
use incise_msgs::viz::{contact_markers, surface_marker, tool_frame, tool_markers, ToolShape};
use incise_msgs::viz::{CONTACTS_TOPIC, SURFACE_TOPIC, TOOL_TOPIC};
use std::collections::BTreeMap;

pub const TF_TOPIC: &str = "/tf";

/// The force topic of tool `id`.
pub fn wrench_topic(id: u32) -> String {
    format!("/incise/tool_{id}/wrench")
}

/// What the viewer channels hold.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VizConfig {
    /// The world frame (REP 103).
    pub frame_id: String,
    /// Each tool's id and shapes (tool frame), from the scene.
    pub tools: Vec<(u32, Vec<ToolShape>)>,
    /// Surface markers a second of session time (a marker is ~72 B per triangle, the fem's own
    /// surface message 40: at the fem's rate they would dwarf the rest of the bag); 0: none.
    pub surface_hz: f64,
}

impl Default for VizConfig {
    fn default() -> Self {
        Self {
            frame_id: "world".into(),
            tools: Vec::new(),
            surface_hz: 1.0,
        }
    }
}

/// The derived channels of a bag, and when each is next due.
pub struct Viz {
    cfg: VizConfig,
    next_surface_ns: u64,
    /// Per tool: the tool markers are repeated once a second (a viewer seeking into the bag
    /// finds them).
    next_tools_ns: BTreeMap<u32, u64>,
    pub derived: u64,
}

impl Viz {
    pub fn new(cfg: VizConfig) -> Self {
        Self {
            cfg,
            next_surface_ns: 0,
            next_tools_ns: BTreeMap::new(),
            derived: 0,
        }
    }

    /// Their channels (a force topic per tool of the scene; others are added as they appear).
    pub fn channels(&self) -> Vec<ChannelSpec> {
        let c = |topic: &str, ty: &str, reliable: bool| ChannelSpec {
            topic: topic.into(),
            ros_type: ty.into(),
            qos: qos_yaml(reliable, if reliable { 1 } else { 16 }),
        };
        let mut out = vec![
            c(TF_TOPIC, "tf2_msgs/msg/TFMessage", true),
            c(SURFACE_TOPIC, "visualization_msgs/msg/Marker", true),
            c(TOOL_TOPIC, "visualization_msgs/msg/MarkerArray", true),
            c(CONTACTS_TOPIC, "visualization_msgs/msg/MarkerArray", true),
        ];
        for (id, _) in &self.cfg.tools {
            out.push(c(
                &wrench_topic(*id),
                "geometry_msgs/msg/WrenchStamped",
                false,
            ));
        }
        out
    }

    fn put<T: serde::Serialize>(
        &mut self,
        bag: &mut BagWriter,
        topic: &str,
        log_ns: u64,
        stamp_ns: u64,
        v: &T,
    ) -> Result<(), BagError> {
        let data = cdr::encode(v).map_err(|e| BagError::Message {
            topic: topic.into(),
            message: format!("encoding a message: {e}"),
        })?;
        self.derived += 1;
        bag.write(topic, log_ns, stamp_ns, &data)
    }

    /// A pose: its transform on `/tf`, and the tool's markers when due.
    pub fn pose(
        &mut self,
        bag: &mut BagWriter,
        log_ns: u64,
        stamp_ns: u64,
        p: &ToolPose,
    ) -> Result<(), BagError> {
        let stamp = Time::from_ns(stamp_ns as i64);
        let tf = TFMessage {
            transforms: vec![TransformStamped {
                header: Header {
                    stamp,
                    frame_id: self.cfg.frame_id.clone(),
                },
                child_frame_id: tool_frame(p.tool_id),
                transform: Transform {
                    translation: Vector3 {
                        x: p.position[0],
                        y: p.position[1],
                        z: p.position[2],
                    },
                    rotation: Quaternion {
                        x: p.orientation[0],
                        y: p.orientation[1],
                        z: p.orientation[2],
                        w: p.orientation[3],
                    },
                },
            }],
        };
        self.put(bag, TF_TOPIC, log_ns, stamp_ns, &tf)?;
        let due = self
            .next_tools_ns
            .get(&p.tool_id)
            .is_none_or(|&t| stamp_ns >= t);
        if due {
            let shapes = self
                .cfg
                .tools
                .iter()
                .find(|(id, _)| *id == p.tool_id)
                .map(|(_, s)| s.clone());
            if let Some(shapes) = shapes {
                self.next_tools_ns
                    .insert(p.tool_id, stamp_ns + 1_000_000_000);
                let m = tool_markers(&shapes, p.tool_id, stamp_ns as i64);
                self.put(bag, TOOL_TOPIC, log_ns, stamp_ns, &m)?;
            }
        }
        Ok(())
    }

    /// A force sample, as WrenchStamped in the world frame.
    pub fn wrench(
        &mut self,
        bag: &mut BagWriter,
        log_ns: u64,
        stamp_ns: u64,
        w: &ToolWrench,
    ) -> Result<(), BagError> {
        let topic = wrench_topic(w.tool_id);
        if !bag.has_channel(&topic) {
            bag.add_channel(&ChannelSpec {
                topic: topic.clone(),
                ros_type: "geometry_msgs/msg/WrenchStamped".into(),
                qos: qos_yaml(false, 16),
            })?;
        }
        let v = |a: [f64; 3]| Vector3 {
            x: a[0],
            y: a[1],
            z: a[2],
        };
        let m = WrenchStamped {
            header: Header {
                stamp: Time::from_ns(stamp_ns as i64),
                frame_id: self.cfg.frame_id.clone(),
            },
            wrench: Wrench {
                force: v(w.force),
                torque: v(w.torque),
            },
        };
        self.put(bag, &topic, log_ns, stamp_ns, &m)
    }

    /// A contact model's contacts as markers.
    pub fn contacts(
        &mut self,
        bag: &mut BagWriter,
        log_ns: u64,
        stamp_ns: u64,
        m: &ContactModel,
    ) -> Result<(), BagError> {
        let markers = contact_markers(m, stamp_ns as i64, &self.cfg.frame_id);
        self.put(bag, CONTACTS_TOPIC, log_ns, stamp_ns, &markers)
    }

    /// A surface as a TRIANGLE_LIST marker, at most `surface_hz` of session time.
    pub fn surface(
        &mut self,
        bag: &mut BagWriter,
        log_ns: u64,
        stamp_ns: u64,
        s: &Surface,
    ) -> Result<(), BagError> {
        if !(self.cfg.surface_hz > 0.0) || stamp_ns < self.next_surface_ns {
            return Ok(());
        }
        self.next_surface_ns = stamp_ns + (1e9 / self.cfg.surface_hz) as u64;
        let m = surface_marker(
            &s.triangles,
            stamp_ns as i64,
            &self.cfg.frame_id,
            usize::MAX,
        );
        self.put(bag, SURFACE_TOPIC, log_ns, stamp_ns, &m)
    }

    /// Whichever of the above `topic` (a bag topic of an incise service) calls for; other topics
    /// derive nothing. A message that does not decode is an error naming its topic.
    pub fn derive(
        &mut self,
        bag: &mut BagWriter,
        topic: &str,
        log_ns: u64,
        stamp_ns: u64,
        data: &[u8],
    ) -> Result<(), BagError> {
        let bad = |e: cdr::CdrError| BagError::Message {
            topic: topic.into(),
            message: format!("a message does not decode: {e}"),
        };
        match topic {
            "/incise/tool/pose" => {
                self.pose(bag, log_ns, stamp_ns, &cdr::decode(data).map_err(bad)?)
            }
            "/incise/tool/wrench" => {
                self.wrench(bag, log_ns, stamp_ns, &cdr::decode(data).map_err(bad)?)
            }
            "/incise/sim/contact" => {
                self.contacts(bag, log_ns, stamp_ns, &cdr::decode(data).map_err(bad)?)
            }
            "/incise/sim/surface" => {
                self.surface(bag, log_ns, stamp_ns, &cdr::decode(data).map_err(bad)?)
            }
            _ => Ok(()),
        }
    }
}
