//! Text tables for the terminal and the README.

use crate::control::ControllerKind;
use crate::evaluation::stats::PairedTest;
use crate::evaluation::trial_summary::{ArmRegions, ControllerSummary, ProtocolSummary};

/// A p-value as text; below double precision it is "< 1e-15", not 0.
pub fn p(value: f64) -> String {
    if value < 1e-15 { "< 1e-15".to_string() } else { format!("{value:.2e}") }
}

fn ci(t: &PairedTest) -> String {
    format!("[{:.1}, {:.1}]", t.ci95_low, t.ci95_high)
}

/// A row of Table 4: name, which test, which of the paper's CIs.
type Row = (&'static str, fn(&ControllerSummary) -> &PairedTest, usize);

/// The paper's Table 4 with ours beside it, one table per controller arm (Markdown).
pub fn table4(summaries: &[ProtocolSummary]) -> String {
    let controllers: Vec<ControllerKind> =
        summaries.first().map(|s| s.controllers.iter().map(|c| c.controller).collect()).unwrap_or_default();
    controllers.iter().map(|&c| table4_of(summaries, c)).collect::<Vec<_>>().join("\n")
}

fn table4_of(summaries: &[ProtocolSummary], controller: ControllerKind) -> String {
    fn arm(s: &ProtocolSummary, controller: ControllerKind) -> Option<&ControllerSummary> {
        s.controllers.iter().find(|c| c.controller == controller)
    }
    let mut out = format!("| {} minus protocol, 95% CI (mg/dL) |", controller.label());
    for s in summaries {
        out += &format!(" ours vs {} | paper vs {} |", s.protocol, s.protocol);
    }
    out += "\n|---|";
    out += &"---|---|".repeat(summaries.len());
    out += "\n";
    let rows: [Row; 3] =
        [("minimum BG", |s| &s.minimum, 0), ("maximum BG", |s| &s.maximum, 1), ("mean BG", |s| &s.mean, 2)];
    for (name, pick, k) in rows {
        out += &format!("| {name} |");
        for s in summaries {
            let paper = s.paper_ci95.map_or("—".to_string(), |p| format!("[{:.1}, {:.1}]", p[k].0, p[k].1));
            let Some(c) = arm(s, controller) else {
                out += &format!(" — | {paper} |");
                continue;
            };
            let pv = p(pick(c).p_value);
            let shown = if pv.starts_with('<') { format!("p {pv}") } else { format!("p = {pv}") };
            out += &format!(" {} ({shown}) | {paper} |", ci(pick(c)));
        }
        out += "\n";
    }
    out
}

/// Lowest and highest BG, region counts and fallbacks, per chart and arm (Markdown).
pub fn safety(summaries: &[ProtocolSummary]) -> String {
    let mut out = String::from(
        "| chart | arm | lowest BG | highest BG | patients with min < 70 | with max > 250 | mean in target | BG values in target | interventions | dextrose doses |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for s in summaries {
        let arms = std::iter::once(("protocol", &s.protocol_arm))
            .chain(s.controllers.iter().map(|c| (c.controller.label(), &c.regions)));
        for (arm, r) in arms {
            let below70 = r.minimum["moderate_hypoglycaemia"] + r.minimum["severe_hypoglycaemia"];
            let above250 = r.maximum["moderate_hyperglycaemia"] + r.maximum["severe_hyperglycaemia"];
            out += &format!(
                "| {} | {arm} | {:.1} | {:.1} | {below70} | {above250} | {} | {:.1}% | {} | {} |\n",
                s.protocol,
                r.lowest_mg_dl,
                r.highest_mg_dl,
                r.mean["target"],
                100.0 * r.all_bg_share["target"],
                r.interventions,
                r.dextrose_doses
            );
        }
    }
    out
}

/// Normality and t-test p-values (Markdown).
pub fn tests(summaries: &[ProtocolSummary]) -> String {
    let mut out = String::from(
        "| chart | statistic | mean difference | paired t p-value | KS normality p-value |\n|---|---|---|---|---|\n",
    );
    for s in summaries {
        for c in &s.controllers {
            // The paper's controller keeps the historical row names.
            let suffix = if c.controller == ControllerKind::Paper {
                String::new()
            } else {
                format!(" ({})", c.controller.label())
            };
            for (name, t) in [("minimum", &c.minimum), ("maximum", &c.maximum), ("mean", &c.mean)] {
                out += &format!(
                    "| {} | {name}{suffix} | {:+.2} | {} | {:.2} |\n",
                    s.protocol,
                    t.mean,
                    p(t.p_value),
                    t.ks_normality_p_value
                );
            }
        }
    }
    out
}

/// The arms side by side on the measures of `spec/risk-aware.md` (Markdown).
pub fn arms(summaries: &[ProtocolSummary]) -> String {
    let mut out = String::from(
        "| chart | arm | patients with a BG < 70 | BG < 80 | lowest BG | highest BG | mean BG | BG in target | BG checks per patient-day | min, max, mean vs chart: 95% CI (mg/dL) |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    let row = |chart: &str, arm: &str, r: &ArmRegions, vs: String| {
        format!(
            "| {chart} | {arm} | {} | {:.1}% | {:.1} | {:.1} | {:.1} | {:.1}% | {:.1} | {vs} |\n",
            r.patients_below_70,
            100.0 * r.share_below_80,
            r.lowest_mg_dl,
            r.highest_mg_dl,
            r.mean_bg_mg_dl,
            100.0 * r.all_bg_share["target"],
            r.checks_per_patient_day
        )
    };
    for s in summaries {
        out += &row(&s.protocol, "protocol", &s.protocol_arm, "—".into());
        for c in &s.controllers {
            let vs = format!("{}, {}, {}", ci(&c.minimum), ci(&c.maximum), ci(&c.mean));
            out += &row(&s.protocol, c.controller.label(), &c.regions, vs);
        }
    }
    out
}

/// The calibration of each controller arm's forecasts: the share of next measurements inside
/// the 5-95% band, and the reliability of the predicted chance of BG < 80 (Markdown).
pub fn calibration(summaries: &[ProtocolSummary]) -> String {
    let mut out = String::from(
        "| chart | arm | forecasts | fits with a parameter at a bound | next BG inside the 5-95% band | reliability of P(BG < 80 before the next check), by decile: predicted / observed |\n|---|---|---|---|---|---|\n",
    );
    for s in summaries {
        for c in &s.controllers {
            let at_bound = format!(
                "{} of {} ({:.1}%)",
                c.fits_at_bound,
                c.fits,
                100.0 * c.fits_at_bound as f64 / c.fits.max(1) as f64
            );
            let rows = [(c.controller.label().to_string(), &c.calibration, at_bound)].into_iter().chain(
                (c.short_windows.forecasts > 0)
                    .then(|| (format!("{}, windows under 20 h", c.controller.label()), &c.short_windows, "—".into())),
            );
            for (arm, k, at_bound) in rows {
                let bins: Vec<String> =
                    k.reliability.iter().map(|b| format!("{:.3} / {:.3}", b.predicted, b.observed)).collect();
                out += &format!(
                    "| {} | {arm} | {} | {at_bound} | {:.1}% | {} |\n",
                    s.protocol,
                    k.forecasts,
                    100.0 * k.inside_5_95,
                    bins.join("; ")
                );
            }
        }
    }
    out
}
