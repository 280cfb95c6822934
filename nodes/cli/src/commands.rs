//! `incise scene info` and `incise sim`.

use anyhow::{bail, Context, Result};
use clap::Args;
use incise_bench::cut_series::CutSeries;
use incise_bench::progress::build_simulation;
use incise_bench::stats::{Series, StepSeries};
use incise_fem::solver::Method;
use incise_fem::{Scene, Simulation};
use incise_msgs::{SceneInfo, SimReport};
use nalgebra::Vector3;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

/// The scene a bare `incise sim` runs.
pub const DEFAULT_SCENE: &str = "brain";

#[derive(Args)]
pub struct InfoArgs {
    /// Scene TOML, built-in scene name, or NIfTI label volume (.nii, .nii.gz).
    pub input: String,
    /// Override the number of coarsening levels.
    #[arg(long)]
    pub levels: Option<u32>,
    /// Machine-readable output.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct SimArgs {
    /// Scene TOML or built-in scene name.
    #[arg(default_value = DEFAULT_SCENE)]
    pub scene: String,
    /// Dynamic steps to run (ignored with --static). Default: 100, or the tool path's duration.
    #[arg(long)]
    pub steps: Option<u64>,
    /// Scripted tool trajectory: lines of `t, x, y, z[, qx, qy, qz, qw]` (s, m, world frame).
    #[arg(long)]
    pub tool_path: Option<PathBuf>,
    /// Write the deformed surface at the end (.ply or .obj); with --steps 0 the rest surface.
    #[arg(long)]
    pub export_surface: Option<PathBuf>,
    /// Solve for static equilibrium instead of stepping in time.
    #[arg(long = "static")]
    pub static_solve: bool,
    /// World point (m) whose displacement to report: x,y,z.
    #[arg(long, value_parser = parse_point, allow_hyphen_values = true)]
    pub probe: Option<[f64; 3]>,
    /// Override the scene's levels.
    #[arg(long)]
    pub levels: Option<u32>,
    /// Override the scene's solver method.
    #[arg(long)]
    pub method: Option<Method>,
    /// Override the scene's `[cutting] mode`: `separate` (sever faces, no tissue lost) or
    /// `remove` (the paper's voxel removal).
    #[arg(long)]
    pub cut_mode: Option<incise_fem::cut::CutMode>,
    #[arg(long)]
    pub json: bool,
}

pub fn parse_point(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|c| c.trim().parse::<f64>().map_err(|e| format!("`{c}`: {e}")))
        .collect::<Result<_, _>>()?;
    if v.len() != 3 || v.iter().any(|c| !c.is_finite()) {
        return Err(format!(
            "`{s}`: expected three finite numbers x,y,z in metres"
        ));
    }
    Ok([v[0], v[1], v[2]])
}

pub fn scene_info(scene: &Scene, sim: &Simulation, build_s: f64, cuts: Cuts) -> SceneInfo {
    let g = &sim.grid;
    // the voxels still in the body (a `[[cut]]` leaves them in the volume, out of the grid)
    let mut labels: BTreeMap<u32, usize> = BTreeMap::new();
    for (l, e) in scene.volume.labels.iter().zip(&g.voxel_element) {
        if *l != 0 && *e != incise_fem::grid::NONE {
            *labels.entry(*l).or_default() += 1;
        }
    }
    let fine_voxels = labels.values().sum::<usize>();
    SceneInfo {
        source: scene.source.display().to_string(),
        dims: scene.volume.dims,
        fine_voxels,
        labels,
        levels: g.levels,
        cells: g.cells.len(),
        elements: g.elements.len(),
        superimposed_cells: g.superimposed_cells(),
        nodes: g.nodes(),
        fixed_nodes: sim.fixed.iter().filter(|&&f| f).count(),
        dofs: sim.dofs(),
        components: g.components(),
        mass_kg: g.mass(),
        volume_m3: fine_voxels as f64 * scene.volume.voxel_volume(),
        spacing_m: scene.volume.spacing,
        element_size_m: g.cell_size,
        build_s,
        cut_voxels: cuts.removed_voxels,
        severed_faces: cuts.severed_faces,
        cut_mode: scene.cut_mode.name().into(),
    }
}

/// The scene's simulation as its nodes run it: built, and its `[[cut]]` boxes removed (as a cut
/// removes them); the build time and the voxels the boxes removed.
pub fn build_cut_simulation(scene: &Scene) -> Result<(Simulation, f64, Cuts)> {
    if scene.cuts.is_empty() {
        let (sim, s) = build_simulation(scene)?;
        return Ok((sim, s, Cuts::default()));
    }
    let pb = incise_bench::progress::progress_bar("building branched grid, cutting [[cut]]");
    let t = std::time::Instant::now();
    let tissue = scene.tissue(&mut |d, n| {
        pb.set_length(n as u64);
        pb.set_position(d as u64);
    })?;
    pb.finish_and_clear();
    let cuts = Cuts {
        removed_voxels: tissue.removed_voxels,
        severed_faces: tissue.severed_faces,
    };
    Ok((tissue.sim, t.elapsed().as_secs_f64(), cuts))
}

/// What a scene's `[[cut]]`s cut before the first step.
#[derive(Clone, Copy, Debug, Default)]
pub struct Cuts {
    pub removed_voxels: usize,
    pub severed_faces: usize,
}

pub fn info(a: InfoArgs) -> Result<()> {
    let scene = incise_bench::progress::open_scene(&a.input, a.levels)?;
    let (sim, build_s, cut) = build_cut_simulation(&scene)?;
    let info = scene_info(&scene, &sim, build_s, cut);
    if a.json {
        println!("{}", serde_json::to_string_pretty(&info)?);
    } else {
        println!("scene              {}", info.source);
        println!(
            "volume             {} × {} × {} voxels of {:.4} × {:.4} × {:.4} m",
            info.dims[0],
            info.dims[1],
            info.dims[2],
            info.spacing_m[0],
            info.spacing_m[1],
            info.spacing_m[2]
        );
        if info.severed_faces > 0 {
            println!(
                "fine voxels        {} ([[cut]] severed {} faces, removed none)",
                info.fine_voxels, info.severed_faces
            );
        } else if info.cut_voxels > 0 {
            println!(
                "fine voxels        {} (after [[cut]], which removed {})",
                info.fine_voxels, info.cut_voxels
            );
        } else {
            println!("fine voxels        {}", info.fine_voxels);
        }
        for (l, n) in &info.labels {
            println!("  label {l:<10} {n}");
        }
        println!(
            "levels             {} (elements {:.4} × {:.4} × {:.4} m)",
            info.levels, info.element_size_m[0], info.element_size_m[1], info.element_size_m[2]
        );
        println!("cells              {}", info.cells);
        println!("elements           {}", info.elements);
        println!("superimposed cells {}", info.superimposed_cells);
        println!(
            "nodes              {} ({} fixed)",
            info.nodes, info.fixed_nodes
        );
        println!("dofs               {}", info.dofs);
        println!("components         {}", info.components);
        println!("mass               {:.6} kg", info.mass_kg);
        println!("volume             {:.6e} m³", info.volume_m3);
        println!("built in           {:.3} s", info.build_s);
    }
    Ok(())
}

pub fn sim(a: SimArgs) -> Result<()> {
    let mut scene = incise_bench::progress::open_scene(&a.scene, a.levels)?;
    if let Some(m) = a.method {
        scene.solver.method = m;
    }
    if let Some(m) = a.cut_mode {
        scene.set_cut_mode(m)?;
    }
    if a.tool_path.is_some() || a.export_surface.is_some() {
        if a.static_solve {
            bail!("--static cannot be combined with --tool-path or --export-surface");
        }
        return sim_with_tool_path(&scene, &a);
    }
    let (mut sim, build_s, cut) = build_cut_simulation(&scene)?;
    let mut timings = BTreeMap::new();
    let mut build = Series::new();
    build.record(build_s);
    timings.insert("build".to_string(), build.timing());
    let mut series = StepSeries::new();
    let steps;
    let iterations_mean;
    let mut static_solved = None;
    if a.static_solve {
        let t = Instant::now();
        let solved = sim.solve_static(30).context("static solve")?;
        static_solved = Some(solved);
        let it = solved.iterations;
        let mut st = Series::new();
        st.record(t.elapsed().as_secs_f64());
        timings.insert("static".to_string(), st.timing());
        iterations_mean = it as f64;
        steps = 0;
    } else {
        steps = a.steps.unwrap_or(100);
        check_steps(steps, "--steps")?;
        for _ in 0..steps {
            series.record(&sim.step()?);
        }
        timings.extend(series.phases());
        timings.insert("step".to_string(), series.step());
        iterations_mean = series.iterations as f64 / steps.max(1) as f64;
    }
    let probe_displacement = match a.probe {
        Some(p) => Some(sim.probe(Vector3::from(p))?),
        None => None,
    };
    let report = SimReport {
        scene: scene.source.display().to_string(),
        steps,
        static_solve: a.static_solve,
        static_residual: static_solved.map(|s: incise_fem::StaticSolve| s.residual),
        static_load_steps: static_solved.map(|s| s.load_steps),
        static_relaxation_steps: static_solved.map(|s| s.relaxation_steps),
        method: if a.static_solve {
            "direct (static)".into()
        } else {
            scene.solver.method.name().into()
        },
        elements: sim.grid.elements.len(),
        dofs: sim.dofs(),
        max_displacement_m: sim.max_displacement(),
        probe_m: a.probe,
        probe_displacement_m: probe_displacement.map(|d| [d.x, d.y, d.z]),
        kinetic_energy_j: sim.kinetic_energy(),
        iterations_mean,
        refactorizations: series.refactorizations,
        timings,
        removed_voxels: (!scene.cuts.is_empty()).then_some(cut.removed_voxels),
        severed_faces: (!scene.cuts.is_empty()).then_some(cut.severed_faces),
        cut_mode: (!scene.cuts.is_empty()).then(|| scene.cut_mode.name().to_string()),
        mass_before_kg: sim.grid.mass(),
        mass_after_kg: sim.grid.mass(),
        triangles: None,
        tool_force_n: None,
        tool_force_max_n: None,
    };
    print_sim_report(&report, a.json)
}

pub fn print_sim_report(report: &SimReport, json: bool) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!("scene             {}", report.scene);
        println!("elements / dofs   {} / {}", report.elements, report.dofs);
        if report.static_solve {
            println!(
                "static solve      {} relaxation steps, {} corotational iterations, {} load step(s), residual {:.1e} of the load",
                report.static_relaxation_steps.unwrap_or(0),
                report.iterations_mean,
                report.static_load_steps.unwrap_or(1),
                report.static_residual.unwrap_or(f64::NAN)
            );
        } else {
            println!(
                "steps             {} ({}), {:.1} solver iterations/step, {} factorisations",
                report.steps, report.method, report.iterations_mean, report.refactorizations
            );
        }
        println!("max displacement  {:.6e} m", report.max_displacement_m);
        if let (Some(r), Some(t)) = (report.removed_voxels, report.triangles) {
            println!(
                "cut ({})    {r} voxels removed, {} faces severed, {t} surface triangles",
                report.cut_mode.as_deref().unwrap_or("?"),
                report.severed_faces.unwrap_or(0)
            );
            println!(
                "mass              {:.6} kg → {:.6} kg",
                report.mass_before_kg, report.mass_after_kg
            );
        }
        if let (Some(f), Some(m)) = (report.tool_force_n, report.tool_force_max_n) {
            println!(
                "tool force        [{:.4}, {:.4}, {:.4}] N at the end, {:.4} N at most",
                f[0], f[1], f[2], m
            );
        }
        if let (Some(p), Some(d)) = (report.probe_m, report.probe_displacement_m) {
            println!(
                "probe {:?} m → displacement [{:.6e}, {:.6e}, {:.6e}] m",
                p, d[0], d[1], d[2]
            );
        }
        for (k, t) in &report.timings {
            println!(
                "  {k:<14} median {:.3} ms  p99 {:.3} ms",
                t.median_ms, t.p99_ms
            );
        }
    }
    Ok(())
}

/// `steps` within the step count bound, or an error saying what asked for them.
fn check_steps(steps: u64, what: &str) -> anyhow::Result<u64> {
    incise_msgs::limits::STEPS
        .check(steps)
        .map_err(|e| anyhow::anyhow!("{what}: {e}"))?;
    Ok(steps)
}

/// `incise sim` with a tool path and/or a surface export.
fn sim_with_tool_path(scene: &incise_fem::Scene, a: &SimArgs) -> anyhow::Result<()> {
    use anyhow::Context;
    let path = match &a.tool_path {
        Some(p) => {
            if scene.tool().is_none() {
                anyhow::bail!(
                    "{}: --tool-path needs a [tool] in the scene",
                    scene.source.display()
                );
            }
            Some(incise_fem::toolpath::ToolPath::read(p)?)
        }
        None => None,
    };
    let pb = incise_bench::progress::progress_bar("building branched grid and surface");
    let t0 = std::time::Instant::now();
    let mut tissue = scene.tissue(&mut |d, t| {
        pb.set_length(t as u64);
        pb.set_position(d as u64);
    })?;
    pb.finish_and_clear();
    let build_s = t0.elapsed().as_secs_f64();
    let dt = tissue.sim.params.dt;
    let steps = match (a.steps, &path) {
        (Some(n), _) => check_steps(n, "--steps")?,
        (None, Some(p)) => {
            let n = (p.duration() / dt).ceil();
            let what = format!(
                "{}: the path ends at {} s, {n} steps of dt = {dt} s",
                a.tool_path.as_ref().unwrap().display(),
                p.duration()
            );
            // a float past u64 saturates: still over the bound
            check_steps(n as u64, &what)?
        }
        (None, None) => 100,
    };
    let mut series = CutSeries::new();
    let mass_before = tissue.sim.grid.mass();
    let far = incise_fem::tool::Pose::at(Vector3::repeat(1e9));
    for i in 0..steps {
        let pose = path
            .as_ref()
            .map(|p| p.at((i + 1) as f64 * dt))
            .unwrap_or(far);
        let st = tissue
            .step(pose)
            .with_context(|| format!("step {}", i + 1))?;
        series.record(&st, tissue.model().wrench.fixed_rows::<3>(0).norm());
    }
    if let Some(out) = &a.export_surface {
        let labels = &scene.volume.labels;
        tissue
            .surface
            .export(out, &|v| labels[v as usize])
            .with_context(|| format!("{}: cannot write the surface", out.display()))?;
    }
    let probe_displacement = match a.probe {
        Some(p) => Some(tissue.sim.probe(Vector3::from(p))?),
        None => None,
    };
    let mut timings = series.timings();
    let mut b = Series::new();
    b.record(build_s);
    timings.insert("build".into(), b.timing());
    let f = tissue.model().wrench.fixed_rows::<3>(0);
    let report = incise_msgs::SimReport {
        scene: scene.source.display().to_string(),
        steps,
        static_solve: false,
        static_residual: None,
        static_load_steps: None,
        static_relaxation_steps: None,
        method: scene.solver.method.name().into(),
        elements: tissue.sim.grid.elements.len(),
        dofs: tissue.sim.dofs(),
        max_displacement_m: tissue.sim.max_displacement(),
        probe_m: a.probe,
        probe_displacement_m: probe_displacement.map(|d| [d.x, d.y, d.z]),
        kinetic_energy_j: tissue.sim.kinetic_energy(),
        iterations_mean: series.iterations as f64 / steps.max(1) as f64,
        refactorizations: series.refactorizations,
        timings,
        removed_voxels: Some(tissue.removed_voxels),
        severed_faces: Some(tissue.severed_faces),
        cut_mode: Some(tissue.cut_mode.name().to_string()),
        mass_before_kg: mass_before,
        mass_after_kg: tissue.sim.grid.mass(),
        triangles: Some(tissue.surface.triangle_count()),
        tool_force_n: Some([f[0], f[1], f[2]]),
        tool_force_max_n: Some(series.max_force),
    };
    print_sim_report(&report, a.json)
}
