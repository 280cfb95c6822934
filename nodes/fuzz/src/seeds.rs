//! The seed corpus: small valid inputs of every reader, made by incise's own writers and taken
//! from the shipped scenes (`incise-fuzz seeds -c fuzz/corpus` writes them; the repository keeps
//! the result, which campaigns start from).

use crate::Target;
use incise_fem::nifti::{self, LabelType};
use incise_msgs::{ros, shm};
use incise_recorder::bag::{qos_yaml, BagWriter, ChannelSpec};
use incise_recorder::cdr;
use std::path::Path;

/// Named seeds of `target`. `repo`: the repository root (for the shipped scenes).
pub fn seeds(target: Target, repo: &Path) -> anyhow::Result<Vec<(String, Vec<u8>)>> {
    Ok(match target {
        Target::Nifti => nifti_seeds(),
        Target::Scene => {
            let mut out = Vec::new();
            let mut files: Vec<_> = std::fs::read_dir(repo.join("config"))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "toml"))
                .filter(|p| !p.file_name().unwrap().to_string_lossy().starts_with("graph"))
                .collect();
            files.sort();
            for p in files {
                let name = p.file_name().unwrap().to_string_lossy().into_owned();
                out.push((name, std::fs::read(&p)?));
            }
            out
        }
        Target::ToolPath => vec![
            ("press.csv".into(), b"# t, x, y, z\n0.0, 0.05, 0.04, 0.12\n1.0, 0.05, 0.04, 0.08\n".to_vec()),
            (
                "rotating.csv".into(),
                b"0 0 0 0.1 0 0 0 1\n0.5, 0.01, 0, 0.09, 0, 0, 0.3826834, 0.9238795\n1.5, 0.02, 0, 0.08, 0, 0.7071068, 0, 0.7071068 # turned\n".to_vec(),
            ),
            (
                "grasp.csv".into(),
                b"0, 0, 0, 0.1, 1\n1, 0, 0, 0.09, 0.2\n2, 0.01, 0, 0.09, 0, 0, 0, 1, 0\n".to_vec(),
            ),
        ],
        Target::Mcap => mcap_seeds()?,
        Target::Cdr => cdr_seeds()?,
    })
}

fn nifti_seeds() -> Vec<(String, Vec<u8>)> {
    let mut v =
        incise_fem::LabelVolume::new([6, 5, 4], [1e-3, 2e-3, 3e-3], incise_fem::Frame::identity())
            .expect("a small volume");
    for (i, l) in v.labels.iter_mut().enumerate() {
        *l = [0, 1, 1, 2, 7][i % 5];
    }
    let mut out = Vec::new();
    for (ty, name) in [
        (LabelType::U8, "u8.nii"),
        (LabelType::I16, "i16.nii"),
        (LabelType::U16, "u16.nii"),
        (LabelType::I32, "i32.nii"),
        (LabelType::F32, "f32.nii"),
        (LabelType::F64, "f64.nii"),
    ] {
        out.push((name.to_string(), nifti::to_bytes(&v, ty)));
    }
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    std::io::Write::write_all(&mut gz, &out[1].1).expect("gzip in memory");
    out.push(("i16.nii.gz".into(), gz.finish().expect("gzip in memory")));
    out
}

fn pose(i: u64) -> shm::ToolPose {
    shm::ToolPose {
        seq: i,
        stamp_ns: 1_000_000 * i,
        position: [0.01 * i as f64, -0.5, 1e-3],
        orientation: [0.0, 0.0, 0.0, 1.0],
        ..Default::default()
    }
}

fn cdr_seeds() -> anyhow::Result<Vec<(String, Vec<u8>)>> {
    let mut model = shm::ContactModel {
        seq: 3,
        n_contacts: 2,
        ..Default::default()
    };
    model.contacts[1].depth = 1e-3;
    let surface = shm::Surface {
        seq: 1,
        triangles: vec![shm::SurfaceTriangle {
            vertices: [[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
            label: 1,
        }],
        ..Default::default()
    };
    let joint = ros::JointState {
        name: vec!["gripper".into()],
        position: vec![0.4],
        ..Default::default()
    };
    let identity = ros::Quaternion {
        x: 0.0,
        y: 0.0,
        z: 0.0,
        w: 1.0,
    };
    let header = ros::Header {
        stamp: ros::Time::from_ns(1_700_000_000_000_000_000),
        frame_id: "world".into(),
    };
    let tf = ros::TFMessage {
        transforms: vec![ros::TransformStamped {
            header: header.clone(),
            child_frame_id: "incise_tool_0".into(),
            transform: ros::Transform {
                translation: ros::Vector3 {
                    x: 0.1,
                    y: 0.0,
                    z: 0.2,
                },
                rotation: identity,
            },
        }],
    };
    let pose_stamped = ros::PoseStamped {
        header,
        pose: ros::Pose {
            position: ros::Vector3 {
                x: 0.01,
                y: 0.02,
                z: 0.03,
            },
            orientation: identity,
        },
    };
    let marker = ros::MarkerArray {
        markers: vec![ros::Marker::new(ros::Header::default(), "incise", 0, 11)],
    };
    // the first byte picks the type (crate::cdr_round_trip)
    let typed: Vec<(&str, Vec<u8>)> = vec![
        ("tool_pose", cdr::encode(&pose(1))?),
        ("tool_wrench", cdr::encode(&shm::ToolWrench::default())?),
        ("contact_model", cdr::encode(&model)?),
        ("sim_stats", cdr::encode(&shm::SimStats::default())?),
        ("surface", cdr::encode(&surface)?),
        ("pose_stamped", cdr::encode(&pose_stamped)?),
        (
            "wrench_stamped",
            cdr::encode(&ros::WrenchStamped::default())?,
        ),
        ("omni_feedback", cdr::encode(&ros::OmniFeedback::default())?),
        ("joint_state", cdr::encode(&joint)?),
        (
            "float64_multi_array",
            cdr::encode(&ros::Float64MultiArray {
                data: vec![1.0, 2.0, 3.0],
                ..Default::default()
            })?,
        ),
        ("tf_message", cdr::encode(&tf)?),
        ("marker_array", cdr::encode(&marker)?),
    ];
    Ok(typed
        .into_iter()
        .enumerate()
        .map(|(i, (name, b))| {
            let mut v = vec![i as u8];
            v.extend(b);
            (format!("{i:02}-{name}.cdr"), v)
        })
        .collect())
}

fn mcap_seeds() -> anyhow::Result<Vec<(String, Vec<u8>)>> {
    let dir = tempfile::tempdir()?;
    let mut out = Vec::new();
    for (name, finish) in [("small.mcap", true), ("unfinished.mcap", false)] {
        let path = dir.path().join(name);
        let mut w = BagWriter::create(&path)?;
        for (_, topic, ty) in incise_recorder::node::CHANNELS {
            w.add_channel(&ChannelSpec {
                topic: topic.into(),
                ros_type: ty.into(),
                qos: qos_yaml(true, 16),
            })?;
        }
        w.metadata(
            "incise",
            [("scene".to_string(), "sphere".to_string())]
                .into_iter()
                .collect(),
        )?;
        for i in 1..=30u64 {
            w.write("/incise/tool/pose", i, i, &cdr::encode(&pose(i))?)?;
            let f = shm::ToolWrench {
                seq: i,
                force: [0.0, 0.0, 0.1 * i as f64],
                ..Default::default()
            };
            w.write("/incise/tool/wrench", i, i, &cdr::encode(&f)?)?;
            if i % 10 == 0 {
                let m = shm::ContactModel {
                    seq: i / 10,
                    ..Default::default()
                };
                w.write("/incise/sim/contact", i, i, &cdr::encode(&m)?)?;
                w.flush()?;
            }
        }
        if finish {
            w.finish()?;
        } else {
            std::mem::forget(w);
        }
        out.push((name.to_string(), std::fs::read(&path)?));
    }
    Ok(out)
}
