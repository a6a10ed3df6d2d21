//! Reports: SVG figures and text tables.

pub mod advice_chart;
pub mod figures;
pub mod tables;
