//! Shared helpers of the criterion benchmarks in `benches/`.

/// Deterministic inputs in `[-1, 1)`: the same buffer for the same `(seed, len)` on every run
/// and machine, so benchmark inputs do not depend on a random number generator.
pub fn buffer(seed: u32, len: usize) -> Vec<f32> {
    (0..len as u32)
        .map(|i| {
            ((i.wrapping_mul(2654435761).wrapping_add(seed * 40503)) >> 8) as f32
                / (1u32 << 23) as f32
                - 1.0
        })
        .collect()
}
