//! The Dynamic Branched Grid (paper §2.1, Fig. 3, Fig. 5).
//!
//! Level-L cells are blocks of 2^L × 2^L × 2^L fine voxels. Inside each cell, one *element* is
//! created per connected component of its non-empty voxels (6-connectivity restricted to the
//! cell); elements of one cell are *superimposed*: same extent, different material. Element corners
//! become shared *nodes* by union-find: two elements in face-adjacent cells share the four corners
//! of their common face only where a voxel of one touches a voxel of the other across that face.
//! Edge- and corner-neighbours connect only through such face chains, exactly as the fine voxels do.
//! An element's stiffness and mass come from its voxels by direct condensation (paper §2.2).

use crate::condense::{self, CellVoxel, Condensed, FineMatrices};
use crate::morton;
use crate::volume::{face_neighbours, LabelVolume};
use rustc_hash::{FxHashMap, FxHashSet};
use std::collections::BTreeMap;
use std::sync::Arc;

pub const NONE: u32 = u32::MAX;

/// A tissue material (SI units).
#[derive(Clone, Debug, PartialEq)]
pub struct Material {
    pub name: String,
    /// Young's modulus E, Pa.
    pub young_modulus: f64,
    /// Poisson ratio ν, in (−1, 0.5).
    pub poisson_ratio: f64,
    /// Density ρ, kg/m³.
    pub density: f64,
}

impl Material {
    /// Soft tissue when nothing else is known (E = 5 kPa, ν = 0.45, ρ = 1000 kg/m³).
    pub fn default_tissue() -> Self {
        Self {
            name: "default".into(),
            young_modulus: 5e3,
            poisson_ratio: 0.45,
            density: 1000.0,
        }
    }
}

/// Label → material. Labels not listed get `list[default]`; label 0 is always empty.
#[derive(Clone, Debug)]
pub struct Materials {
    pub list: Vec<Material>,
    pub by_label: BTreeMap<u32, u16>,
    pub default: u16,
}

impl Materials {
    pub fn uniform(m: Material) -> Self {
        Self {
            list: vec![m],
            by_label: BTreeMap::new(),
            default: 0,
        }
    }
    #[inline]
    pub fn of_label(&self, label: u32) -> u16 {
        *self.by_label.get(&label).unwrap_or(&self.default)
    }
}

/// One coarse finite element.
#[derive(Clone, Debug)]
pub struct Element {
    /// Cell coordinates at level L (the coarse cell it lies in).
    pub cell: [u32; 3],
    /// Its own level: L, or less in a cell refined where a cut passed (its extent is 2^level
    /// voxels on each axis).
    pub level: u32,
    /// Lower corner, in voxels (the fine lattice).
    pub origin: [u32; 3],
    /// Global node of each corner (corner order of [`crate::hex::corner`]).
    pub nodes: [u32; 8],
    /// Fine voxels (linear indices into the volume) of this element's material component.
    pub voxels: Vec<u32>,
    /// Condensed K and M; shared between full homogeneous elements of one material.
    pub matrices: Arc<Condensed>,
}

/// The branched grid over a label volume.
#[derive(Clone, Debug)]
pub struct BranchedGrid {
    pub levels: u32,
    /// Fine grid dimensions.
    pub dims: [usize; 3],
    /// Fine voxel size (m).
    pub voxel: [f64; 3],
    /// Cell grid dimensions (ceil(dims / 2^L)).
    pub cell_dims: [usize; 3],
    /// Element (cell) size (m).
    pub cell_size: [f64; 3],
    pub elements: Vec<Element>,
    /// Lattice position of each node, in voxels (the fine lattice: a node of a level-l element
    /// lies on multiples of 2^l).
    pub node_corner: Vec<[u32; 3]>,
    /// Element of each fine voxel, or [`NONE`].
    pub voxel_element: Vec<u32>,
    /// Material index of each fine voxel (meaningless where empty).
    pub voxel_material: Vec<u16>,
    /// Elements of each non-empty cell.
    pub cells: FxHashMap<usize, Vec<u32>>,
    pub materials: Materials,
    /// Fine (level-0) K₀, M₀ per material.
    pub fine: Vec<FineMatrices>,
    /// Severed faces between fine voxels ([`face_key`]): a cut in `separate` mode. Voxels joined
    /// by a severed face are not connected — components and node sharing follow the faces that
    /// remain, exactly as if the material were absent there, but no voxel is lost.
    pub severed: FxHashSet<u64>,
    /// Coarse cells refined where a cut passed (cell indices), their elements at level
    /// `refine_to` ([`BranchedGrid::refine_cells`]).
    pub refined: std::collections::BTreeSet<usize>,
    /// The level refined cells are refined to (L: no refinement).
    pub refine_to: u32,
    /// Hanging nodes: a refined element's node on a coarse neighbour's face, constrained to it —
    /// x = Σ w·x over the face's four corner nodes (weights bilinear, sum 1).
    pub hanging: BTreeMap<u32, [(u32, f64); 4]>,
}

/// Key of the face between voxel `g` and its neighbour `g + e_d` (the lower voxel names it).
#[inline]
pub fn face_key(g: usize, d: usize) -> u64 {
    g as u64 * 3 + d as u64
}

/// The face between two face-adjacent voxels (linear indices, `dims` of the volume): its key.
#[inline]
pub fn face_between(a: usize, b: usize, dims: [usize; 3]) -> u64 {
    let (lo, hi) = if a < b { (a, b) } else { (b, a) };
    let step = hi - lo;
    let d = if step == 1 {
        0
    } else if step == dims[0] {
        1
    } else {
        debug_assert_eq!(step, dims[0] * dims[1]);
        2
    };
    face_key(lo, d)
}

/// The nodes of the grid: the corners of elements that share a face across a cell boundary
/// are one node (union-find over 8 corners per element); each element's `nodes` renumbered to
/// them, and each node's lattice corner.
fn share_nodes(
    vol: &LabelVolume,
    s: usize,
    voxel_element: &[u32],
    severed: &FxHashSet<u64>,
    elements: &mut [Element],
) -> Vec<[u32; 3]> {
    let dims = vol.dims;
    let mut uf = UnionFind::new(8 * elements.len());
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                let a = vol.index(i, j, k);
                let ea = voxel_element[a];
                if ea == NONE {
                    continue;
                }
                let p = [i, j, k];
                for d in 0..3 {
                    if (p[d] + 1) % s != 0 || p[d] + 1 >= dims[d] {
                        continue;
                    }
                    if !severed.is_empty() && severed.contains(&face_key(a, d)) {
                        continue;
                    }
                    let mut q = p;
                    q[d] += 1;
                    let eb = voxel_element[vol.index(q[0], q[1], q[2])];
                    if eb == NONE {
                        continue;
                    }
                    for c in 0..8usize {
                        if (c >> d) & 1 == 1 {
                            uf.union(8 * ea as usize + c, 8 * eb as usize + (c & !(1 << d)));
                        }
                    }
                }
            }
        }
    }
    let mut compact = FxHashMap::default();
    let mut node_corner = Vec::new();
    for (e, el) in elements.iter_mut().enumerate() {
        for a in 0..8 {
            let root = uf.find(8 * e + a);
            let id = *compact.entry(root).or_insert_with(|| {
                node_corner.push(el.corner(a));
                (node_corner.len() - 1) as u32
            });
            el.nodes[a] = id;
        }
    }
    node_corner
}

impl BranchedGrid {
    /// Build the grid. `progress(done, total)` is called as cells are processed.
    pub fn build(
        vol: &LabelVolume,
        levels: u32,
        materials: &Materials,
        progress: &mut dyn FnMut(usize, usize),
    ) -> Self {
        Self::build_severed(vol, levels, materials, FxHashSet::default(), progress)
    }

    /// Build the grid of a volume some of whose faces are severed (a fresh build of a cut body:
    /// what the local updates of [`BranchedGrid::sever_faces`] must equal).
    pub fn build_severed(
        vol: &LabelVolume,
        levels: u32,
        materials: &Materials,
        severed: FxHashSet<u64>,
        progress: &mut dyn FnMut(usize, usize),
    ) -> Self {
        let s = 1usize << levels;
        let dims = vol.dims;
        let cell_dims = [
            dims[0].div_ceil(s),
            dims[1].div_ceil(s),
            dims[2].div_ceil(s),
        ];
        let fine: Vec<FineMatrices> = materials
            .list
            .iter()
            .map(|m| FineMatrices::new(vol.spacing, m.young_modulus, m.poisson_ratio, m.density))
            .collect();
        let voxel_material: Vec<u16> = vol.labels.iter().map(|&l| materials.of_label(l)).collect();
        let mut voxel_element = vec![NONE; vol.labels.len()];
        let mut elements: Vec<Element> = Vec::new();
        let mut cells: FxHashMap<usize, Vec<u32>> = FxHashMap::default();
        let total = cell_dims[0] * cell_dims[1] * cell_dims[2];
        // per-cell scratch, clipped to the volume so that many levels over a small volume stay small
        let ext = [s.min(dims[0]), s.min(dims[1]), s.min(dims[2])];
        let mut local = vec![NONE; ext[0] * ext[1] * ext[2]];
        let mut stack = Vec::new();
        let mut done = 0;
        // 1. components per cell (flood fill, 6-connectivity restricted to the cell)
        for cz in 0..cell_dims[2] {
            for cy in 0..cell_dims[1] {
                for cx in 0..cell_dims[0] {
                    let c = [cx, cy, cz];
                    let lo = [cx * s, cy * s, cz * s];
                    let hi = [
                        (lo[0] + s).min(dims[0]),
                        (lo[1] + s).min(dims[1]),
                        (lo[2] + s).min(dims[2]),
                    ];
                    local.fill(NONE);
                    let lidx = |p: [usize; 3]| {
                        (p[0] - lo[0]) + ext[0] * ((p[1] - lo[1]) + ext[1] * (p[2] - lo[2]))
                    };
                    let mut cell_elems = Vec::new();
                    for k in lo[2]..hi[2] {
                        for j in lo[1]..hi[1] {
                            for i in lo[0]..hi[0] {
                                let g = vol.index(i, j, k);
                                if vol.labels[g] == 0 || local[lidx([i, j, k])] != NONE {
                                    continue;
                                }
                                let e = elements.len() as u32;
                                let mut voxels = Vec::new();
                                local[lidx([i, j, k])] = e;
                                stack.push([i, j, k]);
                                while let Some(p) = stack.pop() {
                                    let gp = vol.index(p[0], p[1], p[2]);
                                    voxels.push(gp as u32);
                                    voxel_element[gp] = e;
                                    // 6-neighbours restricted to the cell, across faces that
                                    // are not severed
                                    for n in face_neighbours(p, dims) {
                                        if (0..3).any(|d| n[d] < lo[d] || n[d] >= hi[d]) {
                                            continue;
                                        }
                                        if !severed.is_empty()
                                            && severed.contains(&face_between(
                                                gp,
                                                vol.index(n[0], n[1], n[2]),
                                                dims,
                                            ))
                                        {
                                            continue;
                                        }
                                        if vol.labels[vol.index(n[0], n[1], n[2])] != 0
                                            && local[lidx(n)] == NONE
                                        {
                                            local[lidx(n)] = e;
                                            stack.push(n);
                                        }
                                    }
                                }
                                voxels.sort_unstable();
                                elements.push(Element {
                                    cell: [c[0] as u32, c[1] as u32, c[2] as u32],
                                    level: levels,
                                    origin: [lo[0] as u32, lo[1] as u32, lo[2] as u32],
                                    nodes: std::array::from_fn(|a| 8 * e + a as u32),
                                    voxels,
                                    matrices: Arc::new(Condensed::zero()),
                                });
                                cell_elems.push(e);
                            }
                        }
                    }
                    if !cell_elems.is_empty() {
                        cells.insert(cell_index(c, cell_dims), cell_elems);
                    }
                    done += 1;
                }
            }
            progress(done / 2, total);
        }
        // 2. nodes: union the corners of face-connected elements
        let node_corner = share_nodes(vol, s, &voxel_element, &severed, &mut elements);
        let mut grid = BranchedGrid {
            levels,
            dims,
            voxel: vol.spacing,
            cell_dims,
            cell_size: [
                vol.spacing[0] * s as f64,
                vol.spacing[1] * s as f64,
                vol.spacing[2] * s as f64,
            ],
            elements,
            node_corner,
            voxel_element,
            voxel_material,
            cells,
            materials: materials.clone(),
            fine,
            severed,
            refined: Default::default(),
            refine_to: levels,
            hanging: BTreeMap::new(),
        };
        // 3. condensation (direct), sharing matrices of full homogeneous cells; the elements
        // are independent, so every CPU this process may use takes a share (a build is not
        // on the real-time path: `incise fem --cpus` still bounds it)
        let mut shared: FxHashMap<u16, Arc<Condensed>> = FxHashMap::default();
        let n = grid.elements.len();
        let mut own = Vec::new();
        for e in 0..n {
            match grid.shared_matrices(e, &mut shared) {
                Some(m) => grid.elements[e].matrices = m,
                None => own.push(e),
            }
        }
        let threads = std::thread::available_parallelism()
            .map_or(1, |t| t.get())
            .clamp(1, own.len().div_ceil(64).max(1));
        let chunk = own.len().div_ceil(threads).max(1);
        let condensed: Vec<Vec<Arc<Condensed>>> = std::thread::scope(|scope| {
            let grid = &grid;
            let workers: Vec<_> = own
                .chunks(chunk)
                .map(|part| {
                    scope.spawn(move || {
                        part.iter()
                            .map(|&e| {
                                let mut cv = grid.cell_voxels(e);
                                let level = grid.elements[e].level;
                                Arc::new(condense::element(&mut cv, level, &grid.fine))
                            })
                            .collect()
                    })
                })
                .collect();
            workers
                .into_iter()
                .map(|w| w.join().expect("a condensation thread panicked"))
                .collect()
        });
        for (e, m) in own.iter().zip(condensed.into_iter().flatten()) {
            grid.elements[*e].matrices = m;
        }
        progress(total, total);
        grid
    }

    /// The matrices of element `e` if it is a full homogeneous cell of the grid's level (one
    /// shared matrix per material, condensed on first use); `None` for any other.
    fn shared_matrices(
        &self,
        e: usize,
        shared: &mut FxHashMap<u16, Arc<Condensed>>,
    ) -> Option<Arc<Condensed>> {
        let el = &self.elements[e];
        let s = 1usize << el.level;
        if el.level != self.levels || el.voxels.len() != s * s * s {
            return None;
        }
        let mat = self.voxel_material[el.voxels[0] as usize];
        if !el
            .voxels
            .iter()
            .all(|&v| self.voxel_material[v as usize] == mat)
        {
            return None;
        }
        Some(
            shared
                .entry(mat)
                .or_insert_with(|| {
                    let mut cv = self.cell_voxels(e);
                    Arc::new(condense::element(&mut cv, el.level, &self.fine))
                })
                .clone(),
        )
    }

    /// An element's voxels as (material, octree index within the cell).
    pub fn cell_voxels(&self, e: usize) -> Vec<CellVoxel> {
        let el = &self.elements[e];
        el.voxels
            .iter()
            .map(|&g| self.cell_voxel(el, g as usize))
            .collect()
    }

    /// A voxel as (material, octree index within its element's extent).
    #[inline]
    pub fn cell_voxel(&self, el: &Element, g: usize) -> CellVoxel {
        let p = self.voxel_coords(g);
        let local = [
            p[0] as u32 - el.origin[0],
            p[1] as u32 - el.origin[1],
            p[2] as u32 - el.origin[2],
        ];
        CellVoxel {
            material: self.voxel_material[g],
            morton: morton::encode3(local[0], local[1], local[2]),
        }
    }

    #[inline]
    pub fn voxel_coords(&self, g: usize) -> [usize; 3] {
        [
            g % self.dims[0],
            (g / self.dims[0]) % self.dims[1],
            g / (self.dims[0] * self.dims[1]),
        ]
    }

    pub fn nodes(&self) -> usize {
        self.node_corner.len()
    }

    /// Grid-frame rest position of a node.
    pub fn node_rest(&self, n: usize) -> nalgebra::Vector3<f64> {
        let c = self.node_corner[n];
        nalgebra::Vector3::new(
            c[0] as f64 * self.voxel[0],
            c[1] as f64 * self.voxel[1],
            c[2] as f64 * self.voxel[2],
        )
    }

    /// Extent of element e (m): 2^level voxels on each axis.
    pub fn element_size(&self, e: usize) -> [f64; 3] {
        let s = (1u64 << self.elements[e].level) as f64;
        [self.voxel[0] * s, self.voxel[1] * s, self.voxel[2] * s]
    }

    /// Trilinear coordinates (0…1 on each axis) of grid-frame point `q` in element e's extent.
    pub fn local_coords(&self, e: usize, q: &nalgebra::Vector3<f64>) -> [f64; 3] {
        let el = &self.elements[e];
        let s = (1u64 << el.level) as f64;
        std::array::from_fn(|d| (q[d] / self.voxel[d] - el.origin[d] as f64) / s)
    }

    /// Cells holding more than one element.
    pub fn superimposed_cells(&self) -> usize {
        self.cells.values().filter(|v| v.len() > 1).count()
    }

    /// Connected components of the coarse model (elements joined by shared nodes).
    pub fn components(&self) -> usize {
        let mut uf = UnionFind::new(self.nodes());
        for el in &self.elements {
            for a in 1..8 {
                uf.union(el.nodes[0] as usize, el.nodes[a] as usize);
            }
        }
        // a hanging node moves with the face it hangs on
        for (h, m) in &self.hanging {
            for (k, w) in m {
                if *w != 0.0 {
                    uf.union(*h as usize, *k as usize);
                }
            }
        }
        let mut roots: Vec<usize> = self
            .elements
            .iter()
            .map(|el| uf.find(el.nodes[0] as usize))
            .collect();
        roots.sort_unstable();
        roots.dedup();
        roots.len()
    }

    /// Fine voxels still present (cutting removes them).
    pub fn occupied_voxels(&self) -> usize {
        self.voxel_element.iter().filter(|&&e| e != NONE).count()
    }

    /// Parts of the fine voxels: connected components of the non-empty voxels over the faces
    /// that are not severed (flood fill over the whole volume; an independent count for tests
    /// of what the elements and nodes say).
    pub fn voxel_parts(&self) -> usize {
        flood_count(
            self.dims,
            |g| self.voxel_element[g] != NONE,
            |g, h| !self.is_severed(g, h),
        )
    }

    /// Is the face between face-adjacent voxels `a` and `b` severed?
    #[inline]
    pub fn is_severed(&self, a: usize, b: usize) -> bool {
        !self.severed.is_empty() && self.severed.contains(&face_between(a, b, self.dims))
    }

    /// Total mass from the condensed mass matrices, kg.
    pub fn mass(&self) -> f64 {
        self.elements.iter().map(|e| e.matrices.total_mass()).sum()
    }

    /// The mass of the present voxels among `voxels` (ρ × the voxel's volume), kg: what their
    /// removal takes from [`Self::mass`], without a pass over every element.
    pub fn voxels_mass(&self, voxels: &[u32]) -> f64 {
        let volume = self.voxel[0] * self.voxel[1] * self.voxel[2];
        voxels
            .iter()
            .map(|&g| g as usize)
            .filter(|&g| g < self.voxel_element.len() && self.voxel_element[g] != NONE)
            .map(|g| self.materials.list[self.voxel_material[g] as usize].density * volume)
            .sum()
    }
}

#[inline]
pub fn cell_index(c: [usize; 3], cell_dims: [usize; 3]) -> usize {
    c[0] + cell_dims[0] * (c[1] + cell_dims[1] * c[2])
}

impl Element {
    /// Lattice point (voxels) of corner a.
    pub fn corner(&self, a: usize) -> [u32; 3] {
        let b = crate::hex::corner(a);
        let s = 1u32 << self.level;
        [
            self.origin[0] + b[0] as u32 * s,
            self.origin[1] + b[1] as u32 * s,
            self.origin[2] + b[2] as u32 * s,
        ]
    }
}

/// The places `dead` of a numbering of `len` freed, each taken by the last (descending: every
/// dead place above is gone, so the last is live): the places in the order to `swap_remove`
/// them, and the net moves (before, after; after [`NONE`]: removed) of the items that moved.
pub(crate) fn compaction(mut len: usize, dead: &[u32]) -> (Vec<u32>, Vec<(u32, u32)>) {
    let mut order = dead.to_vec();
    order.sort_unstable_by(|a, b| b.cmp(a));
    order.dedup();
    // where each original item is now, and which original item each moved-to place holds
    let mut now: FxHashMap<u32, u32> = FxHashMap::default();
    let mut holds: FxHashMap<u32, u32> = FxHashMap::default();
    for &d in &order {
        let last = (len - 1) as u32;
        len -= 1;
        now.insert(holds.remove(&d).unwrap_or(d), NONE);
        if d == last {
            continue;
        }
        let moved = holds.remove(&last).unwrap_or(last);
        now.insert(moved, d);
        holds.insert(d, moved);
    }
    let mut moves: Vec<(u32, u32)> = now.into_iter().collect();
    moves.sort_unstable();
    (order, moves)
}

/// Disjoint sets with path halving and union by size.
pub struct UnionFind {
    parent: Vec<u32>,
    size: Vec<u32>,
}

impl UnionFind {
    pub fn new(n: usize) -> Self {
        Self {
            parent: (0..n as u32).collect(),
            size: vec![1; n],
        }
    }
    pub fn find(&mut self, mut x: usize) -> usize {
        while self.parent[x] as usize != x {
            let gp = self.parent[self.parent[x] as usize];
            self.parent[x] = gp;
            x = gp as usize;
        }
        x
    }
    pub fn union(&mut self, a: usize, b: usize) {
        let (mut ra, mut rb) = (self.find(a), self.find(b));
        if ra == rb {
            return;
        }
        if self.size[ra] < self.size[rb] {
            std::mem::swap(&mut ra, &mut rb);
        }
        self.parent[rb] = ra as u32;
        self.size[ra] += self.size[rb];
    }
}

/// Independent recount for tests: connected components of the non-empty voxels (6-connectivity)
/// by flood fill over the whole volume.
pub fn voxel_components(vol: &LabelVolume) -> usize {
    flood_count(vol.dims, |g| vol.labels[g] != 0, |_, _| true)
}

/// Connected components of the voxels of a `dims` volume that are `present`, over the faces
/// between face neighbours that `joined` says connect (flood fill).
fn flood_count(
    dims: [usize; 3],
    present: impl Fn(usize) -> bool,
    joined: impl Fn(usize, usize) -> bool,
) -> usize {
    let n = dims[0] * dims[1] * dims[2];
    let mut seen = vec![false; n];
    let mut count = 0;
    let mut stack = Vec::new();
    for start in 0..n {
        if !present(start) || seen[start] {
            continue;
        }
        count += 1;
        seen[start] = true;
        stack.push(start);
        while let Some(g) = stack.pop() {
            let p = [
                g % dims[0],
                (g / dims[0]) % dims[1],
                g / (dims[0] * dims[1]),
            ];
            for q in face_neighbours(p, dims) {
                let h = q[0] + dims[0] * (q[1] + dims[1] * q[2]);
                if present(h) && !seen[h] && joined(g, h) {
                    seen[h] = true;
                    stack.push(h);
                }
            }
        }
    }
    count
}
