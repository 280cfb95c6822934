//! The bridge loop: device pose (ROS 2) → `incise/tool/pose` (shared memory), and
//! `incise/tool/wrench` → the device's force message. Bad input is counted and logged once per
//! kind; a driver that stops publishing has its force faded out.

use crate::dds;
use crate::names::grip_topic;
pub use crate::names::{force_qos, pose_qos, ros_now_ns, topic_name, BridgeError};
use crate::profile::{ForceMsg, ForceType, Profile};
use incise_msgs::bus::{drain, Bus};
use incise_msgs::ros::{
    Bool, DiagnosticArray, DiagnosticStatus, Float64MultiArray, Header, KeyValue, OmniFeedback,
    PoseStamped, TFMessage, Time, Transform, TransformStamped, Vector3 as RosVector3,
    WrenchStamped,
};
use incise_msgs::shm::{monotonic_ns, topic, SimStats, ToolPose, ToolWrench};
use ros2_client::log::LogLevel;
use ros2_client::{
    qos::{History, WhenFull},
    MessageTypeName, Name, Node, Publisher, Subscription,
};
use ros2_client::{NodeOptions, ParameterValue, RosoutRaw};
use std::net::IpAddr;
use std::time::Duration;

#[derive(Clone, Debug)]
pub struct BridgeConfig {
    pub profile: Profile,
    /// ROS namespace the profile's relative topics resolve in (e.g. `/MTMR` for a CRTK arm).
    pub namespace: String,
    pub domain_id: u16,
    /// The interface DDS may use (default: loopback only).
    pub interface: Option<IpAddr>,
    pub tool_id: u32,
    /// No pose for this long: the device is gone; its force fades out over `fade`.
    pub pose_timeout: Duration,
    pub fade: Duration,
    /// What viewers get (surface, tool and contact markers).
    pub viz: crate::viz::VizConfig,
}

/// The bridge's configuration as it is written down (a graph, a recording): the profile by name
/// or file with its `--qos` overrides, the rest as [`BridgeConfig`] has it. [`BridgeSetup::config`]
/// loads and validates the profile.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BridgeSetup {
    /// A built-in profile's name or a profile file.
    pub profile: String,
    /// QoS overrides, `TOPIC.KEY=VALUE` (`force.reliability=best_effort`).
    #[serde(default)]
    pub qos: Vec<String>,
    pub namespace: String,
    pub domain_id: u16,
    pub interface: Option<IpAddr>,
    pub tool_id: u32,
    pub pose_timeout: Duration,
    pub fade: Duration,
    pub viz: crate::viz::VizConfig,
}

impl BridgeSetup {
    /// The profile loaded and overridden: the configuration the bridge runs.
    pub fn config(&self) -> Result<BridgeConfig, BridgeError> {
        let mut profile = Profile::load(&self.profile)?;
        for q in &self.qos {
            profile.override_qos(q)?;
        }
        Ok(BridgeConfig {
            profile,
            namespace: self.namespace.clone(),
            domain_id: self.domain_id,
            interface: self.interface,
            tool_id: self.tool_id,
            pose_timeout: self.pose_timeout,
            fade: self.fade,
            viz: self.viz.clone(),
        })
    }
}

/// What the bridge saw, since start.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct BridgeStats {
    /// The bridge's own latency: a pose's arrival → the first force answering it sent, µs
    /// (p50, p99, p999, max, samples).
    pub pose_in_to_force_out_us: Option<[f64; 5]>,
    pub poses_in: u64,
    pub forces_out: u64,
    /// Non-finite, absurd or non-unit poses.
    pub bad_poses: u64,
    /// Samples that did not decode (malformed CDR).
    pub bad_messages: u64,
    /// Times the driver went silent for longer than the timeout.
    pub driver_silences: u64,
    /// Publishers seen on the pose topic with another type (never matched by DDS): the most
    /// seen at once.
    pub wrong_type_publishers: u64,
    /// Driver endpoints on the profile's topics whose QoS DDS will not match with the bridge's
    /// (a reliable subscriber of a best-effort force, …): the most seen at once (a driver that
    /// has gone by the end still counts).
    pub qos_mismatches: u64,
    /// Poses taken from the driver that did not go onto the bus.
    pub poses_not_forwarded: u64,
    /// Commands of the stop's ramp to zero (the last is zero).
    pub release_commands: u64,
}

enum ForcePub {
    Wrench(Publisher<WrenchStamped>),
    Omni(Publisher<OmniFeedback>),
    Array(Publisher<Float64MultiArray>),
}

/// The bridge's ROS side: the pose subscription and the force publisher of a profile.
pub struct RosSide {
    pub node: Node,
    /// For viewers (RViz, Foxglove): the tool frame on `/tf`, the device's base on `/tf_static`
    /// and the graph's health on `/diagnostics`.
    tf: Publisher<TFMessage>,
    tf_static: Publisher<TFMessage>,
    diagnostics: Publisher<DiagnosticArray>,
    participant: ros2_client::dds::rustdds::DomainParticipant,
    /// The DDS names (`rt/…`) of the pose, force and grasper topics.
    pose_dds_name: String,
    force_dds_name: String,
    grip_dds_name: Option<String>,
    poses: Subscription<PoseStamped>,
    force: ForcePub,
    /// The driver's grasper state, where its profile names a topic for it.
    grip: Option<GripSub>,
    /// The dVRK's `body/set_cf_orientation_absolute`, set true.
    orientation_absolute: Option<Publisher<Bool>>,
    /// The device's base frame, as its driver stamps its poses (e.g. `MTMR_base`).
    pub base_frame: String,
    pub profile: Profile,
    /// Mismatched endpoints already reported (by GUID).
    reported: std::collections::HashSet<String>,
}

enum GripSub {
    Buttons(Subscription<incise_msgs::ros::OmniButtonEvent>),
    Joint(Subscription<incise_msgs::ros::JointState>),
    Bool(Subscription<Bool>),
}

/// A topic's DDS name (`rt/…`) from its resolved ROS name.
fn dds_name(name: &Name) -> String {
    // absolute, so the node's namespace does not enter
    name.to_dds_name(
        "rt",
        &ros2_client::NodeName::new("/", "x").expect("static node name"),
        "",
    )
}

/// The bridge's settings as ROS parameters (`ros2 param get /incise_bridge max_force`).
fn parameters(cfg: &BridgeConfig) -> NodeOptions {
    let p = &cfg.profile;
    let s = |v: &str| ParameterValue::String(v.to_string());
    let mut o = NodeOptions::new()
        .enable_rosout(true)
        .declare_parameter("profile", s(&p.name))
        .declare_parameter("namespace", s(&cfg.namespace))
        .declare_parameter("tool_id", ParameterValue::Integer(cfg.tool_id as i64))
        .declare_parameter("pose_topic", s(&p.pose_topic))
        .declare_parameter("force_topic", s(&p.force_topic))
        .declare_parameter("base_frame", s(&p.base_frame_in(&cfg.namespace)))
        .declare_parameter("position_scale", ParameterValue::Double(p.position_scale))
        .declare_parameter("max_force", ParameterValue::Double(p.max_force))
        .declare_parameter("max_torque", ParameterValue::Double(p.max_torque))
        .declare_parameter(
            "pose_timeout_ms",
            ParameterValue::Integer(cfg.pose_timeout.as_millis() as i64),
        );
    for (topic, q) in [
        ("pose", p.qos.pose),
        ("force", p.qos.force),
        ("grip", p.qos.grip),
    ] {
        o = o
            .declare_parameter(&format!("qos.{topic}.reliability"), s(q.reliability.name()))
            .declare_parameter(&format!("qos.{topic}.durability"), s(q.durability.name()))
            .declare_parameter(
                &format!("qos.{topic}.depth"),
                ParameterValue::Integer(q.depth as i64),
            );
    }
    if let Some(g) = &p.grip {
        o = o.declare_parameter("grip_topic", s(&g.topic));
    }
    if !p.command_layout.is_empty() {
        o = o.declare_parameter(
            "command_layout",
            ParameterValue::StringArray(
                p.command_layout
                    .iter()
                    .map(|c| c.label().to_string())
                    .collect(),
            ),
        );
    }
    o
}

impl RosSide {
    pub fn new(cfg: &BridgeConfig) -> Result<Self, BridgeError> {
        let (mut node, participant) = dds::node_with_options(
            "incise_bridge",
            &cfg.namespace,
            cfg.domain_id,
            cfg.interface,
            parameters(cfg),
        )?;
        let p = &cfg.profile;
        let err = |topic: &str| {
            let topic = topic.to_string();
            move |e: ros2_client::CreateError| BridgeError::Topic {
                topic: topic.clone(),
                message: format!("{e:?}"),
            }
        };
        let pose_name = topic_name(&cfg.namespace, &p.pose_topic)?;
        let pose_dds_name = dds_name(&pose_name);
        // poses best effort, depth 1: that matches the driver's publisher whatever its QoS, and
        // a late pose is worth nothing (retransmitting it only delays the next). The force and
        // the grasper take the QoS the driver uses there: always a match
        let pose_topic = node
            .create_topic(
                &pose_name,
                MessageTypeName::new("geometry_msgs", "PoseStamped"),
                &pose_qos(),
            )
            .map_err(err(&p.pose_topic))?;
        let poses = node
            .create_subscription::<PoseStamped>(&pose_topic, None)
            .map_err(err(&p.pose_topic))?;
        let (pkg, ty) = p.force_type.ros_type();
        let force_name = topic_name(&cfg.namespace, &p.force_topic)?;
        let force_dds_name = dds_name(&force_name);
        let force_topic = node
            .create_topic(
                &force_name,
                MessageTypeName::new(pkg, ty),
                &p.qos.force.to_ros(),
            )
            .map_err(err(&p.force_topic))?;
        let force = match p.force_type {
            ForceType::WrenchStamped => ForcePub::Wrench(
                node.create_publisher(&force_topic, None)
                    .map_err(err(&p.force_topic))?,
            ),
            ForceType::OmniFeedback => ForcePub::Omni(
                node.create_publisher(&force_topic, None)
                    .map_err(err(&p.force_topic))?,
            ),
            ForceType::Float64MultiArray => ForcePub::Array(
                node.create_publisher(&force_topic, None)
                    .map_err(err(&p.force_topic))?,
            ),
        };
        let (grip, grip_dds_name) = match &p.grip {
            None => (None, None),
            Some(g) => {
                let (topic, e) = grip_topic(&mut node, &cfg.namespace, g, p.qos.grip)?;
                let sub = match g.kind {
                    crate::profile::GripType::OmniButtons => {
                        GripSub::Buttons(node.create_subscription(&topic, None).map_err(e)?)
                    }
                    crate::profile::GripType::JointState => {
                        GripSub::Joint(node.create_subscription(&topic, None).map_err(e)?)
                    }
                    crate::profile::GripType::Bool => {
                        GripSub::Bool(node.create_subscription(&topic, None).map_err(e)?)
                    }
                };
                (
                    Some(sub),
                    Some(dds_name(&topic_name(&cfg.namespace, &g.topic)?)),
                )
            }
        };
        let orientation_absolute = match &p.orientation_absolute_topic {
            None => None,
            Some(t) => {
                // the dVRK subscribes it with depth 1, reliable (cisst-ros mtsROSBridge.h:301)
                let topic = node
                    .create_topic(
                        &topic_name(&cfg.namespace, t)?,
                        MessageTypeName::new("std_msgs", "Bool"),
                        &force_qos(true),
                    )
                    .map_err(err(t))?;
                Some(node.create_publisher(&topic, None).map_err(err(t))?)
            }
        };
        let viz_qos = crate::viz::viewer_qos();
        let tf_topic = node
            .create_topic(
                &topic_name("/", "/tf")?,
                MessageTypeName::new("tf2_msgs", "TFMessage"),
                &viz_qos,
            )
            .map_err(err("/tf"))?;
        let tf = node.create_publisher(&tf_topic, None).map_err(err("/tf"))?;
        // tf2's static broadcaster: reliable, transient local, depth 1 (a viewer that starts
        // later still gets the base frame)
        let static_qos = ros2_client::QosProfile::publisher_default()
            .history(History::KeepLast { depth: 1 })
            .durability(ros2_client::qos::Durability::TransientLocal)
            .reliability_reliable(WhenFull::DEFAULT);
        let tf_static_topic = node
            .create_topic(
                &topic_name("/", "/tf_static")?,
                MessageTypeName::new("tf2_msgs", "TFMessage"),
                &static_qos,
            )
            .map_err(err("/tf_static"))?;
        let tf_static = node
            .create_publisher(&tf_static_topic, None)
            .map_err(err("/tf_static"))?;
        let diag_topic = node
            .create_topic(
                &topic_name("/", "/diagnostics")?,
                MessageTypeName::new("diagnostic_msgs", "DiagnosticArray"),
                &viz_qos,
            )
            .map_err(err("/diagnostics"))?;
        let diagnostics = node
            .create_publisher(&diag_topic, None)
            .map_err(err("/diagnostics"))?;
        Ok(Self {
            node,
            tf,
            tf_static,
            diagnostics,
            participant,
            pose_dds_name,
            force_dds_name,
            grip_dds_name,
            poses,
            force,
            grip,
            orientation_absolute,
            base_frame: p.base_frame_in(&cfg.namespace),
            profile: p.clone(),
            reported: Default::default(),
        })
    }

    /// Log to stderr (tracing) and to `/rosout`, as a ROS node does.
    pub fn log(&self, level: LogLevel, msg: &str) {
        match level {
            LogLevel::Warn | LogLevel::Error | LogLevel::Fatal => tracing::warn!("{msg}"),
            _ => tracing::info!("{msg}"),
        }
        self.node.rosout_raw(
            ros2_client::builtin_interfaces::Time::now(),
            level,
            self.node.base_name(),
            msg,
            file!(),
            "bridge",
            line!(),
        );
    }

    /// The base frame on `/tf_static` (`world` → `base_frame`) and the dVRK's absolute
    /// orientation flag: sent at start and again now and then (both idempotent), so a driver or
    /// viewer that starts later gets them.
    fn announce(&self) {
        if self.base_frame != "world" {
            let r = self.profile.base_rotation();
            let t = self.profile.translation;
            let _ = self.tf_static.publish(TFMessage {
                transforms: vec![TransformStamped {
                    header: Header {
                        stamp: Time::from_ns(ros_now_ns()),
                        frame_id: "world".into(),
                    },
                    child_frame_id: self.base_frame.clone(),
                    transform: Transform {
                        translation: RosVector3 {
                            x: t.x,
                            y: t.y,
                            z: t.z,
                        },
                        rotation: incise_msgs::ros::Quaternion {
                            x: r.i,
                            y: r.j,
                            z: r.k,
                            w: r.w,
                        },
                    },
                }],
            });
        }
        if let Some(p) = &self.orientation_absolute {
            let _ = p.publish(Bool { data: true });
        }
    }

    /// Driver endpoints on the profile's topics whose QoS DDS will not match with the bridge's,
    /// each described once: which topic, what the driver's side asks or offers, what the
    /// bridge's does, and what follows.
    pub fn qos_mismatches(&mut self) -> (usize, Vec<String>) {
        use ros2_client::dds::rustdds::policy;
        let p = &self.profile;
        use crate::profile::{unmatched, Durability, Reliability};
        let ours = |q: crate::profile::TopicQos| (q.reliability, q.durability);
        let theirs =
            |r: Option<policy::Reliability>, d: Option<policy::Durability>, writer: bool| {
                (
                    // SEDP defaults when absent: a writer is reliable, a reader best effort
                    match r {
                        Some(policy::Reliability::Reliable { .. }) => Reliability::Reliable,
                        Some(policy::Reliability::BestEffort) => Reliability::BestEffort,
                        None if writer => Reliability::Reliable,
                        None => Reliability::BestEffort,
                    },
                    match d {
                        None | Some(policy::Durability::Volatile) => Durability::Volatile,
                        Some(_) => Durability::TransientLocal,
                    },
                )
            };
        let name = |q: (Reliability, Durability)| format!("{}, {}", q.0.name(), q.1.name());
        let mut total = 0;
        let mut new = Vec::new();
        // the pose subscription asks best effort, volatile: no publisher mismatches it
        let pose_sub = crate::profile::TopicQos {
            reliability: crate::profile::Reliability::BestEffort,
            durability: crate::profile::Durability::Volatile,
            depth: 1,
        };
        let mut topics = vec![("pose", &self.pose_dds_name, &p.pose_topic, pose_sub)];
        if let (Some(d), Some(g)) = (&self.grip_dds_name, &p.grip) {
            topics.push(("grip", d, &g.topic, p.qos.grip));
        }
        for w in self.participant.discovered_writers() {
            let t = &w.publication_topic_data;
            for (key, dds, topic, q) in &topics {
                if &&t.topic_name != dds {
                    continue;
                }
                let offer = theirs(t.reliability, t.durability, true);
                if let Some(what) = unmatched(offer, ours(*q)) {
                    total += 1;
                    if self.reported.insert(format!("{:?}", t.key)) {
                        new.push(format!(
                            "{topic}: QoS {what} does not match — the driver publishes {}, the bridge subscribes {} (profile {}): no {key} message will arrive; set the driver's QoS or --qos {key}.{what}={}",
                            name(offer),
                            q.describe(),
                            p.name,
                            if what == "reliability" { "best_effort" } else { "volatile" },
                        ));
                    }
                }
            }
        }
        for r in self.participant.discovered_readers() {
            let t = &r.subscription_topic_data;
            if t.topic_name() != &self.force_dds_name {
                continue;
            }
            let qos = t.qos();
            let ask = theirs(qos.reliability(), qos.durability(), false);
            if let Some(what) = unmatched(ours(p.qos.force), ask) {
                total += 1;
                if self.reported.insert(format!("{:?}", t.key())) {
                    new.push(format!(
                        "{}: QoS {what} does not match — the driver subscribes {}, the bridge publishes {} (profile {}): no force will reach the device; set --qos force.{what}={}",
                        p.force_topic,
                        name(ask),
                        p.qos.force.describe(),
                        p.name,
                        if what == "reliability" { "reliable" } else { "transient_local" },
                    ));
                }
            }
        }
        (total, new)
    }

    /// Take every grasper message that has arrived into (gripper opening, buttons).
    fn take_grip(&self, gripper: &mut f64, buttons: &mut u32) {
        match &self.grip {
            None => {}
            Some(GripSub::Buttons(s)) => {
                while let Ok(Some((m, _))) = s.take() {
                    *buttons = Profile::buttons_of(&m);
                }
            }
            Some(GripSub::Joint(s)) => {
                while let Ok(Some((m, _))) = s.take() {
                    if let Some(g) = self.profile.opening_of(&m) {
                        *gripper = g;
                    }
                }
            }
            Some(GripSub::Bool(s)) => {
                while let Ok(Some((m, _))) = s.take() {
                    *buttons = (*buttons & !1) | m.data as u32;
                }
            }
        }
    }

    /// Publishers discovered on the pose topic whose type is not geometry_msgs/PoseStamped:
    /// `(type name, count)`. DDS never matches them to our reader, so without this check their
    /// data would vanish silently.
    pub fn wrong_type_publishers(&self) -> Option<(String, usize)> {
        const POSE: &str = "geometry_msgs::msg::dds_::PoseStamped_";
        let wrong: Vec<String> = self
            .participant
            .discovered_writers()
            .into_iter()
            .filter(|w| {
                w.publication_topic_data.topic_name == self.pose_dds_name
                    && w.publication_topic_data.type_name != POSE
            })
            .map(|w| w.publication_topic_data.type_name)
            .collect();
        wrong.first().map(|t| (t.clone(), wrong.len()))
    }

    fn send(&self, m: ForceMsg) -> bool {
        match (&self.force, m) {
            (ForcePub::Wrench(p), ForceMsg::Wrench(m)) => p.publish(m).is_ok(),
            (ForcePub::Omni(p), ForceMsg::Omni(m)) => p.publish(m).is_ok(),
            (ForcePub::Array(p), ForceMsg::Array(m)) => p.publish(m).is_ok(),
            _ => false,
        }
    }
}

/// After a pose goes onto the bus, spin this long for the loop's answer: it comes within
/// microseconds when the loop is waiting for this period's pose, and a sleep would add ~60 µs.
const ANSWER_SPIN_NS: u64 = 150_000;
/// Then look every 50 µs for this long before waiting for the next pose.
const ANSWER_WAIT_NS: u64 = 2_000_000;

/// Run the bridge until `stop()`; its counters at the end.
pub fn run(cfg: &BridgeConfig, stop: &dyn Fn() -> bool) -> Result<BridgeStats, BridgeError> {
    let mut b = Bridge::new(cfg)?;
    while !stop() {
        b.turn();
    }
    Ok(b.finish())
}

/// The bridge node: a device profile's ROS 2 side and the shared-memory bus, with the state
/// between two turns of its loop (`new`, then `turn` until done, then `finish` for the counters).
pub struct Bridge<'a> {
    cfg: &'a BridgeConfig,
    ros: RosSide,
    waiter: dds::Waiter,
    pose_pub: incise_msgs::bus::WakingPub<ToolPose>,
    wrench_sub: incise_msgs::bus::Sub<ToolWrench>,
    stats_sub: incise_msgs::bus::Sub<SimStats>,
    viz: crate::viz::Viz,
    sim_stats: Option<SimStats>,
    tool_pose: Option<ToolPose>,
    last_tf: u64,
    last_diag: u64,
    /// Counts at the last /diagnostics: poses in, forces out, fem step.
    diag_prev: (u64, u64, u64),
    st: BridgeStats,
    /// What has been logged once already (non-zero: logged).
    logged: BridgeStats,
    /// Device stamps of recent poses by sequence number: a force answering a pose carries its
    /// stamp back (WrenchStamped), so the device can measure its own round trip.
    device_stamps: [(u64, i64); 64],
    answered: u64,
    added: hdrhistogram::Histogram<u64>,
    seq: u64,
    last_pose_ns: Option<u64>,
    silent: bool,
    /// When the newest pose went onto the bus (the loop's answer is awaited from then).
    pose_out_ns: u64,
    timeout: u64,
    fade: u64,
    /// The last force and torque sent to the driver (what it renders until told otherwise).
    last_sent: Option<([f64; 3], [f64; 3])>,
    topic: String,
    last_check: u64,
    /// The driver's grasper: open, no button, until it says otherwise.
    gripper: f64,
    buttons: u32,
}

impl<'a> Bridge<'a> {
    pub fn new(cfg: &'a BridgeConfig) -> Result<Self, BridgeError> {
        let mut ros = RosSide::new(cfg)?;
        ros.log(
            LogLevel::Info,
            &format!(
                "profile {}: pose {} ({}), force {} ({}), base frame {}",
                ros.profile.name,
                ros.profile.pose_topic,
                ros.profile.qos.pose.describe(),
                ros.profile.force_topic,
                ros.profile.qos.force.describe(),
                ros.base_frame
            ),
        );
        ros.announce();
        let waiter = dds::Waiter::new()?;
        waiter.watch(&mut ros.poses)?;
        // its short sleeps: 50 µs, not the default 50 µs of timer slack on top
        // SAFETY: PR_SET_TIMERSLACK takes an integer argument and touches no memory.
        unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1_000 as libc::c_ulong, 0, 0, 0) };
        let bus = Bus::new("incise-bridge")?;
        let pose_pub = bus.waking_publisher(topic::TOOL_POSE)?;
        let wrench_sub = bus.subscriber(topic::TOOL_WRENCH)?;
        let stats_sub = bus.subscriber(topic::SIM_STATS)?;
        let viz = crate::viz::Viz::new(&mut ros.node, &bus, cfg.viz.clone())?;
        let topic = ros.profile.pose_topic.clone();
        Ok(Self {
            cfg,
            ros,
            waiter,
            pose_pub,
            wrench_sub,
            stats_sub,
            viz,
            sim_stats: None,
            tool_pose: None,
            last_tf: 0,
            last_diag: 0,
            diag_prev: (0, 0, 0),
            st: BridgeStats::default(),
            logged: BridgeStats::default(),
            device_stamps: [(0, 0); 64],
            answered: 0,
            added: hdrhistogram::Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3)
                .expect("static histogram bounds"),
            seq: 0,
            last_pose_ns: None,
            silent: false,
            pose_out_ns: 0,
            timeout: cfg.pose_timeout.as_nanos() as u64,
            fade: cfg.fade.as_nanos().max(1) as u64,
            last_sent: None,
            topic,
            last_check: 0,
            gripper: 1.0,
            buttons: 0,
        })
    }

    /// One turn: the driver's poses onto the bus, the loop's answer back, viewers, health, and
    /// a wait for the next pose.
    pub fn turn(&mut self) {
        // once a second: who else publishes on the pose topic, with what type
        if monotonic_ns().saturating_sub(self.last_check) > 1_000_000_000 {
            self.last_check = monotonic_ns();
            self.check_peers();
        }
        // the grasper first: a pose carries the newest state of it
        self.ros.take_grip(&mut self.gripper, &mut self.buttons);
        self.take_poses();
        self.answer();
        self.viewers_and_health();
        // sleep until the next pose; while one waits for its answer (the loop missed it in
        // the spin above), look again soon; with the driver silent, tick on for the fade-out
        // (mio's timeouts are whole milliseconds: the short look is a plain sleep)
        if self.seq > self.answered && monotonic_ns() - self.pose_out_ns < ANSWER_WAIT_NS {
            std::thread::sleep(Duration::from_micros(50));
        } else {
            self.waiter.wait(Duration::from_millis(1));
        }
    }

    /// Publishers of another type on the pose topic, endpoints whose QoS will not match.
    fn check_peers(&mut self) {
        let (ros, st, topic) = (&mut self.ros, &mut self.st, &self.topic);
        if let Some((ty, n)) = ros.wrong_type_publishers() {
            if st.wrong_type_publishers == 0 {
                ros.log(LogLevel::Warn, &format!("{topic}: {n} publisher(s) of type {ty}, expected geometry_msgs/msg/PoseStamped: their data is ignored"));
            }
            st.wrong_type_publishers = st.wrong_type_publishers.max(n as u64);
        }
        let (n, new) = ros.qos_mismatches();
        for m in new {
            ros.log(LogLevel::Warn, &m);
        }
        // since start, as every counter here: a driver that has gone still mismatched
        st.qos_mismatches = st.qos_mismatches.max(n as u64);
        ros.announce();
    }

    /// Every pose that has arrived, in order, onto the bus (drain until None).
    fn take_poses(&mut self) {
        let cfg = self.cfg;
        loop {
            match self.ros.poses.take() {
                Ok(Some((p, info))) => {
                    // arrival = when RustDDS received it, on our monotonic clock: what the pose
                    // waited for this loop's poll counts as the bridge's latency
                    let mono = monotonic_ns();
                    let waited = dds::received_ns(&info)
                        .map(|r| (ros_now_ns() - r).clamp(0, 1_000_000_000) as u64)
                        .unwrap_or(0);
                    let now = mono - waited;
                    match self.ros.profile.pose_to_world(&p) {
                        Some((x, q)) => {
                            self.seq += 1;
                            let seq = self.seq;
                            self.st.poses_in += 1;
                            self.device_stamps[(seq % 64) as usize] = (seq, p.header.stamp.to_ns());
                            self.last_pose_ns = Some(now);
                            // stamped on arrival: the device's clock is not ours
                            let tp = ToolPose {
                                seq,
                                stamp_ns: now,
                                tool_id: cfg.tool_id,
                                position: [x.x, x.y, x.z],
                                orientation: incise_msgs::quat::to_xyzw(&q),
                                gripper: self.gripper,
                                buttons: self.buttons,
                            };
                            if let Err(e) = self.pose_pub.publish(tp) {
                                self.st.poses_not_forwarded += 1;
                                if self.logged.poses_not_forwarded == 0 {
                                    self.ros.log(LogLevel::Warn, &format!("{}: a pose did not go onto the bus: {e} (counting, logged once)", topic::TOOL_POSE.name));
                                    self.logged.poses_not_forwarded = 1;
                                }
                            }
                            self.pose_out_ns = monotonic_ns();
                            self.tool_pose = Some(tp);
                        }
                        None => self.st.bad_poses += 1,
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    self.st.bad_messages += 1;
                    if self.logged.bad_messages == 0 {
                        self.ros.log(LogLevel::Warn, &format!("{}: a sample that does not decode as geometry_msgs/PoseStamped: {e:?} (counting, logged once)", self.topic));
                        self.logged.bad_messages = 1;
                    }
                    break;
                }
            }
        }
        if self.st.bad_poses > 0 && self.logged.bad_poses == 0 {
            self.ros.log(
                LogLevel::Warn,
                &format!(
                    "{}: rejected a non-finite, absurd or non-unit pose (counting, logged once)",
                    self.topic
                ),
            );
            self.logged.bad_poses = 1;
        }
    }

    /// The newest force, faded out when the driver has gone silent. Right after a pose went
    /// out, wait briefly (spinning) for the loop's answer: it comes within microseconds when
    /// the loop is waiting for this period's pose, and a sleep here would add ~60 µs.
    fn answer(&mut self) {
        let cfg = self.cfg;
        let (answered, pose_out_ns) = (self.answered, self.pose_out_ns);
        let mut newest = None;
        let waiting = self.seq > answered && monotonic_ns() - pose_out_ns < ANSWER_SPIN_NS;
        // the forces of this bridge's device only (the loop serves every device on the bus)
        let mine = |w: ToolWrench, newest: &mut Option<ToolWrench>| {
            if w.tool_id == cfg.tool_id {
                *newest = Some(w);
            }
        };
        drain(&self.wrench_sub, |w| mine(w, &mut newest));
        while waiting
            && newest.is_none_or(|w: ToolWrench| w.pose_seq <= answered)
            && monotonic_ns() - pose_out_ns < ANSWER_SPIN_NS
        {
            std::hint::spin_loop();
            drain(&self.wrench_sub, |w| mine(w, &mut newest));
        }
        let Some(w) = newest else {
            return;
        };
        let now = monotonic_ns();
        let age = self
            .last_pose_ns
            .map(|t| now.saturating_sub(t))
            .unwrap_or(u64::MAX);
        let gain = self.gain(age);
        let f = [w.force[0] * gain, w.force[1] * gain, w.force[2] * gain];
        let torque = [w.torque[0] * gain, w.torque[1] * gain, w.torque[2] * gain];
        let (slot_seq, device_stamp) = self.device_stamps[(w.pose_seq % 64) as usize];
        let stamp = if slot_seq == w.pose_seq && w.pose_seq > 0 {
            device_stamp
        } else {
            ros_now_ns()
        };
        let ros = &self.ros;
        if ros.send(ros.profile.force_msg(&f, &torque, stamp, &ros.base_frame)) {
            self.last_sent = Some((f, torque));
            self.st.forces_out += 1;
            if w.pose_seq > self.answered && w.pose_seq <= self.seq && w.pose_stamp_ns > 0 {
                self.answered = w.pose_seq;
                self.added
                    .saturating_record(monotonic_ns().saturating_sub(w.pose_stamp_ns).max(1));
            }
        }
    }

    /// The force's gain for a newest pose `age` ns old: 1 while the driver talks, fading to 0
    /// over `fade` once it has been silent for `timeout` (logged as it goes and comes back).
    fn gain(&mut self, age: u64) -> f64 {
        let topic = &self.topic;
        if age <= self.timeout {
            if self.silent {
                self.silent = false;
                self.ros
                    .log(LogLevel::Info, &format!("{topic}: poses again"));
            }
            1.0
        } else {
            if !self.silent {
                self.silent = true;
                self.st.driver_silences += 1;
                self.ros.log(
                    LogLevel::Warn,
                    &format!(
                        "{topic}: no pose for {} ms: fading the force out",
                        self.cfg.pose_timeout.as_millis()
                    ),
                );
            }
            (1.0 - (age - self.timeout) as f64 / self.fade as f64).clamp(0.0, 1.0)
        }
    }

    /// Viewers: markers when no pose waits for its answer (a surface takes milliseconds), the
    /// tool frame at 30 Hz, the graph's health at 1 Hz.
    fn viewers_and_health(&mut self) {
        if self.seq <= self.answered || monotonic_ns() - self.pose_out_ns > ANSWER_WAIT_NS {
            self.viz.poll();
        }
        let now = monotonic_ns();
        let sim_stats = &mut self.sim_stats;
        drain(&self.stats_sub, |s| *sim_stats = Some(s));
        if now.saturating_sub(self.last_tf) > 33_000_000 {
            self.last_tf = now;
            if let Some(p) = self.tool_pose {
                let _ = self.ros.tf.publish(tool_tf(&p, self.cfg.tool_id));
            }
        }
        if now.saturating_sub(self.last_diag) > 1_000_000_000 {
            let dt = now.saturating_sub(self.last_diag).max(1) as f64 * 1e-9;
            let step = self.sim_stats.map(|s| s.step).unwrap_or(0);
            let added = &self.added;
            let q = |x: f64| added.value_at_quantile(x) as f64 * 1e-3;
            let (st, prev) = (&self.st, self.diag_prev);
            let rates = Rates {
                pose_hz: (st.poses_in - prev.0) as f64 / dt,
                force_hz: (st.forces_out - prev.1) as f64 / dt,
                fem_step_hz: step.saturating_sub(prev.2) as f64 / dt,
                latency_us: (!added.is_empty()).then(|| [q(0.5), q(0.99)]),
            };
            self.diag_prev = (st.poses_in, st.forces_out, step);
            self.last_diag = now;
            let _ = self.ros.diagnostics.publish(diagnostics(
                st,
                &rates,
                self.sim_stats.as_ref(),
                self.silent,
                &self.topic,
            ));
        }
    }

    /// Stop as a device should be stopped: a driver renders the last command it got until told
    /// otherwise (omni_state holds its `force_feedback`, a forward controller its last command),
    /// so the last force sent ramps down to zero over the fade time, 1 ms apart, and a zero goes
    /// last. Returns the commands sent.
    fn release(&mut self) -> u64 {
        let Some((f, t)) = self.last_sent else {
            return 0;
        };
        let start = monotonic_ns();
        let mut sent = 0;
        loop {
            let g = (1.0 - monotonic_ns().saturating_sub(start) as f64 / self.fade as f64).max(0.0);
            let (fg, tg) = (f.map(|c| c * g), t.map(|c| c * g));
            let ros = &self.ros;
            if ros.send(
                ros.profile
                    .force_msg(&fg, &tg, ros_now_ns(), &ros.base_frame),
            ) {
                sent += 1;
                self.st.forces_out += 1;
            }
            if g == 0.0 {
                break;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        self.last_sent = Some(([0.0; 3], [0.0; 3]));
        sent
    }

    /// The counters, with the bridge's own latency; the driver's force released first
    /// ([`Bridge::release`]).
    pub fn finish(mut self) -> BridgeStats {
        self.st.release_commands = self.release();
        let added = &self.added;
        if !added.is_empty() {
            let q = |x: f64| added.value_at_quantile(x) as f64 * 1e-3;
            self.st.pose_in_to_force_out_us = Some([
                q(0.5),
                q(0.99),
                q(0.999),
                added.max() as f64 * 1e-3,
                added.len() as f64,
            ]);
        }
        self.st
    }
}

/// The tool's frame for `/tf`: `world` → `incise_tool_<id>` (the pose is in the world already;
/// the device's base hangs off `world` on `/tf_static`), stamped in ROS time.
pub fn tool_tf(p: &ToolPose, tool_id: u32) -> TFMessage {
    let [qx, qy, qz, qw] = p.orientation;
    TFMessage {
        transforms: vec![TransformStamped {
            header: Header {
                stamp: Time::from_ns(ros_now_ns()),
                frame_id: "world".into(),
            },
            child_frame_id: format!("incise_tool_{tool_id}"),
            transform: Transform {
                translation: RosVector3 {
                    x: p.position[0],
                    y: p.position[1],
                    z: p.position[2],
                },
                rotation: incise_msgs::ros::Quaternion {
                    x: qx,
                    y: qy,
                    z: qz,
                    w: qw,
                },
            },
        }],
    }
}

/// Rates over the last `/diagnostics` period, and the bridge's latency so far.
#[derive(Clone, Copy, Debug, Default)]
pub struct Rates {
    pub pose_hz: f64,
    pub force_hz: f64,
    pub fem_step_hz: f64,
    /// Pose in → force out, µs: p50, p99.
    pub latency_us: Option<[f64; 2]>,
}

/// `/diagnostics`: the bridge's counters and the fem's step stats, WARN while the driver is
/// silent or bad input has been seen.
pub fn diagnostics(
    st: &BridgeStats,
    rates: &Rates,
    sim: Option<&SimStats>,
    driver_silent: bool,
    pose_topic: &str,
) -> DiagnosticArray {
    let kv = |k: &str, v: String| KeyValue {
        key: k.into(),
        value: v,
    };
    let bad = st.bad_poses + st.bad_messages + st.wrong_type_publishers + st.qos_mismatches;
    let (level, message) = if driver_silent {
        (1, format!("no pose on {pose_topic}: force faded out"))
    } else if bad > 0 {
        (1, format!("{bad} bad inputs on {pose_topic} (see values)"))
    } else {
        (0, "ok".to_string())
    };
    let mut status = vec![DiagnosticStatus {
        level,
        name: "incise: bridge".into(),
        message,
        hardware_id: pose_topic.into(),
        values: vec![
            kv("poses_in", st.poses_in.to_string()),
            kv("forces_out", st.forces_out.to_string()),
            kv("bad_poses", st.bad_poses.to_string()),
            kv("bad_messages", st.bad_messages.to_string()),
            kv(
                "wrong_type_publishers",
                st.wrong_type_publishers.to_string(),
            ),
            kv("qos_mismatches", st.qos_mismatches.to_string()),
            kv("driver_silences", st.driver_silences.to_string()),
            kv("poses_not_forwarded", st.poses_not_forwarded.to_string()),
            kv("pose_rate_hz", format!("{:.1}", rates.pose_hz)),
            kv("force_rate_hz", format!("{:.1}", rates.force_hz)),
            kv(
                "pose_in_to_force_out_p50_us",
                rates
                    .latency_us
                    .map(|l| format!("{:.1}", l[0]))
                    .unwrap_or_default(),
            ),
            kv(
                "pose_in_to_force_out_p99_us",
                rates
                    .latency_us
                    .map(|l| format!("{:.1}", l[1]))
                    .unwrap_or_default(),
            ),
        ],
    }];
    if let Some(s) = sim {
        let age_ms = monotonic_ns().saturating_sub(s.stamp_ns) as f64 * 1e-6;
        status.push(DiagnosticStatus {
            level: if age_ms > 500.0 { 3 } else { 0 },
            name: "incise: fem".into(),
            message: if age_ms > 500.0 {
                format!("no step for {age_ms:.0} ms")
            } else {
                "stepping".into()
            },
            hardware_id: String::new(),
            values: vec![
                kv("step", s.step.to_string()),
                kv("step_rate_hz", format!("{:.1}", rates.fem_step_hz)),
                kv("step_ms", format!("{:.3}", s.step_ns as f64 * 1e-6)),
                kv("elements", s.elements.to_string()),
                kv("dofs", s.dofs.to_string()),
                kv("contacts", s.contacts.to_string()),
                kv("removed_voxels", s.removed_voxels.to_string()),
                kv("triangles", s.triangles.to_string()),
            ],
        });
    }
    DiagnosticArray {
        header: Header {
            stamp: Time::from_ns(ros_now_ns()),
            frame_id: String::new(),
        },
        status,
    }
}
