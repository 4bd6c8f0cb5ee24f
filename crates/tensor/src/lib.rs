//! The tensor layer shared by the LILAD models: which burn backend runs, the
//! device it runs on, seeded parameter initialisation ([`ParamInit`]), and the conversions between the dataset's flat
//! `f32` buffers and tensors. `ops` holds the fused operations the models use, and
//! `FusedAdam` is burn's Adam with its steps fused into one pass per parameter.
//!
//! burn 0.22 picks its backend at run time through [`Device`]; models and
//! tensors carry no backend type. This crate is the only place in the
//! workspace that names a backend: everything else asks a [`BackendKind`] for
//! a device.
//!
//! ```
//! use lilad_tensor::{BackendKind, tensor_from_f32};
//!
//! let backend: BackendKind = "flex".parse().unwrap();
//! let device = backend.device();
//! // A batch of 2 prompts, 3 pairs each, 1-dimensional states.
//! let x = tensor_from_f32(&[0.0, 1.0, 2.0, 3.0, 4.0, 5.0], [2, 3, 1], &device);
//! assert_eq!(x.dims(), [2, 3, 1]);
//! ```
//!
//! `cargo run -p lilad-tensor --example backend_round_trip [-- BACKEND]` picks a backend by
//! name and round-trips a tensor through its device.

mod adam;
mod backend;
mod convert;
mod init;
pub mod ops;

pub use adam::FusedAdam;
pub use backend::{BackendKind, ParseBackendError};
pub use convert::{ShapeError, tensor_from_f32, tensor_to_vec, try_tensor_from_f32};
pub use init::ParamInit;

/// The burn tensor types the models are written against, re-exported so the
/// workspace uses one burn through one crate.
pub use burn::tensor::{Bool, DType, Device, Int, Tensor, TensorData};
