//! The in-context transformer `G(x | C)` of LILAD: a GPT-2 that reads a
//! prompt of state / next-state pairs and predicts, for every prefix of the
//! prompt, the next state of a query conditioned on that prefix.
//!
//! - [`InContextTransformerConfig`] holds the sizes, [`InContextTransformerConfig::init`]
//!   builds the model with GPT-2 initialisation.
//! - [`InContextTransformer::forward`] gives the predictions for every prefix
//!   of a batch of prompts in one pass.
//! - [`InContextTransformer::encode_context`] encodes contexts once into a
//!   [`ContextCache`]; [`InContextTransformer::query`] evaluates any batch of
//!   queries against any prefix of it with the same numbers as the full pass.
//! - [`InContextTransformer::features_with_cache`], [`InContextTransformer::query_features`]
//!   and [`InContextTransformer::query_prefixes_features`] give the features `ln_f(h_L)` the
//!   head reads, [`InContextTransformer::head_outputs`] the head's first outputs alone.
//! - [`InContextTransformer::save`] / [`InContextTransformer::load`] keep a
//!   model as a directory holding `config.json` and the weights.
//!
//! The token layout, masks and cache are described in `docs/models.md`.
//!
//! `cargo run -p lilad-icl-transformer --example in_context` builds a small `G` from a seed,
//! runs it on a prompt and queries the context cache.

mod attention;
mod block;
mod cache;
mod config;
mod embedding;
mod error;
mod init;
mod io;
mod mlp;
mod model;
mod norm;

pub use attention::{KeyValue, SelfAttention};
pub use block::Block;
pub use cache::ContextCache;
pub use config::{InContextTransformerConfig, MatrixLayout};
pub use embedding::TokenEmbedding;
pub use error::ModelError;
pub use io::{CONFIG_FILE, SavedModel, WEIGHTS_FILE};
pub use mlp::Mlp;
pub use model::InContextTransformer;
