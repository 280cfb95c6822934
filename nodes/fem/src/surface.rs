//! The embedded surface (paper §3, Fig. 8–9): marching cubes on the fine voxel grid whose cube
//! corners are the voxel centres, so that a voxel index addresses its eight cubes directly and a
//! removed voxel names the cubes to re-extract.
//!
//! Triangulation: each cube face decides its own segments from its four corners — diagonal inside
//! corners are kept apart (inside is 6-connected, as the branched grid's components are) — and the
//! segments chain into loops that are fanned into triangles. Neighbouring cubes see the same face
//! and so the same segments, traversed in opposite directions: the surface is closed, every edge
//! is in exactly two triangles, and it never bridges two material components.
//!
//! Every vertex sits on a cube edge between an inside and an outside voxel centre; it is embedded
//! (trilinear weights) in the element of the inside voxel. Taubin λ|μ smoothing (no shrinkage) is
//! applied in the rest state, locally after a cut.

use crate::grid::{BranchedGrid, NONE};
use crate::hex::{self, shape_values};
use crate::volume::Frame;
use nalgebra::Vector3;
use rustc_hash::FxHashMap;
use std::collections::{BTreeMap, BTreeSet};

/// Surface vertex.
#[derive(Clone, Debug)]
pub struct Vertex {
    /// The inside fine voxel this vertex belongs to (its element embeds it).
    pub voxel: u32,
    /// Rest position on the voxel face, before smoothing (grid frame).
    pub raw: Vector3<f64>,
    /// Smoothed rest position (grid frame).
    pub rest: Vector3<f64>,
    /// Trilinear weights of `rest` in the inside voxel's cell: the shape functions at `local`.
    pub weights: [f64; 8],
    /// `rest` in the unit cube of its element.
    local: [f64; 3],
    /// Triangles using this vertex (0 = free slot).
    refs: u32,
    /// Key of the cube edge it lies on.
    key: u64,
    /// A third of the (raw, rest) area of its triangles, m²: its share of the surface.
    pub area: f64,
    /// The embedding element's nodes (refreshed after topology changes).
    pub nodes: [u32; 8],
    /// 0: not yet classified, 1: static (every weighted node is fixed; position stored),
    /// 2: moving. Reset when the vertex or its nodes change.
    motion: u8,
    /// On a severed face: the face's axis (smoothing keeps the vertex on the face's plane, so
    /// that the two sheets of a closed cut touch); [`NO_AXIS`] otherwise.
    severed_axis: u8,
}

const NO_AXIS: u8 = u8::MAX;

/// Marching-cubes surface embedded in a branched grid.
#[derive(Clone, Debug)]
pub struct Surface {
    dims: [usize; 3],
    spacing: [f64; 3],
    levels: u32,
    pub vertices: Vec<Vertex>,
    free: Vec<u32>,
    edge_vertex: FxHashMap<u64, u32>,
    /// Triangles of each non-empty cube (cube id over the padded lattice).
    pub cubes: BTreeMap<u32, Vec<[u32; 3]>>,
    /// Deformed vertex positions (world frame), updated by [`Surface::deform`].
    pub positions: Vec<Vector3<f64>>,
    /// Taubin iterations (λ = 0.5, μ = −0.53).
    pub smoothing_iterations: usize,
    /// Live vertices of each coarse cell (by the cell of their voxel): the broad phase of contact.
    pub cell_vertices: FxHashMap<u32, Vec<u32>>,
    /// Bumped whenever the triangles change (a cut): what caches of them compare.
    pub generation: u64,
    /// The moving vertices' embeddings, packed ([`Surface::deform`] streams these, not the
    /// whole vertices: a third of the bytes at 1 mm); the vertices a cut changed are listed
    /// again ([`Surface::deform`]), all of them after the nodes were renumbered.
    moving: Vec<Moving>,
    moving_stale: bool,
    /// Each vertex's index in `moving` (or [`NONE`]).
    slot: Vec<u32>,
    /// Vertices whose embedding or life changed since the last deform: a cut's own vertices,
    /// listed again there, so that a cut's embedding costs what it touched.
    dirty: Vec<u32>,
    /// One bit a vertex, set while it is live (some triangle uses it): what the broad phase
    /// asks of tens of thousands of vertices a step, in 8 bytes per 64 instead of a 200-byte
    /// vertex each (a cache miss).
    live: Vec<u64>,
}

/// A moving vertex's embedding, as [`Surface::deform`] reads it: its place in the element,
/// whose shape functions are its weights (recomputed: 64 bytes a vertex streamed, not 104).
#[derive(Clone, Debug)]
struct Moving {
    vertex: u32,
    nodes: [u32; 8],
    local: [f64; 3],
}

const LAMBDA: f64 = 0.5;
const MU: f64 = -0.53;

impl Surface {
    /// Extract the whole surface of the grid's current voxels.
    pub fn extract(grid: &BranchedGrid) -> Self {
        let mut s = Surface {
            dims: grid.dims,
            spacing: grid.voxel,
            levels: grid.levels,
            vertices: Vec::new(),
            free: Vec::new(),
            edge_vertex: FxHashMap::default(),
            cubes: BTreeMap::new(),
            positions: Vec::new(),
            smoothing_iterations: 6,
            cell_vertices: FxHashMap::default(),
            generation: 0,
            moving: Vec::new(),
            moving_stale: true,
            slot: Vec::new(),
            live: Vec::new(),
            dirty: Vec::new(),
        };
        let [cx, cy, cz] = s.cube_dims();
        for k in 0..cz {
            for j in 0..cy {
                for i in 0..cx {
                    s.extract_cube(grid, [i, j, k]);
                }
            }
        }
        let all: Vec<u32> = (0..s.vertices.len() as u32).collect();
        s.smooth(grid, &all, None);
        s
    }

    fn cube_dims(&self) -> [usize; 3] {
        [self.dims[0] + 1, self.dims[1] + 1, self.dims[2] + 1]
    }

    fn cube_id(&self, c: [usize; 3]) -> u32 {
        let d = self.cube_dims();
        (c[0] + d[0] * (c[1] + d[1] * c[2])) as u32
    }

    /// Voxel at padded lattice point q (voxel = q − 1), if inside the volume.
    fn voxel_at(&self, q: [usize; 3]) -> Option<usize> {
        if (0..3).any(|d| q[d] == 0 || q[d] > self.dims[d]) {
            return None;
        }
        Some((q[0] - 1) + self.dims[0] * ((q[1] - 1) + self.dims[1] * (q[2] - 1)))
    }

    fn lattice_id(&self, q: [usize; 3]) -> u64 {
        let d = [self.dims[0] + 2, self.dims[1] + 2];
        (q[0] + d[0] * (q[1] + d[1] * q[2])) as u64
    }

    /// The cubes (padded cube coordinates) that have voxel `g` as a corner.
    pub fn cubes_of_voxel(&self, g: usize) -> impl Iterator<Item = [usize; 3]> {
        let p = [
            g % self.dims[0],
            (g / self.dims[0]) % self.dims[1],
            g / (self.dims[0] * self.dims[1]),
        ];
        // voxel p is padded lattice point p + 1, the corner `a` of cube p + 1 − bits(a)
        (0..8).map(move |a| {
            let b = hex::corner(a);
            [p[0] + 1 - b[0], p[1] + 1 - b[1], p[2] + 1 - b[2]]
        })
    }

    /// Triangulate one cube (replacing what it had).
    fn extract_cube(&mut self, grid: &BranchedGrid, c: [usize; 3]) {
        let id = self.cube_id(c);
        if let Some(old) = self.cubes.remove(&id) {
            for t in old {
                let third = self.raw_area(&t) / 3.0;
                for v in t {
                    self.vertices[v as usize].area -= third;
                    self.release(v);
                }
            }
        }
        // corner a at padded lattice point c + bits(a), its voxel if inside
        let mut inside = [false; 8];
        let mut voxel = [usize::MAX; 8];
        let mut any = false;
        for a in 0..8 {
            let b = hex::corner(a);
            let q = [c[0] + b[0], c[1] + b[1], c[2] + b[2]];
            if let Some(g) = self.voxel_at(q).filter(|&g| grid.voxel_element[g] != NONE) {
                inside[a] = true;
                voxel[a] = g;
                any = true;
            }
        }
        // a cube edge joins its two corners when both are inside and the face between their
        // voxels is not severed; a severed edge is a boundary for each side (two sheets)
        let mut joined = [[false; 8]; 8];
        let mut severed_any = false;
        for a in 0..8 {
            for d in 0..3 {
                let b = a | (1 << d);
                if b == a || !inside[a] || !inside[b] {
                    continue;
                }
                let j = !grid.is_severed(voxel[a], voxel[b]);
                severed_any |= !j;
                joined[a][b] = j;
                joined[b][a] = j;
            }
        }
        if !any || (inside.iter().all(|&x| x) && !severed_any) {
            return;
        }
        // segments per face: next[end] = end, an end being a (cube edge, inside corner) pair
        let mut next: [u8; 128] = [u8::MAX; 128];
        for d in 0..3 {
            for side in 0..2 {
                let order = face_corners(d, side);
                let link: [bool; 4] = std::array::from_fn(|i| joined[order[i]][order[(i + 1) % 4]]);
                // runs of inside corners chained by joined links (cyclic); diagonal inside
                // corners are never joined, so each is a run of its own
                for f in 0..4 {
                    if !inside[order[f]] || link[(f + 3) % 4] {
                        continue;
                    }
                    let mut l = f;
                    while link[l] {
                        l = (l + 1) % 4;
                    }
                    let before = end_key(order[f], order[(f + 3) % 4]);
                    let after = end_key(order[l], order[(l + 1) % 4]);
                    next[after as usize] = before;
                }
            }
        }
        let mut tris = Vec::new();
        let mut done = [false; 128];
        let mut ends = Vec::with_capacity(12);
        for start in 0..128u8 {
            if next[start as usize] == u8::MAX || done[start as usize] {
                continue;
            }
            ends.clear();
            let mut e = start;
            while !done[e as usize] {
                done[e as usize] = true;
                ends.push(e);
                e = next[e as usize];
            }
            // two ends on one severed edge: the fold at a cut's tip, whose edge the
            // neighbouring cubes' triangles carry; nothing to fill here
            if ends.len() < 3 {
                continue;
            }
            let lp: Vec<u32> = ends
                .iter()
                .map(|&e| self.edge_vertex(grid, c, e, &inside))
                .collect();
            // triangulate without a diagonal on a cube face: a loop that crosses one face twice
            // (diagonal corners, a cut) would otherwise put a diagonal there that the
            // neighbouring cube puts there too, or on a cut's fold
            if !triangulate(&ends, &lp, &mut tris) {
                // no such triangulation (a loop at a cut's edge that runs from one sheet to the
                // other and back over the same faces): a fan around a vertex of its own at the
                // loop's centre, which no other cube shares, puts no diagonal on any face
                let centre = self.loop_centre(grid, id, start, &lp);
                for i in 0..lp.len() {
                    tris.push([centre, lp[(i + 1) % lp.len()], lp[i]]);
                }
            }
        }
        for t in &tris {
            let third = self.raw_area(t) / 3.0;
            for &v in t {
                if self.vertices[v as usize].refs == 0 {
                    self.live[v as usize / 64] |= 1 << (v % 64);
                }
                self.vertices[v as usize].refs += 1;
                self.vertices[v as usize].area += third;
            }
        }
        if !tris.is_empty() {
            self.cubes.insert(id, tris);
        }
    }

    /// Vertex at end `e` (a cube edge and its inside corner, [`end_key`]), created on first use.
    /// An edge whose other corner is inside too is severed: its vertex belongs to this side.
    fn edge_vertex(
        &mut self,
        grid: &BranchedGrid,
        c: [usize; 3],
        e: u8,
        inside: &[bool; 8],
    ) -> u32 {
        let (lo_c, hi_c) = (((e >> 1) >> 3) as usize, ((e >> 1) & 7) as usize);
        let (ia, ib) = if e & 1 == 1 {
            (hi_c, lo_c)
        } else {
            (lo_c, hi_c)
        };
        let severed = inside[ib];
        let ca = hex::corner(ia);
        let cb = hex::corner(ib);
        let qa = [c[0] + ca[0], c[1] + ca[1], c[2] + ca[2]];
        let qb = [c[0] + cb[0], c[1] + cb[1], c[2] + cb[2]];
        let d = (0..3).find(|&d| qa[d] != qb[d]).unwrap();
        let lo = if qa[d] < qb[d] { qa } else { qb };
        // the edge, and which of its ends is inside (both sides of a severed edge have one)
        let key = (self.lattice_id(lo) * 3 + d as u64) * 2 + (qa[d] > qb[d]) as u64;
        if let Some(&v) = self.edge_vertex.get(&key) {
            return v;
        }
        let g = self.voxel_at(qa).unwrap();
        // midpoint of the two voxel centres: the inside voxel's face (grid frame)
        let mut raw = Vector3::zeros();
        for k in 0..3 {
            raw[k] = ((qa[k] + qb[k]) as f64 * 0.5 - 0.5) * self.spacing[k];
        }
        let axis = if severed { d as u8 } else { NO_AXIS };
        self.add_vertex(grid, g, raw, key, axis)
    }

    /// The vertex at the centre of a cube's loop (the loop from end `start` of cube `cube`),
    /// created on first use: in the voxel of the loop's first vertex, at the mean of the loop's
    /// vertices.
    fn loop_centre(&mut self, grid: &BranchedGrid, cube: u32, start: u8, lp: &[u32]) -> u32 {
        // a key no cube edge has (theirs are below 2⁶³): one per cube and loop
        let key = (1u64 << 63) | ((cube as u64) << 8) | start as u64;
        if let Some(&v) = self.edge_vertex.get(&key) {
            return v;
        }
        let g = self.vertices[lp[0] as usize].voxel as usize;
        let raw = lp
            .iter()
            .map(|&v| self.vertices[v as usize].raw)
            .sum::<Vector3<f64>>()
            / lp.len() as f64;
        self.add_vertex(grid, g, raw, key, NO_AXIS)
    }

    /// A new vertex of inside voxel `g` at `raw` (grid frame), under `key`.
    fn add_vertex(
        &mut self,
        grid: &BranchedGrid,
        g: usize,
        raw: Vector3<f64>,
        key: u64,
        severed_axis: u8,
    ) -> u32 {
        let local = Self::local(grid, g, &raw);
        let vert = Vertex {
            voxel: g as u32,
            raw,
            rest: raw,
            weights: shape_values(local),
            local,
            refs: 0,
            key,
            area: 0.0,
            nodes: grid.elements[grid.voxel_element[g] as usize].nodes,
            motion: 0,
            severed_axis,
        };
        let id = match self.free.pop() {
            Some(slot) => {
                self.vertices[slot as usize] = vert;
                slot
            }
            None => {
                self.vertices.push(vert);
                self.live.resize(self.vertices.len().div_ceil(64), 0);
                (self.vertices.len() - 1) as u32
            }
        };
        // not live until a triangle uses it (a free slot's bit was cleared when it died)
        debug_assert!(self.live[id as usize / 64] & (1 << (id % 64)) == 0);
        self.dirty.push(id);
        self.edge_vertex.insert(key, id);
        let cell = self.cell_of(g);
        self.cell_vertices.entry(cell).or_default().push(id);
        id
    }

    /// Coarse cell (linear index over the cell grid) of voxel g.
    pub fn cell_of(&self, g: usize) -> u32 {
        let s = 1usize << self.levels;
        let p = [
            g % self.dims[0],
            (g / self.dims[0]) % self.dims[1],
            g / (self.dims[0] * self.dims[1]),
        ];
        let cd = [self.dims[0].div_ceil(s), self.dims[1].div_ceil(s)];
        ((p[0] / s) + cd[0] * ((p[1] / s) + cd[1] * (p[2] / s))) as u32
    }

    /// Embed every vertex again, weights and nodes (after cells were refined: the elements
    /// its voxel lies in are smaller now).
    pub fn reembed(&mut self, grid: &BranchedGrid) {
        self.moving_stale = true;
        for v in self.vertices.iter_mut() {
            let e = grid.voxel_element[v.voxel as usize];
            if v.refs > 0 && e != NONE {
                v.local = Self::local(grid, v.voxel as usize, &v.rest);
                v.weights = shape_values(v.local);
                v.nodes = grid.elements[e as usize].nodes;
                v.motion = 0;
            }
        }
    }

    /// Refresh the embedding nodes of the vertices in `cells` (coarse cell indices), after a
    /// topology change that renumbered only the elements and nodes there
    /// ([`crate::topology::TopologyUpdate::changed_cells`]): a vertex whose nodes changed is
    /// classified again at the next [`Self::deform`], the rest keep their place in the stream.
    /// What [`Self::refresh_nodes`] does for the whole surface.
    pub fn refresh_cells(&mut self, grid: &BranchedGrid, cells: &[usize]) {
        for &c in cells {
            let Some(list) = self.cell_vertices.get(&(c as u32)) else {
                continue;
            };
            for &v in list {
                let vert = &mut self.vertices[v as usize];
                let e = grid.voxel_element[vert.voxel as usize];
                if vert.refs > 0 && e != NONE && vert.nodes != grid.elements[e as usize].nodes {
                    vert.nodes = grid.elements[e as usize].nodes;
                    vert.motion = 0;
                    self.dirty.push(v);
                }
            }
        }
    }

    /// Refresh every vertex's embedding nodes (after the grid's topology changed anywhere).
    pub fn refresh_nodes(&mut self, grid: &BranchedGrid) {
        self.moving_stale = true;
        for v in self.vertices.iter_mut() {
            let e = grid.voxel_element[v.voxel as usize];
            if v.refs > 0 && e != NONE {
                v.nodes = grid.elements[e as usize].nodes;
                v.motion = 0;
            }
        }
    }

    fn raw_area(&self, t: &[u32; 3]) -> f64 {
        let p = |i: usize| self.vertices[t[i] as usize].raw;
        0.5 * (p(1) - p(0)).cross(&(p(2) - p(0))).norm()
    }

    fn release(&mut self, v: u32) {
        self.dirty.push(v);
        let vert = &mut self.vertices[v as usize];
        vert.refs -= 1;
        if vert.refs == 0 {
            self.live[v as usize / 64] &= !(1 << (v % 64));
            vert.area = 0.0;
            let key = vert.key;
            let g = vert.voxel as usize;
            self.free.push(v);
            self.edge_vertex.remove(&key);
            let cell = self.cell_of(g);
            if let Some(list) = self.cell_vertices.get_mut(&cell) {
                if let Some(i) = list.iter().position(|&x| x == v) {
                    list.swap_remove(i);
                }
            }
        }
    }

    /// Grid-frame point `q` in the unit cube of the element of voxel `g`.
    fn local(grid: &BranchedGrid, g: usize, q: &Vector3<f64>) -> [f64; 3] {
        grid.local_coords(grid.voxel_element[g] as usize, q)
    }

    /// Taubin smoothing of the given vertices (others stay), starting from their raw positions.
    /// `scan`: the cubes whose triangles can touch `which` (None: all).
    fn smooth(&mut self, grid: &BranchedGrid, which: &[u32], scan: Option<&BTreeSet<u32>>) {
        let mut set = vec![false; self.vertices.len()];
        for &v in which {
            set[v as usize] = true;
        }
        let lists: Vec<&Vec<[u32; 3]>> = match scan {
            None => self.cubes.values().collect(),
            Some(ids) => ids.iter().filter_map(|id| self.cubes.get(id)).collect(),
        };
        // each vertex's neighbours, ascending (the order of the sums below), as one sorted list
        // of (vertex, neighbour) pairs: no map is looked up in the iterations
        let mut pairs: Vec<(u32, u32)> = Vec::new();
        for tris in lists {
            for t in tris {
                for i in 0..3 {
                    if set[t[i] as usize] {
                        pairs.push((t[i], t[(i + 1) % 3]));
                        pairs.push((t[i], t[(i + 2) % 3]));
                    }
                }
            }
        }
        pairs.sort_unstable();
        pairs.dedup();
        let mut range = FxHashMap::with_capacity_and_hasher(which.len(), Default::default());
        let mut start = 0;
        while start < pairs.len() {
            let v = pairs[start].0;
            let end = start + pairs[start..].partition_point(|p| p.0 == v);
            range.insert(v, (start, end));
            start = end;
        }
        for &v in which {
            let raw = self.vertices[v as usize].raw;
            self.vertices[v as usize].rest = raw;
        }
        let (order, ranges): (Vec<u32>, Vec<(usize, usize)>) = which
            .iter()
            .filter_map(|v| range.get(v).map(|r| (*v, *r)))
            .unzip();
        let nbrs: Vec<u32> = pairs.iter().map(|p| p.1).collect();
        let mut moved: Vec<Vector3<f64>> = Vec::with_capacity(order.len());
        for _ in 0..self.smoothing_iterations {
            for f in [LAMBDA, MU] {
                moved.clear();
                moved.extend(order.iter().zip(&ranges).map(|(v, &(a, b))| {
                    let n = &nbrs[a..b];
                    let avg = n
                        .iter()
                        .map(|&u| self.vertices[u as usize].rest)
                        .sum::<Vector3<f64>>()
                        / n.len() as f64;
                    let vert = &self.vertices[*v as usize];
                    let mut p = vert.rest + (avg - vert.rest) * f;
                    // constrained: a vertex stays within half a voxel of its voxel face, so
                    // thin (two-voxel) structures keep their volume too
                    for d in 0..3 {
                        let h = 0.5 * self.spacing[d];
                        p[d] = p[d].clamp(vert.raw[d] - h, vert.raw[d] + h);
                    }
                    if vert.severed_axis != NO_AXIS {
                        let d = vert.severed_axis as usize;
                        p[d] = vert.raw[d];
                    }
                    p
                }));
                for (v, p) in order.iter().zip(&moved) {
                    self.vertices[*v as usize].rest = *p;
                }
            }
        }
        for &v in &order {
            let vert = &self.vertices[v as usize];
            let u = Self::local(grid, vert.voxel as usize, &vert.rest);
            let vert = &mut self.vertices[v as usize];
            vert.local = u;
            vert.weights = shape_values(u);
            vert.motion = 0;
        }
        self.dirty.extend_from_slice(&order);
    }

    /// Re-extract the cubes the removed voxels define (and smooth around them).
    pub fn update_removed(&mut self, grid: &BranchedGrid, removed: &[u32]) {
        self.generation += 1;
        let mut cubes: BTreeSet<[usize; 3]> = BTreeSet::new();
        for &g in removed {
            cubes.extend(self.cubes_of_voxel(g as usize));
        }
        for &c in &cubes {
            self.extract_cube(grid, c);
        }
        // smooth the vertices of the re-extracted cubes and of their neighbours (2 cubes away);
        // their triangles lie within 3 cubes
        // the box of the re-extracted cubes, grown by r cubes (cuts are compact: a box is far
        // cheaper than a set of per-cube neighbourhoods)
        let cd = self.cube_dims();
        let (mut lo, mut hi) = ([usize::MAX; 3], [0usize; 3]);
        for c in &cubes {
            for d in 0..3 {
                lo[d] = lo[d].min(c[d]);
                hi[d] = hi[d].max(c[d]);
            }
        }
        let around = |r: usize| -> BTreeSet<u32> {
            let mut ids = BTreeSet::new();
            for z in lo[2].saturating_sub(r)..=(hi[2] + r).min(cd[2] - 1) {
                for y in lo[1].saturating_sub(r)..=(hi[1] + r).min(cd[1] - 1) {
                    for x in lo[0].saturating_sub(r)..=(hi[0] + r).min(cd[0] - 1) {
                        let id = self.cube_id([x, y, z]);
                        if self.cubes.contains_key(&id) {
                            ids.insert(id);
                        }
                    }
                }
            }
            ids
        };
        let near_cubes = around(2);
        let scan = around(3);
        let near: BTreeSet<u32> = near_cubes
            .iter()
            .filter_map(|id| self.cubes.get(id))
            .flatten()
            .flatten()
            .copied()
            .collect();
        let near: Vec<u32> = near.into_iter().collect();
        self.smooth(grid, &near, Some(&scan));
    }

    /// Deformed positions (world frame) from the current node positions: the moving vertices'
    /// streamed, the vertices a cut changed classified again (all of them only after the nodes
    /// were renumbered or re-embedded).
    pub fn deform(&mut self, x: &[Vector3<f64>], fixed: &[bool], frame: &Frame) {
        let nv = self.vertices.len();
        self.positions.resize(nv, Vector3::zeros());
        self.slot.resize(nv, NONE);
        let dirty = std::mem::take(&mut self.dirty);
        if self.moving_stale {
            self.moving.clear();
            self.slot.fill(NONE);
            for v in 0..nv as u32 {
                self.classify(v, x, fixed, frame);
            }
            self.moving_stale = false;
        } else {
            for &v in &dirty {
                self.unlist(v);
            }
            for &v in &dirty {
                // (listed already: a vertex changed twice)
                if self.slot[v as usize] == NONE {
                    self.classify(v, x, fixed, frame);
                }
            }
        }
        self.dirty = dirty;
        self.dirty.clear();
        embed(&self.moving, x, frame, &mut self.positions);
    }

    /// A live vertex's position, its motion classified where it is not yet; a moving one is
    /// listed for the stream.
    fn classify(&mut self, v: u32, x: &[Vector3<f64>], fixed: &[bool], frame: &Frame) {
        let vert = &mut self.vertices[v as usize];
        if vert.refs == 0 || vert.motion == 1 {
            return;
        }
        let mut p = Vector3::zeros();
        for a in 0..8 {
            p += x[vert.nodes[a] as usize] * vert.weights[a];
        }
        self.positions[v as usize] = frame.to_world(&p);
        if vert.motion == 0 {
            let still = (0..8).all(|a| vert.weights[a] == 0.0 || fixed[vert.nodes[a] as usize]);
            vert.motion = if still { 1 } else { 2 };
        }
        if vert.motion == 2 {
            self.slot[v as usize] = self.moving.len() as u32;
            self.moving.push(Moving {
                vertex: v,
                nodes: vert.nodes,
                local: vert.local,
            });
        }
    }

    /// Take a vertex off the moving list (the last entry takes its place).
    fn unlist(&mut self, v: u32) {
        let Some(&i) = self.slot.get(v as usize) else {
            return;
        };
        if i == NONE {
            return;
        }
        self.moving.swap_remove(i as usize);
        if let Some(m) = self.moving.get(i as usize) {
            self.slot[m.vertex as usize] = i;
        }
        self.slot[v as usize] = NONE;
    }

    /// All triangles (deterministic order).
    pub fn triangles(&self) -> impl Iterator<Item = &[u32; 3]> {
        self.cubes.values().flatten()
    }

    pub fn triangle_count(&self) -> usize {
        self.cubes.values().map(Vec::len).sum()
    }

    /// Vertices in use.
    pub fn vertex_count(&self) -> usize {
        self.vertices.iter().filter(|v| v.refs > 0).count()
    }

    #[inline]
    pub fn is_live(&self, v: u32) -> bool {
        let live = self.live[v as usize / 64] & (1 << (v % 64)) != 0;
        debug_assert_eq!(live, self.vertices[v as usize].refs > 0, "vertex {v}");
        live
    }

    /// Closed, consistently oriented 2-manifold: every directed edge once, and its reverse once.
    pub fn check_closed_manifold(&self) -> Result<(), String> {
        let mut directed: FxHashMap<(u32, u32), u32> = FxHashMap::default();
        for t in self.triangles() {
            if t[0] == t[1] || t[1] == t[2] || t[0] == t[2] {
                return Err(format!("degenerate triangle {t:?}"));
            }
            for i in 0..3 {
                *directed.entry((t[i], t[(i + 1) % 3])).or_insert(0) += 1;
            }
        }
        for (&(a, b), &n) in &directed {
            if n != 1 {
                return Err(format!("directed edge {a}→{b} used {n} times"));
            }
            if directed.get(&(b, a)) != Some(&1) {
                return Err(format!(
                    "edge {a}–{b} has no opposite half: the surface is open"
                ));
            }
        }
        Ok(())
    }

    /// Enclosed volume of the given vertex positions (divergence theorem), m³.
    pub fn enclosed_volume(&self, pos: &[Vector3<f64>]) -> f64 {
        self.triangles()
            .map(|t| pos[t[0] as usize].dot(&pos[t[1] as usize].cross(&pos[t[2] as usize])) / 6.0)
            .sum()
    }

    /// Rest positions (grid frame), smoothed or raw.
    pub fn rest_positions(&self, smoothed: bool) -> Vec<Vector3<f64>> {
        self.vertices
            .iter()
            .map(|v| if smoothed { v.rest } else { v.raw })
            .collect()
    }

    /// Write the current deformed surface as PLY (ASCII) or OBJ, by extension; vertices carry the
    /// label of their voxel in PLY. Written whole or not at all.
    pub fn export(
        &self,
        path: &std::path::Path,
        labels: &dyn Fn(u32) -> u32,
    ) -> std::io::Result<()> {
        let live: Vec<u32> = (0..self.vertices.len() as u32)
            .filter(|&v| self.is_live(v))
            .collect();
        let mut index = vec![u32::MAX; self.vertices.len()];
        for (i, &v) in live.iter().enumerate() {
            index[v as usize] = i as u32;
        }
        incise_msgs::output::write_whole(path, &[], |w| {
            let obj = path
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("obj"));
            if obj {
                writeln!(
                    w,
                    "# incise surface: {} vertices, {} triangles, metres",
                    live.len(),
                    self.triangle_count()
                )?;
                for &v in &live {
                    let p = self.positions[v as usize];
                    writeln!(w, "v {} {} {}", p.x, p.y, p.z)?;
                }
                for t in self.triangles() {
                    writeln!(
                        w,
                        "f {} {} {}",
                        index[t[0] as usize] + 1,
                        index[t[1] as usize] + 1,
                        index[t[2] as usize] + 1
                    )?;
                }
            } else {
                writeln!(w, "ply\nformat ascii 1.0\ncomment incise surface, metres")?;
                writeln!(w, "element vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uint label", live.len())?;
                writeln!(
                    w,
                    "element face {}\nproperty list uchar uint vertex_indices\nend_header",
                    self.triangle_count()
                )?;
                for &v in &live {
                    let p = self.positions[v as usize];
                    writeln!(
                        w,
                        "{} {} {} {}",
                        p.x,
                        p.y,
                        p.z,
                        labels(self.vertices[v as usize].voxel)
                    )?;
                }
                for t in self.triangles() {
                    writeln!(
                        w,
                        "3 {} {} {}",
                        index[t[0] as usize], index[t[1] as usize], index[t[2] as usize]
                    )?;
                }
            }
            Ok(())
        })
    }
}

/// Corners of face (axis d, side) in counter-clockwise order seen from outside the cube.
fn face_corners(d: usize, side: usize) -> [usize; 4] {
    let (u, v) = ((d + 1) % 3, (d + 2) % 3);
    let at = |cu: usize, cv: usize| (side << d) | (cu << u) | (cv << v);
    if side == 1 {
        [at(0, 0), at(1, 0), at(1, 1), at(0, 1)]
    } else {
        [at(0, 0), at(0, 1), at(1, 1), at(1, 0)]
    }
}

/// Triangles of a loop (ends in loop order, their vertices `lp`), oriented as the loop is
/// reversed: a triangulation none of whose diagonals joins two ends on one cube face (dynamic
/// programming over the loop's intervals). False (nothing added) where there is none.
fn triangulate(ends: &[u8], lp: &[u32], tris: &mut Vec<[u32; 3]>) -> bool {
    let n = ends.len();
    // the fan from the loop's first end where it is valid (every loop of a cube without a
    // severed edge or a doubly crossed face): the triangles, and their order, as always
    if (2..n - 1).all(|k| !share_face(ends[0], ends[k])) {
        for i in 1..n - 1 {
            tris.push([lp[0], lp[i + 1], lp[i]]);
        }
        return true;
    }
    let ok =
        |a: usize, b: usize| b == a + 1 || (a == 0 && b == n - 1) || !share_face(ends[a], ends[b]);
    // split[i][j]: the apex k of the triangle on side (i, j) in a valid triangulation of i..=j
    let mut split = vec![vec![usize::MAX; n]; n];
    for len in 2..n {
        for i in 0..n - len {
            let j = i + len;
            if !ok(i, j) {
                continue;
            }
            split[i][j] = (i + 1..j)
                .find(|&k| {
                    (k == i + 1 || split[i][k] != usize::MAX)
                        && (k + 1 == j || split[k][j] != usize::MAX)
                })
                .unwrap_or(usize::MAX);
        }
    }
    if split[0][n - 1] == usize::MAX {
        return false;
    }
    let mut stack = vec![(0, n - 1)];
    while let Some((i, j)) = stack.pop() {
        if j < i + 2 {
            continue;
        }
        let k = split[i][j];
        tris.push([lp[i], lp[j], lp[k]]);
        stack.push((i, k));
        stack.push((k, j));
    }
    true
}

/// Do the cube edges of two segment ends lie on one face of the cube?
fn share_face(e1: u8, e2: u8) -> bool {
    let edge = |e: u8| {
        let (lo, hi) = (((e >> 1) >> 3) as usize, ((e >> 1) & 7) as usize);
        (lo, (lo ^ hi).trailing_zeros() as usize)
    };
    let ((a, da), (b, db)) = (edge(e1), edge(e2));
    // face (axis u, side s) holds an edge not along u whose corners have bit u = s
    (0..3).any(|u| u != da && u != db && (a >> u) & 1 == (b >> u) & 1)
}

/// End of a face segment: the cube edge from inside corner `a` to corner `b`, and which of its
/// corners is inside — `(lo · 8 + hi) · 2 + (a is hi)`.
#[inline]
fn end_key(a: usize, b: usize) -> u8 {
    let (lo, hi) = if a < b { (a, b) } else { (b, a) };
    ((lo * 8 + hi) * 2 + (a > b) as usize) as u8
}

/// The moving vertices' deformed positions, world frame: Σ_a N_a(ξ) x_a over their elements'
/// corners (trilinear), then the frame. Four vertices at a time: each one's sum over its
/// corners is a chain of dependent adds, and four chains overlap (perf: the one-at-a-time
/// stream waited on them). Each vertex's arithmetic is [`hex::shape_value`]'s and the
/// one-at-a-time sum's, in their order: the same bits on every path.
fn embed(moving: &[Moving], x: &[Vector3<f64>], frame: &Frame, out: &mut [Vector3<f64>]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx") && !crate::portable_only() {
        // SAFETY: the CPU has AVX (checked); every read and write is bounds-checked
        unsafe { embed_avx(moving, x, frame, out) };
        return;
    }
    let mut quads = moving.chunks_exact(4);
    for q in &mut quads {
        let w: [[f64; 8]; 4] = std::array::from_fn(|j| shape_values(q[j].local));
        let mut p = [Vector3::zeros(); 4];
        for a in 0..8 {
            for j in 0..4 {
                p[j] += x[q[j].nodes[a] as usize] * w[j][a];
            }
        }
        for j in 0..4 {
            out[q[j].vertex as usize] = frame.to_world(&p[j]);
        }
    }
    embed_one_by_one(quads.remainder(), x, frame, out);
}

fn embed_one_by_one(
    moving: &[Moving],
    x: &[Vector3<f64>],
    frame: &Frame,
    out: &mut [Vector3<f64>],
) {
    for m in moving {
        let mut p = Vector3::zeros();
        for a in 0..8 {
            p += x[m.nodes[a] as usize] * hex::shape_value(a, m.local);
        }
        out[m.vertex as usize] = frame.to_world(&p);
    }
}

/// [`embed`] with the four vertices in the lanes of AVX registers (multiplies and adds, no
/// fused multiply-add: the scalar rounding). The build targets baseline x86-64, so chosen at
/// run time.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn embed_avx(
    moving: &[Moving],
    x: &[Vector3<f64>],
    frame: &Frame,
    out: &mut [Vector3<f64>],
) {
    use std::arch::x86_64::*;
    let mut quads = moving.chunks_exact(4);
    let one = _mm256_set1_pd(1.0);
    for q in &mut quads {
        let lane =
            |d: usize| _mm256_set_pd(q[3].local[d], q[2].local[d], q[1].local[d], q[0].local[d]);
        let (u0, u1, u2) = (lane(0), lane(1), lane(2));
        // shape_values: per axis (1 − u, u); the four x·y products; each corner's (x·y)·z
        let (x0, y0, z0) = (
            _mm256_sub_pd(one, u0),
            _mm256_sub_pd(one, u1),
            _mm256_sub_pd(one, u2),
        );
        let xy = [
            _mm256_mul_pd(x0, y0),
            _mm256_mul_pd(u0, y0),
            _mm256_mul_pd(x0, u1),
            _mm256_mul_pd(u0, u1),
        ];
        let z = [z0, u2];
        let mut p = [_mm256_setzero_pd(); 3];
        for a in 0..8 {
            let w = _mm256_mul_pd(xy[a & 3], z[a >> 2]);
            let c: [&Vector3<f64>; 4] = std::array::from_fn(|j| &x[q[j].nodes[a] as usize]);
            for (d, pd) in p.iter_mut().enumerate() {
                let g = _mm256_set_pd(c[3][d], c[2][d], c[1][d], c[0][d]);
                *pd = _mm256_add_pd(*pd, _mm256_mul_pd(g, w));
            }
        }
        let mut v = [[0.0f64; 4]; 3];
        for d in 0..3 {
            _mm256_storeu_pd(v[d].as_mut_ptr(), p[d]);
        }
        for j in 0..4 {
            out[q[j].vertex as usize] = frame.to_world(&Vector3::new(v[0][j], v[1][j], v[2][j]));
        }
    }
    embed_one_by_one(quads.remainder(), x, frame, out);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::PORTABLE;

    /// Every path gives the one-at-a-time positions, bit for bit (the collision and the bags
    /// read them).
    #[test]
    fn the_embedding_paths_agree_bit_for_bit() {
        let mut rnd = crate::test_rng(0x2545f4914f6cdd1du64);
        let x: Vec<Vector3<f64>> = (0..50)
            .map(|_| Vector3::new(rnd() - 0.5, rnd() * 0.2, -rnd()) * 0.1)
            .collect();
        // 4·k + 3 vertices: the quads and the remainder
        let moving: Vec<Moving> = (0..103u32)
            .map(|v| Moving {
                vertex: (v * 37) % 103,
                nodes: std::array::from_fn(|_| (rnd() * 50.0) as u32 % 50),
                local: [rnd(), rnd(), if v % 9 == 0 { 0.0 } else { rnd() }],
            })
            .collect();
        let frame = Frame {
            rotation: *nalgebra::Rotation3::from_euler_angles(0.3, -1.1, 2.0).matrix(),
            translation: Vector3::new(0.01, -0.2, 0.05),
        };
        let mut reference = vec![Vector3::zeros(); 103];
        embed_one_by_one(&moving, &x, &frame, &mut reference);
        for portable in [true, false] {
            PORTABLE.with(|p| p.set(portable));
            let mut out = vec![Vector3::zeros(); 103];
            embed(&moving, &x, &frame, &mut out);
            for (v, (a, b)) in out.iter().zip(&reference).enumerate() {
                for d in 0..3 {
                    assert_eq!(
                        a[d].to_bits(),
                        b[d].to_bits(),
                        "vertex {v}, portable {portable}"
                    );
                }
            }
        }
        PORTABLE.with(|p| p.set(false));
    }
}
