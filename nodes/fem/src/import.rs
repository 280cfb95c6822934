//! From what labs have to a clean label volume (`incise volume import`): a probability map or a
//! CT thresholded, several probability maps by argmax, labels remapped or merged, downsampling
//! by majority vote, cropping to the object, the largest connected component. Every step keeps
//! the world placement: the grid frame's origin is the outer corner of voxel 0 (see `volume`),
//! so a crop moves it by the cropped voxels and a downsample keeps it while the spacing grows.

use crate::nifti::ScalarVolume;
use crate::volume::{face_neighbours, linear, LabelVolume};
use nalgebra::Vector3;
use std::collections::BTreeMap;

#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    #[error(
        "{what}: the maps are on different grids ({a:?} vs {b:?}); resample them to one first"
    )]
    Grid {
        what: String,
        a: [usize; 3],
        b: [usize; 3],
    },
    #[error("{0}")]
    Invalid(String),
}

/// `label` where `value ≥ threshold`, else 0.
pub fn threshold(v: &ScalarVolume, threshold: f64, label: u32, out: &mut LabelVolume) {
    for (o, &x) in out.labels.iter_mut().zip(&v.values) {
        if x >= threshold {
            *o = label;
        }
    }
}

/// Each voxel gets the label of the map with the largest value there, if that value is at least
/// `min`; else 0 (e.g. grey/white matter/CSF probability maps → labels 1, 2, 3).
pub fn argmax(
    maps: &[(&ScalarVolume, u32)],
    min: f64,
    out: &mut LabelVolume,
) -> Result<(), ImportError> {
    let Some((first, _)) = maps.first() else {
        return Err(ImportError::Invalid("argmax of no maps".into()));
    };
    for (m, l) in maps {
        if m.dims != first.dims {
            return Err(ImportError::Grid {
                what: format!("map for label {l}"),
                a: first.dims,
                b: m.dims,
            });
        }
    }
    for (i, o) in out.labels.iter_mut().enumerate() {
        let mut best = (min, 0u32);
        let mut any = false;
        for (m, l) in maps {
            let x = m.values[i];
            if x.is_finite() && x >= best.0 && (!any || x > best.0) {
                best = (x, *l);
                any = true;
            }
        }
        *o = if any { best.1 } else { 0 };
    }
    Ok(())
}

/// Replace labels by `map` (a label not in it stays); mapping to 0 removes it.
pub fn remap(v: &mut LabelVolume, map: &BTreeMap<u32, u32>) {
    for l in &mut v.labels {
        if let Some(&to) = map.get(l) {
            *l = to;
        }
    }
}

/// Blocks of `f`³ voxels become one voxel with the label most of them have (empty counts as a
/// label: a block mostly outside the object is empty). Ties go to the non-empty, then the lower
/// label. Partial blocks at the far edges vote with what they have.
pub fn downsample_majority(v: &LabelVolume, f: usize) -> Result<LabelVolume, ImportError> {
    if f == 0 {
        return Err(ImportError::Invalid("downsample factor 0".into()));
    }
    let d = v.dims;
    let nd = [d[0].div_ceil(f), d[1].div_ceil(f), d[2].div_ceil(f)];
    let spacing = [
        v.spacing[0] * f as f64,
        v.spacing[1] * f as f64,
        v.spacing[2] * f as f64,
    ];
    let mut out = LabelVolume::new(nd, spacing, v.frame.clone())
        .map_err(|e| ImportError::Invalid(e.to_string()))?;
    let mut votes: BTreeMap<u32, usize> = BTreeMap::new();
    for k in 0..nd[2] {
        for j in 0..nd[1] {
            for i in 0..nd[0] {
                votes.clear();
                for z in k * f..((k + 1) * f).min(d[2]) {
                    for y in j * f..((j + 1) * f).min(d[1]) {
                        for x in i * f..((i + 1) * f).min(d[0]) {
                            *votes.entry(v.labels[linear([x, y, z], d)]).or_default() += 1;
                        }
                    }
                }
                // most votes; ties: non-empty first, then the lower label (BTreeMap order)
                let mut best = (0usize, 0u32);
                for (&l, &n) in &votes {
                    let better = n > best.0 || (n == best.0 && best.1 == 0 && l != 0);
                    if better {
                        best = (n, l);
                    }
                }
                out.labels[linear([i, j, k], nd)] = best.1;
            }
        }
    }
    Ok(out)
}

/// The box of non-empty voxels plus `margin` voxels on each side (clipped to the volume), with
/// the frame moved so that every kept voxel stays where it was in the world.
pub fn crop_to_object(v: &LabelVolume, margin: usize) -> Result<LabelVolume, ImportError> {
    let d = v.dims;
    let (mut lo, mut hi) = ([usize::MAX; 3], [0usize; 3]);
    for (idx, &l) in v.labels.iter().enumerate() {
        if l != 0 {
            let c = v.coords(idx);
            for a in 0..3 {
                lo[a] = lo[a].min(c[a]);
                hi[a] = hi[a].max(c[a]);
            }
        }
    }
    if lo[0] == usize::MAX {
        return Err(ImportError::Invalid(
            "nothing to crop to: every voxel is empty".into(),
        ));
    }
    for a in 0..3 {
        lo[a] = lo[a].saturating_sub(margin);
        hi[a] = (hi[a] + margin).min(d[a] - 1);
    }
    let nd = [hi[0] - lo[0] + 1, hi[1] - lo[1] + 1, hi[2] - lo[2] + 1];
    let shift = Vector3::new(
        lo[0] as f64 * v.spacing[0],
        lo[1] as f64 * v.spacing[1],
        lo[2] as f64 * v.spacing[2],
    );
    let mut frame = v.frame.clone();
    frame.translation = v.frame.to_world(&shift);
    let mut out =
        LabelVolume::new(nd, v.spacing, frame).map_err(|e| ImportError::Invalid(e.to_string()))?;
    for k in 0..nd[2] {
        for j in 0..nd[1] {
            for i in 0..nd[0] {
                out.labels[linear([i, j, k], nd)] =
                    v.labels[linear([i + lo[0], j + lo[1], k + lo[2]], d)];
            }
        }
    }
    Ok(out)
}

/// Keep only the largest 6-connected component of non-empty voxels (any labels): specks and
/// islands a segmentation leaves would be free-floating bodies in the simulation. Returns how
/// many voxels were removed.
pub fn keep_largest_component(v: &mut LabelVolume) -> usize {
    let d = v.dims;
    let n = v.labels.len();
    let mut comp = vec![u32::MAX; n];
    let mut sizes: Vec<usize> = Vec::new();
    let mut stack = Vec::new();
    for start in 0..n {
        if v.labels[start] == 0 || comp[start] != u32::MAX {
            continue;
        }
        let id = sizes.len() as u32;
        let mut size = 0;
        comp[start] = id;
        stack.push(start);
        while let Some(i) = stack.pop() {
            size += 1;
            for q in face_neighbours(v.coords(i), d) {
                let j = linear(q, d);
                if v.labels[j] != 0 && comp[j] == u32::MAX {
                    comp[j] = id;
                    stack.push(j);
                }
            }
        }
        sizes.push(size);
    }
    let Some(keep) = sizes
        .iter()
        .enumerate()
        .max_by_key(|(_, &s)| s)
        .map(|(i, _)| i as u32)
    else {
        return 0;
    };
    let mut removed = 0;
    for (l, c) in v.labels.iter_mut().zip(&comp) {
        if *l != 0 && *c != keep {
            *l = 0;
            removed += 1;
        }
    }
    removed
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::Frame;
    use nalgebra::Matrix3;

    fn vol(dims: [usize; 3], spacing: [f64; 3]) -> LabelVolume {
        let rot = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0); // 90° about z
        LabelVolume::new(
            dims,
            spacing,
            Frame {
                rotation: rot,
                translation: Vector3::new(0.1, -0.2, 0.3),
            },
        )
        .unwrap()
    }

    #[test]
    fn crop_keeps_every_voxel_where_it_was() {
        let mut v = vol([10, 8, 6], [0.001, 0.002, 0.003]);
        for (i, j, k, l) in [(3, 2, 1, 5), (6, 5, 4, 7), (4, 3, 2, 5)] {
            let idx = v.index(i, j, k);
            v.labels[idx] = l;
        }
        let c = crop_to_object(&v, 1).unwrap();
        assert_eq!(c.dims, [6, 6, 6]);
        assert_eq!(c.label_counts(), v.label_counts());
        for idx in 0..c.labels.len() {
            if c.labels[idx] != 0 {
                let w = c.frame.to_world(&c.voxel_centre(c.coords(idx)));
                let back = v
                    .voxel_at(&v.frame.to_grid(&w))
                    .expect("inside the original");
                assert_eq!(v.label(back[0], back[1], back[2]), c.labels[idx]);
            }
        }
        assert!(crop_to_object(&vol([2, 2, 2], [1e-3; 3]), 0).is_err());
    }

    #[test]
    fn majority_downsampling_votes_per_block() {
        let mut v = vol([4, 4, 2], [0.001; 3]);
        // block (0,0,0): 5 of 8 voxels label 2, 3 label 1 → 2; block (1,0,0): 3 of 8 label 1
        // and 5 empty → empty; block (0,1,0): 4 label 3 and 4 empty → 3 (ties go to tissue)
        for idx in 0..v.labels.len() {
            let [i, j, k] = v.coords(idx);
            let l = match (i / 2, j / 2) {
                (0, 0) => {
                    if k == 0 && i + j <= 1 {
                        1
                    } else {
                        2
                    }
                }
                (1, 0) => u32::from(i == 2 && k == 0 || i == 3 && j == 0 && k == 1),
                (0, 1) if k == 0 => 3,
                _ => 0,
            };
            v.labels[idx] = l;
        }
        let d = downsample_majority(&v, 2).unwrap();
        assert_eq!(d.dims, [2, 2, 1]);
        assert_eq!(d.spacing, [0.002; 3]);
        assert_eq!(d.frame, v.frame, "the outer corner of voxel 0 stays");
        assert_eq!(d.labels, vec![2, 0, 3, 0]);
        // a block's centre is where the centre of its 8 voxels was
        let c_new = d.frame.to_world(&d.voxel_centre([0, 0, 0]));
        let c_old = (v.frame.to_world(&v.voxel_centre([0, 0, 0]))
            + v.frame.to_world(&v.voxel_centre([1, 1, 1])))
            / 2.0;
        assert!((c_new - c_old).norm() < 1e-15);
    }

    #[test]
    fn the_largest_component_stays() {
        let mut v = vol([6, 3, 3], [1e-3; 3]);
        for i in 0..3 {
            let idx = v.index(i, 1, 1);
            v.labels[idx] = 1 + (i as u32 % 2); // 3 voxels of two labels, connected
        }
        let idx = v.index(5, 1, 1);
        v.labels[idx] = 4; // an island
        let idx = v.index(5, 0, 0);
        v.labels[idx] = 4; // touches the island only by an edge: its own component
        assert_eq!(keep_largest_component(&mut v), 2);
        assert_eq!(v.non_empty(), 3);
    }

    #[test]
    fn argmax_and_threshold_and_remap() {
        let grid = |vals: Vec<f64>| ScalarVolume {
            dims: [4, 1, 1],
            spacing: [1e-3; 3],
            frame: Frame::identity(),
            values: vals,
        };
        let gm = grid(vec![0.6, 0.2, 0.1, 0.5]);
        let wm = grid(vec![0.3, 0.7, 0.1, 0.5]);
        let mut out = LabelVolume::new([4, 1, 1], [1e-3; 3], Frame::identity()).unwrap();
        argmax(&[(&gm, 1), (&wm, 2)], 0.2, &mut out).unwrap();
        // voxel 2: both below 0.2 → empty; voxel 3: a tie → the first map
        assert_eq!(out.labels, vec![1, 2, 0, 1]);
        let other = ScalarVolume {
            dims: [5, 1, 1],
            values: vec![0.0; 5],
            ..gm.clone()
        };
        assert!(argmax(&[(&gm, 1), (&other, 2)], 0.2, &mut out).is_err());
        let mut t = LabelVolume::new([4, 1, 1], [1e-3; 3], Frame::identity()).unwrap();
        threshold(&wm, 0.5, 9, &mut t);
        assert_eq!(t.labels, vec![0, 9, 0, 9]);
        remap(&mut t, &BTreeMap::from([(9, 3), (3, 0)]));
        assert_eq!(t.labels, vec![0, 3, 0, 3], "one pass: 9 → 3, not on to 0");
    }
}
