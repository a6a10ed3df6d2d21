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
        ("rec-1", "rec-1", None),
        ("rec-2", "rec-2", None),
        ("fb-1", "rec-1", Some("accepted")),
        ("fb-2", "rec-2", Some("overridden")),
        ("fb-3", "rec-2", Some("accepted")),
    ];
    let mut prev = GENESIS.to_string();
    for (k, (id, rec, outcome)) in records.iter().enumerate() {
        let seq = k as i64 + 1;
        let common = format!(r#""id":"{id}","created_at":"2026-12-01T00:00:00Z","key_id":"k","request_id":"r{seq}""#);
        let (kind, json, columns) = match outcome {
            None => (
                "recommendation",
                format!(
                    r#"{{{common},"kind":"recommendation","recommendation":{{"patient_id":"p","decision_time":"2026-12-01T00:00:00Z","protocol":{{"id":"yale"}}}}}}"#
                ),
                "'p', 'yale', 1796083200000",
            ),
            Some(o) => (
                "feedback",
                format!(r#"{{{common},"kind":"feedback","recommendation_id":"{rec}","outcome":"{o}"}}"#),
                "NULL, NULL, NULL",
            ),
        };
        let (body, hash) = (content(seq, &json), link(&prev, &content(seq, &json)));
        db.execute(&format!(
            "INSERT INTO audit_log (seq, kind, record_id, recommendation_id, patient_id, protocol, decision_time_ms, created_at, key_id, request_id, content, prev_hash, hash)
             VALUES ({seq}, '{kind}', '{id}', '{rec}', {columns}, '2026-12-01T00:00:00Z', 'k', 'r{seq}', '{body}', '{prev}', '{hash}')"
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

    let (store, _writer) =
        glycemic_cds::store::open(&db.url, glycemic_cds::store::Opening::CreateIfMissing).await.unwrap();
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

/// A copy column changed behind the service's back, the content untouched: an advice moved to
/// another patient or another time, a nurse's override moved to another advice. Each is a
/// break at its record, online and offline (`audit verify`), and the export still verifies (it
/// carries no copies: the content is the record).
async fn a_changed_copy_column_is_found_at_its_sequence_online_and_offline(backend: Backend) {
    let app = seeded_app(backend).await;
    let id = app.post_window(&example("window-typical.json")).await.json["id"].as_str().unwrap().to_string();
    let fb = serde_json::json!({ "outcome": "overridden", "rate_given_u_per_h": 3.0, "reason": "feeds stopped" });
    let uri = format!("/v1/recommendations/{id}/feedback");
    assert_eq!(app.send(Method::POST, &uri, Some(Role::Clinician), Some(&fb)).await.status, 201);
    app.db.lift_append_only_guard("UPDATE").await;
    let first = app.db.texts("SELECT record_id FROM audit_log WHERE seq = 1").await.remove(0);
    let cases = [
        ("patient_id", 3, "UPDATE audit_log SET patient_id = 'another-patient' WHERE seq = 3".to_string()),
        (
            "decision_time_ms",
            2,
            "UPDATE audit_log SET decision_time_ms = decision_time_ms - 3600000 WHERE seq = 2".into(),
        ),
        ("recommendation_id", 6, format!("UPDATE audit_log SET recommendation_id = '{first}' WHERE seq = 6")),
        ("protocol", 4, "UPDATE audit_log SET protocol = 'icu-b' WHERE seq = 4".into()),
    ];
    for (column, seq, edit) in cases {
        let before = app
            .db
            .texts(&format!("SELECT COALESCE(CAST({column} AS TEXT), '-') FROM audit_log WHERE seq = {seq}"))
            .await;
        assert_eq!(app.db.execute(&edit).await.unwrap(), 1, "{edit}");
        // A full verification: the records were verified before the edit.
        let v = full_verification(&app).await;
        assert_eq!(v["ok"], false, "{column}: {v}");
        assert_eq!(v["first_broken_sequence"], seq, "{column}");
        let reason = format!("the row's {column} disagrees with its content");
        assert_eq!(v["reason"], reason.as_str());
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_glycemic-cds"))
            .args(["audit", "verify", "--database", &app.db.url])
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert_eq!(out.status.code(), Some(1), "{column}: {text}");
        assert!(text.starts_with(&format!("broken at sequence {seq}: {reason}")), "{text}");
        // Put back, so that the next column is caught on its own.
        let value = if before[0] == "-" { "NULL".to_string() } else { format!("'{}'", before[0]) };
        app.db.execute(&format!("UPDATE audit_log SET {column} = {value} WHERE seq = {seq}")).await.unwrap();
        let v = full_verification(&app).await;
        assert_eq!(v["ok"], true, "{column} put back: {v}");
    }
}

/// A full verification through `POST /v1/audit/verify-jobs`, polled until done: its result.
async fn full_verification(app: &crate::common::app::TestApp) -> serde_json::Value {
    let started = app.send(Method::POST, "/v1/audit/verify-jobs", Some(Role::Auditor), None).await;
    assert_eq!(started.status, 202, "{}", started.text);
    let location = started.headers["location"].to_str().unwrap().to_string();
    for _ in 0..600 {
        let job = app.send(Method::GET, &location, Some(Role::Auditor), None).await;
        assert_eq!(job.status, 200, "{}", job.text);
        match job.json["state"].as_str() {
            Some("running") => tokio::time::sleep(std::time::Duration::from_millis(20)).await,
            Some("done") => {
                assert_eq!(job.json["checked"], job.json["result"]["records"], "{}", job.text);
                return job.json["result"].clone();
            }
            _ => panic!("{}", job.text),
        }
    }
    panic!("the job did not end in 12 s")
}

/// `GET /v1/audit/verify` checks what was appended since the last verification; an edit of a
/// record verified before is found by a full verification, after which the break is reported
/// by every verify until the log is restored.
async fn verify_is_incremental_and_a_full_verification_finds_an_old_edit(backend: Backend) {
    let app = seeded_app(backend).await;
    let get = || app.send(Method::GET, "/v1/audit/verify", Some(Role::Auditor), None);
    let v = get().await;
    assert_eq!(
        (v.json["ok"].as_bool(), v.json["records"].as_i64(), v.json["verified_from"].as_i64()),
        (Some(true), Some(4), Some(0))
    );
    assert_eq!(v.json["complete"], true);
    for _ in 0..2 {
        assert_eq!(app.post_window(&example("window-typical.json")).await.status, 201);
    }
    let v = get().await;
    assert_eq!((v.json["records"].as_i64(), v.json["verified_from"].as_i64()), (Some(6), Some(4)), "{}", v.text);
    app.db.edit_record(2).await;
    let v = get().await;
    assert_eq!(
        v.json["ok"], true,
        "record 2 was verified before the edit: an incremental verify does not look at it again"
    );
    let full = full_verification(&app).await;
    assert_eq!((full["ok"].as_bool(), full["first_broken_sequence"].as_i64()), (Some(false), Some(2)), "{full}");
    assert_eq!(full["verified_from"], 0);
    let v = get().await;
    assert_eq!(
        (v.json["ok"].as_bool(), v.json["first_broken_sequence"].as_i64()),
        (Some(false), Some(2)),
        "{}",
        v.text
    );
    // The record at the last verified head rewritten: the next incremental verify says so.
    let app2 = seeded_app(backend).await;
    assert_eq!(app2.send(Method::GET, "/v1/audit/verify", Some(Role::Auditor), None).await.json["ok"], true);
    app2.db.edit_record(4).await;
    let v = app2.send(Method::GET, "/v1/audit/verify", Some(Role::Auditor), None).await;
    assert_eq!(
        (v.json["ok"].as_bool(), v.json["first_broken_sequence"].as_i64()),
        (Some(false), Some(4)),
        "{}",
        v.text
    );
    assert!(v.json["reason"].as_str().unwrap().contains("edited"), "{}", v.text);
}

/// Records kept compressed (`serve --compress-content`) beside plain ones: stored in a fraction
/// of the bytes, read back, listed, exported and verified as the same canonical text, online
/// and offline; a rewrite of the compressed bytes, damaged bytes, or a plain text put beside
/// them are each found at their sequence number.
async fn compressed_content_reads_back_as_stored_and_an_edit_of_it_is_found(backend: Backend) {
    use glycemic_cds::store::content::compress;
    let app = seeded_app(backend).await;
    app.store.compress_content(true);
    let mut posted = Vec::new();
    for _ in 0..3 {
        let r = app.post_window(&example("window-typical.json")).await;
        assert_eq!(r.status, 201, "{}", r.text);
        posted.push(r.json);
    }
    let zipped =
        app.db.texts("SELECT CAST(seq AS TEXT) FROM audit_log WHERE content_zstd IS NOT NULL ORDER BY seq").await;
    assert_eq!(zipped, ["5", "6", "7"]);
    let bytes = match backend {
        Backend::Sqlite => {
            "SELECT CAST(length(content) AS TEXT) || ' ' || CAST(length(content_zstd) AS TEXT) FROM audit_log WHERE seq = 6"
        }
        Backend::Postgres => {
            "SELECT CAST(octet_length(content) AS TEXT) || ' ' || CAST(octet_length(content_zstd) AS TEXT) FROM audit_log WHERE seq = 6"
        }
    };
    let sizes = app.db.texts(bytes).await.remove(0);
    let plain: usize = app.db.texts("SELECT content FROM audit_log WHERE seq = 2").await.remove(0).len();
    let (text_len, zstd_len) = sizes.split_once(' ').unwrap();
    assert_eq!(text_len, "0", "a compressed record keeps no plain text");
    let zstd_len: usize = zstd_len.parse().unwrap();
    assert!(zstd_len * 2 < plain, "{zstd_len} compressed bytes against {plain} plain");
    // Read back as posted, and listed.
    for p in &posted {
        let id = p["id"].as_str().unwrap();
        let got = app.send(Method::GET, &format!("/v1/recommendations/{id}"), Some(Role::Clinician), None).await;
        assert_eq!(got.status, 200, "{}", got.text);
        assert_eq!(got.json["lqg"], p["lqg"], "{id}");
        assert_eq!(got.json["id"], p["id"]);
    }
    let list = app.send(Method::GET, "/v1/recommendations?limit=3", Some(Role::Clinician), None).await;
    assert_eq!(list.json["items"][0]["id"], posted[2]["id"], "{}", list.text);
    // The chain holds over the canonical text, in the service and offline; the export has it.
    assert_eq!(full_verification(&app).await["ok"], true);
    let cli = |args: &[&str]| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_glycemic-cds")).args(args).output().unwrap();
        (out.status.code(), String::from_utf8_lossy(&out.stdout).into_owned())
    };
    let (code, text) = cli(&["audit", "verify", "--database", &app.db.url]);
    assert_eq!((code, text.starts_with("ok: 7 records")), (Some(0), true), "{text}");
    let export = app.db.dir.0.join("export.jsonl");
    let (code, text) = cli(&["audit", "export", "--output", export.to_str().unwrap(), "--database", &app.db.url]);
    assert_eq!(code, Some(0), "{text}");
    let lines: Vec<serde_json::Value> =
        std::fs::read_to_string(&export).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 7);
    let (code, text) = cli(&["audit", "verify", "--input", export.to_str().unwrap()]);
    assert_eq!(code, Some(0), "the export verifies: {text}");

    // Edits of a compressed record behind the service's back.
    app.db.lift_append_only_guard("UPDATE").await;
    let content6: String = app.store.chain_rows(5, 1).await.unwrap().remove(0).content;
    // The record's JSON as written: the canonical text is `{"sequence":6,"record":JSON}`.
    let record6 = content6.strip_prefix("{\"sequence\":6,\"record\":").unwrap().strip_suffix('}').unwrap().to_string();
    assert!(record6.contains("\"rate_u_per_h\":"), "{record6}");
    let hex = |b: &[u8]| b.iter().map(|x| format!("{x:02x}")).collect::<String>();
    let blob = |b: &[u8]| match backend {
        Backend::Sqlite => format!("X'{}'", hex(b)),
        Backend::Postgres => format!("'\\x{}'::bytea", hex(b)),
    };
    let edited = record6.replacen("\"patient_id\":\"", "\"patient_id\":\"x", 1);
    assert_ne!(edited, record6);
    let original = compress(&record6);
    let stored_hex = match backend {
        Backend::Sqlite => "SELECT lower(hex(content_zstd)) FROM audit_log WHERE seq = 6",
        Backend::Postgres => "SELECT encode(content_zstd, 'hex') FROM audit_log WHERE seq = 6",
    };
    assert_eq!(app.db.texts(stored_hex).await.remove(0), hex(&original), "the writer's compression, byte for byte");
    let cases = [
        ("rewritten", format!("content_zstd = {}", blob(&compress(&edited)))),
        ("damaged", format!("content_zstd = {}", blob(&original[..original.len() / 2]))),
        ("a plain text beside it", format!("content = '{}'", content6.replace('\'', "''"))),
    ];
    for (what, set) in cases {
        assert_eq!(app.db.execute(&format!("UPDATE audit_log SET {set} WHERE seq = 6")).await.unwrap(), 1, "{what}");
        let v = full_verification(&app).await;
        assert_eq!((v["ok"].as_bool(), v["first_broken_sequence"].as_i64()), (Some(false), Some(6)), "{what}: {v}");
        let (code, text) = cli(&["audit", "verify", "--database", &app.db.url]);
        assert_eq!(code, Some(1), "{what}: {text}");
        assert!(text.starts_with("broken at sequence 6"), "{what}: {text}");
        let put_back = format!("UPDATE audit_log SET content = '', content_zstd = {} WHERE seq = 6", blob(&original));
        app.db.execute(&put_back).await.unwrap();
        assert_eq!(full_verification(&app).await["ok"], true, "{what} put back");
    }
}

on_both_backends! {
    compressed_content_reads_back_as_stored_and_an_edit_of_it_is_found,
    verify_is_incremental_and_a_full_verification_finds_an_old_edit,
    a_changed_copy_column_is_found_at_its_sequence_online_and_offline,
    update_and_delete_through_sql_are_refused,
    an_edit_behind_the_services_back_is_found_at_its_sequence_number,
    a_deletion_behind_the_services_back_is_found_at_its_sequence_number,
    every_recommendation_record_holds_the_controller_and_its_settings,
    the_outcome_column_is_filled_from_the_records_stored_before_it,
}
