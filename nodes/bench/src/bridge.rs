//! `incise bench bridge`: the ROS 2 bridge's added latency. A device on ROS 2 (this process: the
//! `generic` profile's driver, as `devsim --ros` is) holds the tool pressed into the sphere and
//! sends a pose every millisecond into fem + haptic + bridge (child processes, a private bus and
//! ROS domain); the bridge echoes each answered pose's stamp in the WrenchStamped, so the device
//! times its own round trip. The transport baseline in the same run, interleaved half a period
//! apart: a raw RustDDS round trip through an echo participant (same QoS, type and polling).
//! Added latency = bridge round trip − raw round trip, at each percentile.

use anyhow::{ensure, Result};
use clap::Args;
use incise_bridge::bench::{RawEcho, RawPing};
use incise_bridge::device::RosDevice;
use incise_bridge::{dds, Profile};
use incise_haptic::rt::Ticker;
use incise_msgs::shm::monotonic_ns;
use nalgebra::Vector3;

#[derive(Args)]
pub struct BenchBridgeArgs {
    /// Seconds of measurement (after discovery and contact).
    #[arg(long, default_value_t = 10.0, value_parser = incise_launch::flags::seconds, allow_hyphen_values = true)]
    pub duration: f64,
    /// The haptic loop's spin, µs (`incise haptic --spin-us`; its default unless given).
    #[arg(long)]
    pub spin_us: Option<u64>,
    /// Run the haptic loop at this SCHED_FIFO priority (`incise haptic --fifo`).
    #[arg(long)]
    pub fifo: Option<i32>,
    /// Pin the haptic loop to this CPU (`incise haptic --cpu`).
    #[arg(long)]
    pub cpu: Option<usize>,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: BenchBridgeArgs) -> Result<()> {
    incise_launch::install_stop_handler();
    let domain = format!("bench-bridge-{}", std::process::id());
    let ros_domain = private_ros_domain()?;
    let total = format!("{}", a.duration + 40.0);
    let summary = std::env::temp_dir().join(format!("{domain}-bridge.json"));
    let haptic_summary = std::env::temp_dir().join(format!("{domain}-haptic.json"));
    let launcher = incise_launch::Launcher::this_binary()?
        .env(incise_msgs::bus::DOMAIN_VAR, &domain)
        .env("ROS_DOMAIN_ID", ros_domain.to_string());
    let spawn = |args: &[&str]| {
        let argv: Vec<String> = args.iter().map(|s| s.to_string()).collect();
        launcher.spawn(&argv)
    };
    let mut haptic_args: Vec<String> = [
        "haptic",
        "--duration",
        &total,
        "--summary",
        haptic_summary.to_str().unwrap_or_default(),
    ]
    .map(String::from)
    .to_vec();
    if let Some(p) = a.fifo {
        haptic_args.extend(["--fifo".into(), p.to_string()]);
    }
    if let Some(u) = a.spin_us {
        haptic_args.extend(["--spin-us".into(), u.to_string()]);
    }
    if let Some(c) = a.cpu {
        haptic_args.extend(["--cpu".into(), c.to_string()]);
    }
    let haptic_args: Vec<&str> = haptic_args.iter().map(|s| s.as_str()).collect();
    let mut children = vec![
        spawn(&["fem", "sphere", "--surface-hz", "0", "--duration", &total])?,
        spawn(&haptic_args)?,
        spawn(&[
            "bridge",
            "--duration",
            &total,
            "--summary",
            summary.to_str().unwrap_or_default(),
        ])?,
    ];
    let result = measure(&a, ros_domain);
    for c in &mut children {
        // they write their summaries and exit
        incise_launch::terminate(c, std::time::Duration::from_secs(20));
    }
    let read = |p: &std::path::Path| -> serde_json::Value {
        let v = std::fs::read_to_string(p)
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or(serde_json::Value::Null);
        let _ = std::fs::remove_file(p);
        v
    };
    let (bridge, haptic) = (read(&summary), read(&haptic_summary));
    let (dev, ping, echoed) = result?;
    let p = |h: &hdrhistogram::Histogram<u64>| crate::stats::percentiles(h, 1e-3);
    let (b, r) = (p(&dev.round_trip), p(&ping.round_trip));
    let diff = |k: &str| b[k].as_f64().unwrap_or(f64::NAN) - r[k].as_f64().unwrap_or(f64::NAN);
    let report = serde_json::json!({
        "machine": crate::stats::machine(),
        "duration_s": a.duration,
        "poses_sent": dev.poses_sent,
        "pings_sent": ping.sent, "pings_echoed": echoed,
        "bridge_round_trip_us": b,
        "raw_rustdds_round_trip_us": r,
        "added_us": { "p50": diff("p50"), "p99": diff("p99"), "p999": diff("p999") },
        "inside_bridge_pose_in_to_force_out_us": bridge["pose_in_to_force_out_us"],
        "bridge": { "poses_in": bridge["poses_in"], "forces_out": bridge["forces_out"] },
        "haptic": { "pose_to_force_us": haptic["pose_to_force_us"], "device_phase_us": haptic["device_phase_us"] },
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!("machine: {}", report["machine"].as_str().unwrap_or("?"));
    println!(
        "{:<40} {:>8} {:>8} {:>8} {:>8} {:>8}",
        "µs", "p50", "p99", "p99.9", "max", "n"
    );
    for (label, v) in [
        ("device pose → force via the bridge", &b),
        ("raw RustDDS round trip (baseline)", &r),
    ] {
        let f = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
        println!(
            "{label:<40} {:>8.1} {:>8.1} {:>8.1} {:>8.1} {:>8}",
            f("p50"),
            f("p99"),
            f("p999"),
            f("max"),
            v["samples"]
        );
    }
    println!(
        "added by the bridge: p50 {:.1} µs, p99 {:.1} µs, p99.9 {:.1} µs (target p99 ≤ 100 µs)",
        diff("p50"),
        diff("p99"),
        diff("p999")
    );
    Ok(())
}

/// ROS_DOMAIN_ID when set; else a domain of our own, so that a lab's graph is not disturbed.
pub fn private_ros_domain() -> Result<u16> {
    Ok(match std::env::var("ROS_DOMAIN_ID") {
        Ok(_) => dds::domain_id_from_env()?,
        Err(_) => (std::process::id() % 100 + 100) as u16,
    })
}

/// Discovery and contact first (the device presses until it feels the sphere), then
/// `duration` of poses each millisecond and pings half a period after them.
fn measure(a: &BenchBridgeArgs, ros_domain: u16) -> Result<(RosDevice, RawPing, u64)> {
    let mut rig = RosRig::new(ros_domain, 0)?;
    // the 1 cm tool descends on the sphere (top 8 cm up, sagging under gravity) at 5 mm/s
    // until it feels it, then holds 3 mm deeper than the first touch
    let start_z = 0.08 + 0.01 + 0.004;
    let mut hold_z = None::<f64>;
    let at = |t: f64, hold: Option<f64>| {
        Vector3::new(0.04, 0.04, hold.unwrap_or((start_z - 0.005 * t).max(0.05)))
    };
    rig.until(30.0, |t, dev, ping| {
        if hold_z.is_none() && dev.force.z > 0.01 {
            hold_z = Some(at(t, None).z - 0.003);
            tracing::info!("touched at z = {:.4} m", at(t, None).z);
        }
        let done = hold_z.is_some() && dev.force.z > 0.05 && ping.round_trip.len() > 10;
        (at(t, hold_z), done)
    })?;
    // measure from here: what came before was discovery and start-up
    rig.dev.round_trip.reset();
    rig.ping.round_trip.reset();
    rig.run(a.duration, |t| at(t, hold_z));
    Ok(rig.finish())
}

/// A device on ROS 2 (the `generic` profile's driver) and the raw RustDDS baseline beside it:
/// poses every millisecond on one ticker, pings half a period after each.
pub struct RosRig {
    pub dev: RosDevice,
    echo: RawEcho,
    pub ping: RawPing,
    ticker: Ticker,
    t0: u64,
}

const PERIOD_NS: u64 = 1_000_000;

impl RosRig {
    /// `echo_nice`: the raw echo's nice value, the bridge's (`incise bridge --nice`), so that
    /// the baseline's hop has the weight the bridge's has; the device and the pinger stay at
    /// this thread's.
    pub fn new(ros_domain: u16, echo_nice: i32) -> Result<Self> {
        // made on a thread of its own at that nice: the echo's thread and its participant's
        // DDS threads, started from there, inherit it
        let echo = std::thread::scope(|s| {
            s.spawn(|| {
                if let Err(w) = incise_haptic::rt::set_nice(echo_nice) {
                    tracing::warn!("the raw echo: {w}");
                }
                RawEcho::start(ros_domain, None)
            })
            .join()
            .map_err(|_| anyhow::anyhow!("the raw echo's set-up thread panicked"))
        })??;
        Ok(Self {
            dev: RosDevice::new(Profile::load("generic")?, "/", ros_domain, None)?,
            echo,
            ping: RawPing::new(ros_domain, None)?,
            ticker: Ticker::new(PERIOD_NS, 0),
            t0: monotonic_ns(),
        })
    }

    /// Seconds since the rig was made (the device's script time).
    pub fn secs(&self, now: u64) -> f64 {
        now.saturating_sub(self.t0) as f64 * 1e-9
    }

    /// Poses and pings each millisecond until `step(t, device, ping)` says done (it returns the
    /// pose to send and whether it is done); an error after `timeout_s` (discovery failed).
    pub fn until(
        &mut self,
        timeout_s: f64,
        mut step: impl FnMut(f64, &RosDevice, &RawPing) -> (Vector3<f64>, bool),
    ) -> Result<()> {
        let start = monotonic_ns();
        loop {
            let (now, _) = self.ticker.wait();
            ensure!(
                (now - start) as f64 * 1e-9 < timeout_s,
                "no force over ROS 2 within {timeout_s} s ({} forces received, newest {:?} N; {} of {} pings came back): the bridge was not discovered or the graph failed",
                self.dev.forces_received,
                self.dev.force.as_slice(),
                self.ping.round_trip.len(),
                self.ping.sent
            );
            ensure!(!incise_launch::stopped(), "stopped");
            self.dev.take_forces();
            self.ping.take_pongs();
            let (x, done) = step(self.secs(now), &self.dev, &self.ping);
            self.dev.send_pose(&x);
            self.ping.ping();
            if done {
                return Ok(());
            }
        }
    }

    /// `secs` of a pose each millisecond at `at(t)` and a ping half a period later. The round
    /// trips are timed from RustDDS's reception stamps, so two looks a period suffice and leave
    /// the CPUs to the graph.
    pub fn run(&mut self, secs: f64, at: impl FnMut(f64) -> Vector3<f64>) {
        self.run_with(secs, at, || {})
    }

    /// [`RosRig::run`], calling `each` once a period (after the forces are taken).
    pub fn run_with(
        &mut self,
        secs: f64,
        mut at: impl FnMut(f64) -> Vector3<f64>,
        mut each: impl FnMut(),
    ) {
        let end = monotonic_ns() + (secs * 1e9) as u64;
        let mut now = monotonic_ns();
        while now < end && !incise_launch::stopped() {
            let (deadline, _) = self.ticker.wait();
            self.dev.send_pose(&at(self.secs(deadline)));
            sleep_until(deadline + PERIOD_NS / 2);
            self.dev.take_forces();
            self.ping.take_pongs();
            self.ping.ping();
            sleep_until(deadline + PERIOD_NS - 100_000);
            self.dev.take_forces();
            self.ping.take_pongs();
            each();
            now = monotonic_ns();
        }
    }

    /// Stop the echo; the device, the pinger and how many pings were echoed.
    pub fn finish(self) -> (RosDevice, RawPing, u64) {
        let echoed = self.echo.finish();
        (self.dev, self.ping, echoed)
    }
}

pub fn sleep_until(t_ns: u64) {
    let now = monotonic_ns();
    if t_ns > now {
        std::thread::sleep(std::time::Duration::from_nanos(t_ns - now));
    }
}
