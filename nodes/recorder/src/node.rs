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
    #[error("recorder: {0}")]
    Writer(String),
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

/// A sample as it came off the bus, with its log time (received) and publish time (its own
/// stamp), on its way to the writer.
enum Item {
    Pose(u64, u64, ToolPose),
    Wrench(u64, u64, ToolWrench),
    Contact(u64, u64, Box<ContactModel>),
    Stats(u64, u64, SimStats),
    Surface(u64, u64, Surface),
    Tap(String, u64, u64, Vec<u8>),
}

/// The most surface bytes queued for the writer; a surface that would exceed it is skipped
/// (the bus itself keeps only the newest surfaces: they are the fem's output, re-made by a
/// lockstep replay of the poses, which are never skipped). 64 MiB is ~30 surfaces of the 3 mm
/// brain, seconds of them.
const SURFACE_BACKLOG: usize = 64 << 20;

/// The writer's side: encode, derive the viewers' messages and compress into the bag, on a
/// thread of its own so that receiving never waits on it. (Receiving and writing on one thread
/// lost poses: a 2 MB surface took 100–400 ms to encode and compress on a loaded 2-core machine,
/// surfaces kept coming, and the drain of the 1 kHz poses waited behind them for seconds, past
/// their 1 s buffer.)
struct Writer {
    bag: BagWriter,
    viz: Option<crate::viz::Viz>,
    surface_backlog: std::sync::Arc<std::sync::atomic::AtomicUsize>,
}

impl Writer {
    fn write(&mut self, item: Item) -> Result<(), RecordError> {
        use crate::viz::Viz;
        let (bag, viz) = (&mut self.bag, &mut self.viz);
        match item {
            Item::Pose(log, publish, v) => {
                put(bag, topic_of(service::TOOL_POSE), log, publish, &v)?;
                if let Some(viz) = viz {
                    Viz::pose(viz, bag, log, publish, &v)?;
                }
            }
            Item::Wrench(log, publish, v) => {
                put(bag, topic_of(service::TOOL_WRENCH), log, publish, &v)?;
                if let Some(viz) = viz {
                    Viz::wrench(viz, bag, log, publish, &v)?;
                }
            }
            Item::Contact(log, publish, v) => {
                put(bag, topic_of(service::SIM_CONTACT), log, publish, &*v)?;
                if let Some(viz) = viz {
                    Viz::contacts(viz, bag, log, publish, &v)?;
                }
            }
            Item::Stats(log, publish, v) => {
                put(bag, topic_of(service::SIM_STATS), log, publish, &v)?
            }
            Item::Surface(log, publish, v) => {
                let bytes = surface_bytes(&v);
                bag.write(
                    topic_of(service::SIM_SURFACE),
                    log,
                    publish,
                    &cdr::encode_surface(&v),
                )?;
                if let Some(viz) = viz {
                    viz.surface(bag, log, publish, &v)?;
                }
                self.surface_backlog
                    .fetch_sub(bytes, std::sync::atomic::Ordering::Relaxed);
            }
            Item::Tap(topic, log, publish, data) => bag.write(&topic, log, publish, &data)?,
        }
        Ok(())
    }

    /// Write what arrives until the receiving side hangs up; a chunk closes at least once a
    /// second even when nothing arrives.
    fn run(
        mut self,
        rx: std::sync::mpsc::Receiver<Item>,
    ) -> Result<BTreeMap<String, u64>, RecordError> {
        use std::sync::mpsc::RecvTimeoutError;
        let mut last_flush = monotonic_ns();
        loop {
            match rx.recv_timeout(std::time::Duration::from_millis(100)) {
                Ok(item) => self.write(item)?,
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
            if monotonic_ns() - last_flush >= 1_000_000_000 {
                self.bag.flush()?;
                last_flush = monotonic_ns();
            }
        }
        Ok(self.bag.finish()?)
    }
}

fn surface_bytes(s: &Surface) -> usize {
    std::mem::size_of_val(s.triangles.as_slice())
}

/// Take every sample `sub` holds, stamped as received.
fn drain<T: Copy + std::fmt::Debug + iceoryx2::prelude::ZeroCopySend>(
    sub: &Sub<T>,
    clock: &RosClock,
    stamp: impl Fn(&T) -> u64,
    mut out: impl FnMut(u64, u64, T) -> bool,
) {
    while let Ok(Some(s)) = sub.receive() {
        let v = *s.payload();
        if !out(ros_now_ns(), clock.ros(stamp(&v)), v) {
            return;
        }
    }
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

/// Record until `stop()`; what was written.
pub fn record(
    bus: &Bus,
    cfg: &RecorderConfig,
    mut tap: Option<&mut dyn Tap>,
    stop: &dyn Fn() -> bool,
) -> Result<RecordSummary, RecordError> {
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

/// What a recording wrote: messages per topic, and the surfaces skipped because the writer had
/// [`SURFACE_BACKLOG`] of them queued.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct RecordSummary {
    pub counts: BTreeMap<String, u64>,
    pub surfaces_skipped: u64,
}

/// The recorder node: its subscriptions to every incise service, drained on the caller's thread
/// (`new`, `step` every millisecond or so, `finish`), and the bag they go into, written on a
/// thread of its own.
pub struct Recorder {
    poses: Sub<ToolPose>,
    wrenches: Sub<ToolWrench>,
    contacts: Sub<ContactModel>,
    stats: Sub<SimStats>,
    surfaces: SurfaceSub,
    clock: RosClock,
    tx: Option<std::sync::mpsc::Sender<Item>>,
    writer: Option<std::thread::JoinHandle<Result<BTreeMap<String, u64>, RecordError>>>,
    surface_backlog: std::sync::Arc<std::sync::atomic::AtomicUsize>,
    surfaces_skipped: u64,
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
        let surface_backlog = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let writer = Writer {
            bag,
            viz,
            surface_backlog: surface_backlog.clone(),
        };
        let (tx, rx) = std::sync::mpsc::channel();
        let writer = std::thread::Builder::new()
            .name("record-writer".into())
            .spawn(move || writer.run(rx))
            .map_err(|e| {
                RecordError::Bag(BagError::Io {
                    path: path.to_path_buf(),
                    message: format!("starting the writer thread: {e}"),
                })
            })?;
        Ok(Self {
            poses,
            wrenches,
            contacts,
            stats,
            surfaces,
            clock: RosClock::new(),
            tx: Some(tx),
            writer: Some(writer),
            surface_backlog,
            surfaces_skipped: 0,
        })
    }

    /// Hand everything that has arrived (and the tap's messages) to the writer; the writer's
    /// error if it has stopped on one.
    pub fn step(&mut self, tap: Option<&mut (dyn Tap + '_)>) -> Result<(), RecordError> {
        let Some(tx) = self.tx.as_ref() else {
            return Err(self.writer_error());
        };
        let clock = &self.clock;
        let mut sent = true;
        drain(
            &self.poses,
            clock,
            |p| p.stamp_ns,
            |l, p, v| {
                sent = tx.send(Item::Pose(l, p, v)).is_ok();
                sent
            },
        );
        drain(
            &self.wrenches,
            clock,
            |w| w.stamp_ns,
            |l, p, v| {
                sent &= tx.send(Item::Wrench(l, p, v)).is_ok();
                sent
            },
        );
        drain(
            &self.contacts,
            clock,
            |m| m.stamp_ns,
            |l, p, v| {
                sent &= tx.send(Item::Contact(l, p, Box::new(v))).is_ok();
                sent
            },
        );
        drain(
            &self.stats,
            clock,
            |s| s.stamp_ns,
            |l, p, v| {
                sent &= tx.send(Item::Stats(l, p, v)).is_ok();
                sent
            },
        );
        // the bus keeps two surfaces: take those there now (not what arrives meanwhile)
        for _ in 0..2 {
            let Ok(Some(s)) = self.surfaces.receive() else {
                break;
            };
            let h = *s.user_header();
            let (log, publish) = (ros_now_ns(), clock.ros(h.stamp_ns));
            let bytes = std::mem::size_of_val(s.payload());
            use std::sync::atomic::Ordering::Relaxed;
            if self.surface_backlog.load(Relaxed) + bytes > SURFACE_BACKLOG {
                self.surfaces_skipped += 1;
                if self.surfaces_skipped == 1 {
                    tracing::warn!(
                        "recorder: the bag's writer has {} MiB of surfaces queued: skipping surfaces until it catches up (poses, forces and contact models are all kept)",
                        SURFACE_BACKLOG >> 20
                    );
                }
                continue;
            }
            self.surface_backlog.fetch_add(bytes, Relaxed);
            let v = Surface {
                seq: h.seq,
                stamp_ns: h.stamp_ns,
                sim_step: h.sim_step,
                triangles: s.payload().to_vec(),
            };
            sent &= tx.send(Item::Surface(log, publish, v)).is_ok();
        }
        if let Some(t) = tap {
            t.drain(&mut |topic, log, publish, data| {
                sent &= tx
                    .send(Item::Tap(topic.to_string(), log, publish, data))
                    .is_ok();
            });
        }
        if sent {
            Ok(())
        } else {
            Err(self.writer_error())
        }
    }

    /// Hang up on the writer and wait for it: what it wrote, or the error it stopped on.
    fn join_writer(&mut self) -> Result<BTreeMap<String, u64>, RecordError> {
        self.tx = None;
        match self.writer.take().map(|w| w.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(RecordError::Writer(
                "the bag's writer thread panicked".into(),
            )),
            None => Err(RecordError::Writer("the bag's writer has stopped".into())),
        }
    }

    /// The error the writer stopped on (it hung up).
    fn writer_error(&mut self) -> RecordError {
        self.join_writer()
            .err()
            .unwrap_or_else(|| RecordError::Writer("the bag's writer has stopped".into()))
    }

    /// Let the writer write what it has, close the bag; what was written.
    pub fn finish(mut self) -> Result<RecordSummary, RecordError> {
        let counts = self.join_writer()?;
        if self.surfaces_skipped > 0 {
            tracing::warn!(
                "recorder: {} surfaces skipped while the writer caught up",
                self.surfaces_skipped
            );
        }
        Ok(RecordSummary {
            counts,
            surfaces_skipped: self.surfaces_skipped,
        })
    }
}
