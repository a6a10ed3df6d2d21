//! The safety envelope every controller's rate is held in: an ordered list of named rules,
//! each one file with its own tests and a name that is its guard code (`spec/clinical-safety.md`
//! "Design"). The envelope only runs the list; a rule lowers the rate or brings the next check
//! forward, never the other way (but for `high_need_floor`), and records a [`Guard`] with its
//! numbers when it changes the advice. Adding a rule is a new file and one line in [`CLINICAL`].
//!
//! In order:
//! 1. `cap`: clip to `[0, max_rate]` (the paper's 25 U/h) and round to the pump increment;
//! 2. `high_need_floor`: BG at or above 250 at the last two checks and not falling: at least
//!    the chart's rate (the only rule that raises; every later one may lower again);
//! 3. `hypoglycaemia_guard`: latest BG below the chart's hold threshold gives 0 U/h;
//! 4. `implausible_record`: while a charted rate is in doubt, at most the highest plausible one;
//! 5. `falling_bg` (S1): a fall never gets more insulin; a fast one gets a 30 min hold;
//! 6. `recent_low` (S2): after a low, nothing until BG is back, then at most the chart's restart;
//! 7. `nutrition_reduced` (S3): a cut in nutrition, done or planned, never raises the rate;
//! 8. `carbohydrate_stopped`: a stop of 5 g/h or more halves the rate in force;
//! 9. `interruption_restart`: after a drip was off with no low, at most its rate and one step;
//! 10. `chart_safety_action` (S4): when the chart stops, holds, gives dextrose or calls the
//!     physician, at most the chart's rate;
//! 11. `confirm_latest_reading` (S5): a latest reading that jumped is repeated before acting;
//! 12. `dextrose_from_protocol`: the chart's dextrose is carried over unchanged.
//!
//! The paper's envelope ([`RuleSet::Paper`]) is 1, 3 and 12: what reproduces its tables.
//! A rule reads the window through [`History`], built once per decision.

mod cap;
mod carbohydrate_stopped;
mod chart_safety_action;
mod confirm_latest_reading;
mod dextrose;
mod falling_bg;
mod high_need_floor;
mod history;
mod hypoglycaemia;
mod implausible_record;
mod interruption_restart;
mod nutrition_reduced;
mod recent_low;

use serde::Serialize;

pub use history::{
    CarbohydrateStop, Change, ChartFacts, HIGH_NEED_MG_DL, HighNeed, History, Jump, Low, NutritionCut,
    PERSISTENT_HIGH_MG_DL, STEADY_H, STEADY_READINGS, Steady,
};

use super::{ControlInputs, Guard};

/// A rule: reads the decision, lowers the held rate or brings its check forward.
pub type Rule = fn(&Decision<'_>, &mut Held);

/// The paper's envelope.
const PAPER: [(&str, Rule); 3] =
    [(cap::CODE, cap::apply), (hypoglycaemia::CODE, hypoglycaemia::apply), (dextrose::CODE, dextrose::apply)];

/// Every rule, in the order they run.
const CLINICAL: [(&str, Rule); 12] = [
    (cap::CODE, cap::apply),
    (high_need_floor::CODE, high_need_floor::apply),
    (hypoglycaemia::CODE, hypoglycaemia::apply),
    (implausible_record::CODE, implausible_record::apply),
    (falling_bg::CODE, falling_bg::apply),
    (recent_low::CODE, recent_low::apply),
    (nutrition_reduced::CODE, nutrition_reduced::apply),
    (carbohydrate_stopped::CODE, carbohydrate_stopped::apply),
    (interruption_restart::CODE, interruption_restart::apply),
    (chart_safety_action::CODE, chart_safety_action::apply),
    (confirm_latest_reading::CODE, confirm_latest_reading::apply),
    (dextrose::CODE, dextrose::apply),
];

/// What a rule reads: the controller's raw rate, its inputs and the envelope's settings.
pub struct Decision<'a> {
    /// The controller's rate before the envelope (U/h).
    pub raw_u_per_h: f64,
    /// The controller's inputs, with the window's history.
    pub inputs: &'a ControlInputs,
    /// The settings.
    pub envelope: &'a Envelope,
    /// How the controller rounds to the pump increment (halves up, or down).
    pub round: fn(f64, f64) -> f64,
}

/// The rate as the rules leave it.
#[derive(Debug, Clone, PartialEq)]
pub struct Held {
    /// The rate (U/h).
    pub rate_u_per_h: f64,
    /// The next check comes at most this far away (h); infinity when no rule asked.
    pub check_within_h: f64,
    /// The guards recorded, in the order the rules ran.
    pub guards: Vec<Guard>,
}

impl Held {
    /// Lowers the rate to `limit` and the check to `check_h`, recording `guard` when either
    /// changed the advice (a check sooner than `latest_check_h`, the controller's own).
    pub fn limit(&mut self, limit_u_per_h: f64, check_h: Option<f64>, latest_check_h: f64, guard: Guard) {
        let lowers = self.rate_u_per_h > limit_u_per_h + 1e-9;
        let sooner = check_h.is_some_and(|c| c < latest_check_h.min(self.check_within_h) - 1e-9);
        if lowers {
            self.rate_u_per_h = limit_u_per_h.max(0.0);
        }
        if let Some(c) = check_h {
            self.check_within_h = self.check_within_h.min(c);
        }
        if lowers || sooner {
            self.guards.push(guard);
        }
    }

    /// [`Held::limit`], recording `guard` whether or not it changed the advice: for a rule a
    /// nurse must see while it is in force (a recent low).
    pub fn limit_and_say(&mut self, limit_u_per_h: f64, check_h: Option<f64>, guard: Guard) {
        let n = self.guards.len();
        self.limit(limit_u_per_h, check_h, 0.0, guard);
        if self.guards.len() == n {
            self.guards.push(guard);
        }
    }
}

/// Runs the envelope's rules on a controller's raw rate: the rate to deliver, how soon the
/// next check must come, and the guards.
pub fn hold(raw_u_per_h: f64, inputs: &ControlInputs, envelope: &Envelope, round: fn(f64, f64) -> f64) -> Held {
    let decision = Decision { raw_u_per_h, inputs, envelope, round };
    let mut held = Held { rate_u_per_h: raw_u_per_h, check_within_h: f64::INFINITY, guards: Vec::new() };
    let clinical = envelope.rules == RuleSet::Clinical;
    for (k, (_, rule)) in envelope.rules.rules().iter().enumerate() {
        if !(clinical && envelope.without.has(k)) {
            rule(&decision, &mut held);
        }
    }
    held
}

#[cfg(test)]
pub(crate) mod test_support;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_rule_is_named_by_its_guard_code_and_the_paper_list_is_a_prefix_of_the_clinical_ones_order() {
        let clinical: Vec<&str> = RuleSet::Clinical.rules().iter().map(|r| r.0).collect();
        assert_eq!(
            clinical,
            [
                "cap",
                "high_need_floor",
                "hypoglycaemia_guard",
                "implausible_record",
                "falling_bg",
                "recent_low",
                "nutrition_reduced",
                "carbohydrate_stopped",
                "interruption_restart",
                "chart_safety_action",
                "confirm_latest_reading",
                "dextrose_from_protocol"
            ]
        );
        let paper: Vec<&str> = RuleSet::Paper.rules().iter().map(|r| r.0).collect();
        assert_eq!(paper, ["cap", "hypoglycaemia_guard", "dextrose_from_protocol"]);
        assert_eq!(RuleSet::parse("paper"), Some(RuleSet::Paper));
        assert_eq!(RuleSet::parse("none"), None);
    }
}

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
    /// Which rules run: the clinical list (the default) or the paper's (cap, rounding,
    /// hypoglycaemia guard), which reproduces the paper's tables.
    pub rules: RuleSet,
    /// The falls at which the model holds the drip (S1).
    pub fall_hold: FallHold,
    /// Rules left out, by their place in [`CLINICAL`] (bit k: rule k): for the experiments that
    /// measure what each rule costs (`simulate --envelope-without`); empty in the service.
    #[serde(skip_serializing_if = "RuleMask::is_empty")]
    pub without: RuleMask,
}

/// A set of the clinical rules, by their place in the list.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct RuleMask(pub u16);

impl RuleMask {
    /// No rule.
    pub fn is_empty(&self) -> bool {
        self.0 == 0
    }

    /// The rules of these codes, or why not: the first code that is not a clinical rule's
    /// (the cap, the hypoglycaemia guard and the dextrose cannot be left out).
    pub fn of(codes: &[&str]) -> Result<RuleMask, String> {
        let mut mask = 0u16;
        for code in codes {
            match CLINICAL.iter().position(|(c, _)| c == code) {
                Some(k) if ![cap::CODE, hypoglycaemia::CODE, dextrose::CODE].contains(code) => mask |= 1 << k,
                _ => return Err(format!("{code:?} is not a clinical rule that can be left out")),
            }
        }
        Ok(RuleMask(mask))
    }

    fn has(&self, k: usize) -> bool {
        self.0 & (1 << k) != 0
    }
}

/// Which list of rules the envelope runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RuleSet {
    /// Every rule of `spec/clinical-safety.md` (S1-S5) after the paper's.
    #[default]
    Clinical,
    /// The paper's envelope only: cap, rounding, hypoglycaemia guard, the chart's dextrose.
    Paper,
}

impl RuleSet {
    /// The stable name, as `--envelope` spells it.
    pub fn name(self) -> &'static str {
        match self {
            RuleSet::Clinical => "clinical",
            RuleSet::Paper => "paper",
        }
    }

    /// The rule set of that name.
    pub fn parse(name: &str) -> Option<RuleSet> {
        [RuleSet::Clinical, RuleSet::Paper].into_iter().find(|r| r.name() == name)
    }

    /// The rules, in the order they run: each a name (its guard code) and its function.
    pub fn rules(self) -> &'static [(&'static str, Rule)] {
        match self {
            RuleSet::Clinical => &CLINICAL,
            RuleSet::Paper => &PAPER,
        }
    }
}

/// The falls (mg/dL per hour) above which the model holds the drip for 30 min, by the latest
/// BG (S1's defaults, after the rate-of-change columns of the Yale protocol), and what a slower
/// fall allows.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FallHold {
    /// A fall of at most this (mg/dL per hour) does not count as one: a change inside a
    /// reading's error. S1 as written has 0; 10 is this project's default, measured in the
    /// README ("Clinical safety"): with 0 the default arm's mean BG under chart A rose 11.0
    /// mg/dL over the trial before the envelope, with 10 by 2.0, and no arm had fewer lows.
    pub counts_from_mg_dl_per_h: f64,
    /// In a fall that is not held, the model may go as high as the chart's own rate when that
    /// is above the rate in force (the chart is written for falls). S1 as written: false.
    pub up_to_chart: bool,
    /// With BG below 140 mg/dL.
    pub below_140_mg_dl_per_h: f64,
    /// With BG 140-199 mg/dL.
    pub from_140_mg_dl_per_h: f64,
    /// With BG 200 mg/dL or above.
    pub from_200_mg_dl_per_h: f64,
}

impl Default for FallHold {
    fn default() -> Self {
        FallHold {
            counts_from_mg_dl_per_h: 10.0,
            up_to_chart: false,
            below_140_mg_dl_per_h: 25.0,
            from_140_mg_dl_per_h: 50.0,
            from_200_mg_dl_per_h: 75.0,
        }
    }
}

impl FallHold {
    /// The hold threshold at a BG (mg/dL per hour).
    pub fn at(&self, bg_mg_dl: f64) -> f64 {
        if bg_mg_dl < 140.0 {
            self.below_140_mg_dl_per_h
        } else if bg_mg_dl < 200.0 {
            self.from_140_mg_dl_per_h
        } else {
            self.from_200_mg_dl_per_h
        }
    }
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
            max_rate_u_per_h: crate::units::MAX_RATE_U_PER_H,
            pump_increment_u_per_h: 0.1,
            stale_after_h: 4.0,
            default_hold_h: 1.0,
            min_glucose_span_h: 12.0,
            min_glucose_values: 6,
            short_window_below_h: 20.0,
            measurement_var_mg2_dl2: 0.0,
            rules: RuleSet::Clinical,
            fall_hold: FallHold::default(),
            without: RuleMask::default(),
        }
    }
}
