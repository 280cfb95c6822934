//! incise-recorder: sessions as MCAP files with the ROS 2 profile, so `ros2 bag`, rosbags, the
//! `mcap` tools and Foxglove open them.
//!
//! - [`cdr`]: messages as ROS 2 puts them on the wire (CDR, little endian, with its 4-byte
//!   encapsulation header) — `message_encoding = "cdr"`.
//! - [`schema`]: `ros2msg` schemas, a type's `.msg` text followed by its dependencies'
//!   (separated as rosbag2 does), for incise's own types and the standard ones we record.
//! - [`bag`]: the writer: zstd chunks closed at least once a second (a kill -9 loses at most the
//!   last second), `offered_qos_profiles` on each channel, a metadata record with the session's
//!   configuration and versions.
//! - [`read`]: reading, tolerant of unfinished files (the complete chunks of a killed recording
//!   are recovered), info and repair.
//! - [`viz`]: what viewers show, as standard types derived from incise's own (`/tf`, markers,
//!   WrenchStamped), written beside them; `incise bag upgrade` adds them to older bags.
//! - [`node`]: the recorder node: every incise service on the bus into a bag.
//! - [`replay`]: a bag played again with its timing, or its nodes re-run on the recorded
//!   inputs and compared bit for bit (lockstep).

pub mod bag;
pub mod cdr;
pub mod node;
pub mod read;
pub mod replay;
pub mod schema;
pub mod viz;

pub use bag::{BagWriter, ChannelSpec};
pub use read::{BagContents, ChannelInfo, ReadError};
