//! Reports: SVG figures and text tables.

pub mod figures;
pub mod tables;
