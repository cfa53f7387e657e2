//! `contactgen bench kernels [--quick] [--json] [--iters N] [--only FAMILIES]`: median time,
//! GFLOP/s and GB/s of the main kernels at the model's shapes. `--only` takes a comma list of
//! `matmul` (forward against the CPU sgemm), `linear_bwd`, `attention`, `conv3d`. GPU time
//! comes from timestamp queries around the kernel's compute pass when the adapter has
//! TIMESTAMP_QUERY, else wall clock around submit + wait.

use super::args::Args;
use crate::backend::{Backend, Conv3dKind, HostData};
use crate::gpu::{GpuBackend, GpuTensor};
use crate::ops::matmul::gpu::linear;
use crate::{Error, Result};
use std::time::Instant;

struct Row {
    kernel: String,
    shape: String,
    median_ms: f64,
    gflops: f64,
    gbps: f64,
}

impl Row {
    /// A row from the median time and the op's FLOP and byte counts.
    fn new(kernel: &str, shape: String, median_ms: f64, flops: f64, bytes: f64) -> Row {
        Row {
            kernel: kernel.into(),
            shape,
            median_ms,
            gflops: flops / median_ms / 1e6,
            gbps: bytes / median_ms / 1e6,
        }
    }
}

fn rand_vec(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        })
        .collect()
}

fn f16_weight(be: &GpuBackend, shape: &[usize], seed: u64) -> Result<GpuTensor> {
    let n: usize = shape.iter().product();
    let v: Vec<half::f16> = rand_vec(n, seed)
        .iter()
        .map(|&x| half::f16::from_f32(x * 0.1))
        .collect();
    be.upload_weight(shape, HostData::F16(&v))
}

/// Threads the CPU sgemm uses: `$MATMUL_NUM_THREADS` (matrixmultiply's own variable), else
/// all available cores.
fn sgemm_threads() -> usize {
    std::env::var("MATMUL_NUM_THREADS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// Median ms of `C[m, n] = A[m, k]·Bᵀ` (B `[n, k]`, the layout of our linear weights) with
/// matrixmultiply's multithreaded sgemm, the optimised CPU reference of issue 4.
fn cpu_sgemm_ms(m: usize, k: usize, n: usize, iters: usize) -> f64 {
    if std::env::var("MATMUL_NUM_THREADS").is_err() {
        // matrixmultiply reads this once; set it before the first call
        std::env::set_var("MATMUL_NUM_THREADS", sgemm_threads().to_string());
    }
    let a = rand_vec(m * k, 1);
    let b = rand_vec(n * k, 2);
    let mut c = vec![0f32; m * n];
    let run = |c: &mut [f32]| {
        // SAFETY: a is m×k row-major (strides k, 1), b is n×k row-major read as its k×n
        // transpose (strides 1, k), c is m×n row-major; all slices hold exactly that many values.
        unsafe {
            matrixmultiply::sgemm(
                m,
                k,
                n,
                1.0,
                a.as_ptr(),
                k as isize,
                1,
                b.as_ptr(),
                1,
                k as isize,
                0.0,
                c.as_mut_ptr(),
                n as isize,
                1,
            )
        }
    };
    run(&mut c);
    let mut ts: Vec<f64> = (0..iters.max(1))
        .map(|_| {
            let t0 = Instant::now();
            run(&mut c);
            t0.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ts.sort_by(|a, b| a.total_cmp(b));
    ts[ts.len() / 2]
}

/// Median ms of `iters` runs of `f` (after one warm-up run that also compiles the pipelines).
fn time_it(be: &GpuBackend, iters: usize, f: &dyn Fn() -> Result<GpuTensor>) -> Result<f64> {
    let (warm, _) = be.timed(f)?;
    drop(warm);
    let mut ts = Vec::with_capacity(iters);
    for _ in 0..iters {
        let t0 = Instant::now();
        let (out, gpu_ms) = be.timed(f)?;
        be.sync()?;
        let wall = t0.elapsed().as_secs_f64() * 1e3;
        drop(out);
        ts.push(gpu_ms.filter(|&g| g > 0.0).unwrap_or(wall));
    }
    ts.sort_by(|a, b| a.total_cmp(b));
    Ok(ts[ts.len() / 2])
}

pub fn run(rest: &[String]) -> Result<i32> {
    let a = Args::parse(rest, &["quick", "json"])?;
    let quick = a.flag("quick");
    let json = a.flag("json");
    let iters: usize = a.parse_or("iters", if quick { 3 } else { 5 })?;
    let only: Option<Vec<String>> = a
        .get("only")
        .map(|s| s.split(',').map(|f| f.trim().to_string()).collect());
    a.finish()?;
    if iters == 0 {
        return Err(Error::usage("--iters must be ≥ 1"));
    }
    const FAMILIES: [&str; 4] = ["matmul", "linear_bwd", "attention", "conv3d"];
    if let Some(bad) = only
        .iter()
        .flatten()
        .find(|f| !FAMILIES.contains(&f.as_str()))
    {
        return Err(Error::usage(format!(
            "--only: unknown kernel family '{bad}' (expected a comma list of {})",
            FAMILIES.join(", ")
        )));
    }
    let runs = |family: &str| only.as_ref().is_none_or(|o| o.iter().any(|f| f == family));
    let be = GpuBackend::new()?;
    if !json {
        println!(
            "adapter: {} ({:?}), matmul path {:?}",
            be.ctx.info.name,
            be.ctx.info.backend,
            be.matmul_path()
        );
    }
    let mut rows = Vec::new();
    let mut push = |r: Row, json: bool| {
        if !json {
            println!(
                "{:<12} {:<28} {:>10.3} ms {:>9.2} GFLOP/s {:>8.2} GB/s",
                r.kernel, r.shape, r.median_ms, r.gflops, r.gbps
            );
        }
        rows.push(r);
    };

    // matmul M×K×N, f16 weights
    let mm: &[(usize, usize, usize)] = if quick {
        &[(4096, 1024, 1024)]
    } else {
        &[(4096, 1024, 1024), (4096, 1024, 4096), (4096, 4096, 1024)]
    };
    for &(m, k, n) in mm.iter().filter(|_| runs("matmul")) {
        let x = be.upload(&[m, k], &rand_vec(m * k, 1))?;
        let w = f16_weight(&be, &[n, k], 2)?;
        let b = f16_weight(&be, &[n], 3)?;
        let ms = time_it(&be, iters, &|| linear(&be, &x, &w, Some(&b)))?;
        let fl = 2.0 * (m * k * n) as f64;
        let by = (m * k * 4 + n * k * 2 + m * n * 4) as f64;
        push(
            Row::new("matmul_f16", format!("{m}x{k}x{n}"), ms, fl, by),
            json,
        );
        // the same product on the CPU with an optimised sgemm (f32 weights), in the same run
        let cpu_ms = cpu_sgemm_ms(m, k, n, iters);
        push(
            Row::new(
                "sgemm_cpu",
                format!("{m}x{k}x{n}"),
                cpu_ms,
                fl,
                (m * k * 4 + n * k * 4 + m * n * 4) as f64,
            ),
            json,
        );
        if !json {
            println!(
                "{:<12} {:<28} GPU matmul_f16 / CPU sgemm = {:.3} (matrixmultiply, {} threads)",
                "ratio",
                format!("{m}x{k}x{n}"),
                cpu_ms / ms,
                sgemm_threads()
            );
        }
    }

    // linear backward at M×K×N: dX = dY·W (f16 W) and dW = dYᵀ·X
    for &(m, k, n) in mm[..1].iter().filter(|_| runs("linear_bwd")) {
        let x = be.upload(&[m, k], &rand_vec(m * k, 1))?;
        let dy = be.upload(&[m, n], &rand_vec(m * n, 10))?;
        let w = f16_weight(&be, &[n, k], 2)?;
        let fl = 2.0 * (m * k * n) as f64;
        let by = (m * k * 4 + n * k * 2 + m * n * 4) as f64;
        let ms = time_it(&be, iters, &|| be.linear_backward(&dy, &w))?;
        push(
            Row::new("matmul_dx_f16", format!("{m}x{k}x{n}"), ms, fl, by),
            json,
        );
        let ms = time_it(&be, iters, &|| Ok(be.linear_backward_weight(&dy, &x)?.0))?;
        push(
            Row::new("matmul_dw", format!("{m}x{k}x{n}"), ms, fl, by),
            json,
        );
    }

    // attention Lq × Lk × heads × head dim (forward; `bwd`: forward + dq, dk, dv)
    let at: &[(usize, usize, usize, usize, bool)] = if quick {
        &[
            (512, 512, 16, 64, false),
            (512, 1374, 16, 64, false),
            (1024, 1024, 4, 16, false),
            (256, 1374, 16, 64, true),
        ]
    } else {
        &[
            (4096, 4096, 16, 64, false),
            (4096, 1374, 16, 64, false),
            (4096, 4112, 16, 64, false),
            (4096, 4096, 4, 16, false),
            (4096, 1374, 16, 64, true),
            (4096, 4096, 4, 16, true),
        ]
    };
    for &(lq, lk, h, d, bwd) in at.iter().filter(|_| runs("attention")) {
        let q = be.upload(&[1, lq, h * d], &rand_vec(lq * h * d, 4))?;
        let k = be.upload(&[1, lk, h * d], &rand_vec(lk * h * d, 5))?;
        let v = be.upload(&[1, lk, h * d], &rand_vec(lk * h * d, 6))?;
        let ms = if bwd {
            time_it(&be, iters, &|| {
                Ok(be.attention_backward(&q, &k, &v, h, None, 0.125, &q)?.0)
            })?
        } else {
            time_it(&be, iters, &|| be.attention(&q, &k, &v, h, None, 0.125))?
        };
        // forward 2 products; backward recomputes the forward and does 5 more
        let fl = if bwd { 14.0 } else { 4.0 } * (lq * lk * h * d) as f64;
        let by = ((2 * lq + 2 * lk) * h * d * 4) as f64 * if bwd { 3.0 } else { 1.0 };
        push(
            Row::new(
                if bwd { "attention_bwd" } else { "attention" },
                format!("{lq}x{lk} h{h} d{d}"),
                ms,
                fl,
                by,
            ),
            json,
        );
    }

    // conv3d K3P1 at res³ × channels
    let cv: &[(usize, usize)] = if quick {
        &[(16, 64)]
    } else {
        &[(64, 32), (32, 128), (16, 512)]
    };
    for &(r, c) in cv.iter().filter(|_| runs("conv3d")) {
        let s = r * r * r;
        let x = be.upload(&[1, c, r, r, r], &rand_vec(s * c, 7))?;
        let w = f16_weight(&be, &[c, c, 3, 3, 3], 8)?;
        let b = f16_weight(&be, &[c], 9)?;
        let ms = time_it(&be, iters, &|| {
            be.conv3d(Conv3dKind::K3P1, &x, &w, Some(&b))
        })?;
        let fl = 2.0 * (s * c * c * 27) as f64;
        let by = (2 * s * c * 4 + c * c * 27 * 2) as f64;
        push(
            Row::new("conv3d_k3p1", format!("{r}^3x{c}"), ms, fl, by),
            json,
        );
    }

    if json {
        let v: Vec<serde_json::Value> = rows
            .iter()
            .map(|r| serde_json::json!({"kernel": r.kernel, "shape": r.shape, "median_ms": r.median_ms, "gflops": r.gflops, "gbps": r.gbps}))
            .collect();
        println!("{}", serde_json::Value::Array(v));
    }
    Ok(0)
}
