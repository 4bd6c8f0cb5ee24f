//! The softmax's backward pass along rows, from its output.
//!
//! ```text
//! softmax'(y, g)_i = y_i (g_i - sum_k g_k y_k)        along a row
//! ```
//!
//! # Shapes
//! Equal-length slices of rows of `row_len` elements.

use pulp::Arch;

/// The softmax's backward pass along rows of `row_len`: `out = y (g - sum(g y))` per row, from
/// the softmax's output `y` and the gradient `g` at it.
#[track_caller]
pub(crate) fn backward(output: &[f32], grad: &[f32], out: &mut [f32], row_len: usize) {
    assert_eq!(
        output.len(),
        grad.len(),
        "softmax backward: output and gradient lengths differ"
    );
    assert_eq!(output.len(), out.len(), "softmax backward: lengths differ");
    if output.is_empty() {
        // No rows, or rows of no values (burn's softmax takes a last dimension of 0).
        return;
    }
    assert!(
        row_len > 0 && output.len().is_multiple_of(row_len),
        "softmax backward: {} elements are not rows of {row_len}",
        output.len()
    );
    Arch::new().dispatch(SoftmaxBackward {
        output,
        grad,
        out,
        row_len,
    });
}

simd_kernel! {
    struct SoftmaxBackward<'a> {
        output: &'a [f32],
        grad: &'a [f32],
        out: &'a mut [f32],
        row_len: usize,
    }
    {
        let rows = output
            .chunks_exact(row_len)
            .zip(grad.chunks_exact(row_len))
            .zip(out.chunks_exact_mut(row_len));
        for ((y, g), out) in rows {
            let weighted: f32 = y.iter().zip(g).map(|(y, g)| y * g).sum();
            for ((out, &y), &g) in out.iter_mut().zip(y).zip(g) {
                *out = y * (g - weighted);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_softmax_backward_is_the_jacobian_transposed_times_the_gradient() {
        let row_len = 5;
        let logits: Vec<f64> = (0..3 * row_len)
            .map(|i| ((i * 7) % 11) as f64 * 0.3 - 1.5)
            .collect();
        let grad: Vec<f32> = (0..3 * row_len)
            .map(|i| ((i * 5) % 9) as f32 * 0.2 - 0.8)
            .collect();
        let mut output = vec![0.0f32; logits.len()];
        for (row, out) in logits.chunks(row_len).zip(output.chunks_mut(row_len)) {
            let total: f64 = row.iter().map(|l| l.exp()).sum();
            for (o, l) in out.iter_mut().zip(row) {
                *o = (l.exp() / total) as f32;
            }
        }
        let mut got = vec![0.0; logits.len()];
        backward(&output, &grad, &mut got, row_len);
        for r in 0..3 {
            for i in 0..row_len {
                // sum_k g_k dy_k/dl_i, with dy_k/dl_i = y_k (delta_ki - y_i).
                let want: f64 = (0..row_len)
                    .map(|k| {
                        let (yk, yi) = (
                            output[r * row_len + k] as f64,
                            output[r * row_len + i] as f64,
                        );
                        grad[r * row_len + k] as f64 * yk * (if k == i { 1.0 } else { 0.0 } - yi)
                    })
                    .sum();
                let at = r * row_len + i;
                assert!(
                    (got[at] as f64 - want).abs() <= 1e-6,
                    "row {r}, {i}: {} vs {want}",
                    got[at]
                );
            }
        }
    }
}
