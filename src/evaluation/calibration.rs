//! Learning the drift of insulin sensitivity from the ward's own data (`risk-aware.md` R3).
//!
//! The risk figures and the chance constraint average the forecast over ln beta with variance
//! `e(t)^2 = kappa se^2 + omega^2 (T_eff + t)` ([`crate::control::Outlook`]). `omega` is a
//! belief about how fast sensitivity moves, `kappa` how much of the fit's uncertainty about
//! beta shows in a forecast that varies beta alone; here both are chosen from data ([`Spread`]).
//!
//! A *pair* is a decision's window and the next BG read of the same patient after it, with the
//! insulin and feed actually given in between, read from a later window of that patient
//! ([`pairs`]). For each pair the forecast mixture at the reading's time is built once
//! ([`PairForecast`]): 20 normal components, one per Gauss-Hermite node of ln beta. Its
//! predictive log-likelihood is then a cheap function of `(omega, kappa)`, maximised by grids
//! and golden-section searches ([`fit_spread`]). [`assess`] gives what a reader checks: the
//! probability-integral-transform histogram with its Kolmogorov-Smirnov test against the
//! uniform, and the at-check reliability tables of P(BG < 70) and P(BG < 80) with 95% binomial
//! intervals.
//!
//! Everything here is arithmetic on windows: no files, no store, no clock.

use std::collections::BTreeMap;

use rayon::prelude::*;
use serde::Serialize;
use statrs::distribution::{Binomial, DiscreteCDF};

use super::stats::kolmogorov_cdf;
use crate::advice::{AdviceSettings, decide};
use crate::control::{
    LogisticMap, Outlook, Recalibration, RiskSettings, Side, SpreadMethod, gauss_hermite, normal_cdf,
};
use crate::model::{Params, StateEstimate, StepFunction, predict_state};
use crate::protocol::Charts;
use crate::window::Window;

/// A next reading further than this after the decision does not make a pair (h): the forecast
/// is about the next check, and a gap this long means the record is incomplete.
pub const MAX_PAIR_GAP_H: f64 = 6.0;

/// The omegas the search considers (per sqrt(hour)).
pub const OMEGA_RANGE: (f64, f64) = (0.0, 1.0);

/// The settings that spread the forecast, as `calibrate` fits them: over ln beta alone
/// (omega, kappa) or over the whole fit (omega, `covariance_scale`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Spread {
    /// omega (per sqrt(hour)).
    pub omega_per_sqrt_h: f64,
    /// kappa of the beta-only spread.
    pub se_scale: f64,
    /// `T_eff` (h), held.
    pub effective_age_h: f64,
    /// The share of the whole fit's posterior covariance (the whole fit's kappa).
    pub covariance_scale: f64,
    /// Whether the forecast carries the whole fit's spread: then a pair that holds the whole
    /// fit's values ([`PairForecast`]) is scored by them, and the others by the beta-only
    /// mixture.
    pub whole_fit: bool,
}

impl Spread {
    /// The spread of `settings`.
    pub fn of(settings: &RiskSettings) -> Self {
        Spread {
            omega_per_sqrt_h: settings.omega_per_sqrt_h,
            se_scale: settings.se_scale,
            effective_age_h: settings.effective_age_h,
            covariance_scale: settings.covariance_scale,
            whole_fit: settings.spread != SpreadMethod::BetaOnly,
        }
    }

    /// A beta-only spread.
    pub fn beta_only(omega_per_sqrt_h: f64, se_scale: f64, effective_age_h: f64) -> Self {
        Spread { omega_per_sqrt_h, se_scale, effective_age_h, covariance_scale: 1.0, whole_fit: false }
    }
}

/// The omegas `calibrate` tries for the whole fit's spread (per sqrt(hour)): the posterior
/// carries the fit's own uncertainty, so the drift left to learn is small, and the grid is
/// finest there.
pub const WHOLE_FIT_OMEGAS: [f64; 14] =
    [0.0, 0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.08, 0.1, 0.125, 0.15, 0.2, 0.25, 0.3];

/// The shares of the whole fit's posterior covariance `calibrate` tries.
pub const WHOLE_FIT_SCALES: [f64; 7] = [0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 3.0];

/// The whole fit's spreads `calibrate` scores: every pair of [`WHOLE_FIT_OMEGAS`] and
/// [`WHOLE_FIT_SCALES`], then `(omega, covariance_scale)` of the settings in force, so that
/// the "before" is scored exactly.
pub fn whole_fit_grid(settings: &RiskSettings) -> Vec<(f64, f64)> {
    let mut grid: Vec<(f64, f64)> =
        WHOLE_FIT_OMEGAS.iter().flat_map(|&w| WHOLE_FIT_SCALES.iter().map(move |&k| (w, k))).collect();
    grid.push((settings.omega_per_sqrt_h, settings.covariance_scale));
    grid
}

/// One point of a pair's whole-fit values: the spread, and at the reading the log density, the
/// PIT value, P(BG < 70) and P(BG < 80).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct WholeFitValue {
    /// omega (per sqrt(hour)).
    pub omega_per_sqrt_h: f64,
    /// The share of the posterior covariance.
    pub covariance_scale: f64,
    /// The log of the forecast's density at the reading.
    pub log_density: f64,
    /// The forecast's P(BG < reading).
    pub pit: f64,
    /// The model's P(BG < 70) at the reading's time, as the shown figures take it.
    pub below_70: f64,
    /// The same below 80 mg/dL.
    pub below_80: f64,
}

/// The kappas the search considers.
pub const SE_SCALE_RANGE: (f64, f64) = (0.0, 2.0);

/// One decision's forecast of the next BG, ready to be evaluated for any spread.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PairForecast {
    /// Hours from the decision to the reading.
    pub t_h: f64,
    /// The reading (mg/dL).
    pub measured_mg_dl: f64,
    /// The mean without insulin at the reading (mg/dL).
    m0: f64,
    /// The fall of the mean per unit of beta under the insulin given.
    j: f64,
    /// The standard deviation for a known beta (mg/dL).
    sd: f64,
    /// The fitted beta.
    beta: f64,
    /// `se^2` of ln beta, as the fit gave it.
    se2: f64,
    /// 2 after a surprise (the controller doubles the variance of ln beta), else 1.
    factor: f64,
    /// With the whole fit's spread: the forecast over the whole fit's posterior (the insulin
    /// given, nutrition held, as the shown figures take it) at each spread of
    /// [`whole_fit_grid`].
    whole_fit: Option<Vec<WholeFitValue>>,
}

impl PairForecast {
    /// The standard deviation of ln beta at the reading.
    fn e(&self, s: Spread) -> f64 {
        let w = s.omega_per_sqrt_h;
        (self.factor * (s.se_scale * self.se2 + w * w * (s.effective_age_h + self.t_h))).max(0.0).sqrt()
    }

    fn component_mean(&self, e: f64, x: f64) -> f64 {
        self.m0 - self.beta * (e * x).exp() * self.j
    }

    /// Whether the pair holds the whole fit's forecast (its decision carried the whole fit's
    /// spread).
    pub fn has_whole_fit(&self) -> bool {
        self.whole_fit.is_some()
    }

    /// The whole fit's values at `spread`'s point of the grid (the grid holds every spread
    /// `calibrate` scores) when the spread is the whole fit's and the pair has them; None for a
    /// spread off the grid.
    fn whole_fit_at(&self, spread: Spread) -> Option<&WholeFitValue> {
        let values = self.whole_fit.as_ref().filter(|_| spread.whole_fit)?;
        values.iter().find(|v| {
            (v.omega_per_sqrt_h - spread.omega_per_sqrt_h).abs() < 1e-12
                && (v.covariance_scale - spread.covariance_scale).abs() < 1e-12
        })
    }

    /// The model's figure `P(BG < limit)` at the reading (70 or 80 mg/dL): the whole fit's
    /// when the spread is the whole fit's and the decision carried it, else the mixture's.
    pub fn figure(&self, limit: f64, spread: Spread) -> f64 {
        match self.whole_fit_at(spread) {
            Some(v) if (limit - 70.0).abs() < 1e-9 => v.below_70,
            Some(v) if (limit - 80.0).abs() < 1e-9 => v.below_80,
            _ => self.cdf(limit, spread),
        }
    }

    /// The forecast's `P(BG < reading)`: the probability integral transform.
    pub fn pit(&self, spread: Spread) -> f64 {
        self.whole_fit_at(spread).map_or_else(|| self.cdf(self.measured_mg_dl, spread), |v| v.pit)
    }

    /// The log of the forecast's density at the reading: the whole fit's when the spread is
    /// the whole fit's and the pair has it, else the beta-only mixture's ([`Self::log_density`]).
    pub fn score(&self, spread: Spread) -> f64 {
        self.whole_fit_at(spread).map_or_else(|| self.log_density(spread), |v| v.log_density)
    }

    /// The forecast's `P(BG < y)` at the reading.
    pub fn cdf(&self, y: f64, spread: Spread) -> f64 {
        let e = self.e(spread);
        let sd = self.sd.max(1e-9);
        gauss_hermite()
            .iter()
            .map(|&(x, w)| w * normal_cdf((y - self.component_mean(e, x)) / sd))
            .sum::<f64>()
            .clamp(0.0, 1.0)
    }

    /// The log of the forecast's density at the measured value.
    ///
    /// The average over ln beta is taken on a fine rule (`density_rule`), not the 20 nodes
    /// of the risk figures: where the nodes' means lie further apart than the forecast's
    /// standard deviation, 20 normals make a comb whose density is near zero between its
    /// teeth, and a likelihood on it would prefer a too-small omega (it did, in this module's
    /// recovery test). The figures themselves are cumulative chances, which the 20 nodes give
    /// well.
    pub fn log_density(&self, spread: Spread) -> f64 {
        let e = self.e(spread);
        let sd = self.sd.max(1e-9);
        // log-sum-exp over the nodes, so that a reading far in a tail still counts.
        let terms: Vec<f64> = density_rule()
            .iter()
            .map(|&(x, w)| {
                let z = (self.measured_mg_dl - self.component_mean(e, x)) / sd;
                w.ln() - 0.5 * z * z
            })
            .collect();
        let top = terms.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let sum: f64 = terms.iter().map(|t| (t - top).exp()).sum();
        top + sum.ln() - sd.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln()
    }
}

/// A trapezoid rule for `E[f(xi)]`, `xi ~ N(0, 1)`, on 241 points over [-6, 6] (the mass
/// beyond is 2e-9), weights summing to 1: fine enough that the mixture's density is smooth for
/// any spread the search tries.
fn density_rule() -> &'static [(f64, f64)] {
    static RULE: std::sync::OnceLock<Vec<(f64, f64)>> = std::sync::OnceLock::new();
    RULE.get_or_init(|| {
        const K: usize = 240;
        let points: Vec<(f64, f64)> = (0..=K)
            .map(|k| {
                let x = -6.0 + 12.0 * k as f64 / K as f64;
                (x, (-0.5 * x * x).exp())
            })
            .collect();
        let total: f64 = points.iter().map(|p| p.1).sum();
        points.into_iter().map(|(x, w)| (x, w / total)).collect()
    })
}

/// How the windows turned into pairs.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct PairCounts {
    /// Windows read.
    pub windows: usize,
    /// Patients among them.
    pub patients: usize,
    /// Pairs made.
    pub pairs: usize,
    /// Windows with no later reading of the same patient within [`MAX_PAIR_GAP_H`].
    pub no_next_reading: usize,
    /// Windows on which the controller gave no advice (no forecast to check).
    pub no_advice: usize,
}

/// The pairs of `windows` (any order, any patients), with each decision made again under
/// `settings`: for each window, the first BG of the same patient read after its decision time,
/// found in the first later window that holds one; the insulin and nutrition between come from
/// that later window. Windows whose chart is not in `charts` count as without advice.
pub fn pairs(windows: &[Window], charts: &Charts, settings: &AdviceSettings) -> (Vec<PairForecast>, PairCounts) {
    let mut by_patient: BTreeMap<&str, Vec<&Window>> = BTreeMap::new();
    for w in windows {
        by_patient.entry(&w.patient_id).or_default().push(w);
    }
    let mut jobs: Vec<(&Window, &Window, f64, f64)> = Vec::new();
    let mut counts = PairCounts { windows: windows.len(), patients: by_patient.len(), ..PairCounts::default() };
    for course in by_patient.values_mut() {
        course.sort_by_key(|w| w.decision_time);
        for (k, a) in course.iter().enumerate() {
            let next = course[k + 1..].iter().find_map(|b| {
                let shift = (b.decision_time - a.decision_time).as_seconds_f64() / 3600.0;
                b.data
                    .glucose
                    .iter()
                    .map(|o| o.t_h + shift)
                    .zip(&b.data.glucose)
                    .find(|(t, _)| *t > 1e-9)
                    .map(|(t, o)| (*b, shift, t, o.glucose_mg_dl))
            });
            match next {
                Some((b, shift, t, y)) if t <= MAX_PAIR_GAP_H && shift <= crate::window::WINDOW_H => {
                    jobs.push((a, b, t, y));
                }
                _ => counts.no_next_reading += 1,
            }
        }
    }
    let made: Vec<Option<PairForecast>> =
        jobs.par_iter().map(|&(a, b, t, y)| pair_forecast(a, b, t, y, charts, settings)).collect();
    counts.no_advice = made.iter().filter(|p| p.is_none()).count();
    let out: Vec<PairForecast> = made.into_iter().flatten().collect();
    counts.pairs = out.len();
    (out, counts)
}

/// The forecast of decision `a` for the reading `y` at `t_h` after it, under the inputs that
/// window `b` (a later window of the same patient) records between.
fn pair_forecast(
    a: &Window,
    b: &Window,
    t_h: f64,
    y: f64,
    charts: &Charts,
    settings: &AdviceSettings,
) -> Option<PairForecast> {
    let chart = charts.get(&a.protocol_id)?;
    let decision = decide(a, chart, settings).ok()?;
    let advice = decision.controller.as_ref().ok()?;
    let (fit, estimate, se) = (decision.fit.as_ref()?, decision.estimate?, decision.se_ln_beta?);
    let shift = (b.decision_time - a.decision_time).as_seconds_f64() / 3600.0;
    // On b's axis, a's decision is at -shift and the reading at t_h - shift. The chart's
    // dextrose given at the decision is in b's nutrition when the record holds it.
    let (from, to) = (-shift, t_h - shift);
    let at = |p: &Params| predict_state(p, estimate, from, to, &b.data.insulin_u_per_h, &b.data.nutrition_mg_dl_per_h);
    let p = fit.params;
    let m0 = at(&Params { beta_mg_dl_per_u: 0.0, ..p });
    let m1 = at(&Params { beta_mg_dl_per_u: 1.0, ..p });
    let risk = settings.controller.risk_settings();
    let whole_fit = decision.whole_fit.as_ref().filter(|_| risk.spread != SpreadMethod::BetaOnly).map(|w| {
        // As the shown figures: from the estimate raised by the chart's dextrose, nutrition
        // held, the insulin that was given (on hours after the decision).
        let mut start = estimate;
        if let Some(g) = decision.chart.dextrose_g {
            start.mean_mg_dl += crate::units::dextrose_bolus_forecast_rise_mg_dl(g, a.weight_kg);
        }
        let nutrition = a.data.nutrition_mg_dl_per_h.value_at(0.0);
        let given = after(&b.data.insulin_u_per_h, from);
        whole_fit_grid(&risk)
            .into_iter()
            .filter_map(|(omega, scale)| {
                let at = RiskSettings { omega_per_sqrt_h: omega, covariance_scale: scale, ..risk };
                let outlook = Outlook::new(p, start, nutrition, se, Some(w), advice.surprise(), &at);
                whole_fit_value(&outlook, (omega, scale), &given, t_h, y)
            })
            .collect()
    });
    Some(PairForecast {
        t_h,
        measured_mg_dl: y,
        m0: m0.mean_mg_dl,
        j: m0.mean_mg_dl - m1.mean_mg_dl,
        sd: StateEstimate::sd_mg_dl(&m0),
        beta: p.beta_mg_dl_per_u,
        se2: se * se,
        factor: if advice.surprise() { 2.0 } else { 1.0 },
        whole_fit,
    })
}

/// The whole fit's forecast at `t_h` under `given` (on hours after the decision), scored at the
/// reading `y`, labelled with the settings' `(omega, covariance_scale)` that made `outlook`
/// (after a surprise the outlook carries twice their variances; the label stays the settings').
/// The figures are placed as the shown figure below 70 mg/dL is; the density and the PIT value
/// come from the same nodes of the nested posterior, and with importance sampling from points
/// placed for the reading itself (points placed for 70 mg/dL need not cover a reading far
/// above it).
pub fn whole_fit_value(
    outlook: &Outlook,
    (omega, scale): (f64, f64),
    given: &StepFunction,
    t_h: f64,
    y: f64,
) -> Option<WholeFitValue> {
    let joint = outlook.joint.as_ref()?;
    let placed = joint.placed_schedule(t_h, given, 70.0, Side::Below);
    let at_reading = (!placed.placed_for_every_rate()).then(|| joint.placed_schedule(t_h, given, y, Side::Below));
    let scored = at_reading.as_ref().unwrap_or(&placed);
    Some(WholeFitValue {
        omega_per_sqrt_h: omega,
        covariance_scale: scale,
        log_density: scored.log_density_at(y, 1.0),
        pit: scored.chance_at(y, 1.0),
        below_70: placed.chance(1.0),
        below_80: placed.chance_at(80.0, 1.0),
    })
}

/// `f` on hours after `from_h`.
fn after(f: &StepFunction, from_h: f64) -> StepFunction {
    StepFunction {
        initial: f.value_at(from_h),
        changes: f.changes.iter().filter(|c| c.0 > from_h).map(|&(t, v)| (t - from_h, v)).collect(),
    }
}

/// The predictive log-likelihood of the pairs under a spread ([`PairForecast::score`]).
pub fn log_likelihood(pairs: &[PairForecast], spread: Spread) -> f64 {
    pairs.par_iter().map(|p| p.score(spread)).sum()
}

/// The maximum of `f` on `[lo, hi]`: the best point of a grid of `steps`, then golden-section
/// search between its neighbours, to `tolerance`. Returns the point and its value.
fn maximise(f: impl Fn(f64) -> f64, lo: f64, hi: f64, steps: usize, tolerance: f64) -> (f64, f64) {
    let h = (hi - lo) / steps as f64;
    let best = (0..=steps).map(|k| lo + h * k as f64).map(|x| (x, f(x))).max_by(|a, b| a.1.total_cmp(&b.1));
    let (best, best_value) = best.unwrap_or((lo, f(lo)));
    let (mut a, mut b) = ((best - h).max(lo), (best + h).min(hi));
    let phi = 0.5 * (5f64.sqrt() - 1.0);
    let (mut c, mut d) = (b - phi * (b - a), a + phi * (b - a));
    let (mut fc, mut fd) = (f(c), f(d));
    while b - a > tolerance {
        if fc > fd {
            (b, d, fd) = (d, c, fc);
            c = b - phi * (b - a);
            fc = f(c);
        } else {
            (a, c, fc) = (c, d, fd);
            d = a + phi * (b - a);
            fd = f(d);
        }
    }
    let x = 0.5 * (a + b);
    let v = f(x);
    // The grid's best point stands when the search found nothing better (a maximum at an end).
    if v >= best_value { (x, v) } else { (best, best_value) }
}

/// The `omega` in [`OMEGA_RANGE`] with the largest predictive log-likelihood, kappa and `T_eff`
/// held: a grid of 0.1, then golden-section search, to 1e-4.
pub fn fit_omega(pairs: &[PairForecast], held: Spread) -> f64 {
    let ll = |w: f64| log_likelihood(pairs, Spread { omega_per_sqrt_h: w, ..held });
    maximise(ll, OMEGA_RANGE.0, OMEGA_RANGE.1, 10, 1e-4).0
}

/// `omega` and kappa with the largest predictive log-likelihood, `T_eff` held: for each kappa
/// the best omega ([`fit_omega`]); kappa by a grid of 0.2 on [`SE_SCALE_RANGE`], then
/// golden-section search, to 0.005.
pub fn fit_spread(pairs: &[PairForecast], effective_age_h: f64) -> Spread {
    let held = |k: f64| Spread::beta_only(0.0, k, effective_age_h);
    let profile = |k: f64| {
        let w = fit_omega(pairs, held(k));
        log_likelihood(pairs, Spread { omega_per_sqrt_h: w, ..held(k) })
    };
    let (k, _) = maximise(profile, SE_SCALE_RANGE.0, SE_SCALE_RANGE.1, 10, 0.005);
    Spread { omega_per_sqrt_h: fit_omega(pairs, held(k)), ..held(k) }
}

/// The whole fit's spread with the largest predictive log-likelihood among the points of
/// [`whole_fit_grid`] of `settings` (the beta-only part and `T_eff` held): a grid, not a
/// search, since each pair's values were computed at its points. Ties go to the earlier
/// point (smaller omega, then smaller share). A pair whose score is not finite at some point
/// (a reading the forecast gives no density, a failed evaluation) is left out of every point's
/// sum, so that one pair cannot decide; with no point finite the settings' own spread stands.
/// Returns the spread and how many pairs were left out.
pub fn fit_whole_fit_spread(pairs: &[PairForecast], settings: &RiskSettings) -> (Spread, usize) {
    let base = Spread { whole_fit: true, ..Spread::of(settings) };
    let spreads: Vec<Spread> = whole_fit_grid(settings)
        .into_iter()
        .map(|(w, k)| Spread { omega_per_sqrt_h: w, covariance_scale: k, ..base })
        .collect();
    let scored = |p: &PairForecast| spreads.iter().map(|&s| p.score(s)).collect::<Vec<f64>>();
    // One pass: each pair's scores, summed where all are finite, counted where not.
    let (totals, unscored) = pairs
        .par_iter()
        .map(|p| {
            let v = scored(p);
            if v.iter().all(|x| x.is_finite()) { (v, 0) } else { (vec![0.0; spreads.len()], 1) }
        })
        .reduce(
            || (vec![0.0; spreads.len()], 0),
            |a, b| (a.0.iter().zip(&b.0).map(|(x, y)| x + y).collect(), a.1 + b.1),
        );
    let best = spreads
        .iter()
        .zip(&totals)
        .filter(|(_, v)| v.is_finite())
        .fold(None::<(Spread, f64)>, |best, (&s, &v)| match best {
            Some((_, b)) if b >= v => best,
            _ => Some((s, v)),
        })
        .map_or(base, |b| b.0);
    (best, unscored)
}

/// One row of a reliability table: pairs whose predicted chance falls in one decile.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ReliabilityRow {
    /// Smallest and largest predicted chance in the decile.
    pub from: f64,
    /// See `from`.
    pub to: f64,
    /// Pairs in it.
    pub n: usize,
    /// The mean predicted chance.
    pub predicted: f64,
    /// The share observed below the limit.
    pub observed: f64,
    /// The 95% binomial interval of the observed share if the predictions were right
    /// (`Binomial(n, predicted)`'s 2.5% and 97.5% quantiles, over `n`).
    pub interval: (f64, f64),
}

impl ReliabilityRow {
    /// True when the observed share lies inside the interval.
    pub fn inside(&self) -> bool {
        self.observed >= self.interval.0 - 1e-12 && self.observed <= self.interval.1 + 1e-12
    }
}

/// Deciles (by rank) of `(predicted chance, observed)` and their reliability rows.
pub fn reliability(mut cases: Vec<(f64, bool)>) -> Vec<ReliabilityRow> {
    cases.sort_by(|a, b| a.0.total_cmp(&b.0));
    let n = cases.len();
    (0..10)
        .filter_map(|k| {
            let bin = &cases[k * n / 10..(k + 1) * n / 10];
            let m = bin.len();
            (m > 0).then(|| {
                let predicted = bin.iter().map(|c| c.0).sum::<f64>() / m as f64;
                let observed = bin.iter().filter(|c| c.1).count() as f64 / m as f64;
                ReliabilityRow {
                    from: bin[0].0,
                    to: bin[m - 1].0,
                    n: m,
                    predicted,
                    observed,
                    interval: binomial_interval(m, predicted),
                }
            })
        })
        .collect()
}

/// The 2.5% and 97.5% quantiles of `Binomial(n, p)`, as shares of `n`.
pub fn binomial_interval(n: usize, p: f64) -> (f64, f64) {
    let p = p.clamp(0.0, 1.0);
    if n == 0 {
        return (0.0, 1.0);
    }
    let Ok(b) = Binomial::new(p, n as u64) else {
        return (0.0, 1.0);
    };
    // The smallest count whose CDF reaches q, by bisection on the monotone CDF.
    let quantile = |q: f64| {
        let (mut lo, mut hi) = (0u64, n as u64);
        while lo < hi {
            let mid = lo + (hi - lo) / 2;
            if b.cdf(mid) >= q { hi = mid } else { lo = mid + 1 }
        }
        lo as f64 / n as f64
    };
    (quantile(0.025), quantile(0.975))
}

/// What a reader checks of one `omega`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Assessment {
    /// The drift assessed (per sqrt(hour)).
    pub omega_per_sqrt_h: f64,
    /// The share of the fit's se^2 assessed (kappa).
    pub se_scale: f64,
    /// The share of the whole fit's posterior covariance assessed, when the spread is the
    /// whole fit's.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub covariance_scale: Option<f64>,
    /// Mean predictive log-likelihood per pair.
    pub mean_log_likelihood: f64,
    /// Share of the PIT values in each tenth of [0, 1].
    pub pit_histogram: [f64; 10],
    /// Kolmogorov-Smirnov statistic of the PIT values against the uniform.
    pub ks_statistic: f64,
    /// Its p-value.
    pub ks_p_value: f64,
    /// Reliability of P(BG < 70) at the reading.
    pub reliability_70: Vec<ReliabilityRow>,
    /// Reliability of P(BG < 80) at the reading.
    pub reliability_80: Vec<ReliabilityRow>,
    /// True when the tables are of the figures through a ward's recalibration.
    pub recalibrated: bool,
    /// The mean figure and the observed share, P(BG < 70) then P(BG < 80) (R12).
    pub mean_predicted: [f64; 2],
    /// See `mean_predicted`.
    pub observed: [f64; 2],
    /// The pairs assessed.
    pub cases: usize,
}

impl Assessment {
    /// True when every decile with at least `min_cases` pairs of both tables lies inside its
    /// interval.
    pub fn reliable(&self, min_cases: usize) -> bool {
        self.reliability_70.iter().chain(&self.reliability_80).filter(|r| r.n >= min_cases).all(|r| r.inside())
    }

    /// R11's aim for P(BG < 70) and for P(BG < 80): [`one_sided`] of each table.
    pub fn one_sided(&self, min_cases: usize) -> [bool; 2] {
        [one_sided(&self.reliability_70, min_cases), one_sided(&self.reliability_80, min_cases)]
    }

    /// R12's aim for each threshold: the mean figure within [`MEAN_RATIO`] of the observed
    /// share; where nothing was observed below, the mean figure at most the 95% upper bound of
    /// a share with no events (3 / n, the rule of three).
    pub fn mean_within(&self) -> [bool; 2] {
        [0, 1].map(|k| {
            let (m, o) = (self.mean_predicted[k], self.observed[k]);
            if o <= 0.0 {
                m <= 3.0 / self.cases.max(1) as f64
            } else {
                (MEAN_RATIO.0..=MEAN_RATIO.1).contains(&(m / o))
            }
        })
    }
}

/// The range R12 accepts for the mean shown figure over the observed share.
pub const MEAN_RATIO: (f64, f64) = (0.67, 1.5);

/// R11's aim for one table: in every decile with at least `min_cases` pairs the observed share
/// is at most the upper end of the predicted's 95% binomial interval (a figure never
/// under-states), and the top decile predicts at most twice the observed share + 0.005.
pub fn one_sided(rows: &[ReliabilityRow], min_cases: usize) -> bool {
    let never_under = rows.iter().filter(|r| r.n >= min_cases).all(|r| r.observed <= r.interval.1 + 1e-12);
    let top_bounded = rows.last().is_none_or(|r| r.n < min_cases || r.predicted <= 2.0 * r.observed + 0.005);
    never_under && top_bounded
}

/// The PIT histogram, the KS test and the reliability tables of `pairs` under a spread; the
/// tables of the figures as shown, through `recalibration` when there is one.
pub fn assess(pairs: &[PairForecast], spread: Spread, recalibration: Option<&Recalibration>) -> Assessment {
    let n = pairs.len();
    let pit: Vec<f64> = pairs.par_iter().map(|p| p.pit(spread)).collect();
    let mut histogram = [0.0; 10];
    for &u in &pit {
        histogram[((u * 10.0) as usize).min(9)] += 1.0 / n.max(1) as f64;
    }
    let (ks_statistic, ks_p_value) = ks_uniform(pit);
    // Each limit's figures once: its mean figure and share, then its table.
    let summary = |limit: f64| {
        let c = shown_cases(pairs, limit, spread, recalibration);
        let n = c.len().max(1) as f64;
        let means = (c.iter().map(|c| c.0).sum::<f64>() / n, c.iter().filter(|c| c.1).count() as f64 / n);
        (means, reliability(c))
    };
    let (((m70, o70), reliability_70), ((m80, o80), reliability_80)) = (summary(70.0), summary(80.0));
    Assessment {
        omega_per_sqrt_h: spread.omega_per_sqrt_h,
        se_scale: spread.se_scale,
        covariance_scale: spread.whole_fit.then_some(spread.covariance_scale),
        mean_log_likelihood: log_likelihood(pairs, spread) / n.max(1) as f64,
        pit_histogram: histogram,
        ks_statistic,
        ks_p_value,
        reliability_70,
        reliability_80,
        recalibrated: recalibration.is_some_and(|r| !r.is_identity()),
        mean_predicted: [m70, m80],
        observed: [o70, o80],
        cases: n,
    }
}

/// Each pair's figure below `limit` as shown (through `recalibration`) and whether the reading
/// fell below.
pub fn shown_cases(
    pairs: &[PairForecast],
    limit: f64,
    spread: Spread,
    recalibration: Option<&Recalibration>,
) -> Vec<(f64, bool)> {
    pairs
        .par_iter()
        .map(|p| {
            let f = p.figure(limit, spread);
            (recalibration.map_or(f, |r| r.apply(limit, f)), p.measured_mg_dl < limit)
        })
        .collect()
}

/// Kolmogorov-Smirnov statistic and p-value of `u` against the uniform on [0, 1].
pub fn ks_uniform(mut u: Vec<f64>) -> (f64, f64) {
    let n = u.len();
    if n == 0 {
        return (f64::NAN, f64::NAN);
    }
    u.sort_by(f64::total_cmp);
    let nf = n as f64;
    let d = u
        .iter()
        .enumerate()
        .map(|(i, &v)| (v - i as f64 / nf).abs().max(((i + 1) as f64 / nf - v).abs()))
        .fold(0.0, f64::max);
    let root = nf.sqrt();
    (d, 1.0 - kolmogorov_cdf((root + 0.12 + 0.11 / root) * d))
}

/// The result of calibrating: the settings before and after, and both assessments.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Calibration {
    /// How the windows became pairs.
    pub counts: PairCounts,
    /// The settings in force before.
    pub before: RiskSettings,
    /// The same with the fitted omega and kappa, and the recalibration where they alone do not
    /// meet R11's aim.
    pub after: RiskSettings,
    /// The pairs under the old settings (their recalibration included).
    pub assessment_before: Assessment,
    /// The pairs under the fitted spread, without a recalibration.
    pub assessment_spread: Assessment,
    /// The pairs under the settings written: the fitted spread and the recalibration.
    pub assessment_after: Assessment,
    /// The pairs themselves, for further measurement ([`measure_candidates`]).
    #[serde(skip)]
    pub pairs: Vec<PairForecast>,
    /// Pairs left out of the whole fit's choice of spread ([`fit_whole_fit_spread`]).
    pub whole_fit_unscored: usize,
}

/// Deciles with fewer pairs than this do not count towards R11's aim.
pub const MIN_DECILE_CASES: usize = 30;

/// Pairs the windows, fits the spread with `T_eff` held (beta-only: omega and kappa
/// ([`fit_spread`]); the whole fit's: omega and `covariance_scale` on a grid
/// ([`fit_whole_fit_spread`])), then, for each threshold whose figures under that spread miss
/// R11's aim or R12's mean on the pairs, the logistic recalibration ([`LogisticMap::fit`]);
/// assesses the three. The decisions are made again under `settings` (whose controller's risk
/// settings are the "before").
pub fn calibrate(windows: &[Window], charts: &Charts, settings: &AdviceSettings) -> Calibration {
    let before = settings.controller.risk_settings();
    let (pairs, counts) = pairs(windows, charts, settings);
    let round = |x: f64| (x * 1e4).round() / 1e4;
    let mut whole_fit_unscored = 0;
    let spread_only = if before.spread == SpreadMethod::BetaOnly {
        let fitted = fit_spread(&pairs, before.effective_age_h);
        RiskSettings {
            omega_per_sqrt_h: round(fitted.omega_per_sqrt_h),
            se_scale: round(fitted.se_scale),
            recalibration: None,
            ..before
        }
    } else if pairs.iter().any(|p| p.whole_fit.is_some()) {
        let fitted;
        (fitted, whole_fit_unscored) = fit_whole_fit_spread(&pairs, &before);
        RiskSettings {
            omega_per_sqrt_h: fitted.omega_per_sqrt_h,
            covariance_scale: fitted.covariance_scale,
            recalibration: None,
            ..before
        }
    } else {
        RiskSettings { recalibration: None, ..before }
    };
    let spread = Spread::of(&spread_only);
    let assessment_spread = assess(&pairs, spread, None);
    let (r11, r12) = (assessment_spread.one_sided(MIN_DECILE_CASES), assessment_spread.mean_within());
    let (ok_70, ok_80) = (r11[0] && r12[0], r11[1] && r12[1]);
    let learn = |limit: f64, ok: bool| {
        if ok {
            return None;
        }
        LogisticMap::fit(&shown_cases(&pairs, limit, spread, None))
    };
    let learned = Recalibration { below_70: learn(70.0, ok_70), below_80: learn(80.0, ok_80) };
    let after = RiskSettings { recalibration: (!learned.is_identity()).then_some(learned), ..spread_only };
    Calibration {
        counts,
        before,
        after,
        assessment_before: assess(&pairs, Spread::of(&before), before.recalibration.as_ref()),
        assessment_spread,
        assessment_after: assess(&pairs, spread, after.recalibration.as_ref()),
        pairs,
        whole_fit_unscored,
    }
}

/// A change to the forecast's mean that `calibrate --candidates` measures for a spec decision
/// on R4 (the at-check reliability): none of these is used by the controller or the figures.
///
/// Measured on the trial's cohorts, the forecast's mean sits a few mg/dL low exactly where the
/// low figures come from: a forecast of 90-130 mg/dL after the insulin was cut is followed by a
/// reading about 5-6 mg/dL higher (MSG has no counter-regulation), while the same forecasts
/// under much insulin are about 2 mg/dL high. These candidates ask whether a correction learned
/// like omega would bring the top deciles inside their intervals.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum MeanCorrection {
    /// The forecast as the controller makes it.
    None,
    /// A constant `b` mg/dL added to every component's mean.
    Offset,
    /// `c (pivot - mean)` mg/dL added where the central mean is below `pivot` mg/dL: a rebound
    /// that grows as the forecast falls.
    Rebound {
        /// The pivot (mg/dL).
        below_mg_dl: f64,
    },
}

impl MeanCorrection {
    /// The candidates `calibrate --candidates` measures.
    pub const MEASURED: [MeanCorrection; 4] = [
        MeanCorrection::None,
        MeanCorrection::Offset,
        MeanCorrection::Rebound { below_mg_dl: 130.0 },
        MeanCorrection::Rebound { below_mg_dl: 150.0 },
    ];

    /// A short name for the report.
    pub fn label(&self) -> String {
        match self {
            MeanCorrection::None => "none".into(),
            MeanCorrection::Offset => "constant offset b".into(),
            MeanCorrection::Rebound { below_mg_dl } => format!("rebound c (below {below_mg_dl:.0} mg/dL)"),
        }
    }

    /// The search range of the correction's parameter.
    fn range(&self) -> (f64, f64) {
        match self {
            MeanCorrection::None => (0.0, 0.0),
            MeanCorrection::Offset => (-10.0, 10.0),
            MeanCorrection::Rebound { .. } => (0.0, 0.5),
        }
    }

    /// `pair` with its mean moved by the correction of parameter `x`.
    fn apply(&self, pair: &PairForecast, x: f64) -> PairForecast {
        let shift = match self {
            MeanCorrection::None => 0.0,
            MeanCorrection::Offset => x,
            MeanCorrection::Rebound { below_mg_dl } => x * (below_mg_dl - (pair.m0 - pair.beta * pair.j)).max(0.0),
        };
        // The candidates are of the beta-only mixture: a whole fit's own figures would not move.
        PairForecast { m0: pair.m0 + shift, whole_fit: None, ..pair.clone() }
    }
}

/// One candidate's measurement: its parameter, the spread refitted under it, and the
/// assessment of the corrected pairs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CandidateReport {
    /// The candidate.
    pub correction: MeanCorrection,
    /// Its fitted parameter (`b` in mg/dL, `c` per mg/dL; 0 for none).
    pub parameter: f64,
    /// The assessment under the corrected mean and the spread refitted with it.
    pub assessment: Assessment,
    /// Deciles with at least 30 cases outside their interval, P(BG < 70) and P(BG < 80).
    pub outside: (usize, usize),
}

/// The parameter of `correction` with the largest predictive log-likelihood under `held`: a
/// grid of 20 over its range, then golden-section search, to 1e-3.
pub fn fit_correction(pairs: &[PairForecast], correction: MeanCorrection, held: Spread) -> f64 {
    let (lo, hi) = correction.range();
    if hi <= lo {
        return 0.0;
    }
    let moved = |x: f64| pairs.iter().map(|p| correction.apply(p, x)).collect::<Vec<_>>();
    maximise(|x| log_likelihood(&moved(x), held), lo, hi, 20, 1e-3).0
}

/// Each of [`MeanCorrection::MEASURED`] fitted to `pairs` by predictive log-likelihood (its
/// parameter first, under the spread fitted without it; then the spread again under it) and
/// assessed on the same pairs: in-sample, one or two parameters on thousands of pairs.
pub fn measure_candidates(pairs: &[PairForecast], effective_age_h: f64) -> Vec<CandidateReport> {
    let plain = fit_spread(pairs, effective_age_h);
    MeanCorrection::MEASURED
        .iter()
        .map(|&correction| {
            let parameter = fit_correction(pairs, correction, plain);
            let corrected: Vec<PairForecast> = pairs.iter().map(|p| correction.apply(p, parameter)).collect();
            let assessment = assess(&corrected, fit_spread(&corrected, effective_age_h), None);
            let out = |rows: &[ReliabilityRow]| rows.iter().filter(|r| r.n >= 30 && !r.inside()).count();
            let outside = (out(&assessment.reliability_70), out(&assessment.reliability_80));
            CandidateReport { correction, parameter, assessment, outside }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn case(m0: f64, j: f64, sd: f64, beta: f64, se: f64, t_h: f64, y: f64) -> PairForecast {
        PairForecast { t_h, measured_mg_dl: y, m0, j, sd, beta, se2: se * se, factor: 1.0, whole_fit: None }
    }

    /// A 24 h MSG patient (exact Ornstein-Uhlenbeck steps of 15 min, BG every 1-2 h, the rate
    /// and feed changed every 2-6 h), fitted under the shipped population prior: the outlook's
    /// pieces at the window's end, or None when the fit or its posterior fails.
    fn fitted_window(
        rng: &mut rand_chacha::ChaCha8Rng,
    ) -> Option<(Params, StateEstimate, f64, f64, crate::control::joint::WholeFitPosterior)> {
        use crate::model::{
            EventGrid, FitSettings, Observation, PatientData, fit, nested_posterior, posterior_covariance,
        };
        use rand::Rng;
        use rand_distr::{Distribution, StandardNormal};
        let truth = Params {
            basal_glucose_mg_dl: rng.random_range(100.0..200.0),
            gamma_per_h: rng.random_range(0.15..1.0),
            sigma_mg_dl: rng.random_range(8.0..20.0),
            beta_mg_dl_per_u: rng.random_range(4.0..25.0),
        };
        let rate = |rng: &mut rand_chacha::ChaCha8Rng| (rng.random_range(0.5..6.0_f64) * 10.0).round() / 10.0;
        let (mut insulin, nutrition) =
            (StepFunction::constant(rate(rng)), StepFunction::constant(rng.random_range(10.0..70.0)));
        let mut t = rng.random_range(2.0..6.0);
        while t < 24.0 {
            insulin.changes.push((t, rate(rng)));
            t += rng.random_range(2.0..6.0);
        }
        let (mut g, mut t, mut next_bg): (f64, f64, f64) = (rng.random_range(130.0..200.0), 0.0, 0.0);
        let mut glucose = Vec::new();
        while t <= 24.0 + 1e-9 {
            if t + 1e-9 >= next_bg {
                glucose.push(Observation { t_h: t, glucose_mg_dl: g.max(20.0) });
                next_bg = t + [1.0, 1.5, 2.0][rng.random_range(0..3)];
            }
            let a = (-truth.gamma_per_h * 0.25).exp();
            let eq = truth.basal_glucose_mg_dl
                + (nutrition.value_at(t) - truth.beta_mg_dl_per_u * insulin.value_at(t)) / truth.gamma_per_h;
            let z: f64 = StandardNormal.sample(rng);
            g = eq + a * (g - eq) + truth.sigma_mg_dl * (1.0 - a * a).sqrt() * z;
            t += 0.25;
        }
        let last = *glucose.last()?;
        let (now, d) = (insulin.value_at(last.t_h), nutrition.value_at(last.t_h));
        let data = PatientData { glucose, insulin_u_per_h: insulin, nutrition_mg_dl_per_h: nutrition };
        let grid = EventGrid::new(&data);
        let prior = crate::model::population_prior().0;
        let f = fit(&grid, &FitSettings { prior: Some(prior), ..FitSettings::default() }).ok()?;
        let covariance = posterior_covariance(&grid, &f.params, Some(&prior))?;
        let nested = nested_posterior(&grid, &f.params, Some(&prior), &covariance)?;
        let start = StateEstimate { mean_mg_dl: last.glucose_mg_dl, var_mg2_dl2: 4.0 };
        let posterior =
            crate::control::joint::WholeFitPosterior { covariance, nested: Some(std::sync::Arc::new(nested)) };
        Some((f.params, start, d, now, posterior))
    }

    /// The shipped risk settings with the nested whole fit's spread at `(omega, share)`.
    fn nested_at(omega: f64, share: f64) -> RiskSettings {
        RiskSettings {
            spread: SpreadMethod::WholeFitNested,
            omega_per_sqrt_h: omega,
            covariance_scale: share,
            ..RiskSettings::default()
        }
    }

    #[test]
    fn the_whole_fits_forecast_density_integrates_to_one_and_to_its_chances() {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut checked = 0;
        while checked < 4 {
            let Some((params, start, d, now, posterior)) = fitted_window(&mut rng) else { continue };
            let given = StepFunction { initial: now, changes: vec![(0.5, 2.0 * now + 1.0)] };
            for (omega, share) in [(0.0, 1.0), (0.1, 2.0)] {
                let outlook = Outlook::new(params, start, d, 0.3, Some(&posterior), false, &nested_at(omega, share));
                let placed = outlook.joint.as_ref().unwrap().placed_schedule(2.0, &given, 70.0, Side::Below);
                // Trapezoid rule over [-800, 1200] mg/dL (the forecast's sd is tens of mg/dL).
                let (lo, hi, n) = (-800.0, 1200.0, 40_000);
                let h = (hi - lo) / n as f64;
                let (mut total, mut below) = (0.0, 0.0);
                let y0 = start.mean_mg_dl - 20.0;
                for k in 0..=n {
                    let y = lo + k as f64 * h;
                    let f = placed.log_density_at(y, 1.0).exp() * if k == 0 || k == n { 0.5 } else { 1.0 } * h;
                    total += f;
                    if y <= y0 {
                        below += f;
                    }
                }
                assert!((total - 1.0).abs() < 1e-6, "{total}");
                // The step at y0 costs half a cell of density at most.
                assert!((below - placed.chance_at(y0, 1.0)).abs() < 1e-3, "{below} vs {}", placed.chance_at(y0, 1.0));
                // The value scored for calibrate is the same forecast.
                let v = whole_fit_value(&outlook, (omega, share), &given, 2.0, y0).unwrap();
                assert!((v.pit - placed.chance_at(y0, 1.0)).abs() < 1e-12);
                assert!((v.below_70 - crate::control::chance_below(&outlook, &given, 2.0, 70.0)).abs() < 1e-12);
            }
            checked += 1;
        }
    }

    #[test]
    fn the_whole_fits_omega_and_covariance_share_are_recovered_from_draws_of_its_own_forecast() {
        // Readings drawn from the whole fit's forecast at a known spread (by inverting its
        // distribution function): the grid's best point is the truth or a neighbour, and the
        // shipped spread scores worse.
        use rand::{Rng, SeedableRng};
        let truth = nested_at(0.1, 2.0);
        let before = nested_at(0.0381, 1.0);
        let grid = whole_fit_grid(&before);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut pairs = Vec::new();
        while pairs.len() < 240 {
            let Some((params, start, d, now, posterior)) = fitted_window(&mut rng) else { continue };
            for t_h in [1.0, 2.0, 4.0] {
                let given = StepFunction::constant(rng.random_range(0.0..(2.0 * now + 2.0)));
                let outlook = Outlook::new(params, start, d, 0.3, Some(&posterior), false, &truth);
                let placed = outlook.joint.as_ref().unwrap().placed_schedule(t_h, &given, 70.0, Side::Below);
                let u: f64 = rng.random_range(0.0..1.0);
                let (mut lo, mut hi) = (-1000.0, 2000.0);
                for _ in 0..60 {
                    let mid = 0.5 * (lo + hi);
                    if placed.chance_at(mid, 1.0) < u { lo = mid } else { hi = mid }
                }
                let y = 0.5 * (lo + hi);
                let values = grid
                    .iter()
                    .map(|&(w, k)| {
                        let o = Outlook::new(params, start, d, 0.3, Some(&posterior), false, &nested_at(w, k));
                        whole_fit_value(&o, (w, k), &given, t_h, y).unwrap()
                    })
                    .collect();
                pairs.push(PairForecast { whole_fit: Some(values), ..case(y, 0.0, 10.0, 1.0, 0.0, t_h, y) });
            }
        }
        let (fitted, unscored) = fit_whole_fit_spread(&pairs, &before);
        assert_eq!(unscored, 0);
        let near = |x: f64, grid: &[f64], truth: f64| {
            let at = grid.iter().position(|g| (g - truth).abs() < 1e-12).unwrap();
            let (lo, hi) = (grid[at.saturating_sub(1)], grid[(at + 1).min(grid.len() - 1)]);
            (lo - 1e-12..=hi + 1e-12).contains(&x)
        };
        assert!(near(fitted.omega_per_sqrt_h, &WHOLE_FIT_OMEGAS, 0.1), "{fitted:?}");
        assert!(near(fitted.covariance_scale, &WHOLE_FIT_SCALES, 2.0), "{fitted:?}");
        assert!(log_likelihood(&pairs, fitted) > log_likelihood(&pairs, Spread::of(&before)) + 2.0);
        let a = assess(&pairs, fitted, None);
        assert!(a.ks_p_value > 0.01, "{a:?}");
        assert!(a.covariance_scale.is_some_and(|k| (k - fitted.covariance_scale).abs() < 1e-12));
        // A figure is of the spread asked for: the before's is the last point of each grid.
        let shown = pairs[0].figure(70.0, Spread::of(&before));
        assert!((shown - pairs[0].whole_fit.as_ref().unwrap().last().unwrap().below_70).abs() < 1e-15);
    }

    #[test]
    fn the_mixture_is_a_distribution() {
        let p = case(180.0, 20.0, 12.0, 2.0, 0.2, 1.0, 150.0);
        // The density integrates to 1 and its integral up to y is the CDF (trapezoid rule).
        let spread = Spread::beta_only(0.1, 1.0, 8.0);
        let (lo, hi, n) = (-1500.0, 500.0, 20_000);
        let h = (hi - lo) / n as f64;
        let mut total = 0.0;
        let mut below = 0.0;
        for k in 0..=n {
            let y = lo + k as f64 * h;
            let f = PairForecast { measured_mg_dl: y, ..p.clone() }.log_density(spread).exp();
            let wt = if k == 0 || k == n { 0.5 } else { 1.0 };
            total += wt * f * h;
            if y <= 150.0 {
                below += wt * f * h;
            }
        }
        assert!((total - 1.0).abs() < 1e-6, "{total}");
        assert!((below - p.cdf(150.0, spread)).abs() < 1e-3, "{below}");
    }

    #[test]
    fn with_beta_known_the_forecast_is_normal() {
        // se = 0 and omega = 0: one normal, mean m0 - beta J.
        let p = case(180.0, 20.0, 10.0, 2.0, 0.0, 1.0, 150.0);
        let s = Spread::beta_only(0.0, 1.0, 8.0);
        assert!((p.cdf(140.0, s) - 0.5).abs() < 1e-12);
        assert!((p.cdf(150.0, s) - 0.841_344_746_068_542_9).abs() < 1e-12);
        let expected = -0.5 * 1.0 - 10f64.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
        assert!((p.log_density(s) - expected).abs() < 1e-9);
        // kappa = 0 with omega = 0 leaves beta known whatever se is.
        let q = case(180.0, 20.0, 10.0, 2.0, 0.4, 1.0, 150.0);
        let known = Spread { se_scale: 0.0, ..s };
        assert!((q.cdf(150.0, known) - p.cdf(150.0, s)).abs() < 1e-12);
    }

    #[test]
    fn omega_and_kappa_are_recovered_from_draws_of_their_own_model() {
        // Readings drawn from the mixture with a known spread: the fit finds it again.
        use rand::{Rng, SeedableRng};
        use rand_distr::{Distribution, StandardNormal};
        let truth = Spread::beta_only(0.25, 0.5, 8.0);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let pairs: Vec<PairForecast> = (0..1500)
            .map(|_| {
                let t_h = [0.5, 1.0, 2.0][rng.random_range(0..3)];
                let beta = rng.random_range(1.0..6.0);
                let j = rng.random_range(2.0..12.0) * t_h;
                let se: f64 = rng.random_range(0.1..0.8);
                let sd = 6.0 + 6.0 * t_h;
                let mut p = case(200.0, j, sd, beta, se, t_h, 0.0);
                let e = p.e(truth);
                let xi: f64 = StandardNormal.sample(&mut rng);
                let noise: f64 = StandardNormal.sample(&mut rng);
                p.measured_mg_dl = p.m0 - beta * (e * xi).exp() * j + sd * noise;
                p
            })
            .collect();
        let fitted = fit_spread(&pairs, 8.0);
        assert!((fitted.omega_per_sqrt_h - truth.omega_per_sqrt_h).abs() < 0.04, "fitted {fitted:?}");
        assert!((fitted.se_scale - truth.se_scale).abs() < 0.25, "fitted {fitted:?}");
        let a = assess(&pairs, fitted, None);
        assert!(a.ks_p_value > 0.01, "{a:?}");
        assert!(a.reliable(30), "{a:?}");
        // Far too little spread is detectably wrong.
        let none = Spread::beta_only(0.0, 0.0, 8.0);
        assert!(assess(&pairs, none, None).ks_p_value < a.ks_p_value);
    }

    #[test]
    fn a_planted_offset_is_found_and_the_rebound_moves_only_low_forecasts() {
        // Draws from the forecast itself (beta known), then readings moved 4 mg/dL up: the
        // offset candidate finds about 4 (the standard error of a mean of 800 draws of sd 8 is
        // 0.28), and the moved pairs fit better.
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let normal = rand_distr::Normal::new(0.0, 1.0).unwrap();
        let pairs: Vec<PairForecast> = (0..800)
            .map(|k| {
                let m0 = 110.0 + (k % 7) as f64 * 10.0;
                let y = m0 - 20.0 + 8.0 * rand_distr::Distribution::sample(&normal, &mut rng) + 4.0;
                case(m0, 10.0, 8.0, 2.0, 0.0, 1.0, y)
            })
            .collect();
        let known = Spread::beta_only(0.0, 1.0, 0.0);
        let b = fit_correction(&pairs, MeanCorrection::Offset, known);
        assert!((b - 4.0).abs() < 0.8, "{b}");
        assert!(fit_correction(&pairs, MeanCorrection::None, known).abs() < 1e-12);
        let moved: Vec<PairForecast> = pairs.iter().map(|p| MeanCorrection::Offset.apply(p, b)).collect();
        assert!(log_likelihood(&moved, known) > log_likelihood(&pairs, known));
        let rebound = MeanCorrection::Rebound { below_mg_dl: 130.0 };
        let high = case(200.0, 10.0, 8.0, 2.0, 0.1, 1.0, 180.0);
        let low = case(120.0, 10.0, 8.0, 2.0, 0.1, 1.0, 100.0);
        assert_eq!(rebound.apply(&high, 0.2), high);
        assert!((rebound.apply(&low, 0.2).m0 - (120.0 + 0.2 * 30.0)).abs() < 1e-12);
    }

    /// Pairs whose readings come 8 mg/dL above a forecast that knows beta: the low figures
    /// over-state, as MSG's do on a patient with a rebound below 90.
    fn over_stating(n: usize, seed: u64) -> Vec<PairForecast> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let normal = rand_distr::Normal::new(0.0, 1.0).unwrap();
        (0..n)
            .map(|k| {
                let m0 = 95.0 + (k % 9) as f64 * 6.0;
                let y = m0 + 8.0 + 12.0 * rand_distr::Distribution::sample(&normal, &mut rng);
                case(m0 + 20.0, 10.0, 12.0, 2.0, 0.0, 1.0, y)
            })
            .collect()
    }

    #[test]
    fn a_learned_map_brings_over_stating_figures_to_held_out_outcomes_without_under_stating() {
        let known = Spread::beta_only(0.0, 1.0, 0.0);
        let (train, held) = (over_stating(6000, 11), over_stating(6000, 12));
        let plain = assess(&held, known, None);
        let learn = |limit: f64| LogisticMap::fit(&shown_cases(&train, limit, known, None));
        let map = Recalibration { below_70: learn(70.0), below_80: learn(80.0) };
        let after = assess(&held, known, Some(&map));
        let ratio = |a: &Assessment| a.mean_predicted[1] / a.observed[1];
        println!(
            "held out: P(<80) mean shown / observed {:.4} / {:.4} before, {:.4} / {:.4} after; R11 {:?} -> {:?}",
            plain.mean_predicted[1],
            plain.observed[1],
            after.mean_predicted[1],
            after.observed[1],
            plain.one_sided(MIN_DECILE_CASES),
            after.one_sided(MIN_DECILE_CASES)
        );
        assert!(ratio(&plain) > 2.0, "{}", ratio(&plain));
        assert_eq!(plain.one_sided(MIN_DECILE_CASES), [false, false]);
        assert!((0.9..1.5).contains(&ratio(&after)), "{}", ratio(&after));
        assert_eq!(after.one_sided(MIN_DECILE_CASES), [true, true]);
        assert!(after.recalibrated && !plain.recalibrated);
        // The PIT and the likelihood are the model's, the map acts on the figures only.
        assert!(after.pit_histogram.iter().zip(&plain.pit_histogram).all(|(a, b)| (a - b).abs() < 1e-15));
    }

    #[test]
    fn the_one_sided_aim_refuses_an_under_statement_and_a_top_decile_twice_too_high() {
        let row = |predicted: f64, observed: f64| ReliabilityRow {
            from: predicted,
            to: predicted,
            n: 400,
            predicted,
            observed,
            interval: binomial_interval(400, predicted),
        };
        assert!(one_sided(&[row(0.01, 0.01), row(0.05, 0.04)], 30));
        // Under-stated: 0.09 observed where 0.05 was shown (the interval ends near 0.0725).
        assert!(!one_sided(&[row(0.01, 0.01), row(0.05, 0.09)], 30));
        // The top decile at 0.05 where 0.02 followed: more than 2x + 0.005.
        assert!(!one_sided(&[row(0.01, 0.01), row(0.05, 0.02)], 30));
        assert!(one_sided(&[row(0.01, 0.01), row(0.045, 0.02)], 30));
        // Deciles of fewer than 30 cases do not count.
        assert!(one_sided(&[ReliabilityRow { n: 10, ..row(0.05, 0.5) }], 30));
    }

    #[test]
    fn with_no_low_seen_the_mean_figure_must_stay_below_the_rule_of_three() {
        let known = Spread::beta_only(0.0, 1.0, 0.0);
        // 1,000 pairs, every reading far above 80; figures of about 0.1% pass, 1% does not.
        let at = |m0: f64| (0..1000).map(|_| case(m0, 0.0, 10.0, 1.0, 0.0, 1.0, 200.0)).collect::<Vec<_>>();
        let small = assess(&at(111.0), known, None);
        let large = assess(&at(103.3), known, None);
        assert!(small.observed[1] <= 0.0 && small.mean_predicted[1] < 0.003, "{:?}", small.mean_predicted);
        assert!(large.mean_predicted[1] > 0.005, "{:?}", large.mean_predicted);
        assert!(small.mean_within()[1] && !large.mean_within()[1]);
    }

    #[test]
    fn binomial_intervals_hold_the_mean() {
        let (lo, hi) = binomial_interval(1000, 0.05);
        assert!(lo < 0.05 && hi > 0.05 && lo > 0.03 && hi < 0.07, "{lo} {hi}");
        assert_eq!(binomial_interval(100, 0.0), (0.0, 0.0));
    }

    #[test]
    fn ks_of_a_uniform_grid_is_small() {
        let u: Vec<f64> = (0..1000).map(|k| (k as f64 + 0.5) / 1000.0).collect();
        let (d, p) = ks_uniform(u);
        assert!(d < 0.001 && p > 0.99);
        let (_, p) = ks_uniform((0..1000).map(|k| (k as f64 / 1000.0).powi(2)).collect());
        assert!(p < 1e-6);
    }
}
