//! The names, QoS and errors every ROS 2 side of the bridge shares (the bridge loop, the viewers'
//! markers, the driver stand-ins, the taps and the bench), so none of them imports another.

use crate::dds::DdsError;
use incise_msgs::bus::BusError;
use ros2_client::{
    qos::{History, WhenFull},
    MessageTypeName, Name, Node, QosProfile,
};

pub use incise_msgs::ros::now_ns as ros_now_ns;

#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    #[error(transparent)]
    Dds(#[from] DdsError),
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error("topic `{topic}`: {message}")]
    Topic { topic: String, message: String },
    #[error(transparent)]
    Profile(#[from] crate::profile::ProfileError),
}

/// A topic name resolved against `namespace` (ROS rules: a name without a leading `/` is
/// relative). Resolved here, not by ros2-client, which makes `rt//x` of a relative name in the
/// root namespace.
pub fn topic_name(namespace: &str, t: &str) -> Result<Name, BridgeError> {
    let full = if t.starts_with('/') {
        t.to_string()
    } else {
        format!("{}/{t}", namespace.trim_end_matches('/'))
    };
    let full = if full.starts_with('/') {
        full
    } else {
        format!("/{full}")
    };
    Name::parse(&full).map_err(|e| BridgeError::Topic {
        topic: full.clone(),
        message: format!("not a ROS topic name ({e:?})"),
    })
}

/// Pose subscriptions are best effort: that matches reliable and best-effort driver
/// publishers alike, and a late pose is worth nothing.
pub fn pose_qos() -> QosProfile {
    QosProfile::subscription_default()
        .reliability_best_effort()
        .history(History::KeepLast { depth: 1 })
}

pub fn force_qos(reliable: bool) -> QosProfile {
    let q = QosProfile::publisher_default().history(History::KeepLast { depth: 1 });
    if reliable {
        q.reliability_reliable(WhenFull::DEFAULT)
    } else {
        q.reliability_best_effort()
    }
}

/// The grasper topic of a profile (the driver publishes it, the bridge takes it), and the error
/// its port's creation reports, with the QoS the driver uses (button events come once per
/// change: their drivers publish them reliably).
pub(crate) fn grip_topic(
    node: &mut Node,
    namespace: &str,
    g: &crate::profile::Grip,
    qos: crate::profile::TopicQos,
) -> Result<
    (
        ros2_client::dds::rustdds::Topic,
        impl FnOnce(ros2_client::CreateError) -> BridgeError,
    ),
    BridgeError,
> {
    let (pkg, ty) = g.kind.ros_type();
    let name = g.topic.clone();
    let err = move |e: ros2_client::CreateError| BridgeError::Topic {
        topic: name,
        message: format!("{e:?}"),
    };
    let topic = match node.create_topic(
        &topic_name(namespace, &g.topic)?,
        MessageTypeName::new(pkg, ty),
        &qos.to_ros(),
    ) {
        Ok(t) => t,
        Err(e) => return Err(err(e)),
    };
    Ok((topic, err))
}
