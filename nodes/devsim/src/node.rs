//! The device on the shared-memory bus ([`Devsim`]) or as a ROS 2 driver ([`RosDevsim`]).

use crate::hand::{HandSummary, HeldHandle};
use crate::Script;
use incise_bridge::device::RosDevice;
use incise_haptic::rt::Ticker;
use incise_msgs::bus::{drain, warm_publisher, Bus, BusError, SendFailures, Sub, WakingPub};
use incise_msgs::shm::{monotonic_ns, topic, ToolPose, ToolWrench};
use nalgebra::Vector3;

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
    publisher: WakingPub<ToolPose>,
    script: Script,
    cfg: DevsimConfig,
    period_ns: u64,
    seq: u64,
    /// With a hand on the handle: the forces of this device from the loop, and the hand.
    held: Option<(Sub<ToolWrench>, HeldHandle, Vector3<f64>)>,
    forces_received: u64,
    /// Poses that did not go out (a subscriber holding every sample).
    pub send_failures: SendFailures,
}

impl Devsim {
    pub fn new(bus: &Bus, script: Script, cfg: DevsimConfig) -> Result<Self, DevsimError> {
        Ok(Self {
            period_ns: period_ns(cfg.rate)?,
            publisher: bus.waking_publisher(topic::TOOL_POSE)?,
            script,
            cfg,
            seq: 0,
            held: None,
            forces_received: 0,
            send_failures: SendFailures::default(),
        })
    }

    /// Its handle held by a hand that follows the script while the loop's force (on
    /// `incise/tool/wrench`, this device's `tool_id`) pushes it back: the loop closed over
    /// shared memory as a real device closes it through the user's hand.
    pub fn held(bus: &Bus, script: Script, cfg: DevsimConfig) -> Result<Self, DevsimError> {
        let wrenches = bus.subscriber(topic::TOOL_WRENCH)?;
        let handle = HeldHandle::new(script.at(0.0).position);
        let mut d = Self::new(bus, script, cfg)?;
        d.held = Some((wrenches, handle, Vector3::zeros()));
        Ok(d)
    }

    /// What the hand felt (none without one).
    pub fn summary(&self) -> Option<HandSummary> {
        self.held
            .as_ref()
            .map(|(_, h, _)| h.summary(self.forces_received))
    }

    /// Publish the script's pose at `t` s.
    pub fn publish_at(&mut self, t: f64) {
        let mut pose = self.script.at(t);
        if let Some((wrenches, handle, force)) = &mut self.held {
            // the newest force for this device, then the hand a period on
            let id = self.cfg.tool_id;
            let mut got = 0;
            drain(wrenches, |w| {
                if w.tool_id == id {
                    *force = Vector3::from(w.force);
                    got += 1;
                }
            });
            self.forces_received += got;
            pose.position = handle.step(&pose.position, force, self.period_ns as f64 * 1e-9);
        }
        self.seq += 1;
        let sent = self.publisher.publish(ToolPose {
            seq: self.seq,
            stamp_ns: monotonic_ns(),
            tool_id: self.cfg.tool_id,
            position: [pose.position.x, pose.position.y, pose.position.z],
            orientation: incise_msgs::quat::to_xyzw(&pose.rotation),
            gripper: self.script.gripper(t),
            ..Default::default()
        });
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
            let publisher = &self.publisher.port;
            let (now, _) = ticker.wait_warm(|| warm_publisher(publisher));
            self.publish_at((now - t0) as f64 * 1e-9);
        }
    }
}

/// The virtual device as a profile's ROS 2 driver, its handle held by a hand that follows the
/// script (the hand's target) while the rendered force pushes back.
pub struct RosDevsim {
    pub dev: RosDevice,
    pub held: HeldHandle,
    script: Script,
    period_ns: u64,
}

impl RosDevsim {
    pub fn new(dev: RosDevice, script: Script, rate: f64) -> Result<Self, DevsimError> {
        Ok(Self {
            dev,
            held: HeldHandle::new(script.at(0.0).position),
            script,
            period_ns: period_ns(rate)?,
        })
    }

    /// One period at `t` s: the forces in, the hand a step on, the handle's pose and the
    /// gripper out.
    pub fn tick(&mut self, t: f64) {
        self.dev.take_forces();
        let aim: Vector3<f64> = self.script.at(t).position;
        let x = self
            .held
            .step(&aim, &self.dev.force, self.period_ns as f64 * 1e-9);
        self.dev.send_pose(&x);
        self.dev.send_grip(self.script.gripper(t), 0);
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

    pub fn summary(&self) -> HandSummary {
        self.held.summary(self.dev.forces_received)
    }
}
