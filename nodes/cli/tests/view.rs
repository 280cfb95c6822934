//! The live view against independent peers: the Foxglove WebSocket client from npm
//! (`@foxglove/ws-protocol`, schemas decoded by protobufjs from what the server advertises)
//! checked against the fem's own messages recorded in the same session, and the page in a real
//! browser (Debian's chromium, headless, driven by playwright-core) judged by its pixels.

mod common;

use incise_msgs::shm::{SimStats, Surface, ToolPose, ToolWrench};
use incise_recorder::{cdr, read};
use serde_json::Value;
use std::collections::{BTreeMap, HashMap};
use std::net::{Ipv4Addr, SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

const NODE_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/interop/node");

/// Whether node and the npm packages of tests/interop/node are there (tests/run.sh installs
/// them); a skip (a failure under INCISE_REQUIRE_ALL) otherwise.
fn node_or_skip(test: &str) -> bool {
    let node = Command::new("node")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    if !node {
        common::skip(test, "`node` is not installed (Node.js 18+)");
        return false;
    }
    if !Path::new(NODE_DIR)
        .join("node_modules/@foxglove/ws-protocol")
        .exists()
    {
        common::skip(
            test,
            "the npm packages of tests/interop/node are not installed (npm ci there; tests/run.sh does)",
        );
        return false;
    }
    true
}

/// A port `p` with `p + 1` free too (the view's server and its page), on loopback.
fn free_port_pair() -> u16 {
    for _ in 0..100 {
        let a = TcpListener::bind((Ipv4Addr::LOCALHOST, 0)).unwrap();
        let p = a.local_addr().unwrap().port();
        if p < u16::MAX && TcpListener::bind((Ipv4Addr::LOCALHOST, p + 1)).is_ok() {
            return p;
        }
    }
    panic!("no two free ports side by side on loopback");
}

fn wait_listening(port: u16, run: &mut Child, within: Duration) {
    let t = Instant::now();
    let addr = SocketAddr::from((Ipv4Addr::LOCALHOST, port));
    while TcpStream::connect_timeout(&addr, Duration::from_millis(200)).is_err() {
        assert!(
            run.try_wait().unwrap().is_none(),
            "incise run exited before the view listened on {port}"
        );
        assert!(
            t.elapsed() < within,
            "the view did not listen on {port} within {within:?}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// `incise run` with the view on `port` (and `extra` flags), in its own bus domain.
fn run_with_view(port: u16, secs: u32, extra: &[&str]) -> Child {
    let addr = format!("127.0.0.1:{port}");
    let dur = secs.to_string();
    let mut args = vec!["run", "--duration", &dur, "--view", &addr];
    args.extend_from_slice(extra);
    Command::new(env!("CARGO_BIN_EXE_incise"))
        .args(&args)
        .env(
            incise_msgs::bus::DOMAIN_VAR,
            format!("view-{port}-{}", std::process::id()),
        )
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap()
}

/// Wait for the run; it must succeed; its stderr (status lines and summary).
fn finish(run: Child) -> String {
    let out = run.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "incise run --view failed: {err}");
    err
}

fn node(script: &str, args: &[&str]) -> std::process::Output {
    Command::new("node")
        .arg(Path::new(NODE_DIR).join(script))
        .args(args)
        .current_dir(NODE_DIR)
        .output()
        .unwrap()
}

/// Equal to the last bits JSON text carries through two parsers (serde_json's default float
/// parsing is not correctly rounded: a value can come back one ulp off).
fn close(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len()
        && a.iter()
            .zip(b)
            .all(|(x, y)| (x - y).abs() <= 4.0 * f64::EPSILON * x.abs().max(y.abs()))
}

/// How many sequence numbers are missing between the first and the last of `seqs`.
fn missing_seqs(seqs: impl Iterator<Item = u64>) -> u64 {
    let mut s: Vec<u64> = seqs.collect();
    s.sort_unstable();
    s.windows(2).map(|w| w[1].saturating_sub(w[0] + 1)).sum()
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

#[test]
fn a_foxglove_client_decodes_what_the_fem_published() {
    let test = "a_foxglove_client_decodes_what_the_fem_published";
    if !node_or_skip(test) {
        return;
    }
    let _one = common::one_graph();
    let dir = tempfile::tempdir().unwrap();
    let bag = dir.path().join("session.mcap");
    let port = free_port_pair();
    let mut run = run_with_view(port, 10, &["--record", bag.to_str().unwrap()]);
    wait_listening(port, &mut run, Duration::from_secs(30));
    std::thread::sleep(Duration::from_secs(1));
    let out_json = dir.path().join("client.json");
    let url = format!("ws://127.0.0.1:{port}");
    let o = node(
        "foxglove_client.mjs",
        &[&url, "4", out_json.to_str().unwrap()],
    );
    assert!(
        o.status.success(),
        "the client failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    finish(run);
    let got: Value = serde_json::from_slice(&std::fs::read(&out_json).unwrap()).unwrap();
    assert_eq!(
        got["errors"].as_array().unwrap().len(),
        0,
        "client errors: {}",
        got["errors"]
    );
    let channels: BTreeMap<String, (String, String)> = got["channels"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            (
                c["topic"].as_str().unwrap().to_string(),
                (
                    c["encoding"].as_str().unwrap().to_string(),
                    c["schemaName"].as_str().unwrap().to_string(),
                ),
            )
        })
        .collect();
    assert_eq!(
        channels["/incise/surface"],
        ("protobuf".into(), "foxglove.SceneUpdate".into())
    );
    assert_eq!(
        channels["/tf"],
        ("protobuf".into(), "foxglove.FrameTransforms".into())
    );
    assert_eq!(
        channels["/incise/log"],
        ("protobuf".into(), "foxglove.Log".into())
    );
    assert_eq!(channels["/incise/force"].0, "json");

    // the fem's own messages of the same session
    let (mut surfaces, mut poses, mut wrenches, mut stats) =
        (HashMap::new(), Vec::new(), HashMap::new(), HashMap::new());
    read::read_messages(&bag, |m| match m.channel.topic.as_str() {
        "/incise/sim/surface" => {
            let s: Surface = cdr::decode(m.data).unwrap();
            surfaces.insert(s.seq, (s.triangles.len(), m.publish_ns));
        }
        "/incise/tool/pose" => poses.push(cdr::decode::<ToolPose>(m.data).unwrap()),
        "/incise/tool/wrench" => {
            let w: ToolWrench = cdr::decode(m.data).unwrap();
            wrenches.insert(w.seq, w);
        }
        "/incise/sim/stats" => {
            let s: SimStats = cdr::decode(m.data).unwrap();
            stats.insert(s.step, s);
        }
        _ => {}
    })
    .unwrap();

    // the session's bag holds what viewers show too, as the recorder derived it
    let info = read::info(&bag).unwrap();
    for topic in [
        "/tf",
        "/incise/tool_0/wrench",
        "/incise/viz/surface",
        "/incise/viz/tool",
        "/incise/viz/contacts",
    ] {
        let c = info.channels.iter().find(|c| c.topic == topic);
        assert!(
            c.is_some_and(|c| c.count > 0),
            "{topic} in the recorded bag: {c:?}"
        );
    }
    let tf = info
        .channels
        .iter()
        .find(|c| c.topic == "/tf")
        .unwrap()
        .count;
    assert_eq!(tf, poses.len() as u64, "a transform per pose");

    // the surface: the fem's triangle count for that very surface, in the tissue colours
    let surf = got["surfaces"].as_array().unwrap();
    assert!(surf.len() >= 5, "{} surfaces in 4 s at ≤ 10 Hz", surf.len());
    let palette: Vec<[f64; 3]> = (1..=6)
        .map(incise_view::scene::tissue_color)
        .map(|c| [c[0], c[1], c[2]])
        .collect();
    let mut missing = 0;
    for s in surf {
        let seq = s["seq"].as_u64().unwrap();
        // the bus keeps the newest surfaces only (a subscriber buffer of 2): under load the
        // recorder may skip one that the view sent
        let Some((n, publish)) = surfaces.get(&seq) else {
            missing += 1;
            continue;
        };
        assert_eq!(
            s["triangles"].as_u64().unwrap() as usize,
            *n,
            "surface {seq}"
        );
        assert_eq!(s["meta_triangles"].as_u64().unwrap() as usize, *n);
        assert!(*n > 1000, "the brain's surface has {n} triangles");
        assert_eq!(s["frame"], "world");
        // ROS time, as the recorder stamped the same surface (two processes, one clock)
        let dt = (f(&s["stamp_ns"]) - *publish as f64).abs();
        assert!(
            dt < 5e6,
            "surface {seq}: stamp {} vs the bag's {publish} ({dt} ns)",
            s["stamp_ns"]
        );
        for l in s["lists"].as_array().unwrap() {
            let c = &l["color"];
            let rgb = [f(&c["r"]), f(&c["g"]), f(&c["b"])];
            assert!(
                palette
                    .iter()
                    .any(|p| p.iter().zip(&rgb).all(|(a, b)| (a - b).abs() < 1e-6)),
                "{rgb:?}"
            );
            assert!(l["max_index"].as_u64().unwrap() < l["points"].as_u64().unwrap());
        }
    }

    // (the fem's own surface rate falls under load: the suite runs beside this)
    assert!(
        surf.len() - missing >= 5 && missing * 2 <= surf.len(),
        "{missing} of {} surfaces the view sent are not in the bag: the view's {:?}, the bag's {:?}",
        surf.len(),
        surf.iter().map(|s| s["seq"].as_u64().unwrap()).collect::<Vec<_>>(),
        {
            let mut k: Vec<_> = surfaces.keys().copied().collect();
            k.sort_unstable();
            k
        }
    );
    // the tool's transforms: each one a pose the device sent, stamped with its ROS time
    let tfs = got["transforms"].as_array().unwrap();
    assert!(tfs.len() >= 100, "{} transforms in 4 s at 60 Hz", tfs.len());
    let mut last = 0.0;
    let mut unmatched = Vec::new();
    for t in tfs {
        assert_eq!(
            (t["parent"].as_str(), t["child"].as_str()),
            (Some("world"), Some("incise_tool_0"))
        );
        let p = [
            f(&t["translation"]["x"]),
            f(&t["translation"]["y"]),
            f(&t["translation"]["z"]),
        ];
        // within 1e-12 m: far below a tick's motion (~20 µm at 2 cm/s), far above JSON's last
        // digit
        let Some(pose) = poses.iter().find(|q| {
            q.position
                .iter()
                .zip(&p)
                .all(|(a, b)| (a - b).abs() <= 1e-12)
        }) else {
            unmatched.push(p);
            continue;
        };
        let q = [
            f(&t["rotation"]["x"]),
            f(&t["rotation"]["y"]),
            f(&t["rotation"]["z"]),
            f(&t["rotation"]["w"]),
        ];
        assert!(
            close(&q, &pose.orientation),
            "{q:?} vs {:?}",
            pose.orientation
        );
        let stamp = f(&t["stamp_ns"]);
        assert!(stamp >= last, "transform stamps go back");
        last = stamp;
    }
    // the recorder keeps every pose (its writer, not its receiving, waits on the disk and the
    // compressor), so every transform the view sent is one of them
    assert_eq!(
        missing_seqs(poses.iter().map(|p| p.seq)),
        0,
        "poses lost in the bag"
    );
    assert!(
        unmatched.is_empty(),
        "{} of {} transforms are no pose the device sent: {unmatched:?}",
        unmatched.len(),
        tfs.len()
    );
    assert!(got["tools"]
        .as_array()
        .unwrap()
        .iter()
        .any(|e| e["id"] == "tool_0"
            && e["frame"] == "incise_tool_0"
            && e["cylinders"] == 1
            && e["spheres"] == 2));

    // the force: the loop's own samples, their magnitude
    let forces = got["forces"].as_array().unwrap();
    assert!(
        forces.len() >= 150,
        "{} force samples in 4 s at 100 Hz",
        forces.len()
    );
    let mut pressed = 0;
    assert_eq!(
        missing_seqs(wrenches.keys().copied()),
        0,
        "forces lost in the bag"
    );
    for s in forces {
        let seq = s["seq"].as_u64().unwrap();
        let w = wrenches
            .get(&seq)
            .unwrap_or_else(|| panic!("force {seq} is not the loop's"));
        let fx: Vec<f64> = s["force"].as_array().unwrap().iter().map(f).collect();
        assert!(close(&fx, &w.force), "force {seq}: {fx:?} vs {:?}", w.force);
        let norm = common::norm(&w.force);
        assert!((f(&s["norm"]) - norm).abs() <= 1e-12 * norm.max(1.0));
        pressed += (norm > 0.1) as usize;
    }
    assert!(
        pressed > 0,
        "the scalpel pressed: some force samples are not zero"
    );
    // the fem's rates and model size, step by step
    for s in got["fem"].as_array().unwrap() {
        let st = &stats[&s["step"].as_u64().unwrap()];
        assert_eq!(s["triangles"].as_u64().unwrap(), st.triangles as u64);
        assert!((f(&s["step_ms"]) - st.step_ns as f64 * 1e-6).abs() < 1e-9);
    }
    // the default run cuts: the log says so
    let logs: Vec<&str> = got["logs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l["message"].as_str().unwrap())
        .collect();
    assert!(logs.iter().any(|l| l.starts_with("cut: ")), "{logs:?}");
}

/// Pixels of `img` (RGBA rows) inside `bx` (CSS px = image px) that are a tissue colour under the
/// page's shading (0.45–1 of the colour).
fn tissue_pixels(img: &(Vec<u8>, u32, u32), bx: &Value) -> (usize, usize) {
    let (data, w, _h) = img;
    let palette: Vec<[f64; 3]> = (1..=6)
        .map(incise_view::scene::tissue_color)
        .map(|c| [c[0] * 255.0, c[1] * 255.0, c[2] * 255.0])
        .collect();
    let (x0, y0) = (f(&bx["x"]) as u32, f(&bx["y"]) as u32);
    let (bw, bh) = (f(&bx["width"]) as u32, f(&bx["height"]) as u32);
    let mut hits = 0;
    for y in y0..y0 + bh {
        for x in x0..x0 + bw {
            let i = 4 * (y * w + x) as usize;
            let p = [data[i] as f64, data[i + 1] as f64, data[i + 2] as f64];
            let hit = palette.iter().any(|c| {
                let s = (p[0] * c[0] + p[1] * c[1] + p[2] * c[2])
                    / (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]);
                (0.43..=1.02).contains(&s) && (0..3).all(|k| (p[k] - s * c[k]).abs() <= 4.0)
            });
            hits += hit as usize;
        }
    }
    (hits, (bw * bh) as usize)
}

fn png_rgba(p: &Path) -> (Vec<u8>, u32, u32) {
    let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(p).unwrap()));
    let mut r = dec.read_info().unwrap();
    let mut buf = vec![0; r.output_buffer_size()];
    let info = r.next_frame(&mut buf).unwrap();
    buf.truncate(info.buffer_size());
    let rgba = match info.color_type {
        png::ColorType::Rgba => buf,
        png::ColorType::Rgb => buf
            .chunks(3)
            .flat_map(|c| [c[0], c[1], c[2], 255])
            .collect(),
        t => panic!("{}: colour type {t:?}", p.display()),
    };
    (rgba, info.width, info.height)
}

fn chromium() -> Option<PathBuf> {
    let p = std::env::var_os("CHROMIUM")
        .map(PathBuf::from)
        .unwrap_or_else(|| "/usr/bin/chromium".into());
    p.exists().then_some(p)
}

#[test]
fn the_page_shows_the_tissue_and_a_moving_force_plot_in_chromium() {
    let test = "the_page_shows_the_tissue_and_a_moving_force_plot_in_chromium";
    if !node_or_skip(test) {
        return;
    }
    let _one = common::one_graph();
    let Some(browser) = chromium() else {
        common::skip(test, "Debian's `chromium` is not installed (apt-get install chromium; tests/run.sh does as root)");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let port = free_port_pair();
    // (30 s: the session must outlast chromium's start and the page's checks on a loaded
    // 2-core machine, where the page draws in over a second; at 16 s it ended first)
    let mut run = run_with_view(port, 30, &[]);
    wait_listening(port + 1, &mut run, Duration::from_secs(30));
    let url = format!("http://127.0.0.1:{}/", port + 1);
    let shots = dir.path().to_str().unwrap();
    let o = Command::new("node")
        .arg(Path::new(NODE_DIR).join("page_check.mjs"))
        .args([url.as_str(), "5", "2", shots])
        .env("CHROMIUM", &browser)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "the page check failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let page: Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("page.json")).unwrap()).unwrap();
    let (a, b) = (
        png_rgba(&dir.path().join("page-1.png")),
        png_rgba(&dir.path().join("page-2.png")),
    );
    let (hits, area) = tissue_pixels(&b, &page["scene"]);
    assert!(
        hits * 50 > area,
        "the 3D view shows {hits} tissue-coloured pixels of {area}: {page}"
    );
    // the plot moved between the two screenshots
    let bx = &page["plot"];
    let (x0, y0, bw, bh) = (
        f(&bx["x"]) as u32,
        f(&bx["y"]) as u32,
        f(&bx["width"]) as u32,
        f(&bx["height"]) as u32,
    );
    let mut changed = 0;
    for y in y0..y0 + bh {
        for x in x0..x0 + bw {
            let i = 4 * (y * a.1 + x) as usize;
            changed += (a.0[i..i + 3] != b.0[i..i + 3]) as usize;
        }
    }
    assert!(
        changed > 200,
        "the force plot did not move: {changed} pixels changed"
    );
    if let Ok(keep) = std::env::var("INCISE_VIEW_SCREENSHOT") {
        std::fs::copy(dir.path().join("page-2.png"), keep).unwrap();
    }
    let log = finish(run);
    assert_eq!(
        page["status"], "connected",
        "the page lost the server: {page}\n{log}"
    );
    assert!(
        page["state"]["surfaces"].as_u64().unwrap() > page["first"]["surfaces"].as_u64().unwrap(),
        "{page}"
    );
    // the server is down now: the same check fails
    let o = Command::new("node")
        .arg(Path::new(NODE_DIR).join("page_check.mjs"))
        .args([url.as_str(), "1", "1", shots])
        .env("CHROMIUM", &browser)
        .output()
        .unwrap();
    assert!(
        !o.status.success(),
        "the page check passed with the server down"
    );
}
