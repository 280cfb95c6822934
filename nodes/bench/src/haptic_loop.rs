//! `incise bench loop`: the haptic loop's wake-up latency under load (the fem cutting at full
//! speed plus two CPU hogs) beside cyclictest at the same priority in the same run, and the
//! pose → force latency through shared memory measured from the stamps in the messages.

use anyhow::{anyhow, Result};
use clap::Args;
use incise_msgs::bus::{drain, Bus};
use incise_msgs::shm::{topic, ToolWrench};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

#[derive(Args)]
pub struct BenchLoopArgs {
    #[arg(long, default_value_t = 20.0, value_parser = incise_launch::flags::seconds, allow_hyphen_values = true)]
    pub duration: f64,
    /// SCHED_FIFO priority for the loop and cyclictest (refused without privileges: both then
    /// run at normal priority and the report says so).
    #[arg(long, default_value_t = 80)]
    pub priority: i32,
    /// The loop's final spin before each deadline, µs (`incise haptic --spin-us`).
    #[arg(long, default_value_t = 400)]
    pub spin_us: u64,
    /// CPU of the virtual device (the loop and cyclictest run on CPU 1). 0: beside the load.
    /// 1: sharing the loop's core at one priority above it — measured worse here (the switch
    /// to the loop costs ~10 µs and the device delays the loop's wake-up).
    #[arg(long, default_value_t = 0)]
    pub device_cpu: usize,
    /// Turns each of cyclictest and the loop take (interleaved), splitting `duration`.
    #[arg(long, default_value_t = 10)]
    pub rounds: u32,
    /// Also run each loop turn a second time with `incise record` writing every service to a
    /// bag, and compare the loop's jitter with and without it.
    #[arg(long)]
    pub record: bool,
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: BenchLoopArgs) -> Result<()> {
    incise_launch::install_stop_handler();
    let dir = tempfile_dir()?;
    let summary = dir.join("haptic.json");
    let path = dir.join("cut.csv");
    // how long the load runs: it is stopped at the end, this only bounds it should we die
    let load_s = 2.0 * a.duration + 2.0 * a.rounds as f64 + 30.0;
    write_cut_path(&path, load_s)?;
    let launcher = incise_launch::Launcher::this_binary()?.quiet();
    let spawn = |args: &[&str]| -> Result<Child> {
        let argv: Vec<String> = args.iter().map(|s| s.to_string()).collect();
        Ok(launcher.spawn(&argv)?)
    };
    let prio = a.priority.to_string();
    // the device's servo loop one above the haptic loop, as a driver's would be
    let dev_prio = (a.priority + 1).min(99).to_string();
    // the load, for the whole benchmark: the fem cutting at full speed (its device on CPU 0) and
    // two CPU hogs
    let total = format!("{load_s}");
    let bus = Bus::new("incise-bench-loop")?;
    let wrench = bus.subscriber(topic::TOOL_WRENCH)?;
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
        &dev_prio,
        "--cpu",
        &a.device_cpu.to_string(),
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
    // cyclictest and the loop take turns, `rounds` times each, at the same priority, period and
    // CPU under the same load: slow drifts of a shared or virtual machine hit both alike
    let rounds = a.rounds.max(1);
    let turn = a.duration / rounds as f64;
    let mut m = Measured::new();
    let mut ct_missing = None;
    for _ in 0..rounds {
        if incise_launch::stopped() {
            break;
        }
        if ct_missing.is_none() {
            match cyclictest(&prio, turn) {
                Ok(h) => {
                    m.ct.get_or_insert_with(|| {
                        hdrhistogram::Histogram::new_with_bounds(1, 10_000_000, 3)
                            .expect("static histogram bounds")
                    })
                    .add(&h)?;
                }
                Err(e) => {
                    eprintln!(
                        "cyclictest not available ({e}): install Debian's rt-tests for the baseline"
                    );
                    ct_missing = Some(e);
                }
            }
        }
        for recording in [false, true] {
            if recording && !a.record {
                continue;
            }
            let turn = Turn {
                spawn: &spawn,
                prio: &prio,
                secs: turn,
                spin_us: a.spin_us,
                summary: &summary,
                bag: &dir.join("turn.mcap"),
                recording,
            };
            m.loop_turn(&turn, &wrench)?;
        }
    }
    stop.store(true, Ordering::Relaxed);
    for h in hogs {
        let _ = h.join();
    }
    for c in [&mut fem, &mut devsim] {
        incise_launch::terminate(c, std::time::Duration::from_secs(20));
    }
    let loop_v = crate::stats::percentiles(&m.ours, 1e-3);
    let ct_v = m.ct.as_ref().map(|h| crate::stats::percentiles(h, 1.0));
    let ratio = |k: &str| {
        ct_v.as_ref()
            .and_then(|c| Some(loop_v[k].as_f64()? / c[k].as_f64()?.max(1e-9)))
    };
    let report = serde_json::json!({
        "machine": crate::stats::machine(),
        "duration_s": a.duration,
        "priority": a.priority,
        "load": "fem on the breast scene cutting at full speed (free-running) + two CPU hogs",
        "rounds": rounds,
        "loop": {
            "wakeup_us": loop_v,
            "timer_wakeup_us": crate::stats::percentiles(&m.ours_sleep, 1e-3),
            // the machine's own stalls of a running SCHED_FIFO thread, per final spin
            "spin_gap_us": crate::stats::percentiles(&m.spin_gap, 1e-3),
            "spins_stalled_over_20us": 1.0 - m.spin_gap.quantile_below(20_000),
            "missed": m.missed,
            "ticks": m.ticks,
            "spin_us": a.spin_us,
        },
        "cyclictest": { "wakeup_us": ct_v },
        "ratio_to_cyclictest": { "p99": ratio("p99"), "p999": ratio("p999") },
        "shm": { "pose_to_force_us": crate::stats::percentiles(&m.shm, 1e-3) },
        "recording": if a.record {
            let rv = crate::stats::percentiles(&m.ours_rec, 1e-3);
            let r = |k: &str| Some(rv[k].as_f64()? / loop_v[k].as_f64()?.max(1e-9));
            serde_json::json!({
                "wakeup_us": rv,
                "timer_wakeup_us": crate::stats::percentiles(&m.ours_rec_sleep, 1e-3),
                "messages_recorded": m.recorded,
                "ratio_to_without": { "p99": r("p99"), "p999": r("p999") },
            })
        } else {
            serde_json::Value::Null
        },
    });
    let _ = std::fs::remove_dir_all(&dir);
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_table(&report, &a);
    }
    Ok(())
}

/// One turn of the haptic loop (or of it with a recorder beside it).
struct Turn<'a> {
    spawn: &'a dyn Fn(&[&str]) -> Result<Child>,
    prio: &'a str,
    secs: f64,
    spin_us: u64,
    summary: &'a std::path::Path,
    bag: &'a std::path::Path,
    recording: bool,
}

/// What the turns measured, summed over rounds.
struct Measured {
    ct: Option<hdrhistogram::Histogram<u64>>,
    ours: hdrhistogram::Histogram<u64>,
    ours_sleep: hdrhistogram::Histogram<u64>,
    spin_gap: hdrhistogram::Histogram<u64>,
    ours_rec: hdrhistogram::Histogram<u64>,
    ours_rec_sleep: hdrhistogram::Histogram<u64>,
    recorded: u64,
    shm: hdrhistogram::Histogram<u64>,
    ticks: u64,
    missed: u64,
}

impl Measured {
    fn new() -> Self {
        let h = hdrhistogram::Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3)
            .expect("static histogram bounds");
        Self {
            ct: None,
            ours: h.clone(),
            ours_sleep: h.clone(),
            spin_gap: h.clone(),
            ours_rec: h.clone(),
            ours_rec_sleep: h.clone(),
            recorded: 0,
            shm: h,
            ticks: 0,
            missed: 0,
        }
    }

    /// Run the loop for one turn under the load; add its wake-ups (from its summary) and the
    /// pose → force latencies seen on the bus.
    fn loop_turn(&mut self, t: &Turn, wrench: &incise_msgs::bus::Sub<ToolWrench>) -> Result<()> {
        let (bag, summary, recording) = (t.bag, t.summary, t.recording);
        let mut recorder = if recording {
            let _ = std::fs::remove_file(bag);
            let r = (t.spawn)(&["record", "-o", bag.to_str().unwrap_or_default()])?;
            while !bag.exists() {
                std::thread::sleep(std::time::Duration::from_millis(5));
            }
            Some(r)
        } else {
            None
        };
        let mut haptic = (t.spawn)(&[
            "haptic",
            "--fifo",
            t.prio,
            "--cpu",
            "1",
            "--duration",
            &format!("{}", t.secs),
            // the spinning loop's timer wake-ups are what this bench measures
            "--pose-wake",
            "spin",
            "--spin-us",
            &t.spin_us.to_string(),
            "--summary",
            summary.to_str().unwrap(),
        ])?;
        // every wrench the loop publishes (the buffer holds 16: drain well within 16 ms); a pose
        // is answered by the first wrench that carries it (later ticks that find no newer pose
        // repeat it: those measure the device's gaps, not the path through shared memory)
        let mut last_pose = 0;
        while haptic.try_wait()?.is_none() {
            std::thread::sleep(std::time::Duration::from_millis(2));
            drain(wrench, |w| {
                if w.pose_seq != last_pose && w.pose_stamp_ns > 0 && w.stamp_ns >= w.pose_stamp_ns {
                    if !recording {
                        self.shm
                            .saturating_record((w.stamp_ns - w.pose_stamp_ns).max(1));
                    }
                    last_pose = w.pose_seq;
                }
            });
        }
        let hs: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(summary).map_err(|e| anyhow!("haptic summary: {e}"))?,
        )?;
        if let Some(mut r) = recorder.take() {
            // it finishes the bag
            incise_launch::terminate(&mut r, std::time::Duration::from_secs(20));
            self.recorded += incise_recorder::read::info(bag)?.messages;
        }
        let (w, sl) = if recording {
            (&mut self.ours_rec, &mut self.ours_rec_sleep)
        } else {
            (&mut self.ours, &mut self.ours_sleep)
        };
        for (h, key) in [
            (w, "wakeup_ns_histogram"),
            (sl, "sleep_wakeup_ns_histogram"),
        ] {
            anyhow::ensure!(
                crate::stats::histogram_add_json(h, &hs[key]),
                "haptic summary {}: no {key}",
                summary.display()
            );
        }
        if recording {
            return Ok(());
        }
        anyhow::ensure!(
            crate::stats::histogram_add_json(&mut self.spin_gap, &hs["spin_gap_ns_histogram"]),
            "haptic summary {}: no spin_gap_ns_histogram",
            summary.display()
        );
        self.ticks += hs["ticks"].as_u64().unwrap_or(0);
        self.missed += hs["missed"].as_u64().unwrap_or(0);
        Ok(())
    }
}

/// The breast scene's scripted cut as a device path (CSV at 100 Hz for `load_s` seconds).
fn write_cut_path(path: &std::path::Path, load_s: f64) -> Result<()> {
    let scene = incise_fem::Scene::load("breast")?;
    let (lo, hi, margin) = incise_devsim::body_box(&scene);
    let mut text = String::from("# incise bench loop: scripted cut\n");
    for i in 0..=(load_s * 100.0) as usize {
        let tt = i as f64 * 0.01;
        let p = incise_devsim::scripted_cut(lo, hi, margin, tt).position;
        text.push_str(&format!("{tt}, {}, {}, {}\n", p.x, p.y, p.z));
    }
    incise_msgs::output::write_bytes(path, &[], text.as_bytes())?;
    Ok(())
}

/// The report as a table.
fn print_table(report: &serde_json::Value, a: &BenchLoopArgs) {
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
    row(
        "  its timer (before spin)",
        &report["loop"]["timer_wakeup_us"],
    );
    row("  stall while spinning", &report["loop"]["spin_gap_us"]);
    row("cyclictest wake-up", &report["cyclictest"]["wakeup_us"]);
    row("pose → force (shm)", &report["shm"]["pose_to_force_us"]);
    if a.record {
        row("loop wake-up, recording", &report["recording"]["wakeup_us"]);
        println!(
            "recording on / off: p99 {:.2}, p99.9 {:.2} ({} messages recorded)",
            report["recording"]["ratio_to_without"]["p99"]
                .as_f64()
                .unwrap_or(f64::NAN),
            report["recording"]["ratio_to_without"]["p999"]
                .as_f64()
                .unwrap_or(f64::NAN),
            report["recording"]["messages_recorded"]
        );
    }
    println!(
        "loop / cyclictest: p99 {:.2}, p99.9 {:.2}; missed deadlines {}; spins the machine stalled > 20 µs: {:.1} %",
        report["ratio_to_cyclictest"]["p99"].as_f64().unwrap_or(f64::NAN),
        report["ratio_to_cyclictest"]["p999"].as_f64().unwrap_or(f64::NAN),
        report["loop"]["missed"],
        100.0 * report["loop"]["spins_stalled_over_20us"].as_f64().unwrap_or(f64::NAN)
    );
}

/// One cyclictest run on CPU 1 at `prio`, 1 ms period, for `secs`; its latency histogram (µs).
pub(crate) fn cyclictest(prio: &str, secs: f64) -> Result<hdrhistogram::Histogram<u64>> {
    CyclictestRun::start(prio, secs)?.result(false)
}

/// cyclictest running in the background (CPU 1, 1 ms period) until [`CyclictestRun::finish`]
/// or its duration; dropped unfinished, it is killed (it never outlives the bench).
pub(crate) struct CyclictestRun(Option<std::process::Child>);

impl CyclictestRun {
    pub(crate) fn start(prio: &str, secs: f64) -> Result<Self> {
        let child = Command::new("cyclictest")
            .args([
                "-t1",
                "-p",
                prio,
                "-i",
                "1000",
                "-a",
                "1",
                "-m",
                "-q",
                "-D",
                &format!("{}", secs.ceil().max(1.0) as u64),
                "-h",
                &CYCLICTEST_HIST_US.to_string(),
            ])
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()?;
        Ok(Self(Some(child)))
    }

    /// Stop it now (SIGINT: cyclictest then prints its histogram, rt-tests
    /// src/cyclictest/cyclictest.c `sighand`) and read its histogram. Not within its first
    /// moments: a SIGINT before it has set its handler up ends it without one.
    pub(crate) fn finish(self) -> Result<hdrhistogram::Histogram<u64>> {
        self.result(true)
    }

    /// Its histogram, once it has ended: stopped now (`stop`), or at the end of its duration.
    fn result(mut self, stop: bool) -> Result<hdrhistogram::Histogram<u64>> {
        let child = self.0.take().expect("read once");
        if stop {
            // SAFETY: kill with a pid of our own child, which has not been waited for yet.
            unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
        }
        let out = child.wait_with_output()?;
        anyhow::ensure!(
            out.status.success(),
            "cyclictest exited with {}",
            out.status
        );
        Ok(parse_cyclictest_histogram(&String::from_utf8_lossy(
            &out.stdout,
        )))
    }
}

impl Drop for CyclictestRun {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// cyclictest's histogram bound (`-h`), µs: wake-ups this late or later are only counted, as
/// "Histogram Overflows".
const CYCLICTEST_HIST_US: u64 = 20_000;

/// cyclictest -h: lines "NNNNNN CCCCCC" (µs, count) for the one thread, and its overflow count
/// ("# Histogram Overflows: 00002"), recorded at the bound — the least they can be, so that
/// what is derived from them (the deadlines missed) never charges cyclictest more than it did.
fn parse_cyclictest_histogram(text: &str) -> hdrhistogram::Histogram<u64> {
    let mut h = hdrhistogram::Histogram::<u64>::new_with_bounds(1, 10_000_000, 3).unwrap();
    for line in text.lines() {
        if let Some(rest) = line.strip_prefix("# Histogram Overflows:") {
            if let Some(Ok(n)) = rest.split_whitespace().next().map(str::parse::<u64>) {
                if n > 0 {
                    let _ = h.record_n(CYCLICTEST_HIST_US, n);
                }
            }
            continue;
        }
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

/// The deadlines a periodic thread missed, from its wake-up latencies (any unit, with `period`
/// in the same): a wake-up `L` late has let ⌊L / period⌋ later deadlines pass, which get no
/// wake-up of their own — cyclictest skips them (rt-tests src/cyclictest/cyclictest.c,
/// `timerthread`: "while (tsgreater(&now, &next))" after each sample), as the loop's `Ticker`
/// does, which counts each one it skips. So a 5 ms stall is five deadlines for both, not one.
pub(crate) fn missed_deadlines(latency: &hdrhistogram::Histogram<u64>, period: u64) -> u64 {
    latency
        .iter_recorded()
        .map(|v| latency.lowest_equivalent(v.value_iterated_to()) / period * v.count_at_value())
        .sum()
}

fn tempfile_dir() -> Result<std::path::PathBuf> {
    let d = std::env::temp_dir().join(format!("incise-bench-loop-{}", std::process::id()));
    std::fs::create_dir_all(&d)?;
    Ok(d)
}

#[cfg(test)]
mod tests {
    use super::{missed_deadlines, parse_cyclictest_histogram};

    /// What `cyclictest -q -h 20000` prints (rt-tests src/cyclictest/cyclictest.c, `print_hist`),
    /// cut to its non-empty rows: 5 wake-ups at 12 µs, one 1.5 ms late (one deadline passed),
    /// one 3.2 ms late (three), and two over the bound (20 each at the least).
    const OUTPUT: &str = "# Histogram\n000011 000000\n000012 000005\n001500 000001\n003200 000001\n# Total: 000000009\n# Min Latencies: 00012\n# Avg Latencies: 00020\n# Max Latencies: 25000\n# Histogram Overflows: 00002\n# Histogram Overflow at cycle number:\n# Thread 0: 01234 05678\n";

    #[test]
    fn cyclictest_misses_every_deadline_its_late_wake_ups_let_pass() {
        let h = parse_cyclictest_histogram(OUTPUT);
        assert_eq!(h.len(), 9, "every wake-up, the overflows too");
        assert_eq!(missed_deadlines(&h, 1000), 1 + 3 + 2 * 20);
        // the wake-ups a period late or more: what was counted before, one per stall
        assert_eq!(h.count_between(1000, u64::MAX), 4);
    }
}
