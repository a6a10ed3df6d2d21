//! The statistics of the paper's Section 2.4.1: paired differences with their mean, 95%
//! confidence interval and paired t-test (Student's t from statrs), and a Kolmogorov-Smirnov
//! check of normality on the standardised differences.
//!
//! The Kolmogorov distribution is not in statrs, so it is written here from its series
//! `P(K > x) = 2 sum_{k>=1} (-1)^(k-1) exp(-2 k^2 x^2)`, with Stephens' small-sample scaling
//! `x = (sqrt(n) + 0.12 + 0.11 / sqrt(n)) D`. Like the paper's use of MATLAB's `kstest`, the
//! differences are standardised with their own mean and SD and compared with N(0, 1) without a
//! Lilliefors correction, so the p-value is conservative (too high).

use serde::Serialize;
use statrs::distribution::{ContinuousCDF, Normal, StudentsT};

/// Summary of paired differences.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PairedTest {
    /// Number of pairs.
    pub n: usize,
    /// Mean difference.
    pub mean: f64,
    /// Sample standard deviation of the differences.
    pub sd: f64,
    /// 95% confidence interval of the mean, low end.
    pub ci95_low: f64,
    /// 95% confidence interval of the mean, high end.
    pub ci95_high: f64,
    /// `t = mean / (sd / sqrt(n))`.
    pub t: f64,
    /// Two-sided p-value of the paired t-test.
    pub p_value: f64,
    /// Kolmogorov-Smirnov p-value of normality of the standardised differences.
    pub ks_normality_p_value: f64,
}

/// Mean and sample SD.
pub fn mean_sd(x: &[f64]) -> (f64, f64) {
    let n = x.len() as f64;
    let mean = x.iter().sum::<f64>() / n;
    let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, var.sqrt())
}

/// The `p` quantile of Student's t with `df` degrees of freedom.
pub fn t_quantile(p: f64, df: f64) -> f64 {
    StudentsT::new(0.0, 1.0, df).map_or(f64::NAN, |t| t.inverse_cdf(p))
}

/// `P(K <= x)` for the Kolmogorov distribution.
pub fn kolmogorov_cdf(x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x < 0.2 {
        // The alternating series converges slowly here; the other form is exact and fast:
        // P(K <= x) = sqrt(2 pi) / x sum exp(-(2k - 1)^2 pi^2 / (8 x^2)).
        let s: f64 = (1..=20)
            .map(|k| (-((2 * k - 1) as f64).powi(2) * std::f64::consts::PI.powi(2) / (8.0 * x * x)).exp())
            .sum();
        return (2.0 * std::f64::consts::PI).sqrt() / x * s;
    }
    let tail: f64 = (1..=100)
        .map(|k| {
            let k = f64::from(k);
            let sign = if k as i64 % 2 == 1 { 1.0 } else { -1.0 };
            sign * (-2.0 * k * k * x * x).exp()
        })
        .sum();
    (1.0 - 2.0 * tail).clamp(0.0, 1.0)
}

/// Kolmogorov-Smirnov statistic and p-value of `x` standardised, against N(0, 1).
pub fn ks_normality(x: &[f64]) -> (f64, f64) {
    let n = x.len();
    let (mean, sd) = mean_sd(x);
    if n < 2 || sd.is_nan() || sd <= 0.0 {
        return (f64::NAN, f64::NAN);
    }
    let normal = Normal::new(0.0, 1.0).expect("standard normal");
    let mut z: Vec<f64> = x.iter().map(|v| (v - mean) / sd).collect();
    z.sort_by(f64::total_cmp);
    let nf = n as f64;
    let d = z
        .iter()
        .enumerate()
        .map(|(i, &v)| {
            let f = normal.cdf(v);
            (f - i as f64 / nf).abs().max(((i + 1) as f64 / nf - f).abs())
        })
        .fold(0.0, f64::max);
    let root = nf.sqrt();
    (d, 1.0 - kolmogorov_cdf((root + 0.12 + 0.11 / root) * d))
}

/// The paired test of `after - before` differences.
pub fn paired(differences: &[f64]) -> PairedTest {
    let n = differences.len();
    let (mean, sd) = mean_sd(differences);
    let df = n as f64 - 1.0;
    let se = sd / (n as f64).sqrt();
    let q = t_quantile(0.975, df);
    let t = mean / se;
    let p_value = StudentsT::new(0.0, 1.0, df).map_or(f64::NAN, |d| 2.0 * (1.0 - d.cdf(t.abs())));
    PairedTest {
        n,
        mean,
        sd,
        ci95_low: mean - q * se,
        ci95_high: mean + q * se,
        t,
        p_value,
        ks_normality_p_value: ks_normality(differences).1,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_abs_diff_eq;

    #[test]
    fn t_quantiles_match_the_tables() {
        assert_abs_diff_eq!(t_quantile(0.975, 4.0), 2.776445, epsilon = 1e-5);
        assert_abs_diff_eq!(t_quantile(0.975, 9.0), 2.262157, epsilon = 1e-5);
        assert_abs_diff_eq!(t_quantile(0.975, 199.0), 1.971957, epsilon = 1e-5);
        assert_abs_diff_eq!(t_quantile(0.95, 30.0), 1.697261, epsilon = 1e-5);
    }

    #[test]
    fn a_textbook_paired_t_test() {
        // Differences 1..5: mean 3, SD 1.5811, t = 4.2426 on 4 df, two-sided p = 0.01324,
        // CI 3 -/+ 2.7764 x 0.70711 = [1.0368, 4.9632].
        let r = paired(&[1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_abs_diff_eq!(r.mean, 3.0, epsilon = 1e-12);
        assert_abs_diff_eq!(r.sd, 1.581139, epsilon = 1e-6);
        assert_abs_diff_eq!(r.t, 4.242641, epsilon = 1e-6);
        assert_abs_diff_eq!(r.p_value, 0.013236, epsilon = 1e-5);
        assert_abs_diff_eq!(r.ci95_low, 1.036757, epsilon = 1e-5);
        assert_abs_diff_eq!(r.ci95_high, 4.963243, epsilon = 1e-5);
    }

    #[test]
    fn the_kolmogorov_distribution_matches_known_values() {
        // P(K <= 1) = 0.7300003, P(K <= 1.3581) = 0.95, P(K <= 0.5) = 0.0360547.
        assert_abs_diff_eq!(kolmogorov_cdf(1.0), 0.7300003, epsilon = 1e-6);
        assert_abs_diff_eq!(kolmogorov_cdf(1.358099), 0.95, epsilon = 1e-5);
        assert_abs_diff_eq!(kolmogorov_cdf(0.5), 0.0360547, epsilon = 1e-6);
        // The two series agree where they meet.
        let x: f64 = 0.2;
        let tail: f64 = (1..=200)
            .map(|k| {
                let k = f64::from(k);
                (if k as i64 % 2 == 1 { 1.0 } else { -1.0 }) * (-2.0 * k * k * x * x).exp()
            })
            .sum();
        assert_abs_diff_eq!(kolmogorov_cdf(0.19999999), 1.0 - 2.0 * tail, epsilon = 1e-6);
        assert!(kolmogorov_cdf(3.0) > 0.999_999);
    }

    #[test]
    fn normal_data_pass_the_normality_check_and_skewed_data_fail_it() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Exp, StandardNormal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let normal: Vec<f64> = (0..200).map(|_| StandardNormal.sample(&mut rng)).collect();
        assert!(ks_normality(&normal).1 > 0.05);
        let exp = Exp::new(1.0).unwrap();
        let skewed: Vec<f64> = (0..200).map(|_| exp.sample(&mut rng)).collect();
        assert!(ks_normality(&skewed).1 < 0.05);
    }
}
