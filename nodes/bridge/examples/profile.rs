//! A device profile's conversions (`cargo run -p incise-bridge --example profile [name]`): a
//! driver's pose into the world, the world force back into its message — without DDS.

use incise_bridge::{ForceMsg, Profile};
use incise_msgs::ros::{Header, Pose, PoseStamped, Quaternion, Vector3};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let name = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "forcedimension".into());
    let p = Profile::load(&name)?;
    println!(
        "{name}: pose {} ({}), force {} ({}), base frame {}",
        p.pose_topic,
        p.qos.pose.describe(),
        p.force_topic,
        p.qos.force.describe(),
        p.base_frame_in("/")
    );
    let device = PoseStamped {
        header: Header::default(),
        pose: Pose {
            position: Vector3 {
                x: 0.01,
                y: 0.02,
                z: 0.03,
            },
            orientation: Quaternion {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w: 1.0,
            },
        },
    };
    let (x, _) = p.pose_to_world(&device).ok_or("a bad pose")?;
    println!(
        "the driver's (0.01, 0.02, 0.03) is the world's {:?} m",
        x.as_slice()
    );
    match p.force_msg(&[0.0, 0.0, 2.0], &[0.0; 3], 0, &p.base_frame_in("/")) {
        ForceMsg::Array(a) => println!("2 N up goes out as {:?}", a.data),
        ForceMsg::Wrench(w) => println!("2 N up goes out as {:?}", w.wrench.force),
        ForceMsg::Omni(o) => println!("2 N up goes out as {:?}", o.force),
    }
    Ok(())
}
