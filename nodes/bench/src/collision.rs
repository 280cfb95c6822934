//! `incise bench collision`: the collision between cut parts, the GPU and CPU paths timed side
//! by side on the same surfaces after cuts.

use crate::stats::{machine, Series};
use anyhow::{bail, Context, Result};
use clap::Args;
use incise_fem::tissue::PartCollision;
use incise_gpu::collision::{apply, CollisionChoice};
use std::time::Instant;

#[derive(Args)]
pub struct BenchCollisionArgs {
    /// Built-in scene name or scene TOML (its [tool] cuts along the scripted path first; a scene
    /// without one needs [[cut]]s).
    #[arg(long, default_value = "breast")]
    pub scene: String,
    /// Steps of the scripted cut (or of the free run) before timing; they go on while timing.
    #[arg(long, default_value_t = 300)]
    pub cut_steps: u64,
    /// Steps timed: each runs both paths on the same surface.
    #[arg(long, default_value_t = 200)]
    pub steps: u64,
    #[arg(long)]
    pub json: bool,
}

/// `incise bench collision`.
pub fn bench(a: BenchCollisionArgs) -> Result<()> {
    use incise_devsim::scripted_cut;
    let scene = incise_fem::scene::open(&a.scene, None)?;
    if scene.tool().is_none() && scene.cuts.is_empty() {
        bail!(
            "{}: no [tool] to cut with and no [[cut]]: there are no parts to collide",
            scene.source.display()
        );
    }
    if a.steps == 0 {
        bail!("--steps 0: nothing to time");
    }
    let gpu =
        incise_gpu::Gpu::new().context("bench collision compares the GPU path with the CPU's")?;
    let mut tissue = scene.tissue(&mut |_, _| {})?;
    // the response runs on the CPU path; both paths then detect on the same surface
    apply(&mut tissue, &scene, CollisionChoice::Cpu)?;
    let params = tissue.part_collision.as_ref().unwrap().params;
    let mut on_gpu = PartCollision::new(params, Box::new(incise_gpu::GpuLdi::new(gpu.clone())));
    let (lo, hi, _) = incise_devsim::body_box(&scene);
    // a scene without a tool is cut by its [[cut]]s and runs with nothing in the way
    let margin = tissue.tool().map(|t| t.repulsion.bound());
    let dt = tissue.sim.params.dt;
    let (mut cpu_t, mut gpu_t) = (Series::new(), Series::new());
    let mut worst_volume_diff: f64 = 0.0;
    let (mut pairs_differ, mut with_contacts) = (0u64, 0u64);
    let mut triangles = 0usize;
    let mut crossings: Vec<u64> = Vec::new();
    for i in 0..a.cut_steps + a.steps {
        let pose = match margin {
            Some(m) => scripted_cut(lo, hi, m, (i + 1) as f64 * dt),
            None => incise_fem::tool::Pose::at(nalgebra::Vector3::repeat(1e9)),
        };
        tissue.step(pose)?;
        if i < a.cut_steps {
            continue;
        }
        let cpu = tissue.part_collision.as_mut().unwrap();
        if i == a.cut_steps {
            // first use: shader compilation and buffer allocation are not a step's cost
            on_gpu.detect(&tissue.surface)?;
        }
        let t0 = Instant::now();
        cpu.detect(&tissue.surface)?;
        let t1 = Instant::now();
        on_gpu.detect(&tissue.surface)?;
        let t2 = Instant::now();
        cpu_t.record((t1 - t0).as_secs_f64());
        gpu_t.record((t2 - t1).as_secs_f64());
        crossings.push(cpu.found.fragments);
        triangles = tissue.surface.triangle_count();
        let pairs = |p: &PartCollision| p.contacts.iter().map(|c| c.parts).collect::<Vec<_>>();
        if pairs(cpu) != pairs(&on_gpu) {
            pairs_differ += 1;
        }
        if !cpu.contacts.is_empty() {
            with_contacts += 1;
        }
        let (vc, vg) = (cpu.volume(), on_gpu.volume());
        if vc > 0.0 {
            worst_volume_diff = worst_volume_diff.max((vc - vg).abs() / vc);
        }
    }
    let (c, g) = (cpu_t.timing(), gpu_t.timing());
    crossings.sort_unstable();
    let report = serde_json::json!({
        "scene": scene.source.display().to_string(),
        "machine": machine(),
        "adapter": gpu.name,
        "removed_voxels": tissue.removed_voxels,
        "triangles": triangles,
        "pixel_m": params.pixel,
        "crossings_per_step_median": crossings[crossings.len() / 2],
        "steps": a.steps,
        "steps_with_contacts": with_contacts,
        "steps_where_pairs_differ": pairs_differ,
        "worst_relative_volume_difference": worst_volume_diff,
        "cpu": c,
        "gpu": g,
        "gpu_over_cpu_median": g.median_ms / c.median_ms,
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "collision between parts on {} after {} cut steps ({} voxels removed, {} triangles, pixel {} mm, ~{} crossings a step), {} steps timed, {}",
        report["scene"].as_str().unwrap_or(""),
        a.cut_steps,
        tissue.removed_voxels,
        triangles,
        params.pixel * 1e3,
        report["crossings_per_step_median"],
        a.steps,
        report["machine"].as_str().unwrap_or("")
    );
    println!(
        "{:<48} {:>9} {:>9} {:>9} {:>9}",
        "path", "median", "p90", "p99", "max"
    );
    for (name, t) in [
        ("cpu (f64, one core)".to_string(), c),
        (format!("gpu: {}", gpu.name), g),
    ] {
        println!(
            "{:<48} {:>6.3} ms {:>6.3} ms {:>6.3} ms {:>6.3} ms",
            name, t.median_ms, t.p90_ms, t.p99_ms, t.max_ms
        );
    }
    println!(
        "steps with contacts {with_contacts}, pairs differ in {pairs_differ}, worst volume difference {:.2e}",
        worst_volume_diff
    );
    Ok(())
}
