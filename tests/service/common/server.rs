//! The release of the real binary as a child process: start it on a free port, read its
//! first-start keys, talk to it over loopback.

use std::collections::HashMap;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};

pub struct Server {
    pub child: Child,
    pub base: String,
    /// Keys printed on first start (empty on a restart).
    pub keys: HashMap<String, String>,
    pub stderr_path: std::path::PathBuf,
}

/// Starts `glycemic-cds serve` on 127.0.0.1 with a free port and the database in `dir`.
pub fn start(dir: &Path, run: usize) -> Server {
    start_with(dir, run, &[])
}

/// [`start`] with more arguments for `serve`.
pub fn start_with(dir: &Path, run: usize, args: &[&str]) -> Server {
    start_on(&format!("sqlite://{}", dir.join("audit.db").display()), dir, run, args)
}

/// [`start_with`] on any database URL (its log still goes to `dir`).
pub fn start_on(database: &str, dir: &Path, run: usize, args: &[&str]) -> Server {
    let stderr_path = dir.join(format!("stderr-{run}.log"));
    let mut child = Command::new(env!("CARGO_BIN_EXE_glycemic-cds"))
        .args(["serve", "--bind", "127.0.0.1:0", "--database", database])
        .args(args)
        .env("GLYCEMIC_CDS_LOG", "debug")
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(&stderr_path).unwrap())
        .spawn()
        .unwrap();
    let mut keys = HashMap::new();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let base = loop {
        let line = lines.next().expect("the server printed its address").unwrap();
        if let Some(addr) = line.strip_prefix("listening on ") {
            break addr.trim().to_string();
        }
        if let Some((role, key)) = line.split_once(" key: ") {
            keys.insert(role.to_string(), key.trim().to_string());
        }
    };
    // Keep draining stdout so the child never blocks on a full pipe.
    std::thread::spawn(move || for _ in lines {});
    Server { child, base, keys, stderr_path }
}

/// Starts the service on a test database (`db.rs`). SQLite prints its first-start keys; on
/// PostgreSQL, which makes none, the harness makes one key per role with `keys create` before
/// the first start, as an operator would, and hands them over in the same map.
pub fn start_db(db: &super::db::TestDb, run: usize, args: &[&str]) -> Server {
    let mut made = HashMap::new();
    if db.backend == super::db::Backend::Postgres && !db.keys_made.swap(true, std::sync::atomic::Ordering::SeqCst) {
        for role in ["integration", "clinician", "auditor"] {
            let out = Command::new(env!("CARGO_BIN_EXE_glycemic-cds"))
                .args(["keys", "create", "--role", role, "--database", &db.url])
                .output()
                .unwrap();
            assert!(out.status.success(), "keys create: {}", String::from_utf8_lossy(&out.stderr));
            let printed = String::from_utf8(out.stdout).unwrap();
            made.insert(role.to_string(), printed.lines().nth(1).unwrap().trim().to_string());
        }
    }
    let mut server = start_on(&db.url, &db.dir.0, run, args);
    server.keys.extend(made);
    server
}

impl Server {
    /// `GET /v1/audit/verify` with an auditor's key, as JSON.
    pub async fn verify(&self, auditor: &str) -> serde_json::Value {
        let r = reqwest::Client::new()
            .get(format!("{}/v1/audit/verify", self.base))
            .bearer_auth(auditor)
            .send()
            .await
            .unwrap();
        r.json().await.unwrap()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
