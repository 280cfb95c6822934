//! ROS 2 topics for the recorder (`incise record --ros-topic /x:pkg/msg/Type`): typed
//! best-effort subscriptions (they match reliable and best-effort publishers) for the message
//! types incise speaks, handed out with the time RustDDS received each sample. The recorder
//! re-encodes them as CDR; ros2-client hands out decoded values only.

use crate::dds;
use crate::names::{ros_now_ns, topic_name, BridgeError};
use incise_msgs::ros::{
    DiagnosticArray, Float64MultiArray, OmniFeedback, PoseStamped, TFMessage, WrenchStamped,
};
use ros2_client::{qos::History, MessageTypeName, QosProfile, Subscription};

/// A received ROS 2 message of a supported type.
pub enum TapMsg {
    Pose(PoseStamped),
    Wrench(WrenchStamped),
    Omni(OmniFeedback),
    Array(Float64MultiArray),
    Tf(TFMessage),
    Diagnostics(DiagnosticArray),
}

enum TapSub {
    Pose(Subscription<PoseStamped>),
    Wrench(Subscription<WrenchStamped>),
    Omni(Subscription<OmniFeedback>),
    Array(Subscription<Float64MultiArray>),
    Tf(Subscription<TFMessage>),
    Diagnostics(Subscription<DiagnosticArray>),
}

/// The types a tap can subscribe, as `package/msg/Type`.
pub const SUPPORTED: [&str; 6] = [
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/WrenchStamped",
    "omni_msgs/msg/OmniFeedback",
    "std_msgs/msg/Float64MultiArray",
    "tf2_msgs/msg/TFMessage",
    "diagnostic_msgs/msg/DiagnosticArray",
];

pub struct RosTap {
    _node: ros2_client::Node,
    subs: Vec<(String, String, TapSub)>,
    /// Samples that did not decode as their topic's type.
    pub bad_messages: u64,
}

impl RosTap {
    /// Subscribe `topics` (`(name, package/msg/Type)`) on `domain_id`, DDS on `interface`
    /// (default loopback).
    pub fn new(
        domain_id: u16,
        interface: Option<std::net::IpAddr>,
        topics: &[(String, String)],
    ) -> Result<Self, BridgeError> {
        let mut node = dds::node("incise_recorder", "/", domain_id, interface)?;
        let qos = QosProfile::subscription_default()
            .reliability_best_effort()
            .history(History::KeepLast { depth: 256 });
        let mut subs = Vec::new();
        for (name, ty) in topics {
            let err = |message: String| BridgeError::Topic {
                topic: name.clone(),
                message,
            };
            let (pkg, t) = ty
                .split_once("/msg/")
                .filter(|_| SUPPORTED.contains(&ty.as_str()))
                .ok_or_else(|| {
                    err(format!(
                        "type `{ty}` cannot be recorded; supported: {}",
                        SUPPORTED.join(", ")
                    ))
                })?;
            let topic = node
                .create_topic(&topic_name("/", name)?, MessageTypeName::new(pkg, t), &qos)
                .map_err(|e| err(format!("{e:?}")))?;
            let e = |e: ros2_client::CreateError| err(format!("{e:?}"));
            let sub = match t {
                "PoseStamped" => TapSub::Pose(node.create_subscription(&topic, None).map_err(e)?),
                "WrenchStamped" => {
                    TapSub::Wrench(node.create_subscription(&topic, None).map_err(e)?)
                }
                "OmniFeedback" => TapSub::Omni(node.create_subscription(&topic, None).map_err(e)?),
                "Float64MultiArray" => {
                    TapSub::Array(node.create_subscription(&topic, None).map_err(e)?)
                }
                "TFMessage" => TapSub::Tf(node.create_subscription(&topic, None).map_err(e)?),
                _ => TapSub::Diagnostics(node.create_subscription(&topic, None).map_err(e)?),
            };
            subs.push((name.clone(), ty.clone(), sub));
        }
        Ok(Self {
            _node: node,
            subs,
            bad_messages: 0,
        })
    }

    /// `(topic, type)` of each subscription.
    pub fn topics(&self) -> Vec<(String, String)> {
        self.subs
            .iter()
            .map(|(n, t, _)| (n.clone(), t.clone()))
            .collect()
    }

    /// Every sample that has arrived: `f(topic, received ROS time ns, message)`.
    pub fn drain(&mut self, f: &mut dyn FnMut(&str, i64, TapMsg)) {
        fn take<M: 'static + serde::de::DeserializeOwned>(
            s: &Subscription<M>,
            bad: &mut u64,
            mut f: impl FnMut(i64, M),
        ) {
            loop {
                match s.take() {
                    Ok(Some((m, info))) => f(dds::received_ns(&info).unwrap_or_else(ros_now_ns), m),
                    Ok(None) => break,
                    Err(_) => {
                        *bad += 1;
                        break;
                    }
                }
            }
        }
        let bad = &mut self.bad_messages;
        for (name, _, sub) in &self.subs {
            match sub {
                TapSub::Pose(s) => take(s, bad, |t, m| f(name, t, TapMsg::Pose(m))),
                TapSub::Wrench(s) => take(s, bad, |t, m| f(name, t, TapMsg::Wrench(m))),
                TapSub::Omni(s) => take(s, bad, |t, m| f(name, t, TapMsg::Omni(m))),
                TapSub::Array(s) => take(s, bad, |t, m| f(name, t, TapMsg::Array(m))),
                TapSub::Tf(s) => take(s, bad, |t, m| f(name, t, TapMsg::Tf(m))),
                TapSub::Diagnostics(s) => take(s, bad, |t, m| f(name, t, TapMsg::Diagnostics(m))),
            }
        }
    }
}
