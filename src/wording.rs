//! How a person reads a number the engine worked out (`spec/clinical-safety.md` S9): a BG in
//! the unit the window was sent in, with mg/dL beside when that was mmol/L; a time on the
//! ward's clock; a span in minutes. Guards and warnings are worded through one [`Wording`], so
//! the card, the page and the JSON's messages say the same thing.
//!
//! Formatting only: the zone and the decision time are given, never read from a clock.

use time::{Duration, OffsetDateTime};

use crate::local_time::WardZone;
use crate::units::{GlucoseUnit, mg_dl_to_mmol_l};

/// The zone, decision time and unit that words are made for.
#[derive(Debug, Clone, Copy)]
pub struct Wording<'a> {
    zone: &'a WardZone,
    decision_time: OffsetDateTime,
    unit: GlucoseUnit,
}

impl<'a> Wording<'a> {
    /// Words for a decision at `decision_time`, on `zone`'s clock, in `unit`.
    pub fn new(zone: &'a WardZone, decision_time: OffsetDateTime, unit: GlucoseUnit) -> Self {
        Wording { zone, decision_time, unit }
    }

    /// The unit BG is shown in.
    pub fn unit(&self) -> GlucoseUnit {
        self.unit
    }

    /// The zone.
    pub fn zone(&self) -> &WardZone {
        self.zone
    }

    /// A BG value: `130 mg/dL`, or `7.2 mmol/L (130 mg/dL)` for a window sent in mmol/L.
    pub fn bg(&self, mg_dl: f64) -> String {
        match self.unit {
            GlucoseUnit::MgDl => format!("{mg_dl:.0} mg/dL"),
            GlucoseUnit::MmolL => format!("{:.1} mmol/L ({mg_dl:.0} mg/dL)", mg_dl_to_mmol_l(mg_dl)),
        }
    }

    /// A BG value without mg/dL beside (in a range or a table cell): `130` or `7.2`.
    pub fn bg_number(&self, mg_dl: f64) -> String {
        match self.unit {
            GlucoseUnit::MgDl => format!("{mg_dl:.0}"),
            GlucoseUnit::MmolL => format!("{:.1}", mg_dl_to_mmol_l(mg_dl)),
        }
    }

    /// A change of BG per hour: `73 mg/dL per hour` (or in mmol/L with mg/dL beside).
    pub fn bg_per_h(&self, mg_dl_per_h: f64) -> String {
        match self.unit {
            GlucoseUnit::MgDl => format!("{:.0} mg/dL per hour", mg_dl_per_h.abs()),
            GlucoseUnit::MmolL => {
                format!("{:.1} mmol/L ({:.0} mg/dL) per hour", mg_dl_to_mmol_l(mg_dl_per_h.abs()), mg_dl_per_h.abs())
            }
        }
    }

    /// The absolute time `t_h` hours after the decision.
    pub fn at(&self, t_h: f64) -> OffsetDateTime {
        self.decision_time + Duration::seconds_f64((t_h * 3600.0).round())
    }

    /// `13:50 CET`: the ward's clock `t_h` hours after the decision (negative: before it).
    pub fn clock(&self, t_h: f64) -> String {
        self.zone.clock(self.at(t_h))
    }

    /// `35 min`, `2 h 10 min`: a span of hours.
    pub fn span(&self, hours: f64) -> String {
        minutes_text(hours.abs() * 60.0)
    }
}

/// A value without a needless `.0`: `12.5`, `25`, `40`.
pub fn number_text(x: f64) -> String {
    if (x - x.round()).abs() < 1e-9 { format!("{x:.0}") } else { format!("{x:.1}") }
}

/// Minutes as a nurse reads them: `15 min`, `2 h`, `1 h 30 min`.
pub fn minutes_text(minutes: f64) -> String {
    let m = minutes.round() as i64;
    match (m / 60, m % 60) {
        (0, r) => format!("{r} min"),
        (h, 0) => format!("{h} h"),
        (h, r) => format!("{h} h {r} min"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use time::macros::datetime;

    #[test]
    fn a_window_sent_in_mmol_per_l_is_read_in_mmol_per_l_with_mg_per_dl_beside() {
        let zone = WardZone::named("Europe/Berlin").unwrap();
        let w = Wording::new(&zone, datetime!(2026-03-02 14:00 UTC), GlucoseUnit::MmolL);
        assert_eq!(w.bg(130.0), "7.2 mmol/L (130 mg/dL)");
        assert_eq!(w.clock(-0.5), "14:30 CET");
        let mg = Wording::new(&zone, datetime!(2026-03-02 14:00 UTC), GlucoseUnit::MgDl);
        assert_eq!(mg.bg(55.0), "55 mg/dL");
        assert_eq!(mg.bg_per_h(-73.2), "73 mg/dL per hour");
        assert_eq!(mg.span(-1.25), "1 h 15 min");
        assert_eq!(number_text(12.5), "12.5");
        assert_eq!(number_text(40.0), "40");
    }
}
