// Layout family: [B, C, N] → [B, N, C] transpose, and a strided column copy used by slice_last
// and concat_last.

const WG: u32 = 256u;

fn flat(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * WG + lid;
}

// @section transpose
// 16×16 tiles through workgroup memory: reads and writes are both row-contiguous.
// Grid: (ceil(N/16) · ceil(C/16) tiles, B) flattened; one workgroup = one tile.
struct P { b: u32, c: u32, n: u32, tiles_n: u32, tiles_c: u32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
var<workgroup> tile: array<f32, 272>; // 16 × 17
@compute @workgroup_size(256)
fn transpose(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let g = wid.x + wid.y * nwg.x;
    let per_b = p.tiles_n * p.tiles_c;
    let bi = g / per_b;
    if (bi >= p.b) { return; }
    let r = g % per_b;
    let c0 = (r / p.tiles_n) * 16u;
    let n0 = (r % p.tiles_n) * 16u;
    let ty = lid / 16u;
    let tx = lid % 16u;
    let base = bi * p.c * p.n;
    // read x[b, c0 + ty, n0 + tx]
    if (c0 + ty < p.c && n0 + tx < p.n) {
        tile[ty * 17u + tx] = x[base + (c0 + ty) * p.n + n0 + tx];
    }
    workgroupBarrier();
    // write y[b, n0 + ty, c0 + tx] = x[b, c0 + tx, n0 + ty]
    if (n0 + ty < p.n && c0 + tx < p.c) {
        y[base + (n0 + ty) * p.c + c0 + tx] = tile[tx * 17u + ty];
    }
}

// @section copy_cols
// y[r, dst_off + j] = x[r, src_off + j] for r < rows, j < cols.
struct P { rows: u32, cols: u32, src_stride: u32, src_off: u32, dst_stride: u32, dst_off: u32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
@compute @workgroup_size(256)
fn copy_cols(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let i = flat(wid, nwg, lid);
    if (i >= p.rows * p.cols) { return; }
    let r = i / p.cols;
    let j = i % p.cols;
    y[r * p.dst_stride + p.dst_off + j] = x[r * p.src_stride + p.src_off + j];
}
