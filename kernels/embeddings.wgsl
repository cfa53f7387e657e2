// Embeddings family: the TRELLIS timestep embedding and the absolute 3D position embedding.

fn flat(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * 256u + lid;
}

// @section timestep
// y[i, j] = cos(t_i·f_j) for j < half, sin(t_i·f_(j−half)) for half ≤ j < 2·half, 0 after
// (odd dim); f_j = exp(−ln(1e4)·j/half) (rounded on the host), half = dim / 2.
struct P { n: u32, dim: u32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> t: array<f32>;
@group(0) @binding(2) var<storage, read> freqs: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
@compute @workgroup_size(256)
fn timestep(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_index) lid: u32) {
    let i = flat(wid, nwg, lid);
    if (i >= p.n * p.dim) { return; }
    let r = i / p.dim;
    let j = i % p.dim;
    let half = p.dim / 2u;
    if (j >= 2u * half) { y[i] = 0.0; return; }
    let k = select(j, j - half, j >= half);
    let a = t[r] * freqs[k];
    y[i] = select(cos(a), sin(a), j >= half);
}

// @section abs_pos
// token n ↔ (n / res², (n / res) % res, n % res); per axis a: fd sines sin(p_a·f_j) then fd cosines,
// f_j = 1 / 10000^(j/fd), fd = channels / 3 / 2; the 3·2·fd values are followed by zeros.
struct P { n: u32, res: u32, ch: u32, fd: u32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read_write> y: array<f32>;
@compute @workgroup_size(256)
fn abs_pos(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32) {
    let i = flat(wid, nwg, lid);
    if (i >= p.n * p.ch) { return; }
    let tok = i / p.ch;
    let c = i % p.ch;
    if (c >= 6u * p.fd) { y[i] = 0.0; return; }
    let axis = c / (2u * p.fd);
    let within = c % (2u * p.fd);
    var pos: u32;
    switch axis {
        case 0u: { pos = tok / (p.res * p.res); }
        case 1u: { pos = (tok / p.res) % p.res; }
        default: { pos = tok % p.res; }
    }
    let j = within % p.fd;
    let f = 1.0 / pow(10000.0, f32(j) / f32(p.fd));
    let a = f32(pos) * f;
    y[i] = select(sin(a), cos(a), within >= p.fd);
}
