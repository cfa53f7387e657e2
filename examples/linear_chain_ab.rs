//! Two ways of running DINOv2 ViT-L's 96 chained linears (24 blocks, each with its own four
//! weights, as `examples/linear_chain` builds them), alternated call by call on the same input
//! (the order swapped every call), so that a shared host's drift hits both sides alike. Prints
//! each chain's two totals, their ratio and the per-shape ratios, then the medians
//! (`docs/cpu-backend.md`, "Huge pages for the large buffers, and matrixmultiply in the model").
//!
//! `cargo run --release --example linear_chain_ab -- mm|thp [CHAINS]` (default 8):
//! - `mm`: `ops::matmul::linear` against `matrixmultiply::sgemm` (`x·Wᵀ` through its strides,
//!   bias rows copied first; set `MATMUL_NUM_THREADS=2` for its threads), ratio ours / mm;
//! - `thp`: `linear` with every ≥ 4 MiB block of one side (its weights, inputs and outputs)
//!   made through `contactgen::alloc::HugePageAlloc` against the system allocator, ratio
//!   huge pages / system. This example's allocator picks the side per request; it frees a
//!   block through `System` either way (glibc's `free` takes any block, whatever alignment it
//!   was made with).
use contactgen::alloc::{HugePageAlloc, HUGE_MIN};
use contactgen::ops::matmul::linear;
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

#[path = "common/dinov2_linears.rs"]
mod dinov2_linears;
use dinov2_linears::{bias, first_input, next_input, weights, BLOCKS, M, SHAPES};

/// Whether large requests go through `HugePageAlloc` now (`thp` mode's side 1).
static HUGE: AtomicBool = AtomicBool::new(false);

struct Switch;

/// The allocator that serves `l` now: `HugePageAlloc` for a large request while `HUGE` is set.
fn side(l: Layout) -> &'static dyn GlobalAlloc {
    if HUGE.load(Ordering::Relaxed) && l.size() >= HUGE_MIN {
        &HugePageAlloc
    } else {
        &System
    }
}

// SAFETY: every block comes from `System` (directly or through `HugePageAlloc`, which serves
// from `System`); freeing goes to glibc's `free`, which accepts any of them.
unsafe impl GlobalAlloc for Switch {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        // SAFETY: forwarded under the caller's contract
        unsafe { side(l).alloc(l) }
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        // SAFETY: forwarded under the caller's contract
        unsafe { side(l).alloc_zeroed(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: see the impl's comment
        unsafe { System.dealloc(p, l) }
    }
}

#[global_allocator]
static ALLOC: Switch = Switch;

/// `y = x·Wᵀ + b` through matrixmultiply: `x [m, k]`, `w [n, k]`.
fn mm_linear(x: &[f32], m: usize, k: usize, w: &[f32], n: usize, b: &[f32]) -> Vec<f32> {
    let mut y = vec![0f32; m * n];
    for row in y.chunks_exact_mut(n) {
        row.copy_from_slice(&b[..n]);
    }
    // SAFETY: x is m × k (row stride k), w read as its transpose k × n (row stride 1, column
    // stride k), y is m × n (row stride n); all three hold those many elements.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            x.as_ptr(),
            k as isize,
            1,
            w.as_ptr(),
            1,
            k as isize,
            1.0,
            y.as_mut_ptr(),
            n as isize,
            1,
        );
    }
    y
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let mode = std::env::args().nth(1).unwrap_or_default();
    let thp = match mode.as_str() {
        "thp" => true,
        "mm" => false,
        _ => {
            eprintln!("usage: linear_chain_ab mm|thp [CHAINS]");
            std::process::exit(2);
        }
    };
    let chains: usize = std::env::args()
        .nth(2)
        .and_then(|s| s.parse().ok())
        .unwrap_or(8)
        .max(1);
    let (m, blocks, shapes) = (M, BLOCKS, SHAPES);
    let w0 = weights();
    // in `thp` mode side 1 has its own weights, made on huge pages; in `mm` both read w0
    HUGE.store(thp, Ordering::Relaxed);
    let w1 = if thp { weights() } else { Vec::new() };
    HUGE.store(false, Ordering::Relaxed);
    let bias = bias();
    let x0 = first_input();
    let (mut ratios, mut per_ratio) = (Vec::new(), vec![Vec::new(); 4]);
    for chain in 0..chains {
        let (mut tot, mut per) = ([0f64; 2], [[0f64; 4]; 2]);
        let mut x = x0.clone();
        let mut first = chain % 2;
        for b in 0..blocks {
            for (s, &(k, n)) in shapes.iter().enumerate() {
                let input = next_input(&mut x, k);
                let mut outs = [Vec::new(), Vec::new()];
                for side in [first, 1 - first] {
                    HUGE.store(thp && side == 1, Ordering::Relaxed);
                    // each side reads its own copy of the input, made by its allocator
                    let inp = input.clone();
                    let t = Instant::now();
                    outs[side] = if side == 1 && !thp {
                        mm_linear(&inp, m, k, &w0[b][s], n, &bias)
                    } else {
                        let w = if side == 1 { &w1[b][s] } else { &w0[b][s] };
                        linear(&inp, m, k, w, n, Some(&bias[..n]))
                    };
                    let e = t.elapsed().as_secs_f64();
                    drop(inp);
                    HUGE.store(false, Ordering::Relaxed);
                    per[side][s] += e;
                    tot[side] += e;
                }
                first = 1 - first;
                x = std::mem::take(&mut outs[0]);
            }
        }
        std::hint::black_box(&x);
        // thp: huge pages (side 1) / system (side 0); mm: ours (side 0) / mm (side 1)
        let ratio = |one: f64, zero: f64| if thp { one / zero } else { zero / one };
        let r = ratio(tot[1], tot[0]);
        let shape_r: Vec<f64> = (0..4).map(|s| ratio(per[1][s], per[0][s])).collect();
        println!(
            "chain {chain}: side 0 {:.3} s, side 1 {:.3} s, {} {:.3} (qkv {:.3}, proj {:.3}, fc1 {:.3}, fc2 {:.3})",
            tot[0],
            tot[1],
            if thp { "huge pages / system" } else { "ours / mm" },
            r,
            shape_r[0],
            shape_r[1],
            shape_r[2],
            shape_r[3]
        );
        ratios.push(r);
        for (s, q) in shape_r.into_iter().enumerate() {
            per_ratio[s].push(q);
        }
    }
    let med: Vec<String> = per_ratio
        .into_iter()
        .map(|v| format!("{:.3}", median(v)))
        .collect();
    println!(
        "median {:.3} over {chains} chains (qkv {}, proj {}, fc1 {}, fc2 {})",
        median(ratios),
        med[0],
        med[1],
        med[2],
        med[3]
    );
}
