//! Built-in procedural phantoms. Voxel (i, j, k) spans [i·h, (i+1)·h) from origin 0 (grid frame =
//! world frame). Shapes are defined on the unit cube scaled to `size`, so any size works; the
//! defaults reproduce the paper's scales (liver ≈ 13k voxels / ≈ 104 elements at 3 levels, breast
//! ≈ 97k voxels / ≈ 519 elements at 3 levels, paper §4.1).
//!
//! Labels: box, sphere, u-tube: 1. liver: 1 parenchyma, 2 a portal-vein-like vessel.
//! breast: 1 fat, 2 fibroglandular tissue, 3 pectoral muscle (the chest wall).

use crate::error::VolumeError;
use crate::volume::{Frame, LabelVolume};

/// The phantom names accepted by `[volume] phantom`.
pub const NAMES: [&str; 5] = ["box", "sphere", "u-tube", "liver", "breast"];

/// Default size (voxels) and voxel size (m) of each phantom.
pub fn defaults(name: &str) -> Option<([usize; 3], [f64; 3])> {
    Some(match name {
        "box" => ([16, 4, 4], [0.005; 3]),
        "sphere" => ([16, 16, 16], [0.005; 3]),
        "u-tube" => ([8, 4, 24], [0.005; 3]),
        "liver" => ([64, 44, 20], [0.004, 0.004, 0.004]),
        // MRI-like anisotropy: fine in-plane, thick slices (elements become boxes)
        "breast" => ([128, 128, 16], [0.0015, 0.0015, 0.004]),
        _ => return None,
    })
}

/// Build phantom `name` with `size` voxels of `voxel` metres.
pub fn build(name: &str, size: [usize; 3], voxel: [f64; 3]) -> Result<LabelVolume, VolumeError> {
    let f: fn([f64; 3], [usize; 3], [usize; 3]) -> u32 = match name {
        "box" => |_, _, _| 1,
        "sphere" => |u, _, _| {
            let r2: f64 = u.iter().map(|c| (c - 0.5) * (c - 0.5)).sum();
            (r2 <= 0.25) as u32
        },
        "u-tube" => u_tube,
        "liver" => liver,
        "breast" => breast,
        other => return Err(VolumeError::UnknownPhantom(other.to_string())),
    };
    let mut vol = LabelVolume::new(size, voxel, Frame::identity())?;
    for k in 0..size[2] {
        for j in 0..size[1] {
            for i in 0..size[0] {
                let u = [
                    (i as f64 + 0.5) / size[0] as f64,
                    (j as f64 + 0.5) / size[1] as f64,
                    (k as f64 + 0.5) / size[2] as f64,
                ];
                let idx = vol.index(i, j, k);
                vol.labels[idx] = f(u, [i, j, k], size);
            }
        }
    }
    Ok(vol)
}

/// A U: two vertical arms joined by a bend in the bottom quarter (paper Fig. 3). With the default
/// 8×4×24 and 3 levels the arms (x ∈ [1,3) and [5,7)) share every coarse cell above the bend.
fn u_tube(_u: [f64; 3], p: [usize; 3], n: [usize; 3]) -> u32 {
    let (x, y, z) = (p[0], p[1], p[2]);
    let half = n[0] / 2;
    let in_y = if n[1] >= 3 { y >= 1 && y + 1 < n[1] } else { true };
    let arm = (x >= 1 && x + 1 < half) || (x > half && x + 1 < n[0]);
    let bend = z < (n[2] / 4).max(1) && x >= 1 && x + 1 < n[0];
    (in_y && (arm || bend)) as u32
}

fn ellipsoid(u: [f64; 3], c: [f64; 3], r: [f64; 3]) -> f64 {
    (0..3).map(|d| ((u[d] - c[d]) / r[d]).powi(2)).sum()
}

/// A flattened two-lobed wedge with a notch between the lobes and a vessel through the right lobe.
fn liver(u: [f64; 3], _p: [usize; 3], _n: [usize; 3]) -> u32 {
    // thickness tapers from the right lobe (x small) to the left lobe (x large)
    let right = ellipsoid(u, [0.34, 0.52, 0.5], [0.33, 0.46, 0.48]) <= 1.0;
    let left = ellipsoid(u, [0.74, 0.42, 0.62], [0.25, 0.30, 0.30]) <= 1.0;
    let taper = u[2] <= 0.95 - 0.55 * u[0];
    let notch = ellipsoid(u, [0.60, 0.95, 0.5], [0.06, 0.30, 1.0]) <= 1.0; // interlobar fissure
    if !((right || left) && taper && !notch) {
        return 0;
    }
    let vessel = ((u[1] - 0.5).powi(2) / 0.0036 + (u[2] - 0.32).powi(2) / 0.01) <= 1.0 && u[0] > 0.12 && u[0] < 0.62;
    if vessel {
        2
    } else {
        1
    }
}

/// A half-ellipsoid mound (fat) with an inner fibroglandular cone, on a pectoral slab.
fn breast(u: [f64; 3], _p: [usize; 3], _n: [usize; 3]) -> u32 {
    let muscle = u[2] < 0.125;
    let r2 = ((u[0] - 0.5) / 0.5).powi(2) + ((u[1] - 0.5) / 0.5).powi(2);
    if muscle {
        return if r2 <= 1.0 { 3 } else { 0 };
    }
    let h = (u[2] - 0.125) / 0.875;
    if r2 + h * h > 1.0 {
        return 0;
    }
    let gland = ((u[0] - 0.5) / 0.3).powi(2) + ((u[1] - 0.5) / 0.3).powi(2) + ((h - 0.25) / 0.55).powi(2) <= 1.0;
    if gland {
        2
    } else {
        1
    }
}
