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
//!
//! # With the ward's prior: maximum a posteriori
//!
//! With a [`Prior`] (normal in `u = (ln G_b, ln gamma, ln beta, ln sigma)`, mean `m`, precision
//! `P`) the fit minimises the negative log posterior
//!
//! ```text
//! F(u) = nll(u) + 0.5 (u - m)' P (u - m)
//! ```
//!
//! by the same method: for each `gamma` the other three logs are found exactly, now by Newton's
//! method on `(ln G_b, ln beta, ln sigma)` (the prior makes the profile non-quadratic), started
//! from the closed-form maximum-likelihood point at that `gamma` and held in the box bounds; the
//! same scan and Brent refinement then search `ln gamma`. The gradient and Hessian are closed
//! forms in the profile's sums, so a step costs a few exponentials, not a pass over the data.
//! The posterior's observed information (the likelihood's Hessian plus `P`) gives the standard
//! error of `ln beta` and how much of what is known of it came from the prior ([`Posterior`]).

use argmin::core::{CostFunction, Error as ArgminError, Executor, State, TerminationReason, TerminationStatus};
use argmin::solver::brent::BrentOpt;
use serde::Serialize;

use super::prior::{LN_BETA, Prior};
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
    /// The ward's prior: with it the fit is maximum a posteriori, without it maximum likelihood.
    pub prior: Option<Prior>,
    /// Log-spaced `gamma` values scanned before refinement by a fit with a prior (one without
    /// scans [`GAMMA_GRID_POINTS`]). The prior smooths the profile over `gamma`, so fewer
    /// values find its basin; each costs a Newton search. A measured choice: see
    /// `a_coarse_scan_finds_the_mode_of_a_fine_one` in `tests/engine/prior.rs`.
    pub map_gamma_grid_points: usize,
    /// When a change of basal glucose within the window is followed (`super::change`).
    pub change: super::ChangeRule,
}

impl Default for FitSettings {
    fn default() -> Self {
        Self {
            bounds: Bounds::default(),
            max_refine_iters: 200,
            prior: None,
            map_gamma_grid_points: 20,
            change: super::ChangeRule::default(),
        }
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
    /// With a prior: the posterior's uncertainty about `ln beta`, and the prior's part in it.
    pub posterior: Option<Posterior>,
}

/// What the posterior says of `ln beta` (a fit with a prior).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Posterior {
    /// Standard error of `ln beta` from the posterior's observed information, in [0, 1].
    pub se_ln_beta: f64,
    /// The prior's share of the posterior information of `ln beta`: the posterior variance of
    /// `ln beta` over the prior's, in [0, 1]. Near 1 the data added little to the prior; near
    /// 0 the data decided.
    pub prior_share_ln_beta: f64,
}

/// Number of log-spaced `gamma` values scanned before refinement; measured choice, see the
/// module docs of the tests (`fit_finds_the_global_optimum...`).
pub const GAMMA_GRID_POINTS: usize = 48;
/// How many of the grid's local minima are refined.
const BASINS_REFINED: usize = 3;

/// Fits the MSG model to the grid's glucose series within the settings' bounds: by maximum
/// likelihood, or with a prior by maximum a posteriori.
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
    let warm = std::cell::Cell::new([f64::NAN; 3]);
    let profile = Profile { grid, bounds, prior: settings.prior.as_ref(), warm: Some(&warm) };

    // Scan ln(gamma) on a grid.
    let (ln_lo, ln_hi) = (bounds.gamma_per_h.0.ln(), bounds.gamma_per_h.1.ln());
    let points = if settings.prior.is_some() { settings.map_gamma_grid_points.max(2) } else { GAMMA_GRID_POINTS };
    let ln_grid: Vec<f64> = (0..points).map(|k| ln_lo + (ln_hi - ln_lo) * k as f64 / (points - 1) as f64).collect();
    let values: Vec<f64> = ln_grid.iter().map(|&x| profile.objective_at_ln_gamma(x)).collect();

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

    let posterior = settings.prior.as_ref().map(|prior| posterior(grid, &params, prior));
    Ok(Fit { params, neg_log_likelihood: nll, bg_values_used: n_values, converged, warnings, posterior })
}

/// Standard error of `ln beta` from the observed information: the numerical Hessian of the
/// exact negative log-likelihood at `params`, in the log parameters
/// `(ln G_b, ln gamma, ln beta, ln sigma)`, inverted; the square root of its `ln beta` entry,
/// clamped to [0, 1]. An information matrix that cannot be inverted, or gives no positive
/// variance, means the data say nothing about `beta`: 1.
///
/// Central differences with step 1e-4 in the logs. For each `gamma` the likelihood is a closed
/// form in the other three parameters (the sums of the profile), so the 33 evaluations need the
/// grid's exponentials at three values of `gamma` only.
pub fn ln_beta_standard_error(grid: &EventGrid, params: &Params) -> f64 {
    observed_information(grid, params).map_or(SE_MAX, |h| ln_beta_variance(&h).map_or(SE_MAX, se_of))
}

/// The posterior's view of `ln beta` at `params` under `prior`: the likelihood's observed
/// information plus the prior's precision, inverted. Without usable information from the data
/// the posterior is the prior (share 1).
pub fn posterior(grid: &EventGrid, params: &Params, prior: &Prior) -> Posterior {
    let p = prior.precision();
    let precision = nalgebra::Matrix4::from_fn(|i, j| p[i][j]);
    let information = observed_information(grid, params).map_or(precision, |h| h + precision);
    let prior_var = prior.covariance()[LN_BETA][LN_BETA];
    let var = ln_beta_variance(&information).unwrap_or(prior_var);
    Posterior { se_ln_beta: se_of(var), prior_share_ln_beta: (var / prior_var).clamp(0.0, 1.0) }
}

/// The posterior covariance of `(ln G_b, ln gamma, ln beta, ln sigma)` at `params`: the
/// observed information (the likelihood's numerical Hessian) plus the prior's precision with a
/// prior, inverted (`risk-aware.md` R8). The information is first made positive definite: a fit
/// at a bound, or along a ridge, can give it directions of zero or negative curvature, which
/// here get the curvature of a standard deviation of [`SE_MAX`] (a factor e) instead. `None`
/// when the data give no information and there is no prior.
pub fn posterior_covariance(
    grid: &EventGrid,
    params: &Params,
    prior: Option<&Prior>,
) -> Option<nalgebra::Matrix4<f64>> {
    let precision = prior.map(|prior| {
        let p = prior.precision();
        nalgebra::Matrix4::from_fn(|i, j| p[i][j])
    });
    let information = match (observed_information(grid, params), precision) {
        (Some(h), Some(p)) => h + p,
        (Some(h), None) => h,
        (None, Some(p)) => p,
        (None, None) => return None,
    };
    let floor = 1.0 / (SE_MAX * SE_MAX);
    let eig = information.symmetric_eigen();
    let inverse_eigenvalues = eig.eigenvalues.map(|l| 1.0 / if l.is_finite() && l > floor { l } else { floor });
    let v = eig.eigenvectors;
    Some(v * nalgebra::Matrix4::from_diagonal(&inverse_eigenvalues) * v.transpose())
}

/// The largest standard error of `ln beta` reported: a factor e either way.
const SE_MAX: f64 = 1.0;

fn se_of(var: f64) -> f64 {
    var.sqrt().clamp(0.0, SE_MAX)
}

/// The `ln beta` entry of the inverse of an information matrix, when it is a positive number.
fn ln_beta_variance(information: &nalgebra::Matrix4<f64>) -> Option<f64> {
    let inv = information.try_inverse()?;
    let v = inv[(LN_BETA, LN_BETA)];
    (v.is_finite() && v > 0.0).then_some(v)
}

/// The numerical Hessian of the negative log-likelihood at `params` in the prior's coordinates
/// `(ln G_b, ln gamma, ln beta, ln sigma)`; `None` without intervals or with a parameter whose
/// log is not finite.
fn observed_information(grid: &EventGrid, params: &Params) -> Option<nalgebra::Matrix4<f64>> {
    const H: f64 = 1e-4;
    let bounds = Bounds::default();
    let profile = Profile { grid, bounds: &bounds, prior: None, warm: None };
    let x0 = [
        params.basal_glucose_mg_dl.ln(),
        params.gamma_per_h.ln(),
        params.beta_mg_dl_per_u.ln(),
        params.sigma_mg_dl.ln(),
    ];
    if grid.intervals.is_empty() || x0.iter().any(|x| !x.is_finite()) {
        return None;
    }
    // Sums at gamma e^-H, gamma, gamma e^H.
    let sums: [Sums; 3] = [-1.0, 0.0, 1.0].map(|k| profile.sums((x0[1] + k * H).exp()));
    // f at x0 + H (steps): steps[1] (the gamma step) is -1, 0 or 1.
    let f = |steps: [f64; 4]| -> f64 {
        let s = &sums[(steps[1] as i32 + 1) as usize];
        let basal = (x0[0] + steps[0] * H).exp();
        let beta = (x0[2] + steps[2] * H).exp();
        let sigma2 = (2.0 * (x0[3] + steps[3] * H)).exp();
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
    hessian.iter().all(|v| v.is_finite()).then_some(hessian)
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

/// The likelihood (with a prior: the posterior) profiled over `(G_b, beta, sigma)` as a
/// function of `gamma`.
#[derive(Clone, Copy)]
struct Profile<'a> {
    grid: &'a EventGrid,
    bounds: &'a Bounds,
    prior: Option<&'a Prior>,
    /// With a prior: the mode found at the last `gamma` asked, where the next search starts
    /// (the scan and Brent ask for neighbouring values, so Newton needs few steps from it).
    warm: Option<&'a std::cell::Cell<[f64; 3]>>,
}

/// Weighted least-squares sums at one `gamma`: given `gamma`, the negative log-likelihood is
/// `half_ln_2pi_w + k ln sigma + S(G_b, beta) / (2 sigma^2)` exactly, `S` quadratic.
pub struct Sums {
    /// `sum 0.5 ln(2 pi w_j)`.
    pub half_ln_2pi_w: f64,
    /// `[m11, m12, m22]` of `S = zz - 2 b.theta + theta.M.theta`, `theta = (G_b, beta)`.
    pub m: [f64; 3],
    /// `[b1, b2]` of `S`.
    pub b: [f64; 2],
    /// `zz` of `S`.
    pub zz: f64,
    /// The number of intervals (readings after the first).
    pub k: f64,
}

/// The sums of `grid` at `gamma` (the model's nested posterior uses them).
pub fn sums_at(grid: &EventGrid, gamma: f64) -> Sums {
    let bounds = Bounds::default();
    Profile { grid, bounds: &bounds, prior: None, warm: None }.sums(gamma)
}

impl CostFunction for Profile<'_> {
    type Param = f64;
    type Output = f64;

    fn cost(&self, ln_gamma: &f64) -> Result<f64, ArgminError> {
        Ok(self.objective_at_ln_gamma(*ln_gamma))
    }
}

impl Profile<'_> {
    /// The profiled negative log-likelihood, or with a prior the profiled negative log
    /// posterior (up to a constant), at `ln gamma`.
    fn objective_at_ln_gamma(&self, ln_gamma: f64) -> f64 {
        match self.prior {
            None => self.nll_at_ln_gamma(ln_gamma),
            Some(prior) => {
                let gamma = ln_gamma.exp().clamp(self.bounds.gamma_per_h.0, self.bounds.gamma_per_h.1);
                self.map_at(&self.sums(gamma), gamma, prior).1
            }
        }
    }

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
        if let Some(prior) = self.prior {
            return self.map_at(&sums, gamma, prior).0;
        }
        let (basal, beta) = self.best_basal_beta(&sums);
        let s = sum_of_squares(&sums, basal, beta);
        Params {
            basal_glucose_mg_dl: basal,
            gamma_per_h: gamma,
            sigma_mg_dl: self.best_sigma(&sums, s),
            beta_mg_dl_per_u: beta,
        }
    }

    /// The posterior mode over `v = (ln G_b, ln beta, ln sigma)` at this `gamma`, and the
    /// negative log posterior there. Newton's method from the maximum-likelihood point, each
    /// step halved until it lowers the objective, every iterate held in the box.
    ///
    /// With `e = exp(-2 ln sigma)`, `x1 = G_b`, `x2 = beta` and `S` the weighted sum of squares,
    /// the likelihood part is `c + K ln sigma + S e / 2`; `dS/d ln x1 = x1 S_1` with
    /// `S_1 = 2 (m11 x1 + m12 x2 - b1)` (likewise for `x2`), and its second derivatives follow.
    fn map_at(&self, sums: &Sums, gamma: f64, prior: &Prior) -> (Params, f64) {
        const MAX_STEPS: usize = 30;
        let b = self.bounds;
        let lo = [b.basal_glucose_mg_dl.0.ln(), b.beta_mg_dl_per_u.0.ln(), b.sigma_mg_dl.0.ln()];
        let hi = [b.basal_glucose_mg_dl.1.ln(), b.beta_mg_dl_per_u.1.ln(), b.sigma_mg_dl.1.ln()];
        let clamp = |v: [f64; 3]| -> [f64; 3] { std::array::from_fn(|i| v[i].clamp(lo[i], hi[i])) };
        let ln_gamma = gamma.ln();
        let (m, p) = (prior.mean(), prior.precision());
        // The prior's coordinates of v: 0, 2 and 3 (gamma is 1).
        const AT: [usize; 3] = [0, 2, 3];
        let full = |v: &[f64; 3]| [v[0], ln_gamma, v[1], v[2]];
        let objective = |v: &[f64; 3]| -> f64 {
            let (x1, x2) = (v[0].exp(), v[1].exp());
            let s = sum_of_squares(sums, x1, x2);
            sums.half_ln_2pi_w + sums.k * v[2] + 0.5 * s * (-2.0 * v[2]).exp() + prior.neg_log_density(&full(v))
        };
        let mut v = match self.warm.map(std::cell::Cell::get) {
            Some(w) if w.iter().all(|x| x.is_finite()) => clamp(w),
            _ => {
                let (basal, beta) = self.best_basal_beta(sums);
                let sigma = self.best_sigma(sums, sum_of_squares(sums, basal, beta));
                clamp([basal.ln(), beta.ln(), sigma.ln()])
            }
        };
        let mut f = objective(&v);
        let [m11, m12, m22] = sums.m;
        for _ in 0..MAX_STEPS {
            let (x1, x2, e) = (v[0].exp(), v[1].exp(), (-2.0 * v[2]).exp());
            let s = sum_of_squares(sums, x1, x2);
            let s1 = 2.0 * (m11 * x1 + m12 * x2 - sums.b[0]);
            let s2 = 2.0 * (m12 * x1 + m22 * x2 - sums.b[1]);
            let (d1, d2) = (x1 * s1, x2 * s2);
            let mut g = nalgebra::Vector3::new(0.5 * e * d1, 0.5 * e * d2, sums.k - s * e);
            let mut h = nalgebra::Matrix3::new(
                0.5 * e * (d1 + 2.0 * m11 * x1 * x1),
                e * m12 * x1 * x2,
                -e * d1,
                e * m12 * x1 * x2,
                0.5 * e * (d2 + 2.0 * m22 * x2 * x2),
                -e * d2,
                -e * d1,
                -e * d2,
                2.0 * s * e,
            );
            let u = full(&v);
            for (a, &i) in AT.iter().enumerate() {
                g[a] += (0..4).map(|j| p[i][j] * (u[j] - m[j])).sum::<f64>();
                for (c, &j) in AT.iter().enumerate() {
                    h[(a, c)] += p[i][j];
                }
            }
            // Newton's direction where the Hessian is positive definite, else a damped one.
            let mut damping = 1e-6 * (1.0 + h.diagonal().abs().max());
            let mut step = g;
            for attempt in 0..16 {
                let shifted = if attempt == 0 { h } else { h + nalgebra::Matrix3::identity() * damping };
                if let Some(ch) = shifted.cholesky() {
                    step = ch.solve(&g);
                    break;
                }
                if attempt > 0 {
                    damping *= 10.0;
                }
            }
            // The Newton decrement: half of it estimates how far above its minimum F still is.
            let decrement = g.dot(&step);
            if decrement < 1e-12 {
                break;
            }
            let mut t = 1.0;
            let mut moved = false;
            while t > 1e-8 {
                let candidate = clamp(std::array::from_fn(|i| v[i] - t * step[i]));
                let fc = objective(&candidate);
                if fc < f {
                    let change = (0..3).map(|i| (candidate[i] - v[i]).abs()).fold(0.0, f64::max);
                    v = candidate;
                    f = fc;
                    // A full step from a decrement this small lands within rounding of the mode
                    // (Newton converges quadratically): no further step is needed.
                    moved = change > 1e-10 && !(t >= 1.0 && decrement < 1e-8);
                    break;
                }
                t *= 0.5;
            }
            if !moved {
                break;
            }
        }
        if let Some(warm) = self.warm {
            warm.set(v);
        }
        let params = Params {
            basal_glucose_mg_dl: v[0].exp(),
            gamma_per_h: gamma,
            sigma_mg_dl: v[2].exp(),
            beta_mg_dl_per_u: v[1].exp(),
        };
        (params, f)
    }

    fn sums(&self, gamma: f64) -> Sums {
        let ln_2pi = (2.0 * std::f64::consts::PI).ln();
        let mut out = Sums { half_ln_2pi_w: 0.0, m: [0.0; 3], b: [0.0; 2], zz: 0.0, k: 0.0 };
        // `sum ln w` as the ln of a running product, folded into `ln_w` before it could
        // underflow: one ln per many intervals instead of one each (the ln was a fifth of a
        // recommendation's time). Each w = 1 - A^2 is in (0, 1], so the product only falls.
        let (mut ln_w, mut product) = (0.0f64, 1.0f64);
        for interval in &self.grid.intervals {
            let [x1, x2, z, w] = interval_row(self.grid, interval, gamma);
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

/// One interval's row of the weighted least squares at `gamma`: `[x1, x2, z, w]`, with
/// `z = x1 G_b + x2 beta` plus noise of variance `sigma^2 w` (`x1 = 1 - A`, `x2` minus the
/// insulin's summed effect, `z` the reading less the carried-over and nutrition parts).
#[inline]
pub(super) fn interval_row(grid: &EventGrid, interval: &super::Interval, gamma: f64) -> [f64; 4] {
    // One exp per segment: 1 - A is accumulated as a product of the segments' a, and
    // w = 1 - A^2 = (1 - A)(1 + A).
    let (mut a_total, mut cd, mut ci) = (1.0, 0.0, 0.0);
    let mut one_minus_a_total = 0.0;
    for s in grid.interval_segments(interval) {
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
    [one_minus_a_total, -ci, z, w]
}

/// `S(G_b, beta)` from the sums, at least 0 (rounding).
pub fn sum_of_squares(s: &Sums, t1: f64, t2: f64) -> f64 {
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
        let profile = Profile { grid: &grid, bounds: &bounds, prior: None, warm: None };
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

    fn prior_around(p: &Params, var: f64) -> Prior {
        let mean = [p.basal_glucose_mg_dl.ln(), p.gamma_per_h.ln(), p.beta_mg_dl_per_u.ln(), p.sigma_mg_dl.ln()];
        let cov = std::array::from_fn(|i| std::array::from_fn(|j| if i == j { var } else { 0.0 }));
        Prior::new(mean, cov).unwrap()
    }

    fn logs(p: &Params) -> [f64; 4] {
        [p.basal_glucose_mg_dl.ln(), p.gamma_per_h.ln(), p.beta_mg_dl_per_u.ln(), p.sigma_mg_dl.ln()]
    }

    fn from_logs(u: [f64; 4]) -> Params {
        Params {
            basal_glucose_mg_dl: u[0].exp(),
            gamma_per_h: u[1].exp(),
            beta_mg_dl_per_u: u[2].exp(),
            sigma_mg_dl: u[3].exp(),
        }
    }

    #[test]
    fn a_map_fit_beats_nearby_points_of_the_posterior_computed_directly() {
        let grid = window();
        let mle = fit(&grid, &FitSettings::default()).unwrap();
        // A prior centred away from the MLE, correlated, so the mode sits between the two.
        let mut centre = logs(&mle.params);
        centre[0] += 0.2;
        centre[2] -= 0.5;
        let cov = [[0.02, 0.0, 0.01, 0.0], [0.0, 0.5, 0.05, 0.0], [0.01, 0.05, 0.1, 0.0], [0.0, 0.0, 0.0, 0.2]];
        let prior = Prior::new(centre, cov).unwrap();
        let settings = FitSettings { prior: Some(prior), ..FitSettings::default() };
        let map = fit(&grid, &settings).unwrap();
        assert!(map.converged);
        let posterior = |u: [f64; 4]| neg_log_likelihood(&grid, &from_logs(u)) + prior.neg_log_density(&u);
        let at = logs(&map.params);
        let best = posterior(at);
        for i in 0..4 {
            for d in [0.01, -0.01, 0.002, -0.002] {
                let mut u = at;
                u[i] += d;
                assert!(posterior(u) >= best - 1e-9, "moving coordinate {i} by {d} improved the posterior");
            }
        }
        // The mode lies between the data's answer and the prior's.
        let b = |p: &Params| p.beta_mg_dl_per_u.ln();
        assert!(b(&map.params) < b(&mle.params) && b(&map.params) > centre[2], "ln beta {}", b(&map.params));
        // Its likelihood is the direct algorithm's at its parameters.
        assert_relative_eq!(map.neg_log_likelihood, neg_log_likelihood(&grid, &map.params), max_relative = 1e-12);
    }

    #[test]
    fn a_vague_prior_gives_the_mle_and_a_sharp_one_gives_the_prior() {
        let grid = window();
        let mle = fit(&grid, &FitSettings::default()).unwrap();
        assert!(mle.posterior.is_none());
        let vague = FitSettings { prior: Some(prior_around(&mle.params, 1e6)), ..FitSettings::default() };
        let f = fit(&grid, &vague).unwrap();
        for (a, b) in logs(&f.params).iter().zip(logs(&mle.params)) {
            assert_relative_eq!(*a, b, epsilon = 1e-4);
        }
        let p = f.posterior.unwrap();
        assert!(p.prior_share_ln_beta < 1e-4, "a vague prior holds {}", p.prior_share_ln_beta);
        assert_relative_eq!(p.se_ln_beta, ln_beta_standard_error(&grid, &f.params), max_relative = 1e-3);

        let target = Params { basal_glucose_mg_dl: 140.0, gamma_per_h: 0.3, sigma_mg_dl: 25.0, beta_mg_dl_per_u: 6.0 };
        let sharp = FitSettings { prior: Some(prior_around(&target, 1e-8)), ..FitSettings::default() };
        let f = fit(&grid, &sharp).unwrap();
        for (a, b) in logs(&f.params).iter().zip(logs(&target)) {
            assert_relative_eq!(*a, b, epsilon = 1e-3);
        }
        let p = f.posterior.unwrap();
        assert!(p.prior_share_ln_beta > 0.999, "a sharp prior holds {}", p.prior_share_ln_beta);
        assert!(p.se_ln_beta < 1e-3);
    }

    #[test]
    fn two_glucose_values_with_a_prior_still_give_a_finite_mode() {
        let data = PatientData {
            glucose: vec![
                Observation { t_h: 0.0, glucose_mg_dl: 190.0 },
                Observation { t_h: 2.0, glucose_mg_dl: 172.0 },
                Observation { t_h: 3.5, glucose_mg_dl: 165.0 },
            ],
            insulin_u_per_h: StepFunction { initial: 2.0, changes: vec![(1.0, 3.0)] },
            nutrition_mg_dl_per_h: StepFunction::constant(40.0),
        };
        let grid = EventGrid::new(&data);
        let target = Params { basal_glucose_mg_dl: 140.0, gamma_per_h: 0.3, sigma_mg_dl: 25.0, beta_mg_dl_per_u: 6.0 };
        let settings = FitSettings { prior: Some(prior_around(&target, 0.25)), ..FitSettings::default() };
        let f = fit(&grid, &settings).unwrap();
        assert!(f.converged && f.neg_log_likelihood.is_finite());
        // Two intervals say little: the prior carries most of what is known of beta.
        let share = f.posterior.unwrap().prior_share_ln_beta;
        assert!(share > 0.5 && share <= 1.0, "share {share}");
        assert!(f.warnings.iter().all(|w| !matches!(w, FitWarning::AtBound { .. })), "{:?}", f.warnings);
    }

    #[test]
    fn bad_bounds_are_refused() {
        let bounds = Bounds { beta_mg_dl_per_u: (0.0, 10.0), ..Bounds::default() };
        assert_eq!(fit(&window(), &bounds.into()), Err(FitError::InvalidBounds));
    }
}
