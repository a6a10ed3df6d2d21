//! The audit export suite (`tests/audit_export.rs`) again, on PostgreSQL: each test gets a fresh database on a real
//! server started for this process (`tests/common/db.rs`).

#[path = "audit_export.rs"]
mod suite;
