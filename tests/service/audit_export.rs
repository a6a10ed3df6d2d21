//! `audit export`, `audit verify --file` and `audit checkpoint`, through the binary: an untouched
//! export verifies offline; an edit, a deletion and a reordering of the export are each found at
//! their sequence number; a tampered database exports a file that fails at the tampered record;
//! a log that lost its newest records passes a chain check but not `--expect-head`.

use std::path::Path;
use std::process::Command;

use crate::common::app::{example, spawn_app};
use crate::common::db::Backend;

fn audit(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_glycemic-cds")).arg("audit").args(args).output().unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    (out.status.success(), text)
}

fn lines(path: &Path) -> Vec<String> {
    std::fs::read_to_string(path).unwrap().lines().map(str::to_string).collect()
}

fn write_lines(path: &Path, lines: &[String]) {
    std::fs::write(path, lines.join("\n") + "\n").unwrap();
}

async fn seeded(backend: Backend) -> (crate::common::app::TestApp, String, crate::common::app::TempDir) {
    let app = spawn_app(backend).await;
    for _ in 0..5 {
        assert_eq!(app.post_window(&example("window-typical.json")).await.status, 201);
    }
    let url = app.db.url.clone();
    (app, url, crate::common::app::temp_dir("export"))
}

async fn an_untouched_export_verifies_and_each_kind_of_tampering_is_found_at_its_sequence(backend: Backend) {
    let (_app, url, dir) = seeded(backend).await;
    let file = dir.0.join("log.jsonl");
    let f = file.to_str().unwrap();
    let (ok, text) = audit(&["export", "--out", f, "--database", &url]);
    assert!(ok, "{text}");
    assert!(text.contains("5 records written"), "{text}");
    let (ok, text) = audit(&["verify", "--file", f]);
    assert!(ok && text.starts_with("ok: 5 records"), "{text}");
    let original = lines(&file);
    // An existing file is never overwritten by mistake: --force says so; --input and --output
    // are the spellings of every command.
    let (ok, text) = audit(&["export", "--output", f, "--database", &url]);
    assert!(!ok && text.contains("--force"), "{text}");
    assert_eq!(lines(&file), original, "the refused export left the file as it was");
    let (ok, text) = audit(&["export", "--output", f, "--force", "--database", &url]);
    assert!(ok, "{text}");
    let (ok, text) = audit(&["verify", "--input", f]);
    assert!(ok && text.starts_with("ok: 5 records"), "{text}");

    let cases: Vec<(&str, Vec<String>, i64)> = vec![
        (
            "edit",
            {
                let mut l = original.clone();
                l[2] = l[2].replacen("rate_u_per_h", "rate_u_per_hour", 1);
                l
            },
            3,
        ),
        (
            "deletion",
            {
                let mut l = original.clone();
                l.remove(1);
                l
            },
            2,
        ),
        (
            "reordering",
            {
                let mut l = original.clone();
                l.swap(3, 4);
                l
            },
            4,
        ),
    ];
    for (what, changed, at) in cases {
        let bad = dir.0.join(format!("{what}.jsonl"));
        write_lines(&bad, &changed);
        let (ok, text) = audit(&["verify", "--file", bad.to_str().unwrap()]);
        assert!(!ok, "{what}: {text}");
        assert!(text.starts_with(&format!("broken at sequence {at}:")), "{what}: {text}");
    }
    // A line that is not an export line is named.
    let junk = dir.0.join("junk.jsonl");
    write_lines(&junk, &[original[0].clone(), "{\"sequence\": 2}".into()]);
    let (ok, text) = audit(&["verify", "--file", junk.to_str().unwrap()]);
    assert!(!ok && text.contains("line 2"), "{text}");
}

async fn a_tampered_database_exports_a_file_that_fails_at_the_tampered_record(backend: Backend) {
    let (app, url, dir) = seeded(backend).await;
    app.db.edit_record(4).await;
    let file = dir.0.join("log.jsonl");
    assert!(audit(&["export", "--out", file.to_str().unwrap(), "--database", &url]).0);
    let (ok, text) = audit(&["verify", "--file", file.to_str().unwrap()]);
    assert!(!ok && text.starts_with("broken at sequence 4:") && text.contains("edited"), "{text}");
    let (ok, text) = audit(&["verify", "--database", &url]);
    assert!(!ok && text.starts_with("broken at sequence 4:"), "online too: {text}");
}

async fn a_lost_tail_passes_the_chain_but_not_the_checkpoint(backend: Backend) {
    let (_app, url, dir) = seeded(backend).await;
    let (ok, head) = audit(&["checkpoint", "--database", &url]);
    assert!(ok, "{head}");
    let head = head.trim().to_string();
    assert!(head.starts_with("5:sha256:"), "{head}");
    let file = dir.0.join("log.jsonl");
    assert!(audit(&["export", "--out", file.to_str().unwrap(), "--database", &url]).0);
    let mut cut = lines(&file);
    cut.truncate(3);
    let short = dir.0.join("short.jsonl");
    write_lines(&short, &cut);
    assert!(audit(&["verify", "--file", short.to_str().unwrap()]).0, "a chain check alone passes a cut log");
    let (ok, text) = audit(&["verify", "--file", short.to_str().unwrap(), "--expect-head", &head]);
    assert!(!ok && text.contains("tail was lost"), "{text}");
    let (ok, text) = audit(&["verify", "--file", file.to_str().unwrap(), "--expect-head", &head]);
    assert!(ok, "the whole export holds the checkpoint: {text}");
    let (ok, text) = audit(&["verify", "--database", &url, "--expect-head", &head]);
    assert!(ok, "{text}");
    let (ok, text) = audit(&["verify", "--database", &url, "--expect-head", "5:sha256:nothex"]);
    assert!(!ok && text.contains("not a sha256"), "{text}");
}

on_both_backends! {
    an_untouched_export_verifies_and_each_kind_of_tampering_is_found_at_its_sequence,
    a_tampered_database_exports_a_file_that_fails_at_the_tampered_record,
    a_lost_tail_passes_the_chain_but_not_the_checkpoint,
}
