//! Mechanics against independent values: cantilever vs Euler–Bernoulli/Timoshenko, coarse vs fine
//! discretisation of the same mesh, patch tests, rigid rotations, Σ M = ρV, dynamics settling to
//! the static solution, and the solver strategies agreeing.

use incise_fem::grid::{BranchedGrid, Material, Materials};
use incise_fem::solver::Method;
use incise_fem::{phantom, Frame, Scene, Simulation, SolverParams};
use nalgebra::{Rotation3, Vector3};

fn material(e: f64, nu: f64, rho: f64) -> Materials {
    Materials::uniform(Material {
        name: "m".into(),
        young_modulus: e,
        poisson_ratio: nu,
        density: rho,
    })
}

/// A bar of `n` voxels (length along x) of size h, clamped at x = 0, at `levels`.
fn cantilever(n: [usize; 3], h: f64, levels: u32, e: f64, nu: f64, rho: f64, g: f64) -> Simulation {
    let vol = phantom::build("box", n, [h; 3]).unwrap();
    let grid = BranchedGrid::build(&vol, levels, &material(e, nu, rho), &mut |_, _| {});
    let fixed: Vec<bool> = (0..grid.nodes())
        .map(|i| grid.node_rest(i).x < 1e-12)
        .collect();
    let params = SolverParams {
        gravity: Vector3::new(0.0, 0.0, -g),
        ..Default::default()
    };
    Simulation::new(grid, Frame::identity(), params, fixed)
}

fn tip_deflection(sim: &Simulation, len: f64, b: f64, t: f64) -> f64 {
    -sim.probe(Vector3::new(len * (1.0 - 1e-9), b / 2.0, t / 2.0))
        .unwrap()
        .z
}

#[test]
fn cantilever_converges_to_beam_theory() {
    // 0.16 m × 0.02 m × 0.02 m, E = 1 MPa, ν = 0, ρ = 1000, g = 0.1 m/s² (small: linear regime)
    let (len, t, e, rho, g): (f64, f64, f64, f64, f64) = (0.16, 0.02, 1e6, 1000.0, 0.1);
    let nu = 0.0;
    let q = rho * g * t * t; // N/m
    let i = t.powi(4) / 12.0;
    let eb = q * len.powi(4) / (8.0 * e * i);
    let gmod = e / (2.0 * (1.0 + nu));
    let timoshenko = eb + q * len * len / (2.0 * (5.0 / 6.0) * gmod * t * t);
    // the static solves' linear systems by the direct factorisation, then by the multigrid
    for method in [Method::Direct, Method::PcgMultigrid] {
        let mut errors = Vec::new();
        for k in [1usize, 2, 4, 8] {
            let mut sim = cantilever([8 * k, k, k], t / k as f64, 0, e, nu, rho, g);
            if method == Method::PcgMultigrid {
                sim.set_solver(method, 1e-10, 2000);
            }
            sim.solve_static(20).unwrap();
            let d = tip_deflection(&sim, len, t, t);
            errors.push(((d - timoshenko) / timoshenko).abs());
            eprintln!("{}: {k} elements through the thickness: tip {d:.6e} m, EB {eb:.6e}, Timoshenko {timoshenko:.6e}, error {:.2}%", method.name(), 100.0 * errors.last().unwrap());
        }
        for w in errors.windows(2) {
            assert!(w[1] < w[0], "error must fall under refinement: {errors:?}");
        }
        assert!(
            *errors.last().unwrap() < 0.03,
            "{}: finest mesh within 3% of beam theory: {errors:?}",
            method.name()
        );
    }
}

#[test]
fn coarse_level_over_full_cells_equals_the_fine_discretisation_of_the_coarse_mesh() {
    // level 1 over 32×4×4 voxels of h  ==  level 0 over 16×2×2 voxels of 2h  (paper eq. 2)
    // and level 2 over 64×8×8 voxels of h/2 gives the same mesh again.
    let runs = [
        ([16, 2, 2], 0.01, 0),
        ([32, 4, 4], 0.005, 1),
        ([64, 8, 8], 0.0025, 2),
    ];
    let mut tips = Vec::new();
    let mut states = Vec::new();
    for (n, h, l) in runs {
        let mut sim = cantilever(n, h, l, 2e5, 0.3, 1000.0, 1.0);
        assert_eq!(sim.grid.elements.len(), 64);
        sim.solve_static(20).unwrap();
        tips.push(tip_deflection(&sim, 0.16, 0.02, 0.02));
        let mut nodes: Vec<(Vector3<f64>, Vector3<f64>)> = (0..sim.grid.nodes())
            .map(|i| (sim.rest[i], sim.displacement(i)))
            .collect();
        nodes.sort_by(|a, b| {
            a.0.iter()
                .zip(b.0.iter())
                .map(|(x, y)| x.total_cmp(y))
                .find(|o| o.is_ne())
                .unwrap_or(std::cmp::Ordering::Equal)
        });
        states.push(nodes);
    }
    let scale = tips[0].abs();
    for s in &states[1..] {
        for ((xa, ua), (xb, ub)) in states[0].iter().zip(s) {
            assert!((xa - xb).norm() < 1e-12);
            assert!((ua - ub).norm() <= 1e-9 * scale, "{ua} vs {ub}");
        }
    }
}

#[test]
fn patch_test_affine_displacement_is_reproduced_inside() {
    // a ball at level 1 (partial elements at its surface); every node not surrounded by eight
    // full elements gets the affine displacement; the rest must follow it exactly.
    let vol = phantom::build("sphere", [24, 24, 24], [0.004; 3]).unwrap();
    let grid = BranchedGrid::build(&vol, 1, &material(1e4, 0.35, 1000.0), &mut |_, _| {});
    let full = 8usize;
    let mut full_count = vec![0usize; grid.nodes()];
    for el in &grid.elements {
        if el.voxels.len() == full {
            for &n in &el.nodes {
                full_count[n as usize] += 1;
            }
        }
    }
    let prescribed: Vec<bool> = full_count.iter().map(|&c| c < 8).collect();
    let free = prescribed.iter().filter(|&&p| !p).count();
    assert!(free > 50, "enough interior nodes ({free})");
    let a = nalgebra::Matrix3::new(2e-4, 5e-5, -3e-5, 5e-5, -1e-4, 4e-5, -3e-5, 4e-5, 3e-4); // symmetric: no rotation
    let b = Vector3::new(1e-5, -2e-5, 3e-5);
    let params = SolverParams {
        gravity: Vector3::zeros(),
        ..Default::default()
    };
    let mut sim = Simulation::new(grid, Frame::identity(), params, prescribed.clone());
    for n in 0..sim.x.len() {
        if prescribed[n] {
            sim.x[n] = sim.rest[n] + a * sim.rest[n] + b;
        }
    }
    sim.solve_static(10).unwrap();
    let mut worst: f64 = 0.0;
    for n in 0..sim.x.len() {
        let expect = a * sim.rest[n] + b;
        worst = worst.max((sim.displacement(n) - expect).norm() / expect.norm());
    }
    assert!(
        worst < 1e-9,
        "affine field reproduced: worst relative error {worst:e}"
    );
}

#[test]
fn rigid_rotation_gives_zero_corotational_force() {
    let scene = Scene::load("liver").unwrap();
    let mut sim = scene.simulation(&mut |_, _| {}).unwrap();
    // reference force scale: a 1% stretch
    for n in 0..sim.x.len() {
        sim.x[n] = sim.rest[n] * 1.01;
    }
    let stretch: f64 = sim
        .elastic_forces()
        .iter()
        .map(|f| f.norm())
        .fold(0.0, f64::max);
    assert!(stretch > 0.0);
    for (axis, angle) in [
        (Vector3::x(), 0.4),
        (Vector3::new(1.0, 2.0, -0.5), 1.3),
        (Vector3::z(), 3.0),
    ] {
        let q = Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle);
        let t = Vector3::new(0.3, -1.0, 2.0);
        let mut s2 = Simulation::new(
            sim.grid.clone(),
            Frame::identity(),
            sim.params.clone(),
            sim.fixed.clone(),
        );
        for n in 0..s2.x.len() {
            s2.x[n] = q * s2.rest[n] + t;
        }
        let worst: f64 = s2
            .elastic_forces()
            .iter()
            .map(|f| f.norm())
            .fold(0.0, f64::max);
        assert!(
            worst < 1e-9 * stretch,
            "rotation by {angle} rad: force {worst:e} vs 1% stretch {stretch:e}"
        );
    }
}

#[test]
fn mass_is_rho_v_per_element_and_globally() {
    for name in ["liver", "breast", "u-tube", "sphere"] {
        let scene = Scene::load(name).unwrap();
        let grid = scene.build_grid(&mut |_, _| {});
        let vv = scene.volume.voxel_volume();
        let rho =
            |label: u32| scene.materials.list[scene.materials.of_label(label) as usize].density;
        let mut total = 0.0;
        for el in &grid.elements {
            let expect: f64 = el
                .voxels
                .iter()
                .map(|&g| rho(scene.volume.labels[g as usize]) * vv)
                .sum();
            let got = el.matrices.total_mass();
            assert!(
                (got - expect).abs() <= 1e-12 * expect,
                "{name}: element mass {got} vs ρV {expect}"
            );
            total += expect;
        }
        let counted: f64 = scene
            .volume
            .label_counts()
            .iter()
            .map(|(&l, &c)| rho(l) * vv * c as f64)
            .sum();
        assert!(
            (grid.mass() - counted).abs() <= 1e-10 * counted,
            "{name}: {} vs {counted}",
            grid.mass()
        );
        assert!((total - counted).abs() <= 1e-10 * counted);
    }
}

#[test]
fn damped_dynamics_settle_to_the_static_solution() {
    let mut stat = cantilever([16, 2, 2], 0.01, 0, 2e5, 0.3, 1000.0, 1.0);
    stat.solve_static(20).unwrap();
    let target = tip_deflection(&stat, 0.16, 0.02, 0.02);
    let mut dynm = cantilever([16, 2, 2], 0.01, 0, 2e5, 0.3, 1000.0, 1.0);
    dynm.params.rayleigh_mass = 5.0;
    dynm.params.dt = 0.01;
    for _ in 0..600 {
        dynm.step().unwrap();
    }
    let got = tip_deflection(&dynm, 0.16, 0.02, 0.02);
    assert!(
        ((got - target) / target).abs() < 1e-3,
        "dynamic rest {got:e} vs static {target:e}"
    );
    assert!(dynm.kinetic_energy() < 1e-9);
}

#[test]
fn solver_strategies_agree() {
    let mut runs = Vec::new();
    for m in Method::ALL {
        let mut scene = Scene::load("sphere").unwrap();
        scene.solver.method = m;
        scene.solver.tolerance = 1e-12;
        // the multigrid with coarse levels even on this small scene
        scene.solver.multigrid_coarsest = 10;
        let mut sim = scene.simulation(&mut |_, _| {}).unwrap();
        for _ in 0..40 {
            sim.step().unwrap();
        }
        runs.push(sim.x.clone());
    }
    let scale = 1e-3;
    for r in &runs[1..] {
        let diff = r
            .iter()
            .zip(&runs[0])
            .map(|(a, b)| (a - b).norm())
            .fold(0.0, f64::max);
        assert!(diff < 1e-8 * scale, "methods differ by {diff:e} m");
    }
}

#[test]
fn anisotropic_voxels_make_box_elements() {
    let scene = Scene::load("breast").unwrap();
    let grid = scene.build_grid(&mut |_, _| {});
    assert_eq!(grid.cell_size, [0.0015 * 8.0, 0.0015 * 8.0, 0.004 * 8.0]);
    assert_eq!(grid.voxel, [0.0015, 0.0015, 0.004]);
}

/// Two pillars side by side in one volume, label 1 and label 2, the same shape, fixed at their
/// base, under the same gravity: with the paper's per-voxel materials condensed into the coarse
/// elements (§2.2), each sags by ρ g / E of its own tissue — the ratio of the sags is the ratio
/// of the Young's moduli (linear elasticity: the same geometry, ν and load), here the brain
/// scene's grey (1.389 kPa) and white matter (1.895 kPa). With equal moduli they sag alike, so
/// the difference is the tissue's, not the pillars' place in the grid.
#[test]
fn tissue_matters_two_labels_with_different_moduli_sag_in_their_ratio() {
    for method in [Method::Direct, Method::PcgMultigrid] {
        two_labels_sag_in_their_ratio(method);
    }
}

fn two_labels_sag_in_their_ratio(method: Method) {
    let sag = |e1: f64, e2: f64| -> (f64, f64) {
        let h = 0.003;
        let mut vol = incise_fem::LabelVolume::new([12, 4, 16], [h; 3], Frame::identity()).unwrap();
        for z in 0..16 {
            for y in 0..4 {
                for x in 0..12 {
                    // pillars x 0..4 (label 1) and x 8..12 (label 2); a 4-voxel gap between
                    let l = match x {
                        0..=3 => 1,
                        8..=11 => 2,
                        _ => 0,
                    };
                    vol.labels[x + 12 * (y + 4 * z)] = l;
                }
            }
        }
        let m = |name: &str, e: f64| Material {
            name: name.into(),
            young_modulus: e,
            poisson_ratio: 0.45,
            density: 1040.0,
        };
        let mats = Materials {
            list: vec![m("grey", e1), m("white", e2)],
            by_label: [(1, 0), (2, 1)].into_iter().collect(),
            default: 0,
        };
        let grid = BranchedGrid::build(&vol, 1, &mats, &mut |_, _| {});
        assert_eq!(grid.components(), 2, "two separate pillars");
        let fixed: Vec<bool> = (0..grid.nodes())
            .map(|i| grid.node_rest(i).z < 1e-12)
            .collect();
        let params = SolverParams {
            // the brain's weight in CSF (config/brain.toml): small, so linear
            gravity: Vector3::new(0.0, 0.0, -0.31),
            ..Default::default()
        };
        let mut sim = Simulation::new(grid, Frame::identity(), params, fixed);
        if method == Method::PcgMultigrid {
            // coarse levels even on these two small pillars
            sim.params.multigrid_coarsest = 4;
            sim.set_solver(method, 1e-10, 2000);
        }
        sim.solve_static(30).unwrap();
        let top = |left: bool| {
            (0..sim.grid.nodes())
                .filter(|&n| {
                    let r = sim.grid.node_rest(n);
                    (r.x < 0.018) == left && r.z > 0.048 - 1e-9
                })
                .map(|n| -sim.displacement(n).z)
                .fold(0.0, f64::max)
        };
        (top(true), top(false))
    };
    let (grey, white) = sag(1389.0, 1895.0);
    assert!(
        grey > 1e-6 && white > 1e-6,
        "both sag: {grey:e}, {white:e} m"
    );
    let ratio = grey / white;
    assert!(
        (ratio - 1895.0 / 1389.0).abs() < 0.01 * 1895.0 / 1389.0,
        "{}: sag ratio {ratio} vs E ratio {}",
        method.name(),
        1895.0 / 1389.0
    );
    let (a, b) = sag(1389.0, 1389.0);
    assert!(
        (a - b).abs() < 1e-9 * a,
        "equal tissue sags alike: {a:e} vs {b:e}"
    );
}

/// The sheet of issue #15: 40 × 4 × 40 voxels of 1 mm (ν 0.3, ρ 1000), hanging from its top face
/// under its own weight, at `levels`.
fn hanging_sheet(e: f64, levels: u32) -> Simulation {
    let vol = phantom::build("box", [40, 4, 40], [0.001; 3]).unwrap();
    let grid = BranchedGrid::build(&vol, levels, &material(e, 0.3, 1000.0), &mut |_, _| {});
    let top = (0..grid.nodes())
        .map(|i| grid.node_rest(i).z)
        .fold(f64::MIN, f64::max);
    let fixed: Vec<bool> = (0..grid.nodes())
        .map(|i| grid.node_rest(i).z >= top - 1e-9)
        .collect();
    let params = SolverParams {
        dt: 0.005,
        gravity: Vector3::new(0.0, 0.0, -9.81),
        // well damped, so that the dynamic run settles in a few seconds (the rest state does
        // not depend on the damping)
        rayleigh_mass: 20.0,
        rayleigh_stiffness: 0.0,
        method: Method::Direct,
        ..Default::default()
    };
    Simulation::new(grid, Frame::identity(), params, fixed)
}

fn sag(sim: &Simulation) -> f64 {
    (0..sim.grid.nodes())
        .map(|n| -sim.displacement(n).z)
        .fold(0.0, f64::max)
}

/// Soft tissue's static solve converges (issue #15: the plain corotational iteration ran away to
/// 1.1 m on this sheet at 10 kPa) and agrees with a dynamic run of the same model settled to
/// rest, within 2 %, at 10 kPa (2 % strain; there also with scikit-fem's linear solution, 0.78
/// mm, quoted in the issue), at 1 kPa (brain-soft: ~20 %) and at 500 Pa.
#[test]
fn a_soft_hanging_sheet_sags_to_where_its_dynamics_settle() {
    for e in [1.0e4, 1.0e3, 500.0] {
        let mut stat = hanging_sheet(e, 1);
        let solved = stat
            .solve_static(40)
            .unwrap_or_else(|err| panic!("E = {e} Pa: {err}"));
        assert!(solved.residual <= 1e-6, "E = {e}: {solved:?}");
        let s_static = sag(&stat);
        let mut dynamic = hanging_sheet(e, 1);
        let mut last = 0.0;
        let mut steps = 0;
        // until it is at rest: the sag still for 100 steps
        loop {
            for _ in 0..100 {
                dynamic.step().unwrap();
            }
            steps += 100;
            let s = sag(&dynamic);
            if (s - last).abs() <= 1e-5 * s || steps >= 4000 {
                last = s;
                break;
            }
            last = s;
        }
        let rel = (s_static - last).abs() / last;
        eprintln!(
            "E = {e} Pa: static sag {:.4} mm ({} iterations, {} load steps, residual {:.1e}); dynamic at rest after {steps} steps {:.4} mm; {:.3} %",
            s_static * 1e3,
            solved.iterations,
            solved.load_steps,
            solved.residual,
            last * 1e3,
            rel * 100.0
        );
        assert!(steps < 4000, "E = {e}: the dynamic run did not settle");
        assert!(
            rel < 0.02,
            "E = {e}: static {s_static} m vs settled {last} m"
        );
        // a sag, not a run-away: below the sheet's own height
        assert!(s_static < 0.02, "E = {e}: {s_static} m");
        if e == 1.0e4 {
            assert!(
                (s_static - 0.78e-3).abs() < 0.02 * 0.78e-3,
                "scikit-fem: 0.78 mm; {s_static} m"
            );
        }
    }
}

/// A column of 1 × 1 × 3 elements (2 kPa) held at its base, its top loaded downwards with
/// `load` times the force that would shorten it by its own length in linear elasticity (E·A):
/// past 1 the elements are pushed through themselves (det F < 0) and held there under the load;
/// then the load is released: a corotational element that inverted must come back to its rest
/// shape. (Returns the elements inverted under load, the largest displacement after release in
/// cells, and the elements still inverted.)
fn inverted_column_recovers(load: f64) -> (usize, f64, usize) {
    let vol = phantom::build("box", [2, 2, 6], [0.005; 3]).unwrap();
    let e_mod = 2000.0;
    let grid = BranchedGrid::build(&vol, 1, &material(e_mod, 0.3, 1000.0), &mut |_, _| {});
    let fixed: Vec<bool> = (0..grid.nodes())
        .map(|i| grid.node_rest(i).z <= 1e-9)
        .collect();
    let params = SolverParams {
        dt: 0.005,
        gravity: Vector3::zeros(),
        rayleigh_mass: 5.0,
        rayleigh_stiffness: 0.0,
        method: Method::Direct,
        ..Default::default()
    };
    let mut sim = Simulation::new(grid, Frame::identity(), params, fixed);
    let h = 0.01;
    let top: Vec<usize> = (0..sim.x.len())
        .filter(|&n| sim.rest[n].z > 2.5 * h)
        .collect();
    let total = load * e_mod * h * h;
    for &n in &top {
        sim.f_ext[n] = Vector3::new(0.0, 0.0, -total / top.len() as f64);
    }
    for _ in 0..1500 {
        sim.step().unwrap();
    }
    let inverted = sim.inverted_elements();
    for f in &mut sim.f_ext {
        *f = Vector3::zeros();
    }
    for _ in 0..2000 {
        sim.step().unwrap();
    }
    (
        inverted,
        sim.max_displacement() / h,
        sim.inverted_elements(),
    )
}

#[test]
fn an_inverted_element_recovers_its_rest_shape_when_released() {
    for load in [1.5, 3.0] {
        let (under, rest, after) = inverted_column_recovers(load);
        eprintln!("load {load} E·A: {under} inverted under it; after release {after}, max displacement {rest:.2e} of a cell");
        assert!(
            under >= 1,
            "load {load}: no element inverted under the load"
        );
        assert_eq!(after, 0, "load {load}: still inverted after release");
        assert!(rest < 1e-3, "load {load}: {rest} of a cell from rest");
    }
}

/// Every shipped scene that holds its body (a fixed face) made as soft as brain tissue gets (all
/// its materials at 500 Pa): the static solve under gravity converges, and what it returns is an
/// equilibrium by a measure of its own — the scene's dynamics started at rest from it barely
/// move (< 1 % of the static displacement in 20 steps). Too few iterations for it: an error
/// with the residual reached, and the body where it was (never a silent wrong answer).
#[test]
fn static_solves_of_the_scenes_converge_at_500_pa() {
    let mut failed_at_one = 0;
    for name in ["cantilever", "sphere", "u-tube", "liver", "brain"] {
        let mut scene = Scene::load(name).unwrap();
        for m in &mut scene.materials.list {
            m.young_modulus = 500.0;
        }
        let mut sim = scene.simulation(&mut |_, _| {}).unwrap();
        // (a body held nowhere has no static state; one without gravity, the u-tube, no load)
        if !sim.fixed.iter().any(|&f| f) || sim.params.gravity.norm() == 0.0 {
            continue;
        }
        let solved = sim
            .solve_static(60)
            .unwrap_or_else(|e| panic!("{name} at 500 Pa: {e}"));
        let u = sim.max_displacement();
        assert!(u.is_finite() && u > 0.0, "{name}: {u}");
        let x0 = sim.x.clone();
        for _ in 0..20 {
            sim.step().unwrap();
        }
        let moved = sim
            .x
            .iter()
            .zip(&x0)
            .map(|(a, b)| (a - b).norm())
            .fold(0.0, f64::max);
        eprintln!(
            "{name} at 500 Pa: {} relaxation steps, {} iterations, {} load steps, residual {:.1e}; max displacement {:.3} mm; dynamics from it moved {:.2e} mm in 20 steps",
            solved.relaxation_steps,
            solved.iterations,
            solved.load_steps,
            solved.residual,
            u * 1e3,
            moved * 1e3
        );
        assert!(
            moved < 0.01 * u,
            "{name}: the static state is no equilibrium: moved {moved} m of {u} m"
        );

        let mut again = scene.simulation(&mut |_, _| {}).unwrap();
        let rest = again.x.clone();
        match again.solve_static(1) {
            Err(incise_fem::SimError::StaticNoConvergence {
                iterations,
                residual,
            }) => {
                assert!(iterations >= 1, "{name}: {iterations}");
                assert!(
                    residual.is_finite() && residual > 1e-9,
                    "{name}: {residual}"
                );
                assert_eq!(
                    again.x, rest,
                    "{name}: a failed static solve leaves the body where it was"
                );
                failed_at_one += 1;
            }
            // (the brain, held over its lower half, settles within the relaxation's first
            // steps and one iteration finishes it: then it must be the same answer)
            Ok(s) => {
                let v = again.max_displacement();
                assert!(
                    s.residual <= 1e-6 && (v - u).abs() <= 0.01 * u,
                    "{name}: one iteration at 500 Pa: {s:?}, {v} m against {u} m"
                );
            }
            Err(e) => panic!("{name}: one iteration at 500 Pa: {e}"),
        }
    }
    assert!(
        failed_at_one >= 2,
        "the failure path ran on {failed_at_one} scenes"
    );
}

/// No node of the brain hangs loose: under its own weight (in CSF, held over its lower half) the
/// largest displacement of a node is the tissue's, within twice the largest displacement of a
/// voxel's centre (each interpolated in its element). Without the void's stiffness
/// (`condense::VOID_STIFFNESS`) the empty corner of a surface element, ~1/4096 of a voxel's
/// mass and ~10⁻⁷ of an element's stiffness, sagged 9.7 mm where the tissue sagged 0.36 mm
/// (with it: 0.49 mm and 0.36 mm).
#[test]
fn no_node_of_the_brain_hangs_loose_under_its_weight() {
    let scene = Scene::load("brain").unwrap();
    let mut sim = scene.simulation(&mut |_, _| {}).unwrap();
    sim.solve_static(60).unwrap();
    let nodes = sim.max_displacement();
    let g = &sim.grid;
    let mut tissue = 0.0f64;
    for el in &g.elements {
        let s = (1usize << el.level) as f64;
        for &v in &el.voxels {
            let p = g.voxel_coords(v as usize);
            let u: [f64; 3] =
                std::array::from_fn(|d| (p[d] as f64 + 0.5 - el.origin[d] as f64) / s);
            let mut d = nalgebra::Vector3::zeros();
            for a in 0..8 {
                d += sim.displacement(el.nodes[a] as usize) * incise_fem::hex::shape_value(a, u);
            }
            tissue = tissue.max(d.norm());
        }
    }
    eprintln!(
        "brain under its weight: nodes {:.3} mm, voxel centres {:.3} mm",
        nodes * 1e3,
        tissue * 1e3
    );
    assert!(tissue > 1e-5, "the brain sags: {tissue} m");
    assert!(
        nodes <= 2.0 * tissue,
        "a node hangs loose: {nodes} m against the tissue's {tissue} m"
    );
}
