//! The code behind desens's examples, compiled once for all of them: test case I
//! ([`mass_spring`], [`mass_spring_range`]), test case II ([`flexible_link`]), and the helpers
//! they share (command line, CSV and SVG figures).
#![allow(dead_code)]

pub mod flexible_link;
pub mod flexible_link_range;
pub mod mass_spring;
pub mod mass_spring_range;

use plotters::prelude::*;
use std::cell::RefCell;
use std::error::Error;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

thread_local! {
    /// The findings of the run on this thread, while [`capture`] collects them.
    static REPORT: RefCell<Option<String>> = const { RefCell::new(None) };
}

/// Prints one line of findings (stdout), or appends it to the report that [`capture`] is
/// collecting on this thread: test cases that run side by side keep their findings apart.
pub fn report(line: std::fmt::Arguments<'_>) {
    REPORT.with(|r| match r.borrow_mut().as_mut() {
        Some(buffer) => {
            let _ = writeln!(buffer, "{line}");
        }
        None => println!("{line}"),
    });
}

/// [`report`] with `format!` arguments.
#[macro_export]
macro_rules! say {
    ($($arg:tt)*) => {
        $crate::report(format_args!($($arg)*))
    };
}

/// Runs `f` with its findings collected instead of printed, and returns them with its value.
pub fn capture<T>(f: impl FnOnce() -> T) -> (T, String) {
    let previous = REPORT.with(|r| r.replace(Some(String::new())));
    let value = f();
    let text = REPORT.with(|r| r.replace(previous)).unwrap_or_default();
    (value, text)
}

/// The examples' command line (parsed with clap, like the `desens` tool's).
#[derive(Debug, clap::Parser)]
struct ExampleArgs {
    /// Directory for the CSV files and figures.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Test case II: also run the robust smoothed-friction ε-chain (slow: several minutes).
    #[arg(long)]
    smoothed_robust: bool,
    /// Test case II: also run the robust direct method with all four S(tf) = 0 (it does not
    /// converge; about 5 s).
    #[arg(long)]
    link_full_conditions: bool,
    /// Test case II: leave out the range study over c ∈ [3, 7] (copies of the link planned on
    /// the exact plant; about 30 s of the run).
    #[arg(long)]
    no_link_range: bool,
}

/// What an example run is asked for: the output directory and test case II's options.
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// Where the results go.
    pub out: PathBuf,
    /// Test case II's options.
    pub link: flexible_link::LinkOptions,
}

/// The command line, with `default` as the output directory when `--out` is not given.
/// `--help` prints the usage; an unknown argument is an error (status 2).
pub fn options(default: &str) -> RunOptions {
    let args = <ExampleArgs as clap::Parser>::parse();
    RunOptions {
        out: args.out.unwrap_or_else(|| PathBuf::from(default)),
        link: flexible_link::LinkOptions {
            smoothed_robust: args.smoothed_robust,
            full_conditions: args.link_full_conditions,
            range: !args.no_link_range,
        },
    }
}

/// Names an example's output folder may already hold and be replaced: what `desens` writes
/// (`desens::output::KNOWN`), the test cases' folders, CSV files, figures and JSON summaries.
fn example_file(name: &str) -> bool {
    desens::output::known(name)
        || name == "cart_friction"
        || [".csv", ".svg", ".json"].iter().any(|e| name.ends_with(e))
}

/// Runs `f` on a staging folder beside `out` and swaps it in as `out` when `f` succeeds, with
/// `desens`'s all-or-nothing output folders (`desens::output`): a failed run's files go to
/// `out/failed/` and leave the rest of `out` as it was, a run that is interrupted or killed
/// leaves `out` as it was, and a second run into the same folder is refused while the first is
/// writing. `command` goes into the folder's `manifest.json`.
pub fn staged<T>(
    out: &Path,
    command: &str,
    f: impl FnOnce(&Path) -> Result<T, Box<dyn Error>>,
) -> Result<T, Box<dyn Error>> {
    desens::output::install_signal_handlers();
    let target = desens::output::Target::prepare_with(out, example_file)?;
    let staging = target.staging()?;
    match f(staging.path()) {
        Ok(value) => {
            staging.commit_tree(command, "ok")?;
            Ok(value)
        }
        Err(e) => {
            let failed = staging.commit_tree_failed(command)?;
            Err(format!(
                "{e} (nothing in {} was replaced; this run's files are in {})",
                out.display(),
                failed.display()
            )
            .into())
        }
    }
}

/// The `--out DIR` argument, or `default` (see [`options`]).
pub fn out_dir(default: &str) -> PathBuf {
    options(default).out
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

/// Like [`line_plot`], with a logarithmic ordinate (non-positive values are clipped to `floor`).
pub fn line_plot_log(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    x: &[f64],
    series: &[(&str, Vec<f64>)],
    floor: f64,
) -> Result<(), Box<dyn Error>> {
    let root = SVGBackend::new(path, (800, 500)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut hi = floor * 10.0;
    for (_, ys) in series {
        for &y in ys.iter().filter(|y| y.is_finite()) {
            hi = hi.max(y);
        }
    }
    let (x0, x1) = (x[0], x[x.len() - 1]);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(80)
        .build_cartesian_2d(x0..x1, (floor..hi * 2.0).log_scale())?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .y_label_formatter(&|v| format!("{v:.0e}"))
        .draw()?;
    for (i, (name, ys)) in series.iter().enumerate() {
        let color = PALETTE[i % PALETTE.len()];
        let style = ShapeStyle::from(&color).stroke_width(if i % 2 == 0 { 2 } else { 3 });
        let points: Vec<(f64, f64)> = x
            .iter()
            .copied()
            .zip(ys.iter().map(|&y| if y > floor { y } else { floor }))
            .collect();
        if i % 2 == 1 {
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
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

/// Eight distinguishable colours (the first four are those of [`line_plot`]).
const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(23, 190, 207),
    RGBColor(140, 86, 75),
    RGBColor(127, 127, 127),
];

/// A colour map close to matplotlib's viridis, `s ∈ [0, 1]`.
fn viridis(s: f64) -> RGBColor {
    const STOPS: [(f64, f64, f64); 5] = [
        (68.0, 1.0, 84.0),
        (59.0, 82.0, 139.0),
        (33.0, 145.0, 140.0),
        (94.0, 201.0, 98.0),
        (253.0, 231.0, 37.0),
    ];
    let s = if s.is_finite() {
        s.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let x = s * (STOPS.len() - 1) as f64;
    let i = (x.floor() as usize).min(STOPS.len() - 2);
    let f = x - i as f64;
    let lerp = |a: f64, b: f64| (a + f * (b - a)).round() as u8;
    let (a, b) = (STOPS[i], STOPS[i + 1]);
    RGBColor(lerp(a.0, b.0), lerp(a.1, b.1), lerp(a.2, b.2))
}

/// An SVG heat map: `z[i][j]` at abscissa `x[i]` and ordinate `y[j]` (cell centres, uniform
/// grids), coloured on `[0, z_max]` with a labelled colour bar.
#[allow(clippy::too_many_arguments)]
pub fn heat_map(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    z_label: &str,
    x: &[f64],
    y: &[f64],
    z: &[Vec<f64>],
    z_max: f64,
) -> Result<(), Box<dyn Error>> {
    let root = SVGBackend::new(path, (860, 520)).into_drawing_area();
    root.fill(&WHITE)?;
    let (main, bar) = root.split_horizontally(740);
    let half = |v: &[f64]| {
        if v.len() > 1 {
            0.5 * (v[1] - v[0])
        } else {
            0.5
        }
    };
    let (hx, hy) = (half(x), half(y));
    let mut chart = ChartBuilder::on(&main)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(
            (x[0] - hx)..(x[x.len() - 1] + hx),
            (y[0] - hy)..(y[y.len() - 1] + hy),
        )?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .draw()?;
    let z_max = if z_max > 0.0 { z_max } else { 1.0 };
    chart.draw_series(x.iter().enumerate().flat_map(|(i, &xi)| {
        y.iter().enumerate().map(move |(j, &yj)| {
            Rectangle::new(
                [(xi - hx, yj - hy), (xi + hx, yj + hy)],
                viridis(z[i][j] / z_max).filled(),
            )
        })
    }))?;
    let mut colour_bar = ChartBuilder::on(&bar)
        .margin_top(40)
        .margin_bottom(57)
        .margin_right(10)
        .y_label_area_size(60)
        .caption(z_label, ("sans-serif", 14))
        .build_cartesian_2d(0.0..1.0, 0.0..z_max)?;
    colour_bar
        .configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .y_label_formatter(&|v| format!("{v:.2}"))
        .draw()?;
    let steps = 100;
    colour_bar.draw_series((0..steps).map(|k| {
        let (a, b) = (k as f64 / steps as f64, (k + 1) as f64 / steps as f64);
        Rectangle::new(
            [(0.0, a * z_max), (1.0, b * z_max)],
            viridis(0.5 * (a + b)).filled(),
        )
    }))?;
    root.present()?;
    Ok(())
}
