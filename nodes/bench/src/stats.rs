//! Timing series → median / tail, through an HDR histogram (ns resolution, 3 significant digits).

use hdrhistogram::Histogram;
use incise_fem::StepStats;
use incise_msgs::Timing;
use std::collections::BTreeMap;

pub struct Series {
    h: Histogram<u64>,
    sum: f64,
}

impl Default for Series {
    fn default() -> Self {
        Self::new()
    }
}

impl Series {
    pub fn new() -> Self {
        Self {
            h: Histogram::new_with_bounds(1, 3_600_000_000_000, 3).expect("valid bounds"),
            sum: 0.0,
        }
    }
    /// Record a duration in seconds.
    pub fn record(&mut self, seconds: f64) {
        let ns = (seconds * 1e9).round().max(1.0) as u64;
        self.h.saturating_record(ns);
        self.sum += seconds;
    }
    pub fn timing(&self) -> Timing {
        let ms = |q: f64| self.h.value_at_quantile(q) as f64 * 1e-6;
        let n = self.h.len();
        Timing {
            median_ms: ms(0.5),
            p90_ms: ms(0.9),
            p99_ms: ms(0.99),
            max_ms: self.h.max() as f64 * 1e-6,
            mean_ms: if n > 0 {
                self.sum * 1e3 / n as f64
            } else {
                0.0
            },
            samples: n,
        }
    }
}

/// "model name (N cores)" from /proc/cpuinfo, for reports.
pub fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    format!(
        "{cpu} ({cores} cores visible), {} {}",
        std::env::consts::OS,
        std::env::consts::ARCH
    )
}

/// Per-phase series of simulation steps, with solver counters.
pub struct StepSeries {
    fem: Series,
    solve: Series,
    integrate: Series,
    step: Series,
    pub iterations: usize,
    pub refactorizations: u64,
    /// The largest relative residual a step's linear solve left.
    pub residual_max: f64,
}

impl Default for StepSeries {
    fn default() -> Self {
        Self::new()
    }
}

impl StepSeries {
    pub fn new() -> Self {
        Self {
            fem: Series::new(),
            solve: Series::new(),
            integrate: Series::new(),
            step: Series::new(),
            iterations: 0,
            refactorizations: 0,
            residual_max: 0.0,
        }
    }
    pub fn record(&mut self, st: &StepStats) {
        self.residual_max = self.residual_max.max(st.solve_stats.residual);
        self.fem.record(st.fem);
        self.solve.record(st.solve);
        self.integrate.record(st.integrate);
        self.step.record(st.total());
        self.iterations += st.solve_stats.iterations;
        self.refactorizations += st.solve_stats.refactored as u64;
    }
    /// `fem`, `solve`, `integrate` (not the whole step).
    pub fn phases(&self) -> BTreeMap<String, Timing> {
        [
            ("fem", &self.fem),
            ("solve", &self.solve),
            ("integrate", &self.integrate),
        ]
        .into_iter()
        .map(|(k, s)| (k.to_string(), s.timing()))
        .collect()
    }
    pub fn step(&self) -> Timing {
        self.step.timing()
    }
}

/// p50 / p90 / p99 / p99.9 / max (and the sample count) of a histogram, values × `scale`, as JSON.
pub fn percentiles(h: &Histogram<u64>, scale: f64) -> serde_json::Value {
    serde_json::json!({
        "p50": h.value_at_quantile(0.5) as f64 * scale, "p90": h.value_at_quantile(0.9) as f64 * scale, "p99": h.value_at_quantile(0.99) as f64 * scale,
        "p999": h.value_at_quantile(0.999) as f64 * scale, "max": h.max() as f64 * scale, "samples": h.len(),
    })
}

/// A histogram as `[[value, count], …]` (what a node hands its parent to merge).
pub fn histogram_to_json(h: &Histogram<u64>) -> serde_json::Value {
    serde_json::Value::Array(
        h.iter_recorded()
            .map(|v| serde_json::json!([v.value_iterated_to(), v.count_at_value()]))
            .collect(),
    )
}

/// Add `[[value, count], …]` into `h`; false when the JSON is not of that shape.
pub fn histogram_add_json(h: &mut Histogram<u64>, v: &serde_json::Value) -> bool {
    let Some(rows) = v.as_array() else {
        return false;
    };
    for r in rows {
        match (r[0].as_u64(), r[1].as_u64()) {
            (Some(value), Some(n)) => {
                let _ = h.record_n(value.max(1), n);
            }
            _ => return false,
        }
    }
    true
}

/// CPU seconds a process has used (user + system), from /proc.
pub fn cpu_seconds(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // the command may hold spaces and parentheses: fields start after the last ')'
    let rest = &stat[stat.rfind(')')? + 1..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let (u, s) = (
        f.get(11)?.parse::<f64>().ok()?,
        f.get(12)?.parse::<f64>().ok()?,
    );
    // SAFETY: sysconf has no preconditions
    let tck = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
    Some((u + s) / tck)
}

/// A memory line of `/proc/PID/status` (`VmRSS`, `VmHWM`, …), MiB.
pub fn proc_status_mib(pid: u32, key: &str) -> Option<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status
        .lines()
        .find(|l| l.strip_prefix(key).is_some_and(|r| r.starts_with(':')))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}
