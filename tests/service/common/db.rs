//! The database a test runs on, chosen by the test: the shared suites (`api`, `ui`, `cds`,
//! `tamper`, `durability`, `audit_export`) take it as a parameter, and [`on_both_backends!`]
//! runs each of their tests on both.
//!
//! On PostgreSQL every test gets a fresh, migrated database on one server per test process
//! (started from Debian's binaries, see `postgres.rs`), which a watchdog stops and removes when
//! the process ends.

use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use sqlx::{Connection, PgConnection, Row, SqliteConnection};

use super::app::{TempDir, temp_dir};
use super::postgres::Pg;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    Sqlite,
    Postgres,
}

impl Backend {
    /// The folder of its migrations under `migrations/`.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Sqlite => "sqlite",
            Backend::Postgres => "postgres",
        }
    }
}

/// Runs each named test of a suite, an `async fn(Backend)` of the module, on SQLite and on
/// PostgreSQL: `on_both_backends! { a, b: 4 threads }` makes `sqlite::a`, `postgres::a`, ...
/// (`b` on a multi-threaded runtime with 4 workers).
macro_rules! on_both_backends {
    ($($name:ident $(: $threads:literal threads)?),* $(,)?) => {
        mod sqlite {
            $(on_both_backends!(@test $name, Sqlite $(, $threads)?);)*
        }
        mod postgres {
            $(on_both_backends!(@test $name, Postgres $(, $threads)?);)*
        }
    };
    (@test $name:ident, $backend:ident) => {
        #[tokio::test]
        async fn $name() {
            super::$name($crate::common::db::Backend::$backend).await
        }
    };
    (@test $name:ident, $backend:ident, $threads:literal) => {
        #[tokio::test(flavor = "multi_thread", worker_threads = $threads)]
        async fn $name() {
            super::$name($crate::common::db::Backend::$backend).await
        }
    };
}

/// One test's database, and a folder for its files (logs, exports).
pub struct TestDb {
    pub backend: Backend,
    pub url: String,
    pub dir: TempDir,
    /// Whether the harness already made this database's keys (PostgreSQL has no first-start keys).
    pub(crate) keys_made: AtomicBool,
}

/// Runs `$body` with `$conn`, a fresh connection to the test database as its owner, on either
/// backend, and closes it.
macro_rules! on_connection {
    ($db:expr, $conn:ident => $body:expr) => {
        match $db.backend {
            Backend::Sqlite => {
                let mut $conn = SqliteConnection::connect(&$db.url).await.unwrap();
                let out = $body;
                $conn.close().await.unwrap();
                out
            }
            Backend::Postgres => {
                let mut $conn = PgConnection::connect(&$db.url).await.unwrap();
                let out = $body;
                $conn.close().await.unwrap();
                out
            }
        }
    };
}

fn shared_server() -> &'static Pg {
    static SERVER: OnceLock<Pg> = OnceLock::new();
    SERVER.get_or_init(Pg::start_for_this_process)
}

impl TestDb {
    /// A fresh database on `backend`, migrated.
    pub async fn new(backend: Backend, tag: &str) -> TestDb {
        let db = TestDb::unmigrated(backend, tag).await;
        if db.backend == Backend::Postgres {
            glycemic_cds::store::migrate(&db.url).await.unwrap();
        }
        db
    }

    /// A fresh database on `backend` with no schema yet (SQLite: no file).
    pub async fn unmigrated(backend: Backend, tag: &str) -> TestDb {
        let dir = temp_dir(tag);
        let url = match backend {
            Backend::Sqlite => format!("sqlite://{}", dir.0.join("audit.db").display()),
            Backend::Postgres => {
                static N: AtomicUsize = AtomicUsize::new(0);
                let server = shared_server();
                let name = format!("gcds_{}_{}", tag.replace('-', "_"), N.fetch_add(1, Ordering::SeqCst));
                let mut conn = PgConnection::connect(&server.url).await.unwrap();
                sqlx::raw_sql(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}"))).execute(&mut conn).await.unwrap();
                conn.close().await.unwrap();
                format!("postgres://gcds@127.0.0.1:{}/{name}", server.port)
            }
        };
        TestDb { backend, url, dir, keys_made: AtomicBool::new(false) }
    }

    /// Applies this backend's migrations older than the one whose file name contains `tag`,
    /// as a database of an earlier version had them.
    pub async fn migrate_before(&self, tag: &str) {
        let dir = self.dir.0.join("older-migrations");
        std::fs::create_dir_all(&dir).unwrap();
        let all = format!("{}/migrations/{}", env!("CARGO_MANIFEST_DIR"), self.backend.name());
        let mut names: Vec<String> =
            std::fs::read_dir(&all).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        names.sort();
        let until = names.iter().position(|n| n.contains(tag)).unwrap_or_else(|| panic!("no migration {tag}"));
        assert!(until > 0, "{tag} is the first migration");
        for n in &names[..until] {
            std::fs::copy(format!("{all}/{n}"), dir.join(n)).unwrap();
        }
        let migrator = sqlx::migrate::Migrator::new(dir.as_path()).await.unwrap();
        match self.backend {
            Backend::Sqlite => {
                let opts: sqlx::sqlite::SqliteConnectOptions = self.url.parse().unwrap();
                let mut conn = sqlx::ConnectOptions::connect(&opts.create_if_missing(true)).await.unwrap();
                migrator.run(&mut conn).await.unwrap();
                conn.close().await.unwrap();
            }
            Backend::Postgres => {
                let mut conn = PgConnection::connect(&self.url).await.unwrap();
                migrator.run(&mut conn).await.unwrap();
                conn.close().await.unwrap();
            }
        }
    }

    /// Runs SQL as the database's owner, behind the service's back; the rows changed.
    pub async fn execute(&self, sql: &str) -> Result<u64, String> {
        on_connection!(self, conn => sqlx::raw_sql(sqlx::AssertSqlSafe(sql.to_string()))
            .execute(&mut conn)
            .await
            .map(|r| r.rows_affected())
            .map_err(|e| e.to_string()))
    }

    /// The first column of a query's rows, as text.
    pub async fn texts(&self, sql: &str) -> Vec<String> {
        on_connection!(self, conn => {
            let rows = sqlx::query(sqlx::AssertSqlSafe(sql.to_string())).fetch_all(&mut conn).await.unwrap();
            rows.iter().map(|r| r.get::<String, _>(0)).collect()
        })
    }

    /// Every record's canonical content in sequence order, whether it is stored as text or
    /// compressed (`serve --compress-content`, the default).
    pub async fn contents(&self) -> Vec<String> {
        let plain = self.texts("SELECT content FROM audit_log ORDER BY seq").await;
        let hex = self
            .texts(match self.backend {
                Backend::Sqlite => "SELECT COALESCE(lower(hex(content_zstd)), '') FROM audit_log ORDER BY seq",
                Backend::Postgres => "SELECT COALESCE(encode(content_zstd, 'hex'), '') FROM audit_log ORDER BY seq",
            })
            .await;
        let bytes = |h: &str| {
            (0..h.len()).step_by(2).map(|i| u8::from_str_radix(&h[i..i + 2], 16).unwrap()).collect::<Vec<u8>>()
        };
        (1..)
            .zip(plain.into_iter().zip(hex))
            .map(|(seq, (text, hex))| {
                let zstd = (!hex.is_empty()).then(|| bytes(&hex));
                glycemic_cds::store::content::canonical(seq, text, zstd.as_deref()).unwrap()
            })
            .collect()
    }

    /// Edits a stored recommendation behind the service's back, through the lifted guard: its
    /// LQG rate 5.0 becomes 9.0 in the record at `seq` (the tamper and export suites' edit).
    pub async fn edit_record(&self, seq: i64) {
        self.lift_append_only_guard("UPDATE").await;
        let sql = format!(
            "UPDATE audit_log SET content = replace(content, '\"rate_u_per_h\":5.0', '\"rate_u_per_h\":9.0') WHERE seq = {seq}"
        );
        assert_eq!(self.execute(&sql).await.unwrap(), 1, "record {seq} edited");
    }

    /// Lets `op` (UPDATE or DELETE) through the audit log's append-only guard, as someone with
    /// the owner's rights could: the guard is a trigger on both backends.
    pub async fn lift_append_only_guard(&self, op: &str) {
        let sql = match (self.backend, op) {
            (Backend::Sqlite, "UPDATE") => "DROP TRIGGER audit_log_no_update",
            (Backend::Sqlite, "DELETE") => "DROP TRIGGER audit_log_no_delete",
            // One trigger refuses both on PostgreSQL.
            (Backend::Postgres, "UPDATE" | "DELETE") => "ALTER TABLE audit_log DISABLE TRIGGER audit_log_no_update",
            _ => panic!("no guard for {op}"),
        };
        self.execute(sql).await.unwrap();
    }

    /// Everything the database holds, as bytes to search: SQLite's file and its write-ahead log
    /// (where the latest records stay until a checkpoint); PostgreSQL's `pg_dump` of the data.
    pub fn everything_stored(&self) -> String {
        match self.backend {
            Backend::Sqlite => {
                let path = self.dir.0.join("audit.db");
                let mut bytes = std::fs::read(&path).unwrap();
                bytes.extend(std::fs::read(path.with_extension("db-wal")).unwrap_or_default());
                String::from_utf8_lossy(&bytes).into_owned()
            }
            Backend::Postgres => {
                let out = std::process::Command::new(shared_server().bin_path("pg_dump"))
                    .args(["--data-only", "--dbname", &self.url])
                    .output()
                    .unwrap();
                assert!(out.status.success(), "pg_dump: {}", String::from_utf8_lossy(&out.stderr));
                String::from_utf8_lossy(&out.stdout).into_owned()
            }
        }
    }
}
