//! The view node: the bus's services in, a Foxglove WebSocket server (the Foxglove SDK) and the
//! page's HTTP server out. Each poll takes what arrived and sends what is due at its rate; it
//! never waits on a client (the SDK queues per client and drops for a slow one), so a viewer can
//! only cost this process time, never the fem's or the haptic loop's.

use crate::page::Page;
use crate::scene::{self, topics, FemSample, ForceSample};
use crate::{ViewConfig, ViewError};
use foxglove::messages::{FrameTransforms, Log, SceneUpdate};
use foxglove::websocket::{ChannelView, Client, ServerListener};
use foxglove::{Channel, ChannelBuilder, Context, RawChannel, Schema, WebSocketServer};
use incise_msgs::bus::{drain, Bus, Sub, SurfaceSub};
use incise_msgs::ros::RosClock;
use incise_msgs::shm::{monotonic_ns, topic, ContactModel, SimStats, ToolPose, ToolWrench};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

/// What the view sent (the node's summary).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ViewStats {
    pub surfaces: u64,
    pub transforms: u64,
    pub forces: u64,
    pub fem_samples: u64,
    pub contact_updates: u64,
    pub log_lines: u64,
    /// Subscriptions clients made (all channels, all clients).
    pub subscriptions: u64,
    pub page_requests: u64,
}

/// Marks the tools' shapes as due when a client subscribes to them (a late viewer sees them at
/// once, not at the next periodic repeat).
struct Listener {
    tools_due: Arc<AtomicBool>,
    subscriptions: Arc<AtomicU64>,
}

impl ServerListener for Listener {
    fn on_subscribe(&self, _client: Client, channel: ChannelView) {
        self.subscriptions.fetch_add(1, Ordering::Relaxed);
        if channel.topic() == topics::TOOLS {
            self.tools_due.store(true, Ordering::Relaxed);
        }
    }
}

fn json_channel(
    ctx: &Arc<Context>,
    topic: &str,
    name: &str,
    schema: String,
) -> Result<Arc<RawChannel>, ViewError> {
    ChannelBuilder::new(topic)
        .context(ctx)
        .message_encoding("json")
        .schema(Schema::new(name, "jsonschema", schema.into_bytes()))
        .build_raw()
        .map_err(|e| ViewError::Server(format!("channel {topic}: {e}")))
}

/// Rate limit: due when `1/hz` has passed since the last time it fired.
struct Every {
    period_ns: u64,
    last: u64,
}

impl Every {
    fn hz(hz: f64) -> Self {
        Self {
            period_ns: if hz > 0.0 {
                (1e9 / hz) as u64
            } else {
                u64::MAX
            },
            last: 0,
        }
    }
    fn due(&mut self, now: u64) -> bool {
        if self.period_ns != u64::MAX && now.saturating_sub(self.last) >= self.period_ns {
            self.last = now;
            true
        } else {
            false
        }
    }
}

/// A surface as the fem published it: seq, sim step, stamp (monotonic), triangles.
type PendingSurface = (u64, u64, u64, Vec<incise_msgs::shm::SurfaceTriangle>);

/// The surface's re-indexing and encoding (tens of ms for 40k triangles) on a thread of its own,
/// so that the transforms and the force keep their rates; it takes the newest surface when it
/// is free, so a slow conversion skips surfaces instead of queueing them.
struct SurfaceWorker {
    busy: Arc<AtomicBool>,
    tx: Option<std::sync::mpsc::SyncSender<PendingSurface>>,
    thread: Option<std::thread::JoinHandle<()>>,
    sent: Arc<AtomicU64>,
}

impl SurfaceWorker {
    fn start(
        channel: Channel<SceneUpdate>,
        clock: RosClock,
        frame_id: String,
    ) -> Result<Self, ViewError> {
        let (tx, rx) = std::sync::mpsc::sync_channel::<PendingSurface>(1);
        let busy = Arc::new(AtomicBool::new(false));
        let sent = Arc::new(AtomicU64::new(0));
        let (b, n) = (busy.clone(), sent.clone());
        let thread = std::thread::Builder::new()
            .name("view-surface".into())
            .spawn(move || {
                for (seq, step, stamp, tris) in rx {
                    let ros = clock.ros(stamp);
                    let u = scene::surface_update(&tris, seq, step, ros, &frame_id);
                    channel.log_with_time(&u, ros);
                    n.fetch_add(1, Ordering::Relaxed);
                    b.store(false, Ordering::Release);
                }
            })
            .map_err(|e| ViewError::Server(format!("surface thread: {e}")))?;
        Ok(Self {
            busy,
            tx: Some(tx),
            thread: Some(thread),
            sent,
        })
    }

    /// Hand `s` over if the worker is free; else give it back.
    fn offer(&self, s: PendingSurface) -> Option<PendingSurface> {
        if self.busy.swap(true, Ordering::AcqRel) {
            return Some(s);
        }
        let Some(tx) = self.tx.as_ref() else {
            return Some(s);
        };
        match tx.try_send(s) {
            Ok(()) => None,
            Err(e) => {
                self.busy.store(false, Ordering::Release);
                Some(match e {
                    std::sync::mpsc::TrySendError::Full(s) => s,
                    std::sync::mpsc::TrySendError::Disconnected(s) => s,
                })
            }
        }
    }

    fn stop(&mut self) {
        self.tx.take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The live view: its subscriptions, its server, its channels.
pub struct View {
    cfg: ViewConfig,
    clock: RosClock,
    poses: Sub<ToolPose>,
    wrenches: Sub<ToolWrench>,
    contacts: Sub<ContactModel>,
    sim_stats: Sub<SimStats>,
    surfaces: SurfaceSub,
    /// The channels' context: channels hold it weakly, so it lives as long as the view.
    _ctx: Arc<Context>,
    server: Option<foxglove::WebSocketServerHandle>,
    page: Option<Page>,
    tools_ch: Channel<SceneUpdate>,
    contacts_ch: Channel<SceneUpdate>,
    tf_ch: Channel<FrameTransforms>,
    log_ch: Channel<Log>,
    force_ch: Arc<RawChannel>,
    fem_ch: Arc<RawChannel>,
    tools_due: Arc<AtomicBool>,
    subscriptions: Arc<AtomicU64>,
    newest_pose: BTreeMap<u32, ToolPose>,
    newest_wrench: BTreeMap<u32, ToolWrench>,
    newest_contacts: BTreeMap<u32, ContactModel>,
    pending_surface: Option<PendingSurface>,
    surface_worker: SurfaceWorker,
    last_stats: Option<SimStats>,
    /// The stats the last event lines were computed from, and when.
    logged: Option<(SimStats, u64)>,
    rate_window: Option<(u64, u64)>,
    steps_per_s: f64,
    every_surface: Every,
    every_tf: Every,
    every_force: Every,
    every_contacts: Every,
    every_tools: Every,
    pub stats: ViewStats,
}

impl View {
    /// Subscribe to the bus, bind the WebSocket server and the page.
    pub fn new(bus: &Bus, cfg: ViewConfig) -> Result<Self, ViewError> {
        let ctx = Context::new();
        let tools_due = Arc::new(AtomicBool::new(true));
        let subscriptions = Arc::new(AtomicU64::new(0));
        let server = WebSocketServer::new()
            .name("incise")
            .context(&ctx)
            .bind(cfg.addr.ip().to_string(), cfg.addr.port())
            .listener(Arc::new(Listener {
                tools_due: tools_due.clone(),
                subscriptions: subscriptions.clone(),
            }))
            .start_blocking()
            .map_err(|e| ViewError::Bind {
                addr: cfg.addr.to_string(),
                message: e.to_string(),
            })?;
        let ws_port = server.port();
        let page = match cfg.page {
            Some(addr) => Some(Page::start(addr, ws_port)?),
            None => None,
        };
        let force_schema = scene::json_schema(&[
            ("tool_id", "integer"),
            ("seq", "integer"),
            ("pose_seq", "integer"),
            ("stamp_ns", "integer"),
            ("force", "vec3"),
            ("torque", "vec3"),
            ("norm", "number"),
            ("flags", "integer"),
        ]);
        let fem_schema = scene::json_schema(&[
            ("step", "integer"),
            ("stamp_ns", "integer"),
            ("step_ms", "number"),
            ("fem_ms", "number"),
            ("steps_per_s", "number"),
            ("elements", "integer"),
            ("dofs", "integer"),
            ("triangles", "integer"),
            ("contacts", "integer"),
            ("removed_voxels", "integer"),
            ("severed_faces", "integer"),
        ]);
        let clock = RosClock::new();
        Ok(Self {
            clock,
            poses: bus.subscriber(topic::TOOL_POSE)?,
            wrenches: bus.subscriber(topic::TOOL_WRENCH)?,
            contacts: bus.subscriber(topic::SIM_CONTACT)?,
            sim_stats: bus.recording_subscriber(topic::SIM_STATS)?,
            surfaces: bus.surface_subscriber()?,
            server: Some(server),
            page,
            tools_ch: ChannelBuilder::new(topics::TOOLS).context(&ctx).build(),
            contacts_ch: ChannelBuilder::new(topics::CONTACTS).context(&ctx).build(),
            tf_ch: ChannelBuilder::new(topics::TF).context(&ctx).build(),
            log_ch: ChannelBuilder::new(topics::LOG).context(&ctx).build(),
            force_ch: json_channel(&ctx, topics::FORCE, "incise.ForceSample", force_schema)?,
            fem_ch: json_channel(&ctx, topics::FEM, "incise.FemSample", fem_schema)?,
            _ctx: ctx.clone(),
            tools_due,
            subscriptions,
            newest_pose: BTreeMap::new(),
            newest_wrench: BTreeMap::new(),
            newest_contacts: BTreeMap::new(),
            pending_surface: None,
            surface_worker: SurfaceWorker::start(
                ChannelBuilder::new(topics::SURFACE).context(&ctx).build(),
                clock,
                cfg.frame_id.clone(),
            )?,
            last_stats: None,
            logged: None,
            rate_window: None,
            steps_per_s: 0.0,
            every_surface: Every::hz(cfg.surface_hz),
            every_tf: Every::hz(cfg.tf_hz),
            every_force: Every::hz(cfg.force_hz),
            every_contacts: Every::hz(20.0),
            every_tools: Every::hz(1.0),
            cfg,
            stats: ViewStats::default(),
        })
    }

    /// The WebSocket server's port (the one bound, when the configuration asked for 0).
    pub fn port(&self) -> u16 {
        self.server.as_ref().map(|s| s.port()).unwrap_or(0)
    }

    /// The page's address, where it is served.
    pub fn page_addr(&self) -> Option<std::net::SocketAddr> {
        self.page.as_ref().map(|p| p.addr)
    }

    /// A log line to every viewer (and to this node's own log).
    pub fn log(&mut self, level: i32, message: &str) {
        tracing::info!("{message}");
        self.log_ch.log(&Log {
            timestamp: Some(scene::timestamp(incise_msgs::ros::now_ns().max(0) as u64)),
            level,
            message: message.into(),
            name: "incise".into(),
            file: String::new(),
            line: 0,
        });
        self.stats.log_lines += 1;
    }

    /// Take what arrived on the bus; send what is due.
    pub fn poll(&mut self) {
        let now = monotonic_ns();
        drain(&self.poses, |p| {
            self.newest_pose.insert(p.tool_id, p);
        });
        drain(&self.wrenches, |w| {
            self.newest_wrench.insert(w.tool_id, w);
        });
        drain(&self.contacts, |m| {
            self.newest_contacts.insert(m.tool_id, m);
        });
        while let Ok(Some(s)) = self.surfaces.receive() {
            let h = *s.user_header();
            self.pending_surface = Some((h.seq, h.sim_step, h.stamp_ns, s.payload().to_vec()));
        }
        let mut stats = Vec::new();
        drain(&self.sim_stats, |s| stats.push(s));
        for s in stats {
            self.fem_sample(&s, now);
        }
        let frame = self.cfg.frame_id.clone();
        if self.pending_surface.is_some() && self.every_surface.due(now) {
            let s = self.pending_surface.take().expect("checked");
            self.pending_surface = self.surface_worker.offer(s);
        }
        self.stats.surfaces = self.surface_worker.sent.load(Ordering::Relaxed);
        if self.every_tf.due(now) && !self.newest_pose.is_empty() {
            let poses: Vec<ToolPose> = self.newest_pose.values().copied().collect();
            let clock = self.clock;
            let tf = scene::transforms(&poses, |t| clock.ros(t), &frame);
            self.tf_ch.log(&tf);
            self.stats.transforms += 1;
        }
        if self.every_force.due(now) {
            for w in std::mem::take(&mut self.newest_wrench).into_values() {
                let sample = ForceSample::of(&w, self.clock.ros(w.stamp_ns));
                if let Ok(json) = serde_json::to_vec(&sample) {
                    self.force_ch.log(&json);
                    self.stats.forces += 1;
                }
            }
        }
        if self.every_contacts.due(now) {
            for m in std::mem::take(&mut self.newest_contacts).into_values() {
                let u = scene::contacts_update(&m, self.clock.ros(m.stamp_ns), &frame);
                self.contacts_ch.log(&u);
                self.stats.contact_updates += 1;
            }
        }
        let tools_now = self.tools_due.swap(false, Ordering::Relaxed);
        if (self.every_tools.due(now) || tools_now) && !self.cfg.tools.is_empty() {
            let ros = self.clock.ros(now);
            self.tools_ch
                .log(&scene::tools_update(&self.cfg.tools, ros));
        }
        self.stats.subscriptions = self.subscriptions.load(Ordering::Relaxed);
        self.stats.page_requests = self.page.as_ref().map(|p| p.requests()).unwrap_or(0);
    }

    fn fem_sample(&mut self, s: &SimStats, now: u64) {
        // a restart at once; cuts and removals summed over a second (a cut severs a few faces
        // every step)
        let restarted = self.last_stats.is_some_and(|p| s.step < p.step);
        match self.logged {
            Some((base, t)) if restarted || now.saturating_sub(t) >= 1_000_000_000 => {
                let base = if restarted {
                    self.last_stats.unwrap_or(base)
                } else {
                    base
                };
                for (level, line) in scene::events(&base, s) {
                    self.log(level, &line);
                }
                self.logged = Some((*s, now));
            }
            Some(_) => {}
            None => self.logged = Some((*s, now)),
        }
        // steps per second over a window of about a second
        match self.rate_window {
            Some((t0, step0)) if s.step >= step0 => {
                let dt = now.saturating_sub(t0);
                if dt >= 1_000_000_000 {
                    self.steps_per_s = (s.step - step0) as f64 / (dt as f64 * 1e-9);
                    self.rate_window = Some((now, s.step));
                }
            }
            _ => self.rate_window = Some((now, s.step)),
        }
        let sample = FemSample::of(s, self.clock.ros(s.stamp_ns), self.steps_per_s);
        if let Ok(json) = serde_json::to_vec(&sample) {
            self.fem_ch.log(&json);
            self.stats.fem_samples += 1;
        }
        self.last_stats = Some(*s);
    }

    /// Stop the servers (clients see the connection close).
    pub fn shutdown(&mut self) {
        self.surface_worker.stop();
        if let Some(s) = self.server.take() {
            s.stop().wait_blocking();
        }
        if let Some(p) = self.page.take() {
            p.stop();
        }
    }
}

impl Drop for View {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// Run the view until `stop()`, polling every `poll` (the force plot's finest rate is the
/// loop's: a few ms is enough).
pub fn run(bus: &Bus, cfg: ViewConfig, stop: &dyn Fn() -> bool) -> Result<ViewStats, ViewError> {
    let mut v = View::new(bus, cfg)?;
    let ws = format!("ws://{}:{}", v.cfg.addr.ip(), v.port());
    match v.page_addr() {
        Some(p) => eprintln!("view: Foxglove WebSocket {ws}, page http://{p}/"),
        None => eprintln!("view: Foxglove WebSocket {ws}"),
    }
    v.log(2, &format!("incise view started ({ws})"));
    while !stop() {
        v.poll();
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    v.poll();
    let stats = v.stats.clone();
    v.shutdown();
    Ok(stats)
}
