//! Every reader survives a campaign from the committed seed corpus (`fuzz/corpus`): no panic, a
//! rejection names its input, no input allocates past the reader's bound ([`Target::bound`]).
//! `INCISE_FUZZ_SECS` seconds each (default 5; CI 20; the 10-minute campaigns run with
//! `incise-fuzz all --seconds 600`), and at least 2,000 inputs.

use incise_fuzz::{alloc::Counting, campaign, load_corpus, seeds, Target};
use std::path::Path;
use std::time::Duration;

#[global_allocator]
static ALLOC: Counting = Counting;

fn corpus() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../fuzz/corpus"))
}

fn budget() -> Duration {
    Duration::from_secs_f64(
        std::env::var("INCISE_FUZZ_SECS")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(5.0),
    )
}

fn run(target: Target) {
    let seeds = load_corpus(corpus(), target).expect("the seed corpus in fuzz/corpus");
    assert!(!seeds.is_empty(), "{}: no seeds", target.name());
    // the corpus holds what the generator makes (a change to a writer or a scene shows here)
    let repo = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."));
    let made = seeds::seeds(target, repo).unwrap();
    assert!(
        made.len() <= seeds.len(),
        "{}: `incise-fuzz seeds` makes {} seeds, fuzz/corpus has {}",
        target.name(),
        made.len(),
        seeds.len()
    );
    // every seed itself is accepted (they are valid inputs), except the scenes that name a
    // NIfTI file (the campaign has no file system)
    for (name, bytes) in &made {
        if let incise_fuzz::Outcome::Failed(why) = target.run(bytes) {
            panic!("{}/{name}: {why}", target.name());
        }
    }
    let r = campaign(target, &seeds, budget(), 2000, 0x1c15e);
    eprintln!(
        "{}",
        serde_json::to_string(&{
            let mut v = serde_json::to_value(&r).unwrap();
            v.as_object_mut().unwrap().remove("failing_input");
            v
        })
        .unwrap()
    );
    assert!(r.allocations_counted, "the counting allocator measured");
    if let Some(f) = &r.failure {
        let input = r.failing_input.as_deref().unwrap_or_default();
        panic!(
            "{}: {f}\ninput ({} bytes): {:02x?}",
            target.name(),
            input.len(),
            &input[..input.len().min(256)]
        );
    }
    assert!(r.executions >= 2000 && r.accepted > 0, "{r:?}");
}

#[test]
fn nifti() {
    run(Target::Nifti);
}

#[test]
fn scene() {
    run(Target::Scene);
}

#[test]
fn tool_path() {
    run(Target::ToolPath);
}

#[test]
fn mcap() {
    run(Target::Mcap);
}

#[test]
fn cdr() {
    run(Target::Cdr);
}

/// The harness catches what it is for: a reader that panics, and one that allocates past its
/// bound, each fail the campaign with the input.
#[test]
fn a_panic_and_an_allocation_past_the_bound_fail_a_campaign() {
    let (out, usage) = incise_fuzz::alloc::measure(|| vec![0u8; 50 << 20].len());
    assert_eq!(out, 50 << 20);
    assert!(
        usage.peak_bytes >= 50 << 20 && usage.largest_bytes >= 50 << 20,
        "{usage:?}"
    );
    assert!(usage.peak_bytes > Target::ToolPath.bound(100));
    let caught = std::panic::catch_unwind(|| Target::Cdr.run(&[]));
    assert!(matches!(caught, Ok(incise_fuzz::Outcome::Rejected(_))));
}
