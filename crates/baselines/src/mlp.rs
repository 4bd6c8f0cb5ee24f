//! The MLP meta-model of MAML and CVaR: a map `R^d -> R^d` predicting the next state.
//!
//! ```text
//! h_0 = x,   h_k = act(h_{k-1} W_k + b_k)  (k = 1..K),   net(x) = h_K W_out + b_out
//! M_theta(x) = x + net(x)     (residual, the default)   or   net(x)
//! ```
//! with `W_k: [w_{k-1}, w_k]`, `w_0 = d`, `W_out: [w_K, d]`, `theta = (W_k, b_k, W_out, b_out)`.
//!
//! The residual form is the default because every benchmark is a sampled continuous-time
//! system, `x_{t+1} = x_t + O(dt)`: with the output layer initialised small the untrained model
//! is already close to the identity, and the network only learns the (small) increment. The
//! direct form is kept for comparison.
//!
//! MAML needs the model at parameters other than its own (`theta - alpha grad L`), so besides
//! the [`Module`] forward there is a functional one, [`Mlp::forward_with`], over an explicit
//! parameter set [`MlpParams`], and [`Mlp::loss_and_grad`] gives the loss
//! `L(D) = 1/|D| sum_j |M(x_j) - y_j|` and its gradient at any parameter set.
//!
//! # Shapes
//!
//! - input: `[n, d]`
//! - output: `[n, d]`

use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::tensor::activation::{gelu, relu, silu, tanh};
use burn::tensor::{Device, Tensor};
use lilad_tensor::ParamInit;
// burn's `linear` (and `x W + b` as `matmul` and `add` compute it), the products written
// straight into their outputs on flex.
use lilad_tensor::ops::{linear, linear_layer};
use serde::{Deserialize, Serialize};

use crate::error::BaselineError;

/// Added under the square root of `|e|^2` in the loss so its gradient stays finite at `e = 0`.
pub const NORM_EPS: f32 = 1e-12;

/// Hidden-layer nonlinearity.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    /// `tanh` (smooth, so the Hessian MAML uses exists everywhere).
    #[default]
    Tanh,
    /// `max(x, 0)`.
    Relu,
    /// Gaussian error linear unit.
    Gelu,
    /// `x sigmoid(x)`.
    Silu,
}

impl Activation {
    fn apply(self, x: Tensor<2>) -> Tensor<2> {
        match self {
            Activation::Tanh => tanh(x),
            Activation::Relu => relu(x),
            Activation::Gelu => gelu(x),
            Activation::Silu => silu(x),
        }
    }
}

/// Sizes of an [`Mlp`] (the state dimension comes from the data).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MlpConfig {
    /// Hidden widths `w_1..w_K`, each at least 1; empty gives an affine map.
    pub hidden: Vec<usize>,
    /// Hidden nonlinearity.
    pub activation: Activation,
    /// Predict `x + net(x)` (true) or `net(x)` (false).
    pub residual: bool,
}

impl Default for MlpConfig {
    fn default() -> Self {
        Self {
            hidden: vec![64, 64],
            activation: Activation::Tanh,
            residual: true,
        }
    }
}

impl MlpConfig {
    /// Checks the sizes; `field` prefixes the field names in errors (`mlp`).
    pub fn validate(&self) -> Result<(), BaselineError> {
        if self.hidden.contains(&0) {
            return Err(BaselineError::config(
                "mlp.hidden",
                format!("must hold positive widths, got {:?}", self.hidden),
            ));
        }
        Ok(())
    }

    /// A freshly initialised MLP for states of dimension `dim`: hidden weights
    /// `N(0, 1 / fan_in)` (LeCun), output weights `N(0, 0.01 / fan_in)`, biases zero. Layer
    /// `k`'s weight is drawn on the host from `params`' stream `layers.k.weight`.
    pub fn init(&self, dim: usize, params: &ParamInit, device: &Device) -> Mlp {
        let mut widths = vec![dim];
        widths.extend(&self.hidden);
        widths.push(dim);
        let last = widths.len() - 2;
        let layers = widths
            .windows(2)
            .enumerate()
            .map(|(k, w)| {
                let gain = if k == last { 0.1 } else { 1.0 };
                let std = gain / (w[0] as f64).sqrt();
                Linear {
                    weight: params.normal(&format!("layers.{k}.weight"), [w[0], w[1]], std, device),
                    bias: Some(params.constant([w[1]], 0.0, device)),
                }
            })
            .collect();
        Mlp {
            layers,
            activation: self.activation,
            residual: self.residual,
        }
    }
}

/// The MLP `x -> x + net(x)` (or `net(x)`), see the module docs.
#[derive(Module, Debug)]
pub struct Mlp {
    /// The hidden layers, then the output layer.
    pub layers: Vec<Linear>,
    /// Hidden nonlinearity.
    #[module(skip)]
    pub activation: Activation,
    /// Whether the input is added to the output.
    #[module(skip)]
    pub residual: bool,
}

/// An explicit parameter set of an [`Mlp`]: one weight `[in, out]` and bias `[out]` per layer,
/// as plain tensors, in layer order. Arithmetic on parameter sets (`theta - alpha g`, inner
/// products, norms) is what MAML's inner step and Hessian-vector products are made of.
#[derive(Clone, Debug)]
pub struct MlpParams {
    /// Weights, `[in, out]` each.
    pub weights: Vec<Tensor<2>>,
    /// Biases, `[out]` each.
    pub biases: Vec<Tensor<1>>,
}

impl MlpParams {
    fn zip_map(
        &self,
        other: &Self,
        fw: impl Fn(Tensor<2>, Tensor<2>) -> Tensor<2>,
        fb: impl Fn(Tensor<1>, Tensor<1>) -> Tensor<1>,
    ) -> Self {
        Self {
            weights: self
                .weights
                .iter()
                .zip(&other.weights)
                .map(|(a, b)| fw(a.clone(), b.clone()))
                .collect(),
            biases: self
                .biases
                .iter()
                .zip(&other.biases)
                .map(|(a, b)| fb(a.clone(), b.clone()))
                .collect(),
        }
    }

    /// `self + scale * other`.
    pub fn add_scaled(&self, scale: f32, other: &Self) -> Self {
        self.zip_map(other, |a, b| a + b * scale, |a, b| a + b * scale)
    }

    /// `scale * self`.
    pub fn scaled(&self, scale: f32) -> Self {
        Self {
            weights: self.weights.iter().map(|w| w.clone() * scale).collect(),
            biases: self.biases.iter().map(|b| b.clone() * scale).collect(),
        }
    }

    /// Zeros of the same shapes.
    pub fn zeros_like(&self) -> Self {
        Self {
            weights: self.weights.iter().map(|w| w.zeros_like()).collect(),
            biases: self.biases.iter().map(|b| b.zeros_like()).collect(),
        }
    }

    /// Inner product `<self, other>` over all parameters (accumulated in `f64` per tensor).
    pub fn dot(&self, other: &Self) -> f64 {
        let w: f64 = self
            .weights
            .iter()
            .zip(&other.weights)
            .map(|(a, b)| scalar((a.clone() * b.clone()).sum()))
            .sum();
        let b: f64 = self
            .biases
            .iter()
            .zip(&other.biases)
            .map(|(a, b)| scalar((a.clone() * b.clone()).sum()))
            .sum();
        w + b
    }

    /// Euclidean norm over all parameters.
    pub fn norm(&self) -> f64 {
        self.dot(self).sqrt()
    }

    /// Number of scalar parameters.
    pub fn len(&self) -> usize {
        let w: usize = self
            .weights
            .iter()
            .map(|w| w.dims().iter().product::<usize>())
            .sum();
        let b: usize = self.biases.iter().map(|b| b.dims()[0]).sum();
        w + b
    }

    /// Whether there are no parameters at all.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// All parameters flattened (weights row-major, layer by layer, then the biases).
    pub fn to_vec(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.len());
        for w in &self.weights {
            out.extend(lilad_tensor::tensor_to_vec(w.clone()));
        }
        for b in &self.biases {
            out.extend(lilad_tensor::tensor_to_vec(b.clone()));
        }
        out
    }

    /// The inverse of [`to_vec`](Self::to_vec): a parameter set of the shapes of `self` holding
    /// `values`.
    ///
    /// # Panics
    ///
    /// If `values` does not hold [`len`](Self::len) numbers.
    #[track_caller]
    pub fn from_vec_like(&self, values: &[f32]) -> Self {
        assert_eq!(
            values.len(),
            self.len(),
            "parameter vector of the wrong length"
        );
        let mut at = 0;
        let mut take = |n: usize| {
            let slice = &values[at..at + n];
            at += n;
            slice
        };
        let weights = self
            .weights
            .iter()
            .map(|w| {
                let dims = w.dims();
                lilad_tensor::tensor_from_f32(take(dims[0] * dims[1]), dims, &w.device())
            })
            .collect();
        let biases = self
            .biases
            .iter()
            .map(|b| {
                let dims = b.dims();
                lilad_tensor::tensor_from_f32(take(dims[0]), dims, &b.device())
            })
            .collect();
        Self { weights, biases }
    }

    /// The same values without autodiff.
    pub fn inner(&self) -> Self {
        Self {
            weights: self.weights.iter().map(|w| w.clone().inner()).collect(),
            biases: self.biases.iter().map(|b| b.clone().inner()).collect(),
        }
    }

    /// Fresh autodiff leaves holding the same values, each retaining its gradient.
    pub fn leaves(&self) -> Self {
        Self {
            weights: self
                .weights
                .iter()
                .map(|w| w.clone().inner().autodiff().require_grad())
                .collect(),
            biases: self
                .biases
                .iter()
                .map(|b| b.clone().inner().autodiff().require_grad())
                .collect(),
        }
    }

    /// The gradients of these leaves (see [`leaves`](Self::leaves)), zero where a leaf got none.
    fn grads(&self, grads: &burn::tensor::Gradients) -> Self {
        Self {
            weights: self
                .weights
                .iter()
                .map(|w| {
                    w.grad(grads)
                        .unwrap_or_else(|| w.clone().inner().zeros_like())
                })
                .collect(),
            biases: self
                .biases
                .iter()
                .map(|b| {
                    b.grad(grads)
                        .unwrap_or_else(|| b.clone().inner().zeros_like())
                })
                .collect(),
        }
    }
}

/// The single value of a one-element tensor, as `f64`.
pub(crate) fn scalar(t: Tensor<1>) -> f64 {
    lilad_tensor::tensor_to_vec(t)[0] as f64
}

/// `L = 1/n sum_j sqrt(|p_j - y_j|^2 + NORM_EPS)`: the mean Euclidean error of the paper.
///
/// # Shapes
///
/// - `prediction`, `target`: `[n, d]`
/// - output: `[1]`
pub fn mean_norm_loss(prediction: Tensor<2>, target: Tensor<2>) -> Tensor<1> {
    pair_norms(prediction, target).mean()
}

/// `sqrt(|p_j - y_j|^2 + NORM_EPS)` per pair.
///
/// # Shapes
///
/// - `prediction`, `target`: `[n, d]`
/// - output: `[n]`
pub fn pair_norms(prediction: Tensor<2>, target: Tensor<2>) -> Tensor<1> {
    let squared = (prediction - target).powi_scalar(2).sum_dim(1); // [n, 1]
    (squared + NORM_EPS).sqrt().squeeze_dim(1)
}

impl Mlp {
    /// The model's own parameters, as plain tensors without autodiff.
    pub fn params(&self) -> MlpParams {
        MlpParams {
            weights: self.layers.iter().map(|l| l.weight.val().inner()).collect(),
            biases: self
                .layers
                .iter()
                .map(|l| {
                    l.bias
                        .as_ref()
                        .expect("an Mlp layer always has a bias")
                        .val()
                        .inner()
                })
                .collect(),
        }
    }

    /// A copy of the model holding `params` (same parameter ids, so an optimiser's state
    /// still applies).
    pub fn with_params(&self, params: &MlpParams) -> Mlp {
        let layers = self
            .layers
            .iter()
            .zip(params.weights.iter().zip(&params.biases))
            .map(|(layer, (w, b))| Linear {
                weight: Param::initialized(layer.weight.id, w.clone()),
                bias: layer
                    .bias
                    .as_ref()
                    .map(|bias| Param::initialized(bias.id, b.clone())),
            })
            .collect();
        Mlp {
            layers,
            activation: self.activation,
            residual: self.residual,
        }
    }

    /// The state dimension `d`.
    pub fn dim(&self) -> usize {
        self.layers[0].weight.dims()[0]
    }

    /// `M_theta(x)` at the model's own parameters.
    ///
    /// # Shapes
    ///
    /// - `x`: `[n, d]`
    /// - output: `[n, d]`
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let mut h = x.clone();
        let last = self.layers.len() - 1;
        for (k, layer) in self.layers.iter().enumerate() {
            h = linear_layer(layer, h);
            if k < last {
                h = self.activation.apply(h);
            }
        }
        if self.residual { x + h } else { h }
    }

    /// `M_theta(x)` at explicit parameters `theta` (of this model's shapes).
    ///
    /// # Shapes
    ///
    /// - `x`: `[n, d]`
    /// - output: `[n, d]`
    pub fn forward_with(&self, params: &MlpParams, x: Tensor<2>) -> Tensor<2> {
        let mut h = x.clone();
        let last = params.weights.len() - 1;
        for (k, (w, b)) in params.weights.iter().zip(&params.biases).enumerate() {
            h = linear(h, w.clone(), Some(b.clone()));
            if k < last {
                h = self.activation.apply(h);
            }
        }
        if self.residual { x + h } else { h }
    }

    /// `L(D)` at `params` on pairs `x -> y`, and its gradient with respect to `params`.
    ///
    /// # Shapes
    ///
    /// - `x`, `y`: `[n, d]`, plain or autodiff (they are treated as constants).
    pub fn loss_and_grad(
        &self,
        params: &MlpParams,
        x: &Tensor<2>,
        y: &Tensor<2>,
    ) -> (f32, MlpParams) {
        let leaves = params.leaves();
        let prediction = self.forward_with(&leaves, x.clone().inner().autodiff());
        let loss = mean_norm_loss(prediction, y.clone().inner().autodiff());
        let grads = loss.backward();
        let value = scalar(loss.inner()) as f32;
        (value, leaves.grads(&grads))
    }

    /// `L(D)` at `params`, no gradient.
    pub fn loss(&self, params: &MlpParams, x: &Tensor<2>, y: &Tensor<2>) -> f32 {
        let prediction = self.forward_with(&params.inner(), x.clone().inner());
        scalar(mean_norm_loss(prediction, y.clone().inner())) as f32
    }
}
