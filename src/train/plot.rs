//! Training curves as PNGs drawn by hand: white canvas, axes with tick marks (x: 10 even steps,
//! the first and last step labelled; y on a log₁₀ scale: one labelled tick per power of ten
//! (`1e-2`), minor ticks at 2..9; on a linear scale: five labelled ticks), one coloured polyline
//! per series ([`chart`]; [`loss_curve`]: one blue series). Labels use a built-in 3×5 pixel font.

use crate::{Error, Result};
use image::{Rgb, RgbImage};
use std::path::Path;

const W: u32 = 640;
const H: u32 = 400;
const M: i64 = 44;

/// 3×5 glyphs, one row per u8 (bits 2..0 = left..right).
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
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
        '-' => [0, 0, 7, 0, 0],
        'e' => [0, 7, 7, 4, 7],
        '.' => [0, 0, 0, 0, 2],
        _ => return None,
    })
}

/// Draw `text` with its top-left corner at (x, y), pixels scaled ×2.
fn text(img: &mut RgbImage, x: i64, y: i64, t: &str, c: Rgb<u8>) {
    for (i, ch) in t.chars().enumerate() {
        let Some(g) = glyph(ch) else { continue };
        for (r, bits) in g.iter().enumerate() {
            for col in 0..3 {
                if bits >> (2 - col) & 1 == 1 {
                    for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                        let (px, py) = (x + i as i64 * 8 + col * 2 + dx, y + r as i64 * 2 + dy);
                        if px >= 0 && py >= 0 && (px as u32) < W && (py as u32) < H {
                            img.put_pixel(px as u32, py as u32, c);
                        }
                    }
                }
            }
        }
    }
}

fn line(img: &mut RgbImage, (x0, y0): (i64, i64), (x1, y1): (i64, i64), c: Rgb<u8>) {
    let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
    let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
    let (mut x, mut y, mut err) = (x0, y0, dx + dy);
    loop {
        if x >= 0 && y >= 0 && (x as u32) < W && (y as u32) < H {
            img.put_pixel(x as u32, y as u32, c);
        }
        if x == x1 && y == y1 {
            break;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x += sx;
        }
        if e2 <= dx {
            err += dx;
            y += sy;
        }
    }
}

/// Draw `(step, loss)` points (non-positive or non-finite losses are skipped) to `path`.
pub fn loss_curve(points: &[(u64, f64)], path: &Path) -> Result<()> {
    chart(&[(points.to_vec(), [30, 80, 200])], true, path)
}

/// The mean of each point's trailing window of `w` points (a readable trend of per-step losses).
pub fn moving_average(points: &[(u64, f64)], w: usize) -> Vec<(u64, f64)> {
    let w = w.max(1);
    let mut acc = 0.0;
    let mut out = Vec::with_capacity(points.len());
    for (i, &(s, l)) in points.iter().enumerate() {
        acc += l;
        if i >= w {
            acc -= points[i - w].1;
        }
        out.push((s, acc / (i + 1).min(w) as f64));
    }
    out
}

/// One series of a [`chart`]: `(step, value)` points and an RGB colour.
pub type Series = (Vec<(u64, f64)>, [u8; 3]);

/// Several `(step, value)` series on shared axes, each a polyline in its colour: `log_y` puts
/// the values on a log₁₀ scale (labelled `1eK`, non-positive values skipped), otherwise a linear
/// axis with the minimum and maximum labelled. The x axis spans the steps of all series.
pub fn chart(series: &[Series], log_y: bool, path: &Path) -> Result<()> {
    let mut img = RgbImage::from_pixel(W, H, Rgb([255, 255, 255]));
    let black = Rgb([0, 0, 0]);
    let grey = Rgb([200, 200, 200]);
    let (x_lo, x_hi, y_lo, y_hi) = (M + 16, W as i64 - M / 2, H as i64 - M, M / 2);
    line(&mut img, (x_lo, y_lo), (x_hi, y_lo), black);
    line(&mut img, (x_lo, y_lo), (x_lo, y_hi), black);
    let tr = |l: f64| if log_y { l.log10() } else { l };
    type Points = Vec<(f64, f64)>;
    let sets: Vec<(Points, [u8; 3])> = series
        .iter()
        .map(|(p, c)| {
            (
                p.iter()
                    .filter(|(_, l)| l.is_finite() && (!log_y || *l > 0.0))
                    .map(|&(s, l)| (s as f64, tr(l)))
                    .collect(),
                *c,
            )
        })
        .collect();
    let all: Vec<(f64, f64)> = sets.iter().flat_map(|(p, _)| p.iter().copied()).collect();
    if !all.is_empty() {
        let (s0, s1) = all
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.0), b.max(p.0)));
        let (l0, l1) = all
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
        let (l0, l1) = if log_y {
            (l0.floor(), l1.ceil().max(l0.floor() + 1.0))
        } else {
            let pad = ((l1 - l0) * 0.05).max(1e-6);
            (l0 - pad, l1 + pad)
        };
        let sx = |s: f64| x_lo + ((s - s0) / (s1 - s0).max(1.0) * (x_hi - x_lo) as f64) as i64;
        let sy = |l: f64| y_lo - ((l - l0) / (l1 - l0) * (y_lo - y_hi) as f64) as i64;
        if log_y {
            for d in (l0 as i64)..=(l1 as i64) {
                let y = sy(d as f64);
                line(&mut img, (x_lo + 1, y), (x_hi, y), grey);
                line(&mut img, (x_lo - 6, y), (x_lo, y), black);
                text(&mut img, 2, y - 5, &format!("1e{d}"), black);
                for k in 2..10 {
                    let ym = sy(d as f64 + (k as f64).log10());
                    if d < l1 as i64 {
                        line(&mut img, (x_lo - 3, ym), (x_lo, ym), black);
                    }
                }
            }
        } else {
            for i in 0..=4 {
                let l = l0 + (l1 - l0) * i as f64 / 4.0;
                let y = sy(l);
                line(&mut img, (x_lo + 1, y), (x_hi, y), grey);
                line(&mut img, (x_lo - 6, y), (x_lo, y), black);
                text(&mut img, 2, y - 5, &format!("{l:.3}"), black);
            }
        }
        for i in 0..=10 {
            let x = x_lo + (x_hi - x_lo) * i / 10;
            line(&mut img, (x, y_lo), (x, y_lo + 5), black);
        }
        text(
            &mut img,
            x_lo - 4,
            y_lo + 8,
            &format!("{}", s0 as u64),
            black,
        );
        let last = format!("{}", s1 as u64);
        text(
            &mut img,
            x_hi - 8 * last.len() as i64 + 4,
            y_lo + 8,
            &last,
            black,
        );
        for (pts, c) in &sets {
            let c = Rgb(*c);
            for w in pts.windows(2) {
                line(
                    &mut img,
                    (sx(w[0].0), sy(w[0].1)),
                    (sx(w[1].0), sy(w[1].1)),
                    c,
                );
            }
            for &(x, y) in pts.iter().filter(|_| pts.len() <= 64) {
                let (x, y) = (sx(x), sy(y));
                line(&mut img, (x - 2, y), (x + 2, y), c);
                line(&mut img, (x, y - 2), (x, y + 2), c);
            }
        }
    }
    img.save(path)
        .map_err(|e| Error::format(path, format!("cannot write PNG: {e}")))
}
