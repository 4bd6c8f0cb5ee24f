//! The linear layer's products on flex: `gemm` calls of our own, into buffers of our own.
//!
//! ```text
//! y  = x W + b              x [.., rows, d_in], W [d_in, d_out], b [d_out]
//! dx = g W^T                g [.., rows, d_out]
//! dW = sum_batch x^T g      db = sum_rows g
//! ```
//!
//! burn 0.22 runs `linear` as a product, a bias added and reshapes ([`Layout`]: the batches
//! folded into the rows where burn's `MatmulTransformPolicy` finds that the better tiling, one
//! product per batch element with the weight broadcast otherwise), and differentiates those
//! operations one by one: `matmul`'s backward pass and the sums over the broadcast dimensions.
//! The products here are the same calls: the same operands and strides (the transposes are
//! views, as burn's are), the same `gemm` arguments, flex's choice of parallelism (its
//! thresholds below); the sums are flex's own operations (the caller's). So the values are
//! burn's to the last bit, forward and backward (a test compares them on random shapes).
//!
//! What differs is the output: flex allocates each product's output as zeroed bytes and then
//! copies them into a buffer of its runtime alignment (`FlexTensor::empty`), 4% of a training
//! step in a profile; here `gemm` writes into a buffer it never reads (`read_dst` false), and
//! the bias is added in place.
//!
//! # Shapes
//! - x and the gradient at it: `[batches.., rows, d_in]`, contiguous values
//! - weight: `[d_in, d_out]`, any non-negative strides
//! - output and the gradient at it: `[batches.., rows, d_out]`, contiguous values

// `gemm::gemm` is an `unsafe` function (raw pointers and strides); its output buffer is
// written before it is read. The only `unsafe` code of the workspace.
#![allow(unsafe_code)]

use burn::tensor::Shape;
use burn_std::{MatmulTransformAction, MatmulTransformAnalysis, MatmulTransformPolicy};
use std::mem::MaybeUninit;

use gemm::Parallelism;
use rayon::prelude::*;

/// Flex's thresholds (`burn-flex`'s `ops::matmul`): a product of at least this many
/// multiply-adds lets `gemm` parallelise it ...
const PARALLEL_THRESHOLD: usize = 192 * 192 * 192;
/// ... and a batch of products of at least this many in all runs its products in parallel.
const BATCH_PARALLEL_THRESHOLD: usize = 128 * 128 * 128;

/// A matrix in `values`, element `(i, j)` at `i row_stride + j col_stride`.
#[derive(Clone, Copy)]
pub(crate) struct Matrix<'a> {
    pub values: &'a [f32],
    pub rows: usize,
    pub cols: usize,
    pub row_stride: usize,
    pub col_stride: usize,
}

impl<'a> Matrix<'a> {
    /// A row-major `rows x cols` matrix.
    #[track_caller]
    pub fn row_major(values: &'a [f32], rows: usize, cols: usize) -> Self {
        assert_eq!(values.len(), rows * cols, "a {rows} x {cols} matrix");
        Self {
            values,
            rows,
            cols,
            row_stride: cols,
            col_stride: 1,
        }
    }

    /// The transpose, a view.
    pub fn t(self) -> Self {
        Self {
            values: self.values,
            rows: self.cols,
            cols: self.rows,
            row_stride: self.col_stride,
            col_stride: self.row_stride,
        }
    }

    /// The weight as burn's product reads it in a run of `run`: for a product per batch element
    /// burn broadcasts it to `[1.., d_in, d_out]` first, a reshape, which lays a strided view
    /// out in rows (into `copy`); the gradient at the input is taken from that same copy.
    fn as_broadcast<'c>(self, run: Run, copy: &'c mut Vec<f32>) -> Matrix<'c>
    where
        'a: 'c,
    {
        if run == Run::Single || self.col_stride == 1 && self.row_stride == self.cols {
            return self;
        }
        *copy = self.to_row_major();
        Matrix::row_major(copy, self.rows, self.cols)
    }

    /// The same values laid out row-major (what flex's reshape of a strided view makes).
    fn to_row_major(self) -> Vec<f32> {
        (0..self.rows)
            .flat_map(|i| (0..self.cols).map(move |j| (i, j)))
            .map(|(i, j)| self.values[i * self.row_stride + j * self.col_stride])
            .collect()
    }
}

/// `gemm`'s parallelism for one `m x k` by `k x n` product, flex's choice.
fn parallelism(m: usize, n: usize, k: usize) -> Parallelism {
    if m.saturating_mul(n).saturating_mul(k) >= PARALLEL_THRESHOLD {
        Parallelism::Rayon(0)
    } else {
        Parallelism::None
    }
}

/// One operand of a batch of products: batch `b`'s element `(i, j)` at
/// `b batch_stride + i row_stride + j col_stride` of `values`.
#[derive(Clone, Copy)]
struct Operand<'a> {
    values: &'a [f32],
    batch_stride: usize,
    row_stride: usize,
    col_stride: usize,
}

impl<'a> Operand<'a> {
    /// Row-major matrices of `rows x cols`, one after the other.
    fn rows(values: &'a [f32], rows: usize, cols: usize) -> Self {
        Self {
            values,
            batch_stride: rows * cols,
            row_stride: cols,
            col_stride: 1,
        }
    }

    /// Their transposes, views.
    fn t(self) -> Self {
        Self {
            row_stride: self.col_stride,
            col_stride: self.row_stride,
            ..self
        }
    }

    /// One matrix shared by every batch.
    fn shared(matrix: Matrix<'a>) -> Self {
        Self {
            values: matrix.values,
            batch_stride: 0,
            row_stride: matrix.row_stride,
            col_stride: matrix.col_stride,
        }
    }

    /// Batch `b`'s first element.
    fn at(&self, b: usize) -> *const f32 {
        self.values[b * self.batch_stride..].as_ptr()
    }

    /// Panics unless `batches` matrices of `rows x cols` lie within the values: what makes
    /// `gemm`'s reads through [`Operand::at`] and the strides sound. The offsets are computed
    /// with checked arithmetic, so that no extent wraps around to a small number.
    #[track_caller]
    fn check(&self, batches: usize, rows: usize, cols: usize) {
        let last = [
            (batches - 1, self.batch_stride),
            (rows - 1, self.row_stride),
            (cols - 1, self.col_stride),
        ]
        .into_iter()
        .try_fold(0usize, |last, (count, stride)| {
            count.checked_mul(stride)?.checked_add(last)
        });
        assert!(
            last.is_some_and(|last| last < self.values.len()),
            "{batches} matrices of {rows} x {cols} at strides {}, {}, {} reach past {} values",
            self.batch_stride,
            self.row_stride,
            self.col_stride,
            self.values.len()
        );
    }
}

/// How flex runs a product: as one matrix product (a 2-D matmul), or as a batched matmul
/// (a batch of one included), each with its own choice of parallelism.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Run {
    Single,
    Batched,
}

/// `out_b = lhs_b rhs_b` for `batches` products of `m x k` by `k x n`, into row-major
/// `[batches, m, n]`, run as flex runs them.
///
/// Panics when the output's size overflows `usize` or an operand's matrices reach past its
/// values, before anything is allocated or handed to `gemm`.
#[track_caller]
fn products(
    batches: usize,
    [m, k, n]: [usize; 3],
    lhs: Operand<'_>,
    rhs: Operand<'_>,
    run: Run,
) -> Vec<f32> {
    let len = checked_len([batches, m, n]);
    if k == 0 || len == 0 {
        return vec![0.0; len];
    }
    lhs.check(batches, m, k);
    rhs.check(batches, k, n);
    let per_matrix = m.saturating_mul(n).saturating_mul(k);
    let total = batches.saturating_mul(per_matrix);
    let one = |b: usize, out: &mut [MaybeUninit<f32>], parallelism| {
        debug_assert_eq!(out.len(), m * n);
        // SAFETY: `gemm::gemm` writes the `m x n` destination at `dst + i dst_rs + j dst_cs`
        // (here row-major: `dst_cs = 1`, `dst_rs = n`), which is `out`, a chunk of `m n`
        // values of the output that no other call touches; with `read_dst` false it never
        // reads it, except that its vector path (`m <= 1` or `n <= 1`) makes a `&mut [f32]` of
        // it, whose values the caller zeroed. It reads `lhs` and `rhs` at their strides within
        // batch `b`'s matrices, which lie within their values (`Operand::check` above).
        unsafe {
            gemm::gemm(
                m,
                n,
                k,
                out.as_mut_ptr().cast::<f32>(),
                1,
                n as isize,
                false,
                lhs.at(b),
                lhs.col_stride as isize,
                lhs.row_stride as isize,
                rhs.at(b),
                rhs.col_stride as isize,
                rhs.row_stride as isize,
                0.0,
                1.0,
                false,
                false,
                false,
                parallelism,
            );
        }
    };
    let mut out = Vec::with_capacity(len);
    let buffer = &mut out.spare_capacity_mut()[..len];
    if m <= 1 || n <= 1 {
        buffer.fill(MaybeUninit::new(0.0));
    }
    // Batch `b`'s values are chunk `b` of `m n`: disjoint, whichever thread writes them.
    let chunks = buffer.chunks_mut(m * n);
    let batch_parallel = batches >= 4 && total >= BATCH_PARALLEL_THRESHOLD;
    if run == Run::Single {
        one(0, buffer, parallelism(m, n, k));
    } else if per_matrix >= PARALLEL_THRESHOLD && !batch_parallel {
        chunks
            .enumerate()
            .for_each(|(b, out)| one(b, out, Parallelism::Rayon(0)));
    } else if total >= BATCH_PARALLEL_THRESHOLD && batches > 1 {
        buffer
            .par_chunks_mut(m * n)
            .enumerate()
            .for_each(|(b, out)| one(b, out, Parallelism::None));
    } else {
        chunks
            .enumerate()
            .for_each(|(b, out)| one(b, out, Parallelism::None));
    }
    // SAFETY: every one of the `len` values is initialised: `gemm` wrote each chunk (and
    // the vector path's were zeroed before).
    unsafe { out.set_len(len) };
    out
}

/// The product of `dims`, which panics when it overflows `usize` (a view whose extent no
/// storage backs: an expanded weight of `2^64 / 3` columns, say).
#[track_caller]
fn checked_len(dims: [usize; 3]) -> usize {
    dims.iter()
        .try_fold(1usize, |len, &d| len.checked_mul(d))
        .unwrap_or_else(|| panic!("a linear layer's output of {dims:?} values overflows usize"))
}

/// How burn's `linear` runs a layer on an input of `x_shape` (`[.., rows, d_in]`) and
/// `d_out` outputs: one product over every row, or the input's batch of products.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Layout {
    /// One `[rows, d_in] x [d_in, d_out]` product: the batches folded into the rows
    /// (`MergeBatches`), or a 2-D input.
    Folded { rows: usize },
    /// A product per batch element, the weight broadcast over them.
    Batched { batches: usize, rows: usize },
}

impl Layout {
    /// The products of this layout: how many, of how many rows each, and how flex runs them.
    fn products(self) -> (usize, usize, Run) {
        match self {
            Self::Folded { rows } => (1, rows, Run::Single),
            Self::Batched { batches, rows } => (batches, rows, Run::Batched),
        }
    }

    /// burn's choice (`MatmulTransformPolicy`) for an input of `x_shape` and `d_out` outputs.
    #[track_caller]
    pub fn of(x_shape: &Shape, d_out: usize) -> Self {
        let dims = x_shape.num_dims();
        assert!(dims >= 2, "a linear layer's input has rows");
        let (rows, d_in) = (x_shape[dims - 2], x_shape[dims - 1]);
        let batches = x_shape[..dims - 2].iter().product();
        if dims == 2 {
            return Self::Folded { rows };
        }
        let analysis = MatmulTransformAnalysis::from_shapes(x_shape, &Shape::new([d_in, d_out]));
        match MatmulTransformPolicy::default().action(&analysis) {
            MatmulTransformAction::MergeBatches { rows } => Self::Folded { rows },
            MatmulTransformAction::Keep => Self::Batched { batches, rows },
        }
    }
}

/// `x W` for `x` `[.., rows, d_in]` (contiguous values) and `W` `[d_in, d_out]`, as burn's
/// `linear` runs it.
///
/// # Shapes
/// - output: `[.., rows, d_out]`, contiguous
#[track_caller]
pub(crate) fn forward(x: &[f32], layout: Layout, weight: Matrix<'_>) -> Vec<f32> {
    let (d_in, d_out) = (weight.rows, weight.cols);
    let (batches, rows, run) = layout.products();
    assert_eq!(
        x.len(),
        checked_len([batches, rows, d_in]),
        "the input's rows"
    );
    let mut copy = Vec::new();
    let weight = weight.as_broadcast(run, &mut copy);
    let x = Operand::rows(x, rows, d_in);
    products(
        batches,
        [rows, d_in, d_out],
        x,
        Operand::shared(weight),
        run,
    )
}

/// `dx = g W^T` for the gradient `g` `[.., rows, d_out]` (contiguous values) at the output
/// of a layer run as `layout`: the transposed weight a view, never laid out anew.
///
/// # Shapes
/// - output: `[.., rows, d_in]`, contiguous
#[track_caller]
pub(crate) fn input_gradient(grad: &[f32], layout: Layout, weight: Matrix<'_>) -> Vec<f32> {
    let (d_in, d_out) = (weight.rows, weight.cols);
    let (batches, rows, run) = layout.products();
    let mut copy = Vec::new();
    let transposed = Operand::shared(weight.as_broadcast(run, &mut copy).t());
    assert_eq!(
        grad.len(),
        checked_len([batches, rows, d_out]),
        "the gradient's rows"
    );
    let grad = Operand::rows(grad, rows, d_out);
    products(batches, [rows, d_out, d_in], grad, transposed, run)
}

/// `x^T g` for a layer run as `layout`: `[d_in, d_out]` from one product over every row
/// (`Folded`), or `[batches, d_in, d_out]`, one per batch element, for the caller to sum as
/// burn sums a broadcast operand's gradient (`Batched`).
///
/// # Shapes
/// - x: `[.., rows, d_in]`, grad: `[.., rows, d_out]`, contiguous values
#[track_caller]
pub(crate) fn weight_gradients(
    x: &[f32],
    grad: &[f32],
    layout: Layout,
    [d_in, d_out]: [usize; 2],
) -> Vec<f32> {
    let (batches, rows, run) = layout.products();
    assert_eq!(
        x.len(),
        checked_len([batches, rows, d_in]),
        "x has rows of d_in"
    );
    assert_eq!(
        grad.len(),
        checked_len([batches, rows, d_out]),
        "the gradient has x's rows of d_out"
    );
    let x_t = Operand::rows(x, rows, d_in).t(); // [d_in, rows] per batch
    let grad = Operand::rows(grad, rows, d_out);
    products(batches, [d_in, rows, d_out], x_t, grad, run)
}

/// `out[r, :] += bias` for every row `r` of a row-major `out` with `bias.len()` columns.
pub(crate) fn add_bias(out: &mut [f32], bias: &[f32]) {
    if bias.is_empty() {
        return;
    }
    for row in out.chunks_exact_mut(bias.len()) {
        for (value, b) in row.iter_mut().zip(bias) {
            *value += b;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The issue a stride-0 view raises: one stored value read as `2^64 / 3` columns, so that
    /// three rows of them wrap `3 n` around to 2.
    #[test]
    #[should_panic(expected = "overflows usize")]
    fn an_output_whose_size_overflows_is_refused_before_gemm() {
        let n = usize::MAX / 3 + 1;
        let x = [1.0f32; 3];
        let weight = Operand {
            values: &[1.0],
            batch_stride: 0,
            row_stride: 0,
            col_stride: 0,
        };
        products(1, [3, 1, n], Operand::rows(&x, 3, 1), weight, Run::Single);
    }

    #[test]
    #[should_panic(expected = "reach past")]
    fn operands_whose_strides_wrap_are_refused() {
        let lhs = Operand {
            values: &[1.0; 4],
            batch_stride: 0,
            row_stride: usize::MAX / 2 + 1,
            col_stride: 1,
        };
        products(1, [3, 1, 1], lhs, Operand::rows(&[1.0], 1, 1), Run::Single);
    }

    /// Single rows and columns take `gemm`'s vector path, whose output the products zero first.
    #[test]
    fn vector_products_are_the_sums_they_stand_for() {
        let x: Vec<f32> = (0..6).map(|i| i as f32).collect();
        let w: Vec<f32> = (0..6).map(|i| 1.0 - i as f32 * 0.5).collect();
        // [1, 6] x [6, 1], [2, 3] x [3, 1] and [1, 3] x [3, 2].
        for (m, k, n) in [(1, 6, 1), (2, 3, 1), (1, 3, 2)] {
            let out = products(
                1,
                [m, k, n],
                Operand::rows(&x[..m * k], m, k),
                Operand::rows(&w[..k * n], k, n),
                Run::Single,
            );
            for i in 0..m {
                for j in 0..n {
                    let want: f32 = (0..k).map(|l| x[i * k + l] * w[l * n + j]).sum();
                    let got = out[i * n + j];
                    assert!(
                        (got - want).abs() <= 1e-5 * (1.0 + want.abs()),
                        "{m} x {k} x {n} at ({i}, {j}): {got} against {want}"
                    );
                }
            }
        }
    }
}
