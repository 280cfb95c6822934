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
use incise_msgs::shm::{topic, ToolPose};
use ros2_client::{MessageTypeName, Name};
use std::time::{Duration, Instant};

/// A ROS domain of this test's own (tests run in parallel; 1 … 180, clear of the devsim's
/// 210 … 229 and the recorder's 230 …).
fn ros_domain(slot: u32) -> String {
    (std::process::id() % 30 + 1 + 30 * slot).to_string()
}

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
    let _one = common::one_graph();
    let ros_domain: u16 = ros_domain(0).parse().unwrap();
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

    // the bridge's settings as ROS parameters, as `ros2 param get /incise_bridge …` reads them
    // (rcl_interfaces/srv/GetParameters; the Enhanced mapping is rmw_fastrtps', ROS 2's default)
    let client = dev
        .create_client::<ros2_client::rcl_interfaces::GetParametersRequest, ros2_client::rcl_interfaces::GetParametersResponse>(
            ros2_client::ServiceMapping::Enhanced,
            &Name::new("/incise_bridge", "get_parameters").unwrap(),
            &ros2_client::ServiceTypeName::new("rcl_interfaces", "GetParameters"),
            ros2_client::QosProfile::subscription_default().reliability_reliable(ros2_client::qos::WhenFull::DEFAULT),
            ros2_client::QosProfile::subscription_default().reliability_reliable(ros2_client::qos::WhenFull::DEFAULT),
        )
        .unwrap();
    let names = [
        "profile",
        "max_force",
        "qos.force.reliability",
        "qos.pose.depth",
        "tool_id",
    ];
    let t = Instant::now();
    let mut values = None;
    while values.is_none() && t.elapsed() < Duration::from_secs(10) {
        let _ = client.send_request(ros2_client::rcl_interfaces::GetParametersRequest {
            names: names.iter().map(|n| n.to_string()).collect(),
        });
        let wait = Instant::now();
        while values.is_none() && wait.elapsed() < Duration::from_millis(500) {
            if let Ok(Some((_, r))) = client.receive_response() {
                values = Some(r.values);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    let values: Vec<ros2_client::ParameterValue> = values
        .expect("the bridge answers get_parameters")
        .into_iter()
        .map(Into::into)
        .collect();
    eprintln!("parameters: {values:?}");
    use ros2_client::ParameterValue as P;
    assert!(
        matches!(&values[0], P::String(s) if s == "generic"),
        "{values:?}"
    );
    assert!(matches!(values[1], P::Double(f) if f == 3.3), "{values:?}");
    assert!(
        matches!(&values[2], P::String(s) if s == "reliable"),
        "{values:?}"
    );
    assert!(matches!(values[3], P::Integer(10)), "{values:?}");
    assert!(matches!(values[4], P::Integer(0)), "{values:?}");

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

/// One graph (fem on the sphere, haptic, a bridge with `profile`) and one replica of the real
/// driver pressing 8 mm into the sphere's top: the replica's report and the bridge's counters.
fn press_with(
    profile: &str,
    driver: &str,
    namespace: &str,
    ros_domain: &str,
    extra: &[&str],
) -> (serde_json::Value, serde_json::Value) {
    let dir = tempfile::tempdir().unwrap();
    let summary = dir.path().join("bridge.json");
    let mut nodes = Nodes::new(&format!("cyclone-{driver}"));
    nodes.env.push(("ROS_DOMAIN_ID".into(), ros_domain.into()));
    let viewer = driver == "generic";
    nodes.spawn(&[
        "fem",
        "sphere",
        "--surface-hz",
        if viewer { "5" } else { "0" },
    ]);
    nodes.spawn(&["haptic"]);
    let mut args = vec![
        "bridge",
        "--profile",
        profile,
        "--namespace",
        namespace,
        "--scene",
        "sphere",
        "--summary",
        summary.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let bridge = nodes.spawn(&args);
    let mut rargs = vec!["press", driver, "--namespace", namespace, "--seconds", "4"];
    if viewer {
        rargs.push("--viewer");
    }
    let r = common::wait_replica(common::replica(ros_domain, &rargs), driver);
    assert!(
        nodes.children[bridge].try_wait().unwrap().is_none(),
        "{driver}: the bridge is still running"
    );
    nodes.terminate(bridge);
    nodes.stop();
    let s =
        serde_json::from_str(&std::fs::read_to_string(&summary).expect("bridge summary")).unwrap();
    (r, s)
}

/// Interop with the real drivers, replicated on an independent DDS (Eclipse Cyclone DDS, PyPI
/// `cyclonedds`) from each driver's source (tests/interop/cyclone_device.py): every built-in
/// profile's driver presses the sphere and renders the force as that driver would; the press is
/// felt, upwards, about as hard through every driver, the tool is drawn where the replica says
/// and the device's base frame is on /tf_static. Today's earlier omni profile (millimetres, a
/// best-effort force) must feel nothing with the omni driver.
#[test]
fn replicas_of_the_real_drivers_feel_the_press_through_their_profiles() {
    let _one = common::one_graph();
    if !common::cyclone_or_skip("replicas_of_the_real_drivers") {
        return;
    }
    let ros_domain = ros_domain(1);
    let mut felt = Vec::new();
    for (driver, namespace) in [
        ("generic", "/"),
        ("omni", "/"),
        ("touch-wrench", "/"),
        ("forcedimension", "/"),
        ("forcedimension-omega7", "/"),
        ("dvrk-mtm", "/MTMR"),
    ] {
        let profile = incise_bridge::Profile::load(driver).unwrap();
        let limit = profile.max_force;
        let (r, s) = press_with(driver, driver, namespace, &ros_domain, &[]);
        eprintln!("{driver}: {}", {
            let mut v = r.clone();
            v["rosout"] = serde_json::json!(v["rosout"].as_array().map(|a| a.len()));
            v
        });
        assert!(
            r["rendered"].as_u64().unwrap() > 100,
            "{driver}: forces the driver rendered: {r}"
        );
        assert_eq!(
            r["dropped"], 0,
            "{driver}: no command the driver drops: {r}"
        );
        let peak = r["peak_n"].as_f64().unwrap();
        assert!(peak > 0.05, "{driver}: the press is felt: {r}");
        assert!(
            peak <= limit + 1e-9,
            "{driver}: within the device's {limit} N: {r}"
        );
        // upwards in the world, whatever the device's base: the held press, the median of the
        // last 50 forces rendered (the very last may be the fade of a model gone stale on a
        // loaded machine: zero)
        let held: Vec<f64> = r["steady"]
            .as_array()
            .unwrap_or_else(|| panic!("{driver}: no force rendered: {r}"))
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let n = (held[0] * held[0] + held[1] * held[1] + held[2] * held[2]).sqrt();
        assert!(
            held[2] > 0.9 * n && n > 0.0,
            "{driver}: the force pushes up: {held:?} (the last: {})",
            r["last"]
        );
        felt.push((driver, n));
        // the tool is where the replica's pose says, in the world frame
        let tf = &r["tool_tf"]["incise_tool_0"];
        assert_eq!(tf["parent"], "world", "{driver}: {r}");
        let (xyz, want) = (
            tf["xyz"].as_array().unwrap(),
            tf["expected"].as_array().unwrap(),
        );
        for k in 0..3 {
            let d = (xyz[k].as_f64().unwrap() - want[k].as_f64().unwrap()).abs();
            assert!(
                d < 2e-3,
                "{driver}: the tool is drawn where the hand is: {tf}"
            );
        }
        // the base frame hangs off the world with the profile's rotation
        let base = profile.base_frame_in(namespace);
        if base != "world" {
            let st = &r["static_tf"][&base];
            assert_eq!(
                st["parent"], "world",
                "{driver}: /tf_static world → {base}: {r}"
            );
            let q: Vec<f64> = st["q"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let want = profile.base_rotation();
            let dot = (q[0] * want.i + q[1] * want.j + q[2] * want.k + q[3] * want.w).abs();
            assert!(
                dot > 1.0 - 1e-9,
                "{driver}: base rotation {q:?} vs {want:?}"
            );
        }
        if driver == "dvrk-mtm" {
            assert_eq!(
                r["absolute"], true,
                "the bridge set body/set_cf_orientation_absolute: {r}"
            );
        }
        assert_eq!(s["qos_mismatches"], 0, "{driver}: {s}");
        if driver == "generic" {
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
    // the same press through every driver: the same force (the generic driver's needs no
    // conversion) within 5 % — units, axes and base frames undone as each driver does
    let (lo, hi) = felt.iter().fold((f64::MAX, 0.0f64), |(lo, hi), (_, n)| {
        (lo.min(*n), hi.max(*n))
    });
    assert!(
        hi < 1.05 * lo,
        "the same press through every driver: {felt:?}"
    );
    // the negative control: the omni profile as it was (mm, best-effort force) with the real
    // driver feels nothing
    let dir = tempfile::tempdir().unwrap();
    let old = dir.path().join("omni-old.toml");
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../config/devices/omni.toml"
    ))
    .unwrap()
    .replace("position_scale = 1.0", "position_scale = 0.001")
    .replace(
        "[qos.force]  # :126 depth 1: a reliable subscription — a best-effort force never reaches it\nreliability = \"reliable\"",
        "[qos.force]\nreliability = \"best_effort\"",
    );
    assert!(text.contains("best_effort") && text.contains("0.001"));
    std::fs::write(&old, text).unwrap();
    let (r, s) = press_with(old.to_str().unwrap(), "omni", "/", &ros_domain, &[]);
    eprintln!(
        "omni with the earlier profile: received {} forces, peak {} N; bridge: {s}",
        r["received"], r["peak_n"]
    );
    assert_eq!(
        r["received"], 0,
        "a best-effort force never reaches the driver's reliable subscription: {r}"
    );
    assert!(
        s["qos_mismatches"].as_u64().unwrap() >= 1,
        "and the bridge says so: {s}"
    );
}

/// The bridge's force publisher with the wrong QoS for the driver (best effort, as the earlier
/// omni profile had it, here from `--qos`, against the omni driver's reliable subscription): the
/// bridge says which topic and which QoS did not match — on stderr and /rosout, as a WARN,
/// counted — and keeps running; nothing reaches the driver.
#[test]
fn a_driver_with_the_wrong_qos_is_named() {
    let _one = common::one_graph();
    if !common::cyclone_or_skip("a_driver_with_the_wrong_qos_is_named") {
        return;
    }
    let ros_domain = ros_domain(2);
    let (r, s) = press_with(
        "omni",
        "omni",
        "/",
        &ros_domain,
        &["--qos", "force.reliability=best_effort"],
    );
    let logs = r["rosout"].as_array().unwrap();
    let said = logs
        .iter()
        .find(|l| l["msg"].as_str().unwrap().contains("QoS"))
        .unwrap_or_else(|| panic!("the bridge names the mismatch on /rosout: {logs:?}"));
    let msg = said["msg"].as_str().unwrap();
    eprintln!("/rosout: {msg}");
    assert!(
        msg.contains("phantom/force_feedback")
            && msg.contains("reliability")
            && msg.contains("best_effort")
            && msg.contains("--qos force.reliability=reliable"),
        "names the topic, both QoS and the fix: {msg}"
    );
    assert_eq!(said["level"], 30, "a WARN");
    assert_eq!(said["name"], "incise_bridge");
    assert_eq!(r["received"], 0, "nothing reaches the driver: {r}");
    assert!(s["qos_mismatches"].as_u64().unwrap() >= 1, "{s}");
    assert!(
        s["poses_in"].as_u64().unwrap() > 100,
        "the bridge ran on: {s}"
    );
}

/// Two replicated dVRK MTMs at once, /MTML pressing and /MTMR above the body, each through its
/// own bridge to its own scene tool: each gets only its own force.
#[test]
fn two_replicated_arms_each_get_only_their_own_force() {
    let _one = common::one_graph();
    if !common::cyclone_or_skip("two_replicated_arms") {
        return;
    }
    let ros_domain = ros_domain(3);
    let dir = tempfile::tempdir().unwrap();
    // the sphere scene with two ball probes, one per arm
    let sphere = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../config/sphere.toml"
    ))
    .unwrap();
    let i = sphere.find("[tool]").unwrap();
    let mut scene = sphere[..i].to_string();
    for (id, ns) in [(0, "/MTML"), (1, "/MTMR")] {
        scene += &format!(
            "[[tool]]\nid = {id}\nprofile = \"dvrk-mtm\"\nnamespace = \"{ns}\"\nshape = \"sphere\"\nradius = 0.01\ncontact_stiffness = 1.0e7\n\n"
        );
    }
    let path = dir.path().join("two-arms.toml");
    std::fs::write(&path, scene).unwrap();
    let scene = path.to_str().unwrap();
    let mut nodes = Nodes::new("two-arms");
    nodes.env.push(("ROS_DOMAIN_ID".into(), ros_domain.clone()));
    nodes.spawn(&["fem", scene, "--surface-hz", "0"]);
    nodes.spawn(&["haptic", "--scene", scene]);
    for id in ["0", "1"] {
        nodes.spawn(&[
            "bridge",
            "--scene",
            scene,
            "--tool-id",
            id,
            "--surface-hz",
            "0",
        ]);
    }
    let left = common::replica(
        &ros_domain,
        &[
            "press",
            "dvrk-mtm",
            "--namespace",
            "/MTML",
            "--seconds",
            "5",
            "--at",
            "0.03,0.04",
        ],
    );
    let right = common::replica(
        &ros_domain,
        &[
            "press",
            "dvrk-mtm",
            "--namespace",
            "/MTMR",
            "--seconds",
            "5",
            "--at",
            "0.05,0.04",
            "--depth=-0.01",
        ],
    );
    let (l, r) = (
        common::wait_replica(left, "MTML"),
        common::wait_replica(right, "MTMR"),
    );
    nodes.stop();
    eprintln!(
        "MTML: {} forces, peak {:.3} N; MTMR: {} forces, peak {:.4} N",
        l["rendered"], l["peak_n"], r["rendered"], r["peak_n"]
    );
    assert!(l["rendered"].as_u64().unwrap() > 100 && r["rendered"].as_u64().unwrap() > 100);
    assert!(l["peak_n"].as_f64().unwrap() > 0.05, "MTML presses: {l}");
    assert!(
        r["peak_n"].as_f64().unwrap() < 0.005,
        "MTMR, above the body, feels nothing of MTML's press: {r}"
    );
    // each arm's tool is where that arm is
    for (rep, id) in [(&l, 0), (&r, 1)] {
        let tf = &rep["tool_tf"][format!("incise_tool_{id}")];
        assert_eq!(tf["parent"], "world", "{rep}");
        let (xyz, want) = (
            tf["xyz"].as_array().unwrap(),
            tf["expected"].as_array().unwrap(),
        );
        assert!(
            (0..3).all(|k| (xyz[k].as_f64().unwrap() - want[k].as_f64().unwrap()).abs() < 2e-3),
            "tool {id}: {tf}"
        );
    }
    assert_eq!(
        (l["absolute"].clone(), r["absolute"].clone()),
        (true.into(), true.into())
    );
}

/// `incise replay --ros dvrk-mtm bags/bimanual.mcap`: the two recorded hands as two drivers in
/// the scene's namespaces (/left, /right): replicas of the driver's consumers get every pose
/// (position and orientation), the gripper's states and /clock, in order, at the recorded rate.
#[test]
fn replay_on_ros_is_two_whole_drivers_and_a_clock() {
    let _one = common::one_graph();
    if !common::cyclone_or_skip("replay_on_ros_is_two_whole_drivers") {
        return;
    }
    let bag = concat!(env!("CARGO_MANIFEST_DIR"), "/../../bags/bimanual.mcap");
    // what was recorded, per device
    let mut rec: std::collections::BTreeMap<u32, Vec<(u64, ToolPose)>> = Default::default();
    incise_recorder::read::read_messages(std::path::Path::new(bag), |m| {
        if m.channel.topic == "/incise/tool/pose" {
            let p: ToolPose = incise_recorder::cdr::decode(m.data).unwrap();
            rec.entry(p.tool_id).or_default().push((m.publish_ns, p));
        }
    })
    .unwrap();
    assert_eq!(rec.len(), 2, "two hands recorded");
    let ros_domain = ros_domain(4);
    let listeners: Vec<_> = ["/left", "/right"]
        .iter()
        .map(|ns| {
            common::replica(
                &ros_domain,
                &[
                    "listen",
                    "dvrk-mtm",
                    "--namespace",
                    ns,
                    "--seconds",
                    "30",
                    "--idle",
                    "1.5",
                ],
            )
        })
        .collect();
    // the listeners' readers first (a reliable writer then delivers all)
    std::thread::sleep(Duration::from_millis(1500));
    let summary = common::json_of(
        std::process::Command::new(env!("CARGO_BIN_EXE_incise"))
            .args(["replay", bag, "--ros", "dvrk-mtm", "--json"])
            .env("ROS_DOMAIN_ID", &ros_domain),
    );
    eprintln!("replay: {summary}");
    for (k, l) in listeners.into_iter().enumerate() {
        let got = common::wait_replica(l, "listener");
        let id = k as u32;
        let want = &rec[&id];
        let poses = got["poses"].as_array().unwrap();
        let ns = got["namespace"].as_str().unwrap().to_string();
        eprintln!(
            "{ns}: {} of {} poses, {} grip states, {} clocks",
            poses.len(),
            want.len(),
            got["grip"].as_array().unwrap().len(),
            got["clock"].as_array().unwrap().len()
        );
        // the dVRK publishes reliable KeepLast(100) (mtsROSBridge.h:812): a reader that falls
        // more than 100 samples behind loses the oldest — a Python listener on 2 shared cores
        // does, now and then (99.0–99.9 % here): all but 2 %
        assert!(
            poses.len() * 100 >= want.len() * 98,
            "{ns}: all but 2 % of the poses: {} of {}",
            poses.len(),
            want.len()
        );
        // in order, each one a recorded pose (position and orientation, up to the quaternion's sign)
        let mut j = 0;
        for p in poses {
            let v: Vec<f64> = (1..8).map(|i| p[i].as_f64().unwrap()).collect();
            while j < want.len() && {
                let w = &want[j].1;
                let dx = (0..3)
                    .map(|i| (w.position[i] - v[i]).abs())
                    .fold(0.0, f64::max);
                let dot = (0..4)
                    .map(|i| w.orientation[i] * v[3 + i])
                    .sum::<f64>()
                    .abs();
                dx > 1e-9 || dot < 1.0 - 1e-9
            } {
                j += 1;
            }
            assert!(
                j < want.len(),
                "{ns}: pose {p} is not the next recorded one"
            );
            assert_eq!(p[8], format!("{}_base", ns.trim_start_matches('/')));
            j += 1;
        }
        // the rate: as recorded, ±5 %
        let span_rec = (want.last().unwrap().1.stamp_ns - want[0].1.stamp_ns) as f64 * 1e-9;
        let t = |p: &serde_json::Value| p[0].as_f64().unwrap();
        let span_got = t(poses.last().unwrap()) - t(&poses[0]);
        let (rate_rec, rate_got) = (want.len() as f64 / span_rec, poses.len() as f64 / span_got);
        eprintln!("{ns}: {rate_got:.1} poses/s vs {rate_rec:.1} recorded");
        assert!(
            (rate_got / rate_rec - 1.0).abs() < 0.05,
            "{ns}: {rate_got} vs {rate_rec}"
        );
        // the gripper: the recorded open/closed states, in order
        let states = |v: &mut dyn Iterator<Item = bool>| {
            let mut out: Vec<bool> = Vec::new();
            for c in v {
                if out.last() != Some(&c) {
                    out.push(c);
                }
            }
            out
        };
        let rec_states = states(
            &mut want
                .iter()
                .map(|(_, p)| p.gripper < 0.5 || p.buttons & 1 != 0),
        );
        let grip = got["grip"].as_array().unwrap();
        let got_states = states(&mut grip.iter().map(|g| g[1].as_f64().unwrap() < 0.5));
        assert_eq!(
            got_states, rec_states,
            "{ns}: the gripper's states in order"
        );
        if id == 0 {
            assert!(rec_states.contains(&true), "the grasper closes in this bag");
        }
        // /clock: the recorded time, in order, advancing as fast as the wall clock
        let clock = got["clock"].as_array().unwrap();
        assert!(clock.len() > 300, "{ns}: /clock at 100 Hz: {}", clock.len());
        let c = |x: &serde_json::Value| x[1].as_f64().unwrap();
        assert!(
            clock.windows(2).all(|w| c(&w[1]) >= c(&w[0])),
            "{ns}: /clock in order"
        );
        // (best effort, as rclcpp's ClockQoS: the first few may go by before discovery)
        let (first_rec, last_rec) = (
            want[0].0 as f64 * 1e-9,
            want.last().unwrap().0 as f64 * 1e-9,
        );
        assert!(
            (c(&clock[0]) - first_rec).abs() < 0.25,
            "{ns}: /clock starts at the recording's time: {} vs {first_rec}",
            c(&clock[0])
        );
        assert!(
            (c(clock.last().unwrap()) - last_rec).abs() < 0.25,
            "{ns}: /clock ends at the recording's end"
        );
        let ratio =
            (c(clock.last().unwrap()) - c(&clock[0])) / (t(clock.last().unwrap()) - t(&clock[0]));
        eprintln!("{ns}: /clock advances {ratio:.4} s per s");
        assert!(
            (ratio - 1.0).abs() < 0.05,
            "{ns}: /clock at the recorded rate: {ratio}"
        );
    }
}

/// `incise devsim --ros generic`: the virtual device as a ROS 2 driver whose handle is held by a
/// hand model; the rendered force comes back over ROS 2 and pushes the handle back from where
/// the hand aims, by F / k_grip at rest.
#[test]
fn devsim_on_ros2_closes_the_loop_through_the_hand() {
    let _one = common::one_graph();
    let mut nodes = Nodes::new("devsim-ros");
    // a ROS domain of its own (the other tests use pid % 100 + 1 and + 100)
    nodes.env.push((
        "ROS_DOMAIN_ID".into(),
        format!("{}", 210 + std::process::id() % 20),
    ));
    nodes.spawn(&["fem", "sphere", "--surface-hz", "0"]);
    nodes.spawn(&["haptic"]);
    nodes.spawn(&["bridge", "--profile", "generic"]);
    common::held_press(&mut nodes, &["--ros", "generic"], "devsim over ROS 2");
}

/// `incise record --ros-topic`: a ROS 2 topic into the bag beside the incise services, with the
/// standard schema, log time = reception, publish time = the message's stamp.
#[test]
fn the_recorder_records_ros2_topics() {
    let _one = common::one_graph();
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
        common::skip(
            "the_recorder_records_ros2_topics (its Python readers)",
            "PyPI mcap, mcap-ros2-support, rosbags not installed",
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
    let _one = common::one_graph();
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
        let poses = bus.recording_subscriber(topic::TOOL_POSE).unwrap();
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

/// SIGTERM to the bridge mid-press: the real driver renders the last command it got until told
/// otherwise, so the bridge ramps the force down and sends zero before it exits — the omni
/// replica's last force is exactly zero, not the press's.
#[test]
fn a_stopped_bridge_leaves_the_device_at_zero_force() {
    let _one = common::one_graph();
    if !common::cyclone_or_skip("a_stopped_bridge_leaves_the_device_at_zero_force") {
        return;
    }
    let ros_domain = ros_domain(6);
    let dir = tempfile::tempdir().unwrap();
    let summary = dir.path().join("bridge.json");
    let mut nodes = Nodes::new("cyclone-release");
    nodes.env.push(("ROS_DOMAIN_ID".into(), ros_domain.clone()));
    nodes.spawn(&["fem", "sphere", "--surface-hz", "0"]);
    nodes.spawn(&["haptic"]);
    let bridge = nodes.spawn(&[
        "bridge",
        "--profile",
        "omni",
        "--summary",
        summary.to_str().unwrap(),
    ]);
    let replica = common::replica(&ros_domain, &["press", "omni", "--seconds", "7"]);
    std::thread::sleep(Duration::from_secs(5));
    nodes.terminate(bridge);
    let r = common::wait_replica(replica, "omni");
    nodes.stop();
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    eprintln!(
        "omni after the bridge stopped: last {} (peak {} N); bridge released with {} commands",
        r["last"], r["peak_n"], s["release_commands"]
    );
    assert!(
        r["peak_n"].as_f64().unwrap() > 0.05,
        "the press was felt: {r}"
    );
    assert_eq!(
        r["last"],
        serde_json::json!([0.0, 0.0, 0.0]),
        "the driver is left at zero: {r}"
    );
    assert!(
        s["release_commands"].as_u64().unwrap() >= 3,
        "a ramp, not a step: {s}"
    );
}
