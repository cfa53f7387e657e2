// Elementwise family: binary ops with suffix broadcast, scale, activations and their
// derivatives, adaLN modulate / gated residual (and their input gradients), and dot partial sums.
// Each `// @section` is one entry point with its own bindings; binding 0 is the uniform P.
// Flat workgroup index: wid.x + wid.y * nwg.x (the host splits large grids over x and y).

const WG: u32 = 256u;

fn flat(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * WG + lid;
}

// @section binary
// y[i] = op(a[i], b[i % nb]); op 0: a + b, 1: alpha·a + beta·b, 2: a·b
struct P { n: u32, nb: u32, op: u32, alpha: f32, beta: f32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
@compute @workgroup_size(256)
fn binary(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let i = flat(wid, nwg, lid);
    if (i >= p.n) { return; }
    let av = a[i];
    let bv = b[i % p.nb];
    var r: f32;
    switch p.op {
        case 0u: { r = av + bv; }
        case 1u: { r = p.alpha * av + p.beta * bv; }
        default: { r = av * bv; }
    }
    y[i] = r;
}

// @section scale
struct P { n: u32, s: f32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
@compute @workgroup_size(256)
fn scale(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let i = flat(wid, nwg, lid);
    if (i >= p.n) { return; }
    y[i] = x[i] * p.s;
}

// @section act
struct P { n: u32, act: u32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
@compute @workgroup_size(256)
fn act(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
       @builtin(local_invocation_index) lid: u32) {
    let i = flat(wid, nwg, lid);
    if (i >= p.n) { return; }
    y[i] = act_f(p.act, x[i]);
}

// @section act_backward
// y = dy · act'(x)
struct P { n: u32, act: u32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> dy: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
@compute @workgroup_size(256)
fn act_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) lid: u32) {
    let i = flat(wid, nwg, lid);
    if (i >= p.n) { return; }
    y[i] = dy[i] * act_d(p.act, x[i]);
}

// @section bcast
// x, h [B, L, C]; s, t [B, C]. mode 0: x·(1 + s) + t (modulate), 1: x·(1 + s),
// 2: x + s ⊙ h (gated residual), 3: s ⊙ x (gate backward).
struct P { n: u32, lc: u32, c: u32, mode: u32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> s: array<f32>;
@group(0) @binding(3) var<storage, read> t: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
@compute @workgroup_size(256)
fn bcast(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let i = flat(wid, nwg, lid);
    if (i >= p.n) { return; }
    let j = (i / p.lc) * p.c + i % p.c;
    let xv = x[i];
    let sv = s[j];
    var r: f32;
    switch p.mode {
        case 0u: { r = xv * (1.0 + sv) + t[j]; }
        case 1u: { r = xv * (1.0 + sv); }
        case 2u: { r = xv + sv * t[i]; }
        default: { r = sv * xv; }
    }
    y[i] = r;
}

// @section dot
// partial[g] = Σ a[i]·b[i] over a grid-stride share of the G = nwg.x workgroups.
struct P { n: u32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> part: array<f32>;
var<workgroup> red: array<f32, 256>;
@compute @workgroup_size(256)
fn dot(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
       @builtin(local_invocation_index) lid: u32) {
    var acc = 0.0;
    let stride = nwg.x * WG;
    for (var i = wid.x * WG + lid; i < p.n; i += stride) {
        acc += a[i] * b[i];
    }
    red[lid] = acc;
    workgroupBarrier();
    for (var s = 128u; s > 0u; s >>= 1u) {
        if (lid < s) { red[lid] += red[lid + s]; }
        workgroupBarrier();
    }
    if (lid == 0u) { part[wid.x] = red[0]; }
}
