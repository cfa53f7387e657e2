//! WGSL dispatch of `kernels/attention.wgsl`: flash-style attention forward (online softmax
//! over key tiles, row log-sum-exp saved) and backward (dQ per query; dK, dV per key; the
//! probabilities are recomputed from the saved log-sum-exp).

use crate::backend::TensorInfo;
use crate::gpu::{Access, GpuBackend, GpuTensor, Kernel, Params};
use crate::{Error, Result};

pub const SRC: &str = include_str!("../../../kernels/attention.wgsl");
const R: Access = Access::Read;
const W: Access = Access::ReadWrite;

/// Largest supported head dim.
pub const MAX_HEAD_DIM: usize = 128;

struct Dims {
    b: usize,
    lq: usize,
    lk: usize,
    h: usize,
    d: usize,
}

fn check(
    op: &str,
    q: &GpuTensor,
    k: &GpuTensor,
    v: &GpuTensor,
    heads: usize,
    bias: Option<&GpuTensor>,
) -> Result<Dims> {
    let (qs, ks, vs) = (q.shape(), k.shape(), v.shape());
    if qs.len() != 3 || ks.len() != 3 || ks != vs || qs[0] != ks[0] || qs[2] != ks[2] {
        return Err(Error::shape(
            op,
            format!("q {qs:?}, k {ks:?}, v {vs:?} must be [B, Lq, H·D], [B, Lk, H·D] ×2"),
        ));
    }
    if heads == 0 || qs[2] % heads != 0 {
        return Err(Error::shape(
            op,
            format!(
                "{heads} heads do not divide the width {} of q {qs:?}",
                qs[2]
            ),
        ));
    }
    let d = qs[2] / heads;
    if d == 0 || d > MAX_HEAD_DIM {
        return Err(Error::invalid(format!(
            "{op}: head dim {d} must be in 1..={MAX_HEAD_DIM}"
        )));
    }
    if ks[1] == 0 {
        return Err(Error::shape(op, format!("k {ks:?} has no keys")));
    }
    if let Some(bb) = bias {
        if bb.shape() != [ks[0], ks[1]] {
            return Err(Error::shape(
                op,
                format!(
                    "key bias {:?} must be [B, Lk] = [{}, {}]",
                    bb.shape(),
                    ks[0],
                    ks[1]
                ),
            ));
        }
    }
    Ok(Dims {
        b: qs[0],
        lq: qs[1],
        lk: ks[1],
        h: heads,
        d,
    })
}

fn defs(d: usize) -> String {
    let kt = (1024 / d).clamp(1, 16);
    format!("const D: u32 = {d}u;\nconst KT: u32 = {kt}u;\n")
}

fn forward(
    be: &GpuBackend,
    q: &GpuTensor,
    k: &GpuTensor,
    v: &GpuTensor,
    bias: Option<&GpuTensor>,
    scale: f32,
    dm: &Dims,
) -> Result<(GpuTensor, GpuTensor)> {
    let o = be.alloc("attention", q.shape())?;
    let lse = be.alloc("attention", &[dm.b * dm.h, dm.lq.max(1)])?;
    if dm.lq == 0 {
        return Ok((o, lse));
    }
    let dummy = be.dummy()?;
    let p = Params::new()
        .u(dm.b)
        .u(dm.h)
        .u(dm.lq)
        .u(dm.lk)
        .u(bias.is_some() as usize)
        .f(scale);
    if let Some(sg) = sg_for(be, dm.d) {
        let (qb, cn) = attn_tile(true, dm.d);
        let tag = format!("// sg{sg} d{} qb{qb} cn{cn}\n", dm.d);
        let src = be.generated(&format!("attention fwd_sg {tag}"), || {
            fwd_source(sg, dm.d, qb, cn)
        });
        let kern = Kernel::new("attention", &src, "fwd_sg", &[R, R, R, R, W, W])
            .defs(tag)
            .section(None);
        let g = [dm.lq.div_ceil(qb) as u32, (dm.b * dm.h) as u32, 1];
        be.dispatch(&kern, &p, &[q, k, v, bias.unwrap_or(&dummy), &o, &lse], g)?;
        return Ok((o, lse));
    }
    let kern = Kernel::new("attention", SRC, "fwd", &[R, R, R, R, W, W]).defs(defs(dm.d));
    let p = Params::new()
        .u(dm.b)
        .u(dm.h)
        .u(dm.lq)
        .u(dm.lk)
        .u(bias.is_some() as usize)
        .f(scale);
    let g = [dm.lq.div_ceil(64) as u32, (dm.b * dm.h) as u32, 1];
    be.dispatch(&kern, &p, &[q, k, v, bias.unwrap_or(&dummy), &o, &lse], g)?;
    Ok((o, lse))
}

/// `softmax(q·kᵀ·scale + bias)·v` per head.
pub fn attention(
    be: &GpuBackend,
    q: &GpuTensor,
    k: &GpuTensor,
    v: &GpuTensor,
    heads: usize,
    bias: Option<&GpuTensor>,
    scale: f32,
) -> Result<GpuTensor> {
    let op = "attention";
    be.require_f32(op, &[("q", q), ("k", k), ("v", v)])?;
    if let Some(b) = bias {
        be.require_f32(op, &[("key_bias", b)])?;
    }
    let dm = check(op, q, k, v, heads, bias)?;
    Ok(forward(be, q, k, v, bias, scale, &dm)?.0)
}

/// `(dq, dk, dv)`.
#[allow(clippy::too_many_arguments)]
pub fn attention_backward(
    be: &GpuBackend,
    q: &GpuTensor,
    k: &GpuTensor,
    v: &GpuTensor,
    heads: usize,
    bias: Option<&GpuTensor>,
    scale: f32,
    dy: &GpuTensor,
) -> Result<(GpuTensor, GpuTensor, GpuTensor)> {
    let op = "attention_backward";
    be.require_f32(op, &[("q", q), ("k", k), ("v", v), ("dy", dy)])?;
    if let Some(b) = bias {
        be.require_f32(op, &[("key_bias", b)])?;
    }
    let dm = check(op, q, k, v, heads, bias)?;
    if dy.shape() != q.shape() {
        return Err(Error::shape(
            op,
            format!("dy {:?} must equal q {:?}", dy.shape(), q.shape()),
        ));
    }
    if dm.lq == 0 {
        return Ok((
            be.zeros_f32(q.shape())?,
            be.zeros_f32(k.shape())?,
            be.zeros_f32(v.shape())?,
        ));
    }
    let (o, lse) = forward(be, q, k, v, bias, scale, &dm)?;
    let dummy = be.dummy()?;
    let bb = bias.unwrap_or(&dummy);
    let p = Params::new()
        .u(dm.b)
        .u(dm.h)
        .u(dm.lq)
        .u(dm.lk)
        .u(bias.is_some() as usize)
        .f(scale);
    let di = be.alloc(op, &[dm.b * dm.h, dm.lq])?;
    let dq = be.alloc(op, q.shape())?;
    if let Some(sg) =
        sg_for(be, dm.d).filter(|_| be.ctx.limits.max_storage_buffers_per_shader_stage >= 14)
    {
        let (qb, cn) = attn_tile(false, dm.d);
        let tag = format!("// sg{sg} d{} qb{qb} cn{cn}\n", dm.d);
        let binds = [R, R, R, R, R, R, R, R, R, R, R, W, W, W];
        let src = be.generated(&format!("attention bwd_dq_sg {tag}"), || {
            dq_source(sg, dm.d, qb, cn)
        });
        let scratch = be.alloc(op, &[1])?;
        let kern = Kernel::new("attention", &src, "bwd_dq_sg", &binds)
            .defs(tag.clone())
            .section(None);
        let g = [dm.lq.div_ceil(qb) as u32, (dm.b * dm.h) as u32, 1];
        be.dispatch(
            &kern,
            &p,
            &[q, q, k, k, v, v, dy, dy, bb, &o, &lse, &di, &dq, &scratch],
            g,
        )?;
        let dk = be.alloc(op, k.shape())?;
        let dv = be.alloc(op, v.shape())?;
        let src = be.generated(&format!("attention bwd_dkdv_sg {tag}"), || {
            dkdv_source(sg, dm.d, qb, cn)
        });
        let kern = Kernel::new("attention", &src, "bwd_dkdv_sg", &binds)
            .defs(tag)
            .section(None);
        let g = [dm.lk.div_ceil(qb) as u32, (dm.b * dm.h) as u32, 1];
        be.dispatch(
            &kern,
            &p,
            &[q, q, k, k, v, v, dy, dy, bb, &o, &lse, &di, &dk, &dv],
            g,
        )?;
        return Ok((dq, dk, dv));
    }
    let kern =
        Kernel::new("attention", SRC, "bwd_dq", &[R, R, R, R, R, R, R, W, W]).defs(defs(dm.d));
    let g = [dm.lq.div_ceil(64) as u32, (dm.b * dm.h) as u32, 1];
    be.dispatch(&kern, &p, &[q, k, v, bb, &o, dy, &lse, &di, &dq], g)?;
    let dk = be.alloc(op, k.shape())?;
    let dv = be.alloc(op, v.shape())?;
    let kern =
        Kernel::new("attention", SRC, "bwd_dkdv", &[R, R, R, R, R, R, R, W, W]).defs(defs(dm.d));
    let g = [dm.lk.div_ceil(64) as u32, (dm.b * dm.h) as u32, 1];
    be.dispatch(&kern, &p, &[q, k, v, bb, dy, &lse, &di, &dk, &dv], g)?;
    Ok((dq, dk, dv))
}

// ---------------------------------------------------------------------------------------------
// Subgroup path (llvmpipe-like adapters, chosen with the matmul path `Subgroup`): generated,
// fully unrolled kernels in which one subgroup of SG lanes owns a block of QB rows (queries for
// the forward and dQ, keys for dK/dV). Scores are computed with lanes ↔ columns (each lane owns
// CN keys of a block of SG·CN keys, loading them as vec4) and the row's head vector reaching all
// lanes by `subgroupBroadcast` (each lane holds D/SG of its elements); the second product
// (P·V, dS·K, …) runs with lanes ↔ head-dim columns, the probabilities broadcast from the lane
// that computed them. Every gathered value then feeds QB (or 4·QB) FMAs.

/// Rows per subgroup and keys per lane of the forward (`fwd`) or backward kernels
/// (`CONTACTGEN_ATTN_TILE=QBxCN` overrides both, for tuning). Measured on llvmpipe (2 cores),
/// which compiles every pipeline at each process start (32 × 4: 0.75 s per head dim, 32 × 2:
/// 0.37 s, 16 × 1: 0.15 s):
/// - d ≤ 32 (small models, short runs): 32 × 2. Main job, three alternating runs: kernels
///   8.6–10.8 s and wall 11.7–14.4 s, against 10.0–11.4 s and 12.0–13.6 s before this tile and
///   the split layouts (16 × 1); with 32 × 4 the kernels are as fast but the wall is 12.5–13.4 s.
/// - d ≤ 64 (the full-size models, long runs): 32 × 4. 4096×1374 h16 d64: 32.0–33.6 GFLOP/s
///   in two runs and 24.7 in a slow phase of the host, against 24.4–24.5 for 32 × 2 and 29.7
///   for 16 × 1 (last session): weakly supported, the host's noise is of the same order.
/// - The backward kernels and d > 64 keep 16 × 1 (larger backward tiles were no faster).
fn attn_tile(fwd: bool, d: usize) -> (usize, usize) {
    if let Ok(s) = std::env::var("CONTACTGEN_ATTN_TILE") {
        if let Some((a, b)) = s.split_once('x') {
            if let (Ok(a), Ok(b)) = (a.parse::<usize>(), b.parse::<usize>()) {
                if (1..=32).contains(&a) && (1..=8).contains(&b) {
                    return (a, b);
                }
            }
        }
    }
    match (fwd, d) {
        (true, ..=32) => (32, 2),
        (true, ..=64) => (32, 4),
        _ => (16, 1),
    }
}

/// The subgroup size when the subgroup path applies to head dim `d`.
fn sg_for(be: &GpuBackend, d: usize) -> Option<usize> {
    if be.matmul_path() != crate::gpu::MatmulPath::Subgroup
        || std::env::var("CONTACTGEN_ATTN").is_ok_and(|s| s == "tiled")
    {
        return None;
    }
    let sg = be.ctx.fixed_subgroup_size()? as usize;
    (sg.is_multiple_of(4) && d.is_multiple_of(sg)).then_some(sg)
}

/// Emits the generated WGSL text line by line.
struct Gen(String);
impl Gen {
    fn l(&mut self, s: impl AsRef<str>) {
        self.0.push_str(s.as_ref());
        self.0.push('\n');
    }
}

/// Second-product column layout: `true` = each lane owns vec4 column groups
/// (`4·lane + 4·SG·e .. +4`), `false` = scalar columns `lane + SG·e`.
fn vec_cols(sg: usize, d: usize) -> bool {
    d.is_multiple_of(4 * sg)
}

/// Key groups of the split second-product layout for small head dims: when `D < 4·SG`, `D % 4
/// == 0` and `NG = D/4` divides SG, lane `l` owns the vec4 column group `l % NG` of the columns
/// `t` (keys, or queries in dK/dV) of each block with `t % KP == l / NG` (`KP = SG/NG` groups),
/// so every load is a vec4 and the KP partial sums are added once per row at the end. `None`:
/// other layouts.
fn split_keys(sg: usize, d: usize) -> Option<usize> {
    let ng = d / 4;
    (!vec_cols(sg, d) && d.is_multiple_of(4) && ng > 0 && sg.is_multiple_of(ng)).then(|| sg / ng)
}

/// Accumulators of the second products: (`vec4` or scalar, count per row) — one vec4 in the
/// split layout, D/(4·SG) vec4s with vec4 columns, else D/SG scalars.
fn acc_layout(sg: usize, d: usize) -> (bool, usize) {
    if split_keys(sg, d).is_some() {
        (true, 1)
    } else if vec_cols(sg, d) {
        (true, d / (4 * sg))
    } else {
        (false, d / sg)
    }
}

/// Forward: o, lse for QB queries per subgroup.
fn fwd_source(sg: usize, d: usize, qb: usize, cn: usize) -> String {
    let dc = d / sg; // row chunks per lane
    let (vc, ne) = acc_layout(sg, d);
    let mut g = Gen(String::new());
    g.l("struct P { b: u32, h: u32, lq: u32, lk: u32, has_bias: u32, scale: f32 }");
    g.l("@group(0) @binding(0) var<uniform> p: P;");
    g.l("@group(0) @binding(1) var<storage, read> q: array<f32>;");
    g.l("@group(0) @binding(2) var<storage, read> k: array<vec4<f32>>;");
    if vc {
        g.l("@group(0) @binding(3) var<storage, read> v: array<vec4<f32>>;");
    } else {
        g.l("@group(0) @binding(3) var<storage, read> vs: array<f32>;");
    }
    g.l("@group(0) @binding(4) var<storage, read> bias: array<f32>;");
    g.l("@group(0) @binding(5) var<storage, read_write> o: array<f32>;");
    g.l("@group(0) @binding(6) var<storage, read_write> lse: array<f32>;");
    g.l(format!("@compute @workgroup_size({sg})"));
    g.l("fn fwd_sg(@builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {");
    g.l("  let bh = wid.y; let bi = bh / p.h; let hi = bh % p.h;");
    g.l(format!("  let i0 = wid.x * {qb}u; let hd = p.h * {d}u;"));
    for r in 0..qb {
        g.l(format!(
            "  let qr{r} = (bi * p.lq + min(i0 + {r}u, p.lq - 1u)) * hd + hi * {d}u;"
        ));
        for c in 0..dc {
            g.l(format!(
                "  let q{r}_{c} = q[qr{r} + {}u + lane] * p.scale;",
                c * sg
            ));
        }
        g.l(format!("  var m{r} = -3.0e38; var l{r} = 0.0;"));
        decl_acc(&mut g, sg, d, r, "o");
    }
    g.l(format!(
        "  for (var j0 = 0u; j0 < p.lk; j0 += {}u) {{",
        sg * cn
    ));
    for c in 0..cn {
        g.l(format!("    let kj{c} = j0 + {}u + lane;", c * sg));
        g.l(format!(
            "    let kr{c} = ((bi * p.lk + min(kj{c}, p.lk - 1u)) * hd + hi * {d}u) / 4u;"
        ));
        g.l(format!(
            "    var bj{c} = select(-3.0e38, 0.0, kj{c} < p.lk);"
        ));
        g.l(format!(
            "    if (p.has_bias != 0u) {{ bj{c} += bias[bi * p.lk + min(kj{c}, p.lk - 1u)]; }}"
        ));
        for r in 0..qb {
            g.l(format!("    var s{r}_{c} = bj{c};"));
        }
    }
    for ch in 0..dc {
        for c in 0..cn {
            for v4 in 0..sg / 4 {
                g.l(format!(
                    "    let k{c}_{ch}_{v4} = k[kr{c} + {}u];",
                    (ch * sg) / 4 + v4
                ));
            }
        }
        for r in 0..qb {
            for t in 0..sg {
                g.l(format!(
                    "    let b{r}_{ch}_{t} = subgroupBroadcast(q{r}_{ch}, {t}u);"
                ));
                for c in 0..cn {
                    let comp = ["x", "y", "z", "w"][t % 4];
                    g.l(format!(
                        "    s{r}_{c} = fma(b{r}_{ch}_{t}, k{c}_{ch}_{}.{comp}, s{r}_{c});",
                        t / 4
                    ));
                }
            }
        }
    }
    for r in 0..qb {
        let mx = (0..cn)
            .map(|c| format!("s{r}_{c}"))
            .reduce(|a, b| format!("max({a}, {b})"))
            .unwrap_or_default();
        g.l(format!("    let mn{r} = max(m{r}, subgroupMax({mx}));"));
        g.l(format!("    let cr{r} = exp(m{r} - mn{r}); m{r} = mn{r};"));
        let mut sum = String::new();
        for c in 0..cn {
            g.l(format!("    let p{r}_{c} = exp(s{r}_{c} - mn{r});"));
            sum += &format!(" + p{r}_{c}");
        }
        g.l(format!("    l{r} = l{r} * cr{r}{sum};"));
        for e in 0..ne {
            g.l(format!("    o{r}_{e} *= cr{r};"));
        }
    }
    let row = |off: &str| format!("(bi * p.lk + min(j0 + {off}, p.lk - 1u)) * hd + hi * {d}u");
    emit_accum(&mut g, sg, d, qb, cn, "p", "v", &row, "o");
    g.l("  }");
    for r in 0..qb {
        g.l(format!("  let lt{r} = subgroupAdd(l{r});"));
        g.l(format!("  if (i0 + {r}u < p.lq) {{"));
        g.l(format!("    let inv = 1.0 / lt{r};"));
        emit_store(&mut g, sg, d, r, "o", "inv", "o", "qr");
        g.l(format!(
            "    if (lane == 0u) {{ lse[bh * p.lq + i0 + {r}u] = m{r} + log(lt{r}); }}"
        ));
        g.l("  }");
    }
    g.l("}");
    g.0
}

/// Emits `acc{r}_{c} += Σ_d a{r}_{ch}[lane d]·buf[col c row, d]` for `rows` rows held as D/SG
/// lane chunks named `{a}{r}_{ch}` and CN column rows at vec4 index `{base}{c}`.
#[allow(clippy::too_many_arguments)]
fn emit_dots(
    g: &mut Gen,
    sg: usize,
    d: usize,
    rows: usize,
    cn: usize,
    a: &str,
    buf: &str,
    base: &str,
    acc: &str,
) {
    for ch in 0..d / sg {
        for c in 0..cn {
            for v4 in 0..sg / 4 {
                g.l(format!(
                    "    let {buf}{c}_{ch}_{v4} = {buf}[{base}{c} + {}u];",
                    (ch * sg) / 4 + v4
                ));
            }
        }
        for r in 0..rows {
            for t in 0..sg {
                g.l(format!(
                    "    let {a}b{r}_{ch}_{t} = subgroupBroadcast({a}{r}_{ch}, {t}u);"
                ));
                for c in 0..cn {
                    let comp = ["x", "y", "z", "w"][t % 4];
                    g.l(format!(
                        "    {acc}{r}_{c} = fma({a}b{r}_{ch}_{t}, {buf}{c}_{ch}_{}.{comp}, {acc}{r}_{c});",
                        t / 4
                    ));
                }
            }
        }
    }
}

/// Emits `out{r}_{e} += Σ_{c,t} bcast(w{r}_{c}, t)·buf[row of column (c, t), lane columns e]`,
/// the row index of column (c, t) being `row("{c·SG + t}u")` (`row` maps an offset expression
/// to an element index). In the split layout ([`split_keys`]) lane l takes the columns
/// `t = u·KP + l / NG` and its vec4 column group `l % NG`, choosing `w(t)` among the KP
/// broadcasts of step u.
#[allow(clippy::too_many_arguments)]
fn emit_accum(
    g: &mut Gen,
    sg: usize,
    d: usize,
    rows: usize,
    cn: usize,
    w: &str,
    buf: &str,
    row: &dyn Fn(&str) -> String,
    out: &str,
) {
    if let Some(kp) = split_keys(sg, d) {
        let ng = sg / kp;
        for c in 0..cn {
            for u in 0..sg / kp {
                let j = c * sg + u * kp;
                g.l(format!(
                    "    let {out}r{j} = {};",
                    row(&format!("{j}u + lane / {ng}u"))
                ));
                g.l(format!(
                    "    let {out}v{j}_0 = {buf}[{out}r{j} / 4u + lane % {ng}u];"
                ));
                for r in 0..rows {
                    g.l(format!(
                        "    var {out}b{r}_{j} = subgroupBroadcast({w}{r}_{c}, {}u);",
                        u * kp
                    ));
                    for q in 1..kp {
                        g.l(format!(
                            "    {out}b{r}_{j} = select({out}b{r}_{j}, subgroupBroadcast({w}{r}_{c}, {}u), lane / {ng}u == {q}u);",
                            u * kp + q
                        ));
                    }
                    g.l(format!(
                        "    {out}{r}_0 = fma(vec4<f32>({out}b{r}_{j}), {out}v{j}_0, {out}{r}_0);"
                    ));
                }
            }
        }
        return;
    }
    let (vc, ne) = acc_layout(sg, d);
    let ty = if vc { "vec4<f32>" } else { "f32" };
    for c in 0..cn {
        for t in 0..sg {
            let j = c * sg + t;
            g.l(format!("    let {out}r{j} = {};", row(&format!("{j}u"))));
            for e in 0..ne {
                if vc {
                    g.l(format!(
                        "    let {out}v{j}_{e} = {buf}[{out}r{j} / 4u + lane + {}u];",
                        e * sg
                    ));
                } else {
                    g.l(format!(
                        "    let {out}v{j}_{e} = {buf}s[{out}r{j} + lane + {}u];",
                        e * sg
                    ));
                }
            }
            for r in 0..rows {
                g.l(format!(
                    "    let {out}b{r}_{j} = subgroupBroadcast({w}{r}_{c}, {t}u);"
                ));
                for e in 0..ne {
                    g.l(format!(
                        "    {out}{r}_{e} = fma({ty}({out}b{r}_{j}), {out}v{j}_{e}, {out}{r}_{e});"
                    ));
                }
            }
        }
    }
}

/// Emits the store of `{acc}{r}_{e}·{mul}` into `buf[{row}{r} + lane columns]`.
#[allow(clippy::too_many_arguments)]
fn emit_store(
    g: &mut Gen,
    sg: usize,
    d: usize,
    r: usize,
    acc: &str,
    mul: &str,
    buf: &str,
    row: &str,
) {
    if let Some(kp) = split_keys(sg, d) {
        // the KP partial sums of each vec4 column group, from lanes q·NG + cg
        let ng = sg / kp;
        g.l(format!("    var {acc}t{r} = vec4<f32>(0.0);"));
        for cg in 0..ng {
            let terms: Vec<String> = (0..kp)
                .map(|q| {
                    let l = q * ng + cg;
                    let b = |c: &str| format!("subgroupBroadcast({acc}{r}_0.{c}, {l}u)");
                    format!("vec4<f32>({}, {}, {}, {})", b("x"), b("y"), b("z"), b("w"))
                })
                .collect();
            g.l(format!(
                "    {acc}t{r} = select({acc}t{r}, {}, lane == {cg}u);",
                terms.join(" + ")
            ));
        }
        g.l(format!("    if (lane < {ng}u) {{"));
        for comp in 0..4 {
            g.l(format!(
                "      {buf}[{row}{r} + 4u * lane + {comp}u] = {acc}t{r}[{comp}] * {mul};"
            ));
        }
        g.l("    }");
        return;
    }
    let (vc, ne) = acc_layout(sg, d);
    for e in 0..ne {
        if vc {
            g.l(format!("    let {acc}w{r}_{e} = {acc}{r}_{e} * {mul};"));
            for comp in 0..4 {
                g.l(format!(
                    "    {buf}[{row}{r} + 4u * lane + {}u] = {acc}w{r}_{e}[{comp}];",
                    e * 4 * sg + comp
                ));
            }
        } else {
            g.l(format!(
                "    {buf}[{row}{r} + lane + {}u] = {acc}{r}_{e} * {mul};",
                e * sg
            ));
        }
    }
}

/// Declares the zeroed second-product accumulators `{acc}{r}_{e}` of row r ([`acc_layout`]).
fn decl_acc(g: &mut Gen, sg: usize, d: usize, r: usize, acc: &str) {
    let (vc, ne) = acc_layout(sg, d);
    let ty = if vc { "vec4<f32>" } else { "f32" };
    for e in 0..ne {
        g.l(format!("  var {acc}{r}_{e} = {ty}(0.0);"));
    }
}

const BWD_HEAD: &str = "struct P { b: u32, h: u32, lq: u32, lk: u32, has_bias: u32, scale: f32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> q: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> qs: array<f32>;
@group(0) @binding(3) var<storage, read> k: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> ks: array<f32>;
@group(0) @binding(5) var<storage, read> v: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> vs: array<f32>;
@group(0) @binding(7) var<storage, read> dout: array<vec4<f32>>;
@group(0) @binding(8) var<storage, read> douts: array<f32>;
@group(0) @binding(9) var<storage, read> bias: array<f32>;
@group(0) @binding(10) var<storage, read> o: array<f32>;
@group(0) @binding(11) var<storage, read> lse: array<f32>;
@group(0) @binding(12) var<storage, read_write> di: array<f32>;
@group(0) @binding(13) var<storage, read_write> out0: array<f32>;
@group(0) @binding(14) var<storage, read_write> out1: array<f32>;
";

/// dQ (and di = dO·O) for QB queries per subgroup; out0 = dq.
fn dq_source(sg: usize, d: usize, qb: usize, cn: usize) -> String {
    let dc = d / sg;
    let mut g = Gen(BWD_HEAD.to_string());
    g.l(format!("@compute @workgroup_size({sg})"));
    g.l("fn bwd_dq_sg(@builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {");
    g.l("  let bh = wid.y; let bi = bh / p.h; let hi = bh % p.h;");
    g.l(format!("  let i0 = wid.x * {qb}u; let hd = p.h * {d}u;"));
    for r in 0..qb {
        g.l(format!(
            "  let qr{r} = (bi * p.lq + min(i0 + {r}u, p.lq - 1u)) * hd + hi * {d}u;"
        ));
        let mut dsum = String::from("0.0");
        for c in 0..dc {
            g.l(format!(
                "  let q{r}_{c} = qs[qr{r} + {}u + lane] * p.scale;",
                c * sg
            ));
            g.l(format!(
                "  let g{r}_{c} = douts[qr{r} + {}u + lane];",
                c * sg
            ));
            dsum += &format!(" + g{r}_{c} * o[qr{r} + {}u + lane]", c * sg);
        }
        g.l(format!("  let di{r} = subgroupAdd({dsum});"));
        g.l(format!(
            "  let ls{r} = lse[bh * p.lq + min(i0 + {r}u, p.lq - 1u)];"
        ));
        decl_acc(&mut g, sg, d, r, "a");
    }
    g.l(format!(
        "  for (var j0 = 0u; j0 < p.lk; j0 += {}u) {{",
        sg * cn
    ));
    for c in 0..cn {
        g.l(format!("    let kj{c} = j0 + {}u + lane;", c * sg));
        g.l(format!(
            "    let kr{c} = ((bi * p.lk + min(kj{c}, p.lk - 1u)) * hd + hi * {d}u) / 4u;"
        ));
        g.l(format!(
            "    var bj{c} = select(-3.0e38, 0.0, kj{c} < p.lk);"
        ));
        g.l(format!(
            "    if (p.has_bias != 0u) {{ bj{c} += bias[bi * p.lk + min(kj{c}, p.lk - 1u)]; }}"
        ));
        for r in 0..qb {
            g.l(format!("    var s{r}_{c} = bj{c};"));
            g.l(format!("    var t{r}_{c} = 0.0;"));
        }
    }
    emit_dots(&mut g, sg, d, qb, cn, "q", "k", "kr", "s");
    emit_dots(&mut g, sg, d, qb, cn, "g", "v", "kr", "t");
    for r in 0..qb {
        for c in 0..cn {
            g.l(format!(
                "    let w{r}_{c} = exp(s{r}_{c} - ls{r}) * (t{r}_{c} - di{r});"
            ));
        }
    }
    let row = |off: &str| format!("(bi * p.lk + min(j0 + {off}, p.lk - 1u)) * hd + hi * {d}u");
    emit_accum(&mut g, sg, d, qb, cn, "w", "k", &row, "a");
    g.l("  }");
    for r in 0..qb {
        g.l(format!("  if (i0 + {r}u < p.lq) {{"));
        emit_store(&mut g, sg, d, r, "a", "p.scale", "out0", "qr");
        g.l(format!(
            "    if (lane == 0u) {{ di[bh * p.lq + i0 + {r}u] = di{r}; }}"
        ));
        g.l("  }");
    }
    g.l("}");
    g.0
}

/// dK (out0), dV (out1) for QB keys per subgroup (needs di from `bwd_dq_sg`).
fn dkdv_source(sg: usize, d: usize, kb: usize, cn: usize) -> String {
    let dc = d / sg;
    let mut g = Gen(BWD_HEAD.to_string());
    g.l(format!("@compute @workgroup_size({sg})"));
    g.l("fn bwd_dkdv_sg(@builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {");
    g.l("  let bh = wid.y; let bi = bh / p.h; let hi = bh % p.h;");
    g.l(format!("  let j0 = wid.x * {kb}u; let hd = p.h * {d}u;"));
    for r in 0..kb {
        g.l(format!(
            "  let kr{r} = (bi * p.lk + min(j0 + {r}u, p.lk - 1u)) * hd + hi * {d}u;"
        ));
        for c in 0..dc {
            g.l(format!(
                "  let k{r}_{c} = ks[kr{r} + {}u + lane] * p.scale;",
                c * sg
            ));
            g.l(format!("  let v{r}_{c} = vs[kr{r} + {}u + lane];", c * sg));
        }
        g.l(format!("  var bj{r} = 0.0;"));
        g.l(format!(
            "  if (p.has_bias != 0u) {{ bj{r} = bias[bi * p.lk + min(j0 + {r}u, p.lk - 1u)]; }}"
        ));
        decl_acc(&mut g, sg, d, r, "ak");
        decl_acc(&mut g, sg, d, r, "av");
    }
    g.l(format!(
        "  for (var i0 = 0u; i0 < p.lq; i0 += {}u) {{",
        sg * cn
    ));
    for c in 0..cn {
        g.l(format!("    let qi{c} = i0 + {}u + lane;", c * sg));
        g.l(format!("    let qc{c} = min(qi{c}, p.lq - 1u);"));
        g.l(format!(
            "    let qr{c} = ((bi * p.lq + qc{c}) * hd + hi * {d}u) / 4u;"
        ));
        g.l(format!(
            "    let ls{c} = select(3.0e38, lse[bh * p.lq + qc{c}], qi{c} < p.lq);"
        ));
        g.l(format!("    let di{c} = di[bh * p.lq + qc{c}];"));
        for r in 0..kb {
            g.l(format!("    var s{r}_{c} = bj{r};"));
            g.l(format!("    var t{r}_{c} = 0.0;"));
        }
    }
    emit_dots(&mut g, sg, d, kb, cn, "k", "q", "qr", "s");
    emit_dots(&mut g, sg, d, kb, cn, "v", "dout", "qr", "t");
    for r in 0..kb {
        for c in 0..cn {
            g.l(format!("    let pp{r}_{c} = exp(s{r}_{c} - ls{c});"));
            g.l(format!(
                "    let w{r}_{c} = pp{r}_{c} * (t{r}_{c} - di{c}) * p.scale;"
            ));
        }
    }
    let row = |off: &str| format!("(bi * p.lq + min(i0 + {off}, p.lq - 1u)) * hd + hi * {d}u");
    emit_accum(&mut g, sg, d, kb, cn, "pp", "dout", &row, "av");
    emit_accum(&mut g, sg, d, kb, cn, "w", "q", &row, "ak");
    g.l("  }");
    for r in 0..kb {
        g.l(format!("  if (j0 + {r}u < p.lk) {{"));
        emit_store(&mut g, sg, d, r, "ak", "1.0", "out0", "kr");
        emit_store(&mut g, sg, d, r, "av", "1.0", "out1", "kr");
        g.l("  }");
    }
    g.l("}");
    g.0
}
