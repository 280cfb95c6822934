//! ROS 2 message structs (serde, CDR field order) for the standard types the bridge speaks. The
//! conversions to and from the shared-memory payloads live with the device profiles
//! (incise_bridge::profile): units, axes and limits are per device.

use serde::{Deserialize, Serialize};

/// builtin_interfaces/msg/Time
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    pub fn from_ns(ns: i64) -> Self {
        Self {
            sec: ns.div_euclid(1_000_000_000) as i32,
            nanosec: ns.rem_euclid(1_000_000_000) as u32,
        }
    }
    pub fn to_ns(self) -> i64 {
        self.sec as i64 * 1_000_000_000 + self.nanosec as i64
    }
}

/// std_msgs/msg/Header
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// geometry_msgs/msg/Point and Vector3 share a layout.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// geometry_msgs/msg/Quaternion
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

/// geometry_msgs/msg/Pose
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub position: Vector3,
    pub orientation: Quaternion,
}

/// geometry_msgs/msg/PoseStamped
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PoseStamped {
    pub header: Header,
    pub pose: Pose,
}

/// geometry_msgs/msg/Wrench
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Wrench {
    pub force: Vector3,
    pub torque: Vector3,
}

/// geometry_msgs/msg/WrenchStamped
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct WrenchStamped {
    pub header: Header,
    pub wrench: Wrench,
}

/// omni_msgs/msg/OmniFeedback (Geomagic Touch / Phantom Omni ROS 2 drivers): the force to render
/// and the position the device locks to (unused: zero).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct OmniFeedback {
    pub force: Vector3,
    pub position: Vector3,
}

/// std_msgs/msg/MultiArrayDimension
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MultiArrayDimension {
    pub label: String,
    pub size: u32,
    pub stride: u32,
}

/// std_msgs/msg/MultiArrayLayout
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MultiArrayLayout {
    pub dim: Vec<MultiArrayDimension>,
    pub data_offset: u32,
}

/// std_msgs/msg/Float64MultiArray (forcedimension_ros2's controller commands: [fx, fy, fz]).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Float64MultiArray {
    pub layout: MultiArrayLayout,
    pub data: Vec<f64>,
}

/// geometry_msgs/msg/Transform
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}

/// geometry_msgs/msg/TransformStamped
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Transform,
}

/// tf2_msgs/msg/TFMessage (`/tf`)
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TFMessage {
    pub transforms: Vec<TransformStamped>,
}

/// diagnostic_msgs/msg/KeyValue
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct KeyValue {
    pub key: String,
    pub value: String,
}

/// diagnostic_msgs/msg/DiagnosticStatus (`level`: 0 OK, 1 WARN, 2 ERROR, 3 STALE)
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct DiagnosticStatus {
    pub level: u8,
    pub name: String,
    pub message: String,
    pub hardware_id: String,
    pub values: Vec<KeyValue>,
}

/// diagnostic_msgs/msg/DiagnosticArray (`/diagnostics`)
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct DiagnosticArray {
    pub header: Header,
    pub status: Vec<DiagnosticStatus>,
}

/// The `.msg` texts of incise's own types (`incise_msgs/msg/*.msg`), shipped so a ROS user can build
/// the package and so recordings can embed them.
pub const MSG_TEXTS: [(&str, &str); 5] = [
    ("ToolPose", include_str!("../msg/ToolPose.msg")),
    ("ToolWrench", include_str!("../msg/ToolWrench.msg")),
    ("ContactPoint", include_str!("../msg/ContactPoint.msg")),
    ("ContactModel", include_str!("../msg/ContactModel.msg")),
    ("SimStats", include_str!("../msg/SimStats.msg")),
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_roundtrips_including_negative() {
        for ns in [
            0i64,
            1,
            999_999_999,
            1_000_000_000,
            1_765_000_000_123_456_789,
            -1,
            -1_500_000_000,
        ] {
            assert_eq!(Time::from_ns(ns).to_ns(), ns);
            assert!(Time::from_ns(ns).nanosec < 1_000_000_000);
        }
    }

    /// The `.msg` texts name exactly the payload fields, in order (what the recorder will embed).
    #[test]
    fn msg_texts_match_the_payloads() {
        let fields = |text: &str| -> Vec<String> {
            text.lines()
                .map(|l| l.split('#').next().unwrap().trim())
                .filter(|l| !l.is_empty())
                .map(|l| l.split_whitespace().nth(1).unwrap().to_string())
                .collect()
        };
        let expect: [(&str, &[&str]); 3] = [
            (
                "ToolPose",
                &[
                    "seq",
                    "stamp_ns",
                    "tool_id",
                    "buttons",
                    "position",
                    "orientation",
                    "gripper",
                ],
            ),
            (
                "ToolWrench",
                &[
                    "seq",
                    "stamp_ns",
                    "tool_id",
                    "flags",
                    "pose_seq",
                    "pose_stamp_ns",
                    "force",
                    "torque",
                ],
            ),
            (
                "ContactModel",
                &[
                    "seq",
                    "stamp_ns",
                    "tool_id",
                    "n_contacts",
                    "sim_step",
                    "position",
                    "orientation",
                    "wrench",
                    "stiffness",
                    "penalty_stiffness",
                    "contacts",
                ],
            ),
        ];
        for (name, want) in expect {
            let text = MSG_TEXTS.iter().find(|(n, _)| *n == name).unwrap().1;
            assert_eq!(
                fields(text),
                want.iter().map(|s| s.to_string()).collect::<Vec<_>>(),
                "{name}.msg"
            );
        }
        // the array sizes agree with the Rust types
        let cm = MSG_TEXTS
            .iter()
            .find(|(n, _)| *n == "ContactModel")
            .unwrap()
            .1;
        assert!(cm.contains(&format!(
            "ContactPoint[{}] contacts",
            crate::shm::MAX_CONTACTS
        )));
    }
}
