//! The device on the shared-memory bus ([`Devsim`]) or as a ROS 2 driver ([`RosDevsim`]).

use crate::{HandModel, Script};
use incise_bridge::device::RosDevice;
use incise_haptic::rt::Ticker;
use incise_msgs::bus::{publish, warm_publisher, Bus, BusError, Pub, SendFailures};
use incise_msgs::shm::{monotonic_ns, topic, ToolPose};
use nalgebra::Vector3;
use std::collections::VecDeque;

/// What the virtual device does beyond its script.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DevsimConfig {
    /// Poses per second.
    pub rate: f64,
    /// The `tool_id` of its poses (which scene tool it drives).
    pub tool_id: u32,
}

impl Default for DevsimConfig {
    fn default() -> Self {
        Self {
            rate: 1000.0,
            tool_id: 0,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DevsimError {
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error("rate = {0}: expected 1 … 10000 poses per second")]
    Rate(f64),
}

fn period_ns(rate: f64) -> Result<u64, DevsimError> {
    if !(rate.is_finite() && (1.0..=10_000.0).contains(&rate)) {
        return Err(DevsimError::Rate(rate));
    }
    Ok((1e9 / rate) as u64)
}

/// The virtual device on the bus: the script's pose on `incise/tool/pose`, once a period.
pub struct Devsim {
    publisher: Pub<ToolPose>,
    script: Script,
    cfg: DevsimConfig,
    period_ns: u64,
    seq: u64,
    /// Poses that did not go out (a subscriber holding every sample).
    pub send_failures: SendFailures,
}

impl Devsim {
    pub fn new(bus: &Bus, script: Script, cfg: DevsimConfig) -> Result<Self, DevsimError> {
        Ok(Self {
            period_ns: period_ns(cfg.rate)?,
            publisher: bus.publisher(topic::TOOL_POSE)?,
            script,
            cfg,
            seq: 0,
            send_failures: SendFailures::default(),
        })
    }

    /// Publish the script's pose at `t` s.
    pub fn publish_at(&mut self, t: f64) {
        let pose = self.script.at(t);
        self.seq += 1;
        let sent = publish(
            &self.publisher,
            ToolPose {
                seq: self.seq,
                stamp_ns: monotonic_ns(),
                tool_id: self.cfg.tool_id,
                position: [pose.position.x, pose.position.y, pose.position.z],
                orientation: incise_msgs::quat::to_xyzw(&pose.rotation),
                gripper: self.script.gripper(t),
                ..Default::default()
            },
        );
        if self.send_failures.note(sent) {
            tracing::warn!(
                "{}: a pose did not go out: {} (counting, logged once)",
                topic::TOOL_POSE.name,
                self.send_failures
                    .last
                    .map_or(String::new(), |e| e.to_string())
            );
        }
    }

    /// Publish once a period until `done()` (on this thread, which should be the real-time one).
    pub fn run(&mut self, done: &dyn Fn() -> bool) {
        // a final spin: the device publishes right at its deadline, in phase with the haptic loop
        let mut ticker = Ticker::new(self.period_ns, 150_000);
        let t0 = monotonic_ns();
        incise_haptic::rt_alloc::enable_for_this_thread();
        while !done() {
            let publisher = &self.publisher;
            let (now, _) = ticker.wait_warm(|| warm_publisher(publisher));
            self.publish_at((now - t0) as f64 * 1e-9);
        }
    }
}

/// What the ROS 2 devsim felt: the forces it received and, over its last 0.5 s, where the hand
/// aimed, where the handle was and the force on it (means, z).
#[derive(Clone, Debug, serde::Serialize)]
pub struct RosSummary {
    pub forces_received: u64,
    pub hand_stiffness: f64,
    pub last_0_5_s: LastHalfSecond,
}

#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct LastHalfSecond {
    pub aim_z: f64,
    pub handle_z: f64,
    pub force_z: f64,
}

/// The virtual device as a profile's ROS 2 driver, its handle held by a hand that follows the
/// script (the hand's target) while the rendered force pushes back.
pub struct RosDevsim {
    pub dev: RosDevice,
    pub hand: HandModel,
    script: Script,
    period_ns: u64,
    /// The last 0.5 s at 1 kHz: (aim z, handle z, force z).
    recent: VecDeque<(f64, f64, f64)>,
}

impl RosDevsim {
    pub fn new(dev: RosDevice, script: Script, rate: f64) -> Result<Self, DevsimError> {
        Ok(Self {
            dev,
            hand: HandModel::new(script.at(0.0).position),
            script,
            period_ns: period_ns(rate)?,
            recent: VecDeque::with_capacity(600),
        })
    }

    /// One period at `t` s: the forces in, the hand a step on, the handle's pose and the
    /// gripper out.
    pub fn tick(&mut self, t: f64) {
        self.dev.take_forces();
        let aim: Vector3<f64> = self.script.at(t).position;
        self.hand
            .step(&aim, &self.dev.force, self.period_ns as f64 * 1e-9);
        self.dev.send_pose(&self.hand.x);
        self.dev.send_grip(self.script.gripper(t), 0);
        if self.recent.len() == 500 {
            self.recent.pop_front();
        }
        self.recent
            .push_back((aim.z, self.hand.x.z, self.dev.force.z));
    }

    pub fn run(&mut self, done: &dyn Fn() -> bool) {
        let mut ticker = Ticker::new(self.period_ns, 150_000);
        let t0 = monotonic_ns();
        while !done() {
            let (now, _) = ticker.wait();
            self.tick((now - t0) as f64 * 1e-9);
        }
        tracing::info!("devsim: {} forces received", self.dev.forces_received);
    }

    pub fn summary(&self) -> RosSummary {
        let n = self.recent.len().max(1) as f64;
        let mean = |f: fn(&(f64, f64, f64)) -> f64| self.recent.iter().map(f).sum::<f64>() / n;
        RosSummary {
            forces_received: self.dev.forces_received,
            hand_stiffness: self.hand.stiffness,
            last_0_5_s: LastHalfSecond {
                aim_z: mean(|r| r.0),
                handle_z: mean(|r| r.1),
                force_z: mean(|r| r.2),
            },
        }
    }
}
