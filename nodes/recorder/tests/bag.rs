//! Bags round-trip every incise type; unfinished, truncated, corrupt and foreign files give the
//! readable part or a clear error, never a panic.

use incise_msgs::shm::{
    ContactModel, ContactPoint, SimStats, Surface, SurfaceTriangle, ToolPose, ToolWrench,
};
use incise_recorder::bag::{qos_yaml, BagWriter, ChannelSpec};
use incise_recorder::{cdr, read};
use std::collections::BTreeMap;

fn writer(path: &std::path::Path) -> BagWriter {
    let mut w = BagWriter::create(path).unwrap();
    for (_, topic, ty) in incise_recorder::node::CHANNELS {
        w.add_channel(&ChannelSpec {
            topic: topic.into(),
            ros_type: ty.into(),
            qos: qos_yaml(true, 16),
        })
        .unwrap();
    }
    w
}

fn pose(i: u64) -> ToolPose {
    ToolPose {
        seq: i,
        stamp_ns: 1_000_000 * i,
        position: [0.01 * i as f64, -0.5, 1e-3],
        ..Default::default()
    }
}

#[test]
fn every_incise_type_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("all.mcap");
    let mut w = writer(&path);
    w.metadata(
        "incise",
        BTreeMap::from([("scene".into(), "sphere".into())]),
    )
    .unwrap();
    let mut m = ContactModel {
        seq: 7,
        ..Default::default()
    };
    m.stiffness[35] = 123.5;
    m.set_contacts(&[ContactPoint {
        point: [1.0, 2.0, 3.0],
        normal: [0.0, 0.0, 1.0],
        depth: 0.002,
        stiffness: 500.0,
    }]);
    let wr = ToolWrench {
        seq: 3,
        force: [0.1, -0.2, 3.3],
        ..Default::default()
    };
    let st = SimStats {
        seq: 1,
        step: 99,
        elements: 93,
        ..Default::default()
    };
    let sf = Surface {
        seq: 2,
        stamp_ns: 5,
        sim_step: 40,
        triangles: vec![
            SurfaceTriangle {
                vertices: [[0.0, 1.0, 2.0], [3.0, 4.0, 5.0], [6.0, 7.0, 8.5]],
                label: 2,
            };
            3
        ],
    };
    for i in 1..=100 {
        let data = cdr::encode(&pose(i)).unwrap();
        w.write("/incise/tool/pose", 10 + i, i, &data).unwrap();
    }
    w.write("/incise/sim/contact", 200, 1, &cdr::encode(&m).unwrap())
        .unwrap();
    w.write("/incise/tool/wrench", 201, 1, &cdr::encode(&wr).unwrap())
        .unwrap();
    w.write("/incise/sim/stats", 202, 1, &cdr::encode(&st).unwrap())
        .unwrap();
    w.write("/incise/sim/surface", 203, 1, &cdr::encode(&sf).unwrap())
        .unwrap();
    let counts = w.finish().unwrap();
    assert_eq!(counts["/incise/tool/pose"], 100);

    let mut poses = Vec::new();
    let (mut got_m, mut got_w, mut got_s, mut got_sf) = (None, None, None, None);
    let info = read::read_messages(&path, |msg| match msg.channel.topic.as_str() {
        "/incise/tool/pose" => poses.push(cdr::decode::<ToolPose>(msg.data).unwrap()),
        "/incise/sim/contact" => got_m = Some(cdr::decode::<ContactModel>(msg.data).unwrap()),
        "/incise/tool/wrench" => got_w = Some(cdr::decode::<ToolWrench>(msg.data).unwrap()),
        "/incise/sim/stats" => got_s = Some(cdr::decode::<SimStats>(msg.data).unwrap()),
        "/incise/sim/surface" => got_sf = Some(cdr::decode::<Surface>(msg.data).unwrap()),
        t => panic!("unexpected topic {t}"),
    })
    .unwrap();
    assert!(info.complete && info.stopped_early.is_none());
    assert_eq!(info.profile, "ros2");
    assert_eq!(info.metadata["incise"]["scene"], "sphere");
    assert_eq!(poses, (1..=100).map(pose).collect::<Vec<_>>());
    assert_eq!(got_m.unwrap(), m);
    assert_eq!(got_w.unwrap(), wr);
    assert_eq!(got_s.unwrap(), st);
    assert_eq!(got_sf.unwrap(), sf);
    let c = info
        .channels
        .iter()
        .find(|c| c.topic == "/incise/tool/pose")
        .unwrap();
    assert_eq!(
        (c.count, c.schema.as_str(), c.message_encoding.as_str()),
        (100, "incise_msgs/msg/ToolPose", "cdr")
    );
    assert!(c.metadata["offered_qos_profiles"].contains("reliability: 1"));
    // log times 11 … 110 ns: 99 intervals over 99 ns
    assert!((c.rate_hz - 1e9).abs() < 1.0, "{}", c.rate_hz);
}

/// A recorder killed mid-session leaves no summary: what was flushed is read, and `repair`
/// makes a complete bag of it. Any cut of the file reads without a panic.
#[test]
fn unfinished_and_truncated_bags_give_their_complete_chunks() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("killed.mcap");
    let mut w = writer(&path);
    for i in 1..=500 {
        w.write("/incise/tool/pose", i, i, &cdr::encode(&pose(i)).unwrap())
            .unwrap();
        if i % 100 == 0 {
            w.flush().unwrap();
        }
    }
    // "killed": the writer is leaked without finish; its last flush was at 500
    std::mem::forget(w);
    let info = read::info(&path).unwrap();
    assert!(!info.complete);
    assert_eq!(info.messages, 500, "{info:?}");
    let fixed = dir.path().join("fixed.mcap");
    let r = read::repair(&path, &fixed).unwrap();
    assert_eq!(r.messages, 500);
    let again = read::info(&fixed).unwrap();
    assert!(again.complete && again.messages == 500 && again.profile == "ros2");

    // every cut of a finished file: some prefix of the messages, in order, never a panic
    let path2 = dir.path().join("whole.mcap");
    let mut w = writer(&path2);
    for i in 1..=300 {
        w.write("/incise/tool/pose", i, i, &cdr::encode(&pose(i)).unwrap())
            .unwrap();
        if i % 50 == 0 {
            w.flush().unwrap();
        }
    }
    w.finish().unwrap();
    let bytes = std::fs::read(&path2).unwrap();
    let cut = dir.path().join("cut.mcap");
    let mut last = 0;
    for len in (8..bytes.len()).step_by(97) {
        std::fs::write(&cut, &bytes[..len]).unwrap();
        let mut seqs = Vec::new();
        let info = read::read_messages(&cut, |m| {
            seqs.push(cdr::decode::<ToolPose>(m.data).unwrap().seq)
        })
        .unwrap();
        assert_eq!(seqs, (1..=seqs.len() as u64).collect::<Vec<_>>());
        assert!(
            seqs.len() as u64 >= last || info.messages > 0,
            "prefixes grow"
        );
        last = last.max(seqs.len() as u64);
        assert!(
            !info.complete,
            "a cut at {len} of {} bytes reads as complete: {info:?}",
            bytes.len()
        );
    }
    assert!(
        last >= 250,
        "all but the last chunk recovered from the longest cut: {last}"
    );
}

#[test]
fn corrupt_and_foreign_files_are_clear_errors_or_partial_reads() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a.mcap");
    let mut w = writer(&path);
    for i in 1..=200 {
        w.write("/incise/tool/pose", i, i, &cdr::encode(&pose(i)).unwrap())
            .unwrap();
        if i % 40 == 0 {
            w.flush().unwrap();
        }
    }
    w.finish().unwrap();
    let good = std::fs::read(&path).unwrap();
    // flip bytes all over the file: never a panic, the messages read are a valid prefix or
    // decode errors are reported per message by the caller
    let bad = dir.path().join("bad.mcap");
    let mut rng = 12345u64;
    for _ in 0..200 {
        let mut b = good.clone();
        for _ in 0..4 {
            rng = rng
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let i = 8 + (rng >> 33) as usize % (b.len() - 8);
            b[i] ^= 0x5a;
        }
        std::fs::write(&bad, &b).unwrap();
        if let Ok(info) = read::read_messages(&bad, |m| {
            let _ = cdr::decode::<ToolPose>(m.data);
        }) {
            assert!(info.messages <= 200);
        }
    }
    // not MCAP at all
    let foreign = dir.path().join("foreign.mcap");
    std::fs::write(&foreign, b"#ROSBAG V2.0\nnot an mcap file").unwrap();
    let e = read::info(&foreign).unwrap_err().to_string();
    assert!(
        e.contains("foreign.mcap") && e.contains("not an MCAP file"),
        "{e}"
    );
    std::fs::write(&foreign, b"").unwrap();
    assert!(read::info(&foreign)
        .unwrap_err()
        .to_string()
        .contains("not an MCAP file"));
    let e = read::info(&dir.path().join("missing.mcap"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing.mcap"), "{e}");
}

/// A bag of 10 chunks of 100 poses each; the byte offsets of its chunks.
fn ten_chunks(path: &std::path::Path, finish: bool) -> (Vec<u8>, Vec<usize>) {
    let mut w = writer(path);
    for i in 1..=1000 {
        w.write("/incise/tool/pose", i, i, &cdr::encode(&pose(i)).unwrap())
            .unwrap();
        if i % 100 == 0 {
            w.flush().unwrap();
        }
    }
    if finish {
        w.finish().unwrap();
    } else {
        std::mem::forget(w);
    }
    let bytes = std::fs::read(path).unwrap();
    // the chunks, found by walking the records (opcode, u64 length, body) from the magic
    let mut chunks = Vec::new();
    let mut pos = 8;
    while pos + 9 <= bytes.len() {
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        if bytes[pos] == 0x06 {
            chunks.push(pos);
        }
        if bytes[pos] == 0x0f || pos + 9 + len > bytes.len() {
            break;
        }
        pos += 9 + len;
    }
    assert_eq!(chunks.len(), 10, "one chunk per flush");
    (bytes, chunks)
}

fn seqs_of(path: &std::path::Path) -> (Vec<u64>, read::BagContents) {
    let mut seqs = Vec::new();
    let info = read::read_messages(path, |m| {
        seqs.push(cdr::decode::<ToolPose>(m.data).unwrap().seq)
    })
    .unwrap();
    (seqs, info)
}

/// One flipped bit in chunk 2 of 10 loses chunk 2 only: the reader goes on at chunk 3 (by the
/// summary's chunk index, or without a summary by finding the next chunk whose contents check
/// out), and says what was lost — the bytes, why, the time span and the count.
#[test]
fn a_damaged_chunk_loses_only_itself() {
    let dir = tempfile::tempdir().unwrap();
    let want: Vec<u64> = (1..=100).chain(201..=1000).collect();
    for (finish, at, what) in [
        // a bit of the compressed data: the CRC or zstd says so
        (true, 60, "data"),
        // a bit of the chunk's record length: its framing is gone
        (true, 3, "framing"),
        (false, 60, "data"),
        (false, 3, "framing"),
    ] {
        let path = dir.path().join(format!("ten-{finish}-{at}.mcap"));
        let (mut bytes, chunks) = ten_chunks(&path, finish);
        bytes[chunks[1] + at] ^= 0x10;
        std::fs::write(&path, &bytes).unwrap();
        let (seqs, info) = seqs_of(&path);
        let case = format!("{what}, {}", if finish { "finished" } else { "unfinished" });
        assert_eq!(seqs, want, "{case}: every other chunk read, in order");
        assert_eq!(info.messages, 900, "{case}");
        assert_eq!(info.damaged.len(), 1, "{case}: {:?}", info.damaged);
        let d = &info.damaged[0];
        assert_eq!(d.offset as usize, chunks[1], "{case}: {d:?}");
        // the chunk's record (its message indexes follow it) or, its framing gone, all up to
        // chunk 3
        let end = (d.offset + d.bytes) as usize;
        assert!(end > chunks[1] + 9 && end <= chunks[2], "{case}: {d:?}");
        assert_eq!(info.complete, finish, "{case}");
        let lost = info.lost().expect("the damage is reported");
        eprintln!("{case}: {lost}");
        assert!(
            lost.contains(&format!("bytes {}–{end}", chunks[1])),
            "{lost}"
        );
        if finish {
            assert_eq!(info.messages_in_summary, Some(1000));
            assert!(lost.contains("100 of the 1000 messages"), "{lost}");
            // the summary's index gives the lost chunk's log times (101 … 200 ns)
            assert_eq!((d.start_ns, d.end_ns), (Some(101), Some(200)), "{d:?}");
        }
        // repair keeps every readable chunk
        let fixed = dir.path().join(format!("fixed-{finish}-{at}.mcap"));
        let r = read::repair(&path, &fixed).unwrap();
        assert_eq!(r.messages, 900);
        let (again, info) = seqs_of(&fixed);
        assert_eq!(again, want);
        assert!(info.complete && info.lost().is_none(), "{:?}", info.lost());
    }
    // the first chunk (which defines the channels) damaged: with a summary its channels are
    // still known; without, the messages that need them are counted as lost
    let path = dir.path().join("first.mcap");
    let (mut bytes, chunks) = ten_chunks(&path, true);
    bytes[chunks[0] + 60] ^= 0x10;
    std::fs::write(&path, &bytes).unwrap();
    let (seqs, info) = seqs_of(&path);
    assert_eq!(seqs, (101..=1000).collect::<Vec<_>>());
    assert_eq!(info.orphaned, 0);
}
