//! The audit log is append-only and tamper-evident: SQL cannot update or delete a record, and
//! an edit or deletion made behind the service's back (triggers dropped by hand) is reported by
//! `verify` at the first broken sequence number. On SQLite here and on PostgreSQL in
//! `tamper_on_postgres.rs`.

mod common;

use axum::http::Method;
use common::app::{example, spawn_app};
use glycemic_cds::store::keys::Role;

async fn seeded_app() -> common::app::TestApp {
    let app = spawn_app().await;
    for _ in 0..4 {
        assert_eq!(app.post_window(&example("window-typical.json")).await.status, 201);
    }
    app
}

#[tokio::test]
async fn update_and_delete_through_sql_are_refused() {
    let app = seeded_app().await;
    let e = app.db.execute("UPDATE audit_log SET created_at = 'x' WHERE seq = 2").await.unwrap_err();
    assert!(e.contains("append-only"), "{e}");
    let e = app.db.execute("DELETE FROM audit_log WHERE seq = 4").await.unwrap_err();
    assert!(e.contains("append-only"), "{e}");
    let e = app.db.execute("DELETE FROM audit_log").await.unwrap_err();
    assert!(e.contains("append-only"), "{e}");
    assert_eq!(app.audit_count().await, 4);
}

#[tokio::test]
async fn an_edit_behind_the_services_back_is_found_at_its_sequence_number() {
    let app = seeded_app().await;
    app.db.edit_record(3).await;
    let v = app.send(Method::GET, "/v1/audit/verify", Some(Role::Auditor), None).await;
    assert_eq!(v.json["ok"], false, "{}", v.text);
    assert_eq!(v.json["first_broken_sequence"], 3);
    assert_eq!(v.json["records"], 2);
    assert!(v.json["reason"].as_str().unwrap().contains("edited"));
}

#[tokio::test]
async fn a_deletion_behind_the_services_back_is_found_at_its_sequence_number() {
    let app = seeded_app().await;
    app.db.lift_append_only_guard("DELETE").await;
    assert_eq!(app.db.execute("DELETE FROM audit_log WHERE seq = 2").await.unwrap(), 1);
    let v = app.send(Method::GET, "/v1/audit/verify", Some(Role::Auditor), None).await;
    assert_eq!(v.json["ok"], false);
    assert_eq!(v.json["first_broken_sequence"], 2);
}

#[tokio::test]
async fn every_recommendation_record_holds_the_controller_and_its_settings() {
    let app = seeded_app().await;
    let row = app.db.texts("SELECT content FROM audit_log WHERE seq = 1").await;
    let content: serde_json::Value = serde_json::from_str(&row[0]).unwrap();
    let record = &content["record"];
    let controller = &record["settings"]["controller"];
    assert_eq!(controller["name"], "risk-bounded", "{record}");
    let risk = &controller["risk"];
    for (key, value) in [
        ("alpha", 0.05),
        ("low_mg_dl", 80.0),
        // The shipped calibration (`risk-aware.md` R3; 0.15 before it).
        ("omega_per_sqrt_h", 0.0381),
        ("se_scale", 0.1151),
        ("late_margin_h", 0.5),
        ("step_limit_u_per_h", 3.0),
    ] {
        assert_eq!(risk[key].as_f64(), Some(value), "settings.controller.risk.{key}");
    }
    // With where those settings came from (R3).
    let provenance = &record["settings"]["risk_settings_provenance"];
    assert!(provenance["source"].as_str().unwrap().contains("icumm-drift"), "{provenance}");
    assert!(provenance["pairs"].as_u64().unwrap() > 1000, "{provenance}");
    assert!(provenance["created"].is_string() && provenance["engine_version"].is_string(), "{provenance}");
    // And every bound that moved the rate, with its value, is in the stored answer.
    let guards = record["recommendation"]["lqg"]["guards"].as_array().unwrap();
    assert!(guards.iter().any(|g| g["binding"] == true && g["value_u_per_h"].is_number()), "{guards:?}");
    assert_eq!(record["recommendation"]["lqg"]["controller"], "risk-bounded");
}
