//! The SQLite backend of the audit log (through sqlx and `migrations/sqlite/`): connecting,
//! migrating and starting the writer; the statements are [`super::sql`]'s.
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

use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Duration;

use sqlx::ConnectOptions;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};

use super::StoreError;
use super::sql::{APPLIED_MIGRATIONS, Claims, LIVE_CLAIMS, Place, ReadPool, SqlStore, WriteConn};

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

/// Opens (creating and migrating if needed) the database at `url` and starts the writer.
/// Returns the store, the writer's handle (which ends once every clone of the store is dropped
/// and the queue is drained) and the migrations this open applied, as `0002 pages`. Errors
/// name the file.
pub async fn open(url: &str) -> Result<(SqlStore, tokio::task::JoinHandle<()>, Vec<String>), StoreError> {
    let path = file_of(url).unwrap_or_else(|| PathBuf::from(url));
    let created = !path.exists();
    let named = |e: &dyn std::fmt::Display| StoreError::Open(format!("audit database {}: {e}", path.display()));
    let opts = options(url).map_err(|e| named(&e))?;
    let read = SqlitePoolOptions::new().max_connections(4).connect_with(opts.clone()).await.map_err(|e| named(&e))?;
    let before: Vec<i64> = sqlx::query_scalar(APPLIED_MIGRATIONS).fetch_all(&read).await.unwrap_or_default();
    let migrator = sqlx::migrate!("./migrations/sqlite");
    migrator.run(&read).await.map_err(|e| named(&e))?;
    let applied = super::newly_applied(&migrator, &before);
    let conn = opts.connect().await.map_err(|e| named(&e))?;
    let now_s = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs() as i64);
    let live: Vec<(String, i64)> =
        sqlx::query_as(LIVE_CLAIMS).bind(now_s).fetch_all(&read).await.map_err(|e| named(&e))?;
    let claims = std::sync::Mutex::new(Claims::live(live));
    let place = Place::Sqlite { path, created, claims };
    let (store, handle) = SqlStore::start(ReadPool::Sqlite(read), WriteConn::Sqlite(conn), place);
    Ok((store, handle, applied))
}
