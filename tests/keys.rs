//! `glycemic-cds keys`: a key created beside a running service works at once, and listing shows
//! ids and roles, never keys.

mod common;

use std::process::Command;

use common::app::temp_dir;
use common::server;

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
    assert_eq!(listed.lines().count(), 4, "three bootstrap keys and the new one: {listed}");
    assert_eq!(listed.lines().filter(|l| l.ends_with("\tauditor")).count(), 2);
    assert!(!listed.contains(&key) && !listed.contains(&srv.keys["integration"]), "no key is listed");
    let secret = &key[22..];
    for file in ["audit.db", "audit.db-wal"] {
        if let Ok(bytes) = std::fs::read(dir.0.join(file)) {
            assert!(!String::from_utf8_lossy(&bytes).contains(secret), "the key is stored in clear in {file}");
        }
    }
}
