// The render pipeline of src/render/gpu.rs: flat-shaded triangles → colour (RGBA8), view depth
// (R32Float) and object id (R32Uint), depth-tested on a Depth32Float buffer (Less).
// Vertex: world position, camera-facing unit face normal, linear RGB colour, object id (the same
// for the three corners of a face; the host expands the faces).
// Shading: colour · (ambient + diffuse · max(0, n·L)), L = the world light direction.

struct Uniforms {
    view_proj: mat4x4<f32>,
    eye: vec4<f32>,      // xyz = camera position
    forward: vec4<f32>,  // xyz = unit view direction
    light: vec4<f32>,    // xyz = unit direction towards the light
    shade: vec4<f32>,    // x = ambient, y = diffuse
};

@group(0) @binding(0) var<uniform> u: Uniforms;

struct VertexIn {
    @location(0) pos: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) colour: vec3<f32>,
    @location(3) id: u32,
};

struct VertexOut {
    @builtin(position) clip: vec4<f32>,
    // view depth (p − eye)·forward: affine in p, so perspective-correct interpolation is exact
    @location(0) depth: f32,
    @location(1) @interpolate(flat) normal: vec3<f32>,
    @location(2) @interpolate(flat) colour: vec3<f32>,
    @location(3) @interpolate(flat) id: u32,
};

@vertex
fn vs_main(v: VertexIn) -> VertexOut {
    var o: VertexOut;
    o.clip = u.view_proj * vec4<f32>(v.pos, 1.0);
    o.depth = dot(v.pos - u.eye.xyz, u.forward.xyz);
    o.normal = v.normal;
    o.colour = v.colour;
    o.id = v.id;
    return o;
}

struct FragmentOut {
    @location(0) colour: vec4<f32>,
    @location(1) depth: f32,
    @location(2) id: u32,
};

@fragment
fn fs_main(i: VertexOut) -> FragmentOut {
    var o: FragmentOut;
    let k = u.shade.x + u.shade.y * max(0.0, dot(i.normal, u.light.xyz));
    o.colour = vec4<f32>(clamp(i.colour * k, vec3<f32>(0.0), vec3<f32>(1.0)), 1.0);
    o.depth = i.depth;
    o.id = i.id;
    return o;
}
