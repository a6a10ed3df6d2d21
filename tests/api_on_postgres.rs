//! The API suite (`tests/api.rs`) again, on PostgreSQL: each test gets a fresh database on a real
//! server started for this process (`tests/common/db.rs`).

#[path = "api.rs"]
mod suite;
