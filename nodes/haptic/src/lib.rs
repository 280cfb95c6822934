//! incise-haptic: the force a hand can trust, at 1 kHz, from a contact model that arrives at
//! ~40 Hz (DESIGN.md "Haptic coupling").
//!
//! [`HapticCore::tick`] is the whole per-tick computation: take the newest pose and model, evaluate
//! the model at the pose (unilateral per contact, extrapolating with the model's stiffness), blend
//! from the previous model over a few ms, then the safety chain — watchdog fade when the model is
//! stale, time-domain passivity observer/controller, force, torque and force-rate limits, and a
//! finite-value guard. It allocates nothing, locks nothing and makes no system call, so the RT loop
//! around it can run it at a hard deadline. Bad inputs are rejected and counted in [`Counters`];
//! the loop's non-RT side reports them (once per kind).

pub mod model;
pub mod node;
pub mod rt;
pub mod rt_alloc;
pub mod safety;

use incise_msgs::shm::{wrench_flags, ContactModel, ToolPose, ToolWrench};
pub use model::{Extrapolation, Prepared};
use nalgebra::Vector3;
pub use safety::{DeviceProfile, Passivity};

/// No hand moves a device faster than this, m/s: the pose prediction's velocity is capped to it.
pub const MAX_DEVICE_SPEED: f64 = 10.0;

/// Settings of the haptic core.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HapticConfig {
    pub device: DeviceProfile,
    /// Blend from the previous model to a new one over this time, s.
    pub blend: f64,
    /// The model is stale when older than this, s; the force then fades out…
    pub stale_after: f64,
    /// …linearly to zero over this time, s.
    pub fade: f64,
    pub extrapolation: Extrapolation,
    /// The device is silent when its newest pose is older than this, s (infinite: never); its
    /// force then fades out over `fade` like a stale model's — a device whose stream died is not
    /// left pushed by the last force it was sent.
    #[serde(with = "seconds_or_never")]
    pub pose_stale_after: f64,
    /// Time-domain passivity control on or off.
    pub passivity: bool,
    /// Largest damping the passivity controller may add, N·s/m.
    pub max_damping: f64,
    /// A tick whose newest pose is older than one period (a late or lost pose) evaluates the
    /// model where the device is predicted to be: its newest pose moved on at the velocity of
    /// its last two poses, for the pose's age up to this long, s (0: the newest pose held, the
    /// behaviour before issue 17). The watchdogs still age by the pose's own stamp.
    #[serde(default)]
    pub pose_prediction: f64,
}

impl Default for HapticConfig {
    fn default() -> Self {
        Self {
            device: DeviceProfile::default(),
            blend: 0.005,
            // 10 ms above a 40 Hz fem's 25 ms period (a late step is not a dead fem); with the fade,
            // zero ≤ 45 ms after the last model. 3.3 N over 10 ms stays inside the rate limit.
            stale_after: 0.035,
            fade: 0.010,
            pose_stale_after: f64::INFINITY,
            extrapolation: Extrapolation::Model,
            passivity: true,
            max_damping: 40.0,
            pose_prediction: 0.0,
        }
    }
}

/// `inf` (never) as `null`: JSON has no infinity.
mod seconds_or_never {
    pub fn serialize<S: serde::Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_infinite() {
            s.serialize_none()
        } else {
            s.serialize_some(v)
        }
    }
    pub fn deserialize<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(<Option<f64> as serde::Deserialize>::deserialize(d)?.unwrap_or(f64::INFINITY))
    }
}

/// The haptic node's resolved configuration: the core's settings for each device the scene
/// names (by tool id, its profile's limits) and for any other. What a recording keeps, so that
/// lockstep replay builds the very cores the loop ran.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HapticSetup {
    pub base: HapticConfig,
    pub devices: Vec<(u32, HapticConfig)>,
}

impl HapticSetup {
    /// The core settings of device `tool_id`.
    pub fn for_tool(&self, tool_id: u32) -> HapticConfig {
        self.devices
            .iter()
            .find(|(t, _)| *t == tool_id)
            .map_or(self.base, |(_, c)| *c)
    }
}

/// Rejected inputs and interventions, since start.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counters {
    pub ticks: u64,
    pub bad_poses: u64,
    pub bad_models: u64,
    pub stale_ticks: u64,
    /// Ticks whose force faded because the device's poses had stopped.
    pub silent_ticks: u64,
    pub limited_ticks: u64,
    pub passivity_ticks: u64,
    pub nonfinite_outputs: u64,
    pub models_accepted: u64,
}

/// The per-device haptic state.
pub struct HapticCore {
    pub config: HapticConfig,
    pub counters: Counters,
    current: Option<Prepared>,
    previous: Option<Prepared>,
    switch_ns: u64,
    /// The stale watchdog's gain on the last tick, and on the tick before the last switch: the
    /// blend starts from the force as it was sent (faded out after a stale period: the new
    /// model's force then fades in over the blend time instead of stepping).
    last_stale_gain: f64,
    switch_gain: f64,
    /// The device watchdog's gain on the last tick, and the fade-in after a silence: when the
    /// poses came back and from which gain (the force as it was sent).
    last_silent_gain: f64,
    resumed: Option<(u64, f64)>,
    pose: Option<ToolPose>,
    /// The device's velocity from its last two poses (by their stamps), m/s.
    pose_velocity: Vector3<f64>,
    last_pose_position: Option<Vector3<f64>>,
    last_tick_ns: Option<u64>,
    last_force: Vector3<f64>,
    passivity: Passivity,
    seq: u64,
    offered_pose_ns: u64,
    offered_model_ns: u64,
}

impl HapticCore {
    pub fn new(config: HapticConfig) -> Self {
        Self {
            config,
            counters: Counters::default(),
            current: None,
            previous: None,
            switch_ns: 0,
            last_stale_gain: 1.0,
            switch_gain: 1.0,
            last_silent_gain: 1.0,
            resumed: None,
            pose: None,
            pose_velocity: Vector3::zeros(),
            last_pose_position: None,
            last_tick_ns: None,
            last_force: Vector3::zeros(),
            passivity: Passivity::default(),
            seq: 0,
            offered_pose_ns: 0,
            offered_model_ns: 0,
        }
    }

    /// Offer a new contact model (from the fem). Invalid or out-of-order models are rejected.
    pub fn offer_model(&mut self, m: &ContactModel, now_ns: u64) -> bool {
        self.offered_model_ns = self.offered_model_ns.max(m.stamp_ns);
        // ordered by the shared monotonic stamp, not by seq: a restarted fem counts from 1 again
        let newer = self
            .current
            .as_ref()
            .is_none_or(|c| m.stamp_ns > c.stamp_ns || (m.stamp_ns == c.stamp_ns && m.seq > c.seq));
        let sane = m.is_valid()
            && m.stamp_ns <= now_ns + 1_000_000
            && m.wrench.iter().all(|w| w.abs() < 1e5);
        if !sane {
            self.counters.bad_models += 1;
            return false;
        }
        if !newer {
            return false;
        }
        self.previous = self.current.take();
        self.current = Some(Prepared::new(m));
        self.switch_ns = now_ns;
        self.switch_gain = self.last_stale_gain;
        self.counters.models_accepted += 1;
        true
    }

    /// Offer a new tool pose (from the device). Non-finite, absurd or non-unit poses are rejected.
    pub fn offer_pose(&mut self, p: &ToolPose) -> bool {
        self.offered_pose_ns = self.offered_pose_ns.max(p.stamp_ns);
        if !p.is_valid(self.config.device.workspace) {
            self.counters.bad_poses += 1;
            return false;
        }
        if self.pose.is_none_or(|q| p.stamp_ns >= q.stamp_ns) {
            if let Some(q) = self.pose.filter(|q| p.stamp_ns > q.stamp_ns) {
                let dt = (p.stamp_ns - q.stamp_ns) as f64 * 1e-9;
                let v = (Vector3::from(p.position) - Vector3::from(q.position)) / dt;
                // two poses stamped a few ns apart would predict a device flying off
                self.pose_velocity = v * (MAX_DEVICE_SPEED / v.norm().max(MAX_DEVICE_SPEED));
            }
            self.pose = Some(*p);
        }
        true
    }

    /// One tick at `now_ns` (CLOCK_MONOTONIC): the force to send. A late tick uses the real
    /// elapsed time for velocity, rate limit and passivity.
    pub fn tick(&mut self, now_ns: u64) -> ToolWrench {
        self.counters.ticks += 1;
        let dt = match self.last_tick_ns {
            Some(t) if now_ns > t => (now_ns - t) as f64 * 1e-9,
            _ => 1e-3,
        }
        .min(0.1);
        self.last_tick_ns = Some(now_ns);
        let mut flags = 0;
        let Some(pose) = self.pose else {
            return self.output(now_ns, Vector3::zeros(), Vector3::zeros(), 0, 0, flags);
        };
        let mut x = Vector3::from(pose.position);
        // a late pose: where the device has moved on to since (bounded, so that a silent device
        // is not driven on through the tissue while its watchdog fades it)
        let age = now_ns.saturating_sub(pose.stamp_ns) as f64 * 1e-9;
        if self.config.pose_prediction > 0.0 && age > 1e-3 {
            x += self.pose_velocity * age.min(self.config.pose_prediction);
        }
        let q = incise_msgs::quat::from_xyzw(pose.orientation);
        let v = match self.last_pose_position {
            Some(p) => (x - p) / dt,
            None => Vector3::zeros(),
        };
        self.last_pose_position = Some(x);

        // model evaluation with blending
        let mode = self.config.extrapolation;
        let (mut f, mut tau) = match &self.current {
            None => (Vector3::zeros(), Vector3::zeros()),
            Some(cur) => cur.evaluate(&x, &q, mode),
        };
        if let (Some(prev), Some(_)) = (&self.previous, &self.current) {
            let s = ((now_ns.saturating_sub(self.switch_ns)) as f64 * 1e-9
                / self.config.blend.max(1e-9))
            .clamp(0.0, 1.0);
            if s < 1.0 {
                // the previous model as it was being sent: faded by the stale watchdog if it was
                let (fp, tp) = prev.evaluate(&x, &q, mode);
                let w = (1.0 - s) * self.switch_gain;
                f = fp * w + f * s;
                tau = tp * w + tau * s;
            }
        }
        // watchdog: fade out a stale model
        self.last_stale_gain = 1.0;
        if let Some(cur) = &self.current {
            let age = now_ns.saturating_sub(cur.stamp_ns) as f64 * 1e-9;
            if age > self.config.stale_after {
                let g = (1.0 - (age - self.config.stale_after) / self.config.fade.max(1e-9))
                    .clamp(0.0, 1.0);
                f *= g;
                tau *= g;
                flags |= wrench_flags::STALE;
                self.counters.stale_ticks += 1;
                self.last_stale_gain = g;
            }
        }
        // watchdog on the device: a pose stream that stopped fades this device's force out
        let silent_for = now_ns.saturating_sub(pose.stamp_ns) as f64 * 1e-9;
        let g = if silent_for > self.config.pose_stale_after {
            self.resumed = None;
            flags |= wrench_flags::DEVICE_SILENT;
            self.counters.silent_ticks += 1;
            (1.0 - (silent_for - self.config.pose_stale_after) / self.config.fade.max(1e-9))
                .clamp(0.0, 1.0)
        } else {
            // the poses are back: from the force as it was sent, fade in over the blend time
            // (a step would reach the hand at the rate limit)
            if self.last_silent_gain < 1.0 && self.resumed.is_none() {
                self.resumed = Some((now_ns, self.last_silent_gain));
            }
            match self.resumed {
                Some((t0, g0)) => {
                    let s = (now_ns.saturating_sub(t0) as f64 * 1e-9 / self.config.blend.max(1e-9))
                        .clamp(0.0, 1.0);
                    if s >= 1.0 {
                        self.resumed = None;
                    }
                    g0 + (1.0 - g0) * s
                }
                None => 1.0,
            }
        };
        self.last_silent_gain = g;
        if g < 1.0 {
            f *= g;
            tau *= g;
        }
        // time-domain passivity observer / controller on the translational port
        if self.config.passivity {
            let extra = self.passivity.control(&f, &v, dt, self.config.max_damping);
            if extra != Vector3::zeros() {
                f += extra;
                flags |= wrench_flags::PASSIVITY;
                self.counters.passivity_ticks += 1;
            }
        }
        // device limits: force rate, force, torque
        let (f, limited_f) = self.config.device.limit_force(&f, &self.last_force, dt);
        let (tau, limited_t) = self.config.device.limit_torque(&tau);
        if limited_f || limited_t {
            flags |= wrench_flags::LIMITED;
            self.counters.limited_ticks += 1;
        }
        self.output(now_ns, f, tau, pose.seq, pose.stamp_ns, flags)
    }

    fn output(
        &mut self,
        now_ns: u64,
        f: Vector3<f64>,
        tau: Vector3<f64>,
        pose_seq: u64,
        pose_stamp: u64,
        mut flags: u32,
    ) -> ToolWrench {
        let (f, tau) = if f.iter().chain(tau.iter()).all(|c| c.is_finite()) {
            (f, tau)
        } else {
            self.counters.nonfinite_outputs += 1;
            flags |= wrench_flags::LIMITED;
            (Vector3::zeros(), Vector3::zeros())
        };
        self.last_force = f;
        self.seq += 1;
        ToolWrench {
            seq: self.seq,
            stamp_ns: now_ns,
            tool_id: self.pose.map(|p| p.tool_id).unwrap_or(0),
            flags,
            pose_seq,
            pose_stamp_ns: pose_stamp,
            force: [f.x, f.y, f.z],
            torque: [tau.x, tau.y, tau.z],
            offered_pose_stamp_ns: self.offered_pose_ns,
            offered_model_stamp_ns: self.offered_model_ns,
        }
    }

    /// Energy the passivity observer holds (J): ≥ 0 for a passive interaction.
    pub fn observed_energy(&self) -> f64 {
        self.passivity.energy
    }
}
