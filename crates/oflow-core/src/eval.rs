//! Evaluation arithmetic shared by every success-rate report: Wilson intervals for one
//! variant, and the exact McNemar test for two variants run on the same episodes.

/// 95 % Wilson score interval for `successes` out of `trials` (z = 1.96). Unlike the normal
/// approximation it stays inside [0, 1] and is sensible at 0 % and 100 %.
pub fn wilson_interval(successes: usize, trials: usize) -> (f64, f64) {
    if trials == 0 {
        return (0.0, 1.0);
    }
    let z = 1.959_963_984_540_054_f64;
    let n = trials as f64;
    let p = successes as f64 / n;
    let denom = 1.0 + z * z / n;
    let center = (p + z * z / (2.0 * n)) / denom;
    let half = z * ((p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt()) / denom;
    ((center - half).max(0.0), (center + half).min(1.0))
}

/// Two variants evaluated on the same episodes, episode by episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Paired {
    /// Episodes only the first variant solved.
    pub a_only: usize,
    /// Episodes only the second variant solved.
    pub b_only: usize,
    /// Episodes both solved.
    pub both: usize,
    /// Episodes neither solved.
    pub neither: usize,
    /// Exact two-sided McNemar p-value ([`mcnemar_exact`]) of `a_only` against `b_only`.
    pub p_value: f64,
}

/// Compare two variants' per-episode outcomes on the same episodes, in the same order.
///
/// # Panics
/// If the slices differ in length: outcomes of different episodes cannot be paired.
pub fn paired(a: &[bool], b: &[bool]) -> Paired {
    assert_eq!(
        a.len(),
        b.len(),
        "paired outcomes must cover the same episodes ({} vs {})",
        a.len(),
        b.len()
    );
    let count =
        |f: &dyn Fn(bool, bool) -> bool| a.iter().zip(b).filter(|(x, y)| f(**x, **y)).count();
    let a_only = count(&|x, y| x && !y);
    let b_only = count(&|x, y| !x && y);
    Paired {
        a_only,
        b_only,
        both: count(&|x, y| x && y),
        neither: count(&|x, y| !x && !y),
        p_value: mcnemar_exact(a_only, b_only),
    }
}

/// Exact two-sided McNemar p-value for `b` and `c` discordant pairs: twice the probability
/// that a Binomial(b + c, 1/2) is at most min(b, c), capped at 1 (1 when there are no
/// discordant pairs). Computed in log space, so it stays exact for thousands of pairs.
pub fn mcnemar_exact(b: usize, c: usize) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    let k = b.min(c);
    // log P(X = i), i = 0..=k, by the ratio C(n, i) / C(n, i - 1) = (n - i + 1) / i.
    let mut log_pmf = -(n as f64) * std::f64::consts::LN_2;
    let mut terms = vec![log_pmf];
    for i in 1..=k {
        log_pmf += ((n - i + 1) as f64 / i as f64).ln();
        terms.push(log_pmf);
    }
    let max = terms.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let tail = max.exp() * terms.iter().map(|t| (t - max).exp()).sum::<f64>();
    (2.0 * tail).min(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mcnemar_matches_hand_computed_binomial_tails() {
        // n = 12, k = 2: 2 * (1 + 12 + 66) / 4096.
        assert!((mcnemar_exact(10, 2) - 158.0 / 4096.0).abs() < 1e-12);
        assert!(
            (mcnemar_exact(2, 10) - 158.0 / 4096.0).abs() < 1e-12,
            "symmetric"
        );
        // n = 6, k = 0: 2 / 64.
        assert!((mcnemar_exact(6, 0) - 2.0 / 64.0).abs() < 1e-12);
        // n = 5, k = 0: 2 / 32.
        assert!((mcnemar_exact(0, 5) - 0.0625).abs() < 1e-12);
        // Balanced or no discordant pairs: no evidence.
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        assert_eq!(mcnemar_exact(1, 0), 1.0);
        assert_eq!(mcnemar_exact(7, 7), 1.0);
        // n = 41, k = 17: sum_{i<=17} C(41, i) = 383,607,379,756 (exact integers), / 2^41.
        let tail = 383_607_379_756.0 / 2f64.powi(41);
        assert!(
            (mcnemar_exact(24, 17) - 2.0 * tail).abs() < 1e-12,
            "{}",
            mcnemar_exact(24, 17)
        );
        // Thousands of pairs neither underflow nor overflow.
        let p = mcnemar_exact(1100, 900);
        assert!(p > 0.0 && p < 1e-4, "{p}");
    }

    #[test]
    fn paired_counts_each_kind_of_episode() {
        let a = [true, true, false, false, true, false];
        let b = [true, false, true, false, false, false];
        let p = paired(&a, &b);
        assert_eq!((p.a_only, p.b_only, p.both, p.neither), (2, 1, 1, 2));
        assert_eq!(p.p_value, 1.0);
    }

    #[test]
    fn matches_reference_values() {
        // Reference values of the closed-form Wilson score interval (z = 1.96), computed in f64.
        let (lo, hi) = wilson_interval(45, 50);
        assert!(
            (lo - 0.78640).abs() < 1e-4 && (hi - 0.95652).abs() < 1e-4,
            "{lo} {hi}"
        );
        let (lo, hi) = wilson_interval(0, 10);
        assert!(lo == 0.0 && (hi - 0.27753).abs() < 1e-4, "{hi}");
        let (lo, hi) = wilson_interval(10, 10);
        assert!(
            (lo - 0.72247).abs() < 1e-4 && (hi - 1.0).abs() < 1e-12,
            "{lo} {hi}"
        );
    }
}
