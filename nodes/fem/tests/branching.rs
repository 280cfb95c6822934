//! The Dynamic Branched Grid (paper §2.1, Fig. 3): superimposed elements, independent motion of
//! branches that share a coarse cell, and coarse connectivity equal to the voxels' connectivity.

use incise_fem::grid::{voxel_components, BranchedGrid, Material, Materials, NONE};
use incise_fem::{Frame, LabelVolume, Scene, Simulation, SolverParams};
use nalgebra::Vector3;
use proptest::prelude::*;

fn mats() -> Materials {
    Materials::uniform(Material {
        name: "m".into(),
        young_modulus: 1e4,
        poisson_ratio: 0.4,
        density: 1000.0,
    })
}

#[test]
fn u_tube_arms_in_one_cell_get_superimposed_elements_and_move_independently() {
    let scene = Scene::load("u-tube").unwrap();
    let mut sim = scene.simulation(&mut |_, _| {}).unwrap();
    let g = &sim.grid;
    // 8×4×24 voxels, 3 levels: cells (0,0,0) bend, (0,0,1) and (0,0,2) both arms
    assert_eq!(g.cells.len(), 3);
    assert_eq!(g.elements.len(), 5);
    assert_eq!(g.superimposed_cells(), 2);
    assert_eq!(g.components(), 1);
    assert_eq!(voxel_components(&scene.volume), 1);
    // which element holds the left arm (x < 4) in the top cell?
    let top: Vec<u32> = g
        .cells
        .iter()
        .find(|(_, v)| v.len() == 2 && g.elements[v[0] as usize].cell[2] == 2)
        .unwrap()
        .1
        .clone();
    let is_left = |e: u32| g.voxel_coords(g.elements[e as usize].voxels[0] as usize)[0] < 4;
    let (left, right) = if is_left(top[0]) {
        (top[0], top[1])
    } else {
        (top[1], top[0])
    };
    // superimposed: same cell, disjoint nodes
    let (ln, rn) = (
        g.elements[left as usize].nodes,
        g.elements[right as usize].nodes,
    );
    assert!(ln.iter().all(|n| !rn.contains(n)));
    // push the left arm's top face sideways (1 mN a node: a bend of millimetres, which a static
    // solve converges on; 50 times that bent the 10 kPa arm by metres, no equilibrium near)
    for a in 4..8 {
        sim.f_ext[ln[a] as usize] = Vector3::new(0.001, 0.0, 0.0);
    }
    sim.solve_static(20).unwrap();
    let left_tip = sim.displacement(ln[7] as usize).norm();
    assert!(left_tip > 1e-4, "left arm moves ({left_tip:e} m)");
    // every node of the right arm stays at rest
    let right_nodes: Vec<usize> = g_arm_nodes(&sim, false);
    let right_max = right_nodes
        .iter()
        .map(|&n| sim.displacement(n).norm())
        .fold(0.0, f64::max);
    assert!(
        right_max <= 1e-12 * left_tip,
        "right arm moved {right_max:e} m"
    );
    // and the same tube on a plain (non-branched) grid would drag the right arm along: with
    // both arms merged into one element per cell the right arm's voxels sit in the pushed element
    let merged = merged_grid_right_arm_motion(&scene.volume);
    assert!(
        merged > 1e-2 * left_tip,
        "a merged grid couples the arms ({merged:e})"
    );
}

/// Nodes of all elements that hold voxels of the left (x < 4) or right arm above the bend.
fn g_arm_nodes(sim: &Simulation, left: bool) -> Vec<usize> {
    let g = &sim.grid;
    let mut v = Vec::new();
    for el in &g.elements {
        if el.cell[2] == 0 {
            continue;
        }
        if (g.voxel_coords(el.voxels[0] as usize)[0] < 4) == left {
            v.extend(el.nodes.iter().map(|&n| n as usize));
        }
    }
    v.sort_unstable();
    v.dedup();
    v
}

/// Motion of the right arm's tip when the grid ignores material connectivity (one element per
/// cell, as in Nesme et al. 2006): fill the gap between the arms in the voxel *connectivity* by
/// building on a volume where the gap is bridged by a single, very soft voxel column.
fn merged_grid_right_arm_motion(vol: &LabelVolume) -> f64 {
    let mut v = vol.clone();
    // bridge the arms at the top of every coarse cell above the bend with label 2 (very soft)
    for k in [15usize, 23] {
        for x in 3..5 {
            for y in 1..3 {
                let i = v.index(x, y, k);
                v.labels[i] = 2;
            }
        }
    }
    let mut m = mats();
    m.list.push(Material {
        name: "bridge".into(),
        young_modulus: 1e-3,
        poisson_ratio: 0.0,
        density: 1e-6,
    });
    m.by_label.insert(2, 1);
    let grid = BranchedGrid::build(&v, 3, &m, &mut |_, _| {});
    assert_eq!(
        grid.superimposed_cells(),
        0,
        "the bridge merges the arms into one element per cell"
    );
    let fixed: Vec<bool> = (0..grid.nodes())
        .map(|n| grid.node_rest(n).z < 0.0401)
        .collect();
    let params = SolverParams {
        gravity: Vector3::zeros(),
        ..Default::default()
    };
    let mut sim = Simulation::new(grid, Frame::identity(), params, fixed);
    let top = sim
        .grid
        .elements
        .iter()
        .position(|e| e.cell[2] == 2)
        .unwrap();
    let nodes = sim.grid.elements[top].nodes;
    for a in [4usize, 6] {
        // the x = 0 side of the top face: the left arm's side
        sim.f_ext[nodes[a] as usize] = Vector3::new(0.001, 0.0, 0.0);
    }
    sim.solve_static(20).unwrap();
    // right arm voxel at the top, x = 6: interpolate its displacement
    sim.probe(Vector3::new(6.5 * 0.005, 2.0 * 0.005, 23.5 * 0.005))
        .unwrap()
        .norm()
}

#[test]
fn two_bars_in_one_cell_are_two_components() {
    let mut vol = LabelVolume::new([4, 4, 8], [0.01; 3], Frame::identity()).unwrap();
    for k in 0..8 {
        for (i, j) in [(0, 0), (3, 3)] {
            let idx = vol.index(i, j, k);
            vol.labels[idx] = 1;
        }
    }
    let g = BranchedGrid::build(&vol, 2, &mats(), &mut |_, _| {});
    assert_eq!(g.elements.len(), 4);
    assert_eq!(g.superimposed_cells(), 2);
    assert_eq!(g.components(), 2);
    assert_eq!(voxel_components(&vol), 2);
}

#[test]
fn diagonal_voxels_do_not_share_nodes_at_level_zero() {
    let mut vol = LabelVolume::new([2, 2, 1], [0.01; 3], Frame::identity()).unwrap();
    for (i, j) in [(0, 0), (1, 1)] {
        let idx = vol.index(i, j, 0);
        vol.labels[idx] = 1;
    }
    let g = BranchedGrid::build(&vol, 0, &mats(), &mut |_, _| {});
    assert_eq!(g.elements.len(), 2);
    assert_eq!(
        g.nodes(),
        16,
        "an edge contact is not a material connection"
    );
    assert_eq!(g.components(), 2);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(40))]
    /// The coarse model has as many connected components as the voxels, at every level, and every
    /// non-empty voxel belongs to exactly one element of its own cell.
    #[test]
    fn coarse_components_equal_voxel_components(seed in any::<u64>(), fill in 0.15f64..0.6, levels in 0u32..=3) {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let dims = [rng.gen_range(3..14), rng.gen_range(3..14), rng.gen_range(3..14)];
        let mut vol = LabelVolume::new(dims, [0.002, 0.003, 0.004], Frame::identity()).unwrap();
        for l in vol.labels.iter_mut() {
            if rng.gen::<f64>() < fill {
                *l = rng.gen_range(1..3);
            }
        }
        prop_assume!(vol.non_empty() > 0);
        let g = BranchedGrid::build(&vol, levels, &mats(), &mut |_, _| {});
        prop_assert_eq!(g.components(), voxel_components(&vol));
        let s = 1usize << levels;
        let mut seen = 0;
        for (e, el) in g.elements.iter().enumerate() {
            for &v in &el.voxels {
                let p = g.voxel_coords(v as usize);
                prop_assert_eq!(g.voxel_element[v as usize], e as u32);
                for d in 0..3 { prop_assert_eq!(p[d] / s, el.cell[d] as usize); }
                seen += 1;
            }
        }
        prop_assert_eq!(seen, vol.non_empty());
        prop_assert!(g.voxel_element.iter().zip(&vol.labels).all(|(&e, &l)| (e == NONE) == (l == 0)));
    }
}
