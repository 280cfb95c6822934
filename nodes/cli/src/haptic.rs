//! `incise haptic`: the 1 kHz loop ([`incise_haptic::node::HapticLoop`]), its configuration
//! from the arguments (the form a recording keeps, [`incise_haptic::HapticSetup`]).

use anyhow::{Context, Result};
use clap::Args;
use incise_haptic::node::{HapticLoop, LoopConfig};
use incise_haptic::rt::{self, RtSetup};
use incise_haptic::HapticConfig;
use incise_launch::{install_stop_handler, until};
use incise_msgs::bus::Bus;
use incise_msgs::shm::monotonic_ns;
use std::path::PathBuf;

#[derive(Args, Clone)]
pub struct HapticArgs {
    #[arg(long, value_parser = incise_launch::flags::seconds, allow_hyphen_values = true)]
    pub duration: Option<f64>,
    #[arg(long, default_value_t = 1000.0, value_parser = incise_launch::flags::rate_hz, allow_hyphen_values = true)]
    pub rate: f64,
    /// SCHED_FIFO priority (needs root or CAP_SYS_NICE; refused → a warning, normal priority).
    #[arg(long)]
    pub fifo: Option<i32>,
    #[arg(long)]
    pub cpu: Option<usize>,
    /// Device force limit, N (default 3.3, or each tool's profile limit with `--scene`).
    #[arg(long, value_parser = incise_launch::flags::above(0.0, 1000.0, "N"), allow_hyphen_values = true)]
    pub max_force: Option<f64>,
    /// Write a JSON summary (counters, wake-up latency) here at exit.
    #[arg(long)]
    pub summary: Option<PathBuf>,
    /// `--pose-wake spin`: after each deadline, wait up to this long (µs, spinning) for the
    /// device's pose of this period, so that the force answers it at once (device and loop tick
    /// in phase; a late device is still answered within its period). Default 900.
    /// `--pose-wake event`: spin on this long after each pose's expected arrival. Default 50.
    #[arg(long, value_parser = clap::value_parser!(u64).range(..=1_000_000))]
    pub pose_window_us: Option<u64>,
    /// `--pose-wake spin`: sleep until this long (µs) before each deadline, then spin: wake-ups
    /// later than this reach the loop as latency. On the reference VM timer wake-ups are p99
    /// 80–310 µs late (idle is worse than loaded); 400 µs spends ~40 % of the loop's core
    /// spinning and met pose → force p99 ≤ 20 µs there. Default 400.
    /// `--pose-wake event`: spin from this long before each pose's expected arrival (a
    /// punctual pose is then answered without the event's ~30 µs wake-up). Default 50.
    #[arg(long, value_parser = clap::value_parser!(u64).range(..=1_000_000))]
    pub spin_us: Option<u64>,
    /// Leave the first ms out of the latency histograms (start-up: ports, page faults, caches).
    #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u64).range(..=3_600_000))]
    pub warmup_ms: u64,
    /// Between contact models: `model` evaluates the newest model at the current pose (with the
    /// tissue's compliance); `hold` keeps its force (zero-order hold, the baseline).
    #[arg(long, value_enum, default_value = "model")]
    pub extrapolation: ExtrapolationArg,
    /// The watchdog: a model older than this (ms) is stale and its force fades out over
    /// `--fade-ms`. Keep it above the fem's step period (25 ms at 40 Hz).
    #[arg(long, default_value_t = 35.0, value_parser = incise_launch::flags::above(0.0, 1e6, "ms"), allow_hyphen_values = true)]
    pub stale_ms: f64,
    #[arg(long, default_value_t = 10.0, value_parser = incise_launch::flags::within(0.0, 1e4, "ms"), allow_hyphen_values = true)]
    pub fade_ms: f64,
    /// The device watchdog: a device whose newest pose is older than this (ms) is silent and its
    /// force fades out over `--fade-ms` (each device on its own).
    #[arg(long, default_value_t = 50.0, value_parser = incise_launch::flags::above(0.0, 1e6, "ms"), allow_hyphen_values = true)]
    pub pose_stale_ms: f64,
    /// A tick whose pose is late (older than a period) evaluates the contact where the device is
    /// predicted to be — its newest pose moved on at its last velocity — for up to this long
    /// (ms); 0: the newest pose held.
    #[arg(long, default_value_t = 0.0, value_parser = incise_launch::flags::within(0.0, 10.0, "ms"), allow_hyphen_values = true)]
    pub pose_prediction_ms: f64,
    /// How the loop waits for the poses. `event` (default): blocked on the pose topic's sent
    /// event, each pose answered as it comes, whatever its phase; the deadlines half a period
    /// after the arrivals, where a device whose pose has not come gets its force from the held
    /// (or predicted) pose; a short spin around the expected arrival (`--spin-us`,
    /// `--pose-window-us`). The loop runs for ~10 % of its core. `spin`: the earlier loop — spin
    /// before each deadline and after it for the pose, ~45–65 % of its core.
    #[arg(long, value_enum, default_value = "event")]
    pub pose_wake: incise_bench::latency::PoseWake,
    /// Serve the scene's tools, each with the force limit of its device profile (unless
    /// `--max-force` is given). Without it every device gets `--max-force`.
    #[arg(long)]
    pub scene: Option<String>,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum ExtrapolationArg {
    Model,
    Hold,
}

/// The haptic core's configuration from `incise haptic`'s arguments (also what lockstep replay
/// rebuilds from a recording's `haptic_args`).
pub fn haptic_config(a: &HapticArgs) -> Result<HapticConfig> {
    anyhow::ensure!(
        a.stale_ms.is_finite() && a.stale_ms > 0.0 && a.fade_ms.is_finite() && a.fade_ms >= 0.0,
        "--stale-ms {} / --fade-ms {}: expected a positive stale limit and a fade ≥ 0",
        a.stale_ms,
        a.fade_ms
    );
    anyhow::ensure!(
        a.pose_stale_ms > 0.0,
        "--pose-stale-ms {}: expected a positive limit (ms; inf: no device watchdog)",
        a.pose_stale_ms
    );
    if let Some(f) = a.max_force {
        anyhow::ensure!(
            f.is_finite() && f > 0.0 && f <= 100.0,
            "--max-force {f}: expected 0 < N ≤ 100"
        );
    }
    let mut cfg = HapticConfig {
        stale_after: a.stale_ms * 1e-3,
        fade: a.fade_ms * 1e-3,
        pose_stale_after: a.pose_stale_ms * 1e-3,
        pose_prediction: a.pose_prediction_ms * 1e-3,
        extrapolation: match a.extrapolation {
            ExtrapolationArg::Model => incise_haptic::Extrapolation::Model,
            ExtrapolationArg::Hold => incise_haptic::Extrapolation::Hold,
        },
        ..HapticConfig::default()
    };
    cfg.device.max_force = a.max_force.unwrap_or(3.3);
    Ok(cfg)
}

/// Each scene tool's id and core configuration: `base` with its device profile's force limit,
/// unless `--max-force` set one for all.
pub fn haptic_devices(a: &HapticArgs, base: &HapticConfig) -> Result<Vec<(u32, HapticConfig)>> {
    let Some(scene) = &a.scene else {
        return Ok(Vec::new());
    };
    let scene = incise_fem::scene::open(scene, None)?;
    let mut out = Vec::new();
    for t in &scene.tools {
        let mut cfg = *base;
        if a.max_force.is_none() {
            let p = incise_bridge::Profile::load(&t.profile).with_context(|| {
                format!("tool {} (`{}`) of {}", t.id, t.name, scene.source.display())
            })?;
            cfg.device.max_force = p.max_force;
        }
        out.push((t.id, cfg));
    }
    Ok(out)
}

/// `incise haptic`: the 1 kHz loop. Inside the loop: shared-memory reads and writes, the core's
/// arithmetic, and the sleep — no allocation, lock, logging or other system call.
pub fn haptic(a: HapticArgs) -> Result<()> {
    install_stop_handler();
    let bus = Bus::new("incise-haptic")?;
    for w in rt::apply(&RtSetup {
        fifo_priority: a.fifo,
        cpu: a.cpu,
        lock_memory: true,
    }) {
        tracing::warn!("{w}");
    }
    let setup = haptic_setup(&a)?;
    let mut lp = HapticLoop::new(
        &bus,
        setup.base,
        LoopConfig {
            period_ns: (1e9 / a.rate) as u64,
            spin_ns: a.spin_us.unwrap_or(a.pose_wake.wake().default_spin_us()) * 1000,
            pose_window_ns: a
                .pose_window_us
                .unwrap_or(a.pose_wake.wake().default_window_us())
                * 1000,
            wake: a.pose_wake.wake(),
            warmup_ns: a.warmup_ms * 1_000_000,
        },
    )?;
    for (id, c) in setup.devices {
        anyhow::ensure!(
            lp.add_device(id, c),
            "{}: more than {} tools",
            a.scene.as_deref().unwrap_or(""),
            incise_msgs::shm::MAX_TOOLS
        );
    }
    let done = until(a.duration);
    incise_haptic::rt_alloc::enable_for_this_thread();
    let mut reported = incise_haptic::Counters::default();
    let mut reported_send_failures = 0;
    let mut last_report = monotonic_ns();
    while !done() {
        let w = lp.tick();
        let now = w.stamp_ns;
        // once a second, outside the time-critical part: log each kind of bad input once
        if now - last_report > 1_000_000_000 {
            last_report = now;
            let c = lp.counters();
            let f = lp.send_failures;
            if f.count > 0 && reported_send_failures == 0 {
                tracing::warn!(
                    "{}: forces did not go out: {} (counted: {})",
                    incise_msgs::shm::topic::TOOL_WRENCH.name,
                    f.last.map_or(String::new(), |e| e.to_string()),
                    f.count
                );
                reported_send_failures = f.count;
            }
            if c.bad_poses > 0 && reported.bad_poses == 0 {
                tracing::warn!(
                    "rejected a non-finite, absurd or non-unit tool pose (counted: {})",
                    c.bad_poses
                );
            }
            if c.bad_models > 0 && reported.bad_models == 0 {
                tracing::warn!(
                    "rejected a corrupt contact model (counted: {})",
                    c.bad_models
                );
            }
            reported = c;
        }
    }
    // SIGTERM, SIGINT, the supervisor's death or the duration: the force fades out first
    let fade_periods = lp.fade_out();
    let c = lp.counters();
    let devices: Vec<serde_json::Value> = lp
        .devices
        .iter()
        .map(|d| {
            let k = d.core.counters;
            serde_json::json!({
                "tool_id": d.tool_id, "max_force_n": d.core.config.device.max_force,
                "ticks": k.ticks, "stale_ticks": k.stale_ticks, "silent_ticks": k.silent_ticks,
                "limited_ticks": k.limited_ticks, "models_accepted": k.models_accepted,
                "bad_poses": k.bad_poses, "bad_models": k.bad_models,
            })
        })
        .collect();
    let summary = serde_json::json!({
        "devices": devices, "unserved_samples": lp.unserved, "fade_out_periods": fade_periods, "silent_ticks": c.silent_ticks,
        "wrench_send_failures": lp.send_failures.count,
        "system_allocations_in_loop": incise_haptic::rt_alloc::system_allocations_here(),
        "ticks": lp.periods, "device_ticks": c.ticks, "missed": lp.ticker.missed, "bad_poses": c.bad_poses, "bad_models": c.bad_models,
        "stale_ticks": c.stale_ticks, "limited_ticks": c.limited_ticks, "passivity_ticks": c.passivity_ticks,
        "models_accepted": c.models_accepted,
        "device_phase_us": lp.device_phase_ns * 1e-3, "phase_shift_us": lp.phase_shift_ns as f64 * 1e-3,
        "pose_to_force_us": incise_bench::stats::percentiles(&lp.pose_to_force, 1e-3),
        "wakeup_us": incise_bench::stats::percentiles(&lp.wakeup, 1e-3),
        "wakeup_ns_histogram": incise_bench::stats::histogram_to_json(&lp.wakeup),
        "sleep_wakeup_us": incise_bench::stats::percentiles(&lp.timer_wakeup, 1e-3),
        "sleep_wakeup_ns_histogram": incise_bench::stats::histogram_to_json(&lp.timer_wakeup),
        "spin_gap_ns_histogram": incise_bench::stats::histogram_to_json(&lp.spin_gap),
        "wakeup_window_ms": lp.wakeup_windows.window_ns as f64 * 1e-6,
        "wakeup_max_us_per_window": lp.wakeup_windows.all().map(|v| v as f64 * 1e-3).collect::<Vec<_>>(),
    });
    if let Some(p) = &a.summary {
        incise_msgs::output::write_bytes(
            p,
            &[],
            serde_json::to_string_pretty(&summary)?.as_bytes(),
        )
        .with_context(|| format!("{}", p.display()))?;
    }
    Ok(())
}

#[derive(clap::Parser)]
struct HapticCmd {
    #[command(flatten)]
    args: HapticArgs,
}

/// A haptic node's command line (after `incise haptic`) as its arguments.
pub fn haptic_args_of(argv: &[String]) -> Result<HapticArgs> {
    use clap::Parser;
    HapticCmd::try_parse_from(std::iter::once("haptic").chain(argv.iter().map(String::as_str)))
        .map(|c| c.args)
        .map_err(|e| anyhow::anyhow!("haptic {argv:?}: {e}"))
}

/// The haptic node's resolved configuration: the core settings, per scene device too.
pub fn haptic_setup(a: &HapticArgs) -> Result<incise_haptic::HapticSetup> {
    let base = haptic_config(a)?;
    let devices = haptic_devices(a, &base)?;
    Ok(incise_haptic::HapticSetup { base, devices })
}
