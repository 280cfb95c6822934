//! A coarsening kept across topology changes: after a cut, only the coarse cells holding a
//! changed finer cell are coarsened again ([`Coarsening::update`]), and the numbers of every
//! other coarse element, node and unknown stay, so that P's rows, A_c's pattern and the Galerkin
//! plan ([`super::GalerkinPlan::splice`]) change only where the cut reached (issue 16: cost
//! proportional to the cut, not to the body).
//!
//! What is local, and why (the construction is [`super::coarsen`]'s):
//! - a coarse cell's coarse elements are the components of its finer elements: a cell none of
//!   whose finer elements changed keeps them;
//! - the corner slots at a coarse lattice point q are merged only through finer nodes in the
//!   cells around q, so only the points at a changed cell's corners have new coarse nodes;
//! - a finer node's P row names only the coarse nodes at its coarse element's corners, so only
//!   the finer nodes in the cells around such points have new rows.
//!
//! Numbering: a removed coarse element, node or unknown takes the last one's number
//! ([`crate::grid::compaction`]), new ones come at the end, as the grid's own ([`crate::topology`]).

use super::{pack, Mesh, MeshElement, Rows};
use crate::grid::{compaction, UnionFind, NONE};
use rustc_hash::{FxHashMap, FxHashSet};
use std::collections::BTreeSet;

/// What changed in a level's mesh since the hierarchy over it was made (numbers after the change
/// unless said): what [`super::Multigrid::update`] needs to coarsen again only where it reached.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MeshChange {
    /// A lattice point (voxels) in each finer cell whose elements came, went or changed nodes.
    pub cells: Vec<[u32; 3]>,
    /// Elements that existed whose number changed (before, after; after [`NONE`]: removed), and
    /// the numbers of those created.
    pub element_moves: Vec<(u32, u32)>,
    pub created_elements: Vec<u32>,
    /// The same for unknowns (the system's node blocks).
    pub unknown_moves: Vec<(u32, u32)>,
    pub created_unknowns: Vec<u32>,
    /// Unknowns whose row of the system's block pattern changed (a renamed unknown's neighbours
    /// among them).
    pub rows: Vec<u32>,
    /// Unknowns whose row's values the change may have changed besides (the nodes of changed
    /// elements): what a renewal of the coarse operators that only computes what the change
    /// reached must include.
    pub touched: Vec<u32>,
}

fn swap_out<T>(v: &mut Vec<T>, order: &[u32]) {
    for &d in order {
        v.swap_remove(d as usize);
    }
}

fn unpack(k: u64) -> [u32; 3] {
    [
        (k & 0x1f_ffff) as u32,
        ((k >> 21) & 0x1f_ffff) as u32,
        (k >> 42) as u32,
    ]
}

/// One coarsening (finer mesh → coarse cells of edge `size`) with what an update needs.
#[derive(Clone, Debug)]
pub(super) struct Coarsening {
    pub size: u32,
    /// The coarse mesh.
    pub mesh: Mesh,
    /// P's rows.
    pub rows: Rows,
    /// A_c's block pattern: the unknowns of a common coarse element ([`super::element_pattern`]).
    pub pattern: Vec<Vec<u32>>,
    /// The coarse element of each finer element.
    coarse_of: Vec<u32>,
    /// By coarse cell ([`pack`]ed cell coordinates): its finer elements and its coarse ones,
    /// ascending.
    cell_fine: FxHashMap<u64, Vec<u32>>,
    cell_coarse: FxHashMap<u64, Vec<u32>>,
    /// The coarse node of each coarse unknown.
    unknown_node: Vec<u32>,
}

/// What one level's update changed: the coarse mesh's change (the next level's input) and the
/// finer unknowns whose P row changed.
pub(super) struct Updated {
    pub coarse: MeshChange,
    pub p_rows: Vec<u32>,
}

impl Coarsening {
    /// [`super::coarsen`]'s level (the same numbers), where the finer mesh is conforming.
    pub fn new(fine: &Mesh, size: u32) -> Self {
        let (mesh, rows, coarse_of) = super::coarsen_parts(fine, size);
        let pattern = super::element_pattern(&mesh);
        let cell_fine = by_cell(&fine.elements, size);
        let cell_coarse = by_cell(&mesh.elements, size);
        let mut unknown_node = vec![NONE; mesh.unknowns];
        for (n, &u) in mesh.unknown.iter().enumerate() {
            if u != NONE {
                unknown_node[u as usize] = n as u32;
            }
        }
        Self {
            size,
            mesh,
            rows,
            pattern,
            coarse_of,
            cell_fine,
            cell_coarse,
            unknown_node,
        }
    }

    /// Coarse unknown `u`'s lattice point (voxels).
    pub fn point(&self, u: usize) -> [u32; 3] {
        self.mesh.lattice[self.unknown_node[u] as usize]
    }

    /// The coarse cells around coarse lattice point `q` (multiples of the size), each with q's
    /// corner in it.
    fn around(&self, q: [u32; 3]) -> impl Iterator<Item = (u64, usize)> {
        let s = self.size;
        (0..8usize).filter_map(move |a| {
            let b = crate::hex::corner(a);
            let mut c = [0u32; 3];
            for d in 0..3 {
                let base = q[d] / s;
                if (b[d] as u32) > base {
                    return None;
                }
                c[d] = base - b[d] as u32;
            }
            Some((pack(c), a))
        })
    }

    /// The coarse elements with a corner at `q`, and which corner.
    fn slots_at(&self, q: [u32; 3]) -> Vec<(u32, usize)> {
        let mut out = Vec::new();
        for (k, a) in self.around(q) {
            for &e in self.cell_coarse.get(&k).into_iter().flatten() {
                out.push((e, a));
            }
        }
        out
    }

    /// The coarsening of `fine`, the finer mesh after `ch`, redone only in the coarse cells the
    /// change reached. None where it cannot be (a level left without unknowns): the caller
    /// builds the hierarchy afresh.
    pub fn update(&mut self, fine: &Mesh, ch: &MeshChange) -> Option<Updated> {
        let s = self.size;
        // 1. the finer elements: their cells' lists, their coarse elements carried with them
        let mut dirty: BTreeSet<u64> = ch.cells.iter().map(|&p| key(p, s)).collect();
        let mut touched: FxHashSet<u64> = FxHashSet::default();
        let mut carried = Vec::new();
        for &(before, after) in &ch.element_moves {
            let ce = self.coarse_of[before as usize];
            let k = key(self.mesh.elements[ce as usize].origin, s);
            let list = self.cell_fine.get_mut(&k)?;
            let at = list.iter().position(|&e| e == before)?;
            list.swap_remove(at);
            touched.insert(k);
            if after == NONE {
                dirty.insert(k);
            } else {
                carried.push((after, ce, k));
            }
        }
        self.coarse_of.resize(fine.elements.len(), NONE);
        for (after, ce, k) in carried {
            self.coarse_of[after as usize] = ce;
            self.cell_fine.entry(k).or_default().push(after);
        }
        for &e in &ch.created_elements {
            let k = key(fine.elements[e as usize].origin, s);
            self.cell_fine.entry(k).or_default().push(e);
            self.coarse_of[e as usize] = NONE;
            touched.insert(k);
            dirty.insert(k);
        }
        for k in touched {
            if let Some(list) = self.cell_fine.get_mut(&k) {
                list.sort_unstable();
                if list.is_empty() {
                    self.cell_fine.remove(&k);
                }
            }
        }
        // P's rows follow the finer unknowns
        let moved_rows: Vec<(u32, Vec<(u32, f64)>)> = ch
            .unknown_moves
            .iter()
            .filter(|m| m.1 != NONE)
            .map(|&(b, a)| (a, std::mem::take(&mut self.rows[b as usize])))
            .collect();
        self.rows.resize(fine.unknowns, Vec::new());
        for (a, r) in moved_rows {
            self.rows[a as usize] = r;
        }
        for &u in &ch.created_unknowns {
            self.rows[u as usize].clear();
        }

        // 2. the coarse lattice points at the changed cells' corners: their slots are merged
        // again; what each slot held is kept, so that a class that is still there keeps its
        // node (and unknown), and the patterns around it their numbers
        let mut points: BTreeSet<[u32; 3]> = BTreeSet::new();
        for &k in &dirty {
            let c = unpack(k);
            for a in 0..8 {
                let b = crate::hex::corner(a);
                points.insert(std::array::from_fn(|d| (c[d] + b[d] as u32) * s));
            }
        }
        let mut old_slot: FxHashMap<(u32, usize), u32> = FxHashMap::default();
        let mut old_nodes: BTreeSet<u32> = BTreeSet::new();
        for &q in &points {
            for (e, a) in self.slots_at(q) {
                let n = self.mesh.elements[e as usize].nodes[a];
                old_slot.insert((e, a), n);
                old_nodes.insert(n);
            }
        }

        // 3. the changed cells' coarse elements: the components of their finer elements, in
        // order of their first; the cell's old numbers reused in order, the rest freed
        let old_elements = self.mesh.elements.len();
        let mut dead_elements: Vec<u32> = Vec::new();
        for &k in &dirty {
            let old = self.cell_coarse.remove(&k).unwrap_or_default();
            let list = self.cell_fine.get(&k).map(Vec::as_slice).unwrap_or(&[]);
            let mut uf = UnionFind::new(list.len());
            let mut first: FxHashMap<u32, usize> = FxHashMap::default();
            for (i, &fe) in list.iter().enumerate() {
                for &n in &fine.elements[fe as usize].nodes {
                    if let Some(&f) = first.get(&n) {
                        uf.union(f, i);
                    } else {
                        first.insert(n, i);
                    }
                }
            }
            let c = unpack(k);
            let mut of_root: FxHashMap<usize, u32> = FxHashMap::default();
            let mut made: Vec<u32> = Vec::new();
            for (i, &fe) in list.iter().enumerate() {
                let r = uf.find(i);
                let ce = *of_root.entry(r).or_insert_with(|| {
                    let el = MeshElement {
                        origin: std::array::from_fn(|d| c[d] * s),
                        size: s,
                        nodes: [NONE; 8],
                    };
                    let id = match old.get(made.len()) {
                        Some(&id) => {
                            self.mesh.elements[id as usize] = el;
                            id
                        }
                        None => {
                            self.mesh.elements.push(el);
                            (self.mesh.elements.len() - 1) as u32
                        }
                    };
                    made.push(id);
                    id
                });
                self.coarse_of[fe as usize] = ce;
            }
            dead_elements.extend(old.iter().skip(made.len()));
            if !made.is_empty() {
                made.sort_unstable();
                self.cell_coarse.insert(k, made);
            }
        }

        // 4. the slots at each such point merged where a finer node on their common boundary
        // belongs to both coarse elements (with a weight at the point): a node a class, the
        // first old node of its slots where one is left
        let mut taken: FxHashSet<u32> = FxHashSet::default();
        let mut point_nodes: Vec<u32> = Vec::new();
        // cells whose coarse elements came, went or changed nodes (the level below's change)
        let mut next_cells: BTreeSet<u64> = dirty.clone();
        for &q in &points {
            let slots = self.slots_at(q);
            let mut uf = UnionFind::new(slots.len());
            let mut first: FxHashMap<u32, usize> = FxHashMap::default();
            for (si, &(ce, a)) in slots.iter().enumerate() {
                let o = self.mesh.elements[ce as usize].origin;
                let b = crate::hex::corner(a);
                for &fe in &self.cell_fine[&key(o, s)] {
                    if self.coarse_of[fe as usize] != ce {
                        continue;
                    }
                    for &n in &fine.elements[fe as usize].nodes {
                        let p = fine.lattice[n as usize];
                        let u: [u32; 3] = std::array::from_fn(|d| p[d] - o[d]);
                        if u.iter().all(|&x| x != 0 && x != s) {
                            continue; // inside: no other coarse element can hold it
                        }
                        if (0..3).any(|d| (u[d] == 0 && b[d] == 1) || (u[d] == s && b[d] == 0)) {
                            continue; // zero weight at q
                        }
                        if let Some(&f) = first.get(&n) {
                            uf.union(f, si);
                        } else {
                            first.insert(n, si);
                        }
                    }
                }
            }
            let mut class: FxHashMap<usize, Vec<usize>> = FxHashMap::default();
            let mut roots: Vec<usize> = Vec::new();
            for si in 0..slots.len() {
                let r = uf.find(si);
                class
                    .entry(r)
                    .or_insert_with(|| {
                        roots.push(r);
                        Vec::new()
                    })
                    .push(si);
            }
            for r in roots {
                let members = &class[&r];
                let reuse = members
                    .iter()
                    .filter_map(|&si| old_slot.get(&slots[si]).copied())
                    .find(|n| !taken.contains(n));
                let node = match reuse {
                    Some(n) => n,
                    None => {
                        self.mesh.lattice.push(q);
                        self.mesh.unknown.push(NONE);
                        (self.mesh.lattice.len() - 1) as u32
                    }
                };
                taken.insert(node);
                point_nodes.push(node);
                for &si in members {
                    let (ce, a) = slots[si];
                    let el = &mut self.mesh.elements[ce as usize];
                    if old_slot.get(&(ce, a)) != Some(&node) {
                        next_cells.insert(key(el.origin, s));
                    }
                    el.nodes[a] = node;
                }
            }
        }
        let dead_nodes: Vec<u32> = old_nodes
            .iter()
            .copied()
            .filter(|n| !taken.contains(n))
            .collect();
        let mut dead_unknowns: Vec<u32> = dead_nodes
            .iter()
            .map(|&n| self.mesh.unknown[n as usize])
            .filter(|&u| u != NONE)
            .collect();

        // 5. the freed coarse elements' numbers taken by the last ones
        let made_elements = self.mesh.elements.len();
        let (order, element_moves) = compaction(made_elements, &dead_elements);
        swap_out(&mut self.mesh.elements, &order);
        let emap: FxHashMap<u32, u32> = element_moves.iter().copied().collect();
        let mut cells: BTreeSet<u64> = BTreeSet::new();
        for &(_, after) in &element_moves {
            if after != NONE {
                cells.insert(key(self.mesh.elements[after as usize].origin, s));
            }
        }
        for k in &cells {
            if let Some(list) = self.cell_coarse.get_mut(k) {
                for e in list.iter_mut() {
                    *e = emap.get(e).copied().unwrap_or(*e);
                }
                list.sort_unstable();
            }
            for &fe in self.cell_fine.get(k).into_iter().flatten() {
                let ce = &mut self.coarse_of[fe as usize];
                *ce = emap.get(ce).copied().unwrap_or(*ce);
            }
        }
        // 6. the dead nodes' numbers the same way (their slots renamed, by point)
        let made_nodes = self.mesh.lattice.len();
        let (order, node_moves) = compaction(made_nodes, &dead_nodes);
        swap_out(&mut self.mesh.lattice, &order);
        swap_out(&mut self.mesh.unknown, &order);
        let nmap: FxHashMap<u32, u32> = node_moves.iter().copied().collect();
        let mut renamed_points: BTreeSet<[u32; 3]> = BTreeSet::new();
        for &(_, after) in &node_moves {
            if after != NONE {
                renamed_points.insert(self.mesh.lattice[after as usize]);
                let u = self.mesh.unknown[after as usize];
                if u != NONE {
                    self.unknown_node[u as usize] = after;
                }
            }
        }
        for &q in &renamed_points {
            for (e, a) in self.slots_at(q) {
                let n = &mut self.mesh.elements[e as usize].nodes[a];
                if let Some(&m) = nmap.get(n) {
                    *n = m;
                }
            }
        }
        for n in &mut point_nodes {
            *n = nmap.get(n).copied().unwrap_or(*n);
        }

        // 7. P's rows in the cells around the merged points, in coarse nodes first
        let mut row_cells: BTreeSet<u64> = BTreeSet::new();
        for &q in &points {
            row_cells.extend(self.around(q).map(|(k, _)| k));
        }
        let mut owner: FxHashMap<u32, u32> = FxHashMap::default();
        let mut order_f: Vec<u32> = Vec::new();
        for k in &row_cells {
            for &fe in self.cell_fine.get(k).into_iter().flatten() {
                for &n in &fine.elements[fe as usize].nodes {
                    if fine.unknown[n as usize] != NONE && !owner.contains_key(&n) {
                        owner.insert(n, self.coarse_of[fe as usize]);
                        order_f.push(n);
                    }
                }
            }
        }
        let mut node_rows: Vec<(u32, Vec<(u32, f64)>)> = Vec::with_capacity(order_f.len());
        let mut referenced: FxHashSet<u32> = FxHashSet::default();
        for &n in &order_f {
            let el = &self.mesh.elements[owner[&n] as usize];
            let p = fine.lattice[n as usize];
            let t: [f64; 3] = std::array::from_fn(|d| (p[d] - el.origin[d]) as f64 / s as f64);
            let mut row: Vec<(u32, f64)> = Vec::new();
            for c in 0..8 {
                let w = crate::hex::shape_value(c, t);
                if w == 0.0 {
                    continue;
                }
                let cn = el.nodes[c];
                referenced.insert(cn);
                match row.iter_mut().find(|(k, _)| *k == cn) {
                    Some(x) => x.1 += w,
                    None => row.push((cn, w)),
                }
            }
            node_rows.push((fine.unknown[n as usize], row));
        }
        // 8. coarse unknowns: a node at the merged points keeps its unknown while a row names
        // it, gets one when it is named first; the dead nodes' go
        let old_unknowns = self.unknown_node.len();
        // the points where a node gained or lost its unknown: the level below's rows there
        let mut status_points: BTreeSet<[u32; 3]> = BTreeSet::new();
        for &n in &point_nodes {
            let u = self.mesh.unknown[n as usize];
            if referenced.contains(&n) {
                if u == NONE {
                    self.mesh.unknown[n as usize] = self.unknown_node.len() as u32;
                    self.unknown_node.push(n);
                    status_points.insert(self.mesh.lattice[n as usize]);
                }
            } else if u != NONE {
                dead_unknowns.push(u);
                self.mesh.unknown[n as usize] = NONE;
                status_points.insert(self.mesh.lattice[n as usize]);
            }
        }
        let made_unknowns = self.unknown_node.len();
        let (order, unknown_moves) = compaction(made_unknowns, &dead_unknowns);
        swap_out(&mut self.unknown_node, &order);
        self.pattern.resize(made_unknowns, Vec::new());
        swap_out(&mut self.pattern, &order);
        let umap: FxHashMap<u32, u32> = unknown_moves.iter().copied().collect();
        let rename = |u: u32| umap.get(&u).copied().unwrap_or(u);
        let mut renamed_unknown_points: BTreeSet<[u32; 3]> = BTreeSet::new();
        for &(_, after) in &unknown_moves {
            if after != NONE {
                let n = self.unknown_node[after as usize];
                self.mesh.unknown[n as usize] = after;
                renamed_unknown_points.insert(self.mesh.lattice[n as usize]);
            }
        }
        self.mesh.unknowns = self.unknown_node.len();
        if self.mesh.unknowns == 0 {
            return None;
        }
        // the rows recomputed, now in unknowns (changed where they differ from the old ones
        // renamed); the others naming a renamed unknown renamed
        let mut seen: FxHashSet<u32> = FxHashSet::default();
        let mut p_rows: Vec<u32> = Vec::new();
        for (f, row) in node_rows {
            let mut r: Vec<(u32, f64)> = row
                .into_iter()
                .map(|(cn, w)| (self.mesh.unknown[cn as usize], w))
                .collect();
            r.sort_unstable_by_key(|x| x.0);
            seen.insert(f);
            let old = &self.rows[f as usize];
            let same = old.len() == r.len()
                && old
                    .iter()
                    .zip(&r)
                    .all(|(o, n)| rename(o.0) == n.0 && o.1.to_bits() == n.1.to_bits());
            if !same {
                self.rows[f as usize] = r;
                p_rows.push(f);
            }
        }
        let mut rename_cells: BTreeSet<u64> = BTreeSet::new();
        for &q in &renamed_unknown_points {
            rename_cells.extend(self.around(q).map(|(k, _)| k));
        }
        for k in &rename_cells {
            for &fe in self.cell_fine.get(k).into_iter().flatten() {
                for &n in &fine.elements[fe as usize].nodes {
                    let f = fine.unknown[n as usize];
                    if f == NONE || !seen.insert(f) {
                        continue; // fixed, or seen already
                    }
                    let r = &mut self.rows[f as usize];
                    if r.iter().any(|x| umap.contains_key(&x.0)) {
                        for x in r.iter_mut() {
                            x.0 = rename(x.0);
                        }
                        r.sort_unstable_by_key(|x| x.0);
                        p_rows.push(f);
                    }
                }
            }
        }
        p_rows.sort_unstable();

        // 9. A_c's rows at the unknowns of the coarse elements around the merged points and
        // the renumbered unknowns (whose neighbours name them); changed where they differ
        let mut pattern_cells: BTreeSet<u64> = row_cells;
        for &q in &renamed_unknown_points {
            pattern_cells.extend(self.around(q).map(|(k, _)| k));
        }
        let mut recompute: BTreeSet<u32> = BTreeSet::new();
        for k in &pattern_cells {
            for &e in self.cell_coarse.get(k).into_iter().flatten() {
                for &n in &self.mesh.elements[e as usize].nodes {
                    let u = self.mesh.unknown[n as usize];
                    if u != NONE {
                        recompute.insert(u);
                    }
                }
            }
        }
        let created_unknowns: Vec<u32> = (old_unknowns as u32..made_unknowns as u32)
            .map(rename)
            .filter(|&u| u != NONE)
            .collect();
        let mut changed: BTreeSet<u32> = created_unknowns.iter().copied().collect();
        changed.extend(unknown_moves.iter().map(|m| m.1).filter(|&u| u != NONE));
        for &u in &recompute {
            let n = self.unknown_node[u as usize];
            let mut row: Vec<u32> = Vec::new();
            for (e, a) in self.slots_at(self.mesh.lattice[n as usize]) {
                let el = &self.mesh.elements[e as usize];
                if el.nodes[a] != n {
                    continue;
                }
                row.extend(
                    el.nodes
                        .iter()
                        .map(|&m| self.mesh.unknown[m as usize])
                        .filter(|&q| q != NONE),
                );
            }
            row.sort_unstable();
            row.dedup();
            let old = &self.pattern[u as usize];
            if old.len() != row.len() || old.iter().zip(&row).any(|(&o, &r)| rename(o) != r) {
                changed.insert(u);
            }
            self.pattern[u as usize] = row;
        }

        // 10. the coarse mesh's change, for the level below
        for &q in renamed_points.iter().chain(&status_points) {
            next_cells.extend(self.around(q).map(|(k, _)| k));
        }
        let created_elements: Vec<u32> = (old_elements as u32..made_elements as u32)
            .map(|e| emap.get(&e).copied().unwrap_or(e))
            .filter(|&e| e != NONE)
            .collect();
        Some(Updated {
            coarse: MeshChange {
                cells: next_cells
                    .into_iter()
                    .map(|k| unpack(k).map(|c| c * s))
                    .collect(),
                element_moves: element_moves
                    .into_iter()
                    .filter(|m| (m.0 as usize) < old_elements)
                    .collect(),
                created_elements,
                unknown_moves: unknown_moves
                    .into_iter()
                    .filter(|m| (m.0 as usize) < old_unknowns)
                    .collect(),
                created_unknowns,
                rows: changed.into_iter().collect(),
                touched: Vec::new(),
            },
            p_rows,
        })
    }
}

/// Elements by the coarse cell (edge `size`) they lie in, ascending.
fn by_cell(elements: &[MeshElement], size: u32) -> FxHashMap<u64, Vec<u32>> {
    let mut out: FxHashMap<u64, Vec<u32>> = FxHashMap::default();
    for (e, el) in elements.iter().enumerate() {
        out.entry(key(el.origin, size)).or_default().push(e as u32);
    }
    out
}

/// The coarse cell (edge `size`) of a lattice point, packed.
fn key(p: [u32; 3], size: u32) -> u64 {
    pack(std::array::from_fn(|d| p[d] / size))
}
