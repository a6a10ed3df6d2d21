//! The audit log: append-only, hash-chained, committed before the caller is answered.
//!
//! [`AuditStore`] is what the application layer ([`crate::service`]) needs of a backend; the
//! service never learns which one it has. Two backends implement it through sqlx:
//! [`sqlite::SqliteStore`] (`migrations/sqlite/`, the default, embedded) and
//! [`postgres::PgStore`] (`migrations/postgres/`, for replicas sharing one database); [`open`]
//! picks one from the database URL.
//!
//! Every backend keeps the same promises:
//! - records are only ever appended; sequence numbers run 1, 2, 3, ... without gaps;
//! - each record's hash links it to the one before ([`chain`]), and only one writer assigns
//!   them, so the chain cannot fork;
//! - `append` answers only after the record is durable;
//! - an idempotency key and a [`Precondition`] are checked inside the transaction that writes
//!   the record, so two concurrent requests cannot both pass the check.

pub mod chain;
pub mod keys;
pub mod postgres;
pub mod sqlite;

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;

use keys::StoredKey;

/// A boxed future, so that [`AuditStore`] can be used as a trait object.
pub type BoxFuture<'a, T> = Pin<Box<dyn Future<Output = T> + Send + 'a>>;

/// The store the service runs on.
pub type Store = Arc<dyn AuditStore>;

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
    /// Records checked (all of them when ok; those before the break otherwise).
    pub records: i64,
    /// Head hash (ok) or the hash before the break.
    pub head: String,
    /// The first break, if any.
    pub broken: Option<chain::Break>,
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
    /// Its current feedback accepted an advice.
    Accepted,
    /// Its current feedback overrode both.
    Overridden,
    /// No feedback yet.
    NoFeedback,
}

impl OutcomeFilter {
    /// The names of the filter as a query parameter.
    pub const NAMES: [&'static str; 3] = ["accepted", "overridden", "none"];

    /// Parses a query parameter's value.
    pub fn parse(s: &str) -> Option<OutcomeFilter> {
        match s {
            "accepted" => Some(OutcomeFilter::Accepted),
            "overridden" => Some(OutcomeFilter::Overridden),
            "none" => Some(OutcomeFilter::NoFeedback),
            _ => None,
        }
    }

    /// The name as a query parameter.
    pub fn as_str(self) -> &'static str {
        match self {
            OutcomeFilter::Accepted => "accepted",
            OutcomeFilter::Overridden => "overridden",
            OutcomeFilter::NoFeedback => "none",
        }
    }
}

/// How many recommendations of a protocol have a current feedback of an outcome.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OutcomeCount {
    /// Protocol id.
    pub protocol: String,
    /// `accepted`, `overridden`, or `None` for no feedback yet.
    pub outcome: Option<String>,
    /// Recommendations.
    pub count: i64,
}

/// A browser session as stored, with its key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StoredSession {
    /// The key it was made from (as stored now).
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
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct AccessEntry {
    /// RFC 3339, UTC.
    pub at: String,
    /// The key's id.
    pub key_id: String,
    /// The key's user label.
    pub user: Option<String>,
    /// What was done (`view_recommendation`, `export_csv`, ...).
    pub action: String,
    /// The record, patient or filter.
    pub target: String,
}

/// A stored access-log line.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct AccessRow {
    /// Sequence number.
    pub seq: i64,
    /// The entry.
    #[serde(flatten)]
    pub entry: AccessEntry,
}

/// Filters of the access log, newest first.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct AccessFilter {
    /// Exact key id.
    pub key_id: Option<String>,
    /// Exact action.
    pub action: Option<String>,
    /// Only lines with a smaller sequence number.
    pub before_seq: Option<i64>,
    /// Most rows returned.
    pub limit: i64,
}

/// What the application layer needs of an audit backend.
pub trait AuditStore: Send + Sync + std::fmt::Debug {
    /// Appends a record and waits until its transaction has committed.
    fn append(&self, record: NewRecord) -> BoxFuture<'_, Result<Appended, StoreError>>;
    /// The record with this id.
    fn get<'a>(&'a self, record_id: &'a str) -> BoxFuture<'a, Result<Option<StoredRecord>, StoreError>>;
    /// The record stored under a caller's idempotency key.
    fn find_idempotent<'a>(
        &'a self,
        key_id: &'a str,
        idempotency_key: &'a str,
    ) -> BoxFuture<'a, Result<Option<StoredRecord>, StoreError>>;
    /// Feedback records on a recommendation, oldest first.
    fn feedback_for<'a>(&'a self, recommendation_id: &'a str) -> BoxFuture<'a, Result<Vec<StoredRecord>, StoreError>>;
    /// Feedback records on any of these recommendations, oldest first.
    fn feedback_for_all<'a>(
        &'a self,
        recommendation_ids: &'a [String],
    ) -> BoxFuture<'a, Result<Vec<StoredRecord>, StoreError>>;
    /// Recommendations matching the filter, newest first, at most `filter.limit`.
    fn list<'a>(&'a self, filter: &'a ListFilter) -> BoxFuture<'a, Result<Vec<StoredRecord>, StoreError>>;
    /// Recomputes the whole chain, a thousand rows at a time, with [`chain::Verifier`].
    fn verify(&self) -> BoxFuture<'_, Result<Verification, StoreError>> {
        Box::pin(async move {
            let mut v = chain::Verifier::default();
            let mut after = 0i64;
            loop {
                let rows = self.chain_rows(after, 1000).await?;
                if rows.is_empty() {
                    let (records, head) = v.head();
                    return Ok(Verification { records, head, broken: None });
                }
                for row in &rows {
                    after = row.seq;
                    if let Err(b) = v.check(row) {
                        let (records, head) = v.head();
                        return Ok(Verification { records, head, broken: Some(b) });
                    }
                }
            }
        })
    }
    /// Up to `limit` rows of the chain after sequence number `after`, in order (for exports).
    fn chain_rows(&self, after: i64, limit: i64) -> BoxFuture<'_, Result<Vec<chain::ChainRow>, StoreError>>;
    /// True when the database answers and the writer runs.
    fn ready(&self) -> BoxFuture<'_, bool>;
    /// Number of records.
    fn count(&self) -> BoxFuture<'_, Result<i64, StoreError>>;
    /// Every API key.
    fn keys(&self) -> BoxFuture<'_, Result<Vec<StoredKey>, StoreError>>;
    /// The key with this id, if stored.
    fn key<'a>(&'a self, id: &'a str) -> BoxFuture<'a, Result<Option<StoredKey>, StoreError>>;
    /// Stores new keys (their hashes).
    fn add_keys<'a>(&'a self, keys: &'a [StoredKey], created_at: &'a str) -> BoxFuture<'a, Result<(), StoreError>>;
    /// Revokes a key; false when there is no such key or it was already revoked.
    fn revoke_key<'a>(&'a self, id: &'a str, at: &'a str) -> BoxFuture<'a, Result<bool, StoreError>>;
    /// Counts of current-feedback outcomes per protocol over the recommendations matching
    /// `filter` (its cursor and limit ignored).
    fn outcome_counts<'a>(&'a self, filter: &'a ListFilter) -> BoxFuture<'a, Result<Vec<OutcomeCount>, StoreError>>;
    /// Stores a new session (the SHA-256 of its id) for a key.
    fn create_session<'a>(
        &'a self,
        id_sha256: &'a str,
        key_id: &'a str,
        now_ms: i64,
        expires_at_ms: i64,
    ) -> BoxFuture<'a, Result<(), StoreError>>;
    /// The session with this id hash, with its key; `None` when unknown or its key is gone.
    fn session<'a>(&'a self, id_sha256: &'a str) -> BoxFuture<'a, Result<Option<StoredSession>, StoreError>>;
    /// Ends a session (logout).
    fn end_session<'a>(&'a self, id_sha256: &'a str, now_ms: i64) -> BoxFuture<'a, Result<(), StoreError>>;
    /// Appends an access-log line and, in the same transaction, marks the session seen now.
    fn record_access<'a>(
        &'a self,
        entry: &'a AccessEntry,
        session_sha256: Option<&'a str>,
        now_ms: i64,
    ) -> BoxFuture<'a, Result<(), StoreError>>;
    /// Access-log lines matching the filter, newest first.
    fn access_log<'a>(&'a self, filter: &'a AccessFilter) -> BoxFuture<'a, Result<Vec<AccessRow>, StoreError>>;
    /// Claims a one-time id (a CDS token's issuer and jti, hashed) until `until_s` (Unix s):
    /// true the first time, false while an earlier claim is live, on every replica.
    fn claim_once<'a>(
        &'a self,
        id_sha256: &'a str,
        until_s: i64,
        now_s: i64,
    ) -> BoxFuture<'a, Result<bool, StoreError>>;
    /// Where the data lives, for the operator (an absolute path for SQLite).
    fn location(&self) -> String;
    /// True when opening created a new, empty database.
    fn created(&self) -> bool;
}

/// What a backend's writer task is asked to write: an audit record, an access-log line, or a
/// CDS token's replay id. The last two share the group commit, so that page views and CDS calls
/// never wait on a lock against the writer.
pub(crate) enum Work {
    Record(NewRecord),
    Access {
        entry: AccessEntry,
        session_sha256: Option<String>,
        now_ms: i64,
    },
    /// Stores the claim of `id_sha256` (a token's issuer and jti, hashed) until `until_s`, and
    /// forgets claims that ended before `now_s` (SQLite; its store decides claims in memory).
    Claim {
        id_sha256: String,
        until_s: i64,
        now_s: i64,
    },
}

/// Seconds between two sweeps of the expired one-time claims from the database (each
/// SQLite writer and each PostgreSQL replica).
pub(crate) const FORGET_CLAIMS_EVERY_S: i64 = 60;

/// What a write came to.
pub(crate) enum Outcome {
    Appended(Appended),
    /// An access-log line or a claim, written.
    Written,
}

/// A write and where its outcome goes.
pub(crate) struct Job {
    pub(crate) work: Work,
    pub(crate) reply: tokio::sync::oneshot::Sender<Result<Outcome, String>>,
}

/// The request ids of a batch's records and access-log lines, comma-separated: a failed
/// batch's log line names the requests it failed, so that each one's own "request" line (with
/// its 503) can be found.
pub(crate) fn request_ids(batch: &[Job]) -> String {
    let ids: Vec<&str> = batch
        .iter()
        .filter_map(|job| match &job.work {
            Work::Record(r) => Some(r.request_id.as_str()),
            Work::Access { .. } | Work::Claim { .. } => None,
        })
        .collect();
    ids.join(",")
}

/// Sends a write to a backend's writer and waits for its outcome.
pub(crate) async fn queue(writer: &tokio::sync::mpsc::Sender<Job>, work: Work) -> Result<Outcome, StoreError> {
    let (reply, answer) = tokio::sync::oneshot::channel();
    writer.send(Job { work, reply }).await.map_err(|_| StoreError::WriterGone)?;
    match answer.await {
        Ok(Ok(outcome)) => Ok(outcome),
        Ok(Err(e)) => Err(StoreError::BatchFailed(e)),
        Err(_) => Err(StoreError::WriterGone),
    }
}

/// Creates or updates the schema of the database a URL names (PostgreSQL: as the owner role;
/// SQLite is migrated on open). Returns the migrations it applied, as `0002 pages`.
pub async fn migrate(url: &str) -> Result<Vec<String>, StoreError> {
    match url.split_once(':').map(|(s, _)| s.to_ascii_lowercase()).as_deref() {
        Some("postgres" | "postgresql") => postgres::PgStore::migrate(url).await,
        Some("sqlite") => {
            let (store, writer) = sqlite::SqliteStore::open(url).await?;
            let applied = store.applied().to_vec();
            drop(store);
            writer.await.ok();
            Ok(applied)
        }
        _ => open(url).await.map(|_| Vec::new()),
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

/// Opens the store a URL names. `sqlite://PATH` (or `sqlite:PATH`) is a SQLite file, created
/// and migrated if needed. Returns the store and the writer's handle, which ends once every
/// clone of the store is dropped and the queue is drained.
pub async fn open(url: &str) -> Result<(Store, tokio::task::JoinHandle<()>), StoreError> {
    let scheme = url.split_once(':').map(|(s, _)| s.to_ascii_lowercase());
    match scheme.as_deref() {
        Some("sqlite") => {
            let (store, handle) = sqlite::SqliteStore::open(url).await?;
            Ok((Arc::new(store), handle))
        }
        Some("postgres" | "postgresql") => {
            let (store, handle) = postgres::PgStore::open(url).await?;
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
