//! The per-object PNG panel: five `side × side` tiles in a row —
//! 1. the input image (occluder black);
//! 2. the unguided prediction's error heatmap;
//! 3. the feature-guided prediction's error heatmap;
//! 4. a ×4 zoom (less when needed to fit the segment) around one contact (the first) on the feature-guided heatmap (the unguided one
//!    when feature guidance was not run), with the segment from the contact to its nearest
//!    predicted surface point (white; nearest point magenta);
//! 5. the mesh view ([`mesh_view`]): the GT in gray with the unguided prediction in blue and the
//!    feature-guided one in green, shaded, from the input camera, contacts as yellow crosses.
//!
//! A heatmap renders the prediction (GT frame) from the same camera and colours each pixel by the
//! one-sided point-wise Chamfer distance of its surface point to the GT surface,
//! [`colour_map`] over [0, [`HEAT_MAX`]]; background black. Contacts are yellow crosses (where
//! they project; they are on the hidden side). A tile whose method did not run (or whose
//! prediction is empty) is dark grey.

use crate::geometry::{point_mesh_distance, Mesh};
use crate::render::{Camera, Renderer, SceneObject};
use crate::vision::Image8;
use crate::Result;
use glam::{Vec2, Vec3};
use parry3d::query::PointQuery;

/// Distance (unit frame) mapped to the top of the colour scale.
pub const HEAT_MAX: f32 = 0.05;

/// Piecewise-linear blue → cyan → green → yellow → red for `t` in [0, 1] (clamped).
pub fn colour_map(t: f32) -> [u8; 3] {
    let stops = [
        [0.0f32, 0.0, 0.6],
        [0.0, 0.8, 1.0],
        [0.0, 0.8, 0.0],
        [1.0, 0.9, 0.0],
        [0.9, 0.0, 0.0],
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        1.0
    } * 4.0;
    let k = (t.floor() as usize).min(3);
    let f = t - k as f32;
    let c: Vec<u8> = (0..3)
        .map(|i| ((stops[k][i] * (1.0 - f) + stops[k + 1][i] * f) * 255.0).round() as u8)
        .collect();
    [c[0], c[1], c[2]]
}

/// A dark-grey tile.
pub fn blank(side: usize) -> Image8 {
    Image8::filled(side, side, 3, 40)
}

/// The error heatmap of `pred` (GT frame) against `gt` seen by `cam`, and the mean of the
/// per-pixel distances.
pub fn heatmap(
    renderer: &Renderer<'_>,
    cam: &Camera,
    pred: &Mesh,
    gt: &Mesh,
) -> Result<(Image8, f64)> {
    let fr = renderer.render(
        cam,
        &[SceneObject {
            mesh: pred,
            colour: [1.0; 3],
            id: 1,
        }],
    )?;
    let mut img = Image8::filled(cam.width, cam.height, 3, 0);
    let mut idx = Vec::new();
    let mut pts = Vec::new();
    for y in 0..fr.height {
        for x in 0..fr.width {
            if let Some(p) = fr.point(cam, x, y) {
                idx.push(y * fr.width + x);
                pts.push(p);
            }
        }
    }
    if pts.is_empty() {
        return Ok((img, 0.0));
    }
    let d = point_mesh_distance(gt, &pts)?;
    for (&i, &di) in idx.iter().zip(&d) {
        img.data[i * 3..i * 3 + 3].copy_from_slice(&colour_map(di / HEAT_MAX));
    }
    let mean = d.iter().map(|&v| v as f64).sum::<f64>() / d.len() as f64;
    Ok((img, mean))
}

fn put(img: &mut Image8, x: i64, y: i64, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as usize) < img.width && (y as usize) < img.height {
        let i = (y as usize * img.width + x as usize) * 3;
        img.data[i..i + 3].copy_from_slice(&c);
    }
}

/// A `+` of half-size `r` pixels at continuous pixel position `p`.
pub fn cross(img: &mut Image8, p: Vec2, r: i64, c: [u8; 3]) {
    let (x, y) = (p.x.floor() as i64, p.y.floor() as i64);
    for k in -r..=r {
        put(img, x + k, y, c);
        put(img, x, y + k, c);
    }
}

/// A 1-pixel line from `a` to `b` (continuous pixel positions).
pub fn line(img: &mut Image8, a: Vec2, b: Vec2, c: [u8; 3]) {
    let n = (b - a).abs().max_element().ceil().max(1.0) as usize;
    for k in 0..=n {
        let p = a + (b - a) * (k as f32 / n as f32);
        put(img, p.x.floor() as i64, p.y.floor() as i64, c);
    }
}

const YELLOW: [u8; 3] = [255, 230, 0];

/// Draw every contact as a yellow cross on `img`.
pub fn draw_contacts(img: &mut Image8, cam: &Camera, contacts: &[Vec3]) {
    let r = (img.width as i64 / 100).max(2);
    for c in contacts {
        if let Some(q) = cam.project(*c) {
            cross(img, Vec2::new(q.x, q.y), r, YELLOW);
        }
    }
}

/// The zoom tile (×4, or less to fit both ends) around `contact` of `heat`, with the segment to the nearest point of `pred`.
pub fn zoom_tile(heat: &Image8, cam: &Camera, pred: &Mesh, contact: Vec3) -> Result<Image8> {
    let side = heat.width;
    let mut out = blank(side);
    let tm = pred.to_trimesh("prediction")?;
    let near = tm.project_local_point(contact, false).point;
    let (Some(a), Some(b)) = (cam.project(contact), cam.project(near)) else {
        return Ok(out);
    };
    let (a, b) = (Vec2::new(a.x, a.y), Vec2::new(b.x, b.y));
    // ×4, or less so that both ends fit with a margin
    let win = (side as f32 / 4.0)
        .max(1.5 * (a - b).abs().max_element())
        .min(side as f32);
    let zoom = side as f32 / win;
    let centre = 0.5 * (a + b);
    let origin = centre - Vec2::splat(0.5 * win);
    for y in 0..side {
        for x in 0..side {
            let s = origin + Vec2::new(x as f32 + 0.5, y as f32 + 0.5) / zoom;
            let (sx, sy) = (s.x.floor() as i64, s.y.floor() as i64);
            if sx >= 0 && sy >= 0 && (sx as usize) < heat.width && (sy as usize) < heat.height {
                let i = (sy as usize * heat.width + sx as usize) * 3;
                let o = (y * side + x) * 3;
                out.data[o..o + 3].copy_from_slice(&heat.data[i..i + 3]);
            }
        }
    }
    let to_tile = |p: Vec2| (p - origin) * zoom;
    line(&mut out, to_tile(a), to_tile(b), [255, 255, 255]);
    cross(&mut out, to_tile(b), 2, [255, 0, 255]);
    cross(&mut out, to_tile(a), (side as i64 / 40).max(3), YELLOW);
    Ok(out)
}

/// The mesh view tile: `gt` (gray), `unguided` (blue) and `guided` (green), all in the GT frame,
/// rendered opaque together from `cam` (where surfaces overlap the nearest shows: gray where the
/// GT lies outside both predictions), with `contacts` as yellow crosses. Missing or empty
/// predictions are left out.
pub fn mesh_view(
    renderer: &Renderer<'_>,
    cam: &Camera,
    gt: &Mesh,
    unguided: Option<&Mesh>,
    guided: Option<&Mesh>,
    contacts: &[Vec3],
) -> Result<Image8> {
    let mut objects = vec![SceneObject {
        mesh: gt,
        colour: [0.62, 0.62, 0.62],
        id: 1,
    }];
    for (m, colour, id) in [
        (unguided, [0.15, 0.35, 0.95], 2),
        (guided, [0.15, 0.8, 0.25], 3),
    ] {
        if let Some(m) = m.filter(|m| !m.faces.is_empty()) {
            objects.push(SceneObject {
                mesh: m,
                colour,
                id,
            });
        }
    }
    let mut img = renderer.render(cam, &objects)?.image();
    draw_contacts(&mut img, cam, contacts);
    Ok(img)
}

/// Tiles side by side → one `(number of tiles)·side × side` RGB image.
pub fn compose(tiles: &[Image8]) -> Image8 {
    let side = tiles[0].height;
    let w = side * tiles.len();
    let mut out = Image8::filled(w, side, 3, 0);
    for (k, t) in tiles.iter().enumerate() {
        for y in 0..side.min(t.height) {
            for x in 0..side.min(t.width) {
                let i = (y * t.width + x) * 3;
                let o = (y * w + k * side + x) * 3;
                out.data[o..o + 3].copy_from_slice(&t.data[i..i + 3]);
            }
        }
    }
    out
}
