//! Helpers shared by the examples: command line, CSV and SVG figures.
#![allow(dead_code)]

pub mod mass_spring;

use plotters::prelude::*;
use std::error::Error;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// The `--out DIR` argument, or `default`.
pub fn out_dir(default: &str) -> PathBuf {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == "--out")
        .and_then(|i| args.get(i + 1))
        .map_or_else(|| PathBuf::from(default), PathBuf::from)
}

/// Writes columns of a sweep as CSV.
pub fn write_sweep_csv(
    path: &Path,
    parameter: &str,
    values: &[f64],
    columns: &[(&str, &Vec<f64>)],
) -> Result<(), Box<dyn Error>> {
    let mut text = String::from(parameter);
    for (name, _) in columns {
        write!(text, ",{name}")?;
    }
    text.push('\n');
    for (i, v) in values.iter().enumerate() {
        write!(text, "{v}")?;
        for (_, c) in columns {
            write!(text, ",{}", c[i])?;
        }
        text.push('\n');
    }
    std::fs::write(path, text)?;
    Ok(())
}

const STYLES: [RGBColor; 4] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
];

/// An SVG line plot of several series over the same abscissa, with a legend.
pub fn line_plot(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    x: &[f64],
    series: &[(&str, Vec<f64>)],
) -> Result<(), Box<dyn Error>> {
    let root = SVGBackend::new(path, (800, 500)).into_drawing_area();
    root.fill(&WHITE)?;
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for (_, ys) in series {
        for &y in ys.iter().filter(|y| y.is_finite()) {
            lo = lo.min(y);
            hi = hi.max(y);
        }
    }
    if !(lo.is_finite() && hi.is_finite()) {
        lo = 0.0;
        hi = 1.0;
    }
    let pad = 0.05 * (hi - lo).max(1e-12);
    let (x0, x1) = (x[0], x[x.len() - 1]);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(x0..x1, (lo - pad)..(hi + pad))?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .draw()?;
    for (i, (name, ys)) in series.iter().enumerate() {
        let color = STYLES[i % STYLES.len()];
        let style = ShapeStyle::from(&color).stroke_width(if i == 0 { 2 } else { 3 });
        let points: Vec<(f64, f64)> = x.iter().copied().zip(ys.iter().copied()).collect();
        if i % 2 == 1 {
            // Dashed for the second style so the plans differ in print too.
            chart
                .draw_series(DashedLineSeries::new(points, 8, 5, style))?
                .label(*name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
        } else {
            chart
                .draw_series(LineSeries::new(points, style))?
                .label(*name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
        }
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}
