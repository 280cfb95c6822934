//! `incise bench bimanual`: the cutting step with two tools against the same step with one, in
//! the same run: the scene's scripted cut with its first tool alone, and the same cut with a
//! second tool pressing into the body beside it (the scene's second tool, or a 1 cm ball). The
//! two tissues step alternately, so the machine's noise falls on both alike.

use crate::stats::Series;
use anyhow::{bail, Result};
use clap::Args;
use incise_devsim::scripted_cut;
use incise_fem::tissue::Tissue;
use incise_fem::tool::{Pose, Tool};
use nalgebra::Vector3;

#[derive(Args)]
pub struct BenchBimanualArgs {
    #[arg(long, default_value = "breast")]
    pub scene: String,
    /// Timed steps of each tissue (after a warm-up of 1/20 of them).
    #[arg(long, default_value_t = 300)]
    pub steps: u64,
    /// How deep the second tool presses below the top of the body, m.
    #[arg(long, default_value_t = 0.006)]
    pub depth: f64,
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: BenchBimanualArgs) -> Result<()> {
    let scene = incise_fem::scene::open(&a.scene, None)?;
    let Some(first) = scene.tool().cloned() else {
        bail!("{}: no [tool] to cut with", scene.source.display());
    };
    if a.steps == 0 {
        bail!("--steps 0: nothing to time");
    }
    let mut second = scene.tools.get(1).cloned().unwrap_or_else(|| {
        let mut t = Tool::sphere(0.01, 0.0, first.contact_stiffness);
        t.name = "pusher (1 cm ball)".into();
        t
    });
    second.id = first.id.wrapping_add(1);
    let mut one = Tissue::with_tools(scene.simulation(&mut |_, _| {})?, vec![first.clone()]);
    let mut two = Tissue::with_tools(
        scene.simulation(&mut |_, _| {})?,
        vec![first.clone(), second.clone()],
    );
    let (lo, hi, _) = incise_devsim::body_box(&scene);
    let margin = first.repulsion.bound();
    let dt = one.sim.params.dt;
    // the second hand presses down beside the cut: a quarter of the width off its line, coming
    // down at 1 cm/s to `depth` below the top, then holding
    let c = (lo + hi) * 0.5;
    let (px, py) = (c.x, c.y + 0.3 * (hi.y - lo.y));
    let top = top_at(&one, px, py).ok_or_else(|| {
        anyhow::anyhow!(
            "{}: no tissue beside the cut at ({px}, {py}) for the second tool",
            scene.source.display()
        )
    })?;
    let start = top + second.repulsion.bound();
    let press = |t: f64| {
        Pose::at(Vector3::new(
            px,
            py,
            (start - 0.01 * t).max(start - a.depth),
        ))
    };
    let (mut s1, mut s2) = (Series::new(), Series::new());
    let (mut p1, mut p2) = (
        crate::cut_series::CutSeries::new(),
        crate::cut_series::CutSeries::new(),
    );
    let warm = (a.steps / 20).clamp(5, 50);
    let (mut contacts2, mut cut1, mut cut2) = (0usize, 0usize, 0usize);
    for i in 0..warm + a.steps {
        let t = (i + 1) as f64 * dt;
        let pose = scripted_cut(lo, hi, margin, t);
        let st1 = one.step(pose)?;
        two.tools[0].pose = pose;
        two.tools[1].pose = press(t);
        let st2 = two.step_tools()?;
        if i >= warm {
            s1.record(st1.total());
            s2.record(st2.total());
            p1.record(&st1, 0.0);
            p2.record(&st2, 0.0);
            contacts2 += two.tools[1].model.contacts.len();
        }
        cut1 += st1.removed_voxels;
        cut2 += st2.removed_voxels;
    }
    let (t1, t2) = (s1.timing(), s2.timing());
    let rate_ratio = t1.median_ms / t2.median_ms;
    let report = serde_json::json!({
        "scene": scene.source.display().to_string(),
        "machine": crate::stats::machine(),
        "steps": a.steps,
        "elements": one.sim.grid.elements.len(),
        "first_tool": first.name,
        "second_tool": second.name,
        "second_tool_contacts_mean": contacts2 as f64 / a.steps as f64,
        "voxels_cut": { "one_tool": cut1, "two_tools": cut2 },
        "phases_one_tool": p1.timings(),
        "phases_two_tools": p2.timings(),
        "step_one_tool": t1,
        "step_two_tools": t2,
        "steps_per_s_one_tool": 1e3 / t1.median_ms,
        "steps_per_s_two_tools": 1e3 / t2.median_ms,
        "rate_ratio": rate_ratio,
        "within_10_percent": rate_ratio >= 0.9,
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "{}: {} steps each, {} elements; second tool {} ({:.1} contacts per step)",
            report["scene"].as_str().unwrap(),
            a.steps,
            report["elements"],
            second.name,
            report["second_tool_contacts_mean"].as_f64().unwrap()
        );
        for (name, t) in [("one tool ", t1), ("two tools", t2)] {
            println!(
                "  {name}: step median {:.2} ms  p90 {:.2}  p99 {:.2}  max {:.2}  ({:.1} steps/s)",
                t.median_ms,
                t.p90_ms,
                t.p99_ms,
                t.max_ms,
                1e3 / t.median_ms
            );
        }
        println!(
            "  two-tool rate / one-tool rate: {:.3} ({} the 10 % target)",
            rate_ratio,
            if rate_ratio >= 0.9 {
                "within"
            } else {
                "outside"
            }
        );
    }
    Ok(())
}

/// The highest voxel centre (world z) of the column of voxels over (x, y), if any.
fn top_at(t: &Tissue, x: f64, y: f64) -> Option<f64> {
    let g = &t.sim.grid;
    let h = g.voxel.iter().cloned().fold(0.0, f64::max);
    (0..g.voxel_element.len())
        .filter(|&i| g.voxel_element[i] != incise_fem::grid::NONE)
        .map(|i| t.voxel_centre_world(i))
        .filter(|c| (c.x - x).abs() <= h && (c.y - y).abs() <= h)
        .map(|c| c.z)
        .reduce(f64::max)
}
