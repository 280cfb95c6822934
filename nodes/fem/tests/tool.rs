//! Tool contact and cutting (paper §3): Fig. 11 (a broad face pushes, an edge under the same force
//! cuts), a bar sliced through whose free part falls, the contact model's stiffness against a
//! finite difference, and a long random session that stays finite, closed and mass-consistent.

use incise_fem::cut::CutMode;
use incise_fem::grid::{BranchedGrid, Material, Materials};
use incise_fem::tissue::Tissue;
use incise_fem::tool::{Pose, Tool};
use incise_fem::{phantom, Frame, Simulation, SolverParams};
use nalgebra::{UnitQuaternion, Vector3};

fn block(
    n: [usize; 3],
    h: f64,
    levels: u32,
    e: f64,
    gravity: f64,
    fix: impl Fn(Vector3<f64>) -> bool,
) -> Simulation {
    let vol = phantom::build("box", n, [h; 3]).unwrap();
    let m = Materials::uniform(Material {
        name: "gel".into(),
        young_modulus: e,
        poisson_ratio: 0.3,
        density: 1000.0,
    });
    let grid = BranchedGrid::build(&vol, levels, &m, &mut |_, _| {});
    let fixed = (0..grid.nodes()).map(|i| fix(grid.node_rest(i))).collect();
    let params = SolverParams {
        gravity: Vector3::new(0.0, 0.0, -gravity),
        rayleigh_mass: 2.0,
        ..Default::default()
    };
    Simulation::new(grid, Frame::identity(), params, fixed)
}

/// Lower the tool at 2 cm/s while the contact force is below `target` N, else hold; returns
/// (largest |F| seen, what was cut: voxels removed plus faces severed).
fn press(tissue: &mut Tissue, start: Pose, target: f64, steps: usize) -> (f64, usize) {
    let mut pose = start;
    let dt = tissue.sim.params.dt;
    let (mut force, mut most) = (0.0, 0.0f64);
    for _ in 0..steps {
        if force < target {
            pose.position.z -= 0.02 * dt;
        }
        tissue.step(pose).unwrap();
        force = tissue.model().wrench.fixed_rows::<3>(0).norm();
        most = most.max(force);
    }
    (most, cut(tissue))
}

/// Voxels removed plus faces severed: what a tissue has been cut by, in either mode.
fn cut(t: &Tissue) -> usize {
    t.removed_voxels + t.severed_faces
}

fn in_mode(mut t: Tissue, mode: CutMode) -> Tissue {
    t.cut_mode = mode;
    t
}

#[test]
fn fig11_a_broad_face_pushes_while_an_edge_under_the_same_force_cuts() {
    fig11(CutMode::Separate);
    fig11(CutMode::Remove);
}

fn fig11(mode: CutMode) {
    // 4 × 4 × 2 cm gel block on a table (bottom fixed); a 3 cm × 2 cm × 6 mm blade whose
    // edge (2 mm radius) is thin compared with its face but not with the 2.5 mm voxels
    let make = || block([16, 16, 8], 0.0025, 1, 2e4, 0.0, |p| p.z < 1e-9);
    let blade = Tool::blade(0.03, 0.02, 0.006, 0.002, 1e7);
    let top = 0.02;
    // edge down: identity orientation, the edge is the lowest part
    let mut edge = in_mode(Tissue::new(make(), blade.clone()), mode);
    let (f_edge, cut_edge) = press(
        &mut edge,
        Pose::at(Vector3::new(0.02, 0.02, top + 0.0101)),
        3.0,
        200,
    );
    // flat down: the plate turned so its broad face looks down
    let mut flat = in_mode(Tissue::new(make(), blade), mode);
    let q = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f64::consts::FRAC_PI_2);
    let (f_flat, cut_flat) = press(
        &mut flat,
        Pose {
            position: Vector3::new(0.02, 0.02, top + 0.0031),
            rotation: q,
        },
        3.0,
        200,
    );
    eprintln!("{mode:?}: edge: |F| {f_edge:.3} N, {cut_edge} cut; flat: |F| {f_flat:.3} N, {cut_flat} cut");
    assert!(
        f_flat > 2.7 && f_flat < 4.5,
        "the face presses with about 3 N ({f_flat:.2})"
    );
    assert!(
        f_edge <= f_flat,
        "the edge cut under no more force ({f_edge:.2} N) than the face bore without cutting"
    );
    assert_eq!(cut_flat, 0, "the broad face does not cut");
    assert!(cut_edge > 0, "the edge cuts");
    if mode == CutMode::Separate {
        assert_eq!(edge.removed_voxels, 0, "separate mode loses no voxel");
    }
    edge.surface.check_closed_manifold().unwrap();
}

#[test]
fn a_bar_sliced_through_separates_and_its_free_part_falls() {
    bar_sliced(CutMode::Separate);
    bar_sliced(CutMode::Remove);
}

fn bar_sliced(mode: CutMode) {
    // 8 × 2 × 2 cm bar of 2.5 mm voxels, clamped at x = 0, level 1
    let sim = block([32, 8, 8], 0.0025, 1, 1e6, 9.81, |p| p.x < 1e-9);
    let mut t = in_mode(
        Tissue::new(sim, Tool::blade(0.04, 0.03, 0.006, 0.002, 2e7)),
        mode,
    );
    let mass = t.sim.grid.mass();
    let mut pose = Pose::at(Vector3::new(0.0501, 0.01, 0.02 + 0.0151));
    let dt = t.sim.params.dt;
    let mut steps = 0;
    while voxel_components_now(&t) < 2 && steps < 600 {
        pose.position.z -= 0.05 * dt; // 5 cm/s down through the bar
        t.step(pose).unwrap();
        steps += 1;
    }
    assert_eq!(
        voxel_components_now(&t),
        2,
        "sliced through after {steps} steps"
    );
    assert_eq!(t.sim.grid.components(), 2, "the coarse model separates too");
    t.surface.check_closed_manifold().unwrap();
    if mode == CutMode::Separate {
        assert_eq!(t.removed_voxels, 0);
        let now = t.sim.grid.mass();
        assert!(
            (now - mass).abs() <= 1e-12 * mass,
            "Σ M = ρV: {mass} → {now} kg"
        );
    }
    // withdraw the blade and let the free part fall for 0.3 s
    let free: Vec<usize> = (0..t.sim.x.len())
        .filter(|&n| t.sim.rest[n].x > 0.06)
        .collect();
    let z0: f64 = free.iter().map(|&n| t.sim.x[n].z).sum::<f64>() / free.len() as f64;
    let away = Pose::at(Vector3::new(1.0, 1.0, 1.0));
    for _ in 0..30 {
        t.step(away).unwrap();
    }
    let z1: f64 = free.iter().map(|&n| t.sim.x[n].z).sum::<f64>() / free.len() as f64;
    assert!(
        z0 - z1 > 0.2,
        "the free part falls ({:.3} m in 0.3 s; free fall 0.44 m)",
        z0 - z1
    );
    let held: f64 = (0..t.sim.x.len())
        .filter(|&n| t.sim.rest[n].x < 0.03)
        .map(|n| t.sim.displacement(n).norm())
        .fold(0.0, f64::max);
    assert!(held < 0.01, "the clamped part stays ({held:.4} m)");
}

/// Parts of the voxels present, over the faces not severed (a flood fill of its own).
fn voxel_components_now(t: &Tissue) -> usize {
    t.sim.grid.voxel_parts()
}

#[test]
fn contact_stiffness_includes_the_tissue_and_matches_a_finite_difference() {
    let sim = block([12, 12, 6], 0.004, 1, 5e3, 0.0, |p| p.z < 1e-9);
    let mut t = Tissue::new(sim, Tool::sphere(0.01, 0.0, 1e7));
    let pose = Pose::at(Vector3::new(0.024, 0.024, 0.024 + 0.0085));
    // settle at the pose (quasi-static: heavy damping, many steps)
    t.sim.params.rayleigh_mass = 50.0;
    for _ in 0..300 {
        t.step(pose).unwrap();
    }
    let k = t.model().stiffness;
    let kp = t.model().penalty_stiffness;
    let f0 = t.model().wrench[2];
    assert!(
        k[(2, 2)] > 0.0 && k[(2, 2)] < 0.9 * kp[(2, 2)],
        "tissue compliance softens the contact: {} vs {}",
        k[(2, 2)],
        kp[(2, 2)]
    );
    // finite difference: 0.2 mm further down, settle again
    let d = 0.0002;
    let mut p2 = pose;
    p2.position.z -= d;
    for _ in 0..300 {
        t.step(p2).unwrap();
    }
    let fd = (t.model().wrench[2] - f0) / d; // tool force grows upwards as it goes down: dFz/d(−z)
    eprintln!(
        "k_zz: model {:.1} N/m, finite difference {:.1} N/m, penalty only {:.1} N/m",
        k[(2, 2)],
        fd,
        kp[(2, 2)]
    );
    assert!(
        (fd - k[(2, 2)]).abs() < 0.25 * fd,
        "model {} vs finite difference {fd}",
        k[(2, 2)]
    );
    // symmetric
    assert!((k - k.transpose()).norm() < 1e-9 * k.norm());
}

#[test]
fn ten_thousand_random_steps_with_cutting_stay_finite_and_consistent() {
    // the contact model every third step: it must also coincide with topology changes
    use rand::{Rng, SeedableRng};
    let steps: usize = std::env::var("INCISE_RANDOM_STEPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10_000);
    let sim = block([12, 12, 12], 0.004, 2, 3e3, 9.81, |p| p.z < 1e-9);
    let mut t = Tissue::new(sim, Tool::sphere(0.006, 0.004, 1e7));
    t.compliance_every = 3;
    let vv = 0.004f64.powi(3);
    let initial_voxels = t.sim.grid.occupied_voxels();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut pos = Vector3::new(0.024, 0.024, 0.06);
    let mut max_ke: f64 = 0.0;
    for i in 0..steps {
        // a random walk biased into the block, bounded to a box around it
        let step = Vector3::new(
            rng.gen_range(-1.0..1.0),
            rng.gen_range(-1.0..1.0),
            rng.gen_range(-1.2..0.8),
        ) * 0.0015;
        pos = (pos + step)
            .sup(&Vector3::new(-0.01, -0.01, 0.0))
            .inf(&Vector3::new(0.058, 0.058, 0.07));
        let rot = UnitQuaternion::from_euler_angles(
            rng.gen_range(-0.1..0.1),
            rng.gen_range(-0.1..0.1),
            0.0,
        );
        let st = t
            .step(Pose {
                position: pos,
                rotation: rot,
            })
            .unwrap_or_else(|e| panic!("step {i}: {e}"));
        let ke = t.kinetic_energy();
        assert!(
            ke.is_finite() && t.model().wrench.iter().all(|w| w.is_finite()),
            "step {i}"
        );
        assert!(t.model().stiffness.iter().all(|w| w.is_finite()));
        max_ke = max_ke.max(ke);
        assert!(ke < 1.0, "energy blow-up at step {i}: {ke} J");
        if st.removed_voxels > 0 && i % 97 == 0 {
            t.surface
                .check_closed_manifold()
                .unwrap_or_else(|e| panic!("step {i}: {e}"));
        }
        // the deformed surface is its embedding of this step's nodes, whatever was cut before
        // (the packed list of moving vertices is kept in step with the vertices)
        if st.removed_voxels > 0 || i % 101 == 0 {
            for (v, vert) in t.surface.vertices.iter().enumerate() {
                if !t.surface.is_live(v as u32) {
                    continue;
                }
                let mut p = Vector3::zeros();
                for a in 0..8 {
                    p += t.sim.x[vert.nodes[a] as usize] * vert.weights[a];
                }
                let p = t.sim.frame.to_world(&p);
                assert!(
                    t.surface.positions[v] == p,
                    "step {i}: vertex {v} at {:?}, its embedding {p:?}",
                    t.surface.positions[v]
                );
            }
        }
    }
    t.surface.check_closed_manifold().unwrap();
    let remaining = t.sim.grid.occupied_voxels();
    assert_eq!(
        initial_voxels - remaining,
        t.removed_voxels,
        "removed voxels are counted exactly"
    );
    assert!(
        t.removed_voxels > 50,
        "the random tool cut ({} voxels)",
        t.removed_voxels
    );
    // removed volume is exactly removed voxels × voxel volume: the condensed masses say the same
    let mass = t.sim.grid.mass();
    assert!(
        (mass - 1000.0 * vv * remaining as f64).abs() < 1e-9 * mass,
        "Σ M = ρ V of the remaining voxels"
    );
    eprintln!(
        "{steps} steps: {} voxels cut, max kinetic energy {max_ke:.3e} J, {} elements",
        t.removed_voxels,
        t.sim.grid.elements.len()
    );
}

/// The compliant 6×6 goes out from a contact's first step, whatever the cadence (a refresh at
/// the onset), is refreshed again once the contacts changed by more than a quarter, and
/// stands between refreshes: never the penalty springs alone, which take the tissue for rigid.
#[test]
fn between_compliance_refreshes_the_last_compliant_stiffness_stands() {
    let sim = block([12, 12, 6], 0.004, 1, 5e3, 0.0, |p| p.z < 1e-9);
    let mut t = Tissue::new(sim, Tool::sphere(0.01, 0.0, 1e7));
    t.compliance_every = 5;
    let mut first_contact = None;
    let (mut at_refresh, mut between) = (0usize, 0);
    for i in 1..=40u64 {
        // from above the block down to 3 mm into it at 1 mm a step
        let z = 0.024 + 0.01 + 0.003 - 0.001 * i.min(6) as f64;
        let st = t.step(Pose::at(Vector3::new(0.024, 0.024, z))).unwrap();
        if t.model().contacts.is_empty() {
            assert!(first_contact.is_none(), "step {i}: the contact broke off");
            continue;
        }
        // a refresh is also due once the contacts grew or shrank by more than a quarter
        let n = t.model().contacts.len();
        if st.model_refreshed {
            at_refresh = n;
        } else {
            between += 1;
            assert!(
                4 * n.abs_diff(at_refresh) <= at_refresh,
                "step {i}: {n} contacts against {at_refresh} at the last refresh, none due"
            );
        }
        first_contact.get_or_insert(t.sim.steps);
        let k = t.model().stiffness[(2, 2)];
        let kp = t.model().penalty_stiffness[(2, 2)];
        assert!(
            k < 0.9 * kp,
            "step {i}: the published stiffness is the penalty springs' ({k} vs {kp})"
        );
    }
    // the onset between two refreshes of the cadence: without the refresh there, the first
    // steps would publish the penalty stiffness
    let first = first_contact.expect("the sphere touched");
    assert!(
        !first.is_multiple_of(5),
        "contact began at step {first}: a cadence step"
    );
    assert!(
        between > 10,
        "{between} steps between refreshes: the model stood in none"
    );
}

/// A tissue that starts with the blade already 4 mm in it (a fem node restarted mid-cut) holds
/// the tool out — no contact force, no cut — until the tool has left the body; it then pushes
/// and cuts as any tool. Without the guard the same start cuts at once what nobody cut.
#[test]
fn a_tool_in_the_body_at_the_start_is_held_out_until_it_leaves() {
    use incise_fem::tissue::Entry;
    let make = || block([16, 16, 8], 0.0025, 1, 2e4, 0.0, |p| p.z < 1e-9);
    let blade = Tool::blade(0.03, 0.02, 0.006, 0.002, 1e7);
    let top = 0.02;
    // identity orientation: the edge is 10 mm below the tool origin
    let at_depth = |d: f64| Pose::at(Vector3::new(0.02, 0.02, top + 0.01 - d));
    // (in the paper's mode: a blade at rest severs nothing, but removes what it holds)
    let mut plain = in_mode(Tissue::new(make(), blade.clone()), CutMode::Remove);
    for _ in 0..5 {
        plain.step(at_depth(0.004)).unwrap();
    }
    assert!(
        plain.removed_voxels > 0 && plain.tools[0].force().norm() > 0.1,
        "unguarded, a tool that starts inside cuts and pushes at once: {} voxels, {} N",
        plain.removed_voxels,
        plain.tools[0].force().norm()
    );

    let mut t = Tissue::new(make(), blade);
    t.guard_entry();
    // parked far away: nothing to decide yet
    t.step(Pose::at(Vector3::repeat(1e3))).unwrap();
    assert_eq!(t.tools[0].entry, Entry::Unchecked);
    for i in 0..20 {
        // moving deeper: a free blade would sever as it goes
        let st = t.step(at_depth(0.004 + 0.0001 * i as f64)).unwrap();
        assert_eq!(
            (st.contacts, st.removed_voxels, st.severed_faces),
            (0, 0, 0)
        );
    }
    assert_eq!(t.tools[0].entry, Entry::HeldOut);
    assert_eq!(cut(&t), 0, "nothing cut while held out");
    assert_eq!(t.tools[0].force().norm(), 0.0, "no force while held out");
    assert!(t.sim.max_displacement() < 1e-12, "the tissue stays at rest");
    // withdrawn to 3 mm above the surface: out of the body, free
    let above = at_depth(-0.003);
    t.step(above).unwrap();
    assert_eq!(t.tools[0].entry, Entry::Free);
    // and in again: it pushes and cuts as any tool
    let (most, cut) = press(&mut t, above, 3.0, 200);
    eprintln!("after re-entry: |F| up to {most:.3} N, {cut} voxels cut");
    assert!(most > 0.5 && cut > 0, "{most} N, {cut} voxels");
}

/// A blade moving 10× its own thickness in one step (here 20 mm down through a 20 mm block,
/// edge first) cuts everything its edge swept — the block parts in two — where cutting at the
/// step's end pose only left it whole (an uncut bridge the height of the block).
#[test]
fn a_blade_faster_than_its_width_per_step_leaves_no_uncut_bridge() {
    let make = || block([16, 16, 8], 0.0025, 1, 2e4, 0.0, |p| p.z < 1e-9);
    // 2 mm thick, edge radius 1 mm, longer than the block is wide; its plane 0.05 mm past the
    // voxel centres of column i = 8 (x = 21.25 mm): the edge reaches that column only
    let blade = Tool::blade(0.06, 0.02, 0.002, 0.001, 1e7);
    let (x, y) = (0.0213, 0.02);
    // the edge is height/2 = 10 mm below the tool origin
    let edge_at = |z: f64| Pose::at(Vector3::new(x, y, z + 0.01));
    let cut = |sweeping: bool| {
        let mut t = in_mode(Tissue::new(make(), blade.clone()), CutMode::Remove);
        t.step(edge_at(0.019)).unwrap();
        if !sweeping {
            // the end pose only: what the cut was before the sweep
            t.tools[0].swept_from = None;
        }
        t.step(edge_at(-0.002)).unwrap();
        t.step(edge_at(-0.002)).unwrap();
        (t.removed_voxels, t.sim.grid.components())
    };
    let (swept, parts) = cut(true);
    let (end_only, whole) = cut(false);
    eprintln!("swept: {swept} voxels cut, {parts} parts; end pose only: {end_only} voxels, {whole} part(s)");
    // the whole column under the edge: 16 (y) × 8 (z) voxels
    assert_eq!(swept, 16 * 8, "every voxel centre the edge passed over");
    assert_eq!(parts, 2, "the block is cut through");
    assert_eq!(
        whole, 1,
        "cutting at the end pose only leaves the block whole"
    );
    assert!(end_only < swept);

    // separate mode: every face across the edge's plane that it swept, and only those — the
    // 16 × 8 faces between columns 8 and 9, none lost
    let mut t = Tissue::new(make(), blade.clone());
    assert_eq!(t.cut_mode, CutMode::Separate);
    t.step(edge_at(0.019)).unwrap();
    t.step(edge_at(-0.002)).unwrap();
    t.step(edge_at(-0.002)).unwrap();
    let g = &t.sim.grid;
    let mut expected: Vec<u64> = Vec::new();
    for k in 0..8 {
        for j in 0..16 {
            expected.push(incise_fem::grid::face_key(8 + 16 * (j + 16 * k), 0));
        }
    }
    expected.sort_unstable();
    let mut severed: Vec<u64> = g.severed.iter().copied().collect();
    severed.sort_unstable();
    eprintln!(
        "separate: {} faces severed, {} parts",
        severed.len(),
        g.components()
    );
    assert_eq!(severed, expected, "the faces the edge swept");
    assert_eq!(
        (t.removed_voxels, g.components(), g.voxel_parts()),
        (0, 2, 2)
    );
    t.surface.check_closed_manifold().unwrap();
}

/// The sweep's samples: none for a still tool, spaced a quarter of the shape's thinnest extent,
/// rotation counted at the shape's reach, a jump cut at its end only.
#[test]
fn the_sweep_is_sampled_at_a_quarter_of_the_shape() {
    use incise_fem::cut::{sweep, MAX_SWEEP_M};
    let edge = Tool::blade(0.04, 0.02, 0.006, 0.002, 1e7).cutting.unwrap();
    let a = Pose::at(Vector3::zeros());
    assert_eq!(sweep(&edge, &a, &a).len(), 1);
    let b = Pose::at(Vector3::new(0.0, 0.0, -0.01));
    // 10 mm over 4 mm / 4
    assert_eq!(sweep(&edge, &a, &b).len(), 10);
    assert_eq!(sweep(&edge, &a, &b).last().unwrap().position, b.position);
    let far = Pose::at(Vector3::new(0.0, 0.0, -2.0 * MAX_SWEEP_M));
    assert_eq!(sweep(&edge, &a, &far).len(), 1, "a jump");
    let turned = Pose {
        position: Vector3::zeros(),
        rotation: UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 0.1),
    };
    let n = sweep(&edge, &a, &turned).len();
    let reach = edge.bound();
    assert_eq!(n, (0.1 * reach / 0.001).ceil() as usize, "{n}");
}

/// `[tool] cut_pressure_pa`: the edge starts cutting when the contact pressure on it reaches the
/// threshold — at the same force whatever the voxel size (the same block at h and h/2, the same
/// 5 mm coarse cells), in either mode — while the broad face pushed to a larger force does not cut.
#[test]
fn the_cut_starts_at_a_pressure_whatever_the_voxel_size() {
    let pc = 1.0e4;
    let blade = {
        let mut b = Tool::blade(0.03, 0.02, 0.006, 0.002, 1e7);
        b.cut_pressure = Some(pc);
        b
    };
    // lower at 1 cm/s until it cuts; the force on the tool at the first cut
    let first_cut = |h: f64, levels: u32, mode: CutMode| -> (f64, f64) {
        let n = (0.04 / h).round() as usize;
        let sim = block([n, n, n / 2], h, levels, 2e4, 0.0, |p| p.z < 1e-9);
        let mut t = in_mode(Tissue::new(sim, blade.clone()), mode);
        let mut pose = Pose::at(Vector3::new(0.02, 0.02, 0.02 + 0.0101));
        for _ in 0..600 {
            pose.position.z -= 0.01 * t.sim.params.dt;
            let st = t.step(pose).unwrap();
            if st.removed_voxels + st.severed_faces > 0 {
                return (t.tools[0].force().norm(), t.tools[0].edge_pressure);
            }
        }
        panic!("h {h}: no cut in 6 s");
    };
    for mode in [CutMode::Separate, CutMode::Remove] {
        let (f1, p1) = first_cut(0.0025, 1, mode);
        let (f2, p2) = first_cut(0.00125, 2, mode);
        eprintln!("{mode:?}: first cut at {f1:.3} N ({p1:.0} Pa) at h = 2.5 mm, {f2:.3} N ({p2:.0} Pa) at h = 1.25 mm");
        assert!(p1 >= pc && p2 >= pc);
        assert!(
            (f1 - f2).abs() < 0.2 * f1.max(f2),
            "{mode:?}: {f1} N vs {f2} N"
        );
    }
    // the broad face down, pressed to 3 N: it bears more force than the edge cut at, and cuts
    // nothing
    let sim = block([16, 16, 8], 0.0025, 1, 2e4, 0.0, |p| p.z < 1e-9);
    let mut flat = Tissue::new(sim, blade.clone());
    let q = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f64::consts::FRAC_PI_2);
    let (most, cut_flat) = press(
        &mut flat,
        Pose {
            position: Vector3::new(0.02, 0.02, 0.02 + 0.0031),
            rotation: q,
        },
        3.0,
        200,
    );
    eprintln!(
        "flat: up to {most:.3} N, {:.0} Pa on the edge, {cut_flat} cut",
        flat.tools[0].edge_pressure
    );
    assert!(most > 2.7, "the face pressed with ~3 N ({most})");
    assert_eq!(cut_flat, 0, "the broad face does not cut");
}

/// The paper's stated limitation: a thin blade squeezed between the two lips of its own cut.
/// A 20 × 10 × 10 mm block cut through at x = 10 mm, a 1 mm blade in the cut, and the block's
/// ends pushed 3 mm towards it (the lips press on both faces of the blade). Each lip's vertices
/// must stay on their own side — the plain nearest-face push flips at the blade's mid-plane and
/// pushes a lip that presses in past it straight through — and the force on the blade grows and
/// holds smoothly, without any rate limiter (the fem's own force, each step).
/// Returns (the deepest a vertex went past the blade's far face, m; the largest step-to-step
/// change of the total contact force over its largest value; that largest value, N).
fn squeezed_blade(track_sides: bool) -> (f64, f64, f64) {
    let h = 0.001;
    let fix = |p: Vector3<f64>| p.x < 1e-9 || p.x > 0.02 - 1e-9;
    let sim = block([20, 10, 10], h, 1, 5e3, 0.0, fix);
    let mut blade = Tool::blade(0.03, 0.03, 0.001, 0.0002, 2e6);
    blade.cutting = None;
    let mut t = Tissue::new(sim, blade);
    t.track_sides = track_sides;
    // the cut: every face between voxel columns 9 and 10
    let d = t.sim.grid.dims;
    let faces: Vec<u64> = (0..d[1] * d[2])
        .map(|yz| (9 + d[0] * yz) as u64 * 3)
        .collect();
    t.sever_faces(&faces);
    assert_eq!(t.sim.grid.voxel_parts(), 2);
    let mid = 0.010;
    let pose = Pose::at(Vector3::new(mid, 0.005, 0.005));
    let ends: Vec<usize> = (0..t.sim.x.len()).filter(|&n| t.sim.fixed[n]).collect();
    let (mut through, mut jump, mut fmax, mut last): (f64, f64, f64, Option<f64>) =
        (0.0, 0.0, 0.0, None);
    for i in 1..=300 {
        let s = 0.003 * (i as f64 / 150.0).min(1.0);
        for &n in &ends {
            let r = t.sim.rest[n];
            t.sim.x[n].x = if r.x < mid { r.x + s } else { r.x - s };
        }
        t.step(pose).unwrap();
        // each vertex against its material's side: its voxel's centre at rest
        for (v, vert) in t.surface.vertices.iter().enumerate() {
            if !t.surface.is_live(v as u32) {
                continue;
            }
            let side = if t.sim.grid.voxel_coords(vert.voxel as usize)[0] < 10 {
                -1.0
            } else {
                1.0
            };
            let x = t.surface.positions[v].x;
            // past the far face: side · (x − mid) < −thickness / 2
            through = through.max(-side * (x - mid) - 0.0005);
        }
        let f: f64 = t
            .model()
            .contacts
            .iter()
            .map(|c| c.stiffness * c.depth)
            .sum();
        assert!(f.is_finite());
        // (the first steps: the lips give way around the blade just put into the cut)
        if let (Some(l), true) = (last, i > 20) {
            if (f - l).abs() > jump {
                jump = (f - l).abs();
                if std::env::var_os("INCISE_DEBUG_BLADE").is_some() {
                    eprintln!("step {i}: force {l} → {f} N");
                }
            }
        }
        last = Some(f);
        fmax = fmax.max(f);
    }
    (through, jump / fmax, fmax)
}

#[test]
fn a_thin_blade_squeezed_by_the_lips_of_its_cut_holds_them_apart() {
    let (through, jump, fmax) = squeezed_blade(true);
    eprintln!("sides kept: {:.3} mm past the far face at most; force up to {fmax:.4} N, step change ≤ {:.1} % of it", through * 1e3, jump * 100.0);
    let (through_plain, jump_plain, fmax_plain) = squeezed_blade(false);
    eprintln!("plain nearest face: {:.3} mm past the far face; force up to {fmax_plain:.4} N, step change ≤ {:.1} %", through_plain * 1e3, jump_plain * 100.0);
    assert!(fmax > 0.01, "the lips pressed on the blade: {fmax} N");
    assert!(
        through <= 0.0,
        "a lip went through the blade: {through} m past its far face"
    );
    assert!(
        jump < 0.05,
        "the force jumped by {jump} of its peak in one step"
    );
    // without the sides, a lip goes through (what the test would catch)
    assert!(
        through_plain > 0.0005,
        "the plain push did not go through: {through_plain}"
    );
}
