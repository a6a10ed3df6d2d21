//! The SQLite backend of the audit log (through sqlx and `migrations/sqlite/`).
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

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Duration;

use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{ConnectOptions, Connection, Row, SqliteConnection};
use tokio::sync::mpsc;

use super::chain::{self, ChainRow, GENESIS};
use super::keys::{Role, StoredKey};
use super::{
    AccessEntry, AccessFilter, AccessRow, Appended, AuditStore, BoxFuture, FORGET_CLAIMS_EVERY_S, Job, ListFilter,
    NewRecord, Outcome, OutcomeCount, Precondition, StoreError, StoredRecord, StoredSession, Work, queue,
};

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

/// The outcome of a recommendation row's current (latest) feedback, `NULL` without feedback.
macro_rules! current_outcome {
    () => {
        "(SELECT json_extract(f.content, '$.record.outcome') FROM audit_log f WHERE f.recommendation_id = audit_log.record_id AND f.kind = 'feedback' ORDER BY f.seq DESC LIMIT 1)"
    };
}

/// The filter of [`ListFilter`] over recommendation rows, parameters `?1` to `?5`; the patient
/// clause is written out (`patient_id = ?1` or `?1 IS NULL`) so that a patient's list uses its
/// index, which SQLite does not for `(?1 IS NULL OR patient_id = ?1)`.
macro_rules! list_where {
    ($patient:literal) => {
        concat!(
            "WHERE kind = 'recommendation' AND ",
            $patient,
            " AND (?2 IS NULL OR decision_time_ms >= ?2) AND (?3 IS NULL OR decision_time_ms < ?3) AND (?4 IS NULL OR protocol = ?4) AND (?5 IS NULL OR (?5 = 'none' AND ",
            current_outcome!(),
            " IS NULL) OR ",
            current_outcome!(),
            " = ?5)"
        )
    };
}

/// A key's columns (table alias `k`), for [`key_of`].
macro_rules! key_columns {
    () => {
        "k.id, k.role, k.secret_sha256, k.user_label, k.created_at, k.expires_at, k.revoked_at"
    };
}

fn key_of(r: &sqlx::sqlite::SqliteRow) -> Result<Option<StoredKey>, sqlx::Error> {
    let role: String = r.try_get("role")?;
    Ok(Role::parse(&role).map(|role| StoredKey {
        id: r.try_get("id").unwrap_or_default(),
        role,
        secret_sha256: r.try_get("secret_sha256").unwrap_or_default(),
        user: r.try_get("user_label").ok().flatten(),
        created_at: r.try_get("created_at").unwrap_or_default(),
        expires_at: r.try_get("expires_at").ok().flatten(),
        revoked_at: r.try_get("revoked_at").ok().flatten(),
    }))
}

/// Most records committed in one transaction.
pub const MAX_BATCH: usize = 512;
/// Records waiting for the writer before callers queue.
const QUEUE: usize = 4096;
/// Claims made between two sweeps of the expired ones from memory.
const CLAIMS_BETWEEN_SWEEPS: usize = 1024;

/// The SQLite audit store: a read pool and the writer's queue.
#[derive(Debug, Clone)]
pub struct SqliteStore {
    read: SqlitePool,
    writer: mpsc::Sender<Job>,
    path: PathBuf,
    created: bool,
    /// The live one-time claims (CDS token ids) with their expiry (Unix s). One process owns a
    /// SQLite file, so this map decides; each claim is also queued to the writer (not awaited),
    /// which stores it before any record queued after it, and the map is reloaded on open.
    claims: std::sync::Arc<std::sync::Mutex<Claims>>,
    /// The migrations this open applied, as `0002 pages`.
    applied: Vec<String>,
}

/// Live one-time claims, and how many were made since expired ones were last swept.
#[derive(Debug, Default)]
struct Claims {
    until: HashMap<String, i64>,
    since_sweep: usize,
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
        // Every write (an access-log line per page view) makes the other connections drop their
        // page caches; reading the file through a memory map makes refilling them cheap.
        .pragma("mmap_size", "268435456")
        // Statements carry only placeholders, but the log has no use for them; slow ones still warn.
        .log_statements(tracing::log::LevelFilter::Off)
        .log_slow_statements(tracing::log::LevelFilter::Warn, Duration::from_secs(1)))
}

/// The file a `sqlite:` URL names, made absolute against the working directory.
fn file_of(url: &str) -> Option<PathBuf> {
    let rest = url.split_once(':')?.1;
    let rest = rest.strip_prefix("//").unwrap_or(rest);
    let path = rest.split('?').next()?;
    if path.is_empty() || path == ":memory:" {
        return None;
    }
    let p = Path::new(path);
    Some(if p.is_absolute() { p.to_path_buf() } else { std::env::current_dir().ok()?.join(p) })
}

impl SqliteStore {
    /// Opens (creating and migrating if needed) the database at `url` and starts the writer.
    /// Returns the store and the writer's handle, which ends once every clone of the store is
    /// dropped and the queue is drained. Errors name the file.
    pub async fn open(url: &str) -> Result<(SqliteStore, tokio::task::JoinHandle<()>), StoreError> {
        let path = file_of(url).unwrap_or_else(|| PathBuf::from(url));
        let created = !path.exists();
        let named = |e: &dyn std::fmt::Display| StoreError::Open(format!("audit database {}: {e}", path.display()));
        let opts = options(url).map_err(|e| named(&e))?;
        let read =
            SqlitePoolOptions::new().max_connections(4).connect_with(opts.clone()).await.map_err(|e| named(&e))?;
        let before: Vec<i64> = sqlx::query_scalar("SELECT version FROM _sqlx_migrations WHERE success")
            .fetch_all(&read)
            .await
            .unwrap_or_default();
        let migrator = sqlx::migrate!("./migrations/sqlite");
        migrator.run(&read).await.map_err(|e| named(&e))?;
        let applied = super::newly_applied(&migrator, &before);
        let mut conn = opts.connect().await.map_err(|e| named(&e))?;
        let head = load_head(&mut conn).await?;
        let now_s =
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs() as i64);
        let live: Vec<(String, i64)> =
            sqlx::query_as("SELECT id_sha256, expires_at_s FROM cds_replay WHERE expires_at_s >= ?1")
                .bind(now_s)
                .fetch_all(&mut conn)
                .await
                .map_err(|e| named(&e))?;
        let (tx, rx) = mpsc::channel(QUEUE);
        let handle = tokio::spawn(writer(conn, rx, head));
        let claims =
            std::sync::Arc::new(std::sync::Mutex::new(Claims { until: live.into_iter().collect(), since_sweep: 0 }));
        Ok((SqliteStore { read, writer: tx, path, created, claims, applied }, handle))
    }
}

impl SqliteStore {
    /// The migrations opening the file applied (none for a file already up to date).
    pub fn applied(&self) -> &[String] {
        &self.applied
    }
}

impl AuditStore for SqliteStore {
    fn append(&self, record: NewRecord) -> BoxFuture<'_, Result<Appended, StoreError>> {
        Box::pin(async move {
            match queue(&self.writer, Work::Record(record)).await? {
                Outcome::Appended(a) => Ok(a),
                _ => Err(StoreError::BatchFailed("the writer answered an append without its outcome".into())),
            }
        })
    }

    fn get<'a>(&'a self, record_id: &'a str) -> BoxFuture<'a, Result<Option<StoredRecord>, StoreError>> {
        Box::pin(async move {
            Ok(sqlx::query_as::<_, StoredRecord>(select_records!("WHERE record_id = ?1"))
                .bind(record_id)
                .fetch_optional(&self.read)
                .await?)
        })
    }

    fn find_idempotent<'a>(
        &'a self,
        key_id: &'a str,
        idempotency_key: &'a str,
    ) -> BoxFuture<'a, Result<Option<StoredRecord>, StoreError>> {
        Box::pin(async move {
            Ok(sqlx::query_as::<_, StoredRecord>(select_records!("WHERE key_id = ?1 AND idempotency_key = ?2"))
                .bind(key_id)
                .bind(idempotency_key)
                .fetch_optional(&self.read)
                .await?)
        })
    }

    fn feedback_for<'a>(&'a self, recommendation_id: &'a str) -> BoxFuture<'a, Result<Vec<StoredRecord>, StoreError>> {
        Box::pin(async move {
            Ok(sqlx::query_as::<_, StoredRecord>(select_records!(
                "WHERE recommendation_id = ?1 AND kind = 'feedback' ORDER BY seq"
            ))
            .bind(recommendation_id)
            .fetch_all(&self.read)
            .await?)
        })
    }

    fn list<'a>(&'a self, f: &'a ListFilter) -> BoxFuture<'a, Result<Vec<StoredRecord>, StoreError>> {
        macro_rules! list {
            ($patient:literal) => {
                concat!(
                    "SELECT seq, kind, record_id, recommendation_id, created_at, content, hash, request_sha256 FROM audit_log ",
                    list_where!($patient),
                    " AND (?6 IS NULL OR seq < ?6) ORDER BY seq DESC LIMIT ?7"
                )
            };
        }
        let sql = if f.patient_id.is_some() { list!("patient_id = ?1") } else { list!("?1 IS NULL") };
        Box::pin(async move {
            Ok(sqlx::query_as::<_, StoredRecord>(sql)
                .bind(&f.patient_id)
                .bind(f.from_ms)
                .bind(f.to_ms)
                .bind(&f.protocol)
                .bind(f.outcome.map(|o| o.as_str()))
                .bind(f.before_seq)
                .bind(f.limit)
                .fetch_all(&self.read)
                .await?)
        })
    }

    fn feedback_for_all<'a>(
        &'a self,
        recommendation_ids: &'a [String],
    ) -> BoxFuture<'a, Result<Vec<StoredRecord>, StoreError>> {
        Box::pin(async move {
            let ids = serde_json::to_string(recommendation_ids).map_err(|e| StoreError::Open(e.to_string()))?;
            Ok(sqlx::query_as::<_, StoredRecord>(select_records!(
                "WHERE kind = 'feedback' AND recommendation_id IN (SELECT value FROM json_each(?1)) ORDER BY seq"
            ))
            .bind(ids)
            .fetch_all(&self.read)
            .await?)
        })
    }

    fn chain_rows(&self, after: i64, limit: i64) -> BoxFuture<'_, Result<Vec<ChainRow>, StoreError>> {
        Box::pin(async move {
            let rows = sqlx::query(
                "SELECT seq, record_id, content, prev_hash, hash FROM audit_log WHERE seq > ?1 ORDER BY seq LIMIT ?2",
            )
            .bind(after)
            .bind(limit)
            .fetch_all(&self.read)
            .await?;
            rows.iter()
                .map(|r| {
                    Ok(ChainRow {
                        seq: r.try_get("seq")?,
                        record_id: r.try_get("record_id")?,
                        content: r.try_get("content")?,
                        prev_hash: r.try_get("prev_hash")?,
                        hash: r.try_get("hash")?,
                    })
                })
                .collect()
        })
    }

    fn ready(&self) -> BoxFuture<'_, bool> {
        Box::pin(async move { sqlx::query("SELECT 1").execute(&self.read).await.is_ok() && !self.writer.is_closed() })
    }

    fn count(&self) -> BoxFuture<'_, Result<i64, StoreError>> {
        Box::pin(async move { Ok(sqlx::query_scalar("SELECT COUNT(*) FROM audit_log").fetch_one(&self.read).await?) })
    }

    fn keys(&self) -> BoxFuture<'_, Result<Vec<StoredKey>, StoreError>> {
        Box::pin(async move {
            let rows =
                sqlx::query(concat!("SELECT ", key_columns!(), " FROM api_keys k")).fetch_all(&self.read).await?;
            let mut out = Vec::with_capacity(rows.len());
            for r in &rows {
                out.extend(key_of(r)?);
            }
            Ok(out)
        })
    }

    fn key<'a>(&'a self, id: &'a str) -> BoxFuture<'a, Result<Option<StoredKey>, StoreError>> {
        Box::pin(async move {
            let row = sqlx::query(concat!("SELECT ", key_columns!(), " FROM api_keys k WHERE k.id = ?1"))
                .bind(id)
                .fetch_optional(&self.read)
                .await?;
            Ok(match row {
                Some(r) => key_of(&r)?,
                None => None,
            })
        })
    }

    fn add_keys<'a>(&'a self, keys: &'a [StoredKey], created_at: &'a str) -> BoxFuture<'a, Result<(), StoreError>> {
        Box::pin(async move {
            let mut tx = self.read.begin().await?;
            for k in keys {
                sqlx::query(
                    "INSERT INTO api_keys (id, role, secret_sha256, created_at, user_label, expires_at) VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
                )
                .bind(&k.id)
                .bind(k.role.as_str())
                .bind(&k.secret_sha256)
                .bind(created_at)
                .bind(&k.user)
                .bind(&k.expires_at)
                .execute(&mut *tx)
                .await?;
            }
            tx.commit().await?;
            Ok(())
        })
    }

    fn revoke_key<'a>(&'a self, id: &'a str, at: &'a str) -> BoxFuture<'a, Result<bool, StoreError>> {
        Box::pin(async move {
            let done = sqlx::query("UPDATE api_keys SET revoked_at = ?2 WHERE id = ?1 AND revoked_at IS NULL")
                .bind(id)
                .bind(at)
                .execute(&self.read)
                .await?;
            Ok(done.rows_affected() == 1)
        })
    }

    fn outcome_counts<'a>(&'a self, f: &'a ListFilter) -> BoxFuture<'a, Result<Vec<OutcomeCount>, StoreError>> {
        macro_rules! counts {
            ($patient:literal) => {
                concat!(
                    "SELECT protocol, ",
                    current_outcome!(),
                    " AS outcome, COUNT(*) AS n FROM audit_log ",
                    list_where!($patient),
                    " GROUP BY 1, 2 ORDER BY 1, 2"
                )
            };
        }
        let sql = if f.patient_id.is_some() { counts!("patient_id = ?1") } else { counts!("?1 IS NULL") };
        Box::pin(async move {
            let rows = sqlx::query(sql)
                .bind(&f.patient_id)
                .bind(f.from_ms)
                .bind(f.to_ms)
                .bind(&f.protocol)
                .bind(f.outcome.map(|o| o.as_str()))
                .fetch_all(&self.read)
                .await?;
            rows.iter()
                .map(|r| {
                    Ok(OutcomeCount {
                        protocol: r.try_get::<Option<String>, _>("protocol")?.unwrap_or_default(),
                        outcome: r.try_get("outcome")?,
                        count: r.try_get("n")?,
                    })
                })
                .collect()
        })
    }

    fn create_session<'a>(
        &'a self,
        id_sha256: &'a str,
        key_id: &'a str,
        now_ms: i64,
        expires_at_ms: i64,
    ) -> BoxFuture<'a, Result<(), StoreError>> {
        Box::pin(async move {
            sqlx::query(
                "INSERT INTO ui_sessions (id_sha256, key_id, created_at_ms, last_seen_ms, expires_at_ms) VALUES (?1, ?2, ?3, ?3, ?4)",
            )
            .bind(id_sha256)
            .bind(key_id)
            .bind(now_ms)
            .bind(expires_at_ms)
            .execute(&self.read)
            .await?;
            Ok(())
        })
    }

    fn session<'a>(&'a self, id_sha256: &'a str) -> BoxFuture<'a, Result<Option<StoredSession>, StoreError>> {
        Box::pin(async move {
            let row = sqlx::query(concat!(
                "SELECT ",
                key_columns!(),
                ", s.created_at_ms, s.last_seen_ms, s.expires_at_ms, s.ended_at_ms
                 FROM ui_sessions s JOIN api_keys k ON k.id = s.key_id WHERE s.id_sha256 = ?1"
            ))
            .bind(id_sha256)
            .fetch_optional(&self.read)
            .await?;
            let Some(r) = row else { return Ok(None) };
            let Some(key) = key_of(&r)? else { return Ok(None) };
            Ok(Some(StoredSession {
                key,
                created_at_ms: r.try_get("created_at_ms")?,
                last_seen_ms: r.try_get("last_seen_ms")?,
                expires_at_ms: r.try_get("expires_at_ms")?,
                ended_at_ms: r.try_get("ended_at_ms")?,
            }))
        })
    }

    fn end_session<'a>(&'a self, id_sha256: &'a str, now_ms: i64) -> BoxFuture<'a, Result<(), StoreError>> {
        Box::pin(async move {
            sqlx::query("UPDATE ui_sessions SET ended_at_ms = ?2 WHERE id_sha256 = ?1 AND ended_at_ms IS NULL")
                .bind(id_sha256)
                .bind(now_ms)
                .execute(&self.read)
                .await?;
            Ok(())
        })
    }

    fn record_access<'a>(
        &'a self,
        e: &'a AccessEntry,
        session_sha256: Option<&'a str>,
        now_ms: i64,
    ) -> BoxFuture<'a, Result<(), StoreError>> {
        Box::pin(async move {
            let work = Work::Access { entry: e.clone(), session_sha256: session_sha256.map(str::to_string), now_ms };
            queue(&self.writer, work).await.map(|_| ())
        })
    }

    fn claim_once<'a>(
        &'a self,
        id_sha256: &'a str,
        until_s: i64,
        now_s: i64,
    ) -> BoxFuture<'a, Result<bool, StoreError>> {
        Box::pin(async move {
            {
                let mut claims = self.claims.lock().unwrap_or_else(|p| p.into_inner());
                if claims.until.get(id_sha256).is_some_and(|&until| until >= now_s) {
                    return Ok(false);
                }
                claims.since_sweep += 1;
                if claims.since_sweep >= CLAIMS_BETWEEN_SWEEPS {
                    claims.until.retain(|_, until| *until >= now_s);
                    claims.since_sweep = 0;
                }
                claims.until.insert(id_sha256.to_string(), until_s);
            }
            // Stored for the next start; a record queued after this claim commits with or after it.
            let (reply, _ignored) = tokio::sync::oneshot::channel();
            let work = Work::Claim { id_sha256: id_sha256.to_string(), until_s, now_s };
            self.writer.send(Job { work, reply }).await.map_err(|_| StoreError::WriterGone)?;
            Ok(true)
        })
    }

    fn access_log<'a>(&'a self, f: &'a AccessFilter) -> BoxFuture<'a, Result<Vec<AccessRow>, StoreError>> {
        Box::pin(async move {
            let rows = sqlx::query(
                "SELECT seq, at, key_id, user_label, action, target FROM access_log
                 WHERE (?1 IS NULL OR key_id = ?1) AND (?2 IS NULL OR action = ?2) AND (?3 IS NULL OR seq < ?3)
                 ORDER BY seq DESC LIMIT ?4",
            )
            .bind(&f.key_id)
            .bind(&f.action)
            .bind(f.before_seq)
            .bind(f.limit)
            .fetch_all(&self.read)
            .await?;
            rows.iter()
                .map(|r| {
                    Ok(AccessRow {
                        seq: r.try_get("seq")?,
                        entry: AccessEntry {
                            at: r.try_get("at")?,
                            key_id: r.try_get("key_id")?,
                            user: r.try_get("user_label")?,
                            action: r.try_get("action")?,
                            target: r.try_get("target")?,
                        },
                    })
                })
                .collect()
        })
    }

    fn location(&self) -> String {
        self.path.display().to_string()
    }

    fn created(&self) -> bool {
        self.created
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
    // When (Unix s, by the claims' clock) expired claims were last forgotten.
    let mut forgot_at_s = i64::MIN;
    while let Some(first) = rx.recv().await {
        batch.push(first);
        while batch.len() < MAX_BATCH {
            match rx.try_recv() {
                Ok(job) => batch.push(job),
                Err(_) => break,
            }
        }
        match write_batch(&mut conn, &batch, &head, &mut forgot_at_s).await {
            Ok((outcomes, new_head)) => {
                head = new_head;
                for (job, outcome) in batch.drain(..).zip(outcomes) {
                    let _ = job.reply.send(Ok(outcome));
                }
            }
            Err(e) => {
                tracing::error!(
                    error = %e,
                    records = batch.len(),
                    request_ids = %super::request_ids(&batch),
                    "audit batch failed; nothing in it was acknowledged"
                );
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
    forgot_at_s: &mut i64,
) -> Result<(Vec<Outcome>, (i64, String)), sqlx::Error> {
    let (mut seq, mut prev) = head.clone();
    let mut outcomes = Vec::with_capacity(batch.len());
    // Claims that ended before the latest claim's time are forgotten at the end of the batch,
    // at most once a minute.
    let mut forget_before: Option<i64> = None;
    let mut tx = conn.begin_with("BEGIN IMMEDIATE").await?;
    for job in batch {
        let r = match &job.work {
            Work::Record(r) => r,
            Work::Access { entry: e, session_sha256, now_ms } => {
                sqlx::query(
                    "INSERT INTO access_log (at, key_id, user_label, action, target) VALUES (?1, ?2, ?3, ?4, ?5)",
                )
                .bind(&e.at)
                .bind(&e.key_id)
                .bind(&e.user)
                .bind(&e.action)
                .bind(&e.target)
                .execute(&mut *tx)
                .await?;
                if let Some(s) = session_sha256 {
                    sqlx::query("UPDATE ui_sessions SET last_seen_ms = ?2 WHERE id_sha256 = ?1")
                        .bind(s)
                        .bind(now_ms)
                        .execute(&mut *tx)
                        .await?;
                }
                outcomes.push(Outcome::Written);
                continue;
            }
            Work::Claim { id_sha256, until_s, now_s } => {
                forget_before = forget_before.max(Some(*now_s));
                sqlx::query(
                    "INSERT INTO cds_replay (id_sha256, expires_at_s) VALUES (?1, ?2)
                     ON CONFLICT (id_sha256) DO UPDATE SET expires_at_s = excluded.expires_at_s
                     WHERE cds_replay.expires_at_s < ?3",
                )
                .bind(id_sha256)
                .bind(until_s)
                .bind(now_s)
                .execute(&mut *tx)
                .await?;
                outcomes.push(Outcome::Written);
                continue;
            }
        };
        if let Some(key) = &r.idempotency_key {
            let existing =
                sqlx::query_as::<_, StoredRecord>(select_records!("WHERE key_id = ?1 AND idempotency_key = ?2"))
                    .bind(&r.key_id)
                    .bind(key)
                    .fetch_optional(&mut *tx)
                    .await?;
            if let Some(existing) = existing {
                outcomes.push(Outcome::Appended(Appended::Existing(existing)));
                continue;
            }
        }
        if let Some(Precondition::LatestFeedback(expected)) = &r.precondition {
            let latest: Option<String> = sqlx::query_scalar(
                "SELECT record_id FROM audit_log WHERE recommendation_id = ?1 AND kind = 'feedback' ORDER BY seq DESC LIMIT 1",
            )
            .bind(&r.recommendation_id)
            .fetch_optional(&mut *tx)
            .await?;
            if &latest != expected {
                outcomes.push(Outcome::Appended(Appended::PreconditionFailed { latest_feedback: latest }));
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
        outcomes.push(Outcome::Appended(Appended::New { sequence: seq, hash: hash.clone() }));
        prev = hash;
    }
    if let Some(now_s) = forget_before.filter(|now_s| now_s.saturating_sub(*forgot_at_s) >= FORGET_CLAIMS_EVERY_S) {
        sqlx::query("DELETE FROM cds_replay WHERE expires_at_s < ?1").bind(now_s).execute(&mut *tx).await?;
        *forgot_at_s = now_s;
    }
    tx.commit().await?;
    Ok((outcomes, (seq, prev)))
}
