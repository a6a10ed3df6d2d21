//! An acknowledged recommendation is never lost: a burst of concurrent posts, SIGKILL in the
//! middle of it, a restart on the same database, and every 201 must be there, with the chain
//! intact. The logs of both runs must hold no patient id, BG value or key. Each test on SQLite
//! and on PostgreSQL.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use crate::common::app::example;
use crate::common::db::{Backend, TestDb};
use crate::common::server;
use serde_json::{Value, json};
use tokio::sync::Mutex;

async fn every_acknowledged_recommendation_survives_sigkill_mid_burst(backend: Backend) {
    let db = TestDb::new(backend, "durability").await;
    let mut first = server::start_db(&db, 1, &[]);
    let integration = first.keys["integration"].clone();
    let auditor = first.keys["auditor"].clone();
    let client = reqwest::Client::new();
    let url = format!("{}/v1/recommendations", first.base);

    let acknowledged = Arc::new(Mutex::new(Vec::<String>::new()));
    let count = Arc::new(AtomicUsize::new(0));
    let mut tasks = Vec::new();
    for worker in 0..16 {
        let (client, url, key) = (client.clone(), url.clone(), integration.clone());
        let (acknowledged, count) = (acknowledged.clone(), count.clone());
        tasks.push(tokio::spawn(async move {
            for n in 0..1000 {
                let mut w = example("window-typical.json");
                w["patient_id"] = json!(format!("durable-{worker}-{n}"));
                // A distinctive BG value, to look for in the logs.
                let last = w["glucose"].as_array().unwrap().len() - 1;
                w["glucose"][last]["value"] = json!(187.37);
                let sent = client.post(&url).bearer_auth(&key).json(&w).send().await;
                let Ok(resp) = sent else { return };
                if resp.status() != reqwest::StatusCode::CREATED {
                    return;
                }
                let Ok(body) = resp.json::<Value>().await else { return };
                acknowledged.lock().await.push(body["id"].as_str().unwrap().to_string());
                count.fetch_add(1, Ordering::SeqCst);
            }
        }));
    }
    while count.load(Ordering::SeqCst) < 300 {
        tokio::time::sleep(std::time::Duration::from_millis(2)).await;
    }
    // SIGKILL: no chance to flush or shut down.
    first.child.kill().unwrap();
    first.child.wait().unwrap();
    for t in tasks {
        t.await.unwrap();
    }
    let acknowledged = acknowledged.lock().await.clone();
    assert!(acknowledged.len() >= 300);

    let second = server::start_db(&db, 2, &[]);
    assert!(second.keys.is_empty(), "a restart creates no new keys");
    if db.backend == Backend::Sqlite {
        assert_eq!(first.keys.len(), 3, "the first start printed one key per role");
    }
    let clinician = first.keys["clinician"].clone();
    for id in &acknowledged {
        let r = client
            .get(format!("{}/v1/recommendations/{id}", second.base))
            .bearer_auth(&clinician)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), reqwest::StatusCode::OK, "acknowledged recommendation {id} was lost");
    }
    let v = second.verify(&auditor).await;
    assert_eq!(v["ok"], true, "{v}");
    assert!(v["records"].as_i64().unwrap() >= acknowledged.len() as i64);

    drop(second);
    for run in [1, 2] {
        let logs = std::fs::read_to_string(db.dir.0.join(format!("stderr-{run}.log"))).unwrap();
        assert!(logs.contains("\"request\""), "run {run} logged its requests");
        assert!(!logs.contains("durable-"), "patient id in the logs of run {run}");
        assert!(!logs.contains("187.37"), "a BG value in the logs of run {run}");
        for key in first.keys.values() {
            assert!(!logs.contains(key.as_str()), "a key in the logs of run {run}");
        }
    }
}

async fn sigterm_finishes_in_flight_requests_and_exits_cleanly(backend: Backend) {
    let db = TestDb::new(backend, "shutdown").await;
    let mut srv = server::start_db(&db, 1, &[]);
    let key = srv.keys["integration"].clone();
    let clinician = srv.keys["clinician"].clone();
    let client = reqwest::Client::new();
    let url = format!("{}/v1/recommendations", srv.base);
    let acked = Arc::new(AtomicUsize::new(0));
    let mut tasks = Vec::new();
    for worker in 0..8 {
        let (client, url, key, acked) = (client.clone(), url.clone(), key.clone(), acked.clone());
        tasks.push(tokio::spawn(async move {
            let mut ids = Vec::new();
            for n in 0..400 {
                let mut w = example("window-dense.json");
                w["patient_id"] = json!(format!("term-{worker}-{n}"));
                match client.post(&url).bearer_auth(&key).json(&w).send().await {
                    Ok(r) => {
                        assert!(!r.status().is_server_error(), "a 5xx during shutdown: {}", r.status());
                        if r.status() == reqwest::StatusCode::CREATED {
                            ids.push(r.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string());
                            acked.fetch_add(1, Ordering::SeqCst);
                        }
                    }
                    Err(_) => break,
                }
            }
            ids
        }));
    }
    // Signal once the burst is well under way.
    while acked.load(Ordering::SeqCst) < 16 {
        tokio::time::sleep(std::time::Duration::from_millis(5)).await;
    }
    let pid = srv.child.id().to_string();
    assert!(std::process::Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    let exit = tokio::task::spawn_blocking(move || {
        let status = srv.child.wait().unwrap();
        (status, srv)
    })
    .await
    .unwrap();
    assert!(exit.0.success(), "exit status {:?}", exit.0);
    let mut acknowledged = Vec::new();
    for t in tasks {
        acknowledged.extend(t.await.unwrap());
    }
    assert!(!acknowledged.is_empty());
    let again = server::start_db(&db, 2, &[]);
    for id in &acknowledged {
        let r =
            client.get(format!("{}/v1/recommendations/{id}", again.base)).bearer_auth(&clinician).send().await.unwrap();
        assert_eq!(r.status(), reqwest::StatusCode::OK, "{id} lost in a graceful shutdown");
    }
}

on_both_backends! {
    every_acknowledged_recommendation_survives_sigkill_mid_burst: 4 threads,
    sigterm_finishes_in_flight_requests_and_exits_cleanly: 4 threads,
}
