//! PNG figures with plotters: learning curves with bands, line plots, scatter plots with
//! segments. Text needs a TrueType font at run time (plotters' pure-Rust `ab_glyph` backend
//! takes the font's bytes): `$PVE_FONT`, else DejaVu Sans from Debian's `fonts-dejavu-core`
//! (`./setup.sh deps` installs it). A missing font is an error, not a figure without labels.

use std::path::Path;
use std::sync::OnceLock;

use anyhow::{Context, Result, bail};
use plotters::prelude::*;

pub use plotters::style::RGBColor;

pub const FONT_ENV: &str = "PVE_FONT";
const FONT_PATHS: [&str; 2] =
    ["/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf", "/usr/share/fonts/TTF/DejaVuSans.ttf"];
const W: u32 = 900;
const H: u32 = 600;

/// Colours for up to eight series, in order.
pub const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

fn font() -> Result<()> {
    static FONT: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let candidates: Vec<String> = match std::env::var(FONT_ENV) {
            Ok(p) => vec![p],
            Err(_) => FONT_PATHS.iter().map(|s| s.to_string()).collect(),
        };
        let path = candidates.iter().find(|p| Path::new(p).exists()).ok_or_else(|| {
            format!(
                "no font for figure text: looked for {} (install Debian's fonts-dejavu-core, e.g. with \
                 ./setup.sh deps, or set {FONT_ENV} to a .ttf file)",
                candidates.join(", ")
            )
        })?;
        let bytes = std::fs::read(path).map_err(|e| format!("cannot read font {path}: {e}"))?;
        plotters::style::register_font("sans-serif", FontStyle::Normal, Box::leak(bytes.into_boxed_slice()))
            .map_err(|_| format!("{path} is not a TrueType/OpenType font"))
    })
    .clone()
    .map_err(|e| anyhow::anyhow!(e))
}

/// Draws into an RGB buffer with `draw`, then writes the PNG atomically.
fn render(
    path: &Path,
    draw: impl FnOnce(DrawingArea<BitMapBackend, plotters::coord::Shift>) -> Result<()>,
) -> Result<()> {
    font()?;
    let mut buf = vec![255u8; (W * H * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (W, H)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
        draw(root.clone()).with_context(|| format!("drawing {}", path.display()))?;
        root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    crate::io::png::write_png(path, W as usize, H as usize, &buf)
}

fn range(path: &Path, values: impl Iterator<Item = f64>) -> Result<(f64, f64)> {
    let (lo, hi) = crate::stats::min_max(values.filter(|v| v.is_finite()));
    if lo > hi {
        bail!("{}: nothing finite to plot", path.display());
    }
    let pad = if hi > lo { 0.05 * (hi - lo) } else { 0.5 * lo.abs().max(1.0) };
    Ok((lo - pad, hi + pad))
}

fn err<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow::anyhow!("{e}")
}

type Chart<'a, 'b> = ChartContext<
    'a,
    BitMapBackend<'b>,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;
type Root<'b> = DrawingArea<BitMapBackend<'b>, plotters::coord::Shift>;

/// A titled chart with axes and grid over the given ranges.
fn chart<'a, 'b>(
    root: &'a Root<'b>,
    title: &str,
    x: (f64, f64),
    y: (f64, f64),
    desc: (&str, &str),
) -> Result<Chart<'a, 'b>> {
    let mut chart = ChartBuilder::on(root)
        .caption(title, ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(x.0..x.1, y.0..y.1)
        .map_err(err)?;
    chart.configure_mesh().x_desc(desc.0).y_desc(desc.1).draw().map_err(err)?;
    Ok(chart)
}

/// A curve with two shaded bands around it (e.g. standard error inside, min-max outside).
pub struct Band {
    pub name: String,
    pub x: Vec<f64>,
    pub mean: Vec<f64>,
    pub inner: Vec<(f64, f64)>,
    pub outer: Vec<(f64, f64)>,
}

/// The paper's learning-curve figure: per series a mean line, an inner band and a lighter
/// outer band; `levels` are dashed horizontal reference lines (e.g. the optimal return).
pub fn bands(
    path: &Path,
    title: &str,
    x_desc: &str,
    y_desc: &str,
    series: &[Band],
    levels: &[(&str, f64)],
) -> Result<()> {
    let (x0, x1) = range(path, series.iter().flat_map(|b| b.x.iter().copied()))?;
    let ys = series.iter().flat_map(|b| b.outer.iter().flat_map(|&(a, c)| [a, c]).chain(b.mean.clone()));
    let (y0, y1) = range(path, ys.chain(levels.iter().map(|l| l.1)))?;
    render(path, |root| {
        let mut chart = chart(&root, title, (x0, x1), (y0, y1), (x_desc, y_desc))?;
        for (i, b) in series.iter().enumerate() {
            let c = PALETTE[i % PALETTE.len()];
            for (band, alpha) in [(&b.outer, 0.12), (&b.inner, 0.3)] {
                let mut poly: Vec<(f64, f64)> = b.x.iter().zip(band).map(|(&x, &(lo, _))| (x, lo)).collect();
                poly.extend(b.x.iter().zip(band).rev().map(|(&x, &(_, hi))| (x, hi)));
                chart.draw_series(std::iter::once(Polygon::new(poly, c.mix(alpha).filled()))).map_err(err)?;
            }
            chart
                .draw_series(LineSeries::new(b.x.iter().copied().zip(b.mean.iter().copied()), c.stroke_width(2)))
                .map_err(err)?
                .label(b.name.as_str())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
        }
        for (name, y) in levels {
            let dashes = DashedLineSeries::new([(x0, *y), (x1, *y)], 8, 5, BLACK.stroke_width(2));
            chart
                .draw_series(dashes)
                .map_err(err)?
                .label(*name)
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.stroke_width(2)));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .position(SeriesLabelPosition::LowerRight)
            .draw()
            .map_err(err)?;
        Ok(())
    })
}

/// A named polyline.
pub struct Line {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

/// Line plot of several series (NaN points are skipped).
pub fn lines(path: &Path, title: &str, x_desc: &str, y_desc: &str, series: &[Line]) -> Result<()> {
    let (x0, x1) = range(path, series.iter().flat_map(|l| l.points.iter().map(|p| p.0)))?;
    let (y0, y1) = range(path, series.iter().flat_map(|l| l.points.iter().map(|p| p.1)))?;
    render(path, |root| {
        let mut chart = chart(&root, title, (x0, x1), (y0, y1), (x_desc, y_desc))?;
        for (i, l) in series.iter().enumerate() {
            let c = PALETTE[i % PALETTE.len()];
            let pts: Vec<(f64, f64)> =
                l.points.iter().copied().filter(|p| p.0.is_finite() && p.1.is_finite()).collect();
            chart
                .draw_series(LineSeries::new(pts, c.stroke_width(2)))
                .map_err(err)?
                .label(l.name.as_str())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
        }
        chart.configure_series_labels().background_style(WHITE.mix(0.85)).border_style(BLACK).draw().map_err(err)?;
        Ok(())
    })
}

/// Scatter plot of coloured points, with optional black points and segments drawn on top
/// (a sequence and its velocity lines).
pub fn scatter(
    path: &Path,
    title: &str,
    axes: (&str, &str),
    points: &[(f64, f64, RGBColor)],
    overlay_points: &[(f64, f64)],
    segments: &[((f64, f64), (f64, f64))],
) -> Result<()> {
    let all = || {
        points
            .iter()
            .map(|p| (p.0, p.1))
            .chain(overlay_points.iter().copied())
            .chain(segments.iter().flat_map(|&(a, b)| [a, b]))
    };
    let (x0, x1) = range(path, all().map(|p| p.0))?;
    let (y0, y1) = range(path, all().map(|p| p.1))?;
    render(path, |root| {
        let mut chart = chart(&root, title, (x0, x1), (y0, y1), axes)?;
        chart.draw_series(points.iter().map(|&(x, y, c)| Circle::new((x, y), 2, c.filled()))).map_err(err)?;
        chart
            .draw_series(segments.iter().map(|&(a, b)| PathElement::new(vec![a, b], BLACK.stroke_width(1))))
            .map_err(err)?;
        chart.draw_series(overlay_points.iter().map(|&(x, y)| Circle::new((x, y), 3, BLACK.filled()))).map_err(err)?;
        Ok(())
    })
}

/// A named series of points over categories: (category index, value, error half-width).
pub struct Bars {
    pub name: String,
    pub points: Vec<(usize, f64, f64)>,
}

/// Values per category with error bars, the series side by side within a category, and a
/// dashed reference line at `level` (e.g. 1 for a ratio).
pub fn error_bars(
    path: &Path,
    title: &str,
    categories: &[String],
    y_desc: &str,
    series: &[Bars],
    level: f64,
) -> Result<()> {
    let (_, y1) = range(path, series.iter().flat_map(|b| b.points.iter().map(|p| p.1 + p.2)).chain([level]))?;
    let n = categories.len() as f64;
    let width = 0.6 / series.len().max(1) as f64;
    let x = move |s: usize, c: usize| c as f64 - 0.3 + width * (s as f64 + 0.5);
    render(path, |root| {
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(-0.5..n - 0.5, 0.0..y1)
            .map_err(err)?;
        let names = categories.to_vec();
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(categories.len() * 2 + 1)
            .x_label_formatter(&|v| {
                let i = v.round();
                if (v - i).abs() < 1e-6 && i >= 0.0 {
                    names.get(i as usize).cloned().unwrap_or_default()
                } else {
                    String::new()
                }
            })
            .y_desc(y_desc)
            .draw()
            .map_err(err)?;
        chart
            .draw_series(DashedLineSeries::new([(-0.5, level), (n - 0.5, level)], 6, 4, BLACK.stroke_width(1)))
            .map_err(err)?;
        for (s, b) in series.iter().enumerate() {
            let c = PALETTE[s % PALETTE.len()];
            let pts: Vec<&(usize, f64, f64)> = b.points.iter().filter(|p| p.1.is_finite()).collect();
            chart
                .draw_series(
                    pts.iter().map(|&&(ci, v, e)| {
                        ErrorBar::new_vertical(x(s, ci), (v - e).max(0.0), v, v + e, c.filled(), 8)
                    }),
                )
                .map_err(err)?
                .label(b.name.as_str())
                .legend(move |(x, y)| Circle::new((x + 10, y), 4, c.filled()));
            chart.draw_series(pts.iter().map(|&&(ci, v, _)| Circle::new((x(s, ci), v), 4, c.filled()))).map_err(err)?;
        }
        chart.configure_series_labels().background_style(WHITE.mix(0.85)).border_style(BLACK).draw().map_err(err)?;
        Ok(())
    })
}

/// Blue (0) -> red (1), the paper's reward colouring.
pub fn blue_red(t: f64) -> RGBColor {
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 };
    RGBColor((40.0 + 215.0 * t) as u8, (60.0 * (1.0 - (2.0 * t - 1.0).abs())) as u8 + 30, (255.0 * (1.0 - t)) as u8)
}
