//! The preference buffer of one run: labelled segment pairs (σ0, σ1, y), y = P[σ1 ≻ σ0] ∈ {0, ½, 1}, as
//! contiguous `[n, len, dim]` arrays. Segments are stored whole (50 steps; SURF's 60); QPA's snippets and
//! SURF's crops are windows drawn afresh at every training minibatch, as the references do.

/// Labelled pairs of one run.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PreferenceBuffer {
    len: usize,
    dim: usize,
    /// `[n, 2, len, dim]`: σ0 then σ1 of each pair.
    pairs: Vec<f32>,
    /// `[n]`
    labels: Vec<f32>,
}

impl PreferenceBuffer {
    /// Pairs of `len`-step segments with `dim` features per step.
    pub fn new(len: usize, dim: usize) -> Self {
        PreferenceBuffer { len, dim, pairs: Vec::new(), labels: Vec::new() }
    }

    /// Add one pair; `sa0`, `sa1` are `[len, dim]`, `y` is P[σ1 ≻ σ0].
    pub fn push(&mut self, sa0: &[f32], sa1: &[f32], y: f32) {
        assert_eq!(sa0.len(), self.len * self.dim);
        assert_eq!(sa1.len(), self.len * self.dim);
        assert!(y == 0.0 || y == 0.5 || y == 1.0, "labels are 0, 1/2 or 1");
        self.pairs.extend_from_slice(sa0);
        self.pairs.extend_from_slice(sa1);
        self.labels.push(y);
    }

    pub fn len(&self) -> usize {
        self.labels.len()
    }

    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }

    pub fn segment_len(&self) -> usize {
        self.len
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    /// All pairs, `[n, 2, len, dim]`.
    pub fn pairs(&self) -> &[f32] {
        &self.pairs
    }

    pub fn labels(&self) -> &[f32] {
        &self.labels
    }

    /// Pair `i`'s σ0 and σ1, flattened together (`[2, len, dim]`): the k-center feature of a pair.
    pub fn pair(&self, i: usize) -> &[f32] {
        let w = 2 * self.len * self.dim;
        &self.pairs[i * w..(i + 1) * w]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairs_are_stored_contiguously_with_their_labels() {
        let mut b = PreferenceBuffer::new(2, 1);
        b.push(&[1.0, 2.0], &[3.0, 4.0], 1.0);
        b.push(&[5.0, 6.0], &[7.0, 8.0], 0.5);
        assert_eq!(b.len(), 2);
        assert_eq!(b.pair(1), &[5.0, 6.0, 7.0, 8.0]);
        assert_eq!(b.labels(), &[1.0, 0.5]);
    }

    #[test]
    #[should_panic(expected = "labels are")]
    fn a_label_outside_zero_half_one_is_refused() {
        PreferenceBuffer::new(1, 1).push(&[0.0], &[0.0], 0.7);
    }
}
