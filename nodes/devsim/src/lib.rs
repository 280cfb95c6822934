//! incise-devsim: a virtual haptic device. A [`Script`] says where the device is at each time (the
//! default press over the scene's body, the scripted cut the benchmarks drive, or a tool path
//! file); [`Devsim`] publishes it at 1 kHz on the shared-memory bus, [`RosDevsim`] as a device
//! profile's ROS 2 driver. A [`HeldHandle`] (a [`HandModel`] on the handle) closes the loop on
//! either: the hand follows the script, the rendered force pushes the handle back as it would
//! push a hand (`Devsim::held` over shared memory, always on ROS 2).

pub mod hand;
pub mod node;
pub mod script;

pub use hand::{HandModel, HandSummary, HeldHandle};
pub use node::{Devsim, DevsimConfig, DevsimError, RosDevsim};
pub use script::{body_box, scripted_cut, Script};
