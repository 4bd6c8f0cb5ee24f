//! Inputs shared by the certification tests.

use lilad_icl_transformer::InContextTransformerConfig;

/// The tests' tiny transformer on `dim`-dimensional states: 16 wide, 2 layers, 2 heads, a
/// context of at most 12 pairs.
pub fn tiny(dim: usize, output_dim: usize) -> InContextTransformerConfig {
    InContextTransformerConfig::new(dim, output_dim)
        .with_d_model(16)
        .with_n_layer(2)
        .with_n_head(2)
        .with_max_context(12)
}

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

/// Whether two rollouts are the same bit for bit: states, `gamma`, `V` and the certificate
/// (compared through `Debug`, so that a NaN ratio equals itself).
pub fn same_bits(a: &lilad_certify::CertifiedRollout, b: &lilad_certify::CertifiedRollout) -> bool {
    let bits64 = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    bits(&a.states) == bits(&b.states)
        && bits64(&a.gamma) == bits64(&b.gamma)
        && bits(&a.lyapunov) == bits(&b.lyapunov)
        && format!("{:?}", a.certificate) == format!("{:?}", b.certificate)
}

/// The bits of each value, so that comparisons are exact (`-0.0` apart from `0.0`, NaN equal
/// to itself).
pub fn bits(values: &[f32]) -> Vec<u32> {
    values.iter().map(|x| x.to_bits()).collect()
}
