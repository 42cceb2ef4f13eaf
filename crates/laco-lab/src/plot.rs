//! Curves as PNG (tiny-skia), with a built-in 3×5 pixel font for the labels, so no font
//! file or plotting stack is needed: losses on a log axis ([`loss_png`]) and experiment
//! results on a linear one with error bars ([`curve_png`]).

use tiny_skia::{Color, FillRule, Paint, PathBuilder, Pixmap, Rect, Stroke, Transform};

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

/// How values map to the plot's height.
#[derive(Clone, Copy, PartialEq, Eq)]
enum YAxis {
    /// Log scale, grid at 1, 2, 5 × 10^k (losses); points ≤ 0 are left out.
    Log,
    /// Linear from min(0, lowest) to the highest value, grid at a round step.
    Linear,
}

/// Why a plot was not drawn.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("cannot allocate the image")]
    Allocate,
    #[error("nothing to plot")]
    Empty,
    #[error("{}: {message}", path.display())]
    Write { path: std::path::PathBuf, message: String },
}

/// A round step (1, 2 or 5 × 10^k) that cuts `range` into about `n` parts.
fn nice_step(range: f64, n: f64) -> f64 {
    let raw = (range / n).max(1e-12);
    let mag = 10f64.powf(raw.log10().floor());
    let f = raw / mag;
    mag * if f < 1.5 {
        1.0
    } else if f < 3.5 {
        2.0
    } else if f < 7.5 {
        5.0
    } else {
        10.0
    }
}

/// The multiples of a round step within `[lo, hi]`.
fn round_ticks(lo: f64, hi: f64, n: f64) -> Vec<f64> {
    let step = nice_step(hi - lo, n);
    let mut t = (lo / step).ceil() * step;
    let mut out = Vec::new();
    while t <= hi + step * 1e-9 {
        out.push(if t.abs() < step * 1e-9 { 0.0 } else { t });
        t += step;
    }
    out
}

/// 3×5 glyphs, rows top to bottom, 3 bits each (MSB left).
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c.to_ascii_lowercase() {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        ':' => [0, 2, 0, 2, 0],
        '(' => [1, 2, 2, 2, 1],
        ')' => [4, 2, 2, 2, 4],
        '/' => [1, 1, 2, 4, 4],
        'a' => [2, 5, 7, 5, 5],
        'b' => [6, 5, 6, 5, 6],
        'c' => [7, 4, 4, 4, 7],
        'd' => [6, 5, 5, 5, 6],
        'e' => [7, 4, 6, 4, 7],
        'f' => [7, 4, 6, 4, 4],
        'g' => [7, 4, 5, 5, 7],
        'h' => [5, 5, 7, 5, 5],
        'i' => [7, 2, 2, 2, 7],
        'j' => [1, 1, 1, 5, 7],
        'k' => [5, 5, 6, 5, 5],
        'l' => [4, 4, 4, 4, 7],
        'm' => [5, 7, 7, 5, 5],
        'n' => [6, 5, 5, 5, 5],
        'o' => [7, 5, 5, 5, 7],
        'p' => [7, 5, 7, 4, 4],
        'q' => [7, 5, 5, 7, 1],
        'r' => [6, 5, 6, 5, 5],
        's' => [7, 4, 7, 1, 7],
        't' => [7, 2, 2, 2, 2],
        'u' => [5, 5, 5, 5, 7],
        'v' => [5, 5, 5, 5, 2],
        'w' => [5, 5, 7, 7, 5],
        'x' => [5, 5, 2, 5, 5],
        'y' => [5, 5, 2, 2, 2],
        'z' => [7, 1, 2, 4, 7],
        ' ' => [0, 0, 0, 0, 0],
        _ => return None,
    })
}

fn paint(rgb: (u8, u8, u8)) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color(Color::from_rgba8(rgb.0, rgb.1, rgb.2, 255));
    p.anti_alias = true;
    p
}

/// Draws `text` with its top-left at (x, y), `scale` pixels per font pixel.
fn text(pix: &mut Pixmap, x: f32, y: f32, scale: f32, rgb: (u8, u8, u8), s: &str) {
    let p = paint(rgb);
    let mut cx = x;
    for ch in s.chars() {
        if let Some(rows) = glyph(ch) {
            for (r, bits) in rows.iter().enumerate() {
                for col in 0..3 {
                    if bits & (4 >> col) != 0 {
                        if let Some(rect) = Rect::from_xywh(cx + col as f32 * scale, y + r as f32 * scale, scale, scale) {
                            pix.fill_rect(rect, &p, Transform::identity(), None);
                        }
                    }
                }
            }
        }
        cx += 4.0 * scale;
    }
}

fn fmt_tick(v: f64) -> String {
    if v == 0.0 {
        "0".into()
    } else if v.fract() == 0.0 && v.abs() < 1e15 {
        format!("{v:.0}")
    } else if v.abs() >= 10.0 {
        format!("{:.0}", v)
    } else if v.abs() >= 1.0 {
        format!("{:.1}", v)
    } else {
        format!("{:.2}", v)
    }
}

/// Renders the series on a log-scale y axis (losses) and writes `path`.
pub fn loss_png(path: &std::path::Path, title: &str, x_label: &str, series: &[Series]) -> Result<(), PlotError> {
    plot_png(path, title, x_label, series, YAxis::Log, &[])
}

/// Renders the series on a linear y axis with their error bars and writes `path`; the x
/// axis is labelled at `x_ticks` (e.g. the swept values), or at round steps when empty.
pub fn curve_png(path: &std::path::Path, title: &str, x_label: &str, series: &[Series], x_ticks: &[f64]) -> Result<(), PlotError> {
    plot_png(path, title, x_label, series, YAxis::Linear, x_ticks)
}

fn plot_png(path: &std::path::Path, title: &str, x_label: &str, series: &[Series], axis: YAxis, x_ticks: &[f64]) -> Result<(), PlotError> {
    let (w, h) = (960u32, 600u32);
    let mut pix = Pixmap::new(w, h).ok_or(PlotError::Allocate)?;
    pix.fill(Color::WHITE);
    let (left, right, top, bottom) = (90.0f32, 20.0f32, 50.0f32, 60.0f32);
    let pw = w as f32 - left - right;
    let ph = h as f32 - top - bottom;
    let shown = |y: f64| shown(axis, y);
    let (x0, x1, y0, y1) = data_range(series, axis).ok_or(PlotError::Empty)?;
    let (a0, a1, grid) = y_grid(axis, y0, y1);
    let to_axis = |y: f64| if axis == YAxis::Log { y.log10() } else { y };
    let sx = |x: f64| left + ((x - x0) / (x1 - x0)) as f32 * pw;
    let sy = |y: f64| top + ph - ((to_axis(y) - a0) / (a1 - a0)) as f32 * ph;
    let grey = (200, 200, 200);
    let black = (0, 0, 0);
    let line = |pix: &mut Pixmap, from: (f32, f32), to: (f32, f32), rgb: (u8, u8, u8), width: f32| {
        let mut pb = PathBuilder::new();
        pb.move_to(from.0, from.1);
        pb.line_to(to.0, to.1);
        if let Some(path) = pb.finish() {
            pix.stroke_path(&path, &paint(rgb), &Stroke { width, ..Stroke::default() }, Transform::identity(), None);
        }
    };
    for &y in &grid {
        let py = sy(y);
        line(&mut pix, (left, py), (left + pw, py), grey, 1.0);
        text(&mut pix, 8.0, py - 5.0, 2.0, black, &fmt_tick(y));
    }
    let xs: Vec<f64> = if x_ticks.is_empty() { round_ticks(x0, x1, 5.0) } else { x_ticks.iter().copied().filter(|x| x.is_finite() && *x >= x0 && *x <= x1).collect() };
    for x in xs {
        let label = fmt_tick(x);
        line(&mut pix, (sx(x), top + ph), (sx(x), top + ph + 5.0), black, 1.0);
        text(&mut pix, sx(x) - 4.0 * label.len() as f32 + 1.0, top + ph + 10.0, 2.0, black, &label);
    }
    if let Some(r) = Rect::from_xywh(left, top, pw, ph) {
        let path = PathBuilder::from_rect(r);
        pix.stroke_path(&path, &paint(black), &Stroke { width: 1.5, ..Stroke::default() }, Transform::identity(), None);
    }
    text(&mut pix, left, 12.0, 3.0, black, title);
    text(&mut pix, left + pw / 2.0 - 30.0, h as f32 - 25.0, 2.5, black, x_label);
    // Curves and the legend.
    for (si, s) in series.iter().enumerate() {
        let p = paint(s.rgb);
        let valid: Vec<(f32, f32)> = s.points.iter().filter(|q| shown(q.1) && q.0.is_finite()).map(|&(x, y)| (sx(x), sy(y))).collect();
        if axis == YAxis::Linear {
            for (i, &(x, y)) in s.points.iter().enumerate() {
                let d = spread_at(s, i);
                if d > 0.0 && shown(y) && x.is_finite() {
                    let px = sx(x);
                    line(&mut pix, (px, sy(y - d)), (px, sy(y + d)), s.rgb, 1.5);
                    line(&mut pix, (px - 4.0, sy(y - d)), (px + 4.0, sy(y - d)), s.rgb, 1.5);
                    line(&mut pix, (px - 4.0, sy(y + d)), (px + 4.0, sy(y + d)), s.rgb, 1.5);
                }
            }
        }
        if s.dots {
            for &(x, y) in &valid {
                let mut pb = PathBuilder::new();
                pb.push_circle(x, y, 3.5);
                if let Some(path) = pb.finish() {
                    pix.fill_path(&path, &p, FillRule::Winding, Transform::identity(), None);
                }
            }
        } else if valid.len() > 1 {
            let mut pb = PathBuilder::new();
            pb.move_to(valid[0].0, valid[0].1);
            for &(x, y) in &valid[1..] {
                pb.line_to(x, y);
            }
            if let Some(path) = pb.finish() {
                pix.stroke_path(&path, &p, &Stroke { width: 2.0, ..Stroke::default() }, Transform::identity(), None);
            }
        }
        let ly = top + 10.0 + 18.0 * si as f32;
        if let Some(r) = Rect::from_xywh(left + pw - 260.0, ly, 14.0, 10.0) {
            pix.fill_rect(r, &p, Transform::identity(), None);
        }
        text(&mut pix, left + pw - 240.0, ly, 2.0, black, s.label);
    }
    pix.save_png(path).map_err(|e| PlotError::Write { path: path.to_path_buf(), message: e.to_string() })
}

/// Whether a value can be drawn on `axis` (finite; positive on a log axis).
fn shown(axis: YAxis, y: f64) -> bool {
    y.is_finite() && (axis == YAxis::Linear || y > 0.0)
}

/// Series `s`'s spread at point `i` (0 where none is given).
fn spread_at(s: &Series, i: usize) -> f64 {
    s.spread.get(i).copied().filter(|d| d.is_finite() && *d > 0.0).unwrap_or(0.0)
}

/// The drawable points' x and y range (error bars included on a linear axis); `None`
/// when nothing can be drawn.
fn data_range(series: &[Series], axis: YAxis) -> Option<(f64, f64, f64, f64)> {
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for s in series {
        for (i, &(x, y)) in s.points.iter().enumerate() {
            if !shown(axis, y) || !x.is_finite() {
                continue;
            }
            let d = if axis == YAxis::Linear { spread_at(s, i) } else { 0.0 };
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y - d);
            y1 = y1.max(y + d);
        }
    }
    if x0 > x1 {
        return None;
    }
    if x1 - x0 < 1e-9 {
        x1 = x0 + 1.0;
    }
    Some((x0, x1, y0, y1))
}

/// The y range in axis units (log10 on a log axis) and the grid values.
fn y_grid(axis: YAxis, y0: f64, y1: f64) -> (f64, f64, Vec<f64>) {
    match axis {
        YAxis::Log => {
            let (a0, a1) = (y0.log10().floor(), y1.log10().ceil().max(y0.log10().floor() + 1.0));
            let mut grid = Vec::new();
            let mut k = a0;
            while k < a1 + 1e-9 {
                for m in [1.0, 2.0, 5.0] {
                    let y = m * 10f64.powf(k);
                    if y.log10() <= a1 + 1e-9 {
                        grid.push(y);
                    }
                }
                k += 1.0;
            }
            (a0, a1, grid)
        }
        YAxis::Linear => {
            let lo = y0.min(0.0);
            let hi = if y1 - lo < 1e-9 { lo + 1.0 } else { y1 };
            let step = nice_step(hi - lo, 5.0);
            let (lo, hi) = ((lo / step).floor() * step, (hi / step).ceil() * step);
            (lo, hi, round_ticks(lo, hi, 5.0))
        }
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
    fn ticks_are_round_steps_inside_the_range() {
        assert_eq!(round_ticks(0.0, 100.0, 5.0), vec![0.0, 20.0, 40.0, 60.0, 80.0, 100.0]);
        assert_eq!(round_ticks(2.0, 8.0, 5.0), vec![2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]);
        assert_eq!(round_ticks(0.0, 84.1, 5.0), vec![0.0, 20.0, 40.0, 60.0, 80.0]);
        assert_eq!(round_ticks(1.0, 3000.0, 5.0), vec![500.0, 1000.0, 1500.0, 2000.0, 2500.0, 3000.0]);
        assert_eq!(fmt_tick(4.0), "4");
        assert_eq!(fmt_tick(0.5), "0.50");
    }

    #[test]
    fn a_linear_curve_with_error_bars_and_zero_values_is_drawn() {
        let dir = std::env::temp_dir().join(format!("laco-plot-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("curve.png");
        let s = [Series { label: "laco", rgb: (214, 39, 40), points: vec![(2.0, 0.0), (4.0, 60.0), (8.0, 80.0)], dots: false, spread: vec![0.0, 5.0, 2.5] }];
        curve_png(&path, "scale: DS", "vehicles", &s, &[2.0, 4.0, 8.0]).unwrap();
        let png = Pixmap::load_png(&path).unwrap();
        // The curve's colour is on the image (the zero point is kept on a linear axis).
        let red = png.pixels().iter().filter(|p| p.red() > 180 && p.green() < 80 && p.blue() < 80).count();
        assert!(red > 100, "{red} red pixels");
        // Nothing positive to draw on a log axis is an error, not a panic.
        let zeros = [Series { label: "z", rgb: (0, 0, 0), points: vec![(1.0, 0.0)], dots: false, spread: Vec::new() }];
        assert!(loss_png(&dir.join("loss.png"), "t", "x", &zeros).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
