//! The fem node: every device's poses in (each drives the scene tool of its `tool_id`), one step
//! of the [`Tissue`], and out over shared memory the contact model of each tool (what the 1 kHz
//! haptic loop extrapolates, paper §3.4), the deformed surface for viewers at their own rate, and
//! the step's stats. `incise fem` is this node paced to real time; `FemNode::step` is one period.

use crate::checkpoint::Checkpoint;
use crate::error::SimError;
use crate::tissue::{CutStepStats, Entry, Tissue};
use crate::tool::Pose;
use incise_msgs::bus::{
    drain, publish, publish_surface, Bus, BusError, Pub, SendError, SendFailures, Sub, SurfacePub,
};
use incise_msgs::shm::{
    monotonic_ns, topic, ContactModel, SimStats, SurfaceHeader, SurfaceTriangle, ToolPose,
};
use nalgebra::Vector3;

/// What the fem node does beyond its scene.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FemNodeConfig {
    /// Publish the deformed surface (`incise/sim/surface`) at this rate, Hz (0: never).
    pub surface_hz: f64,
    /// Keep a checkpoint of the tissue here (see [`crate::checkpoint`]).
    #[serde(default)]
    pub checkpoint: Option<CheckpointConfig>,
}

impl Default for FemNodeConfig {
    fn default() -> Self {
        Self {
            surface_hz: 30.0,
            checkpoint: None,
        }
    }
}

/// Where and how often the fem node writes its checkpoint: within 50 ms of a step that cuts (a
/// restarted fem must find the cut in place) and otherwise every `every_s`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointConfig {
    pub path: std::path::PathBuf,
    /// The configuration the tissue was built from (what a resume must match).
    pub setup: String,
    pub every_s: f64,
}

/// Writes checkpoints on a thread of its own (a step never waits on the disk): it takes the
/// newest one when free.
struct CheckpointWriter {
    path: std::path::PathBuf,
    setup: String,
    every_ns: u64,
    last: u64,
    /// A cut since the last checkpoint offered.
    pending: bool,
    slot: std::sync::Arc<(
        std::sync::Mutex<Option<Option<Checkpoint>>>,
        std::sync::Condvar,
    )>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl CheckpointWriter {
    fn start(cfg: &CheckpointConfig) -> Self {
        type Slot = (
            std::sync::Mutex<Option<Option<Checkpoint>>>,
            std::sync::Condvar,
        );
        let slot: std::sync::Arc<Slot> = Default::default();
        let (s, path) = (slot.clone(), cfg.path.clone());
        let thread = std::thread::Builder::new()
            .name("fem-checkpoint".into())
            .spawn(move || {
                let mut failed = false;
                let mut synced: Option<std::time::Instant> = None;
                loop {
                    let next = {
                        let mut g = s.0.lock().unwrap();
                        loop {
                            if let Some(n) = g.take() {
                                break n;
                            }
                            g = s.1.wait(g).unwrap();
                        }
                    };
                    // None: the node is done
                    let Some(c) = next else { break };
                    // synced at most once a second (see `checkpoint::write_as`)
                    let durable = synced.is_none_or(|t| t.elapsed().as_secs_f64() >= 1.0);
                    match crate::checkpoint::write_as(&path, &c, durable) {
                        Ok(()) => {
                            failed = false;
                            if durable {
                                synced = Some(std::time::Instant::now());
                            }
                        }
                        Err(e) if !failed => {
                            failed = true;
                            tracing::warn!("{e} (the session goes on without a checkpoint until a write succeeds)");
                        }
                        Err(_) => {}
                    }
                }
            })
            .ok();
        Self {
            path: cfg.path.clone(),
            setup: cfg.setup.clone(),
            every_ns: (cfg.every_s.max(0.0) * 1e9) as u64,
            last: 0,
            pending: false,
            slot,
            thread,
        }
    }

    fn offer(&mut self, tissue: &Tissue, cut: bool, now: u64) {
        // after a cut at most every MIN_GAP_NS (a cutting fem steps at up to 100 Hz; the
        // newest state is what counts), else every `every_ns`
        const MIN_GAP_NS: u64 = 50_000_000;
        self.pending |= cut;
        let since = now.saturating_sub(self.last);
        if !(self.pending && since >= MIN_GAP_NS) && since < self.every_ns {
            return;
        }
        self.pending = false;
        self.last = now;
        let c = tissue.checkpoint(&self.setup);
        *self.slot.0.lock().unwrap() = Some(Some(c));
        self.slot.1.notify_one();
    }
}

impl Drop for CheckpointWriter {
    fn drop(&mut self) {
        // the newest offered one is written, then the thread ends
        {
            let mut g = self.slot.0.lock().unwrap();
            if g.is_none() {
                *g = Some(None);
            }
        }
        self.slot.1.notify_one();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        if self
            .slot
            .0
            .lock()
            .unwrap()
            .as_ref()
            .is_some_and(|c| c.is_some())
        {
            tracing::warn!(
                "{}: the last checkpoint was not written",
                self.path.display()
            );
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum FemNodeError {
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error(transparent)]
    Step(#[from] SimError),
    #[error("surface_hz = {0}: expected a rate ≥ 0 Hz")]
    SurfaceRate(f64),
}

/// The fem's pose of a (valid) bus pose.
pub fn pose_of(p: &ToolPose) -> Pose {
    Pose {
        position: Vector3::from(p.position),
        rotation: incise_msgs::quat::from_xyzw(p.orientation),
    }
}

/// The fem node, its ports open.
pub struct FemNode {
    pub tissue: Tissue,
    /// The tissue label of each fine voxel (the surface's colours).
    labels: Vec<u32>,
    poses: Sub<ToolPose>,
    contact: Pub<ContactModel>,
    stats: Pub<SimStats>,
    surface: SurfacePub,
    surface_every_ns: u64,
    last_surface: u64,
    tris: Vec<[u32; 3]>,
    /// The id each tool's models go out with: a one-tool scene's tool follows any device (and
    /// answers with its id); with several, each device drives the tool of its id.
    ids: Vec<u32>,
    /// The seq of the newest pose that drove each tool (what its models record as `pose_seq`).
    pose_seqs: Vec<u64>,
    unknown_ids: u64,
    pub seq: u64,
    /// Samples that did not go out, on any of its topics (the first is logged with its topic).
    pub send_failures: SendFailures,
    /// Steps that ended in an error after the fem phase (the node went on).
    pub step_errors: u64,
    checkpoint: Option<CheckpointWriter>,
}

impl FemNode {
    /// The node holds out a tool that is already in the body when it starts (see
    /// [`crate::tissue::Entry`]; `tissue` comes from the caller, who has usually called
    /// `guard_entry` so that lockstep replay re-runs the same).
    pub fn new(
        mut tissue: Tissue,
        labels: Vec<u32>,
        bus: &Bus,
        cfg: &FemNodeConfig,
    ) -> Result<Self, FemNodeError> {
        tissue.guard_entry();
        if !(cfg.surface_hz.is_finite() && cfg.surface_hz >= 0.0) {
            return Err(FemNodeError::SurfaceRate(cfg.surface_hz));
        }
        // every device's poses at 1 kHz between two steps: room for a second of them
        let poses = bus.recording_subscriber(topic::TOOL_POSE)?;
        let contact = bus.publisher(topic::SIM_CONTACT)?;
        let stats = bus.publisher(topic::SIM_STATS)?;
        let surface = bus.surface_publisher(tissue.surface.triangle_count())?;
        let ids: Vec<u32> = tissue.tools.iter().map(|t| t.tool.id).collect();
        let pose_seqs = vec![0; ids.len()];
        Ok(Self {
            tissue,
            labels,
            poses,
            contact,
            stats,
            surface,
            surface_every_ns: if cfg.surface_hz > 0.0 {
                (1e9 / cfg.surface_hz) as u64
            } else {
                u64::MAX
            },
            last_surface: 0,
            tris: Vec::new(),
            ids,
            pose_seqs,
            unknown_ids: 0,
            seq: 0,
            send_failures: SendFailures::default(),
            step_errors: 0,
            checkpoint: cfg.checkpoint.as_ref().map(CheckpointWriter::start),
        })
    }

    /// The step's period, ns (the scene's dt).
    pub fn dt_ns(&self) -> u64 {
        (self.tissue.sim.params.dt * 1e9) as u64
    }

    /// One period: take the poses, step, publish the models, the surface (when due) and the
    /// stats.
    pub fn step(&mut self) -> Result<(), FemNodeError> {
        let t = monotonic_ns();
        let (ids, tissue, unknown) = (&mut self.ids, &mut self.tissue, &mut self.unknown_ids);
        let pose_seqs = &mut self.pose_seqs;
        drain(&self.poses, |p| {
            if !p.is_valid(1e3) {
                return;
            }
            let slot = if ids.len() == 1 {
                ids[0] = p.tool_id;
                Some(0)
            } else {
                ids.iter().position(|&id| id == p.tool_id)
            };
            match slot {
                Some(i) => {
                    // the last pose drained wins (drive keeps no history): its seq is the
                    // step's whole input from this device
                    tissue.tools[i].drive(pose_of(&p), p.gripper, p.buttons);
                    pose_seqs[i] = p.seq;
                }
                None => {
                    if *unknown == 0 {
                        tracing::warn!("incise/tool/pose: tool_id {} is none of the scene's tools {ids:?}: ignored (counting, logged once)", p.tool_id);
                    }
                    *unknown += 1;
                }
            }
        });
        let before: Vec<Entry> = self.tissue.tools.iter().map(|t| t.entry).collect();
        // the fem phase is a transaction (a failed one is rolled back and remedied, see
        // `crate::recover`); an error after it (the contact model, the collision between parts)
        // costs this step's models and cut, never the session
        let st = match self.tissue.step_tools() {
            Ok(st) => st,
            Err(e) => {
                self.step_errors += 1;
                if self.step_errors <= 10 || self.step_errors.is_multiple_of(1000) {
                    tracing::warn!(
                        "fem step {}: {e} (the node goes on; {} such steps so far)",
                        self.tissue.sim.steps,
                        self.step_errors
                    );
                }
                CutStepStats::default()
            }
        };
        if let Some(r) = &self.tissue.recovered {
            let n = self.tissue.recoveries.total();
            if n <= 20 || n.is_multiple_of(100) {
                tracing::warn!(
                    "fem step {}: {}: {} (so far: {})",
                    r.step,
                    r.reason,
                    r.action,
                    self.tissue.recoveries
                );
            }
        }
        for (i, (t, was)) in self.tissue.tools.iter().zip(before).enumerate() {
            match (was, t.entry) {
                (Entry::Unchecked, Entry::HeldOut) => tracing::warn!(
                    "tool {} ({}) is inside the tissue as the fem starts: no contact, cutting or grasp until it leaves the body",
                    self.ids[i],
                    t.tool.name
                ),
                (Entry::HeldOut, Entry::Free) => tracing::info!(
                    "tool {} ({}) has left the body: it touches and cuts again",
                    self.ids[i],
                    t.tool.name
                ),
                _ => {}
            }
        }
        self.seq += 1;
        let (seq, now) = (self.seq, monotonic_ns());
        let steps = self.tissue.sim.steps;
        for ((tool, &id), &pose_seq) in self.tissue.tools.iter().zip(&self.ids).zip(&self.pose_seqs)
        {
            let mut m = tool.model.to_msg(seq, now, id, steps);
            m.pose_seq = pose_seq;
            let sent = publish(&self.contact, m);
            note(&mut self.send_failures, sent, topic::SIM_CONTACT.name);
        }
        if self.tissue.tools.is_empty() {
            let sent = publish(
                &self.contact,
                self.tissue.model().to_msg(seq, now, 0, steps),
            );
            note(&mut self.send_failures, sent, topic::SIM_CONTACT.name);
        }
        // the deformed surface for viewers, at their rate, not the step's
        if now.saturating_sub(self.last_surface) >= self.surface_every_ns {
            self.last_surface = now;
            self.publish_surface(seq, now);
        }
        let sent = publish(
            &self.stats,
            SimStats {
                seq,
                stamp_ns: now,
                step: steps,
                step_ns: now - t,
                fem_ns: (st.fem * 1e9) as u64,
                elements: self.tissue.sim.grid.elements.len() as u32,
                dofs: self.tissue.sim.dofs() as u32,
                removed_voxels: self.tissue.removed_voxels as u64,
                triangles: self.tissue.surface.triangle_count() as u32,
                contacts: st.contacts as u32,
                severed_faces: self.tissue.severed_faces as u64,
            },
        );
        note(&mut self.send_failures, sent, topic::SIM_STATS.name);
        if let Some(w) = &mut self.checkpoint {
            let cut = st.removed_voxels + st.severed_faces > 0 || self.tissue.recovered.is_some();
            w.offer(&self.tissue, cut, now);
        }
        Ok(())
    }

    fn publish_surface(&mut self, seq: u64, now: u64) {
        let s = &self.tissue.surface;
        self.tris.clear();
        self.tris.extend(s.triangles().copied());
        let (tris, labels) = (&self.tris, &self.labels);
        let header = SurfaceHeader {
            seq,
            stamp_ns: now,
            sim_step: self.tissue.sim.steps,
            triangles: tris.len() as u32,
            _pad: 0,
        };
        let sent = publish_surface(&self.surface, header, tris.len(), |i| {
            let t = tris[i];
            let p = |k: usize| {
                let v = s.positions[t[k] as usize];
                [v.x as f32, v.y as f32, v.z as f32]
            };
            SurfaceTriangle {
                vertices: [p(0), p(1), p(2)],
                label: labels[s.vertices[t[0] as usize].voxel as usize],
            }
        });
        note(
            &mut self.send_failures,
            sent,
            incise_msgs::shm::service::SIM_SURFACE,
        );
    }
}

/// Count a sample that did not go out; log the first, naming its topic (the step goes on: a
/// viewer or the haptic loop falling behind must not stop the simulation).
fn note(f: &mut SendFailures, sent: Result<(), SendError>, topic: &str) {
    if f.note(sent) {
        tracing::warn!(
            "{topic}: a sample did not go out: {} (counting, logged once)",
            f.last.map_or(String::new(), |e| e.to_string())
        );
    }
}
