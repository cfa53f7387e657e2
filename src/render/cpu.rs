//! The CPU reference rasteriser (the house rule: every kernel has a CPU reference).
//!
//! Per face ([`super::prepare`]): corners → pixel coordinates and view depths by
//! [`Camera::project`]; faces with a corner not beyond the near plane are skipped (the GPU clips
//! them instead; a TRELLIS camera at radius 2 never meets one for scenes inside the unit ball).
//! A pixel is covered when its centre `(x + ½, y + ½)` has all three edge functions
//! `E_ab(p) = (b − a) × (p − a)` of the (counter-clockwise-normalised) screen triangle ≥ 0, a
//! zero counting only on top or left edges (the top-left rule of Vulkan/D3D). The view depth is
//! interpolated perspective-correctly, `1/z = Σ λ_i / z_i` with the screen-space barycentrics
//! `λ_i`; the nearest surface wins (strictly less: the first drawn wins ties, as a `Less` depth
//! test does). Colour = `round(255 · clamp(colour · shade))`.

use super::{light_direction, prepare, shade, Camera, Frame, SceneObject};
use crate::Result;
use glam::Vec2;

#[inline]
fn edge(a: Vec2, b: Vec2, p: Vec2) -> f32 {
    (b.x - a.x) * (p.y - a.y) - (b.y - a.y) * (p.x - a.x)
}

/// Whether a zero edge value counts as inside: top or left edge of a triangle whose interior is
/// where the edge functions are positive (screen y down).
#[inline]
fn top_left(a: Vec2, b: Vec2) -> bool {
    // inward normal of edge a→b is (−(b.y − a.y), b.x − a.x)
    let nx = -(b.y - a.y);
    let ny = b.x - a.x;
    nx > 0.0 || (nx == 0.0 && ny > 0.0)
}

/// Render `objects` seen by `cam` on the CPU. Errors: an invalid camera, an object with id 0,
/// a non-finite colour or an invalid mesh.
pub fn render_cpu(cam: &Camera, objects: &[SceneObject<'_>]) -> Result<Frame> {
    let faces = prepare(cam, objects)?;
    let (w, h) = (cam.width, cam.height);
    let mut fr = Frame::empty(w, h);
    let light = light_direction(cam);
    for f in &faces {
        let mut s = [Vec2::ZERO; 3];
        let mut z = [0f32; 3];
        let mut ok = true;
        for k in 0..3 {
            match cam.project(f.corners[k]) {
                Some(p) => {
                    s[k] = Vec2::new(p.x, p.y);
                    z[k] = p.z;
                }
                None => ok = false,
            }
        }
        if !ok {
            continue;
        }
        let mut area = edge(s[0], s[1], s[2]);
        if area == 0.0 || !area.is_finite() {
            continue;
        }
        if area < 0.0 {
            s.swap(1, 2);
            z.swap(1, 2);
            area = -area;
        }
        let lo = s[0].min(s[1]).min(s[2]);
        let hi = s[0].max(s[1]).max(s[2]);
        let x0 = (lo.x - 0.5).ceil().max(0.0) as usize;
        let y0 = (lo.y - 0.5).ceil().max(0.0) as usize;
        let x1 = ((hi.x - 0.5).floor() as i64).min(w as i64 - 1);
        let y1 = ((hi.y - 0.5).floor() as i64).min(h as i64 - 1);
        if x1 < x0 as i64 || y1 < y0 as i64 {
            continue;
        }
        let tl = [
            top_left(s[1], s[2]),
            top_left(s[2], s[0]),
            top_left(s[0], s[1]),
        ];
        let k = shade(f.normal, light);
        let rgb = f
            .colour
            .map(|c| ((c * k).clamp(0.0, 1.0) * 255.0).round() as u8);
        for y in y0..=y1 as usize {
            for x in x0..=x1 as usize {
                let p = Vec2::new(x as f32 + 0.5, y as f32 + 0.5);
                let e = [
                    edge(s[1], s[2], p),
                    edge(s[2], s[0], p),
                    edge(s[0], s[1], p),
                ];
                if (0..3).any(|i| e[i] < 0.0 || (e[i] == 0.0 && !tl[i])) {
                    continue;
                }
                let inv = (e[0] / z[0] + e[1] / z[1] + e[2] / z[2]) / area;
                let d = 1.0 / inv;
                let i = y * w + x;
                if d < fr.depth[i] && d >= cam.near && d <= cam.far {
                    fr.depth[i] = d;
                    fr.mask[i] = f.id;
                    fr.rgb[i * 3..i * 3 + 3].copy_from_slice(&rgb);
                }
            }
        }
    }
    Ok(fr)
}
