//! The node subcommands: `incise devsim`, `incise haptic`, `incise fem`. Each wires iceoryx2 ports
//! (incise_msgs::bus) to a library (the fem's `Tissue`, the haptic `HapticLoop`); nothing else.

use anyhow::{Context, Result};
use clap::Args;
use incise_haptic::node::{HapticLoop, LoopConfig};
use incise_haptic::rt::{self, RtSetup, Ticker};
use incise_haptic::HapticConfig;
use incise_msgs::bus::Bus;
use incise_msgs::shm::monotonic_ns;
use std::path::PathBuf;

use incise_gpu::collision::CollisionChoice;
pub use incise_launch::{install_stop_handler, stopped, until};

/// `--collision`'s parser (the choices listed in --help).
pub fn collision_parser() -> impl clap::builder::TypedValueParser<Value = CollisionChoice> {
    use clap::builder::TypedValueParser;
    clap::builder::PossibleValuesParser::new(CollisionChoice::ALL.map(|c| c.name())).map(|s| {
        s.parse::<CollisionChoice>()
            .expect("one of the possible values")
    })
}

/// `--ros` with no profile named: each tool's own (replay: from the bag's scene).
pub const SCENE_PROFILES: &str = "@scene";

/// A device on ROS 2 (devsim, replay): which driver it speaks as, and where.
#[derive(Args, Clone)]
pub struct RosDeviceArgs {
    /// Be this device profile's ROS 2 driver instead of a device on the shared-memory bus:
    /// publish its pose topic (its units and axes) and take its force topic. Run
    /// `incise bridge --profile` with the same profile.
    /// (`incise replay --ros` with no profile: each tool's own, from the bag's scene.)
    #[arg(long = "ros", num_args = 0..=1, default_missing_value = SCENE_PROFILES)]
    pub profile: Option<String>,
    /// ROS namespace the profile's relative topics resolve in (default `/`; replay: each
    /// tool's own, from the bag's scene).
    #[arg(long)]
    pub namespace: Option<String>,
    /// Let DDS use this interface address instead of loopback only.
    #[arg(long)]
    pub interface: Option<std::net::IpAddr>,
}

impl RosDeviceArgs {
    /// The driver's ROS 2 side (`ROS_DOMAIN_ID` honoured), if `--ros` was given.
    pub fn open(&self) -> Result<Option<incise_bridge::device::RosDevice>> {
        let Some(p) = &self.profile else {
            return Ok(None);
        };
        anyhow::ensure!(
            p != SCENE_PROFILES,
            "--ros: name the device profile (generic, omni, …)"
        );
        Ok(Some(incise_bridge::device::RosDevice::new(
            incise_bridge::Profile::load(p)?,
            self.namespace.as_deref().unwrap_or("/"),
            incise_bridge::dds::domain_id_from_env()?,
            self.interface,
        )?))
    }
}

#[derive(Args, Clone)]
pub struct DevsimArgs {
    /// Scene whose body the default press aims at.
    #[arg(long, default_value = crate::commands::DEFAULT_SCENE)]
    pub scene: String,
    /// Scripted poses instead of the default press (`t, x, y, z[, q…][, gripper]`, see
    /// config/README.md); a second hand is a second devsim with its own `--tool-id`.
    #[arg(long)]
    pub tool_path: Option<PathBuf>,
    /// The scene's scripted cut instead of the press (in at 2 cm/s, then across: what
    /// `bench sim --cut` and `bench loop` drive).
    #[arg(long, conflicts_with = "tool_path")]
    pub cut: bool,
    #[arg(long, default_value_t = 1000.0)]
    pub rate: f64,
    #[arg(long)]
    pub duration: Option<f64>,
    #[arg(long, default_value_t = 0)]
    pub tool_id: u32,
    /// Default press speed, m/s (down over the body's centre, then hold at `depth`).
    #[arg(long, default_value_t = 0.01)]
    pub speed: f64,
    /// Default press depth below the top of the body, m.
    #[arg(long, default_value_t = 0.006)]
    pub depth: f64,
    /// SCHED_FIFO priority (a device driver's servo loop is real-time too).
    #[arg(long)]
    pub fifo: Option<i32>,
    #[arg(long)]
    pub cpu: Option<usize>,
    /// On ROS 2 the loop closes through a hand model (the force pushes the handle back).
    #[command(flatten)]
    pub ros: RosDeviceArgs,
    /// On shared memory too: a hand holds the handle and follows the script while the haptic
    /// loop's force pushes it back (without it the device goes where the script says).
    #[arg(long)]
    pub hand: bool,
    /// With a hand (--hand, --ros): write what the device felt (JSON) here at exit.
    #[arg(long)]
    pub summary: Option<PathBuf>,
}

/// `incise devsim`: the virtual device ([`incise_devsim`]) on the bus, or with `--ros` as a
/// profile's ROS 2 driver held by a hand model.
pub fn devsim(a: DevsimArgs) -> Result<()> {
    install_stop_handler();
    anyhow::ensure!(
        a.summary.is_none() || a.hand || a.ros.profile.is_some(),
        "--summary: only a held device (--hand, or --ros) has one to write"
    );
    let mut script = incise_devsim::Script::for_scene_named(&a.scene, a.cut, a.speed, a.depth)?;
    if let Some(p) = &a.tool_path {
        script = script.with_path(incise_fem::toolpath::ToolPath::read(p)?);
    }
    let done = until(a.duration);
    if let Some(dev) = a.ros.open()? {
        let mut d = incise_devsim::RosDevsim::new(dev, script, a.rate)?;
        d.run(&done);
        if let Some(p) = &a.summary {
            std::fs::write(p, serde_json::to_string_pretty(&d.summary())?)
                .with_context(|| format!("{}", p.display()))?;
        }
        return Ok(());
    }
    let bus = Bus::new("incise-devsim")?;
    for w in rt::apply(&RtSetup {
        fifo_priority: a.fifo,
        cpu: a.cpu,
        lock_memory: a.fifo.is_some(),
    }) {
        tracing::warn!("{w}");
    }
    let cfg = incise_devsim::DevsimConfig {
        rate: a.rate,
        tool_id: a.tool_id,
    };
    let mut d = if a.hand {
        incise_devsim::Devsim::held(&bus, script, cfg)?
    } else {
        incise_devsim::Devsim::new(&bus, script, cfg)?
    };
    d.run(&done);
    if let (Some(p), Some(s)) = (&a.summary, d.summary()) {
        std::fs::write(p, serde_json::to_string_pretty(&s)?)
            .with_context(|| format!("{}", p.display()))?;
    }
    Ok(())
}

#[derive(Args, Clone)]
pub struct HapticArgs {
    #[arg(long)]
    pub duration: Option<f64>,
    #[arg(long, default_value_t = 1000.0)]
    pub rate: f64,
    /// SCHED_FIFO priority (needs root or CAP_SYS_NICE; refused → a warning, normal priority).
    #[arg(long)]
    pub fifo: Option<i32>,
    #[arg(long)]
    pub cpu: Option<usize>,
    /// Device force limit, N (default 3.3, or each tool's profile limit with `--scene`).
    #[arg(long)]
    pub max_force: Option<f64>,
    /// Write a JSON summary (counters, wake-up latency) here at exit.
    #[arg(long)]
    pub summary: Option<PathBuf>,
    /// After each deadline, wait up to this long (µs, spinning) for the device's pose of this
    /// period, so that the force answers it at once (device and loop tick in phase; a late device
    /// is still answered within its period).
    #[arg(long, default_value_t = 900)]
    pub pose_window_us: u64,
    /// Sleep until this long (µs) before each deadline, then spin: wake-ups later than this
    /// reach the loop as latency. On the reference VM timer wake-ups are p99 80–310 µs late
    /// (idle is worse than loaded); 400 µs spends ~40 % of the loop's core spinning and met
    /// pose → force p99 ≤ 20 µs there. On bare metal with an RT kernel ~100 µs suffices.
    #[arg(long, default_value_t = 400)]
    pub spin_us: u64,
    /// Leave the first ms out of the latency histograms (start-up: ports, page faults, caches).
    #[arg(long, default_value_t = 200)]
    pub warmup_ms: u64,
    /// Between contact models: `model` evaluates the newest model at the current pose (with the
    /// tissue's compliance); `hold` keeps its force (zero-order hold, the baseline).
    #[arg(long, value_enum, default_value = "model")]
    pub extrapolation: ExtrapolationArg,
    /// The watchdog: a model older than this (ms) is stale and its force fades out over
    /// `--fade-ms`. Keep it above the fem's step period (25 ms at 40 Hz).
    #[arg(long, default_value_t = 35.0)]
    pub stale_ms: f64,
    #[arg(long, default_value_t = 10.0)]
    pub fade_ms: f64,
    /// The device watchdog: a device whose newest pose is older than this (ms) is silent and its
    /// force fades out over `--fade-ms` (each device on its own).
    #[arg(long, default_value_t = 50.0)]
    pub pose_stale_ms: f64,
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
            spin_ns: a.spin_us * 1000,
            pose_window_ns: a.pose_window_us * 1000,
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
        "devices": devices, "unserved_samples": lp.unserved, "silent_ticks": c.silent_ticks,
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
        std::fs::write(p, serde_json::to_string_pretty(&summary)?)
            .with_context(|| format!("{}", p.display()))?;
    }
    Ok(())
}

#[derive(Args, Clone)]
pub struct FemArgs {
    #[arg(default_value = crate::commands::DEFAULT_SCENE)]
    pub scene: String,
    #[arg(long)]
    pub duration: Option<f64>,
    /// Override the scene's time step (s); the node steps at 1/dt in real time.
    #[arg(long)]
    pub dt: Option<f64>,
    /// Step as fast as possible instead of in real time (load for benchmarks).
    #[arg(long)]
    pub free_run: bool,
    /// Publish the deformed surface (`incise/sim/surface`) at this rate, Hz (0: never).
    #[arg(long, default_value_t = 30.0)]
    pub surface_hz: f64,
    /// Collision between cut parts and folds, and on which path.
    #[arg(long, value_parser = collision_parser(), default_value_t = CollisionChoice::Scene)]
    pub collision: CollisionChoice,
}

pub use incise_fem::node::pose_of;

/// What of the fem node's configuration decides its results: a recording keeps it (metadata
/// `fem_config`) and lockstep replay builds the tissue from it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FemSetup {
    /// Scene file or built-in name.
    pub scene: String,
    /// The time step, s, if not the scene's.
    pub dt: Option<f64>,
    pub collision: CollisionChoice,
}

impl FemSetup {
    pub fn of(a: &FemArgs) -> Self {
        Self {
            scene: a.scene.clone(),
            dt: a.dt,
            collision: a.collision,
        }
    }

    /// The scene and its tissue with the collision between parts set up; that collision's
    /// path, if on (the fem node and lockstep replay build the same tissue here).
    pub fn build(
        &self,
    ) -> Result<(
        incise_fem::Scene,
        incise_fem::tissue::Tissue,
        Option<String>,
    )> {
        let scene = fem_scene(self)?;
        let mut tissue = scene.tissue(&mut |_, _| {})?;
        let path = incise_gpu::collision::apply(&mut tissue, &scene, self.collision)
            .with_context(|| format!("--collision {}", self.collision))?;
        Ok((scene, tissue, path))
    }
}

#[derive(clap::Parser)]
struct FemCmd {
    #[command(flatten)]
    args: FemArgs,
}

#[derive(clap::Parser)]
struct HapticCmd {
    #[command(flatten)]
    args: HapticArgs,
}

/// A fem node's command line (after `incise fem`) as its arguments.
pub fn fem_args_of(argv: &[String]) -> Result<FemArgs> {
    use clap::Parser;
    FemCmd::try_parse_from(std::iter::once("fem").chain(argv.iter().map(String::as_str)))
        .map(|c| c.args)
        .map_err(|e| anyhow::anyhow!("fem {argv:?}: {e}"))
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

/// The fem node's scene: loaded, with `--dt` applied (also what lockstep replay rebuilds).
pub fn fem_scene(a: &FemSetup) -> Result<incise_fem::Scene> {
    let mut scene = incise_fem::scene::open(&a.scene, None)?;
    if let Some(dt) = a.dt {
        anyhow::ensure!(
            dt.is_finite() && dt > 0.0 && dt <= 0.1,
            "--dt {dt}: expected a step in (0, 0.1] s"
        );
        scene.solver.dt = dt;
    }
    Ok(scene)
}

/// `incise fem`: the fem node ([`incise_fem::node::FemNode`]) paced to real time (a step every
/// dt), or free-running.
pub fn fem(a: FemArgs) -> Result<()> {
    install_stop_handler();
    let (scene, tissue, collision) = FemSetup::of(&a).build()?;
    if let Some(path) = collision {
        eprintln!("incise fem: collision between parts on {path}");
    }
    let bus = Bus::new("incise-fem")?;
    let cfg = incise_fem::node::FemNodeConfig {
        surface_hz: a.surface_hz,
    };
    let mut node = incise_fem::node::FemNode::new(tissue, scene.volume.labels.clone(), &bus, &cfg)?;
    let mut ticker = Ticker::new(node.dt_ns(), 0);
    let done = until(a.duration);
    while !done() {
        if !a.free_run {
            ticker.wait();
        }
        node.step()?;
    }
    Ok(())
}

#[derive(Args, Clone)]
pub struct BridgeArgs {
    /// Device profile: generic, omni, touch-wrench, forcedimension, forcedimension-omega7,
    /// dvrk-mtm (crtk), or a profile TOML file (config/devices/README.md). Default: the
    /// `--scene` tool's (of `--tool-id`), else generic.
    #[arg(long)]
    pub profile: Option<String>,
    /// Override one of the profile's QoS settings: TOPIC.KEY=VALUE with TOPIC pose, force or
    /// grip, KEY reliability (reliable|best_effort), durability (volatile|transient_local) or
    /// depth (e.g. --qos force.reliability=best_effort). Repeatable.
    #[arg(long = "qos")]
    pub qos: Vec<String>,
    /// ROS namespace the profile's relative topics resolve in (e.g. /MTMR). Default: the
    /// `--scene` tool's, else `/`.
    #[arg(long)]
    pub namespace: Option<String>,
    /// Let DDS use this interface address instead of loopback only (a device on another host).
    #[arg(long)]
    pub interface: Option<std::net::IpAddr>,
    #[arg(long, default_value_t = 0)]
    pub tool_id: u32,
    /// No pose for this long (ms): the driver is gone and its force fades out.
    #[arg(long, default_value_t = 50)]
    pub pose_timeout_ms: u64,
    #[arg(long)]
    pub duration: Option<f64>,
    /// Write the bridge's counters (JSON) here at exit.
    #[arg(long)]
    pub summary: Option<PathBuf>,
    /// Scene whose tool shapes the viewers are shown (/incise/viz/tool); none: no tool markers.
    #[arg(long)]
    pub scene: Option<String>,
    /// The most surface markers per second on /incise/viz/surface (0: none).
    #[arg(long, default_value_t = 2.0)]
    pub surface_hz: f64,
    /// Decimate surface markers to at most this many triangles.
    #[arg(long, default_value_t = 20_000)]
    pub max_triangles: usize,
}

/// The scene tool's shapes, as the viewers draw them.
fn tool_shapes(tool: &incise_fem::tool::Tool) -> Vec<incise_bridge::viz::ToolShape> {
    use incise_bridge::viz::ToolShape;
    use incise_fem::tool::Shape;
    let conv = |s: &Shape| match *s {
        Shape::Sphere { centre, radius } => ToolShape::Sphere {
            centre: centre.into(),
            radius,
        },
        Shape::Capsule { a, b, radius } => ToolShape::Capsule {
            a: a.into(),
            b: b.into(),
            radius,
        },
        Shape::Box { centre, half } => ToolShape::Box {
            centre: centre.into(),
            half: half.into(),
        },
    };
    std::iter::once(&tool.repulsion)
        .chain(tool.cutting.as_ref())
        .chain(tool.grasp.as_ref().map(|g| &g.jaws))
        .map(conv)
        .collect()
}

/// `incise bridge`: ROS 2 device topics ↔ the shared-memory bus (`ROS_DOMAIN_ID` honoured).
pub fn bridge(a: BridgeArgs) -> Result<()> {
    install_stop_handler();
    // the scene's tool of this device: its driver's profile and namespace
    let tool = match &a.scene {
        Some(sc) => incise_fem::scene::open(sc, None)?
            .tools
            .into_iter()
            .find(|t| t.id == a.tool_id),
        None => None,
    };
    let profile = a
        .profile
        .clone()
        .or_else(|| tool.as_ref().map(|t| t.profile.clone()))
        .unwrap_or_else(|| "generic".into());
    let namespace = a
        .namespace
        .clone()
        .or_else(|| tool.as_ref().map(|t| t.namespace.clone()))
        .unwrap_or_else(|| "/".into());
    let mut profile = incise_bridge::Profile::load(&profile)?;
    for q in &a.qos {
        profile.override_qos(q)?;
    }
    let cfg = incise_bridge::BridgeConfig {
        profile,
        namespace,
        domain_id: incise_bridge::dds::domain_id_from_env()?,
        interface: a.interface,
        tool_id: a.tool_id,
        pose_timeout: std::time::Duration::from_millis(a.pose_timeout_ms),
        fade: std::time::Duration::from_millis(10),
        viz: incise_bridge::viz::VizConfig {
            frame_id: "world".into(),
            tool_id: a.tool_id,
            // the scene's tool of this device (none without --scene)
            tool_shapes: tool.as_ref().map(tool_shapes).unwrap_or_default(),
            surface_hz: a.surface_hz,
            max_triangles: a.max_triangles,
        },
    };
    let done = until(a.duration);
    let st = incise_bridge::run(&cfg, &done)?;
    if let Some(p) = &a.summary {
        std::fs::write(p, serde_json::to_string_pretty(&st)?)
            .with_context(|| format!("{}", p.display()))?;
    }
    Ok(())
}
