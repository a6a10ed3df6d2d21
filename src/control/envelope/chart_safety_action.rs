//! `chart_safety_action` (`spec/clinical-safety.md` S4): the chart's safety actions are a
//! floor. When the chart stops or holds the drip, gives dextrose or calls the physician, the
//! model gives at most the chart's rate while it does; during a timed hold the next check comes
//! by the hold's end.

use super::{Decision, Held};
use crate::control::Guard;
use crate::control::guard::ChartSafety;

/// The rule's name.
pub const CODE: &str = "chart_safety_action";

/// At most the chart's rate while the chart acts for safety.
pub fn apply(d: &Decision<'_>, held: &mut Held) {
    let i = d.inputs;
    let chart = i.history.chart;
    let Some(action) = chart.safety else { return };
    let check = match action {
        ChartSafety::Holds { minutes } => Some(f64::from(minutes) / 60.0),
        _ => None,
    };
    let guard = Guard::ChartSafetyAction { action, chart_rate_u_per_h: chart.rate_u_per_h };
    held.limit(chart.rate_u_per_h, check, i.hold_h, guard);
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{inputs, run};
    use super::*;

    #[test]
    fn a_chart_that_stops_or_holds_leaves_the_model_nothing_and_a_physician_call_its_rate() {
        let mut i = inputs();
        i.history.chart.safety = Some(ChartSafety::Stops);
        assert!(run(apply, 3.0, &i).rate_u_per_h.abs() < 1e-12);
        i.history.chart.safety = Some(ChartSafety::Holds { minutes: 30 });
        let hold = run(apply, 3.0, &i);
        assert!(hold.rate_u_per_h.abs() < 1e-12 && (hold.check_within_h - 0.5).abs() < 1e-12);
        i.history.chart = crate::control::envelope::ChartFacts {
            rate_u_per_h: 22.0,
            later_rate_u_per_h: 22.0,
            safety: Some(ChartSafety::CallsPhysician),
            hypoglycaemia_mg_dl: 70.0,
            ..Default::default()
        };
        assert!((run(apply, 25.0, &i).rate_u_per_h - 22.0).abs() < 1e-12);
        assert!(run(apply, 20.0, &i).guards.is_empty());
        assert!(run(apply, 3.0, &inputs()).guards.is_empty());
    }
}
