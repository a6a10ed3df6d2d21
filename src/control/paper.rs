//! The paper's controller: the LQG rate `u = u_r - K (x_hat - x_r)` aimed at the top of the
//! chart's target range, held in the envelope ([`super::envelope`]). Its next check is the
//! chart's.

use super::envelope::hold;
use super::{ControlAdvice, ControlInputs, Envelope, LqrWeights, discretize, riccati_gain, steady_state_rate};
use crate::units::round_to_increment;

/// The unconstrained LQG rate aiming at `target_mg_dl`: `(u_r, K, u_r - K (x_hat - x_r))`.
pub(super) fn lqg_rate(inputs: &ControlInputs, weights: LqrWeights, target_mg_dl: f64) -> (f64, f64, f64) {
    let p = &inputs.params;
    let u_r = steady_state_rate(p, inputs.nutrition_mg_dl_per_h, target_mg_dl);
    let gain = riccati_gain(discretize(p, inputs.hold_h), weights);
    (u_r, gain.k, u_r - gain.k * (inputs.estimate.mean_mg_dl - target_mg_dl))
}

/// Computes the paper's capped, rounded, guarded LQG advice, aiming at the top of the target
/// range.
///
/// # Examples
///
/// ```
/// use glycemic_cds::control::{paper_lqg, ControlInputs, Envelope, LqrWeights};
/// use glycemic_cds::model::{Params, StateEstimate};
/// use glycemic_cds::protocol::TargetRange;
/// let inputs = ControlInputs {
///     params: Params { basal_glucose_mg_dl: 120.0, gamma_per_h: 0.5, sigma_mg_dl: 20.0, beta_mg_dl_per_u: 5.0 },
///     estimate: StateEstimate { mean_mg_dl: 220.0, var_mg2_dl2: 0.0 },
///     nutrition_mg_dl_per_h: 60.0, target: TargetRange { low: 80.0, high: 180.0 }, hold_h: 1.0,
///     latest_bg_mg_dl: 220.0, hypo_threshold_mg_dl: 100.0, dextrose_g: None,
///     previous_rate_u_per_h: 0.0, se_ln_beta: 0.0, whole_fit: None, innovation_z: None, weight_kg: 80.0,
///     history: Default::default(),
/// };
/// let advice = paper_lqg(&inputs, LqrWeights::default(), &Envelope::default());
/// assert!((advice.raw_rate_u_per_h - 7.118).abs() < 1e-3);
/// assert!((advice.rate_u_per_h - 7.1).abs() < 1e-9);
/// ```
pub fn paper_lqg(inputs: &ControlInputs, weights: LqrWeights, settings: &Envelope) -> ControlAdvice {
    let target = inputs.target.high;
    let (u_r, gain, raw) = lqg_rate(inputs, weights, target);
    let held = hold(raw, inputs, settings, round_to_increment);
    ControlAdvice {
        rate_u_per_h: held.rate_u_per_h,
        next_check_after_h: inputs.hold_h.min(held.check_within_h),
        raw_rate_u_per_h: raw,
        capped: !(0.0..=settings.max_rate_u_per_h).contains(&raw),
        target_mg_dl: target,
        state_estimate_mg_dl: inputs.estimate.mean_mg_dl,
        steady_state_rate_u_per_h: u_r,
        gain,
        hold_interval_h: inputs.hold_h,
        guards: held.guards,
        detail: super::ControllerDetail::Paper,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::Guard;
    use crate::model::{Params, StateEstimate};
    use crate::protocol::TargetRange;
    use approx::assert_relative_eq;
    use proptest::prelude::*;

    fn inputs(x_hat: f64, latest: f64) -> ControlInputs {
        ControlInputs {
            params: Params { basal_glucose_mg_dl: 120.0, gamma_per_h: 0.5, sigma_mg_dl: 20.0, beta_mg_dl_per_u: 5.0 },
            estimate: StateEstimate { mean_mg_dl: x_hat, var_mg2_dl2: 0.0 },
            nutrition_mg_dl_per_h: 60.0,
            target: TargetRange { low: 80.0, high: 180.0 },
            hold_h: 1.0,
            latest_bg_mg_dl: latest,
            hypo_threshold_mg_dl: 100.0,
            dextrose_g: None,
            previous_rate_u_per_h: 0.0,
            se_ln_beta: 0.0,
            whole_fit: None,
            innovation_z: None,
            weight_kg: 80.0,
            history: Default::default(),
        }
    }

    #[test]
    fn the_worked_example_advises_7_1_u_per_h() {
        let a = paper_lqg(&inputs(220.0, 220.0), LqrWeights::default(), &Envelope::default());
        assert_relative_eq!(a.raw_rate_u_per_h, 7.118, epsilon = 1e-3);
        assert_relative_eq!(a.rate_u_per_h, 7.1, epsilon = 1e-12);
        assert_relative_eq!(a.steady_state_rate_u_per_h, 6.0, epsilon = 1e-12);
        assert_relative_eq!(a.gain, -0.0279563, epsilon = 1e-6);
        assert!(!a.capped);
        assert!(a.guards.is_empty());
    }

    #[test]
    fn a_huge_request_is_capped_at_25_u_per_h() {
        let mut i = inputs(600.0, 600.0);
        i.params.beta_mg_dl_per_u = 0.5;
        let a = paper_lqg(&i, LqrWeights::default(), &Envelope::default());
        assert!(a.raw_rate_u_per_h > 25.0);
        assert_relative_eq!(a.rate_u_per_h, 25.0);
        assert!(a.capped);
        assert_eq!(a.guards[0].code(), "capped_at_max_rate");
    }

    #[test]
    fn a_negative_request_is_clipped_to_zero() {
        let mut i = inputs(120.0, 120.0);
        i.nutrition_mg_dl_per_h = 0.0;
        let a = paper_lqg(&i, LqrWeights::default(), &Envelope::default());
        assert!(a.raw_rate_u_per_h < 0.0);
        assert_relative_eq!(a.rate_u_per_h, 0.0);
        assert!(a.capped);
        assert_eq!(a.guards[0].code(), "clipped_at_zero");
    }

    #[test]
    fn a_low_latest_bg_gives_zero_whatever_the_model_says() {
        // The estimate is high (the model would dose) but the measured BG is 95 mg/dL.
        let mut i = inputs(250.0, 95.0);
        i.dextrose_g = Some(12.5);
        let a = paper_lqg(&i, LqrWeights::default(), &Envelope::default());
        assert!(a.raw_rate_u_per_h > 5.0);
        assert_relative_eq!(a.rate_u_per_h, 0.0);
        let codes: Vec<_> = a.guards.iter().map(Guard::code).collect();
        assert_eq!(codes, ["hypoglycaemia_guard", "dextrose_from_protocol"]);
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 512, rng_seed: proptest::test_runner::RngSeed::Fixed(7), ..ProptestConfig::default() })]
        #[test]
        fn the_advice_is_always_within_the_cap_and_on_the_pump_grid(
            basal in 40.0..400.0f64, gamma in 0.01..5.0f64, beta in 0.5..200.0f64,
            x_hat in 10.0..1500.0f64, d in 0.0..400.0f64, hold in 0.25..4.0f64, target in 110.0..250.0f64,
        ) {
            let i = ControlInputs {
                params: Params { basal_glucose_mg_dl: basal, gamma_per_h: gamma, sigma_mg_dl: 20.0, beta_mg_dl_per_u: beta },
                estimate: StateEstimate { mean_mg_dl: x_hat, var_mg2_dl2: 0.0 },
                nutrition_mg_dl_per_h: d, target: TargetRange { low: 80.0, high: target }, hold_h: hold,
                latest_bg_mg_dl: x_hat, hypo_threshold_mg_dl: 100.0, dextrose_g: None,
                previous_rate_u_per_h: 0.0, se_ln_beta: 0.0, whole_fit: None, innovation_z: None, weight_kg: 80.0,
                history: Default::default(),
            };
            let a = paper_lqg(&i, LqrWeights::default(), &Envelope::default());
            prop_assert!((0.0..=25.0).contains(&a.rate_u_per_h));
            let tenths = a.rate_u_per_h * 10.0;
            prop_assert!((tenths - tenths.round()).abs() < 1e-6);
            if x_hat < 100.0 { prop_assert!(a.rate_u_per_h.abs() < 1e-12); }
        }
    }
}
