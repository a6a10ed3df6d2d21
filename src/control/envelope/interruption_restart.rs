//! `interruption_restart`: a drip that was off with no low (a line or pump problem, a
//! procedure) is not a low. The chart resumes the rate before the stop and applies its rules
//! for the current BG from there; the model restarts at most at the rate before the stop plus
//! one of the chart's steps (`docs/design/clinical-rules.md`, "An interruption is not a low").

use super::{Decision, Held};
use crate::control::Guard;

/// The rule's name.
pub const CODE: &str = "interruption_restart";

/// At most the rate before the stop and one step.
pub fn apply(d: &Decision<'_>, held: &mut Held) {
    let i = d.inputs;
    let Some(interruption) = i.history.chart.interruption else { return };
    let limit = i.history.chart.restart_limit_u_per_h;
    held.limit_and_say(limit, None, Guard::InterruptionRestart { interruption, limit_u_per_h: limit });
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{inputs, run};
    use super::*;
    use crate::protocol::Interruption;

    #[test]
    fn after_an_interruption_the_model_restarts_at_most_one_step_above_the_last_rate() {
        let mut i = inputs();
        i.previous_rate_u_per_h = 0.0;
        i.history.chart.interruption = Some(Interruption { stopped_t_h: -2.0, last_rate_u_per_h: 6.0 });
        i.history.chart.restart_limit_u_per_h = 7.0;
        let held = run(apply, 11.0, &i);
        assert!((held.rate_u_per_h - 7.0).abs() < 1e-12);
        assert_eq!(held.guards[0].code(), CODE);
        assert!(run(apply, 11.0, &inputs()).guards.is_empty());
    }
}
