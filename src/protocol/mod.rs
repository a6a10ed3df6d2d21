//! The flow-chart protocols: one engine reading chart files.
//!
//! Charts are data (`protocols/*.toml`), not code branches: a hospital adds its own chart
//! without a code change, and a reviewer reads the chart as a chart. The shipped charts A and B
//! are compiled into the binary; more can be loaded from files at start-up. A chart that fails
//! validation ([`Chart::from_toml`]) is refused with a message that names the problem.

mod chart;
mod engine;
mod interval;
mod words;

use std::collections::BTreeMap;

pub use chart::{
    Action, BG_DOMAIN_MG_DL, Chart, ChartError, DEFAULT_HYPOGLYCAEMIA_MG_DL, DEFAULT_RESTART_SHARE, DextroseRule,
    InfusionState, NextCheckRule, Rule, SingleReading, StepSize, TargetRange,
};
pub use engine::{
    ChartAdvice, ChartInput, Hold, INTERRUPTION_AT_LEAST_H, INTERRUPTION_LOOKBACK_H,
    INTERRUPTION_NO_READING_BELOW_MG_DL, Interruption, NoRuleMatched, SERVICE_CAP_U_PER_H, STOP_CHARTING_TOLERANCE_H,
};
pub use interval::{Interval, IntervalError};
pub use words::D50_ML_PER_G;

/// The shipped chart files, embedded so the binary needs no data directory.
const SHIPPED: [(&str, &str); 2] = [
    ("protocols/A.toml", include_str!("../../protocols/A.toml")),
    ("protocols/B.toml", include_str!("../../protocols/B.toml")),
];

/// The loaded charts, by id.
#[derive(Debug, Clone, Default)]
pub struct Charts {
    by_id: BTreeMap<String, Chart>,
}

impl Charts {
    /// Protocols A and B as shipped.
    pub fn shipped() -> Self {
        let mut charts = Charts::default();
        for (name, text) in SHIPPED {
            // The shipped charts are validated by the test suite; a failure here is a build defect.
            let chart = Chart::from_toml(text).unwrap_or_else(|e| panic!("{name}: {e}"));
            charts.by_id.insert(chart.id().to_string(), chart);
        }
        charts
    }

    /// Adds a chart from a file's text; a chart with an id already loaded replaces it.
    pub fn add_toml(&mut self, text: &str) -> Result<&Chart, ChartError> {
        let chart = Chart::from_toml(text)?;
        let id = chart.id().to_string();
        self.by_id.insert(id.clone(), chart);
        Ok(&self.by_id[&id])
    }

    /// The chart with this id.
    pub fn get(&self, id: &str) -> Option<&Chart> {
        self.by_id.get(id)
    }

    /// All charts, by id.
    pub fn iter(&self) -> impl Iterator<Item = &Chart> {
        self.by_id.values()
    }

    /// The ids, sorted.
    pub fn ids(&self) -> Vec<&str> {
        self.by_id.keys().map(String::as_str).collect()
    }
}

impl crate::window::KnownProtocols for Charts {
    fn knows(&self, id: &str) -> bool {
        self.by_id.contains_key(id)
    }

    fn known(&self) -> Vec<&str> {
        self.ids()
    }
}

#[cfg(test)]
mod tests;
