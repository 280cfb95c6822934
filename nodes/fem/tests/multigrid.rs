//! The multigrid method (issue 16, `Method::PcgMultigrid`) against independent values: the
//! coarsening keeps a cell's separate pieces apart and interpolates linear fields exactly, CG
//! iterations stay flat under refinement where block Jacobi's grow, the solution is the direct
//! solver's, and the contact model's compliance matches the direct factorisation's.

use incise_fem::grid::{BranchedGrid, Material, Materials, NONE};
use incise_fem::mg;
use incise_fem::solver::Method;
use incise_fem::tissue::Tissue;
use incise_fem::tool::{Pose, Tool};
use incise_fem::{phantom, Frame, LabelVolume, Simulation, SolverParams};
use nalgebra::Vector3;

fn gel(e: f64) -> Materials {
    Materials::uniform(Material {
        name: "gel".into(),
        young_modulus: e,
        poisson_ratio: 0.3,
        density: 1000.0,
    })
}

/// Two vertical bars one voxel wide on the diagonal of every 2 × 2 column of voxels: at level 0
/// they share no node (an edge contact is not a material connection), so each coarse cell of
/// 2³ voxels holds two superimposed coarse elements, one per bar, which must stay apart.
#[test]
fn coarsening_keeps_superimposed_pieces_apart_and_reproduces_linear_fields() {
    let mut vol = LabelVolume::new([2, 2, 8], [0.01; 3], Frame::identity()).unwrap();
    for k in 0..8 {
        for (i, j) in [(0, 0), (1, 1)] {
            let idx = vol.index(i, j, k);
            vol.labels[idx] = 1;
        }
    }
    let grid = BranchedGrid::build(&vol, 0, &gel(5e3), &mut |_, _| {});
    assert_eq!(grid.components(), 2);
    let fixed = vec![false; grid.nodes()];
    let sim = Simulation::new(grid, Frame::identity(), SolverParams::default(), fixed);
    let fine = sim.multigrid_mesh();
    let (coarse, p) = mg::coarsen(&fine, 2);
    // four coarse cells up the column, two pieces in each
    assert_eq!(coarse.elements.len(), 8, "{:?}", coarse.elements);
    // the two pieces' coarse nodes are disjoint: two separate stacks of four cells have
    // 2 × (2 × 2 × 5) corners; had the pieces been merged, one stack would have 20
    assert_eq!(
        coarse.lattice.len(),
        40,
        "coarse nodes of two separate pieces"
    );
    let mut coarse_node_of_unknown = vec![NONE; coarse.unknowns];
    for (n, &u) in coarse.unknown.iter().enumerate() {
        if u != NONE {
            coarse_node_of_unknown[u as usize] = n as u32;
        }
    }
    for (n, &u) in fine.unknown.iter().enumerate() {
        if u == NONE {
            continue;
        }
        let row = p.row(u as usize);
        // weights sum to one and reproduce the node's own position: trilinear interpolation
        // is exact for linear fields (rigid translations and rotations among them)
        let sum: f64 = row.iter().map(|(_, w)| w).sum();
        assert!((sum - 1.0).abs() < 1e-12, "weights sum to {sum}");
        let mut pos = [0.0; 3];
        for &(c, w) in row {
            let cn = coarse_node_of_unknown[c as usize] as usize;
            for d in 0..3 {
                pos[d] += w * coarse.lattice[cn][d] as f64;
            }
        }
        for d in 0..3 {
            assert!(
                (pos[d] - fine.lattice[n][d] as f64).abs() < 1e-12,
                "node {n}: interpolated {pos:?}, at {:?}",
                fine.lattice[n]
            );
        }
    }
}

/// A clamped bar with k elements through its thickness (level 0: one element per voxel), one
/// implicit step from rest under gravity.
fn bar(k: usize, method: Method) -> Simulation {
    let vol = phantom::build("box", [8 * k, k, k], [0.02 / k as f64; 3]).unwrap();
    let grid = BranchedGrid::build(&vol, 0, &gel(1e4), &mut |_, _| {});
    let fixed = (0..grid.nodes())
        .map(|i| grid.node_rest(i).x < 1e-12)
        .collect();
    let params = SolverParams {
        method,
        tolerance: 1e-10,
        max_iterations: 20_000,
        multigrid_coarsest: 20,
        ..Default::default()
    };
    Simulation::new(grid, Frame::identity(), params, fixed)
}

#[test]
fn multigrid_iterations_stay_flat_under_refinement_and_agree_with_the_direct_solve() {
    let mut mg_its = Vec::new();
    let mut jacobi_its = Vec::new();
    for k in [2usize, 4, 8] {
        let mut direct = bar(k, Method::Direct);
        let mut multi = bar(k, Method::PcgMultigrid);
        let mut jacobi = bar(k, Method::PcgJacobi);
        direct.step().unwrap();
        let st = multi.step().unwrap();
        mg_its.push(st.solve_stats.iterations);
        jacobi_its.push(jacobi.step().unwrap().solve_stats.iterations);
        assert!(st.solve_stats.residual <= 1e-10, "{:?}", st.solve_stats);
        let scale = direct.max_displacement();
        let diff = (0..direct.x.len())
            .map(|n| (direct.x[n] - multi.x[n]).norm())
            .fold(0.0, f64::max);
        assert!(
            diff < 1e-7 * scale,
            "k = {k}: multigrid differs from direct by {diff:e} m (displacement {scale:e} m)"
        );
    }
    eprintln!("CG iterations at 2, 4, 8 elements through the bar: multigrid {mg_its:?}, block Jacobi {jacobi_its:?}");
    assert!(
        mg_its[2] <= mg_its[0] + 4,
        "multigrid iterations grow with refinement: {mg_its:?}"
    );
    assert!(
        jacobi_its[2] >= 2 * jacobi_its[0],
        "the comparison: block Jacobi's grow ({jacobi_its:?})"
    );
    assert!(
        mg_its[2] * 5 < jacobi_its[2],
        "{mg_its:?} vs {jacobi_its:?}"
    );
}

/// The contact model's 6×6 stiffness (the tissue's compliance in series with the penalty
/// springs) from multigrid CG against the direct factorisation's, the same pose and history.
#[test]
fn the_multigrid_compliance_matches_the_direct_one() {
    let tissue = |method: Method| {
        let vol = phantom::build("box", [12, 12, 6], [0.004; 3]).unwrap();
        let grid = BranchedGrid::build(&vol, 1, &gel(5e3), &mut |_, _| {});
        let fixed = (0..grid.nodes())
            .map(|i| grid.node_rest(i).z < 1e-9)
            .collect();
        let params = SolverParams {
            gravity: Vector3::zeros(),
            rayleigh_mass: 50.0,
            method,
            // coarse levels even on this small block
            multigrid_coarsest: 10,
            ..Default::default()
        };
        let sim = Simulation::new(grid, Frame::identity(), params, fixed);
        Tissue::new(sim, Tool::sphere(0.01, 0.0, 1e7))
    };
    let mut a = tissue(Method::PcgFactor);
    let mut b = tissue(Method::PcgMultigrid);
    let pose = Pose::at(Vector3::new(0.024, 0.024, 0.024 + 0.0085));
    for _ in 0..60 {
        a.step(pose).unwrap();
        b.step(pose).unwrap();
    }
    assert!(
        b.sim.multigrid_levels().len() >= 2,
        "coarse levels: {:?}",
        b.sim.multigrid_levels()
    );
    let (ka, kb) = (a.model().stiffness, b.model().stiffness);
    let kp = a.model().penalty_stiffness;
    eprintln!(
        "k_zz direct {:.4} N/m, multigrid {:.4} N/m (penalty {:.1})",
        ka[(2, 2)],
        kb[(2, 2)],
        kp[(2, 2)]
    );
    assert!(
        ka[(2, 2)] < 0.9 * kp[(2, 2)],
        "the tissue's compliance counts"
    );
    // the variational form's error is quadratic in CG's (5·10⁻³ there): measured 1.1·10⁻⁶; the
    // linear form HᵀX̃ from the same solves is off by 5.0·10⁻⁴ (this fails without the form)
    let err = (ka - kb).norm() / ka.norm();
    eprintln!("6×6 stiffness: multigrid against direct {err:.2e} (relative)");
    assert!(err < 1e-4, "stiffness differs by {err:e} (relative)");
}
