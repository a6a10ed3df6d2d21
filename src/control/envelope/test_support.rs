//! Inputs for the rules' unit tests: a patient on 5 U/h at BG 150 with no history.

use super::{Decision, Envelope, Held, RuleSet, hold};
use crate::control::ControlInputs;
use crate::model::{Params, StateEstimate};
use crate::protocol::TargetRange;
use crate::units::round_to_increment;

/// A patient on 5 U/h at BG 150 mg/dL, no history, chart A's thresholds.
pub(crate) fn inputs() -> ControlInputs {
    ControlInputs {
        params: Params { basal_glucose_mg_dl: 150.0, gamma_per_h: 0.05, sigma_mg_dl: 10.0, beta_mg_dl_per_u: 5.0 },
        estimate: StateEstimate { mean_mg_dl: 150.0, var_mg2_dl2: 0.0 },
        nutrition_mg_dl_per_h: 40.0,
        target: TargetRange { low: 120.0, high: 150.0 },
        previous_rate_u_per_h: 5.0,
        se_ln_beta: 0.1,
        whole_fit: None,
        innovation_z: None,
        hold_h: 1.0,
        latest_bg_mg_dl: 150.0,
        hypo_threshold_mg_dl: 100.0,
        dextrose_g: None,
        weight_kg: 80.0,
        history: Default::default(),
    }
}

/// Runs one rule on `raw` (already a pump rate) and returns what it left.
pub(crate) fn run(rule: super::Rule, raw: f64, inputs: &ControlInputs) -> Held {
    let envelope = Envelope::default();
    let d = Decision { raw_u_per_h: raw, inputs, envelope: &envelope, round: round_to_increment };
    let mut held = Held { rate_u_per_h: raw, check_within_h: f64::INFINITY, guards: Vec::new() };
    rule(&d, &mut held);
    held
}

/// The whole clinical envelope on `raw`.
#[allow(dead_code)]
pub(crate) fn run_all(raw: f64, inputs: &ControlInputs) -> Held {
    hold(raw, inputs, &Envelope { rules: RuleSet::Clinical, ..Envelope::default() }, round_to_increment)
}
