//! Inputs shared by the certification tests.

/// Values uniform in `[-scale, scale)` from a seeded linear congruential generator.
pub fn values(seed: u64, n: usize, scale: f32) -> Vec<f32> {
    let mut s = seed | 1;
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0) * scale
        })
        .collect()
}

/// A context of `pairs` pairs of `dim`-dimensional states, `y = 0.8 x`.
pub fn context(seed: u64, pairs: usize, dim: usize) -> (Vec<f32>, Vec<f32>) {
    let x = values(seed, pairs * dim, 1.0);
    let y = x.iter().map(|v| 0.8 * v).collect();
    (x, y)
}
