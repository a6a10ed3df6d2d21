//! The risk settings as a ward keeps them (`risk-aware.md` R3): a JSON file that `calibrate`
//! writes and `--risk-settings` loads, holding the settings and where they came from.
//!
//! ```json
//! { "format": "glycemic-cds risk settings 1",
//!   "risk": { "omega_per_sqrt_h": 0.12, ... },
//!   "provenance": { "source": "...", "pairs": 9000, "patients": 400,
//!                   "created": "2026-12-18T12:00:00Z", "engine_version": "msg-lqg 5" } }
//! ```
//!
//! A field missing from `risk` keeps its default; an unknown field, or a value outside what the
//! controller can use, is refused with the field's name.

use serde::{Deserialize, Serialize};

use super::RiskSettings;

/// The `format` a settings file carries.
pub const SETTINGS_FORMAT: &str = "glycemic-cds risk settings 1";

/// Where risk settings came from; recorded with every audit record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Provenance {
    /// What they were fitted on (a trial's windows, an audit log), or "shipped default".
    pub source: String,
    /// (window, next BG) pairs the fit used.
    pub pairs: usize,
    /// Patients (courses) among them.
    pub patients: usize,
    /// When the file was written (RFC 3339).
    pub created: String,
    /// The engine that made the decisions of the pairs.
    pub engine_version: String,
}

/// How the shipped default omega was chosen: `calibrate` on the developers' own ICUMM
/// cohorts with drift, seeds the README's tables do not use (`docs/risk-settings.md`).
pub fn shipped_provenance() -> Provenance {
    Provenance {
        source: SHIPPED_SOURCE.into(),
        pairs: SHIPPED_PAIRS,
        patients: SHIPPED_PATIENTS,
        created: SHIPPED_CREATED.into(),
        engine_version: SHIPPED_ENGINE.into(),
    }
}

/// See [`shipped_provenance`]; `docs/calibration/shipped-risk-settings.json` is the file
/// `calibrate` wrote, and a test holds the compiled default to it.
pub const SHIPPED_SOURCE: &str =
    "windows files icumm-drift-0.15-meter-0.05-seed-901.jsonl, icumm-drift-0.30-meter-0.05-seed-902.jsonl";
const SHIPPED_PAIRS: usize = 22523;
const SHIPPED_PATIENTS: usize = 800;
const SHIPPED_CREATED: &str = "2026-12-18T12:57:40.772117567Z";
const SHIPPED_ENGINE: &str = "glycemic-cds 0.1.0 (msg-lqg 5)";

/// A settings file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RiskSettingsFile {
    /// [`SETTINGS_FORMAT`].
    pub format: String,
    /// The settings.
    pub risk: RiskSettings,
    /// Where they came from.
    pub provenance: Provenance,
    /// What `calibrate` measured (the assessments before and after), kept for the reader.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<serde_json::Value>,
}

impl RiskSettingsFile {
    /// Reads and checks a settings file's bytes; the error names the field.
    pub fn parse(bytes: &[u8]) -> Result<Self, String> {
        let mut de = serde_json::Deserializer::from_slice(bytes);
        let file: RiskSettingsFile = serde_path_to_error::deserialize(&mut de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            if path == "." || path.is_empty() { inner.to_string() } else { format!("{path}: {inner}") }
        })?;
        if file.format != SETTINGS_FORMAT {
            return Err(format!("format: {:?} is not {SETTINGS_FORMAT:?}", file.format));
        }
        file.risk.check().map_err(|e| format!("risk.{e}"))?;
        Ok(file)
    }
}

impl RiskSettings {
    /// Refuses values the controller cannot use, naming the field.
    pub fn check(&self) -> Result<(), String> {
        let fields: [(&str, f64, (f64, f64)); 13] = [
            ("alpha", self.alpha, (1e-4, 0.5)),
            ("low_mg_dl", self.low_mg_dl, (40.0, 150.0)),
            ("omega_per_sqrt_h", self.omega_per_sqrt_h, (0.0, 2.0)),
            ("effective_age_h", self.effective_age_h, (0.0, 48.0)),
            ("se_scale", self.se_scale, (0.0, 2.0)),
            ("late_margin_h", self.late_margin_h, (0.0, 2.0)),
            ("step_limit_u_per_h", self.step_limit_u_per_h, (0.0, 25.0)),
            ("step_limit_share", self.step_limit_share, (0.0, 2.0)),
            ("equilibrium_floor_mg_dl", self.equilibrium_floor_mg_dl, (40.0, 200.0)),
            ("high_mg_dl", self.high_mg_dl, (150.0, 400.0)),
            ("high_probability", self.high_probability, (1e-4, 0.5)),
            ("surprise_sd", self.surprise_sd, (0.0, 10.0)),
            ("covariance_scale", self.covariance_scale, (0.0, 4.0)),
        ];
        for (name, value, (lo, hi)) in fields {
            if !(value.is_finite() && (lo..=hi).contains(&value)) {
                return Err(format!("{name}: {value} is outside {lo}-{hi}"));
            }
        }
        if let Some(r) = &self.recalibration {
            r.check().map_err(|e| format!("recalibration.{e}"))?;
            let fitted_limit = [70.0, 80.0].iter().any(|l| (self.low_mg_dl - l).abs() < 1e-9);
            if !r.is_identity() && !fitted_limit {
                return Err(format!(
                    "recalibration: the maps are of the figures below 70 and 80 mg/dL; with low_mg_dl {} the constraint would have none",
                    self.low_mg_dl
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file(risk: &str) -> Vec<u8> {
        format!(
            r#"{{"format": "{SETTINGS_FORMAT}", "risk": {risk},
               "provenance": {{"source": "test", "pairs": 10, "patients": 2,
                               "created": "2026-12-18T00:00:00Z", "engine_version": "x"}}}}"#
        )
        .into_bytes()
    }

    #[test]
    fn a_partial_file_keeps_the_other_defaults() {
        let f = RiskSettingsFile::parse(&file(r#"{"omega_per_sqrt_h": 0.07}"#)).unwrap();
        assert_eq!(f.risk, RiskSettings { omega_per_sqrt_h: 0.07, ..RiskSettings::default() });
        assert_eq!(f.provenance.pairs, 10);
    }

    #[test]
    fn bad_values_and_unknown_fields_are_named() {
        let whole = RiskSettingsFile::parse(&file(r#"{"spread": "whole_fit", "covariance_scale": 0.8}"#)).unwrap();
        assert_eq!(whole.risk.spread, super::super::SpreadMethod::WholeFit);
        assert!(RiskSettingsFile::parse(&file(r#"{"spread": "wide"}"#)).unwrap_err().contains("spread"));
        let nested = RiskSettingsFile::parse(&file(r#"{"spread": "whole_fit_nested"}"#)).unwrap();
        assert_eq!(nested.risk.spread, super::super::SpreadMethod::WholeFitNested);
        assert!(RiskSettingsFile::parse(&file(r#"{"covariance_scale": 9}"#)).unwrap_err().contains("covariance_scale"));
        let e = RiskSettingsFile::parse(&file(r#"{"omega_per_sqrt_h": 3}"#)).unwrap_err();
        assert!(e.contains("risk.omega_per_sqrt_h") && e.contains("outside"), "{e}");
        let e = RiskSettingsFile::parse(&file(r#"{"omega": 0.1}"#)).unwrap_err();
        assert!(e.contains("risk") && e.contains("omega"), "{e}");
        let e = RiskSettingsFile::parse(&file(r#"{"alpha": "five"}"#)).unwrap_err();
        assert!(e.contains("risk.alpha"), "{e}");
        let e = RiskSettingsFile::parse(b"{}").unwrap_err();
        assert!(e.contains("format"), "{e}");
        let e =
            RiskSettingsFile::parse(String::from_utf8(file("{}")).unwrap().replace(SETTINGS_FORMAT, "v0").as_bytes())
                .unwrap_err();
        assert!(e.starts_with("format"), "{e}");
    }

    #[test]
    fn the_default_passes_its_own_check() {
        RiskSettings::default().check().unwrap();
    }

    #[test]
    fn the_compiled_default_is_the_shipped_calibration() {
        let bytes =
            std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/calibration/shipped-risk-settings.json")).unwrap();
        let file = RiskSettingsFile::parse(&bytes).unwrap();
        assert_eq!(file.risk, RiskSettings::default());
        assert_eq!(file.provenance, shipped_provenance());
    }
}
