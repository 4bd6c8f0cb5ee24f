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
    /// `gemm`'s reads through [`Operand::at`] and the strides sound.
    #[track_caller]
    fn check(&self, batches: usize, rows: usize, cols: usize) {
        let last = (batches - 1) * self.batch_stride
            + (rows - 1) * self.row_stride
            + (cols - 1) * self.col_stride;
        assert!(
            last < self.values.len(),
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
fn products(
    batches: usize,
    [m, k, n]: [usize; 3],
    lhs: Operand<'_>,
    rhs: Operand<'_>,
    run: Run,
) -> Vec<f32> {
    let len = batches * m * n;
    if k == 0 || len == 0 {
        return vec![0.0; len];
    }
    lhs.check(batches, m, k);
    rhs.check(batches, k, n);
    let per_matrix = m * n * k;
    let total = batches.saturating_mul(per_matrix);
    let one = |b: usize, out: *mut f32, parallelism| {
        // SAFETY: `out` is batch `b`'s `m n` values of the output's `batches m n`; the
        // operands' batch `b` lies within their values (`Operand::check` above).
        unsafe {
            gemm::gemm(
                m,
                n,
                k,
                out,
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
    let out_ptr: *mut f32 = out.as_mut_ptr();
    let batch_parallel = batches >= 4 && total >= BATCH_PARALLEL_THRESHOLD;
    if run == Run::Single {
        one(0, out_ptr, parallelism(m, n, k));
    } else if per_matrix >= PARALLEL_THRESHOLD && !batch_parallel {
        (0..batches).for_each(|b| one(b, out_ptr.wrapping_add(b * m * n), Parallelism::Rayon(0)));
    } else if total >= BATCH_PARALLEL_THRESHOLD && batches > 1 {
        let out_addr = out_ptr as usize;
        (0..batches).into_par_iter().for_each(|b| {
            one(
                b,
                (out_addr as *mut f32).wrapping_add(b * m * n),
                Parallelism::None,
            )
        });
    } else {
        (0..batches).for_each(|b| one(b, out_ptr.wrapping_add(b * m * n), Parallelism::None));
    }
    // SAFETY: `gemm` wrote every one of the `len` values (`read_dst` false: it read none).
    unsafe { out.set_len(len) };
    out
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
    assert_eq!(x.len(), batches * rows * d_in, "the input's rows");
    // For a product per batch element burn broadcasts the weight to `[1.., d_in, d_out]`
    // first, a reshape, which lays a strided view out in rows.
    let copied;
    let weight = if run == Run::Single || weight.col_stride == 1 && weight.row_stride == d_out {
        weight
    } else {
        copied = weight.to_row_major();
        Matrix::row_major(&copied, d_in, d_out)
    };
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
    let transposed = Operand::shared(weight.t());
    let (batches, rows, run) = layout.products();
    assert_eq!(grad.len(), batches * rows * d_out, "the gradient's rows");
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
    assert_eq!(x.len(), batches * rows * d_in, "x has rows of d_in");
    assert_eq!(
        grad.len(),
        batches * rows * d_out,
        "the gradient has x's rows of d_out"
    );
    let x_t = Operand::rows(x, rows, d_in).t(); // [d_in, rows] per batch
    let grad = Operand::rows(grad, rows, d_out);
    products(batches, [d_in, rows, d_out], x_t, grad, run)
}

/// `out[r, :] += bias` for every row `r` of a row-major `out` with `bias.len()` columns.
pub(crate) fn add_bias(out: &mut [f32], bias: &[f32]) {
    for row in out.chunks_exact_mut(bias.len()) {
        for (value, b) in row.iter_mut().zip(bias) {
            *value += b;
        }
    }
}
