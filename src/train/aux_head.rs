//! The **patch-geometry auxiliary head** (`"aux_head": {"weight": w}` in a flow config), used
//! only in training: a linear map from each image patch token of the condition to the complete
//! object's geometry along that patch's rays, so the image encoder gets a dense, direct signal
//! for what the flow has to read from the picture (the denoising loss alone gives it about 5 %
//! of the loss at t = 0.9, `docs/training.md`). The head is not exported: the released layout
//! and the loaders do not change.
//!
//! **Targets** ([`patch_targets`]), per patch `p` of the `g × g` grid, from the training
//! target's solid occupancy `[R³]` in the view frame ([`crate::pipeline::GeneratorFrame::View`];
//! voxel `(i, j, k)` spans `[i/R − ½, (i+1)/R − ½]` on x, and so on) seen by the view frame's
//! reference camera ([`super::pos_init::reference_camera`]: TRELLIS camera at yaw −90°, pitch 0,
//! radius 2, fov 40°), over `S × S` = [`SUBRAYS`]² rays through the patch (at pixel offsets
//! `(s + ½)/S`), each marched in view depth `z ∈ [2 − √3/2, 2 + √3/2]` in [`MARCH_STEPS`] equal
//! steps (sample at each step's centre):
//! - `a_p` coverage: the fraction of rays that hit an occupied voxel — the object's *amodal*
//!   silhouette, hidden parts included;
//! - `f_p`, `b_p`: the mean over the hitting rays of the first and the last hit's depth,
//!   normalised `(z − (2 − √3/2)) / √3` to `[0, 1]` (0 where no ray hits).
//!
//! **Loss** of one image with patch tokens `x_p ∈ R^C` (rows `1 + registers ..` of the
//! condition, after its LayerNorm), head `W [3, C]`, `c [3]` and, with `"patch_bias": true`, a
//! per-patch bias `d [P, 3]` (it holds the position prior — objects sit in the middle of the
//! crop — which a head shared by all patches cannot read from the tokens), `ŷ_p = W·x_p + c + d_p`:
//! `L = (1/P)·Σ_p (ŷ_p0 − a_p)² + Σ_p a_p·((ŷ_p1 − f_p)² + (ŷ_p2 − b_p)²) / max(Σ_p a_p, 1)`.
//! The batch loss adds `w/B·Σ_i L_i` over the items whose condition was kept. Backward by hand
//! ([`loss_and_grads`]), checked against finite differences in `tests/aux_head.rs`.

use crate::render::camera::TRELLIS_RADIUS;
use crate::{Error, Result};

/// Model name of the head in the parameter store (`aux_head/weight`, `aux_head/bias`,
/// `aux_head/patch_bias`).
pub const AUX_HEAD: &str = "aux_head";
/// Outputs per patch: coverage, front depth, back depth.
pub const AUX_OUT: usize = 3;
/// Rays per patch side.
pub const SUBRAYS: usize = 3;
/// Samples along each ray.
pub const MARCH_STEPS: usize = 128;

/// `[g², 3]` targets `(a, f, b)` of the module doc for one occupancy `[R³]` (values > 0 are
/// occupied).
pub fn patch_targets(occupancy: &[f32], res: usize, grid: usize) -> Result<Vec<f32>> {
    if res == 0 || grid == 0 || occupancy.len() != res * res * res {
        return Err(Error::invalid(format!(
            "aux head targets: occupancy of {} values is not a {res}³ grid (patch grid {grid})",
            occupancy.len()
        )));
    }
    let cam = super::pos_init::reference_camera(grid)?;
    let half = 3f32.sqrt() / 2.0;
    let (z0, span) = (TRELLIS_RADIUS - half, 2.0 * half);
    let rf = res as f32;
    let occupied = |p: glam::Vec3| -> bool {
        let idx = |x: f32| {
            let v = ((x + 0.5) * rf).floor();
            (v >= 0.0 && v < rf).then_some(v as usize)
        };
        match (idx(p.x), idx(p.y), idx(p.z)) {
            (Some(i), Some(j), Some(k)) => occupancy[(i * res + j) * res + k] > 0.0,
            _ => false,
        }
    };
    let mut out = vec![0f32; grid * grid * AUX_OUT];
    for r in 0..grid {
        for c in 0..grid {
            let (mut hits, mut front, mut back) = (0usize, 0f32, 0f32);
            for sy in 0..SUBRAYS {
                for sx in 0..SUBRAYS {
                    let u = c as f32 + (sx as f32 + 0.5) / SUBRAYS as f32;
                    let v = r as f32 + (sy as f32 + 0.5) / SUBRAYS as f32;
                    // points along the ray are affine in the view depth z
                    let o = cam.unproject(u, v, 0.0);
                    let d = cam.unproject(u, v, 1.0) - o;
                    let (mut first, mut last) = (None, 0f32);
                    for s in 0..MARCH_STEPS {
                        let t = (s as f32 + 0.5) / MARCH_STEPS as f32;
                        if occupied(o + d * (z0 + t * span)) {
                            first.get_or_insert(t);
                            last = t;
                        }
                    }
                    if let Some(f) = first {
                        hits += 1;
                        front += f;
                        back += last;
                    }
                }
            }
            let o = &mut out[(r * grid + c) * AUX_OUT..][..AUX_OUT];
            o[0] = hits as f32 / (SUBRAYS * SUBRAYS) as f32;
            if hits > 0 {
                o[1] = front / hits as f32;
                o[2] = back / hits as f32;
            }
        }
    }
    Ok(out)
}

/// Gradients of [`loss_and_grads`].
#[derive(Clone, Debug, PartialEq)]
pub struct AuxGrads {
    /// `dL/dx` `[P, C]`.
    pub tokens: Vec<f32>,
    /// `dL/dW` `[3, C]`.
    pub weight: Vec<f32>,
    /// `dL/dc` `[3]`.
    pub bias: Vec<f32>,
    /// `dL/dd` `[P, 3]` (empty without a per-patch bias).
    pub patch_bias: Vec<f32>,
}

impl AuxGrads {
    /// Add `k ·` the parameter gradients (weight, bias, patch bias) of `other` to these (for a
    /// batch sum; `tokens` is per item and left alone).
    pub fn add_params_scaled(&mut self, other: &AuxGrads, k: f32) {
        for (a, b) in [
            (&mut self.weight, &other.weight),
            (&mut self.bias, &other.bias),
            (&mut self.patch_bias, &other.patch_bias),
        ] {
            a.iter_mut().zip(b).for_each(|(a, d)| *a += k * d);
        }
    }

    /// Zero parameter gradients of the same sizes (no `tokens`): the start of a batch sum.
    pub fn params_zeroed(&self) -> AuxGrads {
        AuxGrads {
            tokens: Vec::new(),
            weight: vec![0.0; self.weight.len()],
            bias: vec![0.0; self.bias.len()],
            patch_bias: vec![0.0; self.patch_bias.len()],
        }
    }

    /// The parameter gradients under their store keys (`aux_head/…`; the patch bias only
    /// when the head has one).
    pub fn into_params(self) -> Vec<(String, Vec<f32>)> {
        let mut v = vec![
            (format!("{AUX_HEAD}/weight"), self.weight),
            (format!("{AUX_HEAD}/bias"), self.bias),
        ];
        if !self.patch_bias.is_empty() {
            v.push((format!("{AUX_HEAD}/patch_bias"), self.patch_bias));
        }
        v
    }
}

/// The head's parameters: `weight [3, C]`, `bias [3]`, optional `patch_bias [P, 3]`.
#[derive(Clone, Debug, PartialEq)]
pub struct AuxHead {
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    pub patch_bias: Option<Vec<f32>>,
}

impl AuxHead {
    /// The head from a parameter store (`aux_head/weight`, `/bias`, and `/patch_bias` if the store
    /// has it).
    pub fn from_store(store: &super::store::ParamStore) -> Result<AuxHead> {
        let get = |k: &str| {
            store
                .params
                .get(&format!("{AUX_HEAD}/{k}"))
                .map(|p| p.data.clone())
        };
        let need = |k: &str| {
            get(k).ok_or_else(|| {
                Error::invalid(format!(
                    "\"aux_head\" is set but the parameters have no {AUX_HEAD}/{k}"
                ))
            })
        };
        Ok(AuxHead {
            weight: need("weight")?,
            bias: need("bias")?,
            patch_bias: get("patch_bias"),
        })
    }

    /// [`loss_and_grads`] with this head.
    pub fn loss_and_grads(&self, tokens: &[f32], targets: &[f32]) -> Result<(f64, AuxGrads)> {
        loss_and_grads(
            tokens,
            &self.weight,
            &self.bias,
            self.patch_bias.as_deref(),
            targets,
        )
    }

    /// The head's loss and gradients for one image: `condition` is its whole condition
    /// `[T, C]`, whose `grid²` patch tokens start at row `patch0` (`tokens` of the gradients are
    /// those rows'), against the [`patch_targets`] of its occupancy `[res³]`.
    pub fn image_loss(
        &self,
        condition: &[f32],
        patch0: usize,
        grid: usize,
        occupancy: &[f32],
        res: usize,
    ) -> Result<(f64, AuxGrads)> {
        let c = self.weight.len() / AUX_OUT;
        let rows = patch0 * c..(patch0 + grid * grid) * c;
        let x = condition.get(rows).ok_or_else(|| {
            Error::invalid(format!(
                "aux head: a condition of {} values has no {} patch tokens of {c} channels from \
                 row {patch0}",
                condition.len(),
                grid * grid
            ))
        })?;
        self.loss_and_grads(x, &patch_targets(occupancy, res, grid)?)
    }
}

/// `L` of the module doc and its gradients for patch tokens `tokens [P, C]`, head
/// `weight [3, C]`, `bias [3]`, optional `patch_bias [P, 3]` and `targets [P, 3]`:
/// `dL/dŷ_p0 = 2(ŷ_p0 − a_p)/P`, `dL/dŷ_p1 = 2·a_p·(ŷ_p1 − f_p)/max(Σa, 1)` (and so for
/// `ŷ_p2`), then `dW = Σ_p dŷ_p·x_pᵀ`, `dc = Σ_p dŷ_p`, `dd_p = dŷ_p`, `dx_p = Wᵀ·dŷ_p`.
pub fn loss_and_grads(
    tokens: &[f32],
    weight: &[f32],
    bias: &[f32],
    patch_bias: Option<&[f32]>,
    targets: &[f32],
) -> Result<(f64, AuxGrads)> {
    let c = weight.len() / AUX_OUT;
    let p = targets.len() / AUX_OUT;
    if c == 0
        || weight.len() != AUX_OUT * c
        || bias.len() != AUX_OUT
        || targets.len() != p * AUX_OUT
        || tokens.len() != p * c
        || patch_bias.is_some_and(|d| d.len() != targets.len())
    {
        return Err(Error::invalid(format!(
            "aux head: tokens {} values, weight {}, bias {}, patch bias {:?}, targets {}: expected \
             [P, C], [3, C], [3], [P, 3], [P, 3]",
            tokens.len(),
            weight.len(),
            bias.len(),
            patch_bias.map(|d| d.len()),
            targets.len()
        )));
    }
    let cover: f64 = (0..p).map(|i| targets[i * AUX_OUT] as f64).sum();
    let depth_norm = cover.max(1.0);
    let mut loss = 0f64;
    let mut g = AuxGrads {
        tokens: vec![0.0; p * c],
        weight: vec![0.0; AUX_OUT * c],
        bias: vec![0.0; AUX_OUT],
        patch_bias: if patch_bias.is_some() {
            vec![0.0; p * AUX_OUT]
        } else {
            Vec::new()
        },
    };
    for i in 0..p {
        let x = &tokens[i * c..(i + 1) * c];
        let y = &targets[i * AUX_OUT..(i + 1) * AUX_OUT];
        let a = y[0] as f64;
        let mut dy = [0f64; AUX_OUT];
        for k in 0..AUX_OUT {
            let w = &weight[k * c..(k + 1) * c];
            let pred = bias[k] as f64
                + patch_bias.map_or(0.0, |d| d[i * AUX_OUT + k] as f64)
                + w.iter()
                    .zip(x)
                    .map(|(&wi, &xi)| wi as f64 * xi as f64)
                    .sum::<f64>();
            let e = pred - y[k] as f64;
            let (scale, norm) = if k == 0 {
                (1.0, p as f64)
            } else {
                (a, depth_norm)
            };
            loss += scale * e * e / norm;
            dy[k] = 2.0 * scale * e / norm;
        }
        let dx = &mut g.tokens[i * c..(i + 1) * c];
        for k in 0..AUX_OUT {
            if dy[k] == 0.0 {
                continue;
            }
            let w = &weight[k * c..(k + 1) * c];
            let dw = &mut g.weight[k * c..(k + 1) * c];
            for j in 0..c {
                dx[j] += (dy[k] * w[j] as f64) as f32;
                dw[j] += (dy[k] * x[j] as f64) as f32;
            }
            g.bias[k] += dy[k] as f32;
            if let Some(d) = g.patch_bias.get_mut(i * AUX_OUT + k) {
                *d = dy[k] as f32;
            }
        }
    }
    Ok((loss, g))
}

/// Add the head's parameters (`weight` N(0, 0.02²) from `seed`, `bias` zero and, for
/// `patches = Some(P)`, `patch_bias [P, 3]` zero; F32, trainable, weight decay on `weight` only)
/// for a `channels`-wide condition.
pub fn add_params(
    store: &mut super::store::ParamStore,
    channels: usize,
    patches: Option<usize>,
    seed: u64,
) {
    let mut rng = crate::flow::rng::Rng::new(seed ^ 0xA0C5_4EAD);
    let w: Vec<f32> = rng
        .normals(AUX_OUT * channels)
        .into_iter()
        .map(|x| 0.02 * x)
        .collect();
    let mut tensors = vec![
        ("weight", vec![AUX_OUT, channels], w),
        ("bias", vec![AUX_OUT], vec![0.0; AUX_OUT]),
    ];
    if let Some(p) = patches {
        tensors.push(("patch_bias", vec![p, AUX_OUT], vec![0.0; p * AUX_OUT]));
    }
    for (k, shape, data) in tensors {
        store.params.insert(
            format!("{AUX_HEAD}/{k}"),
            super::store::Param {
                decay: k == "weight",
                shape,
                data,
                dtype: crate::weights::FileDType::F32,
                trainable: true,
            },
        );
    }
}
