//! The fused attention's `f32` loops: GPT-2's multi-head attention read straight from the
//! `c_attn` projections, each query over a prefix of context tokens and itself.
//!
//! ```text
//! s_k    = scale q_i . k_k   (k < p_i),      s_self = scale q_i . k_i^self
//! w      = softmax(s_0, .., s_{p_i - 1}, s_self)
//! out_i  = sum_k w_k v_k + w_self v_i^self
//! ```
//!
//! per batch element and head, with `p_i` query `i`'s prefix. Causal self-attention is the
//! case where the context is the queries' own tokens and `p_i = i` (token `i` sees the tokens
//! before it and itself). The backward pass, from the gradient `g_i` at `out_i`:
//!
//! ```text
//! dv_k += w_k g_i                dv_i^self += w_self g_i
//! ds_k  = w_k (g_i . v_k - g_i . out_i)          (the same for self)
//! dq_i  = scale (sum_k ds_k k_k + ds_self k_i^self)
//! dk_k += scale ds_k q_i         dk_i^self += scale ds_self q_i
//! ```
//!
//! The weights are recomputed from the inputs, not stored: they cost a fraction of the pass.
//! Every batch element is computed by one task, in a fixed order, so the values do not depend
//! on the number of threads.
//!
//! # Shapes
//! - projections (queries' and context's): `[batch, tokens, 3 d]`, the queries at columns
//!   `0..d`, the keys at `d..2d`, the values at `2d..3d`, head `h` at `h hd..(h + 1) hd` of
//!   each, `d = n_head hd`
//! - output and its gradient: `[batch, queries, d]`, the heads concatenated

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use pulp::Arch;
use rayon::prelude::*;

use super::math;

/// The sizes of one fused attention.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct AttentionShape {
    pub batch: usize,
    /// Query tokens per batch element.
    pub queries: usize,
    /// Context tokens per batch element.
    pub context: usize,
    pub n_head: usize,
    pub head_dim: usize,
}

impl AttentionShape {
    fn d_model(&self) -> usize {
        self.n_head * self.head_dim
    }

    #[track_caller]
    fn check(&self, query_qkv: &[f32], context_qkv: &[f32], prefixes: &[usize]) {
        let row = 3 * self.d_model();
        assert_eq!(
            query_qkv.len(),
            self.batch * self.queries * row,
            "attention: query projections are not [batch, queries, 3 d]"
        );
        assert_eq!(
            context_qkv.len(),
            self.batch * self.context * row,
            "attention: context projections are not [batch, context, 3 d]"
        );
        assert_eq!(
            prefixes.len(),
            self.queries,
            "attention: one prefix per query"
        );
        assert!(
            prefixes.iter().all(|&p| p <= self.context),
            "attention: a prefix is longer than the context"
        );
    }
}

/// The context keys that some query sees: the first `max(prefixes)`; the keys past the longest
/// prefix are visible to none, so the products stop before them.
pub(crate) fn visible_keys(prefixes: &[usize]) -> usize {
    prefixes.iter().copied().max().unwrap_or(0)
}

#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    // Eight partial sums, so that the loop vectorises without reordering a single sum.
    let mut acc = [0.0f32; 8];
    let (a_chunks, b_chunks) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = a_chunks
        .remainder()
        .iter()
        .zip(b_chunks.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in a_chunks.zip(b_chunks) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// `x` folded with `op` from `init`, in eight interleaved partial folds (so that the loop
/// vectorises) combined at the end.
#[inline(always)]
fn lanes(x: &[f32], init: f32, op: impl Fn(f32, f32) -> f32) -> f32 {
    let mut acc = [init; 8];
    let chunks = x.chunks_exact(8);
    let tail = chunks.remainder().iter().fold(init, |a, &b| op(a, b));
    for chunk in chunks {
        for l in 0..8 {
            acc[l] = op(acc[l], chunk[l]);
        }
    }
    acc.iter().fold(tail, |a, &b| op(a, b))
}

/// `y += alpha x`.
#[inline(always)]
fn axpy(alpha: f32, x: &[f32], y: &mut [f32]) {
    for (y, &x) in y.iter_mut().zip(x) {
        *y += alpha * x;
    }
}

/// Queries per task of the forward pass.
const QUERY_BLOCK: usize = 64;

/// Row-major `[rows, cols]` views with a row stride, over a batch element's projections.
fn view(values: &[f32], rows: usize, cols: usize, row_stride: usize) -> MatRef<'_, f32> {
    MatRef::from_row_major_slice_with_stride(values, rows, cols, row_stride)
}

fn view_mut(values: &mut [f32], rows: usize, cols: usize, row_stride: usize) -> MatMut<'_, f32> {
    // The transpose of a column-major view: faer 0.24's `from_row_major_slice_with_stride_mut`
    // gives its row stride to the columns.
    MatMut::from_column_major_slice_with_stride_mut(values, cols, rows, row_stride).transpose_mut()
}

/// One batch element's projections and the sizes that locate a head's columns in them.
#[derive(Clone, Copy)]
struct Rows<'a> {
    query: &'a [f32],
    context: &'a [f32],
    queries: usize,
    /// The context tokens some query sees, `max(prefixes)`.
    visible: usize,
    d: usize,
    hd: usize,
    scale: f32,
}

impl<'a> Rows<'a> {
    /// `3 d`.
    fn row(&self) -> usize {
        3 * self.d
    }

    /// Whether the keys and values that some query does not see (those past the shortest
    /// prefix, up to the longest) are all finite. A masked key's weight is zero, but zero
    /// times a value that is not finite is NaN, which the products would carry into the
    /// queries that do not see it.
    fn masked_keys_finite(&self, prefixes: &[usize]) -> bool {
        let shortest = prefixes.iter().copied().min().unwrap_or(0);
        let row = self.row();
        (shortest..self.visible).all(|k| {
            self.context[k * row + self.d..(k + 1) * row]
                .iter()
                .all(|v| v.is_finite())
        })
    }

    /// Query `i` alone, over the first `prefix` context tokens: no key it does not see.
    fn one_query(&self, i: usize, prefix: usize) -> Rows<'a> {
        let row = self.row();
        Rows {
            query: &self.query[i * row..][..row],
            queries: 1,
            visible: prefix,
            ..*self
        }
    }

    /// Part `part` (0 queries, 1 keys, 2 values) of head `h` of query token `i`.
    #[inline(always)]
    fn query(&self, i: usize, part: usize, h: usize) -> &[f32] {
        &self.query[i * self.row() + part * self.d + h * self.hd..][..self.hd]
    }

    /// Part `part` of head `h` of the queries, `[queries, hd]`.
    fn queries_of(&self, part: usize, h: usize) -> MatRef<'_, f32> {
        let start = part * self.d + h * self.hd;
        view(&self.query[start..], self.queries, self.hd, self.row())
    }

    /// Part `part` of head `h` of the visible context tokens, `[visible, hd]`.
    fn context_of(&self, part: usize, h: usize) -> MatRef<'_, f32> {
        let start = part * self.d + h * self.hd;
        view(&self.context[start..], self.visible, self.hd, self.row())
    }

    /// Head `h`'s softmax weights: the context part into `weights` (`[queries, visible]`,
    /// zero past each query's prefix) and each query's own weight into `own`.
    #[inline(always)]
    fn weights(&self, h: usize, prefixes: &[usize], weights: &mut [f32], own: &mut [f32]) {
        let visible = self.visible;
        if visible > 0 {
            // The scores of every query against every visible key in one product.
            matmul(
                view_mut(weights, self.queries, visible, visible),
                Accum::Replace,
                self.queries_of(0, h),
                self.context_of(1, h).transpose(),
                self.scale,
                Par::Seq,
            );
        }
        for (i, &prefix) in prefixes.iter().enumerate() {
            let row = &mut weights[i * visible..][..visible];
            let own_score = self.scale * dot(self.query(i, 0, h), self.query(i, 1, h));
            let (seen, unseen) = row.split_at_mut(prefix);
            let max = lanes(seen, own_score, f32::max);
            let own_exp = math::exp(own_score - max);
            // The exponentials in a loop of their own, which vectorises; the sum after it.
            for w in seen.iter_mut() {
                *w = math::exp(*w - max);
            }
            let inv = (lanes(seen, 0.0, |a, b| a + b) + own_exp).recip();
            for w in seen.iter_mut() {
                *w *= inv;
            }
            unseen.fill(0.0);
            own[i] = own_exp * inv;
        }
    }
}

/// The attention's output, `[batch, queries, d]`.
///
/// `context_qkv` is `None` for causal self-attention: the context is the queries' own tokens.
#[track_caller]
pub(crate) fn forward(
    query_qkv: &[f32],
    context_qkv: Option<&[f32]>,
    prefixes: &[usize],
    shape: AttentionShape,
) -> Vec<f32> {
    let single_as_two = context_qkv.is_some();
    let context_qkv = context_qkv.unwrap_or(query_qkv);
    shape.check(query_qkv, context_qkv, prefixes);
    let (d, hd, queries) = (shape.d_model(), shape.head_dim, shape.queries);
    let row = 3 * d;
    let mut out = vec![0.0f32; shape.batch * queries * d];
    if out.is_empty() {
        return out;
    }
    let context_rows = shape.context * row;
    let run_block = |rows: &Rows<'_>, prefixes: &[usize], out: &mut [f32]| {
        forward_block(rows, prefixes, shape.n_head, single_as_two, out)
    };
    out.par_chunks_mut(queries * d)
        .enumerate()
        .for_each(|(b, out)| {
            let query_rows = &query_qkv[b * queries * row..][..queries * row];
            let context = &context_qkv[b * context_rows..][..context_rows];
            // Blocks of queries in parallel too: a single context may be queried by thousands
            // of states (certification). The blocks are fixed, so the values do not depend on
            // the number of threads.
            out.par_chunks_mut(QUERY_BLOCK * d)
                .enumerate()
                .for_each(|(block, out)| {
                    let start = block * QUERY_BLOCK;
                    let count = out.len() / d;
                    let prefixes = &prefixes[start..start + count];
                    let visible = visible_keys(prefixes);
                    let rows = Rows {
                        query: &query_rows[start * row..][..count * row],
                        context,
                        queries: count,
                        visible,
                        d,
                        hd,
                        scale: (hd as f32).sqrt().recip(),
                    };
                    if rows.masked_keys_finite(prefixes) {
                        run_block(&rows, prefixes, out);
                        return;
                    }
                    // A key that some query of the block does not see is not finite, and a
                    // zero weight times it is NaN: each query on its own, over the keys it sees.
                    for (i, out) in out.chunks_mut(d).enumerate() {
                        run_block(&rows.one_query(i, prefixes[i]), &prefixes[i..=i], out);
                    }
                });
        });
    out
}

/// [`ForwardBlock`], with a block of one query run as two copies of it where `single_as_two`
/// (queries against a context), keeping the first's output.
///
/// Why: faer computes a product of one row on its vector path, whose sums run in another
/// order than those of a product of several rows, so the last query of a batch of `64 k + 1`
/// (a block of its own) would differ in the last bits from the same query in any other batch;
/// a state's `G` and `V` are meant to be the same bit for bit in any batch (lilad-certify's
/// tests). Causal self-attention (training) keeps the one-row product: its values are the
/// ones every trained model was trained with.
fn forward_block(
    rows: &Rows<'_>,
    prefixes: &[usize],
    n_head: usize,
    single_as_two: bool,
    out: &mut [f32],
) {
    if !(single_as_two && rows.queries == 1) {
        Arch::new().dispatch(ForwardBlock {
            rows,
            prefixes,
            n_head,
            out,
        });
        return;
    }
    let query = rows.query.repeat(2);
    let mut two = vec![0.0f32; 2 * out.len()];
    Arch::new().dispatch(ForwardBlock {
        rows: &Rows {
            query: &query,
            queries: 2,
            ..*rows
        },
        prefixes: &[prefixes[0]; 2],
        n_head,
        out: &mut two,
    });
    out.copy_from_slice(&two[..out.len()]);
}

simd_kernel! {
    /// One block of queries of one batch element: their output, `[queries, d]`.
    struct ForwardBlock<'a> {
        rows: &'a Rows<'a>,
        prefixes: &'a [usize],
        n_head: usize,
        out: &'a mut [f32],
    }
    {
        let (count, visible, d, hd) = (rows.queries, rows.visible, rows.d, rows.hd);
        let mut weights = vec![0.0f32; count * visible];
        let mut own = vec![0.0f32; count];
        for h in 0..n_head {
            rows.weights(h, prefixes, &mut weights, &mut own);
            if visible > 0 {
                matmul(
                    view_mut(&mut out[h * hd..], count, hd, d),
                    Accum::Replace,
                    view(&weights, count, visible, visible),
                    rows.context_of(2, h),
                    1.0,
                    Par::Seq,
                );
            }
            for (i, &w) in own.iter().enumerate() {
                axpy(w, rows.query(i, 2, h), &mut out[i * d + h * hd..][..hd]);
            }
        }
    }
}

/// The gradients at the query and the context projections, `[batch, queries, 3 d]` and
/// `[batch, context, 3 d]` (its query columns zero), from the gradient `grad` at the output.
/// For causal self-attention (`context_qkv` `None`) the two are summed into the first, and
/// the second is empty.
#[track_caller]
pub(crate) fn backward(
    query_qkv: &[f32],
    context_qkv: Option<&[f32]>,
    prefixes: &[usize],
    shape: AttentionShape,
    grad: &[f32],
) -> (Vec<f32>, Vec<f32>) {
    let causal = context_qkv.is_none();
    let context_qkv = context_qkv.unwrap_or(query_qkv);
    shape.check(query_qkv, context_qkv, prefixes);
    let (d, hd, queries) = (shape.d_model(), shape.head_dim, shape.queries);
    let row = 3 * d;
    assert_eq!(
        grad.len(),
        shape.batch * queries * d,
        "attention backward: the gradient is not [batch, queries, d]"
    );
    let context_len = shape.batch * shape.context * row;
    let mut d_query = vec![0.0f32; shape.batch * queries * row];
    if d_query.is_empty() {
        let d_context = if causal {
            Vec::new()
        } else {
            vec![0.0; context_len]
        };
        return (d_query, d_context);
    }
    // One chunk per batch element even without context tokens (then of one unused value).
    let context_chunk = (shape.context * row).max(1);
    let mut d_context = vec![0.0f32; shape.batch * context_chunk];
    let visible = visible_keys(prefixes);
    d_query
        .par_chunks_mut(queries * row)
        .zip(d_context.par_chunks_mut(context_chunk))
        .enumerate()
        .for_each(|(b, (d_query, d_context))| {
            let rows = Rows {
                query: &query_qkv[b * queries * row..][..queries * row],
                context: &context_qkv[b * shape.context * row..][..shape.context * row],
                queries,
                visible,
                d,
                hd,
                scale: (hd as f32).sqrt().recip(),
            };
            let grad = &grad[b * queries * d..][..queries * d];
            if rows.masked_keys_finite(prefixes) {
                Arch::new().dispatch(BackwardElement {
                    rows: &rows,
                    prefixes,
                    n_head: shape.n_head,
                    grad,
                    causal,
                    d_query,
                    d_context,
                });
            } else {
                backward_query_by_query(
                    &rows,
                    prefixes,
                    shape.n_head,
                    grad,
                    causal,
                    d_query,
                    d_context,
                );
            }
        });
    if causal {
        d_context.clear();
    } else {
        d_context.truncate(context_len);
    }
    (d_query, d_context)
}

/// [`BackwardElement`] one query at a time, each over the keys it sees only, its context
/// gradients summed in the order of the queries: for a batch element whose masked keys are
/// not all finite (see [`Rows::masked_keys_finite`]).
fn backward_query_by_query(
    rows: &Rows<'_>,
    prefixes: &[usize],
    n_head: usize,
    grad: &[f32],
    causal: bool,
    d_query: &mut [f32],
    d_context: &mut [f32],
) {
    let (row, d) = (rows.row(), rows.d);
    let mut one = vec![0.0f32; d_context.len()];
    for (i, &prefix) in prefixes.iter().enumerate() {
        one.fill(0.0);
        Arch::new().dispatch(BackwardElement {
            rows: &rows.one_query(i, prefix),
            prefixes: &prefixes[i..=i],
            n_head,
            grad: &grad[i * d..][..d],
            causal: false,
            d_query: &mut d_query[i * row..][..row],
            d_context: &mut one,
        });
        for (sum, value) in d_context.iter_mut().zip(&one) {
            *sum += value;
        }
    }
    if causal {
        for (q, c) in d_query.iter_mut().zip(d_context.iter()) {
            *q += c;
        }
    }
}

simd_kernel! {
    /// One batch element's backward pass: the gradients at its query projections and at its
    /// context's (or, causal, both summed into the first).
    struct BackwardElement<'a> {
        rows: &'a Rows<'a>,
        prefixes: &'a [usize],
        n_head: usize,
        /// The gradient at the element's output, `[queries, d]`.
        grad: &'a [f32],
        causal: bool,
        d_query: &'a mut [f32],
        d_context: &'a mut [f32],
    }
    {
        let (queries, visible, d, hd) = (rows.queries, rows.visible, rows.d, rows.hd);
        let row = rows.row();
        let mut weights = vec![0.0f32; queries * visible];
        let mut d_scores = vec![0.0f32; queries * visible];
        let (mut own, mut d_own) = (vec![0.0f32; queries], vec![0.0f32; queries]);
        for h in 0..n_head {
            let col = h * hd;
            rows.weights(h, prefixes, &mut weights, &mut own);
            let grad_h = view(&grad[col..], queries, hd, d);
            // g . v for every visible key, then g . out = sum_k w_k g . v_k.
            if visible > 0 {
                matmul(
                    view_mut(&mut d_scores, queries, visible, visible),
                    Accum::Replace,
                    grad_h,
                    rows.context_of(2, h).transpose(),
                    1.0,
                    Par::Seq,
                );
            }
            for i in 0..queries {
                let g = &grad[i * d + col..][..hd];
                let w = &weights[i * visible..][..visible];
                let ds = &mut d_scores[i * visible..][..visible];
                let own_g = dot(g, rows.query(i, 2, h));
                let g_out = dot(w, ds) + own[i] * own_g;
                // Past the prefix the weight is zero, and so is the score's gradient.
                for (s, &w) in ds.iter_mut().zip(w) {
                    *s = rows.scale * w * (*s - g_out);
                }
                d_own[i] = rows.scale * own[i] * (own_g - g_out);
            }
            if visible > 0 {
                let d_scores = view(&d_scores, queries, visible, visible);
                let weights = view(&weights, queries, visible, visible);
                // dq = dS K, the keys' and values' gradients dS^T q and W^T g.
                matmul(
                    view_mut(&mut d_query[col..], queries, hd, row),
                    Accum::Replace,
                    d_scores,
                    rows.context_of(1, h),
                    1.0,
                    Par::Seq,
                );
                matmul(
                    view_mut(&mut d_context[d + col..], visible, hd, row),
                    Accum::Replace,
                    d_scores.transpose(),
                    rows.queries_of(0, h),
                    1.0,
                    Par::Seq,
                );
                matmul(
                    view_mut(&mut d_context[2 * d + col..], visible, hd, row),
                    Accum::Replace,
                    weights.transpose(),
                    grad_h,
                    1.0,
                    Par::Seq,
                );
            }
            for i in 0..queries {
                let g = &grad[i * d + col..][..hd];
                let q = rows.query(i, 0, h);
                axpy(
                    d_own[i],
                    rows.query(i, 1, h),
                    &mut d_query[i * row + col..][..hd],
                );
                // The query's own key and value.
                axpy(d_own[i], q, &mut d_query[i * row + d + col..][..hd]);
                axpy(own[i], g, &mut d_query[i * row + 2 * d + col..][..hd]);
            }
        }
        if causal {
            for (q, c) in d_query.iter_mut().zip(d_context.iter()) {
                *q += c;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A deterministic stream of values in `[-1, 1)`.
    fn values(len: usize, seed: u64) -> Vec<f32> {
        let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
        (0..len)
            .map(|_| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    /// The attention in `f64`, straight from the formula (scores over the visible keys and
    /// the query's own, a softmax, the weighted values).
    fn reference(
        query_qkv: &[f32],
        context_qkv: &[f32],
        prefixes: &[usize],
        s: AttentionShape,
    ) -> Vec<f64> {
        let (d, hd) = (s.n_head * s.head_dim, s.head_dim);
        let row = 3 * d;
        let scale = 1.0 / (hd as f64).sqrt();
        let mut out = vec![0.0; s.batch * s.queries * d];
        let at = |x: &[f32], i: usize| x[i] as f64;
        for b in 0..s.batch {
            for h in 0..s.n_head {
                for (i, &p) in prefixes.iter().enumerate() {
                    let qi = (b * s.queries + i) * row + h * hd;
                    let mut keys: Vec<(usize, &[f32])> = (0..p)
                        .map(|k| ((b * s.context + k) * row + h * hd, context_qkv))
                        .collect();
                    keys.push((qi, query_qkv));
                    let scores: Vec<f64> = keys
                        .iter()
                        .map(|&(base, src)| {
                            (0..hd)
                                .map(|c| at(query_qkv, qi + c) * at(src, base + d + c))
                                .sum::<f64>()
                                * scale
                        })
                        .collect();
                    let max = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let exps: Vec<f64> = scores.iter().map(|s| (s - max).exp()).collect();
                    let total: f64 = exps.iter().sum();
                    for c in 0..hd {
                        out[(b * s.queries + i) * d + h * hd + c] = keys
                            .iter()
                            .zip(&exps)
                            .map(|(&(base, src), e)| e / total * at(src, base + 2 * d + c))
                            .sum();
                    }
                }
            }
        }
        out
    }

    fn shape(batch: usize, queries: usize, context: usize) -> AttentionShape {
        AttentionShape {
            batch,
            queries,
            context,
            n_head: 3,
            head_dim: 5,
        }
    }

    #[test]
    fn forward_matches_the_formula_in_f64() {
        let s = shape(2, 7, 4);
        let query_qkv = values(2 * 7 * 45, 1);
        let context_qkv = values(2 * 4 * 45, 2);
        let prefixes = [0, 1, 4, 2, 3, 4, 0];
        let out = forward(&query_qkv, Some(&context_qkv), &prefixes, s);
        let expected = reference(&query_qkv, &context_qkv, &prefixes, s);
        for (o, e) in out.iter().zip(&expected) {
            assert!((*o as f64 - e).abs() < 1e-6, "{o} against {e}");
        }
        // More queries than one task takes, against one context (certification's case).
        let many = shape(1, 2 * QUERY_BLOCK + 5, 4);
        let query_qkv = values(many.queries * 45, 8);
        let context_qkv = values(4 * 45, 9);
        let prefixes: Vec<usize> = (0..many.queries).map(|i| (i * 7) % 5).collect();
        let out = forward(&query_qkv, Some(&context_qkv), &prefixes, many);
        let expected = reference(&query_qkv, &context_qkv, &prefixes, many);
        for (o, e) in out.iter().zip(&expected) {
            assert!((*o as f64 - e).abs() < 1e-6, "{o} against {e}");
        }
        // Causal: the context is the queries' own tokens, token i sees 0..i and itself.
        let causal = shape(2, 6, 6);
        let qkv = values(2 * 6 * 45, 3);
        let prefixes: Vec<usize> = (0..6).collect();
        let out = forward(&qkv, None, &prefixes, causal);
        let expected = reference(&qkv, &qkv, &prefixes, causal);
        for (o, e) in out.iter().zip(&expected) {
            assert!((*o as f64 - e).abs() < 1e-6, "{o} against {e}");
        }
    }

    /// A query against a context has the same output, bit for bit, as the lone query of the
    /// last block of a batch of `64 k + 1` and inside a full block: the quick profile's sizes
    /// (4 heads of 8, 64 context tokens), where faer's one-row product sums in another order.
    #[test]
    fn a_query_alone_in_its_block_is_the_query_in_any_block() {
        let s = |queries| AttentionShape {
            batch: 1,
            queries,
            context: 64,
            n_head: 4,
            head_dim: 8,
        };
        let row = 3 * 32;
        let context_qkv = values(64 * row, 11);
        for trial in 0..16 {
            let queries = QUERY_BLOCK + 1;
            let query_qkv = values(queries * row, 100 + trial);
            let lone = forward(
                &query_qkv,
                Some(&context_qkv),
                &[64; QUERY_BLOCK + 1],
                s(queries),
            );
            // The same last query at the end of a full block of 64.
            let within = &query_qkv[row..];
            let full = forward(
                within,
                Some(&context_qkv),
                &[64; QUERY_BLOCK],
                s(QUERY_BLOCK),
            );
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&lone[QUERY_BLOCK * 32..]),
                bits(&full[(QUERY_BLOCK - 1) * 32..]),
                "trial {trial}"
            );
        }
    }

    /// `sum(grad * out)` in `f64`, whose derivative at each input is that input's gradient.
    fn objective(
        query_qkv: &[f32],
        context_qkv: Option<&[f32]>,
        prefixes: &[usize],
        s: AttentionShape,
        grad: &[f32],
    ) -> f64 {
        let out = reference(query_qkv, context_qkv.unwrap_or(query_qkv), prefixes, s);
        out.iter().zip(grad).map(|(o, &g)| o * g as f64).sum()
    }

    /// Central differences of the `f64` objective at every input.
    fn numeric_gradient(inputs: &[f32], at: impl Fn(&[f32]) -> f64) -> Vec<f64> {
        let h = 1e-3f32;
        (0..inputs.len())
            .map(|j| {
                let mut plus = inputs.to_vec();
                plus[j] += h;
                let mut minus = inputs.to_vec();
                minus[j] -= h;
                (at(&plus) - at(&minus)) / (plus[j] as f64 - minus[j] as f64)
            })
            .collect()
    }

    fn assert_close(got: &[f32], expected: &[f64], what: &str) {
        assert_eq!(got.len(), expected.len(), "{what}: lengths");
        for (j, (g, e)) in got.iter().zip(expected).enumerate() {
            assert!(
                (*g as f64 - e).abs() < 2e-3 * (1.0 + e.abs()),
                "{what}[{j}]: {g} against {e}"
            );
        }
    }

    #[test]
    fn backward_matches_central_differences() {
        let s = shape(2, 5, 3);
        let query_qkv = values(2 * 5 * 45, 4);
        let context_qkv = values(2 * 3 * 45, 5);
        let prefixes = [3, 0, 2, 1, 3];
        let grad = values(2 * 5 * 15, 6);
        let (d_query, d_context) = backward(&query_qkv, Some(&context_qkv), &prefixes, s, &grad);
        let of_query = numeric_gradient(&query_qkv, |q| {
            objective(q, Some(&context_qkv), &prefixes, s, &grad)
        });
        let of_context = numeric_gradient(&context_qkv, |c| {
            objective(&query_qkv, Some(c), &prefixes, s, &grad)
        });
        assert_close(&d_query, &of_query, "query projections");
        assert_close(&d_context, &of_context, "context projections");
        // The context's queries take no part.
        for t in 0..2 * 3 {
            assert!(d_context[t * 45..t * 45 + 15].iter().all(|&v| v == 0.0));
        }

        let causal = shape(2, 5, 5);
        let qkv = values(2 * 5 * 45, 7);
        let prefixes: Vec<usize> = (0..5).collect();
        let (d_qkv, rest) = backward(&qkv, None, &prefixes, causal, &grad);
        assert!(rest.is_empty());
        let numeric = numeric_gradient(&qkv, |x| objective(x, None, &prefixes, causal, &grad));
        assert_close(&d_qkv, &numeric, "causal projections");
    }
}
