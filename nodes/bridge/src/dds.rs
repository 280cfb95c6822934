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
    node_with_options(
        name,
        namespace,
        domain_id,
        interface,
        NodeOptions::new().enable_rosout(false),
    )
}

/// [`node_with_participant`] with its own node options (a node a lab inspects: `/rosout`,
/// declared parameters and the parameter services `ros2 param` calls).
pub fn node_with_options(
    name: &str,
    namespace: &str,
    domain_id: u16,
    interface: Option<IpAddr>,
    options: NodeOptions,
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
        .new_node(node_name, options)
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

/// Sleeps until a DDS reader has data (or a timeout). ros2-client hands samples over by `take()`;
/// polling with short sleeps would cost a timer wake-up every few microseconds (expensive on a
/// virtual machine: tens of µs of CPU each), so the DDS loops here (bridge, bench echo) block on
/// their readers' notifications instead and wake once per sample.
pub struct Waiter {
    poll: mio::Poll,
    events: mio::Events,
}

impl Waiter {
    pub fn new() -> Result<Self, DdsError> {
        Ok(Self {
            poll: mio::Poll::new().map_err(|e| DdsError::Dds(format!("mio poll: {e}")))?,
            events: mio::Events::with_capacity(8),
        })
    }

    /// Wake when `reader` has data.
    pub fn watch(&self, reader: &mut impl mio::event::Source) -> Result<(), DdsError> {
        self.poll
            .registry()
            .register(reader, mio::Token(0), mio::Interest::READABLE)
            .map_err(|e| DdsError::Dds(format!("watching a reader: {e}")))
    }

    /// Block until a watched reader has data or `timeout` passes; true on data. Spurious wake-ups
    /// are harmless: the caller drains with `take()` until `None`.
    pub fn wait(&mut self, timeout: std::time::Duration) -> bool {
        match self.poll.poll(&mut self.events, Some(timeout)) {
            Ok(()) => !self.events.is_empty(),
            Err(_) => false,
        }
    }
}

/// When RustDDS received a sample (its reader stamps each one on arrival), ROS time ns. Latency
/// measured from here does not depend on how often the taking loop polls.
pub fn received_ns(info: &ros2_client::MessageInfo) -> Option<i64> {
    info.received_timestamp().map(|t| t.to_nanos())
}
