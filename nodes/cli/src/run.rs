//! `incise run`: launch a graph of nodes as separate processes (one binary, a subcommand per
//! node), show live rates, stop them all on Ctrl-C or at the end, report and optionally restart
//! children that die.

use anyhow::{anyhow, Result};
use clap::Args;
use incise_launch::{Graph, Launcher, NodeKind, NodeSpec, Supervisor};
use incise_msgs::bus::{latest, Bus};
use incise_msgs::shm::{monotonic_ns, topic, SimStats, ToolWrench};
use std::path::PathBuf;

#[derive(Args)]
pub struct RunArgs {
    /// Graph TOML (`[[node]] kind = "devsim"|"haptic"|"fem"|"bridge"|"record"`, `args = [...]`,
    /// `[node.options]` flags by name, `restart = bool`; see `incise_launch::graph`).
    /// Without it: devsim + haptic + fem on the default scene.
    pub graph: Option<PathBuf>,
    #[arg(long, value_parser = incise_launch::flags::seconds, allow_hyphen_values = true)]
    pub duration: Option<f64>,
    #[arg(long)]
    pub json: bool,
    /// Record the session to this MCAP bag (a `record` node started first, stopped last; the
    /// scene, the graph and the haptic node's arguments go into its metadata).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Watch the session live: a `view` node serving the Foxglove WebSocket protocol at this
    /// address (default 127.0.0.1:8765: open it in Foxglove) and a page of our own on the port
    /// after it (http://127.0.0.1:8766/ in any browser).
    #[arg(long, num_args = 0..=1, default_missing_value = incise_view::DEFAULT_ADDR, value_name = "ADDR:PORT")]
    pub view: Option<std::net::SocketAddr>,
    /// The view's surface rate (with --view).
    #[arg(long, requires = "view", value_parser = incise_launch::flags::within(0.0, 1000.0, "Hz"), allow_hyphen_values = true)]
    pub surface_hz: Option<f64>,
}

/// The `view` node of `--view ADDR`: the fem's scene (for the tools' shapes).
fn view_spec(graph: &Graph, addr: std::net::SocketAddr, surface_hz: Option<f64>) -> NodeSpec {
    let mut args = vec!["--addr".to_string(), addr.to_string()];
    if let Some(scene) = graph
        .first(NodeKind::Fem)
        .and_then(|f| f.positional().next())
    {
        args.extend(["--scene".into(), scene.to_string()]);
    }
    if let Some(hz) = surface_hz {
        args.extend(["--surface-hz".into(), hz.to_string()]);
    }
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    NodeSpec::new(NodeKind::View, &refs).restarting()
}

fn default_graph() -> Graph {
    let scene = crate::commands::DEFAULT_SCENE;
    Graph {
        node: vec![
            NodeSpec::new(NodeKind::Fem, &[scene]).restarting(),
            NodeSpec::new(NodeKind::Haptic, &[]).restarting(),
            // the main command shows the method: the scalpel presses in, then cuts across
            NodeSpec::new(NodeKind::Devsim, &["--scene", scene, "--cut"]),
        ],
    }
}

/// The `record` node of `--record out.mcap`: the scene (the fem node's), the graph and the
/// haptic node's arguments (lockstep replay rebuilds the loop from them) as metadata.
fn recorder_spec(graph: &Graph, out: &std::path::Path) -> Result<NodeSpec> {
    let mut args = vec!["--output".to_string(), out.display().to_string()];
    let argv = |n: &NodeSpec| {
        n.argv()
            .map_err(|(key, why)| anyhow!("option `{key}`: {why}"))
    };
    if let Some(fem) = graph.first(NodeKind::Fem) {
        if let Some(scene) = fem.positional().next() {
            args.extend(["--scene".into(), scene.to_string()]);
        }
        // the typed configuration lockstep replay builds the node from, and the argv (what
        // older recordings hold)
        let fem_args = argv(fem)?;
        let setup = crate::fem::FemSetup::of(&crate::fem::fem_args_of(&fem_args)?);
        args.extend([
            "--meta".into(),
            format!("fem_config={}", serde_json::to_string(&setup)?),
            "--meta".into(),
            format!("fem_args={}", serde_json::to_string(&fem_args)?),
        ]);
    }
    if let Some(h) = graph.first(NodeKind::Haptic) {
        let haptic_args = argv(h)?;
        let setup = crate::haptic::haptic_setup(&crate::haptic::haptic_args_of(&haptic_args)?)?;
        args.extend([
            "--meta".into(),
            format!("haptic_config={}", serde_json::to_string(&setup)?),
            "--meta".into(),
            format!("haptic_args={}", serde_json::to_string(&haptic_args)?),
        ]);
    }
    let nodes = graph
        .node
        .iter()
        .map(|n| Ok(serde_json::json!({ "kind": n.kind, "args": argv(n)? })))
        .collect::<Result<Vec<_>>>()?;
    args.extend([
        "--meta".into(),
        format!("graph={}", serde_json::Value::Array(nodes)),
    ]);
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    Ok(NodeSpec::new(NodeKind::Record, &refs))
}

/// `incise run`; `validate` checks a graph node's command line against its subcommand (the
/// binary's own parser, which this module cannot name without a cycle).
pub fn run(a: RunArgs, validate: incise_launch::graph::Validate<'_>) -> Result<()> {
    incise_launch::install_stop_handler();
    let mut graph = match &a.graph {
        None => default_graph(),
        Some(p) => Graph::load(p, validate)?,
    };
    if let Some(addr) = a.view {
        let spec = view_spec(&graph, addr, a.surface_hz);
        graph.node.push(spec);
    }
    if let Some(out) = &a.record {
        graph.node.insert(0, recorder_spec(&graph, out)?);
    }
    // each restarting fem keeps a checkpoint in this session's directory (removed at the end):
    // a fem that dies comes back where it was, its cuts in place. In shared memory where there
    // is some (/dev/shm): the checkpoint need only outlive the fem, not the machine, and a
    // cutting fem writes one every 50 ms
    let shm = std::path::Path::new("/dev/shm");
    let builder = tempfile::Builder::new().prefix("incise-run-").to_owned();
    let session_dir = if shm.is_dir() {
        builder.tempdir_in(shm).or_else(|_| builder.tempdir())?
    } else {
        builder.tempdir()?
    };
    // a pinned haptic loop keeps its core: the fem nodes take every other one (unless they say)
    let haptic_cpu = graph
        .first(NodeKind::Haptic)
        .and_then(|h| h.flag("cpu"))
        .and_then(|c| c.parse::<usize>().ok());
    if let Some(rt_cpu) = haptic_cpu {
        let others: Vec<usize> = incise_haptic::rt::allowed_cpus()
            .into_iter()
            .filter(|&c| c != rt_cpu)
            .collect();
        for n in graph.node.iter_mut() {
            if n.kind == NodeKind::Fem && n.flag("cpus").is_none() && !others.is_empty() {
                n.args
                    .extend(["--cpus".into(), incise_haptic::rt::cpu_list(&others)]);
            }
        }
    }
    let names = graph.names();
    for (n, name) in graph.node.iter_mut().zip(names) {
        if n.kind == NodeKind::Fem && n.restart && n.flag("checkpoint").is_none() {
            let file = session_dir.path().join(format!("{name}.checkpoint.json"));
            n.args
                .extend(["--checkpoint".into(), file.display().to_string()]);
        }
    }
    let bus = Bus::new("incise-run")?;
    let wrench = bus.subscriber(topic::TOOL_WRENCH)?;
    let stats = bus.subscriber(topic::SIM_STATS)?;
    let mut nodes = Supervisor::new(Launcher::this_binary()?);
    for (n, name) in graph.node.iter().zip(graph.names()) {
        let i = nodes.start(&name, n)?;
        if n.kind == NodeKind::Record {
            // the recorder subscribes before anything publishes: it creates its bag once its
            // subscriptions exist
            let path = n.flag("output").or(n.flag("o")).map(PathBuf::from);
            let Some(path) = path else {
                anyhow::bail!("node `{name}`: a recorder needs --output");
            };
            let t = std::time::Instant::now();
            while !path.exists() {
                anyhow::ensure!(
                    t.elapsed() < std::time::Duration::from_secs(10) && nodes.alive(i),
                    "node `{name}`: the recorder did not open {} within 10 s",
                    path.display()
                );
                std::thread::sleep(std::time::Duration::from_millis(10));
            }
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
    }
    let start = monotonic_ns();
    let end = a.duration.map(|d| start + (d * 1e9) as u64);
    let (mut last_w, mut last_s) = (None::<ToolWrench>, None::<SimStats>);
    // counts summed over restarts: a restarted node counts from 0 again
    let (mut ticks_before, mut steps_before) = (0u64, 0u64);
    let mut deaths = Vec::new();
    let mut max_force: f64 = 0.0;
    let mut next_print = start + 1_000_000_000;
    while !incise_launch::stopped() && end.is_none_or(|e| monotonic_ns() < e) {
        std::thread::sleep(std::time::Duration::from_millis(20));
        if let Some(w) = latest(&wrench) {
            max_force = max_force
                .max((w.force[0].powi(2) + w.force[1].powi(2) + w.force[2].powi(2)).sqrt());
            if let Some(prev) = last_w.filter(|p| w.seq < p.seq) {
                ticks_before += prev.seq;
            }
            last_w = Some(w);
        }
        if let Some(s) = latest(&stats) {
            if let Some(prev) = last_s.filter(|p| s.step < p.step) {
                steps_before += prev.step;
            }
            last_s = Some(s);
        }
        deaths.extend(nodes.poll()?);
        if !nodes.given_up().is_empty() {
            break;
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
                        "fem step {} ({:.2} ms), {} contacts, cut: {} faces severed, {} voxels removed",
                        s.step,
                        s.step_ns as f64 * 1e-6,
                        s.contacts,
                        s.severed_faces,
                        s.removed_voxels
                    )
                })
                .unwrap_or_else(|| "fem —".into());
            eprintln!("[{t:5.1} s] {haptic}; {fem}");
        }
    }
    let given_up: Vec<String> = nodes.given_up().iter().map(|s| s.to_string()).collect();
    // the recorders last, so that they hold everything the others sent
    let exits = nodes.stop();
    let summary = serde_json::json!({
        "duration_s": (monotonic_ns() - start) as f64 * 1e-9,
        "haptic_ticks": last_w.map(|w| ticks_before + w.seq),
        "fem_steps": last_s.map(|s| steps_before + s.step),
        "given_up": given_up,
        "max_force_n": max_force,
        "removed_voxels": last_s.map(|s| s.removed_voxels),
        "severed_faces": last_s.map(|s| s.severed_faces),
        "deaths": deaths,
        "exits": exits,
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        eprintln!("{}", serde_json::to_string_pretty(&summary)?);
    }
    anyhow::ensure!(
        given_up.is_empty(),
        "node(s) {} kept dying ({} restarts within {:?}): gave up and stopped the graph",
        given_up.join(", "),
        nodes.policy.limit,
        nodes.policy.window
    );
    Ok(())
}
