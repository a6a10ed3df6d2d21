//! The tamper suite (`tests/tamper.rs`) again, on PostgreSQL: each test gets a fresh database on a real
//! server started for this process (`tests/common/db.rs`).

#[path = "tamper.rs"]
mod suite;
