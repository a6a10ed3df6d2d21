//! The audit log is append-only and tamper-evident: SQL cannot update or delete a record, and
//! an edit or deletion made behind the service's back (triggers dropped by hand) is reported by
//! `verify` at the first broken sequence number. Each test on SQLite and on PostgreSQL.

use glycemic_cds::store::ports::*;

use crate::common::app::{example, spawn_app};
use crate::common::db::Backend;
use axum::http::Method;
use glycemic_cds::keys::Role;

async fn seeded_app(backend: Backend) -> crate::common::app::TestApp {
    let app = spawn_app(backend).await;
    for _ in 0..4 {
        assert_eq!(app.post_window(&example("window-typical.json")).await.status, 201);
    }
    app
}

async fn update_and_delete_through_sql_are_refused(backend: Backend) {
    let app = seeded_app(backend).await;
    let e = app.db.execute("UPDATE audit_log SET created_at = 'x' WHERE seq = 2").await.unwrap_err();
    assert!(e.contains("append-only"), "{e}");
    let e = app.db.execute("DELETE FROM audit_log WHERE seq = 4").await.unwrap_err();
    assert!(e.contains("append-only"), "{e}");
    let e = app.db.execute("DELETE FROM audit_log").await.unwrap_err();
    assert!(e.contains("append-only"), "{e}");
    assert_eq!(app.audit_count().await, 4);
}

async fn an_edit_behind_the_services_back_is_found_at_its_sequence_number(backend: Backend) {
    let app = seeded_app(backend).await;
    app.db.edit_record(3).await;
    let v = app.send(Method::GET, "/v1/audit/verify", Some(Role::Auditor), None).await;
    assert_eq!(v.json["ok"], false, "{}", v.text);
    assert_eq!(v.json["first_broken_sequence"], 3);
    assert_eq!(v.json["records"], 2);
    assert!(v.json["reason"].as_str().unwrap().contains("edited"));
}

async fn a_deletion_behind_the_services_back_is_found_at_its_sequence_number(backend: Backend) {
    let app = seeded_app(backend).await;
    app.db.lift_append_only_guard("DELETE").await;
    assert_eq!(app.db.execute("DELETE FROM audit_log WHERE seq = 2").await.unwrap(), 1);
    let v = app.send(Method::GET, "/v1/audit/verify", Some(Role::Auditor), None).await;
    assert_eq!(v.json["ok"], false);
    assert_eq!(v.json["first_broken_sequence"], 2);
}

async fn every_recommendation_record_holds_the_controller_and_its_settings(backend: Backend) {
    let app = seeded_app(backend).await;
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

/// A database written before feedback outcomes had their own column: the migration fills the
/// column from the stored records, the chain still verifies (with the copies checked), and the
/// auditor's outcome filter finds them.
async fn the_outcome_column_is_filled_from_the_records_stored_before_it(backend: Backend) {
    use glycemic_cds::chain::{GENESIS, content, link};
    use glycemic_cds::store::{FeedbackOutcome, ListFilter, OutcomeFilter};

    let db = crate::common::db::TestDb::unmigrated(backend, "outcome-column").await;
    db.migrate_before("feedback_outcome").await;
    let records = [
        ("rec-1", "rec-1", r#"{"id":"rec-1","kind":"recommendation"}"#),
        ("rec-2", "rec-2", r#"{"id":"rec-2","kind":"recommendation"}"#),
        ("fb-1", "rec-1", r#"{"id":"fb-1","kind":"feedback","outcome":"accepted"}"#),
        ("fb-2", "rec-2", r#"{"id":"fb-2","kind":"feedback","outcome":"overridden"}"#),
        ("fb-3", "rec-2", r#"{"id":"fb-3","kind":"feedback","outcome":"accepted"}"#),
    ];
    let mut prev = GENESIS.to_string();
    for (k, (id, rec, json)) in records.iter().enumerate() {
        let seq = k as i64 + 1;
        let kind = if id.starts_with("rec") { "recommendation" } else { "feedback" };
        let (body, hash) = (content(seq, json), link(&prev, &content(seq, json)));
        let protocol = if kind == "recommendation" { "'yale'" } else { "NULL" };
        db.execute(&format!(
            "INSERT INTO audit_log (seq, kind, record_id, recommendation_id, protocol, created_at, key_id, request_id, content, prev_hash, hash)
             VALUES ({seq}, '{kind}', '{id}', '{rec}', {protocol}, '2026-12-01T00:00:00Z', 'k', 'r{seq}', '{body}', '{prev}', '{hash}')"
        ))
        .await
        .unwrap();
        prev = hash;
    }

    glycemic_cds::store::migrate(&db.url).await.unwrap();
    let outcomes = db.texts("SELECT COALESCE(outcome, '-') FROM audit_log ORDER BY seq").await;
    assert_eq!(outcomes, ["-", "-", "accepted", "overridden", "accepted"]);
    let e = db.execute("UPDATE audit_log SET outcome = 'overridden' WHERE seq = 3").await.unwrap_err();
    assert!(e.contains("append-only"), "the guard is back after the migration: {e}");

    let (store, _writer) = glycemic_cds::store::open(&db.url).await.unwrap();
    let v = store.verify().await.unwrap();
    assert_eq!((v.records, v.broken), (5, None));
    let current = |outcome| ListFilter { outcome: Some(outcome), limit: 10, ..Default::default() };
    let ids = |rows: Vec<glycemic_cds::store::StoredRecord>| rows.into_iter().map(|r| r.record_id).collect::<Vec<_>>();
    // rec-2's current feedback (fb-3) accepted, though an earlier one overrode.
    let accepted = store.list(&current(OutcomeFilter::Is(FeedbackOutcome::Accepted))).await.unwrap();
    assert_eq!(ids(accepted), ["rec-2", "rec-1"]);
    let overridden = store.list(&current(OutcomeFilter::Is(FeedbackOutcome::Overridden))).await.unwrap();
    assert!(overridden.is_empty());
    let counts = store.outcome_counts(&ListFilter { limit: 10, ..Default::default() }).await.unwrap();
    assert_eq!(counts.len(), 1, "{counts:?}");
    assert_eq!(
        (counts[0].protocol.as_str(), counts[0].outcome.as_deref(), counts[0].count),
        ("yale", Some("accepted"), 2)
    );

    // An outcome copied wrong behind the service's back is a break, at its record.
    db.lift_append_only_guard("UPDATE").await;
    db.execute("UPDATE audit_log SET outcome = 'overridden' WHERE seq = 5").await.unwrap();
    let v = store.verify().await.unwrap();
    let broken = v.broken.unwrap();
    assert_eq!((broken.sequence, broken.reason.as_str()), (5, "the row's outcome disagrees with its content"));
}

on_both_backends! {
    update_and_delete_through_sql_are_refused,
    an_edit_behind_the_services_back_is_found_at_its_sequence_number,
    a_deletion_behind_the_services_back_is_found_at_its_sequence_number,
    every_recommendation_record_holds_the_controller_and_its_settings,
    the_outcome_column_is_filled_from_the_records_stored_before_it,
}
