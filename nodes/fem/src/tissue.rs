//! A deformable body with its surface and its tools: penalty contact and grasping, the
//! collision between cut parts, the contact model for the haptic loop ([`crate::contact`]) and
//! cutting ([`crate::cut`]). One [`Tissue::step`] runs the paper's phases (§3): collision,
//! PDE/FEM/integration, propagation, branched-grid update, remeshing.

use crate::collide::{self, Intersections, LdiBackend, LdiParams, PartContact};
use crate::contact::{contact_row, perpendiculars, ContactModel};
use crate::error::SimError;
use crate::grid::NONE;
use crate::hex;
use crate::recover::{Action, Fault, FaultKind, Recovered, Recoveries};
use crate::sim::{ContactSpring, Motion, Simulation, StepLimits, StepStats, Structure};
use crate::surface::Surface;
use crate::tool::{Pose, Tool};
use nalgebra::{Vector3, Vector6};
use rustc_hash::FxHashMap;
use std::time::Instant;

/// Time of each phase of a cutting step, seconds; the paper's split (§4.1) is PDE/FEM/integration
/// 60 %, collision 15 %, propagation 2 %, grid update 10 %, remeshing 2 %.
#[derive(Clone, Copy, Debug, Default)]
pub struct CutStepStats {
    /// Deforming the embedded surface.
    pub embed: f64,
    /// Contact detection and penalty forces.
    pub collision: f64,
    /// FEM step (see `fem_stats` for its own split).
    pub fem: f64,
    /// Finding the voxels inside the cutting shape.
    pub propagation: f64,
    /// Branched-grid update and state transfer (and the snapshot that keeps the cut undoable).
    pub grid_update: f64,
    /// Local surface re-extraction.
    pub remesh: f64,
    /// Contact model (6×6 with tissue compliance).
    pub contact_model: f64,
    pub fem_stats: StepStats,
    pub removed_voxels: usize,
    /// Faces severed this step (`separate` mode).
    pub severed_faces: usize,
    pub contacts: usize,
    /// Collision between parts and folds (layered depth images), seconds.
    pub part_collision: f64,
    /// Pairs of parts (or folds) in contact.
    pub part_contacts: usize,
    /// The cut changed the grid's topology (new pattern, new symbolic analysis).
    pub topology_changed: bool,
    /// The contact model's compliance was computed this step (else the last one stands).
    pub model_refreshed: bool,
}

impl CutStepStats {
    pub fn total(&self) -> f64 {
        self.embed
            + self.collision
            + self.fem
            + self.propagation
            + self.grid_update
            + self.remesh
            + self.contact_model
            + self.part_collision
    }
}

/// Collision between the parts of the body and of a part with itself ([`crate::collide`]): the
/// backend (CPU, or wgpu from `incise-gpu`), its settings, and what the last step found.
pub struct PartCollision {
    pub params: LdiParams,
    backend: Box<dyn LdiBackend>,
    /// The surface's triangles and their parts, as of `generation`.
    triangles: Vec<[u32; 3]>,
    part: Vec<u32>,
    generation: Option<u64>,
    /// The last step's contacts, and the backend's counts.
    pub contacts: Vec<PartContact>,
    pub found: Intersections,
}

impl PartCollision {
    pub fn new(params: LdiParams, backend: Box<dyn LdiBackend>) -> Self {
        Self {
            params,
            backend,
            triangles: Vec::new(),
            part: Vec::new(),
            generation: None,
            contacts: Vec::new(),
            found: Intersections::default(),
        }
    }

    /// What computes: "cpu" or the GPU adapter's name.
    pub fn backend(&self) -> String {
        self.backend.name()
    }

    pub fn set_backend(&mut self, backend: Box<dyn LdiBackend>) {
        self.backend = backend;
    }

    /// Find the contacts of the deformed surface (`contacts`, `found`).
    pub fn detect(&mut self, surface: &Surface) -> Result<(), SimError> {
        if self.generation != Some(surface.generation) {
            self.triangles = surface.triangles().copied().collect();
            self.part = collide::parts(&self.triangles, surface.vertices.len());
            self.generation = Some(surface.generation);
        }
        let mesh = collide::Mesh {
            positions: &surface.positions,
            triangles: &self.triangles,
            part: &self.part,
        };
        match collide::detect(self.backend.as_mut(), &mesh, &self.params) {
            Ok(r) => (self.found, self.contacts) = r,
            Err(source) => {
                return Err(SimError::Collision {
                    backend: self.backend.name(),
                    source,
                })
            }
        }
        Ok(())
    }

    /// Sum of the pairs' intersection volumes, m³.
    pub fn volume(&self) -> f64 {
        self.contacts.iter().map(|c| c.volume).sum()
    }
}

/// A voxel held by a grasper's jaws: where it is held, in the tool frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Held {
    pub voxel: u32,
    pub anchor: Vector3<f64>,
}

/// One tool in the tissue: its description, where its device put it, its grasp, and the contact
/// model of the last step.
pub struct ToolState {
    pub tool: Tool,
    pub pose: Pose,
    /// The device holds the grasper closed (a tool without jaws ignores it).
    pub closed: bool,
    was_closed: bool,
    /// Voxels the jaws hold, sorted by voxel.
    pub held: Vec<Held>,
    pub model: ContactModel,
    /// Contacts of `model` that are grasp springs (the last ones); the others are the repulsion
    /// shape's.
    pub grasp_contacts: usize,
    /// Broad-phase candidates of this step (collision and propagation share them).
    pub(crate) candidates: Vec<u32>,
    /// `sim.springs[first_spring..]` belong to `model.contacts`, one each, in order.
    first_spring: usize,
    /// Whether the tool may touch, cut and grasp yet (see [`Entry`]).
    pub entry: Entry,
    /// The side of the repulsion box's thin axis each surface vertex near it came from
    /// ([`crate::tool::Shape::side_of`]): kept while the vertex stays beside the blade, so that
    /// contact never pushes it through.
    pub(crate) contact_sides: FxHashMap<u32, (usize, f64)>,
    /// The pose its cutting shape was at after the last step: this step cuts what the shape
    /// sweeps from there to its pose now (`None`: the end pose only).
    pub swept_from: Option<Pose>,
    /// The cut sheet this tool is making (`separate` mode), if it cut at its last sample.
    pub(crate) sheet: Option<crate::cut::Sheet>,
    /// The contact pressure on its cutting edge at the last step, Pa (with `cut_pressure_pa`).
    pub edge_pressure: f64,
    /// Its contacts when its compliance was last refreshed (0 while it touches nothing): a
    /// refresh is due, whatever the cadence, once their number has changed by more than a
    /// quarter since — at a contact's onset, so that no model goes out with the penalty
    /// stiffness alone (the tissue taken for rigid), and as a press's contact area grows.
    contacts_at_refresh: usize,
    /// The springs of the grasp across each pull (zero force, stiffness only): their index in
    /// `sim.springs` and their row a = [t; r × t] in the contact model's stiffness.
    cross_springs: Vec<(usize, Vector6<f64>)>,
}

impl ToolState {
    pub fn new(tool: Tool) -> Self {
        let far = Pose::at(Vector3::new(1e9, 1e9, 1e9));
        Self {
            tool,
            pose: far,
            closed: false,
            was_closed: false,
            held: Vec::new(),
            model: ContactModel::empty(far),
            grasp_contacts: 0,
            candidates: Vec::new(),
            first_spring: 0,
            cross_springs: Vec::new(),
            entry: Entry::Free,
            contact_sides: FxHashMap::default(),
            swept_from: None,
            sheet: None,
            edge_pressure: 0.0,
            contacts_at_refresh: 0,
        }
    }

    /// Set the pose and the device's gripper opening (0 closed … 1 open) and buttons.
    pub fn drive(&mut self, pose: Pose, gripper: f64, buttons: u32) {
        self.pose = pose;
        self.closed = self.tool.grasp.is_some_and(|g| g.closed(gripper, buttons));
    }

    /// Force on the tool (world frame), N.
    pub fn force(&self) -> Vector3<f64> {
        self.model.wrench.fixed_rows::<3>(0).into_owned()
    }
}

/// A tool's entry into the body, for a tissue that did not see the tool come in — a node that
/// starts (or is restarted) while the device is already inside the tissue. The tissue is then at
/// rest around a tool deep in it: its contacts would push with a force the hand never felt build
/// up (twice the force before a restart), and its blade would cut what nobody cut. So such a
/// tool is held out — no contact, no cut, no grasp — until it has left the body, and only then
/// takes part (what a surgeon does after an interruption: withdraw, then go in again).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Entry {
    /// The tool takes part (a tool the tissue saw come in, or one that has left the body).
    Free,
    /// Not yet near the body since the tissue started: the first step near it decides.
    Unchecked,
    /// It was inside the body when first near it, and has not left since.
    HeldOut,
}

/// What the last step's cut changed, as it was before, to undo it if the step after it fails
/// ([`crate::recover`]): the state the cut began from and the counters. The grid and the
/// surface are not copied (a copy per cut step cost 5 ms on the 3 mm brain, and grows with the
/// body): an undo replays the session's cuts before this one on [`CutBase`] — the same replay a
/// checkpoint's resume does, so the numbering is the one `motion` was taken on.
struct CutUndo {
    motion: Motion,
    removed_voxels: usize,
    severed_faces: usize,
    dropped: (usize, f64),
    sides: FxHashMap<u32, u32>,
    sheets: u32,
    cut_log: usize,
}

/// The grid and surface before the first cut of [`Tissue::cut_log`] from `cuts` on, taken once
/// (at the session's first cut step): what an undo replays the later cuts on.
struct CutBase {
    sim: Structure,
    surface: Surface,
    cuts: usize,
}

/// Body + surface + tools.
pub struct Tissue {
    /// Faults to inject (drills, tests: [`Fault`]).
    pub faults: Vec<Fault>,
    /// What a step must satisfy to be accepted.
    pub limits: StepLimits,
    /// Steps recovered so far, by remedy.
    pub recoveries: Recoveries,
    /// The last step's recovery, if it needed one.
    pub recovered: Option<Recovered>,
    /// Inverted elements after the last accepted step.
    inverted: usize,
    /// The last step's cut, undoable during the next step.
    undo: Option<Box<CutUndo>>,
    /// What an undo replays the cuts on.
    cut_base: Option<Box<CutBase>>,
    /// Every cut applied so far, in order (a checkpoint replays them on the scene's grid).
    pub cut_log: Vec<crate::cut::Cut>,
    /// This step's broad phase (each cell's deformed box), kept for the cut's sweep.
    pub(crate) boxes: Vec<(u32, Vector3<f64>, Vector3<f64>)>,
    /// [`Tissue::cell_boxes`]'s map from a cell to its box (NONE between calls).
    box_slot: Vec<u32>,
    pub sim: Simulation,
    /// The embedded surface at the state the last step left (call `Surface::deform` after
    /// changing `sim.x` by hand).
    pub surface: Surface,
    /// The scene's tools, one per device (none: the surface still deforms).
    pub tools: Vec<ToolState>,
    /// Fine voxels removed so far.
    pub removed_voxels: usize,
    /// Faces severed so far (`separate` mode).
    pub severed_faces: usize,
    /// `[cutting] min_fragment_voxels`: parts a cut frees with at most this many voxels are
    /// dropped (0: kept).
    pub min_fragment_voxels: u32,
    /// Voxels dropped so far as fragments, and their mass, kg.
    pub dropped_voxels: usize,
    pub dropped_mass: f64,
    /// How the tools' cutting shapes cut (scene `[cutting] mode`).
    pub cut_mode: crate::cut::CutMode,
    /// `separate` mode: the level the coarse cells a cut reaches are refined to first (scene
    /// `[cutting] refine_to`; the grid's levels: no refinement).
    pub refine_to: u32,
    /// `separate` mode: the side of its cut sheet each voxel near a blade took when the blade
    /// first came near ([`crate::cut::Sheet`]).
    pub(crate) sides: FxHashMap<u32, u32>,
    /// Sheets started so far (their ids).
    pub(crate) sheets: u32,
    /// Compute the 6×6 contact stiffness with the tissue's compliance every this many steps, at
    /// the step a tool's contact begins and once its contacts changed by more than a quarter
    /// since the last refresh (0 = never; the penalty part is always computed).
    pub compliance_every: u64,
    /// Horizon T of the contact model, s: the tissue's compliance includes its inertia over T
    /// (M/T²), the time the haptic loop extrapolates one model (a ~40 Hz update: 25 ms).
    pub model_horizon: f64,
    /// The model of a tissue without tools (what [`Tissue::model`] answers then).
    idle_model: ContactModel,
    /// Per-voxel visit stamps of the propagation, and the stamp of the last search.
    pub(crate) visit: Vec<u32>,
    pub(crate) stamp: u32,
    /// Collision between parts after cuts, and folds (scene `[collision]`); `None`: off.
    pub part_collision: Option<PartCollision>,
    /// Keep each vertex near a blade on the side it came from ([`ToolState::contact_sides`]).
    /// Off by default for now: on, a 10-minute soak on the brain cut a pattern whose surface
    /// update left an edge used twice (`incise bench soak --keep-sides`); off: the plain nearest
    /// face, as before.
    pub track_sides: bool,
}

impl Tissue {
    /// A tissue with one tool (or none).
    pub fn new(sim: Simulation, tool: impl Into<Option<Tool>>) -> Self {
        Self::with_tools(sim, tool.into().into_iter().collect())
    }

    /// A tissue with several tools (ids as the tools say: each device's poses drive its tool).
    pub fn with_tools(sim: Simulation, tools: Vec<Tool>) -> Self {
        let mut surface = Surface::extract(&sim.grid);
        surface.deform(&sim.x, &sim.fixed, &sim.frame);
        let compliance_every = sim.params.compliance_every;
        Self {
            faults: Vec::new(),
            limits: StepLimits::default(),
            recoveries: Recoveries::default(),
            recovered: None,
            inverted: sim.inverted_elements(),
            undo: None,
            cut_base: None,
            cut_log: Vec::new(),
            sim,
            surface,
            tools: tools.into_iter().map(ToolState::new).collect(),
            removed_voxels: 0,
            severed_faces: 0,
            min_fragment_voxels: 0,
            dropped_voxels: 0,
            dropped_mass: 0.0,
            cut_mode: crate::cut::CutMode::default(),
            refine_to: u32::MAX,
            sides: FxHashMap::default(),
            sheets: 0,
            compliance_every,
            model_horizon: 0.025,
            idle_model: ContactModel::empty(Pose::identity()),
            visit: Vec::new(),
            stamp: 0,
            part_collision: None,
            track_sides: false,
            boxes: Vec::new(),
            box_slot: Vec::new(),
        }
    }

    /// The first tool (a one-tool scene's tool).
    pub fn tool(&self) -> Option<&Tool> {
        self.tools.first().map(|t| &t.tool)
    }

    /// The first tool's contact model of the last step.
    pub fn model(&self) -> &ContactModel {
        self.tools.first().map_or(&self.idle_model, |t| &t.model)
    }

    /// The tool with this id.
    pub fn tool_by_id(&mut self, id: u32) -> Option<&mut ToolState> {
        self.tools.iter_mut().find(|t| t.tool.id == id)
    }

    /// Collision between parts (and folds): pressure forces into `f_ext`, and springs of
    /// stiffness κ |∂V/∂x_v| along the gradient into the implicit system (as the tool's
    /// contacts), so that a stiff κ stays stable.
    fn collide_parts(&mut self) -> Result<usize, SimError> {
        let Some(pc) = &mut self.part_collision else {
            return Ok(0);
        };
        pc.detect(&self.surface)?;
        let sim = &mut self.sim;
        for c in &pc.contacts {
            for (v, g) in &c.gradient {
                let vert = &self.surface.vertices[*v as usize];
                let norm = g.norm();
                if norm == 0.0 {
                    continue;
                }
                // on the tissue, world frame
                push_contact(
                    sim,
                    vert.voxel,
                    &vert.weights,
                    -g * c.pressure,
                    g / norm,
                    pc.params.stiffness * norm,
                );
            }
        }
        Ok(pc.contacts.len())
    }

    /// One step with the first tool at `pose` (its grasp as it was).
    pub fn step(&mut self, pose: Pose) -> Result<CutStepStats, SimError> {
        if let Some(t) = self.tools.first_mut() {
            t.pose = pose;
        } else {
            self.idle_model.pose = pose;
        }
        self.step_tools()
    }

    /// One step with every tool where [`ToolState::drive`] (or `pose`/`closed`) put it.
    pub fn step_tools(&mut self) -> Result<CutStepStats, SimError> {
        let mut st = CutStepStats::default();
        // the surface already follows the state the last step left (see the end of this function)
        let t1 = Instant::now();
        self.collide();
        let in_contact = self.tools.iter().any(|t| !t.model.contacts.is_empty());
        st.contacts = self.tools.iter().map(|t| t.model.contacts.len()).sum();
        let tp = Instant::now();
        // after the tools' contacts: their springs come first (settle_contacts pairs them)
        st.part_contacts = self.collide_parts()?;
        st.part_collision = tp.elapsed().as_secs_f64();
        let t2 = Instant::now();
        let before = self.sim.motion();
        let (fem_stats, recovered) = self.fem_transaction(&before);
        st.fem_stats = fem_stats;
        let undone = recovered
            .as_ref()
            .is_some_and(|r| r.action == Action::CutUndone);
        if let Some(r) = &recovered {
            self.recoveries.count(r.action);
        }
        self.recovered = recovered;
        if undone {
            // the contacts, the springs and the models belong to the grid the cut made: this
            // step ends at the state before the cut (the next one collides again)
            self.sim.springs.clear();
            for t in &mut self.tools {
                t.model = ContactModel::empty(t.pose);
                t.held.clear();
                t.grasp_contacts = 0;
                t.cross_springs.clear();
                t.sheet = None;
                t.swept_from = None;
            }
            self.surface
                .deform(&self.sim.x, &self.sim.fixed, &self.sim.frame);
            st.fem = t2.elapsed().as_secs_f64();
            return Ok(st);
        }
        if in_contact {
            self.settle_contacts(&before.x);
        }
        let t3 = Instant::now();
        // the contact models belong to this step's contacts and grid: before the cut renumbers it
        if self.compliance_every > 0
            && in_contact
            && (self.sim.steps.is_multiple_of(self.compliance_every)
                || self.tools.iter().any(|t| {
                    let (n, m) = (t.model.contacts.len(), t.contacts_at_refresh);
                    4 * n.abs_diff(m) > m
                }))
        {
            self.compliant_stiffness()?;
            st.model_refreshed = true;
            for t in &mut self.tools {
                t.contacts_at_refresh = t.model.contacts.len();
            }
        }
        let t4 = Instant::now();
        let cut = self.propagate();
        let t5 = Instant::now();
        let (mut grid_update, mut remesh) = (0.0, 0.0);
        if !cut.is_empty() {
            let ts = Instant::now();
            if self.cut_base.is_none() {
                self.cut_base = Some(Box::new(CutBase {
                    sim: self.sim.structure(),
                    surface: self.surface.clone(),
                    cuts: self.cut_log.len(),
                }));
            }
            self.undo = Some(Box::new(CutUndo {
                motion: self.sim.motion(),
                removed_voxels: self.removed_voxels,
                severed_faces: self.severed_faces,
                dropped: (self.dropped_voxels, self.dropped_mass),
                sides: self.sides.clone(),
                sheets: self.sheets,
                cut_log: self.cut_log.len(),
            }));
            // keeping the cut undoable is part of its grid update
            let snapshot = ts.elapsed().as_secs_f64();
            let c = self.apply_cut(&cut);
            (grid_update, remesh) = (snapshot + c.grid_update, c.remesh);
            st.removed_voxels = c.removed;
            st.severed_faces = c.severed;
            st.topology_changed = c.topology_changed;
        }
        let t7 = Instant::now();
        // embed: the surface follows the new state (new vertices of a cut included), so that
        // the next collision, viewers and exports all see the step's result
        self.surface
            .deform(&self.sim.x, &self.sim.fixed, &self.sim.frame);
        let t8 = Instant::now();
        st.embed = (t8 - t7).as_secs_f64();
        st.collision = (t2 - t1).as_secs_f64() - st.part_collision;
        st.fem = (t3 - t2).as_secs_f64();
        st.contact_model = (t4 - t3).as_secs_f64();
        st.propagation = (t5 - t4).as_secs_f64();
        st.grid_update = grid_update;
        st.remesh = remesh;
        Ok(st)
    }

    /// After the state was set by hand (a resumed checkpoint): the surface follows it, the
    /// inverted elements are counted again, nothing is undoable.
    pub(crate) fn refresh_after_resume(&mut self) {
        self.surface
            .deform(&self.sim.x, &self.sim.fixed, &self.sim.frame);
        self.inverted = self.sim.inverted_elements();
        self.undo = None;
    }

    /// Undo the last step's cut: the grid and surface of [`CutBase`] with the session's cuts
    /// before this one replayed on them, the state and counters as the cut found them. False
    /// (nothing changed) where there is no base to replay on.
    fn undo_cut(&mut self, u: CutUndo) -> bool {
        let Some(base) = &self.cut_base else {
            return false;
        };
        if u.cut_log < base.cuts || u.cut_log > self.cut_log.len() {
            return false;
        }
        let (sim, surface, from) = (base.sim.clone(), base.surface.clone(), base.cuts);
        let cuts = self.cut_log.split_off(from);
        self.sim.restore_structure(sim);
        self.surface = surface;
        self.replay_cuts(&cuts[..u.cut_log - from]);
        if self.sim.fits(&u.motion) {
            self.sim.restore(&u.motion);
        } else {
            // not reached (the replay is the checkpoint's, tested to give the same numbering);
            // were it, the body would start again from rest on the grid before the cut
            tracing::error!(
                "undoing a cut: the replayed grid is numbered differently: the body is put at rest"
            );
            let rest = self.sim.rest.clone();
            let (nodes, elements) = (rest.len(), self.sim.grid.elements.len());
            let steps = self.sim.steps;
            self.sim.set_state(
                rest,
                vec![Vector3::zeros(); nodes],
                vec![nalgebra::UnitQuaternion::identity(); elements],
                steps,
            );
        }
        self.removed_voxels = u.removed_voxels;
        self.severed_faces = u.severed_faces;
        (self.dropped_voxels, self.dropped_mass) = u.dropped;
        self.sides = u.sides;
        self.sheets = u.sheets;
        true
    }

    /// The fem phase as a transaction: tried, checked ([`Simulation::check_step`]) and, where
    /// it fails, rolled back to `before` and remedied ([`crate::recover`]). Faults to inject
    /// are applied to the tries they name.
    fn fem_transaction(&mut self, before: &Motion) -> (StepStats, Option<Recovered>) {
        let step = before.steps + 1;
        let mut reason: Option<String> = None;
        for attempt in 0..=crate::recover::RETRIES {
            let split = 1u32 << attempt;
            let saved = self.inject(step, attempt);
            let tried = self
                .sim
                .step_split(split)
                .map_err(|e| e.to_string())
                .and_then(|st| {
                    self.sim
                        .check_step(before, self.inverted, &self.limits)
                        .map(|inv| (st, inv))
                        .map_err(|r| r.to_string())
                });
            self.uninject(saved);
            match tried {
                Ok((st, inv)) => {
                    self.inverted = inv;
                    self.undo = None;
                    let rec = reason.map(|reason| Recovered {
                        step,
                        reason,
                        action: Action::Split(split),
                    });
                    return (st, rec);
                }
                Err(why) => {
                    reason.get_or_insert(why);
                    self.sim.restore(before);
                }
            }
        }
        let reason = reason.unwrap_or_default();
        if let Some(u) = self.undo.take() {
            if self.undo_cut(*u) {
                self.sim.steps = step;
                self.inverted = self.sim.inverted_elements();
                let rec = Recovered {
                    step,
                    reason,
                    action: Action::CutUndone,
                };
                return (StepStats::default(), Some(rec));
            }
        }
        // hold: where the last accepted step left it, at rest (nothing moves on a step nobody
        // could compute)
        for v in &mut self.sim.v {
            *v = Vector3::zeros();
        }
        self.sim.steps = step;
        let rec = Recovered {
            step,
            reason,
            action: Action::Held,
        };
        (StepStats::default(), Some(rec))
    }

    /// Apply the faults that hit try `attempt` of step `step`; what [`Self::uninject`] puts back.
    fn inject(
        &mut self,
        step: u64,
        attempt: u32,
    ) -> Option<(f64, crate::solver::Method, f64, usize)> {
        let hits: Vec<FaultKind> = self
            .faults
            .iter()
            .filter(|f| f.hits(step, attempt))
            .map(|f| f.kind)
            .collect();
        if hits.is_empty() {
            return None;
        }
        let s = &mut self.sim;
        let saved = (
            s.params.dt,
            s.solver_method(),
            s.solver_tolerance(),
            s.solver_iterations(),
        );
        for k in hits {
            match k {
                FaultKind::NanContact => {
                    // restored with the step's state on the rollback
                    let node = match s.springs.first_mut() {
                        Some(sp) => {
                            sp.stiffness = f64::NAN;
                            s.grid.elements[sp.element as usize].nodes[0] as usize
                        }
                        // no contact: a node that moves
                        None => s.fixed.iter().position(|f| !f).unwrap_or(0),
                    };
                    s.f_ext[node] = Vector3::repeat(f64::NAN);
                }
                FaultKind::SolverStall => {
                    s.set_solver(crate::solver::Method::PcgJacobi, 1e-300, 1);
                }
                FaultKind::Dt100 => s.params.dt *= 100.0,
            }
        }
        Some(saved)
    }

    fn uninject(&mut self, saved: Option<(f64, crate::solver::Method, f64, usize)>) {
        if let Some((dt, method, tol, its)) = saved {
            self.sim.params.dt = dt;
            self.sim.set_solver(method, tol, its);
        }
    }

    /// The deformed box of each non-empty cell's elements, grown by one voxel diagonal
    /// (vertices lie in their element's hull up to smoothing): the broad phase of every tool.
    pub(crate) fn cell_boxes(&mut self) -> Vec<(u32, Vector3<f64>, Vector3<f64>)> {
        let grid = &self.sim.grid;
        let grow = Vector3::repeat(grid.voxel.iter().map(|h| h * h).sum::<f64>().sqrt());
        // each node once (a node is a corner of up to eight cells' elements)
        let world: Vec<Vector3<f64>> = self
            .sim
            .x
            .iter()
            .map(|x| self.sim.frame.to_world(x))
            .collect();
        // the elements in their own order, each into its cell's box: one pass over a
        // contiguous list (the cells' element lists, scattered on the heap, cost a cache miss
        // per cell and another per element: ~1 ms on the 1 mm brain's 4,451 cells)
        // (each cell's place in `out`: a lattice-sized map kept between steps, all NONE
        // between calls, so that a call costs its elements, not the lattice's cells)
        let slot = &mut self.box_slot;
        slot.resize(grid.cell_dims.iter().product(), NONE);
        let mut out: Vec<(u32, Vector3<f64>, Vector3<f64>)> = Vec::with_capacity(grid.cells.len());
        for el in &grid.elements {
            let cell = crate::grid::cell_index(el.cell.map(|c| c as usize), grid.cell_dims);
            if slot[cell] == NONE {
                slot[cell] = out.len() as u32;
                let inf = Vector3::repeat(f64::INFINITY);
                out.push((cell as u32, inf, -inf));
            }
            let b = &mut out[slot[cell] as usize];
            for &n in &el.nodes {
                let w = &world[n as usize];
                b.1 = b.1.inf(w);
                b.2 = b.2.sup(w);
            }
        }
        debug_assert_eq!(
            out.len(),
            grid.cells.len(),
            "every non-empty cell has elements"
        );
        for b in &mut out {
            slot[b.0 as usize] = NONE;
            b.1 -= grow;
            b.2 += grow;
        }
        out
    }

    /// Live surface vertices of the cells whose boxes come within `radius` of `centre`.
    pub(crate) fn candidates(
        &self,
        boxes: &[(u32, Vector3<f64>, Vector3<f64>)],
        centre: &Vector3<f64>,
        radius: f64,
    ) -> Vec<u32> {
        thread_local! {
            /// One bit a vertex, all clear between calls (a buffer kept per thread).
            static BITS: std::cell::RefCell<Vec<u64>> = const { std::cell::RefCell::new(Vec::new()) };
        }
        // ascending, as a sort would give them (each vertex is in one cell's list), from a
        // bit a vertex: a pass over the words between the least and the greatest instead of
        // a sort of tens of thousands
        BITS.with_borrow_mut(|bits| {
            bits.resize(self.surface.vertices.len().div_ceil(64), 0);
            let (mut lo_word, mut hi_word, mut count) = (usize::MAX, 0, 0);
            for (cell, lo, hi) in boxes {
                if (centre.sup(lo).inf(hi) - centre).norm() <= radius {
                    if let Some(vs) = self.surface.cell_vertices.get(cell) {
                        for &v in vs.iter().filter(|&&v| self.surface.is_live(v)) {
                            let w = v as usize / 64;
                            bits[w] |= 1 << (v % 64);
                            (lo_word, hi_word) = (lo_word.min(w), hi_word.max(w));
                            count += 1;
                        }
                    }
                }
            }
            let mut out = Vec::with_capacity(count);
            for w in lo_word..=hi_word.min(bits.len().saturating_sub(1)) {
                let mut word = std::mem::take(&mut bits[w]);
                while word != 0 {
                    out.push((64 * w) as u32 + word.trailing_zeros());
                    word &= word - 1;
                }
            }
            debug_assert_eq!(out.len(), count, "a vertex in two cells' lists");
            out
        })
    }

    /// The tools' contacts with the deformed surface: penalty contact of each repulsion shape,
    /// and each closed grasper's hold — forces into `f_ext`, springs into the implicit system,
    /// each tool's wrench and penalty stiffness into its model.
    fn collide(&mut self) {
        for f in &mut self.sim.f_ext {
            *f = Vector3::zeros();
        }
        self.sim.springs.clear();
        let voxel = self.sim.grid.voxel.iter().cloned().fold(0.0, f64::max);
        let boxes = if self.tools.is_empty() {
            Vec::new()
        } else {
            self.cell_boxes()
        };
        for i in 0..self.tools.len() {
            let t = &self.tools[i];
            let bound = t.tool.repulsion.bound();
            // one broad phase for all shapes, grown by what the tissue can move in a step
            let reach = bound
                .max(t.tool.cutting.map_or(0.0, |c| c.bound()))
                .max(t.tool.grasp.map_or(0.0, |g| g.jaws.bound()))
                + 2.0 * voxel;
            self.tools[i].candidates = self.candidates(&boxes, &t.pose.position, reach);
            let guarded = self.tools[i].entry != Entry::Free;
            if guarded && self.tools[i].candidates.is_empty() {
                // far from the body: not in it, and nothing to decide yet (an unchecked tool
                // stays unchecked, so a tool parked far away is checked when it comes near)
                if self.tools[i].entry == Entry::HeldOut {
                    self.tools[i].entry = Entry::Free;
                }
            }
            let saved = (guarded && !self.tools[i].candidates.is_empty())
                .then(|| (self.sim.springs.len(), self.sim.f_ext.clone()));
            self.update_grasp(i);
            self.collide_tool(i);
            if let Some((springs, f_ext)) = saved {
                if self.tool_inside(i) {
                    // held out: this step, the tool is not there for the tissue
                    self.sim.springs.truncate(springs);
                    self.sim.f_ext = f_ext;
                    let t = &mut self.tools[i];
                    t.model = ContactModel::empty(t.pose);
                    t.held.clear();
                    t.grasp_contacts = 0;
                    t.cross_springs.clear();
                    t.entry = Entry::HeldOut;
                } else {
                    self.tools[i].entry = Entry::Free;
                }
            }
        }
        self.boxes = boxes;
    }

    /// Hold out every tool until it is seen outside the body ([`Entry`]): for a tissue that
    /// starts while a device may already be in it (the fem node, and its lockstep replay).
    pub fn guard_entry(&mut self) {
        for t in &mut self.tools {
            t.entry = Entry::Unchecked;
        }
    }

    /// Whether tool `i`, as this step's collision left it, is in the body: it touches the
    /// surface, holds voxels, or its blade holds a voxel's centre.
    fn tool_inside(&mut self, i: usize) -> bool {
        let t = &self.tools[i];
        if !t.model.contacts.is_empty() || !t.held.is_empty() {
            return true;
        }
        let Some(shape) = t.tool.cutting else {
            return false;
        };
        let pose = t.pose;
        let candidates = std::mem::take(&mut self.tools[i].candidates);
        let inside = !self
            .voxels_inside(&shape, &pose, &candidates, 0.0)
            .is_empty();
        self.tools[i].candidates = candidates;
        inside
    }

    /// Close or open tool `i`'s jaws: on closing, hold the voxels between them (the nearest to
    /// the tool origin, at most `max_voxels`) where they are now; while closed, let go of the
    /// held voxels a cut removed; on opening, let go of all.
    fn update_grasp(&mut self, i: usize) {
        let Some(grasp) = self.tools[i].tool.grasp else {
            return;
        };
        let (closed, was) = (self.tools[i].closed, self.tools[i].was_closed);
        self.tools[i].was_closed = closed;
        if !closed {
            self.tools[i].held.clear();
            return;
        }
        if !was {
            let pose = self.tools[i].pose;
            let candidates = std::mem::take(&mut self.tools[i].candidates);
            let mut inside: Vec<(f64, Held)> = self
                .voxels_inside(&grasp.jaws, &pose, &candidates, 0.0)
                .into_iter()
                .map(|g| {
                    let c = self.voxel_centre_world(g as usize);
                    (
                        (c - pose.position).norm(),
                        Held {
                            voxel: g,
                            anchor: pose.to_local(&c),
                        },
                    )
                })
                .collect();
            self.tools[i].candidates = candidates;
            inside.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.voxel.cmp(&b.1.voxel)));
            inside.truncate(grasp.max_voxels);
            let mut held: Vec<Held> = inside.into_iter().map(|(_, h)| h).collect();
            held.sort_unstable_by_key(|h| h.voxel);
            self.tools[i].held = held;
        }
        let grid = &self.sim.grid;
        self.tools[i]
            .held
            .retain(|h| grid.voxel_element[h.voxel as usize] != NONE);
    }

    /// Tool `i`'s contacts: its repulsion shape against the surface vertices (not those of the
    /// voxels it holds: they are between the jaws), then its grasp's springs.
    fn collide_tool(&mut self, i: usize) {
        let first_spring = self.sim.springs.len();
        let t = &self.tools[i];
        let (tool, pose) = (&t.tool, t.pose);
        let mut model = ContactModel::empty(pose);
        let bound = tool.repulsion.bound();
        let held = &t.held;
        let sim = &mut self.sim;
        // the sides vertices near a blade took: kept for those still beside it, taken for new
        // ones (a vertex is near when within two voxels of the blade's faces)
        let margin = 2.0 * sim.grid.voxel.iter().cloned().fold(0.0, f64::max);
        let mut sides = FxHashMap::default();
        for &v in &t.candidates {
            let vert = &self.surface.vertices[v as usize];
            let p = self.surface.positions[v as usize];
            if (p - pose.position).norm() > bound {
                continue;
            }
            let local = pose.to_local(&p);
            // most of the ball's vertices are off a blade's extent: no contact, no side
            if !tool
                .repulsion
                .may_touch(&local, margin, || t.contact_sides.contains_key(&v))
            {
                continue;
            }
            let (d, n_local) = match t.contact_sides.get(&v).copied() {
                Some(side) if tool.repulsion.beside(&local, side, margin) => {
                    sides.insert(v, side);
                    tool.repulsion.distance_on_side(&local, side)
                }
                _ => {
                    let plain = tool.repulsion.distance(&local);
                    // a side only for a vertex that meets the blade's broad faces (one that
                    // comes in under its edge is pushed by the edge, as before)
                    let broad = tool
                        .repulsion
                        .side_of(&local, margin)
                        .is_some_and(|(k, _)| {
                            plain.1[k] != 0.0 && plain.1.amax() == plain.1[k].abs()
                        });
                    if self.track_sides && broad {
                        // the side of the vertex's material: its voxel's centre (a vertex of
                        // a fresh cut lies on the sheet itself, its side undecided by its
                        // own position)
                        let (e, w) = voxel_embedding(sim, vert.voxel as usize);
                        let c = pose.to_local(&voxel_world(sim, e, &w));
                        if let Some(side) = tool.repulsion.side_of(&c, f64::INFINITY) {
                            sides.insert(v, side);
                        }
                    }
                    plain
                }
            };
            if d >= 0.0 || vert.area <= 0.0 {
                continue;
            }
            if held.binary_search_by_key(&vert.voxel, |h| h.voxel).is_ok() {
                continue;
            }
            let depth = -d;
            let k = tool.contact_stiffness * vert.area;
            let n = pose.rotation * n_local;
            let f = n * (k * depth); // on the tissue
            push_contact(sim, vert.voxel, &vert.weights, f, n, k);
            model.add(pose.position, p, n, depth, k);
        }
        // the grasp: a zero-length spring from each held voxel's deformed centre to its anchor;
        // along the pull it is a contact like the others (depth = stretch), across it two
        // springs of the same stiffness follow (`collide`), so the hold is isotropic
        let k = tool.grasp.map_or(0.0, |g| g.stiffness) / held.len().max(1) as f64;
        for h in held {
            let (e, w) = voxel_embedding(sim, h.voxel as usize);
            let p = voxel_world(sim, e, &w);
            let d = pose.to_world(&h.anchor) - p;
            let stretch = d.norm();
            let n = if stretch > 1e-12 {
                d / stretch
            } else {
                pose.rotation * Vector3::z()
            };
            push_contact(sim, h.voxel, &w, n * (k * stretch), n, k);
            model.add(pose.position, p, n, stretch, k);
        }
        // across each pull, two springs of the hold's stiffness (no force: the anchor lies along
        // the pull), after this tool's contact springs (those pair with its contacts)
        let first = model.contacts.len() - held.len();
        let mut cross = Vec::with_capacity(2 * held.len());
        for (j, c) in model.contacts.iter().enumerate().skip(first) {
            let sp = sim.springs[first_spring + j];
            let r = c.point - pose.position;
            for dir in perpendiculars(&c.normal) {
                let a6 = contact_row(&r, &dir);
                cross.push((sim.springs.len(), a6));
                model.penalty_stiffness += a6 * a6.transpose() * k;
                sim.springs.push(ContactSpring {
                    normal: sim.frame.vector_to_grid(&dir),
                    stiffness: k,
                    ..sp
                });
            }
        }
        model.stiffness = model.penalty_stiffness;
        let grasp_contacts = held.len();
        let t = &mut self.tools[i];
        t.first_spring = first_spring;
        t.grasp_contacts = grasp_contacts;
        t.cross_springs = cross;
        t.contact_sides = sides;
        let previous = std::mem::replace(&mut t.model, model);
        if t.model.contacts.is_empty() {
            t.contacts_at_refresh = 0;
        }
        // between refreshes the last compliant stiffness stands (a refresh due this step replaces
        // it after the FEM step); a contact that has just begun is refreshed this step
        if self.compliance_every > 1
            && !t.model.contacts.is_empty()
            && !previous.contacts.is_empty()
        {
            t.model.stiffness = previous.stiffness;
        }
    }

    /// The contacts as the implicit step left them: the springs were linearised at the surface
    /// before the step, and the tissue has since given way by Δp at each contact point, so the
    /// force the step applied is k·(d − n·Δp), not k·d. Publishing the pre-step force would
    /// overstate it by about k·v·dt on a moving tool — at 40 Hz, a visible fraction of the press.
    fn settle_contacts(&mut self, x_before: &[Vector3<f64>]) {
        let sim = &self.sim;
        for t in &mut self.tools {
            let mut wrench = Vector6::zeros();
            for (c, sp) in t
                .model
                .contacts
                .iter_mut()
                .zip(&sim.springs[t.first_spring..])
            {
                let nodes = sim.grid.elements[sp.element as usize].nodes;
                let mut dp = Vector3::zeros();
                for a in 0..8 {
                    let n = nodes[a] as usize;
                    dp += (sim.x[n] - x_before[n]) * sp.weights[a];
                }
                let dp = sim.frame.vector_to_world(&dp);
                c.point += dp;
                c.depth = (c.depth - c.normal.dot(&dp)).max(0.0);
                let f = c.normal * (c.stiffness * c.depth); // on the tissue
                let r = c.point - t.pose.position;
                let tq = r.cross(&(-f));
                wrench += Vector6::new(-f.x, -f.y, -f.z, tq.x, tq.y, tq.z);
            }
            t.model.wrench = wrench;
        }
    }

    /// The 6×6 stiffness each tool feels through the tissue (Woodbury form of springs in series
    /// with the tissue): K = K_pen − Hᵀ (K_t + Σ k g gᵀ + M/T²)⁻¹ H, H = Σ k g aᵀ, where a =
    /// [n; r × n] maps tool twist to contact-normal motion and g maps node displacements to it.
    /// One factorization serves every tool in contact (6 right-hand sides each); each tool's
    /// compliance sees the other tools' springs as holding the tissue (their hands stay put).
    /// Hᵀ A⁻¹ H from [`Simulation::tool_compliances`] (with the multigrid, in its variational
    /// form: its error quadratic in CG's).
    fn compliant_stiffness(&mut self) -> Result<(), SimError> {
        let sim = &mut self.sim;
        let n = sim.dofs();
        let touching: Vec<usize> = (0..self.tools.len())
            .filter(|&i| !self.tools[i].model.contacts.is_empty())
            .collect();
        let mut h: Vec<Vec<f64>> = vec![vec![0.0; n]; 6 * touching.len()];
        for (j, &i) in touching.iter().enumerate() {
            let t = &self.tools[i];
            let hj = &mut h[6 * j..6 * j + 6];
            let rows = t
                .model
                .contacts
                .iter()
                .enumerate()
                .map(|(c, ct)| {
                    (
                        t.first_spring + c,
                        contact_row(&(ct.point - t.pose.position), &ct.normal),
                    )
                })
                .chain(t.cross_springs.iter().copied());
            for (s, a6) in rows {
                let sp = &sim.springs[s];
                let nodes = sim.grid.elements[sp.element as usize].nodes;
                for a in 0..8 {
                    for (m, w) in sim.node_unknowns(nodes[a] as usize) {
                        for comp in 0..3 {
                            let d = 3 * m as usize + comp;
                            let g = w * sp.weights[a] * sp.normal[comp] * sp.stiffness;
                            for (col, hc) in hj.iter_mut().enumerate() {
                                hc[d] += g * a6[col];
                            }
                        }
                    }
                }
            }
        }
        let compliances = sim.tool_compliances(&h, self.model_horizon)?;
        for (&i, f) in touching.iter().zip(&compliances) {
            let t = &mut self.tools[i];
            let mut k = t.model.penalty_stiffness;
            for r in 0..6 {
                for c in 0..6 {
                    k[(r, c)] -= f[(r, c)];
                }
            }
            t.model.stiffness = (k + k.transpose()) * 0.5;
        }
        Ok(())
    }

    /// Deformed centre of a non-empty voxel (world frame), interpolated in its element.
    pub fn voxel_centre_world(&self, g: usize) -> Vector3<f64> {
        let (e, w) = voxel_embedding(&self.sim, g);
        voxel_world(&self.sim, e, &w)
    }

    /// Total energy-like check quantity: kinetic energy of the body, J.
    pub fn kinetic_energy(&self) -> f64 {
        self.sim.kinetic_energy()
    }
}

/// A non-empty voxel's element and the trilinear weights of its centre there.
fn voxel_embedding(sim: &Simulation, g: usize) -> (u32, [f64; 8]) {
    let grid = &sim.grid;
    let e = grid.voxel_element[g];
    let el = &grid.elements[e as usize];
    let p = grid.voxel_coords(g);
    let s = (1usize << el.level) as f64;
    let u: [f64; 3] = std::array::from_fn(|d| (p[d] as f64 + 0.5 - el.origin[d] as f64) / s);
    (e, hex::shape_values(u))
}

/// The deformed world point with weights `w` in element `e`.
fn voxel_world(sim: &Simulation, e: u32, w: &[f64; 8]) -> Vector3<f64> {
    let el = &sim.grid.elements[e as usize];
    let mut x = Vector3::zeros();
    for a in 0..8 {
        x += sim.x[el.nodes[a] as usize] * w[a];
    }
    sim.frame.to_world(&x)
}

/// A force `f` (N, world frame, on the tissue) at a point embedded in voxel `voxel`'s element
/// with weights `weights`, mapped to the element's nodes, and a spring of stiffness `k` (N/m)
/// along the unit `normal` in the implicit system: how the tools' contacts, the grasps and the
/// parts' pressure reach the FEM.
fn push_contact(
    sim: &mut Simulation,
    voxel: u32,
    weights: &[f64; 8],
    f: Vector3<f64>,
    normal: Vector3<f64>,
    k: f64,
) {
    let e = sim.grid.voxel_element[voxel as usize];
    let nodes = sim.grid.elements[e as usize].nodes;
    let fg = sim.frame.vector_to_grid(&f);
    for a in 0..8 {
        sim.f_ext[nodes[a] as usize] += fg * weights[a];
    }
    sim.springs.push(ContactSpring {
        element: e,
        weights: *weights,
        normal: sim.frame.vector_to_grid(&normal),
        stiffness: k,
    });
}
