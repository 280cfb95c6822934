//! Reading what users bring: NIfTI label maps (types, orientation, units, anisotropy) and scene
//! TOML; bad input of every kind gets one clear error naming the file and the field, never a
//! panic. The readers' fuzz campaigns are in `nodes/fuzz` (incise-fuzz).

use incise_fem::nifti::{self, LabelType};
use incise_fem::{Frame, LabelVolume, Scene};
use nalgebra::{Matrix3, Rotation3, Vector3};
use std::path::Path;

fn sample_volume() -> LabelVolume {
    let r = Rotation3::from_euler_angles(0.3, -0.2, 1.1).into_inner();
    let frame = Frame {
        rotation: r,
        translation: Vector3::new(-0.1, 0.05, 0.2),
    };
    let mut v = LabelVolume::new([7, 5, 4], [0.0008, 0.0011, 0.0025], frame).unwrap();
    for (i, l) in v.labels.iter_mut().enumerate() {
        *l = ((i * 7) % 5) as u32; // 0..4, with empty voxels
    }
    v
}

fn write_tmp(dir: &tempfile::TempDir, name: &str, bytes: &[u8]) -> std::path::PathBuf {
    let p = dir.path().join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

fn put_f32(b: &mut [u8], at: usize, v: f32) {
    b[at..at + 4].copy_from_slice(&v.to_le_bytes());
}
fn put_i16(b: &mut [u8], at: usize, v: i16) {
    b[at..at + 2].copy_from_slice(&v.to_le_bytes());
}

#[test]
fn nifti_roundtrip_keeps_labels_spacing_and_frame_for_every_type() {
    let dir = tempfile::tempdir().unwrap();
    let v = sample_volume();
    for (ty, name) in [
        (LabelType::U8, "a.nii"),
        (LabelType::I16, "b.nii.gz"),
        (LabelType::U16, "c.nii"),
        (LabelType::I32, "d.nii.gz"),
        (LabelType::F32, "e.nii"),
        (LabelType::F64, "f.nii.gz"),
    ] {
        let p = dir.path().join(name);
        nifti::write(&p, &v, ty).unwrap();
        let r = nifti::read(&p).unwrap();
        assert_eq!(r.dims, v.dims);
        assert_eq!(r.labels, v.labels, "{name}");
        for d in 0..3 {
            assert!(
                (r.spacing[d] - v.spacing[d]).abs() < 1e-9,
                "{name}: spacing {:?}",
                r.spacing
            );
        }
        assert!((r.frame.rotation - v.frame.rotation).norm() < 1e-6);
        assert!((r.frame.translation - v.frame.translation).norm() < 1e-7);
    }
}

#[test]
fn nifti_world_coordinates_follow_the_sform_then_the_qform() {
    // An LPS-flipped, anisotropic header written by hand: voxel centre (i, j, k) must land at
    // srow · [i, j, k, 1] mm, computed here independently of the reader.
    let v = LabelVolume::new([4, 3, 2], [0.001; 3], Frame::identity()).unwrap();
    let mut b = nifti::to_bytes(&v, LabelType::U8);
    let srow = [
        [-0.9f32, 0.0, 0.0, 40.0],
        [0.0, -1.2, 0.0, 30.0],
        [0.0, 0.0, 3.0, -10.0],
    ];
    for (r, row) in srow.iter().enumerate() {
        for (c, &x) in row.iter().enumerate() {
            put_f32(&mut b, 280 + 16 * r + 4 * c, x);
        }
    }
    for (d, s) in [0.9f32, 1.2, 3.0].iter().enumerate() {
        put_f32(&mut b, 80 + 4 * d, *s);
    }
    let r = nifti::parse(Path::new("lps.nii"), &b).unwrap();
    assert!(
        (r.spacing[0] - 0.0009).abs() < 1e-9
            && (r.spacing[1] - 0.0012).abs() < 1e-9
            && (r.spacing[2] - 0.003).abs() < 1e-9
    );
    for (i, j, k) in [(0usize, 0usize, 0usize), (3, 2, 1), (1, 2, 0)] {
        let w = r.frame.to_world(&r.voxel_centre([i, j, k]));
        for row in 0..3 {
            let s = srow[row];
            let expect = (s[0] as f64 * i as f64
                + s[1] as f64 * j as f64
                + s[2] as f64 * k as f64
                + s[3] as f64)
                * 1e-3;
            assert!(
                (w[row] - expect).abs() < 1e-9,
                "voxel ({i},{j},{k}) axis {row}: {} vs {expect}",
                w[row]
            );
        }
    }
    // qform only (sform_code = 0): a 90° rotation about z, offset (5, 6, 7) mm, qfac = −1
    put_i16(&mut b, 254, 0);
    put_i16(&mut b, 252, 1);
    let h = std::f32::consts::FRAC_1_SQRT_2;
    put_f32(&mut b, 256, 0.0);
    put_f32(&mut b, 260, 0.0);
    put_f32(&mut b, 264, h); // (a, b, c, d) = (cos 45°, 0, 0, sin 45°)
    put_f32(&mut b, 268, 5.0);
    put_f32(&mut b, 272, 6.0);
    put_f32(&mut b, 276, 7.0);
    put_f32(&mut b, 76, -1.0);
    let r = nifti::parse(Path::new("q.nii"), &b).unwrap();
    let rz = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    let pix = [0.9, 1.2, 3.0];
    for (i, j, k) in [(0usize, 0usize, 0usize), (3, 2, 1)] {
        let w = r.frame.to_world(&r.voxel_centre([i, j, k]));
        let idx = Vector3::new(i as f64 * pix[0], j as f64 * pix[1], -(k as f64) * pix[2]);
        let expect = (rz * idx + Vector3::new(5.0, 6.0, 7.0)) * 1e-3;
        assert!(
            (w - expect).norm() < 1e-8,
            "qform voxel ({i},{j},{k}): {w} vs {expect}"
        );
    }
    // metres as the unit (xyzt_units = 1)
    b[123] = 1;
    let r = nifti::parse(Path::new("m.nii"), &b).unwrap();
    assert!((r.spacing[2] - 3.0).abs() < 1e-6);
}

#[test]
fn nifti_float_labels_must_be_integral_and_scl_slope_applies() {
    let mut v = LabelVolume::new([2, 2, 2], [0.001; 3], Frame::identity()).unwrap();
    v.labels = vec![0, 1, 2, 3, 0, 1, 2, 3];
    let mut b = nifti::to_bytes(&v, LabelType::F32);
    put_f32(&mut b, 112, 2.0); // scl_slope
    put_f32(&mut b, 116, 1.0); // scl_inter
    let r = nifti::parse(Path::new("s.nii"), &b).unwrap();
    assert_eq!(r.labels, vec![1, 3, 5, 7, 1, 3, 5, 7]);
    put_f32(&mut b, 112, 1.0);
    put_f32(&mut b, 116, 0.0);
    put_f32(&mut b, 352 + 4 * 3, 2.5);
    let e = nifti::parse(Path::new("half.nii"), &b)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("half.nii") && e.contains("(1, 1, 0)") && e.contains("2.5"),
        "{e}"
    );
    put_f32(&mut b, 352, -1.0);
    let e = nifti::parse(Path::new("neg.nii"), &b)
        .unwrap_err()
        .to_string();
    assert!(e.contains("neg.nii") && e.contains("(0, 0, 0)"), "{e}");
}

#[test]
fn nifti_bad_input_gets_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let v = sample_volume();
    let good = nifti::to_bytes(&v, LabelType::I16);
    let cases: Vec<(&str, Vec<u8>, &[&str])> = vec![
        (
            "truncated.nii",
            good[..good.len() - 10].to_vec(),
            &["truncated", "280 bytes", "270"],
        ),
        (
            "header.nii",
            good[..200].to_vec(),
            &["shorter than the 348-byte"],
        ),
        ("empty.nii", Vec::new(), &["shorter"]),
        (
            "text.nii",
            b"hello, this is not a nifti file at all, just some text".repeat(10),
            &["sizeof_hdr"],
        ),
        (
            "zero.nii",
            {
                let mut b = good.clone();
                put_i16(&mut b, 44, 0);
                b
            },
            &["dim", "≥ 1"],
        ),
        (
            "negative.nii",
            {
                let mut b = good.clone();
                put_i16(&mut b, 42, -4);
                b
            },
            &["dim[1] = -4"],
        ),
        (
            "absurd.nii",
            {
                let mut b = good.clone();
                for d in 0..3 {
                    put_i16(&mut b, 42 + 2 * d, 32000);
                }
                b
            },
            &["memory guard", "[32000, 32000, 32000]"],
        ),
        (
            "nan.nii",
            {
                let mut b = good.clone();
                put_f32(&mut b, 84, f32::NAN);
                put_i16(&mut b, 254, 0);
                put_i16(&mut b, 252, 0);
                b
            },
            &["pixdim[2] = NaN"],
        ),
        (
            "nansform.nii",
            {
                let mut b = good.clone();
                put_f32(&mut b, 280, f32::NAN);
                b
            },
            &["sform", "non-finite"],
        ),
        (
            "type.nii",
            {
                let mut b = good.clone();
                put_i16(&mut b, 70, 128);
                put_i16(&mut b, 72, 24);
                b
            },
            &["datatype", "128"],
        ),
        (
            "bitpix.nii",
            {
                let mut b = good.clone();
                put_i16(&mut b, 72, 8);
                b
            },
            &["bitpix"],
        ),
        (
            "4d.nii",
            {
                let mut b = good.clone();
                put_i16(&mut b, 40, 4);
                put_i16(&mut b, 48, 3);
                b
            },
            &["dim[4] = 3"],
        ),
        (
            "magic.nii",
            {
                let mut b = good.clone();
                b[344..348].copy_from_slice(b"abcd");
                b
            },
            &["magic"],
        ),
        (
            "pair.nii",
            {
                let mut b = good.clone();
                b[344..348].copy_from_slice(b"ni1\0");
                b
            },
            &[".hdr/.img"],
        ),
        (
            "offset.nii",
            {
                let mut b = good.clone();
                put_f32(&mut b, 108, 10.0);
                b
            },
            &["vox_offset"],
        ),
        (
            "units.nii",
            {
                let mut b = good.clone();
                b[123] = 5;
                b
            },
            &["xyzt_units"],
        ),
    ];
    for (name, bytes, expect) in cases {
        let p = write_tmp(&dir, name, &bytes);
        let e = nifti::read(&p).expect_err(name).to_string();
        assert!(e.contains(name), "error names the file: {e}");
        for x in expect {
            assert!(e.contains(x), "{name}: `{e}` should mention `{x}`");
        }
    }
    // corrupt gzip
    let mut gz = Vec::new();
    {
        use std::io::Write;
        let mut enc = flate2::write::GzEncoder::new(&mut gz, flate2::Compression::default());
        enc.write_all(&good).unwrap();
        enc.finish().unwrap();
    }
    let mid = gz.len() / 2;
    for b in &mut gz[mid..mid + 20] {
        *b ^= 0x5a;
    }
    let p = write_tmp(&dir, "corrupt.nii.gz", &gz);
    let e = nifti::read(&p).unwrap_err().to_string();
    assert!(
        e.contains("corrupt.nii.gz") && (e.contains("gzip") || e.contains("truncated")),
        "{e}"
    );
    let e = nifti::read(&dir.path().join("missing.nii"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("missing.nii") && e.contains("cannot read"),
        "{e}"
    );
}

// ---------------------------------------------------------------------------------------------
// scene TOML

fn scene_err(src: &str) -> String {
    Scene::parse(src, Path::new("scene.toml"), Path::new("."))
        .unwrap_err()
        .to_string()
}

const GOOD: &str = r#"
[volume]
phantom = "box"
size = [8, 2, 2]
voxel_size = 0.01

[grid]
levels = 1

[[material]]
label = 1
young_modulus = 1e4
poisson_ratio = 0.3
density = 1000

[[fixed]]
box = { min = [-1, -1, -1], max = [0.001, 1, 1] }

[solver]
dt = 0.01
gravity = [0, 0, -9.81]
rayleigh_mass = 0.1
rayleigh_stiffness = 0.01
"#;

#[test]
fn scene_good_file_parses_and_uses_every_key() {
    let s = Scene::parse(GOOD, Path::new("scene.toml"), Path::new(".")).unwrap();
    assert_eq!(s.volume.dims, [8, 2, 2]);
    assert_eq!(s.levels, 1);
    assert_eq!(
        s.materials.list[s.materials.of_label(1) as usize].young_modulus,
        1e4
    );
    assert_eq!(s.solver.dt, 0.01);
    let sim = s.simulation(&mut |_, _| {}).unwrap();
    assert_eq!(sim.fixed.iter().filter(|&&f| f).count(), 4);
    // the contact model's compliance: every step unless the scene says otherwise
    assert_eq!(s.tissue(&mut |_, _| {}).unwrap().compliance_every, 1);
    let every = GOOD.replace("[solver]", "[solver]\ncompliance_every = 4");
    let s = Scene::parse(&every, Path::new("scene.toml"), Path::new(".")).unwrap();
    assert_eq!(s.tissue(&mut |_, _| {}).unwrap().compliance_every, 4);
}

#[test]
fn scene_errors_name_the_file_line_and_key() {
    let cases: Vec<(String, &[&str])> = vec![
        (
            GOOD.replace("levels = 1", "levels = 1\nlevles = 2"),
            &["scene.toml", "unknown field `levles`", "line 9"],
        ),
        (
            GOOD.replace("dt = 0.01", "dt = \"fast\""),
            &["scene.toml", "dt", "line 20"],
        ),
        (
            GOOD.replace("voxel_size = 0.01", "voxel_size = nan"),
            &["scene.toml:5", "volume.voxel_size"],
        ),
        (
            GOOD.replace("voxel_size = 0.01", "voxel_size = [0.01, -0.01, 0.01]"),
            &["volume.voxel_size"],
        ),
        (
            GOOD.replace("size = [8, 2, 2]", "size = [8, 0, 2]"),
            &["scene.toml:4", "volume.size"],
        ),
        (
            GOOD.replace("size = [8, 2, 2]", "size = [100000, 100000, 100000]"),
            &["volume.size", "memory guard"],
        ),
        (
            GOOD.replace("young_modulus = 1e4", "young_modulus = -5"),
            &["scene.toml:12", "material[0].young_modulus", "-5"],
        ),
        (
            GOOD.replace("poisson_ratio = 0.3", "poisson_ratio = 0.5"),
            &["material[0].poisson_ratio"],
        ),
        (
            GOOD.replace("density = 1000", "density = inf"),
            &["material[0].density"],
        ),
        (
            GOOD.replace("label = 1", "label = 0"),
            &["material[0].label", "0 is empty"],
        ),
        (
            GOOD.replace("phantom = \"box\"", "phantom = \"torus\""),
            &["volume.phantom", "torus"],
        ),
        (
            GOOD.replace("phantom = \"box\"", "phantom = \"box\"\nnifti = \"x.nii\""),
            &["not both"],
        ),
        (
            GOOD.replace("phantom = \"box\"\n", ""),
            &["volume", "needs `nifti"],
        ),
        (
            GOOD.replace("max = [0.001, 1, 1]", "max = [-1.5, 1, 1]"),
            &["fixed[0].box", "min ≤ max"],
        ),
        (
            GOOD.replace("[solver]", "[solver]\nmethod = \"magic\""),
            &["solver.method", "magic"],
        ),
        (
            GOOD.replace("[solver]", "[solver]\ncompliance_every = -1"),
            &["scene.toml:", "solver.compliance_every", "-1", "0 (never"],
        ),
        (
            GOOD.replace("[solver]", "[solver]\ncompliance_every = 2.5"),
            &["compliance_every"],
        ),
        (
            GOOD.replace("gravity = [0, 0, -9.81]", "gravity = [0, 0]"),
            &["solver.gravity"],
        ),
        // physical bounds (issue 20, item 8): each was a silent zero or a misleading solver error
        (
            GOOD.replace("gravity = [0, 0, -9.81]", "gravity = [0, 0, -1e160]"),
            &["scene.toml:", "solver.gravity", "1e160", "≤ 1e3 m/s²"],
        ),
        (
            GOOD.replace("gravity = [0, 0, -9.81]", "gravity = 2000.0"),
            &["solver.gravity", "2000", "≤ 1e3 m/s²"],
        ),
        (
            GOOD.replace("young_modulus = 1e4", "young_modulus = 1e308"),
            &[
                "scene.toml:12",
                "material[0].young_modulus",
                "1e308",
                "≤ 1e13 Pa",
            ],
        ),
        (
            GOOD.replace("density = 1000", "density = 1e9"),
            &["material[0].density", "≤ 1e5 kg/m³"],
        ),
        (
            GOOD.replace("levels = 1", "levels = 40"),
            &["grid.levels", "40"],
        ),
        (
            GOOD.replace("[volume]", "[volume]\n[volume]"),
            &["scene.toml", "duplicate"],
        ),
        (
            GOOD.replace(
                "[[fixed]]\nbox = { min = [-1, -1, -1], max = [0.001, 1, 1] }",
                "[[fixed]]\nlabel = 1\nbox = { min = [0, 0, 0], max = [1, 1, 1] }",
            ),
            &["fixed[0]", "exactly one"],
        ),
        (
            format!("{GOOD}[collision]\npixel = -0.001\n"),
            &["collision.pixel", "-0.001", "> 0"],
        ),
        (
            format!("{GOOD}[collision]\nmax_layers = 100\n"),
            &["collision.max_layers", "100", "64"],
        ),
        (
            format!("{GOOD}[collision]\nstiffness = nan\n"),
            &["collision.stiffness", "Pa/m"],
        ),
        (
            format!("{GOOD}[collision]\nsize = 3\n"),
            &["unknown field `size`"],
        ),
        (
            format!("{GOOD}[[cut]]\nbox = {{ min = [5, 5, 5], max = [6, 6, 6] }}\n"),
            &["cut[0].box", "cut nothing"],
        ),
        (
            format!("{GOOD}[[cut]]\nbox = {{ min = [0, 0, 0], max = [-1, 1, 1] }}\n"),
            &["cut[0].box", "min ≤ max"],
        ),
    ];
    for (src, expect) in cases {
        let e = scene_err(&src);
        for x in expect {
            assert!(e.contains(x), "`{e}` should mention `{x}`");
        }
    }
    // a fixed region that holds nothing (mm typed for m) fails when the model is built
    let s = Scene::parse(
        &GOOD.replace(
            "min = [-1, -1, -1], max = [0.001, 1, 1]",
            "min = [50, -1, -1], max = [60, 1, 1]",
        ),
        Path::new("scene.toml"),
        Path::new("."),
    )
    .unwrap();
    let e = s.simulation(&mut |_, _| {}).err().unwrap().to_string();
    assert!(
        e.contains("scene.toml:17") && e.contains("fixed[0]") && e.contains("holds no node"),
        "{e}"
    );
    // a NIfTI that is not there
    let e = scene_err("[volume]\nnifti = \"nowhere.nii.gz\"\n");
    assert!(
        e.contains("nowhere.nii.gz") && e.contains("cannot read"),
        "{e}"
    );
    // size given with a NIfTI
    let e = scene_err("[volume]\nnifti = \"a.nii\"\nsize = [1, 2, 3]\n");
    assert!(
        e.contains("volume.size") && e.contains("phantoms only"),
        "{e}"
    );
    // a missing scene file or name
    let e = Scene::load("no-such-scene").unwrap_err().to_string();
    assert!(e.contains("no-such-scene") && e.contains("liver"), "{e}");
}

#[test]
fn scene_with_a_nifti_volume_resolves_relative_paths() {
    let dir = tempfile::tempdir().unwrap();
    let v = sample_volume();
    nifti::write(&dir.path().join("labels.nii.gz"), &v, LabelType::U8).unwrap();
    let src = "[volume]\nnifti = \"labels.nii.gz\"\n[grid]\nlevels = 1\n[[fixed]]\nlabel = 2\n";
    let p = dir.path().join("s.toml");
    std::fs::write(&p, src).unwrap();
    let s = Scene::load(p.to_str().unwrap()).unwrap();
    assert_eq!(s.volume.labels, v.labels);
    let sim = s.simulation(&mut |_, _| {}).unwrap();
    assert!(sim.fixed.iter().any(|&f| f));
}

/// An all-zero label map is no tissue: an error naming the file, as a scene's volume and as a
/// bare NIfTI scene (it used to simulate "successfully" with a mass of −0 kg).
#[test]
fn a_volume_without_tissue_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let mut v = sample_volume();
    v.labels.fill(0);
    let nii = dir.path().join("zeros.nii.gz");
    nifti::write(&nii, &v, LabelType::U8).unwrap();
    let p = dir.path().join("s.toml");
    std::fs::write(&p, "[volume]\nnifti = \"zeros.nii.gz\"\n").unwrap();
    for e in [
        Scene::load(p.to_str().unwrap()).unwrap_err().to_string(),
        incise_fem::scene::open(nii.to_str().unwrap(), None)
            .unwrap_err()
            .to_string(),
    ] {
        assert!(
            e.contains("zeros.nii.gz")
                && e.contains("no voxel holds a label")
                && e.contains("no tissue"),
            "{e}"
        );
    }
}

/// `[[tool]]`: several tools, each with its id (default: its index), profile and namespace; a
/// grasper with its jaws. Errors name the tool by index and the key.
#[test]
fn several_tools_and_a_grasper_parse_and_their_errors_name_the_tool() {
    let two = format!(
        "{GOOD}\n[[tool]]\nshape = \"grasper\"\nradius = 0.003\nlength = 0.04\njaw_half_extents = [0.005, 0.01, 0.005]\nprofile = \"omni\"\nnamespace = \"/left\"\nclose_below = 0.3\nclose_buttons = 2\n\n[[tool]]\nid = 7\nname = \"scalpel\"\nshape = \"blade\"\nlength = 0.03\nheight = 0.02\nthickness = 0.004\nedge_radius = 0.001\n"
    );
    let s = Scene::parse(&two, Path::new("scene.toml"), Path::new(".")).unwrap();
    assert_eq!(s.tools.len(), 2);
    let (g, b) = (&s.tools[0], &s.tools[1]);
    assert_eq!(
        (g.id, g.name.as_str(), b.id, b.name.as_str()),
        (0, "grasper", 7, "scalpel")
    );
    assert_eq!(
        (g.profile.as_str(), g.namespace.as_str()),
        ("omni", "/left")
    );
    let grasp = g.grasp.unwrap();
    assert_eq!((grasp.close_below, grasp.buttons), (0.3, 2));
    assert!(grasp.closed(0.2, 0) && grasp.closed(1.0, 2) && !grasp.closed(0.4, 1));
    assert!(g.cutting.is_none() && b.grasp.is_none() && b.cutting.is_some());
    // the one-tool form still reads as before
    let one = format!("{GOOD}\n[tool]\nshape = \"sphere\"\nradius = 0.01\n");
    let s = Scene::parse(&one, Path::new("scene.toml"), Path::new(".")).unwrap();
    assert_eq!((s.tools.len(), s.tool().unwrap().id), (1, 0));
    for (src, expect) in [
        (
            two.replace("id = 7", "id = 0"),
            vec!["tool[1].id", "tool[0] has this id already"],
        ),
        (two.replace("id = 7", "id = -1"), vec!["tool[1].id", "-1"]),
        (
            two.replace("close_below = 0.3", "close_below = 1.5"),
            vec!["tool[0].close_below", "[0, 1]"],
        ),
        (
            two.replace("jaw_half_extents = [0.005, 0.01, 0.005]\n", ""),
            vec!["tool[0].jaw_half_extents", "needs"],
        ),
        (
            two.replace("close_buttons = 2", "max_grasp_voxels = 100"),
            vec!["tool[0].max_grasp_voxels", "1 to 64"],
        ),
        (
            two.replace("edge_radius = 0.001", "edge_radius = -1"),
            vec!["tool[1].edge_radius"],
        ),
        (
            one.replace("radius = 0.01", "radius = 0"),
            vec!["tool.radius"],
        ),
        (
            format!(
                "{two}{}",
                "\n[[tool]]\nshape = \"sphere\"\nradius = 0.01\n".repeat(3)
            ),
            vec!["tool[4]", "at most 4 tools"],
        ),
    ] {
        let e = scene_err(&src);
        for x in &expect {
            assert!(e.contains(x), "`{e}` should contain `{x}`");
        }
        assert!(e.contains("scene.toml"), "{e}");
    }
}
