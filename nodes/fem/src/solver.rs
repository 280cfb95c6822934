//! Sparse SPD solves for the implicit step: the assembled system (3×3 blocks, [`System`]; faer's
//! CSC order for the factorisations), and four strategies.
//!
//! - [`Method::PcgFactor`] (default): preconditioned CG whose preconditioner is a sparse Cholesky
//!   factorisation of the system of an earlier step. Corotational systems change slowly (only the
//!   element rotations move), so the old factor is an excellent preconditioner: a few iterations
//!   per step, and a fresh numeric factorisation only when the iteration count exceeds
//!   `refactor_iterations`. The symbolic analysis is reused until the topology changes.
//! - [`Method::Direct`]: a fresh numeric Cholesky every step (symbolic reused). Exact, slower.
//! - [`Method::PcgJacobi`]: CG with a 3×3 block-Jacobi preconditioner. No factorisation at all.
//! - [`Method::PcgMultigrid`]: CG preconditioned by a V-cycle over the branched grid's own levels
//!   ([`crate::mg`]): cost linear in the dofs, for the fine scans a factorisation cannot follow.

use crate::error::SimError;
use crate::lists::Lists;
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, CholeskySymbolicParams, LltRef, SymbolicCholesky,
    SymmetricOrdering,
};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use faer::{Conj, MatMut, Par, Side};
use nalgebra::Matrix3;

/// A sparse Cholesky factor whose symbolic analysis, value storage and scratch are kept and
/// reused: refactorising with the same pattern allocates nothing.
pub(crate) struct Factor {
    symbolic: SymbolicCholesky<usize>,
    values: Vec<f64>,
    numeric_scratch: MemBuffer,
    solve_scratch: MemBuffer,
    ready: bool,
}

impl Factor {
    pub(crate) fn analyse(a: SymbolicSparseColMatRef<'_, usize>) -> Result<Self, SimError> {
        // faer picks simplicial or supernodal by flop ratio; forcing simplicial was measured
        // slower here (breast cut bench: 151–168 vs 176–213 steps/s).
        let params = CholeskySymbolicParams::default();
        let symbolic = factorize_symbolic_cholesky(a, Side::Lower, SymmetricOrdering::Amd, params)
            .map_err(|e| SimError::Solver(format!("{e:?}")))?;
        let numeric_scratch = MemBuffer::new(
            symbolic.factorize_numeric_llt_scratch::<f64>(Par::Seq, Default::default()),
        );
        // enough for one right-hand side or the contact models' six per tool
        let solve_scratch =
            MemBuffer::new(symbolic.solve_in_place_scratch::<f64>(MAX_COLS, Par::Seq));
        let values = vec![0.0; symbolic.len_val()];
        Ok(Self {
            symbolic,
            values,
            numeric_scratch,
            solve_scratch,
            ready: false,
        })
    }

    pub(crate) fn factorize(&mut self, a: SparseColMatRef<'_, usize, f64>) -> Result<(), SimError> {
        self.ready = false;
        self.symbolic
            .factorize_numeric_llt(
                &mut self.values,
                a,
                Side::Lower,
                Default::default(),
                Par::Seq,
                MemStack::new(&mut self.numeric_scratch),
                Default::default(),
            )
            .map_err(|e| SimError::NotPositiveDefinite(format!("{e:?}")))?;
        self.ready = true;
        Ok(())
    }

    /// x ← A⁻¹ x for `cols` column-major right-hand sides (at most 6).
    pub(crate) fn solve_cols(&mut self, x: &mut [f64], cols: usize) {
        let n = x.len() / cols;
        LltRef::new(&self.symbolic, &self.values).solve_in_place_with_conj(
            Conj::No,
            MatMut::from_column_major_slice_mut(x, n, cols),
            Par::Seq,
            MemStack::new(&mut self.solve_scratch),
        );
    }

    pub(crate) fn solve(&mut self, x: &mut [f64]) {
        self.solve_cols(x, 1);
    }
}

/// The most right-hand sides one solve takes: six per tool (the contact models' twists).
pub const MAX_COLS: usize = 6 * incise_msgs::shm::MAX_TOOLS;

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    PcgFactor,
    Direct,
    PcgJacobi,
    PcgMultigrid,
}

impl Method {
    /// Every method, in the order the messages list them.
    pub const ALL: [Method; 4] = [
        Method::PcgFactor,
        Method::Direct,
        Method::PcgJacobi,
        Method::PcgMultigrid,
    ];

    /// The one name of each method: the scene key's, the `--method` flag's, the reports'.
    pub fn name(self) -> &'static str {
        match self {
            Method::PcgFactor => "pcg-factor",
            Method::Direct => "direct",
            Method::PcgJacobi => "pcg-jacobi",
            Method::PcgMultigrid => "pcg-multigrid",
        }
    }

    /// `pcg-factor, direct or pcg-jacobi`
    pub fn expected() -> String {
        let n: Vec<&str> = Self::ALL.iter().map(|m| m.name()).collect();
        format!("{} or {}", n[..n.len() - 1].join(", "), n[n.len() - 1])
    }
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| format!("`{s}`: expected {}", Self::expected()))
    }
}

/// A symmetric matrix stored with both triangles in 3×3 node blocks: the pattern as CSC
/// ([`System::symbolic`]: what the factorisations analyse, made at its first use — the
/// multigrid's fine and inner levels are never factorised, and a topology change would
/// otherwise pay 9 indices per block again) and the values block by block.
///
/// Node block b's column couples to the blocks of list b of its pattern (sorted, [`Lists`]:
/// the slots `start(b)..end(b)`); slot s holds A(3 q + r, 3b + c), q the block there, at
/// `values[9s + 3r + c]` ([`System::at`]): by rows. A being symmetric, that is block (b, q) by
/// columns, what a product over b's rows reads. One block is one or two cache lines: the
/// assembly adds each element block there, the multigrid's CG products and smoother loads
/// stream them in order (the CSC order put a block's three columns in three places; the values
/// in CSC order are [`System::to_csc`]'s). A topology change rewrites only the columns it
/// reached ([`System::edit`]); the others keep their slots and values. One value more at the
/// end, zero: the vector kernels read each block column as four values.
///
/// The pattern is private and kept valid (checked where it is made or changed): each column
/// sorted, holding its diagonal block, naming only blocks that exist, and symmetric (block
/// (a, b) stored where (b, a) is). The vector kernels read it without a check per block.
#[derive(Clone, Debug, Default)]
pub struct System {
    pub n: usize,
    /// The scalar CSC pattern (`col_ptr`, `row_idx`), from the block pattern when first asked.
    csc: std::sync::OnceLock<(Vec<usize>, Vec<usize>)>,
    pub values: Vec<f64>,
    /// Value index of each diagonal entry.
    pub diag: Vec<usize>,
    nb: Lists<u32>,
    /// Each column's diagonal block's slot (`diag[3b] / 9`, kept apart for the kernels' row
    /// extents).
    lower: Vec<usize>,
    /// This pattern's own number (a new one for each pattern made or changed): what a copy
    /// of the values in its layout ([`crate::mg`]'s smoother blocks) is checked against.
    id: u64,
    /// How many times [`System::edit`] packed the holes away.
    pub compactions: usize,
}

/// A number no other pattern had.
fn pattern_id() -> u64 {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
    NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
}

/// Values per stored block.
pub const BLOCK_VALUES: usize = 9;

impl System {
    /// Pattern from the sorted block neighbour lists of each free node. Panics where they are
    /// not a symmetric pattern with every diagonal block (a bug in the caller's construction).
    pub fn from_block_pattern(neighbours: &[Vec<u32>]) -> Self {
        let nn = neighbours.len();
        for (b, l) in neighbours.iter().enumerate() {
            assert!(
                l.windows(2).all(|w| w[0] < w[1]) && l.iter().all(|&q| (q as usize) < nn),
                "block column {b}: sorted, within the {nn} blocks"
            );
            for &q in l {
                assert!(
                    neighbours[q as usize].binary_search(&(b as u32)).is_ok(),
                    "blocks ({q}, {b}) and ({b}, {q}): a symmetric pattern"
                );
            }
        }
        let mut s = Self {
            nb: Lists::packed(neighbours.iter().map(Vec::as_slice)),
            n: 3 * nn,
            lower: vec![0; nn],
            diag: vec![0; 3 * nn],
            ..Self::default()
        };
        for b in 0..nn {
            s.place_diagonal(b);
        }
        s.pattern_changed();
        s
    }

    /// Column `b`'s diagonal block found again (panics where it has none).
    fn place_diagonal(&mut self, b: usize) {
        let p = self.nb.get(b).binary_search(&(b as u32));
        let Ok(p) = p else {
            panic!("block column {b} holds its diagonal block")
        };
        let s = self.nb.start(b) + p;
        self.lower[b] = s;
        for c in 0..3 {
            self.diag[3 * b + c] = Self::at(s, c, c);
        }
    }

    fn pattern_changed(&mut self) {
        self.values.resize(BLOCK_VALUES * self.nb.slots() + 1, 0.0);
        self.csc = std::sync::OnceLock::new();
        self.id = pattern_id();
    }

    /// The pattern after a topology change, only where it reached: the columns renumbered
    /// (`moves`: (before, after), after [`crate::grid::NONE`] where the column went, as
    /// [`Lists::relabel`]), `count` of them, and the `set` ones given their new lists (every
    /// column renumbered, new, or whose neighbours changed). The other columns keep their
    /// slots and values; a set column's values are left as they were where it kept its slots,
    /// unset where it moved. Holes are packed away when they are a quarter of the slots (every
    /// column's values moving with it).
    ///
    /// The result is checked where it changed, which is enough for the whole pattern to be
    /// valid (it was before): a set column sorted, with its diagonal, naming columns that
    /// exist, and symmetric — against a set column both ways; against one not set (its list
    /// as it was) through the set column's old list: an unchanged column q holds b exactly
    /// where b's old list held q. And no unchanged column names one that went: each that did
    /// was named only by the columns its old list named. Panics where a check fails (a bug in
    /// the caller's pattern).
    pub fn edit<'a>(
        &mut self,
        count: usize,
        moves: &[(u32, u32)],
        set: impl IntoIterator<Item = (u32, &'a [u32])>,
    ) {
        use rustc_hash::{FxHashMap, FxHashSet};
        let set: Vec<(u32, &[u32])> = set.into_iter().collect();
        let old = self.nb.count();
        // the columns whose number or list changed, with their old lists
        let mut was: FxHashMap<u32, Vec<u32>> = FxHashMap::default();
        let mut note = |d: u32, nb: &Lists<u32>| {
            if d != crate::grid::NONE {
                was.entry(d).or_insert_with(|| match (d as usize) < old {
                    true => nb.get(d as usize).to_vec(),
                    false => Vec::new(),
                });
            }
        };
        for &(b, a) in moves {
            note(b, &self.nb);
            note(a, &self.nb);
        }
        for &(d, _) in &set {
            note(d, &self.nb);
        }
        for d in old..count {
            note(d as u32, &self.nb);
        }
        self.nb.relabel(count, moves);
        let given: FxHashSet<u32> = set.iter().map(|x| x.0).collect();
        for &(d, list) in &set {
            assert!(
                (d as usize) < count,
                "block column {d} set: there are {count}"
            );
            self.nb.set(d as usize, list);
        }
        for (&d, old_list) in &was {
            let di = d as usize;
            if di >= count {
                for u in old_list {
                    assert!(
                        was.contains_key(u),
                        "block column {u} still names column {d}, which went"
                    );
                }
                continue;
            }
            assert!(
                given.contains(&d),
                "block column {d} renumbered or new, not set"
            );
            let list = self.nb.get(di);
            assert!(
                list.windows(2).all(|w| w[0] < w[1]) && list.iter().all(|&q| (q as usize) < count),
                "block column {d}: sorted, within the {count} blocks"
            );
            for &q in list {
                let mirrored = match was.contains_key(&q) {
                    true => self.nb.get(q as usize).binary_search(&d).is_ok(),
                    false => old_list.binary_search(&q).is_ok(),
                };
                assert!(
                    mirrored,
                    "blocks ({q}, {d}) and ({d}, {q}): a symmetric pattern"
                );
            }
            for u in old_list {
                assert!(
                    was.contains_key(u) || list.binary_search(u).is_ok(),
                    "blocks ({u}, {d}) and ({d}, {u}): a symmetric pattern"
                );
            }
        }
        self.n = 3 * count;
        self.lower.resize(count, 0);
        self.diag.resize(self.n, 0);
        if self.nb.wants_compaction() {
            let old_values = std::mem::take(&mut self.values);
            let mut values = vec![0.0; BLOCK_VALUES * self.nb.entries() + 1];
            self.nb.compact_with(|from, to, len| {
                let (f, t, l) = (BLOCK_VALUES * from, BLOCK_VALUES * to, BLOCK_VALUES * len);
                values[t..t + l].copy_from_slice(&old_values[f..f + l]);
            });
            self.values = values;
            self.compactions += 1;
            for b in 0..count {
                self.place_diagonal(b);
            }
        } else {
            for &(d, _) in &set {
                self.place_diagonal(d as usize);
            }
        }
        self.pattern_changed();
    }

    /// The block pattern's columns.
    pub fn pattern(&self) -> &Lists<u32> {
        &self.nb
    }

    /// Each column's diagonal block's slot (within its column's range).
    pub fn lower(&self) -> &[usize] {
        &self.lower
    }

    /// This pattern's number (another for each pattern: [`System::from_block_pattern`] and
    /// [`System::edit`] give a new one).
    pub fn pattern_id(&self) -> u64 {
        self.id
    }

    /// Block column `b`'s first slot.
    #[inline(always)]
    pub fn column_start(&self, b: usize) -> usize {
        self.nb.start(b)
    }

    /// The scalar CSC pattern: column 3b + c holds rows 3a + r, a over b's blocks, r = 0..3.
    fn csc(&self) -> &(Vec<usize>, Vec<usize>) {
        self.csc.get_or_init(|| {
            let mut col_ptr = Vec::with_capacity(self.n + 1);
            let mut row_idx = Vec::with_capacity(BLOCK_VALUES * self.nb.entries());
            col_ptr.push(0);
            for b in 0..self.blocks() {
                for _c in 0..3 {
                    for &a in self.block_column(b) {
                        for r in 0..3 {
                            row_idx.push(3 * a as usize + r);
                        }
                    }
                    col_ptr.push(row_idx.len());
                }
            }
            (col_ptr, row_idx)
        })
    }

    /// The value index of row component `r`, column component `c` of block `s`.
    #[inline(always)]
    pub const fn at(s: usize, r: usize, c: usize) -> usize {
        BLOCK_VALUES * s + 3 * r + c
    }

    /// Block (row block `q`, column block `b`)'s number, if the pattern has it.
    pub fn slot(&self, q: u32, b: u32) -> Option<usize> {
        let s = self.nb.start(b as usize);
        self.block_column(b as usize)
            .binary_search(&q)
            .ok()
            .map(|p| s + p)
    }

    /// Entry (`row`, `col`) (in the pattern).
    #[cfg(test)]
    pub(crate) fn get(&self, row: usize, col: usize) -> f64 {
        let s = self.slot((row / 3) as u32, (col / 3) as u32);
        s.map_or(0.0, |s| self.values[Self::at(s, row % 3, col % 3)])
    }

    /// Entry (`row`, `col`), which the pattern must hold.
    #[cfg(test)]
    pub(crate) fn get_mut(&mut self, row: usize, col: usize) -> &mut f64 {
        let s = self.slot((row / 3) as u32, (col / 3) as u32);
        let s = s.expect("an entry of the pattern");
        &mut self.values[Self::at(s, row % 3, col % 3)]
    }

    /// The block pattern's columns, each as a list (a copy: for a snapshot or a check).
    pub fn columns(&self) -> Vec<Vec<u32>> {
        (0..self.blocks())
            .map(|b| self.block_column(b).to_vec())
            .collect()
    }

    /// Node blocks per side.
    pub fn blocks(&self) -> usize {
        self.nb.count()
    }

    /// The blocks node block `b`'s columns couple to.
    pub fn block_column(&self, b: usize) -> &[u32] {
        self.nb.get(b)
    }

    /// The values of node block `b`'s column blocks, [`BLOCK_VALUES`] each.
    #[inline]
    pub fn column_values(&self, b: usize) -> &[f64] {
        &self.values[BLOCK_VALUES * self.nb.start(b)..BLOCK_VALUES * self.nb.end(b)]
    }

    /// Node block `b`'s 3×3 diagonal block.
    pub fn diagonal_block(&self, b: usize) -> Matrix3<f64> {
        let d = self.diag[3 * b]; // (0, 0) of the block
        Matrix3::from_fn(|i, j| self.values[d + 3 * i + j])
    }

    /// The values in CSC order (what the factorisations take), into `out`.
    pub fn to_csc(&self, out: &mut Vec<f64>) {
        out.clear();
        out.reserve(BLOCK_VALUES * self.nb.entries());
        for b in 0..self.blocks() {
            let vals = self.column_values(b);
            for c in 0..3 {
                for v in vals.chunks_exact(BLOCK_VALUES) {
                    out.extend_from_slice(&[v[c], v[3 + c], v[6 + c]]);
                }
            }
        }
    }

    /// The CSC index ([`System::to_csc`]) of diagonal entry `r`.
    pub fn csc_diag(&self, r: usize) -> usize {
        let (b, c) = (r / 3, r % 3);
        let p = self.lower[b] - self.nb.start(b);
        self.csc().0[r] + 3 * p + c
    }

    /// (A x) over node block `b`'s three rows: the dot products of its columns with x (A is
    /// symmetric: column j is row j). The three columns in one pass, x read once per block.
    #[inline]
    pub fn block_row_times(&self, b: usize, x: &[f64]) -> [f64; 3] {
        let (mut s0, mut s1, mut s2) = (0.0, 0.0, 0.0);
        for (&a, v) in self
            .block_column(b)
            .iter()
            .zip(self.column_values(b).chunks_exact(BLOCK_VALUES))
        {
            let a = 3 * a as usize;
            let xa = &x[a..a + 3];
            s0 += v[0] * xa[0] + v[3] * xa[1] + v[6] * xa[2];
            s1 += v[1] * xa[0] + v[4] * xa[1] + v[7] * xa[2];
            s2 += v[2] * xa[0] + v[5] * xa[1] + v[8] * xa[2];
        }
        [s0, s1, s2]
    }

    pub(crate) fn symbolic(&self) -> SymbolicSparseColMatRef<'_, usize> {
        let (col_ptr, row_idx) = self.csc();
        SymbolicSparseColMatRef::new_checked(self.n, self.n, col_ptr, None, row_idx)
    }

    /// Y = A X for `k` columns interleaved (unknown i's column c at i·k + c), block row by
    /// block row: each matrix entry read once for all columns.
    pub fn mul_cols(&self, x: &[f64], y: &mut [f64], k: usize) {
        let m = 3 * k;
        for b in 0..self.blocks() {
            self.block_row_times_k(b, x, k, &mut y[b * m..(b + 1) * m]);
        }
    }

    /// (A X) over node block `b`'s rows for `k` interleaved columns: `out[i·k + c]` for row
    /// component i, column c.
    #[inline]
    pub fn block_row_times_k(&self, b: usize, x: &[f64], k: usize, out: &mut [f64]) {
        if k == 1 {
            out[..3].copy_from_slice(&self.block_row_times(b, x));
            return;
        }
        let m = 3 * k;
        out[..m].fill(0.0);
        let (o0, rest) = out[..m].split_at_mut(k);
        let (o1, o2) = rest.split_at_mut(k);
        for (&a, v) in self
            .block_column(b)
            .iter()
            .zip(self.column_values(b).chunks_exact(BLOCK_VALUES))
        {
            let xa = &x[a as usize * m..(a as usize + 1) * m];
            let (x0, rest) = xa.split_at(k);
            let (x1, x2) = rest.split_at(k);
            for c in 0..k {
                let (p, q, r) = (x0[c], x1[c], x2[c]);
                o0[c] += v[0] * p + v[3] * q + v[6] * r;
                o1[c] += v[1] * p + v[4] * q + v[7] * r;
                o2[c] += v[2] * p + v[5] * q + v[8] * r;
            }
        }
    }

    /// y = A x, column by column (scattered: the summation order every recorded bag was made
    /// with — [`System::mul_cols`] gathers, in another order).
    pub fn mul(&self, x: &[f64], y: &mut [f64]) {
        y.fill(0.0);
        for b in 0..self.blocks() {
            let (nbs, vals) = (self.block_column(b), self.column_values(b));
            for c in 0..3 {
                let xj = x[3 * b + c];
                for (&q, v) in nbs.iter().zip(vals.chunks_exact(BLOCK_VALUES)) {
                    let r = 3 * q as usize;
                    y[r] += v[c] * xj;
                    y[r + 1] += v[3 + c] * xj;
                    y[r + 2] += v[6 + c] * xj;
                }
            }
        }
    }
}

/// When an iterative solve stops: at a relative residual of `tolerance`, or (an error) after
/// `max_iterations`.
#[derive(Clone, Copy, Debug)]
pub struct Stop {
    pub tolerance: f64,
    pub max_iterations: usize,
}

/// Result of one linear solve.
#[derive(Clone, Copy, Debug, Default)]
pub struct SolveStats {
    pub iterations: usize,
    pub refactored: bool,
    pub residual: f64,
}

/// Solver state kept between steps.
pub struct LinearSolver {
    pub method: Method,
    pub tolerance: f64,
    pub max_iterations: usize,
    pub refactor_iterations: usize,
    factor: Option<Factor>,
    refactor_next: bool,
    block_inv: Vec<Matrix3<f64>>,
    r: Vec<f64>,
    /// How much of `r` the last multi-column solve used (its n·k).
    r_len: usize,
    z: Vec<f64>,
    p: Vec<f64>,
    ap: Vec<f64>,
    /// The mesh the multigrid coarsens, and its cells' edge in voxels ([`LinearSolver::set_mesh`]):
    /// the mesh only until the hierarchy is built from it (an updated hierarchy holds what
    /// it needs, [`LinearSolver::update_mesh`]); the edge kept.
    mesh: Option<crate::mg::Mesh>,
    mesh_size: Option<u32>,
    mg: Option<crate::mg::Multigrid>,
    /// CG iterations right after the multigrid's last refresh: its coarse operators are renewed
    /// when a solve needs more (they were computed from an older system). Measured on the 1 mm
    /// brain's cut (`bench sim --scene brain-1mm --cut`, 1,000 steps): renewing at half as many
    /// again took 6.77 iterations a step with 97 renewals, at one more 5.69 with 219 (solve
    /// −8 to −11 %), at every step 5.28 but each renewal costs ~4 ms, more than it saves.
    mg_base_iterations: usize,
    /// The multigrid's coarsest level has at most this many node blocks (factorised there).
    pub coarsest_blocks: usize,
    /// The initial guess of a multigrid solve, for its one restart.
    guess: Vec<f64>,
    /// Hierarchies updated after a topology change instead of built afresh
    /// ([`LinearSolver::update_mesh`]).
    pub hierarchy_updates: usize,
    /// The system's values in CSC order, for the factorisation (scratch).
    csc: Vec<f64>,
}

impl LinearSolver {
    pub fn new(
        method: Method,
        tolerance: f64,
        max_iterations: usize,
        refactor_iterations: usize,
    ) -> Self {
        Self {
            method,
            tolerance,
            max_iterations,
            refactor_iterations,
            factor: None,
            refactor_next: true,
            block_inv: Vec::new(),
            r: Vec::new(),
            r_len: 0,
            z: Vec::new(),
            p: Vec::new(),
            ap: Vec::new(),
            mesh: None,
            mesh_size: None,
            mg: None,
            mg_base_iterations: 0,
            coarsest_blocks: crate::mg::COARSEST_BLOCKS,
            guess: Vec::new(),
            hierarchy_updates: 0,
            csc: Vec::new(),
        }
    }

    /// The mesh of the system's unknowns (the branched grid's elements, cells of `size` voxels):
    /// what [`Method::PcgMultigrid`] coarsens. Set it again whenever the pattern changes.
    pub fn set_mesh(&mut self, mesh: crate::mg::Mesh, size: u32) {
        self.mesh = Some(mesh);
        self.mesh_size = Some(size);
        self.mg = None;
    }

    /// After a topology change of the system's mesh (`mesh`, `ch` what changed, `a` the system
    /// on its new pattern): the factor's analysis is forgotten, the multigrid's hierarchy
    /// updated where the change reached ([`crate::mg::Multigrid::update`]), or dropped (built
    /// afresh at the next solve) where it cannot be.
    pub fn update_mesh(
        &mut self,
        mesh: &crate::mg::Mesh,
        size: u32,
        ch: &crate::mg::MeshChange,
        a: &System,
    ) {
        let same = self.mesh_size == Some(size);
        let mg = self.mg.take().filter(|_| same);
        self.invalidate_pattern();
        if let Some(mut mg) = mg {
            if mg.update(mesh, ch, a) {
                self.mg = Some(mg);
                self.hierarchy_updates += 1;
                // renewed at the next solve as the update left it (where it can, only the
                // columns the change reached), not as an aged one
                self.refactor_next = false;
                // the hierarchy holds what it needs: no copy of the mesh (a pass over the body)
                self.mesh = None;
                return;
            }
        }
        // built afresh at the next solve, from this mesh
        self.mesh = Some(mesh.clone());
        self.mesh_size = Some(size);
    }

    /// The multigrid's dofs per level, finest first (empty before its first solve, or for the
    /// other methods).
    pub fn multigrid_levels(&self, fine: usize) -> Vec<usize> {
        self.mg
            .as_ref()
            .map(|m| m.level_dofs(fine))
            .unwrap_or_default()
    }

    /// Refactorise at the next solve (the factor may hold a rolled-back step's values).
    pub fn refresh(&mut self) {
        self.refactor_next = true;
        if let Some(f) = self.factor.as_mut() {
            f.ready = false;
        }
    }

    /// Forget the symbolic analysis and the factor (the pattern changed). The multigrid's
    /// hierarchy goes too, and the mesh it was built from is not kept: set the new one
    /// ([`LinearSolver::set_mesh`]) before the next multigrid solve.
    pub fn invalidate_pattern(&mut self) {
        self.factor = None;
        self.mg = None;
        self.refactor_next = true;
    }

    fn factorize(&mut self, a: &System) -> Result<(), SimError> {
        if self.factor.is_none() {
            self.factor = Some(Factor::analyse(a.symbolic())?);
        }
        a.to_csc(&mut self.csc);
        let values = SparseColMatRef::new(a.symbolic(), &self.csc);
        self.factor.as_mut().unwrap().factorize(values)?;
        self.refactor_next = false;
        Ok(())
    }

    /// A fresh numeric factorisation of `a` (symbolic analysis kept while the pattern is).
    pub fn factor_only(&mut self, a: &System) -> Result<(), SimError> {
        self.factorize(a)
    }

    /// x ← F⁻¹ x with the current factor (after [`LinearSolver::factor_only`] or a solve).
    /// `x` holds `cols` ≤ [`MAX_COLS`] right-hand sides column by column.
    pub fn apply_factor(&mut self, x: &mut [f64], cols: usize) {
        assert!(cols <= MAX_COLS && x.len().is_multiple_of(cols.max(1)));
        if let Some(f) = self.factor.as_mut().filter(|f| f.ready) {
            f.solve_cols(x, cols);
        }
    }

    /// Solve A x = b; `x` holds the initial guess on entry.
    pub fn solve(&mut self, a: &System, b: &[f64], x: &mut [f64]) -> Result<SolveStats, SimError> {
        let n = a.n;
        if n == 0 {
            return Ok(SolveStats::default());
        }
        match self.method {
            Method::Direct => {
                self.factorize(a)?;
                x.copy_from_slice(b);
                self.factor.as_mut().unwrap().solve(x);
                Ok(SolveStats {
                    iterations: 1,
                    refactored: true,
                    residual: 0.0,
                })
            }
            Method::PcgFactor => {
                let mut refactored = false;
                if !self.factor.as_ref().is_some_and(|f| f.ready) || self.refactor_next {
                    self.factorize(a)?;
                    refactored = true;
                }
                match self.pcg(a, b, x) {
                    Ok(mut st) => {
                        st.refactored = refactored;
                        if st.iterations > self.refactor_iterations {
                            self.refactor_next = true;
                        }
                        Ok(st)
                    }
                    Err(_) if !refactored => {
                        // the old factor no longer preconditions well: refresh and retry once
                        self.factorize(a)?;
                        let mut st = self.pcg(a, b, x)?;
                        st.refactored = true;
                        Ok(st)
                    }
                    Err(e) => Err(e),
                }
            }
            Method::PcgMultigrid => self.solve_cols(a, b, x, 1),
            Method::PcgJacobi => {
                self.block_inv.clear();
                for nb in 0..n / 3 {
                    let m = a.diagonal_block(nb);
                    let inv = m.try_inverse().ok_or_else(|| {
                        SimError::NotPositiveDefinite("singular diagonal block".into())
                    })?;
                    self.block_inv.push(inv);
                }
                self.pcg(a, b, x)
            }
        }
    }

    /// Solve A X = B for `k` ≤ [`MAX_COLS`] columns (interleaved: unknown i's column c at
    /// i·k + c; `x` holds the initial guesses)
    /// with multigrid CG, one CG per column sharing every pass over the matrix. The stats: the
    /// most iterations and the largest relative residual of any column.
    pub fn solve_cols(
        &mut self,
        a: &System,
        b: &[f64],
        x: &mut [f64],
        k: usize,
    ) -> Result<SolveStats, SimError> {
        assert!(self.method == Method::PcgMultigrid && (1..=MAX_COLS).contains(&k));
        assert!(b.len() == a.n * k && x.len() == b.len());
        if a.n == 0 {
            return Ok(SolveStats::default());
        }
        if self.mg.is_none() {
            let (Some(mesh), Some(size)) = (self.mesh.take(), self.mesh_size) else {
                return Err(SimError::Solver(
                    "pcg-multigrid needs the system's mesh".into(),
                ));
            };
            self.mg = Some(crate::mg::Multigrid::build(
                &mesh,
                size,
                a,
                self.coarsest_blocks,
            ));
        }
        let mg = self.mg.as_mut().unwrap();
        let mut refreshed = false;
        if self.refactor_next || !mg.is_ready() {
            mg.refresh(a)?;
            self.refactor_next = false;
            refreshed = true;
        }
        mg.prepare(a)?;
        // kept for a restart (a buffer reused step after step: no allocation in a step)
        let mut guess = std::mem::take(&mut self.guess);
        guess.clear();
        guess.extend_from_slice(x);
        let stop = Stop {
            tolerance: self.tolerance,
            max_iterations: self.max_iterations,
        };
        let first = self.pcg_cols(a, None, b, x, k, stop);
        self.guess = guess;
        let st = match first {
            Err(_) if !refreshed => {
                // the coarse operators have aged too far: renew them and start again
                self.mg.as_mut().unwrap().refresh(a)?;
                refreshed = true;
                x.copy_from_slice(&self.guess);
                self.pcg_cols(a, None, b, x, k, stop)?
            }
            r => r?,
        };
        if refreshed {
            self.mg_base_iterations = st.iterations;
        } else if st.iterations > self.mg_base_iterations {
            self.refactor_next = true;
        }
        Ok(SolveStats {
            refactored: refreshed,
            ..st
        })
    }

    /// Solve (A − S) X = B for `k` ≤ [`MAX_COLS`] interleaved columns, S = diag(s_b I) with
    /// `shift` one s_b ≥ 0 per node block and A − S positive definite, until `stop`, with
    /// multigrid CG on the hierarchy this solver's last
    /// [`LinearSolver::solve_cols`] prepared on `a` (the same system): the fine level sweeps
    /// A's loaded blocks with the shift, the coarse levels hold A_c − S_c
    /// ([`crate::mg::Multigrid::prepare_shifted`]); the solver's own state (its refresh
    /// schedule) is not changed. An error where no such hierarchy is ready.
    pub fn solve_cols_shifted(
        &mut self,
        (a, shift): (&System, &[f64]),
        b: &[f64],
        x: &mut [f64],
        k: usize,
        stop: Stop,
    ) -> Result<SolveStats, SimError> {
        assert!((1..=MAX_COLS).contains(&k) && shift.len() == a.blocks());
        assert!(b.len() == a.n * k && x.len() == b.len());
        if !self.multigrid_ready() {
            return Err(SimError::Solver(
                "a shifted solve needs a multigrid prepared on its system".into(),
            ));
        }
        self.mg.as_mut().unwrap().prepare_shifted(a, shift)?;
        self.pcg_cols(a, Some(shift), b, x, k, stop)
    }

    /// The last CG's final residuals b − A x, interleaved as its vectors were (unknown i's column
    /// c at i·k + c): the recursively updated ones it stopped on.
    pub fn last_residual(&self) -> &[f64] {
        &self.r[..self.r_len.min(self.r.len())]
    }

    /// Whether a multigrid V-cycle is ready (built, its coarse operators computed and its fine
    /// smoother loaded by the last [`LinearSolver::solve_cols`]).
    /// The multigrid's hierarchy, where one is built.
    pub fn multigrid(&mut self) -> Option<&mut crate::mg::Multigrid> {
        self.mg.as_mut()
    }

    pub fn multigrid_ready(&self) -> bool {
        self.method == Method::PcgMultigrid && self.mg.as_ref().is_some_and(|m| m.is_ready())
    }

    /// `k` preconditioned CGs in lockstep (vectors interleaved: unknown i's column c at
    /// i·k + c) on A − S (A where `shift` is `None`; else S = diag(s_b I) per node block, with
    /// [`crate::mg::Multigrid::apply_shifted`]'s V-cycle): each column its own step lengths and
    /// stopping test, the matrix and the V-cycle applied to all columns at once.
    fn pcg_cols(
        &mut self,
        a: &System,
        shift: Option<&[f64]>,
        b: &[f64],
        x: &mut [f64],
        k: usize,
        Stop {
            tolerance,
            max_iterations,
        }: Stop,
    ) -> Result<SolveStats, SimError> {
        let n = a.n;
        let (mut rv, mut zv) = (std::mem::take(&mut self.r), std::mem::take(&mut self.z));
        let (mut pv, mut apv) = (std::mem::take(&mut self.p), std::mem::take(&mut self.ap));
        // grown, never shrunk: the step's one column and the compliance's six alternate, and
        // each regrowth cleared 5 n values in four vectors (all are written before read)
        let len = n * k;
        for v in [&mut rv, &mut zv, &mut pv, &mut apv] {
            if v.len() < len {
                v.resize(len, 0.0);
            }
        }
        self.r_len = len;
        let (r, z) = (&mut rv[..len], &mut zv[..len]);
        let (p, ap) = (&mut pv[..len], &mut apv[..len]);
        // per-column dot products of interleaved vectors
        let dots = |u: &[f64], v: &[f64]| at_width!(k, col_dots(u, v));
        // y = (A − S) x
        let mul = |mg: &crate::mg::Multigrid, x: &[f64], y: &mut [f64]| {
            mg.mul(a, x, y, k);
            if let Some(s) = shift {
                for ((yb, xb), sb) in y.chunks_exact_mut(3 * k).zip(x.chunks_exact(3 * k)).zip(s) {
                    for (yi, xi) in yb.iter_mut().zip(xb) {
                        *yi -= sb * xi;
                    }
                }
            }
        };
        let cycle = |mg: &mut crate::mg::Multigrid, r: &[f64], z: &mut [f64]| match shift {
            Some(_) => mg.apply_shifted(a, r, z, k),
            None => mg.apply(a, r, z, k),
        };
        let result = (|| {
            let bnorm = dots(b, b).map(f64::sqrt);
            mul(self.mg.as_ref().unwrap(), x, ap);
            for i in 0..n * k {
                r[i] = b[i] - ap[i];
            }
            let mut rnorm = dots(r, r).map(f64::sqrt);
            // a guess worse than none (a warm start from a model that moved away) is dropped
            for c in 0..k {
                if bnorm[c] == 0.0 || rnorm[c] > bnorm[c] {
                    for i in (c..n * k).step_by(k) {
                        x[i] = 0.0;
                        r[i] = b[i];
                    }
                    rnorm[c] = bnorm[c];
                }
            }
            let tol = bnorm.map(|b| tolerance * b);
            let mut done = [true; MAX_COLS];
            for c in 0..k {
                done[c] = rnorm[c] <= tol[c];
            }
            let relative = |rnorm: &[f64; MAX_COLS]| {
                (0..k)
                    .map(|c| {
                        if bnorm[c] > 0.0 {
                            rnorm[c] / bnorm[c]
                        } else {
                            0.0
                        }
                    })
                    .fold(0.0, f64::max)
            };
            if done.iter().all(|d| *d) {
                return Ok(SolveStats {
                    iterations: 0,
                    refactored: false,
                    residual: relative(&rnorm),
                });
            }
            cycle(self.mg.as_mut().unwrap(), r, z);
            p.copy_from_slice(z);
            let mut rz = dots(r, z);
            for it in 1..=max_iterations {
                mul(self.mg.as_ref().unwrap(), p, ap);
                let pap = dots(p, ap);
                let mut alpha = [0.0; MAX_COLS];
                for c in 0..k {
                    if done[c] {
                        continue;
                    }
                    if !(pap[c] > 0.0) {
                        return Err(SimError::NotPositiveDefinite(format!(
                            "pᵀAp = {:e} in CG (column {c})",
                            pap[c]
                        )));
                    }
                    alpha[c] = rz[c] / pap[c];
                }
                // a converged column's alpha is 0: its x and r stay as they are
                at_width!(k, col_steps(x, r, p, ap, &alpha));
                let rr = dots(r, r);
                for c in 0..k {
                    if !done[c] {
                        rnorm[c] = rr[c].sqrt();
                        done[c] = rnorm[c] <= tol[c];
                    }
                }
                if done.iter().all(|d| *d) {
                    return Ok(SolveStats {
                        iterations: it,
                        refactored: false,
                        residual: relative(&rnorm),
                    });
                }
                cycle(self.mg.as_mut().unwrap(), r, z);
                let rz_new = dots(r, z);
                let mut beta = [0.0; MAX_COLS];
                for c in 0..k {
                    if !done[c] {
                        beta[c] = rz_new[c] / rz[c];
                        rz[c] = rz_new[c];
                    }
                }
                at_width!(k, col_directions(p, z, &beta, &done));
            }
            Err(SimError::NoConvergence {
                iterations: max_iterations,
                residual: relative(&rnorm),
            })
        })();
        (self.r, self.z, self.p, self.ap) = (rv, zv, pv, apv);
        result
    }

    fn precondition(&mut self, a: &System, r: &[f64], z: &mut [f64]) {
        match self.method {
            Method::PcgMultigrid => self.mg.as_mut().unwrap().apply(a, r, z, 1),
            Method::PcgJacobi => {
                for (nb, inv) in self.block_inv.iter().enumerate() {
                    let v = inv * nalgebra::Vector3::new(r[3 * nb], r[3 * nb + 1], r[3 * nb + 2]);
                    z[3 * nb..3 * nb + 3].copy_from_slice(v.as_slice());
                }
            }
            _ => {
                z.copy_from_slice(r);
                self.factor.as_mut().unwrap().solve(z);
            }
        }
    }

    fn pcg(&mut self, a: &System, b: &[f64], x: &mut [f64]) -> Result<SolveStats, SimError> {
        let n = a.n;
        let mut r = std::mem::take(&mut self.r);
        let mut z = std::mem::take(&mut self.z);
        let mut p = std::mem::take(&mut self.p);
        let mut ap = std::mem::take(&mut self.ap);
        for v in [&mut r, &mut z, &mut p, &mut ap] {
            v.resize(n, 0.0);
        }
        let bnorm = dot(b, b).sqrt();
        let result = (|| {
            if bnorm == 0.0 {
                x.fill(0.0);
                return Ok(SolveStats::default());
            }
            a.mul(x, &mut ap);
            for i in 0..n {
                r[i] = b[i] - ap[i];
            }
            let tol = self.tolerance * bnorm;
            let mut rnorm = dot(&r, &r).sqrt();
            if rnorm <= tol {
                return Ok(SolveStats {
                    iterations: 0,
                    refactored: false,
                    residual: rnorm / bnorm,
                });
            }
            self.precondition(a, &r, &mut z);
            p.copy_from_slice(&z);
            let mut rz = dot(&r, &z);
            for it in 1..=self.max_iterations {
                a.mul(&p, &mut ap);
                let pap = dot(&p, &ap);
                if !(pap > 0.0) {
                    return Err(SimError::NotPositiveDefinite(format!(
                        "pᵀAp = {pap:e} in CG"
                    )));
                }
                let alpha = rz / pap;
                for i in 0..n {
                    x[i] += alpha * p[i];
                    r[i] -= alpha * ap[i];
                }
                rnorm = dot(&r, &r).sqrt();
                if rnorm <= tol {
                    return Ok(SolveStats {
                        iterations: it,
                        refactored: false,
                        residual: rnorm / bnorm,
                    });
                }
                self.precondition(a, &r, &mut z);
                let rz_new = dot(&r, &z);
                let beta = rz_new / rz;
                rz = rz_new;
                for i in 0..n {
                    p[i] = z[i] + beta * p[i];
                }
            }
            Err(SimError::NoConvergence {
                iterations: self.max_iterations,
                residual: rnorm / bnorm,
            })
        })();
        self.r = r;
        self.z = z;
        self.p = p;
        self.ap = ap;
        result
    }
}

#[inline]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

// The CG's vector operations on `k` interleaved columns (unknown i's column c at i·k + c), with
// the width a constant for the widths the solvers use (one for the step, six for the contact
// model; 0: `k` at run time): the same arithmetic in the same order as the general loop, without
// its per-value loop over the columns (a dynamic width of one left the step's CG a loop of one
// per unknown).

/// `f::<K>(args…, k)` with K = `k` where it is one of the solvers' widths, else 0.
macro_rules! at_width {
    ($k:expr, $f:ident($($a:expr),*)) => {
        match $k {
            1 => $f::<1>($($a),*, 1),
            6 => $f::<6>($($a),*, 6),
            k => $f::<0>($($a),*, k),
        }
    };
}
use at_width;

/// Per-column dot products.
#[inline(always)]
fn col_dots<const K: usize>(u: &[f64], v: &[f64], k: usize) -> [f64; MAX_COLS] {
    let k = if K == 0 { k } else { K };
    let mut d = [0.0; MAX_COLS];
    for (cu, cv) in u.chunks_exact(k).zip(v.chunks_exact(k)) {
        for c in 0..k {
            d[c] += cu[c] * cv[c];
        }
    }
    d
}

/// x += α p, r −= α A p, per column.
#[inline(always)]
fn col_steps<const K: usize>(
    x: &mut [f64],
    r: &mut [f64],
    p: &[f64],
    ap: &[f64],
    alpha: &[f64; MAX_COLS],
    k: usize,
) {
    let k = if K == 0 { k } else { K };
    for ((xi, ri), (pi, api)) in x
        .chunks_exact_mut(k)
        .zip(r.chunks_exact_mut(k))
        .zip(p.chunks_exact(k).zip(ap.chunks_exact(k)))
    {
        for c in 0..k {
            xi[c] += alpha[c] * pi[c];
            ri[c] -= alpha[c] * api[c];
        }
    }
}

/// p ← z + β p in the columns not yet converged.
#[inline(always)]
fn col_directions<const K: usize>(
    p: &mut [f64],
    z: &[f64],
    beta: &[f64; MAX_COLS],
    done: &[bool; MAX_COLS],
    k: usize,
) {
    let k = if K == 0 { k } else { K };
    for (pi, zi) in p.chunks_exact_mut(k).zip(z.chunks_exact(k)) {
        for c in 0..k {
            if !done[c] {
                pi[c] = zi[c] + beta[c] * pi[c];
            }
        }
    }
}

#[cfg(test)]
mod method_names {
    use super::Method;

    #[test]
    fn each_name_parses_back_and_a_bad_one_lists_them() {
        for m in Method::ALL {
            assert_eq!(m.name().parse::<Method>(), Ok(m));
        }
        assert_eq!(
            "magic".parse::<Method>(),
            Err("`magic`: expected pcg-factor, direct, pcg-jacobi or pcg-multigrid".to_string())
        );
    }
}

#[cfg(test)]
mod tests {
    use super::System;
    use crate::grid::NONE;

    /// A chain 0 – 1 – … – (n − 1), each value its own index.
    fn chain(n: u32) -> System {
        let lists: Vec<Vec<u32>> = (0..n)
            .map(|b| (b.saturating_sub(1)..(b + 2).min(n)).collect())
            .collect();
        let mut a = System::from_block_pattern(&lists);
        for (i, v) in a.values.iter_mut().enumerate() {
            *v = i as f64;
        }
        a
    }

    /// Node 1 goes (node 7 takes its number, as a swap-remove): the columns the change
    /// reached are rewritten, the others keep their slots and values, and the diagonal
    /// follows.
    #[test]
    fn an_edit_rewrites_only_the_columns_it_names() {
        let mut a = chain(8);
        let kept: Vec<(usize, Vec<f64>)> = (3..6)
            .map(|b| (a.column_start(b), a.column_values(b).to_vec()))
            .collect();
        let (start2, values2) = (a.column_start(2), a.column_values(2).to_vec());
        let id = a.pattern_id();
        let set: [(u32, &[u32]); 4] = [(0, &[0]), (1, &[1, 6]), (2, &[2, 3]), (6, &[1, 5, 6])];
        a.edit(7, &[(1, NONE), (7, 1)], set);
        let mut want = chain(8).columns();
        want.truncate(7);
        for (d, l) in set {
            want[d as usize] = l.to_vec();
        }
        assert_eq!(a.columns(), want);
        assert_eq!((a.n, a.compactions), (21, 0));
        assert_ne!(a.pattern_id(), id);
        // the columns it did not name kept slots and values; column 2 shrank in place
        for (b, (s, v)) in (3..6).zip(kept) {
            assert_eq!((a.column_start(b), a.column_values(b)), (s, &v[..]));
        }
        assert_eq!(a.column_start(2), start2);
        assert_eq!(a.column_values(2), &values2[..18]);
        for b in 0..7 {
            let s = a.slot(b as u32, b as u32).unwrap();
            assert_eq!(a.diag[3 * b + 1], System::at(s, 1, 1));
        }
        // the old column 7 (at slot 20) came with its values to number 1
        assert_eq!(a.values[System::at(a.column_start(1), 0, 0)], 9.0 * 20.0);
    }

    /// Where the holes pass a quarter of the slots, the columns are packed again, their
    /// values with them.
    #[test]
    fn an_edit_packs_the_holes_away_with_the_values() {
        let mut a = chain(4);
        let values2 = a.column_values(2).to_vec();
        a.edit(
            3,
            &[(1, NONE), (3, 1)],
            [(0, &[0u32][..]), (1, &[1, 2]), (2, &[1, 2])],
        );
        assert_eq!(a.columns(), vec![vec![0], vec![1, 2], vec![1, 2]]);
        assert_eq!(
            (a.compactions, a.pattern().holes(), a.pattern().slots()),
            (1, 0, 5)
        );
        // column 2 was [1, 2, 3] and shrank in place to [1, 2]: its first two blocks' values
        assert_eq!(a.column_values(2), &values2[..18]);
        assert_eq!(a.values.len(), 9 * 5 + 1);
        for b in 0..3 {
            let s = a.slot(b as u32, b as u32).unwrap();
            assert_eq!(a.diag[3 * b], System::at(s, 0, 0));
        }
    }

    #[test]
    #[should_panic(expected = "blocks (0, 1) and (1, 0): a symmetric pattern")]
    fn an_edit_that_leaves_a_column_naming_a_changed_one_is_refused() {
        // column 0 still names 1, whose new list does not name it
        chain(4).edit(3, &[(1, NONE), (3, 1)], [(1, &[1u32, 2][..]), (2, &[1, 2])]);
    }

    #[test]
    #[should_panic(expected = "a symmetric pattern")]
    fn an_asymmetric_edit_is_refused() {
        chain(4).edit(4, &[], [(2, &[2u32, 3][..])]);
    }

    #[test]
    #[should_panic(expected = "renumbered or new, not set")]
    fn a_renumbered_column_must_be_set() {
        chain(4).edit(3, &[(1, NONE), (3, 1)], [(0, &[0u32][..]), (2, &[1, 2])]);
    }
}
