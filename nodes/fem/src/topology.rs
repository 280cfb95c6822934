//! Topology update of the Dynamic Branched Grid after fine voxels are removed (paper §2.1,
//! Fig. 4–5): each touched element is classified as
//! - **cell removal**: its last voxels are gone, the element goes;
//! - **cell split**: its voxels fall into several components, one element per component
//!   (superimposed, re-condensed);
//! - **cell disconnect**: it stays whole but the voxels that joined it to a neighbour are gone, so
//!   the nodes they shared are duplicated;
//! - **no topological change**: K and M lose the removed voxels' contributions (eq. 5).
//!
//! Node sharing is recomputed only at the lattice points around the touched cells: the node at a
//! point P is shared by the elements around P that are joined by face connections through P —
//! the same rule the full build applies, so an update equals a fresh build of the remaining voxels.

use crate::condense;
use crate::grid::{cell_index, BranchedGrid, Element, UnionFind, NONE};
use crate::volume::{face_neighbours, linear};
use rustc_hash::{FxHashMap, FxHashSet};
use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;

/// What a removal did, and how to carry the mechanical state over.
#[derive(Clone, Debug, Default)]
pub struct TopologyUpdate {
    pub removed_voxels: usize,
    /// Elements removed (cell removal).
    pub cells_removed: usize,
    /// Elements split into several (cell split), and the elements that split created.
    pub splits: usize,
    pub new_elements: usize,
    /// Elements that kept their material but lost a node connection (cell disconnect).
    pub disconnects: usize,
    /// Elements updated by eq. 5 only.
    pub unchanged: usize,
    /// Nodes created by duplication.
    pub new_nodes: usize,
    /// The elements after the update that moved or were created: (after, the element before
    /// the update whose state it inherits), ascending. Every other element is its own source
    /// and kept its place (numbering is stable), so the state follows the cut, not the body.
    pub element_inherits: Vec<(u32, u32)>,
    /// The same for nodes: (after, the node before the update whose state it inherits).
    pub node_inherits: Vec<(u32, u32)>,
    /// The elements (numbers after) whose matrices changed: updated by eq. 5, re-condensed
    /// (a split's part), or created — where the lumped mass and the rotation points are
    /// recomputed.
    pub changed_elements: Vec<u32>,
    /// Elements or nodes were created or removed (the sparsity pattern changed).
    pub topology_changed: bool,
    /// Faces severed by this update: those asked (new ones), and those beyond, so that the
    /// surface does not pinch (see [`BranchedGrid::sever_faces`]); what the surface re-extracts.
    pub severed: Vec<u64>,
    /// Coarse cells refined by this update.
    pub cells_refined: usize,
    /// Nodes (new numbering) whose state is interpolated: the old nodes (old numbering) and
    /// their trilinear weights (a refined cell's new nodes, inside the coarse element).
    pub interpolated: Vec<(u32, [u32; 8], [f64; 8])>,
    /// The coarse cells (cell indices, ascending) whose elements came, went or changed nodes:
    /// everything else kept its element and node numbers (numbering is stable: a removed
    /// element or node takes the last one's place), so the surface re-points only the vertices
    /// in these cells ([`crate::surface::Surface::refresh_cells`]).
    pub changed_cells: Vec<usize>,
    /// Elements that existed before whose number changed (before, after; after NONE: removed),
    /// and the numbers of the elements this update created.
    pub element_moves: Vec<(u32, u32)>,
    pub created_elements: Vec<u32>,
    /// The same for nodes.
    pub node_moves: Vec<(u32, u32)>,
    pub created_nodes: Vec<u32>,
}

impl BranchedGrid {
    /// Remove fine voxels (linear indices; empty or out-of-range ones are ignored).
    pub fn remove_voxels(&mut self, voxels: &[u32]) -> TopologyUpdate {
        let nvox = self.voxel_element.len();
        let mut upd = TopologyUpdate::default();
        let mut touched: BTreeSet<u32> = BTreeSet::new();
        for &g in voxels {
            let g = g as usize;
            if g >= nvox || self.voxel_element[g] == NONE {
                continue;
            }
            let e = self.voxel_element[g];
            let el = &self.elements[e as usize];
            let cv = self.cell_voxel(el, g);
            // paper eq. (5): subtract the voxel's contribution
            let level = self.elements[e as usize].level;
            condense::element_without_voxel(
                Arc::make_mut(&mut self.elements[e as usize].matrices),
                cv,
                level,
                &self.fine,
            );
            self.voxel_element[g] = NONE;
            touched.insert(e);
            upd.removed_voxels += 1;
        }
        let mut cells = BTreeSet::new();
        if !self.severed.is_empty() && upd.removed_voxels > 0 {
            // an emptied voxel can leave a severed face pinched: the links around it
            let mut work = Vec::new();
            for &g in voxels {
                if (g as usize) < nvox {
                    self.links_around_voxel(g as usize, &mut work);
                }
            }
            upd.severed = self.resolve_pinches(work, &mut touched, &mut cells);
        }
        self.restructure(touched, cells, upd)
    }

    /// Sever faces between fine voxels (a cut in `separate` mode, after Dick, Georgii and
    /// Westermann 2011): no voxel is lost, so K and M keep every contribution; an element whose
    /// voxels the severed faces split becomes one element per part (cell split, re-condensed
    /// by eq. 2–6), and the nodes two cells shared through the severed faces are duplicated
    /// (cell disconnect). Faces already severed, or with an empty side, are ignored; returns
    /// the update and the faces newly severed.
    pub fn sever_faces(&mut self, faces: &[u64]) -> (TopologyUpdate, usize) {
        let nvox = self.voxel_element.len();
        let mut touched: BTreeSet<u32> = BTreeSet::new();
        let mut cells: BTreeSet<[u32; 3]> = BTreeSet::new();
        let mut severed = Vec::new();
        for &f in faces {
            let (g, d) = ((f / 3) as usize, (f % 3) as usize);
            let step = [1, self.dims[0], self.dims[0] * self.dims[1]][d];
            if g >= nvox || self.voxel_coords(g)[d] + 1 >= self.dims[d] {
                continue;
            }
            let h = g + step;
            let (ea, eb) = (self.voxel_element[g], self.voxel_element[h]);
            if ea == NONE || eb == NONE || !self.severed.insert(f) {
                continue;
            }
            severed.push(f);
            touched.insert(ea);
            touched.insert(eb);
            cells.insert(self.elements[ea as usize].cell);
            cells.insert(self.elements[eb as usize].cell);
        }
        // a face severed alone between intact ones can pinch the surface: widen it
        let mut work = Vec::new();
        for &f in faces {
            if self.severed.contains(&f) {
                work.push(f);
                self.links_around_face(f, &mut work);
            }
        }
        severed.extend(self.resolve_pinches(work, &mut touched, &mut cells));
        let n = severed.len();
        let upd = TopologyUpdate {
            severed,
            ..Default::default()
        };
        let upd = self.restructure(touched, cells, upd);
        (upd, n)
    }

    /// The neighbour of voxel g one step along axis d (s = ±1), if inside the volume.
    fn step_voxel(&self, g: usize, d: usize, s: i32) -> Option<usize> {
        let p = self.voxel_coords(g);
        let stride = [1, self.dims[0], self.dims[0] * self.dims[1]][d];
        match s {
            1 if p[d] + 1 < self.dims[d] => Some(g + stride),
            -1 if p[d] > 0 => Some(g - stride),
            _ => None,
        }
    }

    /// Both voxels present and the face between them not severed.
    fn joined(&self, a: usize, b: usize) -> bool {
        self.voxel_element[a] != NONE && self.voxel_element[b] != NONE && !self.is_severed(a, b)
    }

    /// Is the cube face spanned by the link P–Q (along d) and the direction s·e_u "whole":
    /// its other corners R = P + s·e_u, S = Q + s·e_u present and P–R, R–S, S–Q joined? Then
    /// the surface folds across it where P–Q is severed (a cut's tip).
    fn whole_face(&self, p: usize, q: usize, u: usize, s: i32) -> Option<(usize, usize)> {
        let r = self.step_voxel(p, u, s)?;
        let t = self.step_voxel(q, u, s)?;
        (self.joined(p, r) && self.joined(r, t) && self.joined(q, t)).then_some((r, t))
    }

    /// A severed face whose dual edge folds the surface from two opposite sides (whole cube
    /// faces at ±e_u, and none at ±e_v): four triangles would meet at the fold, the surface
    /// pinched there. The axis u, and the far link of the face at +e_u (or −e_u).
    fn pinch(&self, f: u64) -> Option<(usize, usize)> {
        let (p, d) = ((f / 3) as usize, (f % 3) as usize);
        let q = self.step_voxel(p, d, 1)?;
        if self.voxel_element[p] == NONE
            || self.voxel_element[q] == NONE
            || !self.severed.contains(&f)
        {
            return None;
        }
        let whole = |u: usize| {
            let (a, b) = (self.whole_face(p, q, u, 1), self.whole_face(p, q, u, -1));
            (a.is_some() && b.is_some()).then(|| a.or(b).unwrap())
        };
        let some = |u: usize| {
            self.whole_face(p, q, u, 1).is_some() || self.whole_face(p, q, u, -1).is_some()
        };
        let (u, v) = ((d + 1) % 3, (d + 2) % 3);
        match (whole(u), whole(v)) {
            (Some(rs), None) if !some(v) => Some(rs),
            (None, Some(rs)) if !some(u) => Some(rs),
            _ => None,
        }
    }

    /// Sever the far link of a pinched face's whole side until no face in `work` (and none a
    /// severing touches) is pinched: the cut grows by a face beside a one-face-wide strip, the
    /// surface stays a 2-manifold. Returns the faces severed so.
    fn resolve_pinches(
        &mut self,
        mut work: Vec<u64>,
        touched: &mut BTreeSet<u32>,
        cells: &mut BTreeSet<[u32; 3]>,
    ) -> Vec<u64> {
        let mut extra = Vec::new();
        let cap = 4 * work.len() + 64;
        while let Some(f) = work.pop() {
            let Some((r, t)) = self.pinch(f) else {
                continue;
            };
            if extra.len() >= cap {
                break; // bounded: never reached in the tests; a pinch left is only a fold
            }
            let g = crate::grid::face_between(r, t, self.dims);
            self.severed.insert(g);
            extra.push(g);
            for v in [r, t] {
                let e = self.voxel_element[v];
                touched.insert(e);
                cells.insert(self.elements[e as usize].cell);
            }
            work.push(g);
            self.links_around_face(g, &mut work);
        }
        extra
    }

    /// The severed links on the four cube faces around face f's dual edge.
    fn links_around_face(&self, f: u64, out: &mut Vec<u64>) {
        let (p, d) = ((f / 3) as usize, (f % 3) as usize);
        let Some(q) = self.step_voxel(p, d, 1) else {
            return;
        };
        for u in [(d + 1) % 3, (d + 2) % 3] {
            for s in [1, -1] {
                if let (Some(r), Some(t)) = (self.step_voxel(p, u, s), self.step_voxel(q, u, s)) {
                    for (a, b) in [(p, r), (r, t), (q, t)] {
                        let k = crate::grid::face_between(a, b, self.dims);
                        if self.severed.contains(&k) {
                            out.push(k);
                        }
                    }
                }
            }
        }
    }

    /// The severed links whose cube faces have voxel g as a corner (what emptying g changes).
    fn links_around_voxel(&self, g: usize, out: &mut Vec<u64>) {
        for d in 0..3 {
            for s in [1, -1] {
                if let Some(h) = self.step_voxel(g, d, s) {
                    let k = crate::grid::face_between(g, h, self.dims);
                    out.push(k);
                    self.links_around_face(k, out);
                }
            }
        }
        out.retain(|k| self.severed.contains(k));
    }

    /// The classification of the touched elements (removal, split, disconnect, unchanged) and
    /// the node sharing around them and around `cells` (the cells a severed face borders).
    fn restructure(
        &mut self,
        touched: BTreeSet<u32>,
        cells: BTreeSet<[u32; 3]>,
        mut upd: TopologyUpdate,
    ) -> TopologyUpdate {
        if touched.is_empty() {
            return upd;
        }
        let old_elements = self.elements.len();
        let mut dead: FxHashSet<u32> = FxHashSet::default();
        let mut split_set: FxHashSet<u32> = FxHashSet::default();
        let mut split_source: Vec<u32> = Vec::new();
        let mut affected_cells: BTreeSet<[u32; 3]> = cells;
        for &e in &touched {
            let remaining: Vec<u32> = self.elements[e as usize]
                .voxels
                .iter()
                .copied()
                .filter(|&g| self.voxel_element[g as usize] == e)
                .collect();
            affected_cells.insert(self.elements[e as usize].cell);
            if remaining.is_empty() {
                dead.insert(e);
                self.elements[e as usize].voxels.clear();
                continue;
            }
            let comps = self.parts_of(&remaining);
            if comps.len() == 1 {
                self.elements[e as usize].voxels = remaining;
                continue;
            }
            // cell split: the first component keeps the element, the others become new ones
            split_set.insert(e);
            let first_new = self.elements.len();
            let template = self.elements[e as usize].clone();
            for (i, comp) in comps.into_iter().enumerate() {
                let id = if i == 0 {
                    e
                } else {
                    self.elements.len() as u32
                };
                let mut el = Element {
                    voxels: comp,
                    ..template.clone()
                };
                for &g in &el.voxels {
                    self.voxel_element[g as usize] = id;
                }
                let mut cv: Vec<_> = el
                    .voxels
                    .iter()
                    .map(|&g| self.cell_voxel(&el, g as usize))
                    .collect();
                el.matrices = Arc::new(condense::element(&mut cv, el.level, &self.fine));
                if i == 0 {
                    self.elements[e as usize] = el;
                } else {
                    self.elements.push(el);
                    upd.new_elements += 1;
                }
            }
            // a split part inherits the state of the element it came from (same extent, nodes)
            split_source.extend(std::iter::repeat_n(e, self.elements.len() - first_new));
        }
        let element_source = Sources {
            base: old_elements as u32,
            extra: split_source,
        };
        // cells: refresh the element lists of the affected cells (dead ones leave later)
        // (a cell's elements are the old ones its list held, and the new ones in it: the cut's
        // cells, not a pass over every element for each)
        let mut born: BTreeMap<[u32; 3], Vec<u32>> = BTreeMap::new();
        for e in old_elements..self.elements.len() {
            born.entry(self.elements[e].cell)
                .or_default()
                .push(e as u32);
        }
        for c in &affected_cells {
            let ci = cell_index(
                [c[0] as usize, c[1] as usize, c[2] as usize],
                self.cell_dims,
            );
            let mut list: Vec<u32> = self.cells.get(&ci).cloned().unwrap_or_default();
            list.retain(|e| !dead.contains(e));
            list.extend(born.get(c).into_iter().flatten());
            debug_assert_eq!(
                list,
                (0..self.elements.len() as u32)
                    .filter(|&e| self.elements[e as usize].cell == *c && !dead.contains(&e))
                    .collect::<Vec<_>>(),
                "cell {c:?}'s element list"
            );
            if list.is_empty() {
                self.cells.remove(&ci);
            } else {
                self.cells.insert(ci, list);
            }
        }

        // node sharing at every lattice point around the affected cells
        let old_nodes = self.nodes() as u32;
        let mut node_source = Sources::new(old_nodes);
        let mut points: BTreeSet<[u32; 3]> = BTreeSet::new();
        for c in &affected_cells {
            self.cell_points(*c, &mut points);
        }
        // the nodes that may have lost their last element: the dead elements' and those the
        // resharing replaced
        let mut released: Vec<u32> = dead
            .iter()
            .flat_map(|&e| self.elements[e as usize].nodes)
            .collect();
        let renamed = self.reshare_and_hang(points, &dead, &mut node_source, &mut released);
        upd.new_nodes = node_source.len() - old_nodes as usize;
        let mut changed: BTreeSet<usize> = affected_cells
            .iter()
            .map(|c| {
                cell_index(
                    [c[0] as usize, c[1] as usize, c[2] as usize],
                    self.cell_dims,
                )
            })
            .collect();
        changed.extend(renamed.iter().map(|&e| self.element_cell(e)));

        self.compact_elements(&dead, &element_source, old_elements, &mut upd);
        let (nodes_dropped, _) =
            self.compact_nodes(&node_source, old_nodes, released, &mut changed, &mut upd);
        upd.changed_cells = changed.into_iter().collect();
        // the touched elements' matrices changed (eq. 5 or re-condensed), where they are now
        let now: FxHashMap<u32, u32> = upd.element_moves.iter().copied().collect();
        upd.changed_elements = touched
            .iter()
            .filter(|e| !dead.contains(e))
            .map(|&e| now.get(&e).copied().unwrap_or(e))
            .chain(upd.created_elements.iter().copied())
            .collect();
        upd.changed_elements.sort_unstable();
        upd.changed_elements.dedup();

        upd.cells_removed = dead.len();
        upd.splits = split_set.len();
        // disconnected: pre-existing elements, neither removed nor split, whose nodes changed
        let disconnected = |e: &u32| {
            (*e as usize) < old_elements
                && !dead.contains(e)
                && !split_set.contains(e)
                && renamed.contains(e)
        };
        upd.disconnects = renamed.iter().filter(|e| disconnected(e)).count();
        upd.unchanged = touched
            .iter()
            .filter(|e| !dead.contains(e) && !split_set.contains(e) && !renamed.contains(e))
            .count();
        upd.topology_changed =
            upd.cells_removed > 0 || upd.new_elements > 0 || upd.new_nodes > 0 || nodes_dropped;
        upd
    }

    /// Element e's coarse cell (cell index).
    fn element_cell(&self, e: u32) -> usize {
        let c = self.elements[e as usize].cell;
        cell_index(
            [c[0] as usize, c[1] as usize, c[2] as usize],
            self.cell_dims,
        )
    }

    /// Drop the dead elements, each one's place taken by the last element (so that no other
    /// element is renumbered: the cost is the cut's, not a pass over the body); each kept
    /// element's source (the element whose state it inherits). A moved element's voxels and
    /// its cell's list follow it. The dead are already out of their cells' lists.
    fn compact_elements(
        &mut self,
        dead: &FxHashSet<u32>,
        element_source: &Sources,
        old_elements: usize,
        upd: &mut TopologyUpdate,
    ) {
        let made = self.elements.len() as u32;
        let dead: Vec<u32> = dead.iter().copied().collect();
        let (order, moves) = crate::grid::compaction(self.elements.len(), &dead);
        // descending: every dead element above the current one is gone, so the last is alive
        for d in order {
            let last = (self.elements.len() - 1) as u32;
            self.elements.swap_remove(d as usize);
            if d == last {
                continue;
            }
            for &g in &self.elements[d as usize].voxels {
                self.voxel_element[g as usize] = d;
            }
            let ci = self.element_cell(d);
            let list = self
                .cells
                .get_mut(&ci)
                .expect("a live element is in its cell's list");
            let at = list
                .iter()
                .position(|&e| e == last)
                .expect("a live element is in its cell's list");
            list[at] = d;
            // ascending, as a fresh build lists them
            list.sort_unstable();
        }
        let old = old_elements as u32;
        let now: FxHashMap<u32, u32> = moves.iter().copied().collect();
        upd.created_elements = (old..made)
            .map(|e| now.get(&e).copied().unwrap_or(e))
            .filter(|&e| e != NONE)
            .collect();
        upd.created_elements.sort_unstable();
        upd.element_inherits = inherits(&moves, old..made, |e| element_source.get(e));
        upd.element_moves = moves.into_iter().filter(|m| m.0 < old).collect();
    }

    /// Drop the nodes of `released` (nodes that may have lost their last element) that no
    /// element uses any more, each one's place taken by the last node, so that only the elements
    /// at the moved node's lattice point are renumbered (their cells go to `changed`). Returns
    /// each node's source (a node that existed before the update), whether an old node went, and
    /// the renumbering of a node before → after (None: dropped).
    fn compact_nodes(
        &mut self,
        node_source: &Sources,
        old_nodes: u32,
        mut released: Vec<u32>,
        changed: &mut BTreeSet<usize>,
        upd: &mut TopologyUpdate,
    ) -> (bool, impl Fn(u32) -> Option<u32>) {
        let none = FxHashSet::default();
        let uses = |g: &Self, n: u32| !g.node_members(n).is_empty();
        released.sort_unstable();
        released.dedup();
        let unused: Vec<u32> = released.into_iter().filter(|&n| !uses(self, n)).collect();
        let (order, moves) = crate::grid::compaction(self.node_corner.len(), &unused);
        for h in order {
            // descending: every unused node above h is gone, so the last is used
            let last = (self.node_corner.len() - 1) as u32;
            self.hanging.remove(&h);
            self.node_corner.swap_remove(h as usize);
            if h == last {
                continue;
            }
            for (e, a) in self.members_at(self.node_corner[h as usize], &none) {
                if self.elements[e as usize].nodes[a] == last {
                    self.elements[e as usize].nodes[a] = h;
                    changed.insert(self.element_cell(e));
                }
            }
            if let Some(m) = self.hanging.remove(&last) {
                self.hanging.insert(h, m);
            }
            // a moved node can be a master of hanging nodes (a coarse element's corner)
            for m in self.hanging.values_mut() {
                for (k, _) in m.iter_mut() {
                    if *k == last {
                        *k = h;
                    }
                }
            }
        }
        let old_dropped = moves.iter().any(|&(b, a)| a == NONE && b < old_nodes);
        // where each original node is now
        let now: FxHashMap<u32, u32> = moves.iter().copied().collect();
        // chase duplicates back to a node that existed before the update
        let chase = |n: u32| {
            let mut s = node_source.get(n);
            while s >= old_nodes {
                s = node_source.get(s);
            }
            s
        };
        let made = node_source.len() as u32;
        upd.node_inherits = inherits(&moves, old_nodes..made, chase);
        upd.node_moves = moves.into_iter().filter(|m| m.0 < old_nodes).collect();
        let map = move |n: u32| match now.get(&n) {
            Some(&a) => (a != NONE).then_some(a),
            None => Some(n),
        };
        upd.created_nodes = (old_nodes..made).filter_map(&map).collect();
        upd.created_nodes.sort_unstable();
        (old_dropped, map)
    }

    /// The elements across face (axis d, `side` 0 low / 1 high) of element e that a voxel of e
    /// touches through that face (not severed): e's face neighbours there, of any level.
    fn face_contacts(&self, e: u32, d: usize, side: usize) -> Vec<u32> {
        let el = &self.elements[e as usize];
        let s = 1usize << el.level;
        let o = el.origin.map(|v| v as usize);
        let layer = if side == 1 { o[d] + s - 1 } else { o[d] };
        if (side == 1 && layer + 1 >= self.dims[d]) || (side == 0 && layer == 0) {
            return Vec::new();
        }
        let (u, v) = ((d + 1) % 3, (d + 2) % 3);
        let mut out = Vec::new();
        for iu in o[u]..(o[u] + s).min(self.dims[u]) {
            for iv in o[v]..(o[v] + s).min(self.dims[v]) {
                let mut p = [0usize; 3];
                p[d] = layer;
                p[u] = iu;
                p[v] = iv;
                let g = p[0] + self.dims[0] * (p[1] + self.dims[1] * p[2]);
                if self.voxel_element[g] != e {
                    continue;
                }
                if side == 1 {
                    p[d] += 1;
                } else {
                    p[d] -= 1;
                }
                let h = p[0] + self.dims[0] * (p[1] + self.dims[1] * p[2]);
                let eh = self.voxel_element[h];
                if eh != NONE && eh != e && !out.contains(&eh) && !self.is_severed(g, h) {
                    out.push(eh);
                }
            }
        }
        out
    }

    /// The elements that have node `n`, and at which corner, ascending by element.
    pub(crate) fn node_members(&self, n: u32) -> Vec<(u32, usize)> {
        let mut out = self.members_at(self.node_corner[n as usize], &FxHashSet::default());
        out.retain(|&(e, a)| self.elements[e as usize].nodes[a] == n);
        out.sort_unstable();
        out
    }

    /// The elements with a corner at lattice point `p` (voxels), and which corner: by corner a
    /// of the coarse cells around p (the cell p − bits(a)), each cell's elements in its order.
    pub(crate) fn members_at(&self, p: [u32; 3], dead: &FxHashSet<u32>) -> Vec<(u32, usize)> {
        let big = 1u32 << self.levels;
        let mut out = Vec::new();
        for a in 0..8usize {
            // the coarse cell on the low side of p along each axis where a's bit is set
            let mut c = [0usize; 3];
            let mut ok = true;
            for d in 0..3 {
                let base = p[d] / big;
                let v = if (a >> d) & 1 == 1 {
                    if !p[d].is_multiple_of(big) || base == 0 {
                        ok = false;
                        break;
                    }
                    base - 1
                } else {
                    base
                };
                if v as usize >= self.cell_dims[d] {
                    ok = false;
                    break;
                }
                c[d] = v as usize;
            }
            if !ok {
                continue;
            }
            let Some(list) = self.cells.get(&cell_index(c, self.cell_dims)) else {
                continue;
            };
            for &e in list {
                if dead.contains(&e) {
                    continue;
                }
                let el = &self.elements[e as usize];
                let s = 1u32 << el.level;
                let rel: [i64; 3] = std::array::from_fn(|d| p[d] as i64 - el.origin[d] as i64);
                if rel.iter().all(|&r| r == 0 || r == s as i64) {
                    let corner = (0..3).fold(0, |k, d| k | (((rel[d] != 0) as usize) << d));
                    out.push((e, corner));
                }
            }
        }
        out
    }

    /// Recompute which elements share the node at lattice point `p` (voxels): elements with a
    /// corner at p are one node where they are joined by a face contact through p — the rule of
    /// the full build. Duplicates nodes where a group split; elements whose node changed go to
    /// `renamed`. A node of a refined element that lies on the face of a coarser neighbour it
    /// touches, not at that neighbour's corner, *hangs*: it is constrained to that face
    /// (bilinear in its four corners), so the refined and the coarse elements stay conforming.
    fn reshare_point(
        &mut self,
        p: [u32; 3],
        dead: &FxHashSet<u32>,
        node_source: &mut Sources,
        renamed: &mut FxHashSet<u32>,
        pending: &mut Vec<([u32; 3], u32, u32, usize, usize)>,
        released: &mut Vec<u32>,
    ) {
        let members = self.members_at(p, dead);
        if members.is_empty() {
            return;
        }
        for &(e, a) in &members {
            let n = self.elements[e as usize].nodes[a];
            self.hanging.remove(&n);
        }
        let mut uf = UnionFind::new(members.len());
        let mut hangs_on: Vec<Option<(u32, usize, usize)>> = vec![None; members.len()];
        for i in 0..members.len() {
            let (e, a) = members[i];
            for d in 0..3 {
                let side = (a >> d) & 1;
                for e2 in self.face_contacts(e, d, side) {
                    if let Some(j) = members.iter().position(|&(m, _)| m == e2) {
                        uf.union(i, j);
                    } else if self.elements[e2 as usize].level > self.elements[e as usize].level {
                        // p is on e2's face (its side 1 − side along d), not at its corner; of
                        // several such faces the first by (axis, side, first voxel): an order
                        // that does not depend on element numbers
                        let key = |c: &(u32, usize, usize)| {
                            (c.1, c.2, self.elements[c.0 as usize].voxels[0])
                        };
                        let cand = (e2, d, 1 - side);
                        if hangs_on[i].as_ref().is_none_or(|h| key(&cand) < key(h)) {
                            hangs_on[i] = Some(cand);
                        }
                    }
                }
            }
        }
        let mut claimed: FxHashMap<u32, usize> = FxHashMap::default(); // node id → group root
        let mut group_node: FxHashMap<usize, u32> = FxHashMap::default();
        for i in 0..members.len() {
            let root = uf.find(i);
            if group_node.contains_key(&root) {
                continue;
            }
            let (e, a) = members[i];
            let candidate = self.elements[e as usize].nodes[a];
            let id = match claimed.get(&candidate) {
                None => candidate,
                Some(_) => {
                    node_source.push(candidate);
                    self.node_corner.push(p);
                    (self.node_corner.len() - 1) as u32
                }
            };
            claimed.insert(id, root);
            group_node.insert(root, id);
        }
        for (i, &(e, a)) in members.iter().enumerate() {
            let id = group_node[&uf.find(i)];
            let was = self.elements[e as usize].nodes[a];
            if was != id {
                self.elements[e as usize].nodes[a] = id;
                renamed.insert(e);
                released.push(was);
            }
        }
        // hanging groups at p: their constraints are set once every point is shared
        // ([`Self::set_hanging`]), when the masters' node numbers are final
        for (&root, &id) in &group_node {
            let key = |c: &(u32, usize, usize)| (c.1, c.2, self.elements[c.0 as usize].voxels[0]);
            if let Some(&(e2, d, side)) = (0..members.len())
                .filter(|&i| uf.find(i) == root)
                .filter_map(|i| hangs_on[i].as_ref())
                .min_by_key(|c| key(c))
            {
                pending.push((p, id, e2, d, side));
            }
        }
    }

    /// [`Self::reshare_point`] at each of `points`, then again at the hanging nodes elsewhere
    /// whose masters lie at one of them (a master renumbered there must be found again), then
    /// the hanging nodes it found constrained ([`Self::set_hanging`]); the elements whose nodes
    /// changed.
    fn reshare_and_hang(
        &mut self,
        points: BTreeSet<[u32; 3]>,
        dead: &FxHashSet<u32>,
        node_source: &mut Sources,
        released: &mut Vec<u32>,
    ) -> FxHashSet<u32> {
        let mut renamed = FxHashSet::default();
        let mut pending = Vec::new();
        for &p in &points {
            self.reshare_point(p, dead, node_source, &mut renamed, &mut pending, released);
        }
        let again: BTreeSet<[u32; 3]> = self
            .hanging
            .iter()
            .filter(|(h, m)| {
                !points.contains(&self.node_corner[**h as usize])
                    && m.iter()
                        .any(|(k, _)| points.contains(&self.node_corner[*k as usize]))
            })
            .map(|(h, _)| self.node_corner[*h as usize])
            .collect();
        for p in again {
            self.reshare_point(p, dead, node_source, &mut renamed, &mut pending, released);
        }
        self.set_hanging(pending);
        renamed
    }

    /// Constrain the hanging nodes found by [`Self::reshare_point`] to their coarse faces:
    /// bilinear weights of the point in the face's four corners.
    fn set_hanging(&mut self, pending: Vec<([u32; 3], u32, u32, usize, usize)>) {
        for (p, id, e2, d, side) in pending {
            let el = &self.elements[e2 as usize];
            let s = (1u32 << el.level) as f64;
            let (u, v) = ((d + 1) % 3, (d + 2) % 3);
            let tu = (p[u] as f64 - el.origin[u] as f64) / s;
            let tv = (p[v] as f64 - el.origin[v] as f64) / s;
            let mut masters = [(NONE, 0.0); 4];
            for (k, (bu, bv)) in [(0, 0), (1, 0), (0, 1), (1, 1)].into_iter().enumerate() {
                let a = (side << d) | (bu << u) | (bv << v);
                let w = if bu == 1 { tu } else { 1.0 - tu } * if bv == 1 { tv } else { 1.0 - tv };
                masters[k] = (el.nodes[a], w);
            }
            self.hanging.insert(id, masters);
        }
    }

    /// Refine coarse cells (cell indices) to level `refine_to` where a cut is about to pass: each
    /// element of the cell is replaced by one element per part of its voxels in each sub-cell of
    /// 2^refine_to voxels (condensed by eq. 2–6 at that level), and node sharing is recomputed
    /// over the cells' lattice points, with hanging nodes where a refined element meets a coarse
    /// one. Refinement is permanent. New nodes take the state of the coarse element they lie in
    /// (trilinear), recorded in the update's `interpolated`.
    pub fn refine_cells(&mut self, cells: &BTreeSet<usize>, refine_to: u32) -> TopologyUpdate {
        let mut upd = TopologyUpdate::default();
        let r = refine_to.min(self.levels);
        self.refine_to = r;
        let todo: Vec<usize> = cells
            .iter()
            .copied()
            .filter(|c| r < self.levels && !self.refined.contains(c) && self.cells.contains_key(c))
            .collect();
        if todo.is_empty() {
            return upd;
        }
        let old_elements = self.elements.len();
        let old_nodes = self.nodes() as u32;
        let mut node_source = Sources::new(old_nodes);
        let mut element_source = Sources::new(old_elements as u32);
        let mut dead: FxHashSet<u32> = FxHashSet::default();
        // placeholder node → (the old element's nodes, its weights there)
        let mut interp: FxHashMap<u32, ([u32; 8], [f64; 8])> = FxHashMap::default();
        let sub = 1u32 << r;
        for &ci in &todo {
            self.refined.insert(ci);
            let list = self.cells[&ci].clone();
            let mut new_list = Vec::new();
            for e in list {
                dead.insert(e);
                let old = self.elements[e as usize].clone();
                // its voxels by sub-cell
                let mut by_sub: BTreeMap<[u32; 3], Vec<u32>> = BTreeMap::new();
                for &g in &old.voxels {
                    let q = self.voxel_coords(g as usize);
                    let o: [u32; 3] = std::array::from_fn(|d| (q[d] as u32 / sub) * sub);
                    by_sub.entry(o).or_default().push(g);
                }
                for (origin, vox) in by_sub {
                    for comp in self.parts_of(&vox) {
                        let id = self.elements.len() as u32;
                        let mut el = Element {
                            cell: old.cell,
                            level: r,
                            origin,
                            nodes: [NONE; 8],
                            voxels: comp,
                            matrices: old.matrices.clone(),
                        };
                        for a in 0..8 {
                            let pt = el.corner(a);
                            let w = old_weights(&old, pt);
                            // the old corner nearest the point: a source for bookkeeping
                            let near = (0..8).max_by(|&i, &j| w[i].total_cmp(&w[j])).unwrap();
                            node_source.push(old.nodes[near]);
                            self.node_corner.push(pt);
                            let n = (self.node_corner.len() - 1) as u32;
                            interp.insert(n, (old.nodes, w));
                            el.nodes[a] = n;
                        }
                        for &g in &el.voxels {
                            self.voxel_element[g as usize] = id;
                        }
                        let mut cv: Vec<_> = el
                            .voxels
                            .iter()
                            .map(|&g| self.cell_voxel(&el, g as usize))
                            .collect();
                        el.matrices = Arc::new(condense::element(&mut cv, r, &self.fine));
                        self.elements.push(el);
                        element_source.push(e);
                        new_list.push(id);
                    }
                }
            }
            self.cells.insert(ci, new_list);
        }
        upd.new_elements = self.elements.len() - old_elements;
        // node sharing at every lattice point of the refined cells (faces included)
        let mut points: BTreeSet<[u32; 3]> = BTreeSet::new();
        let big = 1u32 << self.levels;
        for &ci in &todo {
            let c = [
                (ci % self.cell_dims[0]) as u32,
                ((ci / self.cell_dims[0]) % self.cell_dims[1]) as u32,
                (ci / (self.cell_dims[0] * self.cell_dims[1])) as u32,
            ];
            let n = big / sub;
            for k in 0..=n {
                for j in 0..=n {
                    for i in 0..=n {
                        points.insert([
                            c[0] * big + i * sub,
                            c[1] * big + j * sub,
                            c[2] * big + k * sub,
                        ]);
                    }
                }
            }
        }
        // the placeholders, and the nodes of the elements refined away, may be left unused
        let mut released: Vec<u32> = (old_nodes..node_source.len() as u32).collect();
        released.extend(dead.iter().flat_map(|&e| self.elements[e as usize].nodes));
        let renamed = self.reshare_and_hang(points, &dead, &mut node_source, &mut released);
        let mut changed: BTreeSet<usize> = todo.iter().copied().collect();
        changed.extend(renamed.iter().map(|&e| self.element_cell(e)));
        self.compact_elements(&dead, &element_source, old_elements, &mut upd);
        let (_, nmap) =
            self.compact_nodes(&node_source, old_nodes, released, &mut changed, &mut upd);
        upd.changed_cells = changed.into_iter().collect();
        upd.interpolated = interp
            .into_iter()
            .filter_map(|(n, (old, w))| nmap(n).map(|m| (m, old, w)))
            .collect();
        upd.interpolated.sort_by_key(|t| t.0);
        upd.new_nodes = self.nodes().saturating_sub(old_nodes as usize);
        upd.cells_refined = todo.len();
        upd.topology_changed = true;
        // the refined cells' elements are all new
        upd.changed_elements = upd.created_elements.clone();
        upd
    }

    /// [`Self::cell_points`] of each of `cells` (cell indices).
    pub(crate) fn points_of_cells(&self, cells: &[usize]) -> BTreeSet<[u32; 3]> {
        let cd = self.cell_dims;
        let mut points = BTreeSet::new();
        for &c in cells {
            let cc = [c % cd[0], (c / cd[0]) % cd[1], c / (cd[0] * cd[1])];
            self.cell_points(cc.map(|x| x as u32), &mut points);
        }
        points
    }

    /// The lattice points (voxels) whose sharing a change in cell c can alter: its corners, every
    /// point of its sub-cells if refined, and the points of refined neighbours on its faces
    /// (their hanging nodes hang on it).
    fn cell_points(&self, c: [u32; 3], out: &mut BTreeSet<[u32; 3]>) {
        let big = 1u32 << self.levels;
        let sub = 1u32 << self.refine_to.min(self.levels);
        let refined = |c: [i64; 3]| {
            (0..3).all(|d| c[d] >= 0 && c[d] < self.cell_dims[d] as i64)
                && self.refined.contains(&cell_index(
                    [c[0] as usize, c[1] as usize, c[2] as usize],
                    self.cell_dims,
                ))
        };
        let ci = [c[0] as i64, c[1] as i64, c[2] as i64];
        let n = big / sub;
        let own = refined(ci);
        for k in 0..=n {
            for j in 0..=n {
                for i in 0..=n {
                    let q = [i, j, k];
                    let corner = q.iter().all(|&x| x == 0 || x == n);
                    // on a face (d, side) whose neighbour across is refined
                    let on_refined_face = (0..3).any(|d| {
                        (q[d] == 0 || q[d] == n) && {
                            let mut nb = ci;
                            nb[d] += if q[d] == 0 { -1 } else { 1 };
                            refined(nb)
                        }
                    });
                    if own || corner || on_refined_face {
                        out.insert([
                            c[0] * big + i * sub,
                            c[1] * big + j * sub,
                            c[2] * big + k * sub,
                        ]);
                    }
                }
            }
        }
    }

    /// Parts (6-connected over faces not severed) of a set of voxels.
    fn parts_of(&self, voxels: &[u32]) -> Vec<Vec<u32>> {
        let set: FxHashSet<u32> = voxels.iter().copied().collect();
        let mut seen: FxHashSet<u32> = FxHashSet::default();
        let mut out = Vec::new();
        for &start in voxels {
            if !seen.insert(start) {
                continue;
            }
            let mut part = vec![start];
            let mut stack = vec![start];
            while let Some(g) = stack.pop() {
                for n in face_neighbours(self.voxel_coords(g as usize), self.dims) {
                    let h = linear(n, self.dims) as u32;
                    if set.contains(&h)
                        && !self.is_severed(g as usize, h as usize)
                        && seen.insert(h)
                    {
                        part.push(h);
                        stack.push(h);
                    }
                }
            }
            part.sort_unstable();
            out.push(part);
        }
        out
    }
}

/// Trilinear weights in element `old` (its corners) of lattice point `p` (voxels).
fn old_weights(old: &Element, p: [u32; 3]) -> [f64; 8] {
    let s = (1u32 << old.level) as f64;
    let u: [f64; 3] = std::array::from_fn(|d| (p[d] as f64 - old.origin[d] as f64) / s);
    crate::hex::shape_values(u)
}

/// Sources during an update: item i < `base` (one that existed before) is its own, created
/// item `base` + k's is `extra[k]` — no list over the whole body.
struct Sources {
    base: u32,
    extra: Vec<u32>,
}

impl Sources {
    fn new(base: u32) -> Self {
        Self {
            base,
            extra: Vec::new(),
        }
    }
    fn len(&self) -> usize {
        self.base as usize + self.extra.len()
    }
    fn push(&mut self, source: u32) {
        self.extra.push(source);
    }
    fn get(&self, i: u32) -> u32 {
        match i.checked_sub(self.base) {
            Some(k) => self.extra[k as usize],
            None => i,
        }
    }
}

/// After a compaction (`moves`, [`crate::grid::compaction`]'s) of a numbering that `created`
/// extended: (after, source) ascending of each moved item and each created one that stayed
/// (a created item can have its source's number: it is listed, its place is new).
fn inherits(
    moves: &[(u32, u32)],
    created: std::ops::Range<u32>,
    source: impl Fn(u32) -> u32,
) -> Vec<(u32, u32)> {
    let moved: FxHashSet<u32> = moves.iter().map(|m| m.0).collect();
    let mut out: Vec<(u32, u32)> = moves
        .iter()
        .filter(|m| m.1 != NONE)
        .map(|&(b, a)| (a, source(b)))
        .chain(
            created
                .filter(|c| !moved.contains(c))
                .map(|c| (c, source(c))),
        )
        .collect();
    out.sort_unstable();
    out
}
