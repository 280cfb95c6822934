//! Write a small MCAP bag (ROS 2 profile, CDR) and read it back (`cargo run -p incise-recorder
//! --example write_read_bag [out.mcap]`): what `incise record` does for every topic.

use incise_msgs::shm::ToolPose;
use incise_recorder::bag::{qos_yaml, BagWriter, ChannelSpec};
use incise_recorder::{cdr, read};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let path = std::env::args().nth(1).map_or_else(
        || std::env::temp_dir().join("incise-example.mcap"),
        Into::into,
    );
    let mut bag = BagWriter::create(&path)?;
    bag.add_channel(&ChannelSpec {
        topic: "/incise/tool/pose".into(),
        ros_type: "incise_msgs/msg/ToolPose".into(),
        qos: qos_yaml(true, 10),
    })?;
    for i in 0..100u64 {
        let p = ToolPose {
            seq: i + 1,
            stamp_ns: i * 1_000_000,
            position: [0.0, 0.0, 0.1 - i as f64 * 1e-4],
            ..Default::default()
        };
        let t = 1_700_000_000_000_000_000 + i * 1_000_000;
        bag.write("/incise/tool/pose", t, t, &cdr::encode(&p)?)?;
    }
    let counts = bag.finish()?;
    println!("wrote {}: {counts:?}", path.display());
    let mut last_z = 0.0;
    let info = read::read_messages(&path, |m| {
        if let Ok(p) = cdr::decode::<ToolPose>(m.data) {
            last_z = p.position[2];
        }
    })?;
    println!(
        "read back {} channel(s), last z {last_z:.4} m",
        info.channels.len()
    );
    Ok(())
}
