//! The safety envelope every controller's advice is held in, and the vocabulary of advice:
//! what a controller is given ([`ControlInputs`]), what it answers ([`ControlAdvice`]), the
//! guards that changed it ([`Guard`]) and the reasons no advice is given ([`Unavailable`]).
//!
//! The envelope ([`hold_in_envelope`]), in order, each step recorded as a [`Guard`] when it
//! changes the advice:
//! 1. clip to `[0, max_rate]` (the paper's 25 U/h cap);
//! 2. round to the pump increment;
//! 3. hypoglycaemia guard: latest BG below the chart's hold threshold gives 0 U/h, whatever the
//!    model says;
//! 4. the chart's dextrose rescue is carried over unchanged (the controller doses insulin; it
//!    does not replace the treatment of hypoglycaemia).

use serde::Serialize;

use crate::model::{Params, StateEstimate};
use crate::protocol::TargetRange;

/// The safety envelope every controller's advice is held in, and the limits of when advice is
/// given at all.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Envelope {
    /// Upper limit of the advice (U/h); the paper's 25.
    pub max_rate_u_per_h: f64,
    /// Pump increment the delivered advice is rounded to (U/h).
    pub pump_increment_u_per_h: f64,
    /// A last BG older than this (h) makes the LQG advice unavailable.
    pub stale_after_h: f64,
    /// Hold interval used when the next check is unknown (h).
    pub default_hold_h: f64,
    /// Fewer hours than this between the window's first and last BG make the model advice
    /// unavailable (`too_little_data`, `spec/risk-aware.md` R7).
    pub min_glucose_span_h: f64,
    /// Fewer BG values than this in the window make the model advice unavailable
    /// (`too_little_data`).
    pub min_glucose_values: usize,
    /// Under this many hours of BG data the advice carries the warning `short_window`.
    pub short_window_below_h: f64,
    /// Measurement-noise variance of the starting BG in the Kalman estimate ((mg/dL)^2); 0 as in
    /// the MSG fit.
    pub measurement_var_mg2_dl2: f64,
}

/// With the ward's prior, `too_little_data` applies under this many hours of BG data (the prior
/// carries what a short window cannot tell).
pub const PRIOR_MIN_GLUCOSE_SPAN_H: f64 = 4.0;
/// With the ward's prior, `too_little_data` applies under this many BG values.
pub const PRIOR_MIN_GLUCOSE_VALUES: usize = 3;

impl Envelope {
    /// The envelope for fits with the ward's prior: advice from 4 h and 3 BG values on
    /// ([`PRIOR_MIN_GLUCOSE_SPAN_H`], [`PRIOR_MIN_GLUCOSE_VALUES`]), the rest unchanged.
    pub fn with_prior(self) -> Envelope {
        Envelope {
            min_glucose_span_h: self.min_glucose_span_h.min(PRIOR_MIN_GLUCOSE_SPAN_H),
            min_glucose_values: self.min_glucose_values.min(PRIOR_MIN_GLUCOSE_VALUES),
            ..self
        }
    }
}

impl Default for Envelope {
    fn default() -> Self {
        Self {
            max_rate_u_per_h: 25.0,
            pump_increment_u_per_h: 0.1,
            stale_after_h: 4.0,
            default_hold_h: 1.0,
            min_glucose_span_h: 12.0,
            min_glucose_values: 6,
            short_window_below_h: 20.0,
            measurement_var_mg2_dl2: 0.0,
        }
    }
}

/// Why the LQG advice is not given. When several apply, the first in declaration order is the
/// one reported.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Unavailable {
    /// No non-zero insulin in the window: the insulin effect cannot be learned. The paper's
    /// rule: the controller starts after the first dose given by the local protocol.
    NoInsulinInWindow,
    /// Fewer than three BG values in the window.
    TooFewGlucoseValues,
    /// Too little BG data for the fit to be trusted: under the envelope's hours between the
    /// first and last BG, or under its count of values (`spec/risk-aware.md` R7).
    TooLittleData,
    /// The last BG is older than the staleness limit.
    StaleGlucose,
    /// The fit did not converge.
    FitNotConverged,
    /// The fitted insulin effect `beta` sits at its lower bound: the data do not tell how much
    /// insulin lowers glucose, and a rate computed from it would be a guess (often the cap).
    InsulinEffectNotIdentified,
}

impl Unavailable {
    /// The stable `reason` code.
    pub fn code(self) -> &'static str {
        match self {
            Unavailable::NoInsulinInWindow => "no_insulin_in_window",
            Unavailable::TooFewGlucoseValues => "too_few_glucose_values",
            Unavailable::TooLittleData => "too_little_data",
            Unavailable::StaleGlucose => "stale_glucose",
            Unavailable::FitNotConverged => "fit_not_converged",
            Unavailable::InsulinEffectNotIdentified => "insulin_effect_not_identified",
        }
    }

    /// Text for the clinician; the staleness limit is the envelope's.
    pub fn message(self, envelope: &Envelope) -> String {
        match self {
            Unavailable::NoInsulinInWindow => {
                "no insulin was given in the last 24 h, so the insulin effect cannot be estimated; follow the protocol until its first dose".into()
            }
            Unavailable::TooFewGlucoseValues => "fewer than 3 glucose values in the last 24 h; follow the protocol".into(),
            Unavailable::TooLittleData => format!(
                "the last 24 h hold under {:.0} h of glucose data or fewer than {} values: too little to fit the model; follow the protocol",
                envelope.min_glucose_span_h, envelope.min_glucose_values
            ),
            Unavailable::StaleGlucose => format!(
                "the last glucose value is more than {} h old; measure glucose and ask again",
                envelope.stale_after_h
            ),
            Unavailable::FitNotConverged => "the model fit did not converge on this window; follow the protocol".into(),
            Unavailable::InsulinEffectNotIdentified => "the last 24 h do not show how much insulin lowers this patient's glucose (the fitted effect is at its lower bound), so no model rate is given; follow the protocol".into(),
        }
    }
}

/// A guard that changed or qualified the advice.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Guard {
    /// The raw rate was above the cap and was lowered to it.
    CappedAtMaximum {
        /// The cap (U/h).
        max_rate_u_per_h: f64,
    },
    /// The raw rate was negative and was raised to 0.
    ClippedAtZero,
    /// The latest BG was below the chart's hold threshold: 0 U/h.
    Hypoglycaemia {
        /// Latest BG (mg/dL).
        latest_bg_mg_dl: f64,
        /// The chart's threshold (mg/dL).
        threshold_mg_dl: f64,
    },
    /// The chart's dextrose rescue is carried with the LQG advice.
    DextroseFromProtocol {
        /// Grams of D50.
        grams: f64,
    },
    /// A bound of the risk-bounded controller lowered or raised the rate.
    Bound {
        /// Which bound.
        kind: BoundKind,
        /// The bound's value (U/h).
        value_u_per_h: f64,
        /// True for the bound that set the rate.
        binding: bool,
    },
    /// Even no insulin leaves more than alpha chance of BG below the low limit: 0 U/h and a
    /// check in 15 minutes.
    RiskAtZeroInsulin {
        /// `u_max` (U/h), negative.
        u_max_u_per_h: f64,
        /// The low limit (mg/dL).
        low_mg_dl: f64,
        /// The accepted chance (alpha).
        alpha: f64,
    },
}

/// The bounds of the risk-bounded controller (`spec/risk-aware.md`), each with the limits it
/// keeps, so that its text gives numbers, not names.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BoundKind {
    /// `u_max`: the chance of BG below the low limit before the next check is at most alpha.
    HypoglycaemiaRiskCap {
        /// alpha.
        alpha: f64,
        /// The low limit (mg/dL).
        low_mg_dl: f64,
        /// How late a check may come and still be covered (h).
        late_margin_h: f64,
    },
    /// `u_eq`: the equilibrium under the rate stays at or above the floor.
    EquilibriumCap {
        /// The floor (mg/dL).
        floor_mg_dl: f64,
    },
    /// At most the step limit above the rate in force.
    StepLimit {
        /// The largest rise per decision (U/h).
        step_u_per_h: f64,
    },
    /// `u_hi`: the chance of BG above the high limit at the next check is at most 10%.
    HyperglycaemiaFloor {
        /// The high limit (mg/dL).
        high_mg_dl: f64,
        /// The accepted chance above it.
        probability: f64,
    },
}

impl BoundKind {
    /// Stable machine code.
    pub fn code(self) -> &'static str {
        match self {
            BoundKind::HypoglycaemiaRiskCap { .. } => "hypoglycaemia_risk_cap",
            BoundKind::EquilibriumCap { .. } => "equilibrium_cap",
            BoundKind::StepLimit { .. } => "step_limit",
            BoundKind::HyperglycaemiaFloor { .. } => "hyperglycaemia_floor",
        }
    }
}

impl Guard {
    /// Stable machine code.
    pub fn code(&self) -> &'static str {
        match self {
            Guard::CappedAtMaximum { .. } => "capped_at_max_rate",
            Guard::ClippedAtZero => "clipped_at_zero",
            Guard::Hypoglycaemia { .. } => "hypoglycaemia_guard",
            Guard::DextroseFromProtocol { .. } => "dextrose_from_protocol",
            Guard::Bound { kind, .. } => kind.code(),
            Guard::RiskAtZeroInsulin { .. } => "risk_at_zero_insulin",
        }
    }

    /// Text for the clinician.
    pub fn message(&self) -> String {
        match self {
            Guard::CappedAtMaximum { max_rate_u_per_h } => {
                format!("the model asked for more than {max_rate_u_per_h} U/h; capped")
            }
            Guard::ClippedAtZero => "the model asked for a negative rate; 0 U/h".into(),
            Guard::Hypoglycaemia { latest_bg_mg_dl, threshold_mg_dl } => {
                format!(
                    "latest BG {latest_bg_mg_dl:.0} mg/dL is below {threshold_mg_dl:.0} mg/dL: insulin 0 U/h whatever the model says"
                )
            }
            Guard::DextroseFromProtocol { grams } => format!("give {grams} g D50 as the protocol prescribes"),
            Guard::Bound { kind, value_u_per_h, binding } => {
                let what = match *kind {
                    BoundKind::HypoglycaemiaRiskCap { alpha, low_mg_dl, late_margin_h } => format!(
                        "the chance of BG below {low_mg_dl:.0} mg/dL at any time up to the next check (and {:.0} min after it, in case the check is late) stays at most {:.0}% up to",
                        late_margin_h * 60.0,
                        alpha * 100.0
                    ),
                    BoundKind::EquilibriumCap { floor_mg_dl } => format!(
                        "if the next check never came, BG would settle at or above {floor_mg_dl:.0} mg/dL only up to"
                    ),
                    BoundKind::StepLimit { step_u_per_h } => {
                        format!("the rate may rise by at most {step_u_per_h:.1} U/h per decision, to")
                    }
                    BoundKind::HyperglycaemiaFloor { high_mg_dl, probability } => format!(
                        "keeping the chance of BG above {high_mg_dl:.0} mg/dL at the next check at most {:.0}% needs at least",
                        probability * 100.0
                    ),
                };
                let role = if *binding { "; this bound set the rate" } else { "" };
                format!("{what} {value_u_per_h:.2} U/h{role}")
            }
            Guard::RiskAtZeroInsulin { u_max_u_per_h: _, low_mg_dl, alpha } => format!(
                "even with no insulin the forecast gives more than a {:.0}% chance of BG below {low_mg_dl:.0} mg/dL before the next check: 0 U/h, check BG in 15 minutes",
                alpha * 100.0
            ),
        }
    }

    /// The value of a bound (U/h), for the guards that have one.
    pub fn value_u_per_h(&self) -> Option<f64> {
        match self {
            Guard::Bound { value_u_per_h, .. } => Some(*value_u_per_h),
            Guard::RiskAtZeroInsulin { u_max_u_per_h, .. } => Some(*u_max_u_per_h),
            Guard::CappedAtMaximum { max_rate_u_per_h } => Some(*max_rate_u_per_h),
            _ => None,
        }
    }

    /// True for the bound that set the rate.
    pub fn binding(&self) -> bool {
        matches!(self, Guard::Bound { binding: true, .. } | Guard::RiskAtZeroInsulin { .. })
    }
}

/// The values of the risk-bounded controller's bounds at one decision (U/h).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RiskBounds {
    /// `u_max`, the hypoglycaemia chance constraint (by quadrature, `risk-aware.md` R1).
    pub u_max: f64,
    /// The first build's closed form of `u_max`, for comparison (never used for the rate).
    pub u_max_closed_form: f64,
    /// `u_eq`, the equilibrium cap.
    pub u_eq: f64,
    /// The rate in force plus the step limit, `u_prev + max(3, 0.5 u_prev)` (R5).
    pub u_step: f64,
    /// `u_hi`, the hyperglycaemia floor.
    pub u_hi: f64,
}

/// What the controller needs at the decision time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlInputs {
    /// The fitted parameters.
    pub params: Params,
    /// Kalman estimate of BG at the decision time.
    pub estimate: StateEstimate,
    /// Nutrition at the decision time (mg/dL/h).
    pub nutrition_mg_dl_per_h: f64,
    /// The target range in force: the chart's, or the window's override. The paper's LQG aims
    /// at its top, the risk-bounded one at its middle.
    pub target: TargetRange,
    /// The rate in force at the decision time (U/h; 0 during a hold).
    pub previous_rate_u_per_h: f64,
    /// Standard error of ln beta from the fit's observed information (clamped to [0, 1]).
    pub se_ln_beta: f64,
    /// The last BG's one-step innovation in standard deviations (measured minus forecast from
    /// the previous BG), when there is a previous BG.
    pub innovation_z: Option<f64>,
    /// Hours until the next intervention (the chart's next check).
    pub hold_h: f64,
    /// The latest measured BG (mg/dL).
    pub latest_bg_mg_dl: f64,
    /// The chart's hold threshold (mg/dL).
    pub hypo_threshold_mg_dl: f64,
    /// The chart's dextrose rescue, if any (g D50).
    pub dextrose_g: Option<f64>,
    /// Body weight (kg), for the rise a dextrose dose gives.
    pub weight_kg: f64,
}

/// The capped LQG advice with everything that explains it.
#[derive(Debug, Clone, PartialEq)]
pub struct ControlAdvice {
    /// The rate to deliver (U/h): clipped, rounded, guarded.
    pub rate_u_per_h: f64,
    /// The controller's raw output (U/h).
    pub raw_rate_u_per_h: f64,
    /// True when clipping to `[0, max]` changed the raw rate.
    pub capped: bool,
    /// When to measure next (h after the decision): the chart's next check, or earlier.
    pub next_check_after_h: f64,
    /// The target `x_r` (mg/dL).
    pub target_mg_dl: f64,
    /// `x_hat` (mg/dL).
    pub state_estimate_mg_dl: f64,
    /// `u_r` (U/h).
    pub steady_state_rate_u_per_h: f64,
    /// `K` ((U/h) per mg/dL).
    pub gain: f64,
    /// The hold interval `h` the gain was computed for (h).
    pub hold_interval_h: f64,
    /// Every guard that fired.
    pub guards: Vec<Guard>,
    /// What only the configured controller says.
    pub detail: ControllerDetail,
}

/// What one controller says beyond the common core of [`ControlAdvice`]: a new controller is a
/// new arm here, and the compiler finds every place that reads it.
#[derive(Debug, Clone, PartialEq)]
pub enum ControllerDetail {
    /// The paper's LQG says nothing more.
    Paper,
    /// The risk-bounded LQG.
    RiskBounded {
        /// The paper controller's capped, rounded, guarded rate (U/h), which the bounds moved.
        paper_rate_u_per_h: f64,
        /// The bounds, each computed whether or not it moved the rate.
        bounds: RiskBounds,
        /// The last BG fell faster than the model expected (`bg_fell_faster_than_model`).
        surprise: bool,
    },
}

impl ControlAdvice {
    /// The controller that gave it.
    pub fn controller(&self) -> super::ControllerKind {
        match self.detail {
            ControllerDetail::Paper => super::ControllerKind::Paper,
            ControllerDetail::RiskBounded { .. } => super::ControllerKind::RiskBounded,
        }
    }

    /// The paper controller's rate (U/h): this one's under the paper's controller.
    pub fn paper_rate_u_per_h(&self) -> f64 {
        match self.detail {
            ControllerDetail::Paper => self.rate_u_per_h,
            ControllerDetail::RiskBounded { paper_rate_u_per_h, .. } => paper_rate_u_per_h,
        }
    }

    /// The risk-bounded controller's bounds.
    pub fn bounds(&self) -> Option<RiskBounds> {
        match self.detail {
            ControllerDetail::Paper => None,
            ControllerDetail::RiskBounded { bounds, .. } => Some(bounds),
        }
    }

    /// The last BG fell faster than the model expected (only the risk-bounded controller looks).
    pub fn surprise(&self) -> bool {
        matches!(self.detail, ControllerDetail::RiskBounded { surprise: true, .. })
    }
}

/// Clips `raw` to `[0, max]`, rounds it with `round` and applies the hypoglycaemia guard and the
/// chart's dextrose: the envelope every controller's rate passes through. Returns the rate.
pub(super) fn hold_in_envelope(
    raw: f64,
    inputs: &ControlInputs,
    settings: &Envelope,
    round: fn(f64, f64) -> f64,
    guards: &mut Vec<Guard>,
) -> f64 {
    let clipped = raw.clamp(0.0, settings.max_rate_u_per_h);
    if raw > settings.max_rate_u_per_h {
        guards.push(Guard::CappedAtMaximum { max_rate_u_per_h: settings.max_rate_u_per_h });
    } else if raw < 0.0 {
        guards.push(Guard::ClippedAtZero);
    }
    // NaN never reaches here in practice (parameters are bounded); if it did, give nothing.
    let mut rate = if clipped.is_finite() {
        round(clipped, settings.pump_increment_u_per_h).min(settings.max_rate_u_per_h)
    } else {
        0.0
    };
    if inputs.latest_bg_mg_dl < inputs.hypo_threshold_mg_dl {
        rate = 0.0;
        guards.push(Guard::Hypoglycaemia {
            latest_bg_mg_dl: inputs.latest_bg_mg_dl,
            threshold_mg_dl: inputs.hypo_threshold_mg_dl,
        });
    }
    if let Some(grams) = inputs.dextrose_g {
        guards.push(Guard::DextroseFromProtocol { grams });
    }
    rate
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_unavailable_reasons_are_ordered_as_the_spec_lists_them() {
        let mut all = [
            Unavailable::InsulinEffectNotIdentified,
            Unavailable::FitNotConverged,
            Unavailable::StaleGlucose,
            Unavailable::NoInsulinInWindow,
            Unavailable::TooFewGlucoseValues,
        ];
        all.sort();
        let codes: Vec<_> = all.iter().map(|u| u.code()).collect();
        assert_eq!(
            codes,
            [
                "no_insulin_in_window",
                "too_few_glucose_values",
                "stale_glucose",
                "fit_not_converged",
                "insulin_effect_not_identified"
            ]
        );
    }
}
