//! Units, conversions, the plausible glucose range and the documented input defaults.
//!
//! Every default the engine may apply to a patient window lives here, so that a reviewer finds
//! them in one place and every response can say which of them it used.

use time::OffsetDateTime;
use time::format_description::well_known::Rfc3339;

/// A target range of glucose (mg/dL): a chart's, or a window's override of it. It lives here,
/// below both, so that the window and the charts share it without importing each other.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct TargetRange {
    /// Lower end (mg/dL).
    pub low: f64,
    /// Upper end (mg/dL).
    pub high: f64,
}

/// A glucose unit as sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum GlucoseUnit {
    /// mg/dL (the JSON contract's unit).
    #[default]
    #[serde(rename = "mg/dL")]
    MgDl,
    /// mmol/L.
    #[serde(rename = "mmol/L")]
    MmolL,
}

impl GlucoseUnit {
    /// The unit's symbol.
    pub fn symbol(self) -> &'static str {
        match self {
            GlucoseUnit::MgDl => "mg/dL",
            GlucoseUnit::MmolL => "mmol/L",
        }
    }
}
/// mg/dL per mmol/L for glucose (molar mass of glucose 180.16 g/mol).
pub const MG_DL_PER_MMOL_L: f64 = 18.016;
/// The service's cap on an advised insulin rate (U/h): the paper's 25.
pub const MAX_RATE_U_PER_H: f64 = 25.0;

/// The BG range (mg/dL) the service accepts, the charts cover and the trial's meter reads;
/// outside it a meter shows "LO" or "HI".
pub const GLUCOSE_RANGE_MG_DL: (f64, f64) = (10.0, 1500.0);

/// `t` as RFC 3339 text. Formatting fails only for years outside 0-9999, which no validated
/// time has; such a time is written as the empty string.
pub fn rfc3339(t: OffsetDateTime) -> String {
    t.format(&Rfc3339).unwrap_or_default()
}

/// Body weight assumed when the caller does not send `weight_kg`.
///
/// A choice of ours (the spec's default): 70 kg, a standard adult. Reported as
/// `defaults_applied` whenever it is used.
pub const DEFAULT_WEIGHT_KG: f64 = 70.0;

/// Carbohydrate content assumed for a feed record without `carbs_g_per_l`: a standard
/// 1 kcal/mL enteral formula. Reported as `defaults_applied` whenever it is used.
pub const DEFAULT_CARBS_G_PER_L: f64 = 140.0;

/// Glucose distribution volume per kg of body weight used by the MSG model's nutrition term.
pub const GLUCOSE_VOLUME_DL_PER_KG: f64 = 1.6;

/// Converts a glucose value in mmol/L to mg/dL.
pub fn mmol_l_to_mg_dl(mmol_l: f64) -> f64 {
    mmol_l * MG_DL_PER_MMOL_L
}

/// Converts a glucose value in mg/dL to mmol/L.
pub fn mg_dl_to_mmol_l(mg_dl: f64) -> f64 {
    mg_dl / MG_DL_PER_MMOL_L
}

/// Glucose distribution volume (dL) of a patient of the given weight.
pub fn glucose_volume_dl(weight_kg: f64) -> f64 {
    GLUCOSE_VOLUME_DL_PER_KG * weight_kg
}

/// Glucose appearance (mg/dL/h) of an enteral feed, the MSG model's `m`:
///
/// `m = 1000 * (feed_ml_per_h * carbs_g_per_l / 1000) / V_G_dL`
pub fn nutrition_mg_dl_per_h(feed_ml_per_h: f64, carbs_g_per_l: f64, weight_kg: f64) -> f64 {
    let carbs_g_per_h = feed_ml_per_h * carbs_g_per_l / 1000.0;
    1000.0 * carbs_g_per_h / glucose_volume_dl(weight_kg)
}

/// Rise in glucose (mg/dL) from a dextrose bolus of `grams` distributed in the glucose volume.
pub fn dextrose_rise_mg_dl(grams: f64, weight_kg: f64) -> f64 {
    1000.0 * grams / glucose_volume_dl(weight_kg)
}

/// A dextrose bolus given now is taken to raise BG by at most this much per gram (mg/dL/g) in a
/// forecast and the risk figures: 25 g of D50 by at most 100 mg/dL, 12.5 g by 50. Spread in the
/// model's glucose volume at once, 25 g would read as a rise of 160-250 mg/dL for 60-100 kg,
/// beyond what the dose does (`docs/design/clinical-rules.md`, "No insulin talk after a low").
pub const DEXTROSE_BOLUS_RISE_AT_MOST_MG_DL_PER_G: f64 = 4.0;

/// The rise (mg/dL) a forecast takes from a dextrose bolus of `grams` given at the decision:
/// [`dextrose_rise_mg_dl`], at most [`DEXTROSE_BOLUS_RISE_AT_MOST_MG_DL_PER_G`] a gram.
pub fn dextrose_bolus_forecast_rise_mg_dl(grams: f64, weight_kg: f64) -> f64 {
    dextrose_rise_mg_dl(grams, weight_kg).min(DEXTROSE_BOLUS_RISE_AT_MOST_MG_DL_PER_G * grams)
}

/// Rounds a rate to the nearest multiple of `increment`, halves rounded up.
///
/// A small tolerance keeps values such as 2.25 (which binary floating point may hold as
/// 2.2499999...) rounding up as a nurse would expect.
pub fn round_to_increment(value: f64, increment: f64) -> f64 {
    let steps = value / increment;
    let rounded = (steps + 0.5 + 1e-9).floor();
    // Re-derive from the integer count to avoid drift such as 0.30000000000000004.
    let out = rounded * increment;
    (out * 1e9).round() / 1e9
}

/// `value` rounded down to a multiple of `increment` (a value within 1e-9 steps of a multiple
/// counts as that multiple, so 6.0 stays 6.0).
pub fn round_down_to_increment(value: f64, increment: f64) -> f64 {
    let steps = (value / increment + 1e-9).floor();
    ((steps * increment) * 1e9).round() / 1e9
}

/// `s` percent-encoded for a URL path segment, query value or userinfo: every byte but the
/// unreserved ones (RFC 3986: letters, digits, `-._~`) as `%XX`.
pub fn percent_encode(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for b in s.bytes() {
        if b.is_ascii_alphanumeric() || b"-._~".contains(&b) {
            out.push(b as char);
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn a_60_ml_per_h_feed_of_140_g_per_l_for_70_kg_is_75_mg_dl_per_h() {
        // 60 mL/h x 140 g/L = 8.4 g/h = 8400 mg/h over 112 dL.
        assert_relative_eq!(nutrition_mg_dl_per_h(60.0, 140.0, 70.0), 75.0, epsilon = 1e-12);
    }

    #[test]
    fn mmol_per_l_converts_with_18_016() {
        assert_relative_eq!(mmol_l_to_mg_dl(10.0), 180.16, epsilon = 1e-12);
    }

    #[test]
    fn rounding_takes_halves_up_and_stays_on_the_grid() {
        assert_relative_eq!(round_to_increment(2.25, 0.5), 2.5);
        assert_relative_eq!(round_to_increment(2.24, 0.5), 2.0);
        assert_relative_eq!(round_to_increment(1.75, 0.5), 2.0);
        assert_relative_eq!(round_to_increment(0.25, 0.1), 0.3);
        assert_relative_eq!(round_to_increment(7.118, 0.1), 7.1);
        assert_relative_eq!(round_to_increment(0.0, 0.1), 0.0);
    }
}
