//! The haptic node's loop around [`HapticCore`]: its shared-memory ports, the RT ticker and the
//! latency histograms. The binary (`incise haptic`) only parses arguments, applies the RT setup
//! and reports; [`HapticLoop::tick`] is the whole time-critical period, and allocates nothing
//! (tests/node.rs proves it with a counting allocator).

use crate::rt::{Ticker, WindowMax};
use crate::{Counters, HapticConfig, HapticCore};
use hdrhistogram::Histogram;
use incise_msgs::bus::{
    publish, warm_publisher, warm_subscriber, Bus, BusError, Pub, SendFailures, SentListener, Sub,
};
use incise_msgs::shm::{monotonic_ns, topic, ContactModel, ToolPose, ToolWrench, MAX_TOOLS};

/// Timing of the loop.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoopConfig {
    pub period_ns: u64,
    /// Sleep until this long before each deadline, then spin ([`PoseWake::Event`]: before each
    /// pose's expected arrival).
    pub spin_ns: u64,
    /// After the deadline, wait (spinning) up to this long for this period's pose
    /// ([`PoseWake::Event`]: spin on this long after the expected arrival).
    pub pose_window_ns: u64,
    /// How the loop waits for the poses.
    #[serde(default)]
    pub wake: PoseWake,
    /// The histograms start this long after the loop does: the first periods of a process
    /// connect ports, fault pages in and fill the allocation cache (a few ms), which is start-up,
    /// not the loop's steady latency.
    pub warmup_ns: u64,
}

/// How the loop waits for a device's pose.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PoseWake {
    /// Sleep until `spin_ns` before each deadline, spin to it, then spin (and sleep in short
    /// looks) up to `pose_window_ns` for this period's pose; the deadlines lock to just before
    /// the device's arrivals, so a punctual pose is answered within microseconds. The loop runs
    /// for ~40 % of its core.
    #[default]
    Spin,
    /// Blocked on the pose topic's sent event ([`Bus::sent_listener`]): every pose is answered
    /// as it comes, at whatever phase, and the loop runs only for that. The deadlines lock to
    /// half a period after the device's arrivals: there a device whose pose has not come gets
    /// its force from the held (or predicted, `pose_prediction`) pose — a late pose waits at
    /// most half a period, never for the next one. `spin_ns` / `pose_window_ns` spin this long
    /// before / after the expected arrival (a transport whose poses keep their phase to a few
    /// µs is then answered without the event's wake-up; 0 / 0: never spin).
    Event,
}

impl PoseWake {
    /// The spin (`LoopConfig::spin_ns`) unless one is given, µs: what `incise bench latency
    /// --sweep` measured for each (spin 400:900, event 50:50).
    pub fn default_spin_us(self) -> u64 {
        match self {
            Self::Spin => 400,
            Self::Event => 50,
        }
    }

    /// The pose window (`LoopConfig::pose_window_ns`) unless one is given, µs.
    pub fn default_window_us(self) -> u64 {
        match self {
            Self::Spin => 900,
            Self::Event => 50,
        }
    }
}

/// One device the loop serves: the tool it drives and its own core (contact model, blending,
/// passivity, watchdogs), so that a stale or dead device never disturbs another.
pub struct Device {
    pub tool_id: u32,
    pub core: HapticCore,
    /// When its newest pose was answered (0: never).
    last_pose_ns: u64,
    /// Answered in this period already.
    answered: bool,
    /// Models for this device that arrived while another device was answered: offered when
    /// this device is, at its own tick's time (so that lockstep replay, which offers each
    /// device's models at that device's ticks, sees the same blend start).
    pending: [ContactModel; PENDING_MODELS],
    n_pending: usize,
}

/// Models a device may have waiting (at 40 Hz from the fem, one at most in practice).
const PENDING_MODELS: usize = 4;

/// The 1 kHz loop: ports, ticker, histograms (ns; preallocated, recording never allocates).
/// It serves up to [`MAX_TOOLS`] devices, told apart by the `tool_id` of their poses (a device
/// is taken on by its first pose or the fem's first model for its tool), and publishes one force
/// per device each period.
pub struct HapticLoop {
    /// The core configuration of a device taken on without one of its own.
    pub template: HapticConfig,
    /// In the order they were taken on (capacity reserved: taking one on never allocates).
    pub devices: Vec<Device>,
    /// Poses or models of tools beyond [`MAX_TOOLS`] devices, ignored.
    pub unserved: u64,
    /// Forces that did not go out (counted, never logged from the loop: its caller reports).
    pub send_failures: SendFailures,
    /// Periods run (each device's core counts the ticks it computed).
    pub periods: u64,
    pub ticker: Ticker,
    /// Lateness past each deadline, after the final spin.
    pub wakeup: Histogram<u64>,
    /// The timer wake-up before the spin (what cyclictest measures).
    pub timer_wakeup: Histogram<u64>,
    /// Pose stamp → force published, for each tick that received a pose.
    pub pose_to_force: Histogram<u64>,
    /// The longest stall of the running thread in each final spin (see `Ticker`).
    pub spin_gap: Histogram<u64>,
    /// The worst wake-up lateness in each 100 ms (jitter over time; the first hour is kept).
    pub wakeup_windows: WindowMax,
    poses: Sub<ToolPose>,
    models: Sub<ContactModel>,
    wrench: Pub<ToolWrench>,
    window_ns: u64,
    /// [`PoseWake::Event`]: woken by each pose sent, and the spin before its expected arrival.
    arrivals: Option<SentListener>,
    arrival_spin_ns: u64,
    /// Phase lock to the device: the filtered arrival of its poses relative to our deadline, ns.
    pub device_phase_ns: f64,
    /// Total phase correction applied so far, ns.
    pub phase_shift_ns: i64,
    record_after_ns: u64,
    /// Set by [`HapticLoop::fade_out`]: when stopping began.
    stopping_since_ns: Option<u64>,
}

/// Where the phase lock puts the device's pose arrivals: this long after our deadline.
pub const PHASE_TARGET_NS: i64 = 20_000;
/// [`PoseWake::Event`]: the arrivals half a period before the deadline (1 kHz), where neither
/// an early nor a late pose crosses it.
fn event_phase_target_ns(period_ns: u64) -> i64 {
    -((period_ns / 2) as i64)
}
/// Spin this long after the deadline for the pose, then sleep [`LOOK_EVERY_NS`] between looks.
pub const YIELD_AFTER_NS: u64 = 150_000;
/// How often a delayed pose is looked for. A sleep, not `sched_yield`: under SCHED_FIFO a yield
/// gives the CPU to no lower-priority thread, so a loop waiting for a late ROS 2 pose held its
/// core (~90 %) and the bridge and DDS threads that carry the pose queued on the other one.
pub const LOOK_EVERY_NS: u64 = 20_000;
/// How late a short sleep may wake (a VM's timer: p99 80–310 µs): within this of the next
/// deadline the loop spins instead.
pub const SLEEP_MARGIN_NS: u64 = 350_000;
/// A pose that arrived up to this long before the deadline is this period's (early by jitter).
pub const FRESH_GUARD_NS: u64 = 50_000;

fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 10_000_000_000, 3).expect("static histogram bounds")
}

impl HapticLoop {
    pub fn new(bus: &Bus, template: HapticConfig, cfg: LoopConfig) -> Result<Self, BusError> {
        Ok(Self {
            template,
            devices: Vec::with_capacity(MAX_TOOLS),
            unserved: 0,
            send_failures: SendFailures::default(),
            periods: 0,
            // on events the loop never spins to a deadline: it is there for the poses
            ticker: Ticker::new(
                cfg.period_ns,
                if cfg.wake == PoseWake::Event {
                    0
                } else {
                    cfg.spin_ns
                },
            ),
            wakeup: histogram(),
            timer_wakeup: histogram(),
            pose_to_force: histogram(),
            spin_gap: histogram(),
            wakeup_windows: WindowMax::new(100_000_000, 36_000),
            // two or more devices at 1 kHz: room for a few periods of each
            poses: bus.recording_subscriber(topic::TOOL_POSE)?,
            models: bus.subscriber(topic::SIM_CONTACT)?,
            wrench: bus.publisher(topic::TOOL_WRENCH)?,
            window_ns: cfg.pose_window_ns,
            arrivals: match cfg.wake {
                PoseWake::Event => Some(bus.sent_listener(topic::TOOL_POSE)?),
                PoseWake::Spin => None,
            },
            arrival_spin_ns: cfg.spin_ns,
            device_phase_ns: 0.0,
            phase_shift_ns: 0,
            record_after_ns: monotonic_ns() + cfg.warmup_ns,
            stopping_since_ns: None,
        })
    }

    /// Phase lock to a device with its own clock (a ROS 2 driver's 1 kHz servo loop, or devsim):
    /// move our deadlines so that its poses arrive just after them, [`PHASE_TARGET_NS`] in. A pose
    /// that arrives before the deadline waits for it; one that arrives in the spin after it is
    /// answered at once — so with the phase locked, pose → force is microseconds whatever the
    /// device's phase, and the spin after the deadline stays short. Early arrivals pull the
    /// deadline earlier quickly, late ones push it later slowly: the lock follows the early edge
    /// of the arrival jitter, so few poses wait.
    fn lock_phase(&mut self, arrival_ns: i64) {
        let p = self.ticker.period_ns as i64;
        let (target, event) = match self.arrivals {
            Some(_) => (event_phase_target_ns(self.ticker.period_ns), true),
            None => (PHASE_TARGET_NS, false),
        };
        // the arrival's error from the target, −½ … +½ period
        let err = (arrival_ns - target + p / 2).rem_euclid(p) - p / 2;
        // on events an early pose waits for nothing: the lock may follow the mean both ways
        let step = if event {
            err / 16
        } else if err < 0 {
            err / 2
        } else {
            err / 32
        };
        let step = step.clamp(-50_000, 50_000);
        if step != 0 {
            self.ticker.shift(step);
            self.phase_shift_ns += step;
        }
        self.device_phase_ns += ((target + err) as f64 - self.device_phase_ns) * 0.01;
    }

    /// Serve tool `tool_id` with its own core and `config` (e.g. its device's force limit);
    /// false when [`MAX_TOOLS`] devices are served already.
    pub fn add_device(&mut self, tool_id: u32, config: HapticConfig) -> bool {
        if let Some(d) = self.devices.iter_mut().find(|d| d.tool_id == tool_id) {
            d.core.config = config;
            return true;
        }
        if self.devices.len() == MAX_TOOLS {
            return false;
        }
        self.devices.push(Device {
            tool_id,
            core: HapticCore::new(config),
            last_pose_ns: 0,
            answered: false,
            pending: [ContactModel::default(); PENDING_MODELS],
            n_pending: 0,
        });
        true
    }

    /// The device of `tool_id`, taken on now if new and there is room.
    fn slot(&mut self, tool_id: u32) -> Option<usize> {
        if let Some(i) = self.devices.iter().position(|d| d.tool_id == tool_id) {
            return Some(i);
        }
        if self.add_device(tool_id, self.template) {
            Some(self.devices.len() - 1)
        } else {
            self.unserved += 1;
            None
        }
    }

    pub fn device(&self, tool_id: u32) -> Option<&Device> {
        self.devices.iter().find(|d| d.tool_id == tool_id)
    }

    /// Every device's counters, added.
    pub fn counters(&self) -> Counters {
        let mut c = Counters::default();
        for d in &self.devices {
            let k = d.core.counters;
            c.ticks += k.ticks;
            c.bad_poses += k.bad_poses;
            c.bad_models += k.bad_models;
            c.stale_ticks += k.stale_ticks;
            c.silent_ticks += k.silent_ticks;
            c.limited_ticks += k.limited_ticks;
            c.passivity_ticks += k.passivity_ticks;
            c.nonfinite_outputs += k.nonfinite_outputs;
            c.models_accepted += k.models_accepted;
        }
        c
    }

    /// One period: wait for the deadline, then answer each device's poses as they arrive, and
    /// any new contact model, by computing that device's force and publishing it. Inside:
    /// shared-memory reads and writes, the cores' arithmetic and the sleep — no allocation,
    /// lock or logging.
    ///
    /// While a device streams (a pose in the last 10 ms), the loop spins after the deadline
    /// until *this period's* pose of every streaming device has come (one that arrived after
    /// the deadline, less [`FRESH_GUARD_NS`]), for at most the pose window. A pose that arrived
    /// earlier — last period's, delayed by the transport — is answered at once too, and the
    /// loop still waits for this period's: otherwise one late pose would push every later one a
    /// period back, the ~1 ms latency tail of a ROS 2 device whose poses jitter. So a period
    /// may publish more than one force per device (the core computes each with the real elapsed
    /// time). Every waiting sample is offered in order, so each bad one is counted and a bad
    /// newest pose does not hide a good one before it. A device that does not stream gets one
    /// force per period (its watchdog fades it). The deadlines lock to the phase of the first
    /// device. Returns the first device's last force of the period.
    pub fn tick(&mut self) -> ToolWrench {
        if self.periods == 0 {
            // the deadlines begin with the loop: connecting the ports and taking the devices on
            // (milliseconds, after `new` made the ticker) missed none of them
            self.ticker.restart();
        }
        if self.arrivals.is_some() {
            return self.tick_on_arrivals();
        }
        let (poses, wrench) = (&self.poses, &self.wrench);
        let (woke, late) = self.ticker.wait_warm(|| {
            warm_subscriber(poses);
            warm_publisher(wrench);
        });
        self.periods += 1;
        let deadline = self.ticker.last_deadline();
        let fresh_after = deadline.saturating_sub(FRESH_GUARD_NS);
        // bit i: device i streams / has this period's pose
        let mut streaming = 0u32;
        for (i, d) in self.devices.iter_mut().enumerate() {
            if woke.saturating_sub(d.last_pose_ns) < 10_000_000 {
                streaming |= 1 << i;
            }
        }
        let mut fresh = 0u32;
        let mut first = None;
        loop {
            fresh |= self.take_poses(fresh_after, deadline, &mut first);
            let now = monotonic_ns();
            if streaming & !fresh == 0 || now >= deadline + self.window_ns {
                break;
            }
            // with the phase locked the pose comes within tens of µs; one that is later than
            // that has been delayed, and the loop then lets other threads have this CPU (the
            // bridge, DDS) — which may be what it is waiting for. Not close to the next
            // deadline: a sleep can wake that late, and the deadline would be missed
            let next = deadline + self.ticker.period_ns;
            if now > deadline + YIELD_AFTER_NS && now + SLEEP_MARGIN_NS < next {
                std::thread::sleep(std::time::Duration::from_nanos(LOOK_EVERY_NS));
            } else {
                std::hint::spin_loop();
            }
        }
        self.close_period(woke, late, first)
    }

    /// [`PoseWake::Event`]'s period: until the deadline, blocked on the pose topic's event, each
    /// pose answered as it comes (a spin around the phase-locked arrival catches a punctual one
    /// without the wake-up); at the deadline, half a period after the expected arrival, a force
    /// for every device whose pose has not come. A period in which every device has been
    /// answered ends with its last answer (its deadline met, no wake-up on it).
    fn tick_on_arrivals(&mut self) -> ToolWrench {
        let half = self.ticker.period_ns / 2;
        let mut first = None;
        loop {
            // every pose that has come, first: also the one that came as a wait ended, or
            // while this thread was stalled past the deadline (answered as its own, not held)
            let reference = self.ticker.last_deadline();
            self.take_poses(0, reference, &mut first);
            let next = self.ticker.next_deadline();
            let now = monotonic_ns();
            if now >= next {
                break;
            }
            // every device has its force for this period: the deadline is met, and the period
            // ends now rather than at a wake-up on the deadline — a second timer wake a period,
            // and one that could come late while no device is waiting for it. Only once the
            // period has begun: one closed early runs ahead of the clock, and a pose within
            // it (a late one's successor) is this period's, not the next's
            if now >= reference
                && !self.devices.is_empty()
                && self.devices.iter().all(|d| d.answered)
            {
                self.ticker.met();
                self.periods += 1;
                return self.close_period(now, 0, first);
            }
            let expected = next.saturating_sub(half);
            let (spin_from, spin_to) = (
                expected.saturating_sub(self.arrival_spin_ns),
                (expected + self.window_ns).min(next),
            );
            // the first device's pose is what the spin is for; the others wake the loop
            let waiting = self.devices.first().is_some_and(|d| !d.answered);
            if waiting && now >= spin_from && now < spin_to {
                warm_publisher(&self.wrench);
                std::hint::spin_loop();
            } else if let Some(l) = &self.arrivals {
                l.wait_until(if waiting && now < spin_from {
                    spin_from
                } else {
                    next
                });
            }
        }
        // past the deadline already (the wait above ended there): the lateness and any deadline
        // passed are counted as in the spinning loop
        let (woke, late) = self.ticker.wait();
        self.periods += 1;
        self.close_period(woke, late, first)
    }

    /// Every pose waiting, offered in order to its device's core; each device's newest answered
    /// at once (the first device's arrival, relative to `reference`, locks the phase). Returns
    /// the devices (bits) whose newest pose was stamped at `fresh_after` or later; the first
    /// device's force goes to `first`.
    fn take_poses(
        &mut self,
        fresh_after: u64,
        reference: u64,
        first: &mut Option<ToolWrench>,
    ) -> u32 {
        let mut fresh = 0u32;
        let mut newest = [None::<ToolPose>; MAX_TOOLS];
        while let Ok(Some(sample)) = self.poses.receive() {
            let p = *sample.payload();
            drop(sample);
            let Some(i) = self.slot(p.tool_id) else {
                continue;
            };
            self.devices[i].core.offer_pose(&p);
            newest[i] = Some(p);
            if p.stamp_ns >= fresh_after {
                fresh |= 1 << i;
            }
        }
        for (i, p) in newest.iter().enumerate() {
            if let Some(p) = p {
                if i == 0 {
                    self.lock_phase(p.stamp_ns as i64 - reference as i64);
                }
                let w = self.answer(i, Some(*p));
                if i == 0 {
                    *first = Some(w);
                }
            }
        }
        fresh
    }

    /// The end of a period: a force for every device not answered in it, streaming or not (and
    /// devices whose first model has just come); the period's timing into the histograms.
    /// Returns the first device's last force.
    fn close_period(&mut self, woke: u64, late: u64, mut first: Option<ToolWrench>) -> ToolWrench {
        self.take_models(monotonic_ns());
        for i in 0..self.devices.len() {
            if !self.devices[i].answered {
                let w = self.answer(i, None);
                if i == 0 {
                    first = Some(w);
                }
            }
        }
        // the next period's answers begin now (on events, with the poses before its deadline)
        for d in &mut self.devices {
            d.answered = false;
        }
        if monotonic_ns() >= self.record_after_ns {
            self.wakeup.saturating_record(late.max(1));
            self.wakeup_windows.record(woke, late);
            if let Some(l) = self.ticker.last_sleep_late_ns {
                self.timer_wakeup.saturating_record(l.max(1));
            }
            self.spin_gap
                .saturating_record(self.ticker.last_spin_gap_ns.max(1));
        }
        first.unwrap_or(ToolWrench {
            stamp_ns: monotonic_ns(),
            ..Default::default()
        })
    }

    /// Stop as a device should be stopped: keep serving every device for its fade time (its
    /// `fade`, 10 ms by default) while its force ramps linearly to zero, then one period more at
    /// zero — never an exit that leaves the last force on the device. Returns the periods run.
    pub fn fade_out(&mut self) -> u64 {
        let t0 = monotonic_ns();
        self.stopping_since_ns = Some(t0);
        let longest = self
            .devices
            .iter()
            .map(|d| d.core.config.fade.max(0.0))
            .fold(0.0, f64::max);
        let end = t0 + (longest * 1e9) as u64 + self.ticker.period_ns;
        let mut periods = 0;
        while monotonic_ns() < end || periods == 0 {
            self.tick();
            periods += 1;
        }
        periods
    }

    /// Queue every new contact model for its tool's device (a device is taken on by its tool's
    /// first model, before any pose of it has come).
    fn take_models(&mut self, now: u64) {
        while let Ok(Some(sample)) = self.models.receive() {
            let Some(j) = self.slot(sample.payload().tool_id) else {
                continue;
            };
            let d = &mut self.devices[j];
            if d.n_pending == PENDING_MODELS {
                // full (the device has not been answered for several fem steps): the oldest
                // goes to its core now
                let oldest = d.pending[0];
                d.core.offer_model(&oldest, now);
                d.pending.copy_within(1.., 0);
                d.n_pending -= 1;
            }
            d.pending[d.n_pending] = *sample.payload();
            d.n_pending += 1;
        }
    }

    /// Take any new contact models (each to its tool's device: this one's now, the others' at
    /// their own ticks), compute device `i`'s force now and publish it.
    fn answer(&mut self, i: usize, pose: Option<ToolPose>) -> ToolWrench {
        let now = monotonic_ns();
        self.take_models(now);
        let d = &mut self.devices[i];
        for k in 0..d.n_pending {
            let m = d.pending[k];
            d.core.offer_model(&m, now);
        }
        d.n_pending = 0;
        d.answered = true;
        let mut w = d.core.tick(now);
        w.tool_id = d.tool_id;
        if let Some(t0) = self.stopping_since_ns {
            // after the core (its state is the same as without the stop, which is what lockstep
            // replay re-runs): only the output is scaled, so it can only get smaller
            let fade = d.core.config.fade.max(1e-9) * 1e9;
            let g = (1.0 - now.saturating_sub(t0) as f64 / fade).clamp(0.0, 1.0);
            for k in 0..3 {
                w.force[k] *= g;
                w.torque[k] *= g;
            }
            w.flags |= incise_msgs::shm::wrench_flags::STOPPING;
        }
        self.send_failures.note(publish(&self.wrench, w));
        if let Some(p) = pose {
            d.last_pose_ns = now;
            if now >= self.record_after_ns {
                self.pose_to_force
                    .saturating_record(monotonic_ns().saturating_sub(p.stamp_ns).max(1));
            }
        }
        w
    }
}
