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
        // CT/MRI-like anisotropy: fine in-plane, thick slices (elements become boxes)
        "liver" => ([88, 64, 12], [0.004, 0.004, 0.008]),
        "breast" => ([184, 136, 24], [0.0015, 0.0015, 0.004]),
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
    let in_y = if n[1] >= 3 {
        y >= 1 && y + 1 < n[1]
    } else {
        true
    };
    let arm = (x >= 1 && x + 1 < half) || (x > half && x + 1 < n[0]);
    let bend = z < (n[2] / 4).max(1) && x >= 1 && x + 1 < n[0];
    (in_y && (arm || bend)) as u32
}

/// A two-lobed wedge: a thick right lobe tapering into a thin left lobe, an interlobar fissure
/// (which makes the branched grid superimpose elements across it), and a stiffer vessel through
/// the right lobe. Thickness is along z (thick CT-like slices).
fn liver(u: [f64; 3], _p: [usize; 3], _n: [usize; 3]) -> u32 {
    // the organ floats above the bottom of the volume, as in a scan's field of view
    let w = (u[2] - 0.25) / 0.75;
    let lobe = |c: [f64; 2], r: [f64; 2], t: f64| {
        let e = ((u[0] - c[0]) / r[0]).powi(2) + ((u[1] - c[1]) / r[1]).powi(2);
        if e < 1.0 {
            t * (1.0 - e).sqrt()
        } else {
            0.0
        }
    };
    let thickness = lobe([0.33, 0.5], [0.30, 0.42], 0.9).max(lobe([0.72, 0.42], [0.26, 0.30], 0.4));
    let fissure = (0.585..0.615).contains(&u[0]) && u[1] > 0.45;
    if w < 0.0 || w >= thickness || fissure {
        return 0;
    }
    let vessel = (u[1] - 0.5).abs() < 0.05 && (w - 0.2).abs() < 0.1 && (0.1..0.55).contains(&u[0]);
    if vessel {
        2
    } else {
        1
    }
}

/// A patch of the anterior chest wall (pectoral muscle, 2 voxels thick over the whole footprint)
/// carrying a half-ellipsoid breast mound of fat with a fibroglandular core.
fn breast(_u: [f64; 3], p: [usize; 3], n: [usize; 3]) -> u32 {
    let wall = (n[2] / 12).max(1);
    if p[2] < wall {
        return 3;
    }
    let centre = [n[0] as f64 / 2.0, n[1] as f64 / 2.0];
    let a = 0.43 * n[0].min(n[1]) as f64 / 2.0 * 1.25;
    let c = 0.75 * n[2] as f64;
    let (x, y, z) = (
        p[0] as f64 + 0.5 - centre[0],
        p[1] as f64 + 0.5 - centre[1],
        p[2] as f64 + 0.5 - wall as f64,
    );
    let e = (x / a).powi(2) + (y / a).powi(2) + (z / c).powi(2);
    if e > 1.0 {
        return 0;
    }
    let g = (x / (0.6 * a)).powi(2) + (y / (0.6 * a)).powi(2) + ((z - 0.3 * c) / (0.5 * c)).powi(2);
    if g <= 1.0 {
        2
    } else {
        1
    }
}
