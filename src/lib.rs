//! # glycemic-cds
//!
//! Clinical decision support for glucose management in the intensive care unit. For one
//! patient's last 24 h of blood glucose (BG), IV insulin and tube-feed records, it refits the
//! Minimal Stochastic Glucose (MSG) model and gives the insulin rate a linear-quadratic-Gaussian
//! (LQG) controller would set, capped at 25 U/h and aimed at the top of the chart's target
//! range, next to the advice of the ward's flow-chart protocol, with a forecast under each and
//! every safety guard that fired.
//!
//! ## Layout
//!
//! The engine knows nothing of HTTP, SQL, clocks or the network: it is synchronous and
//! deterministic, and is the part worth reading first.
//!
//! | module | what |
//! |---|---|
//! | [`units`] | unit conversions and the documented input defaults |
//! | [`window`] | the patient window: parsing, validation with JSON pointers, the 24 h cut |
//! | [`model`] | the MSG model: exact step, event grid, O(K) likelihood, fit, forecast |
//! | [`control`] | Kalman estimate, scalar LQR, the capped advice and its guards |
//! | [`protocol`] | the chart engine; the charts themselves are `protocols/*.toml` |
//! | [`advice`] | one window in, one recommendation out |
//! | [`sim`] | ICUMM virtual patients, cohorts and the in-silico trial |
//! | [`evaluation`] | statistics (paired t, Kolmogorov-Smirnov), regions, the trial's summary |
//! | [`problem`] | RFC 9457 problem documents for every refusal |
//! | [`report`] | SVG figures (plotters) and Markdown tables |
//! | [`api`] | the HTTP service: routes, errors as problem+json, API keys, metrics |
//! | [`store`] | the audit log in SQLite: hash chain, group-commit writer, API keys |
//! | [`commands`] | the command-line jobs (`recommend`) |
//!
//! Data flows one way: `commands` call `advice`, which calls `model`, `control` and `protocol`.
#![forbid(unsafe_code)]
#![warn(missing_docs)]

pub mod advice;
pub mod api;
pub mod commands;
pub mod control;
pub mod evaluation;
pub mod model;
pub mod problem;
pub mod protocol;
pub mod report;
pub mod sim;
pub mod store;
pub mod units;
pub mod window;
