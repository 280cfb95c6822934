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
