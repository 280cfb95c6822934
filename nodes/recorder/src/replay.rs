//! A recording played again: the devices' poses with their original timing ([`timed`], to any
//! [`PoseSink`]: the bus here, a ROS 2 driver in the CLI), and the nodes re-run on the recorded
//! inputs, compared bit for bit ([`lockstep_haptic`], [`lockstep_fem`]). The recorder links no
//! fem: the fem is re-run through the stepper the caller passes.

use crate::cdr;
use crate::read::{self, BagContents, ReadError};
use incise_haptic::{HapticCore, HapticSetup};
use incise_msgs::bus::{SendError, SendFailures, WakingPub};
use incise_msgs::shm::{monotonic_ns, wrench_flags, ContactModel, ToolPose, ToolWrench};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error(transparent)]
    Read(#[from] ReadError),
    #[error("{path}: message {sequence} on {topic}: {why}")]
    Decode {
        path: PathBuf,
        sequence: u32,
        topic: String,
        why: String,
    },
}

/// The recorded messages of one topic with their publish times (their stamps in ROS time),
/// decoded, in file order.
pub fn decode_timed<T: serde::de::DeserializeOwned>(
    file: &Path,
    topic: &str,
) -> Result<(Vec<(u64, T)>, BagContents), ReplayError> {
    let mut out = Vec::new();
    let mut bad = None;
    let info = read::read_messages(file, |m| {
        if m.channel.topic == topic && bad.is_none() {
            match cdr::decode::<T>(m.data) {
                Ok(v) => out.push((m.publish_ns, v)),
                Err(e) => bad = Some((m.sequence, e.to_string())),
            }
        }
    })?;
    if let Some((sequence, why)) = bad {
        return Err(ReplayError::Decode {
            path: file.into(),
            sequence,
            topic: topic.into(),
            why,
        });
    }
    Ok((out, info))
}

/// The recorded messages of one topic, decoded, in file order.
pub fn decode_all<T: serde::de::DeserializeOwned>(
    file: &Path,
    topic: &str,
) -> Result<(Vec<T>, BagContents), ReplayError> {
    let (timed, info) = decode_timed(file, topic)?;
    Ok((timed.into_iter().map(|(_, v)| v).collect(), info))
}

/// Where a timed replay sends each pose: `ros_ns` is its recorded publish time (ROS time).
pub trait PoseSink {
    fn send(&mut self, ros_ns: u64, pose: &ToolPose) -> Result<(), SendError>;
}

/// The poses back onto the shared-memory bus, numbered afresh and stamped as they go out (a
/// device's stamps are its sample times).
pub struct BusSink {
    pub publisher: WakingPub<ToolPose>,
    seq: u64,
}

impl BusSink {
    pub fn new(publisher: WakingPub<ToolPose>) -> Self {
        Self { publisher, seq: 0 }
    }
}

impl PoseSink for BusSink {
    fn send(&mut self, _: u64, p: &ToolPose) -> Result<(), SendError> {
        self.seq += 1;
        let q = ToolPose {
            seq: self.seq,
            stamp_ns: monotonic_ns(),
            ..*p
        };
        self.publisher.publish(q)
    }
}

/// What a timed replay sent.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct Played {
    pub poses_sent: u64,
    pub poses_not_sent: u64,
}

/// Send `poses` (sorted by stamp) with their recorded timing scaled by `1 / rate`: sleep to
/// just before each, then spin, as a device does. Again from the start while `repeat`, until
/// `stop()`.
pub fn timed(
    poses: &[(u64, ToolPose)],
    rate: f64,
    repeat: bool,
    sink: &mut dyn PoseSink,
    stop: &dyn Fn() -> bool,
) -> Played {
    let mut sent = 0u64;
    let mut failed = SendFailures::default();
    let Some((_, first)) = poses.first() else {
        return Played::default();
    };
    'replay: loop {
        let wall0 = monotonic_ns();
        let rec0 = first.stamp_ns;
        for (ros_ns, p) in poses {
            if stop() {
                break 'replay;
            }
            let due = wall0 + ((p.stamp_ns - rec0) as f64 / rate) as u64;
            let now = monotonic_ns();
            if due > now + 200_000 {
                std::thread::sleep(std::time::Duration::from_nanos(due - now - 150_000));
            }
            while monotonic_ns() < due {
                std::hint::spin_loop();
            }
            if failed.note(sink.send(*ros_ns, p)) {
                tracing::warn!(
                    "a replayed pose did not go out: {} (counting, logged once)",
                    failed.last.map_or(String::new(), |e| e.to_string())
                );
            }
            sent += 1;
        }
        if !repeat {
            break;
        }
    }
    Played {
        poses_sent: sent - failed.count,
        poses_not_sent: failed.count,
    }
}

/// The first bit that differs between a recorded force and the one computed again.
pub fn same_bits(a: &ToolWrench, b: &ToolWrench) -> Option<&'static str> {
    let f = |x: &[f64], y: &[f64]| x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits());
    if a.seq != b.seq {
        return Some("seq");
    }
    if a.stamp_ns != b.stamp_ns {
        return Some("stamp_ns");
    }
    if a.flags != b.flags {
        return Some("flags");
    }
    if (a.pose_seq, a.pose_stamp_ns) != (b.pose_seq, b.pose_stamp_ns) {
        return Some("pose_seq");
    }
    if !f(&a.force, &b.force) {
        return Some("force");
    }
    if !f(&a.torque, &b.torque) {
        return Some("torque");
    }
    None
}

/// A force of the node's stop (`b`, flag `STOPPING`) against the core's force `a`: `b` must be
/// `a` with the flag, its force and torque `a`'s times one factor g in [0, 1], bit for bit. The
/// factor is found from the largest component and tried within a few ulps (the loop computed
/// it from the time, which the recording does not keep).
pub fn faded_from(a: &ToolWrench, b: &ToolWrench) -> Option<&'static str> {
    let mut plain = *b;
    plain.flags &= !wrench_flags::STOPPING;
    plain.force = a.force;
    plain.torque = a.torque;
    if let Some(field) = same_bits(a, &plain) {
        return Some(field);
    }
    let (ra, rb): (Vec<f64>, Vec<f64>) = (
        a.force.iter().chain(&a.torque).copied().collect(),
        b.force.iter().chain(&b.torque).copied().collect(),
    );
    let m = (0..6)
        .max_by(|&i, &j| ra[i].abs().total_cmp(&ra[j].abs()))
        .unwrap_or(0);
    let g0 = if ra[m] == 0.0 { 1.0 } else { rb[m] / ra[m] };
    let scaled = |g: f64| (0..6).all(|k| (ra[k] * g).to_bits() == rb[k].to_bits());
    // g0 ± 4 ulps (g ≥ 0: neighbouring bit patterns are neighbouring values)
    let bits = g0.abs().to_bits();
    for d in -4i64..=4 {
        let g = f64::from_bits(bits.saturating_add_signed(d));
        if (0.0..=1.0).contains(&g) && scaled(g) {
            return None;
        }
    }
    Some("stopping fade (not the recomputed force times one factor in [0, 1])")
}

/// A force as a report shows it.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct ForceSeen {
    pub force: [f64; 3],
    pub flags: u32,
    pub pose_seq: u64,
}

impl From<&ToolWrench> for ForceSeen {
    fn from(w: &ToolWrench) -> Self {
        Self {
            force: w.force,
            flags: w.flags,
            pose_seq: w.pose_seq,
        }
    }
}

/// The first recorded force the loop, re-run, did not give again.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct ForceDifference {
    /// Forces compared up to and with it.
    pub tick: u64,
    pub tool_id: u32,
    pub seq: u64,
    pub field: &'static str,
    pub recorded: ForceSeen,
    pub recomputed: ForceSeen,
}

/// The haptic loop re-run on the recorded inputs.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct HapticReplay {
    pub forces_compared: u64,
    /// Of those, the forces of the node's stop (flag `STOPPING`): each must be the recomputed
    /// force times one factor in [0, 1], bit for bit (the factor is the fade's, from the time).
    pub forces_faded: u64,
    pub first_difference: Option<ForceDifference>,
}

/// `lockstep` for the haptic loop: one core per device, as the loop had (from `setup`). Each
/// recorded force says which newest pose and contact model had been offered when it was
/// computed, and when (its stamp); offering the recorded poses and models up to those at that
/// time and ticking the core must give the same force, bit for bit, on the same binary.
pub fn lockstep_haptic(
    wrenches: &[ToolWrench],
    poses: &[ToolPose],
    models: &[ContactModel],
    setup: &HapticSetup,
) -> HapticReplay {
    let mut ids: Vec<u32> = wrenches.iter().map(|w| w.tool_id).collect();
    ids.sort_unstable();
    ids.dedup();
    let (mut compared, mut faded) = (0u64, 0u64);
    for &id in &ids {
        let mut core = HapticCore::new(setup.for_tool(id));
        let poses: Vec<&ToolPose> = poses.iter().filter(|p| p.tool_id == id).collect();
        let models: Vec<&ContactModel> = models.iter().filter(|m| m.tool_id == id).collect();
        let (mut pi, mut mi) = (0, 0);
        for w in wrenches.iter().filter(|w| w.tool_id == id) {
            while pi < poses.len() && poses[pi].stamp_ns <= w.offered_pose_stamp_ns {
                core.offer_pose(poses[pi]);
                pi += 1;
            }
            while mi < models.len() && models[mi].stamp_ns <= w.offered_model_stamp_ns {
                core.offer_model(models[mi], w.stamp_ns);
                mi += 1;
            }
            let mut r = core.tick(w.stamp_ns);
            r.tool_id = id;
            compared += 1;
            let differs = if w.flags & wrench_flags::STOPPING != 0 {
                faded += 1;
                faded_from(&r, w)
            } else {
                same_bits(&r, w)
            };
            if let Some(field) = differs {
                return HapticReplay {
                    forces_compared: compared,
                    forces_faded: faded,
                    first_difference: Some(ForceDifference {
                        tick: compared,
                        tool_id: id,
                        seq: w.seq,
                        field,
                        recorded: w.into(),
                        recomputed: (&r).into(),
                    }),
                };
            }
        }
    }
    HapticReplay {
        forces_compared: compared,
        forces_faded: faded,
        first_difference: None,
    }
}

/// What drives a scene tool in one re-run fem step.
#[derive(Clone, Copy, Debug)]
pub enum Drive<'a> {
    /// The device pose the step used (its seq is in the contact model).
    Device(&'a ToolPose),
    /// No device pose yet: the tool stays at the pose its model records, the gripper open.
    Stay(&'a ContactModel),
}

/// Why a re-run fem step differs from the recording.
#[derive(Clone, Debug, serde::Serialize)]
#[serde(untagged)]
pub enum FemDifference {
    /// The recording cannot be replayed from its start: what is missing.
    Missing(String),
    /// A contact model computed again differs from the recorded one.
    Model {
        step: u64,
        tool_id: u32,
        sim_step: u64,
        /// Recomputed − recorded force and torque.
        wrench_difference: [f64; 6],
        /// Contacts: [recomputed, recorded].
        contacts: [u32; 2],
    },
}

/// One re-run fem step: drive the tools, step, and the models computed for the recorded ones.
pub type FemStepper<'a, E> =
    dyn FnMut(&[Drive], &[ContactModel]) -> Result<Vec<ContactModel>, E> + 'a;

/// The fem re-run step by step.
#[derive(Clone, Debug, serde::Serialize)]
pub struct FemReplay {
    pub identical: bool,
    pub steps_compared: u64,
    pub models_compared: u64,
    pub tools: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub first_difference: Option<FemDifference>,
}

/// `lockstep` for the fem: step k with each of its `tools` driven by the device pose its
/// contact model k names (`pose_seq`), through `step` (which drives the tools, steps and
/// returns the models it computes for the recorded ones it is shown); each must equal the
/// recorded model byte for byte as CDR (stamps and seqs are the recording's, `pose_seq` the
/// input).
pub fn lockstep_fem<E>(
    models: &[ContactModel],
    poses: &[ToolPose],
    tools: usize,
    step: &mut FemStepper<'_, E>,
) -> Result<FemReplay, E> {
    let per_step = tools.max(1);
    let mut r = FemReplay {
        identical: false,
        steps_compared: 0,
        models_compared: 0,
        tools: per_step,
        first_difference: None,
    };
    let missing = |r: &mut FemReplay, why: String| {
        r.first_difference = Some(FemDifference::Missing(why));
    };
    let first = models.first().map_or(1, |m| m.seq);
    if first != 1 {
        missing(
            &mut r,
            format!(
                "the recording starts at the fem's step {first}, not its first: steps before it are missing"
            ),
        );
        return Ok(r);
    }
    let device: HashMap<(u32, u64), &ToolPose> =
        poses.iter().map(|p| ((p.tool_id, p.seq), p)).collect();
    for (k, recorded) in models.chunks(per_step).enumerate() {
        if recorded.len() != per_step || recorded.iter().any(|m| m.seq != k as u64 + 1) {
            missing(
                &mut r,
                format!(
                    "a contact model of step {} is missing from the recording",
                    k + 1
                ),
            );
            return Ok(r);
        }
        let mut drives = Vec::with_capacity(per_step);
        for m in recorded {
            if m.pose_seq == 0 {
                drives.push(Drive::Stay(m));
                continue;
            }
            let Some(p) = device.get(&(m.tool_id, m.pose_seq)) else {
                missing(
                    &mut r,
                    format!(
                        "step {}: pose {} of tool {} (the one the fem used) is missing from the recording",
                        m.seq, m.pose_seq, m.tool_id
                    ),
                );
                return Ok(r);
            };
            drives.push(Drive::Device(p));
        }
        let again = step(&drives, recorded)?;
        r.steps_compared += 1;
        for (a, m) in again.iter().zip(recorded) {
            let same = matches!((cdr::encode(a), cdr::encode(m)), (Ok(x), Ok(y)) if x == y);
            if !same {
                r.first_difference = Some(FemDifference::Model {
                    step: m.seq,
                    tool_id: m.tool_id,
                    sim_step: m.sim_step,
                    wrench_difference: std::array::from_fn(|i| a.wrench[i] - m.wrench[i]),
                    contacts: [a.n_contacts, m.n_contacts],
                });
                return Ok(r);
            }
            r.models_compared += 1;
        }
    }
    r.identical = true;
    Ok(r)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_faded_force_is_the_recomputed_one_times_one_factor() {
        let a = ToolWrench {
            seq: 7,
            stamp_ns: 1_000,
            force: [0.31, -1.7, 2.9],
            torque: [1e-3, 0.0, -2e-4],
            ..Default::default()
        };
        let scaled = |g: f64| {
            let mut b = a;
            b.flags |= wrench_flags::STOPPING;
            for k in 0..3 {
                b.force[k] *= g;
                b.torque[k] *= g;
            }
            b
        };
        for g in [1.0, 0.8374, 0.1, 1e-9, 0.0] {
            assert_eq!(faded_from(&a, &scaled(g)), None, "g = {g}");
        }
        // more than the force, one component off, another seq
        assert!(faded_from(&a, &scaled(1.2)).is_some());
        let mut b = scaled(0.5);
        b.force[1] = f64::from_bits(b.force[1].to_bits() ^ 1);
        assert!(faded_from(&a, &b).is_some());
        let mut b = scaled(0.5);
        b.seq = 8;
        assert_eq!(faded_from(&a, &b), Some("seq"));
    }
}
