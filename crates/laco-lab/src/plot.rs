//! Curves as PNG, drawn with `plotters` into an RGB buffer and written by tiny-skia's PNG
//! encoder: losses on a log axis ([`loss_png`]) and experiment results on a linear one
//! with error bars ([`curve_png`]). Labels use an embedded font (a subset of DejaVu Sans,
//! `fonts/`), so no system font is needed. The legend sits in its own column right of the
//! plot, so it never covers data.

use plotters::coord::Shift;
use plotters::coord::CoordTranslate;
use plotters::prelude::*;
use plotters::style::FontStyle;

/// One curve: a label, an RGB colour and (x, y) points.
pub struct Series<'a> {
    pub label: &'a str,
    pub rgb: (u8, u8, u8),
    pub points: Vec<(f64, f64)>,
    /// Draw as dots instead of a line.
    pub dots: bool,
    /// Per point, half the height of an error bar (e.g. the standard deviation over
    /// seeds); empty for none.
    pub spread: Vec<f64>,
}

/// Why a plot was not drawn.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("cannot allocate the image")]
    Allocate,
    #[error("nothing to plot")]
    Empty,
    #[error("the plot's font: {0}")]
    Font(String),
    #[error("drawing: {0}")]
    Draw(String),
    #[error("{}: {message}", path.display())]
    Write { path: std::path::PathBuf, message: String },
}

/// DejaVu Sans, ASCII and the few symbols the labels use (±, ×, µ, ρ, dashes); its
/// licence is `fonts/DejaVu-LICENSE`.
static FONT: &[u8] = include_bytes!("../fonts/DejaVuSans-subset.ttf");
const FAMILY: &str = "sans-serif";
const SIZE: (u32, u32) = (1080, 600);
/// The legend's column, pixels.
const LEGEND_W: u32 = 240;

fn register_font() -> Result<(), PlotError> {
    static DONE: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    DONE.get_or_init(|| plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).map_err(|_| "not a TrueType font".to_string()))
        .clone()
        .map_err(PlotError::Font)
}

fn draw_err<E: std::fmt::Debug>(e: E) -> PlotError {
    PlotError::Draw(format!("{e:?}"))
}

/// Renders the series on a log-scale y axis (losses, points ≤ 0 left out) and writes `path`.
pub fn loss_png(path: &std::path::Path, title: &str, x_label: &str, y_label: &str, series: &[Series]) -> Result<(), PlotError> {
    // Series with nothing to draw (a task this run did not train) stay out of the legend.
    let positive: Vec<Series> = series
        .iter()
        .map(|s| Series { label: s.label, rgb: s.rgb, points: s.points.iter().copied().filter(|p| p.1 > 0.0 && p.0.is_finite() && p.1.is_finite()).collect(), dots: s.dots, spread: Vec::new() })
        .filter(|s| !s.points.is_empty())
        .collect();
    let (x0, x1, y0, y1) = data_range(&positive, false).ok_or(PlotError::Empty)?;
    let (lo, hi) = (y0 / 1.25, y1 * 1.25);
    let y_ticks = log_ticks(lo, hi);
    write_png(path, |area| {
        let mut chart = builder(area, title).build_cartesian_2d(x0..x1, (lo..hi).log_scale().with_key_points(y_ticks)).map_err(draw_err)?;
        let fmt = |v: &f64| fmt_tick(*v);
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(y_label)
            .label_style((FAMILY, 16))
            .axis_desc_style((FAMILY, 18))
            .x_label_formatter(&fmt)
            .y_label_formatter(&|v: &f64| format!("{v:.3}").trim_end_matches('0').trim_end_matches('.').to_string())
            .light_line_style(TRANSPARENT)
            .draw()
            .map_err(draw_err)?;
        for s in &positive {
            draw_series(&mut chart, s)?;
        }
        Ok(())
    }, &positive)
}

/// Renders the series on a linear y axis (from min(0, lowest)) with their error bars and
/// writes `path`; the x axis is labelled at `x_ticks` (e.g. the swept values), or at round
/// steps when empty.
pub fn curve_png(path: &std::path::Path, title: &str, x_label: &str, y_label: &str, series: &[Series], x_ticks: &[f64]) -> Result<(), PlotError> {
    let (x0, x1, y0, y1) = data_range(series, true).ok_or(PlotError::Empty)?;
    let lo = y0.min(0.0);
    let hi = if y1 - lo < 1e-9 { lo + 1.0 } else { y1 + 0.05 * (y1 - lo) };
    let pad = if x1 - x0 < 1e-9 { 1.0 } else { 0.03 * (x1 - x0) };
    let ticks = x_ticks.to_vec();
    write_png(path, |area| {
        let mut chart = builder(area, title).build_cartesian_2d((x0 - pad)..(x1 + pad), lo..hi).map_err(draw_err)?;
        let mut mesh = chart.configure_mesh();
        let fmt = |v: &f64| fmt_tick(*v);
        mesh.x_desc(x_label).y_desc(y_label).label_style((FAMILY, 16)).axis_desc_style((FAMILY, 18)).y_label_formatter(&fmt).light_line_style(TRANSPARENT);
        let at_ticks = |v: &f64| ticks.iter().find(|t| (**t - *v).abs() < 1e-9 * (1.0 + t.abs())).map(|t| fmt_tick(*t)).unwrap_or_default();
        if ticks.is_empty() {
            mesh.x_label_formatter(&fmt).draw().map_err(draw_err)?;
        } else {
            // Plotters places labels at round values; ask for many, name only the swept ones
            // and mark those alone.
            mesh.x_labels(400).x_label_formatter(&at_ticks).disable_x_mesh().set_tick_mark_size(LabelAreaPosition::Bottom, 0).draw().map_err(draw_err)?;
            let y = chart.y_range();
            let (y_lo, span) = (y.start, y.end - y.start);
            chart.draw_series(ticks.iter().map(|&t| PathElement::new(vec![(t, y_lo), (t, y_lo + 0.015 * span)], BLACK.stroke_width(1)))).map_err(draw_err)?;
        }
        for s in series {
            draw_series(&mut chart, s)?;
            let color = RGBColor(s.rgb.0, s.rgb.1, s.rgb.2);
            let bars = s.points.iter().zip(&s.spread).filter(|(_, d)| **d > 0.0).map(|(&(x, y), &d)| ErrorBar::new_vertical(x, y - d, y, y + d, color.stroke_width(2), 10));
            chart.draw_series(bars).map_err(draw_err)?;
        }
        Ok(())
    }, series)
}

fn builder<'a, 'b>(area: &'a DrawingArea<BitMapBackend<'b>, Shift>, title: &str) -> ChartBuilder<'a, 'b, BitMapBackend<'b>> {
    let mut b = ChartBuilder::on(area);
    b.caption(title, (FAMILY, 22)).margin(14).x_label_area_size(52).y_label_area_size(78);
    b
}

fn draw_series<'a, DB: DrawingBackend + 'a, CT: CoordTranslate<From = (f64, f64)>>(chart: &mut ChartContext<'a, DB, CT>, s: &Series) -> Result<(), PlotError> {
    let color = RGBColor(s.rgb.0, s.rgb.1, s.rgb.2);
    if s.dots {
        chart.draw_series(s.points.iter().map(|&p| Circle::new(p, 4, color.filled()))).map_err(draw_err)?;
    } else {
        chart.draw_series(LineSeries::new(s.points.iter().copied(), color.stroke_width(2))).map_err(draw_err)?;
    }
    Ok(())
}

/// Draws the plot (`plot`) and the legend column into one image and writes it.
fn write_png(path: &std::path::Path, plot: impl FnOnce(&DrawingArea<BitMapBackend, Shift>) -> Result<(), PlotError>, series: &[Series]) -> Result<(), PlotError> {
    register_font()?;
    let (w, h) = SIZE;
    let mut rgb = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        let (area, legend) = root.split_horizontally(w - LEGEND_W);
        plot(&area)?;
        for (k, s) in series.iter().enumerate() {
            let y = 70 + 28 * k as i32;
            let color = RGBColor(s.rgb.0, s.rgb.1, s.rgb.2);
            if s.dots {
                legend.draw(&Circle::new((20, y), 4, color.filled())).map_err(draw_err)?;
            } else {
                legend.draw(&PathElement::new(vec![(8, y), (34, y)], color.stroke_width(3))).map_err(draw_err)?;
            }
            legend.draw(&Text::new(s.label.to_string(), (42, y - 9), (FAMILY, 16).into_font().color(&BLACK))).map_err(draw_err)?;
        }
        root.present().map_err(draw_err)?;
    }
    let mut pix = tiny_skia::Pixmap::new(w, h).ok_or(PlotError::Allocate)?;
    for (px, c) in pix.pixels_mut().iter_mut().zip(rgb.chunks_exact(3)) {
        *px = tiny_skia::PremultipliedColorU8::from_rgba(c[0], c[1], c[2], 255).ok_or(PlotError::Allocate)?;
    }
    pix.save_png(path).map_err(|e| PlotError::Write { path: path.to_path_buf(), message: e.to_string() })
}

/// The data's x and y range (with error bars when `spread`), or `None` without a finite point.
fn data_range(series: &[Series], spread: bool) -> Option<(f64, f64, f64, f64)> {
    let mut r: Option<(f64, f64, f64, f64)> = None;
    for s in series {
        for (i, &(x, y)) in s.points.iter().enumerate() {
            if !(x.is_finite() && y.is_finite()) {
                continue;
            }
            let d = if spread { s.spread.get(i).copied().filter(|d| d.is_finite()).unwrap_or(0.0) } else { 0.0 };
            r = Some(match r {
                None => (x, x, y - d, y + d),
                Some((a, b, c, e)) => (a.min(x), b.max(x), c.min(y - d), e.max(y + d)),
            });
        }
    }
    r.map(|(a, b, c, d)| if b - a < 1e-12 { (a - 0.5, b + 0.5, c, d) } else { (a, b, c, d) })
}

/// Labels of a log axis over `lo..hi`: 1, 2 and 5 times the powers of ten inside it, or
/// every digit when that gives fewer than four (a range inside one decade).
fn log_ticks(lo: f64, hi: f64) -> Vec<f64> {
    let pick = |digits: &[f64]| -> Vec<f64> {
        let (a, b) = (lo.log10().floor() as i32, hi.log10().ceil() as i32);
        (a..=b).flat_map(|e| digits.iter().map(move |d| d * 10f64.powi(e))).filter(|v| (lo..=hi).contains(v)).collect()
    };
    let coarse = pick(&[1.0, 2.0, 5.0]);
    if coarse.len() >= 4 { coarse } else { pick(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]) }
}

fn fmt_tick(v: f64) -> String {
    if v == 0.0 {
        "0".into()
    } else if (v.fract() == 0.0 && v.abs() < 1e15) || v.abs() >= 10.0 {
        format!("{v:.0}")
    } else if v.abs() >= 1.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}

/// Mean of each window of `n` points (a readable curve from noisy per-step losses).
pub fn smooth(points: &[(f64, f64)], n: usize) -> Vec<(f64, f64)> {
    points
        .chunks(n.max(1))
        .map(|c| {
            let k = c.len() as f64;
            (c.iter().map(|p| p.0).sum::<f64>() / k, c.iter().map(|p| p.1).sum::<f64>() / k)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tick_labels_are_short() {
        assert_eq!(fmt_tick(4.0), "4");
        assert_eq!(fmt_tick(0.5), "0.50");
        assert_eq!(fmt_tick(12.34), "12");
    }

    #[test]
    fn a_linear_curve_with_error_bars_and_zero_values_is_drawn_with_text_and_a_legend_apart() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("curve.png");
        let s = [Series { label: "laco", rgb: (214, 39, 40), points: vec![(2.0, 0.0), (4.0, 60.0), (8.0, 80.0)], dots: false, spread: vec![0.0, 5.0, 2.5] }];
        curve_png(&path, "scale: DS", "vehicles", "DS", &s, &[2.0, 4.0, 8.0]).unwrap();
        let png = tiny_skia::Pixmap::load_png(&path).unwrap();
        let (w, h) = (png.width(), png.height());
        let red = |x: u32, y: u32| {
            let p = png.pixel(x, y).unwrap();
            p.red() > 180 && p.green() < 80 && p.blue() < 80
        };
        // The curve's colour is on the plot (the zero point is kept on a linear axis) and in
        // the legend's column, which holds nothing else of the data.
        let in_plot = (0..w - LEGEND_W).flat_map(|x| (0..h).map(move |y| (x, y))).filter(|&(x, y)| red(x, y)).count();
        let in_legend = (w - LEGEND_W..w).flat_map(|x| (0..h).map(move |y| (x, y))).filter(|&(x, y)| red(x, y)).count();
        assert!(in_plot > 300, "{in_plot} red pixels in the plot");
        assert!((20..400).contains(&in_legend), "{in_legend} red pixels in the legend: its line only");
        // Text: dark anti-aliased pixels left of the plot (the y labels).
        let grey = (0..78).flat_map(|x| (0..h).map(move |y| (x, y))).filter(|&(x, y)| png.pixel(x, y).is_some_and(|p| p.red() < 120 && p.red() == p.green())).count();
        assert!(grey > 50, "{grey} text pixels beside the y axis");
        // Nothing positive to draw on a log axis is an error, not a panic.
        let zeros = [Series { label: "z", rgb: (0, 0, 0), points: vec![(1.0, 0.0)], dots: false, spread: Vec::new() }];
        assert!(matches!(loss_png(&dir.path().join("loss.png"), "t", "x", "loss", &zeros), Err(PlotError::Empty)));
        let losses = [Series { label: "drive", rgb: (31, 119, 180), points: (1..100).map(|i| (i as f64, 2.0 / i as f64)).collect(), dots: false, spread: Vec::new() }];
        loss_png(&dir.path().join("loss.png"), "t", "step", "loss", &losses).unwrap();
    }
}
