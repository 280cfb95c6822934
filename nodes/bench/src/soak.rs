//! `incise bench soak`: the fem for a long session (default 10 minutes) with a scripted hand that
//! presses, cuts, pulls out and presses beside the cut (squeezing its lips) in a loop: does it
//! stay up, flat in memory and in rate, finite, its surface closed? Minute by minute: the step
//! rate, the resident memory, what the transactional step recovered.
//!
//! The hand's cycle over the body's box (lo, hi), 14 s: the benchmark's scripted cut for 8 s
//! (down over the centre at 2 cm/s to 30 % of the height, then back and forth along x), out
//! along z to above the body in 2 s (pulling the lips it holds), then 4 s pressing 40 % of the
//! way down at 6 mm beside the cut line (squeezing the cut shut), and up again. Every cycle
//! re-cuts the same sheet: after the first, little is new to sever, so a falling rate is the
//! code's, not the cut's.

use anyhow::Result;
use clap::Args;
use incise_fem::tool::Pose;
use nalgebra::Vector3;
use std::time::Instant;

#[derive(Args)]
pub struct BenchSoakArgs {
    #[arg(long, default_value = "brain")]
    pub scene: String,
    /// Wall-clock length of the soak, s.
    #[arg(long, default_value_t = 600.0)]
    pub duration: f64,
    /// Check the surface is closed every this many steps.
    #[arg(long, default_value_t = 100)]
    pub check_every: u64,
    /// Keep vertices on their side of the blade (`incise fem --keep-sides`).
    #[arg(long)]
    pub keep_sides: bool,
    #[arg(long)]
    pub json: bool,
}

const CYCLE: f64 = 14.0;

/// The hand's pose at session time t.
fn hand(lo: Vector3<f64>, hi: Vector3<f64>, margin: f64, t: f64) -> Pose {
    let tc = t % CYCLE;
    let c = (lo + hi) * 0.5;
    let top = hi.z + margin;
    if tc < 8.0 {
        return incise_devsim::scripted_cut(lo, hi, margin, tc);
    }
    if tc < 10.0 {
        // pull straight out from where the cut left it
        let from = incise_devsim::scripted_cut(lo, hi, margin, 8.0).position;
        let s = (tc - 8.0) / 2.0;
        return Pose::at(from + (Vector3::new(from.x, from.y, top) - from) * s);
    }
    // press beside the cut line, down and back up (a triangle in depth)
    let s = (tc - 10.0) / 4.0;
    let depth = 0.4 * (hi.z - lo.z) + margin;
    let z = top - depth * (1.0 - (2.0 * s - 1.0).abs());
    Pose::at(Vector3::new(c.x, c.y + 0.006, z))
}

#[derive(serde::Serialize)]
struct Minute {
    minute: usize,
    steps: u64,
    steps_per_s: f64,
    rss_mib: f64,
    severed_faces: usize,
    /// The body's size at the minute's end: a cut refines the cells it reaches, so a rate that
    /// falls while these grow is the body's, not a leak's.
    elements: usize,
    dofs: usize,
    recoveries: u64,
}

pub fn run(a: BenchSoakArgs) -> Result<()> {
    anyhow::ensure!(
        a.duration.is_finite() && a.duration >= 60.0 - 1e-9,
        "--duration {}: expected at least 60 s (the report compares minutes)",
        a.duration
    );
    let scene = crate::progress::open_scene(&a.scene, None)?;
    let mut tissue = scene.tissue(&mut |_, _| {})?;
    tissue.track_sides = a.keep_sides;
    let (lo, hi, _) = incise_devsim::body_box(&scene);
    let margin = tissue
        .tool()
        .ok_or_else(|| anyhow::anyhow!("--scene {}: the soak needs a scene with a tool", a.scene))?
        .repulsion
        .bound();
    let dt = tissue.sim.params.dt;
    let pid = std::process::id();
    let rss = || crate::stats::proc_status_mib(pid, "VmRSS").unwrap_or(f64::NAN);
    let t0 = Instant::now();
    let mut minutes: Vec<Minute> = Vec::new();
    let (mut steps, mut in_minute, mut non_finite, mut open_surfaces) = (0u64, 0u64, 0u64, 0u64);
    let mut first_open: Option<String> = None;
    // why steps needed a recovery: the reason's kind (its words before any number) → count
    let mut reasons: std::collections::BTreeMap<String, u64> = Default::default();
    let mut minute_start = Instant::now();
    while t0.elapsed().as_secs_f64() < a.duration {
        steps += 1;
        in_minute += 1;
        let pose = hand(lo, hi, margin, steps as f64 * dt);
        tissue.step(pose)?;
        if let Some(r) = &tissue.recovered {
            let kind: String = r
                .reason
                .split_whitespace()
                .filter(|w| !w.chars().any(|c| c.is_ascii_digit()))
                .take(6)
                .collect::<Vec<_>>()
                .join(" ");
            *reasons
                .entry(format!("{kind} → {:?}", r.action))
                .or_default() += 1;
        }
        let finite = tissue
            .sim
            .x
            .iter()
            .chain(&tissue.sim.v)
            .all(|p| p.iter().all(|c| c.is_finite()))
            && tissue.model().wrench.iter().all(|c| c.is_finite());
        if !finite {
            non_finite += 1;
        }
        if steps.is_multiple_of(a.check_every) {
            if let Err(e) = tissue.surface.check_closed_manifold() {
                open_surfaces += 1;
                first_open.get_or_insert(format!("step {steps}: {e}"));
            }
        }
        let el = minute_start.elapsed().as_secs_f64();
        if el >= 60.0 {
            minutes.push(Minute {
                minute: minutes.len() + 1,
                steps: in_minute,
                steps_per_s: in_minute as f64 / el,
                rss_mib: rss(),
                severed_faces: tissue.severed_faces,
                elements: tissue.sim.grid.elements.len(),
                dofs: tissue.sim.dofs(),
                recoveries: tissue.recoveries.total(),
            });
            if !a.json {
                let m = minutes.last().unwrap();
                eprintln!(
                    "minute {}: {:.1} steps/s, RSS {:.1} MiB, {} faces severed, {} elements, {} dofs, {} recoveries",
                    m.minute, m.steps_per_s, m.rss_mib, m.severed_faces, m.elements, m.dofs, m.recoveries
                );
            }
            in_minute = 0;
            minute_start = Instant::now();
        }
    }
    let (first, last) = (&minutes[0], minutes.last().unwrap());
    let rate_ratio = last.steps_per_s / first.steps_per_s;
    let rss_growth = last.rss_mib / first.rss_mib - 1.0;
    let pass = rate_ratio >= 0.9 && rss_growth < 0.05 && non_finite == 0 && open_surfaces == 0;
    let report = serde_json::json!({
        "machine": crate::stats::machine(),
        "scene": a.scene,
        "duration_s": t0.elapsed().as_secs_f64(),
        "steps": steps,
        "cycle_s": CYCLE,
        "minutes": minutes,
        "rate_last_over_first": rate_ratio,
        "rss_growth": rss_growth,
        "non_finite_steps": non_finite,
        "surface_checks_failed": open_surfaces,
        "first_open_surface": first_open,
        "recoveries": tissue.recoveries,
        "recovery_reasons": reasons,
        "targets": { "rate_last_over_first": ">= 0.9", "rss_growth": "< 0.05", "non_finite_steps": 0, "surface_checks_failed": 0 },
        "pass": pass,
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "soak {} for {:.0} s: {steps} steps; rate last/first minute {:.3} (≥ 0.9), RSS growth {:+.2} % (< 5 %), {non_finite} non-finite steps, {open_surfaces} surface checks failed, recoveries: {}: {}",
            a.scene,
            t0.elapsed().as_secs_f64(),
            rate_ratio,
            rss_growth * 100.0,
            tissue.recoveries,
            if pass { "PASS" } else { "FAIL" }
        );
    }
    anyhow::ensure!(pass, "the soak missed a target (see the report)");
    Ok(())
}
