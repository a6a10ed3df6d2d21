//! `carbohydrate_stopped`: a tube feed, parenteral nutrition or a dextrose infusion that gave
//! 5 g/h of carbohydrate or more stopped in the last 2 h (or is planned to within the hour):
//! the model gives at most half the rate in force, or at most the rate in force when BG is at
//! or above 200 mg/dL and rising, and BG is checked within 1 h. The charts have no rule for a
//! stop; the card says so (`docs/design/clinical-rules.md`, "Carbohydrate that stopped").

use super::{Decision, Held};
use crate::control::Guard;

/// The rule's name.
pub const CODE: &str = "carbohydrate_stopped";

/// BG at or above this (mg/dL) and rising keeps the rate in force rather than halving it.
pub const HIGH_AND_RISING_MG_DL: f64 = 200.0;
/// The next check comes within this (h).
pub const CHECK_H: f64 = 1.0;

/// Half the rate in force after a stop, or the rate in force when BG is high and rising.
pub fn apply(d: &Decision<'_>, held: &mut Held) {
    let i = d.inputs;
    let Some(stop) = i.history.carbohydrate_stop else { return };
    let rising = i.history.change.is_some_and(|c| c.per_h() > 0.0);
    let halved = !(i.latest_bg_mg_dl >= HIGH_AND_RISING_MG_DL && rising);
    let increment = d.envelope.pump_increment_u_per_h;
    let limit = if halved {
        // Rounded down to the pump's increment: half means at most half.
        ((0.5 * i.previous_rate_u_per_h) / increment + 1e-9).floor() * increment
    } else {
        i.previous_rate_u_per_h
    };
    let guard = Guard::CarbohydrateStopped {
        t_h: stop.t_h,
        route: stop.route,
        planned: stop.planned,
        halved,
        limit_u_per_h: limit,
    };
    held.limit_and_say(limit, Some(CHECK_H), guard);
}

#[cfg(test)]
mod tests {
    use super::super::history::{CarbohydrateStop, Change};
    use super::super::test_support::{inputs, run};
    use super::*;
    use crate::model::Observation;

    fn stopped() -> crate::control::ControlInputs {
        let mut i = inputs();
        i.previous_rate_u_per_h = 6.0;
        i.history.carbohydrate_stop =
            Some(CarbohydrateStop { t_h: -70.0 / 60.0, route: None, planned: false, before_g_per_h: 8.4 });
        i
    }

    #[test]
    fn a_stopped_feed_halves_the_rate_and_checks_within_the_hour() {
        let held = run(apply, 6.0, &stopped());
        assert!((held.rate_u_per_h - 3.0).abs() < 1e-12, "{held:?}");
        assert!((held.check_within_h - 1.0).abs() < 1e-12);
        assert_eq!(held.guards[0].code(), CODE);
        // Half of 5.5 is 2.75: at most 2.7 on a 0.1 U/h pump.
        let mut odd = stopped();
        odd.previous_rate_u_per_h = 5.5;
        assert!((run(apply, 6.0, &odd).rate_u_per_h - 2.7).abs() < 1e-9);
    }

    #[test]
    fn bg_above_200_and_rising_keeps_the_rate_in_force() {
        let mut i = stopped();
        i.latest_bg_mg_dl = 220.0;
        i.history.change = Some(Change::between(
            Observation { t_h: -1.0, glucose_mg_dl: 200.0 },
            Observation { t_h: 0.0, glucose_mg_dl: 220.0 },
        ));
        let held = run(apply, 8.0, &i);
        assert!((held.rate_u_per_h - 6.0).abs() < 1e-12);
        assert!(run(apply, 8.0, &inputs()).guards.is_empty());
    }
}
