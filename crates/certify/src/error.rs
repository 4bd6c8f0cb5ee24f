//! Errors of certification.

use lilad_icl_transformer::ModelError;

/// Inputs the certifier cannot work with.
#[derive(Debug, thiserror::Error)]
pub enum CertifyError {
    /// A model call failed (shapes, sizes).
    #[error(transparent)]
    Model(#[from] ModelError),
    /// The two models do not describe the same states.
    #[error("the dynamics model has state dimension {dynamics}, the Lyapunov model {lyapunov}")]
    ModelMismatch {
        /// `G`'s state dimension.
        dynamics: usize,
        /// `V`'s state dimension.
        lyapunov: usize,
    },
    /// A buffer of the wrong length.
    #[error("{what} has {len} values, which is not a whole number of states of dimension {dim}")]
    Shape {
        /// What was passed.
        what: &'static str,
        /// Its length.
        len: usize,
        /// The state dimension.
        dim: usize,
    },
    /// A context with no pairs, or more than the models accept.
    #[error("the context has {pairs} pairs; the models accept 1 to {max} pairs")]
    ContextSize {
        /// Pairs given.
        pairs: usize,
        /// Largest context the models take.
        max: usize,
    },
    /// NaN or infinity in a context or a state.
    #[error("{what}: value {index} is not finite ({value})")]
    NonFinite {
        /// What was passed.
        what: &'static str,
        /// Position in the buffer.
        index: usize,
        /// The value.
        value: f32,
    },
    /// Settings out of range.
    #[error("invalid certification setting: {0}")]
    Config(String),
}
