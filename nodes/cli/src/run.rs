//! `incise run`: launch a graph of nodes as separate processes (one binary, a subcommand per
//! node), show live rates, stop them all on Ctrl-C or at the end, report and optionally restart
//! children that die.

use anyhow::{anyhow, bail, Context, Result};
use clap::Args;
use incise_msgs::bus::{latest, Bus};
use incise_msgs::shm::{monotonic_ns, topic, SimStats, ToolWrench};
use serde::Deserialize;
use std::path::PathBuf;
use std::process::{Child, Command};

#[derive(Args)]
pub struct RunArgs {
    /// Graph TOML (`[[node]] kind = "devsim"|"haptic"|"fem"|"bridge"`, `args = [...]`,
    /// `restart = bool`).
    /// Without it: devsim + haptic + fem on the default scene.
    pub graph: Option<PathBuf>,
    #[arg(long)]
    pub duration: Option<f64>,
    #[arg(long)]
    pub json: bool,
    /// Record the session to this MCAP bag (a `record` node started first, stopped last; the
    /// scene, the graph and the haptic node's arguments go into its metadata).
    #[arg(long)]
    pub record: Option<PathBuf>,
}

#[derive(Deserialize, Clone)]
#[serde(deny_unknown_fields)]
struct NodeSpec {
    kind: String,
    #[serde(default)]
    args: Vec<String>,
    #[serde(default)]
    restart: bool,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Graph {
    node: Vec<NodeSpec>,
}

fn default_graph() -> Graph {
    let scene = crate::commands::DEFAULT_SCENE.to_string();
    Graph {
        node: vec![
            NodeSpec {
                kind: "fem".into(),
                args: vec![scene.clone()],
                restart: true,
            },
            NodeSpec {
                kind: "haptic".into(),
                args: vec![],
                restart: true,
            },
            NodeSpec {
                kind: "devsim".into(),
                args: vec!["--scene".into(), scene],
                restart: false,
            },
        ],
    }
}

/// The `record` node of `--record out.mcap`: the scene (the fem node's), the graph and the
/// haptic node's arguments (lockstep replay rebuilds the loop from them) as metadata.
fn recorder_spec(graph: &Graph, out: &std::path::Path) -> Result<NodeSpec> {
    let mut args = vec!["-o".to_string(), out.display().to_string()];
    if let Some(fem) = graph.node.iter().find(|n| n.kind == "fem") {
        if let Some(scene) = fem.args.iter().find(|a| !a.starts_with('-')) {
            args.extend(["--scene".into(), scene.clone()]);
        }
    }
    if let Some(f) = graph.node.iter().find(|n| n.kind == "fem") {
        args.extend([
            "--meta".into(),
            format!("fem_args={}", serde_json::to_string(&f.args)?),
        ]);
    }
    if let Some(h) = graph.node.iter().find(|n| n.kind == "haptic") {
        args.extend([
            "--meta".into(),
            format!("haptic_args={}", serde_json::to_string(&h.args)?),
        ]);
    }
    let nodes: Vec<serde_json::Value> = graph
        .node
        .iter()
        .map(|n| serde_json::json!({ "kind": n.kind, "args": n.args }))
        .collect();
    args.extend([
        "--meta".into(),
        format!("graph={}", serde_json::Value::Array(nodes)),
    ]);
    Ok(NodeSpec {
        kind: "record".into(),
        args,
        restart: false,
    })
}

fn spawn(spec: &NodeSpec) -> Result<Child> {
    let exe = std::env::current_exe().context("locating the incise binary")?;
    Command::new(exe)
        .arg(&spec.kind)
        .args(&spec.args)
        .spawn()
        .with_context(|| format!("starting node `{}`", spec.kind))
}

pub fn run(a: RunArgs) -> Result<()> {
    crate::nodes::install_stop_handler();
    let graph = match &a.graph {
        None => default_graph(),
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("{}: cannot read", p.display()))?;
            toml::from_str::<Graph>(&text).map_err(|e| anyhow!("{}: {e}", p.display()))?
        }
    };
    for n in &graph.node {
        if !["devsim", "haptic", "fem", "bridge", "record"].contains(&n.kind.as_str()) {
            bail!(
                "node kind `{}`: expected devsim, haptic, fem, bridge or record",
                n.kind
            );
        }
    }
    let mut graph = graph;
    if let Some(out) = &a.record {
        graph.node.insert(0, recorder_spec(&graph, out)?);
    }
    let bus = Bus::new("incise-run")?;
    let wrench = bus.subscriber(topic::TOOL_WRENCH)?;
    let stats = bus.subscriber(topic::SIM_STATS)?;
    let mut children: Vec<(NodeSpec, Child)> = Vec::new();
    for n in &graph.node {
        children.push((n.clone(), spawn(n)?));
        if n.kind == "record" {
            // the recorder subscribes before anything publishes: it creates its bag once its
            // subscriptions exist
            if let Some(i) = n.args.iter().position(|x| x == "-o") {
                let path = PathBuf::from(&n.args[i + 1]);
                let t = std::time::Instant::now();
                while !path.exists() && t.elapsed() < std::time::Duration::from_secs(10) {
                    std::thread::sleep(std::time::Duration::from_millis(10));
                }
                std::thread::sleep(std::time::Duration::from_millis(100));
            }
        }
    }
    let start = monotonic_ns();
    let end = a.duration.map(|d| start + (d * 1e9) as u64);
    let (mut last_w, mut last_s) = (None::<ToolWrench>, None::<SimStats>);
    let mut deaths = Vec::new();
    let mut max_force: f64 = 0.0;
    let mut next_print = start + 1_000_000_000;
    while !crate::nodes::stopped() && end.is_none_or(|e| monotonic_ns() < e) {
        std::thread::sleep(std::time::Duration::from_millis(20));
        if let Some(w) = latest(&wrench) {
            max_force = max_force
                .max((w.force[0].powi(2) + w.force[1].powi(2) + w.force[2].powi(2)).sqrt());
            last_w = Some(w);
        }
        if let Some(s) = latest(&stats) {
            last_s = Some(s);
        }
        for (spec, child) in children.iter_mut() {
            if let Ok(Some(status)) = child.try_wait() {
                eprintln!(
                    "node `{}` exited: {status}{}",
                    spec.kind,
                    if spec.restart { "; restarting" } else { "" }
                );
                deaths.push(format!("{}: {status}", spec.kind));
                if spec.restart {
                    *child = spawn(spec)?;
                }
            }
        }
        let now = monotonic_ns();
        if !a.json && now >= next_print {
            next_print += 1_000_000_000;
            let t = (now - start) as f64 * 1e-9;
            let haptic = last_w
                .map(|w| {
                    format!(
                        "haptic {} ticks, |F| {:.3} N",
                        w.seq,
                        (w.force[0].powi(2) + w.force[1].powi(2) + w.force[2].powi(2)).sqrt()
                    )
                })
                .unwrap_or_else(|| "haptic —".into());
            let fem = last_s
                .map(|s| {
                    format!(
                        "fem step {} ({:.2} ms), {} contacts, {} voxels cut",
                        s.step,
                        s.step_ns as f64 * 1e-6,
                        s.contacts,
                        s.removed_voxels
                    )
                })
                .unwrap_or_else(|| "fem —".into());
            eprintln!("[{t:5.1} s] {haptic}; {fem}");
        }
    }
    // the recorders last, so that they hold everything the others sent
    let mut exits = Vec::new();
    for last in [false, true] {
        for (spec, child) in children.iter_mut() {
            if (spec.kind == "record") == last {
                // SAFETY: kill with a valid pid of our own child
                unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
            }
        }
        for (spec, child) in children.iter_mut() {
            if (spec.kind == "record") == last {
                let status = child.wait()?;
                exits.push(serde_json::json!({ "node": spec.kind, "status": status.code() }));
            }
        }
    }
    let summary = serde_json::json!({
        "duration_s": (monotonic_ns() - start) as f64 * 1e-9,
        "haptic_ticks": last_w.map(|w| w.seq),
        "fem_steps": last_s.map(|s| s.step),
        "max_force_n": max_force,
        "removed_voxels": last_s.map(|s| s.removed_voxels),
        "deaths": deaths,
        "exits": exits,
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        eprintln!("{}", serde_json::to_string_pretty(&summary)?);
    }
    Ok(())
}
