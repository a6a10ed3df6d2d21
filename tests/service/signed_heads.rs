//! Signed heads (`spec/audit-at-scale.md` A2) through the real binary, on both backends: a
//! service with a signing key appends signed heads to its checkpoint file; a log rewritten with
//! recomputed hashes, a log that lost its newest record, an empty export and a forged signature
//! all pass a chain check alone and are each caught against the signed heads, offline and
//! online, with the sequence named; the service then refuses to sign the broken log.

use std::path::{Path, PathBuf};
use std::process::Command;

use axum::http::StatusCode;

use crate::common::app::example;
use crate::common::db::{Backend, TestDb};
use crate::common::server::{self, Server};

fn glycemic(args: &[&str]) -> (Option<i32>, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_glycemic-cds")).args(args).output().unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    (out.status.code(), text)
}

/// The last signed head's sequence in a checkpoint file (0 when none yet).
fn last_signed(file: &Path) -> i64 {
    let text = std::fs::read_to_string(file).unwrap_or_default();
    text.lines()
        .last()
        .map_or(0, |l| serde_json::from_str::<serde_json::Value>(l).unwrap()["sequence"].as_i64().unwrap())
}

/// Posts the typical window `n` times, each acknowledged.
async fn post_windows(srv: &Server, n: usize) {
    let client = reqwest::Client::new();
    for _ in 0..n {
        let r = client
            .post(format!("{}/v1/recommendations", srv.base))
            .bearer_auth(&srv.keys["integration"])
            .json(&example("window-typical.json"))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::CREATED);
    }
}

struct Signed {
    db: TestDb,
    srv: Server,
    key: PathBuf,
    checkpoints: PathBuf,
}

impl Signed {
    fn public(&self) -> String {
        format!("{}.pub", self.key.display())
    }

    /// `audit verify` of the database, held to `checkpoints` when given.
    fn verify(&self, checkpoints: Option<&Path>) -> (Option<i32>, String) {
        let mut args = vec!["audit".to_string(), "verify".into(), "--database".into(), self.db.url.clone()];
        if let Some(file) = checkpoints {
            args.extend(["--checkpoints".into(), file.display().to_string(), "--public-key".into(), self.public()]);
        }
        glycemic(&args.iter().map(String::as_str).collect::<Vec<_>>())
    }

    async fn verify_online(&self) -> serde_json::Value {
        self.srv.verify(&self.srv.keys["auditor"]).await
    }
}

/// A service signing its head every second, five advices posted, and a signed head at 5.
async fn signed(backend: Backend, tag: &str) -> Signed {
    let db = TestDb::new(backend, tag).await;
    let key = db.dir.0.join("head.key");
    let (code, text) = glycemic(&["keys", "signing-key", "--output", key.to_str().unwrap()]);
    assert_eq!(code, Some(0), "{text}");
    assert!(text.contains("mode 0600") && !text.contains("PRIVATE"), "the key is never printed: {text}");
    let checkpoints = db.dir.0.join("checkpoints.jsonl");
    let args = [
        "--signing-key",
        key.to_str().unwrap(),
        "--checkpoints",
        checkpoints.to_str().unwrap(),
        "--sign-every-secs",
        "1",
    ];
    let srv = server::start_db(&db, 1, &args);
    post_windows(&srv, 5).await;
    let waited = std::time::Instant::now();
    while last_signed(&checkpoints) < 5 {
        assert!(waited.elapsed().as_secs() < 30, "no head at 5 signed in 30 s");
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
    let s = Signed { db, srv, key, checkpoints };
    let (code, text) = s.verify(Some(&s.checkpoints));
    assert_eq!(code, Some(0), "the intact log holds every signed head: {text}");
    assert_eq!(s.verify_online().await["ok"], true);
    s
}

async fn a_rewrite_with_recomputed_hashes_and_a_forged_signature_are_caught_at_the_signed_head(backend: Backend) {
    let s = signed(backend, "signed-rewrite").await;
    // A forged head: the last line's hash changed, its signature kept.
    let forged = s.db.dir.0.join("forged.jsonl");
    let text = std::fs::read_to_string(&s.checkpoints).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    let last = lines.last_mut().unwrap();
    let mut head: serde_json::Value = serde_json::from_str(last).unwrap();
    head["hash"] = serde_json::json!(format!("sha256:{}", "ab".repeat(32)));
    *last = head.to_string();
    std::fs::write(&forged, lines.join("\n") + "\n").unwrap();
    let (code, text) = s.verify(Some(&forged));
    assert_eq!(code, Some(1), "{text}");
    assert!(
        text.starts_with("broken at sequence 5: the signed head at sequence 5") && text.contains("does not verify"),
        "{text}"
    );

    // Record 2 edited and every later hash recomputed, behind the service's back.
    s.db.lift_append_only_guard("UPDATE").await;
    // (The service keeps the content compressed; the rewrite stores it as text, as someone
    // with the owner's rights and this project's source could.)
    let contents = s.db.contents().await;
    let stored = s.db.texts("SELECT content FROM audit_log WHERE seq = 2").await.remove(0);
    assert!(
        stored.is_empty() && contents[1].contains("(msg-lqg "),
        "served with the defaults, the content is compressed"
    );
    let hashes = s.db.texts("SELECT hash FROM audit_log ORDER BY seq").await;
    let mut prev = hashes[0].clone();
    for seq in 2..=5 {
        let mut content = contents[seq - 1].clone();
        if seq == 2 {
            assert!(content.contains("(msg-lqg "), "the record names its engine");
            content = content.replacen("(msg-lqg ", "(msg-lqg 0", 1);
        }
        let hash = glycemic_cds::chain::link(&prev, &content);
        let sql = format!(
            "UPDATE audit_log SET content = '{}', content_zstd = NULL, prev_hash = '{prev}', hash = '{hash}' WHERE seq = {seq}",
            content.replace('\'', "''")
        );
        assert_eq!(s.db.execute(&sql).await.unwrap(), 1);
        prev = hash;
    }
    let (code, text) = s.verify(None);
    assert_eq!(code, Some(0), "the chain alone holds after a rewrite: {text}");
    let (code, text) = s.verify(Some(&s.checkpoints));
    assert_eq!(code, Some(1), "{text}");
    let first = last_signed_at_or_after(&s.checkpoints, 2);
    assert!(text.starts_with(&format!("broken at sequence {first}:")) && text.contains("rewritten"), "{text}");
    let online = s.verify_online().await;
    assert_eq!(
        (online["ok"].as_bool(), online["first_broken_sequence"].as_i64()),
        (Some(false), Some(first)),
        "{online}"
    );
    // The service will not sign the rewritten log.
    tokio::time::sleep(std::time::Duration::from_millis(2500)).await;
    let log = std::fs::read_to_string(&s.srv.stderr_path).unwrap();
    assert!(log.contains("was not signed"), "the signer refuses a broken log");
    assert_eq!(last_signed(&s.checkpoints), 5, "nothing signed after the rewrite");
}

/// The sequence of the first signed head at or after `seq`.
fn last_signed_at_or_after(file: &Path, seq: i64) -> i64 {
    let text = std::fs::read_to_string(file).unwrap();
    let seqs =
        text.lines().map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["sequence"].as_i64().unwrap());
    seqs.filter(|s| *s >= seq).min().unwrap()
}

async fn a_truncation_after_a_signed_head_and_an_empty_export_are_caught(backend: Backend) {
    let s = signed(backend, "signed-truncation").await;
    let export = s.db.dir.0.join("log.jsonl");
    let (code, text) = glycemic(&["audit", "export", "--output", export.to_str().unwrap(), "--database", &s.db.url]);
    assert_eq!(code, Some(0), "{text}");
    let heads = ["--checkpoints", s.checkpoints.to_str().unwrap(), "--public-key", &s.public()].map(str::to_string);
    let verify_file = |file: &Path| {
        let mut args = vec!["audit".to_string(), "verify".into(), "--input".into(), file.display().to_string()];
        args.extend(heads.iter().cloned());
        glycemic(&args.iter().map(String::as_str).collect::<Vec<_>>())
    };
    assert_eq!(verify_file(&export).0, Some(0), "the export holds every signed head");
    let empty = s.db.dir.0.join("empty.jsonl");
    std::fs::write(&empty, "").unwrap();
    let (code, text) = verify_file(&empty);
    assert_eq!(code, Some(1), "{text}");
    assert!(text.starts_with("broken at sequence 1:") && text.contains("tail was lost"), "{text}");
    assert_eq!(
        glycemic(&["audit", "verify", "--input", empty.to_str().unwrap()]).0,
        Some(0),
        "an empty export alone passes"
    );

    // The newest record deleted behind the service's back.
    s.db.lift_append_only_guard("DELETE").await;
    assert_eq!(s.db.execute("DELETE FROM audit_log WHERE seq = 5").await.unwrap(), 1);
    let (code, text) = s.verify(None);
    assert!(code == Some(0) && text.starts_with("ok: 4 records"), "the chain alone holds after a truncation: {text}");
    let (code, text) = s.verify(Some(&s.checkpoints));
    assert_eq!(code, Some(1), "{text}");
    assert!(text.starts_with("broken at sequence 5:") && text.contains("at sequence 5: its tail was lost"), "{text}");
    let online = s.verify_online().await;
    assert_eq!((online["ok"].as_bool(), online["first_broken_sequence"].as_i64()), (Some(false), Some(5)), "{online}");
}

/// A clean stop signs the last head (the interval is an hour here), and `audit checkpoint
/// --sign-key` signs by hand a head that verifies.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_clean_stop_signs_the_last_head_and_a_head_signed_by_hand_verifies() {
    let db = TestDb::new(Backend::Sqlite, "signed-stop").await;
    let key = db.dir.0.join("head.key");
    assert_eq!(glycemic(&["keys", "signing-key", "--output", key.to_str().unwrap()]).0, Some(0));
    let checkpoints = db.dir.0.join("checkpoints.jsonl");
    let args = [
        "--signing-key",
        key.to_str().unwrap(),
        "--checkpoints",
        checkpoints.to_str().unwrap(),
        "--sign-every-secs",
        "3600",
    ];
    let mut srv = server::start_db(&db, 1, &args);
    post_windows(&srv, 3).await;
    assert_eq!(
        last_signed(&checkpoints),
        0,
        "nothing signed yet: the first head is signed at the first tick, before any record"
    );
    assert!(Command::new("kill").args(["-TERM", &srv.child.id().to_string()]).status().unwrap().success());
    assert!(srv.child.wait().unwrap().success());
    assert_eq!(last_signed(&checkpoints), 3, "the clean stop signed the head");
    use std::os::unix::fs::PermissionsExt;
    assert_eq!(std::fs::metadata(&checkpoints).unwrap().permissions().mode() & 0o777, 0o600);

    let cp = checkpoints.to_str().unwrap();
    let (code, text) = glycemic(&[
        "audit",
        "checkpoint",
        "--sign-key",
        key.to_str().unwrap(),
        "--checkpoints",
        cp,
        "--database",
        &db.url,
    ]);
    assert_eq!(code, Some(0), "{text}");
    let line: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
    assert_eq!(line["sequence"], 3);
    assert_eq!(std::fs::read_to_string(&checkpoints).unwrap().lines().count(), 2);
    let public = format!("{}.pub", key.display());
    let (code, text) =
        glycemic(&["audit", "verify", "--database", &db.url, "--checkpoints", cp, "--public-key", &public]);
    assert_eq!(code, Some(0), "{text}");
    // A readable key is refused, by hand as by serve.
    std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o640)).unwrap();
    let (code, text) = glycemic(&["audit", "checkpoint", "--sign-key", key.to_str().unwrap(), "--database", &db.url]);
    assert_eq!(code, Some(2), "{text}");
    assert!(text.contains("chmod 600"), "{text}");
}

on_both_backends! {
    a_rewrite_with_recomputed_hashes_and_a_forged_signature_are_caught_at_the_signed_head: 2 threads,
    a_truncation_after_a_signed_head_and_an_empty_export_are_caught: 2 threads,
}
