//! The transport baseline of `incise bench bridge`: a raw RustDDS round trip. A ping (a
//! PoseStamped carrying its send time) goes to an echo participant that publishes it straight
//! back — the same participants, QoS, message type and polling as the bridge's own path, without
//! the bridge, the bus and the haptic loop in between. Bridge round trip − this = what the
//! bridge adds.

use crate::dds;
use crate::names::{force_qos, pose_qos, ros_now_ns, topic_name, BridgeError};
use hdrhistogram::Histogram;
use incise_msgs::ros::{Header, Pose, PoseStamped, Quaternion, Time, Vector3};
use ros2_client::{MessageTypeName, Node, Publisher, Subscription};
use std::net::IpAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

const PING: &str = "/incise/bench/ping";
const PONG: &str = "/incise/bench/pong";

fn pose_type() -> MessageTypeName {
    MessageTypeName::new("geometry_msgs", "PoseStamped")
}

/// A pose at (x, 0, 0), unrotated, stamped now: the ping's payload (x 0) and the flood's (x NaN,
/// which the bridge rejects).
fn stamped_now(frame_id: &str, x: f64) -> PoseStamped {
    PoseStamped {
        header: Header {
            stamp: Time::from_ns(ros_now_ns()),
            frame_id: frame_id.into(),
        },
        pose: Pose {
            position: Vector3 { x, y: 0.0, z: 0.0 },
            orientation: Quaternion {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w: 1.0,
            },
        },
    }
}

fn topic_err(topic: &'static str) -> impl Fn(ros2_client::CreateError) -> BridgeError {
    move |e| BridgeError::Topic {
        topic: topic.into(),
        message: format!("{e:?}"),
    }
}

/// A reliable publisher and a best-effort subscription, as between a driver and the bridge.
fn pub_sub(
    node: &mut Node,
    out: &'static str,
    inp: &'static str,
) -> Result<(Publisher<PoseStamped>, Subscription<PoseStamped>), BridgeError> {
    let t_out = node
        .create_topic(&topic_name("/", out)?, pose_type(), &force_qos(true))
        .map_err(topic_err(out))?;
    let t_in = node
        .create_topic(&topic_name("/", inp)?, pose_type(), &pose_qos())
        .map_err(topic_err(inp))?;
    Ok((
        node.create_publisher(&t_out, None)
            .map_err(topic_err(out))?,
        node.create_subscription(&t_in, None)
            .map_err(topic_err(inp))?,
    ))
}

/// A named thread that runs `body(stop)` until `stop` is set; it returns a count. Stopped and
/// joined by `finish` or on drop.
struct Worker {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<u64>>,
}

impl Worker {
    fn start(
        name: &str,
        body: impl FnOnce(&AtomicBool) -> u64 + Send + 'static,
    ) -> Result<Self, BridgeError> {
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let thread = std::thread::Builder::new()
            .name(name.into())
            .spawn(move || body(&s))
            .map_err(|e| BridgeError::Dds(dds::DdsError::Dds(format!("{name} thread: {e}"))))?;
        Ok(Self {
            stop,
            thread: Some(thread),
        })
    }

    fn finish(mut self) -> u64 {
        self.stop.store(true, Ordering::Relaxed);
        self.thread.take().and_then(|t| t.join().ok()).unwrap_or(0)
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The echo: its own participant and thread; stops when dropped.
pub struct RawEcho(Worker);

impl RawEcho {
    pub fn start(domain_id: u16, interface: Option<IpAddr>) -> Result<Self, BridgeError> {
        let mut node = dds::node("incise_bench_echo", "/", domain_id, interface)?;
        let (pong, mut pings) = pub_sub(&mut node, PONG, PING)?;
        let mut waiter = dds::Waiter::new()?;
        waiter.watch(&mut pings)?;
        Ok(Self(Worker::start("bench-echo", move |stop| {
            let _node = node;
            let mut echoed = 0;
            while !stop.load(Ordering::Relaxed) {
                while let Ok(Some((p, _))) = pings.take() {
                    echoed += pong.publish(p).is_ok() as u64;
                }
                waiter.wait(std::time::Duration::from_millis(1));
            }
            echoed
        })?))
    }

    /// Stop; how many pings were echoed.
    pub fn finish(self) -> u64 {
        self.0.finish()
    }
}

/// The pinging side, with the round trips it measured (ns).
pub struct RawPing {
    _node: Node,
    ping: Publisher<PoseStamped>,
    pongs: Subscription<PoseStamped>,
    pub sent: u64,
    pub round_trip: Histogram<u64>,
}

impl RawPing {
    pub fn new(domain_id: u16, interface: Option<IpAddr>) -> Result<Self, BridgeError> {
        let mut node = dds::node("incise_bench_ping", "/", domain_id, interface)?;
        let (ping, pongs) = pub_sub(&mut node, PING, PONG)?;
        Ok(Self {
            _node: node,
            ping,
            pongs,
            sent: 0,
            round_trip: Histogram::new_with_bounds(1, 10_000_000_000, 3)
                .expect("static histogram bounds"),
        })
    }

    pub fn ping(&mut self) {
        self.sent += self.ping.publish(stamped_now("bench", 0.0)).is_ok() as u64;
    }

    /// Take the pongs that have arrived; true if any did.
    pub fn take_pongs(&mut self) -> bool {
        let mut any = false;
        while let Ok(Some((p, info))) = self.pongs.take() {
            any = true;
            let received = dds::received_ns(&info).unwrap_or_else(ros_now_ns);
            self.round_trip
                .saturating_record((received - p.header.stamp.to_ns()).max(1) as u64);
        }
        any
    }
}

/// The message-flood load of `incise bench latency`: its own participant publishes poses the
/// bridge must reject (a NaN position) on the bridge's pose topic, `rate_hz` of them, in bursts
/// each millisecond. The bridge receives, decodes and counts every one (its `bad_poses`) beside
/// the device's poses — on the same reader, so a flood can also crowd them out.
pub struct Flooder(Worker);

impl Flooder {
    pub fn start(
        domain_id: u16,
        interface: Option<IpAddr>,
        pose_topic: &str,
        rate_hz: f64,
    ) -> Result<Self, BridgeError> {
        let mut node = dds::node("incise_bench_flood", "/", domain_id, interface)?;
        let topic = node
            .create_topic(&topic_name("/", pose_topic)?, pose_type(), &force_qos(true))
            .map_err(|e| BridgeError::Topic {
                topic: pose_topic.into(),
                message: format!("{e:?}"),
            })?;
        let publisher: Publisher<PoseStamped> =
            node.create_publisher(&topic, None)
                .map_err(|e| BridgeError::Topic {
                    topic: pose_topic.into(),
                    message: format!("{e:?}"),
                })?;
        let per_ms = (rate_hz / 1000.0).max(0.0);
        Ok(Self(Worker::start("bench-flood", move |stop| {
            let _node = node;
            let (mut sent, mut owed) = (0u64, 0.0f64);
            while !stop.load(Ordering::Relaxed) {
                owed += per_ms;
                while owed >= 1.0 {
                    owed -= 1.0;
                    sent += publisher.publish(stamped_now("flood", f64::NAN)).is_ok() as u64;
                }
                std::thread::sleep(std::time::Duration::from_millis(1));
            }
            sent
        })?))
    }

    /// Stop; how many poses were published.
    pub fn finish(self) -> u64 {
        self.0.finish()
    }
}
