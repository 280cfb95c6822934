//! The `incise` command as users run it: JSON keys, numbers against the library and against
//! independent counts, and clear errors on bad input (exit status 1, message naming the file).
mod common;

use incise_fem::nifti::{self, LabelType};
use incise_fem::{Frame, LabelVolume};
use incise_msgs::{BenchSimReport, SceneInfo, SimReport};
use std::process::{Command, Output};

fn incise(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_incise"))
        .args(args)
        .output()
        .expect("run incise")
}

fn ok_json<T: serde::de::DeserializeOwned>(args: &[&str]) -> (T, serde_json::Value) {
    let out = incise(args);
    assert!(
        out.status.success(),
        "incise {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    (serde_json::from_str(&text).unwrap(), v)
}

fn fails_with(args: &[&str], expect: &[&str]) {
    let out = incise(args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(
        out.status.code(),
        Some(1),
        "incise {args:?} should fail cleanly: {err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    for x in expect {
        assert!(
            err.contains(x),
            "incise {args:?}: `{err}` should mention `{x}`"
        );
    }
}

#[test]
fn scene_info_reports_the_documented_keys() {
    let (info, v): (SceneInfo, _) = ok_json(&["scene", "info", "liver", "--json"]);
    for k in [
        "fine_voxels",
        "labels",
        "levels",
        "cells",
        "elements",
        "superimposed_cells",
        "nodes",
        "dofs",
        "mass_kg",
        "volume_m3",
        "spacing_m",
    ] {
        assert!(v.get(k).is_some(), "missing key {k}");
    }
    assert_eq!(info.labels.values().sum::<usize>(), info.fine_voxels);
    assert!(info.elements >= info.cells && info.superimposed_cells > 0);
    let vv = info.spacing_m.iter().product::<f64>();
    assert!((info.volume_m3 - info.fine_voxels as f64 * vv).abs() < 1e-15);
    // ρ per label from config/liver.toml: 1060 for both tissues
    assert!((info.mass_kg - 1060.0 * info.volume_m3).abs() < 1e-9);
    assert_eq!(info.dofs, 3 * (info.nodes - info.fixed_nodes));
}

#[test]
fn scene_info_on_a_nifti_volume_with_levels() {
    let dir = tempfile::tempdir().unwrap();
    // two separate blocks of different labels, anisotropic voxels
    let mut v = LabelVolume::new([8, 6, 4], [0.001, 0.002, 0.003], Frame::identity()).unwrap();
    let mut count = [0usize; 3];
    for k in 0..4 {
        for j in 0..6 {
            for i in 0..8 {
                let l = if i < 3 {
                    1
                } else if i > 4 {
                    2
                } else {
                    0
                };
                let idx = v.index(i, j, k);
                v.labels[idx] = l;
                count[l as usize] += 1;
            }
        }
    }
    let p = dir.path().join("two.nii.gz");
    nifti::write(&p, &v, LabelType::I16).unwrap();
    let (info, _): (SceneInfo, _) = ok_json(&[
        "scene",
        "info",
        p.to_str().unwrap(),
        "--levels",
        "2",
        "--json",
    ]);
    assert_eq!(info.fine_voxels, count[1] + count[2]);
    assert_eq!(info.labels.get(&1), Some(&count[1]));
    assert_eq!(info.labels.get(&2), Some(&count[2]));
    assert_eq!(info.levels, 2);
    assert_eq!(info.components, 2);
    assert_eq!(info.spacing_m, [0.001, 0.002, 0.003]);
    assert_eq!(info.element_size_m, [0.004, 0.008, 0.012]);
    // cells of 4×4×4: x blocks [0,4) and [4,8) — the gap at x = 3,4 splits cell column x=1 from x=0
    // only where the labels are: x ∈ {0,1,2} in cell 0 and x ∈ {5,6,7} in cell 1 → 2 × 2 cells
    assert_eq!(info.elements, 4);
}

#[test]
fn sim_static_probe_matches_the_library() {
    let (r, v): (SimReport, _) = ok_json(&[
        "sim",
        "cantilever",
        "--static",
        "--probe",
        "0.0799,0.01,0.01",
        "--json",
    ]);
    assert!(v.get("max_displacement_m").is_some() && v.get("probe_displacement_m").is_some());
    let d = r.probe_displacement_m.unwrap();
    let scene = incise_fem::Scene::load("cantilever").unwrap();
    let mut sim = scene.simulation(&mut |_, _| {}).unwrap();
    sim.solve_static(30).unwrap();
    let e = sim
        .probe(nalgebra::Vector3::new(0.0799, 0.01, 0.01))
        .unwrap();
    for c in 0..3 {
        assert!(
            (d[c] - e[c]).abs() <= 1e-12 + 1e-9 * e.norm(),
            "{d:?} vs {e}"
        );
    }
    assert!(d[2] < 0.0, "sags under gravity");
    assert!(r.max_displacement_m >= d[2].abs());
}

#[test]
fn sim_dynamic_reports_per_phase_timings() {
    let (r, _): (SimReport, _) = ok_json(&["sim", "liver", "--steps", "5", "--json"]);
    assert_eq!(r.steps, 5);
    for k in ["build", "fem", "solve", "integrate", "step"] {
        let t = r.timings.get(k).unwrap_or_else(|| panic!("timing {k}"));
        assert!(
            t.median_ms > 0.0 && t.median_ms <= t.p99_ms + 1e-12 && t.p99_ms <= t.max_ms + 1e-12
        );
    }
    assert_eq!(r.timings["step"].samples, 5);
    assert!(r.max_displacement_m > 0.0);
}

#[test]
fn bench_sim_reports_rates_and_condensation() {
    let (r, _): (BenchSimReport, _) = ok_json(&[
        "bench",
        "sim",
        "--scene",
        "u-tube",
        "--steps",
        "30",
        "--condense-repeats",
        "3",
        "--json",
    ]);
    assert_eq!(r.step.samples, 30);
    assert!(r.steps_per_s_median > 0.0);
    assert!((r.steps_per_s_median - 1e3 / r.step.median_ms).abs() < 1e-6 * r.steps_per_s_median);
    for k in ["fem", "solve", "integrate"] {
        assert!(r.phases.contains_key(k));
    }
    assert!(r.condensation.scene_direct_ms > 0.0 && r.condensation.scene_recursive_ms > 0.0);
    assert!(r.condensation.full_l3_speedup > 1.0);
}

/// The multigrid through cuts that change the grid (refined cells, hanging nodes): every
/// step's solve within the tolerance, its hierarchy rebuilt on each new grid.
#[test]
fn bench_sim_cuts_refined_cells_with_the_multigrid() {
    let out = incise(&[
        "bench",
        "sim",
        "--scene",
        "brain",
        "--cut",
        "--steps",
        "300",
        "--method",
        "pcg-multigrid",
        "--refine-to",
        "2",
        "--condense-repeats",
        "3",
        "--json",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let r: BenchSimReport = serde_json::from_slice(&out.stdout).unwrap();
    let changes: u64 = err
        .lines()
        .find_map(|l| l.strip_prefix("separate: topology changes in "))
        .and_then(|l| l.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no topology count: {err}"));
    assert!(changes > 0, "the cut changed the grid: {err}");
    assert!(r.residual_max <= r.tolerance, "{}", r.residual_max);
    assert!(r.cut_modes[0].severed_faces > 0);
    // a hierarchy that shrinks level by level, over the grid the cuts left
    let l = &r.multigrid_levels;
    assert!(l.len() >= 2 && l.windows(2).all(|w| w[1] < w[0]), "{l:?}");
}

/// `--compare-method`: the same pushing and cutting steps with a second method in the same run,
/// the ratio of their medians, and each method's residual within its tolerance.
#[test]
fn bench_sim_compares_a_second_method_in_the_same_run() {
    let (r, v): (BenchSimReport, serde_json::Value) = ok_json(&[
        "bench",
        "sim",
        "--scene",
        "brain",
        "--cut",
        "--steps",
        "20",
        "--method",
        "pcg-multigrid",
        "--compare-method",
        "pcg-factor",
        "--condense-repeats",
        "3",
        "--json",
    ]);
    assert_eq!(r.method, "pcg-multigrid");
    assert!(r.residual_max <= r.tolerance && r.tolerance == 1e-6, "{v}");
    assert_eq!(r.multigrid_levels.first(), Some(&r.dofs), "{v}");
    assert!(r.build_s > 0.0 && r.peak_rss_mib > 1.0, "{v}");
    let c = r.compared.as_ref().expect("the compared run");
    assert_eq!(c.method, "pcg-factor");
    assert_eq!(c.step.samples, 20);
    assert!(c.residual_max <= 1e-6, "{v}");
    assert!(
        (c.speedup - r.steps_per_s_median / c.steps_per_s_median).abs() < 1e-9 * c.speedup,
        "{v}"
    );
    for k in ["fem", "solve", "contact_model"] {
        assert!(c.phases.contains_key(k), "{k}: {v}");
    }
    // a method that does not exist is a usage error naming the flag and the choices
    let out = incise(&[
        "bench",
        "sim",
        "--scene",
        "brain",
        "--compare-method",
        "magic",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    for x in ["--compare-method", "magic", "pcg-multigrid"] {
        assert!(err.contains(x), "{x}: {err}");
    }
    // no steps to measure is refused by name (it panicked on an empty series with --cut)
    for cut in [false, true] {
        let mut args = vec!["bench", "sim", "--scene", "brain", "--steps", "0"];
        if cut {
            args.push("--cut");
        }
        let out = incise(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{err}");
        assert!(
            err.contains("--steps") && !err.contains("panicked"),
            "{err}"
        );
    }
}

/// `bench sim --cut --trace`: one stderr line per measured step of each cutting mode, whose
/// phases add up to its whole step and whose CG iterations the JSON's mean is made of; refused
/// without `--cut`.
#[test]
fn bench_sim_traces_each_measured_step() {
    let args: Vec<&str> =
        "bench sim --scene brain --cut --steps 6 --trace --condense-repeats 1 --json"
            .split(' ')
            .collect();
    let out = incise(&args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let field = |line: &str, key: &str| -> f64 {
        let rest = line
            .split(&format!(" {key} "))
            .nth(1)
            .unwrap_or_else(|| panic!("{key}: {line}"));
        rest.split([' ', ','])
            .next()
            .unwrap()
            .parse()
            .unwrap_or_else(|e| panic!("{key}: {e}: {line}"))
    };
    let main = v["cut_modes"][0]["mode"].as_str().unwrap().to_string();
    let lines: Vec<&str> = err
        .lines()
        .filter(|l| l.starts_with(&format!("{main} step ")))
        .collect();
    assert_eq!(lines.len(), 6, "{err}");
    let mut iterations = 0.0;
    for l in &lines {
        let step = field(l, "total");
        let parts = [
            "fem",
            "contact_model",
            "embed",
            "grid_update",
            "collision",
            "propagation",
            "remesh",
        ]
        .map(|k| field(l, k));
        // every phase of the step, each printed to 1 µs: they add up to the whole
        assert!(
            parts.iter().all(|p| *p >= 0.0) && (parts.iter().sum::<f64>() - step).abs() <= 5e-3,
            "{l}"
        );
        assert!(field(l, "solve") <= parts[0] + 1e-3, "{l}");
        iterations += field(l, "cg_iterations");
    }
    let mean = v["iterations_mean"].as_f64().unwrap();
    assert!(
        (iterations / 6.0 - mean).abs() < 1e-9,
        "{iterations} / 6 against {mean}"
    );
    let out = incise(&["bench", "sim", "--scene", "brain", "--trace"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("--trace") && err.contains("--cut"), "{err}");
}

#[test]
fn bench_soak_reports_its_rate_against_a_reference_measured_beside_it() {
    // deterministic in steps: 600 steps of the brain's plunge cut (the blade is in by step ~300)
    let (_, v): (serde_json::Value, _) = ok_json(&[
        "bench", "soak", "--scene", "brain", "--steps", "600", "--json",
    ]);
    assert_eq!(v["steps"], 600);
    let m = &v["minutes"][0];
    assert_eq!(m["steps"], 600, "{m}");
    let (rate, reference) = (
        m["steps_per_s"].as_f64().unwrap(),
        m["reference_steps_per_s"].as_f64().unwrap(),
    );
    assert!(rate > 0.0 && reference > 0.0, "{m}");
    assert!((m["relative_rate"].as_f64().unwrap() - rate / reference).abs() < 1e-9 * rate);
    assert!(
        m["severed_faces"].as_u64().unwrap() > 0,
        "the plunge cut: {m}"
    );
    assert_eq!(v["non_finite_steps"], 0);
    assert_eq!(v["surface_checks_failed"], 0);
    assert_eq!(v["pass"], true, "{v}");
    fails_with(
        &["bench", "soak", "--duration", "30"],
        &["--duration 30", "at least 60 s"],
    );
    fails_with(
        &["bench", "soak", "--steps", "0"],
        &["--steps 0", "at least one step"],
    );
}

#[test]
fn bad_input_fails_with_a_clear_message() {
    let dir = tempfile::tempdir().unwrap();
    fails_with(&["sim", "nowhere.toml"], &["nowhere.toml", "no such file"]);
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[volume]\nphantom = \"box\"\ncolour = 3\n").unwrap();
    fails_with(
        &["scene", "info", bad.to_str().unwrap()],
        &["bad.toml", "unknown field `colour`"],
    );
    let nii = dir.path().join("broken.nii.gz");
    std::fs::write(&nii, b"\x1f\x8b\x08\x00garbage").unwrap();
    fails_with(
        &["scene", "info", nii.to_str().unwrap()],
        &["broken.nii.gz"],
    );
    fails_with(
        &["sim", "cantilever", "--static", "--probe", "5,5,5"],
        &["probe point", "not inside the material"],
    );
    fails_with(
        &["scene", "info", "liver", "--levels", "11"],
        &["--levels 11"],
    );
    // clap rejects malformed numbers itself (exit 2), without a panic
    let out = incise(&["sim", "cantilever", "--probe", "1,nan"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--probe"));
}

#[test]
fn sim_with_a_tool_path_cuts_and_exports_the_surface() {
    let dir = tempfile::tempdir().unwrap();
    // a bar (8 × 2 × 2 cm of 2.5 mm voxels, clamped at x = 0) sliced at x = 5 cm, top to bottom
    let scene = dir.path().join("bar.toml");
    std::fs::write(
        &scene,
        "[volume]\nphantom = \"box\"\nsize = [32, 8, 8]\nvoxel_size = 0.0025\n[grid]\nlevels = 1\n\
         [[material]]\nlabel = 1\nyoung_modulus = 1e6\npoisson_ratio = 0.3\ndensity = 1000\n\
         [[fixed]]\nbox = { min = [-1, -1, -1], max = [0.0001, 1, 1] }\n[solver]\nrayleigh_mass = 2.0\n\
         [tool]\nshape = \"blade\"\nlength = 0.04\nheight = 0.03\nthickness = 0.006\nedge_radius = 0.002\ncontact_stiffness = 2e7\n",
    )
    .unwrap();
    let path = dir.path().join("slice.csv");
    std::fs::write(
        &path,
        "# t, x, y, z\n0.0, 0.0501, 0.01, 0.0351\n1.2, 0.0501, 0.01, -0.0249\n",
    )
    .unwrap();
    let ply = dir.path().join("cut.ply");
    // the scene's mode (separate): the blade severs, the mass stays
    let (sep, v): (SimReport, serde_json::Value) = ok_json(&[
        "sim",
        scene.to_str().unwrap(),
        "--tool-path",
        path.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(sep.cut_mode.as_deref(), Some("separate"));
    assert!(sep.severed_faces.unwrap() > 0, "the blade cut: {v}");
    assert_eq!(sep.removed_voxels, Some(0), "no tissue lost");
    assert!(
        (sep.mass_after_kg - sep.mass_before_kg).abs() < 1e-15,
        "{v}"
    );
    // the paper's mode
    let (r, v): (SimReport, _) = ok_json(&[
        "sim",
        scene.to_str().unwrap(),
        "--tool-path",
        path.to_str().unwrap(),
        "--export-surface",
        ply.to_str().unwrap(),
        "--cut-mode",
        "remove",
        "--json",
    ]);
    assert_eq!(r.steps, 120, "the path's duration / dt");
    assert_eq!(
        (r.cut_mode.as_deref(), r.severed_faces),
        (Some("remove"), Some(0))
    );
    assert!(r.removed_voxels.unwrap() > 0, "the blade cut");
    // removing voxels removes exactly their share of the mass (one material: ρ h³ each)
    let n = 32.0 * 8.0 * 8.0;
    let share = (n - r.removed_voxels.unwrap() as f64) / n;
    assert!(
        (r.mass_before_kg - 1000.0 * n * 0.0025f64.powi(3)).abs() < 1e-12
            && (r.mass_after_kg - r.mass_before_kg * share).abs() < 1e-12,
        "mass {} → {} kg, {} voxels cut",
        r.mass_before_kg,
        r.mass_after_kg,
        r.removed_voxels.unwrap()
    );
    for k in [
        "removed_voxels",
        "severed_faces",
        "cut_mode",
        "elements",
        "triangles",
    ] {
        assert!(v.get(k).is_some(), "missing {k}");
    }
    for k in [
        "collision",
        "fem",
        "propagation",
        "grid_update",
        "remesh",
        "embed",
        "step",
    ] {
        assert!(r.timings.contains_key(k), "missing timing {k}");
    }
    let text = std::fs::read_to_string(&ply).unwrap();
    assert!(text.starts_with("ply\nformat ascii 1.0"));
    let faces: usize = text
        .lines()
        .find(|l| l.starts_with("element face"))
        .unwrap()
        .split_whitespace()
        .nth(2)
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(faces, r.triangles.unwrap());
}

#[test]
fn export_with_zero_steps_writes_the_rest_surface() {
    let dir = tempfile::tempdir().unwrap();
    let obj = dir.path().join("rest.obj");
    let (r, _): (SimReport, _) = ok_json(&[
        "sim",
        "sphere",
        "--steps",
        "0",
        "--export-surface",
        obj.to_str().unwrap(),
        "--json",
    ]);
    let scene = incise_fem::Scene::load("sphere").unwrap();
    let grid = scene.build_grid(&mut |_, _| {});
    let s = incise_fem::surface::Surface::extract(&grid);
    let text = std::fs::read_to_string(&obj).unwrap();
    let verts: Vec<[f64; 3]> = text
        .lines()
        .filter(|l| l.starts_with("v "))
        .map(|l| {
            let c: Vec<f64> = l[2..]
                .split_whitespace()
                .map(|x| x.parse().unwrap())
                .collect();
            [c[0], c[1], c[2]]
        })
        .collect();
    assert_eq!(verts.len(), s.vertex_count());
    assert_eq!(
        text.lines().filter(|l| l.starts_with("f ")).count(),
        s.triangle_count()
    );
    assert_eq!(r.triangles, Some(s.triangle_count()));
    // rest positions: within half a voxel (smoothing's bound) of the phantom's box (16 × 5 mm)
    assert!(verts
        .iter()
        .all(|p| p.iter().all(|&c| (-0.0025..=0.0825).contains(&c))));
}

#[test]
fn bench_sim_cut_reports_the_paper_split() {
    let (r, v): (BenchSimReport, _) = ok_json(&[
        "bench",
        "sim",
        "--scene",
        "cantilever",
        "--cut",
        "--steps",
        "60",
        "--condense-repeats",
        "3",
        "--split-cuts",
        "3",
        "--json",
    ]);
    assert!(v.get("paper_split").is_some() && r.removed_voxels.is_some());
    // a cut across a cell's whole cross-section splits it: each one a topology change
    assert_eq!(r.split_cost.len(), 2, "{:?}", r.split_cost);
    for c in &r.split_cost {
        assert!(
            c.cuts == 3 && c.topology_changes == c.cuts,
            "{}: every cut splits its cell: {c:?}",
            c.mode
        );
        let ms = [
            c.grid_update_ms,
            c.remesh_ms,
            c.next_step_ms,
            c.next_solve_ms,
        ];
        let [_, _, step, solve] = ms.map(|m| m.unwrap_or_else(|| panic!("{c:?}")));
        assert!(
            ms.iter().flatten().all(|m| m.is_finite() && *m > 0.0),
            "{c:?}"
        );
        assert!(step >= solve, "{c:?}");
    }
    let split = r.paper_split.unwrap();
    let phases: Vec<&str> = split.iter().map(|p| p.phase.as_str()).collect();
    assert!(phases.contains(&"propagation") && phases.contains(&"branched grid update"));
    let total: f64 = split.iter().map(|p| p.ours_percent).sum();
    assert!(
        total > 50.0 && total <= 100.0 + 1e-9,
        "shares of one step ({total})"
    );
    // the cost of one cut against its size: each patch whole in the tissue, cut by itself
    for mode in ["separate", "remove"] {
        let rows: Vec<_> = r.cut_cost.iter().filter(|c| c.mode == mode).collect();
        assert!(
            rows.len() >= 2,
            "{mode}: patches of two sizes at least: {rows:?}"
        );
        for (i, c) in rows.iter().enumerate() {
            assert_eq!(c.side, 1 << i, "{mode}: sides 1, 2, 4, …");
            let (faces, voxels) = if mode == "separate" {
                (c.side * c.side, 0)
            } else {
                (0, c.side * c.side)
            };
            assert_eq!(
                (c.severed_faces, c.removed_voxels),
                (faces, voxels),
                "{mode}: {c:?}"
            );
            for ms in [
                c.grid_update_ms,
                c.remesh_ms,
                c.next_step_ms,
                c.next_solve_ms,
            ] {
                assert!(ms.is_finite() && ms >= 0.0, "{c:?}");
            }
            assert!(c.next_step_ms >= c.next_solve_ms, "{c:?}");
        }
    }
}

#[test]
fn tool_errors_are_clear() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.csv");
    std::fs::write(&bad, "0, 0, 0, 0\n0.5, 1, 2\n").unwrap();
    fails_with(
        &["sim", "cantilever", "--tool-path", bad.to_str().unwrap()],
        &["bad.csv:2", "3 numbers"],
    );
    let p = dir.path().join("ok.csv");
    std::fs::write(&p, "0, 0, 0, 0\n").unwrap();
    fails_with(
        &["sim", "u-tube", "--tool-path", p.to_str().unwrap()],
        &["needs a [tool]"],
    );
    let scene = dir.path().join("t.toml");
    std::fs::write(&scene, "[volume]\nphantom = \"box\"\n[tool]\nshape = \"sphere\"\nradius = 0.01\ncut_radius = 0.02\n").unwrap();
    fails_with(
        &["scene", "info", scene.to_str().unwrap()],
        &["t.toml:6", "tool.cut_radius", "nested"],
    );
    std::fs::write(
        &scene,
        "[volume]\nphantom = \"box\"\n[tool]\nshape = \"blade\"\nlength = 0.01\n",
    )
    .unwrap();
    fails_with(
        &["scene", "info", scene.to_str().unwrap()],
        &["tool.height"],
    );
}

#[test]
fn the_shipped_graph_parses_and_bad_graphs_fail_clearly() {
    // run the shipped graphs for a moment: every node starts and is stopped cleanly, nothing
    // dies (the ROS 2 device graph without a device: the bridge waits), each in a bus and ROS
    // domain of its own
    for (i, file) in ["graph-local.toml", "graph-ros-device.toml"]
        .iter()
        .enumerate()
    {
        let graph = format!("{}/../../config/{file}", env!("CARGO_MANIFEST_DIR"));
        let out = Command::new(env!("CARGO_BIN_EXE_incise"))
            .args(["run", &graph, "--duration", "1.5", "--json"])
            .env(
                incise_msgs::bus::DOMAIN_VAR,
                format!("graph-{i}-{}", std::process::id()),
            )
            .env("ROS_DOMAIN_ID", format!("{}", 230 + std::process::id() % 3))
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{file}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let exits = v["exits"].as_array().unwrap();
        assert_eq!(exits.len(), 3, "{file}");
        // each stopped by SIGTERM and ended cleanly, none killed
        assert!(
            exits
                .iter()
                .all(|e| e["status"] == 0 && e["killed"] == false),
            "{file}: {v}"
        );
        assert!(v["deaths"].as_array().unwrap().is_empty(), "{file}: {v}");
    }
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("g.toml");
    std::fs::write(&bad, "[[node]]\nkind = \"teleporter\"\n").unwrap();
    fails_with(
        &["run", bad.to_str().unwrap(), "--duration", "1"],
        &[
            "g.toml: node 0",
            "teleporter",
            "devsim, haptic, fem, bridge, record",
        ],
    );
    std::fs::write(
        &bad,
        "[[node]]\nkind = \"fem\"\n[[node]]\nkind = \"haptic\"\nrestrat = true\n",
    )
    .unwrap();
    fails_with(
        &["run", bad.to_str().unwrap(), "--duration", "1"],
        &["g.toml: node 1", "restrat"],
    );
    // options by name are checked by the node's own parser before anything starts
    std::fs::write(
        &bad,
        "[[node]]\nkind = \"fem\"\nargs = [\"sphere\"]\n[node.options]\nsurface-hx = 30\n",
    )
    .unwrap();
    fails_with(
        &["run", bad.to_str().unwrap(), "--duration", "1"],
        &["g.toml: node 0", "`fem`", "--surface-hx"],
    );
    std::fs::write(
        &bad,
        "[[node]]\nkind = \"fem\"\nargs = [\"sphere\"]\n[node.options]\ncollision = \"gpus\"\n",
    )
    .unwrap();
    fails_with(
        &["run", bad.to_str().unwrap(), "--duration", "1"],
        &["g.toml: node 0", "gpus"],
    );
}

/// `incise bench loop` end to end (short): the documented JSON keys with sane values. The targets
/// themselves are a benchmark's business (run on a quiet machine), not a test's.
#[test]
fn bench_bridge_reports_both_round_trips_and_the_difference() {
    let out = Command::new(env!("CARGO_BIN_EXE_incise"))
        .args(["bench", "bridge", "--duration", "3", "--json"])
        .env(
            "ROS_DOMAIN_ID",
            format!("{}", 150 + std::process::id() % 50),
        )
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "bench bridge failed: {stderr}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let (b, r) = (&v["bridge_round_trip_us"], &v["raw_rustdds_round_trip_us"]);
    for h in [b, r] {
        let q = |k: &str| h[k].as_f64().unwrap();
        assert!(
            0.0 < q("p50")
                && q("p50") <= q("p99")
                && q("p99") <= q("p999")
                && q("p999") <= q("max"),
            "percentiles ordered: {v}"
        );
    }
    // ~3000 poses and pings sent in 3 s. How many are answered depends on the load (this test
    // may share 2 cores with the bench loop's hogs): assert the counts' invariants, and that
    // both paths answered at all
    let (sent, answered) = (
        v["poses_sent"].as_u64().unwrap(),
        b["samples"].as_u64().unwrap(),
    );
    let (pings, echoed) = (
        v["pings_sent"].as_u64().unwrap(),
        v["pings_echoed"].as_u64().unwrap(),
    );
    assert!(sent > 2000 && answered > 100 && answered <= sent, "{v}");
    let pongs = r["samples"].as_u64().unwrap();
    assert!(pongs > 100 && pongs <= echoed && echoed <= pings, "{v}");
    let added = v["added_us"]["p99"].as_f64().unwrap();
    assert!(
        (added - (b["p99"].as_f64().unwrap() - r["p99"].as_f64().unwrap())).abs() < 1e-6,
        "added = bridge − raw: {v}"
    );
    // the bridge saw the poses and answered them
    assert!(v["bridge"]["poses_in"].as_u64().unwrap() >= answered);
}

#[test]
fn bench_loop_reports_the_documented_keys() {
    let out = Command::new(env!("CARGO_BIN_EXE_incise"))
        .args([
            "bench",
            "loop",
            "--duration",
            "3",
            "--rounds",
            "2",
            "--record",
            "--json",
        ])
        .env(
            incise_msgs::bus::DOMAIN_VAR,
            format!("bench-loop-{}", std::process::id()),
        )
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "bench loop failed: {stderr}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for key in ["p50", "p99", "p999", "max"] {
        for (section, name) in [("loop", "wakeup_us"), ("shm", "pose_to_force_us")] {
            let x = v[section][name][key].as_f64();
            assert!(
                x.is_some_and(|x| x.is_finite() && x >= 0.0),
                "{section}.{name}.{key}: {x:?} in {v}"
            );
        }
    }
    assert!(v["loop"]["ticks"].as_u64().unwrap() > 1500, "{v}");
    // --record: the same turns again with the recorder writing every service
    let rec = &v["recording"];
    // (half the 3 s records; a recorder started under CI load misses its first few hundred ms)
    assert!(rec["messages_recorded"].as_u64().unwrap() > 1000, "{rec}");
    assert!(
        rec["wakeup_us"]["samples"].as_u64().unwrap() > 1000,
        "{rec}"
    );
    assert!(rec["ratio_to_without"]["p99"]
        .as_f64()
        .is_some_and(|r| r.is_finite() && r > 0.0));
    assert!(v["shm"]["pose_to_force_us"]["samples"].as_u64().unwrap() > 1000);
    // p50 of pose → force through shared memory is microseconds even on a busy 2-core CI box
    assert!(v["shm"]["pose_to_force_us"]["p50"].as_f64().unwrap() < 500.0);
    if v["cyclictest"]["wakeup_us"].is_null() {
        common::skip(
            "bench_loop (its cyclictest half)",
            &format!("cyclictest missing or refused (needs rt-tests and root): {stderr}"),
        );
    } else {
        assert!(v["cyclictest"]["wakeup_us"]["samples"].as_u64().unwrap() > 500);
        assert!(v["ratio_to_cyclictest"]["p99"].as_f64().is_some());
    }
}

/// `incise bench latency` end to end (short, both transports, no load): the report's counts add
/// up, its percentiles are ordered, shared memory lost nothing, every baseline is there, and the
/// files of `--report` exist (JSON, Markdown, PNG, the run's MCAP).
#[test]
fn bench_latency_report_adds_up() {
    let dir = tempfile::tempdir().unwrap();
    let v = short_latency_run(
        "both",
        &["--report", dir.path().to_str().unwrap()],
        &[(
            "ROS_DOMAIN_ID",
            format!("{}", 100 + std::process::id() % 50),
        )],
    );
    let on_disk: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("report.json")).unwrap())
            .unwrap();
    assert_eq!(
        on_disk["scenarios"], v["scenarios"],
        "report.json = what was printed"
    );
    let scenarios = v["scenarios"].as_array().unwrap();
    assert_eq!(scenarios.len(), 2, "shm and ros2 under no load: {v}");
    // the bridge and the raw echo at the same raised weight, and the report says so
    assert_eq!(v["bridge_nice"], -10, "{v}");
    let md = std::fs::read_to_string(dir.path().join("report.md")).unwrap();
    assert!(
        md.contains("the bridge and the raw RustDDS echo at nice -10"),
        "{md}"
    );
    let ordered = |h: &serde_json::Value, what: &str| {
        let q = |k: &str| h[k].as_f64().unwrap_or_else(|| panic!("{what}.{k} in {h}"));
        assert!(
            0.0 < q("p50")
                && q("p50") <= q("p90")
                && q("p90") <= q("p99")
                && q("p99") <= q("p999")
                && q("p999") <= q("max"),
            "{what}: percentiles ordered: {h}"
        );
    };
    let cyclictest = std::process::Command::new("cyclictest")
        .arg("--help")
        .output()
        .is_ok();
    for s in scenarios {
        let t = s["transport"].as_str().unwrap();
        ordered(&s["pose_to_force_us"], &format!("{t} pose_to_force_us"));
        ordered(&s["baseline_us"], &format!("{t} baseline_us"));
        ordered(&s["loop"]["wakeup_us"], &format!("{t} loop.wakeup_us"));
        let m = &s["messages"];
        let n = |k: &str| m[k].as_u64().unwrap_or_else(|| panic!("messages.{k}: {m}"));
        // every pose counted is answered or not; each answer is one latency sample
        assert_eq!(n("answered") + n("unanswered"), n("poses"), "{t}: {m}");
        assert_eq!(
            s["pose_to_force_us"]["samples"].as_u64().unwrap(),
            n("answered"),
            "{t}: a sample per answered pose"
        );
        // a device at 1 kHz for ~2 s: well over half a second's worth even when the rest of the
        // test suite starves this 2-core machine (969 poses over ROS 2 once, with every other
        // test binary running beside it; the counts adding up is what this test is for)
        assert!(n("poses") > 600 && n("answered") > 300, "{t}: {m}");
        // the ratio is of the same run's numbers
        let ratio = s["ratio_to_baseline"]["p99"].as_f64().unwrap();
        let expect = s["pose_to_force_us"]["p99"].as_f64().unwrap()
            / s["baseline_us"]["p99"].as_f64().unwrap();
        assert!((ratio - expect).abs() < 1e-9 * expect, "{t}: {s}");
        assert!(
            s["baseline_us"]["samples"].as_u64().unwrap() > 500,
            "{t}: baseline present"
        );
        if cyclictest && !s["cyclictest_us"].is_null() {
            assert!(s["cyclictest_us"]["samples"].as_u64().unwrap() > 500, "{t}");
        } else {
            common::skip(
                "bench_latency_report_adds_up (its cyclictest baseline)",
                &format!(
                    "cyclictest missing or refused (needs Debian rt-tests and root): {}",
                    s["cyclictest_missing"]
                ),
            );
        }
        for node in ["fem", "haptic"] {
            let cpu = s["nodes"][node]["cpu_percent"].as_f64();
            assert!(
                cpu.is_some_and(|c| c > 0.0 && c < 210.0),
                "{t}: {node} CPU measured: {}",
                s["nodes"]
            );
            assert!(s["nodes"][node]["peak_rss_mib"].as_f64().unwrap() > 1.0);
        }
        match t {
            "shm" => {
                // no message lost on shared memory without load
                assert_eq!(n("lost"), 0, "shm lost messages: {m}");
                assert!(s["baseline"].as_str().unwrap().contains("iceoryx2"));
                assert!(n("wrenches") >= n("answered"));
            }
            "ros2" => {
                assert!(s["baseline"].as_str().unwrap().contains("RustDDS"));
                assert!(s["bridge"]["poses_in"].as_u64().unwrap() > 0);
            }
            other => panic!("transport {other}"),
        }
    }
    let md = std::fs::read_to_string(dir.path().join("report.md")).unwrap();
    assert!(
        md.contains("| shm | none |") && md.contains("| ros2 | none |"),
        "{md}"
    );
    for png in [
        "latency-shm.png",
        "latency-ros2.png",
        "wakeup.png",
        "jitter.png",
    ] {
        let bytes = std::fs::read(dir.path().join(png)).unwrap();
        assert!(bytes.starts_with(b"\x89PNG\r\n\x1a\n"), "{png} is a PNG");
        assert!(md.contains(png), "report.md shows {png}");
    }
    // the run itself was recorded, and the bag reads back
    let bag = dir.path().join("run.mcap");
    let info = incise(&["bag", "info", "--json", bag.to_str().unwrap()]);
    assert!(
        info.status.success(),
        "{}",
        String::from_utf8_lossy(&info.stderr)
    );
    let info: serde_json::Value = serde_json::from_slice(&info.stdout).unwrap();
    assert_eq!(
        info["messages"].as_u64(),
        v["recording"]["messages"].as_u64(),
        "{info}"
    );
    assert!(v["recording"]["messages"].as_u64().unwrap() > 2000);
}

/// Issue 12, item 2: `--rate 0` spun the haptic loop at 100 % CPU past `--duration` and SIGTERM,
/// `--rate nan|inf|-5` panicked (a division by zero in the ticker). Every such value is refused
/// when the command line is read, naming the flag and the range, and nothing starts.
#[test]
fn no_rate_or_duration_can_hang_or_panic_a_node() {
    for (node, flag, value, range) in [
        ("haptic", "--rate", "0", "1 to 10000 Hz"),
        ("haptic", "--rate", "nan", "1 to 10000 Hz"),
        ("haptic", "--rate", "inf", "1 to 10000 Hz"),
        ("haptic", "--rate", "-5", "1 to 10000 Hz"),
        ("devsim", "--rate", "0", "1 to 10000 Hz"),
        ("haptic", "--duration", "nan", "0 to"),
        ("fem", "--duration", "-1", "0 to"),
        ("replay", "--rate", "0", "0.01 to 100"),
        // every other numeric flag of the nodes (issue 20: "other numeric flags")
        ("fem", "--dt", "0", "more than 0 and at most 1 s"),
        ("fem", "--dt", "nan", "more than 0 and at most 1 s"),
        ("fem", "--surface-hz", "-1", "0 to 1000 Hz"),
        ("devsim", "--speed", "0", "more than 0 and at most 10 m/s"),
        ("devsim", "--depth", "inf", "0 to 1 m"),
        ("bridge", "--surface-hz", "nan", "0 to 1000 Hz"),
        ("bridge", "--pose-timeout-ms", "0", "1..=60000"),
        (
            "haptic",
            "--max-force",
            "-3",
            "more than 0 and at most 1000 N",
        ),
        ("haptic", "--stale-ms", "0", "more than 0"),
        ("haptic", "--fade-ms", "nan", "0 to 10000 ms"),
        ("haptic", "--pose-stale-ms", "inf", "more than 0"),
        ("haptic", "--spin-us", "18446744073709551615", "0..=1000000"),
        ("haptic", "--pose-window-us", "99999999999", "0..=1000000"),
        ("replay", "--start", "-1", "0 to"),
        ("render", "--width", "0", "1..=16384"),
    ] {
        let mut args = vec![node, flag, value];
        if node == "replay" || node == "render" {
            args.insert(1, "bags/press.mcap");
        }
        if node == "render" {
            args.extend(["-o", "/dev/null"]);
        }
        let mut child = Command::new(env!("CARGO_BIN_EXE_incise"))
            .args(&args)
            .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
            .env(
                incise_msgs::bus::DOMAIN_VAR,
                format!("flags-{}", std::process::id()),
            )
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let t = std::time::Instant::now();
        let status = loop {
            if let Some(s) = child.try_wait().unwrap() {
                break s;
            }
            if t.elapsed() > std::time::Duration::from_secs(20) {
                let _ = child.kill();
                panic!("incise {args:?} still runs after 20 s");
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        };
        let mut err = String::new();
        std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
        assert!(!status.success(), "incise {args:?} should refuse: {err}");
        assert!(!err.contains("panicked"), "{err}");
        assert!(
            err.contains(flag) && err.contains(value) && err.contains(range),
            "incise {args:?}: `{err}` should name {flag} {value} and {range}"
        );
    }
}

/// Issue 12, item 9: `incise bag info … | head -1` panicked on the broken pipe (exit 101), and
/// an unknown scene's error said its reason twice. Now a reporting command whose reader has gone
/// ends quietly (SIGPIPE, as Unix tools do), and the reason is said once.
#[test]
fn a_closed_pipe_ends_a_report_quietly_and_errors_say_it_once() {
    use std::os::unix::process::ExitStatusExt;
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");
    for args in [
        &["bag", "info", "bags/bimanual.mcap"][..],
        &["scene", "info", "liver"][..],
    ] {
        let mut child = Command::new(env!("CARGO_BIN_EXE_incise"))
            .args(args)
            .current_dir(root)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        // the reader goes before anything is written
        drop(child.stdout.take());
        let out = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!err.contains("panicked"), "incise {args:?}: {err}");
        assert!(
            out.status.success() || out.status.signal() == Some(libc::SIGPIPE),
            "incise {args:?} ended with {}: {err}",
            out.status
        );
    }
    let out = incise(&["scene", "info", "no-such-scene"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(
        err.matches("not a built-in scene").count(),
        1,
        "said once: {err}"
    );
}

/// Issue 12, item 3: `kill -9` of `incise run` orphaned the graph (the haptic loop went on
/// commanding the device, the recorder on writing). Each node now dies with its supervisor.
#[test]
fn killing_the_supervisor_ends_every_node() {
    let dir = tempfile::tempdir().unwrap();
    let bag = dir.path().join("s.mcap");
    let mut run = Command::new(env!("CARGO_BIN_EXE_incise"))
        .args(["run", "--record", bag.to_str().unwrap()])
        .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
        .env(
            incise_msgs::bus::DOMAIN_VAR,
            format!("kill9-{}", std::process::id()),
        )
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // the graph is up once the recorder has its bag
    let t = std::time::Instant::now();
    while !bag.exists() && t.elapsed() < std::time::Duration::from_secs(30) {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    std::thread::sleep(std::time::Duration::from_millis(500));
    // the supervisor's children, from /proc
    let children = |pid: u32| -> Vec<u32> {
        std::fs::read_dir("/proc")
            .unwrap()
            .filter_map(|e| e.ok()?.file_name().to_str()?.parse::<u32>().ok())
            .filter(|p| {
                std::fs::read_to_string(format!("/proc/{p}/stat"))
                    .ok()
                    .and_then(|s| {
                        let rest = &s[s.rfind(')')? + 2..];
                        rest.split_whitespace().nth(1)?.parse::<u32>().ok()
                    })
                    == Some(pid)
            })
            .collect()
    };
    let nodes = children(run.id());
    assert!(nodes.len() >= 4, "record, fem, haptic, devsim: {nodes:?}");
    run.kill().unwrap();
    run.wait().unwrap();
    let gone = |p: &u32| {
        std::fs::read_to_string(format!("/proc/{p}/stat"))
            .map_or(true, |s| s[s.rfind(')').unwrap() + 2..].starts_with('Z'))
    };
    let t = std::time::Instant::now();
    while !nodes.iter().all(gone) && t.elapsed() < std::time::Duration::from_secs(20) {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let left: Vec<&u32> = nodes.iter().filter(|p| !gone(p)).collect();
    assert!(left.is_empty(), "nodes outlived their supervisor: {left:?}");
}

/// Issue 12, item 6: a node that fails at once was restarted 185 times in 4 s, `incise run`
/// exited 0, and a dead node was reported on every poll. Now restarts back off (0.1 s, doubling),
/// the supervisor gives up after 5 within a minute, stops the graph and exits non-zero; each
/// death is reported once.
#[test]
fn a_node_that_keeps_dying_is_given_up_and_the_run_fails() {
    let dir = tempfile::tempdir().unwrap();
    let g = dir.path().join("g.toml");
    std::fs::write(
        &g,
        "[[node]]\nkind = \"fem\"\nargs = [\"no-such-scene\"]\nrestart = true\n\n[[node]]\nkind = \"haptic\"\n",
    )
    .unwrap();
    let t = std::time::Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_incise"))
        .args(["run", g.to_str().unwrap(), "--duration", "60", "--json"])
        .env(
            incise_msgs::bus::DOMAIN_VAR,
            format!("giveup-{}", std::process::id()),
        )
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        t.elapsed() < std::time::Duration::from_secs(30),
        "gave up long before --duration: {:?}",
        t.elapsed()
    );
    assert!(err.contains("fem") && err.contains("gave up"), "{err}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["given_up"], serde_json::json!(["fem"]), "{v}");
    let deaths = v["deaths"].as_array().unwrap();
    // five restarts and the last death, each once
    assert_eq!(deaths.len(), 6, "{v}");
    assert_eq!(deaths.iter().filter(|d| d["restarted"] == true).count(), 5);
    assert_eq!(deaths.last().unwrap()["gave_up"], true);
    // the haptic loop was stopped cleanly with the graph
    assert!(v["exits"]
        .as_array()
        .unwrap()
        .iter()
        .any(|e| e["node"] == "haptic" && e["status"] == 0));
}

/// Called by `a_skip_is_listed_and_fails_under_require_all` in a child test process (it does
/// nothing in a normal run).
#[test]
fn skip_probe() {
    if std::env::var_os("INCISE_SKIP_PROBE").is_some() {
        common::skip("skip_probe", "a probe of the skip mechanism");
    }
}

/// Issue 12, item 10: a test whose requirement was missing printed its skip on stderr, which
/// `cargo test` hides for passing tests. A skip is now logged for the test command to list at the
/// end (tests/run.sh), and fails the test under INCISE_REQUIRE_ALL (CI).
#[test]
fn a_skip_is_listed_and_fails_under_require_all() {
    // the probe's own log: the real one is what tests/run.sh lists
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("skipped.txt");
    let me = std::env::current_exe().unwrap();
    let probe = |require: bool| {
        let mut c = Command::new(&me);
        c.args(["skip_probe", "--exact", "--test-threads", "1"])
            .env("INCISE_SKIP_PROBE", "1")
            .env("INCISE_SKIP_LOG", &log)
            .env_remove("INCISE_REQUIRE_ALL");
        if require {
            c.env("INCISE_REQUIRE_ALL", "1");
        }
        c.output().unwrap()
    };
    let free = probe(false);
    assert!(
        free.status.success(),
        "{}",
        String::from_utf8_lossy(&free.stdout)
    );
    let listed = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(
        listed.contains("skip_probe: a probe of the skip mechanism"),
        "the skip is logged for the test command to list: {listed:?}"
    );
    let strict = probe(true);
    let out = String::from_utf8_lossy(&strict.stdout);
    assert!(
        !strict.status.success() && out.contains("INCISE_REQUIRE_ALL is set but it cannot run"),
        "{out}"
    );
}

/// Inputs are bounded by bytes and steps as well as voxels, each error naming the bound and the
/// variable that raises it: a small .nii.gz whose header claims 640³ f64 voxels (2.1 GB, under
/// the voxel guard) allocates nothing; `/dev/zero` as a tool path or scene stops at the text
/// bound; a tool path ending at t = 1e12 s, or `--steps` past the bound, is refused up front.
#[test]
fn inputs_are_bounded_by_bytes_and_steps() {
    use std::io::Write;
    let dir = tempfile::tempdir().unwrap();
    let mut small = LabelVolume::new([2, 2, 2], [1e-3; 3], Frame::identity()).unwrap();
    small.labels.fill(1);
    let mut b = nifti::to_bytes(&small, LabelType::F64);
    for at in [42usize, 44, 46] {
        b[at..at + 2].copy_from_slice(&640i16.to_le_bytes());
    }
    // and 9 MB of (compressible) voxel data after the header
    b.resize(b.len() + (9 << 20), 0);
    let nii = dir.path().join("bomb.nii.gz");
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    gz.write_all(&b).unwrap();
    std::fs::write(&nii, gz.finish().unwrap()).unwrap();
    let t = std::time::Instant::now();
    fails_with(
        &["scene", "info", nii.to_str().unwrap()],
        &[
            "bomb.nii.gz",
            "640×640×640",
            "2097152352 bytes is more than 1073741824 bytes",
            "INCISE_MAX_VOLUME_BYTES",
        ],
    );
    assert!(
        t.elapsed().as_secs() < 10,
        "refused before reading the data"
    );
    // endless text inputs
    fails_with(
        &["sim", "sphere", "--tool-path", "/dev/zero"],
        &[
            "/dev/zero",
            "67108865 bytes is more than",
            "INCISE_MAX_TEXT_BYTES",
        ],
    );
    fails_with(
        &["scene", "info", "/dev/zero"],
        &["/dev/zero", "INCISE_MAX_TEXT_BYTES"],
    );
    // a path that ends in 30,000 years
    let path = dir.path().join("long.csv");
    std::fs::write(&path, "0, 0.05, 0.05, 0.2\n1e12, 0.05, 0.05, 0.2\n").unwrap();
    fails_with(
        &["sim", "sphere", "--tool-path", path.to_str().unwrap()],
        &[
            "long.csv: the path ends at 1000000000000 s",
            "more than 10000000 steps",
            "INCISE_MAX_STEPS",
        ],
    );
    fails_with(
        &["sim", "sphere", "--steps", "100000000000"],
        &[
            "--steps: 100000000000 steps is more than",
            "INCISE_MAX_STEPS",
        ],
    );
    // the bound is the variable's
    let with_bound = |steps: &str| {
        Command::new(env!("CARGO_BIN_EXE_incise"))
            .args(["sim", "sphere", "--steps", steps])
            .env("INCISE_MAX_STEPS", "3")
            .output()
            .unwrap()
    };
    let out = with_bound("3");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = with_bound("4");
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && e.contains("4 steps is more than 3 steps"),
        "{e}"
    );
}

/// `[[cut]]` is part of the scene whatever the command: `scene info` counts the body after it
/// (and says how many voxels it removed), `sim` (dynamic or `--static`) simulates the cut body,
/// as `sim --tool-path` does — they used to report the uncut body (issue 20, item 9).
#[test]
fn every_command_simulates_the_scene_after_its_cuts() {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../config/flaps.toml"
    ))
    .unwrap();
    let cut = dir.path().join("flaps.toml");
    std::fs::write(&cut, &text).unwrap();
    let whole = dir.path().join("whole.toml");
    let slot = "[[cut]]\nbox = { min = [0.021, -0.001, -0.001], max = [0.024, 0.031, 0.081] }\n";
    assert!(text.contains(slot));
    std::fs::write(&whole, text.replace(slot, "")).unwrap();
    let (cut, whole) = (cut.to_str().unwrap(), whole.to_str().unwrap());
    let (a, _): (SceneInfo, _) = ok_json(&["scene", "info", whole, "--json"]);
    let (b, _): (SceneInfo, _) = ok_json(&["scene", "info", cut, "--json"]);
    // the slot is one voxel column, 6 × 16 voxels, through the whole block
    assert_eq!((a.cut_voxels, b.cut_voxels), (0, 96));
    assert_eq!(b.fine_voxels, a.fine_voxels - 96);
    assert_eq!(b.labels[&1], a.labels[&1] - 96);
    assert!(
        (b.mass_kg - a.mass_kg * (a.fine_voxels - 96) as f64 / a.fine_voxels as f64).abs() < 1e-9
    );
    assert!(b.components == 2 && a.components == 1, "two flaps: {b:?}");
    let text = String::from_utf8(incise(&["scene", "info", cut]).stdout).unwrap();
    assert!(text.contains("after [[cut]], which removed 96"), "{text}");
    // sim: dynamic, static and the tissue path (a surface export) agree on the body
    let ply = dir.path().join("flaps.ply");
    let runs: Vec<SimReport> = [
        vec!["sim", cut, "--steps", "5", "--json"],
        vec!["sim", cut, "--static", "--json"],
        vec![
            "sim",
            cut,
            "--steps",
            "5",
            "--export-surface",
            ply.to_str().unwrap(),
            "--json",
        ],
    ]
    .iter()
    .map(|args| ok_json::<SimReport>(args).0)
    .collect();
    for r in &runs {
        assert_eq!(r.elements, b.elements, "{r:?}");
        assert_eq!(r.dofs, b.dofs, "{r:?}");
    }
    assert_eq!(runs[0].removed_voxels, Some(96));
    assert_eq!(runs[1].removed_voxels, Some(96));
    let (w, _): (SimReport, _) = ok_json(&["sim", whole, "--steps", "5", "--json"]);
    // (the slot runs along cell faces: as many elements, but the faces' nodes are split)
    assert!(w.dofs < runs[0].dofs, "the uncut block is one part: {w:?}");
    assert_ne!(w.max_displacement_m, runs[0].max_displacement_m);
}

/// Every output is written whole beside its target and renamed over it, and an output that is an
/// input is refused — `volume import X -o X` (or through a link) used to be the repair bug's
/// twin. No temporary file is left either way.
#[test]
fn an_output_that_is_an_input_is_refused_and_outputs_are_whole() {
    let dir = tempfile::tempdir().unwrap();
    let mut v = LabelVolume::new([8, 6, 4], [0.001; 3], Frame::identity()).unwrap();
    v.labels.fill(1);
    let input = dir.path().join("in.nii.gz");
    nifti::write(&input, &v, LabelType::U8).unwrap();
    let before = std::fs::read(&input).unwrap();
    let link = dir.path().join("link.nii.gz");
    std::os::unix::fs::symlink(&input, &link).unwrap();
    for out in [&input, &link] {
        fails_with(
            &[
                "volume",
                "import",
                input.to_str().unwrap(),
                "-o",
                out.to_str().unwrap(),
            ],
            &["is the input", "in.nii.gz", "itself"],
        );
        assert_eq!(
            std::fs::read(&input).unwrap(),
            before,
            "the input is untouched"
        );
    }
    // to another file: written, and only it
    let out = dir.path().join("out.nii.gz");
    let o = incise(&[
        "volume",
        "import",
        input.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ply = dir.path().join("s.ply");
    let o = incise(&[
        "sim",
        "sphere",
        "--steps",
        "0",
        "--export-surface",
        ply.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(std::fs::read_to_string(&ply).unwrap().starts_with("ply\n"));
    let mut names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        ["in.nii.gz", "link.nii.gz", "out.nii.gz", "s.ply"],
        "no temporaries"
    );
}

/// The main command shows the method: `incise run` on the default graph presses the scalpel into
/// the brain and then cuts — faces are severed within seconds (the default `separate` mode: no
/// voxel lost), and the force is felt.
#[test]
fn the_default_run_presses_and_cuts() {
    let out = Command::new(env!("CARGO_BIN_EXE_incise"))
        .args(["run", "--duration", "6", "--json"])
        .env(
            incise_msgs::bus::DOMAIN_VAR,
            format!("default-run-{}", std::process::id()),
        )
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    eprintln!(
        "default run: {} faces severed, {} voxels removed, force up to {} N in {} fem steps",
        v["severed_faces"], v["removed_voxels"], v["max_force_n"], v["fem_steps"]
    );
    assert!(v["severed_faces"].as_u64().unwrap() > 0, "it cuts: {v}");
    assert_eq!(v["removed_voxels"], 0, "it loses no tissue: {v}");
    assert!(v["max_force_n"].as_f64().unwrap() > 0.1, "it presses: {v}");
}

/// A short `incise bench latency` (2 s, one round, no load) over `transport` with these extra
/// flags and environment: its JSON report.
fn short_latency_run(transport: &str, extra: &[&str], env: &[(&str, String)]) -> serde_json::Value {
    let mut args = vec![
        "bench",
        "latency",
        "--duration",
        "2",
        "--rounds",
        "1",
        "--load",
        "none",
        "--transport",
        transport,
        "--json",
    ];
    args.extend_from_slice(extra);
    let out = Command::new(env!("CARGO_BIN_EXE_incise"))
        .args(&args)
        .envs(env.iter().map(|(k, v)| (*k, v.as_str())))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "incise {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// `incise bench latency --sweep`: the loop under each setting side by side in one run, each
/// cell with its own cyclictest and baseline, and the summary's worst values and Pareto front
/// recomputed here from the cells.
#[test]
fn bench_latency_sweeps_the_loop_settings_side_by_side() {
    let dir = tempfile::tempdir().unwrap();
    let v = short_latency_run(
        "shm",
        &[
            "--sweep",
            "400:900,100:150:2,50:50:2:event",
            "--report",
            dir.path().to_str().unwrap(),
        ],
        &[],
    );
    // the trade as a plot beside the table, in the report
    let png = std::fs::read(dir.path().join("sweep-shm.png")).unwrap();
    assert!(
        png.starts_with(b"\x89PNG") && png.len() > 10_000,
        "{} bytes",
        png.len()
    );
    let md = std::fs::read_to_string(dir.path().join("report.md")).unwrap();
    assert!(
        md.contains("](sweep-shm.png)") && md.contains("| Pareto |"),
        "{md}"
    );
    let cells = v["scenarios"].as_array().unwrap();
    if cells.iter().any(|c| c["cyclictest_missed"].is_null()) {
        // the deadlines are judged against cyclictest's in the same cell
        return common::skip(
            "bench_latency_sweeps_the_loop_settings_side_by_side",
            &format!(
                "cyclictest missing or refused (needs Debian rt-tests and root): {}",
                cells[0]["cyclictest_missing"]
            ),
        );
    }
    let settings: Vec<(u64, u64, u64, &str)> = cells
        .iter()
        .map(|c| {
            let l = &c["loop_setting"];
            (
                l["spin_us"].as_u64().unwrap(),
                l["pose_window_us"].as_u64().unwrap(),
                l["pose_prediction_ms"].as_u64().unwrap(),
                l["pose_wake"].as_str().unwrap(),
            )
        })
        .collect();
    // a setting without its third field holds the late pose (prediction 0), without its
    // fourth it spins
    assert_eq!(
        settings,
        [
            (400, 900, 0, "spin"),
            (100, 150, 2, "spin"),
            (50, 50, 2, "event")
        ]
    );
    // the loop that waited on the poses' event ran for less of its core than the spinning one
    let cpu = |i: usize| cells[i]["nodes"]["haptic"]["cpu_percent"].as_f64().unwrap();
    assert!(
        cpu(2) < cpu(0),
        "haptic CPU {} % on events, {} % spinning",
        cpu(2),
        cpu(0)
    );
    let sweep = v["sweep"].as_array().unwrap();
    assert_eq!(sweep.len(), 3, "{v}");
    let per_mille = |n: &serde_json::Value, of: &serde_json::Value| {
        1e3 * n.as_f64().unwrap() / of.as_f64().unwrap()
    };
    let mut key = Vec::new();
    for row in sweep {
        let cell = cells
            .iter()
            .find(|c| {
                let l = &c["loop_setting"];
                let wake = if l["pose_wake"] == "event" {
                    ":event"
                } else {
                    ""
                };
                format!(
                    "{}:{}:{}{wake}",
                    l["spin_us"], l["pose_window_us"], l["pose_prediction_ms"]
                ) == row["setting"].as_str().unwrap()
            })
            .unwrap();
        let excess = per_mille(&cell["loop"]["missed_deadlines"], &cell["loop"]["ticks"])
            - per_mille(
                &cell["cyclictest_missed"],
                &cell["cyclictest_us"]["samples"],
            );
        let ratio = cell["ratio_to_baseline"]["p99"].as_f64().unwrap();
        let (e, r) = (
            row["worst_missed_excess_per_mille"].as_f64().unwrap(),
            row["worst_p99_ratio"].as_f64().unwrap(),
        );
        assert!(
            (e - excess).abs() < 1e-9 && (r - ratio).abs() < 1e-9,
            "{row} vs {cell}"
        );
        key.push((e, r, row["pareto"].as_bool().unwrap()));
    }
    // a setting is off the front exactly when another is no worse on both and better on one
    for (i, m) in key.iter().enumerate() {
        let dominated = key
            .iter()
            .enumerate()
            .any(|(j, o)| j != i && o.0 <= m.0 && o.1 <= m.1 && (o.0 < m.0 || o.1 < m.1));
        assert_eq!(m.2, !dominated, "{sweep:?}");
    }
    // a malformed setting is refused, naming the flag or the value and what it wants
    let refused = |setting: &str| {
        let bad = Command::new(env!("CARGO_BIN_EXE_incise"))
            .args(["bench", "latency", "--sweep", setting])
            .output()
            .unwrap();
        assert!(!bad.status.success());
        String::from_utf8_lossy(&bad.stderr).into_owned()
    };
    let err = refused("400");
    assert!(
        err.contains("--sweep") && err.contains("SPIN_US:POSE_WINDOW_US"),
        "{err}"
    );
    let err = refused("400:150:soon");
    assert!(
        err.contains("400:150:soon") && err.contains("pose prediction"),
        "{err}"
    );
    let err = refused("50:50:2:sleep");
    assert!(
        err.contains("50:50:2:sleep") && err.contains("neither `spin` nor `event`"),
        "{err}"
    );
    // more than `incise haptic --pose-prediction-ms` takes: refused before any cell runs
    let err = refused("400:150:20");
    assert!(
        err.contains("400:150:20") && err.contains("up to 10"),
        "{err}"
    );
}

/// `incise bench latency --view`: each cell twice in the same run, without and with the live
/// view and a viewer subscribed to every channel; `view_cost` is the p99 of the one over the
/// other's (a ratio of this run's numbers, not a timing asserted here: the bench reports it).
#[test]
fn bench_latency_measures_the_view_on_and_off() {
    let v = short_latency_run("shm", &["--view"], &[]);
    let s = v["scenarios"].as_array().unwrap();
    assert_eq!(s.len(), 2, "{v}");
    assert_eq!(
        (s[0]["view"]["on"].as_bool(), s[1]["view"]["on"].as_bool()),
        (Some(false), Some(true))
    );
    // the viewer was subscribed to the view's channels and got messages on them
    let viewer = &s[1]["view"];
    assert!(viewer["channels"].as_u64().unwrap() >= 7, "{viewer}");
    assert!(viewer["messages"].as_u64().unwrap() > 50, "{viewer}");
    assert!(
        s[1]["nodes"]["view"]["cpu_percent"].as_f64().is_some(),
        "{}",
        s[1]["nodes"]
    );
    let c = &v["view_cost"][0];
    let p = |i: usize| s[i]["pose_to_force_us"]["p99"].as_f64().unwrap();
    assert!(
        (c["ratio"].as_f64().unwrap() - p(1) / p(0)).abs() < 1e-9 * p(1) / p(0),
        "{c}"
    );
    assert_eq!(c["target"], 1.2);
}
