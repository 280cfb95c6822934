//! Device profiles: which topics and types a driver speaks, its units, axes and force limit
//! (`config/devices/*.toml`, built in by name), and the conversions between its messages and
//! incise's world frame (REP 103, metres, newtons).

use incise_msgs::ros::{
    Float64MultiArray, Header, MultiArrayDimension, MultiArrayLayout, OmniFeedback, PoseStamped,
    Time, Vector3 as RosVector3, Wrench, WrenchStamped,
};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use serde::Deserialize;
use std::path::Path;

/// The profiles built into the binary, by name.
pub const BUILTIN: [(&str, &str); 4] = [
    (
        "generic",
        include_str!("../../../config/devices/generic.toml"),
    ),
    ("omni", include_str!("../../../config/devices/omni.toml")),
    (
        "forcedimension",
        include_str!("../../../config/devices/forcedimension.toml"),
    ),
    ("crtk", include_str!("../../../config/devices/crtk.toml")),
];

#[derive(Debug, thiserror::Error)]
pub enum ProfileError {
    #[error("device profile `{0}`: no such file and not a built-in profile (generic, omni, forcedimension, crtk)")]
    Unknown(String),
    #[error("device profile {source_name}: {message}")]
    Invalid {
        source_name: String,
        message: String,
    },
}

/// How the force goes out.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ForceType {
    /// geometry_msgs/msg/WrenchStamped
    WrenchStamped,
    /// omni_msgs/msg/OmniFeedback
    OmniFeedback,
    /// std_msgs/msg/Float64MultiArray [fx, fy, fz]
    Float64MultiArray,
}

impl ForceType {
    /// ROS package and type name (the DDS type is `<pkg>::msg::dds_::<Type>_`).
    pub fn ros_type(self) -> (&'static str, &'static str) {
        match self {
            Self::WrenchStamped => ("geometry_msgs", "WrenchStamped"),
            Self::OmniFeedback => ("omni_msgs", "OmniFeedback"),
            Self::Float64MultiArray => ("std_msgs", "Float64MultiArray"),
        }
    }
}

/// How the driver reports the grasper's state (what closes a grasping tool).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GripType {
    /// omni_msgs/msg/OmniButtonEvent: grey button → bit 0 of `ToolPose::buttons`, white → bit 1.
    OmniButtons,
    /// sensor_msgs/msg/JointState: position[0] / `grip_open` → `ToolPose::gripper` (0 closed … 1
    /// open).
    JointState,
}

impl GripType {
    /// ROS package and type name.
    pub fn ros_type(self) -> (&'static str, &'static str) {
        match self {
            Self::OmniButtons => ("omni_msgs", "OmniButtonEvent"),
            Self::JointState => ("sensor_msgs", "JointState"),
        }
    }
}

/// The driver's grasper topic.
#[derive(Clone, Debug, PartialEq)]
pub struct Grip {
    pub topic: String,
    pub kind: GripType,
    /// The joint position of a fully open gripper (rad or m), for `joint_state`.
    pub open: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ProfileFile {
    grip_topic: Option<String>,
    grip_type: Option<GripType>,
    grip_open: Option<f64>,
    pose_topic: String,
    force_topic: String,
    force_type: ForceType,
    position_scale: f64,
    axes: [String; 3],
    max_force: f64,
    force_reliable: bool,
    frame_id: String,
}

/// A device profile, validated.
#[derive(Clone, Debug, PartialEq)]
pub struct Profile {
    pub name: String,
    pub pose_topic: String,
    pub force_topic: String,
    pub force_type: ForceType,
    /// Device position units → metres.
    pub position_scale: f64,
    /// Device axes → world axes (a signed permutation: a proper rotation).
    pub rotation: Matrix3<f64>,
    /// The device's force limit, N (the bridge clamps to it, whatever the loop sends).
    pub max_force: f64,
    /// Reliable force publisher (best effort for drivers that subscribe best effort only).
    pub force_reliable: bool,
    pub frame_id: String,
    /// Where the driver says whether the grasper is closed (none: the device cannot grasp).
    pub grip: Option<Grip>,
}

impl Profile {
    /// A built-in profile by name, or a TOML file.
    pub fn load(name_or_path: &str) -> Result<Self, ProfileError> {
        if let Some((name, text)) = BUILTIN.iter().find(|(n, _)| *n == name_or_path) {
            return Self::parse(text, name);
        }
        let path = Path::new(name_or_path);
        let text = std::fs::read_to_string(path)
            .map_err(|_| ProfileError::Unknown(name_or_path.to_string()))?;
        Self::parse(&text, name_or_path)
    }

    pub fn parse(text: &str, source_name: &str) -> Result<Self, ProfileError> {
        let invalid = |message: String| ProfileError::Invalid {
            source_name: source_name.to_string(),
            message,
        };
        let f: ProfileFile = toml::from_str(text).map_err(|e| invalid(e.to_string()))?;
        if !(f.position_scale.is_finite() && f.position_scale > 0.0) {
            return Err(invalid(format!(
                "position_scale = {}: expected a positive number (device units → m)",
                f.position_scale
            )));
        }
        if !(f.max_force.is_finite() && f.max_force > 0.0 && f.max_force <= 100.0) {
            return Err(invalid(format!(
                "max_force = {}: expected 0 < N ≤ 100",
                f.max_force
            )));
        }
        let mut rotation = Matrix3::<f64>::zeros();
        for (row, a) in f.axes.iter().enumerate() {
            let (sign, axis) = match a.strip_prefix('-') {
                Some(rest) => (-1.0, rest),
                None => (1.0, a.strip_prefix('+').unwrap_or(a)),
            };
            let col = match axis {
                "x" => 0,
                "y" => 1,
                "z" => 2,
                _ => {
                    return Err(invalid(format!(
                        "axes[{row}] = `{a}`: expected x, y or z with an optional sign"
                    )))
                }
            };
            rotation[(row, col)] = sign;
        }
        if (rotation.determinant() - 1.0).abs() > 1e-9 {
            return Err(invalid(format!(
                "axes = {:?}: not a rotation (each device axis once; an even number of sign flips for a permutation that keeps handedness)",
                f.axes
            )));
        }
        for (key, topic) in [
            ("pose_topic", &f.pose_topic),
            ("force_topic", &f.force_topic),
        ] {
            if topic.is_empty() || topic.contains(char::is_whitespace) {
                return Err(invalid(format!(
                    "{key} = `{topic}`: expected a ROS topic name"
                )));
            }
        }
        let grip = match (&f.grip_topic, f.grip_type) {
            (None, None) => {
                if f.grip_open.is_some() {
                    return Err(invalid("grip_open without grip_topic and grip_type".into()));
                }
                None
            }
            (Some(topic), Some(kind)) => {
                if topic.is_empty() || topic.contains(char::is_whitespace) {
                    return Err(invalid(format!(
                        "grip_topic = `{topic}`: expected a ROS topic name"
                    )));
                }
                let open = f.grip_open.unwrap_or(1.0);
                if !(open.is_finite() && open > 0.0) {
                    return Err(invalid(format!(
                        "grip_open = {open}: expected the joint position of an open gripper, > 0"
                    )));
                }
                Some(Grip {
                    topic: topic.clone(),
                    kind,
                    open,
                })
            }
            _ => {
                return Err(invalid(
                    "grip_topic and grip_type go together (omni_buttons or joint_state)".into(),
                ))
            }
        };
        Ok(Self {
            grip,
            name: source_name.to_string(),
            pose_topic: f.pose_topic,
            force_topic: f.force_topic,
            force_type: f.force_type,
            position_scale: f.position_scale,
            rotation,
            max_force: f.max_force,
            force_reliable: f.force_reliable,
            frame_id: f.frame_id,
        })
    }

    /// A device pose → world position and orientation; `None` for non-finite or absurd input
    /// (the caller counts and reports it).
    pub fn pose_to_world(&self, p: &PoseStamped) -> Option<(Vector3<f64>, UnitQuaternion<f64>)> {
        let v = p.pose.position;
        let q = p.pose.orientation;
        let all = [v.x, v.y, v.z, q.x, q.y, q.z, q.w];
        if !all.iter().all(|c| c.is_finite()) {
            return None;
        }
        let position = self.rotation * Vector3::new(v.x, v.y, v.z) * self.position_scale;
        let qn = (q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w).sqrt();
        if !(0.5..2.0).contains(&qn) || position.norm() > 100.0 {
            return None;
        }
        let device = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z));
        let r = UnitQuaternion::from_matrix(&self.rotation);
        // the tool's frame expressed in world axes: R · q_device · Rᵀ
        Some((position, r * device * r.inverse()))
    }

    /// The stylus buttons as `ToolPose::buttons` bits (grey 0, white 1).
    pub fn buttons_of(m: &incise_msgs::ros::OmniButtonEvent) -> u32 {
        (m.grey_button != 0) as u32 | ((m.white_button != 0) as u32) << 1
    }

    /// A gripper joint state → the opening, 0 closed … 1 open; `None` when it holds no finite
    /// position.
    pub fn opening_of(&self, m: &incise_msgs::ros::JointState) -> Option<f64> {
        let open = self.grip.as_ref().map_or(1.0, |g| g.open);
        m.position
            .first()
            .filter(|p| p.is_finite())
            .map(|p| (p / open).clamp(0.0, 1.0))
    }

    /// A world position → the device's units and axes (the inverse of [`Profile::pose_to_world`]'s
    /// position; a stand-in driver publishes this).
    pub fn world_to_device(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.rotation.transpose() * x / self.position_scale
    }

    /// A world force (N) → the device's axes, clamped to its limit; non-finite → zero.
    pub fn force_to_device(&self, f: &[f64; 3]) -> Vector3<f64> {
        let f = Vector3::from(*f);
        if !f.iter().all(|c| c.is_finite()) {
            return Vector3::zeros();
        }
        let d = self.rotation.transpose() * f;
        let n = d.norm();
        if n > self.max_force {
            d * (self.max_force / n)
        } else {
            d
        }
    }
}

/// The force message of one profile, ready to publish.
#[derive(Clone, Debug, PartialEq)]
pub enum ForceMsg {
    Wrench(WrenchStamped),
    Omni(OmniFeedback),
    Array(Float64MultiArray),
}

impl Profile {
    /// The device's force message for a world force, stamped `ros_ns` (ROS time: the stamp of
    /// the device pose it answers, where there is a header).
    pub fn force_msg(&self, f_world: &[f64; 3], ros_ns: i64) -> ForceMsg {
        let d = self.force_to_device(f_world);
        let v = RosVector3 {
            x: d.x,
            y: d.y,
            z: d.z,
        };
        match self.force_type {
            ForceType::WrenchStamped => ForceMsg::Wrench(WrenchStamped {
                header: Header {
                    stamp: Time::from_ns(ros_ns),
                    frame_id: self.frame_id.clone(),
                },
                wrench: Wrench {
                    force: v,
                    torque: RosVector3::default(),
                },
            }),
            ForceType::OmniFeedback => ForceMsg::Omni(OmniFeedback {
                force: v,
                position: RosVector3::default(),
            }),
            ForceType::Float64MultiArray => ForceMsg::Array(Float64MultiArray {
                layout: MultiArrayLayout {
                    dim: vec![MultiArrayDimension {
                        label: "force".into(),
                        size: 3,
                        stride: 3,
                    }],
                    data_offset: 0,
                },
                data: vec![d.x, d.y, d.z],
            }),
        }
    }
}
