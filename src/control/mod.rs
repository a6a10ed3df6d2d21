//! The controllers behind one abstraction ([`Controller`]) and the clinical safety envelope
//! around them ([`envelope`]: an ordered list of named rules, from the cap to the chart's
//! safety actions), with the guards they record ([`guard`]) and the unavailable cases. The paper's LQG:
//! Kalman estimate and scalar LQR over the hold interval.
//!
//! In deviation variables around the target `x_r` and the steady-state rate `u_r`, the MSG mean
//! over a hold of `h` hours is the exact discrete system
//!
//! ```text
//! dx' = a dx + b du,   a = exp(-gamma h),   b = -beta (1 - a) / gamma
//! u_r = (d - gamma (x_r - G_b)) / beta
//! ```
//!
//! and the LQR with stage cost `q dx^2 + r du^2` has the scalar Riccati solution of `lqr`.
//! The advice is `u = u_r - K (x_hat - x_r)`, then clipped to [0, 25] U/h and rounded to the
//! pump increment. By the separation principle the estimate `x_hat` comes from the Kalman
//! predictor of the fitted model ([`crate::model::predict_state`]).
//!
//! # References
//!
//! - B. D. O. Anderson, J. B. Moore, *Optimal Control: Linear Quadratic Methods* (2007).
//! - K. J. Astrom, *Introduction to Stochastic Control Theory* (2012).

mod controller;
pub mod envelope;
pub mod guard;
pub mod joint;
mod kind;
mod lqr;
mod normal;
mod paper;
pub mod recalibration;
mod risk;
mod settings_file;
mod vocabulary;

pub use controller::Controller;
pub use envelope::{
    Envelope, FallHold, History, PRIOR_MIN_GLUCOSE_SPAN_H, PRIOR_MIN_GLUCOSE_VALUES, RuleMask, RuleSet,
};
pub use guard::{BoundKind, ChartSafety, Guard};
pub use joint::{JointOutlook, Side};
pub use kind::ControllerKind;
pub use lqr::{DiscreteSystem, Gain, LqrWeights, discretize, riccati_gain, steady_state_rate};
pub use normal::{normal_cdf, normal_quantile};
pub use paper::paper_lqg;
pub use recalibration::{LogisticMap, Recalibration};
pub use risk::{
    CHECK_CANDIDATES_H, Outlook, RATE_TOLERANCE_U_PER_H, RiskFigures, RiskSettings, SpreadMethod, chance_below,
    gauss_hermite, grid, risk_bounded_lqg, risk_figures,
};
pub use settings_file::{Provenance, RiskSettingsFile, SETTINGS_FORMAT, shipped_provenance};
pub use vocabulary::{ControlAdvice, ControlInputs, ControllerDetail, RiskBounds, Unavailable};
