//! The trilinear hexahedron on an axis-aligned box: stiffness, consistent mass, the
//! interpolation matrix H of paper eq. (1)/(4), and the condensation product Hᵀ A H.
//!
//! Corner numbering: corner `a ∈ 0..8` sits at `(a & 1, (a >> 1) & 1, (a >> 2) & 1)` of the
//! unit cube — the same bit order (x lowest, z highest) as the octree index of paper eq. (6),
//! so child `i` of an octree node is also corner `i` of the parent's sub-grid.
//! Degrees of freedom: `3 * corner + component`.

use nalgebra::{Matrix3, SMatrix, Vector3};

/// A 24×24 element matrix (8 corners × 3 components).
pub type Mat24 = SMatrix<f64, 24, 24>;

/// Offset of corner `a` in the unit cube.
#[inline]
pub fn corner(a: usize) -> [usize; 3] {
    [a & 1, (a >> 1) & 1, (a >> 2) & 1]
}

/// Isotropic linear-elastic constitutive matrix (Voigt: xx, yy, zz, xy, yz, zx; engineering shear).
fn elasticity(e: f64, nu: f64) -> SMatrix<f64, 6, 6> {
    let lambda = e * nu / ((1.0 + nu) * (1.0 - 2.0 * nu));
    let mu = e / (2.0 * (1.0 + nu));
    let mut d = SMatrix::<f64, 6, 6>::zeros();
    for i in 0..3 {
        for j in 0..3 {
            d[(i, j)] = lambda;
        }
        d[(i, i)] = lambda + 2.0 * mu;
        d[(i + 3, i + 3)] = mu;
    }
    d
}

/// Gradient (in metres⁻¹) of the shape function of corner `a` at unit-cube point `u`.
#[inline]
pub fn shape_gradient(a: usize, u: [f64; 3], h: [f64; 3]) -> Vector3<f64> {
    let c = corner(a);
    let n1 = |d: usize| if c[d] == 1 { u[d] } else { 1.0 - u[d] };
    let dn1 = |d: usize| if c[d] == 1 { 1.0 } else { -1.0 };
    Vector3::new(
        dn1(0) * n1(1) * n1(2) / h[0],
        n1(0) * dn1(1) * n1(2) / h[1],
        n1(0) * n1(1) * dn1(2) / h[2],
    )
}

/// Trilinear weight of corner `a` at unit-cube point `u`.
#[inline]
pub fn shape_value(a: usize, u: [f64; 3]) -> f64 {
    let c = corner(a);
    (0..3)
        .map(|d| if c[d] == 1 { u[d] } else { 1.0 - u[d] })
        .product()
}

/// All eight shape functions at `u`: [`shape_value`]'s products, (x·y)·z, the four x·y shared.
#[inline]
pub fn shape_values(u: [f64; 3]) -> [f64; 8] {
    let t = |d: usize| [1.0 - u[d], u[d]];
    let (x, y, z) = (t(0), t(1), t(2));
    let xy = [x[0] * y[0], x[1] * y[0], x[0] * y[1], x[1] * y[1]];
    std::array::from_fn(|a| xy[a & 3] * z[a >> 2])
}

/// Stiffness of one box element of size `h` (m), 2×2×2 Gauss quadrature. For a trilinear field
/// the integrand is at most cubic per axis, so this is exact — which is why condensing eight
/// full children reproduces the parent exactly (paper eq. 2).
pub fn stiffness(h: [f64; 3], young_modulus: f64, poisson_ratio: f64) -> Mat24 {
    let d = elasticity(young_modulus, poisson_ratio);
    let g = 0.5 / 3f64.sqrt();
    let pts = [0.5 - g, 0.5 + g];
    let w = h[0] * h[1] * h[2] / 8.0;
    let mut k = Mat24::zeros();
    for &ux in &pts {
        for &uy in &pts {
            for &uz in &pts {
                let mut b = SMatrix::<f64, 6, 24>::zeros();
                for a in 0..8 {
                    let gr = shape_gradient(a, [ux, uy, uz], h);
                    let c = 3 * a;
                    b[(0, c)] = gr.x;
                    b[(1, c + 1)] = gr.y;
                    b[(2, c + 2)] = gr.z;
                    b[(3, c)] = gr.y;
                    b[(3, c + 1)] = gr.x;
                    b[(4, c + 1)] = gr.z;
                    b[(4, c + 2)] = gr.y;
                    b[(5, c)] = gr.z;
                    b[(5, c + 2)] = gr.x;
                }
                k += b.transpose() * d * b * w;
            }
        }
    }
    // exact symmetry (quadrature round-off would otherwise leave 1e-17 asymmetries)
    let kt = k.transpose();
    (k + kt) * 0.5
}

/// Consistent mass of a box of density `rho`: the tensor product of the 1-D [1/3 1/6; 1/6 1/3].
pub fn mass(h: [f64; 3], rho: f64) -> Mat24 {
    let m1 = |p: usize, q: usize| if p == q { 1.0 / 3.0 } else { 1.0 / 6.0 };
    let vol = h[0] * h[1] * h[2];
    let mut m = Mat24::zeros();
    for a in 0..8 {
        for b in 0..8 {
            let (ca, cb) = (corner(a), corner(b));
            let s = rho * vol * m1(ca[0], cb[0]) * m1(ca[1], cb[1]) * m1(ca[2], cb[2]);
            for c in 0..3 {
                m[(3 * a + c, 3 * b + c)] = s;
            }
        }
    }
    m
}

/// Interpolation weights W of paper eq. (1)/(4): `W[i][a]` is the weight of parent corner `a`
/// at corner `i` of the child box at integer `offset` in a parent divided into `span`³ children.
/// H = W ⊗ I₃.
pub fn interpolation(offset: [usize; 3], span: usize) -> [[f64; 8]; 8] {
    let mut w = [[0.0; 8]; 8];
    let s = span as f64;
    for (i, row) in w.iter_mut().enumerate() {
        let c = corner(i);
        let u = [
            (offset[0] + c[0]) as f64 / s,
            (offset[1] + c[1]) as f64 / s,
            (offset[2] + c[2]) as f64 / s,
        ];
        for (a, wa) in row.iter_mut().enumerate() {
            *wa = shape_value(a, u);
        }
    }
    w
}

/// `acc += scale · Hᵀ A H` with H = W ⊗ I₃ (paper eq. 1, 4, and with negative scale eq. 5).
/// Uses the Kronecker structure: two 8-wide contractions instead of dense 24³ products.
pub fn condense_into(acc: &mut Mat24, a: &Mat24, w: &[[f64; 8]; 8], scale: f64) {
    // T = A (W ⊗ I): T[(3i+ci, 3b+cb)] = Σ_j A[(3i+ci, 3j+cb)] W[j][b]
    let mut t = [[0.0f64; 24]; 24]; // t[col][row]
    for b in 0..8 {
        for j in 0..8 {
            let wjb = w[j][b];
            if wjb == 0.0 {
                continue;
            }
            for cb in 0..3 {
                let col = a.column(3 * j + cb);
                let tc = &mut t[3 * b + cb];
                for r in 0..24 {
                    tc[r] += col[r] * wjb;
                }
            }
        }
    }
    // acc += scale (W ⊗ I)ᵀ T: [(3a+ca, col)] += Σ_i W[i][a] T[(3i+ca, col)]
    for (col, tc) in t.iter().enumerate() {
        for pa in 0..8 {
            let mut s = [0.0f64; 3];
            for i in 0..8 {
                let wia = w[i][pa];
                if wia == 0.0 {
                    continue;
                }
                for ca in 0..3 {
                    s[ca] += wia * tc[3 * i + ca];
                }
            }
            for ca in 0..3 {
                acc[(3 * pa + ca, col)] += scale * s[ca];
            }
        }
    }
}

/// Deformation gradient at the element centre from the 8 deformed corner positions, for a box of
/// size `h`: F = Σ_a x_a ⊗ ∇N_a(centre). At rest F = I.
pub fn centre_deformation_gradient(x: &[Vector3<f64>; 8], h: [f64; 3]) -> Matrix3<f64> {
    deformation_gradient_at(x, [0.5; 3], h)
}

/// Deformation gradient at unit-cube point `u`: F = Σ_a x_a ⊗ ∇N_a(u). Exact (= I at rest, the
/// same F) for an affine motion at any `u`; for any other it is the motion's gradient there.
pub fn deformation_gradient_at(x: &[Vector3<f64>; 8], u: [f64; 3], h: [f64; 3]) -> Matrix3<f64> {
    let mut f = Matrix3::zeros();
    for (a, xa) in x.iter().enumerate() {
        f += xa * shape_gradient(a, u, h).transpose();
    }
    f
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stiffness_annihilates_rigid_modes_and_is_psd() {
        let k = stiffness([0.01, 0.02, 0.015], 5000.0, 0.3);
        // translations
        for d in 0..3 {
            let mut u = SMatrix::<f64, 24, 1>::zeros();
            for a in 0..8 {
                u[3 * a + d] = 1.0;
            }
            assert!((k * u).norm() < 1e-9 * k.norm());
        }
        // infinitesimal rotation about z: u = (-y, x, 0)
        let h = [0.01, 0.02, 0.015];
        let mut u = SMatrix::<f64, 24, 1>::zeros();
        for a in 0..8 {
            let c = corner(a);
            u[3 * a] = -(c[1] as f64) * h[1];
            u[3 * a + 1] = c[0] as f64 * h[0];
        }
        assert!((k * u).norm() < 1e-9 * k.norm() * 0.02);
        let eig = k.symmetric_eigenvalues();
        let zero = eig.iter().filter(|e| e.abs() < 1e-9 * k.norm()).count();
        assert_eq!(zero, 6, "exactly six rigid modes");
        assert!(eig.iter().all(|&e| e > -1e-9 * k.norm()));
    }

    #[test]
    fn uniform_strain_energy_matches_continuum() {
        // u_x = eps * x on a box: energy = 1/2 (lambda + 2 mu) eps^2 V
        let (e, nu, h) = (1000.0, 0.25, [0.5, 1.0, 2.0]);
        let k = stiffness(h, e, nu);
        let eps = 1e-3;
        let mut u = SMatrix::<f64, 24, 1>::zeros();
        for a in 0..8 {
            u[3 * a] = eps * corner(a)[0] as f64 * h[0];
        }
        let energy = 0.5 * (u.transpose() * k * u)[0];
        let lambda = e * nu / ((1.0 + nu) * (1.0 - 2.0 * nu));
        let mu = e / (2.0 * (1.0 + nu));
        let expect = 0.5 * (lambda + 2.0 * mu) * eps * eps * h[0] * h[1] * h[2];
        assert!((energy - expect).abs() < 1e-12 * expect.max(1e-30) + 1e-18);
    }

    #[test]
    fn mass_sums_to_rho_v() {
        let m = mass([0.1, 0.2, 0.3], 1000.0);
        let total: f64 = (0..8)
            .flat_map(|a| (0..8).map(move |b| (a, b)))
            .map(|(a, b)| m[(3 * a, 3 * b)])
            .sum();
        assert!((total - 1000.0 * 0.006).abs() < 1e-12);
    }

    #[test]
    fn interpolation_rows_are_partitions_of_unity() {
        let w = interpolation([1, 2, 3], 4);
        for row in &w {
            assert!((row.iter().sum::<f64>() - 1.0).abs() < 1e-15);
        }
        let id = interpolation([0, 0, 0], 1);
        for (i, row) in id.iter().enumerate() {
            for (a, &v) in row.iter().enumerate() {
                assert_eq!(v, if i == a { 1.0 } else { 0.0 });
            }
        }
    }

    #[test]
    fn eight_children_condense_to_the_parent_exactly() {
        // paper eq. (2): K_(1) = 2 K_(0) for a full node; and the parent computed directly agrees
        let h = [0.01, 0.01, 0.02];
        let k0 = stiffness(h, 3000.0, 0.4);
        let mut acc = Mat24::zeros();
        for i in 0..8 {
            condense_into(&mut acc, &k0, &interpolation(corner(i), 2), 1.0);
        }
        let parent = stiffness([0.02, 0.02, 0.04], 3000.0, 0.4);
        assert!((acc - parent).norm() < 1e-12 * parent.norm());
        assert!((acc - k0 * 2.0).norm() < 1e-12 * parent.norm());
        let m0 = mass(h, 1000.0);
        let mut macc = Mat24::zeros();
        for i in 0..8 {
            condense_into(&mut macc, &m0, &interpolation(corner(i), 2), 1.0);
        }
        assert!((macc - m0 * 8.0).norm() < 1e-12 * macc.norm()); // eq. (3)
    }

    #[test]
    fn rest_deformation_gradient_is_identity() {
        let h = [0.3, 0.2, 0.1];
        let x: [Vector3<f64>; 8] = std::array::from_fn(|a| {
            let c = corner(a);
            Vector3::new(
                c[0] as f64 * h[0] + 5.0,
                c[1] as f64 * h[1],
                c[2] as f64 * h[2] - 1.0,
            )
        });
        let f = centre_deformation_gradient(&x, h);
        assert!((f - Matrix3::identity()).norm() < 1e-12);
    }

    #[test]
    fn the_eight_shape_values_are_each_ones_bits() {
        // the embedding streams them together and must give the one-at-a-time positions
        for i in 0..1000u64 {
            let f = |k: u64| ((i * 2654435761 + k * 40503) % 100003) as f64 / 100003.0;
            let u = [f(1), f(2), f(3)];
            let all = shape_values(u);
            for a in 0..8 {
                assert_eq!(
                    all[a].to_bits(),
                    shape_value(a, u).to_bits(),
                    "corner {a} at {u:?}"
                );
            }
            assert!((all.iter().sum::<f64>() - 1.0).abs() < 1e-15);
        }
    }
}
