//! The in-silico trial's figures (the paper's Table 4 and Figure 3): per-patient minimum,
//! maximum and mean under each arm, their paired differences, and region counts.

use std::collections::BTreeMap;

use serde::Serialize;

use super::regions::Region;
use super::stats::{PairedTest, paired};
use crate::control::ControllerKind;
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
    /// Patients with any evaluation BG below 70 mg/dL.
    pub patients_below_70: usize,
    /// Share of evaluation BG values below 80 mg/dL.
    pub share_below_80: f64,
    /// Mean of all evaluation BG values (mg/dL).
    pub mean_bg_mg_dl: f64,
    /// BG checks per patient-day of the evaluation window.
    pub checks_per_patient_day: f64,
}

/// One controller arm against the chart.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ControllerSummary {
    /// The controller.
    pub controller: ControllerKind,
    /// Controller minus protocol: per-patient minimum.
    pub minimum: PairedTest,
    /// ... maximum.
    pub maximum: PairedTest,
    /// ... mean.
    pub mean: PairedTest,
    /// The arm's regions and counts.
    pub regions: ArmRegions,
    /// Interventions at which the controller's advice was unavailable and the chart was
    /// followed.
    pub fallbacks: usize,
    /// Decisions whose window was fitted.
    pub fits: usize,
    /// Of them, those with a fitted parameter at a bound of its search (spec R9).
    pub fits_at_bound: usize,
    /// How well the forecasts matched the next measured BG.
    pub calibration: Calibration,
    /// The same for decisions on short windows (under [`SHORT_WINDOW_H`] of BG data): new
    /// admissions, where a prior carries part of the fit.
    pub short_windows: Calibration,
}

/// Windows with fewer hours of BG data than this count as short (the `short_window` warning's
/// limit).
pub const SHORT_WINDOW_H: f64 = 20.0;

/// The calibration of a controller arm's forecasts against the next measured BG.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Calibration {
    /// Decisions with a forecast and a next measurement.
    pub forecasts: usize,
    /// Share of next measurements inside the forecast's 5-95% band.
    pub inside_5_95: f64,
    /// Deciles of the predicted chance of BG < 80 before the next check: the predicted range,
    /// the number of decisions, their mean prediction and the observed share of next
    /// measurements below 80 mg/dL.
    pub reliability: Vec<ReliabilityBin>,
}

/// One bin of a reliability table.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReliabilityBin {
    /// Lowest prediction in the bin.
    pub from: f64,
    /// Highest prediction in the bin.
    pub to: f64,
    /// Decisions in the bin.
    pub n: usize,
    /// Mean predicted chance.
    pub predicted: f64,
    /// Observed share of next measurements below 80 mg/dL.
    pub observed: f64,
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
    /// The paper's CIs for its cohort, for comparison.
    pub paper_ci95: Option<[(f64, f64); 3]>,
    /// Protocol arm regions.
    pub protocol_arm: ArmRegions,
    /// Each controller arm.
    pub controllers: Vec<ControllerSummary>,
}

fn arm_regions<'a>(arms: impl Iterator<Item = &'a crate::sim::trial::Arm> + Clone, t: TargetRange) -> ArmRegions {
    let empty = || Region::ALL.iter().map(|r| (r.name(), 0usize)).collect::<BTreeMap<_, _>>();
    let (mut minimum, mut maximum, mut mean, mut all) = (empty(), empty(), empty(), empty());
    let (mut n, mut lowest, mut highest, mut interventions, mut dextrose) = (0, f64::INFINITY, f64::NEG_INFINITY, 0, 0);
    let (mut patients_below_70, mut below_80, mut sum, mut hours) = (0, 0usize, 0.0, 0.0);
    let mut unmeasured = 0;
    for arm in arms {
        unmeasured += arm.scored_unmeasured;
        patients_below_70 += usize::from(arm.eval_bg_mg_dl.iter().any(|&g| g < 70.0));
        below_80 += arm.eval_bg_mg_dl.iter().filter(|&&g| g < 80.0).count();
        sum += arm.eval_bg_mg_dl.iter().sum::<f64>();
        if let (Some(first), Some(last)) = (arm.interventions.first(), arm.eval_times_h.last()) {
            hours += last - first.t_h;
        }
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
        patients_below_70,
        share_below_80: if n > 0 { below_80 as f64 / n as f64 } else { 0.0 },
        mean_bg_mg_dl: if n > 0 { sum / n as f64 } else { f64::NAN },
        // The values scored but not measured (no BG taken at a nutrition change) are not checks.
        checks_per_patient_day: if hours > 0.0 { (n - unmeasured) as f64 / (hours / 24.0) } else { 0.0 },
    }
}

/// The calibration of some forecasts.
pub fn calibration(forecasts: impl Iterator<Item = crate::sim::trial::CheckedForecast>) -> Calibration {
    let mut all: Vec<crate::sim::trial::CheckedForecast> = forecasts.collect();
    let n = all.len();
    let inside = all.iter().filter(|f| (0.05..=0.95).contains(&f.pit)).count();
    all.sort_by(|a, b| a.p_below_80.total_cmp(&b.p_below_80));
    let reliability = (0..10)
        .filter_map(|k| {
            let bin = &all[k * n / 10..(k + 1) * n / 10];
            let m = bin.len();
            (m > 0).then(|| ReliabilityBin {
                from: bin[0].p_below_80,
                to: bin[m - 1].p_below_80,
                n: m,
                predicted: bin.iter().map(|f| f.p_below_80).sum::<f64>() / m as f64,
                observed: bin.iter().filter(|f| f.measured_mg_dl < 80.0).count() as f64 / m as f64,
            })
        })
        .collect();
    Calibration { forecasts: n, inside_5_95: if n > 0 { inside as f64 / n as f64 } else { f64::NAN }, reliability }
}

/// `(minimum, maximum, mean)` of one arm (mg/dL).
type MinMaxMean = (f64, f64, f64);

/// Summarises the outcomes of one chart, for each controller in `controllers`.
pub fn summarise(
    protocol: &str,
    target: TargetRange,
    outcomes: &[&PatientOutcome],
    controllers: &[ControllerKind],
) -> ProtocolSummary {
    let per_controller = controllers
        .iter()
        .map(|&name| {
            let pairs: Vec<(MinMaxMean, MinMaxMean)> = outcomes
                .iter()
                .filter_map(|o| Some((o.protocol_arm.min_max_mean()?, o.controller_arm(name)?.min_max_mean()?)))
                .collect();
            let diff = |f: fn(&MinMaxMean) -> f64| -> Vec<f64> { pairs.iter().map(|(p, l)| f(l) - f(p)).collect() };
            let arms = || outcomes.iter().filter_map(|o| o.controller_arm(name));
            (
                pairs.len(),
                ControllerSummary {
                    controller: name,
                    minimum: paired(&diff(|x| x.0)),
                    maximum: paired(&diff(|x| x.1)),
                    mean: paired(&diff(|x| x.2)),
                    regions: arm_regions(arms(), target),
                    fallbacks: arms().map(|a| a.interventions.iter().filter(|i| i.fallback).count()).sum(),
                    fits: arms().map(|a| a.fits).sum(),
                    fits_at_bound: arms().map(|a| a.fits_at_bound).sum(),
                    calibration: calibration(arms().flat_map(|a| a.forecasts.iter().copied())),
                    short_windows: calibration(
                        arms().flat_map(|a| a.forecasts.iter().copied()).filter(|f| f.data_h < SHORT_WINDOW_H),
                    ),
                },
            )
        })
        .collect::<Vec<_>>();
    ProtocolSummary {
        protocol: protocol.to_string(),
        target_mg_dl: target,
        patients: per_controller.first().map_or(outcomes.len(), |c| c.0),
        paper_ci95: paper_ci95(protocol),
        protocol_arm: arm_regions(outcomes.iter().map(|o| &o.protocol_arm), target),
        controllers: per_controller.into_iter().map(|c| c.1).collect(),
    }
}
