//! The region table of `spec/protocols.md`, used by every report: the target and the mild bands
//! follow the chart's target range, the others are fixed.

use serde::Serialize;

use crate::protocol::TargetRange;

/// A glycaemic region.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Region {
    /// [0, 40) mg/dL.
    SevereHypoglycaemia,
    /// [40, 70).
    ModerateHypoglycaemia,
    /// [70, target low).
    MildHypoglycaemia,
    /// [target low, target high].
    Target,
    /// (target high, 250].
    MildHyperglycaemia,
    /// (250, 400].
    ModerateHyperglycaemia,
    /// Above 400.
    SevereHyperglycaemia,
}

impl Region {
    /// All, from low to high.
    pub const ALL: [Region; 7] = [
        Region::SevereHypoglycaemia,
        Region::ModerateHypoglycaemia,
        Region::MildHypoglycaemia,
        Region::Target,
        Region::MildHyperglycaemia,
        Region::ModerateHyperglycaemia,
        Region::SevereHyperglycaemia,
    ];

    /// The region of `bg_mg_dl` for a chart with target `t`.
    pub fn of(bg_mg_dl: f64, t: TargetRange) -> Region {
        match bg_mg_dl {
            x if x < 40.0 => Region::SevereHypoglycaemia,
            x if x < 70.0 => Region::ModerateHypoglycaemia,
            x if x < t.low => Region::MildHypoglycaemia,
            x if x <= t.high => Region::Target,
            x if x <= 250.0 => Region::MildHyperglycaemia,
            x if x <= 400.0 => Region::ModerateHyperglycaemia,
            _ => Region::SevereHyperglycaemia,
        }
    }

    /// Snake-case name.
    pub fn name(self) -> &'static str {
        match self {
            Region::SevereHypoglycaemia => "severe_hypoglycaemia",
            Region::ModerateHypoglycaemia => "moderate_hypoglycaemia",
            Region::MildHypoglycaemia => "mild_hypoglycaemia",
            Region::Target => "target",
            Region::MildHyperglycaemia => "mild_hyperglycaemia",
            Region::ModerateHyperglycaemia => "moderate_hyperglycaemia",
            Region::SevereHyperglycaemia => "severe_hyperglycaemia",
        }
    }

    /// The lower bound of the region (mg/dL) for target `t`.
    pub fn lower_mg_dl(self, t: TargetRange) -> f64 {
        match self {
            Region::SevereHypoglycaemia => 0.0,
            Region::ModerateHypoglycaemia => 40.0,
            Region::MildHypoglycaemia => 70.0,
            Region::Target => t.low,
            Region::MildHyperglycaemia => t.high,
            Region::ModerateHyperglycaemia => 250.0,
            Region::SevereHyperglycaemia => 400.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_region_table_of_both_protocols() {
        let a = TargetRange { low: 120.0, high: 150.0 };
        let b = TargetRange { low: 140.0, high: 180.0 };
        let cases = [
            (39.9, Region::SevereHypoglycaemia, Region::SevereHypoglycaemia),
            (40.0, Region::ModerateHypoglycaemia, Region::ModerateHypoglycaemia),
            (70.0, Region::MildHypoglycaemia, Region::MildHypoglycaemia),
            (120.0, Region::Target, Region::MildHypoglycaemia),
            (150.0, Region::Target, Region::Target),
            (150.1, Region::MildHyperglycaemia, Region::Target),
            (180.0, Region::MildHyperglycaemia, Region::Target),
            (250.0, Region::MildHyperglycaemia, Region::MildHyperglycaemia),
            (250.1, Region::ModerateHyperglycaemia, Region::ModerateHyperglycaemia),
            (400.0, Region::ModerateHyperglycaemia, Region::ModerateHyperglycaemia),
            (400.1, Region::SevereHyperglycaemia, Region::SevereHyperglycaemia),
        ];
        for (bg, ra, rb) in cases {
            assert_eq!(Region::of(bg, a), ra, "A at {bg}");
            assert_eq!(Region::of(bg, b), rb, "B at {bg}");
        }
    }
}
