// Norms family: LayerNorm over the last dim (one workgroup of LN_WG invocations per row, summing
// with the host-chosen `row_sum`: `wg_sum` over 64 invocations, or `subgroupAdd` over one
// subgroup on llvmpipe-like adapters, where every barrier switches between subgroups; two-pass
// mean / variance in f32), its input and weight gradients; channel LayerNorm of [B, C, S] volumes
// (one invocation per voxel, reducing over C with stride S) and gradients; the per-head L2 norm
// × gamma · √D and its gradient.
// Weights (w, b, gamma) are u32 words: f32 bits, or two f16 halves per word when the host
// prepends `const W_F16 = true;` (and B_F16 for the bias).

const WG: u32 = 64u;

fn flat256(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * 256u + lid;
}

var<workgroup> red: array<f32, 64>;

// Workgroup sum of v (all 64 invocations must call it).
fn wg_sum(lid: u32, v: f32) -> f32 {
    workgroupBarrier();
    red[lid] = v;
    workgroupBarrier();
    for (var s = 32u; s > 0u; s >>= 1u) {
        if (lid < s) { red[lid] += red[lid + s]; }
        workgroupBarrier();
    }
    let r = red[0];
    workgroupBarrier();
    return r;
}

// @section ln_fwd
struct P { rows: u32, c: u32, eps: f32, has_w: u32, has_b: u32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<u32>;
@group(0) @binding(3) var<storage, read> b: array<u32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
fn ldw(i: u32) -> f32 {
    if (W_F16) { let v = unpack2x16float(w[i >> 1u]); return select(v.x, v.y, (i & 1u) == 1u); }
    return bitcast<f32>(w[i]);
}
fn ldb(i: u32) -> f32 {
    if (B_F16) { let v = unpack2x16float(b[i >> 1u]); return select(v.x, v.y, (i & 1u) == 1u); }
    return bitcast<f32>(b[i]);
}
@compute @workgroup_size(LN_WG)
fn ln_fwd(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let r = wid.x + wid.y * nwg.x;
    if (r >= p.rows) { return; }
    let base = r * p.c;
    var s = 0.0;
    for (var j = lid; j < p.c; j += LN_WG) { s += x[base + j]; }
    let mean = row_sum(lid, s) / f32(p.c);
    var v = 0.0;
    for (var j = lid; j < p.c; j += LN_WG) { let d = x[base + j] - mean; v += d * d; }
    let rstd = inverseSqrt(row_sum(lid, v) / f32(p.c) + p.eps);
    for (var j = lid; j < p.c; j += LN_WG) {
        var o = (x[base + j] - mean) * rstd;
        if (p.has_w != 0u) { o = o * ldw(j); }
        if (p.has_b != 0u) { o = o + ldb(j); }
        y[base + j] = o;
    }
}

// @section ln_bwd
// dx = rstd·(g − mean(g) − x̂·mean(g·x̂)), g = dy·w
struct P { rows: u32, c: u32, eps: f32, has_w: u32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<u32>;
@group(0) @binding(3) var<storage, read> dy: array<f32>;
@group(0) @binding(4) var<storage, read_write> dx: array<f32>;
fn ldw(i: u32) -> f32 {
    if (W_F16) { let v = unpack2x16float(w[i >> 1u]); return select(v.x, v.y, (i & 1u) == 1u); }
    return bitcast<f32>(w[i]);
}
fn gw(j: u32) -> f32 {
    if (p.has_w != 0u) { return ldw(j); }
    return 1.0;
}
@compute @workgroup_size(LN_WG)
fn ln_bwd(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let r = wid.x + wid.y * nwg.x;
    if (r >= p.rows) { return; }
    let base = r * p.c;
    let cf = f32(p.c);
    var s = 0.0;
    for (var j = lid; j < p.c; j += LN_WG) { s += x[base + j]; }
    let mean = row_sum(lid, s) / cf;
    var v = 0.0;
    for (var j = lid; j < p.c; j += LN_WG) { let d = x[base + j] - mean; v += d * d; }
    let rstd = inverseSqrt(row_sum(lid, v) / cf + p.eps);
    var sg = 0.0;
    var sgx = 0.0;
    for (var j = lid; j < p.c; j += LN_WG) {
        let g = dy[base + j] * gw(j);
        sg += g;
        sgx += g * (x[base + j] - mean) * rstd;
    }
    let mg = row_sum(lid, sg) / cf;
    let mgx = row_sum(lid, sgx) / cf;
    for (var j = lid; j < p.c; j += LN_WG) {
        let g = dy[base + j] * gw(j);
        let xh = (x[base + j] - mean) * rstd;
        dx[base + j] = rstd * (g - mg - xh * mgx);
    }
}

// @section ln_stats
// stats[2r] = mean, stats[2r + 1] = rstd of row r
struct P { rows: u32, c: u32, eps: f32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> st: array<f32>;
@compute @workgroup_size(64)
fn ln_stats(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_index) lid: u32) {
    let r = wid.x + wid.y * nwg.x;
    if (r >= p.rows) { return; }
    let base = r * p.c;
    var s = 0.0;
    for (var j = lid; j < p.c; j += WG) { s += x[base + j]; }
    let mean = wg_sum(lid, s) / f32(p.c);
    var v = 0.0;
    for (var j = lid; j < p.c; j += WG) { let d = x[base + j] - mean; v += d * d; }
    let rstd = inverseSqrt(wg_sum(lid, v) / f32(p.c) + p.eps);
    if (lid == 0u) { st[2u * r] = mean; st[2u * r + 1u] = rstd; }
}

// @section ln_bwd_w
// dw[c] = Σ_r dy·x̂, db[c] = Σ_r dy (one invocation per column)
struct P { rows: u32, c: u32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> dy: array<f32>;
@group(0) @binding(3) var<storage, read> st: array<f32>;
@group(0) @binding(4) var<storage, read_write> dw: array<f32>;
@group(0) @binding(5) var<storage, read_write> db: array<f32>;
@compute @workgroup_size(256)
fn ln_bwd_w(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_index) lid: u32) {
    let j = flat256(wid, nwg, lid);
    if (j >= p.c) { return; }
    var a = 0.0;
    var bs = 0.0;
    for (var r = 0u; r < p.rows; r++) {
        let g = dy[r * p.c + j];
        a += g * (x[r * p.c + j] - st[2u * r]) * st[2u * r + 1u];
        bs += g;
    }
    dw[j] = a;
    db[j] = bs;
}

// @section cln_fwd
// x [B, C, S]: normalise over C for each (b, s); y = x̂·w[c] + b[c]
struct P { n: u32, c: u32, s: u32, eps: f32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<u32>;
@group(0) @binding(3) var<storage, read> b: array<u32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
fn ldw(i: u32) -> f32 {
    if (W_F16) { let v = unpack2x16float(w[i >> 1u]); return select(v.x, v.y, (i & 1u) == 1u); }
    return bitcast<f32>(w[i]);
}
fn ldb(i: u32) -> f32 {
    if (B_F16) { let v = unpack2x16float(b[i >> 1u]); return select(v.x, v.y, (i & 1u) == 1u); }
    return bitcast<f32>(b[i]);
}
@compute @workgroup_size(256)
fn cln_fwd(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32) {
    let v = flat256(wid, nwg, lid);
    if (v >= p.n) { return; }
    let base = (v / p.s) * p.c * p.s + v % p.s;
    var m = 0.0;
    for (var c = 0u; c < p.c; c++) { m += x[base + c * p.s]; }
    m /= f32(p.c);
    var var_ = 0.0;
    for (var c = 0u; c < p.c; c++) { let d = x[base + c * p.s] - m; var_ += d * d; }
    let rstd = inverseSqrt(var_ / f32(p.c) + p.eps);
    for (var c = 0u; c < p.c; c++) {
        y[base + c * p.s] = (x[base + c * p.s] - m) * rstd * ldw(c) + ldb(c);
    }
}

// @section cln_bwd
struct P { n: u32, c: u32, s: u32, eps: f32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<u32>;
@group(0) @binding(3) var<storage, read> dy: array<f32>;
@group(0) @binding(4) var<storage, read_write> dx: array<f32>;
fn ldw(i: u32) -> f32 {
    if (W_F16) { let v = unpack2x16float(w[i >> 1u]); return select(v.x, v.y, (i & 1u) == 1u); }
    return bitcast<f32>(w[i]);
}
@compute @workgroup_size(256)
fn cln_bwd(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32) {
    let v = flat256(wid, nwg, lid);
    if (v >= p.n) { return; }
    let base = (v / p.s) * p.c * p.s + v % p.s;
    let cf = f32(p.c);
    var m = 0.0;
    for (var c = 0u; c < p.c; c++) { m += x[base + c * p.s]; }
    m /= cf;
    var var_ = 0.0;
    for (var c = 0u; c < p.c; c++) { let d = x[base + c * p.s] - m; var_ += d * d; }
    let rstd = inverseSqrt(var_ / cf + p.eps);
    var sg = 0.0;
    var sgx = 0.0;
    for (var c = 0u; c < p.c; c++) {
        let g = dy[base + c * p.s] * ldw(c);
        sg += g;
        sgx += g * (x[base + c * p.s] - m) * rstd;
    }
    let mg = sg / cf;
    let mgx = sgx / cf;
    for (var c = 0u; c < p.c; c++) {
        let g = dy[base + c * p.s] * ldw(c);
        let xh = (x[base + c * p.s] - m) * rstd;
        dx[base + c * p.s] = rstd * (g - mg - xh * mgx);
    }
}

// @section cln_stats
struct P { n: u32, c: u32, s: u32, eps: f32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> st: array<f32>;
@compute @workgroup_size(256)
fn cln_stats(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let v = flat256(wid, nwg, lid);
    if (v >= p.n) { return; }
    let base = (v / p.s) * p.c * p.s + v % p.s;
    var m = 0.0;
    for (var c = 0u; c < p.c; c++) { m += x[base + c * p.s]; }
    m /= f32(p.c);
    var var_ = 0.0;
    for (var c = 0u; c < p.c; c++) { let d = x[base + c * p.s] - m; var_ += d * d; }
    st[2u * v] = m;
    st[2u * v + 1u] = inverseSqrt(var_ / f32(p.c) + p.eps);
}

// @section cln_bwd_w
// one 64-invocation workgroup per channel c: dw[c] = Σ_(b,s) dy·x̂, db[c] = Σ dy
struct P { n: u32, c: u32, s: u32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> dy: array<f32>;
@group(0) @binding(3) var<storage, read> st: array<f32>;
@group(0) @binding(4) var<storage, read_write> dw: array<f32>;
@group(0) @binding(5) var<storage, read_write> db: array<f32>;
@compute @workgroup_size(64)
fn cln_bwd_w(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let c = wid.x + wid.y * nwg.x;
    if (c >= p.c) { return; }
    var a = 0.0;
    var bs = 0.0;
    for (var v = lid; v < p.n; v += WG) {
        let i = (v / p.s) * p.c * p.s + c * p.s + v % p.s;
        let g = dy[i];
        a += g * (x[i] - st[2u * v]) * st[2u * v + 1u];
        bs += g;
    }
    let ta = wg_sum(lid, a);
    let tb = wg_sum(lid, bs);
    if (lid == 0u) { dw[c] = ta; db[c] = tb; }
}

// @section hl2_fwd
// x [rows, H·D]: y = x / max(‖x_head‖, 1e-12) · gamma[h, d] · √D (one invocation per row·head)
struct P { n: u32, d: u32, hd: u32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<u32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
fn ldw(i: u32) -> f32 {
    if (W_F16) { let v = unpack2x16float(w[i >> 1u]); return select(v.x, v.y, (i & 1u) == 1u); }
    return bitcast<f32>(w[i]);
}
@compute @workgroup_size(256)
fn hl2_fwd(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32) {
    let v = flat256(wid, nwg, lid);
    if (v >= p.n) { return; }
    let base = v * p.d;
    let g0 = base % p.hd;
    var ss = 0.0;
    for (var j = 0u; j < p.d; j++) { let t = x[base + j]; ss += t * t; }
    let k = sqrt(f32(p.d)) / max(sqrt(ss), 1e-12);
    for (var j = 0u; j < p.d; j++) { y[base + j] = x[base + j] * k * ldw(g0 + j); }
}

// @section hl2_bwd
// n = ‖x‖: n > 1e-12: dx = (g − x̂·(x̂·g)) / n, else dx = g / 1e-12, with g = dy·gamma·√D
struct P { n: u32, d: u32, hd: u32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<u32>;
@group(0) @binding(3) var<storage, read> dy: array<f32>;
@group(0) @binding(4) var<storage, read_write> dx: array<f32>;
fn ldw(i: u32) -> f32 {
    if (W_F16) { let v = unpack2x16float(w[i >> 1u]); return select(v.x, v.y, (i & 1u) == 1u); }
    return bitcast<f32>(w[i]);
}
@compute @workgroup_size(256)
fn hl2_bwd(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32) {
    let v = flat256(wid, nwg, lid);
    if (v >= p.n) { return; }
    let base = v * p.d;
    let g0 = base % p.hd;
    let sd = sqrt(f32(p.d));
    var ss = 0.0;
    var xg = 0.0;
    for (var j = 0u; j < p.d; j++) {
        let t = x[base + j];
        ss += t * t;
        xg += t * dy[base + j] * ldw(g0 + j) * sd;
    }
    let nrm = sqrt(ss);
    if (nrm > 1e-12) {
        let inv = 1.0 / nrm;
        let proj = xg * inv * inv;
        for (var j = 0u; j < p.d; j++) {
            let g = dy[base + j] * ldw(g0 + j) * sd;
            dx[base + j] = (g - x[base + j] * proj) * inv;
        }
    } else {
        for (var j = 0u; j < p.d; j++) {
            dx[base + j] = dy[base + j] * ldw(g0 + j) * sd / 1e-12;
        }
    }
}
