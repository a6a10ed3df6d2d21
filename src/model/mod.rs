//! The Minimal Stochastic Glucose (MSG) model, ICU form: exact step, likelihood, fit, forecast.
//!
//! One state, blood glucose `G(t)` (mg/dL), driven by piecewise-constant nutrition `m(t)`
//! (mg/dL/h) and IV insulin `I(t)` (U/h):
//!
//! ```text
//! dG = [ -gamma (G - G_b) + m(t) - beta I(t) ] dt + sigma sqrt(2 gamma) dW
//! ```
//!
//! An Ornstein-Uhlenbeck process with stationary standard deviation `sigma`. Between grid points
//! the inputs are constant and the transition is Gaussian with closed-form mean and variance
//! ([`step`]); the likelihood of a glucose series is therefore a product of one-dimensional
//! Gaussians ([`neg_log_likelihood`], O(K)), and the fit ([`fit`]) profiles it exactly over
//! `G_b`, `beta` and `sigma` for each `gamma`, leaving a one-dimensional search.
//!
//! # References
//!
//! - M. Sirlanci et al., "A simple modeling framework for prediction in the human
//!   glucose-insulin system", Chaos 33, 073150 (2023): the MSG model.
//! - The project's `spec/model-and-control.md`: the ICU form restated, with worked numbers.

mod change;
mod data;
mod fit;
mod forecast;
mod likelihood;
mod nested;
mod prior;

pub use change::{BasalChange, ChangeRule, FollowChange, basal_change};
pub use data::{EventGrid, Interval, Observation, PatientData, Segment, StepFunction};
pub use fit::{
    Bounds, Fit, FitError, FitSettings, FitWarning, Posterior, Sums, fit, ln_beta_standard_error, posterior,
    posterior_covariance, sum_of_squares, sums_at,
};
pub use forecast::{ForecastPoint, StateEstimate, forecast, predict_state};
pub use likelihood::{last_innovation_z, neg_log_likelihood, step};
pub use nested::{
    NODE_WIDEN, NestedNode, NestedPosterior, NestedRule, conditional_normal, gauss_hermite_rule, nested_posterior,
    nested_posterior_with,
};
pub use prior::{
    LN_BETA, Learned, MIN_PRIOR_PATIENTS, PRIOR_FORMAT, PRIOR_PARAMETERS, Prior, PriorError, PriorFile,
    PriorProvenance, population_prior,
};

use serde::Serialize;

/// The four per-patient parameters of the MSG model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Params {
    /// Basal glucose `G_b`: where glucose relaxes without nutrition or insulin (mg/dL).
    pub basal_glucose_mg_dl: f64,
    /// Relaxation rate `gamma` (1/h).
    pub gamma_per_h: f64,
    /// Stationary standard deviation of the oscillations `sigma` (mg/dL).
    pub sigma_mg_dl: f64,
    /// Glucose-rate lowering per unit of insulin rate `beta` (mg/dL per U).
    pub beta_mg_dl_per_u: f64,
}

impl Params {
    /// The equilibrium glucose (mg/dL) under constant nutrition `d` (mg/dL/h) and insulin `i`
    /// (U/h): `G_eq = G_b + (d - beta i) / gamma`.
    pub fn equilibrium_mg_dl(&self, d_mg_dl_per_h: f64, i_u_per_h: f64) -> f64 {
        self.basal_glucose_mg_dl + (d_mg_dl_per_h - self.beta_mg_dl_per_u * i_u_per_h) / self.gamma_per_h
    }
}
