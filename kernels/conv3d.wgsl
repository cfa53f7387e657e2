// Conv3d family: direct convolution (one invocation per output), input gradient (one per input
// element), weight gradient (one 64-invocation workgroup per weight, reducing over batch and
// space), bias gradient, and the factor-2 pixel (un)shuffle. The host prepends
// `const K: i32` (kernel), `const S: i32` (stride), `const PAD: i32`, W_F16 and B_F16.
// x [B, Ci, D, H, W], w [Co, Ci, K, K, K], y [B, Co, OD, OH, OW].

fn flat(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * 256u + lid;
}

struct P { b: u32, ci: u32, co: u32, d: u32, h: u32, w: u32, od: u32, oh: u32, ow: u32, has_bias: u32, n: u32 }

// @section fwd
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> wt: array<u32>;
@group(0) @binding(3) var<storage, read> bias: array<u32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
fn ldw(i: u32) -> f32 {
    if (W_F16) { let v = unpack2x16float(wt[i >> 1u]); return select(v.x, v.y, (i & 1u) == 1u); }
    return bitcast<f32>(wt[i]);
}
fn ldb(i: u32) -> f32 {
    if (B_F16) { let v = unpack2x16float(bias[i >> 1u]); return select(v.x, v.y, (i & 1u) == 1u); }
    return bitcast<f32>(bias[i]);
}
@compute @workgroup_size(256)
fn fwd(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
       @builtin(local_invocation_index) lid: u32) {
    let o = flat(wid, nwg, lid);
    if (o >= p.n) { return; }
    let ox = i32(o % p.ow);
    var t = o / p.ow;
    let oy = i32(t % p.oh);
    t /= p.oh;
    let oz = i32(t % p.od);
    t /= p.od;
    let c = t % p.co;
    let bi = t / p.co;
    var acc = 0.0;
    if (p.has_bias != 0u) { acc = ldb(c); }
    let hw = p.h * p.w;
    let kk = u32(K * K * K);
    for (var ci = 0u; ci < p.ci; ci++) {
        let xb = (bi * p.ci + ci) * p.d * hw;
        let wb = (c * p.ci + ci) * kk;
        for (var kz = 0; kz < K; kz++) {
            let iz = oz * S + kz - PAD;
            if (iz < 0 || iz >= i32(p.d)) { continue; }
            for (var ky = 0; ky < K; ky++) {
                let iy = oy * S + ky - PAD;
                if (iy < 0 || iy >= i32(p.h)) { continue; }
                for (var kx = 0; kx < K; kx++) {
                    let ix = ox * S + kx - PAD;
                    if (ix < 0 || ix >= i32(p.w)) { continue; }
                    acc += x[xb + u32(iz) * hw + u32(iy) * p.w + u32(ix)]
                        * ldw(wb + u32((kz * K + ky) * K + kx));
                }
            }
        }
    }
    y[o] = acc;
}

// @section bwd_in
// dx[b, ci, z, y, x] = Σ_co Σ_taps w[co, ci, t]·dy[b, co, o] over outputs o with o·S + t − PAD = z.
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> dy: array<f32>;
@group(0) @binding(2) var<storage, read> wt: array<u32>;
@group(0) @binding(3) var<storage, read_write> dx: array<f32>;
fn ldw(i: u32) -> f32 {
    if (W_F16) { let v = unpack2x16float(wt[i >> 1u]); return select(v.x, v.y, (i & 1u) == 1u); }
    return bitcast<f32>(wt[i]);
}
@compute @workgroup_size(256)
fn bwd_in(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let i = flat(wid, nwg, lid);
    if (i >= p.n) { return; }
    let xx = i32(i % p.w);
    var t = i / p.w;
    let yy = i32(t % p.h);
    t /= p.h;
    let zz = i32(t % p.d);
    t /= p.d;
    let ci = t % p.ci;
    let bi = t / p.ci;
    let ohw = p.oh * p.ow;
    let kk = u32(K * K * K);
    var acc = 0.0;
    for (var kz = 0; kz < K; kz++) {
        let tz = zz + PAD - kz;
        if (tz < 0 || tz % S != 0 || tz / S >= i32(p.od)) { continue; }
        for (var ky = 0; ky < K; ky++) {
            let ty = yy + PAD - ky;
            if (ty < 0 || ty % S != 0 || ty / S >= i32(p.oh)) { continue; }
            for (var kx = 0; kx < K; kx++) {
                let tx = xx + PAD - kx;
                if (tx < 0 || tx % S != 0 || tx / S >= i32(p.ow)) { continue; }
                let off = u32(tz / S) * ohw + u32(ty / S) * p.ow + u32(tx / S);
                let tap = u32((kz * K + ky) * K + kx);
                for (var co = 0u; co < p.co; co++) {
                    acc += dy[(bi * p.co + co) * p.od * ohw + off] * ldw((co * p.ci + ci) * kk + tap);
                }
            }
        }
    }
    dx[i] = acc;
}

// @section bwd_w
// dw[co, ci, t] = Σ_b Σ_o dy[b, co, o]·x[b, ci, o·S + t − PAD]; one workgroup per weight.
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> dy: array<f32>;
@group(0) @binding(2) var<storage, read> x: array<f32>;
@group(0) @binding(3) var<storage, read_write> dw: array<f32>;
var<workgroup> red: array<f32, 64>;
@compute @workgroup_size(64)
fn bwd_w(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let e = wid.x + wid.y * nwg.x;
    let kk = u32(K * K * K);
    if (e >= p.co * p.ci * kk) { return; }
    let tap = i32(e % kk);
    let ci = (e / kk) % p.ci;
    let co = e / (kk * p.ci);
    let kx = tap % K;
    let ky = (tap / K) % K;
    let kz = tap / (K * K);
    let osz = p.od * p.oh * p.ow;
    let hw = p.h * p.w;
    var acc = 0.0;
    for (var j = lid; j < p.b * osz; j += 64u) {
        let bi = j / osz;
        let o = j % osz;
        let ox = i32(o % p.ow);
        let oy = i32((o / p.ow) % p.oh);
        let oz = i32(o / (p.ow * p.oh));
        let iz = oz * S + kz - PAD;
        let iy = oy * S + ky - PAD;
        let ix = ox * S + kx - PAD;
        if (iz < 0 || iz >= i32(p.d) || iy < 0 || iy >= i32(p.h) || ix < 0 || ix >= i32(p.w)) { continue; }
        acc += dy[(bi * p.co + co) * osz + o] * x[(bi * p.ci + ci) * p.d * hw + u32(iz) * hw + u32(iy) * p.w + u32(ix)];
    }
    red[lid] = acc;
    workgroupBarrier();
    for (var s = 32u; s > 0u; s >>= 1u) {
        if (lid < s) { red[lid] += red[lid + s]; }
        workgroupBarrier();
    }
    if (lid == 0u) { dw[e] = red[0]; }
}

// @section bwd_b
// db[co] = Σ_b Σ_o dy[b, co, o]; one workgroup per output channel.
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> dy: array<f32>;
@group(0) @binding(2) var<storage, read_write> db: array<f32>;
var<workgroup> red: array<f32, 64>;
@compute @workgroup_size(64)
fn bwd_b(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let co = wid.x + wid.y * nwg.x;
    if (co >= p.co) { return; }
    let osz = p.od * p.oh * p.ow;
    var acc = 0.0;
    for (var j = lid; j < p.b * osz; j += 64u) {
        acc += dy[((j / osz) * p.co + co) * osz + j % osz];
    }
    red[lid] = acc;
    workgroupBarrier();
    for (var s = 32u; s > 0u; s >>= 1u) {
        if (lid < s) { red[lid] += red[lid + s]; }
        workgroupBarrier();
    }
    if (lid == 0u) { db[co] = red[0]; }
}

// @section shuffle
// small [B, 8C, D, H, W] ↔ big [B, C, 2D, 2H, 2W]; channel c·8 + sx·4 + sy·2 + sz ↔ voxel
// (2d + sx, 2h + sy, 2w + sz). dir 0: big = shuffle(small); dir 1: small = unshuffle(big).
struct Q { n: u32, c: u32, d: u32, h: u32, w: u32, dir: u32 }
@group(0) @binding(0) var<uniform> q: Q;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;
@compute @workgroup_size(256)
fn shuffle(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32) {
    let i = flat(wid, nwg, lid);
    if (i >= q.n) { return; }
    let xw = i % q.w;
    var t = i / q.w;
    let yh = t % q.h;
    t /= q.h;
    let zd = t % q.d;
    t /= q.d;
    let c8 = t % (8u * q.c);
    let bi = t / (8u * q.c);
    let c = c8 / 8u;
    let s = c8 % 8u;
    let big = (((bi * q.c + c) * 2u * q.d + 2u * zd + s / 4u) * 2u * q.h + 2u * yh + (s / 2u) % 2u)
        * 2u * q.w + 2u * xw + s % 2u;
    if (q.dir == 0u) { dst[big] = src[i]; } else { dst[i] = src[big]; }
}
