//! `incise bench bridge`: the ROS 2 bridge's added latency. A device on ROS 2 (this process: the
//! `generic` profile's driver, as `devsim --ros` is) holds the tool pressed into the sphere and
//! sends a pose every millisecond into fem + haptic + bridge (child processes, a private bus and
//! ROS domain); the bridge echoes each answered pose's stamp in the WrenchStamped, so the device
//! times its own round trip. The transport baseline in the same run, interleaved half a period
//! apart: a raw RustDDS round trip through an echo participant (same QoS, type and polling).
//! Added latency = bridge round trip − raw round trip, at each percentile.

use anyhow::{ensure, Context, Result};
use clap::Args;
use incise_bridge::bench::{RawEcho, RawPing};
use incise_bridge::device::RosDevice;
use incise_bridge::{dds, Profile};
use incise_haptic::rt::Ticker;
use incise_msgs::shm::monotonic_ns;
use nalgebra::Vector3;
use std::process::{Command, Stdio};

#[derive(Args)]
pub struct BenchBridgeArgs {
    /// Seconds of measurement (after discovery and contact).
    #[arg(long, default_value_t = 10.0)]
    pub duration: f64,
    /// The haptic loop's spin before each deadline, µs (`incise haptic --spin-us`).
    #[arg(long, default_value_t = 400)]
    pub spin_us: u64,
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
    crate::nodes::install_stop_handler();
    let exe = std::env::current_exe()?;
    let domain = format!("bench-bridge-{}", std::process::id());
    // ROS_DOMAIN_ID when set; else a domain of our own, so that a lab's graph is not disturbed
    let ros_domain = match std::env::var("ROS_DOMAIN_ID") {
        Ok(_) => dds::domain_id_from_env()?,
        Err(_) => (std::process::id() % 100 + 100) as u16,
    };
    let total = format!("{}", a.duration + 40.0);
    let summary = std::env::temp_dir().join(format!("{domain}-bridge.json"));
    let haptic_summary = std::env::temp_dir().join(format!("{domain}-haptic.json"));
    let spawn = |args: &[&str]| {
        Command::new(&exe)
            .args(args)
            .env(incise_msgs::bus::DOMAIN_VAR, &domain)
            .env("ROS_DOMAIN_ID", ros_domain.to_string())
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .spawn()
            .with_context(|| format!("starting `incise {}`", args[0]))
    };
    let mut haptic_args: Vec<String> = [
        "haptic",
        "--spin-us",
        &a.spin_us.to_string(),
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
    for c in &children {
        // SAFETY: SIGTERM to our own children; they write their summaries and exit
        unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
    }
    for c in &mut children {
        let _ = c.wait();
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

/// Discovery and contact first (the device presses until it feels the sphere), then
/// `duration` of poses each millisecond and pings half a period after them.
fn measure(a: &BenchBridgeArgs, ros_domain: u16) -> Result<(RosDevice, RawPing, u64)> {
    let mut dev = RosDevice::new(Profile::load("generic")?, "/", ros_domain, None)?;
    let echo = RawEcho::start(ros_domain, None)?;
    let mut ping = RawPing::new(ros_domain, None)?;
    // the 1 cm tool descends on the sphere (top 8 cm up, sagging under gravity) at 5 mm/s
    // until it feels it, then holds 3 mm deeper than the first touch
    let start_z = 0.08 + 0.01 + 0.004;
    let mut hold_z = None::<f64>;
    let at = |t: f64, hold: Option<f64>| {
        Vector3::new(0.04, 0.04, hold.unwrap_or((start_z - 0.005 * t).max(0.05)))
    };
    let period = 1_000_000;
    let mut ticker = Ticker::new(period, 0);
    let t0 = monotonic_ns();
    let secs = |now: u64| (now - t0) as f64 * 1e-9;
    let mut felt = None;
    while felt.is_none() {
        let (now, _) = ticker.wait();
        ensure!(
            secs(now) < 30.0,
            "no force over ROS 2 within 30 s ({} forces received, newest {:?} N; {} of {} pings came back): the bridge was not discovered or the graph failed",
            dev.forces_received, dev.force.as_slice(), ping.round_trip.len(), ping.sent
        );
        ensure!(!crate::nodes::stopped(), "stopped");
        dev.take_forces();
        ping.take_pongs();
        if hold_z.is_none() && dev.force.z > 0.01 {
            hold_z = Some(at(secs(now), None).z - 0.003);
            tracing::info!("touched at z = {:.4} m", at(secs(now), None).z);
        }
        dev.send_pose(&at(secs(now), hold_z));
        ping.ping();
        if hold_z.is_some() && dev.force.z > 0.05 && ping.round_trip.len() > 10 {
            felt = Some(now);
        }
    }
    // measure from here: what came before was discovery and start-up
    dev.round_trip.reset();
    ping.round_trip.reset();
    let start = monotonic_ns();
    let end = start + (a.duration * 1e9) as u64;
    let mut now = start;
    while now < end && !crate::nodes::stopped() {
        let (deadline, _) = ticker.wait();
        dev.send_pose(&at(secs(deadline), hold_z));
        // the ping half a period later; the round trips are timed from RustDDS's reception
        // stamps, so two looks a period suffice and leave the CPUs to the graph
        sleep_until(deadline + period / 2);
        dev.take_forces();
        ping.take_pongs();
        ping.ping();
        sleep_until(deadline + period - 100_000);
        dev.take_forces();
        ping.take_pongs();
        now = monotonic_ns();
    }
    let echoed = echo.finish();
    Ok((dev, ping, echoed))
}

fn sleep_until(t_ns: u64) {
    let now = monotonic_ns();
    if t_ns > now {
        std::thread::sleep(std::time::Duration::from_nanos(t_ns - now));
    }
}
