//! `incise bench sim`: the FEM step on a scene, phase by phase, and direct vs recursive
//! condensation measured in the same run. One core (faer runs sequentially).

use crate::progress::build_simulation;
use crate::stats::{machine, StepSeries};
use anyhow::Result;
use clap::Args;
use incise_fem::condense::{self, CellVoxel};
use incise_fem::morton;
use incise_fem::solver::Method;
use incise_msgs::{BenchSimReport, CondensationBench, PhaseShare};
use nalgebra::Vector3;
use std::time::Instant;

#[derive(Args)]
pub struct BenchSimArgs {
    /// Built-in scene name (liver, breast, …) or scene TOML.
    #[arg(long)]
    pub scene: String,
    /// Measured steps (at least 1; a warm-up runs before them).
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..))]
    pub steps: u64,
    /// Override the scene's solver method.
    #[arg(long)]
    pub method: Option<Method>,
    #[arg(long)]
    pub levels: Option<u32>,
    /// Push and cut with the scene's tool along the scripted trajectory (down over the centre,
    /// then back and forth), and time the whole step: FEM, contact, cut, grid update, surface.
    #[arg(long)]
    pub cut: bool,
    /// With --cut: refresh the contact model's tissue compliance every N steps, at a
    /// contact's onset and once its contacts changed by more than a quarter (the penalty part,
    /// the wrench and the contacts are fresh every step; default: the scene's
    /// `[solver] compliance_every`). The report gives the 6×6's change
    /// between refreshes by how many steps apart they were (`--model-every 1`: what a model of
    /// each age is off by).
    #[arg(long)]
    pub model_every: Option<u64>,
    /// With --cut: the cutting mode of the main run (default: the scene's `[cutting] mode`); the
    /// other mode runs after it on the same trajectory, for the ratio.
    #[arg(long)]
    pub cut_mode: Option<incise_fem::cut::CutMode>,
    /// With --cut: refine the cells a cut reaches to this level in `separate` mode (default: the
    /// scene's `[cutting] refine_to`).
    #[arg(long)]
    pub refine_to: Option<u32>,
    /// Run the same steps again with this method and report the ratio (same run, same
    /// trajectory; with --cut the main cutting mode only).
    #[arg(long)]
    pub compare_method: Option<Method>,
    /// Repeats of each condensation measurement.
    #[arg(long, default_value_t = 15)]
    pub condense_repeats: usize,
    /// With --cut: a line to stderr for each measured step (its mode, number, whole step, fem
    /// phase, solve, contact model, embedding and grid update in ms, whether the topology
    /// changed, the CG iterations, the tool's force, the faces severed so far): where a run's
    /// time goes as the cut goes on, and what two runs' trajectories did step by step.
    #[arg(long, requires = "cut")]
    pub trace: bool,
    /// With --cut: this many cuts per mode that each split one cell on the body at rest (a
    /// cell's whole cross-section, in a cell of its own), each followed by a step: the medians
    /// of a topology change's grid update, re-meshing and next step (`split_cost`).
    #[arg(long, requires = "cut", default_value_t = 0)]
    pub split_cuts: usize,
    #[arg(long)]
    pub json: bool,
}

/// Lateral shaking keeps the element rotations changing every step, so the solver never sees a
/// settled system: a(t) = 3 m/s² · sin(2π · 2 Hz · t) along x, on top of gravity.
const SHAKE: &str = "gravity + lateral body acceleration 3 m/s² · sin(2π·2 Hz·t) along x";

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

pub fn sim(a: BenchSimArgs) -> Result<()> {
    let mut scene = crate::progress::open_scene(&a.scene, a.levels)?;
    if let Some(m) = a.method {
        scene.solver.method = m;
    }
    if a.cut {
        return cut(&scene, &a);
    }
    let (series, sim, build_s) = shake_run(&scene, a.steps)?;
    let compared = match a.compare_method {
        Some(m) => {
            let mut other = scene.clone();
            other.solver.method = m;
            let (s2, _, _) = shake_run(&other, a.steps)?;
            Some(comparison(
                m,
                s2.step(),
                s2.phases(),
                s2.iterations as f64 / a.steps.max(1) as f64,
                s2.residual_max,
                1e3 / series.step().median_ms,
            ))
        }
        None => None,
    };
    let condensation = condensation_bench(&sim.grid, a.condense_repeats.max(3));
    let st = series.step();
    let report = BenchSimReport {
        scene: scene.source.display().to_string(),
        machine: machine(),
        method: scene.solver.method.name().into(),
        steps: a.steps,
        fine_voxels: scene.volume.non_empty(),
        elements: sim.grid.elements.len(),
        dofs: sim.dofs(),
        excitation: SHAKE.into(),
        steps_per_s_median: 1e3 / st.median_ms,
        step: st,
        phases: series.phases(),
        iterations_mean: series.iterations as f64 / a.steps.max(1) as f64,
        refactorizations: series.refactorizations,
        residual_max: series.residual_max,
        tolerance: scene.solver.tolerance,
        multigrid_levels: sim.multigrid_levels(),
        build_s,
        peak_rss_mib: peak_rss_mib(),
        compared,
        condensation,
        removed_voxels: None,
        paper_split: None,
        cut_modes: Vec::new(),
        separate_over_remove: None,
        cut_cost: Vec::new(),
        split_cost: Vec::new(),
        model_change: Vec::new(),
    };
    print_report(&report, a.json)
}

/// `steps` shaken steps (after a warm-up) of a fresh simulation of the scene: the series, the
/// simulation and the seconds its build took.
fn shake_run(
    scene: &incise_fem::Scene,
    steps: u64,
) -> Result<(StepSeries, incise_fem::Simulation, f64)> {
    let (mut sim, build_s) = build_simulation(scene)?;
    let dt = sim.params.dt;
    let mut series = StepSeries::new();
    // warm-up (first factorisation, caches), not recorded
    let warm = (steps / 20).clamp(5, 50);
    for i in 0..warm + steps {
        let t = (i as f64) * dt;
        let acc = Vector3::new(3.0 * (2.0 * std::f64::consts::PI * 2.0 * t).sin(), 0.0, 0.0);
        let acc = sim.frame.vector_to_grid(&acc);
        for n in 0..sim.f_ext.len() {
            sim.f_ext[n] = acc * sim.mass[n];
        }
        let st = sim.step()?;
        if i < warm {
            continue;
        }
        series.record(&st);
    }
    Ok((series, sim, build_s))
}

/// The comparison run's summary beside the main run's median rate.
fn comparison(
    m: Method,
    step: incise_msgs::Timing,
    phases: std::collections::BTreeMap<String, incise_msgs::Timing>,
    iterations_mean: f64,
    residual_max: f64,
    main_rate: f64,
) -> incise_msgs::MethodComparison {
    let rate = 1e3 / step.median_ms;
    incise_msgs::MethodComparison {
        method: m.name().into(),
        step,
        steps_per_s_median: rate,
        phases,
        iterations_mean,
        residual_max,
        speedup: main_rate / rate,
    }
}

/// This process's peak resident memory, MiB.
fn peak_rss_mib() -> f64 {
    crate::stats::proc_status_mib(std::process::id(), "VmHWM").unwrap_or(f64::NAN)
}

fn print_report(report: &BenchSimReport, json: bool) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "scene      {} ({} voxels, {} elements, {} dofs)",
            report.scene, report.fine_voxels, report.elements, report.dofs
        );
        println!("machine    {}", report.machine);
        println!(
            "method     {} — {:.2} iterations/step, {} factorisations in {} steps",
            report.method, report.iterations_mean, report.refactorizations, report.steps
        );
        println!(
            "residual   {:.2e} at most (tolerance {:.0e}){}",
            report.residual_max,
            report.tolerance,
            if report.multigrid_levels.is_empty() {
                String::new()
            } else {
                format!("; multigrid levels {:?} dofs", report.multigrid_levels)
            }
        );
        println!(
            "build      {:.2} s; peak RSS {:.0} MiB",
            report.build_s, report.peak_rss_mib
        );
        println!("load       {}", report.excitation);
        println!(
            "{:<10} {:>10} {:>10} {:>10} {:>8}",
            "phase", "median ms", "p99 ms", "max ms", "share"
        );
        let total = report.step.mean_ms;
        for (k, t) in &report.phases {
            println!(
                "{k:<10} {:>10.3} {:>10.3} {:>10.3} {:>7.1}%",
                t.median_ms,
                t.p99_ms,
                t.max_ms,
                100.0 * t.mean_ms / total
            );
        }
        println!(
            "{:<10} {:>10.3} {:>10.3} {:>10.3}",
            "step", report.step.median_ms, report.step.p99_ms, report.step.max_ms
        );
        if !report.model_change.is_empty() {
            let lags: Vec<String> = report
                .model_change
                .iter()
                .map(|m| {
                    format!(
                        "{}: {:.2} / {:.2} %",
                        m.lag_steps,
                        100.0 * m.median,
                        100.0 * m.p90
                    )
                })
                .collect();
            println!(
                "contact model's change between refreshes, by steps apart (median / p90): {}",
                lags.join(", ")
            );
        }
        println!("steps/s    {:.1} (median)", report.steps_per_s_median);
        if let Some(c) = &report.compared {
            println!(
                "compared   {}: {:.1} steps/s (median), step p99 {:.1} ms, {:.2} iterations/step, residual {:.2e}: {} is {:.2}× its rate (same run)",
                c.method,
                c.steps_per_s_median,
                c.step.p99_ms,
                c.iterations_mean,
                c.residual_max,
                report.method,
                c.speedup
            );
            for (k, t) in &c.phases {
                println!("  {k:<14} {:>10.3} ms median", t.median_ms);
            }
        }
        let c = &report.condensation;
        println!("condensation, direct vs recursive (same run):");
        println!(
            "  whole scene      {:.3} ms vs {:.3} ms  ({:.1}×)",
            c.scene_direct_ms, c.scene_recursive_ms, c.scene_speedup
        );
        println!(
            "  full L=3 element {:.1} µs vs {:.1} µs  ({:.1}×)",
            c.full_l3_direct_us, c.full_l3_recursive_us, c.full_l3_speedup
        );
        println!(
            "  partial element  {:.1} µs vs {:.1} µs  ({:.1}×, {} voxels)",
            c.partial_direct_us, c.partial_recursive_us, c.partial_speedup, c.partial_voxels
        );
        if !report.cut_modes.is_empty() {
            println!(
                "{:<10} {:>10} {:>9} {:>9} {:>9} {:>14} {:>9}",
                "mode", "steps/s", "p99 ms", "removed", "severed", "mass kg before", "after"
            );
            for m in &report.cut_modes {
                println!(
                    "{:<10} {:>10.0} {:>9.2} {:>9} {:>9} {:>14.6} {:>9.6}",
                    m.mode,
                    m.steps_per_s_median,
                    m.step.p99_ms,
                    m.removed_voxels,
                    m.severed_faces,
                    m.mass_before_kg,
                    m.mass_after_kg
                );
            }
            if let Some(r) = report.separate_over_remove {
                println!("separate / remove: {r:.2}× the steps/s (same run)");
            }
            if !report.cut_cost.is_empty() {
                println!("cost of one cut against its size (fresh body, each cut alone):");
                println!(
                    "{:<10} {:>5} {:>8} {:>8} {:>9} {:>11} {:>10} {:>10} {:>10}",
                    "mode",
                    "side",
                    "severed",
                    "removed",
                    "topology",
                    "grid ms",
                    "remesh ms",
                    "next step",
                    "its solve"
                );
                for c in &report.cut_cost {
                    println!(
                        "{:<10} {:>5} {:>8} {:>8} {:>9} {:>11.2} {:>10.2} {:>10.2} {:>10.2}",
                        c.mode,
                        c.side,
                        c.severed_faces,
                        c.removed_voxels,
                        if c.topology_changed { "changed" } else { "—" },
                        c.grid_update_ms,
                        c.remesh_ms,
                        c.next_step_ms,
                        c.next_solve_ms
                    );
                }
            }
        }
        for c in &report.split_cost {
            let (Some(g), Some(r), Some(s), Some(v)) = (
                c.grid_update_ms,
                c.remesh_ms,
                c.next_step_ms,
                c.next_solve_ms,
            ) else {
                println!(
                    "a cell split, {}: none of {} cuts changed the topology",
                    c.mode, c.cuts
                );
                continue;
            };
            println!(
                "a cell split, {}: {} of {} cuts changed the topology ({} each); medians: grid \
                 update {:.2} ms, re-meshing {:.2} ms, next step {:.2} ms (its solve {:.2})",
                c.mode, c.topology_changes, c.cuts, c.size, g, r, s, v
            );
        }
        if let (Some(r), Some(split)) = (report.removed_voxels, &report.paper_split) {
            println!("cut        {r} voxels removed (main run)");
            println!("{:<26} {:>8} {:>8}", "phase split (mean)", "ours", "paper");
            for p in split {
                let paper = p
                    .paper_percent
                    .map(|v| format!("{v:.0}%"))
                    .unwrap_or_else(|| "—".into());
                println!("{:<26} {:>7.1}% {:>8}", p.phase, p.ours_percent, paper);
            }
        }
    }
    Ok(())
}

/// `--cut`: the whole cutting step on the scene's tool and a scripted trajectory.
fn cut(scene: &incise_fem::Scene, a: &BenchSimArgs) -> Result<()> {
    if scene.tool().is_none() {
        anyhow::bail!(
            "{}: --cut needs a [tool] in the scene",
            scene.source.display()
        );
    }
    use incise_fem::cut::CutMode;
    let first = a.cut_mode.unwrap_or(scene.cut_mode);
    let other = match first {
        CutMode::Separate => CutMode::Remove,
        CutMode::Remove => CutMode::Separate,
    };
    let (series, tissue, main, build_s) = cut_run(scene, a, first)?;
    let (_, _, second, _) = cut_run(scene, a, other)?;
    let compared = match a.compare_method {
        Some(m) => {
            let mut s = scene.clone();
            s.solver.method = m;
            let (s2, _, _, _) = cut_run(&s, a, first)?;
            let t2 = s2.timings();
            Some(comparison(
                m,
                t2["step"],
                t2.clone(),
                s2.iterations as f64 / a.steps.max(1) as f64,
                s2.residual_max,
                main.steps_per_s_median,
            ))
        }
        None => None,
    };
    let rate = |m: CutMode| {
        [&main, &second]
            .iter()
            .find(|b| b.mode == m.name())
            .map(|b| b.steps_per_s_median)
            .unwrap()
    };
    let separate_over_remove = rate(CutMode::Separate) / rate(CutMode::Remove);
    let t = series.timings();
    let step = t["step"];
    let share = |k: &[&str]| 100.0 * k.iter().map(|k| t[*k].mean_ms).sum::<f64>() / step.mean_ms;
    // ours beside the paper's §4.1 split (the paper reports no contact model)
    let rows: [(&str, &[&str], Option<f64>); 6] = [
        ("PDE / FEM / integration", &["fem"], Some(60.0)),
        (
            "collision (+ embedding)",
            &["collision", "embed"],
            Some(15.0),
        ),
        ("propagation", &["propagation"], Some(2.0)),
        ("branched grid update", &["grid_update"], Some(10.0)),
        ("remeshing", &["remesh"], Some(2.0)),
        ("contact model (6×6)", &["contact_model"], None),
    ];
    let paper_split = rows
        .iter()
        .map(|(phase, keys, paper)| PhaseShare {
            phase: phase.to_string(),
            ours_percent: share(keys),
            paper_percent: *paper,
        })
        .collect();
    let phases = [
        "embed",
        "collision",
        "fem",
        "solve",
        "propagation",
        "grid_update",
        "remesh",
        "contact_model",
    ]
    .iter()
    .map(|k| (k.to_string(), t[*k]))
    .collect();
    let report = BenchSimReport {
        scene: scene.source.display().to_string(),
        machine: machine(),
        method: scene.solver.method.name().into(),
        steps: a.steps,
        fine_voxels: scene.volume.non_empty(),
        elements: tissue.sim.grid.elements.len(),
        dofs: tissue.sim.dofs(),
        excitation: format!(
            "{} down over the centre at 2 cm/s to 30 % of the height, then back and forth along x at 2 cm/s; gravity; contact-model compliance every {} step(s)",
            tissue.tool().unwrap().name,
            tissue.compliance_every
        ),
        phases,
        steps_per_s_median: 1e3 / step.median_ms,
        step,
        iterations_mean: series.iterations as f64 / a.steps.max(1) as f64,
        refactorizations: series.refactorizations,
        residual_max: series.residual_max,
        tolerance: scene.solver.tolerance,
        multigrid_levels: tissue.sim.multigrid_levels(),
        build_s,
        peak_rss_mib: peak_rss_mib(),
        compared,
        condensation: condensation_bench(&tissue.sim.grid, a.condense_repeats.max(3)),
        removed_voxels: Some(tissue.removed_voxels),
        paper_split: Some(paper_split),
        cut_modes: vec![main, second],
        separate_over_remove: Some(separate_over_remove),
        cut_cost: cut_cost(scene)?,
        split_cost: split_cost(scene, a.split_cuts)?,
        model_change: series.model_change(),
    };
    print_report(&report, a.json)
}

/// A fresh body of `scene` cut in `mode`, stepped three times with the tool `away` above it: the
/// solver's set-up and warm start are not a cut's.
fn body_at_rest(
    scene: &incise_fem::Scene,
    mode: incise_fem::cut::CutMode,
) -> Result<(incise_fem::tissue::Tissue, incise_fem::tool::Pose)> {
    let (_, hi, _) = incise_devsim::body_box(scene);
    let away = incise_fem::tool::Pose::at(hi + nalgebra::Vector3::new(0.0, 0.0, 0.05));
    let mut scene = scene.clone();
    scene.set_cut_mode(mode)?;
    let mut t = scene.tissue(&mut |_, _| {})?;
    for _ in 0..3 {
        t.step(away)?;
    }
    Ok((t, away))
}

/// Cut at plane x the voxels (x, y, z) of `patch` in `mode` (their faces toward x + 1 severed,
/// or the voxels removed), then one step with the tool `away`.
fn cut_patch(
    t: &mut incise_fem::tissue::Tissue,
    mode: incise_fem::cut::CutMode,
    x: usize,
    patch: &[(usize, usize)],
    away: incise_fem::tool::Pose,
) -> Result<(
    incise_fem::cut::CutApplied,
    incise_fem::tissue::CutStepStats,
)> {
    let d = t.sim.grid.dims;
    let index = |y: usize, z: usize| x + d[0] * (y + d[1] * z);
    let applied = match mode {
        incise_fem::cut::CutMode::Separate => t.sever_faces(
            &patch
                .iter()
                .map(|&(y, z)| incise_fem::grid::face_key(index(y, z), 0))
                .collect::<Vec<_>>(),
        ),
        incise_fem::cut::CutMode::Remove => t.remove_voxels(
            &patch
                .iter()
                .map(|&(y, z)| index(y, z) as u32)
                .collect::<Vec<_>>(),
        ),
    };
    Ok((applied, t.step(away)?))
}

/// The cost of one cut against its size: on a fresh body (the tool away from it), square
/// patches of side 1, 2, 4, … 32 voxels across planes x = const from a third of the volume's
/// width on — faces severed (`separate`) or a one-voxel slab removed (`remove`), each patch on
/// a plane one element (2^levels voxels) past the last one's, so that no two share an element,
/// each timed alone, then one step.
fn cut_cost(scene: &incise_fem::Scene) -> Result<Vec<incise_msgs::CutCost>> {
    use incise_fem::cut::CutMode;
    let mut out = Vec::new();
    for mode in [CutMode::Separate, CutMode::Remove] {
        let (mut t, away) = body_at_rest(scene, mode)?;
        let d = t.sim.grid.dims;
        let gap = 1usize << t.sim.grid.levels;
        let vol = &scene.volume;
        let mut x = d[0] / 3;
        for side in [1usize, 2, 4, 8, 16, 32] {
            if x + 1 >= d[0] || side > d[1].min(d[2]) {
                break;
            }
            let index = |y: usize, z: usize| x + d[0] * (y + d[1] * z);
            // a patch wholly in tissue on both sides of the plane
            let inside = |y0: usize, z0: usize| {
                (y0..y0 + side).all(|y| {
                    (z0..z0 + side)
                        .all(|z| vol.labels[index(y, z)] != 0 && vol.labels[index(y, z) + 1] != 0)
                })
            };
            let Some((y0, z0)) = (0..=d[1] - side)
                .flat_map(|y| (0..=d[2] - side).map(move |z| (y, z)))
                .find(|&(y, z)| inside(y, z))
            else {
                break;
            };
            let patch: Vec<(usize, usize)> = (y0..y0 + side)
                .flat_map(|y| (z0..z0 + side).map(move |z| (y, z)))
                .collect();
            let (applied, st) = cut_patch(&mut t, mode, x, &patch, away)?;
            out.push(incise_msgs::CutCost {
                mode: mode.name().into(),
                side,
                severed_faces: applied.severed,
                removed_voxels: applied.removed,
                topology_changed: applied.topology_changed,
                grid_update_ms: applied.grid_update * 1e3,
                remesh_ms: applied.remesh * 1e3,
                next_step_ms: st.total() * 1e3,
                next_solve_ms: st.fem_stats.solve * 1e3,
            });
            // the next patch clear of this one's elements
            x += gap;
        }
    }
    Ok(out)
}

/// `--split-cuts n`: per mode, up to n cuts on a fresh body (the tool away from it), each the
/// cross-section of one cell (side 2^levels voxels on the cell grid, half-way through the
/// cell along x; faces severed or a one-voxel slab removed), wholly in tissue, no two in one
/// cell or beside each other; each timed alone, then one step. The medians over the cuts that
/// changed the topology.
fn split_cost(scene: &incise_fem::Scene, n: usize) -> Result<Vec<incise_msgs::SplitCost>> {
    use incise_fem::cut::CutMode;
    let mut out = Vec::new();
    if n == 0 {
        return Ok(out);
    }
    for mode in [CutMode::Separate, CutMode::Remove] {
        let (mut t, away) = body_at_rest(scene, mode)?;
        let d = t.sim.grid.dims;
        let side = 1usize << t.sim.grid.levels;
        let vol = &scene.volume;
        let (mut cuts, mut times) = (0, [Vec::new(), Vec::new(), Vec::new(), Vec::new()]);
        // every other cell along y and z, every other along x: no two cuts share an element
        'cells: for cx in (1..d[0] / side).step_by(2) {
            let x = cx * side + side / 2 - 1;
            for cz in (0..d[2] / side).step_by(2) {
                for cy in (0..d[1] / side).step_by(2) {
                    if cuts == n {
                        break 'cells;
                    }
                    let index = |y: usize, z: usize| x + d[0] * (y + d[1] * z);
                    let patch: Vec<(usize, usize)> = (cy * side..(cy + 1) * side)
                        .flat_map(|y| (cz * side..(cz + 1) * side).map(move |z| (y, z)))
                        .collect();
                    let inside = patch.iter().all(|&(y, z)| {
                        vol.labels[index(y, z)] != 0 && vol.labels[index(y, z) + 1] != 0
                    });
                    if x + 1 >= d[0] || !inside {
                        continue;
                    }
                    let (applied, st) = cut_patch(&mut t, mode, x, &patch, away)?;
                    cuts += 1;
                    if applied.topology_changed {
                        for (v, x) in times.iter_mut().zip([
                            applied.grid_update,
                            applied.remesh,
                            st.total(),
                            st.fem_stats.solve,
                        ]) {
                            v.push(x * 1e3);
                        }
                    }
                }
            }
        }
        let changes = times[0].len();
        let [g, r, s, v] = times.map(|t| (!t.is_empty()).then(|| median(t)));
        out.push(incise_msgs::SplitCost {
            mode: mode.name().into(),
            cuts,
            topology_changes: changes,
            size: side * side,
            grid_update_ms: g,
            remesh_ms: r,
            next_step_ms: s,
            next_solve_ms: v,
        });
    }
    Ok(out)
}

/// One run of the cutting trajectory in `mode`: its step series, the tissue at the end and the
/// mode's summary.
fn cut_run(
    scene: &incise_fem::Scene,
    a: &BenchSimArgs,
    mode: incise_fem::cut::CutMode,
) -> Result<(
    crate::cut_series::CutSeries,
    incise_fem::tissue::Tissue,
    incise_msgs::CutModeBench,
    f64,
)> {
    use crate::cut_series::CutSeries;
    use incise_devsim::scripted_cut;
    let mut scene = scene.clone();
    scene.set_cut_mode(mode)?;
    if let Some(r) = a.refine_to {
        anyhow::ensure!(
            r <= scene.levels,
            "--refine-to {r}: expected 0 to {} (the scene's levels)",
            scene.levels
        );
        scene.refine_to = Some(r);
    }
    let t_build = Instant::now();
    let mut tissue = scene.tissue(&mut |_, _| {})?;
    let build_s = t_build.elapsed().as_secs_f64();
    if let Some(n) = a.model_every {
        tissue.compliance_every = n;
    }
    let mass_before = tissue.sim.grid.mass();
    let (lo, hi, _) = incise_devsim::body_box(&scene);
    let margin = tissue.tool().unwrap().repulsion.bound();
    let dt = tissue.sim.params.dt;
    let mut series = CutSeries::new();
    let warm = (a.steps / 20).clamp(5, 50);
    for i in 0..warm + a.steps {
        let pose = scripted_cut(lo, hi, margin, (i + 1) as f64 * dt);
        let st = tissue.step(pose)?;
        if i >= warm {
            let force = tissue.model().wrench.fixed_rows::<3>(0).norm();
            if a.trace {
                let ms = |s: f64| s * 1e3;
                eprintln!(
                    "{} step {i}: total {:.3} fem {:.3} solve {:.3} contact_model {:.3} embed {:.3} grid_update {:.3} collision {:.3} propagation {:.3} remesh {:.3} ms, topology_changed {}, cg_iterations {}, force {:.9e} N, faces {}",
                    mode.name(),
                    ms(st.total()),
                    ms(st.fem),
                    ms(st.fem_stats.solve),
                    ms(st.contact_model),
                    ms(st.embed),
                    ms(st.grid_update),
                    // the tool's and the parts' collision together
                    ms(st.collision + st.part_collision),
                    ms(st.propagation),
                    ms(st.remesh),
                    st.topology_changed,
                    st.fem_stats.solve_stats.iterations,
                    force,
                    tissue.severed_faces,
                );
            }
            series.record(&st, force);
            if st.model_refreshed {
                let k = tissue.model().stiffness;
                series.record_model(i, &std::array::from_fn(|j| k[j]));
            }
        }
    }
    eprintln!(
        "{}: topology changes in {} of {} steps",
        mode.name(),
        series.topology_changes,
        a.steps
    );
    let step = series.timings()["step"];
    let summary = incise_msgs::CutModeBench {
        mode: mode.name().into(),
        step,
        steps_per_s_median: 1e3 / step.median_ms,
        removed_voxels: tissue.removed_voxels,
        severed_faces: tissue.severed_faces,
        mass_before_kg: mass_before,
        mass_after_kg: tissue.sim.grid.mass(),
        elements_after: tissue.sim.grid.elements.len(),
        triangles_after: tissue.surface.triangle_count(),
    };
    Ok((series, tissue, summary, build_s))
}

fn time_it<F: FnMut()>(repeats: usize, mut f: F) -> f64 {
    median(
        (0..repeats)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .collect(),
    )
}

fn condensation_bench(grid: &incise_fem::BranchedGrid, repeats: usize) -> CondensationBench {
    let levels = grid.levels;
    let all: Vec<Vec<CellVoxel>> = (0..grid.elements.len())
        .map(|e| grid.cell_voxels(e))
        .collect();
    let scene_direct = time_it(repeats, || {
        for v in &all {
            std::hint::black_box(condense::direct(&mut v.clone(), levels, &grid.fine));
        }
    });
    let scene_recursive = time_it(repeats, || {
        for v in &all {
            std::hint::black_box(condense::recursive(v, levels, &grid.fine));
        }
    });
    let full: Vec<CellVoxel> = (0..512)
        .map(|m| CellVoxel {
            material: 0,
            morton: m,
        })
        .collect();
    let full_direct = time_it(repeats * 4, || {
        std::hint::black_box(condense::direct(&mut full.clone(), 3, &grid.fine));
    });
    let full_recursive = time_it(repeats, || {
        std::hint::black_box(condense::recursive(&full, 3, &grid.fine));
    });
    let s3 = 1usize << (3 * levels);
    let partial = all
        .iter()
        .filter(|v| v.len() < s3)
        .max_by_key(|v| v.len())
        .cloned()
        .unwrap_or_else(|| {
            // no partial element in the scene: the octant of a ball centred on a cell corner
            let s = 1u32 << levels;
            let mut v = Vec::new();
            for z in 0..s {
                for y in 0..s {
                    for x in 0..s {
                        if (x * x + y * y + z * z) as f64 <= (s * s) as f64 {
                            v.push(CellVoxel {
                                material: 0,
                                morton: morton::encode3(x, y, z),
                            });
                        }
                    }
                }
            }
            v
        });
    let pd = time_it(repeats * 4, || {
        std::hint::black_box(condense::direct(&mut partial.clone(), levels, &grid.fine));
    });
    let pr = time_it(repeats, || {
        std::hint::black_box(condense::recursive(&partial, levels, &grid.fine));
    });
    CondensationBench {
        scene_direct_ms: scene_direct * 1e3,
        scene_recursive_ms: scene_recursive * 1e3,
        scene_speedup: scene_recursive / scene_direct,
        full_l3_direct_us: full_direct * 1e6,
        full_l3_recursive_us: full_recursive * 1e6,
        full_l3_speedup: full_recursive / full_direct,
        partial_direct_us: pd * 1e6,
        partial_recursive_us: pr * 1e6,
        partial_speedup: pr / pd,
        partial_voxels: partial.len(),
    }
}
