//! `incise bench soak`: the fem for a long session (default 10 minutes) with a scripted hand that
//! presses, cuts, pulls out and presses beside the cut (squeezing its lips) in a loop: does it
//! stay up, flat in memory and in rate, finite, its surface closed? Minute by minute: the step
//! rate, the resident memory, what the transactional step recovered. The rate judged flat is
//! the soak's over a reference's measured beside it (a second body held pressed, stepped once
//! every ten soak steps): on a shared VM the plain rate follows the neighbours' load, ±25 %
//! within a run here whether or not the hypervisor counts it as stolen time (each minute says).
//!
//! The hand's cycle over the body's box ([`Hand`], 16 s on the brain): two plunges of the
//! blade, edge first at 2 cm/s down to 30 % of the body's height and straight back out, a
//! blade's length apart along it (one slit, twice the blade long), then 4 s pressing the
//! blade's back into the body 6 mm beside the slit (squeezing the lip) and up again. Every
//! cycle re-cuts the same slit: after the first, little is new to sever, so a falling rate is
//! the code's, not the cut's. (The devsim's scripted cut, which after its plunge pushes the
//! blade face first along its thin axis, is no loop to repeat: each pass severs a shelf under
//! the tissue it plows, a little elsewhere each time, and the slivers between them part into
//! fragments the next pass shreds: on the brain, 55 parts and 2,000 → 14,000 faces severed in
//! four minutes.)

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
    /// Drop the parts a cut frees with at most this many voxels (`[cutting]
    /// min_fragment_voxels`; default: the scene's).
    #[arg(long)]
    pub min_fragment_voxels: Option<u32>,
    /// Stop after this many steps (deterministic: the hand moves with the step count) instead
    /// of at `--duration`.
    #[arg(long)]
    pub steps: Option<u64>,
    /// Print a line to stderr at every step that severs faces, changes the parts or needs a
    /// recovery, and every 500 steps (step, phase of the hand, kinetic energy, …).
    #[arg(long)]
    pub trace: bool,
    #[arg(long)]
    pub json: bool,
}

/// One reference step after this many soak steps.
const REFERENCE_EVERY: u64 = 10;

/// The hand's speed in the body, m/s (the benchmark's scripted cut's).
const SPEED: f64 = 0.02;
/// The press beside the cut: down and up, s.
const PRESS_S: f64 = 4.0;

/// The hand's loop over the body's box (lo, hi): two plunges of the blade, edge first, to 30 %
/// of the body's height at [`SPEED`] and back out (the second a blade's length, `reach_y`,
/// along the blade from the first: one slit twice the blade's length), then the press beside
/// the slit with the blade's back.
struct Hand {
    lo: Vector3<f64>,
    hi: Vector3<f64>,
    /// Start and end of each plunge above the body's top.
    top: f64,
    bottom: f64,
    reach_y: f64,
    /// How far below the body's top the tool origin goes in the press.
    press: f64,
}

impl Hand {
    /// One plunge: down and back out, s.
    fn plunge_s(&self) -> f64 {
        2.0 * (self.top - self.bottom) / SPEED
    }

    fn cycle_s(&self) -> f64 {
        2.0 * self.plunge_s() + PRESS_S
    }

    /// What the hand is doing at session time t (for `--trace`).
    fn phase(&self, t: f64) -> &'static str {
        let tc = t % self.cycle_s();
        let plunge = self.plunge_s();
        if tc < 2.0 * plunge {
            let (k, s) = ((tc / plunge) as usize, tc % plunge);
            return match (k, s < plunge / 2.0) {
                (0, true) => "plunge 1 down",
                (0, false) => "plunge 1 out",
                (_, true) => "plunge 2 down",
                (_, false) => "plunge 2 out",
            };
        }
        "press"
    }

    /// The hand's pose at session time t.
    fn pose(&self, t: f64) -> Pose {
        let tc = t % self.cycle_s();
        let c = (self.lo + self.hi) * 0.5;
        let plunge = self.plunge_s();
        if tc < 2.0 * plunge {
            // down edge first (it cuts), then straight back out along its own slit (the lips
            // close behind it)
            let (k, s) = ((tc / plunge) as usize, tc % plunge);
            let y = c.y + if k == 0 { -0.5 } else { 0.5 } * self.reach_y;
            let down = (self.top - self.bottom) * (1.0 - (2.0 * s / plunge - 1.0).abs());
            return Pose::at(Vector3::new(c.x, y, self.top - down));
        }
        // press beside the slit (6 mm across it, along the blade's thin axis x), down and back
        // up, the tool turned over about y: a scalpel's blunt back squeezes the lip, its origin
        // down to `press` below the body's top (a blade's back half its height into the body,
        // its edge still out: an edge pressed in would cut a second slit beside the first, and
        // the strip between them would be shredded a little more every cycle)
        let s = (tc - 2.0 * plunge) / PRESS_S;
        let depth = (self.top - self.hi.z + self.press) * (1.0 - (2.0 * s - 1.0).abs());
        Pose {
            position: Vector3::new(c.x + 0.006, c.y, self.top - depth),
            rotation: nalgebra::UnitQuaternion::from_axis_angle(
                &Vector3::y_axis(),
                std::f64::consts::PI,
            ),
        }
    }
}

#[derive(serde::Serialize)]
struct Minute {
    minute: usize,
    steps: u64,
    /// Soak steps per second of their own wall-clock time.
    steps_per_s: f64,
    /// Steps per second of the reference (a second tissue of the scene held pressed still,
    /// stepped once every [`REFERENCE_EVERY`] soak steps: the same work each step), and the
    /// soak's rate over it: the machine's speed, which on this shared VM moves by ±25 % within
    /// a run (with its steal time and without), divides out; what is left is the code's.
    reference_steps_per_s: f64,
    relative_rate: f64,
    rss_mib: f64,
    severed_faces: usize,
    /// The body's size at the minute's end: a cut refines the cells it reaches, so a rate that
    /// falls while these grow is the body's, not a leak's.
    elements: usize,
    dofs: usize,
    /// Connected parts of the body (a cut that frees a fragment adds one), and the voxels
    /// dropped as fragments so far (`--min-fragment-voxels`).
    parts: usize,
    dropped_voxels: u64,
    recoveries: u64,
    /// The machine's CPU time stolen by its hypervisor over the minute, share of all CPU time
    /// (/proc/stat): a rate that moves with it is the VM's, not the code's.
    steal: f64,
}

/// (steal, total) CPU ticks of the whole machine so far (/proc/stat's first line), if readable.
fn cpu_ticks() -> Option<(u64, u64)> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let line = stat.lines().next()?;
    let v: Vec<u64> = line
        .split_whitespace()
        .skip(1)
        .filter_map(|x| x.parse().ok())
        .collect();
    // user nice system idle iowait irq softirq steal …
    Some((*v.get(7)?, v.iter().take(8).sum()))
}

pub fn run(a: BenchSoakArgs) -> Result<()> {
    anyhow::ensure!(a.steps != Some(0), "--steps 0: expected at least one step");
    anyhow::ensure!(
        a.steps.is_some() || (a.duration.is_finite() && a.duration >= 60.0 - 1e-9),
        "--duration {}: expected at least 60 s (the report compares minutes)",
        a.duration
    );
    let scene = crate::progress::open_scene(&a.scene, None)?;
    let mut tissue = scene.tissue(&mut |_, _| {})?;
    tissue.track_sides = a.keep_sides;
    if let Some(n) = a.min_fragment_voxels {
        tissue.min_fragment_voxels = n;
    }
    let (lo, hi, _) = incise_devsim::body_box(&scene);
    let tool = tissue.tool().ok_or_else(|| {
        anyhow::anyhow!("--scene {}: the soak needs a scene with a tool", a.scene)
    })?;
    let margin = tool.repulsion.bound();
    // a box (a blade's plate): plunges a plate's length apart, its back pressed half its height
    // in; any other tool: one place, pressed 40 % of the body's height
    let (reach_y, press) = match tool.repulsion {
        incise_fem::tool::Shape::Box { half, .. } => (2.0 * half.y, 0.0),
        _ => (0.0, 0.4 * (hi.z - lo.z)),
    };
    let hand = Hand {
        lo,
        hi,
        top: hi.z + margin,
        bottom: hi.z - 0.3 * (hi.z - lo.z),
        reach_y,
        press,
    };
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
    let mut ticks_start = cpu_ticks();
    // the reference: the scene's body pressed by the blade's back to the press's full depth,
    // then held there (settled untimed first: the same work every step after)
    let mut reference = scene.tissue(&mut |_, _| {})?;
    reference.track_sides = tissue.track_sides;
    reference.min_fragment_voxels = tissue.min_fragment_voxels;
    let press_t = 2.0 * hand.plunge_s();
    let held = hand.pose(press_t + 0.5 * PRESS_S);
    for i in 0..(0.5 * PRESS_S / dt).ceil() as usize + 100 {
        reference.step(hand.pose((press_t + i as f64 * dt).min(press_t + 0.5 * PRESS_S)))?;
    }
    let (mut soak_s, mut ref_s, mut ref_steps) = (0.0f64, 0.0f64, 0u64);
    let (mut last_severed, mut last_parts) = (tissue.severed_faces, tissue.sim.grid.components());
    // whole minutes: the report compares the first with the last
    let want_minutes = (a.duration / 60.0).round().max(1.0) as usize;
    while match a.steps {
        Some(n) => steps < n,
        None => minutes.len() < want_minutes,
    } {
        steps += 1;
        in_minute += 1;
        let t = steps as f64 * dt;
        let pose = hand.pose(t);
        let clock = Instant::now();
        tissue.step(pose)?;
        soak_s += clock.elapsed().as_secs_f64();
        // the first step of each minute too: a minute (or a short `--steps` run) always has one
        if (in_minute - 1).is_multiple_of(REFERENCE_EVERY) {
            let clock = Instant::now();
            reference.step(held)?;
            ref_s += clock.elapsed().as_secs_f64();
            ref_steps += 1;
        }
        if a.trace {
            let parts = if tissue.severed_faces != last_severed || steps.is_multiple_of(500) {
                tissue.sim.grid.components()
            } else {
                last_parts
            };
            if tissue.severed_faces != last_severed
                || parts != last_parts
                || tissue.recovered.is_some()
                || steps.is_multiple_of(500)
            {
                eprintln!(
                    "step {steps} t {t:.3} s {}: z {:.4} m, +{} faces ({} severed), {parts} parts, {} dofs, kinetic {:.3e} J, fastest node {:.3} m/s, largest displacement {:.1} mm{}",
                    hand.phase(t),
                    pose.position.z,
                    tissue.severed_faces - last_severed,
                    tissue.severed_faces,
                    tissue.sim.dofs(),
                    tissue.kinetic_energy(),
                    tissue.sim.v.iter().map(|v| v.norm()).fold(0.0, f64::max),
                    tissue.sim.max_displacement() * 1e3,
                    tissue
                        .recovered
                        .as_ref()
                        .map_or(String::new(), |r| format!(", recovered: {} ({:?})", r.reason, r.action))
                );
            }
            (last_severed, last_parts) = (tissue.severed_faces, parts);
        }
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
        let ended = a.steps.is_some_and(|n| steps >= n);
        // a run by `--steps` shorter than a minute reports its one partial minute
        if el >= 60.0 || (ended && minutes.is_empty()) {
            minutes.push(Minute {
                minute: minutes.len() + 1,
                steps: in_minute,
                steps_per_s: in_minute as f64 / soak_s,
                reference_steps_per_s: ref_steps as f64 / ref_s,
                relative_rate: (in_minute as f64 / soak_s) * ref_s / ref_steps as f64,
                rss_mib: rss(),
                severed_faces: tissue.severed_faces,
                elements: tissue.sim.grid.elements.len(),
                dofs: tissue.sim.dofs(),
                parts: tissue.sim.grid.components(),
                dropped_voxels: tissue.dropped_voxels as u64,
                recoveries: tissue.recoveries.total(),
                steal: match (ticks_start, cpu_ticks()) {
                    (Some((s0, t0)), Some((s1, t1))) if t1 > t0 => {
                        (s1 - s0) as f64 / (t1 - t0) as f64
                    }
                    _ => f64::NAN,
                },
            });
            ticks_start = cpu_ticks();
            (soak_s, ref_s, ref_steps) = (0.0, 0.0, 0);
            if !a.json {
                let m = minutes.last().unwrap();
                eprintln!(
                    "minute {}: {:.1} steps/s ({:.3} of the reference's {:.1}), RSS {:.1} MiB, {} faces severed, {} elements, {} dofs, {} parts, {} voxels dropped, {} recoveries, {:.1} % of the CPU stolen",
                    m.minute, m.steps_per_s, m.relative_rate, m.reference_steps_per_s, m.rss_mib, m.severed_faces, m.elements, m.dofs, m.parts, m.dropped_voxels, m.recoveries, m.steal * 100.0
                );
            }
            in_minute = 0;
            minute_start = Instant::now();
        }
    }
    let (first, last) = (&minutes[0], minutes.last().unwrap());
    // the rate judged is the code's (the soak's over the reference's, measured side by side);
    // the plain one is reported beside it
    let relative_ratio = last.relative_rate / first.relative_rate;
    let rate_ratio = last.steps_per_s / first.steps_per_s;
    let rss_growth = last.rss_mib / first.rss_mib - 1.0;
    let pass = relative_ratio >= 0.9 && rss_growth < 0.05 && non_finite == 0 && open_surfaces == 0;
    let report = serde_json::json!({
        "machine": crate::stats::machine(),
        "scene": a.scene,
        "duration_s": t0.elapsed().as_secs_f64(),
        "steps": steps,
        "cycle_s": hand.cycle_s(),
        "minutes": minutes,
        "relative_rate_last_over_first": relative_ratio,
        "rate_last_over_first": rate_ratio,
        "rss_growth": rss_growth,
        "non_finite_steps": non_finite,
        "surface_checks_failed": open_surfaces,
        "first_open_surface": first_open,
        "recoveries": tissue.recoveries,
        "recovery_reasons": reasons,
        "targets": { "relative_rate_last_over_first": ">= 0.9", "rss_growth": "< 0.05", "non_finite_steps": 0, "surface_checks_failed": 0 },
        "pass": pass,
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "soak {} for {:.0} s: {steps} steps; rate last/first minute {:.3} over the reference's (≥ 0.9), {:.3} plain, RSS growth {:+.2} % (< 5 %), {non_finite} non-finite steps, {open_surfaces} surface checks failed, recoveries: {}: {}",
            a.scene,
            t0.elapsed().as_secs_f64(),
            relative_ratio,
            rate_ratio,
            rss_growth * 100.0,
            tissue.recoveries,
            if pass { "PASS" } else { "FAIL" }
        );
    }
    anyhow::ensure!(pass, "the soak missed a target (see the report)");
    Ok(())
}
