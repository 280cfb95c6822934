//! Corotational trilinear hexahedra on the branched grid, integrated by linearised implicit
//! (backward) Euler with Rayleigh damping and gravity (DESIGN.md method, step 4).
//!
//! Per step, with C = α M + β K:
//!   (M + dt C + dt² K) v⁺ = M v + dt f(x),   x⁺ = x + dt v⁺,
//! where K = Σ_e R_e K_e R_eᵀ (warped stiffness) and f the gravity, external and corotational
//! elastic forces f_e = −R_e K_e (R_eᵀ x_e − X_e). M is lumped (row sums of the condensed mass,
//! which keeps Σ M = ρV exactly). All state is in the grid frame (see [`crate::volume`]).

use crate::condense::{upper_index, UpperSingle};
use crate::error::SimError;
use crate::grid::{BranchedGrid, NONE};
use crate::hex::{self, Mat24};
use crate::rotation;
use crate::solver::{LinearSolver, Method, SolveStats, System, BLOCK_VALUES};
use crate::volume::Frame;
use nalgebra::{Matrix3, Matrix6, SMatrix, UnitQuaternion, Vector3};
use std::sync::Arc;
use std::time::Instant;

/// What a static solve did: its Newton iterations (all load steps), the load steps it needed
/// (1: the full load at once), and the out-of-balance force left, relative to the load.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StaticSolve {
    pub iterations: usize,
    pub load_steps: usize,
    pub residual: f64,
    /// Steps of dynamic relaxation before the iterations (0: none were needed).
    #[serde(default)]
    pub relaxation_steps: usize,
}

/// What a step changes in a body whose grid it does not change: what a failed step is rolled
/// back to ([`Simulation::motion`], [`Simulation::restore`]).
#[derive(Clone, Debug)]
pub struct Motion {
    pub x: Vec<Vector3<f64>>,
    pub v: Vec<Vector3<f64>>,
    rotations: Vec<UnitQuaternion<f64>>,
    f_ext: Vec<Vector3<f64>>,
    springs: Vec<ContactSpring>,
    pub steps: u64,
}

/// The body as it was before a grid update (a cut): to undo it ([`Simulation::structure`]).
#[derive(Clone, Debug)]
pub struct Structure {
    grid: BranchedGrid,
    rest: Vec<Vector3<f64>>,
    fixed: Vec<bool>,
    mass: Vec<f64>,
    motion: Motion,
    /// The dof numbers and rows: after topology changes they are the updates' (the history's),
    /// not a fresh build's, and a replay from here must find them as they were.
    eq: Vec<u32>,
    dof_node: Vec<u32>,
    /// The system's block pattern, column by column.
    rows: Vec<Vec<u32>>,
}

/// Why a step was not accepted ([`Simulation::check_step`]).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum Rejected {
    #[error("the step failed: {0}")]
    Failed(String),
    #[error("the state became non-finite")]
    NonFinite,
    #[error("the kinetic energy jumped from {before:.3e} J to {after:.3e} J in one step (the bound: {bound:.3e} J)")]
    Energy { before: f64, after: f64, bound: f64 },
    #[error("{after} elements are inverted after the step ({before} before; at most {bound} more may invert in a step)")]
    Inverted {
        before: usize,
        after: usize,
        bound: usize,
    },
}

/// What a step must satisfy to be accepted.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepLimits {
    /// The kinetic energy may grow in one step at most by this factor …
    pub energy_growth: f64,
    /// … beyond the energy of the whole body moving at this speed, m/s (nothing a hand does in
    /// surgery moves tissue faster than ~1 m/s; a blow-up exceeds it by orders of magnitude).
    pub speed: f64,
    /// Elements that may newly invert in one step: this share of all, at least one.
    pub inverted_share: f64,
}

impl Default for StepLimits {
    fn default() -> Self {
        Self {
            energy_growth: 8.0,
            speed: 1.0,
            // the corotational element recovers from inversion on its own
            // (`an_inverted_element_recovers_its_rest_shape_when_released`), and a cut inverts
            // a few of its slivers routinely (a 10-minute soak on the brain at 1 %: 2 of 250
            // elements: 1 step in 200 held): only a collapse of a tenth of the body is a failure
            inverted_share: 0.1,
        }
    }
}

/// Time integration and solver settings (scene `[solver]`).
#[derive(Clone, Debug)]
pub struct SolverParams {
    /// Time step, s.
    pub dt: f64,
    /// Gravity in the world frame, m/s².
    pub gravity: Vector3<f64>,
    /// Rayleigh α (mass-proportional damping), 1/s.
    pub rayleigh_mass: f64,
    /// Rayleigh β (stiffness-proportional damping), s.
    pub rayleigh_stiffness: f64,
    pub method: Method,
    /// Relative residual of the CG solves.
    pub tolerance: f64,
    pub max_iterations: usize,
    /// PCG iterations above which the preconditioning factor is refreshed.
    pub refactor_iterations: usize,
    /// [`Method::PcgMultigrid`]: the coarsest level's most node blocks ([`crate::mg`]).
    pub multigrid_coarsest: usize,
    /// The contact model's tissue compliance is computed every this many steps, at the step
    /// a tool's contact begins and once its contacts changed by more than a quarter, and
    /// stands in between (0: never, the penalty stiffness alone); the contacts, the wrench and
    /// the penalty part are every step's ([`crate::tissue::Tissue::compliance_every`]).
    pub compliance_every: u64,
}

impl Default for SolverParams {
    fn default() -> Self {
        Self {
            dt: 0.01,
            gravity: Vector3::new(0.0, 0.0, -9.81),
            rayleigh_mass: 0.1,
            rayleigh_stiffness: 0.01,
            method: Method::PcgFactor,
            tolerance: 1e-6,
            max_iterations: 500,
            refactor_iterations: 8,
            multigrid_coarsest: crate::mg::COARSEST_BLOCKS,
            compliance_every: 1,
        }
    }
}

/// A penalty contact spring on one surface point, added to the implicit system so that contact
/// is integrated implicitly (stable for stiff penalties): stiffness `k` along `normal` (grid
/// frame) at the point with trilinear `weights` in `element`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ContactSpring {
    pub element: u32,
    pub weights: [f64; 8],
    pub normal: Vector3<f64>,
    pub stiffness: f64,
}

/// One block of an element's corner pair (a ≤ b) through hanging nodes: w · K_ab added at
/// (row master of a, column master of b), its transpose at the mirrored block when a ≠ b.
#[derive(Clone, Copy, Debug)]
struct HangingBlock {
    a: u8,
    b: u8,
    /// Whether the write at `base` / `base_t` is its block's first in an assembly.
    first: bool,
    first_t: bool,
    /// The masters' node block where both are the same (a diagonal block), else NONE.
    diag: u32,
    w: f64,
    base: u32,
    base_t: u32,
}

/// Wall time of each phase of a step, seconds.
#[derive(Clone, Copy, Debug, Default)]
pub struct StepStats {
    /// Rotations, corotational forces, system assembly.
    pub fem: f64,
    /// Linear solve.
    pub solve: f64,
    /// Position/velocity update.
    pub integrate: f64,
    pub solve_stats: SolveStats,
}

impl StepStats {
    pub fn total(&self) -> f64 {
        self.fem + self.solve + self.integrate
    }
}

/// A deformable body: branched grid, state, and solver.
pub struct Simulation {
    pub grid: BranchedGrid,
    pub frame: Frame,
    pub params: SolverParams,
    /// Rest positions (grid frame), m.
    pub rest: Vec<Vector3<f64>>,
    /// Current positions (grid frame), m.
    pub x: Vec<Vector3<f64>>,
    /// Velocities (grid frame), m/s.
    pub v: Vec<Vector3<f64>>,
    pub fixed: Vec<bool>,
    /// Lumped nodal masses, kg.
    pub mass: Vec<f64>,
    /// External forces besides gravity (grid frame), N.
    pub f_ext: Vec<Vector3<f64>>,
    /// Contact springs of this step (their forces are in `f_ext`).
    pub springs: Vec<ContactSpring>,
    /// The share of gravity and `f_ext` applied (1; less inside a static solve's load steps).
    load_scale: f64,
    /// Σ ½ uᵀ K u over the elements at the last force evaluation (corotational strain energy), J.
    strain_energy: f64,
    /// The dynamic step's single-precision K blocks, side by side ([`UpperCache`]).
    upper: UpperCache,
    /// Which K the dynamic step reads: single precision, but K itself in a static solve's
    /// relaxation, whose Newton polish from there is tuned on K's trajectory (and whose
    /// target, 10⁻⁹ of the load, lies below what K's rounding to f32 moves the equilibrium).
    step_k: KRead,
    /// Assemble the consistent tangent (with the rotations' derivative, [`rotation_tangent`])
    /// instead of the warped stiffness Σ R K Rᵀ (static solves).
    consistent_tangent: bool,
    /// Iterations of the rotation extraction (warm-started: a step needs one or two; a static
    /// solve, whose residual it bounds, runs it to convergence).
    rotation_iterations: usize,
    rotations: Vec<UnitQuaternion<f64>>,
    /// Per element, where in its unit cube its rotation is taken: the centre of its mass
    /// ([`crate::condense::Condensed::mass_centre`]). An element of a few voxels in one corner
    /// has a far corner node of ~1/4096 of a voxel's mass and stiffness; at the cube's centre
    /// that node would weigh in F as much as the others, turn the element with it, and the
    /// corotated rest shape would carry the node round (measured on the brain's soak: one
    /// node 9 m from rest at 210 m/s); where the material is, its shape gradient is ~1/64.
    rotation_point: Vec<[f64; 3]>,
    /// Free-node equation number (dof block) of each node, or NONE; and each dof block's node.
    /// A fresh build numbers them in node order; a topology change keeps every number it can
    /// (a freed one taken by the last, new ones at the end: [`Simulation::update_pattern`]).
    eq: Vec<u32>,
    dof_node: Vec<u32>,
    /// Topology changes whose pattern was updated where they reached, and the rows the last one
    /// recomputed (what the pattern's test reads).
    pub(crate) pattern_updates: u64,
    pub(crate) rows_recomputed: usize,
    /// The last update's elements whose blocks were looked up again, and those whose first
    /// writes were (what the test of its reach reads).
    pub(crate) elements_reached: usize,
    pub(crate) first_writes_redone: usize,
    /// Per element, whether a free unknown moves through it (a corner free, or hanging from a
    /// free master): the others — all corners held, the skull's half of the brain — have
    /// neither a force on a free dof nor a block in the system, and a step skips them. A flag
    /// per element, not a list, so that a topology change sets only the elements it reached.
    free_elements: Vec<bool>,
    /// Per element, per corner pair (a, b): where block (a, b)'s entry (0, 0) is among its
    /// column's values (`System::column_values` of corner b's dof block), or NONE (the
    /// block's entry (i, j) is 3i + j further: [`System`]'s blocks are by rows). Relative to
    /// the column, so that a topology change, which moves the columns after it, leaves the
    /// blocks of every element it did not reach as they were ([`Simulation::column_starts`]).
    blocks: Vec<[u32; 64]>,
    /// Per element, bit a·8 + b: whether its write at `blocks[e][a·8 + b]` is that block's
    /// first in an assembly's order (it stores, the later ones add: no pass clearing the
    /// values first). `first_writes`: every block of the pattern has one (else the values
    /// are cleared and added to, as a fallback).
    first_write: Vec<u64>,
    first_writes: bool,
    /// cm · the lumped mass of each node block, for its diagonal block's first writer (scratch).
    block_mass: Vec<f64>,
    /// Hanging nodes ([`BranchedGrid::hanging`]): each with its masters' equation numbers and
    /// weights (fixed masters left out: they do not move).
    hang: Vec<(u32, Vec<(u32, f64)>)>,
    /// Per element with a hanging corner: the blocks of its corner pairs that involve one, as
    /// (a, b, weight, block (row a's master, col b's master), the transposed block) — the
    /// constraint eliminated, Pᵀ K P.
    hanging_blocks: Vec<Vec<HangingBlock>>,
    /// Forces on hanging nodes, gathered to their masters (scratch).
    gathered: Vec<Vector3<f64>>,
    system: System,
    /// [`Method::PcgMultigrid`]: the mesh its hierarchy coarsens ([`Self::multigrid_mesh`]),
    /// kept and updated where a topology change reached, not copied from the grid each time.
    mg_mesh: crate::mg::Mesh,
    solver: LinearSolver,
    /// Direct solver for the contact model's compliance (its symbolic analysis is kept).
    compliance_solver: LinearSolver,
    /// The multigrid compliance's last solution (interleaved in chunks of up to MAX_COLS
    /// columns, as it was solved): the next call's initial guess.
    compliance_guess: Vec<f64>,
    /// The compliance's right-hand sides, interleaved (a buffer).
    compliance_rhs: Vec<f64>,
    /// The diagonal shift s·M that turns the step's matrix into the compliance's (a buffer).
    compliance_shift: Vec<f64>,
    /// What `system` holds when it is a step's matrix cm·M + ck·(K + springs) at the current
    /// rotations: (cm, ck) and the springs it was assembled with (`None`: anything else).
    assembled: Option<(f64, f64, Vec<ContactSpring>)>,
    rhs: Vec<f64>,
    sol: Vec<f64>,
    force: Vec<Vector3<f64>>,
    pub steps: u64,
}

impl Simulation {
    pub fn new(grid: BranchedGrid, frame: Frame, params: SolverParams, fixed: Vec<bool>) -> Self {
        let nn = grid.nodes();
        assert_eq!(fixed.len(), nn);
        let rest: Vec<Vector3<f64>> = (0..nn).map(|n| grid.node_rest(n)).collect();
        let mass = lumped_mass(&grid);
        let mut solver = LinearSolver::new(
            params.method,
            params.tolerance,
            params.max_iterations,
            params.refactor_iterations,
        );
        solver.coarsest_blocks = params.multigrid_coarsest;
        let mut compliance_solver = compliance_solver(params.method);
        compliance_solver.coarsest_blocks = params.multigrid_coarsest;
        let mut sim = Self {
            rotations: vec![UnitQuaternion::identity(); grid.elements.len()],
            x: rest.clone(),
            v: vec![Vector3::zeros(); nn],
            f_ext: vec![Vector3::zeros(); nn],
            springs: Vec::new(),
            load_scale: 1.0,
            strain_energy: 0.0,
            upper: UpperCache::default(),
            step_k: KRead::Single,
            consistent_tangent: false,
            rotation_iterations: 30,
            force: vec![Vector3::zeros(); nn],
            rest,
            fixed,
            mass,
            frame,
            params,
            grid,
            eq: Vec::new(),
            dof_node: Vec::new(),
            pattern_updates: 0,
            rows_recomputed: 0,
            elements_reached: 0,
            first_writes_redone: 0,
            free_elements: Vec::new(),
            blocks: Vec::new(),
            hang: Vec::new(),
            hanging_blocks: Vec::new(),
            first_write: Vec::new(),
            first_writes: false,
            block_mass: Vec::new(),
            rotation_point: Vec::new(),
            gathered: Vec::new(),
            system: System::default(),
            mg_mesh: crate::mg::Mesh::default(),
            solver,
            compliance_solver,
            compliance_guess: Vec::new(),
            compliance_rhs: Vec::new(),
            compliance_shift: Vec::new(),
            assembled: None,
            rhs: Vec::new(),
            sol: Vec::new(),
            steps: 0,
        };
        sim.build_pattern();
        sim
    }

    /// Number of free (unknown) degrees of freedom.
    pub fn dofs(&self) -> usize {
        self.system.n
    }

    /// (Re)build the sparsity pattern and scatter maps; call after a topology change.
    /// Where each element's rotation is taken ([`Self::rotation_point`]): after any change of
    /// its matrices (a topology change, or eq. 5's voxel removal within an element).
    fn update_rotation_points(&mut self) {
        self.rotation_point = self
            .grid
            .elements
            .iter()
            .map(|el| el.matrices.mass_centre())
            .collect();
    }

    pub fn build_pattern(&mut self) {
        let nn = self.grid.nodes();
        self.eq = vec![NONE; nn];
        self.dof_node.clear();
        for n in 0..nn {
            if !self.fixed[n] && !self.grid.hanging.contains_key(&(n as u32)) {
                self.eq[n] = self.dof_node.len() as u32;
                self.dof_node.push(n as u32);
            }
        }
        self.pattern_from_numbers(None);
    }

    /// The pattern, scatter maps and solvers' set-up for the dof numbers in `eq` / `dof_node`;
    /// `rows`: their rows where known (a [`Structure`]'s), else computed from the elements.
    fn pattern_from_numbers(&mut self, rows: Option<Vec<Vec<u32>>>) {
        self.update_rotation_points();
        // a hanging node's unknowns are its masters' (x_h = Σ w x_m)
        self.hang = self
            .grid
            .hanging
            .iter()
            .filter(|(h, _)| !self.fixed[**h as usize])
            .map(|(&h, m)| {
                let list = m
                    .iter()
                    .filter(|(k, w)| *w != 0.0 && self.eq[*k as usize] != NONE)
                    .map(|&(k, w)| (self.eq[k as usize], w))
                    .collect();
                (h, list)
            })
            .collect();
        let expand = self.expansions();
        // each dof block's neighbours (the dof blocks an element joins it to): the system's
        // pattern, which a topology change then updates only where it reached
        let rows = rows.unwrap_or_else(|| self.rows_from(&expand));
        debug_assert_eq!(rows, self.rows_from(&expand), "the rows of these numbers");
        self.system = System::from_block_pattern(&rows);
        self.blocks = (0..self.grid.elements.len())
            .map(|e| self.element_blocks(e))
            .collect();
        self.finish_pattern(Some(&expand));
    }

    /// Each node's unknowns with weights: its own dof block, its masters' (hanging), or none.
    fn expansions(&self) -> Vec<Vec<(u32, f64)>> {
        let mut expand: Vec<Vec<(u32, f64)>> = (0..self.grid.nodes())
            .map(|n| {
                let e = self.eq[n];
                if e != NONE {
                    vec![(e, 1.0)]
                } else {
                    Vec::new()
                }
            })
            .collect();
        for (h, list) in &self.hang {
            expand[*h as usize] = list.clone();
        }
        expand
    }

    /// Every dof block's neighbours from the elements, ascending (the full build's pattern).
    fn rows_from(&self, expand: &[Vec<(u32, f64)>]) -> Vec<Vec<u32>> {
        let mut nb: Vec<Vec<u32>> = vec![Vec::new(); self.dof_node.len()];
        for el in &self.grid.elements {
            for &a in &el.nodes {
                for &(ea, _) in &expand[a as usize] {
                    for &b in &el.nodes {
                        for &(eb, _) in &expand[b as usize] {
                            nb[ea as usize].push(eb);
                        }
                    }
                }
            }
        }
        for l in &mut nb {
            l.sort_unstable();
            l.dedup();
        }
        nb
    }

    /// Element e's blocks (corner pair (a, b): block (eq a, eq b)'s entry (0, 0) in column
    /// eq b's values).
    fn element_blocks(&self, e: usize) -> [u32; 64] {
        let el = &self.grid.elements[e];
        let mut blk = [NONE; 64];
        for a in 0..8 {
            let ea = self.eq[el.nodes[a] as usize];
            if ea == NONE {
                continue;
            }
            for b in 0..8 {
                let eb = self.eq[el.nodes[b] as usize];
                if eb == NONE {
                    continue;
                }
                let s = self
                    .system
                    .slot(ea, eb)
                    .expect("the pattern holds the element's blocks");
                blk[a * 8 + b] =
                    (BLOCK_VALUES * (s - self.system.column_start(eb as usize))) as u32;
            }
        }
        blk
    }

    /// Each corner's column start among the system's values (`BLOCK_VALUES ·` its first slot), for
    /// [`Self::blocks`]' offsets; 0 where the corner has no dof block (its blocks are NONE).
    #[inline]
    fn column_starts(eq: &[u32], system: &System, nodes: &[u32; 8]) -> [u32; 8] {
        std::array::from_fn(|b| match eq[nodes[b] as usize] {
            NONE => 0,
            d => (BLOCK_VALUES * system.column_start(d as usize)) as u32,
        })
    }

    /// What follows the pattern and the element blocks: the free elements, the hanging blocks,
    /// the first writes, the solvers' analyses, the buffers.
    /// `expand`: [`Self::expansions`] where nodes hang (none: every node is its own dof block
    /// or none). After a topology change that [`Self::update_pattern`] followed,
    /// [`Self::finish_update`] does this where the change reached.
    fn finish_pattern(&mut self, expand: Option<&[Vec<(u32, f64)>]>) {
        let nn = self.grid.nodes();
        let moves = |a: u32| match expand {
            Some(x) => !x[a as usize].is_empty(),
            None => self.eq[a as usize] != NONE,
        };
        self.free_elements = (self.grid.elements.iter())
            .map(|el| el.nodes.iter().any(|&a| moves(a)))
            .collect();
        let block = |i: u32, j: u32| -> u32 {
            let s = self
                .system
                .slot(i, j)
                .expect("the pattern holds the element's blocks");
            System::at(s, 0, 0) as u32
        };
        let hanging = |n: u32| self.grid.hanging.contains_key(&n) && !self.fixed[n as usize];
        self.hanging_blocks = self
            .grid
            .elements
            .iter()
            .map(|el| {
                let mut out = Vec::new();
                let Some(expand) = expand.filter(|_| el.nodes.iter().any(|&n| hanging(n))) else {
                    return out;
                };
                for a in 0..8 {
                    for b in a..8 {
                        if !hanging(el.nodes[a]) && !hanging(el.nodes[b]) {
                            continue; // the regular blocks have it
                        }
                        for &(ma, wa) in &expand[el.nodes[a] as usize] {
                            for &(mb, wb) in &expand[el.nodes[b] as usize] {
                                out.push(HangingBlock {
                                    a: a as u8,
                                    b: b as u8,
                                    first: false,
                                    first_t: false,
                                    diag: if ma == mb { ma } else { NONE },
                                    w: wa * wb,
                                    base: block(ma, mb),
                                    base_t: block(mb, ma),
                                });
                            }
                        }
                    }
                }
                out
            })
            .collect();
        self.mark_first_writes();
        self.gathered = vec![Vector3::zeros(); nn];
        self.compliance_guess.clear();
        self.assembled = None;
        if self.solver.method == Method::PcgMultigrid {
            let size = 1u32 << self.grid.levels;
            self.mg_mesh = self.multigrid_mesh();
            self.solver.invalidate_pattern();
            self.compliance_solver.invalidate_pattern();
            self.solver.set_mesh(self.mg_mesh.clone(), size);
            self.compliance_solver.set_mesh(self.mg_mesh.clone(), size);
        } else {
            self.mg_mesh = crate::mg::Mesh::default();
            self.solver.invalidate_pattern();
            self.compliance_solver.invalidate_pattern();
        }
        let n = self.system.n;
        self.rhs = vec![0.0; n];
        self.sol = vec![0.0; n];
    }

    /// The pattern after a topology change, recomputed only where the change reached (what
    /// the issue calls incremental sparsity): every dof block keeps its number but those of
    /// dropped nodes (the last takes each one's), the created nodes' come at the end; the rows
    /// recomputed are those at the corners of the cells the grid renumbered
    /// ([`crate::topology::TopologyUpdate::changed_cells`]) and those of a renumbered dof and
    /// its neighbours; the elements that meet none of them keep their blocks, shifted by their
    /// columns' moves. False (nothing done) where hanging nodes or refined cells are in play:
    /// their constraints reach past the changed cells, and [`Self::build_pattern`] is used.
    fn update_pattern(&mut self, upd: &crate::topology::TopologyUpdate) -> bool {
        if !self.hang.is_empty()
            || !self.grid.hanging.is_empty()
            || !self.grid.refined.is_empty()
            || self.system.blocks() != self.dof_node.len()
        {
            return false;
        }
        let nn = self.grid.nodes();
        let none = rustc_hash::FxHashSet::default();
        // the dof blocks follow their nodes; a dropped node's is freed
        let mut freed: Vec<u32> = Vec::new();
        let mut follow: Vec<(u32, u32)> = Vec::new();
        for &(before, after) in &upd.node_moves {
            let d = self.eq[before as usize];
            if d == NONE {
                continue;
            } else if after == NONE {
                freed.push(d);
            } else {
                follow.push((after, d));
            }
        }
        for &(before, _) in &upd.node_moves {
            self.eq[before as usize] = NONE;
        }
        self.eq.resize(nn, NONE);
        for &(after, d) in &follow {
            self.eq[after as usize] = d;
            self.dof_node[d as usize] = after;
        }
        // the dof blocks whose rows are recomputed
        let mut dirty: rustc_hash::FxHashSet<u32> = rustc_hash::FxHashSet::default();
        // a freed number is taken by the last dof block (descending: the last is alive); its
        // neighbours' rows name it
        freed.sort_unstable_by(|a, b| b.cmp(a));
        let freed_set: rustc_hash::FxHashSet<u32> = freed.iter().copied().collect();
        let mut renamed: rustc_hash::FxHashMap<u32, u32> = Default::default();
        let mut holds: rustc_hash::FxHashMap<u32, u32> = Default::default();
        for f in freed {
            let last = (self.dof_node.len() - 1) as u32;
            self.dof_node.swap_remove(f as usize);
            if f == last {
                continue;
            }
            let orig = holds.remove(&last).unwrap_or(last);
            holds.insert(f, orig);
            renamed.insert(orig, f);
            self.eq[self.dof_node[f as usize] as usize] = f;
        }
        // the rows as they were are the system's columns, at their numbers before the change
        for (&orig, &now) in &renamed {
            dirty.insert(now);
            for &q in self.system.block_column(orig as usize) {
                if !freed_set.contains(&q) {
                    dirty.insert(renamed.get(&q).copied().unwrap_or(q));
                }
            }
        }
        // the created nodes that move get new numbers at the end
        let mut created = Vec::new();
        for &n in &upd.created_nodes {
            if !self.fixed[n as usize] {
                let d = self.dof_node.len() as u32;
                self.eq[n as usize] = d;
                self.dof_node.push(n);
                dirty.insert(d);
                created.push(d);
            }
        }
        // the rows at the corners of the renumbered cells
        let big = 1u32 << self.grid.levels;
        let cd = self.grid.cell_dims;
        for &c in &upd.changed_cells {
            let cc = [c % cd[0], (c / cd[0]) % cd[1], c / (cd[0] * cd[1])];
            for k in 0..8 {
                let p: [u32; 3] = std::array::from_fn(|d| (cc[d] as u32 + ((k >> d) & 1)) * big);
                for (e, a) in self.grid.members_at(p, &none) {
                    let d = self.eq[self.grid.elements[e as usize].nodes[a] as usize];
                    if d != NONE {
                        dirty.insert(d);
                    }
                }
            }
        }
        // those rows again, from the elements at their nodes; the elements there are the ones
        // whose blocks are looked up again
        let mut recompute: rustc_hash::FxHashSet<u32> =
            upd.created_elements.iter().copied().collect();
        let mut changed_rows: Vec<u32> = Vec::new();
        let created_set: rustc_hash::FxHashSet<u32> = created.iter().copied().collect();
        let mut rows: Vec<(u32, Vec<u32>)> = Vec::with_capacity(dirty.len());
        for &d in &dirty {
            let n = self.dof_node[d as usize];
            let mut row = Vec::new();
            for (e, _) in self.grid.node_members(n) {
                let el = &self.grid.elements[e as usize];
                recompute.insert(e);
                row.extend(
                    el.nodes
                        .iter()
                        .map(|&m| self.eq[m as usize])
                        .filter(|&q| q != NONE),
                );
            }
            row.sort_unstable();
            row.dedup();
            // changed: other than the old row renamed (what the multigrid's plan redoes)
            let old: &[u32] = match created_set.contains(&d) {
                true => &[],
                false => self
                    .system
                    .block_column(holds.get(&d).copied().unwrap_or(d) as usize),
            };
            let name = |q: u32| match freed_set.contains(&q) {
                true => NONE,
                false => renamed.get(&q).copied().unwrap_or(q),
            };
            let mut was: Vec<u32> = old.iter().map(|&q| name(q)).collect();
            was.sort_unstable();
            if was != row {
                changed_rows.push(d);
            }
            rows.push((d, row));
        }
        changed_rows.sort_unstable();
        self.pattern_updates += 1;
        self.rows_recomputed = dirty.len();
        rows.sort_unstable_by_key(|r| r.0);
        let touched: Vec<u32> = rows.iter().map(|r| r.0).collect();
        // the system's columns where the change reached: the renamed ones follow their
        // numbers, the freed ones go, the recomputed ones are set (no pass over the others)
        let mut unknown_moves: Vec<(u32, u32)> = renamed.iter().map(|(&b, &a)| (b, a)).collect();
        unknown_moves.extend(freed_set.iter().map(|&d| (d, NONE)));
        unknown_moves.sort_unstable();
        self.system.edit(
            self.dof_node.len(),
            &unknown_moves,
            rows.iter().map(|(d, r)| (*d, r.as_slice())),
        );
        // the elements the change renumbered (in the renumbered cells, moved, created: their
        // number or nodes changed), and those it reached (those and the ones at the recomputed
        // rows: their columns changed); every other element kept its number, nodes and columns
        let ne = self.grid.elements.len();
        let mut renumbered_elements: Vec<u32> = upd.created_elements.clone();
        for &c in &upd.changed_cells {
            if let Some(list) = self.grid.cells.get(&c) {
                renumbered_elements.extend(list);
            }
        }
        renumbered_elements.extend(upd.element_moves.iter().map(|m| m.1).filter(|&e| e != NONE));
        renumbered_elements.sort_unstable();
        renumbered_elements.dedup();
        recompute.extend(&renumbered_elements);
        let mut reached: Vec<u32> = recompute.into_iter().collect();
        reached.sort_unstable();
        // the element blocks, relative to their columns: the others' columns kept their rows
        self.blocks.resize(ne, [NONE; 64]);
        for &e in &reached {
            self.blocks[e as usize] = self.element_blocks(e as usize);
        }
        self.elements_reached = reached.len();
        #[cfg(debug_assertions)]
        {
            let expand = self.expansions();
            assert_eq!(
                self.system.columns(),
                self.rows_from(&expand),
                "the updated pattern"
            );
            for e in 0..ne {
                assert_eq!(
                    self.blocks[e],
                    self.element_blocks(e),
                    "element {e}'s blocks"
                );
            }
        }
        // the nodes whose dof number changed (the multigrid mesh's `unknown`)
        let mut renumbered: Vec<u32> = upd.node_inherits.iter().map(|m| m.0).collect();
        renumbered.extend(renamed.values().map(|&d| self.dof_node[d as usize]));
        renumbered.extend(created.iter().map(|&d| self.dof_node[d as usize]));
        // what the multigrid's mesh went through: the same cells, elements and dofs
        let change = crate::mg::MeshChange {
            cells: upd
                .changed_cells
                .iter()
                .map(|&c| {
                    [c % cd[0], (c / cd[0]) % cd[1], c / (cd[0] * cd[1])].map(|x| x as u32 * big)
                })
                .collect(),
            element_moves: upd.element_moves.clone(),
            created_elements: upd.created_elements.clone(),
            unknown_moves,
            created_unknowns: created,
            rows: changed_rows,
            touched,
        };
        self.finish_update(upd, &renumbered_elements, &renumbered, &change);
        true
    }

    /// What follows the updated pattern and element blocks ([`Self::update_pattern`]; no
    /// node hangs): the free elements, the first writes, the multigrid's mesh and hierarchy,
    /// the buffers — each only at the `reached` elements (ascending: those whose number or
    /// nodes changed) and the `renumbered` nodes (their dof number changed). A dof renamed
    /// (a freed number taken) changes no element's nodes, nor whether a node moves.
    /// [`Self::finish_pattern`] for a whole body.
    fn finish_update(
        &mut self,
        upd: &crate::topology::TopologyUpdate,
        reached: &[u32],
        renumbered: &[u32],
        change: &crate::mg::MeshChange,
    ) {
        let (nn, ne) = (self.grid.nodes(), self.grid.elements.len());
        // free elements: the reached ones again
        self.free_elements.resize(ne, false);
        for &e in reached {
            self.free_elements[e as usize] = self.grid.elements[e as usize]
                .nodes
                .iter()
                .any(|&a| self.eq[a as usize] != NONE);
        }
        self.hanging_blocks.resize(ne, Vec::new());
        self.first_write.resize(ne, 0);
        self.first_writes_near(reached, &upd.changed_cells);
        self.first_writes = true; // each block of the elements' pattern is some element's
        #[cfg(debug_assertions)]
        {
            let (free, first) = (self.free_elements.clone(), self.first_write.clone());
            let all: Vec<bool> = (self.grid.elements.iter())
                .map(|el| el.nodes.iter().any(|&a| self.eq[a as usize] != NONE))
                .collect();
            assert_eq!(free, all, "the free elements after an update");
            self.mark_first_writes();
            assert!(self.first_writes);
            assert!(
                first == self.first_write,
                "the first writes after an update"
            );
        }
        self.gathered.resize(nn, Vector3::zeros());
        self.compliance_guess.clear();
        self.assembled = None;
        if self.solver.method == Method::PcgMultigrid {
            // the multigrid's copy of the mesh, where the change reached
            let m = &mut self.mg_mesh;
            let blank = crate::mg::MeshElement {
                origin: [0; 3],
                size: 0,
                nodes: [NONE; 8],
            };
            m.elements.resize(ne, blank);
            for &e in reached {
                let el = &self.grid.elements[e as usize];
                m.elements[e as usize] = crate::mg::MeshElement {
                    origin: el.origin,
                    size: 1 << el.level,
                    nodes: el.nodes,
                };
            }
            m.lattice.resize(nn, [0; 3]);
            m.unknown.resize(nn, NONE);
            for &(n, _) in &upd.node_inherits {
                m.lattice[n as usize] = self.grid.node_corner[n as usize];
            }
            for &n in renumbered {
                m.unknown[n as usize] = self.eq[n as usize];
            }
            m.unknowns = self.system.blocks();
            m.conforming = true;
            debug_assert!(
                self.mg_mesh == self.multigrid_mesh(),
                "the multigrid's mesh"
            );
            let size = 1u32 << self.grid.levels;
            self.solver
                .update_mesh(&self.mg_mesh, size, change, &self.system);
            self.compliance_solver
                .update_mesh(&self.mg_mesh, size, change, &self.system);
        } else {
            self.solver.invalidate_pattern();
            self.compliance_solver.invalidate_pattern();
        }
        let n = self.system.n;
        // every entry is written before it is read (`fill_rhs`)
        self.rhs.resize(n, 0.0);
        self.sol.resize(n, 0.0);
    }

    /// Each block's first write in [`Simulation::forces_and_assemble`]'s order (elements
    /// ascending — the free ones are a subsequence, and the others write nothing — each one's
    /// hanging blocks, then its corner pairs a ≤ b, (a, b) before (b, a)): that write stores,
    /// so that an assembly need not clear 7 MB of values first on the 1 mm brain. The same sums
    /// in the same order: 0 + g, or cm·m + g on a diagonal, then the others added.
    fn mark_first_writes(&mut self) {
        let mut written = vec![false; self.system.pattern().slots()];
        let mut fresh = |base: u32| {
            let s = base as usize / crate::solver::BLOCK_VALUES;
            !std::mem::replace(&mut written[s], true)
        };
        self.first_write = vec![0; self.grid.elements.len()];
        for e in 0..self.grid.elements.len() {
            for hb in &mut self.hanging_blocks[e] {
                hb.first = fresh(hb.base);
                hb.first_t = hb.a != hb.b && fresh(hb.base_t);
            }
            let blk = &self.blocks[e];
            let col = Self::column_starts(&self.eq, &self.system, &self.grid.elements[e].nodes);
            let mut bits = 0u64;
            for a in 0..8 {
                for b in a..8 {
                    if blk[a * 8 + b] == NONE {
                        continue;
                    }
                    if fresh(col[b] + blk[a * 8 + b]) {
                        bits |= 1 << (a * 8 + b);
                    }
                    if a != b && fresh(col[a] + blk[b * 8 + a]) {
                        bits |= 1 << (b * 8 + a);
                    }
                }
            }
            self.first_write[e] = bits;
        }
        // holes and spare room in the pattern's slots are no block's
        let p = self.system.pattern();
        self.first_writes =
            (0..p.count()).all(|b| written[p.start(b)..p.end(b)].iter().all(|&w| w));
    }

    /// [`Self::mark_first_writes`] again where a topology change reached (no node hangs): each
    /// block (a, b) is written once by each element that has both corners' nodes, so its
    /// first write is the lowest such element's. An element's can change only where one
    /// sharing a node with it came, went or was renumbered: the elements that hold a node of
    /// a `reached` one, and those at the lattice points of the renumbered `cells` (where the
    /// removed ones were).
    fn first_writes_near(&mut self, reached: &[u32], cells: &[usize]) {
        let grid = &self.grid;
        let none = rustc_hash::FxHashSet::default();
        // node → the elements that have it, ascending (each found once)
        let mut holders: rustc_hash::FxHashMap<u32, Vec<u32>> = Default::default();
        let hold = |holders: &mut rustc_hash::FxHashMap<u32, Vec<u32>>, n: u32| {
            holders
                .entry(n)
                .or_insert_with(|| grid.node_members(n).into_iter().map(|m| m.0).collect());
        };
        let mut near: Vec<u32> = Vec::new();
        for &e in reached {
            for &n in &grid.elements[e as usize].nodes {
                hold(&mut holders, n);
                near.extend(&holders[&n]);
            }
        }
        for p in grid.points_of_cells(cells) {
            near.extend(grid.members_at(p, &none).into_iter().map(|m| m.0));
        }
        near.sort_unstable();
        near.dedup();
        for &e in &near {
            for &n in &grid.elements[e as usize].nodes {
                hold(&mut holders, n);
            }
        }
        let mut bits = Vec::with_capacity(near.len());
        let mut lower: Vec<u32> = Vec::with_capacity(32);
        for &e in &near {
            let el = &grid.elements[e as usize];
            // the lower-numbered elements sharing a node with e, and which of e's corners each has
            lower.clear();
            for n in &el.nodes {
                lower.extend(holders[n].iter().take_while(|&&f| f < e));
            }
            lower.sort_unstable();
            lower.dedup();
            // covered[a]: the corners b such that a lower element has both a's and b's nodes
            let mut covered = [0u8; 8];
            for &f in &lower {
                let fn_ = &grid.elements[f as usize].nodes;
                let mask = (0..8).fold(0u8, |m, b| m | ((fn_.contains(&el.nodes[b]) as u8) << b));
                for (a, c) in covered.iter_mut().enumerate() {
                    if mask >> a & 1 == 1 {
                        *c |= mask;
                    }
                }
            }
            let blk = &self.blocks[e as usize];
            let mut b64 = 0u64;
            for a in 0..8 {
                for b in 0..8 {
                    if blk[a * 8 + b] != NONE && covered[a] >> b & 1 == 0 {
                        b64 |= 1 << (a * 8 + b);
                    }
                }
            }
            bits.push(b64);
        }
        self.first_writes_redone = near.len();
        for (&e, b) in near.iter().zip(bits) {
            self.first_write[e as usize] = b;
        }
    }

    /// The elements over the unknowns, as the multigrid coarsens them ([`crate::mg`]).
    pub fn multigrid_mesh(&self) -> crate::mg::Mesh {
        crate::mg::Mesh {
            elements: self
                .grid
                .elements
                .iter()
                .map(|el| crate::mg::MeshElement {
                    origin: el.origin,
                    size: 1 << el.level,
                    nodes: el.nodes,
                })
                .collect(),
            lattice: self.grid.node_corner.clone(),
            unknown: self.eq.clone(),
            unknowns: self.system.blocks(),
            // a hanging node's masters couple past its element
            conforming: self.hang.is_empty(),
        }
    }

    /// Remove fine voxels (cutting): update the branched grid (paper §2.1 cases), carry the
    /// mechanical state over to the new or duplicated nodes, and redo the symbolic solver work
    /// only if the topology changed.
    pub fn remove_voxels(&mut self, voxels: &[u32]) -> crate::topology::TopologyUpdate {
        let upd = self.grid.remove_voxels(voxels);
        if upd.removed_voxels > 0 || !upd.severed.is_empty() {
            self.carry_over(&upd);
        }
        upd
    }

    /// Sever faces between fine voxels (cutting in `separate` mode): the grid update, the state
    /// carried over as for a removal; returns the update and the faces newly severed.
    pub fn sever_faces(&mut self, faces: &[u64]) -> (crate::topology::TopologyUpdate, usize) {
        let (upd, severed) = self.grid.sever_faces(faces);
        if severed > 0 {
            self.carry_over(&upd);
        }
        (upd, severed)
    }

    /// Refine coarse cells (cell indices) to `refine_to` where a cut is about to pass
    /// ([`BranchedGrid::refine_cells`]): the new nodes take the state of the coarse element they
    /// lie in (trilinear), so the refined body starts exactly where the coarse one was.
    pub fn refine_cells(
        &mut self,
        cells: &std::collections::BTreeSet<usize>,
        refine_to: u32,
    ) -> crate::topology::TopologyUpdate {
        let upd = self.grid.refine_cells(cells, refine_to);
        if upd.cells_refined > 0 {
            self.carry_over(&upd);
        }
        upd
    }

    /// After a grid update: every new or duplicated node takes its source's state, every element
    /// its source's rotation; masses and rotation points again where the matrices changed; the
    /// pattern again if the topology changed. Only what the update lists is visited
    /// (`node_inherits`, `element_inherits`, `changed_elements`, `changed_cells`): numbering is
    /// stable, so everything else keeps its place and its values.
    fn carry_over(&mut self, upd: &crate::topology::TopologyUpdate) {
        self.assembled = None;
        let (nn, ne) = (self.grid.nodes(), self.grid.elements.len());
        if upd.topology_changed {
            let (x_old, v_old, fixed_old) = if upd.interpolated.is_empty() {
                (Vec::new(), Vec::new(), Vec::new())
            } else {
                (self.x.clone(), self.v.clone(), self.fixed.clone())
            };
            let ni = &upd.node_inherits;
            let zero = Vector3::zeros();
            inherit(&mut self.x, ni, nn, zero);
            inherit(&mut self.v, ni, nn, zero);
            inherit(&mut self.f_ext, ni, nn, zero);
            inherit(&mut self.fixed, ni, nn, false);
            let id = UnitQuaternion::identity();
            inherit(&mut self.rotations, &upd.element_inherits, ne, id);
            // a node's rest is its lattice point's: only the renumbered and new ones differ
            self.rest.resize(nn, zero);
            self.force.resize(nn, zero);
            for &(n, _) in ni {
                self.rest[n as usize] = self.grid.node_rest(n as usize);
                self.force[n as usize] = zero;
            }
            debug_assert!((0..nn).all(|n| self.rest[n] == self.grid.node_rest(n)));
            for (n, old, w) in &upd.interpolated {
                let (mut x, mut v) = (Vector3::zeros(), Vector3::zeros());
                let mut held = true;
                for a in 0..8 {
                    x += x_old[old[a] as usize] * w[a];
                    v += v_old[old[a] as usize] * w[a];
                    held &= w[a].abs() < 1e-12 || fixed_old[old[a] as usize];
                }
                let n = *n as usize;
                self.x[n] = x;
                self.v[n] = v;
                self.f_ext[n] = Vector3::zeros();
                // a new node is held where every node it is interpolated from is
                self.fixed[n] = held;
            }
        }
        self.update_mass(upd);
        // where each element's rotation is taken follows it; changed matrices, a new point
        inherit(
            &mut self.rotation_point,
            &upd.element_inherits,
            ne,
            [0.5; 3],
        );
        for &e in &upd.changed_elements {
            self.rotation_point[e as usize] = self.grid.elements[e as usize].matrices.mass_centre();
        }
        debug_assert!(
            (0..ne).all(|e| self.rotation_point[e] == self.grid.elements[e].matrices.mass_centre()),
            "the rotation points after an update"
        );
        if upd.topology_changed && !self.update_pattern(upd) {
            self.build_pattern();
        }
    }

    /// The lumped mass after a grid update: recomputed at the nodes the update reached (the
    /// corners of its changed cells, the changed and the moved elements' nodes, the renumbered
    /// and new nodes), each summed in element order as [`lumped_mass`] does (the same bits). Where
    /// nodes hang (their mass goes to masters elsewhere), all of it again.
    fn update_mass(&mut self, upd: &crate::topology::TopologyUpdate) {
        if !self.grid.hanging.is_empty() || !self.hang.is_empty() || upd.cells_refined > 0 {
            self.mass = lumped_mass(&self.grid);
            return;
        }
        let grid = &self.grid;
        let mut at: rustc_hash::FxHashSet<u32> = upd.node_inherits.iter().map(|m| m.0).collect();
        // a moved element's nodes too: their sums' order changed (the same bits as a fresh sum)
        let moved = upd.element_inherits.iter().map(|m| &m.0);
        for &e in upd.changed_elements.iter().chain(moved) {
            at.extend(grid.elements[e as usize].nodes);
        }
        // the changed cells' lattice points: where the removed elements' nodes are
        let none = rustc_hash::FxHashSet::default();
        for p in grid.points_of_cells(&upd.changed_cells) {
            for (e, a) in grid.members_at(p, &none) {
                at.insert(grid.elements[e as usize].nodes[a]);
            }
        }
        self.mass.resize(grid.nodes(), 0.0);
        for n in at {
            self.mass[n as usize] = grid.node_members(n).iter().fold(0.0, |m, &(e, a)| {
                m + grid.elements[e as usize].matrices.lumped()[a]
            });
        }
        debug_assert_eq!(
            self.mass,
            lumped_mass(&self.grid),
            "the lumped mass after an update"
        );
    }

    /// Element rotations from the current positions (warm-started).
    fn update_rotations(&mut self, which: Elements) {
        for e in 0..self.grid.elements.len() {
            if !which.visits(e, &self.free_elements) {
                continue;
            }
            let el = &self.grid.elements[e];
            let h = self.grid.element_size(e);
            let xs: [Vector3<f64>; 8] = std::array::from_fn(|a| self.x[el.nodes[a] as usize]);
            let f = hex::deformation_gradient_at(&xs, self.rotation_point[e], h);
            rotation::extract(&f, &mut self.rotations[e], self.rotation_iterations);
        }
    }

    /// The system's diagonal += `cm` · the lumped mass of each free node.
    fn add_mass(&mut self, cm: f64) {
        for n in 0..self.eq.len() {
            let e = self.eq[n];
            if e != NONE {
                for c in 0..3 {
                    self.system.values[self.system.diag[3 * e as usize + c]] += cm * self.mass[n];
                }
            }
        }
    }

    /// Corotational elastic forces into `self.force`, and (if `ck` or `cm` ≠ 0) the system matrix
    /// `cm·M + ck·Σ R K Rᵀ` over the free dofs.
    fn forces_and_assemble(&mut self, cm: f64, ck: f64, which: Elements, k_read: KRead) {
        for f in &mut self.force {
            *f = Vector3::zeros();
        }
        let assemble = ck != 0.0 || cm != 0.0;
        // each block's first write stores (`mark_first_writes`), unless some block has none
        let stores = assemble && self.first_writes;
        if assemble {
            self.assembled = None;
            if stores {
                self.block_mass.clear();
                self.block_mass.resize(self.system.blocks(), 0.0);
                for (n, &e) in self.eq.iter().enumerate() {
                    if e != NONE {
                        self.block_mass[e as usize] = cm * self.mass[n];
                    }
                }
            } else {
                self.system.values.fill(0.0);
                self.add_mass(cm);
            }
        }
        let mut energy = 0.0;
        // an element's rotated blocks (`rotated_upper`), written whole for each element
        let mut rotated_blocks = [Matrix3::zeros(); 36];
        for e in 0..self.grid.elements.len() {
            if !which.visits(e, &self.free_elements) {
                continue;
            }
            let el = &self.grid.elements[e];
            let r = self.rotations[e].to_rotation_matrix().into_inner();
            let rt = r.transpose();
            let k: &Mat24 = &el.matrices.k;
            // the rotation's tangent below reads the whole K: that path keeps it
            let upper = (k_read == KRead::Single && !self.consistent_tangent)
                .then(|| self.upper.get(e, &el.matrices));
            let x0 = self.x[el.nodes[0] as usize];
            let r0 = self.rest[el.nodes[0] as usize];
            let mut u = SMatrix::<f64, 24, 1>::zeros();
            for a in 0..8 {
                let n = el.nodes[a] as usize;
                let d = rt * (self.x[n] - x0) - (self.rest[n] - r0);
                u.fixed_rows_mut::<3>(3 * a).copy_from(&d);
            }
            let fl = match upper {
                Some(kb) => upper_times(kb, &u),
                None => k * u,
            };
            energy += 0.5 * u.dot(&fl);
            for a in 0..8 {
                let n = el.nodes[a] as usize;
                self.force[n] -= r * fl.fixed_rows::<3>(3 * a);
            }
            if !assemble {
                continue;
            }
            // the rotation's part of the tangent, only where asked (an 8 × 8 of zeros otherwise:
            // 4.6 kB cleared per element, 22 MB an assembly on the 1 mm brain)
            let extra = if self.consistent_tangent {
                Some(rotation_tangent(
                    &r,
                    k,
                    &fl,
                    &u,
                    &self.x,
                    &self.rest,
                    &el.nodes,
                    self.rotation_point[e],
                    self.grid.element_size(e),
                ))
            } else {
                None
            };
            let rkr = |a: usize, b: usize| {
                debug_assert!(a <= b);
                let kab: Matrix3<f64> = match upper {
                    Some(kb) => upper_block(kb, a, b),
                    None => k.fixed_view::<3, 3>(3 * a, 3 * b).into_owned(),
                };
                let g = r * kab * rt;
                match &extra {
                    Some(x) => g + x[a][b],
                    None => g,
                }
            };
            // the single path: all 36 rotated blocks at once, scaled by ck
            let rotated = upper.map(|kb| {
                rotated_upper(&r, kb, ck, &mut rotated_blocks);
                &rotated_blocks
            });
            let block = |a: usize, b: usize| match rotated {
                Some(gs) => gs[upper_index(a, b)],
                None => rkr(a, b) * ck,
            };
            for hb in &self.hanging_blocks[e] {
                let (a, b) = (hb.a as usize, hb.b as usize);
                let g = match rotated {
                    Some(gs) => gs[upper_index(a, b)] * hb.w,
                    None => rkr(a, b) * (ck * hb.w),
                };
                let m = (stores && hb.diag != NONE).then(|| self.block_mass[hb.diag as usize]);
                let v = &mut self.system.values;
                add_block(v, hb.base as usize, &g, false, stores && hb.first, m);
                if a != b {
                    add_block(v, hb.base_t as usize, &g, true, stores && hb.first_t, m);
                }
            }
            let (blk, first) = (&self.blocks[e], self.first_write[e]);
            let col = Self::column_starts(&self.eq, &self.system, &el.nodes);
            let stored = |i: usize| stores && first & (1 << i) != 0;
            for a in 0..8 {
                for b in a..8 {
                    if blk[a * 8 + b] == NONE {
                        continue;
                    }
                    let base_ab = (col[b] + blk[a * 8 + b]) as usize;
                    let g = block(a, b);
                    let v = &mut self.system.values;
                    if a == b {
                        let m =
                            stores.then(|| self.block_mass[self.eq[el.nodes[a] as usize] as usize]);
                        add_block(v, base_ab, &g, false, stored(a * 8 + a), m);
                    } else {
                        add_block(v, base_ab, &g, false, stored(a * 8 + b), None);
                        let base_ba = (col[a] + blk[b * 8 + a]) as usize;
                        add_block(v, base_ba, &g, true, stored(b * 8 + a), None);
                    }
                }
            }
        }
        self.strain_energy = energy;
    }

    /// Add the contact springs `ck · k w_a w_b n nᵀ` to the assembled system.
    fn assemble_springs(&mut self, ck: f64) {
        for sp in &self.springs {
            let el = &self.grid.elements[sp.element as usize];
            let blk = &self.blocks[sp.element as usize];
            let nn = sp.normal * sp.normal.transpose() * (ck * sp.stiffness);
            if !self.hanging_blocks[sp.element as usize].is_empty() {
                // through hanging nodes: the spring's weights over the unknowns
                let mut eff: Vec<(u32, f64)> = Vec::with_capacity(16);
                for a in 0..8 {
                    for (m, w) in self.node_unknowns(el.nodes[a] as usize) {
                        match eff.iter_mut().find(|(k, _)| *k == m) {
                            Some(e) => e.1 += w * sp.weights[a],
                            None => eff.push((m, w * sp.weights[a])),
                        }
                    }
                }
                for &(i, wi) in &eff {
                    for &(j, wj) in &eff {
                        let s = self
                            .system
                            .slot(i, j)
                            .expect("the pattern holds the spring's");
                        let base = System::at(s, 0, 0);
                        for ci in 0..3 {
                            for cj in 0..3 {
                                self.system.values[base + 3 * ci + cj] += wi * wj * nn[(ci, cj)];
                            }
                        }
                    }
                }
                continue;
            }
            let col = Self::column_starts(&self.eq, &self.system, &el.nodes);
            for a in 0..8 {
                for b in 0..8 {
                    if blk[a * 8 + b] == NONE {
                        continue;
                    }
                    let base = col[b] + blk[a * 8 + b];
                    let w = sp.weights[a] * sp.weights[b];
                    for ci in 0..3 {
                        for cj in 0..3 {
                            self.system.values[base as usize + 3 * ci + cj] += w * nn[(ci, cj)];
                        }
                    }
                }
            }
        }
    }

    fn gravity_grid(&self) -> Vector3<f64> {
        self.frame.vector_to_grid(&self.params.gravity)
    }

    /// For every free dof: rhs = `rhs(mass, velocity, total force)` and the solver's initial guess
    /// `guess(mass, velocity)`; total force = elastic + external + gravity.
    fn fill_rhs(&mut self, rhs: impl Fn(f64, f64, f64) -> f64, guess: impl Fn(f64, f64) -> f64) {
        let g = self.gravity_grid();
        // forces on hanging nodes act on their masters (their mass is lumped there already)
        // (× 1.0 in a step: the same bits as without the scale)
        let ls = self.load_scale;
        for (h, list) in &self.hang {
            let f = self.force[*h as usize] + self.f_ext[*h as usize] * ls;
            for &(m, w) in list {
                self.gathered[m as usize] += f * w;
            }
        }
        for n in 0..self.eq.len() {
            let e = self.eq[n];
            if e == NONE {
                continue;
            }
            let mut f = self.force[n] + self.f_ext[n] * ls + g * self.mass[n] * ls;
            if !self.hang.is_empty() {
                f += self.gathered[e as usize];
                self.gathered[e as usize] = Vector3::zeros();
            }
            for c in 0..3 {
                let i = 3 * e as usize + c;
                self.rhs[i] = rhs(self.mass[n], self.v[n][c], f[c]);
                self.sol[i] = guess(self.mass[n], self.v[n][c]);
            }
        }
    }

    /// One implicit Euler step.
    pub fn step(&mut self) -> Result<StepStats, SimError> {
        let dt = self.params.dt;
        let (alpha, beta) = (self.params.rayleigh_mass, self.params.rayleigh_stiffness);
        let t0 = Instant::now();
        self.update_rotations(Elements::Free);
        self.forces_and_assemble(
            1.0 + dt * alpha,
            dt * beta + dt * dt,
            Elements::Free,
            self.step_k,
        );
        self.assemble_springs(dt * beta + dt * dt);
        // (M + dt C + dt² K) v⁺ = M v + dt f, solved from the guess v⁺ = v
        self.fill_rhs(|m, v, f| m * v + dt * f, |_, v| v);
        let t1 = Instant::now();
        let ss = self.solver.solve(&self.system, &self.rhs, &mut self.sol)?;
        // only once solved: the solver's multigrid is then prepared on this matrix as well
        self.assembled = Some((1.0 + dt * alpha, dt * beta + dt * dt, self.springs.clone()));
        let t2 = Instant::now();
        for n in 0..self.eq.len() {
            let e = self.eq[n];
            if e == NONE {
                continue;
            }
            let i = 3 * e as usize;
            let vn = Vector3::new(self.sol[i], self.sol[i + 1], self.sol[i + 2]);
            self.v[n] = vn;
            self.x[n] += vn * dt;
        }
        self.follow_masters();
        self.steps += 1;
        if !self.x.iter().all(|p| p.iter().all(|c| c.is_finite())) {
            return Err(SimError::NonFinite { step: self.steps });
        }
        let t3 = Instant::now();
        Ok(StepStats {
            fem: (t1 - t0).as_secs_f64(),
            solve: (t2 - t1).as_secs_f64(),
            integrate: (t3 - t2).as_secs_f64(),
            solve_stats: ss,
        })
    }

    /// `n` steps of dt/n counted as one (a failed step's retry): the contact springs and
    /// external forces as they are.
    pub fn step_split(&mut self, n: u32) -> Result<StepStats, SimError> {
        let (dt, steps) = (self.params.dt, self.steps);
        self.params.dt = dt / n as f64;
        let mut total = StepStats::default();
        let mut result = Ok(());
        for _ in 0..n.max(1) {
            match self.step() {
                Ok(st) => {
                    total.fem += st.fem;
                    total.solve += st.solve;
                    total.integrate += st.integrate;
                    total.solve_stats.iterations += st.solve_stats.iterations;
                    total.solve_stats.refactored |= st.solve_stats.refactored;
                    total.solve_stats.residual = st.solve_stats.residual;
                }
                Err(e) => {
                    result = Err(e);
                    break;
                }
            }
        }
        self.params.dt = dt;
        self.steps = steps + 1;
        result.map(|_| total)
    }

    /// The step solver's multigrid dofs per level, finest first (empty unless
    /// [`Method::PcgMultigrid`] has solved).
    pub fn multigrid_levels(&self) -> Vec<usize> {
        self.solver.multigrid_levels(self.system.n)
    }

    pub fn solver_method(&self) -> Method {
        self.solver.method
    }
    pub fn solver_tolerance(&self) -> f64 {
        self.solver.tolerance
    }
    pub fn solver_iterations(&self) -> usize {
        self.solver.max_iterations
    }

    /// Change the step's linear solver (its factor is refreshed).
    pub fn set_solver(&mut self, method: Method, tolerance: f64, max_iterations: usize) {
        let was = self.solver.method;
        if method != was {
            self.solver.refresh();
        }
        self.solver.method = method;
        self.solver.coarsest_blocks = self.params.multigrid_coarsest;
        if (method == Method::PcgMultigrid) != (was == Method::PcgMultigrid) {
            self.compliance_solver = compliance_solver(method);
            self.compliance_solver.coarsest_blocks = self.params.multigrid_coarsest;
            self.build_pattern();
        }
        self.solver.tolerance = tolerance;
        self.solver.max_iterations = max_iterations;
    }

    /// Refactorise at the next solve (what a resumed body does: the preconditioning factor of
    /// the PCG method is not part of the state, and a different one moves the result within the
    /// solver's tolerance).
    pub fn refresh_solver(&mut self) {
        self.solver.refresh();
    }

    /// Each element's rotation (the corotational frames), in element order.
    pub fn rotations(&self) -> &[UnitQuaternion<f64>] {
        &self.rotations
    }

    /// Set the whole state (a resumed checkpoint: one entry per node, per element).
    pub fn set_state(
        &mut self,
        x: Vec<Vector3<f64>>,
        v: Vec<Vector3<f64>>,
        rotations: Vec<UnitQuaternion<f64>>,
        steps: u64,
    ) {
        self.assembled = None;
        assert!(x.len() == self.x.len() && v.len() == self.v.len());
        assert_eq!(rotations.len(), self.rotations.len());
        self.x = x;
        self.v = v;
        self.rotations = rotations;
        self.steps = steps;
        self.solver.refresh();
    }

    /// The state a step changes, to roll a failed one back to.
    pub fn motion(&self) -> Motion {
        Motion {
            x: self.x.clone(),
            v: self.v.clone(),
            rotations: self.rotations.clone(),
            f_ext: self.f_ext.clone(),
            springs: self.springs.clone(),
            steps: self.steps,
        }
    }

    /// Back to `m` (taken on this grid); the next solve refactorises (the factor may hold the
    /// failed step's values).
    pub fn restore(&mut self, m: &Motion) {
        self.assembled = None;
        self.x.clone_from(&m.x);
        self.v.clone_from(&m.v);
        self.rotations.clone_from(&m.rotations);
        self.f_ext.clone_from(&m.f_ext);
        self.springs.clone_from(&m.springs);
        self.steps = m.steps;
        self.solver.refresh();
    }

    /// Whether `m` was taken on a grid numbered as this one is (its nodes and elements).
    pub fn fits(&self, m: &Motion) -> bool {
        m.x.len() == self.x.len()
            && m.v.len() == self.v.len()
            && m.rotations.len() == self.rotations.len()
            && m.f_ext.len() == self.f_ext.len()
    }

    /// The grid and the state, to undo the grid update that comes next.
    pub fn structure(&self) -> Structure {
        Structure {
            grid: self.grid.clone(),
            rest: self.rest.clone(),
            fixed: self.fixed.clone(),
            mass: self.mass.clone(),
            motion: self.motion(),
            eq: self.eq.clone(),
            dof_node: self.dof_node.clone(),
            rows: self.system.columns(),
        }
    }

    /// Back to a [`Structure`]: the grid, its numbering and pattern, and the state, as they were
    /// (the step count stays: an undo does not take time back).
    pub fn restore_structure(&mut self, s: Structure) {
        self.assembled = None;
        let steps = self.steps;
        self.grid = s.grid;
        self.rest = s.rest;
        self.fixed = s.fixed;
        self.mass = s.mass;
        self.force = vec![Vector3::zeros(); self.grid.nodes()];
        (self.eq, self.dof_node) = (s.eq, s.dof_node);
        self.pattern_from_numbers(Some(s.rows));
        self.restore(&s.motion);
        self.steps = steps;
    }

    /// Elements whose deformation gradient where their rotation is taken (their mass centre)
    /// has det F ≤ 0 (inverted or flat).
    pub fn inverted_elements(&self) -> usize {
        // an element no free unknown moves through stays where it rests (all its corners held)
        (0..self.grid.elements.len())
            .filter(|&e| self.free_elements[e])
            .filter(|&e| {
                let el = &self.grid.elements[e];
                let xs: [Vector3<f64>; 8] = std::array::from_fn(|a| self.x[el.nodes[a] as usize]);
                let at = self.rotation_point[e];
                !(hex::deformation_gradient_at(&xs, at, self.grid.element_size(e)).determinant()
                    > 0.0)
            })
            .count()
    }

    /// Whether the step from `before` to now is one to accept: a finite state, a kinetic energy
    /// that did not jump, not many more inverted elements. `inverted_before` is the count at
    /// `before` (the caller keeps it from the last accepted step).
    pub fn check_step(
        &self,
        before: &Motion,
        inverted_before: usize,
        limits: &StepLimits,
    ) -> Result<usize, Rejected> {
        let finite = |v: &[Vector3<f64>]| v.iter().all(|p| p.iter().all(|c| c.is_finite()));
        if !finite(&self.x) || !finite(&self.v) {
            return Err(Rejected::NonFinite);
        }
        let ke = |v: &[Vector3<f64>]| -> f64 {
            v.iter()
                .zip(&self.mass)
                .map(|(v, m)| 0.5 * m * v.norm_squared())
                .sum()
        };
        let (k0, k1) = (ke(&before.v), ke(&self.v));
        let floor = 0.5 * self.mass.iter().sum::<f64>() * limits.speed * limits.speed;
        let bound = limits.energy_growth * k0.max(floor);
        if k1 > bound {
            return Err(Rejected::Energy {
                before: k0,
                after: k1,
                bound,
            });
        }
        let inv = self.inverted_elements();
        let more = ((limits.inverted_share * self.grid.elements.len() as f64) as usize).max(1);
        if inv > inverted_before + more {
            return Err(Rejected::Inverted {
                before: inverted_before,
                after: inv,
                bound: more,
            });
        }
        Ok(inv)
    }

    /// The out-of-balance force at the current positions over the free dofs (elastic + the
    /// applied share of gravity and `f_ext`), left in `rhs` with the system assembled at these
    /// positions (the next Newton step's matrix); its Euclidean norm, N.
    fn residual(&mut self) -> f64 {
        self.update_rotations(Elements::All);
        self.forces_and_assemble(0.0, 1.0, Elements::All, KRead::Double);
        self.assemble_springs(1.0);
        self.fill_rhs(|_, _, f| f, |_, _| 0.0);
        self.rhs.iter().map(|r| r * r).sum::<f64>().sqrt()
    }

    /// The total potential energy at the current positions, after [`residual`](Self::residual):
    /// the corotational strain energy less the work of the applied share of gravity and `f_ext`
    /// (the static solve's merit function: the corotational forces are, to first order, its
    /// negative gradient; the out-of-balance force is not a descent measure along the
    /// corotational step, which lacks the geometric stiffness: on a bending bar it grows
    /// quadratically along the very step that solves it), J.
    fn potential(&self) -> f64 {
        let g = self.gravity_grid();
        let mut work = 0.0;
        for n in 0..self.x.len() {
            if self.fixed[n] {
                continue;
            }
            let u = self.x[n] - self.rest[n];
            work += (self.f_ext[n] + g * self.mass[n]).dot(&u);
        }
        self.strain_energy - self.load_scale * work
    }

    /// |gravity + f_ext| over the free dofs at full load, N (the residual's yardstick).
    fn load_norm(&mut self) -> f64 {
        let (x, ls) = (self.x.clone(), self.load_scale);
        // the load alone: the elastic forces at rest are zero
        self.x.clone_from(&self.rest);
        self.load_scale = 1.0;
        let n = self.residual();
        self.x = x;
        self.load_scale = ls;
        n
    }

    /// Static equilibrium under gravity and `f_ext`: Newton-like iterations on the corotational
    /// stiffness K_R = Σ R K Rᵀ (the first is the linear solution), each step cut back by a
    /// backtracking line search until the out-of-balance force falls (without it soft tissue —
    /// E of a few kPa, large rotations under its own weight — makes the plain iteration run
    /// away); where that stalls, the load is applied in steps (continuation: 1/4, 2/4, … then
    /// finer), each converged before the next; where even that stalls, the body is let settle
    /// by dynamic relaxation first ([`Self::solve_static_relaxed`]). Converged: the residual
    /// below 1e-9 of the load
    /// (or the step below 1e-12 of a cell). Otherwise an error with the residual reached, and
    /// the positions are those before the solve: never a silent wrong answer.
    pub fn solve_static(&mut self, max_iterations: usize) -> Result<StaticSolve, SimError> {
        self.rotation_iterations = 200;
        // the warped stiffness first (it converges where large rotations dominate, e.g. a
        // bent arm); where it cannot — soft tissue hanging under its own weight, whose tension
        // stiffens bending modes far beyond their own stiffness — the consistent tangent
        let mut r = self.solve_static_steps(max_iterations);
        if r.is_err() {
            self.consistent_tangent = true;
            r = self.solve_static_steps(max_iterations);
            self.consistent_tangent = false;
        }
        if r.is_err() {
            r = self.solve_static_relaxed(max_iterations, 100 * max_iterations.max(1));
        }
        self.rotation_iterations = 30;
        r
    }

    /// Dynamic relaxation (Otter 1966) with kinetic damping (Cundall 1976) where the
    /// Newton-like iterations stall — a soft body that collapses under its own weight (the 8 cm
    /// sphere at 500 Pa sags by a third of its height; its tangent is near-singular or
    /// indefinite along the way): the scene's own implicit steps from rest, every velocity
    /// zeroed at each peak of the kinetic energy (the body settles as it would, without
    /// ringing), until the out-of-balance force is small enough for the iterations to finish
    /// from there (tried at 1e-3 of the load, then at each tenth less). At most `max_steps`
    /// steps; on failure the positions and velocities are those before it.
    fn solve_static_relaxed(
        &mut self,
        max_iterations: usize,
        max_steps: usize,
    ) -> Result<StaticSolve, SimError> {
        let (x0, v0, steps0) = (self.x.clone(), self.v.clone(), self.steps);
        let load = self.load_norm();
        self.load_scale = 1.0;
        let step_k = std::mem::replace(&mut self.step_k, KRead::Double);
        self.v.iter_mut().for_each(|v| *v = Vector3::zeros());
        let (mut ke_last, mut try_at, mut r) = (0.0, 1e-3, f64::NAN);
        let mut result = None;
        for k in 1..=max_steps {
            if let Err(e) = self.step() {
                result = Some(Err(e));
                break;
            }
            let ke = self.kinetic_energy();
            if ke < ke_last {
                self.v.iter_mut().for_each(|v| *v = Vector3::zeros());
                ke_last = 0.0;
            } else {
                ke_last = ke;
            }
            if !k.is_multiple_of(10) {
                continue;
            }
            r = self.residual() / load;
            if std::env::var_os("INCISE_DEBUG_STATIC").is_some() {
                eprintln!("relaxation step {k}: r {r:.3e} kinetic {ke:.3e} J");
            }
            if r > try_at {
                continue;
            }
            let xr = self.x.clone();
            for consistent in [false, true] {
                self.consistent_tangent = consistent;
                let polished = self.newton_static(max_iterations, load);
                self.consistent_tangent = false;
                if let Ok((iterations, residual)) = polished {
                    result = Some(Ok(StaticSolve {
                        iterations,
                        load_steps: 1,
                        residual,
                        relaxation_steps: k,
                    }));
                    break;
                }
                self.x.clone_from(&xr);
                self.follow_masters();
            }
            if result.is_some() {
                break;
            }
            try_at *= 0.1;
        }
        self.steps = steps0;
        self.v = v0;
        self.step_k = step_k;
        let result = result.unwrap_or(Err(SimError::StaticNoConvergence {
            iterations: max_steps,
            residual: r,
        }));
        if result.is_err() {
            self.x = x0;
            self.follow_masters();
        }
        result
    }

    fn solve_static_steps(&mut self, max_iterations: usize) -> Result<StaticSolve, SimError> {
        let start = self.x.clone();
        let load = self.load_norm();
        let mut last_err = None;
        for pieces in [1usize, 4, 16, 64] {
            self.x.clone_from(&start);
            self.follow_masters();
            let mut total = StaticSolve {
                iterations: 0,
                load_steps: pieces,
                residual: 0.0,
                relaxation_steps: 0,
            };
            let mut ok = true;
            for k in 1..=pieces {
                self.load_scale = k as f64 / pieces as f64;
                match self.newton_static(max_iterations, load) {
                    Ok((it, r)) => {
                        total.iterations += it;
                        total.residual = r;
                    }
                    Err(e) => {
                        last_err = Some(e);
                        ok = false;
                        break;
                    }
                }
            }
            self.load_scale = 1.0;
            if ok {
                return Ok(total);
            }
        }
        self.x = start;
        self.follow_masters();
        Err(last_err.unwrap_or(SimError::StaticNoConvergence {
            iterations: max_iterations,
            residual: f64::NAN,
        }))
    }

    /// Iterate to equilibrium at the current load share: (iterations, relative residual).
    fn newton_static(
        &mut self,
        max_iterations: usize,
        load: f64,
    ) -> Result<(usize, f64), SimError> {
        // the multigrid scenes (too fine to factorise) solve Newton's systems with it, tightly
        let mut lin = if self.solver.method == Method::PcgMultigrid {
            let mut l = LinearSolver::new(Method::PcgMultigrid, 1e-10, 2000, 0);
            l.coarsest_blocks = self.params.multigrid_coarsest;
            l.set_mesh(self.multigrid_mesh(), 1 << self.grid.levels);
            l
        } else {
            LinearSolver::new(Method::Direct, 0.0, 0, 0)
        };
        let scale = self.grid.cell_size.iter().cloned().fold(0.0, f64::max);
        let mut r = self.residual();
        // a load of zero (prescribed displacements only): the first residual is the yardstick
        let yardstick = if load > 0.0 {
            load
        } else {
            r.max(f64::MIN_POSITIVE)
        };
        let mut xk = self.x.clone();
        let mut d = vec![Vector3::zeros(); self.x.len()];
        let mut recent: Vec<f64> = Vec::with_capacity(5);
        for it in 1..=max_iterations {
            if r <= 1e-9 * yardstick {
                return Ok((it - 1, r / yardstick));
            }
            if let Err(e) = lin.solve(&self.system, &self.rhs, &mut self.sol) {
                // the consistent tangent of a compressed body can be indefinite: this
                // iteration on the warped stiffness (positive definite where the body is held)
                if !self.consistent_tangent {
                    return Err(e);
                }
                self.consistent_tangent = false;
                self.residual();
                self.consistent_tangent = true;
                lin.solve(&self.system, &self.rhs, &mut self.sol)?;
            }
            let mut dmax: f64 = 0.0;
            for n in 0..self.eq.len() {
                let e = self.eq[n];
                d[n] = if e == NONE {
                    Vector3::zeros()
                } else {
                    let i = 3 * e as usize;
                    Vector3::new(self.sol[i], self.sol[i + 1], self.sol[i + 2])
                };
                dmax = dmax.max(d[n].amax());
            }
            xk.clone_from(&self.x);
            let pi_k = self.potential();
            // the step's directional derivative of the potential: −r·d
            let slope: f64 = -(0..self.sol.len())
                .map(|i| self.rhs[i] * self.sol[i])
                .sum::<f64>();
            let mut alpha = 1.0;
            if recent.len() == 5 {
                recent.remove(0);
            }
            recent.push(r);
            let accepted = loop {
                for n in 0..self.x.len() {
                    self.x[n] = xk[n] + d[n] * alpha;
                }
                self.follow_masters();
                let finite = self.x.iter().all(|p| p.iter().all(|c| c.is_finite()));
                let r_new = if finite {
                    self.residual()
                } else {
                    f64::INFINITY
                };
                let pi = if finite {
                    self.potential()
                } else {
                    f64::INFINITY
                };
                // sufficient decrease of the potential (Armijo) — or, where the potential's
                // changes are down to its round-off near the solution, of the residual
                let armijo = pi <= pi_k + 1e-4 * alpha * slope.min(0.0);
                // non-monotone (Grippo et al. 1986): against the largest of the last five
                // residuals, so that the iteration's own linear convergence is not cut short
                // by a merit its forces are not the exact gradient of
                let r_ref = recent.iter().copied().fold(r, f64::max);
                let smaller = r_new <= (1.0 - 1e-4 * alpha) * r_ref;
                if ((armijo || smaller) && r_new.is_finite()) || r_new <= 1e-9 * yardstick {
                    r = r_new;
                    break true;
                }
                alpha *= 0.5;
                if alpha < 1.0 / 64.0 {
                    break false;
                }
            };
            if std::env::var_os("INCISE_DEBUG_STATIC").is_some() {
                eprintln!(
                    "load {} it {it}: accepted {accepted} alpha {alpha} r {:.3e} dmax {dmax:.3e}",
                    self.load_scale,
                    r / yardstick
                );
            }
            if !accepted {
                self.x.clone_from(&xk);
                self.follow_masters();
                // no step lowers the potential any more: at its minimum, to round-off
                if r <= 1e-6 * yardstick {
                    self.residual();
                    return Ok((it, r / yardstick));
                }
                return Err(SimError::StaticNoConvergence {
                    iterations: it,
                    residual: r / yardstick,
                });
            }
            if alpha * dmax <= 1e-12 * scale {
                return Ok((it, r / yardstick));
            }
        }
        if r <= 1e-6 * yardstick {
            return Ok((max_iterations, r / yardstick));
        }
        Err(SimError::StaticNoConvergence {
            iterations: max_iterations,
            residual: r / yardstick,
        })
    }

    /// The tissue's compliance over a horizon T for each tool: for every six consecutive columns
    /// of `h` (length `dofs()` each, over the free dofs) the 6×6 Hᵀ A⁻¹ H, A = K + contact
    /// springs + M/T², which the contact model needs (T → ∞ is the static compliance; a finite
    /// T keeps parts that a cut set free well-posed).
    ///
    /// The direct method solves X = A⁻¹ H exactly and returns HᵀX. The multigrid CG stops at a
    /// relative residual R = H − A X̃; with E = X̃ − X the error and R = −A E,
    /// X̃ᵀH + HᵀX̃ − X̃ᵀAX̃ = HᵀX − EᵀAE and X̃ᵀAX̃ = X̃ᵀ(H − R), so
    ///   Hᵀ A⁻¹ H = HᵀX̃ + X̃ᵀR + EᵀAE:
    /// read in this variational form, the error left is quadratic in CG's (HᵀX̃ alone is off by
    /// XᵀR, linear), so CG can stop far sooner for the same 6×6. With the multigrid, right after
    /// a step, the step's matrix and hierarchy serve with a diagonal shift; otherwise this
    /// overwrites the assembled system (the next step rebuilds it).
    pub fn tool_compliances(
        &mut self,
        h: &[Vec<f64>],
        horizon: f64,
    ) -> Result<Vec<Matrix6<f64>>, SimError> {
        assert!(h.len().is_multiple_of(6));
        let mg = self.compliance_solver.method == Method::PcgMultigrid;
        // The step's matrix A = cm M + ck (K + springs) with M lumped (diagonal), so
        // ck (K + springs + M/T²) = A − s M, s = cm − ck/T²: the step's own matrix and V-cycle
        // serve, with a diagonal shift in CG's product (no assembly, load or hierarchy of the
        // compliance's own). A − s M ⪰ (1 − s/cm) A, so the step's V-cycle preconditions it
        // (the brain's dt = 10 ms, T = 25 ms: 1 − s/cm = 0.32).
        let shared = match &self.assembled {
            Some((cm, ck, springs))
                if mg && *springs == self.springs && self.solver.multigrid_ready() =>
            {
                Some((*cm, *ck))
            }
            _ => None,
        };
        match shared {
            Some((cm, ck)) => {
                let s = cm - ck / (horizon * horizon);
                let shift = &mut self.compliance_shift;
                shift.clear();
                shift.resize(self.system.blocks(), 0.0);
                for (n, &e) in self.eq.iter().enumerate() {
                    if e != NONE {
                        shift[e as usize] = s * self.mass[n];
                    }
                }
            }
            // not right after a step with the multigrid (the springs changed since, another
            // method): the compliance's own matrix (this clears `assembled`)
            None => {
                self.forces_and_assemble(
                    1.0 / (horizon * horizon),
                    1.0,
                    Elements::Free,
                    self.step_k,
                );
                self.assemble_springs(1.0);
            }
        }
        let n = self.system.n;
        let mut out = vec![Matrix6::zeros(); h.len() / 6];
        let most = crate::solver::MAX_COLS;
        if mg {
            // multigrid CG, up to MAX_COLS columns at once (interleaved), from the last call's
            // solution where it had as many (the contacts move little between steps): no
            // factorisation of the fine system
            let k = h.len();
            if self.compliance_guess.len() != n * k {
                self.compliance_guess = vec![0.0; n * k];
            }
            // the shared matrix is ck times the compliance's: so is its right-hand side
            let scale = shared.map_or(1.0, |(_, ck)| ck);
            for c0 in (0..k).step_by(most) {
                let kk = (k - c0).min(most);
                // the right-hand sides interleaved in a buffer kept between steps; the solution
                // in place of the guess (kept interleaved as it is solved)
                let mut rhs = std::mem::take(&mut self.compliance_rhs);
                rhs.resize(n * kk, 0.0);
                for c in 0..kk {
                    for (i, v) in h[c0 + c].iter().enumerate() {
                        rhs[i * kk + c] = scale * v;
                    }
                }
                let x = &mut self.compliance_guess[c0 * n..(c0 + kk) * n];
                let stop = crate::solver::Stop {
                    tolerance: self.compliance_solver.tolerance,
                    max_iterations: self.compliance_solver.max_iterations,
                };
                let solved = match shared {
                    Some(_) => self.solver.solve_cols_shifted(
                        (&self.system, &self.compliance_shift),
                        &rhs,
                        x,
                        kk,
                        stop,
                    ),
                    None => self.compliance_solver.solve_cols(&self.system, &rhs, x, kk),
                };
                self.compliance_rhs = rhs;
                if let Err(e) = solved {
                    // a failed CG leaves its last iterate in the guess: not one to start from
                    self.compliance_guess.clear();
                    return Err(e);
                }
                let r = match shared {
                    Some(_) => self.solver.last_residual(),
                    None => self.compliance_solver.last_residual(),
                };
                // HᵀX̃ + X̃ᵀR per tool, one pass over the interleaved vectors (R and H are
                // scale times the compliance's)
                let x = &self.compliance_guess[c0 * n..(c0 + kk) * n];
                for (t, f) in out[c0 / 6..(c0 + kk) / 6].iter_mut().enumerate() {
                    let mut acc = [[0.0; 6]; 6];
                    for i in 0..n {
                        let (xi, ri) = (&x[i * kk + 6 * t..][..6], &r[i * kk + 6 * t..][..6]);
                        for a in 0..6 {
                            let ha = h[c0 + 6 * t + a][i] * scale;
                            for b in 0..6 {
                                acc[a][b] += ha * xi[b] + xi[a] * ri[b];
                            }
                        }
                    }
                    *f = Matrix6::from_fn(|a, b| acc[a][b] / scale);
                }
            }
            return Ok(out);
        }
        self.compliance_solver.factor_only(&self.system)?;
        // all columns (six per tool) in multi-right-hand-side solves of up to MAX_COLS
        let mut packed: Vec<f64> = h.iter().flat_map(|c| c.iter().copied()).collect();
        debug_assert_eq!(packed.len(), n * h.len());
        for (k, chunk) in packed.chunks_mut(most * n.max(1)).enumerate() {
            let cols = (h.len() - most * k).min(most);
            self.compliance_solver.apply_factor(chunk, cols);
        }
        for (t, f) in out.iter_mut().enumerate() {
            *f = Matrix6::from_fn(|a, b| {
                h[6 * t + a]
                    .iter()
                    .zip(&packed[(6 * t + b) * n..(6 * t + b + 1) * n])
                    .map(|(p, q)| p * q)
                    .sum::<f64>()
            });
        }
        Ok(out)
    }

    /// Hanging nodes where their masters are: x_h = Σ w x_m, v_h = Σ w v_m.
    fn follow_masters(&mut self) {
        for (h, m) in &self.grid.hanging {
            if self.fixed[*h as usize] {
                continue;
            }
            let (mut x, mut v) = (Vector3::zeros(), Vector3::zeros());
            for &(k, w) in m {
                x += self.x[k as usize] * w;
                v += self.v[k as usize] * w;
            }
            self.x[*h as usize] = x;
            self.v[*h as usize] = v;
        }
    }

    /// The unknowns a node's motion is made of: (equation number, weight) — itself if free, its
    /// masters if it hangs, none if fixed.
    pub fn node_unknowns(&self, node: usize) -> impl Iterator<Item = (u32, f64)> + '_ {
        let own = (self.eq[node] != NONE).then_some((self.eq[node], 1.0));
        let hung = self
            .hang
            .binary_search_by_key(&(node as u32), |(h, _)| *h)
            .ok()
            .map(|i| self.hang[i].1.iter().copied())
            .into_iter()
            .flatten();
        own.into_iter().chain(hung)
    }

    /// Corotational elastic force on every node at the current positions (grid frame), N.
    pub fn elastic_forces(&mut self) -> Vec<Vector3<f64>> {
        self.update_rotations(Elements::All);
        self.forces_and_assemble(0.0, 0.0, Elements::All, KRead::Double);
        self.force.clone()
    }

    /// Displacement of node n (grid frame).
    pub fn displacement(&self, n: usize) -> Vector3<f64> {
        self.x[n] - self.rest[n]
    }

    pub fn max_displacement(&self) -> f64 {
        (0..self.x.len())
            .map(|n| self.displacement(n).norm())
            .fold(0.0, f64::max)
    }

    /// Displacement (world frame) at a world point, interpolated trilinearly in the element
    /// whose material contains the point.
    pub fn probe(&self, world: Vector3<f64>) -> Result<Vector3<f64>, SimError> {
        let outside = || SimError::ProbeOutside {
            x: world.x,
            y: world.y,
            z: world.z,
        };
        let q = self.frame.to_grid(&world);
        let mut p = [0usize; 3];
        for d in 0..3 {
            let f = q[d] / self.grid.voxel[d];
            if !(f >= 0.0 && f < self.grid.dims[d] as f64) {
                return Err(outside());
            }
            p[d] = f as usize;
        }
        let g = p[0] + self.grid.dims[0] * (p[1] + self.grid.dims[1] * p[2]);
        let e = self.grid.voxel_element[g];
        if e == NONE {
            return Err(outside());
        }
        let el = &self.grid.elements[e as usize];
        let l = self.grid.local_coords(e as usize, &q);
        let u: [f64; 3] = std::array::from_fn(|d| l[d].clamp(0.0, 1.0));
        let mut disp = Vector3::zeros();
        for a in 0..8 {
            disp += self.displacement(el.nodes[a] as usize) * hex::shape_value(a, u);
        }
        Ok(self.frame.vector_to_world(&disp))
    }

    /// Kinetic energy, J.
    pub fn kinetic_energy(&self) -> f64 {
        self.v
            .iter()
            .zip(&self.mass)
            .map(|(v, m)| 0.5 * m * v.norm_squared())
            .sum()
    }

    /// Current rotation of element e.
    pub fn rotation(&self, e: usize) -> Matrix3<f64> {
        self.rotations[e].to_rotation_matrix().into_inner()
    }
}

/// Row-sum lumped nodal masses of the condensed element mass matrices; a hanging node's mass
/// is lumped onto its masters by its weights (Σ M unchanged).
/// Which elements a force evaluation visits: all (a static solve's energy, the forces on held
/// nodes), or those a free unknown moves through ([`Simulation::free_elements`]: a step's, whose
/// other elements change neither a free dof's force nor the system).
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Elements {
    All,
    Free,
}

impl Elements {
    /// Whether it visits element `e` (`free`: the free elements' flags).
    #[inline]
    fn visits(self, e: usize, free: &[bool]) -> bool {
        match self {
            Elements::All => true,
            Elements::Free => free[e],
        }
    }
}

/// The contact model's compliance solver: a direct factorisation, or with the multigrid method
/// multigrid CG to a relative residual of 5·10⁻³, the 6×6 read in its variational form
/// ([`Simulation::tool_compliances`]: its error quadratic in CG's; the measurement below).
fn compliance_solver(method: Method) -> LinearSolver {
    match method {
        // 5·10⁻³: the contact model reads Hᵀ A⁻¹ H in the variational form, whose error is
        // quadratic in CG's (measured on the 1 mm brain's cut against a 10⁻¹⁰ solve, relative
        // to the 6×6: median / p90 / max 1.4·10⁻⁴ / 2.6·10⁻³ / 1.1·10⁻² at 1.22 CG iterations a
        // call; the linear form at 10⁻³ before: 1.3·10⁻³ / 3.1·10⁻³ / 1.2·10⁻² at 1.87)
        Method::PcgMultigrid => LinearSolver::new(Method::PcgMultigrid, 5e-3, 500, 0),
        _ => LinearSolver::new(Method::Direct, 0.0, 0, 0),
    }
}

/// Which K the element loop reads: K itself, or its upper blocks in single precision
/// ([`Condensed::upper_single`]) — the dynamic step's (and its compliance's, which is derived
/// from the step's matrix), bound by the element matrices' stream.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum KRead {
    Double,
    Single,
}

/// Each element's [`Condensed::upper_single`], in one array by element number: the step
/// reads them in that order, so the hardware prefetcher streams them (each element's
/// `Condensed` is its own allocation, reached through its `Arc`: a miss at every element).
/// Each entry keeps the `Arc` it was made from, so a replaced or renumbered element's (a cut's
/// re-condensation, a topology change) is made again when next read, and no entry is stale
/// (the kept `Arc` also keeps its address from being reused).
#[derive(Clone, Debug, Default)]
struct UpperCache {
    from: Vec<Option<Arc<crate::condense::Condensed>>>,
    blocks: Vec<UpperSingle>,
}

impl UpperCache {
    fn get(&mut self, e: usize, m: &Arc<crate::condense::Condensed>) -> &UpperSingle {
        if self.from.len() <= e {
            self.from.resize(e + 1, None);
            self.blocks.resize(e + 1, [[0.0; 9]; 36]);
        }
        if !self.from[e].as_ref().is_some_and(|f| Arc::ptr_eq(f, m)) {
            self.blocks[e] = m.upper_single();
            self.from[e] = Some(m.clone());
        }
        debug_assert!(
            self.blocks[e] == m.upper_single(),
            "element {e}: K changed in place"
        );
        &self.blocks[e]
    }
}

/// Block K_ab (a ≤ b) of an element's single-precision upper blocks, in double precision.
#[inline(always)]
fn upper_block(kb: &UpperSingle, a: usize, b: usize) -> Matrix3<f64> {
    let m = &kb[upper_index(a, b)];
    Matrix3::new(
        m[0] as f64,
        m[1] as f64,
        m[2] as f64,
        m[3] as f64,
        m[4] as f64,
        m[5] as f64,
        m[6] as f64,
        m[7] as f64,
        m[8] as f64,
    )
}

/// `out` = c · R K_ab Rᵀ for each of K's upper blocks (the blocks of the warped stiffness
/// Σ R K Rᵀ of the module doc), from its single-precision blocks: K_ab Rᵀ, then R times that.
#[inline(always)]
fn rotated_upper(r: &Matrix3<f64>, kb: &UpperSingle, c: f64, out: &mut [Matrix3<f64>; 36]) {
    let rr: [[f64; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)]));
    for (blk, o) in kb.iter().zip(out.iter_mut()) {
        let k: [f64; 9] = blk.map(f64::from);
        // t = K_ab Rᵀ: t_ij = Σ_m k_im r_jm
        let t: [[f64; 3]; 3] = std::array::from_fn(|i| {
            std::array::from_fn(|j| {
                k[3 * i] * rr[j][0] + k[3 * i + 1] * rr[j][1] + k[3 * i + 2] * rr[j][2]
            })
        });
        // g = c R t: g_ij = c Σ_m r_im t_mj
        let g =
            |i: usize, j: usize| c * (rr[i][0] * t[0][j] + rr[i][1] * t[1][j] + rr[i][2] * t[2][j]);
        *o = Matrix3::new(
            g(0, 0),
            g(0, 1),
            g(0, 2),
            g(1, 0),
            g(1, 1),
            g(1, 2),
            g(2, 0),
            g(2, 1),
            g(2, 2),
        );
    }
}

/// K u from K's upper blocks (K is symmetric: the blocks below the diagonal are the
/// transposes, K_ba = K_abᵀ).
fn upper_times(kb: &UpperSingle, u: &SMatrix<f64, 24, 1>) -> SMatrix<f64, 24, 1> {
    let ua: [Vector3<f64>; 8] = std::array::from_fn(|a| u.fixed_rows::<3>(3 * a).into_owned());
    let mut f = [Vector3::<f64>::zeros(); 8];
    for a in 0..8 {
        for b in a..8 {
            let kab = upper_block(kb, a, b);
            f[a] += kab * ua[b];
            if a != b {
                f[b] += kab.tr_mul(&ua[a]);
            }
        }
    }
    let mut out = SMatrix::<f64, 24, 1>::zeros();
    for a in 0..8 {
        out.fixed_rows_mut::<3>(3 * a).copy_from(&f[a]);
    }
    out
}

/// `values[base + 3i + j] += g(i, j)` (`transposed`: g(j, i)): one 3×3 block of a [`System`],
/// stored by rows, from a column-major `g`. `first`: the block's first write of an assembly,
/// which stores 0 + g, or `mass` + g on the diagonal where given — what clearing the values and
/// adding the mass before the elements gave, bit for bit.
#[inline(always)]
fn add_block(
    values: &mut [f64],
    base: usize,
    g: &Matrix3<f64>,
    transposed: bool,
    first: bool,
    mass: Option<f64>,
) {
    let v = &mut values[base..base + 9];
    for i in 0..3 {
        for j in 0..3 {
            let gij = if transposed { g[(j, i)] } else { g[(i, j)] };
            v[3 * i + j] = if first {
                let m = if i == j { mass.unwrap_or(0.0) } else { 0.0 };
                m + gij
            } else {
                v[3 * i + j] + gij
            };
        }
    }
}

/// `v` after a renumbering: each (after, source) of `list` takes the source's value (read
/// before any is written), every other item keeps its own; `len` items, `fill` for new ones
/// (each of which the list names).
fn inherit<T: Copy>(v: &mut Vec<T>, list: &[(u32, u32)], len: usize, fill: T) {
    let from: Vec<T> = list.iter().map(|&(_, s)| v[s as usize]).collect();
    v.resize(len, fill);
    for (&(a, _), x) in list.iter().zip(from) {
        v[a as usize] = x;
    }
}

fn lumped_mass(grid: &BranchedGrid) -> Vec<f64> {
    let mut mass = vec![0.0; grid.nodes()];
    for el in &grid.elements {
        for (a, row) in el.matrices.lumped().iter().enumerate() {
            mass[el.nodes[a] as usize] += row;
        }
    }
    for (h, masters) in &grid.hanging {
        let mh = std::mem::take(&mut mass[*h as usize]);
        for &(k, w) in masters {
            mass[k as usize] += w * mh;
        }
    }
    mass
}

/// The part of the corotational element's tangent stiffness that comes from its rotation
/// turning with the nodes, symmetrised, per corner pair (a, b) with a ≤ b (the lower pairs are
/// the transposes): what the warped stiffness R K Rᵀ leaves out, and what makes a soft body
/// under load converge (a hanging sheet's tension stiffens its bending modes by far more than
/// their own stiffness: without it the static iteration oscillates in them).
///
/// With f_a = −R m_a, m = K u, u_b = Rᵀ(x_b − x_0) − (X_b − X_0) = y_b − (X_b − X_0), and R the
/// rotation of the centre F = Σ_c x_c g_cᵀ = R S: dR = R [w]×, where (from Rᵀ dF − dFᵀ R =
/// [w]× S + S [w]× = [(tr S I − S) w]×) w = (tr S I − S)⁻¹ Σ_c [g_c]× Rᵀ dx_c. Then
///   −df_a = R K_ac Rᵀ dx_c − R ([m_a]× − Σ_b K_ab [y_b]×) w,
/// so the extra block is E_ac = −R C_a (tr S I − S)⁻¹ [g_c]× Rᵀ, C_a = [m_a]× − Σ_b K_ab [y_b]×.
/// E is not symmetric (the corotational force is not the exact gradient of its energy); its
/// symmetric part keeps the system a Cholesky factorisation can take.
#[allow(clippy::too_many_arguments)]
fn rotation_tangent(
    r: &Matrix3<f64>,
    k: &Mat24,
    m: &SMatrix<f64, 24, 1>,
    u: &SMatrix<f64, 24, 1>,
    x: &[Vector3<f64>],
    rest: &[Vector3<f64>],
    nodes: &[u32; 8],
    at: [f64; 3],
    h: [f64; 3],
) -> [[Matrix3<f64>; 8]; 8] {
    let rt = r.transpose();
    let xs: [Vector3<f64>; 8] = std::array::from_fn(|a| x[nodes[a] as usize]);
    let f = hex::deformation_gradient_at(&xs, at, h);
    let s = rt * f;
    let s = (s + s.transpose()) * 0.5;
    let gmat = Matrix3::identity() * s.trace() - s;
    let mut out = [[Matrix3::zeros(); 8]; 8];
    let Some(ginv) = gmat.try_inverse() else {
        return out; // a degenerate element: no rotation derivative to add
    };
    // y_b = u_b + (X_b − X_0)
    let r0 = rest[nodes[0] as usize];
    let y: [Vector3<f64>; 8] = std::array::from_fn(|b| {
        Vector3::new(u[3 * b], u[3 * b + 1], u[3 * b + 2]) + (rest[nodes[b] as usize] - r0)
    });
    let p: [Matrix3<f64>; 8] = std::array::from_fn(|c| {
        let g = hex::shape_gradient(c, at, h);
        ginv * g.cross_matrix() * rt
    });
    let e: [[Matrix3<f64>; 8]; 8] = std::array::from_fn(|a| {
        let ma = Vector3::new(m[3 * a], m[3 * a + 1], m[3 * a + 2]);
        let mut c = ma.cross_matrix();
        for b in 0..8 {
            let kab: Matrix3<f64> = k.fixed_view::<3, 3>(3 * a, 3 * b).into_owned();
            c -= kab * y[b].cross_matrix();
        }
        let rc = r * c;
        std::array::from_fn(|cc| -(rc * p[cc]))
    });
    for a in 0..8 {
        for b in 0..8 {
            out[a][b] = (e[a][b] + e[b][a].transpose()) * 0.5;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An assembly that stores each block's first write gives the bits of one that clears the
    /// values and adds to them, whatever the values held before (every block has a first
    /// writer), on a branched grid with hanging nodes, superimposed cells and contact springs.
    #[test]
    fn first_writes_store_what_clearing_and_adding_gave() {
        let scene = crate::Scene::load("brain").unwrap();
        let mut sim = scene.simulation(&mut |_, _| {}).unwrap();
        // hanging nodes where refined cells meet coarse ones
        let levels = sim.grid.levels;
        let cells: std::collections::BTreeSet<usize> = (0..sim.grid.elements.len())
            .filter(|&e| sim.free_elements[e])
            .map(|e| &sim.grid.elements[e])
            .filter(|el| el.level == levels)
            .step_by(7)
            .take(6)
            .map(|el| {
                let c = el.origin.map(|o| (o >> levels) as usize);
                crate::grid::cell_index(c, sim.grid.cell_dims)
            })
            .collect();
        sim.refine_cells(&cells, 1);
        assert!(sim.first_writes, "every block has a first writer");
        assert!(
            sim.hanging_blocks.iter().any(|h| !h.is_empty()),
            "hanging nodes"
        );
        for n in 0..sim.x.len() {
            if !sim.fixed[n] {
                sim.f_ext[n] = Vector3::new(0.0, 0.01, -0.02);
            }
        }
        for _ in 0..3 {
            sim.step().unwrap();
        }
        let (cm, ck) = (1.3, 2.5e-4);
        for which in [Elements::Free, Elements::All] {
            sim.system.values.fill(f64::NAN);
            sim.forces_and_assemble(cm, ck, which, KRead::Single);
            let stored = sim.system.values.clone();
            sim.first_writes = false;
            sim.system.values.fill(f64::NAN);
            sim.forces_and_assemble(cm, ck, which, KRead::Single);
            sim.first_writes = true;
            let (nnz, pad) = (stored.len() - 1, sim.system.values.len() - 1);
            assert_eq!(nnz, pad);
            for (i, (a, b)) in stored[..nnz].iter().zip(&sim.system.values).enumerate() {
                assert_eq!(a.to_bits(), b.to_bits(), "value {i}: {a} against {b}");
            }
        }
    }

    /// The step's K u from the single-precision upper blocks is the dense product with K's
    /// entries rounded to f32 (nalgebra's, to the sums' rounding), and within f32's rounding
    /// of K u itself; every block (a ≤ b) has its own slot.
    #[test]
    fn upper_single_blocks_multiply_as_k_rounded() {
        let mut slots: Vec<usize> = (0..8)
            .flat_map(|a| (a..8).map(move |b| upper_index(a, b)))
            .collect();
        slots.sort_unstable();
        assert_eq!(slots, (0..36).collect::<Vec<_>>());
        let mut c = crate::condense::Condensed::zero();
        c.k = hex::stiffness([2e-3, 3e-3, 1.5e-3], 3.0e3, 0.45);
        let rounded = c.k.map(|v| v as f32 as f64);
        let u = SMatrix::<f64, 24, 1>::from_fn(|i, _| 1e-4 * ((i * 7 % 11) as f64 - 5.0));
        let (ours, dense, exact) = (upper_times(&c.upper_single(), &u), rounded * u, c.k * u);
        let scale = c.k.abs().max() * u.abs().max() * 24.0;
        assert!(
            (ours - dense).abs().max() <= 1e-14 * scale,
            "{}",
            (ours - dense).abs().max()
        );
        let off = (ours - exact).abs().max();
        assert!(
            off > 0.0 && off <= 2f64.powi(-24) * scale,
            "{off} against {scale}"
        );
        // the rotated blocks: c R K_ab Rᵀ by nalgebra's products, to their rounding
        let r = UnitQuaternion::from_euler_angles(0.3, -1.1, 2.0)
            .to_rotation_matrix()
            .into_inner();
        let mut rotated = [Matrix3::zeros(); 36];
        rotated_upper(&r, &c.upper_single(), 2.5e-4, &mut rotated);
        for a in 0..8 {
            for b in a..8 {
                let blk: Matrix3<f64> = rounded.fixed_view::<3, 3>(3 * a, 3 * b).into_owned();
                let want = r * blk * r.transpose() * 2.5e-4;
                let got = rotated[upper_index(a, b)];
                assert!(
                    (got - want).abs().max() <= 1e-14 * c.k.abs().max(),
                    "rotated block ({a}, {b}): {got} against {want}"
                );
                assert_eq!(
                    upper_block(&c.upper_single(), a, b),
                    blk,
                    "block ({a}, {b})"
                );
            }
        }
    }

    /// A topology change recomputes the pattern's rows only around the cells it renumbered:
    /// the rows and element blocks are a full build's for the same dof numbers (cell removals
    /// that drop nodes, splits, duplicated nodes), few rows are recomputed, and the step on the
    /// updated pattern moves the body as one on a pattern built afresh (numbered in node order).
    /// Three topology-changing cuts of a body: a cap (its first column of cells along x
    /// emptied: whole cells go, their nodes with them), a sheet of faces severed across cells,
    /// a one-voxel slab through the middle.
    fn three_cuts(g: &crate::grid::BranchedGrid) -> (Vec<u32>, Vec<u64>, Vec<u32>) {
        let d = g.dims;
        let present = |v: usize| g.voxel_element[v] != NONE;
        let xs: Vec<usize> = (0..g.voxel_element.len())
            .filter(|&v| present(v))
            .map(|v| g.voxel_coords(v)[0])
            .collect();
        let (x0, x1) = (*xs.iter().min().unwrap(), *xs.iter().max().unwrap());
        let mid = (x0 + x1) / 2;
        // the first column of cells along x, emptied
        let edge = ((x0 >> g.levels) + 1) << g.levels;
        // a cap of the body (whole cells go, their nodes with them), a sheet severed across
        // cells, a one-voxel slab through the middle
        let cap: Vec<u32> = (0..g.voxel_element.len())
            .filter(|&v| present(v) && g.voxel_coords(v)[0] < edge)
            .map(|v| v as u32)
            .collect();
        let sheet: Vec<u64> = (0..g.voxel_element.len())
            .filter(|&v| {
                let c = g.voxel_coords(v);
                c[0] == mid + 3 && c[1] < d[1] / 2 && present(v) && present(v + 1)
            })
            .map(|v| crate::grid::face_key(v, 0))
            .collect();
        let slab: Vec<u32> = (0..g.voxel_element.len())
            .filter(|&v| {
                let c = g.voxel_coords(v);
                present(v) && c[0] == mid - 6 && c[2] > d[2] / 2 && c[1] > d[1] / 3
            })
            .map(|v| v as u32)
            .collect();
        (cap, sheet, slab)
    }

    #[test]
    fn a_topology_change_updates_the_pattern_only_where_it_reached() {
        let scene = crate::scene::open("brain", Some(2)).unwrap();
        let make = || {
            let mut sim = scene.simulation(&mut |_, _| {}).unwrap();
            for n in 0..sim.x.len() {
                if !sim.fixed[n] {
                    sim.f_ext[n] = Vector3::new(0.0, 2e-4, -3e-4);
                }
            }
            for _ in 0..2 {
                sim.step().unwrap();
            }
            sim
        };
        let (mut a, mut b) = (make(), make());
        let g = a.grid.clone();
        let (cap, sheet, slab) = three_cuts(&g);
        for (k, cut) in [0, 1, 2].into_iter().enumerate() {
            let before = a.pattern_updates;
            let (starts, compactions) =
                (a.system.pattern().starts().to_vec(), a.system.compactions);
            let upd = match cut {
                0 => a.remove_voxels(&cap),
                1 => a.sever_faces(&sheet).0,
                _ => a.remove_voxels(&slab),
            };
            match cut {
                0 => {
                    let _ = b.remove_voxels(&cap);
                    assert!(upd.cells_removed > 0, "the cap removed no element");
                    assert!(
                        upd.node_moves.iter().any(|m| m.1 == NONE),
                        "the cap dropped no node"
                    );
                }
                1 => {
                    let _ = b.sever_faces(&sheet);
                }
                _ => {
                    let _ = b.remove_voxels(&slab);
                }
            }
            assert!(upd.topology_changed, "cut {k} changed no topology");
            assert_eq!(
                a.pattern_updates,
                before + 1,
                "cut {k}: updated, not rebuilt"
            );
            assert!(
                a.rows_recomputed > 0 && 4 * a.rows_recomputed < a.system.blocks(),
                "cut {k}: {} of {} rows recomputed",
                a.rows_recomputed,
                a.system.blocks()
            );
            let expand = a.expansions();
            assert_eq!(
                a.system.columns(),
                a.rows_from(&expand),
                "cut {k}: the updated pattern"
            );
            // edited in place: the columns the cut did not reach kept their slots (unless the
            // holes were packed away)
            let p = a.system.pattern();
            let kept = (starts.iter().zip(p.starts()))
                .filter(|(s, t)| s == t)
                .count();
            assert!(
                a.system.compactions > compactions || 4 * kept > 3 * starts.len().min(p.count()),
                "cut {k}: {kept} of {} columns kept their slots",
                starts.len()
            );
            let ne = a.grid.elements.len();
            for e in 0..ne {
                assert_eq!(
                    a.blocks[e],
                    a.element_blocks(e),
                    "cut {k}: element {e}'s blocks"
                );
            }
            // what followed the pattern, visited where the cut reached (a minority of the
            // elements even for the sheet across the body's middle): what a whole pass gives
            assert!(
                a.elements_reached > 0
                    && 2 * a.elements_reached < ne
                    && 2 * a.first_writes_redone < ne,
                "cut {k}: blocks of {} and first writes of {} of {ne} elements redone",
                a.elements_reached,
                a.first_writes_redone
            );
            assert!(a.mass == lumped_mass(&a.grid), "cut {k}: the lumped mass");
            for e in 0..ne {
                let centre = a.grid.elements[e].matrices.mass_centre();
                assert_eq!(
                    a.rotation_point[e], centre,
                    "cut {k}: element {e}'s rotation point"
                );
            }
            let rest = (0..a.x.len()).all(|n| a.rest[n] == a.grid.node_rest(n));
            assert!(rest, "cut {k}: the rest positions");
            let first = a.first_write.clone();
            a.mark_first_writes();
            assert!(
                a.first_writes && a.first_write == first,
                "cut {k}: the first writes"
            );
            // b's dofs numbered afresh, in node order
            b.build_pattern();
            assert_ne!(
                a.eq, b.eq,
                "cut {k}: the numbers kept are not a fresh build's"
            );
            for _ in 0..2 {
                a.step().unwrap();
                b.step().unwrap();
            }
            let moved = (0..a.x.len())
                .map(|n| (b.x[n] - b.rest[n]).norm())
                .fold(0.0, f64::max);
            let off = (0..a.x.len())
                .map(|n| (a.x[n] - b.x[n]).norm())
                .fold(0.0, f64::max);
            assert!(
                moved > 1e-3 && off <= 1e-8 * moved,
                "cut {k}: {off} m apart of {moved} m"
            );
        }
        // an undo's restore gives back the numbers the updates made, not a fresh build's
        let saved = a.structure();
        let (eq, rows) = (a.eq.clone(), a.system.columns());
        let next: Vec<u32> = cap.iter().map(|v| v + (2u32 << g.levels)).collect();
        let upd = a.remove_voxels(&next);
        assert!(
            upd.topology_changed && a.eq != eq,
            "the next cut renumbered"
        );
        a.restore_structure(saved);
        assert!(
            a.eq == eq && a.system.columns() == rows,
            "the restored dof numbers"
        );
        a.step().unwrap();
    }
    /// After a topology change the multigrid's hierarchy is updated, not built afresh, and only
    /// where the cut reached: every level a fresh build's renumbered (P, A_c's pattern, and
    /// A_c's values once both are renewed on the same system), with a minority of the fine
    /// level's plan columns made again.
    #[test]
    fn a_topology_change_updates_the_hierarchy_only_where_it_reached() {
        let scene = crate::scene::open("brain", Some(2)).unwrap();
        let mut sim = scene.simulation(&mut |_, _| {}).unwrap();
        sim.params.multigrid_coarsest = 10;
        sim.set_solver(Method::PcgMultigrid, 1e-9, 500);
        for n in 0..sim.x.len() {
            if !sim.fixed[n] {
                sim.f_ext[n] = Vector3::new(0.0, 2e-4, -3e-4);
            }
        }
        for _ in 0..2 {
            sim.step().unwrap();
        }
        let levels = sim.multigrid_levels().len();
        assert!(
            levels >= 3,
            "{levels} levels: the test needs two coarse ones"
        );
        let g = sim.grid.clone();
        let (cap, sheet, slab) = three_cuts(&g);
        // and a small cut: the faces between two layers of whole cells severed over 3 × 3
        // cells (the nodes inside it duplicated)
        let w = 1usize << g.levels;
        let d = g.dims;
        let full = |o: [usize; 3]| {
            (0..2 * w).all(|x| {
                (0..9 * w * w).all(|i| {
                    let (y, z) = (o[1] + i % (3 * w), o[2] + i / (3 * w));
                    g.voxel_element[o[0] + x + d[0] * (y + d[1] * z)] != NONE
                })
            })
        };
        let none = rustc_hash::FxHashSet::default();
        let free = |o: [usize; 3]| {
            let p = [o[0] + w, o[1] + w, o[2] + w].map(|c| c as u32);
            let at = g.members_at(p, &none);
            !at.is_empty()
                && at
                    .iter()
                    .all(|&(e, a)| !sim.fixed[g.elements[e as usize].nodes[a] as usize])
        };
        let o = (0..d[2] / w - 2)
            .flat_map(|z| (0..d[1] / w - 2).map(move |y| (y, z)))
            .flat_map(|(y, z)| (0..d[0] / w - 1).map(move |x| [x * w, y * w, z * w]))
            .find(|&o| full(o) && free(o))
            .expect("whole cells, free inside");
        let patch: Vec<u64> = (0..9 * w * w)
            .map(|i| {
                let (y, z) = (o[1] + i % (3 * w), o[2] + i / (3 * w));
                crate::grid::face_key(o[0] + w - 1 + d[0] * (y + d[1] * z), 0)
            })
            .collect();
        for k in 0..4 {
            let before = sim.solver.hierarchy_updates;
            let upd = match k {
                0 => sim.remove_voxels(&cap),
                1 => sim.sever_faces(&sheet).0,
                2 => sim.remove_voxels(&slab),
                _ => sim.sever_faces(&patch).0,
            };
            assert!(upd.topology_changed, "cut {k} changed no topology");
            assert_eq!(
                sim.solver.hierarchy_updates,
                before + 1,
                "cut {k}: the hierarchy updated, not dropped"
            );
            let reach = sim.solver.multigrid().unwrap().reach.clone();
            let (p_rows, redone, columns) = reach[0];
            assert!(
                redone > 0 && (k < 3 || 4 * redone < columns),
                "cut {k}: {p_rows} P rows, {redone} of {columns} plan columns redone"
            );
            sim.step().unwrap();
            assert_eq!(sim.multigrid_levels().len(), levels, "cut {k}: the levels");
            let mut fresh = crate::mg::Multigrid::build(
                &sim.multigrid_mesh(),
                1 << sim.grid.levels,
                &sim.system,
                sim.params.multigrid_coarsest,
            );
            fresh.refresh(&sim.system).unwrap();
            let mg = sim.solver.multigrid().unwrap();
            // the step renewed only the columns the cut reached: on the first coarse level
            // those are the fresh ones (the coarser ones are summed from it, with the columns
            // it kept: `partial_renewal_sums_the_marked_columns_as_a_full_one` in mg.rs)
            let mut partial = mg.last_partial.clone().expect("a partial renewal");
            let marked: usize = partial
                .iter()
                .map(|m| m.iter().filter(|&&x| x).count())
                .sum();
            let all: usize = partial.iter().map(Vec::len).sum();
            assert!(
                k < 3 || (marked > 0 && 2 * marked < all),
                "cut {k}: {marked} of {all} columns renewed"
            );
            for m in partial.iter_mut().skip(1) {
                m.fill(false);
            }
            if let Err(e) = mg.equivalent(&fresh, Some(&partial)) {
                panic!("cut {k}, the partial renewal: {e}");
            }
            mg.refresh(&sim.system).unwrap();
            if let Err(e) = mg.equivalent(&fresh, None) {
                panic!("cut {k}: {e}");
            }
        }
    }
}
