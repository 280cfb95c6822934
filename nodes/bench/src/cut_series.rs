//! Runs with a tool: `incise sim --tool-path`, `--export-surface`, and the scripted cut of
//! `incise bench sim --cut`.

use crate::stats::Series;
use incise_fem::tissue::CutStepStats;
use incise_msgs::{ModelChange, Timing};
use std::collections::{BTreeMap, VecDeque};

/// The longest lag between two contact-model refreshes compared, steps.
pub const MODEL_LAGS: u64 = 8;

/// Per-phase series of cutting steps.
pub struct CutSeries {
    series: BTreeMap<&'static str, Series>,
    pub iterations: usize,
    pub refactorizations: u64,
    pub max_force: f64,
    pub topology_changes: u64,
    /// The largest relative residual a step's linear solve left.
    pub residual_max: f64,
    /// The contact model's stiffness at its last refreshes (step, K by columns), and the
    /// relative changes to each new one by their lag in steps.
    models: VecDeque<(u64, [f64; 36])>,
    model_changes: BTreeMap<u64, Vec<f64>>,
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
            models: VecDeque::new(),
            model_changes: BTreeMap::new(),
        }
    }
    /// A contact-model refresh at `step` gave stiffness `k` (6×6 by columns): its relative
    /// change from each refresh of the last [`MODEL_LAGS`] steps.
    pub fn record_model(&mut self, step: u64, k: &[f64; 36]) {
        // (a step before an earlier record's — not how the bench calls it — starts afresh)
        self.models
            .retain(|(s, _)| *s <= step && step - s <= MODEL_LAGS);
        let norm = |d: &mut dyn Iterator<Item = f64>| d.map(|x| x * x).sum::<f64>().sqrt();
        let nk = norm(&mut k.iter().copied());
        for (s, old) in &self.models {
            if nk > 0.0 && *s < step {
                let d = norm(&mut k.iter().zip(old).map(|(a, b)| a - b));
                self.model_changes.entry(step - s).or_default().push(d / nk);
            }
        }
        self.models.push_back((step, *k));
    }
    /// Per lag: the relative changes' median, p90 (nearest rank) and maximum.
    pub fn model_change(&self) -> Vec<ModelChange> {
        self.model_changes
            .iter()
            .map(|(&lag, v)| {
                let mut v = v.clone();
                v.sort_by(f64::total_cmp);
                let rank = |q: f64| v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
                ModelChange {
                    lag_steps: lag,
                    samples: v.len(),
                    median: rank(0.5),
                    p90: rank(0.9),
                    max: v[v.len() - 1],
                }
            })
            .collect()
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The change between refreshes by their lag: K, then 1.1 K one step later, then K again two
    /// steps after that (lags 1, 2 and 3), and nothing past `MODEL_LAGS`.
    #[test]
    fn model_changes_are_relative_and_binned_by_lag() {
        let mut k = [0.0; 36];
        for i in 0..6 {
            k[7 * i] = 1.0 + i as f64;
        }
        let k11 = k.map(|x| 1.1 * x);
        let mut s = CutSeries::new();
        s.record_model(10, &k);
        s.record_model(11, &k11);
        s.record_model(13, &k);
        s.record_model(13 + MODEL_LAGS + 1, &k11);
        let c = s.model_change();
        let lags: Vec<(u64, usize)> = c.iter().map(|m| (m.lag_steps, m.samples)).collect();
        assert_eq!(lags, vec![(1, 1), (2, 1), (3, 1)]);
        // ‖1.1 K − K‖ / ‖1.1 K‖ = 0.1 / 1.1; ‖K − 1.1 K‖ / ‖K‖ = 0.1; K against K: 0
        assert!((c[0].median - 0.1 / 1.1).abs() < 1e-12, "{c:?}");
        assert!((c[1].median - 0.1).abs() < 1e-12, "{c:?}");
        assert_eq!(c[2].median, 0.0);
    }
}
