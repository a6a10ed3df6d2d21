//! `glycemic-cds audit`: export the log for auditors who verify offline, verify an export (or
//! the database) without the server, and print a checkpoint of the head.
//!
//! An export is JSON Lines, one record a line in sequence order:
//! `{"sequence": n, "record_id": "...", "prev_hash": "sha256:...", "hash": "sha256:...",
//! "content": "<the canonical content, exactly the bytes hashed>"}`. Verification recomputes
//! the chain with [`crate::chain::Verifier`], the same code as `GET /v1/audit/verify`,
//! so an edit, a deletion or a reordering is found at its sequence number. A chain check alone
//! cannot see that the newest records were cut off, so auditors keep checkpoints (`audit
//! checkpoint`, `SEQ:HASH`) and pass one as `--expect-head`.

use std::io::{BufRead, Write};
use std::path::Path;

use anyhow::Context;
use serde::{Deserialize, Serialize};

use crate::chain::{Break, ChainRow, Verifier};
use crate::service::Admin;

/// One line of an export.
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Line {
    sequence: i64,
    record_id: String,
    prev_hash: String,
    hash: String,
    content: String,
}

/// What a verification found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Outcome {
    /// Records that hold (all of them, or those before the break).
    pub records: i64,
    /// The hash of the last record that holds.
    pub head: String,
    /// The first break, if any.
    pub broken: Option<Break>,
}

impl Outcome {
    /// One line for the terminal.
    pub fn text(&self) -> String {
        match &self.broken {
            None => format!("ok: {} records, head {}:{}", self.records, self.records, self.head),
            Some(b) => {
                format!("broken at sequence {}: {} ({} records before it hold)", b.sequence, b.reason, self.records)
            }
        }
    }
}

/// A checkpoint `SEQ:HASH`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Checkpoint {
    /// Sequence number.
    pub sequence: i64,
    /// Its hash.
    pub hash: String,
}

impl std::str::FromStr for Checkpoint {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let (seq, hash) =
            s.split_once(':').ok_or("a checkpoint reads SEQ:sha256:HEX, as `audit checkpoint` prints it")?;
        let sequence = seq.parse::<i64>().map_err(|_| format!("{seq:?} is not a sequence number"))?;
        if !hash.starts_with("sha256:") || hash.len() != 71 {
            return Err(format!("{hash:?} is not a sha256:... hash"));
        }
        Ok(Checkpoint { sequence, hash: hash.to_string() })
    }
}

pub(super) async fn open(database: &str) -> anyhow::Result<Admin> {
    Admin::open(database).await.context("opening the audit database")
}

/// Writes every record to `out`; returns how many.
pub async fn export(database: &str, out: &Path) -> anyhow::Result<i64> {
    let admin = open(database).await?;
    let file = std::fs::File::create(out).with_context(|| format!("creating {}", out.display()))?;
    let mut w = std::io::BufWriter::new(file);
    let mut n = 0;
    let written = admin.each_row(|r| -> anyhow::Result<()> {
        let line =
            Line { sequence: r.seq, record_id: r.record_id, prev_hash: r.prev_hash, hash: r.hash, content: r.content };
        serde_json::to_writer(&mut w, &line)?;
        w.write_all(b"\n")?;
        n += 1;
        Ok(())
    });
    let written = written.await;
    admin.close().await;
    written?;
    w.flush()?;
    w.get_ref().sync_all().with_context(|| format!("writing {}", out.display()))?;
    Ok(n)
}

/// Verifies rows in order, then the checkpoint.
fn check_rows(
    rows: impl Iterator<Item = anyhow::Result<ChainRow>>,
    expect: Option<&Checkpoint>,
) -> anyhow::Result<Outcome> {
    let mut v = Verifier::default();
    let mut seen_at_checkpoint = None;
    for row in rows {
        let row = row?;
        if let Err(b) = v.check(&row) {
            let (records, head) = v.head();
            return Ok(Outcome { records, head, broken: Some(b) });
        }
        if expect.is_some_and(|c| c.sequence == row.seq) {
            seen_at_checkpoint = Some(row.hash.clone());
        }
    }
    let (records, head) = v.head();
    let broken = expect.and_then(|c| match &seen_at_checkpoint {
        Some(h) if *h == c.hash => None,
        Some(_) => Some(Break {
            sequence: c.sequence,
            reason: "the record at the checkpoint has another hash than the checkpoint's".into(),
        }),
        None => Some(Break {
            sequence: records + 1,
            reason: format!(
                "the log ends at sequence {records}, before the checkpoint at {}: its tail was lost",
                c.sequence
            ),
        }),
    });
    Ok(Outcome { records, head, broken })
}

/// Verifies an export file without the server.
pub fn verify_file(path: &Path, expect: Option<&Checkpoint>) -> anyhow::Result<Outcome> {
    let file = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let rows = std::io::BufReader::new(file).lines().enumerate().map(|(k, line)| {
        let line = line.with_context(|| format!("reading line {}", k + 1))?;
        let l: Line = serde_json::from_str(&line).with_context(|| {
            format!("line {} is not an export line (sequence, record_id, prev_hash, hash, content)", k + 1)
        })?;
        Ok(ChainRow {
            seq: l.sequence,
            // An export line carries the record and its links, no copied columns.
            kind: None,
            outcome: None,
            record_id: l.record_id,
            content: l.content,
            prev_hash: l.prev_hash,
            hash: l.hash,
        })
    });
    check_rows(rows, expect)
}

/// Verifies the database's chain, and a checkpoint when given.
pub async fn verify_database(database: &str, expect: Option<&Checkpoint>) -> anyhow::Result<Outcome> {
    let admin = open(database).await?;
    let mut all = Vec::new();
    let read = admin.each_row(|r| -> anyhow::Result<()> {
        all.push(r);
        Ok(())
    });
    let read = read.await;
    admin.close().await;
    read?;
    check_rows(all.into_iter().map(Ok), expect)
}

/// The head as `SEQ:HASH`, to keep elsewhere.
pub async fn checkpoint(database: &str) -> anyhow::Result<String> {
    let outcome = verify_database(database, None).await?;
    anyhow::ensure!(outcome.broken.is_none(), "the chain does not verify: {}", outcome.text());
    Ok(format!("{}:{}", outcome.records, outcome.head))
}
