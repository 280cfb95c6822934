//! Multigrid over the branched grid's own levels (issue 16): the preconditioner of
//! [`crate::solver::Method::PcgMultigrid`].
//!
//! The branched grid is already a geometric hierarchy: a level-(L+1) cell holds 2³ level-L cells,
//! and the paper's direct condensation K_parent = Hᵀ K_children H (eq. 2) *is* the Galerkin
//! coarsening of multigrid. Here the same construction is applied to the simulation's own
//! elements, one level up at a time:
//!
//! - **Coarse elements**: inside each coarse cell (edge 2^(L+k) voxels), one coarse element per
//!   connected component of the finer elements in it (connected: sharing a node). Superimposed
//!   elements stay apart, exactly as the grid keeps a cell's separate pieces apart (§2.1): a cut
//!   that separates two pieces separates their coarse functions too.
//! - **Coarse nodes**: coarse corners are shared only where a finer node lying on the common
//!   face (edge, corner) of two coarse elements belongs to both: union-find over the corners that
//!   interpolate that node.
//! - **Prolongation P**: each finer unknown takes the trilinear interpolation of its coarse
//!   element's corners at its lattice position (H of eq. 2, column by column). The corner union
//!   makes the value independent of which coarse element containing the node is asked.
//! - **Coarse operator**: A_c = Pᵀ A P, computed from the assembled system (mass, stiffness and
//!   the contact springs: the operator actually solved, Galerkin), level by level down to a
//!   coarsest one that is factorised directly.
//! - **Cycle**: a V-cycle with symmetric block Gauss–Seidel (forward before, backward after the
//!   coarse correction), so the preconditioner is symmetric positive definite and CG applies.
//!
//! Corotational systems change slowly; the coarse operators (and the coarsest factor) are
//! refreshed only when the CG iterations say the preconditioner has aged, while the smoother
//! always works on the current system.

use crate::error::SimError;
use crate::grid::{UnionFind, NONE};
use crate::lists::Lists;
use crate::solver::{Factor, System};
use nalgebra::{Matrix3, Vector3};

mod update;
pub use update::MeshChange;

/// One element of a level's mesh: lower corner and edge in voxels, corner nodes in
/// [`crate::hex::corner`] order.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MeshElement {
    pub origin: [u32; 3],
    pub size: u32,
    pub nodes: [u32; 8],
}

/// A level's mesh, what coarsening needs: its elements, each node's lattice position (voxels)
/// and unknown (node block of the system; [`NONE`] for fixed and hanging nodes).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    pub elements: Vec<MeshElement>,
    pub lattice: Vec<[u32; 3]>,
    pub unknown: Vec<u32>,
    pub unknowns: usize,
    /// The system couples only unknowns of a common element (no hanging node's constraint
    /// reaches a master outside its element): a coarser level's Galerkin pattern is then within
    /// its own elements' ([`element_pattern`]), true of every coarser level too.
    pub conforming: bool,
}

/// Levels are added while the coarser one has more than this many node blocks (3 dofs each):
/// below it the direct factorisation is cheaper than another level (the 1 mm brain: levels of
/// 11,562 / 2,058 / 444 dofs solved 20 % faster than stopping at 2,058; with the coarse
/// operators renewed more often (`LinearSolver`'s rule), a fourth level of 378 dofs under the
/// 684 of the cut brain's third: +3 to +7 % steps/s, the same iterations).
pub const COARSEST_BLOCKS: usize = 80;

/// Gauss–Seidel sweeps before and after each coarse correction. Measured on the 1 mm brain
/// (11,562 dofs, 3 levels; `incise bench sim --scene brain-1mm --method pcg-multigrid`): 1 sweep
/// 12.8 CG iterations a step, 2: 6.7, 3: 5.4 (the fastest solve), 4: 4.4, 6: 3.6.
pub const SWEEPS: usize = 3;

/// Gauss–Seidel sweeps before and after the correction on the coarser levels. The 1 mm brain's
/// first coarse level has a sixth of the fine level's 3×3 blocks (13,906 of 82,798); measured
/// there (`incise bench sim --scene brain-1mm`), CG iterations a step with 3 / 2 / 1 sweeps on
/// the coarse levels: 5.84 / 5.83 / 5.91. One is too few where there are more levels: the bar of
/// `tests/multigrid.rs` then needs 9 / 12 / 14 iterations at 2 / 4 / 8 elements through its
/// thickness (8 / 9 / 10 with two, 8 / 9 / 9 with three).
pub const COARSE_SWEEPS: usize = 2;

/// `s.f::<M>(args…, m)` with m = 3k a node's values in `k` columns, M = m where `k` is one of
/// the cycles' widths (one for the step, six for the contact model), else 0 (m at run time).
macro_rules! node_width {
    ($k:expr, $s:ident . $f:ident($($a:expr),*)) => {
        match $k {
            1 => $s.$f::<3>($($a),*, 3),
            6 => $s.$f::<18>($($a),*, 18),
            k => $s.$f::<0>($($a),*, 3 * k),
        }
    };
}

/// The prolongation from a coarse level's unknowns to a finer one's, node block by node block
/// (the same weight on x, y and z), and its transpose: P's rows (finer unknown → (coarse
/// unknown, weight), coarse ascending) and columns (coarse unknown → (finer unknown, weight),
/// finer ascending), each [`Lists`] that a topology change rewrites where it reached
/// ([`Transfer::update`]).
#[derive(Clone, Debug, Default)]
pub struct Transfer {
    to: Lists<(u32, f64)>,
    from: Lists<(u32, f64)>,
    pub coarse: usize,
}

impl Transfer {
    /// Finer unknowns (rows).
    pub fn rows(&self) -> usize {
        self.to.count()
    }

    fn from_rows(rows: &[Vec<(u32, f64)>], coarse: usize) -> Self {
        let mut cols: Vec<Vec<(u32, f64)>> = vec![Vec::new(); coarse];
        for (f, r) in rows.iter().enumerate() {
            for &(c, w) in r {
                cols[c as usize].push((f as u32, w));
            }
        }
        Self {
            to: Lists::packed(rows.iter().map(Vec::as_slice)),
            from: Lists::packed(cols.iter().map(Vec::as_slice)),
            coarse,
        }
    }

    /// P after a topology change, where it reached: the finer unknowns renumbered
    /// (`fine_moves`, as [`Lists::relabel`]) and the coarse ones (`coarse_moves`; `coarse` of
    /// them), the rows `changed` (and the `created` finer unknowns') set from `rows` (P's
    /// rows, all of them current). A column is made again where a row that changed, moved or
    /// went named it, before or after, and where its own number changed; from its old finer
    /// unknowns renumbered and the changed rows, each weighed by its current row.
    #[allow(clippy::too_many_arguments)]
    fn update(
        &mut self,
        rows: &[Vec<(u32, f64)>],
        fine_moves: &[(u32, u32)],
        created: &[u32],
        changed: &[u32],
        coarse: usize,
        coarse_moves: &[(u32, u32)],
        coarse_created: &[u32],
    ) {
        use rustc_hash::{FxHashMap, FxHashSet};
        let coarse_new: FxHashMap<u32, u32> = coarse_moves.iter().copied().collect();
        let cnew = |c: u32| coarse_new.get(&c).copied().unwrap_or(c);
        let fine_new: FxHashMap<u32, u32> = fine_moves.iter().copied().collect();
        // the columns to make again, in the new coarse numbers
        let mut cols: FxHashSet<u32> = coarse_created.iter().copied().collect();
        cols.extend(coarse_moves.iter().map(|m| m.1).filter(|&c| c != NONE));
        for &(b, _) in fine_moves {
            cols.extend(self.to.get(b as usize).iter().map(|x| cnew(x.0)));
        }
        self.to.relabel(rows.len(), fine_moves);
        let mut set: Vec<u32> = changed.iter().chain(created).copied().collect();
        set.sort_unstable();
        set.dedup();
        for &f in &set {
            // its old row (renumbered with it), then its new one
            cols.extend(self.to.get(f as usize).iter().map(|x| cnew(x.0)));
            self.to.set(f as usize, &rows[f as usize]);
            cols.extend(rows[f as usize].iter().map(|x| x.0));
        }
        cols.remove(&NONE);
        self.from.relabel(coarse, coarse_moves);
        let mut by_col: FxHashMap<u32, Vec<u32>> = FxHashMap::default();
        for &f in &set {
            for &(c, _) in &rows[f as usize] {
                by_col.entry(c).or_default().push(f);
            }
        }
        let mut cols: Vec<u32> = cols.into_iter().collect();
        cols.sort_unstable();
        for c in cols {
            let mut list: Vec<(u32, f64)> = Vec::new();
            let old = self.from.get(c as usize).iter().map(|x| x.0);
            let candidates = old
                .map(|f| fine_new.get(&f).copied().unwrap_or(f))
                .filter(|&f| f != NONE)
                .chain(by_col.get(&c).into_iter().flatten().copied());
            for f in candidates {
                let row = &rows[f as usize];
                if let Ok(k) = row.binary_search_by_key(&c, |x| x.0) {
                    list.push((f, row[k].1));
                }
            }
            list.sort_unstable_by_key(|x| x.0);
            list.dedup_by_key(|x| x.0);
            self.from.set(c as usize, &list);
        }
        for l in [&mut self.to, &mut self.from] {
            if l.wants_compaction() {
                l.compact_with(|_, _, _| {});
            }
        }
        self.coarse = coarse;
    }

    /// Finer unknown `f`'s row: (coarse unknown, weight).
    pub fn row(&self, f: usize) -> &[(u32, f64)] {
        self.to.get(f)
    }

    fn col(&self, c: usize) -> &[(u32, f64)] {
        self.from.get(c)
    }

    /// rc = Pᵀ r, for `k` columns (interleaved: unknown i's column c at i·k + c).
    fn restrict(&self, r: &[f64], rc: &mut [f64], k: usize) {
        // a node's values as a fixed-size array where the width is a cycle's (the same
        // arithmetic in the same order: no bounds check or loop count a weight)
        node_width!(k, self.restrict_w(r, rc))
    }

    fn restrict_w<const M: usize>(&self, r: &[f64], rc: &mut [f64], m: usize) {
        assert!(r.len() >= self.rows() * m && rc.len() >= self.coarse * m);
        for c in 0..self.coarse {
            let out = &mut rc[c * m..(c + 1) * m];
            if M > 0 {
                let out: &mut [f64; M] = out.try_into().unwrap();
                let mut acc = [0.0; M];
                for &(f, w) in self.col(c) {
                    let v: &[f64; M] = r[f as usize * M..][..M].try_into().unwrap();
                    for i in 0..M {
                        acc[i] += w * v[i];
                    }
                }
                *out = acc;
                continue;
            }
            out.fill(0.0);
            for &(f, w) in self.col(c) {
                let f = f as usize * m;
                for (o, v) in out.iter_mut().zip(&r[f..f + m]) {
                    *o += w * v;
                }
            }
        }
    }

    /// x += P ec, for `k` columns (interleaved).
    fn prolong_add(&self, ec: &[f64], x: &mut [f64], k: usize) {
        node_width!(k, self.prolong_add_w(ec, x))
    }

    fn prolong_add_w<const M: usize>(&self, ec: &[f64], x: &mut [f64], m: usize) {
        assert!(x.len() >= self.rows() * m && ec.len() >= self.coarse * m);
        for f in 0..self.rows() {
            let out = &mut x[f * m..(f + 1) * m];
            if M > 0 {
                let out: &mut [f64; M] = out.try_into().unwrap();
                for &(c, w) in self.row(f) {
                    let v: &[f64; M] = ec[c as usize * M..][..M].try_into().unwrap();
                    for i in 0..M {
                        out[i] += w * v[i];
                    }
                }
                continue;
            }
            for &(c, w) in self.row(f) {
                let c = c as usize * m;
                for (o, v) in out.iter_mut().zip(&ec[c..c + m]) {
                    *o += w * v;
                }
            }
        }
    }
}

/// A lattice point (voxels) or cell as one key (each coordinate under 2²¹).
fn pack(p: [u32; 3]) -> u64 {
    p[0] as u64 | (p[1] as u64) << 21 | (p[2] as u64) << 42
}

/// Per node, the keys met so far with the first value met at each: a short linked list per
/// node in one array (what a map keyed by (node, key) did, without hashing).
struct NodeLists {
    head: Vec<u32>,
    /// (key, first value, next entry of the same node)
    entries: Vec<(u64, u32, u32)>,
}

impl NodeLists {
    fn new(nodes: usize, capacity: usize) -> Self {
        Self {
            head: vec![NONE; nodes],
            entries: Vec::with_capacity(capacity),
        }
    }

    /// The first value met at (node, key), or None (and `value` is it from now on).
    fn first_or_insert(&mut self, node: u32, key: u64, value: u32) -> Option<u32> {
        let mut k = self.head[node as usize];
        while k != NONE {
            let (kk, v, next) = self.entries[k as usize];
            if kk == key {
                return Some(v);
            }
            k = next;
        }
        self.entries.push((key, value, self.head[node as usize]));
        self.head[node as usize] = (self.entries.len() - 1) as u32;
        None
    }
}

/// One level coarser, cells of edge `size` voxels: its mesh and the prolongation from it.
pub fn coarsen(fine: &Mesh, size: u32) -> (Mesh, Transfer) {
    let (coarse, rows, _) = coarsen_parts(fine, size);
    let p = Transfer::from_rows(&rows, coarse.unknowns);
    (coarse, p)
}

/// P's rows: for each finer unknown, (coarse unknown, weight), ascending.
type Rows = Vec<Vec<(u32, f64)>>;

/// [`coarsen`]'s mesh, P's rows and the coarse element of each finer element.
fn coarsen_parts(fine: &Mesh, size: u32) -> (Mesh, Rows, Vec<u32>) {
    let ne = fine.elements.len();
    let cell_of = |e: &MeshElement| -> [u32; 3] { std::array::from_fn(|d| e.origin[d] / size) };
    // components of the finer elements inside each coarse cell: elements sharing a node
    // (the first element met at each (cell, node) joins the later ones: a short list per node,
    // no map — a node has a few elements)
    let mut uf = UnionFind::new(ne);
    let mut seen = NodeLists::new(fine.lattice.len(), 8 * ne);
    for (i, e) in fine.elements.iter().enumerate() {
        let c = pack(cell_of(e));
        for &n in &e.nodes {
            if let Some(first) = seen.first_or_insert(n, c, i as u32) {
                uf.union(first as usize, i);
            }
        }
    }
    let mut coarse_of = vec![NONE; ne];
    let mut roots = vec![NONE; ne];
    let mut origins: Vec<[u32; 3]> = Vec::new();
    for (i, e) in fine.elements.iter().enumerate() {
        let r = uf.find(i);
        if roots[r] == NONE {
            let c = cell_of(e);
            origins.push(std::array::from_fn(|d| c[d] * size));
            roots[r] = (origins.len() - 1) as u32;
        }
        coarse_of[i] = roots[r];
    }
    let nc = origins.len();
    // corner slots (8 per coarse element), shared where a finer node on their common boundary
    // belongs to both coarse elements
    let mut slots = UnionFind::new(8 * nc);
    let mut at = NodeLists::new(fine.lattice.len(), 8 * ne);
    // the coarse elements met at each finer node (its corners are merged once for each: the
    // finer elements of one coarse element that share the node would repeat the same unions)
    let mut met = NodeLists::new(fine.lattice.len(), 8 * ne);
    // (coarse element, local coordinates ×size) of each finer node, from its first element
    let mut owner: Vec<(u32, [u32; 3])> = vec![(NONE, [0; 3]); fine.lattice.len()];
    for (i, e) in fine.elements.iter().enumerate() {
        let ce = coarse_of[i];
        let o = origins[ce as usize];
        for &n in &e.nodes {
            let p = fine.lattice[n as usize];
            let u: [u32; 3] = std::array::from_fn(|d| p[d] - o[d]);
            if owner[n as usize].0 == NONE {
                owner[n as usize] = (ce, u);
            }
            if u.iter().all(|&x| x != 0 && x != size) {
                continue; // inside: no other coarse element can hold it
            }
            if met.first_or_insert(n, ce as u64, ce).is_some() {
                continue;
            }
            for c in 0..8 {
                let b = crate::hex::corner(c);
                if (0..3).any(|d| (u[d] == 0 && b[d] == 1) || (u[d] == size && b[d] == 0)) {
                    continue; // zero weight at this node
                }
                let q: [u32; 3] = std::array::from_fn(|d| o[d] + b[d] as u32 * size);
                let slot = 8 * ce + c as u32;
                if let Some(first) = at.first_or_insert(n, pack(q), slot) {
                    slots.union(first as usize, slot as usize);
                }
            }
        }
    }
    // coarse nodes: the slots' roots, numbered in order of appearance
    let mut node_of_root = vec![NONE; 8 * nc];
    let mut lattice = Vec::new();
    let mut elements = Vec::with_capacity(nc);
    for (ce, o) in origins.iter().enumerate() {
        let mut nodes = [0u32; 8];
        for (c, node) in nodes.iter_mut().enumerate() {
            let r = slots.find(8 * ce + c);
            if node_of_root[r] == NONE {
                let b = crate::hex::corner(c);
                lattice.push(std::array::from_fn(|d| o[d] + b[d] as u32 * size));
                node_of_root[r] = (lattice.len() - 1) as u32;
            }
            *node = node_of_root[r];
        }
        elements.push(MeshElement {
            origin: *o,
            size,
            nodes,
        });
    }
    // P's rows: every finer unknown, trilinear in its coarse element
    let mut rows: Vec<Vec<(u32, f64)>> = vec![Vec::new(); fine.unknowns];
    let mut referenced = vec![false; lattice.len()];
    for (n, &u) in fine.unknown.iter().enumerate() {
        if u == NONE {
            continue;
        }
        let (ce, l) = owner[n];
        if ce == NONE {
            continue; // a node no element holds any more: the smoother alone reaches it
        }
        let t: [f64; 3] = std::array::from_fn(|d| l[d] as f64 / size as f64);
        let row = &mut rows[u as usize];
        for c in 0..8 {
            let w = crate::hex::shape_value(c, t);
            if w == 0.0 {
                continue;
            }
            let cn = elements[ce as usize].nodes[c];
            referenced[cn as usize] = true;
            match row.iter_mut().find(|(k, _)| *k == cn) {
                Some(x) => x.1 += w,
                None => row.push((cn, w)),
            }
        }
    }
    // coarse unknowns: the coarse nodes some finer unknown interpolates
    let mut unknown = vec![NONE; lattice.len()];
    let mut unknowns = 0;
    for (n, r) in referenced.iter().enumerate() {
        if *r {
            unknown[n] = unknowns as u32;
            unknowns += 1;
        }
    }
    for r in &mut rows {
        for x in r.iter_mut() {
            x.0 = unknown[x.0 as usize];
        }
        r.sort_unstable_by_key(|x| x.0);
    }
    (
        Mesh {
            elements,
            lattice,
            unknown,
            unknowns,
            conforming: fine.conforming,
        },
        rows,
        coarse_of,
    )
}

/// A block pattern that holds Pᵀ A P's where the finer mesh is conforming: every pair of
/// unknowns of a coarse element. Why it holds it: A couples finer unknowns i, j only within a
/// finer element F, F lies in one coarse element C, and P's row of a finer node interpolates
/// from corners of every coarse element that holds it (the corners are merged where a finer
/// node on their common boundary belongs to both, [`coarsen`]), so P(i), P(j) ⊆ nodes(C). A few
/// blocks more than the product's (pairs no finer unknown weights), zeros in A_c; a pass over
/// the coarse elements instead of one over every finer block for each coarse node (on the 1 mm
/// brain, 2 ms of each hierarchy's build).
fn element_pattern(coarse: &Mesh) -> Vec<Vec<u32>> {
    let mut out: Vec<Vec<u32>> = vec![Vec::new(); coarse.unknowns];
    for el in &coarse.elements {
        let u = el.nodes.map(|n| coarse.unknown[n as usize]);
        for &a in u.iter().filter(|&&a| a != NONE) {
            out[a as usize].extend(u.iter().filter(|&&b| b != NONE));
        }
    }
    for l in &mut out {
        l.sort_unstable();
        l.dedup();
    }
    out
}

/// The block pattern of Pᵀ A P: coarse J couples to every I reached through A's pattern.
fn galerkin_pattern(a: &System, p: &Transfer) -> Vec<Vec<u32>> {
    let mut mark = vec![NONE; p.coarse];
    let mut out = Vec::with_capacity(p.coarse);
    for cj in 0..p.coarse {
        let mut list = Vec::new();
        for &(j, _) in p.col(cj) {
            for &i in a.block_column(j as usize) {
                for &(ci, _) in p.row(i as usize) {
                    if mark[ci as usize] != cj as u32 {
                        mark[ci as usize] = cj as u32;
                        list.push(ci);
                    }
                }
            }
        }
        list.sort_unstable();
        out.push(list);
    }
    out
}

/// Pᵀ A P for one level's patterns in two passes (A_c's pattern from [`galerkin_pattern`]), what
/// [`Multigrid::refresh`] runs each time the coarse operators age. A one-pass sum meets each fine
/// block once for each pair of coarse nodes interpolating its row and column (~3.4² on a 2:1
/// lattice: a renewal took twice as long on the 1 mm brain); here
/// U = Pᵀ A is summed first, one fine column at a time (~3.4 a block), then A_c = U P (~3.4 an
/// entry of U, the upper half only), with the places of its sums in A_c listed when the
/// hierarchy is built.
struct GalerkinPlan {
    /// U's column i (fine node block i): the coarse blocks cj, ascending.
    u_nb: Lists<u32>,
    /// U's blocks, 9 values each by columns, at `u_nb`'s slots (scratch).
    u: Vec<f64>,
    /// For each fine i, each (ci, w) of P's row i, each cj of U's column i with cj ≤ ci, in that
    /// order: block (cj, ci)'s index in A_c's block column ci (relative to the column's start:
    /// a column of A_c whose pattern stayed keeps its places, [`GalerkinPlan::update`]); list
    /// i is fine column i's.
    place: Lists<u32>,
}

impl GalerkinPlan {
    fn new(a: &System, p: &Transfer, ac: &System) -> Self {
        let mut u_lists: Vec<Vec<u32>> = Vec::with_capacity(a.blocks());
        let mut places: Vec<Vec<u32>> = Vec::with_capacity(a.blocks());
        for i in 0..a.blocks() {
            let (us, ps) = Self::column(a, p, ac, i);
            u_lists.push(us);
            places.push(ps);
        }
        let u_nb = Lists::packed(u_lists.iter().map(Vec::as_slice));
        Self {
            u: vec![0.0; 9 * u_nb.slots()],
            u_nb,
            place: Lists::packed(places.iter().map(Vec::as_slice)),
        }
    }

    /// Fine column i's part of the plan: U's column (the coarse blocks P's rows of A's column
    /// i reach, ascending) and the places of its sums.
    fn column(a: &System, p: &Transfer, ac: &System, i: usize) -> (Vec<u32>, Vec<u32>) {
        let mut us: Vec<u32> = a
            .block_column(i)
            .iter()
            .flat_map(|&j| p.row(j as usize).iter().map(|x| x.0))
            .collect();
        us.sort_unstable();
        us.dedup();
        let mut places = Vec::new();
        for &(ci, _) in p.row(i) {
            // both ascending: one walk along A_c's column instead of a search for each
            let col = ac.block_column(ci as usize);
            let mut k = 0;
            for &cj in us.iter().take_while(|&&cj| cj <= ci) {
                while col[k] < cj {
                    k += 1;
                }
                assert!(col[k] == cj, "A_c's pattern holds U P's");
                places.push(k as u32);
            }
        }
        (us, places)
    }

    /// The plan for new patterns (after [`Multigrid::update`]): the fine columns renumbered as
    /// the unknowns were (`moves`, as [`Lists::relabel`]; `count` of them), the `dirty` ones
    /// (every one new besides) made again. Every other column keeps its part: its A column, the
    /// P rows that column reaches and the A_c columns its P row names kept their patterns
    /// (renumbered only as a whole).
    fn update(
        &mut self,
        a: &System,
        p: &Transfer,
        ac: &System,
        moves: &[(u32, u32)],
        dirty: &[u32],
    ) {
        let count = a.blocks();
        self.u_nb.relabel(count, moves);
        self.place.relabel(count, moves);
        for &i in dirty {
            let (us, ps) = Self::column(a, p, ac, i as usize);
            self.u_nb.set(i as usize, &us);
            self.place.set(i as usize, &ps);
        }
        for l in [&mut self.u_nb, &mut self.place] {
            if l.wants_compaction() {
                l.compact_with(|_, _, _| {});
            }
        }
        self.u.resize(9 * self.u_nb.slots(), 0.0);
    }

    /// A_c ← Pᵀ A P, A symmetric (A_c's lower blocks mirrored from its upper ones). `slot` is
    /// scratch of A_c's size.
    fn apply(&mut self, a: &System, p: &Transfer, ac: &mut System, slot: &mut Vec<u32>) {
        // the patterns it was made for (a new pattern builds a new hierarchy)
        debug_assert!(self.u_nb.count() == a.blocks() && ac.blocks() == p.coarse);
        slot.clear();
        slot.resize(p.coarse, NONE);
        for i in 0..a.blocks() {
            self.u_column(a, p, i, slot);
        }
        ac.values.fill(0.0);
        for i in 0..a.blocks() {
            self.add_column(p, ac, i, None);
        }
        mirror_upper(ac);
    }

    /// [`GalerkinPlan::apply`] for A_c's columns marked in `cols` only, the others kept (after
    /// [`Multigrid::update`]: the columns the change reached renewed, the rest as the last
    /// renewal left them): the fine columns whose P row names a marked one, each summed as the
    /// full product sums it (the same values, bit for bit, in the marked columns).
    fn apply_columns(
        &mut self,
        a: &System,
        p: &Transfer,
        ac: &mut System,
        slot: &mut Vec<u32>,
        marked: &[u32],
        cols: &[bool],
    ) {
        debug_assert!(self.u_nb.count() == a.blocks() && ac.blocks() == p.coarse);
        // u_column writes each entry it reads: grown, not cleared (no pass over the level)
        if slot.len() < p.coarse {
            slot.resize(p.coarse, NONE);
        }
        let mut support: Vec<u32> = Vec::new();
        for &ci in marked {
            let ci = ci as usize;
            support.extend(p.col(ci).iter().map(|x| x.0));
            let (s, e) = (ac.column_start(ci), ac.pattern().end(ci));
            for k in s..e {
                if ac.pattern().data()[k] as usize <= ci {
                    let at = System::at(k, 0, 0);
                    ac.values[at..at + 9].fill(0.0);
                }
            }
        }
        support.sort_unstable();
        support.dedup();
        for &i in &support {
            self.u_column(a, p, i as usize, slot);
            self.add_column(p, ac, i as usize, Some(cols));
        }
        mirror_columns(ac, marked);
    }

    /// U(cj, i) = Σ_j P(j, cj) A(j, i) for fine column i (A(j, i) is column i's block at j).
    #[inline]
    fn u_column(&mut self, a: &System, p: &Transfer, i: usize, slot: &mut [u32]) {
        let (s, e) = (self.u_nb.start(i), self.u_nb.end(i));
        for (k, &cj) in self.u_nb.get(i).iter().enumerate() {
            slot[cj as usize] = (s + k) as u32;
        }
        let u = &mut self.u[9 * s..9 * e];
        u.fill(0.0);
        for (&j, v) in a
            .block_column(i)
            .iter()
            .zip(a.column_values(i).chunks_exact(9))
        {
            // blk[c][r] = A(3j + r, 3i + c)
            let blk: [[f64; 3]; 3] = std::array::from_fn(|c| [v[c], v[3 + c], v[6 + c]]);
            for &(cj, wj) in p.row(j as usize) {
                let o = 9 * (slot[cj as usize] as usize - s);
                let ub = &mut u[o..o + 9];
                for c in 0..3 {
                    for r in 0..3 {
                        ub[3 * c + r] += wj * blk[c][r];
                    }
                }
            }
        }
    }

    /// A_c(cj, ci) += U(cj, i) P(i, ci), cj ≤ ci, for fine column i (into the columns marked
    /// in `cols`, or every one).
    #[inline]
    fn add_column(&self, p: &Transfer, ac: &mut System, i: usize, cols: Option<&[bool]>) {
        let s = self.u_nb.start(i);
        let places = self.place.get(i);
        let mut q = 0;
        for &(ci, wi) in p.row(i) {
            let ci = ci as usize;
            let base = ac.column_start(ci);
            let skip = cols.is_some_and(|c| !c[ci]);
            for (k, &cj) in self.u_nb.get(i).iter().enumerate() {
                if cj as usize > ci {
                    break;
                }
                let at = System::at(base + places[q] as usize, 0, 0);
                q += 1;
                if skip {
                    continue;
                }
                let ub = &self.u[9 * (s + k)..9 * (s + k) + 9];
                // U's block by columns (ub[3c + r]: row r), A_c's by rows
                let v = &mut ac.values[at..at + 9];
                for c in 0..3 {
                    for r in 0..3 {
                        v[3 * r + c] += wi * ub[3 * c + r];
                    }
                }
            }
        }
        debug_assert_eq!(q, places.len());
    }
}

/// A symmetric block system's entries below the diagonal from those above: block (cj, ci),
/// ci < cj, in column ci, is block (ci, cj)ᵀ, in column cj; a diagonal block's lower
/// triangle is its upper one's mirror.
fn mirror_upper(ac: &mut System) {
    for ci in 0..ac.blocks() {
        mirror_diagonal(ac, ci);
        let (s, e) = (ac.column_start(ci), ac.pattern().end(ci));
        for k in s..e {
            let cj = ac.pattern().data()[k];
            if cj as usize > ci {
                mirror_block(ac, cj, ci as u32);
            }
        }
    }
}

/// [`mirror_upper`] where only the upper blocks of the columns in `cols` changed (a partial
/// renewal's): each such column's own lower blocks from the upper ones of the columns they
/// name, and the lower blocks its upper ones mirror into (in the columns before it).
fn mirror_columns(ac: &mut System, cols: &[u32]) {
    for &ci in cols {
        mirror_diagonal(ac, ci as usize);
        let (s, e) = (ac.column_start(ci as usize), ac.pattern().end(ci as usize));
        for k in s..e {
            let cj = ac.pattern().data()[k];
            if cj > ci {
                mirror_block(ac, cj, ci);
            } else if cj < ci {
                mirror_block(ac, ci, cj);
            }
        }
    }
}

/// Block (`row`, `col`), `col` < `row` (below the diagonal, in column `col`), from block
/// (`col`, `row`)ᵀ in column `row`.
#[inline]
fn mirror_block(ac: &mut System, row: u32, col: u32) {
    let (Some(below), Some(above)) = (ac.slot(row, col), ac.slot(col, row)) else {
        unreachable!("a symmetric pattern");
    };
    let (below, above) = (System::at(below, 0, 0), System::at(above, 0, 0));
    for c in 0..3 {
        for r in 0..3 {
            // (row 3·row + r, col 3·col + c) = (row 3·col + c, col 3·row + r)
            ac.values[below + 3 * r + c] = ac.values[above + 3 * c + r];
        }
    }
}

/// Diagonal block `b`'s lower triangle from its upper one.
#[inline]
fn mirror_diagonal(ac: &mut System, b: usize) {
    let d = ac.diag[3 * b];
    for c in 0..3 {
        for r in c + 1..3 {
            // (3b + r, 3b + c) = (3b + c, 3b + r)
            ac.values[d + 3 * r + c] = ac.values[d + 3 * c + r];
        }
    }
}

/// The inverse of each node's 3×3 diagonal block (the smoother's).
fn diagonal_inverses(a: &System, out: &mut Vec<Matrix3<f64>>) -> Result<(), SimError> {
    out.clear();
    for b in 0..a.blocks() {
        out.push(diagonal_inverse(a.diagonal_block(b), b)?);
    }
    Ok(())
}

/// Node `b`'s diagonal block `d` inverted, or why not.
fn diagonal_inverse(d: Matrix3<f64>, b: usize) -> Result<Matrix3<f64>, SimError> {
    let inv = d.try_inverse().filter(|m| m.iter().all(|x| x.is_finite()));
    inv.ok_or_else(|| SimError::NotPositiveDefinite(format!("singular diagonal block at node {b}")))
}

/// A level's operator as the smoother reads it: each node block row's 3×3 blocks one after the
/// other in the block pattern's order, each stored by rows padded to four (row i at
/// `[4i, 4i + 3)`: one row times the neighbour's x, padded to four, is one 4-wide product), in single
/// precision (the V-cycle is only a preconditioner: CG keeps its residual in double precision
/// against the double-precision matrix, so the tolerance holds; the smoother streams half the
/// bytes), and the inverse of each diagonal block.
#[derive(Default)]
struct Smoother {
    blocks: Vec<f32>,
    dinv: Vec<Matrix3<f64>>,
    /// The pattern `blocks` were loaded in ([`System::pattern_id`]).
    loaded: Option<u64>,
    /// The pattern `blocks` follow but for the columns a partial renewal changes
    /// ([`Smoother::follow_edit`]).
    followed: Option<u64>,
}

/// A system's block pattern as the kernels read it: each node block row's extent
/// `start[b]..end[b]` within `cols`, and `lower[b]` its diagonal block's place there (the
/// neighbours before b are those before it). Only made from a [`System`], which keeps its
/// pattern valid (each row sorted with its diagonal, every neighbour a row): the vector kernels
/// read it without a check per block (the checks took a third of their instructions).
#[derive(Clone, Copy)]
struct Pattern<'a> {
    start: &'a [usize],
    end: &'a [usize],
    lower: &'a [usize],
    cols: &'a [u32],
}

impl<'a> Pattern<'a> {
    fn of(a: &'a System) -> Self {
        let p = a.pattern();
        Self {
            start: p.starts(),
            end: p.ends(),
            lower: a.lower(),
            cols: p.data(),
        }
    }

    /// Node block rows.
    fn rows(&self) -> usize {
        self.lower.len()
    }

    /// Row `b`'s extent: all its neighbours, those before `b` or those after it.
    #[inline(always)]
    fn extent(&self, b: usize, part: Part) -> (usize, usize) {
        match part {
            Part::All => (self.start[b], self.end[b]),
            Part::Lower => (self.start[b], self.lower[b]),
            // the diagonal block is at lower[b] (the system's invariant)
            Part::Upper => (self.lower[b] + 1, self.end[b]),
        }
    }
}

/// Which of a row's neighbours a kernel reads.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Part {
    All,
    /// Those before the row (a sweep from zero: the others are zero).
    Lower,
    /// Those after it (the residual after a forward sweep, [`upper_residual`]).
    Upper,
}

/// Values per stored block: three rows of four (block (b, q) of node row b: row i holds
/// A(3b + i, 3q + j), j = 0..3, and a zero).
const BLOCK: usize = 12;

/// Values per double block: the system's own ([`System`]: block (b, q) of node row b by
/// columns, packed; the CG products read them there).
const EXACT: usize = crate::solver::BLOCK_VALUES;

impl Smoother {
    /// From `a`'s current values; the diagonal inverses in double precision.
    fn load(&mut self, a: &System) -> Result<(), SimError> {
        let len = BLOCK * a.pattern().slots();
        // written in place, block by block (the padding stays zero; holes in the pattern are
        // converted as they are, never read)
        self.blocks.resize(len, 0.0);
        for (o, v) in self
            .blocks
            .chunks_exact_mut(BLOCK)
            .zip(a.values.chunks_exact(EXACT))
        {
            single_block(o, v);
        }
        self.loaded = Some(a.pattern_id());
        self.followed = None;
        diagonal_inverses(a, &mut self.dinv)
    }

    /// After `a`'s pattern was edited ([`System::edit`]) from pattern `was`: where these blocks
    /// were loaded from it and the edit kept every column's slots (no compaction), they follow
    /// the edit (new slots at the end, the diagonal inverses as many as the columns), for a
    /// partial renewal to load only what it changed ([`Smoother::load_columns`]).
    fn follow_edit(&mut self, was: u64, compacted: bool, a: &System) {
        self.followed = (self.loaded == Some(was) && !compacted).then(|| a.pattern_id());
        self.loaded = None;
        if self.followed.is_some() {
            self.blocks.resize(BLOCK * a.pattern().slots(), 0.0);
            self.dinv.resize(a.blocks(), Matrix3::identity());
        }
    }

    /// [`Smoother::load`] of what a partial renewal of the columns `cols` changed
    /// ([`GalerkinPlan::apply_columns`], [`mirror_columns`]): their blocks, the lower blocks
    /// their upper ones mirror into, their diagonal inverses. The whole load where the blocks
    /// did not follow `a`'s pattern.
    fn load_columns(&mut self, a: &System, cols: &[u32]) -> Result<(), SimError> {
        if self.followed != Some(a.pattern_id()) {
            return self.load(a);
        }
        let mut one = |s: usize| {
            let (o, v) = (BLOCK * s, EXACT * s);
            single_block(&mut self.blocks[o..o + BLOCK], &a.values[v..v + EXACT]);
        };
        for &m in cols {
            let (s, e) = (a.column_start(m as usize), a.pattern().end(m as usize));
            for (k, &q) in (s..e).zip(a.block_column(m as usize)) {
                one(k);
                if q < m {
                    one(a.slot(m, q).expect("a symmetric pattern"));
                }
            }
            let d = a.diagonal_block(m as usize);
            self.dinv[m as usize] = diagonal_inverse(d, m as usize)?;
        }
        self.loaded = Some(a.pattern_id());
        self.followed = None;
        #[cfg(debug_assertions)]
        {
            let mut whole = Smoother::default();
            whole.load(a)?;
            let p = a.pattern();
            for b in 0..a.blocks() {
                let (s, e) = (BLOCK * p.start(b), BLOCK * p.end(b));
                assert!(
                    self.blocks[s..e] == whole.blocks[s..e],
                    "column {b}'s blocks loaded"
                );
            }
            assert!(self.dinv == whole.dinv, "the diagonal inverses loaded");
        }
        Ok(())
    }
}

/// One stored block in single precision, by rows padded to four, from the system's `v`: A is
/// symmetric, so A(3b + i, 3q + j) is column block b's entry (row 3q + j, column 3b + i), at
/// 3j + i.
#[inline(always)]
fn single_block(o: &mut [f32], v: &[f64]) {
    for i in 0..3 {
        for j in 0..3 {
            o[4 * i + j] = v[3 * j + i] as f32;
        }
    }
}

impl Smoother {
    /// Its sweeps on its own operator `a` (no shift), as loaded.
    fn sweep<'a>(&'a self, a: &'a System) -> Sweep<'a> {
        self.sweep_with(a, &self.dinv, &[])
    }

    /// Its sweeps on its operator `a` less diag(`shift`), `dinv` the shifted diagonal's
    /// inverses. Panics where its blocks were not loaded from `a`'s pattern.
    fn sweep_with<'a>(
        &'a self,
        a: &'a System,
        dinv: &'a [Matrix3<f64>],
        shift: &'a [f64],
    ) -> Sweep<'a> {
        let pattern = Pattern::of(a);
        let rows = pattern.rows();
        assert!(
            self.loaded == Some(a.pattern_id()),
            "the smoother loaded from this pattern"
        );
        assert!(self.blocks.len() == BLOCK * pattern.cols.len());
        assert!(dinv.len() == rows && (shift.is_empty() || shift.len() == rows));
        Sweep {
            blocks: &self.blocks,
            dinv,
            shift,
            pattern,
        }
    }

    /// Y = A X for `k` interleaved columns, in double precision, from `a`'s blocks (with the
    /// vector kernels where they run).
    fn mul(&self, a: &System, x: &[f64], y: &mut [f64], k: usize) {
        assert!(x.len() == a.n * k && y.len() == x.len());
        #[cfg(target_arch = "x86_64")]
        if (k == 1 || k == 6) && vector_kernels() {
            // SAFETY: the CPU has the features (checked); the kernels check the sizes their
            // unchecked reads within the pattern rest on
            unsafe {
                match k {
                    1 => simd::mul_1(Pattern::of(a), &a.values, x, y),
                    _ => simd::mul_6(Pattern::of(a), &a.values, x, y),
                }
            };
            return;
        }
        a.mul_cols(x, y, k);
    }
}

/// Whether this CPU runs the vector kernels (x86-64 with AVX2 and FMA; detected once, then a
/// cached load).
fn vector_kernels() -> bool {
    if crate::portable_only() {
        return false;
    }
    #[cfg(target_arch = "x86_64")]
    return is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma");
    #[allow(unreachable_code)]
    false
}

/// (A X) over node block `b`'s rows for `k` interleaved columns, from the smoother's blocks:
/// `out[i·k + c]` (the portable kernel; [`simd`] has the one-column one). `K` is `k` known at
/// compile time (0: not), so one tool's six columns unroll. `lower`: only the neighbours
/// before `b` (the others are zero in the first sweep from zero).
#[inline(always)]
fn block_row<const K: usize>(
    sm: Sweep<'_>,
    b: usize,
    x: &[f64],
    k: usize,
    part: Part,
    out: &mut [f64; 3 * crate::solver::MAX_COLS],
) {
    let (nbs, vals) = sm.row(b, part);
    let k = if K == 0 { k } else { K };
    let m = 3 * k;
    out[..m].fill(0.0);
    for (&q, v) in nbs.iter().zip(vals.chunks_exact(BLOCK)) {
        let xa = &x[q as usize * m..q as usize * m + m];
        for j in 0..3 {
            for i in 0..3 {
                let c = v[4 * i + j] as f64;
                for cc in 0..k {
                    out[i * k + cc] += c * xa[j * k + cc];
                }
            }
        }
    }
}

/// One Gauss–Seidel sweep over the node blocks of A x = r: x_b += D_b⁻¹ (r − A x)_b, in order
/// (`forward`) or in reverse; `k` columns interleaved, each node block's matrix entries read
/// once for all of them. `from_zero`: x is zero on entry (only the blocks already visited count).
#[allow(clippy::too_many_arguments)]
fn gauss_seidel<const K: usize>(
    a: &System,
    sm: Sweep<'_>,
    r: &[f64],
    x: &mut [f64],
    k: usize,
    forward: bool,
    from_zero: bool,
) {
    let k = if K == 0 { k } else { K };
    assert!(x.len() == 3 * k * a.blocks() && r.len() == x.len() && sm.rows() == a.blocks());
    #[cfg(target_arch = "x86_64")]
    if (k == 1 || k == 6) && vector_kernels() {
        // SAFETY: the CPU has the features (checked); the kernels read within the sweep's
        // checked pattern and check the vectors' sizes against it
        unsafe {
            match k {
                1 => simd::gauss_seidel_1(sm, r, x, forward, from_zero),
                _ => simd::gauss_seidel_6(sm, r, x, forward, from_zero),
            }
        };
        return;
    }
    let nb = a.blocks();
    let mut ax = [0.0; 3 * crate::solver::MAX_COLS];
    for q in 0..nb {
        let b = if forward { q } else { nb - 1 - q };
        let part = if from_zero && forward {
            Part::Lower
        } else {
            Part::All
        };
        block_row::<K>(sm, b, x, k, part, &mut ax);
        sm.update(&mut ax, r, x, b, k);
    }
}

/// What a level's sweeps read: its stored blocks, the inverses of its diagonal blocks, and an
/// optional diagonal shift: with `shift` (one value s_b per node block) the sweeps and the
/// residual are those of A − S, S = diag(s_b I), from A's blocks (`dinv` then holds
/// (D_b − s_b I)⁻¹): the contact model's compliance runs on the step's fine level this way.
#[derive(Clone, Copy)]
struct Sweep<'a> {
    blocks: &'a [f32],
    dinv: &'a [Matrix3<f64>],
    shift: &'a [f64],
    /// The pattern `blocks` are in ([`Pattern`]); made only by [`Smoother::sweep_with`],
    /// which checks that `blocks` and `dinv` fit it.
    pattern: Pattern<'a>,
}

impl<'a> Sweep<'a> {
    /// Node block rows.
    fn rows(&self) -> usize {
        self.pattern.rows()
    }

    /// Row `b`'s extent in the pattern.
    #[inline(always)]
    fn extent(&self, b: usize, part: Part) -> (usize, usize) {
        self.pattern.extent(b, part)
    }

    /// Row `b`'s neighbours (`part` of them) and their stored blocks.
    #[inline(always)]
    fn row(&self, b: usize, part: Part) -> (&'a [u32], &'a [f32]) {
        let (s, e) = self.extent(b, part);
        (&self.pattern.cols[s..e], &self.blocks[BLOCK * s..BLOCK * e])
    }

    /// (A x)_b → ((A − S) x)_b in `ax`, for the `k` columns of node block `b`.
    #[inline(always)]
    fn shifted(&self, ax: &mut [f64], x: &[f64], b: usize, k: usize) {
        if let Some(&s) = self.shift.get(b) {
            let m = 3 * k;
            for (o, xi) in ax[..m].iter_mut().zip(&x[b * m..b * m + m]) {
                *o -= s * xi;
            }
        }
    }

    /// x_b += D_b⁻¹ (r − A x)_b for each of the `k` columns, `ax` = (A x)_b (shifted here).
    #[inline(always)]
    fn update(&self, ax: &mut [f64], r: &[f64], x: &mut [f64], b: usize, k: usize) {
        self.shifted(ax, x, b, k);
        update(&self.dinv[b], ax, r, x, b, k);
    }
}

/// x_b += D_b⁻¹ (r − A x)_b for each of the `k` columns, `ax` = (A x)_b.
#[inline(always)]
fn update(d: &Matrix3<f64>, ax: &[f64], r: &[f64], x: &mut [f64], b: usize, k: usize) {
    let m = 3 * k;
    for c in 0..k {
        let res = Vector3::new(
            r[b * m + c] - ax[c],
            r[b * m + k + c] - ax[k + c],
            r[b * m + 2 * k + c] - ax[2 * k + c],
        );
        let dx = d * res;
        x[b * m + c] += dx.x;
        x[b * m + k + c] += dx.y;
        x[b * m + 2 * k + c] += dx.z;
    }
}

/// res = r − A x from the smoother's blocks.
fn residual<const K: usize>(
    a: &System,
    sm: Sweep<'_>,
    r: &[f64],
    x: &[f64],
    res: &mut [f64],
    k: usize,
) {
    let k = if K == 0 { k } else { K };
    assert!(x.len() == 3 * k * a.blocks() && r.len() == x.len() && res.len() == x.len());
    assert_eq!(sm.rows(), a.blocks());
    #[cfg(target_arch = "x86_64")]
    if (k == 1 || k == 6) && vector_kernels() {
        // SAFETY: as in gauss_seidel
        unsafe {
            match k {
                1 => simd::residual_1(sm, r, x, res),
                _ => simd::residual_6(sm, r, x, res),
            }
        };
        return;
    }
    let m = 3 * k;
    let mut ax = [0.0; 3 * crate::solver::MAX_COLS];
    for b in 0..a.blocks() {
        block_row::<K>(sm, b, x, k, Part::All, &mut ax);
        sm.shifted(&mut ax, x, b, k);
        for j in 0..m {
            res[b * m + j] = r[b * m + j] - ax[j];
        }
    }
}

/// res ← r − (A − S) x after a forward Gauss–Seidel sweep from x₀ (`res` holds x₀ on entry):
/// the sweep left each row b at r_b − (L + D − S)_b x − U_b x₀ = 0, so the residual is
/// −U (x − x₀), U the blocks after the diagonal — half a pass instead of a whole one (the shift
/// is diagonal: none of it is in U).
fn upper_residual<const K: usize>(a: &System, sm: Sweep<'_>, x: &[f64], res: &mut [f64], k: usize) {
    let k = if K == 0 { k } else { K };
    assert!(x.len() == 3 * k * a.blocks() && res.len() == x.len());
    assert_eq!(sm.rows(), a.blocks());
    #[cfg(target_arch = "x86_64")]
    if (k == 1 || k == 6) && vector_kernels() {
        // SAFETY: as in gauss_seidel
        unsafe {
            match k {
                1 => simd::upper_residual_1(sm, x, res),
                _ => simd::upper_residual_6(sm, x, res),
            }
        };
        return;
    }
    let m = 3 * k;
    // the change in place of x₀ (no allocation): row b reads only rows after it, which are
    // still the change when it is written, rows ascending
    for (c, x) in res.iter_mut().zip(x) {
        *c = x - *c;
    }
    let mut ax = [0.0; 3 * crate::solver::MAX_COLS];
    for b in 0..a.blocks() {
        block_row::<K>(sm, b, res, k, Part::Upper, &mut ax);
        for j in 0..m {
            res[b * m + j] = -ax[j];
        }
    }
}

/// A coarser level: the prolongation into the finer one, its operator, the smoother's diagonal
/// inverses, and its vectors.
struct Level {
    p: Transfer,
    a: System,
    /// How `a` is summed from the level above (its patterns').
    plan: GalerkinPlan,
    sm: Smoother,
    r: Vec<f64>,
    x: Vec<f64>,
    res: Vec<f64>,
    /// What a topology change needs to coarsen again only where it reached (conforming meshes).
    coarsening: Option<update::Coarsening>,
}

/// The multigrid preconditioner of one pattern: its levels (built once per topology), the coarse
/// operators and the coarsest factor (refreshed when they have aged).
pub struct Multigrid {
    levels: Vec<Level>,
    fine: Smoother,
    fine_res: Vec<f64>,
    coarsest: Option<Factor>,
    /// The coarsest level's right-hand sides, column-major for the factor.
    coarse_cols: Vec<f64>,
    /// The coarsest operator's values with its diagonal shift, what is factorised (a buffer
    /// kept between renewals).
    shifted: Vec<f64>,
    slot: Vec<u32>,
    /// Gauss–Seidel sweeps before and after each coarse correction, on the fine level.
    pub sweeps: usize,
    /// The same on the coarser levels.
    pub coarse_sweeps: usize,
    ready: bool,
    /// Counts the renewals of the coarse operators (what [`Shifted`] was made from).
    generation: u64,
    /// V-cycles for a shifted system A − S on the same hierarchy
    /// ([`Multigrid::prepare_shifted`]).
    second: Option<Shifted>,
    /// What the last [`Multigrid::update`] redid, level by level: (P rows recomputed, plan
    /// columns made again, columns).
    pub reach: Vec<(usize, usize, usize)>,
    /// After an update of a renewed hierarchy, the coarse columns each level's next renewal
    /// computes (those the change reached, ascending: the others kept from the last renewal);
    /// `None`: the next renewal computes every one.
    pending: Option<Vec<Vec<u32>>>,
    /// The columns the last renewal computed, where it was such a partial one.
    pub last_partial: Option<Vec<Vec<bool>>>,
}

/// A coarser level's operator for the shifted system: Pᵀ (finer A − S) P = A_c − S_c, and its
/// smoother.
struct ShiftedLevel {
    /// S_c = Pᵀ S_finer P on the level's pattern (fixed while the shift and hierarchy are).
    mass: System,
    a: System,
    sm: Smoother,
}

/// V-cycles for A − S, S = diag(s_b I) over the fine node blocks, on a hierarchy built for A:
/// the fine level sweeps A's own stored blocks with the shift ([`Sweep`]); the coarser ones
/// hold A_c − S_c, S_c the Galerkin product of S (exact: the same coarse operators as a
/// hierarchy of A − S's own, for a few small passes instead of a fine load and refresh).
struct Shifted {
    shift: Vec<f64>,
    fine_dinv: Vec<Matrix3<f64>>,
    levels: Vec<ShiftedLevel>,
    coarsest: Option<Factor>,
    /// The coarsest shifted values with the factor's tiny diagonal shift (a buffer).
    values: Vec<f64>,
    /// The [`Multigrid::generation`] its coarse operators are from (`None`: not yet made).
    generation: Option<u64>,
}

impl Multigrid {
    /// The hierarchy over `mesh` (the system's own mesh: its unknowns are `a`'s node blocks),
    /// coarse cells of edge `size`·2, ·4, … voxels until a level has at most
    /// [`COARSEST_BLOCKS`] unknowns or stops shrinking.
    pub fn build(mesh: &Mesh, size: u32, a: &System, coarsest_blocks: usize) -> Self {
        assert_eq!(
            mesh.unknowns,
            a.blocks(),
            "the mesh's unknowns are the system's blocks"
        );
        let mut levels: Vec<Level> = Vec::new();
        let mut cur = mesh.clone();
        let mut s = size;
        let mut n = mesh.unknowns;
        while n > coarsest_blocks && levels.len() < 8 {
            s *= 2;
            // a conforming mesh's level is kept with what an update needs (the same numbers)
            let (coarse, p, coarsening) = if cur.conforming {
                let c = update::Coarsening::new(&cur, s);
                let p = Transfer::from_rows(&c.rows, c.mesh.unknowns);
                (c.mesh.clone(), p, Some(c))
            } else {
                let (coarse, p) = coarsen(&cur, s);
                (coarse, p, None)
            };
            if coarse.unknowns == 0 || 4 * coarse.unknowns > 3 * n {
                break; // no longer shrinking: factorise this level
            }
            let finer = levels.last().map(|l| &l.a).unwrap_or(a);
            let pattern =
                match &coarsening {
                    Some(c) => {
                        debug_assert!(
                            galerkin_pattern(finer, &p).iter().zip(&c.pattern).all(
                                |(exact, held)| exact.iter().all(|b| held.binary_search(b).is_ok())
                            ),
                            "the coarse elements' pattern holds Pᵀ A P's"
                        );
                        &c.pattern
                    }
                    None => &galerkin_pattern(finer, &p),
                };
            let ac = System::from_block_pattern(pattern);
            let plan = GalerkinPlan::new(finer, &p, &ac);
            levels.push(Level {
                p,
                a: ac,
                plan,
                sm: Smoother::default(),
                r: Vec::new(),
                x: Vec::new(),
                res: Vec::new(),
                coarsening,
            });
            n = coarse.unknowns;
            cur = coarse;
        }
        Self {
            levels,
            fine: Smoother::default(),
            fine_res: Vec::new(),
            coarsest: None,
            coarse_cols: Vec::new(),
            shifted: Vec::new(),
            slot: Vec::new(),
            sweeps: SWEEPS,
            coarse_sweeps: COARSE_SWEEPS,
            ready: false,
            generation: 0,
            second: None,
            reach: Vec::new(),
            pending: None,
            last_partial: None,
        }
    }

    /// The hierarchy after a topology change of its fine mesh (`mesh`, the change `ch`, `a` the
    /// system on the new pattern): every level coarsened again only in the coarse cells the
    /// change reached ([`update::Coarsening::update`]), P, A_c's pattern and the Galerkin plan
    /// edited there ([`Transfer::update`], [`System::edit`], [`GalerkinPlan::update`]). The
    /// coarse operators are renewed at the next
    /// solve: where they had been renewed before, only in the columns the change reached (the
    /// changed unknowns' and their neighbours', and those every changed fine block enters;
    /// [`GalerkinPlan::apply_columns`]), the others' values kept in place — aged as between two
    /// renewals anyway; else all of them, as after a build. False where it cannot be (a
    /// non-conforming mesh, a level left without unknowns): the hierarchy is then not usable,
    /// build it afresh.
    pub fn update(&mut self, mesh: &Mesh, ch: &MeshChange, a: &System) -> bool {
        if !mesh.conforming
            || mesh.unknowns != a.blocks()
            || self.levels.iter().any(|l| l.coarsening.is_none())
        {
            return false;
        }
        // renewed, and not updated since: the next renewal need only compute the columns
        // this change reaches (the others' values stay where they are)
        let partial = self.ready && self.pending.is_none();
        let mut masks: Vec<Vec<u32>> = Vec::new();
        self.ready = false;
        self.second = None;
        self.reach.clear();
        let mut ch = std::borrow::Cow::Borrowed(ch);
        for k in 0..self.levels.len() {
            let (done, rest) = self.levels.split_at_mut(k);
            let (finer_a, finer_mesh) = match done.last() {
                Some(l) => (&l.a, &l.coarsening.as_ref().unwrap().mesh),
                None => (a, mesh),
            };
            let lvl = &mut rest[0];
            let c = lvl.coarsening.as_mut().unwrap();
            let Some(up) = c.update(finer_mesh, &ch) else {
                return false;
            };
            lvl.p.update(
                &c.rows,
                &ch.unknown_moves,
                &ch.created_unknowns,
                &up.p_rows,
                c.mesh.unknowns,
                &up.coarse.unknown_moves,
                &up.coarse.created_unknowns,
            );
            #[cfg(debug_assertions)]
            {
                let fresh = Transfer::from_rows(&c.rows, c.mesh.unknowns);
                for f in 0..fresh.rows() {
                    assert_eq!(lvl.p.row(f), fresh.row(f), "level {k}: P's row {f}");
                }
                for cc in 0..fresh.coarse {
                    assert_eq!(lvl.p.col(cc), fresh.col(cc), "level {k}: P's column {cc}");
                }
            }
            // A_c's columns where the change reached; the others keep their slots and values
            // (aged as between two renewals anyway: no copy)
            let (was, compactions) = (lvl.a.pattern_id(), lvl.a.compactions);
            lvl.a.edit(
                c.mesh.unknowns,
                &up.coarse.unknown_moves,
                up.coarse
                    .rows
                    .iter()
                    .map(|&u| (u, c.pattern[u as usize].as_slice())),
            );
            let compacted = lvl.a.compactions != compactions;
            lvl.sm.follow_edit(was, compacted, &lvl.a);
            let (ac, p) = (&lvl.a, &lvl.p);
            // the fine columns whose part of the plan changed: A's column, a P row it reaches,
            // an A_c column its P row names (every new one among them)
            let mut dirty: Vec<u32> = ch
                .rows
                .iter()
                .chain(&ch.created_unknowns)
                .copied()
                .collect();
            for &j in &up.p_rows {
                dirty.extend(finer_a.block_column(j as usize));
            }
            for &ci in &up.coarse.rows {
                dirty.extend(p.col(ci as usize).iter().map(|x| x.0));
            }
            dirty.sort_unstable();
            dirty.dedup();
            self.reach
                .push((up.p_rows.len(), dirty.len(), finer_a.blocks()));
            lvl.plan.update(finer_a, p, ac, &ch.unknown_moves, &dirty);
            // the columns whose values the change reached: the changed ones and their
            // neighbours (a pair with one changed unknown is stored in the other's column), and
            // U's columns of the finer columns whose values it reached (every pair a changed
            // fine block enters); every other column keeps its pattern, slots and values
            let mut cols: Vec<u32> = Vec::new();
            for &u in &up.coarse.rows {
                cols.push(u);
                cols.extend(lvl.a.block_column(u as usize));
            }
            for &i in ch
                .touched
                .iter()
                .chain(&ch.rows)
                .chain(&ch.created_unknowns)
            {
                cols.extend(lvl.plan.u_nb.get(i as usize));
            }
            cols.sort_unstable();
            cols.dedup();
            let mut next = up.coarse;
            next.touched = cols.clone();
            masks.push(cols);
            ch = std::borrow::Cow::Owned(next);
        }
        // the coarsest factor's analysis stays where its pattern did
        if !ch.rows.is_empty() || !ch.created_unknowns.is_empty() || !ch.unknown_moves.is_empty() {
            self.coarsest = None;
        }
        self.pending = partial.then_some(masks);
        #[cfg(debug_assertions)]
        {
            let size = self.levels[0].coarsening.as_ref().unwrap().size / 2;
            let fresh = Multigrid::build(mesh, size, a, 0);
            if let Err(e) = self.equivalent(&fresh, None) {
                panic!("the updated hierarchy is not a fresh one renumbered: {e}");
            }
        }
        true
    }

    /// Whether `other`'s levels (as many as both have) are this one's renumbered: coarse
    /// unknowns matched by their P columns (the fine level's unknowns are the same), then P's
    /// rows and A_c's pattern compared under the match; and, where both were renewed on the
    /// same system, A_c's values to 10⁻¹⁰ of their largest. What tells an update from a
    /// fresh build apart (`Err`: the first difference).
    /// `only`: compare the values only of the pairs stored in these columns of each level (a
    /// partial renewal's).
    pub fn equivalent(&self, other: &Multigrid, only: Option<&[Vec<bool>]>) -> Result<(), String> {
        let mut map: Option<Vec<u32>> = None; // this level's finer unknowns → other's
        for (k, (l, m)) in self.levels.iter().zip(&other.levels).enumerate() {
            if l.p.coarse != m.p.coarse || l.p.rows() != m.p.rows() {
                return Err(format!(
                    "level {}: {} × {} prolongation against {} × {}",
                    k + 1,
                    l.p.rows(),
                    l.p.coarse,
                    m.p.rows(),
                    m.p.coarse
                ));
            }
            let fmap = |f: u32| map.as_ref().map_or(f, |v| v[f as usize]);
            // a coarse unknown's lattice point and P column (a column alone can be another's:
            // the finer nodes halfway between two coarse nodes and no others)
            let column = |l: &Level, c: usize, mapped: bool| -> ([u32; 3], Vec<(u32, u64)>) {
                let mut col: Vec<(u32, u64)> =
                    l.p.col(c)
                        .iter()
                        .map(|&(f, w)| (if mapped { fmap(f) } else { f }, w.to_bits()))
                        .collect();
                col.sort_unstable();
                let point = l.coarsening.as_ref().map_or([0; 3], |x| x.point(c));
                (point, col)
            };
            let theirs: rustc_hash::FxHashMap<_, u32> = (0..m.p.coarse)
                .map(|c| (column(m, c, false), c as u32))
                .collect();
            let mut next = vec![NONE; l.p.coarse];
            for (c, n) in next.iter_mut().enumerate() {
                *n = *theirs
                    .get(&column(l, c, true))
                    .ok_or_else(|| format!("level {}: coarse unknown {c} has no match", k + 1))?;
            }
            for f in 0..l.p.rows() {
                let mut mine: Vec<(u32, u64)> =
                    l.p.row(f)
                        .iter()
                        .map(|&(c, w)| (next[c as usize], w.to_bits()))
                        .collect();
                mine.sort_unstable();
                let their: Vec<(u32, u64)> =
                    m.p.row(fmap(f as u32) as usize)
                        .iter()
                        .map(|&(c, w)| (c, w.to_bits()))
                        .collect();
                if mine != their {
                    return Err(format!(
                        "level {}: P's row {f}: {mine:?} against {their:?}",
                        k + 1
                    ));
                }
            }
            let scale = m.a.values.iter().fold(0.0f64, |s, v| s.max(v.abs()));
            let renewed = self.ready && other.ready;
            for c in 0..l.p.coarse {
                let o = next[c] as usize;
                let mut mine: Vec<u32> =
                    l.a.block_column(c)
                        .iter()
                        .map(|&q| next[q as usize])
                        .collect();
                mine.sort_unstable();
                if mine != m.a.block_column(o) {
                    return Err(format!("level {}: A_c's column {c}", k + 1));
                }
                if !renewed {
                    continue;
                }
                for &q in l.a.block_column(c) {
                    // a pair's value is its upper block's, in the later column
                    if only.is_some_and(|m| !m[k][c.max(q as usize)]) {
                        continue;
                    }
                    let (x, y) = (
                        l.a.slot(q, c as u32).unwrap(),
                        m.a.slot(next[q as usize], o as u32).unwrap(),
                    );
                    let (x, y) = (System::at(x, 0, 0), System::at(y, 0, 0));
                    for v in 0..crate::solver::BLOCK_VALUES {
                        if (l.a.values[x + v] - m.a.values[y + v]).abs() > 1e-10 * scale {
                            return Err(format!("level {}: A_c's block ({q}, {c})", k + 1));
                        }
                    }
                }
            }
            map = Some(next);
        }
        Ok(())
    }

    /// Unknowns (dofs) on each level, finest first.
    pub fn level_dofs(&self, fine: usize) -> Vec<usize> {
        std::iter::once(fine)
            .chain(self.levels.iter().map(|l| l.a.n))
            .collect()
    }

    pub fn is_ready(&self) -> bool {
        self.ready
    }

    /// Recompute the coarse operators from `a` (after an update, only where it reached:
    /// [`Multigrid::update`]) and factorise the coarsest.
    pub fn refresh(&mut self, a: &System) -> Result<(), SimError> {
        self.ready = false;
        // the columns a partial renewal computes, and marked (a renewal loads each level)
        let marked = self.pending.take();
        let pending: Option<Vec<Vec<bool>>> = marked.as_ref().map(|cols| {
            (self.levels.iter().zip(cols))
                .map(|(l, c)| {
                    let mut mark = vec![false; l.a.blocks()];
                    c.iter().for_each(|&c| mark[c as usize] = true);
                    mark
                })
                .collect()
        });
        for k in 0..self.levels.len() {
            let (done, rest) = self.levels.split_at_mut(k);
            let finer = done.last().map(|l| &l.a).unwrap_or(a);
            let lvl = &mut rest[0];
            match (&marked, &pending) {
                (Some(c), Some(m)) => {
                    let (slot, cols) = (&mut self.slot, (&c[k], &m[k]));
                    lvl.plan
                        .apply_columns(finer, &lvl.p, &mut lvl.a, slot, cols.0, cols.1)
                }
                _ => lvl.plan.apply(finer, &lvl.p, &mut lvl.a, &mut self.slot),
            }
        }
        self.last_partial = pending;
        let last = self.levels.len();
        for k in 0..last.saturating_sub(1) {
            let l = &mut self.levels[k];
            match &marked {
                Some(c) => l.sm.load_columns(&l.a, &c[k])?,
                None => l.sm.load(&l.a)?,
            }
        }
        let coarsest = self.levels.last().map(|l| &l.a).unwrap_or(a);
        let factor = match self.coarsest.as_mut() {
            Some(f) => f,
            None => self.coarsest.insert(Factor::analyse(coarsest.symbolic())?),
        };
        factorize_coarsest(factor, coarsest, &mut self.shifted)?;
        self.generation += 1;
        self.ready = true;
        Ok(())
    }

    /// Prepare V-cycles for A − S ([`Multigrid::apply_shifted`]), S = diag(s_b I) with
    /// `shift` one s_b ≥ 0 per node block and A − S positive definite, on `a`, the system
    /// [`Multigrid::prepare`] was last given (its fine blocks are what the sweeps read). The
    /// coarse S_c are made when the shift changes, the coarse A_c − S_c when A_c were renewed.
    pub fn prepare_shifted(&mut self, a: &System, shift: &[f64]) -> Result<(), SimError> {
        assert!(self.ready, "refresh before prepare_shifted");
        assert_eq!(shift.len(), a.blocks());
        let second = match &mut self.second {
            Some(s) if s.shift == shift => s,
            slot => {
                // S_c level by level from the fine diagonal (a pattern of its diagonal blocks)
                let diag: Vec<Vec<u32>> = (0..a.blocks() as u32).map(|b| vec![b]).collect();
                let mut fine = System::from_block_pattern(&diag);
                add_block_diagonal(&mut fine, shift, 1.0);
                let mut levels: Vec<ShiftedLevel> = Vec::with_capacity(self.levels.len());
                for l in &self.levels {
                    let mut mass = l.a.clone();
                    let finer = levels.last().map_or(&fine, |f| &f.mass);
                    GalerkinPlan::new(finer, &l.p, &mass).apply(
                        finer,
                        &l.p,
                        &mut mass,
                        &mut self.slot,
                    );
                    levels.push(ShiftedLevel {
                        mass,
                        a: l.a.clone(),
                        sm: Smoother::default(),
                    });
                }
                slot.insert(Shifted {
                    shift: shift.to_vec(),
                    fine_dinv: Vec::new(),
                    levels,
                    coarsest: None,
                    values: Vec::new(),
                    generation: None,
                })
            }
        };
        if second.generation != Some(self.generation) {
            second.generation = None;
            for (l, sl) in self.levels.iter().zip(&mut second.levels) {
                for ((o, v), m) in sl.a.values.iter_mut().zip(&l.a.values).zip(&sl.mass.values) {
                    *o = v - m;
                }
            }
            let last = second.levels.len();
            for l in second.levels.iter_mut().take(last.saturating_sub(1)) {
                l.sm.load(&l.a)?;
            }
            // the coarsest shifted operator: the last level's, or the fine one's shifted
            let fine_shifted;
            let coarsest = match second.levels.last() {
                Some(l) => &l.a,
                None => {
                    let mut f = a.clone();
                    add_block_diagonal(&mut f, shift, -1.0);
                    fine_shifted = f;
                    &fine_shifted
                }
            };
            let factor = match second.coarsest.as_mut() {
                Some(f) => f,
                None => second
                    .coarsest
                    .insert(Factor::analyse(coarsest.symbolic())?),
            };
            factorize_coarsest(factor, coarsest, &mut second.values)?;
            second.generation = Some(self.generation);
        }
        // the fine diagonal blocks are this step's: their shifted inverses every time
        second.fine_dinv.clear();
        for (b, &sb) in shift.iter().enumerate() {
            let d = a.diagonal_block(b) - Matrix3::identity() * sb;
            let inv = d.try_inverse().filter(|m| m.iter().all(|x| x.is_finite()));
            second.fine_dinv.push(inv.ok_or_else(|| {
                SimError::NotPositiveDefinite(format!(
                    "singular shifted diagonal block at node {b}"
                ))
            })?);
        }
        Ok(())
    }

    /// z ← one V-cycle on (A − S) z = r from z = 0 ([`Multigrid::apply`]'s, after
    /// [`Multigrid::prepare_shifted`]).
    pub fn apply_shifted(&mut self, a: &System, r: &[f64], z: &mut [f64], k: usize) {
        let second = self
            .second
            .as_mut()
            .expect("prepare_shifted before apply_shifted");
        assert!(second.generation == Some(self.generation) && second.fine_dinv.len() == a.blocks());
        debug_assert_eq!(
            second.levels.len(),
            self.levels.len(),
            "one shifted level a level"
        );
        let factor = second.coarsest.as_mut().expect("made with its operators");
        let sweep = (!self.levels.is_empty())
            .then(|| self.fine.sweep_with(a, &second.fine_dinv, &second.shift));
        cycle(
            a,
            sweep,
            r,
            z,
            &mut self.fine_res,
            &mut self.levels,
            Some(&second.levels),
            factor,
            &mut self.coarse_cols,
            self.sweeps,
            self.coarse_sweeps,
            k,
        );
    }

    /// Prepare a cycle on `a` (the current system): the fine smoother's diagonal.
    pub fn prepare(&mut self, a: &System) -> Result<(), SimError> {
        if !self.levels.is_empty() {
            self.fine.load(a)?;
        }
        Ok(())
    }

    /// y = A x on the prepared fine system (`a`, as [`Multigrid::prepare`] was given it).
    pub fn mul(&self, a: &System, x: &[f64], y: &mut [f64], k: usize) {
        self.fine.mul(a, x, y, k);
    }

    /// z ← one V-cycle on A z = r from z = 0, for `k` ≤ [`crate::solver::MAX_COLS`] columns
    /// (interleaved: unknown i's column c at i·k + c).
    pub fn apply(&mut self, a: &System, r: &[f64], z: &mut [f64], k: usize) {
        let factor = self.coarsest.as_mut().expect("refresh before apply");
        cycle(
            a,
            (!self.levels.is_empty()).then(|| self.fine.sweep(a)),
            r,
            z,
            &mut self.fine_res,
            &mut self.levels,
            None,
            factor,
            &mut self.coarse_cols,
            self.sweeps,
            self.coarse_sweeps,
            k,
        );
    }
}

/// A += `scale` · diag(s_b I), `s` one value per node block.
fn add_block_diagonal(a: &mut System, s: &[f64], scale: f64) {
    for (b, &sb) in s.iter().enumerate() {
        for c in 0..3 {
            a.values[a.diag[3 * b + c]] += scale * sb;
        }
    }
}

/// Factorise `coarsest` into `factor` through `buf`: a coarse function that only fixed or
/// cut-off fine nodes would carry makes Pᵀ A P singular along it; a shift far below the
/// diagonal keeps the factor defined there without changing the correction elsewhere.
fn factorize_coarsest(
    factor: &mut Factor,
    coarsest: &System,
    buf: &mut Vec<f64>,
) -> Result<(), SimError> {
    coarsest.to_csc(buf);
    for r in 0..coarsest.n {
        let d = coarsest.csc_diag(r);
        buf[d] *= 1.0 + 1e-10;
        if !(buf[d] > 0.0) {
            buf[d] = 1e-30;
        }
    }
    factor.factorize(faer::sparse::SparseColMatRef::new(coarsest.symbolic(), buf))
}

/// One V-cycle from the fine level (`a`, swept by `sm`) with its vectors sized for `k` columns
/// and the kernel of that width.
#[allow(clippy::too_many_arguments)]
fn cycle(
    a: &System,
    sm: Option<Sweep<'_>>,
    r: &[f64],
    z: &mut [f64],
    fine_res: &mut Vec<f64>,
    levels: &mut [Level],
    shifted: Option<&[ShiftedLevel]>,
    factor: &mut Factor,
    coarse_cols: &mut Vec<f64>,
    sweeps: usize,
    coarse_sweeps: usize,
    k: usize,
) {
    fine_res.resize(a.n * k, 0.0);
    for l in levels.iter_mut() {
        for v in [&mut l.r, &mut l.x, &mut l.res] {
            v.resize(l.a.n * k, 0.0);
        }
    }
    coarse_cols.resize(levels.last().map_or(a.n, |l| l.a.n) * k, 0.0);
    let run = match k {
        1 => vcycle::<1>,
        6 => vcycle::<6>,
        12 => vcycle::<12>,
        _ => vcycle::<0>,
    };
    run(
        a,
        sm,
        r,
        z,
        fine_res,
        levels,
        shifted,
        factor,
        coarse_cols,
        sweeps,
        coarse_sweeps,
        k,
    );
}

/// One V-cycle on level `a` (swept by `sm`) from x = 0. `shifted`: the coarser levels' operators
/// and smoothers are these (one per level of `coarser`, the same patterns) instead of the
/// levels' own.
#[allow(clippy::too_many_arguments)]
fn vcycle<const K: usize>(
    a: &System,
    sm: Option<Sweep<'_>>,
    r: &[f64],
    x: &mut [f64],
    res: &mut [f64],
    coarser: &mut [Level],
    shifted: Option<&[ShiftedLevel]>,
    factor: &mut Factor,
    cols: &mut [f64],
    sweeps: usize,
    coarse_sweeps: usize,
    k: usize,
) {
    match coarser.split_first_mut() {
        None => {
            // the factor solves column-major right-hand sides
            let n = r.len() / k;
            for i in 0..n {
                for c in 0..k {
                    cols[c * n + i] = r[i * k + c];
                }
            }
            factor.solve_cols(cols, k);
            for i in 0..n {
                for c in 0..k {
                    x[i * k + c] = cols[c * n + i];
                }
            }
        }
        Some((next, rest)) => {
            let sm = sm.expect("a level that smooths has its sweeps");
            x.fill(0.0);
            if sweeps == 0 {
                residual::<K>(a, sm, r, x, res, k);
            } else {
                for s in 0..sweeps - 1 {
                    gauss_seidel::<K>(a, sm, r, x, k, true, s == 0);
                }
                // the last sweep's residual from its change (half a pass)
                res.copy_from_slice(x);
                gauss_seidel::<K>(a, sm, r, x, k, true, sweeps == 1);
                upper_residual::<K>(a, sm, x, res, k);
            }
            let Level {
                p,
                a: ac,
                sm: dc,
                r: rc,
                x: xc,
                res: resc,
                ..
            } = next;
            // the coarsest level is factorised: no sweeps (nor a smoother loaded)
            let smooths = !rest.is_empty();
            let (ac, dc, shifted) = match shifted {
                Some([l, more @ ..]) => (&l.a, smooths.then(|| l.sm.sweep(&l.a)), Some(more)),
                _ => (&*ac, smooths.then(|| dc.sweep(ac)), None),
            };
            p.restrict(res, rc, k);
            let cs = coarse_sweeps; // every coarser level sweeps as the coarse ones do
            vcycle::<K>(ac, dc, rc, xc, resc, rest, shifted, factor, cols, cs, cs, k);
            p.prolong_add(xc, x, k);
            for _ in 0..sweeps {
                gauss_seidel::<K>(a, sm, r, x, k, false, false);
            }
        }
    }
}

/// The one-column smoother with AVX2 and FMA, chosen at run time (the build targets baseline
/// x86-64, whose SSE2 the compiler's vectorisation of the portable kernel barely used: measured
/// on the 1 mm brain's pattern, 2.5–4.7× the portable kernel's rate). Each block column is one
/// 4-wide multiply-add by a broadcast x component; two neighbours at a time into separate sums
/// so that consecutive multiply-adds do not wait on each other. The smoothers sum in single
/// precision (`smoother!`); the products CG itself uses are double.
#[cfg(target_arch = "x86_64")]
mod simd {
    use super::{Part, Pattern, Sweep, BLOCK, EXACT};
    use std::arch::x86_64::*;

    /// How far ahead of the block being read the kernels prefetch, in stored values (24
    /// blocks, about one node row: the hardware's prefetcher alone left the backward sweep,
    /// whose rows come in descending order, at twice the forward sweep's time on the 1 mm
    /// brain's fine level; negative: the sweep runs backward and reads each row from its end).
    const PF: isize = 24 * BLOCK as isize;

    /// Row `$b` of pattern or sweep `$sm` (`$lower`: its neighbours before `$b` only) through
    /// `$one(index in the pattern, sums)`, alternately into the sums `$a` and `$b2` (so that
    /// consecutive multiply-adds do not wait on each other), from the row's end where `$pf` < 0
    /// (a backward sweep, the rows descending). The indices are the row's extent, checked with
    /// the pattern ([`super::Pattern`]); the caller has x at `pad` values a row.
    macro_rules! in_row {
        ($sm:expr, $b:expr, $lower:expr, $pf:expr, $one:ident, $a:ident, $b2:ident) => {
            let (s, e) = $sm.extent($b, $lower);
            if $pf > 0 {
                let mut i = s;
                while i + 1 < e {
                    $one(i, &mut $a);
                    $one(i + 1, &mut $b2);
                    i += 2;
                }
                if i < e {
                    $one(i, &mut $a);
                }
            } else {
                let mut i = e;
                while i >= s + 2 {
                    $one(i - 1, &mut $a);
                    $one(i - 2, &mut $b2);
                    i -= 2;
                }
                if i > s {
                    $one(i - 1, &mut $a);
                }
            }
        };
    }

    /// (A x)_b in double precision over pattern `$p`'s row `$b` from the packed double blocks
    /// `$vals` ([`EXACT`] values each, by columns, and one value more at the end: each column
    /// is read as four doubles whose last, the next column's first, is dropped): column j of a
    /// block times the neighbour's x component j, two neighbours at a time into separate sums.
    /// A macro, not a function: the body must be compiled inside each caller's
    /// `target_feature`.
    macro_rules! row {
        ($p:expr, $b:expr, $vals:expr, $x:expr) => {{
            let (p, vals, x): (Pattern<'_>, &[f64], &[f64]) = ($p, $vals, $x);
            let z = _mm256_setzero_pd();
            let (mut a, mut b) = ([z; 3], [z; 3]);
            let (vp, xs) = (vals.as_ptr(), x.as_ptr());
            let one = |ia: usize, acc: &mut [__m256d; 3]| {
                // SAFETY: ia within the row's extent, so within the pattern and (the caller
                // checks) its values; the neighbour a row, its three values within x
                let v = vp.add(EXACT * ia);
                _mm_prefetch::<_MM_HINT_T0>(v.wrapping_offset(PF) as *const i8);
                let xp = xs.add(3 * *p.cols.get_unchecked(ia) as usize);
                for j in 0..3 {
                    acc[j] = _mm256_fmadd_pd(
                        _mm256_loadu_pd(v.add(3 * j)),
                        _mm256_broadcast_sd(&*xp.add(j)),
                        acc[j],
                    );
                }
            };
            in_row!(p, $b, Part::All, PF, one, a, b);
            let s = _mm256_add_pd(
                _mm256_add_pd(_mm256_add_pd(a[0], b[0]), _mm256_add_pd(a[1], b[1])),
                _mm256_add_pd(a[2], b[2]),
            );
            let mut o = [0.0; 4];
            _mm256_storeu_pd(o.as_mut_ptr(), s);
            [o[0], o[1], o[2]]
        }};
    }

    /// (A X)_b in double precision for six interleaved columns (one tool's twists):
    /// `out[i·6 + c]`, from the packed double blocks as [`row`] reads them. Each stored value
    /// times one component's six columns (a 4-wide and a 2-wide multiply-add).
    macro_rules! row6 {
        ($p:expr, $b:expr, $vals:expr, $x:expr) => {{
            let (p, vals, x): (Pattern<'_>, &[f64], &[f64]) = ($p, $vals, $x);
            let mut lo = [_mm256_setzero_pd(); 3];
            let mut hi = [_mm_setzero_pd(); 3];
            let (s, e) = p.extent($b, Part::All);
            for i in s..e {
                // SAFETY: as in [`row`], the neighbour's 18 values within x
                let v = vals.as_ptr().add(EXACT * i);
                let xp = x.as_ptr().add(18 * *p.cols.get_unchecked(i) as usize);
                _mm_prefetch::<_MM_HINT_T0>(v.wrapping_offset(PF) as *const i8);
                for j in 0..3 {
                    let xl = _mm256_loadu_pd(xp.add(6 * j));
                    let xh = _mm_loadu_pd(xp.add(6 * j + 4));
                    for r in 0..3 {
                        let c = *v.add(3 * j + r);
                        lo[r] = _mm256_fmadd_pd(_mm256_set1_pd(c), xl, lo[r]);
                        hi[r] = _mm_fmadd_pd(_mm_set1_pd(c), xh, hi[r]);
                    }
                }
            }
            let mut out = [0.0; 18];
            for r in 0..3 {
                _mm256_storeu_pd(out.as_mut_ptr().add(6 * r), lo[r]);
                _mm_storeu_pd(out.as_mut_ptr().add(6 * r + 4), hi[r]);
            }
            out
        }};
    }

    /// The double-precision product of one width (`$row` its row macro) over a checked
    /// pattern. `unsafe` only for its target features: the caller checks that the CPU has AVX2
    /// and FMA; the sizes the unchecked reads rest on are checked here.
    macro_rules! product {
        ($mul:ident, $row:ident, $k:expr) => {
            /// Y = A X from the double-precision blocks. Safety: AVX2 and FMA present.
            #[target_feature(enable = "avx2,fma")]
            pub unsafe fn $mul(p: Pattern<'_>, exact: &[f64], x: &[f64], y: &mut [f64]) {
                let m = 3 * $k;
                let rows = p.rows();
                assert!(exact.len() == EXACT * p.cols.len() + 1);
                assert!(x.len() == m * rows && y.len() == x.len());
                for b in 0..rows {
                    let ax = $row!(p, b, exact, x);
                    y[m * b..m * b + m].copy_from_slice(&ax);
                }
            }
        };
    }

    product!(mul_1, row, 1);
    product!(mul_6, row6, 6);

    /// (A x)_b in single precision from `x32` (x rounded to single, four values a node: the
    /// fourth zero), then widened: each stored row of a block times the neighbour's x in one
    /// 4-wide single multiply-add into that row's sum, two neighbours at a time into separate
    /// sums, the three sums added across at the row's end. Four loads a block (its three rows,
    /// the neighbour's x) where the block's columns times broadcast components took six: Zen 1
    /// issues two loads a cycle, and the sweep was bound by them. 128-bit single operations
    /// are one each on Zen 1 (its 256-bit double ones two, and widening stored singles one
    /// more). `pf`: the prefetch offset ([`PF`]; negative reads the row from its end, for a
    /// backward sweep).
    macro_rules! row32 {
        ($sm:expr, $b:expr, $lower:expr, $x:expr, $pf:expr) => {{
            let (sm, x, pf): (Sweep<'_>, &[f32], isize) = ($sm, $x, $pf);
            let z = _mm_setzero_ps();
            let (mut a, mut b) = ([z; 3], [z; 3]);
            let (vals, xs) = (sm.blocks.as_ptr(), x.as_ptr());
            let one = |ia: usize, acc: &mut [__m128; 3]| {
                // SAFETY: ia within the row's extent, so within the pattern and its blocks;
                // the neighbour a row, whose four values lie within x ([`in_row!`])
                let v = vals.add(BLOCK * ia);
                _mm_prefetch::<_MM_HINT_T0>(v.wrapping_offset(pf) as *const i8);
                let xq = _mm_loadu_ps(xs.add(4 * *sm.pattern.cols.get_unchecked(ia) as usize));
                for r in 0..3 {
                    acc[r] = _mm_fmadd_ps(_mm_loadu_ps(v.add(4 * r)), xq, acc[r]);
                }
            };
            in_row!(sm, $b, $lower, pf, one, a, b);
            let s: [__m128; 3] = std::array::from_fn(|r| _mm_add_ps(a[r], b[r]));
            // [Σ s0, Σ s1, Σ s2, 0]
            let h = _mm_hadd_ps(_mm_hadd_ps(s[0], s[1]), _mm_hadd_ps(s[2], z));
            let mut o = [0.0; 4];
            _mm256_storeu_pd(o.as_mut_ptr(), _mm256_cvtps_pd(h));
            [o[0], o[1], o[2]]
        }};
    }

    /// (A X)_b in single precision for six interleaved columns from `x32`, then widened
    /// (`out[i·6 + c]`): each stored value broadcast times one component's six columns (a
    /// 4-wide and a 2-wide single multiply-add, one operation each on Zen 1 where the double
    /// ones were three), two neighbours at a time into separate sums. `pf` as in [`row32`].
    macro_rules! row6_32 {
        ($sm:expr, $b:expr, $lower:expr, $x:expr, $pf:expr) => {{
            let (sm, x, pf): (Sweep<'_>, &[f32], isize) = ($sm, $x, $pf);
            let z = _mm_setzero_ps();
            let (mut lo, mut hi) = ([z; 3], [z; 3]);
            let (mut lo2, mut hi2) = ([z; 3], [z; 3]);
            let (vals, xs) = (sm.blocks.as_ptr(), x.as_ptr());
            // one block into sums (lo, hi): columns 0–3 and 4–5 of each of its three rows
            let one = |ia: usize, acc: &mut ([__m128; 3], [__m128; 3])| {
                // SAFETY: as in [`row32`], the neighbour's 18 values within x
                let v = vals.add(BLOCK * ia);
                _mm_prefetch::<_MM_HINT_T0>(v.wrapping_offset(pf) as *const i8);
                let xp = xs.add(18 * *sm.pattern.cols.get_unchecked(ia) as usize);
                for j in 0..3 {
                    let xl = _mm_loadu_ps(xp.add(6 * j));
                    let xh = _mm_castsi128_ps(_mm_loadl_epi64(xp.add(6 * j + 4) as *const __m128i));
                    for r in 0..3 {
                        let c = _mm_broadcast_ss(&*v.add(4 * r + j));
                        acc.0[r] = _mm_fmadd_ps(c, xl, acc.0[r]);
                        acc.1[r] = _mm_fmadd_ps(c, xh, acc.1[r]);
                    }
                }
            };
            let (mut p, mut q) = ((lo, hi), (lo2, hi2));
            in_row!(sm, $b, $lower, pf, one, p, q);
            (lo, hi, lo2, hi2) = (p.0, p.1, q.0, q.1);
            let mut out = [0.0; 18];
            for r in 0..3 {
                let (l, h) = (_mm_add_ps(lo[r], lo2[r]), _mm_add_ps(hi[r], hi2[r]));
                _mm256_storeu_pd(out.as_mut_ptr().add(6 * r), _mm256_cvtps_pd(l));
                _mm_storeu_pd(out.as_mut_ptr().add(6 * r + 4), _mm_cvtps_pd(h));
            }
            out
        }};
    }

    thread_local! {
        /// x rounded to single precision, what the smoother's kernels read (a buffer kept per
        /// thread so that a sweep allocates nothing once it has run).
        static X32: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    }

    /// The smoother's two kernels of one width (`$k` interleaved columns, `$row` its
    /// single-precision row macro): a Gauss–Seidel sweep and the residual, the row sums in
    /// single precision. The V-cycle is only CG's preconditioner and each of its levels solves
    /// a residual equation from zero, so single-precision sums (relative error ~1e-7 of a row's
    /// |A x|) are far below what the smoothing itself leaves; CG's own residual and products
    /// stay in double precision, so its tolerance holds. x (double) is what is updated; its
    /// single copy follows each row's update. Each is `unsafe` only for its target features:
    /// the caller checks that the CPU has AVX2 and FMA; the reads are bounds-checked.
    macro_rules! smoother {
        ($gs:ident, $res:ident, $up:ident, $row:ident, $k:expr, $pad:expr) => {
            /// res ← −U (x − res): the residual after a forward sweep from `res` (what x
            /// was before it), summed in single precision. Safety: AVX2 and FMA present.
            #[target_feature(enable = "avx2,fma")]
            pub unsafe fn $up(sm: Sweep<'_>, x: &[f64], res: &mut [f64]) {
                const M: usize = 3 * $k;
                let mut x32 = X32.take();
                {
                    let nb = sm.rows();
                    assert!(x.len() == M * nb && res.len() == x.len());
                    // the sweep's change, padded as the row kernels read x
                    x32.clear();
                    x32.resize($pad * nb, 0.0);
                    for b in 0..nb {
                        for c in 0..M {
                            x32[$pad * b + c] = (x[M * b + c] - res[M * b + c]) as f32;
                        }
                    }
                    for b in 0..nb {
                        let ax = $row!(sm, b, Part::Upper, &x32[..], PF);
                        for i in 0..M {
                            res[M * b + i] = -ax[i];
                        }
                    }
                }
                X32.set(x32);
            }

            /// One Gauss–Seidel sweep. Safety: AVX2 and FMA present.
            #[target_feature(enable = "avx2,fma")]
            pub unsafe fn $gs(
                sm: Sweep<'_>,
                r: &[f64],
                x: &mut [f64],
                forward: bool,
                from_zero: bool,
            ) {
                const M: usize = 3 * $k;
                // the buffer taken out of its cell, not borrowed in a closure: the compiler
                // left such a closure out of line, and the sweep's code then depended on it
                let mut x32 = X32.take();
                {
                    let x32 = &mut x32;
                    let nb = sm.rows();
                    // what the row kernels' unchecked reads rest on (with the pattern's checks)
                    assert!(x.len() == M * nb && r.len() == x.len());
                    to_single(x, x32, nb, M, $pad);
                    // the direction a constant in each copy of the loop: the row's reading
                    // order and prefetch then cost nothing per block
                    macro_rules! sweep {
                        ($pf:expr) => {
                            for q in 0..nb {
                                let b = if $pf > 0 { q } else { nb - 1 - q };
                                let part = if from_zero && $pf > 0 {
                                    Part::Lower
                                } else {
                                    Part::All
                                };
                                let mut ax = $row!(sm, b, part, &x32[..], $pf);
                                sm.update(&mut ax, r, x, b, $k);
                                for c in 0..M {
                                    x32[$pad * b + c] = x[M * b + c] as f32;
                                }
                            }
                        };
                    }
                    if forward {
                        sweep!(PF)
                    } else {
                        sweep!(-PF)
                    }
                }
                X32.set(x32);
            }

            /// res = r − A X, A X summed in single precision. Safety: AVX2 and FMA present.
            #[target_feature(enable = "avx2,fma")]
            pub unsafe fn $res(sm: Sweep<'_>, r: &[f64], x: &[f64], res: &mut [f64]) {
                const M: usize = 3 * $k;
                let mut x32 = X32.take();
                {
                    let x32 = &mut x32;
                    let nb = sm.rows();
                    assert!(x.len() == M * nb && r.len() == x.len() && res.len() == x.len());
                    to_single(x, x32, nb, M, $pad);
                    for b in 0..nb {
                        let mut ax = $row!(sm, b, Part::All, &x32[..], PF);
                        sm.shifted(&mut ax, x, b, $k);
                        for i in 0..M {
                            res[M * b + i] = r[M * b + i] - ax[i];
                        }
                    }
                }
                X32.set(x32);
            }
        };
    }

    /// x (`m` values a node block) rounded to single precision into `x32`, `pad` ≥ m values a
    /// node block (the rest zero).
    #[inline(always)]
    fn to_single(x: &[f64], x32: &mut Vec<f32>, nb: usize, m: usize, pad: usize) {
        x32.clear();
        x32.resize(pad * nb, 0.0);
        for (o, v) in x32.chunks_exact_mut(pad).zip(x.chunks_exact(m)) {
            for (o, v) in o.iter_mut().zip(v) {
                *o = *v as f32;
            }
        }
    }

    smoother!(gauss_seidel_1, residual_1, upper_residual_1, row32, 1, 4);
    smoother!(gauss_seidel_6, residual_6, upper_residual_6, row6_32, 6, 18);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::PORTABLE;

    /// A symmetric, diagonally dominant system on a 27-point lattice of 5 × 4 × 3 nodes, the
    /// fine level's pattern, with values from a fixed pseudo-random sequence.
    fn lattice_system() -> System {
        let (nx, ny, nz) = (5i32, 4i32, 3i32);
        let id = |i: i32, j: i32, k: i32| ((k * ny + j) * nx + i) as u32;
        let mut pattern = Vec::new();
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    let mut l = Vec::new();
                    for (dk, dj, di) in (0..27).map(|t| (t / 9 - 1, t / 3 % 3 - 1, t % 3 - 1)) {
                        let (a, b, c) = (i + di, j + dj, k + dk);
                        if (0..nx).contains(&a) && (0..ny).contains(&b) && (0..nz).contains(&c) {
                            l.push(id(a, b, c));
                        }
                    }
                    l.sort();
                    pattern.push(l);
                }
            }
        }
        let mut a = System::from_block_pattern(&pattern);
        let mut uniform = crate::test_rng(0x9e3779b97f4a7c15u64);
        let mut rnd = move || uniform() - 0.5;
        for b in 0..pattern.len() {
            for &c in &pattern[b] {
                if (c as usize) < b {
                    continue;
                }
                for cj in 0..3 {
                    for ci in 0..3 {
                        // A(3c + ci, 3b + cj), and its mirror A(3b + cj, 3c + ci)
                        let mut v = rnd();
                        if c as usize == b {
                            if ci < cj {
                                continue;
                            }
                            v += if ci == cj { 40.0 } else { 0.0 };
                        }
                        *a.get_mut(3 * c as usize + ci, 3 * b + cj) = v;
                        *a.get_mut(3 * b + cj, 3 * c as usize + ci) = v;
                    }
                }
            }
        }
        a
    }

    fn max_diff(u: &[f64], v: &[f64]) -> f64 {
        u.iter()
            .zip(v)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max)
    }

    /// The mesh of [`lattice_system`]'s 5 × 4 × 3 nodes: unit cells, every node an unknown.
    fn lattice_mesh() -> Mesh {
        let (nx, ny, nz) = (5u32, 4u32, 3u32);
        let id = |i: u32, j: u32, k: u32| (k * ny + j) * nx + i;
        let mut elements = Vec::new();
        for k in 0..nz - 1 {
            for j in 0..ny - 1 {
                for i in 0..nx - 1 {
                    let nodes = std::array::from_fn(|c| {
                        let [di, dj, dk] = crate::hex::corner(c);
                        id(i + di as u32, j + dj as u32, k + dk as u32)
                    });
                    elements.push(MeshElement {
                        origin: [i, j, k],
                        size: 1,
                        nodes,
                    });
                }
            }
        }
        let lattice = (0..nx * ny * nz)
            .map(|n| [n % nx, n / nx % ny, n / (nx * ny)])
            .collect();
        Mesh {
            elements,
            lattice,
            unknown: (0..nx * ny * nz).collect(),
            unknowns: (nx * ny * nz) as usize,
            conforming: true,
        }
    }

    /// Each coarse operator is Pᵀ A P, against the dense triple product of its level's P and
    /// the level above, and exactly symmetric (its lower blocks are its upper ones mirrored).
    /// A renewal of the marked columns only ([`GalerkinPlan::apply_columns`]) gives every pair
    /// stored in a marked column the full product's value, bit for bit, and keeps the others.
    #[test]
    fn partial_renewal_sums_the_marked_columns_as_a_full_one() {
        let mesh = lattice_mesh();
        let a = lattice_system();
        let mut mg = Multigrid::build(&mesh, 1, &a, 10);
        mg.refresh(&a).unwrap();
        // another system on the same pattern (a shift that differs block by block)
        let mut b = a.clone();
        let shift: Vec<f64> = (0..a.blocks()).map(|i| 1.0 + (i % 5) as f64).collect();
        add_block_diagonal(&mut b, &shift, 1.0);
        let mut slot = Vec::new();
        let l = &mut mg.levels[0];
        let old = l.a.clone();
        let mut full = l.a.clone();
        l.plan.apply(&b, &l.p, &mut full, &mut slot);
        let mask: Vec<bool> = (0..l.a.blocks()).map(|c| c % 3 == 1).collect();
        let marked: Vec<u32> = (0..l.a.blocks() as u32)
            .filter(|&c| mask[c as usize])
            .collect();
        let mut part = l.a.clone();
        l.plan
            .apply_columns(&b, &l.p, &mut part, &mut slot, &marked, &mask);
        let (mut renewed, mut kept) = (0, 0);
        for c in 0..part.blocks() {
            for &q in part.block_column(c) {
                let at = System::at(part.slot(q, c as u32).unwrap(), 0, 0);
                let (got, new, was) = (
                    &part.values[at..at + 9],
                    &full.values[at..at + 9],
                    &old.values[at..at + 9],
                );
                if mask[c.max(q as usize)] {
                    assert_eq!(got, new, "block ({q}, {c}) renewed");
                    renewed += 1;
                } else {
                    assert_eq!(got, was, "block ({q}, {c}) kept");
                    kept += 1;
                }
            }
        }
        // and the test can tell them apart: the shift changed what was renewed
        assert!(renewed > 0 && kept > 0 && full.values != old.values);
    }

    #[test]
    fn the_coarse_operators_are_the_dense_galerkin_products() {
        let mesh = lattice_mesh();
        let a = lattice_system();
        let mut mg = Multigrid::build(&mesh, 1, &a, 10);
        assert!(mg.levels.len() >= 2, "{:?}", mg.level_dofs(a.n));
        mg.refresh(&a).unwrap();
        let dense = |s: &System| {
            let mut d = vec![vec![0.0; s.n]; s.n];
            for c in 0..s.n {
                for r in 0..s.n {
                    d[r][c] = s.get(r, c);
                }
            }
            d
        };
        let mut finer = dense(&a);
        for l in &mg.levels {
            let (nf, nc) = (finer.len(), l.a.n);
            // P (nf × nc): unknown 3f + c takes w of coarse unknown 3q + c
            let mut p = vec![vec![0.0; nc]; nf];
            for f in 0..nf / 3 {
                for &(q, w) in l.p.row(f) {
                    for c in 0..3 {
                        p[3 * f + c][3 * q as usize + c] = w;
                    }
                }
            }
            let mut want = vec![vec![0.0; nc]; nc];
            for i in 0..nc {
                for j in 0..nc {
                    let mut sum = 0.0;
                    for r in 0..nf {
                        if p[r][i] == 0.0 {
                            continue;
                        }
                        for t in 0..nf {
                            sum += p[r][i] * finer[r][t] * p[t][j];
                        }
                    }
                    want[i][j] = sum;
                }
            }
            let got = dense(&l.a);
            let scale = want.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
            for i in 0..nc {
                for j in 0..nc {
                    assert!(
                        (got[i][j] - want[i][j]).abs() < 1e-12 * scale,
                        "({i}, {j}): {} against {}",
                        got[i][j],
                        want[i][j]
                    );
                    assert_eq!(got[i][j], got[j][i], "({i}, {j}) not symmetric");
                }
            }
            finer = got;
        }
    }

    /// The V-cycle for A − S on A's hierarchy (the fine level sweeping A's blocks with the
    /// shift, the coarse levels A_c − S_c) is the V-cycle of a hierarchy built for A − S
    /// itself, to the single precision the smoothers store: its coarse operators are exactly
    /// Galerkin's, its sweeps exactly Gauss–Seidel's on A − S.
    #[test]
    fn the_shifted_cycle_is_the_shifted_systems_own() {
        let mesh = lattice_mesh();
        let a = lattice_system();
        let shift: Vec<f64> = (0..a.blocks()).map(|b| 5.0 + (b % 7) as f64).collect();
        let mut shifted = a.clone();
        add_block_diagonal(&mut shifted, &shift, -1.0);
        let mut own = Multigrid::build(&mesh, 1, &shifted, 10);
        own.refresh(&shifted).unwrap();
        own.prepare(&shifted).unwrap();
        let mut mg = Multigrid::build(&mesh, 1, &a, 10);
        assert!(mg.level_dofs(a.n).len() >= 3, "{:?}", mg.level_dofs(a.n));
        mg.refresh(&a).unwrap();
        mg.prepare(&a).unwrap();
        mg.prepare_shifted(&a, &shift).unwrap();
        // the coarse operators themselves, to rounding: Galerkin's of A − S
        let second = mg.second.as_ref().unwrap();
        assert_eq!(second.levels.len(), own.levels.len());
        for (sl, ol) in second.levels.iter().zip(&own.levels) {
            let scale = ol.a.values.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let d = max_diff(&sl.a.values, &ol.a.values);
            assert!(d < 1e-12 * scale, "coarse operator {d:e} of {scale:e}");
        }
        for k in [1usize, 6] {
            let r: Vec<f64> = (0..a.n * k).map(|i| (i as f64 * 0.23).sin()).collect();
            let (mut z, mut z_own, mut z_plain) =
                (vec![0.0; a.n * k], vec![0.0; a.n * k], vec![0.0; a.n * k]);
            mg.apply_shifted(&a, &r, &mut z, k);
            own.apply(&shifted, &r, &mut z_own, k);
            mg.apply(&a, &r, &mut z_plain, k);
            let scale = z_own.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let d = max_diff(&z, &z_own);
            assert!(d < 1e-5 * scale, "k = {k}: {d:e} of {scale:e}");
            // and the shift matters: A's own cycle is far from it
            assert!(max_diff(&z_plain, &z_own) > 1e-2 * scale, "k = {k}");
        }
        // a renewal of A's coarse operators renews the shifted ones
        let mut b = a.clone();
        for v in &mut b.values {
            *v *= 1.5;
        }
        let mut shifted_b = b.clone();
        add_block_diagonal(&mut shifted_b, &shift, -1.0);
        mg.refresh(&b).unwrap();
        mg.prepare(&b).unwrap();
        mg.prepare_shifted(&b, &shift).unwrap();
        own.refresh(&shifted_b).unwrap();
        own.prepare(&shifted_b).unwrap();
        let r: Vec<f64> = (0..a.n).map(|i| (i as f64 * 0.41).cos()).collect();
        let (mut z, mut z_own) = (vec![0.0; a.n], vec![0.0; a.n]);
        mg.apply_shifted(&b, &r, &mut z, 1);
        own.apply(&shifted_b, &r, &mut z_own, 1);
        let scale = z_own.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(max_diff(&z, &z_own) < 1e-5 * scale, "after a renewal");
    }

    /// The vector kernels (one column, six) compute what the portable ones do, to the rounding
    /// of a fused multiply-add: both Gauss–Seidel directions, the first sweep from zero, the
    /// residual and the double-precision product; and that product is `System::mul`'s.
    /// After a forward sweep, `upper_residual` (−U times the sweep's change) is the residual
    /// `residual` computes, for both widths, both kernels, from zero and from a guess, with and
    /// without a diagonal shift; and it differs where the sweep's start is not what `res` held.
    #[test]
    fn the_residual_after_a_forward_sweep_is_minus_u_times_its_change() {
        let a = lattice_system();
        let mut sm = Smoother::default();
        sm.load(&a).unwrap();
        let shift: Vec<f64> = (0..a.blocks()).map(|b| 0.05 * (b % 3) as f64).collect();
        let mut dinv = Vec::new();
        for (b, &sb) in shift.iter().enumerate() {
            dinv.push(
                (a.diagonal_block(b) - Matrix3::identity() * sb)
                    .try_inverse()
                    .unwrap(),
            );
        }
        for k in [1usize, 6] {
            let r: Vec<f64> = (0..a.n * k).map(|i| (i as f64 * 0.23).cos()).collect();
            let guess: Vec<f64> = (0..a.n * k)
                .map(|i| 0.1 * (i as f64 * 0.41).sin())
                .collect();
            for portable in [true, false] {
                PORTABLE.with(|p| p.set(portable));
                for shifted in [false, true] {
                    let sw = if shifted {
                        sm.sweep_with(&a, &dinv, &shift)
                    } else {
                        sm.sweep(&a)
                    };
                    for from_zero in [true, false] {
                        let mut x = if from_zero {
                            vec![0.0; a.n * k]
                        } else {
                            guess.clone()
                        };
                        let mut up = x.clone();
                        type Gs = fn(&System, Sweep<'_>, &[f64], &mut [f64], usize, bool, bool);
                        type Res = fn(&System, Sweep<'_>, &[f64], &[f64], &mut [f64], usize);
                        type Up = fn(&System, Sweep<'_>, &[f64], &mut [f64], usize);
                        let (gs, rs, us): (Gs, Res, Up) = match k {
                            1 => (gauss_seidel::<1>, residual::<1>, upper_residual::<1>),
                            _ => (gauss_seidel::<6>, residual::<6>, upper_residual::<6>),
                        };
                        gs(&a, sw, &r, &mut x, k, true, from_zero);
                        let mut full = vec![0.0; a.n * k];
                        rs(&a, sw, &r, &x, &mut full, k);
                        us(&a, sw, &x, &mut up, k);
                        let scale = full.iter().fold(0.0f64, |m, v: &f64| m.max(v.abs()));
                        let d = max_diff(&full, &up);
                        assert!(scale > 1e-3 && d < 1e-5 * scale.max(1.0), "k {k} portable {portable} shifted {shifted} from zero {from_zero}: {d} of {scale}");
                        // a wrong start (zero where the sweep began at the guess) is not it
                        if !from_zero {
                            let mut wrong = vec![0.0; a.n * k];
                            us(&a, sw, &x, &mut wrong, k);
                            assert!(max_diff(&full, &wrong) > 1e-2 * scale, "k {k}");
                        }
                    }
                }
            }
            PORTABLE.with(|p| p.set(false));
        }
    }

    #[test]
    fn vector_and_portable_kernels_agree() {
        if !vector_kernels() {
            // the comparison's vector half cannot run on this CPU: said where people see it,
            // a failure where every test must run (CI)
            let why =
                "no AVX2 + FMA on this CPU: the portable kernels are compared with themselves";
            assert!(
                std::env::var_os("INCISE_REQUIRE_ALL").is_none(),
                "vector_and_portable_kernels_agree: INCISE_REQUIRE_ALL is set but {why}"
            );
            eprintln!("skipped vector_and_portable_kernels_agree: {why}");
            // where tests/run.sh lists the skips (the integration tests' CARGO_TARGET_TMPDIR)
            let log = std::env::var_os("INCISE_SKIP_LOG")
                .map(std::path::PathBuf::from)
                .or_else(|| {
                    std::env::var_os("CARGO_TARGET_DIR")
                        .map(|t| std::path::PathBuf::from(t).join("tmp/incise-skipped.txt"))
                })
                .unwrap_or_else(|| {
                    concat!(
                        env!("CARGO_MANIFEST_DIR"),
                        "/../../target/tmp/incise-skipped.txt"
                    )
                    .into()
                });
            use std::io::Write;
            if let Ok(mut f) = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(log)
            {
                let _ = writeln!(f, "vector_and_portable_kernels_agree: {why}");
            }
        }
        let a = lattice_system();
        let mut sm = Smoother::default();
        sm.load(&a).unwrap();
        let mut y = vec![0.0; a.n];
        let x: Vec<f64> = (0..a.n).map(|i| (i as f64 * 0.37).sin()).collect();
        a.mul(&x, &mut y);
        let mut y1 = vec![0.0; a.n];
        sm.mul(&a, &x, &mut y1, 1);
        assert!(max_diff(&y, &y1) < 1e-12, "{}", max_diff(&y, &y1));
        for k in [1usize, 6] {
            let r: Vec<f64> = (0..a.n * k).map(|i| (i as f64 * 0.11).cos()).collect();
            let run = |portable: bool| {
                PORTABLE.with(|p| p.set(portable));
                let mut x = vec![0.0; a.n * k];
                let mut res = vec![0.0; a.n * k];
                let mut prod = vec![0.0; a.n * k];
                type Gs = fn(&System, Sweep<'_>, &[f64], &mut [f64], usize, bool, bool);
                type Residual = fn(&System, Sweep<'_>, &[f64], &[f64], &mut [f64], usize);
                let (gs, rs): (Gs, Residual) = match k {
                    1 => (gauss_seidel::<1>, residual::<1>),
                    _ => (gauss_seidel::<6>, residual::<6>),
                };
                gs(&a, sm.sweep(&a), &r, &mut x, k, true, true);
                gs(&a, sm.sweep(&a), &r, &mut x, k, true, false);
                gs(&a, sm.sweep(&a), &r, &mut x, k, false, false);
                rs(&a, sm.sweep(&a), &r, &x, &mut res, k);
                sm.mul(&a, &x, &mut prod, k);
                // and the kernel for any width, on the same data
                let mut xg = vec![0.0; a.n * k];
                gauss_seidel::<0>(&a, sm.sweep(&a), &r, &mut xg, k, true, true);
                PORTABLE.with(|p| p.set(false));
                (x, res, prod, xg)
            };
            let (xv, rv, pv, _) = run(false);
            let (xp, rp, pp, xg) = run(true);
            let scale = xp.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(scale > 1e-3, "the sweeps moved x");
            // the vector smoother kernels sum each row in single precision (their note):
            // (measured: 1.7e-7 of the scale apart, the residuals 1.7e-7), and the product
            // of their x differs by as much; the double product itself is checked above
            let (sweep_tol, res_tol) = (1e-5, 1e-5);
            assert!(
                max_diff(&xv, &xp) < sweep_tol * scale,
                "k = {k}: sweeps {}",
                max_diff(&xv, &xp)
            );
            assert!(
                max_diff(&rv, &rp) < res_tol,
                "k = {k}: residual {}",
                max_diff(&rv, &rp)
            );
            assert!(
                max_diff(&pv, &pp) < res_tol,
                "k = {k}: product {}",
                max_diff(&pv, &pp)
            );
            // the first sweep from zero alone, through the any-width kernel
            let mut x1 = vec![0.0; a.n * k];
            PORTABLE.with(|p| p.set(true));
            match k {
                1 => gauss_seidel::<1>(&a, sm.sweep(&a), &r, &mut x1, k, true, false),
                _ => gauss_seidel::<6>(&a, sm.sweep(&a), &r, &mut x1, k, true, false),
            }
            PORTABLE.with(|p| p.set(false));
            assert!(
                max_diff(&x1, &xg) < 1e-12 * scale,
                "k = {k}: from zero {}",
                max_diff(&x1, &xg)
            );
            // the six columns are six one-column problems
            if k == 6 {
                let mut exact = vec![0.0; a.n * 6];
                a.mul_cols(&xp, &mut exact, 6);
                assert!(max_diff(&exact, &pp) < 1e-11, "six-column product");
            }
        }
    }
}
