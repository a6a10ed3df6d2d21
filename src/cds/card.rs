//! The CDS Hooks card built from a stored recommendation: the summary a nurse reads first, the
//! indicator, and the detail, in the words of `spec/clinical-safety.md` S4 and S9.

use serde_json::Value;
use time::OffsetDateTime;

use super::{MAX_SUMMARY_CHARS, suggestion_uuid, with_rate};
use crate::local_time::WardZone;
use crate::protocol::D50_ML_PER_G;
use crate::wire::{LqgSection, Recommendation, RecommendationResponse};
use crate::wording::Wording;

/// What the card needs beside the recommendation.
#[derive(Debug, Clone, PartialEq)]
pub struct CardFacts {
    /// The latest BG (mg/dL) and its time.
    pub latest_bg: Option<(f64, OffsetDateTime)>,
    /// The time of the window's first BG.
    pub first_bg_at: Option<OffsetDateTime>,
    /// Glucose values, insulin changes and feed changes read.
    pub counts: (usize, usize, usize),
    /// The service's version text for `source.label`.
    pub version: String,
    /// The clinician page of the recommendation, when there is one.
    pub link: Option<String>,
    /// The patient the call was about (`context.patientId`).
    pub patient_id: String,
    /// How late a check may come and still be covered by the risk figures (min).
    pub late_margin_min: f64,
    /// The rate in force and the lowest and highest BG of the last 8 h, when that rate has held
    /// for 8 h and the readings reach back that far (S8).
    pub steady_8h: Option<Steady>,
}

/// A rate that held for the last 8 h, and the BG range over them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Steady {
    /// The rate (U/h).
    pub rate_u_per_h: f64,
    /// Lowest BG (mg/dL).
    pub low_mg_dl: f64,
    /// Highest BG (mg/dL).
    pub high_mg_dl: f64,
}

/// An order-sign call's draft insulin order: the resource, and its rate when it can be read.
#[derive(Debug, Clone, PartialEq)]
pub struct DraftOrder {
    /// The draft `MedicationRequest`.
    pub resource: Value,
    /// Its rate (U/h), or why it cannot be read.
    pub rate_u_per_h: Result<f64, String>,
}

/// The order differs from the advice when the rates differ by more than this (U/h) ...
pub const ORDER_DIFFERS_U_PER_H: f64 = 1.0;
/// ... and by more than this share of the advised rate.
pub const ORDER_DIFFERS_SHARE: f64 = 0.25;
/// An ordered rate whose chance of BG < 70 mg/dL before the next check is above this makes
/// the card `critical`.
pub const ORDER_CRITICAL_P_BELOW_70: f64 = 0.05;
/// Warnings that make the model's advice "limited": the card is then a `warning`.
pub const LIMITING_WARNINGS: [&str; 12] = [
    "short_window",
    "bg_fell_faster_than_model",
    "parameter_at_bound",
    "confirm_latest_reading",
    "reading_excluded",
    "stale_glucose",
    "persistent_hyperglycaemia",
    "carbohydrate_stopped",
    "insulin_interrupted",
    "simultaneous_records",
    "high_need",
    "basal_glucose_rose",
];
/// Warnings a nurse reads before the advice: what to check first.
pub const CHECK_FIRST_WARNINGS: [&str; 11] = [
    "confirm_insulin_rate",
    "confirm_nutrition_rate",
    "confirm_dextrose_rate",
    "stale_glucose",
    "persistent_hyperglycaemia",
    "insulin_interrupted",
    "carbohydrate_stopped",
    "simultaneous_records",
    "confirm_latest_reading",
    "reading_excluded",
    "high_need",
];
/// Warnings whose first sentence opens the card's summary: a record to check, a reading to
/// take, a physician to call, before any rate.
pub const FIRST_WORDS_WARNINGS: [&str; 5] = [
    "confirm_insulin_rate",
    "confirm_nutrition_rate",
    "confirm_dextrose_rate",
    "stale_glucose",
    "persistent_hyperglycaemia",
];
/// Warnings that make the card `critical`: a charted rate that cannot be right.
pub const CRITICAL_WARNINGS: [&str; 3] = ["confirm_insulin_rate", "confirm_nutrition_rate", "confirm_dextrose_rate"];
/// Guards that make the card a `warning`: the model is held back by a recent low.
pub const LIMITING_GUARDS: [&str; 1] = ["recent_low"];
/// Words a nurse's surface never shows (S9); they belong in the page's folded "Model details".
pub const MODEL_JARGON: [&str; 14] = [
    "LQG",
    "lqg",
    "risk-bounded",
    "paper's controller",
    "gamma",
    "sigma",
    "beta",
    "Gain",
    "gain K",
    "G_b",
    "u_max",
    "u_eq",
    "kappa",
    "omega",
];

/// How a card is marked (S4, S8): `critical` for a BG below 70, a chart that stops or holds the
/// insulin or gives dextrose, or an ordered rate with a high risk (unless the order keeps a rate
/// that held BG in the target range for 8 h); `warning` when the model is unavailable or
/// limited, held back by a recent low, the physician is to be called, or the order differs
/// from the advice; `info` for routine advice (also when a bound merely shaped the rate).
pub fn indicator(
    r: &Recommendation,
    latest_bg_mg_dl: Option<f64>,
    order_readable: bool,
    order_keeps_steady_rate: bool,
) -> &'static str {
    let advised = advised_rate(r);
    let order_risky =
        r.order.and_then(|o| o.risk).is_some_and(|k| k.p_below_70_before_next_check > ORDER_CRITICAL_P_BELOW_70)
            && !order_keeps_steady_rate;
    let chart_acts = r.protocol.dextrose_g.is_some() || r.protocol.hold.is_some();
    let record_in_doubt = r.warnings.iter().any(|w| CRITICAL_WARNINGS.contains(&w.code.as_str()));
    if latest_bg_mg_dl.is_some_and(|g| g < 70.0) || chart_acts || order_risky || record_in_doubt {
        return "critical";
    }
    let unavailable = matches!(r.lqg, LqgSection::Unavailable { .. });
    let limited = r.warnings.iter().any(|w| LIMITING_WARNINGS.contains(&w.code.as_str()))
        || r.guard_codes().any(|c| LIMITING_GUARDS.contains(&c));
    let differs = r.order.is_some_and(|o| order_differs(o.rate_u_per_h, advised.0));
    if unavailable || limited || differs || !order_readable || r.protocol.call_physician { "warning" } else { "info" }
}

/// True when an ordered rate differs from the advised one by more than 1 U/h and 25%.
pub fn order_differs(ordered: f64, advised: f64) -> bool {
    let gap = (ordered - advised).abs();
    gap > ORDER_DIFFERS_U_PER_H && gap > ORDER_DIFFERS_SHARE * advised
}

/// The rate the card advises: the model's, or the chart's when the model is unavailable, with
/// its source's name.
fn advised_rate(r: &Recommendation) -> (f64, &'static str) {
    match &r.lqg {
        LqgSection::Available { rate_u_per_h, .. } => (*rate_u_per_h, "model"),
        LqgSection::Unavailable { .. } => (r.protocol.rate_u_per_h, "chart"),
    }
}

fn percent(p: f64) -> String {
    format!("{:.1}%", 100.0 * p)
}

/// The card for a recommendation: summary, indicator, detail, and for order-sign a suggestion
/// updating the draft MedicationRequest to the advised rate. Every time is on the ward's clock,
/// every BG in the unit the window was sent in (S9); the chart's whole action is said in words
/// (S4); no model jargon. Empty optional fields are omitted.
pub fn card(r: &RecommendationResponse, facts: &CardFacts, zone: &WardZone, order: Option<&DraftOrder>) -> Card {
    let rec = &r.recommendation;
    let w = Wording::new(zone, rec.decision_time, rec.glucose_unit_sent.unwrap_or_default());
    let p = &rec.protocol;
    let chart = p.rate_u_per_h;
    let chart_next = zone.clock(p.next_check_at);
    let model_next = match &rec.lqg {
        LqgSection::Available { next_check_at: Some(t), .. } => Some(*t),
        _ => None,
    };
    let action = p.action.clone().unwrap_or_else(|| format!("Set the insulin to {chart:.1} U/h."));
    // "From the last 3 h": the hours from the first BG to the decision, said when the data do
    // not reach back most of the 24 h (an hourly BG from 23 h before is a whole day's data).
    let reach_h = facts.first_bg_at.map(|t| (rec.decision_time - t).as_seconds_f64() / 3600.0);
    let data = reach_h.filter(|h| *h < 23.0).map(|h| format!("; from the last {} of data", hours_text(h)));
    let (advised, source) = advised_rate(rec);
    let chart_acts = p.dextrose_g.is_some() || p.hold.is_some();
    let mut summary = match (&rec.lqg, order.map(|o| &o.rate_u_per_h)) {
        (LqgSection::Available { .. }, Some(Ok(o))) => format!(
            "Ordered {o:.1} U/h - model advice {advised:.1} U/h; chart advice {chart:.1} U/h; next BG {}",
            model_next.map_or(chart_next.clone(), |t| zone.clock(t))
        ),
        (LqgSection::Unavailable { .. }, Some(Ok(o))) => {
            format!("Ordered {o:.1} U/h - chart advice {chart:.1} U/h (no model advice); next BG {chart_next}")
        }
        (_, Some(Err(_))) => {
            format!("Order's rate unreadable - {source} advice {advised:.1} U/h; next BG {chart_next}")
        }
        (_, None) if chart_acts => format!("Chart {}: {action}", p.id),
        (LqgSection::Available { rate_u_per_h, .. }, None) => format!(
            "Model advice {rate_u_per_h:.1} U/h, next BG {} - chart advice {chart:.1} U/h, next BG {chart_next}",
            model_next.map_or(chart_next.clone(), |t| zone.clock(t))
        ),
        (LqgSection::Unavailable { reason, .. }, None) => {
            format!("Chart advice {chart:.1} U/h, next BG {chart_next} (no model advice: {})", reason.replace('_', " "))
        }
    };
    summary += data.as_deref().unwrap_or("");
    // A record to check, a reading to take, a physician to call: said before any rate.
    let first: Vec<&str> = rec
        .warnings
        .iter()
        .filter(|x| FIRST_WORDS_WARNINGS.contains(&x.code.as_str()))
        .map(|x| x.message.split(". ").next().unwrap_or(&x.message))
        .collect();
    if !first.is_empty() {
        summary = format!("{}. {summary}", first.join(". "));
    }
    if summary.chars().count() > MAX_SUMMARY_CHARS {
        summary = summary.chars().take(MAX_SUMMARY_CHARS - 1).collect::<String>() + "…";
    }
    let keeps_steady = match (order, facts.steady_8h) {
        (Some(DraftOrder { rate_u_per_h: Ok(o), .. }), Some(s)) => {
            (o - s.rate_u_per_h).abs() < 0.05
                && s.low_mg_dl >= p.target_mg_dl.low
                && s.high_mg_dl <= p.target_mg_dl.high
        }
        _ => false,
    };
    let indicator =
        indicator(rec, facts.latest_bg.map(|b| b.0), order.is_none_or(|o| o.rate_u_per_h.is_ok()), keeps_steady);
    let mut detail =
        format!("**Chart advice** (chart {} version {}). {action} _Rule: {}._\n\n", p.id, p.version, p.rule);
    match &rec.lqg {
        LqgSection::Available { rate_u_per_h, guards, .. } => {
            detail += &format!(
                "**Model advice.** {rate_u_per_h:.1} U/h; next BG check {}.",
                model_next.map_or(chart_next.clone(), |t| zone.clock(t))
            );
            let clinical: Vec<&str> = guards
                .iter()
                .filter(|g| CLINICAL_GUARDS.contains(&g.code.as_str()))
                .map(|g| g.message.as_str())
                .collect();
            if !clinical.is_empty() {
                detail += &format!(" Why: {}.", clinical.join("; "));
            }
            if let Some(d) = p.dextrose_g {
                detail += &format!(" Give the chart's {} g D50 ({:.0} mL).", d, d * D50_ML_PER_G);
            }
            detail += "\n\n";
        }
        LqgSection::Unavailable { message, .. } => detail += &format!("**No model advice.** {message}\n\n"),
    }
    let check_first: Vec<&str> = rec
        .warnings
        .iter()
        .filter(|x| CHECK_FIRST_WARNINGS.contains(&x.code.as_str()))
        .map(|x| x.message.as_str())
        .collect();
    if !check_first.is_empty() {
        detail += &format!("**Check first.** {}.\n\n", check_first.join("; "));
    }
    if let Some(o) = order {
        detail += &match (&o.rate_u_per_h, rec.order) {
            (Ok(rate), Some(section)) => {
                let verdict = if order_differs(*rate, advised) {
                    format!(
                        "differs from the {source}'s {advised:.1} U/h by more than {ORDER_DIFFERS_U_PER_H:.0} U/h and {:.0}%",
                        ORDER_DIFFERS_SHARE * 100.0
                    )
                } else {
                    format!("is close to the {source}'s {advised:.1} U/h")
                };
                let risk = section.risk.map_or(String::new(), |k| {
                    format!(
                        "; its chance of BG below {} before the next check is {}",
                        w.bg(70.0),
                        percent(k.p_below_70_before_next_check)
                    )
                });
                let steady =
                    if keeps_steady { "; it keeps the rate that held BG in the chart's range for 8 h" } else { "" };
                format!("**Order being signed.** {rate:.1} U/h, which {verdict}{risk}{steady}.\n\n")
            }
            (Err(why), _) => {
                format!("**Order being signed.** Its rate could not be read ({why}): check it by hand.\n\n")
            }
            _ => String::new(),
        };
    }
    if let LqgSection::Available { risk: Some(k), .. } = &rec.lqg {
        let model_at = model_next.map_or(chart_next.clone(), |t| zone.clock(t));
        // What each advice's next reading can confirm first (R4), then the largest chance
        // before it.
        if let (Some(a), Some(b), Some(c), Some(d)) = (
            k.lqg.p_below_70_at_next_check,
            k.protocol.p_below_70_at_next_check,
            k.lqg.p_below_80_at_next_check,
            k.protocol.p_below_80_at_next_check,
        ) {
            detail += &format!(
                "**Risk at each advice's next check.** Chance of BG below {}: {} at the model's rate by its check ({model_at}), {} at the chart's by its check ({chart_next}); below {}: {} and {}.\n\n",
                w.bg(70.0),
                percent(a),
                percent(b),
                w.bg(80.0),
                percent(c),
                percent(d),
            );
        }
        detail += &format!(
            "**Risk before each next check**, the largest chance at any time up to it and {:.0} min after, in case the check is late: BG below {} {} at the model's rate, {} at the chart's; below {} {} and {}.\n\n",
            facts.late_margin_min,
            w.bg(70.0),
            percent(k.lqg.p_below_70_before_next_check),
            percent(k.protocol.p_below_70_before_next_check),
            w.bg(80.0),
            percent(k.lqg.p_below_80_before_next_check),
            percent(k.protocol.p_below_80_before_next_check),
        );
    }
    if let (Some(first), Some(last)) = (rec.forecast.lqg.first(), rec.forecast.lqg.last()) {
        let unit = w.unit().symbol();
        detail += &format!(
            "**Forecast at the model's rate.** {} ({}-{}) {unit} at {}, {} ({}-{}) {unit} at {}.\n\n",
            w.bg_number(first.mean_mg_dl),
            w.bg_number(first.low_mg_dl),
            w.bg_number(first.high_mg_dl),
            zone.clock(first.time),
            w.bg_number(last.mean_mg_dl),
            w.bg_number(last.low_mg_dl),
            w.bg_number(last.high_mg_dl),
            zone.clock(last.time)
        );
    }
    if let LqgSection::Available { guards, .. } = &rec.lqg {
        let shaped: Vec<&str> = nurse_shaping_guards(guards).into_iter().map(|g| g.message.as_str()).collect();
        if !shaped.is_empty() {
            detail += &format!("**How the model chose its rate.** {}.\n\n", shaped.join("; "));
        }
    }
    let over =
        rec.glucose_span_h.map_or("the last 24 h".to_string(), |h| format!("{} of the last 24 h", hours_text(h)));
    detail += &format!(
        "**Basis.** {} glucose values over {over}, {} insulin rate changes and {} feed changes",
        facts.counts.0, facts.counts.1, facts.counts.2
    );
    if let Some((g, t)) = &facts.latest_bg {
        detail += &format!("; last BG {} at {}", w.bg(*g), zone.date_clock(*t));
    }
    detail += &format!(". Patient/{} (the patient this advice is for).\n\n", facts.patient_id);
    let others: Vec<&str> = rec
        .warnings
        .iter()
        .filter(|x| !CHECK_FIRST_WARNINGS.contains(&x.code.as_str()))
        .map(|x| x.message.as_str())
        .collect();
    if !others.is_empty() {
        detail += &format!("**Assumptions and warnings.** {}\n\n", others.join("; "));
    }
    detail += &format!(
        "Times are {}. Research software, not validated clinically; the clinician decides.",
        zone.describe(rec.decision_time)
    );
    let links = facts
        .link
        .iter()
        .map(|url| Link { label: "Open the recommendation".into(), url: url.clone(), kind: "absolute" })
        .collect();
    let mut card = Card {
        uuid: r.id.clone(),
        summary,
        indicator,
        detail,
        source: Source {
            label: format!("glycemic-cds {}", facts.version),
            topic: Coding::new("https://glycemic-cds.example/cds-topics", "icu-insulin", "ICU IV insulin"),
        },
        links,
        suggestions: Vec::new(),
        selection_behavior: None,
        override_reasons: Vec::new(),
    };
    // A suggestion to set the model's rate, unless the order already has it; an order whose
    // rate cannot be read gets it too (the nurse sees both).
    let suggest = matches!(rec.lqg, LqgSection::Available { .. })
        && order.is_some_and(|o| o.rate_u_per_h.as_ref().map_or(true, |u| (u - advised).abs() >= 0.05));
    if let (true, Some(o)) = (suggest, order) {
        card.suggestions.push(Suggestion {
            label: format!("Set the infusion to {advised:.1} U/h"),
            uuid: suggestion_uuid(&r.id),
            actions: vec![Action {
                kind: "update",
                description: format!("Set the insulin infusion rate to {advised:.1} U/h, the model's advice"),
                resource: with_rate(&o.resource, advised),
            }],
        });
        card.selection_behavior = Some("at-most-one");
        let reasons = "https://glycemic-cds.example/override-reasons";
        card.override_reasons = vec![
            Coding::new(reasons, "clinical-judgement", "Clinical judgement differs"),
            Coding::new(reasons, "data-incomplete", "The record is incomplete or out of date"),
            Coding::new(reasons, "following-protocol", "Following the ward's chart"),
        ];
    }
    card
}

/// The card for a patient in a condition the charts and the model are not written for (S7):
/// `critical`, no rate, the ward's protocol named. Nothing is stored for it.
pub fn unsupported_condition_card(
    conditions: &[crate::window::Condition],
    patient_id: &str,
    version: &str,
    uuid: String,
) -> Card {
    let names: Vec<&str> = conditions.iter().map(|c| c.words()).collect();
    let protocols: Vec<&str> = conditions.iter().map(|c| c.protocol()).collect();
    let summary = format!(
        "No insulin advice: the patient has {}; use the ward's {} protocol",
        names.join(" and "),
        protocols.join(" or ")
    );
    let summary = if summary.chars().count() > MAX_SUMMARY_CHARS {
        summary.chars().take(MAX_SUMMARY_CHARS - 1).collect::<String>() + "…"
    } else {
        summary
    };
    Card {
        uuid,
        summary,
        indicator: "critical",
        detail: format!(
            "**No advice.** The record of Patient/{patient_id} holds {}. Neither this service's chart nor its model is written for it: follow the ward's {} protocol for insulin, fluids and potassium.\n\nResearch software, not validated clinically; the clinician decides.",
            names.join(" and "),
            protocols.join(" or ")
        ),
        source: Source {
            label: format!("glycemic-cds {version}"),
            topic: Coding::new("https://glycemic-cds.example/cds-topics", "icu-insulin", "ICU IV insulin"),
        },
        links: Vec::new(),
        suggestions: Vec::new(),
        selection_behavior: None,
        override_reasons: Vec::new(),
    }
}

/// The guards that shaped the model's rate, as a nurse needs them: the bounds and the cap, but
/// only when no clinical rule overrode them (a bound the rule then lowered is a model detail:
/// "raises the rate to 15 U/h" beside a hold for a fast fall would only confuse).
pub fn nurse_shaping_guards(guards: &[crate::wire::GuardOut]) -> Vec<&crate::wire::GuardOut> {
    let shaping: Vec<&crate::wire::GuardOut> =
        guards.iter().filter(|g| !CLINICAL_GUARDS.contains(&g.code.as_str())).collect();
    let overridden = guards.iter().any(|g| CLINICAL_GUARDS.contains(&g.code.as_str()) && g.code != "recent_low")
        && !shaping.iter().any(|g| g.binding);
    if overridden { shaping.into_iter().filter(|g| g.code == "dextrose_from_protocol").collect() } else { shaping }
}

/// The guards of the clinical rules (S1-S5) and the hypoglycaemia guard: said first, as why.
pub const CLINICAL_GUARDS: [&str; 10] = [
    "hypoglycaemia_guard",
    "falling_bg",
    "recent_low",
    "nutrition_reduced",
    "chart_safety_action",
    "confirm_latest_reading",
    "high_need_floor",
    "implausible_record",
    "carbohydrate_stopped",
    "interruption_restart",
];

/// A CDS Hooks card, as this service sends it (empty optional fields left out).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
#[serde(rename_all = "camelCase")]
pub struct Card {
    /// The recommendation's id: feedback names the card by it.
    pub uuid: String,
    /// Under 140 characters.
    pub summary: String,
    /// `info`, `warning` or `critical` ([`indicator`]).
    pub indicator: &'static str,
    /// Markdown.
    pub detail: String,
    /// Who says it.
    pub source: Source,
    /// The clinician's page of the recommendation.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub links: Vec<Link>,
    /// order-sign: set the order's rate to the advice.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub suggestions: Vec<Suggestion>,
    /// With a suggestion: `at-most-one`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub selection_behavior: Option<&'static str>,
    /// With a suggestion: why a clinician may override it.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub override_reasons: Vec<Coding>,
}

/// `card.source`.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Source {
    /// The service and its version.
    pub label: String,
    /// What the card is about.
    pub topic: Coding,
}

/// A FHIR Coding.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Coding {
    /// The code system.
    pub system: &'static str,
    /// The code.
    pub code: &'static str,
    /// In words.
    pub display: &'static str,
}

impl Coding {
    fn new(system: &'static str, code: &'static str, display: &'static str) -> Coding {
        Coding { system, code, display }
    }
}

/// `card.links[]`.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Link {
    /// In words.
    pub label: String,
    /// Where.
    pub url: String,
    /// `absolute`.
    #[serde(rename = "type")]
    pub kind: &'static str,
}

/// `card.suggestions[]`.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Suggestion {
    /// In words.
    pub label: String,
    /// Derived from the recommendation's id ([`suggestion_uuid`]).
    pub uuid: String,
    /// What accepting it does.
    pub actions: Vec<Action>,
}

/// `suggestion.actions[]`.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Action {
    /// `update`.
    #[serde(rename = "type")]
    pub kind: &'static str,
    /// In words.
    pub description: String,
    /// The draft order with the advised rate.
    pub resource: Value,
}

/// `3 h`, `3.5 h`, `45 min`.
fn hours_text(h: f64) -> String {
    if h < 1.0 {
        format!("{:.0} min", h * 60.0)
    } else if (h - h.round()).abs() < 0.05 {
        format!("{:.0} h", h)
    } else {
        format!("{h:.1} h")
    }
}
