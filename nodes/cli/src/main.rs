//! `incise`: one command for every node and tool. Each subcommand is one small file —
//! arguments → configuration → a library call (the nodes in `nodes/*`, the launcher in
//! `incise-launch`, the benches in `incise-bench`); this file only dispatches.

mod bag;
mod bridge;
mod commands;
mod devsim;
mod fem;
mod haptic;
mod record;
mod render;
mod replay;
mod ros_device;
mod run;
mod view;
mod volume;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

// the RT loops (haptic, devsim) turn on a per-thread block cache so that iceoryx2's per-publish
// allocation never reaches the system allocator inside the loop; other threads are unaffected
#[global_allocator]
static ALLOC: incise_haptic::rt_alloc::RtAlloc = incise_haptic::rt_alloc::RtAlloc;

#[derive(Parser)]
#[command(
    name = "incise",
    version,
    about = "Interactive cutting of deformable bodies from volumetric images (Jeřábková et al. 2010)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Inspect scenes and volumes.
    Scene {
        #[command(subcommand)]
        command: SceneCommand,
    },
    /// Label volumes from segmented scans.
    Volume {
        #[command(subcommand)]
        command: VolumeCommand,
    },
    /// Run a scene offline: dynamic steps or a static solve.
    Sim(commands::SimArgs),
    /// Launch a graph of nodes (default: devsim + haptic + fem on the default scene).
    Run(run::RunArgs),
    /// Node: a virtual haptic device publishing scripted poses (1 kHz).
    Devsim(devsim::DevsimArgs),
    /// Node: the 1 kHz haptic loop (contact model → safe force).
    Haptic(haptic::HapticArgs),
    /// Node: the simulation, publishing contact models and stats.
    Fem(fem::FemArgs),
    /// The ROS 2 bridge: a device driver's topics (per device profile) to and from the bus.
    Bridge(bridge::BridgeArgs),
    /// Node: record every incise service into an MCAP bag (ROS 2 profile).
    Record(record::RecordArgs),
    /// Node: the live view, a Foxglove WebSocket server (default ws://127.0.0.1:8765) and a page
    /// of our own beside it (http://127.0.0.1:8766/).
    View(view::ViewArgs),
    /// Inspect or repair bags (any MCAP file).
    Bag {
        #[command(subcommand)]
        command: bag::BagCommand,
    },
    /// Play a bag's tool poses back (shared memory or ROS 2), or re-simulate it (--lockstep).
    Replay(replay::ReplayArgs),
    /// Draw the deformed surface and the tool offscreen to PNG, from a bag or a scene (wgpu,
    /// any adapter: a CPU one with Mesa's lavapipe).
    Render(render::RenderArgs),
    /// Benchmarks (median and tail over many runs).
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
}

#[derive(Subcommand)]
enum VolumeCommand {
    /// A label map, a thresholded map or the argmax of probability maps → a clean label volume
    /// (remap, majority downsampling, crop, largest component).
    Import(volume::ImportArgs),
}

#[derive(Subcommand)]
enum SceneCommand {
    /// Grid statistics of a scene (TOML or built-in name) or of a bare NIfTI label volume.
    Info(commands::InfoArgs),
}

#[derive(Subcommand)]
enum BenchCommand {
    /// FEM step rate and phase split on a scene; direct vs recursive condensation.
    Sim(incise_bench::sim::BenchSimArgs),
    /// The haptic loop under load beside cyclictest; pose → force latency over shared memory.
    Loop(incise_bench::haptic_loop::BenchLoopArgs),
    /// The ROS 2 bridge's added latency against a raw RustDDS round trip in the same run.
    Bridge(incise_bench::bridge::BenchBridgeArgs),
    /// End-to-end pose → force latency and loop jitter under load, over shared memory and
    /// ROS 2, beside cyclictest, a raw iceoryx2 ping-pong and a raw RustDDS round trip.
    Latency(incise_bench::latency::BenchLatencyArgs),
    /// The fem for a long session (10 min) of pressing, cutting, pulling and squeezing: step
    /// rate and memory minute by minute, non-finite states, open surfaces, recoveries.
    Soak(incise_bench::soak::BenchSoakArgs),
    /// Collision between cut parts per step, the GPU path beside the CPU path on the same
    /// surfaces after cuts.
    Collision(incise_bench::collision::BenchCollisionArgs),
    /// The cutting step with a second tool pressing beside the cut, against one tool, in the
    /// same run (two hands on the breast phantom).
    Bimanual(incise_bench::bimanual::BenchBimanualArgs),
    /// The raw iceoryx2 echo of `bench latency` (started by it).
    #[command(hide = true)]
    Pong(incise_bench::latency::PongArgs),
}

/// A graph node's command line against its subcommand's own parser: the first line of what
/// clap says is wrong.
fn validate_node(kind: incise_launch::NodeKind, argv: &[String]) -> Result<(), String> {
    let line = std::iter::once("incise")
        .chain(std::iter::once(kind.name()))
        .chain(argv.iter().map(String::as_str));
    match Cli::try_parse_from(line) {
        Ok(_) => Ok(()),
        Err(e) => Err(e
            .to_string()
            .lines()
            .next()
            .unwrap_or("bad arguments")
            .trim_start_matches("error: ")
            .to_string()),
    }
}

fn bench(command: BenchCommand) -> anyhow::Result<()> {
    use incise_bench as b;
    match command {
        BenchCommand::Sim(a) => b::sim::sim(a),
        BenchCommand::Loop(a) => b::haptic_loop::run(a),
        BenchCommand::Bridge(a) => b::bridge::run(a),
        BenchCommand::Latency(a) => b::latency::run(a),
        BenchCommand::Soak(a) => b::soak::run(a),
        BenchCommand::Collision(a) => b::collision::bench(a),
        BenchCommand::Bimanual(a) => b::bimanual::run(a),
        BenchCommand::Pong(a) => b::latency::pong(a),
    }
}

/// An error and its causes, as `{:#}` prints them but without a cause its message already
/// holds (a typed error that shows its `source` in its own text would otherwise say it twice).
fn chain(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if out.contains(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            // RustDDS reports peers' loopback-only locators and multicast it was told not to use
            // as warnings and errors on every discovery round: ours say what matters (RUST_LOG
            // brings them back)
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "warn,rustdds=off,ros2_client=error".into()),
        )
        .init();
    let cli = Cli::parse();
    // The reporting commands behave as Unix tools in a pipe: `incise bag info … | head -1`
    // ends them quietly when the reader goes (Rust ignores SIGPIPE, and println! then panics
    // on the broken pipe). The nodes keep ignoring it: a socket's peer going away is an error
    // they handle, not a reason to die.
    if matches!(
        cli.command,
        Command::Scene { .. } | Command::Bag { .. } | Command::Sim(_) | Command::Volume { .. }
    ) {
        // SAFETY: restoring a signal's default disposition; no handler runs.
        unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
    }
    // One core, and the same arithmetic order every run (replay compares bit for bit).
    faer::set_global_parallelism(faer::Par::Seq);
    let result = match cli.command {
        Command::Scene {
            command: SceneCommand::Info(a),
        } => commands::info(a),
        Command::Sim(a) => commands::sim(a),
        Command::Volume {
            command: VolumeCommand::Import(a),
        } => volume::import(a),
        Command::Bench { command } => bench(command),
        Command::Render(a) => render::render(a),
        Command::Run(a) => run::run(a, &validate_node),
        Command::Record(a) => record::record(a),
        Command::View(a) => view::view(a),
        Command::Bag { command } => bag::bag(command),
        Command::Replay(a) => replay::replay(a),
        Command::Devsim(a) => devsim::devsim(a),
        Command::Haptic(a) => haptic::haptic(a),
        Command::Fem(a) => fem::fem(a),
        Command::Bridge(a) => bridge::bridge(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", chain(&e));
            ExitCode::FAILURE
        }
    }
}
