//! Shared helpers of the GPU-vs-CPU parity tests: one GpuBackend per test thread, seeded random
//! inputs, and `parity!` which runs the same generic body on the GPU and on `CpuBackend` and
//! compares every output with `assert_close` (prints op, worst index and both values).
#![allow(dead_code)]

use contactgen::gpu::GpuBackend;
use std::rc::Rc;

thread_local! {
    static GPU: Rc<GpuBackend> = Rc::new(GpuBackend::new().expect("GPU adapter (install lavapipe)"));
}

/// This thread's GPU backend.
pub fn gpu() -> Rc<GpuBackend> {
    GPU.with(|g| g.clone())
}

/// Seeded uniform values in [-1, 1).
pub fn rnd(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_add(0x9E37_79B9_7F4A_7C15);
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 23) as f32) - 1.0
        })
        .collect()
}

/// The same values rounded to f16.
pub fn f16s(v: &[f32]) -> Vec<half::f16> {
    v.iter().map(|&x| half::f16::from_f32(x)).collect()
}

/// `parity!(name, tol, |be| { ...; Ok(vec![out0, out1]) })`: the body is a generic function of
/// `be: &B` (B: Backend) returning the downloaded outputs; run on GPU and CPU and compared.
#[macro_export]
macro_rules! parity {
    ($what:expr, $tol:expr, |$be:ident| $body:block) => {{
        #[allow(unused_imports)]
        use contactgen::{Backend, HostData, TensorInfo};
        fn body<B: contactgen::Backend>($be: &B) -> contactgen::Result<Vec<Vec<f32>>> $body
        let g = body(&*$crate::gpu_support::gpu()).unwrap_or_else(|e| panic!("{} on GPU: {e}", $what));
        let c = body(&contactgen::ops::CpuBackend).unwrap_or_else(|e| panic!("{} on CPU: {e}", $what));
        assert_eq!(g.len(), c.len());
        for (i, (a, b)) in g.iter().zip(&c).enumerate() {
            $crate::common::assert_close(&format!("{} output {i} ({} values)", $what, b.len()), a, b, $tol);
        }
    }};
}
