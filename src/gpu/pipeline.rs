//! The pipeline cache: each (family, entry point, specialisation, binding signature) is compiled
//! once per process (per backend). Specialisation is WGSL text prepended to the family's source
//! (`const` declarations, or a generated kernel body), so it is part of the key.

use crate::{Error, Result};
use std::collections::HashMap;

/// How a storage binding is accessed by the kernel (bindings 1.. in order; binding 0 is always
/// the kernel's uniform parameter block).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Access {
    Read,
    ReadWrite,
}

/// One compute entry point and its specialisation.
#[derive(Clone, Debug)]
pub struct Kernel<'a> {
    /// Family name, e.g. "matmul" (`kernels/<family>.wgsl`).
    pub family: &'static str,
    /// WGSL source of the family (ignored on a cache hit: it must be a function of the key).
    pub source: &'a str,
    /// Entry point name.
    pub entry: &'a str,
    /// WGSL text prepended to `source` (consts); part of the cache key.
    pub defs: String,
    /// Access of storage bindings 1..=n.
    pub binds: &'a [Access],
    /// `// @section <name>` of `source` holding the entry point (None: the whole source). The
    /// text before the first section marker is shared by all sections.
    pub section: Option<&'a str>,
}

impl<'a> Kernel<'a> {
    pub fn new(family: &'static str, source: &'a str, entry: &'a str, binds: &'a [Access]) -> Self {
        Kernel {
            family,
            source,
            entry,
            defs: String::new(),
            binds,
            section: Some(entry),
        }
    }
    /// Use section `s` of the source (default: the section named like the entry point).
    pub fn section(mut self, s: Option<&'a str>) -> Self {
        self.section = s;
        self
    }
    /// Add specialisation text (e.g. `const D: u32 = 64u;`).
    pub fn defs(mut self, defs: impl Into<String>) -> Self {
        self.defs = defs.into();
        self
    }
}

/// The shared prelude of `src` (before the first `// @section`) plus section `name`.
pub fn wgsl_section(src: &str, name: &str) -> Option<String> {
    let mut prelude = String::new();
    let mut out = None::<String>;
    let mut cur: Option<bool> = None; // None: prelude; Some(true): inside the wanted section
    for line in src.lines() {
        if let Some(rest) = line.trim_start().strip_prefix("// @section ") {
            let hit = rest.trim() == name;
            if hit {
                out = Some(String::new());
            }
            cur = Some(hit);
            continue;
        }
        match cur {
            None => {
                prelude.push_str(line);
                prelude.push('\n');
            }
            Some(true) => {
                let o = out.as_mut().expect("section started");
                o.push_str(line);
                o.push('\n');
            }
            Some(false) => {}
        }
    }
    out.map(|o| prelude + &o)
}

#[derive(Clone, PartialEq, Eq, Hash)]
struct Key {
    family: &'static str,
    entry: String,
    defs: String,
    binds: Vec<Access>,
}

/// A compiled pipeline and its bind group layout.
pub struct Compiled {
    pub pipeline: wgpu::ComputePipeline,
    pub layout: wgpu::BindGroupLayout,
}

/// Compiled pipelines by key.
#[derive(Default)]
pub struct PipelineCache {
    map: HashMap<Key, std::rc::Rc<Compiled>>,
    layouts: HashMap<Vec<Access>, wgpu::BindGroupLayout>,
    /// Generated kernel sources by key ([`crate::gpu::GpuBackend::generated`]).
    pub(crate) generated: HashMap<String, std::rc::Rc<str>>,
    /// How many pipelines were compiled (for tests and the bench).
    pub compiled: usize,
}

impl PipelineCache {
    pub fn get(&mut self, device: &wgpu::Device, k: &Kernel<'_>) -> Result<std::rc::Rc<Compiled>> {
        let key = Key {
            family: k.family,
            entry: k.entry.to_string(),
            defs: format!("{}|{:?}", k.defs, k.section),
            binds: k.binds.to_vec(),
        };
        if let Some(c) = self.map.get(&key) {
            return Ok(c.clone());
        }
        let layout = self
            .layouts
            .entry(k.binds.to_vec())
            .or_insert_with(|| make_layout(device, k.binds))
            .clone();
        let body = match k.section {
            None => k.source.to_string(),
            Some(sec) => wgsl_section(k.source, sec).ok_or_else(|| {
                Error::gpu(format!(
                    "kernel {}: no section {sec:?} in its WGSL",
                    k.family
                ))
            })?,
        };
        let src = format!("{}\n{}", k.defs, body);
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(k.entry),
            source: wgpu::ShaderSource::Wgsl(src.into()),
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(k.entry),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(k.entry),
            layout: Some(&pl),
            module: &module,
            entry_point: Some(k.entry),
            compilation_options: wgpu::PipelineCompilationOptions {
                constants: &[],
                zero_initialize_workgroup_memory: false,
            },
            cache: None,
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::gpu(format!(
                "compiling kernel {}::{} ({}): {e}",
                k.family,
                k.entry,
                k.defs.trim()
            )));
        }
        self.compiled += 1;
        let c = std::rc::Rc::new(Compiled { pipeline, layout });
        self.map.insert(key, c.clone());
        Ok(c)
    }
}

fn make_layout(device: &wgpu::Device, binds: &[Access]) -> wgpu::BindGroupLayout {
    let mut entries = vec![wgpu::BindGroupLayoutEntry {
        binding: 0,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Uniform,
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    }];
    for (i, a) in binds.iter().enumerate() {
        entries.push(wgpu::BindGroupLayoutEntry {
            binding: i as u32 + 1,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Storage {
                    read_only: *a == Access::Read,
                },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        });
    }
    device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: None,
        entries: &entries,
    })
}
