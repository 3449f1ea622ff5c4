//! Evaluation arithmetic shared by every success-rate report.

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

#[cfg(test)]
mod tests {
    use super::*;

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
