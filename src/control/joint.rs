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
//! whiten the posterior (`x = x_hat + C v`, `v` standard normal); find the modes of the
//! integrand `phi(v) Phi(z(v))` (where the chance comes from: for a low far below the forecast
//! they lie well away from the fit, and there can be more than one, e.g. a large insulin effect
//! or a fast return with a large noise), by searches from the fit and from 2.5 standard
//! deviations either side of it along each axis; and average `Phi(z)` by importance sampling
//! over 768 fixed quasi-random points, a tenth of them from the posterior and the rest split
//! among the nine modes found, each weighted by the whole mixture (so no weight exceeds 10).
//! The points are fixed and each term is smooth in the rate, so the figure is too: no steps of
//! a quadrature's weights.
//!
//! Measured against 100,000-draw Monte Carlo over the posterior on 200 random windows
//! (`tests/engine/joint_spread.rs`): every case with the Monte Carlo chance in [0.001, 0.3]
//! within max(0.002, 10%), the worst at about half that tolerance. Two cheaper methods were
//! measured first and failed it: an exact integral along the line of the mean's steepest
//! change with the other three directions to first order (37 of 105 cases outside; 41 with
//! `z` rather than the mean to first order), and along the line through the mode (34 of 105):
//! the forecast is too curved across any one line.

use std::sync::Arc;

use nalgebra::{Matrix4, Vector4};

use super::normal::{normal_cdf, normal_quantile};
use crate::model::{NestedPosterior, Params, StateEstimate, StepFunction};

/// The forecast under a constant rate with the uncertainty of the whole fit.
#[derive(Debug, Clone, PartialEq)]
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
    /// The nested posterior ([`crate::model::nested_posterior`]): when present, every chance
    /// is taken over it (one normal probability a node) instead of by importance sampling
    /// over the normal `covariance`.
    pub nested: Option<Arc<NestedPosterior>>,
    /// The factor on the nested posterior's variances (`covariance_scale`, doubled by the
    /// surprise); the normal `covariance` carries it already.
    pub temper: f64,
}

/// What the fit gives the whole fit's spread: the posterior covariance of the log-parameters
/// and, when it could be built, the nested posterior.
#[derive(Debug, Clone, PartialEq)]
pub struct WholeFitPosterior {
    /// The covariance of `(ln G_b, ln gamma, ln beta, ln sigma)` at the fit.
    pub covariance: Matrix4<f64>,
    /// The nested posterior, shared (it is read, never changed).
    pub nested: Option<Arc<NestedPosterior>>,
}

/// Which side of a limit a chance is of.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// `P(BG < limit)`.
    Below,
    /// `P(BG > limit)`.
    Above,
}

impl Side {
    fn sign(self) -> f64 {
        match self {
            Side::Below => 1.0,
            Side::Above => -1.0,
        }
    }
}

/// The weight below which a node of the nested posterior is left out of a chance.
const NODE_WEIGHT_FLOOR: f64 = 1e-10;

/// The points of one chance, placed ([`JointOutlook::placed`]): for each, its weight, the mean
/// without insulin, the fall of the mean per unit of the insulin's scale (per U/h of a
/// constant rate), and the standard deviation: fixed (importance sampling), or with the nested
/// posterior `sqrt(v0 + v1 s + v2 s^2)` at scale `s` (its insulin effect uncertain).
#[derive(Debug, Clone, PartialEq)]
pub struct PlacedPoints {
    limit: f64,
    side: Side,
    /// `[weight, mean without insulin, fall per unit scale, sd or v0, v1, v2]`.
    points: Vec<[f64; 6]>,
    /// Whether the standard deviation varies with the scale (then `points[.][3..]` are `v0, v1,
    /// v2`; else `points[.][3]` is the standard deviation).
    varying: bool,
}

impl PlacedPoints {
    /// The chance under the insulin at `scale` (a constant rate: the rate in U/h): a weighted
    /// mean of `Phi` over the points. Below a limit it rises with the scale, above it falls.
    pub fn chance(&self, scale: f64) -> f64 {
        self.chance_at(self.limit, scale)
    }

    /// The chance of the same side of another limit under the insulin at `scale`, from these
    /// points (placed for their own limit: the figures of 70 and 80 mg/dL at one time share
    /// the points placed for 70, measured in `tests/engine/joint_spread.rs`).
    pub fn chance_at(&self, limit: f64, scale: f64) -> f64 {
        let s = self.side.sign();
        let sum: f64 = if self.varying {
            self.points
                .iter()
                .map(|&[w, a, b, v0, v1, v2]| {
                    let sd = (v0 + scale * (v1 + scale * v2)).max(1e-18).sqrt();
                    w * normal_cdf(s * (limit - a + b * scale) / sd)
                })
                .sum()
        } else {
            self.points.iter().map(|&[w, a, b, sd, ..]| w * normal_cdf(s * (limit - a + b * scale) / sd)).sum()
        };
        (sum / self.points.len().max(1) as f64).clamp(0.0, 1.0)
    }

    /// `P(BG < limit)` under a constant rate `u` (points placed below a limit).
    pub fn p_below(&self, u: f64) -> f64 {
        debug_assert_eq!(self.side, Side::Below);
        self.chance(u)
    }

    /// The log of the forecast's density at `y` under the insulin at `scale`: the mixture of
    /// the points' normals (with importance sampling, its weighted estimate), summed in logs so
    /// that a value far in a tail still counts. `calibrate` scores the whole fit's spread by it.
    pub fn log_density_at(&self, y: f64, scale: f64) -> f64 {
        let terms = self.points.iter().map(|&[w, a, b, v0, v1, v2]| {
            let var = if self.varying { (v0 + scale * (v1 + scale * v2)).max(1e-18) } else { (v0 * v0).max(1e-18) };
            let z = y - a + b * scale;
            w.max(1e-300).ln() - 0.5 * (z * z / var + var.ln())
        });
        let terms: Vec<f64> = terms.collect();
        if terms.iter().any(|t| t.is_nan()) {
            return f64::NAN;
        }
        let top = terms.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        if !top.is_finite() {
            return f64::NEG_INFINITY;
        }
        let sum: f64 = terms.iter().map(|t| (t - top).exp()).sum();
        top + (sum / self.points.len() as f64).ln() - 0.5 * (2.0 * std::f64::consts::PI).ln()
    }

    /// Whether another rate's chance needs the points placed again: with importance sampling
    /// the points are placed around one rate's modes; the nested posterior's serve every rate.
    pub fn placed_for_every_rate(&self) -> bool {
        self.varying
    }
}

/// `J = integral over [0, t] of exp(-gamma (t - s)) u(s) ds` of an insulin schedule on hours
/// after the decision, and its derivative in `gamma`: the mean at `t` is
/// `a x + (1 - a)(G_b + d / gamma) - beta J`.
fn insulin_integral(insulin: &StepFunction, gamma: f64, t: f64) -> (f64, f64) {
    // One segment [s, e] at rate u: u (exp(-gamma (t - e)) - exp(-gamma (t - s))) / gamma.
    let segment = |s: f64, e: f64, u: f64| -> (f64, f64) {
        let (p, q) = (t - e, t - s);
        let (ep, eq) = ((-gamma * p).exp(), (-gamma * q).exp());
        let j = (ep - eq) / gamma;
        (u * j, u * ((-p * ep + q * eq) / gamma - j / gamma))
    };
    let (mut j, mut dj) = (0.0, 0.0);
    let mut from = 0.0;
    let mut rate = insulin.value_at(0.0);
    for &(at, next) in insulin.changes.iter().filter(|c| c.0 > 0.0) {
        if at >= t {
            break;
        }
        let (a, b) = segment(from, at, rate);
        (j, dj) = (j + a, dj + b);
        (from, rate) = (at, next);
    }
    let (a, b) = segment(from, t, rate);
    (j + a, dj + b)
}

/// The mean and standard deviation of BG at `t` for known parameters, under rate `u`.
pub fn mean_and_sd(p: &Params, start: &StateEstimate, d: f64, t: f64, u: f64) -> (f64, f64) {
    let oma = -(-p.gamma_per_h * t).exp_m1();
    mean_and_sd_of(p, start, d, t, p.beta_mg_dl_per_u * u * oma / p.gamma_per_h)
}

/// The mean and standard deviation at `t` for known parameters, the insulin's fall of the mean
/// being `fall` (`beta J`).
fn mean_and_sd_of(p: &Params, start: &StateEstimate, d: f64, t: f64, fall: f64) -> (f64, f64) {
    let a = (-p.gamma_per_h * t).exp();
    let mean = a * start.mean_mg_dl + (1.0 - a) * (p.basal_glucose_mg_dl + d / p.gamma_per_h) - fall;
    let var = a * a * start.var_mg2_dl2 + p.sigma_mg_dl * p.sigma_mg_dl * (1.0 - a * a);
    (mean, var.max(0.0).sqrt())
}

/// The gradient in the log-parameters of the mean at `t` under `scale` times an insulin whose
/// integral is `(j, dj)` ([`insulin_integral`]).
fn mean_gradient(p: &Params, start: &StateEstimate, d: f64, t: f64, (j, dj): (f64, f64), scale: f64) -> Vector4<f64> {
    let (g, gamma, beta) = (p.basal_glucose_mg_dl, p.gamma_per_h, p.beta_mg_dl_per_u);
    let a = (-gamma * t).exp();
    let oma = -(-gamma * t).exp_m1();
    // d m / d gamma = t a (G_b + d / gamma - x) - (1 - a) d / gamma^2 - beta dJ/dgamma; times
    // gamma for ln gamma.
    let d_gamma = t * a * (g + d / gamma - start.mean_mg_dl) - oma * d / (gamma * gamma) - beta * scale * dj;
    Vector4::new(oma * g, gamma * d_gamma, -beta * scale * j, 0.0)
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
        self.placed(t, u, limit, Side::Below).chance(u)
    }

    /// `P(BG(t) > limit)` under a constant rate `u`, by the same method.
    pub fn p_above(&self, t: f64, u: f64, limit: f64) -> f64 {
        self.placed(t, u, limit, Side::Above).chance(u)
    }

    /// The chance of `side` of `limit` at `t` under an insulin schedule (on hours after the
    /// decision), by the same method.
    pub fn chance(&self, t: f64, insulin: &StepFunction, limit: f64, side: Side) -> f64 {
        self.place(t, insulin, 1.0, limit, side).chance(1.0)
    }

    /// The points of a chance at `t` under an insulin schedule, placed for `limit` (their
    /// `chance(1.0)` is [`Self::chance`]; `chance_at` gives another limit's).
    pub fn placed_schedule(&self, t: f64, insulin: &StepFunction, limit: f64, side: Side) -> PlacedPoints {
        self.place(t, insulin, 1.0, limit, side)
    }

    /// The points of a chance at `t` under a constant rate, placed for the rate `u` and
    /// `limit` (the mode searches are the costly part): the chance of any other rate is then
    /// one `Phi` a point, and moves with the rate in one direction.
    pub fn placed(&self, t: f64, u: f64, limit: f64, side: Side) -> PlacedPoints {
        self.place(t, &StepFunction::constant(1.0), u, limit, side)
    }

    /// The points of a chance at `t` under `scale` times `insulin`.
    fn place(&self, t: f64, insulin: &StepFunction, scale: f64, limit: f64, side: Side) -> PlacedPoints {
        if let Some(nested) = &self.nested {
            return self.place_nested(nested, t, insulin, limit, side);
        }
        let (x0, c) = (self.log_params(), square_root(&self.covariance_at(t)));
        let (start, d) = (&self.start, self.nutrition_mg_dl_per_h);
        let sign = side.sign();
        // The chance for known parameters is Phi(z(x)), z = sign (limit - mean) / sd; its
        // gradient in the whitened coordinates.
        let z_and_gradient = |x: &Vector4<f64>| -> (f64, Vector4<f64>) {
            let p = params_at(x);
            let integral = insulin_integral(insulin, p.gamma_per_h, t);
            let (m, sd) = mean_and_sd_of(&p, start, d, t, p.beta_mg_dl_per_u * scale * integral.0);
            let sd = sd.max(1e-9);
            let z = sign * (limit - m) / sd;
            let g = -(mean_gradient(&p, start, d, t, integral, scale) * sign + sd_gradient(&p, start, t, sd) * z) / sd;
            (z, c.transpose() * g)
        };
        let g0 = z_and_gradient(&x0).1;
        let at = |x: &Vector4<f64>, weight: f64| {
            let p = params_at(x);
            let a = (-p.gamma_per_h * t).exp();
            let sd = mean_and_sd_of(&p, start, d, t, 0.0).1.max(1e-9);
            let fall = p.beta_mg_dl_per_u * insulin_integral(insulin, p.gamma_per_h, t).0;
            [weight, a * start.mean_mg_dl + (1.0 - a) * (p.basal_glucose_mg_dl + d / p.gamma_per_h), fall, sd, 0.0, 0.0]
        };
        if g0.norm().is_nan() || g0.norm() <= 1e-12 {
            return PlacedPoints { limit, side, points: vec![at(&x0, 1.0)], varying: false };
        }
        // The points go around the modes of the integrand phi(v) Phi(z(v)) in the whitened
        // coordinates v, where the chance comes from, and around the fit. A mode is a fixed
        // point v = lambda(v) grad z(v), lambda the inverse Mills ratio phi(z) / Phi(z), found by
        // an ascent on the log of the integrand (each step must raise it). The integrand can
        // have several: a low reached through a large insulin effect, or through a fast return
        // with a large noise; the search starts from the fit and from a point on each side of
        // it along each whitened axis, and searches that end together share one mode.
        let log_integrand = |v: &Vector4<f64>, z: f64| -0.5 * v.norm_squared() + ln_normal_cdf(z);
        let search = |mut v: Vector4<f64>| {
            let (mut z, mut g) = z_and_gradient(&(x0 + c * v));
            let mut f = log_integrand(&v, z);
            for _ in 0..30 {
                // The ascent direction of the log-integrand, -v + lambda grad z, through the
                // Gauss-Newton curvature I + lambda (z + lambda) g g^T (Sherman-Morrison):
                // the plain fixed-point step overshoots along a steep g.
                let lambda = inverse_mills(z);
                let r = g * lambda - v;
                let k = (lambda * (z + lambda)).max(0.0);
                let step = r - g * (k * g.dot(&r) / (1.0 + k * g.norm_squared()));
                if step.norm() < MODE_TOLERANCE || !f.is_finite() {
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
            v
        };
        // The modes, each with how many searches ended there; `ends[k]`: where search k ended.
        let mut modes: Vec<(Vector4<f64>, usize)> = Vec::new();
        let mut ends = Vec::with_capacity(9);
        for k in 0..9 {
            let mut from = Vector4::zeros();
            if k > 0 {
                from[(k - 1) / 2] = if k % 2 == 0 { MODE_SEARCH_START } else { -MODE_SEARCH_START };
            }
            let end = search(from);
            match modes.iter().position(|(m, _)| (m - end).norm() < MODE_MERGE) {
                Some(i) => {
                    modes[i].1 += 1;
                    ends.push(i);
                }
                None => {
                    ends.push(modes.len());
                    modes.push((end, 1));
                }
            }
        }
        // Importance sampling with fixed quasi-random points: a share of them from the
        // posterior itself, the rest split among the searches, each weighted by the whole
        // mixture (the balance heuristic; no weight above 1 / the posterior's share). Each
        // term is smooth in the rate, and so is their sum.
        let all = points();
        let own = (all.len() as f64 * POSTERIOR_SHARE).round() as usize;
        let per_search = (all.len() - own) / ends.len();
        let total = (own + per_search * ends.len()) as f64;
        let (own_share, search_share) = (own as f64 / total, per_search as f64 / total);
        let mixture: Vec<(Vector4<f64>, f64, f64)> =
            modes.iter().map(|(m, n)| (*m, 0.5 * m.norm_squared(), *n as f64 * search_share)).collect();
        let weight = |x: &Vector4<f64>| {
            1.0 / (own_share
                + mixture.iter().map(|(m, half_sq, share)| share * (m.dot(x) - half_sq).exp()).sum::<f64>())
        };
        let mut placed = Vec::with_capacity(total as usize);
        for q in &all[..own] {
            placed.push(at(&(x0 + c * q), weight(q)));
        }
        for (k, &mode) in ends.iter().enumerate() {
            for q in &all[own + k * per_search..own + (k + 1) * per_search] {
                let x = modes[mode].0 + q;
                placed.push(at(&(x0 + c * x), weight(&x)));
            }
        }
        PlacedPoints { limit, side, points: placed, varying: false }
    }

    /// The nodes of the nested posterior as points: at each, the mean is linear in `(G_b,
    /// beta)` (normal there), so under `s` times `insulin` BG at `t` is normal with mean
    /// `a x + (1 - a)(mu_G + d / gamma) - s J E[beta e^eps]` and variance
    /// `(1 - a)^2 S_GG - 2 s (1 - a) J Cov(G_b, beta e^eps) + s^2 J^2 Var(beta e^eps) + a^2 P +
    /// sigma^2 (1 - a^2)`, `eps ~ N(0, omega^2 (T_eff + t))` the drift of `ln beta`,
    /// independent of the fit (its log-normal moments matched by a normal).
    fn place_nested(
        &self,
        nested: &NestedPosterior,
        t: f64,
        insulin: &StepFunction,
        limit: f64,
        side: Side,
    ) -> PlacedPoints {
        // Nodes of no weight at this temper (below 1e-10 each, so under 1e-7 in all) are left
        // out: they cannot move a figure, and most of a chance's cost is in its points.
        let weights = nested.weights(self.temper);
        let kept = || nested.nodes.iter().zip(weights.iter().copied()).filter(|n| n.1 >= NODE_WEIGHT_FLOOR);
        let count = kept().count() as f64;
        let drift = self.omega2 * (self.effective_age_h + t);
        let (e1, e2) = ((0.5 * drift).exp(), drift.exp());
        let (x, p0, d) = (self.start.mean_mg_dl, self.start.var_mg2_dl2, self.nutrition_mg_dl_per_h);
        // The nodes come in runs of one gamma: its terms are computed once a run.
        let mut last: Option<(f64, [f64; 3])> = None;
        let points = kept()
            .map(|(node, w)| {
                let g = node.gamma_per_h;
                let [a, oma, j] = match last {
                    Some((at, terms)) if at.to_bits() == g.to_bits() => terms,
                    _ => {
                        let terms = [(-g * t).exp(), -(-g * t).exp_m1(), insulin_integral(insulin, g, t).0];
                        last = Some((g, terms));
                        terms
                    }
                };
                let [mg, mb] = node.mean;
                let c = node.covariance.map(|row| row.map(|v| v * self.temper));
                let var_b = (c[1][1] + mb * mb) * e2 * e2 - mb * mb * e2;
                let cov_gb = c[0][1] * e1;
                let s2 = node.sigma_mg_dl * node.sigma_mg_dl;
                let v0 = oma * oma * c[0][0] + a * a * p0 + s2 * (1.0 - a * a);
                [
                    w * count,
                    a * x + oma * (mg + d / g),
                    mb * e1 * j,
                    v0,
                    -2.0 * oma * j * cov_gb,
                    j * j * var_b.max(0.0),
                ]
            })
            .collect();
        PlacedPoints { limit, side, points, varying: true }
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
            .map(|k| Vector4::from_fn(|i, _| normal_quantile(radical_inverse(k, [2, 3, 5, 7][i]))))
            .collect()
    })
}

/// How many points: a measured choice (`tests/engine/joint_spread.rs`, the worst error as a
/// share of its tolerance, with the searches from nine starts and a tenth of the points from
/// the posterior): 256 points left 3 of 105 cases outside (worst 1.50), 384 none at 0.79, 512
/// none at 0.78, 768 none at 0.47, 1,024 none at 0.48. With one search from the fit alone, even
/// 2 x 2,048 points reached only 0.52, and 512 left two cases under-stated: a low that comes
/// through a large insulin effect when the search went the way of a large noise.
const POINT_COUNT: usize = 768;

/// The share of the points drawn from the posterior itself (the rest go to the modes): 0.2
/// left 1 of 105 cases outside at 512 points, 0.1 none (0.78), 0.05 none (0.69).
const POSTERIOR_SHARE: f64 = 0.1;

/// A mode search stops when its next step is shorter than this (in standard deviations): the
/// importance sampling needs the modes' neighbourhoods, not their digits.
const MODE_TOLERANCE: f64 = 1e-3;

/// Searches that end closer than this (in standard deviations) share one mode.
const MODE_MERGE: f64 = 1e-2;

/// The mode searches start at the fit and this far (in standard deviations) on each side of it
/// along each whitened axis.
const MODE_SEARCH_START: f64 = 2.5;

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
            nested: None,
            temper: 1.0,
        }
    }

    #[test]
    fn without_uncertainty_the_chance_is_the_normal_forecasts() {
        let o = outlook(Matrix4::zeros());
        let (m, sd) = mean_and_sd(&o.params, &o.start, 40.0, 2.0, 5.0);
        assert!((o.p_below(2.0, 5.0, 90.0) - normal_cdf((90.0 - m) / sd)).abs() < 1e-9);
    }

    /// An outlook whose ln G_b and ln beta correlate (0.92), as in a fit.
    fn correlated() -> JointOutlook {
        let mut cov = Matrix4::from_diagonal(&Vector4::new(0.04, 0.09, 0.09, 0.04));
        cov[(0, 2)] = 0.055;
        cov[(2, 0)] = 0.055;
        outlook(cov)
    }

    #[test]
    fn placed_points_give_the_chance_of_their_own_rate_and_rise_with_the_rate() {
        let o = correlated();
        let placed = o.placed(2.0, 6.0, 80.0, Side::Below);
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
    fn a_schedules_integral_and_its_slope_agree_with_a_constant_rate_and_with_differences() {
        let (gamma, t) = (0.6, 2.0);
        let (j, _) = insulin_integral(&StepFunction::constant(3.0), gamma, t);
        assert!((j - 3.0 * -(-gamma * t).exp_m1() / gamma).abs() < 1e-12);
        let held = StepFunction { initial: 0.0, changes: vec![(0.5, 4.0), (1.5, 2.0), (3.0, 9.0)] };
        // Against a fine midpoint sum.
        let n = 200_000;
        let sum: f64 = (0..n)
            .map(|k| {
                let s = (k as f64 + 0.5) * t / n as f64;
                (-gamma * (t - s)).exp() * held.value_at(s) * t / n as f64
            })
            .sum();
        let (j, dj) = insulin_integral(&held, gamma, t);
        assert!((j - sum).abs() < 1e-6, "{j} vs {sum}");
        let up = insulin_integral(&held, gamma + 1e-6, t).0;
        let down = insulin_integral(&held, gamma - 1e-6, t).0;
        assert!((dj - (up - down) / 2e-6).abs() < 1e-6, "{dj}");
    }

    #[test]
    fn the_chance_above_a_limit_is_the_complement_of_below_and_a_schedule_matches_its_rate() {
        let o = correlated();
        let (below, above) = (o.p_below(2.0, 3.0, 130.0), o.p_above(2.0, 3.0, 130.0));
        assert!((below + above - 1.0).abs() < 0.01, "{below} + {above}");
        let as_schedule = o.chance(2.0, &StepFunction::constant(3.0), 100.0, Side::Below);
        assert!((as_schedule - o.p_below(2.0, 3.0, 100.0)).abs() < 1e-12);
        // An hour's hold before the same rate gives less insulin, so a smaller chance of a low.
        let held = StepFunction { initial: 0.0, changes: vec![(1.0, 3.0)] };
        assert!(o.chance(2.0, &held, 100.0, Side::Below) < as_schedule);
    }

    #[test]
    fn the_gradient_of_the_mean_agrees_with_differences() {
        let o = outlook(Matrix4::zeros());
        let x = o.log_params();
        let integral = insulin_integral(&StepFunction::constant(1.0), o.params.gamma_per_h, 1.5);
        let g = mean_gradient(&o.params, &o.start, 40.0, 1.5, integral, 4.0);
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
