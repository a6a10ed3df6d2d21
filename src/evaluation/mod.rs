//! Evaluation: statistics, the region table, and the trial's summary.

pub mod calibration;
pub mod regions;
pub mod retrospective;
pub mod stats;
pub mod trial_summary;
