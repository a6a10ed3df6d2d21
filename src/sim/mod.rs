//! The in-silico trial: ICUMM virtual patients, cohorts, and both arms (the chart and the LQG
//! controller) from the same state.

pub mod cohort;
pub mod icumm;
pub mod trial;
pub mod ward;
