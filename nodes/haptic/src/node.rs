//! The haptic node's loop around [`HapticCore`]: its shared-memory ports, the RT ticker and the
//! latency histograms. The binary (`incise haptic`) only parses arguments, applies the RT setup
//! and reports; [`HapticLoop::tick`] is the whole time-critical period, and allocates nothing
//! (tests/node.rs proves it with a counting allocator).

use crate::rt::Ticker;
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
    poses: Sub<ToolPose>,
    models: Sub<ContactModel>,
    wrench: Pub<ToolWrench>,
    window_ns: u64,
    last_pose_ns: u64,
    record_after_ns: u64,
}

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
            poses: bus.subscriber(service::TOOL_POSE)?,
            models: bus.subscriber(service::SIM_CONTACT)?,
            wrench: bus.publisher(service::TOOL_WRENCH)?,
            window_ns: cfg.pose_window_ns,
            last_pose_ns: 0,
            record_after_ns: monotonic_ns() + cfg.warmup_ns,
        })
    }

    /// One period: wait for the deadline, take the pose of this period and any new contact
    /// model, compute the force and publish it. Inside: shared-memory reads and writes, the
    /// core's arithmetic and the sleep — no allocation, lock or logging.
    pub fn tick(&mut self) -> ToolWrench {
        let (poses, wrench) = (&self.poses, &self.wrench);
        let (woke, late) = self.ticker.wait_warm(|| {
            warm_subscriber(poses);
            warm_publisher(wrench);
        });
        // the pose of this period: poll (spin) for it, then answer at once — but only while a
        // device is streaming (a pose in the last 10 ms), so an absent device costs no CPU.
        // Every waiting sample is offered (in order), so each bad one is seen and counted and a
        // bad newest pose does not hide a good one before it. A pose stamped before this
        // period's window is last period's, arrived late: answer it, but still wait for this
        // period's — taking it as this period's would lock the loop one period behind the
        // device after a single late pose.
        let deadline = self.ticker.last_deadline();
        let fresh_after =
            deadline.saturating_sub(self.ticker.period_ns.saturating_sub(self.window_ns));
        let (mut pose, mut fresh) = (None, false);
        let core = &mut self.core;
        let mut take = |core: &mut HapticCore| {
            drain(poses, |p| {
                core.offer_pose(&p);
                pose = Some(p);
                fresh |= p.stamp_ns >= fresh_after;
            });
            fresh
        };
        let mut got = take(core);
        let streaming = woke.saturating_sub(self.last_pose_ns) < 10_000_000;
        while !got && streaming && monotonic_ns() < deadline + self.window_ns {
            std::hint::spin_loop();
            got = take(core);
        }
        let now = monotonic_ns();
        drain(&self.models, |m| {
            core.offer_model(&m, now);
        });
        if pose.is_some() {
            self.last_pose_ns = now;
        }
        let w = core.tick(now);
        publish(&self.wrench, w);
        if now < self.record_after_ns {
            return w;
        }
        if let Some(p) = pose {
            self.pose_to_force
                .saturating_record(monotonic_ns().saturating_sub(p.stamp_ns).max(1));
        }
        self.wakeup.saturating_record(late.max(1));
        if let Some(l) = self.ticker.last_sleep_late_ns {
            self.timer_wakeup.saturating_record(l.max(1));
        }
        self.spin_gap
            .saturating_record(self.ticker.last_spin_gap_ns.max(1));
        w
    }
}
