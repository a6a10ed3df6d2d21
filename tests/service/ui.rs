//! The pages, through the real router: sessions and their cookie rules, CSRF on every form,
//! the security headers, escaping of patient data, the feedback form, the auditor's pages and
//! the CSV export, and the picture's API route. (The browser test, `tests/browser.sh`, runs the
//! same pages in Chromium.)

use glycemic_cds::store::ports::*;

use crate::common::app::{Reply, TestApp, example, spawn_app};
use crate::common::db::Backend;
use axum::body::Body;
use axum::http::{Method, Request, StatusCode};
use glycemic_cds::keys::Role;
use serde_json::{Value, json};

/// A browser in miniature: it keeps the cookies the service sets.
struct Client<'a> {
    app: &'a TestApp,
    cookies: Vec<(String, String)>,
}

impl<'a> Client<'a> {
    fn new(app: &'a TestApp) -> Self {
        Client { app, cookies: Vec::new() }
    }

    fn cookie_header(&self) -> String {
        self.cookies.iter().map(|(k, v)| format!("{k}={v}")).collect::<Vec<_>>().join("; ")
    }

    fn keep(&mut self, r: &Reply) {
        for v in r.headers.get_all("set-cookie") {
            let text = v.to_str().unwrap();
            let (pair, attrs) = text.split_once(';').unwrap();
            let (k, v) = pair.split_once('=').unwrap();
            self.cookies.retain(|(n, _)| n != k);
            if !attrs.contains("Max-Age=0") {
                self.cookies.push((k.to_string(), v.to_string()));
            }
        }
    }

    async fn get(&mut self, uri: &str) -> Reply {
        let req = Request::builder().uri(uri).header("cookie", self.cookie_header()).body(Body::empty()).unwrap();
        let r = self.app.raw(req).await;
        self.keep(&r);
        // Every clinician page the tests read is read for model jargon (S9).
        let clinician = uri == "/ui" || uri.starts_with("/ui/recommendations/") || uri.starts_with("/ui/patients");
        if clinician && r.status == StatusCode::OK && !uri.ends_with(".svg") {
            let text = visible_text(&r.text);
            for word in glycemic_cds::cds::MODEL_JARGON {
                assert!(!text.contains(word), "{uri} shows {word:?} outside the model details:\n{text}");
            }
        }
        r
    }

    async fn post(&mut self, uri: &str, form: &[(&str, &str)]) -> Reply {
        let body = form.iter().map(|(k, v)| format!("{k}={}", urlencode(v))).collect::<Vec<_>>().join("&");
        let req = Request::builder()
            .method(Method::POST)
            .uri(uri)
            .header("cookie", self.cookie_header())
            .header("content-type", "application/x-www-form-urlencoded")
            .body(Body::from(body))
            .unwrap();
        let r = self.app.raw(req).await;
        self.keep(&r);
        r
    }

    /// Logs in with a key; the login page's answer to the form.
    async fn login(&mut self, key: &str) -> Reply {
        let page = self.get("/ui/login").await;
        let csrf = form_token(&page.text);
        self.post("/ui/login", &[("key", key), ("csrf", &csrf)]).await
    }

    fn session(&self) -> Option<&str> {
        self.cookies.iter().find(|(k, _)| k == "gcds_session").map(|(_, v)| v.as_str())
    }
}

fn urlencode(s: &str) -> String {
    s.bytes()
        .map(|b| {
            if b.is_ascii_alphanumeric() || b"-_.~".contains(&b) {
                (b as char).to_string()
            } else {
                format!("%{b:02X}")
            }
        })
        .collect()
}

/// The text a nurse reads on a page: the tags and the folded "Model details" left out.
fn visible_text(html: &str) -> String {
    let mut html = html.to_string();
    while let Some(start) = html.find("<details class=\"model-details\"") {
        let end = html[start..].find("</details>").map_or(html.len(), |e| start + e + "</details>".len());
        html.replace_range(start..end, " ");
    }
    let mut out = String::new();
    let mut in_tag = false;
    for c in html.chars() {
        match c {
            '<' => in_tag = true,
            '>' => {
                in_tag = false;
                out.push(' ');
            }
            c if !in_tag => out.push(c),
            _ => {}
        }
    }
    out
}

/// The first form's CSRF token on a page.
fn form_token(html: &str) -> String {
    let at = html.find("name=\"csrf\" value=\"").expect("a CSRF field") + 19;
    html[at..].split('"').next().unwrap().to_string()
}

async fn post_example(app: &TestApp, patient_id: &str) -> String {
    let mut w = example("window-typical.json");
    w["patient_id"] = json!(patient_id);
    let r = app.post_window(&w).await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);
    r.json["id"].as_str().unwrap().to_string()
}

async fn a_clinician_logs_in_reads_a_recommendation_and_logs_out(backend: Backend) {
    let app = spawn_app(backend).await;
    let id = post_example(&app, "ward-3-bed-7").await;
    let mut c = Client::new(&app);
    let r = c.login(&app.keys[&Role::Clinician]).await;
    assert_eq!(r.status, StatusCode::SEE_OTHER, "{}", r.text);
    assert_eq!(r.headers["location"], "/ui");
    let set: Vec<&str> = r.headers.get_all("set-cookie").iter().map(|v| v.to_str().unwrap()).collect();
    let session = set.iter().find(|c| c.starts_with("gcds_session=")).expect("a session cookie");
    for attr in ["HttpOnly", "Secure", "SameSite=Strict", "Path=/ui", "Max-Age=43200"] {
        assert!(session.contains(attr), "{session}");
    }
    let cookie = c.session().unwrap().to_string();
    assert_eq!(cookie.len(), 43, "256 bits, base64url");

    let page = c.get(&format!("/ui/recommendations/{id}")).await;
    assert_eq!(page.status, StatusCode::OK);
    assert!(page.text.contains("<svg class=\"advice-chart\""), "the picture is inline");
    assert!(page.text.contains("data-field=\"lqg.rate_u_per_h\""));
    // Only the hash of the session id is stored.
    let stored = app.db.everything_stored();
    let hashed = glycemic_cds::digest::sha256(cookie.as_bytes());
    assert!(stored.contains(&hashed), "its hash is, so the search looked where sessions are kept");
    assert!(!stored.contains(&cookie), "the session id is not stored in clear");

    let home = c.get("/ui").await;
    let token = form_token(&home.text);
    let out = c.post("/ui/logout", &[("csrf", &token)]).await;
    assert_eq!(out.status, StatusCode::SEE_OTHER);
    // The old cookie, sent again, opens nothing.
    let mut again = Client::new(&app);
    again.cookies.push(("gcds_session".into(), cookie.clone()));
    let r = again.get(&format!("/ui/recommendations/{id}")).await;
    assert_eq!(r.status, StatusCode::UNAUTHORIZED);
    assert!(r.text.contains("You have logged out"), "{}", r.text);
    assert!(!r.text.contains("ward-3-bed-7"));
    // Neither the patient, the key nor the session id reached the service's log.
    let logs = crate::common::app::captured_logs();
    assert!(logs.contains("/ui/recommendations/{id}"), "the capture works");
    for secret in ["ward-3-bed-7", app.keys[&Role::Clinician].as_str(), cookie.as_str()] {
        assert!(!logs.contains(secret), "{secret} is in the log");
    }
}

async fn an_integration_key_an_unknown_key_and_a_login_without_its_token_are_refused(backend: Backend) {
    let app = spawn_app(backend).await;
    let mut c = Client::new(&app);
    let r = c.login(&app.keys[&Role::Integration]).await;
    assert_eq!(r.status, StatusCode::FORBIDDEN);
    assert!(r.text.contains("integration key"), "{}", r.text);
    assert!(c.session().is_none());

    let r = c.login("gcds_0123456789abcdef_000000000000000000000000000000000000000000000000").await;
    assert_eq!(r.status, StatusCode::UNAUTHORIZED);
    assert!(c.session().is_none());

    // The right key without the form's token (a login forged from another site).
    let mut bare = Client::new(&app);
    let r = bare.post("/ui/login", &[("key", &app.keys[&Role::Clinician])]).await;
    assert_eq!(r.status, StatusCode::FORBIDDEN);
    assert!(bare.session().is_none());
    // ... or with a token from another login page.
    let mut other = Client::new(&app);
    let page = other.get("/ui/login").await;
    let mut thief = Client::new(&app);
    thief.get("/ui/login").await;
    let r = thief.post("/ui/login", &[("key", &app.keys[&Role::Clinician]), ("csrf", &form_token(&page.text))]).await;
    assert_eq!(r.status, StatusCode::FORBIDDEN);
    assert!(thief.session().is_none());
}

async fn a_forged_an_idle_and_an_expired_cookie_are_refused(backend: Backend) {
    let app = spawn_app(backend).await;
    let mut forged = Client::new(&app);
    forged.cookies.push(("gcds_session".into(), "A".repeat(43)));
    let r = forged.get("/ui").await;
    assert_eq!(r.status, StatusCode::UNAUTHORIZED);
    assert!(r.text.contains("not known"), "{}", r.text);

    for (column, minutes, words) in
        [("last_seen_ms", 16, "15 minutes without activity"), ("expires_at_ms", 1, "12-hour limit")]
    {
        let mut c = Client::new(&app);
        c.login(&app.keys[&Role::Clinician]).await;
        assert_eq!(c.get("/ui").await.status, StatusCode::OK);
        // Move the session's clock back, as if the time had passed.
        let shift = minutes * 60 * 1000 + if column == "expires_at_ms" { 12 * 3600 * 1000 } else { 0 };
        let changed = app.db.execute(&format!("UPDATE ui_sessions SET {column} = {column} - {shift}")).await.unwrap();
        assert!(changed >= 1, "{column}");
        let r = c.get("/ui").await;
        assert_eq!(r.status, StatusCode::UNAUTHORIZED, "{column}");
        assert!(r.text.contains(words), "{column}: {}", r.text);
    }
}

async fn every_page_carries_the_security_headers_and_no_script(backend: Backend) {
    let app = spawn_app(backend).await;
    let id = post_example(&app, "p-headers").await;
    let mut c = Client::new(&app);
    c.login(&app.keys[&Role::Auditor]).await;
    for uri in [
        "/ui/login".to_string(),
        "/ui".into(),
        "/ui/patients/p-headers".into(),
        format!("/ui/recommendations/{id}"),
        "/ui/audit".into(),
        "/ui/audit/verify".into(),
        "/ui/access".into(),
        "/ui/recommendations/00000000-0000-4000-8000-000000000000".into(),
    ] {
        let r = c.get(&uri).await;
        let h = &r.headers;
        let csp = h["content-security-policy"].to_str().unwrap();
        assert!(csp.contains("default-src 'none'") && csp.contains("frame-ancestors 'none'"), "{uri}: {csp}");
        assert!(!csp.contains("unsafe-inline") && !csp.contains("script-src"), "{uri}: no script is allowed: {csp}");
        assert_eq!(h["x-content-type-options"], "nosniff", "{uri}");
        assert_eq!(h["referrer-policy"], "no-referrer", "{uri}");
        assert_eq!(h["cache-control"], "no-store", "{uri}");
        assert!(h["content-type"].to_str().unwrap().starts_with("text/html"), "{uri}");
        assert!(!r.text.contains("<script"), "{uri} has no script");
        assert!(!r.text.contains(" style=\""), "{uri} has no inline style");
    }
    let css = c.get("/ui/style.css").await;
    assert_eq!(css.status, StatusCode::OK);
    assert!(css.headers["content-type"].to_str().unwrap().starts_with("text/css"));
}

async fn a_patient_id_holding_markup_renders_as_text(backend: Backend) {
    let app = spawn_app(backend).await;
    let hostile = "<script>alert(1)</script><img src=x onerror=alert(2)>";
    let id = post_example(&app, hostile).await;
    let mut c = Client::new(&app);
    c.login(&app.keys[&Role::Clinician]).await;
    for uri in [format!("/ui/recommendations/{id}"), format!("/ui/patients/{}", urlencode(hostile)), "/ui".into()] {
        let r = c.get(&uri).await;
        assert_eq!(r.status, StatusCode::OK, "{uri}");
        assert!(!r.text.contains("<script>") && !r.text.contains("<img"), "{uri}: markup escaped");
        assert!(r.text.contains("&lt;script&gt;alert(1)&lt;/script&gt;"), "{uri}: shown as text");
    }
}

async fn feedback_from_the_form_is_audited_with_the_person_and_needs_its_token(backend: Backend) {
    let app = spawn_app(backend).await;
    let id = post_example(&app, "p-feedback").await;
    // A key labelled with a person.
    let (token, key) = glycemic_cds::keys::generate(Role::Clinician, Some("RN J. Smith".into())).unwrap();
    app.store.add_keys(&[key], "2026-03-02T00:00:00Z").await.unwrap();
    let mut c = Client::new(&app);
    assert_eq!(c.login(&token).await.status, StatusCode::SEE_OTHER);
    let page = c.get(&format!("/ui/recommendations/{id}")).await;
    assert!(page.text.contains("RN J. Smith (clinician)"));
    let csrf = form_token(&page.text);
    let uri = format!("/ui/recommendations/{id}/feedback");

    // Without the token, with another's, or with a bad rate: refused, nothing written.
    let before = app.audit_count().await;
    assert_eq!(c.post(&uri, &[("choice", "accept_protocol")]).await.status, StatusCode::FORBIDDEN);
    assert_eq!(
        c.post(&uri, &[("choice", "accept_protocol"), ("csrf", &"0".repeat(64))]).await.status,
        StatusCode::FORBIDDEN
    );
    let r = c.post(&uri, &[("choice", "override"), ("rate", "lots"), ("reason", "x"), ("csrf", &csrf)]).await;
    assert_eq!(r.status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(r.text.contains("must be a number"), "{}", r.text);
    let r = c.post(&uri, &[("choice", "override"), ("csrf", &csrf)]).await;
    assert_eq!(r.status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(r.text.contains("An override needs the rate given"), "{}", r.text);
    assert_eq!(app.audit_count().await, before);

    let r = c.post(&uri, &[("choice", "accept_protocol"), ("csrf", &csrf)]).await;
    assert_eq!(r.status, StatusCode::SEE_OTHER, "{}", r.text);
    let detail = app.send(Method::GET, &format!("/v1/recommendations/{id}"), Some(Role::Auditor), None).await;
    let fb = &detail.json["feedback"][0];
    assert_eq!(fb["outcome"], "accepted");
    assert_eq!(fb["arm"], "protocol");
    assert_eq!(fb["user"], "RN J. Smith");
    assert_eq!(app.audit_count().await, before + 1);

    // A correction names the current feedback (the page's hidden field).
    let page = c.get(&format!("/ui/recommendations/{id}")).await;
    let current = fb["id"].as_str().unwrap();
    assert!(page.text.contains(&format!("name=\"corrects\" value=\"{current}\"")));
    let r = c
        .post(
            &uri,
            &[
                ("choice", "override"),
                ("rate", "1.5"),
                ("reason", "feed stopped"),
                ("corrects", current),
                ("csrf", &csrf),
            ],
        )
        .await;
    assert_eq!(r.status, StatusCode::SEE_OTHER, "{}", r.text);
    let detail = app.send(Method::GET, &format!("/v1/recommendations/{id}"), Some(Role::Auditor), None).await;
    assert_eq!(detail.json["feedback"][1]["outcome"], "overridden");
    assert_eq!(detail.json["feedback"][0]["superseded_by"], detail.json["feedback"][1]["id"]);

    // The views were recorded with the person.
    let mut auditor = Client::new(&app);
    auditor.login(&app.keys[&Role::Auditor]).await;
    let log = auditor.get("/ui/access").await;
    assert!(log.text.contains("RN J. Smith") && log.text.contains("view_recommendation"), "{}", log.text);
}

async fn the_auditor_filters_counts_verifies_and_exports_with_formulas_neutralised(backend: Backend) {
    let app = spawn_app(backend).await;
    let a = post_example(&app, "=HYPERLINK(\"http://x\")").await;
    let b = post_example(&app, "p-plain").await;
    let fb = json!({ "outcome": "overridden", "rate_given_u_per_h": 2.0, "reason": "-1 feed off" });
    let r =
        app.send(Method::POST, &format!("/v1/recommendations/{a}/feedback"), Some(Role::Clinician), Some(&fb)).await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);

    let mut c = Client::new(&app);
    c.login(&app.keys[&Role::Auditor]).await;
    let page = c.get("/ui/audit").await;
    assert_eq!(page.status, StatusCode::OK);
    let verified = c.get("/ui/audit/verify").await;
    assert!(verified.text.contains("Verified: all 3 records hold"), "{}", verified.text);
    // A full verification from the page, in the background: its page shows it running or done.
    let refused = c.post("/ui/audit/verify-jobs", &[("csrf", "forged")]).await;
    assert_eq!(refused.status, StatusCode::FORBIDDEN, "{}", refused.text);
    let started = c.post("/ui/audit/verify-jobs", &[("csrf", &form_token(&page.text))]).await;
    assert_eq!(started.status, StatusCode::SEE_OTHER, "{}", started.text);
    let job = started.headers["location"].to_str().unwrap().to_string();
    let mut done = false;
    for _ in 0..300 {
        let r = c.get(&job).await;
        assert_eq!(r.status, StatusCode::OK, "{}", r.text);
        if r.text.contains("Verified: all 3 records hold") {
            done = true;
            break;
        }
        assert!(r.text.contains("records checked so far"), "{}", r.text);
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    assert!(done, "the full verification ended and its page says so");
    assert!(page.text.contains("data-count=\"overridden\">1<") && page.text.contains("data-count=\"none\">1<"));
    let only = c.get("/ui/audit?outcome=overridden").await;
    assert!(
        only.text.contains(&format!("/ui/recommendations/{a}"))
            && !only.text.contains(&format!("/ui/recommendations/{b}"))
    );
    let none = c.get("/ui/audit?outcome=none&protocol=A").await;
    assert!(
        none.text.contains(&format!("/ui/recommendations/{b}"))
            && !none.text.contains(&format!("/ui/recommendations/{a}"))
    );
    let bad = c.get("/ui/audit?from=yesterday").await;
    assert_eq!(bad.status, StatusCode::BAD_REQUEST);
    assert!(bad.text.contains("From must be a date"), "{}", bad.text);
    // The page refuses what the API refuses: an empty range, a page link that is not one.
    let empty = c.get("/ui/audit?from=2026-03-03&to=2026-03-02").await;
    assert_eq!(empty.status, StatusCode::BAD_REQUEST);
    assert!(empty.text.contains("From must be earlier than Before"), "{}", empty.text);
    assert_eq!(c.get("/ui/audit?cursor=s0").await.status, StatusCode::BAD_REQUEST);

    let csv = c.get("/ui/audit.csv").await;
    assert_eq!(csv.status, StatusCode::OK);
    assert!(csv.headers["content-type"].to_str().unwrap().starts_with("text/csv"));
    let mut rows = csv::Reader::from_reader(csv.text.as_bytes());
    let rows: Vec<csv::StringRecord> = rows.records().map(Result::unwrap).collect();
    assert_eq!(rows.len(), 2);
    let hostile = rows.iter().find(|r| r[1] == *a).unwrap();
    assert_eq!(&hostile[4], "'=HYPERLINK(\"http://x\")", "the formula is neutralised");
    assert_eq!(&hostile[12], "'-1 feed off");
    // A clinician has no audit pages.
    let mut clin = Client::new(&app);
    clin.login(&app.keys[&Role::Clinician]).await;
    assert_eq!(clin.get("/ui/audit").await.status, StatusCode::FORBIDDEN);
    assert_eq!(clin.get("/ui/audit.csv").await.status, StatusCode::FORBIDDEN);
    let log = c.get("/ui/access").await;
    assert!(log.text.contains("export_csv"));
}

async fn the_picture_is_served_to_api_keys_only_and_drawn_from_the_stored_record(backend: Backend) {
    let app = spawn_app(backend).await;
    let id = post_example(&app, "p-chart").await;
    let r = app.send(Method::GET, &format!("/v1/recommendations/{id}/chart.svg"), Some(Role::Clinician), None).await;
    assert_eq!(r.status, StatusCode::OK);
    assert_eq!(r.headers["content-type"], "image/svg+xml; charset=utf-8");
    assert!(r.text.starts_with("<svg") && r.text.contains("class=\"data-area\""));
    let stored = app.send(Method::GET, &format!("/v1/recommendations/{id}"), Some(Role::Clinician), None).await;
    let rate = stored.json["lqg"]["rate_u_per_h"].as_f64().unwrap();
    assert!(r.text.contains(&format!("the model's {rate} U/h")), "the picture names the stored rate");
    // The session cookie opens no /v1 route.
    let mut c = Client::new(&app);
    c.login(&app.keys[&Role::Clinician]).await;
    let cookie = c.cookie_header();
    let req = Request::builder()
        .uri(format!("/v1/recommendations/{id}/chart.svg"))
        .header("cookie", cookie)
        .body(Body::empty())
        .unwrap();
    let r = app.raw(req).await;
    assert_eq!(r.status, StatusCode::UNAUTHORIZED);
    let r = app.send(Method::GET, &format!("/v1/recommendations/{id}/chart.svg"), Some(Role::Integration), None).await;
    assert_eq!(r.status, StatusCode::FORBIDDEN);
    let v: Value = r.json;
    assert_eq!(v["code"], "forbidden");
}

async fn malformed_and_hostile_page_requests_get_a_clear_4xx_and_change_nothing(backend: Backend) {
    let app = spawn_app(backend).await;
    let id = post_example(&app, "p-hostile").await;
    let mut c = Client::new(&app);
    c.login(&app.keys[&Role::Clinician]).await;
    let long = "x".repeat(5000);
    let before = app.audit_count().await;
    for uri in [
        format!("/ui/patients/{long}"),
        "/ui/patients/p-hostile?cursor=s-1".into(),
        "/ui/patients/p-hostile?cursor=%FF%FE".into(),
        "/ui/patients/a%00b".into(),
        "/ui/recommendations/not-a-uuid".into(),
        "/ui/recommendations/00000000-0000-4000-8000-000000000000".into(),
        "/ui/audit".into(),
        format!("/ui/audit?patient_id={long}"),
        "/ui/access?before=abc".into(),
    ] {
        let r = c.get(&uri).await;
        assert!(r.status.is_client_error(), "{uri}: {}", r.status);
        assert!(r.headers["content-type"].to_str().unwrap().starts_with("text/html"), "{uri}");
    }
    let token = form_token(&c.get(&format!("/ui/recommendations/{id}")).await.text);
    let uri = format!("/ui/recommendations/{id}/feedback");
    for body in [
        vec![0xff, 0xfe, b'=', 0x80],
        b"csrf=a&csrf=b".to_vec(),
        format!("csrf={token}&choice=accept_lqg&choice=override").into_bytes(),
        format!("csrf={token}&choice=override&rate=1e309&reason=x").into_bytes(),
        format!("csrf={token}&choice=override&rate=-3&reason=x").into_bytes(),
        format!("csrf={token}&choice=override&rate=2&reason={}", "r".repeat(2000)).into_bytes(),
        format!("csrf={token}&choice=accept_lqg&corrects=00000000-0000-4000-8000-000000000000").into_bytes(),
    ] {
        let req = Request::builder()
            .method(Method::POST)
            .uri(&uri)
            .header("cookie", c.cookie_header())
            .header("content-type", "application/x-www-form-urlencoded")
            .body(Body::from(body.clone()))
            .unwrap();
        let r = app.raw(req).await;
        assert!(r.status.is_client_error(), "{:?}: {} {}", String::from_utf8_lossy(&body), r.status, r.text);
    }
    // A form sent as JSON, or with no session at all.
    let req = Request::builder()
        .method(Method::POST)
        .uri(&uri)
        .header("cookie", c.cookie_header())
        .header("content-type", "application/json")
        .body(Body::from(format!("{{\"csrf\":\"{token}\"}}")))
        .unwrap();
    assert_eq!(app.raw(req).await.status, StatusCode::BAD_REQUEST);
    let mut stranger = Client::new(&app);
    assert_eq!(
        stranger.post(&uri, &[("csrf", &token), ("choice", "accept_lqg")]).await.status,
        StatusCode::UNAUTHORIZED
    );
    assert_eq!(app.audit_count().await, before, "nothing was written");
    // A clinician's pages do not include the auditor's.
    assert_eq!(c.get("/ui/audit").await.status, StatusCode::FORBIDDEN);
    assert_eq!(c.get("/ui/access").await.status, StatusCode::FORBIDDEN);
}

async fn revoking_a_key_ends_its_sessions_and_a_revoked_key_cannot_log_in(backend: Backend) {
    let app = spawn_app(backend).await;
    let mut c = Client::new(&app);
    c.login(&app.keys[&Role::Clinician]).await;
    assert_eq!(c.get("/ui").await.status, StatusCode::OK);
    let id = glycemic_cds::keys::key_id(&app.keys[&Role::Clinician]).unwrap().to_string();
    assert!(app.store.revoke_key(&id, "2026-12-12T08:00:00Z").await.unwrap());
    let r = c.get("/ui").await;
    assert_eq!(r.status, StatusCode::UNAUTHORIZED);
    assert!(r.text.contains("revoked or has expired"), "{}", r.text);
    // The key cache trusts an entry for a second; after it the login is refused too.
    tokio::time::sleep(std::time::Duration::from_millis(1100)).await;
    let mut again = Client::new(&app);
    let r = again.login(&app.keys[&Role::Clinician]).await;
    assert_eq!(r.status, StatusCode::UNAUTHORIZED);
    assert!(r.text.contains("This key was revoked"), "{}", r.text);
    assert!(again.session().is_none());
}

async fn the_advice_page_lists_dextrose_and_says_where_the_risk_settings_were_learned(backend: Backend) {
    let app = spawn_app(backend).await;
    let mut w = example("window-typical.json");
    w["patient_id"] = json!("ward-2-bed-4");
    let decision = glycemic_cds::window::Window::from_json(
        &serde_json::to_vec(&w).unwrap(),
        &glycemic_cds::protocol::Charts::shipped(),
    )
    .unwrap()
    .decision_time;
    let at = |min: i64| glycemic_cds::units::rfc3339(decision - time::Duration::minutes(min));
    w["dextrose"] = json!([
        {"time": at(200), "grams": 25.0},
        {"start": at(120), "end": at(60), "grams_per_h": 5.0}
    ]);
    let r = app.post_window(&w).await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);
    let id = r.json["id"].as_str().unwrap().to_string();
    let mut c = Client::new(&app);
    c.login(&app.keys[&Role::Clinician]).await;
    let page = c.get(&format!("/ui/recommendations/{id}")).await;
    assert_eq!(page.status, StatusCode::OK);
    assert!(page.text.contains("Dextrose (glucose input to the model)"), "{}", page.text);
    assert!(page.text.contains("data-field=\"window.dextrose.0.grams\""), "the bolus");
    assert!(page.text.contains("data-field=\"window.dextrose.1.grams_per_h\""), "the infusion");
    assert!(page.text.contains("(infusion)") && page.text.contains("(bolus)"));
    // R3: where the spread over insulin sensitivity was learned, from the stored record.
    let note = page.text.split("id=\"risk-provenance\"").nth(1).expect("the provenance note");
    let pairs = glycemic_cds::control::shipped_provenance().pairs.to_string();
    assert!(note.contains(&pairs) && note.contains("icumm-drift"), "{note}");
    // The default spread is the whole fit's, and the note says so (engine msg-lqg 8).
    assert!(note.contains("uncertainty of the whole fit"), "{note}");
}

/// The advice page names the prior the fit used: the shipped population prior (the service's
/// default, engine msg-lqg 7) as not this ward's, and no prior line under the paper's MLE.
async fn the_advice_page_names_the_shipped_population_prior(backend: Backend) {
    use glycemic_cds::advice::{AdviceSettings, PriorInUse};
    let engine =
        glycemic_cds::service::Engine::new(glycemic_cds::protocol::Charts::shipped(), AdviceSettings::default())
            .with_prior_in_use(&PriorInUse::population());
    let app = crate::common::app::spawn_app_engine(backend, Default::default(), None, engine).await;
    let id = post_example(&app, "ward-1-bed-2").await;
    let mut c = Client::new(&app);
    c.login(&app.keys[&Role::Clinician]).await;
    let page = c.get(&format!("/ui/recommendations/{id}")).await;
    assert_eq!(page.status, StatusCode::OK);
    let line = page.text.split("id=\"fit-prior\"").nth(1).expect("the prior line");
    let line = visible_text(line.split("</span>").next().unwrap());
    assert!(line.contains("with the shipped population prior (not this ward's), which carried"), "{line}");
    assert!(line.contains('%'), "{line}");

    let plain = spawn_app(backend).await;
    let id = post_example(&plain, "ward-1-bed-3").await;
    let mut c = Client::new(&plain);
    c.login(&plain.keys[&Role::Clinician]).await;
    let page = c.get(&format!("/ui/recommendations/{id}")).await;
    assert!(!page.text.contains("id=\"fit-prior\""), "no prior, no line");
}

/// A low 30 min ago, the drip stopped, BG 6.1 mmol/L now (the typical day before it), sent
/// in mmol/L.
fn recent_low_in_mmol(decision: time::OffsetDateTime) -> serde_json::Value {
    let mut w = example("window-typical.json");
    w["patient_id"] = json!("ward-5-bed-1");
    let at = |min: i64| glycemic_cds::units::rfc3339(decision - time::Duration::minutes(min));
    let g = w["glucose"].as_array_mut().unwrap();
    g.retain(|r| r["time"].as_str().unwrap() < at(100).as_str());
    g.push(json!({ "time": at(60), "value": 118, "unit": "mg/dL" }));
    g.push(json!({ "time": at(30), "value": 55, "unit": "mg/dL" }));
    g.push(json!({ "time": at(0), "value": 110, "unit": "mg/dL" }));
    for r in g.iter_mut() {
        let v = r["value"].as_f64().unwrap() / glycemic_cds::units::MG_DL_PER_MMOL_L;
        r["value"] = json!((v * 10.0).round() / 10.0);
        r["unit"] = json!("mmol/L");
    }
    w["insulin"].as_array_mut().unwrap().push(json!({ "time": at(28), "rate_u_per_h": 0.0 }));
    w
}

async fn a_recent_low_sent_in_mmol_per_l_is_shown_in_mmol_per_l_with_the_low_and_its_time(backend: Backend) {
    let app = spawn_app(backend).await;
    let decision = time::macros::datetime!(2026-03-02 14:00 UTC);
    let r = app.post_window(&recent_low_in_mmol(decision)).await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);
    assert_eq!(r.json["glucose_unit_sent"], "mmol/L");
    let id = r.json["id"].as_str().unwrap().to_string();
    let mut c = Client::new(&app);
    c.login(&app.keys[&Role::Clinician]).await;
    let page = c.get(&format!("/ui/recommendations/{id}")).await;
    assert_eq!(page.status, StatusCode::OK);
    let text = visible_text(&page.text);
    assert!(text.contains("Chart advice") && text.contains("Model advice"), "{text}");
    assert!(text.contains("Chart's next BG check") && text.contains("Model's next BG check"));
    assert!(text.contains("BG in mmol/L"), "{text}");
    assert!(text.contains("3.1 mmol/L (56 mg/dL) at 13:30 UTC"), "the low and its time, in the unit sent: {text}");
    assert!(text.contains(r.json["protocol"]["action"].as_str().unwrap()), "the chart's action in words");
    assert!(page.text.contains("<details class=\"model-details\""), "the model's details are folded");
}

on_both_backends! {
    a_recent_low_sent_in_mmol_per_l_is_shown_in_mmol_per_l_with_the_low_and_its_time,
    the_advice_page_names_the_shipped_population_prior,
    a_clinician_logs_in_reads_a_recommendation_and_logs_out,
    an_integration_key_an_unknown_key_and_a_login_without_its_token_are_refused,
    a_forged_an_idle_and_an_expired_cookie_are_refused,
    every_page_carries_the_security_headers_and_no_script,
    a_patient_id_holding_markup_renders_as_text,
    feedback_from_the_form_is_audited_with_the_person_and_needs_its_token,
    the_auditor_filters_counts_verifies_and_exports_with_formulas_neutralised,
    the_picture_is_served_to_api_keys_only_and_drawn_from_the_stored_record,
    malformed_and_hostile_page_requests_get_a_clear_4xx_and_change_nothing,
    revoking_a_key_ends_its_sessions_and_a_revoked_key_cannot_log_in,
    the_advice_page_lists_dextrose_and_says_where_the_risk_settings_were_learned,
}
