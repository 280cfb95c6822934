//! The recorder node on a real bus (iceoryx2 shared memory): a 1 kHz pose stream beside more
//! surface bytes than it can compress loses no pose.

use incise_msgs::bus::{publish, publish_surface, Bus};
use incise_msgs::shm::{monotonic_ns, topic, Surface, SurfaceHeader, SurfaceTriangle, ToolPose};
use incise_recorder::node::{Recorder, RecorderConfig};
use incise_recorder::{cdr, read};
use std::time::{Duration, Instant};

const POSES: u64 = 3000;
/// 4 MB a surface, one every 5 ms: 800 MB/s, beyond what zstd compresses on one core.
const TRIANGLES: usize = 100_000;

fn triangle(seq: u64, i: usize) -> SurfaceTriangle {
    let x = (seq as usize * 7 + i) as f32 * 1e-6;
    SurfaceTriangle {
        vertices: [[x, 0.0, 0.01], [x, 0.001, 0.0], [0.002, x, 0.0]],
        label: (i % 3) as u32,
    }
}

/// Before the recorder wrote surfaces on a thread of its own, each one (encoded, compressed)
/// took longer than the next took to arrive, its drain never ended, and the poses queued behind
/// it overflowed their 1 s buffer: seconds of them were missing from the bag.
#[test]
fn a_flood_of_surfaces_costs_no_pose() {
    let domain = format!("rec-node-{}", std::process::id());
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("flood.mcap");
    let bus = Bus::in_domain("incise-test-recorder", &domain).unwrap();
    let cfg = RecorderConfig {
        output: path.clone(),
        viz: Some(Default::default()),
        ..Default::default()
    };
    let mut rec = Recorder::new(&bus, &cfg, None).unwrap();

    let (d, (tx, rx)) = (domain.clone(), std::sync::mpsc::channel());
    let publisher = std::thread::spawn(move || {
        let bus = Bus::in_domain("incise-test-flood", &d).unwrap();
        let poses = bus.publisher(topic::TOOL_POSE).unwrap();
        let surfaces = bus.surface_publisher(TRIANGLES).unwrap();
        let (t0, mut sent_surfaces) = (Instant::now(), 0u64);
        for seq in 1..=POSES {
            // at 1 kHz of wall time, as a device sends
            let due = t0 + Duration::from_micros(1000 * seq);
            while Instant::now() < due {
                std::thread::sleep(Duration::from_micros(100));
            }
            let p = ToolPose {
                seq,
                stamp_ns: monotonic_ns(),
                position: [seq as f64 * 1e-5, 0.0, 0.0],
                ..Default::default()
            };
            publish(&poses, p).unwrap();
            if seq % 5 == 0 {
                let h = SurfaceHeader {
                    seq: seq / 5,
                    stamp_ns: monotonic_ns(),
                    sim_step: seq / 5,
                    triangles: TRIANGLES as u32,
                    _pad: 0,
                };
                publish_surface(&surfaces, h, TRIANGLES, |i| triangle(h.seq, i)).unwrap();
                sent_surfaces += 1;
            }
        }
        tx.send(sent_surfaces).unwrap();
    });
    let sent_surfaces = loop {
        rec.step(None).unwrap();
        if let Ok(n) = rx.try_recv() {
            break n;
        }
        std::thread::sleep(Duration::from_millis(1));
    };
    rec.step(None).unwrap();
    publisher.join().unwrap();
    let summary = rec.finish().unwrap();

    let (mut poses, mut surfaces) = (Vec::new(), 0u64);
    read::read_messages(&path, |m| match m.channel.topic.as_str() {
        "/incise/tool/pose" => poses.push(cdr::decode::<ToolPose>(m.data).unwrap().seq),
        "/incise/sim/surface" => {
            let s: Surface = cdr::decode(m.data).unwrap();
            assert_eq!(s.triangles.len(), TRIANGLES);
            for i in [0, TRIANGLES / 2, TRIANGLES - 1] {
                assert_eq!(s.triangles[i], triangle(s.seq, i), "surface {}", s.seq);
            }
            surfaces += 1;
        }
        _ => {}
    })
    .unwrap();
    assert_eq!(
        poses,
        (1..=POSES).collect::<Vec<_>>(),
        "every pose, in order"
    );
    assert_eq!(summary.counts["/incise/tool/pose"], POSES);
    assert_eq!(summary.counts["/tf"], POSES, "a transform per pose");
    assert_eq!(summary.counts["/incise/sim/surface"], surfaces);
    assert!(surfaces > 0, "no surface recorded");
    // a surface is recorded, skipped (counted) or replaced on the bus by a newer one
    assert!(
        surfaces + summary.surfaces_skipped <= sent_surfaces,
        "{surfaces} recorded + {} skipped of {sent_surfaces} sent",
        summary.surfaces_skipped
    );
    eprintln!(
        "{surfaces} of {sent_surfaces} surfaces recorded, {} skipped",
        summary.surfaces_skipped
    );
}
