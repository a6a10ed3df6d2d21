//! One window in, one recommendation out: the chart's advice, the MSG fit, the capped LQG
//! advice and forecasts under both rates (`spec/service.md` section 3, without `id` and `audit`).
//!
//! The protocol's advice is always given. The LQG advice is given only when it is safe to
//! compute (see [`Unavailable`]); forecasts are given only with it, since they rest on the same
//! fitted model and a fresh state estimate.

use serde::Serialize;
use time::{Duration, OffsetDateTime};

use crate::control::{ControllerSettings, Guard, LqgAdvice, LqgInputs, Unavailable, lqg_advice};
use crate::model::{self, EventGrid, Fit, FitSettings, ForecastPoint, Params, StateEstimate, StepFunction};
use crate::protocol::{Chart, ChartAdvice, ChartInput, Charts, Hold, NoRuleMatched, TargetRange};
use crate::units::dextrose_rise_mg_dl;
use crate::window::{Warning, Window};

/// The engine's version, reported with every recommendation; the number after `msg-lqg` changes
/// whenever the method's numbers can change.
pub fn engine_version() -> String {
    format!("glycemic-cds {} (msg-lqg 1)", env!("CARGO_PKG_VERSION"))
}

/// Settings of the whole recommendation.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct AdviceSettings {
    /// The MSG fit's bounds and search limits.
    pub fit: FitSettings,
    /// Controller and safety envelope.
    pub controller: ControllerSettings,
}

/// Forecast points are this far apart (h).
pub const FORECAST_STEP_H: f64 = 0.5;
/// Forecasts reach at least this far (h), and at least to the next check.
pub const MIN_FORECAST_H: f64 = 2.0;

/// Why no recommendation could be made for a valid window.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AdviceError {
    /// The window names a chart that is not in the set given (it was validated against another).
    #[error("protocol {0:?} is not loaded")]
    UnknownProtocol(String),
    /// The window has no glucose value in its 24 h (validation refuses such windows).
    #[error("no glucose value in the window")]
    NoGlucose,
    /// A chart found no rule: a defect of the chart engine, since loading proves coverage.
    #[error(transparent)]
    Chart(#[from] NoRuleMatched),
}

/// A code and a message.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Coded {
    /// Stable code.
    pub code: &'static str,
    /// Text.
    pub message: String,
}

/// The recommendation.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Recommendation {
    /// As sent.
    pub patient_id: String,
    /// As sent (RFC 3339).
    #[serde(with = "time::serde::rfc3339")]
    pub decision_time: OffsetDateTime,
    /// See [`engine_version`].
    pub engine_version: String,
    /// The chart's advice.
    pub protocol: ProtocolAdvice,
    /// The LQG advice, or why it is unavailable.
    pub lqg: LqgSection,
    /// The fitted model; `null` with fewer than 2 glucose values.
    pub model: Option<ModelSection>,
    /// Forecasts under each advice (empty when the LQG is unavailable).
    pub forecast: Forecasts,
    /// The next BG check (the chart's).
    #[serde(with = "time::serde::rfc3339")]
    pub next_check_at: OffsetDateTime,
    /// Defaults applied, records ignored, forecasts withheld.
    pub warnings: Vec<Warning>,
}

/// The chart's advice, as the response shows it.
#[derive(Debug, Clone, PartialEq, Serialize)]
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
    /// Next BG check.
    #[serde(with = "time::serde::rfc3339")]
    pub next_check_at: OffsetDateTime,
    /// Any hold.
    pub hold: Option<HoldSection>,
    /// Dextrose to give now (g D50).
    pub dextrose_g: Option<f64>,
    /// The rule that fired, in words.
    pub rule: String,
    /// Call the physician.
    pub call_physician: bool,
    /// The change per hour the chart used (mg/dL/h).
    pub change_mg_dl_per_h: f64,
}

/// A hold, with the restart time for a timed hold.
#[derive(Debug, Clone, PartialEq, Serialize)]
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

/// The LQG section.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "status", rename_all = "snake_case")]
pub enum LqgSection {
    /// The advice, with its basis.
    Available {
        /// Rate to deliver (U/h), clipped, rounded and guarded.
        rate_u_per_h: f64,
        /// The controller's raw output (U/h).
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
        /// Every guard that fired.
        guards: Vec<Coded>,
    },
    /// Not given.
    Unavailable {
        /// Stable reason code.
        reason: &'static str,
        /// Text for the clinician.
        message: &'static str,
    },
}

/// The fitted model.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelSection {
    /// Always `MSG`.
    pub name: &'static str,
    /// The parameters, with units in their names.
    pub params: Params,
    /// At the parameters.
    pub neg_log_likelihood: f64,
    /// BG values in the 24 h window.
    pub bg_values_used: usize,
    /// Whether the fit converged.
    pub converged: bool,
    /// Identifiability warnings.
    pub warnings: Vec<Coded>,
}

/// Forecasts under each advice.
#[derive(Debug, Clone, PartialEq, Serialize, Default)]
pub struct Forecasts {
    /// Under the LQG rate.
    pub lqg: Vec<ForecastOut>,
    /// Under the chart's rate (and hold).
    pub protocol: Vec<ForecastOut>,
}

/// A forecast point.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ForecastOut {
    /// When.
    #[serde(with = "time::serde::rfc3339")]
    pub time: OffsetDateTime,
    /// Mean (mg/dL).
    pub mean_mg_dl: f64,
    /// Mean - 2 SD (mg/dL).
    pub low_mg_dl: f64,
    /// Mean + 2 SD (mg/dL).
    pub high_mg_dl: f64,
}

/// Everything the engine worked out, before formatting: for callers (the trial, the
/// retrospective evaluation) that need the numbers rather than the JSON.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    /// The chart's advice.
    pub chart: ChartAdvice,
    /// The fit, if at least 2 BG values.
    pub fit: Option<Fit>,
    /// The LQG advice, or why not.
    pub lqg: Result<LqgAdvice, Unavailable>,
    /// Kalman estimate at the decision time, when the LQG is available.
    pub estimate: Option<StateEstimate>,
}

/// Works out the chart's and the controller's advice for a window.
pub fn decide(window: &Window, chart: &Chart, settings: &AdviceSettings) -> Result<Decision, AdviceError> {
    decide_with_hold(window, chart, settings, None)
}

/// [`decide`], with the LQR's hold interval given (h) when the next intervention is known in
/// advance (the trial knows its next intervention; the service uses the chart's next check).
pub fn decide_with_hold(
    window: &Window,
    chart: &Chart,
    settings: &AdviceSettings,
    hold_override_h: Option<f64>,
) -> Result<Decision, AdviceError> {
    let data = &window.data;
    let (start_h, decision_h) = (window.start_h(), 0.0);
    let input = ChartInput::from_history(&data.glucose, &data.insulin_u_per_h, start_h, decision_h)
        .ok_or(AdviceError::NoGlucose)?;
    let chart_advice = chart.advise(&input)?;

    let grid = EventGrid::new(data);
    let fit = model::fit(&grid, &settings.fit).ok();
    let latest = input.current;
    let mut reasons = Vec::new();
    if !data.insulin_u_per_h.any_nonzero_on(start_h, decision_h) {
        reasons.push(Unavailable::NoInsulinInWindow);
    }
    if data.glucose.len() < 3 {
        reasons.push(Unavailable::TooFewGlucoseValues);
    }
    if decision_h - latest.t_h > settings.controller.stale_after_h {
        reasons.push(Unavailable::StaleGlucose);
    }
    if !fit.as_ref().is_some_and(|f| f.converged) {
        reasons.push(Unavailable::FitNotConverged);
    }
    let (lqg, estimate) = match (reasons.into_iter().min(), &fit) {
        (None, Some(f)) => {
            let start = StateEstimate {
                mean_mg_dl: latest.glucose_mg_dl,
                var_mg2_dl2: settings.controller.measurement_var_mg2_dl2,
            };
            let estimate = model::predict_state(
                &f.params,
                start,
                latest.t_h,
                decision_h,
                &data.insulin_u_per_h,
                &data.nutrition_mg_dl_per_h,
            );
            let target = window.target_override_mg_dl.unwrap_or(chart.target_mg_dl()).high;
            let hold_h = if let Some(h) = hold_override_h.filter(|h| *h > 0.0) {
                h
            } else if chart_advice.next_check_after_h > 0.0 {
                chart_advice.next_check_after_h
            } else {
                settings.controller.default_hold_h
            };
            let inputs = LqgInputs {
                params: f.params,
                estimate,
                nutrition_mg_dl_per_h: data.nutrition_mg_dl_per_h.value_at(decision_h),
                target_mg_dl: target,
                hold_h,
                latest_bg_mg_dl: latest.glucose_mg_dl,
                hypo_threshold_mg_dl: chart.hold_threshold_mg_dl(),
                dextrose_g: chart_advice.dextrose_g,
            };
            (Ok(lqg_advice(&inputs, &settings.controller)), Some(estimate))
        }
        (Some(reason), _) => (Err(reason), None),
        (None, None) => (Err(Unavailable::FitNotConverged), None),
    };
    Ok(Decision { chart: chart_advice, fit, lqg, estimate })
}

/// The full recommendation for a window.
///
/// # Examples
///
/// ```
/// use glycemic_cds::{advice, protocol::Charts, window::Window};
/// let charts = Charts::shipped();
/// let json = std::fs::read("examples/window-typical.json").unwrap();
/// let window = Window::from_json(&json, &charts).unwrap();
/// let rec = advice::recommend(&window, &charts, &Default::default()).unwrap();
/// assert_eq!(rec.protocol.id, "A");
/// ```
pub fn recommend(window: &Window, charts: &Charts, settings: &AdviceSettings) -> Result<Recommendation, AdviceError> {
    let chart =
        charts.get(&window.protocol_id).ok_or_else(|| AdviceError::UnknownProtocol(window.protocol_id.clone()))?;
    let decision = decide(window, chart, settings)?;
    let at = |h: f64| window.decision_time + Duration::seconds_f64((h * 3600.0).round());
    let chart_advice = &decision.chart;
    let mut warnings = window.warnings.clone();

    let forecast = match (&decision.lqg, &decision.fit, decision.estimate) {
        (Ok(lqg), Some(fit), Some(estimate)) => {
            let mut start = estimate;
            if let Some(g) = chart_advice.dextrose_g {
                start.mean_mg_dl += dextrose_rise_mg_dl(g, window.weight_kg);
            }
            let d = window.data.nutrition_mg_dl_per_h.value_at(0.0);
            let times = forecast_times(chart_advice.next_check_after_h);
            let out = |points: Vec<ForecastPoint>| -> Vec<ForecastOut> {
                points
                    .into_iter()
                    .map(|p| ForecastOut {
                        time: at(p.t_h),
                        mean_mg_dl: p.mean_mg_dl,
                        low_mg_dl: p.low_mg_dl,
                        high_mg_dl: p.high_mg_dl,
                    })
                    .collect()
            };
            let protocol_schedule = match chart_advice.hold {
                Some(Hold::Timed { minutes, then_rate_u_per_h }) => {
                    StepFunction { initial: 0.0, changes: vec![(minutes / 60.0, then_rate_u_per_h)] }
                }
                _ => StepFunction::constant(chart_advice.rate_u_per_h),
            };
            Forecasts {
                lqg: out(model::forecast(&fit.params, start, &StepFunction::constant(lqg.rate_u_per_h), d, &times)),
                protocol: out(model::forecast(&fit.params, start, &protocol_schedule, d, &times)),
            }
        }
        _ => {
            warnings.push(Warning {
                code: "forecast_unavailable",
                message: "no forecast: it needs the same fitted model and fresh glucose as the LQG advice".into(),
            });
            Forecasts::default()
        }
    };

    let lqg = match &decision.lqg {
        Ok(a) => LqgSection::Available {
            rate_u_per_h: a.rate_u_per_h,
            raw_rate_u_per_h: a.raw_rate_u_per_h,
            capped: a.capped,
            target_mg_dl: a.target_mg_dl,
            state_estimate_mg_dl: a.state_estimate_mg_dl,
            state_sd_mg_dl: decision.estimate.map_or(0.0, |e| e.sd_mg_dl()),
            steady_state_rate_u_per_h: a.steady_state_rate_u_per_h,
            gain: a.gain,
            hold_interval_h: a.hold_interval_h,
            dextrose_g: chart_advice.dextrose_g,
            guards: a.guards.iter().map(|g: &Guard| Coded { code: g.code(), message: g.message() }).collect(),
        },
        Err(reason) => LqgSection::Unavailable { reason: reason.code(), message: reason.message() },
    };
    let model = decision.fit.as_ref().map(|f| ModelSection {
        name: "MSG",
        params: f.params,
        neg_log_likelihood: f.neg_log_likelihood,
        bg_values_used: f.bg_values_used,
        converged: f.converged,
        warnings: f.warnings.iter().map(|w| Coded { code: w.code(), message: w.message() }).collect(),
    });
    let next_check_at = at(chart_advice.next_check_after_h);
    let hold = chart_advice.hold.map(|h| match h {
        Hold::Stopped => HoldSection::Stopped,
        Hold::Timed { minutes, then_rate_u_per_h } => {
            HoldSection::Timed { minutes, then_rate_u_per_h, restart_at: at(minutes / 60.0) }
        }
    });
    Ok(Recommendation {
        patient_id: window.patient_id.clone(),
        decision_time: window.decision_time,
        engine_version: engine_version(),
        protocol: ProtocolAdvice {
            id: chart.id().to_string(),
            version: chart.version().to_string(),
            target_mg_dl: chart.target_mg_dl(),
            rate_u_per_h: chart_advice.rate_u_per_h,
            bolus_u: chart_advice.bolus_u,
            next_check_at,
            hold,
            dextrose_g: chart_advice.dextrose_g,
            rule: chart_advice.rule.clone(),
            call_physician: chart_advice.call_physician,
            change_mg_dl_per_h: chart_advice.change_mg_dl_per_h,
        },
        lqg,
        model,
        forecast,
        next_check_at,
        warnings,
    })
}

/// Every 30 min up to `max(next check, 2 h)`, plus the next check itself when it falls between.
fn forecast_times(next_check_h: f64) -> Vec<f64> {
    let horizon = next_check_h.max(MIN_FORECAST_H);
    let n = (horizon / FORECAST_STEP_H - 1e-9).ceil() as usize;
    let mut times: Vec<f64> = (1..=n).map(|k| k as f64 * FORECAST_STEP_H).collect();
    if !times.iter().any(|&t| (t - next_check_h).abs() < 1e-9) && next_check_h > 0.0 {
        times.push(next_check_h);
        times.sort_by(f64::total_cmp);
    }
    times
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn forecasts_reach_two_hours_and_the_next_check() {
        assert_eq!(forecast_times(0.25), vec![0.25, 0.5, 1.0, 1.5, 2.0]);
        assert_eq!(forecast_times(1.0), vec![0.5, 1.0, 1.5, 2.0]);
        assert_eq!(forecast_times(3.0), vec![0.5, 1.0, 1.5, 2.0, 2.5, 3.0]);
    }
}
