//! contactgen's own seeded RNG (documented so anyone can regenerate a noise tensor):
//! SplitMix64 (Steele, Lea & Flood 2014: state += 0x9E3779B97F4A7C15, then the
//! xor-shift-multiply finaliser with 0xBF58476D1CE4E5B9 and 0x94D049BB133111EB) produces 64-bit
//! words; a uniform in (0, 1) is `((w >> 11) + 0.5) / 2^53`; standard normals come in pairs from
//! the Box–Muller transform `√(−2 ln u₁)·(cos 2πu₂, sin 2πu₂)` computed in f64 and rounded to f32.
//! It does not reproduce PyTorch's generator; parity tests pass upstream noise as a tensor.

/// SplitMix64 with a Box–Muller normal sampler.
#[derive(Clone, Debug)]
pub struct Rng {
    state: u64,
    spare: Option<f64>,
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng {
            state: seed,
            spare: None,
        }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in the open interval (0, 1).
    pub fn uniform(&mut self) -> f64 {
        (((self.next_u64() >> 11) as f64) + 0.5) / (1u64 << 53) as f64
    }

    /// One standard normal.
    pub fn normal(&mut self) -> f64 {
        if let Some(s) = self.spare.take() {
            return s;
        }
        let u1 = self.uniform();
        let u2 = self.uniform();
        let r = (-2.0 * u1.ln()).sqrt();
        let th = 2.0 * std::f64::consts::PI * u2;
        self.spare = Some(r * th.sin());
        r * th.cos()
    }

    /// `n` standard normals as f32.
    pub fn normals(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.normal() as f32).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deterministic_and_roughly_standard() {
        let a = Rng::new(7).normals(20000);
        let b = Rng::new(7).normals(20000);
        assert_eq!(a, b);
        assert_ne!(a, Rng::new(8).normals(20000));
        let n = a.len() as f64;
        let mean = a.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var = a.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "var {var}");
    }
}
