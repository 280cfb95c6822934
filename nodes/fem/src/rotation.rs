//! Rotation extraction for the corotational hexahedron.
//!
//! We use the iterative method of Müller, Bender, Chentanez and Macklin, "A Robust Method to
//! Extract the Rotational Part of Deformations" (MIG 2016), on the deformation gradient at the
//! element centre, warm-started from the previous step's rotation. Why: it always returns a proper
//! rotation (no reflection even for an inverted element, unlike a plain polar decomposition
//! through SVD), converges in one or two iterations when warm-started (cheaper than SVD or
//! Gram–Schmidt on edges), and depends on all eight corners symmetrically (unlike SOFA's
//! edge-based "large" frame, which favours one corner).

use nalgebra::{Matrix3, UnitQuaternion, Vector3};

/// Rotate `q` in place towards the rotational part of `f`.
pub fn extract(f: &Matrix3<f64>, q: &mut UnitQuaternion<f64>, max_iter: usize) {
    for _ in 0..max_iter {
        let r = q.to_rotation_matrix().into_inner();
        let mut num = Vector3::zeros();
        let mut den = 0.0;
        for c in 0..3 {
            let rc = r.column(c);
            let fc = f.column(c);
            num += rc.cross(&fc);
            den += rc.dot(&fc);
        }
        let omega = num / (den.abs() + 1e-9);
        let w = omega.norm();
        if !(w > 1e-12) {
            break;
        }
        *q = UnitQuaternion::from_scaled_axis(omega) * *q;
        q.renormalize();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_rotation_of_stretched_rotation() {
        let r = UnitQuaternion::from_euler_angles(0.7, -1.1, 2.0);
        let s = Matrix3::new(1.2, 0.1, 0.0, 0.1, 0.9, 0.05, 0.0, 0.05, 1.1); // symmetric stretch
        let f = r.to_rotation_matrix().into_inner() * s;
        let mut q = UnitQuaternion::identity();
        extract(&f, &mut q, 100);
        assert!(q.angle_to(&r) < 1e-8, "angle {}", q.angle_to(&r));
    }

    #[test]
    fn inverted_element_still_gives_a_rotation() {
        let f = Matrix3::new(-1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0);
        let mut q = UnitQuaternion::identity();
        extract(&f, &mut q, 50);
        let r = q.to_rotation_matrix().into_inner();
        assert!((r.determinant() - 1.0).abs() < 1e-12);
    }
}
