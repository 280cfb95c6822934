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

/// The profiles built into the binary, by name: one per driver (and per variant of a driver
/// that speaks differently), each written from that driver's source, cited beside every key.
pub const BUILTIN: [(&str, &str); 7] = [
    (
        "generic",
        include_str!("../../../config/devices/generic.toml"),
    ),
    ("omni", include_str!("../../../config/devices/omni.toml")),
    (
        "touch-wrench",
        include_str!("../../../config/devices/touch-wrench.toml"),
    ),
    (
        "forcedimension",
        include_str!("../../../config/devices/forcedimension.toml"),
    ),
    (
        "forcedimension-omega7",
        include_str!("../../../config/devices/forcedimension-omega7.toml"),
    ),
    (
        "dvrk-mtm",
        include_str!("../../../config/devices/dvrk-mtm.toml"),
    ),
    // the name earlier versions used for the dVRK's MTMs; the same driver
    (
        "crtk",
        include_str!("../../../config/devices/dvrk-mtm.toml"),
    ),
];

/// The built-in names, for messages.
pub fn builtin_names() -> String {
    BUILTIN
        .iter()
        .map(|(n, _)| *n)
        .collect::<Vec<_>>()
        .join(", ")
}

#[derive(Debug, thiserror::Error)]
pub enum ProfileError {
    #[error("device profile `{0}`: no such file and not a built-in profile ({names})", names = builtin_names())]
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
    /// std_msgs/msg/Float64MultiArray, laid out by `command_layout`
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
    /// std_msgs/msg/Bool: the device's button → bit 0 of `ToolPose::buttons`.
    Bool,
}

impl GripType {
    /// ROS package and type name.
    pub fn ros_type(self) -> (&'static str, &'static str) {
        match self {
            Self::OmniButtons => ("omni_msgs", "OmniButtonEvent"),
            Self::JointState => ("sensor_msgs", "JointState"),
            Self::Bool => ("std_msgs", "Bool"),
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

/// DDS reliability of one topic.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Reliability {
    Reliable,
    BestEffort,
}

/// DDS durability of one topic.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Durability {
    Volatile,
    TransientLocal,
}

/// The QoS the driver uses on one topic: its publisher's (pose, grip) or its subscription's
/// (force). The bridge takes the same on its side, which always matches.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct TopicQos {
    #[serde(default = "reliable")]
    pub reliability: Reliability,
    #[serde(default = "volatile")]
    pub durability: Durability,
    /// KEEP_LAST history depth.
    #[serde(default = "depth10")]
    pub depth: u32,
}

fn reliable() -> Reliability {
    Reliability::Reliable
}
fn volatile() -> Durability {
    Durability::Volatile
}
fn depth10() -> u32 {
    10
}

impl Default for TopicQos {
    /// rclcpp's default (`rclcpp::QoS(10)`): reliable, volatile, keep last 10 — what a driver
    /// that says nothing else gets.
    fn default() -> Self {
        Self {
            reliability: Reliability::Reliable,
            durability: Durability::Volatile,
            depth: 10,
        }
    }
}

impl TopicQos {
    /// As ros2-client takes it.
    pub fn to_ros(self) -> ros2_client::QosProfile {
        use ros2_client::qos::{Durability as D, History, WhenFull};
        let q = ros2_client::QosProfile::subscription_default()
            .history(History::KeepLast {
                depth: self.depth.max(1) as usize,
            })
            .durability(match self.durability {
                Durability::Volatile => D::Volatile,
                Durability::TransientLocal => D::TransientLocal,
            });
        match self.reliability {
            Reliability::Reliable => q.reliability_reliable(WhenFull::DEFAULT),
            Reliability::BestEffort => q.reliability_best_effort(),
        }
    }

    /// `reliable, volatile, depth 1`
    pub fn describe(&self) -> String {
        format!(
            "{}, {}, depth {}",
            self.reliability.name(),
            self.durability.name(),
            self.depth
        )
    }
}

impl Reliability {
    /// As the profile and `--qos` spell it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Reliable => "reliable",
            Self::BestEffort => "best_effort",
        }
    }
}

impl Durability {
    /// As the profile and `--qos` spell it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Volatile => "volatile",
            Self::TransientLocal => "transient_local",
        }
    }
}

/// DDS's request-vs-offered rule: the policy (`reliability` or `durability`) a reader asking
/// `ask` cannot get from a writer offering `offer` — DDS then never matches them — or `None`.
pub fn unmatched(
    offer: (Reliability, Durability),
    ask: (Reliability, Durability),
) -> Option<&'static str> {
    if ask.0 == Reliability::Reliable && offer.0 == Reliability::BestEffort {
        Some("reliability")
    } else if ask.1 == Durability::TransientLocal && offer.1 == Durability::Volatile {
        Some("durability")
    } else {
        None
    }
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct QosFile {
    pose: Option<TopicQos>,
    force: Option<TopicQos>,
    grip: Option<TopicQos>,
}

/// The QoS of each of a profile's topics.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub struct ProfileQos {
    pub pose: TopicQos,
    pub force: TopicQos,
    pub grip: TopicQos,
}

/// One element of a Float64MultiArray force command.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Command {
    Fx,
    Fy,
    Fz,
    Tx,
    Ty,
    Tz,
    /// The gripper's (or clutch's) force: incise renders none, so 0.
    G,
    /// A joint the device has but incise does not drive.
    Zero,
}

impl Command {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "fx" => Self::Fx,
            "fy" => Self::Fy,
            "fz" => Self::Fz,
            "tx" => Self::Tx,
            "ty" => Self::Ty,
            "tz" => Self::Tz,
            "g" => Self::G,
            "0" => Self::Zero,
            _ => return None,
        })
    }

    pub fn label(self) -> &'static str {
        match self {
            Self::Fx => "fx",
            Self::Fy => "fy",
            Self::Fz => "fz",
            Self::Tx => "tx",
            Self::Ty => "ty",
            Self::Tz => "tz",
            Self::G => "g",
            Self::Zero => "0",
        }
    }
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
    base_frame: String,
    base_translation: Option<[f64; 3]>,
    max_force: f64,
    max_torque: Option<f64>,
    command_layout: Option<Vec<String>>,
    orientation_absolute_topic: Option<String>,
    #[serde(default)]
    qos: QosFile,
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
    /// The device's base frame in the world: its axes (a signed permutation: a proper rotation)
    /// and its origin, m. world = rotation · device · position_scale + translation.
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
    /// The frame the driver stamps its poses with (`{ns}` is the namespace's last part, e.g.
    /// `MTMR`); the bridge publishes `world` → it on `/tf_static`.
    pub base_frame: String,
    /// The device's force limit, N (the bridge clamps to it, whatever the loop sends).
    pub max_force: f64,
    /// The device's torque limit, N·m (0: it takes no torque; zeros are sent).
    pub max_torque: f64,
    /// Float64MultiArray: what each element of the command is (one per configured interface).
    pub command_layout: Vec<Command>,
    /// A std_msgs/Bool topic the bridge sets `true` (the dVRK's
    /// `body/set_cf_orientation_absolute`: body forces in base-frame axes).
    pub orientation_absolute_topic: Option<String>,
    pub qos: ProfileQos,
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
        let text = incise_msgs::limits::read_text(path)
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
        let max_torque = f.max_torque.unwrap_or(0.0);
        if !(max_torque.is_finite() && (0.0..=10.0).contains(&max_torque)) {
            return Err(invalid(format!(
                "max_torque = {max_torque}: expected 0 ≤ N·m ≤ 10 (0: the device takes no torque)"
            )));
        }
        let rotation = parse_axes(&f.axes).map_err(invalid)?;
        let translation = Vector3::from(f.base_translation.unwrap_or([0.0; 3]));
        if !translation
            .iter()
            .all(|c| c.is_finite() && c.abs() <= 100.0)
        {
            return Err(invalid(format!(
                "base_translation = {:?}: expected finite metres (|x| ≤ 100)",
                translation.as_slice()
            )));
        }
        let name_ok = is_topic_name;
        for (key, topic) in [
            ("pose_topic", Some(&f.pose_topic)),
            ("force_topic", Some(&f.force_topic)),
            (
                "orientation_absolute_topic",
                f.orientation_absolute_topic.as_ref(),
            ),
        ] {
            if let Some(topic) = topic {
                if !name_ok(topic) {
                    return Err(invalid(format!(
                        "{key} = `{topic}`: expected a ROS topic name"
                    )));
                }
            }
        }
        if !name_ok(&f.base_frame) || f.base_frame.starts_with('/') {
            return Err(invalid(format!(
                "base_frame = `{}`: expected a tf2 frame id (no spaces, no leading /)",
                f.base_frame
            )));
        }
        let command_layout = parse_layout(f.force_type, &f.command_layout).map_err(invalid)?;
        let grip = parse_grip(&f.grip_topic, f.grip_type, f.grip_open).map_err(invalid)?;
        let qos = ProfileQos {
            pose: f.qos.pose.unwrap_or_default(),
            force: f.qos.force.unwrap_or_default(),
            grip: f.qos.grip.unwrap_or_default(),
        };
        for (key, q) in [("pose", qos.pose), ("force", qos.force), ("grip", qos.grip)] {
            if !(1..=10_000).contains(&q.depth) {
                return Err(invalid(format!(
                    "qos.{key}.depth = {}: expected 1 … 10000",
                    q.depth
                )));
            }
        }
        Ok(Self {
            grip,
            name: source_name.to_string(),
            pose_topic: f.pose_topic,
            force_topic: f.force_topic,
            force_type: f.force_type,
            position_scale: f.position_scale,
            rotation,
            translation,
            base_frame: f.base_frame,
            max_force: f.max_force,
            max_torque,
            command_layout,
            orientation_absolute_topic: f.orientation_absolute_topic,
            qos,
        })
    }

    /// `--qos pose.reliability=best_effort` (topic `pose`, `force` or `grip`; key `reliability`,
    /// `durability` or `depth`): one QoS setting of the profile overridden.
    pub fn override_qos(&mut self, setting: &str) -> Result<(), ProfileError> {
        let invalid = |message: String| ProfileError::Invalid {
            source_name: self.name.clone(),
            message: format!("--qos {setting}: {message}"),
        };
        let Some((path, value)) = setting.split_once('=') else {
            return Err(invalid(
                "expected TOPIC.KEY=VALUE, e.g. force.reliability=best_effort".into(),
            ));
        };
        let Some((topic, key)) = path.split_once('.') else {
            return Err(invalid(
                "expected TOPIC.KEY=VALUE, e.g. force.reliability=best_effort".into(),
            ));
        };
        let q = match topic {
            "pose" => &mut self.qos.pose,
            "force" => &mut self.qos.force,
            "grip" => &mut self.qos.grip,
            _ => {
                return Err(invalid(format!(
                    "topic `{topic}`: expected pose, force or grip"
                )))
            }
        };
        match (key, value) {
            ("reliability", "reliable") => q.reliability = Reliability::Reliable,
            ("reliability", "best_effort") => q.reliability = Reliability::BestEffort,
            ("durability", "volatile") => q.durability = Durability::Volatile,
            ("durability", "transient_local") => q.durability = Durability::TransientLocal,
            ("depth", d) => match d.parse::<u32>() {
                Ok(d) if (1..=10_000).contains(&d) => q.depth = d,
                _ => return Err(invalid(format!("depth `{d}`: expected 1 … 10000"))),
            },
            ("reliability", v) => {
                return Err(invalid(format!(
                    "reliability `{v}`: expected reliable or best_effort"
                )))
            }
            ("durability", v) => {
                return Err(invalid(format!(
                    "durability `{v}`: expected volatile or transient_local"
                )))
            }
            (k, _) => {
                return Err(invalid(format!(
                    "key `{k}`: expected reliability, durability or depth"
                )))
            }
        }
        Ok(())
    }

    /// The base frame's name in `namespace` (`{ns}` → the namespace's last part: `/MTMR` →
    /// `MTMR`).
    pub fn base_frame_in(&self, namespace: &str) -> String {
        let ns = namespace.trim_matches('/').rsplit('/').next().unwrap_or("");
        self.base_frame.replace("{ns}", ns)
    }

    /// The base frame's rotation as a quaternion (the `/tf_static` world → base transform).
    pub fn base_rotation(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::from_matrix(&self.rotation)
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
        let position =
            self.rotation * Vector3::new(v.x, v.y, v.z) * self.position_scale + self.translation;
        let qn = (q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w).sqrt();
        if !(0.5..2.0).contains(&qn) || position.norm() > 100.0 {
            return None;
        }
        let device = incise_msgs::quat::from_xyzw([q.x, q.y, q.z, q.w]);
        let r = self.base_rotation();
        // the stylus frame re-expressed with world axes, R · q_device · Rᵀ: a stylus at rest
        // holds the scene's tool as the scene draws it, whatever way the base is turned
        Some((position, r * device * r.inverse()))
    }

    /// A world orientation → the driver's (the inverse of [`Profile::pose_to_world`]'s).
    pub fn orientation_to_device(&self, q: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
        let r = self.base_rotation();
        r.inverse() * q * r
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
        self.rotation.transpose() * (x - self.translation) / self.position_scale
    }

    /// A world force (N) → the device's axes, clamped to its limit; non-finite → zero.
    pub fn force_to_device(&self, f: &[f64; 3]) -> Vector3<f64> {
        clamp_to(
            self.rotation.transpose() * Vector3::from(*f),
            self.max_force,
        )
    }

    /// A world torque (N·m) → the device's axes, clamped to its limit (0: none).
    pub fn torque_to_device(&self, t: &[f64; 3]) -> Vector3<f64> {
        clamp_to(
            self.rotation.transpose() * Vector3::from(*t),
            self.max_torque,
        )
    }
}

/// `axes = ["y", "-x", "z"]` → the rotation (world from device); it must be proper.
fn parse_axes(axes: &[String; 3]) -> Result<Matrix3<f64>, String> {
    let mut rotation = Matrix3::<f64>::zeros();
    for (row, a) in axes.iter().enumerate() {
        let (sign, axis) = match a.strip_prefix('-') {
            Some(rest) => (-1.0, rest),
            None => (1.0, a.strip_prefix('+').unwrap_or(a)),
        };
        let col = match axis {
            "x" => 0,
            "y" => 1,
            "z" => 2,
            _ => {
                return Err(format!(
                    "axes[{row}] = `{a}`: expected x, y or z with an optional sign"
                ))
            }
        };
        rotation[(row, col)] = sign;
    }
    if (rotation.determinant() - 1.0).abs() > 1e-9 {
        return Err(format!(
            "axes = {axes:?}: not a rotation (each device axis once; an even number of sign flips for a permutation that keeps handedness)"
        ));
    }
    Ok(rotation)
}

/// `command_layout` of a `float64_multi_array` force (default `[fx, fy, fz]`); none for the
/// other force types.
fn parse_layout(
    force_type: ForceType,
    layout: &Option<Vec<String>>,
) -> Result<Vec<Command>, String> {
    match (force_type, layout) {
        (ForceType::Float64MultiArray, None) => Ok(vec![Command::Fx, Command::Fy, Command::Fz]),
        (ForceType::Float64MultiArray, Some(l)) => {
            if l.is_empty() {
                return Err(
                    "command_layout = []: expected one element per command interface".into(),
                );
            }
            l.iter()
                .enumerate()
                .map(|(i, e)| {
                    Command::parse(e).ok_or_else(|| {
                        format!(
                            "command_layout[{i}] = `{e}`: expected fx, fy, fz, tx, ty, tz, g or 0"
                        )
                    })
                })
                .collect()
        }
        (_, Some(_)) => Err("command_layout: only for force_type = \"float64_multi_array\"".into()),
        (_, None) => Ok(Vec::new()),
    }
}

/// The grasper keys: `grip_topic` and `grip_type` together, `grip_open` only with them.
fn parse_grip(
    topic: &Option<String>,
    kind: Option<GripType>,
    open: Option<f64>,
) -> Result<Option<Grip>, String> {
    match (topic, kind) {
        (None, None) => {
            if open.is_some() {
                return Err("grip_open without grip_topic and grip_type".into());
            }
            Ok(None)
        }
        (Some(topic), Some(kind)) => {
            if !is_topic_name(topic) {
                return Err(format!("grip_topic = `{topic}`: expected a ROS topic name"));
            }
            let open = open.unwrap_or(1.0);
            if !(open.is_finite() && open > 0.0) {
                return Err(format!(
                    "grip_open = {open}: expected the joint position of an open gripper, > 0"
                ));
            }
            Ok(Some(Grip {
                topic: topic.clone(),
                kind,
                open,
            }))
        }
        _ => Err("grip_topic and grip_type go together (omni_buttons, joint_state or bool)".into()),
    }
}

fn is_topic_name(t: &str) -> bool {
    !t.is_empty() && !t.contains(char::is_whitespace)
}

/// `v` with its norm at most `limit`; non-finite → zero.
fn clamp_to(v: Vector3<f64>, limit: f64) -> Vector3<f64> {
    if !v.iter().all(|c| c.is_finite()) || limit <= 0.0 {
        return Vector3::zeros();
    }
    let n = v.norm();
    if n > limit {
        v * (limit / n)
    } else {
        v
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
    /// The device's force message for a world force and torque, stamped `ros_ns` (ROS time: the
    /// stamp of the device pose it answers, where there is a header) in `base_frame`.
    pub fn force_msg(
        &self,
        f_world: &[f64; 3],
        t_world: &[f64; 3],
        ros_ns: i64,
        base_frame: &str,
    ) -> ForceMsg {
        let d = self.force_to_device(f_world);
        let t = self.torque_to_device(t_world);
        let v = |d: Vector3<f64>| RosVector3 {
            x: d.x,
            y: d.y,
            z: d.z,
        };
        match self.force_type {
            ForceType::WrenchStamped => ForceMsg::Wrench(WrenchStamped {
                header: Header {
                    stamp: Time::from_ns(ros_ns),
                    frame_id: base_frame.to_string(),
                },
                wrench: Wrench {
                    force: v(d),
                    torque: v(t),
                },
            }),
            ForceType::OmniFeedback => ForceMsg::Omni(OmniFeedback {
                force: v(d),
                position: RosVector3::default(),
            }),
            ForceType::Float64MultiArray => {
                let data: Vec<f64> = self
                    .command_layout
                    .iter()
                    .map(|c| match c {
                        Command::Fx => d.x,
                        Command::Fy => d.y,
                        Command::Fz => d.z,
                        Command::Tx => t.x,
                        Command::Ty => t.y,
                        Command::Tz => t.z,
                        Command::G | Command::Zero => 0.0,
                    })
                    .collect();
                ForceMsg::Array(Float64MultiArray {
                    layout: MultiArrayLayout {
                        dim: vec![MultiArrayDimension {
                            label: self
                                .command_layout
                                .iter()
                                .map(|c| c.label())
                                .collect::<Vec<_>>()
                                .join(","),
                            size: data.len() as u32,
                            stride: data.len() as u32,
                        }],
                        data_offset: 0,
                    },
                    data,
                })
            }
        }
    }
}
