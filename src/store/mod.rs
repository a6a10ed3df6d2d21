//! The audit log: append-only, hash-chained, committed before the caller is answered.
//!
//! What the application layer ([`crate::service`]) needs of storage is five narrow ports:
//! [`AuditLog`], [`KeyStore`], [`SessionStore`], [`AccessLog`] and [`ReplayGuard`];
//! [`sql::SqlStore`] implements them all, with each statement written once for both backends: SQLite (`migrations/sqlite/`, the default,
//! embedded; [`sqlite`]) and PostgreSQL (`migrations/postgres/`, for replicas sharing one
//! database; [`postgres`]). [`open`] picks one from the database URL; the service never learns
//! which one it has.
//!
//! Every backend keeps the same promises:
//! - records are only ever appended; sequence numbers run 1, 2, 3, ... without gaps;
//! - each record's hash links it to the one before ([`chain`]), and only one writer assigns
//!   them, so the chain cannot fork;
//! - `append` answers only after the record is durable;
//! - an idempotency key and a [`Precondition`] are checked inside the transaction that writes
//!   the record, so two concurrent requests cannot both pass the check.

pub mod content;
pub mod postgres;
pub mod sql;
pub mod sqlite;

use std::future::Future;
use std::sync::Arc;

use crate::chain;
use crate::keys::StoredKey;

/// The store the service runs on: either backend, behind every port.
pub type Store = Arc<sql::SqlStore>;

pub use sql::WriterMetrics;

/// A storage failure (HTTP 503: the caller may retry; nothing was acknowledged).
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The database failed.
    #[error("database error: {0}")]
    Database(#[from] sqlx::Error),
    /// Migrations failed.
    #[error("migration error: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// The database could not be opened; the message names the path or URL.
    #[error("{0}")]
    Open(String),
    /// The URL names a backend this build does not have.
    #[error("unsupported database URL {url:?}: {reason}")]
    UnsupportedUrl {
        /// The URL as given.
        url: String,
        /// What is supported.
        reason: String,
    },
    /// The writer task has stopped (shutting down).
    #[error("the audit writer has stopped")]
    WriterGone,
    /// A batch failed after the record was queued; nothing in it was acknowledged.
    #[error("the audit batch failed: {0}")]
    BatchFailed(String),
    /// A stored record's content cannot be read (its compressed bytes are damaged).
    #[error("a stored record cannot be read: {0}")]
    Unreadable(String),
}

/// Record kinds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// A recommendation.
    Recommendation,
    /// Feedback on one.
    Feedback,
}

impl Kind {
    /// The name stored in the `kind` column.
    pub fn as_str(self) -> &'static str {
        match self {
            Kind::Recommendation => "recommendation",
            Kind::Feedback => "feedback",
        }
    }
}

pub use crate::wire::FeedbackOutcome;

/// A condition checked inside the transaction that appends a record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Precondition {
    /// The newest feedback on the record's recommendation has this record id (`None`: there is
    /// no feedback yet). Makes "a later feedback corrects the current one" race-free.
    LatestFeedback(Option<String>),
}

/// A record to append, serialised by the caller.
#[derive(Debug, Clone)]
pub struct NewRecord {
    /// `recommendation` or `feedback`.
    pub kind: Kind,
    /// UUID of this record.
    pub record_id: String,
    /// The recommendation (this one, or the one fed back on).
    pub recommendation_id: String,
    /// Recommendations: patient id, for queries.
    pub patient_id: Option<String>,
    /// Recommendations: protocol id.
    pub protocol: Option<String>,
    /// Recommendations: decision time, Unix ms.
    pub decision_time_ms: Option<i64>,
    /// Feedback: its outcome, for queries.
    pub outcome: Option<FeedbackOutcome>,
    /// RFC 3339, UTC.
    pub created_at: String,
    /// Caller's key id.
    pub key_id: String,
    /// Request id.
    pub request_id: String,
    /// Idempotency key, if sent.
    pub idempotency_key: Option<String>,
    /// SHA-256 of the request body.
    pub request_sha256: Option<String>,
    /// Checked before writing; on failure nothing is written.
    pub precondition: Option<Precondition>,
    /// The record's JSON (an object with an `"id"` field), as it will be hashed.
    pub record_json: String,
}

/// A stored record.
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct StoredRecord {
    /// Sequence number.
    pub seq: i64,
    /// `recommendation` or `feedback`.
    pub kind: String,
    /// Record id.
    pub record_id: String,
    /// Recommendation id.
    pub recommendation_id: String,
    /// RFC 3339.
    pub created_at: String,
    /// Canonical content (`{"sequence":n,"record":...}`).
    pub content: String,
    /// Chain hash.
    pub hash: String,
    /// SHA-256 of the request body.
    pub request_sha256: Option<String>,
}

/// What appending gave.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Appended {
    /// Stored and committed now.
    New {
        /// Its sequence number.
        sequence: i64,
        /// Its chain hash.
        hash: String,
    },
    /// A record with the same key id and idempotency key already exists; nothing was written.
    Existing(StoredRecord),
    /// The precondition did not hold; nothing was written. Carries what was found instead.
    PreconditionFailed {
        /// The newest feedback's record id found.
        latest_feedback: Option<String>,
    },
}

/// The result of `verify`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Verification {
    /// Records that hold (all of them when ok and complete; those before the break otherwise).
    pub records: i64,
    /// Head hash (ok) or the hash before the break.
    pub head: String,
    /// The first break, if any.
    pub broken: Option<chain::Break>,
    /// False when the verification stopped at its row budget before the log's end.
    pub complete: bool,
}

/// A verification as recorded in the log of verifications.
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct VerificationRow {
    /// When it finished, Unix ms.
    pub at_ms: i64,
    /// 1 when it started from the first record, 0 when from the last verified head.
    pub full_chain: i64,
    /// 1 when it held.
    pub ok: i64,
    /// The records that hold.
    pub records: i64,
    /// The hash of the last record that holds.
    pub head: String,
    /// The first broken sequence number, when it did not hold.
    pub broken: Option<i64>,
}

/// Filters of the recommendation list, newest first.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ListFilter {
    /// Exact patient id.
    pub patient_id: Option<String>,
    /// Decision time at or after (Unix ms).
    pub from_ms: Option<i64>,
    /// Decision time strictly before (Unix ms).
    pub to_ms: Option<i64>,
    /// Protocol id.
    pub protocol: Option<String>,
    /// Only records with a smaller sequence number (the cursor).
    pub before_seq: Option<i64>,
    /// The current feedback's outcome.
    pub outcome: Option<OutcomeFilter>,
    /// Most rows returned.
    pub limit: i64,
}

/// The state of a recommendation's current (latest) feedback.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutcomeFilter {
    /// Its current feedback has this outcome.
    Is(FeedbackOutcome),
    /// No feedback yet.
    NoFeedback,
}

impl OutcomeFilter {
    /// The names of the filter as a query parameter.
    pub const NAMES: [&'static str; 3] = ["accepted", "overridden", "none"];

    /// Parses a query parameter's value.
    pub fn parse(s: &str) -> Option<OutcomeFilter> {
        match s {
            "none" => Some(OutcomeFilter::NoFeedback),
            _ => FeedbackOutcome::parse(s).map(OutcomeFilter::Is),
        }
    }

    /// The name as a query parameter.
    pub fn as_str(self) -> &'static str {
        match self {
            OutcomeFilter::Is(o) => o.as_str(),
            OutcomeFilter::NoFeedback => "none",
        }
    }
}

/// How many recommendations of a protocol have a current feedback of an outcome.
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct OutcomeCount {
    /// Protocol id.
    pub protocol: String,
    /// `accepted`, `overridden`, or `None` for no feedback yet.
    pub outcome: Option<String>,
    /// Recommendations.
    pub count: i64,
}

/// A browser session as stored, with its key.
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct StoredSession {
    /// The key it was made from (as stored now).
    #[sqlx(flatten)]
    pub key: StoredKey,
    /// Unix ms.
    pub created_at_ms: i64,
    /// Unix ms of the last request.
    pub last_seen_ms: i64,
    /// Unix ms of the absolute expiry.
    pub expires_at_ms: i64,
    /// Unix ms of the logout, if any.
    pub ended_at_ms: Option<i64>,
}

/// One line of the access log: who saw what, and when.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, sqlx::FromRow)]
pub struct AccessEntry {
    /// RFC 3339, UTC.
    pub at: String,
    /// The key's id.
    pub key_id: String,
    /// The key's user label.
    #[sqlx(rename = "user_label")]
    pub user: Option<String>,
    /// What was done (`view_recommendation`, `export_csv`, ...).
    pub action: String,
    /// The record, patient or filter.
    pub target: String,
    /// The patient whose data was read (`None` for a line about no one patient: a login, an
    /// audit list, a verify).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub patient_id: Option<String>,
}

/// A stored access-log line.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, sqlx::FromRow)]
pub struct AccessRow {
    /// Sequence number.
    pub seq: i64,
    /// The entry.
    #[serde(flatten)]
    #[sqlx(flatten)]
    pub entry: AccessEntry,
}

/// Filters of the access log, newest first.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct AccessFilter {
    /// Exact key id.
    pub key_id: Option<String>,
    /// Exact action.
    pub action: Option<String>,
    /// Exact patient id.
    pub patient_id: Option<String>,
    /// At or after (Unix ms).
    pub from_ms: Option<i64>,
    /// Strictly before (Unix ms).
    pub to_ms: Option<i64>,
    /// Only lines with a smaller sequence number.
    pub before_seq: Option<i64>,
    /// Most rows returned.
    pub limit: i64,
}

/// Every port, to bring their methods into scope at once (`use crate::store::ports::*`).
pub mod ports {
    pub use super::{AccessLog, AuditLog, KeyStore, ReplayGuard, SessionStore};
}

/// The result of a port's call: a future the server's tasks can move between threads.
pub trait Answer<T>: Future<Output = Result<T, StoreError>> + Send {}
impl<T, F: Future<Output = Result<T, StoreError>> + Send> Answer<T> for F {}

/// The audit log: append-only records and the queries auditors and pages run on them.
pub trait AuditLog: Sync {
    /// Appends a record and waits until its transaction has committed.
    fn append(&self, record: NewRecord) -> impl Answer<Appended>;
    /// The record with this id.
    fn get(&self, record_id: &str) -> impl Answer<Option<StoredRecord>>;
    /// The record stored under a caller's idempotency key.
    fn find_idempotent(&self, key_id: &str, idempotency_key: &str) -> impl Answer<Option<StoredRecord>>;
    /// Feedback records on a recommendation, oldest first.
    fn feedback_for(&self, recommendation_id: &str) -> impl Answer<Vec<StoredRecord>>;
    /// Feedback records on any of these recommendations, oldest first.
    fn feedback_for_all(&self, recommendation_ids: &[String]) -> impl Answer<Vec<StoredRecord>>;
    /// Recommendations matching the filter, newest first, at most `filter.limit`.
    fn list(&self, filter: &ListFilter) -> impl Answer<Vec<StoredRecord>>;
    /// Counts of current-feedback outcomes per protocol over the recommendations matching
    /// `filter` (its cursor and limit ignored).
    fn outcome_counts(&self, filter: &ListFilter) -> impl Answer<Vec<OutcomeCount>>;
    /// Up to `limit` rows of the chain after sequence number `after`, in order (for exports).
    fn chain_rows(&self, after: i64, limit: i64) -> impl Answer<Vec<chain::ChainRow>>;
    /// Number of records.
    fn count(&self) -> impl Answer<i64>;
    /// The newest verification, held or not.
    fn last_verification(&self) -> impl Answer<Option<VerificationRow>>;
    /// Appends a verification to the log of verifications.
    fn record_verification(&self, row: &VerificationRow) -> impl Answer<()>;

    /// Recomputes the whole chain, a thousand rows at a time, with [`chain::Verifier`].
    fn verify(&self) -> impl Answer<Verification> {
        self.verify_from(chain::Verifier::default(), i64::MAX, None)
    }

    /// Recomputes the chain after `v`'s head (every row, from a verifier at the genesis), a
    /// thousand rows at a time in constant memory, then [`chain::Verifier::finish`]; stops
    /// (`complete: false`) once `max_rows` rows are checked, and counts them in `progress`.
    fn verify_from(
        &self,
        mut v: chain::Verifier,
        max_rows: i64,
        progress: Option<&std::sync::atomic::AtomicI64>,
    ) -> impl Answer<Verification> {
        async move {
            let (mut after, mut checked) = (v.head().0, 0i64);
            loop {
                let page = (max_rows - checked).clamp(0, 1000);
                if page == 0 && !self.chain_rows(after, 1).await?.is_empty() {
                    let (records, head) = v.head();
                    return Ok(Verification { records, head, broken: None, complete: false });
                }
                let rows = if page == 0 { Vec::new() } else { self.chain_rows(after, page).await? };
                if rows.is_empty() {
                    let broken = v.finish().err();
                    let (records, head) = v.head();
                    return Ok(Verification { records, head, broken, complete: true });
                }
                for row in &rows {
                    after = row.seq;
                    if let Err(b) = v.check(row) {
                        let (records, head) = v.head();
                        return Ok(Verification { records, head, broken: Some(b), complete: true });
                    }
                }
                checked += rows.len() as i64;
                if let Some(p) = progress {
                    p.store(v.head().0, std::sync::atomic::Ordering::Relaxed);
                }
            }
        }
    }
}

/// API keys (their hashes).
pub trait KeyStore {
    /// Every API key.
    fn keys(&self) -> impl Answer<Vec<StoredKey>>;
    /// The key with this id, if stored.
    fn key(&self, id: &str) -> impl Answer<Option<StoredKey>>;
    /// Stores new keys (their hashes).
    fn add_keys(&self, keys: &[StoredKey], created_at: &str) -> impl Answer<()>;
    /// Revokes a key; false when there is no such key or it was already revoked.
    fn revoke_key(&self, id: &str, at: &str) -> impl Answer<bool>;
}

/// The pages' browser sessions (the SHA-256 of each id).
pub trait SessionStore {
    /// Stores a new session for a key, until `expires_at_ms`.
    fn create_session(&self, id_sha256: &str, key_id: &str, now_ms: i64, expires_at_ms: i64) -> impl Answer<()>;
    /// The session with this id hash, with its key; `None` when unknown or its key is gone.
    fn session(&self, id_sha256: &str) -> impl Answer<Option<StoredSession>>;
    /// Ends a session (logout).
    fn end_session(&self, id_sha256: &str, now_ms: i64) -> impl Answer<()>;
}

/// The append-only log of who saw what.
pub trait AccessLog {
    /// Appends an access-log line and, in the same transaction, marks the session seen now.
    fn record_access(&self, entry: &AccessEntry, session_sha256: Option<&str>, now_ms: i64) -> impl Answer<()>;
    /// Access-log lines matching the filter, newest first.
    fn access_log(&self, filter: &AccessFilter) -> impl Answer<Vec<AccessRow>>;
}

/// One-time ids (CDS tokens), refused a second time on every replica.
pub trait ReplayGuard {
    /// Claims a one-time id (a CDS token's issuer and jti, hashed) until `until_s` (Unix s):
    /// true the first time, false while an earlier claim is live, on every replica.
    fn claim_once(&self, id_sha256: &str, until_s: i64, now_s: i64) -> impl Answer<bool>;
}

/// Whether opening a SQLite database may create its file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Opening {
    /// `serve` and `migrate`: a missing file is a new, empty database.
    CreateIfMissing,
    /// Every other command: a missing file is a mistyped path, refused with its name, so that
    /// an audit job on a typo never reports an empty log as verified. (SQLite is then read
    /// without a memory map: a command reads the log once, in constant memory.)
    MustExist,
}

/// Creates or updates the schema of the database a URL names (PostgreSQL: as the owner role;
/// SQLite is migrated on open). Returns the migrations it applied, as `0002 pages`.
pub async fn migrate(url: &str) -> Result<Vec<String>, StoreError> {
    match url.split_once(':').map(|(s, _)| s.to_ascii_lowercase()).as_deref() {
        Some("postgres" | "postgresql") => postgres::migrate(url).await,
        Some("sqlite") => {
            let (store, writer, applied) = sqlite::open(url, Opening::CreateIfMissing).await?;
            drop(store);
            writer.await.ok();
            Ok(applied)
        }
        _ => open(url, Opening::CreateIfMissing).await.map(|_| Vec::new()),
    }
}

/// The migrations of `migrator` not among the versions applied `before`, as `0002 pages`.
fn newly_applied(migrator: &sqlx::migrate::Migrator, before: &[i64]) -> Vec<String> {
    migrator
        .iter()
        .filter(|m| !before.contains(&m.version))
        .map(|m| format!("{:04} {}", m.version, m.description))
        .collect()
}

/// True when the URL names a PostgreSQL database (no first-start keys there: replicas would race).
pub fn is_postgres(url: &str) -> bool {
    matches!(url.split_once(':').map(|(s, _)| s.to_ascii_lowercase()).as_deref(), Some("postgres" | "postgresql"))
}

/// Opens the store a URL names. `sqlite://PATH` (or `sqlite:PATH`) is a SQLite file, migrated
/// if needed and created when `opening` allows. Returns the store and the writer's handle,
/// which ends once every clone of the store is dropped and the queue is drained.
pub async fn open(url: &str, opening: Opening) -> Result<(Store, tokio::task::JoinHandle<()>), StoreError> {
    let scheme = url.split_once(':').map(|(s, _)| s.to_ascii_lowercase());
    match scheme.as_deref() {
        Some("sqlite") => {
            let (store, handle, _) = sqlite::open(url, opening).await?;
            Ok((Arc::new(store), handle))
        }
        Some("postgres" | "postgresql") => {
            let (store, handle) = postgres::open(url).await?;
            Ok((Arc::new(store), handle))
        }
        Some(other) => Err(StoreError::UnsupportedUrl {
            url: "(not shown)".to_string(),
            reason: format!("the {other:?} scheme is not supported; use sqlite://PATH or postgres://..."),
        }),
        None => Err(StoreError::UnsupportedUrl {
            url: url.to_string(),
            reason: "a database URL needs a scheme; use sqlite://PATH or postgres://...".into(),
        }),
    }
}
