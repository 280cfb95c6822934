//! Voxel removal and the grid-update cases of paper §2.1 (cell removal, split, disconnect, no
//! topological change), each checked against an independent recount: a fresh branched grid built
//! from the remaining voxels, and flood-fill components.

use incise_fem::grid::{voxel_components, BranchedGrid, Material, Materials};
use incise_fem::{Frame, LabelVolume, Simulation, SolverParams};
use nalgebra::Vector3;
use proptest::prelude::*;
use std::collections::{BTreeMap, BTreeSet};

fn mats() -> Materials {
    let mut m = Materials::uniform(Material {
        name: "a".into(),
        young_modulus: 1e4,
        poisson_ratio: 0.3,
        density: 1000.0,
    });
    m.list.push(Material {
        name: "b".into(),
        young_modulus: 4e4,
        poisson_ratio: 0.4,
        density: 1100.0,
    });
    m.by_label.insert(2, 1);
    m
}

fn full(dims: [usize; 3]) -> LabelVolume {
    let mut v = LabelVolume::new(dims, [0.002, 0.003, 0.004], Frame::identity()).unwrap();
    v.labels.iter_mut().for_each(|l| *l = 1);
    v
}

fn remove(vol: &mut LabelVolume, pred: impl Fn(usize, usize, usize) -> bool) -> Vec<u32> {
    let mut out = Vec::new();
    for k in 0..vol.dims[2] {
        for j in 0..vol.dims[1] {
            for i in 0..vol.dims[0] {
                let g = vol.index(i, j, k);
                if pred(i, j, k) && vol.labels[g] != 0 {
                    vol.labels[g] = 0;
                    out.push(g as u32);
                }
            }
        }
    }
    out
}

/// The updated grid equals a fresh build of the remaining voxels: same elements (matched by their
/// voxel sets) with the same K and M, and the same node sharing.
fn assert_equals_fresh(updated: &BranchedGrid, remaining: &LabelVolume) {
    // a fresh build of what remains, with the faces the update severed
    let mut fresh = BranchedGrid::build_severed(
        remaining,
        updated.levels,
        &updated.materials,
        updated.severed.clone(),
        &mut |_, _| {},
    );
    // and the cells the update refined, all at once
    fresh.refine_cells(&updated.refined, updated.refine_to);
    assert_eq!(
        updated.elements.len(),
        fresh.elements.len(),
        "element count"
    );
    assert_eq!(updated.nodes(), fresh.nodes(), "node count");
    assert_eq!(updated.superimposed_cells(), fresh.superimposed_cells());
    if updated.severed.is_empty() {
        assert_eq!(updated.components(), voxel_components(remaining));
    }
    if updated.refined.is_empty() {
        assert_eq!(
            updated.components(),
            fresh.voxel_parts(),
            "parts over unsevered faces"
        );
    } else {
        // a hanging node follows one coarse face: where a refined element touches two coarse
        // ones at a point, it may hold on to only one there (never more than the voxels join)
        assert_eq!(updated.components(), fresh.components(), "parts");
        assert!(
            updated.components() >= fresh.voxel_parts(),
            "parts over unsevered faces"
        );
    }
    let key = |g: &BranchedGrid| -> BTreeMap<Vec<u32>, usize> {
        g.elements
            .iter()
            .enumerate()
            .map(|(e, el)| (el.voxels.clone(), e))
            .collect()
    };
    let (ku, kf) = (key(updated), key(&fresh));
    assert_eq!(
        ku.keys().collect::<Vec<_>>(),
        kf.keys().collect::<Vec<_>>(),
        "same voxel sets"
    );
    for (vox, &eu) in &ku {
        let ef = kf[vox];
        let (mu, mf) = (&updated.elements[eu].matrices, &fresh.elements[ef].matrices);
        assert!(
            (mu.k - mf.k).norm() <= 1e-9 * mf.k.norm(),
            "K after eq. 5 / recondensation"
        );
        assert!((mu.m - mf.m).norm() <= 1e-9 * mf.m.norm(), "M");
        assert_eq!(updated.elements[eu].cell, fresh.elements[ef].cell);
    }
    // node sharing: partition of (voxel set, corner) by node must be identical
    let partition = |g: &BranchedGrid,
                     k: &BTreeMap<Vec<u32>, usize>|
     -> BTreeSet<BTreeSet<(Vec<u32>, usize)>> {
        let mut by_node: BTreeMap<u32, BTreeSet<(Vec<u32>, usize)>> = BTreeMap::new();
        for (vox, &e) in k {
            for a in 0..8 {
                by_node
                    .entry(g.elements[e].nodes[a])
                    .or_default()
                    .insert((vox.clone(), a));
            }
        }
        by_node.into_values().collect()
    };
    assert!(
        partition(updated, &ku) == partition(&fresh, &kf),
        "node sharing differs from a fresh build"
    );
    // hanging nodes: the same, on the same masters with the same weights
    let hanging = |g: &BranchedGrid, k: &BTreeMap<Vec<u32>, usize>| {
        let mut name: BTreeMap<u32, (Vec<u32>, usize)> = BTreeMap::new();
        for (vox, &e) in k {
            for a in 0..8 {
                name.entry(g.elements[e].nodes[a])
                    .or_insert((vox.clone(), a));
            }
        }
        g.hanging
            .iter()
            .map(|(h, m)| {
                let mut ms: Vec<_> = m
                    .iter()
                    .filter(|(_, w)| *w != 0.0)
                    .map(|(n, w)| (name[n].clone(), (w * 1e9).round() as i64))
                    .collect();
                ms.sort();
                (name[h].clone(), ms)
            })
            .collect::<BTreeMap<_, _>>()
    };
    assert!(
        hanging(updated, &ku) == hanging(&fresh, &kf),
        "hanging nodes differ from a fresh build"
    );
}

fn grid(vol: &LabelVolume, levels: u32) -> BranchedGrid {
    BranchedGrid::build(vol, levels, &mats(), &mut |_, _| {})
}

#[test]
fn cell_removal() {
    let mut vol = full([8, 4, 4]);
    let mut g = grid(&vol, 2);
    assert_eq!((g.elements.len(), g.nodes()), (2, 12));
    let r = remove(&mut vol, |i, _, _| i >= 4);
    let u = g.remove_voxels(&r);
    assert_eq!(
        (u.removed_voxels, u.cells_removed, u.splits, u.disconnects),
        (64, 1, 0, 0)
    );
    assert!(u.topology_changed);
    assert_eq!((g.elements.len(), g.nodes()), (1, 8));
    assert_equals_fresh(&g, &vol);
}

#[test]
fn cell_split_into_superimposed_elements() {
    let mut vol = full([8, 4, 4]);
    let mut g = grid(&vol, 2);
    let r = remove(&mut vol, |i, _, _| i == 1 || i == 2);
    let u = g.remove_voxels(&r);
    assert_eq!((u.splits, u.new_elements, u.cells_removed), (1, 1, 0));
    assert_eq!(g.elements.len(), 3);
    assert_eq!(g.superimposed_cells(), 1);
    assert_eq!(
        g.components(),
        2,
        "the x = 0 slab is free, the x = 3 slab stays on cell 1"
    );
    assert_equals_fresh(&g, &vol);
}

#[test]
fn two_cuts_through_one_element_both_take_effect() {
    // paper Fig. 1d: two incisions in one coarse cell give three superimposed elements
    let mut vol = full([8, 8, 8]);
    let mut g = grid(&vol, 3);
    assert_eq!(g.elements.len(), 1);
    let first = remove(&mut vol, |i, _, _| i == 2);
    let u1 = g.remove_voxels(&first);
    assert_eq!((u1.splits, g.elements.len()), (1, 2));
    let second = remove(&mut vol, |i, _, _| i == 5);
    let u2 = g.remove_voxels(&second);
    assert_eq!((u2.splits, g.elements.len()), (1, 3));
    assert_eq!(g.superimposed_cells(), 1);
    assert_eq!(g.components(), 3);
    assert_eq!(g.nodes(), 24, "three independent elements");
    assert_equals_fresh(&g, &vol);
}

#[test]
fn cell_disconnect_duplicates_the_shared_nodes() {
    let mut vol = full([8, 4, 4]);
    let mut g = grid(&vol, 2);
    let r = remove(&mut vol, |i, _, _| i == 3);
    let u = g.remove_voxels(&r);
    assert_eq!((u.splits, u.cells_removed), (0, 0));
    assert_eq!(u.disconnects, 1, "{u:?}");
    assert_eq!(
        u.new_nodes, 4,
        "the four nodes of the shared face are duplicated"
    );
    assert_eq!(g.nodes(), 16);
    assert_equals_fresh(&g, &vol);
}

#[test]
fn no_topological_change_updates_k_and_m_by_eq5() {
    let mut vol = full([8, 4, 4]);
    vol.labels[0] = 2; // a second material in the element (voxel 0, 0, 0)
    let mut g = grid(&vol, 2);
    let nodes_before: Vec<[u32; 8]> = g.elements.iter().map(|e| e.nodes).collect();
    let r = remove(&mut vol, |i, j, k| {
        (i, j, k) == (1, 1, 1) || (i, j, k) == (0, 0, 0)
    });
    let u = g.remove_voxels(&r);
    assert_eq!(
        (u.unchanged, u.splits, u.disconnects, u.cells_removed),
        (1, 0, 0, 0)
    );
    assert!(!u.topology_changed);
    assert_eq!(
        g.elements.iter().map(|e| e.nodes).collect::<Vec<_>>(),
        nodes_before
    );
    assert_equals_fresh(&g, &vol);
}

#[test]
fn mechanical_state_carries_over_to_duplicated_nodes() {
    let mut vol = full([8, 4, 4]);
    let g = grid(&vol, 2);
    let fixed: Vec<bool> = (0..g.nodes()).map(|n| g.node_rest(n).x < 1e-12).collect();
    let mut sim = Simulation::new(g, Frame::identity(), SolverParams::default(), fixed);
    for _ in 0..5 {
        sim.step().unwrap();
    }
    type State = Vec<(Vector3<f64>, Vector3<f64>)>;
    let before: BTreeMap<[u32; 3], State> = {
        let mut m: BTreeMap<[u32; 3], Vec<_>> = BTreeMap::new();
        for n in 0..sim.x.len() {
            m.entry(sim.grid.node_corner[n])
                .or_default()
                .push((sim.x[n], sim.v[n]));
        }
        m
    };
    let r = remove(&mut vol, |i, _, _| i == 3);
    let u = sim.remove_voxels(&r);
    assert!(u.topology_changed && u.new_nodes == 4);
    for n in 0..sim.x.len() {
        let (x, v) = before[&sim.grid.node_corner[n]][0];
        assert_eq!(sim.x[n], x);
        assert_eq!(sim.v[n], v);
    }
    // and it keeps running: the cut-off part falls
    for _ in 0..20 {
        sim.step().unwrap();
    }
    assert_eq!(sim.dofs(), 3 * sim.fixed.iter().filter(|f| !**f).count());
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]
    /// Any sequence of removals on any volume equals a fresh build of what remains.
    #[test]
    fn random_removals_equal_a_fresh_build(seed in any::<u64>(), levels in 0u32..=3, rounds in 1usize..5) {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let dims = [rng.gen_range(2..12), rng.gen_range(2..12), rng.gen_range(2..10)];
        let mut vol = LabelVolume::new(dims, [0.002, 0.003, 0.004], Frame::identity()).unwrap();
        for l in vol.labels.iter_mut() {
            if rng.gen::<f64>() < 0.7 { *l = rng.gen_range(1..3); }
        }
        let mut g = grid(&vol, levels);
        for _ in 0..rounds {
            // a random slab or ball, like a blade or a probe tip would remove
            let c = [rng.gen_range(0..dims[0]) as f64, rng.gen_range(0..dims[1]) as f64, rng.gen_range(0..dims[2]) as f64];
            let r = rng.gen_range(0.5..3.0);
            let axis = rng.gen_range(0..4);
            let r_vox = remove(&mut vol, |i, j, k| {
                let p = [i as f64, j as f64, k as f64];
                if axis < 3 { (p[axis] - c[axis]).abs() < r * 0.5 } else { (0..3).map(|d| (p[d] - c[d]).powi(2)).sum::<f64>() < r * r }
            });
            g.remove_voxels(&r_vox);
            if vol.non_empty() == 0 { prop_assert_eq!(g.elements.len(), 0); break; }
            assert_equals_fresh(&g, &vol);
        }
    }
}

/// A random cut sheet: the faces whose dual edges cross the plane through `c` with normal `n`
/// within `r` of `c` (voxel units), both sides non-empty.
fn sheet_faces(vol: &LabelVolume, c: [f64; 3], n: [f64; 3], r: f64) -> Vec<u64> {
    let mut out = Vec::new();
    let d = vol.dims;
    let side = |p: [f64; 3]| (0..3).map(|a| (p[a] - c[a]) * n[a]).sum::<f64>();
    for k in 0..d[2] {
        for j in 0..d[1] {
            for i in 0..d[0] {
                let g = vol.index(i, j, k);
                if vol.labels[g] == 0 {
                    continue;
                }
                let p = [i as f64, j as f64, k as f64];
                for a in 0..3 {
                    let mut q = [i, j, k];
                    q[a] += 1;
                    if q[a] >= d[a] || vol.labels[vol.index(q[0], q[1], q[2])] == 0 {
                        continue;
                    }
                    let mut pq = p;
                    pq[a] += 1.0;
                    let (sa, sb) = (side(p), side(pq));
                    if (sa > 0.0) == (sb > 0.0) {
                        continue;
                    }
                    let t = sa / (sa - sb);
                    let x: Vec<f64> = (0..3).map(|m| p[m] + (pq[m] - p[m]) * t - c[m]).collect();
                    if x.iter().map(|v| v * v).sum::<f64>() <= r * r {
                        out.push(incise_fem::grid::face_key(g, a));
                    }
                }
            }
        }
    }
    out
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(40))]
    /// Any sequence of severed sheets (and removals between them) on any volume: the local
    /// updates equal a fresh build from the voxels that remain and the severed-face set (K, M,
    /// components, node sharing), the mass is what the remaining voxels weigh (severing loses
    /// none), and the locally re-extracted surface is closed, manifold and equal in size to a
    /// fresh extraction.
    #[test]
    fn random_severed_sheets_equal_a_fresh_build(seed in any::<u64>(), levels in 0u32..=3, rounds in 1usize..6) {
        use incise_fem::tissue::Tissue;
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let dims = [rng.gen_range(2..12), rng.gen_range(2..12), rng.gen_range(2..10)];
        let mut vol = LabelVolume::new(dims, [0.002, 0.003, 0.004], Frame::identity()).unwrap();
        for l in vol.labels.iter_mut() {
            if rng.gen::<f64>() < 0.8 { *l = rng.gen_range(1..3); }
        }
        let g = grid(&vol, levels);
        let fixed = vec![false; g.nodes()];
        let mut t = Tissue::new(Simulation::new(g, Frame::identity(), SolverParams::default(), fixed), None);
        // refinement where the cuts pass: none, or down to a random level
        t.refine_to = if rng.gen::<bool>() { u32::MAX } else { rng.gen_range(0..=levels) };
        for round in 0..rounds {
            if rng.gen::<f64>() < 0.25 {
                // a removal between the cuts (a ball tip)
                let c = [rng.gen_range(0..dims[0]) as f64, rng.gen_range(0..dims[1]) as f64, rng.gen_range(0..dims[2]) as f64];
                let r = rng.gen_range(0.5..2.0);
                let r_vox = remove(&mut vol, |i, j, k| {
                    let p = [i as f64, j as f64, k as f64];
                    (0..3).map(|d| (p[d] - c[d]).powi(2)).sum::<f64>() < r * r
                });
                t.remove_voxels(&r_vox);
            } else {
                let c = [rng.gen_range(0.0..dims[0] as f64), rng.gen_range(0.0..dims[1] as f64), rng.gen_range(0.0..dims[2] as f64)];
                let n = [rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0)];
                let r = rng.gen_range(1.0..8.0);
                let faces = sheet_faces(&vol, c, n, r);
                t.sever_faces(&faces);
            }
            let g = &t.sim.grid;
            if vol.non_empty() == 0 { prop_assert_eq!(g.elements.len(), 0); break; }
            assert_equals_fresh(g, &vol);
            let expected: f64 = vol.labels.iter().filter(|&&l| l != 0).map(|&l| if l == 2 { 1100.0 } else { 1000.0 }).sum::<f64>() * 0.002 * 0.003 * 0.004;
            prop_assert!((g.mass() - expected).abs() <= 1e-9 * expected, "round {}: Σ M {} vs ρV {}", round, g.mass(), expected);
            t.surface.check_closed_manifold().map_err(|e| TestCaseError::fail(format!("round {round}: {e}")))?;
            let fresh = incise_fem::surface::Surface::extract(g);
            prop_assert_eq!(t.surface.triangle_count(), fresh.triangle_count(), "round {}: local vs fresh surface", round);
            fresh.check_closed_manifold().map_err(|e| TestCaseError::fail(format!("fresh, round {round}: {e}")))?;
        }
    }
}

/// `[[cut]]` follows `[cutting] mode`: in `separate` mode a box flat on an axis severs the faces
/// across its plane (no voxel removed, the mass unchanged, the bar in two parts); in `remove`
/// mode a box removes the voxels whose centres it holds.
#[test]
fn scripted_cuts_follow_the_cutting_mode() {
    let scene = |mode: &str, cut: &str| bar(&format!("mode = \"{mode}\""), cut);
    // the plane x = 36 mm, between voxel columns 3 and 4 (their centres at 35 and 45 mm)
    let t = scene("separate", "{ min = [0.036, -1, -1], max = [0.036, 1, 1] }");
    assert_eq!((t.severed_faces, t.removed_voxels), (4 * 4, 0));
    assert_eq!((t.sim.grid.components(), t.sim.grid.voxel_parts()), (2, 2));
    let m = 1000.0 * 8.0 * 4.0 * 4.0 * 1e-6;
    assert!((t.sim.grid.mass() - m).abs() < 1e-12 * m);
    t.surface.check_closed_manifold().unwrap();
    // the same box in remove mode holds no voxel centre: an error that says so
    let text = "[volume]\nphantom = \"box\"\nsize = [8, 4, 4]\nvoxel_size = 0.01\n[cutting]\nmode = \"remove\"\n\
                [[cut]]\nbox = { min = [0.036, -1, -1], max = [0.036, 1, 1] }\n";
    let e = parse_error(text);
    assert!(
        e.contains("cut[0].box") && e.contains("no voxel centre"),
        "{e}"
    );
    // remove mode: the column of centres at x = 35 mm
    let t = scene("remove", "{ min = [0.03, -1, -1], max = [0.04, 1, 1] }");
    assert_eq!((t.severed_faces, t.removed_voxels), (0, 4 * 4));
    // a mode that is not one: the key and the choices
    let text = "[volume]\nphantom = \"box\"\nsize = [8, 4, 4]\nvoxel_size = 0.01\n[cutting]\nmode = \"slice\"\n";
    let e = parse_error(text);
    assert!(
        e.contains("cutting.mode") && e.contains("\"separate\""),
        "{e}"
    );
}

/// The 8 × 4 × 4 bar of 1 cm voxels at level 1 with these `[cutting]` keys and one `[[cut]]` box.
fn bar(cutting: &str, cut: &str) -> incise_fem::tissue::Tissue {
    let text = format!(
        "[volume]\nphantom = \"box\"\nsize = [8, 4, 4]\nvoxel_size = 0.01\n[grid]\nlevels = 1\n\
         [cutting]\n{cutting}\n[[cut]]\nbox = {cut}\n"
    );
    let s = incise_fem::Scene::parse(
        &text,
        std::path::Path::new("mem.toml"),
        std::path::Path::new("."),
    )
    .unwrap();
    s.tissue(&mut |_, _| {}).unwrap()
}

/// The error a scene text gives (it must give one).
fn parse_error(text: &str) -> String {
    incise_fem::Scene::parse(
        text,
        std::path::Path::new("mem.toml"),
        std::path::Path::new("."),
    )
    .unwrap_err()
    .to_string()
}

/// `[cutting] min_fragment_voxels`: a part a cut frees with at most that many voxels is dropped,
/// its mass counted (a 4 × 4 end slab of 16 voxels here); a bigger part, or a bound below it,
/// keeps it — as a part of its own.
#[test]
fn fragments_up_to_the_bound_are_dropped_with_their_mass_counted() {
    let scene = |min: u32| {
        bar(
            &format!("mode = \"separate\"\nmin_fragment_voxels = {min}"),
            "{ min = [0.016, -1, -1], max = [0.016, 1, 1] }",
        )
    };
    let voxel_mass = 1000.0 * 1e-6;
    // the plane x = 16 mm cuts off the slab of voxel columns 0 and 1: 2 × 4 × 4 = 32 voxels
    for (min, dropped) in [(32, 32), (31, 0), (0, 0)] {
        let t = scene(min);
        assert_eq!(t.dropped_voxels, dropped, "min_fragment_voxels = {min}");
        assert!((t.dropped_mass - dropped as f64 * voxel_mass).abs() < 1e-12);
        let parts = if dropped > 0 { 1 } else { 2 };
        assert_eq!(
            t.sim.grid.voxel_parts(),
            parts,
            "min_fragment_voxels = {min}"
        );
        let m = voxel_mass * (128 - dropped) as f64;
        assert!(
            (t.sim.grid.mass() - m).abs() < 1e-12,
            "{} vs {m}",
            t.sim.grid.mass()
        );
        t.surface.check_closed_manifold().unwrap();
    }
    let e = parse_error(
        "[volume]\nphantom = \"box\"\nsize = [8, 4, 4]\nvoxel_size = 0.01\n[cutting]\nmin_fragment_voxels = -1\n",
    );
    assert!(
        e.contains("cutting.min_fragment_voxels") && e.contains("-1"),
        "{e}"
    );
}
