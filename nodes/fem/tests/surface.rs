//! The embedded marching-cubes surface: closed and 2-manifold, consistently oriented outwards,
//! never bridging two material components, no visible shrinkage from smoothing, embedded so that
//! it follows the deformation, and locally re-extracted after cuts exactly as a full extraction.

use incise_fem::grid::{BranchedGrid, Material, Materials};
use incise_fem::surface::Surface;
use incise_fem::{Frame, LabelVolume, Scene};
use nalgebra::Vector3;
use std::collections::{BTreeSet, HashMap};

fn mats() -> Materials {
    Materials::uniform(Material {
        name: "m".into(),
        young_modulus: 1e4,
        poisson_ratio: 0.3,
        density: 1000.0,
    })
}

/// Connected components of the triangle mesh (through shared vertices).
fn mesh_components(s: &Surface) -> usize {
    let mut uf: HashMap<u32, u32> = HashMap::new();
    fn find(uf: &mut HashMap<u32, u32>, x: u32) -> u32 {
        let p = *uf.entry(x).or_insert(x);
        if p == x {
            x
        } else {
            let r = find(uf, p);
            uf.insert(x, r);
            r
        }
    }
    for t in s.triangles() {
        let (a, b, c) = (
            find(&mut uf, t[0]),
            find(&mut uf, t[1]),
            find(&mut uf, t[2]),
        );
        uf.insert(b, a);
        let c2 = find(&mut uf, c);
        uf.insert(c2, a);
    }
    let keys: Vec<u32> = uf.keys().copied().collect();
    keys.iter()
        .map(|&k| find(&mut uf, k))
        .collect::<BTreeSet<_>>()
        .len()
}

#[test]
fn phantom_surfaces_are_closed_oriented_manifolds() {
    for name in ["sphere", "u-tube", "liver", "breast", "cantilever"] {
        let scene = Scene::load(name).unwrap();
        let grid = scene.build_grid(&mut |_, _| {});
        let s = Surface::extract(&grid);
        s.check_closed_manifold()
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        let raw = s.enclosed_volume(&s.rest_positions(false));
        let smooth = s.enclosed_volume(&s.rest_positions(true));
        let voxels = scene.volume.non_empty() as f64 * scene.volume.voxel_volume();
        assert!(
            raw > 0.0,
            "{name}: outward orientation gives a positive volume"
        );
        // the surface passes through voxel faces, chamfering edges: a little less than the voxels
        assert!(
            raw < voxels && raw > 0.85 * voxels,
            "{name}: raw {raw:e} vs voxels {voxels:e}"
        );
        // thin parts (the u-tube's arms are 2 × 2 voxels) round off more than bulk ones
        let tol = if name == "u-tube" { 0.04 } else { 0.02 };
        assert!(
            (smooth - raw).abs() < tol * raw,
            "{name}: smoothing changes the volume by {:.2}%",
            100.0 * (smooth - raw) / raw
        );
        // and no vertex moves by half a voxel or more: nothing a viewer would see as shrinkage
        let h = scene.volume.spacing;
        for v in &s.vertices {
            for d in 0..3 {
                assert!((v.rest[d] - v.raw[d]).abs() <= 0.5 * h[d] + 1e-15);
            }
        }
        eprintln!(
            "{name}: {} vertices, {} triangles, volume raw {:.4}, smoothed {:.4} of voxels",
            s.vertex_count(),
            s.triangle_count(),
            raw / voxels,
            smooth / voxels
        );
    }
}

#[test]
fn diagonal_voxels_get_separate_surfaces() {
    // face-diagonal and body-diagonal neighbours are different components: two closed surfaces
    for other in [[1usize, 1, 0], [1, 1, 1]] {
        let mut vol = LabelVolume::new([2, 2, 2], [0.01; 3], Frame::identity()).unwrap();
        vol.labels[0] = 1;
        let g = vol.index(other[0], other[1], other[2]);
        vol.labels[g] = 1;
        let grid = BranchedGrid::build(&vol, 0, &mats(), &mut |_, _| {});
        let s = Surface::extract(&grid);
        s.check_closed_manifold().unwrap();
        assert_eq!(mesh_components(&s), 2, "diagonal {other:?}");
        assert_eq!(grid.components(), 2);
    }
}

#[test]
fn surface_follows_a_rigid_motion_of_the_nodes() {
    let scene = Scene::load("liver").unwrap();
    let grid = scene.build_grid(&mut |_, _| {});
    let mut s = Surface::extract(&grid);
    let rot = nalgebra::Rotation3::from_euler_angles(0.3, 0.2, -0.7);
    let t = Vector3::new(0.1, -0.2, 0.05);
    let x: Vec<Vector3<f64>> = (0..grid.nodes())
        .map(|n| rot * grid.node_rest(n) + t)
        .collect();
    s.deform(&x, &vec![false; grid.nodes()], &Frame::identity());
    for (v, vert) in s.vertices.iter().enumerate() {
        if s.is_live(v as u32) {
            let expect = rot * vert.rest + t;
            assert!(
                (s.positions[v] - expect).norm() < 1e-12,
                "embedding reproduces affine motion"
            );
        }
    }
}

#[test]
fn local_reextraction_after_cuts_equals_full_extraction() {
    let scene = Scene::load("sphere").unwrap();
    let mut grid = scene.build_grid(&mut |_, _| {});
    let mut s = Surface::extract(&grid);
    let mut vol = scene.volume.clone();
    // two slab cuts and a hole
    for cut in 0..3 {
        let mut removed = Vec::new();
        for k in 0..vol.dims[2] {
            for j in 0..vol.dims[1] {
                for i in 0..vol.dims[0] {
                    let hit = match cut {
                        0 => i == 5 && k > 3,
                        1 => j == 9,
                        _ => (i as i64 - 12).pow(2) + (k as i64 - 8).pow(2) < 5,
                    };
                    let g = vol.index(i, j, k);
                    if hit && vol.labels[g] != 0 {
                        vol.labels[g] = 0;
                        removed.push(g as u32);
                    }
                }
            }
        }
        grid.remove_voxels(&removed);
        s.update_removed(&grid, &removed);
        s.check_closed_manifold()
            .unwrap_or_else(|e| panic!("after cut {cut}: {e}"));
        let full = Surface::extract(&grid);
        assert_eq!(s.triangle_count(), full.triangle_count(), "cut {cut}");
        assert_eq!(s.vertex_count(), full.vertex_count());
        // same geometry (raw positions) as the full extraction
        let key = |s: &Surface| -> BTreeSet<[i64; 9]> {
            s.triangles()
                .map(|t| {
                    let mut q = [0i64; 9];
                    let mut vs: Vec<[i64; 3]> = t
                        .iter()
                        .map(|&v| {
                            let r = s.vertices[v as usize].raw;
                            [
                                (r.x * 1e7).round() as i64,
                                (r.y * 1e7).round() as i64,
                                (r.z * 1e7).round() as i64,
                            ]
                        })
                        .collect();
                    // rotate so the smallest vertex comes first (keeps orientation)
                    let m = (0..3).min_by_key(|&i| vs[i]).unwrap();
                    vs.rotate_left(m);
                    for i in 0..3 {
                        q[3 * i..3 * i + 3].copy_from_slice(&vs[i]);
                    }
                    q
                })
                .collect()
        };
        assert!(
            key(&s) == key(&full),
            "cut {cut}: local update differs from a full extraction"
        );
        assert_eq!(
            mesh_components(&s),
            incise_fem::grid::voxel_components(&vol),
            "one closed surface per component"
        );
        let raw = s.enclosed_volume(&s.rest_positions(false));
        assert!((raw - full.enclosed_volume(&full.rest_positions(false))).abs() < 1e-15);
    }
}

/// A cut's edge as the brain's soak cut it with the blade's sides kept (step 420 of `incise
/// bench soak --keep-sides`, the faces severed and voxels empty within 3 voxels of where its
/// surface opened, offsets from voxel (4, 4, 4)): loops of cubes there, at the cut's edge, have
/// no triangulation free of diagonals on cube faces; the fan they got put one where the cube
/// beside it drew one too (the surface was not closed: "directed edge … used 2 times"; this
/// test failed so before the loops got centre vertices). Extracted whole and updated locally,
/// the surface is closed.
#[test]
fn the_edge_of_a_cut_that_crosses_a_face_twice_is_closed() {
    #[rustfmt::skip]
    const SEVERED: [([i64; 3], usize); 17] = [
        ([-3, -1, 3], 0), ([-3, 0, 3], 0), ([-3, 0, 3], 2), ([-3, 1, 3], 0), ([-2, -1, 2], 2),
        ([-2, 0, 2], 2), ([-2, 1, 2], 2), ([-2, 1, 3], 1), ([-2, 2, 3], 2), ([-2, 3, 3], 2),
        ([-1, -2, 2], 1), ([-1, -1, 2], 0), ([-1, -1, 2], 2), ([-1, 0, 2], 2), ([-1, 1, 2], 2),
        ([0, 0, 0], 0), ([0, 1, 0], 0),
    ];
    #[rustfmt::skip]
    const EMPTY: [[i64; 3]; 36] = [
        [3, -2, -3], [2, -1, -3], [3, -1, -3], [1, 0, -3], [2, 0, -3], [3, 0, -3], [1, 1, -3],
        [2, 1, -3], [3, 1, -3], [0, 2, -3], [1, 2, -3], [2, 2, -3], [3, 2, -3], [-1, 3, -3],
        [0, 3, -3], [1, 3, -3], [2, 3, -3], [3, 3, -3], [3, -1, -2], [2, 0, -2], [3, 0, -2],
        [2, 1, -2], [3, 1, -2], [1, 2, -2], [2, 2, -2], [3, 2, -2], [0, 3, -2], [1, 3, -2],
        [2, 3, -2], [3, 3, -2], [3, 1, -1], [2, 2, -1], [3, 2, -1], [2, 3, -1], [3, 3, -1],
        [-3, 3, 0],
    ];
    let at = |o: [i64; 3]| o.map(|c| (c + 4) as usize);
    let mut vol = incise_fem::phantom::build("box", [9, 9, 9], [0.003; 3]).unwrap();
    for o in EMPTY {
        let [i, j, k] = at(o);
        let g = vol.index(i, j, k);
        vol.labels[g] = 0;
    }
    let mut grid = BranchedGrid::build(&vol, 2, &mats(), &mut |_, _| {});
    let mut s = Surface::extract(&grid);
    s.check_closed_manifold().unwrap();
    let faces: Vec<u64> = SEVERED
        .iter()
        .map(|&(o, d)| {
            let [i, j, k] = at(o);
            incise_fem::grid::face_key(vol.index(i, j, k), d)
        })
        .collect();
    grid.sever_faces(&faces);
    let full = Surface::extract(&grid);
    full.check_closed_manifold()
        .unwrap_or_else(|e| panic!("extracted whole: {e}"));
    let dims = grid.dims;
    let touched: Vec<u32> = faces
        .iter()
        .flat_map(|&f| {
            let (g, d) = ((f / 3) as usize, (f % 3) as usize);
            [g as u32, (g + [1, dims[0], dims[0] * dims[1]][d]) as u32]
        })
        .collect();
    s.update_removed(&grid, &touched);
    s.check_closed_manifold()
        .unwrap_or_else(|e| panic!("updated locally: {e}"));
    assert_eq!(s.triangle_count(), full.triangle_count());
}

/// After each cut the embedding is updated for the vertices the cut changed only (the moving
/// list kept, not rebuilt): the positions must be those of a full rebuild, bit for bit, on a
/// body deformed everywhere but where it is held.
#[test]
fn the_embedding_a_cut_updates_equals_a_full_one() {
    let scene = Scene::load("sphere").unwrap();
    let mut grid = scene.build_grid(&mut |_, _| {});
    let mut s = Surface::extract(&grid);
    let frame = Frame::identity();
    let state = |grid: &BranchedGrid| -> (Vec<Vector3<f64>>, Vec<bool>) {
        (0..grid.nodes())
            .map(|n| {
                let r = grid.node_rest(n);
                let held = r.z < 0.3 * r.norm().max(1e-9) - 0.01;
                let d = Vector3::new((40.0 * r.y).sin(), (30.0 * r.z).cos(), (20.0 * r.x).sin());
                (if held { r } else { r + d * 1e-3 }, held)
            })
            .unzip()
    };
    let (x, fixed) = state(&grid);
    s.deform(&x, &fixed, &frame);
    let dims = scene.volume.dims;
    let mut kept = 0;
    let (mut removals, mut nodes_dropped) = (0, false);
    // sever `faces`: whether the topology changed, the cells renumbered, the voxels touched
    let sever = |grid: &mut BranchedGrid, faces: &[u64], touched: &mut Vec<u32>| {
        let (upd, _) = grid.sever_faces(faces);
        for &f in &upd.severed {
            let g = (f / 3) as u32;
            touched.extend([g, g + 1]);
        }
        (upd.topology_changed, upd.changed_cells)
    };
    for cut in 0..8 {
        let mut touched = Vec::new();
        let (ci, ck) = (dims[0] / 2 + cut, dims[2] / 2);
        let renumbered: Vec<usize>;
        let changed = if cut == 6 {
            // a cap of the body, whole cells of it: elements and nodes go, others take
            // their numbers
            for g in 0..grid.voxel_element.len() {
                if grid.voxel_coords(g)[0] < dims[0] / 4
                    && grid.voxel_element[g] != incise_fem::grid::NONE
                {
                    touched.push(g as u32);
                }
            }
            let nodes = grid.nodes();
            let upd = grid.remove_voxels(&touched);
            removals = upd.cells_removed;
            nodes_dropped = grid.nodes() < nodes;
            renumbered = upd.changed_cells;
            upd.topology_changed
        } else if cut == 7 {
            // a sheet across several cells: splits and duplicated nodes
            let faces: Vec<u64> = (0..dims[1] / 2)
                .flat_map(|j| (0..dims[2]).map(move |k| (j, k)))
                .map(|(j, k)| 3 * scene.volume.index(dims[0] / 2 - 3, j, k) as u64)
                .collect();
            let (changed, cells) = sever(&mut grid, &faces, &mut touched);
            renumbered = cells;
            changed
        } else if cut % 2 == 1 {
            // severed, not removed: a few faces along y at the middle, and a slab of them
            let faces: Vec<u64> = (0..dims[1])
                .filter(|&j| cut == 5 || j % 5 == 0)
                .map(|j| 3 * scene.volume.index(ci, j, ck) as u64)
                .collect();
            let (changed, cells) = sever(&mut grid, &faces, &mut touched);
            renumbered = cells;
            changed
        } else {
            // a column of voxels at x = ci, z = ck (the last one long: a slit)
            for j in 0..dims[1] {
                let g = scene.volume.index(ci, j, ck);
                if (cut == 4 || j % 4 == 0) && grid.voxel_element[g] != incise_fem::grid::NONE {
                    touched.push(g as u32);
                }
            }
            let upd = grid.remove_voxels(&touched);
            renumbered = upd.changed_cells;
            upd.topology_changed
        };
        kept += usize::from(!changed);
        assert!(!touched.is_empty(), "cut {cut} cut nothing");
        s.update_removed(&grid, &touched);
        if changed {
            // only the cells the update renumbered: the rest kept their numbers
            s.refresh_cells(&grid, &renumbered);
        }
        let (x, fixed) = state(&grid);
        s.deform(&x, &fixed, &frame);
        let mut full = s.clone();
        full.refresh_nodes(&grid); // every vertex classified and placed again
        full.deform(&x, &fixed, &frame);
        let live: Vec<usize> = (0..s.vertices.len())
            .filter(|&v| s.is_live(v as u32))
            .collect();
        assert!(live.len() > 100);
        for &v in &live {
            assert_eq!(
                s.positions[v], full.positions[v],
                "cut {cut}, vertex {v}: updated vs rebuilt embedding"
            );
        }
    }
    assert!(kept >= 2, "only {kept} cuts kept the topology");
    assert!(kept <= 5, "only {} cuts changed the topology", 8 - kept);
    assert!(
        removals > 0 && nodes_dropped,
        "the cap removed no element or node"
    );
}
