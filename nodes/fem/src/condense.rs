//! Non-uniform stiffness and mass of a coarse element by condensation of its fine voxels
//! (paper §2.2). `direct` is the paper's method (eq. 2–4 with the full sub-nodes of eq. 6);
//! `recursive` is Nesme et al. 2006 (eq. 1), kept as the reference; `remove_voxel` is eq. 5.

use crate::hex::{self, Mat24};
use crate::morton;
use std::collections::BTreeMap;

/// The level-0 (fine voxel) matrices K₀ and M₀ of one material, and its sub-nodes'
/// contributions as they are first needed ([`FineMatrices::add_sub_node`]).
#[derive(Clone, Debug)]
pub struct FineMatrices {
    pub k0: Mat24,
    pub m0: Mat24,
    /// Shared between clones: a contribution depends only on K₀, M₀ and its place.
    table: std::sync::Arc<SubNodeTable>,
}

/// The sub-node contributions are tabulated for elements of up to this many levels, ...
const TABLE_LEVELS: usize = 8;
/// ... for sub-nodes at most this many levels below their element (8³ = 512 places at most:
/// one material's table for a 3-level element is 585 entries, 5.4 MB once filled; the fine
/// voxels of a 4-level element, 4,096 places, are condensed as they come instead).
const TABLE_DEPTH: u32 = 3;

/// H_(L−l)ᵀ (2^l K₀) H and H_(L−l)ᵀ (8^l M₀) H (eq. 2, 3) of every sub-node place, filled
/// lazily and safely across threads. There are few places (Σ 8^d over the depths d = L − l) and
/// many sub-nodes — 1.7 million voxels share 585 places in the 1 mm brain — so an element's
/// condensation becomes a sum of tabulated matrices: each entry is exactly what
/// [`hex::condense_into`] adds to a zero matrix, so the sums are bit for bit the direct ones.
#[derive(Debug, Default)]
struct SubNodeTable {
    /// By element levels L: by depth d = L − l and place, `(8^d − 1)/7 + x + 2^d (y + 2^d z)`.
    by_levels: [std::sync::OnceLock<Places>; TABLE_LEVELS],
}

/// One element level's places, each filled on first use.
type Places = Box<[std::sync::OnceLock<Box<Condensed>>]>;

impl FineMatrices {
    pub fn new(voxel: [f64; 3], young_modulus: f64, poisson_ratio: f64, density: f64) -> Self {
        Self {
            k0: hex::stiffness(voxel, young_modulus, poisson_ratio),
            m0: hex::mass(voxel, density),
            table: Default::default(),
        }
    }

    /// `out += sign · (H_(L−l)ᵀ (2^l K₀) H, H_(L−l)ᵀ (8^l M₀) H)` for the sub-node at level `l`
    /// whose place in the element of `levels` is `off` (in sub-node sizes): eq. 2 and 3 for one
    /// full sub-node, and with sign −1 and l = 0 eq. 5.
    pub fn add_sub_node(
        &self,
        out: &mut Condensed,
        levels: u32,
        l: u32,
        off: [usize; 3],
        sign: f64,
    ) {
        out.mass_changed();
        let depth = levels - l;
        let span = 1usize << depth;
        if (levels as usize) >= TABLE_LEVELS || depth > TABLE_DEPTH {
            let w = hex::interpolation(off, span);
            hex::condense_into(&mut out.k, &self.k0, &w, sign * (1u64 << l) as f64);
            hex::condense_into(&mut out.m, &self.m0, &w, sign * (1u64 << (3 * l)) as f64);
            return;
        }
        let places = self.table.by_levels[levels as usize].get_or_init(|| {
            let n: usize = (0..=TABLE_DEPTH.min(levels))
                .map(|d| 1usize << (3 * d))
                .sum();
            (0..n).map(|_| std::sync::OnceLock::new()).collect()
        });
        let index = ((1usize << (3 * depth)) - 1) / 7 + off[0] + span * (off[1] + span * off[2]);
        let c = places[index].get_or_init(|| {
            let w = hex::interpolation(off, span);
            let mut c = Box::new(Condensed::zero());
            hex::condense_into(&mut c.k, &self.k0, &w, (1u64 << l) as f64);
            hex::condense_into(&mut c.m, &self.m0, &w, (1u64 << (3 * l)) as f64);
            c
        });
        // (−1)·x and −x are the same number, so the subtraction is eq. 5's update bit for bit
        if sign == 1.0 {
            out.k += &c.k;
            out.m += &c.m;
        } else if sign == -1.0 {
            out.k -= &c.k;
            out.m -= &c.m;
        } else {
            out.k += c.k * sign;
            out.m += c.m * sign;
        }
    }
}

/// A coarse element's condensed matrices.
#[derive(Clone, Debug)]
pub struct Condensed {
    pub k: Mat24,
    /// Mutate only inside this module, through paths that call [`Condensed::mass_changed`]:
    /// the summary below is derived from it.
    pub m: Mat24,
    /// What the step and a cut read of M, per element and every cut: its 64 scalar entries
    /// m(3a, 3b) lie on 24 cache lines of the 4.6 kB matrix, and a pass over the 1 mm brain's
    /// elements read 7 MB for 8 numbers each (~1 ms, twice a cut). Filled on first use.
    summary: std::sync::OnceLock<MassSummary>,
}

/// K's 3 × 3 blocks K_ab for a ≤ b, in the order (0,0), (0,1) … (0,7), (1,1) … (7,7), each row
/// by row, rounded to single precision: 1.3 kB where K is 4.6 kB ([`Condensed::upper_single`]).
pub type UpperSingle = [[f32; 9]; 36];

/// Where block (a, b), a ≤ b, lies in an [`UpperSingle`]: rows 0 … a−1 hold 8, 7, … blocks.
pub const fn upper_index(a: usize, b: usize) -> usize {
    a * 8 - a * (a + 1) / 2 + b
}

/// The scalar mass matrix's row sums (the lumped nodal masses), its first moment's centre and
/// its total, each summed exactly as it was summed from M before it was kept.
#[derive(Clone, Debug, PartialEq)]
struct MassSummary {
    lumped: [f64; 8],
    centre: [f64; 3],
    total: f64,
}

impl MassSummary {
    fn of(m: &Mat24) -> Self {
        let lumped = std::array::from_fn(|a| (0..8).map(|b| m[(3 * a, 3 * b)]).sum());
        let (mut total, mut moment) = (0.0, [0.0; 3]);
        for a in 0..8 {
            for b in 0..8 {
                let v = m[(3 * a, 3 * b)];
                total += v;
                let c = crate::hex::corner(b);
                for d in 0..3 {
                    moment[d] += v * c[d] as f64;
                }
            }
        }
        let centre = if total > 0.0 {
            moment.map(|x| (x / total).clamp(0.0, 1.0))
        } else {
            [0.5; 3]
        };
        Self {
            lumped,
            centre,
            total,
        }
    }
}

impl Condensed {
    pub fn zero() -> Self {
        Self {
            k: Mat24::zeros(),
            m: Mat24::zeros(),
            summary: std::sync::OnceLock::new(),
        }
    }

    /// M changed: its summary is derived again when next read.
    fn mass_changed(&mut self) {
        self.summary.take();
    }

    fn summary(&self) -> &MassSummary {
        let s = self.summary.get_or_init(|| MassSummary::of(&self.m));
        debug_assert_eq!(
            *s,
            MassSummary::of(&self.m),
            "M changed without mass_changed"
        );
        s
    }

    /// K's upper blocks in single precision: what the dynamic step streams. On the 1 mm
    /// brain the step's K u read 14 MB of element matrices a step; these are 3.6 times fewer
    /// bytes. Rounding changes each entry by at most 2⁻²⁴ of itself, far under the step
    /// solve's tolerance (10⁻⁶); the static solves read K.
    pub fn upper_single(&self) -> UpperSingle {
        let mut out = [[0.0f32; 9]; 36];
        for a in 0..8 {
            for b in a..8 {
                let blk = &mut out[upper_index(a, b)];
                for i in 0..3 {
                    for j in 0..3 {
                        blk[3 * i + j] = self.k[(3 * a + i, 3 * b + j)] as f32;
                    }
                }
            }
        }
        out
    }

    /// Row-sum lumped masses of the element's corners (kg): Σ_b M(3a, 3b).
    pub fn lumped(&self) -> &[f64; 8] {
        &self.summary().lumped
    }

    /// The centre of the element's mass in its unit cube: Σ_ab M_ab ξ_b / Σ_ab M_ab (the
    /// consistent mass matrix's first moment, ∫ρ N_a Σ_b N_b ξ_b = ∫ρ ξ summed over a, since
    /// Σ_b N_b ξ_b = ξ for the trilinear shape functions). The cube's centre for a full
    /// homogeneous element or one without mass.
    pub fn mass_centre(&self) -> [f64; 3] {
        self.summary().centre
    }

    /// Σ of the mass matrix over one displacement component = the element's mass (kg).
    pub fn total_mass(&self) -> f64 {
        self.summary().total
    }
}

/// One fine voxel inside a coarse cell: its octree index (eq. 6) and material index.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct CellVoxel {
    pub material: u16,
    pub morton: u64,
}

/// Direct condensation (paper eq. 2–4): for each homogeneous material, the sorted octree indices
/// are split into maximal full sub-nodes; a sub-node at level l contributes
/// H_(L−l)ᵀ (2^l K₀) H and H_(L−l)ᵀ (8^l M₀) H in one step. Sorts `voxels` in place.
pub fn direct(voxels: &mut [CellVoxel], levels: u32, mats: &[FineMatrices]) -> Condensed {
    voxels.sort_unstable();
    let mut out = Condensed::zero();
    let mut start = 0;
    let mut indices = Vec::with_capacity(voxels.len());
    while start < voxels.len() {
        let mat = voxels[start].material;
        let end = start
            + voxels[start..]
                .iter()
                .take_while(|v| v.material == mat)
                .count();
        indices.clear();
        indices.extend(voxels[start..end].iter().map(|v| v.morton));
        let fm = &mats[mat as usize];
        for node in morton::full_nodes(&indices, 3, levels) {
            fm.add_sub_node(&mut out, levels, node.level, place(&node), 1.0); // eq. (2), (3)
        }
        start = end;
    }
    out
}

/// A full sub-node's place in its element, in sub-node sizes.
fn place(node: &morton::FullNode) -> [usize; 3] {
    let p = morton::decode3(node.start);
    p.map(|c| (c >> node.level) as usize)
}

/// The void's share of an element's stiffness, relative to the same element full of tissue
/// (the finite cell method's α: Parvizian, Düster & Rank 2007, "Finite cell method", Comput.
/// Mech. 41:121–133, fill a cell's void with α·E so that no node is left without stiffness).
/// Where a cell holds a few voxels in one corner, the corner node across from them has ~1/4096
/// of a voxel's mass and ~10⁻⁷ of a full element's stiffness (its shape function barely reaches
/// them): with nothing to hold it, it drifted metres from its rest place in the brain's soak
/// (one at 9 m, 210 m/s), turning its element's rotation with it and pulling the voxels
/// embedded near it out of place. At 10⁻³ such a node is held by its element ~10⁴ times more
/// firmly than by its voxels, and a half-empty element is 0.05 % stiffer.
pub const VOID_STIFFNESS: f64 = 1e-3;

/// What fills the void ([`VOID_STIFFNESS`]): the softest material's fine K₀ (least trace), so
/// that the void never stiffens a body more than α of its softest tissue.
fn void_k0(mats: &[FineMatrices]) -> Option<&Mat24> {
    mats.iter()
        .map(|m| &m.k0)
        .min_by(|a, b| a.trace().total_cmp(&b.trace()))
}

/// The void's stiffness per empty voxel of an element at `levels`: α · 2^L K₀ / 8^L (the
/// element full of the void's material, eq. 2 with one sub-node at the element's level, shared
/// out over its voxels: additive, so eq. 5's update and a fresh condensation agree).
fn void_per_voxel(levels: u32, mats: &[FineMatrices]) -> Option<Mat24> {
    let k0 = void_k0(mats)?;
    Some(k0 * (VOID_STIFFNESS * (1u64 << levels) as f64 / (1u64 << (3 * levels)) as f64))
}

/// An element's condensed matrices: [`direct`] condensation of its voxels (paper eq. 2–4) plus
/// the stiffness of its void ([`VOID_STIFFNESS`]). No mass is added: Σ M = ρV stays exact.
/// Sorts `voxels` in place.
pub fn element(voxels: &mut [CellVoxel], levels: u32, mats: &[FineMatrices]) -> Condensed {
    let mut out = direct(voxels, levels, mats);
    let empty = (1usize << (3 * levels)).saturating_sub(voxels.len());
    if empty > 0 {
        if let Some(k) = void_per_voxel(levels, mats) {
            out.k += k * empty as f64;
        }
    }
    out
}

/// Paper eq. (5) on an element of [`element`]: the voxel's contribution subtracted, its place
/// given to the void.
pub fn element_without_voxel(
    c: &mut Condensed,
    voxel: CellVoxel,
    levels: u32,
    mats: &[FineMatrices],
) {
    remove_voxel(c, voxel, levels, mats);
    if let Some(k) = void_per_voxel(levels, mats) {
        c.k += k;
    }
}

/// Recursive condensation (Nesme et al. 2006, paper eq. 1): level by level, each non-empty
/// octree node is the sum of its children's matrices mapped by the one-level interpolation.
/// Reference implementation for tests and the benchmark.
pub fn recursive(voxels: &[CellVoxel], levels: u32, mats: &[FineMatrices]) -> Condensed {
    let mut current: BTreeMap<u64, Condensed> = BTreeMap::new();
    for v in voxels {
        let fm = &mats[v.material as usize];
        let e = current.entry(v.morton).or_insert_with(Condensed::zero);
        e.k += fm.k0;
        e.m += fm.m0;
    }
    let child_w: [[[f64; 8]; 8]; 8] =
        std::array::from_fn(|i| hex::interpolation(hex::corner(i), 2));
    for _ in 0..levels {
        let mut next: BTreeMap<u64, Condensed> = BTreeMap::new();
        for (idx, c) in &current {
            let parent = next.entry(idx >> 3).or_insert_with(Condensed::zero);
            let w = &child_w[(idx & 7) as usize];
            hex::condense_into(&mut parent.k, &c.k, w, 1.0);
            hex::condense_into(&mut parent.m, &c.m, w, 1.0);
        }
        current = next;
    }
    current.remove(&0).unwrap_or_else(Condensed::zero)
}

/// Add (`sign = 1`) or subtract (`sign = −1`, paper eq. 5) one fine voxel's contribution
/// H_(L)ᵀ A₀ H_(L) to a coarse element.
pub fn apply_voxel(
    c: &mut Condensed,
    voxel: CellVoxel,
    levels: u32,
    mats: &[FineMatrices],
    sign: f64,
) {
    let p = morton::decode3(voxel.morton);
    let off = [p[0] as usize, p[1] as usize, p[2] as usize];
    mats[voxel.material as usize].add_sub_node(c, levels, 0, off, sign);
}

/// Paper eq. (5): remove a fine voxel from a coarse element.
pub fn remove_voxel(c: &mut Condensed, voxel: CellVoxel, levels: u32, mats: &[FineMatrices]) {
    apply_voxel(c, voxel, levels, mats, -1.0);
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn mats() -> Vec<FineMatrices> {
        vec![
            FineMatrices::new([0.002, 0.002, 0.003], 3000.0, 0.45, 1000.0),
            FineMatrices::new([0.002, 0.002, 0.003], 20000.0, 0.3, 1100.0),
        ]
    }

    fn rel(a: &Mat24, b: &Mat24) -> f64 {
        (a - b).norm() / b.norm().max(1e-300)
    }

    /// The void's stiffness: none in a full element; eq. 5's update of an element and a fresh
    /// condensation of what is left agree; every node of a one-voxel corner element is held
    /// (K restricted to the far corner is no longer ~10⁻⁷ of a full element's).
    #[test]
    fn the_void_holds_every_node_and_updates_like_a_fresh_element() {
        let m = mats();
        let all: Vec<CellVoxel> = (0..64u64)
            .map(|i| CellVoxel {
                material: (i % 2) as u16,
                morton: i,
            })
            .collect();
        let full = element(&mut all.clone(), 2, &m);
        assert!(rel(&full.k, &direct(&mut all.clone(), 2, &m).k) == 0.0);
        let mut updated = full.clone();
        for &v in &all[1..] {
            element_without_voxel(&mut updated, v, 2, &m);
        }
        let one = element(&mut all[..1].to_vec(), 2, &m);
        assert!(
            rel(&updated.k, &one.k) < 1e-9,
            "{}",
            rel(&updated.k, &one.k)
        );
        assert!(rel(&updated.m, &one.m) < 1e-9);
        // the far corner (7) of an element holding voxel 0 only
        let bare = direct(&mut all[..1].to_vec(), 2, &m);
        let far = |c: &Condensed| c.k[(21, 21)];
        // level 2 (64 voxels): the far corner of one voxel holds 3e-5 of a full element's
        // stiffness (at level 3, 512 voxels, ~10⁻⁶); the void gives it α of the softest tissue
        let soft = element(&mut Vec::new(), 2, &m);
        let full_soft = {
            let mut all0 = all.clone();
            all0.iter_mut().for_each(|v| v.material = 0);
            element(&mut all0, 2, &m)
        };
        assert!(rel(&soft.k, &(full_soft.k * VOID_STIFFNESS)) < 1e-12);
        assert!(
            far(&bare) < 1e-4 * far(&full),
            "{} vs {}",
            far(&bare),
            far(&full)
        );
        let held = far(&one) - far(&bare);
        let want = VOID_STIFFNESS * 63.0 / 64.0 * far(&full_soft);
        assert!((held - want).abs() < 1e-9 * want, "{held} vs {want}");
        assert!(held > 10.0 * far(&bare), "{} vs {}", held, far(&bare));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]
        /// direct == recursive to 1e-9 relative on random partial fills, two materials.
        #[test]
        fn direct_equals_recursive(levels in 0u32..=3, fill in 0.05f64..1.0, seed in any::<u64>()) {
            use rand::{Rng, SeedableRng};
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let s = 1u32 << levels;
            let mut vox = Vec::new();
            for z in 0..s { for y in 0..s { for x in 0..s {
                // blocky fills so that full sub-octants of every size occur
                let block = (x / 2 + y / 2 + z / 2) % 3 == 0;
                if block || rng.gen::<f64>() < fill {
                    let material = if z >= s / 2 && rng.gen::<f64>() < 0.5 { 1 } else { 0 };
                    vox.push(CellVoxel { material, morton: morton::encode3(x, y, z) });
                }
            }}}
            prop_assume!(!vox.is_empty());
            let m = mats();
            let r = recursive(&vox, levels, &m);
            let d = direct(&mut vox.clone(), levels, &m);
            prop_assert!(rel(&d.k, &r.k) < 1e-9, "K rel err {}", rel(&d.k, &r.k));
            prop_assert!(rel(&d.m, &r.m) < 1e-9, "M rel err {}", rel(&d.m, &r.m));
            // Σ M = ρ V for the partial element
            let expect: f64 = vox.iter().map(|v| if v.material == 0 { 1000.0 } else { 1100.0 } * 0.002 * 0.002 * 0.003).sum();
            prop_assert!((d.total_mass() - expect).abs() < 1e-12 * expect);
        }
    }

    /// The tabulated sub-nodes add exactly what eq. 2–3 computed straight from K₀ and M₀ add
    /// (every bit), at 3 levels (all tabulated) and 4 (the fine voxels condensed as they come),
    /// for a table filled by earlier elements; and eq. 5 likewise.
    #[test]
    fn tabulated_sub_nodes_are_the_direct_products_bit_for_bit() {
        use rand::{Rng, SeedableRng};
        let m = mats();
        let untabulated = |vox: &[CellVoxel], levels: u32, sign: f64, out: &mut Condensed| {
            let mut vox = vox.to_vec();
            vox.sort_unstable();
            for mat in [0u16, 1] {
                let idx: Vec<u64> = vox
                    .iter()
                    .filter(|v| v.material == mat)
                    .map(|v| v.morton)
                    .collect();
                for node in morton::full_nodes(&idx, 3, levels) {
                    let (l, off) = (node.level, place(&node));
                    let w = hex::interpolation(off, 1 << (levels - l));
                    let fm = &m[mat as usize];
                    hex::condense_into(&mut out.k, &fm.k0, &w, sign * (1u64 << l) as f64);
                    hex::condense_into(&mut out.m, &fm.m0, &w, sign * (1u64 << (3 * l)) as f64);
                }
            }
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for levels in [3u32, 4] {
            let s = 1u32 << levels;
            for _ in 0..3 {
                let mut vox = Vec::new();
                for z in 0..s {
                    for y in 0..s {
                        for x in 0..s {
                            if (x / 2 + y / 2 + z / 2) % 3 == 0 || rng.gen::<f64>() < 0.4 {
                                let material = u16::from(rng.gen::<f64>() < 0.3);
                                vox.push(CellVoxel {
                                    material,
                                    morton: morton::encode3(x, y, z),
                                });
                            }
                        }
                    }
                }
                let d = direct(&mut vox.clone(), levels, &m);
                let mut e = Condensed::zero();
                untabulated(&vox, levels, 1.0, &mut e);
                assert!(
                    d.k == e.k && d.m == e.m,
                    "{levels} levels: tabulated ≠ direct"
                );
                let gone = vox[vox.len() / 2];
                let (mut a, mut b) = (d.clone(), e.clone());
                remove_voxel(&mut a, gone, levels, &m);
                let p = morton::decode3(gone.morton);
                let w =
                    hex::interpolation([p[0] as usize, p[1] as usize, p[2] as usize], s as usize);
                hex::condense_into(&mut b.k, &m[gone.material as usize].k0, &w, -1.0);
                hex::condense_into(&mut b.m, &m[gone.material as usize].m0, &w, -1.0);
                assert!(
                    a.k == b.k && a.m == b.m,
                    "{levels} levels: eq. 5 tabulated ≠ direct"
                );
            }
        }
    }

    #[test]
    fn removing_a_voxel_equals_condensing_without_it() {
        let m = mats();
        let mut vox: Vec<CellVoxel> = (0..64)
            .map(|i| CellVoxel {
                material: (i % 2) as u16,
                morton: i,
            })
            .collect();
        let mut full = direct(&mut vox.clone(), 2, &m);
        let gone = vox.remove(37);
        remove_voxel(&mut full, gone, 2, &m);
        let expect = direct(&mut vox, 2, &m);
        assert!(rel(&full.k, &expect.k) < 1e-12);
        assert!(rel(&full.m, &expect.m) < 1e-12);
    }

    #[test]
    fn full_cell_is_two_to_the_l_k0() {
        let m = mats();
        let mut vox: Vec<CellVoxel> = (0..512)
            .map(|i| CellVoxel {
                material: 0,
                morton: i,
            })
            .collect();
        let d = direct(&mut vox, 3, &m);
        assert!(rel(&d.k, &(m[0].k0 * 8.0)) < 1e-12);
        assert!(rel(&d.m, &(m[0].m0 * 512.0)) < 1e-12);
    }
}
