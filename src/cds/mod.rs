//! CDS Hooks 2.0.1 (`spec/interop.md`): the discovery document, the hook request, the prefetch
//! read into one FHIR Bundle for [`crate::fhir`], the typed card built from a stored
//! recommendation, the token checks ([`auth`]) and the FHIR client ([`fetch`]). The call itself
//! is the application layer's (`service/cds.rs`); the HTTP side is `api/cds.rs`.

pub mod auth;
pub mod crypto;
pub mod fetch;

use serde::Deserialize;
use serde_json::{Map, Value, json};

use time::OffsetDateTime;

use crate::fhir::mapping::{ATC, GLUCOSE_CODES, INSULIN_ATC, INSULIN_RXNORM, LOINC, RXNORM, UCUM};
use crate::local_time::WardZone;
use crate::wire::{LqgSection, Recommendation, RecommendationResponse};

/// The patient-view service.
pub const ADVICE_SERVICE: &str = "icu-insulin-advice";
/// The order-sign service.
pub const ORDER_SERVICE: &str = "icu-insulin-order";
/// Longest card summary (CDS Hooks: under 140 characters).
pub const MAX_SUMMARY_CHARS: usize = 139;
/// The prefetch keys, each a FHIR search.
pub const PREFETCH_KEYS: [&str; 4] = ["glucose", "weight", "insulin", "feeds"];

/// The prefetch templates of both services.
pub fn prefetch_templates() -> Value {
    let codes: Vec<String> = GLUCOSE_CODES.iter().map(|(c, ..)| format!("{LOINC}|{c}")).collect();
    json!({
        "glucose": format!("Observation?patient={{{{context.patientId}}}}&code={}&_sort=-date&_count=500", codes.join(",")),
        "weight": "Observation?patient={{context.patientId}}&code=http://loinc.org|29463-7&_sort=-date&_count=1",
        "insulin": "MedicationAdministration?patient={{context.patientId}}&_sort=-effective-time&_count=200",
        "feeds": "NutritionOrder?patient={{context.patientId}}&status=active,completed,on-hold,revoked",
    })
}

/// `GET /cds-services`.
pub fn discovery() -> Value {
    json!({ "services": [
        {
            "hook": "patient-view",
            "id": ADVICE_SERVICE,
            "title": "ICU insulin advice",
            "description": "The IV insulin rate of a model fitted to the last 24 h (MSG + risk-bounded LQG) beside the ward's flow chart, with the chance of a low under each; times on the ward's clock. Every resource must be about context.patientId (else 422 patient_mismatch); under 12 h of glucose data the chart's advice stands.",
            "prefetch": prefetch_templates(),
        },
        {
            "hook": "order-sign",
            "id": ORDER_SERVICE,
            "title": "ICU insulin infusion check",
            "description": "When an insulin infusion order is signed, puts its rate beside the advice and its chance of a low, and suggests the advised rate; no card when no insulin order is among the drafts.",
            "prefetch": prefetch_templates(),
        }
    ]})
}

/// The hook request (only what the service reads; other fields are ignored).
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "camelCase")]
pub struct HookRequest {
    /// `patient-view` or `order-sign`.
    pub hook: String,
    /// A UUID: the idempotency key.
    pub hook_instance: String,
    /// The EHR's FHIR base URL.
    #[serde(default)]
    pub fhir_server: Option<String>,
    /// The hook's context.
    pub context: HookContext,
    /// Prefetched searches, by key.
    #[serde(default)]
    pub prefetch: Option<Map<String, Value>>,
}

/// `context`.
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "camelCase")]
pub struct HookContext {
    /// The user.
    pub user_id: String,
    /// The patient.
    pub patient_id: String,
    /// The encounter.
    #[serde(default)]
    pub encounter_id: Option<String>,
    /// order-sign: the draft orders (a Bundle).
    #[serde(default)]
    pub draft_orders: Option<Value>,
}

/// Why the prefetch cannot be used and must be fetched (or the call answered 412).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PrefetchGap {
    /// The key is absent.
    Missing(&'static str),
    /// The key holds an OperationOutcome.
    Failed(&'static str),
}

/// The request without `fhirAuthorization`: what is stored and what idempotency compares.
pub fn without_authorization(body: &Value) -> Value {
    let mut v = body.clone();
    if let Some(o) = v.as_object_mut() {
        o.remove("fhirAuthorization");
    }
    v
}

/// The keys that must be fetched: missing, or holding an OperationOutcome (`null` is no data).
pub fn gaps(prefetch: Option<&Map<String, Value>>) -> Vec<&'static str> {
    PREFETCH_KEYS
        .into_iter()
        .filter(|k| match prefetch.and_then(|p| p.get(*k)) {
            None => true,
            Some(v) => v.get("resourceType").and_then(Value::as_str) == Some("OperationOutcome"),
        })
        .collect()
}

/// The prefetched searches as one `collection` Bundle, or the first key that must be fetched.
/// A key whose value is `null` means the EHR has no such data.
pub fn prefetch_bundle(prefetch: Option<&Map<String, Value>>) -> Result<Value, PrefetchGap> {
    let mut entries = Vec::new();
    for key in PREFETCH_KEYS {
        let Some(value) = prefetch.and_then(|p| p.get(key)) else { return Err(PrefetchGap::Missing(key)) };
        match value.get("resourceType").and_then(Value::as_str) {
            None if value.is_null() => {}
            Some("OperationOutcome") => return Err(PrefetchGap::Failed(key)),
            Some("Bundle") => {
                if let Some(e) = value.get("entry").and_then(Value::as_array) {
                    entries.extend(e.iter().cloned());
                }
            }
            // A single resource in place of a search result.
            Some(_) => entries.push(json!({ "resource": value })),
            None => return Err(PrefetchGap::Failed(key)),
        }
    }
    Ok(json!({ "resourceType": "Bundle", "type": "collection", "entry": entries }))
}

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
pub const LIMITING_WARNINGS: [&str; 3] = ["short_window", "bg_fell_faster_than_model", "parameter_at_bound"];

/// How a card is marked: `info` for routine advice (also when a bound merely shaped the rate),
/// `warning` when the model is unavailable or limited, or the order differs from the advice,
/// `critical` for a BG below 70, a dextrose advice, or an ordered rate with a high risk.
pub fn indicator(r: &Recommendation, latest_bg_mg_dl: Option<f64>, order_readable: bool) -> &'static str {
    let advised = advised_rate(r);
    let order_risky =
        r.order.and_then(|o| o.risk).is_some_and(|k| k.p_below_70_before_next_check > ORDER_CRITICAL_P_BELOW_70);
    if latest_bg_mg_dl.is_some_and(|g| g < 70.0) || r.protocol.dextrose_g.is_some() || order_risky {
        return "critical";
    }
    let unavailable = matches!(r.lqg, LqgSection::Unavailable { .. });
    let limited = r.warnings.iter().any(|w| LIMITING_WARNINGS.contains(&w.code.as_str()));
    let differs = r.order.is_some_and(|o| order_differs(o.rate_u_per_h, advised.0));
    if unavailable || limited || differs || !order_readable { "warning" } else { "info" }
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
/// updating the draft MedicationRequest to the advised rate. Every time is on the ward's clock;
/// empty optional fields are omitted.
pub fn card(r: &RecommendationResponse, facts: &CardFacts, zone: &WardZone, order: Option<&DraftOrder>) -> Card {
    let rec = &r.recommendation;
    let chart = rec.protocol.rate_u_per_h;
    let next = match &rec.lqg {
        LqgSection::Available { next_check_at: Some(t), .. } => *t,
        _ => rec.next_check_at,
    };
    let span_h = rec.glucose_span_h;
    // "From the last 3 h": the hours from the first BG to the decision, said when the data do
    // not reach back most of the 24 h (an hourly BG from 23 h before is a whole day's data).
    let reach_h = facts.first_bg_at.map(|t| (rec.decision_time - t).as_seconds_f64() / 3600.0);
    let data = reach_h.filter(|h| *h < 23.0).map(|h| format!("; from the last {} of data", hours_text(h)));
    let (advised, source) = advised_rate(rec);
    let mut summary = match (&rec.lqg, order.map(|o| &o.rate_u_per_h)) {
        (LqgSection::Available { .. }, Some(Ok(o))) => {
            format!(
                "Ordered {o:.1} U/h - advised {advised:.1} U/h (model); chart {chart:.1} U/h; next BG {}",
                zone.clock(next)
            )
        }
        (LqgSection::Unavailable { .. }, Some(Ok(o))) => {
            format!("Ordered {o:.1} U/h - chart {chart:.1} U/h (model unavailable); next BG {}", zone.clock(next))
        }
        (_, Some(Err(_))) => {
            format!("Order's rate unreadable - advised {advised:.1} U/h ({source}); next BG {}", zone.clock(next))
        }
        (LqgSection::Available { rate_u_per_h, .. }, None) => {
            format!("Insulin {rate_u_per_h:.1} U/h (model) - chart {chart:.1} U/h; next BG {}", zone.clock(next))
        }
        (LqgSection::Unavailable { reason, .. }, None) => format!(
            "Model unavailable ({}) - chart {chart:.1} U/h; next BG {}",
            reason.replace('_', " "),
            zone.clock(next)
        ),
    };
    summary += data.as_deref().unwrap_or("");
    if summary.chars().count() > MAX_SUMMARY_CHARS {
        summary = summary.chars().take(MAX_SUMMARY_CHARS - 1).collect::<String>() + "…";
    }
    let indicator = indicator(rec, facts.latest_bg.map(|b| b.0), order.is_none_or(|o| o.rate_u_per_h.is_ok()));
    let guards = match &rec.lqg {
        LqgSection::Available { guards, .. } => guards.iter().map(|g| g.message.clone()).collect::<Vec<_>>(),
        LqgSection::Unavailable { .. } => Vec::new(),
    };
    let mut detail = format!("**Patient.** Patient/{} (the patient this advice is for).\n\n", facts.patient_id);
    let over = span_h.map_or("the last 24 h".to_string(), |h| format!("{} of the last 24 h", hours_text(h)));
    detail += &format!(
        "**Basis.** {} glucose values over {over}, {} insulin rate changes and {} feed changes",
        facts.counts.0, facts.counts.1, facts.counts.2
    );
    if let Some((g, t)) = &facts.latest_bg {
        detail += &format!("; last BG {g:.0} mg/dL at {}", zone.date_clock(*t));
    }
    detail += ".\n\n";
    if let Some(m) = &rec.model {
        let p = &m.params;
        detail += &format!(
            "**Model (MSG).** Basal glucose {} mg/dL, relaxation rate {}/h, variability {} mg/dL, insulin effect {} mg/dL per U.\n\n",
            p.basal_glucose_mg_dl, p.gamma_per_h, p.sigma_mg_dl, p.beta_mg_dl_per_u
        );
    }
    match &rec.lqg {
        LqgSection::Available { rate_u_per_h, controller, paper_rate_u_per_h, .. } => {
            detail += &format!(
                "**Rates.** Model ({}) {rate_u_per_h:.1} U/h; paper's LQG {:.1} U/h; chart ({} {}) {chart:.1} U/h: {}.\n\n",
                controller.as_deref().unwrap_or("LQG"),
                paper_rate_u_per_h.unwrap_or(*rate_u_per_h),
                rec.protocol.id,
                rec.protocol.version,
                rec.protocol.rule
            );
        }
        LqgSection::Unavailable { message, .. } => detail += &format!("**Model unavailable.** {message}\n\n"),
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
                        "; its chance of BG below 70 mg/dL before the next check is {}",
                        percent(k.p_below_70_before_next_check)
                    )
                });
                format!("**Order being signed.** {rate:.1} U/h, which {verdict}{risk}.\n\n")
            }
            (Err(why), _) => {
                format!("**Order being signed.** Its rate could not be read ({why}): check it by hand.\n\n")
            }
            _ => String::new(),
        };
    }
    if let LqgSection::Available { risk: Some(k), .. } = &rec.lqg {
        // What the next reading can confirm first (R4), then the largest chance before it.
        if let (Some(a), Some(b), Some(c), Some(d)) = (
            k.lqg.p_below_70_at_next_check,
            k.protocol.p_below_70_at_next_check,
            k.lqg.p_below_80_at_next_check,
            k.protocol.p_below_80_at_next_check,
        ) {
            detail += &format!(
                "**Risk at the next check ({}).** Chance of BG below 70 mg/dL: {} at the model's rate, {} at the chart's; below 80 mg/dL: {} and {}.\n\n",
                zone.clock(next),
                percent(a),
                percent(b),
                percent(c),
                percent(d),
            );
        }
        detail += &format!(
            "**Risk before the next check**, taken as the largest chance at any time up to it and {:.0} min after, in case the check is late: BG below 70 mg/dL {} at the model's rate, {} at the chart's; below 80 mg/dL {} and {}.\n\n",
            facts.late_margin_min,
            percent(k.lqg.p_below_70_before_next_check),
            percent(k.protocol.p_below_70_before_next_check),
            percent(k.lqg.p_below_80_before_next_check),
            percent(k.protocol.p_below_80_before_next_check),
        );
    }
    if let (Some(first), Some(last)) = (rec.forecast.lqg.first(), rec.forecast.lqg.last()) {
        detail += &format!(
            "**Forecast at the model's rate.** {:.0} ({:.0}-{:.0}) mg/dL at {}, {:.0} ({:.0}-{:.0}) at {}.\n\n",
            first.mean_mg_dl,
            first.low_mg_dl,
            first.high_mg_dl,
            zone.clock(first.time),
            last.mean_mg_dl,
            last.low_mg_dl,
            last.high_mg_dl,
            zone.clock(last.time)
        );
    }
    if !guards.is_empty() {
        detail += &format!("**Guards.** {}\n\n", guards.join("; "));
    }
    let warnings: Vec<String> = rec.warnings.iter().map(|w| w.message.clone()).collect();
    if !warnings.is_empty() {
        detail += &format!("**Assumptions and warnings.** {}\n\n", warnings.join("; "));
    }
    detail += &format!(
        "Times are {}. Research software, not validated clinically; the clinician decides.",
        zone.describe(next)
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
            label: format!("glycemic-cds {}, MSG + LQG", facts.version),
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

/// The suggestion's uuid: derived from the recommendation's (UUID v5), so that a replayed card
/// carries the same one.
pub fn suggestion_uuid(recommendation_id: &str) -> String {
    let namespace = uuid::Uuid::parse_str(recommendation_id).unwrap_or(uuid::Uuid::NAMESPACE_URL);
    uuid::Uuid::new_v5(&namespace, b"set-rate").to_string()
}

/// The draft insulin MedicationRequest among the draft orders (coded as regular insulin, or
/// a drug text naming insulin), with its rate; `None` when there is no insulin order.
pub fn insulin_order(draft_orders: &Value) -> Option<DraftOrder> {
    let entries = draft_orders.get("entry")?.as_array()?;
    let resource = entries
        .iter()
        .filter_map(|e| e.get("resource"))
        .filter(|r| r.get("resourceType").and_then(Value::as_str) == Some("MedicationRequest"))
        .find(|r| is_insulin_request(r))?
        .clone();
    let rate_u_per_h = order_rate(&resource);
    Some(DraftOrder { resource, rate_u_per_h })
}

fn is_insulin_request(r: &Value) -> bool {
    let concept = |c: &Value| {
        let coded = c["coding"].as_array().is_some_and(|cs| {
            cs.iter().any(|x| {
                let (system, code) = (x["system"].as_str(), x["code"].as_str().unwrap_or(""));
                (system == Some(RXNORM) && INSULIN_RXNORM.contains(&code))
                    || (system == Some(ATC) && code == INSULIN_ATC)
            })
        });
        let texts = c["text"]
            .as_str()
            .into_iter()
            .chain(c["coding"].as_array().into_iter().flatten().filter_map(|x| x["display"].as_str()));
        coded || texts.into_iter().any(|t| t.to_lowercase().contains("insulin"))
    };
    if concept(&r["medicationCodeableConcept"]) {
        return true;
    }
    let target = r["medicationReference"]["reference"].as_str().and_then(|s| s.strip_prefix('#'));
    r["contained"].as_array().into_iter().flatten().any(|m| {
        m["resourceType"].as_str() == Some("Medication")
            && target.is_some_and(|t| m["id"].as_str() == Some(t))
            && (concept(&m["code"])
                || m["ingredient"].as_array().into_iter().flatten().any(|i| concept(&i["itemCodeableConcept"])))
    })
}

/// The rate (U/h) of a MedicationRequest's first dose: `rateQuantity` in U/h (or mL/h with the
/// strength of a contained Medication, in units per mL), or `rateRatio` of units (or mL) over
/// hours or minutes.
fn order_rate(r: &Value) -> Result<f64, String> {
    let dr = &r["dosageInstruction"][0]["doseAndRate"][0];
    let unit = |q: &Value| q["code"].as_str().or(q["unit"].as_str()).unwrap_or("").to_string();
    let value = |q: &Value| q["value"].as_f64().filter(|v| v.is_finite() && *v >= 0.0);
    // Units per mL of the order's contained Medication, for rates in mL.
    let strength = || -> Option<f64> {
        let target = r["medicationReference"]["reference"].as_str()?.strip_prefix('#')?;
        let med = r["contained"].as_array()?.iter().find(|m| m["id"].as_str() == Some(target))?;
        med["ingredient"].as_array()?.iter().find_map(|i| {
            let (n, d) = (&i["strength"]["numerator"], &i["strength"]["denominator"]);
            let units = matches!(unit(n).as_str(), "U" | "[IU]" | "[iU]" | "units");
            (units && unit(d) == "mL").then(|| Some(value(n)? / value(d).filter(|v| *v > 0.0)?)).flatten()
        })
    };
    let in_units = |amount: f64, u: &str, element: &str| -> Result<f64, String> {
        match u {
            "U" | "[IU]" | "[iU]" | "units" => Ok(amount),
            "mL" | "ml" => strength().map(|s| amount * s).ok_or_else(|| {
                format!("{element} is in mL but the order's Medication gives no strength in units per mL")
            }),
            other => Err(format!("{element} is in {other:?}, not units or mL")),
        }
    };
    if dr["rateQuantity"].is_object() {
        let q = &dr["rateQuantity"];
        let u = unit(q);
        let Some(v) = value(q) else { return Err("dosageInstruction.doseAndRate.rateQuantity has no value".into()) };
        let per_hour = u.strip_suffix("/h").or_else(|| u.strip_suffix("/hr")).unwrap_or("");
        return in_units(v, per_hour, "dosageInstruction.doseAndRate.rateQuantity").map_err(|_| {
            format!("dosageInstruction.doseAndRate.rateQuantity is in {u:?}, not U/h (or mL/h with a strength)")
        });
    }
    if dr["rateRatio"].is_object() {
        let (n, d) = (&dr["rateRatio"]["numerator"], &dr["rateRatio"]["denominator"]);
        let hours = match (unit(d).as_str(), value(d)) {
            ("h", Some(v)) if v > 0.0 => v,
            ("min", Some(v)) if v > 0.0 => v / 60.0,
            _ => return Err("dosageInstruction.doseAndRate.rateRatio.denominator is not a time in h or min".into()),
        };
        let Some(v) = value(n) else {
            return Err("dosageInstruction.doseAndRate.rateRatio.numerator has no value".into());
        };
        return in_units(v, &unit(n), "dosageInstruction.doseAndRate.rateRatio.numerator").map(|u| u / hours);
    }
    Err("the order has no dosageInstruction.doseAndRate rate".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn order(dose_and_rate: Value, contained: Value) -> Value {
        json!({ "resourceType": "MedicationRequest", "medicationReference": { "reference": "#m" },
                "contained": contained, "dosageInstruction": [{ "doseAndRate": [dose_and_rate] }] })
    }

    #[test]
    fn an_orders_rate_is_read_in_u_per_h_from_quantities_ratios_and_ml_with_a_strength() {
        let insulin = json!([{ "resourceType": "Medication", "id": "m",
            "ingredient": [{ "itemCodeableConcept": { "text": "insulin regular" },
                             "strength": { "numerator": { "value": 100, "code": "U" }, "denominator": { "value": 100, "code": "mL" } } }] }]);
        let cases = [
            (json!({ "rateQuantity": { "value": 8, "code": "U/h" } }), Ok(8.0)),
            (json!({ "rateQuantity": { "value": 4, "unit": "units/hr" } }), Ok(4.0)),
            (
                json!({ "rateRatio": { "numerator": { "value": 1, "code": "U" }, "denominator": { "value": 10, "code": "min" } } }),
                Ok(6.0),
            ),
            (
                json!({ "rateRatio": { "numerator": { "value": 5, "code": "mL" }, "denominator": { "value": 1, "code": "h" } } }),
                Ok(5.0),
            ),
            (json!({ "rateQuantity": { "value": 3, "code": "mL/h" } }), Ok(3.0)),
        ];
        for (dr, want) in cases {
            assert_eq!(order_rate(&order(dr.clone(), insulin.clone())), want, "{dr}");
        }
        assert!(order_rate(&order(json!({ "rateQuantity": { "value": 3, "code": "mL/h" } }), json!([]))).is_err());
        assert!(order_rate(&order(json!({ "rateQuantity": { "value": 3, "code": "mg/h" } }), insulin)).is_err());
        assert!(order_rate(&json!({ "resourceType": "MedicationRequest" })).is_err());
        assert!(is_insulin_request(&order(
            json!({}),
            json!([{ "resourceType": "Medication", "id": "m",
            "ingredient": [{ "itemCodeableConcept": { "text": "Insulin regular (human)" } }] }])
        )));
        assert!(!is_insulin_request(&json!({ "resourceType": "MedicationRequest",
            "medicationCodeableConcept": { "text": "heparin 25000 units in 250 mL" } })));
    }
}

/// The order with its first dose's rate set to `rate` U/h.
pub fn with_rate(order: &Value, rate: f64) -> Value {
    let mut o = order.clone();
    let quantity = json!({ "value": (rate * 10.0).round() / 10.0, "unit": "U/h", "system": UCUM, "code": "U/h" });
    let dose = &mut o["dosageInstruction"];
    if !dose.is_array() || dose.as_array().is_some_and(Vec::is_empty) {
        *dose = json!([{}]);
    }
    let first = &mut dose[0];
    if !first["doseAndRate"].is_array() || first["doseAndRate"].as_array().is_some_and(Vec::is_empty) {
        first["doseAndRate"] = json!([{}]);
    }
    let dr = &mut first["doseAndRate"][0];
    if let Some(m) = dr.as_object_mut() {
        m.remove("rateRatio");
        m.remove("rateRange");
        m.insert("rateQuantity".into(), quantity);
    }
    o
}

/// What a card tells of a window read from a Bundle: the latest glucose (mg/dL, time), the
/// first glucose's time, and the counts of glucose values, insulin and feed changes.
pub fn facts_of(window: &crate::window::WindowRequest) -> WindowFacts {
    let at = |s: &str| OffsetDateTime::parse(s, &time::format_description::well_known::Rfc3339).ok();
    let latest = window.glucose.last().and_then(|g| {
        let mg = if g.unit == "mmol/L" { crate::units::mmol_l_to_mg_dl(g.value) } else { g.value };
        Some((mg, at(&g.time)?))
    });
    WindowFacts {
        latest_bg: latest,
        first_bg_at: window.glucose.first().and_then(|g| at(&g.time)),
        counts: (window.glucose.len(), window.insulin.len(), window.nutrition.len()),
    }
}

/// See [`facts_of`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct WindowFacts {
    /// The latest BG (mg/dL) and its time.
    pub latest_bg: Option<(f64, OffsetDateTime)>,
    /// The first BG's time.
    pub first_bg_at: Option<OffsetDateTime>,
    /// Glucose values, insulin changes and feed changes.
    pub counts: (usize, usize, usize),
}
