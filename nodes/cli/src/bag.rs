//! `incise record`, `incise bag info|repair`, `incise replay`: sessions as MCAP files.

use anyhow::{anyhow, bail, Context, Result};
use clap::{Args, Subcommand};
use incise_msgs::bus::Bus;
use incise_msgs::shm::{topic, ContactModel, ToolPose, ToolWrench};
use incise_recorder::replay::{self, decode_all, decode_timed};
use incise_recorder::{cdr, read};
use std::collections::BTreeMap;
use std::path::PathBuf;

#[derive(Args)]
pub struct RecordArgs {
    /// The bag to write (MCAP, ROS 2 profile).
    #[arg(short, long)]
    pub output: PathBuf,
    #[arg(long)]
    pub duration: Option<f64>,
    /// The scene of the session: its name and TOML go into the bag's metadata.
    #[arg(long)]
    pub scene: Option<String>,
    /// Extra metadata, `key=value` (repeatable).
    #[arg(long = "meta")]
    pub meta: Vec<String>,
    /// Also record this ROS 2 topic, `NAME:package/msg/Type` (repeatable; `ROS_DOMAIN_ID`
    /// honoured; types: incise_bridge::tap::SUPPORTED).
    #[arg(long = "ros-topic")]
    pub ros_topics: Vec<String>,
    /// Let DDS use this interface address instead of loopback only (with --ros-topic).
    #[arg(long)]
    pub interface: Option<std::net::IpAddr>,
}

/// ROS 2 topics into the bag: the bridge's tap, its messages re-encoded as CDR.
struct RosTopics(incise_bridge::tap::RosTap);

impl incise_recorder::node::Tap for RosTopics {
    fn channels(&self) -> Vec<incise_recorder::ChannelSpec> {
        self.0
            .topics()
            .into_iter()
            .map(|(topic, ros_type)| incise_recorder::ChannelSpec {
                topic,
                ros_type,
                // what the recorder subscribed with; the publishers' own offers are not known
                qos: incise_recorder::bag::qos_yaml(false, 256),
            })
            .collect()
    }

    fn drain(&mut self, f: &mut incise_recorder::node::TapSink) {
        use incise_bridge::tap::TapMsg;
        self.0.drain(&mut |topic, received, m| {
            let stamp = |h: &incise_msgs::ros::Header| h.stamp.to_ns().max(0) as u64;
            let (publish, data) = match &m {
                TapMsg::Pose(m) => (Some(stamp(&m.header)), cdr::encode(m)),
                TapMsg::Wrench(m) => (Some(stamp(&m.header)), cdr::encode(m)),
                TapMsg::Omni(m) => (None, cdr::encode(m)),
                TapMsg::Array(m) => (None, cdr::encode(m)),
                TapMsg::Tf(m) => (
                    m.transforms.first().map(|t| stamp(&t.header)),
                    cdr::encode(m),
                ),
                TapMsg::Diagnostics(m) => (Some(stamp(&m.header)), cdr::encode(m)),
            };
            let log = received.max(0) as u64;
            if let Ok(data) = data {
                f(topic, log, publish.unwrap_or(log), data);
            }
        });
    }
}

/// `incise record`: every incise service on the bus into a bag, until Ctrl-C / SIGTERM or the
/// duration. Prints the messages written per topic (JSON, on stderr) at the end.
pub fn record(a: RecordArgs) -> Result<()> {
    crate::nodes::install_stop_handler();
    let mut meta = BTreeMap::new();
    if let Some(s) = &a.scene {
        meta.insert("scene".to_string(), s.clone());
        let text = incise_fem::scene::source_text(s)
            .ok_or_else(|| anyhow!("--scene {s}: no such file and not a built-in scene"))?;
        meta.insert("scene_toml".to_string(), text);
    }
    for kv in &a.meta {
        let (k, v) = kv
            .split_once('=')
            .ok_or_else(|| anyhow!("--meta `{kv}`: expected key=value"))?;
        meta.insert(k.to_string(), v.to_string());
    }
    meta.insert(
        "command".into(),
        std::env::args().collect::<Vec<_>>().join(" "),
    );
    meta.insert("machine".into(), incise_bench::stats::machine());
    let mut topics = Vec::new();
    for t in &a.ros_topics {
        let (name, ty) = t
            .split_once(':')
            .ok_or_else(|| anyhow!("--ros-topic `{t}`: expected NAME:package/msg/Type"))?;
        topics.push((name.to_string(), ty.to_string()));
    }
    let mut tap = if topics.is_empty() {
        None
    } else {
        Some(RosTopics(incise_bridge::tap::RosTap::new(
            incise_bridge::dds::domain_id_from_env()?,
            a.interface,
            &topics,
        )?))
    };
    let bus = Bus::new("incise-record")?;
    let done = crate::nodes::until(a.duration);
    let tap_ref = tap
        .as_mut()
        .map(|t| t as &mut dyn incise_recorder::node::Tap);
    let counts = incise_recorder::node::record(&bus, &a.output, meta, tap_ref, &done)
        .with_context(|| format!("recording to {}", a.output.display()))?;
    // stderr: in `incise run --record … --json` stdout is the run's report
    eprintln!(
        "recorded {}: {}",
        a.output.display(),
        serde_json::to_string(&counts)?
    );
    Ok(())
}

#[derive(Subcommand)]
pub enum BagCommand {
    /// Channels, types, counts, rates and duration of a bag (any MCAP file).
    Info {
        file: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Rewrite the readable part of an unfinished or damaged bag as a complete one.
    Repair {
        input: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
    },
}

pub fn bag(c: BagCommand) -> Result<()> {
    match c {
        BagCommand::Info { file, json } => {
            let info = read::info(&file)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&info)?);
                return Ok(());
            }
            println!(
                "{}: profile `{}`, {} messages over {:.3} s{}",
                info.path,
                info.profile,
                info.messages,
                info.duration_s,
                if info.complete {
                    String::new()
                } else {
                    format!(
                        " — unfinished or damaged, read up to: {} (`incise bag repair` rewrites it)",
                        info.stopped_early.as_deref().unwrap_or("the end of the data")
                    )
                }
            );
            println!(
                "{:<28} {:<36} {:>9} {:>10}",
                "topic", "type", "count", "rate Hz"
            );
            for c in &info.channels {
                println!(
                    "{:<28} {:<36} {:>9} {:>10.1}",
                    c.topic, c.schema, c.count, c.rate_hz
                );
            }
            for (name, kv) in &info.metadata {
                let keys: Vec<&str> = kv.keys().map(|k| k.as_str()).collect();
                println!("metadata `{name}`: {}", keys.join(", "));
            }
            Ok(())
        }
        BagCommand::Repair { input, output } => {
            let r = read::repair(&input, &output)?;
            eprintln!(
                "{}: {} messages on {} channels rewritten to {}{}",
                input.display(),
                r.messages,
                r.channels.len(),
                output.display(),
                r.stopped_early
                    .map(|e| format!(" (the rest unreadable: {e})"))
                    .unwrap_or_default()
            );
            Ok(())
        }
    }
}

#[derive(Args)]
pub struct ReplayArgs {
    pub file: PathBuf,
    /// Playback speed (2 = twice as fast).
    #[arg(long, default_value_t = 1.0)]
    pub rate: f64,
    /// Start this many seconds into the recording.
    #[arg(long, default_value_t = 0.0)]
    pub start: f64,
    /// Start over at the end (until Ctrl-C).
    #[arg(long = "loop")]
    pub repeat: bool,
    #[command(flatten)]
    pub ros: crate::nodes::RosDeviceArgs,
    /// Re-simulate the session's haptic loop from the recorded inputs and compare each force with
    /// the recorded one, bit for bit (no playback).
    #[arg(long)]
    pub lockstep: bool,
    #[arg(long)]
    pub json: bool,
}

pub fn replay(a: ReplayArgs) -> Result<()> {
    if a.lockstep {
        return lockstep(&a);
    }
    crate::nodes::install_stop_handler();
    anyhow::ensure!(
        a.rate.is_finite() && a.rate > 0.0,
        "--rate {}: expected a positive speed",
        a.rate
    );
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
    let stop = crate::nodes::stopped;
    let (played, ros) = match &a.ros.profile {
        None => {
            let mut sink = replay::BusSink::new(bus.publisher(topic::TOOL_POSE)?);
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
    let scene = info
        .metadata
        .get("incise")
        .and_then(|m| m.get("scene"))
        .map(|s| incise_fem::Scene::load(s));
    let tools = match scene {
        Some(Ok(sc)) => sc.tools,
        Some(Err(e)) if profile == crate::nodes::SCENE_PROFILES => {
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
        let name = if profile == crate::nodes::SCENE_PROFILES {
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
            let h = crate::nodes::haptic_args_of(&args)
                .with_context(|| format!("{}: recorded haptic_args", a.file.display()))?;
            (crate::nodes::haptic_setup(&h)?, "haptic_args")
        }
    };
    let haptic = replay::lockstep_haptic(&wrenches, &poses, &models, &setup);
    // the fem: every recorded step re-run at the pose its contact model was computed for
    let fem_setup = match recorded_json("fem_config") {
        Some(j) => Some((
            serde_json::from_str::<crate::nodes::FemSetup>(j)
                .with_context(|| format!("{}: metadata fem_config", a.file.display()))?,
            "fem_config",
        )),
        None => {
            let fem_args = recorded_args("fem_args")?;
            if fem_args.is_empty() {
                None
            } else {
                let f = crate::nodes::fem_args_of(&fem_args)
                    .with_context(|| format!("{}: recorded fem_args", a.file.display()))?;
                Some((crate::nodes::FemSetup::of(&f), "fem_args"))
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
        "forces_recorded": wrenches.len(),
        "identical": first_diff.is_none(),
        "first_difference": first_diff,
        "haptic_args": args,
        "configured_from": configured_from,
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
    if first_diff.is_some() || !fem_identical {
        bail!("lockstep replay differs from the recording");
    }
    Ok(())
}

/// The fem re-run step by step ([`replay::lockstep_fem`]) on the tissue `setup` builds, each
/// tool driven as the fem drove it; the report, with the voxels the re-run cut.
fn lockstep_fem(
    setup: &crate::nodes::FemSetup,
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
