//! `implausible_record`: a record that cannot be right (a drip charted at 40 U/h among hours of
//! 4 U/h, a feed above 250 mL/h, dextrose above 50 g/h) was left out of the inputs by the
//! window and is questioned on the card first. Until it is checked the model gives at most the
//! highest plausible insulin rate in the window, and no more than the rate in force for a
//! nutrition or dextrose record in doubt (`docs/design/clinical-rules.md`, "A record that
//! cannot be right").

use super::{Decision, Held};
use crate::control::Guard;
use crate::window::RecordKind;

/// The rule's name.
pub const CODE: &str = "implausible_record";

/// At most the highest plausible rate while a record is in doubt.
pub fn apply(d: &Decision<'_>, held: &mut Held) {
    let i = d.inputs;
    let Some(record) = i.history.implausible else { return };
    let limit = match record.kind {
        RecordKind::InsulinRate => record.highest_plausible_u_per_h,
        RecordKind::NutritionRate | RecordKind::DextroseRate => i.previous_rate_u_per_h,
    };
    held.limit_and_say(limit, None, Guard::ImplausibleRecord { record, limit_u_per_h: limit });
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{inputs, run};
    use super::*;
    use crate::window::ImplausibleRecord;

    #[test]
    fn a_slipped_rate_keeps_the_model_at_the_highest_plausible_one_and_is_always_said() {
        let mut i = inputs();
        i.history.implausible = Some(ImplausibleRecord {
            kind: RecordKind::InsulinRate,
            value: 40.0,
            t_h: -1.0,
            highest_plausible_u_per_h: 4.0,
        });
        let held = run(apply, 9.0, &i);
        assert!((held.rate_u_per_h - 4.0).abs() < 1e-12);
        let lower = run(apply, 3.0, &i);
        assert!((lower.rate_u_per_h - 3.0).abs() < 1e-12);
        assert_eq!(lower.guards[0].code(), CODE, "said even when it did not lower the rate");
        assert!(run(apply, 9.0, &inputs()).guards.is_empty());
    }
}
