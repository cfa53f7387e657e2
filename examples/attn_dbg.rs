use contactgen::Backend;
fn main() {
    let be = contactgen::gpu::GpuBackend::new().unwrap();
    let cpu = contactgen::ops::CpuBackend;
    for &(lq, lk, h, d) in &[(64usize, 500usize, 1usize, 64usize), (4, 1374, 1, 64)] {
        let r = |n: usize, s: u32| {
            (0..n)
                .map(|i| {
                    (((i as u32).wrapping_mul(2654435761).wrapping_add(s)) % 1000) as f32 / 500.0
                        - 1.0
                })
                .collect::<Vec<f32>>()
        };
        let (q, k, v) = (r(lq * h * d, 1), r(lk * h * d, 2), r(lk * h * d, 3));
        let g = {
            let q = be.upload(&[1, lq, h * d], &q).unwrap();
            let k = be.upload(&[1, lk, h * d], &k).unwrap();
            let v = be.upload(&[1, lk, h * d], &v).unwrap();
            be.download(&be.attention(&q, &k, &v, h, None, 0.125).unwrap())
                .unwrap()
        };
        let c = {
            let q = cpu.upload(&[1, lq, h * d], &q).unwrap();
            let k = cpu.upload(&[1, lk, h * d], &k).unwrap();
            let v = cpu.upload(&[1, lk, h * d], &v).unwrap();
            cpu.download(&cpu.attention(&q, &k, &v, h, None, 0.125).unwrap())
                .unwrap()
        };
        let mut nv = vec![0f32; lq * d];
        for i in 0..lq {
            let mut sc: Vec<f64> = (0..lk)
                .map(|j| {
                    (0..d)
                        .map(|t| q[i * d + t] as f64 * k[j * d + t] as f64)
                        .sum::<f64>()
                        * 0.125
                })
                .collect();
            let m = sc.iter().cloned().fold(f64::MIN, f64::max);
            let mut l = 0.0;
            for s in sc.iter_mut() {
                *s = (*s - m).exp();
                l += *s;
            }
            for t in 0..d {
                nv[i * d + t] = (sc
                    .iter()
                    .enumerate()
                    .map(|(j, p)| p * v[j * d + t] as f64)
                    .sum::<f64>()
                    / l) as f32;
            }
        }
        println!("naive {:?}", &nv[..3]);
        let bad: Vec<usize> = (0..g.len())
            .filter(|&i| (g[i] - c[i]).abs() > 1e-4)
            .collect();
        println!(
            "{lq}x{lk} h{h} d{d}: {} bad, first {:?} g {:?} c {:?}",
            bad.len(),
            &bad[..bad.len().min(8)],
            &g[..3],
            &c[..3]
        );
    }
}
