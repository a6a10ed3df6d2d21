//! `falling_bg`: a falling BG never gets more insulin. The change is measured over at least
//! 30 min ([`super::Change::up_to_latest`]). When BG
//! fell, the model gives at most the rate in force; when it fell faster than the level's hold
//! threshold ([`super::FallHold`]), it holds the drip for 30 min with the next check within
//! 30 min, as the chart would. A fall of at most 10 mg/dL per hour, inside a reading's error,
//! does not count (`FallHold::counts_from_mg_dl_per_h`; S1 as written counts every fall, and
//! cost 11.0 mg/dL of mean BG under chart A for no fewer lows: README, "Clinical safety").

use super::{Decision, Held};
use crate::control::Guard;

/// The rule's name.
pub const CODE: &str = "falling_bg";

/// The hold after a fast fall, and the longest wait for the next check (h).
pub const FAST_FALL_HOLD_H: f64 = 0.5;

/// At most the rate in force after a fall; a hold after a fast one.
pub fn apply(d: &Decision<'_>, held: &mut Held) {
    let i = d.inputs;
    let Some(change) = i.history.change else { return };
    let per_h = change.per_h();
    let rules = d.envelope.fall_hold;
    if per_h >= 0.0 || -per_h <= rules.counts_from_mg_dl_per_h {
        return;
    }
    let threshold = rules.at(change.to.glucose_mg_dl);
    let fast = -per_h > threshold;
    let limit = match (fast, rules.up_to_chart) {
        (true, _) => 0.0,
        (false, false) => i.previous_rate_u_per_h,
        (false, true) => i.previous_rate_u_per_h.max(i.history.chart.later_rate_u_per_h),
    };
    let guard = Guard::FallingBg {
        fall_mg_dl_per_h: -per_h,
        from_mg_dl: change.from.glucose_mg_dl,
        from_t_h: change.from.t_h,
        to_mg_dl: change.to.glucose_mg_dl,
        hold_above_mg_dl_per_h: fast.then_some(threshold),
        limit_u_per_h: limit,
    };
    held.limit(limit, fast.then_some(FAST_FALL_HOLD_H), i.hold_h, guard);
}

#[cfg(test)]
mod tests {
    use super::super::history::Change;
    use super::super::test_support::{inputs, run};
    use super::*;
    use crate::model::Observation;

    fn falling(from: f64, to: f64, minutes: f64) -> crate::control::ControlInputs {
        let mut i = inputs();
        i.previous_rate_u_per_h = 10.0;
        i.latest_bg_mg_dl = to;
        i.history.change = Some(Change::between(
            Observation { t_h: -minutes / 60.0, glucose_mg_dl: from },
            Observation { t_h: 0.0, glucose_mg_dl: to },
        ));
        i
    }

    #[test]
    fn a_fall_from_190_to_117_in_72_minutes_holds_the_drip_and_checks_in_30_minutes() {
        let held = run(apply, 15.0, &falling(190.0, 117.0, 72.0));
        assert!(held.rate_u_per_h.abs() < 1e-12, "{held:?}");
        assert!((held.check_within_h - 0.5).abs() < 1e-12);
        let Guard::FallingBg { fall_mg_dl_per_h, hold_above_mg_dl_per_h, .. } = held.guards[0] else { panic!() };
        assert!((fall_mg_dl_per_h - 60.833).abs() < 1e-3);
        assert_eq!(hold_above_mg_dl_per_h, Some(25.0));
    }

    #[test]
    fn a_slow_fall_keeps_at_most_the_rate_in_force_and_a_rise_is_left_alone() {
        // 20 mg/dL/h at BG 160: under the 50 of the 140-199 band.
        let slow = run(apply, 12.0, &falling(180.0, 160.0, 60.0));
        assert!((slow.rate_u_per_h - 10.0).abs() < 1e-12);
        assert!(slow.check_within_h.is_infinite());
        let lower = run(apply, 8.0, &falling(180.0, 160.0, 60.0));
        assert!((lower.rate_u_per_h - 8.0).abs() < 1e-12 && lower.guards.is_empty());
        // 6 mg/dL in an hour is inside a reading's error: not a fall.
        let flat = run(apply, 12.0, &falling(156.0, 150.0, 60.0));
        assert!((flat.rate_u_per_h - 12.0).abs() < 1e-12 && flat.guards.is_empty());
        let rising = run(apply, 12.0, &falling(150.0, 180.0, 60.0));
        assert!((rising.rate_u_per_h - 12.0).abs() < 1e-12 && rising.guards.is_empty());
        assert!(run(apply, 12.0, &inputs()).guards.is_empty());
    }

    #[test]
    fn the_hold_thresholds_rise_with_the_level() {
        // 60 mg/dL/h: a hold below 200 mg/dL (threshold 50), not at 200 or above (75).
        assert!(run(apply, 12.0, &falling(230.0, 170.0, 60.0)).rate_u_per_h.abs() < 1e-12);
        assert!((run(apply, 12.0, &falling(290.0, 230.0, 60.0)).rate_u_per_h - 10.0).abs() < 1e-12);
    }
}
