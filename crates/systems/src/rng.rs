//! Seeded random streams that do not depend on the order work is done in.
//!
//! Every random quantity (the parameters of task 7, the initial states of task 7's rollouts...)
//! draws from its own ChaCha8 stream, keyed by the user's seed, a purpose and an index. Parallel
//! generation therefore gives bit-identical results on any number of threads.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// What a stream is used for; keeps the streams of one seed apart.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u64)]
pub enum Purpose {
    /// Parameter draws of tasks.
    Parameters = 1,
    /// Initial states of rollouts.
    InitialStates = 2,
    /// Shuffling of pairs.
    Shuffle = 3,
    /// Picking tasks, pairs and prefix lengths for prompt batches.
    Prompts = 4,
    /// Anything else keyed by the caller.
    Other = 5,
}

/// The stream for `(seed, purpose, index)`.
pub fn stream(seed: u64, purpose: Purpose, index: u64) -> ChaCha8Rng {
    // Mix the purpose into the key (a 64-bit odd-constant multiply spreads the bits), and use the
    // index as ChaCha's stream number, which gives 2^64 independent streams per key.
    let key = seed ^ (purpose as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    let mut rng = ChaCha8Rng::seed_from_u64(key);
    rng.set_stream(index);
    rng
}
