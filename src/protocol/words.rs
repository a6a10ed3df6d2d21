//! The chart's advice in the words a nurse acts on (`spec/clinical-safety.md` S4): what to do
//! with the drip, the bolus and the dextrose, when to recheck, and whether to call the
//! physician, each with its numbers. The card, the page and the JSON's `protocol.action` carry
//! this one text.

use super::chart::InfusionState;
use super::engine::{ChartAdvice, Hold};
use crate::wording::{minutes_text, number_text};

/// mL of D50 per gram of dextrose (50 g per 100 mL).
pub const D50_ML_PER_G: f64 = 2.0;

/// A rate as a nurse reads it: `2.5 U/h`.
fn rate(u: f64) -> String {
    format!("{u:.1} U/h")
}

impl ChartAdvice {
    /// True when the chart stops the drip or holds it now (a drip already stopped that the
    /// chart keeps stopped is not a new action).
    pub fn stops_insulin(&self) -> bool {
        self.hold.is_some() || (self.rate_u_per_h <= 0.0 && self.rate_in_force_u_per_h > 0.0)
    }

    /// The chart's whole action as sentences: "Stop the insulin. Give 12.5 g D50 (25 mL) now.
    /// Recheck BG in 15 min."
    pub fn action_text(&self) -> String {
        let mut out: Vec<String> = Vec::new();
        if let Some(age_h) = self.stale_reading_h {
            out.push(format!("Measure BG now: the last reading is {} old.", minutes_text(age_h * 60.0)));
        }
        let now = self.rate_in_force_u_per_h;
        let above_cap = self.call_physician && self.highest_rate_u_per_h() > super::SERVICE_CAP_U_PER_H + 1e-9;
        if above_cap {
            // The physician's word comes before a rate above the service's cap.
            out.push(format!("Call the physician before going above {:.0} U/h.", super::SERVICE_CAP_U_PER_H));
        }
        let drip = match self.hold {
            Some(Hold::Stopped) if now > 0.0 => "Stop the insulin.".to_string(),
            Some(Hold::Stopped) => "Keep the insulin stopped.".to_string(),
            Some(Hold::Timed { minutes, then_rate_u_per_h }) => format!(
                "{} the insulin for {}, then restart it at {}.",
                if now > 0.0 { "Stop" } else { "Hold" },
                minutes_text(minutes),
                rate(then_rate_u_per_h)
            ),
            None if self.rate_u_per_h <= 0.0 && now > 0.0 => "Stop the insulin.".to_string(),
            None if self.rate_u_per_h <= 0.0 && self.state == InfusionState::InHold => {
                "Keep the insulin stopped.".to_string()
            }
            None if self.rate_u_per_h <= 0.0 => "No insulin.".to_string(),
            None if above_cap => format!("The chart asks {} (from {}).", rate(self.rate_u_per_h), rate(now)),
            None if now <= 0.0 && self.interruption.is_some() => {
                format!("Restart the insulin at {}.", rate(self.rate_u_per_h))
            }
            None if now <= 0.0 => format!("Start the insulin at {}.", rate(self.rate_u_per_h)),
            None if (self.rate_u_per_h - now).abs() < 1e-9 => format!("Keep the insulin at {}.", rate(now)),
            None => format!("Set the insulin to {} (from {}).", rate(self.rate_u_per_h), rate(now)),
        };
        out.push(drip);
        if let Some(b) = self.bolus_u {
            out.push(format!("Give an IV insulin bolus of {b:.1} U."));
        }
        if let Some(g) = self.dextrose_g {
            out.push(format!("Give {} g D50 ({:.0} mL) now.", number_text(g), g * D50_ML_PER_G));
        }
        if self.stale_reading_h.is_none() {
            out.push(format!("Recheck BG in {}.", minutes_text(self.next_check_after_h * 60.0)));
        }
        if self.call_physician && !above_cap {
            out.push("Call the physician.".into());
        }
        out.join(" ")
    }

    /// The highest rate the advice sets: its rate, or a timed hold's restart (U/h).
    pub fn highest_rate_u_per_h(&self) -> f64 {
        match self.hold {
            Some(Hold::Timed { then_rate_u_per_h, .. }) => then_rate_u_per_h.max(self.rate_u_per_h),
            _ => self.rate_u_per_h,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn advice(rate: f64, now: f64, hold: Option<Hold>, dextrose: Option<f64>, minutes: f64) -> ChartAdvice {
        ChartAdvice {
            rate_u_per_h: rate,
            bolus_u: None,
            hold,
            dextrose_g: dextrose,
            next_check_after_h: minutes / 60.0,
            rule: String::new(),
            call_physician: false,
            change_mg_dl_per_h: 0.0,
            rate_in_force_u_per_h: now,
            state: if now > 0.0 { InfusionState::Running } else { InfusionState::InHold },
            interruption: None,
            stale_reading_h: None,
        }
    }

    #[test]
    fn a_low_reads_as_stop_dextrose_and_a_recheck() {
        let a = advice(0.0, 5.0, Some(Hold::Stopped), Some(12.5), 15.0);
        assert_eq!(a.action_text(), "Stop the insulin. Give 12.5 g D50 (25 mL) now. Recheck BG in 15 min.");
        assert!(a.stops_insulin());
    }

    #[test]
    fn a_timed_hold_names_its_length_and_restart() {
        let a = advice(0.0, 10.0, Some(Hold::Timed { minutes: 30.0, then_rate_u_per_h: 6.0 }), None, 60.0);
        assert_eq!(a.action_text(), "Stop the insulin for 30 min, then restart it at 6.0 U/h. Recheck BG in 1 h.");
    }

    #[test]
    fn a_change_names_both_rates_and_a_physician_call_is_said() {
        let mut a = advice(22.0, 20.0, None, None, 60.0);
        a.call_physician = true;
        assert_eq!(
            a.action_text(),
            "Set the insulin to 22.0 U/h (from 20.0 U/h). Recheck BG in 1 h. Call the physician."
        );
        // Above the service's cap the physician's word comes first.
        let mut over = advice(30.0, 20.0, None, None, 60.0);
        over.call_physician = true;
        assert_eq!(
            over.action_text(),
            "Call the physician before going above 25 U/h. The chart asks 30.0 U/h (from 20.0 U/h). Recheck BG in 1 h."
        );
        assert!(!a.stops_insulin());
        let keep = advice(3.0, 3.0, None, None, 120.0);
        assert_eq!(keep.action_text(), "Keep the insulin at 3.0 U/h. Recheck BG in 2 h.");
    }

    #[test]
    fn a_stale_reading_is_measured_first_and_an_interruption_restarts() {
        let mut stale = advice(3.0, 3.0, None, None, 0.0);
        stale.stale_reading_h = Some(5.0);
        assert_eq!(stale.action_text(), "Measure BG now: the last reading is 5 h old. Keep the insulin at 3.0 U/h.");
        let mut resumed = advice(7.0, 0.0, None, None, 60.0);
        resumed.interruption = Some(super::super::Interruption { stopped_t_h: -2.0, last_rate_u_per_h: 6.0 });
        assert_eq!(resumed.action_text(), "Restart the insulin at 7.0 U/h. Recheck BG in 1 h.");
    }
}
