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
use crate::solver::{Factor, System};
use nalgebra::{Matrix3, Vector3};
use std::collections::HashMap;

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
}

/// Levels are added while the coarser one has more than this many node blocks (3 dofs each):
/// below it the direct factorisation is cheaper than another level (the 1 mm brain: levels of
/// 11,562 / 2,058 / 444 dofs solved 20 % faster than stopping at 2,058).
pub const COARSEST_BLOCKS: usize = 250;

/// Gauss–Seidel sweeps before and after each coarse correction. Measured on the 1 mm brain
/// (11,562 dofs, 3 levels; `incise bench sim --scene brain-1mm --method pcg-multigrid`): 1 sweep
/// 12.8 CG iterations a step, 2: 6.7, 3: 5.4 (the fastest solve), 4: 4.4, 6: 3.6.
pub const SWEEPS: usize = 3;

/// The prolongation from a coarse level's unknowns to a finer one's, node block by node block
/// (the same weight on x, y and z), and its transpose.
#[derive(Clone, Debug, Default)]
pub struct Transfer {
    ptr: Vec<u32>,
    to: Vec<(u32, f64)>,
    t_ptr: Vec<u32>,
    t_from: Vec<(u32, f64)>,
    pub coarse: usize,
}

impl Transfer {
    /// Finer unknowns (rows).
    pub fn rows(&self) -> usize {
        self.ptr.len() - 1
    }

    fn from_rows(rows: Vec<Vec<(u32, f64)>>, coarse: usize) -> Self {
        let mut ptr = Vec::with_capacity(rows.len() + 1);
        let mut to = Vec::new();
        let mut count = vec![0u32; coarse + 1];
        ptr.push(0);
        for r in &rows {
            for &(c, _) in r {
                count[c as usize + 1] += 1;
            }
            to.extend_from_slice(r);
            ptr.push(to.len() as u32);
        }
        for c in 0..coarse {
            count[c + 1] += count[c];
        }
        let t_ptr = count.clone();
        let mut t_from = vec![(0u32, 0.0); to.len()];
        for (f, r) in rows.iter().enumerate() {
            for &(c, w) in r {
                let k = &mut count[c as usize];
                t_from[*k as usize] = (f as u32, w);
                *k += 1;
            }
        }
        Self {
            ptr,
            to,
            t_ptr,
            t_from,
            coarse,
        }
    }

    /// Finer unknown `f`'s row: (coarse unknown, weight).
    pub fn row(&self, f: usize) -> &[(u32, f64)] {
        &self.to[self.ptr[f] as usize..self.ptr[f + 1] as usize]
    }

    fn col(&self, c: usize) -> &[(u32, f64)] {
        &self.t_from[self.t_ptr[c] as usize..self.t_ptr[c + 1] as usize]
    }

    /// rc = Pᵀ r, for `k` columns (interleaved: unknown i's column c at i·k + c).
    fn restrict(&self, r: &[f64], rc: &mut [f64], k: usize) {
        let m = 3 * k;
        for c in 0..self.coarse {
            let out = &mut rc[c * m..(c + 1) * m];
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
        let m = 3 * k;
        for f in 0..self.rows() {
            let out = &mut x[f * m..(f + 1) * m];
            for &(c, w) in self.row(f) {
                let c = c as usize * m;
                for (o, v) in out.iter_mut().zip(&ec[c..c + m]) {
                    *o += w * v;
                }
            }
        }
    }
}

/// One level coarser, cells of edge `size` voxels: its mesh and the prolongation from it.
pub fn coarsen(fine: &Mesh, size: u32) -> (Mesh, Transfer) {
    let ne = fine.elements.len();
    let cell_of = |e: &MeshElement| -> [u32; 3] { std::array::from_fn(|d| e.origin[d] / size) };
    // components of the finer elements inside each coarse cell: elements sharing a node
    let mut uf = UnionFind::new(ne);
    let mut seen: HashMap<([u32; 3], u32), u32> = HashMap::with_capacity(8 * ne);
    for (i, e) in fine.elements.iter().enumerate() {
        let c = cell_of(e);
        for &n in &e.nodes {
            match seen.entry((c, n)) {
                std::collections::hash_map::Entry::Occupied(o) => uf.union(*o.get() as usize, i),
                std::collections::hash_map::Entry::Vacant(v) => {
                    v.insert(i as u32);
                }
            }
        }
    }
    let mut coarse_of = vec![NONE; ne];
    let mut roots: HashMap<usize, u32> = HashMap::new();
    let mut origins: Vec<[u32; 3]> = Vec::new();
    for (i, e) in fine.elements.iter().enumerate() {
        let r = uf.find(i);
        let id = *roots.entry(r).or_insert_with(|| {
            let c = cell_of(e);
            origins.push(std::array::from_fn(|d| c[d] * size));
            (origins.len() - 1) as u32
        });
        coarse_of[i] = id;
    }
    let nc = origins.len();
    // corner slots (8 per coarse element), shared where a finer node on their common boundary
    // belongs to both coarse elements
    let mut slots = UnionFind::new(8 * nc);
    let mut at: HashMap<(u32, [u32; 3]), u32> = HashMap::new();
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
            for c in 0..8 {
                let b = crate::hex::corner(c);
                if (0..3).any(|d| (u[d] == 0 && b[d] == 1) || (u[d] == size && b[d] == 0)) {
                    continue; // zero weight at this node
                }
                let q: [u32; 3] = std::array::from_fn(|d| o[d] + b[d] as u32 * size);
                let slot = 8 * ce + c as u32;
                match at.entry((n, q)) {
                    std::collections::hash_map::Entry::Occupied(x) => {
                        slots.union(*x.get() as usize, slot as usize)
                    }
                    std::collections::hash_map::Entry::Vacant(v) => {
                        v.insert(slot);
                    }
                }
            }
        }
    }
    // coarse nodes: the slots' roots, numbered in order of appearance
    let mut node_of_root: HashMap<usize, u32> = HashMap::new();
    let mut lattice = Vec::new();
    let mut elements = Vec::with_capacity(nc);
    for (ce, o) in origins.iter().enumerate() {
        let mut nodes = [0u32; 8];
        for (c, node) in nodes.iter_mut().enumerate() {
            let r = slots.find(8 * ce + c);
            *node = *node_of_root.entry(r).or_insert_with(|| {
                let b = crate::hex::corner(c);
                lattice.push(std::array::from_fn(|d| o[d] + b[d] as u32 * size));
                (lattice.len() - 1) as u32
            });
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
        },
        Transfer::from_rows(rows, unknowns),
    )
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

/// A_c ← Pᵀ A P (A_c's pattern from [`galerkin_pattern`]). `slot` is scratch of A_c's size.
fn galerkin_values(a: &System, p: &Transfer, ac: &mut System, slot: &mut Vec<u32>) {
    slot.clear();
    slot.resize(p.coarse, NONE);
    ac.values.fill(0.0);
    for cj in 0..p.coarse {
        let nbc = &ac.nb[ac.nb_ptr[cj]..ac.nb_ptr[cj + 1]];
        for (k, &ci) in nbc.iter().enumerate() {
            slot[ci as usize] = k as u32;
        }
        let bases: [usize; 3] = std::array::from_fn(|c| ac.col_ptr[3 * cj + c]);
        for &(j, wj) in p.col(cj) {
            let j = j as usize;
            let nb = a.block_column(j);
            let abase: [usize; 3] = std::array::from_fn(|c| a.col_ptr[3 * j + c]);
            for (k, &i) in nb.iter().enumerate() {
                let mut blk = [[0.0; 3]; 3]; // blk[col][row]
                for (c, col) in blk.iter_mut().enumerate() {
                    col.copy_from_slice(&a.values[abase[c] + 3 * k..abase[c] + 3 * k + 3]);
                }
                for &(ci, wi) in p.row(i as usize) {
                    let w = wi * wj;
                    let s = 3 * slot[ci as usize] as usize;
                    for (c, col) in blk.iter().enumerate() {
                        let v = &mut ac.values[bases[c] + s..bases[c] + s + 3];
                        v[0] += w * col[0];
                        v[1] += w * col[1];
                        v[2] += w * col[2];
                    }
                }
            }
        }
    }
}

/// The inverse of each node's 3×3 diagonal block (the smoother's).
fn diagonal_inverses(a: &System, out: &mut Vec<Matrix3<f64>>) -> Result<(), SimError> {
    out.clear();
    for b in 0..a.blocks() {
        let d = a.diagonal_block(b);
        let inv = d.try_inverse().filter(|m| m.iter().all(|x| x.is_finite()));
        out.push(inv.ok_or_else(|| {
            SimError::NotPositiveDefinite(format!("singular diagonal block at node {b}"))
        })?);
    }
    Ok(())
}

/// One Gauss–Seidel sweep over the node blocks of A x = r: x_b += D_b⁻¹ (r − A x)_b, in order
/// (`forward`) or in reverse; `k` columns interleaved, each node block's matrix entries read
/// once for all of them.
fn gauss_seidel(
    a: &System,
    dinv: &[Matrix3<f64>],
    r: &[f64],
    x: &mut [f64],
    k: usize,
    forward: bool,
) {
    let nb = a.blocks();
    let mut ax = [0.0; 3 * crate::solver::MAX_COLS];
    let m = 3 * k;
    for q in 0..nb {
        let b = if forward { q } else { nb - 1 - q };
        a.block_row_times_k(b, x, k, &mut ax[..m]);
        let d = &dinv[b];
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
}

/// A coarser level: the prolongation into the finer one, its operator, the smoother's diagonal
/// inverses, and its vectors.
struct Level {
    p: Transfer,
    a: System,
    dinv: Vec<Matrix3<f64>>,
    r: Vec<f64>,
    x: Vec<f64>,
    res: Vec<f64>,
}

/// The multigrid preconditioner of one pattern: its levels (built once per topology), the coarse
/// operators and the coarsest factor (refreshed when they have aged).
pub struct Multigrid {
    levels: Vec<Level>,
    fine_dinv: Vec<Matrix3<f64>>,
    fine_res: Vec<f64>,
    coarsest: Option<Factor>,
    /// The coarsest level's right-hand sides, column-major for the factor.
    coarse_cols: Vec<f64>,
    /// The coarsest operator's values with its diagonal shift, what is factorised (a buffer
    /// kept between renewals).
    shifted: Vec<f64>,
    slot: Vec<u32>,
    /// Gauss–Seidel sweeps before and after each coarse correction.
    pub sweeps: usize,
    ready: bool,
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
            let (coarse, p) = coarsen(&cur, s);
            if coarse.unknowns == 0 || 4 * coarse.unknowns > 3 * n {
                break; // no longer shrinking: factorise this level
            }
            let finer = levels.last().map(|l| &l.a).unwrap_or(a);
            let pattern = galerkin_pattern(finer, &p);
            let ac = System::from_block_pattern(&pattern);
            levels.push(Level {
                p,
                a: ac,
                dinv: Vec::new(),
                r: Vec::new(),
                x: Vec::new(),
                res: Vec::new(),
            });
            n = coarse.unknowns;
            cur = coarse;
        }
        Self {
            levels,
            fine_dinv: Vec::new(),
            fine_res: Vec::new(),
            coarsest: None,
            coarse_cols: Vec::new(),
            shifted: Vec::new(),
            slot: Vec::new(),
            sweeps: SWEEPS,
            ready: false,
        }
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

    /// Recompute the coarse operators from `a` and factorise the coarsest.
    pub fn refresh(&mut self, a: &System) -> Result<(), SimError> {
        self.ready = false;
        for k in 0..self.levels.len() {
            let (done, rest) = self.levels.split_at_mut(k);
            let finer = done.last().map(|l| &l.a).unwrap_or(a);
            let lvl = &mut rest[0];
            galerkin_values(finer, &lvl.p, &mut lvl.a, &mut self.slot);
        }
        let last = self.levels.len();
        for k in 0..last.saturating_sub(1) {
            let l = &mut self.levels[k];
            diagonal_inverses(&l.a, &mut l.dinv)?;
        }
        let coarsest = self.levels.last().map(|l| &l.a).unwrap_or(a);
        let factor = match self.coarsest.as_mut() {
            Some(f) => f,
            None => self.coarsest.insert(Factor::analyse(coarsest.symbolic())?),
        };
        // a coarse function that only fixed or cut-off fine nodes would carry makes Pᵀ A P
        // singular along it; a shift far below the diagonal keeps the factor defined there
        // without changing the correction elsewhere
        let shifted = &mut self.shifted;
        shifted.clear();
        shifted.extend_from_slice(&coarsest.values);
        for &d in &coarsest.diag {
            shifted[d] *= 1.0 + 1e-10;
            if !(shifted[d] > 0.0) {
                shifted[d] = 1e-30;
            }
        }
        factor.factorize(faer::sparse::SparseColMatRef::new(
            coarsest.symbolic(),
            shifted,
        ))?;
        self.ready = true;
        Ok(())
    }

    /// Prepare a cycle on `a` (the current system): the fine smoother's diagonal.
    pub fn prepare(&mut self, a: &System) -> Result<(), SimError> {
        if !self.levels.is_empty() {
            diagonal_inverses(a, &mut self.fine_dinv)?;
        }
        Ok(())
    }

    /// z ← one V-cycle on A z = r from z = 0, for `k` ≤ [`crate::solver::MAX_COLS`] columns
    /// (interleaved: unknown i's column c at i·k + c).
    pub fn apply(&mut self, a: &System, r: &[f64], z: &mut [f64], k: usize) {
        let factor = self.coarsest.as_mut().expect("refresh before apply");
        self.fine_res.resize(a.n * k, 0.0);
        for l in &mut self.levels {
            for v in [&mut l.r, &mut l.x, &mut l.res] {
                v.resize(l.a.n * k, 0.0);
            }
        }
        self.coarse_cols
            .resize(self.levels.last().map_or(a.n, |l| l.a.n) * k, 0.0);
        vcycle(
            a,
            &self.fine_dinv,
            r,
            z,
            &mut self.fine_res,
            &mut self.levels,
            factor,
            &mut self.coarse_cols,
            self.sweeps,
            k,
        );
    }
}

#[allow(clippy::too_many_arguments)]
fn vcycle(
    a: &System,
    dinv: &[Matrix3<f64>],
    r: &[f64],
    x: &mut [f64],
    res: &mut [f64],
    coarser: &mut [Level],
    factor: &mut Factor,
    cols: &mut [f64],
    sweeps: usize,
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
            x.fill(0.0);
            for _ in 0..sweeps {
                gauss_seidel(a, dinv, r, x, k, true);
            }
            a.mul_cols(x, res, k);
            for (q, ri) in res.iter_mut().zip(r) {
                *q = ri - *q;
            }
            let Level {
                p,
                a: ac,
                dinv: dc,
                r: rc,
                x: xc,
                res: resc,
            } = next;
            p.restrict(res, rc, k);
            vcycle(ac, dc, rc, xc, resc, rest, factor, cols, sweeps, k);
            p.prolong_add(xc, x, k);
            for _ in 0..sweeps {
                gauss_seidel(a, dinv, r, x, k, false);
            }
        }
    }
}
