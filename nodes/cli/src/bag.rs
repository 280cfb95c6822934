//! `incise bag info|repair`: any MCAP file's channels, counts and metadata, or its readable
//! part rewritten.

use anyhow::Result;
use clap::Subcommand;
use incise_recorder::read;
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum BagCommand {
    /// Channels, types, counts, rates and duration of a bag (any MCAP file).
    Info {
        file: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Rewrite the readable part of an unfinished or damaged bag as a complete one.
    Repair {
        input: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Add what viewers show to a bag recorded before the recorder wrote it: `/tf`, the surface,
    /// tool and contact markers, each tool's WrenchStamped (derived from its incise messages;
    /// those are copied unchanged, so it replays as before).
    Upgrade {
        input: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
        /// The scene whose tools are drawn (default: the bag's own, from its metadata).
        #[arg(long)]
        scene: Option<String>,
        /// Surface markers a second of session time; 0: none.
        #[arg(long, default_value_t = 1.0, value_parser = incise_launch::flags::within(0.0, 1000.0, "Hz"), allow_hyphen_values = true)]
        viz_surface_hz: f64,
    },
}

/// The scene a bag was recorded with: by the name or path its metadata gives (`incise.scene`),
/// else from the TOML text it kept (`incise.scene_toml`). `None`: it names none.
pub fn bag_scene(info: &read::BagContents) -> Option<Result<incise_fem::Scene>> {
    let meta = info.metadata.get("incise")?;
    let by_name = meta.get("scene").map(|s| incise_fem::Scene::load(s));
    match (by_name, meta.get("scene_toml")) {
        (Some(Ok(s)), _) => Some(Ok(s)),
        (_, Some(text)) => Some(
            incise_fem::Scene::parse(
                text,
                std::path::Path::new(&info.path),
                std::path::Path::new("."),
            )
            .map_err(|e| anyhow::anyhow!("{}: its scene (metadata `scene_toml`): {e}", info.path)),
        ),
        (Some(Err(e)), None) => Some(Err(anyhow::anyhow!("{}: its scene: {e}", info.path))),
        (None, None) => None,
    }
}

pub fn bag(c: BagCommand) -> Result<()> {
    match c {
        BagCommand::Info { file, json } => {
            let info = read::info(&file)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&info)?);
                return Ok(());
            }
            println!(
                "{}: profile `{}`, {} messages over {:.3} s{}",
                info.path,
                info.profile,
                info.messages,
                info.duration_s,
                match (info.damaged.is_empty() && info.orphaned == 0, info.complete) {
                    (true, true) => String::new(),
                    (whole, _) => format!(
                        " — {}{} (`incise bag repair` rewrites what can be read)",
                        if whole {
                            "unfinished (no summary)"
                        } else {
                            "damaged"
                        },
                        info.lost().map(|l| format!(", {l}")).unwrap_or_default()
                    ),
                }
            );
            println!(
                "{:<28} {:<36} {:>9} {:>10}",
                "topic", "type", "count", "rate Hz"
            );
            for c in &info.channels {
                println!(
                    "{:<28} {:<36} {:>9} {:>10.1}",
                    c.topic, c.schema, c.count, c.rate_hz
                );
            }
            for (name, kv) in &info.metadata {
                let keys: Vec<&str> = kv.keys().map(|k| k.as_str()).collect();
                println!("metadata `{name}`: {}", keys.join(", "));
            }
            Ok(())
        }
        BagCommand::Upgrade {
            input,
            output,
            scene,
            viz_surface_hz,
        } => {
            let header = read::info(&input)?;
            let scene = match scene {
                Some(s) => Some(incise_fem::scene::open(&s, None)?),
                None => bag_scene(&header).transpose()?,
            };
            let tools = scene
                .map(|s| s.tools.iter().map(|t| (t.id, t.viz_shapes())).collect())
                .unwrap_or_default();
            let viz = incise_recorder::viz::VizConfig {
                tools,
                surface_hz: viz_surface_hz,
                ..Default::default()
            };
            let r = read::upgrade(&input, &output, &header, viz)?;
            eprintln!(
                "{}: {} messages copied to {} with the viewers' channels (/tf, markers, WrenchStamped){}",
                input.display(),
                r.messages,
                output.display(),
                r.lost()
                    .map(|e| format!(" — not copied, {e}"))
                    .unwrap_or_default()
            );
            Ok(())
        }
        BagCommand::Repair { input, output } => {
            let r = read::repair(&input, &output)?;
            eprintln!(
                "{}: {} messages on {} channels rewritten to {}{}",
                input.display(),
                r.messages,
                r.channels.len(),
                output.display(),
                r.lost()
                    .map(|e| format!(" — not rewritten, {e}"))
                    .unwrap_or_default()
            );
            Ok(())
        }
    }
}
