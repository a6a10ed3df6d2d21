//! `glycemic-cds simulate`: the in-silico trial, from a seed to a folder of results.
//!
//! Writes `summary.json` (settings, seed and every figure), `patients.csv` (one row per patient,
//! chart and arm), `figure3-<chart>.svg` (box plots over the region colours) and
//! `traces-<chart>.svg` (three example patients), and prints the table of the paper's Table 4
//! with ours beside it. Patients run in parallel; the results are collected in patient order,
//! so the files are byte-identical for a seed whatever the thread count. Nothing in them
//! depends on the clock.

use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::Context;
use rayon::prelude::*;
use serde::Serialize;

use crate::advice::{AdviceSettings, engine_version};
use crate::control::{Controller, ControllerKind};
use crate::evaluation::trial_summary::{ProtocolSummary, summarise};
use crate::protocol::Charts;
use crate::report::{figures, tables};
use crate::sim::cohort::{CohortSettings, generate};
use crate::sim::trial::{Measurement, PatientOutcome, run_admission, run_patient};

/// What `simulate` needs.
#[derive(Debug, Clone)]
pub struct SimulateOptions {
    /// Cohort.
    pub cohort: CohortSettings,
    /// Chart ids.
    pub protocols: Vec<String>,
    /// Output folder.
    pub out: PathBuf,
    /// LQR weights of the LQG arms.
    pub weights: crate::control::LqrWeights,
    /// The controller arms to run beside the chart.
    pub controllers: Vec<Controller>,
    /// Also write every controller decision's window to `windows.jsonl`.
    pub write_windows: bool,
    /// Whether the controller arms measure BG at nutrition changes between the chart's checks
    /// ([`Measurement::bg_at_feed_changes`]; the paper's trial does).
    pub bg_at_feed_changes: bool,
    /// The prior of the controller arms' fits (`--prior`: a ward's, or the shipped population
    /// prior, which the paper's arm does not use), with its provenance.
    pub prior: Option<crate::advice::PriorInUse>,
    /// New admissions (`--admission-hours K`): the chart from admission, the controller arms
    /// from K hours on ([`run_admission`]); `None` for the paper's trial.
    pub admission_h: Option<f64>,
    /// The envelope's rules for every controller arm (`--envelope`, and the experiments'
    /// `--envelope-without` and `--fall-hold`); its other settings are the defaults.
    pub envelope: crate::control::Envelope,
    /// Which changes of basal glucose the controller arms' fits follow (`--follow-change`).
    pub follow_change: crate::model::FollowChange,
}

#[derive(Serialize)]
struct Summary<'a> {
    engine_version: String,
    cohort: CohortSettings,
    #[serde(skip_serializing_if = "Option::is_none")]
    admission_hours: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    prior_provenance: Option<&'a crate::model::PriorProvenance>,
    /// `--no-bg-at-feed-changes`: the controller arms' BG counts leave out the nutrition
    /// changes (written only when set, so the paper's design reads as before).
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    no_bg_at_feed_changes: bool,
    advice: &'a [AdviceSettings],
    protocols: &'a [ProtocolSummary],
}

/// Runs the trial and writes the results; returns the summaries.
pub fn run(opts: &SimulateOptions, charts: &Charts) -> anyhow::Result<Vec<ProtocolSummary>> {
    anyhow::ensure!(!opts.controllers.is_empty(), "--controller must name at least one controller");
    let settings: Vec<AdviceSettings> = opts
        .controllers
        .iter()
        .map(|&controller| {
            let mut s = AdviceSettings { controller, ..AdviceSettings::default() };
            s.envelope = crate::control::Envelope {
                rules: opts.envelope.rules,
                without: opts.envelope.without,
                fall_hold: opts.envelope.fall_hold,
                ..s.envelope
            };
            s.fit.change.follow = opts.follow_change;
            match &opts.prior {
                Some(prior) => prior.apply(s),
                None => s,
            }
        })
        .collect();
    let names: Vec<ControllerKind> = settings.iter().map(|s| s.controller.kind()).collect();
    let cohort = generate(opts.cohort);
    let chosen: Vec<_> = opts
        .protocols
        .iter()
        .map(|id| {
            charts.get(id).with_context(|| format!("unknown protocol {id:?}; loaded: {}", charts.ids().join(", ")))
        })
        .collect::<anyhow::Result<_>>()?;
    let jobs: Vec<(usize, usize)> =
        (0..chosen.len()).flat_map(|c| (0..cohort.patients.len()).map(move |p| (c, p))).collect();
    let bar = super::Progress::new(jobs.len() as u64, "patient-arms");
    let done = AtomicU64::new(0);
    let outcomes: Vec<PatientOutcome> = jobs
        .par_iter()
        .map(|&(c, p)| {
            let spec = &cohort.patients[p];
            let measurement = Measurement {
                keep_windows: opts.write_windows,
                bg_at_feed_changes: opts.bg_at_feed_changes,
                ..Measurement::with_noise(opts.cohort.meter_cv)
            };
            let schedule = &cohort.schedules[spec.group];
            let out = match opts.admission_h {
                Some(k) => run_admission(spec, schedule, chosen[c], &settings, measurement, k),
                None => run_patient(spec, schedule, chosen[c], &settings, measurement),
            };
            let n = done.fetch_add(1, Ordering::Relaxed) + 1;
            if n.is_multiple_of(16) || n == jobs.len() as u64 {
                bar.set(n);
            }
            out
        })
        .collect::<Result<_, _>>()?;
    bar.finish();

    std::fs::create_dir_all(&opts.out).with_context(|| format!("creating {}", opts.out.display()))?;
    let mut summaries = Vec::new();
    let mut csv = csv::Writer::from_path(opts.out.join("patients.csv"))?;
    csv.write_record([
        "protocol",
        "patient",
        "group",
        "arm",
        "bg_values",
        "min_mg_dl",
        "max_mg_dl",
        "mean_mg_dl",
        "interventions",
        "dextrose_doses",
        "lqg_fallbacks",
    ])?;
    for chart in &chosen {
        let mine: Vec<&PatientOutcome> = outcomes.iter().filter(|o| o.protocol == chart.id()).collect();
        for o in &mine {
            let arms = std::iter::once(("protocol", &o.protocol_arm))
                .chain(o.controller_arms.iter().map(|a| (a.controller.column(), &a.arm)));
            for (name, arm) in arms {
                let (lo, hi, mean) = arm.min_max_mean().unwrap_or((f64::NAN, f64::NAN, f64::NAN));
                csv.write_record([
                    chart.id().to_string(),
                    o.id.to_string(),
                    o.group.to_string(),
                    name.to_string(),
                    arm.eval_bg_mg_dl.len().to_string(),
                    format!("{lo:.3}"),
                    format!("{hi:.3}"),
                    format!("{mean:.3}"),
                    arm.interventions.len().to_string(),
                    arm.interventions.iter().filter(|i| i.dextrose_g.is_some()).count().to_string(),
                    arm.interventions.iter().filter(|i| i.fallback).count().to_string(),
                ])?;
            }
        }
        let target = chart.target_mg_dl();
        let title = format!(
            "Protocol {} vs {}: {} virtual patients (seed {})",
            chart.id(),
            names.iter().map(|n| n.label()).collect::<Vec<_>>().join(" and "),
            mine.len(),
            opts.cohort.seed
        );
        let svg = figures::box_plots(&mine, &figures::trial_arms(&names), target, &title)
            .map_err(|e| anyhow::anyhow!("figure: {e}"))?;
        std::fs::write(opts.out.join(format!("figure3-{}.svg", chart.id())), svg)?;
        let examples: Vec<&PatientOutcome> = mine.iter().take(3).copied().collect();
        let feeds: Vec<&crate::model::StepFunction> =
            examples.iter().map(|o| &cohort.schedules[o.group].feed_ml_per_h).collect();
        let svg = figures::traces(
            &examples,
            &figures::trial_arms(&names),
            &feeds,
            target,
            &format!("Protocol {}: example traces", chart.id()),
        )
        .map_err(|e| anyhow::anyhow!("figure: {e}"))?;
        std::fs::write(opts.out.join(format!("traces-{}.svg", chart.id())), svg)?;
        summaries.push(summarise(chart.id(), target, &mine, &names));
    }
    csv.flush()?;
    if opts.write_windows {
        let mut w = std::io::BufWriter::new(std::fs::File::create(opts.out.join("windows.jsonl"))?);
        for o in &outcomes {
            for a in &o.controller_arms {
                for r in &a.arm.requests {
                    serde_json::to_writer(&mut w, r)?;
                    w.write_all(b"\n")?;
                }
            }
        }
        w.flush()?;
    }
    let summary = Summary {
        engine_version: engine_version(),
        cohort: opts.cohort,
        admission_hours: opts.admission_h,
        prior_provenance: opts.prior.as_ref().map(|p| &p.provenance),
        no_bg_at_feed_changes: !opts.bg_at_feed_changes,
        advice: &settings,
        protocols: &summaries,
    };
    let mut f = std::fs::File::create(opts.out.join("summary.json"))?;
    serde_json::to_writer_pretty(&mut f, &summary)?;
    f.write_all(b"\n")?;
    std::fs::write(opts.out.join("table.md"), report(&summaries))?;
    Ok(summaries)
}

/// The text printed at the end of a run.
pub fn report(summaries: &[ProtocolSummary]) -> String {
    format!(
        "{}\n{}\n{}\n{}\n{}",
        tables::table4(summaries),
        tables::safety(summaries),
        tables::tests(summaries),
        tables::arms(summaries),
        tables::calibration(summaries)
    )
}
