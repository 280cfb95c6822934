//! Label volumes: the fine level (level 0) of the method. A label volume is a 3-D grid of integer
//! labels (0 = empty) with a voxel spacing that may differ per axis and a rigid frame that places
//! the grid in the world (metres).
//!
//! Coordinates: the *grid frame* has its origin at the outer corner of voxel (0, 0, 0) and its axes
//! along the voxel axes, so voxel (i, j, k) spans [i·dx, (i+1)·dx) × … . The *world* frame is
//! `world = rotation · grid + translation`. For phantoms the two coincide (origin 0); for NIfTI
//! they come from the header's sform (else qform), so the world frame is the scanner's RAS+ frame
//! in metres.

use crate::error::VolumeError;
use nalgebra::{Matrix3, Vector3};
use std::collections::BTreeMap;

/// Rigid placement of the grid frame in the world: `world = rotation · grid + translation`.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

impl Frame {
    pub fn identity() -> Self {
        Self {
            rotation: Matrix3::identity(),
            translation: Vector3::zeros(),
        }
    }
    pub fn to_world(&self, grid: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * grid + self.translation
    }
    pub fn to_grid(&self, world: &Vector3<f64>) -> Vector3<f64> {
        self.rotation.transpose() * (world - self.translation)
    }
    /// A direction (force, gravity, displacement) from world to grid frame.
    pub fn vector_to_grid(&self, world: &Vector3<f64>) -> Vector3<f64> {
        self.rotation.transpose() * world
    }
    pub fn vector_to_world(&self, grid: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * grid
    }
}

/// Upper bound on voxels a volume may have (memory guard). `INCISE_MAX_VOXELS` overrides it.
pub fn max_voxels() -> usize {
    incise_msgs::limits::VOXELS.get() as usize
}

/// A label volume. `labels` is x-fastest: index = i + nx·(j + ny·k).
#[derive(Clone, Debug)]
pub struct LabelVolume {
    pub dims: [usize; 3],
    /// Voxel size along each grid axis, metres.
    pub spacing: [f64; 3],
    pub frame: Frame,
    pub labels: Vec<u32>,
}

impl LabelVolume {
    /// `Ok` when some voxel holds a label: an all-zero map has no tissue, and simulating it would
    /// "succeed" with no elements and a mass of zero.
    pub fn has_tissue(&self) -> Result<(), VolumeError> {
        if self.labels.iter().any(|&l| l != 0) {
            Ok(())
        } else {
            Err(VolumeError::NoTissue(self.labels.len()))
        }
    }

    /// An empty volume, after checking dimensions and spacing.
    pub fn new(dims: [usize; 3], spacing: [f64; 3], frame: Frame) -> Result<Self, VolumeError> {
        check_dims(dims)?;
        for (axis, &s) in spacing.iter().enumerate() {
            if !(s.is_finite() && s > 0.0 && s < 1e3) {
                return Err(VolumeError::Spacing { axis, value: s });
            }
        }
        let n = dims[0] * dims[1] * dims[2];
        Ok(Self {
            dims,
            spacing,
            frame,
            labels: vec![0; n],
        })
    }

    #[inline]
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.dims[0] * (j + self.dims[1] * k)
    }
    #[inline]
    pub fn coords(&self, idx: usize) -> [usize; 3] {
        let nx = self.dims[0];
        let ny = self.dims[1];
        [idx % nx, (idx / nx) % ny, idx / (nx * ny)]
    }
    #[inline]
    pub fn label(&self, i: usize, j: usize, k: usize) -> u32 {
        self.labels[self.index(i, j, k)]
    }
    pub fn voxel_volume(&self) -> f64 {
        self.spacing[0] * self.spacing[1] * self.spacing[2]
    }
    /// Number of voxels of each non-zero label.
    pub fn label_counts(&self) -> BTreeMap<u32, usize> {
        let mut m = BTreeMap::new();
        for &l in &self.labels {
            if l != 0 {
                *m.entry(l).or_insert(0) += 1;
            }
        }
        m
    }
    pub fn non_empty(&self) -> usize {
        self.labels.iter().filter(|&&l| l != 0).count()
    }
    /// Grid-frame centre of voxel (i, j, k).
    pub fn voxel_centre(&self, p: [usize; 3]) -> Vector3<f64> {
        Vector3::new(
            (p[0] as f64 + 0.5) * self.spacing[0],
            (p[1] as f64 + 0.5) * self.spacing[1],
            (p[2] as f64 + 0.5) * self.spacing[2],
        )
    }
    /// The voxel containing a grid-frame point, if inside the grid.
    pub fn voxel_at(&self, q: &Vector3<f64>) -> Option<[usize; 3]> {
        let mut p = [0usize; 3];
        for d in 0..3 {
            let f = q[d] / self.spacing[d];
            if !(f >= 0.0 && f < self.dims[d] as f64) {
                return None;
            }
            p[d] = f as usize;
        }
        Some(p)
    }
}

/// The up-to-six face neighbours (6-connectivity) of voxel `p` inside a grid of `dims`.
pub fn face_neighbours(p: [usize; 3], dims: [usize; 3]) -> impl Iterator<Item = [usize; 3]> {
    (0..6).filter_map(move |k| {
        let (d, up) = (k / 2, k % 2 == 1);
        let mut n = p;
        if up {
            if p[d] + 1 >= dims[d] {
                return None;
            }
            n[d] += 1;
        } else {
            if p[d] == 0 {
                return None;
            }
            n[d] -= 1;
        }
        Some(n)
    })
}

/// Linear index (x fastest) of `p` in a grid of `dims`.
#[inline]
pub fn linear(p: [usize; 3], dims: [usize; 3]) -> usize {
    p[0] + dims[0] * (p[1] + dims[1] * p[2])
}

pub(crate) fn check_dims(dims: [usize; 3]) -> Result<(), VolumeError> {
    if dims.contains(&0) {
        return Err(VolumeError::Dimensions {
            dims,
            why: "every dimension must be at least 1".into(),
        });
    }
    let n = dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    match n {
        Some(n) if n <= max_voxels() => Ok(()),
        _ => Err(VolumeError::Dimensions {
            dims,
            why: format!(
                "more than {} voxels (memory guard; set INCISE_MAX_VOXELS to raise it)",
                max_voxels()
            ),
        }),
    }
}
