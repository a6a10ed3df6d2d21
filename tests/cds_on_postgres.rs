//! The CDS Hooks suite (`tests/cds.rs`) again, on PostgreSQL: each test gets a fresh database on a real
//! server started for this process (`tests/common/db.rs`).

#[path = "cds.rs"]
mod suite;
