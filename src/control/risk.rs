//! The risk-bounded LQG (`spec/risk-aware.md`): the paper's LQG aimed at the middle of the
//! target range, then held inside bounds that limit the chance of hypoglycaemia given what the
//! fit does not know about insulin sensitivity, and a next check chosen from the forecast.
//!
//! Under a constant rate `u` held for `t` hours from the estimate `x_hat` (variance `P0`), with
//! `a = exp(-gamma t)`:
//!
//! ```text
//! mean(t, u) = m0(t) - k(t) u,   m0 = a x_hat + (1 - a)(G_b + d / gamma),   k = beta (1 - a) / gamma
//! var(t)     = a^2 P0 + sigma^2 (1 - a^2)
//! ln beta_true ~ N(ln beta_hat, e(t)^2),   e(t)^2 = se^2 + omega^2 (T_eff + t)
//! ```
//!
//! The bounds on that forecast ([`Outlook`]), as revised (`risk-aware.md` "Revision 2"):
//!
//! - `u_max` (R1): the largest rate with `P_GH(BG(t) < L) <= alpha` at every 15-minute grid
//!   time up to the hold plus the late margin, where `P_GH` is the forecast averaged over
//!   `ln beta` by 20-node Gauss-Hermite quadrature, the very figure the recommendation shows.
//!   The first build's closed form (beta at its `z`-quantile *and* the noise at `z`) realised
//!   0.013 for alpha = 0.05; it is kept as `u_max_closed_form` for comparison;
//! - `u_eq`: the rate whose equilibrium stays at or above `L_eq` with `beta` one `e` high;
//! - the step limit (R5) `u_prev + max(3, 0.5 u_prev)`, relative to the rate in force as
//!   rate-banded charts step;
//! - `u_hi`: the smallest rate with `P(BG(h) > 250) <= 0.10`, `beta` at its lower quantile;
//!   it may pass the step limit (then the next check is within the hour), never the caps.
//!
//! The next check (R2) comes from the same probabilities. The risk figures of a schedule
//! ([`risk_figures`]) are the same forecast averaged the same way.

use std::sync::OnceLock;

use serde::{Deserialize, Serialize};

use super::envelope::hold;
use super::joint::{JointOutlook, Side, WholeFitPosterior};
use super::normal::{normal_cdf, normal_pdf, normal_quantile};
use super::paper::lqg_rate;
use super::recalibration::Recalibration;
use super::{BoundKind, ControlAdvice, ControlInputs, Envelope, Guard, LqrWeights, RiskBounds, paper_lqg};
use crate::model::{Params, StateEstimate, StepFunction, predict_state};
use crate::units::{dextrose_rise_mg_dl, round_down_to_increment};

/// The risk-bounded controller's settings; recorded with every audit record. Read from a
/// settings file field by field, each missing one keeping its default
/// ([`super::RiskSettingsFile`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RiskSettings {
    /// Largest accepted chance of BG below `low_mg_dl` at any grid time (alpha).
    pub alpha: f64,
    /// The low limit `L` of the chance constraint (mg/dL).
    pub low_mg_dl: f64,
    /// Drift of ln(insulin sensitivity), per sqrt(hour) (omega). The default is `calibrate`'s
    /// fit on the developers' ICUMM cohorts with drift (`docs/calibration/`); the first
    /// build's 0.15 over-stated the observed spread of the next BG.
    pub omega_per_sqrt_h: f64,
    /// Mean age of the fit's information, as a random-walk variance factor (h): `W / 3`.
    pub effective_age_h: f64,
    /// The share of the fit's variance of ln beta (`se^2`) that the forecast carries (kappa):
    /// `e(t)^2 = kappa se^2 + omega^2 (T_eff + t)`. The fit's `se` is the profile likelihood's,
    /// the uncertainty of beta when the other parameters move with it; the forecast varies
    /// beta alone with the others held at their fit, and there the data show a far smaller
    /// spread (`calibrate` learns kappa with omega; `docs/calibration/`).
    pub se_scale: f64,
    /// How late a check may come and still be covered by the constraint (h).
    pub late_margin_h: f64,
    /// Largest increase over the rate in force, per decision, at low rates (U/h); above
    /// `step_limit_u_per_h / step_limit_share` the limit is that share of the rate (R5).
    pub step_limit_u_per_h: f64,
    /// The step limit as a share of the rate in force: `u_prev + max(3, 0.5 u_prev)` (R5).
    pub step_limit_share: f64,
    /// The equilibrium under the advised rate stays at or above this (mg/dL) (`L_eq`).
    pub equilibrium_floor_mg_dl: f64,
    /// The high limit of the upper side (mg/dL).
    pub high_mg_dl: f64,
    /// Largest accepted chance of BG above `high_mg_dl` at the next check.
    pub high_probability: f64,
    /// A last BG this many one-step standard deviations below its forecast is a surprise.
    pub surprise_sd: f64,
    /// Which uncertainty the forecast carries (`risk-aware.md` R8): the whole fit's (the
    /// posterior of the four log-parameters) or `ln beta`'s alone (Revision 2).
    pub spread: SpreadMethod,
    /// The share of the whole fit's posterior covariance the forecast carries (kappa of the
    /// whole fit; `calibrate` learns it with omega, and it should come out near 1).
    pub covariance_scale: f64,
    /// A patient inside the target range whose forecast mean under the rate in force stays
    /// inside it until the check keeps that rate, the bounds still applying (a chart's "in
    /// range: no change"). Off by default: measured behind this setting (`docs/choices.md`).
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub hold_in_range: bool,
    /// The narrower hold, on by default: a patient steady for the last 6 h (the rate and feed
    /// unchanged, no bolus or dextrose, every reading in it inside the target range) whose BG
    /// and forecast mean under the rate in force stay inside the range until the check keeps
    /// that rate, the bounds still applying (`docs/choices.md`).
    pub hold_when_steady: bool,
    /// A ward's learned monotone recalibration of the low figures (`risk-aware.md` R11;
    /// [`Recalibration`]): the shown P(BG < 70) and P(BG < 80) pass through it, and the
    /// constraint and the next check compare the model's chance with `alpha` through its
    /// inverse. None by default: `calibrate` writes one where the spread alone cannot bring
    /// the figures to the ward's outcomes.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recalibration: Option<Recalibration>,
}

/// The uncertainty a forecast carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SpreadMethod {
    /// The posterior of `(ln G_b, ln gamma, ln beta, ln sigma)` from the fit's observed
    /// information (and the prior's precision), with the drift of `ln beta`
    /// ([`super::JointOutlook`]), by importance sampling. Measured, not the default: the normal in
    /// the logs follows the ridge's tangent, and stable windows get P(BG < 70) of 0.5-4% under
    /// the shipped prior where the exact posterior gives under 0.001%.
    WholeFit,
    /// The same posterior kept nested ([`crate::model::nested_posterior`]): exact in `(G_b,
    /// beta)` given `(gamma, sigma)`, an adaptive rule over those two and bins of `ln beta`
    /// (R8's check against the exact posterior: `tests/engine/joint_spread.rs`). The default;
    /// where it cannot be built (a node without a conditional mode), the whole fit's method.
    #[default]
    WholeFitNested,
    /// `ln beta` alone, the others held at their fit, by 20-node Gauss-Hermite quadrature
    /// (Revision 2); `se_scale` is its kappa. Kept for comparison: the record shows its figures
    /// beside the whole fit's.
    BetaOnly,
}

impl Default for RiskSettings {
    fn default() -> Self {
        Self {
            alpha: 0.05,
            low_mg_dl: 80.0,
            omega_per_sqrt_h: 0.0381,
            effective_age_h: 8.0,
            se_scale: 0.1151,
            late_margin_h: 0.5,
            step_limit_u_per_h: 3.0,
            step_limit_share: 0.5,
            equilibrium_floor_mg_dl: 100.0,
            high_mg_dl: 250.0,
            high_probability: 0.10,
            surprise_sd: 2.0,
            spread: SpreadMethod::default(),
            covariance_scale: 1.0,
            hold_in_range: false,
            hold_when_steady: true,
            recalibration: None,
        }
    }
}

impl RiskSettings {
    /// The model's chance that the constraint and the next check accept below `low_mg_dl`:
    /// `alpha` through the recalibration's inverse, so that the shown figure of a bounded rate
    /// is at most `alpha` (`alpha` itself without one), and never more than
    /// [`super::recalibration::MAX_LOOSENING`] times `alpha` (a map is extrapolated there).
    pub fn model_alpha(&self) -> f64 {
        self.recalibration.map_or(self.alpha, |r| {
            r.inverse(self.low_mg_dl, self.alpha).min(super::recalibration::MAX_LOOSENING * self.alpha)
        })
    }
}

/// The grid of the constraint (h): every 15 min after 0 up to `horizon_h`, and `horizon_h`
/// itself.
pub fn grid(horizon_h: f64) -> Vec<f64> {
    const STEP_H: f64 = 0.25;
    let mut out: Vec<f64> = (1..).map(|k| k as f64 * STEP_H).take_while(|&t| t < horizon_h - 1e-9).collect();
    if horizon_h > 0.0 {
        out.push(horizon_h);
    }
    out
}

/// The root find of `u_max` stops when its bracket is this narrow (U/h): a tenth of the pump's
/// 0.1 U/h increment.
pub const RATE_TOLERANCE_U_PER_H: f64 = 0.001;

/// The forecast under a constant rate from the decision time, with the uncertainty of `beta`.
#[derive(Debug, Clone, PartialEq)]
pub struct Outlook {
    /// The fitted parameters.
    pub params: Params,
    /// The state estimate at the decision time (including any dextrose given now).
    pub start: StateEstimate,
    /// Nutrition now (mg/dL/h), held.
    pub nutrition_mg_dl_per_h: f64,
    /// `kappa se^2` of ln beta, times the surprise factor.
    pub se2: f64,
    /// `omega^2` (per hour), times the surprise factor.
    pub omega2: f64,
    /// `T_eff` (h).
    pub effective_age_h: f64,
    /// With the whole fit's spread: the forecast over the posterior of all four
    /// log-parameters, which then gives every chance instead of the quadrature over `ln beta`.
    pub joint: Option<JointOutlook>,
    /// The ward's recalibration of the shown low figures ([`risk_figures`] applies it; the
    /// chances of the outlook's own methods are the model's).
    pub recalibration: Option<Recalibration>,
}

impl Outlook {
    /// The outlook of `settings` for a fit whose ln beta has standard error `se_ln_beta` and
    /// whose posterior covariance of the log-parameters is `covariance` (the whole fit's
    /// spread, when the settings ask for it and the fit gives one); `surprise` doubles the
    /// variances.
    pub fn new(
        params: Params,
        start: StateEstimate,
        nutrition_mg_dl_per_h: f64,
        se_ln_beta: f64,
        whole_fit: Option<&WholeFitPosterior>,
        surprise: bool,
        settings: &RiskSettings,
    ) -> Self {
        let factor = if surprise { 2.0 } else { 1.0 };
        let omega2 = factor * settings.omega_per_sqrt_h * settings.omega_per_sqrt_h;
        let temper = factor * settings.covariance_scale;
        let joint = whole_fit.filter(|_| settings.spread != SpreadMethod::BetaOnly).map(|w| JointOutlook {
            params,
            start,
            nutrition_mg_dl_per_h,
            covariance: w.covariance * temper,
            omega2,
            effective_age_h: settings.effective_age_h,
            nested: w.nested.clone().filter(|_| settings.spread == SpreadMethod::WholeFitNested),
            temper,
        });
        Self {
            params,
            start,
            nutrition_mg_dl_per_h,
            se2: factor * settings.se_scale * se_ln_beta * se_ln_beta,
            omega2,
            effective_age_h: settings.effective_age_h,
            joint,
            recalibration: settings.recalibration,
        }
    }

    /// The same outlook with `ln beta`'s spread alone (Revision 2) and no recalibration: the
    /// figure kept beside the whole fit's for comparison.
    pub fn beta_only(&self) -> Outlook {
        Outlook {
            params: self.params,
            start: self.start,
            nutrition_mg_dl_per_h: self.nutrition_mg_dl_per_h,
            se2: self.se2,
            omega2: self.omega2,
            effective_age_h: self.effective_age_h,
            joint: None,
            recalibration: None,
        }
    }

    fn one_minus_a(&self, t: f64) -> f64 {
        -(-self.params.gamma_per_h * t).exp_m1()
    }

    /// The mean at `t` without insulin (mg/dL).
    pub fn m0(&self, t: f64) -> f64 {
        let p = &self.params;
        let oma = self.one_minus_a(t);
        (1.0 - oma) * self.start.mean_mg_dl + oma * (p.basal_glucose_mg_dl + self.nutrition_mg_dl_per_h / p.gamma_per_h)
    }

    /// The fall of the mean at `t` per U/h held (mg/dL per U/h), at the estimated `beta`.
    pub fn k(&self, t: f64) -> f64 {
        self.params.beta_mg_dl_per_u * self.one_minus_a(t) / self.params.gamma_per_h
    }

    /// The standard deviation at `t` for a known `beta` (mg/dL).
    pub fn sd(&self, t: f64) -> f64 {
        let a = 1.0 - self.one_minus_a(t);
        let s2 = self.params.sigma_mg_dl * self.params.sigma_mg_dl;
        (a * a * self.start.var_mg2_dl2 + s2 * (1.0 - a * a)).max(0.0).sqrt()
    }

    /// The standard deviation of ln beta at `t` (`e(t)`).
    pub fn e(&self, t: f64) -> f64 {
        (self.se2 + self.omega2 * (self.effective_age_h + t)).max(0.0).sqrt()
    }

    /// The closed form of the first build (`risk-aware.md` item 1): the largest rate with
    /// `P(BG(t) < low) <= alpha` at every grid time up to `horizon_h` when `beta` sits at
    /// `exp(z e(t))` times its estimate *and* the noise at its `z`-quantile. Two worst cases
    /// stacked: its realised chance is far below alpha (0.013 for 0.05 in the project's Monte
    /// Carlo). Kept for comparison (`u_max_closed_form` in the record) and as a lower end of
    /// the quadrature's root find.
    pub fn u_max_closed_form(&self, low_mg_dl: f64, alpha: f64, horizon_h: f64) -> f64 {
        grid(horizon_h).into_iter().map(|t| self.closed_form_at(t, low_mg_dl, alpha)).fold(f64::INFINITY, f64::min)
    }

    fn closed_form_at(&self, t: f64, low_mg_dl: f64, alpha: f64) -> f64 {
        let z = normal_quantile(1.0 - alpha);
        (self.m0(t) - low_mg_dl - z * self.sd(t)) / (self.k(t) * (z * self.e(t)).exp())
    }

    /// `P(BG(t) < limit)` under a constant rate `u` held from the decision, averaged over ln
    /// beta by the 20-node Gauss-Hermite rule (`risk-aware.md` R1): the same figure the
    /// recommendation shows.
    pub fn p_below(&self, t: f64, u: f64, limit: f64) -> f64 {
        if let Some(j) = &self.joint {
            return j.p_below(t, u, limit);
        }
        // Without the slope: the root find needs it, the checks of a rate do not.
        let (m0, k, sd, e) = (self.m0(t), self.k(t), self.sd(t).max(1e-9), self.e(t));
        gauss_hermite()
            .iter()
            .map(|&(x, w)| w * normal_cdf((limit - m0 + k * (e * x).exp() * u) / sd))
            .sum::<f64>()
            .clamp(0.0, 1.0)
    }

    /// `P(BG(t) > limit)` under a constant rate `u`, by the same quadrature.
    pub fn p_above(&self, t: f64, u: f64, limit: f64) -> f64 {
        if let Some(j) = &self.joint {
            return j.p_above(t, u, limit);
        }
        let (m0, k, sd, e) = (self.m0(t), self.k(t), self.sd(t).max(1e-9), self.e(t));
        gauss_hermite()
            .iter()
            .map(|&(x, w)| w * normal_cdf((m0 - k * (e * x).exp() * u - limit) / sd))
            .sum::<f64>()
            .clamp(0.0, 1.0)
    }

    /// [`Outlook::p_below`] and its derivative in `u` (per U/h).
    fn p_below_and_slope(&self, t: f64, u: f64, limit: f64) -> (f64, f64) {
        let (m0, k, sd, e) = (self.m0(t), self.k(t), self.sd(t).max(1e-9), self.e(t));
        let (mut p, mut dp) = (0.0, 0.0);
        for &(x, w) in gauss_hermite() {
            let kb = k * (e * x).exp();
            let z = (limit - m0 + kb * u) / sd;
            p += w * normal_cdf(z);
            dp += w * normal_pdf(z) * kb / sd;
        }
        (p.clamp(0.0, 1.0), dp)
    }

    /// `u_max` (`risk-aware.md` R1): the largest rate with `P_GH(BG(t) < low) <= alpha` at
    /// every grid time up to `horizon_h`, to [`RATE_TOLERANCE_U_PER_H`]. Negative when even no
    /// insulin breaks the constraint.
    pub fn u_max(&self, low_mg_dl: f64, alpha: f64, horizon_h: f64) -> f64 {
        self.u_max_binding(low_mg_dl, alpha, horizon_h).0
    }

    /// [`Outlook::u_max`] and the grid time at which it binds (h).
    ///
    /// `P_GH` rises with `u` at every `t`, so `u_max = min_t u_t` where `P_GH(t, u_t) = alpha`.
    /// The times are taken in the order of their closed-form roots (the likely binding time
    /// first); a later time needs its own root only when the rate found so far breaks it there.
    /// Each root: Newton's method on the exact derivative, safeguarded by a bracket.
    pub fn u_max_binding(&self, low_mg_dl: f64, alpha: f64, horizon_h: f64) -> (f64, f64) {
        let mut times: Vec<(f64, f64)> =
            grid(horizon_h).into_iter().map(|t| (self.closed_form_at(t, low_mg_dl, alpha), t)).collect();
        times.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut best = (f64::INFINITY, horizon_h);
        for (closed, t) in times {
            if best.0.is_finite() && self.p_below(t, best.0, low_mg_dl) <= alpha {
                continue;
            }
            let guess = if closed.is_finite() { closed } else { 0.0 };
            let u = match &self.joint {
                Some(j) => joint_root(j, t, low_mg_dl, alpha, guess, Side::Below),
                None => self.root(t, low_mg_dl, alpha, guess),
            };
            if u < best.0 {
                best = (u, t);
            }
        }
        best
    }

    /// The rate `u` with `P_GH(t, u) = alpha`, from `start`.
    fn root(&self, t: f64, limit: f64, alpha: f64, start: f64) -> f64 {
        let f = |u: f64| {
            let (p, dp) = self.p_below_and_slope(t, u, limit);
            (p - alpha, dp)
        };
        // A bracket [lo, hi] with f(lo) <= 0 < f(hi), widened from the start in doubling steps.
        let (mut lo, mut hi) = (start, start);
        let mut step = 1.0;
        while f(lo).0 > 0.0 && step < 1e6 {
            lo -= step;
            step *= 2.0;
        }
        step = 1.0;
        while f(hi).0 <= 0.0 && step < 1e6 {
            hi += step;
            step *= 2.0;
        }
        let mut u = start.clamp(lo, hi);
        for _ in 0..100 {
            let (fu, du) = f(u);
            if fu > 0.0 {
                hi = u;
            } else {
                lo = u;
            }
            // Newton has converged: the root, or the nearest rate below it that keeps the
            // constraint (the root's own value may sit a rounding error above alpha).
            if fu.abs() < 1e-10 || hi - lo < RATE_TOLERANCE_U_PER_H {
                break;
            }
            let newton = u - fu / du;
            u = if du > 0.0 && newton > lo && newton < hi { newton } else { 0.5 * (lo + hi) };
        }
        // `lo` always keeps the constraint; `u` does when its chance is at most alpha.
        if f(u).0 <= 0.0 {
            return u;
        }
        [1e-9, 1e-6, RATE_TOLERANCE_U_PER_H]
            .into_iter()
            .map(|d| lo.max(u - d * u.abs().max(1.0)))
            .find(|&v| f(v).0 <= 0.0)
            .unwrap_or(lo)
    }

    /// `u_eq`: the rate whose equilibrium is `floor_mg_dl` with `beta` one `e(h)` above its
    /// estimate.
    pub fn u_eq(&self, floor_mg_dl: f64, hold_h: f64) -> f64 {
        let p = &self.params;
        (self.nutrition_mg_dl_per_h + p.gamma_per_h * (p.basal_glucose_mg_dl - floor_mg_dl))
            / (p.beta_mg_dl_per_u * self.e(hold_h).exp())
    }

    /// `u_hi`: the smallest rate with `P(BG(h) > high) <= probability`, with `beta` at
    /// `exp(-z e(h))` times its estimate (`z` of alpha).
    ///
    /// With the whole fit's spread: the smallest rate with that chance at most `probability`
    /// over the posterior.
    pub fn u_hi(&self, settings: &RiskSettings, hold_h: f64) -> f64 {
        if let Some(j) = &self.joint {
            let guess = self.beta_only().u_hi(settings, hold_h);
            let guess = if guess.is_finite() { guess } else { 0.0 };
            return joint_root(j, hold_h, settings.high_mg_dl, settings.high_probability, guess, Side::Above);
        }
        let z = normal_quantile(1.0 - settings.alpha);
        let z_hi = normal_quantile(1.0 - settings.high_probability);
        (self.m0(hold_h) + z_hi * self.sd(hold_h) - settings.high_mg_dl)
            / (self.k(hold_h) * (-z * self.e(hold_h)).exp())
    }

    /// The lower `q`-quantile bound at `t` under rate `u` (the closed form of `u_max`, read the
    /// other way): `m0 - k u exp(z e) - z sd`, `z = Phi^-1(1 - q)`.
    pub fn low_quantile(&self, t: f64, u: f64, q: f64) -> f64 {
        let z = normal_quantile(1.0 - q);
        self.m0(t) - self.k(t) * u * (z * self.e(t)).exp() - z * self.sd(t)
    }

    /// The upper `q`-quantile bound at `t` under rate `u`: `m0 - k u exp(-z e) + z sd`.
    pub fn high_quantile(&self, t: f64, u: f64, q: f64) -> f64 {
        let z = normal_quantile(q);
        self.m0(t) - self.k(t) * u * (-z * self.e(t)).exp() + z * self.sd(t)
    }

    /// True when the mean under `u` rises (its slope `gamma a(t) (G_eq(u) - x_hat)` has the
    /// same sign at every time).
    pub fn rising(&self, u: f64) -> bool {
        self.params.equilibrium_mg_dl(self.nutrition_mg_dl_per_h, u) > self.start.mean_mg_dl
    }
}

/// With the whole fit's spread, the rate at which the chance of `side` of `limit` at `t` is
/// `level`: below a limit the largest rate keeping it at most `level`, above it the smallest.
/// The points are placed at a guess and the root found on them (the chance is monotone in the
/// rate there); the points are placed again at that root until it moves less than a tenth of
/// the pump's increment. The answer keeps the level on the last points placed.
fn joint_root(j: &JointOutlook, t: f64, limit: f64, level: f64, guess: f64, side: Side) -> f64 {
    /// The root is placed again until it moves less than this (U/h).
    const REPLACE_TOLERANCE_U_PER_H: f64 = 0.01;
    let mut u = if guess.is_finite() { guess } else { 0.0 };
    for _ in 0..4 {
        let placed = j.placed(t, u, limit, side);
        // Below a limit the chance rises with the rate; above it falls, so the root is found
        // on the mirrored rate -u, where it rises.
        let next = match side {
            Side::Below => monotone_root(|x| placed.chance(x) - level, u),
            Side::Above => -monotone_root(|x| placed.chance(-x) - level, -u),
        };
        let moved = (next - u).abs();
        u = next;
        if !u.is_finite() || moved < REPLACE_TOLERANCE_U_PER_H {
            break;
        }
    }
    u
}

/// The largest `u` with `f(u) <= 0` for `f` rising in `u`, to [`RATE_TOLERANCE_U_PER_H`]: a
/// bracket widened from `start` in doubling steps, then the Illinois variant of regula falsi.
fn monotone_root(f: impl Fn(f64) -> f64, start: f64) -> f64 {
    let (mut lo, mut hi) = (start, start);
    let (mut f_lo, mut f_hi) = (f(lo), f(hi));
    let mut step = 0.5;
    while f_lo > 0.0 && step < 1e6 {
        lo -= step;
        f_lo = f(lo);
        step *= 2.0;
    }
    step = 0.5;
    while f_hi <= 0.0 && step < 1e6 {
        hi += step;
        f_hi = f(hi);
        step *= 2.0;
    }
    if f_lo > 0.0 || f_hi <= 0.0 {
        // No sign change within reach: the chance does not depend on the rate there.
        return if f_lo > 0.0 { f64::NEG_INFINITY } else { f64::INFINITY };
    }
    let mut side = 0;
    for _ in 0..60 {
        if hi - lo < RATE_TOLERANCE_U_PER_H {
            break;
        }
        let mut x = (lo * f_hi - hi * f_lo) / (f_hi - f_lo);
        if !(x > lo && x < hi) {
            x = 0.5 * (lo + hi);
        }
        let fx = f(x);
        if fx > 0.0 {
            (hi, f_hi) = (x, fx);
            if side == 1 {
                f_lo *= 0.5;
            }
            side = 1;
        } else {
            (lo, f_lo) = (x, fx);
            if side == -1 {
                f_hi *= 0.5;
            }
            side = -1;
        }
    }
    lo
}

/// The 20-node Gauss-Hermite rule for `E[f(xi)]`, `xi ~ N(0, 1)`: points and weights
/// (probabilists' form, weights summing to 1). Built once by the Golub-Welsch method: the nodes
/// are the eigenvalues of the Jacobi matrix of the Hermite polynomials, the weights the squared
/// first components of its eigenvectors.
pub fn gauss_hermite() -> &'static [(f64, f64)] {
    static RULE: OnceLock<Vec<(f64, f64)>> = OnceLock::new();
    RULE.get_or_init(|| crate::model::gauss_hermite_rule(20))
}

/// The risk of one insulin schedule, from the decision to the next check.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RiskFigures {
    /// Largest pointwise chance of BG below 70 mg/dL on the grid to the next check plus the
    /// late margin.
    pub p_below_70: f64,
    /// The same below 80 mg/dL.
    pub p_below_80: f64,
    /// Chance of BG above 250 mg/dL at the next check.
    pub p_above_250: f64,
    /// Chance of BG below 70 mg/dL at the next check itself: what a reading can confirm (R4).
    pub p_below_70_at_check: f64,
    /// The same below 80 mg/dL.
    pub p_below_80_at_check: f64,
}

/// The forecast at `t` under a schedule, split the way the quadrature needs it: the mean
/// without insulin `m0`, the insulin effect per unit of beta `J` (the mean is `m0 - beta J`),
/// and the standard deviation for a known beta.
fn moments(outlook: &Outlook, insulin_u_per_h: &StepFunction, t: f64) -> (f64, f64, f64) {
    let p = outlook.params;
    if insulin_u_per_h.changes.is_empty() {
        // A constant rate (every advised rate): the outlook's closed forms, `J = k u / beta`.
        let j = if p.beta_mg_dl_per_u > 0.0 {
            outlook.k(t) * insulin_u_per_h.initial / p.beta_mg_dl_per_u
        } else {
            -(-p.gamma_per_h * t).exp_m1() / p.gamma_per_h * insulin_u_per_h.initial
        };
        return (outlook.m0(t), j, outlook.sd(t));
    }
    let nutrition = StepFunction::constant(outlook.nutrition_mg_dl_per_h);
    let no_insulin = Params { beta_mg_dl_per_u: 0.0, ..p };
    let unit_insulin = Params { beta_mg_dl_per_u: 1.0, ..p };
    let m0 = predict_state(&no_insulin, outlook.start, 0.0, t, insulin_u_per_h, &nutrition);
    let m1 = predict_state(&unit_insulin, outlook.start, 0.0, t, insulin_u_per_h, &nutrition);
    (m0.mean_mg_dl, m0.mean_mg_dl - m1.mean_mg_dl, m0.sd_mg_dl())
}

/// `P(BG(t) < limit)` averaged over ln beta by the Gauss-Hermite rule.
fn chance_from_moments(outlook: &Outlook, (m0, j, sd): (f64, f64, f64), t: f64, limit: f64) -> f64 {
    let e = outlook.e(t);
    let beta = outlook.params.beta_mg_dl_per_u;
    gauss_hermite()
        .iter()
        .map(|&(x, w)| w * normal_cdf((limit - (m0 - beta * (e * x).exp() * j)) / sd.max(1e-9)))
        .sum::<f64>()
        .clamp(0.0, 1.0)
}

/// `P(BG(t) < limit)` under `insulin_u_per_h` (a schedule on hours after the decision), with
/// the uncertainty of insulin sensitivity: the forecast's cumulative distribution.
pub fn chance_below(outlook: &Outlook, insulin_u_per_h: &StepFunction, t: f64, limit: f64) -> f64 {
    if let Some(j) = &outlook.joint {
        return j.chance(t, insulin_u_per_h, limit, Side::Below);
    }
    chance_from_moments(outlook, moments(outlook, insulin_u_per_h, t), t, limit)
}

/// The risk figures of `insulin_u_per_h` (a schedule on hours after the decision) from the
/// outlook's start, with nutrition held, up to `next_check_h` (plus `late_margin_h` for the
/// lower figures), averaged over ln beta by Gauss-Hermite quadrature.
pub fn risk_figures(
    outlook: &Outlook,
    insulin_u_per_h: &StepFunction,
    next_check_h: f64,
    late_margin_h: f64,
) -> RiskFigures {
    let f = model_figures(outlook, insulin_u_per_h, next_check_h, late_margin_h);
    let Some(r) = outlook.recalibration else { return f };
    // The map is increasing, so the largest mapped chance is the map of the largest.
    RiskFigures {
        p_below_70: r.apply(70.0, f.p_below_70),
        p_below_80: r.apply(80.0, f.p_below_80),
        p_above_250: f.p_above_250,
        p_below_70_at_check: r.apply(70.0, f.p_below_70_at_check),
        p_below_80_at_check: r.apply(80.0, f.p_below_80_at_check),
    }
}

/// [`risk_figures`] as the model gives them, before the ward's recalibration.
fn model_figures(
    outlook: &Outlook,
    insulin_u_per_h: &StepFunction,
    next_check_h: f64,
    late_margin_h: f64,
) -> RiskFigures {
    if let Some(j) = &outlook.joint {
        // At each time the points placed for 70 mg/dL give the chance below 80 too (measured in
        // `tests/engine/joint_spread.rs`: worst at 0.58 of the tolerance).
        let below = |t: f64| {
            let placed = j.placed_schedule(t, insulin_u_per_h, 70.0, Side::Below);
            (placed.chance(1.0), placed.chance_at(80.0, 1.0))
        };
        let (mut p70, mut p80) = (0.0f64, 0.0f64);
        let mut at_check = None;
        for t in grid(next_check_h + late_margin_h) {
            let (a, b) = below(t);
            (p70, p80) = (p70.max(a), p80.max(b));
            if (t - next_check_h).abs() < 1e-9 {
                at_check = Some((a, b));
            }
        }
        let (p70_at_check, p80_at_check) = at_check.unwrap_or_else(|| below(next_check_h));
        return RiskFigures {
            p_below_70: p70,
            p_below_80: p80,
            p_above_250: j.chance(next_check_h, insulin_u_per_h, 250.0, Side::Above),
            p_below_70_at_check: p70_at_check,
            p_below_80_at_check: p80_at_check,
        };
    }
    let (mut p70, mut p80) = (0.0f64, 0.0f64);
    for t in grid(next_check_h + late_margin_h) {
        let m = moments(outlook, insulin_u_per_h, t);
        p70 = p70.max(chance_from_moments(outlook, m, t, 70.0));
        p80 = p80.max(chance_from_moments(outlook, m, t, 80.0));
    }
    let at_check = moments(outlook, insulin_u_per_h, next_check_h);
    RiskFigures {
        p_below_70: p70,
        p_below_80: p80,
        p_above_250: 1.0 - chance_from_moments(outlook, at_check, next_check_h, 250.0),
        p_below_70_at_check: chance_from_moments(outlook, at_check, next_check_h, 70.0),
        p_below_80_at_check: chance_from_moments(outlook, at_check, next_check_h, 80.0),
    }
}

/// The times (h after the decision) the risk-bounded controller may ask for the next check.
pub const CHECK_CANDIDATES_H: [f64; 4] = [0.25, 0.5, 1.0, 2.0];
/// After a surprise the next check is at most this far away (h).
pub const SURPRISE_CHECK_H: f64 = 1.0;
/// While the mean rises, the next check comes no later than where the chance of BG above the
/// high limit reaches this (R2).
pub const NEXT_CHECK_HIGH_PROBABILITY: f64 = 0.05;

/// The risk-bounded LQG: the LQG aimed at the middle of the target range, held inside the
/// bounds of the module docs, rounded down to the pump increment, guarded like the paper's; the
/// next check from the forecast.
pub fn risk_bounded_lqg(
    inputs: &ControlInputs,
    weights: LqrWeights,
    risk: &RiskSettings,
    envelope: &Envelope,
) -> ControlAdvice {
    let target = 0.5 * (inputs.target.low + inputs.target.high);
    let (u_r, gain, u_lqg) = lqg_rate(inputs, weights, target);
    let paper = paper_lqg(inputs, weights, envelope);
    let surprise = inputs.innovation_z.is_some_and(|z| z < -risk.surprise_sd);
    let outlook = Outlook::new(
        inputs.params,
        start_with_dextrose(inputs),
        inputs.nutrition_mg_dl_per_h,
        inputs.se_ln_beta,
        inputs.whole_fit.as_ref(),
        surprise,
        risk,
    );
    let h = inputs.hold_h;
    let u_prev = inputs.previous_rate_u_per_h;
    // In range and staying there under the rate in force (the mean is monotone between the
    // start and the equilibrium, so its two ends decide): keep the rate, when asked to.
    let in_range = |x: f64| (inputs.target.low..=inputs.target.high).contains(&x);
    // Not after a surprise, nor while the latest reading is to be confirmed.
    let steady = risk.hold_when_steady
        && !surprise
        && inputs.history.latest_jump.is_none()
        && inputs.history.steady.is_some_and(|s| in_range(s.low_mg_dl) && in_range(s.high_mg_dl));
    let holds = in_range(outlook.start.mean_mg_dl) && in_range(outlook.m0(h) - u_prev * outlook.k(h));
    let held_steady = steady && holds;
    let u_lqg = if (risk.hold_in_range || steady) && holds { u_prev } else { u_lqg };
    // The surprise widens the spread, which lowers the caps; it must never raise the floor
    // (S1: "the BG fell faster than the model" signal never raises a rate).
    let calmed = surprise.then(|| calm_outlook(inputs, risk));
    let calm = calmed.as_ref().unwrap_or(&outlook);
    // With a ward's recalibration, the model's chance that maps to alpha.
    let alpha = risk.model_alpha();
    let bounds = RiskBounds {
        u_max: outlook.u_max(risk.low_mg_dl, alpha, h + risk.late_margin_h),
        u_max_closed_form: outlook.u_max_closed_form(risk.low_mg_dl, alpha, h + risk.late_margin_h),
        u_eq: outlook.u_eq(risk.equilibrium_floor_mg_dl, h),
        u_step: u_prev + risk.step_limit_u_per_h.max(risk.step_limit_share * u_prev),
        // A followed rise of basal glucose is a premise the next readings must confirm: the
        // rate climbs to it a step a decision, not at once (the 1,000-patient drift trial's
        // patient 875 went from a lowest BG of 103 to 54 mg/dL when it jumped).
        u_hi: if inputs.history.basal_followed {
            calm.u_hi(risk, h).min(u_prev + risk.step_limit_u_per_h.max(risk.step_limit_share * u_prev))
        } else {
            calm.u_hi(risk, h)
        },
    };
    let mut guards = Vec::new();
    let (raw, forced_check) = if bounds.u_max < 0.0 || !bounds.u_max.is_finite() {
        guards.push(Guard::RiskAtZeroInsulin {
            u_max_u_per_h: bounds.u_max,
            low_mg_dl: risk.low_mg_dl,
            alpha: risk.alpha,
        });
        (0.0, Some(CHECK_CANDIDATES_H[0]))
    } else {
        (bounded(u_lqg, &bounds, risk, u_prev, &mut guards), None)
    };
    let held = hold(raw, inputs, envelope, round_down_to_increment);
    let rate = held.rate_u_per_h;
    // A clinical rule that lowered the rate set it, not the bound before it; so did the cap
    // when it clipped the bounded rate.
    let lowered_by_rule = held.guards.iter().any(Guard::clinical)
        && rate + 1e-9
            < round_down_to_increment(raw.clamp(0.0, envelope.max_rate_u_per_h), envelope.pump_increment_u_per_h);
    if lowered_by_rule || raw > envelope.max_rate_u_per_h {
        for g in &mut guards {
            if let Guard::Bound { binding, .. } = g {
                *binding = false;
            }
        }
    }
    guards.extend(held.guards);
    // R5: when the hyperglycaemia floor lifted the rate past the step limit (whether it or a
    // cap then set it), check within the hour.
    let floor_passed_step =
        guards.iter().any(|g| matches!(g, Guard::Bound { kind: BoundKind::HyperglycaemiaFloor { .. }, .. }))
            && raw > bounds.u_step + 1e-9;
    let latest = if surprise || floor_passed_step { h.min(SURPRISE_CHECK_H) } else { h };
    let latest = latest.min(held.check_within_h);
    let next_check_after_h = forced_check.unwrap_or_else(|| next_check(&outlook, rate, latest, risk)).min(latest);
    ControlAdvice {
        rate_u_per_h: rate,
        next_check_after_h,
        raw_rate_u_per_h: raw,
        capped: !(0.0..=envelope.max_rate_u_per_h).contains(&raw),
        target_mg_dl: target,
        state_estimate_mg_dl: inputs.estimate.mean_mg_dl,
        steady_state_rate_u_per_h: u_r,
        gain,
        hold_interval_h: h,
        guards,
        detail: super::ControllerDetail::RiskBounded {
            paper_rate_u_per_h: paper.rate_u_per_h,
            bounds,
            surprise,
            // Said only when the rate given is the rate in force (at the pump's increment).
            held_steady: held_steady
                && (rate - round_down_to_increment(u_prev, envelope.pump_increment_u_per_h)).abs() < 1e-9,
        },
    }
}

/// The outlook without the surprise's wider spread.
fn calm_outlook(inputs: &ControlInputs, risk: &RiskSettings) -> Outlook {
    Outlook::new(
        inputs.params,
        start_with_dextrose(inputs),
        inputs.nutrition_mg_dl_per_h,
        inputs.se_ln_beta,
        inputs.whole_fit.as_ref(),
        false,
        risk,
    )
}

/// The state the forecasts start from: the estimate, raised by the chart's dextrose when given.
fn start_with_dextrose(inputs: &ControlInputs) -> StateEstimate {
    let mut start = inputs.estimate;
    if let Some(g) = inputs.dextrose_g {
        start.mean_mg_dl += dextrose_rise_mg_dl(g, inputs.weight_kg);
    }
    start
}

/// `min(max(min(u_lqg, u_step), u_hi), u_max, u_eq)` (`risk-aware.md` R5): the step limit
/// holds the LQG's rise, the hyperglycaemia floor may pass it, and neither passes the
/// hypoglycaemia caps. Records every bound that moved the rate and which one set it.
fn bounded(u_lqg: f64, b: &RiskBounds, risk: &RiskSettings, u_prev: f64, guards: &mut Vec<Guard>) -> f64 {
    let hypo = BoundKind::HypoglycaemiaRiskCap {
        alpha: risk.alpha,
        low_mg_dl: risk.low_mg_dl,
        late_margin_h: risk.late_margin_h,
    };
    let equilibrium = BoundKind::EquilibriumCap { floor_mg_dl: risk.equilibrium_floor_mg_dl };
    let step = BoundKind::StepLimit { step_u_per_h: b.u_step - u_prev };
    let floor = BoundKind::HyperglycaemiaFloor { high_mg_dl: risk.high_mg_dl, probability: risk.high_probability };
    // Each stage in order, with the bound that set the rate at it.
    let mut rate = u_lqg;
    let mut setter = None;
    let mut moved: Vec<(BoundKind, f64)> = Vec::new();
    if b.u_step < rate {
        rate = b.u_step;
        setter = Some(0);
        moved.push((step, b.u_step));
    }
    if b.u_hi > rate {
        rate = b.u_hi;
        setter = Some(moved.len());
        moved.push((floor, b.u_hi));
    }
    let caps = [(hypo, b.u_max), (equilibrium, b.u_eq)];
    let lowest = caps.iter().copied().filter(|c| c.1 < rate).min_by(|x, y| x.1.total_cmp(&y.1));
    for (kind, value) in caps.into_iter().filter(|c| c.1 < rate) {
        if lowest.is_some_and(|l| l.0 == kind) {
            setter = Some(moved.len());
        }
        moved.push((kind, value));
    }
    if let Some(l) = lowest {
        rate = l.1;
    }
    for (k, (kind, value)) in moved.into_iter().enumerate() {
        guards.push(Guard::Bound { kind, value_u_per_h: value, binding: setter == Some(k) });
    }
    rate
}

/// The latest candidate check, never after `latest_h` (the chart's, or 1 h after a surprise
/// or when the floor passed the step limit), at which `rate` keeps `P_GH(BG(t) < low) <=
/// alpha` at every grid time up to it plus the late margin and, while the mean rises,
/// `P_GH(BG(c) > high) <= 5%` at it (`risk-aware.md` R2): the same probabilities as the chance
/// constraint and the shown risk, no quantile shortcut.
fn next_check(outlook: &Outlook, rate: f64, latest_h: f64, risk: &RiskSettings) -> f64 {
    let mut candidates: Vec<f64> = CHECK_CANDIDATES_H.iter().map(|&c| c.min(latest_h)).collect();
    candidates.dedup_by(|a, b| (*a - *b).abs() < 1e-9);
    let rising = outlook.rising(rate);
    let alpha = risk.model_alpha();
    // The low side, once per grid time: the earliest time where the chance passes alpha (the
    // grid of a candidate `c` is every 15 min to `c` plus the margin, and `c` plus the margin
    // itself).
    let first_breach =
        |horizon: f64| grid(horizon).into_iter().find(|&t| outlook.p_below(t, rate, risk.low_mg_dl) > alpha + 1e-9);
    let last = candidates[candidates.len() - 1] + risk.late_margin_h;
    let on_quarter = |x: f64| ((x / 0.25).round() * 0.25 - x).abs() < 1e-9;
    let breach = first_breach(last);
    let safe = |c: f64| {
        let horizon = c + risk.late_margin_h;
        let low_ok = if on_quarter(horizon) {
            breach.is_none_or(|t| t > horizon + 1e-9)
        } else {
            // An off-grid candidate (a chart's latest check) has its own end point.
            first_breach(horizon).is_none()
        };
        let high_ok = !rising || outlook.p_above(c, rate, risk.high_mg_dl) <= NEXT_CHECK_HIGH_PROBABILITY;
        low_ok && high_ok
    };
    candidates.iter().rev().copied().find(|&c| safe(c)).unwrap_or(candidates[0])
}
