//! `incise replay`: a bag's poses again with their timing (the bus, or each device's ROS 2
//! driver), or `--lockstep`: its nodes re-run on the recorded inputs, compared bit for bit
//! ([`incise_recorder::replay`]).

use anyhow::{bail, Context, Result};
use clap::Args;
use incise_msgs::bus::Bus;
use incise_msgs::shm::{topic, ContactModel, ToolPose, ToolWrench};
use incise_recorder::read;
use incise_recorder::replay::{self, decode_all, decode_timed};
use std::path::PathBuf;

#[derive(Args)]
pub struct ReplayArgs {
    pub file: PathBuf,
    /// Playback speed (2 = twice as fast).
    #[arg(long, default_value_t = 1.0, value_parser = incise_launch::flags::speed, allow_hyphen_values = true)]
    pub rate: f64,
    /// Start this many seconds into the recording.
    #[arg(long, default_value_t = 0.0, value_parser = incise_launch::flags::seconds, allow_hyphen_values = true)]
    pub start: f64,
    /// Start over at the end (until Ctrl-C).
    #[arg(long = "loop")]
    pub repeat: bool,
    #[command(flatten)]
    pub ros: crate::ros_device::RosDeviceArgs,
    /// Re-simulate the session's haptic loop from the recorded inputs and compare each force with
    /// the recorded one, bit for bit (no playback).
    #[arg(long)]
    pub lockstep: bool,
    /// Lockstep on a damaged or cut bag: compare what could be read (without it, a bag with an
    /// unreadable part is an error: a re-run past a gap does not see what was lost).
    #[arg(long, requires = "lockstep")]
    pub allow_partial: bool,
    #[arg(long)]
    pub json: bool,
}

pub fn replay(a: ReplayArgs) -> Result<()> {
    if a.lockstep {
        return lockstep(&a);
    }
    incise_launch::install_stop_handler();
    let (timed, info) = decode_timed::<ToolPose>(&a.file, "/incise/tool/pose")?;
    let Some((_, first)) = timed.first() else {
        bail!(
            "{}: no tool poses (/incise/tool/pose) to replay",
            a.file.display()
        );
    };
    let t0 = timed
        .iter()
        .map(|(_, p)| p.stamp_ns)
        .min()
        .unwrap_or(first.stamp_ns);
    let start_ns = t0 + (a.start * 1e9) as u64;
    // in the order they were sampled (two devices interleave)
    let mut poses: Vec<(u64, ToolPose)> = timed
        .into_iter()
        .filter(|(_, p)| p.stamp_ns >= start_ns)
        .collect();
    poses.sort_by_key(|(_, p)| p.stamp_ns);
    anyhow::ensure!(
        !poses.is_empty(),
        "--start {}: the recording's poses end before that",
        a.start
    );
    let bus = Bus::new("incise-replay")?;
    let stop = incise_launch::stopped;
    let (played, ros) = match &a.ros.profile {
        None => {
            let mut sink = replay::BusSink::new(bus.waking_publisher(topic::TOOL_POSE)?);
            (
                replay::timed(&poses, a.rate, a.repeat, &mut sink, &stop),
                None,
            )
        }
        Some(profile) => {
            let mut sink = RosSink {
                devices: ros_drivers(&a, &info, profile, &poses)?,
                clock: incise_bridge::device::ReplayClock::new(
                    incise_bridge::dds::domain_id_from_env()?,
                    a.ros.interface,
                )?,
                next_clock: 0,
                clocks: 0,
            };
            let played = replay::timed(&poses, a.rate, a.repeat, &mut sink, &stop);
            (played, Some(sink))
        }
    };
    let devices: Vec<serde_json::Value> = ros.as_ref().map_or(Vec::new(), |r| {
        r.devices
            .iter()
            .map(|(id, d)| {
                serde_json::json!({"tool_id": id, "profile": d.profile.name,
                    "namespace": d.namespace, "poses_sent": d.poses_sent})
            })
            .collect()
    });
    let summary = serde_json::json!({ "poses_sent": played.poses_sent,
        "poses_not_sent": played.poses_not_sent, "rate": a.rate, "start_s": a.start,
        "clock_sent": ros.as_ref().map_or(0, |r| r.clocks), "devices": devices });
    if a.json {
        println!("{summary}");
    } else {
        eprintln!(
            "replayed {} poses from {}",
            played.poses_sent,
            a.file.display()
        );
    }
    Ok(())
}

/// A ROS 2 replay: one driver per recorded device (by tool id), and `/clock` at 100 Hz of
/// recorded time (what `ros2 bag play --clock 100` gives).
struct RosSink {
    devices: Vec<(u32, incise_bridge::device::RosDevice)>,
    clock: incise_bridge::device::ReplayClock,
    next_clock: u64,
    clocks: u64,
}

impl replay::PoseSink for RosSink {
    fn send(&mut self, ros_ns: u64, p: &ToolPose) -> Result<(), incise_msgs::bus::SendError> {
        const CLOCK_EVERY_NS: u64 = 10_000_000;
        if ros_ns >= self.next_clock {
            self.next_clock = ros_ns + CLOCK_EVERY_NS;
            self.clock.publish(ros_ns as i64);
            self.clocks += 1;
        }
        if let Some((_, dev)) = self.devices.iter_mut().find(|(id, _)| *id == p.tool_id) {
            let q = incise_msgs::quat::from_xyzw(p.orientation);
            dev.take_forces();
            dev.send_grip(p.gripper, p.buttons);
            dev.send_full_pose(&nalgebra::Vector3::from(p.position), &q);
        }
        Ok(())
    }
}

/// The drivers a ROS replay plays: one per recorded device (tool id), each with its scene tool's
/// profile and namespace (from the bag's scene) unless `--ros PROFILE` / `--namespace` say
/// otherwise.
fn ros_drivers(
    a: &ReplayArgs,
    info: &read::BagContents,
    profile: &str,
    poses: &[(u64, ToolPose)],
) -> Result<Vec<(u32, incise_bridge::device::RosDevice)>> {
    let mut ids: Vec<u32> = poses.iter().map(|(_, p)| p.tool_id).collect();
    ids.sort_unstable();
    ids.dedup();
    let scene = crate::bag::bag_scene(info);
    let tools = match scene {
        Some(Ok(sc)) => sc.tools,
        Some(Err(e)) if profile == crate::ros_device::SCENE_PROFILES => {
            bail!("{}: --ros without a profile takes each tool's from the bag's scene, which does not load: {e}", a.file.display())
        }
        _ => Vec::new(),
    };
    let domain = incise_bridge::dds::domain_id_from_env()?;
    let mut devices = Vec::new();
    let mut topics = std::collections::BTreeMap::new();
    for id in ids {
        let tool = match tools.as_slice() {
            [one] => Some(one),
            all => all.iter().find(|t| t.id == id),
        };
        let name = if profile == crate::ros_device::SCENE_PROFILES {
            tool.map(|t| t.profile.clone())
                .unwrap_or_else(|| "generic".into())
        } else {
            profile.to_string()
        };
        let namespace = a
            .ros
            .namespace
            .clone()
            .or_else(|| tool.map(|t| t.namespace.clone()))
            .unwrap_or_else(|| "/".into());
        let p = incise_bridge::Profile::load(&name)?;
        let pose_topic = incise_bridge::node::topic_name(&namespace, &p.pose_topic)?.to_string();
        if let Some(other) = topics.insert(pose_topic.clone(), id) {
            bail!("tools {other} and {id} would both publish {pose_topic}: give each device its own namespace (the scene's [[tool]] namespace, or replay one with --namespace)");
        }
        devices.push((
            id,
            incise_bridge::device::RosDevice::new(p, &namespace, domain, a.ros.interface)?,
        ));
    }
    Ok(devices)
}

/// `incise replay --lockstep`: the haptic loop re-run on the recorded inputs. Each recorded force
/// says which newest pose and contact model had been offered when it was computed, and when
/// (its stamp); offering the recorded poses and models up to those at that time and ticking the
/// core must give the same force, bit for bit, on the same binary.
fn lockstep(a: &ReplayArgs) -> Result<()> {
    let (wrenches, info) = decode_all::<ToolWrench>(&a.file, "/incise/tool/wrench")?;
    let lost = info.lost();
    if let (Some(lost), false) = (&lost, a.allow_partial) {
        bail!(
            "{}: the bag is damaged — {lost}; lockstep would compare only what could be read, and \
             a re-run past a gap does not see what was lost (`incise bag info` shows the damage; \
             --allow-partial compares what could be read)",
            a.file.display()
        );
    }
    let (poses, _) = decode_all::<ToolPose>(&a.file, "/incise/tool/pose")?;
    let (models, _) = decode_all::<ContactModel>(&a.file, "/incise/sim/contact")?;
    anyhow::ensure!(
        !wrenches.is_empty(),
        "{}: no forces (/incise/tool/wrench) to compare with",
        a.file.display()
    );
    let recorded_json = |key: &str| info.metadata.get("incise").and_then(|m| m.get(key));
    let recorded_args = |key: &str| -> Result<Vec<String>> {
        match info.metadata.get("incise").and_then(|m| m.get(key)) {
            Some(j) => serde_json::from_str(j).with_context(|| {
                format!("{}: metadata {key} is not a JSON list", a.file.display())
            }),
            None => Ok(Vec::new()),
        }
    };
    // the loop's cores as recorded (typed), or as an older recording's argv rebuilds them
    let args = recorded_args("haptic_args")?;
    let (setup, configured_from) = match recorded_json("haptic_config") {
        Some(j) => (
            serde_json::from_str::<incise_haptic::HapticSetup>(j)
                .with_context(|| format!("{}: metadata haptic_config", a.file.display()))?,
            "haptic_config",
        ),
        None => {
            let h = crate::haptic::haptic_args_of(&args)
                .with_context(|| format!("{}: recorded haptic_args", a.file.display()))?;
            (crate::haptic::haptic_setup(&h)?, "haptic_args")
        }
    };
    let haptic = replay::lockstep_haptic(&wrenches, &poses, &models, &setup);
    // the fem: every recorded step re-run at the pose its contact model was computed for
    let fem_setup = match recorded_json("fem_config") {
        Some(j) => Some((
            serde_json::from_str::<crate::fem::FemSetup>(j)
                .with_context(|| format!("{}: metadata fem_config", a.file.display()))?,
            "fem_config",
        )),
        None => {
            let fem_args = recorded_args("fem_args")?;
            if fem_args.is_empty() {
                None
            } else {
                let f = crate::fem::fem_args_of(&fem_args)
                    .with_context(|| format!("{}: recorded fem_args", a.file.display()))?;
                // argv was recorded before the typed configuration, before cutting modes and
                // before blade sides were kept
                let setup = crate::fem::FemSetup {
                    cut_mode: crate::fem::removal_before_modes(),
                    keep_sides: false,
                    ..crate::fem::FemSetup::of(&f)
                };
                Some((setup, "fem_args"))
            }
        }
    };
    let fem = match &fem_setup {
        Some((setup, from)) if !models.is_empty() => {
            let mut r = lockstep_fem(setup, &models, &poses)?;
            r["configured_from"] = (*from).into();
            r
        }
        _ => {
            serde_json::json!({ "skipped": "no contact models, or no fem_config / fem_args in the metadata (record with `incise run --record`)" })
        }
    };
    let fem_identical = fem["identical"].as_bool().unwrap_or(true);
    let first_diff = haptic.first_difference;
    let compared = haptic.forces_compared;
    let report = serde_json::json!({
        "file": a.file.display().to_string(),
        "fem": fem,
        "forces_compared": compared,
        "forces_faded": haptic.forces_faded,
        "forces_recorded": wrenches.len(),
        "identical": first_diff.is_none(),
        "first_difference": first_diff,
        "haptic_args": args,
        "configured_from": configured_from,
        "partial": lost,
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        match &first_diff {
            None => println!(
                "{}: {} haptic forces re-simulated, all bit-identical to the recording",
                a.file.display(),
                compared
            ),
            Some(d) => println!(
                "{}: haptic: first difference: {}",
                a.file.display(),
                serde_json::to_string(d)?
            ),
        }
        println!("{}: fem: {}", a.file.display(), report["fem"]);
    }
    if let Some(lost) = &lost {
        eprintln!("{}: partial: {lost}", a.file.display());
    }
    if first_diff.is_some() || !fem_identical {
        bail!("lockstep replay differs from the recording");
    }
    Ok(())
}

/// The fem re-run step by step ([`replay::lockstep_fem`]) on the tissue `setup` builds, each
/// tool driven as the fem drove it; the report, with the voxels the re-run cut.
fn lockstep_fem(
    setup: &crate::fem::FemSetup,
    models: &[ContactModel],
    poses: &[ToolPose],
) -> Result<serde_json::Value> {
    let (_, mut tissue, _) = setup.build()?;
    let tools = tissue.tools.len();
    let r = replay::lockstep_fem(models, poses, tools, &mut |drives, recorded| {
        for (t, d) in tissue.tools.iter_mut().zip(drives) {
            match d {
                replay::Drive::Device(p) => {
                    t.drive(incise_fem::node::pose_of(p), p.gripper, p.buttons)
                }
                replay::Drive::Stay(m) => t.drive(
                    incise_fem::tool::Pose {
                        position: nalgebra::Vector3::from(m.position),
                        rotation: incise_msgs::quat::from_xyzw_unchecked(m.orientation),
                    },
                    1.0,
                    0,
                ),
            }
        }
        tissue.step_tools()?;
        Ok::<_, anyhow::Error>(
            recorded
                .iter()
                .enumerate()
                .map(|(i, m)| {
                    let mut again = tissue
                        .tools
                        .get(i)
                        .map_or(tissue.model(), |t| &t.model)
                        .to_msg(m.seq, m.stamp_ns, m.tool_id, tissue.sim.steps);
                    // the input the step was given, not something it computes
                    again.pose_seq = m.pose_seq;
                    again
                })
                .collect(),
        )
    })?;
    let mut v = serde_json::to_value(&r)?;
    if r.identical {
        v["voxels_cut"] = tissue.removed_voxels.into();
    }
    Ok(v)
}
