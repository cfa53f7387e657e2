//! CPU reference of the sparse-tensor family of stage 2 (issue 17): coordinate sets, the
//! neighbour index, the submanifold 3³ convolution (spconv `SubMConv3d` = TRELLIS `SparseConv3d`
//! with stride 1) with its backward, spconv's kernel-size-1 conv, `SparseDownsample` (upstream's
//! "mean", which counts the zero it starts from: [`Downsample::mean`]),
//! `SparseUpsample` (nearest), `SparseSubdivide`, the per-sample GroupNorm, the row gather and
//! the variable-length (segment) attention of the swin windows. Facts:
//! `shared/fixtures/upstream/stage2/README.md` §4 and §7. The WGSL dispatch of the same maths
//! (`kernels/sparse.wgsl`) is in [`gpu`]; both are reached through the sparse methods of
//! [`crate::Backend`].
//!
//! **Layout.** A sparse tensor is `coords [N, 4]` int32 `(b, x, y, z)` plus `feats [N, C]`
//! row-major f32; rows are batch-contiguous (`b` non-decreasing), sites unique. Every op keeps
//! its input's row order except where the resolution changes (downsampled sites are sorted by
//! `(b, x, y, z)`, subdivided rows are parent-major).
//!
//! **Submanifold conv** (output sites = input sites, same order):
//! `out[p] = bias + Σ_{a,b,c ∈ {0,1,2}} W[:, a, b, c, :] · x[p + (a−1, b−1, c−1)]`, summed over the
//! active neighbours of the same sample only; `W` is `[Co, kx, ky, kz, Ci]` (spconv KRSC). It runs
//! as a gather-GEMM: for each of the 27 offsets the neighbour rows are gathered into `[N, Ci]`
//! (zeros where absent) and multiplied by that offset's `[Ci, Co]` slice of the weight.
//!
//! **Index data on a backend.** Neighbour tables, row indices, pooling lists and segment offsets
//! travel as ordinary f32 tensors holding integers (as [`crate::Backend::upload_pairs`] stores
//! its pairs), exact below [`MAX_ROWS`] = 2²⁴; `-1` marks an absent neighbour / a zero row. The
//! encoders are [`neighbour_table`], [`index_f32`] and [`offsets_f32`]; [`decode_index`] reads
//! them back, refusing anything that is not such an integer.

use super::matmul::gemm;
use crate::{Error, Result};
use std::collections::HashMap;
use std::ops::Range;

pub mod gpu;

/// Marks an absent neighbour in [`Neighbours`] (and a zero row in a [`gather_rows`] index).
pub const NONE: u32 = u32::MAX;

/// Rows an index tensor can address: integers are stored as f32, exact below 2²⁴.
pub const MAX_ROWS: usize = 1 << 24;

fn check_rows(op: &str, n: usize) -> Result<()> {
    if n >= MAX_ROWS {
        return Err(Error::invalid(format!(
            "{op}: {n} rows: sparse indices are stored as f32 and must stay below 2^24"
        )));
    }
    Ok(())
}

/// `idx` as f32 ([`NONE`] → −1); every index must be below [`MAX_ROWS`].
pub fn index_f32(op: &str, idx: &[u32]) -> Result<Vec<f32>> {
    idx.iter()
        .map(|&i| {
            if i == NONE {
                Ok(-1.0)
            } else if (i as usize) < MAX_ROWS {
                Ok(i as f32)
            } else {
                Err(Error::invalid(format!(
                    "{op}: index {i} does not fit an f32 index (below 2^24)"
                )))
            }
        })
        .collect()
}

/// A [`Neighbours`] table as `[N, 27]` f32 (−1 = absent).
pub fn neighbour_table(nb: &Neighbours) -> Result<Vec<f32>> {
    check_rows("neighbour table", nb.rows.len())?;
    Ok(nb
        .rows
        .iter()
        .flat_map(|r| r.iter().map(|&q| if q == NONE { -1.0 } else { q as f32 }))
        .collect())
}

/// Segment offsets as f32, checked: from 0, non-decreasing, below [`MAX_ROWS`].
pub fn offsets_f32(op: &str, offsets: &[usize]) -> Result<Vec<f32>> {
    let n = offsets.last().copied().unwrap_or(0);
    check_rows(op, n)?;
    check_offsets(op, offsets, n)?;
    Ok(offsets.iter().map(|&o| o as f32).collect())
}

/// Read an f32 index tensor back: −1 → [`NONE`]; anything else must be an integer in
/// `0..limit` (an error naming `op` and `what` otherwise).
pub fn decode_index(op: &str, what: &str, v: &[f32], limit: usize) -> Result<Vec<u32>> {
    v.iter()
        .enumerate()
        .map(|(i, &x)| {
            if x == -1.0 {
                Ok(NONE)
            } else if x >= 0.0 && x.fract() == 0.0 && (x as usize) < limit {
                Ok(x as u32)
            } else {
                Err(Error::shape(
                    op,
                    format!("{what}[{i}] = {x} is not −1 or a row index below {limit}"),
                ))
            }
        })
        .collect()
}

/// Read f32 segment offsets back and check them over `n` rows.
pub fn decode_offsets(op: &str, v: &[f32], n: usize) -> Result<Vec<usize>> {
    let o: Vec<usize> = decode_index(op, "offsets", v, n + 1)?
        .into_iter()
        .map(|x| if x == NONE { usize::MAX } else { x as usize })
        .collect();
    check_offsets(op, &o, n)?;
    Ok(o)
}

/// Shapes of a submanifold conv: `x [N, Ci]`, `w [Co, 3, 3, 3, Ci]`, `b [Co]`, `nbr [N, 27]`
/// → `(N, Ci, Co)`.
pub fn conv_shapes(
    op: &str,
    x: &[usize],
    w: &[usize],
    b: Option<&[usize]>,
    nbr: &[usize],
) -> Result<(usize, usize, usize)> {
    let bad = || {
        Error::shape(
            op,
            format!(
                "x {x:?} must be [N, Ci], w {w:?} [Co, 3, 3, 3, Ci], neighbours {nbr:?} [N, 27]{}",
                b.map_or(String::new(), |b| format!(", bias {b:?} [Co]"))
            ),
        )
    };
    if x.len() != 2 || w.len() != 5 || w[1..4] != [3, 3, 3] || w[4] != x[1] || nbr != [x[0], 27] {
        return Err(bad());
    }
    if b.is_some_and(|b| b != [w[0]]) {
        return Err(bad());
    }
    Ok((x[0], x[1], w[0]))
}

/// Shapes of a submanifold conv's input gradient: `dy [N, Co]`, `w [Co, 3, 3, 3, Ci]`,
/// `nbr [N, 27]` → `(N, Ci, Co)`.
pub fn conv_backward_shapes(
    op: &str,
    dy: &[usize],
    w: &[usize],
    nbr: &[usize],
) -> Result<(usize, usize, usize)> {
    if dy.len() != 2 || w.len() != 5 || w[1..4] != [3, 3, 3] || w[0] != dy[1] || nbr != [dy[0], 27]
    {
        return Err(Error::shape(
            op,
            format!(
                "dy {dy:?} must be [N, Co], w {w:?} [Co, 3, 3, 3, Ci], neighbours {nbr:?} [N, 27]"
            ),
        ));
    }
    Ok((dy[0], w[4], w[0]))
}

/// `(rows, cols)` of a rank-2 shape.
pub fn rows_cols(op: &str, what: &str, s: &[usize]) -> Result<(usize, usize)> {
    match s {
        [r, c] => Ok((*r, *c)),
        _ => Err(Error::shape(op, format!("{what} {s:?} must be [rows, C]"))),
    }
}

/// A rank-1 shape's length.
pub fn len1(op: &str, what: &str, s: &[usize]) -> Result<usize> {
    match s {
        [n] => Ok(*n),
        _ => Err(Error::shape(op, format!("{what} {s:?} must be rank 1"))),
    }
}

/// A validated coordinate set: batch-contiguous rows, unique sites, non-negative spatial coords.
#[derive(Clone, Debug, PartialEq)]
pub struct SparseCoords {
    pub coords: Vec<[i32; 4]>,
    /// Rows of sample `b` (samples `0..=max b`; a sample without rows has an empty range).
    pub ranges: Vec<Range<usize>>,
}

impl SparseCoords {
    /// Check and index `coords` (`what` names the tensor in errors).
    pub fn new(coords: Vec<[i32; 4]>, what: &str) -> Result<SparseCoords> {
        let mut ranges: Vec<Range<usize>> = Vec::new();
        let mut seen: HashMap<[i32; 4], usize> = HashMap::with_capacity(coords.len());
        for (i, c) in coords.iter().enumerate() {
            if c.iter().any(|&v| v < 0) {
                return Err(Error::shape(
                    what,
                    format!("row {i}: coords {c:?} must be non-negative (b, x, y, z)"),
                ));
            }
            let b = c[0] as usize;
            if b + 1 < ranges.len() {
                return Err(Error::shape(
                    what,
                    format!(
                        "row {i}: batch index {b} after {}: rows must be batch-contiguous",
                        ranges.len() - 1
                    ),
                ));
            }
            while ranges.len() <= b {
                ranges.push(i..i);
            }
            ranges[b].end = i + 1;
            if let Some(j) = seen.insert(*c, i) {
                return Err(Error::shape(
                    what,
                    format!("rows {j} and {i} are the same site {c:?}"),
                ));
            }
        }
        Ok(SparseCoords { coords, ranges })
    }

    /// From an `[N, 4]` int32 tensor.
    pub fn from_flat(flat: &[i32], what: &str) -> Result<SparseCoords> {
        if !flat.len().is_multiple_of(4) {
            return Err(Error::shape(
                what,
                format!("{} values is not [N, 4]", flat.len()),
            ));
        }
        SparseCoords::new(
            flat.chunks(4).map(|c| [c[0], c[1], c[2], c[3]]).collect(),
            what,
        )
    }

    pub fn len(&self) -> usize {
        self.coords.len()
    }

    pub fn is_empty(&self) -> bool {
        self.coords.is_empty()
    }

    /// Number of samples (max batch index + 1).
    pub fn batch(&self) -> usize {
        self.ranges.len()
    }

    /// The sample of each row.
    pub fn sample_of_rows(&self) -> Vec<usize> {
        self.coords.iter().map(|c| c[0] as usize).collect()
    }
}

/// Per row, the rows of its 27 neighbours at offsets `(a−1, b−1, c−1)`, index `9a + 3b + c`
/// ([`NONE`] where absent). Built once per coordinate set, shared by every conv at that level.
#[derive(Clone, Debug)]
pub struct Neighbours {
    pub rows: Vec<[u32; 27]>,
}

impl Neighbours {
    pub fn new(c: &SparseCoords) -> Neighbours {
        let index: HashMap<[i32; 4], u32> = c
            .coords
            .iter()
            .enumerate()
            .map(|(i, p)| (*p, i as u32))
            .collect();
        let rows = c
            .coords
            .iter()
            .map(|p| {
                let mut r = [NONE; 27];
                for (k, slot) in r.iter_mut().enumerate() {
                    let q = [
                        p[0],
                        p[1] + (k / 9) as i32 - 1,
                        p[2] + (k / 3 % 3) as i32 - 1,
                        p[3] + (k % 3) as i32 - 1,
                    ];
                    *slot = index.get(&q).copied().unwrap_or(NONE);
                }
                r
            })
            .collect();
        Neighbours { rows }
    }
}

fn check_len(op: &str, what: &str, v: &[f32], want: usize) -> Result<()> {
    if v.len() != want {
        return Err(Error::shape(
            op,
            format!("{what} has {} values, expected {want}", v.len()),
        ));
    }
    Ok(())
}

/// `W [Co, 27, Ci]` → per offset `[Ci, Co]` (`out[k][i·Co + o] = W[o, k, i]`).
fn weight_per_offset(w: &[f32], co: usize, ci: usize) -> Vec<f32> {
    let mut t = vec![0f32; 27 * ci * co];
    for o in 0..co {
        for k in 0..27 {
            for i in 0..ci {
                t[(k * ci + i) * co + o] = w[(o * 27 + k) * ci + i];
            }
        }
    }
    t
}

/// Rows `nb[p][k]` of `x [N, C]` gathered into `[N, C]` (zeros where absent).
fn gather(x: &[f32], c: usize, nb: &Neighbours, k: usize) -> Vec<f32> {
    let mut g = vec![0f32; nb.rows.len() * c];
    for (p, r) in nb.rows.iter().enumerate() {
        if r[k] != NONE {
            let q = r[k] as usize;
            g[p * c..(p + 1) * c].copy_from_slice(&x[q * c..(q + 1) * c]);
        }
    }
    g
}

/// Submanifold 3³ conv (see the module docs): `x [N, Ci]`, `w [Co, 3, 3, 3, Ci]`, `bias [Co]`
/// → `[N, Co]`.
pub fn subm_conv3(
    x: &[f32],
    ci: usize,
    w: &[f32],
    bias: Option<&[f32]>,
    co: usize,
    nb: &Neighbours,
) -> Result<Vec<f32>> {
    let n = nb.rows.len();
    check_len("subm_conv3", "x", x, n * ci)?;
    check_len("subm_conv3", "weight", w, co * 27 * ci)?;
    if let Some(b) = bias {
        check_len("subm_conv3", "bias", b, co)?;
    }
    let wt = weight_per_offset(w, co, ci);
    let mut out = vec![0f32; n * co];
    if let Some(b) = bias {
        out.chunks_mut(co).for_each(|r| r.copy_from_slice(b));
    }
    for k in 0..27 {
        let g = gather(x, ci, nb, k);
        gemm(
            n,
            co,
            ci,
            &g,
            ci,
            &wt[k * ci * co..(k + 1) * ci * co],
            co,
            &mut out,
            co,
            true,
        );
    }
    Ok(out)
}

/// Gradient of [`subm_conv3`] w.r.t. its input: `dx [N, Ci]` from `dy [N, Co]`,
/// `dx[q] += W_kᵀ·dy[p]` for every `q = nb[p][k]`.
pub fn subm_conv3_backward_input(
    dy: &[f32],
    ci: usize,
    w: &[f32],
    co: usize,
    nb: &Neighbours,
) -> Result<Vec<f32>> {
    let n = nb.rows.len();
    check_len("subm_conv3_backward", "dy", dy, n * co)?;
    check_len("subm_conv3_backward", "weight", w, co * 27 * ci)?;
    let mut dx = vec![0f32; n * ci];
    let mut dg = vec![0f32; n * ci];
    for k in 0..27 {
        // W_k as [Co, Ci] (row stride 27·Ci inside w)
        gemm(n, ci, co, dy, co, &w[k * ci..], 27 * ci, &mut dg, ci, false);
        for (p, r) in nb.rows.iter().enumerate() {
            if r[k] != NONE {
                let q = r[k] as usize;
                for (d, s) in dx[q * ci..(q + 1) * ci]
                    .iter_mut()
                    .zip(&dg[p * ci..(p + 1) * ci])
                {
                    *d += s;
                }
            }
        }
    }
    Ok(dx)
}

/// Backward of [`subm_conv3`]: `(dx [N, Ci], dw [Co, 3, 3, 3, Ci], db [Co])` from `dy [N, Co]`.
/// dx as [`subm_conv3_backward_input`]; `dW[:, k, :] = Σ_p dy[p] ⊗ x[nb[p][k]]`.
pub fn subm_conv3_backward(
    dy: &[f32],
    x: &[f32],
    ci: usize,
    w: &[f32],
    co: usize,
    nb: &Neighbours,
) -> Result<(Vec<f32>, Vec<f32>, Vec<f32>)> {
    let n = nb.rows.len();
    check_len("subm_conv3_backward", "x", x, n * ci)?;
    let dx = subm_conv3_backward_input(dy, ci, w, co, nb)?;
    let dyt = super::matmul::transpose(dy, n, co);
    let mut dw = vec![0f32; co * 27 * ci];
    for k in 0..27 {
        let g = gather(x, ci, nb, k);
        // dW_k [Co, Ci] = dyᵀ [Co, N] · G [N, Ci], written at row stride 27·Ci
        gemm(
            co,
            ci,
            n,
            &dyt,
            n,
            &g,
            ci,
            &mut dw[k * ci..],
            27 * ci,
            false,
        );
    }
    let mut db = vec![0f32; co];
    for r in dy.chunks(co) {
        db.iter_mut().zip(r).for_each(|(d, s)| *d += s);
    }
    Ok((dx, dw, db))
}

/// spconv's kernel-size-1 conv as the released models compute it: the `[Co, 1, 1, 1, Ci]` weight's
/// memory read as a row-major `[Ci, Co]` matrix `M` (not transposed; spconv issue #450):
/// `out = x·M + bias`, `x [N, Ci]` → `[N, Co]`.
pub fn spconv_1x1(
    x: &[f32],
    ci: usize,
    w: &[f32],
    bias: Option<&[f32]>,
    co: usize,
) -> Result<Vec<f32>> {
    let n = x.len() / ci.max(1);
    check_len("spconv_1x1", "x", x, n * ci)?;
    check_len("spconv_1x1", "weight", w, co * ci)?;
    let mut out = vec![0f32; n * co];
    if let Some(b) = bias {
        check_len("spconv_1x1", "bias", b, co)?;
        out.chunks_mut(co).for_each(|r| r.copy_from_slice(b));
    }
    gemm(n, co, ci, x, ci, w, co, &mut out, co, true);
    Ok(out)
}

/// The coarse level of `SparseDownsample(factor)`: coarse sites = unique `(b, x/f, y/f, z/f)`
/// sorted by `(b, x, y, z)`, each fine row's coarse row, and the fine rows per coarse site.
#[derive(Clone, Debug)]
pub struct Downsample {
    pub coarse: SparseCoords,
    pub parent: Vec<u32>,
    pub counts: Vec<u32>,
}

impl Downsample {
    pub fn new(fine: &SparseCoords, factor: i32) -> Result<Downsample> {
        if factor < 1 {
            return Err(Error::invalid(format!(
                "sparse downsample: factor {factor} must be ≥ 1"
            )));
        }
        let key = |c: &[i32; 4]| [c[0], c[1] / factor, c[2] / factor, c[3] / factor];
        let mut sites: Vec<[i32; 4]> = fine.coords.iter().map(key).collect();
        sites.sort_unstable();
        sites.dedup();
        let index: HashMap<[i32; 4], u32> = sites
            .iter()
            .enumerate()
            .map(|(i, c)| (*c, i as u32))
            .collect();
        let parent: Vec<u32> = fine.coords.iter().map(|c| index[&key(c)]).collect();
        let mut counts = vec![0u32; sites.len()];
        parent.iter().for_each(|&p| counts[p as usize] += 1);
        Ok(Downsample {
            coarse: SparseCoords::new(sites, "sparse downsample")?,
            parent,
            counts,
        })
    }

    /// Pool `x [N_fine, C]` onto the coarse sites as upstream does: `Σ x / (count + 1)`.
    ///
    /// Upstream (`trellis/modules/sparse/spatial.py`, `SparseDownsample`) calls
    /// `torch.scatter_reduce(zeros, 0, idx, feats, reduce='mean')` with the default
    /// `include_self=True`, so the zero each output row starts from is one of the averaged
    /// values: a coarse site with `n` fine voxels gets their sum over `n + 1`, not their mean.
    /// The released models were trained with it; the stage-2 fixtures' `info.h.input_blocks.1`
    /// matches only this way (`tests/ops_cpu_sparse.rs`).
    pub fn mean(&self, x: &[f32], c: usize) -> Result<Vec<f32>> {
        pool_rows(x, c, &self.parent, self.counts.len(), true)
    }

    /// Backward of [`Downsample::mean`]: `dx[f] = dy[parent f] / (count + 1)`.
    pub fn mean_backward(&self, dy: &[f32], c: usize) -> Result<Vec<f32>> {
        unpool_rows(dy, c, &self.parent, self.counts.len(), true)
    }

    /// `SparseUpsample` (nearest): each fine row takes its coarse parent's row, fine rows in
    /// their original order.
    pub fn upsample(&self, y: &[f32], c: usize) -> Result<Vec<f32>> {
        unpool_rows(y, c, &self.parent, self.counts.len(), false)
    }

    /// Backward of [`Downsample::upsample`]: the fine rows' gradients summed per parent.
    pub fn upsample_backward(&self, dy: &[f32], c: usize) -> Result<Vec<f32>> {
        pool_rows(dy, c, &self.parent, self.counts.len(), false)
    }

    /// The fine rows grouped by coarse site, for a kernel that reduces per coarse row:
    /// `(offsets [N_coarse + 1], members [N_fine])`, coarse site `p`'s fine rows being
    /// `members[offsets[p] .. offsets[p + 1]]` in increasing order (the order
    /// [`Downsample::mean`] sums them in).
    pub fn segments(&self) -> (Vec<usize>, Vec<u32>) {
        let mut offsets = Vec::with_capacity(self.counts.len() + 1);
        offsets.push(0usize);
        for &n in &self.counts {
            offsets.push(offsets[offsets.len() - 1] + n as usize);
        }
        let mut next = offsets[..self.counts.len()].to_vec();
        let mut members = vec![0u32; self.parent.len()];
        for (f, &p) in self.parent.iter().enumerate() {
            members[next[p as usize]] = f as u32;
            next[p as usize] += 1;
        }
        (offsets, members)
    }
}

/// Pooling of fine rows onto their parents: `x [N_fine, C]`, `parent [N_fine]` (each `<
/// coarse`) → `[coarse, C]`, `y[p] = Σ_{parent f = p} x[f]`, then with `mean` scaled by
/// `1/(count_p + 1)` (upstream's mean, [`Downsample::mean`]); without, the plain sum (the
/// backward of [`unpool_rows`] without `mean`, i.e. of the nearest upsampling). Fine rows are
/// summed in increasing order.
pub fn pool_rows(
    x: &[f32],
    c: usize,
    parent: &[u32],
    coarse: usize,
    mean: bool,
) -> Result<Vec<f32>> {
    let op = "sparse pool";
    check_len(op, "x", x, parent.len() * c)?;
    check_parents(op, parent, coarse)?;
    let mut out = vec![0f32; coarse * c];
    let mut counts = vec![0u32; coarse];
    for (f, &p) in parent.iter().enumerate() {
        let p = p as usize;
        counts[p] += 1;
        for (o, v) in out[p * c..(p + 1) * c]
            .iter_mut()
            .zip(&x[f * c..(f + 1) * c])
        {
            *o += v;
        }
    }
    if mean {
        for (p, &n) in counts.iter().enumerate() {
            let s = 1.0 / (n + 1) as f32;
            out[p * c..(p + 1) * c].iter_mut().for_each(|v| *v *= s);
        }
    }
    Ok(out)
}

/// The adjoint of [`pool_rows`]: `y [coarse, C]` → `[N_fine, C]`, `out[f] = y[parent f]`, with
/// `mean` times `1/(count + 1)` ([`Downsample::mean_backward`]); without, the nearest
/// upsampling ([`Downsample::upsample`]).
pub fn unpool_rows(
    y: &[f32],
    c: usize,
    parent: &[u32],
    coarse: usize,
    mean: bool,
) -> Result<Vec<f32>> {
    let op = "sparse unpool";
    check_len(op, "y", y, coarse * c)?;
    check_parents(op, parent, coarse)?;
    let mut counts = vec![0u32; coarse];
    parent.iter().for_each(|&p| counts[p as usize] += 1);
    let mut out = vec![0f32; parent.len() * c];
    for (f, &p) in parent.iter().enumerate() {
        let p = p as usize;
        let s = if mean {
            1.0 / (counts[p] + 1) as f32
        } else {
            1.0
        };
        for (d, v) in out[f * c..(f + 1) * c]
            .iter_mut()
            .zip(&y[p * c..(p + 1) * c])
        {
            *d = if mean { v * s } else { *v };
        }
    }
    Ok(out)
}

fn check_parents(op: &str, parent: &[u32], coarse: usize) -> Result<()> {
    if let Some((f, p)) = parent
        .iter()
        .enumerate()
        .find(|(_, &p)| p as usize >= coarse)
    {
        return Err(Error::shape(
            op,
            format!("fine row {f} has parent {p}, outside the {coarse} coarse rows"),
        ));
    }
    Ok(())
}

/// Row gather: `x [M, C]`, `idx [R]` → `[R, C]`, `out[r] = x[idx[r]]`, a zero row where
/// `idx[r]` is [`NONE`]. Subdivision (`idx[r] = r / 8`, [`subdivide_index`]), nearest
/// upsampling (`idx = parent`) and the swin windows' reordering are all this gather.
pub fn gather_rows(x: &[f32], c: usize, idx: &[u32]) -> Result<Vec<f32>> {
    let m = x.len().checked_div(c).unwrap_or(0);
    check_len("gather_rows", "x", x, m * c)?;
    let mut out = vec![0f32; idx.len() * c];
    for (r, &q) in idx.iter().enumerate() {
        if q == NONE {
            continue;
        }
        let q = q as usize;
        if q >= m {
            return Err(Error::shape(
                "gather_rows",
                format!("index {q} at row {r} is outside the {m} rows of x"),
            ));
        }
        out[r * c..(r + 1) * c].copy_from_slice(&x[q * c..(q + 1) * c]);
    }
    Ok(out)
}

/// Check segment offsets over `n` rows: `offsets[0] = 0`, non-decreasing, last = `n`.
pub fn check_offsets(op: &str, offsets: &[usize], n: usize) -> Result<()> {
    let ok = offsets.first() == Some(&0)
        && offsets.last() == Some(&n)
        && offsets.windows(2).all(|w| w[0] <= w[1]);
    if !ok {
        let shown: Vec<usize> = offsets.iter().take(8).copied().collect();
        return Err(Error::shape(
            op,
            format!(
                "segment offsets {shown:?}{} ({} values) must rise from 0 to the {n} rows",
                if offsets.len() > 8 { "…" } else { "" },
                offsets.len()
            ),
        ));
    }
    Ok(())
}

/// Variable-length multi-head attention over segments: rows `offsets[s] .. offsets[s + 1]` of
/// `q`, `k`, `v [N, H·D]` form segment s, and each query attends only to the keys of its own
/// segment: `out[r] = softmax(q_r·K_sᵀ·scale)·V_s` per head, `[N, H·D]`. (The swin windows of
/// the mesh decoder, gathered into window order.)
pub fn segment_attention(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    c: usize,
    offsets: &[usize],
    heads: usize,
    scale: f32,
) -> Result<Vec<f32>> {
    let op = "segment_attention";
    if heads == 0 || c == 0 || !c.is_multiple_of(heads) {
        return Err(Error::shape(
            op,
            format!("width {c} does not split into {heads} heads"),
        ));
    }
    let n = q.len() / c;
    for (name, t) in [("q", q), ("k", k), ("v", v)] {
        check_len(op, name, t, n * c)?;
    }
    check_offsets(op, offsets, n)?;
    let mut out = vec![0f32; n * c];
    for w in offsets.windows(2) {
        let (a, b) = (w[0], w[1]);
        if a == b {
            continue;
        }
        let dims = super::attention::AttnDims {
            b: 1,
            lq: b - a,
            lk: b - a,
            heads,
            d: c / heads,
        };
        let r = a * c..b * c;
        let o = super::attention::attention(
            &q[r.clone()],
            &k[r.clone()],
            &v[r.clone()],
            dims,
            None,
            scale,
        );
        out[r].copy_from_slice(&o);
    }
    Ok(out)
}

/// `SparseSubdivide`: parent row `r` at `c` becomes rows `8r + k` at `2c + (dx, dy, dz)`,
/// `k = 4·dx + 2·dy + dz`; features copied.
pub fn subdivide(c: &SparseCoords, x: &[f32], ch: usize) -> Result<(SparseCoords, Vec<f32>)> {
    check_len("sparse subdivide", "x", x, c.len() * ch)?;
    let out = gather_rows(x, ch, &subdivide_index(c.len()))?;
    Ok((subdivide_coords(c)?, out))
}

/// The sites of [`subdivide`]: rows `8r + k` at `2c + (k / 4, k / 2 mod 2, k mod 2)`.
pub fn subdivide_coords(c: &SparseCoords) -> Result<SparseCoords> {
    let mut coords = Vec::with_capacity(8 * c.len());
    for p in &c.coords {
        for k in 0..8i32 {
            coords.push([
                p[0],
                2 * p[1] + k / 4,
                2 * p[2] + k / 2 % 2,
                2 * p[3] + k % 2,
            ]);
        }
    }
    SparseCoords::new(coords, "sparse subdivide")
}

/// The [`gather_rows`] index of [`subdivide`] over `n` parents: `idx[r] = r / 8`.
pub fn subdivide_index(n: usize) -> Vec<u32> {
    (0..8 * n).map(|r| (r / 8) as u32).collect()
}

/// GroupNorm over a sparse tensor with statistics per sample: for sample `b` and group `g`
/// (`C / groups` consecutive channels), mean and variance over all its rows and the group's
/// channels (biased, in f64), `y = (x − μ)/√(σ² + eps)·w + b`. `x [N, C]`.
pub fn group_norm(
    x: &[f32],
    c: usize,
    coords: &SparseCoords,
    groups: usize,
    w: Option<&[f32]>,
    b: Option<&[f32]>,
    eps: f32,
) -> Result<Vec<f32>> {
    check_len("sparse group_norm", "x", x, coords.len() * c)?;
    group_norm_ranges(x, c, &coords.ranges, groups, w, b, eps)
}

/// [`group_norm`] with the samples given as row ranges (each sample's statistics over its
/// rows; rows outside every range are left 0). `x [N, C]`, `w`, `b [C]`.
pub fn group_norm_ranges(
    x: &[f32],
    c: usize,
    ranges: &[Range<usize>],
    groups: usize,
    w: Option<&[f32]>,
    b: Option<&[f32]>,
    eps: f32,
) -> Result<Vec<f32>> {
    let op = "sparse group_norm";
    if c == 0 || !x.len().is_multiple_of(c) {
        return Err(Error::shape(
            op,
            format!("x has {} values, not rows of {c}", x.len()),
        ));
    }
    let n = x.len() / c;
    if let Some(r) = ranges.iter().find(|r| r.start > r.end || r.end > n) {
        return Err(Error::shape(
            op,
            format!("sample rows {r:?} outside the {n} rows of x"),
        ));
    }
    if let Some(w) = w {
        check_len(op, "weight", w, c)?;
    }
    if let Some(b) = b {
        check_len(op, "bias", b, c)?;
    }
    if groups == 0 || !c.is_multiple_of(groups) {
        return Err(Error::shape(
            "sparse group_norm",
            format!("{c} channels do not split into {groups} groups"),
        ));
    }
    let cg = c / groups;
    let mut out = vec![0f32; x.len()];
    for r in ranges {
        for g in 0..groups {
            let (mut s, mut s2) = (0f64, 0f64);
            for row in r.clone() {
                for &v in &x[row * c + g * cg..row * c + (g + 1) * cg] {
                    s += v as f64;
                    s2 += v as f64 * v as f64;
                }
            }
            let n = (r.len() * cg).max(1) as f64;
            let mean = s / n;
            let var = (s2 / n - mean * mean).max(0.0);
            let inv = 1.0 / (var + eps as f64).sqrt();
            for row in r.clone() {
                for ch in g * cg..(g + 1) * cg {
                    let i = row * c + ch;
                    let mut y = ((x[i] as f64 - mean) * inv) as f32;
                    if let Some(w) = w {
                        y *= w[ch];
                    }
                    if let Some(b) = b {
                        y += b[ch];
                    }
                    out[i] = y;
                }
            }
        }
    }
    Ok(out)
}
