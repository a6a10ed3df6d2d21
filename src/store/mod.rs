//! The audit log in SQLite (through sqlx and `migrations/`): append-only, hash-chained,
//! committed before the caller is answered.
//!
//! # Durability and throughput
//!
//! Every connection runs in WAL mode with `synchronous = FULL`, so a committed transaction has
//! been fsynced to the write-ahead log: an acknowledged record survives a power cut, not only a
//! crash. One writer task owns the only write connection and appends in *group commits*: it
//! takes every record waiting (up to [`MAX_BATCH`]), assigns sequence numbers and chain hashes,
//! writes them in one transaction and commits once, then answers each caller. A caller waits
//! for the commit that holds its own record, so nothing is acknowledged before it is durable,
//! while one fsync serves many requests. Reads use a separate pool (WAL readers do not block
//! the writer).
//!
//! The writer is the only place sequence numbers and hashes are assigned, so the chain cannot
//! fork; idempotency keys are checked inside its transaction, so two concurrent requests with
//! one key cannot both be stored.

pub mod chain;
pub mod keys;

use std::str::FromStr;
use std::time::Duration;

use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{ConnectOptions, Connection, Row, SqliteConnection};
use tokio::sync::{mpsc, oneshot};

use chain::{ChainRow, GENESIS, Verifier};
use keys::{Role, StoredKey};

/// A query over the columns of [`StoredRecord`]: `select_records!("WHERE ...")`, so that every
/// reader selects the same columns in the same order.
macro_rules! select_records {
    ($tail:literal) => {
        concat!(
            "SELECT seq, kind, record_id, recommendation_id, created_at, content, hash, request_sha256 FROM audit_log ",
            $tail
        )
    };
}

/// Most records committed in one transaction.
pub const MAX_BATCH: usize = 512;
/// Records waiting for the writer before callers queue.
const QUEUE: usize = 4096;

/// A storage failure (HTTP 503: the caller may retry; nothing was acknowledged).
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// SQLite or sqlx failed.
    #[error("database error: {0}")]
    Database(#[from] sqlx::Error),
    /// Migrations failed.
    #[error("migration error: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// The writer task has stopped (shutting down).
    #[error("the audit writer has stopped")]
    WriterGone,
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
    /// Recommendations: patient id, protocol and decision time (Unix ms), for queries.
    pub patient_id: Option<String>,
    /// Protocol id.
    pub protocol: Option<String>,
    /// Decision time, Unix ms.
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
    /// The record's JSON (an object with an `"id"` field), as it will be hashed.
    pub record_json: String,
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
    fn as_str(self) -> &'static str {
        match self {
            Kind::Recommendation => "recommendation",
            Kind::Feedback => "feedback",
        }
    }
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
    /// A record with the same key id and idempotency key already exists.
    Existing(StoredRecord),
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
    /// Decision time before (Unix ms).
    pub to_ms: Option<i64>,
    /// Protocol id.
    pub protocol: Option<String>,
    /// Only records with a smaller sequence number (the cursor).
    pub before_seq: Option<i64>,
    /// Page size.
    pub limit: i64,
}

struct Job {
    record: NewRecord,
    reply: oneshot::Sender<Result<Appended, String>>,
}

/// The audit store: a read pool and the writer's queue.
#[derive(Debug, Clone)]
pub struct Store {
    read: SqlitePool,
    writer: mpsc::Sender<Job>,
}

/// Connection options for every connection: WAL, `synchronous = FULL`, foreign keys, a busy
/// timeout.
fn options(url: &str) -> Result<SqliteConnectOptions, sqlx::Error> {
    Ok(SqliteConnectOptions::from_str(url)?
        .create_if_missing(true)
        .journal_mode(SqliteJournalMode::Wal)
        .synchronous(SqliteSynchronous::Full)
        .foreign_keys(true)
        .busy_timeout(Duration::from_secs(5))
        // Statements carry only placeholders, but the log has no use for them; slow ones still warn.
        .log_statements(tracing::log::LevelFilter::Off)
        .log_slow_statements(tracing::log::LevelFilter::Warn, Duration::from_secs(1)))
}

impl Store {
    /// Opens (creating and migrating if needed) the database at `url` and starts the writer.
    /// Returns the store and the writer's handle, which ends once every clone of the store is
    /// dropped and the queue is drained.
    pub async fn open(url: &str) -> Result<(Store, tokio::task::JoinHandle<()>), StoreError> {
        let opts = options(url)?;
        let read = SqlitePoolOptions::new().max_connections(4).connect_with(opts.clone()).await?;
        sqlx::migrate!("./migrations").run(&read).await?;
        let mut conn = opts.connect().await?;
        let head = load_head(&mut conn).await?;
        let (tx, rx) = mpsc::channel(QUEUE);
        let handle = tokio::spawn(writer(conn, rx, head));
        Ok((Store { read, writer: tx }, handle))
    }

    /// Appends a record and waits until its transaction has committed.
    pub async fn append(&self, record: NewRecord) -> Result<Appended, StoreError> {
        let (reply, answer) = oneshot::channel();
        self.writer.send(Job { record, reply }).await.map_err(|_| StoreError::WriterGone)?;
        match answer.await {
            Ok(Ok(appended)) => Ok(appended),
            Ok(Err(e)) => Err(StoreError::Database(sqlx::Error::Protocol(e))),
            Err(_) => Err(StoreError::WriterGone),
        }
    }

    /// The record with this id.
    pub async fn get(&self, record_id: &str) -> Result<Option<StoredRecord>, StoreError> {
        Ok(sqlx::query_as::<_, StoredRecord>(select_records!("WHERE record_id = ?1"))
            .bind(record_id)
            .fetch_optional(&self.read)
            .await?)
    }

    /// The record stored under a caller's idempotency key.
    pub async fn find_idempotent(
        &self,
        key_id: &str,
        idempotency_key: &str,
    ) -> Result<Option<StoredRecord>, StoreError> {
        Ok(sqlx::query_as::<_, StoredRecord>(select_records!("WHERE key_id = ?1 AND idempotency_key = ?2"))
            .bind(key_id)
            .bind(idempotency_key)
            .fetch_optional(&self.read)
            .await?)
    }

    /// Feedback records on a recommendation, oldest first.
    pub async fn feedback_for(&self, recommendation_id: &str) -> Result<Vec<StoredRecord>, StoreError> {
        Ok(sqlx::query_as::<_, StoredRecord>(select_records!(
            "WHERE recommendation_id = ?1 AND kind = 'feedback' ORDER BY seq"
        ))
        .bind(recommendation_id)
        .fetch_all(&self.read)
        .await?)
    }

    /// Recommendations matching the filter, newest first.
    pub async fn list(&self, f: &ListFilter) -> Result<Vec<StoredRecord>, StoreError> {
        Ok(sqlx::query_as::<_, StoredRecord>(
            select_records!("WHERE kind = 'recommendation' AND (?1 IS NULL OR patient_id = ?1) AND (?2 IS NULL OR decision_time_ms >= ?2) AND (?3 IS NULL OR decision_time_ms < ?3) AND (?4 IS NULL OR protocol = ?4) AND (?5 IS NULL OR seq < ?5) ORDER BY seq DESC LIMIT ?6"),
        )
        .bind(&f.patient_id)
        .bind(f.from_ms)
        .bind(f.to_ms)
        .bind(&f.protocol)
        .bind(f.before_seq)
        .bind(f.limit)
        .fetch_all(&self.read)
        .await?)
    }

    /// Recomputes the whole chain, page by page.
    pub async fn verify(&self) -> Result<Verification, StoreError> {
        let mut v = Verifier::default();
        let mut after = 0i64;
        loop {
            let rows = sqlx::query(
                "SELECT seq, record_id, content, prev_hash, hash FROM audit_log WHERE seq > ?1 ORDER BY seq LIMIT 1000",
            )
            .bind(after)
            .fetch_all(&self.read)
            .await?;
            if rows.is_empty() {
                let (records, head) = v.head();
                return Ok(Verification { records, head, broken: None });
            }
            for r in &rows {
                let row = ChainRow {
                    seq: r.try_get("seq")?,
                    record_id: r.try_get("record_id")?,
                    content: r.try_get("content")?,
                    prev_hash: r.try_get("prev_hash")?,
                    hash: r.try_get("hash")?,
                };
                after = row.seq;
                if let Err(b) = v.check(&row) {
                    let (records, head) = v.head();
                    return Ok(Verification { records, head, broken: Some(b) });
                }
            }
        }
    }

    /// True when the database answers.
    pub async fn ready(&self) -> bool {
        sqlx::query("SELECT 1").execute(&self.read).await.is_ok() && !self.writer.is_closed()
    }

    /// Number of records.
    pub async fn count(&self) -> Result<i64, StoreError> {
        Ok(sqlx::query_scalar("SELECT COUNT(*) FROM audit_log").fetch_one(&self.read).await?)
    }

    /// Every API key.
    pub async fn keys(&self) -> Result<Vec<StoredKey>, StoreError> {
        let rows = sqlx::query("SELECT id, role, secret_sha256 FROM api_keys").fetch_all(&self.read).await?;
        let mut out = Vec::with_capacity(rows.len());
        for r in rows {
            let role: String = r.try_get("role")?;
            if let Some(role) = Role::parse(&role) {
                out.push(StoredKey { id: r.try_get("id")?, role, secret_sha256: r.try_get("secret_sha256")? });
            }
        }
        Ok(out)
    }

    /// The key with this id, if stored.
    pub async fn key(&self, id: &str) -> Result<Option<StoredKey>, StoreError> {
        let row = sqlx::query("SELECT id, role, secret_sha256 FROM api_keys WHERE id = ?1")
            .bind(id)
            .fetch_optional(&self.read)
            .await?;
        let Some(r) = row else { return Ok(None) };
        let role: String = r.try_get("role")?;
        Ok(Role::parse(&role).map(|role| StoredKey {
            id: id.to_string(),
            role,
            secret_sha256: r.try_get("secret_sha256").unwrap_or_default(),
        }))
    }

    /// Stores new keys (their hashes).
    pub async fn add_keys(&self, keys: &[StoredKey], created_at: &str) -> Result<(), StoreError> {
        let mut tx = self.read.begin().await?;
        for k in keys {
            sqlx::query("INSERT INTO api_keys (id, role, secret_sha256, created_at) VALUES (?1, ?2, ?3, ?4)")
                .bind(&k.id)
                .bind(k.role.as_str())
                .bind(&k.secret_sha256)
                .bind(created_at)
                .execute(&mut *tx)
                .await?;
        }
        tx.commit().await?;
        Ok(())
    }
}

async fn load_head(conn: &mut SqliteConnection) -> Result<(i64, String), sqlx::Error> {
    let row: Option<(i64, String)> =
        sqlx::query_as("SELECT seq, hash FROM audit_log ORDER BY seq DESC LIMIT 1").fetch_optional(&mut *conn).await?;
    Ok(row.unwrap_or((0, GENESIS.to_string())))
}

/// The writer task: group commits until every sender is gone.
async fn writer(mut conn: SqliteConnection, mut rx: mpsc::Receiver<Job>, mut head: (i64, String)) {
    let mut batch = Vec::with_capacity(MAX_BATCH);
    while let Some(first) = rx.recv().await {
        batch.push(first);
        while batch.len() < MAX_BATCH {
            match rx.try_recv() {
                Ok(job) => batch.push(job),
                Err(_) => break,
            }
        }
        match write_batch(&mut conn, &batch, &head).await {
            Ok((outcomes, new_head)) => {
                head = new_head;
                for (job, outcome) in batch.drain(..).zip(outcomes) {
                    let _ = job.reply.send(Ok(outcome));
                }
            }
            Err(e) => {
                tracing::error!(error = %e, records = batch.len(), "audit batch failed; nothing in it was acknowledged");
                for job in batch.drain(..) {
                    let _ = job.reply.send(Err(e.to_string()));
                }
                if let Ok(h) = load_head(&mut conn).await {
                    head = h;
                }
            }
        }
    }
}

async fn write_batch(
    conn: &mut SqliteConnection,
    batch: &[Job],
    head: &(i64, String),
) -> Result<(Vec<Appended>, (i64, String)), sqlx::Error> {
    let (mut seq, mut prev) = head.clone();
    let mut outcomes = Vec::with_capacity(batch.len());
    let mut tx = conn.begin_with("BEGIN IMMEDIATE").await?;
    for job in batch {
        let r = &job.record;
        if let Some(key) = &r.idempotency_key {
            let existing =
                sqlx::query_as::<_, StoredRecord>(select_records!("WHERE key_id = ?1 AND idempotency_key = ?2"))
                    .bind(&r.key_id)
                    .bind(key)
                    .fetch_optional(&mut *tx)
                    .await?;
            if let Some(existing) = existing {
                outcomes.push(Appended::Existing(existing));
                continue;
            }
        }
        seq += 1;
        let content = chain::content(seq, &r.record_json);
        let hash = chain::link(&prev, &content);
        sqlx::query(
            "INSERT INTO audit_log (seq, kind, record_id, recommendation_id, patient_id, protocol, decision_time_ms,
                created_at, key_id, request_id, idempotency_key, request_sha256, content, prev_hash, hash)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, ?15)",
        )
        .bind(seq)
        .bind(r.kind.as_str())
        .bind(&r.record_id)
        .bind(&r.recommendation_id)
        .bind(&r.patient_id)
        .bind(&r.protocol)
        .bind(r.decision_time_ms)
        .bind(&r.created_at)
        .bind(&r.key_id)
        .bind(&r.request_id)
        .bind(&r.idempotency_key)
        .bind(&r.request_sha256)
        .bind(&content)
        .bind(&prev)
        .bind(&hash)
        .execute(&mut *tx)
        .await?;
        outcomes.push(Appended::New { sequence: seq, hash: hash.clone() });
        prev = hash;
    }
    tx.commit().await?;
    Ok((outcomes, (seq, prev)))
}
