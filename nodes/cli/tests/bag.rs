//! Sessions as MCAP bags: recorded counts equal published counts, independent readers open
//! them and incise opens theirs, a killed recorder loses at most the last second, lockstep
//! replay reproduces every bag in bags/ bit for bit and reports the first difference otherwise.

mod common;

use common::Nodes;
use incise_msgs::shm::{ContactModel, SimStats, ToolPose, ToolWrench};
use incise_recorder::{cdr, read};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

fn incise(args: &[&str], domain: &str) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_incise"))
        .args(args)
        .env(incise_msgs::bus::DOMAIN_VAR, domain)
        .output()
        .unwrap()
}

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").join(p)
}

/// The `seq` of every message on `topic`, in file order.
fn seqs<T: serde::de::DeserializeOwned>(bag: &Path, topic: &str, seq: fn(&T) -> u64) -> Vec<u64> {
    let mut out = Vec::new();
    read::read_messages(bag, |m| {
        if m.channel.topic == topic {
            out.push(seq(&cdr::decode::<T>(m.data).unwrap()));
        }
    })
    .unwrap();
    out
}

fn assert_all_from_one(name: &str, s: &[u64]) {
    assert!(!s.is_empty(), "{name}: nothing recorded");
    let want: Vec<u64> = (1..=s.len() as u64).collect();
    if s != want.as_slice() {
        let gap = s.iter().zip(&want).find(|(a, b)| a != b);
        panic!(
            "{name}: {} recorded, not 1…{}: first mismatch {gap:?}",
            s.len(),
            s.last().unwrap()
        );
    }
}

/// A 60 s session at 1 kHz through `incise run --record`: every message each node published is
/// in the bag (each publisher numbers its messages from 1; the recorder starts first and stops
/// last, so the bag must hold 1…N without a gap on every channel).
#[test]
fn a_60_s_session_records_every_published_message() {
    let dir = tempfile::tempdir().unwrap();
    let bag = dir.path().join("session.mcap");
    // the liver press graph (bags/press.toml): the lighter fem, as this test shares 2 cores with
    // the lockstep re-simulations of every bag in this binary; the recorder's buffers hold 1 s
    let graph = repo("bags/press.toml");
    let out = incise(
        &[
            "run",
            graph.to_str().unwrap(),
            "--duration",
            "60",
            "--record",
            bag.to_str().unwrap(),
            "--json",
        ],
        &format!("bag60-{}", std::process::id()),
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let run: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let poses = seqs::<ToolPose>(&bag, "/incise/tool/pose", |p| p.seq);
    let wrenches = seqs::<ToolWrench>(&bag, "/incise/tool/wrench", |w| w.seq);
    let models = seqs::<ContactModel>(&bag, "/incise/sim/contact", |m| m.seq);
    let stats = seqs::<SimStats>(&bag, "/incise/sim/stats", |s| s.seq);
    eprintln!(
        "60 s: {} poses, {} forces, {} contact models, {} stats recorded; run saw {}",
        poses.len(),
        wrenches.len(),
        models.len(),
        stats.len(),
        run
    );
    assert_all_from_one("poses", &poses);
    assert_all_from_one("forces", &wrenches);
    assert_all_from_one("contact models", &models);
    assert_all_from_one("fem stats", &stats);
    // the loop ran the minute at (up to) 1 kHz; a loaded 2-core box misses some periods, which
    // is the loop's business, not the recorder's: what was published is all there (above)
    assert!(
        wrenches.len() > 30_000,
        "1 kHz for 60 s: {}",
        wrenches.len()
    );
    assert!(wrenches.len() as u64 >= run["haptic_ticks"].as_u64().unwrap());
    let info = read::info(&bag).unwrap();
    assert!(info.complete && info.profile == "ros2", "{info:?}");
    assert!(info.metadata["incise"].contains_key("scene_toml"));
}

#[test]
fn independent_readers_open_our_bags_and_we_open_theirs() {
    if !common::python_has("mcap, mcap_ros2, rosbags") {
        common::skip(
            "independent_readers_open_our_bags_and_we_open_theirs",
            "PyPI mcap, mcap-ros2-support and rosbags are not installed (tests/run.sh installs them)",
        );
        return;
    }
    let script = repo("tests/interop/mcap_check.py");
    for name in ["press", "cut"] {
        let bag = repo(&format!("bags/{name}.mcap"));
        let r = common::python_json(script.to_str().unwrap(), &["read", bag.to_str().unwrap()]);
        let ours = read::info(&bag).unwrap();
        for c in &ours.channels {
            assert_eq!(
                r["mcap"][&c.topic], c.count,
                "{name}: mcap-ros2-support decoded {r}"
            );
            assert_eq!(
                r["rosbags"][&c.topic], c.count,
                "{name}: rosbags decoded {r}"
            );
        }
        assert_eq!(r["profile"], "ros2");
        let first = &r["first"];
        assert_eq!(first["/incise/tool/pose"]["seq"], 1);
        assert_eq!(first["/incise/sim/contact"]["contacts"], 64);
        assert_eq!(first["/incise/sim/contact"]["stiffness"], 36);
        assert_eq!(first["/incise/sim/surface"]["vertices"], 9);
    }
    // an MCAP written by mcap-ros2-support: incise reads and decodes it
    let dir = tempfile::tempdir().unwrap();
    let theirs = dir.path().join("theirs.mcap");
    common::python_json(
        script.to_str().unwrap(),
        &["write", theirs.to_str().unwrap()],
    );
    let mut xs = Vec::new();
    let info = read::read_messages(&theirs, |m| {
        let p: incise_msgs::ros::PoseStamped = cdr::decode(m.data).unwrap();
        assert_eq!(p.header.frame_id, "world");
        xs.push(p.pose.position.x);
    })
    .unwrap();
    assert_eq!(info.channels[0].schema, "geometry_msgs/msg/PoseStamped");
    assert_eq!(xs.len(), 50);
    assert!(xs
        .iter()
        .enumerate()
        .all(|(i, x)| (x - 0.01 * i as f64).abs() < 1e-12));
    // a rosbag2 folder written by rosbags (metadata.yaml + MCAP): incise reads the folder
    let folder = dir.path().join("rosbags_bag");
    common::python_json(
        script.to_str().unwrap(),
        &["write-rosbags", folder.to_str().unwrap()],
    );
    let mut fx = Vec::new();
    let info = read::read_messages(&folder, |m| {
        let w: incise_msgs::ros::WrenchStamped = cdr::decode(m.data).unwrap();
        fx.push(w.wrench.force.x);
    })
    .unwrap();
    assert_eq!(info.channels[0].schema, "geometry_msgs/msg/WrenchStamped");
    assert_eq!(fx.len(), 30);
    assert!(fx
        .iter()
        .enumerate()
        .all(|(i, x)| (x - 0.1 * i as f64).abs() < 1e-12));
    let out = incise(
        &["bag", "info", theirs.to_str().unwrap(), "--json"],
        "bag-info",
    );
    assert!(out.status.success());
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(j["channels"][0]["topic"], "/device/pose");
    assert_eq!(j["channels"][0]["count"], 50);
}

/// kill -9 the recorder mid-session: what it flushed (all but the last second at most) is read
/// back, and `incise bag repair` makes a complete bag of it.
#[test]
fn a_killed_recorder_loses_at_most_the_last_second() {
    let dir = tempfile::tempdir().unwrap();
    let bag = dir.path().join("killed.mcap");
    let mut nodes = Nodes::new("bag-kill");
    let rec = nodes.spawn(&["record", "-o", bag.to_str().unwrap()]);
    while !bag.exists() {
        std::thread::sleep(Duration::from_millis(10));
    }
    nodes.spawn(&["haptic"]);
    nodes.spawn(&["devsim"]);
    std::thread::sleep(Duration::from_secs(4));
    let mut recorder = nodes.children.remove(rec);
    recorder.kill().unwrap(); // SIGKILL
    let _ = recorder.wait();
    nodes.stop();
    let info = read::info(&bag).unwrap();
    assert!(!info.complete, "no summary after kill -9");
    let poses = seqs::<ToolPose>(&bag, "/incise/tool/pose", |p| p.seq);
    let forces = seqs::<ToolWrench>(&bag, "/incise/tool/wrench", |w| w.seq);
    eprintln!(
        "killed after ~4 s: {} poses, {} forces readable",
        poses.len(),
        forces.len()
    );
    assert_all_from_one("poses", &poses);
    assert_all_from_one("forces", &forces);
    // ~4 s of 1 kHz forces went out; at most the last second (plus start-up) may be lost
    assert!(forces.len() > 2_000, "{} forces", forces.len());
    let fixed = dir.path().join("fixed.mcap");
    let out = incise(
        &[
            "bag",
            "repair",
            bag.to_str().unwrap(),
            "-o",
            fixed.to_str().unwrap(),
        ],
        "bag-repair",
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let again = read::info(&fixed).unwrap();
    assert!(again.complete);
    assert_eq!(again.messages, info.messages);
    // the text report says the original is unfinished
    let out = incise(&["bag", "info", bag.to_str().unwrap()], "bag-info");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("unfinished") && text.contains("bag repair"),
        "{text}"
    );
}

/// Every bag in bags/ re-simulates bit for bit: the haptic loop's forces and the fem's contact
/// models. A bag with one force altered fails, naming that force.
#[test]
fn lockstep_replay_reproduces_every_bag_and_finds_a_changed_force() {
    let mut n = 0;
    for entry in std::fs::read_dir(repo("bags")).unwrap() {
        let bag = entry.unwrap().path();
        if bag.extension().is_none_or(|e| e != "mcap") {
            continue;
        }
        n += 1;
        let out = incise(
            &["replay", "--lockstep", "--json", bag.to_str().unwrap()],
            "lockstep",
        );
        let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|_| {
            panic!(
                "{}: {}",
                bag.display(),
                String::from_utf8_lossy(&out.stderr)
            )
        });
        eprintln!(
            "{}: {} forces, fem {}",
            bag.display(),
            r["forces_compared"],
            r["fem"]
        );
        assert!(
            out.status.success() && r["identical"] == true,
            "{}: {r}",
            bag.display()
        );
        assert_eq!(r["forces_compared"], r["forces_recorded"]);
        assert_eq!(r["fem"]["identical"], true, "{r}");
        // the nodes are rebuilt from the typed configurations a recording keeps, or from the
        // argv of a recording made before them (the bags here predate them: both work)
        let meta = &read::info(&bag).unwrap().metadata["incise"];
        let (haptic, fem) = if meta.contains_key("haptic_config") {
            ("haptic_config", "fem_config")
        } else {
            ("haptic_args", "fem_args")
        };
        assert_eq!(r["configured_from"], haptic, "{}: {r}", bag.display());
        assert_eq!(r["fem"]["configured_from"], fem, "{}: {r}", bag.display());
        let models = seqs::<ContactModel>(&bag, "/incise/sim/contact", |m| m.seq).len();
        // every contact model, one per tool per step
        assert_eq!(r["fem"]["models_compared"], models as u64);
    }
    assert!(n >= 2, "bags/ holds the press and the cut");

    // the press with force 1000 nudged by one bit
    let dir = tempfile::tempdir().unwrap();
    let src = repo("bags/press.mcap");
    let bad = dir.path().join("altered.mcap");
    let info = read::info(&src).unwrap();
    let mut w = incise_recorder::BagWriter::create(&bad).unwrap();
    for c in &info.channels {
        w.add_channel(&incise_recorder::ChannelSpec {
            topic: c.topic.clone(),
            ros_type: c.schema.clone(),
            qos: c.metadata["offered_qos_profiles"].clone(),
        })
        .unwrap();
    }
    let mut meta = info.metadata["incise"].clone();
    meta.insert("altered".into(), "force 1000".into());
    w.metadata("incise", meta).unwrap();
    let mut msgs = Vec::new();
    read::read_messages(&src, |m| {
        msgs.push((
            m.channel.topic.clone(),
            m.log_ns,
            m.publish_ns,
            m.data.to_vec(),
        ))
    })
    .unwrap();
    for (topic, log, publish, mut data) in msgs {
        if topic == "/incise/tool/wrench" {
            let mut f: ToolWrench = cdr::decode(&data).unwrap();
            if f.seq == 1000 {
                f.force[2] = f64::from_bits(f.force[2].to_bits() ^ 1);
                data = cdr::encode(&f).unwrap();
            }
        }
        w.write(&topic, log, publish, &data).unwrap();
    }
    w.finish().unwrap();
    let out = incise(
        &["replay", "--lockstep", "--json", bad.to_str().unwrap()],
        "lockstep",
    );
    assert!(!out.status.success());
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["identical"], false);
    assert_eq!(r["first_difference"]["seq"], 1000, "{r}");
    assert_eq!(r["first_difference"]["field"], "force");
    assert!(String::from_utf8_lossy(&out.stderr).contains("differs from the recording"));
}

#[test]
fn bad_bags_and_bad_replay_arguments_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"not an mcap").unwrap();
    for args in [
        vec!["bag", "info", junk.to_str().unwrap()],
        vec!["replay", junk.to_str().unwrap()],
        vec!["replay", "--lockstep", junk.to_str().unwrap()],
    ] {
        let out = incise(&args, "bag-bad");
        let e = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && e.contains("junk.mcap") && e.contains("not an MCAP file"),
            "{args:?}: {e}"
        );
    }
    let press = repo("bags/press.mcap");
    let out = incise(
        &["replay", "--rate", "0", press.to_str().unwrap()],
        "bag-bad",
    );
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        e.contains("--rate") && e.contains("'0'") && e.contains("0.01 to 100"),
        "{e}"
    );
    let out = incise(
        &["replay", "--start", "1000", press.to_str().unwrap()],
        "bag-bad",
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("--start 1000"));
}

/// `incise replay` plays the recorded poses back with their timing: a haptic loop listening
/// receives them at the recorded rate, scaled by --rate.
#[test]
fn replay_sends_the_recorded_poses_with_their_timing() {
    let nodes = Nodes::new("bag-replay");
    let bus = nodes.bus();
    let sub = bus
        .recording_subscriber(incise_msgs::shm::topic::TOOL_POSE)
        .unwrap();
    let press = repo("bags/press.mcap");
    let recorded = seqs::<ToolPose>(&press, "/incise/tool/pose", |p| p.seq).len();
    let t = std::time::Instant::now();
    let mut child = Command::new(env!("CARGO_BIN_EXE_incise"))
        .args(["replay", "--rate", "2", "--json", press.to_str().unwrap()])
        .env(incise_msgs::bus::DOMAIN_VAR, &nodes.domain)
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut got = Vec::new();
    while child.try_wait().unwrap().is_none() {
        while let Ok(Some(s)) = sub.receive() {
            got.push(*s.payload());
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    while let Ok(Some(s)) = sub.receive() {
        got.push(*s.payload());
    }
    let took = t.elapsed().as_secs_f64();
    assert_eq!(got.len(), recorded, "every recorded pose replayed");
    // the press lasted ~2.9 s; at --rate 2, ~1.45 s (plus start-up)
    assert!((1.3..2.5).contains(&took), "took {took} s");
    let span = (got.last().unwrap().stamp_ns - got[0].stamp_ns) as f64 * 1e-9;
    assert!((1.3..1.6).contains(&span), "poses spread over {span} s");
}

/// Issue 12, item 1: `incise bag repair X -o X` (or through a link to X) destroyed X. It is
/// refused now, X untouched; a repair to another file is written whole (no temporary left).
#[test]
fn repair_never_destroys_its_input() {
    let dir = tempfile::tempdir().unwrap();
    let x = dir.path().join("x.mcap");
    std::fs::copy(repo("bags/press.mcap"), &x).unwrap();
    let before = std::fs::read(&x).unwrap();
    let link = dir.path().join("link.mcap");
    std::os::unix::fs::symlink(&x, &link).unwrap();
    for out in [&x, &link] {
        let o = incise(
            &[
                "bag",
                "repair",
                x.to_str().unwrap(),
                "-o",
                out.to_str().unwrap(),
            ],
            "repair",
        );
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{}: {err}", out.display());
        assert!(err.contains("itself") && err.contains("x.mcap"), "{err}");
        assert_eq!(std::fs::read(&x).unwrap(), before, "the input is untouched");
    }
    let y = dir.path().join("y.mcap");
    let o = incise(
        &[
            "bag",
            "repair",
            x.to_str().unwrap(),
            "-o",
            y.to_str().unwrap(),
        ],
        "repair",
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        read::info(&y).unwrap().messages,
        read::info(&x).unwrap().messages
    );
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".part-"))
        .collect();
    assert!(left.is_empty(), "temporaries left: {left:?}");
}

/// The byte offsets of a bag's chunks (walking its records from the magic).
fn chunk_offsets(bytes: &[u8]) -> Vec<usize> {
    let mut chunks = Vec::new();
    let mut pos = 8;
    while pos + 9 <= bytes.len() {
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        match bytes[pos] {
            0x06 => chunks.push(pos),
            0x0f => break,
            _ => {}
        }
        pos += 9 + len;
    }
    chunks
}

/// One flipped bit in a chunk of a recorded session: `bag info` names the damage and what was
/// lost, `bag repair` keeps every other chunk, and lockstep refuses the damaged bag unless told
/// `--allow-partial` (the last chunk damaged: what comes before it re-runs bit for bit).
#[test]
fn a_damaged_bag_is_named_and_lockstep_needs_allow_partial() {
    let dir = tempfile::tempdir().unwrap();
    let src = repo("bags/press.mcap");
    let whole = read::info(&src).unwrap();
    let bytes = std::fs::read(&src).unwrap();
    let chunks = chunk_offsets(&bytes);
    assert!(chunks.len() >= 5, "{chunks:?}");
    for (which, at) in [("second", chunks[1]), ("last", *chunks.last().unwrap())] {
        let bad = dir.path().join(format!("{which}.mcap"));
        // a bit in the middle of the chunk's compressed records (after its 9-byte record head
        // and 44-byte chunk header)
        let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        let mut b = bytes.clone();
        b[at + 9 + 44 + (len - 44) / 2] ^= 0x04;
        std::fs::write(&bad, &b).unwrap();
        let info = read::info(&bad).unwrap();
        assert_eq!(info.damaged.len(), 1, "{which}: {:?}", info.damaged);
        assert!(info.messages < whole.messages && info.messages > whole.messages / 2);
        let out = incise(&["bag", "info", bad.to_str().unwrap()], "bag-damaged");
        let text = String::from_utf8_lossy(&out.stdout);
        let lost = whole.messages - info.messages;
        assert!(
            out.status.success()
                && text.contains("damaged")
                && text.contains(&format!("bytes {at}–"))
                && text.contains(&format!("{lost} of the {} messages", whole.messages)),
            "{which}: {text}"
        );
        let fixed = dir.path().join(format!("{which}-fixed.mcap"));
        let out = incise(
            &[
                "bag",
                "repair",
                bad.to_str().unwrap(),
                "-o",
                fixed.to_str().unwrap(),
            ],
            "bag-damaged",
        );
        let e = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success() && e.contains("not rewritten"), "{e}");
        assert_eq!(read::info(&fixed).unwrap().messages, info.messages);
        // lockstep: refused, naming the damage and the flag
        let out = incise(
            &["replay", "--lockstep", bad.to_str().unwrap()],
            "bag-damaged",
        );
        let e = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success()
                && e.contains(&format!("{which}.mcap: the bag is damaged"))
                && e.contains("--allow-partial"),
            "{which}: {e}"
        );
        let out = incise(
            &[
                "replay",
                "--lockstep",
                "--allow-partial",
                "--json",
                bad.to_str().unwrap(),
            ],
            "bag-damaged",
        );
        let r: serde_json::Value = serde_json::from_slice(&out.stdout)
            .unwrap_or_else(|_| panic!("{}", String::from_utf8_lossy(&out.stderr)));
        assert!(r["partial"].as_str().unwrap().contains("unreadable"), "{r}");
        if which == "last" {
            assert!(out.status.success() && r["identical"] == true, "{r}");
            assert!(r["forces_compared"].as_u64().unwrap() > 1000, "{r}");
        }
    }
}

/// The shipped bags as Foxglove and RViz users open them: mcap-ros2-support (the bag's own
/// schemas) and rosbags (its own ROS 2 Humble types) decode every viewer channel, the tf tree
/// joins `world` to every tool's frame, header stamps are ROS time, increase, and sit beside
/// their log times, and the counts are those of the incise messages they came from.
#[test]
fn shipped_bags_show_in_foxglove_and_rviz() {
    if !common::python_has("mcap, mcap_ros2, rosbags") {
        common::skip(
            "shipped_bags_show_in_foxglove_and_rviz",
            "PyPI mcap, mcap-ros2-support and rosbags are not installed (tests/run.sh installs them)",
        );
        return;
    }
    let script = repo("tests/interop/mcap_check.py");
    for name in ["press", "cut", "bimanual", "brain-cut"] {
        let bag = repo(&format!("bags/{name}.mcap"));
        let r = common::python_json(script.to_str().unwrap(), &["viz", bag.to_str().unwrap()]);
        let ours = read::info(&bag).unwrap();
        let count = |t: &str| ours.channels.iter().find(|c| c.topic == t).map(|c| c.count);
        let poses: Vec<ToolPose> = {
            let mut v = Vec::new();
            read::read_messages(&bag, |m| {
                if m.channel.topic == "/incise/tool/pose" {
                    v.push(cdr::decode::<ToolPose>(m.data).unwrap());
                }
            })
            .unwrap();
            v
        };
        let mut ids: Vec<u32> = poses.iter().map(|p| p.tool_id).collect();
        ids.sort_unstable();
        ids.dedup();
        assert_eq!(
            r["mcap"]["/tf"].as_u64(),
            count("/incise/tool/pose"),
            "{name}: {r}"
        );
        for topic in r["mcap"].as_object().unwrap().keys() {
            assert_eq!(r["mcap"][topic], r["rosbags"][topic], "{name} {topic}: {r}");
            assert_eq!(r["mcap"][topic].as_u64(), count(topic), "{name} {topic}");
            assert_eq!(
                r["monotonic"][topic], true,
                "{name} {topic}: stamps go back"
            );
            let lag = r["max_stamp_lag_ns"][topic].as_f64().unwrap();
            assert!(
                lag < 1e9,
                "{name} {topic}: a stamp {lag} ns from its log time"
            );
        }
        // ROS time (the wall clock), not CLOCK_MONOTONIC: after 2020
        assert!(
            r["min_stamp_ns"].as_f64().unwrap() > 1.577e18,
            "{name}: {}",
            r["min_stamp_ns"]
        );
        let edges = r["edges"].as_array().unwrap();
        for id in &ids {
            let child = format!("incise_tool_{id}");
            assert!(
                edges.iter().any(|e| e[0] == "world" && e[1] == child),
                "{name}: no world → {child} in {edges:?}"
            );
            // each tool's force, in the world frame
            assert!(
                r["mcap"][format!("/incise/tool_{id}/wrench")]
                    .as_u64()
                    .unwrap()
                    > 0
            );
        }
        assert!(
            edges.iter().all(|e| e[0] == "world"),
            "{name}: a frame not under world: {edges:?}"
        );
        assert_eq!(r["wrench_frames"], serde_json::json!(["world"]));
        let surface = &r["markers"]["/incise/viz/surface"];
        assert_eq!(
            surface["types"],
            serde_json::json!([11]),
            "{name}: a TRIANGLE_LIST"
        );
        assert!(
            surface["points"].as_u64().unwrap() > 3000,
            "{name}: {surface}"
        );
        // each tool's shapes in its frame (in the order the tools' first poses came: either
        // device may be first in a live recording)
        let tool_frames: Vec<String> = ids.iter().map(|i| format!("incise_tool_{i}")).collect();
        let mut frames: Vec<String> = r["markers"]["/incise/viz/tool"]["frames"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| f.as_str().unwrap().to_string())
            .collect();
        frames.sort();
        assert_eq!(frames, tool_frames, "{name}");
        assert_eq!(r["metadata"]["rosbag2"]["ROS_DISTRO"], "humble");
    }
}

/// `incise bag upgrade`: a bag without the viewer channels (one of ours, stripped of them) gains
/// them, its incise messages copied bit for bit (topic, sequence, log and publish times, bytes);
/// an upgraded bag is refused, and so is an output that is the input.
#[test]
fn bag_upgrade_adds_the_viewer_channels_and_changes_nothing_else() {
    let dir = tempfile::tempdir().unwrap();
    let old = dir.path().join("old.mcap");
    let shipped = repo("bags/press.mcap");
    let incise_topics = [
        "/incise/tool/pose",
        "/incise/tool/wrench",
        "/incise/sim/contact",
        "/incise/sim/stats",
        "/incise/sim/surface",
    ];
    type Copied = (String, u32, u64, u64, Vec<u8>);
    let mut before: Vec<Copied> = Vec::new();
    {
        let info = read::info(&shipped).unwrap();
        let mut w = incise_recorder::BagWriter::create_as(
            &old,
            "ros2",
            "incise (before the viewer channels)",
        )
        .unwrap();
        w.metadata("incise", info.metadata["incise"].clone())
            .unwrap();
        read::read_messages(&shipped, |m| {
            let c = m.channel;
            if !incise_topics.contains(&c.topic.as_str()) {
                return;
            }
            w.copy(m).unwrap();
            before.push((
                c.topic.clone(),
                m.sequence,
                m.log_ns,
                m.publish_ns,
                m.data.to_vec(),
            ));
        })
        .unwrap();
        w.finish().unwrap();
    }
    let new = dir.path().join("new.mcap");
    let out = incise(
        &[
            "bag",
            "upgrade",
            old.to_str().unwrap(),
            "-o",
            new.to_str().unwrap(),
        ],
        "bag-upgrade",
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut after: Vec<Copied> = Vec::new();
    let mut derived = std::collections::BTreeMap::<String, u64>::new();
    let info = read::read_messages(&new, |m| {
        if incise_topics.contains(&m.channel.topic.as_str()) {
            after.push((
                m.channel.topic.clone(),
                m.sequence,
                m.log_ns,
                m.publish_ns,
                m.data.to_vec(),
            ));
        } else {
            *derived.entry(m.channel.topic.clone()).or_default() += 1;
        }
    })
    .unwrap();
    assert!(
        before == after,
        "the incise messages changed in the upgrade"
    );
    let poses = before.iter().filter(|c| c.0 == "/incise/tool/pose").count() as u64;
    let wrenches = before
        .iter()
        .filter(|c| c.0 == "/incise/tool/wrench")
        .count() as u64;
    assert_eq!(derived["/tf"], poses);
    assert_eq!(derived["/incise/tool_0/wrench"], wrenches);
    assert!(derived["/incise/viz/surface"] >= 1 && derived["/incise/viz/tool"] >= 1);
    // the scene's tool from the bag's own metadata: the liver's probe, a sphere
    assert_eq!(info.metadata["rosbag2"]["ROS_DISTRO"], "humble");
    assert_eq!(info.metadata["incise"]["scene"], "liver");
    // upgrading it again: nothing to do, said so; no output written
    let again = dir.path().join("again.mcap");
    let out = incise(
        &[
            "bag",
            "upgrade",
            new.to_str().unwrap(),
            "-o",
            again.to_str().unwrap(),
        ],
        "bag-upgrade",
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("`/tf` already"),
        "{err}"
    );
    assert!(!again.exists());
    let out = incise(
        &[
            "bag",
            "upgrade",
            old.to_str().unwrap(),
            "-o",
            old.to_str().unwrap(),
        ],
        "bag-upgrade",
    );
    assert!(!out.status.success());
    assert_eq!(
        read::info(&old).unwrap().messages,
        before.len() as u64,
        "the input was damaged"
    );
}
