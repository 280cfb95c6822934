//! One launcher for incise graphs (`incise run`, every bench, the multi-process tests): a
//! graph file read into typed node specs ([`graph`]), the nodes spawned as processes of the
//! one `incise` binary, supervised, restarted and stopped in order ([`supervisor`]), and the
//! stop signal every node's loop polls ([`signal`]).

pub mod flags;
pub mod graph;
pub mod signal;
pub mod supervisor;

pub use graph::{Graph, NodeKind, NodeSpec, OptionValue};
pub use signal::{install_stop_handler, stopped, until};
pub use supervisor::{terminate, Death, Exit, Launcher, RestartPolicy, Running, Supervisor};

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum LaunchError {
    #[error("{path}: cannot read: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}{}: {why}", node.map(|i| format!(": node {i}")).unwrap_or_default())]
    Graph {
        path: PathBuf,
        node: Option<usize>,
        why: String,
    },
    #[error("locating the incise binary: {0}")]
    Exe(std::io::Error),
    #[error("starting `{what}`: {source}")]
    Spawn {
        what: String,
        source: std::io::Error,
    },
}
