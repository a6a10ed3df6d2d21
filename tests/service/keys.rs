//! `glycemic-cds keys`: a key created beside a running service works at once; listing shows ids,
//! roles, labels and lifetimes, never keys; a revoked key is refused within a second, an
//! expired one at once, each with its reason.

use std::process::Command;

use crate::common::app::temp_dir;
use crate::common::server;

fn keys(args: &[&str], db: &str) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_glycemic-cds"))
        .arg("keys")
        .args(args)
        .args(["--database", db])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_key_created_beside_a_running_service_works_and_is_listed_without_its_secret() {
    let dir = temp_dir("keys");
    let srv = server::start(&dir.0, 1);
    let db = format!("sqlite://{}", dir.0.join("audit.db").display());
    let printed = keys(&["create", "--role", "auditor"], &db);
    let key = printed.lines().nth(1).unwrap().trim().to_string();
    assert!(key.starts_with("gcds_"), "{printed}");
    let client = reqwest::Client::new();
    let r = client.get(format!("{}/v1/audit/verify", srv.base)).bearer_auth(&key).send().await.unwrap();
    assert_eq!(r.status(), reqwest::StatusCode::OK, "the new key works without a restart");
    let r = client.get(format!("{}/v1/recommendations", srv.base)).bearer_auth(&key).send().await.unwrap();
    assert_eq!(r.status(), reqwest::StatusCode::OK);
    let r = client
        .post(format!("{}/v1/recommendations", srv.base))
        .bearer_auth(&key)
        .json(&serde_json::json!({}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), reqwest::StatusCode::FORBIDDEN, "an auditor key may not post");
    let listed = keys(&["list"], &db);
    assert_eq!(listed.lines().next(), Some("id\trole\tuser\tcreated\texpires\trevoked"), "{listed}");
    assert_eq!(listed.lines().count(), 5, "a header, three bootstrap keys and the new one: {listed}");
    assert_eq!(listed.lines().filter(|l| l.split('\t').nth(1) == Some("auditor")).count(), 2);
    assert!(!listed.contains(&key) && !listed.contains(&srv.keys["integration"]), "no key is listed");
    let secret = &key[22..];
    for file in ["audit.db", "audit.db-wal"] {
        if let Ok(bytes) = std::fs::read(dir.0.join(file)) {
            assert!(!String::from_utf8_lossy(&bytes).contains(secret), "the key is stored in clear in {file}");
        }
    }
}

fn keys_status(args: &[&str], db: &str) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_glycemic-cds"))
        .arg("keys")
        .args(args)
        .args(["--database", db])
        .output()
        .unwrap();
    (out.status.success(), format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_revoked_key_is_refused_within_a_second_and_an_expired_one_at_once() {
    let dir = temp_dir("keys-revoke");
    let srv = server::start(&dir.0, 1);
    let db = format!("sqlite://{}", dir.0.join("audit.db").display());
    let printed = keys(&["create", "--role", "auditor", "--user", "A. Auditor", "--expires-in", "90d"], &db);
    let (id, key) =
        (printed.split_whitespace().nth(2).unwrap().to_string(), printed.lines().nth(1).unwrap().trim().to_string());
    let client = reqwest::Client::new();
    let verify = || client.get(format!("{}/v1/audit/verify", srv.base)).bearer_auth(&key).send();
    assert_eq!(verify().await.unwrap().status(), reqwest::StatusCode::OK);
    let line = keys(&["list"], &db).lines().find(|l| l.starts_with(&id)).unwrap().to_string();
    let cols: Vec<&str> = line.split('\t').collect();
    assert_eq!((cols[1], cols[2], cols[5]), ("auditor", "A. Auditor", "-"), "{line}");
    assert!(cols[4] > cols[3], "it expires after it was made: {line}");

    assert!(keys(&["revoke", &id], &db).contains("revoked"));
    let (ok, text) = keys_status(&["revoke", &id], &db);
    assert!(!ok && text.contains("already revoked"), "{text}");
    let (ok, text) = keys_status(&["revoke", "0123456789abcdef"], &db);
    assert!(!ok && text.contains("no key has the id"), "{text}");
    tokio::time::sleep(std::time::Duration::from_millis(1100)).await;
    let r = verify().await.unwrap();
    assert_eq!(r.status(), reqwest::StatusCode::UNAUTHORIZED);
    let body: serde_json::Value = r.json().await.unwrap();
    assert_eq!(body["code"], "key_revoked", "{body}");
    assert!(keys(&["list"], &db).lines().find(|l| l.starts_with(&id)).unwrap().split('\t').nth(5) != Some("-"));

    // A key whose expiry has passed (moved back in the database, as if 90 days had gone by).
    let printed = keys(&["create", "--role", "clinician", "--expires-in", "1m"], &db);
    let (id2, key2) =
        (printed.split_whitespace().nth(2).unwrap().to_string(), printed.lines().nth(1).unwrap().trim().to_string());
    let mut conn = <sqlx::SqliteConnection as sqlx::Connection>::connect(&db).await.unwrap();
    sqlx::query("UPDATE api_keys SET expires_at = '2026-01-01T00:00:00Z' WHERE id = ?1")
        .bind(&id2)
        .execute(&mut conn)
        .await
        .unwrap();
    let r = client.get(format!("{}/v1/recommendations", srv.base)).bearer_auth(&key2).send().await.unwrap();
    assert_eq!(r.status(), reqwest::StatusCode::UNAUTHORIZED);
    let body: serde_json::Value = r.json().await.unwrap();
    assert_eq!(body["code"], "key_expired", "{body}");
    // A wrong secret under a revoked key's id says nothing of the key's state.
    let forged = format!("gcds_{id}_{}", "0".repeat(48));
    let r = client.get(format!("{}/v1/audit/verify", srv.base)).bearer_auth(&forged).send().await.unwrap();
    let body: serde_json::Value = r.json().await.unwrap();
    assert_eq!(body["code"], "unknown_key", "{body}");
    let (ok, text) = keys_status(&["create", "--role", "auditor", "--expires-in", "soon"], &db);
    assert!(!ok && text.contains("not a lifetime"), "{text}");
}
