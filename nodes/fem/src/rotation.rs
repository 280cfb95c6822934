//! Rotation extraction for the corotational hexahedron.
//!
//! We use the iterative method of Müller, Bender, Chentanez and Macklin, "A Robust Method to
//! Extract the Rotational Part of Deformations" (MIG 2016), on the deformation gradient at the
//! element centre, warm-started from the previous step's rotation. Why: it always returns a proper
//! rotation (no reflection even for an inverted element, unlike a plain polar decomposition
//! through SVD), converges in a few iterations when warm-started (Newton's step near the
//! answer; cheaper than SVD or Gram–Schmidt on edges), and depends on all eight corners
//! symmetrically (unlike SOFA's edge-based "large" frame, which favours one corner).

use nalgebra::{Matrix3, UnitQuaternion, Vector3};

/// Below this angle (rad) of Müller's step, and where the rotation is a maximum of tr(Rᵀ F),
/// the step is Newton's instead (see `extract`).
const NEWTON_BELOW: f64 = 0.1;

/// Rotate `q` in place towards the rotational part of `f`.
///
/// Müller et al.'s step ω = Σ rᵢ × fᵢ / |Σ rᵢ · fᵢ| (their eq. 9) is robust from any start, but
/// near the answer it takes only part of the way: with M = Rᵀ F and S its symmetric part, the
/// axial vector v = Σ eᵢ × mᵢ of M's skew part is −(tr(S) I − S) δ for a rotation δ away from
/// the polar rotation (from [δ]× S + S [δ]× = [(tr(S) I − S) δ]×), so dividing by tr(S) leaves
/// S δ / tr(S), a third of the error when S ≈ I: ~17 iterations from a warm start to 10⁻¹².
/// Newton's step solves H ω = v with H = tr(S) I − S instead, which converges quadratically
/// (3–4 iterations). H is positive definite exactly where R is a local maximum of tr(Rᵀ F)
/// (the polar rotation of a non-inverted element, its sign-corrected one for an inverted
/// element is not); elsewhere, and for steps longer than `NEWTON_BELOW`, Müller's step keeps
/// its robustness. Both stop at the same fixed point v = 0.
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
        let mut omega = num / (den.abs() + 1e-9);
        let w = omega.norm();
        if !(w > 1e-12) {
            break;
        }
        if w < NEWTON_BELOW && den > 0.0 {
            let m = r.transpose() * f;
            let h = Matrix3::identity() * den - (m + m.transpose()) * 0.5;
            if let Some(ch) = h.cholesky() {
                omega = r * ch.solve(&(r.transpose() * num));
            }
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

    /// Warm-started a few hundredths of a radian away (a step's motion), Newton's step reaches
    /// the polar rotation (SVD) to 10⁻¹² in four iterations; Müller's alone leaves ~S δ / tr(S)
    /// of the error each time (still ~10⁻⁴ rad after four).
    #[test]
    fn warm_start_converges_quadratically() {
        let s = Matrix3::new(1.3, 0.2, 0.0, 0.2, 0.8, 0.1, 0.0, 0.1, 1.05);
        for (i, axis) in [(1.0, 0.2, -0.4), (-0.3, 1.0, 0.5), (0.1, -0.2, 1.0)]
            .into_iter()
            .enumerate()
        {
            let r = UnitQuaternion::from_euler_angles(0.3 * i as f64, -0.8, 1.4);
            let f = r.to_rotation_matrix().into_inner() * s;
            let svd = f.svd(true, true);
            let want = svd.u.unwrap() * svd.v_t.unwrap();
            let off = Vector3::new(axis.0, axis.1, axis.2).normalize() * 0.04;
            let mut q = UnitQuaternion::from_scaled_axis(off) * r;
            extract(&f, &mut q, 4);
            let got = q.to_rotation_matrix().into_inner();
            assert!((got - want).norm() < 1e-12, "{i}: {}", (got - want).norm());
        }
    }

    /// The rotation that invertible FEM (Irving, Teran & Fedkiw 2004) takes for an inverted
    /// element: the polar decomposition through the SVD F = U Σ Vᵀ with the sign of the
    /// smallest singular value moved into Σ, so R = U diag(1, 1, det(U Vᵀ)) Vᵀ is proper.
    fn sign_corrected_polar(f: &Matrix3<f64>) -> Matrix3<f64> {
        let svd = f.svd(true, true);
        let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
        // nalgebra's singular values are sorted descending: the last is the smallest
        let mut d = Matrix3::identity();
        d[(2, 2)] = (u * vt).determinant().signum();
        u * d * vt
    }

    /// A unit hexahedron turned by `q` and squashed through itself along its own z: the top face
    /// at −`depth` below the bottom one (an inverted element, F = Q diag(1, 1, −depth)).
    fn inverted_hex(q: &UnitQuaternion<f64>, depth: f64) -> ([Vector3<f64>; 8], [Vector3<f64>; 8]) {
        let rest: [Vector3<f64>; 8] = std::array::from_fn(|a| {
            let c = crate::hex::corner(a);
            Vector3::new(c[0] as f64, c[1] as f64, c[2] as f64)
        });
        let x = rest.map(|p| q * Vector3::new(p.x, p.y, -depth * p.z));
        (rest, x)
    }

    /// The corotated elastic force's power towards the element's rest shape in its own
    /// (rotated) frame, Σ_a f_a · (Q X_a − x_a) with f = −R K (Rᵀ x − X) (paper eq. 4's warped
    /// stiffness, as `Simulation` applies it): > 0 pushes the element out of its inversion.
    fn power_towards_rest(r: &Matrix3<f64>, q: &UnitQuaternion<f64>, depth: f64) -> f64 {
        let (rest, x) = inverted_hex(q, depth);
        let k = crate::hex::stiffness([1.0; 3], 1000.0, 0.3);
        let mut u = nalgebra::SMatrix::<f64, 24, 1>::zeros();
        for a in 0..8 {
            let d = r.transpose() * (x[a] - x[0]) - (rest[a] - rest[0]);
            u.fixed_rows_mut::<3>(3 * a).copy_from(&d);
        }
        let fl = k * u;
        (0..8)
            .map(|a| (-(r * fl.fixed_rows::<3>(3 * a))).dot(&(q * rest[a] - x[a])))
            .sum()
    }

    #[test]
    fn inverted_element_gets_the_sign_corrected_rotation_and_is_pushed_back() {
        let q = UnitQuaternion::from_euler_angles(0.4, -0.3, 0.7);
        for depth in [0.2, 0.5, 0.8] {
            let (_, x) = inverted_hex(&q, depth);
            let f = crate::hex::centre_deformation_gradient(&x, [1.0; 3]);
            assert!(f.determinant() < 0.0, "depth {depth}: not inverted");
            // warm-started from the rest (identity), as after a step that inverted it
            let mut got = UnitQuaternion::identity();
            extract(&f, &mut got, 200);
            let r = got.to_rotation_matrix().into_inner();
            assert!((r.determinant() - 1.0).abs() < 1e-12);
            let want = sign_corrected_polar(&f);
            assert!(
                (r - want).norm() < 1e-6,
                "depth {depth}: {r} vs the sign-corrected polar {want}"
            );
            assert!(
                power_towards_rest(&r, &q, depth) > 0.0,
                "depth {depth}: the element is not pushed out of its inversion"
            );
            // what the fix is for: a plain polar decomposition (U Vᵀ) is a reflection here,
            // and with it the element is pushed further into its mirror image
            let svd = f.svd(true, true);
            let polar = svd.u.unwrap() * svd.v_t.unwrap();
            assert!(polar.determinant() < 0.0);
            assert!(
                power_towards_rest(&polar, &q, depth) < 0.0,
                "depth {depth}: the reflection would push it back too"
            );
        }
    }
}
