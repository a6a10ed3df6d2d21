//! The forecast's spread from the whole fit (`risk-aware.md` Revision 3, R8): the chance that
//! BG is below a limit at a time under a constant rate, averaged over the joint posterior of the
//! four log-parameters `(ln G_b, ln gamma, ln beta, ln sigma)` rather than over `ln beta` alone.
//!
//! The posterior is a normal in the log-parameters: its covariance is the inverse of the
//! observed information (the negative log-likelihood's Hessian at the fit, plus the prior's
//! precision with a prior; [`crate::model::posterior_covariance`]), and the drift `omega` adds
//! `omega^2 (T_eff + t)` to the variance of `ln beta` at `t`, as in [`super::Outlook`].
//!
//! For known parameters the forecast is normal: mean `m = a x + (1 - a)(G_b + (d - beta u) /
//! gamma)`, `a = exp(-gamma t)`, variance `a^2 P + sigma^2 (1 - a^2)`. Over the posterior the
//! chance is a four-dimensional integral of `Phi(z)`, `z = (L - m) / sd`. The method here:
//! whiten the posterior (`x = x_hat + C v`, `v` standard normal); find the mode `v*` of the
//! integrand `phi(v) Phi(z(v))` (where the chance comes from: for a low far below the forecast
//! it lies well away from the fit); and average `Phi(z)` by importance sampling over 2 x 2,048
//! fixed quasi-random points, half around the fit and half around `v*` (a defensive mixture,
//! so that no weight exceeds 2). The points are fixed and each term is smooth in the rate, so
//! the figure is too: no steps of a quadrature's weights.
//!
//! Measured against 100,000-draw Monte Carlo over the posterior on 200 random windows
//! (`tests/engine/joint_spread.rs`): every case with the Monte Carlo chance in [0.001, 0.3]
//! within max(0.002, 10%), the worst at about half that tolerance. Two cheaper methods were
//! measured first and failed it: an exact integral along the line of the mean's steepest
//! change with the other three directions to first order (37 of 105 cases outside; 41 with
//! `z` rather than the mean to first order), and along the line through the mode (34 of 105):
//! the forecast is too curved across any one line.

use nalgebra::{Matrix4, Vector4};

use super::risk::normal_cdf;
use crate::model::{Params, StateEstimate};

/// The forecast under a constant rate with the uncertainty of the whole fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointOutlook {
    /// The fitted parameters (the posterior's mode).
    pub params: Params,
    /// The state estimate at the decision time.
    pub start: StateEstimate,
    /// Nutrition now (mg/dL/h), held.
    pub nutrition_mg_dl_per_h: f64,
    /// The posterior covariance of `(ln G_b, ln gamma, ln beta, ln sigma)` at the fit.
    pub covariance: Matrix4<f64>,
    /// `omega^2` (per hour): the drift of `ln beta`.
    pub omega2: f64,
    /// `T_eff` (h): how old the fit's information about `beta` is, on average.
    pub effective_age_h: f64,
}

/// The points of one chance, placed ([`JointOutlook::placed`]): for each, its weight, the mean
/// without insulin, the fall of the mean per U/h held, and the standard deviation.
#[derive(Debug, Clone, PartialEq)]
pub struct PlacedPoints {
    limit: f64,
    points: Vec<(f64, f64, f64, f64)>,
}

impl PlacedPoints {
    /// `P(BG < limit)` under a constant rate `u`: a weighted mean of `Phi` over the points.
    pub fn p_below(&self, u: f64) -> f64 {
        let sum: f64 = self.points.iter().map(|&(w, a, b, sd)| w * normal_cdf((self.limit - a + b * u) / sd)).sum();
        (sum / self.points.len() as f64).clamp(0.0, 1.0)
    }
}

/// The mean and standard deviation of BG at `t` for known parameters, under rate `u`.
pub fn mean_and_sd(p: &Params, start: &StateEstimate, d: f64, t: f64, u: f64) -> (f64, f64) {
    let a = (-p.gamma_per_h * t).exp();
    let eq = p.basal_glucose_mg_dl + (d - p.beta_mg_dl_per_u * u) / p.gamma_per_h;
    let mean = a * start.mean_mg_dl + (1.0 - a) * eq;
    let var = a * a * start.var_mg2_dl2 + p.sigma_mg_dl * p.sigma_mg_dl * (1.0 - a * a);
    (mean, var.max(0.0).sqrt())
}

/// The gradient of the mean at `t` in the log-parameters.
fn mean_gradient(p: &Params, start: &StateEstimate, d: f64, t: f64, u: f64) -> Vector4<f64> {
    let (g, gamma, beta) = (p.basal_glucose_mg_dl, p.gamma_per_h, p.beta_mg_dl_per_u);
    let a = (-gamma * t).exp();
    let oma = -(-gamma * t).exp_m1();
    let drive = (d - beta * u) / gamma;
    // d m / d gamma = -t a x + t a (G_b + drive) - (1 - a) drive / gamma; times gamma for ln gamma.
    let d_gamma = t * a * (g + drive - start.mean_mg_dl) - oma * drive / gamma;
    Vector4::new(oma * g, gamma * d_gamma, -oma * beta * u / gamma, 0.0)
}

/// The gradient of the standard deviation at `t` (known parameters) in the log-parameters:
/// `sd^2 = a^2 P + sigma^2 (1 - a^2)`, `a = exp(-gamma t)`.
fn sd_gradient(p: &Params, start: &StateEstimate, t: f64, sd: f64) -> Vector4<f64> {
    let a = (-p.gamma_per_h * t).exp();
    let s2 = p.sigma_mg_dl * p.sigma_mg_dl;
    let d_gamma = -p.gamma_per_h * t * a * a * (start.var_mg2_dl2 - s2) / sd;
    Vector4::new(0.0, d_gamma, 0.0, s2 * (1.0 - a * a) / sd)
}

fn params_at(x: &Vector4<f64>) -> Params {
    Params {
        basal_glucose_mg_dl: x[0].exp(),
        gamma_per_h: x[1].exp(),
        beta_mg_dl_per_u: x[2].exp(),
        sigma_mg_dl: x[3].exp(),
    }
}

/// A square root `C` of a covariance (`C C^T = S`): its Cholesky factor, or, when it is not
/// positive definite by rounding, the eigen-decomposition with negative eigenvalues as zero.
fn square_root(s: &Matrix4<f64>) -> Matrix4<f64> {
    if let Some(c) = s.cholesky() {
        return c.l();
    }
    let eig = s.symmetric_eigen();
    let mut root = eig.eigenvectors;
    for (j, &l) in eig.eigenvalues.iter().enumerate() {
        let f = l.max(0.0).sqrt();
        root.column_mut(j).scale_mut(f);
    }
    root
}

impl JointOutlook {
    /// The fit's log-parameters.
    pub fn log_params(&self) -> Vector4<f64> {
        let p = &self.params;
        Vector4::new(p.basal_glucose_mg_dl.ln(), p.gamma_per_h.ln(), p.beta_mg_dl_per_u.ln(), p.sigma_mg_dl.ln())
    }

    /// The posterior covariance at `t` hours after the decision: with the drift of `ln beta`.
    pub fn covariance_at(&self, t: f64) -> Matrix4<f64> {
        let mut s = self.covariance;
        s[(2, 2)] += self.omega2 * (self.effective_age_h + t);
        s
    }

    /// `P(BG(t) < limit)` under a constant rate `u` held from the decision, over the whole
    /// posterior (the method of the module's docs).
    pub fn p_below(&self, t: f64, u: f64, limit: f64) -> f64 {
        self.placed(t, u, limit).p_below(u)
    }

    /// The points of [`Self::p_below`] at `t`, placed for the rate `u` and `limit` (the mode
    /// search is the costly part): the chance of any other rate is then one `Phi` a point, and
    /// rises with the rate.
    pub fn placed(&self, t: f64, u: f64, limit: f64) -> PlacedPoints {
        let (x0, c) = (self.log_params(), square_root(&self.covariance_at(t)));
        let (start, d) = (&self.start, self.nutrition_mg_dl_per_h);
        // The chance for known parameters is Phi(z(x)), z = (limit - mean) / sd; its gradient
        // in the whitened coordinates.
        let z_and_gradient = |x: &Vector4<f64>| -> (f64, Vector4<f64>) {
            let p = params_at(x);
            let (m, sd) = mean_and_sd(&p, start, d, t, u);
            let sd = sd.max(1e-9);
            let z = (limit - m) / sd;
            let g = -(mean_gradient(&p, start, d, t, u) + sd_gradient(&p, start, t, sd) * z) / sd;
            (z, c.transpose() * g)
        };
        let (z0, g0) = z_and_gradient(&x0);
        let at = |x: &Vector4<f64>, weight: f64| {
            let p = params_at(x);
            let a = (-p.gamma_per_h * t).exp();
            let sd = mean_and_sd(&p, start, d, t, 0.0).1.max(1e-9);
            let fall = (1.0 - a) * p.beta_mg_dl_per_u / p.gamma_per_h;
            (weight, a * start.mean_mg_dl + (1.0 - a) * (p.basal_glucose_mg_dl + d / p.gamma_per_h), fall, sd)
        };
        if g0.norm().is_nan() || g0.norm() <= 1e-12 {
            return PlacedPoints { limit, points: vec![at(&x0, 1.0)] };
        }
        // Half of the points go around the mode of the integrand phi(v) Phi(z(v)) in the
        // whitened coordinates v, where the chance comes from: the fixed point v = lambda(v)
        // grad z(v), lambda the inverse Mills ratio phi(z) / Phi(z), by a backtracking search
        // on the log of the integrand (each step must raise it).
        // The log of the integrand.
        let log_integrand = |v: &Vector4<f64>, z: f64| -0.5 * v.norm_squared() + ln_normal_cdf(z);
        let mut v = Vector4::zeros();
        let (mut z, mut g) = (z0, g0);
        let mut f = log_integrand(&v, z);
        for _ in 0..60 {
            let step = g * inverse_mills(z) - v;
            if step.norm() < 1e-7 {
                break;
            }
            let mut alpha = 1.0;
            let mut moved = false;
            while alpha > 1e-3 {
                let candidate = v + step * alpha;
                if candidate.norm() <= 8.0 {
                    let (cz, cg) = z_and_gradient(&(x0 + c * candidate));
                    let cf = log_integrand(&candidate, cz);
                    if cf > f {
                        (v, z, g, f, moved) = (candidate, cz, cg, cf, true);
                        break;
                    }
                }
                alpha *= 0.5;
            }
            if !moved {
                break;
            }
        }
        // Importance sampling with fixed quasi-random points, half of them around the fit and
        // half around the mode (a defensive mixture: no weight above 2): each term is smooth
        // in the rate, and so is their sum.
        let shift_sq = v.norm_squared();
        let weight = |x: &Vector4<f64>| 2.0 / (1.0 + (v.dot(x) - 0.5 * shift_sq).exp());
        let placed = points().iter().flat_map(|q| [*q, v + q]).map(|x| at(&(x0 + c * x), weight(&x))).collect();
        PlacedPoints { limit, points: placed }
    }

    /// The same chance by Monte Carlo over the whole posterior: `n` draws of the four
    /// log-parameters, the forecast's noise integrated exactly for each (`Phi`), from the
    /// standard normals `draws` gives (four per draw). The reference [`Self::p_below`] is
    /// held to.
    pub fn p_below_monte_carlo(
        &self,
        t: f64,
        u: f64,
        limit: f64,
        mut draws: impl FnMut() -> [f64; 4],
        n: usize,
    ) -> f64 {
        let (x0, c) = (self.log_params(), square_root(&self.covariance_at(t)));
        let mut sum = 0.0;
        for _ in 0..n {
            let z = Vector4::from(draws());
            let p = params_at(&(x0 + c * z));
            let (m, sd) = mean_and_sd(&p, &self.start, self.nutrition_mg_dl_per_h, t, u);
            sum += normal_cdf((limit - m) / sd.max(1e-9));
        }
        sum / n as f64
    }
}

/// The fixed standard-normal points of the importance sampling: a Halton sequence in bases
/// 2, 3, 5 and 7 (skipping its first point, the centre), through the normal quantile.
fn points() -> &'static [Vector4<f64>] {
    static POINTS: std::sync::OnceLock<Vec<Vector4<f64>>> = std::sync::OnceLock::new();
    POINTS.get_or_init(|| {
        let radical_inverse = |mut k: usize, base: usize| {
            let (mut x, mut f) = (0.0, 1.0 / base as f64);
            while k > 0 {
                x += f * (k % base) as f64;
                k /= base;
                f /= base as f64;
            }
            x
        };
        (1..=POINT_COUNT)
            .map(|k| Vector4::from_fn(|i, _| super::risk::normal_quantile(radical_inverse(k, [2, 3, 5, 7][i]))))
            .collect()
    })
}

/// How many points: a measured choice (`tests/engine/joint_spread.rs`, the worst error as a
/// share of its tolerance): 512 points left 2 of 105 cases outside (worst 1.37, both
/// under-stated), 1,024 none but at 0.98, 2,048 none at 0.52.
const POINT_COUNT: usize = 2048;

/// `ln Phi(z)`, also far in the lower tail.
fn ln_normal_cdf(z: f64) -> f64 {
    let p = normal_cdf(z);
    if p > 1e-300 { p.ln() } else { -0.5 * z * z - (-z).ln() - 0.5 * (2.0 * std::f64::consts::PI).ln() }
}

/// `phi(z) / Phi(z)`, also far in the lower tail (where it is about `-z`).
fn inverse_mills(z: f64) -> f64 {
    if z < -30.0 {
        return -z;
    }
    let phi = (-0.5 * z * z).exp() / (2.0 * std::f64::consts::PI).sqrt();
    let cdf = normal_cdf(z);
    if cdf > 1e-300 { phi / cdf } else { -z }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn outlook(covariance: Matrix4<f64>) -> JointOutlook {
        JointOutlook {
            params: Params { basal_glucose_mg_dl: 140.0, gamma_per_h: 0.4, sigma_mg_dl: 15.0, beta_mg_dl_per_u: 12.0 },
            start: StateEstimate { mean_mg_dl: 130.0, var_mg2_dl2: 25.0 },
            nutrition_mg_dl_per_h: 40.0,
            covariance,
            omega2: 0.0,
            effective_age_h: 0.0,
        }
    }

    #[test]
    fn without_uncertainty_the_chance_is_the_normal_forecasts() {
        let o = outlook(Matrix4::zeros());
        let (m, sd) = mean_and_sd(&o.params, &o.start, 40.0, 2.0, 5.0);
        assert!((o.p_below(2.0, 5.0, 90.0) - normal_cdf((90.0 - m) / sd)).abs() < 1e-9);
    }

    #[test]
    fn placed_points_give_the_chance_of_their_own_rate_and_rise_with_the_rate() {
        let mut cov = Matrix4::from_diagonal(&Vector4::new(0.04, 0.09, 0.09, 0.04));
        cov[(0, 2)] = 0.055;
        cov[(2, 0)] = 0.055;
        let o = outlook(cov);
        let placed = o.placed(2.0, 6.0, 80.0);
        assert!((placed.p_below(6.0) - o.p_below(2.0, 6.0, 80.0)).abs() < 1e-15);
        let mut last = 0.0;
        for k in 0..=200 {
            let p = placed.p_below(0.1 * k as f64);
            assert!(p >= last, "rate {}: {p} after {last}", 0.1 * k as f64);
            last = p;
        }
        assert!(last > 0.5, "{last}");
    }

    #[test]
    fn the_gradient_of_the_mean_agrees_with_differences() {
        let o = outlook(Matrix4::zeros());
        let x = o.log_params();
        let g = mean_gradient(&o.params, &o.start, 40.0, 1.5, 4.0);
        for i in 0..4 {
            let mut e = Vector4::zeros();
            e[i] = 1e-6;
            let up = mean_and_sd(&params_at(&(x + e)), &o.start, 40.0, 1.5, 4.0).0;
            let down = mean_and_sd(&params_at(&(x - e)), &o.start, 40.0, 1.5, 4.0).0;
            assert!(
                (g[i] - (up - down) / 2e-6).abs() < 1e-4 * (1.0 + g[i].abs()),
                "{i}: {} vs {}",
                g[i],
                (up - down) / 2e-6
            );
        }
    }

    #[test]
    fn the_gradient_of_the_sd_agrees_with_differences() {
        let o = outlook(Matrix4::zeros());
        let x = o.log_params();
        let sd = mean_and_sd(&o.params, &o.start, 40.0, 1.5, 4.0).1;
        let g = sd_gradient(&o.params, &o.start, 1.5, sd);
        for i in 0..4 {
            let mut e = Vector4::zeros();
            e[i] = 1e-6;
            let up = mean_and_sd(&params_at(&(x + e)), &o.start, 40.0, 1.5, 4.0).1;
            let down = mean_and_sd(&params_at(&(x - e)), &o.start, 40.0, 1.5, 4.0).1;
            assert!((g[i] - (up - down) / 2e-6).abs() < 1e-4 * (1.0 + g[i].abs()), "{i}");
        }
    }
}
