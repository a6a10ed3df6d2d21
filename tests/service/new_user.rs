//! What a new user hit, one test (or more) per defect, through the application layer (with a
//! pinned clock) and through the real router. Each failed on the code before the application
//! layer existed.

use crate::common::app::{example, is_problem, spawn_app};
use crate::common::db::Backend;
use axum::body::Body;
use axum::http::{Method, Request, StatusCode};
use glycemic_cds::keys::Role;
use glycemic_cds::service::{Caller, RequestContext, ServiceError};
use serde_json::{Value, json};
use time::OffsetDateTime;
use time::macros::datetime;

fn integration() -> Caller {
    Caller { key_id: "test-integration".into(), role: Role::Integration, user: None }
}

fn ctx() -> RequestContext {
    RequestContext { request_id: "test-request".into(), idempotency_key: None }
}

/// The typical example's decision time, so that the clock checks pass.
const TYPICAL_DECISION: OffsetDateTime = datetime!(2026-03-02 14:00 UTC);

fn window_with_decision(time: &str) -> Value {
    let mut w = example("window-typical.json");
    let shift = OffsetDateTime::parse(time, &time::format_description::well_known::Rfc3339).unwrap()
        - OffsetDateTime::parse(w["decision_time"].as_str().unwrap(), &time::format_description::well_known::Rfc3339)
            .unwrap();
    let moved = |t: &Value| {
        let t = OffsetDateTime::parse(t.as_str().unwrap(), &time::format_description::well_known::Rfc3339).unwrap();
        json!(glycemic_cds::units::rfc3339(t + shift))
    };
    w["decision_time"] = json!(time);
    for list in ["glucose", "insulin", "nutrition"] {
        for r in w[list].as_array_mut().unwrap() {
            r["time"] = moved(&r["time"]);
        }
    }
    w
}

// 1. Glucose in the wrong unit.

#[tokio::test]
async fn mmol_per_l_values_sent_as_mg_dl_are_refused_not_advised() {
    let app = spawn_app(Backend::Sqlite).await;
    let mut w = example("window-typical.json");
    for (k, g) in w["glucose"].as_array_mut().unwrap().iter_mut().enumerate() {
        g["value"] = json!(11.0 + (k % 6) as f64);
    }
    let r = app.post_window(&w).await;
    is_problem(&r, 422, "invalid_window");
    assert_eq!(r.json["errors"][0]["code"], "likely_mmol_per_l");
    assert_eq!(r.json["errors"][0]["pointer"], "/glucose/0/unit");
    assert!(r.json["errors"][0]["message"].as_str().unwrap().contains("mmol/L"));
    assert_eq!(app.audit_count().await, 0);
}

// 2. The decision time against the clock.

#[tokio::test]
async fn a_decision_time_ahead_of_the_clock_is_refused_and_one_long_past_is_flagged() {
    let app = spawn_app(Backend::Sqlite).await;
    let body = example("window-typical.json").to_string().into_bytes();
    let ahead = TYPICAL_DECISION - time::Duration::minutes(6);
    let e = app.service.recommend(&integration(), ctx(), body.clone(), ahead).await.unwrap_err();
    match e {
        ServiceError::Window(w) => assert_eq!(w.issues()[0].code, "decision_time_in_future"),
        other => panic!("{other:?}"),
    }
    let slightly_ahead = TYPICAL_DECISION - time::Duration::minutes(4);
    let ok = app.service.recommend(&integration(), ctx(), body.clone(), slightly_ahead).await.unwrap();
    assert!(!ok.value.recommendation.warnings.iter().any(|w| w.code.starts_with("decision_time")));
    let later = TYPICAL_DECISION + time::Duration::minutes(61);
    let late = app.service.recommend(&integration(), ctx(), body, later).await.unwrap();
    assert!(late.value.recommendation.warnings.iter().any(|w| w.code == "decision_time_in_past"));
    assert_eq!(app.audit_count().await, 2, "the refused window stored nothing");
    // Through the router, with the real clock: a year ahead is refused.
    let next_year = OffsetDateTime::now_utc() + time::Duration::days(365);
    let r = app.post_window(&window_with_decision(&glycemic_cds::units::rfc3339(next_year))).await;
    is_problem(&r, 422, "invalid_window");
    assert_eq!(r.json["errors"][0]["code"], "decision_time_in_future");
}

// 3. An insulin effect the data do not show.

#[tokio::test]
async fn beta_at_its_lower_bound_makes_the_model_advice_unavailable_and_is_counted() {
    let app = spawn_app(Backend::Sqlite).await;
    let r = app.post_window(&example("window-insulin-effect-unknown.json")).await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);
    assert_eq!(r.json["lqg"]["status"], "unavailable");
    assert_eq!(r.json["lqg"]["reason"], "insulin_effect_not_identified");
    assert_eq!(r.json["model"]["params"]["beta_mg_dl_per_u"], 0.5);
    // Basal glucose is at its bound too: a model detail (S8), in the model's warnings, not an
    // alarm at the top.
    let codes: Vec<_> = r.json["warnings"].as_array().unwrap().iter().map(|w| w["code"].clone()).collect();
    assert!(!codes.contains(&json!("parameter_at_bound")), "{codes:?}");
    let model: Vec<_> = r.json["model"]["warnings"].as_array().unwrap().iter().map(|w| w["code"].clone()).collect();
    assert!(model.contains(&json!("parameter_at_bound")), "{model:?}");
    assert!(r.json["protocol"]["rate_u_per_h"].is_number(), "the protocol's advice is still given");
    let m = app.send(Method::GET, "/metrics", None, None).await.text;
    assert!(m.contains("lqg=\"insulin_effect_not_identified\""), "{m}");
    assert!(m.contains("recommendation_warnings_total{code=\"forecast_unavailable\"} 1"), "{m}");
}

// 4. The last page.

#[tokio::test]
async fn the_last_page_has_no_cursor_even_when_it_is_full() {
    let app = spawn_app(Backend::Sqlite).await;
    for _ in 0..4 {
        assert_eq!(app.post_window(&example("window-typical.json")).await.status, StatusCode::CREATED);
    }
    let page = app.send(Method::GET, "/v1/recommendations?limit=2", Some(Role::Auditor), None).await;
    let cursor = page.json["next_cursor"].as_str().expect("a second page exists").to_string();
    let last =
        app.send(Method::GET, &format!("/v1/recommendations?limit=2&cursor={cursor}"), Some(Role::Auditor), None).await;
    assert_eq!(last.json["items"].as_array().unwrap().len(), 2);
    assert_eq!(last.json["next_cursor"], Value::Null, "{}", last.text);
    let all = app.send(Method::GET, "/v1/recommendations?limit=4", Some(Role::Auditor), None).await;
    assert_eq!(all.json["next_cursor"], Value::Null);
}

// 5. Feedback that means something.

#[tokio::test]
async fn an_acceptance_names_an_advice_and_a_second_feedback_must_correct_the_first() {
    let app = spawn_app(Backend::Sqlite).await;
    let rec = app.post_window(&example("window-typical.json")).await.json;
    let id = rec["id"].as_str().unwrap();
    let (lqg, protocol) =
        (rec["lqg"]["rate_u_per_h"].as_f64().unwrap(), rec["protocol"]["rate_u_per_h"].as_f64().unwrap());
    assert!((lqg - protocol).abs() > 0.1, "the example's advices differ: {lqg} and {protocol}");
    let uri = format!("/v1/recommendations/{id}/feedback");
    let post = |body: Value| {
        let uri = uri.clone();
        let app = &app;
        async move { app.send(Method::POST, &uri, Some(Role::Clinician), Some(&body)).await }
    };
    let r = post(json!({ "outcome": "accepted", "rate_given_u_per_h": lqg + protocol + 1.0 })).await;
    is_problem(&r, 422, "invalid_feedback");
    assert_eq!(r.json["errors"][0]["code"], "rate_matches_no_advice");
    let r = post(json!({ "outcome": "accepted", "arm": "lqg", "rate_given_u_per_h": protocol })).await;
    assert_eq!(r.json["errors"][0]["code"], "rate_does_not_match_arm", "{}", r.text);
    let r = post(json!({ "outcome": "accepted" })).await;
    assert_eq!(r.json["errors"][0]["pointer"], "/arm");
    assert_eq!(app.audit_count().await, 1, "refusals stored nothing");

    let first = post(json!({ "outcome": "accepted", "rate_given_u_per_h": lqg })).await;
    assert_eq!(first.status, StatusCode::CREATED, "{}", first.text);
    assert_eq!(first.json["arm"], "lqg", "the rate names the arm");
    let first_id = first.json["id"].as_str().unwrap().to_string();
    let again = post(json!({ "outcome": "accepted", "arm": "protocol" })).await;
    is_problem(&again, 409, "feedback_exists");
    assert!(again.json["detail"].as_str().unwrap().contains(&first_id));
    let wrong =
        post(json!({ "outcome": "accepted", "arm": "protocol", "corrects": "3f1e2d3c-4b5a-4968-8776-a5b4c3d2e1f0" }))
            .await;
    is_problem(&wrong, 409, "feedback_exists");
    let fix = post(json!({ "outcome": "accepted", "arm": "protocol", "corrects": first_id })).await;
    assert_eq!(fix.status, StatusCode::CREATED, "{}", fix.text);
    assert_eq!(fix.json["rate_given_u_per_h"], json!(protocol));
    let got = app.send(Method::GET, &format!("/v1/recommendations/{id}"), Some(Role::Clinician), None).await;
    let current: Vec<_> =
        got.json["feedback"].as_array().unwrap().iter().filter(|f| f["superseded_by"].is_null()).collect();
    assert_eq!(current.len(), 1, "one current feedback");
    assert_eq!(current[0]["id"], fix.json["id"]);
    assert_eq!(app.audit_count().await, 3);
}

#[tokio::test]
async fn concurrent_corrections_of_one_feedback_store_only_one() {
    let app = spawn_app(Backend::Sqlite).await;
    let id = app.post_window(&example("window-typical.json")).await.json["id"].as_str().unwrap().to_string();
    let uri = format!("/v1/recommendations/{id}/feedback");
    let first = app
        .send(Method::POST, &uri, Some(Role::Clinician), Some(&json!({ "outcome": "accepted", "arm": "protocol" })))
        .await;
    let first_id = first.json["id"].as_str().unwrap().to_string();
    let body = json!({ "outcome": "overridden", "rate_given_u_per_h": 1.0, "reason": "r", "corrects": first_id });
    let replies = futures_join(&app, &uri, &body, 6).await;
    let created = replies.iter().filter(|s| **s == StatusCode::CREATED).count();
    assert_eq!(created, 1, "{replies:?}");
    assert!(replies.iter().all(|s| *s == StatusCode::CREATED || *s == StatusCode::CONFLICT), "{replies:?}");
    assert_eq!(app.audit_count().await, 3);
}

async fn futures_join(app: &crate::common::app::TestApp, uri: &str, body: &Value, n: usize) -> Vec<StatusCode> {
    let mut handles = Vec::new();
    for _ in 0..n {
        let router = app.router.clone();
        let req = Request::builder()
            .method(Method::POST)
            .uri(uri)
            .header("authorization", format!("Bearer {}", app.keys[&Role::Clinician]))
            .header("content-type", "application/json")
            .body(Body::from(body.to_string()))
            .unwrap();
        handles.push(tokio::spawn(async move { tower::ServiceExt::oneshot(router, req).await.unwrap().status() }));
    }
    let mut out = Vec::new();
    for h in handles {
        out.push(h.await.unwrap());
    }
    out
}

// 6. Authentication failures that say what is wrong.

#[tokio::test]
async fn each_authentication_failure_has_its_own_code_and_bearer_is_case_insensitive() {
    let app = spawn_app(Backend::Sqlite).await;
    let send = |auth: Option<String>| {
        let mut req = Request::builder().method(Method::GET).uri("/v1/recommendations");
        if let Some(a) = auth {
            req = req.header("authorization", a);
        }
        app.raw(req.body(Body::empty()).unwrap())
    };
    is_problem(&send(None).await, 401, "missing_authorization");
    is_problem(&send(Some("Basic abc".into())).await, 401, "malformed_authorization");
    is_problem(&send(Some("Bearer".into())).await, 401, "malformed_authorization");
    is_problem(&send(Some("Bearer gcds_nope".into())).await, 401, "unknown_key");
    let key = &app.keys[&Role::Auditor];
    let wrong_secret = format!("{}{}", &key[..key.len() - 4], "0000");
    is_problem(&send(Some(format!("Bearer {wrong_secret}"))).await, 401, "unknown_key");
    for scheme in ["bearer", "BEARER", "Bearer"] {
        let r = send(Some(format!("{scheme} {key}"))).await;
        assert_eq!(r.status, StatusCode::OK, "{scheme}: {}", r.text);
    }
}

// 7. Errors in the words of JSON.

#[tokio::test]
async fn a_wrong_type_is_explained_without_rust_type_names() {
    let app = spawn_app(Backend::Sqlite).await;
    let mut w = example("window-typical.json");
    w["target_mg_dl"] = json!("high");
    let r = app.post_window(&w).await;
    is_problem(&r, 422, "invalid_window");
    let message = r.json["errors"][0]["message"].as_str().unwrap();
    assert_eq!(message, "target_mg_dl must be an object with \"low\" and \"high\" (mg/dL), not a string");
    let r = app.post_window(&json!([])).await;
    assert_eq!(r.json["errors"][0]["message"], "the body must be a JSON object, not an array");
}

// 10. Numbers at a clinically meaningful precision.

fn decimals(v: &Value, path: &str, worst: &mut Vec<(String, usize)>) {
    match v {
        Value::Number(n) => {
            let text = n.to_string();
            let d = text.split_once('.').map_or(0, |(_, f)| f.len());
            if d > 5 {
                worst.push((path.to_string(), d));
            }
        }
        Value::Array(a) => a.iter().enumerate().for_each(|(k, x)| decimals(x, &format!("{path}/{k}"), worst)),
        Value::Object(o) => o.iter().for_each(|(k, x)| decimals(x, &format!("{path}/{k}"), worst)),
        _ => {}
    }
}

#[tokio::test]
async fn numbers_are_rounded_the_same_in_the_answer_and_the_audit_record() {
    let app = spawn_app(Backend::Sqlite).await;
    let r = app.post_window(&example("window-typical.json")).await;
    let mut worst = Vec::new();
    decimals(&r.json, "", &mut worst);
    assert!(worst.is_empty(), "numbers at full precision: {worst:?}");
    let bg = r.json["lqg"]["state_estimate_mg_dl"].as_f64().unwrap();
    assert!(((bg * 10.0).round() - bg * 10.0).abs() < 1e-9, "glucose to 0.1 mg/dL: {bg}");
    let id = r.json["id"].as_str().unwrap();
    let stored = app.send(Method::GET, &format!("/v1/recommendations/{id}"), Some(Role::Auditor), None).await;
    for key in ["lqg", "model", "forecast", "protocol"] {
        assert_eq!(stored.json[key], r.json[key], "{key}");
    }
}

// 13. Small things.

#[tokio::test]
async fn a_trailing_slash_is_served_and_a_201_says_where_the_record_is() {
    let app = spawn_app(Backend::Sqlite).await;
    let r = app.send(Method::GET, "/healthz/", None, None).await;
    assert_eq!(r.status, StatusCode::OK);
    let created = app
        .send(Method::POST, "/v1/recommendations/", Some(Role::Integration), Some(&example("window-typical.json")))
        .await;
    assert_eq!(created.status, StatusCode::CREATED, "{}", created.text);
    let location = created.headers["location"].to_str().unwrap().to_string();
    assert_eq!(location, format!("/v1/recommendations/{}", created.json["id"].as_str().unwrap()));
    let got = app.send(Method::GET, &location, Some(Role::Clinician), None).await;
    assert_eq!(got.status, StatusCode::OK);
    let m = app.send(Method::GET, "/metrics", None, None).await.text;
    assert!(m.contains("http_request_duration_seconds_count{method=\"POST\",route=\"/v1/recommendations\"}"), "{m}");
}

#[test]
fn the_docker_context_leaves_out_local_outputs_and_the_image_checks_its_health() {
    let ignore = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/.dockerignore")).unwrap();
    assert!(ignore.lines().any(|l| l.trim() == "out/" || l.trim() == "out"), "{ignore}");
    let dockerfile = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/Dockerfile")).unwrap();
    assert!(dockerfile.contains("HEALTHCHECK") && dockerfile.contains("glycemic-cds\", \"healthcheck"), "{dockerfile}");
    // Every file outside src/ that the build reads (`include_str!`) is copied into the image's
    // build stage: protocols/, priors/, openapi.yaml.
    let mut outside = std::collections::BTreeSet::new();
    let mut dirs = vec![std::path::PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/src"))];
    while let Some(dir) = dirs.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                dirs.push(path);
            } else if path.extension().is_some_and(|e| e == "rs") {
                let text = std::fs::read_to_string(&path).unwrap();
                for part in text.split("include_str!(\"").skip(1) {
                    let read = path.parent().unwrap().join(part.split('"').next().unwrap()).canonicalize().unwrap();
                    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).canonicalize().unwrap();
                    let top = read.strip_prefix(&root).unwrap().components().next().unwrap();
                    let top = top.as_os_str().to_string_lossy().into_owned();
                    if top != "src" {
                        outside.insert(top);
                    }
                }
            }
        }
    }
    assert!(outside.contains("priors") && outside.contains("protocols"), "{outside:?}");
    for top in &outside {
        assert!(
            dockerfile.lines().any(|l| l.starts_with(&format!("COPY {top} "))),
            "the Dockerfile does not copy {top}"
        );
    }
}
