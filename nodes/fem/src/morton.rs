//! Octree (Morton / Z-order) indices of fine voxels inside a coarse cell, paper eq. (6), and the
//! detection of full octree sub-nodes from index intervals (paper Fig. 6) — the step that lets the
//! direct condensation add one matrix per full sub-node instead of one per voxel.

/// Octree index of local voxel (x, y, z): Σ_l (4 z_l + 2 y_l + x_l) · 8^l (paper eq. 6).
#[inline]
pub fn encode3(x: u32, y: u32, z: u32) -> u64 {
    let mut m = 0u64;
    for l in 0..21 {
        let t = (((z >> l) & 1) << 2 | ((y >> l) & 1) << 1 | ((x >> l) & 1)) as u64;
        m |= t << (3 * l);
    }
    m
}

/// Inverse of [`encode3`].
#[inline]
pub fn decode3(m: u64) -> [u32; 3] {
    let mut p = [0u32; 3];
    for l in 0..21 {
        let t = (m >> (3 * l)) & 7;
        p[0] |= ((t & 1) as u32) << l;
        p[1] |= (((t >> 1) & 1) as u32) << l;
        p[2] |= (((t >> 2) & 1) as u32) << l;
    }
    p
}

/// Quadtree index of (x, y): Σ_l (2 y_l + x_l) · 4^l — the 2-D analogue used by paper Fig. 6.
#[inline]
pub fn encode2(x: u32, y: u32) -> u64 {
    let mut m = 0u64;
    for l in 0..32 {
        let t = (((y >> l) & 1) << 1 | ((x >> l) & 1)) as u64;
        m |= t << (2 * l);
    }
    m
}

/// A full sub-node of the tree: it covers indices `start .. start + 2^(bits·level)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FullNode {
    pub start: u64,
    pub level: u32,
}

/// Decompose a sorted, duplicate-free list of tree indices into maximal full sub-nodes.
/// `bits` is 3 for an octree, 2 for a quadtree; `max_level` is the level of the root.
/// A node at level l is full iff its 2^(bits·l) indices are all present; since the list is sorted
/// and unique that is one comparison of the entry 2^(bits·l) − 1 further on (paper §2.2: "this
/// step can be done efficiently without actually building an octree").
pub fn full_nodes(sorted: &[u64], bits: u32, max_level: u32) -> Vec<FullNode> {
    let mut out = Vec::new();
    let mut p = 0usize;
    while p < sorted.len() {
        let m = sorted[p];
        let mut level = 0;
        for l in (1..=max_level).rev() {
            let size = 1u64 << (bits * l);
            if m.is_multiple_of(size) {
                let last = p + size as usize - 1;
                if last < sorted.len() && sorted[last] == m + size - 1 {
                    level = l;
                    break;
                }
            }
        }
        out.push(FullNode { start: m, level });
        p += 1usize << (bits * level);
    }
    out
}

/// Number of non-empty tree nodes at each level 0..max_level-1 — the condensation steps the
/// recursive method (paper eq. 1) performs (Fig. 6: 49 + 14 + 4 = 67).
pub fn nonempty_nodes_per_level(sorted: &[u64], bits: u32, max_level: u32) -> Vec<usize> {
    (0..max_level)
        .map(|l| {
            let mut n = 0;
            let mut prev = None;
            for &m in sorted {
                let node = m >> (bits * l);
                if prev != Some(node) {
                    n += 1;
                    prev = Some(node);
                }
            }
            n
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The indices of paper Fig. 6: [0-31] [33] [36-37] [39] [48-55] [57] [60-63].
    fn fig6() -> Vec<u64> {
        let mut v: Vec<u64> = (0..=31).collect();
        v.extend([33, 36, 37, 39]);
        v.extend(48..=55);
        v.push(57);
        v.extend(60..=63);
        v
    }

    #[test]
    fn fig6_node_39_is_x3_y5() {
        assert_eq!(encode2(3, 5), 39);
    }

    #[test]
    fn fig6_yields_its_ten_condensation_steps() {
        let v = fig6();
        assert_eq!(v.len(), 49);
        let nodes = full_nodes(&v, 2, 3);
        assert_eq!(nodes.len(), 10, "{nodes:?}");
        let expect = [
            (0, 2),
            (16, 2),
            (33, 0),
            (36, 0),
            (37, 0),
            (39, 0),
            (48, 1),
            (52, 1),
            (57, 0),
            (60, 1),
        ];
        let got: Vec<(u64, u32)> = nodes.iter().map(|n| (n.start, n.level)).collect();
        assert_eq!(got, expect);
        // and the recursive method's 49 + 14 + 4 = 67 steps
        let per_level = nonempty_nodes_per_level(&v, 2, 3);
        assert_eq!(per_level, vec![49, 14, 4]);
        assert_eq!(per_level.iter().sum::<usize>(), 67);
    }

    #[test]
    fn encode_decode_roundtrip() {
        for (x, y, z) in [(0, 0, 0), (1, 2, 3), (7, 7, 7), (1023, 5, 77)] {
            assert_eq!(decode3(encode3(x, y, z)), [x, y, z]);
        }
        assert_eq!(encode3(1, 0, 0), 1);
        assert_eq!(encode3(0, 1, 0), 2);
        assert_eq!(encode3(0, 0, 1), 4);
        assert_eq!(encode3(2, 0, 0), 8);
    }

    #[test]
    fn full_cube_is_one_node() {
        let v: Vec<u64> = (0..512).collect();
        assert_eq!(full_nodes(&v, 3, 3), vec![FullNode { start: 0, level: 3 }]);
    }
}
