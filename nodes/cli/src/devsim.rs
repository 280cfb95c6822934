//! `incise devsim`: the virtual device ([`incise_devsim`]) on the bus, held by a hand with
//! `--hand`, or as a device profile's ROS 2 driver with `--ros`.

use crate::ros_device::RosDeviceArgs;
use anyhow::{Context, Result};
use clap::Args;
use incise_haptic::rt::{self, RtSetup};
use incise_launch::{install_stop_handler, until};
use incise_msgs::bus::Bus;
use std::path::PathBuf;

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
    #[arg(long, default_value_t = 1000.0, value_parser = incise_launch::flags::rate_hz, allow_hyphen_values = true)]
    pub rate: f64,
    #[arg(long, value_parser = incise_launch::flags::seconds, allow_hyphen_values = true)]
    pub duration: Option<f64>,
    #[arg(long, default_value_t = 0)]
    pub tool_id: u32,
    /// Default press speed, m/s (down over the body's centre, then hold at `depth`).
    #[arg(long, default_value_t = 0.01, value_parser = incise_launch::flags::above(0.0, 10.0, "m/s"), allow_hyphen_values = true)]
    pub speed: f64,
    /// Default press depth below the top of the body, m.
    #[arg(long, default_value_t = 0.006, value_parser = incise_launch::flags::within(0.0, 1.0, "m"), allow_hyphen_values = true)]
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
            incise_msgs::output::write_bytes(
                p,
                &[],
                serde_json::to_string_pretty(&d.summary())?.as_bytes(),
            )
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
        incise_msgs::output::write_bytes(p, &[], serde_json::to_string_pretty(&s)?.as_bytes())
            .with_context(|| format!("{}", p.display()))?;
    }
    Ok(())
}
