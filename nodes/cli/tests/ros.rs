//! The ROS 2 bridge in a graph: a device speaking the `generic` profile over DDS (this test, as
//! an independent ROS 2 participant on loopback) presses the tool into the sphere and receives
//! WrenchStamped forces; a driver that goes silent has its force faded out; NaN poses, samples
//! that do not decode and a publisher of the wrong type are reported while the bridge keeps
//! running; viewers get the tool frame on /tf, the graph's health on /diagnostics and the
//! surface, tool and contact markers.

mod common;

use common::Nodes;
use incise_bridge::dds;
use incise_bridge::node::{force_qos, pose_qos};
use incise_msgs::bus::drain;
use incise_msgs::ros::{
    DiagnosticArray, Header, Marker, MarkerArray, Pose, PoseStamped, Quaternion, TFMessage, Time,
    Vector3, WrenchStamped,
};
use incise_msgs::shm::{service, ToolPose};
use ros2_client::{MessageTypeName, Name};
use std::time::{Duration, Instant};

fn pose_at(z: f64) -> PoseStamped {
    PoseStamped {
        header: Header {
            stamp: Time::from_ns(incise_bridge::node::ros_now_ns()),
            frame_id: "world".into(),
        },
        pose: Pose {
            position: Vector3 {
                x: 0.04,
                y: 0.04,
                z,
            },
            orientation: Quaternion {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w: 1.0,
            },
        },
    }
}

/// Not a PoseStamped: a sample that cannot decode as one (too short).
#[derive(serde::Serialize)]
struct Garbage {
    x: u8,
}

#[test]
fn a_ros2_device_feels_the_sphere_through_the_bridge() {
    let ros_domain = (std::process::id() % 100 + 100) as u16;
    let dir = tempfile::tempdir().unwrap();
    let summary = dir.path().join("bridge.json");
    let mut nodes = Nodes::new("ros");
    nodes
        .env
        .push(("ROS_DOMAIN_ID".into(), ros_domain.to_string()));
    nodes.spawn(&["fem", "sphere", "--surface-hz", "5"]);
    nodes.spawn(&["haptic"]);
    let bridge = nodes.spawn(&[
        "bridge",
        "--profile",
        "generic",
        "--scene",
        "sphere",
        "--summary",
        summary.to_str().unwrap(),
    ]);

    // the device: an independent participant on the same ROS domain, loopback only
    let mut dev = dds::node("test_device", "/", ros_domain, None).unwrap();
    let pose_topic = dev
        .create_topic(
            &Name::parse("/incise/tool/pose").unwrap(),
            MessageTypeName::new("geometry_msgs", "PoseStamped"),
            &force_qos(true),
        )
        .unwrap();
    let poses = dev
        .create_publisher::<PoseStamped>(&pose_topic, None)
        .unwrap();
    let garbage = dev.create_publisher::<Garbage>(&pose_topic, None).unwrap();
    // and a node publishing the wrong type on the pose topic (DDS never matches it)
    let mut other = dds::node("wrong_type", "/", ros_domain, None).unwrap();
    let string_topic = other
        .create_topic(
            &Name::parse("/incise/tool/pose").unwrap(),
            MessageTypeName::new("std_msgs", "String"),
            &force_qos(true),
        )
        .unwrap();
    let strings = other
        .create_publisher::<String>(&string_topic, None)
        .unwrap();
    let wrench_topic = dev
        .create_topic(
            &Name::parse("/incise/tool/wrench").unwrap(),
            MessageTypeName::new("geometry_msgs", "WrenchStamped"),
            &pose_qos(),
        )
        .unwrap();
    let wrenches = dev
        .create_subscription::<WrenchStamped>(&wrench_topic, None)
        .unwrap();

    // press 8 mm into the top of the sphere (z = 0.08) at ~500 Hz until the force is felt
    let start = Instant::now();
    let mut felt: Option<WrenchStamped> = None;
    let mut received = 0;
    while start.elapsed() < Duration::from_secs(20) {
        let t = start.elapsed().as_secs_f64();
        let z = (0.08 + 0.012 - 0.01 * t).max(0.08 + 0.01 - 0.008);
        let _ = poses.publish(pose_at(z));
        let _ = strings.publish("not a pose".to_string());
        std::thread::sleep(Duration::from_millis(2));
        while let Ok(Some((w, _))) = wrenches.take() {
            received += 1;
            assert!(w.wrench.force.z.is_finite());
            if w.wrench.force.z > 0.05 {
                felt = Some(w);
            }
        }
        if felt.is_some() && t > 2.0 {
            break;
        }
    }
    let w =
        felt.unwrap_or_else(|| panic!("no force felt over ROS 2 ({received} wrenches received)"));
    eprintln!(
        "felt {:.3} N upwards over ROS 2 ({received} wrenches); frame `{}`",
        w.wrench.force.z, w.header.frame_id
    );
    assert_eq!(w.header.frame_id, "world");
    assert!(w.wrench.force.z <= 3.3 + 1e-9);

    // bad input: NaN poses and samples that do not decode
    for _ in 0..5 {
        let _ = poses.publish(pose_at(f64::NAN));
        let _ = garbage.publish(Garbage { x: 7 });
        std::thread::sleep(Duration::from_millis(2));
    }
    // the driver goes silent: the bridge fades its force out (timeout 50 ms + fade 10 ms)
    let silent = Instant::now();
    let mut zero_after = None;
    while silent.elapsed() < Duration::from_secs(2) && zero_after.is_none() {
        std::thread::sleep(Duration::from_millis(1));
        while let Ok(Some((w, _))) = wrenches.take() {
            if w.wrench.force.z == 0.0 && zero_after.is_none() {
                zero_after = Some(silent.elapsed());
            }
        }
    }
    let zero_after = zero_after.expect("the force faded to zero after the driver went silent");
    eprintln!(
        "force zero {:.0} ms after the last pose",
        zero_after.as_secs_f64() * 1e3
    );
    assert!(zero_after < Duration::from_millis(200));
    // still alive: poses again bring the force back
    let again = Instant::now();
    let mut back = false;
    while again.elapsed() < Duration::from_secs(5) && !back {
        let _ = poses.publish(pose_at(0.08 + 0.01 - 0.008));
        std::thread::sleep(Duration::from_millis(2));
        while let Ok(Some((w, _))) = wrenches.take() {
            back |= w.wrench.force.z > 0.05;
        }
    }
    assert!(
        back,
        "the bridge kept running: force again after poses resume"
    );
    // viewers: the tool frame on /tf, the graph's health on /diagnostics
    let tf_topic = dev
        .create_topic(
            &Name::parse("/tf").unwrap(),
            MessageTypeName::new("tf2_msgs", "TFMessage"),
            &pose_qos(),
        )
        .unwrap();
    let tf = dev
        .create_subscription::<TFMessage>(&tf_topic, None)
        .unwrap();
    let diag_topic = dev
        .create_topic(
            &Name::parse("/diagnostics").unwrap(),
            MessageTypeName::new("diagnostic_msgs", "DiagnosticArray"),
            &pose_qos(),
        )
        .unwrap();
    let diag = dev
        .create_subscription::<DiagnosticArray>(&diag_topic, None)
        .unwrap();
    // and markers, subscribed as RViz does (reliable)
    let viewer = |dev: &mut ros2_client::Node, name: &str, ty: &str| {
        dev.create_topic(
            &Name::parse(name).unwrap(),
            MessageTypeName::new("visualization_msgs", ty),
            &ros2_client::QosProfile::subscription_default()
                .reliability_reliable(ros2_client::qos::WhenFull::DEFAULT),
        )
        .unwrap()
    };
    let t = viewer(&mut dev, "/incise/viz/surface", "Marker");
    let surface_sub = dev.create_subscription::<Marker>(&t, None).unwrap();
    let t = viewer(&mut dev, "/incise/viz/tool", "MarkerArray");
    let tool_sub = dev.create_subscription::<MarkerArray>(&t, None).unwrap();
    let t = viewer(&mut dev, "/incise/viz/contacts", "MarkerArray");
    let contacts_sub = dev.create_subscription::<MarkerArray>(&t, None).unwrap();
    let (mut frame, mut health) = (None, None);
    let (mut surface, mut tool, mut contacts) = (None, None, None::<MarkerArray>);
    let t = Instant::now();
    while t.elapsed() < Duration::from_secs(8)
        && (frame.is_none()
            || health.is_none()
            || surface.is_none()
            || tool.is_none()
            || contacts
                .as_ref()
                .is_none_or(|c| c.markers[0].points.is_empty()))
    {
        let _ = poses.publish(pose_at(0.08 + 0.01 - 0.008));
        std::thread::sleep(Duration::from_millis(2));
        while let Ok(Some((m, _))) = tf.take() {
            frame = Some(m);
        }
        while let Ok(Some((m, _))) = diag.take() {
            health = Some(m);
        }
        while let Ok(Some((m, _))) = surface_sub.take() {
            surface = Some(m);
        }
        while let Ok(Some((m, _))) = tool_sub.take() {
            tool = Some(m);
        }
        while let Ok(Some((m, _))) = contacts_sub.take() {
            contacts = Some(m);
        }
    }
    // the surface: every triangle of the sphere's surface (no cut, fewer than the decimation
    // limit), a colour per vertex, in the world frame, where the ball is
    let surface: Marker = surface.expect("the surface marker on /incise/viz/surface");
    let want = incise_fem::surface::Surface::extract(
        &incise_fem::Scene::load("sphere")
            .unwrap()
            .build_grid(&mut |_, _| {}),
    )
    .triangle_count();
    assert_eq!(surface.r#type, Marker::TRIANGLE_LIST);
    assert_eq!(surface.header.frame_id, "world");
    assert_eq!(surface.points.len(), 3 * want, "3 points per triangle");
    assert_eq!(surface.colors.len(), surface.points.len());
    assert!(surface.points.iter().all(|p| (-0.005..0.085).contains(&p.x)
        && (-0.005..0.085).contains(&p.y)
        && (-0.005..0.09).contains(&p.z)));
    eprintln!("surface marker: {} triangles", surface.points.len() / 3);
    // the tool: the sphere scene's 1 cm ball, in the tool's frame
    let tool: MarkerArray = tool.expect("the tool markers on /incise/viz/tool");
    assert_eq!(tool.markers.len(), 1, "{tool:?}");
    let ball = &tool.markers[0];
    assert_eq!(ball.r#type, Marker::SPHERE);
    assert_eq!(ball.header.frame_id, "incise_tool_0");
    assert!((ball.scale.x - 0.02).abs() < 1e-12 && (ball.scale.z - 0.02).abs() < 1e-12);
    // the contacts: points on top of the ball, and a penetration line per point
    let contacts = contacts.expect("contact markers on /incise/viz/contacts");
    let (pts, lines) = (&contacts.markers[0], &contacts.markers[1]);
    assert_eq!(
        (pts.r#type, lines.r#type),
        (Marker::SPHERE_LIST, Marker::LINE_LIST)
    );
    assert!(!pts.points.is_empty());
    assert_eq!(lines.points.len(), 2 * pts.points.len());
    assert!(
        pts.points.iter().all(|p| p.z > 0.06 && p.z < 0.09),
        "{pts:?}"
    );
    eprintln!("contact markers: {} contacts", pts.points.len());
    let frame: TFMessage = frame.expect("the tool frame on /tf");
    let tr = &frame.transforms[0];
    assert_eq!(
        (tr.header.frame_id.as_str(), tr.child_frame_id.as_str()),
        ("world", "incise_tool_0")
    );
    assert!((tr.transform.translation.z - (0.08 + 0.01 - 0.008)).abs() < 1e-9);
    let health: DiagnosticArray = health.expect("the graph's health on /diagnostics");
    let bridge_status = health
        .status
        .iter()
        .find(|s| s.name == "incise: bridge")
        .expect("the bridge's status");
    let value = |k: &str| {
        bridge_status
            .values
            .iter()
            .find(|v| v.key == k)
            .map(|v| v.value.parse::<u64>().unwrap())
            .unwrap()
    };
    assert!(value("poses_in") > 100 && value("bad_poses") >= 1 && value("bad_messages") >= 1);
    // rates over the last second and the bridge's latency: the device sends every 2 ms
    let real = |k: &str| {
        bridge_status
            .values
            .iter()
            .find(|v| v.key == k)
            .and_then(|v| v.value.parse::<f64>().ok())
            .unwrap_or_else(|| panic!("{k} in {bridge_status:?}"))
    };
    assert!(
        (100.0..1000.0).contains(&real("pose_rate_hz")),
        "{bridge_status:?}"
    );
    assert!(real("force_rate_hz") > 100.0, "{bridge_status:?}");
    assert!(real("pose_in_to_force_out_p50_us") > 0.0);
    assert!(real("pose_in_to_force_out_p99_us") >= real("pose_in_to_force_out_p50_us"));
    assert_eq!(
        bridge_status.level, 1,
        "WARN after bad input: {bridge_status:?}"
    );
    assert!(
        health
            .status
            .iter()
            .any(|s| s.name == "incise: fem" && s.values.iter().any(|v| v.key == "step")),
        "the fem's stats: {health:?}"
    );
    nodes.terminate(bridge);
    nodes.stop();
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    eprintln!("bridge counters: {s}");
    assert!(
        s["bad_poses"].as_u64().unwrap() >= 1,
        "NaN poses counted: {s}"
    );
    assert!(
        s["bad_messages"].as_u64().unwrap() >= 1,
        "undecodable samples counted: {s}"
    );
    assert!(s["driver_silences"].as_u64().unwrap() >= 1);
    assert!(
        s["wrong_type_publishers"].as_u64().unwrap() >= 1,
        "a publisher of the wrong type on the pose topic is reported: {s}"
    );
}

/// Interop with an independent DDS: Eclipse Cyclone DDS (PyPI `cyclonedds`) as the device, for
/// each profile with that driver's exact topics and types (tests/interop/cyclone_device.py).
#[test]
fn cyclone_dds_devices_speak_each_profile() {
    if !common::python_has("cyclonedds") {
        eprintln!(
            "skipped: Python `cyclonedds` is not installed (pip install cyclonedds; .ci/run does)"
        );
        return;
    }
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../tests/interop/cyclone_device.py"
    );
    let ros_domain = (std::process::id() % 100 + 1).to_string();
    for (profile, namespace) in [
        ("generic", "/"),
        ("omni", "/"),
        ("forcedimension", "/"),
        ("crtk", "/MTMR"),
    ] {
        let limit = incise_bridge::Profile::load(profile).unwrap().max_force;
        let mut nodes = Nodes::new(&format!("cyclone-{profile}"));
        nodes.env.push(("ROS_DOMAIN_ID".into(), ros_domain.clone()));
        // the generic run also checks the markers as an independent viewer decodes them
        let viewer = profile == "generic";
        nodes.spawn(&[
            "fem",
            "sphere",
            "--surface-hz",
            if viewer { "5" } else { "0" },
        ]);
        nodes.spawn(&["haptic"]);
        nodes.spawn(&[
            "bridge",
            "--profile",
            profile,
            "--namespace",
            namespace,
            "--scene",
            "sphere",
        ]);
        let mut args = vec![script, profile, "--namespace", namespace, "--seconds", "4"];
        if viewer {
            args.push("--viewer");
        }
        let out = std::process::Command::new("python3")
            .args(&args)
            .env("ROS_DOMAIN_ID", &ros_domain)
            .output()
            .unwrap();
        nodes.stop();
        assert!(
            out.status.success(),
            "{profile}: the Cyclone device failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        eprintln!("{profile}: {r}");
        assert!(
            r["received"].as_u64().unwrap() > 100,
            "{profile}: forces received: {r}"
        );
        let peak = r["peak_n"].as_f64().unwrap();
        assert!(peak > 0.05, "{profile}: the press is felt: {r}");
        assert!(
            peak <= limit + 1e-9,
            "{profile}: within the device's {limit} N: {r}"
        );
        if viewer {
            let v = &r["viewer"];
            let sf = &v["surface"];
            assert_eq!(sf["type"], 11, "TRIANGLE_LIST: {v}");
            assert_eq!(sf["frame"], "world");
            let n = sf["points"].as_u64().unwrap();
            assert!(
                n > 300 && n.is_multiple_of(3) && sf["colors"] == sf["points"],
                "{v}"
            );
            assert_eq!(
                v["tool"],
                serde_json::json!([{"type": 2, "frame": "incise_tool_0", "scale": [0.02, 0.02, 0.02]}])
            );
        }
    }
}

/// `incise devsim --ros generic`: the virtual device as a ROS 2 driver whose handle is held by a
/// hand model; the rendered force comes back over ROS 2 and pushes the handle back from where
/// the hand aims, by F / k_grip at rest.
#[test]
fn devsim_on_ros2_closes_the_loop_through_the_hand() {
    let dir = tempfile::tempdir().unwrap();
    let summary = dir.path().join("devsim.json");
    let mut nodes = Nodes::new("devsim-ros");
    // a ROS domain of its own (the other tests use pid % 100 + 1 and + 100)
    nodes.env.push((
        "ROS_DOMAIN_ID".into(),
        format!("{}", 210 + std::process::id() % 20),
    ));
    nodes.spawn(&["fem", "sphere", "--surface-hz", "0"]);
    nodes.spawn(&["haptic"]);
    nodes.spawn(&["bridge", "--profile", "generic"]);
    let devsim = nodes.spawn(&[
        "devsim",
        "--ros",
        "generic",
        "--scene",
        "sphere",
        "--depth",
        "0.006",
        "--duration",
        "4",
        "--summary",
        summary.to_str().unwrap(),
    ]);
    // the press reaches its depth after ~1.6 s; the hand then holds until the end
    let _ = nodes.children[devsim].wait();
    nodes.stop();
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).expect("devsim summary")).unwrap();
    eprintln!("devsim over ROS 2: {s}");
    assert!(
        s["forces_received"].as_u64().unwrap() > 50,
        "forces came back: {s}"
    );
    let r = &s["last_0_5_s"];
    let (aim, z, f) = (
        r["aim_z"].as_f64().unwrap(),
        r["handle_z"].as_f64().unwrap(),
        r["force_z"].as_f64().unwrap(),
    );
    let k = s["hand_stiffness"].as_f64().unwrap();
    assert!(f > 0.05, "the sphere pushes back ({f} N)");
    assert!(
        (z - aim - f / k).abs() < 0.2 * f / k,
        "the handle rests where the grip balances the force: {z} vs {} (aim {aim})",
        aim + f / k
    );
}

/// `incise record --ros-topic`: a ROS 2 topic into the bag beside the incise services, with the
/// standard schema, log time = reception, publish time = the message's stamp.
#[test]
fn the_recorder_records_ros2_topics() {
    let ros_domain = 231u16;
    let dir = tempfile::tempdir().unwrap();
    let bag = dir.path().join("ros.mcap");
    let mut nodes = Nodes::new("record-ros");
    nodes
        .env
        .push(("ROS_DOMAIN_ID".into(), ros_domain.to_string()));
    let rec = nodes.spawn(&[
        "record",
        "-o",
        bag.to_str().unwrap(),
        "--ros-topic",
        "/device/pose:geometry_msgs/msg/PoseStamped",
    ]);
    while !bag.exists() {
        std::thread::sleep(Duration::from_millis(10));
    }
    let mut dev = dds::node("test_publisher", "/", ros_domain, None).unwrap();
    let topic = dev
        .create_topic(
            &Name::parse("/device/pose").unwrap(),
            MessageTypeName::new("geometry_msgs", "PoseStamped"),
            &force_qos(true),
        )
        .unwrap();
    let poses = dev.create_publisher::<PoseStamped>(&topic, None).unwrap();
    // discovery first: publish until the recorder has matched (a reliable writer then delivers)
    let t = Instant::now();
    while poses.get_subscription_count(&dev) == 0 && t.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(20));
    }
    for i in 0..200 {
        let mut p = pose_at(0.1);
        p.pose.position.x = i as f64;
        let _ = poses.publish(p);
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(300));
    nodes.terminate(rec);
    nodes.stop();
    let mut got = Vec::new();
    let info = incise_recorder::read::read_messages(&bag, |m| {
        if m.channel.topic == "/device/pose" {
            let p: PoseStamped = incise_recorder::cdr::decode(m.data).unwrap();
            assert_eq!(
                m.publish_ns as i64,
                p.header.stamp.to_ns(),
                "publish time = stamp"
            );
            assert!(
                m.log_ns >= m.publish_ns,
                "log time = reception, after the stamp"
            );
            got.push(p.pose.position.x);
        }
    })
    .unwrap();
    let ch = info
        .channels
        .iter()
        .find(|c| c.topic == "/device/pose")
        .expect("the ROS 2 channel");
    assert_eq!(ch.schema, "geometry_msgs/msg/PoseStamped");
    assert!(ch.metadata["offered_qos_profiles"].contains("reliability: 2"));
    eprintln!("recorded {} of 200 ROS 2 poses", got.len());
    // best effort on loopback: all but a few, in order
    assert!(got.len() >= 190, "{} of 200", got.len());
    assert!(got.windows(2).all(|w| w[0] < w[1]), "in order");
    // independent readers decode the standard type from the embedded schema
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../tests/interop/mcap_check.py"
    );
    if common::python_has("mcap, mcap_ros2, rosbags") {
        let r = common::python_json(script, &["read", bag.to_str().unwrap()]);
        assert_eq!(r["mcap"]["/device/pose"], got.len() as u64, "{r}");
        assert_eq!(r["rosbags"]["/device/pose"], got.len() as u64, "{r}");
    } else {
        eprintln!(
            "skipped the Python readers: PyPI mcap, mcap-ros2-support, rosbags not installed"
        );
    }
    // and a bad --ros-topic is a clear error
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_incise"))
        .args([
            "record",
            "-o",
            "/dev/null",
            "--ros-topic",
            "/x:std_msgs/msg/Nope",
        ])
        .env("ROS_DOMAIN_ID", ros_domain.to_string())
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && e.contains("std_msgs/msg/Nope") && e.contains("supported"),
        "{e}"
    );
}

/// A grasper closes from the driver: omni's stylus button (omni_msgs/OmniButtonEvent on
/// `phantom/button`) and a CRTK gripper (sensor_msgs/JointState on `gripper/measured_js`) reach
/// the bus as the pose's `buttons` and `gripper`.
#[test]
fn the_drivers_grasper_state_reaches_the_bus() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("close.csv");
    // open for 0.6 s, then closed
    std::fs::write(
        &path,
        "0, 0, 0, 0.1, 1\n0.6, 0, 0, 0.1, 1\n0.65, 0, 0, 0.1, 0\n",
    )
    .unwrap();
    for (k, profile) in ["omni", "crtk"].into_iter().enumerate() {
        let mut nodes = Nodes::new(&format!("grip-{profile}"));
        nodes.env.push((
            "ROS_DOMAIN_ID".into(),
            format!("{}", 230 + (std::process::id() as usize + k) % 3),
        ));
        let bus = nodes.bus();
        let poses = bus
            .recording_subscriber::<ToolPose>(service::TOOL_POSE)
            .unwrap();
        nodes.spawn(&["bridge", "--profile", profile, "--tool-id", "3"]);
        nodes.spawn(&[
            "devsim",
            "--ros",
            profile,
            "--scene",
            "sphere",
            "--tool-path",
            path.to_str().unwrap(),
        ]);
        let mut got: Vec<ToolPose> = Vec::new();
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(8) {
            std::thread::sleep(Duration::from_millis(2));
            drain(&poses, |p| got.push(p));
            if got.len() > 500
                && got
                    .last()
                    .is_some_and(|p| p.buttons & 1 != 0 || p.gripper < 0.01)
            {
                break;
            }
        }
        nodes.stop();
        assert!(got.len() > 100, "{profile}: {} poses on the bus", got.len());
        assert!(got.iter().all(|p| p.tool_id == 3));
        let first = got[0];
        let last = *got.last().unwrap();
        match profile {
            "omni" => {
                assert_eq!(first.buttons & 1, 0, "{profile}: open at first");
                assert_eq!(last.buttons & 1, 1, "{profile}: the grey button closes it");
            }
            _ => {
                assert!(
                    first.gripper > 0.99,
                    "{profile}: open at first ({})",
                    first.gripper
                );
                assert!(last.gripper < 0.01, "{profile}: closed ({})", last.gripper);
            }
        }
    }
}
