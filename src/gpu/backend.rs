//! [`GpuBackend`]: the device, the buffer pool, the pipeline cache and the command recording.
//! Ops append dispatches to one open compute pass of one command encoder; [`GpuBackend::flush`]
//! and [`GpuBackend::download_f32`] submit, so many dispatches share one submit.

use super::context::GpuContext;
use super::pipeline::{Kernel, PipelineCache};
use super::profiler::{Cost, GpuProfiler};
use super::tensor::{bucket, storage_bytes, BufferPool, GpuTensor, PooledBuffer};
use crate::backend::{DType, HostData};
use crate::{Error, Result};
use std::cell::{Cell, RefCell};
use std::sync::{Arc, Mutex};
use wgpu::util::DeviceExt;

/// Which matmul kernel `linear` uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum MatmulPath {
    /// One invocation per output (reference speed).
    Naive,
    /// Workgroup-shared-memory tiles (real GPUs).
    Tiled,
    /// Rows of x broadcast across a subgroup (llvmpipe / CPU-like adapters; needs SUBGROUP and
    /// a fixed subgroup size).
    Subgroup,
}

impl MatmulPath {
    pub fn parse(s: &str) -> Result<MatmulPath> {
        match s.to_ascii_lowercase().as_str() {
            "naive" => Ok(MatmulPath::Naive),
            "tiled" => Ok(MatmulPath::Tiled),
            "subgroup" => Ok(MatmulPath::Subgroup),
            _ => Err(Error::invalid(format!(
                "CONTACTGEN_MATMUL={s:?}: expected subgroup, tiled or naive"
            ))),
        }
    }
}

#[derive(Default)]
pub(super) struct Recording {
    // Field order matters: the pass must drop (end) before the encoder is used.
    pub(super) pass: Option<wgpu::ComputePass<'static>>,
    encoder: Option<wgpu::CommandEncoder>,
    dispatches: usize,
}

/// Timestamp state for [`GpuBackend::timed`].
struct Timing {
    set: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    read: wgpu::Buffer,
}

/// The GPU backend (see the module doc). Not `Sync`: use one per thread.
pub struct GpuBackend {
    pub ctx: GpuContext,
    pool: Arc<Mutex<BufferPool>>,
    cache: RefCell<PipelineCache>,
    pub(super) rec: RefCell<Recording>,
    /// A lower binding limit for tests (see `chunked.rs`).
    pub(super) binding_limit: Cell<Option<u64>>,
    matmul_path: Cell<MatmulPath>,
    timing: Option<Timing>,
    timed_pass: Cell<bool>,
    /// Submits so far (for tests/bench).
    pub submits: Cell<usize>,
    dummy: RefCell<Option<GpuTensor>>,
    /// Present only while profiling ([`super::profiler::enable`] before creation).
    prof: Option<RefCell<GpuProfiler>>,
}

/// Split `groups` workgroups over x and y (each ≤ `max`); kernels recover the flat index as
/// `wid.x + wid.y * nwg.x`.
pub fn grid(groups: usize, max: u32) -> [u32; 3] {
    let g = groups.max(1);
    let max = max.max(1) as usize;
    if g <= max {
        [g as u32, 1, 1]
    } else {
        let y = g.div_ceil(max);
        let x = g.div_ceil(y);
        [x as u32, y as u32, 1]
    }
}

/// `const NAME: bool = <t is f16>;` (absent tensors count as f32).
pub fn f16_const(name: &str, t: Option<&GpuTensor>) -> String {
    let f16 = t.is_some_and(|t| t.dtype == DType::F16);
    format!("const {name}: bool = {f16};\n")
}

/// A uniform parameter block builder: u32 and f32 fields in declaration order.
#[derive(Clone, Debug, Default)]
pub struct Params(pub Vec<u32>);
impl Params {
    pub fn new() -> Self {
        Params(Vec::new())
    }
    pub fn u(mut self, v: usize) -> Self {
        self.0.push(v as u32);
        self
    }
    pub fn f(mut self, v: f32) -> Self {
        self.0.push(v.to_bits());
        self
    }
}

impl GpuBackend {
    /// Open the adapter chosen by `$CONTACTGEN_ADAPTER` (or the preferred one).
    pub fn new() -> Result<GpuBackend> {
        Self::from_context(GpuContext::new()?)
    }

    pub fn from_context(ctx: GpuContext) -> Result<GpuBackend> {
        let path = match std::env::var("CONTACTGEN_MATMUL") {
            Ok(s) if !s.is_empty() => MatmulPath::parse(&s)?,
            _ => {
                if ctx.info.device_type == wgpu::DeviceType::Cpu
                    && ctx.fixed_subgroup_size().is_some()
                {
                    MatmulPath::Subgroup
                } else {
                    MatmulPath::Tiled
                }
            }
        };
        let timing = ctx.has(wgpu::Features::TIMESTAMP_QUERY).then(|| Timing {
            set: ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("timing"),
                ty: wgpu::QueryType::Timestamp,
                count: 2,
            }),
            resolve: ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("timing-resolve"),
                size: 16,
                usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            }),
            read: ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("timing-read"),
                size: 16,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }),
        });
        let prof = GpuProfiler::for_context(&ctx).map(RefCell::new);
        Ok(GpuBackend {
            prof,
            ctx,
            pool: Arc::new(Mutex::new(BufferPool::default())),
            cache: RefCell::new(PipelineCache::default()),
            rec: RefCell::new(Recording::default()),
            binding_limit: Cell::new(None),
            matmul_path: Cell::new(path),
            timing,
            timed_pass: Cell::new(false),
            submits: Cell::new(0),
            dummy: RefCell::new(None),
        })
    }

    pub fn matmul_path(&self) -> MatmulPath {
        self.matmul_path.get()
    }
    /// Choose the matmul kernel; `Subgroup` on an adapter without a fixed subgroup size is an
    /// error.
    pub fn set_matmul_path(&self, p: MatmulPath) -> Result<()> {
        if p == MatmulPath::Subgroup && self.ctx.fixed_subgroup_size().is_none() {
            return Err(Error::gpu(format!(
                "matmul path subgroup needs SUBGROUP with a fixed subgroup size; {} has {}..{}",
                self.ctx.info.name,
                self.ctx.info.subgroup_min_size,
                self.ctx.info.subgroup_max_size
            )));
        }
        self.matmul_path.set(p);
        Ok(())
    }

    /// Number of pipelines compiled so far.
    pub fn pipelines_compiled(&self) -> usize {
        self.cache.borrow().compiled
    }

    /// A generated kernel source (fully unrolled kernels are tens of KiB of text), built by
    /// `make` the first time `key` is seen and reused after: the generators are pure functions
    /// of their parameters, which `key` must name. Building them on every dispatch cost about
    /// 3% of the main job's CPU samples (`perf record`).
    pub fn generated(&self, key: &str, make: impl FnOnce() -> String) -> std::rc::Rc<str> {
        if let Some(s) = self.cache.borrow().generated.get(key) {
            return s.clone();
        }
        let s: std::rc::Rc<str> = make().into();
        self.cache
            .borrow_mut()
            .generated
            .insert(key.to_string(), s.clone());
        s
    }

    fn usage() -> wgpu::BufferUsages {
        wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST
    }

    fn check_size(&self, what: &str, shape: &[usize], bytes: u64) -> Result<u64> {
        let size = bucket(bytes);
        if bytes > self.ctx.limits.max_buffer_size || size > self.ctx.limits.max_buffer_size {
            return Err(Error::gpu(format!(
                "{what}: tensor {shape:?} needs {bytes} bytes, more than the adapter's \
                 max_buffer_size {} ({})",
                self.ctx.limits.max_buffer_size, self.ctx.info.name
            )));
        }
        Ok(size)
    }

    fn note_created(&self, size: u64) {
        if let Ok(mut p) = self.pool.lock() {
            p.note_created(size);
        }
    }

    /// `(device bytes held now, peak since the last reset)` over all storage buffers.
    pub fn memory(&self) -> (u64, u64) {
        self.pool
            .lock()
            .map(|p| (p.device_bytes, p.peak_bytes))
            .unwrap_or((0, 0))
    }

    /// Free pooled buffers and restart the peak from what is held now.
    pub fn reset_peak(&self) {
        if let Ok(mut p) = self.pool.lock() {
            p.clear();
            p.peak_bytes = p.device_bytes;
        }
    }

    /// An uninitialised f32 tensor from the pool (every kernel writing it covers all elements).
    pub fn alloc(&self, what: &str, shape: &[usize]) -> Result<GpuTensor> {
        self.alloc_dtype(what, shape, DType::F32)
    }

    fn alloc_dtype(&self, what: &str, shape: &[usize], dtype: DType) -> Result<GpuTensor> {
        let n: usize = shape
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .ok_or_else(|| Error::gpu(format!("{what}: tensor {shape:?} is too large")))?;
        let bytes = storage_bytes(n, dtype);
        let size = self.check_size(what, shape, bytes)?;
        let taken = self.pool.lock().ok().and_then(|mut p| p.take(size));
        let buf = match taken {
            Some(b) => b,
            None => {
                self.note_created(size);
                self.ctx.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some(what),
                    size,
                    usage: Self::usage(),
                    mapped_at_creation: false,
                })
            }
        };
        Ok(GpuTensor {
            buf: Arc::new(PooledBuffer::new(buf, Some(self.pool.clone()))),
            offset: 0,
            shape: shape.to_vec(),
            dtype,
        })
    }

    /// Upload raw words (fresh mapped buffer, never a pooled one: see tensor.rs).
    pub(crate) fn upload_words(
        &self,
        what: &str,
        shape: &[usize],
        dtype: DType,
        words: &[u32],
    ) -> Result<GpuTensor> {
        let bytes = (words.len().max(1) * 4) as u64;
        let size = self.check_size(what, shape, bytes)?;
        // A free pooled buffer of this size is reused: the data goes through a mapped staging
        // buffer and a copy recorded in order with the pending dispatches (a queue write would
        // land before work recorded earlier that may still read the buffer's old contents).
        // Without this, every upload (e.g. per-step reference features) would grow the pool.
        let taken = self.pool.lock().ok().and_then(|mut p| p.take(size));
        if let Some(buf) = taken {
            let padded = words.len().max(1).div_ceil(4) * 16;
            let staging = self.ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("upload staging"),
                size: padded as u64,
                usage: wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::MAP_WRITE,
                mapped_at_creation: true,
            });
            {
                let mut view = staging
                    .slice(..)
                    .get_mapped_range_mut()
                    .map_err(|e| Error::gpu(format!("{what}: mapping upload buffer: {e}")))?;
                let src: &[u8] = bytemuck::cast_slice(words);
                view.slice(..src.len()).copy_from_slice(src);
            }
            staging.unmap();
            let mut rec = self.rec.borrow_mut();
            rec.pass = None;
            let enc = self.encoder(&mut rec);
            enc.copy_buffer_to_buffer(&staging, 0, &buf, 0, (padded as u64).min(size));
            drop(rec);
            return Ok(GpuTensor {
                buf: Arc::new(PooledBuffer::new(buf, Some(self.pool.clone()))),
                offset: 0,
                shape: shape.to_vec(),
                dtype,
            });
        }
        self.note_created(size);
        let buf = self.ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(what),
            size,
            usage: Self::usage(),
            mapped_at_creation: true,
        });
        {
            let mut view = buf
                .slice(..)
                .get_mapped_range_mut()
                .map_err(|e| Error::gpu(format!("{what}: mapping upload buffer: {e}")))?;
            // (wgpu zero-initialises the rest of a buffer mapped at creation)
            let src: &[u8] = bytemuck::cast_slice(words);
            view.slice(..src.len()).copy_from_slice(src);
        }
        buf.unmap();
        Ok(GpuTensor {
            buf: Arc::new(PooledBuffer::new(buf, Some(self.pool.clone()))),
            offset: 0,
            shape: shape.to_vec(),
            dtype,
        })
    }

    pub(crate) fn upload_host(&self, shape: &[usize], data: HostData<'_>) -> Result<GpuTensor> {
        let n: usize = shape.iter().product();
        if data.len() != n {
            return Err(Error::shape(
                "upload",
                format!(
                    "shape {shape:?} holds {n} elements, data has {}",
                    data.len()
                ),
            ));
        }
        match data {
            HostData::F32(d) => {
                self.upload_words("upload", shape, DType::F32, bytemuck::cast_slice(d))
            }
            HostData::F16(d) => {
                let mut w = vec![0u32; n.div_ceil(2)];
                for (i, v) in d.iter().enumerate() {
                    w[i >> 1] |= (v.to_bits() as u32) << ((i & 1) * 16);
                }
                self.upload_words("upload_weight", shape, DType::F16, &w)
            }
        }
    }

    /// A zero-filled f32 tensor (`clear_buffer` recorded in order).
    pub fn zeros_f32(&self, shape: &[usize]) -> Result<GpuTensor> {
        let t = self.alloc("zeros", shape)?;
        let mut rec = self.rec.borrow_mut();
        rec.pass = None;
        let enc = self.encoder(&mut rec);
        enc.clear_buffer(t.buffer(), 0, None);
        Ok(t)
    }

    /// A 1-element tensor bound where a kernel's optional input is absent.
    pub fn dummy(&self) -> Result<GpuTensor> {
        if let Some(d) = self.dummy.borrow().as_ref() {
            return Ok(d.clone());
        }
        let d = self.upload_words("dummy", &[1], DType::F32, &[0])?;
        *self.dummy.borrow_mut() = Some(d.clone());
        Ok(d)
    }

    pub(super) fn encoder<'a>(&self, rec: &'a mut Recording) -> &'a mut wgpu::CommandEncoder {
        rec.encoder.get_or_insert_with(|| {
            self.ctx
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None })
        })
    }

    /// Record one dispatch of `k` with uniform `params` and storage `binds` (in binding order
    /// 1..). Every bound range must fit `max_storage_buffer_binding_size`.
    pub fn dispatch(
        &self,
        k: &Kernel<'_>,
        params: &Params,
        binds: &[&GpuTensor],
        groups: [u32; 3],
    ) -> Result<()> {
        self.dispatch_inner(k, params, binds, groups, None)
    }

    /// [`dispatch`](Self::dispatch) declaring its work for the profiler: `flops` floating-point
    /// operations (FMA = 2) and `bytes` moved. Costs nothing when not profiling.
    pub fn dispatch_cost(
        &self,
        k: &Kernel<'_>,
        params: &Params,
        binds: &[&GpuTensor],
        groups: [u32; 3],
        flops: f64,
        bytes: f64,
    ) -> Result<()> {
        let cost = self.prof.as_ref().map(|_| Cost { flops, bytes });
        self.dispatch_inner(k, params, binds, groups, cost)
    }

    fn dispatch_inner(
        &self,
        k: &Kernel<'_>,
        params: &Params,
        binds: &[&GpuTensor],
        groups: [u32; 3],
        cost: Option<Cost>,
    ) -> Result<()> {
        if binds.len() != k.binds.len() {
            return Err(Error::gpu(format!(
                "kernel {}::{}: {} bindings given, {} declared",
                k.family,
                k.entry,
                binds.len(),
                k.binds.len()
            )));
        }
        let maxb = self.max_binding();
        for t in binds {
            if t.byte_len() > maxb {
                return Err(Error::gpu(format!(
                    "{}::{}: tensor {:?} is {} bytes, more than this adapter's \
                     max_storage_buffer_binding_size {maxb} ({}); this op is not split into chunks",
                    k.family,
                    k.entry,
                    t.shape,
                    t.byte_len(),
                    self.ctx.info.name
                )));
            }
        }
        let maxg = self.ctx.limits.max_compute_workgroups_per_dimension;
        if groups.iter().any(|&g| g > maxg) {
            return Err(Error::gpu(format!(
                "{}::{}: dispatch {groups:?} exceeds {maxg} workgroups per dimension",
                k.family, k.entry
            )));
        }
        if groups.contains(&0) {
            return Ok(());
        }
        let compiled = self.cache.borrow_mut().get(&self.ctx.device, k)?;
        let mut p = params.0.clone();
        p.resize(p.len().div_ceil(4).max(1) * 4, 0);
        let ubuf = self
            .ctx
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("params"),
                contents: bytemuck::cast_slice(&p),
                usage: wgpu::BufferUsages::UNIFORM,
            });
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: ubuf.as_entire_binding(),
        }];
        for (i, t) in binds.iter().enumerate() {
            entries.push(wgpu::BindGroupEntry {
                binding: i as u32 + 1,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: t.buffer(),
                    offset: t.byte_offset(),
                    size: wgpu::BufferSize::new(t.byte_len()),
                }),
            });
        }
        let bg = self
            .ctx
            .device
            .create_bind_group(&wgpu::BindGroupDescriptor {
                label: None,
                layout: &compiled.layout,
                entries: &entries,
            });
        let mut rec = self.rec.borrow_mut();
        if let Some(p) = &self.prof {
            // profiling: every dispatch in its own pass (bracketed by timestamp writes)
            rec.pass = None;
            if p.borrow().full() {
                drop(rec);
                self.submit()?;
                rec = self.rec.borrow_mut();
            }
        }
        if rec.pass.is_none() {
            let prof = self.prof.as_ref().map(|p| p.borrow());
            let ts = if let Some(p) = &prof {
                p.timestamp_writes()
            } else if self.timed_pass.get() {
                self.timing
                    .as_ref()
                    .map(|t| wgpu::ComputePassTimestampWrites {
                        query_set: &t.set,
                        beginning_of_pass_write_index: Some(0),
                        end_of_pass_write_index: Some(1),
                    })
            } else {
                None
            };
            self.timed_pass.set(false);
            let enc = self.encoder(&mut rec);
            let pass = enc
                .begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: None,
                    timestamp_writes: ts,
                })
                .forget_lifetime();
            drop(prof);
            rec.pass = Some(pass);
        }
        let pass = rec.pass.as_mut().expect("pass just opened");
        pass.set_pipeline(&compiled.pipeline);
        pass.set_bind_group(0, &bg, &[]);
        pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
        rec.dispatches += 1;
        if let Some(p) = &self.prof {
            p.borrow_mut().push(k, params, binds, cost);
            rec.pass = None;
            if p.borrow().submit_each() {
                drop(rec);
                self.submit()?;
            }
        }
        Ok(())
    }

    /// Submit everything recorded so far.
    pub fn submit(&self) -> Result<()> {
        let mut rec = self.rec.borrow_mut();
        rec.pass = None;
        if let Some(mut enc) = rec.encoder.take() {
            let read = self
                .prof
                .as_ref()
                .and_then(|p| p.borrow().resolve(&self.ctx.device, &mut enc));
            let submitted = std::time::Instant::now();
            self.ctx.queue.submit([enc.finish()]);
            self.submits.set(self.submits.get() + 1);
            if let Some(p) = &self.prof {
                p.borrow_mut().collect(&self.ctx.device, read, submitted)?;
            }
        }
        rec.dispatches = 0;
        drop(rec);
        self.ctx.check("submit")
    }

    /// Submit and wait for the device to finish.
    pub fn sync(&self) -> Result<()> {
        self.submit()?;
        self.ctx
            .device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::gpu(format!("waiting for the device: {e}")))?;
        self.ctx.check("sync")
    }

    /// Copy a tensor's raw words back (submits pending work).
    pub fn download_words(&self, t: &GpuTensor) -> Result<Vec<u32>> {
        let bytes = t.byte_len();
        let staging = self.ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("download"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        {
            let mut rec = self.rec.borrow_mut();
            rec.pass = None;
            let enc = self.encoder(&mut rec);
            enc.copy_buffer_to_buffer(t.buffer(), t.byte_offset(), &staging, 0, bytes);
        }
        self.submit()?;
        let out = self.read_mapped(&staging, bytes)?;
        Ok(out)
    }

    fn read_mapped(&self, staging: &wgpu::Buffer, bytes: u64) -> Result<Vec<u32>> {
        let (tx, rx) = std::sync::mpsc::channel();
        staging.map_async(wgpu::MapMode::Read, .., move |r| {
            let _ = tx.send(r);
        });
        self.ctx
            .device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::gpu(format!("waiting for the device: {e}")))?;
        self.ctx.check("download")?;
        match rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(Error::gpu(format!("mapping download buffer: {e}"))),
            Err(_) => return Err(Error::gpu("download buffer was never mapped")),
        }
        let view = staging
            .get_mapped_range(..)
            .map_err(|e| Error::gpu(format!("reading download buffer: {e}")))?;
        let out: Vec<u32> = bytemuck::cast_slice(&view[..bytes as usize]).to_vec();
        drop(view);
        staging.unmap();
        Ok(out)
    }

    /// Read a tensor back as f32 (f16 widened exactly).
    pub fn download_f32(&self, t: &GpuTensor) -> Result<Vec<f32>> {
        let w = self.download_words(t)?;
        let n = t.shape.iter().product::<usize>();
        Ok(match t.dtype {
            DType::F32 => w[..n].iter().map(|&b| f32::from_bits(b)).collect(),
            DType::F16 => (0..n)
                .map(|i| half::f16::from_bits((w[i >> 1] >> ((i & 1) * 16)) as u16).to_f32())
                .collect(),
        })
    }

    /// Run `f` (which records dispatches) and measure it: with TIMESTAMP_QUERY the GPU time of
    /// the compute pass `f` records into (ms), else `None` (the caller times submit + wait).
    /// Everything pending is submitted first; the result is synchronised.
    pub fn timed<T>(&self, f: impl FnOnce() -> Result<T>) -> Result<(T, Option<f64>)> {
        self.sync()?;
        // (while profiling every dispatch has its own timed pass: fall back to the caller's clock)
        let timing = self.timing.as_ref().filter(|_| self.prof.is_none());
        self.timed_pass.set(timing.is_some());
        let out = f();
        self.timed_pass.set(false);
        let out = out?;
        let Some(t) = timing else {
            self.sync()?;
            return Ok((out, None));
        };
        {
            let mut rec = self.rec.borrow_mut();
            rec.pass = None;
            let enc = self.encoder(&mut rec);
            enc.resolve_query_set(&t.set, 0..2, &t.resolve, 0);
            enc.copy_buffer_to_buffer(&t.resolve, 0, &t.read, 0, 16);
        }
        self.submit()?;
        let w = self.read_mapped(&t.read, 16)?;
        let t0 = w[0] as u64 | ((w[1] as u64) << 32);
        let t1 = w[2] as u64 | ((w[3] as u64) << 32);
        let period = self.ctx.queue.get_timestamp_period() as f64;
        Ok((out, Some(t1.saturating_sub(t0) as f64 * period * 1e-6)))
    }

    /// Workgroups for `n` invocations of 256, split over x/y.
    pub fn groups256(&self, n: usize) -> [u32; 3] {
        grid(
            n.div_ceil(256),
            self.ctx.limits.max_compute_workgroups_per_dimension,
        )
    }
    /// `g` workgroups split over x/y.
    pub fn groups(&self, g: usize) -> [u32; 3] {
        grid(g, self.ctx.limits.max_compute_workgroups_per_dimension)
    }

    /// `Err` naming `op` unless every listed activation is f32 (f16 is for weights only).
    pub fn require_f32(&self, op: &str, ts: &[(&str, &GpuTensor)]) -> Result<()> {
        for (name, t) in ts {
            if t.dtype != DType::F32 {
                return Err(Error::invalid(format!(
                    "{op}: {name} {:?} is {:?}; activations must be f32 (only weights may be f16)",
                    t.shape, t.dtype
                )));
            }
        }
        Ok(())
    }

    /// Drop all pooled free buffers.
    pub fn trim_pool(&self) {
        if let Ok(mut p) = self.pool.lock() {
            p.clear();
        }
    }
}
