//! The haptic node's loop around [`HapticCore`]: its shared-memory ports, the RT ticker and the
//! latency histograms. The binary (`incise haptic`) only parses arguments, applies the RT setup
//! and reports; [`HapticLoop::tick`] is the whole time-critical period, and allocates nothing
//! (tests/node.rs proves it with a counting allocator).

use crate::rt::{Ticker, WindowMax};
use crate::HapticCore;
use hdrhistogram::Histogram;
use incise_msgs::bus::{drain, publish, warm_publisher, warm_subscriber, Bus, BusError, Pub, Sub};
use incise_msgs::shm::{monotonic_ns, service, ContactModel, ToolPose, ToolWrench};

/// Timing of the loop.
#[derive(Clone, Copy, Debug)]
pub struct LoopConfig {
    pub period_ns: u64,
    /// Sleep until this long before each deadline, then spin.
    pub spin_ns: u64,
    /// After the deadline, wait (spinning) up to this long for this period's pose.
    pub pose_window_ns: u64,
    /// The histograms start this long after the loop does: the first periods of a process
    /// connect ports, fault pages in and fill the allocation cache (a few ms), which is start-up,
    /// not the loop's steady latency.
    pub warmup_ns: u64,
}

/// The 1 kHz loop: ports, ticker, histograms (ns; preallocated, recording never allocates).
pub struct HapticLoop {
    pub core: HapticCore,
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
    last_pose_ns: u64,
    /// Phase lock to the device: the filtered arrival of its poses relative to our deadline, ns.
    pub device_phase_ns: f64,
    /// Total phase correction applied so far, ns.
    pub phase_shift_ns: i64,
    record_after_ns: u64,
}

/// Where the phase lock puts the device's pose arrivals: this long after our deadline.
pub const PHASE_TARGET_NS: i64 = 20_000;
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
    pub fn new(bus: &Bus, core: HapticCore, cfg: LoopConfig) -> Result<Self, BusError> {
        Ok(Self {
            core,
            ticker: Ticker::new(cfg.period_ns, cfg.spin_ns),
            wakeup: histogram(),
            timer_wakeup: histogram(),
            pose_to_force: histogram(),
            spin_gap: histogram(),
            wakeup_windows: WindowMax::new(100_000_000, 36_000),
            poses: bus.subscriber(service::TOOL_POSE)?,
            models: bus.subscriber(service::SIM_CONTACT)?,
            wrench: bus.publisher(service::TOOL_WRENCH)?,
            window_ns: cfg.pose_window_ns,
            last_pose_ns: 0,
            device_phase_ns: 0.0,
            phase_shift_ns: 0,
            record_after_ns: monotonic_ns() + cfg.warmup_ns,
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
        // the arrival relative to the nearest deadline: −½ … +½ period
        let p = self.ticker.period_ns as i64;
        let arrival_ns = (arrival_ns + p / 2).rem_euclid(p) - p / 2;
        let err = arrival_ns - PHASE_TARGET_NS;
        let step = if err < 0 { err / 2 } else { err / 32 };
        let step = step.clamp(-50_000, 50_000);
        if step != 0 {
            self.ticker.shift(step);
            self.phase_shift_ns += step;
        }
        self.device_phase_ns += (arrival_ns as f64 - self.device_phase_ns) * 0.01;
    }

    /// One period: wait for the deadline, then answer the device's poses as they arrive, and
    /// any new contact model, by computing the force and publishing it. Inside: shared-memory
    /// reads and writes, the core's arithmetic and the sleep — no allocation, lock or logging.
    ///
    /// While a device streams (a pose in the last 10 ms), the loop spins after the deadline
    /// until *this period's* pose has come (one that arrived after the deadline, less
    /// [`FRESH_GUARD_NS`]), for at most the pose window. A pose that arrived earlier — last
    /// period's, delayed by the transport — is answered at once too, and the loop still waits
    /// for this period's: otherwise one late pose would push every later one a period back,
    /// the ~1 ms latency tail of a ROS 2 device whose poses jitter. So a period may publish more
    /// than one force (the core computes each with the real elapsed time). Every waiting sample
    /// is offered in order, so each bad one is counted and a bad newest pose does not hide a
    /// good one before it. With no device, one force per period.
    pub fn tick(&mut self) -> ToolWrench {
        let (poses, wrench) = (&self.poses, &self.wrench);
        let (woke, late) = self.ticker.wait_warm(|| {
            warm_subscriber(poses);
            warm_publisher(wrench);
        });
        let deadline = self.ticker.last_deadline();
        let fresh_after = deadline.saturating_sub(FRESH_GUARD_NS);
        let streaming = woke.saturating_sub(self.last_pose_ns) < 10_000_000;
        let mut answered = None;
        loop {
            let (mut newest, mut fresh) = (None, false);
            let core = &mut self.core;
            drain(&self.poses, |p| {
                core.offer_pose(&p);
                newest = Some(p);
                fresh |= p.stamp_ns >= fresh_after;
            });
            if let Some(p) = newest {
                self.lock_phase(p.stamp_ns as i64 - deadline as i64);
                answered = Some(self.answer(Some(p)));
                if fresh {
                    break;
                }
            }
            let now = monotonic_ns();
            if !streaming || now >= deadline + self.window_ns {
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
        let w = match answered {
            Some(w) => w,
            None => self.answer(None),
        };
        if monotonic_ns() >= self.record_after_ns {
            self.wakeup.saturating_record(late.max(1));
            self.wakeup_windows.record(woke, late);
            if let Some(l) = self.ticker.last_sleep_late_ns {
                self.timer_wakeup.saturating_record(l.max(1));
            }
            self.spin_gap
                .saturating_record(self.ticker.last_spin_gap_ns.max(1));
        }
        w
    }

    /// Take any new contact model, compute the force now and publish it.
    fn answer(&mut self, pose: Option<ToolPose>) -> ToolWrench {
        let now = monotonic_ns();
        let core = &mut self.core;
        drain(&self.models, |m| {
            core.offer_model(&m, now);
        });
        let w = core.tick(now);
        publish(&self.wrench, w);
        if let Some(p) = pose {
            self.last_pose_ns = now;
            if now >= self.record_after_ns {
                self.pose_to_force
                    .saturating_record(monotonic_ns().saturating_sub(p.stamp_ns).max(1));
            }
        }
        w
    }
}
