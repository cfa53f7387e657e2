//! Pillow-exact 8-bit Lanczos resize (`Image.resize(size, Image.LANCZOS)`).
//!
//! Separable, two passes into a `u8` intermediate. Pillow ≤ 12 always runs the horizontal pass
//! first; Pillow 13 (the fixtures' version) runs the vertical pass first when the height shrinks
//! by more than twice as many pixels as the width ([`PassOrder`]; found by probing Pillow 13.0.0,
//! 500+ random size pairs, all bit-exact). Both orders agree whenever one axis is unchanged. For output index `i` along an axis of `n_in → n_out` samples:
//! - `scale = n_in / n_out`, `f = max(scale, 1)`, `support = 3f`, `center = (i + 0.5)·scale`;
//! - taps: source indices `max(trunc(center − support + 0.5), 0) .. min(trunc(center + support +
//!   0.5), n_in)` (end exclusive);
//! - weights `L((x − center + 0.5)·(1/f))` with `L(t) = sinc(t)·sinc(t/3)` on `[−3, 3)`, normalised
//!   to sum 1, then to fixed point with 22 fractional bits, rounded half away from zero;
//! - `out = clamp((2²¹ + Σ wₓ·inₓ) >> 22, 0, 255)`.
//!
//! An axis whose size does not change is not resampled (Pillow skips that pass). Each channel is
//! resampled independently, except RGBA, which Pillow resizes premultiplied (RGBA → RGBa → resize
//! → RGBA): see [`resize`].

use super::image_io::Image8;
use crate::{Error, Result};
use std::ops::Range;

const PRECISION_BITS: u32 = 22;

fn sinc(x: f64) -> f64 {
    if x == 0.0 {
        1.0
    } else {
        let x = x * std::f64::consts::PI;
        x.sin() / x
    }
}

/// The Lanczos-3 kernel `sinc(x)·sinc(x/3)` on `[−3, 3)`, 0 elsewhere.
pub fn lanczos3(x: f64) -> f64 {
    if (-3.0..3.0).contains(&x) {
        sinc(x) * sinc(x / 3.0)
    } else {
        0.0
    }
}

/// Fixed-point taps of one axis: for each output index, the first source index and its weights.
#[derive(Clone, Debug)]
pub struct AxisTaps {
    /// `(first source index, weights)` per output sample; weights are Q22 fixed point.
    pub taps: Vec<(usize, Vec<i32>)>,
}

/// Pillow's `precompute_coeffs` + `normalize_coeffs_8bpc` for `n_in → n_out` over the whole axis.
pub fn axis_taps(n_in: usize, n_out: usize) -> AxisTaps {
    axis_taps_range(n_in, n_out, 0..n_out)
}

/// [`axis_taps`] for the output indices `range` only (the same taps as in the full axis).
pub fn axis_taps_range(n_in: usize, n_out: usize, range: Range<usize>) -> AxisTaps {
    let scale = n_in as f64 / n_out as f64;
    let filterscale = scale.max(1.0);
    let support = 3.0 * filterscale;
    let ss = 1.0 / filterscale;
    let mut taps = Vec::with_capacity(range.len());
    for i in range {
        let center = (i as f64 + 0.5) * scale;
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).clamp(0, n_in as i64) as usize;
        let xmax = xmax.max(xmin);
        let w: Vec<f64> = (xmin..xmax)
            .map(|x| lanczos3((x as f64 - center + 0.5) * ss))
            .collect();
        let ww: f64 = w.iter().sum();
        let q = w
            .iter()
            .map(|&v| {
                let v = if ww != 0.0 { v / ww } else { v };
                let s = v * (1u32 << PRECISION_BITS) as f64;
                if v < 0.0 {
                    (s - 0.5) as i32
                } else {
                    (s + 0.5) as i32
                }
            })
            .collect();
        taps.push((xmin, q));
    }
    AxisTaps { taps }
}

#[inline]
fn clip8(acc: i64) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// `col0`: the source column that `img`'s first column is (the vertical pass may hold a band).
fn pass_horizontal(
    img: &Image8,
    n_out_full: usize,
    n_in_full: usize,
    col0: usize,
    xr: Range<usize>,
) -> Image8 {
    let t = axis_taps_range(n_in_full, n_out_full, xr);
    let n_out = t.taps.len();
    let c = img.channels;
    let mut out = vec![0u8; n_out * img.height * c];
    for y in 0..img.height {
        let row = &img.data[y * img.width * c..(y + 1) * img.width * c];
        let orow = &mut out[y * n_out * c..(y + 1) * n_out * c];
        for (i, (x0, w)) in t.taps.iter().enumerate() {
            for ch in 0..c {
                let mut acc: i64 = 1 << (PRECISION_BITS - 1);
                for (k, &wk) in w.iter().enumerate() {
                    acc += row[(x0 + k - col0) * c + ch] as i64 * wk as i64;
                }
                orow[i * c + ch] = clip8(acc);
            }
        }
    }
    Image8 {
        width: n_out,
        height: img.height,
        channels: c,
        data: out,
    }
}

/// `row0`: the source row that `img`'s first row is (the horizontal pass may hold a band only).
fn pass_vertical(
    img: &Image8,
    n_out_full: usize,
    n_in_full: usize,
    row0: usize,
    yr: Range<usize>,
) -> Image8 {
    let t = axis_taps_range(n_in_full, n_out_full, yr);
    let n_out = t.taps.len();
    let c = img.channels;
    let stride = img.width * c;
    let mut out = vec![0u8; n_out * stride];
    for (j, (y0, w)) in t.taps.iter().enumerate() {
        let orow = &mut out[j * stride..(j + 1) * stride];
        for (x, o) in orow.iter_mut().enumerate() {
            let mut acc: i64 = 1 << (PRECISION_BITS - 1);
            for (k, &wk) in w.iter().enumerate() {
                acc += img.data[(y0 + k - row0) * stride + x] as i64 * wk as i64;
            }
            *o = clip8(acc);
        }
    }
    Image8 {
        width: img.width,
        height: n_out,
        channels: c,
        data: out,
    }
}

/// Lanczos-resize every channel independently (Pillow's L / RGB / RGBa behaviour).
pub fn resize_channels(img: &Image8, out_w: usize, out_h: usize) -> Result<Image8> {
    resize_window(img, out_w, out_h, 0..out_w, 0..out_h)
}

/// Which pass runs first.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PassOrder {
    /// Pillow ≥ 13 (the fixtures' version): vertical first iff the height shrinks and by more
    /// than twice as many pixels as the width does (`h_out < h_in` and `h_in − h_out >
    /// 2·(w_in − w_out)`), horizontal first otherwise.
    Pillow13,
    /// Pillow ≤ 12: always horizontal first.
    HorizontalFirst,
}

impl PassOrder {
    /// Whether the vertical pass runs first for `(w_in, h_in) → (w_out, h_out)`.
    pub fn vertical_first(self, w_in: usize, h_in: usize, w_out: usize, h_out: usize) -> bool {
        match self {
            PassOrder::HorizontalFirst => false,
            PassOrder::Pillow13 => {
                h_out < h_in && (h_in - h_out) as i64 > 2 * (w_in as i64 - w_out as i64)
            }
        }
    }
}

/// Source index range `[lo, hi)` read by the taps of the output indices `r` (`r` itself when the
/// axis is not resampled).
fn source_span(n_in: usize, n_out: usize, r: &Range<usize>) -> (usize, usize) {
    if n_in == n_out {
        return (r.start, r.end);
    }
    let t = axis_taps_range(n_in, n_out, r.clone());
    let lo = t.taps.iter().map(|(s, _)| *s).min().unwrap_or(0);
    let hi = t.taps.iter().map(|(s, w)| s + w.len()).max().unwrap_or(0);
    (lo, hi.max(lo))
}

/// The sub-image `[x0, x1) × [y0, y1)`.
fn sub_image(img: &Image8, x0: usize, x1: usize, y0: usize, y1: usize) -> Image8 {
    let c = img.channels;
    let mut data = Vec::with_capacity((x1 - x0) * (y1 - y0) * c);
    for y in y0..y1 {
        let r = (y * img.width) * c;
        data.extend_from_slice(&img.data[r + x0 * c..r + x1 * c]);
    }
    Image8 {
        width: x1 - x0,
        height: y1 - y0,
        channels: c,
        data,
    }
}

/// The window `xr × yr` of [`resize_channels`]`(img, out_w, out_h)`, computed without the rest
/// (bit-identical to cropping the full result), with Pillow 13's pass order. Returns an
/// `xr.len() × yr.len()` image.
pub fn resize_window(
    img: &Image8,
    out_w: usize,
    out_h: usize,
    xr: Range<usize>,
    yr: Range<usize>,
) -> Result<Image8> {
    resize_window_ordered(img, out_w, out_h, xr, yr, PassOrder::Pillow13)
}

/// [`resize_window`] with an explicit [`PassOrder`].
pub fn resize_window_ordered(
    img: &Image8,
    out_w: usize,
    out_h: usize,
    xr: Range<usize>,
    yr: Range<usize>,
    order: PassOrder,
) -> Result<Image8> {
    if out_w == 0 || out_h == 0 || img.width == 0 || img.height == 0 {
        return Err(Error::invalid(format!(
            "lanczos resize: {}×{} → {out_w}×{out_h}: sizes must be positive",
            img.width, img.height
        )));
    }
    if xr.end > out_w || yr.end > out_h || xr.start > xr.end || yr.start > yr.end {
        return Err(Error::invalid(format!(
            "lanczos resize: window {xr:?} × {yr:?} outside {out_w}×{out_h}"
        )));
    }
    if img.data.len() != img.width * img.height * img.channels {
        return Err(Error::shape(
            "lanczos resize",
            format!(
                "{} bytes for {}×{}×{}",
                img.data.len(),
                img.width,
                img.height,
                img.channels
            ),
        ));
    }
    let (w, h) = (img.width, img.height);
    let need_h = out_w != w;
    let need_v = out_h != h;
    if order.vertical_first(w, h, out_w, out_h) && need_h {
        // Columns the horizontal pass reads; the vertical pass computes only those.
        let (c0, c1) = source_span(w, out_w, &xr);
        let band = sub_image(img, c0, c1, 0, h);
        let v = if need_v {
            pass_vertical(&band, out_h, h, 0, yr)
        } else {
            sub_image(&band, 0, band.width, yr.start, yr.end)
        };
        Ok(pass_horizontal(&v, out_w, w, c0, xr))
    } else {
        // Rows the vertical pass reads; the horizontal pass computes only those.
        let (r0, r1) = if need_v {
            source_span(h, out_h, &yr)
        } else {
            (yr.start, yr.end)
        };
        let band = sub_image(img, 0, w, r0, r1);
        let hz = if need_h {
            pass_horizontal(&band, out_w, w, 0, xr)
        } else {
            sub_image(&band, xr.start, xr.end, 0, band.height)
        };
        Ok(if need_v {
            pass_vertical(&hz, out_h, h, r0, yr)
        } else {
            hz
        })
    }
}

/// Pillow's `rgba2rgbA`: `c' = MULDIV255(c, α) = ((t >> 8) + t) >> 8` with `t = c·α + 128`.
pub fn premultiply_rgba(img: &Image8) -> Image8 {
    let mut out = img.clone();
    for p in out.data.chunks_exact_mut(4) {
        let a = p[3] as u32;
        for v in &mut p[..3] {
            let t = *v as u32 * a + 128;
            *v = (((t >> 8) + t) >> 8) as u8;
        }
    }
    out
}

/// Pillow's `rgbA2rgba`: `c = min(255·c' / α, 255)` (integer division) for 0 < α < 255, else
/// unchanged.
pub fn unpremultiply_rgba(img: &Image8) -> Image8 {
    let mut out = img.clone();
    for p in out.data.chunks_exact_mut(4) {
        let a = p[3] as u32;
        if a != 0 && a != 255 {
            for v in &mut p[..3] {
                *v = (255 * *v as u32 / a).min(255) as u8;
            }
        }
    }
    out
}

/// `Image.resize((out_w, out_h), Image.LANCZOS)`: L and RGB channel by channel; RGBA through the
/// premultiplied RGBa round trip as Pillow does. Same size → an unchanged copy.
pub fn resize(img: &Image8, out_w: usize, out_h: usize) -> Result<Image8> {
    if out_w == img.width && out_h == img.height {
        return Ok(img.clone());
    }
    if img.channels == 4 {
        let r = resize_channels(&premultiply_rgba(img), out_w, out_h)?;
        Ok(unpremultiply_rgba(&r))
    } else {
        resize_channels(img, out_w, out_h)
    }
}
