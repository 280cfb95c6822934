//! Cutting, in one of two modes ([`CutMode`]):
//! - `remove` (the paper, §3.2–3.3): the voxels inside a tool's cutting shape, found by
//!   propagation from the surface it reaches (Fig. 9b), are removed from the branched grid
//!   (eq. (5): each voxel's contribution subtracted, cells split where they fall apart);
//! - `separate` (beyond the paper, after Dick, Georgii and Westermann, IEEE TVCG 2011): the cutting
//!   shape severs the faces between fine voxels that its edge sweeps through between two steps;
//!   no voxel is lost (Σ M = ρV stays exact), cells split along the severed faces.
//!
//! Either way the branched grid is updated locally and the surface re-extracted in the cubes the
//! cut touches.

use crate::grid::NONE;
use crate::tissue::Tissue;
use crate::tool::{Pose, Shape};
use crate::volume::{face_neighbours, linear};
use nalgebra::Vector3;
use rustc_hash::{FxHashMap, FxHashSet};
use std::time::Instant;

/// How a cutting shape cuts (scene `[cutting] mode`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CutMode {
    /// Sever the faces the cutting shape's edge sweeps through; no tissue is lost. The edge of a
    /// capsule (a blade's edge, a wire) is its axis, swept between the step's poses; a box's is
    /// its mid-plane across its thinnest extent. A ball has no edge: a ball tip ablates (removes)
    /// in either mode, as an electrocautery tip does.
    #[default]
    Separate,
    /// Remove the voxels inside the cutting shape (the paper's cut; a kerf is lost).
    Remove,
}

impl CutMode {
    pub fn name(self) -> &'static str {
        match self {
            CutMode::Separate => "separate",
            CutMode::Remove => "remove",
        }
    }
}

impl std::str::FromStr for CutMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "separate" => Ok(CutMode::Separate),
            "remove" => Ok(CutMode::Remove),
            o => Err(format!("`{o}`: expected \"separate\" or \"remove\"")),
        }
    }
}

/// What one step cuts: voxels to remove and faces to sever (each sorted, once).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Cut {
    pub voxels: Vec<u32>,
    pub faces: Vec<u64>,
}

impl Cut {
    pub fn is_empty(&self) -> bool {
        self.voxels.is_empty() && self.faces.is_empty()
    }
}

/// What one cut did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CutApplied {
    /// Fine voxels removed.
    pub removed: usize,
    /// Faces newly severed.
    pub severed: usize,
    /// Elements or nodes came or went (node numbers changed).
    pub topology_changed: bool,
    /// Seconds of the branched-grid update and of the surface's re-extraction.
    pub grid_update: f64,
    pub remesh: f64,
}

impl Tissue {
    /// Remove fine voxels as a cut does (grid update, state transfer, local remeshing), e.g. a
    /// cut planned ahead; returns what it did (and whether the topology changed).
    pub fn remove_voxels(&mut self, voxels: &[u32]) -> CutApplied {
        let mut cut: Vec<u32> = voxels
            .iter()
            .copied()
            .filter(|&g| {
                (g as usize) < self.sim.grid.voxel_element.len()
                    && self.sim.grid.voxel_element[g as usize] != NONE
            })
            .collect();
        cut.sort_unstable();
        cut.dedup();
        self.cut_by_hand(Cut {
            voxels: cut,
            faces: Vec::new(),
        })
    }

    /// Sever faces ([`crate::grid::face_key`]) as a cut in `separate` mode does, e.g. a cut
    /// planned ahead; returns what it did (and whether the topology changed).
    pub fn sever_faces(&mut self, faces: &[u64]) -> CutApplied {
        let mut faces = faces.to_vec();
        faces.sort_unstable();
        faces.dedup();
        self.cut_by_hand(Cut {
            voxels: Vec::new(),
            faces,
        })
    }

    fn cut_by_hand(&mut self, cut: Cut) -> CutApplied {
        if cut.is_empty() {
            return CutApplied::default();
        }
        let applied = self.apply_cut(&cut);
        self.surface
            .deform(&self.sim.x, &self.sim.fixed, &self.sim.frame);
        applied
    }

    /// Apply `cuts` in order, as they were first applied (logged again): the same code, so the
    /// same node and element numbering (a checkpoint's resume, a cut's undo).
    pub(crate) fn replay_cuts(&mut self, cuts: &[Cut]) {
        for c in cuts {
            self.apply_cut(c);
        }
    }

    /// Remove voxels and sever faces (each sorted): branched-grid update, then the local
    /// re-extraction of the surface.
    pub(crate) fn apply_cut(&mut self, cut: &Cut) -> CutApplied {
        let t0 = Instant::now();
        self.cut_log.push(cut.clone());
        let mut changed = false;
        let (mut removed, mut severed) = (0, 0);
        let mut touched: Vec<u32> = Vec::new();
        let mut severed_now: Vec<u64> = Vec::new();
        // the cells whose elements or nodes were renumbered (the surface re-points those)
        let mut renumbered: Vec<usize> = Vec::new();
        if !cut.voxels.is_empty() {
            let upd = self.sim.remove_voxels(&cut.voxels);
            removed = upd.removed_voxels;
            changed |= upd.topology_changed;
            renumbered.extend(&upd.changed_cells);
            touched.extend_from_slice(&cut.voxels);
            severed += upd.severed.len();
            severed_now.extend(upd.severed);
        }
        if !cut.faces.is_empty() && self.refine_to < self.sim.grid.levels {
            // refine first the coarse cells the cut reaches, so that it opens where it is
            let grid = &self.sim.grid;
            let dims = grid.dims;
            let big = 1usize << grid.levels;
            let mut cells = std::collections::BTreeSet::new();
            let cd = grid.cell_dims;
            for &f in &cut.faces {
                let (g, d) = ((f / 3) as usize, (f % 3) as usize);
                for v in [g, g + [1, dims[0], dims[0] * dims[1]][d]] {
                    let p = grid.voxel_coords(v);
                    let c = [p[0] / big, p[1] / big, p[2] / big];
                    // the cell and the cells around it: the coarse elements beside a cut are
                    // too stiff for it to open as it would in the fine grid
                    for dz in -1i64..=1 {
                        for dy in -1i64..=1 {
                            for dx in -1i64..=1 {
                                let q = [c[0] as i64 + dx, c[1] as i64 + dy, c[2] as i64 + dz];
                                if (0..3).any(|a| q[a] < 0 || q[a] >= cd[a] as i64) {
                                    continue;
                                }
                                let ci = crate::grid::cell_index(
                                    [q[0] as usize, q[1] as usize, q[2] as usize],
                                    cd,
                                );
                                if !grid.refined.contains(&ci) && grid.cells.contains_key(&ci) {
                                    cells.insert(ci);
                                }
                            }
                        }
                    }
                }
            }
            if !cells.is_empty() {
                let upd = self.sim.refine_cells(&cells, self.refine_to);
                if upd.cells_refined > 0 {
                    changed = true;
                    self.surface.reembed(&self.sim.grid);
                }
            }
        }
        if !cut.faces.is_empty() {
            let (upd, n) = self.sim.sever_faces(&cut.faces);
            severed += n;
            changed |= upd.topology_changed;
            renumbered.extend(&upd.changed_cells);
            severed_now.extend(upd.severed);
        }
        let dims = self.sim.grid.dims;
        for &f in &severed_now {
            let (g, d) = ((f / 3) as usize, (f % 3) as usize);
            touched.push(g as u32);
            touched.push((g + [1, dims[0], dims[0] * dims[1]][d]) as u32);
        }
        if self.min_fragment_voxels > 0 && removed + severed > 0 {
            let frag = self.fragments(&touched);
            if !frag.is_empty() {
                let mass = self.sim.grid.voxels_mass(&frag);
                let upd = self.sim.remove_voxels(&frag);
                changed |= upd.topology_changed;
                renumbered.extend(&upd.changed_cells);
                self.dropped_voxels += upd.removed_voxels;
                self.dropped_mass += mass;
                touched.extend_from_slice(&frag);
            }
        }
        self.removed_voxels += removed;
        self.severed_faces += severed;
        let t1 = Instant::now();
        if removed + severed > 0 {
            self.surface.update_removed(&self.sim.grid, &touched);
            if changed {
                // node numbers changed, only in these cells: re-point their vertices
                renumbered.sort_unstable();
                renumbered.dedup();
                self.surface.refresh_cells(&self.sim.grid, &renumbered);
            }
        }
        let t2 = Instant::now();
        CutApplied {
            removed,
            severed,
            topology_changed: changed,
            grid_update: (t1 - t0).as_secs_f64(),
            remesh: (t2 - t1).as_secs_f64(),
        }
    }

    /// The voxels of every part of at most `min_fragment_voxels` voxels that holds one of
    /// `seeds` (the voxels a cut touched): a flood over unsevered faces from each seed that
    /// stops as soon as it passes the bound, so the cost is the cut's, not the body's. Such a
    /// part would get whole-cell elements whose far nodes hold a sliver of a voxel's mass (a
    /// stiff, nearly massless element: the worst-conditioned in the system); it is dropped, its
    /// mass counted in `dropped_mass`. Sorted, once.
    fn fragments(&self, seeds: &[u32]) -> Vec<u32> {
        let grid = &self.sim.grid;
        let d = grid.dims;
        let bound = self.min_fragment_voxels as usize;
        let present = |g: usize| grid.voxel_element[g] != NONE;
        let mut seen: FxHashSet<u32> = FxHashSet::default();
        let mut out = Vec::new();
        for &s in seeds {
            if seen.contains(&s) || !present(s as usize) {
                continue;
            }
            let mut part = vec![s];
            let mut inside: FxHashSet<u32> = std::iter::once(s).collect();
            let mut k = 0;
            while k < part.len() && part.len() <= bound {
                let g = part[k] as usize;
                k += 1;
                let (x, y, z) = (g % d[0], (g / d[0]) % d[1], g / (d[0] * d[1]));
                let steps = [
                    (x > 0).then(|| g - 1),
                    (x + 1 < d[0]).then(|| g + 1),
                    (y > 0).then(|| g - d[0]),
                    (y + 1 < d[1]).then(|| g + d[0]),
                    (z > 0).then(|| g - d[0] * d[1]),
                    (z + 1 < d[2]).then(|| g + d[0] * d[1]),
                ];
                for h in steps.into_iter().flatten() {
                    if present(h) && !grid.is_severed(g, h) && inside.insert(h as u32) {
                        part.push(h as u32);
                    }
                }
            }
            seen.extend(part.iter().copied());
            if part.len() <= bound {
                out.extend(part);
            }
        }
        out.sort_unstable();
        out.dedup();
        out
    }

    /// What every tool's cutting shape cut since the last step. The shape's motion from its last
    /// pose is sampled finely enough that nothing it passed over is skipped ([`sweep`]): a blade
    /// moving faster than its own width per step leaves no uncut bridge. In `remove` mode the
    /// voxels inside the shape at any sample go; in `separate` mode the faces its edge crossed
    /// are severed ([`CutMode`]). A held-out tool cuts nothing and starts afresh.
    pub(crate) fn propagate(&mut self) -> Cut {
        let mut cut = Cut::default();
        // the step's broad phase (collision computed it; the sweep's candidates come from it)
        let boxes = std::mem::take(&mut self.boxes);
        for i in 0..self.tools.len() {
            let pose = self.tools[i].pose;
            if self.tools[i].entry != crate::tissue::Entry::Free {
                self.tools[i].swept_from = None;
                continue;
            }
            let from = self.tools[i].swept_from.replace(pose);
            let Some(shape) = self.tools[i].tool.cutting else {
                continue;
            };
            // the criterion: a pressure on the edge, where the tool has one — once it is
            // reached, the edge cuts what lies within a voxel of it (so that where the cut
            // starts follows the pressure, not where the voxel centres happen to lie)
            let edge_reach = match self.tools[i].tool.cut_pressure {
                None => 0.0,
                Some(pc) => {
                    let p = self.edge_pressure(i);
                    self.tools[i].edge_pressure = p;
                    if p < pc {
                        continue;
                    }
                    self.sim.grid.voxel.iter().cloned().fold(0.0, f64::max)
                }
            };
            let samples = match from {
                Some(from) => sweep(&shape, &from, &pose),
                None => vec![pose],
            };
            if self.cut_mode == CutMode::Separate && shape.edge().is_some() {
                // the sweep from the last step's pose (a jump starts afresh)
                let poses: Vec<Pose> = match from {
                    Some(f) if !jumped(&shape, &f, &pose) => {
                        std::iter::once(f).chain(samples).collect()
                    }
                    _ => vec![pose],
                };
                cut.faces
                    .extend(self.faces_swept(i, &shape, &poses, &boxes, edge_reach));
                continue;
            }
            let candidates = std::mem::take(&mut self.tools[i].candidates);
            cut.voxels
                .extend(self.voxels_inside(&shape, &pose, &candidates, edge_reach));
            self.tools[i].candidates = candidates;
            if samples.len() > 1 {
                let reach = self.reach(&shape);
                // the end pose is done above
                for p in &samples[..samples.len() - 1] {
                    let near = self.candidates(&boxes, &p.position, reach);
                    cut.voxels
                        .extend(self.voxels_inside(&shape, p, &near, edge_reach));
                }
            }
        }
        self.boxes = boxes;
        cut.voxels.sort_unstable();
        cut.voxels.dedup();
        cut.faces.sort_unstable();
        cut.faces.dedup();
        cut
    }

    /// The contact pressure on tool i's cutting edge, Pa: the normal force of the repulsion
    /// contacts within half an edge radius of the cutting shape, over the edge's loaded area — the
    /// contacts' extent along the edge (plus a vertex spacing) times the edge's width (the
    /// cutting shape's thinnest extent). Both are sums over the contact, not one sample of it:
    /// the same load gives the same pressure at any voxel size.
    pub(crate) fn edge_pressure(&self, i: usize) -> f64 {
        let t = &self.tools[i];
        let Some(shape) = t.tool.cutting else {
            return 0.0;
        };
        let w = shape.thinnest();
        let along = shape.long_axis();
        let n = t.model.contacts.len().saturating_sub(t.held.len());
        let (mut f, mut lo, mut hi) = (0.0, f64::INFINITY, f64::NEG_INFINITY);
        for c in &t.model.contacts[..n] {
            let local = t.pose.to_local(&c.point);
            // within half an edge radius of the edge: the tissue the edge bears on, not the
            // faces beside it (a blade's flat face passes within an edge radius of its edge)
            if shape.distance(&local).0 <= w / 4.0 {
                f += c.stiffness * c.depth;
                let s = local.dot(&along);
                lo = lo.min(s);
                hi = hi.max(s);
            }
        }
        if f == 0.0 {
            return 0.0;
        }
        let spacing = self.sim.grid.voxel.iter().cloned().fold(0.0, f64::max);
        f / ((hi - lo + spacing) * w)
    }

    /// How far from a pose the surface vertices that can seed a search of `shape` lie.
    fn reach(&self, shape: &Shape) -> f64 {
        shape.bound() + 2.0 * self.sim.grid.voxel.iter().cloned().fold(0.0, f64::max)
    }

    /// The faces the cutting shape's edge severed along `poses` (the step's sweep, first the last
    /// step's pose). At each sample the edge defines a plane — a capsule's through its axis and
    /// its motion, a box's its mid-plane across its thinnest extent — and a *sheet* continues
    /// while that plane turns and shifts little between samples. Each voxel within a voxel of the
    /// shape takes a side of the sheet when it first comes near (by its deformed centre), and
    /// keeps it: the cut is decided in the material, so tissue sliding along the blade is not
    /// cut twice (no slivers, no bridges). A face between voxels on opposite sides is severed
    /// where the shape has reached: its midpoint, projected onto the plane, inside the shape
    /// (or within `edge_reach` of it, once a cut pressure is exceeded).
    fn faces_swept(
        &mut self,
        tool: usize,
        shape: &Shape,
        poses: &[Pose],
        boxes: &[(u32, Vector3<f64>, Vector3<f64>)],
        edge_reach: f64,
    ) -> Vec<u64> {
        let margin = self.sim.grid.voxel.iter().cloned().fold(0.0, f64::max) + edge_reach;
        let reach = self.reach(shape) + margin;
        let edge = shape.edge().expect("faces_swept needs an edge");
        let dims = self.sim.grid.dims;
        let steps = [1, dims[0], dims[0] * dims[1]];
        let mut faces = Vec::new();
        let mut centres: FxHashMap<u32, Vector3<f64>> = FxHashMap::default();
        let last = poses.len() - 1;
        let mut cut_any = false;
        for k in 0..poses.len() {
            let p = poses[k];
            // the plane that cuts at this sample, in the tool frame: (point, unit normal)
            let plane = match edge {
                Edge::Segment(a, b) => {
                    if k == 0 {
                        continue; // a capsule cuts where it moves
                    }
                    let q = poses[k - 1];
                    let mid = (a + b) / 2.0;
                    // the motion of the axis's middle, in the tool frame at this sample
                    let moved = p.to_local(&q.to_world(&mid)) - mid;
                    let axis = (b - a).normalize();
                    let n = axis.cross(&moved);
                    if n.norm() <= 1e-9 * shape.thinnest() {
                        continue; // it did not move across its axis: nothing cut
                    }
                    (mid, n.normalize())
                }
                Edge::Plane { centre, axis, .. } => {
                    let mut n = Vector3::zeros();
                    n[axis] = 1.0;
                    (centre, n)
                }
            };
            // the sheet: continued, or a new one where the plane turned or jumped; a continued
            // sheet keeps its sides (a blade that turns back flips its plane's normal)
            let mut plane = plane;
            if let Some(s) = self.tools[tool].sheet {
                if (p.rotation * plane.1).dot(&s.normal) < 0.0 {
                    plane.1 = -plane.1;
                }
            }
            let (wp, wn) = (p.to_world(&plane.0), p.rotation * plane.1);
            let sheet = match self.tools[tool].sheet {
                Some(s) if s.continues(&wp, &wn, margin) => Sheet {
                    point: wp,
                    normal: wn,
                    ..s
                },
                _ => {
                    self.sheets += 1;
                    Sheet {
                        id: self.sheets,
                        point: wp,
                        normal: wn,
                    }
                }
            };
            self.tools[tool].sheet = Some(sheet);
            let near = if k == last {
                std::mem::take(&mut self.tools[tool].candidates)
            } else {
                self.candidates(boxes, &p.position, reach)
            };
            let inside = self.voxels_inside(shape, &p, &near, margin);
            if k == last {
                self.tools[tool].candidates = near;
            }
            let mut centre = |t: &Tissue, v: usize| {
                *centres
                    .entry(v as u32)
                    .or_insert_with(|| t.voxel_centre_world(v))
            };
            // sides first: a voxel keeps the side it took when it first came near this sheet
            for &g in &inside {
                let c = p.to_local(&centre(self, g as usize));
                let side = ((c - plane.0).dot(&plane.1) > 0.0) as u32;
                let label = sheet.id * 2 + side;
                let e = self.sides.entry(g).or_insert(label);
                if *e / 2 != sheet.id {
                    *e = label;
                }
            }
            for &g in &inside {
                let pg = self.sim.grid.voxel_coords(g as usize);
                let g = g as usize;
                // g's faces: those above it, and those below it whose lower voxel is not near
                // (a near one does that face from its own side)
                let mut pairs = [(0usize, 0usize, 0usize); 6];
                let mut n = 0;
                for d in 0..3 {
                    if pg[d] + 1 < dims[d] {
                        pairs[n] = (g, g + steps[d], d);
                        n += 1;
                    }
                    if pg[d] > 0 && inside.binary_search(&((g - steps[d]) as u32)).is_err() {
                        pairs[n] = (g - steps[d], g, d);
                        n += 1;
                    }
                }
                for &(lo, hi, d) in &pairs[..n] {
                    let (Some(&la), Some(&lb)) =
                        (self.sides.get(&(lo as u32)), self.sides.get(&(hi as u32)))
                    else {
                        continue;
                    };
                    // the same sheet, opposite sides, both present, not severed yet
                    if la / 2 != lb / 2
                        || la == lb
                        || self.sim.grid.voxel_element[lo] == NONE
                        || self.sim.grid.voxel_element[hi] == NONE
                        || self.sim.grid.is_severed(lo, hi)
                    {
                        continue;
                    }
                    let m = (p.to_local(&centre(self, lo)) + p.to_local(&centre(self, hi))) / 2.0;
                    let on = m - plane.1 * (m - plane.0).dot(&plane.1);
                    if shape.distance(&on).0 > edge_reach {
                        continue;
                    }
                    faces.push(crate::grid::face_key(lo, d));
                }
            }
            cut_any |= !inside.is_empty();
        }
        if !cut_any {
            // away from the tissue: the next contact starts a new sheet
            self.tools[tool].sheet = None;
        }
        faces
    }

    /// Voxels whose deformed centres are inside `shape` at `pose`, by propagation from the
    /// surface vertices (`candidates`) the shape reaches (paper Fig. 9b) — never a scan of the
    /// volume. What the cutting shape removes, and what the jaws grasp.
    /// `margin`: also the voxels whose centres are within that distance outside the shape (m).
    pub(crate) fn voxels_inside(
        &mut self,
        shape: &Shape,
        pose: &Pose,
        candidates: &[u32],
        margin: f64,
    ) -> Vec<u32> {
        let mut visit = std::mem::take(&mut self.visit);
        // visit marks by search stamp: no hashing, no clearing
        self.stamp = self.stamp.wrapping_add(1);
        if self.stamp == 0 {
            visit.iter_mut().for_each(|v| *v = 0);
            self.stamp = 1;
        }
        let stamp = self.stamp;
        let grid = &self.sim.grid;
        let bound = shape.bound() + grid.voxel.iter().cloned().fold(0.0, f64::max) * 2.0 + margin;
        let inside = |g: usize| -> bool {
            let c = self.voxel_centre_world(g);
            if (c - pose.position).norm() > bound {
                return false;
            }
            let l = pose.to_local(&c);
            !shape.farther_than(&l, margin) && shape.distance(&l).0 < margin
        };
        visit.resize(grid.voxel_element.len(), 0);
        let mut seen = |g: u32| -> bool {
            let fresh = visit[g as usize] != stamp;
            visit[g as usize] = stamp;
            fresh
        };
        let mut stack = Vec::new();
        let mut out = Vec::new();
        let near = grid.voxel.iter().map(|h| h * h).sum::<f64>().sqrt();
        for &v in candidates {
            let vert = &self.surface.vertices[v as usize];
            // only vertices near the shape can seed (their voxel centre is within a voxel)
            let (l, far) = (
                pose.to_local(&self.surface.positions[v as usize]),
                2.0 * near + margin,
            );
            if shape.farther_than(&l, far) || shape.distance(&l).0 > far {
                continue;
            }
            if seen(vert.voxel) && inside(vert.voxel as usize) {
                stack.push(vert.voxel);
            }
        }
        while let Some(g) = stack.pop() {
            out.push(g);
            for nb in face_neighbours(grid.voxel_coords(g as usize), grid.dims) {
                let gn = linear(nb, grid.dims) as u32;
                if grid.voxel_element[gn as usize] != NONE && seen(gn) && inside(gn as usize) {
                    stack.push(gn);
                }
            }
        }
        self.visit = visit;
        out.sort_unstable();
        out
    }
}

/// The poses at which `shape` is sampled along its motion from `from` to `to` (the last is
/// `to`): spaced a quarter of the shape's thinnest extent at its farthest point (translation
/// plus rotation × its reach), so the union of the samples covers the swept volume to within
/// 3 % of that extent. A motion longer than [`MAX_SWEEP_M`] is a jump (a device glitch, a tool
/// taken on far away), not a cut: the end pose only. At most [`MAX_SWEEP_SAMPLES`] samples.
pub fn sweep(shape: &crate::tool::Shape, from: &Pose, to: &Pose) -> Vec<Pose> {
    if jumped(shape, from, to) {
        return vec![*to];
    }
    let travel = travel(shape, from, to);
    let spacing = shape.thinnest() / 4.0;
    let n = ((travel / spacing).ceil() as usize).clamp(1, MAX_SWEEP_SAMPLES);
    (1..=n)
        .map(|k| from.lerp(to, k as f64 / n as f64))
        .collect()
}

/// How far the farthest point of `shape` moved from `from` to `to` (translation plus rotation ×
/// its reach), m.
fn travel(shape: &crate::tool::Shape, from: &Pose, to: &Pose) -> f64 {
    let moved = (to.position - from.position).norm();
    let turned = from.rotation.angle_to(&to.rotation) * shape.bound();
    moved + turned
}

/// Did the shape jump (moved more than [`MAX_SWEEP_M`], or to a non-finite pose)?
fn jumped(shape: &crate::tool::Shape, from: &Pose, to: &Pose) -> bool {
    let t = travel(shape, from, to);
    t > MAX_SWEEP_M || !t.is_finite()
}

/// A cutting shape that moved farther than this in one step jumped (m).
pub const MAX_SWEEP_M: f64 = 0.2;
/// The most samples of one step's sweep.
pub const MAX_SWEEP_SAMPLES: usize = 512;

/// A cut sheet in the making (`separate` mode): the plane of its last sample (world frame).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sheet {
    pub id: u32,
    pub point: Vector3<f64>,
    pub normal: Vector3<f64>,
}

impl Sheet {
    /// Is a plane through `point` with unit `normal` the same sheet, continued? It turned less
    /// than 30° and shifted less than `shift` along the normal.
    fn continues(&self, point: &Vector3<f64>, normal: &Vector3<f64>, shift: f64) -> bool {
        self.normal.dot(normal).abs() >= 30f64.to_radians().cos()
            && (point - self.point).dot(&self.normal).abs() < shift
    }
}

/// A cutting shape's edge: what severs faces in `separate` mode (tool frame).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Edge {
    /// A capsule's axis: it cuts the sheet it sweeps.
    Segment(Vector3<f64>, Vector3<f64>),
    /// A box's mid-plane across its thinnest `axis`: the rectangle of the other half extents.
    Plane {
        centre: Vector3<f64>,
        axis: usize,
        half: Vector3<f64>,
    },
}

impl Shape {
    /// The direction along which the shape is longest (tool frame, unit): a capsule's axis, a
    /// box's longest extent; any for a ball.
    pub fn long_axis(&self) -> Vector3<f64> {
        match *self {
            Shape::Capsule { a, b, .. } if (b - a).norm() > 0.0 => (b - a).normalize(),
            Shape::Box { half, .. } => {
                let k = (0..3).max_by(|&i, &j| half[i].total_cmp(&half[j])).unwrap();
                let mut v = Vector3::zeros();
                v[k] = 1.0;
                v
            }
            _ => Vector3::x(),
        }
    }

    /// The edge this shape cuts with in `separate` mode; `None` for a ball (it ablates).
    pub fn edge(&self) -> Option<Edge> {
        match *self {
            Shape::Capsule { a, b, .. } => Some(Edge::Segment(a, b)),
            Shape::Box { centre, half } => {
                let axis = (0..3).min_by(|&i, &j| half[i].total_cmp(&half[j])).unwrap();
                Some(Edge::Plane { centre, axis, half })
            }
            Shape::Sphere { .. } => None,
        }
    }
}

/// Does segment [a, b] (relative to the rectangle's centre, its frame) cross the mid-plane
/// across `axis` inside the rectangle of the other two half extents?
pub fn segment_crosses_rectangle(
    a: &Vector3<f64>,
    b: &Vector3<f64>,
    axis: usize,
    half: &Vector3<f64>,
) -> bool {
    let (da, db) = (a[axis], b[axis]);
    // one end on each side (an end exactly on the plane counts for the side below)
    if (da > 0.0) == (db > 0.0) {
        return false;
    }
    let t = da / (da - db);
    let x = a + (b - a) * t;
    (0..3).all(|d| d == axis || x[d].abs() <= half[d])
}
