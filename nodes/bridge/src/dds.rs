//! DDS set-up shared by the bridge, the ROS 2 devsim and the tests: a participant on the ROS
//! domain from `ROS_DOMAIN_ID`, bound to loopback unless an interface is named (the network
//! rule: discovery multicast never leaves the host by default).

use ros2_client::dds::rustdds::{DomainParticipant, DomainParticipantBuilder};
use ros2_client::{Context, Node, NodeName, NodeOptions};
use std::net::{IpAddr, Ipv4Addr};

#[derive(Debug, thiserror::Error)]
pub enum DdsError {
    #[error("ROS_DOMAIN_ID=`{0}`: expected an integer 0–232")]
    DomainId(String),
    #[error("DDS: {0}")]
    Dds(String),
}

/// `ROS_DOMAIN_ID` (0 when unset, as in ROS 2).
pub fn domain_id_from_env() -> Result<u16, DdsError> {
    match std::env::var("ROS_DOMAIN_ID") {
        Err(_) => Ok(0),
        Ok(s) if s.trim().is_empty() => Ok(0),
        Ok(s) => match s.trim().parse::<u16>() {
            Ok(d) if d <= 232 => Ok(d),
            _ => Err(DdsError::DomainId(s)),
        },
    }
}

/// A ROS 2 node on `domain_id`, its DDS traffic limited to `interface` (default: loopback), with
/// its spinner (discovery) running on its own thread.
pub fn node(
    name: &str,
    namespace: &str,
    domain_id: u16,
    interface: Option<IpAddr>,
) -> Result<Node, DdsError> {
    Ok(node_with_participant(name, namespace, domain_id, interface)?.0)
}

/// [`node`], and its DDS participant (for discovery data: who publishes what type where).
pub fn node_with_participant(
    name: &str,
    namespace: &str,
    domain_id: u16,
    interface: Option<IpAddr>,
) -> Result<(Node, DomainParticipant), DdsError> {
    let ip = interface.unwrap_or(IpAddr::V4(Ipv4Addr::LOCALHOST));
    let dp = DomainParticipantBuilder::new(domain_id)
        .with_only_networks([ip])
        .same_host_loopback(true)
        .build()
        .map_err(|e| DdsError::Dds(format!("participant on domain {domain_id}: {e:?}")))?;
    let context = Context::from_domain_participant(dp.clone())
        .map_err(|e| DdsError::Dds(format!("ROS 2 context: {e:?}")))?;
    let node_name = NodeName::new(namespace, name)
        .map_err(|e| DdsError::Dds(format!("node name {namespace}/{name}: {e:?}")))?;
    let mut node = context
        .new_node(node_name, NodeOptions::new().enable_rosout(false))
        .map_err(|e| DdsError::Dds(format!("node {namespace}/{name}: {e:?}")))?;
    let spinner = node
        .spinner()
        .map_err(|e| DdsError::Dds(format!("spinner: {e:?}")))?;
    std::thread::Builder::new()
        .name("ros2-spinner".into())
        .spawn(move || {
            let _ = futures::executor::block_on(spinner.spin());
        })
        .map_err(|e| DdsError::Dds(format!("spinner thread: {e}")))?;
    Ok((node, dp))
}
