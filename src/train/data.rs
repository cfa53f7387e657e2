//! Where training batches come from: the [`Dataset`] trait and a built-in procedural dataset
//! ([`ShapesDataset`]) so that `contactgen train` works before real data is plugged in.

use crate::flow::rng::Rng;
use crate::models::dinov2::imagenet_normalise;
use crate::{Error, Result};

/// One training batch.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Batch {
    pub batch: usize,
    /// Grid side R of the occupancy.
    pub resolution: usize,
    /// `[B, R³]` 0/1 occupancy, voxel (i, j, k) at `i·R² + j·R + k` (the VAE input order).
    pub occupancy: Vec<f32>,
    /// Side S of the images (0 when the batch has none).
    pub image_size: usize,
    /// `[B, 3, S, S]` ImageNet-normalised RGB for the image encoder (flow training).
    pub images: Vec<f32>,
    /// Amodal3R: `[B, 1369]` visible-pixel and occluder-pixel ratios per 14×14 patch of the
    /// 518² image (empty for TRELLIS models).
    pub vis_ratio: Vec<f32>,
    pub occ_ratio: Vec<f32>,
}

/// A source of training batches. `sample` must draw all randomness from `rng` (the trainer
/// seeds it per step, which makes resumed runs reproduce uninterrupted ones).
pub trait Dataset {
    fn sample(&mut self, rng: &mut Rng, batch: usize) -> Result<Batch>;
}

/// Random unions of 1–3 spheres / axis-aligned boxes inside the unit cube, voxelised at voxel
/// centres, with an orthographic depth-shaded silhouette along +x as the image and, for
/// Amodal3R, a random rectangular occluder drawn over it.
#[derive(Clone, Debug)]
pub struct ShapesDataset {
    pub resolution: usize,
    /// 0 = no images (VAE training).
    pub image_size: usize,
    pub amodal: bool,
}

enum Prim {
    Sphere([f64; 3], f64),
    Box([f64; 3], [f64; 3]),
}

impl Prim {
    fn inside(&self, p: [f64; 3]) -> bool {
        match self {
            Prim::Sphere(c, r) => (0..3).map(|a| (p[a] - c[a]).powi(2)).sum::<f64>() <= r * r,
            Prim::Box(c, h) => (0..3).all(|a| (p[a] - c[a]).abs() <= h[a]),
        }
    }
}

impl ShapesDataset {
    fn shape(&self, rng: &mut Rng) -> Vec<f32> {
        let r = self.resolution;
        let n = 1 + (rng.uniform() * 3.0) as usize;
        let mut u = |lo: f64, hi: f64| lo + (hi - lo) * rng.uniform();
        let prims: Vec<Prim> = (0..n.min(3))
            .map(|_| {
                let c = [u(-0.2, 0.2), u(-0.2, 0.2), u(-0.2, 0.2)];
                if u(0.0, 1.0) < 0.5 {
                    Prim::Sphere(c, u(0.12, 0.3))
                } else {
                    Prim::Box(c, [u(0.08, 0.28), u(0.08, 0.28), u(0.08, 0.28)])
                }
            })
            .collect();
        let mut g = vec![0f32; r * r * r];
        for i in 0..r {
            for j in 0..r {
                for k in 0..r {
                    let p = [i, j, k].map(|v| (v as f64 + 0.5) / r as f64 - 0.5);
                    if prims.iter().any(|q| q.inside(p)) {
                        g[(i * r + j) * r + k] = 1.0;
                    }
                }
            }
        }
        g
    }

    /// Depth-shaded silhouette along +x of a grid, `[3, S, S]` in [0, 1] (white background),
    /// and the object mask `[S, S]`.
    fn render(&self, g: &[f32], colour: [f32; 3]) -> (Vec<f32>, Vec<bool>) {
        let (r, s) = (self.resolution, self.image_size);
        let mut img = vec![1f32; 3 * s * s];
        let mut obj = vec![false; s * s];
        for py in 0..s {
            for px in 0..s {
                // image row = −z (up), column = y
                let j = px * r / s;
                let k = r - 1 - py * r / s;
                if let Some(i) = (0..r).find(|&i| g[(i * r + j) * r + k] > 0.5) {
                    let shade = 1.0 - 0.7 * i as f32 / r as f32;
                    for (ch, c) in colour.iter().enumerate() {
                        img[ch * s * s + py * s + px] = c * shade;
                    }
                    obj[py * s + px] = true;
                }
            }
        }
        (img, obj)
    }
}

/// Fraction of `true` pixels per 14×14 patch of a 518² mask (37² values).
fn patch_ratio(m: &[bool], s: usize) -> Vec<f32> {
    const P: usize = 14;
    let g = s / P;
    let mut out = vec![0f32; g * g];
    for gy in 0..g {
        for gx in 0..g {
            let mut c = 0;
            for y in gy * P..(gy + 1) * P {
                for x in gx * P..(gx + 1) * P {
                    c += m[y * s + x] as usize;
                }
            }
            out[gy * g + gx] = c as f32 / (P * P) as f32;
        }
    }
    out
}

impl Dataset for ShapesDataset {
    fn sample(&mut self, rng: &mut Rng, batch: usize) -> Result<Batch> {
        let (r, s) = (self.resolution, self.image_size);
        if r == 0 || batch == 0 {
            return Err(Error::invalid(
                "shapes dataset: resolution and batch must be > 0",
            ));
        }
        if self.amodal && s != 518 {
            return Err(Error::invalid(format!(
                "shapes dataset: Amodal3R masks need 518² images (37² patches of 14), got {s}"
            )));
        }
        let mut b = Batch {
            batch,
            resolution: r,
            image_size: s,
            ..Default::default()
        };
        for _ in 0..batch {
            let g = self.shape(rng);
            if s > 0 {
                let colour = [0.2, 0.2, 0.2].map(|c: f32| c + 0.7 * rng.uniform() as f32);
                let (mut img, obj) = self.render(&g, colour);
                if self.amodal {
                    let w = (s as f64 * (0.15 + 0.3 * rng.uniform())) as usize;
                    let h = (s as f64 * (0.15 + 0.3 * rng.uniform())) as usize;
                    let x0 = (rng.uniform() * (s - w) as f64) as usize;
                    let y0 = (rng.uniform() * (s - h) as f64) as usize;
                    let mut occ = vec![false; s * s];
                    for y in y0..y0 + h {
                        for x in x0..x0 + w {
                            occ[y * s + x] = true;
                            for ch in 0..3 {
                                img[ch * s * s + y * s + x] = 0.5;
                            }
                        }
                    }
                    let vis: Vec<bool> = obj.iter().zip(&occ).map(|(&o, &c)| o && !c).collect();
                    b.vis_ratio.extend(patch_ratio(&vis, s));
                    b.occ_ratio.extend(patch_ratio(&occ, s));
                }
                imagenet_normalise(&mut img, s * s);
                b.images.extend(img);
            }
            b.occupancy.extend(g);
        }
        Ok(b)
    }
}
