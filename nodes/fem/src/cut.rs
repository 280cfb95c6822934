//! Cutting by voxel removal (paper §3.2–3.3): the voxels inside a tool's cutting shape found by
//! propagation from the surface it reaches (Fig. 9b), their removal from the branched grid
//! (eq. (5): each voxel's contribution subtracted, cells split where they fall apart) and the
//! local re-extraction of the surface.

use crate::grid::NONE;
use crate::tissue::Tissue;
use crate::tool::{Pose, Shape};
use crate::volume::{face_neighbours, linear};
use std::time::Instant;

/// What one removal did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CutApplied {
    /// Fine voxels removed.
    pub removed: usize,
    /// Elements or nodes came or went (node numbers changed).
    pub topology_changed: bool,
    /// Seconds of the branched-grid update and of the surface's re-extraction.
    pub grid_update: f64,
    pub remesh: f64,
}

impl Tissue {
    /// Remove fine voxels as a cut does (grid update, state transfer, local remeshing), e.g. a
    /// cut planned ahead; returns whether the topology changed.
    pub fn remove_voxels(&mut self, voxels: &[u32]) -> bool {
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
        if cut.is_empty() {
            return false;
        }
        let changed = self.apply_cut(&cut).topology_changed;
        self.surface
            .deform(&self.sim.x, &self.sim.fixed, &self.sim.frame);
        changed
    }

    /// Remove (sorted, non-empty) voxels: branched-grid update, then the local re-extraction of
    /// the surface.
    pub(crate) fn apply_cut(&mut self, cut: &[u32]) -> CutApplied {
        let t0 = Instant::now();
        let upd = self.sim.remove_voxels(cut);
        self.removed_voxels += upd.removed_voxels;
        let t1 = Instant::now();
        self.surface.update_removed(&self.sim.grid, cut);
        if upd.topology_changed {
            // node numbers changed: re-point the embedding of every vertex
            self.surface.refresh_nodes(&self.sim.grid);
        }
        let t2 = Instant::now();
        CutApplied {
            removed: upd.removed_voxels,
            topology_changed: upd.topology_changed,
            grid_update: (t1 - t0).as_secs_f64(),
            remesh: (t2 - t1).as_secs_f64(),
        }
    }

    /// The voxels every tool's cutting shape swept since the last step (sorted, once each): what
    /// this step cuts. The shape's motion from its last pose is sampled finely enough that no
    /// voxel centre it passed over is skipped ([`sweep`]): a blade moving faster than its own
    /// width per step leaves no uncut bridge. A held-out tool cuts nothing and starts afresh.
    pub(crate) fn propagate(&mut self) -> Vec<u32> {
        let mut cut = Vec::new();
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
            let candidates = std::mem::take(&mut self.tools[i].candidates);
            cut.extend(self.voxels_inside(&shape, &pose, &candidates));
            self.tools[i].candidates = candidates;
            let Some(from) = from else {
                continue;
            };
            let samples = sweep(&shape, &from, &pose);
            if samples.len() > 1 {
                let reach =
                    shape.bound() + 2.0 * self.sim.grid.voxel.iter().cloned().fold(0.0, f64::max);
                // the end pose is done above
                for p in &samples[..samples.len() - 1] {
                    let near = self.candidates(&boxes, &p.position, reach);
                    cut.extend(self.voxels_inside(&shape, p, &near));
                }
            }
        }
        self.boxes = boxes;
        cut.sort_unstable();
        cut.dedup();
        cut
    }

    /// Voxels whose deformed centres are inside `shape` at `pose`, by propagation from the
    /// surface vertices (`candidates`) the shape reaches (paper Fig. 9b) — never a scan of the
    /// volume. What the cutting shape removes, and what the jaws grasp.
    pub(crate) fn voxels_inside(
        &mut self,
        shape: &Shape,
        pose: &Pose,
        candidates: &[u32],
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
        let bound = shape.bound() + grid.voxel.iter().cloned().fold(0.0, f64::max) * 2.0;
        let inside = |g: usize| -> bool {
            let c = self.voxel_centre_world(g);
            (c - pose.position).norm() <= bound && shape.distance(&pose.to_local(&c)).0 < 0.0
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
            if shape
                .distance(&pose.to_local(&self.surface.positions[v as usize]))
                .0
                > 2.0 * near
            {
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
    let moved = (to.position - from.position).norm();
    let turned = from.rotation.angle_to(&to.rotation) * shape.bound();
    let travel = moved + turned;
    if travel > MAX_SWEEP_M || !travel.is_finite() {
        return vec![*to];
    }
    let spacing = shape.thinnest() / 4.0;
    let n = ((travel / spacing).ceil() as usize).clamp(1, MAX_SWEEP_SAMPLES);
    (1..=n)
        .map(|k| from.lerp(to, k as f64 / n as f64))
        .collect()
}

/// A cutting shape that moved farther than this in one step jumped (m).
pub const MAX_SWEEP_M: f64 = 0.2;
/// The most samples of one step's sweep.
pub const MAX_SWEEP_SAMPLES: usize = 512;
