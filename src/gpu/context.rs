//! Adapter selection and the wgpu device: any backend, `CONTACTGEN_ADAPTER=<substring>` picks an
//! adapter by (case-insensitive) name, otherwise discrete > integrated > virtual > cpu > other.
//! The device is requested with the adapter's own limits and the optional features SUBGROUP,
//! SHADER_F16 and TIMESTAMP_QUERY where present. Validation errors that escape an error scope are
//! caught by an uncaptured-error handler and turned into [`Error::Gpu`] at the next check.

use crate::{Error, Result};
use std::sync::{Arc, Mutex};

/// The fix printed when no adapter exists.
pub const NO_ADAPTER: &str = "no GPU adapter found; on Linux without a GPU install lavapipe: \
apt-get install mesa-vulkan-drivers libvulkan1";

/// What `contactgen devices` prints about one adapter.
#[derive(Clone, Debug)]
pub struct AdapterSummary {
    pub name: String,
    pub backend: String,
    pub device_type: String,
    pub driver: String,
    pub driver_info: String,
    pub subgroup_min_size: u32,
    pub subgroup_max_size: u32,
    pub subgroup: bool,
    pub shader_f16: bool,
    pub timestamp_query: bool,
    pub max_storage_buffer_binding_size: u64,
    pub max_buffer_size: u64,
    pub max_compute_workgroup_storage_size: u32,
    pub max_compute_invocations_per_workgroup: u32,
    pub max_compute_workgroups_per_dimension: u32,
    pub min_storage_buffer_offset_alignment: u32,
}

fn summarize(a: &wgpu::Adapter) -> AdapterSummary {
    let info = a.get_info();
    let l = a.limits();
    let f = a.features();
    AdapterSummary {
        name: info.name.clone(),
        backend: format!("{:?}", info.backend),
        device_type: format!("{:?}", info.device_type),
        driver: info.driver.clone(),
        driver_info: info.driver_info.clone(),
        subgroup_min_size: info.subgroup_min_size,
        subgroup_max_size: info.subgroup_max_size,
        subgroup: f.contains(wgpu::Features::SUBGROUP),
        shader_f16: f.contains(wgpu::Features::SHADER_F16),
        timestamp_query: f.contains(wgpu::Features::TIMESTAMP_QUERY),
        max_storage_buffer_binding_size: l.max_storage_buffer_binding_size,
        max_buffer_size: l.max_buffer_size,
        max_compute_workgroup_storage_size: l.max_compute_workgroup_storage_size,
        max_compute_invocations_per_workgroup: l.max_compute_invocations_per_workgroup,
        max_compute_workgroups_per_dimension: l.max_compute_workgroups_per_dimension,
        min_storage_buffer_offset_alignment: l.min_storage_buffer_offset_alignment,
    }
}

fn instance() -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    desc.backends = wgpu::Backends::all().with_env();
    wgpu::Instance::new(desc)
}

fn type_rank(t: wgpu::DeviceType) -> u32 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Cpu => 3,
        wgpu::DeviceType::Other => 4,
    }
}

/// Every adapter wgpu can see, on every backend.
pub fn list_adapters() -> Vec<AdapterSummary> {
    let inst = instance();
    pollster::block_on(inst.enumerate_adapters(wgpu::Backends::all()))
        .iter()
        .map(summarize)
        .collect()
}

/// Pick an adapter: `filter` (or `$CONTACTGEN_ADAPTER`) by name substring, else the best type.
fn pick(inst: &wgpu::Instance, filter: Option<&str>) -> Result<wgpu::Adapter> {
    pick_any(inst, filter)?.ok_or_else(|| Error::gpu(NO_ADAPTER))
}

/// The name and type of the adapter [`GpuContext::new`] would open (same `$CONTACTGEN_ADAPTER`
/// and type preference), without requesting a device; `None` when wgpu sees no adapter at all.
/// A `$CONTACTGEN_ADAPTER` that matches no adapter is an error, as in [`GpuContext::new`].
pub fn default_adapter() -> Result<Option<(String, wgpu::DeviceType)>> {
    let env = std::env::var("CONTACTGEN_ADAPTER").ok();
    Ok(pick_any(&instance(), env.as_deref())?.map(|a| {
        let i = a.get_info();
        (i.name, i.device_type)
    }))
}

/// [`pick`], with `Ok(None)` when there is no adapter at all.
fn pick_any(inst: &wgpu::Instance, filter: Option<&str>) -> Result<Option<wgpu::Adapter>> {
    let mut all = pollster::block_on(inst.enumerate_adapters(wgpu::Backends::all()));
    if all.is_empty() {
        return Ok(None);
    }
    // Vulkan before GL for the same device; stable by type then backend.
    all.sort_by_key(|a| {
        let i = a.get_info();
        let be = match i.backend {
            wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 0,
            _ => 1,
        };
        (type_rank(i.device_type), be)
    });
    if let Some(f) = filter.filter(|f| !f.is_empty()) {
        let fl = f.to_lowercase();
        let names: Vec<String> = all.iter().map(|a| a.get_info().name).collect();
        return all
            .into_iter()
            .find(|a| a.get_info().name.to_lowercase().contains(&fl))
            .map(Some)
            .ok_or_else(|| {
                Error::gpu(format!(
                    "CONTACTGEN_ADAPTER={f:?} matches no adapter; available: {}",
                    names.join(", ")
                ))
            });
    }
    Ok(Some(all.remove(0)))
}

/// The device, queue and what the runtime needs to know about them.
pub struct GpuContext {
    pub adapter: wgpu::Adapter,
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    pub features: wgpu::Features,
    /// The first validation / out-of-memory error the uncaptured-error handler saw.
    pub(crate) uncaptured: Arc<Mutex<Option<String>>>,
}

impl GpuContext {
    /// Open the adapter chosen by `$CONTACTGEN_ADAPTER` or by type preference.
    pub fn new() -> Result<GpuContext> {
        let env = std::env::var("CONTACTGEN_ADAPTER").ok();
        Self::with_adapter(env.as_deref())
    }

    /// Open the first adapter whose name contains `filter` (case-insensitive), or the best one.
    pub fn with_adapter(filter: Option<&str>) -> Result<GpuContext> {
        let inst = instance();
        let adapter = pick(&inst, filter)?;
        let info = adapter.get_info();
        let limits = adapter.limits();
        let want = wgpu::Features::SUBGROUP
            | wgpu::Features::SHADER_F16
            | wgpu::Features::TIMESTAMP_QUERY
            | wgpu::Features::TIMESTAMP_QUERY_INSIDE_ENCODERS;
        let features = adapter.features() & want;
        let desc = wgpu::DeviceDescriptor {
            label: Some("contactgen"),
            required_features: features,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        };
        let (device, queue) = pollster::block_on(adapter.request_device(&desc))
            .map_err(|e| Error::gpu(format!("request_device on {}: {e}", info.name)))?;
        let uncaptured = Arc::new(Mutex::new(None::<String>));
        let u2 = uncaptured.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            if let Ok(mut g) = u2.lock() {
                if g.is_none() {
                    *g = Some(e.to_string());
                }
            }
        }));
        Ok(GpuContext {
            adapter,
            device,
            queue,
            info,
            limits,
            features,
            uncaptured,
        })
    }

    pub fn summary(&self) -> AdapterSummary {
        summarize(&self.adapter)
    }

    pub fn has(&self, f: wgpu::Features) -> bool {
        self.features.contains(f)
    }

    /// The subgroup size if it is fixed (min == max) and subgroups are enabled.
    pub fn fixed_subgroup_size(&self) -> Option<u32> {
        let (a, b) = (self.info.subgroup_min_size, self.info.subgroup_max_size);
        (self.has(wgpu::Features::SUBGROUP) && a == b && (4..=64).contains(&a)).then_some(a)
    }

    /// Turn an error the uncaptured handler recorded into `Err`.
    pub fn check(&self, what: &str) -> Result<()> {
        let e = self.uncaptured.lock().ok().and_then(|mut g| g.take());
        match e {
            Some(m) => Err(Error::gpu(format!("{what}: {m}"))),
            None => Ok(()),
        }
    }
}
