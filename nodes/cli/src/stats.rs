//! Timing series → median / tail, through an HDR histogram (ns resolution, 3 significant digits).

use hdrhistogram::Histogram;
use incise_msgs::Timing;

pub struct Series {
    h: Histogram<u64>,
    sum: f64,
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
