//! `glycemic-cds keys`: create a key for a role (shown once, only its hash stored) or list the
//! keys' ids and roles. Works beside a running service: it picks up a new key on first use.

use anyhow::Context;

use crate::store;
use crate::store::keys::{self, Role};

/// Creates a key; returns `(key id, key)`.
pub async fn create(database: &str, role: Role) -> anyhow::Result<(String, String)> {
    let (store, writer) = store::open(database).await.context("opening the audit database")?;
    let (token, stored) =
        keys::generate(role).map_err(|e| anyhow::anyhow!("the system's random generator failed: {e}"))?;
    let now = crate::units::rfc3339(time::OffsetDateTime::now_utc());
    store.add_keys(std::slice::from_ref(&stored), &now).await?;
    drop(store);
    writer.await.ok();
    Ok((stored.id, token))
}

/// Every key's id and role (never the key).
pub async fn list(database: &str) -> anyhow::Result<Vec<(String, Role)>> {
    let (store, writer) = store::open(database).await.context("opening the audit database")?;
    let mut out: Vec<_> = store.keys().await?.into_iter().map(|k| (k.id, k.role)).collect();
    out.sort();
    drop(store);
    writer.await.ok();
    Ok(out)
}
