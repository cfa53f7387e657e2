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
// Head vectors as D4 vec4s (see fwd: plain f32 arrays of D ≥ 48 went wrong on llvmpipe).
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
const D4: u32 = (D + 3u) / 4u;
var<workgroup> ks: array<vec4<f32>, KT * D4>;
var<workgroup> vs: array<vec4<f32>, KT * D4>;
fn ld4(which: u32, base: u32, c4: u32) -> vec4<f32> {
    var r = vec4<f32>(0.0);
    for (var c = 0u; c < 4u; c++) {
        if (c4 * 4u + c < D) {
            let i = base + c4 * 4u + c;
            switch which {
                case 0u: { r[c] = q[i]; }
                case 1u: { r[c] = k[i]; }
                case 2u: { r[c] = v[i]; }
                case 3u: { r[c] = o[i]; }
                default: { r[c] = dout[i]; }
            }
        }
    }
    return r;
}
@compute @workgroup_size(64)
fn bwd_dq(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let bh = wid.y;
    let bi = bh / p.h;
    let hi = bh % p.h;
    let qi = wid.x * 64u + lid;
    let qc = min(qi, p.lq - 1u);
    let hd = p.h * D;
    let qbase = (bi * p.lq + qc) * hd + hi * D;
    var qv: array<vec4<f32>, D4>;
    var dov: array<vec4<f32>, D4>;
    var acc: array<vec4<f32>, D4>;
    var dsum4 = vec4<f32>(0.0);
    for (var d = 0u; d < D4; d++) {
        qv[d] = ld4(0u, qbase, d) * p.scale;
        dov[d] = ld4(4u, qbase, d);
        dsum4 += dov[d] * ld4(3u, qbase, d);
        acc[d] = vec4<f32>(0.0);
    }
    let dsum = dsum4.x + dsum4.y + dsum4.z + dsum4.w;
    let ls = lse[bh * p.lq + qc];
    for (var k0 = 0u; k0 < p.lk; k0 += KT) {
        for (var e = lid; e < KT * D4; e += 64u) {
            let kj = k0 + e / D4;
            if (kj < p.lk) {
                let g = (bi * p.lk + kj) * hd + hi * D;
                ks[e] = ld4(1u, g, e % D4);
                vs[e] = ld4(2u, g, e % D4);
            }
        }
        workgroupBarrier();
        let kn = min(KT, p.lk - k0);
        for (var j = 0u; j < kn; j++) {
            var s4 = vec4<f32>(0.0);
            var dp4 = vec4<f32>(0.0);
            for (var d = 0u; d < D4; d++) {
                s4 += qv[d] * ks[j * D4 + d];
                dp4 += dov[d] * vs[j * D4 + d];
            }
            var s = s4.x + s4.y + s4.z + s4.w;
            let dp = dp4.x + dp4.y + dp4.z + dp4.w;
            if (p.has_bias != 0u) { s += bias[bi * p.lk + k0 + j]; }
            let ds = exp(s - ls) * (dp - dsum);
            for (var d = 0u; d < D4; d++) { acc[d] += ds * ks[j * D4 + d]; }
        }
        workgroupBarrier();
    }
    if (qi < p.lq) {
        for (var d = 0u; d < D; d++) { dq[qbase + d] = acc[d / 4u][d % 4u] * p.scale; }
        di[bh * p.lq + qi] = dsum;
    }
}

// @section bwd_dkdv
// dv_j = Σ_i p_ij dO_i; dk_j = Σ_i p_ij (dO_i·v_j − di_i)·scale·q_i. Head vectors as vec4s.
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
const D4: u32 = (D + 3u) / 4u;
var<workgroup> qs: array<vec4<f32>, KT * D4>;
var<workgroup> dos: array<vec4<f32>, KT * D4>;
var<workgroup> ls: array<f32, KT>;
var<workgroup> dis: array<f32, KT>;
fn ld4(which: u32, base: u32, c4: u32) -> vec4<f32> {
    var r = vec4<f32>(0.0);
    for (var c = 0u; c < 4u; c++) {
        if (c4 * 4u + c < D) {
            let i = base + c4 * 4u + c;
            switch which {
                case 0u: { r[c] = q[i]; }
                case 1u: { r[c] = k[i]; }
                case 2u: { r[c] = v[i]; }
                default: { r[c] = dout[i]; }
            }
        }
    }
    return r;
}
@compute @workgroup_size(64)
fn bwd_dkdv(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let bh = wid.y;
    let bi = bh / p.h;
    let hi = bh % p.h;
    let kj = wid.x * 64u + lid;
    let kc = min(kj, p.lk - 1u);
    let hd = p.h * D;
    let kbase = (bi * p.lk + kc) * hd + hi * D;
    var kv: array<vec4<f32>, D4>;
    var vv: array<vec4<f32>, D4>;
    var ak: array<vec4<f32>, D4>;
    var av: array<vec4<f32>, D4>;
    for (var d = 0u; d < D4; d++) {
        kv[d] = ld4(1u, kbase, d);
        vv[d] = ld4(2u, kbase, d);
        ak[d] = vec4<f32>(0.0);
        av[d] = vec4<f32>(0.0);
    }
    var bj = 0.0;
    if (p.has_bias != 0u) { bj = bias[bi * p.lk + kc]; }
    for (var i0 = 0u; i0 < p.lq; i0 += KT) {
        for (var e = lid; e < KT * D4; e += 64u) {
            let qi = i0 + e / D4;
            if (qi < p.lq) {
                let g = (bi * p.lq + qi) * hd + hi * D;
                qs[e] = ld4(0u, g, e % D4) * p.scale;
                dos[e] = ld4(3u, g, e % D4);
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
            var s4 = vec4<f32>(0.0);
            var dp4 = vec4<f32>(0.0);
            for (var d = 0u; d < D4; d++) {
                s4 += qs[i * D4 + d] * kv[d];
                dp4 += dos[i * D4 + d] * vv[d];
            }
            let s = s4.x + s4.y + s4.z + s4.w;
            let dp = dp4.x + dp4.y + dp4.z + dp4.w;
            let pij = exp(s + bj - ls[i]);
            let ds = pij * (dp - dis[i]);
            for (var d = 0u; d < D4; d++) {
                av[d] += pij * dos[i * D4 + d];
                ak[d] += ds * qs[i * D4 + d];
            }
        }
        workgroupBarrier();
    }
    if (kj < p.lk) {
        for (var d = 0u; d < D; d++) {
            dk[kbase + d] = ak[d / 4u][d % 4u];
            dv[kbase + d] = av[d / 4u][d % 4u];
        }
    }
}
