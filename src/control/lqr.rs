//! The scalar discrete-time LQR over one hold interval.

use serde::Serialize;

use crate::model::Params;

/// Stage-cost weights `q dx^2 + r du^2`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LqrWeights {
    /// Weight on the glucose deviation, per (mg/dL)^2.
    pub q: f64,
    /// Weight on the insulin deviation, per (U/h)^2.
    pub r: f64,
}

impl Default for LqrWeights {
    /// `q = 1, r = 100`: by Bryson's rule, 40 mg/dL of glucose error weighs as much as 4 U/h of
    /// insulin change (1/40^2 : 1/4^2 = 1 : 100).
    fn default() -> Self {
        Self { q: 1.0, r: 100.0 }
    }
}

/// `dx' = a dx + b du` over one hold interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DiscreteSystem {
    /// `a = exp(-gamma h)`.
    pub a: f64,
    /// `b = -beta (1 - a) / gamma` (mg/dL per U/h).
    pub b: f64,
}

/// The exact discretisation of the MSG mean over a hold of `hold_h` hours.
pub fn discretize(p: &Params, hold_h: f64) -> DiscreteSystem {
    let one_minus_a = -(-p.gamma_per_h * hold_h).exp_m1();
    DiscreteSystem { a: 1.0 - one_minus_a, b: -p.beta_mg_dl_per_u * one_minus_a / p.gamma_per_h }
}

/// The constant insulin rate (U/h) that makes `target_mg_dl` the equilibrium under nutrition
/// `d_mg_dl_per_h`: `u_r = (d - gamma (x_r - G_b)) / beta`. May be negative.
pub fn steady_state_rate(p: &Params, d_mg_dl_per_h: f64, target_mg_dl: f64) -> f64 {
    (d_mg_dl_per_h - p.gamma_per_h * (target_mg_dl - p.basal_glucose_mg_dl)) / p.beta_mg_dl_per_u
}

/// The Riccati solution `P` and the feedback gain `K`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gain {
    /// Positive root of `b^2 P^2 + (r (1 - a^2) - q b^2) P - q r = 0`.
    pub p: f64,
    /// `K = a b P / (r + b^2 P)` ((U/h) per mg/dL; negative, as insulin lowers glucose).
    pub k: f64,
}

/// Solves the scalar discrete algebraic Riccati equation in closed form.
///
/// The positive root is taken in the form that avoids cancellation: with
/// `c = r (1 - a^2) - q b^2` and `s = sqrt(c^2 + 4 b^2 q r)`, `P = 2 q r / (c + s)` when
/// `c >= 0`, else `(s - c) / (2 b^2)`.
pub fn riccati_gain(sys: DiscreteSystem, w: LqrWeights) -> Gain {
    let DiscreteSystem { a, b } = sys;
    let (q, r) = (w.q, w.r);
    let b2 = b * b;
    let c = r * (1.0 - a * a) - q * b2;
    let s = (c * c + 4.0 * b2 * q * r).sqrt();
    let p = if c >= 0.0 { 2.0 * q * r / (c + s) } else { (s - c) / (2.0 * b2) };
    Gain { p, k: a * b * p / (r + b2 * p) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn worked() -> Params {
        Params { basal_glucose_mg_dl: 120.0, gamma_per_h: 0.5, sigma_mg_dl: 20.0, beta_mg_dl_per_u: 5.0 }
    }

    #[test]
    fn the_worked_numbers_of_the_spec_are_reproduced() {
        let p = worked();
        assert_relative_eq!(steady_state_rate(&p, 60.0, 180.0), 6.0, epsilon = 1e-12);
        let sys = discretize(&p, 1.0);
        assert_relative_eq!(sys.a, 0.60653, epsilon = 1e-4);
        assert_relative_eq!(sys.b, -3.93469, epsilon = 1e-4);
        let g = riccati_gain(sys, LqrWeights::default());
        assert_relative_eq!(g.p, 1.43095, epsilon = 1e-4);
        assert_relative_eq!(g.k, -0.0279563, epsilon = 1e-4);
        let u = 6.0 - g.k * (220.0 - 180.0);
        assert_relative_eq!(u, 7.118, epsilon = 1e-3);
    }

    #[test]
    fn p_solves_the_riccati_equation_in_both_branches() {
        for (a, b, q, r) in [(0.6, -3.9, 1.0, 100.0), (0.01, -40.0, 1.0, 0.01), (0.999, -0.01, 5.0, 1e4)] {
            let g = riccati_gain(DiscreteSystem { a, b }, LqrWeights { q, r });
            let residual = b * b * g.p * g.p + (r * (1.0 - a * a) - q * b * b) * g.p - q * r;
            assert!(g.p > 0.0);
            assert_relative_eq!(residual, 0.0, epsilon = 1e-9 * (q * r).max(1.0));
            // The DARE fixed point: P = q + a^2 P - (a b P)^2 / (r + b^2 P).
            let fixed = q + a * a * g.p - (a * b * g.p).powi(2) / (r + b * b * g.p);
            assert_relative_eq!(fixed, g.p, max_relative = 1e-9);
        }
    }
}
