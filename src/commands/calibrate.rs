//! `glycemic-cds calibrate`: the drift of insulin sensitivity learned from (window, next BG)
//! pairs (`risk-aware.md` R3), from a file of windows (`simulate --write-windows` writes one)
//! or from the audit log's own recommendations. Prints the assessment before and after and
//! writes a settings file for `--risk-settings`.

use std::io::BufRead;
use std::path::Path;

use anyhow::Context;
use serde::Serialize;

use crate::advice::{AdviceSettings, engine_version};
use crate::control::recalibration::{MAX_FITTED_SLOPE, MIN_SLOPE_EVENTS};
use crate::control::{Provenance, RiskSettingsFile, SETTINGS_FORMAT};
use crate::evaluation::calibration::{
    Assessment, Calibration, CandidateReport, ReliabilityRow, Spread, WHOLE_FIT_OMEGAS, WHOLE_FIT_SCALES, calibrate,
    measure_candidates,
};
use crate::protocol::Charts;
use crate::service::Kind;
use crate::window::{Window, parse_request};
use crate::wire::RecommendationRecord;

/// Where the pairs come from.
#[derive(Debug, Clone)]
pub enum Source<'a> {
    /// A JSON Lines file of native windows.
    Windows(&'a Path),
    /// The audit log at this database URL: every recommendation's window.
    AuditLog(&'a str),
}

/// The windows of a JSON Lines file of native window requests; a refused line stops with its
/// line number and the first issue.
pub fn read_windows(path: &Path, charts: &Charts) -> anyhow::Result<Vec<Window>> {
    let file = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut out = Vec::new();
    for (k, line) in std::io::BufReader::new(file).lines().enumerate() {
        let line = line.with_context(|| format!("reading {}", path.display()))?;
        if line.trim().is_empty() {
            continue;
        }
        let window = parse_request(line.as_bytes())
            .and_then(|r| Window::from_request(r, charts))
            .map_err(|e| anyhow::anyhow!("{} line {}: {}", path.display(), k + 1, e))?;
        out.push(window);
    }
    Ok(out)
}

/// The windows of every recommendation in the audit log, in the log's order, and how many
/// records were not recommendations with a readable window.
pub async fn audit_windows(database: &str) -> anyhow::Result<(Vec<Window>, usize)> {
    let admin = super::audit::open(database).await?;
    let (mut windows, mut skipped) = (Vec::new(), 0);
    // The chain's content is `{"sequence": n, "record": ...}`.
    #[derive(serde::Deserialize)]
    struct Content {
        record: serde_json::Value,
    }
    let read = admin.each_row(|r| -> anyhow::Result<()> {
        let Some(record) = serde_json::from_str::<Content>(&r.content)
            .ok()
            .map(|c| c.record)
            .filter(|c| c["kind"] == Kind::Recommendation.as_str())
        else {
            return Ok(());
        };
        match serde_json::from_value::<RecommendationRecord>(record)
            .ok()
            .and_then(|rec| crate::service::stored_window(&rec).ok())
        {
            Some(w) => windows.push(w),
            None => skipped += 1,
        }
        Ok(())
    });
    let read = read.await;
    admin.close().await;
    read?;
    Ok((windows, skipped))
}

#[derive(Serialize)]
struct Measured<'a> {
    before: &'a Assessment,
    spread_only: &'a Assessment,
    after: &'a Assessment,
    counts: crate::evaluation::calibration::PairCounts,
}

/// Calibrates on `windows` and returns the settings file (provenance dated `created`) and the
/// report printed; with `candidates`, the report ends with the measurement of the candidate
/// mean corrections (which change nothing in the file); with `cases`, each pair's model
/// chances and outcome are written there as CSV ([`cases_csv`]).
pub fn run(
    windows: &[Window],
    source: &str,
    charts: &Charts,
    settings: &AdviceSettings,
    created: &str,
    candidates: bool,
    cases: Option<&Path>,
) -> anyhow::Result<(RiskSettingsFile, String)> {
    let c = calibrate(windows, charts, settings);
    anyhow::ensure!(
        c.counts.pairs >= 30,
        "only {} (window, next BG) pair(s) from {} window(s) of {} patient(s): at least 30 are needed",
        c.counts.pairs,
        c.counts.windows,
        c.counts.patients
    );
    let file = RiskSettingsFile {
        format: SETTINGS_FORMAT.into(),
        risk: c.after,
        provenance: Provenance {
            source: source.into(),
            pairs: c.counts.pairs,
            patients: c.counts.patients,
            created: created.into(),
            engine_version: engine_version(),
        },
        calibration: serde_json::to_value(Measured {
            before: &c.assessment_before,
            spread_only: &c.assessment_spread,
            after: &c.assessment_after,
            counts: c.counts,
        })
        .ok(),
    };
    if let Some(path) = cases {
        std::fs::write(path, cases_csv(&c)).with_context(|| format!("writing {}", path.display()))?;
    }
    let mut text = report(&c);
    if candidates {
        text += &candidate_table(&measure_candidates(&c.pairs, c.before.effective_age_h));
    }
    Ok((file, text))
}

/// Each pair's model chances of a reading below 70 and below 80 mg/dL (before any
/// recalibration) under the settings in force and under the fitted spread, and whether the
/// reading fell below each: the cases a recalibration is fitted on, for a reader who wants to
/// fit or check one another way. Figures and outcomes only: no patient, time or value, and
/// the rows sorted by the fitted figures, so that their order keeps no patient's course.
pub fn cases_csv(c: &Calibration) -> String {
    let (before, fitted) = (Spread::of(&c.before), Spread::of(&c.after));
    let mut rows: Vec<([f64; 4], [u8; 2])> = c
        .pairs
        .iter()
        .map(|p| {
            let y = |limit: f64| u8::from(p.measured_mg_dl < limit);
            (
                [p.figure(70.0, before), p.figure(80.0, before), p.figure(70.0, fitted), p.figure(80.0, fitted)],
                [y(70.0), y(80.0)],
            )
        })
        .collect();
    rows.sort_by(|a, b| {
        a.0[3].total_cmp(&b.0[3]).then(a.0[2].total_cmp(&b.0[2])).then(a.0[1].total_cmp(&b.0[1])).then(a.1.cmp(&b.1))
    });
    let mut out = String::from("p70_before,p80_before,p70_fitted,p80_fitted,below_70,below_80\n");
    for ([a, b, c, d], [y70, y80]) in rows {
        out += &format!("{a:e},{b:e},{c:e},{d:e},{y70},{y80}\n");
    }
    out
}

/// The candidates' table: parameter, spread, fit, and the top two deciles of each reliability
/// table with the count of deciles outside.
fn candidate_table(reports: &[CandidateReport]) -> String {
    let mut out = String::from(
        "\nCandidate mean corrections (measured for a decision on R4; the controller uses none of them; \
         fitted and assessed on these pairs):\n\n\
         | correction | parameter | omega | kappa | mean log-likelihood | KS statistic | PIT top tenth | \
         P(<70) decile 10: predicted / observed (interval) | P(<80) decile 9 | P(<80) decile 10 | deciles outside (70 / 80) |\n\
         |---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    let cell = |r: &ReliabilityRow| {
        format!(
            "{:.4} / {:.4} ({:.4}-{:.4}){}",
            r.predicted,
            r.observed,
            r.interval.0,
            r.interval.1,
            if r.inside() { "" } else { " out" }
        )
    };
    for c in reports {
        let a = &c.assessment;
        let (Some(d70), Some(d9), Some(d10)) =
            (a.reliability_70.last(), a.reliability_80.iter().rev().nth(1), a.reliability_80.last())
        else {
            continue;
        };
        out += &format!(
            "| {} | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} | {:.3} | {} | {} | {} | {} / {} |\n",
            c.correction.label(),
            c.parameter,
            a.omega_per_sqrt_h,
            a.se_scale,
            a.mean_log_likelihood,
            a.ks_statistic,
            a.pit_histogram[9],
            cell(d70),
            cell(d9),
            cell(d10),
            c.outside.0,
            c.outside.1
        );
    }
    out
}

/// The text `calibrate` prints.
pub fn report(c: &Calibration) -> String {
    let k = &c.counts;
    let mut out = format!(
        "{} window(s) of {} patient(s): {} pair(s); {} without a next reading within {} h, {} without model advice\n\n",
        k.windows,
        k.patients,
        k.pairs,
        k.no_next_reading,
        crate::evaluation::calibration::MAX_PAIR_GAP_H,
        k.no_advice
    );
    out += "| | omega (per sqrt h) | kappa (share of se^2) | whole fit's covariance share | mean log-likelihood | KS statistic | KS p-value | PIT histogram (tenths) |\n|---|---|---|---|---|---|---|---|\n";
    for (name, a) in [("before", &c.assessment_before), ("after", &c.assessment_after)] {
        let hist: Vec<String> = a.pit_histogram.iter().map(|h| format!("{:.3}", h)).collect();
        out += &format!(
            "| {name} | {:.4} | {:.4} | {} | {:.4} | {:.4} | {:.3} | {} |\n",
            a.omega_per_sqrt_h,
            a.se_scale,
            a.covariance_scale.map_or_else(|| "-".to_string(), |k| format!("{k:.2}")),
            a.mean_log_likelihood,
            a.ks_statistic,
            a.ks_p_value,
            hist.join(" ")
        );
    }
    if c.before.spread != crate::control::SpreadMethod::BetaOnly {
        let without = c.pairs.iter().filter(|p| !p.has_whole_fit()).count();
        let list = |v: &[f64]| v.iter().map(|x| format!("{x}")).collect::<Vec<_>>().join(", ");
        out += &format!(
            "\nThe settings carry the whole fit's spread: omega and the share of its posterior covariance were chosen \
             by the predictive log-likelihood of the whole fit's forecast on a grid (omega {}; share {}; and the \
             settings' own); kappa belongs to the beta-only spread and is kept. The log-likelihood, PIT and \
             reliability tables are of the whole fit's forecast{}.\n",
            list(&WHOLE_FIT_OMEGAS),
            list(&WHOLE_FIT_SCALES),
            if without > 0 {
                format!(", except on {without} pair(s) whose decision had none (scored by the beta-only mixture)")
            } else {
                String::new()
            }
        );
        let unscored = c.whole_fit_unscored;
        if unscored > 0 {
            out += &format!(
                "{unscored} pair(s) had a score that is not a number at some spread of the grid and were left out of the choice.\n"
            );
        }
        let (w, k) = (c.after.omega_per_sqrt_h, c.after.covariance_scale);
        let on_edge = |x: f64, grid: &[f64]| {
            grid.first().is_some_and(|g| (g - x).abs() < 1e-12) || grid.last().is_some_and(|g| (g - x).abs() < 1e-12)
        };
        let edges: Vec<&str> =
            [(on_edge(w, &WHOLE_FIT_OMEGAS) && w > 0.0, "omega"), (on_edge(k, &WHOLE_FIT_SCALES), "the share")]
                .into_iter()
                .filter_map(|(edge, name)| edge.then_some(name))
                .collect();
        if !edges.is_empty() {
            out += &format!(
                "The chosen {} lies on the grid's edge: the best spread may lie beyond it, and the figures may still \
                 under-state (read the reliability tables).\n",
                edges.join(" and ")
            );
        }
    }
    let mut shown = vec![("before", &c.assessment_before)];
    if c.assessment_after.recalibrated {
        shown.push(("with the fitted spread alone", &c.assessment_spread));
    }
    shown.push(("after", &c.assessment_after));
    for &(name, a) in &shown {
        for (limit, rows) in [(70, &a.reliability_70), (80, &a.reliability_80)] {
            let spread = match a.covariance_scale {
                Some(k) => format!("omega {:.4}, share of the whole fit's covariance {k}", a.omega_per_sqrt_h),
                None => format!("omega {:.4}, kappa {:.4}", a.omega_per_sqrt_h, a.se_scale),
            };
            out += &format!(
                "\nReliability of P(BG < {limit}) at the next reading, {name} ({spread}{}):\n\n",
                if a.recalibrated { ", through the recalibration" } else { "" }
            );
            out += &table(rows);
        }
    }
    out += &one_sided_table(c, &shown);
    out
}

/// R11's aim, the means R12 compares, and the recalibration written.
fn one_sided_table(c: &Calibration, shown: &[(&str, &Assessment)]) -> String {
    let min = crate::evaluation::calibration::MIN_DECILE_CASES;
    let mut out = format!(
        "\nR11 (in every decile with at least {min} pairs the observed share is at most the upper end of the \
         predicted's 95% interval, and the top decile predicts at most 2x the observed + 0.005) and the mean \
         shown figure against the observed share (R12):\n\n\
         | | P(BG < 70) | P(BG < 80) | P(BG < 70): mean shown / observed | P(BG < 80): mean shown / observed |\n\
         |---|---|---|---|---|\n"
    );
    let word = |ok: bool| if ok { "meets" } else { "misses" };
    for &(name, a) in shown {
        let [ok70, ok80] = a.one_sided(min);
        out += &format!(
            "| {name} | {} | {} | {:.4} / {:.4} | {:.4} / {:.4} |\n",
            word(ok70),
            word(ok80),
            a.mean_predicted[0],
            a.observed[0],
            a.mean_predicted[1],
            a.observed[1]
        );
    }
    out += "\nRecalibration written: ";
    match &c.after.recalibration {
        None => {
            out += "none (the fitted spread alone meets R11 and R12 on these pairs, or no increasing map could be confirmed).\n"
        }
        Some(r) => {
            out += "a logistic on the logit of each figure that missed, applied at its upper 90% band:\n\n";
            for (name, m) in [("P(BG < 70)", &r.below_70), ("P(BG < 80)", &r.below_80)] {
                match m {
                    Some(m) => {
                        let slope = if m.events < MIN_SLOPE_EVENTS {
                            format!("slope held at 1 (fewer than {MIN_SLOPE_EVENTS} lows: the odds scaled)")
                        } else if (m.slope - MAX_FITTED_SLOPE).abs() < 1e-12 {
                            format!(
                                "slope {:.3} (se {:.3}; a steeper fit held at {MAX_FITTED_SLOPE}: a map never stretches the figures)",
                                m.slope,
                                m.covariance[2].sqrt()
                            )
                        } else {
                            format!("slope {:.3} (se {:.3})", m.slope, m.covariance[2].sqrt())
                        };
                        out += &format!(
                            "- {name}: intercept {:.3} (se {:.3}), {slope}, from {} pairs with {} below\n",
                            m.intercept,
                            m.covariance[0].sqrt(),
                            m.pairs,
                            m.events
                        )
                    }
                    None => out += &format!("- {name}: none\n"),
                }
            }
        }
    }
    out
}

fn table(rows: &[ReliabilityRow]) -> String {
    let mut out =
        String::from("| decile | n | predicted | observed | 95% interval | inside |\n|---|---|---|---|---|---|\n");
    for (k, r) in rows.iter().enumerate() {
        out += &format!(
            "| {} | {} | {:.4} | {:.4} | {:.4}-{:.4} | {} |\n",
            k + 1,
            r.n,
            r.predicted,
            r.observed,
            r.interval.0,
            r.interval.1,
            if r.inside() { "yes" } else { "no" }
        );
    }
    out
}
