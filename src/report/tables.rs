//! Text tables for the terminal and the README.

use crate::evaluation::stats::PairedTest;
use crate::evaluation::trial_summary::ProtocolSummary;

/// A p-value as text; below double precision it is "< 1e-15", not 0.
pub fn p(value: f64) -> String {
    if value < 1e-15 { "< 1e-15".to_string() } else { format!("{value:.2e}") }
}

fn ci(t: &PairedTest) -> String {
    format!("[{:.1}, {:.1}]", t.ci95_low, t.ci95_high)
}

/// A row of Table 4: name, which test, which of the paper's CIs.
type Row = (&'static str, fn(&ProtocolSummary) -> &PairedTest, usize);

/// The paper's Table 4 with ours beside it (Markdown).
pub fn table4(summaries: &[ProtocolSummary]) -> String {
    let mut out = String::from("| LQG minus protocol, 95% CI (mg/dL) |");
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
            let pv = p(pick(s).p_value);
            let shown = if pv.starts_with('<') { format!("p {pv}") } else { format!("p = {pv}") };
            out += &format!(" {} ({shown}) | {paper} |", ci(pick(s)));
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
        for (arm, r) in [("protocol", &s.protocol_arm), ("LQG", &s.lqg_arm)] {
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
        for (name, t) in [("minimum", &s.minimum), ("maximum", &s.maximum), ("mean", &s.mean)] {
            out += &format!(
                "| {} | {name} | {:+.2} | {} | {:.2} |\n",
                s.protocol,
                t.mean,
                p(t.p_value),
                t.ks_normality_p_value
            );
        }
    }
    out
}
