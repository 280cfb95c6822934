//! Runs with a tool: `incise sim --tool-path`, `--export-surface`, and the scripted cut of
//! `incise bench sim --cut`.

use crate::stats::Series;
use incise_fem::tissue::CutStepStats;
use incise_msgs::Timing;
use std::collections::BTreeMap;

/// Per-phase series of cutting steps.
pub struct CutSeries {
    series: BTreeMap<&'static str, Series>,
    pub iterations: usize,
    pub refactorizations: u64,
    pub max_force: f64,
    pub topology_changes: u64,
    /// The largest relative residual a step's linear solve left.
    pub residual_max: f64,
}

impl Default for CutSeries {
    fn default() -> Self {
        Self::new()
    }
}

impl CutSeries {
    pub fn new() -> Self {
        Self {
            series: BTreeMap::new(),
            iterations: 0,
            refactorizations: 0,
            max_force: 0.0,
            topology_changes: 0,
            residual_max: 0.0,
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
            self.series.entry(k).or_default().record(v);
        }
        self.iterations += f.solve_stats.iterations;
        self.refactorizations += f.solve_stats.refactored as u64;
        self.residual_max = self.residual_max.max(f.solve_stats.residual);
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
