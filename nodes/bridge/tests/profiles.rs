//! Device profiles: every built-in one loads; units, axes and limits convert as documented; bad
//! profiles fail naming the key.

use incise_bridge::{ForceMsg, ForceType, Profile, ProfileError};
use incise_msgs::ros::{Header, Pose, PoseStamped, Quaternion, Vector3};

fn pose(x: f64, y: f64, z: f64) -> PoseStamped {
    PoseStamped {
        header: Header::default(),
        pose: Pose {
            position: Vector3 { x, y, z },
            orientation: Quaternion {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w: 1.0,
            },
        },
    }
}

#[test]
fn the_built_in_profiles_speak_their_drivers_topics_and_types() {
    let expect = [
        (
            "generic",
            "incise/tool/pose",
            "incise/tool/wrench",
            ForceType::WrenchStamped,
            3.3,
        ),
        (
            "omni",
            "phantom/pose",
            "phantom/force_feedback",
            ForceType::OmniFeedback,
            3.3,
        ),
        (
            "forcedimension",
            "/fd/ee_pose",
            "/fd/fd_controller/commands",
            ForceType::Float64MultiArray,
            12.0,
        ),
        (
            "touch-wrench",
            "touch0/pose",
            "touch/force_feedback",
            ForceType::WrenchStamped,
            3.3,
        ),
        (
            "forcedimension-omega7",
            "/fd/ee_pose",
            "/fd/fd_controller/commands",
            ForceType::Float64MultiArray,
            12.0,
        ),
        (
            "dvrk-mtm",
            "measured_cp",
            "body/servo_cf",
            ForceType::WrenchStamped,
            5.0,
        ),
        // the earlier name of the dVRK's profile
        (
            "crtk",
            "measured_cp",
            "body/servo_cf",
            ForceType::WrenchStamped,
            5.0,
        ),
    ];
    assert_eq!(expect.len(), incise_bridge::profile::BUILTIN.len());
    for (name, pose_topic, force_topic, ty, limit) in expect {
        let p = Profile::load(name).unwrap();
        assert_eq!(
            (
                p.pose_topic.as_str(),
                p.force_topic.as_str(),
                p.force_type,
                p.max_force
            ),
            (pose_topic, force_topic, ty, limit),
            "{name}"
        );
    }
    assert_eq!(
        ForceType::OmniFeedback.ros_type(),
        ("omni_msgs", "OmniFeedback")
    );
}

#[test]
fn omni_positions_are_metres_and_forces_are_clamped_to_the_device() {
    // omni_state.cpp:246-248 publishes metres
    let p = Profile::load("omni").unwrap();
    let (x, _) = p.pose_to_world(&pose(0.01, -0.02, 0.03)).unwrap();
    assert!((x - nalgebra::Vector3::new(0.01, -0.02, 0.03)).norm() < 1e-12);
    // and subscribes its force reliably, depth 1 (omni_state.cpp:126)
    use incise_bridge::profile::{Durability, Reliability};
    assert_eq!(
        (
            p.qos.force.reliability,
            p.qos.force.durability,
            p.qos.force.depth
        ),
        (Reliability::Reliable, Durability::Volatile, 1)
    );
    let ForceMsg::Omni(m) = p.force_msg(&[0.0, 0.0, 10.0], &[0.0; 3], 0, "map") else {
        panic!("omni feedback")
    };
    assert!((m.force.z - 3.3).abs() < 1e-12, "clamped to 3.3 N: {m:?}");
    let ForceMsg::Omni(m) = p.force_msg(&[f64::NAN, 1.0, 0.0], &[0.0; 3], 0, "map") else {
        panic!()
    };
    assert_eq!(
        (m.force.x, m.force.y, m.force.z),
        (0.0, 0.0, 0.0),
        "non-finite → zero"
    );
}

#[test]
fn forcedimension_gets_one_value_per_interface_in_its_base_frame() {
    // fd_base is world turned by π about z (fd.launch.py:75-78)
    let p = Profile::load("forcedimension").unwrap();
    let ForceMsg::Array(a) = p.force_msg(&[1.0, -2.0, 0.5], &[0.1, 0.0, 0.0], 0, "fd_base") else {
        panic!("array")
    };
    assert_eq!(a.data, vec![-1.0, 2.0, 0.5]);
    assert_eq!(a.layout.dim[0].size, 3);
    let (x, _) = p.pose_to_world(&pose(0.01, 0.02, 0.03)).unwrap();
    assert!((x - nalgebra::Vector3::new(-0.01, -0.02, 0.03)).norm() < 1e-12);
    // the omega.7: seven values, torques (limited to the wrist's) and the gripper's 0
    let p = Profile::load("forcedimension-omega7").unwrap();
    let ForceMsg::Array(a) = p.force_msg(&[1.0, -2.0, 0.5], &[1.0, 0.0, 0.0], 0, "fd_base") else {
        panic!("array")
    };
    assert_eq!(a.data.len(), 7);
    assert_eq!(&a.data[..3], &[-1.0, 2.0, 0.5]);
    assert!((a.data[3] + 0.008).abs() < 1e-12 && a.data[4] == 0.0 && a.data[6] == 0.0);
    assert_eq!(a.layout.dim[0].label, "fx,fy,fz,tx,ty,tz,g");
    // a bad layout names the element
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../config/devices/forcedimension-omega7.toml"
    ))
    .unwrap()
    .replace(r#""tz", "g"]"#, r#""tz", "grip"]"#);
    let e = Profile::parse(&text, "o7.toml").unwrap_err().to_string();
    assert!(e.contains("command_layout[6] = `grip`"), "{e}");
}

#[test]
fn the_dvrk_profile_sets_absolute_orientation_and_names_its_base_per_arm() {
    let p = Profile::load("dvrk-mtm").unwrap();
    assert_eq!(
        p.orientation_absolute_topic.as_deref(),
        Some("body/set_cf_orientation_absolute")
    );
    assert_eq!(p.base_frame_in("/MTMR"), "MTMR_base");
    assert_eq!(p.base_frame_in("/MTML/"), "MTML_base");
    let ForceMsg::Wrench(w) = p.force_msg(&[0.0, 0.0, 1.0], &[0.0; 3], 7, "MTMR_base") else {
        panic!("wrench")
    };
    assert_eq!(w.header.frame_id, "MTMR_base");
    assert_eq!(w.wrench.torque.x, 0.0, "no torque: max_torque 0");
}

#[test]
fn qos_overrides_name_what_is_wrong() {
    use incise_bridge::profile::Reliability;
    let mut p = Profile::load("omni").unwrap();
    p.override_qos("force.reliability=best_effort").unwrap();
    p.override_qos("pose.depth=5").unwrap();
    assert_eq!(p.qos.force.reliability, Reliability::BestEffort);
    assert_eq!(p.qos.pose.depth, 5);
    for (bad, says) in [
        ("force.reliability=maybe", "reliability `maybe`"),
        ("hand.depth=1", "topic `hand`"),
        ("pose.depth=0", "depth `0`"),
        ("pose.colour=red", "key `colour`"),
        ("pose", "TOPIC.KEY=VALUE"),
    ] {
        let e = p.override_qos(bad).unwrap_err().to_string();
        assert!(e.contains(says) && e.contains(bad), "{bad}: {e}");
    }
}

#[test]
fn axes_rotate_poses_in_and_forces_back_out() {
    // a device whose x points along the world's −y and whose y along the world's x
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../config/devices/generic.toml"
    ))
    .unwrap()
    .replace(r#"axes = ["x", "y", "z"]"#, r#"axes = ["y", "-x", "z"]"#);
    let p = Profile::parse(&text, "rotated").unwrap();
    let (x, q) = p.pose_to_world(&pose(1.0, 0.0, 0.0)).unwrap();
    assert!(
        (x - nalgebra::Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12,
        "{x}"
    );
    assert!(q.angle() < 1e-12);
    // the force in world axes comes back in device axes
    let d = p.force_to_device(&[0.0, -1.0, 0.0]);
    assert!(
        (d - nalgebra::Vector3::new(1.0, 0.0, 0.0)).norm() < 1e-12,
        "{d}"
    );
}

#[test]
fn bad_poses_are_refused() {
    let p = Profile::load("generic").unwrap();
    assert!(p.pose_to_world(&pose(f64::NAN, 0.0, 0.0)).is_none());
    assert!(p.pose_to_world(&pose(1e9, 0.0, 0.0)).is_none());
    let mut zero_q = pose(0.0, 0.0, 0.0);
    zero_q.pose.orientation.w = 0.0;
    assert!(p.pose_to_world(&zero_q).is_none());
}

#[test]
fn bad_profiles_fail_naming_the_key() {
    let generic = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../config/devices/generic.toml"
    ))
    .unwrap();
    let cases = [
        (
            generic.replace("max_force = 3.3", "max_force = -1"),
            "max_force",
        ),
        (
            generic.replace(r#"axes = ["x", "y", "z"]"#, r#"axes = ["x", "x", "z"]"#),
            "axes",
        ),
        (
            generic.replace(r#"axes = ["x", "y", "z"]"#, r#"axes = ["x", "y", "w"]"#),
            "axes[2]",
        ),
        (
            generic.replace(r#"axes = ["x", "y", "z"]"#, r#"axes = ["-x", "y", "z"]"#),
            "not a rotation",
        ),
        (
            generic.replace("position_scale = 1.0", "position_scale = 0"),
            "position_scale",
        ),
        (generic.replace("wrench_stamped", "wrench"), "force_type"),
        (generic.clone() + "extra = 1\n", "extra"),
    ];
    for (text, key) in cases {
        let e = Profile::parse(&text, "test.toml").unwrap_err().to_string();
        assert!(
            e.contains("test.toml") && e.contains(key),
            "`{key}` in: {e}"
        );
    }
    assert!(matches!(
        Profile::load("no-such-device"),
        Err(ProfileError::Unknown(_))
    ));
}

#[test]
fn topic_names_resolve_against_the_namespace() {
    use incise_bridge::node::topic_name;
    let dds = |ns: &str, t: &str| {
        let n = topic_name(ns, t).unwrap();
        (n.is_absolute(), format!("{n:?}"))
    };
    // relative names join the namespace; absolute ones stay
    assert!(dds("/", "phantom/pose").0);
    assert!(format!("{:?}", topic_name("/", "phantom/pose").unwrap()).contains("phantom"));
    assert!(format!("{:?}", topic_name("/MTMR", "measured_cp").unwrap()).contains("MTMR"));
    assert!(!format!("{:?}", topic_name("/MTMR", "/fd/ee_pose").unwrap()).contains("MTMR"));
    assert!(topic_name("/", "bad//name").is_err());
    // the generic profile's topics are relative: /incise/tool/pose by default, one per device
    // in their namespaces
    let generic = Profile::load("generic").unwrap();
    assert_eq!(
        format!("{:?}", topic_name("/", &generic.pose_topic).unwrap()),
        format!("{:?}", topic_name("/", "/incise/tool/pose").unwrap())
    );
    assert_eq!(
        format!("{:?}", topic_name("/left", &generic.pose_topic).unwrap()),
        format!("{:?}", topic_name("/", "/left/incise/tool/pose").unwrap())
    );
}

#[test]
fn world_to_device_inverts_the_pose_mapping() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../config/devices/omni.toml"
    ))
    .unwrap()
    .replace(r#"axes = ["x", "y", "z"]"#, r#"axes = ["y", "-x", "z"]"#);
    let p = Profile::parse(&text, "rotated omni").unwrap();
    let (x, _) = p.pose_to_world(&pose(12.0, -3.0, 40.0)).unwrap();
    let d = p.world_to_device(&x);
    assert!(
        (d - nalgebra::Vector3::new(12.0, -3.0, 40.0)).norm() < 1e-9,
        "{d}"
    );
}

#[test]
fn grasper_topics_map_buttons_and_gripper_angles() {
    use incise_bridge::profile::GripType;
    use incise_msgs::ros::{JointState, OmniButtonEvent};
    let omni = Profile::load("omni").unwrap();
    let g = omni.grip.as_ref().expect("omni reports its buttons");
    assert_eq!(
        (g.topic.as_str(), g.kind),
        ("phantom/button", GripType::OmniButtons)
    );
    let b = |grey, white| {
        Profile::buttons_of(&OmniButtonEvent {
            grey_button: grey,
            white_button: white,
        })
    };
    assert_eq!((b(0, 0), b(1, 0), b(0, 1), b(1, 1)), (0, 1, 2, 3));
    let crtk = Profile::load("dvrk-mtm").unwrap();
    assert_eq!(crtk.grip.as_ref().unwrap().kind, GripType::JointState);
    let js = |p: Vec<f64>| JointState {
        position: p,
        ..Default::default()
    };
    assert_eq!(crtk.opening_of(&js(vec![0.5])), Some(0.5));
    assert_eq!(crtk.opening_of(&js(vec![2.0])), Some(1.0));
    assert_eq!(crtk.opening_of(&js(vec![-0.1])), Some(0.0));
    assert_eq!(crtk.opening_of(&js(vec![])), None);
    assert_eq!(crtk.opening_of(&js(vec![f64::NAN])), None);
    assert!(Profile::load("generic").unwrap().grip.is_none());
    let fd = Profile::load("forcedimension").unwrap();
    assert_eq!(
        fd.grip.as_ref().map(|g| (g.topic.as_str(), g.kind)),
        Some(("/fd/button_state", GripType::Bool))
    );
    let base = "pose_topic = \"p\"\nforce_topic = \"f\"\nforce_type = \"wrench_stamped\"\nposition_scale = 1.0\naxes = [\"x\", \"y\", \"z\"]\nmax_force = 3.0\nbase_frame = \"world\"\n";
    for (extra, expect) in [
        (
            "grip_topic = \"g\"\n",
            "grip_topic and grip_type go together",
        ),
        ("grip_open = 1.0\n", "grip_open without grip_topic"),
        (
            "grip_topic = \"g\"\ngrip_type = \"joint_state\"\ngrip_open = -1.0\n",
            "grip_open = -1",
        ),
        ("grip_topic = \"g\"\ngrip_type = \"pedal\"\n", "pedal"),
    ] {
        let e = Profile::parse(&format!("{base}{extra}"), "bad.toml")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(expect) && e.contains("bad.toml"),
            "`{e}` should say `{expect}`"
        );
    }
}

#[test]
fn dds_matches_a_reader_only_with_a_writer_that_offers_at_least_what_it_asks() {
    use incise_bridge::profile::{unmatched, Durability as D, Reliability as R};
    // omni's reliable force subscription against a best-effort force: never matched
    assert_eq!(
        unmatched((R::BestEffort, D::Volatile), (R::Reliable, D::Volatile)),
        Some("reliability")
    );
    assert_eq!(
        unmatched((R::Reliable, D::Volatile), (R::Reliable, D::TransientLocal)),
        Some("durability")
    );
    // a best-effort, volatile reader (the bridge's poses) matches any writer
    for offer in [
        (R::Reliable, D::TransientLocal),
        (R::BestEffort, D::Volatile),
    ] {
        assert_eq!(unmatched(offer, (R::BestEffort, D::Volatile)), None);
    }
}

/// The bridge's configuration as a graph or a recording writes it: back from JSON the same, and
/// built into the running configuration with its profile loaded and its overrides applied; a
/// profile that does not exist is named.
#[test]
fn a_bridge_setup_round_trips_and_builds_its_profile() {
    use incise_bridge::profile::Reliability;
    use incise_bridge::viz::{ToolShape, VizConfig};
    use incise_bridge::BridgeSetup;
    let setup = BridgeSetup {
        profile: "omni".into(),
        qos: vec!["force.reliability=best_effort".into()],
        namespace: "/left".into(),
        domain_id: 7,
        interface: None,
        tool_id: 1,
        pose_timeout: std::time::Duration::from_millis(50),
        fade: std::time::Duration::from_millis(10),
        viz: VizConfig {
            tool_shapes: vec![ToolShape::Sphere {
                centre: [0.0, 0.0, 0.01],
                radius: 0.004,
            }],
            ..VizConfig::default()
        },
    };
    let text = serde_json::to_string(&setup).unwrap();
    let back: BridgeSetup = serde_json::from_str(&text).unwrap();
    assert_eq!(back, setup);
    let cfg = back.config().unwrap();
    assert_eq!(cfg.profile, {
        let mut p = Profile::load("omni").unwrap();
        p.override_qos("force.reliability=best_effort").unwrap();
        p
    });
    assert_eq!(cfg.profile.qos.force.reliability, Reliability::BestEffort);
    assert_eq!((cfg.namespace.as_str(), cfg.tool_id), ("/left", 1));
    let e = BridgeSetup {
        profile: "phantom-omni-9".into(),
        ..setup
    }
    .config()
    .unwrap_err()
    .to_string();
    assert!(e.contains("phantom-omni-9"), "{e}");
}
