//! The `incise` command as users run it: JSON keys, numbers against the library and against
//! independent counts, and clear errors on bad input (exit status 1, message naming the file).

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
