//! `incise volume import` against an independent reference: PyPI nibabel writes oblique
//! probability maps, numpy computes what argmax → majority downsampling → largest component →
//! crop must give (tests/interop/volume_check.py), and nibabel reads back what incise wrote.

mod common;

use std::path::Path;
use std::process::Command;

fn py(args: &[&str]) -> serde_json::Value {
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../tests/interop/volume_check.py"
    );
    common::python_json(script, args)
}

fn incise(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_incise"))
        .args(args)
        .output()
        .unwrap()
}

fn close(a: &serde_json::Value, b: &serde_json::Value, tol: f64) -> bool {
    let fa: Vec<f64> = a
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()))
        .collect();
    let fb: Vec<f64> = b
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()))
        .collect();
    fa.len() == fb.len() && fa.iter().zip(&fb).all(|(x, y)| (x - y).abs() <= tol)
}

#[test]
fn import_matches_an_independent_reference() {
    if !common::python_has("nibabel, numpy") {
        common::skip(
            "import_matches_an_independent_reference",
            "PyPI nibabel (and numpy) are not installed (tests/run.sh installs them)",
        );
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_str().unwrap();
    py(&["make", d]);
    let p = |n: &str| Path::new(d).join(n).to_str().unwrap().to_string();
    let out_path = p("labels.nii.gz");
    let out = incise(&[
        "volume",
        "import",
        &p("gm.nii.gz"),
        &p("wm.nii.gz"),
        &p("csf.nii.gz"),
        "--argmax",
        "--min",
        "0.5",
        "--downsample",
        "2",
        "--largest-component",
        "--crop",
        "--margin",
        "1",
        "-o",
        &out_path,
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let ours: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let want = py(&["expect", d, "0.5", "2", "1"]);
    eprintln!("incise: {ours}\nreference: {want}");
    assert_eq!(ours["dims"], want["dims"]);
    assert_eq!(ours["label_counts"], want["label_counts"]);
    assert_eq!(ours["removed_by_largest_component"], want["removed"]);
    // the maps' headers hold their affine as float32: the two agree to ~1e-5 mm
    assert!(
        close(&ours["affine_mm"], &want["affine_mm"], 1e-4),
        "affine"
    );
    for (s, w) in ours["spacing_m"]
        .as_array()
        .unwrap()
        .iter()
        .zip(want["spacing_mm"].as_array().unwrap())
    {
        assert!((s.as_f64().unwrap() * 1e3 - w.as_f64().unwrap()).abs() < 1e-4);
    }
    // the file as nibabel reads it: same grid, labels and placement (float32 in the header)
    let h = py(&["header", &out_path]);
    assert_eq!(h["dims"], want["dims"]);
    assert_eq!(h["label_counts"], want["label_counts"]);
    assert!(close(&h["affine_mm"], &want["affine_mm"], 1e-4), "{h}");
    // merging: CSF into grey matter keeps the total
    let merged = p("merged.nii.gz");
    let out = incise(&[
        "volume", "import", &out_path, "--remap", "3:1", "-o", &merged, "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let m: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let n = |v: &serde_json::Value, l: &str| v[l].as_u64().unwrap_or(0);
    assert_eq!(
        n(&m["label_counts"], "1"),
        n(&want["label_counts"], "1") + n(&want["label_counts"], "3")
    );
    assert_eq!(n(&m["label_counts"], "3"), 0);
}

#[test]
fn import_errors_name_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let o = dir.path().join("o.nii").to_str().unwrap().to_string();
    let missing = dir.path().join("nope.nii.gz").to_str().unwrap().to_string();
    // a small label map: half its voxels label 1
    let input = dir.path().join("in.nii");
    let mut vol =
        incise_fem::LabelVolume::new([4, 4, 4], [1e-3; 3], incise_fem::Frame::identity()).unwrap();
    for (i, l) in vol.labels.iter_mut().enumerate() {
        *l = (i % 2) as u32;
    }
    incise_fem::nifti::write(&input, &vol, incise_fem::nifti::LabelType::U8).unwrap();
    let input = input.to_str().unwrap().to_string();
    for (args, want) in [
        (vec!["volume", "import", &missing, "-o", &o], "nope.nii.gz"),
        (
            vec!["volume", "import", &missing, "--argmax", "-o", &o],
            "two or more",
        ),
        (
            vec!["volume", "import", &missing, &missing, "-o", &o],
            "--argmax",
        ),
        (
            vec!["volume", "import", "sphere", "--remap", "x:1", "-o", &o],
            "--remap",
        ),
        // issue 12, item 8: these wrote an empty map with exit 0
        (
            vec!["volume", "import", &input, "--threshold", "nan", "-o", &o],
            "--threshold",
        ),
        (
            vec![
                "volume",
                "import",
                "sphere",
                "--threshold",
                "0.5",
                "--label",
                "0",
                "-o",
                &o,
            ],
            "--label",
        ),
        (
            vec!["volume", "import", &input, "--threshold", "5", "-o", &o],
            "no voxel got a label",
        ),
    ] {
        let out = incise(&args);
        let e = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && e.contains(want), "{args:?}: {e}");
        assert!(!e.contains("panicked"), "{e}");
        assert!(
            !std::path::Path::new(&o).exists(),
            "{args:?}: nothing written"
        );
    }
}

/// The committed MNI152 scene volume is what `config/brain/make.sh` makes from nilearn's maps
/// today (needs pip to reach PyPI; skipped with the reason otherwise), and `scene info brain`
/// reports the counts its scene file documents.
#[test]
fn the_brain_scene_is_rebuilt_from_nilearn_and_matches() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let committed = root.join("config/brain/mni152-gm-wm-3mm.nii.gz");
    let info = incise(&["scene", "info", "brain", "--json"]);
    assert!(
        info.status.success(),
        "{}",
        String::from_utf8_lossy(&info.stderr)
    );
    let info: serde_json::Value = serde_json::from_slice(&info.stdout).unwrap();
    assert_eq!(info["fine_voxels"], 64045, "{info}");
    let text = std::fs::read_to_string(root.join("config/brain.toml")).unwrap();
    assert!(text.contains("64,045 voxels (grey 40,770, white 23,275)"));
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("brain.nii.gz");
    let made = Command::new("bash")
        .arg(root.join("config/brain/make.sh"))
        .arg(&out)
        .env("INCISE", env!("CARGO_BIN_EXE_incise"))
        .output()
        .unwrap();
    if !made.status.success() {
        let err = String::from_utf8_lossy(&made.stderr);
        if err.contains("pip") || err.contains("Could not") || err.contains("No matching") {
            common::skip(
                "the brain scene's rebuild",
                &format!("pip could not fetch nilearn: {err}"),
            );
            return;
        }
        panic!("make.sh failed: {err}");
    }
    let report: serde_json::Value = serde_json::from_slice(&made.stdout).unwrap();
    assert_eq!(report["label_counts"]["1"], 40770, "{report}");
    assert_eq!(report["label_counts"]["2"], 23275, "{report}");
    let (a, b) = (
        incise_fem::nifti::read(&committed).unwrap(),
        incise_fem::nifti::read(&out).unwrap(),
    );
    assert_eq!(a.dims, b.dims);
    assert_eq!(a.spacing, b.spacing);
    assert!(
        a.labels == b.labels,
        "labels differ from the committed file"
    );
    assert_eq!(
        a.spacing, [0.003; 3],
        "3 mm (the maps' unknown units read as mm)"
    );
    // brain-1mm: the maps' own voxels, the same rule
    let out1 = dir.path().join("brain-1mm.nii.gz");
    let made = Command::new("bash")
        .arg(root.join("config/brain/make.sh"))
        .args(["--mm", "1"])
        .arg(&out1)
        .env("INCISE", env!("CARGO_BIN_EXE_incise"))
        .output()
        .unwrap();
    assert!(
        made.status.success(),
        "make.sh --mm 1: {}",
        String::from_utf8_lossy(&made.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&made.stdout).unwrap();
    assert_eq!(report["label_counts"]["1"], 1_079_544, "{report}");
    assert_eq!(report["label_counts"]["2"], 632_002, "{report}");
    let (a, b) = (
        incise_fem::nifti::read(&root.join("config/brain/mni152-gm-wm-1mm.nii.gz")).unwrap(),
        incise_fem::nifti::read(&out1).unwrap(),
    );
    assert_eq!((a.dims, a.spacing), (b.dims, b.spacing));
    assert_eq!(a.spacing, [0.001; 3]);
    assert!(
        a.labels == b.labels,
        "brain-1mm: labels differ from the committed file"
    );
    let text = std::fs::read_to_string(root.join("config/brain-1mm.toml")).unwrap();
    assert!(text.contains("1,711,546 voxels (grey 1,079,544, white 632,002)"));
}

/// The shipped 1 mm brain builds to the size its scene and the README give.
#[test]
fn the_1mm_brain_scene_has_the_documented_size() {
    let info = incise(&["scene", "info", "brain-1mm", "--json"]);
    assert!(
        info.status.success(),
        "{}",
        String::from_utf8_lossy(&info.stderr)
    );
    let info: serde_json::Value = serde_json::from_slice(&info.stdout).unwrap();
    assert_eq!(info["fine_voxels"], 1_711_546, "{info}");
    assert_eq!(info["elements"], 4745, "{info}");
}
