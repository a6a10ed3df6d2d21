//! The recommendation as it travels: the body of `POST /v1/recommendations`'s answer (without
//! `id`, `created_at` and `audit`), one output line of `recommend`, and what the audit record
//! stores. Field names are the published contract (`lqg`, `forecast.lqg`, ...) whichever
//! controller is configured.
//!
//! Numbers are rounded here, once, to a precision that means something at the bedside
//! ([`precision`]); the response and the audit record carry the same rounded values because the
//! record stores this very body.

use serde::{Deserialize, Serialize};
use time::{Duration, OffsetDateTime};

use crate::advice::{Advice, AdviceSettings, engine_version};
use crate::control::Guard;
use crate::local_time::WardZone;
use crate::model::ForecastPoint;
use crate::protocol::{Chart, Hold, TargetRange};
use crate::units::GlucoseUnit;
use crate::window::{Warning, Window};
use crate::wording::Wording;

/// The decimals each kind of quantity is rounded to.
pub mod precision {
    /// Glucose (mg/dL): estimates, forecasts, targets, changes per hour.
    pub const GLUCOSE_MG_DL: i32 = 1;
    /// Insulin rates (U/h), boluses (U), dextrose (g).
    pub const RATE_U_PER_H: i32 = 2;
    /// The LQR gain ((U/h) per mg/dL): 5 decimals keep 3 significant digits at typical gains.
    pub const GAIN: i32 = 5;
    /// Hours (hold intervals): 3 decimals is under 4 s.
    pub const HOURS: i32 = 3;
    /// The negative log-likelihood.
    pub const NEG_LOG_LIKELIHOOD: i32 = 3;
    /// Probabilities: 3 decimals, a tenth of a percentage point.
    pub const PROBABILITY: i32 = 3;
    /// The fitted parameters: significant digits, so that the recorded negative
    /// log-likelihood is reproduced from the recorded parameters within 1e-3 of its size or
    /// 0.005 (a sigma of 1.4 mg/dL on a CGM window is not enough). Four digits missed on one of
    /// 300 simulated days (a 5-minute CGM day: 1.173 recorded, 1.181 from the record); five
    /// reproduce all of them (`tests/engine/model_numerics.rs`).
    pub const PARAMETER_SIGNIFICANT_DIGITS: i32 = 5;
    /// Shares (the prior's part of what is known): 2 decimals, a percentage point.
    pub const SHARE: i32 = 2;
}

/// `x` rounded to `digits` significant digits.
pub fn round_significant(x: f64, digits: i32) -> f64 {
    if x == 0.0 || !x.is_finite() {
        return x;
    }
    let magnitude = x.abs().log10().floor() as i32;
    round_to(x, digits - 1 - magnitude)
}

/// `x` rounded to `decimals` places, with `-0` written as `0`.
pub fn round_to(x: f64, decimals: i32) -> f64 {
    let f = 10f64.powi(decimals);
    (x * f).round() / f + 0.0
}

fn glucose(x: f64) -> f64 {
    round_to(x, precision::GLUCOSE_MG_DL)
}

fn rate(x: f64) -> f64 {
    round_to(x, precision::RATE_U_PER_H)
}

/// A code and a message.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Coded {
    /// Stable code.
    pub code: String,
    /// Text for the clinician.
    pub message: String,
}

impl From<&Warning> for Coded {
    fn from(w: &Warning) -> Self {
        Coded { code: w.code.to_string(), message: w.message.clone() }
    }
}

/// The recommendation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Recommendation {
    /// The patient id of the window.
    pub patient_id: String,
    /// The window's decision time (RFC 3339).
    #[serde(with = "time::serde::rfc3339")]
    pub decision_time: OffsetDateTime,
    /// See [`engine_version`].
    pub engine_version: String,
    /// The chart's advice.
    pub protocol: ProtocolAdvice,
    /// The controller's advice, or why it is unavailable (`lqg` for compatibility).
    pub lqg: LqgSection,
    /// The fitted model; `null` with fewer than 2 glucose values.
    pub model: Option<ModelSection>,
    /// Forecasts under each advice (empty when the controller's advice is unavailable).
    pub forecast: ForecastSection,
    /// The next BG check (the chart's).
    #[serde(with = "time::serde::rfc3339")]
    pub next_check_at: OffsetDateTime,
    /// Defaults applied, records ignored, forecasts withheld, parameters at bounds.
    pub warnings: Vec<Coded>,
    /// Hours between the first and last BG of the window the fit saw (absent in records made
    /// before engine `msg-lqg 4`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub glucose_span_h: Option<f64>,
    /// CDS Hooks order-sign: the rate of the draft order being signed and its risk, beside
    /// the advice.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub order: Option<OrderSection>,
    /// The glucose unit of the window's latest reading as sent: the unit the card and the
    /// pages show BG in (every number of this JSON stays in mg/dL). Absent in records made
    /// before engine `msg-lqg 6`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub glucose_unit_sent: Option<GlucoseUnit>,
    /// Readings left out of the model's fit as implausible (`reading_excluded`); the chart and
    /// the safety rules saw them.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub excluded_readings: Vec<ReadingOut>,
}

/// A reading named in the answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReadingOut {
    /// When it was taken.
    #[serde(with = "time::serde::rfc3339")]
    pub time: OffsetDateTime,
    /// Its value (mg/dL).
    pub value_mg_dl: f64,
}

/// The order being signed (CDS Hooks order-sign).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OrderSection {
    /// The draft order's rate (U/h).
    pub rate_u_per_h: f64,
    /// Its risk, from the same forecast as the advice's (absent when the model is unavailable).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub risk: Option<RiskOut>,
}

/// The chart's advice.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProtocolAdvice {
    /// Chart id.
    pub id: String,
    /// Chart file version.
    pub version: String,
    /// Chart target (mg/dL).
    pub target_mg_dl: TargetRange,
    /// Rate to set now (U/h).
    pub rate_u_per_h: f64,
    /// Bolus to give now (U).
    pub bolus_u: Option<f64>,
    /// When to measure BG next.
    #[serde(with = "time::serde::rfc3339")]
    pub next_check_at: OffsetDateTime,
    /// Any hold.
    pub hold: Option<HoldSection>,
    /// Dextrose to give now (g D50).
    pub dextrose_g: Option<f64>,
    /// The rule that fired, in words.
    pub rule: String,
    /// The chart's whole action in words with its numbers: "Stop the insulin. Give 12.5 g D50
    /// (25 mL) now. Recheck BG in 15 min." (absent in records made before engine `msg-lqg 6`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action: Option<String>,
    /// Call the physician: for the rate in force or the rate advised, and always above the
    /// service's cap.
    pub call_physician: bool,
    /// The change per hour the chart used (mg/dL/h).
    pub change_mg_dl_per_h: f64,
}

/// A hold, with the restart time for a timed hold.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum HoldSection {
    /// Stopped until a later check resumes it.
    Stopped,
    /// Restarts by itself.
    Timed {
        /// Length (min).
        minutes: f64,
        /// Restart rate (U/h).
        then_rate_u_per_h: f64,
        /// Restart time.
        #[serde(with = "time::serde::rfc3339")]
        restart_at: OffsetDateTime,
    },
}

/// The controller's section (`lqg` on the wire).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "status", rename_all = "snake_case")]
// The available section is the common case and is read in place everywhere; boxing it would
// change every match for no measured gain.
#[allow(clippy::large_enum_variant)]
pub enum LqgSection {
    /// The advice, with its basis.
    Available {
        /// The configured controller: `paper` or `risk-bounded` (absent in records made before
        /// engine `msg-lqg 3`).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        controller: Option<String>,
        /// Rate to deliver (U/h), clipped, rounded and guarded.
        rate_u_per_h: f64,
        /// The paper controller's capped, rounded rate (U/h), whichever controller advises.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        paper_rate_u_per_h: Option<f64>,
        /// When to measure BG next under this advice: the chart's next check or earlier.
        #[serde(default, skip_serializing_if = "Option::is_none", with = "time::serde::rfc3339::option")]
        next_check_at: Option<OffsetDateTime>,
        /// The controller's rate before clipping and rounding (U/h): after the risk bounds under
        /// the risk-bounded controller.
        raw_rate_u_per_h: f64,
        /// Clipping to [0, 25] U/h changed the raw rate.
        capped: bool,
        /// The target `x_r` (mg/dL).
        target_mg_dl: f64,
        /// The Kalman estimate at the decision time (mg/dL).
        state_estimate_mg_dl: f64,
        /// Its standard deviation (mg/dL).
        state_sd_mg_dl: f64,
        /// `u_r` (U/h).
        steady_state_rate_u_per_h: f64,
        /// `K` ((U/h) per mg/dL).
        gain: f64,
        /// Hold interval of the gain (h).
        hold_interval_h: f64,
        /// Dextrose carried over from the chart (g D50).
        dextrose_g: Option<f64>,
        /// Every guard and bound that changed or qualified the rate.
        guards: Vec<GuardOut>,
        /// The chance of low and high BG under this rate and under the chart's, up to the next
        /// check.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        risk: Option<RiskSection>,
    },
    /// Not given.
    Unavailable {
        /// The configured controller (absent in records made before engine `msg-lqg 3`).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        controller: Option<String>,
        /// Stable reason code.
        reason: String,
        /// Text for the clinician.
        message: String,
    },
}

/// A guard or bound, with its value and whether it set the rate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GuardOut {
    /// Stable code.
    pub code: String,
    /// Text for the clinician.
    pub message: String,
    /// The bound's value (U/h), for the guards that have one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub value_u_per_h: Option<f64>,
    /// True for the bound that set the rate.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub binding: bool,
}

/// The risk figures of both rates.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RiskSection {
    /// Under the controller's advised rate.
    pub lqg: RiskOut,
    /// Under the chart's rate (and hold).
    pub protocol: RiskOut,
    /// Under the controller's rate with the uncertainty of insulin sensitivity alone (the
    /// figures of engine `msg-lqg 6`), when the figures above carry the whole fit's: for
    /// comparison, never for a decision.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lqg_beta_only: Option<RiskOut>,
    /// True within the hour after a reading below the chart's low or after dextrose: the
    /// chances of BG above 250 are kept here for the record, and pages and cards do not show
    /// them (a nurse treating a low is not told of a high the insulin would need).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub after_low: bool,
}

/// The risk of one rate, from the same forecast with the uncertainty of insulin sensitivity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RiskOut {
    /// Largest chance of BG below 70 mg/dL at any 15-minute point from now to the controller's
    /// next check plus the late margin.
    pub p_below_70_before_next_check: f64,
    /// The same below 80 mg/dL.
    pub p_below_80_before_next_check: f64,
    /// Chance of BG above 250 mg/dL at the controller's next check.
    pub p_above_250_at_next_check: f64,
    /// Chance of BG below 70 mg/dL at the controller's next check itself: what the reading
    /// then can confirm (absent in records made before engine `msg-lqg 4`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p_below_70_at_next_check: Option<f64>,
    /// The same below 80 mg/dL.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p_below_80_at_next_check: Option<f64>,
}

impl From<crate::control::RiskFigures> for RiskOut {
    fn from(r: crate::control::RiskFigures) -> Self {
        let p = |x: f64| round_to(x, precision::PROBABILITY);
        RiskOut {
            p_below_70_before_next_check: p(r.p_below_70),
            p_below_80_before_next_check: p(r.p_below_80),
            p_above_250_at_next_check: p(r.p_above_250),
            p_below_70_at_next_check: Some(p(r.p_below_70_at_check)),
            p_below_80_at_next_check: Some(p(r.p_below_80_at_check)),
        }
    }
}

/// The fitted model's parameters, rounded.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ParamsSection {
    /// `G_b` (mg/dL).
    pub basal_glucose_mg_dl: f64,
    /// `gamma` (1/h).
    pub gamma_per_h: f64,
    /// `sigma` (mg/dL).
    pub sigma_mg_dl: f64,
    /// `beta` (mg/dL per U).
    pub beta_mg_dl_per_u: f64,
}

impl ParamsSection {
    /// The parameters to [`precision::PARAMETER_SIGNIFICANT_DIGITS`] significant digits.
    pub fn of(p: &crate::model::Params) -> Self {
        let sig = |x: f64| round_significant(x, precision::PARAMETER_SIGNIFICANT_DIGITS);
        ParamsSection {
            basal_glucose_mg_dl: sig(p.basal_glucose_mg_dl),
            gamma_per_h: sig(p.gamma_per_h),
            sigma_mg_dl: sig(p.sigma_mg_dl),
            beta_mg_dl_per_u: sig(p.beta_mg_dl_per_u),
        }
    }

    /// The engine's parameters at these values.
    pub fn params(&self) -> crate::model::Params {
        crate::model::Params {
            basal_glucose_mg_dl: self.basal_glucose_mg_dl,
            gamma_per_h: self.gamma_per_h,
            sigma_mg_dl: self.sigma_mg_dl,
            beta_mg_dl_per_u: self.beta_mg_dl_per_u,
        }
    }
}

/// The fitted model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelSection {
    /// Always `MSG`.
    pub name: String,
    /// The parameters.
    pub params: ParamsSection,
    /// At the parameters.
    pub neg_log_likelihood: f64,
    /// BG values in the 24 h window.
    pub bg_values_used: usize,
    /// Whether the fit converged.
    pub converged: bool,
    /// Identifiability warnings.
    pub warnings: Vec<Coded>,
    /// Present when the fit used the ward's prior (maximum a posteriori); absent for a
    /// maximum-likelihood fit. The prior's provenance is in the audit record's settings.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prior: Option<PriorSection>,
    /// Present when the fit followed a rise of basal glucose within the window (engine
    /// msg-lqg 10): the fit's data are the window's with `added_nutrition_mg_dl_per_h` added
    /// to the nutrition before `at`, so that the parameters describe the patient since then.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub basal_change: Option<BasalChangeSection>,
}

/// A change of basal glucose the fit followed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BasalChangeSection {
    /// The reading the change begins at.
    #[serde(with = "time::serde::rfc3339")]
    pub at: OffsetDateTime,
    /// Basal glucose before the change, where the change was searched (mg/dL).
    pub before_mg_dl: f64,
    /// Basal glucose since (mg/dL).
    pub after_mg_dl: f64,
    /// What the fit added to the nutrition before `at` (mg/dL/h; negative for a rise), to five
    /// significant digits: the record's data are reproduced from it.
    pub added_nutrition_mg_dl_per_h: f64,
    /// The likelihood ratio of the change against none.
    pub statistic: f64,
}

/// How much the prior (the shipped population prior or a ward's) carried in a fit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PriorSection {
    /// The prior's share of the posterior information of ln beta (0: the data decided; 1: the
    /// data added nothing to the prior), to two decimals.
    pub share_of_ln_beta_information: f64,
}

/// Forecasts under each advice.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct ForecastSection {
    /// Under the controller's rate (`lqg` for compatibility).
    pub lqg: Vec<ForecastOut>,
    /// Under the chart's rate (and hold).
    pub protocol: Vec<ForecastOut>,
}

/// A forecast point.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ForecastOut {
    /// The point's time.
    #[serde(with = "time::serde::rfc3339")]
    pub time: OffsetDateTime,
    /// Mean (mg/dL).
    pub mean_mg_dl: f64,
    /// Mean - 2 SD (mg/dL).
    pub low_mg_dl: f64,
    /// Mean + 2 SD (mg/dL).
    pub high_mg_dl: f64,
}

impl Recommendation {
    /// The wire form of `advice` for `window` under `chart`: absolute times, rounded numbers,
    /// messages worded in the unit sent and on `zone`'s clock.
    pub fn new(
        window: &Window,
        chart: &Chart,
        advice: &Advice,
        settings: &AdviceSettings,
        zone: &WardZone,
    ) -> Recommendation {
        let at = |h: f64| window.decision_time + Duration::seconds_f64((h * 3600.0).round());
        let words = Wording::new(zone, window.decision_time, window.glucose_unit_sent);
        let cap = settings.envelope.max_rate_u_per_h;
        let decision = &advice.decision;
        let chart_advice = &decision.chart;
        let out = |points: &[ForecastPoint]| -> Vec<ForecastOut> {
            points
                .iter()
                .map(|p| ForecastOut {
                    time: at(p.t_h),
                    mean_mg_dl: glucose(p.mean_mg_dl),
                    low_mg_dl: glucose(p.low_mg_dl),
                    high_mg_dl: glucose(p.high_mg_dl),
                })
                .collect()
        };
        let forecast = advice
            .forecast
            .as_ref()
            .map(|f| ForecastSection { lqg: out(&f.controller), protocol: out(&f.protocol) })
            .unwrap_or_default();
        let lqg = match &decision.controller {
            Ok(a) => LqgSection::Available {
                controller: Some(a.controller().name().to_string()),
                rate_u_per_h: rate(a.rate_u_per_h),
                paper_rate_u_per_h: Some(rate(a.paper_rate_u_per_h())),
                next_check_at: Some(at(a.next_check_after_h)),
                raw_rate_u_per_h: rate(a.raw_rate_u_per_h),
                capped: a.capped,
                target_mg_dl: glucose(a.target_mg_dl),
                state_estimate_mg_dl: glucose(a.state_estimate_mg_dl),
                state_sd_mg_dl: glucose(decision.estimate.map_or(0.0, |e| e.sd_mg_dl())),
                steady_state_rate_u_per_h: rate(a.steady_state_rate_u_per_h),
                gain: round_to(a.gain, precision::GAIN),
                hold_interval_h: round_to(a.hold_interval_h, precision::HOURS),
                dextrose_g: chart_advice.dextrose_g.map(rate),
                guards: a
                    .guards
                    .iter()
                    .map(|g: &Guard| GuardOut {
                        code: g.code().to_string(),
                        message: g.message(&words, cap),
                        value_u_per_h: g.value_u_per_h().map(rate),
                        binding: g.binding(),
                    })
                    .collect(),
                risk: decision.risk.map(|r| RiskSection {
                    lqg: r.controller.into(),
                    protocol: r.protocol.into(),
                    lqg_beta_only: r.controller_beta_only.map(RiskOut::from),
                    after_low: advice.after_low,
                }),
            },
            Err(reason) => LqgSection::Unavailable {
                controller: Some(settings.controller.name().to_string()),
                reason: reason.code().to_string(),
                message: reason.message(&settings.envelope),
            },
        };
        let model = decision.fit.as_ref().map(|f| ModelSection {
            name: "MSG".into(),
            params: ParamsSection::of(&f.params),
            neg_log_likelihood: round_to(f.neg_log_likelihood, precision::NEG_LOG_LIKELIHOOD),
            bg_values_used: f.bg_values_used,
            converged: f.converged,
            warnings: f.warnings.iter().map(|w| Coded { code: w.code().to_string(), message: w.message() }).collect(),
            prior: f.posterior.map(|p| PriorSection {
                share_of_ln_beta_information: round_to(p.prior_share_ln_beta, precision::SHARE),
            }),
            basal_change: decision.basal_change.map(|c| BasalChangeSection {
                at: at(c.at_h),
                before_mg_dl: glucose(c.before_mg_dl),
                after_mg_dl: glucose(c.after_mg_dl),
                added_nutrition_mg_dl_per_h: round_significant(
                    c.added_nutrition_mg_dl_per_h(),
                    precision::PARAMETER_SIGNIFICANT_DIGITS,
                ),
                statistic: round_to(c.statistic, 1),
            }),
        });
        let next_check_at = at(chart_advice.next_check_after_h);
        let hold = chart_advice.hold.map(|h| match h {
            Hold::Stopped => HoldSection::Stopped,
            Hold::Timed { minutes, then_rate_u_per_h } => HoldSection::Timed {
                minutes,
                then_rate_u_per_h: rate(then_rate_u_per_h),
                restart_at: at(minutes / 60.0),
            },
        });
        Recommendation {
            patient_id: window.patient_id.clone(),
            decision_time: window.decision_time,
            engine_version: engine_version(),
            protocol: ProtocolAdvice {
                id: chart.id().to_string(),
                version: chart.version().to_string(),
                target_mg_dl: chart.target_mg_dl(),
                rate_u_per_h: rate(chart_advice.rate_u_per_h),
                bolus_u: chart_advice.bolus_u.map(rate),
                next_check_at,
                hold,
                dextrose_g: chart_advice.dextrose_g.map(rate),
                rule: words.rule(&chart_advice.rule),
                action: Some(chart_advice.action_text()),
                call_physician: chart_advice.call_physician,
                change_mg_dl_per_h: glucose(chart_advice.change_mg_dl_per_h),
            },
            lqg,
            model,
            forecast,
            next_check_at,
            warnings: advice
                .findings
                .iter()
                .map(|f| Coded { code: f.code().to_string(), message: f.message(&words) })
                .chain(advice.warnings.iter().map(Coded::from))
                .collect(),
            glucose_span_h: Some(round_to(advice.glucose_span_h, precision::HOURS)),
            order: advice.ordered_rate_u_per_h.map(|u| OrderSection {
                rate_u_per_h: rate(u),
                risk: decision.risk.and_then(|r| r.order).map(RiskOut::from),
            }),
            glucose_unit_sent: Some(window.glucose_unit_sent),
            excluded_readings: decision
                .excluded_readings
                .iter()
                .map(|o| ReadingOut { time: at(o.t_h), value_mg_dl: glucose(o.glucose_mg_dl) })
                .collect(),
        }
    }

    /// The controller's status for metrics: `available` or the unavailable reason.
    pub fn controller_status(&self) -> &str {
        match &self.lqg {
            LqgSection::Available { .. } => "available",
            LqgSection::Unavailable { reason, .. } => reason,
        }
    }

    /// The messages of the guards that fired (none when unavailable).
    pub fn lqg_guard_messages(&self) -> Vec<&str> {
        match &self.lqg {
            LqgSection::Available { guards, .. } => guards.iter().map(|g| g.message.as_str()).collect(),
            LqgSection::Unavailable { .. } => Vec::new(),
        }
    }

    /// The codes of the guards that fired (none when unavailable).
    pub fn guard_codes(&self) -> impl Iterator<Item = &str> {
        let guards: &[GuardOut] = match &self.lqg {
            LqgSection::Available { guards, .. } => guards,
            LqgSection::Unavailable { .. } => &[],
        };
        guards.iter().map(|g| g.code.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounding_keeps_the_stated_decimals_and_never_writes_minus_zero() {
        assert_eq!(round_to(5.346145339564416, 2).to_string(), "5.35");
        assert_eq!(round_to(-0.0279563, precision::GAIN).to_string(), "-0.02796");
        assert_eq!(round_to(-0.04, 1).to_string(), "0");
        assert_eq!(round_to(187.3664, 1).to_string(), "187.4");
        assert_eq!(round_significant(1.42349, 4).to_string(), "1.423");
        assert_eq!(round_significant(143.2749, 4).to_string(), "143.3");
        assert_eq!(round_significant(0.0482149, 4).to_string(), "0.04821");
        assert_eq!(round_significant(0.0, 4).to_string(), "0");
    }
}
