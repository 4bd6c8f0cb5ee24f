//! Shared helpers of the criterion benchmarks in `benches/`.
//!
//! With the default `mimalloc` feature every benchmark runs on mimalloc, the allocator of the
//! `xtask` binary, so the numbers are those a user's training and certification runs see;
//! `--no-default-features` measures with the system allocator.

// Training and bisection allocate and free megabyte-sized tensors at every operation. glibc
// hands such blocks back to the kernel and the next operation faults them in again, zeroed
// page by page; mimalloc keeps freed pages for reuse (docs/performance.md).
#[cfg(feature = "mimalloc")]
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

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
