//! WGSL dispatch of `kernels/matmul.wgsl` and the generated subgroup kernel.
//!
//! `linear`: `y[M, N] = x[M, K]·Wᵀ + b`, W `[N, K]` f32 or packed f16. Paths ([`MatmulPath`]):
//! - `Subgroup` (llvmpipe-like adapters): one subgroup of SG lanes computes an RM × (SG·CN) tile;
//!   lane l keeps the weights of its CN columns for an SG-wide K chunk in registers, each lane
//!   loads one x value per row and the row's SG values reach every lane by `subgroupBroadcast`,
//!   so every load feeds SG·CN (x) or RM (weights) FMAs. The kernel text is generated (fully
//!   unrolled; `subgroupBroadcast` needs constant lane ids).
//! - `Tiled`: 64×64 workgroup tiles through workgroup memory (real GPUs).
//! - `Naive`: one invocation per output.
//!
//! Backward: `dX = dY·W` and `dW = dYᵀ·X` run the generated subgroup column kernel on the
//! subgroup path when the output width is a multiple of 4 (f32 B) / 8 (f16 B), else the tiled
//! (or naive) kernel with strides; `db` is a column sum.

use crate::backend::{Act, DType, TensorInfo};
use crate::gpu::{f16_const, Access, GpuBackend, GpuTensor, Kernel, MatmulPath, Params};
use crate::{Error, Result};
use std::fmt::Write;

/// The family's source behind the shared activation functions (`kernels/activation.wgsl`) used by
/// the fused epilogue `epi`.
pub const SRC: &str = concat!(
    include_str!("../../../kernels/activation.wgsl"),
    include_str!("../../../kernels/matmul.wgsl")
);

/// The text [`SRC`]'s sections share (activation functions, `flat`, the fused epilogue `epi`):
/// the generated subgroup kernels start with it too.
fn prelude() -> &'static str {
    &SRC[..SRC.find("// @section").unwrap_or(SRC.len())]
}

/// `const ACT` of a matmul kernel: the fused activation's code (`act_f` in
/// `kernels/activation.wgsl`), 4 = none.
fn act_def(act: Option<Act>) -> String {
    let code = act.map_or(4, crate::ops::elementwise::gpu::act_code);
    format!("const ACT: u32 = {code}u;\n")
}
const R: Access = Access::Read;
const W: Access = Access::ReadWrite;

/// Strided GEMM description: `C[m, n] = Σ_k A(i, k)·B(k, j) (+ bias[j])`.
struct Gemm {
    m: usize,
    n: usize,
    k: usize,
    sai: usize,
    sak: usize,
    sbk: usize,
    sbj: usize,
}

#[allow(clippy::too_many_arguments)]
fn gemm(
    be: &GpuBackend,
    path: MatmulPath,
    g: &Gemm,
    a: &GpuTensor,
    b: &GpuTensor,
    bias: Option<&GpuTensor>,
    act: Option<Act>,
    y: &GpuTensor,
) -> Result<()> {
    let d = be.dummy()?;
    let defs = f16_const("B_F16", Some(b)) + &f16_const("BIAS_F16", bias) + &act_def(act);
    let base = Params::new()
        .u(g.m)
        .u(g.n)
        .u(g.k)
        .u(g.sai)
        .u(g.sak)
        .u(g.sbk)
        .u(g.sbj)
        .u(bias.is_some() as usize);
    let binds = [a, b, bias.unwrap_or(&d), y];
    match path {
        MatmulPath::Naive => {
            let k = Kernel::new("matmul", SRC, "naive", &[R, R, R, W]).defs(defs);
            be.dispatch(&k, &base, &binds, be.groups256(g.m * g.n))
        }
        _ => {
            let tn = g.n.div_ceil(64);
            let tm = g.m.div_ceil(64);
            let k = Kernel::new("matmul", SRC, "tiled", &[R, R, R, W]).defs(defs);
            be.dispatch(&k, &base.u(tn), &binds, be.groups(tn * tm))
        }
    }
}

/// Rows-per-subgroup and columns-per-lane of the subgroup kernel (`CONTACTGEN_SG_TILE=RMxCN`
/// overrides, for tuning).
fn sg_tile() -> (usize, usize) {
    if let Ok(s) = std::env::var("CONTACTGEN_SG_TILE") {
        if let Some((a, b)) = s.split_once('x') {
            if let (Ok(a), Ok(b)) = (a.parse::<usize>(), b.parse::<usize>()) {
                if (1..=32).contains(&a) && (1..=8).contains(&b) {
                    return (a, b);
                }
            }
        }
    }
    // 16 rows × 4 columns per lane: 37–38 GFLOP/s at 4096×1024×1024 f16 on llvmpipe (2 cores)
    // against 31–32 for 8×4 in the same quiet run; 12×4 ties, 24×4 and ×6/×8 columns spill
    (16, 4)
}

/// Rows per FMA group of the vec4-x kernel (`CONTACTGEN_SG_RG` overrides, for tuning). With
/// 2 rows × 4 columns live at a time LLVM keeps the accumulators in registers and the unpacked
/// weights spill (they are FMA memory operands): 45–47 GFLOP/s at 4096×1024×1024 f16 on
/// llvmpipe, 2 cores, against 38 with all 16 rows' accumulators live (same quiet run).
fn row_group() -> usize {
    std::env::var("CONTACTGEN_SG_RG")
        .ok()
        .and_then(|s| s.parse().ok())
        .filter(|&g: &usize| g > 0)
        .unwrap_or(2)
}

/// Row tiles per group of the linear kernels' workgroup order: consecutive workgroups walk the
/// column tiles of a group of `S` row tiles (row tile fastest), so one column tile's weights
/// serve S row tiles while they are in cache and the group's x rows stay in L2 over all column
/// tiles. S keeps the group's x rows near 512 KiB: at K = 1024, S = 8 (f16, llvmpipe, 2 cores,
/// this kernel's text timed in a scratch wgpu harness, minimum of 7–15 runs: 4096×1024×1024
/// 175 ms against 194 row-fastest; 4096×1024×4096 707 against 826; at K = 4096, S = 2: 690
/// against 698, a tie).
fn row_tiles_per_group(rm: usize, k: usize) -> usize {
    ((512 << 10) / (rm * k.max(1) * 4)).clamp(1, 8)
}

/// `g`, `i0` (first row) and `j0` (first column) of a linear kernel's tile, for tiles of RM rows
/// × `cols` columns in groups of S row tiles ([`row_tiles_per_group`]); the last group may hold
/// fewer row tiles, and the grid is exactly tiles_m · tiles_n workgroups.
fn emit_tile_origin(s: &mut String, cols: usize, rm: usize, swz: usize) {
    let _ = writeln!(s, "  let g = wid.x + wid.y * nwg.x;");
    let _ = writeln!(s, "  let tn = (p.n + {}u) / {cols}u;", cols - 1);
    let _ = writeln!(s, "  let grp = g / ({swz}u * tn);");
    let _ = writeln!(
        s,
        "  let rows_here = min({swz}u, p.tiles_m - grp * {swz}u);"
    );
    let _ = writeln!(s, "  let wi = g - grp * {swz}u * tn;");
    let _ = writeln!(s, "  let i0 = (grp * {swz}u + wi % rows_here) * {rm}u;");
    let _ = writeln!(s, "  let j0 = (wi / rows_here) * {cols}u;");
    let _ = writeln!(s, "  if (i0 >= p.m || j0 >= p.n) {{ return; }}");
}

/// The generated subgroup kernel: SG lanes, RM rows, CN columns per lane; `vec` = K is a
/// multiple of the chunk so weights load as vec4<u32> without bounds checks.
fn subgroup_source(sg: usize, rm: usize, cn: usize, f16: bool, vec: bool, swz: usize) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "struct P {{ m: u32, n: u32, k: u32, has_bias: u32, tiles_m: u32 }}"
    );
    let _ = writeln!(s, "@group(0) @binding(0) var<uniform> p: P;");
    let _ = writeln!(s, "@group(0) @binding(1) var<storage, read> x: array<f32>;");
    if vec {
        let _ = writeln!(
            s,
            "@group(0) @binding(2) var<storage, read> w: array<vec4<u32>>;"
        );
    } else {
        let _ = writeln!(s, "@group(0) @binding(2) var<storage, read> w: array<u32>;");
        let _ = writeln!(s, "fn ldw(i: u32) -> f32 {{");
        if f16 {
            let _ = writeln!(
                s,
                "  let v = unpack2x16float(w[i >> 1u]); return select(v.x, v.y, (i & 1u) == 1u);"
            );
        } else {
            let _ = writeln!(s, "  return bitcast<f32>(w[i]);");
        }
        let _ = writeln!(s, "}}");
    }
    let _ = writeln!(
        s,
        "@group(0) @binding(3) var<storage, read> bias: array<u32>;"
    );
    let _ = writeln!(
        s,
        "@group(0) @binding(4) var<storage, read_write> y: array<f32>;"
    );
    let _ = writeln!(s, "fn ldbias(i: u32) -> f32 {{ if (BIAS_F16) {{ let v = unpack2x16float(bias[i >> 1u]); return select(v.x, v.y, (i & 1u) == 1u); }} return bitcast<f32>(bias[i]); }}");
    let _ = writeln!(s, "@compute @workgroup_size({sg})");
    let _ = writeln!(s, "fn subgroup(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {{");
    emit_tile_origin(&mut s, sg * cn, rm, swz);
    for r in 0..rm {
        let _ = writeln!(s, "  let xr{r} = min(i0 + {r}u, p.m - 1u) * p.k;");
    }
    for c in 0..cn {
        let _ = writeln!(
            s,
            "  let wc{c} = min(j0 + {}u + lane, p.n - 1u) * p.k;",
            c * sg
        );
    }
    for r in 0..rm {
        for c in 0..cn {
            let _ = writeln!(s, "  var a{r}_{c} = 0.0;");
        }
    }
    let _ = writeln!(s, "  for (var k0 = 0u; k0 < p.k; k0 += {sg}u) {{");
    // x values: lane loads column k0 + lane of each row
    if vec {
        for r in 0..rm {
            let _ = writeln!(s, "    let x{r} = x[xr{r} + k0 + lane];");
        }
    } else {
        let _ = writeln!(
            s,
            "    let kl = k0 + lane; let inb = kl < p.k; let klc = min(kl, p.k - 1u);"
        );
        for r in 0..rm {
            let _ = writeln!(s, "    let x{r} = select(0.0, x[xr{r} + klc], inb);");
        }
    }
    // weights: SG values per column
    for c in 0..cn {
        if vec {
            if f16 {
                for q in 0..sg / 8 {
                    let _ = writeln!(s, "    let q{c}_{q} = w[(wc{c} + k0) / 8u + {q}u];");
                    for h in 0..4 {
                        let comp = ["x", "y", "z", "w"][h];
                        let _ = writeln!(
                            s,
                            "    let u{c}_{q}_{h} = unpack2x16float(q{c}_{q}.{comp});"
                        );
                    }
                }
                for kk in 0..sg {
                    let (q, rem) = (kk / 8, kk % 8);
                    let comp = if rem % 2 == 0 { "x" } else { "y" };
                    let _ = writeln!(s, "    let w{c}_{kk} = u{c}_{q}_{}.{comp};", rem / 2);
                }
            } else {
                for q in 0..sg / 4 {
                    let _ = writeln!(
                        s,
                        "    let v{c}_{q} = bitcast<vec4<f32>>(w[(wc{c} + k0) / 4u + {q}u]);"
                    );
                }
                for kk in 0..sg {
                    let comp = ["x", "y", "z", "w"][kk % 4];
                    let _ = writeln!(s, "    let w{c}_{kk} = v{c}_{}.{comp};", kk / 4);
                }
            }
        } else {
            for kk in 0..sg {
                let _ = writeln!(s, "    let w{c}_{kk} = select(0.0, ldw(wc{c} + min(k0 + {kk}u, p.k - 1u)), k0 + {kk}u < p.k);");
            }
        }
    }
    for kk in 0..sg {
        for r in 0..rm {
            let _ = writeln!(s, "    let b{r}_{kk} = subgroupBroadcast(x{r}, {kk}u);");
            for c in 0..cn {
                let _ = writeln!(s, "    a{r}_{c} = fma(b{r}_{kk}, w{c}_{kk}, a{r}_{c});");
            }
        }
    }
    let _ = writeln!(s, "  }}");
    linear_epilogue(&mut s, sg, rm, cn);
    s
}

/// End of both generated linear kernels: bias and guarded stores of the RM × CN accumulators
/// `a{r}_{c}` (lane column `j0 + c·SG + lane`), then the closing brace.
fn linear_epilogue(s: &mut String, sg: usize, rm: usize, cn: usize) {
    for c in 0..cn {
        let _ = writeln!(s, "  let jj{c} = j0 + {}u + lane;", c * sg);
        let _ = writeln!(
            s,
            "  var bb{c} = 0.0; if (p.has_bias != 0u && jj{c} < p.n) {{ bb{c} = ldbias(jj{c}); }}"
        );
    }
    for r in 0..rm {
        let _ = writeln!(s, "  if (i0 + {r}u < p.m) {{");
        for c in 0..cn {
            let _ = writeln!(
                s,
                "    if (jj{c} < p.n) {{ y[(i0 + {r}u) * p.n + jj{c}] = epi(a{r}_{c} + bb{c}); }}"
            );
        }
        let _ = writeln!(s, "  }}");
    }
    let _ = writeln!(s, "}}");
}

/// The generated subgroup kernel with x read as `vec4<f32>`: K advances by 4·SG per iteration,
/// lane l holds `x[i, k0 + 4l .. k0 + 4l + 4]` of each of its RM rows and element `4l + e` reaches
/// every lane by `subgroupBroadcast(x.e, l)`; each lane's CN columns load their 4·SG weights as
/// vec4<u32> (8 f16 or 4 f32 each). Needs K % (4·SG) == 0 (and SG even for f16). On llvmpipe every
/// buffer load is a loop over the lanes, so loading 4 x values per load halves the load count of
/// [`subgroup_source`] per FMA.
fn subgroup_xvec_source(sg: usize, rm: usize, cn: usize, f16: bool, swz: usize) -> String {
    let kc = 4 * sg;
    let per_vec = if f16 { 8 } else { 4 };
    let nq = kc / per_vec;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "struct P {{ m: u32, n: u32, k: u32, has_bias: u32, tiles_m: u32 }}"
    );
    let _ = writeln!(s, "@group(0) @binding(0) var<uniform> p: P;");
    let _ = writeln!(
        s,
        "@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;"
    );
    let _ = writeln!(
        s,
        "@group(0) @binding(2) var<storage, read> w: array<vec4<u32>>;"
    );
    let _ = writeln!(
        s,
        "@group(0) @binding(3) var<storage, read> bias: array<u32>;"
    );
    let _ = writeln!(
        s,
        "@group(0) @binding(4) var<storage, read_write> y: array<f32>;"
    );
    let _ = writeln!(s, "fn ldbias(i: u32) -> f32 {{ if (BIAS_F16) {{ let v = unpack2x16float(bias[i >> 1u]); return select(v.x, v.y, (i & 1u) == 1u); }} return bitcast<f32>(bias[i]); }}");
    let _ = writeln!(s, "@compute @workgroup_size({sg})");
    let _ = writeln!(s, "fn subgroup(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {{");
    emit_tile_origin(&mut s, sg * cn, rm, swz);
    let _ = writeln!(s, "  let k4 = p.k / 4u;");
    for r in 0..rm {
        let _ = writeln!(s, "  let xr{r} = min(i0 + {r}u, p.m - 1u) * k4 + lane;");
    }
    for c in 0..cn {
        let _ = writeln!(
            s,
            "  let wc{c} = min(j0 + {}u + lane, p.n - 1u) * (p.k / {per_vec}u);",
            c * sg
        );
    }
    for r in 0..rm {
        for c in 0..cn {
            let _ = writeln!(s, "  var a{r}_{c} = 0.0;");
        }
    }
    let _ = writeln!(s, "  for (var k0 = 0u; k0 < p.k; k0 += {kc}u) {{");
    for r in 0..rm {
        let _ = writeln!(s, "    let x{r} = x[xr{r} + k0 / 4u];");
    }
    // all weight values of the chunk first (unpacked once), then the FMAs row group by row
    // group: only one group's accumulators are live at a time ([`row_group`])
    for q in 0..nq {
        for c in 0..cn {
            let _ = writeln!(s, "    let q{c}_{q} = w[wc{c} + k0 / {per_vec}u + {q}u];");
        }
        for e in 0..per_vec {
            let kk = q * per_vec + e;
            for c in 0..cn {
                let comp = if f16 {
                    ["x", "y", "z", "w"][e / 2]
                } else {
                    ["x", "y", "z", "w"][e]
                };
                if f16 {
                    let h = if e % 2 == 0 { "x" } else { "y" };
                    let _ = writeln!(
                        s,
                        "    let w{c}_{kk} = unpack2x16float(q{c}_{q}.{comp}).{h};"
                    );
                } else {
                    let _ = writeln!(s, "    let w{c}_{kk} = bitcast<f32>(q{c}_{q}.{comp});");
                }
            }
        }
    }
    let rg = row_group().clamp(1, rm);
    for r0 in (0..rm).step_by(rg) {
        for kk in 0..kc {
            let comp = ["x", "y", "z", "w"][kk % 4];
            for r in r0..(r0 + rg).min(rm) {
                let _ = writeln!(
                    s,
                    "    let b{r}_{kk} = subgroupBroadcast(x{r}.{comp}, {}u);",
                    kk / 4
                );
                for c in 0..cn {
                    let _ = writeln!(s, "    a{r}_{c} = fma(b{r}_{kk}, w{c}_{kk}, a{r}_{c});");
                }
            }
        }
    }
    let _ = writeln!(s, "  }}");
    linear_epilogue(&mut s, sg, rm, cn);
    s
}

/// Generated subgroup kernel for `C[m, n] = A·B` with A element (i, k) at `x[i·sai + k·sak]`
/// and B row-major `[k, n]` (f32, or packed f16 when `f16`): lane l owns G consecutive columns
/// (G = 4 f32 / 8 f16, one vec4 load) in each of CN groups of SG·G columns; the x values reach
/// the lanes by `subgroupBroadcast` as in the linear kernel. Needs n % G == 0.
fn subgroup_cols_source(sg: usize, rm: usize, cn: usize, f16: bool) -> String {
    let gw = if f16 { 8 } else { 4 };
    let mut s = String::new();
    let _ = writeln!(
        s,
        "struct P {{ m: u32, n: u32, k: u32, sai: u32, sak: u32, tiles_m: u32 }}"
    );
    let _ = writeln!(s, "@group(0) @binding(0) var<uniform> p: P;");
    let _ = writeln!(s, "@group(0) @binding(1) var<storage, read> x: array<f32>;");
    let _ = writeln!(
        s,
        "@group(0) @binding(2) var<storage, read> w: array<vec4<u32>>;"
    );
    let _ = writeln!(
        s,
        "@group(0) @binding(3) var<storage, read_write> y: array<f32>;"
    );
    let _ = writeln!(s, "@compute @workgroup_size({sg})");
    let _ = writeln!(s, "fn subgroup_cols(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {{");
    let _ = writeln!(s, "  let g = wid.x + wid.y * nwg.x;");
    let _ = writeln!(s, "  let i0 = (g % p.tiles_m) * {rm}u;");
    let _ = writeln!(s, "  let j0 = (g / p.tiles_m) * {}u;", sg * cn * gw);
    let _ = writeln!(s, "  if (j0 >= p.n) {{ return; }}");
    for r in 0..rm {
        let _ = writeln!(s, "  let xr{r} = min(i0 + {r}u, p.m - 1u) * p.sai;");
    }
    for c in 0..cn {
        let _ = writeln!(
            s,
            "  let cu{c} = j0 + {gw}u * lane + {}u; let cl{c} = min(cu{c}, p.n - {gw}u);",
            c * sg * gw
        );
    }
    for r in 0..rm {
        for c in 0..cn {
            for e in 0..gw {
                let _ = writeln!(s, "  var a{r}_{c}_{e} = 0.0;");
            }
        }
    }
    let _ = writeln!(s, "  for (var k0 = 0u; k0 < p.k; k0 += {sg}u) {{");
    let _ = writeln!(
        s,
        "    let kl = k0 + lane; let inb = kl < p.k; let klc = min(kl, p.k - 1u) * p.sak;"
    );
    for r in 0..rm {
        let _ = writeln!(s, "    let x{r} = select(0.0, x[xr{r} + klc], inb);");
    }
    for kk in 0..sg {
        let _ = writeln!(s, "    let wr{kk} = min(k0 + {kk}u, p.k - 1u) * p.n;");
        for c in 0..cn {
            let _ = writeln!(s, "    let q{kk}_{c} = w[(wr{kk} + cl{c}) / {gw}u];");
            for e in 0..gw {
                if f16 {
                    let comp = ["x", "y", "z", "w"][e / 2];
                    let h = if e % 2 == 0 { "x" } else { "y" };
                    if e % 2 == 0 {
                        let _ = writeln!(
                            s,
                            "    let u{kk}_{c}_{} = unpack2x16float(q{kk}_{c}.{comp});",
                            e / 2
                        );
                    }
                    let _ = writeln!(s, "    let w{kk}_{c}_{e} = u{kk}_{c}_{}.{h};", e / 2);
                } else {
                    let comp = ["x", "y", "z", "w"][e];
                    let _ = writeln!(s, "    let w{kk}_{c}_{e} = bitcast<f32>(q{kk}_{c}.{comp});");
                }
            }
        }
    }
    // FMAs row group by row group (see [`row_group`]): fewer accumulators live at a time
    let rg = row_group().clamp(1, rm);
    for r0 in (0..rm).step_by(rg) {
        for kk in 0..sg {
            for r in r0..(r0 + rg).min(rm) {
                let _ = writeln!(s, "    let b{r}_{kk} = subgroupBroadcast(x{r}, {kk}u);");
                for c in 0..cn {
                    for e in 0..gw {
                        let _ = writeln!(
                            s,
                            "    a{r}_{c}_{e} = fma(b{r}_{kk}, w{kk}_{c}_{e}, a{r}_{c}_{e});"
                        );
                    }
                }
            }
        }
    }
    let _ = writeln!(s, "  }}");
    for r in 0..rm {
        let _ = writeln!(s, "  if (i0 + {r}u < p.m) {{");
        for c in 0..cn {
            let _ = writeln!(s, "    if (cu{c} < p.n) {{");
            for e in 0..gw {
                let _ = writeln!(
                    s,
                    "      y[(i0 + {r}u) * p.n + cu{c} + {e}u] = a{r}_{c}_{e};"
                );
            }
            let _ = writeln!(s, "    }}");
        }
        let _ = writeln!(s, "  }}");
    }
    let _ = writeln!(s, "}}");
    s
}

/// `C = A·B` through [`subgroup_cols_source`] if the subgroup path applies, B's columns are a
/// multiple of its vec4 group and B is bound from element 0; `Ok(false)` if not.
fn gemm_cols(
    be: &GpuBackend,
    g: &Gemm,
    a: &GpuTensor,
    b: &GpuTensor,
    y: &GpuTensor,
) -> Result<bool> {
    let Some(sg) = (be.matmul_path() == MatmulPath::Subgroup)
        .then(|| be.ctx.fixed_subgroup_size())
        .flatten()
    else {
        return Ok(false);
    };
    let f16 = b.dtype == DType::F16;
    let gw = if f16 { 8 } else { 4 };
    if g.sbj != 1 || g.sbk != g.n || !g.n.is_multiple_of(gw) || b.offset != 0 {
        return Ok(false);
    }
    let sg = sg as usize;
    let (rm, cn) = (8, 1);
    let tag = format!("// sg{sg} rm{rm} cn{cn} f16 {f16} rg {}\n", row_group());
    let src = be.generated(&format!("matmul subgroup_cols {tag}"), || {
        subgroup_cols_source(sg, rm, cn, f16)
    });
    let kern = Kernel::new("matmul", &src, "subgroup_cols", &[R, R, W])
        .defs(tag)
        .section(None);
    let tm = g.m.div_ceil(rm);
    let tn = g.n.div_ceil(sg * cn * gw);
    let p = Params::new().u(g.m).u(g.n).u(g.k).u(g.sai).u(g.sak).u(tm);
    be.dispatch(&kern, &p, &[a, b, y], be.groups(tm * tn))?;
    Ok(true)
}

#[allow(clippy::too_many_arguments)]
fn linear_subgroup(
    be: &GpuBackend,
    sg: usize,
    x: &GpuTensor,
    w: &GpuTensor,
    b: Option<&GpuTensor>,
    act: Option<Act>,
    y: &GpuTensor,
    m: usize,
    n: usize,
    k: usize,
) -> Result<()> {
    let (rm, cn) = sg_tile();
    let f16 = w.dtype == DType::F16;
    let vec = k.is_multiple_of(sg) && sg.is_multiple_of(8);
    let xvec = k.is_multiple_of(4 * sg)
        && sg.is_multiple_of(2)
        && x.offset.is_multiple_of(4)
        && std::env::var("CONTACTGEN_SG_XVEC").map_or(true, |v| v != "0");
    let swz = row_tiles_per_group(rm, k);
    let tag = format!(
        "// sg{sg} rm{rm} cn{cn} f16 {f16} vec {vec} xvec {xvec} rg {} swz {swz}\n",
        row_group()
    );
    let src = be.generated(&format!("matmul subgroup {tag}"), || {
        let body = if xvec {
            subgroup_xvec_source(sg, rm, cn, f16, swz)
        } else {
            subgroup_source(sg, rm, cn, f16, vec, swz)
        };
        format!("{}{body}", prelude())
    });
    let defs = tag + &f16_const("BIAS_F16", b) + &act_def(act);
    let d = be.dummy()?;
    let kern = Kernel::new("matmul", &src, "subgroup", &[R, R, R, W])
        .defs(defs)
        .section(None);
    let tm = m.div_ceil(rm);
    let tn = n.div_ceil(sg * cn);
    let p = Params::new().u(m).u(n).u(k).u(b.is_some() as usize).u(tm);
    be.dispatch(&kern, &p, &[x, w, b.unwrap_or(&d), y], be.groups(tm * tn))
}

/// `y = x·Wᵀ + b` on the backend's current [`MatmulPath`].
pub fn linear(
    be: &GpuBackend,
    x: &GpuTensor,
    w: &GpuTensor,
    b: Option<&GpuTensor>,
) -> Result<GpuTensor> {
    linear_with(be, be.matmul_path(), x, w, b)
}

/// `y = x·Wᵀ + b` on an explicit path (tests, bench).
pub fn linear_with(
    be: &GpuBackend,
    path: MatmulPath,
    x: &GpuTensor,
    w: &GpuTensor,
    b: Option<&GpuTensor>,
) -> Result<GpuTensor> {
    linear_act_with(be, path, x, w, b, None)
}

/// `y = act(x·Wᵀ + b)` (`act` None: no activation) on an explicit path, in one pass: the
/// activation is applied in the kernel's epilogue before the store.
pub fn linear_act_with(
    be: &GpuBackend,
    path: MatmulPath,
    x: &GpuTensor,
    w: &GpuTensor,
    b: Option<&GpuTensor>,
    act: Option<Act>,
) -> Result<GpuTensor> {
    let op = "linear";
    be.require_f32(op, &[("x", x)])?;
    let (xs, ws) = (x.shape(), w.shape());
    if ws.len() != 2 || xs.last() != Some(&ws[1]) {
        return Err(Error::shape(
            op,
            format!("w {ws:?} must be [out, in] with in = last dim of x {xs:?}"),
        ));
    }
    let (n, k) = (ws[0], ws[1]);
    if let Some(b) = b {
        if b.shape() != [n] {
            return Err(Error::shape(
                op,
                format!("b {:?} must be [{n}] for w {ws:?}", b.shape()),
            ));
        }
    }
    let m: usize = xs[..xs.len() - 1].iter().product();
    let mut os = xs.to_vec();
    *os.last_mut().expect("rank ≥ 1") = n;
    let y = be.alloc(op, &os)?;
    if m == 0 || n == 0 {
        return Ok(y);
    }
    if k == 0 {
        return Err(Error::shape(op, format!("w {ws:?} has no input features")));
    }
    let sg = match path {
        MatmulPath::Subgroup => be.ctx.fixed_subgroup_size(),
        _ => None,
    };
    match (path, sg) {
        (MatmulPath::Subgroup, Some(sg)) => {
            linear_subgroup(be, sg as usize, x, w, b, act, &y, m, n, k)?
        }
        (MatmulPath::Subgroup, None) => {
            return Err(Error::gpu(format!(
                "linear: matmul path subgroup unavailable on {} (no fixed subgroup size)",
                be.ctx.info.name
            )))
        }
        _ => {
            let g = Gemm {
                m,
                n,
                k,
                sai: k,
                sak: 1,
                sbk: 1,
                sbj: k,
            };
            gemm(be, path, &g, x, w, b, act, &y)?
        }
    }
    Ok(y)
}

fn bwd_path(be: &GpuBackend) -> MatmulPath {
    match be.matmul_path() {
        MatmulPath::Naive => MatmulPath::Naive,
        _ => MatmulPath::Tiled,
    }
}

/// `dX = dY·W`: `dy [.., out]`, `w [out, in]` → `[.., in]`.
pub fn linear_backward(be: &GpuBackend, dy: &GpuTensor, w: &GpuTensor) -> Result<GpuTensor> {
    let op = "linear_backward";
    be.require_f32(op, &[("dy", dy)])?;
    let (ds, ws) = (dy.shape(), w.shape());
    if ws.len() != 2 || ds.last() != Some(&ws[0]) {
        return Err(Error::shape(
            op,
            format!("w {ws:?} must be [out, in] with out = last dim of dy {ds:?}"),
        ));
    }
    let (n, k) = (ws[0], ws[1]);
    let m = dy.numel().checked_div(n).unwrap_or(0);
    let mut os = ds.to_vec();
    *os.last_mut().expect("rank ≥ 1") = k;
    let y = be.alloc(op, &os)?;
    if m == 0 || k == 0 {
        return Ok(y);
    }
    let g = Gemm {
        m,
        n: k,
        k: n,
        sai: n,
        sak: 1,
        sbk: k,
        sbj: 1,
    };
    if !gemm_cols(be, &g, dy, w, &y)? {
        gemm(be, bwd_path(be), &g, dy, w, None, None, &y)?;
    }
    Ok(y)
}

/// `(dW = dYᵀ·X [out, in], db = Σ_rows dY [out])`.
pub fn linear_backward_weight(
    be: &GpuBackend,
    dy: &GpuTensor,
    x: &GpuTensor,
) -> Result<(GpuTensor, GpuTensor)> {
    let op = "linear_backward_weight";
    be.require_f32(op, &[("dy", dy), ("x", x)])?;
    let (ds, xs) = (dy.shape(), x.shape());
    if ds.len() != xs.len() || ds.is_empty() || ds[..ds.len() - 1] != xs[..xs.len() - 1] {
        return Err(Error::shape(
            op,
            format!("dy {ds:?} and x {xs:?} must share leading dims"),
        ));
    }
    let (n, k) = (ds[ds.len() - 1], xs[xs.len() - 1]);
    let m: usize = ds[..ds.len() - 1].iter().product();
    let dw = be.alloc(op, &[n, k])?;
    let db = be.alloc(op, &[n])?;
    if n == 0 {
        return Ok((dw, db));
    }
    if m == 0 {
        return Ok((be.zeros_f32(&[n, k])?, be.zeros_f32(&[n])?));
    }
    if k > 0 {
        let g = Gemm {
            m: n,
            n: k,
            k: m,
            sai: 1,
            sak: n,
            sbk: k,
            sbj: 1,
        };
        if !gemm_cols(be, &g, dy, x, &dw)? {
            gemm(be, bwd_path(be), &g, dy, x, None, None, &dw)?;
        }
    }
    let kern = Kernel::new("matmul", SRC, "colsum", &[R, W])
        .defs(f16_const("B_F16", None) + &f16_const("BIAS_F16", None) + &act_def(None));
    be.dispatch(&kern, &Params::new().u(m).u(n), &[dy, &db], be.groups256(n))?;
    Ok((dw, db))
}
