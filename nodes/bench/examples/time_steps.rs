//! Time a scene's fem steps the way every `incise bench` reports them: median and tail over
//! many runs, and the machine they ran on.
//!
//! ```sh
//! cargo run --release -p incise-bench --example time_steps -- sphere 200
//! ```

use incise_bench::progress::{build_simulation, open_scene};
use incise_bench::stats::{machine, Series};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let scene = open_scene(&args.next().unwrap_or_else(|| "sphere".into()), None)?;
    let steps: usize = args.next().map_or(Ok(200), |s| s.parse())?;
    let (mut sim, build_s) = build_simulation(&scene)?;
    let mut step = Series::new();
    for _ in 0..steps {
        let st = sim.step()?;
        step.record(st.total());
    }
    let t = step.timing();
    println!(
        "{}: {} elements built in {build_s:.2} s; step median {:.3} ms, p99 {:.3} ms, max {:.3} ms ({steps} steps, {})",
        scene.source.display(),
        sim.grid.elements.len(),
        t.median_ms,
        t.p99_ms,
        t.max_ms,
        machine()
    );
    Ok(())
}
