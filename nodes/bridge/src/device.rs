//! A device driver's side of a profile on ROS 2 (`incise devsim --ros PROFILE`, `incise replay
//! --ros`): it publishes the profile's pose (and grasper) topics in the device's units, axes and
//! frame with the driver's QoS, and takes its force topic. incise-devsim closes the loop through
//! a hand model on it.

use crate::dds;
use crate::names::{ros_now_ns, topic_name, BridgeError};
use crate::profile::{ForceType, Profile};
use incise_msgs::ros::{
    Bool, Float64MultiArray, Header, OmniFeedback, Pose, PoseStamped, Quaternion, Time,
    Vector3 as RosVector3, WrenchStamped,
};
use nalgebra::{UnitQuaternion, Vector3};
use ros2_client::{MessageTypeName, Subscription};

enum ForceSub {
    Wrench(Subscription<WrenchStamped>),
    Omni(Subscription<OmniFeedback>),
    Array(Subscription<Float64MultiArray>),
}

enum GripPub {
    Buttons(ros2_client::Publisher<incise_msgs::ros::OmniButtonEvent>),
    Joint(ros2_client::Publisher<incise_msgs::ros::JointState>),
    Bool(ros2_client::Publisher<Bool>),
}

/// The device's side of a profile on ROS 2.
pub struct RosDevice {
    _node: ros2_client::Node,
    poses: ros2_client::Publisher<PoseStamped>,
    grip: Option<GripPub>,
    /// The gripper opening and buttons last sent, and when (ns).
    grip_sent: Option<(f64, u32, u64)>,
    /// The frame its poses are stamped in (the profile's base frame in its namespace).
    base_frame: String,
    /// The ROS namespace it speaks in.
    pub namespace: String,
    forces: ForceSub,
    pub profile: Profile,
    /// The newest force received, world frame, N.
    pub force: Vector3<f64>,
    pub forces_received: u64,
    pub poses_sent: u64,
    /// Pose sent → the first force answering it received (a WrenchStamped echoes the stamp of the
    /// pose it answers), ns: the round trip as the driver sees it.
    pub round_trip: hdrhistogram::Histogram<u64>,
    /// The stamps of the last poses sent, and whether an answer has been seen.
    sent: [(i64, bool); 64],
    sent_next: usize,
}

impl RosDevice {
    pub fn new(
        profile: Profile,
        namespace: &str,
        domain_id: u16,
        interface: Option<std::net::IpAddr>,
    ) -> Result<Self, BridgeError> {
        let mut node = dds::node("incise_devsim", namespace, domain_id, interface)?;
        let err = |topic: &str| {
            let topic = topic.to_string();
            move |e: ros2_client::CreateError| BridgeError::Topic {
                topic: topic.clone(),
                message: format!("{e:?}"),
            }
        };
        let pose_topic = node
            .create_topic(
                &topic_name(namespace, &profile.pose_topic)?,
                MessageTypeName::new("geometry_msgs", "PoseStamped"),
                &profile.qos.pose.to_ros(),
            )
            .map_err(err(&profile.pose_topic))?;
        let poses = node
            .create_publisher(&pose_topic, None)
            .map_err(err(&profile.pose_topic))?;
        let (pkg, ty) = profile.force_type.ros_type();
        let force_topic = node
            .create_topic(
                &topic_name(namespace, &profile.force_topic)?,
                MessageTypeName::new(pkg, ty),
                &profile.qos.force.to_ros(),
            )
            .map_err(err(&profile.force_topic))?;
        let e = err(&profile.force_topic);
        let forces = match profile.force_type {
            ForceType::WrenchStamped => {
                ForceSub::Wrench(node.create_subscription(&force_topic, None).map_err(e)?)
            }
            ForceType::OmniFeedback => {
                ForceSub::Omni(node.create_subscription(&force_topic, None).map_err(e)?)
            }
            ForceType::Float64MultiArray => {
                ForceSub::Array(node.create_subscription(&force_topic, None).map_err(e)?)
            }
        };
        let grip = match &profile.grip {
            None => None,
            Some(g) => {
                let (topic, e) =
                    crate::names::grip_topic(&mut node, namespace, g, profile.qos.grip)?;
                Some(match g.kind {
                    crate::profile::GripType::OmniButtons => {
                        GripPub::Buttons(node.create_publisher(&topic, None).map_err(e)?)
                    }
                    crate::profile::GripType::JointState => {
                        GripPub::Joint(node.create_publisher(&topic, None).map_err(e)?)
                    }
                    crate::profile::GripType::Bool => {
                        GripPub::Bool(node.create_publisher(&topic, None).map_err(e)?)
                    }
                })
            }
        };
        Ok(Self {
            _node: node,
            poses,
            grip,
            grip_sent: None,
            base_frame: profile.base_frame_in(namespace),
            namespace: namespace.to_string(),
            forces,
            profile,
            force: Vector3::zeros(),
            forces_received: 0,
            poses_sent: 0,
            round_trip: hdrhistogram::Histogram::new_with_bounds(1, 10_000_000_000, 3)
                .expect("static histogram bounds"),
            sent: [(0, true); 64],
            sent_next: 0,
        })
    }

    /// Publish the handle at world position `x` (converted to the device's units and axes).
    pub fn send_pose(&mut self, x: &Vector3<f64>) -> bool {
        self.send_full_pose(x, &UnitQuaternion::identity())
    }

    /// Publish the handle at world position `x` and orientation `q`, in the driver's units,
    /// axes and frame.
    pub fn send_full_pose(&mut self, x: &Vector3<f64>, q: &UnitQuaternion<f64>) -> bool {
        let d = self.profile.world_to_device(x);
        let qd = self.profile.orientation_to_device(q);
        let stamp = ros_now_ns();
        self.sent[self.sent_next] = (stamp, false);
        self.sent_next = (self.sent_next + 1) % self.sent.len();
        self.poses_sent += 1;
        self.poses
            .publish(PoseStamped {
                header: Header {
                    stamp: Time::from_ns(stamp),
                    frame_id: self.base_frame.clone(),
                },
                pose: Pose {
                    position: RosVector3 {
                        x: d.x,
                        y: d.y,
                        z: d.z,
                    },
                    orientation: Quaternion {
                        x: qd.i,
                        y: qd.j,
                        z: qd.k,
                        w: qd.w,
                    },
                },
            })
            .is_ok()
    }

    /// Report the grasper as the driver does: the buttons (omni: grey = bit 0, white = bit 1;
    /// a Bool button = bit 0), a closed gripper (`opening` < 0.5) holding the first button, or
    /// the gripper joint at `opening` × open (dVRK) — on a change, and again every 100 ms (a
    /// late subscriber learns the state). A profile without a grasper topic sends nothing.
    pub fn send_grip(&mut self, opening: f64, buttons: u32) -> bool {
        let Some(grip) = &self.grip else {
            return false;
        };
        let opening = if opening.is_finite() {
            opening.clamp(0.0, 1.0)
        } else {
            1.0
        };
        let closed = opening < 0.5 || buttons & 1 != 0;
        let now = ros_now_ns() as u64;
        let due = self.grip_sent.is_none_or(|(o, b, t)| {
            (o < 0.5) != (opening < 0.5)
                || b != buttons
                || (o - opening).abs() > 0.01
                || now.saturating_sub(t) > 100_000_000
        });
        if !due {
            return true;
        }
        self.grip_sent = Some((opening, buttons, now));
        let open = self.profile.grip.as_ref().map_or(1.0, |g| g.open);
        match grip {
            GripPub::Buttons(p) => p
                .publish(incise_msgs::ros::OmniButtonEvent {
                    grey_button: closed as i32,
                    white_button: (buttons & 2 != 0) as i32,
                })
                .is_ok(),
            GripPub::Bool(p) => p.publish(Bool { data: closed }).is_ok(),
            GripPub::Joint(p) => p
                .publish(incise_msgs::ros::JointState {
                    header: Header {
                        stamp: Time::from_ns(now as i64),
                        frame_id: String::new(),
                    },
                    name: vec!["gripper".into()],
                    position: vec![opening * open],
                    velocity: Vec::new(),
                    effort: Vec::new(),
                })
                .is_ok(),
        }
    }

    /// Take every force that has arrived; the newest (device axes → world) becomes `force`.
    /// Non-finite forces are ignored.
    pub fn take_forces(&mut self) {
        let r = self.profile.rotation;
        let mut newest = None;
        let mut take = |f: [f64; 3]| {
            if f.iter().all(|c| c.is_finite()) {
                newest = Some(r * Vector3::from(f));
            }
        };
        match &self.forces {
            ForceSub::Wrench(s) => {
                while let Ok(Some((m, info))) = s.take() {
                    let f = m.wrench.force;
                    take([f.x, f.y, f.z]);
                    let stamp = m.header.stamp.to_ns();
                    if let Some(slot) = self.sent.iter_mut().find(|(t, seen)| *t == stamp && !seen)
                    {
                        slot.1 = true;
                        let received = dds::received_ns(&info).unwrap_or_else(ros_now_ns);
                        self.round_trip
                            .saturating_record((received - stamp).max(1) as u64);
                    }
                }
            }
            ForceSub::Omni(s) => {
                while let Ok(Some((m, _))) = s.take() {
                    take([m.force.x, m.force.y, m.force.z]);
                }
            }
            ForceSub::Array(s) => {
                // the forward controller takes exactly one value per interface
                // (forward_controllers_base.cpp:157): read the forces where the layout puts them
                let at = |c: crate::profile::Command| {
                    self.profile.command_layout.iter().position(|&l| l == c)
                };
                let idx = [
                    at(crate::profile::Command::Fx),
                    at(crate::profile::Command::Fy),
                    at(crate::profile::Command::Fz),
                ];
                while let Ok(Some((m, _))) = s.take() {
                    if m.data.len() != self.profile.command_layout.len() {
                        continue;
                    }
                    let get = |i: Option<usize>| i.map_or(0.0, |i| m.data[i]);
                    take([get(idx[0]), get(idx[1]), get(idx[2])]);
                }
            }
        }
        if let Some(f) = newest {
            self.force = f;
            self.forces_received += 1;
        }
    }
}

/// `/clock` (rosgraph_msgs/Clock) for a replay: the recorded time, so ROS nodes with
/// `use_sim_time` follow it.
pub struct ReplayClock {
    _node: ros2_client::Node,
    clock: ros2_client::Publisher<incise_msgs::ros::Clock>,
}

impl ReplayClock {
    pub fn new(domain_id: u16, interface: Option<std::net::IpAddr>) -> Result<Self, BridgeError> {
        let mut node = dds::node("incise_replay", "/", domain_id, interface)?;
        let err = |e: ros2_client::CreateError| BridgeError::Topic {
            topic: "/clock".into(),
            message: format!("{e:?}"),
        };
        // reliable, depth 1: matches rclcpp's ClockQoS (best effort, depth 1) and reliable
        // readers alike
        let topic = node
            .create_topic(
                &topic_name("/", "/clock")?,
                MessageTypeName::new("rosgraph_msgs", "Clock"),
                &crate::names::force_qos(true),
            )
            .map_err(err)?;
        let clock = node.create_publisher(&topic, None).map_err(err)?;
        Ok(Self { _node: node, clock })
    }

    /// The clock at `ros_ns` (ROS time, ns).
    pub fn publish(&self, ros_ns: i64) -> bool {
        self.clock
            .publish(incise_msgs::ros::Clock {
                clock: Time::from_ns(ros_ns),
            })
            .is_ok()
    }
}
