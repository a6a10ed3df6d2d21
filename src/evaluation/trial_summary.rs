//! The in-silico trial's figures (the paper's Table 4 and Figure 3): per-patient minimum,
//! maximum and mean under each arm, their paired differences, and region counts.

use std::collections::BTreeMap;

use serde::Serialize;

use super::regions::Region;
use super::stats::{PairedTest, paired};
use crate::protocol::TargetRange;
use crate::sim::trial::PatientOutcome;

/// The paper's 95% CIs of LQG minus protocol (mg/dL) for its own cohort: `(min, max, mean)`.
pub fn paper_ci95(protocol: &str) -> Option<[(f64, f64); 3]> {
    match protocol {
        "A" => Some([(3.5, 8.4), (-9.4, -4.2), (1.7, 4.5)]),
        "B" => Some([(5.6, 10.7), (-10.0, -5.6), (0.2, 2.4)]),
        _ => None,
    }
}

/// Region counts of one arm.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ArmRegions {
    /// Patients whose minimum falls in each region.
    pub minimum: BTreeMap<&'static str, usize>,
    /// ... whose maximum.
    pub maximum: BTreeMap<&'static str, usize>,
    /// ... whose mean.
    pub mean: BTreeMap<&'static str, usize>,
    /// Share of all evaluation BG values in each region.
    pub all_bg_share: BTreeMap<&'static str, f64>,
    /// Number of evaluation BG values.
    pub bg_values: usize,
    /// Lowest and highest evaluation BG (mg/dL).
    pub lowest_mg_dl: f64,
    /// Highest.
    pub highest_mg_dl: f64,
    /// Interventions made.
    pub interventions: usize,
    /// Dextrose doses given.
    pub dextrose_doses: usize,
}

/// One chart's comparison.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProtocolSummary {
    /// Chart id.
    pub protocol: String,
    /// Its target (mg/dL).
    pub target_mg_dl: TargetRange,
    /// Patients compared.
    pub patients: usize,
    /// LQG minus protocol: per-patient minimum.
    pub minimum: PairedTest,
    /// ... maximum.
    pub maximum: PairedTest,
    /// ... mean.
    pub mean: PairedTest,
    /// The paper's CIs for its cohort, for comparison.
    pub paper_ci95: Option<[(f64, f64); 3]>,
    /// Protocol arm regions.
    pub protocol_arm: ArmRegions,
    /// LQG arm regions.
    pub lqg_arm: ArmRegions,
    /// LQG interventions at which the LQG advice was unavailable and the chart was followed.
    pub lqg_fallbacks: usize,
}

fn arm_regions<'a>(arms: impl Iterator<Item = &'a crate::sim::trial::Arm> + Clone, t: TargetRange) -> ArmRegions {
    let empty = || Region::ALL.iter().map(|r| (r.name(), 0usize)).collect::<BTreeMap<_, _>>();
    let (mut minimum, mut maximum, mut mean, mut all) = (empty(), empty(), empty(), empty());
    let (mut n, mut lowest, mut highest, mut interventions, mut dextrose) = (0, f64::INFINITY, f64::NEG_INFINITY, 0, 0);
    for arm in arms {
        if let Some((lo, hi, m)) = arm.min_max_mean() {
            *minimum.entry(Region::of(lo, t).name()).or_default() += 1;
            *maximum.entry(Region::of(hi, t).name()).or_default() += 1;
            *mean.entry(Region::of(m, t).name()).or_default() += 1;
            lowest = lowest.min(lo);
            highest = highest.max(hi);
        }
        for &bg in &arm.eval_bg_mg_dl {
            *all.entry(Region::of(bg, t).name()).or_default() += 1;
            n += 1;
        }
        interventions += arm.interventions.len();
        dextrose += arm.interventions.iter().filter(|i| i.dextrose_g.is_some()).count();
    }
    let all_bg_share = all.into_iter().map(|(k, c)| (k, if n > 0 { c as f64 / n as f64 } else { 0.0 })).collect();
    ArmRegions {
        minimum,
        maximum,
        mean,
        all_bg_share,
        bg_values: n,
        lowest_mg_dl: lowest,
        highest_mg_dl: highest,
        interventions,
        dextrose_doses: dextrose,
    }
}

/// `(minimum, maximum, mean)` of one arm (mg/dL).
type MinMaxMean = (f64, f64, f64);

/// Summarises the outcomes of one chart.
pub fn summarise(protocol: &str, target: TargetRange, outcomes: &[&PatientOutcome]) -> ProtocolSummary {
    let pairs: Vec<(MinMaxMean, MinMaxMean)> =
        outcomes.iter().filter_map(|o| Some((o.protocol_arm.min_max_mean()?, o.lqg_arm.min_max_mean()?))).collect();
    let diff = |f: fn(&MinMaxMean) -> f64| -> Vec<f64> { pairs.iter().map(|(p, l)| f(l) - f(p)).collect() };
    ProtocolSummary {
        protocol: protocol.to_string(),
        target_mg_dl: target,
        patients: pairs.len(),
        minimum: paired(&diff(|x| x.0)),
        maximum: paired(&diff(|x| x.1)),
        mean: paired(&diff(|x| x.2)),
        paper_ci95: paper_ci95(protocol),
        protocol_arm: arm_regions(outcomes.iter().map(|o| &o.protocol_arm), target),
        lqg_arm: arm_regions(outcomes.iter().map(|o| &o.lqg_arm), target),
        lqg_fallbacks: outcomes.iter().map(|o| o.lqg_arm.interventions.iter().filter(|i| i.fallback).count()).sum(),
    }
}
