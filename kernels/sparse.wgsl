// Sparse family (stage 2): the neighbour-table submanifold 3³ conv as a gather-GEMM (forward and
// input gradient), row gather / unpool, segment pooling, per-sample GroupNorm, and
// variable-length multi-head attention over contiguous row segments.
//
// Index tensors are f32 holding integers (exact below 2²⁴): a neighbour table nbr [N, 27]
// (-1 = absent neighbour), row indices idx [R] (-1 = zero row), segment offsets off [S + 1]
// (segment s = rows off[s] .. off[s + 1]). An index outside its target is read as absent (the
// host cannot check device data without a read-back; the CPU reference returns an error).
// Weights and biases are u32 words: f32 bits, or two f16 halves per word when the host prepends
// `const W_F16 = true;` (B_F16 for the bias).

fn flat(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * 256u + lid;
}

// The integer an index tensor holds at `v`, or -1 when it is negative or not below `limit`.
fn index_of(v: f32, limit: u32) -> i32 {
    if (v < 0.0) { return -1; }
    let q = u32(v);
    if (q >= limit) { return -1; }
    return i32(q);
}

// @section conv
// y[p, o] = bias[o] + Σ_k Σ_j x[nbr[p, k], j] · w[o·s_out + k'·s_k + j·s_in], k' = k (or 26 − k
// with `flip`), over the present neighbours. Forward: x [N, Ci], w [Co, 27, Ci] (s_out = 27·Ci,
// s_k = Ci, s_in = 1). Input gradient: x = dy [N, Co], output width Ci, s_out = 1, s_k = Ci,
// s_in = 27·Ci, flip (the neighbour relation is symmetric: nbr[p, k] = q ⇔ nbr[q, 26 − k] = p).
// 64 rows × 64 outputs per 256-invocation workgroup, 4×4 per invocation, j in steps of 16
// through workgroup memory; a neighbour offset no row of the tile has is skipped.
// Grid: tiles_o · ceil(N / 64) workgroups, flattened.
struct P { n: u32, j: u32, o: u32, s_out: u32, s_k: u32, s_in: u32, flip: u32, has_bias: u32, tiles_o: u32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> nbr: array<f32>;
@group(0) @binding(3) var<storage, read> wt: array<u32>;
@group(0) @binding(4) var<storage, read> bias: array<u32>;
@group(0) @binding(5) var<storage, read_write> y: array<f32>;
fn ldw(i: u32) -> f32 {
    if (W_F16) { let v = unpack2x16float(wt[i >> 1u]); return select(v.x, v.y, (i & 1u) == 1u); }
    return bitcast<f32>(wt[i]);
}
fn ldb(i: u32) -> f32 {
    if (B_F16) { let v = unpack2x16float(bias[i >> 1u]); return select(v.x, v.y, (i & 1u) == 1u); }
    return bitcast<f32>(bias[i]);
}
var<workgroup> ta: array<f32, 1024>; // [16 j][64 rows]
var<workgroup> tb: array<f32, 1024>; // [16 j][64 outputs]
var<workgroup> rows: array<i32, 64>;
var<workgroup> live: u32;
@compute @workgroup_size(256)
fn conv(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let g = wid.x + wid.y * nwg.x;
    let r0 = (g / p.tiles_o) * 64u;
    let o0 = (g % p.tiles_o) * 64u;
    if (r0 >= p.n) { return; }
    let tr = (lid / 16u) * 4u;
    let tc = (lid % 16u) * 4u;
    var acc: array<f32, 16>;
    for (var q = 0u; q < 16u; q++) { acc[q] = 0.0; }
    for (var k = 0u; k < 27u; k++) {
        if (lid < 64u) {
            var q = -1;
            if (r0 + lid < p.n) { q = index_of(nbr[(r0 + lid) * 27u + k], p.n); }
            rows[lid] = q;
        }
        workgroupBarrier();
        if (lid == 0u) {
            var a = 0u;
            for (var i = 0u; i < 64u; i++) { if (rows[i] >= 0) { a = 1u; } }
            live = a;
        }
        if (workgroupUniformLoad(&live) == 0u) { continue; }
        let kw = select(k, 26u - k, p.flip != 0u);
        for (var j0 = 0u; j0 < p.j; j0 += 16u) {
            for (var e = 0u; e < 4u; e++) {
                let idx = lid + e * 256u;
                let jj = j0 + idx / 64u;
                let ii = idx % 64u;
                let q = rows[ii];
                var av = 0.0;
                if (q >= 0 && jj < p.j) { av = x[u32(q) * p.j + jj]; }
                ta[idx] = av;
                let go = o0 + ii;
                var bv = 0.0;
                if (go < p.o && jj < p.j) { bv = ldw(go * p.s_out + kw * p.s_k + jj * p.s_in); }
                tb[idx] = bv;
            }
            workgroupBarrier();
            for (var kk = 0u; kk < 16u; kk++) {
                let a0 = ta[kk * 64u + tr];
                let a1 = ta[kk * 64u + tr + 1u];
                let a2 = ta[kk * 64u + tr + 2u];
                let a3 = ta[kk * 64u + tr + 3u];
                let b0 = tb[kk * 64u + tc];
                let b1 = tb[kk * 64u + tc + 1u];
                let b2 = tb[kk * 64u + tc + 2u];
                let b3 = tb[kk * 64u + tc + 3u];
                acc[0] += a0 * b0; acc[1] += a0 * b1; acc[2] += a0 * b2; acc[3] += a0 * b3;
                acc[4] += a1 * b0; acc[5] += a1 * b1; acc[6] += a1 * b2; acc[7] += a1 * b3;
                acc[8] += a2 * b0; acc[9] += a2 * b1; acc[10] += a2 * b2; acc[11] += a2 * b3;
                acc[12] += a3 * b0; acc[13] += a3 * b1; acc[14] += a3 * b2; acc[15] += a3 * b3;
            }
            workgroupBarrier();
        }
    }
    for (var r = 0u; r < 4u; r++) {
        let gr = r0 + tr + r;
        if (gr >= p.n) { continue; }
        for (var c = 0u; c < 4u; c++) {
            let go = o0 + tc + c;
            if (go >= p.o) { continue; }
            var v = acc[r * 4u + c];
            if (p.has_bias != 0u) { v += ldb(go); }
            y[gr * p.o + go] = v;
        }
    }
}

// @section gather
// y[r, c] = x[idx[r], c] (0 where idx[r] is absent). With `mean` (the downsample's adjoint),
// times 1/(count + 1) of that source row, count = off[q + 1] − off[q].
// One invocation per output element.
struct P { rows: u32, c: u32, src_rows: u32, mean: u32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> idx: array<f32>;
@group(0) @binding(3) var<storage, read> off: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
@compute @workgroup_size(256)
fn gather(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let i = flat(wid, nwg, lid);
    if (i >= p.rows * p.c) { return; }
    let r = i / p.c;
    let ch = i % p.c;
    let q = index_of(idx[r], p.src_rows);
    var v = 0.0;
    if (q >= 0) {
        let qu = u32(q);
        v = x[qu * p.c + ch];
        if (p.mean != 0u) {
            let o0 = u32(off[qu]);
            let cnt = max(u32(off[qu + 1u]), o0) - o0;
            v = v * (1.0 / f32(cnt + 1u));
        }
    }
    y[i] = v;
}

// @section pool
// y[s, c] = Σ_{m ∈ off[s] .. off[s + 1]} x[members[m], c], with `mean` times 1/(count + 1)
// (upstream's SparseDownsample "mean", which counts the zero it starts from). Without `mean`:
// the backward of the nearest upsampling. One invocation per output element.
struct P { segs: u32, c: u32, src_rows: u32, mean: u32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> off: array<f32>;
@group(0) @binding(3) var<storage, read> members: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
@compute @workgroup_size(256)
fn pool(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let i = flat(wid, nwg, lid);
    if (i >= p.segs * p.c) { return; }
    let s = i / p.c;
    let ch = i % p.c;
    let a = u32(off[s]);
    let b = max(u32(off[s + 1u]), a);
    var acc = 0.0;
    for (var m = a; m < b; m++) {
        let f = index_of(members[m], p.src_rows);
        if (f >= 0) { acc += x[u32(f) * p.c + ch]; }
    }
    if (p.mean != 0u) { acc = acc * (1.0 / f32(b - a + 1u)); }
    y[i] = acc;
}

// @section gn_stats
// Per (sample s, group g): mean and 1/√(var + eps) over rows off[s] .. off[s + 1] and the
// group's C/G channels (two passes, biased variance) → stats[2·(s·G + g) + {0, 1}].
// One 64-invocation workgroup per (sample, group).
struct P { segs: u32, c: u32, groups: u32, eps: f32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> off: array<f32>;
@group(0) @binding(3) var<storage, read_write> stats: array<f32>;
var<workgroup> red: array<f32, 64>;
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
@compute @workgroup_size(64)
fn gn_stats(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_index) lid: u32) {
    let sg = wid.x + wid.y * nwg.x;
    if (sg >= p.segs * p.groups) { return; }
    let s = sg / p.groups;
    let g = sg % p.groups;
    let cg = p.c / p.groups;
    let r0 = u32(off[s]);
    let len = (max(u32(off[s + 1u]), r0) - r0) * cg;
    var acc = 0.0;
    for (var e = lid; e < len; e += 64u) {
        acc += x[(r0 + e / cg) * p.c + g * cg + e % cg];
    }
    let cnt = f32(max(len, 1u));
    let mean = wg_sum(lid, acc) / cnt;
    var v = 0.0;
    for (var e = lid; e < len; e += 64u) {
        let d = x[(r0 + e / cg) * p.c + g * cg + e % cg] - mean;
        v += d * d;
    }
    let vr = wg_sum(lid, v) / cnt;
    if (lid == 0u) {
        stats[2u * sg] = mean;
        stats[2u * sg + 1u] = 1.0 / sqrt(vr + p.eps);
    }
}

// @section gn_apply
// y[r, c] = (x[r, c] − mean)·rstd·w[c] + b[c] with the (sample of r, group of c) statistics.
// One invocation per element.
struct P { n: u32, c: u32, groups: u32, segs: u32, has_w: u32, has_b: u32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> off: array<f32>;
@group(0) @binding(3) var<storage, read> stats: array<f32>;
@group(0) @binding(4) var<storage, read> w: array<u32>;
@group(0) @binding(5) var<storage, read> b: array<u32>;
@group(0) @binding(6) var<storage, read_write> y: array<f32>;
fn ldw(i: u32) -> f32 {
    if (W_F16) { let v = unpack2x16float(w[i >> 1u]); return select(v.x, v.y, (i & 1u) == 1u); }
    return bitcast<f32>(w[i]);
}
fn ldb(i: u32) -> f32 {
    if (B_F16) { let v = unpack2x16float(b[i >> 1u]); return select(v.x, v.y, (i & 1u) == 1u); }
    return bitcast<f32>(b[i]);
}
// The segment of row r: the last s in 0..segs with off[s] <= r (off non-decreasing).
fn find_segment(r: u32, segs: u32) -> u32 {
    var lo = 0u;
    var hi = segs;
    while (hi - lo > 1u) {
        let mid = (lo + hi) / 2u;
        if (u32(off[mid]) <= r) { lo = mid; } else { hi = mid; }
    }
    return lo;
}
@compute @workgroup_size(256)
fn gn_apply(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_index) lid: u32) {
    let i = flat(wid, nwg, lid);
    if (i >= p.n * p.c) { return; }
    let r = i / p.c;
    let ch = i % p.c;
    let s = find_segment(r, p.segs);
    if (r < u32(off[s]) || r >= u32(off[s + 1u])) { y[i] = 0.0; return; }
    let sg = s * p.groups + ch / (p.c / p.groups);
    var v = (x[i] - stats[2u * sg]) * stats[2u * sg + 1u];
    if (p.has_w != 0u) { v = v * ldw(ch); }
    if (p.has_b != 0u) { v = v + ldb(ch); }
    y[i] = v;
}

// @section seg_attn
// out[r, h] = softmax_j(q[r, h]·k[j, h]·scale)·v[j, h] over the keys j of r's segment, online
// softmax in f32. One invocation per (row, head); the host prepends `const D: u32` (head dim).
struct P { n: u32, heads: u32, segs: u32, scale: f32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> k: array<f32>;
@group(0) @binding(3) var<storage, read> v: array<f32>;
@group(0) @binding(4) var<storage, read> off: array<f32>;
@group(0) @binding(5) var<storage, read_write> o: array<f32>;
// The segment of row r: the last s in 0..segs with off[s] <= r (off non-decreasing).
fn find_segment(r: u32, segs: u32) -> u32 {
    var lo = 0u;
    var hi = segs;
    while (hi - lo > 1u) {
        let mid = (lo + hi) / 2u;
        if (u32(off[mid]) <= r) { lo = mid; } else { hi = mid; }
    }
    return lo;
}
@compute @workgroup_size(64)
fn seg_attn(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_index) lid: u32) {
    let i = (wid.x + wid.y * nwg.x) * 64u + lid;
    if (i >= p.n * p.heads) { return; }
    let r = i / p.heads;
    let h = i % p.heads;
    let c = p.heads * D;
    let s = find_segment(r, p.segs);
    let a = u32(off[s]);
    let b = min(u32(off[s + 1u]), p.n);
    var qv: array<f32, D>;
    var acc: array<f32, D>;
    let qb = r * c + h * D;
    for (var d = 0u; d < D; d++) { qv[d] = q[qb + d] * p.scale; acc[d] = 0.0; }
    var m = -3.4e38;
    var l = 0.0;
    for (var j = a; j < b; j++) {
        let kb = j * c + h * D;
        var sc = 0.0;
        for (var d = 0u; d < D; d++) { sc += qv[d] * k[kb + d]; }
        let mn = max(m, sc);
        let corr = exp(m - mn);
        let e = exp(sc - mn);
        l = l * corr + e;
        for (var d = 0u; d < D; d++) { acc[d] = acc[d] * corr + e * v[kb + d]; }
        m = mn;
    }
    let inv = select(0.0, 1.0 / l, l > 0.0);
    for (var d = 0u; d < D; d++) { o[qb + d] = acc[d] * inv; }
}
