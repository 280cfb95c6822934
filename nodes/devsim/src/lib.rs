//! incise-devsim: a virtual haptic device. A [`Script`] says where the device is at each time (the
//! default press over the scene's body, the scripted cut the benchmarks drive, or a tool path
//! file); [`Devsim`] publishes it at 1 kHz on the shared-memory bus, [`RosDevsim`] as a device
//! profile's ROS 2 driver whose handle a [`HandModel`] holds, so that the rendered force pushes
//! back as it would on a hand.

pub mod hand;
pub mod node;
pub mod script;

pub use hand::HandModel;
pub use node::{Devsim, DevsimConfig, DevsimError, RosDevsim, RosSummary};
pub use script::{body_box, scripted_cut, Script};
