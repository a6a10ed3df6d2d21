//! The PostgreSQL backend of the audit log (`spec/scale-out.md`), for replicas sharing one
//! database: the same promises as [`super::sqlite`], kept across processes.
//!
//! # One chain across replicas
//!
//! Each replica has one writer task that appends in group commits, as with SQLite. A batch runs
//! in one transaction that first takes a transaction-scoped advisory lock
//! ([`CHAIN_LOCK`]), then reads the head *inside* the lock (another replica may have appended
//! since), assigns sequence numbers and hashes, inserts and commits; the lock is released by
//! the commit. So appends from every replica form one total order with contiguous sequence
//! numbers, and an idempotency key or a [`super::Precondition`] checked inside the lock cannot
//! be passed by two replicas at once. `synchronous_commit` is on (PostgreSQL's default, and set
//! for every connection): a 201 means the record is on the database's disk.
//!
//! # Outage
//!
//! When the database does not answer, a batch fails as a whole (nothing half-written: it is one
//! transaction) and every caller in it gets [`StoreError::BatchFailed`], a 503 with
//! `Retry-After`; `ready` is false. The pool reconnects by itself when the database is back.

use std::str::FromStr;
use std::time::Duration;

use sqlx::postgres::{PgConnectOptions, PgPool, PgPoolOptions};
use sqlx::{ConnectOptions, Postgres, Row, Transaction};
use tokio::sync::mpsc;

use super::chain::{self, ChainRow, GENESIS};
use super::keys::{Role, StoredKey};
use super::{
    AccessEntry, AccessFilter, AccessRow, Appended, AuditStore, BoxFuture, FORGET_CLAIMS_EVERY_S, Job, ListFilter,
    NewRecord, Outcome, OutcomeCount, Precondition, StoreError, StoredRecord, StoredSession, Work, queue,
};

/// The advisory lock that orders every append (an arbitrary constant: "gcds").
pub const CHAIN_LOCK: i64 = 0x6763_6473;
/// Most records committed in one transaction.
const MAX_BATCH: usize = 512;
/// Records waiting for the writer before callers queue.
const QUEUE: usize = 4096;

macro_rules! select_records {
    ($tail:literal) => {
        concat!(
            "SELECT seq, kind, record_id, recommendation_id, created_at, content, hash, request_sha256 FROM audit_log ",
            $tail
        )
    };
}

/// The current feedback's outcome of a recommendation row.
macro_rules! current_outcome {
    () => {
        "(SELECT f.content::jsonb #>> '{record,outcome}' FROM audit_log f WHERE f.recommendation_id = audit_log.record_id AND f.kind = 'feedback' ORDER BY f.seq DESC LIMIT 1)"
    };
}

/// The filter of [`ListFilter`], parameters `$1` to `$5`.
macro_rules! list_where {
    () => {
        concat!(
            "WHERE kind = 'recommendation' AND ($1::text IS NULL OR patient_id = $1) AND ($2::bigint IS NULL OR decision_time_ms >= $2) AND ($3::bigint IS NULL OR decision_time_ms < $3) AND ($4::text IS NULL OR protocol = $4) AND ($5::text IS NULL OR ($5 = 'none' AND ",
            current_outcome!(),
            " IS NULL) OR ",
            current_outcome!(),
            " = $5)"
        )
    };
}

macro_rules! key_columns {
    () => {
        "k.id, k.role, k.secret_sha256, k.user_label, k.created_at, k.expires_at, k.revoked_at"
    };
}

fn key_of(r: &sqlx::postgres::PgRow) -> Result<Option<StoredKey>, sqlx::Error> {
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

/// The PostgreSQL audit store: a pool and this replica's writer queue.
#[derive(Debug, Clone)]
pub struct PgStore {
    pool: PgPool,
    writer: mpsc::Sender<Job>,
    location: String,
    /// When (Unix s) this replica last forgot the expired one-time claims.
    last_sweep_s: std::sync::Arc<std::sync::atomic::AtomicI64>,
}

/// Claims a one-time id, or finds it live: one statement, so concurrent claims on any replica
/// are decided by the primary key (a stale claim is replaced, a live one refuses).
async fn claim<'e>(
    db: impl sqlx::PgExecutor<'e>,
    id_sha256: &str,
    until_s: i64,
    now_s: i64,
) -> Result<bool, sqlx::Error> {
    let done = sqlx::query(
        "INSERT INTO cds_replay (id_sha256, expires_at_s) VALUES ($1, $2)
         ON CONFLICT (id_sha256) DO UPDATE SET expires_at_s = excluded.expires_at_s
         WHERE cds_replay.expires_at_s < $3",
    )
    .bind(id_sha256)
    .bind(until_s)
    .bind(now_s)
    .execute(db)
    .await?;
    Ok(done.rows_affected() == 1)
}

/// How long the first connection may take before the operator is told why not.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);

/// One connection attempt, within [`CONNECT_TIMEOUT`], so that a wrong port or password is
/// said at once, once, with host, port and cause: a pool retries until its own timeout and
/// then reports only that it timed out.
async fn probe(opts: &PgConnectOptions) -> Result<(), StoreError> {
    use sqlx::{ConnectOptions, Connection};
    let at = format!("{}:{}", opts.get_host(), opts.get_port());
    let why = match tokio::time::timeout(CONNECT_TIMEOUT, opts.connect()).await {
        Ok(Ok(conn)) => {
            conn.close().await.ok();
            return Ok(());
        }
        Ok(Err(e)) => connect_cause(&e),
        Err(_) => format!("no answer within {} s (the wrong host, or a firewall?)", CONNECT_TIMEOUT.as_secs()),
    };
    Err(StoreError::Open(format!("cannot connect to PostgreSQL at {at}: {why}")))
}

/// What went wrong with a connection, in the words an operator acts on (never the server's
/// source lines, never a password).
fn connect_cause(e: &sqlx::Error) -> String {
    match e {
        sqlx::Error::Database(db) => db.message().to_string(),
        sqlx::Error::Io(io) if io.kind() == std::io::ErrorKind::ConnectionRefused => {
            "connection refused (is the server running, and listening on this port?)".into()
        }
        // rustls' refusals of the server's certificate reach us as I/O errors.
        sqlx::Error::Io(io) if io.to_string().contains("certificate") => {
            format!(
                "TLS failed: {io} (is sslrootcert the CA that signed the server's certificate, and the host its name?)"
            )
        }
        sqlx::Error::Io(io) => io.to_string(),
        sqlx::Error::Tls(t) => format!("TLS failed: {t}"),
        sqlx::Error::Configuration(c) => format!("the database URL: {c}"),
        other => other.to_string(),
    }
}

/// A pool on `url`, after one probe that tells why a connection cannot be made.
async fn pool(url: &str, max_connections: u32, acquire: Duration) -> Result<PgPool, StoreError> {
    let opts = connect_options(url)?;
    probe(&opts).await?;
    PgPoolOptions::new()
        .max_connections(max_connections)
        .acquire_timeout(acquire)
        .connect_with(opts)
        .await
        .map_err(|e| StoreError::Open(format!("PostgreSQL at {}: {}", redacted(url), connect_cause(&e))))
}

fn connect_options(url: &str) -> Result<PgConnectOptions, StoreError> {
    let opts = PgConnectOptions::from_str(url).map_err(|e| StoreError::Open(format!("database URL: {e}")))?;
    Ok(opts.options([("synchronous_commit", "on")]).log_statements(tracing::log::LevelFilter::Off))
}

/// The URL without its password, for the operator.
fn redacted(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(s), Some(at)) if at > s => {
            let creds = &url[s + 3..at];
            let user = creds.split(':').next().unwrap_or("");
            format!("{}{user}@{}", &url[..s + 3], &url[at + 1..])
        }
        _ => url.to_string(),
    }
}

impl PgStore {
    /// Runs the migrations (as the owner role: `glycemic-cds migrate`); returns those it
    /// applied, as `0002 replay ids`.
    pub async fn migrate(url: &str) -> Result<Vec<String>, StoreError> {
        let pool = pool(url, 1, CONNECT_TIMEOUT).await?;
        let before: Vec<i64> = sqlx::query_scalar("SELECT version FROM _sqlx_migrations WHERE success")
            .fetch_all(&pool)
            .await
            .unwrap_or_default();
        let migrator = sqlx::migrate!("./migrations/postgres");
        migrator.run(&pool).await?;
        pool.close().await;
        Ok(super::newly_applied(&migrator, &before))
    }

    /// Connects and starts this replica's writer; refuses a database whose schema is not this
    /// version's (run `glycemic-cds migrate` first).
    pub async fn open(url: &str) -> Result<(PgStore, tokio::task::JoinHandle<()>), StoreError> {
        let pool = pool(url, 8, Duration::from_secs(3)).await?;
        let migrator = sqlx::migrate!("./migrations/postgres");
        let latest = migrator.iter().map(|m| m.version).max().unwrap_or(0);
        let applied: Option<i64> = sqlx::query_scalar("SELECT MAX(version) FROM _sqlx_migrations WHERE success")
            .fetch_one(&pool)
            .await
            .unwrap_or(None);
        if applied != Some(latest) {
            return Err(StoreError::Open(format!(
                "PostgreSQL at {}: the schema is at version {} but this build needs {latest}; run `glycemic-cds migrate --database URL` as the owner role",
                redacted(url),
                applied.map_or("none".to_string(), |v| v.to_string())
            )));
        }
        let (tx, rx) = mpsc::channel(QUEUE);
        let handle = tokio::spawn(writer(pool.clone(), rx));
        let last_sweep_s = std::sync::Arc::new(std::sync::atomic::AtomicI64::new(0));
        Ok((PgStore { pool, writer: tx, location: redacted(url), last_sweep_s }, handle))
    }
}

impl AuditStore for PgStore {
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
            Ok(sqlx::query_as::<_, StoredRecord>(select_records!("WHERE record_id = $1"))
                .bind(record_id)
                .fetch_optional(&self.pool)
                .await?)
        })
    }

    fn find_idempotent<'a>(
        &'a self,
        key_id: &'a str,
        idempotency_key: &'a str,
    ) -> BoxFuture<'a, Result<Option<StoredRecord>, StoreError>> {
        Box::pin(async move {
            Ok(sqlx::query_as::<_, StoredRecord>(select_records!("WHERE key_id = $1 AND idempotency_key = $2"))
                .bind(key_id)
                .bind(idempotency_key)
                .fetch_optional(&self.pool)
                .await?)
        })
    }

    fn feedback_for<'a>(&'a self, recommendation_id: &'a str) -> BoxFuture<'a, Result<Vec<StoredRecord>, StoreError>> {
        Box::pin(async move {
            Ok(sqlx::query_as::<_, StoredRecord>(select_records!(
                "WHERE recommendation_id = $1 AND kind = 'feedback' ORDER BY seq"
            ))
            .bind(recommendation_id)
            .fetch_all(&self.pool)
            .await?)
        })
    }

    fn feedback_for_all<'a>(
        &'a self,
        recommendation_ids: &'a [String],
    ) -> BoxFuture<'a, Result<Vec<StoredRecord>, StoreError>> {
        Box::pin(async move {
            Ok(sqlx::query_as::<_, StoredRecord>(select_records!(
                "WHERE kind = 'feedback' AND recommendation_id = ANY($1) ORDER BY seq"
            ))
            .bind(recommendation_ids)
            .fetch_all(&self.pool)
            .await?)
        })
    }

    fn list<'a>(&'a self, f: &'a ListFilter) -> BoxFuture<'a, Result<Vec<StoredRecord>, StoreError>> {
        Box::pin(async move {
            Ok(sqlx::query_as::<_, StoredRecord>(concat!(
                "SELECT seq, kind, record_id, recommendation_id, created_at, content, hash, request_sha256 FROM audit_log ",
                list_where!(),
                " AND ($6::bigint IS NULL OR seq < $6) ORDER BY seq DESC LIMIT $7"
            ))
            .bind(&f.patient_id)
            .bind(f.from_ms)
            .bind(f.to_ms)
            .bind(&f.protocol)
            .bind(f.outcome.map(|o| o.as_str()))
            .bind(f.before_seq)
            .bind(f.limit)
            .fetch_all(&self.pool)
            .await?)
        })
    }

    fn chain_rows(&self, after: i64, limit: i64) -> BoxFuture<'_, Result<Vec<ChainRow>, StoreError>> {
        Box::pin(async move {
            let rows = sqlx::query(
                "SELECT seq, record_id, content, prev_hash, hash FROM audit_log WHERE seq > $1 ORDER BY seq LIMIT $2",
            )
            .bind(after)
            .bind(limit)
            .fetch_all(&self.pool)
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
        Box::pin(async move { sqlx::query("SELECT 1").execute(&self.pool).await.is_ok() && !self.writer.is_closed() })
    }

    fn count(&self) -> BoxFuture<'_, Result<i64, StoreError>> {
        Box::pin(async move { Ok(sqlx::query_scalar("SELECT COUNT(*) FROM audit_log").fetch_one(&self.pool).await?) })
    }

    fn keys(&self) -> BoxFuture<'_, Result<Vec<StoredKey>, StoreError>> {
        Box::pin(async move {
            let rows =
                sqlx::query(concat!("SELECT ", key_columns!(), " FROM api_keys k")).fetch_all(&self.pool).await?;
            let mut out = Vec::with_capacity(rows.len());
            for r in &rows {
                out.extend(key_of(r)?);
            }
            Ok(out)
        })
    }

    fn key<'a>(&'a self, id: &'a str) -> BoxFuture<'a, Result<Option<StoredKey>, StoreError>> {
        Box::pin(async move {
            let row = sqlx::query(concat!("SELECT ", key_columns!(), " FROM api_keys k WHERE k.id = $1"))
                .bind(id)
                .fetch_optional(&self.pool)
                .await?;
            Ok(match row {
                Some(r) => key_of(&r)?,
                None => None,
            })
        })
    }

    fn add_keys<'a>(&'a self, keys: &'a [StoredKey], created_at: &'a str) -> BoxFuture<'a, Result<(), StoreError>> {
        Box::pin(async move {
            let mut tx = self.pool.begin().await?;
            for k in keys {
                sqlx::query(
                    "INSERT INTO api_keys (id, role, secret_sha256, created_at, user_label, expires_at) VALUES ($1, $2, $3, $4, $5, $6)",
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
            let done = sqlx::query("UPDATE api_keys SET revoked_at = $2 WHERE id = $1 AND revoked_at IS NULL")
                .bind(id)
                .bind(at)
                .execute(&self.pool)
                .await?;
            Ok(done.rows_affected() == 1)
        })
    }

    fn outcome_counts<'a>(&'a self, f: &'a ListFilter) -> BoxFuture<'a, Result<Vec<OutcomeCount>, StoreError>> {
        Box::pin(async move {
            let rows = sqlx::query(concat!(
                "SELECT protocol, ",
                current_outcome!(),
                " AS outcome, COUNT(*) AS n FROM audit_log ",
                list_where!(),
                " GROUP BY 1, 2 ORDER BY 1, 2"
            ))
            .bind(&f.patient_id)
            .bind(f.from_ms)
            .bind(f.to_ms)
            .bind(&f.protocol)
            .bind(f.outcome.map(|o| o.as_str()))
            .fetch_all(&self.pool)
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
                "INSERT INTO ui_sessions (id_sha256, key_id, created_at_ms, last_seen_ms, expires_at_ms) VALUES ($1, $2, $3, $3, $4)",
            )
            .bind(id_sha256)
            .bind(key_id)
            .bind(now_ms)
            .bind(expires_at_ms)
            .execute(&self.pool)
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
                 FROM ui_sessions s JOIN api_keys k ON k.id = s.key_id WHERE s.id_sha256 = $1"
            ))
            .bind(id_sha256)
            .fetch_optional(&self.pool)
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
            sqlx::query("UPDATE ui_sessions SET ended_at_ms = $2 WHERE id_sha256 = $1 AND ended_at_ms IS NULL")
                .bind(id_sha256)
                .bind(now_ms)
                .execute(&self.pool)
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
            // Straight to the pool, not the writer: a claim needs no chain lock, and the
            // primary key orders claims from every replica.
            use std::sync::atomic::Ordering;
            let last = self.last_sweep_s.load(Ordering::Relaxed);
            if now_s - last >= FORGET_CLAIMS_EVERY_S
                && self.last_sweep_s.compare_exchange(last, now_s, Ordering::Relaxed, Ordering::Relaxed).is_ok()
            {
                sqlx::query("DELETE FROM cds_replay WHERE expires_at_s < $1").bind(now_s).execute(&self.pool).await?;
            }
            Ok(claim(&self.pool, id_sha256, until_s, now_s).await?)
        })
    }

    fn access_log<'a>(&'a self, f: &'a AccessFilter) -> BoxFuture<'a, Result<Vec<AccessRow>, StoreError>> {
        Box::pin(async move {
            let rows = sqlx::query(
                "SELECT seq, at, key_id, user_label, action, target FROM access_log
                 WHERE ($1::text IS NULL OR key_id = $1) AND ($2::text IS NULL OR action = $2) AND ($3::bigint IS NULL OR seq < $3)
                 ORDER BY seq DESC LIMIT $4",
            )
            .bind(&f.key_id)
            .bind(&f.action)
            .bind(f.before_seq)
            .bind(f.limit)
            .fetch_all(&self.pool)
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
        self.location.clone()
    }

    fn created(&self) -> bool {
        false
    }
}

/// The writer task: group commits, each under the chain lock, until every sender is gone.
async fn writer(pool: PgPool, mut rx: mpsc::Receiver<Job>) {
    let mut batch = Vec::with_capacity(MAX_BATCH);
    while let Some(first) = rx.recv().await {
        batch.push(first);
        while batch.len() < MAX_BATCH {
            match rx.try_recv() {
                Ok(job) => batch.push(job),
                Err(_) => break,
            }
        }
        match write_batch(&pool, &batch).await {
            Ok(outcomes) => {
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
            }
        }
    }
}

async fn write_batch(pool: &PgPool, batch: &[Job]) -> Result<Vec<Outcome>, sqlx::Error> {
    let mut tx: Transaction<'_, Postgres> = pool.begin().await?;
    sqlx::query("SELECT pg_advisory_xact_lock($1)").bind(CHAIN_LOCK).execute(&mut *tx).await?;
    // The head under the lock: another replica may have appended since this one last did.
    let head: Option<(i64, String)> =
        sqlx::query_as("SELECT seq, hash FROM audit_log ORDER BY seq DESC LIMIT 1").fetch_optional(&mut *tx).await?;
    let (mut seq, mut prev) = head.unwrap_or((0, GENESIS.to_string()));
    let mut outcomes = Vec::with_capacity(batch.len());
    for job in batch {
        let r = match &job.work {
            Work::Record(r) => r,
            Work::Access { entry: e, session_sha256, now_ms } => {
                sqlx::query(
                    "INSERT INTO access_log (at, key_id, user_label, action, target) VALUES ($1, $2, $3, $4, $5)",
                )
                .bind(&e.at)
                .bind(&e.key_id)
                .bind(&e.user)
                .bind(&e.action)
                .bind(&e.target)
                .execute(&mut *tx)
                .await?;
                if let Some(s) = session_sha256 {
                    sqlx::query("UPDATE ui_sessions SET last_seen_ms = $2 WHERE id_sha256 = $1")
                        .bind(s)
                        .bind(now_ms)
                        .execute(&mut *tx)
                        .await?;
                }
                outcomes.push(Outcome::Written);
                continue;
            }
            // Not queued on PostgreSQL (see `claim_once`), but handled the same way if it is.
            Work::Claim { id_sha256, until_s, now_s } => {
                claim(&mut *tx, id_sha256, *until_s, *now_s).await?;
                outcomes.push(Outcome::Written);
                continue;
            }
        };
        if let Some(key) = &r.idempotency_key {
            let existing =
                sqlx::query_as::<_, StoredRecord>(select_records!("WHERE key_id = $1 AND idempotency_key = $2"))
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
                "SELECT record_id FROM audit_log WHERE recommendation_id = $1 AND kind = 'feedback' ORDER BY seq DESC LIMIT 1",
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
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15)",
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
    tx.commit().await?;
    Ok(outcomes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_location_never_shows_the_password() {
        assert_eq!(redacted("postgres://app:s3cret@db.example:5432/gcds"), "postgres://app@db.example:5432/gcds");
        assert_eq!(redacted("postgres://db.example/gcds"), "postgres://db.example/gcds");
    }
}
