//! The recorder node: every incise service on the bus into a bag. Each sample is written with
//! its receive time as log time and its own stamp (CLOCK_MONOTONIC, mapped to ROS time) as
//! publish time.

use crate::bag::{qos_yaml, BagError, BagWriter, ChannelSpec};
use crate::cdr;
use incise_msgs::bus::{Bus, BusError, Sub, SurfaceSub};
use incise_msgs::ros::RosClock;
use incise_msgs::shm::{
    monotonic_ns, service, topic, ContactModel, SimStats, Surface, ToolPose, ToolWrench,
};
use std::collections::BTreeMap;

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error(transparent)]
    Bag(#[from] BagError),
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error("encoding a message on {topic}: {message}")]
    Encode { topic: String, message: String },
}

/// The bag topic of each incise service, and its ROS type.
pub const CHANNELS: [(&str, &str, &str); 5] = [
    (
        service::TOOL_POSE,
        "/incise/tool/pose",
        "incise_msgs/msg/ToolPose",
    ),
    (
        service::TOOL_WRENCH,
        "/incise/tool/wrench",
        "incise_msgs/msg/ToolWrench",
    ),
    (
        service::SIM_CONTACT,
        "/incise/sim/contact",
        "incise_msgs/msg/ContactModel",
    ),
    (
        service::SIM_STATS,
        "/incise/sim/stats",
        "incise_msgs/msg/SimStats",
    ),
    (
        service::SIM_SURFACE,
        "/incise/sim/surface",
        "incise_msgs/msg/Surface",
    ),
];

pub fn topic_of(service: &str) -> &'static str {
    CHANNELS
        .iter()
        .find(|c| c.0 == service)
        .map(|c| c.1)
        .unwrap_or("")
}

/// ROS time now, ns (unsigned, as MCAP's times are).
pub fn ros_now_ns() -> u64 {
    incise_msgs::ros::now_ns().max(0) as u64
}

fn put<T: serde::Serialize>(
    bag: &mut BagWriter,
    topic: &str,
    log: u64,
    publish: u64,
    v: &T,
) -> Result<(), RecordError> {
    let data = cdr::encode(v).map_err(|e| RecordError::Encode {
        topic: topic.into(),
        message: e.to_string(),
    })?;
    Ok(bag.write(topic, log, publish, &data)?)
}

/// A viewer message derived from a sample: `(viz, bag, log ns, stamp ns, sample)`.
type Derive<T> = fn(&mut crate::viz::Viz, &mut BagWriter, u64, u64, &T) -> Result<(), BagError>;

#[allow(clippy::too_many_arguments)]
fn drain_into<T: serde::Serialize + Copy + std::fmt::Debug + iceoryx2::prelude::ZeroCopySend>(
    sub: &Sub<T>,
    bag: &mut BagWriter,
    viz: &mut Option<crate::viz::Viz>,
    derive: Derive<T>,
    topic: &str,
    clock: &RosClock,
    stamp: impl Fn(&T) -> u64,
) -> Result<(), RecordError> {
    while let Ok(Some(s)) = sub.receive() {
        let v = *s.payload();
        let (log, publish) = (ros_now_ns(), clock.ros(stamp(&v)));
        put(bag, topic, log, publish, &v)?;
        if let Some(viz) = viz.as_mut() {
            derive(viz, bag, log, publish, &v)?;
        }
    }
    Ok(())
}

/// Another source of messages for the bag (the CLI plugs ROS 2 topics in through this: the
/// recorder itself links no DDS).
pub trait Tap {
    /// Its channels, added with the incise ones.
    fn channels(&self) -> Vec<ChannelSpec>;
    /// The messages that have arrived: `f(topic, log ns, publish ns, CDR bytes)`.
    fn drain(&mut self, f: &mut TapSink);
}

/// Where a [`Tap`] hands its messages: `(topic, log ns, publish ns, CDR bytes)`.
pub type TapSink<'a> = dyn FnMut(&str, u64, u64, Vec<u8>) + 'a;

/// The recorder's configuration: the bag to write and what its `incise` metadata record holds
/// (the session's scene, graph and nodes' configurations; the version is added).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecorderConfig {
    pub output: std::path::PathBuf,
    pub metadata: BTreeMap<String, String>,
    /// The viewers' channels derived as it records (`None`: only incise's own).
    #[serde(default)]
    pub viz: Option<crate::viz::VizConfig>,
}

/// Record until `stop()`; the messages written per topic.
pub fn record(
    bus: &Bus,
    cfg: &RecorderConfig,
    mut tap: Option<&mut dyn Tap>,
    stop: &dyn Fn() -> bool,
) -> Result<BTreeMap<String, u64>, RecordError> {
    let mut r = Recorder::new(bus, cfg, tap.as_deref())?;
    loop {
        // one last drain after stop, so nothing received before it is lost
        let stopping = stop();
        r.step(tap.as_deref_mut())?;
        if stopping {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
    r.finish()
}

/// The recorder node: its subscriptions to every incise service and the bag they go into
/// (`new`, `step` every millisecond or so, `finish`).
pub struct Recorder {
    poses: Sub<ToolPose>,
    wrenches: Sub<ToolWrench>,
    contacts: Sub<ContactModel>,
    stats: Sub<SimStats>,
    surfaces: SurfaceSub,
    bag: BagWriter,
    viz: Option<crate::viz::Viz>,
    clock: RosClock,
    last_flush: u64,
}

impl Recorder {
    /// Subscribe, then create the bag (a graph starts its publishers once the bag exists) with
    /// the incise channels, the tap's, and `metadata` (the version added).
    pub fn new(
        bus: &Bus,
        cfg: &RecorderConfig,
        tap: Option<&dyn Tap>,
    ) -> Result<Self, RecordError> {
        let (path, mut metadata) = (cfg.output.as_path(), cfg.metadata.clone());
        let poses = bus.recording_subscriber(topic::TOOL_POSE)?;
        let wrenches = bus.recording_subscriber(topic::TOOL_WRENCH)?;
        let contacts = bus.recording_subscriber(topic::SIM_CONTACT)?;
        let stats = bus.recording_subscriber(topic::SIM_STATS)?;
        let surfaces = bus.surface_subscriber()?;
        let mut bag = BagWriter::create(path)?;
        for (_, topic, ty) in CHANNELS {
            bag.add_channel(&ChannelSpec {
                topic: topic.into(),
                ros_type: ty.into(),
                qos: qos_yaml(true, 16),
            })?;
        }
        if let Some(t) = tap {
            for c in t.channels() {
                bag.add_channel(&c)?;
            }
        }
        let viz = cfg.viz.clone().map(crate::viz::Viz::new);
        if let Some(v) = &viz {
            for c in v.channels() {
                bag.add_channel(&c)?;
            }
        }
        metadata.insert("incise_version".into(), env!("CARGO_PKG_VERSION").into());
        bag.metadata("incise", metadata)?;
        Ok(Self {
            poses,
            wrenches,
            contacts,
            stats,
            surfaces,
            bag,
            viz,
            clock: RosClock::new(),
            last_flush: monotonic_ns(),
        })
    }

    /// Everything that has arrived into the bag (and the tap's messages); a chunk closes at
    /// least once a second even when nothing arrives.
    pub fn step(&mut self, tap: Option<&mut (dyn Tap + '_)>) -> Result<(), RecordError> {
        use crate::viz::Viz;
        let (bag, clock, viz) = (&mut self.bag, &self.clock, &mut self.viz);
        drain_into(
            &self.poses,
            bag,
            viz,
            Viz::pose,
            topic_of(service::TOOL_POSE),
            clock,
            |p| p.stamp_ns,
        )?;
        drain_into(
            &self.wrenches,
            bag,
            viz,
            Viz::wrench,
            topic_of(service::TOOL_WRENCH),
            clock,
            |w| w.stamp_ns,
        )?;
        drain_into(
            &self.contacts,
            bag,
            viz,
            Viz::contacts,
            topic_of(service::SIM_CONTACT),
            clock,
            |m| m.stamp_ns,
        )?;
        drain_into(
            &self.stats,
            bag,
            viz,
            |_, _, _, _, _| Ok(()),
            topic_of(service::SIM_STATS),
            clock,
            |s| s.stamp_ns,
        )?;
        while let Ok(Some(s)) = self.surfaces.receive() {
            let h = *s.user_header();
            let v = Surface {
                seq: h.seq,
                stamp_ns: h.stamp_ns,
                sim_step: h.sim_step,
                triangles: s.payload().to_vec(),
            };
            let (log, publish) = (ros_now_ns(), clock.ros(h.stamp_ns));
            put(bag, topic_of(service::SIM_SURFACE), log, publish, &v)?;
            if let Some(viz) = viz.as_mut() {
                viz.surface(bag, log, publish, &v)?;
            }
        }
        if let Some(t) = tap {
            let mut failed = None;
            t.drain(&mut |topic, log, publish, data| {
                if failed.is_none() {
                    failed = bag.write(topic, log, publish, &data).err();
                }
            });
            if let Some(e) = failed {
                return Err(e.into());
            }
        }
        if monotonic_ns() - self.last_flush >= 1_000_000_000 {
            self.bag.flush()?;
            self.last_flush = monotonic_ns();
        }
        Ok(())
    }

    /// Close the bag; the messages written per topic.
    pub fn finish(self) -> Result<BTreeMap<String, u64>, RecordError> {
        Ok(self.bag.finish()?)
    }
}
