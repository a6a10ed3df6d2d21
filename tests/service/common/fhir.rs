//! A native window as the FHIR resources an EHR would hold (for the FHIR and CDS tests).

use serde_json::{Value, json};

pub const TEST_FORMULA: &str = "Test formula 140";

/// The Bundle an EHR would hold for a native window: glucose Observations, a weight
/// Observation, one MedicationAdministration per insulin rate (ending where the next change
/// starts), one NutritionOrder with an administration per feed rate.
pub fn bundle_of(window: &Value) -> Value {
    let patient = json!({ "reference": format!("Patient/{}", window["patient_id"].as_str().unwrap()) });
    let mut entries = Vec::new();
    for (k, g) in window["glucose"].as_array().unwrap().iter().enumerate() {
        let unit = g["unit"].as_str().unwrap();
        let code = if unit == "mg/dL" { "41653-7" } else { "14743-9" };
        entries.push(json!({
            "resourceType": "Observation", "id": format!("bg-{k}"), "status": "final",
            "code": { "coding": [{ "system": "http://loinc.org", "code": code }] },
            "subject": patient, "effectiveDateTime": g["time"],
            "valueQuantity": { "value": g["value"], "unit": unit, "system": "http://unitsofmeasure.org", "code": unit }
        }));
    }
    if let Some(w) = window.get("weight_kg") {
        entries.push(json!({
            "resourceType": "Observation", "id": "weight", "status": "final",
            "code": { "coding": [{ "system": "http://loinc.org", "code": "29463-7" }] },
            "subject": patient, "effectiveDateTime": window["glucose"][0]["time"],
            "valueQuantity": { "value": w, "unit": "kg", "system": "http://unitsofmeasure.org", "code": "kg" }
        }));
    }
    let insulin = window["insulin"].as_array().unwrap();
    for (k, r) in insulin.iter().enumerate() {
        let rate = r["rate_u_per_h"].as_f64().unwrap();
        if rate == 0.0 {
            continue; // the previous administration's end is the stop
        }
        let mut period = json!({ "start": r["time"] });
        if let Some(next) = insulin.get(k + 1) {
            period["end"] = next["time"].clone();
        }
        entries.push(json!({
            "resourceType": "MedicationAdministration", "id": format!("ins-{k}"),
            "status": if insulin.get(k + 1).is_some() { "completed" } else { "in-progress" },
            "medicationCodeableConcept": { "coding": [{ "system": "http://www.nlm.nih.gov/research/umls/rxnorm", "code": "253182" }] },
            "subject": patient, "effectivePeriod": period,
            "dosage": { "rateQuantity": { "value": rate, "unit": "U/h", "system": "http://unitsofmeasure.org", "code": "U/h" } }
        }));
    }
    let feeds = window["nutrition"].as_array().unwrap();
    let administration: Vec<Value> = feeds
        .iter()
        .enumerate()
        .filter(|(_, f)| f["rate_ml_per_h"].as_f64().unwrap() > 0.0)
        .map(|(k, f)| {
            let mut period = json!({ "start": f["time"] });
            if let Some(next) = feeds.get(k + 1) {
                period["end"] = next["time"].clone();
            }
            json!({ "schedule": { "repeat": { "boundsPeriod": period } },
                    "rateQuantity": { "value": f["rate_ml_per_h"], "unit": "mL/h", "system": "http://unitsofmeasure.org", "code": "mL/h" } })
        })
        .collect();
    if !administration.is_empty() {
        entries.push(json!({
            "resourceType": "NutritionOrder", "id": "feed", "status": "active", "patient": patient,
            "enteralFormula": { "baseFormulaProductName": TEST_FORMULA, "administration": administration }
        }));
    }
    let entry: Vec<Value> = entries.into_iter().map(|r| json!({ "resource": r })).collect();
    json!({ "resourceType": "Bundle", "type": "searchset", "entry": entry })
}
