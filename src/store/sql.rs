//! The one SQL store: every statement, row type and the group-commit writer, for both backends.
//!
//! Each statement is written once with `$N` placeholders, which SQLite and PostgreSQL both bind
//! by number, and without casts (sqlx tells PostgreSQL each parameter's type, so `$2 IS NULL`
//! needs none). What the backends do differently is small and named here:
//!
//! - [`ReadPool::feedback_for_all`]: matching a column against a JSON array of strings;
//! - [`WriteConn::begin`]: how a batch takes the chain (SQLite's write lock, `BEGIN IMMEDIATE`,
//!   on the one writer connection; PostgreSQL's advisory lock [`CHAIN_LOCK`], shared by every
//!   replica);
//! - [`SqlStore::claim_once`]: SQLite decides one-time claims in memory (one process owns the
//!   file) and stores them through the writer; PostgreSQL decides each one by a statement on the
//!   primary key (replicas share the table).
//!
//! The backend files (`sqlite.rs`, `postgres.rs`) only connect, migrate and start the writer.

use std::sync::Arc;
use std::sync::atomic::{AtomicI64, Ordering};

use sqlx::postgres::PgRow;
use sqlx::sqlite::SqliteRow;
use sqlx::{Connection, FromRow, PgConnection, PgPool, Postgres, Sqlite, SqliteConnection, SqlitePool};
use tokio::sync::mpsc;

use super::content;
use super::{
    AccessEntry, AccessFilter, AccessLog, AccessRow, Appended, AuditLog, FeedbackOutcome, KeyStore, ListFilter,
    NewRecord, OutcomeCount, Precondition, ReplayGuard, SessionStore, StoreError, StoredRecord, StoredSession,
    VerificationRow,
};
use crate::chain::{self, ChainRow, GENESIS};
use crate::keys::StoredKey;

/// The advisory lock that orders every append on PostgreSQL (an arbitrary constant: "gcds").
pub const CHAIN_LOCK: i64 = 0x6763_6473;
/// Most writes committed in one transaction.
pub const MAX_BATCH: usize = 512;
/// Writes waiting for the writer before callers queue.
pub(crate) const QUEUE: usize = 4096;
/// Seconds between two sweeps of the expired one-time claims from the database (each SQLite
/// writer and each PostgreSQL replica).
pub(crate) const FORGET_CLAIMS_EVERY_S: i64 = 60;

// ----------------------------------------------------------------------------------------------
// Statements

/// A query over the columns of [`StoredRecord`]: `select_records!("WHERE ...")`, so that every
/// reader selects the same columns in the same order.
macro_rules! select_records {
    ($tail:literal) => {
        concat!(
            "SELECT seq, kind, record_id, recommendation_id, created_at, content, content_zstd, hash, request_sha256 FROM audit_log ",
            $tail
        )
    };
}

/// The outcome of a recommendation row's current (latest) feedback, `NULL` without feedback.
macro_rules! current_outcome {
    () => {
        "(SELECT f.outcome FROM audit_log f WHERE f.recommendation_id = audit_log.record_id AND f.kind = 'feedback' ORDER BY f.seq DESC LIMIT 1)"
    };
}

/// The filter of [`ListFilter`] over recommendation rows, parameters `$1` to `$5`. The patient
/// and time clauses are written out by which are given (`patient_id = $1`, or `$1 IS NULL`; a
/// range on the decision time, or `$2 IS NULL AND $3 IS NULL`) so that a patient's list and a
/// time range use their indexes, which SQLite does not for `($1 IS NULL OR patient_id = $1)`.
macro_rules! list_where {
    ($patient:expr, $time:expr) => {
        concat!(
            "WHERE kind = 'recommendation' AND ",
            $patient,
            " AND ",
            $time,
            " AND ($4 IS NULL OR protocol = $4) AND ($5 IS NULL OR ($5 = 'none' AND ",
            current_outcome!(),
            " IS NULL) OR ",
            current_outcome!(),
            " = $5)"
        )
    };
}

/// The time clause of a list with a range (either end may be open).
macro_rules! time_range {
    () => {
        "decision_time_ms >= COALESCE($2, -9223372036854775807) AND decision_time_ms < COALESCE($3, 9223372036854775807)"
    };
}

/// The four lists and counts, by whether a patient and a time range are given.
macro_rules! by_patient_and_time {
    ($make:ident, $f:expr) => {
        match ($f.patient_id.is_some(), $f.from_ms.is_some() || $f.to_ms.is_some()) {
            (true, true) => $make!("patient_id = $1", time_range!()),
            (true, false) => $make!("patient_id = $1", "$2 IS NULL AND $3 IS NULL"),
            (false, true) => $make!("$1 IS NULL", time_range!()),
            (false, false) => $make!("$1 IS NULL", "$2 IS NULL AND $3 IS NULL"),
        }
    };
}

/// A time range of every patient's list, as a range on the key. Neither SQLite nor PostgreSQL
/// knows that the sequence follows the decision time, so each chose badly by what the range
/// was: walking the key back from the newest record through every newer one for an old day
/// (PostgreSQL: 193 ms at 375,000 records against 3 ms at 10,000), or reading every record of
/// a wide range from the time index to sort them (SQLite: 7 s for a year at 1,000,000). So the
/// range's first and last sequence numbers come from the time index alone (`seq + 0` keeps
/// PostgreSQL from answering MAX by walking the key), the key is read back between them, and
/// the time is checked on the rows as `+decision_time_ms`, which no index answers, so that the
/// planner takes that walk.
macro_rules! seq_range_of_time {
    () => {
        // Inside each subquery the unqualified columns are the subquery's own rows.
        concat!(
            "seq <= (SELECT MAX(seq + 0) FROM audit_log WHERE kind = 'recommendation' AND ",
            time_range!(),
            " AND seq < COALESCE($6, 9223372036854775807)) AND seq >= (SELECT MIN(seq + 0) FROM audit_log WHERE kind = 'recommendation' AND ",
            time_range!(),
            ")"
        )
    };
}

macro_rules! list {
    ("$1 IS NULL", time_range!()) => {
        concat!(
            select_records!(""),
            list_where!(
                "$1 IS NULL",
                "+decision_time_ms >= COALESCE($2, -9223372036854775807) AND +decision_time_ms < COALESCE($3, 9223372036854775807)"
            ),
            " AND ",
            seq_range_of_time!(),
            " ORDER BY seq DESC LIMIT $7"
        )
    };
    ($patient:expr, $time:expr) => {
        concat!(
            select_records!(""),
            list_where!($patient, $time),
            // A range on the key, not `($6 IS NULL OR seq < $6)`, which SQLite cannot use: a deep
            // cursor would scan every newer row.
            " AND seq < COALESCE($6, 9223372036854775807) ORDER BY seq DESC LIMIT $7"
        )
    };
}

macro_rules! counts {
    ($patient:expr, $time:expr) => {
        concat!(
            "SELECT COALESCE(protocol, '') AS protocol, ",
            current_outcome!(),
            " AS outcome, COUNT(*) AS count FROM audit_log ",
            list_where!($patient, $time),
            " GROUP BY 1, 2 ORDER BY 1, 2"
        )
    };
}

/// A key's columns (table alias `k`), as [`StoredKey`] reads them.
macro_rules! key_columns {
    () => {
        "k.id, k.role, k.secret_sha256, k.user_label, k.created_at, k.expires_at, k.revoked_at"
    };
}

const RECORD_BY_ID: &str = select_records!("WHERE record_id = $1");
const RECORD_BY_IDEMPOTENCY_KEY: &str = select_records!("WHERE key_id = $1 AND idempotency_key = $2");
const FEEDBACK_FOR: &str = select_records!("WHERE recommendation_id = $1 AND kind = 'feedback' ORDER BY seq");
const LATEST_FEEDBACK: &str =
    "SELECT record_id FROM audit_log WHERE recommendation_id = $1 AND kind = 'feedback' ORDER BY seq DESC LIMIT 1";
const CHAIN_ROWS: &str = "SELECT seq, kind, record_id, outcome, recommendation_id, patient_id, protocol, decision_time_ms,
    created_at, key_id, request_id, idempotency_key, content, content_zstd, prev_hash, hash FROM audit_log WHERE seq > $1 ORDER BY seq LIMIT $2";
const HEAD: &str = "SELECT seq, hash FROM audit_log ORDER BY seq DESC LIMIT 1";
const LAST_VERIFICATION: &str =
    "SELECT at_ms, full_chain, ok, records, head, broken FROM audit_verifications ORDER BY seq DESC LIMIT 1";
const INSERT_VERIFICATION: &str =
    "INSERT INTO audit_verifications (at_ms, full_chain, ok, records, head, broken) VALUES ($1, $2, $3, $4, $5, $6)";
const COUNT: &str = "SELECT COUNT(*) FROM audit_log";
const INSERT_RECORD: &str = "INSERT INTO audit_log (seq, kind, record_id, recommendation_id, patient_id, protocol,
    decision_time_ms, outcome, created_at, key_id, request_id, idempotency_key, request_sha256, content, prev_hash, hash,
    content_zstd) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15, $16, $17)";
const KEYS: &str = concat!("SELECT ", key_columns!(), " FROM api_keys k");
const KEY: &str = concat!("SELECT ", key_columns!(), " FROM api_keys k WHERE k.id = $1");
const INSERT_KEY: &str = "INSERT INTO api_keys (id, role, secret_sha256, created_at, user_label, expires_at)
    VALUES ($1, $2, $3, $4, $5, $6)";
const REVOKE_KEY: &str = "UPDATE api_keys SET revoked_at = $2 WHERE id = $1 AND revoked_at IS NULL";
const INSERT_SESSION: &str = "INSERT INTO ui_sessions (id_sha256, key_id, created_at_ms, last_seen_ms, expires_at_ms)
    VALUES ($1, $2, $3, $3, $4)";
const SESSION: &str = concat!(
    "SELECT ",
    key_columns!(),
    ", s.created_at_ms, s.last_seen_ms, s.expires_at_ms, s.ended_at_ms
     FROM ui_sessions s JOIN api_keys k ON k.id = s.key_id WHERE s.id_sha256 = $1"
);
const END_SESSION: &str = "UPDATE ui_sessions SET ended_at_ms = $2 WHERE id_sha256 = $1 AND ended_at_ms IS NULL";
const SEEN_SESSION: &str = "UPDATE ui_sessions SET last_seen_ms = $2 WHERE id_sha256 = $1";
const INSERT_ACCESS: &str = "INSERT INTO access_log (at, key_id, user_label, action, target, patient_id, at_ms)
    VALUES ($1, $2, $3, $4, $5, $6, $7)";
/// The access log's filters, written out by which of key and patient is given, so that each
/// uses its index (`(key_id, seq)`, `(patient_id, seq)`) as the list of records does.
macro_rules! access_log {
    ($who:literal) => {
        concat!(
            "SELECT seq, at, key_id, user_label, action, target, patient_id FROM access_log WHERE ",
            $who,
            " AND ($3 IS NULL OR action = $3) AND seq < COALESCE($4, 9223372036854775807) AND ($5 IS NULL OR at_ms >= $5)
             AND ($6 IS NULL OR at_ms < $6) ORDER BY seq DESC LIMIT $7"
        )
    };
}
/// Claims a one-time id, or finds it live: one statement, so concurrent claims are decided by
/// the primary key (a stale claim is replaced, a live one refuses).
const CLAIM: &str = "INSERT INTO cds_replay (id_sha256, expires_at_s) VALUES ($1, $2)
    ON CONFLICT (id_sha256) DO UPDATE SET expires_at_s = excluded.expires_at_s WHERE cds_replay.expires_at_s < $3";
const FORGET_CLAIMS: &str = "DELETE FROM cds_replay WHERE expires_at_s < $1";
pub(crate) const LIVE_CLAIMS: &str = "SELECT id_sha256, expires_at_s FROM cds_replay WHERE expires_at_s >= $1";
pub(crate) const APPLIED_MIGRATIONS: &str = "SELECT version FROM _sqlx_migrations WHERE success";

// ----------------------------------------------------------------------------------------------
// Running statements

/// One bound parameter: the columns hold text and integers, and the compressed content bytes.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Arg<'a> {
    Text(Option<&'a str>),
    Int(Option<i64>),
    Bytes(Option<&'a [u8]>),
}

macro_rules! arg_from {
    ($($t:ty => |$v:ident| $e:expr),* $(,)?) => {
        $(impl<'a> From<$t> for Arg<'a> {
            fn from($v: $t) -> Self { $e }
        })*
    };
}

arg_from! {
    &'a str => |s| Arg::Text(Some(s)),
    &'a String => |s| Arg::Text(Some(s)),
    Option<&'a str> => |s| Arg::Text(s),
    &'a Option<String> => |s| Arg::Text(s.as_deref()),
    i64 => |i| Arg::Int(Some(i)),
    Option<i64> => |i| Arg::Int(i),
    Option<&'a [u8]> => |b| Arg::Bytes(b),
}

/// The parameters of a statement, in the order of their numbers.
macro_rules! args {
    ($($a:expr),* $(,)?) => {
        &[$(Arg::from($a)),*]
    };
}

/// Binds `args` to a query of either backend.
macro_rules! bound {
    ($query:expr, $args:expr) => {{
        let mut q = $query;
        for a in $args {
            q = match *a {
                Arg::Text(t) => q.bind(t),
                Arg::Int(i) => q.bind(i),
                Arg::Bytes(b) => q.bind(b),
            };
        }
        q
    }};
}

/// A row type both backends decode (derived with `FromRow`).
pub(crate) trait Decoded: for<'r> FromRow<'r, SqliteRow> + for<'r> FromRow<'r, PgRow> + Send + Unpin {}
impl<T> Decoded for T where T: for<'r> FromRow<'r, SqliteRow> + for<'r> FromRow<'r, PgRow> + Send + Unpin {}

/// A record row as stored: [`StoredRecord`] and the compressed content, if the record keeps it
/// so ([`content`]).
#[derive(sqlx::FromRow)]
struct StoredRow {
    #[sqlx(flatten)]
    record: StoredRecord,
    content_zstd: Option<Vec<u8>>,
}

impl StoredRow {
    /// The record with its canonical content; an error naming the record when it cannot be read.
    fn inflate(self) -> Result<StoredRecord, StoreError> {
        let StoredRow { mut record, content_zstd } = self;
        let text = std::mem::take(&mut record.content);
        record.content = content::canonical(record.seq, text, content_zstd.as_deref())
            .map_err(|e| StoreError::Unreadable(format!("record {}: {e}", record.seq)))?;
        Ok(record)
    }
}

fn inflate_one(row: Option<StoredRow>) -> Result<Option<StoredRecord>, StoreError> {
    row.map(StoredRow::inflate).transpose()
}

fn inflate_all(rows: Vec<StoredRow>) -> Result<Vec<StoredRecord>, StoreError> {
    rows.into_iter().map(StoredRow::inflate).collect()
}

/// A chain row as stored, with the compressed content if any.
#[derive(sqlx::FromRow)]
struct StoredChainRow {
    #[sqlx(flatten)]
    row: ChainRow,
    content_zstd: Option<Vec<u8>>,
}

impl StoredChainRow {
    /// The row with its canonical content. Content that cannot be read is left as its words,
    /// which no hash matches: the verifier reports the row as broken, naming its sequence.
    fn inflate(self) -> ChainRow {
        let StoredChainRow { mut row, content_zstd } = self;
        let text = std::mem::take(&mut row.content);
        row.content = content::canonical(row.seq, text, content_zstd.as_deref()).unwrap_or_else(|e| e);
        row
    }
}

/// Where a statement runs: a read pool, or the writer's transaction.
pub(crate) enum Db<'e> {
    SqlitePool(&'e SqlitePool),
    Sqlite(&'e mut SqliteConnection),
    PgPool(&'e PgPool),
    Postgres(&'e mut PgConnection),
}

/// Makes a query by `$make` (`query_as<T>` or `query`), binds `$args` and runs it by `$run` on
/// any [`Db`] (then `$then` on its result).
macro_rules! on_db {
    ($db:expr, $sql:expr, $args:expr, $make:ident $(<$t:ty>)?, $run:ident $(, $then:ident)?) => {
        match $db {
            Db::SqlitePool(e) => bound!(sqlx::$make::<Sqlite $(, $t)?>($sql), $args).$run(e).await$(?.$then())?,
            Db::Sqlite(e) => bound!(sqlx::$make::<Sqlite $(, $t)?>($sql), $args).$run(e).await$(?.$then())?,
            Db::PgPool(e) => bound!(sqlx::$make::<Postgres $(, $t)?>($sql), $args).$run(e).await$(?.$then())?,
            Db::Postgres(e) => bound!(sqlx::$make::<Postgres $(, $t)?>($sql), $args).$run(e).await$(?.$then())?,
        }
    };
}

impl Db<'_> {
    /// Every row.
    pub(crate) async fn all<T: Decoded>(self, sql: &'static str, args: &[Arg<'_>]) -> Result<Vec<T>, sqlx::Error> {
        on_db!(self, sql, args, query_as<T>, fetch_all)
    }

    /// The first row, if any.
    pub(crate) async fn optional<T: Decoded>(self, sql: &'static str, args: &[Arg<'_>]) -> sqlx::Result<Option<T>> {
        on_db!(self, sql, args, query_as<T>, fetch_optional)
    }

    /// Runs a statement; the rows it changed.
    pub(crate) async fn execute(self, sql: &'static str, args: &[Arg<'_>]) -> Result<u64, sqlx::Error> {
        Ok(on_db!(self, sql, args, query, execute, rows_affected))
    }
}

/// The read side: a pool of either backend.
#[derive(Debug, Clone)]
pub(crate) enum ReadPool {
    Sqlite(SqlitePool),
    Postgres(PgPool),
}

impl ReadPool {
    fn db(&self) -> Db<'_> {
        match self {
            ReadPool::Sqlite(p) => Db::SqlitePool(p),
            ReadPool::Postgres(p) => Db::PgPool(p),
        }
    }

    /// The one statement the dialects write differently: feedback on any recommendation in
    /// `$1`, a JSON array of ids, oldest first.
    fn feedback_for_all(&self) -> &'static str {
        match self {
            ReadPool::Sqlite(_) => select_records!(
                "WHERE kind = 'feedback' AND recommendation_id IN (SELECT value FROM json_each($1)) ORDER BY seq"
            ),
            ReadPool::Postgres(_) => select_records!(
                "WHERE kind = 'feedback' AND recommendation_id IN (SELECT json_array_elements_text($1::json)) ORDER BY seq"
            ),
        }
    }
}

// ----------------------------------------------------------------------------------------------
// The store

/// What differs between the backends once connected.
#[derive(Debug)]
pub(crate) enum Place {
    /// A SQLite file, owned by this process.
    Sqlite {
        /// The file, absolute.
        path: std::path::PathBuf,
        /// True when opening created it.
        created: bool,
        /// The live one-time claims with their expiry (Unix s). One process owns the file, so
        /// this map decides; each claim is also queued to the writer (not awaited), which
        /// stores it before any record queued after it, and the map is reloaded on open.
        claims: std::sync::Mutex<Claims>,
    },
    /// A PostgreSQL database shared by replicas.
    Postgres {
        /// The URL without its password.
        location: String,
        /// When this replica last forgot the expired claims.
        sweep: Sweep,
    },
}

/// Live one-time claims (SQLite), and how many were made since expired ones were last swept.
#[derive(Debug, Default)]
pub(crate) struct Claims {
    until: std::collections::HashMap<String, i64>,
    since_sweep: usize,
}

/// Claims made between two sweeps of the expired ones from memory.
const CLAIMS_BETWEEN_SWEEPS: usize = 1024;

impl Claims {
    /// The claims live when the store opens.
    pub(crate) fn live(claims: Vec<(String, i64)>) -> Claims {
        Claims { until: claims.into_iter().collect(), since_sweep: 0 }
    }

    /// Claims `id` until `until_s`: false while an earlier claim of it is live at `now_s`.
    fn claim(&mut self, id: &str, until_s: i64, now_s: i64) -> bool {
        if self.until.get(id).is_some_and(|&until| until >= now_s) {
            return false;
        }
        self.since_sweep += 1;
        if self.since_sweep >= CLAIMS_BETWEEN_SWEEPS {
            self.until.retain(|_, until| *until >= now_s);
            self.since_sweep = 0;
        }
        self.until.insert(id.to_string(), until_s);
        true
    }
}

/// At most one sweep of expired claims per [`FORGET_CLAIMS_EVERY_S`].
#[derive(Debug)]
pub(crate) struct Sweep(AtomicI64);

impl Default for Sweep {
    fn default() -> Self {
        Sweep(AtomicI64::new(i64::MIN))
    }
}

impl Sweep {
    /// True (once) when a sweep is due at `now_s`.
    fn due(&self, now_s: i64) -> bool {
        let last = self.0.load(Ordering::Relaxed);
        now_s.saturating_sub(last) >= FORGET_CLAIMS_EVERY_S
            && self.0.compare_exchange(last, now_s, Ordering::Relaxed, Ordering::Relaxed).is_ok()
    }
}

/// The writer's figures for `/metrics` (each clone counts into the same values).
#[derive(Debug, Clone)]
pub struct WriterMetrics {
    /// Group commits.
    pub batches: prometheus_client::metrics::counter::Counter,
    /// Writes committed (records, access-log lines, claims).
    pub writes: prometheus_client::metrics::counter::Counter,
    /// How long a group commit took, from its first write to its commit (s).
    pub batch_seconds: prometheus_client::metrics::histogram::Histogram,
}

impl Default for WriterMetrics {
    fn default() -> Self {
        WriterMetrics {
            batches: Default::default(),
            writes: Default::default(),
            batch_seconds: prometheus_client::metrics::histogram::Histogram::new(
                prometheus_client::metrics::histogram::exponential_buckets(0.0005, 2.0, 14),
            ),
        }
    }
}

/// The audit store on either backend: a read pool, the writer's queue, and what differs.
#[derive(Debug, Clone)]
pub struct SqlStore {
    read: ReadPool,
    writer: mpsc::Sender<Job>,
    place: Arc<Place>,
    metrics: WriterMetrics,
    /// Whether new records keep their content compressed ([`super::content`]).
    compress: Arc<std::sync::atomic::AtomicBool>,
}

impl SqlStore {
    /// Starts the writer on `conn` and makes the store; the handle ends once every clone of the
    /// store is dropped and the queue is drained.
    pub(crate) fn start(read: ReadPool, conn: WriteConn, place: Place) -> (SqlStore, tokio::task::JoinHandle<()>) {
        let (tx, rx) = mpsc::channel(QUEUE);
        let metrics = WriterMetrics::default();
        let handle = tokio::spawn(writer(conn, rx, metrics.clone()));
        let compress = Arc::new(std::sync::atomic::AtomicBool::new(false));
        (SqlStore { read, writer: tx, place: Arc::new(place), metrics, compress }, handle)
    }

    /// Whether records appended from now on keep their content compressed (zstd; the hash and
    /// every reader still see the canonical text). Records already stored stay as they are.
    pub fn compress_content(&self, on: bool) {
        self.compress.store(on, Ordering::Relaxed);
    }

    /// The writer's figures.
    pub fn writer_metrics(&self) -> WriterMetrics {
        self.metrics.clone()
    }

    /// Writes waiting for the writer now.
    pub fn writer_queue(&self) -> usize {
        self.writer.max_capacity() - self.writer.capacity()
    }

    /// The database's size on disk (bytes): the SQLite file and its write-ahead log, or what
    /// PostgreSQL reports for the database.
    pub async fn database_bytes(&self) -> Result<i64, StoreError> {
        match &*self.place {
            Place::Sqlite { path, .. } => {
                let mut wal = path.clone().into_os_string();
                wal.push("-wal");
                let size = |p: &std::path::Path| std::fs::metadata(p).map_or(0, |m| m.len() as i64);
                Ok(size(path) + size(std::path::Path::new(&wal)))
            }
            Place::Postgres { .. } => {
                let (n,): (i64,) = self
                    .read
                    .db()
                    .optional("SELECT pg_database_size(current_database())", args![])
                    .await?
                    .unwrap_or((0,));
                Ok(n)
            }
        }
    }

    async fn queue(&self, work: Work) -> Result<Written, StoreError> {
        let (reply, answer) = tokio::sync::oneshot::channel();
        self.writer.send(Job { work, reply }).await.map_err(|_| StoreError::WriterGone)?;
        match answer.await {
            Ok(Ok(written)) => Ok(written),
            Ok(Err(e)) => Err(StoreError::BatchFailed(e)),
            Err(_) => Err(StoreError::WriterGone),
        }
    }

    /// True when the database answers and the writer runs.
    pub async fn ready(&self) -> bool {
        self.read.db().execute("SELECT 1", args![]).await.is_ok() && !self.writer.is_closed()
    }

    /// Where the data lives, for the operator: the file's absolute path, or the URL without its
    /// password.
    pub fn location(&self) -> String {
        match &*self.place {
            Place::Sqlite { path, .. } => path.display().to_string(),
            Place::Postgres { location, .. } => location.clone(),
        }
    }

    /// True when replicas share the database (PostgreSQL).
    pub fn shared(&self) -> bool {
        matches!(&*self.place, Place::Postgres { .. })
    }

    /// True when opening created a new, empty database.
    pub fn created(&self) -> bool {
        matches!(&*self.place, Place::Sqlite { created: true, .. })
    }
}

impl AuditLog for SqlStore {
    async fn append(&self, record: NewRecord) -> Result<Appended, StoreError> {
        let compressed = self.compress.load(Ordering::Relaxed).then(|| content::compress(&record.record_json));
        match self.queue(Work::Record(record, compressed)).await? {
            Written::Record(a) => Ok(a),
            Written::Other => Err(StoreError::BatchFailed("the writer answered an append without its outcome".into())),
        }
    }

    async fn get(&self, record_id: &str) -> Result<Option<StoredRecord>, StoreError> {
        inflate_one(self.read.db().optional(RECORD_BY_ID, args![record_id]).await?)
    }

    async fn find_idempotent(&self, key_id: &str, key: &str) -> Result<Option<StoredRecord>, StoreError> {
        inflate_one(self.read.db().optional(RECORD_BY_IDEMPOTENCY_KEY, args![key_id, key]).await?)
    }

    async fn feedback_for(&self, recommendation_id: &str) -> Result<Vec<StoredRecord>, StoreError> {
        inflate_all(self.read.db().all(FEEDBACK_FOR, args![recommendation_id]).await?)
    }

    async fn feedback_for_all(&self, recommendation_ids: &[String]) -> Result<Vec<StoredRecord>, StoreError> {
        let ids = serde_json::Value::from(recommendation_ids.to_vec()).to_string();
        inflate_all(self.read.db().all(self.read.feedback_for_all(), args![&ids]).await?)
    }

    async fn list(&self, f: &ListFilter) -> Result<Vec<StoredRecord>, StoreError> {
        let sql = by_patient_and_time!(list, f);
        let outcome = f.outcome.map(|o| o.as_str());
        let args = args![&f.patient_id, f.from_ms, f.to_ms, &f.protocol, outcome, f.before_seq, f.limit];
        inflate_all(self.read.db().all(sql, args).await?)
    }

    async fn outcome_counts(&self, f: &ListFilter) -> Result<Vec<OutcomeCount>, StoreError> {
        let sql = by_patient_and_time!(counts, f);
        let outcome = f.outcome.map(|o| o.as_str());
        Ok(self.read.db().all(sql, args![&f.patient_id, f.from_ms, f.to_ms, &f.protocol, outcome]).await?)
    }

    async fn chain_rows(&self, after: i64, limit: i64) -> Result<Vec<ChainRow>, StoreError> {
        let rows: Vec<StoredChainRow> = self.read.db().all(CHAIN_ROWS, args![after, limit]).await?;
        Ok(rows.into_iter().map(StoredChainRow::inflate).collect())
    }

    async fn last_verification(&self) -> Result<Option<VerificationRow>, StoreError> {
        Ok(self.read.db().optional(LAST_VERIFICATION, args![]).await?)
    }

    async fn record_verification(&self, r: &VerificationRow) -> Result<(), StoreError> {
        let args = args![r.at_ms, r.full_chain, r.ok, r.records, &r.head, r.broken];
        self.read.db().execute(INSERT_VERIFICATION, args).await?;
        Ok(())
    }

    async fn count(&self) -> Result<i64, StoreError> {
        let (n,): (i64,) = self.read.db().optional(COUNT, args![]).await?.unwrap_or((0,));
        Ok(n)
    }
}

impl KeyStore for SqlStore {
    async fn keys(&self) -> Result<Vec<StoredKey>, StoreError> {
        Ok(self.read.db().all(KEYS, args![]).await?)
    }

    async fn key(&self, id: &str) -> Result<Option<StoredKey>, StoreError> {
        Ok(self.read.db().optional(KEY, args![id]).await?)
    }

    async fn add_keys(&self, keys: &[StoredKey], created_at: &str) -> Result<(), StoreError> {
        macro_rules! insert_all {
            ($pool:expr, $db:path) => {{
                let mut tx = $pool.begin().await?;
                for k in keys {
                    let args = args![&k.id, k.role.as_str(), &k.secret_sha256, created_at, &k.user, &k.expires_at];
                    $db(&mut *tx).execute(INSERT_KEY, args).await?;
                }
                tx.commit().await?;
            }};
        }
        match &self.read {
            ReadPool::Sqlite(p) => insert_all!(p, Db::Sqlite),
            ReadPool::Postgres(p) => insert_all!(p, Db::Postgres),
        }
        Ok(())
    }

    async fn revoke_key(&self, id: &str, at: &str) -> Result<bool, StoreError> {
        Ok(self.read.db().execute(REVOKE_KEY, args![id, at]).await? == 1)
    }
}

impl SessionStore for SqlStore {
    async fn create_session(
        &self,
        id_sha256: &str,
        key_id: &str,
        now_ms: i64,
        until_ms: i64,
    ) -> Result<(), StoreError> {
        self.read.db().execute(INSERT_SESSION, args![id_sha256, key_id, now_ms, until_ms]).await?;
        Ok(())
    }

    async fn session(&self, id_sha256: &str) -> Result<Option<StoredSession>, StoreError> {
        Ok(self.read.db().optional(SESSION, args![id_sha256]).await?)
    }

    async fn end_session(&self, id_sha256: &str, now_ms: i64) -> Result<(), StoreError> {
        self.read.db().execute(END_SESSION, args![id_sha256, now_ms]).await?;
        Ok(())
    }
}

impl AccessLog for SqlStore {
    async fn record_access(
        &self,
        e: &AccessEntry,
        session_sha256: Option<&str>,
        now_ms: i64,
    ) -> Result<(), StoreError> {
        let work = Work::Access { entry: e.clone(), session_sha256: session_sha256.map(str::to_string), now_ms };
        self.queue(work).await.map(|_| ())
    }

    async fn access_log(&self, f: &AccessFilter) -> Result<Vec<AccessRow>, StoreError> {
        let sql = match (&f.key_id, &f.patient_id) {
            (Some(_), Some(_)) => access_log!("key_id = $1 AND patient_id = $2"),
            (Some(_), None) => access_log!("key_id = $1 AND $2 IS NULL"),
            (None, Some(_)) => access_log!("$1 IS NULL AND patient_id = $2"),
            (None, None) => access_log!("$1 IS NULL AND $2 IS NULL"),
        };
        let args = args![&f.key_id, &f.patient_id, &f.action, f.before_seq, f.from_ms, f.to_ms, f.limit];
        Ok(self.read.db().all(sql, args).await?)
    }
}

impl ReplayGuard for SqlStore {
    async fn claim_once(&self, id_sha256: &str, until_s: i64, now_s: i64) -> Result<bool, StoreError> {
        match &*self.place {
            Place::Sqlite { claims, .. } => {
                if !claims.lock().unwrap_or_else(|p| p.into_inner()).claim(id_sha256, until_s, now_s) {
                    return Ok(false);
                }
                // Stored for the next start; a record queued after this claim commits with or
                // after it.
                let (reply, _ignored) = tokio::sync::oneshot::channel();
                let work = Work::Claim { id_sha256: id_sha256.to_string(), until_s, now_s };
                self.writer.send(Job { work, reply }).await.map_err(|_| StoreError::WriterGone)?;
                Ok(true)
            }
            // Straight to the database, not the writer: a claim needs no chain lock, and the
            // primary key orders claims from every replica.
            Place::Postgres { sweep, .. } => {
                if sweep.due(now_s) {
                    self.read.db().execute(FORGET_CLAIMS, args![now_s]).await?;
                }
                Ok(self.read.db().execute(CLAIM, args![id_sha256, until_s, now_s]).await? == 1)
            }
        }
    }
}

// ----------------------------------------------------------------------------------------------
// The writer

/// What the writer task is asked to write: an audit record, an access-log line, or a CDS
/// token's replay id. The last two share the group commit, so that page views and CDS calls
/// never wait on a lock against the writer.
pub(crate) enum Work {
    /// A record, and its JSON compressed when the store compresses the content (done by the
    /// caller's task, not the writer's).
    Record(NewRecord, Option<Vec<u8>>),
    Access {
        entry: AccessEntry,
        session_sha256: Option<String>,
        now_ms: i64,
    },
    /// Stores the claim of `id_sha256` until `until_s`, and forgets claims that ended before
    /// `now_s` (queued by SQLite, whose store decides claims in memory).
    Claim {
        id_sha256: String,
        until_s: i64,
        now_s: i64,
    },
}

/// What a write came to.
pub(crate) enum Written {
    Record(Appended),
    /// An access-log line or a claim.
    Other,
}

/// A write and where its outcome goes.
pub(crate) struct Job {
    work: Work,
    reply: tokio::sync::oneshot::Sender<Result<Written, String>>,
}

/// The request ids of a batch's records, comma-separated: a failed batch's log line names the
/// requests it failed, so that each one's own "request" line (with its 503) can be found.
fn request_ids(batch: &[Job]) -> String {
    let records =
        batch.iter().filter_map(|job| if let Work::Record(r, _) = &job.work { Some(&*r.request_id) } else { None });
    records.collect::<Vec<_>>().join(",")
}

/// The writer's side of a backend.
pub(crate) enum WriteConn {
    /// The one write connection to the file.
    Sqlite(SqliteConnection),
    /// This replica's pool.
    Postgres(PgPool),
}

/// A batch's transaction.
enum Tx<'c> {
    Sqlite(sqlx::Transaction<'c, Sqlite>),
    Postgres(sqlx::Transaction<'static, Postgres>),
}

impl WriteConn {
    /// Opens a batch's transaction, holding the chain until it commits: SQLite's write lock
    /// (one writer per file), or the advisory lock every replica's writer takes.
    async fn begin(&mut self) -> Result<Tx<'_>, sqlx::Error> {
        match self {
            WriteConn::Sqlite(conn) => Ok(Tx::Sqlite(conn.begin_with("BEGIN IMMEDIATE").await?)),
            WriteConn::Postgres(pool) => {
                let mut tx = pool.begin().await?;
                sqlx::query("SELECT pg_advisory_xact_lock($1)").bind(CHAIN_LOCK).execute(&mut *tx).await?;
                Ok(Tx::Postgres(tx))
            }
        }
    }
}

impl Tx<'_> {
    fn db(&mut self) -> Db<'_> {
        match self {
            Tx::Sqlite(tx) => Db::Sqlite(tx),
            Tx::Postgres(tx) => Db::Postgres(tx),
        }
    }

    async fn commit(self) -> Result<(), sqlx::Error> {
        match self {
            Tx::Sqlite(tx) => tx.commit().await,
            Tx::Postgres(tx) => tx.commit().await,
        }
    }
}

/// The writer task: group commits until every sender is gone; then, on SQLite, folds the
/// write-ahead log into the database file and closes, so that the file alone holds every
/// acknowledged record (a backup that copies only the `.db` of a stopped service loses none).
async fn writer(mut conn: WriteConn, rx: mpsc::Receiver<Job>, metrics: WriterMetrics) {
    commit_until_closed(&mut conn, rx, &metrics).await;
    if let WriteConn::Sqlite(mut c) = conn {
        match sqlx::query_as::<_, (i64, i64, i64)>("PRAGMA wal_checkpoint(TRUNCATE)").fetch_one(&mut c).await {
            Ok((0, _, _)) => tracing::debug!("the write-ahead log is folded into the database file"),
            Ok((_, log, done)) => tracing::warn!(
                frames = log,
                folded = done,
                "a reader kept the write-ahead log from being folded at shutdown; the next start folds it"
            ),
            Err(e) => {
                tracing::warn!(error = %e, "folding the write-ahead log at shutdown failed; the next start folds it")
            }
        }
        c.close().await.ok();
    }
}

/// Group commits until every sender is gone.
async fn commit_until_closed(conn: &mut WriteConn, mut rx: mpsc::Receiver<Job>, metrics: &WriterMetrics) {
    let mut batch = Vec::with_capacity(MAX_BATCH);
    let sweep = Sweep::default();
    while let Some(first) = rx.recv().await {
        batch.push(first);
        while batch.len() < MAX_BATCH {
            match rx.try_recv() {
                Ok(job) => batch.push(job),
                Err(_) => break,
            }
        }
        let started = std::time::Instant::now();
        let written = write_batch(conn, &batch, &sweep).await;
        metrics.batch_seconds.observe(started.elapsed().as_secs_f64());
        match written {
            Ok(outcomes) => {
                metrics.batches.inc();
                metrics.writes.inc_by(outcomes.len() as u64);
                for (job, outcome) in batch.drain(..).zip(outcomes) {
                    let _ = job.reply.send(Ok(outcome));
                }
            }
            Err(e) => {
                tracing::error!(
                    error = %e,
                    records = batch.len(),
                    request_ids = %request_ids(&batch),
                    "audit batch failed; nothing in it was acknowledged"
                );
                for job in batch.drain(..) {
                    let _ = job.reply.send(Err(e.to_string()));
                }
            }
        }
    }
}

/// Writes a batch in one transaction. The head is read inside it, under the chain's lock:
/// on PostgreSQL another replica may have appended since this one last did.
async fn write_batch(conn: &mut WriteConn, batch: &[Job], sweep: &Sweep) -> Result<Vec<Written>, sqlx::Error> {
    let mut tx = conn.begin().await?;
    let head: Option<(i64, String)> = tx.db().optional(HEAD, args![]).await?;
    let (mut seq, mut prev) = head.unwrap_or((0, GENESIS.to_string()));
    let mut outcomes = Vec::with_capacity(batch.len());
    // Claims that ended before the latest claim's time are forgotten at the end of the batch,
    // at most once a minute.
    let mut forget_before: Option<i64> = None;
    for job in batch {
        let (r, compressed) = match &job.work {
            Work::Record(r, compressed) => (r, compressed.as_deref()),
            Work::Access { entry: e, session_sha256, now_ms } => {
                let args = args![&e.at, &e.key_id, &e.user, &e.action, &e.target, &e.patient_id, *now_ms];
                tx.db().execute(INSERT_ACCESS, args).await?;
                if let Some(s) = session_sha256 {
                    tx.db().execute(SEEN_SESSION, args![s, *now_ms]).await?;
                }
                outcomes.push(Written::Other);
                continue;
            }
            Work::Claim { id_sha256, until_s, now_s } => {
                forget_before = forget_before.max(Some(*now_s));
                tx.db().execute(CLAIM, args![id_sha256, *until_s, *now_s]).await?;
                outcomes.push(Written::Other);
                continue;
            }
        };
        if let Some(key) = &r.idempotency_key {
            let existing: Option<StoredRow> =
                tx.db().optional(RECORD_BY_IDEMPOTENCY_KEY, args![&r.key_id, key]).await?;
            let existing = existing.map(StoredRow::inflate).transpose().map_err(|e| sqlx::Error::Decode(e.into()))?;
            if let Some(existing) = existing {
                outcomes.push(Written::Record(Appended::Existing(existing)));
                continue;
            }
        }
        if let Some(Precondition::LatestFeedback(expected)) = &r.precondition {
            let latest: Option<(String,)> = tx.db().optional(LATEST_FEEDBACK, args![&r.recommendation_id]).await?;
            let latest = latest.map(|(id,)| id);
            if &latest != expected {
                outcomes.push(Written::Record(Appended::PreconditionFailed { latest_feedback: latest }));
                continue;
            }
        }
        seq += 1;
        let content = chain::content(seq, &r.record_json);
        let hash = chain::link(&prev, &content);
        // A compressed record keeps its text only in `content_zstd`; the hash is over the text.
        let stored = if compressed.is_some() { "" } else { content.as_str() };
        let args = args![
            seq,
            r.kind.as_str(),
            &r.record_id,
            &r.recommendation_id,
            &r.patient_id,
            &r.protocol,
            r.decision_time_ms,
            r.outcome.map(FeedbackOutcome::as_str),
            &r.created_at,
            &r.key_id,
            &r.request_id,
            &r.idempotency_key,
            &r.request_sha256,
            stored,
            &prev,
            &hash,
            compressed,
        ];
        tx.db().execute(INSERT_RECORD, args).await?;
        outcomes.push(Written::Record(Appended::New { sequence: seq, hash: hash.clone() }));
        prev = hash;
    }
    if let Some(now_s) = forget_before.filter(|&now_s| sweep.due(now_s)) {
        tx.db().execute(FORGET_CLAIMS, args![now_s]).await?;
    }
    tx.commit().await?;
    Ok(outcomes)
}
