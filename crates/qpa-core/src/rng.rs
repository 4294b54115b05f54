//! Per-run random streams. Every stream of a run is derived from the run's seed and a fixed stream name
//! only, never from its position in a batch, so a run trained alone and inside a batch draws the same
//! numbers. Keys are split into named streams and never reused (purejaxrl#35: vmapped seeds that shared
//! one init).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The random generator every component takes explicitly.
pub type Rng = ChaCha8Rng;

/// Named streams of one run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    /// Network initialisation.
    Init,
    /// Replay minibatch indices.
    Replay,
    /// Policy noise and seed-step random actions.
    Act,
    /// Training environment resets (offset by env index).
    Env,
    /// Evaluation environment resets (offset by env index).
    EvalEnv,
    /// Query selection, teacher noise and reward-model minibatches.
    Feedback,
}

impl Stream {
    fn tag(self) -> u64 {
        match self {
            Stream::Init => 1,
            Stream::Replay => 2,
            Stream::Act => 3,
            Stream::Env => 4,
            Stream::EvalEnv => 5,
            Stream::Feedback => 6,
        }
    }
}

/// The generator of stream `stream`, sub-stream `index`, of the run with `seed`.
pub fn stream(seed: u64, stream: Stream, index: u64) -> Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream.tag() << 32 | (index & 0xffff_ffff));
    rng
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng as _;

    #[test]
    fn streams_of_one_seed_differ() {
        let a: u64 = stream(7, Stream::Init, 0).random();
        let b: u64 = stream(7, Stream::Replay, 0).random();
        let c: u64 = stream(7, Stream::Env, 1).random();
        assert!(a != b && b != c && a != c);
    }

    #[test]
    fn a_stream_is_a_function_of_seed_and_name_only() {
        let a: [u64; 4] = stream(3, Stream::Act, 2).random();
        let b: [u64; 4] = stream(3, Stream::Act, 2).random();
        assert_eq!(a, b);
    }
}
