//! `incise fem`: the fem node ([`incise_fem::node::FemNode`]) and what of its configuration a
//! recording keeps ([`FemSetup`]); `--collision`'s parser.

use anyhow::{Context, Result};
use clap::Args;
use incise_gpu::collision::CollisionChoice;
use incise_haptic::rt::Ticker;
use incise_launch::{install_stop_handler, until};
use incise_msgs::bus::Bus;

/// `--collision`'s parser (the choices listed in --help).
pub fn collision_parser() -> impl clap::builder::TypedValueParser<Value = CollisionChoice> {
    use clap::builder::TypedValueParser;
    clap::builder::PossibleValuesParser::new(CollisionChoice::ALL.map(|c| c.name())).map(|s| {
        s.parse::<CollisionChoice>()
            .expect("one of the possible values")
    })
}

#[derive(Args, Clone)]
pub struct FemArgs {
    #[arg(default_value = crate::commands::DEFAULT_SCENE)]
    pub scene: String,
    #[arg(long, value_parser = incise_launch::flags::seconds, allow_hyphen_values = true)]
    pub duration: Option<f64>,
    /// Override the scene's time step (s); the node steps at 1/dt in real time.
    #[arg(long, value_parser = incise_launch::flags::above(0.0, 1.0, "s"), allow_hyphen_values = true)]
    pub dt: Option<f64>,
    /// Step as fast as possible instead of in real time (load for benchmarks).
    #[arg(long)]
    pub free_run: bool,
    /// Publish the deformed surface (`incise/sim/surface`) at this rate, Hz (0: never).
    #[arg(long, default_value_t = 30.0, value_parser = incise_launch::flags::within(0.0, 1000.0, "Hz"), allow_hyphen_values = true)]
    pub surface_hz: f64,
    /// Collision between cut parts and folds, and on which path.
    #[arg(long, value_parser = collision_parser(), default_value_t = CollisionChoice::Scene)]
    pub collision: CollisionChoice,
    /// Override the scene's `[cutting] mode`: `separate` or `remove`.
    #[arg(long)]
    pub cut_mode: Option<incise_fem::cut::CutMode>,
    /// Inject a fault (a drill): KIND@STEP[xTRIES], KIND nan-contact, solver-stall or dt100, at
    /// the fem's step STEP, in its first TRIES tries (default 1). Repeatable. Recorded with the
    /// session, so lockstep replay injects it too.
    #[arg(long = "fault", value_name = "KIND@STEP[xTRIES]")]
    pub faults: Vec<incise_fem::recover::Fault>,
    /// Keep each vertex near a blade on the side it came from, so that a thin blade squeezed
    /// between the lips of its cut holds them apart (off: each is pushed out of the blade's
    /// nearest face, through a thin blade past its mid-plane). Opt-in for now (see README).
    #[arg(long)]
    pub keep_sides: bool,
    /// Keep a checkpoint of the tissue in this file, and resume from it at start if it holds
    /// this configuration's tissue (`incise run` gives each restarting fem one).
    #[arg(long, value_name = "FILE")]
    pub checkpoint: Option<std::path::PathBuf>,
    /// With --checkpoint: write it within 50 ms of a step that cuts and at least this often (s).
    #[arg(long, default_value_t = 1.0, value_parser = incise_launch::flags::within(0.01, 3600.0, "s"), allow_hyphen_values = true)]
    pub checkpoint_every: f64,
    /// Run on these CPUs only (`1`, `1-3`, `0,2-3`): off the haptic loop's core (`incise haptic
    /// --cpu N`). `incise run` gives the fem every other CPU when its haptic node is pinned.
    /// Refused → a warning, any CPU.
    #[arg(long, value_name = "LIST", value_parser = cpus_parser)]
    pub cpus: Option<Cpus>,
}

/// `--cpus`' value: the CPUs, sorted.
#[derive(Clone, Debug, PartialEq)]
pub struct Cpus(pub Vec<usize>);

fn cpus_parser(s: &str) -> Result<Cpus, String> {
    incise_haptic::rt::parse_cpu_list(s).map(Cpus)
}

/// What of the fem node's configuration decides its results: a recording keeps it (metadata
/// `fem_config`) and lockstep replay builds the tissue from it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FemSetup {
    /// Scene file or built-in name.
    pub scene: String,
    /// The time step, s, if not the scene's.
    pub dt: Option<f64>,
    pub collision: CollisionChoice,
    /// The cutting mode, if not the scene's. A recording made before cutting had modes has no
    /// such key: it cut by removal, and is replayed so.
    #[serde(default = "removal_before_modes")]
    pub cut_mode: Option<incise_fem::cut::CutMode>,
    /// Faults injected on purpose (none in a recording made before there were any).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub faults: Vec<incise_fem::recover::Fault>,
    /// Vertices near a blade keep their side (`Tissue::track_sides`); a recording made before
    /// they could has no such key, and replays with the plain nearest face.
    #[serde(default)]
    pub keep_sides: bool,
}

/// The cutting mode of a recording whose configuration predates `[cutting] mode`.
pub fn removal_before_modes() -> Option<incise_fem::cut::CutMode> {
    Some(incise_fem::cut::CutMode::Remove)
}

impl FemSetup {
    pub fn of(a: &FemArgs) -> Self {
        Self {
            scene: a.scene.clone(),
            dt: a.dt,
            collision: a.collision,
            cut_mode: a.cut_mode,
            faults: a.faults.clone(),
            keep_sides: a.keep_sides,
        }
    }

    /// The scene and its tissue with the collision between parts set up; that collision's
    /// path, if on (the fem node and lockstep replay build the same tissue here).
    pub fn build(
        &self,
    ) -> Result<(
        incise_fem::Scene,
        incise_fem::tissue::Tissue,
        Option<String>,
    )> {
        let scene = fem_scene(self)?;
        let mut tissue = scene.tissue(&mut |_, _| {})?;
        // a fem node (and its lockstep replay) may start with a device already in the body
        tissue.guard_entry();
        tissue.faults = self.faults.clone();
        tissue.track_sides = self.keep_sides;
        let path = incise_gpu::collision::apply(&mut tissue, &scene, self.collision)
            .with_context(|| format!("--collision {}", self.collision))?;
        Ok((scene, tissue, path))
    }
}

#[derive(clap::Parser)]
struct FemCmd {
    #[command(flatten)]
    args: FemArgs,
}

/// A fem node's command line (after `incise fem`) as its arguments.
pub fn fem_args_of(argv: &[String]) -> Result<FemArgs> {
    use clap::Parser;
    FemCmd::try_parse_from(std::iter::once("fem").chain(argv.iter().map(String::as_str)))
        .map(|c| c.args)
        .map_err(|e| anyhow::anyhow!("fem {argv:?}: {e}"))
}

/// The fem node's scene: loaded, with `--dt` applied (also what lockstep replay rebuilds).
pub fn fem_scene(a: &FemSetup) -> Result<incise_fem::Scene> {
    let mut scene = incise_fem::scene::open(&a.scene, None)?;
    if let Some(dt) = a.dt {
        anyhow::ensure!(
            dt.is_finite() && dt > 0.0 && dt <= 0.1,
            "--dt {dt}: expected a step in (0, 0.1] s"
        );
        scene.solver.dt = dt;
    }
    if let Some(m) = a.cut_mode {
        scene.set_cut_mode(m)?;
    }
    Ok(scene)
}

/// `incise fem`: the fem node ([`incise_fem::node::FemNode`]) paced to real time (a step every
/// dt), or free-running.
pub fn fem(a: FemArgs) -> Result<()> {
    install_stop_handler();
    // first, so that every thread the node starts inherits it
    if let Some(Cpus(cpus)) = &a.cpus {
        match incise_haptic::rt::pin(cpus) {
            Ok(()) => eprintln!("incise fem: on CPUs {}", incise_haptic::rt::cpu_list(cpus)),
            Err(w) => tracing::warn!("--cpus: {w}"),
        }
    }
    let setup = FemSetup::of(&a);
    let (scene, mut tissue, collision) = setup.build()?;
    if let Some(path) = collision {
        eprintln!("incise fem: collision between parts on {path}");
    }
    let checkpoint = match &a.checkpoint {
        None => None,
        Some(path) => {
            let fingerprint = serde_json::to_string(&setup)?;
            tissue = resume(&setup, tissue, path, &fingerprint)?;
            Some(incise_fem::node::CheckpointConfig {
                path: path.clone(),
                setup: fingerprint,
                every_s: a.checkpoint_every,
            })
        }
    };
    let bus = Bus::new("incise-fem")?;
    let cfg = incise_fem::node::FemNodeConfig {
        surface_hz: a.surface_hz,
        checkpoint,
    };
    let mut node = incise_fem::node::FemNode::new(tissue, scene.volume.labels.clone(), &bus, &cfg)?;
    let mut ticker = Ticker::new(node.dt_ns(), 0);
    let done = until(a.duration);
    while !done() {
        if !a.free_run {
            ticker.wait();
        }
        node.step()?;
    }
    Ok(())
}

/// The tissue resumed from the checkpoint at `path` if there is one of this configuration
/// (`fingerprint`); otherwise, and when it cannot be used (said on stderr: a node that is
/// restarted must come back, from rest if need be), the fresh tissue.
fn resume(
    setup: &FemSetup,
    mut tissue: incise_fem::tissue::Tissue,
    path: &std::path::Path,
    fingerprint: &str,
) -> Result<incise_fem::tissue::Tissue> {
    let c = match incise_fem::checkpoint::read(path) {
        Ok(Some(c)) => c,
        Ok(None) => return Ok(tissue),
        Err(e) => {
            eprintln!("incise fem: {e}: starting from the scene's rest state");
            return Ok(tissue);
        }
    };
    if c.setup != fingerprint {
        eprintln!(
            "incise fem: checkpoint {}: it is of another configuration ({}): starting from the scene's rest state",
            path.display(),
            c.setup
        );
        return Ok(tissue);
    }
    let t = std::time::Instant::now();
    match tissue.resume(&c, path) {
        Ok(()) => {
            eprintln!(
                "incise fem: resumed from checkpoint {} at step {} ({} cuts replayed, {} faces severed, {} voxels removed) in {:.0} ms",
                path.display(),
                c.steps,
                c.cuts.len(),
                tissue.severed_faces,
                tissue.removed_voxels,
                t.elapsed().as_secs_f64() * 1e3
            );
            Ok(tissue)
        }
        Err(e) => {
            eprintln!("incise fem: {e}: starting from the scene's rest state");
            Ok(setup.build()?.1)
        }
    }
}
