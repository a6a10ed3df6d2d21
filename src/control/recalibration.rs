//! A ward's monotone recalibration of the low figures (`risk-aware.md` R11): where the
//! forecast's spread alone cannot bring P(BG < 70) or P(BG < 80) to what follows, `calibrate`
//! learns, for each threshold, a logistic on the figure's logit from the ward's own (figure,
//! next reading) pairs (two parameters, the slope bounded; one below 20 lows: "Why the slope
//! is bounded" below):
//!
//! ```text
//! x = logit(p),   eta(x) = a + b x,   shown = sigmoid(eta_90(x))
//! eta_90(x) = a + b x + z_90 sqrt(v_aa + 2 x v_ab + x^2 v_bb)
//! ```
//!
//! `(a, b)` is the maximum a posteriori fit of the outcomes (a weak normal prior centred on
//! the identity map, `a ~ N(0, 2^2)`, `b ~ N(1, 1)`, so that a ward with few lows keeps nearly
//! the figure it had), `v` the inverse of the log-posterior's Hessian there, and `z_90` the
//! standard normal's 90% quantile: each figure is taken at the one-sided 90% upper bound of
//! the fitted logistic, so that the sampling error of two parameters fitted on a few lows
//! rarely makes a figure under-state (it covers sampling error, not a map of the wrong shape).
//! The band's slope is at least `b - z_90 sqrt(v_bb)` (Cauchy-Schwarz), so the map is strictly
//! increasing when that is positive; a fit where it is not is refused.
//!
//! Figures below [`P_FLOOR`] enter the logit at the floor, in the fit and in the map alike: a
//! block of figures of 0.0000 would otherwise sit at a logit of -20 and, with a few lows among
//! them, flatten the fitted slope and with it the map at alpha. So a mapped figure is never
//! below the map of the floor (a few in ten thousand for the maps measured).
//!
//! The chance constraint and the next check compare the model's own chance with `alpha`
//! passed through the map's inverse ([`LogisticMap::inverse`]): `map(p) <= alpha` exactly when
//! `p <= inverse(alpha)`, so the bound still means what the page says. The map is fitted on
//! figures of a few percent at most and extrapolated at alpha; so that a ward's map never
//! loosens the constraint by more than R11 lets a figure over-state, the model's chance is
//! held at most [`MAX_LOOSENING`] times alpha ([`super::RiskSettings::model_alpha`]).
//!
//! **Why the slope is bounded.** A slope above 1 claims that the model's smallest figures
//! over-state more, in proportion, than its largest. Fitted freely on the training halves of
//! the six cohorts of `docs/calibration/`, every map took a slope of 1.2-1.9: the block of
//! figures near 0 with no low among them pulls it up, and with no low at all (P(BG < 70) on the
//! exact meter's cohorts) the slope and the band at the figures shown are the prior's. Applied
//! to the simulated held-out halves, such maps made P(BG < 80) under-state in deciles 8 and 9
//! (0.0001 and 0.0004 shown, 0.0018 and 0.0035 seen; drift 0, 5% meter) and left the top
//! decile of P(BG < 70) at 7x what was seen (drift 0.3, exact meter). So a map fitted from
//! fewer than [`MIN_SLOPE_EVENTS`] lows scales the odds (slope 1, the intercept and its band
//! alone), and one fitted from more keeps a slope of at most [`MAX_FITTED_SLOPE`]: it may
//! narrow the figures' spread, never stretch it.
//!
//! This departs from R11's two-parameter logistic: below 20 lows the map has one parameter
//! (its band the intercept's variance alone); a slope held at its bound from 20 lows on keeps
//! both parameters' covariance, computed at the bound. What it costs
//! where a ward's figures really stretch (a true slope above 1) is an under-statement at the
//! top: with a planted slope of 1.5 the figures of 20-30% show about a fifth less than follows
//! (the unit test below bounds it by band of figures). With fewer than 20 lows a map is never
//! refused for its order, so outcomes unrelated to the figures get their odds scaled rather
//! than no map. `docs/choices.md` has the measurement. [`LogisticMap::check`] still accepts a
//! hand-written or older map with a slope up to 5.
//!
//! Written by hand: a two-parameter Newton iteration on a convex function, smaller than a
//! dependency.

use serde::{Deserialize, Serialize};

/// The standard normal's 90% quantile: the map is applied at the upper end of its 90% band.
pub const BAND_Z: f64 = 1.281_551_565_544_600_5;

/// The prior's standard deviation on the intercept `a` (centre 0).
const PRIOR_SD_INTERCEPT: f64 = 2.0;
/// The prior's standard deviation on the slope `b` (centre 1).
const PRIOR_SD_SLOPE: f64 = 1.0;
/// Figures are clamped to `[P_FLOOR, 1 - P_FLOOR]` before the logit (module docs).
pub const P_FLOOR: f64 = 1e-4;

/// A map may let the model's chance reach at most this many times alpha: the factor by which
/// R11 lets a top decile over-state.
pub const MAX_LOOSENING: f64 = 2.0;

/// The intercepts and slopes a settings file may carry (a fitted map lies far inside).
const INTERCEPT_RANGE: f64 = 10.0;
/// See [`INTERCEPT_RANGE`].
const MAX_SLOPE: f64 = 5.0;
/// Fewest pairs a map may come from.
pub const MIN_PAIRS: usize = 30;

fn logit(p: f64) -> f64 {
    let p = p.clamp(P_FLOOR, 1.0 - P_FLOOR);
    (p / (1.0 - p)).ln()
}

fn sigmoid(x: f64) -> f64 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
}

/// One threshold's map: the fitted logistic and its covariance.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LogisticMap {
    /// `a`.
    pub intercept: f64,
    /// `b`.
    pub slope: f64,
    /// The covariance of `(a, b)`: `[v_aa, v_ab, v_bb]`.
    pub covariance: [f64; 3],
    /// The (figure, next reading) pairs it was fitted on.
    pub pairs: usize,
    /// Those whose reading was below the threshold.
    pub events: usize,
}

impl LogisticMap {
    /// The band's linear predictor at `x` (a logit).
    fn eta(&self, x: f64) -> f64 {
        let [vaa, vab, vbb] = self.covariance;
        self.intercept + self.slope * x + BAND_Z * (vaa + 2.0 * x * vab + x * x * vbb).max(0.0).sqrt()
    }

    /// The least slope of the band in logit space: positive for a strictly increasing map.
    pub fn least_slope(&self) -> f64 {
        self.slope - BAND_Z * self.covariance[2].max(0.0).sqrt()
    }

    /// Refuses a map that is not finite or not strictly increasing, naming what is wrong.
    pub fn check(&self) -> Result<(), String> {
        let finite = [self.intercept, self.slope].iter().chain(&self.covariance).all(|v| v.is_finite());
        let [vaa, vab, vbb] = self.covariance;
        if !finite || vaa < 0.0 || vbb < 0.0 || vab * vab > vaa * vbb * (1.0 + 1e-9) + 1e-300 {
            return Err("its intercept, slope and covariance must be finite, the covariance positive".into());
        }
        if self.intercept.abs() > INTERCEPT_RANGE || self.slope > MAX_SLOPE {
            return Err(format!(
                "its intercept {:.3} or slope {:.3} is outside what a calibration can confirm (|a| <= {INTERCEPT_RANGE}, b <= {MAX_SLOPE})",
                self.intercept, self.slope
            ));
        }
        if self.pairs < MIN_PAIRS || self.events > self.pairs {
            return Err(format!(
                "it must come from at least {MIN_PAIRS} pairs, its lows among them ({} of {})",
                self.events, self.pairs
            ));
        }
        if self.least_slope() <= 0.0 {
            return Err(format!(
                "its slope {:.3} less {BAND_Z:.3} standard errors is not positive: the map would not keep the figures' order",
                self.slope
            ));
        }
        Ok(())
    }

    /// The figure shown for the model's chance `p` (a chance below [`P_FLOOR`] is shown as the
    /// floor's).
    pub fn apply(&self, p: f64) -> f64 {
        if p >= 1.0 {
            return 1.0;
        }
        sigmoid(self.eta(logit(p)))
    }

    /// The model's chance whose shown figure is `q`: the largest `p` with `apply(p) <= q`, by
    /// bisection on the logit (the map is increasing), to 1e-10 in the logit; 0 when even the
    /// floor's figure is above `q`.
    pub fn inverse(&self, q: f64) -> f64 {
        if q <= 0.0 {
            return 0.0;
        }
        if q >= 1.0 {
            return 1.0;
        }
        let target = logit(q);
        let (mut lo, mut hi) = (logit(0.0), logit(1.0));
        if self.eta(lo) > target {
            return 0.0;
        }
        if self.eta(hi) <= target {
            return 1.0 - P_FLOOR;
        }
        while hi - lo > 1e-10 {
            let mid = 0.5 * (lo + hi);
            if self.eta(mid) <= target { lo = mid } else { hi = mid }
        }
        sigmoid(lo)
    }

    /// The map of `cases` (the model's chance, whether the reading fell below): the MAP fit by
    /// Newton's method with step halving; `None` when the fit is not strictly increasing at its
    /// band ([`Self::check`]) or there are no cases.
    ///
    /// With fewer than [`MIN_SLOPE_EVENTS`] lows the slope is held at 1 and the intercept alone
    /// is fitted (the odds scaled); with more, a fitted slope above [`MAX_FITTED_SLOPE`] is
    /// held there and the intercept refitted, the band keeping both parameters' covariance
    /// (module docs, "Why the slope is bounded").
    pub fn fit(cases: &[(f64, bool)]) -> Option<LogisticMap> {
        if cases.is_empty() {
            return None;
        }
        let xs: Vec<(f64, f64)> = cases.iter().map(|&(p, y)| (logit(p), if y { 1.0 } else { 0.0 })).collect();
        let events = cases.iter().filter(|c| c.1).count();
        let fit = Posterior { xs: &xs };
        let (a, b, covariance) = if events < MIN_SLOPE_EVENTS {
            let (a, _) = fit.newton(0.0, 1.0, false)?;
            let (_, [haa, _, _]) = fit.derivatives(a, 1.0);
            (a, 1.0, [1.0 / haa, 0.0, 0.0])
        } else {
            let (mut a, mut b) = fit.newton(0.0, 1.0, true)?;
            if b > MAX_FITTED_SLOPE {
                // The posterior is convex: with the slope bounded its maximum lies on the bound.
                (a, b) = fit.newton(a, MAX_FITTED_SLOPE, false)?;
            }
            let (_, [haa, hab, hbb]) = fit.derivatives(a, b);
            let det = haa * hbb - hab * hab;
            (a, b, [hbb / det, -hab / det, haa / det])
        };
        let map = LogisticMap { intercept: a, slope: b, covariance, pairs: cases.len(), events };
        map.check().ok().map(|_| map)
    }
}

/// Fewest lows below a threshold from which a map's slope is fitted: with fewer, the slope is
/// held at 1 (the map scales the odds). With no low at all, the two-parameter fit's band at
/// the figures shown is the prior's, not the ward's (module docs).
pub const MIN_SLOPE_EVENTS: usize = 20;

/// The largest slope a fitted map may take: a map may narrow the figures' spread on the logit
/// (the model's largest figures over-state more than its smallest), never widen it.
pub const MAX_FITTED_SLOPE: f64 = 1.0;

/// The negative log-posterior of a map on its cases (logit, outcome): the logistic's
/// log-likelihood and the weak prior on the identity.
struct Posterior<'a> {
    xs: &'a [(f64, f64)],
}

impl Posterior<'_> {
    const PRECISION: (f64, f64) =
        (1.0 / (PRIOR_SD_INTERCEPT * PRIOR_SD_INTERCEPT), 1.0 / (PRIOR_SD_SLOPE * PRIOR_SD_SLOPE));

    /// The sum of log(1 + e^eta) - y eta, plus the prior.
    fn objective(&self, a: f64, b: f64) -> f64 {
        let (pa, pb) = Self::PRECISION;
        let data: f64 = self
            .xs
            .iter()
            .map(|&(x, y)| {
                let eta = a + b * x;
                // log(1 + e^eta), stable both ways.
                eta.max(0.0) + (-eta.abs()).exp().ln_1p() - y * eta
            })
            .sum();
        data + 0.5 * pa * a * a + 0.5 * pb * (b - 1.0) * (b - 1.0)
    }

    /// The gradient and the Hessian `[h_aa, h_ab, h_bb]`.
    fn derivatives(&self, a: f64, b: f64) -> ([f64; 2], [f64; 3]) {
        let (pa, pb) = Self::PRECISION;
        let (mut g, mut h) = ([pa * a, pb * (b - 1.0)], [pa, 0.0, pb]);
        for &(x, y) in self.xs {
            let s = sigmoid(a + b * x);
            let w = s * (1.0 - s);
            g[0] += s - y;
            g[1] += (s - y) * x;
            h[0] += w;
            h[1] += w * x;
            h[2] += w * x * x;
        }
        (g, h)
    }

    /// Newton's method with step halving from `(a, b)`; the slope moves only when
    /// `slope_free`. `None` when the Hessian is not positive definite.
    fn newton(&self, mut a: f64, mut b: f64, slope_free: bool) -> Option<(f64, f64)> {
        let mut f = self.objective(a, b);
        for _ in 0..100 {
            let (g, [haa, hab, hbb]) = self.derivatives(a, b);
            let (da, db) = if slope_free {
                let det = haa * hbb - hab * hab;
                if det <= 0.0 || !det.is_finite() {
                    return None;
                }
                ((hbb * g[0] - hab * g[1]) / det, (haa * g[1] - hab * g[0]) / det)
            } else {
                if haa <= 0.0 || !haa.is_finite() {
                    return None;
                }
                (g[0] / haa, 0.0)
            };
            let mut step = 1.0;
            let mut moved = false;
            while step > 1e-8 {
                let (na, nb) = (a - step * da, b - step * db);
                let nf = self.objective(na, nb);
                if nf <= f {
                    (a, b, f, moved) = (na, nb, nf, true);
                    break;
                }
                step *= 0.5;
            }
            if !moved || (da.abs() + db.abs()) * step < 1e-10 {
                break;
            }
        }
        Some((a, b))
    }
}

/// The maps of both thresholds; a threshold whose figures the spread alone brought to the
/// outcomes has none.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Recalibration {
    /// The map of P(BG < 70 mg/dL).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub below_70: Option<LogisticMap>,
    /// The map of P(BG < 80 mg/dL).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub below_80: Option<LogisticMap>,
}

impl Recalibration {
    /// The map for a chance below `limit_mg_dl`: the 70's at 70 mg/dL, the 80's at 80 (the
    /// constraint's limit is 80 by default); none at a limit it was not fitted on (the
    /// settings check refuses a map with such a constraint limit).
    pub fn for_limit(&self, limit_mg_dl: f64) -> Option<&LogisticMap> {
        if (limit_mg_dl - 70.0).abs() < 1e-9 {
            self.below_70.as_ref()
        } else if (limit_mg_dl - 80.0).abs() < 1e-9 {
            self.below_80.as_ref()
        } else {
            None
        }
    }

    /// The shown figure of the model's chance `p` below `limit_mg_dl`.
    pub fn apply(&self, limit_mg_dl: f64, p: f64) -> f64 {
        self.for_limit(limit_mg_dl).map_or(p, |m| m.apply(p))
    }

    /// The model's chance whose shown figure below `limit_mg_dl` is `q`.
    pub fn inverse(&self, limit_mg_dl: f64, q: f64) -> f64 {
        self.for_limit(limit_mg_dl).map_or(q, |m| m.inverse(q))
    }

    /// Refuses a map that cannot be used, naming it.
    pub fn check(&self) -> Result<(), String> {
        for (name, map) in [("below_70", &self.below_70), ("below_80", &self.below_80)] {
            if let Some(m) = map {
                m.check().map_err(|e| format!("{name}: {e}"))?;
            }
        }
        Ok(())
    }

    /// True when neither threshold has a map.
    pub fn is_identity(&self) -> bool {
        self.below_70.is_none() && self.below_80.is_none()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Figures spread over 0.1%-30%, outcomes drawn at `truth(p)`.
    fn draws(n: usize, seed: u64, truth: impl Fn(f64) -> f64) -> Vec<(f64, bool)> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                let p = sigmoid(rng.random_range(-7.0..-0.85));
                (p, rng.random::<f64>() < truth(p))
            })
            .collect()
    }

    #[test]
    fn a_planted_over_statement_is_recovered_and_the_band_lies_above_the_fit() {
        // The truth: logit(q) = -1 + 0.8 logit(p): figures above 0.7% over-state.
        let (a, b) = (-1.0, 0.8);
        let cases = draws(20_000, 3, |p| sigmoid(a + b * logit(p)));
        let m = LogisticMap::fit(&cases).unwrap();
        let (sa, sb) = (m.covariance[0].sqrt(), m.covariance[2].sqrt());
        assert!((m.intercept - a).abs() < 3.0 * sa, "{m:?}");
        assert!((m.slope - b).abs() < 3.0 * sb, "{m:?}");
        for p in [0.005, 0.02, 0.1, 0.3] {
            let point = sigmoid(m.intercept + m.slope * logit(p));
            assert!(m.apply(p) > point, "{p}");
            // Above the truth by little (the truth lowers figures above 0.7%, raises those below).
            let truth = sigmoid(a + b * logit(p));
            assert!(m.apply(p) >= 0.95 * truth && m.apply(p) < 1.3 * truth + 0.002, "{p} {} {truth}", m.apply(p));
        }
    }

    #[test]
    fn a_slope_is_fitted_only_from_enough_lows_and_never_stretches_the_figures() {
        // The truth stretches the figures (slope 1.5): the map keeps slope 1 with the intercept
        // refitted and its band. It shows more than follows below the figures where the lows
        // are, and less at the top: the rule's known cost, bounded here by band of figures.
        let (a, b) = (1.0, 1.5);
        let truth = |p: f64| sigmoid(a + b * logit(p));
        let m = LogisticMap::fit(&draws(20_000, 9, truth)).unwrap();
        assert!((m.slope - MAX_FITTED_SLOPE).abs() < 1e-12 && m.events >= MIN_SLOPE_EVENTS, "{m:?}");
        for p in [0.003, 0.01, 0.03, 0.05] {
            assert!(m.apply(p) > truth(p), "{p} {} {}", m.apply(p), truth(p));
        }
        let check = draws(400_000, 10, truth);
        for (from, to, least) in [(0.05, 0.1, 0.95), (0.1, 0.2, 0.85), (0.2, 0.3, 0.75)] {
            let band: Vec<&(f64, bool)> = check.iter().filter(|c| (from..to).contains(&c.0)).collect();
            let shown = band.iter().map(|c| m.apply(c.0)).sum::<f64>() / band.len() as f64;
            let seen = band.iter().filter(|c| c.1).count() as f64 / band.len() as f64;
            println!("figures of {from}-{to}: {shown:.4} shown, {seen:.4} seen");
            assert!(shown >= least * seen, "{from}-{to}: {shown} {seen}");
        }
        // No low among 10,000 figures of 1%: the odds are scaled (slope 1, no slope variance)
        // to about the rule of three's 0.0003.
        let none = vec![(0.01, false); 10_000];
        let m = LogisticMap::fit(&none).unwrap();
        assert!((m.slope - 1.0).abs() < 1e-15 && m.covariance[1..] == [0.0, 0.0] && m.events == 0, "{m:?}");
        assert!((2e-4..6e-4).contains(&m.apply(0.01)), "{}", m.apply(0.01));
        assert!(m.apply(0.001) < m.apply(0.01) && m.check().is_ok());
        // Below 20 lows a map is never refused for its order: outcomes unrelated to the figures
        // (about 10 lows in 2,000 at 0.5% whatever the figure) get the odds scaled, where the
        // same with 40 lows is refused (`a_map_that_would_reverse_the_order_is_refused`).
        let flat = draws(2_000, 11, |_| 0.005);
        let m = LogisticMap::fit(&flat).unwrap();
        assert!(m.events < MIN_SLOPE_EVENTS && (m.slope - 1.0).abs() < 1e-15, "{m:?}");
    }

    #[test]
    fn calibrated_figures_keep_nearly_the_identity_and_few_lows_keep_the_figure_up() {
        let m = LogisticMap::fit(&draws(20_000, 4, |p| p)).unwrap();
        for p in [0.01, 0.05, 0.2] {
            assert!(m.apply(p) >= 0.9 * p && m.apply(p) < 1.4 * p, "{p} {}", m.apply(p));
        }
        // 300 pairs of a ward whose figures over-state 3x: the band keeps the figure near what
        // was shown rather than trusting a few events.
        let few = draws(300, 5, |p| p / 3.0);
        let m = LogisticMap::fit(&few).unwrap();
        let many = LogisticMap::fit(&draws(30_000, 5, |p| p / 3.0)).unwrap();
        assert!(m.apply(0.1) > many.apply(0.1), "{} {}", m.apply(0.1), many.apply(0.1));
    }

    #[test]
    fn the_map_is_increasing_and_its_inverse_undoes_it() {
        let m = LogisticMap::fit(&draws(5_000, 6, |p| 0.5 * p)).unwrap();
        let mut last = 0.0;
        for k in 1..2000 {
            let p = k as f64 / 2000.0;
            let q = m.apply(p);
            assert!(q > last, "{p}");
            last = q;
            let back = m.inverse(q);
            assert!((back - p).abs() < 1e-7 * p.max(1e-3), "{p} {back}");
            assert!(m.apply(back) <= q + 1e-15);
        }
        assert!(m.apply(1.0) >= 1.0 && m.inverse(0.0) <= 0.0 && m.inverse(1.0) >= 1.0);
        // Below the floor every chance is shown as the floor's, a small positive figure, and a
        // figure below that is no model chance's.
        let floor = m.apply(P_FLOOR);
        assert!(floor > 0.0 && floor < 0.01 && (m.apply(0.0) - floor).abs() < 1e-15, "{floor}");
        assert!(m.inverse(0.5 * floor) <= 0.0);
    }

    #[test]
    fn a_map_that_would_reverse_the_order_is_refused() {
        let m = LogisticMap { intercept: 0.0, slope: 0.1, covariance: [0.1, 0.0, 0.04], pairs: 100, events: 1 };
        assert!(m.check().unwrap_err().contains("order"));
        // A hand-written map that would switch the constraint off, or one from a handful of
        // pairs, is refused too.
        let sure = LogisticMap { slope: 1.0, covariance: [0.0; 3], ..m };
        sure.check().unwrap();
        assert!(LogisticMap { intercept: -30.0, ..sure }.check().unwrap_err().contains("intercept"));
        assert!(LogisticMap { slope: 9.0, ..sure }.check().unwrap_err().contains("slope"));
        assert!(LogisticMap { pairs: 5, ..sure }.check().unwrap_err().contains("pairs"));
        let bad = LogisticMap { covariance: [f64::NAN, 0.0, 0.0], slope: 1.0, ..m };
        assert!(bad.check().is_err());
        // Outcomes unrelated to the figures: no increasing map is confirmed.
        let flat = draws(2_000, 7, |_| 0.02);
        assert!(LogisticMap::fit(&flat).is_none());
        assert!(LogisticMap::fit(&[]).is_none());
        let r = Recalibration { below_70: None, below_80: Some(m) };
        assert!(r.check().unwrap_err().starts_with("below_80"));
    }

    #[test]
    fn each_limit_takes_its_own_threshold_map() {
        let half = LogisticMap::fit(&draws(20_000, 8, |p| 0.5 * p)).unwrap();
        let r = Recalibration { below_70: None, below_80: Some(half) };
        assert!((r.apply(70.0, 0.1) - 0.1).abs() < 1e-15);
        assert!(r.for_limit(100.0).is_none() && r.for_limit(75.0).is_none());
        assert!((r.apply(80.0, 0.1) - half.apply(0.1)).abs() < 1e-15);
        assert!((r.inverse(80.0, 0.05) - half.inverse(0.05)).abs() < 1e-15);
        assert!((r.inverse(70.0, 0.05) - 0.05).abs() < 1e-15);
        assert!(Recalibration::default().is_identity());
    }
}
