//! PNG plots for benchmark reports (plotters, bitmap backend; text in DejaVu Sans through
//! ab_glyph, so no system font is needed).

use anyhow::{anyhow, Result};
use hdrhistogram::Histogram;
use plotters::prelude::*;
use std::path::Path;

fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // a static font always parses; a failure would only leave text out of the plots
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            dejavu::sans::regular(),
        );
    });
}

fn err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow!("{e}")
}

/// A chart with the title on top and room for the axes' labels.
fn builder<'a, 'b, DB: DrawingBackend>(
    root: &'a DrawingArea<DB, plotters::coord::Shift>,
    title: &'b str,
) -> ChartBuilder<'a, 'b, DB> {
    let mut b = ChartBuilder::on(root);
    b.caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(64);
    b
}

/// The series' labels in a box at the upper right.
fn legend<'a, DB: DrawingBackend + 'a, CT: plotters::coord::CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
) -> Result<()> {
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()
        .map_err(err)
}

/// Distinct colours for up to ten series.
pub const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// One latency distribution to draw (values in ns in the histogram).
pub struct CdfSeries<'a> {
    pub label: String,
    pub histogram: &'a Histogram<u64>,
    pub colour: RGBColor,
    /// Baselines are dashed.
    pub dashed: bool,
}

/// The latency distribution as a tail plot: x the latency (µs, log), y the fraction of samples
/// slower than x (log), so p50, p99, p99.9 sit at 0.5, 0.01, 0.001 and the tail is readable.
pub fn latency_cdf(path: &Path, title: &str, series: &[CdfSeries]) -> Result<()> {
    // whole or not at all: drawn to a temporary file (same extension: plotters picks the
    // format by it), renamed when complete
    incise_msgs::output::write_via(path, &[], anyhow::Error::from, |tmp| {
        draw_latency_cdf(tmp, title, series)
    })
}

fn draw_latency_cdf(path: &Path, title: &str, series: &[CdfSeries]) -> Result<()> {
    register_font();
    let curves: Vec<(&CdfSeries, Vec<(f64, f64)>)> = series
        .iter()
        .filter(|s| !s.histogram.is_empty())
        .map(|s| {
            let n = s.histogram.len() as f64;
            let pts = s
                .histogram
                .iter_recorded()
                .filter_map(|v| {
                    // samples above this value (the last value has none: not drawn on log y)
                    let above = n - v.percentile() / 100.0 * n;
                    (above >= 0.5).then(|| (v.value_iterated_to() as f64 * 1e-3, above / n))
                })
                .collect();
            (s, pts)
        })
        .collect();
    let (mut xmin, mut xmax) = (f64::INFINITY, 0.0f64);
    let mut ymin = 1.0f64;
    for (_, pts) in &curves {
        for &(x, y) in pts {
            xmin = xmin.min(x);
            xmax = xmax.max(x);
            ymin = ymin.min(y);
        }
    }
    if !xmin.is_finite() {
        (xmin, xmax) = (1.0, 10.0);
    }
    let xmin = (xmin * 0.8).max(0.01);
    let xmax = (xmax * 1.25).max(xmin * 10.0);
    let ymin = (ymin * 0.5).clamp(1e-7, 0.1);
    let root = BitMapBackend::new(path, (900, 560)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let mut chart = builder(&root, title)
        .build_cartesian_2d((xmin..xmax).log_scale(), (ymin..1.0f64).log_scale())
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("latency (µs)")
        .y_desc("fraction of samples slower")
        .y_label_formatter(&|y| format!("{y:.0e}"))
        .draw()
        .map_err(err)?;
    for (s, pts) in curves {
        let style = s.colour.stroke_width(2);
        let legend = move |(x, y): (i32, i32)| PathElement::new(vec![(x, y), (x + 20, y)], style);
        if s.dashed {
            chart
                .draw_series(DashedLineSeries::new(pts, 6, 4, style))
                .map_err(err)?
                .label(s.label.clone())
                .legend(legend);
        } else {
            chart
                .draw_series(LineSeries::new(pts, style))
                .map_err(err)?
                .label(s.label.clone())
                .legend(legend);
        }
    }
    legend(&mut chart)?;
    root.present().map_err(err)?;
    Ok(())
}

/// Values over time (one point per `step_s`), one line per series; log y.
pub fn over_time(
    path: &Path,
    title: &str,
    y_desc: &str,
    step_s: f64,
    series: &[(String, Vec<f64>)],
) -> Result<()> {
    incise_msgs::output::write_via(path, &[], anyhow::Error::from, |tmp| {
        draw_over_time(tmp, title, y_desc, step_s, series)
    })
}

fn draw_over_time(
    path: &Path,
    title: &str,
    y_desc: &str,
    step_s: f64,
    series: &[(String, Vec<f64>)],
) -> Result<()> {
    register_font();
    let len = series
        .iter()
        .map(|(_, v)| v.len())
        .max()
        .unwrap_or(0)
        .max(2);
    let (mut ymin, mut ymax) = (f64::INFINITY, 0.0f64);
    for (_, v) in series {
        for &y in v.iter().filter(|y| **y > 0.0) {
            ymin = ymin.min(y);
            ymax = ymax.max(y);
        }
    }
    if !ymin.is_finite() {
        (ymin, ymax) = (1.0, 10.0);
    }
    let (ymin, ymax) = ((ymin * 0.8).max(0.01), (ymax * 1.25).max(ymin * 10.0));
    let root = BitMapBackend::new(path, (900, 480)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let mut chart = builder(&root, title)
        .build_cartesian_2d(0.0..len as f64 * step_s, (ymin..ymax).log_scale())
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("time measured (s)")
        .y_desc(y_desc)
        .draw()
        .map_err(err)?;
    for (i, (label, v)) in series.iter().enumerate() {
        let style = PALETTE[i % PALETTE.len()].stroke_width(1);
        let pts: Vec<(f64, f64)> = v
            .iter()
            .enumerate()
            .filter(|(_, y)| **y > 0.0)
            .map(|(k, &y)| (k as f64 * step_s, y))
            .collect();
        chart
            .draw_series(LineSeries::new(pts, style))
            .map_err(err)?
            .label(label.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
    }
    legend(&mut chart)?;
    root.present().map_err(err)?;
    Ok(())
}

/// One point of a trade-off plot: its label, (x, y), and whether it is on the Pareto front.
pub struct TradePoint {
    pub label: String,
    pub x: f64,
    pub y: f64,
    pub front: bool,
}

/// A trade between two costs (both lower is better): each setting a labelled point, the Pareto
/// front's points filled and joined in x order; log y.
pub fn trade_off(
    path: &Path,
    title: &str,
    x_desc: &str,
    y_desc: &str,
    points: &[TradePoint],
) -> Result<()> {
    incise_msgs::output::write_via(path, &[], anyhow::Error::from, |tmp| {
        draw_trade_off(tmp, title, x_desc, y_desc, points)
    })
}

fn draw_trade_off(
    path: &Path,
    title: &str,
    x_desc: &str,
    y_desc: &str,
    points: &[TradePoint],
) -> Result<()> {
    register_font();
    let finite: Vec<&TradePoint> = points
        .iter()
        .filter(|p| p.x.is_finite() && p.y.is_finite() && p.y > 0.0)
        .collect();
    let (mut x0, mut x1, mut y0, mut y1) =
        (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, 0.0f64);
    for p in &finite {
        (x0, x1, y0, y1) = (x0.min(p.x), x1.max(p.x), y0.min(p.y), y1.max(p.y));
    }
    if finite.is_empty() {
        (x0, x1, y0, y1) = (0.0, 1.0, 1.0, 10.0);
    }
    let pad = ((x1 - x0) * 0.15).max(1.0);
    let root = BitMapBackend::new(path, (900, 560)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let mut chart = builder(&root, title)
        .build_cartesian_2d(
            x0 - pad..x1 + pad,
            ((y0 * 0.7).max(1e-3)..y1 * 1.5).log_scale(),
        )
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .draw()
        .map_err(err)?;
    let mut front: Vec<(f64, f64)> = finite
        .iter()
        .filter(|p| p.front)
        .map(|p| (p.x, p.y))
        .collect();
    front.sort_by(|a, b| a.0.total_cmp(&b.0));
    let blue = PALETTE[0];
    chart
        .draw_series(LineSeries::new(front, blue.stroke_width(2)))
        .map_err(err)?
        .label("Pareto front")
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], blue.stroke_width(2)));
    for p in &finite {
        let style = if p.front {
            blue.filled()
        } else {
            BLACK.stroke_width(1)
        };
        chart
            .draw_series(std::iter::once(Circle::new((p.x, p.y), 6, style)))
            .map_err(err)?;
        chart
            .draw_series(std::iter::once(Text::new(
                p.label.clone(),
                (p.x, p.y * 1.08),
                ("sans-serif", 14),
            )))
            .map_err(err)?;
    }
    legend(&mut chart)?;
    root.present().map_err(err)?;
    Ok(())
}
