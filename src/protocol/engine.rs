//! Evaluating a chart: from the recent history to the chart's advice.

use serde::Serialize;

use super::chart::{Action, Chart, InfusionState, Rule, SingleReading};
use crate::model::{Observation, StepFunction};
use crate::units::round_to_increment;

/// What a chart reads: the two latest BG values, the current rate and the hold history.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChartInput {
    /// The latest BG.
    pub current: Observation,
    /// The BG before it, if any.
    pub previous: Option<Observation>,
    /// Infusion rate in force at the decision time (U/h).
    pub rate_u_per_h: f64,
    /// Not on insulin, in a hold, or running.
    pub state: InfusionState,
    /// The last non-zero rate in the window (U/h), the rate in force before any hold.
    pub last_nonzero_rate_u_per_h: Option<f64>,
    /// Lowest BG since the infusion was last stopped, the current BG included (mg/dL).
    pub lowest_bg_since_stop_mg_dl: Option<f64>,
    /// An IV insulin bolus was given in the last hour: the chart does not prescribe another.
    pub bolus_in_last_hour: bool,
}

/// A reading less than this long (h) before a pump stop counts as "since the stop": the stop is often
/// charted a few minutes after the low that caused it, and the chart's advice must not depend
/// on which was charted first (`spec/clinical-safety.md` S10).
pub const STOP_CHARTING_TOLERANCE_H: f64 = 0.25;

/// A drip stopped with no reading below this (mg/dL) from [`INTERRUPTION_LOOKBACK_H`] before the
/// stop until the decision was interrupted (a line or pump problem, a procedure), not stopped
/// for a low.
pub const INTERRUPTION_NO_READING_BELOW_MG_DL: f64 = 100.0;
/// ... (h).
pub const INTERRUPTION_LOOKBACK_H: f64 = 6.0;
/// A stop shorter than this (h) at the decision is not read as an interruption: a chart's own
/// timed hold lasts 30 min and restarts the pump by itself.
pub const INTERRUPTION_AT_LEAST_H: f64 = 0.5;

/// A drip that was interrupted: off with no low.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interruption {
    /// When it was stopped (h from the decision).
    pub stopped_t_h: f64,
    /// The rate before the stop (U/h).
    pub last_rate_u_per_h: f64,
}

/// The service's cap (U/h): a chart never advises above it without calling the physician.
pub const SERVICE_CAP_U_PER_H: f64 = crate::units::MAX_RATE_U_PER_H;

impl ChartInput {
    /// Reads the chart's inputs off a window's history on one time axis (hours): glucose sorted
    /// by time, the insulin record, and the window's start and decision times.
    ///
    /// Returns `None` when there is no glucose value.
    pub fn from_history(
        glucose: &[Observation],
        insulin: &StepFunction,
        window_start_h: f64,
        decision_h: f64,
    ) -> Option<Self> {
        let current = *glucose.last()?;
        let previous = glucose.len().checked_sub(2).map(|k| glucose[k]);
        let rate = insulin.value_at(decision_h);
        // The rate history inside the window, starting with the rate in force at its start.
        let mut history: Vec<(f64, f64)> = vec![(window_start_h, insulin.value_at(window_start_h))];
        history.extend(insulin.changes.iter().copied().filter(|&(t, _)| t > window_start_h && t <= decision_h));
        let last_nonzero = history.iter().rev().map(|&(_, r)| r).find(|&r| r > 0.0);
        let state = if rate > 0.0 {
            InfusionState::Running
        } else if last_nonzero.is_some() {
            InfusionState::InHold
        } else {
            InfusionState::NotOnInsulin
        };
        let lowest = if state == InfusionState::InHold {
            // The stop is the first zero after the last non-zero entry.
            let last_nz = history.iter().rposition(|&(_, r)| r > 0.0).unwrap_or(0);
            let stop_h = history.get(last_nz + 1).map_or(decision_h, |&(t, _)| t);
            let since = glucose
                .iter()
                .filter(|o| o.t_h >= stop_h || o.t_h > stop_h - STOP_CHARTING_TOLERANCE_H + 1e-9)
                .map(|o| o.glucose_mg_dl);
            Some(since.fold(current.glucose_mg_dl, f64::min))
        } else {
            None
        };
        Some(ChartInput {
            current,
            previous,
            rate_u_per_h: rate,
            state,
            last_nonzero_rate_u_per_h: last_nonzero,
            lowest_bg_since_stop_mg_dl: lowest,
            bolus_in_last_hour: false,
        })
    }
}

impl ChartInput {
    /// The interruption behind a stopped drip, when it was one: stopped at least
    /// [`INTERRUPTION_AT_LEAST_H`] before the decision, with no reading below
    /// [`INTERRUPTION_NO_READING_BELOW_MG_DL`] from [`INTERRUPTION_LOOKBACK_H`] before the stop on.
    pub fn interruption(
        &self,
        glucose: &[Observation],
        insulin: &StepFunction,
        decision_h: f64,
    ) -> Option<Interruption> {
        let last_rate = self.last_nonzero_rate_u_per_h.filter(|_| self.state == InfusionState::InHold)?;
        // The stop is the first zero after the last non-zero rate.
        let k = insulin.changes.iter().rposition(|&(t, r)| r > 0.0 && t <= decision_h);
        let stop_h = match k {
            Some(k) => insulin.changes.get(k + 1).map(|c| c.0)?,
            None => insulin.changes.first().map(|c| c.0)?,
        };
        let long_enough = decision_h - stop_h >= INTERRUPTION_AT_LEAST_H - 1e-9;
        let no_low = glucose
            .iter()
            .filter(|o| o.t_h >= stop_h - INTERRUPTION_LOOKBACK_H)
            .all(|o| o.glucose_mg_dl >= INTERRUPTION_NO_READING_BELOW_MG_DL);
        (long_enough && no_low)
            .then_some(Interruption { stopped_t_h: stop_h - decision_h, last_rate_u_per_h: last_rate })
    }

    /// The input as the chart reads it after an interruption: running at the rate before the
    /// stop, so that its rules for the current BG apply from there.
    pub fn resumed(self, interruption: &Interruption) -> ChartInput {
        ChartInput {
            rate_u_per_h: interruption.last_rate_u_per_h,
            state: InfusionState::Running,
            lowest_bg_since_stop_mg_dl: None,
            ..self
        }
    }
}

/// A hold prescribed by the chart.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Hold {
    /// Infusion stopped until a later check resumes it.
    Stopped,
    /// Rate 0 now; the pump restarts by itself.
    Timed {
        /// Length of the hold (min).
        minutes: f64,
        /// Rate the pump restarts at (U/h).
        then_rate_u_per_h: f64,
    },
}

/// The chart's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct ChartAdvice {
    /// Rate to set now (U/h).
    pub rate_u_per_h: f64,
    /// Bolus to give now (U).
    pub bolus_u: Option<f64>,
    /// Any hold.
    pub hold: Option<Hold>,
    /// Dextrose to give now (g D50).
    pub dextrose_g: Option<f64>,
    /// Next BG check, hours after the decision time.
    pub next_check_after_h: f64,
    /// The rule in words.
    pub rule: String,
    /// Call the physician.
    pub call_physician: bool,
    /// Change per hour the chart used (mg/dL/h).
    pub change_mg_dl_per_h: f64,
    /// The rate in force when the chart was read (U/h).
    pub rate_in_force_u_per_h: f64,
    /// The infusion state the chart read.
    pub state: InfusionState,
    /// The drip was interrupted: the chart read it as running at the rate before the stop, and
    /// restarts from there.
    pub interruption: Option<Interruption>,
    /// The latest reading is this old (h) and too old to act on: BG is to be measured now.
    pub stale_reading_h: Option<f64>,
}

/// An evaluation that found no rule: impossible for a chart that passed validation, kept as an
/// error rather than a panic.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("chart {chart}: no rule matches BG {bg_mg_dl} mg/dL in state {state:?}")]
pub struct NoRuleMatched {
    /// Chart id.
    pub chart: String,
    /// The BG.
    pub bg_mg_dl: f64,
    /// The state.
    pub state: InfusionState,
}

impl Chart {
    /// The chart's advice for `input`.
    ///
    /// # Examples
    ///
    /// ```
    /// use glycemic_cds::model::Observation;
    /// use glycemic_cds::protocol::{Charts, ChartInput, InfusionState};
    /// let charts = Charts::shipped();
    /// let a = charts.get("A").unwrap();
    /// let input = ChartInput {
    ///     current: Observation { t_h: 0.0, glucose_mg_dl: 170.0 },
    ///     previous: Some(Observation { t_h: -1.0, glucose_mg_dl: 160.0 }),
    ///     rate_u_per_h: 4.0, state: InfusionState::Running,
    ///     last_nonzero_rate_u_per_h: Some(4.0), lowest_bg_since_stop_mg_dl: None,
    ///     bolus_in_last_hour: false,
    /// };
    /// let advice = a.advise(&input).unwrap();
    /// assert_eq!(advice.rate_u_per_h, 5.0); // rising 10 mg/dL/h at 151-199: one step of 1 U/h
    /// ```
    pub fn advise(&self, input: &ChartInput) -> Result<ChartAdvice, NoRuleMatched> {
        let bg = input.current.glucose_mg_dl;
        let (previous, change) = match (input.previous, self.single_reading) {
            (Some(p), _) => {
                let hours = input.current.t_h - p.t_h;
                (Some(p.glucose_mg_dl), (bg - p.glucose_mg_dl) / hours)
            }
            (None, SingleReading::ChangeZero) => (None, 0.0),
            (None, SingleReading::PreviousIsCurrent) => (Some(bg), 0.0),
        };
        let lowest = input.lowest_bg_since_stop_mg_dl.unwrap_or(bg);
        let holds = |cond: Option<super::Interval>, x: Option<f64>| match (cond, x) {
            (None, _) => true,
            (Some(c), Some(x)) => c.contains(x),
            (Some(_), None) => false,
        };
        let rule: &Rule = self
            .rule
            .iter()
            .find(|r| {
                r.state == input.state
                    && r.bg_mg_dl.contains(bg)
                    && holds(r.previous_bg_mg_dl, previous)
                    && holds(r.change_mg_dl_per_h, Some(change))
                    && holds(r.lowest_bg_since_stop_mg_dl, Some(lowest))
            })
            .ok_or_else(|| NoRuleMatched { chart: self.id.clone(), bg_mg_dl: bg, state: input.state })?;

        let r = input.rate_u_per_h;
        let step_row = self.step_sizes.iter().find(|s| s.rate_u_per_h.contains(r));
        let (rate, bolus, hold) = match &rule.action {
            Action::TimedHold { minutes, then } => {
                let then_rate = self.apply(then, input, bg).0;
                (0.0, None, Some(Hold::Timed { minutes: *minutes, then_rate_u_per_h: then_rate }))
            }
            Action::Stop => (0.0, None, Some(Hold::Stopped)),
            other => {
                let (rate, bolus) = self.apply(other, input, bg);
                (rate, bolus, None)
            }
        };
        let timed = matches!(hold, Some(Hold::Timed { .. }));
        let stopped =
            !timed && rate <= 0.0 && (matches!(hold, Some(Hold::Stopped)) || input.state == InfusionState::InHold);
        let next = self
            .next_check
            .iter()
            .find(|n| {
                n.bg_mg_dl.is_none_or(|c| c.contains(bg))
                    && holds(n.previous_bg_mg_dl, previous.filter(|_| input.previous.is_some()))
                    && (!n.after_timed_hold || timed)
                    && (!n.while_stopped || stopped)
            })
            .map_or(60.0, |n| n.minutes);
        let highest_rate = match hold {
            Some(Hold::Timed { then_rate_u_per_h, .. }) => then_rate_u_per_h,
            _ => rate,
        };
        // The physician is called for the rate in force and for the rate advised (S4), and
        // always above the service's cap.
        let advised_row = self.step_sizes.iter().find(|s| s.rate_u_per_h.contains(highest_rate));
        let call_physician = rule.call_physician
            || step_row.is_some_and(|s| s.call_physician)
            || advised_row.is_some_and(|s| s.call_physician)
            || self.call_physician_above_u_per_h.is_some_and(|limit| highest_rate > limit)
            || highest_rate > SERVICE_CAP_U_PER_H;
        Ok(ChartAdvice {
            rate_u_per_h: rate,
            bolus_u: bolus,
            hold,
            dextrose_g: self.dextrose.iter().find(|d| d.bg_mg_dl.contains(bg)).map(|d| d.grams_d50),
            next_check_after_h: next / 60.0,
            rule: rule.text.clone(),
            call_physician,
            change_mg_dl_per_h: change,
            rate_in_force_u_per_h: input.rate_u_per_h,
            state: input.state,
            interruption: None,
            stale_reading_h: None,
        })
    }

    /// The rate (rounded, never negative) and bolus an action gives.
    fn apply(&self, action: &Action, input: &ChartInput, bg: f64) -> (f64, Option<f64>) {
        let r = input.rate_u_per_h;
        let step = || self.step_sizes.iter().find(|s| s.rate_u_per_h.contains(r)).map_or(0.0, |s| s.step_u_per_h);
        let (raw, bolus) = match action {
            Action::Keep => (r, false),
            Action::Stop | Action::TimedHold { .. } => (0.0, false),
            Action::Start { per_mg_dl, minus_mg_dl, bolus } => (per_mg_dl * (bg - minus_mg_dl), *bolus),
            Action::Steps { steps } => (r + f64::from(*steps) * step(), false),
            Action::Increase { percent, at_least_u_per_h } => (r + (percent / 100.0 * r).max(*at_least_u_per_h), false),
            Action::Decrease { percent, at_least_u_per_h } => (r - (percent / 100.0 * r).max(*at_least_u_per_h), false),
            Action::Add { u_per_h } => (r + u_per_h, false),
            Action::Resume { percent } => (percent / 100.0 * input.last_nonzero_rate_u_per_h.unwrap_or(0.0), false),
        };
        let rate = round_to_increment(raw.max(0.0), self.rate_increment_u_per_h);
        (rate, (bolus && rate > 0.0 && !input.bolus_in_last_hour).then_some(rate))
    }
}
