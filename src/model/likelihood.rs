//! The exact transition of the MSG model and its O(K) negative log-likelihood.
//!
//! Over a span of length `h` with constant inputs `d` (mg/dL/h) and `i` (U/h):
//!
//! ```text
//! a     = exp(-gamma h)
//! G_eq  = G_b + (d - beta i) / gamma
//! mean' = G_eq + a (mean - G_eq)
//! var'  = a^2 var + sigma^2 (1 - a^2)
//! ```
//!
//! Conditioning on the first measurement, the process is Markov, so the likelihood of
//! `y_1..y_K` is the product of the one-step-ahead Gaussians obtained by propagating each `y_j`
//! (variance 0) through the grid to `t_{j+1}`.

use super::{EventGrid, Params};

/// One exact step of the MSG model: `(mean, var)` at the end of a span of `h` hours with
/// constant nutrition `d_mg_dl_per_h` and insulin `i_u_per_h`.
///
/// # Examples
///
/// ```
/// use glycemic_cds::model::{step, Params};
/// let p = Params { basal_glucose_mg_dl: 120.0, gamma_per_h: 0.5, sigma_mg_dl: 20.0, beta_mg_dl_per_u: 5.0 };
/// let (mean, var) = step(&p, 200.0, 0.0, 20.0, 2.0, 1.0);
/// assert!((mean - 176.392).abs() < 1e-3 && (var - 252.848).abs() < 1e-3);
/// ```
pub fn step(p: &Params, mean_mg_dl: f64, var_mg2_dl2: f64, d_mg_dl_per_h: f64, i_u_per_h: f64, h: f64) -> (f64, f64) {
    let a = (-p.gamma_per_h * h).exp();
    let g_eq = p.equilibrium_mg_dl(d_mg_dl_per_h, i_u_per_h);
    let mean = g_eq + a * (mean_mg_dl - g_eq);
    let var = a * a * var_mg2_dl2 + p.sigma_mg_dl * p.sigma_mg_dl * (1.0 - a * a);
    (mean, var)
}

/// Negative log-likelihood of the grid's glucose series under `p`, conditioned on the first
/// measurement: the sum over intervals of `0.5 (ln(2 pi v) + (y_{j+1} - mu)^2 / v)`.
///
/// This is the direct algorithm of the spec: it steps [`step`] segment by segment. The fit uses
/// an algebraically equal profiled form; tests check the two agree and that both equal a dense
/// multivariate-normal likelihood.
pub fn neg_log_likelihood(grid: &EventGrid, p: &Params) -> f64 {
    let ln_2pi = (2.0 * std::f64::consts::PI).ln();
    grid.intervals
        .iter()
        .map(|interval| {
            let (mu, v) = grid
                .interval_segments(interval)
                .iter()
                .fold((interval.from_mg_dl, 0.0), |(m, v), s| step(p, m, v, s.d_mg_dl_per_h, s.i_u_per_h, s.h));
            let r = interval.to_mg_dl - mu;
            0.5 * (ln_2pi + v.ln() + r * r / v)
        })
        .sum()
}

/// The last glucose value's one-step innovation in standard deviations: measured minus the
/// forecast from the value before it, over the forecast's standard deviation. `None` with
/// fewer than two values.
pub fn last_innovation_z(grid: &EventGrid, p: &Params) -> Option<f64> {
    let interval = grid.intervals.last()?;
    let (mu, v) = grid
        .interval_segments(interval)
        .iter()
        .fold((interval.from_mg_dl, 0.0), |(m, v), s| step(p, m, v, s.d_mg_dl_per_h, s.i_u_per_h, s.h));
    (v > 0.0).then(|| (interval.to_mg_dl - mu) / v.sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn worked() -> Params {
        Params { basal_glucose_mg_dl: 120.0, gamma_per_h: 0.5, sigma_mg_dl: 20.0, beta_mg_dl_per_u: 5.0 }
    }

    #[test]
    fn one_step_from_200_matches_the_worked_numbers() {
        let (mean, var) = step(&worked(), 200.0, 0.0, 20.0, 2.0, 1.0);
        assert_relative_eq!(mean, 176.392, epsilon = 1e-3);
        assert_relative_eq!(var, 252.848, epsilon = 1e-3);
        // Hand computation to full precision: a = e^-0.5, G_eq = 120 + (20 - 10)/0.5 = 140.
        let a = (-0.5f64).exp();
        assert_relative_eq!(mean, 140.0 + a * 60.0, epsilon = 1e-12);
        assert_relative_eq!(var, 400.0 * (1.0 - a * a), epsilon = 1e-12);
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig {
            cases: 2000, rng_seed: proptest::test_runner::RngSeed::Fixed(3), ..Default::default()
        })]
        #[test]
        fn splitting_a_step_in_two_gives_the_same_mean_and_variance(
            basal in 40.0..400.0f64, gamma in 0.01..5.0f64, sigma in 1.0..150.0f64, beta in 0.5..200.0f64,
            mean in 10.0..1500.0f64, var in 0.0..1e4f64, d in 0.0..400.0f64, i in 0.0..100.0f64,
            h in 1e-3..48.0f64, split in 0.0..1.0f64,
        ) {
            let p = Params { basal_glucose_mg_dl: basal, gamma_per_h: gamma, sigma_mg_dl: sigma, beta_mg_dl_per_u: beta };
            let (m1, v1) = step(&p, mean, var, d, i, h);
            let (ma, va) = step(&p, mean, var, d, i, split * h);
            let (m2, v2) = step(&p, ma, va, d, i, (1.0 - split) * h);
            let scale = mean.abs() + p.equilibrium_mg_dl(d, i).abs();
            proptest::prop_assert!((m1 - m2).abs() <= 1e-10 * scale, "mean {} vs {}", m1, m2);
            proptest::prop_assert!((v1 - v2).abs() <= 1e-10 * (var + sigma * sigma), "var {} vs {}", v1, v2);
        }
    }

    #[test]
    fn a_long_step_forgets_the_start() {
        let (mean, var) = step(&worked(), 400.0, 900.0, 60.0, 0.0, 200.0);
        assert_relative_eq!(mean, 240.0, epsilon = 1e-9);
        assert_relative_eq!(var, 400.0, epsilon = 1e-9);
    }
}
