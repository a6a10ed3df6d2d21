//! Every validation rule, sent as a bad window, with its code and field.

use approx::assert_abs_diff_eq;
use serde_json::{Value, json};

use super::*;
use crate::protocol::Charts;

fn good() -> Value {
    json!({
        "patient_id": "p-1",
        "decision_time": "2026-03-02T14:00:00Z",
        "protocol": "A",
        "weight_kg": 82,
        "glucose": [
            { "time": "2026-03-02T10:00:00Z", "value": 170, "unit": "mg/dL" },
            { "time": "2026-03-02T12:00:00+01:00", "value": 9.5, "unit": "mmol/L" },
            { "time": "2026-03-02T13:55:00Z", "value": 187, "unit": "mg/dL" }
        ],
        "insulin": [ { "time": "2026-03-01T09:00:00Z", "rate_u_per_h": 2.0 }, { "time": "2026-03-02T09:00:00Z", "rate_u_per_h": 3.5 } ],
        "nutrition": [ { "time": "2026-03-01T10:00:00Z", "rate_ml_per_h": 50, "carbs_g_per_l": 140 } ]
    })
}

fn parse(v: &Value) -> Result<Window, WindowError> {
    Window::from_json(v.to_string().as_bytes(), &Charts::shipped())
}

/// Applies `edit` to a good window and expects exactly an issue with `code` at `pointer`.
fn refused(edit: impl FnOnce(&mut Value), code: &str, pointer: &str) {
    let mut v = good();
    edit(&mut v);
    match parse(&v) {
        Err(WindowError::Invalid(issues)) => assert!(
            issues.iter().any(|i| i.code == code && i.pointer == pointer),
            "expected {code} at {pointer}, got {issues:?}"
        ),
        other => panic!("expected {code} at {pointer}, got {other:?}"),
    }
}

#[test]
fn a_good_window_is_accepted_with_units_converted_and_times_on_the_decision_axis() {
    let w = parse(&good()).unwrap();
    assert_eq!(w.data.glucose.len(), 3);
    assert_abs_diff_eq!(w.data.glucose[1].glucose_mg_dl, 9.5 * 18.016, epsilon = 1e-9);
    assert_abs_diff_eq!(w.data.glucose[1].t_h, -3.0, epsilon = 1e-12); // 12:00+01:00 is 11:00Z
    assert_abs_diff_eq!(w.data.glucose[2].t_h, -5.0 / 60.0, epsilon = 1e-12);
    // The 2.0 U/h record is older than 24 h: it is the rate in force at the window's start.
    assert_abs_diff_eq!(w.data.insulin_u_per_h.initial, 2.0);
    assert_eq!(w.data.insulin_u_per_h.changes.len(), 1);
    assert_abs_diff_eq!(w.data.insulin_u_per_h.value_at(-1.0), 3.5);
    // 50 mL/h x 140 g/L over 1.6 dL/kg x 82 kg.
    assert_abs_diff_eq!(w.data.nutrition_mg_dl_per_h.value_at(0.0), 7000.0 / 131.2, epsilon = 1e-9);
    assert!(w.warnings.is_empty(), "{:?}", w.warnings);
}

#[test]
fn records_older_than_24_h_are_ignored_and_counted() {
    let mut v = good();
    v["glucose"]
        .as_array_mut()
        .unwrap()
        .insert(0, json!({ "time": "2026-03-01T13:00:00Z", "value": 200, "unit": "mg/dL" }));
    let w = parse(&v).unwrap();
    assert_eq!(w.data.glucose.len(), 3);
    let warning = w.warnings.iter().find(|w| w.code == "records_outside_window").unwrap();
    assert!(warning.message.contains("1 glucose"), "{}", warning.message);
}

#[test]
fn a_record_exactly_24_h_old_is_inside_the_window() {
    let mut v = good();
    v["glucose"]
        .as_array_mut()
        .unwrap()
        .insert(0, json!({ "time": "2026-03-01T14:00:00Z", "value": 200, "unit": "mg/dL" }));
    assert_eq!(parse(&v).unwrap().data.glucose.len(), 4);
}

#[test]
fn defaults_are_applied_and_reported() {
    let mut v = good();
    v.as_object_mut().unwrap().remove("weight_kg");
    v["nutrition"][0].as_object_mut().unwrap().remove("carbs_g_per_l");
    let w = parse(&v).unwrap();
    assert_abs_diff_eq!(w.weight_kg, 70.0);
    assert_abs_diff_eq!(w.data.nutrition_mg_dl_per_h.value_at(0.0), 7000.0 / 112.0, epsilon = 1e-9);
    let d = w.warnings.iter().find(|w| w.code == "defaults_applied").unwrap();
    assert!(d.message.contains("70 kg") && d.message.contains("140 g/L"), "{}", d.message);
}

#[test]
fn inputs_starting_inside_the_window_are_assumed_zero_before_and_reported() {
    let mut v = good();
    v["insulin"].as_array_mut().unwrap().remove(0);
    let w = parse(&v).unwrap();
    assert_abs_diff_eq!(w.data.insulin_u_per_h.value_at(-10.0), 0.0);
    assert!(w.warnings.iter().any(|w| w.code == "inputs_assumed_zero" && w.message.contains("insulin")));
}

#[test]
fn malformed_json_is_refused_as_malformed() {
    for body in ["{", "not json", "{\"patient_id\": \"p\"} trailing", "[1, 2", "{\"glucose\": [NaN]}"] {
        let e = Window::from_json(body.as_bytes(), &Charts::shipped()).unwrap_err();
        assert!(matches!(e, WindowError::Malformed(_)), "{body}: {e:?}");
    }
}

#[test]
fn a_number_too_large_for_a_double_is_refused_as_not_finite_at_its_field() {
    let body = good().to_string().replacen("\"value\":170", "\"value\":1e999", 1);
    let e = Window::from_json(body.as_bytes(), &Charts::shipped()).unwrap_err();
    assert_eq!(e.issues()[0].code, "not_finite");
    assert_eq!(e.issues()[0].pointer, "/glucose/0/value");
}

#[test]
fn missing_required_fields_are_named() {
    refused(|v| drop(v.as_object_mut().unwrap().remove("decision_time")), "required", "/decision_time");
    refused(|v| drop(v["glucose"][1].as_object_mut().unwrap().remove("unit")), "required", "/glucose/1/unit");
}

#[test]
fn unknown_fields_are_refused_not_ignored() {
    refused(|v| v["weight"] = json!(82), "unknown_field", "/weight");
    refused(|v| v["insulin"][0]["rate"] = json!(2), "unknown_field", "/insulin/0/rate");
}

#[test]
fn wrong_types_are_named() {
    refused(|v| v["glucose"][0]["value"] = json!("170"), "wrong_type", "/glucose/0/value");
    refused(|v| v["weight_kg"] = json!([82]), "wrong_type", "/weight_kg");
    refused(|v| v["glucose"] = json!({}), "wrong_type", "/glucose");
}

#[test]
fn times_without_an_offset_are_refused() {
    refused(|v| v["decision_time"] = json!("2026-03-02T14:00:00"), "time_without_offset", "/decision_time");
    refused(|v| v["glucose"][0]["time"] = json!("2026-03-02 10:00:00"), "time_without_offset", "/glucose/0/time");
}

#[test]
fn unparseable_times_are_refused() {
    refused(|v| v["insulin"][1]["time"] = json!("yesterday"), "invalid_time", "/insulin/1/time");
    refused(|v| v["glucose"][0]["time"] = json!("2026-02-30T10:00:00Z"), "invalid_time", "/glucose/0/time");
}

#[test]
fn unsorted_times_are_refused() {
    refused(|v| v["glucose"][2]["time"] = json!("2026-03-02T09:00:00Z"), "unsorted_times", "/glucose/2/time");
}

#[test]
fn rates_charted_at_one_time_take_the_last_in_the_list_and_name_the_others() {
    // Two drip rates at 09:00: 3.5 then 6.0 U/h; the 6.0 is taken.
    let mut v = good();
    v["insulin"] = json!([
        { "time": "2026-03-01T09:00:00Z", "rate_u_per_h": 2.0 },
        { "time": "2026-03-02T09:00:00Z", "rate_u_per_h": 3.5 },
        { "time": "2026-03-02T09:00:00Z", "rate_u_per_h": 6.0 }
    ]);
    let w = parse(&v).unwrap();
    assert_abs_diff_eq!(w.data.insulin_u_per_h.value_at(0.0), 6.0, epsilon = 1e-12);
    assert_eq!(w.data.insulin_u_per_h.changes.len(), 1, "one change at 09:00, not two");
    let m = &w.warnings.iter().find(|x| x.code == "simultaneous_records").unwrap().message;
    assert!(m.contains("2 insulin records") && m.contains("6 U/h, is taken") && m.contains("3.5 U/h left out"), "{m}");
    // Three at one minute are one warning naming both left out; the same for nutrition.
    let mut v = good();
    v["insulin"][1]["time"] = json!("2026-03-01T09:00:00Z");
    v["nutrition"] = json!([
        { "time": "2026-03-02T08:00:00Z", "rate_ml_per_h": 50, "carbs_g_per_l": 140 },
        { "time": "2026-03-02T08:00:00Z", "rate_ml_per_h": 0, "carbs_g_per_l": 140 },
        { "time": "2026-03-02T08:00:00Z", "rate_ml_per_h": 30, "carbs_g_per_l": 140 }
    ]);
    let w = parse(&v).unwrap();
    let runs: Vec<&str> =
        w.warnings.iter().filter(|x| x.code == "simultaneous_records").map(|x| x.message.as_str()).collect();
    assert_eq!(runs.len(), 2, "{runs:?}");
    assert!(runs[0].contains("2 insulin records") && runs[0].contains("3.5 U/h, is taken"), "{}", runs[0]);
    assert!(runs[1].contains("3 nutrition records") && runs[1].contains("50 mL/h and 0 mL/h left out"), "{}", runs[1]);
    assert_abs_diff_eq!(w.feed_ml_per_h.value_at(0.0), 30.0, epsilon = 1e-12);
    // The same rate charted twice is no conflict.
    let mut v = good();
    v["insulin"][1] = json!({ "time": "2026-03-01T09:00:00Z", "rate_u_per_h": 2.0 });
    assert!(parse(&v).unwrap().warnings.iter().all(|x| x.code != "simultaneous_records"));
}

#[test]
fn readings_at_one_minute_are_merged_or_averaged_and_never_block_the_window() {
    // The same reading twice (the same instant written with another offset): merged.
    let mut v = good();
    v["glucose"][1] = json!({ "time": "2026-03-02T10:00:00+00:00", "value": 170, "unit": "mg/dL" });
    let w = parse(&v).unwrap();
    assert_eq!(w.data.glucose.len(), 2);
    assert_eq!(w.merged_readings.len(), 1);
    assert!(w.merged_readings[0].identical());
    // A meter and a lab value in the same minute: averaged, both kept in the record.
    let mut v = good();
    v["glucose"][1] = json!({ "time": "2026-03-02T10:00:40Z", "value": 180, "unit": "mg/dL" });
    let w = parse(&v).unwrap();
    assert_eq!(w.data.glucose.len(), 2);
    assert_abs_diff_eq!(w.data.glucose[0].glucose_mg_dl, 175.0, epsilon = 1e-9);
    assert_eq!(w.merged_readings[0].values_mg_dl, vec![170.0, 180.0]);
    assert!(!w.merged_readings[0].identical());
    // An identical insulin record twice is one change.
    let mut v = good();
    v["insulin"].as_array_mut().unwrap().push(json!({ "time": "2026-03-02T09:00:00Z", "rate_u_per_h": 3.5 }));
    assert_eq!(parse(&v).unwrap().data.insulin_u_per_h.changes.len(), 1);
}

#[test]
fn a_planned_feed_stop_may_lie_up_to_two_hours_ahead_and_no_further() {
    let mut v = good();
    v["nutrition"]
        .as_array_mut()
        .unwrap()
        .push(json!({ "time": "2026-03-02T14:30:00Z", "rate_ml_per_h": 0, "planned": true }));
    let w = parse(&v).unwrap();
    assert_abs_diff_eq!(w.data.nutrition_mg_dl_per_h.value_at(1.0), 0.0);
    assert!(w.data.nutrition_mg_dl_per_h.value_at(0.0) > 0.0);
    assert_abs_diff_eq!(w.sustained_nutrition_mg_dl_per_h.value_at(1.0), 0.0);
    refused(
        |v| {
            v["nutrition"]
                .as_array_mut()
                .unwrap()
                .push(json!({ "time": "2026-03-02T16:30:00Z", "rate_ml_per_h": 0, "planned": true }));
        },
        "planned_too_far_ahead",
        "/nutrition/1/time",
    );
    refused(
        |v| {
            v["nutrition"].as_array_mut().unwrap().push(json!({ "time": "2026-03-02T14:30:00Z", "rate_ml_per_h": 0 }));
        },
        "after_decision_time",
        "/nutrition/1/time",
    );
    refused(|v| v["nutrition"][0]["route"] = json!("oral"), "wrong_type", "/nutrition/0/route");
}

#[test]
fn boluses_subcutaneous_insulin_and_conditions_are_read_or_refused_by_field() {
    let mut v = good();
    v["insulin_boluses"] = json!([{ "time": "2026-03-02T13:00:00Z", "units": 4 }]);
    v["subcutaneous_insulin"] = json!([{ "time": "2026-03-01T20:00:00Z", "units": 20, "kind": "basal" }]);
    let w = parse(&v).unwrap();
    assert_eq!(w.insulin_boluses, vec![Bolus { t_h: -1.0, units: 4.0 }]);
    // The bolus reaches the model as 4 U over one minute, never the rate in force.
    let model = w.model_insulin_u_per_h();
    assert_abs_diff_eq!(model.value_at(-1.0 + 0.5 / 60.0), 3.5 + 240.0, epsilon = 1e-9);
    assert_abs_diff_eq!(w.data.insulin_u_per_h.value_at(-1.0 + 0.5 / 60.0), 3.5);
    assert!(w.subcutaneous_insulin[0].acting_at(0.0));
    refused(
        |v| v["insulin_boluses"] = json!([{ "time": "2026-03-02T13:00:00Z", "units": 0 }]),
        "out_of_range",
        "/insulin_boluses/0/units",
    );
    refused(
        |v| v["insulin_boluses"] = json!([{ "time": "2026-03-02T15:00:00Z", "units": 2 }]),
        "after_decision_time",
        "/insulin_boluses/0/time",
    );
    refused(
        |v| v["subcutaneous_insulin"] = json!([{ "time": "2026-03-02T13:00:00Z", "units": 8, "kind": "ultra" }]),
        "wrong_type",
        "/subcutaneous_insulin/0/kind",
    );
    refused(|v| v["conditions"] = json!(["dka"]), "unsupported_condition", "/conditions/0");
    let mut v = good();
    v["conditions"] = json!(["hhs"]);
    let Err(WindowError::Invalid(issues)) = parse(&v) else { panic!() };
    assert!(issues[0].message.contains("HHS protocol"), "{}", issues[0].message);
}

#[test]
fn records_after_the_decision_time_are_refused() {
    refused(|v| v["glucose"][2]["time"] = json!("2026-03-02T14:00:01Z"), "after_decision_time", "/glucose/2/time");
    refused(|v| v["nutrition"][0]["time"] = json!("2026-03-03T00:00:00Z"), "after_decision_time", "/nutrition/0/time");
}

#[test]
fn unknown_units_are_refused_never_guessed() {
    for unit in ["mg/dl", "mmol/l", "mgdl", ""] {
        refused(|v| v["glucose"][0]["unit"] = json!(unit), "unknown_unit", "/glucose/0/unit");
    }
}

#[test]
fn negative_values_are_refused() {
    refused(|v| v["glucose"][0]["value"] = json!(-5), "negative", "/glucose/0/value");
    refused(|v| v["insulin"][0]["rate_u_per_h"] = json!(-1), "negative", "/insulin/0/rate_u_per_h");
    refused(|v| v["nutrition"][0]["rate_ml_per_h"] = json!(-1), "negative", "/nutrition/0/rate_ml_per_h");
    refused(|v| v["nutrition"][0]["carbs_g_per_l"] = json!(-1), "negative", "/nutrition/0/carbs_g_per_l");
    refused(|v| v["weight_kg"] = json!(-70), "negative", "/weight_kg");
}

#[test]
fn values_outside_their_ranges_are_refused() {
    refused(|v| v["glucose"][0]["value"] = json!(0.5), "out_of_range", "/glucose/0/value");
    // Below the range but a plausible mmol/L value, beside mg/dL values: mixed units.
    refused(|v| v["glucose"][0]["value"] = json!(9.9), "likely_mmol_per_l", "/glucose/0/unit");
    refused(|v| v["glucose"][0]["value"] = json!(1500.1), "out_of_range", "/glucose/0/value");
    // 90 mmol/L is 1621 mg/dL: the range applies after conversion.
    refused(|v| v["glucose"][1]["value"] = json!(2000), "out_of_range", "/glucose/1/value");
    // 90 "mmol/L" is 1621 mg/dL, beyond the range, and a plausible mg/dL value.
    refused(|v| v["glucose"][1]["value"] = json!(90), "likely_mg_per_dl", "/glucose/1/unit");
    refused(|v| v["insulin"][1]["rate_u_per_h"] = json!(100.5), "out_of_range", "/insulin/1/rate_u_per_h");
    refused(|v| v["nutrition"][0]["rate_ml_per_h"] = json!(501), "out_of_range", "/nutrition/0/rate_ml_per_h");
    refused(|v| v["nutrition"][0]["carbs_g_per_l"] = json!(501), "out_of_range", "/nutrition/0/carbs_g_per_l");
    refused(|v| v["weight_kg"] = json!(5), "out_of_range", "/weight_kg");
    // The ends are accepted.
    let mut v = good();
    v["glucose"][0]["value"] = json!(10);
    v["insulin"][1]["rate_u_per_h"] = json!(100);
    v["nutrition"][0]["rate_ml_per_h"] = json!(500);
    assert!(parse(&v).is_ok());
}

#[test]
fn a_window_without_glucose_is_refused() {
    refused(|v| v["glucose"] = json!([]), "no_glucose", "/glucose");
    refused(|v| drop(v.as_object_mut().unwrap().remove("glucose")), "no_glucose", "/glucose");
    refused(
        |v| v["glucose"] = json!([{ "time": "2026-03-01T10:00:00Z", "value": 150, "unit": "mg/dL" }]),
        "no_glucose_in_window",
        "/glucose",
    );
}

#[test]
fn an_unknown_protocol_is_refused() {
    refused(|v| v["protocol"] = json!("C"), "unknown_protocol", "/protocol");
}

#[test]
fn bad_patient_ids_are_refused() {
    refused(|v| v["patient_id"] = json!("  "), "required", "/patient_id");
    refused(|v| v["patient_id"] = json!("x".repeat(129)), "too_long", "/patient_id");
    refused(|v| v["patient_id"] = json!("a\u{0}b"), "invalid_characters", "/patient_id");
}

#[test]
fn a_bad_target_override_is_refused() {
    refused(|v| v["target_mg_dl"] = json!({ "low": 180, "high": 140 }), "invalid_target", "/target_mg_dl");
    refused(|v| v["target_mg_dl"] = json!({ "low": 60, "high": 140 }), "invalid_target", "/target_mg_dl");
    refused(|v| v["target_mg_dl"] = json!({ "low": 140 }), "required", "/target_mg_dl/high");
    let mut v = good();
    v["target_mg_dl"] = json!({ "low": 110, "high": 140 });
    assert_eq!(parse(&v).unwrap().target_override_mg_dl, Some(TargetRange { low: 110.0, high: 140.0 }));
}

#[test]
fn too_many_records_are_refused() {
    let many: Vec<Value> = (0..=MAX_RECORDS_PER_LIST)
        .map(|k| json!({ "time": format!("2026-03-02T{:02}:{:02}:{:02}Z", k / 3600 % 14, k / 60 % 60, k % 60), "value": 150, "unit": "mg/dL" }))
        .collect();
    refused(|v| v["glucose"] = json!(many), "too_many_records", "/glucose");
}

#[test]
fn every_issue_is_reported_at_once() {
    let mut v = good();
    v["glucose"][0]["unit"] = json!("mg/dl");
    v["insulin"][1]["rate_u_per_h"] = json!(-1);
    v["protocol"] = json!("Z");
    let issues = parse(&v).unwrap_err().issues().to_vec();
    let pointers: Vec<&str> = issues.iter().map(|i| i.pointer.as_str()).collect();
    assert_eq!(pointers, ["/protocol", "/glucose/0/unit", "/insulin/1/rate_u_per_h"]);
}

#[test]
fn pointers_escape_slashes_and_tildes() {
    assert_eq!(pointer(["a/b", "c~d", "0"]), "/a~1b/c~0d/0");
}

/// True when a message names a Rust type or serde's words rather than the JSON a user sent.
fn speaks_rust(message: &str) -> bool {
    [
        "struct ",
        "f64",
        "f32",
        "usize",
        "u64",
        "i64",
        "Vec<",
        "Option<",
        "TargetRequest",
        "WindowRequest",
        "Record",
        "elements",
        "sequence",
        "map,",
    ]
    .iter()
    .any(|w| message.contains(w))
}

#[test]
fn wrong_types_are_told_in_the_words_of_json_not_of_rust() {
    let cases = [
        (json!({"weight_kg": "heavy"}), "/weight_kg", "weight_kg must be a number, not a string"),
        (
            json!({"target_mg_dl": 5}),
            "/target_mg_dl",
            "target_mg_dl must be an object with \"low\" and \"high\" (mg/dL), not a number",
        ),
        (json!({"glucose": {"a": 1}}), "/glucose", "glucose must be an array, not an object"),
        (
            json!({"glucose": [{"time": "2026-03-02T13:00:00Z", "value": true, "unit": "mg/dL"}]}),
            "/glucose/0/value",
            "glucose/0/value must be a number, not true or false",
        ),
    ];
    for (patch, pointer, message) in cases {
        let mut v = good();
        for (k, x) in patch.as_object().unwrap() {
            v[k] = x.clone();
        }
        let e = parse(&v).unwrap_err();
        let issue = &e.issues()[0];
        assert_eq!((issue.pointer.as_str(), issue.message.as_str()), (pointer, message));
    }
    for body in ["[]", "[1, 2]", "5", "\"window\"", "null"] {
        let e = Window::from_json(body.as_bytes(), &Charts::shipped()).unwrap_err();
        let issue = &e.issues()[0];
        assert!(issue.message.starts_with("the body must be "), "{body}: {}", issue.message);
        assert!(!speaks_rust(&issue.message), "{body}: {}", issue.message);
    }
    let mut v = good();
    v["weight"] = json!(80);
    let e = parse(&v).unwrap_err();
    assert!(e.issues()[0].message.starts_with("weight is not a field here"), "{}", e.issues()[0].message);
    assert!(!speaks_rust(&e.issues()[0].message));
}

fn with_glucose(values: &[(f64, &str)]) -> Value {
    let mut v = good();
    v["glucose"] = values
        .iter()
        .enumerate()
        .map(|(k, (value, unit))| json!({ "time": format!("2026-03-02T{:02}:00:00Z", 2 + k), "value": value, "unit": unit }))
        .collect();
    v
}

#[test]
fn mmol_per_l_values_labelled_mg_dl_are_refused_with_what_to_send() {
    let v = with_glucose(&[(11.2, "mg/dL"), (13.5, "mg/dL"), (16.0, "mg/dL"), (12.1, "mg/dL")]);
    let e = parse(&v).unwrap_err();
    let issue = e.issues().iter().find(|i| i.code == "likely_mmol_per_l").expect("refused as mmol/L");
    assert_eq!(issue.pointer, "/glucose/0/unit");
    assert!(issue.message.contains("11.2-16") && issue.message.contains("\"unit\": \"mmol/L\""), "{}", issue.message);
    assert_eq!(e.issues().len(), 1, "one issue, not one per value: {:?}", e.issues());
}

#[test]
fn a_mmol_value_below_the_range_among_mg_dl_values_says_units_look_mixed() {
    let v = with_glucose(&[(150.0, "mg/dL"), (6.5, "mg/dL"), (170.0, "mg/dL")]);
    let e = parse(&v).unwrap_err();
    let issue = &e.issues()[0];
    assert_eq!((issue.code, issue.pointer.as_str()), ("likely_mmol_per_l", "/glucose/1/unit"));
    assert!(issue.message.starts_with("units look mixed"), "{}", issue.message);
}

#[test]
fn a_genuine_low_among_normal_values_is_still_accepted() {
    let v = with_glucose(&[(150.0, "mg/dL"), (32.0, "mg/dL"), (120.0, "mg/dL")]);
    assert!(parse(&v).is_ok());
}

#[test]
fn mg_dl_values_labelled_mmol_per_l_are_refused() {
    // 40-80 "mmol/L" would be 720-1440 mg/dL: inside the accepted range, and a hypo read as a
    // hyperglycaemic crisis.
    let v = with_glucose(&[(45.0, "mmol/L"), (60.0, "mmol/L"), (80.0, "mmol/L")]);
    let e = parse(&v).unwrap_err();
    assert_eq!(e.issues()[0].code, "likely_mg_per_dl");
    let v = with_glucose(&[(8.0, "mmol/L"), (150.0, "mmol/L"), (9.0, "mmol/L")]);
    let e = parse(&v).unwrap_err();
    assert_eq!((e.issues()[0].code, e.issues()[0].pointer.as_str()), ("likely_mg_per_dl", "/glucose/1/unit"));
}

mod hostile_input {
    use super::*;
    use proptest::prelude::*;

    /// Replaces the value at a random path of a good window with a random JSON value.
    fn mutate(node: &mut Value, path: &[usize], replacement: Value) {
        let Some((&k, rest)) = path.split_first() else {
            *node = replacement;
            return;
        };
        match node {
            Value::Object(m) if !m.is_empty() => {
                let key = m.keys().nth(k % m.len()).unwrap().clone();
                mutate(m.get_mut(&key).unwrap(), rest, replacement);
            }
            Value::Array(a) if !a.is_empty() => {
                let n = a.len();
                mutate(&mut a[k % n], rest, replacement);
            }
            _ => *node = replacement,
        }
    }

    fn any_json() -> impl Strategy<Value = Value> {
        let leaf = prop_oneof![
            Just(Value::Null),
            any::<bool>().prop_map(Value::from),
            any::<f64>().prop_filter("finite", |x| x.is_finite()).prop_map(Value::from),
            any::<i64>().prop_map(Value::from),
            ".{0,40}".prop_map(Value::from),
            Just(json!("2026-03-02T13:00:00Z")),
            Just(json!("mmol/L")),
        ];
        leaf.prop_recursive(3, 24, 4, |inner| {
            prop_oneof![
                prop::collection::vec(inner.clone(), 0..4).prop_map(Value::from),
                prop::collection::btree_map(".{0,8}", inner, 0..4).prop_map(|m| Value::Object(m.into_iter().collect())),
            ]
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 1000, rng_seed: proptest::test_runner::RngSeed::Fixed(5), ..ProptestConfig::default() })]

        #[test]
        fn random_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..400)) {
            let _ = Window::from_json(&bytes, &Charts::shipped());
        }

        #[test]
        fn a_mutated_window_is_refused_or_accepted_but_never_panics(
            path in prop::collection::vec(0usize..8, 0..4), replacement in any_json()
        ) {
            let mut v = good();
            mutate(&mut v, &path, replacement);
            let charts = Charts::shipped();
            match Window::from_json(v.to_string().as_bytes(), &charts) {
                Ok(w) => {
                    // Whatever was accepted can be advised on.
                    let chart = charts.get(&w.protocol_id).unwrap();
                    prop_assert!(crate::advice::advise(&w, chart, &Default::default()).is_ok());
                }
                Err(WindowError::Invalid(issues)) => {
                    prop_assert!(!issues.is_empty() && issues.iter().all(|i| i.pointer.starts_with('/') || i.pointer.is_empty()));
                    for i in &issues {
                        prop_assert!(!speaks_rust(&i.message), "{}", i.message);
                    }
                }
                Err(WindowError::Malformed(_)) => {}
            }
        }
    }
}

#[test]
fn dextrose_enters_the_model_as_glucose_input_in_the_glucose_volume() {
    let mut v = good();
    v["dextrose"] = json!([
        { "time": "2026-03-02T11:00:00Z", "grams": 25 },
        { "start": "2026-03-02T12:00:00Z", "grams_per_h": 5 }
    ]);
    let w = parse(&v).unwrap();
    let plain = parse(&good()).unwrap();
    let feed = plain.data.nutrition_mg_dl_per_h.value_at(-1.5);
    let per_g = units::dextrose_rise_mg_dl(1.0, 82.0);
    // The bolus: its 25 g over one minute, from 3 h before the decision.
    assert_abs_diff_eq!(
        w.data.nutrition_mg_dl_per_h.value_at(-3.0 + 0.5 / 60.0) - feed,
        25.0 * per_g * 60.0,
        epsilon = 1e-9
    );
    assert_abs_diff_eq!(w.data.nutrition_mg_dl_per_h.value_at(-3.0 + 1.5 / 60.0), feed, epsilon = 1e-9);
    // The infusion runs on to the decision and past it: the controller's nutrition term has it.
    assert_abs_diff_eq!(w.data.nutrition_mg_dl_per_h.value_at(0.0) - feed, 5.0 * per_g, epsilon = 1e-9);
    // The feed itself is as recorded.
    assert_eq!(w.feed_ml_per_h, plain.feed_ml_per_h);
}

#[test]
fn a_dextrose_record_is_a_bolus_or_an_infusion_in_range_and_before_the_decision() {
    refused(|v| v["dextrose"] = json!([{ "time": "2026-03-02T11:00:00Z" }]), "dextrose_shape", "/dextrose/0");
    refused(
        |v| v["dextrose"] = json!([{ "time": "2026-03-02T11:00:00Z", "grams": 25, "grams_per_h": 5 }]),
        "dextrose_shape",
        "/dextrose/0",
    );
    refused(
        |v| v["dextrose"] = json!([{ "time": "2026-03-02T11:00:00Z", "grams": 250 }]),
        "out_of_range",
        "/dextrose/0/grams",
    );
    refused(
        |v| v["dextrose"] = json!([{ "time": "2026-03-02T11:00:00Z", "grams": 0 }]),
        "out_of_range",
        "/dextrose/0/grams",
    );
    refused(
        |v| v["dextrose"] = json!([{ "time": "2026-03-02T15:00:00Z", "grams": 25 }]),
        "after_decision_time",
        "/dextrose/0/time",
    );
    refused(
        |v| {
            v["dextrose"] =
                json!([{ "start": "2026-03-02T12:00:00Z", "end": "2026-03-02T11:00:00Z", "grams_per_h": 5 }])
        },
        "end_before_start",
        "/dextrose/0/end",
    );
    refused(
        |v| v["dextrose"] = json!([{ "start": "2026-03-02T12:00:00", "grams_per_h": 5 }]),
        "time_without_offset",
        "/dextrose/0/start",
    );
    refused(
        |v| v["dextrose"] = json!([{ "start": "2026-03-02T12:00:00Z", "grams_per_h": 500 }]),
        "out_of_range",
        "/dextrose/0/grams_per_h",
    );
}

#[test]
fn too_little_data_makes_the_model_unavailable_and_a_short_window_is_flagged() {
    use crate::control::Unavailable;
    let charts = Charts::shipped();
    let chart = charts.get("A").unwrap();
    // The typical example, its glucose cut to the last `hours` before the decision.
    let cut_to = |hours: f64| {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/window-typical.json");
        let mut v: Value = serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap();
        let decision = OffsetDateTime::parse(v["decision_time"].as_str().unwrap(), &Rfc3339).unwrap();
        v["glucose"].as_array_mut().unwrap().retain(|g| {
            let t = OffsetDateTime::parse(g["time"].as_str().unwrap(), &Rfc3339).unwrap();
            (decision - t).as_seconds_f64() <= hours * 3600.0
        });
        parse(&v).unwrap()
    };
    let hourly = |h: usize| cut_to(h as f64 + 0.2);
    let three = crate::advice::advise(&hourly(3), chart, &Default::default()).unwrap();
    assert_eq!(three.decision.controller.unwrap_err(), Unavailable::TooLittleData);
    let eleven = crate::advice::advise(&hourly(11), chart, &Default::default()).unwrap();
    assert_eq!(eleven.decision.controller.unwrap_err(), Unavailable::TooLittleData);
    let thirteen = crate::advice::advise(&hourly(13), chart, &Default::default()).unwrap();
    assert!(thirteen.decision.controller.is_ok(), "{:?}", thirteen.decision.controller);
    assert!(thirteen.warnings.iter().any(|w| w.code == "short_window"), "{:?}", thirteen.warnings);
    assert!((12.0..20.0).contains(&thirteen.glucose_span_h), "{}", thirteen.glucose_span_h);
    let whole = crate::advice::advise(&cut_to(24.0), chart, &Default::default()).unwrap();
    assert!(whole.decision.controller.is_ok() && !whole.warnings.iter().any(|w| w.code == "short_window"));
}
