//! `incise bench loop`: the haptic loop's wake-up latency under load (the fem cutting at full
//! speed plus two CPU hogs) beside cyclictest at the same priority in the same run, and the
//! pose → force latency through shared memory measured from the stamps in the messages.

use anyhow::{anyhow, Result};
use clap::Args;
use incise_msgs::bus::{latest, Bus};
use incise_msgs::shm::{monotonic_ns, service, ToolWrench};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

#[derive(Args)]
pub struct BenchLoopArgs {
    #[arg(long, default_value_t = 20.0)]
    pub duration: f64,
    /// SCHED_FIFO priority for the loop and cyclictest (refused without privileges: both then
    /// run at normal priority and the report says so).
    #[arg(long, default_value_t = 80)]
    pub priority: i32,
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: BenchLoopArgs) -> Result<()> {
    crate::nodes::install_stop_handler();
    let exe = std::env::current_exe()?;
    let _ = &exe;
    let dir = tempfile_dir()?;
    let summary = dir.join("haptic.json");
    let path = dir.join("cut.csv");
    // the breast scene's scripted cut as a device path
    {
        let scene = incise_fem::Scene::load("breast")?;
        let t = scene.tissue(&mut |_, _| {})?;
        let (lo, hi) = crate::tissue::body_bounds(&t);
        let margin = t.tool.as_ref().map(|t| t.repulsion.bound()).unwrap_or(0.01);
        let mut text = String::from("# incise bench loop: scripted cut\n");
        for i in 0..=((a.duration + 2.0) * 100.0) as usize {
            let tt = i as f64 * 0.01;
            let p = crate::tissue::scripted_cut(lo, hi, margin, tt).position;
            text.push_str(&format!("{tt}, {}, {}, {}\n", p.x, p.y, p.z));
        }
        std::fs::write(&path, text)?;
    }
    let spawn = |args: &[&str]| -> Result<Child> {
        Ok(Command::new(&exe)
            .args(args)
            .stdout(Stdio::null())
            .spawn()?)
    };
    let prio = a.priority.to_string();
    let phase = format!("{}", a.duration);
    // the load, for the whole benchmark: the fem cutting at full speed (its device on CPU 0) and
    // two CPU hogs
    let total = format!("{}", 2.0 * a.duration + 3.0);
    let bus = Bus::new("incise-bench-loop")?;
    let wrench = bus.subscriber::<ToolWrench>(service::TOOL_WRENCH)?;
    let mut fem = spawn(&["fem", "breast", "--free-run", "--duration", &total])?;
    let mut devsim = spawn(&[
        "devsim",
        "--scene",
        "breast",
        "--tool-path",
        path.to_str().unwrap(),
        "--duration",
        &total,
        "--fifo",
        &prio,
        "--cpu",
        "0",
    ])?;
    let stop = Arc::new(AtomicBool::new(false));
    let hogs: Vec<_> = (0..2)
        .map(|_| {
            let s = stop.clone();
            std::thread::spawn(move || {
                let mut x = 0u64;
                while !s.load(Ordering::Relaxed) {
                    x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
                    std::hint::black_box(x);
                }
            })
        })
        .collect();
    std::thread::sleep(std::time::Duration::from_secs(1));
    // phase 1: the machine's floor — cyclictest at the priority, period and CPU of the loop
    let ct = match Command::new("cyclictest")
        .args([
            "-t1",
            "-p",
            &prio,
            "-i",
            "1000",
            "-a",
            "1",
            "-m",
            "-q",
            "-D",
            &format!("{}", a.duration as u64),
            "-h",
            "20000",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
    {
        Ok(child) => Some(parse_cyclictest_histogram(&String::from_utf8_lossy(
            &child.wait_with_output()?.stdout,
        ))),
        Err(e) => {
            eprintln!("cyclictest not available ({e}): install Debian's rt-tests for the baseline");
            None
        }
    };
    // phase 2: the haptic loop, same priority, period and CPU, same load
    let mut haptic = spawn(&[
        "haptic",
        "--fifo",
        &prio,
        "--cpu",
        "1",
        "--duration",
        &phase,
        "--summary",
        summary.to_str().unwrap(),
    ])?;
    let mut shm = hdrhistogram::Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3).unwrap();
    let end = monotonic_ns() + (a.duration * 1e9) as u64;
    let mut last_seq = 0;
    while monotonic_ns() < end && !crate::nodes::stopped() {
        std::thread::sleep(std::time::Duration::from_micros(200));
        if let Some(w) = latest(&wrench) {
            if w.seq != last_seq && w.pose_stamp_ns > 0 && w.stamp_ns >= w.pose_stamp_ns {
                shm.saturating_record((w.stamp_ns - w.pose_stamp_ns).max(1));
                last_seq = w.seq;
            }
        }
    }
    let _ = haptic.wait();
    stop.store(true, Ordering::Relaxed);
    for h in hogs {
        let _ = h.join();
    }
    for c in [&mut fem, &mut devsim] {
        // SAFETY: SIGTERM to our own children
        unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
        let _ = c.wait();
    }
    let hs: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&summary).map_err(|e| anyhow!("haptic summary: {e}"))?,
    )?;
    let ct_v = ct.as_ref().map(|h| crate::stats::percentiles(h, 1.0));
    let ratio = |k: &str| {
        ct_v.as_ref()
            .and_then(|c| Some(hs["wakeup_us"][k].as_f64()? / c[k].as_f64()?.max(1e-9)))
    };
    let report = serde_json::json!({
        "machine": crate::stats::machine(),
        "duration_s": a.duration,
        "priority": a.priority,
        "load": "fem on the breast scene cutting at full speed (free-running) + two CPU hogs",
        "loop": { "wakeup_us": hs["wakeup_us"], "missed": hs["missed"], "ticks": hs["ticks"] },
        "cyclictest": { "wakeup_us": ct_v },
        "ratio_to_cyclictest": { "p99": ratio("p99"), "p999": ratio("p999") },
        "shm": { "pose_to_force_us": crate::stats::percentiles(&shm, 1e-3) },
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        let row = |name: &str, v: &serde_json::Value| {
            let g = |k: &str| {
                v[k].as_f64()
                    .map(|x| format!("{x:10.1}"))
                    .unwrap_or_else(|| format!("{:>10}", "—"))
            };
            println!(
                "{name:<28} {} {} {} {}",
                g("p50"),
                g("p99"),
                g("p999"),
                g("max")
            );
        };
        println!(
            "machine {}; SCHED_FIFO {}; load: {}",
            report["machine"], a.priority, report["load"]
        );
        println!(
            "{:<28} {:>10} {:>10} {:>10} {:>10}",
            "µs", "p50", "p99", "p99.9", "max"
        );
        row("loop wake-up", &report["loop"]["wakeup_us"]);
        row("cyclictest wake-up", &report["cyclictest"]["wakeup_us"]);
        row("pose → force (shm)", &report["shm"]["pose_to_force_us"]);
        println!(
            "loop / cyclictest: p99 {:?}, p99.9 {:?}; missed deadlines {}",
            report["ratio_to_cyclictest"]["p99"],
            report["ratio_to_cyclictest"]["p999"],
            report["loop"]["missed"]
        );
    }
    Ok(())
}

/// cyclictest -h: lines "NNNNNN CCCCCC" (µs, count) for the one thread.
fn parse_cyclictest_histogram(text: &str) -> hdrhistogram::Histogram<u64> {
    let mut h = hdrhistogram::Histogram::<u64>::new_with_bounds(1, 10_000_000, 3).unwrap();
    for line in text.lines() {
        if line.starts_with('#') {
            continue;
        }
        let mut it = line.split_whitespace();
        if let (Some(us), Some(n)) = (it.next(), it.next()) {
            if let (Ok(us), Ok(n)) = (us.parse::<u64>(), n.parse::<u64>()) {
                if n > 0 {
                    let _ = h.record_n(us.max(1), n);
                }
            }
        }
    }
    h
}

fn tempfile_dir() -> Result<std::path::PathBuf> {
    let d = std::env::temp_dir().join(format!("incise-bench-loop-{}", std::process::id()));
    std::fs::create_dir_all(&d)?;
    Ok(d)
}
