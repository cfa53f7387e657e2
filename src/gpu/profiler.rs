//! Kernel-level profiler behind `contactgen profile <command>`.
//!
//! Off by default: nothing is recorded and no query set exists unless [`enable`] ran before the
//! [`GpuBackend`](super::GpuBackend) was created (then the backend carries a [`GpuProfiler`]).
//! While on:
//! - with `TIMESTAMP_QUERY`, every dispatch gets its own compute pass whose `timestamp_writes`
//!   bracket it (two queries per dispatch, resolved and read back at each submit, or when
//!   [`QUERIES`] are used up); time = (end − begin) · `queue.get_timestamp_period()` ns;
//! - without it (or with `CONTACTGEN_PROFILE_CLOCK=wall`), every dispatch is submitted on its own
//!   and timed by the wall clock from submit to the device going idle.
//!
//! Each dispatch is an [`Event`] named `family::entry`, tagged with the current stage
//! ([`set_stage`]), with its FLOPs (declared by the op through
//! [`GpuBackend::dispatch_cost`](super::GpuBackend::dispatch_cost), or derived here from the
//! bound shapes for the matmul, attention and conv3d families, else 0 = unknown) and bytes
//! (declared, else the sum of the bound ranges: every input read once, every output written once).
//! Stages are wall-clock spans of the host; GPU events are placed on the host clock by one offset
//! (re-anchored so no dispatch starts before its submit).

use super::pipeline::Kernel;
use super::tensor::GpuTensor;
use super::{GpuContext, Params};
use crate::{Error, Result};
use serde_json::json;
use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::Instant;

/// Timestamp queries per query set (two per dispatch); a full set is resolved and read back.
/// `CONTACTGEN_PROFILE_QUERIES=N` (even, 2..=4096) overrides it (tests exercise the chunking).
pub const QUERIES: u32 = 2048;

fn queries() -> u32 {
    std::env::var("CONTACTGEN_PROFILE_QUERIES")
        .ok()
        .and_then(|v| v.parse::<u32>().ok())
        .filter(|&n| (2..=wgpu::QUERY_SET_MAX_QUERIES).contains(&n) && n.is_multiple_of(2))
        .unwrap_or(QUERIES)
}

static ENABLED: AtomicBool = AtomicBool::new(false);
static STATE: Mutex<Option<Collector>> = Mutex::new(None);

/// Stage label of dispatches recorded outside any [`set_stage`].
pub const NO_STAGE: &str = "other";

/// Declared work of one dispatch.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Cost {
    /// Floating-point operations (an FMA counts 2); 0 = not declared.
    pub flops: f64,
    /// Bytes moved to and from memory.
    pub bytes: f64,
}

/// How dispatch durations were measured.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Clock {
    /// GPU timestamp queries around each dispatch (own compute pass).
    Timestamps,
    /// Host wall clock around a submit holding one dispatch, waited for.
    Wall,
    /// The CPU backend: host wall clock around each op (every op runs to completion on return).
    Host,
}

/// One timed dispatch. Times in µs since [`enable`].
#[derive(Clone, Debug)]
pub struct Event {
    pub name: String,
    pub stage: String,
    pub flops: f64,
    pub bytes: f64,
    pub ts_us: f64,
    pub dur_us: f64,
}

/// One host wall-clock span of a stage (µs since [`enable`]).
#[derive(Clone, Debug)]
pub struct StageSpan {
    pub name: String,
    pub start_us: f64,
    pub dur_us: f64,
}

struct Collector {
    origin: Instant,
    events: Vec<Event>,
    stages: Vec<StageSpan>,
    current: Option<(String, f64)>,
    clock: Option<Clock>,
}

impl Collector {
    fn now_us(&self) -> f64 {
        self.origin.elapsed().as_secs_f64() * 1e6
    }
    fn close_stage(&mut self) {
        let now = self.now_us();
        if let Some((name, start)) = self.current.take() {
            self.stages.push(StageSpan {
                name,
                start_us: start,
                dur_us: now - start,
            });
        }
    }
}

fn state() -> std::sync::MutexGuard<'static, Option<Collector>> {
    STATE.lock().unwrap_or_else(|e| e.into_inner())
}

/// Turn profiling on for this process (backends created from now on record timings).
pub fn enable() {
    *state() = Some(Collector {
        origin: Instant::now(),
        events: Vec::new(),
        stages: Vec::new(),
        current: None,
        clock: None,
    });
    ENABLED.store(true, Ordering::SeqCst);
}

/// Whether [`enable`] is in effect.
pub fn enabled() -> bool {
    ENABLED.load(Ordering::Relaxed)
}

/// Start stage `name` (ends the current one). A no-op unless profiling.
pub fn set_stage(name: &str) {
    if !enabled() {
        return;
    }
    if let Some(c) = state().as_mut() {
        c.close_stage();
        let now = c.now_us();
        c.current = Some((name.to_string(), now));
    }
}

/// End the current stage (dispatches from now on count as [`NO_STAGE`]). No-op unless profiling.
pub fn end_stage() {
    if !enabled() {
        return;
    }
    if let Some(c) = state().as_mut() {
        c.close_stage();
    }
}

fn current_stage() -> String {
    state()
        .as_ref()
        .and_then(|c| c.current.as_ref().map(|s| s.0.clone()))
        .unwrap_or_else(|| NO_STAGE.to_string())
}

/// Stop profiling and return everything recorded (None if [`enable`] never ran).
pub fn finish() -> Option<Report> {
    ENABLED.store(false, Ordering::SeqCst);
    let mut c = state().take()?;
    c.close_stage();
    let wall_us = c.now_us();
    Some(Report {
        clock: c.clock,
        events: c.events,
        stages: c.stages,
        wall_us,
    })
}

/// Record one CPU-backend op that ran from `start` until now, as an [`Event`] named `cpu::<name>`
/// with its declared FLOPs and bytes. A no-op unless profiling. A run that used a GPU backend
/// keeps the GPU's clock as the report's clock.
pub fn record_host(name: &str, cost: Cost, start: Instant) {
    if !enabled() {
        return;
    }
    let end = Instant::now();
    let stage = current_stage();
    if let Some(c) = state().as_mut() {
        let ts = start.saturating_duration_since(c.origin).as_secs_f64() * 1e6;
        let dur = end.saturating_duration_since(start).as_secs_f64() * 1e6;
        c.clock.get_or_insert(Clock::Host);
        c.events.push(Event {
            name: format!("cpu::{name}"),
            stage,
            flops: cost.flops,
            bytes: cost.bytes,
            ts_us: ts,
            dur_us: dur,
        });
    }
}

/// FLOPs of the matmul, attention and conv3d kernels from the entry name and bound tensors
/// (their op modules declare nothing); 0 where unknown.
/// - matmul `naive`/`tiled`/`subgroup`: params start `m, n, k`, output `[m, n]` last: 2·m·n·k;
///   `colsum` (params `m, n`): m·n;
/// - attention, q `[B, Lq, H·D]`, k `[B, Lk, H·D]` first: `fwd` 4·B·Lq·Lk·H·D (QKᵀ and PV),
///   `bwd_dq` 6·… (S, dP, dQ), `bwd_dkdv` 8·… (S, dV, dP, dK);
/// - conv3d with y/dy `[B, Co, D', H', W']` and w/dw `[Co, Ci, k, k, k]`: `fwd` [x, w, b, y],
///   `bwd_in` [dy, w, dx], `bwd_w` [dy, x, dw]: 2·B·D'H'W'·|w|; `bwd_b` [dy, db]: |dy|.
pub fn estimate_flops(k: &Kernel<'_>, params: &Params, binds: &[&GpuTensor]) -> f64 {
    let numel = |t: &GpuTensor| t.shape.iter().product::<usize>() as f64;
    let p = |i: usize| params.0.get(i).map(|&v| v as f64);
    match (k.family, k.entry) {
        ("matmul", "naive" | "tiled" | "subgroup" | "subgroup_cols") => {
            let (Some(m), Some(n), Some(kk), Some(y)) = (p(0), p(1), p(2), binds.last()) else {
                return 0.0;
            };
            if m * n == numel(y) {
                2.0 * m * n * kk
            } else {
                0.0
            }
        }
        ("matmul", "colsum") => match (p(0), p(1)) {
            (Some(m), Some(n)) => m * n,
            _ => 0.0,
        },
        (
            "attention",
            e @ ("fwd" | "bwd_dq" | "bwd_dkdv" | "fwd_sg" | "bwd_dq_sg" | "bwd_dkdv_sg"),
        ) => {
            // the subgroup backward kernels bind (q, q, k, k, ...): the keys are binding 3
            let kb = if e.starts_with("bwd") && e.ends_with("_sg") {
                2
            } else {
                1
            };
            let (Some(q), Some(kt)) = (binds.first(), binds.get(kb)) else {
                return 0.0;
            };
            if q.shape.len() != 3 || kt.shape.len() != 3 {
                return 0.0;
            }
            let f = match e.trim_end_matches("_sg") {
                "fwd" => 4.0,
                "bwd_dq" => 6.0,
                _ => 8.0,
            };
            f * numel(q) * kt.shape[1] as f64
        }
        ("conv3d", e @ ("fwd" | "bwd_in" | "bwd_w")) => {
            let (out, w) = match e {
                "fwd" => (binds.get(3), binds.get(1)),
                "bwd_in" => (binds.first(), binds.get(1)),
                _ => (binds.first(), binds.get(2)),
            };
            match (out, w) {
                (Some(o), Some(w)) if o.shape.len() == 5 && o.shape[1] > 0 => {
                    2.0 * numel(o) / o.shape[1] as f64 * numel(w)
                }
                _ => 0.0,
            }
        }
        // generated subgroup K3P1 kernel: params (batch, ci, co, d, h, w, ..)
        ("conv3d", "k3") => match (p(0), p(1), p(2), p(3), p(4), p(5)) {
            (Some(b), Some(ci), Some(co), Some(d), Some(h), Some(w)) => {
                2.0 * 27.0 * b * ci * co * d * h * w
            }
            _ => 0.0,
        },
        ("conv3d", "bwd_b") => binds.first().map(|t| numel(t)).unwrap_or(0.0),
        _ => 0.0,
    }
}

struct Pending {
    name: String,
    stage: String,
    cost: Cost,
}

/// Per-backend profiling state (exists only while profiling).
pub(crate) struct GpuProfiler {
    clock: Clock,
    set: Option<wgpu::QuerySet>,
    queries: u32,
    period_ns: f64,
    pending: Vec<Pending>,
    offset_us: Option<f64>,
}

impl GpuProfiler {
    /// A profiler for `ctx` if profiling is enabled.
    pub(crate) fn for_context(ctx: &GpuContext) -> Option<GpuProfiler> {
        if !enabled() {
            return None;
        }
        let force_wall = std::env::var("CONTACTGEN_PROFILE_CLOCK").is_ok_and(|v| v == "wall");
        let ts = ctx.has(wgpu::Features::TIMESTAMP_QUERY) && !force_wall;
        let clock = if ts { Clock::Timestamps } else { Clock::Wall };
        if let Some(c) = state().as_mut() {
            c.clock = Some(clock);
        }
        let queries = queries();
        Some(GpuProfiler {
            clock,
            queries,
            set: ts.then(|| {
                ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
                    label: Some("profiler"),
                    ty: wgpu::QueryType::Timestamp,
                    count: queries,
                })
            }),
            period_ns: ctx.queue.get_timestamp_period() as f64,
            pending: Vec::new(),
            offset_us: None,
        })
    }

    /// Submit after every dispatch (wall-clock mode).
    pub(crate) fn submit_each(&self) -> bool {
        self.clock == Clock::Wall
    }

    /// The query set is used up: submit before the next dispatch.
    pub(crate) fn full(&self) -> bool {
        self.set.is_some() && (self.pending.len() as u32 + 1) * 2 > self.queries
    }

    /// Timestamp writes bracketing the pass of the next dispatch.
    pub(crate) fn timestamp_writes(&self) -> Option<wgpu::ComputePassTimestampWrites<'_>> {
        let i = self.pending.len() as u32 * 2;
        self.set
            .as_ref()
            .map(|set| wgpu::ComputePassTimestampWrites {
                query_set: set,
                beginning_of_pass_write_index: Some(i),
                end_of_pass_write_index: Some(i + 1),
            })
    }

    /// Note the dispatch just recorded.
    pub(crate) fn push(
        &mut self,
        k: &Kernel<'_>,
        params: &Params,
        binds: &[&GpuTensor],
        cost: Option<Cost>,
    ) {
        let cost = cost.unwrap_or_else(|| Cost {
            flops: estimate_flops(k, params, binds),
            bytes: binds.iter().map(|t| t.byte_len() as f64).sum(),
        });
        self.pending.push(Pending {
            name: format!("{}::{}", k.family, k.entry),
            stage: current_stage(),
            cost,
        });
    }

    /// Before the encoder is finished: resolve this submit's queries into a readable buffer.
    pub(crate) fn resolve(
        &self,
        device: &wgpu::Device,
        enc: &mut wgpu::CommandEncoder,
    ) -> Option<wgpu::Buffer> {
        let set = self.set.as_ref()?;
        if self.pending.is_empty() {
            return None;
        }
        let n = self.pending.len() as u32 * 2;
        let bytes = n as u64 * 8;
        let resolve = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("profiler-resolve"),
            size: bytes,
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let read = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("profiler-read"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        enc.resolve_query_set(set, 0..n, &resolve, 0);
        enc.copy_buffer_to_buffer(&resolve, 0, &read, 0, bytes);
        Some(read)
    }

    /// After the submit that began at `submitted`: wait for the device, time the pending
    /// dispatches and hand them to the collector.
    pub(crate) fn collect(
        &mut self,
        device: &wgpu::Device,
        read: Option<wgpu::Buffer>,
        submitted: Instant,
    ) -> Result<()> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let pending = std::mem::take(&mut self.pending);
        let wait = |what: &str| {
            device
                .poll(wgpu::PollType::wait_indefinitely())
                .map(|_| ())
                .map_err(|e| Error::gpu(format!("profiler: waiting for the device ({what}): {e}")))
        };
        let mut times: Vec<(f64, f64)> = Vec::with_capacity(pending.len()); // (begin µs, dur µs) on the host clock
        let mut guard = state();
        let Some(c) = guard.as_mut() else {
            return Ok(()); // profiling finished meanwhile
        };
        let submit_us = submitted.duration_since(c.origin).as_secs_f64() * 1e6;
        match read {
            None => {
                drop(guard);
                wait("wall clock")?;
                let dur = submitted.elapsed().as_secs_f64() * 1e6 / pending.len() as f64;
                for i in 0..pending.len() {
                    times.push((submit_us + i as f64 * dur, dur));
                }
                guard = state();
            }
            Some(buf) => {
                drop(guard);
                let (tx, rx) = std::sync::mpsc::channel();
                buf.map_async(wgpu::MapMode::Read, .., move |r| {
                    let _ = tx.send(r);
                });
                wait("timestamps")?;
                match rx.recv() {
                    Ok(Ok(())) => {}
                    Ok(Err(e)) => {
                        return Err(Error::gpu(format!("profiler: mapping timestamps: {e}")))
                    }
                    Err(_) => {
                        return Err(Error::gpu("profiler: timestamp buffer was never mapped"))
                    }
                }
                let ticks: Vec<u64> = {
                    let view = buf
                        .get_mapped_range(..)
                        .map_err(|e| Error::gpu(format!("profiler: reading timestamps: {e}")))?;
                    bytemuck::cast_slice::<u8, u64>(&view).to_vec()
                };
                buf.unmap();
                let us = |t: u64| t as f64 * self.period_ns * 1e-3;
                let first = ticks.first().copied().map(us).unwrap_or(0.0);
                let need = submit_us - first;
                let off = match self.offset_us {
                    Some(o) if o >= need => o,
                    _ => need,
                };
                self.offset_us = Some(off);
                for pair in ticks.chunks_exact(2) {
                    let b = us(pair[0]);
                    let d = us(pair[1].saturating_sub(pair[0]));
                    times.push((b + off, d));
                }
                guard = state();
            }
        }
        if let Some(c) = guard.as_mut() {
            for (p, (ts, dur)) in pending.into_iter().zip(times) {
                c.events.push(Event {
                    name: p.name,
                    stage: p.stage,
                    flops: p.cost.flops,
                    bytes: p.cost.bytes,
                    ts_us: ts,
                    dur_us: dur,
                });
            }
        }
        Ok(())
    }
}

/// Everything one profiled run recorded.
#[derive(Clone, Debug)]
pub struct Report {
    /// None: no GPU backend was created.
    pub clock: Option<Clock>,
    pub events: Vec<Event>,
    pub stages: Vec<StageSpan>,
    /// Host wall time from [`enable`] to [`finish`].
    pub wall_us: f64,
}

/// Per-kernel totals of a [`Report`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct KernelRow {
    pub name: String,
    pub calls: usize,
    pub total_ms: f64,
    pub flops: f64,
    pub bytes: f64,
}

/// Per-stage totals of a [`Report`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StageRow {
    pub name: String,
    /// Host wall clock spent in the stage.
    pub wall_ms: f64,
    /// Summed dispatch time recorded in the stage.
    pub gpu_ms: f64,
    pub dispatches: usize,
}

fn rate(amount: f64, ms: f64, unit: f64) -> String {
    if amount <= 0.0 || ms <= 0.0 {
        "–".to_string()
    } else {
        format!("{:.2}", amount / (ms * 1e-3) / unit)
    }
}

impl Report {
    /// Kernels by total time, longest first.
    pub fn kernels(&self) -> Vec<KernelRow> {
        let mut m: BTreeMap<&str, KernelRow> = BTreeMap::new();
        for e in &self.events {
            let r = m.entry(&e.name).or_insert_with(|| KernelRow {
                name: e.name.clone(),
                ..Default::default()
            });
            r.calls += 1;
            r.total_ms += e.dur_us * 1e-3;
            r.flops += e.flops;
            r.bytes += e.bytes;
        }
        let mut v: Vec<KernelRow> = m.into_values().collect();
        v.sort_by(|a, b| b.total_ms.total_cmp(&a.total_ms).then(a.name.cmp(&b.name)));
        v
    }

    /// Stages in order of first appearance (then dispatches outside any stage, as [`NO_STAGE`]).
    pub fn stage_rows(&self) -> Vec<StageRow> {
        let mut v: Vec<StageRow> = Vec::new();
        fn row<'a>(v: &'a mut Vec<StageRow>, name: &str) -> &'a mut StageRow {
            if let Some(i) = v.iter().position(|r| r.name == name) {
                return &mut v[i];
            }
            v.push(StageRow {
                name: name.to_string(),
                ..Default::default()
            });
            v.last_mut().expect("just pushed")
        }
        for s in &self.stages {
            row(&mut v, &s.name).wall_ms += s.dur_us * 1e-3;
        }
        for e in &self.events {
            let r = row(&mut v, &e.stage);
            r.gpu_ms += e.dur_us * 1e-3;
            r.dispatches += 1;
        }
        v
    }

    /// The printed table (kernels, then stages).
    pub fn table(&self) -> String {
        let mut s = String::new();
        let clock = match self.clock {
            Some(Clock::Timestamps) => "GPU timestamp queries, one compute pass per dispatch",
            Some(Clock::Wall) => "host wall clock, one submit per dispatch",
            Some(Clock::Host) => "CPU backend, host wall clock per op",
            None => "no GPU backend was used",
        };
        let ks = self.kernels();
        let total: f64 = ks.iter().map(|r| r.total_ms).sum();
        let calls: usize = ks.iter().map(|r| r.calls).sum();
        let _ = writeln!(s, "profile ({clock})");
        let _ = writeln!(
            s,
            "{:<28} {:>7} {:>11} {:>7} {:>9} {:>9}",
            "kernel", "calls", "total ms", "share", "GFLOP/s", "GB/s"
        );
        for r in &ks {
            let share = if total > 0.0 {
                100.0 * r.total_ms / total
            } else {
                0.0
            };
            let _ = writeln!(
                s,
                "{:<28} {:>7} {:>11.3} {:>6.1}% {:>9} {:>9}",
                r.name,
                r.calls,
                r.total_ms,
                share,
                rate(r.flops, r.total_ms, 1e9),
                rate(r.bytes, r.total_ms, 1e9)
            );
        }
        let flops: f64 = ks.iter().map(|r| r.flops).sum();
        let bytes: f64 = ks.iter().map(|r| r.bytes).sum();
        let _ = writeln!(
            s,
            "{:<28} {:>7} {:>11.3} {:>6.1}% {:>9} {:>9}",
            "total",
            calls,
            total,
            if total > 0.0 { 100.0 } else { 0.0 },
            rate(flops, total, 1e9),
            rate(bytes, total, 1e9)
        );
        let wall = self.wall_us * 1e-3;
        let _ = writeln!(
            s,
            "run wall time {wall:.3} ms; kernels {total:.3} ms ({:.1}% of the run)",
            if wall > 0.0 {
                100.0 * total / wall
            } else {
                0.0
            }
        );
        let _ = writeln!(s);
        let _ = writeln!(
            s,
            "{:<28} {:>11} {:>11} {:>11}",
            "stage", "wall ms", "kernel ms", "dispatches"
        );
        for r in self.stage_rows() {
            // dispatches outside any stage have no host span
            let wall = if r.name == NO_STAGE && r.wall_ms == 0.0 {
                "–".to_string()
            } else {
                format!("{:.3}", r.wall_ms)
            };
            let _ = writeln!(
                s,
                "{:<28} {:>11} {:>11.3} {:>11}",
                r.name, wall, r.gpu_ms, r.dispatches
            );
        }
        s
    }

    /// Chrome/Perfetto trace: one `"X"` event per dispatch (tid 2, cat `kernel`, args stage,
    /// flops, bytes), stages as `"B"`/`"E"` pairs on tid 1; times in µs.
    pub fn trace_json(&self) -> serde_json::Value {
        let mut ev = vec![
            json!({"name": "process_name", "ph": "M", "pid": 1, "tid": 0, "args": {"name": "contactgen"}}),
            json!({"name": "thread_name", "ph": "M", "pid": 1, "tid": 1, "args": {"name": "stages (host)"}}),
            json!({"name": "thread_name", "ph": "M", "pid": 1, "tid": 2, "args": {"name": "dispatches"}}),
        ];
        for s in &self.stages {
            ev.push(json!({"name": s.name, "cat": "stage", "ph": "B", "ts": s.start_us, "pid": 1, "tid": 1}));
            ev.push(json!({"name": s.name, "cat": "stage", "ph": "E", "ts": s.start_us + s.dur_us, "pid": 1, "tid": 1}));
        }
        for e in &self.events {
            ev.push(json!({
                "name": e.name, "cat": "kernel", "ph": "X", "ts": e.ts_us, "dur": e.dur_us,
                "pid": 1, "tid": 2,
                "args": {"stage": e.stage, "flops": e.flops, "bytes": e.bytes},
            }));
        }
        json!({"traceEvents": ev, "displayTimeUnit": "ms"})
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ev(name: &str, stage: &str, dur_us: f64, flops: f64) -> Event {
        Event {
            name: name.into(),
            stage: stage.into(),
            flops,
            bytes: 1e6,
            ts_us: 0.0,
            dur_us,
        }
    }

    #[test]
    fn kernel_and_stage_totals() {
        let r = Report {
            clock: Some(Clock::Wall),
            events: vec![
                ev("matmul::tiled", "a", 1000.0, 2e9),
                ev("norms::ln_fwd", "b", 500.0, 0.0),
                ev("matmul::tiled", "b", 1000.0, 2e9),
            ],
            stages: vec![StageSpan {
                name: "a".into(),
                start_us: 0.0,
                dur_us: 4000.0,
            }],
            wall_us: 5000.0,
        };
        let k = r.kernels();
        assert_eq!(k[0].name, "matmul::tiled");
        assert_eq!(k[0].calls, 2);
        assert!((k[0].total_ms - 2.0).abs() < 1e-9);
        let st = r.stage_rows();
        assert_eq!(st.len(), 2);
        assert_eq!((st[0].name.as_str(), st[0].dispatches), ("a", 1));
        assert!((st[0].wall_ms - 4.0).abs() < 1e-9);
        assert_eq!((st[1].name.as_str(), st[1].dispatches), ("b", 2));
        let t = r.table();
        // 4e9 FLOP in 2 ms = 2000 GFLOP/s; ln_fwd declares none
        assert!(t.contains("2000.00"), "{t}");
        assert!(
            t.lines()
                .any(|l| l.starts_with("norms::ln_fwd") && l.contains('–')),
            "{t}"
        );
        let j = r.trace_json();
        let xs = j["traceEvents"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|e| e["ph"] == "X")
            .count();
        assert_eq!(xs, 3);
    }
}
