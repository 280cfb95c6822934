//! Runs with a tool: `incise sim --tool-path`, `--export-surface`, and the scripted cut of
//! `incise bench sim --cut`.

use crate::stats::Series;
use incise_fem::cut::{CutStepStats, Tissue};
use incise_fem::tool::Pose;
use incise_msgs::Timing;
use nalgebra::Vector3;
use std::collections::BTreeMap;

/// Per-phase series of cutting steps.
pub struct CutSeries {
    series: BTreeMap<&'static str, Series>,
    pub iterations: usize,
    pub refactorizations: u64,
    pub max_force: f64,
    pub topology_changes: u64,
}

impl CutSeries {
    pub fn new() -> Self {
        Self {
            series: BTreeMap::new(),
            iterations: 0,
            refactorizations: 0,
            max_force: 0.0,
            topology_changes: 0,
        }
    }
    pub fn record(&mut self, st: &CutStepStats, force: f64) {
        let f = &st.fem_stats;
        for (k, v) in [
            ("embed", st.embed),
            ("collision", st.collision),
            ("fem", st.fem),
            ("solve", f.solve),
            ("propagation", st.propagation),
            ("grid_update", st.grid_update),
            ("remesh", st.remesh),
            ("contact_model", st.contact_model),
            ("step", st.total()),
        ] {
            self.series.entry(k).or_insert_with(Series::new).record(v);
        }
        self.iterations += f.solve_stats.iterations;
        self.refactorizations += f.solve_stats.refactored as u64;
        self.max_force = self.max_force.max(force);
        self.topology_changes += st.topology_changed as u64;
    }
    pub fn timings(&self) -> BTreeMap<String, Timing> {
        self.series
            .iter()
            .map(|(k, s)| (k.to_string(), s.timing()))
            .collect()
    }
}

/// World-frame bounding box of the body's non-empty voxel centres.
pub fn body_bounds(t: &Tissue) -> (Vector3<f64>, Vector3<f64>) {
    let g = &t.sim.grid;
    let (mut lo, mut hi) = (
        Vector3::repeat(f64::INFINITY),
        Vector3::repeat(f64::NEG_INFINITY),
    );
    for (i, &e) in g.voxel_element.iter().enumerate() {
        if e != incise_fem::grid::NONE {
            let w = t.voxel_centre_world(i);
            lo = lo.inf(&w);
            hi = hi.sup(&w);
        }
    }
    (lo, hi)
}

pub use incise_devsim::scripted_cut;

/// `incise sim` with a tool path and/or a surface export.
pub fn run(scene: &incise_fem::Scene, a: &crate::commands::SimArgs) -> anyhow::Result<()> {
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
    let pb = crate::commands::progress_bar("building branched grid and surface");
    let t0 = std::time::Instant::now();
    let mut tissue = scene.tissue(&mut |d, t| {
        pb.set_length(t as u64);
        pb.set_position(d as u64);
    })?;
    pb.finish_and_clear();
    let build_s = t0.elapsed().as_secs_f64();
    let dt = tissue.sim.params.dt;
    let steps = a.steps.unwrap_or_else(|| {
        path.as_ref()
            .map(|p| (p.duration() / dt).ceil() as u64)
            .unwrap_or(100)
    });
    let mut series = CutSeries::new();
    let far = Pose::at(Vector3::repeat(1e9));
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
        triangles: Some(tissue.surface.triangle_count()),
        tool_force_n: Some([f[0], f[1], f[2]]),
        tool_force_max_n: Some(series.max_force),
    };
    crate::commands::print_sim_report(&report, a.json)
}
