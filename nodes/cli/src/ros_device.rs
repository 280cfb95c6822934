//! `--ros` [PROFILE]: a device on ROS 2 (devsim, replay) — which driver it speaks as, and where.

use anyhow::Result;
use clap::Args;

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
