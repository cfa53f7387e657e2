// Attention family, flash-style: never materialises Lq×Lk. One invocation per query (forward,
// dQ) or per key (dK, dV); 64 invocations per workgroup share tiles of KT keys (or queries)
// through workgroup memory; softmax is online over key tiles. The host prepends
// `const D: u32` (head dim ≤ 128) and `const KT: u32` (tile length, KT·D ≤ 2048).
// Layout: q [B, Lq, H·D], k, v [B, Lk, H·D] (head h owns columns h·D .. h·D + D), bias [B, Lk].
// Grid: x = ceil(L / 64), y = B·H.

// @section fwd
// o = softmax(q·kᵀ·scale + bias)·v; lse[b, h, i] = log Σ_j exp(s_ij) (for the backward).
// Head vectors are held as D4 = ceil(D/4) vec4s (zero padded): far fewer dynamically indexed
// private elements, which llvmpipe handles badly.
struct P { b: u32, h: u32, lq: u32, lk: u32, has_bias: u32, scale: f32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> k: array<f32>;
@group(0) @binding(3) var<storage, read> v: array<f32>;
@group(0) @binding(4) var<storage, read> bias: array<f32>;
@group(0) @binding(5) var<storage, read_write> o: array<f32>;
@group(0) @binding(6) var<storage, read_write> lse: array<f32>;
const D4: u32 = (D + 3u) / 4u;
var<workgroup> ks: array<vec4<f32>, KT * D4>;
var<workgroup> vs: array<vec4<f32>, KT * D4>;
fn ld4q(base: u32, c4: u32) -> vec4<f32> {
    var r = vec4<f32>(0.0);
    for (var c = 0u; c < 4u; c++) { if (c4 * 4u + c < D) { r[c] = q[base + c4 * 4u + c]; } }
    return r;
}
fn ld4k(base: u32, c4: u32) -> vec4<f32> {
    var r = vec4<f32>(0.0);
    for (var c = 0u; c < 4u; c++) { if (c4 * 4u + c < D) { r[c] = k[base + c4 * 4u + c]; } }
    return r;
}
fn ld4v(base: u32, c4: u32) -> vec4<f32> {
    var r = vec4<f32>(0.0);
    for (var c = 0u; c < 4u; c++) { if (c4 * 4u + c < D) { r[c] = v[base + c4 * 4u + c]; } }
    return r;
}
@compute @workgroup_size(64)
fn fwd(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let bh = wid.y;
    let bi = bh / p.h;
    let hi = bh % p.h;
    let qi = wid.x * 64u + lid;
    let qc = min(qi, p.lq - 1u);
    let hd = p.h * D;
    let qbase = (bi * p.lq + qc) * hd + hi * D;
    var qv: array<vec4<f32>, D4>;
    var acc: array<vec4<f32>, D4>;
    for (var d = 0u; d < D4; d++) { qv[d] = ld4q(qbase, d) * p.scale; acc[d] = vec4<f32>(0.0); }
    var m = -3.0e38;
    var l = 0.0;
    for (var k0 = 0u; k0 < p.lk; k0 += KT) {
        for (var e = lid; e < KT * D4; e += 64u) {
            let kj = k0 + e / D4;
            if (kj < p.lk) {
                let g = (bi * p.lk + kj) * hd + hi * D;
                ks[e] = ld4k(g, e % D4);
                vs[e] = ld4v(g, e % D4);
            }
        }
        workgroupBarrier();
        let kn = min(KT, p.lk - k0);
        for (var j = 0u; j < kn; j++) {
            var s4 = vec4<f32>(0.0);
            for (var d = 0u; d < D4; d++) { s4 += qv[d] * ks[j * D4 + d]; }
            var s = s4.x + s4.y + s4.z + s4.w;
            if (p.has_bias != 0u) { s += bias[bi * p.lk + k0 + j]; }
            if (s > m) {
                let corr = exp(m - s);
                l *= corr;
                for (var d = 0u; d < D4; d++) { acc[d] *= corr; }
                m = s;
            }
            let pj = exp(s - m);
            l += pj;
            for (var d = 0u; d < D4; d++) { acc[d] += pj * vs[j * D4 + d]; }
        }
        workgroupBarrier();
    }
    if (qi < p.lq) {
        let inv = 1.0 / l;
        for (var d = 0u; d < D; d++) { o[qbase + d] = acc[d / 4u][d % 4u] * inv; }
        lse[bh * p.lq + qi] = m + log(l);
    }
}

// @section bwd_dq
// di_i = dO_i·O_i; dq_i = scale·Σ_j p_ij (dO_i·v_j − di_i) k_j, p_ij = exp(s_ij − lse_i).
struct P { b: u32, h: u32, lq: u32, lk: u32, has_bias: u32, scale: f32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> k: array<f32>;
@group(0) @binding(3) var<storage, read> v: array<f32>;
@group(0) @binding(4) var<storage, read> bias: array<f32>;
@group(0) @binding(5) var<storage, read> o: array<f32>;
@group(0) @binding(6) var<storage, read> dout: array<f32>;
@group(0) @binding(7) var<storage, read> lse: array<f32>;
@group(0) @binding(8) var<storage, read_write> di: array<f32>;
@group(0) @binding(9) var<storage, read_write> dq: array<f32>;
var<workgroup> ks: array<f32, KT * D>;
var<workgroup> vs: array<f32, KT * D>;
@compute @workgroup_size(64)
fn bwd_dq(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let bh = wid.y;
    let bi = bh / p.h;
    let hi = bh % p.h;
    let qi = wid.x * 64u + lid;
    let qc = min(qi, p.lq - 1u);
    let hd = p.h * D;
    let qbase = (bi * p.lq + qc) * hd + hi * D;
    var qv: array<f32, D>;
    var dov: array<f32, D>;
    var acc: array<f32, D>;
    var dsum = 0.0;
    for (var d = 0u; d < D; d++) {
        qv[d] = q[qbase + d] * p.scale;
        dov[d] = dout[qbase + d];
        dsum += dov[d] * o[qbase + d];
        acc[d] = 0.0;
    }
    let ls = lse[bh * p.lq + qc];
    for (var k0 = 0u; k0 < p.lk; k0 += KT) {
        for (var e = lid; e < KT * D; e += 64u) {
            let kj = k0 + e / D;
            if (kj < p.lk) {
                let g = (bi * p.lk + kj) * hd + hi * D + e % D;
                ks[e] = k[g];
                vs[e] = v[g];
            }
        }
        workgroupBarrier();
        let kn = min(KT, p.lk - k0);
        for (var j = 0u; j < kn; j++) {
            var s = 0.0;
            var dp = 0.0;
            for (var d = 0u; d < D; d++) {
                s += qv[d] * ks[j * D + d];
                dp += dov[d] * vs[j * D + d];
            }
            if (p.has_bias != 0u) { s += bias[bi * p.lk + k0 + j]; }
            let ds = exp(s - ls) * (dp - dsum);
            for (var d = 0u; d < D; d++) { acc[d] += ds * ks[j * D + d]; }
        }
        workgroupBarrier();
    }
    if (qi < p.lq) {
        for (var d = 0u; d < D; d++) { dq[qbase + d] = acc[d] * p.scale; }
        di[bh * p.lq + qi] = dsum;
    }
}

// @section bwd_dkdv
// dv_j = Σ_i p_ij dO_i; dk_j = Σ_i p_ij (dO_i·v_j − di_i)·scale·q_i.
struct P { b: u32, h: u32, lq: u32, lk: u32, has_bias: u32, scale: f32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> k: array<f32>;
@group(0) @binding(3) var<storage, read> v: array<f32>;
@group(0) @binding(4) var<storage, read> bias: array<f32>;
@group(0) @binding(5) var<storage, read> dout: array<f32>;
@group(0) @binding(6) var<storage, read> lse: array<f32>;
@group(0) @binding(7) var<storage, read> di: array<f32>;
@group(0) @binding(8) var<storage, read_write> dk: array<f32>;
@group(0) @binding(9) var<storage, read_write> dv: array<f32>;
var<workgroup> qs: array<f32, KT * D>;
var<workgroup> dos: array<f32, KT * D>;
var<workgroup> ls: array<f32, KT>;
var<workgroup> dis: array<f32, KT>;
@compute @workgroup_size(64)
fn bwd_dkdv(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let bh = wid.y;
    let bi = bh / p.h;
    let hi = bh % p.h;
    let kj = wid.x * 64u + lid;
    let kc = min(kj, p.lk - 1u);
    let hd = p.h * D;
    let kbase = (bi * p.lk + kc) * hd + hi * D;
    var kv: array<f32, D>;
    var vv: array<f32, D>;
    var ak: array<f32, D>;
    var av: array<f32, D>;
    for (var d = 0u; d < D; d++) { kv[d] = k[kbase + d]; vv[d] = v[kbase + d]; ak[d] = 0.0; av[d] = 0.0; }
    var bj = 0.0;
    if (p.has_bias != 0u) { bj = bias[bi * p.lk + kc]; }
    for (var i0 = 0u; i0 < p.lq; i0 += KT) {
        for (var e = lid; e < KT * D; e += 64u) {
            let qi = i0 + e / D;
            if (qi < p.lq) {
                let g = (bi * p.lq + qi) * hd + hi * D + e % D;
                qs[e] = q[g] * p.scale;
                dos[e] = dout[g];
            }
        }
        for (var e = lid; e < KT; e += 64u) {
            if (i0 + e < p.lq) {
                ls[e] = lse[bh * p.lq + i0 + e];
                dis[e] = di[bh * p.lq + i0 + e];
            }
        }
        workgroupBarrier();
        let qn = min(KT, p.lq - i0);
        for (var i = 0u; i < qn; i++) {
            var s = 0.0;
            var dp = 0.0;
            for (var d = 0u; d < D; d++) {
                s += qs[i * D + d] * kv[d];
                dp += dos[i * D + d] * vv[d];
            }
            let pij = exp(s + bj - ls[i]);
            let ds = pij * (dp - dis[i]);
            for (var d = 0u; d < D; d++) {
                av[d] += pij * dos[i * D + d];
                ak[d] += ds * qs[i * D + d];
            }
        }
        workgroupBarrier();
    }
    if (kj < p.lk) {
        for (var d = 0u; d < D; d++) { dk[kbase + d] = ak[d]; dv[kbase + d] = av[d]; }
    }
}
