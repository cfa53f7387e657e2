//! The wgpu render pipeline (`kernels/render.wgsl`) on the crate's [`GpuContext`].
//!
//! The host expands each face ([`super::prepare`]) into three vertices of 40 bytes
//! (`pos: f32×3, normal: f32×3, colour: f32×3, id: u32`) and draws them as a triangle list
//! (no culling, `Less` depth test on Depth32Float, clip transform [`Camera::view_proj`]) into
//! three colour targets: Rgba8Unorm (shaded colour), R32Float (view depth), R32Uint (object id),
//! all cleared to 0; they are copied back and the depth of background pixels set to ∞.

use super::{light_direction, prepare, Camera, Frame, SceneObject, AMBIENT, DIFFUSE};
use crate::gpu::GpuContext;
use crate::{Error, Result};

const SRC: &str = include_str!("../../kernels/render.wgsl");

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Vertex {
    pos: [f32; 3],
    normal: [f32; 3],
    colour: [f32; 3],
    id: u32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Uniforms {
    view_proj: [f32; 16],
    eye: [f32; 4],
    forward: [f32; 4],
    light: [f32; 4],
    shade: [f32; 4],
}

const COLOUR: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;
const DEPTH_OUT: wgpu::TextureFormat = wgpu::TextureFormat::R32Float;
const ID_OUT: wgpu::TextureFormat = wgpu::TextureFormat::R32Uint;
const ZBUF: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;

/// The compiled render pipeline, borrowing a device (e.g. `&GpuBackend::ctx`).
pub struct GpuRenderer<'c> {
    ctx: &'c GpuContext,
    pipeline: wgpu::RenderPipeline,
    layout: wgpu::BindGroupLayout,
}

impl<'c> GpuRenderer<'c> {
    /// Compile the pipeline on `ctx`'s device.
    pub fn new(ctx: &'c GpuContext) -> Result<GpuRenderer<'c>> {
        let device = &ctx.device;
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("render"),
            source: wgpu::ShaderSource::Wgsl(SRC.into()),
        });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("render"),
            entries: &[wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::VERTEX_FRAGMENT,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            }],
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("render"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let attrs =
            wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3, 2 => Float32x3, 3 => Uint32];
        let target = |format| {
            Some(wgpu::ColorTargetState {
                format,
                blend: None,
                write_mask: wgpu::ColorWrites::ALL,
            })
        };
        let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("render"),
            layout: Some(&pl),
            vertex: wgpu::VertexState {
                module: &module,
                entry_point: Some("vs_main"),
                compilation_options: Default::default(),
                buffers: &[Some(wgpu::VertexBufferLayout {
                    array_stride: std::mem::size_of::<Vertex>() as u64,
                    step_mode: wgpu::VertexStepMode::Vertex,
                    attributes: &attrs,
                })],
            },
            primitive: wgpu::PrimitiveState {
                topology: wgpu::PrimitiveTopology::TriangleList,
                strip_index_format: None,
                front_face: wgpu::FrontFace::Ccw,
                cull_mode: None,
                unclipped_depth: false,
                polygon_mode: wgpu::PolygonMode::Fill,
                conservative: false,
            },
            depth_stencil: Some(wgpu::DepthStencilState {
                format: ZBUF,
                depth_write_enabled: Some(true),
                depth_compare: Some(wgpu::CompareFunction::Less),
                stencil: wgpu::StencilState::default(),
                bias: wgpu::DepthBiasState::default(),
            }),
            multisample: wgpu::MultisampleState::default(),
            fragment: Some(wgpu::FragmentState {
                module: &module,
                entry_point: Some("fs_main"),
                compilation_options: Default::default(),
                targets: &[target(COLOUR), target(DEPTH_OUT), target(ID_OUT)],
            }),
            multiview_mask: None,
            cache: None,
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::gpu(format!("compiling the render pipeline: {e}")));
        }
        Ok(GpuRenderer {
            ctx,
            pipeline,
            layout,
        })
    }

    /// Render `objects` seen by `cam` (same errors as [`super::render_cpu`], plus device limits).
    pub fn render(&self, cam: &Camera, objects: &[SceneObject<'_>]) -> Result<Frame> {
        let faces = prepare(cam, objects)?;
        let (w, h) = (cam.width, cam.height);
        let maxd = self.ctx.limits.max_texture_dimension_2d as usize;
        if w > maxd || h > maxd {
            return Err(Error::gpu(format!(
                "render: image {w}×{h} exceeds the device's texture limit {maxd}"
            )));
        }
        if faces.is_empty() {
            return Ok(Frame::empty(w, h));
        }
        let device = &self.ctx.device;
        let verts: Vec<Vertex> = faces
            .iter()
            .flat_map(|f| {
                f.corners.map(|p| Vertex {
                    pos: p.to_array(),
                    normal: f.normal.to_array(),
                    colour: f.colour,
                    id: f.id,
                })
            })
            .collect();
        let vbytes: &[u8] = bytemuck::cast_slice(&verts);
        if vbytes.len() as u64 > self.ctx.limits.max_buffer_size {
            return Err(Error::gpu(format!(
                "render: {} faces ({} bytes of vertices) exceed the device's buffer limit",
                faces.len(),
                vbytes.len()
            )));
        }
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let vbuf = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("render vertices"),
            size: vbytes.len() as u64,
            usage: wgpu::BufferUsages::VERTEX | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        self.ctx.queue.write_buffer(&vbuf, 0, vbytes);
        let (_, _, fwd) = cam.basis();
        let l = light_direction(cam);
        let uni = Uniforms {
            view_proj: cam.view_proj().to_cols_array(),
            eye: cam.eye.extend(1.0).to_array(),
            forward: fwd.extend(0.0).to_array(),
            light: l.extend(0.0).to_array(),
            shade: [AMBIENT, DIFFUSE, 0.0, 0.0],
        };
        let ubuf = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("render uniforms"),
            size: std::mem::size_of::<Uniforms>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        self.ctx
            .queue
            .write_buffer(&ubuf, 0, bytemuck::bytes_of(&uni));
        let bg = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("render"),
            layout: &self.layout,
            entries: &[wgpu::BindGroupEntry {
                binding: 0,
                resource: ubuf.as_entire_binding(),
            }],
        });
        let size = wgpu::Extent3d {
            width: w as u32,
            height: h as u32,
            depth_or_array_layers: 1,
        };
        let tex = |format, label| {
            device.create_texture(&wgpu::TextureDescriptor {
                label: Some(label),
                size,
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage: wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
                view_formats: &[],
            })
        };
        let t_col = tex(COLOUR, "render colour");
        let t_dep = tex(DEPTH_OUT, "render depth");
        let t_id = tex(ID_OUT, "render id");
        let t_z = tex(ZBUF, "render zbuffer");
        let views = [&t_col, &t_dep, &t_id].map(|t| t.create_view(&Default::default()));
        let zview = t_z.create_view(&Default::default());
        let row = (w * 4).div_ceil(256) * 256;
        let staging = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("render readback"),
            size: (3 * row * h) as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("render"),
        });
        {
            let att = |v| {
                Some(wgpu::RenderPassColorAttachment {
                    view: v,
                    depth_slice: None,
                    resolve_target: None,
                    ops: wgpu::Operations {
                        load: wgpu::LoadOp::Clear(wgpu::Color::TRANSPARENT),
                        store: wgpu::StoreOp::Store,
                    },
                })
            };
            let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("render"),
                color_attachments: &[att(&views[0]), att(&views[1]), att(&views[2])],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &zview,
                    depth_ops: Some(wgpu::Operations {
                        load: wgpu::LoadOp::Clear(1.0),
                        store: wgpu::StoreOp::Discard,
                    }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            pass.set_pipeline(&self.pipeline);
            pass.set_bind_group(0, &bg, &[]);
            pass.set_vertex_buffer(0, vbuf.slice(..));
            pass.draw(0..verts.len() as u32, 0..1);
        }
        for (k, t) in [&t_col, &t_dep, &t_id].into_iter().enumerate() {
            enc.copy_texture_to_buffer(
                wgpu::TexelCopyTextureInfo {
                    texture: t,
                    mip_level: 0,
                    origin: wgpu::Origin3d::ZERO,
                    aspect: wgpu::TextureAspect::All,
                },
                wgpu::TexelCopyBufferInfo {
                    buffer: &staging,
                    layout: wgpu::TexelCopyBufferLayout {
                        offset: (k * row * h) as u64,
                        bytes_per_row: Some(row as u32),
                        rows_per_image: Some(h as u32),
                    },
                },
                size,
            );
        }
        self.ctx.queue.submit([enc.finish()]);
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::gpu(format!("render pass: {e}")));
        }
        let (tx, rx) = std::sync::mpsc::channel();
        staging.map_async(wgpu::MapMode::Read, .., move |r| {
            let _ = tx.send(r);
        });
        device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::gpu(format!("render: waiting for the device: {e}")))?;
        self.ctx.check("render")?;
        match rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(Error::gpu(format!("render: mapping the readback: {e}"))),
            Err(_) => return Err(Error::gpu("render: the readback buffer was never mapped")),
        }
        let data = staging
            .get_mapped_range(..)
            .map_err(|e| Error::gpu(format!("render: reading the readback: {e}")))?;
        let mut fr = Frame::empty(w, h);
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                let o = y * row + x * 4;
                let word = |k: usize| {
                    let b = &data[k * row * h + o..k * row * h + o + 4];
                    [b[0], b[1], b[2], b[3]]
                };
                let id = u32::from_le_bytes(word(2));
                if id == 0 {
                    continue;
                }
                let c = word(0);
                fr.rgb[i * 3..i * 3 + 3].copy_from_slice(&c[..3]);
                fr.depth[i] = f32::from_le_bytes(word(1));
                fr.mask[i] = id;
            }
        }
        drop(data);
        staging.unmap();
        Ok(fr)
    }
}
