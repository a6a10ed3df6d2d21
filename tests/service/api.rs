//! The HTTP API through the real router: every endpoint, every error class, the role matrix,
//! idempotency, paging and filters. Every response is checked against `openapi.yaml`.

use crate::common::app::{Reply, TestApp, captured_logs, example, is_problem, spawn_app, spawn_app_with, spec};
use crate::common::db::Backend;
use axum::body::Body;
use axum::http::{Method, Request, StatusCode};
use glycemic_cds::api::ServiceConfig;
use glycemic_cds::keys::Role;
use serde_json::{Value, json};

async fn a_typical_window_is_advised_audited_and_readable_with_its_window(backend: Backend) {
    let app = spawn_app(backend).await;
    let window = example("window-typical.json");
    let created = app.post_window(&window).await;
    assert_eq!(created.status, StatusCode::CREATED, "{}", created.text);
    assert_eq!(created.json["lqg"]["status"], "available");
    assert_eq!(created.json["audit"]["sequence"], 1);
    let id = created.json["id"].as_str().unwrap();
    for role in [Role::Clinician, Role::Auditor] {
        let got = app.send(Method::GET, &format!("/v1/recommendations/{id}"), Some(role), None).await;
        assert_eq!(got.status, StatusCode::OK);
        assert_eq!(got.json["window"], window, "the window is stored as received");
        assert_eq!(got.json["feedback"], json!([]));
        assert_eq!(got.json["audit"], created.json["audit"]);
        assert_eq!(got.json["lqg"], created.json["lqg"]);
    }
    assert_eq!(app.audit_count().await, 1);
}

async fn feedback_is_appended_to_the_log_and_shown_with_its_recommendation(backend: Backend) {
    let app = spawn_app(backend).await;
    let id = app.post_window(&example("window-typical.json")).await.json["id"].as_str().unwrap().to_string();
    let uri = format!("/v1/recommendations/{id}/feedback");
    let fb = json!({ "outcome": "overridden", "rate_given_u_per_h": 3.0, "reason": "feeds stopped for theatre" });
    let r = app.send(Method::POST, &uri, Some(Role::Clinician), Some(&fb)).await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);
    assert_eq!(r.json["audit"]["sequence"], 2);
    assert_eq!(r.headers["location"], format!("/v1/recommendations/{id}"));
    let first = r.json["id"].as_str().unwrap().to_string();
    let correction = json!({ "outcome": "accepted", "arm": "protocol", "corrects": first });
    let r = app.send(Method::POST, &uri, Some(Role::Clinician), Some(&correction)).await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);
    let got = app.send(Method::GET, &format!("/v1/recommendations/{id}"), Some(Role::Auditor), None).await;
    let outcomes: Vec<_> = got.json["feedback"].as_array().unwrap().iter().map(|f| f["outcome"].clone()).collect();
    assert_eq!(outcomes, [json!("overridden"), json!("accepted")]);
    assert_eq!(got.json["feedback"][0]["superseded_by"], r.json["id"]);
    assert_eq!(got.json["feedback"][1]["superseded_by"], Value::Null);
    assert_eq!(got.json["feedback"][1]["corrects"], json!(first));
    assert_eq!(app.audit_count().await, 3);
}

async fn bad_feedback_is_refused_and_changes_nothing(backend: Backend) {
    let app = spawn_app(backend).await;
    let id = app.post_window(&example("window-typical.json")).await.json["id"].as_str().unwrap().to_string();
    let uri = format!("/v1/recommendations/{id}/feedback");
    let r = app.send(Method::POST, &uri, Some(Role::Clinician), Some(&json!({ "outcome": "overridden" }))).await;
    is_problem(&r, 422, "invalid_feedback");
    let pointers: Vec<_> =
        r.json["errors"].as_array().unwrap().iter().map(|e| e["pointer"].as_str().unwrap().to_string()).collect();
    assert_eq!(pointers, ["/rate_given_u_per_h", "/reason"]);
    let r = app.send(Method::POST, &uri, Some(Role::Clinician), Some(&json!({ "outcome": "maybe" }))).await;
    is_problem(&r, 422, "invalid_feedback");
    // A rate above the service's 25 U/h cap is refused, naming the field and the cap.
    let over = json!({ "outcome": "overridden", "rate_given_u_per_h": 40.0, "reason": "typo" });
    let r = app.send(Method::POST, &uri, Some(Role::Clinician), Some(&over)).await;
    is_problem(&r, 422, "invalid_feedback");
    assert_eq!(r.json["errors"][0]["pointer"], "/rate_given_u_per_h");
    assert!(r.json["errors"][0]["message"].as_str().unwrap().contains("0-25 U/h"), "{}", r.text);
    let r =
        app.send(Method::POST, &uri, Some(Role::Clinician), Some(&json!({ "outcome": "accepted", "mood": 1 }))).await;
    is_problem(&r, 422, "invalid_feedback");
    assert_eq!(r.json["errors"][0]["pointer"], "/mood");
    let other = format!("/v1/recommendations/{}/feedback", uuid_like());
    let r = app
        .send(Method::POST, &other, Some(Role::Clinician), Some(&json!({ "outcome": "accepted", "arm": "protocol" })))
        .await;
    is_problem(&r, 404, "not_found");
    let r = app
        .send(
            Method::POST,
            "/v1/recommendations/not-a-uuid/feedback",
            Some(Role::Clinician),
            Some(&json!({ "outcome": "accepted", "arm": "protocol" })),
        )
        .await;
    is_problem(&r, 404, "not_found");
    assert_eq!(app.audit_count().await, 1);
}

fn uuid_like() -> String {
    "3f1e2d3c-4b5a-4968-8776-a5b4c3d2e1f0".to_string()
}

async fn the_same_idempotency_key_and_body_give_the_first_answer_and_one_record(backend: Backend) {
    let app = spawn_app(backend).await;
    let body = example("window-typical.json");
    let post = |body: &Value, key: &str| {
        let req = Request::post("/v1/recommendations")
            .header("authorization", format!("Bearer {}", app.keys[&Role::Integration]))
            .header("content-type", "application/json")
            .header("idempotency-key", key)
            .body(Body::from(body.to_string()))
            .unwrap();
        app.raw(req)
    };
    let first = post(&body, "order-1").await;
    assert_eq!(first.status, StatusCode::CREATED);
    let again = post(&body, "order-1").await;
    assert_eq!(again.status, StatusCode::CREATED);
    assert_eq!(again.json, first.json, "the replay is the first answer");
    assert_eq!(app.audit_count().await, 1);
    let mut changed = body.clone();
    changed["weight_kg"] = json!(90);
    let conflict = post(&changed, "order-1").await;
    is_problem(&conflict, 409, "idempotency_conflict");
    assert_eq!(app.audit_count().await, 1);
    // Another key is another request.
    assert_eq!(post(&body, "order-2").await.status, StatusCode::CREATED);
    assert_eq!(app.audit_count().await, 2);
    let bad = post(&body, &"x".repeat(256)).await;
    is_problem(&bad, 400, "invalid_idempotency_key");
}

async fn concurrent_requests_with_one_idempotency_key_store_one_record(backend: Backend) {
    let app = spawn_app(backend).await;
    let body = example("window-typical.json").to_string();
    let mut tasks = Vec::new();
    for _ in 0..8 {
        let router = app.router.clone();
        let key = app.keys[&Role::Integration].clone();
        let body = body.clone();
        tasks.push(tokio::spawn(async move {
            use tower::ServiceExt;
            let req = Request::post("/v1/recommendations")
                .header("authorization", format!("Bearer {key}"))
                .header("content-type", "application/json")
                .header("idempotency-key", "same")
                .body(Body::from(body))
                .unwrap();
            router.oneshot(req).await.unwrap().status()
        }));
    }
    for t in tasks {
        assert_eq!(t.await.unwrap(), StatusCode::CREATED);
    }
    assert_eq!(app.audit_count().await, 1);
}

async fn post_patients(app: &TestApp) -> Vec<String> {
    post_at(app, &[("p-1", "A", 10), ("p-2", "B", 11), ("p-1", "B", 12), ("p-2", "A", 13), ("p-1", "A", 14)]).await
}

/// Posts the typical window for each (patient, chart, hour of decision on 2026-03-02).
async fn post_at(app: &TestApp, windows: &[(&str, &str, u32)]) -> Vec<String> {
    let mut ids = Vec::new();
    for (k, &(patient, protocol, hour)) in windows.iter().enumerate() {
        let mut w = example("window-typical.json");
        w["patient_id"] = json!(patient);
        w["protocol"] = json!(protocol);
        // Shift the whole window so that decision times differ.
        let shift = |t: &str| t.replacen("2026-03-02T14:00:00Z", &format!("2026-03-02T{hour}:00:00Z"), 1);
        w["decision_time"] = json!(shift(w["decision_time"].as_str().unwrap()));
        let cut = format!("2026-03-02T{hour}:00:00Z");
        for list in ["glucose", "insulin", "nutrition"] {
            w[list].as_array_mut().unwrap().retain(|g| g["time"].as_str().unwrap() < cut.as_str());
        }
        let r = app.post_window(&w).await;
        assert_eq!(r.status, StatusCode::CREATED, "window {k}: {}", r.text);
        ids.push(r.json["id"].as_str().unwrap().to_string());
    }
    ids
}

async fn the_list_is_newest_first_with_cursor_paging_and_filters(backend: Backend) {
    let app = spawn_app(backend).await;
    let ids = post_patients(&app).await;
    let app = &app;
    let list = |q: &str| {
        let uri = format!("/v1/recommendations{q}");
        async move { app.send(Method::GET, &uri, Some(Role::Clinician), None).await }
    };
    let ids_of = |r: &Reply| -> Vec<String> {
        r.json["items"].as_array().unwrap().iter().map(|i| i["id"].as_str().unwrap().to_string()).collect()
    };

    let page1 = list("?limit=2").await;
    assert_eq!(ids_of(&page1), [ids[4].clone(), ids[3].clone()]);
    let c1 = page1.json["next_cursor"].as_str().unwrap().to_string();
    let page2 = list(&format!("?limit=2&cursor={c1}")).await;
    assert_eq!(ids_of(&page2), [ids[2].clone(), ids[1].clone()]);
    let c2 = page2.json["next_cursor"].as_str().unwrap().to_string();
    let page3 = list(&format!("?limit=2&cursor={c2}")).await;
    assert_eq!(ids_of(&page3), [ids[0].clone()]);
    assert_eq!(page3.json["next_cursor"], Value::Null);

    assert_eq!(ids_of(&list("?patient_id=p-1").await), [ids[4].clone(), ids[2].clone(), ids[0].clone()]);
    assert_eq!(ids_of(&list("?protocol=B").await), [ids[2].clone(), ids[1].clone()]);
    assert_eq!(ids_of(&list("?patient_id=p-1&protocol=A").await), [ids[4].clone(), ids[0].clone()]);
    // Decision times 10:00 ... 14:00; from is inclusive, to exclusive.
    assert_eq!(
        ids_of(&list("?from=2026-03-02T11:00:00Z&to=2026-03-02T13:00:00Z").await),
        [ids[2].clone(), ids[1].clone()]
    );
    assert_eq!(ids_of(&list("?from=2026-03-02T12:00:00%2B01:00").await).len(), 4, "offsets are honoured");
    assert!(ids_of(&list("?patient_id=nobody").await).is_empty());
    // A window posted late for an earlier time: newest first by when it was recorded, inside
    // a range and when a range is paged.
    let late = post_at(app, &[("p-3", "A", 11)]).await.remove(0);
    let range = "?from=2026-03-02T11:00:00Z&to=2026-03-02T13:00:00Z";
    assert_eq!(ids_of(&list(range).await), [late.clone(), ids[2].clone(), ids[1].clone()]);
    let mut paged = Vec::new();
    let mut cursor = String::new();
    loop {
        let page = list(&format!("{range}&limit=1{cursor}")).await;
        paged.extend(ids_of(&page));
        match page.json["next_cursor"].as_str() {
            Some(c) => cursor = format!("&cursor={c}"),
            None => break,
        }
    }
    assert_eq!(paged, [late.clone(), ids[2].clone(), ids[1].clone()]);
    assert_eq!(ids_of(&list(&format!("{range}&protocol=A")).await), [late.as_str()]);
    assert_eq!(ids_of(&list("?to=2026-03-02T11:00:01Z").await), [late.clone(), ids[1].clone(), ids[0].clone()]);
    assert!(ids_of(&list("?from=2026-03-03T00:00:00Z").await).is_empty());
    assert!(ids_of(&list("?to=2026-03-01T00:00:00Z").await).is_empty());

    for (q, param) in [
        ("?limit=0", "/limit"),
        ("?limit=abc", "/limit"),
        ("?cursor=42", "/cursor"),
        ("?from=monday", "/from"),
        ("?colour=red", "/colour"),
        ("?from=2026-03-02T13:00:00Z&to=2026-03-02T11:00:00Z", "/to"),
        ("?from=2026-03-02T13:00:00Z&to=2026-03-02T13:00:00Z", "/to"),
    ] {
        let r = list(q).await;
        assert_eq!(r.status, StatusCode::BAD_REQUEST, "{q}");
        assert_eq!(r.json["errors"][0]["pointer"], param, "{q}");
    }
}

async fn every_error_class_is_problem_json_and_changes_nothing(backend: Backend) {
    let app = spawn_app_with(backend, ServiceConfig { body_limit_bytes: 8 * 1024, ..ServiceConfig::default() }).await;
    let key = app.keys[&Role::Integration].clone();
    let post = |content_type: &str, body: String| {
        Request::post("/v1/recommendations")
            .header("authorization", format!("Bearer {key}"))
            .header("content-type", content_type)
            .body(Body::from(body))
            .unwrap()
    };
    is_problem(&app.raw(post("application/json", "{\"patient_id\": ".into())).await, 400, "malformed_json");
    is_problem(
        &app.raw(post("text/plain", example("window-typical.json").to_string())).await,
        415,
        "unsupported_media_type",
    );
    let huge = example("window-dense.json").to_string();
    assert!(huge.len() > 8 * 1024);
    is_problem(&app.raw(post("application/json", huge)).await, 413, "payload_too_large");
    let mut bad = example("window-typical.json");
    bad["glucose"][3]["unit"] = json!("mg/dl");
    bad["insulin"][1]["rate_u_per_h"] = json!(-2);
    let r = app.post_window(&bad).await;
    is_problem(&r, 422, "invalid_window");
    let pointers: Vec<_> = r.json["errors"].as_array().unwrap().iter().map(|e| e["pointer"].clone()).collect();
    assert_eq!(pointers, [json!("/glucose/3/unit"), json!("/insulin/1/rate_u_per_h")]);
    is_problem(&app.send(Method::GET, "/v1/nothing-here", None, None).await, 404, "not_found");
    is_problem(
        &app.send(Method::DELETE, "/v1/recommendations", Some(Role::Auditor), None).await,
        405,
        "method_not_allowed",
    );
    is_problem(&app.send(Method::GET, "/v1/recommendations", None, None).await, 401, "missing_authorization");
    is_problem(&app.send(Method::GET, "/v1/audit/verify", Some(Role::Clinician), None).await, 403, "forbidden");
    is_problem(
        &app.send(Method::GET, &format!("/v1/recommendations/{}", uuid_like()), Some(Role::Auditor), None).await,
        404,
        "not_found",
    );
    is_problem(&app.send(Method::GET, "/v1/protocols/Z", Some(Role::Auditor), None).await, 404, "not_found");
    // A filter no stored patient can match (PostgreSQL cannot even be asked about a NUL): 400.
    for query in ["patient_id=a%00b", "patient_id=%0A", "protocol=%00"] {
        let r = app.send(Method::GET, &format!("/v1/recommendations?{query}"), Some(Role::Clinician), None).await;
        is_problem(&r, 400, "invalid_query");
    }
    assert_eq!(app.audit_count().await, 0, "no refused request was stored");
}

async fn the_role_matrix_is_enforced_on_every_route(backend: Backend) {
    let app = spawn_app(backend).await;
    let id = app.post_window(&example("window-typical.json")).await.json["id"].as_str().unwrap().to_string();
    let window = example("window-typical.json");
    let fb = json!({ "outcome": "accepted", "arm": "protocol" });
    let routes: Vec<(Method, String, Option<&Value>, [bool; 3])> = vec![
        // allowed for [integration, clinician, auditor]
        (Method::POST, "/v1/recommendations".into(), Some(&window), [true, false, false]),
        (Method::GET, "/v1/recommendations".into(), None, [false, true, true]),
        (Method::GET, format!("/v1/recommendations/{id}"), None, [false, true, true]),
        (Method::GET, format!("/v1/recommendations/{id}/chart.svg"), None, [false, true, true]),
        (Method::POST, format!("/v1/recommendations/{id}/feedback"), Some(&fb), [false, true, false]),
        (Method::GET, "/v1/audit/verify".into(), None, [false, false, true]),
        (Method::GET, "/v1/access-log".into(), None, [false, false, true]),
        (Method::POST, "/v1/audit/verify-jobs".into(), None, [false, false, true]),
        (Method::GET, "/v1/protocols".into(), None, [true, true, true]),
        (Method::GET, "/v1/protocols/A".into(), None, [true, true, true]),
    ];
    for (method, uri, body, allowed) in &routes {
        let anon = app.send(method.clone(), uri, None, *body).await;
        is_problem(&anon, 401, "missing_authorization");
        assert_eq!(anon.headers["www-authenticate"], "Bearer");
        let forged = Request::builder()
            .method(method.clone())
            .uri(uri.as_str())
            .header("authorization", "Bearer gcds_0123456789abcdef_000000000000000000000000000000000000000000000000")
            .body(Body::empty())
            .unwrap();
        is_problem(&app.raw(forged).await, 401, "unknown_key");
        for (role, ok) in Role::ALL.iter().zip(allowed) {
            let r = app.send(method.clone(), uri, Some(*role), *body).await;
            if *ok {
                assert!(r.status.is_success(), "{method} {uri} as {role:?}: {}", r.text);
            } else {
                is_problem(&r, 403, "forbidden");
            }
        }
    }
}

/// Every read of patient data over the API is in the access log before it is answered, with
/// the reader's key and the patient, and an auditor lists it by key, patient, action and time.
async fn api_reads_are_in_the_access_log_which_auditors_filter(backend: Backend) {
    let app = spawn_app(backend).await;
    let mut window = example("window-typical.json");
    window["patient_id"] = json!("MRN 7+1");
    let id = app.post_window(&window).await.json["id"].as_str().unwrap().to_string();
    assert_eq!(
        app.send(Method::GET, &format!("/v1/recommendations/{id}"), Some(Role::Clinician), None).await.status,
        200
    );
    let listed = app.send(Method::GET, "/v1/recommendations?patient_id=MRN%207%2B1", Some(Role::Clinician), None).await;
    assert_eq!(listed.json["items"].as_array().unwrap().len(), 1, "{}", listed.text);
    assert_eq!(app.send(Method::GET, "/v1/recommendations?limit=5", Some(Role::Auditor), None).await.status, 200);
    assert_eq!(app.send(Method::GET, "/v1/audit/verify", Some(Role::Auditor), None).await.status, 200);
    let page = app.send(Method::GET, "/v1/access-log?patient_id=MRN%207%2B1", Some(Role::Auditor), None).await;
    assert_eq!(page.status, 200, "{}", page.text);
    let items = page.json["items"].as_array().unwrap();
    let actions: Vec<&str> = items.iter().map(|i| i["action"].as_str().unwrap()).collect();
    assert_eq!(actions, ["api_list_recommendations", "api_get_recommendation"], "newest first: {}", page.text);
    assert_eq!(items[1]["target"], id.as_str());
    assert_eq!(items[0]["target"], "?patient_id=MRN%207%2B1");
    assert!(items.iter().all(|i| i["patient_id"] == "MRN 7+1"));
    let clinician = items[0]["key_id"].as_str().unwrap().to_string();
    assert!(items.iter().all(|i| i["key_id"] == clinician.as_str()), "the reader's key");

    // By key: the clinician's two reads, not the auditor's.
    let mine = app.send(Method::GET, &format!("/v1/access-log?key_id={clinician}"), Some(Role::Auditor), None).await;
    assert_eq!(mine.json["items"].as_array().unwrap().len(), 2, "{}", mine.text);
    // By action, with paging: the auditor's list, verify and the access-log reads so far.
    let verify = app.send(Method::GET, "/v1/access-log?action=api_verify_chain", Some(Role::Auditor), None).await;
    let verify = verify.json["items"].as_array().unwrap().clone();
    assert_eq!(verify.len(), 1);
    assert!(verify[0].get("patient_id").is_none(), "a verify reads no one patient");
    let first = app.send(Method::GET, "/v1/access-log?limit=2", Some(Role::Auditor), None).await;
    let cursor = first.json["next_cursor"].as_str().unwrap().to_string();
    let next =
        app.send(Method::GET, &format!("/v1/access-log?limit=2&cursor={cursor}"), Some(Role::Auditor), None).await;
    let (a, b) = (&first.json["items"][1]["seq"], &next.json["items"][0]["seq"]);
    assert!(a.as_i64().unwrap() > b.as_i64().unwrap(), "the next page is older: {a} {b}");
    // By time, with an offset's `+` sent unencoded: nothing read in the future.
    let later = app.send(Method::GET, "/v1/access-log?from=2100-01-01T00:00:00+01:00", Some(Role::Auditor), None).await;
    assert_eq!(later.status, 200, "{}", later.text);
    assert!(later.json["items"].as_array().unwrap().is_empty());
    let bad = app.send(Method::GET, "/v1/access-log?who=me", Some(Role::Auditor), None).await;
    is_problem(&bad, 400, "unknown_parameter");
}

/// An EHR's own request id is kept when it is a sane token: echoed, and in the audit record;
/// anything else is replaced by the service's own.
async fn a_sane_incoming_request_id_is_kept_echoed_and_audited(backend: Backend) {
    let app = spawn_app(backend).await;
    let post = |id: &'static str| {
        Request::builder()
            .method(Method::POST)
            .uri("/v1/recommendations")
            .header("authorization", format!("Bearer {}", app.keys[&Role::Integration]))
            .header("content-type", "application/json")
            .header("x-request-id", id)
            .body(Body::from(example("window-typical.json").to_string()))
            .unwrap()
    };
    let r = app.raw(post("ehr-2026-12-23-000123")).await;
    assert_eq!(r.status, 201, "{}", r.text);
    assert_eq!(r.headers["x-request-id"], "ehr-2026-12-23-000123");
    let stored = app.db.texts("SELECT request_id FROM audit_log WHERE seq = 1").await;
    assert_eq!(stored, ["ehr-2026-12-23-000123"]);
    let r = app.raw(post("MRN 123 456")).await;
    assert_eq!(r.status, 201, "{}", r.text);
    let echoed = r.headers["x-request-id"].to_str().unwrap();
    assert!(echoed != "MRN 123 456" && uuid::Uuid::parse_str(echoed).is_ok(), "replaced by a fresh id: {echoed}");
}

async fn protocols_health_readiness_metrics_and_the_spec_are_served(backend: Backend) {
    let app = spawn_app(backend).await;
    let list = app.send(Method::GET, "/v1/protocols", Some(Role::Clinician), None).await;
    let ids: Vec<_> = list.json["items"].as_array().unwrap().iter().map(|p| p["id"].clone()).collect();
    assert_eq!(ids, [json!("A"), json!("B")]);
    let b = app.send(Method::GET, "/v1/protocols/B", Some(Role::Integration), None).await;
    assert_eq!(b.json["target_mg_dl"], json!({ "low": 140.0, "high": 180.0 }));
    assert!(b.json["rules"].as_array().unwrap().len() > 20);
    assert_eq!(app.send(Method::GET, "/healthz", None, None).await.json["status"], "ok");
    assert_eq!(app.send(Method::GET, "/readyz", None, None).await.json["status"], "ready");
    app.post_window(&example("window-low.json")).await;
    let m = app.send(Method::GET, "/metrics", None, None).await;
    assert!(m.text.contains("glycemic_cds_http_requests_total"), "{}", m.text);
    assert!(m.text.contains("glycemic_cds_guards_total{code=\"hypoglycaemia_guard\"} 1"), "{}", m.text);
    assert!(m.text.contains("glycemic_cds_recommendations_total{protocol=\"A\",lqg=\"available\"} 1"), "{}", m.text);
    // The build and the audit store.
    assert!(
        m.text.contains(&format!("glycemic_cds_build_info{{version=\"{}\"", env!("CARGO_PKG_VERSION"))),
        "{}",
        m.text
    );
    let value = |text: &str, name: &str| -> String {
        let line = text
            .lines()
            .find(|l| l.starts_with(name) && l[name.len()..].starts_with(' '))
            .unwrap_or_else(|| panic!("{name}: {text}"));
        line.rsplit(' ').next().unwrap().to_string()
    };
    let number = |text: &str, name: &str| -> f64 { value(text, name).parse().unwrap() };
    assert!(number(&m.text, "glycemic_cds_audit_database_bytes") > 10_000.0, "{}", m.text);
    assert!(number(&m.text, "glycemic_cds_audit_batches_total") >= 1.0);
    assert!(number(&m.text, "glycemic_cds_audit_batch_duration_seconds_count") >= 1.0);
    assert_eq!(value(&m.text, "glycemic_cds_audit_writer_queue"), "0");
    assert_eq!(value(&m.text, "glycemic_cds_audit_last_verify_ok"), "-1", "no verification yet");
    app.send(Method::GET, "/v1/audit/verify", Some(Role::Auditor), None).await;
    let m = app.send(Method::GET, "/metrics", None, None).await;
    assert_eq!(value(&m.text, "glycemic_cds_audit_last_verify_ok"), "1");
    assert_eq!(value(&m.text, "glycemic_cds_audit_last_verify_records"), "1");
    assert!(number(&m.text, "glycemic_cds_audit_last_verify_timestamp_seconds") > 1.7e9);
    let s = app.send(Method::GET, "/openapi.yaml", None, None).await;
    assert!(s.text.starts_with("openapi: 3.1.0"));
}

async fn the_router_and_openapi_yaml_agree_both_ways(backend: Backend) {
    let app = spawn_app(backend).await;
    let doc = spec::document();
    let methods = [Method::GET, Method::POST, Method::PUT, Method::PATCH, Method::DELETE];
    let mut documented = Vec::new();
    for (template, item) in doc["paths"].as_object().unwrap() {
        let uri = template.replace(
            "{id}",
            if template.starts_with("/v1/protocols") { "A" } else { "3f1e2d3c-4b5a-4968-8776-a5b4c3d2e1f0" },
        );
        for m in &methods {
            let doc_has = !item[m.as_str().to_lowercase()].is_null();
            // With a key that may do everything it is allowed to reach.
            let r = app.send(m.clone(), &uri, Some(Role::Auditor), None).await;
            if doc_has {
                documented.push(format!("{m} {template}"));
                assert_ne!(r.status, StatusCode::METHOD_NOT_ALLOWED, "{m} {template} is documented but not routed");
                assert!(
                    !(r.status == StatusCode::NOT_FOUND && r.json["detail"] == "no such route"),
                    "{m} {template} not routed"
                );
            } else {
                assert_eq!(r.status, StatusCode::METHOD_NOT_ALLOWED, "{m} {template} is routed but not documented");
            }
        }
    }
    // The router is built from `api::PATHS`: every routed path is documented, and every
    // documented path is routed.
    let paths = doc["paths"].as_object().unwrap();
    for path in glycemic_cds::api::PATHS {
        assert!(paths.contains_key(path), "{path} is routed but not documented");
    }
    for path in paths.keys() {
        assert!(glycemic_cds::api::PATHS.contains(&path.as_str()), "{path} is documented but not routed");
    }
    assert_eq!(documented.len(), 18);
}

async fn no_log_line_contains_a_patient_id_a_bg_value_or_a_key(backend: Backend) {
    let app = spawn_app(backend).await;
    let mut w = example("window-typical.json");
    w["patient_id"] = json!("zz-patient-77316");
    let n = w["glucose"].as_array().unwrap().len();
    w["glucose"][n - 1]["value"] = json!(187.37);
    assert_eq!(app.post_window(&w).await.status, StatusCode::CREATED);
    let mut bad = w.clone();
    bad["glucose"][0]["unit"] = json!("mg/dl");
    app.post_window(&bad).await;
    app.send(Method::GET, "/v1/recommendations?patient_id=zz-patient-77316", Some(Role::Clinician), None).await;
    let logs = captured_logs();
    assert!(logs.contains("\"request\""), "the capture works");
    assert!(!logs.contains("zz-patient-77316"), "patient id in the logs");
    assert!(!logs.contains("187.37"), "a BG value in the logs");
    for key in app.keys.values() {
        assert!(!logs.contains(key.as_str()), "a key in the logs");
    }
}

async fn a_request_over_the_time_limit_gets_a_408_and_a_retry_with_its_key_gives_exactly_one_record(backend: Backend) {
    // With a zero limit the answer is a 408. Whether its record was queued before the timer
    // fired depends on scheduling (a committed record stays, as openapi.yaml says); the
    // contract is that a retry with the same Idempotency-Key never makes a second record.
    let app = spawn_app_with(
        backend,
        ServiceConfig { request_timeout: std::time::Duration::ZERO, ..ServiceConfig::default() },
    )
    .await;
    let window = example("window-typical.json");
    let request = || {
        Request::builder()
            .method(Method::POST)
            .uri("/v1/recommendations")
            .header("authorization", format!("Bearer {}", app.keys[&Role::Integration]))
            .header("content-type", "application/json")
            .header("idempotency-key", "retry-after-timeout")
            .body(Body::from(window.to_string()))
            .unwrap()
    };
    is_problem(&app.raw(request()).await, 408, "request_timeout");
    let patient = app.reopen(ServiceConfig::default()).await;
    let r = patient.raw(request()).await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);
    let again = patient.raw(request()).await;
    assert_eq!(again.json["id"], r.json["id"]);
    assert_eq!(patient.audit_count().await, 1, "exactly one record for the key");
}

async fn a_key_over_its_rate_limit_gets_429_with_retry_after_and_other_keys_do_not(backend: Backend) {
    let per_minute = std::num::NonZeroU32::new(60).unwrap();
    let app =
        spawn_app_with(backend, ServiceConfig { rate_limit_per_minute: Some(per_minute), ..ServiceConfig::default() })
            .await;
    // A burst of a tenth of the minute's budget passes, then the key must wait.
    let mut statuses = Vec::new();
    for _ in 0..8 {
        statuses.push(app.send(Method::GET, "/v1/protocols", Some(Role::Clinician), None).await);
    }
    let ok = statuses.iter().take_while(|r| r.status == StatusCode::OK).count();
    assert_eq!(ok, 6, "a burst of 6 (60 per minute / 10)");
    let limited = &statuses[ok];
    is_problem(limited, 429, "rate_limited");
    let wait: u64 = limited.headers["retry-after"].to_str().unwrap().parse().unwrap();
    assert!((1..=2).contains(&wait), "one request a second: {wait}");
    // Another key has its own budget; a wrong secret spends nobody's.
    assert_eq!(app.send(Method::GET, "/v1/protocols", Some(Role::Auditor), None).await.status, StatusCode::OK);
}

on_both_backends! {
    a_typical_window_is_advised_audited_and_readable_with_its_window,
    feedback_is_appended_to_the_log_and_shown_with_its_recommendation,
    bad_feedback_is_refused_and_changes_nothing,
    the_same_idempotency_key_and_body_give_the_first_answer_and_one_record,
    concurrent_requests_with_one_idempotency_key_store_one_record,
    the_list_is_newest_first_with_cursor_paging_and_filters,
    every_error_class_is_problem_json_and_changes_nothing,
    the_role_matrix_is_enforced_on_every_route,
    api_reads_are_in_the_access_log_which_auditors_filter,
    a_sane_incoming_request_id_is_kept_echoed_and_audited,
    protocols_health_readiness_metrics_and_the_spec_are_served,
    the_router_and_openapi_yaml_agree_both_ways,
    no_log_line_contains_a_patient_id_a_bg_value_or_a_key,
    a_request_over_the_time_limit_gets_a_408_and_a_retry_with_its_key_gives_exactly_one_record,
    a_key_over_its_rate_limit_gets_429_with_retry_after_and_other_keys_do_not,
}
