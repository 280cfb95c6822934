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

/// ROS time now, ns: the wall clock, as ROS 2 uses it without sim time.
pub fn now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

/// CLOCK_MONOTONIC (the bus's stamps) to ROS time: the offset between the two, taken once, so
/// that stamps keep their spacing (a wall-clock step during a session does not reorder them).
#[derive(Clone, Copy, Debug)]
pub struct RosClock {
    /// ROS time − CLOCK_MONOTONIC, ns
    offset: i128,
}

impl RosClock {
    pub fn new() -> Self {
        Self {
            offset: now_ns() as i128 - crate::shm::monotonic_ns() as i128,
        }
    }
    /// The ROS time of a monotonic stamp, ns (0 before the epoch).
    pub fn ros(&self, mono_ns: u64) -> u64 {
        (mono_ns as i128 + self.offset).max(0) as u64
    }
}

impl Default for RosClock {
    fn default() -> Self {
        Self::new()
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

/// omni_msgs/msg/OmniButtonEvent (omni_common drivers, `phantom/button`): the stylus buttons,
/// 1 while pressed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct OmniButtonEvent {
    pub grey_button: i32,
    pub white_button: i32,
}

/// sensor_msgs/msg/JointState (CRTK `gripper/measured_js`, `jaw/measured_js`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct JointState {
    pub header: Header,
    pub name: Vec<String>,
    pub position: Vec<f64>,
    pub velocity: Vec<f64>,
    pub effort: Vec<f64>,
}

/// std_msgs/msg/Bool (forcedimension_ros2's `button_state`, the dVRK's
/// `body/set_cf_orientation_absolute`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Bool {
    pub data: bool,
}

/// rosgraph_msgs/msg/Clock: the time of a replay, for nodes with `use_sim_time`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Clock {
    pub clock: Time,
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

/// std_msgs/msg/ColorRGBA
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ColorRGBA {
    pub r: f32,
    pub g: f32,
    pub b: f32,
    pub a: f32,
}

/// builtin_interfaces/msg/Duration
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Duration {
    pub sec: i32,
    pub nanosec: u32,
}

/// sensor_msgs/msg/CompressedImage (a Marker's texture; empty here)
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CompressedImage {
    pub header: Header,
    pub format: String,
    pub data: Vec<u8>,
}

/// visualization_msgs/msg/UVCoordinate
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct UVCoordinate {
    pub u: f32,
    pub v: f32,
}

/// visualization_msgs/msg/MeshFile
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MeshFile {
    pub filename: String,
    pub data: Vec<u8>,
}

/// visualization_msgs/msg/Marker, the layout of ROS 2 Humble and later (Jazzy, Kilted: the
/// texture, UV and mesh-file fields; Foxy/Galactic lack them and cannot decode it).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Marker {
    pub header: Header,
    pub ns: String,
    pub id: i32,
    pub r#type: i32,
    pub action: i32,
    pub pose: Pose,
    pub scale: Vector3,
    pub color: ColorRGBA,
    pub lifetime: Duration,
    pub frame_locked: bool,
    pub points: Vec<Vector3>,
    pub colors: Vec<ColorRGBA>,
    pub texture_resource: String,
    pub texture: CompressedImage,
    pub uv_coordinates: Vec<UVCoordinate>,
    pub text: String,
    pub mesh_resource: String,
    pub mesh_file: MeshFile,
    pub mesh_use_embedded_materials: bool,
}

impl Marker {
    pub const CUBE: i32 = 1;
    pub const SPHERE: i32 = 2;
    pub const CYLINDER: i32 = 3;
    pub const LINE_LIST: i32 = 5;
    pub const SPHERE_LIST: i32 = 7;
    pub const TRIANGLE_LIST: i32 = 11;
    pub const ADD: i32 = 0;

    /// An ADD marker of `type` in `frame_id`, identity pose, unit scale, opaque white.
    pub fn new(header: Header, ns: &str, id: i32, r#type: i32) -> Self {
        Self {
            header,
            ns: ns.into(),
            id,
            r#type,
            action: Self::ADD,
            pose: Pose {
                position: Vector3::default(),
                orientation: Quaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w: 1.0,
                },
            },
            scale: Vector3 {
                x: 1.0,
                y: 1.0,
                z: 1.0,
            },
            color: ColorRGBA {
                r: 1.0,
                g: 1.0,
                b: 1.0,
                a: 1.0,
            },
            lifetime: Duration::default(),
            frame_locked: false,
            points: Vec::new(),
            colors: Vec::new(),
            texture_resource: String::new(),
            texture: CompressedImage::default(),
            uv_coordinates: Vec::new(),
            text: String::new(),
            mesh_resource: String::new(),
            mesh_file: MeshFile::default(),
            mesh_use_embedded_materials: false,
        }
    }
}

/// visualization_msgs/msg/MarkerArray
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MarkerArray {
    pub markers: Vec<Marker>,
}

/// The `.msg` texts of incise's own types (`incise_msgs/msg/*.msg`), shipped so a ROS user can build
/// the package and so recordings can embed them.
pub const MSG_TEXTS: [(&str, &str); 7] = [
    ("ToolPose", include_str!("../msg/ToolPose.msg")),
    ("ToolWrench", include_str!("../msg/ToolWrench.msg")),
    ("ContactPoint", include_str!("../msg/ContactPoint.msg")),
    ("ContactModel", include_str!("../msg/ContactModel.msg")),
    ("SimStats", include_str!("../msg/SimStats.msg")),
    ("Surface", include_str!("../msg/Surface.msg")),
    (
        "SurfaceTriangle",
        include_str!("../msg/SurfaceTriangle.msg"),
    ),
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
                    "offered_pose_stamp_ns",
                    "offered_model_stamp_ns",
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
                    "pose_seq",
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
