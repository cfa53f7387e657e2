// Drag energies of contact guidance (see src/ops/guidance/mod.rs for the maths):
//   kind 0 (inverse cosine): D = 1 / (0.5·cos(x_i, y_j) + 0.5 + eps),
//                            cos = x·y / ((|x| + eps)(|y| + eps))
//   kind 1 (squared diff):   D = |x_i − y_j|²
// J = (1/P) Σ_p D, and dJ/dx gathered per x row over its pairs (no atomics).
// Index tensors hold integers as f32 (exact below 2^24).

struct Params {
    c: u32,      // channels per row
    p: u32,      // number of pairs
    u: u32,      // number of segments (distinct x rows)
    kind: u32,   // 0 = inverse cosine, 1 = squared difference
    eps: f32,
    inv_p: f32,
    n_partials: u32,
    _pad: u32,
}

// Shared bindings (binding 0 is the uniform block; each section declares its own output).
@group(0) @binding(0) var<uniform> prm: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> y: array<f32>;
@group(0) @binding(3) var<storage, read> pairs: array<f32>;

const WG: u32 = 256u;
var<workgroup> red: array<f32, 256>;


// (x·y, x·x, y·y) of rows i (of x) and j (of y)
fn dots(i: u32, j: u32) -> vec3<f32> {
    var acc = vec3<f32>(0.0);
    let c = prm.c;
    for (var k = 0u; k < c; k++) {
        let a = x[i * c + k];
        let b = y[j * c + k];
        acc += vec3<f32>(a * b, a * a, b * b);
    }
    return acc;
}

fn term(i: u32, j: u32) -> f32 {
    if (prm.kind == 1u) {
        var e = 0.0;
        for (var k = 0u; k < prm.c; k++) {
            let d = x[i * prm.c + k] - y[j * prm.c + k];
            e += d * d;
        }
        return e;
    }
    let d = dots(i, j);
    let den = (sqrt(d.y) + prm.eps) * (sqrt(d.z) + prm.eps);
    return 1.0 / (0.5 * d.x / den + 0.5 + prm.eps);
}

// @section energy_partial
@group(0) @binding(4) var<storage, read_write> out: array<f32>;
// Stage 1: out[g] = Σ of D over the pairs of workgroup g's stride.
@compute @workgroup_size(256)
fn energy_partial(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32,
                  @builtin(num_workgroups) nwg: vec3<u32>) {
    var s = 0.0;
    var p = wg.x * WG + li;
    let stride = nwg.x * WG;
    while (p < prm.p) {
        s += term(u32(pairs[2u * p]), u32(pairs[2u * p + 1u]));
        p += stride;
    }
    red[li] = s;
    workgroupBarrier();
    var w = WG / 2u;
    while (w > 0u) {
        if (li < w) { red[li] += red[li + w]; }
        workgroupBarrier();
        w = w / 2u;
    }
    if (li == 0u) { out[wg.x] = red[0]; }
}

// @section energy_final
// Stage 2 (one workgroup): out[0] = (Σ partials) / P, reading the partials as `x`.
@group(0) @binding(4) var<storage, read_write> out: array<f32>;
@compute @workgroup_size(256)
fn energy_final(@builtin(local_invocation_index) li: u32) {
    var s = 0.0;
    var i = li;
    while (i < prm.n_partials) {
        s += x[i];
        i += WG;
    }
    red[li] = s;
    workgroupBarrier();
    var w = WG / 2u;
    while (w > 0u) {
        if (li < w) { red[li] += red[li + w]; }
        workgroupBarrier();
        w = w / 2u;
    }
    if (li == 0u) { out[0] = red[0] * prm.inv_p; }
}

// @section grad_rows
@group(0) @binding(4) var<storage, read> segs: array<f32>;
@group(0) @binding(5) var<storage, read_write> out: array<f32>;
// One invocation per segment: writes the whole gradient row of its x row (out must be
// zero-filled beforehand for rows no pair touches).
@compute @workgroup_size(64)
fn grad_rows(@builtin(global_invocation_id) gid: vec3<u32>) {
    let s = gid.x;
    if (s >= prm.u) { return; }
    let i = u32(segs[3u * s]);
    let a = u32(segs[3u * s + 1u]);
    let b = u32(segs[3u * s + 2u]);
    let c = prm.c;
    for (var k = 0u; k < c; k++) { out[i * c + k] = 0.0; }
    for (var p = a; p < b; p++) {
        let j = u32(pairs[2u * p + 1u]);
        if (prm.kind == 1u) {
            for (var k = 0u; k < c; k++) {
                out[i * c + k] += prm.inv_p * 2.0 * (x[i * c + k] - y[j * c + k]);
            }
        } else {
            let d = dots(i, j);
            let nx = sqrt(d.y);
            let ny = sqrt(d.z);
            let den = (nx + prm.eps) * (ny + prm.eps);
            let dd = 1.0 / (0.5 * d.x / den + 0.5 + prm.eps);
            let ddc = -0.5 * dd * dd * prm.inv_p;
            var k2 = 0.0;
            if (nx > 0.0) { k2 = d.x / (nx * (nx + prm.eps) * (nx + prm.eps) * (ny + prm.eps)); }
            for (var k = 0u; k < c; k++) {
                out[i * c + k] += ddc * (y[j * c + k] / den - k2 * x[i * c + k]);
            }
        }
    }
}
