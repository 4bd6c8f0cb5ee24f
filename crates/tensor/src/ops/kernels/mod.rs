//! The fused operations' `f32` loops, one module per operation, on slices.
//!
//! Branch-free, so that the loops vectorise: [`pulp::Arch::dispatch`] runs each one compiled
//! for the widest extensions the CPU has (AVX2 and FMA on x86-64), chosen at run time. Each
//! loop is the body of a [`pulp::WithSimd`] implementation (`simd_kernel!`), which `dispatch`
//! inlines into a function compiled with those extensions.
//!
//! - `math`: `erf`, `exp` and the normal distribution function the others inline
//! - `gelu`: the exact GELU and its derivative
//! - `softmax`: the softmax's backward pass
//! - `layer_norm`: LayerNorm's backward pass
//! - `adam`: one Adam step
//! - `linear`: the linear layer's products, `gemm` into buffers of our own (the workspace's
//!   only `unsafe` code)
//! - `attention`: multi-head attention over prefixes of a context, forward and backward

pub(crate) mod adam;
pub(crate) mod attention;
pub(crate) mod gelu;
pub(crate) mod layer_norm;
pub(crate) mod linear;
mod math;
pub(crate) mod softmax;
