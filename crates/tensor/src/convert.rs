//! Conversions between flat row-major `f32` buffers and tensors.
//!
//! The dataset crate hands prompt batches as `Vec<f32>` buffers of shape
//! `[batch, pairs, dim]`; these functions turn such a buffer plus its shape
//! into a tensor (checking that they agree) and back.

use burn::tensor::{Device, Tensor, TensorData};

/// A buffer whose length does not match the shape it was given.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("buffer of {len} f32 values does not fit shape {shape:?} ({expected} values)")]
pub struct ShapeError {
    /// The length of the buffer.
    pub len: usize,
    /// The shape it was meant to have.
    pub shape: Vec<usize>,
    /// The number of values that shape holds.
    pub expected: usize,
}

/// Builds a tensor of `shape` from a row-major buffer, or says why not.
pub fn try_tensor_from_f32<const D: usize>(
    data: &[f32],
    shape: [usize; D],
    device: &Device,
) -> Result<Tensor<D>, ShapeError> {
    let expected = shape.iter().product::<usize>();
    if data.len() != expected {
        return Err(ShapeError {
            len: data.len(),
            shape: shape.to_vec(),
            expected,
        });
    }
    Ok(Tensor::from_data(
        TensorData::new(data.to_vec(), shape),
        device,
    ))
}

/// Builds a tensor of `shape` from a row-major buffer.
///
/// # Panics
///
/// If `data.len()` is not the product of `shape`; the message names both and
/// points at the caller.
#[track_caller]
pub fn tensor_from_f32<const D: usize>(
    data: &[f32],
    shape: [usize; D],
    device: &Device,
) -> Tensor<D> {
    match try_tensor_from_f32(data, shape, device) {
        Ok(tensor) => tensor,
        Err(err) => panic!("{err}"),
    }
}

/// Copies a tensor's values out as a flat row-major `f32` buffer.
///
/// # Panics
///
/// If the tensor does not hold `f32` values (the models only use `f32`).
#[track_caller]
pub fn tensor_to_vec<const D: usize>(tensor: Tensor<D>) -> Vec<f32> {
    tensor
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .unwrap_or_else(|err| panic!("tensor is not readable as f32: {err:?}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::BackendKind;

    #[test]
    fn round_trip_keeps_row_major_order() {
        for &kind in BackendKind::CPU {
            let device = kind.device();
            let data: Vec<f32> = (0..24).map(|i| i as f32).collect();
            let tensor = tensor_from_f32(&data, [2, 3, 4], &device);
            // Element [1, 2, 3] of a [2, 3, 4] row-major buffer is 1*12 + 2*4 + 3.
            let element = tensor.clone().slice([1..2, 2..3, 3..4]);
            assert_eq!(tensor_to_vec(element), vec![23.0]);
            assert_eq!(tensor_to_vec(tensor), data);
        }
    }

    #[test]
    fn wrong_length_is_an_error() {
        let device = BackendKind::Flex.device();
        let err = try_tensor_from_f32(&[0.0; 5], [2, 3, 1], &device).unwrap_err();
        assert_eq!(err.expected, 6);
        assert!(err.to_string().contains("[2, 3, 1]"), "{err}");
    }

    #[test]
    #[should_panic(expected = "does not fit shape [4, 1]")]
    fn wrong_length_panics_with_the_shape() {
        let device = BackendKind::Flex.device();
        let _ = tensor_from_f32(&[0.0; 3], [4, 1], &device);
    }
}
