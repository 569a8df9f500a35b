//! The learning curve as a PNG: evaluation return against env steps, with a ±1 std band.

use std::path::Path;

use anyhow::Context;
use plotters::prelude::*;

/// Registers DejaVu Sans for labels if the system has it; without it the plot has no text
/// (plotters' pure-Rust text needs a font file, and none is bundled).
fn font_available() -> bool {
    use std::sync::OnceLock;
    static OK: OnceLock<bool> = OnceLock::new();
    *OK.get_or_init(|| {
        let candidates = [
            "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/TTF/DejaVuSans.ttf",
            "/usr/share/fonts/dejavu/DejaVuSans.ttf",
        ];
        candidates.iter().find_map(|p| std::fs::read(p).ok()).is_some_and(|bytes| {
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok()
        })
    })
}

/// One curve: `(step, mean, std)` points.
pub struct Curve<'a> {
    pub label: &'a str,
    pub points: Vec<(f64, f64, f64)>,
}

pub fn learning_curves(path: &Path, title: &str, curves: &[Curve]) -> anyhow::Result<()> {
    curves_png(path, title, "eval return", curves)
}

/// Curves of any quantity against env steps, each with a ±1 std band.
pub fn curves_png(path: &Path, title: &str, y_label: &str, curves: &[Curve]) -> anyhow::Result<()> {
    let all: Vec<&(f64, f64, f64)> = curves.iter().flat_map(|c| &c.points).collect();
    if all.is_empty() {
        anyhow::bail!("no points to plot for {}", path.display());
    }
    let x_max = all.iter().map(|p| p.0).fold(1.0, f64::max);
    let y_min = all.iter().map(|p| p.1 - p.2).fold(f64::INFINITY, f64::min);
    let y_max = all.iter().map(|p| p.1 + p.2).fold(f64::NEG_INFINITY, f64::max);
    let range = y_max - y_min;
    let pad = if range > 0.0 { range * 0.08 } else { (y_max.abs() * 0.1).max(0.1) };
    let text = font_available();
    let root = BitMapBackend::new(path, (900, 560)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut builder = ChartBuilder::on(&root);
    builder.margin(20).x_label_area_size(if text { 40 } else { 10 }).y_label_area_size(if text { 60 } else { 10 });
    if text {
        builder.caption(title, ("sans-serif", 22));
    }
    let mut chart = builder.build_cartesian_2d(0.0..x_max, (y_min - pad)..(y_max + pad))?;
    let mut mesh = chart.configure_mesh();
    if text {
        mesh.x_desc("env steps")
            .y_desc(y_label)
            .label_style(("sans-serif", 14))
            .x_label_formatter(&|x| if *x >= 1000.0 { format!("{:.0}k", x / 1000.0) } else { format!("{x:.0}") })
            .y_label_formatter(&|y| if y.abs() >= 10.0 || *y == 0.0 { format!("{y:.0}") } else { format!("{y:.2}") });
    } else {
        mesh.disable_x_axis().disable_y_axis();
    }
    mesh.draw()?;
    for (i, c) in curves.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        let mut band: Vec<(f64, f64)> = c.points.iter().map(|p| (p.0, p.1 + p.2)).collect();
        band.extend(c.points.iter().rev().map(|p| (p.0, p.1 - p.2)));
        chart.draw_series(std::iter::once(Polygon::new(band, color.mix(0.2).filled())))?;
        let line = chart.draw_series(LineSeries::new(c.points.iter().map(|p| (p.0, p.1)), color.stroke_width(2)))?;
        if text {
            line.label(c.label).legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], color.stroke_width(2)));
        }
    }
    if text {
        // Upper left: the end of a learning curve, where the final returns are, stays visible.
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
    }
    root.present().with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}
