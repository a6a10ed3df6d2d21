//! One window in, one advice out: the chart's advice, the MSG fit, the configured controller's
//! advice and forecasts under both rates, on the window's hour axis.
//!
//! These are engine types: they carry numbers at full precision and know nothing of JSON. The
//! wire form the service and `recommend` print ([`crate::wire::Recommendation`]) is built from
//! them at the boundary, with absolute times and clinically meaningful rounding.
//!
//! The protocol's advice is always given. The controller's advice is given only when it is safe
//! to compute (see [`Unavailable`]); forecasts are given only with it, since they rest on the
//! same fitted model and a fresh state estimate.

use serde::Serialize;

use crate::control::envelope::{CarbohydrateStop, HighNeed, Jump};
use crate::control::{
    BoundKind, ControlAdvice, ControlInputs, Controller, Envelope, Guard, History, Outlook, RiskFigures, RuleSet,
    SpreadMethod, Unavailable, risk_figures,
};
use crate::model::{
    self, EventGrid, Fit, FitSettings, FitWarning, ForecastPoint, Observation, PatientData, StateEstimate, StepFunction,
};
use crate::protocol::{Chart, ChartAdvice, ChartInput, Hold, Interruption, NoRuleMatched};
use crate::units::dextrose_bolus_forecast_rise_mg_dl;
use crate::window::{ImplausibleRecord, MergedReadings, RecordKind, Warning, Window};
use crate::wording::{Wording, number_text};

/// The engine's version, reported with every recommendation; the number after `msg-lqg` changes
/// whenever the method's numbers can change.
pub fn engine_version() -> String {
    format!("glycemic-cds {} (msg-lqg 10)", env!("CARGO_PKG_VERSION"))
}

/// Settings of the whole recommendation; recorded with every audit record.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct AdviceSettings {
    /// The MSG fit's bounds and search limits.
    pub fit: FitSettings,
    /// The controller and its settings.
    pub controller: Controller,
    /// The safety envelope and the limits of when a controller advises at all.
    pub envelope: Envelope,
}

impl AdviceSettings {
    /// These settings with the ward's prior: the fit becomes maximum a posteriori, and the
    /// envelope advises from 4 h and 3 BG values on ([`Envelope::with_prior`]).
    pub fn with_prior(self, prior: model::Prior) -> AdviceSettings {
        AdviceSettings {
            fit: FitSettings { prior: Some(prior), ..self.fit },
            envelope: self.envelope.with_prior(),
            ..self
        }
    }

    /// These settings with a prior for the fit alone, the envelope's limits unchanged: how the
    /// shipped population prior is used (it was not learned on this ward, so it does not make
    /// short windows advisable).
    pub fn with_fit_prior(self, prior: model::Prior) -> AdviceSettings {
        AdviceSettings { fit: FitSettings { prior: Some(prior), ..self.fit }, ..self }
    }
}

/// How the shipped population prior's provenance begins (the pages read it).
pub const POPULATION_PRIOR_SOURCE: &str = "shipped population prior";

/// The prior a command's fits use, and where it came from.
#[derive(Debug, Clone, PartialEq)]
pub struct PriorInUse {
    /// The prior.
    pub prior: model::Prior,
    /// Where it came from, kept with every audit record made under it.
    pub provenance: model::PriorProvenance,
    /// A ward's own prior file (`--prior FILE`): every controller's fits use it and short
    /// windows are advised ([`AdviceSettings::with_prior`]). Otherwise it is the shipped
    /// population prior: the risk-bounded controller's fits only (the paper's controller keeps
    /// the paper's MLE), the envelope's limits unchanged ([`AdviceSettings::with_fit_prior`]).
    pub ward: bool,
}

impl PriorInUse {
    /// The shipped population prior (spec R9): the default when no `--prior` is given.
    pub fn population() -> PriorInUse {
        let (prior, mut provenance) = model::population_prior();
        provenance.source = format!("{POPULATION_PRIOR_SOURCE} (priors/population.json), from {}", provenance.source);
        PriorInUse { prior, provenance, ward: false }
    }

    /// Whether a controller's fits use it.
    pub fn applies_to(&self, controller: crate::control::ControllerKind) -> bool {
        self.ward || controller != crate::control::ControllerKind::Paper
    }

    /// `settings` with this prior, where it applies to their controller.
    pub fn apply(&self, settings: AdviceSettings) -> AdviceSettings {
        match (self.applies_to(settings.controller.kind()), self.ward) {
            (false, _) => settings,
            (true, true) => settings.with_prior(self.prior),
            (true, false) => settings.with_fit_prior(self.prior),
        }
    }
}

/// Under the clinical rules a reading older than the chart's longest wait for a check and this
/// (h) is too old to act on: 3 h for charts whose longest wait is 2 h.
pub const STALE_AFTER_LONGEST_CHECK_H: f64 = 1.0;

/// For this long after a low or dextrose (h) no guard speaks of the insulin a high would need.
pub const AFTER_LOW_QUIET_H: f64 = 1.0;

/// Forecast points are this far apart (h).
pub const FORECAST_STEP_H: f64 = 0.5;
/// Forecasts reach at least this far (h), and at least to the next check.
pub const MIN_FORECAST_H: f64 = 2.0;

/// Why no advice could be made for a valid window.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AdviceError {
    /// The window has no glucose value in its 24 h (validation refuses such windows).
    #[error("no glucose value in the window")]
    NoGlucose,
    /// A chart found no rule: a defect of the chart engine, since loading proves coverage.
    #[error(transparent)]
    Chart(#[from] NoRuleMatched),
}

/// Everything the engine worked out for one decision: for every caller, from the trial to the
/// service.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    /// The chart's advice.
    pub chart: ChartAdvice,
    /// The fit, if at least 2 BG values.
    pub fit: Option<Fit>,
    /// The configured controller's advice, or why not.
    pub controller: Result<ControlAdvice, Unavailable>,
    /// Kalman estimate at the decision time, when the controller advises.
    pub estimate: Option<StateEstimate>,
    /// Standard error of ln beta from the fit's observed information, when the controller
    /// advises.
    pub se_ln_beta: Option<f64>,
    /// The whole fit's posterior (covariance of the four log-parameters at the fit, and the
    /// nested posterior), when the controller
    /// advises and its risk settings carry the whole fit's spread.
    pub whole_fit: Option<crate::control::joint::WholeFitPosterior>,
    /// The risk of the controller's and the chart's rates, each up to its own next check,
    /// when the controller advises.
    pub risk: Option<RiskReport>,
    /// Readings left out of the fit as implausible (S5); the chart and the rules saw them.
    pub excluded_readings: Vec<Observation>,
    /// What the envelope's rules read of the window.
    pub history: History,
    /// A change of basal glucose within the window that the fit follows.
    pub basal_change: Option<model::BasalChange>,
}

/// The risk figures of both rates (`spec/risk-aware.md`, "Risk figures").
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RiskReport {
    /// Under the controller's advised rate.
    pub controller: RiskFigures,
    /// Under the chart's rate (and hold).
    pub protocol: RiskFigures,
    /// Under the rate of an order being signed (CDS Hooks order-sign), when one was given.
    pub order: Option<RiskFigures>,
    /// Under the controller's rate with `ln beta`'s spread alone (Revision 2), when the figures
    /// above carry the whole fit's: kept in the record for comparison.
    pub controller_beta_only: Option<RiskFigures>,
}

impl Decision {
    /// The fit's `parameter_at_bound` warnings for parameters other than a `beta` at its lower
    /// bound (which makes the advice unavailable instead).
    pub fn parameters_at_bound(&self, settings: &AdviceSettings) -> Vec<(&'static str, f64)> {
        let beta_low = settings.fit.bounds.beta_mg_dl_per_u.0;
        self.fit
            .iter()
            .flat_map(|f| &f.warnings)
            .filter_map(|w| match *w {
                FitWarning::AtBound { parameter, bound } => Some((parameter, bound)),
                _ => None,
            })
            .filter(|&(parameter, bound)| !(parameter == "beta_mg_dl_per_u" && bound <= beta_low))
            .collect()
    }
}

/// A warning about a reading, worded at the boundary (its value in the unit sent, its time on
/// the ward's clock).
#[derive(Debug, Clone, PartialEq)]
pub enum Finding {
    /// The latest reading jumped from the one before (S5): repeat it before acting.
    ConfirmLatestReading(Jump),
    /// A reading left out of the fit as implausible (S5).
    ReadingExcluded(Observation),
    /// Readings at one minute, kept as one (S6).
    ReadingsMerged(MergedReadings),
    /// A record that cannot be right, left out: check the pump (or the feed) first.
    ImplausibleRecord(ImplausibleRecord),
    /// The latest reading is too old to act on (h): measure BG now.
    StaleGlucose(f64),
    /// Carbohydrate stopped: the model halves the insulin; the chart does not see it.
    CarbohydrateStopped(CarbohydrateStop),
    /// BG has stayed at or above 300 mg/dL: the physician is called.
    PersistentHyperglycaemia(HighNeed),
    /// BG at or above 250 mg/dL at the last two checks and not falling: the chart is the
    /// model's floor.
    HighNeed(HighNeed),
    /// The drip was off with no low: both advices restart from the rate before the stop.
    InsulinInterrupted(Interruption),
    /// BG has run far higher since a reading: the fit's basal glucose is the one since then.
    BasalGlucoseRose(model::BasalChange),
}

impl Finding {
    /// Stable code.
    pub fn code(&self) -> &'static str {
        match self {
            Finding::ConfirmLatestReading(_) => "confirm_latest_reading",
            Finding::ReadingExcluded(_) => "reading_excluded",
            Finding::ReadingsMerged(m) if m.identical() => "duplicate_readings_merged",
            Finding::ReadingsMerged(_) => "simultaneous_readings_averaged",
            Finding::ImplausibleRecord(r) => r.code(),
            Finding::StaleGlucose(_) => "stale_glucose",
            Finding::CarbohydrateStopped(_) => "carbohydrate_stopped",
            Finding::PersistentHyperglycaemia(_) => "persistent_hyperglycaemia",
            Finding::HighNeed(_) => "high_need",
            Finding::InsulinInterrupted(_) => "insulin_interrupted",
            Finding::BasalGlucoseRose(_) => "basal_glucose_rose",
        }
    }

    /// Text for the nurse.
    pub fn message(&self, w: &Wording) -> String {
        match self {
            Finding::ConfirmLatestReading(j) => format!(
                "the latest BG, {} at {}, is far from {} at {}: repeat the reading before acting on the model's advice (the chart's action for this reading stands)",
                w.bg(j.latest.glucose_mg_dl),
                w.clock(j.latest.t_h),
                w.bg(j.previous.glucose_mg_dl),
                w.clock(j.previous.t_h)
            ),
            Finding::ReadingExcluded(o) => format!(
                "the BG of {} at {} is far from the readings on both sides and the next one came back: it is left out of the model's fit (the chart and the safety rules still see it)",
                w.bg(o.glucose_mg_dl),
                w.clock(o.t_h)
            ),
            Finding::ReadingsMerged(m) if m.identical() => format!(
                "the BG of {} at {} was sent {} times: kept once",
                w.bg(m.values_mg_dl[0]),
                w.clock(m.t_h),
                m.values_mg_dl.len()
            ),
            Finding::ImplausibleRecord(r) => {
                let (what, unit) = match r.kind {
                    RecordKind::InsulinRate => ("the pump", "U/h"),
                    RecordKind::NutritionRate => ("the feed pump", "mL/h"),
                    RecordKind::DextroseRate => ("the dextrose infusion", "g/h"),
                };
                format!(
                    "Check {what}: the charted rate is {} {unit} (at {}). It cannot be right, so it is left out of both advices until it is checked",
                    number_text(r.value),
                    w.clock(r.t_h)
                )
            }
            Finding::StaleGlucose(age_h) => format!(
                "Measure BG now: the last reading is {} old. Neither advice changes the rate on it",
                w.span(*age_h)
            ),
            Finding::CarbohydrateStopped(stop) => {
                let what = stop.route.map_or("Nutrition", |r| r.words());
                let when = if stop.planned { "is planned to stop" } else { "stopped" };
                format!(
                    "{what} {when} at {}: the model halves the insulin and BG is checked within 1 h; the chart has no rule for a stop and does not see it",
                    w.clock(stop.t_h)
                )
            }
            Finding::PersistentHyperglycaemia(h) => format!(
                "BG has been above {} for {} despite {:.1} U/h: call the physician",
                w.bg(crate::control::envelope::PERSISTENT_HIGH_MG_DL),
                w.span(h.persistent_since_t_h.unwrap_or(0.0)),
                h.rate_u_per_h
            ),
            Finding::HighNeed(h) => format!(
                "BG has been at or above {} at the last two checks and is not falling (now {}): the need for insulin has risen; the model gives no less than the chart",
                w.bg(crate::control::envelope::HIGH_NEED_MG_DL),
                w.bg(h.latest_mg_dl)
            ),
            Finding::InsulinInterrupted(i) => format!(
                "the insulin was off {} (stopped at {} with no low): a line or pump stop is not a low, so both advices restart from its last rate of {:.1} U/h",
                w.span(i.stopped_t_h),
                w.clock(i.stopped_t_h),
                i.last_rate_u_per_h
            ),
            Finding::BasalGlucoseRose(c) => format!(
                "BG has run far higher since {}: the model learns from the readings since then (its resting BG {} before, {} since), not from the whole day",
                w.clock(c.at_h),
                w.bg(c.before_mg_dl),
                w.bg(c.after_mg_dl)
            ),
            Finding::ReadingsMerged(m) => {
                let values: Vec<String> = m.values_mg_dl.iter().map(|&v| w.bg(v)).collect();
                let mean = m.values_mg_dl.iter().sum::<f64>() / m.values_mg_dl.len() as f64;
                format!(
                    "{} readings at {} ({}) were averaged to {}",
                    m.values_mg_dl.len(),
                    w.clock(m.t_h),
                    values.join(" and "),
                    w.bg(mean)
                )
            }
        }
    }
}

/// The advice for a window: the decision, forecasts (hours after the decision) and warnings.
#[derive(Debug, Clone, PartialEq)]
pub struct Advice {
    /// The decision.
    pub decision: Decision,
    /// Forecasts under each rate, when the controller advises.
    pub forecast: Option<Forecasts>,
    /// Warnings about readings, the first a nurse reads.
    pub findings: Vec<Finding>,
    /// The window's warnings and the engine's.
    pub warnings: Vec<Warning>,
    /// The rate of the order being signed, when one was given (its risk is in the decision's).
    pub ordered_rate_u_per_h: Option<f64>,
    /// Hours between the first and last BG the fit saw.
    pub glucose_span_h: f64,
    /// Within the hour after a low or dextrose (clinical rules): no figure that suggests
    /// insulin is shown to a nurse, the chance of BG above 250 among them.
    pub after_low: bool,
}

/// Forecasts under each rate, on the decision's hour axis.
#[derive(Debug, Clone, PartialEq)]
pub struct Forecasts {
    /// Under the controller's rate.
    pub controller: Vec<ForecastPoint>,
    /// Under the chart's rate (and hold).
    pub protocol: Vec<ForecastPoint>,
}

/// Hours between the first and the last BG of the window (0 with fewer than two).
pub fn glucose_span_h(window: &Window) -> f64 {
    match (window.data.glucose.first(), window.data.glucose.last()) {
        (Some(a), Some(b)) => b.t_h - a.t_h,
        _ => 0.0,
    }
}

/// True when the fit put the insulin effect at its lower bound.
fn beta_at_lower_bound(fit: &Fit, settings: &FitSettings) -> bool {
    fit.warnings.iter().any(|w| {
        matches!(*w, FitWarning::AtBound { parameter: "beta_mg_dl_per_u", bound } if bound <= settings.bounds.beta_mg_dl_per_u.0)
    })
}

/// Works out the chart's and the controller's advice for a window.
pub fn decide(window: &Window, chart: &Chart, settings: &AdviceSettings) -> Result<Decision, AdviceError> {
    decide_with_hold(window, chart, settings, None, None)
}

/// [`decide`], with the LQR's hold interval given (h) when the next intervention is known in
/// advance (the trial knows its next intervention; the service uses the chart's next check),
/// and the rate of an order being signed, whose risk is then worked out beside the others.
pub fn decide_with_hold(
    window: &Window,
    chart: &Chart,
    settings: &AdviceSettings,
    hold_override_h: Option<f64>,
    ordered_rate_u_per_h: Option<f64>,
) -> Result<Decision, AdviceError> {
    let data = &window.data;
    let (start_h, decision_h) = (window.start_h(), 0.0);
    let mut input = ChartInput::from_history(&data.glucose, &data.insulin_u_per_h, start_h, decision_h)
        .ok_or(AdviceError::NoGlucose)?;
    input.bolus_in_last_hour = window.insulin_boluses.iter().any(|b| b.t_h >= decision_h - 1.0);
    let clinical = settings.envelope.rules == RuleSet::Clinical;
    // A drip off with no low was interrupted, not stopped for a low: the chart reads it as
    // running at the rate before the stop (`docs/design/clinical-rules.md`).
    let interruption = input.interruption(&data.glucose, &data.insulin_u_per_h, decision_h).filter(|_| clinical);
    let mut chart_advice = match &interruption {
        Some(i) => ChartAdvice {
            rate_in_force_u_per_h: input.rate_u_per_h,
            state: input.state,
            interruption: Some(*i),
            ..chart.advise(&input.resumed(i))?
        },
        None => chart.advise(&input)?,
    };
    // A reading too old to act on is measured first: both advices' next check is now, and
    // neither raises the rate on it.
    let age_h = decision_h - input.current.t_h;
    let stale_after_h = if clinical {
        settings.envelope.stale_after_h.min(chart.longest_check_h() + STALE_AFTER_LONGEST_CHECK_H)
    } else {
        settings.envelope.stale_after_h
    };
    if clinical && age_h > stale_after_h + 1e-9 {
        chart_advice.stale_reading_h = Some(age_h);
        chart_advice.next_check_after_h = 0.0;
        if chart_advice.rate_u_per_h > chart_advice.rate_in_force_u_per_h {
            chart_advice.rate_u_per_h = chart_advice.rate_in_force_u_per_h;
            chart_advice.bolus_u = None;
        }
    }

    // The fit's data: one implausible reading left out (S5), the boluses in the insulin (S7).
    let paper_envelope = settings.envelope.rules == RuleSet::Paper;
    let excluded = if paper_envelope { Vec::new() } else { window.implausible_readings(chart.hypoglycaemia_mg_dl()) };
    let fit_data = PatientData {
        glucose: data.glucose.iter().enumerate().filter(|(k, _)| !excluded.contains(k)).map(|(_, o)| *o).collect(),
        insulin_u_per_h: window.model_insulin_u_per_h(),
        nutrition_mg_dl_per_h: data.nutrition_mg_dl_per_h.clone(),
    };
    let excluded_readings: Vec<Observation> = excluded.iter().map(|&k| data.glucose[k]).collect();
    // Only the risk-bounded controller follows a change: it bounds the chance of a low with the
    // fit's uncertainty, where the paper's controller, given the higher basal glucose, took a
    // patient of the 200-patient trial to 61 mg/dL (`docs/design/clinical-rules.md`).
    let follow = !paper_envelope && settings.controller.kind() == crate::control::ControllerKind::RiskBounded;
    let (one, followed) = fit_following_change(fit_data, &settings.fit, follow);
    let (fit_data, fit) = (&one.data, &one.fit);
    let latest = input.current;
    let envelope = &settings.envelope;
    let history = History::read(window, chart, &chart_advice, &excluded);
    let mut reasons = Vec::new();
    if window.subcutaneous_insulin.iter().any(|d| d.acting_at(decision_h)) {
        reasons.push(Unavailable::SubcutaneousInsulinActive);
    }
    if !fit_data.insulin_u_per_h.any_nonzero_on(start_h, decision_h) {
        reasons.push(Unavailable::NoInsulinInWindow);
    }
    if data.glucose.len() < 3 {
        reasons.push(Unavailable::TooFewGlucoseValues);
    }
    if data.glucose.len() < envelope.min_glucose_values || glucose_span_h(window) < envelope.min_glucose_span_h {
        reasons.push(Unavailable::TooLittleData);
    }
    if age_h > stale_after_h + 1e-9 {
        reasons.push(Unavailable::StaleGlucose);
    }
    match fit {
        Some(f) if f.converged => {
            if beta_at_lower_bound(f, &settings.fit) {
                reasons.push(Unavailable::InsulinEffectNotIdentified);
            }
        }
        _ => reasons.push(Unavailable::FitNotConverged),
    }
    // The controller on one fit of the data: its advice, the state estimate, the standard error
    // of ln beta, the whole fit's posterior and the risk figures.
    let control = |run: &FitRun, f: &Fit, history: History| {
        let (fit_data, grid) = (&run.data, &run.grid);
        let start = StateEstimate { mean_mg_dl: latest.glucose_mg_dl, var_mg2_dl2: envelope.measurement_var_mg2_dl2 };
        let estimate = model::predict_state(
            &f.params,
            start,
            latest.t_h,
            decision_h,
            &fit_data.insulin_u_per_h,
            &fit_data.nutrition_mg_dl_per_h,
        );
        let hold_h = if let Some(h) = hold_override_h.filter(|h| *h > 0.0) {
            h
        } else if chart_advice.next_check_after_h > 0.0 {
            chart_advice.next_check_after_h
        } else {
            envelope.default_hold_h
        };
        // With a prior, the posterior's standard error: the prior is part of what is known.
        let se_ln_beta = f.posterior.map_or_else(|| model::ln_beta_standard_error(grid, &f.params), |p| p.se_ln_beta);
        let spread = settings.controller.risk_settings().spread;
        let whole_fit = (spread != SpreadMethod::BetaOnly)
            .then(|| model::posterior_covariance(grid, &f.params, settings.fit.prior.as_ref()))
            .flatten()
            .map(|covariance| crate::control::joint::WholeFitPosterior {
                covariance,
                nested: (spread == SpreadMethod::WholeFitNested)
                    .then(|| model::nested_posterior(grid, &f.params, settings.fit.prior.as_ref(), &covariance))
                    .flatten()
                    .map(std::sync::Arc::new),
            });
        let inputs = ControlInputs {
            params: f.params,
            estimate,
            nutrition_mg_dl_per_h: data.nutrition_mg_dl_per_h.value_at(decision_h),
            target: window.target_override_mg_dl.unwrap_or(chart.target_mg_dl()),
            hold_h,
            latest_bg_mg_dl: latest.glucose_mg_dl,
            hypo_threshold_mg_dl: chart.hold_threshold_mg_dl(),
            dextrose_g: chart_advice.dextrose_g,
            previous_rate_u_per_h: data.insulin_u_per_h.value_at(decision_h),
            se_ln_beta,
            whole_fit: whole_fit.clone(),
            innovation_z: model::last_innovation_z(grid, &f.params),
            weight_kg: window.weight_kg,
            history,
        };
        let advice = settings.controller.advise(&inputs, envelope);
        let risk = risk_report(&inputs, &advice, &chart_advice, &settings.controller, ordered_rate_u_per_h);
        (advice, estimate, se_ln_beta, whole_fit, risk)
    };
    let reason = reasons.into_iter().min();
    // A followed rise is taken when it gives at least the one-basal fit's rate: the step limit
    // holds what it adds (`History::basal_followed`), and it never lowers the insulin.
    let mut taken = false;
    let outcome = match (reason, fit) {
        (None, Some(f)) => {
            let plain = control(&one, f, history);
            Some(match &followed {
                Some((run @ FitRun { fit: Some(g), .. }, _)) => {
                    let with = control(run, g, History { basal_followed: true, ..history });
                    taken = with.0.rate_u_per_h >= plain.0.rate_u_per_h - 1e-9;
                    if taken { with } else { plain }
                }
                _ => plain,
            })
        }
        _ => None,
    };
    let history = History { basal_followed: taken, ..history };
    let (fit, basal_change) = match followed {
        Some((run, change)) if taken => (run.fit, Some(change)),
        _ => (one.fit, None),
    };
    let (lqg, estimate, se_ln_beta, whole_fit, risk) = match (outcome, reason) {
        (Some((advice, estimate, se, whole_fit, risk)), _) => {
            (Ok(advice), Some(estimate), Some(se), whole_fit, Some(risk))
        }
        (None, Some(reason)) => (Err(reason), None, None, None, None),
        (None, None) => (Err(Unavailable::FitNotConverged), None, None, None, None),
    };
    Ok(Decision {
        chart: chart_advice,
        fit,
        controller: lqg,
        estimate,
        se_ln_beta,
        whole_fit,
        risk,
        excluded_readings,
        history,
        basal_change,
    })
}

/// One fit of the data: the data it saw, their grid and the fit.
struct FitRun {
    data: PatientData,
    grid: EventGrid,
    fit: Option<Fit>,
}

/// The fit of `data`; with `follow` and a basal glucose that changed within the window
/// ([`model::basal_change`]), also the fit of the data with the change written in (which the
/// forecast, the risk figures and the controller then use when it is taken). A refit that does
/// not converge is not offered.
fn fit_following_change(
    data: PatientData,
    settings: &FitSettings,
    follow: bool,
) -> (FitRun, Option<(FitRun, model::BasalChange)>) {
    let grid = EventGrid::new(&data);
    let fit = model::fit(&grid, settings).ok();
    let change = fit
        .as_ref()
        .filter(|f| follow && f.converged)
        .and_then(|f| model::basal_change(&data, &grid, &f.params, &settings.change));
    let followed = change.and_then(|change| {
        let data = change.applied(&data);
        let grid = EventGrid::new(&data);
        match model::fit(&grid, settings) {
            Ok(f) if f.converged => Some((FitRun { data, grid, fit: Some(f) }, change)),
            _ => None,
        }
    });
    (FitRun { data, grid, fit }, followed)
}

/// The chart's insulin over the hours after the decision: its rate, or a timed hold's 0 then
/// the restart rate.
pub fn protocol_schedule(chart_advice: &ChartAdvice) -> StepFunction {
    match chart_advice.hold {
        Some(Hold::Timed { minutes, then_rate_u_per_h }) => {
            StepFunction { initial: 0.0, changes: vec![(minutes / 60.0, then_rate_u_per_h)] }
        }
        _ => StepFunction::constant(chart_advice.rate_u_per_h),
    }
}

/// The risk of both rates up to the controller's next check (plus the late margin), from the
/// estimate raised by any dextrose, with the controller's belief about sensitivity (the risk
/// settings' defaults under the paper's controller).
fn risk_report(
    inputs: &ControlInputs,
    advice: &ControlAdvice,
    chart_advice: &ChartAdvice,
    controller: &Controller,
    ordered_rate_u_per_h: Option<f64>,
) -> RiskReport {
    let risk = controller.risk_settings();
    let mut start = inputs.estimate;
    if let Some(g) = inputs.dextrose_g {
        start.mean_mg_dl += dextrose_bolus_forecast_rise_mg_dl(g, inputs.weight_kg);
    }
    let outlook = Outlook::new(
        inputs.params,
        start,
        inputs.nutrition_mg_dl_per_h,
        inputs.se_ln_beta,
        inputs.whole_fit.as_ref(),
        advice.surprise(),
        &risk,
    );
    // Each advice's figures at its own next check (S9); an order's at the model's.
    let figures = |schedule: &StepFunction, check_h: f64| risk_figures(&outlook, schedule, check_h, risk.late_margin_h);
    let model_check = advice.next_check_after_h;
    RiskReport {
        controller: figures(&StepFunction::constant(advice.rate_u_per_h), model_check),
        protocol: figures(&protocol_schedule(chart_advice), chart_advice.next_check_after_h),
        order: ordered_rate_u_per_h.map(|u| figures(&StepFunction::constant(u), model_check)),
        controller_beta_only: outlook.joint.as_ref().map(|_| {
            risk_figures(
                &outlook.beta_only(),
                &StepFunction::constant(advice.rate_u_per_h),
                model_check,
                risk.late_margin_h,
            )
        }),
    }
}

/// The advice for a window under its chart: the decision, forecasts under both rates (every
/// 30 min to at least 2 h and the next check) and the warnings.
///
/// # Examples
///
/// ```
/// use glycemic_cds::{advice, protocol::Charts, window::Window};
/// let charts = Charts::shipped();
/// let json = std::fs::read("examples/window-typical.json").unwrap();
/// let window = Window::from_json(&json, &charts).unwrap();
/// let chart = charts.get(&window.protocol_id).unwrap();
/// let a = advice::advise(&window, chart, &Default::default()).unwrap();
/// assert!(a.decision.controller.is_ok() && a.forecast.is_some());
/// ```
pub fn advise(window: &Window, chart: &Chart, settings: &AdviceSettings) -> Result<Advice, AdviceError> {
    advise_with_order(window, chart, settings, None)
}

/// [`advise`], with the rate (U/h) of an order being signed, whose risk is worked out beside
/// the controller's and the chart's.
pub fn advise_with_order(
    window: &Window,
    chart: &Chart,
    settings: &AdviceSettings,
    ordered_rate_u_per_h: Option<f64>,
) -> Result<Advice, AdviceError> {
    let mut decision = decide_with_hold(window, chart, settings, None, ordered_rate_u_per_h)?;
    // Within the hour after a low or dextrose, no guard talks of the insulin the model would
    // need for a high: a nurse treating a BG of 41 must not read "needs 3.1 U/h".
    let hypo = chart.hypoglycaemia_mg_dl();
    let treating_a_low = window.data.glucose.iter().any(|o| o.t_h >= -AFTER_LOW_QUIET_H && o.glucose_mg_dl < hypo)
        || window.dextrose_given_h.iter().any(|&t| t >= -AFTER_LOW_QUIET_H)
        || decision.chart.dextrose_g.is_some();
    let after_low = settings.envelope.rules == RuleSet::Clinical && treating_a_low;
    if after_low && let Ok(a) = &mut decision.controller {
        a.guards
            .retain(|g| !matches!(g, Guard::Bound { kind: BoundKind::HyperglycaemiaFloor { .. }, binding: false, .. }));
    }
    let chart_advice = &decision.chart;
    let mut warnings = window.warnings.clone();
    let mut findings: Vec<Finding> = Vec::new();
    let clinical = settings.envelope.rules == RuleSet::Clinical;
    // What a nurse must do before either advice: check a record, measure BG.
    findings.extend(window.implausible_records.iter().map(|&r| Finding::ImplausibleRecord(r)));
    if let Some(age_h) = decision.chart.stale_reading_h {
        findings.push(Finding::StaleGlucose(age_h));
    }
    if let Some(high) = decision.history.high_need.filter(|_| clinical) {
        findings.push(if high.persistent_since_t_h.is_some() {
            Finding::PersistentHyperglycaemia(high)
        } else {
            Finding::HighNeed(high)
        });
    }
    if let Some(c) = decision.basal_change.filter(|_| decision.controller.is_ok()) {
        findings.push(Finding::BasalGlucoseRose(c));
    }
    if let Some(i) = decision.chart.interruption {
        findings.push(Finding::InsulinInterrupted(i));
    }
    if let Some(stop) = decision.history.carbohydrate_stop.filter(|_| clinical) {
        findings.push(Finding::CarbohydrateStopped(stop));
    }
    if let Some(j) = decision.history.latest_jump.filter(|_| clinical) {
        findings.push(Finding::ConfirmLatestReading(j));
    }
    findings.extend(decision.excluded_readings.iter().map(|&o| Finding::ReadingExcluded(o)));
    findings.extend(window.merged_readings.iter().cloned().map(Finding::ReadingsMerged));
    // The charts' rules do not look at nutrition: say so when one raises the rate after a cut.
    let chart = &decision.chart;
    if settings.envelope.rules == RuleSet::Clinical
        && decision.history.nutrition_cut.is_some()
        && decision.history.chart.later_rate_u_per_h > chart.rate_in_force_u_per_h + 1e-9
    {
        warnings.push(Warning {
            code: "chart_ignores_nutrition_cut",
            message: "nutrition was cut or a cut is planned, yet the chart raises the insulin: the chart's rules do not look at nutrition; the model does not raise the rate for it".into(),
        });
    }
    // A bound the fit ends at is a model detail (in `model.warnings`), not an alarm: only the
    // insulin effect's bound is said to the nurse (S8).
    let at_bound: Vec<_> = decision
        .parameters_at_bound(settings)
        .into_iter()
        .filter(|(p, _)| *p == "beta_mg_dl_per_u" || settings.envelope.rules == RuleSet::Paper)
        .collect();
    if !at_bound.is_empty() {
        let list: Vec<String> = at_bound.iter().map(|(p, b)| format!("{p} at {b}")).collect();
        warnings.push(Warning {
            code: "parameter_at_bound",
            message: format!(
                "the fit ended at a bound ({}): that parameter is poorly determined by the last 24 h; read the model's advice with care",
                list.join(", ")
            ),
        });
    }
    let span_h = glucose_span_h(window);
    if decision.controller.is_ok() && span_h < settings.envelope.short_window_below_h {
        let below = settings.envelope.short_window_below_h;
        let message = match decision.fit.as_ref().and_then(|f| f.posterior) {
            Some(p) => format!(
                "the fit saw {span_h:.1} h of glucose data, under the {below:.0} h the model is meant to learn from: the prior carried {:.0}% of what is known of this patient's insulin effect; read the advice with care",
                100.0 * p.prior_share_ln_beta
            ),
            None => format!(
                "the fit saw {span_h:.1} h of glucose data, under the {below:.0} h the model is meant to learn from: read its advice with care"
            ),
        };
        warnings.push(Warning { code: "short_window", message });
    }
    if decision.controller.as_ref().is_ok_and(|a| a.surprise()) {
        warnings.push(Warning {
            code: "bg_fell_faster_than_model",
            message: "the last BG is well below what the model forecast from the one before: insulin sensitivity has probably risen; the model allows for more uncertainty, never raises the rate for it, and BG is checked within the hour".into(),
        });
    }
    if decision.controller.as_ref().is_ok_and(|a| a.held_steady()) {
        warnings.push(Warning {
            code: "rate_held_steady",
            message: format!(
                "BG has stayed inside the target for the last {:.0} h on this rate and feed, and its forecast stays there until the check: the rate in force is kept, as a chart keeps it in range",
                crate::control::envelope::STEADY_H
            ),
        });
    }
    let forecast = match (&decision.controller, &decision.fit, decision.estimate) {
        (Ok(advice), Some(fit), Some(estimate)) => {
            let mut start = estimate;
            if let Some(g) = chart_advice.dextrose_g {
                start.mean_mg_dl += dextrose_bolus_forecast_rise_mg_dl(g, window.weight_kg);
            }
            // Nutrition from the decision on, with any planned change (S3).
            let d = &window.data.nutrition_mg_dl_per_h;
            let times = forecast_times(chart_advice.next_check_after_h.max(advice.next_check_after_h));
            let protocol_schedule = protocol_schedule(chart_advice);
            Some(Forecasts {
                controller: model::forecast(
                    &fit.params,
                    start,
                    &StepFunction::constant(advice.rate_u_per_h),
                    d,
                    &times,
                ),
                protocol: model::forecast(&fit.params, start, &protocol_schedule, d, &times),
            })
        }
        _ => {
            warnings.push(Warning {
                code: "forecast_unavailable",
                message: "no forecast: it needs the same fitted model and fresh glucose as the model's advice".into(),
            });
            None
        }
    };
    Ok(Advice { decision, forecast, findings, warnings, ordered_rate_u_per_h, glucose_span_h: span_h, after_low })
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
