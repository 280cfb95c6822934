//! `incise-fuzz`: a fuzz campaign over one reader or all, from the seed corpus, with a report.
//!
//! ```text
//! cargo run --release -p incise-fuzz -- all --seconds 600        # the 10-minute campaigns
//! cargo run --release -p incise-fuzz -- seeds -c fuzz/corpus     # (re)write the seed corpus
//! ```

use anyhow::{bail, Context, Result};
use clap::Parser;
use incise_fuzz::{alloc::Counting, campaign, load_corpus, seeds, Target, TARGETS};
use std::path::PathBuf;
use std::time::Duration;

#[global_allocator]
static ALLOC: Counting = Counting;

#[derive(Parser)]
#[command(about = "Fuzz incise's readers (NIfTI, scene TOML, tool path, MCAP, CDR)")]
struct Args {
    /// `all`, `seeds`, or one target: nifti, scene, tool_path, mcap, cdr.
    what: String,
    /// Seconds per target.
    #[arg(long, default_value_t = 60.0, value_parser = incise_launch_free_seconds)]
    seconds: f64,
    /// The seed corpus (one folder per target); with `seeds`, where to write it.
    #[arg(short, long, default_value = "fuzz/corpus")]
    corpus: PathBuf,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Where a failing input is written.
    #[arg(long, default_value = "fuzz/failures")]
    failures: PathBuf,
}

fn incise_launch_free_seconds(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && (0.0..=1e6).contains(&v) => Ok(v),
        _ => Err(format!("`{s}`: expected 0 to 1000000 s")),
    }
}

fn main() -> Result<()> {
    let a = Args::parse();
    let repo = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    if a.what == "seeds" {
        for t in TARGETS {
            let dir = a.corpus.join(t.name());
            std::fs::create_dir_all(&dir).with_context(|| dir.display().to_string())?;
            for (name, bytes) in seeds::seeds(t, &repo)? {
                std::fs::write(dir.join(&name), bytes)?;
            }
            eprintln!("{}: seeds written", dir.display());
        }
        return Ok(());
    }
    let targets: Vec<Target> = if a.what == "all" {
        TARGETS.to_vec()
    } else {
        match TARGETS.iter().find(|t| t.name() == a.what) {
            Some(t) => vec![*t],
            None => bail!(
                "`{}`: expected all, seeds, or one of nifti, scene, tool_path, mcap, cdr",
                a.what
            ),
        }
    };
    let mut failed = false;
    for t in targets {
        let corpus = load_corpus(&a.corpus, t)
            .with_context(|| format!("{}: the seed corpus", a.corpus.join(t.name()).display()))?;
        anyhow::ensure!(!corpus.is_empty(), "{}: no seeds", t.name());
        let r = campaign(t, &corpus, Duration::from_secs_f64(a.seconds), 0, a.seed);
        let mut shown = serde_json::to_value(&r)?;
        shown.as_object_mut().unwrap().remove("failing_input");
        println!("{shown}");
        if let Some(input) = &r.failing_input {
            std::fs::create_dir_all(&a.failures)?;
            let p = a.failures.join(format!("{}-{}", t.name(), a.seed));
            std::fs::write(&p, input)?;
            eprintln!(
                "{}: {} — input written to {}",
                t.name(),
                r.failure.as_deref().unwrap_or(""),
                p.display()
            );
            failed = true;
        }
    }
    if failed {
        bail!("a reader failed its campaign");
    }
    Ok(())
}
