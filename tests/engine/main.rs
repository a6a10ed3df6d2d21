//! The engine's integration tests, one test binary: numerical truth (the dense-likelihood
//! oracle, recovery, the brute-force optimum), the risk-bounded controller against the spec's
//! numbers and Monte Carlo, its scenarios, the whole recommendation, the retrospective
//! evaluation and the binaries' commands (`recommend`, `simulate`). Each file is a module:
//! `cargo test --test engine risk_bounded::` runs one.

mod msg_sim;

mod advice;
mod clinical_cases;
mod clinical_round_two;
mod joint_spread;
mod model_numerics;
mod prior;
mod recommend_cli;
mod retrospective;
mod risk_bounded;
mod scenarios;
mod simulate;
mod stable_windows;
mod sweeps;
