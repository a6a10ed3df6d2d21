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

    /// A chart rule's text in this unit: each BG and each change of BG it names is given in
    /// mmol/L with its mg/dL beside for a window sent in mmol/L (S20); doses, minutes and
    /// shares are left as they are. A formula of BG in the text keeps its mg/dL constants and
    /// is said to take BG in mg/dL.
    pub fn rule(&self, text: &str) -> String {
        match self.unit {
            GlucoseUnit::MgDl => text.to_string(),
            GlucoseUnit::MmolL => rule_in_mmol_l(text),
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

/// What a number in a chart's rule text stands for.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Figure {
    Glucose,
    Change,
    Other,
}

/// [`Wording::rule`] for mmol/L. The charts' texts are written in mg/dL by people; a number is a
/// BG unless a unit or word that is not a BG's follows it (`%`, `U`, `min`, `h`, `g`, `mL`, `x`),
/// it has a decimal point, it is part of a name (`D50`) or of a formula (`BG/100`, `BG - 60`).
/// A signed number, or one followed by `mg/dL/h`, is a change of BG per hour.
fn rule_in_mmol_l(text: &str) -> String {
    let b = text.as_bytes();
    let mut out = String::with_capacity(text.len() * 2);
    let mut formula = false;
    let mut i = 0;
    while i < b.len() {
        let signed = (b[i] == b'+' || b[i] == b'-')
            && b.get(i + 1).is_some_and(u8::is_ascii_digit)
            && (i == 0 || b[i - 1] == b' ' || b[i - 1] == b'(');
        if !(b[i].is_ascii_digit() || signed) || (i > 0 && b[i - 1].is_ascii_alphanumeric()) {
            // Copy a whole character (the text may hold any UTF-8), or a name with digits.
            let end = next_boundary(text, i, b[i].is_ascii_digit() && i > 0 && b[i - 1].is_ascii_alphanumeric());
            out.push_str(&text[i..end]);
            i = end;
            continue;
        }
        let first = number_at(b, i);
        let mut end = first;
        let mut second = None;
        if b.get(end) == Some(&b'-') && b.get(end + 1).is_some_and(u8::is_ascii_digit) {
            let e2 = number_at(b, end + 1);
            second = Some((end + 1, e2));
            end = e2;
        }
        let rest = &text[end..];
        let after = rest.trim_start();
        let before = text[..i].trim_end();
        let decimal = text[i..end].contains('.');
        let (figure, unit_len) = if let Some(r) = after.strip_prefix("mg/dL/h") {
            (Figure::Change, rest.len() - r.len())
        } else if let Some(r) = after.strip_prefix("mg/dL") {
            (Figure::Glucose, rest.len() - r.len())
        } else if before.ends_with("BG/") || before.ends_with("BG -") || before.ends_with("BG +") {
            formula = true;
            (Figure::Other, 0)
        } else if decimal
            || before.ends_with('x')
            || ["%", "U", "min", "h", "g", "mL", "x", "step"].iter().any(|w| starts_word(after, w))
        {
            (Figure::Other, 0)
        } else if signed {
            (Figure::Change, 0)
        } else {
            (Figure::Glucose, 0)
        };
        let mg = &text[i..end];
        let mmol = |s: usize, e: usize| {
            let x: f64 = text[s..e].parse().unwrap_or(0.0);
            let v = mg_dl_to_mmol_l(x);
            if text[s..].starts_with('+') { format!("+{v:.1}") } else { format!("{v:.1}") }
        };
        let numbers = match second {
            Some((s2, e2)) => format!("{}-{}", mmol(i, first), mmol(s2, e2)),
            None => mmol(i, first),
        };
        match figure {
            Figure::Glucose => out.push_str(&format!("{numbers} mmol/L ({mg} mg/dL)")),
            Figure::Change => out.push_str(&format!("{numbers} mmol/L/h ({mg} mg/dL/h)")),
            Figure::Other => out.push_str(mg),
        }
        i = end + if figure == Figure::Other { 0 } else { unit_len };
    }
    if formula {
        out.push_str(" (the formula takes BG in mg/dL)");
    }
    out
}

/// The end of the number (digits, at most one decimal point, a leading sign) starting at `i`.
fn number_at(b: &[u8], i: usize) -> usize {
    let mut j = i + usize::from(b[i] == b'+' || b[i] == b'-');
    while j < b.len() && (b[j].is_ascii_digit() || (b[j] == b'.' && b.get(j + 1).is_some_and(u8::is_ascii_digit))) {
        j += 1;
    }
    j
}

/// The end of the run to copy from `i`: one character, or the digits of a name (`D50`).
fn next_boundary(text: &str, i: usize, name: bool) -> usize {
    if name {
        let b = text.as_bytes();
        let mut j = i;
        while j < b.len() && (b[j].is_ascii_alphanumeric() || b[j] == b'.') {
            j += 1;
        }
        return j;
    }
    i + text[i..].chars().next().map_or(1, char::len_utf8)
}

/// True when `s` starts with the word `w` (not a longer word: `h` is not `hold`).
fn starts_word(s: &str, w: &str) -> bool {
    s.strip_prefix(w).is_some_and(|r| r.chars().next().is_none_or(|c| !c.is_alphanumeric()))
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

    fn mmol(text: &str) -> String {
        let zone = WardZone::named("Europe/Berlin").unwrap();
        Wording::new(&zone, datetime!(2026-03-02 14:00 UTC), GlucoseUnit::MmolL).rule(text)
    }

    #[test]
    fn a_rule_reads_in_mmol_per_l_with_its_doses_minutes_and_shares_untouched() {
        assert_eq!(
            mmol("BG 101-140, previous 141-300: decrease by 50% or 2 U/h, whichever is larger"),
            "BG 5.6-7.8 mmol/L (101-140 mg/dL), previous 7.8-16.7 mmol/L (141-300 mg/dL): decrease by 50% or 2 U/h, whichever is larger"
        );
        assert_eq!(
            mmol("BG 70 or below: hold the infusion and give D50; recheck in 15 min"),
            "BG 3.9 mmol/L (70 mg/dL) or below: hold the infusion and give D50; recheck in 15 min"
        );
        assert_eq!(
            mmol("BG 120-150, changing between -20 and +40 mg/dL/h: no change"),
            "BG 6.7-8.3 mmol/L (120-150 mg/dL), changing between -1.1 mmol/L/h (-20 mg/dL/h) and +2.2 mmol/L/h (+40 mg/dL/h): no change"
        );
        assert_eq!(
            mmol("BG 151-199, falling 40-60 mg/dL/h: decrease by one step"),
            "BG 8.4-11.0 mmol/L (151-199 mg/dL), falling 2.2-3.3 mmol/L/h (40-60 mg/dL/h): decrease by one step"
        );
        assert_eq!(
            mmol("In a hold, BG 140 or above: hold 30 min more, then restart at 75% of the last rate"),
            "In a hold, BG 7.8 mmol/L (140 mg/dL) or above: hold 30 min more, then restart at 75% of the last rate"
        );
    }

    #[test]
    fn a_formula_of_bg_keeps_its_constants_and_says_it_takes_mg_per_dl() {
        assert_eq!(
            mmol("BG above 180, not on insulin: start at (BG - 60) x 0.02 U/h"),
            "BG above 10.0 mmol/L (180 mg/dL), not on insulin: start at (BG - 60) x 0.02 U/h (the formula takes BG in mg/dL)"
        );
        assert_eq!(
            mmol("BG 180 or above, not on insulin: start, bolus and rate both BG/100 U"),
            "BG 10.0 mmol/L (180 mg/dL) or above, not on insulin: start, bolus and rate both BG/100 U (the formula takes BG in mg/dL)"
        );
    }

    #[test]
    fn a_rule_in_mg_per_dl_and_text_without_numbers_are_left_as_written() {
        let zone = WardZone::named("Europe/Berlin").unwrap();
        let mg = Wording::new(&zone, datetime!(2026-03-02 14:00 UTC), GlucoseUnit::MgDl);
        let t = "BG 101-140, previous below 100: decrease by 1 U/h";
        assert_eq!(mg.rule(t), t);
        assert_eq!(mmol("Keep the infusion stopped – ünïcode"), "Keep the infusion stopped – ünïcode");
    }
}
