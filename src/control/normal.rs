//! The standard normal's distribution function, density and quantile, shared by the risk
//! bounds' quadrature ([`super::risk`]) and the whole fit's chance ([`super::joint`]).

use std::sync::OnceLock;

use statrs::distribution::{ContinuousCDF, Normal};

/// `Phi^-1(p)` of the standard normal.
pub fn normal_quantile(p: f64) -> f64 {
    standard_normal().inverse_cdf(p)
}

/// `Phi(x)` of the standard normal, as `erfc(-x / sqrt 2) / 2` with the `libm` crate's erfc (a
/// port of musl's; it agrees with glibc's to 1e-13 relative in the tails, and is more accurate
/// than `statrs`'s CDF, which is good to about 1e-10). The risk figures call it 20 times per
/// grid point and root-find step; with it, `recommend/typical` went from 190 to 174 µs.
///
/// Beyond 8.5 standard deviations the answer is 0 or 1 to within 1e-17 (`Phi(-8.5)` is
/// 9.5e-18), and is returned without the erfc: many Gauss-Hermite nodes sit that far out.
pub fn normal_cdf(x: f64) -> f64 {
    if x < -8.5 {
        0.0
    } else if x > 8.5 {
        1.0
    } else {
        0.5 * libm::erfc(-x * std::f64::consts::FRAC_1_SQRT_2)
    }
}

pub(super) fn normal_pdf(x: f64) -> f64 {
    (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt()
}

fn standard_normal() -> &'static Normal {
    static N: OnceLock<Normal> = OnceLock::new();
    N.get_or_init(Normal::standard)
}
