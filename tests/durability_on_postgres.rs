//! The durability suite (`tests/durability.rs`) again, on PostgreSQL: each test gets a fresh database on a real
//! server started for this process (`tests/common/db.rs`).

#[path = "durability.rs"]
mod suite;
