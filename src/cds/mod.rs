//! CDS Hooks 2.0.1 (`spec/interop.md`): the discovery document, the hook request, the prefetch
//! read into one FHIR Bundle for [`crate::fhir`], and the card built from a stored
//! recommendation. The HTTP side is `api/cds.rs`; the advice goes through the application
//! layer like every other window.

pub mod auth;
pub mod crypto;
pub mod fetch;

use serde::Deserialize;
use serde_json::{Map, Value, json};

use crate::fhir::mapping::{GLUCOSE_CODES, LOINC, UCUM};
use crate::wire::{LqgSection, RecommendationResponse};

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
            "description": "The IV insulin rate of a model fitted to the last 24 h (MSG + risk-bounded LQG) beside the ward's flow chart, with the chance of a low under each.",
            "prefetch": prefetch_templates(),
        },
        {
            "hook": "order-sign",
            "id": ORDER_SERVICE,
            "title": "ICU insulin infusion check",
            "description": "When an insulin infusion order is signed, compares its rate with the advice and suggests the advised rate.",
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
    pub latest_bg: Option<(f64, String)>,
    /// Glucose values, insulin changes and feed changes read.
    pub counts: (usize, usize, usize),
    /// The service's version text for `source.label`.
    pub version: String,
    /// The clinician page of the recommendation, when there is one.
    pub link: Option<String>,
}

fn hhmm(rfc3339: &str) -> String {
    rfc3339.get(11..16).unwrap_or(rfc3339).to_string()
}

/// The card for a recommendation: summary, indicator, detail, and for order-sign a suggestion
/// updating the draft MedicationRequest to the advised rate. Empty optional fields are omitted.
pub fn card(r: &RecommendationResponse, facts: &CardFacts, draft: Option<&Value>) -> Value {
    let rec = &r.recommendation;
    let chart = rec.protocol.rate_u_per_h;
    let next = crate::units::rfc3339(rec.next_check_at);
    let (model_text, advised, risk_text) = match &rec.lqg {
        LqgSection::Available { rate_u_per_h, next_check_at, risk, .. } => {
            let next = next_check_at.map(crate::units::rfc3339).unwrap_or(next.clone());
            (
                format!("Insulin {rate_u_per_h:.1} U/h (model) - chart {chart:.1} U/h; next BG {}", hhmm(&next)),
                Some(*rate_u_per_h),
                risk.map(|k| {
                    format!(
                        "Chance of BG < 70 mg/dL before the next check: {:.1}% at the model's rate, {:.1}% at the chart's.",
                        100.0 * k.lqg.p_below_70_before_next_check,
                        100.0 * k.protocol.p_below_70_before_next_check
                    )
                }),
            )
        }
        LqgSection::Unavailable { reason, .. } => (
            format!("Model unavailable ({}) - chart {chart:.1} U/h; next BG {}", reason.replace('_', " "), hhmm(&next)),
            None,
            None,
        ),
    };
    let mut summary = model_text;
    if summary.chars().count() > MAX_SUMMARY_CHARS {
        summary = summary.chars().take(MAX_SUMMARY_CHARS - 1).collect::<String>() + "…";
    }
    let low = facts.latest_bg.as_ref().is_some_and(|(g, _)| *g < 70.0);
    let guards = match &rec.lqg {
        LqgSection::Available { guards, .. } => guards.iter().map(|g| g.message.clone()).collect::<Vec<_>>(),
        LqgSection::Unavailable { .. } => Vec::new(),
    };
    let indicator = if low || rec.protocol.dextrose_g.is_some() {
        "critical"
    } else if !guards.is_empty() || advised.is_none() {
        "warning"
    } else {
        "info"
    };
    let mut detail = String::new();
    detail += &format!(
        "**Basis.** {} glucose values, {} insulin rate changes and {} feed changes from the last 24 h",
        facts.counts.0, facts.counts.1, facts.counts.2
    );
    if let Some((g, t)) = &facts.latest_bg {
        detail += &format!("; last BG {g:.0} mg/dL at {t}");
    }
    detail += ".\n\n";
    if let Some(m) = &rec.model {
        let p = &m.params;
        detail += &format!(
            "**Model (MSG).** G_b {:.0} mg/dL, gamma {:.3}/h, sigma {:.1} mg/dL, beta {:.2} mg/dL per U.\n\n",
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
    if let Some(t) = risk_text {
        detail += &format!("**Risk.** {t}\n\n");
    }
    if let (Some(first), Some(last)) = (rec.forecast.lqg.first(), rec.forecast.lqg.last()) {
        detail += &format!(
            "**Forecast at the model's rate.** {:.0} ({:.0}-{:.0}) mg/dL at {}, {:.0} ({:.0}-{:.0}) at {}.\n\n",
            first.mean_mg_dl,
            first.low_mg_dl,
            first.high_mg_dl,
            hhmm(&crate::units::rfc3339(first.time)),
            last.mean_mg_dl,
            last.low_mg_dl,
            last.high_mg_dl,
            hhmm(&crate::units::rfc3339(last.time))
        );
    }
    if !guards.is_empty() {
        detail += &format!("**Guards.** {}\n\n", guards.join("; "));
    }
    let warnings: Vec<String> = rec.warnings.iter().map(|w| w.message.clone()).collect();
    if !warnings.is_empty() {
        detail += &format!("**Assumptions and warnings.** {}\n\n", warnings.join("; "));
    }
    detail += "Research software, not validated clinically; the clinician decides.";
    let mut card = json!({
        "uuid": r.id,
        "summary": summary,
        "indicator": indicator,
        "detail": detail,
        "source": {
            "label": format!("glycemic-cds {}, MSG + LQG", facts.version),
            "topic": { "system": "https://glycemic-cds.example/cds-topics", "code": "icu-insulin", "display": "ICU IV insulin" }
        },
    });
    if let Some(url) = &facts.link {
        card["links"] = json!([{ "label": "Open the recommendation", "url": url, "type": "absolute" }]);
    }
    if let (Some(rate), Some(order)) = (advised, draft.and_then(insulin_order)) {
        card["suggestions"] = json!([{
            "label": format!("Set the infusion to {rate:.1} U/h"),
            "uuid": suggestion_uuid(&r.id),
            "actions": [{
                "type": "update",
                "description": format!("Set the insulin infusion rate to {rate:.1} U/h, the model's advice"),
                "resource": with_rate(&order, rate),
            }]
        }]);
        card["selectionBehavior"] = json!("at-most-one");
        card["overrideReasons"] = json!([
            { "code": "clinical-judgement", "system": "https://glycemic-cds.example/override-reasons", "display": "Clinical judgement differs" },
            { "code": "data-incomplete", "system": "https://glycemic-cds.example/override-reasons", "display": "The record is incomplete or out of date" },
            { "code": "following-protocol", "system": "https://glycemic-cds.example/override-reasons", "display": "Following the ward's chart" }
        ]);
    }
    card
}

/// The suggestion's uuid: derived from the recommendation's (UUID v5), so that a replayed card
/// carries the same one.
pub fn suggestion_uuid(recommendation_id: &str) -> String {
    let namespace = uuid::Uuid::parse_str(recommendation_id).unwrap_or(uuid::Uuid::NAMESPACE_URL);
    uuid::Uuid::new_v5(&namespace, b"set-rate").to_string()
}

/// The draft insulin-infusion MedicationRequest among the draft orders.
pub fn insulin_order(draft_orders: &Value) -> Option<Value> {
    let entries = draft_orders.get("entry")?.as_array()?;
    entries
        .iter()
        .filter_map(|e| e.get("resource"))
        .find(|r| r.get("resourceType").and_then(Value::as_str) == Some("MedicationRequest"))
        .cloned()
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

/// The latest glucose (mg/dL, time) and the counts of a window read from a Bundle.
pub fn facts_of(window: &crate::window::WindowRequest) -> (Option<(f64, String)>, (usize, usize, usize)) {
    let latest = window.glucose.last().map(|g| {
        let mg = if g.unit == "mmol/L" { crate::units::mmol_l_to_mg_dl(g.value) } else { g.value };
        (mg, g.time.clone())
    });
    (latest, (window.glucose.len(), window.insulin.len(), window.nutrition.len()))
}
