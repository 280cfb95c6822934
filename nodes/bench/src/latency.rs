//! `incise bench latency`: can this path be trusted with a device? A closed loop through the
//! real nodes (fem on the breast scene, the haptic loop, the bridge) with a scripted device
//! cutting the tissue, over shared memory (devsim) and over ROS 2 (this process as the device's
//! driver), each under a load: none, CPU hogs, the fem cutting at full speed, a message flood on
//! the bridge. Pose → force latency comes from the stamps inside the messages; beside it, in the
//! same run and under the same load, its baselines: cyclictest beside the loop, a raw
//! iceoryx2 ping-pong (shared memory), a raw RustDDS round trip (ROS 2). Every figure is reported
//! with its baseline and the ratio to it; `--report DIR` writes JSON, a Markdown summary, PNG
//! plots and an MCAP recording of the run.
//!
//! Per transport and load, `--rounds` times: the loop's turn (a fresh haptic process, its first
//! 300 ms left out) with cyclictest beside it on its CPU, one priority above it (the machine's
//! own missed deadlines at the same moments, under the same traffic), then the transport
//! baseline's — turns, so that the baselines and the loop meet the same load and the same drifts
//! of a shared machine, and the busy-polling baselines do not steal the loop's CPU.
//!
//! `--sweep SPIN:WINDOW,…` measures the loop under several timing settings in one run, their
//! turns interleaved within each round (each with its own cyclictest and baseline turns), and
//! reports the trade between missed deadlines and pose → force p99 with its Pareto front.

use crate::bridge::RosRig;
use crate::stats::percentiles;
use anyhow::{anyhow, bail, ensure, Context, Result};
use clap::{Args, ValueEnum};
use hdrhistogram::Histogram;
use incise_haptic::rt::{self, RtSetup, Ticker};
use incise_msgs::bus::{drain, publish, warm_publisher, warm_subscriber, Bus};
use incise_msgs::shm::{monotonic_ns, topic, ToolPose, ToolWrench, Topic};
use nalgebra::Vector3;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

/// The scenes: the sphere pressed 6 mm deep (a light fem at 40 Hz: the loads are what is added
/// to it), and for the cut load the breast scene cut by its scalpel at full speed.
fn scene_of(load: Load) -> (&'static str, bool) {
    match load {
        Load::Cut => ("breast", true),
        _ => ("sphere", false),
    }
}
/// The baseline's round trip: a pose out, a wrench back, on topics of their own.
const PING: Topic<ToolPose> = Topic::new("incise/bench/ping");
const PONG: Topic<ToolWrench> = Topic::new("incise/bench/pong");
const PERIOD_NS: u64 = 1_000_000;
/// The raw ping-pong's bursts (see [`pong`]).
const BURST_NS: u64 = 800_000_000;
/// The loop's first moments after its process starts (ports, page faults) are start-up.
const WARMUP_S: f64 = 0.3;
/// Ratio targets (issue 06): shared memory p99 ≤ 50× raw iceoryx2, ROS 2 p99 ≤ 1.5× raw RustDDS.
const TARGET_SHM: f64 = 50.0;
const TARGET_ROS2: f64 = 1.5;

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Load {
    None,
    Cpu,
    Cut,
    Flood,
    /// Each of the others in turn.
    All,
}

impl Load {
    fn name(self) -> &'static str {
        match self {
            Load::None => "none",
            Load::Cpu => "cpu",
            Load::Cut => "cut",
            Load::Flood => "flood",
            Load::All => "all",
        }
    }
    fn description(self, flood_hz: f64) -> String {
        match self {
            Load::None => "the fem at its 40 Hz on the sphere scene, the device pressing 6 mm in".into(),
            Load::Cpu => format!(
                "as none, plus two CPU hogs ({})",
                if have("stress-ng") {
                    "stress-ng --cpu 2"
                } else {
                    "built in: two busy shells"
                }
            ),
            Load::Cut => "the fem on the breast scene cutting at full speed (free-running, no 40 Hz pacing), the device's scalpel sweeping through it".into(),
            Load::Flood => format!(
                "as none, plus {flood_hz:.0} poses/s the bridge must reject, from another ROS 2 participant on its pose topic"
            ),
            Load::All => String::new(),
        }
    }
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Transport {
    Shm,
    Ros2,
    Both,
}

impl Transport {
    fn name(self) -> &'static str {
        match self {
            Transport::Shm => "shm",
            Transport::Ros2 => "ros2",
            Transport::Both => "both",
        }
    }
}

/// How the loop waits for the poses: the flag of `incise haptic --pose-wake` and of this bench
/// ([`incise_haptic::node::PoseWake`], which has no clap).
#[derive(ValueEnum, Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord)]
pub enum PoseWake {
    /// Spin before each deadline and after it for the pose.
    Spin,
    /// Blocked on the pose topic's event, each pose answered as it comes (the default).
    #[default]
    Event,
}

impl PoseWake {
    pub fn name(self) -> &'static str {
        match self {
            Self::Spin => "spin",
            Self::Event => "event",
        }
    }

    pub fn wake(self) -> incise_haptic::node::PoseWake {
        match self {
            Self::Spin => incise_haptic::node::PoseWake::Spin,
            Self::Event => incise_haptic::node::PoseWake::Event,
        }
    }
}

/// The loop's timing settings that trade latency against deadlines (`incise haptic --spin-us
/// --pose-window-us --pose-prediction-ms --pose-wake`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct LoopSetting {
    pub spin_us: u64,
    pub pose_window_us: u64,
    /// A pose older than a period when the window closes is predicted this far on (0: held).
    pub pose_prediction_ms: u64,
    pub wake: PoseWake,
}

impl LoopSetting {
    /// `SPIN:WINDOW:PREDICTION[:event]`, as the flag takes it.
    fn label(&self) -> String {
        let wake = match self.wake {
            PoseWake::Spin => "",
            PoseWake::Event => ":event",
        };
        format!(
            "{}:{}:{}{wake}",
            self.spin_us, self.pose_window_us, self.pose_prediction_ms
        )
    }

    /// The setting a cell's report was measured with (the run's own when it did not sweep).
    fn of(report: &Value) -> Option<Self> {
        let l = &report["loop_setting"];
        Some(Self {
            spin_us: l["spin_us"].as_u64()?,
            pose_window_us: l["pose_window_us"].as_u64()?,
            pose_prediction_ms: l["pose_prediction_ms"].as_u64().unwrap_or(0),
            wake: match l["pose_wake"].as_str() {
                Some("event") => PoseWake::Event,
                _ => PoseWake::Spin,
            },
        })
    }
}

/// The longest pose prediction `incise haptic --pose-prediction-ms` takes, ms: a setting beyond
/// it is refused here, not by the loop's process halfway through a run.
const MAX_PREDICTION_MS: u64 = 10;

fn loop_setting(text: &str) -> Result<LoopSetting, String> {
    let expected = || {
        format!("{text:?}: expected SPIN_US:POSE_WINDOW_US[:POSE_PREDICTION_MS[:spin|event]], e.g. 400:150:2 or 50:50:2:event")
    };
    let (spin, rest) = text.split_once(':').ok_or_else(expected)?;
    let (window, prediction) = match rest.split_once(':') {
        Some((w, p)) => (w, Some(p)),
        None => (rest, None),
    };
    let (prediction, wake) = match prediction.map(|p| p.split_once(':')) {
        Some(Some((p, w))) => (Some(p), Some(w)),
        Some(None) => (prediction, None),
        None => (None, None),
    };
    let wake = match wake.map(str::trim) {
        None | Some("spin") => PoseWake::Spin,
        Some("event") => PoseWake::Event,
        Some(w) => {
            return Err(format!(
                "{text:?}: the pose wake {w:?} is neither `spin` nor `event`"
            ))
        }
    };
    let us = |v: &str, what: &str| {
        v.trim()
            .parse::<u64>()
            .ok()
            .filter(|&x| x <= 1_000_000)
            .ok_or_else(|| format!("{text:?}: {what} {v:?} is not a whole number of µs up to 1 s"))
    };
    let prediction = match prediction {
        None => 0,
        Some(p) => p
            .trim()
            .parse::<u64>()
            .ok()
            .filter(|&x| x <= MAX_PREDICTION_MS)
            .ok_or_else(|| {
                format!(
                    "{text:?}: the pose prediction {p:?} is not a whole number of ms up to {MAX_PREDICTION_MS}"
                )
            })?,
    };
    Ok(LoopSetting {
        spin_us: us(spin, "the spin")?,
        pose_window_us: us(window, "the pose window")?,
        pose_prediction_ms: prediction,
        wake,
    })
}

#[derive(Args, Clone)]
pub struct BenchLatencyArgs {
    /// Seconds the loop (and cyclictest beside it) is measured per transport and load (split
    /// over the rounds); the transport baseline gets half as long again.
    #[arg(long, default_value_t = 10.0, value_parser = incise_launch::flags::seconds, allow_hyphen_values = true)]
    pub duration: f64,
    #[arg(long, value_enum, default_value = "all")]
    pub load: Load,
    #[arg(long, value_enum, default_value = "both")]
    pub transport: Transport,
    /// SCHED_FIFO priority of the loop and the ping-pong echo; devsim, the iceoryx2 pinger and
    /// cyclictest (beside the loop on its CPU) one above. The bridge, and on ROS 2 the device, its pinger and the raw
    /// echo (this process), run at normal priority (a bridge at SCHED_FIFO was tried: its DDS
    /// threads then starved the device's, p50 19 ms). Refused without privileges: the report
    /// says so.
    #[arg(long, default_value_t = 80)]
    pub priority: i32,
    /// The bridge's nice value (`incise bridge --nice`), and the raw RustDDS echo's, whose hop
    /// the bridge's is compared with; the device and its pinger stay at 0. Beside CPU hogs a
    /// bridge at 0 waited for the hogs' time slices (ROS 2 cpu p99 2.1–2.6 ms at 0, 1.2–1.7 ms
    /// at −10); a lab raises it as it raises the loop to SCHED_FIFO.
    #[arg(long, default_value_t = -10, allow_hyphen_values = true, value_parser = clap::value_parser!(i32).range(-20..=19))]
    pub bridge_nice: i32,
    /// The loop's spin, µs (`incise haptic --spin-us`: before each deadline, or on events before
    /// each pose's expected arrival; default 400 / 50).
    #[arg(long)]
    pub spin_us: Option<u64>,
    /// The loop's wait for the period's pose, µs (`incise haptic --pose-window-us`: after each
    /// deadline, or on events after the expected arrival; default 900 / 50).
    #[arg(long)]
    pub pose_window_us: Option<u64>,
    /// How far the loop predicts a pose older than a period on, ms (`incise haptic
    /// --pose-prediction-ms`; 0: held).
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u64).range(0..=MAX_PREDICTION_MS))]
    pub pose_prediction_ms: u64,
    /// How the loop waits for the poses (`incise haptic --pose-wake`).
    #[arg(long, value_enum, default_value = "event")]
    pub pose_wake: PoseWake,
    /// Measure the loop under each of these settings, `SPIN_US:POSE_WINDOW_US[:PREDICTION_MS[:spin|event]]`
    /// (comma separated, e.g. `400:900,400:150:2,50:50:2:event`), side by side in one run — each with its own
    /// cyclictest and baseline — and report the trade between missed deadlines and
    /// pose → force latency, with its Pareto front. Overrides `--spin-us`, `--pose-window-us`, `--pose-prediction-ms` and `--pose-wake`.
    #[arg(long, value_delimiter = ',', value_parser = loop_setting)]
    pub sweep: Vec<LoopSetting>,
    /// Turns of loop (with cyclictest beside it) / baseline per transport and load.
    #[arg(long, default_value_t = 2)]
    pub rounds: u32,
    /// Poses per second of the flood load.
    #[arg(long, default_value_t = 5000.0, value_parser = incise_launch::flags::above(0.0, 1e6, "Hz"), allow_hyphen_values = true)]
    pub flood_hz: f64,
    #[arg(long)]
    pub json: bool,
    /// Write report.json, report.md, PNG plots and run.mcap (the run recorded) here.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Measure each transport and load twice in the run: without the live view, then with a
    /// `view` node and a viewer connected to it, subscribed to every channel (the report's
    /// `view_cost`: pose → force p99 with it over without).
    #[arg(long)]
    pub view: bool,
}

impl BenchLatencyArgs {
    /// The loop's setting these flags give (the spin and the window default by the wake mode).
    fn setting(&self) -> LoopSetting {
        let wake = self.pose_wake.wake();
        LoopSetting {
            spin_us: self.spin_us.unwrap_or(wake.default_spin_us()),
            pose_window_us: self.pose_window_us.unwrap_or(wake.default_window_us()),
            pose_prediction_ms: self.pose_prediction_ms,
            wake: self.pose_wake,
        }
    }
}

fn have(program: &str) -> bool {
    Command::new(program)
        .arg("--version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok()
}

fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 10_000_000_000, 3).expect("static histogram bounds")
}

/// The children of one run: the same bus domain and ROS domain, output silenced.
struct Graph {
    launcher: incise_launch::Launcher,
    domain: String,
    ros_domain: u16,
    tmp: PathBuf,
    /// The recorder's pid, while one records the run.
    recorder: Option<u32>,
}

impl Graph {
    fn spawn(&self, args: &[&str]) -> Result<Child> {
        let argv: Vec<String> = args.iter().map(|s| s.to_string()).collect();
        Ok(self.launcher.spawn(&argv)?)
    }
}

fn terminate(c: &mut Child) {
    // the nodes finish their summaries and exit
    incise_launch::terminate(c, std::time::Duration::from_secs(20));
}

/// Peak resident memory of a process, MiB (VmHWM).
fn peak_rss_mib(pid: u32) -> Option<f64> {
    crate::stats::proc_status_mib(pid, "VmHWM")
}

/// CPU and memory of the named processes over the measured windows.
#[derive(Default)]
struct Usage {
    cpu_s: BTreeMap<String, f64>,
    peak_mib: BTreeMap<String, f64>,
    window_s: f64,
}

impl Usage {
    fn sample(pids: &[(String, u32)]) -> Vec<(String, u32, Option<f64>)> {
        pids.iter()
            .map(|(n, p)| (n.clone(), *p, crate::stats::cpu_seconds(*p)))
            .collect()
    }
    fn add(&mut self, before: Vec<(String, u32, Option<f64>)>, window_s: f64) {
        for (name, pid, c0) in before {
            if let (Some(c0), Some(c1)) = (c0, crate::stats::cpu_seconds(pid)) {
                *self.cpu_s.entry(name.clone()).or_default() += c1 - c0;
            }
            if let Some(m) = peak_rss_mib(pid) {
                let e = self.peak_mib.entry(name).or_default();
                *e = e.max(m);
            }
        }
        self.window_s += window_s;
    }
    fn json(&self) -> Value {
        let mut m = serde_json::Map::new();
        for (name, cpu) in &self.cpu_s {
            m.insert(
                name.clone(),
                json!({
                    "cpu_percent": 100.0 * cpu / self.window_s.max(1e-9),
                    "peak_rss_mib": self.peak_mib.get(name),
                }),
            );
        }
        Value::Object(m)
    }
}

/// What one transport under one load measured.
struct Scenario {
    transport: Transport,
    load: Load,
    pose_to_force: Histogram<u64>,
    baseline: Histogram<u64>,
    cyclictest: Option<Histogram<u64>>,
    wakeup: Histogram<u64>,
    jitter: Vec<f64>,
    report: Value,
}

pub fn run(a: BenchLatencyArgs) -> Result<()> {
    incise_launch::install_stop_handler();
    ensure!(
        a.duration.is_finite() && a.duration > 0.0,
        "--duration: {} is not a positive number of seconds",
        a.duration
    );
    ensure!(
        (1..=99).contains(&a.priority),
        "--priority: {} is not a SCHED_FIFO priority (1–99)",
        a.priority
    );
    let tmp = std::env::temp_dir().join(format!("incise-bench-latency-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).with_context(|| format!("{}", tmp.display()))?;
    let domain = format!("bench-latency-{}", std::process::id());
    let ros_domain = crate::bridge::private_ros_domain()?;
    // the loads make the nodes warn as they should (a flood of bad poses, a device that
    // pauses between turns): errors only, unless asked
    let launcher = incise_launch::Launcher::this_binary()?
        .env(incise_msgs::bus::DOMAIN_VAR, &domain)
        .env("ROS_DOMAIN_ID", ros_domain.to_string())
        .quiet();
    let mut g = Graph {
        launcher,
        domain,
        ros_domain,
        tmp: tmp.clone(),
        recorder: None,
    };
    if let Some(d) = &a.report {
        std::fs::create_dir_all(d).with_context(|| format!("--report {}", d.display()))?;
    }
    let bus = Bus::in_domain("incise-bench-latency", &g.domain)?;
    // the run recorded: every shared-memory service, all scenarios, one bag
    let bag = a.report.as_ref().map(|d| d.join("run.mcap"));
    let mut recorder = match &bag {
        Some(b) => {
            let _ = std::fs::remove_file(b);
            let r = g.spawn(&["record", "-o", b.to_str().unwrap_or_default()])?;
            let t0 = monotonic_ns();
            while !b.exists() {
                ensure!(
                    monotonic_ns() - t0 < 10_000_000_000,
                    "the recorder did not open {} within 10 s",
                    b.display()
                );
                std::thread::sleep(std::time::Duration::from_millis(5));
            }
            g.recorder = Some(r.id());
            Some(r)
        }
        None => None,
    };
    let transports = match a.transport {
        Transport::Both => vec![Transport::Shm, Transport::Ros2],
        t => vec![t],
    };
    let loads = match a.load {
        Load::All => vec![Load::None, Load::Cpu, Load::Cut, Load::Flood],
        l => vec![l],
    };
    let settings = if a.sweep.is_empty() {
        vec![a.setting()]
    } else {
        a.sweep.clone()
    };
    let mut scenarios = Vec::new();
    let mut failure = None;
    'all: for &t in &transports {
        for &l in &loads {
            if incise_launch::stopped() {
                break 'all;
            }
            for view in if a.view {
                vec![false, true]
            } else {
                vec![false]
            } {
                let with = if view { " with the view" } else { "" };
                eprintln!(
                    "bench latency: {} under load {}{with}{} …",
                    t.name(),
                    l.name(),
                    if a.sweep.is_empty() {
                        String::new()
                    } else {
                        format!(", {} loop settings in turns", settings.len())
                    }
                );
                match scenario(&a, &g, &bus, t, l, view, &settings) {
                    Ok(s) => scenarios.extend(s),
                    Err(e) => {
                        failure =
                            Some(e.context(format!("{} under load {}{with}", t.name(), l.name())));
                        break 'all;
                    }
                }
            }
        }
    }
    let recording = match (recorder.as_mut(), &bag) {
        (Some(r), Some(b)) => {
            terminate(r);
            let info = incise_recorder::read::info(b)?;
            json!({ "path": b.file_name().and_then(|f| f.to_str()), "messages": info.messages })
        }
        _ => Value::Null,
    };
    let _ = std::fs::remove_dir_all(&tmp);
    if let Some(e) = failure {
        return Err(e);
    }
    let report = json!({
        "machine": crate::stats::machine(),
        "command": std::env::args().skip(1).collect::<Vec<_>>().join(" "),
        "duration_s": a.duration,
        "rounds": a.rounds.max(1),
        "priority": a.priority,
        "bridge_nice": a.bridge_nice,
        "fifo": fifo_permitted(),
        "targets": { "shm_p99_ratio_to_raw_iceoryx2": TARGET_SHM, "ros2_p99_ratio_to_raw_rustdds": TARGET_ROS2 },
        "scenarios": scenarios.iter().map(|s| s.report.clone()).collect::<Vec<_>>(),
        "view_cost": view_cost(&scenarios),
        "sweep": if a.sweep.is_empty() { Value::Null } else { sweep_summary(&scenarios) },
        "recording": recording,
    });
    if let Some(d) = &a.report {
        write_report(d, &report, &scenarios)?;
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", markdown_table(&report));
        if let Some(d) = &a.report {
            println!("report: {}", d.join("report.md").display());
        }
    }
    Ok(())
}

/// A missed-deadline rate per mille, from a count and the number of chances.
fn per_mille(n: &Value, of: &Value) -> Option<f64> {
    match (n.as_f64(), of.as_f64()) {
        (Some(n), Some(of)) if of > 0.0 => Some(1e3 * n / of),
        _ => None,
    }
}

/// The sweep's trade per transport and loop setting, over the loads: the worst excess of the
/// loop's missed deadlines over cyclictest's in the same cell (‰), the worst pose → force p99
/// ratio to the baseline, the loop's CPU; and which settings no other beats on both the first
/// two (the Pareto front).
fn sweep_summary(scenarios: &[Scenario]) -> Value {
    let mut rows: Vec<Value> = Vec::new();
    for t in [Transport::Shm, Transport::Ros2] {
        let mut settings: Vec<LoopSetting> = scenarios
            .iter()
            .filter(|s| s.transport == t)
            .filter_map(|s| LoopSetting::of(&s.report))
            .collect();
        settings.sort();
        settings.dedup();
        let mut mine = Vec::new();
        for setting in settings {
            let cells: Vec<&Value> = scenarios
                .iter()
                .filter(|s| s.transport == t)
                .map(|s| &s.report)
                .filter(|r| LoopSetting::of(r) == Some(setting))
                .collect();
            let mut loads = Vec::new();
            let (mut excess, mut ratio, mut cpu) = (f64::NEG_INFINITY, f64::NEG_INFINITY, 0.0);
            let mut meets = true;
            for r in &cells {
                let ours = per_mille(&r["loop"]["missed_deadlines"], &r["loop"]["ticks"]);
                let theirs = per_mille(&r["cyclictest_missed"], &r["cyclictest_us"]["samples"]);
                let p99 = r["ratio_to_baseline"]["p99"].as_f64();
                let c = r["nodes"]["haptic"]["cpu_percent"].as_f64();
                if let (Some(o), Some(c)) = (ours, theirs) {
                    excess = excess.max(o - c);
                    // the bar: ≤ 1.5× cyclictest's, or within 1 ‰ where it is below 1
                    meets &= o <= (1.5 * c).max(c + 1.0);
                } else {
                    meets = false;
                }
                ratio = ratio.max(p99.unwrap_or(f64::NAN));
                cpu += c.unwrap_or(f64::NAN) / cells.len() as f64;
                loads.push(json!({
                    "load": r["load"], "missed_per_mille": ours, "cyclictest_missed_per_mille": theirs,
                    "p99_ratio": p99, "haptic_cpu_percent": c,
                }));
            }
            mine.push(json!({
                "transport": t.name(), "spin_us": setting.spin_us,
                "pose_window_us": setting.pose_window_us,
                "pose_prediction_ms": setting.pose_prediction_ms, "pose_wake": setting.wake.name(),
                "setting": setting.label(),
                "worst_missed_excess_per_mille": excess, "worst_p99_ratio": ratio,
                "mean_haptic_cpu_percent": cpu, "meets_deadline_target": meets, "loads": loads,
            }));
        }
        let key = |v: &Value| {
            (
                v["worst_missed_excess_per_mille"]
                    .as_f64()
                    .unwrap_or(f64::INFINITY),
                v["worst_p99_ratio"].as_f64().unwrap_or(f64::INFINITY),
            )
        };
        for i in 0..mine.len() {
            let (e, r) = key(&mine[i]);
            let dominated = mine.iter().enumerate().any(|(j, o)| {
                let (e2, r2) = key(o);
                j != i && e2 <= e && r2 <= r && (e2 < e || r2 < r)
            });
            mine[i]["pareto"] = json!(!dominated);
        }
        rows.extend(mine);
    }
    Value::Array(rows)
}

/// Whether SCHED_FIFO is granted here (asked from a throwaway thread; the children ask the
/// same and run at normal priority when refused).
fn fifo_permitted() -> bool {
    std::thread::spawn(|| {
        rt::apply(&RtSetup {
            fifo_priority: Some(1),
            cpu: None,
            lock_memory: false,
        })
        .is_empty()
    })
    .join()
    .unwrap_or(false)
}

/// Pose → force p99 with the view over without, per transport and load (both measured in this
/// run, one after the other).
fn view_cost(scenarios: &[Scenario]) -> Value {
    let mut out = Vec::new();
    for on in scenarios.iter().filter(|s| s.report["view"]["on"] == true) {
        let off = scenarios.iter().find(|s| {
            s.transport == on.transport && s.load == on.load && s.report["view"]["on"] == false
        });
        if let Some(off) = off {
            let (p_on, p_off) = (
                on.report["pose_to_force_us"]["p99"].as_f64(),
                off.report["pose_to_force_us"]["p99"].as_f64(),
            );
            out.push(json!({
                "transport": on.transport.name(),
                "load": on.load.name(),
                "p99_off_us": p_off,
                "p99_on_us": p_on,
                "ratio": match (p_on, p_off) { (Some(a), Some(b)) if b > 0.0 => Some(a / b), _ => None },
                "target": VIEW_TARGET,
                "viewer": on.report["view"].clone(),
            }));
        }
    }
    Value::Array(out)
}

/// The most the live view may cost the loop's pose → force p99 (issue #14).
const VIEW_TARGET: f64 = 1.2;

fn scenario(
    a: &BenchLatencyArgs,
    g: &Graph,
    bus: &Bus,
    t: Transport,
    load: Load,
    view: bool,
    settings: &[LoopSetting],
) -> Result<Vec<Scenario>> {
    let (scene, cut) = scene_of(load);
    let script = incise_devsim::Script::for_scene_named(scene, cut, 0.01, 0.006)?;
    let rounds = a.rounds.max(1);
    let turn = a.duration / rounds as f64;
    // the children's own bound, should we die: they are stopped at the end
    let n = settings.len().max(1) as f64;
    let total = format!("{}", n * (3.0 * a.duration + 120.0 * rounds as f64) + 120.0);
    let dev_prio = (a.priority + 1).min(99).to_string();
    let mut children: Vec<(String, Child)> = Vec::new();
    let result = (|| -> Result<Vec<Scenario>> {
        // the fem off the loop's CPU (1), as `incise run` places it beside a pinned haptic node
        let mut fem = vec![
            "fem",
            scene,
            "--surface-hz",
            "1",
            "--duration",
            &total,
            "--cpus",
            "0",
        ];
        if load == Load::Cut {
            fem.push("--free-run");
        }
        let stats = bus.subscriber(topic::SIM_STATS)?;
        children.push(("fem".into(), g.spawn(&fem)?));
        let bridge_summary = g.tmp.join("bridge.json");
        let _ = std::fs::remove_file(&bridge_summary);
        let with_bridge = t == Transport::Ros2 || load == Load::Flood;
        if with_bridge {
            children.push((
                "bridge".into(),
                g.spawn(&[
                    "bridge",
                    "--duration",
                    &total,
                    "--summary",
                    bridge_summary.to_str().unwrap_or_default(),
                    "--nice",
                    &a.bridge_nice.to_string(),
                ])?,
            ));
        }
        if t == Transport::Shm {
            let mut dev = vec![
                "devsim",
                "--scene",
                scene,
                "--fifo",
                &dev_prio,
                "--cpu",
                "0",
                "--duration",
                &total,
            ];
            if cut {
                dev.push("--cut");
            }
            children.push(("devsim".into(), g.spawn(&dev)?));
        }
        let mut hogs = start_hogs(load, &total)?;
        let flood = if load == Load::Flood {
            let p = incise_bridge::Profile::load("generic")?;
            Some(incise_bridge::bench::Flooder::start(
                g.ros_domain,
                None,
                &p.pose_topic,
                a.flood_hz,
            )?)
        } else {
            None
        };
        let view_addr = if view {
            let port = std::net::TcpListener::bind("127.0.0.1:0")?
                .local_addr()?
                .port();
            let addr = std::net::SocketAddr::from(([127, 0, 0, 1], port));
            let a = addr.to_string();
            children.push((
                "view".into(),
                g.spawn(&[
                    "view",
                    "--addr",
                    &a,
                    "--page",
                    "off",
                    "--scene",
                    scene,
                    "--duration",
                    &total,
                ])?,
            ));
            Some(addr)
        } else {
            None
        };
        // the fem builds its grid first (seconds); the load is on once it steps
        wait_for_first_step(&stats, &mut children)?;
        drop(stats);
        // a viewer connected and subscribed to everything while the loop is measured
        let watcher = match view_addr {
            Some(addr) => {
                let t0 = monotonic_ns();
                loop {
                    match incise_view::client::Watcher::connect(addr) {
                        Ok(w) => break Some(w),
                        Err(e) if monotonic_ns() - t0 > 20_000_000_000 => {
                            bail!("the view at {addr} did not take a viewer within 20 s: {e}")
                        }
                        Err(_) => std::thread::sleep(std::time::Duration::from_millis(100)),
                    }
                }
            }
            None => None,
        };
        let device_at = |t: f64| script.at(t).position;
        let mut rig = if t == Transport::Ros2 {
            Some(RosRig::new(g.ros_domain, a.bridge_nice)?)
        } else {
            None
        };
        // one measurement per loop setting, taken in turns within each round (the machine's
        // state drifts over minutes here: settings measured one after the other would compare
        // the machine's moods, not the settings)
        let mut ms: Vec<Measured> = settings.iter().map(|_| Measured::default()).collect();
        let turns = (0..rounds).flat_map(|_| settings.iter().enumerate());
        for (k, setting) in turns {
            let m = &mut ms[k];
            let mut b = a.clone();
            (
                b.spin_us,
                b.pose_window_us,
                b.pose_prediction_ms,
                b.pose_wake,
            ) = (
                Some(setting.spin_us),
                Some(setting.pose_window_us),
                setting.pose_prediction_ms,
                setting.wake,
            );
            let a = &b;
            ensure!(!incise_launch::stopped(), "stopped");
            let pids: Vec<(String, u32)> = children
                .iter()
                .map(|(n, c)| (n.clone(), c.id()))
                .chain(g.recorder.map(|pid| ("recorder".to_string(), pid)))
                // this process: the ROS 2 device with the raw RustDDS pinger and echo, the flood
                .chain(std::iter::once((
                    "bench (device, baselines, flood)".to_string(),
                    std::process::id(),
                )))
                .collect();
            loop_turn(a, g, bus, t, rig.as_mut(), &device_at, turn, &pids, m)?;
            let bt = (turn / 2.0).max(1.0);
            // ROS 2's baseline, the raw RustDDS round trip, ran interleaved with the loop's turn
            // (a ping half a period after each pose); shared memory's busy-polls: a turn apart
            if rig.is_none() {
                let (h, sent, timeouts) = pingpong_turn(g, a.priority, bt)?;
                m.baseline.add(&h)?;
                m.baseline_sent += sent;
                m.baseline_lost += timeouts;
            }
        }
        let mut ros = Value::Null;
        if let Some(r) = rig.take() {
            // let the last poses land before the bridge counts them
            std::thread::sleep(std::time::Duration::from_millis(100));
            let (dev, ping, echoed) = r.finish();
            ros = json!({ "poses_sent_total": dev.poses_sent, "pings_sent": ping.sent, "pings_echoed": echoed });
        }
        let flood_sent = flood.map(|f| f.finish());
        let viewer = match watcher {
            Some(w) => {
                let (messages, bytes, channels) = (
                    w.messages.load(std::sync::atomic::Ordering::Relaxed),
                    w.bytes.load(std::sync::atomic::Ordering::Relaxed),
                    w.channels.load(std::sync::atomic::Ordering::Relaxed),
                );
                w.finish()
                    .map_err(|e| anyhow!("the viewer's connection: {e}"))?;
                ensure!(messages > 0, "the viewer received nothing from the view");
                json!({ "on": true, "channels": channels, "messages": messages, "bytes": bytes })
            }
            None => json!({ "on": false }),
        };
        for h in &mut hogs {
            let _ = h.kill();
            let _ = h.wait();
        }
        for (_, c) in children.iter_mut() {
            terminate(c);
        }
        let bridge: Value = std::fs::read_to_string(&bridge_summary)
            .ok()
            .and_then(|s| serde_json::from_str(&s).ok())
            .unwrap_or(Value::Null);
        if with_bridge {
            ensure!(
                !bridge.is_null(),
                "the bridge wrote no summary ({})",
                bridge_summary.display()
            );
        }
        Ok(ms
            .into_iter()
            .zip(settings)
            .map(|(m, setting)| {
                let mut s = m.into_scenario(a, t, load, bridge.clone(), ros.clone(), flood_sent);
                s.report["view"] = viewer.clone();
                if !a.sweep.is_empty() {
                    s.report["loop_setting"] = json!({
                        "spin_us": setting.spin_us,
                        "pose_window_us": setting.pose_window_us,
                        "pose_prediction_ms": setting.pose_prediction_ms,
                        "pose_wake": setting.wake.name(),
                    });
                }
                s
            })
            .collect())
    })();
    for (_, c) in children.iter_mut() {
        if c.try_wait().ok().flatten().is_none() {
            terminate(c);
        }
    }
    result
}

/// The CPU load's hogs: stress-ng on both cores, else two shell busy loops.
fn start_hogs(load: Load, total: &str) -> Result<Vec<Child>> {
    let mut hogs = Vec::new();
    if load == Load::Cpu {
        if have("stress-ng") {
            hogs.push(
                Command::new("stress-ng")
                    .args(["--cpu", "2", "--timeout", &format!("{total}s"), "--quiet"])
                    .stdout(Stdio::null())
                    .spawn()?,
            );
        } else {
            for _ in 0..2 {
                hogs.push(
                    Command::new("sh")
                        .args(["-c", "while :; do :; done"])
                        .stdout(Stdio::null())
                        .spawn()?,
                );
            }
        }
    }
    Ok(hogs)
}

/// Wait for the fem's first step (it builds its grid first); a node that exits meanwhile is
/// an error naming it.
fn wait_for_first_step(
    stats: &incise_msgs::bus::Sub<incise_msgs::shm::SimStats>,
    children: &mut [(String, Child)],
) -> Result<()> {
    let t0 = monotonic_ns();
    loop {
        let mut stepped = false;
        drain(stats, |_| stepped = true);
        if stepped {
            break;
        }
        for (name, c) in children.iter_mut() {
            if let Some(st) = c.try_wait()? {
                return Err(anyhow!(
                    "`incise {name}` exited ({st}) before the bench began"
                ));
            }
        }
        ensure!(
            monotonic_ns() - t0 < 120_000_000_000,
            "the fem published no step within 120 s"
        );
        ensure!(!incise_launch::stopped(), "stopped");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    Ok(())
}

struct Measured {
    pose_to_force: Histogram<u64>,
    baseline: Histogram<u64>,
    baseline_sent: u64,
    baseline_lost: u64,
    cyclictest: Option<Histogram<u64>>,
    cyclictest_missing: Option<String>,
    wakeup: Histogram<u64>,
    jitter: Vec<f64>,
    ticks: u64,
    missed: u64,
    bad_poses: u64,
    poses: u64,
    answered: u64,
    unanswered: u64,
    wrenches: u64,
    lost: u64,
    window_s: f64,
    usage: Usage,
}

impl Default for Measured {
    fn default() -> Self {
        Self {
            pose_to_force: histogram(),
            baseline: histogram(),
            baseline_sent: 0,
            baseline_lost: 0,
            cyclictest: None,
            cyclictest_missing: None,
            wakeup: histogram(),
            jitter: Vec::new(),
            ticks: 0,
            missed: 0,
            bad_poses: 0,
            poses: 0,
            answered: 0,
            unanswered: 0,
            wrenches: 0,
            lost: 0,
            window_s: 0.0,
            usage: Usage::default(),
        }
    }
}

impl Measured {
    fn into_scenario(
        self,
        a: &BenchLatencyArgs,
        t: Transport,
        load: Load,
        bridge: Value,
        ros: Value,
        flood_sent: Option<u64>,
    ) -> Scenario {
        let (ours, wakeup) = (self.pose_to_force, self.wakeup);
        let p = |h: &Histogram<u64>| percentiles(h, 1e-3);
        let (o, b) = (p(&ours), p(&self.baseline));
        let ratio = |k: &str| -> Option<f64> {
            let (x, y) = (o[k].as_f64()?, b[k].as_f64()?);
            (y > 0.0).then(|| x / y)
        };
        let target = match t {
            Transport::Ros2 => TARGET_ROS2,
            _ => TARGET_SHM,
        };
        let ct = self.cyclictest.as_ref().map(|h| percentiles(h, 1.0));
        let w = p(&wakeup);
        let ct_ratio = ct.as_ref().and_then(|c| {
            let (x, y) = (w["p99"].as_f64()?, c["p99"].as_f64()?);
            (y > 0.0).then(|| x / y)
        });
        let report = json!({
            "transport": t.name(),
            "load": load.name(),
            "load_description": load.description(a.flood_hz),
            "scene": scene_of(load).0,
            "measured_s": self.window_s,
            "pose_to_force_us": o,
            "pose_to_force_ns_histogram": crate::stats::histogram_to_json(&ours),
            "baseline": match t {
                Transport::Ros2 => "raw RustDDS round trip (echo participant, same QoS and type)",
                _ => "raw iceoryx2 ping-pong (busy-polling echo process, same payload sizes)",
            },
            "baseline_us": b,
            "baseline_ns_histogram": crate::stats::histogram_to_json(&self.baseline),
            "baseline_sent": self.baseline_sent,
            "baseline_lost": self.baseline_lost,
            "ratio_to_baseline": { "p50": ratio("p50"), "p90": ratio("p90"), "p99": ratio("p99"), "p999": ratio("p999") },
            "target_p99_ratio": target,
            "meets_target": ratio("p99").map(|r| r <= target),
            "loop": {
                "wakeup_us": w,
                "ticks": self.ticks,
                "missed_deadlines": self.missed,
                "bad_poses": self.bad_poses,
                "wakeup_max_us_per_100ms": self.jitter,
            },
            "cyclictest_us": ct,
            // the deadlines its late wake-ups let pass, counted as the loop's are (µs, 1 ms period)
            "cyclictest_missed": self.cyclictest.as_ref().map(|h| crate::haptic_loop::missed_deadlines(h, 1000)),
            "cyclictest_missing": self.cyclictest_missing,
            "loop_wakeup_to_cyclictest_p99": ct_ratio,
            "messages": {
                "poses": self.poses,
                "answered": self.answered,
                "unanswered": self.unanswered,
                "wrenches": self.wrenches,
                "lost": self.lost,
            },
            "nodes": self.usage.json(),
            "bridge": if bridge.is_null() { Value::Null } else { json!({
                "poses_in": bridge["poses_in"], "bad_poses": bridge["bad_poses"], "forces_out": bridge["forces_out"],
                "pose_in_to_force_out_us": bridge["pose_in_to_force_out_us"],
            }) },
            "ros": ros,
            "flood_sent": flood_sent,
        });
        Scenario {
            transport: t,
            load,
            pose_to_force: ours,
            baseline: self.baseline,
            cyclictest: self.cyclictest,
            wakeup,
            jitter: self.jitter,
            report,
        }
    }
}

/// The loop's turn: a fresh haptic process; its first [`WARMUP_S`] left out, then `secs`
/// measured from the stamps in the messages.
#[allow(clippy::too_many_arguments)]
fn loop_turn(
    a: &BenchLatencyArgs,
    g: &Graph,
    bus: &Bus,
    t: Transport,
    rig: Option<&mut RosRig>,
    device_at: &dyn Fn(f64) -> Vector3<f64>,
    secs: f64,
    pids: &[(String, u32)],
    m: &mut Measured,
) -> Result<()> {
    let summary = g.tmp.join("haptic.json");
    let _ = std::fs::remove_file(&summary);
    // shared memory: the bench reads every pose and force beside the loop (large buffers)
    let subs = match t {
        Transport::Shm => Some((
            bus.recording_subscriber(topic::TOOL_POSE)?,
            bus.recording_subscriber(topic::TOOL_WRENCH)?,
        )),
        _ => None,
    };
    // the machine's own deadlines, at the same moments and on the same CPU: cyclictest beside
    // the loop, one priority above it so that the loop never delays it (its microseconds a
    // period delay the loop as little)
    let ct_prio = (a.priority + 1).min(99).to_string();
    let ct = crate::haptic_loop::CyclictestRun::start(&ct_prio, secs + 120.0);
    let setting = a.setting();
    let mut haptic = g.spawn(&[
        "haptic",
        "--fifo",
        &a.priority.to_string(),
        "--cpu",
        "1",
        "--spin-us",
        &setting.spin_us.to_string(),
        "--pose-window-us",
        &setting.pose_window_us.to_string(),
        "--pose-prediction-ms",
        &a.pose_prediction_ms.to_string(),
        "--pose-wake",
        a.pose_wake.name(),
        "--duration",
        &format!("{}", secs + 60.0),
        "--summary",
        summary.to_str().unwrap_or_default(),
    ])?;
    let haptic_pid = haptic.id();
    let mut pids = pids.to_vec();
    pids.push(("haptic".into(), haptic_pid));
    let result = (|| -> Result<()> {
        let mut ours = histogram();
        match (rig, &subs) {
            (Some(rig), _) => ros_window(rig, bus, device_at, secs, &pids, m, &mut ours)?,
            (None, Some((poses, wrenches))) => {
                shm_window(poses, wrenches, secs, &pids, m, &mut ours)?
            }
            _ => unreachable!("a rig for ROS 2, subscribers for shared memory"),
        }
        m.pose_to_force.add(&ours)?;
        Ok(())
    })();
    terminate(&mut haptic);
    match ct.and_then(|c| c.finish()) {
        Ok(h) => {
            m.cyclictest
                .get_or_insert_with(|| {
                    Histogram::new_with_bounds(1, 10_000_000, 3).expect("static bounds")
                })
                .add(&h)?;
        }
        Err(e) => m.cyclictest_missing = Some(format!("{e:#}")),
    }
    result?;
    let hs: Value = serde_json::from_str(
        &std::fs::read_to_string(&summary)
            .with_context(|| format!("the haptic loop's summary {}", summary.display()))?,
    )
    .with_context(|| format!("{}", summary.display()))?;
    ensure!(
        crate::stats::histogram_add_json(&mut m.wakeup, &hs["wakeup_ns_histogram"]),
        "haptic summary {}: no wakeup_ns_histogram",
        summary.display()
    );
    m.ticks += hs["ticks"].as_u64().unwrap_or(0);
    m.missed += hs["missed"].as_u64().unwrap_or(0);
    m.bad_poses += hs["bad_poses"].as_u64().unwrap_or(0);
    if let Some(v) = hs["wakeup_max_us_per_window"].as_array() {
        m.jitter.extend(v.iter().filter_map(|x| x.as_f64()));
    }
    Ok(())
}

/// A ROS 2 turn's measured window: the device's round trips through the bridge and the loop,
/// the raw RustDDS baseline interleaved, the poses the bridge let through.
fn ros_window(
    rig: &mut RosRig,
    bus: &Bus,
    device_at: &dyn Fn(f64) -> Vector3<f64>,
    secs: f64,
    pids: &[(String, u32)],
    m: &mut Measured,
    ours: &mut Histogram<u64>,
) -> Result<()> {
    // forces flowing from this loop (the first turn also waits for discovery)
    let before = rig.dev.forces_received;
    rig.until(30.0, |t, dev, _| {
        (device_at(t), dev.forces_received > before + 10)
    })?;
    rig.run(WARMUP_S, device_at);
    // every pose the bridge accepts reaches shared memory: counted there, with a
    // quiet 20 ms before and after so that none in flight crosses the window's edge
    let arrivals = bus.recording_subscriber(topic::TOOL_POSE)?;
    std::thread::sleep(std::time::Duration::from_millis(20));
    drain(&arrivals, |_| {});
    let (sent0, pings0) = (rig.dev.poses_sent, rig.ping.sent);
    rig.dev.round_trip.reset();
    rig.ping.round_trip.reset();
    let before = Usage::sample(pids);
    let w0 = monotonic_ns();
    let mut arrived = 0u64;
    rig.run_with(secs, device_at, || {
        drain(&arrivals, |_| arrived += 1);
    });
    let window = (monotonic_ns() - w0) as f64 * 1e-9;
    std::thread::sleep(std::time::Duration::from_millis(20));
    drain(&arrivals, |_| arrived += 1);
    m.usage.add(before, window);
    m.window_s += window;
    ours.add(&rig.dev.round_trip)?;
    // the raw RustDDS round trip interleaved with the loop's turn
    m.baseline.add(&rig.ping.round_trip)?;
    m.baseline_sent += rig.ping.sent - pings0;
    m.baseline_lost += (rig.ping.sent - pings0).saturating_sub(rig.ping.round_trip.len());
    let sent = rig.dev.poses_sent - sent0;
    m.poses += sent;
    m.answered += rig.dev.round_trip.len();
    m.unanswered += sent.saturating_sub(rig.dev.round_trip.len());
    m.lost += sent.saturating_sub(arrived);
    Ok(())
}

/// A shared-memory turn's measured window: every pose and force beside the loop, each pose's
/// first answer timed.
fn shm_window(
    poses: &incise_msgs::bus::Sub<ToolPose>,
    wrenches: &incise_msgs::bus::Sub<ToolWrench>,
    secs: f64,
    pids: &[(String, u32)],
    m: &mut Measured,
    ours: &mut Histogram<u64>,
) -> Result<()> {
    let t0 = monotonic_ns();
    let mut first = false;
    while !first {
        drain(poses, |_| {});
        drain(wrenches, |_| first = true);
        ensure!(
            monotonic_ns() - t0 < 30_000_000_000,
            "no force on shared memory within 30 s of starting the haptic loop"
        );
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    let warm_end = monotonic_ns() + (WARMUP_S * 1e9) as u64;
    while monotonic_ns() < warm_end {
        drain(poses, |_| {});
        drain(wrenches, |_| {});
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    let before = Usage::sample(pids);
    let w0 = monotonic_ns();
    let end = w0 + (secs * 1e9) as u64;
    let (mut last_pose, mut last_wrench, mut last_answer) = (0u64, 0u64, 0u64);
    let (mut first_pose, mut answered, mut poses_in) = (0u64, 0u64, 0u64);
    // the loop answers each pose with the first force that carries it; a pose it
    // never answered was superseded (two in one period) or lost. The poses counted
    // are those seen in the window; their answers are collected 20 ms past it.
    let collect_end = end + 20_000_000;
    loop {
        let now = monotonic_ns();
        if now >= collect_end || incise_launch::stopped() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
        let in_window = now < end;
        drain(poses, |p| {
            if !in_window {
                return;
            }
            if last_pose != 0 && p.seq > last_pose + 1 {
                m.lost += p.seq - last_pose - 1;
            }
            if first_pose == 0 {
                first_pose = p.seq;
            }
            last_pose = p.seq;
            poses_in += 1;
        });
        drain(wrenches, |w| {
            if in_window {
                if last_wrench != 0 && w.seq > last_wrench + 1 {
                    m.lost += w.seq - last_wrench - 1;
                }
                last_wrench = w.seq;
                m.wrenches += 1;
            }
            let counted = first_pose != 0 && (first_pose..=last_pose).contains(&w.pose_seq);
            if counted && w.pose_seq > last_answer && w.pose_stamp_ns > 0 {
                last_answer = w.pose_seq;
                answered += 1;
                ours.saturating_record(w.stamp_ns.saturating_sub(w.pose_stamp_ns).max(1));
            }
        });
    }
    // CPU over the whole time sampled, latency over the window
    m.usage.add(before, (monotonic_ns() - w0) as f64 * 1e-9);
    m.window_s += (end.min(monotonic_ns()) - w0) as f64 * 1e-9;
    m.poses += poses_in;
    m.answered += answered;
    m.unanswered += poses_in.saturating_sub(answered);
    Ok(())
}

/// The raw iceoryx2 baseline's turn: an echo process (`incise bench pong`, the loop's priority
/// and CPU) and a pinger thread here (the devices' priority, CPU 0), a ping each millisecond
/// half a period off the devices' ticks, each waited for by busy polling; in bursts (see
/// [`pong`]).
fn pingpong_turn(g: &Graph, priority: i32, secs: f64) -> Result<(Histogram<u64>, u64, u64)> {
    let mut pong = g.spawn(&[
        "bench",
        "pong",
        "--duration",
        &format!("{}", secs + 30.0),
        "--fifo",
        &priority.to_string(),
        "--cpu",
        "1",
    ])?;
    let domain = g.domain.clone();
    let dev_prio = (priority + 1).min(99);
    let r = std::thread::spawn(move || -> Result<(Histogram<u64>, u64, u64)> {
        for w in rt::apply(&RtSetup {
            fifo_priority: Some(dev_prio),
            cpu: Some(0),
            lock_memory: false,
        }) {
            tracing::debug!("pinger: {w}");
        }
        let bus = Bus::in_domain("incise-bench-ping", &domain)?;
        let ping = bus.publisher(PING)?;
        let pongs = bus.subscriber(PONG)?;
        let send = |seq: u64| {
            let stamp = monotonic_ns();
            // a ping that did not go out is never answered: the pinger counts it lost
            if let Err(e) = publish(
                &ping,
                ToolPose {
                    seq,
                    stamp_ns: stamp,
                    ..Default::default()
                },
            ) {
                tracing::debug!("ping {seq} not sent: {e}");
            }
            stamp
        };
        // the echo is up once it answers
        let t0 = monotonic_ns();
        let mut seq = 0;
        'up: loop {
            seq += 1;
            send(seq);
            let until = monotonic_ns() + 10_000_000;
            while monotonic_ns() < until {
                let mut got = false;
                drain(&pongs, |_| got = true);
                if got {
                    break 'up;
                }
                std::thread::sleep(std::time::Duration::from_micros(200));
            }
            ensure!(
                monotonic_ns() - t0 < 15_000_000_000,
                "the iceoryx2 echo (`incise bench pong`) did not answer within 15 s"
            );
        }
        let mut h = histogram();
        let (mut sent, mut lost) = (0, 0);
        let mut ticker = Ticker::new(PERIOD_NS, 150_000);
        ticker.shift((PERIOD_NS / 2) as i64);
        let end = monotonic_ns() + (secs * 1e9) as u64;
        let mut burst_end = monotonic_ns() + BURST_NS;
        while monotonic_ns() < end && !incise_launch::stopped() {
            if monotonic_ns() > burst_end {
                std::thread::sleep(std::time::Duration::from_millis(200));
                burst_end = monotonic_ns() + BURST_NS;
            }
            ticker.wait_warm(|| {
                warm_publisher(&ping);
                warm_subscriber(&pongs);
            });
            seq += 1;
            let stamp = send(seq);
            sent += 1;
            let give_up = stamp + 900_000;
            let mut back = false;
            while !back && monotonic_ns() < give_up {
                drain(&pongs, |w| {
                    if w.pose_seq == seq {
                        h.saturating_record(monotonic_ns().saturating_sub(w.pose_stamp_ns).max(1));
                        back = true;
                    }
                });
                std::hint::spin_loop();
            }
            lost += (!back) as u64;
        }
        Ok((h, sent, lost))
    })
    .join()
    .map_err(|_| anyhow!("the pinger thread panicked"));
    terminate(&mut pong);
    r?
}

#[derive(Args)]
pub struct PongArgs {
    #[arg(long, default_value_t = 30.0, value_parser = incise_launch::flags::seconds, allow_hyphen_values = true)]
    pub duration: f64,
    #[arg(long)]
    pub fifo: Option<i32>,
    #[arg(long)]
    pub cpu: Option<usize>,
}

/// `incise bench pong`: the raw iceoryx2 echo of `bench latency`. Busy-polls for a ping and
/// publishes it straight back. The pinger pings in bursts of 0.8 s with 0.2 s pauses, in which
/// this sleeps: a SCHED_FIFO spin never runs into the kernel's real-time throttling (0.95 s of
/// each second), which would stall it for 50 ms.
pub fn pong(a: PongArgs) -> Result<()> {
    incise_launch::install_stop_handler();
    for w in rt::apply(&RtSetup {
        fifo_priority: a.fifo,
        cpu: a.cpu,
        lock_memory: a.fifo.is_some(),
    }) {
        tracing::warn!("{w}");
    }
    let bus = Bus::new("incise-bench-pong")?;
    let pings = bus.subscriber(PING)?;
    let pongs = bus.publisher(PONG)?;
    let done = incise_launch::until(Some(a.duration));
    let mut spin_since = monotonic_ns();
    while !done() {
        let mut got = None::<u64>;
        drain(&pings, |p| {
            // an echo that did not go out leaves its ping unanswered: the pinger counts it lost
            if let Err(e) = publish(
                &pongs,
                ToolWrench {
                    seq: p.seq,
                    stamp_ns: monotonic_ns(),
                    pose_seq: p.seq,
                    pose_stamp_ns: p.stamp_ns,
                    ..Default::default()
                },
            ) {
                tracing::debug!("echo of ping {} not sent: {e}", p.seq);
            }
            got = Some(monotonic_ns());
        });
        if got.is_some() {
            spin_since = monotonic_ns();
        } else if monotonic_ns() - spin_since > 3 * PERIOD_NS {
            // no pinger (yet): don't hold the CPU
            std::thread::sleep(std::time::Duration::from_micros(100));
        } else {
            std::hint::spin_loop();
        }
    }
    Ok(())
}

fn fmt(v: &Value) -> String {
    match v.as_f64() {
        Some(x) if x >= 100.0 => format!("{x:.0}"),
        Some(x) => format!("{x:.1}"),
        None => "—".into(),
    }
}

/// A cell's load, with the loop's setting when the run sweeps them.
fn load_label(sc: &Value) -> String {
    let load = sc["load"].as_str().unwrap_or("?");
    match LoopSetting::of(sc) {
        Some(l) => format!("{load} ({})", l.label()),
        None => load.into(),
    }
}

/// The report's tables (Markdown, also what the command prints).
fn markdown_table(r: &Value) -> String {
    let mut s = String::new();
    s.push_str("| transport | load | pose→force p50 | p90 | p99 | p99.9 | max | baseline p99 | p99 ratio | target | loop wake-up p99 | cyclictest p99 | missed ‰ (loop / cyclictest) | lost | unanswered | baseline lost |\n");
    s.push_str("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
    let none = Vec::new();
    for sc in r["scenarios"].as_array().unwrap_or(&none) {
        let o = &sc["pose_to_force_us"];
        let ok = match sc["meets_target"].as_bool() {
            Some(true) => "met",
            Some(false) => "**missed**",
            None => "—",
        };
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | ≤ {} ({ok}) | {} | {} | {} | {} | {} | {} of {} |\n",
            sc["transport"].as_str().unwrap_or("?"),
            load_label(sc),
            fmt(&o["p50"]),
            fmt(&o["p90"]),
            fmt(&o["p99"]),
            fmt(&o["p999"]),
            fmt(&o["max"]),
            fmt(&sc["baseline_us"]["p99"]),
            sc["ratio_to_baseline"]["p99"]
                .as_f64()
                .map(|x| format!("{x:.2}"))
                .unwrap_or("—".into()),
            sc["target_p99_ratio"],
            fmt(&sc["loop"]["wakeup_us"]["p99"]),
            fmt(&sc["cyclictest_us"]["p99"]),
            {
                // per thousand periods: cyclictest ran beside the loop, its chances its own samples
                let pm = |n: &Value, of: &Value| {
                    per_mille(n, of).map_or("—".into(), |x| format!("{x:.1}"))
                };
                format!(
                    "{} / {}",
                    pm(&sc["loop"]["missed_deadlines"], &sc["loop"]["ticks"]),
                    pm(&sc["cyclictest_missed"], &sc["cyclictest_us"]["samples"])
                )
            },
            sc["messages"]["lost"],
            sc["messages"]["unanswered"],
            sc["baseline_lost"],
            sc["baseline_sent"],
        ));
    }
    if let Some(v) = r["sweep"].as_array().filter(|v| !v.is_empty()) {
        s.push_str("\nThe loop's settings side by side (each cell with its own cyclictest and baseline): the worst over the loads of the missed deadlines' excess over cyclictest's (‰) and of the pose → force p99 ratio; the Pareto front is the settings no other beats on both:\n\n| transport | wake | spin µs | pose window µs | prediction ms | worst missed excess ‰ | worst p99 ratio | haptic CPU % | deadlines ≤ 1.5× cyclictest's | Pareto |\n|---|---|---:|---:|---:|---:|---:|---:|---|---|\n");
        for c in v {
            s.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                c["transport"].as_str().unwrap_or("?"),
                c["pose_wake"].as_str().unwrap_or("spin"),
                c["spin_us"],
                c["pose_window_us"],
                c["pose_prediction_ms"],
                c["worst_missed_excess_per_mille"]
                    .as_f64()
                    .map_or("—".into(), |x| format!("{x:.1}")),
                c["worst_p99_ratio"]
                    .as_f64()
                    .map_or("—".into(), |x| format!("{x:.2}")),
                c["mean_haptic_cpu_percent"]
                    .as_f64()
                    .map_or("—".into(), |x| format!("{x:.1}")),
                if c["meets_deadline_target"] == true {
                    "yes"
                } else {
                    "no"
                },
                if c["pareto"] == true { "**front**" } else { "" },
            ));
        }
    }
    if let Some(v) = r["view_cost"].as_array().filter(|v| !v.is_empty()) {
        s.push_str("\nThe live view's cost: pose → force p99 with a `view` node and a viewer subscribed to every channel, over without (same run):\n\n| transport | load | p99 without | p99 with | ratio | target | viewer got |\n|---|---|---:|---:|---:|---:|---:|\n");
        for c in v {
            s.push_str(&format!(
                "| {} | {} | {} | {} | {} | ≤ {} | {} msgs, {:.1} MB |\n",
                c["transport"].as_str().unwrap_or("?"),
                c["load"].as_str().unwrap_or("?"),
                fmt(&c["p99_off_us"]),
                fmt(&c["p99_on_us"]),
                c["ratio"]
                    .as_f64()
                    .map(|x| format!("{x:.2}"))
                    .unwrap_or("—".into()),
                c["target"],
                c["viewer"]["messages"],
                c["viewer"]["bytes"].as_f64().unwrap_or(0.0) / 1e6,
            ));
        }
    }
    s.push_str(
        "\nµs. CPU (% of one core over the measured windows) and peak memory (MiB) per node:\n\n",
    );
    s.push_str("| transport | load | node | CPU % | peak RSS MiB |\n|---|---|---|---:|---:|\n");
    for sc in r["scenarios"].as_array().unwrap_or(&none) {
        if let Some(nodes) = sc["nodes"].as_object() {
            for (name, v) in nodes {
                s.push_str(&format!(
                    "| {} | {} | {name} | {} | {} |\n",
                    sc["transport"].as_str().unwrap_or("?"),
                    load_label(sc),
                    fmt(&v["cpu_percent"]),
                    fmt(&v["peak_rss_mib"]),
                ));
            }
        }
    }
    s
}

fn write_report(dir: &Path, report: &Value, scenarios: &[Scenario]) -> Result<()> {
    let w = |name: &str, text: &str| -> Result<()> {
        incise_msgs::output::write_bytes(&dir.join(name), &[], text.as_bytes())
            .with_context(|| format!("{}", dir.join(name).display()))
    };
    w("report.json", &serde_json::to_string_pretty(report)?)?;
    let mut plots = Vec::new();
    for t in [Transport::Shm, Transport::Ros2] {
        let mine: Vec<&Scenario> = scenarios.iter().filter(|s| s.transport == t).collect();
        if mine.is_empty() {
            continue;
        }
        let mut series = Vec::new();
        for (i, s) in mine.iter().enumerate() {
            let colour = crate::plot::PALETTE[i % crate::plot::PALETTE.len()];
            series.push(crate::plot::CdfSeries {
                label: format!("pose→force, load {}", s.load.name()),
                histogram: &s.pose_to_force,
                colour,
                dashed: false,
            });
            series.push(crate::plot::CdfSeries {
                label: format!(
                    "{}, load {}",
                    match t {
                        Transport::Ros2 => "raw RustDDS",
                        _ => "raw iceoryx2",
                    },
                    s.load.name()
                ),
                histogram: &s.baseline,
                colour,
                dashed: true,
            });
        }
        let name = format!("latency-{}.png", t.name());
        crate::plot::latency_cdf(
            &dir.join(&name),
            &format!(
                "pose → force over {} (solid) and its baseline (dashed)",
                match t {
                    Transport::Ros2 => "ROS 2",
                    _ => "shared memory",
                }
            ),
            &series,
        )?;
        plots.push(name);
    }
    // the loop's wake-up beside cyclictest's, every scenario
    let mut series = Vec::new();
    for (i, s) in scenarios.iter().enumerate() {
        let colour = crate::plot::PALETTE[i % crate::plot::PALETTE.len()];
        series.push(crate::plot::CdfSeries {
            label: format!("loop, {} {}", s.transport.name(), s.load.name()),
            histogram: &s.wakeup,
            colour,
            dashed: false,
        });
    }
    let mut ct_scaled = Vec::new();
    for s in scenarios {
        // cyclictest reports µs: to ns like the others
        if let Some(h) = &s.cyclictest {
            let mut n = histogram();
            for v in h.iter_recorded() {
                n.saturating_record_n(v.value_iterated_to() * 1000, v.count_at_value());
            }
            ct_scaled.push((s, n));
        }
    }
    for (i, (s, h)) in ct_scaled.iter().enumerate() {
        series.push(crate::plot::CdfSeries {
            label: format!("cyclictest, {} {}", s.transport.name(), s.load.name()),
            histogram: h,
            colour: crate::plot::PALETTE[i % crate::plot::PALETTE.len()],
            dashed: true,
        });
    }
    crate::plot::latency_cdf(
        &dir.join("wakeup.png"),
        "loop wake-up past its deadline (solid) and cyclictest's (dashed)",
        &series,
    )?;
    plots.push("wakeup.png".into());
    let jitter: Vec<(String, Vec<f64>)> = scenarios
        .iter()
        .map(|s| {
            (
                format!("{} {}", s.transport.name(), s.load.name()),
                s.jitter.clone(),
            )
        })
        .collect();
    crate::plot::over_time(
        &dir.join("jitter.png"),
        "loop jitter over time: worst wake-up lateness per 100 ms",
        "µs past the deadline",
        0.1,
        &jitter,
    )?;
    plots.push("jitter.png".into());
    // the sweep's trade, one plot per transport: missed deadlines against latency
    for t in [Transport::Shm, Transport::Ros2] {
        let rows: Vec<&Value> = report["sweep"]
            .as_array()
            .into_iter()
            .flatten()
            .filter(|r| r["transport"] == t.name())
            .collect();
        if rows.is_empty() {
            continue;
        }
        let points: Vec<crate::plot::TradePoint> = rows
            .iter()
            .map(|r| crate::plot::TradePoint {
                label: r["setting"].as_str().unwrap_or("?").into(),
                x: r["worst_missed_excess_per_mille"]
                    .as_f64()
                    .unwrap_or(f64::NAN),
                y: r["worst_p99_ratio"].as_f64().unwrap_or(f64::NAN),
                front: r["pareto"] == true,
            })
            .collect();
        let name = format!("sweep-{}.png", t.name());
        crate::plot::trade_off(
            &dir.join(&name),
            &format!(
                "{}: the loop's settings (spin µs : pose window µs : prediction ms), worst over the loads",
                t.name()
            ),
            "missed deadlines over cyclictest's (‰)",
            "pose → force p99 / baseline p99",
            &points,
        )?;
        plots.push(name);
    }
    let mut md = format!(
        "# incise bench latency\n\n- machine: {}\n- command: `incise {}`\n- {} s measured per transport and load in {} rounds; SCHED_FIFO {} ({}); the bridge and the raw RustDDS echo at nice {}\n- run recorded: {}\n\n",
        report["machine"].as_str().unwrap_or("?"),
        report["command"].as_str().unwrap_or(""),
        report["duration_s"],
        report["rounds"],
        report["priority"],
        if report["fifo"].as_bool() == Some(true) { "granted" } else { "not permitted: normal priority" },
        report["bridge_nice"],
        report["recording"]["path"].as_str().map(|p| format!("`{p}` ({} messages)", report["recording"]["messages"])).unwrap_or("no".into()),
    );
    md.push_str(&markdown_table(report));
    md.push_str("\nLoads:\n\n");
    for sc in report["scenarios"].as_array().into_iter().flatten() {
        md.push_str(&format!(
            "- {} / {}: {}\n",
            sc["transport"].as_str().unwrap_or("?"),
            sc["load"].as_str().unwrap_or("?"),
            sc["load_description"].as_str().unwrap_or("")
        ));
    }
    md.push('\n');
    for p in plots {
        md.push_str(&format!("![{p}]({p})\n\n"));
    }
    w("report.md", &md)
}
