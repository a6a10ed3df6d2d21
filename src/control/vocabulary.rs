//! What a controller is given ([`ControlInputs`]), what it answers ([`ControlAdvice`], with
//! what only one controller says in [`ControllerDetail`]) and the reasons no advice is given
//! ([`Unavailable`]).

use super::envelope::{Envelope, History};
use super::guard::Guard;
use crate::model::{Params, StateEstimate};
use crate::protocol::TargetRange;

/// Why the LQG advice is not given. When several apply, the first in declaration order is the
/// one reported.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Unavailable {
    /// Subcutaneous insulin given in the window still acts (S7): the model knows nothing of
    /// its absorption, so it gives no rate; the chart stands.
    SubcutaneousInsulinActive,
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
            Unavailable::SubcutaneousInsulinActive => "subcutaneous_insulin_active",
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
            Unavailable::SubcutaneousInsulinActive => "subcutaneous insulin given in the last hours still acts, and the model cannot tell how much: no model advice; follow the chart".into(),
            Unavailable::NoInsulinInWindow => {
                "no insulin was given in the last 24 h, so the insulin effect cannot be estimated; follow the protocol until its first dose".into()
            }
            Unavailable::TooFewGlucoseValues => "fewer than 3 glucose values in the last 24 h; follow the protocol".into(),
            Unavailable::TooLittleData => format!(
                "the last 24 h hold under {:.0} h of glucose data or fewer than {} values: too little to fit the model; follow the protocol",
                envelope.min_glucose_span_h, envelope.min_glucose_values
            ),
            Unavailable::StaleGlucose => {
                "the last glucose value is too old to act on (older than the chart's longest wait for a check and 1 h); measure BG now and ask again".into()
            }
            Unavailable::FitNotConverged => "the model fit did not converge on this window; follow the protocol".into(),
            Unavailable::InsulinEffectNotIdentified => "the last 24 h do not show how much insulin lowers this patient's glucose (the fitted effect is at its lower bound), so no model rate is given; follow the protocol".into(),
        }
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
#[derive(Debug, Clone, PartialEq)]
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
    /// The whole fit's posterior (the covariance of `(ln G_b, ln gamma, ln beta, ln sigma)`
    /// at the fit and the nested posterior), when the settings ask for the whole fit's spread
    /// and the fit gives one (`risk-aware.md` R8).
    pub whole_fit: Option<super::joint::WholeFitPosterior>,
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
    /// What the envelope's clinical rules read of the window (the last fall, the last low, a
    /// nutrition cut, a jump of the latest reading, the chart's safety action), read once.
    pub history: History,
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
        /// The rate in force was kept: BG steady inside the target for 6 h and staying there
        /// (`hold_when_steady`; `rate_held_steady`).
        held_steady: bool,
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

    /// The rate in force was kept because the patient is steady inside the target (only the
    /// risk-bounded controller holds).
    pub fn held_steady(&self) -> bool {
        matches!(self.detail, ControllerDetail::RiskBounded { held_steady: true, .. })
    }

    /// The last BG fell faster than the model expected (only the risk-bounded controller looks).
    pub fn surprise(&self) -> bool {
        matches!(self.detail, ControllerDetail::RiskBounded { surprise: true, .. })
    }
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
        assert!(Unavailable::SubcutaneousInsulinActive < Unavailable::NoInsulinInWindow);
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
