//! Loss curves as PNG (tiny-skia), with a built-in 3×5 pixel font for the labels, so no
//! font file or plotting stack is needed.

use tiny_skia::{Color, FillRule, Paint, PathBuilder, Pixmap, Rect, Stroke, Transform};

/// One curve: a label, an RGB colour and (x, y) points.
pub struct Series<'a> {
    pub label: &'a str,
    pub rgb: (u8, u8, u8),
    pub points: Vec<(f64, f64)>,
    /// Draw as dots instead of a line.
    pub dots: bool,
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
    } else if v.abs() >= 10.0 {
        format!("{:.0}", v)
    } else if v.abs() >= 1.0 {
        format!("{:.1}", v)
    } else {
        format!("{:.2}", v)
    }
}

/// Renders the series on a log-scale y axis (losses) and writes `path`.
pub fn loss_png(path: &std::path::Path, title: &str, x_label: &str, series: &[Series]) -> Result<(), String> {
    let (w, h) = (960u32, 600u32);
    let mut pix = Pixmap::new(w, h).ok_or("cannot allocate the image")?;
    pix.fill(Color::WHITE);
    let (left, right, top, bottom) = (90.0f32, 20.0f32, 50.0f32, 60.0f32);
    let pw = w as f32 - left - right;
    let ph = h as f32 - top - bottom;
    let pts = series.iter().flat_map(|s| s.points.iter()).filter(|p| p.1 > 0.0 && p.1.is_finite());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if x0 > x1 {
        return Err("nothing to plot".into());
    }
    if x1 - x0 < 1e-9 {
        x1 = x0 + 1.0;
    }
    let (ly0, ly1) = (y0.log10().floor(), y1.log10().ceil().max(y0.log10().floor() + 1.0));
    let sx = |x: f64| left + ((x - x0) / (x1 - x0)) as f32 * pw;
    let sy = |y: f64| top + ph - ((y.log10() - ly0) / (ly1 - ly0)) as f32 * ph;
    let grey = (200, 200, 200);
    let black = (0, 0, 0);
    // Grid and y labels at 1, 2, 5 × 10^k.
    let mut k = ly0;
    while k < ly1 + 1e-9 {
        for m in [1.0, 2.0, 5.0] {
            let y = m * 10f64.powf(k);
            if y.log10() > ly1 + 1e-9 {
                break;
            }
            let py = sy(y);
            let mut pb = PathBuilder::new();
            pb.move_to(left, py);
            pb.line_to(left + pw, py);
            if let Some(path) = pb.finish() {
                pix.stroke_path(&path, &paint(grey), &Stroke { width: 1.0, ..Stroke::default() }, Transform::identity(), None);
            }
            text(&mut pix, 8.0, py - 5.0, 2.0, black, &fmt_tick(y));
        }
        k += 1.0;
    }
    for i in 0..=5 {
        let x = x0 + (x1 - x0) * i as f64 / 5.0;
        text(&mut pix, sx(x) - 10.0, top + ph + 10.0, 2.0, black, &format!("{:.0}", x.round()));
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
        let valid: Vec<(f32, f32)> = s.points.iter().filter(|q| q.1 > 0.0 && q.1.is_finite()).map(|&(x, y)| (sx(x), sy(y))).collect();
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
    pix.save_png(path).map_err(|e| format!("{}: {e}", path.display()))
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
