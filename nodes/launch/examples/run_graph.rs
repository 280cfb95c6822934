//! Read a graph file and run it: every node a process of the `incise` binary, supervised (a
//! node marked `restart` comes back when it dies), stopped in order at the end.
//!
//! ```sh
//! cargo build -p incise-cli
//! cargo run -p incise-launch --example run_graph -- config/graph-local.toml target/debug/incise 5
//! ```

use incise_launch::{Graph, Launcher, NodeKind, Supervisor};
use std::path::Path;
use std::time::{Duration, Instant};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let graph = args
        .next()
        .unwrap_or_else(|| "config/graph-local.toml".into());
    let exe = args.next().unwrap_or_else(|| "target/debug/incise".into());
    let secs: f64 = args.next().map_or(Ok(5.0), |s| s.parse())?;
    // a launcher cannot check options against the nodes' own parser: accept what the file says
    let accept = |_: NodeKind, _: &[String]| Ok(());
    let graph = Graph::load(Path::new(&graph), &accept)?;
    let mut nodes = Supervisor::new(Launcher::new(exe));
    for (spec, name) in graph.node.iter().zip(graph.names()) {
        nodes.start(&name, spec)?;
        println!(
            "started {name}: incise {} {}",
            spec.kind,
            spec.argv().unwrap_or_default().join(" ")
        );
    }
    let t = Instant::now();
    while t.elapsed().as_secs_f64() < secs {
        std::thread::sleep(Duration::from_millis(100));
        for d in nodes.poll()? {
            println!(
                "{} ended ({}){}",
                d.node,
                d.status,
                if d.restarted { ", restarted" } else { "" }
            );
        }
    }
    for e in nodes.stop() {
        println!(
            "{}: exit {:?}{}",
            e.node,
            e.status,
            if e.killed { " (killed)" } else { "" }
        );
    }
    Ok(())
}
