//! The chart file format and its validation.
//!
//! A chart is a TOML file read as a chart: metadata, a step-size table, dextrose rules, the
//! adjustment rules (one row per cell, each with the words a nurse would recognise) and the
//! next-check rules. See `protocols/A.toml` for a commented example.
//!
//! Loading refuses a chart unless, for every infusion state, **exactly one** rule matches every
//! possible combination of the values its rules look at. Conditions are intervals, so the set of
//! matching rules is constant between consecutive interval ends: checking every end and every
//! midpoint between ends (plus one point beyond each extreme) proves there is no gap and no
//! overlap anywhere.

use serde::Deserialize;

use super::interval::Interval;
pub use crate::units::TargetRange;

/// The infusion state a rule applies to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum InfusionState {
    /// No non-zero rate in the window.
    NotOnInsulin,
    /// Rate 0 now after having run in the window.
    InHold,
    /// Rate above 0 now.
    Running,
}

impl InfusionState {
    const ALL: [InfusionState; 3] = [InfusionState::NotOnInsulin, InfusionState::InHold, InfusionState::Running];
}

/// What a chart tells the nurse to do with the infusion rate `r`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Action {
    /// Leave the rate as it is.
    Keep,
    /// Stop the infusion (a hold until a later rule resumes it).
    Stop,
    /// Start: `rate = per_mg_dl x (BG - minus_mg_dl)`, with a bolus of the same size if `bolus`.
    Start {
        /// U/h per mg/dL.
        per_mg_dl: f64,
        /// mg/dL subtracted from BG first.
        #[serde(default)]
        minus_mg_dl: f64,
        /// Give a bolus (U) equal to the rate.
        #[serde(default)]
        bolus: bool,
    },
    /// Change by a number of steps of the step-size table (negative lowers).
    Steps {
        /// Number of steps.
        steps: i32,
    },
    /// `r + max(percent% of r, at_least_u_per_h)`.
    Increase {
        /// Percent of the current rate.
        percent: f64,
        /// Smallest change (U/h).
        #[serde(default)]
        at_least_u_per_h: f64,
    },
    /// `r - max(percent% of r, at_least_u_per_h)`.
    Decrease {
        /// Percent of the current rate.
        percent: f64,
        /// Smallest change (U/h).
        #[serde(default)]
        at_least_u_per_h: f64,
    },
    /// `r + u_per_h` (negative lowers).
    Add {
        /// Change (U/h).
        u_per_h: f64,
    },
    /// Resume at `percent`% of the last non-zero rate (only in a hold).
    Resume {
        /// Percent of the last non-zero rate.
        percent: f64,
    },
    /// Rate 0 now; the pump restarts by itself after `minutes` at the rate of `then`.
    TimedHold {
        /// Length of the hold (min).
        minutes: f64,
        /// The restart rate's rule (any action but another timed hold).
        then: Box<Action>,
    },
}

/// One row of the step-size table: the step (U/h) used at current rates in `rate_u_per_h`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepSize {
    /// The current rates this row applies to (U/h).
    pub rate_u_per_h: Interval,
    /// The step (U/h).
    pub step_u_per_h: f64,
    /// Call the physician whenever the current rate is in this row.
    #[serde(default)]
    pub call_physician: bool,
}

/// Dextrose for a low: the first row whose interval holds the BG applies.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DextroseRule {
    /// BG interval (mg/dL).
    pub bg_mg_dl: Interval,
    /// Grams of D50.
    pub grams_d50: f64,
}

/// When to check next: the first matching row applies; the last row has no condition.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NextCheckRule {
    /// Current BG interval (mg/dL).
    pub bg_mg_dl: Option<Interval>,
    /// Previous BG interval (mg/dL); fails when there is no previous BG.
    pub previous_bg_mg_dl: Option<Interval>,
    /// Matches only after a timed hold action.
    #[serde(default)]
    pub after_timed_hold: bool,
    /// Matches only while the infusion stays stopped after this advice (in a hold that a later
    /// check resumes, or a stop now), so that a stopped infusion is never left unchecked for
    /// longer than this row says.
    #[serde(default)]
    pub while_stopped: bool,
    /// Minutes from the decision time.
    pub minutes: f64,
}

/// One cell of the chart.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rule {
    /// The infusion state the rule applies in.
    pub state: InfusionState,
    /// Current BG (mg/dL).
    #[serde(default = "any")]
    pub bg_mg_dl: Interval,
    /// Previous BG (mg/dL).
    pub previous_bg_mg_dl: Option<Interval>,
    /// Change per hour between the previous and the current BG (mg/dL/h).
    pub change_mg_dl_per_h: Option<Interval>,
    /// Lowest BG since the infusion was stopped (mg/dL), current BG included.
    pub lowest_bg_since_stop_mg_dl: Option<Interval>,
    /// What to do.
    pub action: Action,
    /// The rule in words.
    pub text: String,
    /// Call the physician when this rule fires.
    #[serde(default)]
    pub call_physician: bool,
}

fn any() -> Interval {
    Interval::ANY
}

fn default_hypoglycaemia() -> f64 {
    DEFAULT_HYPOGLYCAEMIA_MG_DL
}

/// A chart that names no hypoglycaemia threshold takes this one (mg/dL).
pub const DEFAULT_HYPOGLYCAEMIA_MG_DL: f64 = 70.0;

/// When a chart has no resume rule for a low, the model's restart after it is at most this share
/// of the last rate before the low.
pub const DEFAULT_RESTART_SHARE: f64 = 0.5;

/// What a chart does with a single BG in the window.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SingleReading {
    /// Change per hour is 0 and there is no previous BG (Protocol A).
    ChangeZero,
    /// The previous BG is taken to be the current one (Protocol B).
    PreviousIsCurrent,
}

/// A loaded, validated chart. Only [`Chart::from_toml`] builds one.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Chart {
    pub(super) id: String,
    pub(super) name: String,
    pub(super) version: String,
    pub(super) source: String,
    pub(super) target_mg_dl: TargetRange,
    pub(super) hold_threshold_mg_dl: f64,
    /// A reading below this is a low (mg/dL): what the model's recent-low rule looks back for
    /// (`spec/clinical-safety.md` S2).
    #[serde(default = "default_hypoglycaemia")]
    pub(super) hypoglycaemia_mg_dl: f64,
    pub(super) rate_increment_u_per_h: f64,
    pub(super) single_reading: SingleReading,
    pub(super) call_physician_above_u_per_h: Option<f64>,
    #[serde(default)]
    pub(super) step_sizes: Vec<StepSize>,
    #[serde(default)]
    pub(super) dextrose: Vec<DextroseRule>,
    pub(super) next_check: Vec<NextCheckRule>,
    pub(super) rule: Vec<Rule>,
}

/// Why a chart file was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ChartError {
    /// Not valid TOML, or not of the chart's shape.
    #[error("chart file does not parse: {0}")]
    Parse(String),
    /// Parsed, but not a valid chart.
    #[error("chart {id:?} is invalid: {reason}")]
    Invalid {
        /// The chart's id (or "?" if missing).
        id: String,
        /// What is wrong, in words.
        reason: String,
    },
}

/// Lowest and highest BG a chart is ever asked about (the window's accepted range, mg/dL).
pub const BG_DOMAIN_MG_DL: (f64, f64) = crate::units::GLUCOSE_RANGE_MG_DL;

impl Chart {
    /// Parses and validates a chart file.
    pub fn from_toml(text: &str) -> Result<Chart, ChartError> {
        let chart: Chart = toml::from_str(text).map_err(|e| ChartError::Parse(e.to_string()))?;
        chart.validate().map_err(|reason| ChartError::Invalid { id: chart.id.clone(), reason })?;
        Ok(chart)
    }

    /// The chart's id (`A`, `B`, ...).
    pub fn id(&self) -> &str {
        &self.id
    }
    /// Human name.
    pub fn name(&self) -> &str {
        &self.name
    }
    /// Version string of the chart file.
    pub fn version(&self) -> &str {
        &self.version
    }
    /// Where the chart comes from.
    pub fn source(&self) -> &str {
        &self.source
    }
    /// Target range (mg/dL).
    pub fn target_mg_dl(&self) -> TargetRange {
        self.target_mg_dl
    }
    /// The longest wait for the next check the chart gives (h).
    pub fn longest_check_h(&self) -> f64 {
        self.next_check.iter().map(|n| n.minutes).fold(0.0, f64::max) / 60.0
    }
    /// Below this BG (mg/dL) the chart stops insulin; the LQG hypoglycaemia guard uses it too.
    pub fn hold_threshold_mg_dl(&self) -> f64 {
        self.hold_threshold_mg_dl
    }
    /// A reading below this is a low (mg/dL).
    pub fn hypoglycaemia_mg_dl(&self) -> f64 {
        self.hypoglycaemia_mg_dl
    }
    /// Rates are rounded to this increment (U/h).
    pub fn rate_increment_u_per_h(&self) -> f64 {
        self.rate_increment_u_per_h
    }

    /// The chart's restart rate after a low (U/h): its resume rule for a hold whose lowest BG
    /// was `low_mg_dl` (the first in-hold rule that resumes, directly or after a timed hold, and
    /// whose lowest-BG condition holds the low) applied to `last_rate_u_per_h`, the rate before
    /// the low; [`DEFAULT_RESTART_SHARE`] of it when the chart has no such rule.
    pub fn restart_rate_u_per_h(&self, last_rate_u_per_h: f64, low_mg_dl: f64) -> f64 {
        let percent = self
            .rule
            .iter()
            .filter(|r| r.state == InfusionState::InHold)
            .filter(|r| r.lowest_bg_since_stop_mg_dl.is_none_or(|c| c.contains(low_mg_dl)))
            .find_map(|r| match &r.action {
                Action::Resume { percent } => Some(*percent),
                Action::TimedHold { then, .. } => match then.as_ref() {
                    Action::Resume { percent } => Some(*percent),
                    _ => None,
                },
                _ => None,
            });
        let share = percent.map_or(DEFAULT_RESTART_SHARE, |p| p / 100.0);
        crate::units::round_to_increment((share * last_rate_u_per_h).max(0.0), self.rate_increment_u_per_h)
    }

    /// The chart's step (U/h) at a rate, from its step-size table.
    pub fn step_u_per_h(&self, rate_u_per_h: f64) -> Option<f64> {
        self.step_sizes.iter().find(|s| s.rate_u_per_h.contains(rate_u_per_h)).map(|s| s.step_u_per_h)
    }
    /// The rules, in file order.
    pub fn rules(&self) -> &[Rule] {
        &self.rule
    }

    fn validate(&self) -> Result<(), String> {
        let finite_pos = |x: f64| x.is_finite() && x > 0.0;
        for (name, value) in
            [("id", &self.id), ("name", &self.name), ("version", &self.version), ("source", &self.source)]
        {
            if value.trim().is_empty() {
                return Err(format!("{name} is empty"));
            }
        }
        if !self.id.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') || self.id.len() > 32 {
            return Err("id must be 1-32 letters, digits, '-' or '_'".into());
        }
        let t = self.target_mg_dl;
        if !(t.low.is_finite() && t.high.is_finite() && 40.0 <= t.low && t.low < t.high && t.high <= 400.0) {
            return Err("target_mg_dl must have 40 <= low < high <= 400".into());
        }
        if !finite_pos(self.hold_threshold_mg_dl) || !finite_pos(self.rate_increment_u_per_h) {
            return Err("hold_threshold_mg_dl and rate_increment_u_per_h must be positive".into());
        }
        if !(self.hypoglycaemia_mg_dl.is_finite() && (40.0..=100.0).contains(&self.hypoglycaemia_mg_dl)) {
            return Err("hypoglycaemia_mg_dl must be 40-100 mg/dL".into());
        }
        if let Some(x) = self.call_physician_above_u_per_h
            && !finite_pos(x)
        {
            return Err("call_physician_above_u_per_h must be positive".into());
        }
        self.validate_step_sizes()?;
        for d in &self.dextrose {
            if !finite_pos(d.grams_d50) {
                return Err(format!("dextrose for BG {}: grams_d50 must be positive", d.bg_mg_dl));
            }
        }
        match self.next_check.last() {
            Some(last)
                if last.bg_mg_dl.is_none()
                    && last.previous_bg_mg_dl.is_none()
                    && !last.after_timed_hold
                    && !last.while_stopped => {}
            _ => return Err("the last next_check row must have no condition (the otherwise case)".into()),
        }
        if let Some(bad) = self.next_check.iter().find(|n| !finite_pos(n.minutes)) {
            return Err(format!("next_check minutes must be positive, got {}", bad.minutes));
        }
        if self.rule.is_empty() {
            return Err("no rules".into());
        }
        for (k, rule) in self.rule.iter().enumerate() {
            let at = || format!("rule {} ({:?})", k + 1, rule.text);
            if rule.text.trim().is_empty() {
                return Err(format!("rule {}: text is empty", k + 1));
            }
            if rule.previous_bg_mg_dl.is_some() && self.single_reading == SingleReading::ChangeZero {
                return Err(format!(
                    "{}: uses previous_bg_mg_dl, but single_reading = \"change_zero\" leaves no previous BG",
                    at()
                ));
            }
            self.validate_action(&rule.action, rule.state, false).map_err(|e| format!("{}: {e}", at()))?;
        }
        for state in InfusionState::ALL {
            self.check_coverage(state)?;
        }
        Ok(())
    }

    fn validate_step_sizes(&self) -> Result<(), String> {
        let rows = &self.step_sizes;
        if rows.is_empty() {
            return Ok(());
        }
        let mut expected_lo = 0.0;
        let mut expected_closed = true;
        for row in rows {
            let i = row.rate_u_per_h;
            if (i.lo - expected_lo).abs() > 1e-12 || i.lo_closed != expected_closed {
                return Err(format!(
                    "step_sizes must cover rates from 0 up without gaps or overlaps; {i} does not follow"
                ));
            }
            if !(row.step_u_per_h.is_finite() && row.step_u_per_h > 0.0) {
                return Err(format!("step_sizes {i}: step must be positive"));
            }
            expected_lo = i.hi;
            expected_closed = !i.hi_closed;
        }
        if expected_lo.is_finite() {
            return Err("the last step_sizes row must be unbounded above".into());
        }
        Ok(())
    }

    fn validate_action(&self, action: &Action, state: InfusionState, nested: bool) -> Result<(), String> {
        let pct = |p: f64| p.is_finite() && (0.0..=100.0).contains(&p);
        let nonneg = |x: f64| x.is_finite() && x >= 0.0;
        match action {
            Action::Keep | Action::Stop => Ok(()),
            Action::Start { per_mg_dl, minus_mg_dl, .. } => {
                (per_mg_dl.is_finite() && *per_mg_dl > 0.0 && nonneg(*minus_mg_dl))
                    .then_some(())
                    .ok_or_else(|| "start needs per_mg_dl > 0 and minus_mg_dl >= 0".into())
            }
            Action::Steps { steps } => {
                if self.step_sizes.is_empty() {
                    Err("steps action without a step_sizes table".into())
                } else if *steps == 0 {
                    Err("steps = 0: write kind = \"keep\"".into())
                } else {
                    Ok(())
                }
            }
            Action::Increase { percent, at_least_u_per_h } | Action::Decrease { percent, at_least_u_per_h } => {
                (pct(*percent) && nonneg(*at_least_u_per_h) && (*percent > 0.0 || *at_least_u_per_h > 0.0))
                    .then_some(())
                    .ok_or_else(|| {
                        "increase/decrease need 0 <= percent <= 100 and at_least_u_per_h >= 0, not both 0".into()
                    })
            }
            Action::Add { u_per_h } => (u_per_h.is_finite() && *u_per_h != 0.0)
                .then_some(())
                .ok_or_else(|| "add needs a non-zero finite u_per_h".into()),
            Action::Resume { percent } => {
                if state != InfusionState::InHold {
                    Err("resume is only meaningful in state \"in_hold\"".into())
                } else if !(pct(*percent) && *percent > 0.0) {
                    Err("resume needs 0 < percent <= 100".into())
                } else {
                    Ok(())
                }
            }
            Action::TimedHold { minutes, then } => {
                if nested {
                    return Err("a timed hold cannot contain another".into());
                }
                if !(minutes.is_finite() && *minutes > 0.0) {
                    return Err("timed_hold minutes must be positive".into());
                }
                self.validate_action(then, state, true)
            }
        }
    }

    /// Proves that exactly one rule of `state` matches every combination of inputs.
    fn check_coverage(&self, state: InfusionState) -> Result<(), String> {
        let rules: Vec<&Rule> = self.rule.iter().filter(|r| r.state == state).collect();
        if rules.is_empty() {
            return Err(format!("no rule for state {state:?}"));
        }
        let (bg_lo, bg_hi) = BG_DOMAIN_MG_DL;
        let bg_points = representatives(rules.iter().map(|r| r.bg_mg_dl), Some((bg_lo, bg_hi)));
        let prev_points = if rules.iter().any(|r| r.previous_bg_mg_dl.is_some()) {
            representatives(rules.iter().filter_map(|r| r.previous_bg_mg_dl), Some((bg_lo, bg_hi)))
        } else {
            vec![f64::NAN]
        };
        let change_points = if rules.iter().any(|r| r.change_mg_dl_per_h.is_some()) {
            representatives(rules.iter().filter_map(|r| r.change_mg_dl_per_h), None)
        } else {
            vec![f64::NAN]
        };
        let lowest_points = if rules.iter().any(|r| r.lowest_bg_since_stop_mg_dl.is_some()) {
            representatives(rules.iter().filter_map(|r| r.lowest_bg_since_stop_mg_dl), Some((bg_lo, bg_hi)))
        } else {
            vec![f64::NAN]
        };
        let holds = |cond: Option<Interval>, x: f64| cond.is_none_or(|c| c.contains(x));
        for &bg in &bg_points {
            for &prev in &prev_points {
                for &change in &change_points {
                    for &lowest in &lowest_points {
                        let matching: Vec<&&Rule> = rules
                            .iter()
                            .filter(|r| {
                                r.bg_mg_dl.contains(bg)
                                    && holds(r.previous_bg_mg_dl, prev)
                                    && holds(r.change_mg_dl_per_h, change)
                                    && holds(r.lowest_bg_since_stop_mg_dl, lowest)
                            })
                            .collect();
                        if matching.len() != 1 {
                            let mut at = format!("state {state:?}, BG {bg}");
                            if !prev.is_nan() {
                                at += &format!(", previous BG {prev}");
                            }
                            if !change.is_nan() {
                                at += &format!(", change {change} mg/dL/h");
                            }
                            if !lowest.is_nan() {
                                at += &format!(", lowest BG since stop {lowest}");
                            }
                            return Err(if matching.is_empty() {
                                format!("gap: no rule matches {at}")
                            } else {
                                let texts: Vec<&str> = matching.iter().map(|r| r.text.as_str()).collect();
                                format!("overlap: {} rules match {at}: {texts:?}", matching.len())
                            });
                        }
                    }
                }
            }
        }
        Ok(())
    }
}

/// Points that visit every cell of the partition the intervals' ends make: each end, each
/// midpoint between consecutive ends, and a point beyond each extreme (or the domain's ends).
fn representatives(intervals: impl Iterator<Item = Interval>, domain: Option<(f64, f64)>) -> Vec<f64> {
    let mut ends: Vec<f64> = intervals.flat_map(|i| i.finite_ends().collect::<Vec<_>>()).collect();
    if let Some((lo, hi)) = domain {
        ends.retain(|&x| (lo..=hi).contains(&x));
        ends.push(lo);
        ends.push(hi);
    }
    ends.sort_by(f64::total_cmp);
    ends.dedup();
    let mut points = Vec::with_capacity(2 * ends.len() + 2);
    if domain.is_none() {
        points.push(ends.first().copied().unwrap_or(0.0) - 1.0);
    }
    for (k, &x) in ends.iter().enumerate() {
        points.push(x);
        if let Some(&next) = ends.get(k + 1) {
            points.push(0.5 * (x + next));
        }
    }
    if domain.is_none() {
        points.push(ends.last().copied().unwrap_or(0.0) + 1.0);
    }
    points
}
