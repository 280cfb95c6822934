//! incise-bridge: the one node that links ros2-client. It subscribes a device driver's pose topic
//! and publishes `incise/tool/pose` on the shared-memory bus; it takes `incise/tool/wrench` and
//! publishes the force in the driver's own message type. What a driver speaks is a device
//! profile ([`profile::Profile`], `config/devices/*.toml`).

pub mod bench;
pub mod dds;
pub mod device;
pub mod names;
pub mod node;
pub mod profile;
pub mod tap;
pub mod viz;

pub use node::{run, Bridge, BridgeConfig, BridgeError, BridgeSetup, BridgeStats};
pub use profile::{ForceMsg, ForceType, Profile, ProfileError};
