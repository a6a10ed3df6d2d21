//! The audit log's hash chain: pure functions, no database.
//!
//! `hash_n = "sha256:" + hex(SHA-256(hash_{n-1} + "\n" + content_n))`, starting from
//! [`GENESIS`]. Each record's canonical content is `{"sequence":n,"record":...}` with the record
//! serialised once, so the bytes hashed are the bytes stored.

use sha2::{Digest, Sha256};

use crate::digest::hex;

/// The `prev_hash` of the first record.
pub const GENESIS: &str = "sha256:0000000000000000000000000000000000000000000000000000000000000000";

/// The hash of a record with `content` following a record whose hash is `prev_hash`.
pub fn link(prev_hash: &str, content: &str) -> String {
    let mut h = Sha256::new();
    h.update(prev_hash.as_bytes());
    h.update(b"\n");
    h.update(content.as_bytes());
    format!("sha256:{}", hex(&h.finalize()))
}

/// The canonical content of record `sequence` whose serialised body is `record_json`.
pub fn content(sequence: i64, record_json: &str) -> String {
    format!("{{\"sequence\":{sequence},\"record\":{record_json}}}")
}

/// One stored row, as `verify` reads it.
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct ChainRow {
    /// Stored sequence number.
    pub seq: i64,
    /// Stored kind (`recommendation` or `feedback`); `None` where no column copies the record
    /// (an export line), and then neither kind nor outcome is checked against the content.
    pub kind: Option<String>,
    /// Stored record id.
    pub record_id: String,
    /// Stored copy of a feedback's outcome (`None` for a recommendation).
    pub outcome: Option<String>,
    /// Stored content.
    pub content: String,
    /// Stored previous hash.
    pub prev_hash: String,
    /// Stored hash.
    pub hash: String,
}

/// Where and why a chain breaks.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Break {
    /// The first sequence number at which the chain does not hold.
    pub sequence: i64,
    /// What is wrong there.
    pub reason: String,
}

/// Checks rows one at a time, in stored order, so a long log needs no memory.
///
/// Detects an edited record (its hash no longer matches its content), a deleted or inserted
/// one (a gap in the sequence, or a `prev_hash` that is not the hash before it), reordering,
/// and content whose sequence or id disagrees with its row.
#[derive(Debug, Clone)]
pub struct Verifier {
    expected_prev: String,
    expected_seq: i64,
}

impl Default for Verifier {
    fn default() -> Self {
        Self { expected_prev: GENESIS.to_string(), expected_seq: 1 }
    }
}

impl Verifier {
    /// Checks the next row.
    pub fn check(&mut self, row: &ChainRow) -> Result<(), Break> {
        let fail = |reason: String| Err(Break { sequence: self.expected_seq, reason });
        if row.seq != self.expected_seq {
            return fail(format!(
                "sequence {} found where {} was expected (a record is missing)",
                row.seq, self.expected_seq
            ));
        }
        if row.prev_hash != self.expected_prev {
            return fail("prev_hash is not the hash of the record before".into());
        }
        if link(&row.prev_hash, &row.content) != row.hash {
            return fail("hash does not match the content (the record was edited)".into());
        }
        let parsed: Result<serde_json::Value, _> = serde_json::from_str(&row.content);
        let Ok(v) = parsed else {
            return fail("the content is not JSON".into());
        };
        let record = &v["record"];
        if v["sequence"].as_i64() != Some(row.seq) || record["id"].as_str() != Some(row.record_id.as_str()) {
            return fail("the row's sequence or id disagrees with its content".into());
        }
        if let Some(kind) = &row.kind {
            if record["kind"].as_str() != Some(kind.as_str()) {
                return fail("the row's kind disagrees with its content".into());
            }
            // The outcome column is what the auditor's filters and counts read.
            let outcome = if kind == "feedback" { record["outcome"].as_str() } else { None };
            if row.outcome.as_deref() != outcome {
                return fail("the row's outcome disagrees with its content".into());
            }
        }
        self.expected_prev = row.hash.clone();
        self.expected_seq += 1;
        Ok(())
    }

    /// Records checked so far and the head hash.
    pub fn head(&self) -> (i64, String) {
        (self.expected_seq - 1, self.expected_prev.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A whole chain through one [`Verifier`]: `(records, head hash)` or the first break.
    fn verify<'a>(rows: impl IntoIterator<Item = &'a ChainRow>) -> Result<(i64, String), Break> {
        let mut v = Verifier::default();
        for row in rows {
            v.check(row)?;
        }
        Ok(v.head())
    }

    /// `n` records: recommendations at odd sequence numbers, feedback at even ones.
    fn chain(n: i64) -> Vec<ChainRow> {
        let mut prev = GENESIS.to_string();
        (1..=n)
            .map(|seq| {
                let id = format!("id-{seq}");
                let (kind, outcome) =
                    if seq % 2 == 0 { ("feedback", Some("accepted")) } else { ("recommendation", None) };
                let outcome_field = outcome.map(|o| format!(",\"outcome\":\"{o}\"")).unwrap_or_default();
                let body = format!("{{\"id\":\"{id}\",\"kind\":\"{kind}\"{outcome_field},\"x\":{seq}}}");
                let content = content(seq, &body);
                let hash = link(&prev, &content);
                let row = ChainRow {
                    seq,
                    kind: Some(kind.into()),
                    record_id: id,
                    outcome: outcome.map(str::to_string),
                    content,
                    prev_hash: prev.clone(),
                    hash: hash.clone(),
                };
                prev = hash;
                row
            })
            .collect()
    }

    #[test]
    fn a_copied_column_that_disagrees_with_the_content_is_a_break() {
        let mut relabelled = chain(4);
        relabelled[1].outcome = Some("overridden".into());
        let b = verify(&relabelled).unwrap_err();
        assert_eq!((b.sequence, b.reason.as_str()), (2, "the row's outcome disagrees with its content"));

        let mut kind = chain(4);
        kind[2].kind = Some("feedback".into());
        assert_eq!(verify(&kind).unwrap_err().sequence, 3);

        let mut outcome_on_a_recommendation = chain(4);
        outcome_on_a_recommendation[0].outcome = Some("accepted".into());
        assert_eq!(verify(&outcome_on_a_recommendation).unwrap_err().sequence, 1);
    }

    #[test]
    fn an_intact_chain_verifies_to_its_head() {
        let rows = chain(5);
        assert_eq!(verify(&rows), Ok((5, rows[4].hash.clone())));
        assert_eq!(verify(&[]), Ok((0, GENESIS.to_string())));
    }

    #[test]
    fn an_edit_a_deletion_and_a_swap_are_each_found_at_the_first_broken_record() {
        let mut edited = chain(5);
        edited[2].content = edited[2].content.replace("\"x\":3", "\"x\":4");
        assert_eq!(verify(&edited).unwrap_err().sequence, 3);

        let mut deleted = chain(5);
        deleted.remove(1);
        assert_eq!(verify(&deleted).unwrap_err().sequence, 2);

        let mut swapped = chain(5);
        swapped.swap(3, 4);
        assert_eq!(verify(&swapped).unwrap_err().sequence, 4);

        // Re-hashing an edited record does not help: the next record's prev_hash breaks.
        let mut rehashed = chain(5);
        rehashed[1].content = rehashed[1].content.replace("\"x\":2", "\"x\":9");
        rehashed[1].hash = link(&rehashed[1].prev_hash, &rehashed[1].content);
        assert_eq!(verify(&rehashed).unwrap_err().sequence, 3);
    }
}
