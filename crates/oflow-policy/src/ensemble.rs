//! Temporal ensembling of overlapping action chunks (ACT's execution rule, LeRobot's
//! `temporal_ensemble_coeff`): the policy is asked every few steps, and the action executed at
//! a step is the weighted mean of every kept chunk's prediction for that step, the oldest
//! weighted `1`, the next `exp(−m)`, then `exp(−2m)`, … A client-side rule: it needs no
//! change to the policy, and does not decide how often the policy is asked.

/// The chunks predicted for one episode that still cover a future step.
#[derive(Debug, Clone)]
pub struct TemporalEnsemble {
    coeff: f32,
    action_dim: usize,
    /// `(first step, actions [len · action_dim])`, oldest first.
    chunks: Vec<(u64, Vec<f32>)>,
}

impl TemporalEnsemble {
    /// An empty ensemble for actions of `action_dim` values, weighting the chunk of age rank
    /// `i` (0 the oldest) by `exp(−coeff · i)`: `coeff > 0` favors older predictions (ACT's
    /// 0.01 is nearly a plain mean), `coeff < 0` newer ones.
    pub fn new(coeff: f32, action_dim: usize) -> Self {
        Self {
            coeff,
            action_dim,
            chunks: Vec::new(),
        }
    }

    /// Add the chunk predicted at step `step` (`[len · action_dim]`: its first action is for
    /// `step`).
    pub fn push(&mut self, step: u64, chunk: &[f32]) {
        debug_assert_eq!(chunk.len() % self.action_dim, 0);
        self.chunks.push((step, chunk.to_vec()));
    }

    /// The action for step `step`, from every kept chunk that covers it; `None` when none
    /// does. Chunks that end before `step` are dropped.
    pub fn action(&mut self, step: u64) -> Option<Vec<f32>> {
        let d = self.action_dim;
        self.chunks
            .retain(|(start, a)| step >= *start && ((step - start) as usize) < a.len() / d);
        let mut sum = vec![0f32; d];
        let mut total = 0f32;
        // Exponents relative to the largest, so a large |coeff| cannot overflow.
        let top = (0..self.chunks.len())
            .map(|rank| -self.coeff * rank as f32)
            .fold(f32::NEG_INFINITY, f32::max);
        for (rank, (start, a)) in self.chunks.iter().enumerate() {
            let w = (-self.coeff * rank as f32 - top).exp();
            let at = (step - start) as usize * d;
            for (s, v) in sum.iter_mut().zip(&a[at..at + d]) {
                *s += w * v;
            }
            total += w;
        }
        (total > 0.0).then(|| sum.into_iter().map(|s| s / total).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_overlapping_chunks_oldest_first() {
        let mut e = TemporalEnsemble::new(0.5, 1);
        assert_eq!(e.action(0), None);
        e.push(0, &[0.0, 1.0, 2.0]);
        assert_eq!(e.action(0), Some(vec![0.0]));
        e.push(1, &[10.0, 20.0, 30.0]);
        // Step 1: the old chunk says 1 (weight 1), the new one 10 (weight e^-0.5).
        let w = (-0.5f32).exp();
        let expect = (1.0 + 10.0 * w) / (1.0 + w);
        assert!((e.action(1).unwrap()[0] - expect).abs() < 1e-6);
        // Step 3: the first chunk has ended, the second is alone (and now the oldest).
        assert_eq!(e.action(3), Some(vec![30.0]));
        assert_eq!(e.action(4), None);
    }

    #[test]
    fn large_coefficients_pick_one_chunk_without_overflow() {
        let mut newest = TemporalEnsemble::new(-200.0, 1);
        let mut oldest = TemporalEnsemble::new(200.0, 1);
        for e in [&mut newest, &mut oldest] {
            for k in 0..4 {
                e.push(k, &[k as f32; 8]);
            }
        }
        assert_eq!(newest.action(3), Some(vec![3.0]));
        assert_eq!(oldest.action(3), Some(vec![0.0]));
    }

    #[test]
    fn zero_coefficient_is_the_plain_mean_per_dimension() {
        let mut e = TemporalEnsemble::new(0.0, 2);
        e.push(0, &[1.0, -1.0, 3.0, -3.0]);
        e.push(1, &[5.0, -5.0]);
        assert_eq!(e.action(1), Some(vec![4.0, -4.0]));
    }
}
