use serde_json::{Value, json};

use super::mapping::GLUCOSE_CODES;
use super::*;

fn ctx() -> BundleContext {
    BundleContext {
        decision_time: "2026-03-02T14:00:00Z".into(),
        protocol: "A".into(),
        patient_id: None,
        fhir_server: None,
    }
}

fn bundle(resources: Vec<Value>) -> Vec<u8> {
    let entry: Vec<Value> = resources.into_iter().map(|r| json!({ "resource": r })).collect();
    serde_json::to_vec(&json!({ "resourceType": "Bundle", "type": "searchset", "entry": entry })).unwrap()
}

fn glucose(id: &str, code: &str, value: f64, unit: &str, time: &str) -> Value {
    json!({
        "resourceType": "Observation", "id": id, "status": "final",
        "code": { "coding": [{ "system": "http://loinc.org", "code": code }] },
        "subject": { "reference": "Patient/p1" },
        "effectiveDateTime": time,
        "valueQuantity": { "value": value, "unit": unit, "system": "http://unitsofmeasure.org", "code": unit }
    })
}

fn insulin(id: &str, start: &str, end: Option<&str>, dosage: Value) -> Value {
    let mut period = json!({ "start": start });
    if let Some(e) = end {
        period["end"] = json!(e);
    }
    json!({
        "resourceType": "MedicationAdministration", "id": id, "status": "completed",
        "medicationCodeableConcept": { "coding": [{ "system": "http://www.nlm.nih.gov/research/umls/rxnorm", "code": "253182" }] },
        "subject": { "reference": "Patient/p1" },
        "effectivePeriod": period,
        "dosage": dosage
    })
}

fn u_per_h(v: f64, code: &str) -> Value {
    json!({ "rateQuantity": { "value": v, "unit": code, "system": "http://unitsofmeasure.org", "code": code } })
}

fn feed(id: &str, status: &str, name: &str, periods: &[(&str, Option<&str>, f64)]) -> Value {
    let administration: Vec<Value> = periods
        .iter()
        .map(|&(s, e, rate)| {
            let mut bp = json!({ "start": s });
            if let Some(e) = e {
                bp["end"] = json!(e);
            }
            json!({ "schedule": { "repeat": { "boundsPeriod": bp } },
                    "rateQuantity": { "value": rate, "unit": "mL/h", "system": "http://unitsofmeasure.org", "code": "mL/h" } })
        })
        .collect();
    json!({
        "resourceType": "NutritionOrder", "id": id, "status": status,
        "patient": { "reference": "Patient/p1" },
        "enteralFormula": { "baseFormulaProductName": name, "administration": administration }
    })
}

fn map(resources: Vec<Value>) -> Result<Mapped, WindowError> {
    to_window(&bundle(resources), &ctx(), &Formulas::default())
}

fn refused(resources: Vec<Value>) -> Vec<crate::window::FieldIssue> {
    match map(resources) {
        Err(WindowError::Invalid(issues)) => issues,
        other => panic!("expected a refusal, got {other:?}"),
    }
}

use crate::window::WindowError;

#[test]
fn every_glucose_loinc_code_is_read_with_its_unit_and_kept_as_the_source() {
    for (k, &(code, _, unit)) in GLUCOSE_CODES.iter().enumerate() {
        let value = if unit == "mg/dL" { 150.0 } else { 8.3 };
        let m = map(vec![glucose(&format!("g{k}"), code, value, unit, "2026-03-02T13:00:00+01:00")]).unwrap();
        let g = &m.request.glucose[0];
        assert_eq!((g.value, g.unit.as_str(), g.time.as_str()), (value, unit, "2026-03-02T13:00:00+01:00"));
        let source = g.source.as_ref().unwrap();
        assert_eq!(source.resource, format!("Observation/g{k}"));
        assert_eq!(source.code.as_deref(), Some(format!("http://loinc.org|{code}").as_str()));
        assert_eq!(m.request.patient_id, "p1");
    }
}

#[test]
fn observation_statuses_are_used_skipped_or_refused() {
    for status in ["final", "amended", "corrected"] {
        let mut o = glucose("g", "41653-7", 150.0, "mg/dL", "2026-03-02T13:00:00Z");
        o["status"] = json!(status);
        assert_eq!(map(vec![o]).unwrap().request.glucose.len(), 1, "{status}");
    }
    for status in ["entered-in-error", "cancelled", "preliminary", "registered"] {
        let mut o = glucose("g", "41653-7", 150.0, "mg/dL", "2026-03-02T13:00:00Z");
        o["status"] = json!(status);
        let other = glucose("h", "41653-7", 160.0, "mg/dL", "2026-03-02T12:00:00Z");
        let m = map(vec![o, other]).unwrap();
        assert_eq!(m.request.glucose.len(), 1, "{status} skipped");
        // A cancelled reading is a failed one (round 2); the others are skipped by status.
        let code = if status == "cancelled" { "failed_readings_skipped" } else { "fhir_records_skipped" };
        assert!(m.warnings.iter().any(|w| w.code == code), "{status}: {:?}", m.warnings);
    }
    let mut o = glucose("g", "41653-7", 150.0, "mg/dL", "2026-03-02T13:00:00Z");
    o["status"] = json!("unknown-thing");
    let issues = refused(vec![o]);
    assert_eq!(issues[0].code, "fhir_unknown_status");
    assert_eq!(issues[0].pointer, "/entry/0/resource/status");
    assert!(issues[0].message.contains("Observation/g"));
}

#[test]
fn the_sample_time_is_the_effective_time_and_needs_an_offset() {
    let mut o = glucose("g", "41653-7", 150.0, "mg/dL", "2026-03-02T13:00:00Z");
    o.as_object_mut().unwrap().remove("effectiveDateTime");
    o["effectivePeriod"] = json!({ "start": "2026-03-02T12:30:00Z", "end": "2026-03-02T12:31:00Z" });
    o["issued"] = json!("2026-03-02T13:30:00Z");
    assert_eq!(map(vec![o]).unwrap().request.glucose[0].time, "2026-03-02T12:30:00Z", "the start, never issued");
    for bad in ["2026-03-02", "2026-03-02T13:00:00"] {
        let issues = refused(vec![glucose("g", "41653-7", 150.0, "mg/dL", bad)]);
        assert_eq!(issues[0].code, "fhir_time_without_offset", "{bad}");
        assert_eq!(issues[0].pointer, "/entry/0/resource/effectiveDateTime");
    }
}

#[test]
fn glucose_units_are_read_from_the_ucum_code_and_must_match_the_loinc_property() {
    // The display text says mg/dl, the code says mg/dL: the code is read.
    let mut o = glucose("g", "41653-7", 150.0, "mg/dL", "2026-03-02T13:00:00Z");
    o["valueQuantity"]["unit"] = json!("mg/dl");
    assert_eq!(map(vec![o]).unwrap().request.glucose[0].unit, "mg/dL");
    let issues = refused(vec![glucose("g", "41653-7", 8.3, "mmol/L", "2026-03-02T13:00:00Z")]);
    assert_eq!(issues[0].code, "fhir_contradictory_unit");
    let issues = refused(vec![glucose("g", "41653-7", 150.0, "mg/dl", "2026-03-02T13:00:00Z")]);
    assert_eq!(issues[0].code, "fhir_unknown_unit");
    assert_eq!(issues[0].pointer, "/entry/0/resource/valueQuantity/code");
    let mut o = glucose("g", "41653-7", 150.0, "mg/dL", "2026-03-02T13:00:00Z");
    o["valueQuantity"]["system"] = json!("http://example.org/units");
    assert_eq!(refused(vec![o])[0].code, "fhir_unit_not_ucum");
    let mut o = glucose("g", "41653-7", 150.0, "mg/dL", "2026-03-02T13:00:00Z");
    o["valueQuantity"].as_object_mut().unwrap().remove("value");
    assert_eq!(refused(vec![o])[0].code, "fhir_missing_value");
}

#[test]
fn the_latest_weight_wins_in_kg_g_or_pounds_and_two_in_one_minute_are_refused() {
    let weight = |id: &str, v: f64, unit: &str, t: &str| {
        let mut o = glucose(id, "29463-7", v, unit, t);
        o["valueQuantity"]["code"] = json!(unit);
        o
    };
    let g = glucose("g", "41653-7", 150.0, "mg/dL", "2026-03-02T13:00:00Z");
    let m = map(vec![
        g.clone(),
        weight("w1", 80.0, "kg", "2026-03-01T08:00:00Z"),
        weight("w2", 81500.0, "g", "2026-03-02T08:00:00Z"),
    ])
    .unwrap();
    assert!((m.request.weight_kg.unwrap() - 81.5).abs() < 1e-9);
    let m = map(vec![g.clone(), weight("w", 176.0, "[lb_av]", "2026-03-02T08:00:00Z")]).unwrap();
    assert!((m.request.weight_kg.unwrap() - 79.832).abs() < 1e-3);
    let issues = refused(vec![
        g.clone(),
        weight("w1", 80.0, "kg", "2026-03-02T08:00:00Z"),
        weight("w2", 90.0, "kg", "2026-03-02T08:00:30Z"),
    ]);
    assert_eq!(issues[0].code, "fhir_contradictory_weight");
    assert_eq!(refused(vec![g, weight("w", 80.0, "st", "2026-03-02T08:00:00Z")])[0].code, "fhir_unknown_unit");
}

#[test]
fn insulin_rates_in_every_spelling_become_u_per_h_changes_with_their_source() {
    let g = glucose("g", "41653-7", 150.0, "mg/dL", "2026-03-02T13:00:00Z");
    for code in ["U/h", "[IU]/h", "[iU]/h"] {
        let m = map(vec![g.clone(), insulin("a", "2026-03-02T10:00:00Z", None, u_per_h(4.0, code))]).unwrap();
        assert_eq!(m.request.insulin.len(), 1, "{code}");
        assert!((m.request.insulin[0].rate_u_per_h - 4.0).abs() < 1e-12);
        assert_eq!(m.request.insulin[0].source.as_ref().unwrap().resource, "MedicationAdministration/a");
    }
    // The text "units/hr" with no UCUM code.
    let text = json!({ "rateQuantity": { "value": 3.5, "unit": "units/hr" } });
    let m = map(vec![g.clone(), insulin("a", "2026-03-02T10:00:00Z", None, text)]).unwrap();
    assert!((m.request.insulin[0].rate_u_per_h - 3.5).abs() < 1e-12);
    // rateRatio: 6 U per 2 h.
    let ratio = json!({ "rateRatio": { "numerator": { "value": 6, "code": "U" }, "denominator": { "value": 2, "code": "h" } } });
    let m = map(vec![g.clone(), insulin("a", "2026-03-02T10:00:00Z", None, ratio)]).unwrap();
    assert!((m.request.insulin[0].rate_u_per_h - 3.0).abs() < 1e-12);
    // An unknown unit and no rate are refused by element.
    let issues = refused(vec![g.clone(), insulin("a", "2026-03-02T10:00:00Z", None, u_per_h(4.0, "mg/h"))]);
    assert_eq!(
        (issues[0].code, issues[0].pointer.as_str()),
        ("fhir_unknown_unit", "/entry/1/resource/dosage/rateQuantity")
    );
    let issues = refused(vec![g, insulin("a", "2026-03-02T10:00:00Z", None, json!({}))]);
    assert_eq!(issues[0].code, "fhir_missing_rate");
}

#[test]
fn ml_per_h_needs_the_strength_of_a_contained_medication() {
    let g = glucose("g", "41653-7", 150.0, "mg/dL", "2026-03-02T13:00:00Z");
    let contained = |strength: Option<Value>| {
        let mut ingredient = json!({ "itemCodeableConcept": { "coding": [{ "system": "http://www.nlm.nih.gov/research/umls/rxnorm", "code": "253182" }] } });
        if let Some(s) = strength {
            ingredient["strength"] = s;
        }
        let mut a = insulin(
            "a",
            "2026-03-02T10:00:00Z",
            None,
            json!({ "rateRatio": { "numerator": { "value": 5, "code": "mL" }, "denominator": { "value": 1, "code": "h" } } }),
        );
        a.as_object_mut().unwrap().remove("medicationCodeableConcept");
        a["medicationReference"] = json!({ "reference": "#med1" });
        a["contained"] = json!([{ "resourceType": "Medication", "id": "med1", "ingredient": [ingredient] }]);
        a
    };
    let hundred_in_hundred =
        json!({ "numerator": { "value": 100, "code": "[iU]" }, "denominator": { "value": 100, "code": "mL" } });
    let m = map(vec![g.clone(), contained(Some(hundred_in_hundred))]).unwrap();
    assert!((m.request.insulin[0].rate_u_per_h - 5.0).abs() < 1e-12, "5 mL/h of 1 U/mL");
    let fifty_in_hundred =
        json!({ "numerator": { "value": 50, "code": "U" }, "denominator": { "value": 100, "code": "mL" } });
    let m = map(vec![g.clone(), contained(Some(fifty_in_hundred))]).unwrap();
    assert!((m.request.insulin[0].rate_u_per_h - 2.5).abs() < 1e-12);
    let issues = refused(vec![g.clone(), contained(None)]);
    assert_eq!(issues[0].code, "fhir_rate_needs_strength");
    assert!(issues[0].message.contains("MedicationAdministration/a"));
    // Not insulin at all: ignored.
    let mut other = insulin("n", "2026-03-02T10:00:00Z", None, u_per_h(4.0, "U/h"));
    other["medicationCodeableConcept"] =
        json!({ "coding": [{ "system": "http://www.nlm.nih.gov/research/umls/rxnorm", "code": "7052" }] });
    assert!(map(vec![g, other]).unwrap().request.insulin.is_empty());
}

#[test]
fn an_administration_ending_with_no_successor_is_a_change_to_zero() {
    let g = glucose("g", "41653-7", 150.0, "mg/dL", "2026-03-02T13:00:00Z");
    let m = map(vec![
        g.clone(),
        insulin("a", "2026-03-02T08:00:00Z", Some("2026-03-02T10:00:00Z"), u_per_h(2.0, "U/h")),
        insulin("b", "2026-03-02T10:00:00Z", Some("2026-03-02T12:00:00Z"), u_per_h(4.0, "U/h")),
    ])
    .unwrap();
    let rates: Vec<(&str, f64)> = m.request.insulin.iter().map(|r| (r.time.as_str(), r.rate_u_per_h)).collect();
    assert_eq!(rates, [("2026-03-02T08:00:00Z", 2.0), ("2026-03-02T10:00:00Z", 4.0), ("2026-03-02T12:00:00Z", 0.0)]);
    // Statuses.
    for (status, used) in
        [("in-progress", true), ("on-hold", true), ("stopped", true), ("not-done", false), ("entered-in-error", false)]
    {
        let mut a = insulin("a", "2026-03-02T08:00:00Z", None, u_per_h(2.0, "U/h"));
        a["status"] = json!(status);
        assert_eq!(map(vec![g.clone(), a]).unwrap().request.insulin.len(), usize::from(used), "{status}");
    }
    let issues =
        refused(vec![g, insulin("a", "2026-03-02T10:00:00Z", Some("2026-03-02T09:00:00Z"), u_per_h(2.0, "U/h"))]);
    assert_eq!(
        (issues[0].code, issues[0].pointer.as_str()),
        ("fhir_contradictory_period", "/entry/1/resource/effectivePeriod/end")
    );
}

#[test]
fn feeds_come_from_nutrition_orders_with_carbs_from_the_formula_table() {
    let g = glucose("g", "41653-7", 150.0, "mg/dL", "2026-03-02T13:00:00Z");
    let order = feed(
        "n",
        "active",
        "Jevity 1.5 Cal",
        &[("2026-03-01T20:00:00Z", Some("2026-03-02T08:00:00Z"), 50.0), ("2026-03-02T08:00:00Z", None, 40.0)],
    );
    let m = map(vec![g.clone(), order.clone()]).unwrap();
    let rates: Vec<(f64, Option<f64>)> =
        m.request.nutrition.iter().map(|r| (r.rate_ml_per_h, r.carbs_g_per_l)).collect();
    assert_eq!(rates, [(50.0, None), (40.0, None)]);
    let warned: Vec<&str> = m.warnings.iter().map(|w| w.code).collect();
    assert!(warned.contains(&"formula_carbs_assumed") && warned.contains(&"feeds_as_ordered"), "{warned:?}");
    assert!(m.warnings.iter().any(|w| w.message.contains("Jevity 1.5 Cal")));
    let table = Formulas::from_toml("[[formula]]\nname = \"Jevity 1.5 Cal\"\ncarbs_g_per_l = 216\n", "t.toml").unwrap();
    let m = to_window(&bundle(vec![g.clone(), order]), &ctx(), &table).unwrap();
    assert_eq!(m.request.nutrition[0].carbs_g_per_l, Some(216.0));
    assert!(!m.warnings.iter().any(|w| w.code == "formula_carbs_assumed"));
    // A ratio rate, a revoked order (read), a draft (skipped).
    let mut ratio = feed("r", "revoked", "X", &[("2026-03-02T09:00:00Z", None, 0.0)]);
    ratio["enteralFormula"]["administration"][0].as_object_mut().unwrap().remove("rateQuantity");
    ratio["enteralFormula"]["administration"][0]["rateRatio"] =
        json!({ "numerator": { "value": 120, "code": "mL" }, "denominator": { "value": 2, "code": "h" } });
    assert!((map(vec![g.clone(), ratio]).unwrap().request.nutrition[0].rate_ml_per_h - 60.0).abs() < 1e-12);
    assert!(
        map(vec![g.clone(), feed("d", "draft", "X", &[("2026-03-02T09:00:00Z", None, 50.0)])])
            .unwrap()
            .request
            .nutrition
            .is_empty()
    );
    let issues = refused(vec![g, feed("n", "active", "X", &[("2026-03-02T09:00:00Z", None, f64::NAN)])]);
    assert_eq!(issues[0].code, "fhir_unknown_unit");
    assert!(Formulas::from_toml("[[formula]]\nname = \"x\"\ncarbs_g_per_l = 900\n", "t.toml").is_err());
}

#[test]
fn bundles_other_resources_patients_and_failed_reads() {
    let g = glucose("g", "41653-7", 150.0, "mg/dL", "2026-03-02T13:00:00Z");
    for kind in ["searchset", "collection", "batch-response"] {
        let mut b: Value = serde_json::from_slice(&bundle(vec![g.clone()])).unwrap();
        b["type"] = json!(kind);
        assert!(to_window(&serde_json::to_vec(&b).unwrap(), &ctx(), &Formulas::default()).is_ok(), "{kind}");
    }
    let mut b: Value = serde_json::from_slice(&bundle(vec![g.clone()])).unwrap();
    b["type"] = json!("transaction");
    let e = to_window(&serde_json::to_vec(&b).unwrap(), &ctx(), &Formulas::default()).unwrap_err();
    assert_eq!(e.issues()[0].code, "fhir_bundle_type");
    let e = to_window(br#"{"resourceType":"Patient"}"#, &ctx(), &Formulas::default()).unwrap_err();
    assert_eq!(e.issues()[0].code, "fhir_not_a_bundle");
    // Other resources are ignored; another observation is not glucose.
    let bp = glucose("bp", "8480-6", 120.0, "mm[Hg]", "2026-03-02T13:00:00Z");
    let m = map(vec![g.clone(), bp, json!({ "resourceType": "Patient", "id": "p1" })]).unwrap();
    assert_eq!(m.request.glucose.len(), 1);
    // Two patients, or none.
    let mut other = glucose("h", "41653-7", 150.0, "mg/dL", "2026-03-02T12:00:00Z");
    other["subject"] = json!({ "reference": "Patient/p2" });
    assert_eq!(refused(vec![g.clone(), other])[0].code, "fhir_several_patients");
    let mut anonymous = g.clone();
    anonymous.as_object_mut().unwrap().remove("subject");
    assert_eq!(refused(vec![anonymous])[0].code, "fhir_no_patient");
    // An OperationOutcome where data should be.
    let oo = json!({ "resourceType": "OperationOutcome", "issue": [{ "severity": "error", "code": "forbidden", "diagnostics": "token expired" }] });
    let issues = refused(vec![g.clone(), oo]);
    assert_eq!(issues[0].code, "fhir_operation_outcome");
    assert!(issues[0].message.contains("token expired"));
    // A resource that is not valid FHIR JSON where it matters.
    let mut broken = g;
    broken["valueQuantity"] = json!("150 mg/dL");
    let issues = refused(vec![broken]);
    assert_eq!((issues[0].code, issues[0].pointer.as_str()), ("fhir_invalid_resource", "/entry/0/resource"));
}

#[test]
fn a_missing_sample_time_and_an_unreadable_strength_are_refused_by_element() {
    let mut o = glucose("g", "41653-7", 150.0, "mg/dL", "2026-03-02T13:00:00Z");
    o.as_object_mut().unwrap().remove("effectiveDateTime");
    let issues = refused(vec![o]);
    assert_eq!(
        (issues[0].code, issues[0].pointer.as_str()),
        ("fhir_missing_time", "/entry/0/resource/effectiveDateTime")
    );
    let g = glucose("g", "41653-7", 150.0, "mg/dL", "2026-03-02T13:00:00Z");
    let mut a = insulin("a", "2026-03-02T10:00:00Z", None, json!({ "rateQuantity": { "value": 5, "code": "mL/h" } }));
    a.as_object_mut().unwrap().remove("medicationCodeableConcept");
    a["medicationReference"] = json!({ "reference": "#m" });
    a["contained"] = json!([{ "resourceType": "Medication", "id": "m", "ingredient": [{
        "itemCodeableConcept": { "coding": [{ "system": "http://www.whocc.no/atc", "code": "A10AB01" }] },
        "strength": { "numerator": { "value": 100, "code": "mg" }, "denominator": { "value": 1, "code": "mL" } } }] }]);
    let issues = refused(vec![g, a]);
    assert!(
        issues.iter().any(|i| i.code == "fhir_unreadable_strength" && i.pointer == "/entry/1/resource/contained"),
        "{issues:?}"
    );
}

#[test]
fn records_up_to_5_minutes_after_the_decision_count_as_at_it_and_later_ones_are_left_to_refuse() {
    // Decision 14:00Z; the EHR's clock 3 minutes ahead.
    let early = glucose("a", "41653-7", 150.0, "mg/dL", "2026-03-02T13:00:00Z");
    let skewed = glucose("b", "41653-7", 160.0, "mg/dL", "2026-03-02T14:03:00Z");
    let m = map(vec![early.clone(), skewed]).unwrap();
    assert_eq!(m.request.glucose[1].time, "2026-03-02T14:00:00Z");
    assert!(m.warnings.iter().any(|w| w.code == "records_after_decision_time"));
    let late = glucose("c", "41653-7", 160.0, "mg/dL", "2026-03-02T14:06:00Z");
    let m = map(vec![early, late]).unwrap();
    assert_eq!(m.request.glucose[1].time, "2026-03-02T14:06:00Z", "left as is: validation refuses it");
    assert!(!m.warnings.iter().any(|w| w.code == "records_after_decision_time"));
}

fn map_for(patient: &str, server: Option<&str>, resources: Vec<Value>) -> Result<Mapped, WindowError> {
    let context = BundleContext { patient_id: Some(patient.into()), fhir_server: server.map(str::to_string), ..ctx() };
    to_window(&bundle(resources), &context, &Formulas::default())
}

#[test]
fn a_resource_of_another_patient_is_refused_by_name_when_the_call_names_its_patient() {
    let mine = glucose("g1", "41653-7", 150.0, "mg/dL", "2026-03-02T12:00:00Z");
    let mut theirs = glucose("g2", "41653-7", 160.0, "mg/dL", "2026-03-02T13:00:00Z");
    theirs["subject"] = json!({ "reference": "Patient/other-999" });
    let Err(WindowError::Invalid(issues)) = map_for("p1", None, vec![mine.clone(), theirs]) else { panic!() };
    assert_eq!(issues.len(), 1, "{issues:?}");
    assert_eq!(issues[0].code, "patient_mismatch");
    assert_eq!(issues[0].pointer, "/entry/1/resource/subject");
    assert!(issues[0].message.contains("Observation/g2") && issues[0].message.contains("Patient/other-999"));
    // Every kind of resource read is checked, and one that names no patient is refused too.
    let mut feed_of_other = feed("n1", "active", "Jevity", &[("2026-03-02T00:00:00Z", None, 50.0)]);
    feed_of_other["patient"] = json!({ "reference": "Patient/other-999" });
    let mut insulin_of_no_one = insulin("m1", "2026-03-02T00:00:00Z", None, u_per_h(2.0, "U/h"));
    insulin_of_no_one.as_object_mut().unwrap().remove("subject");
    let Err(WindowError::Invalid(issues)) = map_for("p1", None, vec![mine.clone(), feed_of_other, insulin_of_no_one])
    else {
        panic!()
    };
    let named: Vec<(&str, &str)> = issues.iter().map(|i| (i.code, i.pointer.as_str())).collect();
    assert_eq!(
        named,
        vec![("patient_mismatch", "/entry/1/resource/patient"), ("patient_mismatch", "/entry/2/resource/subject")]
    );
    // The whole Bundle of another patient is refused; the right one is read under the call's id.
    let Err(WindowError::Invalid(_)) = map_for("other-999", None, vec![mine.clone()]) else { panic!() };
    assert_eq!(map_for("p1", None, vec![mine.clone()]).unwrap().request.patient_id, "p1");
    // An absolute reference on the call's FHIR server names the same patient.
    let mut absolute = mine;
    absolute["subject"] = json!({ "reference": "https://ehr.example.org/fhir/Patient/p1" });
    assert!(map_for("p1", Some("https://ehr.example.org/fhir/"), vec![absolute.clone()]).is_ok());
    assert!(map_for("p1", Some("https://elsewhere.example.org/fhir"), vec![absolute]).is_err());
}

#[test]
fn search_outcomes_and_informational_operation_outcomes_are_skipped_with_their_text() {
    let g = glucose("g1", "41653-7", 150.0, "mg/dL", "2026-03-02T12:00:00Z");
    let info = json!({ "resourceType": "OperationOutcome",
        "issue": [{ "severity": "information", "code": "informational", "diagnostics": "Results are sorted by date" }] });
    let body = json!({ "resourceType": "Bundle", "type": "searchset", "entry": [
        { "resource": g, "search": { "mode": "match" } },
        { "resource": info, "search": { "mode": "outcome" } },
        { "resource": { "resourceType": "Patient", "id": "p1" }, "search": { "mode": "include" } },
        { "resource": { "resourceType": "Condition", "id": "c1", "subject": { "reference": "Patient/other" } } }
    ]});
    let m = to_window(&serde_json::to_vec(&body).unwrap(), &ctx(), &Formulas::default()).unwrap();
    assert_eq!(m.request.glucose.len(), 1);
    let w = m.warnings.iter().find(|w| w.code == "fhir_server_message").expect("the outcome's text is kept");
    assert!(w.message.contains("Results are sorted by date"));
    // An error inside the Bundle, not marked as a search outcome, still refuses it.
    let error =
        json!({ "resourceType": "OperationOutcome", "issue": [{ "severity": "error", "diagnostics": "timeout" }] });
    assert_eq!(
        refused(vec![glucose("g1", "41653-7", 150.0, "mg/dL", "2026-03-02T12:00:00Z"), error])[0].code,
        "fhir_operation_outcome"
    );
}

#[test]
fn a_failed_reading_with_data_absent_reason_is_skipped_and_counted_not_refused() {
    let mut failed = glucose("g2", "41653-7", 0.0, "mg/dL", "2026-03-02T13:00:00Z");
    failed.as_object_mut().unwrap().remove("valueQuantity");
    failed["dataAbsentReason"] = json!({ "coding": [{ "system": "http://terminology.hl7.org/CodeSystem/data-absent-reason", "code": "error" }] });
    let m =
        map(vec![glucose("g1", "41653-7", 150.0, "mg/dL", "2026-03-02T12:00:00Z"), failed.clone(), failed]).unwrap();
    assert_eq!(m.request.glucose.len(), 1);
    let w = m.warnings.iter().find(|w| w.code == "failed_readings_skipped").unwrap();
    assert!(w.message.starts_with("2 "), "{}", w.message);
}

fn dextrose_ma(id: &str, medication: Value, when: Value, dosage: Value) -> Value {
    let mut r = json!({
        "resourceType": "MedicationAdministration", "id": id, "status": "completed",
        "subject": { "reference": "Patient/p1" }, "dosage": dosage
    });
    for (k, v) in medication.as_object().unwrap().iter().chain(when.as_object().unwrap()) {
        r[k] = v.clone();
    }
    r
}

#[test]
fn dextrose_administrations_map_to_grams_from_dose_and_strength_or_rate() {
    let ml = |v: f64| json!({ "value": v, "unit": "mL", "system": "http://unitsofmeasure.org", "code": "mL" });
    // A D50 rescue by text: 50 mL of 50% is 25 g.
    let d50 = dextrose_ma(
        "d1",
        json!({ "medicationCodeableConcept": { "text": "Dextrose 50% injection (D50)" } }),
        json!({ "effectiveDateTime": "2026-03-02T13:45:00Z" }),
        json!({ "dose": ml(50.0) }),
    );
    // By RxNorm code, dose in grams.
    let coded = dextrose_ma(
        "d2",
        json!({ "medicationCodeableConcept": { "coding": [{ "system": "http://www.nlm.nih.gov/research/umls/rxnorm", "code": "4850" }] } }),
        json!({ "effectiveDateTime": "2026-03-02T11:00:00Z" }),
        json!({ "dose": { "value": 12.5, "unit": "g", "system": "http://unitsofmeasure.org", "code": "g" } }),
    );
    // A D10 carrier infusion from a contained Medication's strength, at 50 mL/h: 5 g/h.
    let d10 = dextrose_ma(
        "d3",
        json!({ "medicationReference": { "reference": "#m" }, "contained": [{ "resourceType": "Medication", "id": "m",
            "code": { "coding": [{ "system": "http://snomed.info/sct", "code": "387319002", "display": "Glucose" }] },
            "ingredient": [{ "itemCodeableConcept": { "coding": [{ "system": "http://snomed.info/sct", "code": "387319002" }] },
                             "strength": { "numerator": { "value": 10, "code": "g" }, "denominator": { "value": 100, "code": "mL" } } }] }] }),
        json!({ "effectivePeriod": { "start": "2026-03-02T06:00:00Z", "end": "2026-03-02T10:00:00Z" } }),
        json!({ "rateQuantity": { "value": 50, "unit": "mL/h", "system": "http://unitsofmeasure.org", "code": "mL/h" } }),
    );
    let m = map(vec![glucose("g1", "41653-7", 150.0, "mg/dL", "2026-03-02T12:00:00Z"), d50, coded, d10]).unwrap();
    let d = &m.request.dextrose;
    assert_eq!(d.len(), 3, "{d:?}");
    assert_eq!(
        (d[0].start.as_deref(), d[0].grams_per_h, d[0].end.as_deref()),
        (Some("2026-03-02T06:00:00Z"), Some(5.0), Some("2026-03-02T10:00:00Z"))
    );
    assert_eq!((d[1].time.as_deref(), d[1].grams), (Some("2026-03-02T11:00:00Z"), Some(12.5)));
    assert_eq!((d[2].time.as_deref(), d[2].grams), (Some("2026-03-02T13:45:00Z"), Some(25.0)));
    assert_eq!(d[2].source.as_ref().unwrap().resource, "MedicationAdministration/d1");
    // No strength and a dose in mL: refused, naming the element.
    let unknown = dextrose_ma(
        "d4",
        json!({ "medicationCodeableConcept": { "text": "dextrose" } }),
        json!({ "effectiveDateTime": "2026-03-02T13:00:00Z" }),
        json!({ "dose": ml(50.0) }),
    );
    let issues = refused(vec![glucose("g1", "41653-7", 150.0, "mg/dL", "2026-03-02T12:00:00Z"), unknown]);
    assert_eq!(
        (issues[0].code, issues[0].pointer.as_str()),
        ("fhir_unreadable_dextrose", "/entry/1/resource/dosage/dose")
    );
}
