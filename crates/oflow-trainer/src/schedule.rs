//! Learning-rate schedules: linear warmup, then cosine decay or constant.

use serde::{Deserialize, Serialize};

/// What follows the warmup.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Decay {
    /// Half-cosine from the peak to `min_lr_ratio · lr` at the last step.
    #[default]
    Cosine,
    /// The peak rate until the end.
    Constant,
}

/// Warmup then decay, as a pure function of the step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LrSchedule {
    /// Peak learning rate.
    pub lr: f64,
    /// Linear warmup steps (from lr/warmup at step 0 to lr).
    pub warmup_steps: u64,
    /// Decay after the warmup.
    pub decay: Decay,
    /// Final rate as a fraction of the peak (cosine only).
    pub min_lr_ratio: f64,
    /// Total optimizer steps.
    pub total_steps: u64,
}

impl LrSchedule {
    /// Learning rate of optimizer step `step` (0-based).
    pub fn at(&self, step: u64) -> f64 {
        if step < self.warmup_steps {
            return self.lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        match self.decay {
            Decay::Constant => self.lr,
            Decay::Cosine => {
                let span = self.total_steps.saturating_sub(self.warmup_steps).max(1) as f64;
                let progress = ((step - self.warmup_steps) as f64 / span).min(1.0);
                let floor = self.lr * self.min_lr_ratio;
                floor + (self.lr - floor) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warmup_then_cosine_to_the_floor() {
        let s = LrSchedule {
            lr: 1e-3,
            warmup_steps: 4,
            decay: Decay::Cosine,
            min_lr_ratio: 0.1,
            total_steps: 104,
        };
        assert!((s.at(0) - 2.5e-4).abs() < 1e-12);
        assert!((s.at(3) - 1e-3).abs() < 1e-12);
        assert!((s.at(4) - 1e-3).abs() < 1e-12);
        assert!((s.at(54) - 5.5e-4).abs() < 1e-9, "halfway is the midpoint");
        assert!((s.at(104) - 1e-4).abs() < 1e-12);
        let c = LrSchedule {
            decay: Decay::Constant,
            ..s
        };
        assert_eq!(c.at(90), 1e-3);
    }
}
