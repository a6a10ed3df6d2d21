//! `glycemic-cds keys`: create a key for a role (shown once, only its hash stored) or list the
//! keys' ids and roles. Works beside a running service: it picks up a new key on first use.

use anyhow::Context;

use crate::store;
use crate::store::keys::{self, Role};

/// Creates a key for `role`, labelled with the person it belongs to; returns `(key id, key)`.
pub async fn create(database: &str, role: Role, user: Option<String>) -> anyhow::Result<(String, String)> {
    let user = user.map(|u| keys::user_label(&u)).transpose().map_err(|e| anyhow::anyhow!(e))?;
    let (store, writer) = store::open(database).await.context("opening the audit database")?;
    let (token, stored) =
        keys::generate(role, user).map_err(|e| anyhow::anyhow!("the system's random generator failed: {e}"))?;
    let now = crate::units::rfc3339(time::OffsetDateTime::now_utc());
    store.add_keys(std::slice::from_ref(&stored), &now).await?;
    drop(store);
    writer.await.ok();
    Ok((stored.id, token))
}

/// Every key's id, role and user label (never the key).
pub async fn list(database: &str) -> anyhow::Result<Vec<(String, Role, Option<String>)>> {
    let (store, writer) = store::open(database).await.context("opening the audit database")?;
    let mut out: Vec<_> = store.keys().await?.into_iter().map(|k| (k.id, k.role, k.user)).collect();
    out.sort();
    drop(store);
    writer.await.ok();
    Ok(out)
}
