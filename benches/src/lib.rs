//! Shared helpers of the criterion benchmarks in `benches/`.
//!
//! With the default `jemalloc` feature every benchmark runs on jemalloc, the allocator of the
//! `xtask` binary, so the numbers are those a user's training and certification runs see.

// Training and bisection allocate and free megabyte-sized tensors at every operation. glibc
// hands such blocks back to the kernel and the next operation faults them in again, zeroed
// page by page; jemalloc keeps freed pages for reuse (docs/performance.md).
#[cfg(all(feature = "jemalloc", not(target_env = "msvc")))]
#[global_allocator]
static ALLOCATOR: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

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
