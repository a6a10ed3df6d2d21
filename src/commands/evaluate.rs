//! `glycemic-cds evaluate`: the retrospective evaluation of a dataset.
//!
//! Writes to the output folder `summary.json` (the cohort description, the counts and the refused
//! rows' count), the same as `counts.csv` and `cohort.csv`, `events.csv` (one row per event and chart: times, BG,
//! `I_real`, `I_protocol`, `I_lqg`, outcome) and `rejected.csv` (line and reason of each refused
//! row), and prints the tables.

use std::io::BufReader;
use std::path::{Path, PathBuf};

use anyhow::Context;
use rayon::prelude::*;
use serde::Serialize;

use crate::advice::{AdviceSettings, engine_version};
use crate::evaluation::retrospective::summary::{Cohort, Counts, count, describe_cohort, table6, table6_risk_bounded};
use crate::evaluation::retrospective::{Judged, Loaded, judge_patient, read_csv, read_json_lines};
use crate::protocol::Charts;

/// What `evaluate` produced.
#[derive(Debug, Serialize)]
pub struct Report {
    /// Engine version.
    pub engine_version: String,
    /// The data file.
    pub data: String,
    /// Data rows read.
    pub rows: usize,
    /// Rows refused (see `rejected.csv`).
    pub rejected_rows: usize,
    /// The patients.
    pub cohort: Cohort,
    /// Table 6.
    pub counts: Vec<Counts>,
}

/// Loads `data` (CSV, or JSON Lines for `.jsonl` / `.ndjson`).
pub fn load(data: &Path) -> anyhow::Result<Loaded> {
    let file = std::fs::File::open(data).with_context(|| format!("opening {}", data.display()))?;
    let spinner = indicatif::ProgressBar::new_spinner();
    if !std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        spinner.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let tick = |rows: usize| {
        spinner.set_message(format!("{rows} rows read"));
        tracing::info!(rows, "evaluate: {rows} rows read");
    };
    let jsonl = data.extension().is_some_and(|e| e == "jsonl" || e == "ndjson");
    let loaded = if jsonl {
        read_json_lines(BufReader::new(file), tick)
    } else {
        read_csv(BufReader::new(file), tick).with_context(|| format!("reading {}", data.display()))?
    };
    spinner.finish_and_clear();
    Ok(loaded)
}

/// Why `evaluate` refuses a file it could read.
#[derive(Debug, thiserror::Error)]
#[error(
    "every one of the {rows} data rows was refused (first: line {first_line}: {first_reason}); see the expected format in the README; the refusals are in {rejected}"
)]
pub struct NothingAccepted {
    /// Data rows read.
    pub rows: usize,
    /// The first refusal's line.
    pub first_line: usize,
    /// Its reason.
    pub first_reason: String,
    /// Where all refusals were written.
    pub rejected: String,
}

/// Runs the evaluation and writes its files. A file none of whose rows is accepted is an error
/// (after `rejected.csv` is written), not a table of zeros.
pub fn run(data: &Path, out: &PathBuf, charts: &Charts, settings: &AdviceSettings) -> anyhow::Result<(Report, String)> {
    let loaded = load(data)?;
    if loaded.patients.is_empty() {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        write_rejected(out, &loaded)?;
        let first = loaded.rejected.first();
        return Err(NothingAccepted {
            rows: loaded.rows,
            first_line: first.map_or(0, |r| r.line),
            first_reason: first.map_or_else(|| "the file has no data rows".into(), |r| r.reason.clone()),
            rejected: out.join("rejected.csv").display().to_string(),
        }
        .into());
    }
    let chosen: Vec<_> = ["A", "B"].iter().filter_map(|id| charts.get(id)).collect();
    let bar = super::Progress::new(loaded.patients.len() as u64, "patients");
    let done = std::sync::atomic::AtomicU64::new(0);
    let judged: Vec<Judged> = loaded
        .patients
        .par_iter()
        .map(|p| {
            let j = judge_patient(p, &chosen, settings);
            bar.set(done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1);
            j
        })
        .collect::<Result<Vec<_>, _>>()?
        .into_iter()
        .flatten()
        .collect();
    bar.finish();

    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut w = csv::Writer::from_path(out.join("events.csv"))?;
    w.write_record([
        "patient_id",
        "protocol",
        "event_type",
        "event_time",
        "bg_mg_dl",
        "intervention_time",
        "i_real_u_per_h",
        "i_protocol_u_per_h",
        "i_lqg_u_per_h",
        "outcome",
        "i_risk_bounded_u_per_h",
        "outcome_risk_bounded",
        "lqg_unavailable",
        "parameter_at_bound",
    ])?;
    for j in &judged {
        let t = crate::units::rfc3339;
        w.write_record([
            j.event.patient_id.clone(),
            j.protocol.clone(),
            format!("{:?}", j.event.event_type).to_lowercase(),
            t(j.event.event_time),
            format!("{:.1}", j.event.bg_mg_dl),
            t(j.event.intervention_time),
            format!("{:.1}", j.i_real),
            format!("{:.1}", j.i_protocol),
            j.i_controller.map(|v| format!("{v:.1}")).unwrap_or_default(),
            j.outcome.map(|o| o.name().to_string()).unwrap_or_default(),
            j.i_risk_bounded.map(|v| format!("{v:.1}")).unwrap_or_default(),
            j.outcome_risk_bounded.map(|o| o.name().to_string()).unwrap_or_default(),
            j.controller_unavailable.unwrap_or_default().to_string(),
            j.parameter_at_bound.to_string(),
        ])?;
    }
    w.flush()?;
    write_rejected(out, &loaded)?;
    let ids: Vec<&str> = chosen.iter().map(|c| c.id()).collect();
    let counts = count(&judged, &ids);
    let report = Report {
        engine_version: engine_version(),
        data: data.display().to_string(),
        rows: loaded.rows,
        rejected_rows: loaded.rejected.len(),
        cohort: describe_cohort(&loaded.patients),
        counts,
    };
    std::fs::write(out.join("summary.json"), serde_json::to_string_pretty(&report)? + "\n")?;
    let mut w = csv::Writer::from_path(out.join("counts.csv"))?;
    w.write_record(["protocol", "event_type", "outcome", "events"])?;
    for c in &report.counts {
        let kind = format!("{:?}", c.event_type).to_lowercase();
        for (outcome, n) in &c.outcomes {
            w.write_record([c.protocol.as_str(), &kind, outcome, &n.to_string()])?;
        }
        for (outcome, n) in &c.outcomes_risk_bounded {
            w.write_record([c.protocol.as_str(), &kind, &format!("risk_bounded_{outcome}"), &n.to_string()])?;
        }
        for (reason, n) in &c.lqg_unavailable {
            w.write_record([c.protocol.as_str(), &kind, &format!("not_judged_{reason}"), &n.to_string()])?;
        }
        w.write_record([c.protocol.as_str(), &kind, "warning_parameter_at_bound", &c.parameter_at_bound.to_string()])?;
    }
    w.flush()?;
    let mut w = csv::Writer::from_path(out.join("cohort.csv"))?;
    w.write_record(["quantity", "mean", "sd", "min", "median", "max"])?;
    let c = &report.cohort;
    for (name, d) in [
        ("bg_measurements", c.bg_measurements),
        ("length_of_record_h", c.length_of_record_h),
        ("tube_feed_h", c.tube_feed_h),
        ("iv_insulin_h", c.iv_insulin_h),
    ] {
        if let Some(d) = d {
            w.write_record([
                name.to_string(),
                format!("{:.3}", d.mean),
                format!("{:.3}", d.sd),
                format!("{:.3}", d.min + 0.0),
                format!("{:.3}", d.median),
                format!("{:.3}", d.max),
            ])?;
        }
    }
    for (name, n) in [
        ("patients", c.patients),
        ("patients_with_events", c.patients_with_events),
        ("hypoglycaemic_events", c.hypoglycaemic_events),
        ("hyperglycaemic_events", c.hyperglycaemic_events),
    ] {
        w.write_record([name.to_string(), n.to_string(), String::new(), String::new(), String::new(), String::new()])?;
    }
    w.flush()?;
    let text = render(&report);
    Ok((report, text))
}

fn write_rejected(out: &Path, loaded: &Loaded) -> anyhow::Result<()> {
    let mut r = csv::Writer::from_path(out.join("rejected.csv"))?;
    r.write_record(["line", "reason"])?;
    for e in &loaded.rejected {
        r.write_record([e.line.to_string(), e.reason.clone()])?;
    }
    r.flush()?;
    Ok(())
}

fn describe_row(name: &str, d: Option<crate::evaluation::retrospective::summary::Describe>) -> String {
    d.map_or(format!("| {name} | — | — | — | — | — |\n"), |d| {
        // Adding 0.0 turns a -0.0 into 0.0 for printing.
        format!(
            "| {name} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} |\n",
            d.mean + 0.0,
            d.sd + 0.0,
            d.min + 0.0,
            d.median + 0.0,
            d.max + 0.0
        )
    })
}

/// The printed tables.
pub fn render(r: &Report) -> String {
    let c = &r.cohort;
    let mut s = format!(
        "{} rows read, {} refused; {} patients, {} with counted events ({} hypoglycaemic, {} hyperglycaemic)\n\n",
        r.rows, r.rejected_rows, c.patients, c.patients_with_events, c.hypoglycaemic_events, c.hyperglycaemic_events
    );
    s += "| per patient | mean | SD | min | median | max |\n|---|---|---|---|---|---|\n";
    s += &describe_row("BG measurements", c.bg_measurements);
    s += &describe_row("length of record (h)", c.length_of_record_h);
    s += &describe_row("tube feed (h)", c.tube_feed_h);
    s += &describe_row("IV insulin (h)", c.iv_insulin_h);
    s += "\n";
    s += &table6(&r.counts);
    let third = table6_risk_bounded(&r.counts);
    if !third.is_empty() {
        s += "\nThe risk-bounded LQG as a third column (same events, `I_lqg` replaced by its rate):\n\n";
        s += &third;
    }
    for k in &r.counts {
        if !k.lqg_unavailable.is_empty() {
            s += &format!(
                "\nnot judged ({} vs {:?}): LQG unavailable {:?}",
                k.protocol, k.event_type, k.lqg_unavailable
            );
        }
    }
    s
}
