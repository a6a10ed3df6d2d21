//! FHIR R4 input (`spec/interop.md`): a Bundle of the patient's Observations,
//! MedicationAdministrations and NutritionOrders read into the native patient window, so that
//! the same validation, engine and audit apply. The structs ([`resources`]) are our own: they
//! read only the elements the mapping needs and ignore the rest; the mapping ([`mapping`]) is
//! strict about what those elements mean.
//!
//! R4 has no element for a formula's carbohydrate content: a [`Formulas`] table (the
//! `--formulas FILE` of the commands) gives it by product code or name, else the 140 g/L default
//! applies with a warning naming the formula.

pub mod mapping;
pub mod resources;

use std::collections::HashMap;
use std::path::Path;

use serde::Deserialize;

pub use mapping::{BundleContext, Mapped, to_window, value_to_window};

/// Carbohydrate content of enteral formulas, by product code or name.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Formulas {
    by_code: HashMap<String, f64>,
    by_name: HashMap<String, f64>,
}

/// One row of a formula file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct FormulaRow {
    name: String,
    #[serde(default)]
    codes: Vec<String>,
    carbs_g_per_l: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct FormulaFile {
    formula: Vec<FormulaRow>,
}

/// Why a formula file was refused.
#[derive(Debug, thiserror::Error)]
pub enum FormulaError {
    /// Unreadable file.
    #[error("reading {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// Not the expected TOML.
    #[error("{path}: {message}")]
    Invalid {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
}

impl Formulas {
    /// Reads a TOML table of `[[formula]]` rows: `name`, optional `codes`, `carbs_g_per_l`
    /// (0-500 g/L).
    pub fn from_toml(text: &str, path: &str) -> Result<Self, FormulaError> {
        let file: FormulaFile =
            toml::from_str(text).map_err(|e| FormulaError::Invalid { path: path.into(), message: e.to_string() })?;
        let mut out = Formulas::default();
        for row in file.formula {
            if !(0.0..=500.0).contains(&row.carbs_g_per_l) {
                return Err(FormulaError::Invalid {
                    path: path.into(),
                    message: format!("{}: carbs_g_per_l {} is outside 0-500 g/L", row.name, row.carbs_g_per_l),
                });
            }
            out.by_name.insert(row.name.trim().to_lowercase(), row.carbs_g_per_l);
            for c in row.codes {
                out.by_code.insert(c, row.carbs_g_per_l);
            }
        }
        Ok(out)
    }

    /// Reads a formula file.
    pub fn load(path: &Path) -> Result<Self, FormulaError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| FormulaError::Io { path: path.display().to_string(), source })?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// The carbohydrate content (g/L) of a formula with these codes or this name.
    pub fn carbs_g_per_l(&self, codes: &[String], name: Option<&str>) -> Option<f64> {
        codes
            .iter()
            .find_map(|c| self.by_code.get(c).copied())
            .or_else(|| name.and_then(|n| self.by_name.get(&n.trim().to_lowercase()).copied()))
    }
}

#[cfg(test)]
mod tests;
