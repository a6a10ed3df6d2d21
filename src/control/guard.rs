//! The guards that changed or qualified a controller's advice, each with its numbers, and their
//! words. A guard's message is what a nurse reads on the card and the page (S9): what happened
//! and what the model does, with BG in the unit the window was sent in and times on the ward's
//! clock; never a negative rate, a rate above the cap, a symbol or a gain. The machine fields
//! (`code`, `value_u_per_h`) carry the numbers for physicians and auditors.

use crate::wording::{Wording, number_text};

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
    /// The chart's dextrose rescue is carried with the model's advice.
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
    /// BG fell (S1): at most the rate in force, or a hold when it fell fast.
    FallingBg {
        /// The fall (mg/dL/h, positive).
        fall_mg_dl_per_h: f64,
        /// The earlier of the two readings (mg/dL) and its time (h).
        from_mg_dl: f64,
        /// Its time (h from the decision).
        from_t_h: f64,
        /// The latest reading (mg/dL).
        to_mg_dl: f64,
        /// The fall was faster than the level's hold threshold (mg/dL/h), when it was.
        hold_above_mg_dl_per_h: Option<f64>,
        /// The rate the model may give (U/h).
        limit_u_per_h: f64,
    },
    /// A low in the window (S2): no insulin until BG is back, then at most the chart's
    /// restart.
    RecentLow {
        /// The low (mg/dL).
        low_mg_dl: f64,
        /// Its time (h from the decision).
        low_t_h: f64,
        /// The chart's low threshold (mg/dL).
        threshold_mg_dl: f64,
        /// BG is not yet back (no reading of at least 100 mg/dL 30 min after the low).
        held: bool,
        /// The rate the model may give (U/h).
        limit_u_per_h: f64,
        /// Hours after the low the limit lasts.
        lasts_h: f64,
    },
    /// Nutrition stopped, fell, or is planned to (S3): at most the rate in force.
    NutritionReduced {
        /// When (h from the decision; positive for a plan).
        t_h: f64,
        /// The share of nutrition left after the cut (0 for a stop).
        remaining_share: f64,
        /// The cut is a recorded plan.
        planned: bool,
        /// The rate the model may give (U/h).
        limit_u_per_h: f64,
    },
    /// The chart stops or holds the drip, gives dextrose or calls the physician (S4): the
    /// model gives at most the chart's rate while it does.
    ChartSafetyAction {
        /// What the chart does.
        action: ChartSafety,
        /// The chart's rate (U/h).
        chart_rate_u_per_h: f64,
    },
    /// BG high at the last two checks and not falling: at least the chart's rate.
    HighNeedFloor {
        /// The latest reading (mg/dL).
        latest_mg_dl: f64,
        /// The model's rate before the floor (U/h).
        model_u_per_h: f64,
        /// The chart's rate, the floor (U/h).
        chart_u_per_h: f64,
    },
    /// A record that cannot be right was left out: at most the highest plausible rate.
    ImplausibleRecord {
        /// The record.
        record: crate::window::ImplausibleRecord,
        /// The rate the model may give (U/h).
        limit_u_per_h: f64,
    },
    /// Carbohydrate stopped: half the rate in force (or the rate in force when BG is high and
    /// rising), a check within 1 h.
    CarbohydrateStopped {
        /// When (h from the decision; positive for a plan).
        t_h: f64,
        /// What stopped, when the window says.
        route: Option<crate::window::NutritionRoute>,
        /// A recorded plan.
        planned: bool,
        /// The rate was halved (false: kept at most at the rate in force).
        halved: bool,
        /// The rate the model may give (U/h).
        limit_u_per_h: f64,
    },
    /// The drip was off with no low: at most the rate before the stop and one step.
    InterruptionRestart {
        /// The interruption.
        interruption: crate::protocol::Interruption,
        /// The rate the model may give (U/h).
        limit_u_per_h: f64,
    },
    /// The latest reading jumped from the one before (S5): repeat it before acting; at most
    /// the rate in force and a check within 15 min.
    ConfirmLatestReading {
        /// The latest reading (mg/dL).
        latest_mg_dl: f64,
        /// The reading before it (mg/dL).
        previous_mg_dl: f64,
        /// Its time (h from the decision).
        previous_t_h: f64,
        /// The rate the model may give (U/h).
        limit_u_per_h: f64,
    },
}

/// The chart's safety actions that bound the model (S4), the strongest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChartSafety {
    /// The chart stops the drip.
    Stops,
    /// The chart holds the drip for a time, then restarts it.
    Holds {
        /// The hold (min).
        minutes: u32,
    },
    /// The chart gives dextrose.
    GivesDextrose,
    /// The chart calls the physician.
    CallsPhysician,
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

/// "at most 3.0 U/h" or "no insulin".
fn limit_words(u: f64) -> String {
    if u <= 0.0 { "no insulin".into() } else { format!("at most {u:.1} U/h") }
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
            Guard::FallingBg { .. } => "falling_bg",
            Guard::RecentLow { .. } => "recent_low",
            Guard::NutritionReduced { .. } => "nutrition_reduced",
            Guard::ChartSafetyAction { .. } => "chart_safety_action",
            Guard::ConfirmLatestReading { .. } => "confirm_latest_reading",
            Guard::HighNeedFloor { .. } => "high_need_floor",
            Guard::ImplausibleRecord { .. } => "implausible_record",
            Guard::CarbohydrateStopped { .. } => "carbohydrate_stopped",
            Guard::InterruptionRestart { .. } => "interruption_restart",
        }
    }

    /// Text for the nurse, in `w`'s unit and clock; rates never below 0 or above `cap`.
    pub fn message(&self, w: &Wording, cap_u_per_h: f64) -> String {
        match self {
            Guard::CappedAtMaximum { max_rate_u_per_h } => {
                format!("the model asked for more than the {max_rate_u_per_h:.0} U/h cap; it gives the cap")
            }
            Guard::ClippedAtZero => "the model would stop the insulin".into(),
            Guard::Hypoglycaemia { latest_bg_mg_dl, threshold_mg_dl } => format!(
                "the latest BG, {}, is below {}: no insulin from the model",
                w.bg(*latest_bg_mg_dl),
                w.bg(*threshold_mg_dl)
            ),
            Guard::DextroseFromProtocol { grams } => {
                format!("give {grams} g D50 ({:.0} mL) as the chart says", grams * crate::protocol::D50_ML_PER_G)
            }
            Guard::Bound { kind, value_u_per_h, binding } => {
                let v = *value_u_per_h;
                let over = !v.is_finite() || v > cap_u_per_h;
                // A cap is said rounded down, a floor rounded up: the number shown is one the
                // rate given keeps.
                let down = |x: f64| {
                    if x <= 0.0 {
                        "no insulin".to_string()
                    } else {
                        format!("{:.1} U/h", (x * 10.0 + 1e-9).floor() / 10.0)
                    }
                };
                let up = |x: f64| format!("{:.1} U/h", (x * 10.0 - 1e-9).ceil() / 10.0);
                let beyond = format!("more than the {cap_u_per_h:.0} U/h cap");
                let at_most = if over {
                    format!("any rate up to the {cap_u_per_h:.0} U/h cap")
                } else {
                    format!("{} or less", down(v))
                };
                let what = match *kind {
                    BoundKind::HypoglycaemiaRiskCap { alpha, low_mg_dl, late_margin_h } => format!(
                        "to keep the chance of BG below {} up to the next check (and {:.0} min after it, in case the check is late) at most {:.0}%, the model gives {at_most}",
                        w.bg(low_mg_dl),
                        late_margin_h * 60.0,
                        alpha * 100.0,
                    ),
                    BoundKind::EquilibriumCap { floor_mg_dl } => format!(
                        "so that BG would settle no lower than {} if the next check never came, the model gives {at_most}",
                        w.bg(floor_mg_dl),
                    ),
                    BoundKind::StepLimit { step_u_per_h } => format!(
                        "the model raises the rate by at most {step_u_per_h:.1} U/h at one check, to {}",
                        if over { beyond.clone() } else { down(v) }
                    ),
                    BoundKind::HyperglycaemiaFloor { high_mg_dl, probability } => format!(
                        "keeping the chance of BG above {} at the next check at most {:.0}% would need {}",
                        w.bg(high_mg_dl),
                        probability * 100.0,
                        if over { beyond.clone() } else { format!("at least {}", up(v)) }
                    ),
                };
                let role = if *binding { "; this set the rate" } else { "" };
                format!("{what}{role}")
            }
            Guard::RiskAtZeroInsulin { u_max_u_per_h: _, low_mg_dl, alpha } => format!(
                "even with no insulin the forecast gives more than a {:.0}% chance of BG below {} before the next check: no insulin, check BG in 15 minutes",
                alpha * 100.0,
                w.bg(*low_mg_dl)
            ),
            Guard::FallingBg {
                fall_mg_dl_per_h,
                from_mg_dl,
                from_t_h,
                to_mg_dl,
                hold_above_mg_dl_per_h,
                limit_u_per_h,
            } => {
                let fall = format!(
                    "BG fell from {} at {} to {} now, {}",
                    w.bg(*from_mg_dl),
                    w.clock(*from_t_h),
                    w.bg(*to_mg_dl),
                    w.bg_per_h(*fall_mg_dl_per_h)
                );
                match hold_above_mg_dl_per_h {
                    Some(limit) => format!(
                        "{fall}, faster than {}: the model holds the insulin for 30 min, as a chart does for a fast fall, and BG is checked within 30 min",
                        w.bg_per_h(*limit)
                    ),
                    None => format!("{fall}: the model does not raise the rate ({})", limit_words(*limit_u_per_h)),
                }
            }
            Guard::RecentLow { low_mg_dl, low_t_h, threshold_mg_dl, held, limit_u_per_h, lasts_h } => {
                let low =
                    format!("BG was {} at {}, below {}", w.bg(*low_mg_dl), w.clock(*low_t_h), w.bg(*threshold_mg_dl));
                if *held {
                    format!(
                        "{low}: no insulin from the model until a BG of at least {} taken 30 min or more after the low; check BG within 30 min",
                        w.bg(100.0)
                    )
                } else if *limit_u_per_h <= 0.0 {
                    format!(
                        "{low}: the model does not restart the insulin before the chart does; until {} it gives no more than the chart's restart, and BG is checked within 1 h",
                        w.clock(low_t_h + lasts_h)
                    )
                } else {
                    format!(
                        "{low}: until {} the model gives {}, the chart's restart, and BG is checked within 1 h",
                        w.clock(low_t_h + lasts_h),
                        limit_words(*limit_u_per_h)
                    )
                }
            }
            Guard::NutritionReduced { t_h, remaining_share, planned, limit_u_per_h } => {
                let what = if *remaining_share <= 1e-9 {
                    "stop".to_string()
                } else {
                    format!("fall to {:.0}% of its rate", 100.0 * remaining_share)
                };
                let when = if *planned && *t_h > 0.0 {
                    format!("nutrition is planned to {what} at {}", w.clock(*t_h))
                } else {
                    let past = if *remaining_share <= 1e-9 {
                        "stopped".to_string()
                    } else {
                        format!("fell to {:.0}% of its rate", 100.0 * remaining_share)
                    };
                    format!("nutrition {past} at {}", w.clock(*t_h))
                };
                format!("{when}: the model does not raise the rate ({})", limit_words(*limit_u_per_h))
            }
            Guard::ChartSafetyAction { action, chart_rate_u_per_h } => {
                let (what, during) = match action {
                    ChartSafety::Stops => ("the chart stops the insulin".to_string(), "while it is stopped"),
                    ChartSafety::Holds { minutes } => {
                        (format!("the chart holds the insulin for {minutes} min"), "during the hold")
                    }
                    ChartSafety::GivesDextrose => ("the chart gives dextrose".to_string(), "now"),
                    ChartSafety::CallsPhysician => {
                        ("the chart calls the physician".to_string(), "until the physician decides")
                    }
                };
                format!(
                    "{what}: the model gives {} {during}",
                    limit_words(*chart_rate_u_per_h).replace("at most ", "at most the chart's ")
                )
            }
            Guard::ConfirmLatestReading { latest_mg_dl, previous_mg_dl, previous_t_h, limit_u_per_h } => format!(
                "the latest BG, {}, is far from {} at {}: repeat the reading before acting; until then the model does not raise the rate ({}) and BG is checked within 15 min",
                w.bg(*latest_mg_dl),
                w.bg(*previous_mg_dl),
                w.clock(*previous_t_h),
                limit_words(*limit_u_per_h)
            ),
            Guard::HighNeedFloor { latest_mg_dl, model_u_per_h: _, chart_u_per_h } => format!(
                "BG has stayed high (now {}) and is not falling: the need for insulin has risen, so the model gives at least the chart's {chart_u_per_h:.1} U/h",
                w.bg(*latest_mg_dl)
            ),
            Guard::ImplausibleRecord { record, limit_u_per_h } => {
                let (what, unit) = match record.kind {
                    crate::window::RecordKind::InsulinRate => ("insulin rate", "U/h"),
                    crate::window::RecordKind::NutritionRate => ("nutrition rate", "mL/h"),
                    crate::window::RecordKind::DextroseRate => ("dextrose infusion", "g/h"),
                };
                format!(
                    "the {what} charted at {}, {} {unit}, cannot be right and is left out until it is checked; the model gives {}",
                    w.clock(record.t_h),
                    number_text(record.value),
                    limit_words(*limit_u_per_h)
                )
            }
            Guard::CarbohydrateStopped { t_h, route, planned, halved, limit_u_per_h } => {
                let what = route.map_or("Nutrition", |r| r.words());
                let when = if *planned {
                    format!("{what} is planned to stop at {}", w.clock(*t_h))
                } else {
                    format!("{what} stopped at {}", w.clock(*t_h))
                };
                if *halved {
                    format!("{when}: insulin halved ({}), BG checked within 1 h", limit_words(*limit_u_per_h))
                } else {
                    format!(
                        "{when}: BG is above {} and rising, so the model does not raise the rate ({}); BG checked within 1 h",
                        w.bg(200.0),
                        limit_words(*limit_u_per_h)
                    )
                }
            }
            Guard::InterruptionRestart { interruption, limit_u_per_h } => format!(
                "the insulin was off since {} with no low (a line or pump stop, not a low): the model restarts at {}, the rate before the stop and one step at most",
                w.clock(interruption.stopped_t_h),
                limit_words(*limit_u_per_h)
            ),
        }
    }

    /// The value of a bound (U/h), for the guards that have one (and it is finite: a chance
    /// constraint that no rate meets may leave its root unbounded).
    pub fn value_u_per_h(&self) -> Option<f64> {
        self.raw_value_u_per_h().filter(|v| v.is_finite())
    }

    fn raw_value_u_per_h(&self) -> Option<f64> {
        match self {
            Guard::Bound { value_u_per_h, .. } => Some(*value_u_per_h),
            Guard::RiskAtZeroInsulin { u_max_u_per_h, .. } => Some(*u_max_u_per_h),
            Guard::CappedAtMaximum { max_rate_u_per_h } => Some(*max_rate_u_per_h),
            Guard::FallingBg { limit_u_per_h, .. }
            | Guard::RecentLow { limit_u_per_h, .. }
            | Guard::NutritionReduced { limit_u_per_h, .. }
            | Guard::ConfirmLatestReading { limit_u_per_h, .. }
            | Guard::ImplausibleRecord { limit_u_per_h, .. }
            | Guard::CarbohydrateStopped { limit_u_per_h, .. }
            | Guard::InterruptionRestart { limit_u_per_h, .. } => Some(*limit_u_per_h),
            Guard::HighNeedFloor { chart_u_per_h, .. } => Some(*chart_u_per_h),
            Guard::ChartSafetyAction { chart_rate_u_per_h, .. } => Some(*chart_rate_u_per_h),
            _ => None,
        }
    }

    /// True for the bound that set the rate.
    pub fn binding(&self) -> bool {
        matches!(self, Guard::Bound { binding: true, .. } | Guard::RiskAtZeroInsulin { .. })
    }

    /// True for the clinical rules of `spec/clinical-safety.md` (S1-S5): what a nurse must
    /// see before the model's rate.
    pub fn clinical(&self) -> bool {
        matches!(
            self,
            Guard::FallingBg { .. }
                | Guard::RecentLow { .. }
                | Guard::NutritionReduced { .. }
                | Guard::ChartSafetyAction { .. }
                | Guard::ConfirmLatestReading { .. }
                | Guard::Hypoglycaemia { .. }
                | Guard::HighNeedFloor { .. }
                | Guard::ImplausibleRecord { .. }
                | Guard::CarbohydrateStopped { .. }
                | Guard::InterruptionRestart { .. }
        )
    }
}

#[cfg(test)]
mod tests {
    use super::Guard;

    /// A chance constraint no rate meets may leave its root unbounded: the guard is kept, its
    /// value is not reported (JSON has no infinity, and the schema a number); a finite one is.
    #[test]
    fn a_guards_value_is_reported_only_when_finite() {
        let at = |u: f64| Guard::RiskAtZeroInsulin { u_max_u_per_h: u, low_mg_dl: 80.0, alpha: 0.05 };
        assert_eq!(at(-16.5).value_u_per_h(), Some(-16.5));
        assert_eq!(at(f64::NEG_INFINITY).value_u_per_h(), None);
        assert_eq!(at(f64::NAN).value_u_per_h(), None);
        assert_eq!(at(f64::NAN).code(), "risk_at_zero_insulin");
    }
}
