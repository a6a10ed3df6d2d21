//! Maximum-likelihood identification of the MSG parameters on box bounds.
//!
//! # Method: an exact profile over `gamma`
//!
//! For a fixed `gamma`, propagating measurement `y_j` through the segments of interval `j`
//! gives a mean that is linear in `(G_b, beta)`:
//!
//! ```text
//! mu_j  = A_j y_j + (1 - A_j) G_b + cd_j - beta ci_j,     A_j = exp(-gamma dt_j)
//! v_j   = sigma^2 w_j,                                     w_j = 1 - A_j^2
//! cd, ci: per segment  c <- a c + (1 - a) x / gamma   (x = d for cd, x = i for ci)
//! ```
//!
//! so the negative log-likelihood is
//! `0.5 sum ln(2 pi sigma^2 w_j) + S(G_b, beta) / (2 sigma^2)` with `S` a weighted sum of
//! squares, quadratic and convex in `(G_b, beta)`. For every `sigma` it increases with `S`, so
//! the bounded optimum over `(G_b, beta)` is the box-constrained weighted least squares (solved
//! exactly: interior point or the best of the four edges), and then
//! `sigma^2 = S / K` clipped to its bounds. What remains is a one-dimensional search over
//! `ln gamma`: a log-spaced grid finds the basins (24 h windows are short and the profile can
//! have several), and argmin's Brent method refines the best of them.
//!
//! This is a choice of ours beyond the spec's suggestion of "a profile over gamma": it makes the
//! fit exact in three of the four parameters, deterministic, and fast (tens of microseconds for a
//! typical window; see `benches/engine.rs`).

use argmin::core::{CostFunction, Error as ArgminError, Executor, State, TerminationReason, TerminationStatus};
use argmin::solver::brent::BrentOpt;
use serde::Serialize;

use super::{EventGrid, Params, neg_log_likelihood};

/// Box bounds of the fit, each `(low, high)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Bounds {
    /// `G_b` (mg/dL).
    pub basal_glucose_mg_dl: (f64, f64),
    /// `gamma` (1/h).
    pub gamma_per_h: (f64, f64),
    /// `sigma` (mg/dL).
    pub sigma_mg_dl: (f64, f64),
    /// `beta` (mg/dL per U); the lower bound keeps it away from zero, as the controller divides
    /// by it.
    pub beta_mg_dl_per_u: (f64, f64),
}

impl Default for Bounds {
    /// The spec's starting bounds: `G_b` in [40, 400], `gamma` in [0.01, 5], `sigma` in
    /// [1, 150], `beta` in [0.5, 200].
    fn default() -> Self {
        Self {
            basal_glucose_mg_dl: (40.0, 400.0),
            gamma_per_h: (0.01, 5.0),
            sigma_mg_dl: (1.0, 150.0),
            beta_mg_dl_per_u: (0.5, 200.0),
        }
    }
}

/// Everything the fit can be told.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FitSettings {
    /// Box bounds.
    pub bounds: Bounds,
    /// Brent iterations allowed per refined basin; a search cut short is reported as not
    /// converged.
    pub max_refine_iters: u64,
}

impl Default for FitSettings {
    fn default() -> Self {
        Self { bounds: Bounds::default(), max_refine_iters: 200 }
    }
}

impl From<Bounds> for FitSettings {
    fn from(bounds: Bounds) -> Self {
        Self { bounds, ..Self::default() }
    }
}

impl Bounds {
    fn is_valid(&self) -> bool {
        let ok = |(lo, hi): (f64, f64)| lo.is_finite() && hi.is_finite() && lo < hi;
        ok(self.basal_glucose_mg_dl)
            && ok(self.gamma_per_h)
            && self.gamma_per_h.0 > 0.0
            && ok(self.sigma_mg_dl)
            && self.sigma_mg_dl.0 > 0.0
            && ok(self.beta_mg_dl_per_u)
            && self.beta_mg_dl_per_u.0 > 0.0
    }
}

/// Why a fit could not be attempted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    /// The likelihood needs at least two measurements (one interval).
    #[error("the fit needs at least 2 glucose values, got {0}")]
    TooFewGlucoseValues(usize),
    /// Bounds that are not finite, empty, or not positive where they must be.
    #[error("invalid fit bounds")]
    InvalidBounds,
}

/// Identifiability warnings: the fit ran, but a parameter is poorly determined by the data.
#[derive(Debug, Clone, PartialEq)]
pub enum FitWarning {
    /// No non-zero insulin in the data: `beta` is not identifiable.
    NoInsulin,
    /// The nutrition rate never changes: `gamma` is weakly identified.
    NoNutritionChange,
    /// A parameter ended at (within 0.1% of the range of) one of its bounds.
    AtBound {
        /// The parameter's name, as in the response.
        parameter: &'static str,
        /// The bound's value.
        bound: f64,
    },
    /// Fewer than three glucose values: four parameters from one or two intervals.
    FewGlucoseValues(usize),
}

impl FitWarning {
    /// Stable machine code.
    pub fn code(&self) -> &'static str {
        match self {
            FitWarning::NoInsulin => "beta_not_identifiable",
            FitWarning::NoNutritionChange => "gamma_weakly_identified",
            FitWarning::AtBound { .. } => "parameter_at_bound",
            FitWarning::FewGlucoseValues(_) => "too_few_glucose_values",
        }
    }

    /// Text for a clinician or an auditor.
    pub fn message(&self) -> String {
        match self {
            FitWarning::NoInsulin => {
                "no non-zero insulin in the window: beta (insulin effect) is not identifiable".into()
            }
            FitWarning::NoNutritionChange => {
                "the nutrition rate never changes in the window: gamma is weakly identified".into()
            }
            FitWarning::AtBound { parameter, bound } => format!("{parameter} is at its bound {bound}"),
            FitWarning::FewGlucoseValues(n) => format!("only {n} glucose values: the fit is poorly determined"),
        }
    }
}

/// The result of a fit.
#[derive(Debug, Clone, PartialEq)]
pub struct Fit {
    /// The maximum-likelihood parameters within the bounds.
    pub params: Params,
    /// Negative log-likelihood at `params`, conditioned on the first value.
    pub neg_log_likelihood: f64,
    /// Number of glucose values in the data.
    pub bg_values_used: usize,
    /// True when the search ended by its convergence criterion with a finite likelihood.
    pub converged: bool,
    /// Identifiability warnings.
    pub warnings: Vec<FitWarning>,
}

/// Number of log-spaced `gamma` values scanned before refinement; measured choice, see the
/// module docs of the tests (`fit_finds_the_global_optimum...`).
const GAMMA_GRID_POINTS: usize = 48;
/// How many of the grid's local minima are refined.
const BASINS_REFINED: usize = 3;

/// Fits the MSG model to the grid's glucose series by maximum likelihood within `bounds`.
///
/// # Examples
///
/// ```
/// use glycemic_cds::model::{fit, EventGrid, Observation, PatientData, StepFunction};
/// let data = PatientData {
///     glucose: [180.0, 170.0, 150.0, 160.0, 140.0].iter().enumerate()
///         .map(|(k, &g)| Observation { t_h: 2.0 * k as f64, glucose_mg_dl: g }).collect(),
///     insulin_u_per_h: StepFunction { initial: 2.0, changes: vec![(4.0, 4.0)] },
///     nutrition_mg_dl_per_h: StepFunction { initial: 60.0, changes: vec![(6.0, 30.0)] },
/// };
/// let fit = fit(&EventGrid::new(&data), &Default::default()).unwrap();
/// assert!(fit.neg_log_likelihood.is_finite());
/// ```
pub fn fit(grid: &EventGrid, settings: &FitSettings) -> Result<Fit, FitError> {
    let bounds = &settings.bounds;
    if !bounds.is_valid() {
        return Err(FitError::InvalidBounds);
    }
    let n_values = grid.observations;
    if grid.intervals.is_empty() {
        return Err(FitError::TooFewGlucoseValues(n_values));
    }
    let profile = Profile { grid, bounds };

    // Scan ln(gamma) on a grid.
    let (ln_lo, ln_hi) = (bounds.gamma_per_h.0.ln(), bounds.gamma_per_h.1.ln());
    let ln_grid: Vec<f64> =
        (0..GAMMA_GRID_POINTS).map(|k| ln_lo + (ln_hi - ln_lo) * k as f64 / (GAMMA_GRID_POINTS - 1) as f64).collect();
    let values: Vec<f64> = ln_grid.iter().map(|&x| profile.nll_at_ln_gamma(x)).collect();

    let mut best_ln_gamma = ln_grid[0];
    let mut best_nll = f64::INFINITY;
    for (&x, &v) in ln_grid.iter().zip(&values) {
        if v < best_nll {
            best_nll = v;
            best_ln_gamma = x;
        }
    }
    let mut converged = false;

    // Refine the best local minima of the scan with Brent's method on ln(gamma).
    let mut basins: Vec<usize> = (0..values.len())
        .filter(|&k| {
            let left = k == 0 || values[k] <= values[k - 1];
            let right = k + 1 == values.len() || values[k] <= values[k + 1];
            left && right && values[k].is_finite()
        })
        .collect();
    basins.sort_by(|&a, &b| values[a].total_cmp(&values[b]));
    for &k in basins.iter().take(BASINS_REFINED) {
        let lo = ln_grid[k.saturating_sub(1)];
        let hi = ln_grid[(k + 1).min(ln_grid.len() - 1)];
        if let Some((x, v, ok)) = refine(&profile, lo, hi, settings.max_refine_iters) {
            if v < best_nll {
                best_nll = v;
                best_ln_gamma = x;
                converged = ok;
            } else if (x - best_ln_gamma).abs() < 1e-6 || v <= best_nll + 1e-9 {
                // Brent agreed with (or matched) the best point found so far.
                converged |= ok;
            }
        }
    }
    // A scan minimum that sits on a bound is a converged answer on that bound.
    let at_scan_edge = (best_ln_gamma - ln_lo).abs() < 1e-12 || (best_ln_gamma - ln_hi).abs() < 1e-12;
    converged |= at_scan_edge && best_nll.is_finite();

    let gamma = best_ln_gamma.exp().clamp(bounds.gamma_per_h.0, bounds.gamma_per_h.1);
    let params = profile.params_at(gamma);
    // Report the likelihood by the direct algorithm, not the profiled algebra.
    let nll = neg_log_likelihood(grid, &params);
    let converged = converged && nll.is_finite();

    let mut warnings = Vec::new();
    if n_values < 3 {
        warnings.push(FitWarning::FewGlucoseValues(n_values));
    }
    if !grid.has_insulin() {
        warnings.push(FitWarning::NoInsulin);
    }
    if !grid.has_nutrition_change() {
        warnings.push(FitWarning::NoNutritionChange);
    }
    for (parameter, value, (lo, hi)) in [
        ("basal_glucose_mg_dl", params.basal_glucose_mg_dl, bounds.basal_glucose_mg_dl),
        ("gamma_per_h", params.gamma_per_h, bounds.gamma_per_h),
        ("sigma_mg_dl", params.sigma_mg_dl, bounds.sigma_mg_dl),
        ("beta_mg_dl_per_u", params.beta_mg_dl_per_u, bounds.beta_mg_dl_per_u),
    ] {
        let tol = 1e-3 * (hi - lo);
        if value - lo <= tol {
            warnings.push(FitWarning::AtBound { parameter, bound: lo });
        } else if hi - value <= tol {
            warnings.push(FitWarning::AtBound { parameter, bound: hi });
        }
    }

    Ok(Fit { params, neg_log_likelihood: nll, bg_values_used: n_values, converged, warnings })
}

/// Standard error of `ln beta` from the observed information: the numerical Hessian of the
/// exact negative log-likelihood at `params`, in the log parameters
/// `(ln G_b, ln gamma, ln sigma, ln beta)`, inverted; the square root of its `ln beta` entry,
/// clamped to [0, 1]. An information matrix that cannot be inverted, or gives no positive
/// variance, means the data say nothing about `beta`: 1.
///
/// Central differences with step 1e-4 in the logs. For each `gamma` the likelihood is a closed
/// form in the other three parameters (the sums of the profile), so the 33 evaluations need the
/// grid's exponentials at three values of `gamma` only.
pub fn ln_beta_standard_error(grid: &EventGrid, params: &Params) -> f64 {
    const H: f64 = 1e-4;
    const MAX: f64 = 1.0;
    let bounds = Bounds::default();
    let profile = Profile { grid, bounds: &bounds };
    let x0 = [
        params.basal_glucose_mg_dl.ln(),
        params.gamma_per_h.ln(),
        params.sigma_mg_dl.ln(),
        params.beta_mg_dl_per_u.ln(),
    ];
    if grid.intervals.is_empty() || x0.iter().any(|x| !x.is_finite()) {
        return MAX;
    }
    // Sums at gamma e^-H, gamma, gamma e^H.
    let sums: [Sums; 3] = [-1.0, 0.0, 1.0].map(|k| profile.sums((x0[1] + k * H).exp()));
    // f at x0 + H (steps): steps[1] (the gamma step) is -1, 0 or 1.
    let f = |steps: [f64; 4]| -> f64 {
        let s = &sums[(steps[1] as i32 + 1) as usize];
        let basal = (x0[0] + steps[0] * H).exp();
        let sigma2 = (2.0 * (x0[2] + steps[2] * H)).exp();
        let beta = (x0[3] + steps[3] * H).exp();
        s.half_ln_2pi_w + 0.5 * s.k * sigma2.ln() + 0.5 * sum_of_squares(s, basal, beta) / sigma2
    };
    let unit = |i: usize, v: f64| {
        let mut e = [0.0; 4];
        e[i] = v;
        e
    };
    let plus = |a: [f64; 4], b: [f64; 4]| [a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3]];
    let f0 = f([0.0; 4]);
    let mut hessian = nalgebra::Matrix4::<f64>::zeros();
    for i in 0..4 {
        hessian[(i, i)] = (f(unit(i, 1.0)) - 2.0 * f0 + f(unit(i, -1.0))) / (H * H);
        for j in 0..i {
            let v = (f(plus(unit(i, 1.0), unit(j, 1.0)))
                - f(plus(unit(i, 1.0), unit(j, -1.0)))
                - f(plus(unit(i, -1.0), unit(j, 1.0)))
                + f(plus(unit(i, -1.0), unit(j, -1.0))))
                / (4.0 * H * H);
            hessian[(i, j)] = v;
            hessian[(j, i)] = v;
        }
    }
    match hessian.try_inverse() {
        Some(inv) if inv[(3, 3)].is_finite() && inv[(3, 3)] > 0.0 => inv[(3, 3)].sqrt().clamp(0.0, MAX),
        _ => MAX,
    }
}

/// Brent's method on `ln gamma` over `[lo, hi]`: `(ln_gamma, nll, converged)`.
fn refine(profile: &Profile<'_>, lo: f64, hi: f64, max_iters: u64) -> Option<(f64, f64, bool)> {
    if hi <= lo {
        return None;
    }
    let solver = BrentOpt::new(lo, hi).set_tolerance(1.5e-8, 1e-9);
    // No timer: the engine never reads the clock.
    let result = Executor::new(*profile, solver).configure(|s| s.max_iters(max_iters)).timer(false).run().ok()?;
    let state = result.state();
    let x = state.get_best_param().copied()?;
    let v = state.get_best_cost();
    let ok =
        matches!(state.get_termination_status(), TerminationStatus::Terminated(TerminationReason::SolverConverged));
    v.is_finite().then_some((x, v, ok))
}

/// The likelihood profiled over `(G_b, beta, sigma)` as a function of `gamma`.
#[derive(Clone, Copy)]
struct Profile<'a> {
    grid: &'a EventGrid,
    bounds: &'a Bounds,
}

/// Weighted least-squares sums at one `gamma`.
struct Sums {
    /// `sum 0.5 ln(2 pi w_j)`.
    half_ln_2pi_w: f64,
    /// `[m11, m12, m22]`, `[b1, b2]`, `zz` of `S = zz - 2 b.theta + theta.M.theta`.
    m: [f64; 3],
    b: [f64; 2],
    zz: f64,
    k: f64,
}

impl CostFunction for Profile<'_> {
    type Param = f64;
    type Output = f64;

    fn cost(&self, ln_gamma: &f64) -> Result<f64, ArgminError> {
        Ok(self.nll_at_ln_gamma(*ln_gamma))
    }
}

impl Profile<'_> {
    fn nll_at_ln_gamma(&self, ln_gamma: f64) -> f64 {
        let gamma = ln_gamma.exp().clamp(self.bounds.gamma_per_h.0, self.bounds.gamma_per_h.1);
        let sums = self.sums(gamma);
        let (basal, beta) = self.best_basal_beta(&sums);
        let s = sum_of_squares(&sums, basal, beta);
        let sigma2 = self.best_sigma(&sums, s).powi(2);
        sums.half_ln_2pi_w + 0.5 * sums.k * sigma2.ln() + 0.5 * s / sigma2
    }

    fn params_at(&self, gamma: f64) -> Params {
        let sums = self.sums(gamma);
        let (basal, beta) = self.best_basal_beta(&sums);
        let s = sum_of_squares(&sums, basal, beta);
        Params {
            basal_glucose_mg_dl: basal,
            gamma_per_h: gamma,
            sigma_mg_dl: self.best_sigma(&sums, s),
            beta_mg_dl_per_u: beta,
        }
    }

    fn sums(&self, gamma: f64) -> Sums {
        let ln_2pi = (2.0 * std::f64::consts::PI).ln();
        let mut out = Sums { half_ln_2pi_w: 0.0, m: [0.0; 3], b: [0.0; 2], zz: 0.0, k: 0.0 };
        // `sum ln w` as the ln of a running product, folded into `ln_w` before it could
        // underflow: one ln per many intervals instead of one each (the ln was a fifth of a
        // recommendation's time). Each w = 1 - A^2 is in (0, 1], so the product only falls.
        let (mut ln_w, mut product) = (0.0f64, 1.0f64);
        for interval in &self.grid.intervals {
            // One exp per segment: 1 - A is accumulated as a product of the segments' a, and
            // w = 1 - A^2 = (1 - A)(1 + A).
            let (mut a_total, mut cd, mut ci) = (1.0, 0.0, 0.0);
            let mut one_minus_a_total = 0.0;
            for s in self.grid.interval_segments(interval) {
                let one_minus_a = -(-gamma * s.h).exp_m1();
                let a = 1.0 - one_minus_a;
                cd = a * cd + one_minus_a * s.d_mg_dl_per_h / gamma;
                ci = a * ci + one_minus_a * s.i_u_per_h / gamma;
                // 1 - A a = (1 - A) a + (1 - a), without cancellation when both are small.
                one_minus_a_total = one_minus_a_total * a + one_minus_a;
                a_total *= a;
            }
            let w = one_minus_a_total * (1.0 + a_total);
            let z = interval.to_mg_dl - a_total * interval.from_mg_dl - cd;
            let (x1, x2) = (one_minus_a_total, -ci);
            if w < 1e-100 {
                ln_w += w.ln();
            } else {
                if product < 1e-200 {
                    ln_w += product.ln();
                    product = 1.0;
                }
                product *= w;
            }
            out.m[0] += x1 * x1 / w;
            out.m[1] += x1 * x2 / w;
            out.m[2] += x2 * x2 / w;
            out.b[0] += z * x1 / w;
            out.b[1] += z * x2 / w;
            out.zz += z * z / w;
            out.k += 1.0;
        }
        out.half_ln_2pi_w = 0.5 * (out.k * ln_2pi + ln_w + product.ln());
        out
    }

    /// Minimises the convex quadratic `S(G_b, beta)` over the box: the unconstrained optimum if
    /// it is inside, else the best of the four edges (each a clamped one-dimensional optimum).
    fn best_basal_beta(&self, s: &Sums) -> (f64, f64) {
        let (lo1, hi1) = self.bounds.basal_glucose_mg_dl;
        let (lo2, hi2) = self.bounds.beta_mg_dl_per_u;
        let [m11, m12, m22] = s.m;
        let det = m11 * m22 - m12 * m12;
        if det > 1e-12 * m11 * m22 && det.is_finite() {
            let t1 = (m22 * s.b[0] - m12 * s.b[1]) / det;
            let t2 = (m11 * s.b[1] - m12 * s.b[0]) / det;
            if (lo1..=hi1).contains(&t1) && (lo2..=hi2).contains(&t2) {
                return (t1, t2);
            }
        }
        let beta_given = |t1: f64| if m22 > 0.0 { ((s.b[1] - m12 * t1) / m22).clamp(lo2, hi2) } else { lo2 };
        let basal_given = |t2: f64| if m11 > 0.0 { ((s.b[0] - m12 * t2) / m11).clamp(lo1, hi1) } else { lo1 };
        let candidates =
            [(basal_given(lo2), lo2), (basal_given(hi2), hi2), (lo1, beta_given(lo1)), (hi1, beta_given(hi1))];
        let mut best = candidates[0];
        let mut best_s = sum_of_squares(s, best.0, best.1);
        for &c in &candidates[1..] {
            let v = sum_of_squares(s, c.0, c.1);
            if v < best_s {
                best = c;
                best_s = v;
            }
        }
        best
    }

    fn best_sigma(&self, s: &Sums, sum_sq: f64) -> f64 {
        let (lo, hi) = self.bounds.sigma_mg_dl;
        (sum_sq.max(0.0) / s.k).sqrt().clamp(lo, hi)
    }
}

fn sum_of_squares(s: &Sums, t1: f64, t2: f64) -> f64 {
    let [m11, m12, m22] = s.m;
    (s.zz - 2.0 * (s.b[0] * t1 + s.b[1] * t2) + m11 * t1 * t1 + 2.0 * m12 * t1 * t2 + m22 * t2 * t2).max(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Observation, PatientData, StepFunction};
    use approx::assert_relative_eq;

    fn window() -> EventGrid {
        EventGrid::new(&PatientData {
            glucose: [182.0, 171.0, 150.0, 158.0, 141.0, 149.0, 166.0, 152.0]
                .iter()
                .enumerate()
                .map(|(k, &g)| Observation { t_h: 1.5 * k as f64, glucose_mg_dl: g })
                .collect(),
            insulin_u_per_h: StepFunction { initial: 2.0, changes: vec![(3.2, 4.0), (7.0, 1.5)] },
            nutrition_mg_dl_per_h: StepFunction { initial: 60.0, changes: vec![(5.1, 30.0)] },
        })
    }

    #[test]
    fn the_profiled_likelihood_equals_the_direct_one() {
        let grid = window();
        let bounds = Bounds::default();
        let profile = Profile { grid: &grid, bounds: &bounds };
        for gamma in [0.02, 0.3, 1.7, 4.0] {
            let p = profile.params_at(gamma);
            assert_relative_eq!(
                profile.nll_at_ln_gamma(gamma.ln()),
                neg_log_likelihood(&grid, &p),
                max_relative = 1e-9
            );
        }
    }

    #[test]
    fn the_fit_beats_nearby_parameter_values() {
        let grid = window();
        let f = fit(&grid, &FitSettings::default()).unwrap();
        assert!(f.converged);
        let p = f.params;
        for (k, scale) in [(0, 1.01), (0, 0.99), (1, 1.05), (1, 0.95), (2, 1.05), (2, 0.95), (3, 1.05), (3, 0.95)] {
            let mut q = p;
            match k {
                0 => q.basal_glucose_mg_dl *= scale,
                1 => q.gamma_per_h *= scale,
                2 => q.sigma_mg_dl *= scale,
                _ => q.beta_mg_dl_per_u *= scale,
            }
            assert!(neg_log_likelihood(&grid, &q) >= f.neg_log_likelihood - 1e-9, "perturbing {k} improved the fit");
        }
    }

    #[test]
    fn a_window_without_insulin_warns_that_beta_is_not_identifiable() {
        let mut data = PatientData {
            glucose: (0..6).map(|k| Observation { t_h: k as f64, glucose_mg_dl: 150.0 + 5.0 * k as f64 }).collect(),
            insulin_u_per_h: StepFunction::constant(0.0),
            nutrition_mg_dl_per_h: StepFunction::constant(50.0),
        };
        let f = fit(&EventGrid::new(&data), &FitSettings::default()).unwrap();
        assert!(f.warnings.contains(&FitWarning::NoInsulin));
        assert!(f.warnings.contains(&FitWarning::NoNutritionChange));
        data.glucose.truncate(2);
        let f = fit(&EventGrid::new(&data), &FitSettings::default()).unwrap();
        assert!(f.warnings.contains(&FitWarning::FewGlucoseValues(2)));
        data.glucose.truncate(1);
        assert_eq!(fit(&EventGrid::new(&data), &FitSettings::default()), Err(FitError::TooFewGlucoseValues(1)));
    }

    #[test]
    fn a_search_cut_short_is_reported_as_not_converged() {
        let grid = window();
        assert!(fit(&grid, &FitSettings::default()).unwrap().converged);
        let short = FitSettings { max_refine_iters: 1, ..FitSettings::default() };
        assert!(!fit(&grid, &short).unwrap().converged);
    }

    #[test]
    fn bad_bounds_are_refused() {
        let bounds = Bounds { beta_mg_dl_per_u: (0.0, 10.0), ..Bounds::default() };
        assert_eq!(fit(&window(), &bounds.into()), Err(FitError::InvalidBounds));
    }
}
