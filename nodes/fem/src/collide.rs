//! Collision between the parts of a cut body, and of a body with itself (paper §3: "to detect all
//! the collisions and self-collisions … we apply the GPU-based method proposed by Faure et al.
//! (2008)", Fig. 10). The deformed surface is rasterized along the three axes into *layered depth
//! images*: every ray (pixel) keeps all the surface's crossings, sorted by depth. The surface is
//! closed and oriented outwards, so a crossing whose triangle faces against the ray enters a part
//! and one that faces along it leaves. Where a ray is inside two parts at once, or twice inside
//! one part (a fold), it runs through an *intersection volume*.
//!
//! For each pair of parts (a part with itself for a fold) the volume V and its gradient at the
//! surface vertices come from the crossings that bound those intervals: moving such a crossing
//! by δ along its ray changes V by ∓A·δ (A the pixel area), and the crossing's depth is the
//! barycentric blend of its triangle's vertices, so ∂V/∂x_v = Σ (∂V/∂depth) b_v along each axis.
//! V itself is Σ depth · ∂V/∂depth (it is homogeneous of degree one in the depths).
//!
//! Response: a pressure p = κ V / S on the intersection's surface, S = ½ Σ_v |∂V/∂x_v| its area,
//! f_v = −p ∂V/∂x_v. κ is the tool's penalty stiffness per unit area (Pa/m): p is κ times the
//! mean depth V/S, so a part pressed on another by d feels what the tool's contact gives at d.
//!
//! Two backends give the same boundary crossings: [`CpuLdi`] here, and the wgpu compute path
//! (crate `incise-gpu`) that follows the same rules: the same ray grid, a watertight edge rule
//! (an edge's function is evaluated in one canonical direction by both triangles that share it),
//! the same depth order and the same treatment of rays with too many layers or broken windings.

use nalgebra::Vector3;
use std::collections::BTreeMap;

/// Most rays of the three images together (a bound on memory: 8 M rays ≈ 100 MB of lists).
pub const MAX_RAYS: u64 = 8_000_000;

/// A ray grid offset from the box corner by an irrational fraction of a pixel, so that the ray
/// centres do not fall on the marching-cubes vertices (which sit on a half-voxel lattice).
pub const GRID_OFFSET: f64 = 0.381_966_011_250_105;

/// Layered-depth-image settings (scene `[collision]`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LdiParams {
    /// Pixel size h, m (rays are h apart; A = h²).
    pub pixel: f64,
    /// Most crossings a ray may have; a ray with more is skipped (and counted).
    pub max_layers: u32,
    /// κ, Pa/m: the pressure per metre of mean depth.
    pub stiffness: f64,
}

/// A triangle mesh and the part (connected piece of surface) of each triangle.
#[derive(Clone, Copy, Debug)]
pub struct Mesh<'a> {
    /// Vertex positions, m (world frame).
    pub positions: &'a [Vector3<f64>],
    pub triangles: &'a [[u32; 3]],
    /// Part of each triangle (see [`parts`]).
    pub part: &'a [u32],
}

impl Mesh<'_> {
    /// Box of the vertices the triangles use.
    pub fn bounds(&self) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let mut lo = Vector3::repeat(f64::INFINITY);
        let mut hi = Vector3::repeat(f64::NEG_INFINITY);
        for t in self.triangles {
            for &v in t {
                let p = self.positions[v as usize];
                lo = lo.inf(&p);
                hi = hi.sup(&p);
            }
        }
        (lo.iter().all(|c| c.is_finite()) && hi.iter().all(|c| c.is_finite())).then_some((lo, hi))
    }
}

/// A closed box [lo, hi] as 12 outward triangles on 8 vertices (corner i: x from bit 0, y from
/// bit 1, z from bit 2), vertex numbers offset by `base`.
pub fn box_mesh(
    lo: Vector3<f64>,
    hi: Vector3<f64>,
    base: u32,
) -> (Vec<Vector3<f64>>, Vec<[u32; 3]>) {
    let p: Vec<Vector3<f64>> = (0..8)
        .map(|i| {
            Vector3::new(
                if i & 1 == 0 { lo.x } else { hi.x },
                if i & 2 == 0 { lo.y } else { hi.y },
                if i & 4 == 0 { lo.z } else { hi.z },
            )
        })
        .collect();
    // faces z−, z+, y−, y+, x−, x+, counter-clockwise seen from outside
    let quads = [
        [0, 2, 3, 1],
        [4, 5, 7, 6],
        [0, 1, 5, 4],
        [2, 6, 7, 3],
        [0, 4, 6, 2],
        [1, 3, 7, 5],
    ];
    let mut t = Vec::new();
    for q in quads {
        t.push([q[0] + base, q[1] + base, q[2] + base]);
        t.push([q[0] + base, q[2] + base, q[3] + base]);
    }
    (p, t)
}

/// Connected pieces of a triangle mesh (triangles sharing a vertex), numbered in the order of
/// their first triangle: one closed surface per part.
pub fn parts(triangles: &[[u32; 3]], vertices: usize) -> Vec<u32> {
    let mut parent: Vec<u32> = (0..vertices as u32).collect();
    fn find(p: &mut [u32], mut x: u32) -> u32 {
        while p[x as usize] != x {
            p[x as usize] = p[p[x as usize] as usize];
            x = p[x as usize];
        }
        x
    }
    for t in triangles {
        for &v in &t[1..] {
            let (a, b) = (find(&mut parent, t[0]), find(&mut parent, v));
            if a != b {
                parent[a.max(b) as usize] = a.min(b);
            }
        }
    }
    let mut id: BTreeMap<u32, u32> = BTreeMap::new();
    triangles
        .iter()
        .map(|t| {
            let r = find(&mut parent, t[0]);
            let next = id.len() as u32;
            *id.entry(r).or_insert(next)
        })
        .collect()
}

/// The rays of the three images. Along axis a (with u = a+1, v = a+2 mod 3), ray (i, j) passes
/// through u = origin[u] + (i + ½) h, v = origin[v] + (j + ½) h; its depths are measured from
/// origin[a]. `counts[d]` pixels span world axis d.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RayGrid {
    pub origin: [f64; 3],
    pub pixel: f64,
    pub counts: [u32; 3],
}

impl RayGrid {
    /// The grid over the box [lo, hi], or why not (a box too large for the pixel).
    pub fn new(lo: Vector3<f64>, hi: Vector3<f64>, pixel: f64) -> Result<Self, LdiError> {
        if !(pixel > 0.0) || !pixel.is_finite() {
            return Err(LdiError::Pixel(pixel));
        }
        let mut origin = [0.0; 3];
        let mut counts = [0u32; 3];
        for d in 0..3 {
            let extent = hi[d] - lo[d];
            let n = (extent / pixel).ceil() + 2.0;
            if !(n < 1e6) {
                return Err(LdiError::BoxTooLarge {
                    extent,
                    axis: d,
                    pixel,
                });
            }
            counts[d] = n as u32;
            origin[d] = lo[d] - pixel * (1.0 - GRID_OFFSET);
        }
        let g = RayGrid {
            origin,
            pixel,
            counts,
        };
        if g.total_rays() > MAX_RAYS {
            return Err(LdiError::TooManyRays {
                rays: g.total_rays(),
                diagonal: (hi - lo).norm(),
            });
        }
        Ok(g)
    }

    /// Pixels (u, v) of the image along `axis`.
    pub fn image(&self, axis: usize) -> (u32, u32) {
        (self.counts[(axis + 1) % 3], self.counts[(axis + 2) % 3])
    }

    pub fn rays(&self, axis: usize) -> u64 {
        let (nu, nv) = self.image(axis);
        nu as u64 * nv as u64
    }

    pub fn total_rays(&self) -> u64 {
        (0..3).map(|a| self.rays(a)).sum()
    }

    /// A world point in the image along `axis`: (pixel x, pixel y, depth) — ray (i, j) is at
    /// x = i, y = j.
    pub fn project(&self, axis: usize, p: &Vector3<f64>) -> [f64; 3] {
        let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
        [
            (p[u] - self.origin[u]) / self.pixel - 0.5,
            (p[v] - self.origin[v]) / self.pixel - 0.5,
            p[axis] - self.origin[axis],
        ]
    }
}

/// A crossing that bounds an intersection interval on its ray.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Boundary {
    pub axis: u32,
    /// Ray index in its image (i + nu·j).
    pub ray: u32,
    /// Position of the crossing in its ray's depth order.
    pub layer: u32,
    pub triangle: u32,
    /// The pair of parts (a ≤ b; a = b for a fold of one part).
    pub parts: [u32; 2],
    /// Barycentric weights of the triangle's first two vertices (the third is 1 − b0 − b1).
    pub bary: [f64; 2],
    /// Depth from the grid origin along the axis, m.
    pub depth: f64,
    /// ∂V/∂depth, m² (± the pixel area).
    pub dv: f64,
}

/// What a backend finds.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Intersections {
    pub boundaries: Vec<Boundary>,
    /// All crossings rasterized (three images).
    pub fragments: u64,
    /// Rays skipped for having more than `max_layers` crossings.
    pub rays_overflowed: u64,
    /// Rays skipped because their windings do not close (a crossing lost at a vertex).
    pub rays_broken: u64,
}

/// A layered-depth-image backend: the CPU one here, a wgpu one in `incise-gpu`.
pub trait LdiBackend: Send {
    /// What computes (e.g. "cpu", or the adapter's name).
    fn name(&self) -> String;
    fn intersect(
        &mut self,
        mesh: &Mesh,
        grid: &RayGrid,
        max_layers: u32,
    ) -> Result<Intersections, LdiError>;
}

/// Why a detection could not run.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum LdiError {
    #[error("pixel {0} m: expected a finite size > 0")]
    Pixel(f64),
    #[error("a box of {extent} m along axis {axis} is over a million pixels of {pixel} m")]
    BoxTooLarge {
        extent: f64,
        axis: usize,
        pixel: f64,
    },
    #[error(
        "{rays} rays over the box ({diagonal} m); the most is {MAX_RAYS}: raise the pixel size"
    )]
    TooManyRays { rays: u64, diagonal: f64 },
    /// Over a backend's own limit (the GPU path's layers per ray, triangles per dispatch).
    #[error("{0}")]
    Limit(String),
    /// The device failed (wgpu's message).
    #[error("{0}")]
    Device(String),
}

/// One crossing of a ray (what both backends sort).
#[derive(Clone, Copy, Debug)]
struct Crossing {
    ray: u32,
    depth: f64,
    /// +1 entering, −1 leaving.
    sign: i32,
    triangle: u32,
    bary: [f64; 2],
}

/// The canonical edge function of directed edge a → b at p (pixel coordinates), evaluated from
/// the lower-numbered vertex so that both triangles of an edge compute the same number.
#[inline]
fn edge(ia: u32, pa: [f64; 3], ib: u32, pb: [f64; 3], p: [f64; 2]) -> f64 {
    let f =
        |a: [f64; 3], b: [f64; 3]| (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]);
    if ia < ib {
        f(pa, pb)
    } else {
        -f(pb, pa)
    }
}

/// Crossings of one triangle with the rays of one image (pixel centres inside its projection;
/// on an edge, the triangle on the canonical positive side takes it).
fn rasterize(
    grid: &RayGrid,
    axis: usize,
    t: [u32; 3],
    q: [[f64; 3]; 3],
    out: &mut impl FnMut(Crossing),
) {
    let area2 =
        (q[1][0] - q[0][0]) * (q[2][1] - q[0][1]) - (q[1][1] - q[0][1]) * (q[2][0] - q[0][0]);
    if area2 == 0.0 || !area2.is_finite() {
        return; // seen edge-on: its neighbours carry the crossings
    }
    let (nu, nv) = grid.image(axis);
    let lo_x = q
        .iter()
        .map(|p| p[0])
        .fold(f64::INFINITY, f64::min)
        .ceil()
        .max(0.0);
    let hi_x = q
        .iter()
        .map(|p| p[0])
        .fold(f64::NEG_INFINITY, f64::max)
        .floor()
        .min(nu as f64 - 1.0);
    let lo_y = q
        .iter()
        .map(|p| p[1])
        .fold(f64::INFINITY, f64::min)
        .ceil()
        .max(0.0);
    let hi_y = q
        .iter()
        .map(|p| p[1])
        .fold(f64::NEG_INFINITY, f64::max)
        .floor()
        .min(nv as f64 - 1.0);
    if lo_x > hi_x || lo_y > hi_y {
        return;
    }
    let s = area2.signum();
    // edge k is opposite vertex k: w_k from edge (k+1 → k+2)
    let tie: [bool; 3] = std::array::from_fn(|k| {
        let (a, b) = ((k + 1) % 3, (k + 2) % 3);
        // canonical side of the third vertex: + if the directed edge is canonical, times area sign
        (t[a] < t[b]) == (area2 > 0.0)
    });
    for y in lo_y as u32..=hi_y as u32 {
        for x in lo_x as u32..=hi_x as u32 {
            let p = [x as f64, y as f64];
            let mut w = [0.0; 3];
            let mut inside = true;
            for k in 0..3 {
                let (a, b) = ((k + 1) % 3, (k + 2) % 3);
                w[k] = edge(t[a], q[a], t[b], q[b], p);
                inside &= w[k] * s > 0.0 || (w[k] == 0.0 && tie[k]);
            }
            if !inside {
                continue;
            }
            let sum = w[0] + w[1] + w[2];
            let b = [w[0] / sum, w[1] / sum, w[2] / sum];
            out(Crossing {
                ray: x + nu * y,
                depth: b[0] * q[0][2] + b[1] * q[1][2] + b[2] * q[2][2],
                // the triangle faces +axis (area2 > 0): the ray leaves
                sign: if area2 > 0.0 { -1 } else { 1 },
                triangle: 0,
                bary: [b[0], b[1]],
            });
        }
    }
}

/// Depth order of a ray's crossings: by depth, leaving before entering at the same depth (parts
/// that touch do not overlap), then by triangle.
fn order(a: &Crossing, b: &Crossing) -> std::cmp::Ordering {
    a.ray
        .cmp(&b.ray)
        .then(a.depth.total_cmp(&b.depth))
        .then(a.sign.cmp(&b.sign))
        .then(a.triangle.cmp(&b.triangle))
}

/// Sweep one ray's sorted crossings: the boundaries of its intersection intervals, or why it is
/// skipped. `part_of(c)` is the part of crossing c. Shared by both backends' rules.
fn sweep(
    axis: u32,
    area: f64,
    ray: &[Crossing],
    part: &[u32],
    max_layers: u32,
    out: &mut Vec<Boundary>,
    st: &mut Intersections,
) {
    if ray.len() > max_layers as usize {
        st.rays_overflowed += 1;
        return;
    }
    // windings per part met on this ray; first check that they close
    let mut w: Vec<(u32, i32)> = Vec::with_capacity(ray.len());
    let slot = |w: &mut Vec<(u32, i32)>, p: u32| -> usize {
        match w.iter().position(|e| e.0 == p) {
            Some(i) => i,
            None => {
                w.push((p, 0));
                w.len() - 1
            }
        }
    };
    for c in ray {
        let i = slot(&mut w, part[c.triangle as usize]);
        w[i].1 += c.sign;
        if w[i].1 < 0 {
            st.rays_broken += 1;
            return;
        }
    }
    if w.iter().any(|e| e.1 != 0) {
        st.rays_broken += 1;
        return;
    }
    for (layer, c) in ray.iter().enumerate() {
        let pc = part[c.triangle as usize];
        let i = slot(&mut w, pc);
        let before = w[i].1;
        let after = before + c.sign;
        let mut emit = |q: u32, ib: bool, ia: bool| {
            if ib != ia {
                out.push(Boundary {
                    axis,
                    ray: c.ray,
                    layer: layer as u32,
                    triangle: c.triangle,
                    parts: [pc.min(q), pc.max(q)],
                    bary: c.bary,
                    depth: c.depth,
                    dv: if ib { area } else { -area },
                });
            }
        };
        for &(q, wq) in w.iter() {
            if q != pc && wq >= 1 {
                emit(q, before >= 1, after >= 1);
            }
        }
        emit(pc, before >= 2, after >= 2);
        w[i].1 = after;
    }
}

/// The CPU backend (f64).
#[derive(Default)]
pub struct CpuLdi {
    crossings: Vec<Crossing>,
    /// Vertices in the current image's pixel coordinates (projected once, not per triangle).
    projected: Vec<[f64; 3]>,
}

impl LdiBackend for CpuLdi {
    fn name(&self) -> String {
        "cpu".into()
    }

    fn intersect(
        &mut self,
        mesh: &Mesh,
        grid: &RayGrid,
        max_layers: u32,
    ) -> Result<Intersections, LdiError> {
        let mut st = Intersections::default();
        let area = grid.pixel * grid.pixel;
        for axis in 0..3 {
            let crossings = &mut self.crossings;
            crossings.clear();
            self.projected.clear();
            self.projected
                .extend(mesh.positions.iter().map(|p| grid.project(axis, p)));
            for (ti, t) in mesh.triangles.iter().enumerate() {
                let q = t.map(|v| self.projected[v as usize]);
                rasterize(grid, axis, *t, q, &mut |mut c: Crossing| {
                    c.triangle = ti as u32;
                    crossings.push(c);
                });
            }
            st.fragments += crossings.len() as u64;
            crossings.sort_unstable_by(order);
            let mut out = Vec::new();
            for ray in crossings.chunk_by(|a, b| a.ray == b.ray) {
                sweep(
                    axis as u32,
                    area,
                    ray,
                    mesh.part,
                    max_layers,
                    &mut out,
                    &mut st,
                );
            }
            st.boundaries.extend(out);
        }
        Ok(st)
    }
}

/// The contact between two parts (or a fold of one).
#[derive(Clone, Debug, PartialEq)]
pub struct PartContact {
    /// a ≤ b; a = b: the part with itself.
    pub parts: [u32; 2],
    /// Intersection volume, m³ (mean of the three images).
    pub volume: f64,
    /// The volume each image measures, m³.
    pub volume_by_axis: [f64; 3],
    /// S = ½ Σ |∂V/∂x_v|, m².
    pub area: f64,
    /// κ V / S, Pa.
    pub pressure: f64,
    /// ∂V/∂x_v per vertex (sorted by vertex), m².
    pub gradient: Vec<(u32, Vector3<f64>)>,
}

impl PartContact {
    /// Force on each vertex, N: −p ∂V/∂x_v.
    pub fn forces(&self) -> impl Iterator<Item = (u32, Vector3<f64>)> + '_ {
        self.gradient.iter().map(|(v, g)| (*v, -g * self.pressure))
    }
}

/// Volumes, gradients and pressures of every pair, from a backend's boundaries (sorted first,
/// so that the sums do not depend on the order a backend found them in). Pairs under a
/// millionth of a pixel cube are rounding (faces that touch), not contact.
pub fn contacts(
    mesh: &Mesh,
    found: &mut Intersections,
    grid: &RayGrid,
    stiffness: f64,
) -> Vec<PartContact> {
    let min_volume = 1e-6 * grid.pixel.powi(3);
    found.boundaries.sort_unstable_by(|a, b| {
        (a.parts, a.axis, a.ray, a.layer).cmp(&(b.parts, b.axis, b.ray, b.layer))
    });
    let mut out = Vec::new();
    for group in found.boundaries.chunk_by(|a, b| a.parts == b.parts) {
        let mut by_axis = [0.0; 3];
        let mut grad: BTreeMap<u32, Vector3<f64>> = BTreeMap::new();
        for b in group {
            let a = b.axis as usize;
            by_axis[a] += b.depth * b.dv;
            let t = mesh.triangles[b.triangle as usize];
            let w = [b.bary[0], b.bary[1], 1.0 - b.bary[0] - b.bary[1]];
            for k in 0..3 {
                grad.entry(t[k]).or_insert_with(Vector3::zeros)[a] += b.dv * w[k];
            }
        }
        let volume = (by_axis[0] + by_axis[1] + by_axis[2]) / 3.0;
        let area = 0.5 * grad.values().map(|g| g.norm()).sum::<f64>();
        if !(volume > min_volume) || !(area > 0.0) {
            continue;
        }
        out.push(PartContact {
            parts: group[0].parts,
            volume,
            volume_by_axis: by_axis,
            area,
            pressure: stiffness * volume / area,
            gradient: grad.into_iter().collect(),
        });
    }
    out
}

/// One detection: the ray grid over the mesh's box, the backend's crossings, the contacts. An
/// empty mesh finds nothing.
pub fn detect(
    backend: &mut dyn LdiBackend,
    mesh: &Mesh,
    params: &LdiParams,
) -> Result<(Intersections, Vec<PartContact>), LdiError> {
    let Some((lo, hi)) = mesh.bounds() else {
        return Ok((Intersections::default(), Vec::new()));
    };
    let grid = RayGrid::new(lo, hi, params.pixel)?;
    let mut found = backend.intersect(mesh, &grid, params.max_layers)?;
    let c = contacts(mesh, &mut found, &grid, params.stiffness);
    Ok((found, c))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_ray_grid_that_cannot_be_says_why() {
        let (lo, hi) = (Vector3::zeros(), Vector3::repeat(0.1));
        assert_eq!(RayGrid::new(lo, hi, 0.0).unwrap_err(), LdiError::Pixel(0.0));
        assert!(matches!(
            RayGrid::new(lo, hi, f64::NAN).unwrap_err(),
            LdiError::Pixel(p) if p.is_nan()
        ));
        let e = RayGrid::new(lo, Vector3::new(1e4, 0.1, 0.1), 1e-3).unwrap_err();
        assert!(matches!(e, LdiError::BoxTooLarge { axis: 0, .. }), "{e}");
        let e = RayGrid::new(lo, Vector3::repeat(10.0), 1e-3).unwrap_err();
        assert!(matches!(e, LdiError::TooManyRays { .. }), "{e}");
        assert!(e.to_string().contains("raise the pixel size"), "{e}");
    }

    fn cube(lo: Vector3<f64>, hi: Vector3<f64>, base: u32) -> (Vec<Vector3<f64>>, Vec<[u32; 3]>) {
        box_mesh(lo, hi, base)
    }

    fn two_cubes(shift: f64) -> (Vec<Vector3<f64>>, Vec<[u32; 3]>) {
        let (mut p, mut t) = cube(Vector3::zeros(), Vector3::new(1.0, 1.0, 1.0), 0);
        let (p2, t2) = cube(
            Vector3::new(shift, 0.2, 0.1),
            Vector3::new(shift + 1.0, 0.9, 0.8),
            8,
        );
        p.extend(p2);
        t.extend(t2);
        (p, t)
    }

    fn run(p: &[Vector3<f64>], t: &[[u32; 3]], h: f64) -> Vec<PartContact> {
        let part = parts(t, p.len());
        let mesh = Mesh {
            positions: p,
            triangles: t,
            part: &part,
        };
        let params = LdiParams {
            pixel: h,
            max_layers: 32,
            stiffness: 1.0,
        };
        let (found, c) = detect(&mut CpuLdi::default(), &mesh, &params).unwrap();
        assert_eq!((found.rays_broken, found.rays_overflowed), (0, 0));
        c
    }

    #[test]
    fn the_cube_is_outward_and_closed() {
        let (p, t) = cube(Vector3::zeros(), Vector3::new(1.0, 2.0, 3.0), 0);
        let vol: f64 = t
            .iter()
            .map(|t| p[t[0] as usize].dot(&p[t[1] as usize].cross(&p[t[2] as usize])) / 6.0)
            .sum();
        assert!((vol - 6.0).abs() < 1e-12);
        assert_eq!(parts(&t, 8), vec![0; 12]);
    }

    #[test]
    fn two_overlapping_boxes_give_their_overlap_and_its_gradient() {
        let shift = 0.7;
        let (p, t) = two_cubes(shift);
        let c = run(&p, &t, 0.01);
        assert_eq!(c.len(), 1, "{c:?}");
        let c = &c[0];
        assert_eq!(c.parts, [0, 1]);
        // overlap box: x 0.7..1, y 0.2..0.9, z 0.1..0.8
        let exact = 0.3 * 0.7 * 0.7;
        for v in c.volume_by_axis {
            assert!((v - exact).abs() < 0.02 * exact, "{v} vs {exact}");
        }
        // moving the second box by +x shrinks the overlap at the rate of its face area 0.7·0.7
        let dx: f64 = c
            .gradient
            .iter()
            .filter(|(v, _)| *v >= 8)
            .map(|(_, g)| g.x)
            .sum();
        assert!((dx + 0.49).abs() < 0.02, "{dx}");
        // translation invariance: the gradients of both boxes cancel
        let total: Vector3<f64> = c.gradient.iter().map(|(_, g)| g).sum();
        assert!(total.norm() < 1e-9, "{total}");
        // the area is that of the overlap's faces that lie on the two boxes' surfaces
        assert!(c.area > 0.0 && c.pressure > 0.0);
    }

    #[test]
    fn apart_or_touching_boxes_do_not_collide() {
        for shift in [1.0, 1.3] {
            assert!(run(&two_cubes(shift).0, &two_cubes(shift).1, 0.01).is_empty());
        }
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let (p, t) = two_cubes(0.6);
        let h = 0.005;
        let c = run(&p, &t, h);
        let g: BTreeMap<u32, Vector3<f64>> = c[0].gradient.iter().cloned().collect();
        // move one corner of the second box (vertex 8 + 1: hi.x, lo.y, lo.z) along x
        let v = 9u32;
        let eps = 0.05;
        let vol = |dx: f64| {
            let mut q = p.clone();
            q[v as usize].x += dx;
            run(&q, &t, h)[0].volume
        };
        let fd = (vol(eps) - vol(-eps)) / (2.0 * eps);
        let an = g.get(&v).map(|g| g.x).unwrap_or(0.0);
        assert!(
            (fd - an).abs() < 0.01 + 0.05 * fd.abs(),
            "fd {fd} analytic {an}"
        );
    }

    #[test]
    fn a_fold_is_the_part_with_itself() {
        // two overlapping closed boxes counted as one part: inside both the winding is 2
        let (p, t) = two_cubes(0.5);
        let part = vec![0u32; t.len()];
        let mesh = Mesh {
            positions: &p,
            triangles: &t,
            part: &part,
        };
        let (lo, hi) = mesh.bounds().unwrap();
        let grid = RayGrid::new(lo, hi, 0.01).unwrap();
        let mut found = CpuLdi::default().intersect(&mesh, &grid, 32).unwrap();
        let c = contacts(&mesh, &mut found, &grid, 1.0);
        assert_eq!(c.len(), 1);
        assert_eq!(c[0].parts, [0, 0]);
        let exact = 0.5 * 0.7 * 0.7;
        assert!((c[0].volume - exact).abs() < 0.02 * exact);
    }

    #[test]
    fn rays_over_the_layer_limit_are_counted_not_used() {
        let (p, t) = two_cubes(0.7);
        let part = parts(&t, p.len());
        let mesh = Mesh {
            positions: &p,
            triangles: &t,
            part: &part,
        };
        let (lo, hi) = mesh.bounds().unwrap();
        let grid = RayGrid::new(lo, hi, 0.05).unwrap();
        let found = CpuLdi::default().intersect(&mesh, &grid, 3).unwrap();
        assert!(found.rays_overflowed > 0 && found.boundaries.is_empty());
        assert!(RayGrid::new(lo, hi * 1e4, 1e-4).is_err());
        assert!(RayGrid::new(lo, hi, 0.0).is_err());
    }
}
