//! incise's benchmarks, one module per `incise bench …` subcommand: each an argument struct
//! (clap) and a run function printing a table or JSON (median and tail over many runs, the
//! machine they ran on). Speed is shown here, never by timed unit tests.
//!
//! | module | `incise bench` | what it measures |
//! |---|---|---|
//! | [`sim`] | `sim` | fem step rate and phase split; direct vs recursive condensation |
//! | [`haptic_loop`] | `loop` | the haptic loop under load beside cyclictest; pose → force over shared memory |
//! | [`bridge`] | `bridge` | the ROS 2 bridge's added latency against a raw RustDDS round trip |
//! | [`latency`] | `latency` | end-to-end pose → force latency and loop jitter under load, shared memory and ROS 2 |
//! | [`collision`] | `collision` | collision between cut parts, the GPU path beside the CPU path |
//! | [`bimanual`] | `bimanual` | the cutting step with a second tool pressing beside the cut |
//! | [`soak`] | `soak` | the fem for 10 minutes of press, cut, pull, squeeze: rate, memory, recoveries |
//!
//! [`stats`] and [`plot`] are what they share: series, percentiles, histograms, CDF plots.
//! [`progress`] builds a scene's grid with a progress bar (also `incise sim`'s).

pub mod bimanual;
pub mod bridge;
pub mod collision;
pub mod cut_series;
pub mod haptic_loop;
pub mod latency;
pub mod plot;
pub mod progress;
pub mod sim;
pub mod soak;
pub mod stats;
