//! `high_need_floor`: a need for insulin that rose is followed. With BG at or above 250 mg/dL
//! at the last two checks and not falling, the chart's rate is the model's floor (at most the
//! cap): no bound of the model's whose premise the readings contradict (the equilibrium cap
//! rests on the fitted basal glucose, which a rise over the last hours has made stale) keeps
//! the model below the chart. The rules after this one (a recent low, a nutrition cut, a
//! reading to confirm) may still lower it: when in doubt, less insulin
//! (`docs/design/clinical-rules.md`, "A need that rose").

use super::{Decision, Held};
use crate::control::Guard;

/// The rule's name.
pub const CODE: &str = "high_need_floor";

/// At least the chart's rate while BG stays high.
pub fn apply(d: &Decision<'_>, held: &mut Held) {
    let i = d.inputs;
    let Some(high) = i.history.high_need else { return };
    let floor = i.history.chart.rate_u_per_h.min(d.envelope.max_rate_u_per_h);
    if held.rate_u_per_h < floor - 1e-9 {
        held.guards.push(Guard::HighNeedFloor {
            latest_mg_dl: high.latest_mg_dl,
            model_u_per_h: held.rate_u_per_h,
            chart_u_per_h: floor,
        });
        held.rate_u_per_h = floor;
    }
}

#[cfg(test)]
mod tests {
    use super::super::history::HighNeed;
    use super::super::test_support::{inputs, run};
    use super::*;

    #[test]
    fn a_high_bg_not_falling_lifts_the_model_to_the_charts_rate_and_no_higher_than_the_cap() {
        let mut i = inputs();
        i.history.high_need = Some(HighNeed { latest_mg_dl: 320.0, persistent_since_t_h: None, rate_u_per_h: 6.0 });
        i.history.chart.rate_u_per_h = 8.0;
        let held = run(apply, 6.9, &i);
        assert!((held.rate_u_per_h - 8.0).abs() < 1e-12, "{held:?}");
        assert_eq!(held.guards[0].code(), CODE);
        // Above the chart, the model's own rate stands.
        let above = run(apply, 12.0, &i);
        assert!((above.rate_u_per_h - 12.0).abs() < 1e-12 && above.guards.is_empty());
        // A chart above the cap lifts the model to the cap only.
        i.history.chart.rate_u_per_h = 30.0;
        assert!((run(apply, 10.0, &i).rate_u_per_h - 25.0).abs() < 1e-12);
        // Without a high need, nothing.
        assert!(run(apply, 1.0, &inputs()).guards.is_empty());
    }
}
