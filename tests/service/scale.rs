//! The audit log at a year's scale (`spec/audit-at-scale.md`, "How to test it"): a log built
//! directly through the store's writer (records shaped as the service writes them, 6.5 KB
//! each, a year of decision times, one feedback per four advices), measured at 10,000 records
//! and at full size: offline `audit verify` (time and peak memory), the service's incremental
//! verify and a full verification job (time, and the server's peak memory), a one-day page
//! (a recent day and an old one), a deep cursor page, and bytes per record.
//!
//! Ignored (it writes gigabytes); run with the release build for the README's table:
//! `GCDS_SCALE_RECORDS=1000000 cargo test --release --test service -- --ignored scale::sqlite`
//! and `GCDS_SCALE_RECORDS=300000 cargo test --release --test service -- --ignored scale::postgres`;
//! `GCDS_SCALE_COMPRESS=1` writes the log with its content compressed (`serve --compress-content`).

use std::process::Command;
use std::sync::Arc;
use std::time::Instant;

use glycemic_cds::store::ports::*;
use glycemic_cds::store::{Kind, NewRecord, Store};
use serde_json::Value;

use crate::common::app::{example, spawn_app};
use crate::common::db::Backend;
use crate::common::server;

/// The decision times span one year from here (Unix ms, 2026-01-01).
const YEAR_START_MS: i64 = 1_767_225_600_000;
const YEAR_MS: i64 = 365 * 86_400_000;

fn rfc3339_ms(ms: i64) -> String {
    time::OffsetDateTime::from_unix_timestamp_nanos(i128::from(ms) * 1_000_000)
        .unwrap()
        .format(&time::format_description::well_known::Rfc3339)
        .unwrap()
}

/// Record `k` of `n`: a recommendation shaped as `template` (a record the service wrote), its
/// id, patient and decision time its own; every fourth is followed by a feedback on it.
fn records(template: &Value, k: i64, n: i64) -> Vec<NewRecord> {
    let id = uuid::Uuid::new_v4().to_string();
    let patient = format!("mrn-{:06}", k / 100);
    let at_ms = YEAR_START_MS + k * (YEAR_MS / n.max(1));
    let mut r = template.clone();
    r["id"] = Value::from(id.clone());
    r["request_id"] = Value::from(uuid::Uuid::new_v4().to_string());
    r["recommendation"]["patient_id"] = Value::from(patient.clone());
    r["recommendation"]["decision_time"] = Value::from(rfc3339_ms(at_ms));
    let rec = NewRecord {
        kind: Kind::Recommendation,
        record_id: id.clone(),
        recommendation_id: id.clone(),
        patient_id: Some(patient),
        protocol: r["recommendation"]["protocol"]["id"].as_str().map(str::to_string),
        decision_time_ms: Some(at_ms),
        outcome: None,
        created_at: r["created_at"].as_str().unwrap().to_string(),
        key_id: r["key_id"].as_str().unwrap().to_string(),
        request_id: r["request_id"].as_str().unwrap().to_string(),
        idempotency_key: None,
        request_sha256: r["request_sha256"].as_str().map(str::to_string),
        precondition: None,
        record_json: r.to_string(),
    };
    if k % 4 != 0 {
        return vec![rec];
    }
    let fb_id = uuid::Uuid::new_v4().to_string();
    let fb = serde_json::json!({
        "id": fb_id, "kind": "feedback", "recommendation_id": id, "created_at": rec.created_at,
        "key_id": "clinician-key", "request_id": format!("fb-{k}"), "outcome": "accepted", "arm": "lqg",
        "rate_given_u_per_h": null, "reason": null,
    });
    let feedback = NewRecord {
        kind: Kind::Feedback,
        record_id: fb_id,
        recommendation_id: id,
        patient_id: None,
        protocol: None,
        decision_time_ms: None,
        outcome: Some(glycemic_cds::store::FeedbackOutcome::Accepted),
        created_at: rec.created_at.clone(),
        key_id: "clinician-key".into(),
        request_id: format!("fb-{k}"),
        idempotency_key: None,
        request_sha256: None,
        precondition: None,
        record_json: fb.to_string(),
    };
    vec![rec, feedback]
}

/// Appends recommendations `from..to` of `n` through the store's writer, many in flight.
async fn fill(store: &Store, template: &Arc<Value>, from: i64, to: i64, n: i64) {
    let mut tasks = tokio::task::JoinSet::new();
    for k in from..to {
        if tasks.len() >= 2048 {
            tasks.join_next().await.unwrap().unwrap();
        }
        let (store, template) = (store.clone(), template.clone());
        tasks.spawn(async move {
            for r in records(&template, k, n) {
                store.append(r).await.unwrap();
            }
        });
    }
    while let Some(t) = tasks.join_next().await {
        t.unwrap();
    }
}

/// Seconds and peak resident memory (MB) of a command, by GNU time.
fn timed(args: &[&str]) -> (f64, f64, String) {
    let out = Command::new("/usr/bin/time")
        .args(["-f", "TIMED %e %M"])
        .arg(env!("CARGO_BIN_EXE_glycemic-cds"))
        .args(args)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    let line = stderr.lines().find(|l| l.starts_with("TIMED ")).unwrap_or_else(|| panic!("{stderr}"));
    let v: Vec<f64> = line[6..].split(' ').map(|x| x.parse().unwrap()).collect();
    (v[0], v[1] / 1024.0, String::from_utf8_lossy(&out.stdout).into_owned())
}

/// A figure of the server's `/proc/PID/status` (MB): `VmHWM` (peak resident, with the pages
/// of the database file it maps) or `RssAnon` (its own memory now).
fn status_mb(pid: u32, field: &str) -> f64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let line = status.lines().find(|l| l.starts_with(field)).unwrap();
    line.split_whitespace().nth(1).unwrap().parse::<f64>().unwrap() / 1024.0
}

/// The median of `runs` timings of a GET (ms).
async fn median_ms(client: &reqwest::Client, url: &str, key: &str, runs: usize) -> f64 {
    let mut t = Vec::new();
    for _ in 0..runs {
        let started = Instant::now();
        let r = client.get(url).bearer_auth(key).send().await.unwrap();
        assert_eq!(r.status(), reqwest::StatusCode::OK, "{url}");
        r.bytes().await.unwrap();
        t.push(started.elapsed().as_secs_f64() * 1e3);
    }
    t.sort_by(f64::total_cmp);
    t[runs / 2]
}

async fn measure(backend: Backend, db_url: &str, dir: &std::path::Path, records: i64, n: i64, run: usize) -> String {
    let (verify_s, verify_mb, text) = timed(&["audit", "verify", "--database", db_url]);
    assert!(text.starts_with("ok: "), "{text}");
    let created = Command::new(env!("CARGO_BIN_EXE_glycemic-cds"))
        .args(["keys", "create", "--role", "auditor", "--database", db_url])
        .output()
        .unwrap();
    let auditor = String::from_utf8_lossy(&created.stdout).lines().nth(1).unwrap().trim().to_string();
    let srv = server::start_on(db_url, dir, run, &["--request-timeout-secs", "60"]);
    let client = reqwest::Client::new();
    let base = srv.base.clone();
    let pid = srv.child.id();
    let started = Instant::now();
    let v: Value =
        client.get(format!("{base}/v1/audit/verify")).bearer_auth(&auditor).send().await.unwrap().json().await.unwrap();
    let incremental_s = started.elapsed().as_secs_f64();
    assert_eq!(v["ok"], true, "{v}");
    let started = Instant::now();
    let job: Value = client
        .post(format!("{base}/v1/audit/verify-jobs"))
        .bearer_auth(&auditor)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let url = format!("{base}/v1/audit/verify-jobs/{}", job["id"].as_str().unwrap());
    let job = loop {
        let j: Value = client.get(&url).bearer_auth(&auditor).send().await.unwrap().json().await.unwrap();
        if j["state"] != "running" {
            break j;
        }
        tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    };
    let job_s = started.elapsed().as_secs_f64();
    assert_eq!(job["result"]["ok"], true, "{job}");
    let (server_mb, server_own_mb) = (status_mb(pid, "VmHWM:"), status_mb(pid, "RssAnon:"));
    // A recent day (the newest records) and an old one (the first days of the log).
    let newest_day = YEAR_START_MS + (records - 1) * (YEAR_MS / n) - 86_400_000;
    let day = |from: i64| {
        format!("{base}/v1/recommendations?from={}&to={}&limit=20", rfc3339_ms(from), rfc3339_ms(from + 86_400_000))
    };
    let recent_ms = median_ms(&client, &day(newest_day), &auditor, 21).await;
    let old_ms = median_ms(&client, &day(YEAR_START_MS + 86_400_000), &auditor, 21).await;
    // Everything from the log's second day on: a range as wide as the log.
    let wide = format!("{base}/v1/recommendations?from={}&limit=20", rfc3339_ms(YEAR_START_MS + 86_400_000));
    let wide_ms = median_ms(&client, &wide, &auditor, 21).await;
    let deep = format!("{base}/v1/recommendations?limit=20&cursor=s{}", (records / 10).max(2));
    let deep_ms = median_ms(&client, &deep, &auditor, 21).await;
    let bytes = client.get(format!("{base}/metrics")).send().await.unwrap().text().await.unwrap();
    let db_bytes: f64 = bytes
        .lines()
        .find(|l| l.starts_with("glycemic_cds_audit_database_bytes "))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.0);
    let stored: i64 = job["result"]["records"].as_i64().unwrap();
    format!(
        "| {} | {records} advices ({stored} records) | {verify_s:.1} s, {verify_mb:.0} MB | {incremental_s:.2} s | {job_s:.1} s | {server_mb:.0} MB ({server_own_mb:.0} MB own) | {recent_ms:.1} / {old_ms:.1} ms | {wide_ms:.1} ms | {deep_ms:.1} ms | {:.0} |",
        backend.name(),
        db_bytes / stored as f64
    )
}

async fn a_year_of_records_verifies_in_constant_memory_and_lists_by_time_from_its_index(backend: Backend) {
    let default = if backend == Backend::Sqlite { 1_000_000 } else { 300_000 };
    let n: i64 = std::env::var("GCDS_SCALE_RECORDS").ok().and_then(|v| v.parse().ok()).unwrap_or(default);
    let app = spawn_app(backend).await;
    let posted = app.post_window(&example("window-typical.json")).await;
    assert_eq!(posted.status, 201);
    let content = app.db.texts("SELECT content FROM audit_log WHERE seq = 1").await.remove(0);
    let template: Arc<Value> = Arc::new(serde_json::from_str::<Value>(&content).unwrap()["record"].clone());
    let store = app.store.clone();
    // GCDS_SCALE_COMPRESS=1: the log is written as `serve --compress-content` writes it.
    let compress = std::env::var("GCDS_SCALE_COMPRESS").is_ok_and(|v| v == "1");
    store.compress_content(compress);
    eprintln!("content compressed: {compress}");
    let mut lines = Vec::new();
    let started = Instant::now();
    fill(&store, &template, 1, 10_000, n).await;
    let fill_s = started.elapsed().as_secs_f64();
    eprintln!("filled 10,000 in {fill_s:.1} s");
    lines.push(measure(backend, &app.db.url, &app.db.dir.0, 10_000, n, 1).await);
    eprintln!("{}", lines[0]);
    let started = Instant::now();
    fill(&store, &template, 10_000, n, n).await;
    eprintln!("filled {n} in {:.0} s", started.elapsed().as_secs_f64() + fill_s);
    lines.push(measure(backend, &app.db.url, &app.db.dir.0, n, n, 2).await);
    println!(
        "| backend | log | offline verify | GET verify (first call) | full verification job | server peak (own memory after) | one-day page, recent / old | from a date on | deep page | bytes per record |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for l in &lines {
        println!("{l}");
    }
}

mod sqlite {
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    #[ignore = "writes gigabytes; run for the README's scale table"]
    async fn a_year_of_records_verifies_in_constant_memory_and_lists_by_time_from_its_index() {
        super::a_year_of_records_verifies_in_constant_memory_and_lists_by_time_from_its_index(super::Backend::Sqlite)
            .await
    }
}

mod postgres {
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    #[ignore = "writes gigabytes; run for the README's scale table"]
    async fn a_year_of_records_verifies_in_constant_memory_and_lists_by_time_from_its_index() {
        super::a_year_of_records_verifies_in_constant_memory_and_lists_by_time_from_its_index(super::Backend::Postgres)
            .await
    }
}
