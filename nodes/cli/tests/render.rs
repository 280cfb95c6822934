//! `incise render` and `incise bench collision` as users run them: PNGs that show the body and
//! the tool, frame sequences, the GPU and CPU paths side by side, and clear errors. Without a
//! GPU adapter (any: Mesa's lavapipe is one) they skip with the reason, unless
//! INCISE_REQUIRE_GPU is set (CI installs lavapipe and sets it).

use std::path::Path;
use std::process::{Command, Output};

fn incise(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_incise"))
        .args(args)
        .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
        .output()
        .expect("run incise")
}

/// Run; None (after printing why) where there is no adapter and none is required.
fn run(test: &str, args: &[&str]) -> Option<Output> {
    let out = incise(args);
    let err = String::from_utf8_lossy(&out.stderr);
    if !out.status.success() && err.contains("no GPU adapter") {
        assert!(
            std::env::var_os("INCISE_REQUIRE_GPU").is_none(),
            "{test}: INCISE_REQUIRE_GPU is set but: {err}"
        );
        eprintln!("SKIPPED {test}: {err}");
        return None;
    }
    assert!(out.status.success(), "incise {args:?}: {err}");
    Some(out)
}

struct Png {
    width: u32,
    height: u32,
    rgba: Vec<u8>,
}

fn read_png(p: &Path) -> Png {
    let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(p).unwrap()));
    let mut r = dec.read_info().unwrap();
    let mut buf = vec![0; r.output_buffer_size()];
    let info = r.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgba);
    buf.truncate(info.buffer_size());
    Png {
        width: info.width,
        height: info.height,
        rgba: buf,
    }
}

impl Png {
    fn pixels(&self) -> impl Iterator<Item = [u8; 4]> + '_ {
        self.rgba.chunks(4).map(|c| [c[0], c[1], c[2], c[3]])
    }
    /// Share of pixels that are not the background (the corner's colour).
    fn covered(&self) -> f64 {
        let bg = self.pixels().next().unwrap();
        self.pixels().filter(|p| *p != bg).count() as f64 / (self.width * self.height) as f64
    }
    /// Share of lit steel-grey pixels (the tool: r ≈ g ≈ b, bright), which tissue never is.
    fn steel(&self) -> f64 {
        self.pixels()
            .filter(|p| {
                let (r, g, b) = (p[0] as i32, p[1] as i32, p[2] as i32);
                r > 90 && (r - g).abs() < 16 && (g - b).abs() < 16 && b >= r - 4
            })
            .count() as f64
            / (self.width * self.height) as f64
    }
}

#[test]
fn a_scene_and_a_bag_render_with_the_tool() {
    let dir = tempfile::tempdir().unwrap();
    let fold = dir.path().join("fold.png");
    let Some(out) = run(
        "render",
        &[
            "render",
            "fold",
            "--at",
            "0.5",
            "-o",
            fold.to_str().unwrap(),
            "--width",
            "320",
            "--height",
            "240",
        ],
    ) else {
        return;
    };
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("after 50 steps"), "{text}");
    let img = read_png(&fold);
    assert_eq!((img.width, img.height), (320, 240));
    let c = img.covered();
    assert!(c > 0.05 && c < 0.9, "the bar fills {c} of the picture");
    // the bag's blade above the brain at 1.2 s (its first surface is the fem's first step's,
    // at 0.85 s; the blade meets the brain at ~4.5 s): steel pixels, gone with --no-tool
    let with = dir.path().join("with.png");
    let without = dir.path().join("without.png");
    for (p, extra) in [(&with, None), (&without, Some("--no-tool"))] {
        let mut args = vec![
            "render",
            "bags/brain-cut.mcap",
            "--at",
            "1.2",
            "-o",
            p.to_str().unwrap(),
        ];
        args.extend(["--width", "320", "--height", "240"]);
        args.extend(extra);
        run("render", &args).unwrap();
    }
    let (a, b) = (read_png(&with).steel(), read_png(&without).steel());
    assert!(
        a > 0.002 && b < 0.2 * a,
        "steel pixels with the tool {a}, without {b}"
    );
    // a sequence
    let frames = dir.path().join("frames");
    run(
        "render",
        &[
            "render",
            "flaps",
            "--at",
            "0.3",
            "--frames",
            "3",
            "-o",
            frames.to_str().unwrap(),
            "--width",
            "64",
            "--height",
            "48",
        ],
    )
    .unwrap();
    let mut names: Vec<String> = std::fs::read_dir(&frames)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        ["frame-0000.png", "frame-0001.png", "frame-0002.png"]
    );
    // the flap moves: the first and the last frame differ
    let (f0, f2) = (
        read_png(&frames.join("frame-0000.png")),
        read_png(&frames.join("frame-0002.png")),
    );
    assert_ne!(f0.rgba, f2.rgba);
}

#[test]
fn render_errors_name_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let o = dir.path().join("x.png");
    let o = o.to_str().unwrap();
    for (args, expect) in [
        (
            vec!["render", "bags/brain-cut.mcap", "--at", "99", "-o", o],
            vec!["bags/brain-cut.mcap", "lasts"],
        ),
        (
            vec!["render", "fold", "--at=-1", "-o", o],
            vec!["--at", "-1", "expected 0 to"],
        ),
        (
            vec!["render", "fold", "--view", "10,100", "-o", o],
            vec!["elevation"],
        ),
        (
            vec!["render", "fold", "--frames", "0", "-o", o],
            vec!["--frames", "0", "1..=100000"],
        ),
        (
            vec!["render", "no-such-scene", "-o", o],
            vec!["no-such-scene"],
        ),
        (
            vec!["render", "fold", "--width", "0", "-o", o],
            vec!["--width", "0", "1..=16384"],
        ),
    ] {
        let out = incise(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        if err.contains("no GPU adapter") {
            continue; // the adapter is checked before the image size
        }
        // 1: ours, 2: clap's (a value its parser refused)
        assert!(matches!(out.status.code(), Some(1 | 2)), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{err}");
        for x in expect {
            assert!(err.contains(x), "{args:?}: `{err}` should mention `{x}`");
        }
    }
}

#[test]
fn bench_collision_puts_both_paths_side_by_side() {
    let Some(out) = run(
        "bench collision",
        &[
            "bench",
            "collision",
            "--scene",
            "flaps",
            "--cut-steps",
            "20",
            "--steps",
            "12",
            "--json",
        ],
    ) else {
        return;
    };
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(!v["adapter"].as_str().unwrap().is_empty());
    assert_eq!(v["steps"], 12);
    assert_eq!(v["cpu"]["samples"], 12);
    assert_eq!(v["gpu"]["samples"], 12);
    assert_eq!(v["steps_where_pairs_differ"], 0, "{v}");
    assert!(
        v["worst_relative_volume_difference"].as_f64().unwrap() < 1e-3,
        "{v}"
    );
    // the flaps press together from the first steps on
    assert_eq!(v["steps_with_contacts"], 12, "{v}");
    assert!(v["removed_voxels"].as_u64().unwrap() > 0, "the slot: {v}");
    assert!(v["crossings_per_step_median"].as_u64().unwrap() > 0);
    let ratio = v["gpu_over_cpu_median"].as_f64().unwrap();
    assert!(ratio.is_finite() && ratio > 0.0);
}
